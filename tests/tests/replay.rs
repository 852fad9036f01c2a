//! Every committed capture replays through the real services (default model):
//! nothing lost, every trigger answered within the budgets.

use hybridnav_e2e::{exclusive, require_binaries, root};
use std::process::Command;

#[test]
fn every_committed_capture_replays_with_nothing_lost_and_every_trigger_answered() {
    let _x = exclusive();
    require_binaries();
    let loadgen = hybridnav_harness::default_bin_dir().join("loadgen");
    assert!(loadgen.is_file(), "{} missing: cargo build --workspace --bins", loadgen.display());
    let model = root().join(hybridnav_config::Config::default().llm.model);
    assert!(model.is_file(), "{} missing: make model", model.display());
    let dir = root().join("tests/captures");
    let mut captures: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    captures.sort();
    assert!(captures.len() >= 4, "captures missing in {}", dir.display());
    let tmp = tempfile::tempdir().unwrap();
    for cap in &captures {
        let report = tmp.path().join("report.json");
        let out = Command::new(&loadgen)
            .current_dir(root())
            .arg("replay")
            .arg(cap)
            .args(["--speed", "10", "--report-json"])
            .arg(&report)
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{}: {text}\n{}", cap.display(), String::from_utf8_lossy(&out.stderr));
        let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        let n = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k} in {r}"));
        assert!(n("frames_sent") > 100, "{r}");
        assert_eq!(n("frames_ingested"), n("frames_sent"), "{}", cap.display());
        assert_eq!(n("unanswered_triggers"), 0);
        assert!(n("triggers_sent") >= 1);
        assert_eq!(n("advice_received"), n("advice_llm") + n("advice_fallback") + n("advice_rules"));
        // The model answers: the default model is installed, so a replay that
        // the fallback answered alone is a broken model, grammar or engine.
        assert!(n("advice_llm") > 0, "{}: no advice from the model: {r}", cap.display());
        assert_eq!(n("finals_missing"), 0, "{r}");
        assert!(r["budgets"].as_array().unwrap().iter().all(|b| b["ok"] == true), "{r}");
        assert_eq!(r["ok"], true);
        for path in ["trigger_to_advice", "ingress_hop", "controller_step"] {
            for k in ["count", "p50", "p90", "p99", "p999", "max"] {
                assert!(r["latency_us"][path][k].is_u64(), "{path}.{k} in {r}");
            }
        }
        let garbage = cap.file_name().is_some_and(|f| f.to_string_lossy().contains("garbage"));
        assert_eq!(n("decode_errors") > 0, garbage, "{}: decode_errors {}", cap.display(), n("decode_errors"));
    }
}

fn replay(args: &[&str], report: &std::path::Path) -> (std::process::Output, serde_json::Value) {
    let loadgen = hybridnav_harness::default_bin_dir().join("loadgen");
    let out = Command::new(&loadgen)
        .current_dir(root())
        .arg("replay")
        .args(args)
        .arg("--report-json")
        .arg(report)
        .output()
        .unwrap();
    let r = serde_json::from_str(&std::fs::read_to_string(report).unwrap_or_default()).unwrap_or_default();
    (out, r)
}

/// A noisy wire: every kind of damage at 5 % per frame. Every intact frame
/// still reaches the bus, every intact trigger is answered, serial-ingress
/// counts at least one bad frame per damaged one, no service restarts.
#[test]
fn a_capture_replayed_over_a_noisy_wire_loses_nothing_intact() {
    let _x = exclusive();
    require_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let report = tmp.path().join("r.json");
    let cap = root().join("tests/captures/static-q-llm.mcap");
    let (out, r) = replay(&[cap.to_str().unwrap(), "--max", "--corrupt", "all=0.05", "--corrupt-seed", "4"], &report);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    let n = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k} in {r}"));
    for kind in ["garbage", "overlong", "bitflip", "empty", "duplicate"] {
        assert!(r["corrupted"][kind].as_u64().unwrap_or(0) > 0, "{kind} never happened: {r}");
    }
    assert_eq!(n("frames_ingested"), n("frames_sent"));
    assert!(n("decode_errors") >= n("expected_bad_frames") && n("expected_bad_frames") > 0, "{r}");
    assert_eq!((n("unanswered_triggers"), n("finals_missing"), n("service_restarts")), (0, 0, 0), "{r}");
}

