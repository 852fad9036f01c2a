//! The payload types on the bus: fixed-size `#[repr(C)]` structs, each with an
//! explicit, versioned `#[type_name]` so that every process — whatever its
//! module paths — opens the same service, and conversions from and to the
//! protocol's messages.
//!
//! Enums travel as their protocol index (`u8`); optional values as a flag bit
//! plus a value; variable-length lists as a fixed array plus a length.

use heapless::Vec as HVec;
use hybridnav_protocol as proto;
use hybridnav_protocol::{Action, AdviceSource, Policy, Situation};
use iceoryx2::prelude::*;

/// Why a bus payload did not convert back into a protocol message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PayloadError {
    /// An enum index out of range.
    #[error("{field}: invalid value {value}")]
    BadEnum {
        /// The field.
        field: &'static str,
        /// Its value.
        value: u8,
    },
}

fn action(field: &'static str, v: u8) -> Result<Action, PayloadError> {
    Action::from_index(v as usize).ok_or(PayloadError::BadEnum { field, value: v })
}

fn policy(v: u8) -> Result<Policy, PayloadError> {
    match v {
        0 => Ok(Policy::QLearning),
        1 => Ok(Policy::Dqn),
        _ => Err(PayloadError::BadEnum { field: "policy", value: v }),
    }
}

fn source(v: u8) -> Result<AdviceSource, PayloadError> {
    match v {
        0 => Ok(AdviceSource::Llm),
        1 => Ok(AdviceSource::Fallback),
        2 => Ok(AdviceSource::Correction),
        3 => Ok(AdviceSource::Rules),
        _ => Err(PayloadError::BadEnum { field: "source", value: v }),
    }
}

/// The user header of every sample: per-publisher sequence number (gaps mean
/// lost samples) and timestamps, all ns since the Unix epoch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::Stamp/v1")]
pub struct Stamp {
    /// Per-publisher sequence number, from 0.
    pub seq: u64,
    /// When the sample was published.
    pub publish_ns: u64,
    /// When the serial frame this sample stems from was received by
    /// serial-ingress (0 when it stems from none).
    pub origin_ns: u64,
}

/// [`proto::Telemetry`] on the bus.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::Telemetry/v1")]
pub struct BusTelemetry {
    /// MCU time, µs.
    pub t_us: u64,
    /// Telemetry sequence number of the MCU.
    pub seq: u32,
    /// Episode.
    pub episode: u32,
    /// Step in the episode.
    pub step: u32,
    /// Reward of the last agent step.
    pub reward: f32,
    /// Q-values / DQN outputs.
    pub q: [f32; 4],
    /// ε.
    pub epsilon: f32,
    /// α.
    pub alpha: f32,
    /// Speed scale.
    pub speed: f32,
    /// Front, left, right, mm.
    pub distances_mm: [u16; 3],
    /// State id.
    pub state: u8,
    /// Action index.
    pub action: u8,
    /// [`proto::TelemetryFlags`].
    pub flags: u8,
    /// Padding.
    pub _pad: [u8; 3],
}

impl From<&proto::Telemetry> for BusTelemetry {
    fn from(t: &proto::Telemetry) -> Self {
        Self {
            t_us: t.t_us,
            seq: t.seq,
            episode: t.episode,
            step: t.step,
            reward: t.reward,
            q: t.q,
            epsilon: t.epsilon,
            alpha: t.alpha,
            speed: t.speed,
            distances_mm: t.distances_mm,
            state: t.state,
            action: t.action as u8,
            flags: t.flags,
            _pad: [0; 3],
        }
    }
}

impl TryFrom<&BusTelemetry> for proto::Telemetry {
    type Error = PayloadError;
    fn try_from(b: &BusTelemetry) -> Result<Self, PayloadError> {
        Ok(Self {
            seq: b.seq,
            t_us: b.t_us,
            distances_mm: b.distances_mm,
            state: b.state,
            action: action("action", b.action)?,
            reward: b.reward,
            q: b.q,
            epsilon: b.epsilon,
            alpha: b.alpha,
            speed: b.speed,
            episode: b.episode,
            step: b.step,
            flags: b.flags,
        })
    }
}

