//! The 100 Hz control loop: [`Controller::step`] ties sensors, state, policy,
//! advice, shield, decision function and telemetry together.
//!
//! One step never blocks and never allocates. Bytes from the Pi are handed to
//! [`Controller::receive`] whenever they arrive; decoded advice waits in a
//! two-slot queue for the next step. The loop never waits for the Pi: without
//! advice the local policy simply keeps driving.
//!
//! ## The tick: motors first
//!
//! A step has two halves. [`Controller::command`] goes from the readings to the
//! motor command — sanitise, apply queued advice, the state, the reward, the
//! shield, the Q update and the policy's choice — and nothing else: frames it
//! produces (a Hello, an advice's Outcome) are queued as messages, not encoded.
//! [`Commanded::finish`] then does the rest: it encodes the queued frames, ends
//! horizons, runs the decision function (triggers), sends heartbeats and
//! telemetry. [`Controller::step`] is both in one call. The board drives the
//! motors between the two, and decodes the Pi's bytes
//! ([`Controller::receive`], at most [`RX_BYTES_PER_STEP`] per tick) after
//! them; the decisions are the same either way, only the time to the motor
//! command changes (docs/firmware-qemu.md measures both halves).
//!
//! ## Advice over time
//!
//! * **Parameters are lent, not given.** An advised ε, α or speed holds for
//!   the advice's TTL (at most `advice.max_ttl_ms`), then the controller's own
//!   value returns — the ε schedule, the configured α, the initial speed. An
//!   episode end returns them too. [`Controller::epsilon`], [`Controller::alpha`]
//!   and [`Controller::speed`] report the value in force.
//! * **Anytime advice.** An advice of source `rules` is provisional: the
//!   rule-based advisor answered at once, and a final advice for the same
//!   trigger and round follows. A final advice with the same content confirms
//!   it (the running advice continues under the final's id); one with other
//!   content replaces it, but only while the provisional advice is still
//!   being driven — a final advice that arrives after that is too late for
//!   the situation it answers and is ignored (counted in `advice_ignored`).
//! * **Horizons.** Every trigger opens a [`crate::horizon`] measurement whose
//!   Horizon frame follows `advice.horizon_ms` later.
//!
//! ## Actions → motors
//!
//! Duty cycles (left, right) at speed scale 1, in [−1, 1]: Forward (1, 1);
//! Left (0, 0.8); Right (0.8, 0); Stop (0, 0). With the AlphaBot2-like robot of the
//! simulator (0.30 m/s top wheel speed, 0.10 m track) a turn moves forward at
//! 0.12 m/s while rotating at 2.4 rad/s (radius 5 cm). The speed scale multiplies
//! all duties.
//!
//! ## Link budget (115 200 baud, 8N1 = 11 520 bytes/s)
//!
//! | frame | bytes on the wire (typical) | rate | bytes/s | share |
//! |---|---|---|---|---|
//! | Telemetry | ≈ 62 | 20 Hz (every 5th step) | 1 240 | 10.8 % |
//! | Heartbeat | ≈ 27 | 1 Hz | 27 | 0.2 % |
//! | Trigger | 40–90 | ≤ 1 Hz (cooldowns, one in flight) | ≤ 90 | ≤ 0.8 % |
//! | Outcome | ≈ 30 | ≤ 1 Hz | ≤ 30 | ≤ 0.3 % |
//!
//! At 100 Hz, unthrottled telemetry alone would take 6 200 bytes/s (54 %) and
//! every frame would delay the next advice-carrying frame by 5.4 ms. A byte
//! credit of `bytes_per_s / 100` per step (115 bytes, capped at 0.1 s worth)
//! enforces the budget: telemetry is sent only while the credit exceeds the frame
//! plus a 256-byte reserve; triggers, outcomes and heartbeats are always sent.
//! The test `link_budget_holds_at_100_hz` measures the bytes per second.

use crate::advice::{ActiveAdvice, Phase, Rejection, ValidAdvice, shield_allows, validate};
use crate::config::ControllerConfig;
use crate::decision::{AgentSample, DecisionFunction, Observation};
use crate::discretise::{Band, State};
use crate::dqn::{History, Inputs, Mlp, Scratch, dqn_inputs};
use crate::horizon::HorizonTracker;
use crate::qlearning::{QTable, argmax, decay_epsilon, epsilon_greedy};
use crate::reward::step_reward;
use heapless::{Deque, Vec};
use hybridnav_protocol::{
    Action, AdviceSource, Decoder, FIRMWARE_VERSION, Heartbeat, Hello, HorizonEnd, McuCounters, Message, N_ACTIONS,
    Outcome, Policy, Situation, Telemetry, TelemetryFlags, Trigger, encode,
};

/// Size of the per-step output frame buffer.
pub const OUT_BUF: usize = 768;

/// Most bytes from the Pi a board hands to [`Controller::receive`] per 10 ms
/// tick: 115 200 baud 8N1 carries 11 520 bytes/s, 115.2 per tick, rounded up.
/// The rest waits for the next tick, so decoding is bounded per tick.
pub const RX_BYTES_PER_STEP: usize = 116;

/// Frames a step may queue before its motor command: a Hello and up to three
/// Outcomes (two applied advices each ending the one before, one shield refusal).
const EARLY_FRAMES: usize = 4;

/// Horizons measured at once (triggers within `horizon_ms` of each other); a
/// further trigger ends the oldest early.
pub const MAX_HORIZONS: usize = 4;

const LENT_EPSILON: usize = 0;
const LENT_ALPHA: usize = 1;
const LENT_SPEED: usize = 2;

