//! Same seed, same non-LLM method: the same numbers, bit for bit; another seed:
//! other numbers.

mod common;

fn run(method: &str, seed: u64, dir: &std::path::Path) -> serde_json::Value {
    let seed = seed.to_string();
    let args = ["--map", "loadgen/maps/barn-dev/barn_31.yaml", "--method", method, "--scenario", "dynamic"];
    let run = ["--episodes", "3", "--train-episodes", "20", "--timeout-s", "30", "--seed", &seed];
    let mut v = common::sim_report(dir, &format!("{method}-{seed}"), &[&args[..], &run[..]].concat());
    // Wall-clock measurements differ run to run by nature; everything else must not.
    let o = v.as_object_mut().unwrap();
    o.remove("timing");
    o.remove("latency_us");
    v
}

#[test]
fn same_seed_same_numbers_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    for method in ["q", "dqn"] {
        let a = run(method, 5, dir.path());
        let b = run(method, 5, dir.path());
        assert_eq!(a, b, "{method}: two runs with seed 5 differ");
        let c = run(method, 6, dir.path());
        assert_ne!(a["per_episode"], c["per_episode"], "{method}: seed 6 gave seed 5's episodes");
    }
}
