//! A deterministic synthetic run of the [`Controller`], the same on every target.
//!
//! The QEMU test binary (`firmware/qemu`) and the host (`tests/scenario.rs`, the
//! `scenario_digest` example) call [`run`] with the same constants and get the same
//! decisions: [`Report::actions_digest`] and [`Report::frames_digest`] (64-bit FNV-1a
//! over every step's action and motor duties, and over every byte the controller
//! emits) must be equal, or the core does not compute the same thing on the
//! Cortex-M4 as on the host. [`Report::checks`] says whether each path was taken.
//!
//! Nothing here reads a clock or a sensor: time advances 10 ms per step from 0,
//! the readings follow a fixed script, "garbage" comes from a fixed xorshift
//! sequence, and the Pi is played by a scripted responder that answers the
//! controller's own trigger frames (decoded from its output) with advice frames
//! encoded with `hybridnav-protocol`. Those bytes reach [`Controller::receive`]
//! through a UART model that delivers at most [`UART_BYTES_PER_STEP`] = 115 bytes
//! per 10 ms step, what 115 200 baud 8N1 carries.
//!
//! ## The script
//!
//! Three phases, each with a fresh controller: Q-learning (seed [`Q_SEED`]), the
//! shipped (trained) DQN blob ([`crate::dqn::DEFAULT_BLOB`], seed [`DQN_SEED`]),
//! whose inference cost is what the board pays, and the hand-set blob
//! ([`crate::dqn::REACTIVE_BLOB`]) on the same segments, whose outputs are
//! designed to be flat in the navigation segment, so that a DQN
//! NavigationOptimization trigger is covered whatever a training learned. Each phase is a
//! list of segments (see [`Q_SEGMENTS`], [`DQN_SEGMENTS`]): open space; a wall
//! 60 mm ahead (HighRiskAvoidance, and the first advice, `Forward`, is refused by the
//! shield); open space with no progress (DeadlockResolution); a Medium front reading
//! on an empty table (NavigationOptimization, whose advice also pushes the Q-values
//! of the all-Far/goal-left state down by the clamped −1); that state
//! (QTableEnhancement); a long steady approach (AdaptiveExploration: the mean reward
//! stalls between windows); a goal fix that jumps back and forth (TD errors flip
//! sign: LearningRateOptimization); dense obstacles (AdaptiveSpeed); failing and
//! out-of-range sensor reads (safe stop); a UART flooded with garbage; malformed
//! advice and advice for unknown or stale triggers. Episodes end in between
//! (collision, goal, timeout).
//!
//! The controller runs with [`config`], which is `ControllerConfig::default()`:
//! every situation fires with the shipped thresholds and cooldowns.
//!
//! ## Measuring
//!
//! [`run`] brackets every [`Controller::receive`] and [`Controller::end_episode`]
//! call, and each step's two halves ([`Controller::command`], the sensor-to-motor
//! path, and [`Commanded::finish`]), with [`Probe::start`] / [`Probe::stop`] and
//! then names the path the call took ([`Path`]); the QEMU binary counts
//! instructions there, the host passes [`NoProbe`].
//!
//! [`run`]: crate::scenario::run
//! [`Report::actions_digest`]: crate::scenario::Report::actions_digest
//! [`Report::frames_digest`]: crate::scenario::Report::frames_digest
//! [`Report::checks`]: crate::scenario::Report::checks
//! [`UART_BYTES_PER_STEP`]: crate::scenario::UART_BYTES_PER_STEP
//! [`Q_SEED`]: crate::scenario::Q_SEED
//! [`DQN_SEED`]: crate::scenario::DQN_SEED
//! [`Q_SEGMENTS`]: crate::scenario::Q_SEGMENTS
//! [`DQN_SEGMENTS`]: crate::scenario::DQN_SEGMENTS
//! [`config`]: crate::scenario::config
//! [`Probe::start`]: crate::scenario::Probe::start
//! [`Probe::stop`]: crate::scenario::Probe::stop
//! [`Path`]: crate::scenario::Path
//! [`NoProbe`]: crate::scenario::NoProbe
//! [`Controller`]: crate::Controller
//! [`Controller::receive`]: crate::Controller::receive
//! [`Controller::step`]: crate::Controller::step
//! [`Controller::command`]: crate::Controller::command
//! [`Commanded::finish`]: crate::Commanded::finish
//! [`Controller::end_episode`]: crate::Controller::end_episode

use crate::config::ControllerConfig;
use crate::controller::{
    Controller, EpisodeEnd, GoalFix, MotorCommand, PolicyKind, Reading, Readings, SensorFault, StepEvents,
};
use crate::discretise::N_STATES;
use crate::dqn::{DEFAULT_BLOB, Mlp, REACTIVE_BLOB};
use heapless::{Deque, Vec};
use hybridnav_protocol::{
    Action, Advice, AdviceSource, Decoder, DecoderStats, FIRMWARE_VERSION, FRAME_CRC, Heartbeat, MAX_WIRE_LEN,
    McuCounters, Message, PROTOCOL_VERSION, Policy, QAdjust, Situation, Trigger, TriggerContext, encode,
};

/// MCU time per step.
pub const STEP_US: u64 = 10_000;
/// Most bytes the UART delivers in one 10 ms step: 115 200 baud, 8N1 = 11 520 B/s.
pub const UART_BYTES_PER_STEP: usize = 115;
/// Seed of the Q-learning controller.
pub const Q_SEED: u64 = 0x4859_4252_4944_0001;
/// Seed of the DQN controller.
pub const DQN_SEED: u64 = 0x4859_4252_4944_0002;

