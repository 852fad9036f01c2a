//! The prompts of the seven situations (paper §6.1 for Q-learning, §6.2 for DQN)
//! and their correction prompts (paper §4, the feedback loop).
//!
//! A prompt is the user message of a chat; the model's chat template and the
//! [`SYSTEM_PROMPT`] are applied by the llm-worker. It is split into a fixed
//! `prefix` — the same bytes for every request of one (situation, policy,
//! correction) — whose KV cache the worker reuses, and a short variable `tail`
//! holding only the values that situation needs, plus retrieved examples.
//!
//! Variables per prompt (beyond the paper, every prompt that picks an action also
//! gets the goal bearing, since "move towards the goal" needs it):
//!
//! | situation | Q-learning | DQN |
//! |---|---|---|
//! | NavigationOptimization | readings, goal, last action | readings, goal, last actions |
//! | DeadlockResolution | recent states | recent states, recent actions |
//! | QTableEnhancement | the underperforming Q entries | — |
//! | AdaptiveExploration | ε, recent mean rewards | — |
//! | HighRiskAvoidance | readings (critical ones marked), goal | the same, plus the last decision |
//! | AdaptiveSpeed | speed, obstacle density | speed, obstacle density |
//! | LearningRateOptimization | α, TD-error magnitude and sign flips | — |
//!
//! After the variables, every tail states the facts the rule-based advisor
//! decides on ([`crate::facts`]): the more open side and by how much, the
//! actions the shield allows now, whether the front is clear toward the goal,
//! the reward trend, the TD pattern, the density level, the Q entries that
//! drive toward a close reading — so the model reads what the rules compute
//! instead of having to infer it from bands and numbers.

use crate::facts::fact_lines;
use crate::{goal_words, readings_words, state_words};
use hybridnav_firmware::discretise::State;
use hybridnav_protocol::{Outcome, Policy, Situation, Trigger, TriggerContext};
use std::fmt::Write;

/// The system message of every request.
pub const SYSTEM_PROMPT: &str = "You advise a small two-wheeled robot that avoids obstacles with three distance \
sensors: front, front-left and front-right. Close means 200 mm or less, far means more than 500 mm. Actions: \
forward, left (turn left while creeping forward), right (the same to the right), stop. Never drive toward a close \
reading. Answer with one JSON object only.";

/// A past situation shown as few-shot context.
#[derive(Debug, Clone, PartialEq)]
pub struct Example {
    /// One-line description.
    pub summary: String,
    /// The answer it got.
    pub answer: String,
    /// Whether that answer raised the reward (`None`: not measured).
    pub effective: Option<bool>,
}

/// A rendered prompt: the user message is `prefix + tail`.
#[derive(Debug, Clone, PartialEq)]
pub struct Prompt {
    /// Fixed per (situation, policy, correction).
    pub prefix: String,
    /// Variable part.
    pub tail: String,
}

impl Prompt {
    /// The whole user message.
    pub fn text(&self) -> String {
        format!("{}{}", self.prefix, self.tail)
    }
}

