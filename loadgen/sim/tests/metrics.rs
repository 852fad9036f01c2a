//! Metric definitions on constructed trajectories, the reference path on small
//! mazes, the BARN score and the confidence intervals.

use hybridnav_firmware::MotorCommand;
use hybridnav_sim::map::OccupancyGrid;
use hybridnav_sim::metrics::{
    EpisodeMetrics, EpisodeTracker, Outcome, PathError, Summary, barn_score, mean_interval, reference_path,
    t_quantile_975, wilson_interval,
};
use hybridnav_sim::robot::{DiffDrive, RobotParams};
use hybridnav_sim::{Point, Pose};

const DT: f64 = 0.01;
const GOAL: Point = Point::new(100.0, 0.0);
const TOL: f64 = 0.25;

/// Builds a trajectory at 100 Hz and feeds it to a tracker.
struct Traj {
    tracker: EpisodeTracker,
    step: u64,
    at: Point,
}

impl Traj {
    fn new() -> Self {
        let mut t = Traj { tracker: EpisodeTracker::new(GOAL, TOL, Some(30.0)), step: 0, at: Point::new(0.0, 0.0) };
        t.tracker.record(0.0, Pose::new(0.0, 0.0, 0.0));
        t
    }
    fn sample(&mut self) {
        self.step += 1;
        self.tracker.record(self.step as f64 * DT, Pose::new(self.at.x, self.at.y, 0.0));
    }
    /// Stays put for `secs`.
    fn stall(&mut self, secs: f64) -> &mut Self {
        for _ in 0..(secs / DT).round() as u64 {
            self.sample();
        }
        self
    }
    /// Drives `dist` metres along +x at `speed`.
    fn drive(&mut self, dist: f64, speed: f64) -> &mut Self {
        let n = (dist / (speed * DT)).round() as u64;
        for _ in 0..n {
            self.at.x += dist / n as f64;
            self.sample();
        }
        self
    }
    /// Jumps `dist` metres along +x in one sample (an arrival or departure too
    /// fast to spend time inside the deadlock disc).
    fn jump(&mut self, dist: f64) -> &mut Self {
        self.at.x += dist;
        self.sample();
        self
    }
    fn deadlocks(&self) -> (usize, usize) {
        let m = self.tracker.finish(Outcome::Timeout);
        (m.n_deadlocks(), m.n_recovered())
    }
}

#[test]
fn stall_3_5_s_then_leave_1_m_is_one_recovered_deadlock() {
    let mut t = Traj::new();
    t.jump(1.0).stall(3.5).drive(1.0, 0.3);
    assert_eq!(t.deadlocks(), (1, 1));
    let d = t.tracker.deadlocks()[0];
    assert_eq!(d.point, Point::new(1.0, 0.0));
    assert!((d.start_s - 0.01).abs() < 1e-9 && (d.detected_s - 3.01).abs() < 1e-9, "{d:?}");
    // Recovered when first more than 0.5 m away: 0.5 m at 0.3 m/s after the stall ends.
    let recovered = d.recovered_s.unwrap();
    assert!((recovered - (3.51 + 0.5 / 0.3)).abs() < 0.02, "{recovered}");
}

#[test]
fn stall_2_9_s_is_no_deadlock() {
    let mut t = Traj::new();
    t.jump(1.0).stall(2.9).jump(1.0).drive(1.0, 0.3);
    assert_eq!(t.deadlocks(), (0, 0));
    // 3.0 s exactly is one (the window is at least 3 s, with slack for rounding).
    let mut t = Traj::new();
    t.jump(1.0).stall(3.0).jump(1.0);
    assert_eq!(t.deadlocks(), (1, 1));
}

#[test]
fn stall_7_s_counts_once() {
    let mut t = Traj::new();
    t.jump(1.0).stall(7.0).drive(1.0, 0.3);
    assert_eq!(t.deadlocks(), (1, 1));
    // And a 60 s stall too.
    let mut t = Traj::new();
    t.jump(1.0).stall(60.0);
    assert_eq!(t.deadlocks(), (1, 0), "not recovered: it never left");
}

#[test]
fn stall_at_the_goal_is_no_deadlock() {
    let mut t = Traj::new();
    t.jump(GOAL.x - 0.2).stall(10.0);
    assert_eq!(t.deadlocks(), (0, 0));
    // Just outside the tolerance it is.
    let mut t = Traj::new();
    t.jump(GOAL.x - 0.3).stall(10.0);
    assert_eq!(t.deadlocks(), (1, 0));
}