/// Why a sensor read produced no distance.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SensorFault {
    /// The I²C transaction failed (NACK, arbitration, bus error).
    Bus,
    /// The sensor did not finish a measurement in time.
    Timeout,
}

/// One ToF read: a distance in mm or a fault.
pub type Reading = Result<u16, SensorFault>;

/// Where the goal is, relative to the robot (odometry on the board, truth in the
/// simulator).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GoalFix {
    /// Bearing in radians, positive to the left.
    pub bearing_rad: f32,
    /// Distance in metres.
    pub distance_m: f32,
}

/// One ToF read as the loop uses it: "no target" (8190/8191) is the maximum
/// range, other values are clamped to [min, max] range; `None` for a fault or
/// a value no sensor can send (above 8191). The simulator's DQN training uses
/// the same function, so the network learns on what the firmware will feed it.
pub fn sanitise_reading(r: Reading, s: &crate::config::SensorConfig) -> Option<u16> {
    match r {
        // 8190/8191: the VL53L0X's "no target in range".
        Ok(8190..=8191) => Some(s.max_range_mm),
        // Nothing above 8191 can come from the sensor: a corrupt read.
        Ok(v) if v > 8191 => None,
        Ok(v) => Some(v.clamp(s.min_range_mm, s.max_range_mm)),
        Err(_) => None,
    }
}

/// The inputs of one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Readings {
    /// Front, front-left, front-right.
    pub tof: [Reading; 3],
    /// Goal fix, if any.
    pub goal: Option<GoalFix>,
}

/// Wheel duty cycles in [−1, 1]; positive drives forward.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct MotorCommand {
    /// Left wheel.
    pub left: f32,
    /// Right wheel.
    pub right: f32,
}

impl MotorCommand {
    /// Motors off.
    pub const STOP: MotorCommand = MotorCommand { left: 0.0, right: 0.0 };

    /// The duties of an action at a speed scale (see the module docs).
    pub fn of(action: Action, speed: f32) -> MotorCommand {
        let (l, r) = match action {
            Action::Forward => (1.0, 1.0),
            Action::Left => (0.0, 0.8),
            Action::Right => (0.8, 0.0),
            Action::Stop => (0.0, 0.0),
        };
        MotorCommand { left: l * speed, right: r * speed }
    }
}

/// How an episode ended (told by the simulator or the board's supervisor).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpisodeEnd {
    /// The goal was reached.
    Goal,
    /// The robot hit something.
    Collision,
    /// Time ran out.
    Timeout,
}

/// The policy backend.
#[derive(Clone, Debug)]
// No allocator on the MCU: the network's weights (8 KiB) live inline, and a
// Q-learning controller carries the unused room (one controller per board).
#[allow(clippy::large_enum_variant)]
pub enum PolicyKind {
    /// Tabular Q-learning.
    QLearning,
    /// A DQN trained off-board (its blob says whether it was trained or hand-set).
    Dqn(Mlp),
}

/// What happened in a step, for the host (simulator plots, QEMU report).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct StepEvents {
    /// The policy chose (and the table learned) in this step.
    pub agent_step: bool,
    /// The choice was a random exploration.
    pub explored: bool,
    /// A trigger was sent: its id and situation.
    pub trigger: Option<(u32, Situation)>,
    /// An advice was applied: its id.
    pub advice_applied: Option<u32>,
    /// A final advice confirmed the provisional one being driven: its id.
    pub advice_confirmed: Option<u32>,
    /// A Horizon frame was sent.
    pub horizon: bool,
    /// An advice was ignored (unknown trigger, invalid).
    pub advice_ignored: bool,
    /// The shield refused an advised action.
    pub shield_refused: bool,
    /// An outcome was sent.
    pub outcome: bool,
    /// The motors were held stopped by a fault.
    pub safe_stop: bool,
    /// A telemetry frame was sent.
    pub telemetry: bool,
    /// The link budget skipped a telemetry frame.
    pub telemetry_skipped: bool,
}

/// The result of one step.
#[derive(Debug)]
pub struct StepOutput<'c> {
    /// Drive this.
    pub motor: MotorCommand,
    /// The action behind it.
    pub action: Action,
    /// Frames to write to the UART, concatenated (each ends with 0x00).
    pub frames: &'c [u8],
    /// What happened.
    pub events: StepEvents,
}

/// A step whose motor command is decided ([`Controller::command`]): drive
/// [`Commanded::motor`], then [`Commanded::finish`] it. Holding the controller,
/// it makes the two halves of a step come in order.
#[must_use = "finish the step: its frames, triggers and telemetry come from `finish`"]
pub struct Commanded<'c> {
    ctl: &'c mut Controller,
    /// Drive this.
    pub motor: MotorCommand,
    /// The action behind it.
    pub action: Action,
    rest: Rest,
}

/// An advice as [`Controller::receive`] queues it.
#[derive(Clone)]
struct Received {
    advice: Result<ValidAdvice, Rejection>,
    source: AdviceSource,
    round: u8,
}

/// What the second half of a step needs from the first.
struct Rest {
    ev: StepEvents,
    distances: [u16; 3],
    state: State,
    goal: Option<GoalFix>,
    now_us: u64,
    later: Later,
}

/// Work of the first half of a step that the motor command does not depend
/// on, left to the second ([`Controller::catch_up`]).
#[derive(Default)]
struct Later {
    /// The decision function's density window takes these bands.
    bands: Option<[Band; 3]>,
    /// An agent step closed: its bookkeeping and the decision function's sample.
    agent: Option<(Closed, AgentSample)>,
    /// The DQN's outputs are reported for these inputs (an advice chose the action).
    inference: Option<Inputs>,
}