/// A (state, action, value) entry.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::QEntry/v1")]
pub struct BusQEntry {
    /// The value (Q or delta).
    pub value: f32,
    /// State id.
    pub state: u8,
    /// Action index.
    pub action: u8,
    /// Padding.
    pub _pad: [u8; 2],
}

/// [`proto::Trigger`] on the bus, its context flattened: which context fields
/// are meaningful depends on `situation` (see [`proto::TriggerContext`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::Trigger/v1")]
pub struct BusTrigger {
    /// MCU time, µs.
    pub t_us: u64,
    /// Trigger id.
    pub id: u32,
    /// Episode.
    pub episode: u32,
    /// Q-values / DQN outputs of the state.
    pub q: [f32; 4],
    /// Front, left, right, mm.
    pub distances_mm: [u16; 3],
    /// Goal bearing, centidegrees (`i16::MIN`: unknown).
    pub goal_bearing_cdeg: i16,
    /// [`Policy`] index.
    pub policy: u8,
    /// [`Situation`] index.
    pub situation: u8,
    /// State id.
    pub state: u8,
    /// Last action index.
    pub last_action: u8,
    /// HighRisk: critical mask.
    pub critical_mask: u8,
    /// Deadlock/Navigation: used length of the windows.
    pub window_len: u8,
    /// QTable: used length of `low_q`.
    pub low_q_len: u8,
    /// Exploration: used length of `rewards`.
    pub rewards_len: u8,
    /// HighRisk: threshold, mm.
    pub threshold_mm: u16,
    /// Deadlock: progress over the window, mm.
    pub progress_mm: i16,
    /// Deadlock: recent states.
    pub window_states: [u8; 16],
    /// Deadlock/Navigation: recent actions.
    pub window_actions: [u8; 16],
    /// QTable: the low entries.
    pub low_q: [BusQEntry; 4],
    /// Exploration: recent mean rewards.
    pub rewards: [f32; 8],
    /// Navigation: Q margin.
    pub margin: f32,
    /// Exploration: ε.
    pub epsilon: f32,
    /// LearningRate: α.
    pub alpha: f32,
    /// LearningRate: mean |TD|.
    pub td_error_abs: f32,
    /// LearningRate: sign-flip share.
    pub td_sign_flips: f32,
    /// Speed: speed.
    pub speed: f32,
    /// Speed: obstacle density.
    pub obstacle_density: f32,
}

impl From<&proto::Trigger> for BusTrigger {
    fn from(t: &proto::Trigger) -> Self {
        use proto::TriggerContext as C;
        let mut b = BusTrigger {
            t_us: t.t_us,
            id: t.id,
            episode: t.episode,
            q: t.q,
            distances_mm: t.distances_mm,
            goal_bearing_cdeg: t.goal_bearing_cdeg,
            policy: t.policy as u8,
            situation: t.situation() as u8,
            state: t.state,
            last_action: t.last_action as u8,
            ..BusTrigger::default()
        };
        match &t.context {
            C::HighRiskAvoidance { critical_mask, threshold_mm } => {
                b.critical_mask = *critical_mask;
                b.threshold_mm = *threshold_mm;
            }
            C::DeadlockResolution { recent_states, recent_actions, progress_mm } => {
                b.window_len = recent_states.len().min(recent_actions.len()) as u8;
                for (i, (s, a)) in recent_states.iter().zip(recent_actions).enumerate() {
                    b.window_states[i] = *s;
                    b.window_actions[i] = *a as u8;
                }
                b.progress_mm = *progress_mm;
            }
            C::NavigationOptimization { recent_actions, margin } => {
                b.window_len = recent_actions.len() as u8;
                for (i, a) in recent_actions.iter().enumerate() {
                    b.window_actions[i] = *a as u8;
                }
                b.margin = *margin;
            }
            C::QTableEnhancement { low_q } => {
                b.low_q_len = low_q.len() as u8;
                for (i, e) in low_q.iter().enumerate() {
                    b.low_q[i] = BusQEntry { value: e.q, state: e.state, action: e.action as u8, _pad: [0; 2] };
                }
            }
            C::AdaptiveExploration { epsilon, recent_rewards } => {
                b.epsilon = *epsilon;
                b.rewards_len = recent_rewards.len() as u8;
                b.rewards[..recent_rewards.len()].copy_from_slice(recent_rewards);
            }
            C::LearningRateOptimization { alpha, td_error_abs, td_sign_flips } => {
                b.alpha = *alpha;
                b.td_error_abs = *td_error_abs;
                b.td_sign_flips = *td_sign_flips;
            }
            C::AdaptiveSpeed { speed, obstacle_density } => {
                b.speed = *speed;
                b.obstacle_density = *obstacle_density;
            }
        }
        b
    }
}

