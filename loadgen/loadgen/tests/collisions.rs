//! What a collision hit, as `loadgen sim` reports it per episode: a dynamic
//! run whose collisions include an obstacle and a mover reports each with its
//! kind, the closest reading before it and — movers only — the mover's bearing;
//! episodes that did not collide carry none of them.

use std::process::Command;

fn episodes(scenario: &str, dir: &std::path::Path) -> Vec<serde_json::Value> {
    let report = dir.join(format!("{scenario}.json"));
    let table = dir.join(format!("{scenario}.bin"));
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    // Seed 5 on barn_91 with a barely trained table: seven obstacle hits and
    // one mover in the dynamic scenario (fixed by the seed, see determinism.rs).
    let out = Command::new(env!("CARGO_BIN_EXE_loadgen"))
        .current_dir(&root)
        .args(["sim", "--map", "loadgen/maps/barn-dev/barn_91.yaml", "--method", "q", "--scenario", scenario])
        .args(["--episodes", "8", "--train-episodes", "20", "--timeout-s", "60", "--seed", "5"])
        .arg("--q-table")
        .arg(&table)
        .arg("--report-json")
        .arg(&report)
        .output()
        .expect("run loadgen");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    v["per_episode"].as_array().unwrap().clone()
}

#[test]
fn a_collision_says_what_it_hit_and_where_a_mover_came_from() {
    let dir = tempfile::tempdir().unwrap();
    let eps = episodes("dynamic", dir.path());
    let (mut obstacles, mut movers) = (0, 0);
    for e in &eps {
        if e["outcome"] != "collision" {
            assert!(e["hit"].is_null() && e["closest_seen_mm"].is_null() && e["hit_bearing_deg"].is_null(), "{e}");
            continue;
        }
        assert!(e["closest_seen_mm"].is_u64(), "a collision keeps the closest reading before it: {e}");
        match e["hit"].as_str() {
            Some("obstacle") => {
                obstacles += 1;
                assert!(e["hit_bearing_deg"].is_null(), "{e}");
            }
            Some("mover") => {
                movers += 1;
                let b = e["hit_bearing_deg"].as_f64().unwrap_or_else(|| panic!("a mover hit has a bearing: {e}"));
                assert!((-180.0..=180.0).contains(&b), "{e}");
            }
            other => panic!("collision hit {other:?}: {e}"),
        }
    }
    assert!(
        obstacles > 0 && movers > 0,
        "the run must hit both kinds to test them: {obstacles} obstacles, {movers} movers"
    );
    // Without movers nothing can be hit but the map.
    let still = episodes("static", dir.path());
    assert!(still.iter().all(|e| e["hit"] != "mover"), "{still:?}");
    assert!(still.iter().any(|e| e["hit"] == "obstacle"), "{still:?}");
}
