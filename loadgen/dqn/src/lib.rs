//! # hybridnav-dqn — training the firmware's DQN in the simulator
//!
//! Owns the off-board training of the network the MCU runs (paper §3.2):
//! DQN with experience replay, a target network and double-DQN targets,
//! ε-greedy exploration, on the simulator's worlds, and the export to the
//! firmware's versioned, CRC-checked weight blob (flagged *trained*).
//! Back-propagation and the optimiser are candle's (`candle-core`,
//! `candle-nn`); nothing of the learning is written by hand.
//!
//! ## What the network sees and does
//!
//! Exactly what the firmware computes ([`hybridnav_firmware::dqn::dqn_inputs`]):
//! the three readings after the controller's own sanitising
//! ([`hybridnav_firmware::controller::sanitise_reading`], a fault reusing the
//! last good value) over the maximum range, sin/cos of the goal bearing, the
//! previous action one-hot — and, with `inputs` = 12, the change of each
//! reading over the last 200 ms ([`hybridnav_firmware::dqn::History`], kept
//! per control step as the controller keeps it). One decision per agent step (10 × 10 ms, held),
//! at full speed, rewarded by the controller's reward function
//! ([`hybridnav_firmware::reward::step_reward`], summed over the agent step;
//! ±10 on goal/collision, a timeout is not terminal).
//!
//! ## The algorithm
//!
//! * Replay buffer of `replay` transitions; updates start after `warmup`.
//! * One Adam update per agent step on a batch of `batch` uniform samples,
//!   Huber loss on `Q(s,a) − (r + γ Q_target(s', argmax_a' Q(s',a')))`
//!   (double DQN), γ = 0.9 as the paper's Q-learning.
//! * The target network is a copy of the online one every `target_every` updates.
//! * ε falls linearly from `epsilon_start` to `epsilon_end` over the first
//!   `epsilon_decay_share` of the episodes.
//! * Optionally a teacher network acts in the first episodes (see
//!   [`TrainConfig::teacher`]), as in DQfD (Hester et al., *Deep Q-learning
//!   from Demonstrations*, 2018): its greedy choices are kept apart as
//!   demonstrations that are never overwritten, a share of every batch is drawn
//!   from them, and on those the loss adds the large-margin term
//!   `max_a [Q(s,a) + m·(a ≠ a_E)] − Q(s,a_E)` (weight `demo_weight`), so the
//!   learner starts from the teacher's choices and TD learning improves on them
//!   where its own experience says so. The learner's ε schedule starts after
//!   the teacher's episodes, from `epsilon_start`.
//! * The teacher can look ahead (`teacher_lookahead`): before each choice it
//!   tries its own action on a copy of the world, then drives its network
//!   for that many agent steps; where that crashes, it tries the other
//!   actions the same way and takes the best discounted return — a rollout
//!   correction of its network where a collision is coming, the network's
//!   own choice everywhere else.
//! * The teacher can be guarded (`teacher_guard_mm`): its turns toward a
//!   flank closer than the guard, and its forward past one closer than half
//!   of it, become the way away — the hand-set network's own failures are
//!   mostly such scrapes. The guard reads only the student's inputs, so the
//!   teacher stays a function of what the student sees ([`drive`] counts
//!   how a guarded teacher's episodes end).
//! * With `dagger`, the teacher also labels every state the learner visits
//!   after the teacher's episodes (DAgger, Ross et al. 2011), and the
//!   large-margin loss applies to those: the learner is taught in the states
//!   its own mistakes lead to, which demonstrations alone never show it.
//! * The actor uses the firmware's own [`hybridnav_firmware::Mlp`] on a blob
//!   exported from the online network every `actor_sync` updates, so what is
//!   trained is exactly what the MCU will run.
//! * Episodes cycle over the given worlds (maps × scenarios); every random
//!   choice comes from seeded streams, and weights are initialised from the
//!   seed, so a run is reproducible on one machine (see the training docs for
//!   the measured tolerance across machines).

use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use hybridnav_firmware::config::{ControllerConfig, SensorConfig};
use hybridnav_firmware::controller::sanitise_reading;
use hybridnav_firmware::dqn::{
    DQN_HISTORY_INPUTS, DQN_INPUTS, FLAG_TRAINED, History, Inputs, Mlp, dqn_inputs, write_blob,
};
use hybridnav_firmware::reward::step_reward;
use hybridnav_firmware::{MotorCommand, Readings};
use hybridnav_protocol::{Action, N_ACTIONS};
use hybridnav_sim::collision::{Contact, robot_contact};
use hybridnav_sim::world::episode_seed;
use hybridnav_sim::{Outcome, World};
use serde::Serialize;

/// Why training failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// candle refused an operation.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The network shape cannot be a firmware blob.
    #[error("network {0:?} cannot be written as a firmware blob (9 or 12 inputs, 4 outputs, ≤ 64 wide, ≤ 4 layers)")]
    Shape(Vec<usize>),
    /// No world to train in.
    #[error("no training world")]
    NoWorld,
}

