//! Applying the Pi's advice safely: validation, the safety shield, and the
//! bookkeeping that measures an advice's effect.
//!
//! * An advice is accepted only for a trigger this boot sent within
//!   `max_age_ms`; anything else is ignored and counted (`advice_ignored`).
//! * Non-finite numbers, out-of-range state ids or an empty advice make it
//!   invalid (ignored and counted). Q deltas are clamped to ±`max_q_delta`,
//!   ε/α/speed to their ranges, the TTL to `max_ttl_ms`.
//! * Actions are driven in order, each for `ttl / n` of the TTL, through the
//!   **shield**: Forward is refused while the front reads Close, Left while the
//!   front-left reads Close, Right while the front-right reads Close (each would
//!   drive toward that reading); Stop is always allowed. A refusal cancels the
//!   advice and is reported in its [`hybridnav_protocol::Outcome`].
//! * The outcome compares the mean agent-step reward over `before_window` agent
//!   steps before the advice with the mean over its active time plus `tail_ms`.

use crate::config::AdviceConfig;
use crate::discretise::{Band, N_STATES};
use heapless::Vec;
use hybridnav_protocol::{Action, Advice, MAX_ADVICE_ACTIONS, QAdjust};

/// Why an advice was not applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rejection {
    /// A number is NaN/infinite, a state id out of range, or it asks nothing.
    Invalid,
}

/// Whether the shield lets `action` be driven with these bands (front, left, right).
pub fn shield_allows(action: Action, bands: [Band; 3]) -> bool {
    match action {
        Action::Forward => bands[0] != Band::Close,
        Action::Left => bands[1] != Band::Close,
        Action::Right => bands[2] != Band::Close,
        Action::Stop => true,
    }
}

/// An advice that passed validation, with values clamped.
#[derive(Clone, Debug, PartialEq)]
pub struct ValidAdvice {
    /// Advice id.
    pub advice_id: u32,
    /// Trigger id.
    pub trigger_id: u32,
    /// Actions to drive.
    pub actions: Vec<Action, MAX_ADVICE_ACTIONS>,
    /// Clamped TTL.
    pub ttl_ms: u16,
    /// Clamped Q adjustments.
    pub q_adjust: Vec<QAdjust, 4>,
    /// Clamped ε.
    pub epsilon: Option<f32>,
    /// Clamped α.
    pub alpha: Option<f32>,
    /// Clamped speed.
    pub speed: Option<f32>,
}

impl ValidAdvice {
    /// Whether `other` asks the same (actions, TTL, Q adjustments, ε, α, speed),
    /// whatever its ids: a final advice that confirms a provisional one.
    pub fn same_content(&self, other: &ValidAdvice) -> bool {
        self.actions == other.actions
            && self.ttl_ms == other.ttl_ms
            && self.q_adjust == other.q_adjust
            && self.epsilon == other.epsilon
            && self.alpha == other.alpha
            && self.speed == other.speed
    }
}

fn clamp_opt(v: Option<f32>, (lo, hi): (f32, f32)) -> Result<Option<f32>, Rejection> {
    match v {
        None => Ok(None),
        Some(x) if !x.is_finite() => Err(Rejection::Invalid),
        Some(x) => Ok(Some(x.clamp(lo, hi))),
    }
}

