//! The experiment's metrics, defined once: per-episode outcome, time to goal,
//! deadlocks and their recovery, the BARN score; the reference path behind
//! BARN's optimal time; aggregates with 95 % confidence intervals.
//!
//! The paper (Table 3) reports these metrics without defining them; these are
//! hybridnav's definitions, and the loadgen report uses exactly these.
//!
//! ## Per episode
//! - **Outcome**: [`Outcome::Success`] = the goal was reached (robot centre within
//!   the goal tolerance, [`crate::world::GOAL_TOLERANCE_M`]) with no collision,
//!   before the timeout; [`Outcome::Collision`] = the robot touched an obstacle or
//!   a mover first; [`Outcome::Timeout`] = neither happened within the time limit.
//!   The world decides the outcome ([`crate::world::StepResult::end`]).
//! - **Time to goal**: the simulated time at which a successful episode reached
//!   the goal; undefined for the others.
//! - **Deadlocks**, from the trajectory alone (independent of the firmware's own
//!   detector): a deadlock is a window of at least [`DEADLOCK_WINDOW_S`] (3 s) of
//!   simulated time during which every sample of the robot's position stays
//!   within [`DEADLOCK_RADIUS_M`] (0.15 m) of the sample where the window began,
//!   no sample of it being within the goal tolerance of the goal. It is counted
//!   when the window reaches 3 s; its *point* is the window's first position.
//!   **No double counting**: after a deadlock, the next window can only begin
//!   once the robot has left the 0.15 m disc around that point, so one long stall
//!   (7 s, 60 s) counts once. A deadlock is **recovered** if the robot later gets
//!   farther than [`RECOVERY_RADIUS_M`] (0.5 m) from its point before the episode
//!   ends.
//!
//!   What the rule means in motion: "within 0.15 m for 3 s" is a mean speed below
//!   0.05 m/s, so creeping, dithering between Left and Right, or circling on a
//!   5 cm arc all count, as does standing still. The window includes the time
//!   spent inside the disc while arriving and leaving: a stop of T seconds
//!   between runs at speed v counts iff T + 0.15/v ≥ 3 s — at the top speed of
//!   0.3 m/s, a stop of 2.5 s or more.
//! - **BARN score** (Perille et al., 2020): success × t_opt / clip(t, 2·t_opt,
//!   8·t_opt), t_opt = reference path length / top speed (0.30 m/s); in
//!   [0.125, 0.5] for a success, 0 otherwise. The reference path is the shortest
//!   8-connected path between the start and goal cells on the grid inflated by
//!   the robot's radius ([`reference_path`]); with none, the score is 0 and the
//!   episode is flagged ([`EpisodeMetrics::reference_path_found`]).
//!
//! ## Aggregates ([`Summary`])
//! Success, collision and timeout rates (per episode) and the recovery rate
//! (recovered / deadlocks, pooled over episodes) with **Wilson score**
//! intervals (good coverage at small n and near 0 or 1, where the normal
//! approximation fails). Means — time to goal over successful episodes,
//! deadlocks per episode, BARN score over all episodes — with **Student-t**
//! intervals (mean ± t₀.₉₇₅,ₙ₋₁·s/√n). The recovery interval treats deadlocks
//! as independent, which several deadlocks of one episode may not be.

use crate::collision::disc_hits_grid;
use crate::geom::{Point, Pose};
use crate::map::OccupancyGrid;
use serde::Serialize;
use std::cmp::Ordering;
use std::collections::{BinaryHeap, VecDeque};

/// Length of the deadlock window, seconds (the brief's 3 s: 30 agent steps of
/// the firmware, ten times its reaction horizon).
pub const DEADLOCK_WINDOW_S: f64 = 3.0;

/// Radius the robot must stay within for a deadlock, metres (0.15 m: a little
/// more than its own diameter; a turn arc of the firmware's Left/Right fits
/// inside it).
pub const DEADLOCK_RADIUS_M: f64 = 0.15;

/// Distance from a deadlock's point beyond which it is recovered, metres
/// (0.5 m: the robot has really moved on, not just wriggled out of the 0.15 m disc).
pub const RECOVERY_RADIUS_M: f64 = 0.5;

/// Slack on the window length, seconds: times fed as `k·0.01` accumulate
/// rounding, and a 3.000 s window must not read as 2.9999999999.
pub const TIME_EPSILON_S: f64 = 1e-9;