/// Training hyper-parameters (defaults: see the crate docs and `loadgen train-dqn --help`).
#[derive(Debug, Clone, Serialize)]
pub struct TrainConfig {
    /// Training episodes.
    pub episodes: usize,
    /// Seed of weights, exploration, replay sampling and worlds.
    pub seed: u64,
    /// Network inputs: 9 (reactive) or 12 (with the change of each reading
    /// over 200 ms); see [`hybridnav_firmware::dqn`].
    pub inputs: usize,
    /// Hidden layer widths.
    pub hidden: Vec<usize>,
    /// Discount per agent step.
    pub gamma: f32,
    /// Adam learning rate.
    pub lr: f64,
    /// Batch size.
    pub batch: usize,
    /// Replay capacity (transitions).
    pub replay: usize,
    /// Transitions before the first update.
    pub warmup: usize,
    /// Updates between target-network copies.
    pub target_every: usize,
    /// Updates between actor refreshes.
    pub actor_sync: usize,
    /// Initial ε.
    pub epsilon_start: f32,
    /// Final ε.
    pub epsilon_end: f32,
    /// Share of the episodes over which ε falls.
    pub epsilon_decay_share: f32,
    /// Episode timeout, simulated seconds.
    pub timeout_s: f64,
    /// The blob's name.
    pub name: String,
    /// A teacher network (a firmware blob) that acts — ε-greedily — in the
    /// first `teacher_episodes` episodes instead of the learner: Q-learning is
    /// off-policy, so the learner learns the values of its own greedy policy
    /// from the teacher's (better than random) trajectories.
    #[serde(skip)]
    pub teacher: Option<Vec<u8>>,
    /// Episodes the teacher acts in.
    pub teacher_episodes: usize,
    /// ε of the teacher while it acts (its random choices are not demonstrations).
    pub teacher_epsilon: f32,
    /// The large-margin loss's margin `m` (DQfD: 0.8).
    pub demo_margin: f32,
    /// The weight of the large-margin loss (DQfD's λ₂ = 1).
    pub demo_weight: f32,
    /// Share of every batch drawn from the demonstrations.
    pub demo_share: f32,
    /// Agent steps the teacher looks ahead on copies of the world before it
    /// chooses (see [`TrainConfig::teacher`]); 0: the teacher network as is.
    pub teacher_lookahead: usize,
    /// The teacher's side guard, millimetres (0: off; `loadgen train-dqn`'s
    /// default and the shipped v5's: 500): a turn toward a side closer than
    /// this becomes forward (front open) or the other turn, forward with a
    /// side closer than half of it a turn away (the crate docs).
    pub teacher_guard_mm: u16,
    /// After the teacher's episodes, the teacher labels every state the
    /// learner visits (DAgger, Ross et al. 2011) and the large-margin loss
    /// applies to those too, so the learner is taught in the states its own
    /// mistakes lead to, not only in the teacher's.
    pub dagger: bool,
    /// Every this many episodes the learner's greedy network is scored on the
    /// training worlds (`select_episodes` each, seeds of their own) and the
    /// best-scoring one is the result instead of the last: early stopping on
    /// the training maps, never the measured ones. 0: off (the last network).
    pub select_every: usize,
    /// Greedy episodes per training world in each selection round.
    pub select_episodes: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            episodes: 2000,
            seed: 9,
            inputs: DQN_INPUTS,
            hidden: vec![16, 16],
            gamma: 0.9,
            lr: 1e-3,
            batch: 64,
            replay: 50_000,
            warmup: 2_000,
            target_every: 1_000,
            actor_sync: 50,
            epsilon_start: 1.0,
            epsilon_end: 0.05,
            epsilon_decay_share: 0.6,
            timeout_s: 60.0,
            name: "dqn-trained-v5".into(),
            teacher: None,
            teacher_episodes: 0,
            teacher_epsilon: 0.1,
            demo_margin: 0.8,
            demo_weight: 1.0,
            demo_share: 0.25,
            teacher_lookahead: 0,
            teacher_guard_mm: 0,
            dagger: false,
            select_every: 0,
            select_episodes: 3,
        }
    }
}

/// One training episode, for the learning curve.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EpisodeLog {
    /// Episode index.
    pub episode: usize,
    /// Index of the world it ran in.
    pub world: usize,
    /// `success`, `collision` or `timeout`.
    pub outcome: &'static str,
    /// Sum of rewards.
    #[serde(rename = "return")]
    pub episode_return: f32,
    /// Agent steps.
    pub steps: usize,
    /// ε during it.
    pub epsilon: f32,
}

/// What a training run produced.
#[derive(Debug, Clone)]
pub struct Trained {
    /// The firmware blob (flagged trained).
    pub blob: Vec<u8>,
    /// Every episode.
    pub episodes: Vec<EpisodeLog>,
    /// Gradient updates made.
    pub updates: usize,
    /// Transitions collected.
    pub transitions: usize,
    /// Of which the teacher's demonstrations.
    pub demonstrations: usize,
    /// Transitions of the learner the teacher labelled (DAgger).
    pub labelled: usize,
    /// Every selection round (empty when `select_every` is 0).
    pub selection: Vec<SelectionRound>,
    /// The episode after which the network in `blob` was taken: the best
    /// selection round, or the last episode.
    pub chosen_after: usize,
}

/// One selection round: how the learner's greedy network did on the
/// training worlds after `episode` episodes.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SelectionRound {
    /// Episodes trained before it.
    pub episode: usize,
    /// Greedy episodes run (worlds × `select_episodes`).
    pub runs: usize,
    /// Of which reached the goal.
    pub successes: usize,
    /// Of which collided.
    pub collisions: usize,
}

/// The selection rounds so far and the best one's network.
#[derive(Default)]
struct Selection {
    rounds: Vec<SelectionRound>,
    /// The best round's key, blob and episode.
    best: Option<(RoundKey, Vec<u8>, usize)>,
}

/// How rounds compare: more successes, then fewer collisions.
type RoundKey = (usize, std::cmp::Reverse<usize>);

impl Selection {
    /// A round's score and its network; kept when strictly better than the
    /// best so far (on a tie the earlier network stays).
    fn offer(&mut self, round: SelectionRound, blob: Vec<u8>) {
        let key = (round.successes, std::cmp::Reverse(round.collisions));
        if self.best.as_ref().is_none_or(|(k, _, _)| key > *k) {
            self.best = Some((key, blob, round.episode));
        }
        self.rounds.push(round);
    }

    /// The network to ship and after which episode it was taken: the best
    /// round's, or `last` (after `episodes`) when there was no round.
    fn result(self, last: Vec<u8>, episodes: usize) -> (Vec<u8>, usize, Vec<SelectionRound>) {
        match self.best {
            Some((_, blob, after)) => (blob, after, self.rounds),
            None => (last, episodes, self.rounds),
        }
    }
}

/// The firmware network's choice on `s`: the argmax of its outputs, as the MCU takes it.
fn greedy(mlp: &Mlp, s: &Inputs) -> Action {
    hybridnav_firmware::qlearning::argmax(&mlp.forward(s)).0
}

/// Seeds of the selection episodes: a stream of their own, apart from the
/// training episodes' (`episode_seed(seed, episode)`).
const SELECTION_SEED_SALT: u64 = 0x5e1e_c7ed_0000_0000;

/// Runs the greedy `actor` for `per_world` episodes in a copy of every world
/// (the same seeds every round, so rounds compare the networks alone).
fn score(
    actor: &Mlp,
    worlds: &[World],
    per_world: usize,
    round_episode: usize,
    ctx: &StepCtx,
    cfg: &TrainConfig,
) -> SelectionRound {
    let (mut successes, mut collisions) = (0, 0);
    for (wi, w) in worlds.iter().enumerate() {
        for j in 0..per_world {
            let mut world = w.clone();
            world.reset(episode_seed(cfg.seed ^ SELECTION_SEED_SALT, (wi * per_world + j) as u64));
            match greedy_episode(&mut world, |v, prev| greedy(actor, &v.inputs(actor, prev)), ctx, cfg.timeout_s) {
                Some(Outcome::Success) => successes += 1,
                Some(Outcome::Collision) => collisions += 1,
                _ => {}
            }
        }
    }
    SelectionRound { episode: round_episode, runs: worlds.len() * per_world, successes, collisions }
}