/// An agent step's reward, Q update and whether one was running: what
/// [`Controller::learn`] leaves to [`Controller::account`].
struct Closed {
    r: f32,
    td: Option<f32>,
    had_prev: bool,
}

impl<'c> Commanded<'c> {
    /// What happened so far (e.g. `safe_stop`, `agent_step`, `advice_applied`);
    /// [`Commanded::finish`] adds triggers, horizons, outcomes and telemetry.
    pub fn events(&self) -> &StepEvents {
        &self.rest.ev
    }

    /// The rest of the step, after the motors: encodes the frames queued before
    /// the motor command, ends horizons, runs the decision function, sends
    /// heartbeat and telemetry.
    pub fn finish(self) -> StepOutput<'c> {
        let Commanded { ctl, motor, action, rest } = self;
        let events = ctl.finish_step(rest);
        StepOutput { motor, action, frames: &ctl.out, events }
    }
}

#[derive(Clone)]
struct SensorGuard {
    last_good: [u16; 3],
    fail_streak: [u8; 3],
    seen: [bool; 3],
}

/// The controller.
/// `Clone` snapshots it whole (the simulator's counterfactual rollouts fork it).
#[derive(Clone)]
pub struct Controller {
    cfg: ControllerConfig,
    policy: PolicyKind,
    table: QTable,
    rng: oorandom::Rand32,
    epsilon: f32,
    alpha: f32,
    speed: f32,
    /// Advised ε, α, speed with the step at which each expires.
    lent: [Option<(f32, u64)>; 3],
    decision: DecisionFunction,
    rx: Decoder,
    pending: Deque<Received, 2>,
    advice: Option<ActiveAdvice>,
    /// A provisional (`rules`) advice awaiting its final one: its content and round.
    provisional: Option<(ValidAdvice, u8)>,
    /// Triggers sent lately: id and MCU time in µs.
    recent_triggers: Deque<(u32, u64), 8>,
    dqn_scratch: Scratch,
    /// The last steps' readings, for a network that reads how they changed.
    history: History,
    horizons: Vec<HorizonTracker, MAX_HORIZONS>,
    step_reward: f32,
    sensors: SensorGuard,
    counters: McuCounters,
    boot_id: u32,
    out: Vec<u8, OUT_BUF>,
    /// Frames queued while the motor command is being decided, encoded after it.
    early: Deque<Message, EARLY_FRAMES>,
    /// Whether frames are being queued (between `command` and `finish`).
    deferring: bool,
    /// The advice applied in this step still needs its `reward_before`
    /// (filled in after the motor command, `settle_reward_before`).
    reward_before_due: bool,
    /// The shield refused the advice being followed in this step: it ends,
    /// refused, after the motor command (`settle`).
    refused_due: bool,
    // episode and timing
    steps: u64,
    episode: u32,
    episode_step: u32,
    steps_since_decision: u32,
    // agent transition
    prev: Option<(u8, Action)>,
    q_row: [f32; N_ACTIONS],
    last_advised: Option<Action>,
    acc_reward: f32,
    last_reward: f32,
    episode_return: f32,
    last_episode_return: f32,
    recent_rewards: Deque<f32, 16>,
    prev_goal_m: Option<f32>,
    last_action: Action,
    last_state: u8,
    // link
    credit_mb: i64,
    telemetry_seq: u32,
    next_trigger_id: u32,
    last_heartbeat_ms: Option<u64>,
    hello_sent: bool,
}

