//! Parsing and validating an answer, and turning it into a protocol Advice.
//!
//! Validation, on top of the grammar (which a different model or a bug could
//! bypass), checks the same limits: the JSON has exactly the situation's key;
//! action names are known and every action is one the shield allows at the
//! trigger; a Q adjustment answer has exactly one `raise`/`lower` per listed
//! entry and never raises an entry that drives toward a close reading; ε and α
//! move only in a direction the facts allow; the speed lies in [0.2, 1.0] and
//! within the density's range. Anything else is an [`AnswerError`] and the
//! fallback answers instead.
//!
//! From answer to advice (TTL = how long actions are driven, or the evaluation
//! window of parameter advice):
//!
//! | answer | advice | TTL |
//! |---|---|---|
//! | `{"action":a}` (HighRisk) | actions [a] | 400 ms |
//! | `{"action":a}` (Navigation) | actions [a] | 500 ms |
//! | `{"actions":[..]}` | the sequence | 400 ms per action |
//! | `{"adjust":["raise","lower",..]}` | ±0.5 to each listed Q entry, in order | 3 s (evaluation) |
//! | `{"exploration":c}` | ε × 1.5 (+0.05) / × 0.5 / unchanged, lent for the TTL | 3 s |
//! | `{"learning_rate":c}` | α × 1.5 / × 0.5 / unchanged, lent for the TTL | 3 s |
//! | `{"speed":s}` | speed s, lent for the TTL | 3 s |
//!
//! An advised ε, α or speed holds for the TTL only; then the controller's own
//! value returns (the firmware's controller docs).

use crate::allowed_actions;
use crate::facts::{changes_allowed, facts, speeds_allowed};
use heapless::Vec as HVec;
use hybridnav_protocol::{
    Action, Advice, AdviceSource, MAX_ADVICE_ACTIONS, MAX_Q_ADJUST, QAdjust, Situation, Trigger, TriggerContext,
};
use serde::Deserialize;

/// A parameter change.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Change {
    /// Raise it.
    Increase,
    /// Lower it.
    Decrease,
    /// Leave it.
    Keep,
}

impl Change {
    /// The word in answers and grammars.
    pub fn name(self) -> &'static str {
        match self {
            Change::Increase => "increase",
            Change::Decrease => "decrease",
            Change::Keep => "keep",
        }
    }
}

/// A validated answer.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    /// One action (HighRiskAvoidance, NavigationOptimization).
    Action(Action),
    /// A sequence (DeadlockResolution).
    Actions(Vec<Action>),
    /// Q adjustments (QTableEnhancement): one per listed entry, ±[`Q_STEP`].
    Adjust(Vec<QAdjust>),
    /// ε change (AdaptiveExploration).
    Exploration(Change),
    /// α change (LearningRateOptimization).
    LearningRate(Change),
    /// A speed (AdaptiveSpeed).
    Speed(f32),
}

impl Answer {
    /// The canonical JSON text of the answer (what the grammar produces), so
    /// fallback answers can be stored and shown like model answers.
    pub fn text(&self) -> String {
        match self {
            Answer::Action(a) => format!("{{\"action\":\"{}\"}}", a.name()),
            Answer::Actions(v) => {
                let items: Vec<String> = v.iter().map(|a| format!("\"{}\"", a.name())).collect();
                format!("{{\"actions\":[{}]}}", items.join(","))
            }
            Answer::Adjust(v) => {
                let items: Vec<&str> =
                    v.iter().map(|q| if q.delta > 0.0 { "\"raise\"" } else { "\"lower\"" }).collect();
                format!("{{\"adjust\":[{}]}}", items.join(","))
            }
            Answer::Exploration(c) => format!("{{\"exploration\":\"{}\"}}", c.name()),
            Answer::LearningRate(c) => format!("{{\"learning_rate\":\"{}\"}}", c.name()),
            Answer::Speed(s) => format!("{{\"speed\":{s:.1}}}"),
        }
    }

    /// The single action of an action answer (what a correction should avoid).
    pub fn first_action(&self) -> Option<Action> {
        match self {
            Answer::Action(a) => Some(*a),
            Answer::Actions(v) => v.first().copied(),
            _ => None,
        }
    }
}

