//! The simulated world's 10 ms step on a BARN map (`World::sense` +
//! `World::step`), alone and with the firmware's `Controller::step` in the loop
//! — what bounds how fast `loadgen sim` runs the non-LLM methods.
//!
//! Run: `cargo bench -p hybridnav-benches --bench sim`.
use criterion::{Criterion, criterion_group, criterion_main};
use hybridnav_firmware::{Controller, ControllerConfig, MotorCommand, PolicyKind};
use hybridnav_sim::{OccupancyGrid, Scenario, StartGoal, World};
use std::hint::black_box;
use std::path::Path;
use std::sync::Arc;

fn world(scenario: Scenario) -> World {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../loadgen/maps/barn-dev");
    let map = Arc::new(OccupancyGrid::load(&dir.join("barn_31.yaml")).expect("map"));
    let sg = StartGoal::load(&dir.join("barn_31.start_goal")).expect("start/goal");
    World::new(map, sg.start, sg.goal, scenario, 7).expect("world")
}

fn sim(c: &mut Criterion) {
    for scenario in [Scenario::Static, Scenario::Dynamic] {
        let mut w = world(scenario);
        let mut k = 0u64;
        c.bench_function(&format!("world sense+step ({scenario:?})"), |b| {
            b.iter(|| {
                k += 1;
                black_box(w.sense());
                let cmd = if k % 400 < 300 {
                    MotorCommand { left: 1.0, right: 1.0 }
                } else {
                    MotorCommand { left: 0.3, right: 1.0 }
                };
                if w.step(cmd, 0.01).end().is_some() {
                    w.reset(k);
                }
            })
        });
        let mut w = world(scenario);
        let mut ctl = Controller::new(ControllerConfig::default(), PolicyKind::QLearning, 7);
        let mut t = 0u64;
        c.bench_function(&format!("world + controller step ({scenario:?})"), |b| {
            b.iter(|| {
                t += 10_000;
                let r = w.sense();
                let motor = ctl.step(&r, t).motor;
                if let Some(end) = w.step(motor, 0.01).end() {
                    black_box(ctl.end_episode(end, t));
                    w.reset(t);
                }
            })
        });
    }
}

criterion_group!(benches, sim);
criterion_main!(benches);