impl Controller {
    /// A controller at boot. `seed` drives exploration and the boot id; the same
    /// seed and inputs give the same decisions on every target.
    pub fn new(cfg: ControllerConfig, policy: PolicyKind, seed: u64) -> Self {
        let mut rng = oorandom::Rand32::new(seed);
        let boot_id = rng.rand_u32();
        Self {
            policy,
            table: QTable::new(),
            epsilon: cfg.learning.epsilon_start,
            alpha: cfg.learning.alpha,
            speed: cfg.initial_speed.clamp(cfg.advice.speed_range.0, cfg.advice.speed_range.1),
            lent: [None; 3],
            decision: DecisionFunction::new(cfg.decision),
            rx: Decoder::new(),
            pending: Deque::new(),
            advice: None,
            provisional: None,
            recent_triggers: Deque::new(),
            dqn_scratch: Scratch::default(),
            history: History::default(),
            horizons: Vec::new(),
            step_reward: 0.0,
            sensors: SensorGuard { last_good: [0; 3], fail_streak: [0; 3], seen: [false; 3] },
            counters: McuCounters::default(),
            boot_id,
            out: Vec::new(),
            early: Deque::new(),
            deferring: false,
            reward_before_due: false,
            refused_due: false,
            steps: 0,
            episode: 0,
            episode_step: 0,
            steps_since_decision: 0,
            prev: None,
            q_row: [0.0; N_ACTIONS],
            last_advised: None,
            acc_reward: 0.0,
            last_reward: 0.0,
            episode_return: 0.0,
            last_episode_return: 0.0,
            recent_rewards: Deque::new(),
            prev_goal_m: None,
            last_action: Action::Stop,
            last_state: 0,
            credit_mb: i64::from(cfg.link.bytes_per_s) * 100,
            telemetry_seq: 0,
            next_trigger_id: 1,
            last_heartbeat_ms: None,
            hello_sent: false,
            rng,
            cfg,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// The policy kind.
    pub fn policy(&self) -> Policy {
        match self.policy {
            PolicyKind::QLearning => Policy::QLearning,
            PolicyKind::Dqn(_) => Policy::Dqn,
        }
    }

    /// The Q-table.
    pub fn table(&self) -> &QTable {
        &self.table
    }

    /// Replaces the Q-table (loaded from flash or a file) and ε.
    pub fn load_table(&mut self, table: QTable, epsilon: f32) {
        self.table = table;
        if epsilon.is_finite() {
            self.epsilon = epsilon.clamp(self.cfg.learning.epsilon_min, 1.0);
        }
    }

    fn lent_or(&self, which: usize, own: f32) -> f32 {
        self.lent[which].map_or(own, |(v, _)| v)
    }

    /// ε in force: an advised one while it lasts, else the controller's schedule.
    pub fn epsilon(&self) -> f32 {
        self.lent_or(LENT_EPSILON, self.epsilon)
    }

    /// The controller's own ε (its per-episode schedule), whatever is advised.
    pub fn own_epsilon(&self) -> f32 {
        self.epsilon
    }

    /// Sets the controller's own ε (e.g. 0 for a greedy evaluation).
    pub fn set_epsilon(&mut self, e: f32) {
        if e.is_finite() {
            self.epsilon = e.clamp(0.0, 1.0);
        }
    }

    /// α in force.
    pub fn alpha(&self) -> f32 {
        self.lent_or(LENT_ALPHA, self.alpha)
    }

    /// Speed scale in force.
    pub fn speed(&self) -> f32 {
        self.lent_or(LENT_SPEED, self.speed)
    }

    /// Returns lent parameters whose TTL ran out by step `now`.
    fn expire_lent(&mut self, now: u64) {
        for l in &mut self.lent {
            if l.is_some_and(|(_, until)| now >= until) {
                *l = None;
            }
        }
    }

    /// Counters since boot.
    pub fn counters(&self) -> &McuCounters {
        &self.counters
    }

    /// The return (sum of agent-step rewards, terminal reward included) of the
    /// last completed episode.
    pub fn last_episode_return(&self) -> f32 {
        self.last_episode_return
    }

    /// Completed episodes.
    pub fn episode(&self) -> u32 {
        self.episode
    }

    /// The boot id sent in Hello.
    pub fn boot_id(&self) -> u32 {
        self.boot_id
    }

    /// The decision function (tests, diagnostics).
    pub fn decision(&self) -> &DecisionFunction {
        &self.decision
    }

    /// Turns the decision function on or off at run time (e.g. off while a
    /// table trains in the simulator, on for the measured episodes).
    pub fn set_assistance(&mut self, on: bool) {
        self.decision.set_enabled(on);
    }

    /// The advice being followed, if any.
    pub fn active_advice(&self) -> Option<&ActiveAdvice> {
        self.advice.as_ref()
    }

    /// Feeds bytes received from the Pi. Decoded advice is validated and
    /// queued for the next step (two slots; more are ignored and counted);
    /// anything else is counted. Link work: a board calls it after the motor
    /// command, with at most [`RX_BYTES_PER_STEP`] bytes per tick.
    pub fn receive(&mut self, bytes: &[u8]) {
        for r in self.rx.feed(bytes) {
            match r {
                Ok(Message::Advice(a)) => {
                    self.counters.rx_frames = self.counters.rx_frames.wrapping_add(1);
                    // Validation needs no clock: done here, off the motor path. Whether
                    // its trigger is known is a question of time, for the step.
                    let checked = Received { advice: validate(&a, &self.cfg.advice), source: a.source, round: a.round };
                    if self.pending.push_back(checked).is_err() {
                        self.counters.advice_ignored = self.counters.advice_ignored.wrapping_add(1);
                    }
                }
                Ok(_) => {
                    // Only advice flows Pi → MCU; anything else is ignored and counted.
                    self.counters.rx_frames = self.counters.rx_frames.wrapping_add(1);
                    self.counters.advice_ignored = self.counters.advice_ignored.wrapping_add(1);
                }
                Err(_) => self.counters.rx_errors = self.counters.rx_errors.wrapping_add(1),
            }
        }
    }

    /// Decoder statistics of the Pi → MCU direction.
    pub fn rx_stats(&self) -> &hybridnav_protocol::DecoderStats {
        self.rx.stats()
    }

    /// Sends a Hello or an Outcome: queued while the motor command is being
    /// decided (see the module docs), encoded at once otherwise.
    fn send(&mut self, msg: Message, ev: &mut StepEvents) {
        let msg = if self.deferring {
            match self.early.push_back(msg) {
                Ok(()) => return,
                // More than the worst case: encode it now rather than lose it.
                Err(m) => m,
            }
        } else {
            msg
        };
        self.emit(&msg, ev);
    }

    /// Encodes a Hello or an Outcome of [`Self::send`], with its bookkeeping.
    fn emit(&mut self, msg: &Message, ev: &mut StepEvents) {
        let ok = self.push_frame(msg);
        match msg {
            Message::Hello(_) => self.hello_sent = ok,
            Message::Outcome(_) => ev.outcome |= ok,
            _ => {}
        }
    }

    /// Encodes the frames queued before the motor command, in order.
    fn flush_early(&mut self, ev: &mut StepEvents) {
        self.deferring = false;
        while let Some(msg) = self.early.pop_front() {
            self.emit(&msg, ev);
        }
    }

    fn push_frame(&mut self, msg: &Message) -> bool {
        let mut buf = [0u8; hybridnav_protocol::MAX_WIRE_LEN];
        match encode(msg, &mut buf) {
            Ok(n) if self.out.extend_from_slice(&buf[..n]).is_ok() => {
                self.credit_mb -= 1000 * n as i64;
                true
            }
            _ => false,
        }
    }

    fn sanitise(&mut self, tof: &[Reading; 3]) -> Option<[u16; 3]> {
        let s = &self.cfg.sensors;
        let mut d = [0u16; 3];
        let mut ok = true;
        for i in 0..3 {
            match sanitise_reading(tof[i], s) {
                Some(v) => {
                    self.sensors.last_good[i] = v;
                    self.sensors.fail_streak[i] = 0;
                    self.sensors.seen[i] = true;
                    d[i] = v;
                }
                None => {
                    self.counters.sensor_faults = self.counters.sensor_faults.wrapping_add(1);
                    self.sensors.fail_streak[i] = self.sensors.fail_streak[i].saturating_add(1);
                    if !self.sensors.seen[i] || self.sensors.fail_streak[i] > s.fault_hold_steps {
                        ok = false;
                    }
                    d[i] = self.sensors.last_good[i];
                }
            }
        }
        ok.then_some(d)
    }

    fn mean_recent_reward(&self) -> f32 {
        let n = usize::from(self.cfg.advice.before_window).min(self.recent_rewards.len());
        if n == 0 {
            return 0.0;
        }
        // The last `n`, oldest first, summed in that order, through the ring's two
        // slices: `Deque::iter().skip()` walks the ring one index at a time, which
        // cost ~470 instructions on the motor path (docs/firmware-qemu.md).
        let (older, newer) = self.recent_rewards.as_slices();
        let from_newer = n.min(newer.len());
        let from_older = n - from_newer;
        let window = older[older.len() - from_older..].iter().chain(&newer[newer.len() - from_newer..]);
        window.sum::<f32>() / n as f32
    }

    fn finish_advice(&mut self, refused: bool, now_us: u64, ev: &mut StepEvents) {
        if let Some(a) = self.advice.take() {
            let o = Outcome {
                advice_id: a.advice_id,
                trigger_id: a.trigger_id,
                reward_before: a.reward_before,
                reward_after: a.reward_after(),
                refused,
                steps_active: a.steps_active(self.steps),
                t_us: now_us,
            };
            self.send(Message::Outcome(o), ev);
        }
    }

    fn trigger_known(&self, id: u32, now_us: u64) -> bool {
        // In µs: no 64-bit division (a library call on the Cortex-M4) on the motor path.
        let max_age_us = u64::from(self.cfg.advice.max_age_ms) * 1000;
        self.recent_triggers.iter().any(|(t, at)| *t == id && now_us.saturating_sub(*at) <= max_age_us)
    }

    fn apply_pending(&mut self, now_us: u64, ev: &mut StepEvents) {
        while let Some(a) = self.pending.pop_front() {
            let v = match a.advice {
                Ok(v) if self.trigger_known(v.trigger_id, now_us) => v,
                // Invalid, or its trigger unknown or too old.
                _ => {
                    self.count_ignored(ev);
                    continue;
                }
            };
            self.decision.answered(v.trigger_id);
            if a.source != AdviceSource::Rules
                && let Some((prov, _)) =
                    self.provisional.take_if(|(p, r)| p.trigger_id == v.trigger_id && *r == a.round)
            {
                let running = self
                    .advice
                    .as_ref()
                    .is_some_and(|c| c.advice_id == prov.advice_id && c.phase(self.steps) == Phase::Active);
                if !running {
                    // The provisional advice is over: the situation this answers is gone.
                    self.count_ignored(ev);
                    continue;
                }
                if prov.same_content(&v) {
                    if let Some(c) = self.advice.as_mut() {
                        c.advice_id = v.advice_id;
                    }
                    self.horizon_advice(v.trigger_id, v.advice_id);
                    ev.advice_confirmed = Some(v.advice_id);
                    continue;
                }
            }
            self.apply(v, a.source == AdviceSource::Rules, a.round, now_us, ev);
        }
    }

    fn count_ignored(&mut self, ev: &mut StepEvents) {
        self.counters.advice_ignored = self.counters.advice_ignored.wrapping_add(1);
        ev.advice_ignored = true;
    }

    fn horizon_advice(&mut self, trigger_id: u32, advice_id: u32) {
        if let Some(h) = self.horizons.iter_mut().find(|h| h.trigger_id() == trigger_id) {
            h.advice_applied(advice_id);
        }
    }

    /// Applies a validated advice: it replaces the one being followed (which is
    /// measured now), adjusts the table, lends parameters for its TTL.
    fn apply(&mut self, v: ValidAdvice, provisional: bool, round: u8, now_us: u64, ev: &mut StepEvents) {
        // A second advice in one step replaces the first: the first's Outcome needs its figure now.
        self.settle_reward_before();
        self.finish_advice(false, now_us, ev);
        for q in &v.q_adjust {
            let cur = self.table.get(q.state, q.action);
            self.table.set(q.state, q.action, cur + q.delta);
        }
        let until = self.steps + u64::from(u32::from(v.ttl_ms).div_ceil(10).max(1));
        for (which, value) in [(LENT_EPSILON, v.epsilon), (LENT_ALPHA, v.alpha), (LENT_SPEED, v.speed)] {
            match value {
                Some(x) if self.cfg.advice.lend_parameters => self.lent[which] = Some((x, until)),
                Some(x) => match which {
                    LENT_EPSILON => self.epsilon = x,
                    LENT_ALPHA => self.alpha = x,
                    _ => self.speed = x,
                },
                None => {}
            }
        }
        self.horizon_advice(v.trigger_id, v.advice_id);
        // Its `reward_before` is filled in after the motor command (`settle_reward_before`).
        self.advice = Some(ActiveAdvice::start(&v, self.steps, self.cfg.advice.tail_ms, 0.0));
        self.reward_before_due = true;
        self.counters.advice_applied = self.counters.advice_applied.wrapping_add(1);
        ev.advice_applied = Some(v.advice_id);
        self.provisional = provisional.then_some((v, round));
    }

    fn local_choice(&mut self, s: State, distances_mm: [u16; 3], goal: Option<GoalFix>) -> (Action, bool) {
        match self.policy {
            PolicyKind::QLearning => {
                self.q_row = self.table.row(s.id());
                let e = self.epsilon();
                epsilon_greedy(&self.table, s.id(), e, &mut self.rng)
            }
            PolicyKind::Dqn(ref mlp) => {
                let x = self.inputs(mlp, distances_mm, goal);
                self.q_row = mlp.forward_in(&x, &mut self.dqn_scratch);
                (argmax(&self.q_row).0, false)
            }
        }
    }

    /// The inputs of `mlp` now.
    fn inputs(&self, mlp: &Mlp, distances_mm: [u16; 3], goal: Option<GoalFix>) -> Inputs {
        let earlier = self.history.earlier();
        let (range, bearing) = (self.cfg.sensors.max_range_mm, goal.map(|g| g.bearing_rad));
        dqn_inputs(mlp.widths()[0], distances_mm, earlier, range, bearing, self.last_action)
    }

    /// Closes the running agent step with reward `r` (Q update, bookkeeping).
    fn close_agent_step(&mut self, r: f32, next: Option<u8>) {
        let closed = self.learn(r, next);
        self.account(closed);
    }

    /// The first half of closing the running agent step with reward `r`: the
    /// Q update (Q-learning, learning on) and a fresh reward sum. What
    /// [`Self::account`] needs for the rest.
    fn learn(&mut self, r: f32, next: Option<u8>) -> Closed {
        let td = match (self.prev, &self.policy, self.cfg.learning.learn) {
            (Some((ps, pa)), PolicyKind::QLearning, true) => {
                let alpha = self.alpha();
                Some(self.table.update(ps, pa, r, next, alpha, self.cfg.learning.gamma).td_error)
            }
            _ => None,
        };
        self.acc_reward = 0.0;
        Closed { r, td, had_prev: self.prev.is_some() }
    }

    /// The bookkeeping of a closed agent step: the TD statistics, the
    /// episode's return, the advice's reward, the recent rewards.
    fn account(&mut self, c: Closed) {
        let Closed { r, td, had_prev } = c;
        if let Some(td) = td {
            self.decision.observe_td(td);
        }
        if had_prev {
            self.episode_return += r;
            if let Some(a) = self.advice.as_mut() {
                a.add_reward(r);
            }
            if self.recent_rewards.is_full() {
                self.recent_rewards.pop_front();
            }
            let _ = self.recent_rewards.push_back(r);
            self.last_reward = r;
        }
    }

    /// The work of the first half that the motor command does not need, in the
    /// order the first half would have done it.
    fn catch_up(&mut self, later: Later, now_us: u64, ev: &mut StepEvents) {
        self.settle(now_us, ev);
        if let Some(bands) = later.bands {
            self.decision.observe_step(bands);
        }
        if let Some((closed, sample)) = later.agent {
            let r = closed.r;
            self.account(closed);
            self.decision.observe_agent_step(sample, r);
        }
        if let (Some(x), PolicyKind::Dqn(mlp)) = (later.inference, &self.policy) {
            self.q_row = mlp.forward_in(&x, &mut self.dqn_scratch);
        }
    }

    /// What the motor path left to be done to the advice, in the order the
    /// step did it before the split: its `reward_before`, and the Outcome of one
    /// the shield refused (queued with the step's other early frames). Called
    /// by `catch_up`, and by `end_episode` when a step's second half never came.
    fn settle(&mut self, now_us: u64, ev: &mut StepEvents) {
        self.settle_reward_before();
        if core::mem::take(&mut self.refused_due) {
            self.finish_advice(true, now_us, ev);
        }
    }

    /// The mean recent reward of the advice applied in this step, when it is
    /// still missing (`reward_before_due`). The same value as at the advice's
    /// start: nothing changes the recent rewards between there and `catch_up`.
    fn settle_reward_before(&mut self) {
        if core::mem::take(&mut self.reward_before_due) {
            let m = self.mean_recent_reward();
            if let Some(a) = self.advice.as_mut() {
                a.reward_before = m;
            }
        }
    }

    /// One 100 Hz step: [`Controller::command`] and [`Commanded::finish`] in
    /// one call. `now_us` is monotonic MCU time.
    pub fn step(&mut self, readings: &Readings, now_us: u64) -> StepOutput<'_> {
        self.command(readings, now_us).finish()
    }

    /// The first half of a step: from the readings to the motor command (see
    /// the module docs). Drive [`Commanded::motor`], then call
    /// [`Commanded::finish`] for the frames.
    pub fn command(&mut self, readings: &Readings, now_us: u64) -> Commanded<'_> {
        self.out.clear();
        self.deferring = true;
        self.steps += 1;
        self.episode_step = self.episode_step.wrapping_add(1);
        let mut ev = StepEvents::default();
        self.credit_mb = (self.credit_mb + i64::from(self.cfg.link.bytes_per_s) * 10)
            .min(i64::from(self.cfg.link.bytes_per_s) * 100);

        if !self.hello_sent {
            let hello = Hello {
                firmware: FIRMWARE_VERSION,
                boot_id: self.boot_id,
                policy: self.policy(),
                uptime_ms: now_us / 1000,
            };
            self.send(Message::Hello(hello), &mut ev);
        }

        self.apply_pending(now_us, &mut ev);
        self.expire_lent(self.steps);
        self.step_reward = 0.0;

        let mut later = Later::default();
        let (action, motor, distances, state) = match self.sanitise(&readings.tof) {
            None => {
                // Safe stop: motors off, no learning, no triggers, until the sensors answer.
                self.counters.safe_stop_steps = self.counters.safe_stop_steps.wrapping_add(1);
                ev.safe_stop = true;
                self.prev = None;
                self.acc_reward = 0.0;
                self.steps_since_decision = 0;
                let d = self.sensors.last_good;
                (Action::Stop, MotorCommand::STOP, d, State::new(d, None, &self.cfg.bands))
            }
            Some(d) => {
                let (action, state) = self.drive(d, readings.goal, &mut ev, &mut later);
                (action, MotorCommand::of(action, self.speed()), d, state)
            }
        };
        self.last_action = action;
        let rest = Rest { ev, distances, state, goal: readings.goal, now_us, later };
        Commanded { ctl: self, motor, action, rest }
    }