/// The fixed instruction of a situation.
pub fn instruction(s: Situation, p: Policy) -> &'static str {
    use Policy::*;
    use Situation::*;
    match (s, p) {
        (NavigationOptimization, QLearning) => {
            "Navigation optimization.\nGiven the sensor readings and the last action taken, what is the optimal \
             next action to avoid obstacles and move towards the goal?\nReply as {\"action\":\"...\"}.\n"
        }
        (NavigationOptimization, Dqn) => {
            "Navigation optimization.\nGiven the sensor readings and the robot's last actions, predict the best \
             next action to avoid obstacles and move towards the goal.\nReply as {\"action\":\"...\"}.\n"
        }
        (DeadlockResolution, QLearning) => {
            "Deadlock resolution.\nThe robot is stuck in a loop with the recent states below (each written as the \
             front/left/right readings, then where the goal is, then how many steps it lasted). Suggest an escape \
             strategy based on historical data and navigation patterns: a sequence of up to three actions.\nReply \
             as {\"actions\":[\"...\"]}.\n"
        }
        (DeadlockResolution, Dqn) => {
            "Deadlock resolution.\nThe robot is stuck in a loop with the recent states (each written as the \
             front/left/right readings, then where the goal is, then how many steps it lasted) and actions below. \
             Based on these patterns, suggest an escape strategy to break the loop and continue towards the goal: a \
             sequence of up to three actions.\nReply as {\"actions\":[\"...\"]}.\n"
        }
        (QTableEnhancement, _) => {
            "Q-table enhancement.\nThe Q-values below are underperforming. Suggest optimized reward adjustments: \
             for each listed entry, in order, raise or lower its value. Raise actions that lead away from close \
             readings and towards the goal; lower actions that drive toward close readings.\nReply as \
             {\"adjust\":[\"raise\",\"lower\"]} with one word per entry.\n"
        }
        (AdaptiveExploration, _) => {
            "Adaptive exploration.\nThe robot learns with an epsilon-greedy policy. Given the current exploration \
             rate and the recent mean rewards, should the robot increase or decrease exploration? Increase when the \
             reward has stalled at a low level; decrease when it is good and stable.\nReply as \
             {\"exploration\":\"increase\"}, {\"exploration\":\"decrease\"} or {\"exploration\":\"keep\"}.\n"
        }
        (HighRiskAvoidance, QLearning) => {
            "High-risk obstacle avoidance.\nThe robot has detected an object at a critically close range. \
             Recommend an immediate evasive action to avoid a collision.\nReply as {\"action\":\"...\"}.\n"
        }
        (HighRiskAvoidance, Dqn) => {
            "High-risk obstacle avoidance.\nA high-risk obstacle was detected. Given the readings and the last \
             decision, recommend an immediate evasive action.\nReply as {\"action\":\"...\"}.\n"
        }
        (AdaptiveSpeed, _) => {
            "Adaptive speed adjustment.\nGiven the current speed and the obstacle density, should the robot adjust \
             its speed? If so, suggest the optimal speed, from 0.2 to 1.0 of the maximum; slower among dense \
             obstacles. Obstacle density is the share of readings within 500 mm over the last second.\nReply as {\"speed\":S}.\n"
        }
        (LearningRateOptimization, _) => {
            "Learning rate optimization.\nGiven the current learning rate and how the temporal-difference errors \
             behave, should the robot increase or decrease its learning rate? Decrease when the errors are large \
             and flip sign (oscillation); increase when they are tiny (stall).\nReply as \
             {\"learning_rate\":\"increase\"}, {\"learning_rate\":\"decrease\"} or {\"learning_rate\":\"keep\"}.\n"
        }
    }
}

const CORRECTION: &str = "Your previous advice did not work. Suggest a different one.\n";

/// Every fixed prefix a request can have — each (situation, policy) the policy
/// uses, first answer and correction — so a worker can warm its KV cache.
pub fn prefixes() -> Vec<(Situation, Policy, bool, String)> {
    let mut out = Vec::new();
    for p in [Policy::QLearning, Policy::Dqn] {
        for s in Situation::ALL {
            if p == Policy::Dqn && !s.applies_to_dqn() {
                continue;
            }
            out.push((s, p, false, instruction(s, p).to_string()));
            out.push((s, p, true, format!("{}{CORRECTION}", instruction(s, p))));
        }
    }
    out
}

fn examples(out: &mut String, ex: &[Example]) {
    if ex.is_empty() {
        return;
    }
    out.push_str("Past similar situations:\n");
    for e in ex {
        let verdict = match e.effective {
            Some(true) => "worked",
            Some(false) => "failed",
            None => "unknown",
        };
        let _ = writeln!(out, "- {} -> {} {verdict}", e.summary, e.answer);
    }
}

/// The last three runs of repeated states, oldest first, in the short form the
/// deadlock prompts explain: "medium/far/close goal ahead x6, ... x2".
fn rle_states(states: &[u8]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < states.len() {
        let s = states[i];
        let n = states[i..].iter().take_while(|x| **x == s).count();
        let words = match State::from_id(s) {
            Some(st) => {
                format!("{}/{}/{} goal {}", st.front.name(), st.left.name(), st.right.name(), st.sector.name())
            }
            None => format!("state {s}"),
        };
        parts.push(format!("{words} x{n}"));
        i += n;
    }
    let skip = parts.len().saturating_sub(3);
    parts[skip..].join(", ")
}

fn action_list(a: &[hybridnav_protocol::Action]) -> String {
    a.iter().map(|a| a.name()).collect::<Vec<_>>().join(", ")
}

