//! GBNF grammars (llama.cpp's grammar format) that constrain each answer.
//!
//! Every answer is a small JSON object whose opening is the same for every
//! request of a situation, e.g. `{"action":"`. That opening — the **prefill** —
//! is appended to the prompt after the assistant tag, so the model only
//! generates the value and the closing (one or two tokens for an action), and the
//! grammar ([`Grammar::rest`]) constrains exactly that remainder.
//!
//! Grammars are built per request and carry the rules' limits ([`crate::facts`]):
//! every action of an answer — a single action or each step of an escape
//! sequence — is one the shield allows at the trigger (never toward a Close
//! reading); a Q entry whose action drives toward a close reading may only be
//! lowered; ε and α may not move against the stated facts (e.g. no `increase`
//! of exploration on flat, positive rewards); the speed stays within the
//! density's range; a correction may not repeat the first action that failed.
//! Answers carry no whitespace.

use crate::allowed_actions;
use crate::facts::{changes_allowed, facts, speeds_allowed};
use hybridnav_protocol::{Action, Trigger, TriggerContext};

/// The constraint on one answer: `prefill` is given, `rest` is generated.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grammar {
    /// The fixed opening of the answer, appended to the prompt.
    pub prefill: String,
    /// GBNF for the rest of the answer (root rule `root`).
    pub rest: String,
}

fn alternatives(items: impl IntoIterator<Item = String>) -> String {
    items.into_iter().map(|s| format!("\"{s}\"")).collect::<Vec<_>>().join(" | ")
}

fn action_rule(actions: &[Action]) -> String {
    alternatives(actions.iter().map(|a| a.name().to_string()))
}

fn change_rule(t: &Trigger) -> String {
    alternatives(changes_allowed(t).into_iter().map(|c| c.name().to_string()))
}

/// The grammar for answering `t`. `exclude` removes one action from the
/// first (or only) action (the one a correction replaces); it never removes the
/// last allowed action.
pub fn grammar(t: &Trigger, exclude: Option<Action>) -> Grammar {
    let safe = allowed_actions(t);
    let mut first = safe.clone();
    if let Some(x) = exclude
        && first.len() > 1
    {
        first.retain(|a| *a != x);
    }
    let (prefill, rest) = match &t.context {
        TriggerContext::HighRiskAvoidance { .. } | TriggerContext::NavigationOptimization { .. } => {
            ("{\"action\":\"", format!("root ::= ({}) \"\\\"}}\"\n", action_rule(&first)))
        }
        TriggerContext::DeadlockResolution { .. } => (
            "{\"actions\":[\"",
            format!(
                "root ::= first (sep next (sep next)?)? \"\\\"]}}\"\n\
                 sep ::= \"\\\",\\\"\"\nfirst ::= {}\nnext ::= {}\n",
                action_rule(&first),
                action_rule(&safe)
            ),
        ),
        TriggerContext::QTableEnhancement { .. } => {
            // One word per listed entry, in order; an entry whose action drives
            // toward a close reading may only be lowered.
            let unsafe_entries = facts(t).unsafe_entries;
            let words: Vec<&str> = if unsafe_entries.is_empty() {
                vec!["w"]
            } else {
                unsafe_entries.iter().map(|u| if *u { "d" } else { "w" }).collect()
            };
            let lower_only = if words.contains(&"d") { "d ::= \"lower\"\n" } else { "" };
            (
                "{\"adjust\":[\"",
                format!(
                    "root ::= {} \"\\\"]}}\"\nw ::= \"raise\" | \"lower\"\n{lower_only}",
                    words.join(" \"\\\",\\\"\" ")
                ),
            )
        }
        TriggerContext::AdaptiveExploration { .. } => {
            ("{\"exploration\":\"", format!("root ::= ({}) \"\\\"}}\"\n", change_rule(t)))
        }
        TriggerContext::LearningRateOptimization { .. } => {
            ("{\"learning_rate\":\"", format!("root ::= ({}) \"\\\"}}\"\n", change_rule(t)))
        }
        TriggerContext::AdaptiveSpeed { .. } => {
            let speeds = speeds_allowed(t).map(|k| format!("{}.{}", k / 10, k % 10));
            ("{\"speed\":", format!("root ::= ({}) \"}}\"\n", alternatives(speeds)))
        }
    };
    Grammar { prefill: prefill.to_string(), rest }
}