    /// The second half of a step (see [`Commanded::finish`]).
    fn finish_step(&mut self, rest: Rest) -> StepEvents {
        let Rest { mut ev, distances, state, goal, now_us, later } = rest;
        self.history.push(distances);
        self.catch_up(later, now_us, &mut ev);
        self.flush_early(&mut ev);
        self.observe_horizons(distances, &mut ev);
        if !ev.safe_stop {
            self.decide(distances, state, goal, now_us, ev.agent_step, &mut ev);
        }
        if self.advice.as_ref().is_some_and(|a| a.phase(self.steps) == Phase::Done) {
            self.finish_advice(false, now_us, &mut ev);
        }
        self.emit_periodic(distances, state, self.last_action, now_us, &mut ev);
        ev
    }

    fn drive(&mut self, d: [u16; 3], goal: Option<GoalFix>, ev: &mut StepEvents, later: &mut Later) -> (Action, State) {
        let bearing = goal.map(|g| g.bearing_rad).filter(|b| b.is_finite());
        let state = State::new(d, bearing, &self.cfg.bands);
        self.last_state = state.id();
        let goal_m = goal.map(|g| g.distance_m).filter(|x| x.is_finite());
        let progress = match (self.prev_goal_m, goal_m) {
            (Some(a), Some(b)) => a - b,
            _ => 0.0,
        };
        self.prev_goal_m = goal_m;
        let min_d = d.iter().copied().min().unwrap_or(0);
        self.step_reward = step_reward(&self.cfg.reward, progress, min_d);
        self.acc_reward += self.step_reward;
        later.bands = Some(state.bands());

        let mut advised = self.advice.as_ref().and_then(|a| a.action_at(self.steps));
        if let Some(a) = advised
            && !shield_allows(a, state.bands())
        {
            self.counters.advice_refused = self.counters.advice_refused.wrapping_add(1);
            ev.shield_refused = true;
            // Its Outcome is built after the motor command (`settle`): nothing
            // before then reads the advice.
            self.refused_due = true;
            advised = None;
        }
        let due = self.prev.is_none()
            || self.steps_since_decision >= u32::from(self.cfg.learning.agent_period_steps.max(1))
            || advised != self.last_advised;
        if due {
            let r = self.acc_reward;
            let closed = self.learn(r, Some(state.id()));
            let (local, explored) = match advised {
                // The advice drives: the network's outputs are only reported, so
                // they are computed after the motor command.
                Some(a) if let PolicyKind::Dqn(ref mlp) = self.policy => {
                    later.inference = Some(self.inputs(mlp, d, goal));
                    (a, false)
                }
                _ => self.local_choice(state, d, goal),
            };
            let chosen = advised.unwrap_or(local);
            ev.agent_step = true;
            ev.explored = explored && advised.is_none();
            let low_q =
                matches!(self.policy, PolicyKind::QLearning) && self.table.best(state.id()).1 < self.cfg.decision.q_low;
            let goal_mm = goal_m.map(|g| (g * 1000.0).clamp(0.0, u32::MAX as f32) as u32);
            later.agent = Some((closed, AgentSample { state: state.id(), action: chosen, goal_mm, low_q }));
            self.prev = Some((state.id(), chosen));
            self.steps_since_decision = 0;
        }
        self.steps_since_decision += 1;
        self.last_advised = advised;
        (self.prev.map(|p| p.1).unwrap_or(Action::Stop), state)
    }

