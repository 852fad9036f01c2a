//! The advice oracle end to end: a simulated run with the real services (the
//! rule-based advisor answering) labels every trigger with counterfactual
//! rollouts of every candidate answer; with the model answering, the
//! triggers it answered are also scored as the robot got them.

use hybridnav_e2e::{exclusive, require_binaries, root};
use std::process::Command;

/// `loadgen sim --oracle` on barn_241 (seed 3) with `method`, `scenario` and
/// `episodes`, writing `dir/decisions.jsonl`: its decision records, and its
/// report.
fn labelled_run(
    dir: &std::path::Path,
    method: &str,
    scenario: &str,
    episodes: &str,
) -> (Vec<serde_json::Value>, serde_json::Value) {
    let out = dir.join("decisions.jsonl");
    let report = dir.join("r.json");
    let run = Command::new(hybridnav_harness::default_bin_dir().join("loadgen"))
        .current_dir(root())
        .args(["sim", "--map", "loadgen/maps/barn-dev/barn_241.yaml", "--scenario", scenario])
        .args(["--method", method, "--episodes", episodes, "--seed", "3", "--oracle", "--decisions"])
        .arg(&out)
        .arg("--report-json")
        .arg(&report)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let lines = std::fs::read_to_string(&out).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    (lines, serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap())
}

#[test]
fn every_trigger_of_a_simulated_run_is_labelled_by_the_oracle() {
    let _x = exclusive();
    require_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let (lines, r) = labelled_run(tmp.path(), "q-rules", "dynamic", "2");
    let out = tmp.path().join("decisions.jsonl");
    let loadgen = hybridnav_harness::default_bin_dir().join("loadgen");
    assert!(lines.len() >= 3, "too few triggers to check: {}", lines.len());
    let mut labelled = 0;
    for d in &lines {
        let Some(o) = d["oracle"].as_object() else { continue };
        labelled += 1;
        let cands = o["candidates"].as_array().unwrap();
        assert!(!cands.is_empty(), "{d}");
        let best = o["best_score"].as_f64().unwrap();
        assert!(cands.iter().all(|c| c["score"].as_f64().unwrap() <= best + 1e-6), "{d}");
        assert!(cands.iter().any(|c| c["advice"] == o["best"]), "{d}");
        // The rules answered everything: their answer is a candidate, so its
        // regret is known and never negative.
        let rules = d["rules_advice"].as_str().unwrap();
        let r = cands.iter().find(|c| c["advice"] == rules).unwrap_or_else(|| panic!("{rules} not a candidate: {d}"));
        assert!(best - r["score"].as_f64().unwrap() >= -1e-6);
        assert!(d["good"].is_boolean(), "every trigger gets its horizon label: {d}");
    }
    // A trigger in the last steps of an episode may end with it before its
    // rollouts can run; every other one is labelled.
    assert!(labelled + 2 >= lines.len(), "{labelled} of {}", lines.len());
    // `loadgen oracle` reads the file back: the counts, and one row per
    // situation with labelled decisions, giving how many.
    let sum = Command::new(&loadgen).arg("oracle").arg(&out).output().unwrap();
    let text = String::from_utf8_lossy(&sum.stdout);
    assert!(sum.status.success(), "{text}{}", String::from_utf8_lossy(&sum.stderr));
    assert!(text.starts_with(&format!("{} decisions, {labelled} oracle-labelled", lines.len())), "{text}");
    let mut per: std::collections::BTreeMap<&str, usize> = Default::default();
    for d in lines.iter().filter(|d| d["oracle"].is_object()) {
        *per.entry(d["situation"].as_str().unwrap()).or_default() += 1;
    }
    for (s, n) in &per {
        assert!(text.lines().any(|l| l.starts_with(&format!("| {s} | {n} |"))), "{s}: {n} labelled, not in\n{text}");
    }
    let by = r["advice_by_situation"].as_object().unwrap();
    assert!(by.values().any(|s| s["oracle"]["rules"]["n"].as_u64().unwrap_or(0) > 0), "{r}");
}

/// With the model answering, every trigger it answered also gets the score
/// of what the robot got (`model_delivered`: the rules' provisional answer,
/// then the model's, each at the step it arrived), and no other trigger does.
/// Fails if the sim stops recording what reached the controller, or the
/// labels stop replaying it.
#[test]
fn the_triggers_the_model_answered_are_scored_as_the_robot_got_them() {
    let _x = exclusive();
    require_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let (lines, _) = labelled_run(tmp.path(), "q-llm", "static", "1");
    let labelled: Vec<&serde_json::Value> = lines.iter().filter(|d| d["oracle"].is_object()).collect();
    let answered = labelled.iter().filter(|d| d["model_advice"].is_string()).count();
    assert!(answered >= 3, "the model answered {answered} labelled triggers of {}: too few to check", lines.len());
    let mut replayed = 0;
    for d in &labelled {
        let delivered = d["oracle"]["model_delivered"].as_f64();
        assert_eq!(delivered.is_some(), d["model_advice"].is_string(), "{d}");
        // Where nothing else reached the robot within the horizon, the replay
        // of what it got is the run itself: the same horizon score, and not
        // the score of no advice at all (what an empty replay would give).
        if let (Some(x), Some(actual)) = (delivered, d["score"].as_f64()) {
            let none = d["oracle"]["no_advice_score"].as_f64().unwrap();
            replayed += usize::from((x - actual).abs() < 1e-3 && (x - none).abs() > 1e-3);
        }
    }
    assert!(replayed >= 1, "no delivered score reproduces its own run: {labelled:#?}");
}

