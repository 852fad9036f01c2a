//! The rule-based fallback advisor: answers when the model misses its
//! deadline, fails to load, errors, or produces an invalid answer. It never
//! fails and never drives toward a Close reading.
//!
//! | situation | rule |
//! |---|---|
//! | HighRiskAvoidance | turn toward the more open of front-left/front-right (ties: toward the goal); stop if both sides are close |
//! | DeadlockResolution | turn twice toward the more open side (the other side if that one is close), then forward — or a third turn when the front is close; stop if both sides are close (`llm.rules_deadlock_steps` = 1: the first turn alone; default 3, the whole sequence). With `llm.rules_deadlock_escape = "goal-turn-forward-forward"`: one turn toward the goal's side (the other side if that one is close), then forward twice; three turns when the front is close; as the default if both sides are close |
//! | NavigationOptimization | forward when the front is Far and the goal within ±45°; else turn toward the goal if that side is not close; else toward the more open side |
//! | QTableEnhancement | each listed entry: raise if its action is safe in its state, lower if it drives toward a close reading |
//! | AdaptiveExploration | increase when the recent mean rewards are flat (spread < 0.02) and negative, else decrease |
//! | LearningRateOptimization | decrease when TD errors flip sign in more than half the updates, else increase |
//! | AdaptiveSpeed | 0.5 above density 0.6, 1.0 below 0.3, else 0.7 (`hybridnav_config::DEFAULT_RULES_SPEED`; `llm.rules_speed` changes them) |

use crate::allowed_actions;
use crate::answer::{Answer, Change, Q_STEP};
use crate::facts::{Density, Facts, RewardTrend, facts};
use hybridnav_config::DeadlockEscape;
use hybridnav_protocol::{Action, QAdjust, Trigger, TriggerContext};

fn safe_turn(t: &Trigger, preferred: Action) -> Action {
    let allowed = allowed_actions(t);
    let other = if preferred == Action::Left { Action::Right } else { Action::Left };
    [preferred, other].into_iter().find(|a| allowed.contains(a)).unwrap_or(Action::Stop)
}

/// The settings of the rule-based advisor (`llm.rules_speed`,
/// `llm.rules_deadlock_steps`, `llm.rules_deadlock_escape`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rules {
    /// AdaptiveSpeed's answers at high, medium and low obstacle density.
    pub speeds: [f32; 3],
    /// How a deadlock is answered: 1 is the single turn toward the more open
    /// side, anything else the whole turn, turn, forward sequence (the
    /// config allows 1 or 3: a two-step answer is not among the
    /// [`crate::candidates`] that the oracle and the model choose from).
    pub deadlock_steps: u8,
    /// Which escape a deadlock is answered with.
    pub deadlock_escape: DeadlockEscape,
}

impl Default for Rules {
    fn default() -> Self {
        Rules {
            speeds: hybridnav_config::DEFAULT_RULES_SPEED,
            deadlock_steps: hybridnav_config::DEFAULT_RULES_DEADLOCK_STEPS,
            deadlock_escape: DeadlockEscape::default(),
        }
    }
}

impl From<&hybridnav_config::LlmConfig> for Rules {
    fn from(c: &hybridnav_config::LlmConfig) -> Self {
        Rules {
            speeds: c.rules_speed,
            deadlock_steps: c.rules_deadlock_steps,
            deadlock_escape: c.rules_deadlock_escape,
        }
    }
}

/// The rules' deadlock escape (see the module docs): every action allowed by
/// the shield now, so that the sequence is among the [`crate::candidates`].
fn deadlock_escape(t: &Trigger, f: &Facts, allowed: &[Action], rules: &Rules) -> Vec<Action> {
    let forward_ok = allowed.contains(&Action::Forward);
    // The goal escape's turn, unless both sides are close (then as the default).
    let goal_turn = (rules.deadlock_escape == DeadlockEscape::GoalTurnForwardForward)
        .then(|| safe_turn(t, f.goal_side))
        .filter(|a| *a != Action::Stop);
    let seq = match goal_turn {
        Some(turn) if forward_ok => vec![turn, Action::Forward, Action::Forward],
        Some(turn) => vec![turn, turn, turn],
        None => {
            let turn = safe_turn(t, f.more_open);
            vec![turn, turn, if forward_ok { Action::Forward } else { turn }]
        }
    };
    if rules.deadlock_steps <= 1 { seq[..1].to_vec() } else { seq }
}