    fn decide(
        &mut self,
        d: [u16; 3],
        state: State,
        goal: Option<GoalFix>,
        now_us: u64,
        agent_step: bool,
        ev: &mut StepEvents,
    ) {
        let now_ms = now_us / 1000;
        let o = Observation {
            now_ms,
            distances_mm: d,
            state,
            q: self.q_row,
            policy: self.policy(),
            table: &self.table,
            epsilon: self.epsilon(),
            alpha: self.alpha(),
            speed: self.speed(),
            agent_step,
        };
        let Some(context) = self.decision.evaluate(&o) else { return };
        let id = self.next_trigger_id;
        self.next_trigger_id = self.next_trigger_id.wrapping_add(1).max(1);
        let situation = context.situation();
        let bearing_cdeg = match goal.map(|g| g.bearing_rad).filter(|b| b.is_finite()) {
            Some(b) => (b.to_degrees() * 100.0).clamp(-18000.0, 18000.0) as i16,
            None => i16::MIN,
        };
        let t = Trigger {
            id,
            t_us: now_us,
            policy: self.policy(),
            state: state.id(),
            distances_mm: d,
            goal_bearing_cdeg: bearing_cdeg,
            last_action: self.last_action,
            q: self.q_row,
            episode: self.episode,
            context,
        };
        if self.push_frame(&Message::Trigger(t)) {
            self.decision.fired(situation, id, now_ms);
            if self.recent_triggers.is_full() {
                self.recent_triggers.pop_front();
            }
            let _ = self.recent_triggers.push_back((id, now_us));
            ev.trigger = Some((id, situation));
            if self.horizons.is_full() {
                let oldest = self.horizons.remove(0);
                let h = oldest.finish(self.steps, HorizonEnd::Elapsed, 0.0);
                ev.horizon |= self.push_frame(&Message::Horizon(h));
            }
            let tracker =
                HorizonTracker::start(id, situation, self.steps, self.cfg.advice.horizon_ms, self.prev_goal_m);
            let _ = self.horizons.push(tracker);
        }
    }

