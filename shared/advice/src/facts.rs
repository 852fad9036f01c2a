//! The predicates the rule-based advisor decides on, computed once per trigger
//! so that the rules ([`crate::fallback`]), the prompt (which states them to the
//! model) and the grammar (which refuses the directions they rule out) can
//! never disagree.
//!
//! | fact | from | used by |
//! |---|---|---|
//! | the more open side and by how much | front-left vs front-right reading (ties: toward the goal, then left) | HighRisk, Deadlock, Navigation rules; prompts |
//! | front far with the goal within ±45° | front band, goal bearing | Navigation rule; prompt |
//! | the goal's side | goal bearing (unknown: left) | Navigation rule |
//! | reward trend | the trigger's window means: flat (spread < 0.02) or not, last mean's sign | Exploration rule, grammar; prompt |
//! | TD pattern | sign flips > 50 % = oscillating | LearningRate rule, grammar; prompt |
//! | obstacle density level | low < 0.3 ≤ medium ≤ 0.6 < high | Speed rule, grammar; prompt |
//! | unsafe Q entries | an entry's action drives toward a close reading in its state | QTable rule, grammar; prompt |

use crate::answer::Change;
use crate::{allowed_actions, bearing_deg};
use hybridnav_firmware::advice::shield_allows;
use hybridnav_firmware::config::BandThresholds;
use hybridnav_firmware::discretise::State;
use hybridnav_protocol::{Action, Trigger, TriggerContext};
use std::fmt::Write;

/// How the recent mean rewards move.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RewardTrend {
    /// Spread below 0.02 and the last mean at or above 0.
    FlatPositive,
    /// Spread below 0.02 and the last mean below 0.
    FlatNegative,
    /// The last mean is above the first.
    Rising,
    /// Otherwise.
    Falling,
}

/// The obstacle density level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Density {
    /// Below 0.3.
    Low,
    /// 0.3 to 0.6.
    Medium,
    /// Above 0.6.
    High,
}

impl Density {
    /// The speeds (tenths of the top speed) that fit this density: the grammar's
    /// limit, around the rules' own choice (1.0 / 0.7 / 0.5).
    pub fn speed_tenths(self) -> std::ops::RangeInclusive<u8> {
        match self {
            Density::Low => 6..=10,
            Density::Medium => 4..=8,
            Density::High => 2..=6,
        }
    }
}

/// The facts of one trigger (only the ones its situation needs are `Some`).
#[derive(Debug, Clone, PartialEq)]
pub struct Facts {
    /// The side with more room (Left or Right).
    pub more_open: Action,
    /// By how many mm the front-left and front-right readings differ.
    pub open_by_mm: u16,
    /// The front reads far and the goal is within ±45°.
    pub clear_toward_goal: bool,
    /// The side the goal is on (Left when unknown or straight ahead).
    pub goal_side: Action,
    /// The reward trend (AdaptiveExploration).
    pub rewards: Option<RewardTrend>,
    /// TD errors flip sign in more than half the updates (LearningRateOptimization).
    pub td_oscillating: Option<bool>,
    /// The obstacle density level (AdaptiveSpeed).
    pub density: Option<Density>,
    /// Per listed Q entry: its action drives toward a close reading (QTableEnhancement).
    pub unsafe_entries: Vec<bool>,
}

/// The facts of `t`.
pub fn facts(t: &Trigger) -> Facts {
    let [front, l, r] = t.distances_mm;
    let bearing = bearing_deg(t);
    let goal_right = bearing.is_some_and(|b| b < 0.0);
    let more_open = if r > l || (r == l && goal_right) { Action::Right } else { Action::Left };
    let far = BandThresholds::default().far_mm;
    let mut f = Facts {
        more_open,
        open_by_mm: l.abs_diff(r),
        clear_toward_goal: front > far && bearing.unwrap_or(0.0).abs() <= 45.0,
        goal_side: if goal_right { Action::Right } else { Action::Left },
        rewards: None,
        td_oscillating: None,
        density: None,
        unsafe_entries: Vec::new(),
    };
    match &t.context {
        TriggerContext::AdaptiveExploration { recent_rewards, .. } => {
            let (lo, hi) =
                recent_rewards.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), r| (lo.min(*r), hi.max(*r)));
            let flat = recent_rewards.len() >= 2 && hi - lo < 0.02;
            let last = recent_rewards.last().copied().unwrap_or(0.0);
            let first = recent_rewards.first().copied().unwrap_or(0.0);
            f.rewards = Some(match (flat, last < 0.0) {
                (true, false) => RewardTrend::FlatPositive,
                (true, true) => RewardTrend::FlatNegative,
                (false, _) if last > first => RewardTrend::Rising,
                (false, _) => RewardTrend::Falling,
            });
        }
        TriggerContext::LearningRateOptimization { td_sign_flips, .. } => f.td_oscillating = Some(*td_sign_flips > 0.5),
        TriggerContext::AdaptiveSpeed { obstacle_density, .. } => {
            f.density = Some(if *obstacle_density > 0.6 {
                Density::High
            } else if *obstacle_density < 0.3 {
                Density::Low
            } else {
                Density::Medium
            })
        }
        TriggerContext::QTableEnhancement { low_q } => {
            f.unsafe_entries = low_q
                .iter()
                .map(|e| !State::from_id(e.state).is_some_and(|s| shield_allows(e.action, s.bands())))
                .collect()
        }
        _ => {}
    }
    f
}