/// The fallback answer to `t`, decided on its [`crate::facts`], with the
/// default [`Rules`].
pub fn fallback(t: &Trigger) -> Answer {
    fallback_with(t, &Rules::default())
}

/// The fallback answer to `t` with the settings `rules`.
pub fn fallback_with(t: &Trigger, rules: &Rules) -> Answer {
    let f = facts(t);
    let allowed = allowed_actions(t);
    let speeds = rules.speeds;
    match &t.context {
        TriggerContext::HighRiskAvoidance { .. } => Answer::Action(safe_turn(t, f.more_open)),
        TriggerContext::DeadlockResolution { .. } => Answer::Actions(deadlock_escape(t, &f, &allowed, rules)),
        TriggerContext::NavigationOptimization { .. } => {
            if f.clear_toward_goal && allowed.contains(&Action::Forward) {
                Answer::Action(Action::Forward)
            } else if allowed.contains(&f.goal_side) {
                Answer::Action(f.goal_side)
            } else {
                Answer::Action(safe_turn(t, f.more_open))
            }
        }
        TriggerContext::QTableEnhancement { low_q } => Answer::Adjust(
            low_q
                .iter()
                .zip(&f.unsafe_entries)
                .map(|(e, bad)| QAdjust {
                    state: e.state,
                    action: e.action,
                    delta: if *bad { -Q_STEP } else { Q_STEP },
                })
                .collect(),
        ),
        TriggerContext::AdaptiveExploration { .. } => {
            Answer::Exploration(if f.rewards == Some(RewardTrend::FlatNegative) {
                Change::Increase
            } else {
                Change::Decrease
            })
        }
        TriggerContext::LearningRateOptimization { .. } => {
            Answer::LearningRate(if f.td_oscillating == Some(true) { Change::Decrease } else { Change::Increase })
        }
        TriggerContext::AdaptiveSpeed { .. } => Answer::Speed(match f.density {
            Some(Density::High) => speeds[0],
            Some(Density::Low) => speeds[2],
            Some(Density::Medium) | None => speeds[1],
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{all, trigger};
    use hybridnav_protocol::{Policy, Situation};

    #[test]
    fn high_risk_turns_toward_the_open_side_and_never_into_a_close_one() {
        let ctx = || TriggerContext::HighRiskAvoidance { critical_mask: 1, threshold_mm: 80 };
        assert_eq!(fallback(&trigger([60, 900, 300], Policy::QLearning, ctx())), Answer::Action(Action::Left));
        assert_eq!(fallback(&trigger([60, 300, 900], Policy::QLearning, ctx())), Answer::Action(Action::Right));
        assert_eq!(fallback(&trigger([60, 100, 150], Policy::QLearning, ctx())), Answer::Action(Action::Stop));
    }

    #[test]
    fn deadlock_steps_choose_the_single_turn_or_the_whole_sequence() {
        let mut t =
            all(Policy::QLearning).into_iter().find(|t| t.situation() == Situation::DeadlockResolution).unwrap();
        // left more open, front medium: turn left, turn left, forward.
        t.distances_mm = [300, 900, 300];
        let with = |n| fallback_with(&t, &Rules { deadlock_steps: n, ..Rules::default() });
        assert_eq!(fallback(&t), Answer::Actions(vec![Action::Left, Action::Left, Action::Forward]));
        assert_eq!(with(3), fallback(&t));
        assert_eq!(with(1), Answer::Actions(vec![Action::Left]));
        assert!(crate::candidates(&t).contains(&with(1)));
    }

    #[test]
    fn the_goal_escape_turns_once_toward_the_goal_then_drives_forward() {
        let mut t =
            all(Policy::QLearning).into_iter().find(|t| t.situation() == Situation::DeadlockResolution).unwrap();
        let goal = Rules { deadlock_escape: DeadlockEscape::GoalTurnForwardForward, ..Rules::default() };
        use Action::{Forward as F, Left as L, Right as R, Stop as S};
        // Left more open, goal to the right (negative bearing): the default
        // turns left twice, the goal escape turns right once.
        t.distances_mm = [300, 900, 300];
        t.goal_bearing_cdeg = -6000;
        assert_eq!(fallback(&t), Answer::Actions(vec![L, L, F]));
        assert_eq!(fallback_with(&t, &goal), Answer::Actions(vec![R, F, F]));
        assert_eq!(fallback_with(&t, &Rules { deadlock_steps: 1, ..goal }), Answer::Actions(vec![R]));
        // The goal's side close: the other side.
        t.distances_mm = [300, 900, 60];
        assert_eq!(fallback_with(&t, &goal), Answer::Actions(vec![L, F, F]));
        // The front close: turns only.
        t.distances_mm = [60, 900, 300];
        assert_eq!(fallback_with(&t, &goal), Answer::Actions(vec![R, R, R]));
        // Both sides close: as the default.
        t.distances_mm = [300, 60, 60];
        assert_eq!(fallback_with(&t, &goal), fallback(&t));
        assert_eq!(fallback(&t), Answer::Actions(vec![S, S, F]));
    }

    /// Every band combination of the three readings, each situation, both policies.
    fn every_banded_trigger() -> Vec<Trigger> {
        let mm = [60u16, 300, 900];
        let mut out = Vec::new();
        for p in [Policy::QLearning, Policy::Dqn] {
            for t in all(p) {
                for f in mm {
                    for l in mm {
                        for r in mm {
                            let mut t = t.clone();
                            t.distances_mm = [f, l, r];
                            out.push(t);
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn the_fallback_never_proposes_an_action_the_shield_would_refuse() {
        let goal = Rules { deadlock_escape: DeadlockEscape::GoalTurnForwardForward, ..Rules::default() };
        for (t, a) in every_banded_trigger()
            .into_iter()
            .flat_map(|t| [(t.clone(), fallback(&t)), (t.clone(), fallback_with(&t, &goal))])
        {
            let allowed = crate::allowed_actions(&t);
            let actions = match &a {
                Answer::Action(x) => vec![*x],
                Answer::Actions(v) => v.clone(),
                _ => continue,
            };
            assert!(actions.iter().all(|x| allowed.contains(x)), "{:?} at {:?}: {a:?}", t.situation(), t.distances_mm);
        }
    }

    #[test]
    fn every_deadlock_escape_is_a_valid_candidate() {
        for t in every_banded_trigger().into_iter().filter(|t| t.situation() == Situation::DeadlockResolution) {
            for escape in [DeadlockEscape::OpenTurnTurnForward, DeadlockEscape::GoalTurnForwardForward] {
                for deadlock_steps in [1, 3] {
                    let a = fallback_with(&t, &Rules { deadlock_escape: escape, deadlock_steps, ..Rules::default() });
                    assert!(crate::candidates(&t).contains(&a), "{escape:?} at {:?}: {a:?}", t.distances_mm);
                    assert_eq!(crate::parse(&t, &a.text()), Ok(a), "{escape:?} at {:?}", t.distances_mm);
                }
            }
        }
    }

    #[test]
    fn every_fallback_answer_is_valid_for_its_trigger() {
        for p in [Policy::QLearning, Policy::Dqn] {
            for t in all(p) {
                let a = fallback(&t);
                assert_eq!(crate::parse(&t, &a.text()), Ok(a), "{:?}", t.situation());
            }
        }
    }

    #[test]
    fn parameters_follow_the_documented_rules() {
        let ts = all(Policy::QLearning);
        let of = |s: Situation| ts.iter().find(|t| t.situation() == s).unwrap();
        assert_eq!(fallback(of(Situation::AdaptiveExploration)), Answer::Exploration(Change::Increase));
        assert_eq!(fallback(of(Situation::LearningRateOptimization)), Answer::LearningRate(Change::Decrease));
        assert_eq!(fallback(of(Situation::AdaptiveSpeed)), Answer::Speed(0.5));
        let slow = Rules { speeds: [0.3, 0.4, 0.9], ..Rules::default() };
        assert_eq!(fallback_with(of(Situation::AdaptiveSpeed), &slow), Answer::Speed(0.3));
        match fallback(of(Situation::QTableEnhancement)) {
            // state 12 = front medium / left medium / right close: forward is safe;
            // state 40 = all medium: left is safe.
            Answer::Adjust(v) => assert_eq!(v.iter().map(|q| q.delta).collect::<Vec<_>>(), vec![0.5, 0.5]),
            other => panic!("{other:?}"),
        }
    }
}