/// One episode of `world` (already reset) driven by `policy` without
/// exploration, the way training drives; how it ended (`None`: the
/// timeout).
fn greedy_episode(
    world: &mut World,
    policy: impl Fn(&View, Action) -> Action,
    ctx: &StepCtx,
    timeout_s: f64,
) -> Option<Outcome> {
    let mut view = View::start(world, ctx.ccfg.sensors);
    let mut prev = Action::Stop;
    for _ in 0..(timeout_s * 10.0) as usize {
        let a = policy(&view, prev);
        if let Some(end) = agent_step(world, &mut view, a, ctx).1 {
            return (end != Outcome::Timeout).then_some(end);
        }
        prev = a;
    }
    None
}

/// How a network's greedy episodes ended, by what it touched (see [`drive`]).
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct DriveCounts {
    /// Episodes driven.
    pub episodes: usize,
    /// Of which reached the goal.
    pub successes: usize,
    /// Of which ended touching the map (an obstacle or the edge).
    pub static_contacts: usize,
    /// Of which ended touching a mover.
    pub mover_contacts: usize,
    /// Of which timed out.
    pub timeouts: usize,
}

/// Drives the firmware network `blob` greedily — under the teacher's side
/// guard ([`TrainConfig::teacher_guard_mm`]) when `guard_mm` > 0 — for
/// `per_world` episodes in each of `worlds` (episode `k` of world `w` seeded
/// `episode_seed(seed, w · per_world + k)`), the way training drives (full
/// speed, one choice per 100 ms), and counts how the episodes ended: what a
/// teacher is worth before a student is trained from it.
pub fn drive(
    blob: &[u8],
    guard_mm: u16,
    worlds: &mut [World],
    per_world: usize,
    seed: u64,
    timeout_s: f64,
) -> Result<DriveCounts, TrainError> {
    let teacher = Teacher::from_blob(blob, 0, guard_mm)?;
    let ccfg = ControllerConfig::default();
    let ctx = StepCtx::new(&ccfg, 0.9);
    let mut c = DriveCounts::default();
    for (wi, world) in worlds.iter_mut().enumerate() {
        for k in 0..per_world {
            world.reset(episode_seed(seed, (wi * per_world + k) as u64));
            let end = greedy_episode(world, |v, prev| teacher.greedy(v, prev), &ctx, timeout_s);
            c.episodes += 1;
            match end {
                Some(Outcome::Success) => c.successes += 1,
                Some(_) => {
                    let radius = world.config().robot.radius_m;
                    match robot_contact(world.map(), world.movers(), world.pose().position(), radius) {
                        Some(Contact::Mover(_)) => c.mover_contacts += 1,
                        _ => c.static_contacts += 1,
                    }
                }
                None => c.timeouts += 1,
            }
        }
    }
    Ok(c)
}

struct Transition {
    s: Inputs,
    a: u32,
    r: f32,
    s2: Inputs,
    terminal: bool,
    /// The teacher's action in `s`, where it gave one: the large-margin
    /// loss's `a_E` (the action taken, `a`, is what TD learns from).
    label: Option<u32>,
}

/// The online network: one weight and bias Var per layer.
struct Net {
    layers: Vec<(Var, Var)>,
}

impl Net {
    /// Uniform ±1/√fan_in initialisation from the seed (candle's own random
    /// initialisers are not seeded per run).
    fn new(widths: &[usize], rng: &mut oorandom::Rand32, dev: &Device) -> Result<Net, TrainError> {
        let mut layers = Vec::new();
        for w in widths.windows(2) {
            let (n_in, n_out) = (w[0], w[1]);
            let k = 1.0 / (n_in as f32).sqrt();
            let mut u = |n: usize| -> Vec<f32> { (0..n).map(|_| (rng.rand_float() * 2.0 - 1.0) * k).collect() };
            let wt = Var::from_tensor(&Tensor::from_vec(u(n_in * n_out), (n_out, n_in), dev)?)?;
            let bt = Var::from_tensor(&Tensor::from_vec(u(n_out), n_out, dev)?)?;
            layers.push((wt, bt));
        }
        Ok(Net { layers })
    }

    fn vars(&self) -> Vec<Var> {
        self.layers.iter().flat_map(|(w, b)| [w.clone(), b.clone()]).collect()
    }

    /// Deep copies of the weights (the target network).
    fn snapshot(&self) -> Result<Vec<(Tensor, Tensor)>, TrainError> {
        self.layers.iter().map(|(w, b)| Ok((w.as_tensor().copy()?, b.as_tensor().copy()?))).collect()
    }