/// A broken budget and a budget over a path without samples both fail the
/// replay (exit status 1), each reported as what it is.
#[test]
fn an_impossible_budget_or_one_without_samples_fails_the_replay() {
    let _x = exclusive();
    require_binaries();
    let tmp = tempfile::tempdir().unwrap();
    // No anytime advice: no provisional answers, so no trigger_to_final samples.
    let cfg = tmp.path().join("c.toml");
    std::fs::write(&cfg, "[llm]\nanytime = []\n").unwrap();
    let report = tmp.path().join("r.json");
    let cap = root().join("tests/captures/static-q-llm.mcap");
    let (out, r) = replay(
        &[
            cap.to_str().unwrap(),
            "--max",
            "--config",
            cfg.to_str().unwrap(),
            "--budget",
            "controller_step=1ns@p100",
            "--budget",
            "trigger_to_final=1s@p99",
        ],
        &report,
    );
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stdout));
    let b = r["budgets"].as_array().unwrap();
    assert_eq!((b[0]["status"].as_str(), b[0]["ok"].as_bool()), (Some("broken"), Some(false)), "{r}");
    assert_eq!((b[1]["status"].as_str(), b[1]["samples"].as_u64()), (Some("no samples"), Some(0)), "{r}");
    assert_eq!(r["ok"], false);
}

/// `loadgen soak`, briefly: the captures in a loop through the real services,
/// sampled; every process is measured at every sample, the model answers,
/// nothing is lost, and the report and plots are written.
#[test]
fn a_short_soak_samples_every_process_and_loses_nothing() {
    let _x = exclusive();
    require_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(hybridnav_harness::default_bin_dir().join("loadgen"))
        .current_dir(root())
        .args(["soak", "--minutes", "0.3", "--sample-s", "6", "--out"])
        .arg(tmp.path())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("soak.json")).unwrap()).unwrap();
    let samples = r["samples"].as_array().unwrap();
    assert!(samples.len() >= 3, "{r}");
    for s in samples {
        for p in ["serial-ingress", "prompt-builder", "llm-worker", "feedback-evaluator"] {
            assert!(s["processes"][p]["rss_kb"].as_u64().unwrap_or(0) > 0, "{p}: {s}");
            assert!(s["processes"][p]["fds"].as_u64().unwrap_or(0) > 0, "{p}: {s}");
        }
    }
    let last = samples.last().unwrap();
    assert!(last["triggers"].as_u64().unwrap() > 0 && last["advice_llm"].as_u64().unwrap() > 0, "{last}");
    assert_eq!(r["frames_lost"], 0);
    assert!(r["trigger_to_advice"]["count"].as_u64().unwrap() > 0);
    assert!(last["store_bytes"].as_u64().unwrap() > 0, "{last}");
    assert!(tmp.path().join("latency.svg").is_file() && tmp.path().join("rss.svg").is_file());
}