/// The variables of a trigger, rendered as short lines after "Now:".
fn variables(t: &Trigger) -> String {
    let mut s = String::new();
    let readings = format!("{}; goal {}\n", readings_words(t.distances_mm), goal_words(t));
    match &t.context {
        TriggerContext::HighRiskAvoidance { critical_mask, .. } => {
            let names = ["front", "left", "right"];
            let crit: Vec<&str> = (0..3).filter(|i| critical_mask & (1 << i) != 0).map(|i| names[i]).collect();
            let _ = writeln!(s, "critical: {}", crit.join(", "));
            s.push_str(&readings);
            if t.policy == Policy::Dqn {
                let _ = writeln!(s, "last decision: {}", t.last_action.name());
            }
        }
        TriggerContext::DeadlockResolution { recent_states, recent_actions, .. } => {
            let _ = writeln!(s, "recent states: {}", rle_states(recent_states));
            if t.policy == Policy::Dqn {
                let _ = writeln!(s, "last actions: {}", action_list(recent_actions));
            }
            s.push_str(&readings);
        }
        TriggerContext::NavigationOptimization { recent_actions, .. } => {
            s.push_str(&readings);
            match t.policy {
                Policy::QLearning => {
                    let _ = writeln!(s, "last action: {}", t.last_action.name());
                }
                Policy::Dqn => {
                    let _ = writeln!(s, "last actions: {}", action_list(recent_actions));
                }
            }
        }
        TriggerContext::QTableEnhancement { low_q } => {
            for (i, e) in low_q.iter().enumerate() {
                let _ = writeln!(s, "{}. {} when {}: {:.2}", i + 1, e.action.name(), state_words(e.state), e.q);
            }
        }
        TriggerContext::AdaptiveExploration { epsilon, recent_rewards } => {
            let r: Vec<String> = recent_rewards.iter().map(|x| format!("{x:.3}")).collect();
            let _ = writeln!(s, "exploration rate: {epsilon:.2}");
            let _ = writeln!(s, "mean rewards: {}", r.join(", "));
        }
        TriggerContext::LearningRateOptimization { alpha, td_error_abs, td_sign_flips } => {
            let _ = writeln!(s, "learning rate: {alpha:.2}");
            let _ = writeln!(s, "mean |TD error| {td_error_abs:.3}, sign flips {:.0}%", td_sign_flips * 100.0);
        }
        TriggerContext::AdaptiveSpeed { speed, obstacle_density } => {
            let _ = writeln!(s, "speed: {speed:.2}");
            let _ = writeln!(s, "obstacle density: {obstacle_density:.2}");
        }
    }
    s
}

/// The prompt of a trigger, with retrieved examples and the facts.
pub fn prompt(t: &Trigger, ex: &[Example]) -> Prompt {
    prompt_with(t, ex, true)
}

/// The prompt of a trigger; `facts: false` leaves the facts out (`prompt.facts`).
pub fn prompt_with(t: &Trigger, ex: &[Example], facts: bool) -> Prompt {
    let prefix = instruction(t.situation(), t.policy).to_string();
    let mut tail = String::new();
    examples(&mut tail, ex);
    tail.push_str("Now:\n");
    tail.push_str(&variables(t));
    if facts {
        tail.push_str(&fact_lines(t));
    }
    Prompt { prefix, tail }
}

/// The correction prompt after an advice did not work.
pub fn correction_prompt(t: &Trigger, previous_answer: &str, o: &Outcome, ex: &[Example]) -> Prompt {
    correction_prompt_with(t, previous_answer, o, ex, true)
}

