//! Per-trigger records of a simulated run: what each advisor answered, which
//! answer the controller drove, and what followed (the firmware's Horizon
//! frame and its label) — gathered from the frames crossing the link, so they
//! are exactly what the MCU sent and received.
//!
//! `applied` names the source of the advice whose id the Horizon carries:
//! `none` (no advice in time), `rules` (the provisional anytime answer, never
//! replaced), `llm`, `correction` or `fallback`. `overrode_rules` is set when a
//! final answer with other content than the provisional one was driven: the
//! model overruling the rules.

use crate::oracle::OracleLabel;
use hybridnav_firmware::horizon::{LabelRules, label, score};
use hybridnav_protocol::{Advice, AdviceSource, Horizon, HorizonEnd, Trigger};
use hybridnav_sim::metrics::{Estimate, mean_interval, wilson_interval};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};

/// A compact, human-readable statement of what an advice asks.
pub fn describe(a: &Advice) -> String {
    let mut parts: Vec<String> = Vec::new();
    if !a.actions.is_empty() {
        parts.push(a.actions.iter().map(|x| x.name()).collect::<Vec<_>>().join(","));
    }
    for q in &a.q_adjust {
        parts.push(format!("q[{}:{}]{:+.1}", q.state, q.action.name(), q.delta));
    }
    if let Some(e) = a.epsilon {
        parts.push(format!("epsilon={e:.3}"));
    }
    if let Some(x) = a.alpha {
        parts.push(format!("alpha={x:.3}"));
    }
    if let Some(s) = a.speed {
        parts.push(format!("speed={s:.1}"));
    }
    parts.join(" ")
}

/// What became of one trigger (one line of `--decisions`; read back by
/// `loadgen oracle`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DecisionRecord {
    /// Trigger id.
    pub trigger_id: u32,
    /// Its situation.
    pub situation: String,
    /// Simulated MCU time of the trigger, µs.
    pub sim_us: u64,
    /// The episode (index among all episodes) it fired in.
    pub episode: usize,
    /// The provisional rules answer (anytime advice), if any.
    pub rules: Option<String>,
    /// The final (or only) answer and its source.
    pub answer: Option<String>,
    /// Its source.
    pub answer_source: Option<String>,
    /// Source of the advice that was driven (see the module docs).
    pub applied: String,
    /// What the driven advice asked.
    pub applied_advice: Option<String>,
    /// A final answer other than the provisional one was driven.
    pub overrode_rules: bool,
    /// The Horizon frame, when it came.
    #[serde(skip)]
    pub horizon: Option<Horizon>,
    /// Its label ([`hybridnav_firmware::horizon::label`]).
    pub good: Option<bool>,
    /// Its score (the horizon's return).
    pub score: Option<f32>,
    /// How the horizon ended: `elapsed`, `goal`, `collision`, `timeout`.
    pub end: Option<String>,
    /// The rule-based advisor's answer to this trigger (computed here, whether
    /// or not the rules answered it).
    pub rules_advice: Option<String>,
    /// The model's answer, when it gave one (first answer, source `llm`).
    pub model_advice: Option<String>,
    /// The oracle's verdict (`--oracle`).
    pub oracle: Option<OracleLabel>,
    /// The model's log-probability margin of its choice (candidate scoring).
    pub model_margin: Option<f32>,
    /// Why the fallback gave the final answer, if it did (`deadline`, `margin`, …).
    pub fallback_reason: Option<String>,
    /// How long the final answer took in the llm-worker, from the request's
    /// arrival to its publication, µs (the advice's `queue_us`: the wait in
    /// the queue plus the model's time).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub worker_us: Option<u32>,
    /// The trigger itself (written so that its prompt can be rebuilt
    /// offline: `hybridnav-lora` distils these records).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trigger: Option<Trigger>,
    /// The map it fired on (the file's stem), where the writer knew it:
    /// `loadgen experiment` names it in its training-map decisions, which
    /// the calibration's leave-one-map-out rule folds by.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<String>,
}

/// Reads a decision file (JSON lines, as `--decisions` writes it); a line
/// that is not a decision record is an error naming the file and line.
pub fn read_jsonl(path: &std::path::Path) -> anyhow::Result<Vec<DecisionRecord>> {
    use anyhow::Context as _;
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, line)| {
            serde_json::from_str(line).with_context(|| format!("{}:{}: not a decision record", path.display(), i + 1))
        })
        .collect()
}

/// How the calibration scores the model's answer (`loadgen experiment
/// --calibration-score`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelScore {
    /// Its candidate's rollout: delivered as the rules' answer is, right
    /// after the trigger — its content alone.
    #[default]
    Content,
    /// What the controller received for the trigger, each advice at the step
    /// it arrived ([`OracleLabel::model_delivered`]): its content, late by its
    /// latency, after the rules' provisional answer in anytime situations.
    /// Records without it are not labels.
    Delivered,
}

