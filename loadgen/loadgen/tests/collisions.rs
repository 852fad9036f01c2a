//! What a collision hit, as `loadgen sim` reports it per episode: a dynamic
//! run whose collisions include an obstacle and a mover reports each with its
//! kind, the closest reading before it and — movers only — the mover's bearing;
//! episodes that did not collide carry none of them.

mod common;

fn episodes(scenario: &str, dir: &std::path::Path) -> Vec<serde_json::Value> {
    // Seed 5 on barn_91 with a barely trained table: seven obstacle hits and
    // one mover in the dynamic scenario (fixed by the seed, see determinism.rs).
    let args = ["--map", "loadgen/maps/barn-dev/barn_91.yaml", "--method", "q", "--scenario", scenario];
    let run = ["--episodes", "8", "--train-episodes", "20", "--timeout-s", "60", "--seed", "5"];
    let v = common::sim_report(dir, scenario, &[&args[..], &run[..]].concat());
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
    // Every dynamic episode above collided; the static run has one that did
    // not (a timeout), and it carries none of the collision fields.
    let ended_otherwise: Vec<_> = still.iter().filter(|e| e["outcome"] != "collision").collect();
    assert!(!ended_otherwise.is_empty(), "the run must end an episode otherwise to test it: {still:?}");
    for e in ended_otherwise {
        assert!(e["hit"].is_null() && e["closest_seen_mm"].is_null() && e["hit_bearing_deg"].is_null(), "{e}");
    }
}