impl TryFrom<&BusTrigger> for proto::Trigger {
    type Error = PayloadError;
    fn try_from(b: &BusTrigger) -> Result<Self, PayloadError> {
        use proto::TriggerContext as C;
        let n = usize::from(b.window_len).min(16);
        let actions = || -> Result<HVec<Action, 16>, PayloadError> {
            b.window_actions[..n].iter().map(|a| action("window_actions", *a)).collect()
        };
        let situation = Situation::from_index(usize::from(b.situation))
            .ok_or(PayloadError::BadEnum { field: "situation", value: b.situation })?;
        let context = match situation {
            Situation::HighRiskAvoidance => {
                C::HighRiskAvoidance { critical_mask: b.critical_mask, threshold_mm: b.threshold_mm }
            }
            Situation::DeadlockResolution => C::DeadlockResolution {
                recent_states: HVec::from_slice(&b.window_states[..n]).unwrap_or_default(),
                recent_actions: actions()?,
                progress_mm: b.progress_mm,
            },
            Situation::NavigationOptimization => {
                C::NavigationOptimization { recent_actions: actions()?, margin: b.margin }
            }
            Situation::QTableEnhancement => {
                let n = usize::from(b.low_q_len).min(4);
                let low_q = b.low_q[..n]
                    .iter()
                    .map(|e| Ok(proto::QEntry { state: e.state, action: action("low_q", e.action)?, q: e.value }))
                    .collect::<Result<_, PayloadError>>()?;
                C::QTableEnhancement { low_q }
            }
            Situation::AdaptiveExploration => {
                let n = usize::from(b.rewards_len).min(8);
                C::AdaptiveExploration {
                    epsilon: b.epsilon,
                    recent_rewards: HVec::from_slice(&b.rewards[..n]).unwrap_or_default(),
                }
            }
            Situation::LearningRateOptimization => C::LearningRateOptimization {
                alpha: b.alpha,
                td_error_abs: b.td_error_abs,
                td_sign_flips: b.td_sign_flips,
            },
            Situation::AdaptiveSpeed => C::AdaptiveSpeed { speed: b.speed, obstacle_density: b.obstacle_density },
        };
        Ok(Self {
            id: b.id,
            t_us: b.t_us,
            policy: policy(b.policy)?,
            state: b.state,
            distances_mm: b.distances_mm,
            goal_bearing_cdeg: b.goal_bearing_cdeg,
            last_action: action("last_action", b.last_action)?,
            q: b.q,
            episode: b.episode,
            context,
        })
    }
}

/// Why the fallback answered (in [`BusAdvice::fallback_reason`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum FallbackReason {
    /// The model answered (not a fallback).
    None = 0,
    /// The deadline had passed before the model could start.
    Expired = 1,
    /// The model could not finish before the deadline.
    Deadline = 2,
    /// No model is loaded (missing, corrupt, or `fallback_only`).
    NoModel = 3,
    /// The model's answer did not validate.
    Invalid = 4,
    /// llama.cpp returned an error.
    ModelError = 5,
    /// The model's margin was below the situation's calibrated `llm.min_margin`.
    Margin = 6,
    /// The provisional answer of anytime advice (source `rules`), given before
    /// the model runs.
    Anytime = 7,
}