impl DecisionRecord {
    /// (rules, model, applied) regret against the oracle, where known.
    pub fn regrets(&self) -> (Option<f32>, Option<f32>, Option<f32>) {
        let Some(o) = &self.oracle else { return (None, None, None) };
        let r = |a: &Option<String>| a.as_deref().and_then(|a| o.regret(a));
        (r(&self.rules_advice), r(&self.model_advice), r(&self.applied_advice))
    }

    /// The model's regret scored as `how` says, where it answered and the
    /// label has it (delivered: below zero where what the robot got beat
    /// every single candidate).
    pub fn model_regret(&self, how: ModelScore) -> Option<f32> {
        match how {
            ModelScore::Content => self.regrets().1,
            ModelScore::Delivered => {
                let o = self.oracle.as_ref()?;
                self.model_advice.as_ref()?;
                o.model_delivered.map(|d| o.best_score - d)
            }
        }
    }
}

fn end_name(e: HorizonEnd) -> &'static str {
    match e {
        HorizonEnd::Elapsed => "elapsed",
        HorizonEnd::Goal => "goal",
        HorizonEnd::Collision => "collision",
        HorizonEnd::Timeout => "timeout",
    }
}

/// Rates of one group of decisions.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Tally {
    /// Decisions.
    pub n: u64,
    /// Of which labelled good.
    pub good: u64,
}

impl Tally {
    fn add(&mut self, good: bool) {
        self.n += 1;
        self.good += u64::from(good);
    }
}

/// The per-situation summary of a run's decisions.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct SituationSummary {
    /// Triggers sent.
    pub triggers: u64,
    /// Of which a horizon came back.
    pub measured: Tally,
    /// By the source of the advice driven.
    pub by_applied: BTreeMap<String, Tally>,
    /// The model overruled the rules (a final answer with other content was driven).
    pub overrides: Tally,
    /// The model agreed with the rules (anytime: a confirming final answer).
    pub agreements: Tally,
    /// Against the oracle (`--oracle`), for the rules' answer, the model's and
    /// what was driven.
    pub oracle: Option<OracleSummary>,
}

/// Agreement with the oracle and regret of one advisor over a situation's triggers.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Judged {
    /// Triggers where its answer was among the candidates.
    pub n: usize,
    /// Share within the oracle's tolerance of the best, with a Wilson 95 % interval.
    pub agreement: Option<Estimate>,
    /// Mean regret (best score − its score), with a Student-t 95 % interval.
    pub regret: Option<Estimate>,
}

impl Judged {
    pub(crate) fn of(regrets: &[f32], tolerance: f32) -> Judged {
        let agree = regrets.iter().filter(|r| **r <= tolerance).count();
        let xs: Vec<f64> = regrets.iter().map(|r| f64::from(*r)).collect();
        Judged { n: regrets.len(), agreement: wilson_interval(agree, regrets.len()), regret: mean_interval(&xs) }
    }
}

/// The oracle's view of one situation.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct OracleSummary {
    /// Triggers the oracle labelled.
    pub labelled: usize,
    /// The rules' answer.
    pub rules: Judged,
    /// The model's answer (where it gave one).
    pub model: Judged,
    /// What was driven.
    pub applied: Judged,
    /// Mean of (best score − score without any advice): what asking is worth at best.
    pub value_of_advice: Option<Estimate>,
}

/// The per-situation summary of decision records: horizon labels by what was
/// driven, overrides and agreements, and — for labelled records — agreement
/// with the oracle and regret of the rules, the model and what was driven.
pub fn summarize<'r>(records: impl IntoIterator<Item = &'r DecisionRecord>) -> BTreeMap<String, SituationSummary> {
    let mut out: BTreeMap<String, SituationSummary> = BTreeMap::new();
    let mut judged: BTreeMap<String, Regrets> = BTreeMap::new();
    for r in records {
        if let Some(o) = &r.oracle {
            let j = judged
                .entry(r.situation.clone())
                .or_insert_with(|| Regrets { tolerance: o.tolerance, ..Regrets::default() });
            let (rr, mr, ar) = r.regrets();
            j.rules.extend(rr);
            j.model.extend(mr);
            j.applied.extend(ar);
            j.value.push(f64::from(o.best_score - o.no_advice_score));
        }
        let s = out.entry(r.situation.clone()).or_default();
        s.triggers += 1;
        let Some(good) = r.good else { continue };
        s.measured.add(good);
        s.by_applied.entry(r.applied.clone()).or_default().add(good);
        if r.rules.is_some() {
            if r.overrode_rules {
                s.overrides.add(good);
            } else if matches!(r.applied.as_str(), "llm" | "correction") {
                s.agreements.add(good);
            }
        }
    }
    for (situation, j) in judged {
        if let Some(s) = out.get_mut(&situation) {
            s.oracle = Some(OracleSummary {
                labelled: j.value.len(),
                rules: Judged::of(&j.rules, j.tolerance),
                model: Judged::of(&j.model, j.tolerance),
                applied: Judged::of(&j.applied, j.tolerance),
                value_of_advice: mean_interval(&j.value),
            });
        }
    }
    out
}

