//! The messages that cross the UART.
//!
//! Field order is wire order: postcard serialises struct fields in declaration
//! order and enum variants by their index, so reordering fields or variants is a
//! protocol change and must bump [`crate::PROTOCOL_VERSION`].

use heapless::Vec;
use serde::{Deserialize, Serialize};

/// Number of actions of the robot.
pub const N_ACTIONS: usize = 4;
/// Longest window of recent states/actions a [`TriggerContext`] carries.
pub const MAX_WINDOW: usize = 16;
/// Longest action sequence an [`Advice`] may carry.
pub const MAX_ADVICE_ACTIONS: usize = 4;
/// Most Q-value adjustments one [`Advice`] may carry.
pub const MAX_Q_ADJUST: usize = 4;
/// Most low Q entries one QTableEnhancement trigger carries.
pub const MAX_LOW_Q: usize = 4;
/// Recent rewards carried by an AdaptiveExploration trigger.
pub const MAX_REWARDS: usize = 8;

/// One of the robot's four discrete actions (wire: variant index 0..=3).
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Debug, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[repr(u8)]
pub enum Action {
    /// Both wheels forward.
    Forward = 0,
    /// Arc to the left (counter-clockwise).
    Left = 1,
    /// Arc to the right (clockwise).
    Right = 2,
    /// Motors off.
    Stop = 3,
}

impl Action {
    /// All actions, in index order.
    pub const ALL: [Action; N_ACTIONS] = [Action::Forward, Action::Left, Action::Right, Action::Stop];

    /// The action's index (0..4), as used in Q-tables and DQN outputs.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The action with this index, if any.
    pub const fn from_index(i: usize) -> Option<Action> {
        match i {
            0 => Some(Action::Forward),
            1 => Some(Action::Left),
            2 => Some(Action::Right),
            3 => Some(Action::Stop),
            _ => None,
        }
    }

    /// Lower-case name, as used in prompts and grammars.
    pub const fn name(self) -> &'static str {
        match self {
            Action::Forward => "forward",
            Action::Left => "left",
            Action::Right => "right",
            Action::Stop => "stop",
        }
    }

    /// Parses a lower-case name produced by [`Action::name`].
    pub fn from_name(s: &str) -> Option<Action> {
        Action::ALL.into_iter().find(|a| a.name() == s)
    }
}

/// The seven situations in which the MCU asks the Pi for help (DESIGN.md §2).
///
/// The declaration order is the priority order: when several fire in one step,
/// the first wins, and the llm-worker serves queued requests in this order.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Debug, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[repr(u8)]
pub enum Situation {
    /// A reading is critically close.
    HighRiskAvoidance = 0,
    /// The same states repeat with no progress toward the goal.
    DeadlockResolution = 1,
    /// The policy is unsure (flat Q-values / DQN outputs).
    NavigationOptimization = 2,
    /// Q-values of visited states are low or stuck.
    QTableEnhancement = 3,
    /// Learning stalls: exploration should change.
    AdaptiveExploration = 4,
    /// TD errors oscillate or stall: the learning rate should change.
    LearningRateOptimization = 5,
    /// Obstacle density changed: the speed should change.
    AdaptiveSpeed = 6,
}

impl Situation {
    /// All situations, in priority order.
    pub const ALL: [Situation; 7] = [
        Situation::HighRiskAvoidance,
        Situation::DeadlockResolution,
        Situation::NavigationOptimization,
        Situation::QTableEnhancement,
        Situation::AdaptiveExploration,
        Situation::LearningRateOptimization,
        Situation::AdaptiveSpeed,
    ];

    /// Index 0..7 (also the priority: lower is more urgent).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The situation with this index, if any.
    pub const fn from_index(i: usize) -> Option<Situation> {
        if i < Self::ALL.len() { Some(Self::ALL[i]) } else { None }
    }

    /// Stable snake_case name used in configs, logs, JSON and the RAG store.
    pub const fn name(self) -> &'static str {
        match self {
            Situation::HighRiskAvoidance => "high_risk_avoidance",
            Situation::DeadlockResolution => "deadlock_resolution",
            Situation::NavigationOptimization => "navigation_optimization",
            Situation::QTableEnhancement => "q_table_enhancement",
            Situation::AdaptiveExploration => "adaptive_exploration",
            Situation::LearningRateOptimization => "learning_rate_optimization",
            Situation::AdaptiveSpeed => "adaptive_speed",
        }
    }

    /// Whether the DQN variant uses this situation (it has no table, ε or α to tune).
    pub const fn applies_to_dqn(self) -> bool {
        matches!(
            self,
            Situation::HighRiskAvoidance
                | Situation::DeadlockResolution
                | Situation::NavigationOptimization
                | Situation::AdaptiveSpeed
        )
    }
}