impl FallbackReason {
    /// Stable name.
    pub fn name(self) -> &'static str {
        match self {
            FallbackReason::None => "none",
            FallbackReason::Expired => "expired",
            FallbackReason::Deadline => "deadline",
            FallbackReason::NoModel => "no_model",
            FallbackReason::Invalid => "invalid",
            FallbackReason::ModelError => "model_error",
            FallbackReason::Margin => "margin",
            FallbackReason::Anytime => "anytime",
        }
    }

    /// From its index (unknown → `ModelError`).
    pub fn from_u8(v: u8) -> FallbackReason {
        match v {
            0 => FallbackReason::None,
            1 => FallbackReason::Expired,
            2 => FallbackReason::Deadline,
            3 => FallbackReason::NoModel,
            4 => FallbackReason::Invalid,
            6 => FallbackReason::Margin,
            7 => FallbackReason::Anytime,
            _ => FallbackReason::ModelError,
        }
    }
}

/// Longest answer text carried by [`BusAdvice`].
pub const MAX_ANSWER: usize = 192;

const HAS_EPSILON: u8 = 1;
const HAS_ALPHA: u8 = 2;
const HAS_SPEED: u8 = 4;

/// [`proto::Advice`] on the bus, plus what the evaluator and the RAG store need:
/// the answer text and how it was produced.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::Advice/v2")]
pub struct BusAdvice {
    /// Advice id.
    pub advice_id: u32,
    /// Trigger id.
    pub trigger_id: u32,
    /// Q adjustments.
    pub adjust: [BusQEntry; 4],
    /// ε (if `flags & 1`).
    pub epsilon: f32,
    /// α (if `flags & 2`).
    pub alpha: f32,
    /// Speed (if `flags & 4`).
    pub speed: f32,
    /// Time spent in the model, µs (0 for a fallback that never ran it).
    pub model_us: u32,
    /// Time from the request's arrival at the worker to this advice, µs: its
    /// wait in the queue plus `model_us`.
    pub queue_us: u32,
    /// The model's log-probability margin of its choice over the next
    /// candidate (candidate scoring); NaN when not scored.
    pub margin: f32,
    /// TTL, ms.
    pub ttl_ms: u16,
    /// Used length of `answer`.
    pub answer_len: u16,
    /// Correction round.
    pub round: u8,
    /// [`AdviceSource`] index.
    pub source: u8,
    /// Used length of `actions`.
    pub n_actions: u8,
    /// Used length of `adjust`.
    pub n_adjust: u8,
    /// Action indices.
    pub actions: [u8; 4],
    /// Optional-value bits.
    pub flags: u8,
    /// [`Situation`] index of the trigger.
    pub situation: u8,
    /// [`FallbackReason`] index.
    pub fallback_reason: u8,
    /// Padding.
    pub _pad: u8,
    /// The answer text (UTF-8, truncated to [`MAX_ANSWER`]).
    pub answer: [u8; MAX_ANSWER],
}

impl Default for BusAdvice {
    fn default() -> Self {
        Self {
            advice_id: 0,
            trigger_id: 0,
            adjust: [BusQEntry::default(); 4],
            epsilon: 0.0,
            alpha: 0.0,
            speed: 0.0,
            model_us: 0,
            queue_us: 0,
            margin: f32::NAN,
            ttl_ms: 0,
            answer_len: 0,
            round: 0,
            source: 0,
            n_actions: 0,
            n_adjust: 0,
            actions: [0; 4],
            flags: 0,
            situation: 0,
            fallback_reason: 0,
            _pad: 0,
            answer: [0; MAX_ANSWER],
        }
    }
}