/// `--port`: loadgen against services it did not start, over a null-modem
/// pair of ptys (socat, as a USB-serial loopback would be): a replay and a
/// simulated Q+LLM episode both go through, every frame ingested and every
/// trigger answered.
#[test]
fn replay_and_sim_work_against_services_behind_an_existing_port() {
    let _x = exclusive();
    require_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("pty-a"), tmp.path().join("pty-b"));
    /// Kills socat whatever the test's outcome.
    struct Killed(std::process::Child);
    impl Drop for Killed {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let _socat = Killed(
        Command::new("socat")
            .arg(format!("pty,raw,echo=0,link={}", a.display()))
            .arg(format!("pty,raw,echo=0,link={}", b.display()))
            .spawn()
            .expect("socat missing: make deps installs it"),
    );
    let end = std::time::Instant::now() + std::time::Duration::from_secs(5);
    while !(a.exists() && b.exists()) && std::time::Instant::now() < end {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    assert!(a.exists() && b.exists(), "socat made no pty pair");
    let opts = hybridnav_harness::ServiceOptions::new(hybridnav_e2e::base_config(), tmp.path().join("svc"), "port");
    let set = hybridnav_harness::ServiceSet::start(&opts, a.to_str().unwrap()).unwrap();
    set.wait_ready(std::time::Duration::from_secs(60), true).unwrap();
    let loadgen = hybridnav_harness::default_bin_dir().join("loadgen");
    let port = b.to_str().unwrap();
    let report = tmp.path().join("replay.json");
    let out = Command::new(&loadgen)
        .current_dir(root())
        .args(["replay", "tests/captures/static-q-llm.mcap", "--speed", "10", "--port", port, "--config"])
        .arg(&set.config_path)
        .arg("--report-json")
        .arg(&report)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["frames_ingested"], r["frames_sent"], "{r}");
    assert!(r["advice_received"].as_u64().unwrap() > 0, "{r}");
    let sim = tmp.path().join("sim.json");
    let out = Command::new(&loadgen)
        .current_dir(root())
        .args(["sim", "--map", "loadgen/maps/barn-dev/barn_241.yaml", "--method", "q-llm", "--episodes", "1"])
        .args(["--seed", "4", "--port", port, "--config"])
        .arg(&set.config_path)
        .arg("--report-json")
        .arg(&sim)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&sim).unwrap()).unwrap();
    assert!(r["advice_received"].as_u64().unwrap_or(0) > 0, "no advice through the port: {r}");
}

/// A damaged capture file — one record's length broken in the middle, the
/// end cut off — replays around the damage: the records after the break are
/// sent, the run passes, and the report names and counts the damage.
#[test]
fn a_damaged_capture_file_replays_every_intact_record() {
    let _x = exclusive();
    require_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let src = root().join("tests/captures/static-q-llm.mcap");
    let whole = hybridnav_capture::read(&src).unwrap();
    let mut file = std::fs::read(&src).unwrap();
    // A record in the middle whose bytes occur once in the file: its message
    // record starts before them (opcode, length; channel, sequence, two times).
    let k = (whole.records.len() / 2..whole.records.len())
        .find(|&k| {
            let b = &whole.records[k].bytes;
            b.len() > 8 && file.windows(b.len()).filter(|w| w == &b.as_slice()).count() == 1
        })
        .unwrap();
    let b = &whole.records[k].bytes;
    let at = file.windows(b.len()).position(|w| w == b.as_slice()).unwrap() - 9 - 22;
    assert_eq!(file[at], 0x05, "a message record");
    file[at + 1..at + 9].fill(0xff);
    file.truncate(file.len() - 100);
    let damaged = tmp.path().join("damaged.mcap");
    std::fs::write(&damaged, &file).unwrap();
    let report = tmp.path().join("r.json");
    // The claim here is the damage's, not the latency's (that is
    // every_committed_capture_replays_with_nothing_lost_and_every_trigger_answered's):
    // this capture's half holds 4 triggers, so the default trigger_to_advice
    // p99 is their slowest, and in a fresh clone's first run three fallbacks
    // landed at 998–1 003 ms, 3 ms over the 1 s budget. Every trigger must
    // still be answered (`unanswered` fails the run), within 5 s.
    let (out, r) = replay(
        &[
            damaged.to_str().unwrap(),
            "--max",
            "--budget",
            "controller_step=2ms@p100",
            "--budget",
            "trigger_to_advice=5s@p99",
        ],
        &report,
    );
    assert!(out.status.success(), "{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    // The MCU's side is what a replay sends: one of its records is lost with
    // the broken one (the region is the broken record and the two before it,
    // whose ends cannot be confirmed: a raw record of each direction and a
    // decoded one here); the cut takes the summary and footer only.
    let mcu = whole.direction(hybridnav_capture::Direction::McuToPi).count();
    assert_eq!(r["replay"]["records"], mcu - 1, "of {mcu}: {r}");
    // Named at the region's start, the second record before the broken one.
    let named: usize = r["replay"]["capture_damaged"]
        .as_str()
        .and_then(|d| d.strip_prefix("byte ")?.split(':').next()?.parse().ok())
        .unwrap_or_else(|| panic!("{r}"));
    assert!(named < at && named + 512 > at, "{named} for a break at {at}: {r}");
    assert_eq!(r["replay"]["capture_damage"]["regions"], 1, "{r}");
    assert_eq!(r["unanswered_triggers"], 0, "{r}");
}
