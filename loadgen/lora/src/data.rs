//! Oracle-labelled decision records (`loadgen sim --oracle --decisions`,
//! one JSON object per line) → the prompt the model is asked and, for each
//! candidate it is scored on, the oracle's score.
//!
//! A record is used when it carries its trigger and an oracle label that
//! scores every candidate the llm-worker would rank, and its situation is
//! among those distilled. The prompt is rebuilt without retrieved examples
//! (the store at the time is not in the record), so the adapter is meant to
//! run with `prompt.retrieval_k = 0` (configs/lora.toml).

use hybridnav_advice::{grammar, prompt_with};
use hybridnav_protocol::Trigger;
use serde::Deserialize;

/// One candidate of an oracle label, as `loadgen` writes it.
#[derive(Debug, Clone, Deserialize)]
struct OracleCandidate {
    answer: String,
    score: f32,
}

/// An oracle label, as `loadgen` writes it.
#[derive(Debug, Clone, Deserialize)]
struct OracleLabel {
    candidates: Vec<OracleCandidate>,
    best_score: f32,
    tolerance: f32,
}

/// The fields of a decision record used here.
#[derive(Debug, Clone, Deserialize)]
struct Record {
    situation: String,
    #[serde(default)]
    trigger: Option<Trigger>,
    #[serde(default)]
    oracle: Option<OracleLabel>,
}

/// A decision to learn from: the request as the llm-worker sees it and the
/// oracle's score of each candidate it would rank.
#[derive(Debug, Clone, PartialEq)]
pub struct Labelled {
    /// Situation (snake_case name).
    pub situation: String,
    /// The user message's fixed prefix.
    pub prefix: String,
    /// Its variable tail.
    pub tail: String,
    /// The answer's given opening.
    pub prefill: String,
    /// Each candidate's continuation after the prefill, in the worker's order.
    pub continuations: Vec<String>,
    /// Each candidate's oracle score (its horizon's return).
    pub scores: Vec<f32>,
    /// Candidates scoring within this of the best are acceptable.
    pub tolerance: f32,
    /// The rule-based advisor's candidate ([`hybridnav_advice::fallback`]),
    /// when it is one of them.
    pub rules: Option<usize>,
}

impl Labelled {
    /// The best score.
    pub fn best(&self) -> f32 {
        self.scores.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    }

    /// Whether candidate `i` is acceptable (within the tolerance of the best).
    pub fn acceptable(&self, i: usize) -> bool {
        self.scores.get(i).is_some_and(|s| *s >= self.best() - self.tolerance)
    }

    /// The regret of candidate `i` (best score minus its own).
    pub fn regret(&self, i: usize) -> f32 {
        self.scores.get(i).map_or(f32::NAN, |s| self.best() - s)
    }
}

/// What reading a file of records gave.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ReadCounts {
    /// Lines read.
    pub lines: usize,
    /// Records used.
    pub used: usize,
    /// Lines that are not decision records.
    pub malformed: usize,
    /// Records of other situations.
    pub other_situation: usize,
    /// Records without a trigger or an oracle label.
    pub unlabelled: usize,
    /// Records whose label does not score every candidate the worker ranks.
    pub incomplete: usize,
}

/// The labelled decisions of `text` (JSON lines) in `situations`.
pub fn read(text: &str, situations: &[String], counts: &mut ReadCounts) -> Vec<Labelled> {
    let mut out = Vec::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        counts.lines += 1;
        let Ok(r) = serde_json::from_str::<Record>(line) else {
            counts.malformed += 1;
            continue;
        };
        if !situations.contains(&r.situation) {
            counts.other_situation += 1;
            continue;
        }
        let (Some(t), Some(o)) = (r.trigger, r.oracle) else {
            counts.unlabelled += 1;
            continue;
        };
        match labelled(&t, &o, r.situation) {
            Some(l) => {
                counts.used += 1;
                out.push(l);
            }
            None => counts.incomplete += 1,
        }
    }
    out
}

