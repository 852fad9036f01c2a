//! The world end to end: determinism, resets, goal fix, end rules, and the real
//! firmware controller driving in a BARN map.

use core::f64::consts::{FRAC_PI_2, PI};
use hybridnav_firmware::{Controller, ControllerConfig, EpisodeEnd, MotorCommand, PolicyKind, Readings};
use hybridnav_sim::collision::Contact;
use hybridnav_sim::map::OccupancyGrid;
use hybridnav_sim::metrics::Outcome;
use hybridnav_sim::movers::DEFAULT_MOVER_COUNT;
use hybridnav_sim::world::{GOAL_TOLERANCE_M, TIMEOUT_S, episode_seed};
use hybridnav_sim::{Point, Pose, Scenario, StartGoal, World, WorldConfig};
use std::path::Path;
use std::sync::Arc;

const DT: f64 = 0.01;
const FORWARD: MotorCommand = MotorCommand { left: 1.0, right: 1.0 };

fn barn(n: u32) -> (Arc<OccupancyGrid>, StartGoal) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../maps/barn-dev");
    let g = OccupancyGrid::load(&dir.join(format!("barn_{n}.yaml"))).unwrap();
    let sg = StartGoal::load(&dir.join(format!("barn_{n}.start_goal"))).unwrap();
    (Arc::new(g), sg)
}

fn open_field() -> OccupancyGrid {
    let rows: Vec<String> = (0..100).map(|_| ".".repeat(100)).collect();
    let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
    OccupancyGrid::from_ascii(&refs, 0.05, Point::new(0.0, 0.0)).unwrap()
}

/// Runs the real controller for `steps` steps; returns a bit-exact trace.
fn trace(world: &mut World, steps: usize, seed: u64) -> Vec<(u64, u64, u64, Readings)> {
    let mut ctl = Controller::new(ControllerConfig::default(), PolicyKind::QLearning, seed);
    let mut out = Vec::with_capacity(steps);
    for k in 0..steps {
        let readings = world.sense();
        let motor = ctl.step(&readings, (k as u64 + 1) * 10_000).motor;
        let r = world.step(motor, DT);
        let p = world.pose();
        out.push((p.x.to_bits(), p.y.to_bits(), p.theta.to_bits(), readings));
        if r.end().is_some() {
            break;
        }
    }
    out
}

#[test]
fn same_seed_same_episode_bit_for_bit() {
    let (map, sg) = barn(61);
    let run = |seed| {
        let mut w = World::new(map.clone(), sg.start, sg.goal, Scenario::Dynamic, seed).unwrap();
        let t = trace(&mut w, 3000, 5);
        let movers: Vec<(u64, u64)> =
            w.movers().iter().map(|m| (m.position().x.to_bits(), m.position().y.to_bits())).collect();
        (t, movers)
    };
    let a = run(17);
    assert!(a.0.len() > 10);
    assert_eq!(a, run(17));
    assert_ne!(a, run(18));
}

#[test]
fn reset_replays_the_episode() {
    let (map, sg) = barn(1);
    let mut w = World::new(map.clone(), sg.start, sg.goal, Scenario::Dynamic, episode_seed(99, 0)).unwrap();
    let first = trace(&mut w, 1500, 3);
    w.reset(episode_seed(99, 1));
    let second = trace(&mut w, 1500, 3);
    assert_ne!(first, second, "another episode seed, other movers and noise");
    w.reset(episode_seed(99, 0));
    assert_eq!(w.time_s(), 0.0);
    assert_eq!(w.pose(), sg.start);
    assert_eq!(trace(&mut w, 1500, 3), first);
    let fresh = World::new(map, sg.start, sg.goal, Scenario::Dynamic, 99).unwrap();
    assert_eq!(fresh.seed(), 99);
    assert_eq!(episode_seed(99, 0), 99);
    assert_eq!(episode_seed(99, 3), 99 ^ 3);
}

#[test]
fn scenarios_and_reference() {
    let (map, sg) = barn(121);
    let s = World::new(map.clone(), sg.start, sg.goal, Scenario::Static, 1).unwrap();
    assert!(s.movers().is_empty());
    let d = World::new(map, sg.start, sg.goal, Scenario::Dynamic, 1).unwrap();
    assert_eq!(d.movers().len(), DEFAULT_MOVER_COUNT);
    let t_opt = d.optimal_time_s().unwrap();
    assert!(t_opt > 10.0 / 0.3 - 1e-9 && t_opt < 14.0 / 0.3, "{t_opt}");
    assert_eq!(d.tracker().finish(Outcome::Success).optimal_time_s, Some(t_opt));
}