impl BusAdvice {
    /// Builds one from a protocol advice and its answer text.
    pub fn new(a: &proto::Advice, situation: Situation, answer: &str, reason: FallbackReason) -> Self {
        let mut b = BusAdvice {
            advice_id: a.advice_id,
            trigger_id: a.trigger_id,
            ttl_ms: a.ttl_ms,
            round: a.round,
            source: a.source as u8,
            n_actions: a.actions.len() as u8,
            n_adjust: a.q_adjust.len() as u8,
            situation: situation as u8,
            fallback_reason: reason as u8,
            ..BusAdvice::default()
        };
        for (i, x) in a.actions.iter().enumerate() {
            b.actions[i] = *x as u8;
        }
        for (i, q) in a.q_adjust.iter().enumerate() {
            b.adjust[i] = BusQEntry { value: q.delta, state: q.state, action: q.action as u8, _pad: [0; 2] };
        }
        if let Some(e) = a.epsilon {
            b.flags |= HAS_EPSILON;
            b.epsilon = e;
        }
        if let Some(x) = a.alpha {
            b.flags |= HAS_ALPHA;
            b.alpha = x;
        }
        if let Some(s) = a.speed {
            b.flags |= HAS_SPEED;
            b.speed = s;
        }
        b.set_answer(answer);
        b
    }

    /// Stores `text`, truncated at a character boundary to [`MAX_ANSWER`] bytes.
    pub fn set_answer(&mut self, text: &str) {
        let mut n = text.len().min(MAX_ANSWER);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        self.answer = [0; MAX_ANSWER];
        self.answer[..n].copy_from_slice(&text.as_bytes()[..n]);
        self.answer_len = n as u16;
    }

    /// The answer text.
    pub fn answer(&self) -> &str {
        let n = usize::from(self.answer_len).min(MAX_ANSWER);
        std::str::from_utf8(&self.answer[..n]).unwrap_or("")
    }

    /// Why the fallback answered, if it did.
    pub fn fallback_reason(&self) -> FallbackReason {
        FallbackReason::from_u8(self.fallback_reason)
    }

    /// The advice as a protocol message.
    pub fn to_protocol(&self) -> Result<proto::Advice, PayloadError> {
        let n = usize::from(self.n_actions).min(4);
        let actions = self.actions[..n].iter().map(|a| action("actions", *a)).collect::<Result<_, _>>()?;
        let n = usize::from(self.n_adjust).min(4);
        let q_adjust = self.adjust[..n]
            .iter()
            .map(|q| Ok(proto::QAdjust { state: q.state, action: action("adjust", q.action)?, delta: q.value }))
            .collect::<Result<_, PayloadError>>()?;
        Ok(proto::Advice {
            advice_id: self.advice_id,
            trigger_id: self.trigger_id,
            round: self.round,
            source: source(self.source)?,
            actions,
            ttl_ms: self.ttl_ms,
            q_adjust,
            epsilon: (self.flags & HAS_EPSILON != 0).then_some(self.epsilon),
            alpha: (self.flags & HAS_ALPHA != 0).then_some(self.alpha),
            speed: (self.flags & HAS_SPEED != 0).then_some(self.speed),
        })
    }
}

/// [`proto::Outcome`] on the bus.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::Outcome/v1")]
pub struct BusOutcome {
    /// MCU time, µs.
    pub t_us: u64,
    /// Advice id.
    pub advice_id: u32,
    /// Trigger id.
    pub trigger_id: u32,
    /// Mean reward before.
    pub reward_before: f32,
    /// Mean reward after.
    pub reward_after: f32,
    /// Steps active.
    pub steps_active: u16,
    /// Refused by the shield (0/1).
    pub refused: u8,
    /// Padding.
    pub _pad: u8,
}

impl From<&proto::Outcome> for BusOutcome {
    fn from(o: &proto::Outcome) -> Self {
        Self {
            t_us: o.t_us,
            advice_id: o.advice_id,
            trigger_id: o.trigger_id,
            reward_before: o.reward_before,
            reward_after: o.reward_after,
            steps_active: o.steps_active,
            refused: u8::from(o.refused),
            _pad: 0,
        }
    }
}

impl From<&BusOutcome> for proto::Outcome {
    fn from(b: &BusOutcome) -> Self {
        Self {
            advice_id: b.advice_id,
            trigger_id: b.trigger_id,
            reward_before: b.reward_before,
            reward_after: b.reward_after,
            refused: b.refused != 0,
            steps_active: b.steps_active,
            t_us: b.t_us,
        }
    }
}