const FIFO_LEN: usize = 2048;
const OPEN: [u16; 3] = [2000, 2000, 2000];
/// Goal distance at the start of each phase, metres.
const GOAL_START_M: f32 = 12.0;
/// The state the first navigation advice marks as bad: all Far, goal 15°–60° left.
const Q_LOW_STATE: u8 = 27 + 2 * 9 + 2 * 3 + 2;

/// The controller configuration of the scenario: the shipped defaults.
pub fn config() -> ControllerConfig {
    ControllerConfig::default()
}

/// The path a measured call took, for the instruction report.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Path {
    /// A step that is not an agent step and emits nothing special.
    Plain,
    /// A non-agent step that emits a telemetry frame.
    Telemetry,
    /// A Q-learning agent step: Bellman update, ε-greedy choice.
    AgentQ,
    /// A DQN agent step: one forward pass.
    AgentDqn,
    /// A step that sends a trigger of this situation.
    Trigger(Situation),
    /// A step that applies an advice.
    AdviceApplied,
    /// A step in which the shield refuses an advised action.
    ShieldRefused,
    /// A step that ignores an invalid or unknown advice.
    AdviceIgnored,
    /// A step held in safe stop by a sensor fault.
    SafeStop,
    /// `receive` of bytes that completed at least one valid frame.
    RxFrames,
    /// `receive` of bytes that completed a bad frame (garbage, CRC, version…).
    RxGarbage,
    /// `receive` of bytes that completed no frame.
    RxPartial,
    /// `end_episode`.
    EndEpisode,
}

/// Number of [`Path`] values.
pub const N_PATHS: usize = 19;

impl Path {
    /// Every path, in report order.
    pub const ALL: [Path; N_PATHS] = [
        Path::Plain,
        Path::Telemetry,
        Path::AgentQ,
        Path::AgentDqn,
        Path::Trigger(Situation::HighRiskAvoidance),
        Path::Trigger(Situation::DeadlockResolution),
        Path::Trigger(Situation::NavigationOptimization),
        Path::Trigger(Situation::QTableEnhancement),
        Path::Trigger(Situation::AdaptiveExploration),
        Path::Trigger(Situation::LearningRateOptimization),
        Path::Trigger(Situation::AdaptiveSpeed),
        Path::AdviceApplied,
        Path::ShieldRefused,
        Path::AdviceIgnored,
        Path::SafeStop,
        Path::RxFrames,
        Path::RxGarbage,
        Path::RxPartial,
        Path::EndEpisode,
    ];

    /// Position in [`Path::ALL`].
    pub const fn index(self) -> usize {
        match self {
            Path::Plain => 0,
            Path::Telemetry => 1,
            Path::AgentQ => 2,
            Path::AgentDqn => 3,
            Path::Trigger(s) => 4 + s.index(),
            Path::AdviceApplied => 11,
            Path::ShieldRefused => 12,
            Path::AdviceIgnored => 13,
            Path::SafeStop => 14,
            Path::RxFrames => 15,
            Path::RxGarbage => 16,
            Path::RxPartial => 17,
            Path::EndEpisode => 18,
        }
    }

    /// Report name.
    pub const fn name(self) -> &'static str {
        match self {
            Path::Plain => "step:plain",
            Path::Telemetry => "step:telemetry",
            Path::AgentQ => "step:agent_q_update",
            Path::AgentDqn => "step:agent_dqn_inference",
            Path::Trigger(Situation::HighRiskAvoidance) => "step:trigger:high_risk",
            Path::Trigger(Situation::DeadlockResolution) => "step:trigger:deadlock",
            Path::Trigger(Situation::NavigationOptimization) => "step:trigger:navigation",
            Path::Trigger(Situation::QTableEnhancement) => "step:trigger:q_table",
            Path::Trigger(Situation::AdaptiveExploration) => "step:trigger:exploration",
            Path::Trigger(Situation::LearningRateOptimization) => "step:trigger:learning_rate",
            Path::Trigger(Situation::AdaptiveSpeed) => "step:trigger:speed",
            Path::AdviceApplied => "step:advice_applied",
            Path::ShieldRefused => "step:shield_refused",
            Path::AdviceIgnored => "step:advice_ignored",
            Path::SafeStop => "step:safe_stop",
            Path::RxFrames => "receive:frames",
            Path::RxGarbage => "receive:garbage",
            Path::RxPartial => "receive:partial",
            Path::EndEpisode => "end_episode",
        }
    }

    /// Whether this is a `receive` call (the rest are `step` or `end_episode`).
    pub const fn is_receive(self) -> bool {
        matches!(self, Path::RxFrames | Path::RxGarbage | Path::RxPartial)
    }

    /// Whether this is a step (measured in two halves, see [`Probe`]).
    pub const fn is_step(self) -> bool {
        !self.is_receive() && !matches!(self, Path::EndEpisode)
    }
}

/// Brackets the measured calls of [`run`]. A step is measured in its two
/// halves: [`Controller::command`] (`start`, `stop`, [`Probe::motor`]), then
/// [`Commanded::finish`](crate::Commanded::finish) (`start`, `stop`,
/// [`Probe::record`] with the step's path).
///
/// [`Controller::command`]: crate::Controller::command
pub trait Probe {
    /// Right before a measured call.
    fn start(&mut self);
    /// Right after it.
    fn stop(&mut self);
    /// The call just stopped was the sensor-to-motor half of the step that
    /// [`Probe::record`] names next.
    fn motor(&mut self);
    /// Names the path of the call just stopped.
    fn record(&mut self, path: Path);
}