/// z for a two-sided 95 % interval.
pub const Z_95: f64 = 1.959_963_984_540_054;

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Outcome {
    /// Goal reached without collision before the timeout.
    Success,
    /// Touched an obstacle or a mover.
    Collision,
    /// Time ran out.
    Timeout,
}

/// The deadlock rule's parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DeadlockParams {
    /// Window length, seconds (default [`DEADLOCK_WINDOW_S`]).
    pub window_s: f64,
    /// Stay-within radius, metres (default [`DEADLOCK_RADIUS_M`]).
    pub radius_m: f64,
    /// Recovery distance, metres (default [`RECOVERY_RADIUS_M`]).
    pub recovery_radius_m: f64,
}

impl Default for DeadlockParams {
    fn default() -> Self {
        Self { window_s: DEADLOCK_WINDOW_S, radius_m: DEADLOCK_RADIUS_M, recovery_radius_m: RECOVERY_RADIUS_M }
    }
}

/// One detected deadlock.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Deadlock {
    /// When its window began, seconds.
    pub start_s: f64,
    /// When it was counted (window complete), seconds.
    pub detected_s: f64,
    /// Where its window began.
    pub point: Point,
    /// When the robot first got farther than the recovery radius from `point`.
    pub recovered_s: Option<f64>,
}

/// The metrics of one episode.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeMetrics {
    /// How it ended.
    pub outcome: Outcome,
    /// Last recorded time, seconds.
    pub duration_s: f64,
    /// Time to goal, successful episodes only.
    pub time_to_goal_s: Option<f64>,
    /// Deadlocks in order.
    pub deadlocks: Vec<Deadlock>,
    /// Path length driven, metres (sum of the recorded positions' steps).
    pub distance_m: f64,
    /// BARN's optimal time t_opt, if a reference path exists.
    pub optimal_time_s: Option<f64>,
    /// Whether a reference path existed (if not, the BARN score is 0).
    pub reference_path_found: bool,
    /// BARN score.
    pub barn_score: f64,
}

impl EpisodeMetrics {
    /// Number of deadlocks.
    pub fn n_deadlocks(&self) -> usize {
        self.deadlocks.len()
    }

    /// Number of recovered deadlocks.
    pub fn n_recovered(&self) -> usize {
        self.deadlocks.iter().filter(|d| d.recovered_s.is_some()).count()
    }
}

/// BARN's score: success × t_opt / clip(t, 2·t_opt, 8·t_opt); 0 without a
/// reference (`t_opt` `None` or not positive).
pub fn barn_score(success: bool, time_s: f64, optimal_time_s: Option<f64>) -> f64 {
    match optimal_time_s {
        Some(t_opt) if success && t_opt > 0.0 && t_opt.is_finite() => t_opt / time_s.clamp(2.0 * t_opt, 8.0 * t_opt),
        _ => 0.0,
    }
}

#[derive(Clone, Copy, Debug)]
struct Sample {
    t: f64,
    p: Point,
}

/// Follows one episode's trajectory and yields its [`EpisodeMetrics`]: feed it
/// `(t, pose)` after every step ([`EpisodeTracker::record`]), then
/// [`EpisodeTracker::finish`]. Times are seconds since the episode's start and
/// must not decrease. No allocation per sample once the window buffer has grown
/// to one window of samples (pre-sized for 3 s at 100 Hz).
#[derive(Clone, Debug)]
pub struct EpisodeTracker {
    goal: Point,
    goal_tolerance_m: f64,
    optimal_time_s: Option<f64>,
    params: DeadlockParams,
    /// Samples from the current window's start (front) to now, all within the
    /// radius of the front.
    window: VecDeque<Sample>,
    /// After a deadlock: its point, until the robot leaves its disc.
    blocked: Option<Point>,
    deadlocks: Vec<Deadlock>,
    last: Option<Sample>,
    distance_m: f64,
}

impl EpisodeTracker {
    /// A tracker with the default deadlock rule. `optimal_time_s`: BARN's t_opt
    /// (`None` if there is no reference path).
    pub fn new(goal: Point, goal_tolerance_m: f64, optimal_time_s: Option<f64>) -> Self {
        Self::with_params(goal, goal_tolerance_m, optimal_time_s, DeadlockParams::default())
    }

    /// A tracker with another deadlock rule.
    pub fn with_params(
        goal: Point,
        goal_tolerance_m: f64,
        optimal_time_s: Option<f64>,
        params: DeadlockParams,
    ) -> Self {
        Self {
            goal,
            goal_tolerance_m,
            optimal_time_s,
            params,
            window: VecDeque::with_capacity(512),
            blocked: None,
            deadlocks: Vec::new(),
            last: None,
            distance_m: 0.0,
        }
    }