    /// Records this step in every open horizon and sends the ones that ended.
    fn observe_horizons(&mut self, d: [u16; 3], ev: &mut StepEvents) {
        let near = self.cfg.reward.near_miss_mm;
        let mut i = 0;
        while i < self.horizons.len() {
            self.horizons[i].observe(d, self.step_reward, near, self.prev_goal_m);
            if self.horizons[i].due(self.steps) {
                let h = self.horizons.remove(i).finish(self.steps, HorizonEnd::Elapsed, 0.0);
                ev.horizon |= self.push_frame(&Message::Horizon(h));
            } else {
                i += 1;
            }
        }
    }

    fn emit_periodic(&mut self, d: [u16; 3], state: State, action: Action, now_us: u64, ev: &mut StepEvents) {
        let now_ms = now_us / 1000;
        let hb_due = match self.last_heartbeat_ms {
            None => true,
            Some(t) => now_ms.saturating_sub(t) >= u64::from(self.cfg.link.heartbeat_ms),
        };
        if hb_due {
            let hb = Heartbeat { firmware: FIRMWARE_VERSION, uptime_ms: now_ms, counters: self.counters };
            if self.push_frame(&Message::Heartbeat(hb)) {
                self.last_heartbeat_ms = Some(now_ms);
            }
        }
        if !self.steps.is_multiple_of(u64::from(self.cfg.link.telemetry_every.max(1))) {
            return;
        }
        let mut flags = 0;
        if self.advice.as_ref().is_some_and(|a| a.phase(self.steps) == Phase::Active) {
            flags |= TelemetryFlags::ADVICE_ACTIVE;
        }
        if ev.shield_refused {
            flags |= TelemetryFlags::SHIELDED;
        }
        if ev.safe_stop {
            flags |= TelemetryFlags::SAFE_STOP;
        }
        if self.decision.awaiting(now_ms) {
            flags |= TelemetryFlags::AWAITING_ADVICE;
        }
        let t = Telemetry {
            seq: self.telemetry_seq,
            t_us: now_us,
            distances_mm: d,
            state: state.id(),
            action,
            reward: self.last_reward,
            q: self.q_row,
            epsilon: self.epsilon(),
            alpha: self.alpha(),
            speed: self.speed(),
            episode: self.episode,
            step: self.episode_step,
            flags,
        };
        let msg = Message::Telemetry(t);
        let mut buf = [0u8; hybridnav_protocol::MAX_WIRE_LEN];
        let Ok(n) = encode(&msg, &mut buf) else { return };
        let needed = 1000 * (n as i64 + i64::from(self.cfg.link.reserve_bytes));
        if self.credit_mb >= needed && self.out.extend_from_slice(&buf[..n]).is_ok() {
            self.credit_mb -= 1000 * n as i64;
            self.telemetry_seq = self.telemetry_seq.wrapping_add(1);
            ev.telemetry = true;
        } else {
            self.counters.telemetry_skipped = self.counters.telemetry_skipped.wrapping_add(1);
            ev.telemetry_skipped = true;
        }
    }