/// A probe that measures nothing (the host).
pub struct NoProbe;

impl Probe for NoProbe {
    fn start(&mut self) {}
    fn stop(&mut self) {}
    fn motor(&mut self) {}
    fn record(&mut self, _: Path) {}
}

/// 64-bit FNV-1a.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fnv1a(pub u64);

impl Default for Fnv1a {
    fn default() -> Self {
        Fnv1a(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv1a {
    /// Hashes `bytes` in.
    pub fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0 ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
}

/// What one phase (one controller) did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PhaseReport {
    /// Steps run.
    pub steps: u32,
    /// Triggers sent, by [`Situation::index`].
    pub triggers: [u32; 7],
    /// For each situation, bit `i` is set when it fired in segment `i`.
    pub trigger_segments: [u32; 7],
    /// Agent steps.
    pub agent_steps: u32,
    /// Steps with an applied advice.
    pub advice_applied: u32,
    /// Steps in which the shield refused an advised action.
    pub shield_refused: u32,
    /// Outcome frames decoded from the output.
    pub outcomes: u32,
    /// Outcome frames with `refused` set.
    pub refused_outcomes: u32,
    /// Horizon frames decoded from the output.
    pub horizons: u32,
    /// Telemetry frames decoded from the output.
    pub telemetry: u32,
    /// Hello frames decoded from the output.
    pub hellos: u32,
    /// Heartbeat frames decoded from the output.
    pub heartbeats: u32,
    /// Output frames that did not decode (must be 0).
    pub bad_output_frames: u32,
    /// Output messages that only the Pi may send (must be 0).
    pub unexpected_output: u32,
    /// Steps in safe stop during the sensor-fault segment.
    pub fault_safe_stops: u32,
    /// Safe-stop steps outside it (must be 0).
    pub other_safe_stops: u32,
    /// `rx_errors` added while the UART carried garbage.
    pub garbage_rx_errors: u32,
    /// Garbage bytes delivered.
    pub garbage_bytes: u32,
    /// Most bytes delivered in one step.
    pub max_rx_per_step: u32,
    /// Bad frames and advice sent on purpose (malformed, unknown trigger…).
    pub bad_advice_sent: u32,
    /// Q-table entries that are not zero at the end.
    pub learned_entries: u32,
    /// The controller's counters at the end.
    pub counters: McuCounters,
    /// The controller's Pi → MCU decoder statistics at the end.
    pub rx_stats: DecoderStats,
    /// `advice_ignored` added while malformed advice was being sent.
    pub bad_advice_ignored: u32,
    /// `rx_errors` added while malformed advice was being sent.
    pub bad_advice_rx_errors: u32,
    /// Final ε.
    pub epsilon: f32,
}

impl PhaseReport {
    /// Counts what one step did (`segment`: its index in the phase's script;
    /// `faulty_tof`: whether the segment's sensors were failing).
    fn tally_step(&mut self, ev: &StepEvents, segment: usize, faulty_tof: bool) {
        self.steps += 1;
        if let Some((_, sit)) = ev.trigger {
            self.triggers[sit.index()] += 1;
            self.trigger_segments[sit.index()] |= 1 << segment.min(31);
        }
        self.agent_steps += u32::from(ev.agent_step);
        self.advice_applied += u32::from(ev.advice_applied.is_some());
        self.shield_refused += u32::from(ev.shield_refused);
        if ev.safe_stop {
            if faulty_tof {
                self.fault_safe_stops += 1;
            } else {
                self.other_safe_stops += 1;
            }
        }
    }

    /// Takes the controller's state at the end of the phase: entries learned,
    /// counters, receive statistics, ε.
    fn finish(&mut self, c: &Controller) {
        let t = c.table();
        self.learned_entries =
            (0..N_STATES as u8).map(|s| t.row(s).iter().filter(|q| **q != 0.0).count() as u32).sum::<u32>();
        self.counters = *c.counters();
        self.rx_stats = *c.rx_stats();
        self.epsilon = c.epsilon();
    }
}

/// The result of [`run`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Report {
    /// FNV-1a over every step's action index and motor duties (f32 bits, LE).
    pub actions_digest: u64,
    /// FNV-1a over every byte the controllers emitted, in order.
    pub frames_digest: u64,
    /// Steps run, both phases.
    pub steps: u32,
    /// Bytes emitted, both phases.
    pub frame_bytes: u32,
    /// Whether the shipped DQN blob loaded.
    pub dqn_blob_ok: bool,
    /// The Q-learning phase.
    pub q: PhaseReport,
    /// The DQN phase (the shipped, trained blob).
    pub dqn: PhaseReport,
    /// The DQN phase with the hand-set blob.
    pub dqn_handset: PhaseReport,
}

/// Number of entries of [`Report::checks`].
pub const N_CHECKS: usize = 32;

impl Report {
    /// Every assertion of the scenario: (name, passed).
    pub fn checks(&self) -> [(&'static str, bool); N_CHECKS] {
        let (q, d) = (&self.q, &self.dqn);
        let t = |p: &PhaseReport, s: Situation| p.triggers[s.index()] >= 1;
        let q_only_in_dqn =
            Situation::ALL.iter().filter(|s| !s.applies_to_dqn()).map(|s| d.triggers[s.index()]).sum::<u32>();
        [
            ("q:trigger:high_risk_avoidance", t(q, Situation::HighRiskAvoidance)),
            ("q:trigger:deadlock_resolution", t(q, Situation::DeadlockResolution)),
            ("q:trigger:navigation_optimization", t(q, Situation::NavigationOptimization)),
            ("q:trigger:q_table_enhancement", t(q, Situation::QTableEnhancement)),
            ("q:trigger:adaptive_exploration", t(q, Situation::AdaptiveExploration)),
            ("q:trigger:learning_rate_optimization", t(q, Situation::LearningRateOptimization)),
            ("q:trigger:adaptive_speed", t(q, Situation::AdaptiveSpeed)),
            ("q:table_learned", q.learned_entries > 0 && q.agent_steps > 0),
            ("q:advice_applied", q.advice_applied >= 5),
            ("q:shield_refused", q.shield_refused >= 1 && q.refused_outcomes >= 1),
            ("q:outcomes_sent", q.outcomes >= 3),
            ("q:horizons_sent", q.horizons >= 3),
            ("q:safe_stop_on_sensor_failure", q.fault_safe_stops >= 3 && q.other_safe_stops == 0),
            ("q:sensor_faults_counted", q.counters.sensor_faults >= 20),
            ("q:garbage_counted", q.garbage_rx_errors >= 10 && q.garbage_bytes > 10_000),
            ("q:bad_advice_ignored", q.bad_advice_ignored >= 7),
            ("q:bad_frames_counted", q.bad_advice_rx_errors >= 5),
            (
                "q:bad_frames_by_kind",
                q.rx_stats.version_errors >= 1
                    && q.rx_stats.postcard_errors >= 2
                    && q.rx_stats.crc_errors >= 1
                    && q.rx_stats.length_errors >= 1
                    && q.rx_stats.bytes_discarded > 10_000,
            ),
            ("dqn:blob_loaded", self.dqn_blob_ok),
            ("dqn:inference_steps", d.agent_steps > 100),
            ("dqn:trigger:high_risk_avoidance", t(d, Situation::HighRiskAvoidance)),
            ("dqn:trigger:deadlock_resolution", t(d, Situation::DeadlockResolution)),
            ("dqn-handset:trigger:navigation_optimization", t(&self.dqn_handset, Situation::NavigationOptimization)),
            ("dqn:trigger:adaptive_speed", t(d, Situation::AdaptiveSpeed)),
            ("dqn:no_q_only_situations", q_only_in_dqn == 0),
            ("dqn:table_untouched", d.learned_entries == 0),
            ("dqn:advice_applied_and_refused", d.advice_applied >= 2 && d.shield_refused >= 1),
            ("dqn:safe_stop_and_garbage", d.fault_safe_stops >= 3 && d.garbage_rx_errors >= 1),
            ("frames:all_decode", q.bad_output_frames == 0 && d.bad_output_frames == 0),
            ("frames:mcu_messages_only", q.unexpected_output == 0 && d.unexpected_output == 0),
            (
                "frames:hello_heartbeat_telemetry",
                q.hellos == 1 && d.hellos == 1 && q.heartbeats > 10 && q.telemetry > 100,
            ),
            ("uart:at_most_115_bytes_per_step", q.max_rx_per_step <= 115 && d.max_rx_per_step <= 115),
        ]
    }

    /// Whether every check passed.
    pub fn passed(&self) -> bool {
        self.checks().iter().all(|(_, ok)| *ok)
    }
}

/// The three ToF readings of a segment.
#[derive(Clone, Copy, Debug)]
pub enum Tof {
    /// The same distances every step (front, left, right).
    Fixed([u16; 3]),
    /// Failing and out-of-range reads, scripted by step (see [`faulty`]).
    Faulty,
}

/// How the goal fix moves in a segment.
#[derive(Clone, Copy, Debug)]
pub enum Goal {
    /// Closer by this many mm per step.
    Approach(u16),
    /// No progress.
    Hold,
    /// An odometry glitch: −0.2 m then +0.1 m, each once per 10 steps.
    Jumpy,
}

/// What the UART carries in a segment besides the responder's advice.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Uart {
    /// Advice only.
    Clean,
    /// Pseudo-random garbage filling the link whenever it is idle.
    Garbage,
    /// Malformed frames and bad advice, scripted by step (see the source).
    BadAdvice,
}

/// One segment of the script.
#[derive(Clone, Copy, Debug)]
pub struct Segment {
    /// Name, for reports.
    pub name: &'static str,
    /// 10 ms steps.
    pub steps: u32,
    /// Distances.
    pub tof: Tof,
    /// Goal bearing, degrees, positive to the left.
    pub bearing_deg: i16,
    /// Goal motion.
    pub goal: Goal,
    /// UART traffic.
    pub uart: Uart,
    /// How the episode ends after the segment, if it does.
    pub end: Option<EpisodeEnd>,
}

const fn seg(name: &'static str, steps: u32, tof: Tof, bearing_deg: i16, goal: Goal) -> Segment {
    Segment { name, steps, tof, bearing_deg, goal, uart: Uart::Clean, end: None }
}

/// The Q-learning phase.
pub const Q_SEGMENTS: &[Segment] = &[
    seg("open", 300, Tof::Fixed(OPEN), 0, Goal::Approach(1)),
    Segment { end: Some(EpisodeEnd::Collision), ..seg("wall_60mm", 250, Tof::Fixed([60, 2000, 2000]), 0, Goal::Hold) },
    seg("no_progress", 400, Tof::Fixed(OPEN), 0, Goal::Hold),
    seg("medium_front", 200, Tof::Fixed([400, 2000, 2000]), 0, Goal::Approach(1)),
    Segment { end: Some(EpisodeEnd::Goal), ..seg("low_q_state", 400, Tof::Fixed(OPEN), 30, Goal::Approach(1)) },
    seg("steady", 1500, Tof::Fixed(OPEN), -30, Goal::Approach(1)),
    Segment { end: Some(EpisodeEnd::Timeout), ..seg("jumpy_goal", 1200, Tof::Fixed(OPEN), 90, Goal::Jumpy) },
    seg("dense", 600, Tof::Fixed([400, 300, 350]), 0, Goal::Approach(1)),
    seg("sensor_faults", 120, Tof::Faulty, 0, Goal::Approach(1)),
    Segment { uart: Uart::Garbage, ..seg("uart_garbage", 300, Tof::Fixed(OPEN), 0, Goal::Approach(1)) },
    Segment {
        uart: Uart::BadAdvice,
        end: Some(EpisodeEnd::Timeout),
        ..seg("bad_advice", 150, Tof::Fixed([70, 1500, 900]), 0, Goal::Approach(1))
    },
];

/// The DQN phase.
pub const DQN_SEGMENTS: &[Segment] = &[
    // Goal bearings are mostly off zero: sinf/cosf of the network inputs then take
    // their full path (at 0 they return at once).
    seg("open", 200, Tof::Fixed(OPEN), 20, Goal::Approach(1)),
    seg("wall_room_left", 200, Tof::Fixed([150, 900, 300]), -10, Goal::Approach(1)),
    seg("left_right_tie", 300, Tof::Fixed([200, 600, 600]), 0, Goal::Approach(1)),
    seg("wall_60mm", 200, Tof::Fixed([60, 2000, 2000]), -45, Goal::Hold),
    seg("no_progress", 400, Tof::Fixed(OPEN), 30, Goal::Hold),
    seg("dense", 400, Tof::Fixed([400, 300, 350]), -70, Goal::Approach(1)),
    seg("sensor_faults", 120, Tof::Faulty, 10, Goal::Approach(1)),
    Segment {
        uart: Uart::Garbage,
        end: Some(EpisodeEnd::Timeout),
        ..seg("uart_garbage", 100, Tof::Fixed(OPEN), 135, Goal::Approach(1))
    },
];

/// The scripted reads of the sensor-fault segment at its step `j`: bus errors and
/// timeouts (held for 3 steps, then safe stop), a corrupt 65535, the VL53L0X's
/// 8190/8191 "no target" codes, readings below the minimum and above the maximum
/// (3000 is clamped, 9000 cannot come from the sensor: a fault). Steps 90..95 also
/// lose the goal fix (NaN bearing and distance).
pub fn faulty(j: u32) -> [Reading; 3] {
    let base = [Ok(1200), Ok(1100), Ok(1000)];
    let mut r: [Reading; 3] = base;
    match j {
        0..2 => r[0] = Err(SensorFault::Bus),
        10..16 => r[1] = Err(SensorFault::Timeout),
        30..35 => r[2] = Ok(65_535),
        40..50 => (r[0], r[1]) = (Ok(8190), Ok(8191)),
        50..55 => r[2] = Ok(5),
        60..70 => (r[0], r[1]) = (Ok(3000), Ok(9000)),
        80..84 => r = [Err(SensorFault::Bus), Err(SensorFault::Timeout), Err(SensorFault::Bus)],
        _ => {}
    }
    r
}

/// Appends the COBS stuffing of `raw` and a delimiter (for hand-made frames).
fn push_cobs(raw: &[u8], out: &mut Deque<u8, FIFO_LEN>) {
    let mut block: Vec<u8, 254> = Vec::new();
    let emit = |block: &mut Vec<u8, 254>, out: &mut Deque<u8, FIFO_LEN>| {
        let _ = out.push_back(block.len() as u8 + 1);
        for b in block.iter() {
            let _ = out.push_back(*b);
        }
        block.clear();
    };
    for &b in raw {
        if b == 0 {
            emit(&mut block, out);
        } else {
            let _ = block.push(b);
            if block.len() == 254 {
                let _ = out.push_back(0xFF);
                for b in block.iter() {
                    let _ = out.push_back(*b);
                }
                block.clear();
            }
        }
    }
    emit(&mut block, out);
    let _ = out.push_back(0);
}

/// A frame with a correct CRC around an arbitrary version byte and body.
fn push_raw_frame(version: u8, body: &[u8], out: &mut Deque<u8, FIFO_LEN>) {
    let mut raw: Vec<u8, 64> = Vec::new();
    let _ = raw.push(version);
    let _ = raw.extend_from_slice(body);
    let crc = FRAME_CRC.checksum(&raw);
    let _ = raw.extend_from_slice(&crc.to_le_bytes());
    push_cobs(&raw, out);
}

/// The Pi's side and the bookkeeping of one phase.
struct Sim {
    policy: Policy,
    t_us: u64,
    goal_mm: u32,
    fifo: Deque<u8, FIFO_LEN>,
    xorshift: u32,
    next_advice_id: u32,
    first_trigger: Option<u32>,
    last_trigger: Option<u32>,
    high_risk_answers: u32,
    navigation_answers: u32,
    out_decoder: Decoder,
    rep: PhaseReport,
}

impl Sim {
    /// Takes this step's UART bytes from the FIFO into `chunk`: at most 115
    /// bytes per 10 ms. Returns how many.
    fn uart_chunk(&mut self, chunk: &mut [u8; UART_BYTES_PER_STEP]) -> usize {
        let mut n = 0;
        while n < UART_BYTES_PER_STEP {
            match self.fifo.pop_front() {
                Some(b) => {
                    chunk[n] = b;
                    n += 1;
                }
                None => break,
            }
        }
        self.rep.max_rx_per_step = self.rep.max_rx_per_step.max(n as u32);
        n
    }