/// Validates and clamps an advice (trigger bookkeeping is the caller's).
pub fn validate(a: &Advice, cfg: &AdviceConfig) -> Result<ValidAdvice, Rejection> {
    let mut q_adjust = Vec::new();
    for q in &a.q_adjust {
        if q.state as usize >= N_STATES || !q.delta.is_finite() {
            return Err(Rejection::Invalid);
        }
        let delta = q.delta.clamp(-cfg.max_q_delta, cfg.max_q_delta);
        let _ = q_adjust.push(QAdjust { delta, ..*q });
    }
    let epsilon = clamp_opt(a.epsilon, cfg.epsilon_range)?;
    let alpha = clamp_opt(a.alpha, cfg.alpha_range)?;
    let speed = clamp_opt(a.speed, cfg.speed_range)?;
    if a.actions.is_empty() && q_adjust.is_empty() && epsilon.is_none() && alpha.is_none() && speed.is_none() {
        return Err(Rejection::Invalid);
    }
    let ttl_ms = if a.ttl_ms == 0 { cfg.default_ttl_ms } else { a.ttl_ms.min(cfg.max_ttl_ms) };
    Ok(ValidAdvice {
        advice_id: a.advice_id,
        trigger_id: a.trigger_id,
        actions: a.actions.clone(),
        ttl_ms,
        q_adjust,
        epsilon,
        alpha,
        speed,
    })
}

/// Where an applied advice stands at a given step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Its actions (if any) are being driven; parameter advice is being evaluated.
    Active,
    /// Expired; its reward is still being measured.
    Tail,
    /// Measured; its outcome is due.
    Done,
}

/// An applied advice being followed until its outcome is sent.
#[derive(Clone, Debug, PartialEq)]
pub struct ActiveAdvice {
    /// Advice id (a confirming final advice takes over the provisional one's).
    pub advice_id: u32,
    /// Trigger id.
    pub trigger_id: u32,
    actions: Vec<Action, MAX_ADVICE_ACTIONS>,
    started_step: u64,
    /// Steps each action is held; u32, so that the Cortex-M4 divides by it in
    /// hardware (a u64 division is a library call).
    hold_steps: u32,
    active_steps: u64,
    tail_steps: u64,
    /// Mean agent reward before it was applied.
    pub reward_before: f32,
    reward_sum: f32,
    reward_n: u16,
}

impl ActiveAdvice {
    /// Starts following `v` at step `now_step` (100 Hz steps, 10 ms each).
    pub fn start(v: &ValidAdvice, now_step: u64, tail_ms: u16, reward_before: f32) -> Self {
        // 32-bit arithmetic (hardware division on the Cortex-M4); a u16 TTL in
        // 10 ms steps and at most a few actions fit with room to spare.
        let ttl_steps = (u32::from(v.ttl_ms)).div_ceil(10).max(1);
        let n = v.actions.len().max(1) as u32;
        let hold_steps = ttl_steps.div_ceil(n);
        Self {
            advice_id: v.advice_id,
            trigger_id: v.trigger_id,
            actions: v.actions.clone(),
            started_step: now_step,
            hold_steps,
            active_steps: u64::from(hold_steps) * u64::from(n),
            tail_steps: u64::from(u32::from(tail_ms).div_ceil(10)),
            reward_before,
            reward_sum: 0.0,
            reward_n: 0,
        }
    }

    /// The advised action at `step`, if the advice drives one then.
    pub fn action_at(&self, step: u64) -> Option<Action> {
        let k = step.checked_sub(self.started_step)?;
        if k >= self.active_steps {
            return None;
        }
        // k < active_steps = hold_steps × actions, a u16 TTL in 10 ms steps: it fits u32.
        self.actions.get((k as u32 / self.hold_steps) as usize).copied()
    }

    /// The phase at `step`.
    pub fn phase(&self, step: u64) -> Phase {
        let k = step.saturating_sub(self.started_step);
        if k < self.active_steps {
            Phase::Active
        } else if k < self.active_steps + self.tail_steps {
            Phase::Tail
        } else {
            Phase::Done
        }
    }

    /// 100 Hz steps it has been active by `step` (capped at its TTL).
    pub fn steps_active(&self, step: u64) -> u16 {
        step.saturating_sub(self.started_step).min(self.active_steps).min(u64::from(u16::MAX)) as u16
    }

    /// Attributes one agent step's reward to it.
    pub fn add_reward(&mut self, r: f32) {
        self.reward_sum += r;
        self.reward_n = self.reward_n.saturating_add(1);
    }