    /// Ends the episode: the terminal Q update, ε decay, the outcome of an advice
    /// still being followed, fresh windows. Returns frames to send.
    pub fn end_episode(&mut self, end: EpisodeEnd, now_us: u64) -> &[u8] {
        self.out.clear();
        let terminal = match end {
            EpisodeEnd::Goal => self.cfg.reward.goal,
            EpisodeEnd::Collision => self.cfg.reward.collision,
            EpisodeEnd::Timeout => 0.0,
        };
        let mut ev = StepEvents::default();
        // What a step whose `finish` never came left: its advice's figures, its frames.
        self.settle(now_us, &mut ev);
        self.flush_early(&mut ev);
        let r = self.acc_reward + terminal;
        // A timeout is not a terminal state of the task: bootstrap from where it stopped.
        let next = if end == EpisodeEnd::Timeout { Some(self.last_state) } else { None };
        self.close_agent_step(r, next);
        self.finish_advice(false, now_us, &mut ev);
        let horizon_end = match end {
            EpisodeEnd::Goal => HorizonEnd::Goal,
            EpisodeEnd::Collision => HorizonEnd::Collision,
            EpisodeEnd::Timeout => HorizonEnd::Timeout,
        };
        while !self.horizons.is_empty() {
            let h = self.horizons.remove(0).finish(self.steps, horizon_end, terminal);
            self.push_frame(&Message::Horizon(h));
        }
        // Lent parameters and a provisional advice end with the episode.
        self.lent = [None; 3];
        self.provisional = None;
        if matches!(self.policy, PolicyKind::QLearning) && self.cfg.learning.learn {
            self.epsilon = decay_epsilon(self.epsilon, self.cfg.learning.epsilon_decay, self.cfg.learning.epsilon_min);
            self.table.episodes = self.table.episodes.wrapping_add(1);
        }
        self.episode = self.episode.wrapping_add(1);
        self.episode_step = 0;
        self.last_episode_return = core::mem::take(&mut self.episode_return);
        self.prev = None;
        self.last_advised = None;
        self.prev_goal_m = None;
        self.steps_since_decision = 0;
        self.recent_rewards.clear();
        self.history.clear();
        self.decision.reset_windows();
        self.pending.clear();
        &self.out
    }
}