    fn new(policy: Policy) -> Self {
        Self {
            policy,
            t_us: 0,
            goal_mm: (GOAL_START_M * 1000.0) as u32,
            fifo: Deque::new(),
            xorshift: 0x2545_F491,
            next_advice_id: 1000,
            first_trigger: None,
            last_trigger: None,
            high_risk_answers: 0,
            navigation_answers: 0,
            out_decoder: Decoder::new(),
            rep: PhaseReport::default(),
        }
    }

    fn rand(&mut self) -> u32 {
        let mut x = self.xorshift;
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        self.xorshift = x;
        x
    }

    fn advice(&mut self, trigger_id: u32) -> Advice {
        self.next_advice_id += 1;
        Advice {
            advice_id: self.next_advice_id,
            trigger_id,
            round: 0,
            source: AdviceSource::Llm,
            ttl_ms: 300,
            ..Advice::default()
        }
    }

    fn send(&mut self, m: &Message) {
        let mut buf = [0u8; MAX_WIRE_LEN];
        if let Ok(n) = encode(m, &mut buf) {
            // A leading delimiter ends any garbage the link carried before (an empty
            // frame, legal and ignored).
            let _ = self.fifo.push_back(0);
            for b in &buf[..n] {
                let _ = self.fifo.push_back(*b);
            }
        }
    }

