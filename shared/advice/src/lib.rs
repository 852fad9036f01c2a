//! # hybridnav-advice — the language between the robot and the model
//!
//! Owns what is said to the language model and what may come back:
//!
//! * [`prompt`]: the prompt of each situation (paper §6: seven for Q-learning,
//!   four for DQN, plus their correction prompts), split into a fixed prefix
//!   (reusable KV cache) and a short variable tail;
//! * [`grammar`]: the GBNF grammar that constrains each answer, built per
//!   request so that it cannot name an action the shield would refuse;
//! * [`answer`]: parsing and validating an answer into an [`Answer`], and
//!   turning it into a protocol [`hybridnav_protocol::Advice`];
//! * [`facts`]: the predicates the rules decide on, stated in the prompt and
//!   enforced by the grammar;
//! * [`fallback`]: the rule-based advisor that answers when the model cannot;
//! * [`candidates`]: every answer a trigger admits, for scoring them (the
//!   simulator's oracle, the model's logit choice).
//!
//! Both `prompt-builder` and `llm-worker` use it, so prompt, grammar and parser
//! cannot drift apart.

pub mod answer;
pub mod candidates;
pub mod facts;
pub mod fallback;
pub mod grammar;
pub mod prompt;

pub use answer::{Answer, AnswerError, Change, parse, to_advice};
pub use candidates::candidates;
pub use fallback::{Rules, fallback, fallback_with};
pub use grammar::{Grammar, grammar, is_complete};
pub use prompt::{
    Example, Prompt, SYSTEM_PROMPT, correction_prompt, correction_prompt_with, prefixes, prompt, prompt_with,
};

use hybridnav_firmware::advice::shield_allows;
use hybridnav_firmware::config::BandThresholds;
use hybridnav_firmware::discretise::{Band, Sector, State};
use hybridnav_protocol::{Action, Trigger};

/// Whether an advice for `situation` whose horizon label is `good` gets a
/// correction prompt. Only a condemned advice does, and only where advice is
/// still meaningful after its horizon (a few seconds): the Q-table and
/// parameter situations. An action answered seconds ago concerns a situation
/// that is gone; its label teaches retrieval instead.
pub fn wants_correction(situation: hybridnav_protocol::Situation, good: bool) -> bool {
    use hybridnav_protocol::Situation::*;
    !good && matches!(situation, QTableEnhancement | AdaptiveExploration | LearningRateOptimization | AdaptiveSpeed)
}

/// The bands of a trigger's readings with the firmware's default thresholds.
pub fn bands(t: &Trigger) -> [Band; 3] {
    let th = BandThresholds::default();
    t.distances_mm.map(|d| Band::of(d, &th))
}

/// Actions the shield would let the robot drive now: never toward a Close reading.
/// Stop is always allowed.
pub fn allowed_actions(t: &Trigger) -> Vec<Action> {
    let b = bands(t);
    Action::ALL.into_iter().filter(|a| shield_allows(*a, b)).collect()
}

/// "front medium, left far, right close" (left/right are the front-left and
/// front-right beams). Bands, not millimetres: every digit is a token the model
/// must read, and the bands are what the robot's own state uses.
pub fn readings_words(d: [u16; 3]) -> String {
    let th = BandThresholds::default();
    let names = ["front", "left", "right"];
    names.iter().zip(d).map(|(n, v)| format!("{n} {}", Band::of(v, &th).name())).collect::<Vec<_>>().join(", ")
}

/// "front close, left far, right medium, goal ahead" for a state id.
pub fn state_words(id: u8) -> String {
    match State::from_id(id) {
        Some(s) => format!(
            "front {}, left {}, right {}, goal {}",
            s.front.name(),
            s.left.name(),
            s.right.name(),
            s.sector.name()
        ),
        None => format!("unknown state {id}"),
    }
}

/// The goal bearing in degrees, if known.
pub fn bearing_deg(t: &Trigger) -> Option<f32> {
    (t.goal_bearing_cdeg != i16::MIN).then(|| f32::from(t.goal_bearing_cdeg) / 100.0)
}

/// The goal's direction as the firmware's sector: "ahead" (within 15°),
/// "left"/"right" (15–60°), "hard-left"/"hard-right" (beyond 60°), or "unknown".
pub fn goal_words(t: &Trigger) -> &'static str {
    match bearing_deg(t) {
        None => "unknown",
        Some(d) => Sector::of(Some(d.to_radians())).name(),
    }
}

/// Representative triggers of every situation, for token counts, benchmarks and
/// tests.
pub mod samples {
    use heapless::Vec as HVec;
    use hybridnav_protocol::*;

