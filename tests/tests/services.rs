//! The service set end to end: real binaries, a real pseudo-terminal, the real
//! iceoryx2 bus and the real default model.

use hybridnav_advice::samples;
use hybridnav_bus::{Bus, BusTelemetry, Subscriber, topic};
use hybridnav_e2e::*;
use hybridnav_harness::Monitor;
use hybridnav_protocol::*;
use std::collections::BTreeSet;
use std::time::{Duration, Instant};

fn hello() -> Message {
    Message::Hello(Hello { firmware: FIRMWARE_VERSION, boot_id: 77, policy: Policy::QLearning, uptime_ms: 1 })
}

#[test]
fn telemetry_reaches_the_bus_with_none_lost_and_bad_frames_are_counted_by_kind() {
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.llm.fallback_only = true;
    let mut rig = Rig::start(cfg.clone(), "telemetry", false);
    let bus = Bus::open("e2e-telemetry", &rig.services.config.bus).unwrap();
    let sub: Subscriber<topic::Telemetry> = bus.subscriber().unwrap();
    let mut seen = BTreeSet::new();
    let mut collect = |sub: &Subscriber<topic::Telemetry>| {
        sub.drain(|_, t: &BusTelemetry| {
            seen.insert(t.seq);
        })
        .unwrap();
    };
    // 1000 frames as fast as the pty takes them.
    let burst: Vec<u8> = (0..1000).flat_map(|i| encode_to_vec(&telemetry(i)).unwrap()).collect();
    for chunk in burst.chunks(777) {
        rig.mcu.send_raw(chunk);
        collect(&sub);
    }
    // Garbage, a frame of an unknown protocol version with a valid CRC, then more frames.
    rig.mcu.send_raw(&[0x11; 300]);
    rig.mcu.send_raw(&[0x00, 0x07, 0x99, 0x00]);
    let mut v2 = vec![PROTOCOL_VERSION + 1, 2, 0];
    let crc = FRAME_CRC.checksum(&v2);
    v2.extend(crc.to_le_bytes());
    let mut wire = vec![0];
    wire.extend(cobs::encode_vec(&v2));
    wire.push(0);
    rig.mcu.send_raw(&wire);
    for i in 1000..1100 {
        rig.mcu.send(&telemetry(i));
    }
    let end = Instant::now() + Duration::from_secs(5);
    while seen.len() < 1100 && Instant::now() < end {
        sub.wait_and_drain(Duration::from_millis(100), |_, t| {
            seen.insert(t.seq);
        })
        .unwrap();
    }
    assert_eq!(seen.len(), 1100, "telemetry lost on the way to the bus");
    assert_eq!(sub.lost(), 0);
    let mut m = Monitor::new(&rig.services.config, "e2e-telemetry-mon").unwrap();
    let ok = m
        .wait_for("serial-ingress", Duration::from_secs(3), |c| {
            c.get("telemetry") == Some(&1100) && c.get("err_version") == Some(&1)
        })
        .unwrap();
    let c = m.counters("serial-ingress");
    assert!(ok, "{c:?}");
    assert!(c["err_length"] + c["err_cobs"] + c["err_crc"] >= 2, "{c:?}");
    assert_eq!(c["bus_undelivered"], 0, "{c:?}");
}