    /// Forgets the episode (keeps the goal, the rule and the buffers).
    pub fn reset(&mut self) {
        self.window.clear();
        self.blocked = None;
        self.deadlocks.clear();
        self.last = None;
        self.distance_m = 0.0;
    }

    /// The deadlocks so far.
    pub fn deadlocks(&self) -> &[Deadlock] {
        &self.deadlocks
    }

    /// Records the robot's pose at time `t_s`.
    pub fn record(&mut self, t_s: f64, pose: Pose) {
        let p = pose.position();
        let s = Sample { t: t_s, p };
        if let Some(last) = self.last {
            self.distance_m += last.p.distance(p);
        }
        self.last = Some(s);

        let recovery_sq = self.params.recovery_radius_m * self.params.recovery_radius_m;
        for d in self.deadlocks.iter_mut().filter(|d| d.recovered_s.is_none()) {
            if p.distance_sq(d.point) > recovery_sq {
                d.recovered_s = Some(t_s);
            }
        }

        let r_sq = self.params.radius_m * self.params.radius_m;
        if let Some(b) = self.blocked {
            if p.distance_sq(b) <= r_sq {
                return;
            }
            self.blocked = None;
        }
        if p.distance_sq(self.goal) <= self.goal_tolerance_m * self.goal_tolerance_m {
            self.window.clear();
            return;
        }
        let within = |a: Point, b: Point| a.distance_sq(b) <= r_sq;
        match self.window.front() {
            Some(f) if !within(p, f.p) => {
                // The current window is broken: the next candidate start is the
                // earliest later sample that has every sample since within its disc.
                self.window.push_back(s);
                self.window.pop_front();
                while let Some(f) = self.window.front().map(|f| f.p) {
                    if self.window.iter().all(|x| within(x.p, f)) {
                        break;
                    }
                    self.window.pop_front();
                }
            }
            _ => self.window.push_back(s),
        }
        if let (Some(f), Some(b)) = (self.window.front(), self.window.back())
            && b.t - f.t >= self.params.window_s - TIME_EPSILON_S
        {
            self.deadlocks.push(Deadlock { start_s: f.t, detected_s: b.t, point: f.p, recovered_s: None });
            self.blocked = Some(f.p);
            self.window.clear();
        }
    }

    /// The episode's metrics, given how it ended. Leaves the tracker as it is
    /// (call [`EpisodeTracker::reset`] for the next episode).
    pub fn finish(&self, outcome: Outcome) -> EpisodeMetrics {
        let duration_s = self.last.map_or(0.0, |s| s.t);
        let success = outcome == Outcome::Success;
        EpisodeMetrics {
            outcome,
            duration_s,
            time_to_goal_s: success.then_some(duration_s),
            deadlocks: self.deadlocks.clone(),
            distance_m: self.distance_m,
            optimal_time_s: self.optimal_time_s,
            reference_path_found: self.optimal_time_s.is_some(),
            barn_score: barn_score(success, duration_s, self.optimal_time_s),
        }
    }
}

/// The shortest grid path from the start cell to the goal cell.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReferencePath {
    /// Cells (column, row from the bottom), start to goal.
    pub cells: Vec<(i64, i64)>,
    /// Length, metres: 1 per straight and √2 per diagonal move, × resolution,
    /// between cell centres.
    pub length_m: f64,
}

impl ReferencePath {
    /// BARN's optimal time at `top_speed_mps`.
    pub fn optimal_time_s(&self, top_speed_mps: f64) -> f64 {
        self.length_m / top_speed_mps
    }
}

/// Why there is no reference path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum PathError {
    /// The robot cannot stand on the start cell (inflated obstacle or outside the map).
    #[error("the start cell is blocked for the robot's disc")]
    StartBlocked,
    /// The robot cannot stand on the goal cell.
    #[error("the goal cell is blocked for the robot's disc")]
    GoalBlocked,
    /// The goal cannot be reached from the start.
    #[error("no path from the start to the goal")]
    Unreachable,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Open {
    f: f64,
    g: f64,
    idx: usize,
}

impl Eq for Open {}

impl Ord for Open {
    // Min-heap on f, ties on the lower index (deterministic).
    fn cmp(&self, other: &Self) -> Ordering {
        other.f.total_cmp(&self.f).then_with(|| other.idx.cmp(&self.idx))
    }
}

impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// The shortest 8-connected path (A*, octile heuristic) between the cells of
/// `start` and `goal` on `grid` inflated by `robot_radius_m`: a cell is usable if
/// the robot's disc centred on the cell's centre touches nothing (the same test
/// as [`crate::collision`]). A diagonal move also needs both cells it cuts the
/// corner of to be usable, so the path never squeezes between two blocked cells.
pub fn reference_path(
    grid: &OccupancyGrid,
    start: Point,
    goal: Point,
    robot_radius_m: f64,
) -> Result<ReferencePath, PathError> {
    let (w, h) = (grid.width(), grid.height());
    let mut usable = vec![false; w * h];
    for j in 0..h {
        for i in 0..w {
            let c = grid.cell_center(i as i64, j as i64);
            usable[j * w + i] = !disc_hits_grid(grid, c, robot_radius_m);
        }
    }
    let index = |p: Point| -> Option<usize> {
        let (i, j) = grid.cell_of(p);
        (i >= 0 && j >= 0 && (i as usize) < w && (j as usize) < h).then(|| j as usize * w + i as usize)
    };
    let s = index(start).filter(|&k| usable[k]).ok_or(PathError::StartBlocked)?;
    let g = index(goal).filter(|&k| usable[k]).ok_or(PathError::GoalBlocked)?;
    let (gi, gj) = ((g % w) as i64, (g / w) as i64);
    let heuristic = |k: usize| {
        let dx = ((k % w) as i64 - gi).unsigned_abs() as f64;
        let dy = ((k / w) as i64 - gj).unsigned_abs() as f64;
        dx + dy + (core::f64::consts::SQRT_2 - 2.0) * dx.min(dy)
    };
    let mut best = vec![f64::INFINITY; w * h];
    let mut parent = vec![usize::MAX; w * h];
    let mut open = BinaryHeap::new();
    best[s] = 0.0;
    open.push(Open { f: heuristic(s), g: 0.0, idx: s });
    while let Some(Open { g: cost, idx, .. }) = open.pop() {
        if cost > best[idx] {
            continue; // stale entry
        }
        if idx == g {
            break;
        }
        let (i, j) = ((idx % w) as i64, (idx / w) as i64);
        let at = |i: i64, j: i64| -> Option<usize> {
            (i >= 0 && j >= 0 && (i as usize) < w && (j as usize) < h).then(|| j as usize * w + i as usize)
        };
        let free = |i: i64, j: i64| at(i, j).is_some_and(|k| usable[k]);
        for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)] {
            let (ni, nj) = (i + di, j + dj);
            let Some(n) = at(ni, nj).filter(|&k| usable[k]) else { continue };
            let diagonal = di != 0 && dj != 0;
            if diagonal && !(free(i + di, j) && free(i, j + dj)) {
                continue;
            }
            let step = if diagonal { core::f64::consts::SQRT_2 } else { 1.0 };
            let ng = cost + step;
            if ng < best[n] {
                best[n] = ng;
                parent[n] = idx;
                open.push(Open { f: ng + heuristic(n), g: ng, idx: n });
            }
        }
    }
    if !best[g].is_finite() {
        return Err(PathError::Unreachable);
    }
    let mut cells = vec![((g % w) as i64, (g / w) as i64)];
    let mut k = g;
    while k != s {
        k = parent[k];
        cells.push(((k % w) as i64, (k / w) as i64));
    }
    cells.reverse();
    Ok(ReferencePath { cells, length_m: best[g] * grid.resolution() })
}

/// An estimate with its 95 % confidence interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Estimate {
    /// The point estimate (a rate or a mean).
    pub value: f64,
    /// Sample size it rests on.
    pub n: usize,
    /// 95 % interval (low, high); `None` for a mean of a single value.
    pub ci95: Option<(f64, f64)>,
}

/// A proportion `k / n` with its Wilson score 95 % interval; `None` if `n` is 0.
/// Written here: `statrs` has the distributions but no binomial interval, and
/// the score interval is this one closed formula.
pub fn wilson_interval(k: usize, n: usize) -> Option<Estimate> {
    if n == 0 {
        return None;
    }
    let (kf, nf) = (k.min(n) as f64, n as f64);
    let p = kf / nf;
    let z2 = Z_95 * Z_95;
    let denom = 1.0 + z2 / nf;
    let centre = (p + z2 / (2.0 * nf)) / denom;
    let half = Z_95 * (p * (1.0 - p) / nf + z2 / (4.0 * nf * nf)).sqrt() / denom;
    // The bounds are exactly 0 at k = 0 and 1 at k = n; say so despite rounding.
    let low = if k == 0 { 0.0 } else { (centre - half).max(0.0) };
    let high = if k >= n { 1.0 } else { (centre + half).min(1.0) };
    Some(Estimate { value: p, n, ci95: Some((low, high)) })
}