/// [`proto::Horizon`] on the bus.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::Horizon/v1")]
pub struct BusHorizon {
    /// Trigger id.
    pub trigger_id: u32,
    /// Last advice applied for it (0: none).
    pub advice_id: u32,
    /// Sum of step rewards over the horizon.
    pub reward: f32,
    /// Measured length, ms.
    pub elapsed_ms: u16,
    /// Smallest reading, mm.
    pub min_distance_mm: u16,
    /// Smallest reading at the end, mm.
    pub final_distance_mm: u16,
    /// Steps with a near miss.
    pub near_miss_steps: u16,
    /// Progress toward the goal, mm.
    pub progress_mm: i16,
    /// [`proto::Situation`] index.
    pub situation: u8,
    /// [`proto::HorizonEnd`] index.
    pub end: u8,
}

impl From<&proto::Horizon> for BusHorizon {
    fn from(h: &proto::Horizon) -> Self {
        Self {
            trigger_id: h.trigger_id,
            advice_id: h.advice_id,
            reward: h.reward,
            elapsed_ms: h.elapsed_ms,
            min_distance_mm: h.min_distance_mm,
            final_distance_mm: h.final_distance_mm,
            near_miss_steps: h.near_miss_steps,
            progress_mm: h.progress_mm,
            situation: h.situation as u8,
            end: h.end as u8,
        }
    }
}

impl TryFrom<&BusHorizon> for proto::Horizon {
    type Error = PayloadError;
    fn try_from(b: &BusHorizon) -> Result<Self, PayloadError> {
        let end = match b.end {
            0 => proto::HorizonEnd::Elapsed,
            1 => proto::HorizonEnd::Goal,
            2 => proto::HorizonEnd::Collision,
            3 => proto::HorizonEnd::Timeout,
            v => return Err(PayloadError::BadEnum { field: "end", value: v }),
        };
        Ok(Self {
            trigger_id: b.trigger_id,
            advice_id: b.advice_id,
            situation: Situation::from_index(usize::from(b.situation))
                .ok_or(PayloadError::BadEnum { field: "situation", value: b.situation })?,
            elapsed_ms: b.elapsed_ms,
            end,
            min_distance_mm: b.min_distance_mm,
            final_distance_mm: b.final_distance_mm,
            near_miss_steps: b.near_miss_steps,
            progress_mm: b.progress_mm,
            reward: b.reward,
        })
    }
}

/// The MCU's Hello (`kind` 0) or Heartbeat (`kind` 1).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::McuStatus/v1")]
pub struct BusMcuStatus {
    /// Uptime, ms.
    pub uptime_ms: u64,
    /// Boot id (Hello only).
    pub boot_id: u32,
    /// Counters (Heartbeat only), in [`proto::McuCounters`] field order.
    pub counters: [u32; 8],
    /// 0 Hello, 1 Heartbeat.
    pub kind: u8,
    /// Firmware major, minor, patch.
    pub firmware: [u8; 3],
    /// Policy index (Hello only).
    pub policy: u8,
    /// Padding.
    pub _pad: [u8; 3],
}

impl BusMcuStatus {
    /// From a Hello.
    pub fn hello(h: &proto::Hello) -> Self {
        Self {
            uptime_ms: h.uptime_ms,
            boot_id: h.boot_id,
            kind: 0,
            firmware: [h.firmware.major, h.firmware.minor, h.firmware.patch],
            policy: h.policy as u8,
            ..Self::default()
        }
    }

    /// From a Heartbeat.
    pub fn heartbeat(h: &proto::Heartbeat) -> Self {
        let c = &h.counters;
        Self {
            uptime_ms: h.uptime_ms,
            kind: 1,
            firmware: [h.firmware.major, h.firmware.minor, h.firmware.patch],
            counters: [
                c.rx_frames,
                c.rx_errors,
                c.advice_applied,
                c.advice_refused,
                c.advice_ignored,
                c.telemetry_skipped,
                c.sensor_faults,
                c.safe_stop_steps,
            ],
            ..Self::default()
        }
    }
}