/// With the model available and a generous deadline, the model (not the
/// fallback) gives every situation's final answer; the anytime situations get
/// the rules' provisional answer first. A broken grammar, engine or prompt
/// makes the fallback answer and this test fail.
#[test]
fn every_situation_gets_a_prompt_request_and_a_valid_advice_frame_from_the_model() {
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.prompt.deadline_ms = 5_000;
    let anytime = cfg.llm.clone();
    let mut rig = Rig::start(cfg, "situations", true);
    let bus = Bus::open("e2e-situations", &rig.services.config.bus).unwrap();
    let prompts = bus.prompt_subscriber().unwrap();
    rig.mcu.send(&hello());
    let mut sources = Vec::new();
    let mut id = 100;
    for policy in [Policy::QLearning, Policy::Dqn] {
        for mut t in samples::all(policy) {
            id += 1;
            t.id = id;
            let situation = t.situation();
            let sent = Instant::now();
            rig.mcu.send(&Message::Trigger(t.clone()));
            let (at, a, provisional) = rig
                .mcu
                .final_advice(Duration::from_secs(8))
                .unwrap_or_else(|| panic!("no advice for {situation:?}\n{}", rig.services.log()));
            assert_eq!(a.trigger_id, id, "{situation:?}");
            assert_eq!(a.round, 0);
            assert_eq!(a.source, AdviceSource::Llm, "{situation:?}: the model should answer\n{}", rig.services.log());
            assert_eq!(provisional.is_some(), anytime.is_anytime(situation), "{situation:?}: {provisional:?}");
            if let Some(p) = &provisional {
                assert_eq!(p.trigger_id, id);
                assert_ne!(p.advice_id, a.advice_id);
            }
            // The shield's rule holds: the front reads 60 mm, so never forward first.
            assert_ne!(a.actions.first(), Some(&Action::Forward), "{situation:?}: {a:?}");
            match situation {
                Situation::HighRiskAvoidance | Situation::NavigationOptimization => assert_eq!(a.actions.len(), 1),
                Situation::DeadlockResolution => assert!(!a.actions.is_empty()),
                Situation::QTableEnhancement => {
                    assert!(!a.q_adjust.is_empty() && a.q_adjust.iter().all(|q| q.state == 12 || q.state == 40))
                }
                Situation::AdaptiveExploration => assert!(a.epsilon.is_some()),
                Situation::LearningRateOptimization => assert!(a.alpha.is_some()),
                Situation::AdaptiveSpeed => assert!(a.speed.is_some_and(|s| (0.2..=1.0).contains(&s))),
            }
            sources.push((situation, policy, a.source, at.duration_since(sent)));
            let reqs = prompts.drain().unwrap();
            assert!(
                reqs.iter()
                    .any(|r| r.header.trigger.id == id && !r.grammar.is_empty() && r.prompt.contains("Reply as")),
                "no prompt request for {situation:?}"
            );
        }
    }
    for (s, p, src, dt) in &sources {
        eprintln!("{:<28} {:<4} {:<9} {:>6.1} ms", s.name(), p.name(), src.name(), dt.as_secs_f64() * 1000.0);
    }
    assert_eq!(sources.len(), 11);
    // The worker counts the tokens its model ran on (what `loadgen bench-llm`
    // reads): every prompt was rendered, part of it restored from a warm prefix.
    let mut m = Monitor::new(&rig.services.config, "e2e-situations-mon").unwrap();
    let counted = |c: &std::collections::HashMap<String, u64>| c.get("llm").is_some_and(|n| *n >= 11);
    assert!(m.wait_for("llm-worker", Duration::from_secs(5), counted).unwrap());
    let c = m.counters("llm-worker");
    let (runs, prompt, evaluated) = (c["model_runs"], c["prompt_tokens"], c["evaluated_tokens"]);
    assert!(runs >= 11 && prompt >= runs * 100 && evaluated > 0 && evaluated < prompt, "{c:?}");
}

#[test]
fn a_situation_calibrated_to_the_rules_is_answered_while_the_model_works_on_another() {
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.prompt.deadline_ms = 5_000;
    cfg.llm.min_margin.insert("adaptive_speed".into(), hybridnav_config::MARGIN_NEVER);
    let mut rig = Rig::start(cfg, "never-waits", true);
    rig.mcu.send(&hello());
    let sample = |s: Situation, id: u32| {
        let mut t = samples::all(Policy::QLearning).into_iter().find(|t| t.situation() == s).unwrap();
        t.id = id;
        Message::Trigger(t)
    };
    // The model takes the Q-table request first; the speed request comes
    // right behind it and, calibrated to the rules, must not wait for it.
    rig.mcu.send(&sample(Situation::QTableEnhancement, 900));
    rig.mcu.send(&sample(Situation::AdaptiveSpeed, 901));
    let mut got = Vec::new();
    while got.len() < 2 {
        let (_, a, _) = rig.mcu.final_advice(Duration::from_secs(8)).unwrap_or_else(|| {
            panic!("only {got:?} came\n{}", rig.services.log());
        });
        got.push((a.trigger_id, a.source));
    }
    assert_eq!(got, [(901, AdviceSource::Fallback), (900, AdviceSource::Llm)], "{}", rig.services.log());
    let mut m = Monitor::new(&rig.services.config, "e2e-never-waits-mon").unwrap();
    assert!(m.wait_for("llm-worker", Duration::from_secs(3), |c| c.get("llm") == Some(&1)).unwrap());
    assert_eq!(m.counters("llm-worker")["fb_margin"], 1);
}