#[test]
fn wriggling_out_of_the_disc_is_a_new_deadlock_but_no_recovery() {
    // Stall, move 0.3 m (out of the 0.15 m disc, within the 0.5 m recovery
    // radius), stall again, and end there.
    let mut t = Traj::new();
    t.jump(1.0).stall(3.5).drive(0.3, 0.3).stall(3.5);
    assert_eq!(t.deadlocks(), (2, 0));
    // Leaving 0.6 m from the second point later recovers both.
    t.drive(0.6, 0.3);
    assert_eq!(t.deadlocks(), (2, 2));
}

#[test]
fn the_window_includes_slow_arrival_and_departure() {
    // At 0.3 m/s, 0.15 m of the disc takes 0.5 s: a stop of T between runs counts
    // iff T + 0.5 ≥ 3 (documented).
    let mut t = Traj::new();
    t.drive(1.0, 0.3).stall(2.6).drive(1.0, 0.3);
    assert_eq!(t.deadlocks(), (1, 1));
    let mut t = Traj::new();
    t.drive(1.0, 0.3).stall(2.4).drive(1.0, 0.3);
    assert_eq!(t.deadlocks(), (0, 0));
    // Steady driving never deadlocks.
    let mut t = Traj::new();
    t.drive(20.0, 0.3);
    assert_eq!(t.deadlocks(), (0, 0));
    // Creeping at 0.04 m/s does (0.15 m takes 3.75 s); at 0.06 m/s it does not.
    let mut t = Traj::new();
    t.drive(1.0, 0.04);
    assert_eq!(t.deadlocks().0, 6, "every 0.15 m + one step");
    let mut t = Traj::new();
    t.drive(1.0, 0.06);
    assert_eq!(t.deadlocks(), (0, 0));
}

#[test]
fn circling_on_the_firmware_s_left_arc_is_a_deadlock() {
    // Left (0, 0.8) forever: a 5 cm circle.
    let mut robot = DiffDrive::new(RobotParams::default(), Pose::new(0.0, 0.0, 0.0));
    let mut tracker = EpisodeTracker::new(GOAL, TOL, None);
    for k in 1..=1000 {
        let p = robot.step(MotorCommand { left: 0.0, right: 0.8 }, DT);
        tracker.record(k as f64 * DT, p);
    }
    let m = tracker.finish(Outcome::Timeout);
    assert_eq!((m.n_deadlocks(), m.n_recovered()), (1, 0));
    assert_eq!(m.barn_score, 0.0);
    assert!(!m.reference_path_found);
}

#[test]
fn episode_metrics_and_reset() {
    let mut tracker = EpisodeTracker::new(Point::new(3.0, 0.0), TOL, Some(10.0));
    for k in 0..=1000 {
        let x = 0.003 * k as f64;
        tracker.record(k as f64 * DT, Pose::new(x, 0.0, 0.0));
    }
    let m = tracker.finish(Outcome::Success);
    assert_eq!(m.outcome, Outcome::Success);
    assert!((m.duration_s - 10.0).abs() < 1e-9);
    assert_eq!(m.time_to_goal_s, Some(m.duration_s));
    assert!((m.distance_m - 3.0).abs() < 1e-9);
    // t = 10 s < 2·t_opt = 20 s: clipped to 20 → 0.5.
    assert!((m.barn_score - 0.5).abs() < 1e-12);
    let failed = tracker.finish(Outcome::Collision);
    assert_eq!((failed.time_to_goal_s, failed.barn_score), (None, 0.0));
    tracker.reset();
    let empty = tracker.finish(Outcome::Timeout);
    assert_eq!((empty.duration_s, empty.distance_m, empty.n_deadlocks()), (0.0, 0.0, 0));
}

#[test]
fn barn_score_formula() {
    assert_eq!(barn_score(true, 10.0, Some(10.0)), 0.5); // clipped up to 2·t_opt
    assert_eq!(barn_score(true, 40.0, Some(10.0)), 0.25);
    assert_eq!(barn_score(true, 80.0, Some(10.0)), 0.125);
    assert_eq!(barn_score(true, 500.0, Some(10.0)), 0.125); // clipped down to 8·t_opt
    assert_eq!(barn_score(false, 40.0, Some(10.0)), 0.0);
    assert_eq!(barn_score(true, 40.0, None), 0.0);
}

fn maze(rows: &[&str]) -> OccupancyGrid {
    OccupancyGrid::from_ascii(rows, 1.0, Point::new(0.0, 0.0)).unwrap()
}