/// The committed labelled set (training-map decisions of the full experiment,
/// `make experiment`, in `docs/results/decisions/`) stays readable by the
/// current `loadgen oracle`: every line parses and every labelled decision is
/// counted, so a change of the record format cannot silently orphan it.
#[test]
fn the_committed_labelled_set_reads_back() {
    require_binaries();
    let dir = root().join("docs/results/decisions");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with("-calibration.jsonl"))
        .collect();
    files.sort();
    assert!(files.len() >= 4, "{files:?}");
    let labelled: usize = files
        .iter()
        .map(|f| {
            std::fs::read_to_string(f)
                .unwrap()
                .lines()
                .filter(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["oracle"].is_object())
                .count()
        })
        .sum();
    assert!(labelled > 100, "{labelled}");
    let out = Command::new(hybridnav_harness::default_bin_dir().join("loadgen"))
        .arg("oracle")
        .args(&files)
        .arg("--calibrate")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains(&format!(", {labelled} oracle-labelled")), "{text}");
    assert!(text.contains("| adaptive_speed |") && text.contains("| threshold |"), "{text}");
}

/// The pooled training-map labels of docs/experiment.md (*Sixteen thousand
/// labels*) read back through `loadgen oracle`, and say what the docs say:
/// "never" the model in every situation with enough labels, under both
/// calibration rules, while answer by answer some kinds of override gain on
/// the maps they were not chosen on. Fails if the record format orphans
/// the committed file, if the calibration lets the model through on them,
/// or if the leave-one-map-out test can no longer keep anything.
#[test]
fn the_pooled_labels_keep_the_rules_in_every_situation() {
    require_binaries();
    let tmp = tempfile::tempdir().unwrap();
    let gz = root().join("docs/results/s32-pooled-labels/labels-static.jsonl.gz");
    let unzipped = Command::new("gunzip").arg("-c").arg(&gz).output().unwrap();
    assert!(unzipped.status.success(), "{}: {}", gz.display(), String::from_utf8_lossy(&unzipped.stderr));
    let file = tmp.path().join("static.jsonl");
    std::fs::write(&file, &unzipped.stdout).unwrap();
    let lines = unzipped.stdout.iter().filter(|b| **b == b'\n').count();
    for rule in ["in-sample", "leave-one-map-out"] {
        let out = Command::new(hybridnav_harness::default_bin_dir().join("loadgen"))
            .arg("oracle")
            .arg(&file)
            .args(["--calibrate", "--by-answer", "--calibration-score", "delivered", "--calibration-rule", rule])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
        assert!(text.starts_with(&format!("{lines} decisions, {lines} oracle-labelled")), "{text}");
        let calibration: Vec<&str> = text
            .lines()
            .skip_while(|l| !l.starts_with("| situation | labelled | model ≠ rules"))
            .skip(2)
            .take_while(|l| l.starts_with("| "))
            .collect();
        assert_eq!(calibration.len(), 6, "{text}");
        assert!(calibration.iter().all(|l| l.contains("| never |")), "{rule}: {calibration:#?}");
        assert!(text.contains("46 kinds of override") && text.contains(", 3 held out"), "{text}");
    }
}

/// `loadgen sim --oracle-advisor`: every trigger the controller sends is
/// answered by the oracle (the services still answer, and are counted, but
/// their answers are not driven). Fails if the oracle's answer is not
/// computed or not queued for a trigger.
#[test]
fn the_oracle_as_the_advisor_answers_every_trigger() {
    require_binaries();
    let _x = exclusive();
    let dir = tempfile::tempdir().unwrap();
    let report = dir.path().join("r.json");
    let run = Command::new(hybridnav_harness::default_bin_dir().join("loadgen"))
        .current_dir(root())
        .args(["sim", "--map", "loadgen/maps/barn-dev/barn_241.yaml", "--scenario", "dynamic"])
        .args(["--method", "q-rules", "--episodes", "2", "--seed", "3", "--oracle-advisor", "--report-json"])
        .arg(&report)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let (triggers, oracle) = (r["triggers"].as_u64().unwrap(), r["advice_oracle"].as_u64().unwrap());
    assert!(triggers > 0, "{r:#}");
    assert_eq!(oracle, triggers, "{r:#}");
    assert!(r["advice_received"].as_u64().unwrap() > 0, "the services still answer: {r:#}");
}