#[test]
fn goal_fix_from_the_true_pose() {
    let mut w =
        World::new(open_field(), Pose::new(1.0, 1.0, FRAC_PI_2), Point::new(1.0, 4.0), Scenario::Static, 1).unwrap();
    let fix = w.sense().goal.unwrap();
    assert!(fix.bearing_rad.abs() < 1e-6 && (fix.distance_m - 3.0).abs() < 1e-6, "{fix:?}");
    // Goal to the left (+) and behind-right (−).
    let mut w = World::new(open_field(), Pose::new(1.0, 1.0, 0.0), Point::new(1.0, 4.0), Scenario::Static, 1).unwrap();
    assert!((w.sense().goal.unwrap().bearing_rad - FRAC_PI_2 as f32).abs() < 1e-6);
    let w =
        World::new(open_field(), Pose::new(1.0, 1.0, 0.25 * PI), Point::new(0.0, 1.0), Scenario::Static, 1).unwrap();
    let b = w.goal_fix().bearing_rad;
    assert!((b - 0.75 * PI as f32).abs() < 1e-6, "{b}");
}

#[test]
fn driving_straight_reaches_the_goal_on_time() {
    let start = Pose::new(1.0, 1.0, FRAC_PI_2);
    let goal = Point::new(1.0, 3.0);
    let mut w = World::new(open_field(), start, goal, Scenario::Static, 1).unwrap();
    let mut tracker = w.tracker();
    let end = loop {
        let _ = w.sense();
        let r = w.step(FORWARD, DT);
        tracker.record(r.time_s, w.pose());
        if let Some(o) = r.outcome() {
            assert_eq!(r.end(), Some(EpisodeEnd::Goal));
            break (o, r.time_s);
        }
    };
    assert_eq!(end.0, Outcome::Success);
    // (2 − 0.25) m at 0.3 m/s, plus the wheels' 50 ms lag.
    let expect = (2.0 - GOAL_TOLERANCE_M) / 0.3 + 0.05;
    assert!((end.1 - expect).abs() < 0.015, "{} vs {expect}", end.1);
    let m = tracker.finish(end.0);
    assert_eq!(m.time_to_goal_s, Some(end.1));
    assert_eq!(m.n_deadlocks(), 0);
    assert!(m.barn_score > 0.0 && m.reference_path_found);
}

#[test]
fn driving_into_the_edge_is_a_collision() {
    // Heading −x from x = 0.5: the map's edge at x = 0 is a wall.
    let mut w = World::new(open_field(), Pose::new(0.5, 2.5, PI), Point::new(4.0, 4.0), Scenario::Static, 1).unwrap();
    let mut last = None;
    for _ in 0..1000 {
        let r = w.step(FORWARD, DT);
        if r.end().is_some() {
            last = Some(r);
            break;
        }
    }
    let r = last.unwrap();
    assert_eq!((r.end(), r.contact), (Some(EpisodeEnd::Collision), Some(Contact::Static)));
    assert!((w.pose().x - 0.065).abs() < 0.004, "stopped at contact: {:?}", w.pose());
}

#[test]
fn standing_still_times_out_at_100_s() {
    let mut w = World::new(open_field(), Pose::new(2.5, 2.5, 0.0), Point::new(4.0, 4.0), Scenario::Static, 1).unwrap();
    let mut steps = 0;
    let r = loop {
        steps += 1;
        let r = w.step(MotorCommand::STOP, DT);
        if r.end().is_some() {
            break r;
        }
    };
    assert_eq!(steps, (TIMEOUT_S / DT).round() as usize);
    assert_eq!((r.end(), r.outcome()), (Some(EpisodeEnd::Timeout), Some(Outcome::Timeout)));
    assert_eq!(w.time_us(), 100_000_000);
}

#[test]
fn a_mover_can_run_the_robot_over() {
    // A 3 m × 6 m field, robot parked in the middle of the start–goal line: some
    // mover's track crosses it, and within a few crossings one hits it.
    let rows: Vec<String> = (0..120).map(|_| ".".repeat(60)).collect();
    let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
    let g = OccupancyGrid::from_ascii(&refs, 0.05, Point::new(0.0, 0.0)).unwrap();
    let mut config = WorldConfig::default();
    config.movers.count = 20;
    let start = Pose::new(1.5, 0.5, FRAC_PI_2);
    let mut w = World::with_config(g, start, Point::new(1.5, 5.5), Scenario::Dynamic, 2, config).unwrap();
    // Nothing at the start.
    assert_eq!(w.step(MotorCommand::STOP, DT).contact, None);
    // Drive to y = 3 (into the movers' band) and wait there.
    let mut hit = None;
    for _ in 0..20_000 {
        let cmd = if w.pose().y < 3.0 { FORWARD } else { MotorCommand::STOP };
        let r = w.step(cmd, DT);
        if r.collision {
            hit = r.contact;
            break;
        }
    }
    assert!(matches!(hit, Some(Contact::Mover(_))), "{hit:?}");
}

#[test]
fn bad_worlds_are_refused() {
    let nan = Pose { x: f64::NAN, y: 0.0, theta: 0.0 };
    assert!(World::new(open_field(), nan, Point::new(1.0, 1.0), Scenario::Static, 1).is_err());
    let mut c = WorldConfig::default();
    c.robot.track_m = 0.0;
    let e = World::with_config(open_field(), Pose::new(1.0, 1.0, 0.0), Point::new(2.0, 2.0), Scenario::Static, 1, c);
    assert!(e.unwrap_err().to_string().contains("track"));
}