    /// A trigger of the given readings and context.
    pub fn trigger(d: [u16; 3], policy: Policy, context: TriggerContext) -> Trigger {
        Trigger {
            id: 7,
            t_us: 0,
            policy,
            state: 0,
            distances_mm: d,
            goal_bearing_cdeg: 3500,
            last_action: Action::Forward,
            q: [0.1, 0.0, -0.2, -0.5],
            episode: 3,
            context,
        }
    }

    /// A plain telemetry sample (free road ahead, driving forward); `seq` is
    /// also its step and its time in 50 ms units.
    pub fn telemetry(seq: u32) -> Telemetry {
        Telemetry {
            seq,
            t_us: u64::from(seq) * 50_000,
            distances_mm: [500, 600, 700],
            state: 40,
            action: Action::Forward,
            reward: 0.1,
            q: [0.0; 4],
            epsilon: 0.1,
            alpha: 0.1,
            speed: 1.0,
            episode: 0,
            step: seq,
            flags: 0,
        }
    }

    /// One trigger of every situation the policy uses: front 60 mm (close),
    /// front-left 900 mm, front-right 300 mm, goal 35° to the left.
    pub fn all(policy: Policy) -> Vec<Trigger> {
        let acts = |a: &[Action]| HVec::from_slice(a).unwrap();
        let ctxs = vec![
            TriggerContext::HighRiskAvoidance { critical_mask: 1, threshold_mm: 80 },
            TriggerContext::DeadlockResolution {
                recent_states: HVec::from_slice(&[40, 40, 41, 40]).unwrap(),
                recent_actions: acts(&[Action::Left, Action::Right, Action::Left, Action::Right]),
                progress_mm: 3,
            },
            TriggerContext::NavigationOptimization {
                recent_actions: acts(&[Action::Forward, Action::Left]),
                margin: 0.0,
            },
            TriggerContext::QTableEnhancement {
                low_q: HVec::from_slice(&[
                    QEntry { state: 12, action: Action::Forward, q: -1.2 },
                    QEntry { state: 40, action: Action::Left, q: -0.7 },
                ])
                .unwrap(),
            },
            TriggerContext::AdaptiveExploration {
                epsilon: 0.3,
                recent_rewards: HVec::from_slice(&[-0.05, -0.04, -0.04]).unwrap(),
            },
            TriggerContext::LearningRateOptimization { alpha: 0.1, td_error_abs: 0.8, td_sign_flips: 0.7 },
            TriggerContext::AdaptiveSpeed { speed: 1.0, obstacle_density: 0.7 },
        ];
        ctxs.into_iter()
            .map(|c| trigger([60, 900, 300], policy, c))
            .filter(|t| policy == Policy::QLearning || t.situation().applies_to_dqn())
            .collect()
    }

    /// `t` with what its prompt shows moved as a robot's would between two
    /// triggers of one situation: the readings and every number of the context
    /// scaled by 0.7–1.3 (`next` gives uniform values in [0, 1)), shares and
    /// rates kept in range. Benchmarks vary their requests with it: the model
    /// reuses a tail's start that repeats, so a repeated prompt would be
    /// answered from the KV cache, as no robot's is.
    pub fn varied(t: &Trigger, mut next: impl FnMut() -> f32) -> Trigger {
        let mut v = t.clone();
        let mut k = || 0.7 + 0.6 * next();
        v.distances_mm = t.distances_mm.map(|d| (f32::from(d) * k()) as u16);
        match &mut v.context {
            TriggerContext::HighRiskAvoidance { .. } => {}
            TriggerContext::DeadlockResolution { progress_mm, .. } => {
                *progress_mm = (f32::from(*progress_mm) * k()) as i16
            }
            TriggerContext::NavigationOptimization { margin, .. } => *margin = (*margin + 0.05) * k(),
            TriggerContext::QTableEnhancement { low_q } => low_q.iter_mut().for_each(|e| e.q *= k()),
            TriggerContext::AdaptiveExploration { epsilon, recent_rewards } => {
                *epsilon = (*epsilon * k()).min(1.0);
                recent_rewards.iter_mut().for_each(|r| *r *= k());
            }
            TriggerContext::LearningRateOptimization { alpha, td_error_abs, td_sign_flips } => {
                *alpha = (*alpha * k()).min(1.0);
                *td_error_abs *= k();
                *td_sign_flips = (*td_sign_flips * k()).min(1.0);
            }
            TriggerContext::AdaptiveSpeed { speed, obstacle_density } => {
                *speed = (*speed * k()).clamp(0.2, 1.0);
                *obstacle_density = (*obstacle_density * k()).min(1.0);
            }
        }
        v
    }
}

#[cfg(test)]
pub(crate) use samples as testing;
