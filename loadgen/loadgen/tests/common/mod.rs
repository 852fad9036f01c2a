//! What the integration tests share: one `loadgen sim` run and its JSON report.

use std::path::Path;
use std::process::Command;

/// Runs `loadgen sim ARGS --q-table DIR/NAME.bin --report-json DIR/NAME.json`
/// from the repository root (a fresh table: any old one is removed first) and
/// returns the report; fails the test if the run fails.
pub fn sim_report(dir: &Path, name: &str, args: &[&str]) -> serde_json::Value {
    let report = dir.join(format!("{name}.json"));
    let table = dir.join(format!("{name}.bin"));
    let _ = std::fs::remove_file(&table);
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out = Command::new(env!("CARGO_BIN_EXE_loadgen"))
        .current_dir(&root)
        .arg("sim")
        .args(args)
        .arg("--q-table")
        .arg(&table)
        .arg("--report-json")
        .arg(&report)
        .output()
        .expect("run loadgen");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap()
}