    /// The scripted Pi: answers each trigger with advice of its situation.
    fn respond(&mut self, t: &Trigger) {
        self.first_trigger.get_or_insert(t.id);
        self.last_trigger = Some(t.id);
        let mut a = self.advice(t.id);
        match &t.context {
            TriggerContext::HighRiskAvoidance { .. } => {
                self.high_risk_answers += 1;
                // The first answer drives into the wall: the shield must refuse it.
                let act = if self.high_risk_answers == 1 {
                    Action::Forward
                } else if t.distances_mm[1] >= t.distances_mm[2] {
                    Action::Left
                } else {
                    Action::Right
                };
                let _ = a.actions.push(act);
            }
            TriggerContext::DeadlockResolution { .. } => {
                let _ = a.actions.extend_from_slice(&[Action::Right, Action::Right, Action::Forward]);
                a.ttl_ms = 600;
            }
            TriggerContext::NavigationOptimization { .. } => {
                self.navigation_answers += 1;
                let _ =
                    a.actions.push(if t.distances_mm[1] >= t.distances_mm[2] { Action::Left } else { Action::Right });
                a.ttl_ms = 200;
                if self.navigation_answers == 1 && self.policy == Policy::QLearning {
                    // Mark one state as bad (−5, clamped to −1 by the MCU) so that
                    // QTableEnhancement has low entries to report later.
                    for act in Action::ALL {
                        let _ = a.q_adjust.push(QAdjust { state: Q_LOW_STATE, action: act, delta: -5.0 });
                    }
                }
            }
            TriggerContext::QTableEnhancement { low_q } => {
                for e in low_q {
                    let _ = a.q_adjust.push(QAdjust { state: e.state, action: e.action, delta: 0.25 });
                }
                a.ttl_ms = 1000;
            }
            TriggerContext::AdaptiveExploration { epsilon, .. } => {
                a.epsilon = Some(epsilon * 0.5);
                a.ttl_ms = 1000;
            }
            TriggerContext::LearningRateOptimization { alpha, .. } => {
                a.alpha = Some(alpha * 0.5);
                a.ttl_ms = 1000;
            }
            TriggerContext::AdaptiveSpeed { obstacle_density, .. } => {
                // Out of range on purpose when the density is high: clamped to 0.2.
                a.speed = Some(if *obstacle_density > 0.5 { 0.0 } else { 1.0 });
                a.ttl_ms = 1000;
            }
        }
        self.send(&Message::Advice(a));
    }