impl TryFrom<&BusMcuStatus> for proto::Message {
    type Error = PayloadError;

    /// The Hello or Heartbeat the status came from.
    fn try_from(s: &BusMcuStatus) -> Result<Self, PayloadError> {
        let firmware = proto::FirmwareVersion { major: s.firmware[0], minor: s.firmware[1], patch: s.firmware[2] };
        match s.kind {
            0 => Ok(proto::Message::Hello(proto::Hello {
                firmware,
                boot_id: s.boot_id,
                policy: policy(s.policy)?,
                uptime_ms: s.uptime_ms,
            })),
            1 => {
                let [
                    rx_frames,
                    rx_errors,
                    advice_applied,
                    advice_refused,
                    advice_ignored,
                    telemetry_skipped,
                    sensor_faults,
                    safe_stop_steps,
                ] = s.counters;
                let counters = proto::McuCounters {
                    rx_frames,
                    rx_errors,
                    advice_applied,
                    advice_refused,
                    advice_ignored,
                    telemetry_skipped,
                    sensor_faults,
                    safe_stop_steps,
                };
                Ok(proto::Message::Heartbeat(proto::Heartbeat { firmware, uptime_ms: s.uptime_ms, counters }))
            }
            v => Err(PayloadError::BadEnum { field: "kind", value: v }),
        }
    }
}

/// Longest prompt request slice (prompt text + grammar), bytes. The prompts of
/// `hybridnav-advice` with three retrieved examples stay under 2 KiB.
pub const MAX_PROMPT_BYTES: usize = 8192;

/// The user header of a prompt request; the payload slice is the prompt text
/// (`prompt_len` bytes, the first `prefix_len` of which are the fixed prefix),
/// then the answer's prefill (`prefill_len` bytes: the fixed opening of the
/// answer, given to the model), then the GBNF grammar of the rest of the answer
/// (`grammar_len` bytes).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::PromptHeader/v2")]
pub struct PromptHeader {
    /// Sequence and timestamps.
    pub stamp: Stamp,
    /// Answer by this time (ns since the Unix epoch), or the fallback answers.
    pub deadline_ns: u64,
    /// The trigger being answered.
    pub trigger: BusTrigger,
    /// Bytes of the fixed prefix.
    pub prefix_len: u32,
    /// Bytes of the prompt.
    pub prompt_len: u32,
    /// Bytes of the answer prefill.
    pub prefill_len: u32,
    /// Bytes of the grammar.
    pub grammar_len: u32,
    /// Correction round (0: first answer).
    pub round: u8,
    /// Priority: the situation index (0 = HighRiskAvoidance, most urgent).
    pub priority: u8,
    /// Padding.
    pub _pad: [u8; 6],
}

/// A correction request: the advice that did not work and its outcome.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::CorrectionRequest/v1")]
pub struct BusCorrection {
    /// The trigger.
    pub trigger: BusTrigger,
    /// The advice that did not raise the reward.
    pub advice: BusAdvice,
    /// Its outcome.
    pub outcome: BusOutcome,
    /// The round the correction will be (1 for the first correction).
    pub round: u8,
    /// Padding.
    pub _pad: [u8; 7],
}

/// A named counter in a [`BusHeartbeat`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::Counter/v1")]
pub struct BusCounter {
    /// Value.
    pub value: u64,
    /// Name, ASCII, zero-padded.
    pub name: [u8; 24],
}

impl BusCounter {
    /// The name.
    pub fn name(&self) -> &str {
        let n = self.name.iter().position(|b| *b == 0).unwrap_or(self.name.len());
        std::str::from_utf8(&self.name[..n]).unwrap_or("?")
    }
}

/// Most counters one heartbeat carries (the busiest service has 21; a
/// service with more fails its debug builds in `Health::beat`).
pub const MAX_COUNTERS: usize = 32;