/// Whether `text` (prefill + generated so far) is a complete JSON object, so
/// generation can stop without evaluating the final token.
pub fn is_complete(text: &str) -> bool {
    text.ends_with('}') && serde_json::from_str::<serde_json::Value>(text).is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::all;
    use hybridnav_protocol::{Policy, Situation};

    fn of(s: Situation) -> Trigger {
        all(Policy::QLearning).into_iter().find(|t| t.situation() == s).unwrap()
    }

    #[test]
    fn single_action_grammars_only_allow_safe_actions() {
        // Front reads 60 mm (close): no forward.
        let g = grammar(&of(Situation::HighRiskAvoidance), None);
        assert_eq!(g.prefill, "{\"action\":\"");
        assert_eq!(g.rest, "root ::= (\"left\" | \"right\" | \"stop\") \"\\\"}\"\n");
        let g = grammar(&of(Situation::HighRiskAvoidance), Some(Action::Left));
        assert_eq!(g.rest, "root ::= (\"right\" | \"stop\") \"\\\"}\"\n");
    }

    #[test]
    fn q_grammars_ask_one_word_per_listed_entry() {
        let g = grammar(&of(Situation::QTableEnhancement), None);
        assert_eq!(g.prefill, "{\"adjust\":[\"");
        assert_eq!(g.rest, "root ::= w \"\\\",\\\"\" w \"\\\"]}\"\nw ::= \"raise\" | \"lower\"\n");
    }

    #[test]
    fn grammars_carry_the_rules_limits() {
        use heapless::Vec as HVec;
        use hybridnav_protocol::{QEntry, TriggerContext};
        // Deadlock with the front close: no forward at any step.
        let g = grammar(&of(Situation::DeadlockResolution), None);
        assert!(g.rest.contains("next ::= \"left\" | \"right\" | \"stop\"\n"), "{}", g.rest);
        // Flat, negative rewards: exploration may not decrease.
        let g = grammar(&of(Situation::AdaptiveExploration), None);
        assert_eq!(g.rest, "root ::= (\"increase\" | \"keep\") \"\\\"}\"\n");
        // Oscillating TD errors: the learning rate may not increase.
        let g = grammar(&of(Situation::LearningRateOptimization), None);
        assert_eq!(g.rest, "root ::= (\"decrease\" | \"keep\") \"\\\"}\"\n");
        // High density: at most 0.6.
        let g = grammar(&of(Situation::AdaptiveSpeed), None);
        assert_eq!(g.rest, "root ::= (\"0.2\" | \"0.3\" | \"0.4\" | \"0.5\" | \"0.6\") \"}\"\n");
        // An entry that drives forward into a close front may only be lowered.
        let mut t = of(Situation::QTableEnhancement);
        // state 0 = front close, left close, right close, goal ahead.
        t.context = TriggerContext::QTableEnhancement {
            low_q: HVec::from_slice(&[
                QEntry { state: 0, action: Action::Forward, q: -1.0 },
                QEntry { state: 0, action: Action::Stop, q: -1.0 },
            ])
            .unwrap(),
        };
        let g = grammar(&t, None);
        assert_eq!(g.rest, "root ::= d \"\\\",\\\"\" w \"\\\"]}\"\nw ::= \"raise\" | \"lower\"\nd ::= \"lower\"\n");
    }

    #[test]
    fn every_fallback_answer_starts_with_the_prefill() {
        for p in [Policy::QLearning, Policy::Dqn] {
            for t in all(p) {
                let text = crate::fallback(&t).text();
                let g = grammar(&t, None);
                assert!(text.starts_with(&g.prefill), "{text} / {}", g.prefill);
                assert!(is_complete(&text));
                assert!(!is_complete(&g.prefill));
            }
        }
    }
}
