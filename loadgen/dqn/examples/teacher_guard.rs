//! How the hand-set network drives with and without the teacher's side guard
//! (`loadgen train-dqn --teacher-guard-mm`), on generated BARN-style worlds,
//! static and dynamic: the sweep that chose the guard's distance, on training
//! worlds only.
//!
//! Run: `cargo run --release -p hybridnav-dqn --example teacher_guard -- FIRST_SEED WORLDS EPISODES GUARD_MM...`
//! (e.g. `1000 60 5 0 200 300 400 500 600`: the worlds of seeds 1000–1059,
//! which `train-dqn` trains on, 5 episodes each per scenario).
use hybridnav_dqn::{DriveCounts, drive};
use hybridnav_firmware::dqn::REACTIVE_BLOB;
use hybridnav_sim::{Scenario, World};
use std::sync::Arc;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<u64> = std::env::args().skip(1).map(|a| a.parse()).collect::<Result<_, _>>()?;
    let [first, count, episodes, guards @ ..] = args.as_slice() else {
        return Err("usage: teacher_guard FIRST_SEED WORLDS EPISODES GUARD_MM...".into());
    };
    println!("| guard (mm) | scenario | success | static contact | mover contact | timeout |");
    println!("|---|---|---|---|---|---|");
    for &g in guards {
        let guard_mm = u16::try_from(g)?;
        for scenario in [Scenario::Static, Scenario::Dynamic] {
            let mut worlds = Vec::new();
            for seed in *first..first + count {
                let w = hybridnav_sim::generate::barn_like(seed)?;
                let sg = w.start_goal;
                worlds.push(World::new(Arc::new(w.grid), sg.start, sg.goal, scenario, seed)?);
            }
            let c: DriveCounts = drive(REACTIVE_BLOB, guard_mm, &mut worlds, *episodes as usize, 7, 60.0)?;
            let pct = |n: usize| 100.0 * n as f64 / c.episodes.max(1) as f64;
            println!(
                "| {guard_mm} | {scenario:?} | {:.1} % | {:.1} % | {:.1} % | {:.1} % |",
                pct(c.successes),
                pct(c.static_contacts),
                pct(c.mover_contacts),
                pct(c.timeouts)
            );
        }
    }
    Ok(())
}