    /// Scripted malformed traffic of the bad-advice segment at its step `j`.
    fn bad_traffic(&mut self, j: u32) {
        let last = self.last_trigger.unwrap_or(1);
        let mut sent = 1;
        match j {
            5 => {
                let mut a = self.advice(0xDEAD_BEEF);
                let _ = a.actions.push(Action::Stop);
                self.send(&Message::Advice(a));
            }
            10 => {
                let mut a = self.advice(last);
                a.epsilon = Some(f32::NAN);
                self.send(&Message::Advice(a));
            }
            15 => {
                let mut a = self.advice(last);
                let _ = a.q_adjust.push(QAdjust { state: N_STATES as u8 + 65, action: Action::Left, delta: 0.1 });
                self.send(&Message::Advice(a));
            }
            20 => {
                // Asks nothing.
                let a = self.advice(last);
                self.send(&Message::Advice(a));
            }
            25 => {
                let mut a = self.advice(last);
                a.speed = Some(f32::INFINITY);
                self.send(&Message::Advice(a));
            }
            30 => {
                // Only advice flows Pi → MCU.
                let hb = Heartbeat { firmware: FIRMWARE_VERSION, uptime_ms: 1, counters: McuCounters::default() };
                self.send(&Message::Heartbeat(hb));
            }
            35 => {
                // Stale: the phase's first trigger is far older than 8 s.
                let mut a = self.advice(self.first_trigger.unwrap_or(1));
                let _ = a.actions.push(Action::Stop);
                self.send(&Message::Advice(a));
            }
            40 => {
                // Three advices in one step: the two-slot queue takes two.
                for _ in 0..3 {
                    let mut a = self.advice(last);
                    let _ = a.actions.push(Action::Stop);
                    a.ttl_ms = 50;
                    self.send(&Message::Advice(a));
                }
            }
            45 => {
                // A valid advice frame with one byte flipped: CRC error.
                let mut a = self.advice(last);
                let _ = a.actions.push(Action::Stop);
                let mut buf = [0u8; MAX_WIRE_LEN];
                if let Ok(n) = encode(&Message::Advice(a), &mut buf) {
                    buf[n / 2] ^= 0x5A;
                    if buf[n / 2] == 0 {
                        buf[n / 2] = 0x5A;
                    }
                    let _ = self.fifo.push_back(0);
                    for b in &buf[..n] {
                        let _ = self.fifo.push_back(*b);
                    }
                }
            }
            50 => {
                // Truncated: the first half of a frame, then a delimiter.
                let mut a = self.advice(last);
                let _ = a.actions.push(Action::Left);
                let mut buf = [0u8; MAX_WIRE_LEN];
                if let Ok(n) = encode(&Message::Advice(a), &mut buf) {
                    let _ = self.fifo.push_back(0);
                    for b in &buf[..n / 2] {
                        let _ = self.fifo.push_back(*b);
                    }
                    let _ = self.fifo.push_back(0);
                }
            }
            55 => push_raw_frame(PROTOCOL_VERSION + 1, &[4, 1, 2, 0, 1, 0, 0, 0, 0, 0, 0], &mut self.fifo),
            60 => push_raw_frame(PROTOCOL_VERSION, &[4, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF], &mut self.fifo),
            65 => push_raw_frame(PROTOCOL_VERSION, &[9], &mut self.fifo),
            _ => sent = 0,
        }
        self.rep.bad_advice_sent += sent;
    }