/// Why an answer was rejected.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AnswerError {
    /// Not the JSON shape of the situation.
    #[error("not a {situation} answer: {reason}")]
    Shape {
        /// The situation's name.
        situation: &'static str,
        /// serde's message.
        reason: String,
    },
    /// An unknown action name.
    #[error("unknown action {0:?}")]
    UnknownAction(String),
    /// The (first) action drives toward a close reading.
    #[error("action {0} drives toward a close reading")]
    Unsafe(&'static str),
    /// Too many or too few actions.
    #[error("{0} actions; 1 to 4 allowed")]
    SequenceLength(usize),
    /// A Q adjustment word other than `raise` or `lower`.
    #[error("adjustment {0:?} is not raise or lower")]
    Adjustment(String),
    /// A speed outside [0.2, 1.0], or outside the range the density allows.
    #[error("speed {0} outside the allowed range")]
    Speed(f32),
    /// A parameter direction the stated facts rule out.
    #[error("{0} goes against the stated facts")]
    AgainstFacts(&'static str),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActionJson {
    action: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActionsJson {
    actions: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AdjustJson {
    adjust: Vec<String>,
}

/// How long parameter advice (ε, α, speed) holds, and the evaluation window of
/// Q adjustments, ms: the firmware's `max_ttl_ms`.
pub const PARAM_TTL_MS: u16 = 3000;

/// How long a high-risk avoidance answer is driven, ms. The firmware's
/// default high-risk cooldown
/// ([`hybridnav_firmware::config::HIGH_RISK_COOLDOWN_MS`]) is this plus one
/// agent step, so that a danger that remains is asked about again soon after
/// an answer that came at once (the rules' provisional one) has run out, and
/// not before.
pub const HIGH_RISK_TTL_MS: u16 = 400;

/// The size of one `raise`/`lower` step on a Q-value.
pub const Q_STEP: f32 = 0.5;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ExplorationJson {
    exploration: Change,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LearningRateJson {
    learning_rate: Change,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SpeedJson {
    speed: f32,
}

fn json<T: for<'de> Deserialize<'de>>(s: Situation, text: &str) -> Result<T, AnswerError> {
    serde_json::from_str(text.trim()).map_err(|e| AnswerError::Shape { situation: s.name(), reason: e.to_string() })
}

fn action(name: &str) -> Result<Action, AnswerError> {
    Action::from_name(name).ok_or_else(|| AnswerError::UnknownAction(name.to_string()))
}

fn safe(t: &Trigger, a: Action) -> Result<Action, AnswerError> {
    if allowed_actions(t).contains(&a) { Ok(a) } else { Err(AnswerError::Unsafe(a.name())) }
}

fn with_facts(t: &Trigger, c: Change) -> Result<Change, AnswerError> {
    if changes_allowed(t).contains(&c) { Ok(c) } else { Err(AnswerError::AgainstFacts(c.name())) }
}

/// Parses and validates the model's answer to `t`.
pub fn parse(t: &Trigger, text: &str) -> Result<Answer, AnswerError> {
    let s = t.situation();
    match &t.context {
        TriggerContext::HighRiskAvoidance { .. } | TriggerContext::NavigationOptimization { .. } => {
            let j: ActionJson = json(s, text)?;
            Ok(Answer::Action(safe(t, action(&j.action)?)?))
        }
        TriggerContext::DeadlockResolution { .. } => {
            let j: ActionsJson = json(s, text)?;
            if j.actions.is_empty() || j.actions.len() > MAX_ADVICE_ACTIONS {
                return Err(AnswerError::SequenceLength(j.actions.len()));
            }
            let v = j.actions.iter().map(|n| action(n)).collect::<Result<Vec<_>, _>>()?;
            for a in &v {
                safe(t, *a)?;
            }
            Ok(Answer::Actions(v))
        }
        TriggerContext::QTableEnhancement { low_q } => {
            let j: AdjustJson = json(s, text)?;
            if j.adjust.len() != low_q.len() || j.adjust.len() > MAX_Q_ADJUST {
                return Err(AnswerError::SequenceLength(j.adjust.len()));
            }
            let mut v = Vec::new();
            let unsafe_entries = facts(t).unsafe_entries;
            for ((word, e), bad) in j.adjust.iter().zip(low_q).zip(unsafe_entries) {
                let delta = match word.as_str() {
                    "raise" if bad => return Err(AnswerError::Unsafe(e.action.name())),
                    "raise" => Q_STEP,
                    "lower" => -Q_STEP,
                    _ => return Err(AnswerError::Adjustment(word.clone())),
                };
                v.push(QAdjust { state: e.state, action: e.action, delta });
            }
            Ok(Answer::Adjust(v))
        }
        TriggerContext::AdaptiveExploration { .. } => {
            Ok(Answer::Exploration(with_facts(t, json::<ExplorationJson>(s, text)?.exploration)?))
        }
        TriggerContext::LearningRateOptimization { .. } => {
            Ok(Answer::LearningRate(with_facts(t, json::<LearningRateJson>(s, text)?.learning_rate)?))
        }
        TriggerContext::AdaptiveSpeed { .. } => {
            let v = json::<SpeedJson>(s, text)?.speed;
            let tenths = (v * 10.0).round();
            let allowed = speeds_allowed(t);
            if v.is_finite() && (0.2..=1.0).contains(&v) && allowed.contains(&(tenths as u8)) {
                Ok(Answer::Speed(v))
            } else {
                Err(AnswerError::Speed(v))
            }
        }
    }
}

/// The advice an answer gives. `advice_id`, `round` and `source` identify it.
pub fn to_advice(t: &Trigger, answer: &Answer, advice_id: u32, round: u8, source: AdviceSource) -> Advice {
    let mut a = Advice { advice_id, trigger_id: t.id, round, source, ttl_ms: PARAM_TTL_MS, ..Advice::default() };
    match answer {
        Answer::Action(x) => {
            let _ = a.actions.push(*x);
            a.ttl_ms = if t.situation() == Situation::HighRiskAvoidance { HIGH_RISK_TTL_MS } else { 500 };
        }
        Answer::Actions(v) => {
            a.actions = v.iter().copied().take(MAX_ADVICE_ACTIONS).collect::<HVec<_, MAX_ADVICE_ACTIONS>>();
            a.ttl_ms = 400 * a.actions.len() as u16;
        }
        Answer::Adjust(v) => a.q_adjust = v.iter().copied().take(MAX_Q_ADJUST).collect(),
        Answer::Exploration(c) => {
            if let TriggerContext::AdaptiveExploration { epsilon, .. } = t.context {
                a.epsilon = Some(match c {
                    Change::Increase => (epsilon * 1.5 + 0.05).min(1.0),
                    Change::Decrease => (epsilon * 0.5).max(0.01),
                    Change::Keep => epsilon,
                });
            }
        }
        Answer::LearningRate(c) => {
            if let TriggerContext::LearningRateOptimization { alpha, .. } = t.context {
                a.alpha = Some(match c {
                    Change::Increase => (alpha * 1.5).min(0.5),
                    Change::Decrease => (alpha * 0.5).max(0.01),
                    Change::Keep => alpha,
                });
            }
        }
        Answer::Speed(s) => a.speed = Some(*s),
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::all;
    use hybridnav_protocol::Policy;

    fn of(s: Situation) -> Trigger {
        all(Policy::QLearning).into_iter().find(|t| t.situation() == s).unwrap()
    }

    #[test]
    fn high_risk_asks_again_once_its_answer_has_run_out_and_not_before() {
        let d = hybridnav_firmware::config::DecisionConfig::default();
        let cooldown = d.cooldown_ms[Situation::HighRiskAvoidance.index()];
        let agent_step_ms = 10 * u32::from(hybridnav_firmware::config::LearningConfig::default().agent_period_steps);
        let ttl = u32::from(HIGH_RISK_TTL_MS);
        // Both count from the trigger when the answer is applied at once (the
        // rules' provisional answer, within a few ms).
        assert!(cooldown > ttl, "a new trigger would cut the answer being driven short ({cooldown} ≤ {ttl} ms)");
        assert!(
            cooldown <= ttl + agent_step_ms,
            "a danger that remains goes unasked-about for {} ms after the answer ran out",
            cooldown - ttl
        );
    }

    #[test]
    fn good_answers_parse_and_convert() {
        let t = of(Situation::HighRiskAvoidance);
        let a = parse(&t, r#"{"action":"left"}"#).unwrap();
        assert_eq!(a, Answer::Action(Action::Left));
        let adv = to_advice(&t, &a, 5, 0, AdviceSource::Llm);
        assert_eq!((adv.trigger_id, adv.actions.as_slice(), adv.ttl_ms), (7, &[Action::Left][..], 400));

        let t = of(Situation::DeadlockResolution);
        let a = parse(&t, r#"{"actions":["stop","left","left"]}"#).unwrap();
        assert_eq!(to_advice(&t, &a, 1, 0, AdviceSource::Llm).ttl_ms, 1200);
        // The front reads close: forward is refused at every step, not only the first.
        assert_eq!(parse(&t, r#"{"actions":["left","left","forward"]}"#), Err(AnswerError::Unsafe("forward")));

        let t = of(Situation::QTableEnhancement);
        let a = parse(&t, r#"{"adjust":["raise","lower"]}"#).unwrap();
        assert_eq!(a.text(), r#"{"adjust":["raise","lower"]}"#);
        let q = to_advice(&t, &a, 1, 0, AdviceSource::Llm).q_adjust;
        assert_eq!((q[0].state, q[0].action, q[0].delta), (12, Action::Forward, 0.5));
        assert_eq!((q[1].state, q[1].action, q[1].delta), (40, Action::Left, -0.5));

        let t = of(Situation::AdaptiveExploration);
        let a = parse(&t, r#"{"exploration":"increase"}"#).unwrap();
        let e = to_advice(&t, &a, 1, 0, AdviceSource::Llm).epsilon.unwrap();
        assert!((e - 0.5).abs() < 1e-6, "0.3 * 1.5 + 0.05 = {e}");
        // (to_advice itself does not check the facts: a decrease halves ε.)
        let a = Answer::Exploration(Change::Decrease);
        assert!((to_advice(&t, &a, 1, 0, AdviceSource::Llm).epsilon.unwrap() - 0.15).abs() < 1e-6);

        let t = of(Situation::LearningRateOptimization);
        let a = parse(&t, r#"{"learning_rate":"decrease"}"#).unwrap();
        assert!((to_advice(&t, &a, 1, 0, AdviceSource::Llm).alpha.unwrap() - 0.05).abs() < 1e-6);

        let t = of(Situation::AdaptiveSpeed);
        assert_eq!(parse(&t, r#"{"speed":0.5}"#).unwrap(), Answer::Speed(0.5));
    }

    #[test]
    fn bad_answers_are_rejected_with_a_reason() {
        let t = of(Situation::HighRiskAvoidance);
        assert_eq!(parse(&t, r#"{"action":"forward"}"#), Err(AnswerError::Unsafe("forward")), "front is close");
        assert_eq!(parse(&t, r#"{"action":"jump"}"#), Err(AnswerError::UnknownAction("jump".into())));
        assert!(matches!(parse(&t, "turn left"), Err(AnswerError::Shape { .. })));
        assert!(matches!(parse(&t, r#"{"action":"left","why":"x"}"#), Err(AnswerError::Shape { .. })));
        let t = of(Situation::DeadlockResolution);
        assert_eq!(parse(&t, r#"{"actions":[]}"#), Err(AnswerError::SequenceLength(0)));
        let t = of(Situation::QTableEnhancement);
        assert_eq!(parse(&t, r#"{"adjust":["raise"]}"#), Err(AnswerError::SequenceLength(1)), "one per entry");
        assert_eq!(parse(&t, r#"{"adjust":["raise","boost"]}"#), Err(AnswerError::Adjustment("boost".into())));
        let t = of(Situation::AdaptiveSpeed);
        assert_eq!(parse(&t, r#"{"speed":1.5}"#), Err(AnswerError::Speed(1.5)));
        assert_eq!(parse(&t, r#"{"speed":1.0}"#), Err(AnswerError::Speed(1.0)), "density 0.7 allows at most 0.6");
        let t = of(Situation::AdaptiveExploration);
        assert_eq!(
            parse(&t, r#"{"exploration":"decrease"}"#),
            Err(AnswerError::AgainstFacts("decrease")),
            "flat, negative rewards"
        );
    }

    #[test]
    fn canonical_text_parses_back() {
        for t in all(Policy::QLearning) {
            let a = crate::fallback(&t);
            assert_eq!(parse(&t, &a.text()), Ok(a.clone()), "{:?}", t.situation());
        }
    }
}