/// Centre of the cell at column `i` of text row `r` (counted from the top).
fn at(g: &OccupancyGrid, i: usize, r: usize) -> Point {
    Point::new(i as f64 + 0.5, (g.height() - 1 - r) as f64 + 0.5)
}

#[test]
fn reference_path_on_a_small_maze() {
    let rows = ["#######", "#.....#", "#####.#", "#.....#", "#######"];
    let g = maze(&rows);
    // From the lower corridor's left end round the bend to the upper one's left end:
    // 4 + 2 + 4 straight moves; the diagonals at the bend would cut the wall's corner.
    let p = reference_path(&g, at(&g, 1, 3), at(&g, 1, 1), 0.3).unwrap();
    assert!((p.length_m - 10.0).abs() < 1e-12, "{}", p.length_m);
    assert_eq!(p.cells.len(), 11);
    assert_eq!(p.cells.first(), Some(&(1, 1)));
    assert_eq!(p.cells.last(), Some(&(1, 3)));
    // Open field: 3 diagonals + 2 straight.
    let open = maze(&[".......", ".......", ".......", ".......", "......."]);
    let p = reference_path(&open, at(&open, 0, 4), at(&open, 5, 1), 0.3).unwrap();
    assert!((p.length_m - (3.0 * core::f64::consts::SQRT_2 + 2.0)).abs() < 1e-12, "{}", p.length_m);
    // Walled off.
    let shut = maze(&["#######", "#.....#", "#######", "#.....#", "#######"]);
    assert_eq!(reference_path(&shut, at(&shut, 1, 3), at(&shut, 1, 1), 0.3), Err(PathError::Unreachable));
    assert_eq!(reference_path(&shut, at(&shut, 0, 3), at(&shut, 1, 1), 0.3), Err(PathError::StartBlocked));
    assert_eq!(reference_path(&shut, at(&shut, 1, 3), Point::new(50.0, 1.0), 0.3), Err(PathError::GoalBlocked));
}

#[test]
fn reference_path_respects_the_robot_radius() {
    // 10 cm cells; corridors 2 and 3 cells wide. A 0.065 m robot fits only the wider one:
    // in a 0.2 m corridor every cell centre is 0.05 m from a wall.
    let corridor = |w: usize| {
        let mut rows = vec!["#".repeat(w + 2)];
        for _ in 0..10 {
            rows.push(format!("#{}#", ".".repeat(w)));
        }
        rows.push("#".repeat(w + 2));
        rows
    };
    for (w, expect) in [(2, false), (3, true)] {
        let rows = corridor(w);
        let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
        let g = OccupancyGrid::from_ascii(&refs, 0.1, Point::new(0.0, 0.0)).unwrap();
        // Start and goal in the corridor's middle column, 0.15 m from its ends.
        let mid = 0.1 * (w as f64 / 2.0 + 1.0) + 0.01;
        let (s, e) = (Point::new(mid, 0.25), Point::new(mid, 0.95));
        let path = reference_path(&g, s, e, 0.065);
        assert_eq!(path.is_ok(), expect, "width {w}: {path:?}");
        if let Ok(p) = path {
            assert!((p.length_m - 0.7).abs() < 1e-9, "{}", p.length_m);
            assert!((p.optimal_time_s(0.3) - 0.7 / 0.3).abs() < 1e-9);
        } else {
            assert_eq!(path, Err(PathError::StartBlocked));
        }
    }
}