    /// Mean attributed reward; `reward_before` when nothing was attributed (no
    /// evidence either way, so not "effective").
    pub fn reward_after(&self) -> f32 {
        if self.reward_n == 0 { self.reward_before } else { self.reward_sum / f32::from(self.reward_n) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use heapless::Vec as HVec;
    use hybridnav_protocol::AdviceSource;

    fn advice(actions: &[Action], ttl_ms: u16) -> Advice {
        Advice {
            advice_id: 1,
            trigger_id: 2,
            round: 0,
            source: AdviceSource::Llm,
            actions: HVec::from_slice(actions).unwrap(),
            ttl_ms,
            ..Advice::default()
        }
    }

    #[test]
    fn the_shield_refuses_driving_toward_a_close_reading() {
        use Band::*;
        assert!(!shield_allows(Action::Forward, [Close, Far, Far]));
        assert!(shield_allows(Action::Forward, [Medium, Close, Close]));
        assert!(!shield_allows(Action::Left, [Far, Close, Far]));
        assert!(shield_allows(Action::Left, [Close, Far, Close]));
        assert!(!shield_allows(Action::Right, [Far, Far, Close]));
        assert!(shield_allows(Action::Stop, [Close, Close, Close]));
    }

    #[test]
    fn validation_clamps_and_rejects() {
        let cfg = AdviceConfig::default();
        let mut a = advice(&[], 0);
        assert_eq!(validate(&a, &cfg), Err(Rejection::Invalid), "asks nothing");
        a.epsilon = Some(5.0);
        a.speed = Some(0.0);
        let v = validate(&a, &cfg).unwrap();
        assert_eq!((v.epsilon, v.speed, v.ttl_ms), (Some(1.0), Some(0.2), 1000));
        a.alpha = Some(f32::NAN);
        assert_eq!(validate(&a, &cfg), Err(Rejection::Invalid));
        let mut a = advice(&[Action::Left], 60_000);
        a.q_adjust.push(QAdjust { state: 3, action: Action::Left, delta: -7.0 }).unwrap();
        let v = validate(&a, &cfg).unwrap();
        assert_eq!(v.ttl_ms, 3000);
        assert_eq!(v.q_adjust[0].delta, -1.0);
        a.q_adjust[0].state = N_STATES as u8;
        assert_eq!(validate(&a, &cfg), Err(Rejection::Invalid));
    }

    #[test]
    fn a_sequence_holds_each_action_then_expires_through_its_tail() {
        let cfg = AdviceConfig::default();
        let v = validate(&advice(&[Action::Stop, Action::Left], 400), &cfg).unwrap();
        let a = ActiveAdvice::start(&v, 100, 300, 0.0);
        // 400 ms = 40 steps, 20 per action, from step 100.
        assert_eq!(a.action_at(99), None);
        assert_eq!(a.action_at(100), Some(Action::Stop));
        assert_eq!(a.action_at(119), Some(Action::Stop));
        assert_eq!(a.action_at(120), Some(Action::Left));
        assert_eq!(a.action_at(139), Some(Action::Left));
        assert_eq!(a.action_at(140), None, "TTL expired");
        assert_eq!(a.phase(139), Phase::Active);
        assert_eq!(a.phase(140), Phase::Tail);
        assert_eq!(a.phase(169), Phase::Tail);
        assert_eq!(a.phase(170), Phase::Done);
        assert_eq!(a.steps_active(1000), 40);
    }

    #[test]
    fn reward_after_is_the_mean_attributed_reward() {
        let cfg = AdviceConfig::default();
        let v = validate(&advice(&[Action::Forward], 100), &cfg).unwrap();
        let mut a = ActiveAdvice::start(&v, 0, 0, -0.5);
        assert_eq!(a.reward_after(), -0.5);
        a.add_reward(1.0);
        a.add_reward(0.0);
        assert_eq!(a.reward_after(), 0.5);
    }
}