/// Two-sided 95 % quantile of Student's t with `df` degrees of freedom
/// (t₀.₉₇₅, `statrs`); `df` 0 gives infinity.
pub fn t_quantile_975(df: usize) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    match StudentsT::new(0.0, 1.0, df as f64) {
        Ok(t) if df > 0 => t.inverse_cdf(0.975),
        _ => f64::INFINITY,
    }
}

/// The mean of `xs` with its Student-t 95 % interval; `None` if `xs` is empty.
pub fn mean_interval(xs: &[f64]) -> Option<Estimate> {
    let n = xs.len();
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    let mean = xs.iter().sum::<f64>() / nf;
    let ci95 = (n >= 2).then(|| {
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (nf - 1.0);
        let half = t_quantile_975(n - 1) * (var / nf).sqrt();
        (mean - half, mean + half)
    });
    Some(Estimate { value: mean, n, ci95 })
}

/// The mean of paired differences `diffs` (e.g. method − base, one value per
/// shared world) with a percentile-bootstrap 95 % interval: `resamples`
/// resamplings of the pairs with replacement, seeded (the same inputs give the
/// same interval). `None` if `diffs` is empty; no interval for a single pair.
pub fn paired_bootstrap(diffs: &[f64], resamples: usize, seed: u64) -> Option<Estimate> {
    let n = diffs.len();
    if n == 0 {
        return None;
    }
    let mean = diffs.iter().sum::<f64>() / n as f64;
    if n < 2 || resamples < 40 {
        return Some(Estimate { value: mean, n, ci95: None });
    }
    let mut rng = oorandom::Rand64::new(u128::from(seed));
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| diffs[rng.rand_range(0..n as u64) as usize]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * (resamples - 1) as f64).round() as usize).min(resamples - 1)];
    Some(Estimate { value: mean, n, ci95: Some((at(0.025), at(0.975))) })
}

/// Aggregates of a set of episodes (see the module docs for the intervals).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Summary {
    /// Episodes.
    pub episodes: usize,
    /// Success rate.
    pub success: Option<Estimate>,
    /// Collision rate.
    pub collision: Option<Estimate>,
    /// Timeout rate.
    pub timeout: Option<Estimate>,
    /// Mean time to goal over the successful episodes, seconds.
    pub time_to_goal_s: Option<Estimate>,
    /// Deadlocks, all episodes.
    pub deadlocks: usize,
    /// Recovered deadlocks.
    pub recovered: usize,
    /// Recovery rate: recovered / deadlocks.
    pub recovery: Option<Estimate>,
    /// Mean deadlocks per episode.
    pub deadlocks_per_episode: Option<Estimate>,
    /// Mean BARN score over all episodes.
    pub barn_score: Option<Estimate>,
    /// Episodes without a reference path (scored 0).
    pub missing_reference: usize,
}

impl Summary {
    /// Aggregates `episodes`.
    pub fn from_episodes(episodes: &[EpisodeMetrics]) -> Summary {
        let n = episodes.len();
        let count = |o: Outcome| episodes.iter().filter(|e| e.outcome == o).count();
        let times: Vec<f64> = episodes.iter().filter_map(|e| e.time_to_goal_s).collect();
        let deadlocks: usize = episodes.iter().map(EpisodeMetrics::n_deadlocks).sum();
        let recovered: usize = episodes.iter().map(EpisodeMetrics::n_recovered).sum();
        let per_episode: Vec<f64> = episodes.iter().map(|e| e.n_deadlocks() as f64).collect();
        let scores: Vec<f64> = episodes.iter().map(|e| e.barn_score).collect();
        Summary {
            episodes: n,
            success: wilson_interval(count(Outcome::Success), n),
            collision: wilson_interval(count(Outcome::Collision), n),
            timeout: wilson_interval(count(Outcome::Timeout), n),
            time_to_goal_s: mean_interval(&times),
            deadlocks,
            recovered,
            recovery: wilson_interval(recovered, deadlocks),
            deadlocks_per_episode: mean_interval(&per_episode),
            barn_score: mean_interval(&scores),
            missing_reference: episodes.iter().filter(|e| !e.reference_path_found).count(),
        }
    }
}