/// Which policy runs on the MCU.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Debug, Hash)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[repr(u8)]
pub enum Policy {
    /// Tabular Q-learning, learning on-line.
    QLearning = 0,
    /// Inference of a DQN trained off-board (or the hand-set one; the blob says which).
    Dqn = 1,
}

impl Policy {
    /// Stable lower-case name.
    pub const fn name(self) -> &'static str {
        match self {
            Policy::QLearning => "q",
            Policy::Dqn => "dqn",
        }
    }
}

/// Periodic state of the control loop (rate-limited, see the firmware docs).
#[derive(Serialize, Deserialize, Clone, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct Telemetry {
    /// Telemetry sequence number; gaps mean frames skipped by the link budget or lost.
    pub seq: u32,
    /// MCU time, µs since boot.
    pub t_us: u64,
    /// Front, front-left, front-right distances in mm (after fault handling).
    pub distances_mm: [u16; 3],
    /// Discrete state id (see the firmware's discretiser docs).
    pub state: u8,
    /// Action driven in this step (after advice and shield).
    pub action: Action,
    /// Reward of the last agent step.
    pub reward: f32,
    /// Q-values (or DQN outputs) of the current state, by action index.
    pub q: [f32; N_ACTIONS],
    /// Exploration rate ε.
    pub epsilon: f32,
    /// Learning rate α.
    pub alpha: f32,
    /// Speed scale in [0, 1] of the maximum wheel speed.
    pub speed: f32,
    /// Episode counter.
    pub episode: u32,
    /// Step counter within the episode (100 Hz steps).
    pub step: u32,
    /// Bit set of [`TelemetryFlags`].
    pub flags: u8,
}

/// Bits of [`Telemetry::flags`].
pub struct TelemetryFlags;

impl TelemetryFlags {
    /// An advice is being applied.
    pub const ADVICE_ACTIVE: u8 = 1 << 0;
    /// The shield changed this step's action.
    pub const SHIELDED: u8 = 1 << 1;
    /// The motors are held stopped by a fault (sensor failure, overrun).
    pub const SAFE_STOP: u8 = 1 << 2;
    /// A trigger is waiting for its advice.
    pub const AWAITING_ADVICE: u8 = 1 << 3;
}

/// A request for help from the Pi.
#[derive(Serialize, Deserialize, Clone, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct Trigger {
    /// Trigger id, unique per boot (see [`Hello::boot_id`]).
    pub id: u32,
    /// MCU time, µs since boot.
    pub t_us: u64,
    /// The policy that runs.
    pub policy: Policy,
    /// Discrete state id at the trigger.
    pub state: u8,
    /// Front, front-left, front-right distances in mm.
    pub distances_mm: [u16; 3],
    /// Goal bearing in centidegrees, positive to the left; `i16::MIN` when unknown.
    pub goal_bearing_cdeg: i16,
    /// The last action driven.
    pub last_action: Action,
    /// Q-values (or DQN outputs) of the current state.
    pub q: [f32; N_ACTIONS],
    /// Episode counter.
    pub episode: u32,
    /// What this situation's prompt needs; the variant is the situation.
    pub context: TriggerContext,
}

impl Trigger {
    /// The situation this trigger asks about.
    pub fn situation(&self) -> Situation {
        self.context.situation()
    }
}

/// One (state, action) Q entry.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct QEntry {
    /// State id.
    pub state: u8,
    /// Action.
    pub action: Action,
    /// Its Q-value.
    pub q: f32,
}

/// The situation-specific values of a [`Trigger`]: only what its prompt needs.
#[derive(Serialize, Deserialize, Clone, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub enum TriggerContext {
    /// Which readings are critical.
    HighRiskAvoidance {
        /// Bit i set: sensor i (front, left, right) is below `threshold_mm`.
        critical_mask: u8,
        /// The critical threshold in mm.
        threshold_mm: u16,
    },
    /// The repeating window.
    DeadlockResolution {
        /// Recent states, oldest first (one per agent step).
        #[cfg_attr(feature = "schema", schemars(with = "std::vec::Vec<u8>"))]
        recent_states: Vec<u8, MAX_WINDOW>,
        /// Recent actions, oldest first.
        #[cfg_attr(feature = "schema", schemars(with = "std::vec::Vec<Action>"))]
        recent_actions: Vec<Action, MAX_WINDOW>,
        /// Progress toward the goal over the window in mm (negative: moved away).
        progress_mm: i16,
    },
    /// The policy is unsure.
    NavigationOptimization {
        /// Recent actions, oldest first.
        #[cfg_attr(feature = "schema", schemars(with = "std::vec::Vec<Action>"))]
        recent_actions: Vec<Action, MAX_WINDOW>,
        /// Best minus second-best Q-value.
        margin: f32,
    },
    /// Underperforming Q entries.
    QTableEnhancement {
        /// The lowest Q entries among recently visited states.
        #[cfg_attr(feature = "schema", schemars(with = "std::vec::Vec<QEntry>"))]
        low_q: Vec<QEntry, MAX_LOW_Q>,
    },
    /// Exploration may need to change.
    AdaptiveExploration {
        /// Current ε.
        epsilon: f32,
        /// Mean reward of recent agent-step windows, oldest first.
        #[cfg_attr(feature = "schema", schemars(with = "std::vec::Vec<f32>"))]
        recent_rewards: Vec<f32, MAX_REWARDS>,
    },
    /// The learning rate may need to change.
    LearningRateOptimization {
        /// Current α.
        alpha: f32,
        /// Mean |TD error| over the window.
        td_error_abs: f32,
        /// Share of consecutive TD errors that changed sign, in [0, 1].
        td_sign_flips: f32,
    },
    /// Obstacle density changed.
    AdaptiveSpeed {
        /// Current speed scale.
        speed: f32,
        /// Share of readings in Close/Medium over the window, in [0, 1].
        obstacle_density: f32,
    },
}