#[test]
fn intervals() {
    // Wilson 95 %: 5/10 → [0.2366, 0.7634]; 0/10 → [0, 0.2775]; 10/10 → [0.7225, 1].
    let e = wilson_interval(5, 10).unwrap();
    let (lo, hi) = e.ci95.unwrap();
    assert!((e.value - 0.5).abs() < 1e-12 && (lo - 0.2366).abs() < 1e-4 && (hi - 0.7634).abs() < 1e-4);
    let (lo, hi) = wilson_interval(0, 10).unwrap().ci95.unwrap();
    assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-4, "{hi}");
    let (lo, hi) = wilson_interval(10, 10).unwrap().ci95.unwrap();
    assert!((lo - 0.7225).abs() < 1e-4 && hi == 1.0, "{lo}");
    assert_eq!(wilson_interval(0, 0), None);
    // t: [1..5] → 3 ± 2.7764·√2.5/√5.
    let m = mean_interval(&[1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
    let (lo, hi) = m.ci95.unwrap();
    let half = 2.7764 * (2.5f64 / 5.0).sqrt();
    assert!((m.value - 3.0).abs() < 1e-12 && (lo - (3.0 - half)).abs() < 1e-4 && (hi - (3.0 + half)).abs() < 1e-4);
    assert_eq!(mean_interval(&[4.0]).unwrap().ci95, None);
    assert_eq!(mean_interval(&[]), None);
    // The t quantile against published four-digit values; it tends to z.
    assert!((t_quantile_975(1) - 12.7062).abs() < 1e-4);
    assert!((t_quantile_975(30) - 2.0423).abs() < 1e-4);
    assert!((t_quantile_975(31) - 2.0395).abs() < 1e-4);
    assert!((t_quantile_975(40) - 2.0211).abs() < 1e-4);
    assert!((t_quantile_975(60) - 2.0003).abs() < 1e-4);
    assert!((t_quantile_975(120) - 1.9799).abs() < 1e-4);
    assert!((t_quantile_975(100_000) - 1.95998).abs() < 1e-4);
    assert!(t_quantile_975(0).is_infinite());
}

fn episode(outcome: Outcome, time: f64, deadlocks: usize, recovered: usize, score: f64) -> EpisodeMetrics {
    use hybridnav_sim::metrics::Deadlock;
    let d = |k: usize| Deadlock {
        start_s: k as f64,
        detected_s: k as f64 + 3.0,
        point: Point::new(0.0, 0.0),
        recovered_s: (k < recovered).then_some(k as f64 + 5.0),
    };
    EpisodeMetrics {
        outcome,
        duration_s: time,
        time_to_goal_s: (outcome == Outcome::Success).then_some(time),
        deadlocks: (0..deadlocks).map(d).collect(),
        distance_m: 0.0,
        optimal_time_s: Some(10.0),
        reference_path_found: true,
        barn_score: score,
    }
}

#[test]
fn summary_aggregates() {
    let eps = vec![
        episode(Outcome::Success, 30.0, 1, 1, 0.3),
        episode(Outcome::Success, 40.0, 0, 0, 0.25),
        episode(Outcome::Collision, 12.0, 2, 1, 0.0),
        episode(Outcome::Timeout, 100.0, 3, 0, 0.0),
    ];
    let s = Summary::from_episodes(&eps);
    assert_eq!(s.episodes, 4);
    assert_eq!(s.success.unwrap().value, 0.5);
    assert_eq!(s.collision.unwrap().value, 0.25);
    assert_eq!(s.timeout.unwrap().value, 0.25);
    let t = s.time_to_goal_s.unwrap();
    assert_eq!((t.value, t.n), (35.0, 2));
    assert_eq!((s.deadlocks, s.recovered), (6, 2));
    assert!((s.recovery.unwrap().value - 2.0 / 6.0).abs() < 1e-12);
    assert_eq!(s.deadlocks_per_episode.unwrap().value, 1.5);
    assert!((s.barn_score.unwrap().value - 0.1375).abs() < 1e-12);
    assert_eq!(s.missing_reference, 0);
    let none = Summary::from_episodes(&[]);
    assert_eq!((none.success, none.time_to_goal_s, none.recovery), (None, None, None));
}

#[test]
fn the_paired_bootstrap_brackets_the_mean_difference_and_is_reproducible() {
    use hybridnav_sim::metrics::paired_bootstrap;
    // 50 pairs: the method wins 15 worlds the base lost, loses 5 it won.
    let diffs: Vec<f64> = (0..50)
        .map(|i| {
            if i < 15 {
                1.0
            } else if i < 20 {
                -1.0
            } else {
                0.0
            }
        })
        .collect();
    let e = paired_bootstrap(&diffs, 10_000, 7).unwrap();
    assert!((e.value - 0.2).abs() < 1e-12);
    let (lo, hi) = e.ci95.unwrap();
    assert!(lo > 0.0 && lo < 0.2 && hi > 0.2 && hi < 0.45, "({lo}, {hi})");
    assert_eq!(paired_bootstrap(&diffs, 10_000, 7), Some(e), "seeded");
    // No difference at all: a degenerate interval at 0.
    assert_eq!(paired_bootstrap(&[0.0; 10], 1000, 1).unwrap().ci95, Some((0.0, 0.0)));
    assert!(paired_bootstrap(&[], 1000, 1).is_none());
    assert_eq!(paired_bootstrap(&[1.0], 1000, 1).unwrap().ci95, None);
}