fn labelled(t: &Trigger, o: &OracleLabel, situation: String) -> Option<Labelled> {
    let prompt = prompt_with(t, &[], true);
    let prefill = grammar(t, None).prefill;
    let (cands, continuations) = llm_worker::worker::scoring_candidates(t, &prefill)?;
    let scores = cands
        .iter()
        .map(|a| o.candidates.iter().find(|c| c.answer == a.text()).map(|c| c.score))
        .collect::<Option<Vec<f32>>>()?;
    if scores.len() < 2 || !o.best_score.is_finite() {
        return None;
    }
    // The rule-based advisor's answer (its speeds do not matter here: speed
    // advice is not distilled).
    let rules_text = hybridnav_advice::fallback(t).text();
    let rules = cands.iter().position(|a| a.text() == rules_text);
    Some(Labelled {
        situation,
        prefix: prompt.prefix,
        tail: prompt.tail,
        prefill,
        continuations,
        scores,
        tolerance: o.tolerance,
        rules,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use hybridnav_advice::{candidates, samples};
    use hybridnav_protocol::{Policy, Situation};

    /// A record of `t` as `loadgen` writes one, the oracle scoring candidate
    /// `i` at `score(i)`, leaving out candidate `skip`.
    fn record(t: &Trigger, score: impl Fn(usize) -> f32, skip: Option<usize>) -> String {
        let cands: Vec<serde_json::Value> = candidates(t)
            .iter()
            .enumerate()
            .filter(|(i, _)| Some(*i) != skip)
            .map(|(i, a)| serde_json::json!({"advice": "x", "answer": a.text(), "score": score(i), "good": true}))
            .collect();
        serde_json::json!({
            "trigger_id": t.id, "situation": t.situation().name(), "trigger": t,
            "oracle": {"candidates": cands, "best": "x", "best_score": 2.0, "no_advice_score": 0.0, "tolerance": 0.1},
        })
        .to_string()
    }

    #[test]
    fn a_record_gives_the_workers_prompt_and_each_candidates_oracle_score() {
        let t = samples::all(Policy::QLearning)
            .into_iter()
            .find(|t| t.situation() == Situation::HighRiskAvoidance)
            .unwrap();
        let n = candidates(&t).len();
        let score = |i: usize| if i == 1 { 2.0 } else { 1.95 - i as f32 };
        let text = [record(&t, score, None), record(&t, score, Some(0)), "not json".into()].join("\n");
        let mut counts = ReadCounts::default();
        let got = read(&text, &["high_risk_avoidance".into()], &mut counts);
        assert_eq!(
            counts,
            ReadCounts { lines: 3, used: 1, malformed: 1, incomplete: 1, ..Default::default() },
            "a label that misses a candidate the worker ranks is not used"
        );
        let l = &got[0];
        let p = prompt_with(&t, &[], true);
        assert_eq!((l.prefix.as_str(), l.tail.as_str()), (p.prefix.as_str(), p.tail.as_str()));
        let (_, conts) = llm_worker::worker::scoring_candidates(&t, &l.prefill).unwrap();
        assert_eq!(l.continuations, conts);
        assert!(l.continuations.len() >= 2 && l.continuations.len() <= n);
        // Scores follow the candidates by their answer text, whatever the order.
        let all: Vec<String> = candidates(&t).iter().map(|a| a.text()).collect();
        for (c, s) in l.continuations.iter().zip(&l.scores) {
            let i = all.iter().position(|a| *a == format!("{}{c}", l.prefill)).unwrap();
            assert_eq!(*s, score(i));
        }
        // Acceptable: within 0.1 of the best (candidate 1 at 2.0; candidate 0 at 1.95).
        let acc: Vec<bool> = (0..l.scores.len()).map(|i| l.acceptable(i)).collect();
        assert_eq!(acc, l.scores.iter().map(|s| *s >= 1.9).collect::<Vec<_>>());
        assert!(acc.iter().any(|a| !a), "{acc:?}");
    }

    #[test]
    fn records_of_other_situations_or_without_trigger_or_label_are_counted_not_used() {
        let t =
            samples::all(Policy::QLearning).into_iter().find(|t| t.situation() == Situation::AdaptiveSpeed).unwrap();
        let mut counts = ReadCounts::default();
        let bare = serde_json::json!({"situation": "high_risk_avoidance"}).to_string();
        let got = read(&[record(&t, |_| 1.0, None), bare].join("\n"), &["high_risk_avoidance".into()], &mut counts);
        assert!(got.is_empty());
        assert_eq!(counts, ReadCounts { lines: 2, other_situation: 1, unlabelled: 1, ..Default::default() });
    }
}