    fn forward(layers: &[(Tensor, Tensor)], x: &Tensor) -> Result<Tensor, TrainError> {
        let mut h = x.clone();
        for (i, (w, b)) in layers.iter().enumerate() {
            h = h.matmul(&w.t()?)?.broadcast_add(b)?;
            if i + 1 < layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    fn tensors(&self) -> Vec<(Tensor, Tensor)> {
        self.layers.iter().map(|(w, b)| (w.as_tensor().clone(), b.as_tensor().clone())).collect()
    }

    /// The firmware blob of the current weights.
    fn blob(&self, widths: &[usize], name: &str) -> Result<Vec<u8>, TrainError> {
        let mut params = Vec::new();
        for (w, b) in &self.layers {
            params.extend(w.as_tensor().flatten_all()?.to_vec1::<f32>()?);
            params.extend(b.as_tensor().to_vec1::<f32>()?);
        }
        let mut out = vec![0u8; 64 * 1024];
        let n = write_blob(name, widths, &params, FLAG_TRAINED, &mut out)
            .ok_or_else(|| TrainError::Shape(widths.into()))?;
        out.truncate(n);
        Ok(out)
    }
}

/// The controller's view of the readings: sanitised, a fault reusing the
/// last good value; and what it last saw.
#[derive(Clone)]
struct View {
    /// The sanitised distances (each the last good value of its sensor).
    last_good: [u16; 3],
    /// The earlier steps' `last_good`, as the controller keeps them.
    history: History,
    sensors: SensorConfig,
    /// Goal bearing and goal distance of the last reading.
    bearing: Option<f32>,
    goal: Option<f32>,
}

impl View {
    /// The first look of an episode.
    fn start(world: &mut World, sensors: SensorConfig) -> View {
        let mut v = View {
            last_good: [sensors.max_range_mm; 3],
            history: History::default(),
            sensors,
            bearing: None,
            goal: None,
        };
        v.read(&world.sense());
        v
    }

    /// The next control step's readings: the controller keeps the last
    /// step's in its history (after that step used them), then reads.
    fn see(&mut self, r: &Readings) {
        self.history.push(self.last_good);
        self.read(r);
    }

    fn read(&mut self, r: &Readings) {
        for (i, x) in r.tof.iter().enumerate() {
            if let Some(v) = sanitise_reading(*x, &self.sensors) {
                self.last_good[i] = v;
            }
        }
        self.bearing = r.goal.map(|g| g.bearing_rad).filter(|b| b.is_finite());
        self.goal = r.goal.map(|g| g.distance_m).filter(|d| d.is_finite());
    }

    /// The inputs of `mlp` after `prev`.
    fn inputs(&self, mlp: &Mlp, prev: Action) -> Inputs {
        self.inputs_of(mlp.widths()[0], prev)
    }

    /// The inputs of a network of `width` inputs after `prev`.
    fn inputs_of(&self, width: usize, prev: Action) -> Inputs {
        dqn_inputs(width, self.last_good, self.history.earlier(), self.sensors.max_range_mm, self.bearing, prev)
    }
}

/// Drives `a` at full speed for one agent step (held over `ctx.agent_steps`
/// 10 ms steps); returns the summed reward — the goal's or the collision's
/// added when the episode ends in it — and the end, if it came.
fn agent_step(world: &mut World, view: &mut View, a: Action, ctx: &StepCtx) -> (f32, Option<Outcome>) {
    let ccfg = ctx.ccfg;
    let mut r = 0.0f32;
    let mut end = None;
    for _ in 0..ctx.agent_steps {
        let res = world.step(MotorCommand::of(a, 1.0), 0.01);
        let goal0 = view.goal;
        view.see(&world.sense());
        let progress_m = match (goal0, view.goal) {
            (Some(g0), Some(g1)) => g0 - g1,
            _ => 0.0,
        };
        r += step_reward(&ccfg.reward, progress_m, view.last_good.iter().copied().min().unwrap_or(0));
        if let Some(o) = res.outcome() {
            end = Some(o);
            break;
        }
    }
    match end {
        Some(Outcome::Success) => r += ccfg.reward.goal,
        Some(Outcome::Collision) => r += ccfg.reward.collision,
        _ => {}
    }
    (r, end)
}

/// The teacher: a firmware network, corrected by rollouts when
/// `lookahead > 0`: its own action is tried on a copy of the world (then the
/// network drives for `lookahead` agent steps), and only if that ends in a
/// collision are the other actions tried the same way, the one with the
/// highest discounted return taken. A privileged teacher (in a dynamic world
/// the copy knows where the movers will be), but one that keeps the
/// network's choice wherever it is safe: what the learner is taught stays a
/// function of what it sees except where a crash is coming — an earlier
/// version that took the best return everywhere taught hesitation (stops and
/// turns that avoid near-miss penalties), which the learner could not tell
/// apart from the network's choices and learned as timeouts
/// (docs/experiment.md, *The trained DQN*).
struct Teacher {
    mlp: Mlp,
    lookahead: usize,
    guard_mm: u16,
}

impl Teacher {
    /// The teacher of a firmware blob (refused with the reactive shape when it
    /// does not load).
    fn from_blob(blob: &[u8], lookahead: usize, guard_mm: u16) -> Result<Teacher, TrainError> {
        let mlp = Mlp::from_blob(blob).map_err(|_| TrainError::Shape(vec![DQN_INPUTS, N_ACTIONS]))?;
        Ok(Teacher { mlp, lookahead, guard_mm })
    }

    fn greedy(&self, view: &View, prev: Action) -> Action {
        guard(greedy(&self.mlp, &view.inputs(&self.mlp, prev)), view.last_good, self.guard_mm)
    }

    /// The teacher's action in `world` as `view` sees it after `prev`.
    fn choose(&self, world: &World, view: &View, prev: Action, ctx: &StepCtx) -> Action {
        let own = self.greedy(view, prev);
        if self.lookahead == 0 {
            return own;
        }
        let (ret, end) = self.rollout(world, view, own, ctx);
        if end != Some(Outcome::Collision) {
            return own;
        }
        let mut best = (own, ret);
        for a in Action::ALL.into_iter().filter(|a| *a != own) {
            let (v, _) = self.rollout(world, view, a, ctx);
            if v > best.1 {
                best = (a, v);
            }
        }
        best.0
    }

    /// The discounted return of `first` and then the network, on copies, and
    /// how the copy's episode ended within the lookahead (if it did).
    fn rollout(&self, world: &World, view: &View, first: Action, ctx: &StepCtx) -> (f32, Option<Outcome>) {
        let (mut w, mut v) = (world.clone(), view.clone());
        let (mut a, mut ret, mut discount) = (first, 0.0f32, 1.0f32);
        for _ in 0..=self.lookahead {
            let (r, end) = agent_step(&mut w, &mut v, a, ctx);
            ret += discount * r;
            if matches!(end, Some(Outcome::Success | Outcome::Collision)) {
                return (ret, end);
            }
            discount *= ctx.gamma;
            a = self.greedy(&v, a);
        }
        (ret, None)
    }
}

/// Front reading below which the guard does not drive forward instead of a
/// refused turn, millimetres: where the hand-set network itself calls the
/// front blocked (its unit h7, 0.3 m).
const GUARD_FRONT_OPEN_MM: u16 = 300;

/// The side guard on a teacher's choice `a` at the sanitised readings `d`
/// (front, left, right), `guard_mm` > 0: a turn toward a side that reads
/// closer than `guard_mm` becomes forward where the front is open (beyond
/// [`GUARD_FRONT_OPEN_MM`]) and the other turn where it is not; forward with
/// either side closer than half of `guard_mm` becomes a turn away from the
/// closer side. The hand-set network weighs the sides only against each other
/// and the goal's bearing outweighs them, so it turns into and scrapes past
/// obstacles at its flanks — most of its collisions on generated worlds (its
/// pivot turns swing the body 5 cm toward the turn). The guard reads only what
/// the student sees, so what it teaches is a function of the student's inputs.
fn guard(a: Action, d: [u16; 3], guard_mm: u16) -> Action {
    if guard_mm == 0 {
        return a;
    }
    let [front, left, right] = d;
    let a = match a {
        Action::Left if left < guard_mm => {
            if front > GUARD_FRONT_OPEN_MM {
                Action::Forward
            } else {
                Action::Right
            }
        }
        Action::Right if right < guard_mm => {
            if front > GUARD_FRONT_OPEN_MM {
                Action::Forward
            } else {
                Action::Left
            }
        }
        a => a,
    };
    if a == Action::Forward && left.min(right) < guard_mm / 2 {
        if left < right { Action::Right } else { Action::Left }
    } else {
        a
    }
}

/// What every agent step needs to know.
struct StepCtx<'a> {
    ccfg: &'a ControllerConfig,
    agent_steps: usize,
    gamma: f32,
}

impl<'a> StepCtx<'a> {
    /// The controller's agent period (at least one 10 ms step) under `ccfg`.
    fn new(ccfg: &'a ControllerConfig, gamma: f32) -> Self {
        StepCtx { ccfg, agent_steps: usize::from(ccfg.learning.agent_period_steps.max(1)), gamma }
    }
}

/// The teacher acts in the first `teacher_episodes` episodes (when it exists).
fn teacher_acts(cfg: &TrainConfig, episode: usize) -> bool {
    cfg.teacher.is_some() && episode < cfg.teacher_episodes
}

/// ε of an episode: the teacher's while it acts, then the learner's schedule,
/// falling linearly over `epsilon_decay_share` of the learner's episodes.
fn epsilon_at(cfg: &TrainConfig, episode: usize) -> f32 {
    if teacher_acts(cfg, episode) {
        return cfg.teacher_epsilon;
    }
    let first = if cfg.teacher.is_some() { cfg.teacher_episodes.min(cfg.episodes) } else { 0 };
    let span = ((cfg.episodes - first) as f32 * cfg.epsilon_decay_share).max(1.0);
    let t = ((episode - first) as f32 / span).min(1.0);
    cfg.epsilon_start + (cfg.epsilon_end - cfg.epsilon_start) * t
}

/// The large-margin loss on demonstrations, `max_a [Q(s,a) + m·(a ≠ a_E)] − Q(s,a_E)`.
/// `a_e` holds one demonstrated action per row of `q`.
fn margin_loss(q: &Tensor, a_e: &[u32], margin: f32, dev: &Device) -> Result<Tensor, TrainError> {
    let n = a_e.len();
    let m: Vec<f32> =
        a_e.iter().flat_map(|a| (0..N_ACTIONS as u32).map(move |k| if k == *a { 0.0 } else { margin })).collect();
    let m = Tensor::from_vec(m, (n, N_ACTIONS), dev)?;
    let best = (q + m)?.max(D::Minus1)?;
    let taken = q.gather(&Tensor::from_vec(a_e.to_vec(), (n, 1), dev)?, 1)?.squeeze(1)?;
    Ok((best - taken)?.mean_all()?)
}

/// The network being trained, its target copy, its optimiser and the
/// firmware network the actor runs (loaded from the blob it would ship as).
struct Learner {
    net: Net,
    target: Vec<(Tensor, Tensor)>,
    opt: AdamW,
    widths: Vec<usize>,
    actor: Mlp,
    updates: usize,
}

impl Learner {
    fn new(cfg: &TrainConfig, rng: &mut oorandom::Rand32, dev: &Device) -> Result<Learner, TrainError> {
        if !matches!(cfg.inputs, DQN_INPUTS | DQN_HISTORY_INPUTS) {
            return Err(TrainError::Shape(vec![cfg.inputs, N_ACTIONS]));
        }
        let widths: Vec<usize> =
            std::iter::once(cfg.inputs).chain(cfg.hidden.iter().copied()).chain([N_ACTIONS]).collect();
        let net = Net::new(&widths, rng, dev)?;
        let target = net.snapshot()?;
        let opt = AdamW::new(net.vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 0.0, ..Default::default() })?;
        let actor = actor_of(&net, &widths, &cfg.name)?;
        Ok(Learner { net, target, opt, widths, actor, updates: 0 })
    }