impl TriggerContext {
    /// The situation of this context.
    pub fn situation(&self) -> Situation {
        match self {
            TriggerContext::HighRiskAvoidance { .. } => Situation::HighRiskAvoidance,
            TriggerContext::DeadlockResolution { .. } => Situation::DeadlockResolution,
            TriggerContext::NavigationOptimization { .. } => Situation::NavigationOptimization,
            TriggerContext::QTableEnhancement { .. } => Situation::QTableEnhancement,
            TriggerContext::AdaptiveExploration { .. } => Situation::AdaptiveExploration,
            TriggerContext::LearningRateOptimization { .. } => Situation::LearningRateOptimization,
            TriggerContext::AdaptiveSpeed { .. } => Situation::AdaptiveSpeed,
        }
    }
}

/// Who produced an advice.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Debug, Hash, Default)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[repr(u8)]
pub enum AdviceSource {
    /// The language model, first answer.
    Llm = 0,
    /// The rule-based fallback advisor (deadline missed, model failed, answer invalid).
    #[default]
    Fallback = 1,
    /// The language model, answering a correction prompt.
    Correction = 2,
    /// The rule-based advisor answering at once while the model works (anytime
    /// advice): a final advice for the same trigger and round follows — the
    /// model's, or the rules' own again when the model cannot — and replaces or
    /// confirms this one (see the firmware's advice docs).
    Rules = 3,
}

impl AdviceSource {
    /// Stable lower-case name.
    pub const fn name(self) -> &'static str {
        match self {
            AdviceSource::Llm => "llm",
            AdviceSource::Fallback => "fallback",
            AdviceSource::Correction => "correction",
            AdviceSource::Rules => "rules",
        }
    }
}

/// A Q-value adjustment.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct QAdjust {
    /// State id.
    pub state: u8,
    /// Action.
    pub action: Action,
    /// Added to Q(state, action) (the MCU clamps it to its bound).
    pub delta: f32,
}

/// The Pi's answer to a trigger.
#[derive(Serialize, Deserialize, Clone, PartialEq, Debug, Default)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct Advice {
    /// Advice id, unique per Pi session.
    pub advice_id: u32,
    /// The trigger it answers.
    pub trigger_id: u32,
    /// 0 for the first answer, n for the n-th correction.
    pub round: u8,
    /// Who produced it.
    pub source: AdviceSource,
    /// Actions to drive, in order; the sequence lasts `ttl_ms` in total.
    #[cfg_attr(feature = "schema", schemars(with = "std::vec::Vec<Action>"))]
    pub actions: Vec<Action, MAX_ADVICE_ACTIONS>,
    /// Time to live of the action sequence, or the evaluation window of
    /// parameter-only advice, in ms.
    pub ttl_ms: u16,
    /// Q-value adjustments.
    #[cfg_attr(feature = "schema", schemars(with = "std::vec::Vec<QAdjust>"))]
    pub q_adjust: Vec<QAdjust, MAX_Q_ADJUST>,
    /// New exploration rate.
    pub epsilon: Option<f32>,
    /// New learning rate.
    pub alpha: Option<f32>,
    /// New speed scale.
    pub speed: Option<f32>,
}

/// The measured effect of an applied advice.
#[derive(Serialize, Deserialize, Clone, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct Outcome {
    /// The advice it measures.
    pub advice_id: u32,
    /// The trigger that advice answered.
    pub trigger_id: u32,
    /// Mean agent-step reward before the advice was applied.
    pub reward_before: f32,
    /// Mean agent-step reward while it was active and shortly after.
    pub reward_after: f32,
    /// The shield refused the advised action (the advice was cancelled).
    pub refused: bool,
    /// 100 Hz steps during which the advice was active.
    pub steps_active: u16,
    /// MCU time, µs since boot, when the outcome was measured.
    pub t_us: u64,
}

