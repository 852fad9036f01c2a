//! Every answer a trigger admits: the set the simulator's oracle rolls out and
//! the model's candidate scoring chooses from.
//!
//! | situation | candidates |
//! |---|---|
//! | HighRiskAvoidance, NavigationOptimization | each action the shield allows now |
//! | DeadlockResolution | for each allowed first action `a`: `[a]`; for each allowed turn `t`: `[t,t,forward]`, `[t,forward,forward]`, `[t,t,t]`; and `[stop,t,forward]` — later actions never toward a reading that is close now |
//! | QTableEnhancement | every raise/lower combination of the listed entries |
//! | AdaptiveExploration, LearningRateOptimization | increase, decrease, keep |
//! | AdaptiveSpeed | 0.2, 0.3, …, 1.0 |
//!
//! Candidates are limited by the shield only (never an action toward a
//! reading that is close now), not by the facts the grammar also enforces, so
//! that the oracle can tell whether those limits are right; the model's choice
//! takes the candidates that [`crate::parse`] accepts. The fallback's answer
//! is always among them.

use crate::allowed_actions;
use crate::answer::{Answer, Change, Q_STEP};
use hybridnav_protocol::{Action, QAdjust, Trigger, TriggerContext};

/// The escape sequences of a deadlock, each action allowed by the shield at
/// the trigger's readings.
fn escapes(allowed: &[Action]) -> Vec<Vec<Action>> {
    let ok = |seq: &[Action]| seq.iter().all(|a| allowed.contains(a));
    let mut out: Vec<Vec<Action>> = allowed.iter().map(|a| vec![*a]).collect();
    for t in [Action::Left, Action::Right] {
        for seq in [
            vec![t, t, Action::Forward],
            vec![t, Action::Forward, Action::Forward],
            vec![t, t, t],
            vec![Action::Stop, t, Action::Forward],
        ] {
            if ok(&seq) {
                out.push(seq);
            }
        }
    }
    out
}

/// Every answer `t` admits (see the module docs), in a fixed order.
pub fn candidates(t: &Trigger) -> Vec<Answer> {
    let allowed = allowed_actions(t);
    match &t.context {
        TriggerContext::HighRiskAvoidance { .. } | TriggerContext::NavigationOptimization { .. } => {
            allowed.into_iter().map(Answer::Action).collect()
        }
        TriggerContext::DeadlockResolution { .. } => {
            let mut out: Vec<Answer> = escapes(&allowed).into_iter().map(Answer::Actions).collect();
            // E.g. all three readings close: the rules' stop-stop-stop.
            let rules = crate::fallback(t);
            if !out.contains(&rules) {
                out.push(rules);
            }
            out
        }
        TriggerContext::QTableEnhancement { low_q } => {
            let n = low_q.len().min(hybridnav_protocol::MAX_Q_ADJUST);
            (0..1u32 << n)
                .map(|bits| {
                    Answer::Adjust(
                        low_q
                            .iter()
                            .take(n)
                            .enumerate()
                            .map(|(i, e)| QAdjust {
                                state: e.state,
                                action: e.action,
                                delta: if bits & (1 << i) != 0 { -Q_STEP } else { Q_STEP },
                            })
                            .collect(),
                    )
                })
                .collect()
        }
        TriggerContext::AdaptiveExploration { .. } => {
            [Change::Increase, Change::Decrease, Change::Keep].into_iter().map(Answer::Exploration).collect()
        }
        TriggerContext::LearningRateOptimization { .. } => {
            [Change::Increase, Change::Decrease, Change::Keep].into_iter().map(Answer::LearningRate).collect()
        }
        TriggerContext::AdaptiveSpeed { .. } => (2..=10).map(|k| Answer::Speed(k as f32 / 10.0)).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::all;
    use hybridnav_protocol::{Policy, Situation};

    #[test]
    fn every_candidate_parses_and_the_fallback_is_among_them() {
        for p in [Policy::QLearning, Policy::Dqn] {
            for t in all(p) {
                let c = candidates(&t);
                assert!(!c.is_empty(), "{:?}", t.situation());
                let allowed = crate::allowed_actions(&t);
                for a in &c {
                    match (a, crate::parse(&t, &a.text())) {
                        (_, Ok(p)) => assert_eq!(&p, a),
                        (Answer::Exploration(_) | Answer::LearningRate(_) | Answer::Speed(_), Err(_)) => {}
                        (other, Err(e)) => panic!("{:?}: {other:?} {e}", t.situation()),
                    }
                    let acts = match a {
                        Answer::Action(x) => vec![*x],
                        Answer::Actions(v) => v.clone(),
                        _ => vec![],
                    };
                    assert!(acts.iter().all(|x| allowed.contains(x)), "{a:?}");
                }
                assert!(c.contains(&crate::fallback(&t)), "{:?}: {:?}", t.situation(), crate::fallback(&t));
            }
        }
    }

    #[test]
    fn action_candidates_are_what_the_shield_allows() {
        // Front 60 mm (close): no forward anywhere, not even later in an escape.
        let ts = all(Policy::QLearning);
        let hr = ts.iter().find(|t| t.situation() == Situation::HighRiskAvoidance).unwrap();
        assert_eq!(
            candidates(hr),
            vec![Answer::Action(Action::Left), Answer::Action(Action::Right), Answer::Action(Action::Stop)]
        );
        let dl = ts.iter().find(|t| t.situation() == Situation::DeadlockResolution).unwrap();
        let c = candidates(dl);
        assert!(c.contains(&Answer::Actions(vec![Action::Left, Action::Left, Action::Left])));
        assert!(c.iter().all(|a| !matches!(a, Answer::Actions(v) if v.contains(&Action::Forward))), "{c:?}");
        // Everything close: only stopping is allowed, and the rules' stop-stop-stop is a candidate.
        let mut boxed = dl.clone();
        boxed.distances_mm = [60, 60, 60];
        assert!(candidates(&boxed).contains(&crate::fallback(&boxed)), "{:?}", candidates(&boxed));
        let q = ts.iter().find(|t| t.situation() == Situation::QTableEnhancement).unwrap();
        assert_eq!(candidates(q).len(), 4, "two entries: four combinations");
    }
}