    fn garbage(&mut self) {
        if !self.fifo.is_empty() {
            return;
        }
        // Every fourth chunk has no delimiter at all (overlong runs); the others
        // end a random frame somewhere.
        let r = self.rand();
        let delimit = !r.is_multiple_of(4);
        let at = (r >> 8) as usize % UART_BYTES_PER_STEP;
        for i in 0..UART_BYTES_PER_STEP {
            let mut b = (self.rand() >> 24) as u8;
            if b == 0 {
                b = 0xA5;
            }
            if delimit && i == at {
                b = 0;
            }
            let _ = self.fifo.push_back(b);
        }
        self.rep.garbage_bytes += UART_BYTES_PER_STEP as u32;
    }

    fn readings(&mut self, s: &Segment, j: u32) -> Readings {
        match s.goal {
            Goal::Approach(mm) => self.goal_mm = self.goal_mm.saturating_sub(u32::from(mm)),
            Goal::Hold => {}
            Goal::Jumpy => match j % 10 {
                0 if (j / 10).is_multiple_of(2) => self.goal_mm = self.goal_mm.saturating_sub(200),
                0 => self.goal_mm += 100,
                _ => {}
            },
        }
        let tof = match s.tof {
            Tof::Fixed(d) => [Ok(d[0]), Ok(d[1]), Ok(d[2])],
            Tof::Faulty => faulty(j),
        };
        let mut goal = GoalFix {
            bearing_rad: f32::from(s.bearing_deg) * (core::f32::consts::PI / 180.0),
            distance_m: self.goal_mm as f32 / 1000.0,
        };
        if matches!(s.tof, Tof::Faulty) && (90..95).contains(&j) {
            // Odometry lost: a goal fix of NaNs.
            goal = GoalFix { bearing_rad: f32::NAN, distance_m: f32::NAN };
        }
        Readings { tof, goal: Some(goal) }
    }