    /// The actor's greedy action on `s`.
    fn greedy(&self, s: &Inputs) -> Action {
        greedy(&self.actor, s)
    }

    /// One update on `batch`; copies the target and the actor when due.
    fn learn(&mut self, batch: &[&Transition], cfg: &TrainConfig, dev: &Device) -> Result<(), TrainError> {
        update(&self.net, &self.target, &mut self.opt, batch, cfg, dev)?;
        self.updates += 1;
        if self.updates.is_multiple_of(cfg.target_every.max(1)) {
            self.target = self.net.snapshot()?;
        }
        if self.updates.is_multiple_of(cfg.actor_sync.max(1)) {
            self.actor = actor_of(&self.net, &self.widths, &cfg.name)?;
        }
        Ok(())
    }
}

/// The firmware's network with `net`'s current weights, through its blob.
fn actor_of(net: &Net, widths: &[usize], name: &str) -> Result<Mlp, TrainError> {
    Mlp::from_blob(&net.blob(widths, name)?).map_err(|_| TrainError::Shape(widths.to_vec()))
}

/// One double-DQN update on a sampled batch (the rows with a teacher's label
/// add the large-margin loss); returns the loss.
fn update(
    net: &Net,
    target: &[(Tensor, Tensor)],
    opt: &mut AdamW,
    batch: &[&Transition],
    cfg: &TrainConfig,
    dev: &Device,
) -> Result<f32, TrainError> {
    let n = batch.len();
    let gamma = cfg.gamma;
    let width = cfg.inputs;
    let flat =
        |f: &dyn Fn(&Transition) -> Inputs| -> Vec<f32> { batch.iter().flat_map(|t| f(t)[..width].to_vec()).collect() };
    let s = Tensor::from_vec(flat(&|t| t.s), (n, width), dev)?;
    let s2 = Tensor::from_vec(flat(&|t| t.s2), (n, width), dev)?;
    let a = Tensor::from_vec(batch.iter().map(|t| t.a).collect::<Vec<u32>>(), (n, 1), dev)?;
    let r = Tensor::from_vec(batch.iter().map(|t| t.r).collect::<Vec<f32>>(), n, dev)?;
    let live = Tensor::from_vec(batch.iter().map(|t| f32::from(u8::from(!t.terminal))).collect::<Vec<f32>>(), n, dev)?;
    let online = net.tensors();
    // Double DQN: the online network picks a', the target network values it.
    let next_a = Net::forward(&online, &s2)?.detach().argmax_keepdim(D::Minus1)?;
    let next_q = Net::forward(target, &s2)?.gather(&next_a, 1)?.squeeze(1)?;
    let y = (r + (next_q * live)?.affine(f64::from(gamma), 0.0)?)?.detach();
    let q_all = Net::forward(&online, &s)?;
    let q = q_all.gather(&a, 1)?.squeeze(1)?;
    // Huber: 0.5·min(|d|,1)² + (|d| − min(|d|,1)).
    let d = (q - y)?.abs()?;
    let m = d.clamp(0f32, 1f32)?;
    let mut loss = ((m.sqr()? * 0.5)? + (d - m)?)?.mean_all()?;
    let (rows, labels): (Vec<u32>, Vec<u32>) =
        batch.iter().enumerate().filter_map(|(i, t)| t.label.map(|l| (i as u32, l))).unzip();
    if !rows.is_empty() && cfg.demo_weight > 0.0 {
        let n_l = rows.len();
        let q_l = q_all.index_select(&Tensor::from_vec(rows, n_l, dev)?, 0)?;
        let je = margin_loss(&q_l, &labels, cfg.demo_margin, dev)?;
        loss = (loss + je.affine(f64::from(cfg.demo_weight), 0.0)?)?;
    }
    opt.backward_step(&loss)?;
    Ok(loss.to_dtype(DType::F32)?.to_scalar::<f32>()?)
}