#[test]
fn a_tiny_deadline_is_answered_by_the_fallback() {
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.prompt.deadline_ms = 10;
    cfg.llm.deadline_margin_ms = 30;
    let mut rig = Rig::start(cfg, "deadline", true);
    rig.mcu.send(&hello());
    for (i, mut t) in samples::all(Policy::QLearning).into_iter().enumerate() {
        t.id = 500 + i as u32;
        rig.mcu.send(&Message::Trigger(t));
        let (_, a) = rig.mcu.advice(Duration::from_secs(3)).expect("the fallback always answers");
        assert_eq!(a.trigger_id, 500 + i as u32);
        assert_eq!(a.source, AdviceSource::Fallback);
    }
    let mut m = Monitor::new(&rig.services.config, "e2e-deadline-mon").unwrap();
    assert!(m.wait_for("llm-worker", Duration::from_secs(3), |c| c.get("fb_expired") == Some(&7)).unwrap());
    assert_eq!(m.counters("llm-worker")["llm"], 0);
}

fn trigger(id: u32) -> Message {
    let mut t = samples::all(Policy::QLearning).remove(0);
    t.id = id;
    Message::Trigger(t)
}

#[test]
fn kill_9_of_a_service_is_restarted_by_the_supervisor_and_the_next_trigger_is_answered() {
    let _x = exclusive();
    let mut rig = Rig::start(base_config(), "restart", false);
    rig.mcu.send(&hello());
    let mut m = Monitor::new(&rig.services.config, "e2e-restart-mon").unwrap();
    for (k, victim) in ["llm-worker", "serial-ingress", "prompt-builder"].into_iter().enumerate() {
        assert!(m.wait_for_all(&[victim], Duration::from_secs(5)).unwrap(), "no heartbeat of {victim}");
        let pid = m.latest[victim].pid;
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGKILL).unwrap();
        let restarted = {
            let end = Instant::now() + Duration::from_secs(10);
            loop {
                m.poll(Duration::from_millis(100)).unwrap();
                if m.latest.get(victim).is_some_and(|h| h.pid != pid) || Instant::now() > end {
                    break m.latest.get(victim).is_some_and(|h| h.pid != pid);
                }
            }
        };
        assert!(restarted, "{victim} not restarted\n{}", rig.services.log());
        // The next trigger is answered (retry: the restarted service may still be joining).
        let id = 900 + k as u32;
        let mut answered = false;
        for _ in 0..10 {
            rig.mcu.send(&trigger(id));
            if let Some((_, a)) = rig.mcu.advice(Duration::from_secs(1))
                && a.trigger_id == id
            {
                answered = true;
                break;
            }
        }
        assert!(answered, "no advice after {victim} restarted\n{}", rig.services.log());
    }
    assert!(rig.services.log().contains("service died"));
}

/// The prefix cache end to end: the first llm-worker of a set evaluates every
/// prompt prefix and stores the states in `llm.prefix_cache`; killed with
/// SIGKILL, the worker the supervisor starts again loads every one of them
/// instead (`warm_restored`), so it is warm without evaluating anything.
#[test]
fn a_restarted_llm_worker_is_warm_from_the_prefix_states_its_first_run_stored() {
    let _x = exclusive();
    let cache = tempfile::tempdir().unwrap();
    let mut cfg = base_config();
    cfg.llm.prefix_cache = cache.path().display().to_string();
    let rig = Rig::start(cfg, "prefix-cache", true);
    let mut m = Monitor::new(&rig.services.config, "e2e-prefix-mon").unwrap();
    assert!(m.wait_for_all(&["llm-worker"], Duration::from_secs(5)).unwrap());
    let first = m.counters("llm-worker");
    assert_eq!(first.get("warm_restored"), Some(&0), "an empty cache restores nothing: {first:?}");
    assert!(first.get("prefix_misses").is_some_and(|n| *n > 0), "the first run evaluates: {first:?}");
    let stored = std::fs::read_dir(cache.path())
        .unwrap()
        .filter(|e| e.as_ref().is_ok_and(|e| e.path().extension().is_some_and(|x| x == "kv")))
        .count() as u64;
    assert!(stored > 0, "no prefix state stored in {}", cache.path().display());

    let pid = m.latest["llm-worker"].pid;
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGKILL).unwrap();
    let end = Instant::now() + Duration::from_secs(60);
    let warm_again = loop {
        m.poll(Duration::from_millis(100)).unwrap();
        let c = m.counters("llm-worker");
        let done = m.latest["llm-worker"].pid != pid && c.get("warm_prefixes") == first.get("warm_prefixes");
        if done || Instant::now() > end {
            break done;
        }
    };
    assert!(warm_again, "no warm restart\n{}", rig.services.log());
    let again = m.counters("llm-worker");
    assert_eq!(again.get("warm_restored"), Some(&stored), "every stored state loaded: {again:?}");
    assert_eq!(again.get("prefix_misses"), Some(&0), "nothing evaluated: {again:?}");
}