/// The facts a situation's prompt states, one line each ("Facts:" block, or
/// empty when the situation has none to state).
pub fn fact_lines(t: &Trigger) -> String {
    let f = facts(t);
    let mut s = String::new();
    let side = f.more_open.name();
    match &t.context {
        TriggerContext::HighRiskAvoidance { .. } | TriggerContext::DeadlockResolution { .. } => {
            let _ = writeln!(s, "more open side: {side}, by {} mm", f.open_by_mm);
            let _ = writeln!(s, "allowed now: {}", action_names(&allowed_actions(t)));
        }
        TriggerContext::NavigationOptimization { .. } => {
            let _ = writeln!(s, "more open side: {side}, by {} mm", f.open_by_mm);
            let _ = writeln!(s, "front clear toward the goal: {}", if f.clear_toward_goal { "yes" } else { "no" });
            let _ = writeln!(s, "allowed now: {}", action_names(&allowed_actions(t)));
        }
        TriggerContext::QTableEnhancement { .. } => {
            let bad: Vec<String> =
                f.unsafe_entries.iter().enumerate().filter(|(_, u)| **u).map(|(i, _)| (i + 1).to_string()).collect();
            if bad.is_empty() {
                s.push_str("no entry drives toward a close reading\n");
            } else {
                let _ = writeln!(s, "entries driving toward a close reading (lower them): {}", bad.join(", "));
            }
        }
        TriggerContext::AdaptiveExploration { .. } => {
            let trend = match f.rewards {
                Some(RewardTrend::FlatPositive) => "flat and positive",
                Some(RewardTrend::FlatNegative) => "flat and negative",
                Some(RewardTrend::Rising) => "rising",
                Some(RewardTrend::Falling) | None => "falling",
            };
            let _ = writeln!(s, "rewards: {trend}");
        }
        TriggerContext::LearningRateOptimization { .. } => {
            let p = if f.td_oscillating == Some(true) { "oscillating" } else { "not oscillating" };
            let _ = writeln!(s, "TD errors: {p}");
        }
        TriggerContext::AdaptiveSpeed { .. } => {
            let d = match f.density {
                Some(Density::High) => "high",
                Some(Density::Low) => "low",
                Some(Density::Medium) | None => "medium",
            };
            let _ = writeln!(s, "density: {d}");
        }
    }
    s
}

/// The parameter directions the facts leave open (AdaptiveExploration,
/// LearningRateOptimization): the rules' choice and `keep`, plus the opposite
/// direction only where no fact rules it out.
///
/// | situation | fact | allowed |
/// |---|---|---|
/// | AdaptiveExploration | rewards flat and positive | decrease, keep |
/// | AdaptiveExploration | rewards flat and negative | increase, keep |
/// | AdaptiveExploration | rising or falling | increase, decrease, keep |
/// | LearningRateOptimization | oscillating | decrease, keep |
/// | LearningRateOptimization | not oscillating | increase, keep |
pub fn changes_allowed(t: &Trigger) -> Vec<Change> {
    let f = facts(t);
    match (&t.context, f.rewards, f.td_oscillating) {
        (TriggerContext::AdaptiveExploration { .. }, Some(RewardTrend::FlatPositive), _) => {
            vec![Change::Decrease, Change::Keep]
        }
        (TriggerContext::AdaptiveExploration { .. }, Some(RewardTrend::FlatNegative), _) => {
            vec![Change::Increase, Change::Keep]
        }
        (TriggerContext::LearningRateOptimization { .. }, _, Some(true)) => vec![Change::Decrease, Change::Keep],
        (TriggerContext::LearningRateOptimization { .. }, _, Some(false)) => vec![Change::Increase, Change::Keep],
        _ => vec![Change::Increase, Change::Decrease, Change::Keep],
    }
}

/// The speeds, in tenths of the top speed, that the density allows
/// (AdaptiveSpeed; 2..=10 for other situations).
pub fn speeds_allowed(t: &Trigger) -> std::ops::RangeInclusive<u8> {
    facts(t).density.map_or(2..=10, Density::speed_tenths)
}

fn action_names(a: &[Action]) -> String {
    a.iter().map(|x| x.name()).collect::<Vec<_>>().join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{all, trigger};
    use heapless::Vec as HVec;
    use hybridnav_protocol::{Policy, Situation};

    #[test]
    fn facts_are_the_rules_predicates() {
        let ts = all(Policy::QLearning);
        let of = |s: Situation| ts.iter().find(|t| t.situation() == s).unwrap();
        let f = facts(of(Situation::HighRiskAvoidance));
        assert_eq!(
            (f.more_open, f.open_by_mm, f.clear_toward_goal, f.goal_side),
            (Action::Left, 600, false, Action::Left)
        );
        assert_eq!(facts(of(Situation::AdaptiveExploration)).rewards, Some(RewardTrend::FlatNegative));
        assert_eq!(facts(of(Situation::LearningRateOptimization)).td_oscillating, Some(true));
        assert_eq!(facts(of(Situation::AdaptiveSpeed)).density, Some(Density::High));
        assert_eq!(facts(of(Situation::QTableEnhancement)).unsafe_entries, vec![false, false]);
        let t = trigger(
            [900, 300, 300],
            Policy::QLearning,
            TriggerContext::AdaptiveExploration {
                epsilon: 0.2,
                recent_rewards: HVec::from_slice(&[0.1, 0.11]).unwrap(),
            },
        );
        assert_eq!(facts(&t).rewards, Some(RewardTrend::FlatPositive));
        assert!(fact_lines(&t).contains("rewards: flat and positive"));
    }
}