/// Where transitions are kept: the replay ring and the demonstrations (never
/// overwritten).
struct Memory {
    replay: Vec<Transition>,
    next_slot: usize,
    demos: Vec<Transition>,
    capacity: usize,
}

impl Memory {
    fn keep(&mut self, t: Transition, demonstration: bool) {
        if demonstration {
            self.demos.push(t);
        } else if self.replay.len() < self.capacity {
            self.replay.push(t);
        } else {
            self.replay[self.next_slot] = t;
            self.next_slot = (self.next_slot + 1) % self.capacity;
        }
    }

    fn len(&self) -> usize {
        self.replay.len() + self.demos.len()
    }
}

/// Trains a network in `worlds` (cycled episode by episode); `progress` is
/// told about every episode.
pub fn train(
    worlds: &mut [World],
    cfg: &TrainConfig,
    mut progress: impl FnMut(&EpisodeLog),
) -> Result<Trained, TrainError> {
    if worlds.is_empty() {
        return Err(TrainError::NoWorld);
    }
    let dev = Device::Cpu;
    let mut rng = oorandom::Rand32::new(cfg.seed);
    let mut learner = Learner::new(cfg, &mut rng, &dev)?;
    let teacher = match &cfg.teacher {
        Some(b) => Some(Teacher::from_blob(b, cfg.teacher_lookahead, cfg.teacher_guard_mm)?),
        None => None,
    };
    let ccfg = ControllerConfig::default();
    let ctx = StepCtx::new(&ccfg, cfg.gamma);
    let mut mem = Memory {
        replay: Vec::with_capacity(cfg.replay.min(1 << 20)),
        next_slot: 0,
        demos: Vec::new(),
        capacity: cfg.replay,
    };
    let (mut transitions, mut labelled) = (0usize, 0usize);
    let mut logs = Vec::with_capacity(cfg.episodes);
    let mut selection = Selection::default();
    for ep in 0..cfg.episodes {
        let wi = ep % worlds.len();
        let world = &mut worlds[wi];
        world.reset(episode_seed(cfg.seed, ep as u64));
        let epsilon = epsilon_at(cfg, ep);
        let teaching = teacher.as_ref().filter(|_| teacher_acts(cfg, ep));
        // DAgger: the teacher labels the states the learner visits.
        let labelling = teacher.as_ref().filter(|_| teaching.is_none() && cfg.dagger);
        let mut view = View::start(world, ccfg.sensors);
        let mut prev = Action::Stop;
        let (mut ret, mut steps) = (0.0f32, 0usize);
        let timeout_steps = (cfg.timeout_s * 10.0) as usize;
        let outcome = loop {
            let s = view.inputs_of(cfg.inputs, prev);
            let explore = rng.rand_float() < epsilon;
            let a = if explore {
                Action::ALL[rng.rand_range(0..N_ACTIONS as u32) as usize]
            } else if let Some(t) = teaching {
                t.choose(world, &view, prev, &ctx)
            } else {
                learner.greedy(&s)
            };
            let label = match (teaching, labelling) {
                (Some(_), _) => (!explore).then_some(a.index() as u32),
                (None, Some(t)) => Some(t.choose(world, &view, prev, &ctx).index() as u32),
                (None, None) => None,
            };
            let (r, end) = agent_step(world, &mut view, a, &ctx);
            steps += 1;
            let (terminal, name) = match end {
                Some(Outcome::Success) => (true, Some("success")),
                Some(Outcome::Collision) => (true, Some("collision")),
                Some(Outcome::Timeout) => (false, Some("timeout")),
                None if steps >= timeout_steps => (false, Some("timeout")),
                None => (false, None),
            };
            ret += r;
            let t = Transition { s, a: a.index() as u32, r, s2: view.inputs_of(cfg.inputs, a), terminal, label };
            mem.keep(t, teaching.is_some() && !explore);
            transitions += 1;
            labelled += usize::from(labelling.is_some());
            prev = a;
            if mem.len() >= cfg.warmup.max(cfg.batch) {
                let batch = sample_batch(&mem.replay, &mem.demos, cfg, &mut rng);
                learner.learn(&batch, cfg, &dev)?;
            }
            if let Some(n) = name {
                break n;
            }
        };
        let log = EpisodeLog { episode: ep, world: wi, outcome, episode_return: ret, steps, epsilon };
        progress(&log);
        logs.push(log);
        if cfg.select_every > 0 && (ep + 1).is_multiple_of(cfg.select_every) {
            let blob = learner.net.blob(&learner.widths, &cfg.name)?;
            let actor = Mlp::from_blob(&blob).map_err(|_| TrainError::Shape(learner.widths.clone()))?;
            selection.offer(score(&actor, worlds, cfg.select_episodes.max(1), ep + 1, &ctx, cfg), blob);
        }
    }
    let (blob, chosen_after, selection) = selection.result(learner.net.blob(&learner.widths, &cfg.name)?, cfg.episodes);
    Ok(Trained {
        blob,
        selection,
        chosen_after,
        episodes: logs,
        updates: learner.updates,
        transitions,
        demonstrations: mem.demos.len(),
        labelled,
    })
}