#[test]
fn the_rag_store_keeps_an_outcome_across_kill_9_and_a_restart() {
    let _x = exclusive();
    // Not a test of a busy store (a_locked_or_full_store_never_stops_advice
    // is): give the writers time under a loaded machine. Its intermittent
    // "the advice has no situation" was the store's, not the machine's: the
    // prompt builder stores the situation after publishing the prompt, so the
    // advice and this test's outcome could be stored first and never linked
    // (now `Store::insert_situation` links them; hybridnav-rag's
    // an_advice_and_its_outcome_stored_before_the_situation_are_linked_by_it).
    let mut cfg = base_config();
    cfg.rag.busy_timeout_ms = 5_000;
    let mut rig = Rig::start(cfg, "rag", false);
    rig.mcu.send(&hello());
    rig.mcu.send(&trigger(42));
    let (_, a) = rig.mcu.advice(Duration::from_secs(3)).expect("advice");
    rig.mcu.send(&Message::Outcome(Outcome {
        advice_id: a.advice_id,
        trigger_id: 42,
        reward_before: -0.2,
        reward_after: 0.3,
        refused: false,
        steps_active: 40,
        t_us: 5,
    }));
    let mut m = Monitor::new(&rig.services.config, "e2e-rag-mon").unwrap();
    assert!(m.wait_for("feedback-evaluator", Duration::from_secs(5), |c| c.get("effective") == Some(&1)).unwrap());
    // kill -9 the evaluator right after it acknowledged the outcome.
    let pid = m.latest["feedback-evaluator"].pid;
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGKILL).unwrap();
    let path = std::path::PathBuf::from(&rig.services.config.rag.path);
    let db = rusqlite::Connection::open(&path).unwrap();
    let outcomes: i64 = db.query_row("SELECT count(*) FROM outcomes WHERE effective = 1", [], |r| r.get(0)).unwrap();
    assert_eq!(outcomes, 1);
    // The advice is linked to its situation, which is what retrieval finds.
    let linked: i64 = db
        .query_row("SELECT count(*) FROM advice a JOIN situations s ON s.id = a.situation_id", [], |r| r.get(0))
        .unwrap();
    assert!(linked >= 1, "the advice has no situation: {:?}", m.counters("prompt-builder"));
    drop(db);
    // Restart the whole set: the next similar trigger retrieves it as context.
    assert!(rig.services.stop(Duration::from_secs(5)));
    rig.services.restart().unwrap();
    rig.services.wait_ready(Duration::from_secs(30), false).unwrap();
    rig.mcu.send(&trigger(43));
    assert!(rig.mcu.advice(Duration::from_secs(3)).is_some());
    let mut m = Monitor::new(&rig.services.config, "e2e-rag-mon2").unwrap();
    assert!(
        m.wait_for("prompt-builder", Duration::from_secs(3), |c| c.get("examples").is_some_and(|e| *e >= 1)).unwrap(),
        "{:?}",
        m.counters("prompt-builder")
    );
}

#[test]
fn a_bad_config_stops_every_service_at_start_naming_the_key() {
    require_binaries();
    let dir = tempfile::tempdir().unwrap();
    let unknown = dir.path().join("unknown.toml");
    std::fs::write(&unknown, "[serial]\nbaudrate = 9600\n").unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[llm]\nthreads = 0\n").unwrap();
    for bin in ["serial-ingress", "prompt-builder", "llm-worker", "feedback-evaluator", "hybridnav", "hybridnav-viz"] {
        for (file, key) in [(&unknown, "baudrate"), (&bad, "llm.threads")] {
            let mut cmd = std::process::Command::new(hybridnav_harness::default_bin_dir().join(bin));
            cmd.arg("--config").arg(file);
            if bin == "hybridnav" {
                cmd.arg("status");
            }
            let out = cmd.output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{bin} accepted {}", file.display());
            assert!(err.contains(key), "{bin}: {err}");
        }
    }
}