/// A service's health, published every `bus.heartbeat_ms`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::Heartbeat/v3")]
pub struct BusHeartbeat {
    /// Milliseconds since the service started.
    pub uptime_ms: u64,
    /// Counters.
    pub counters: [BusCounter; MAX_COUNTERS],
    /// Process id.
    pub pid: u32,
    /// Used length of `counters`.
    pub n_counters: u8,
    /// 0 ok, 1 degraded (see the service's docs), 2 stopping.
    pub state: u8,
    /// Padding.
    pub _pad: [u8; 2],
    /// Service name, ASCII, zero-padded.
    pub service: [u8; 32],
}

impl BusHeartbeat {
    /// A heartbeat of `service` with `counters` (names truncated to 24 bytes,
    /// at most [`MAX_COUNTERS`]).
    pub fn new(service: &str, uptime_ms: u64, state: u8, counters: &[(&str, u64)]) -> Self {
        let mut h = BusHeartbeat { uptime_ms, pid: std::process::id(), state, ..Self::default() };
        let n = service.len().min(32);
        h.service[..n].copy_from_slice(&service.as_bytes()[..n]);
        for (c, (name, value)) in h.counters.iter_mut().zip(counters) {
            let k = name.len().min(24);
            c.name[..k].copy_from_slice(&name.as_bytes()[..k]);
            c.value = *value;
        }
        h.n_counters = counters.len().min(MAX_COUNTERS) as u8;
        h
    }

    /// The service name.
    pub fn service(&self) -> &str {
        let n = self.service.iter().position(|b| *b == 0).unwrap_or(self.service.len());
        std::str::from_utf8(&self.service[..n]).unwrap_or("?")
    }

    /// The counters in use.
    pub fn counters(&self) -> &[BusCounter] {
        &self.counters[..usize::from(self.n_counters).min(MAX_COUNTERS)]
    }
}

/// The running view of LLM dependence, published by feedback-evaluator.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::Dependence/v1")]
pub struct BusDependence {
    /// Advice followed.
    pub advice: u64,
    /// Of which effective.
    pub effective: u64,
    /// Of which answered by the model (llm + correction).
    pub llm: u64,
    /// Of which answered by the fallback.
    pub fallback: u64,
    /// Correction requests sent.
    pub corrections: u64,
    /// Advice given up on (no outcome in time).
    pub timed_out: u64,
    /// Share of telemetry samples with an advice active, over the window.
    pub advice_share: f32,
    /// Triggers per minute, over the window.
    pub triggers_per_min: f32,
    /// Effective / measured, since start.
    pub effectiveness: f32,
    /// The window, s.
    pub window_s: f32,
}

/// Most moving obstacles a [`BusSimPose`] carries.
pub const MAX_SIM_MOVERS: usize = 8;

/// The simulated robot, for the live view (published by `loadgen sim` at
/// 10 Hz while it runs the services; nothing on a real robot publishes it).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("hybridnav::SimPose/v1")]
pub struct BusSimPose {
    /// Simulated time of the pose, ns since the Unix epoch (as the captures
    /// write it).
    pub t_ns: u64,
    /// Position, m, and heading, rad, in the map.
    pub pose: [f64; 3],
    /// The three readings as the sensors gave them, mm (front, front-left,
    /// front-right; 0 for a faulty one).
    pub ranges_mm: [u16; 3],
    /// Moving obstacles in use.
    pub n_movers: u8,
    /// Padding.
    pub _pad: [u8; 1],
    /// Angle of each side beam from the front one, rad.
    pub side_rad: f32,
    /// Moving obstacles: x, y (m) and heading of travel (rad).
    pub movers: [[f32; 3]; MAX_SIM_MOVERS],
}

impl BusSimPose {
    /// The readings in metres (front, front-left, front-right).
    pub fn ranges_m(&self) -> [f64; 3] {
        self.ranges_mm.map(|mm| f64::from(mm) / 1000.0)
    }

    /// The moving obstacles in use: x, y, heading of travel.
    pub fn movers(&self) -> Vec<(f64, f64, f64)> {
        self.movers[..usize::from(self.n_movers).min(MAX_SIM_MOVERS)]
            .iter()
            .map(|m| (f64::from(m[0]), f64::from(m[1]), f64::from(m[2])))
            .collect()
    }
}