/// Regrets gathered per situation for the oracle summary.
#[derive(Default)]
struct Regrets {
    rules: Vec<f32>,
    model: Vec<f32>,
    applied: Vec<f32>,
    value: Vec<f64>,
    tolerance: f32,
}

/// The decisions of a run, by trigger id.
#[derive(Debug, Default)]
pub struct Decisions {
    records: Vec<DecisionRecord>,
    by_trigger: HashMap<u32, usize>,
    advice: HashMap<u32, (AdviceSource, String)>,
    rules: LabelRules,
    episode: usize,
    /// The rules' settings (`llm.rules_speed`, `llm.rules_deadlock_steps`).
    rules_settings: hybridnav_advice::Rules,
}

fn source_name(s: AdviceSource) -> &'static str {
    s.name()
}

impl Decisions {
    /// Records the rules' answer with these settings (those of the services
    /// measured) instead of the default ones.
    pub fn set_rules(&mut self, rules: hybridnav_advice::Rules) {
        self.rules_settings = rules;
    }

    /// Sets the episode the next triggers belong to.
    pub fn set_episode(&mut self, episode: usize) {
        self.episode = episode;
    }

    /// A trigger was sent at simulated time `sim_us`.
    pub fn trigger(&mut self, t: &Trigger, sim_us: u64) {
        self.by_trigger.insert(t.id, self.records.len());
        self.records.push(DecisionRecord {
            trigger_id: t.id,
            situation: t.situation().name().to_string(),
            sim_us,
            episode: self.episode,
            rules: None,
            answer: None,
            answer_source: None,
            applied: "none".into(),
            applied_advice: None,
            overrode_rules: false,
            horizon: None,
            good: None,
            score: None,
            end: None,
            rules_advice: Some(crate::oracle::rules_advice(t, &self.rules_settings)),
            model_advice: None,
            oracle: None,
            model_margin: None,
            fallback_reason: None,
            worker_us: None,
            trigger: Some(t.clone()),
            map: None,
        });
    }

    /// An advice was received.
    pub fn advice(&mut self, a: &Advice) {
        let text = describe(a);
        self.advice.insert(a.advice_id, (a.source, text.clone()));
        let Some(r) = self.by_trigger.get(&a.trigger_id).and_then(|i| self.records.get_mut(*i)) else { return };
        if a.source == AdviceSource::Rules {
            r.rules = Some(text);
        } else if a.round == 0 || r.answer.is_none() {
            if a.source == AdviceSource::Llm {
                r.model_advice = Some(text.clone());
            }
            r.answer = Some(text);
            r.answer_source = Some(source_name(a.source).to_string());
        }
    }

    /// A Horizon frame was sent.
    pub fn horizon(&mut self, h: &Horizon) {
        let Some(r) = self.by_trigger.get(&h.trigger_id).and_then(|i| self.records.get_mut(*i)) else { return };
        let applied = self.advice.get(&h.advice_id);
        r.applied = match applied {
            None => "none",
            Some((s, _)) => source_name(*s),
        }
        .to_string();
        r.applied_advice = applied.map(|(_, text)| text.clone());
        r.overrode_rules = match (&r.rules, applied) {
            (Some(rules), Some((s, text))) => *s != AdviceSource::Rules && text != rules,
            _ => false,
        };
        r.good = Some(label(h, &self.rules));
        r.score = Some(score(h));
        r.end = Some(end_name(h.end).to_string());
        r.horizon = Some(h.clone());
    }

    /// What the advice topic says of an advice: the model's margin, the
    /// fallback's reason, the time it took in the worker (final answers only).
    pub fn bus_advice(&mut self, a: &hybridnav_bus::BusAdvice) {
        if a.source == AdviceSource::Rules as u8 {
            return;
        }
        let Some(r) = self.by_trigger.get(&a.trigger_id).and_then(|i| self.records.get_mut(*i)) else { return };
        if a.round == 0 {
            r.model_margin = a.margin.is_finite().then_some(a.margin);
            let reason = a.fallback_reason();
            r.fallback_reason = (reason != hybridnav_bus::FallbackReason::None).then(|| reason.name().to_string());
            r.worker_us = Some(a.queue_us);
        }
    }