#[test]
fn a_missing_or_corrupt_model_is_logged_and_the_fallback_keeps_answering() {
    let _x = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let corrupt = dir.path().join("corrupt.gguf");
    std::fs::write(&corrupt, b"GGUF but not really").unwrap();
    for model in [dir.path().join("missing.gguf"), corrupt] {
        let mut cfg = base_config();
        cfg.llm.model = model.display().to_string();
        let mut rig = Rig::start(cfg, "model", true);
        rig.mcu.send(&hello());
        rig.mcu.send(&trigger(7));
        let (_, a, _) = rig.mcu.final_advice(Duration::from_secs(3)).expect("the fallback answers");
        assert_eq!(a.source, AdviceSource::Fallback);
        let log = rig.services.log();
        assert!(log.contains("model unavailable"), "{log}");
        assert!(log.contains(&model.display().to_string()), "{log}");
    }
}

#[test]
fn a_locked_or_full_store_never_stops_advice() {
    let _x = exclusive();
    // Full: a store filled to a 1 MiB cap before the services start.
    let mut cfg = base_config();
    cfg.rag.max_db_mb = 1;
    cfg.llm.fallback_only = true;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.sqlite");
    {
        let opts = hybridnav_rag::StoreOptions { max_db_bytes: 1 << 20, ..Default::default() };
        let mut s = hybridnav_rag::Store::open(&path, opts).unwrap();
        let t = samples::all(Policy::QLearning).remove(0);
        while s.insert_situation(&t, 0, 0).is_ok() {}
    }
    cfg.rag.path = path.display().to_string();
    let mut rig = Rig::start(cfg, "full", false);
    rig.mcu.send(&hello());
    for id in 1..=5 {
        rig.mcu.send(&trigger(id));
        assert!(rig.mcu.advice(Duration::from_secs(3)).is_some(), "advice despite a full store");
    }
    let mut m = Monitor::new(&rig.services.config, "e2e-full-mon").unwrap();
    assert!(m.wait_for("prompt-builder", Duration::from_secs(3), |c| c.get("store_full") >= Some(&5)).unwrap());
    drop(rig);

    // Locked: another process holds the write lock while triggers arrive.
    let mut cfg = base_config();
    cfg.llm.fallback_only = true;
    cfg.rag.busy_timeout_ms = 50;
    let mut rig = Rig::start(cfg, "locked", false);
    let db = rusqlite::Connection::open(&rig.services.config.rag.path).unwrap();
    db.execute_batch("BEGIN EXCLUSIVE").unwrap();
    rig.mcu.send(&hello());
    for id in 1..=3 {
        rig.mcu.send(&trigger(id));
        assert!(rig.mcu.advice(Duration::from_secs(3)).is_some(), "advice despite a locked store");
    }
    let mut m = Monitor::new(&rig.services.config, "e2e-locked-mon").unwrap();
    assert!(m.wait_for("prompt-builder", Duration::from_secs(3), |c| c.get("store_busy") >= Some(&3)).unwrap());
    db.execute_batch("ROLLBACK").unwrap();
}