    /// Decodes the controller's output, tallies it and answers triggers.
    fn absorb(&mut self, frames: &[u8]) {
        let mut triggers: Vec<Trigger, 4> = Vec::new();
        for r in self.out_decoder.feed(frames) {
            match r {
                Ok(Message::Trigger(t)) => {
                    let _ = triggers.push(t);
                }
                Ok(Message::Telemetry(_)) => self.rep.telemetry += 1,
                Ok(Message::Hello(_)) => self.rep.hellos += 1,
                Ok(Message::Heartbeat(_)) => self.rep.heartbeats += 1,
                Ok(Message::Outcome(o)) => {
                    self.rep.outcomes += 1;
                    self.rep.refused_outcomes += u32::from(o.refused);
                }
                Ok(Message::Horizon(_)) => self.rep.horizons += 1,
                Ok(Message::Advice(_)) => self.rep.unexpected_output += 1,
                Err(_) => self.rep.bad_output_frames += 1,
            }
        }
        for t in &triggers {
            self.respond(t);
        }
    }
}

fn digest_step(actions: &mut Fnv1a, action: Action, motor: MotorCommand) {
    actions.write(&[action.index() as u8]);
    actions.write(&motor.left.to_bits().to_le_bytes());
    actions.write(&motor.right.to_bits().to_le_bytes());
}

fn run_phase<P: Probe>(
    c: &mut Controller,
    segments: &[Segment],
    policy: Policy,
    probe: &mut P,
    actions: &mut Fnv1a,
    frames: &mut Fnv1a,
    frame_bytes: &mut u32,
) -> PhaseReport {
    let mut sim = Sim::new(policy);
    let mut chunk = [0u8; UART_BYTES_PER_STEP];
    for (si, s) in segments.iter().enumerate() {
        let (err0, ign0) = (c.counters().rx_errors, c.counters().advice_ignored);
        for j in 0..s.steps {
            match s.uart {
                Uart::Clean => {}
                Uart::Garbage => sim.garbage(),
                Uart::BadAdvice => sim.bad_traffic(j),
            }
            let n = sim.uart_chunk(&mut chunk);
            if n > 0 {
                receive_measured(c, &chunk[..n], probe);
            }

            let readings = sim.readings(s, j);
            let now = sim.t_us;
            probe.start();
            let commanded = c.command(&readings, now);
            probe.stop();
            probe.motor();
            let (motor, action) = (commanded.motor, commanded.action);
            probe.start();
            let out = commanded.finish();
            probe.stop();
            debug_assert!(out.motor == motor && out.action == action);
            probe.record(step_path(&out.events, policy));
            digest_step(actions, out.action, out.motor);
            frames.write(out.frames);
            *frame_bytes += out.frames.len() as u32;
            sim.rep.tally_step(&out.events, si, matches!(s.tof, Tof::Faulty));
            sim.absorb(out.frames);
            sim.t_us += STEP_US;
        }
        let (err1, ign1) = (c.counters().rx_errors, c.counters().advice_ignored);
        match s.uart {
            Uart::Garbage => sim.rep.garbage_rx_errors += err1 - err0,
            Uart::BadAdvice => {
                sim.rep.bad_advice_rx_errors += err1 - err0;
                sim.rep.bad_advice_ignored += ign1 - ign0;
            }
            Uart::Clean => {}
        }
        if let Some(end) = s.end {
            probe.start();
            let out = c.end_episode(end, sim.t_us);
            probe.stop();
            probe.record(Path::EndEpisode);
            frames.write(out);
            *frame_bytes += out.len() as u32;
            sim.absorb(out);
        }
    }
    sim.rep.finish(c);
    sim.rep
}

/// Hands one step's UART bytes to the controller, measured, and records the
/// path by what they were: garbage, whole frames, or part of one.
fn receive_measured<P: Probe>(c: &mut Controller, bytes: &[u8], probe: &mut P) {
    let before = *c.counters();
    probe.start();
    c.receive(bytes);
    probe.stop();
    let after = c.counters();
    probe.record(if after.rx_errors != before.rx_errors {
        Path::RxGarbage
    } else if after.rx_frames != before.rx_frames {
        Path::RxFrames
    } else {
        Path::RxPartial
    });
}

/// The path a step took, by the most significant thing it did.
fn step_path(ev: &StepEvents, policy: Policy) -> Path {
    if ev.safe_stop {
        Path::SafeStop
    } else if let Some((_, sit)) = ev.trigger {
        Path::Trigger(sit)
    } else if ev.advice_applied.is_some() {
        Path::AdviceApplied
    } else if ev.shield_refused {
        Path::ShieldRefused
    } else if ev.advice_ignored {
        Path::AdviceIgnored
    } else if ev.agent_step {
        if policy == Policy::Dqn { Path::AgentDqn } else { Path::AgentQ }
    } else if ev.telemetry {
        Path::Telemetry
    } else {
        Path::Plain
    }
}

/// Runs the whole script (both phases) and reports what happened.
pub fn run<P: Probe>(probe: &mut P) -> Report {
    let mut rep = Report::default();
    let mut actions = Fnv1a::default();
    let mut frames = Fnv1a::default();
    let mut bytes = 0;
    let mut c = Controller::new(config(), PolicyKind::QLearning, Q_SEED);
    rep.q = run_phase(&mut c, Q_SEGMENTS, Policy::QLearning, probe, &mut actions, &mut frames, &mut bytes);
    match (Mlp::from_blob(DEFAULT_BLOB), Mlp::from_blob(REACTIVE_BLOB)) {
        (Ok(mlp), Ok(handset)) => {
            rep.dqn_blob_ok = true;
            let mut c = Controller::new(config(), PolicyKind::Dqn(mlp), DQN_SEED);
            rep.dqn = run_phase(&mut c, DQN_SEGMENTS, Policy::Dqn, probe, &mut actions, &mut frames, &mut bytes);
            let mut c = Controller::new(config(), PolicyKind::Dqn(handset), DQN_SEED);
            rep.dqn_handset =
                run_phase(&mut c, DQN_SEGMENTS, Policy::Dqn, probe, &mut actions, &mut frames, &mut bytes);
        }
        _ => rep.dqn_blob_ok = false,
    }
    rep.actions_digest = actions.0;
    rep.frames_digest = frames.0;
    rep.steps = rep.q.steps + rep.dqn.steps + rep.dqn_handset.steps;
    rep.frame_bytes = bytes;
    rep
}
