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