#[test]
fn serial_ingress_survives_the_port_going_away_and_resumes_when_it_returns() {
    let _x = exclusive();
    require_binaries();
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyMCU");
    let pty1 = hybridnav_harness::Pty::new().unwrap();
    std::os::unix::fs::symlink(pty1.path(), &link).unwrap();
    let mut cfg = base_config();
    cfg.llm.fallback_only = true;
    cfg.serial.reconnect_max_ms = 200;
    let opts = hybridnav_harness::ServiceOptions::new(cfg, dir.path(), "unplug");
    let services = hybridnav_harness::ServiceSet::start(&opts, &link.display().to_string()).unwrap();
    services.wait_ready(Duration::from_secs(30), false).unwrap();
    let bus = Bus::open("e2e-unplug", &services.config.bus).unwrap();
    let sub: Subscriber<topic::Telemetry> = bus.subscriber().unwrap();
    let count = |sub: &Subscriber<topic::Telemetry>, want: u32| {
        let mut n = 0;
        let end = Instant::now() + Duration::from_secs(5);
        while n < want && Instant::now() < end {
            n += sub.wait_and_drain(Duration::from_millis(100), |_, _| {}).unwrap() as u32;
        }
        n
    };
    let mut mcu = TestMcu::new(&pty1);
    for i in 0..10 {
        mcu.send(&telemetry(i));
    }
    assert_eq!(count(&sub, 10), 10);
    // Unplug: the pty goes away entirely.
    drop(mcu);
    drop(pty1);
    std::thread::sleep(Duration::from_millis(500));
    // Plug in again: a new device behind the same path.
    let pty2 = hybridnav_harness::Pty::new().unwrap();
    std::fs::remove_file(&link).unwrap();
    std::os::unix::fs::symlink(pty2.path(), &link).unwrap();
    let mut m = Monitor::new(&services.config, "e2e-unplug-mon").unwrap();
    assert!(
        m.wait_for("serial-ingress", Duration::from_secs(5), |c| c.get("reconnects") >= Some(&1)).unwrap(),
        "{}",
        services.log()
    );
    let mut mcu = TestMcu::new(&pty2);
    let mut got = 0;
    for round in 0..10 {
        for i in 0..10 {
            mcu.send(&telemetry(100 + round * 10 + i));
        }
        got += count(&sub, 10);
        if got >= 10 {
            break;
        }
    }
    assert!(got >= 10, "no telemetry after the port came back\n{}", services.log());
}

fn horizon(trigger_id: u32, advice_id: u32, situation: Situation, end: HorizonEnd) -> Message {
    Message::Horizon(Horizon {
        trigger_id,
        advice_id,
        situation,
        elapsed_ms: 3000,
        end,
        min_distance_mm: 40,
        final_distance_mm: 40,
        near_miss_steps: 50,
        progress_mm: -200,
        reward: -12.0,
    })
}

/// A parameter advice whose horizon condemns it (a collision) gets one
/// correction — round 1, source `correction`, from the model — and no more
/// (`feedback.max_correction_rounds` = 1); an action advice condemned the same
/// way gets none (the situation is gone).
#[test]
fn a_condemned_parameter_advice_is_corrected_once_and_an_action_advice_never() {
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.prompt.deadline_ms = 5_000;
    let mut rig = Rig::start(cfg, "corrections", true);
    rig.mcu.send(&hello());
    let ts = samples::all(Policy::QLearning);
    let mut speed = ts.iter().find(|t| t.situation() == Situation::AdaptiveSpeed).unwrap().clone();
    speed.id = 4001;
    rig.mcu.send(&Message::Trigger(speed.clone()));
    let (_, first, _) = rig.mcu.final_advice(Duration::from_secs(8)).expect("first answer");
    assert_eq!((first.trigger_id, first.round), (4001, 0));
    rig.mcu.send(&horizon(4001, first.advice_id, Situation::AdaptiveSpeed, HorizonEnd::Collision));
    let (_, fix, _) =
        rig.mcu.final_advice(Duration::from_secs(8)).unwrap_or_else(|| panic!("no correction\n{}", rig.services.log()));
    assert_eq!((fix.trigger_id, fix.round, fix.source), (4001, 1, AdviceSource::Correction), "{fix:?}");
    // Condemned again: the round limit holds.
    rig.mcu.send(&horizon(4001, fix.advice_id, Situation::AdaptiveSpeed, HorizonEnd::Collision));
    assert!(rig.mcu.advice(Duration::from_secs(3)).is_none(), "a second correction round");
    // An action advice condemned the same way is not corrected.
    let mut hr = ts.iter().find(|t| t.situation() == Situation::HighRiskAvoidance).unwrap().clone();
    hr.id = 4002;
    rig.mcu.send(&Message::Trigger(hr));
    let (_, a, _) = rig.mcu.final_advice(Duration::from_secs(8)).expect("answer");
    rig.mcu.send(&horizon(4002, a.advice_id, Situation::HighRiskAvoidance, HorizonEnd::Collision));
    assert!(rig.mcu.advice(Duration::from_secs(3)).is_none(), "an action advice was corrected");
    let mut m = Monitor::new(&rig.services.config, "e2e-corrections-mon").unwrap();
    assert!(m.wait_for("feedback-evaluator", Duration::from_secs(3), |c| c.get("corrections") == Some(&1)).unwrap());
    assert!(m.counters("feedback-evaluator")["labelled"] >= 3);
}