/// The correction prompt; `facts: false` leaves the facts out.
pub fn correction_prompt_with(t: &Trigger, previous_answer: &str, o: &Outcome, ex: &[Example], facts: bool) -> Prompt {
    let prefix = format!("{}{CORRECTION}", instruction(t.situation(), t.policy));
    let mut tail = String::new();
    examples(&mut tail, ex);
    let refused = if o.refused { " (the safety shield refused it)" } else { "" };
    let _ = writeln!(tail, "Previous advice: {previous_answer}{refused}; reward after it {:.3}.", o.reward_after);
    tail.push_str("Now:\n");
    tail.push_str(&variables(t));
    if facts {
        tail.push_str(&fact_lines(t));
    }
    Prompt { prefix, tail }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{all, trigger};

    #[test]
    fn a_varied_sample_changes_what_its_prompt_shows_and_stays_in_range() {
        use hybridnav_protocol::TriggerContext as C;
        let mut x = 0.0f32;
        let mut next = || {
            x = (x + 0.37) % 1.0;
            x
        };
        for t in all(Policy::QLearning) {
            let v = crate::samples::varied(&t, &mut next);
            assert_ne!(prompt(&v, &[]).tail, prompt(&t, &[]).tail, "{:?}", t.situation());
            assert_eq!(prompt(&v, &[]).prefix, prompt(&t, &[]).prefix);
            match v.context {
                C::AdaptiveExploration { epsilon, .. } => assert!((0.0..=1.0).contains(&epsilon)),
                C::LearningRateOptimization { alpha, td_sign_flips, .. } => {
                    assert!((0.0..=1.0).contains(&alpha) && (0.0..=1.0).contains(&td_sign_flips))
                }
                C::AdaptiveSpeed { speed, obstacle_density } => {
                    assert!((0.2..=1.0).contains(&speed) && (0.0..=1.0).contains(&obstacle_density))
                }
                _ => {}
            }
        }
    }

    #[test]
    fn every_situation_has_a_prompt_with_its_variables() {
        for p in [Policy::QLearning, Policy::Dqn] {
            for t in all(p) {
                let pr = prompt(&t, &[]);
                assert!(pr.prefix.contains("Reply as"), "{:?}", t.situation());
                assert!(pr.tail.starts_with("Now:\n"));
                let needs = match t.situation() {
                    Situation::HighRiskAvoidance => "critical: front\n",
                    Situation::DeadlockResolution => "recent states: medium/medium/medium goal left x2",
                    Situation::NavigationOptimization => "front close, left far, right medium; goal left\n",
                    Situation::QTableEnhancement => {
                        "1. forward when front medium, left medium, right close, goal ahead: -1.20"
                    }
                    Situation::AdaptiveExploration => "exploration rate: 0.30\n",
                    Situation::LearningRateOptimization => "sign flips 70%",
                    Situation::AdaptiveSpeed => "obstacle density: 0.70",
                };
                assert!(pr.tail.contains(needs), "{:?}/{p:?}: {}", t.situation(), pr.tail);
            }
        }
    }

    #[test]
    fn the_prefix_is_fixed_and_dqn_prompts_carry_their_extra_variables() {
        let t = all(Policy::Dqn);
        let dl = t.iter().find(|t| t.situation() == Situation::DeadlockResolution).unwrap();
        assert!(prompt(dl, &[]).tail.contains("last actions: left, right, left, right\n"));
        let hr = t.iter().find(|t| t.situation() == Situation::HighRiskAvoidance).unwrap();
        assert!(prompt(hr, &[]).tail.contains("last decision: forward\n"));
        // Same situation, other values: same prefix.
        let mut other = hr.clone();
        other.distances_mm = [10, 20, 30];
        assert_eq!(prompt(hr, &[]).prefix, prompt(&other, &[]).prefix);
        assert_ne!(prompt(hr, &[]).tail, prompt(&other, &[]).tail);
    }

    #[test]
    fn deadlock_states_are_run_length_encoded() {
        assert_eq!(rle_states(&[40, 40, 41]), "medium/medium/medium goal left x2, medium/medium/far goal left x1");
    }

    #[test]
    fn examples_and_corrections_go_in_the_tail() {
        let t = trigger(
            [60, 900, 300],
            Policy::QLearning,
            TriggerContext::HighRiskAvoidance { critical_mask: 1, threshold_mm: 80 },
        );
        let ex =
            [Example { summary: "front close".into(), answer: r#"{"action":"left"}"#.into(), effective: Some(true) }];
        let p = prompt(&t, &ex);
        assert!(p.tail.starts_with("Past similar situations:\n- front close -> {\"action\":\"left\"} worked\nNow:"));
        let o = Outcome {
            advice_id: 1,
            trigger_id: 7,
            reward_before: 0.1,
            reward_after: -0.2,
            refused: true,
            steps_active: 10,
            t_us: 0,
        };
        let c = correction_prompt(&t, r#"{"action":"forward"}"#, &o, &[]);
        assert!(c.prefix.ends_with("did not work. Suggest a different one.\n"));
        assert!(c.tail.contains(
            "Previous advice: {\"action\":\"forward\"} (the safety shield refused it); reward after it -0.200."
        ));
    }
}