    /// Whether the model's own answer (first round) reached the robot for
    /// this trigger.
    pub fn model_answered(&self, trigger_id: u32) -> bool {
        self.by_trigger.get(&trigger_id).and_then(|i| self.records.get(*i)).is_some_and(|r| r.model_advice.is_some())
    }

    /// Attaches the oracle's verdict to a trigger's record.
    pub fn oracle(&mut self, trigger_id: u32, label: OracleLabel) {
        if let Some(r) = self.by_trigger.get(&trigger_id).and_then(|i| self.records.get_mut(*i)) {
            r.oracle = Some(label);
        }
    }

    /// Every record, in trigger order.
    pub fn records(&self) -> &[DecisionRecord] {
        &self.records
    }

    /// The summary per situation (name → summary), over records from episodes
    /// at or after `from_episode` (the measured ones).
    pub fn summary(&self, from_episode: usize) -> BTreeMap<String, SituationSummary> {
        let measured: Vec<&DecisionRecord> = self.records.iter().filter(|r| r.episode >= from_episode).collect();
        summarize(measured)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use heapless::Vec as HVec;
    use hybridnav_advice::samples;
    use hybridnav_protocol::{Action, Policy, Situation};

    fn advice(id: u32, trigger: u32, source: AdviceSource, a: Action) -> Advice {
        Advice {
            advice_id: id,
            trigger_id: trigger,
            source,
            actions: HVec::from_slice(&[a]).unwrap(),
            ttl_ms: 400,
            ..Advice::default()
        }
    }

    fn horizon(trigger: u32, advice_id: u32, final_mm: u16) -> Horizon {
        Horizon {
            trigger_id: trigger,
            advice_id,
            situation: Situation::HighRiskAvoidance,
            elapsed_ms: 3000,
            end: HorizonEnd::Elapsed,
            min_distance_mm: 60,
            final_distance_mm: final_mm,
            near_miss_steps: 10,
            progress_mm: 0,
            reward: -0.5,
        }
    }

    #[test]
    fn the_rules_column_uses_the_configured_rules() {
        let of = |s: Situation| samples::all(Policy::QLearning).into_iter().find(|t| t.situation() == s).unwrap();
        let recorded = |t: &Trigger, rules: Option<hybridnav_advice::Rules>| {
            let mut d = Decisions::default();
            if let Some(r) = rules {
                d.set_rules(r);
            }
            d.trigger(t, 0);
            d.records()[0].rules_advice.clone().unwrap()
        };
        let default = hybridnav_advice::Rules::default();
        for s in [Situation::AdaptiveSpeed, Situation::DeadlockResolution] {
            let t = of(s);
            let d = recorded(&t, None);
            assert_eq!(d, recorded(&t, Some(default)));
            let changed = hybridnav_advice::Rules { speeds: [0.2, 0.3, 0.4], deadlock_steps: 1, ..default };
            assert_ne!(d, recorded(&t, Some(changed)), "{s:?}: {d}");
        }
    }

    #[test]
    fn overrides_and_agreements_are_told_apart_and_labelled() {
        let mut t = samples::all(Policy::QLearning).remove(0);
        let mut d = Decisions::default();
        for (id, final_action, final_mm) in [(1, Action::Left, 500), (2, Action::Right, 90), (3, Action::Left, 90)] {
            t.id = id;
            d.trigger(&t, u64::from(id) * 1000);
            d.advice(&advice(10 * id, id, AdviceSource::Rules, Action::Left));
            if id < 3 {
                d.advice(&advice(10 * id + 1, id, AdviceSource::Llm, final_action));
                d.horizon(&horizon(id, 10 * id + 1, final_mm));
            } else {
                d.horizon(&horizon(id, 10 * id, final_mm));
            }
        }
        let r = d.records();
        assert_eq!((r[0].applied.as_str(), r[0].overrode_rules, r[0].good), ("llm", false, Some(true)));
        assert_eq!((r[1].applied.as_str(), r[1].overrode_rules, r[1].good), ("llm", true, Some(false)));
        assert_eq!((r[2].applied.as_str(), r[2].overrode_rules), ("rules", false));
        let s = &d.summary(0)["high_risk_avoidance"];
        assert_eq!((s.triggers, s.measured.n, s.measured.good), (3, 3, 1));
        assert_eq!(s.overrides, Tally { n: 1, good: 0 });
        assert_eq!(s.agreements, Tally { n: 1, good: 1 });
        assert_eq!(s.by_applied["rules"], Tally { n: 1, good: 0 });
    }
}