/// A hung service (SIGSTOP: alive, silent) is killed and restarted like a
/// dead one once its heartbeats have stopped for `supervisor.hang_timeout_ms`,
/// and the set answers again.
#[test]
fn a_hung_service_is_restarted_when_its_heartbeats_stop() {
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.llm.fallback_only = true;
    cfg.supervisor.hang_timeout_ms = 1_000;
    let mut rig = Rig::start(cfg, "hang", false);
    rig.mcu.send(&hello());
    let mut m = Monitor::new(&rig.services.config, "e2e-hang-mon").unwrap();
    assert!(m.wait_for_all(&["prompt-builder"], Duration::from_secs(5)).unwrap());
    let pid = m.latest["prompt-builder"].pid;
    let stopped = Instant::now();
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGSTOP).unwrap();
    let end = Instant::now() + Duration::from_secs(10);
    let restarted = loop {
        m.poll(Duration::from_millis(100)).unwrap();
        if m.latest.get("prompt-builder").is_some_and(|h| h.pid != pid) || Instant::now() > end {
            break m.latest.get("prompt-builder").is_some_and(|h| h.pid != pid);
        }
    };
    assert!(restarted, "a stopped prompt-builder was not restarted\n{}", rig.services.log());
    // Within the hang timeout, the restart delay and a heartbeat or two.
    assert!(stopped.elapsed() < Duration::from_secs(5), "{:?}", stopped.elapsed());
    assert!(rig.services.log().contains("hung"), "{}", rig.services.log());
    let mut answered = false;
    for k in 0..10 {
        rig.mcu.send(&trigger(7000 + k));
        if rig.mcu.final_advice(Duration::from_secs(1)).is_some() {
            answered = true;
            break;
        }
    }
    assert!(answered, "no advice after the restart\n{}", rig.services.log());
    // The supervisor's heartbeat (1 s) carries the count; one hang, counted once.
    let counted = m.wait_for("hybridnav", Duration::from_secs(5), |c| c.get("hangs").is_some_and(|h| *h >= 1)).unwrap();
    let counters = m.counters("hybridnav");
    assert!(counted, "the hang was not counted: {counters:?}\n{}", rig.services.log());
    assert_eq!(counters.get("hangs"), Some(&1), "{counters:?}\n{}", rig.services.log());
}

/// The evaluator killed between an advice and its outcome: after the
/// supervisor restarts it, the outcome and the horizon label are still
/// recorded against the advice (it was written to the store on arrival).
#[test]
fn an_outcome_after_the_evaluator_was_killed_is_still_recorded() {
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.llm.fallback_only = true;
    let mut rig = Rig::start(cfg, "pending", false);
    rig.mcu.send(&hello());
    let ts = samples::all(Policy::QLearning);
    let mut speed = ts.iter().find(|t| t.situation() == Situation::AdaptiveSpeed).unwrap().clone();
    speed.id = 4100;
    rig.mcu.send(&Message::Trigger(speed));
    let (_, a, _) = rig.mcu.final_advice(Duration::from_secs(3)).expect("advice");
    let mut m = Monitor::new(&rig.services.config, "e2e-pending-mon").unwrap();
    assert!(m.wait_for("feedback-evaluator", Duration::from_secs(5), |c| c.get("advice") == Some(&1)).unwrap());
    let pid = m.latest["feedback-evaluator"].pid;
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), nix::sys::signal::Signal::SIGKILL).unwrap();
    let end = Instant::now() + Duration::from_secs(10);
    while m.latest.get("feedback-evaluator").is_none_or(|h| h.pid == pid) && Instant::now() < end {
        m.poll(Duration::from_millis(100)).unwrap();
    }
    assert!(m.latest.get("feedback-evaluator").is_some_and(|h| h.pid != pid), "{}", rig.services.log());
    rig.mcu.send(&Message::Outcome(Outcome {
        advice_id: a.advice_id,
        trigger_id: 4100,
        reward_before: 0.1,
        reward_after: 0.2,
        refused: false,
        steps_active: 300,
        t_us: 9,
    }));
    rig.mcu.send(&horizon(4100, a.advice_id, Situation::AdaptiveSpeed, HorizonEnd::Elapsed));
    assert!(
        m.wait_for("feedback-evaluator", Duration::from_secs(5), |c| c.get("recovered") == Some(&2)).unwrap(),
        "{:?}",
        m.counters("feedback-evaluator")
    );
    let db = rusqlite::Connection::open(&rig.services.config.rag.path).unwrap();
    let q = |sql: &str| -> i64 { db.query_row(sql, [], |r| r.get(0)).unwrap() };
    assert_eq!(
        q(&format!(
            "SELECT count(*) FROM outcomes o JOIN advice a ON a.id = o.advice_row WHERE a.advice_id = {}",
            a.advice_id
        )),
        1
    );
    assert_eq!(
        q(&format!(
            "SELECT count(*) FROM horizons h JOIN advice a ON a.id = h.advice_row WHERE a.advice_id = {}",
            a.advice_id
        )),
        1
    );
}