/// How a [`Horizon`] ended.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Debug, Default)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[repr(u8)]
pub enum HorizonEnd {
    /// The horizon ran its full length; the episode goes on.
    #[default]
    Elapsed = 0,
    /// The goal was reached within it.
    Goal = 1,
    /// The robot collided within it.
    Collision = 2,
    /// The episode timed out within it.
    Timeout = 3,
}

/// What happened in the seconds after a trigger: the measured consequence of
/// the advice it got (or of the local policy, if none arrived), from which the
/// Pi labels the advice. One per trigger; see the firmware's `horizon` module
/// for the measurement and the labels.
#[derive(Serialize, Deserialize, Clone, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct Horizon {
    /// The trigger it follows.
    pub trigger_id: u32,
    /// The last advice applied for that trigger (0: none arrived in time).
    pub advice_id: u32,
    /// The trigger's situation.
    pub situation: Situation,
    /// How long it was measured, ms (shorter than configured when the episode ended).
    pub elapsed_ms: u16,
    /// How it ended.
    pub end: HorizonEnd,
    /// Smallest reading over the horizon, mm.
    pub min_distance_mm: u16,
    /// Smallest reading at its end, mm.
    pub final_distance_mm: u16,
    /// 100 Hz steps with a reading at or below the near-miss distance.
    pub near_miss_steps: u16,
    /// Decrease of the distance to the goal over the horizon, mm (negative: moved away).
    pub progress_mm: i16,
    /// Sum of the step rewards over the horizon, terminal reward included.
    pub reward: f32,
}

/// Firmware version, semantic.
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct FirmwareVersion {
    /// Major.
    pub major: u8,
    /// Minor.
    pub minor: u8,
    /// Patch.
    pub patch: u8,
}

/// Sent once at boot (and after a link resync).
#[derive(Serialize, Deserialize, Clone, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct Hello {
    /// Firmware version.
    pub firmware: FirmwareVersion,
    /// Random per boot, so the Pi can tell trigger ids of different boots apart.
    pub boot_id: u32,
    /// The policy that runs.
    pub policy: Policy,
    /// Milliseconds since boot.
    pub uptime_ms: u64,
}

/// MCU-side counters carried by [`Heartbeat`].
#[derive(Serialize, Deserialize, Clone, Copy, PartialEq, Eq, Debug, Default)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct McuCounters {
    /// Frames received from the Pi and decoded.
    pub rx_frames: u32,
    /// Frames received from the Pi that failed to decode (any error kind).
    pub rx_errors: u32,
    /// Advice applied.
    pub advice_applied: u32,
    /// Advice refused by the shield.
    pub advice_refused: u32,
    /// Advice ignored: unknown or stale trigger id, or invalid values.
    pub advice_ignored: u32,
    /// Telemetry frames skipped by the link budget.
    pub telemetry_skipped: u32,
    /// Sensor reads that failed or were out of range.
    pub sensor_faults: u32,
    /// Steps spent in safe stop.
    pub safe_stop_steps: u32,
}

/// Sent once a second.
#[derive(Serialize, Deserialize, Clone, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub struct Heartbeat {
    /// Firmware version.
    pub firmware: FirmwareVersion,
    /// Milliseconds since boot.
    pub uptime_ms: u64,
    /// Counters since boot.
    pub counters: McuCounters,
}

/// Everything that crosses the link (wire: variant index, then the payload).
#[derive(Serialize, Deserialize, Clone, PartialEq, Debug)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
pub enum Message {
    /// MCU → Pi, at boot.
    Hello(Hello),
    /// MCU → Pi, 1 Hz.
    Heartbeat(Heartbeat),
    /// MCU → Pi, rate-limited.
    Telemetry(Telemetry),
    /// MCU → Pi, when the decision function fires.
    Trigger(Trigger),
    /// Pi → MCU.
    Advice(Advice),
    /// MCU → Pi, when an applied advice expired or was refused.
    Outcome(Outcome),
    /// MCU → Pi, a few seconds after each trigger (appended in protocol
    /// version 1: receivers of older builds count it as a postcard error).
    Horizon(Horizon),
}

impl Message {
    /// Short kind name for logs and counters.
    pub const fn kind(&self) -> &'static str {
        match self {
            Message::Hello(_) => "hello",
            Message::Heartbeat(_) => "heartbeat",
            Message::Telemetry(_) => "telemetry",
            Message::Trigger(_) => "trigger",
            Message::Advice(_) => "advice",
            Message::Outcome(_) => "outcome",
            Message::Horizon(_) => "horizon",
        }
    }
}