/// A batch of `cfg.batch` uniform samples: first `demo_share` of it from the
/// demonstrations (when there are any), the rest from the replay buffer (or
/// all from the demonstrations while the buffer is empty).
fn sample_batch<'a>(
    replay: &'a [Transition],
    demos: &'a [Transition],
    cfg: &TrainConfig,
    rng: &mut oorandom::Rand32,
) -> Vec<&'a Transition> {
    let n_demo = if demos.is_empty() {
        0
    } else if replay.is_empty() {
        cfg.batch
    } else {
        ((cfg.batch as f32 * cfg.demo_share).round() as usize).min(cfg.batch)
    };
    let mut out = Vec::with_capacity(cfg.batch);
    for _ in 0..n_demo {
        out.push(&demos[rng.rand_range(0..demos.len() as u32) as usize]);
    }
    for _ in n_demo..cfg.batch {
        out.push(&replay[rng.rand_range(0..replay.len() as u32) as usize]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use hybridnav_sim::{OccupancyGrid, Point, Pose, Scenario};

    /// An empty room: the goal straight ahead, nothing in the way.
    fn room() -> World {
        let rows: Vec<String> =
            (0..40).map(|y| if y == 0 || y == 39 { "#".repeat(40) } else { format!("#{}#", ".".repeat(38)) }).collect();
        let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
        let grid = OccupancyGrid::from_ascii(&refs, 0.05, Point::new(0.0, 0.0)).unwrap();
        World::new(grid, Pose::new(0.4, 1.0, 0.0), Point::new(1.6, 1.0), Scenario::Static, 1).unwrap()
    }

    #[test]
    fn a_short_run_learns_to_drive_to_a_goal_ahead_and_exports_a_trained_blob() {
        let cfg = TrainConfig {
            episodes: 200,
            hidden: vec![8],
            warmup: 200,
            target_every: 100,
            timeout_s: 10.0,
            epsilon_decay_share: 0.5,
            ..TrainConfig::default()
        };
        let mut worlds = [room()];
        let t = train(&mut worlds, &cfg, |_| {}).unwrap();
        assert_eq!(t.episodes.len(), 200);
        assert!(t.updates > 0);
        let mlp = Mlp::from_blob(&t.blob).unwrap();
        assert!(mlp.trained(), "the blob says it was trained");
        assert_eq!(mlp.widths(), &[9, 8, 4]);
        // Open road, goal dead ahead: the trained network drives forward.
        let x = dqn_inputs(9, [1400, 1900, 1900], None, 2000, Some(0.0), Action::Forward);
        let q = mlp.forward(&x);
        let outcomes: Vec<_> = t.episodes.iter().map(|e| (e.outcome, e.steps)).collect();
        assert_eq!(hybridnav_firmware::qlearning::argmax(&q).0, Action::Forward, "{q:?} {outcomes:?}");
        let late: Vec<_> = t.episodes[150..].iter().filter(|e| e.outcome == "success").collect();
        assert!(late.len() >= 40, "{:?}", &t.episodes[150..]);
        // Reproducible: the same seed gives the same bytes.
        let again = train(&mut [room()], &cfg, |_| {}).unwrap();
        assert_eq!(again.blob, t.blob);
    }

    #[test]
    fn selection_rounds_score_the_networks_and_the_chosen_one_is_shipped() {
        let mut cfg = TrainConfig {
            episodes: 60,
            hidden: vec![8],
            warmup: 100,
            target_every: 50,
            timeout_s: 10.0,
            select_every: 10,
            select_episodes: 2,
            ..taught(Action::Forward)
        };
        cfg.teacher_episodes = 10;
        let mut worlds = [room()];
        let t = train(&mut worlds, &cfg, |_| {}).unwrap();
        assert_eq!(t.selection.len(), 6);
        let best = t.selection.iter().max_by_key(|r| (r.successes, std::cmp::Reverse(r.collisions))).unwrap();
        let first_best =
            t.selection.iter().find(|r| (r.successes, r.collisions) == (best.successes, best.collisions)).unwrap();
        assert_eq!(t.chosen_after, first_best.episode, "{:?}", t.selection);
        // The blob is that round's network: scored again, it does exactly as well.
        let ccfg = ControllerConfig::default();
        let ctx = StepCtx { ccfg: &ccfg, agent_steps: usize::from(ccfg.learning.agent_period_steps), gamma: cfg.gamma };
        let again = score(&Mlp::from_blob(&t.blob).unwrap(), &worlds, 2, t.chosen_after, &ctx, &cfg);
        assert_eq!((again.successes, again.collisions), (first_best.successes, first_best.collisions));
        // Off: no rounds, the last network.
        let off = train(&mut [room()], &TrainConfig { select_every: 0, ..cfg.clone() }, |_| {}).unwrap();
        assert!(off.selection.is_empty());
        assert_eq!(off.chosen_after, cfg.episodes);
    }

    #[test]
    fn drive_counts_each_end_by_what_the_robot_touched() {
        // The room's goal is 1.2 m ahead: forward reaches it, stop times out.
        let counts = |a, guard_mm, world: World| drive(&always(a), guard_mm, &mut [world], 2, 3, 10.0).unwrap();
        assert_eq!(counts(Action::Forward, 0, room()), DriveCounts { episodes: 2, successes: 2, ..Default::default() });
        assert_eq!(counts(Action::Stop, 0, room()), DriveCounts { episodes: 2, timeouts: 2, ..Default::default() });
        // Facing the wall with the goal behind: forward hits the map.
        let wall = || {
            World::new(room().map().clone(), Pose::new(1.7, 1.0, 0.0), Point::new(0.4, 1.0), Scenario::Static, 1)
                .unwrap()
        };
        assert_eq!(
            counts(Action::Forward, 0, wall()),
            DriveCounts { episodes: 2, static_contacts: 2, ..Default::default() }
        );
        // Along the south wall 0.1 m away, "always left" (away from it, north)
        // is left alone by the guard; "always right" turns into the wall and
        // the guard sends it forward instead, to the goal.
        let flank = || {
            World::new(room().map().clone(), Pose::new(0.4, 0.15, 0.0), Point::new(1.6, 0.15), Scenario::Static, 1)
                .unwrap()
        };
        assert_eq!(counts(Action::Right, 0, flank()).static_contacts, 2);
        assert_eq!(counts(Action::Right, 500, flank()).successes, 2);
        // Twenty movers walking the line halfway to the goal, nothing else in
        // the way: forward ends on a mover, never on the map.
        let crowd = || {
            let movers = hybridnav_sim::movers::MoverParams { count: 20, ..Default::default() };
            let cfg = hybridnav_sim::WorldConfig { movers, ..Default::default() };
            World::with_config(room().map().clone(), room().start(), room().goal(), Scenario::Dynamic, 1, cfg).unwrap()
        };
        assert_eq!(
            counts(Action::Forward, 0, crowd()),
            DriveCounts { episodes: 2, mover_contacts: 2, ..Default::default() }
        );
    }

    #[test]
    fn the_guard_turns_the_teacher_away_from_a_close_flank_and_nowhere_else() {
        use Action::{Forward, Left, Right, Stop};
        // A turn toward a side closer than the guard: forward where the front is open, else the other turn.
        assert_eq!(guard(Left, [1000, 400, 1500], 500), Forward);
        assert_eq!(guard(Left, [250, 400, 1500], 500), Right);
        assert_eq!(guard(Right, [1000, 1500, 499], 500), Forward);
        assert_eq!(guard(Right, [300, 1500, 100], 500), Left);
        // Forward past a side closer than half the guard: away from the closer side.
        assert_eq!(guard(Forward, [1000, 200, 1500], 500), Right);
        assert_eq!(guard(Forward, [1000, 1500, 249], 500), Left);
        // A refused turn that would scrape a flank turns away from it instead.
        assert_eq!(guard(Left, [1000, 100, 1500], 500), Right);
        // Room on the side turned to, forward with the flanks clear, stop: unchanged.
        assert_eq!(guard(Left, [200, 500, 100], 500), Left);
        assert_eq!(guard(Forward, [1000, 250, 250], 500), Forward);
        assert_eq!(guard(Stop, [30, 30, 30], 500), Stop);
        // Off: the network's choice, whatever the readings.
        for a in Action::ALL {
            assert_eq!(guard(a, [30, 30, 30], 0), a);
        }
    }

    #[test]
    fn the_best_round_is_kept_and_the_earlier_one_on_a_tie() {
        let round = |episode, successes, collisions| SelectionRound { episode, runs: 10, successes, collisions };
        let mut s = Selection::default();
        for (i, (ok, crash)) in [(2, 8), (5, 5), (5, 3), (5, 3), (4, 0)].into_iter().enumerate() {
            s.offer(round(10 * (i + 1), ok, crash), vec![i as u8]);
        }
        let (blob, after, rounds) = s.result(vec![99], 50);
        // Most successes first, then fewest collisions; of the equal (5, 3) the earlier.
        assert_eq!((blob, after, rounds.len()), (vec![2], 30, 5));
        assert_eq!(Selection::default().result(vec![99], 50), (vec![99], 50, vec![]));
    }

    #[test]
    fn the_margin_loss_is_zero_only_when_the_demonstrated_action_leads_by_the_margin() {
        let dev = Device::Cpu;
        let q = Tensor::from_vec(vec![1f32, 2.0, 0.0, 0.0, 3.0, 1.0, 0.0, 0.0], (2, 4), &dev).unwrap();
        let per = |a: u32| margin_loss(&q, &[a, 0], 0.8, &dev).unwrap().to_scalar::<f32>().unwrap();
        // Row 0 demonstrated forward: max(1, 2.8, 0.8, 0.8) − 1 = 1.8; row 1 leads by 2: 0.
        assert!((per(0) - 0.9).abs() < 1e-6, "{}", per(0));
        // Row 0 demonstrated left (2 leads 1 by 1 ≥ 0.8): 0.
        assert!(per(1).abs() < 1e-6, "{}", per(1));
    }

    /// A 9-4 network that always chooses `a`.
    fn always(a: Action) -> Vec<u8> {
        let mut params = vec![0f32; 9 * 4 + 4];
        params[9 * 4 + a.index()] = 1.0;
        let mut buf = [0u8; 512];
        let n = write_blob("always", &[9, 4], &params, 0, &mut buf).unwrap();
        buf[..n].to_vec()
    }

    /// How many of nine states like the room's the network chooses `a` in.
    fn chooses(blob: &[u8], a: Action) -> usize {
        let mlp = Mlp::from_blob(blob).unwrap();
        [(1400, 1900, 1900), (1000, 1500, 1800), (1900, 1900, 1900)]
            .into_iter()
            .flat_map(|(f, l, r)| [-1.0f32, 0.0, 1.0].map(move |b| (f, l, r, b)))
            .filter(|(f, l, r, b)| {
                let x = dqn_inputs(mlp.widths()[0], [*f, *l, *r], None, 2000, Some(*b), a);
                hybridnav_firmware::qlearning::argmax(&mlp.forward(&x)).0 == a
            })
            .count()
    }

    #[test]
    fn the_rollout_teacher_refuses_the_collision_its_network_drives_into() {
        // Facing the east wall 0.15 m away, the goal behind: "always forward" hits it.
        let mut world =
            World::new(room().map().clone(), Pose::new(1.7, 1.0, 0.0), Point::new(0.4, 1.0), Scenario::Static, 1)
                .unwrap();
        let blob = always(Action::Forward);
        let ccfg = ControllerConfig::default();
        let ctx = StepCtx { ccfg: &ccfg, agent_steps: 10, gamma: 0.9 };
        let view = View::start(&mut world, ccfg.sensors);
        let plain = Teacher { mlp: Mlp::from_blob(&blob).unwrap(), lookahead: 0, guard_mm: 0 };
        assert_eq!(plain.choose(&world, &view, Action::Stop, &ctx), Action::Forward);
        // Driven by the network alone, the copy collides within the lookahead.
        let (mut copy, mut v) = (world.clone(), view.clone());
        let end = (0..=10).find_map(|_| agent_step(&mut copy, &mut v, Action::Forward, &ctx).1);
        assert_eq!(end, Some(Outcome::Collision));
        let rollout = Teacher { mlp: Mlp::from_blob(&blob).unwrap(), lookahead: 10, guard_mm: 0 };
        assert_ne!(rollout.choose(&world, &view, Action::Stop, &ctx), Action::Forward);
    }

    /// A short run in the room with a teacher that always chooses `a`.
    fn taught(a: Action) -> TrainConfig {
        TrainConfig {
            episodes: 20,
            hidden: vec![8],
            warmup: 64,
            timeout_s: 5.0,
            teacher: Some(always(a)),
            ..TrainConfig::default()
        }
    }

    #[test]
    fn dagger_labels_teach_in_the_learners_own_states() {
        // The teacher never drives; it only labels what the learner does.
        let cfg = TrainConfig { teacher_episodes: 0, dagger: true, ..taught(Action::Left) };
        let t = train(&mut [room()], &cfg, |_| {}).unwrap();
        assert_eq!(t.demonstrations, 0);
        assert_eq!(t.labelled, t.transitions);
        assert!(chooses(&t.blob, Action::Left) >= 8, "{} of 9", chooses(&t.blob, Action::Left));
        // The labels decide: taught right, the same run turns right.
        let right =
            train(&mut [room()], &TrainConfig { teacher_episodes: 0, dagger: true, ..taught(Action::Right) }, |_| {})
                .unwrap();
        assert!(chooses(&right.blob, Action::Right) >= 8, "{} of 9", chooses(&right.blob, Action::Right));
    }

    #[test]
    fn demonstrations_teach_the_teachers_choice_even_where_it_is_not_the_best() {
        // A teacher that always turns left, in a room whose goal is straight ahead.
        let cfg = TrainConfig { teacher_episodes: 20, teacher_epsilon: 0.0, ..taught(Action::Left) };
        let t = train(&mut [room()], &cfg, |_| {}).unwrap();
        assert!(t.demonstrations > 500, "{}", t.demonstrations);
        // On states like the ones it was shown, the learner turns left as taught.
        let left = chooses(&t.blob, Action::Left);
        assert!(left >= 8, "{left} of 9");
    }
}