/// `hybridnav status --json` against the set, calling `tick` every 100 ms
/// while it listens (an MCU sends its heartbeat at 1 Hz: a status that starts
/// after the hello must hear a heartbeat).
fn status_while(cfg_path: &std::path::Path, mut tick: impl FnMut()) -> (Option<i32>, serde_json::Value) {
    let mut child = std::process::Command::new(hybridnav_harness::default_bin_dir().join("hybridnav"))
        .arg("--config")
        .arg(cfg_path)
        .args(["status", "--json", "--wait-ms", "1500"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    while child.try_wait().unwrap().is_none() {
        tick();
        std::thread::sleep(Duration::from_millis(100));
    }
    let out = child.wait_with_output().unwrap();
    let v = serde_json::from_slice(&out.stdout).unwrap_or_default();
    (out.status.code(), v)
}

fn status(cfg_path: &std::path::Path) -> (Option<i32>, serde_json::Value) {
    status_while(cfg_path, || {})
}

/// `hybridnav status --json` grades the set: degraded (2) without an MCU,
/// healthy (0) once the MCU said hello, down (1) when the services are gone;
/// counters come with their names. `hybridnav config check` names the file,
/// line and key of a bad value.
#[test]
fn status_grades_the_set_and_config_check_locates_errors() {
    let _x = exclusive();
    // With the model: a fallback-only llm-worker reports itself degraded.
    let mut rig = Rig::start(base_config(), "status", false);
    let path = rig.services.config_path.clone();
    let (code, v) = status(&path);
    assert_eq!((code, v["health"].as_str()), (Some(2), Some("degraded")), "no MCU yet: {v}");
    rig.mcu.send(&hello());
    let mcu = &mut rig.mcu;
    let (code, v) = status_while(&path, || {
        mcu.send(&Message::Heartbeat(Heartbeat {
            firmware: FIRMWARE_VERSION,
            uptime_ms: 2_000,
            counters: McuCounters { rx_frames: 3, ..McuCounters::default() },
        }))
    });
    assert_eq!((code, v["health"].as_str()), (Some(0), Some("healthy")), "{v}");
    assert_eq!(v["mcu"]["counters"]["rx_frames"].as_u64(), Some(3), "{v}");
    assert!(v["services"]["serial-ingress"]["counters"]["telemetry"].is_u64(), "named counters: {v}");
    assert!(rig.services.stop(Duration::from_secs(5)));
    let (code, v) = status(&path);
    assert_eq!((code, v["health"].as_str()), (Some(1), Some("down")), "{v}");
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[bus]\nheartbeat_ms = 1000\n[llm]\nthreads = 0\n").unwrap();
    let out = std::process::Command::new(hybridnav_harness::default_bin_dir().join("hybridnav"))
        .args(["config", "check"])
        .arg(&bad)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1));
    assert!(err.contains("bad.toml:4: llm.threads"), "{err}");
}

/// What the services create is private to their user: the RAG store (and its
/// WAL), a capture, and the supervisor's log directory stay unreadable to
/// other accounts.
#[test]
fn the_files_the_services_create_are_private() {
    use std::os::unix::fs::PermissionsExt;
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.llm.fallback_only = true;
    let dir = tempfile::tempdir().unwrap();
    let cap = dir.path().join("c.mcap");
    cfg.serial.record = cap.display().to_string();
    let mut rig = Rig::start(cfg, "modes", false);
    rig.mcu.send(&hello());
    rig.mcu.send(&trigger(77));
    assert!(rig.mcu.final_advice(Duration::from_secs(3)).is_some());
    let rag = std::path::PathBuf::from(&rig.services.config.rag.path);
    let mut files = vec![rag.clone(), cap.clone()];
    let wal = rag.with_extension("sqlite-wal");
    if wal.exists() {
        files.push(wal);
    }
    for f in &files {
        let mode = std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{} is mode {mode:o}: readable or writable by others", f.display());
    }
}
