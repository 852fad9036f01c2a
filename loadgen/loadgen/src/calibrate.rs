//! Calibrating when the model may overrule the rules, from oracle-labelled
//! decisions on training maps (the advice issue's step 7).
//!
//! For every labelled decision where both the rules' and the model's answers
//! are oracle candidates, the model's **gain** is its answer's horizon score
//! minus the rules' answer's score (both from the same counterfactual
//! rollouts). Per situation:
//!
//! * scored answers (with a log-probability margin): the threshold θ is the
//!   margin above which following the model gained the most in total, among
//!   thresholds that keep at least `min_kept` decisions whose gain is clear
//!   of noise ([`clearly_gains`]); if none does, θ = [`MARGIN_NEVER`] (the
//!   rules always answer);
//! * generated answers (no margin): all or nothing — θ = 0 when their gain is
//!   clear of noise, else [`MARGIN_NEVER`];
//! * fewer than `min_kept` labelled decisions (none included: every situation
//!   the cell may ask in gets a row): no threshold — too little to judge
//!   either way, so the configured `llm.min_margin` (the prior; without one,
//!   the model answers) stays;
//! * except where the model was too slow to be judged: too few labels, but
//!   in a situation that waits for the model (not `llm.anytime`) it missed
//!   its deadline at least `min_kept` times and more often than it answered
//!   in time. There every miss held the rules' answer back until the
//!   deadline, a measured cost, while its few answers in time say nothing
//!   yet: θ = [`MARGIN_NEVER`] ([`too_slow`]).
//!
//! The thresholds become `llm.min_margin` for the measured runs of the same
//! cell; the table of how often the model overrode the rules and how often
//! that helped goes into the results.

use crate::decisions::{DecisionRecord, ModelScore};
use hybridnav_config::MARGIN_NEVER;
use hybridnav_protocol::Situation;
use serde::Serialize;
use std::collections::BTreeMap;

/// The calibration of one situation.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Calibration {
    /// Situation name.
    pub situation: String,
    /// Labelled decisions with both answers among the candidates.
    pub decisions: usize,
    /// Of which the model answered otherwise than the rules.
    pub overrides: usize,
    /// Of those, how many scored better than the rules' answer would have.
    pub overrides_helped: usize,
    /// Mean gain of the model over the rules, all decisions.
    pub mean_gain: f32,
    /// The chosen threshold (`MARGIN_NEVER`: the rules always); `None` with
    /// too few labelled decisions (the configured value stays).
    pub threshold: Option<f32>,
    /// Decisions the threshold keeps for the model.
    pub kept: usize,
    /// Their total gain.
    pub kept_gain: f32,
    /// Decisions where the model was asked and answered in time.
    pub in_time: usize,
    /// Decisions where the model was asked and its deadline passed first
    /// (fallback `deadline` or `expired`).
    pub late: usize,
    /// The threshold is [`MARGIN_NEVER`] because the model was too slow to
    /// be judged ([`too_slow`]), not because its answers lost.
    pub too_slow: bool,
    /// The leave-one-map-out test ([`Rule::LeaveOneMapOut`]), where the
    /// rule asked for it and the decisions it was chosen on kept the model.
    pub held_out: Option<HeldOut>,
}

impl Calibration {
    /// The threshold in the results' words: "never" (the rules always), the
    /// margin, "too few labels" (the configured `llm.min_margin` stays), or
    /// "never (late a of b)" when the model was too slow to be judged, or
    /// "never (held out g on k)" where a threshold gained only on the maps
    /// it was chosen on ([`Rule::LeaveOneMapOut`]).
    pub fn threshold_words(&self) -> String {
        if self.too_slow {
            format!("never (late {} of {})", self.late, self.late + self.in_time)
        } else if let Some(h) = self.held_out.filter(|h| !h.gains) {
            format!("never (held out {:+.2} on {})", h.gain, h.kept)
        } else {
            threshold_words(self.threshold)
        }
    }
}

/// The fewest labelled decisions a situation's calibration decides on (the
/// `min_kept` of `loadgen experiment` and `loadgen oracle --calibrate`).
pub const MIN_KEPT: usize = 5;

/// Whether `gains` (the model's over the rules', one per decision) show a
/// gain beyond noise: their mean more than one standard error above zero
/// (fewer than two: no). The best of many thresholds over a handful of
/// labels is positive by chance alone — in run 9 of docs/experiment.md
/// (*Asking again when the danger remains*) the old rule, the most total gain,
/// kept the model on high risk for 5 of 10 labelled decisions gaining +0.24
/// in all, and the model then lost 16 static points to the rules — so the
/// kept decisions must also clear their own spread.
pub fn clearly_gains(gains: &[f32]) -> bool {
    let n = gains.len();
    if n < 2 {
        return false;
    }
    let mean = gains.iter().sum::<f32>() / n as f32;
    let var = gains.iter().map(|g| (g - mean).powi(2)).sum::<f32>() / (n - 1) as f32;
    mean > (var / n as f32).sqrt()
}

/// Whether a situation with fewer than `min_kept` labelled decisions is
/// still decided for the rules: one that waits for the model (`anytime`
/// false: no provisional rules answer) where the model missed its deadline
/// `late` times, at least `min_kept` and more than it answered in time
/// (`in_time`). Each miss cost the robot the deadline (~0.8 s in the
/// experiment's runs) before the rules' answer came, and too few answers in
/// time leave the situation at its prior for ever: it is asked every time
/// and misses again. In the calibration files of runs 10–16 and seeds 2–5 of
/// docs/experiment.md the model met its deadline on 10 of 84 Q-table
/// requests; with anytime advice a miss costs nothing (the rules already
/// answered), so anytime situations keep their prior. The wait is real, but
/// in two controlled pairs of 50 episodes removing it moved success by +4
/// and −4 points (docs/experiment.md, *A model too slow to be judged*).
pub fn too_slow(anytime: bool, late: usize, in_time: usize, min_kept: usize) -> bool {
    !anytime && late >= min_kept && late > in_time
}

/// Which labelled decisions a threshold must gain on to stand
/// (`--calibration-rule`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Rule {
    /// Those it was chosen on: the decisions it keeps gain clearly.
    #[default]
    InSample,
    /// Also those it was not chosen on: for each training map, the threshold
    /// chosen on the other maps' decisions is applied to that map's, and the
    /// decisions so kept, pooled over the maps, must gain clearly too
    /// ([`clearly_gains`], at least `min_kept` of them); else the rules
    /// answer. The best of many thresholds on a few labels gains on those
    /// labels by chance (docs/experiment.md, *Eight seeds on the worlds never
    /// seen*: the kept training-map gain predicted nothing on other worlds);
    /// a choice that also gains where it was not made is selection that
    /// generalises, at least across the training maps.
    LeaveOneMapOut,
}

/// What a threshold chosen without a map's decisions kept of them, pooled
/// over the training maps ([`Rule::LeaveOneMapOut`]).
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct HeldOut {
    /// Maps (folds) with labelled decisions.
    pub maps: usize,
    /// Decisions kept for the model by the threshold chosen on the others.
    pub kept: usize,
    /// Their total gain.
    pub gain: f32,
    /// They gain clearly ([`clearly_gains`], at least `min_kept`).
    pub gains: bool,
}

/// Every record's fold for [`Rule::LeaveOneMapOut`]: its `map` where it has
/// one, else the run segment it is in — decision files of runs that did not
/// name the map restart their trigger ids at 1 with every map.
fn fold_keys(records: &[DecisionRecord]) -> Vec<String> {
    let mut segment = 0usize;
    let mut last_id = 0u32;
    records
        .iter()
        .map(|r| {
            if r.trigger_id <= last_id {
                segment += 1;
            }
            last_id = r.trigger_id;
            r.map.clone().unwrap_or_else(|| format!("segment {segment}"))
        })
        .collect()
}

/// One labelled decision: the model's margin (none for a generated answer),
/// its gain over the rules, its fold.
#[derive(Debug, Clone, Copy)]
struct Labelled {
    margin: Option<f32>,
    gain: f32,
    fold: usize,
}

/// Every record's label, where it is one (both answers scored as `how`
/// says): the model's margin, its gain over the rules, its fold.
fn labels(records: &[DecisionRecord], how: ModelScore) -> Vec<Option<Labelled>> {
    let mut fold_of: BTreeMap<String, usize> = BTreeMap::new();
    records
        .iter()
        .zip(fold_keys(records))
        .map(|(r, key)| {
            let (Some(rules), Some(model)) = (r.regrets().0, r.model_regret(how)) else { return None };
            let next = fold_of.len();
            let fold = *fold_of.entry(key).or_insert(next);
            Some(Labelled { margin: r.model_margin, gain: rules - model, fold })
        })
        .collect()
}

/// The threshold for `rows` (at least `min_kept` of them), the decisions it
/// keeps and their gain: scored answers, the margin above which following
/// the model gained the most among those whose kept decisions gain clearly;
/// generated ones, all or nothing. [`MARGIN_NEVER`] keeps none.
fn choose(rows: &[Labelled], min_kept: usize) -> (f32, usize, f32) {
    if rows.iter().all(|r| r.margin.is_some()) {
        let mut rows = rows.to_vec();
        rows.sort_by(|a, b| b.margin.unwrap_or(0.0).total_cmp(&a.margin.unwrap_or(0.0)));
        let gains: Vec<f32> = rows.iter().map(|r| r.gain).collect();
        let mut best = (MARGIN_NEVER, 0usize, 0.0f32);
        let mut acc = 0.0f32;
        for (i, r) in rows.iter().enumerate() {
            acc += r.gain;
            let next_differs = rows.get(i + 1).is_none_or(|nx| nx.margin != r.margin);
            if i + 1 >= min_kept && next_differs && acc > best.2 && clearly_gains(&gains[..=i]) {
                best = (r.margin.unwrap_or(0.0), i + 1, acc);
            }
        }
        best
    } else {
        let gains: Vec<f32> = rows.iter().map(|r| r.gain).collect();
        if clearly_gains(&gains) { (0.0, rows.len(), gains.iter().sum()) } else { (MARGIN_NEVER, 0, 0.0) }
    }
}

/// Whether a threshold `theta` from [`choose`] keeps a decision for the model.
fn keeps(theta: f32, r: &Labelled) -> bool {
    theta < MARGIN_NEVER && r.margin.unwrap_or(0.0) >= theta
}

/// [`Rule::LeaveOneMapOut`]'s test of `rows`: each fold's decisions under
/// the threshold [`choose`] picks on the other folds' (none kept where
/// those are fewer than `min_kept`).
fn held_out(rows: &[Labelled], min_kept: usize) -> HeldOut {
    let mut folds: Vec<usize> = rows.iter().map(|r| r.fold).collect();
    folds.sort_unstable();
    folds.dedup();
    let mut kept = Vec::new();
    for &f in &folds {
        let others: Vec<Labelled> = rows.iter().filter(|r| r.fold != f).copied().collect();
        if others.len() < min_kept {
            continue;
        }
        let (theta, _, _) = choose(&others, min_kept);
        kept.extend(rows.iter().filter(|r| r.fold == f && keeps(theta, r)).map(|r| r.gain));
    }
    HeldOut {
        maps: folds.len(),
        kept: kept.len(),
        gain: kept.iter().sum(),
        gains: kept.len() >= min_kept && clearly_gains(&kept),
    }
}

/// A situation's threshold, what it keeps and the held-out test it passed
/// or failed.
struct Judgement {
    threshold: Option<f32>,
    kept: usize,
    kept_gain: f32,
    held: Option<HeldOut>,
}

impl Judgement {
    /// No threshold: too few labels (the configured margin stays).
    const NONE: Judgement = Judgement { threshold: None, kept: 0, kept_gain: 0.0, held: None };
}

/// The threshold [`choose`] gives `rows` (at least `min_kept`), refused for
/// the rules where `rule` tests it on the maps it was not chosen on and it
/// fails there.
fn judge(rows: &[Labelled], min_kept: usize, rule: Rule) -> Judgement {
    let (theta, kept, kept_gain) = choose(rows, min_kept);
    let held = (rule == Rule::LeaveOneMapOut && theta < MARGIN_NEVER).then(|| held_out(rows, min_kept));
    match held {
        Some(h) if !h.gains => Judgement { threshold: Some(MARGIN_NEVER), held, ..Judgement::NONE },
        _ => Judgement { threshold: Some(theta), kept, kept_gain, held },
    }
}

/// Calibrates every situation in `situations` (the ones the cell may ask
/// in) and every other that has labelled decisions or requests to the
/// model; `anytime` names the situations answered anytime (`llm.anytime`).
/// The model's answers are scored as `how` says ([`ModelScore::Content`]:
/// its candidate's rollout; [`ModelScore::Delivered`]: as the robot got
/// them, late by their latency); `rule` says what a threshold must also
/// gain on ([`Rule`]).
pub fn calibrate_by(
    records: &[DecisionRecord],
    min_kept: usize,
    situations: &[Situation],
    anytime: &[String],
    how: ModelScore,
    rule: Rule,
) -> Vec<Calibration> {
    let mut by: BTreeMap<String, Vec<Labelled>> =
        situations.iter().map(|s| (s.name().to_string(), Vec::new())).collect();
    let mut overrides: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    let mut asked: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for (r, label) in records.iter().zip(labels(records, how)) {
        let late = matches!(r.fallback_reason.as_deref(), Some("deadline" | "expired"));
        if late || r.model_advice.is_some() {
            let a = asked.entry(r.situation.clone()).or_default();
            a.0 += usize::from(r.model_advice.is_some());
            a.1 += usize::from(late);
        }
        let Some(label) = label else { continue };
        let gain = label.gain;
        by.entry(r.situation.clone()).or_default().push(label);
        if r.model_advice != r.rules_advice {
            let o = overrides.entry(r.situation.clone()).or_default();
            o.0 += 1;
            o.1 += usize::from(gain > 0.0);
        }
    }
    for situation in asked.keys() {
        by.entry(situation.clone()).or_default();
    }
    by.into_iter()
        .map(|(situation, rows)| {
            let n = rows.len();
            let total: f32 = rows.iter().map(|r| r.gain).sum();
            let (in_time, late) = asked.get(&situation).copied().unwrap_or((0, 0));
            let slow = n < min_kept && too_slow(anytime.contains(&situation), late, in_time, min_kept);
            let Judgement { threshold, kept, kept_gain, held } = if slow {
                Judgement { threshold: Some(MARGIN_NEVER), ..Judgement::NONE }
            } else if n < min_kept {
                Judgement::NONE
            } else {
                judge(&rows, min_kept, rule)
            };
            let (o, h) = overrides.get(&situation).copied().unwrap_or((0, 0));
            Calibration {
                situation,
                decisions: n,
                overrides: o,
                overrides_helped: h,
                mean_gain: if n == 0 { 0.0 } else { total / n as f32 },
                threshold,
                kept,
                kept_gain,
                in_time,
                late,
                too_slow: slow,
                held_out: held,
            }
        })
        .collect()
}

/// One kind of override: where the rules answered `rules`, the model
/// answered `model` ([`by_answer`]).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct AnswerPair {
    /// Situation name.
    pub situation: String,
    /// The rules' answer.
    pub rules: String,
    /// The model's.
    pub model: String,
    /// Labelled decisions where the two answered so.
    pub decisions: usize,
    /// Mean gain of the model's answer over the rules'.
    pub mean_gain: f32,
    /// They gain clearly ([`clearly_gains`]): in sample, the model would
    /// be kept for this pair.
    pub in_sample: bool,
    /// Each training map's decisions of the pair, kept where the other
    /// maps' gain clearly ([`Rule::LeaveOneMapOut`]).
    pub held_out: HeldOut,
}

/// The model's overrides calibrated answer by answer rather than by margin:
/// every (situation, rules' answer, model's answer) with at least
/// `min_kept` labelled decisions, all or nothing, in sample and leave one
/// map out. A situation whose margin keeps nothing may still hold one kind
/// of override that gains on maps it was not chosen on (docs/experiment.md,
/// *Sixteen thousand labels*).
pub fn by_answer(records: &[DecisionRecord], min_kept: usize, how: ModelScore) -> Vec<AnswerPair> {
    let mut by: BTreeMap<(String, String, String), Vec<Labelled>> = BTreeMap::new();
    for (r, label) in records.iter().zip(labels(records, how)) {
        let (Some(label), Some(rules), Some(model)) = (label, &r.rules_advice, &r.model_advice) else { continue };
        if rules != model {
            let key = (r.situation.clone(), rules.clone(), model.clone());
            by.entry(key).or_default().push(Labelled { margin: None, ..label });
        }
    }
    by.into_iter()
        .filter(|(_, rows)| rows.len() >= min_kept)
        .map(|((situation, rules, model), rows)| AnswerPair {
            situation,
            rules,
            model,
            decisions: rows.len(),
            mean_gain: rows.iter().map(|r| r.gain).sum::<f32>() / rows.len() as f32,
            in_sample: choose(&rows, min_kept).0 < MARGIN_NEVER,
            held_out: held_out(&rows, min_kept),
        })
        .collect()
}

/// Puts the calibrated thresholds into a config's `llm.min_margin`; a
/// situation with too few labels keeps the value there (or its absence).
pub fn apply(cal: &[Calibration], min_margin: &mut BTreeMap<String, f32>) {
    for c in cal {
        if let Some(th) = c.threshold {
            min_margin.insert(c.situation.clone(), th);
        }
    }
}

/// A calibrated threshold in the results' words: "never" (the rules always),
/// the margin, or "too few labels" (the configured `llm.min_margin` stays).
fn threshold_words(threshold: Option<f32>) -> String {
    match threshold {
        None => "too few labels".to_string(),
        Some(t) if t >= hybridnav_config::MARGIN_NEVER => "never".to_string(),
        Some(t) => format!("{t:.2}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::oracle::{Candidate, OracleLabel};

    fn calibrate(records: &[DecisionRecord], min_kept: usize, s: &[Situation], anytime: &[String]) -> Vec<Calibration> {
        calibrate_by(records, min_kept, s, anytime, ModelScore::Content, Rule::InSample)
    }

    fn rec(margin: Option<f32>, rules_score: f32, model_score: f32) -> DecisionRecord {
        let c = |a: &str, s: f32| Candidate { advice: a.into(), answer: a.into(), score: s, good: true };
        let best = rules_score.max(model_score);
        DecisionRecord {
            trigger_id: 1,
            situation: "high_risk_avoidance".into(),
            sim_us: 0,
            episode: 0,
            rules: None,
            answer: None,
            answer_source: None,
            applied: "llm".into(),
            applied_advice: None,
            overrode_rules: false,
            horizon: None,
            good: None,
            score: None,
            end: None,
            rules_advice: Some("left".into()),
            model_advice: Some(if model_score == rules_score { "left".into() } else { "right".into() }),
            oracle: Some(OracleLabel {
                candidates: vec![c("left", rules_score), c("right", model_score)],
                best: String::new(),
                best_score: best,
                no_advice_score: 0.0,
                tolerance: 0.1,
                model_delivered: None,
            }),
            model_margin: margin,
            fallback_reason: None,
            worker_us: None,
            trigger: None,
            map: None,
        }
    }

    #[test]
    fn the_threshold_keeps_the_confident_overrides_that_helped() {
        // Confident overrides helped, unsure ones hurt: θ between them.
        let rs = vec![
            rec(Some(3.0), 0.0, 2.0),
            rec(Some(2.5), 0.0, 1.0),
            rec(Some(0.5), 0.0, -4.0),
            rec(Some(0.2), 1.0, 1.0),
        ];
        let c = &calibrate(&rs, 1, &[], &[])[0];
        assert_eq!((c.threshold, c.kept, c.overrides, c.overrides_helped), (Some(2.5), 2, 3, 2));
        assert!((c.kept_gain - 3.0).abs() < 1e-6);
        // Overrides that never helped: the rules always answer.
        let rs = vec![rec(Some(3.0), 1.0, 0.0), rec(Some(1.0), 2.0, -1.0)];
        assert_eq!(calibrate(&rs, 1, &[], &[])[0].threshold, Some(MARGIN_NEVER));
        // Generated answers (no margin): all or nothing by their gain.
        assert_eq!(calibrate(&[rec(None, 0.0, 1.0), rec(None, 0.0, 0.8)], 1, &[], &[])[0].threshold, Some(0.0));
        assert_eq!(calibrate(&[rec(None, 1.0, 0.0)], 1, &[], &[])[0].threshold, Some(MARGIN_NEVER));
    }

    /// A threshold whose kept decisions gained in total but within their own
    /// spread is the pick of the noise: the rules answer (run 9's high-risk
    /// calibration, docs/experiment.md).
    #[test]
    fn a_gain_within_its_own_noise_keeps_the_rules() {
        // Five kept overrides, +0.25 in all, two of them losing big.
        let noisy = vec![
            rec(Some(3.0), 0.0, 2.0),
            rec(Some(2.9), 0.0, 2.0),
            rec(Some(2.8), 2.0, 0.0),
            rec(Some(2.7), 2.0, 0.25),
            rec(Some(2.6), 0.0, 0.0),
            rec(Some(0.5), 3.0, 0.0),
        ];
        let c = &calibrate(&noisy, 5, &[], &[])[0];
        assert_eq!((c.threshold, c.kept), (Some(MARGIN_NEVER), 0), "{c:?}");
        // The same total, from steady gains, is kept — judged on the kept
        // decisions, not on the unsure loser below them.
        let mut steady: Vec<_> = [3.0, 2.9, 2.8, 2.7, 2.6].iter().map(|m| rec(Some(*m), 0.0, 0.05)).collect();
        steady.push(rec(Some(0.1), 3.0, 0.0));
        let c = &calibrate(&steady, 5, &[], &[])[0];
        assert_eq!((c.threshold, c.kept), (Some(2.6), 5), "{c:?}");
        // Generated answers: the same rule for all or nothing.
        let generated: Vec<_> = [2.0, 2.0, -2.0, -1.75, 0.0].iter().map(|g| rec(None, 0.0, *g)).collect();
        assert_eq!(calibrate(&generated, 5, &[], &[])[0].threshold, Some(MARGIN_NEVER));
        assert!(!clearly_gains(&[1.0]), "one decision is no evidence");
        assert!(clearly_gains(&[1.0, 1.1, 0.9]));
    }

    /// Scored as delivered, a model whose answers are better in content but
    /// come too late to help is given no situation; records without a
    /// delivered score are not labels then.
    #[test]
    fn the_model_scored_as_the_robot_got_it_loses_what_its_latency_cost() {
        let late = |g: f32| {
            let mut r = rec(None, 0.0, 1.0 + g);
            if let Some(o) = r.oracle.as_mut() {
                o.model_delivered = Some(-0.5 + g);
            }
            r
        };
        let rs: Vec<_> = [0.0, 0.1, -0.1, 0.2, 0.05].into_iter().map(late).collect();
        assert_eq!(calibrate(&rs, 5, &[], &[])[0].threshold, Some(0.0), "content alone: the model gains");
        let c = &calibrate_by(&rs, 5, &[], &[], ModelScore::Delivered, Rule::InSample)[0];
        assert_eq!((c.threshold, c.decisions), (Some(MARGIN_NEVER), 5), "{c:?}");
        assert!(c.mean_gain < -0.4, "{c:?}");
        let unlabelled: Vec<_> = (0..5).map(|_| rec(None, 0.0, 1.0)).collect();
        let c = &calibrate_by(&unlabelled, 5, &[], &[], ModelScore::Delivered, Rule::InSample)[0];
        assert_eq!((c.threshold, c.decisions), (None, 0), "no delivered score, no label: {c:?}");
    }

    /// Too few labels decide nothing, either way: a situation with fewer than
    /// `min_kept` labelled decisions (gains or losses) gets no threshold, and
    /// one the cell may ask in but never labelled gets a row that says so.
    #[test]
    fn too_few_labels_leave_the_configured_margin() {
        let gained = [rec(None, 0.0, 1.0), rec(None, 0.0, 2.0)];
        let lost = [rec(Some(3.0), 1.0, 0.0), rec(Some(1.0), 2.0, -1.0)];
        assert_eq!(calibrate(&gained, 2, &[], &[])[0].threshold, Some(0.0));
        assert_eq!(calibrate(&lost, 2, &[], &[])[0].threshold, Some(MARGIN_NEVER));
        assert_eq!(calibrate(&gained, 3, &[], &[])[0].threshold, None);
        assert_eq!(calibrate(&lost, 3, &[], &[])[0].threshold, None);
        let cal = calibrate(&gained, 2, &[Situation::DeadlockResolution, Situation::HighRiskAvoidance], &[]);
        let rows: Vec<(&str, usize, Option<f32>)> =
            cal.iter().map(|c| (c.situation.as_str(), c.decisions, c.threshold)).collect();
        assert_eq!(rows, [("deadlock_resolution", 0, None), ("high_risk_avoidance", 2, Some(0.0))]);
        // Applied to a config: the calibrated one replaced, the other as configured.
        let mut m =
            BTreeMap::from([("deadlock_resolution".to_string(), 0.5), ("high_risk_avoidance".to_string(), 9.0)]);
        apply(&cal, &mut m);
        assert_eq!(
            m,
            BTreeMap::from([("deadlock_resolution".to_string(), 0.5), ("high_risk_avoidance".to_string(), 0.0)])
        );
        let mut empty = BTreeMap::new();
        apply(&cal, &mut empty);
        assert_eq!(empty.keys().collect::<Vec<_>>(), ["high_risk_avoidance"], "no prior: the model answers");
    }

    /// A request the model answered too late: the deadline passed first.
    fn late(situation: &str, reason: &str) -> DecisionRecord {
        let mut r = rec(None, 0.0, 0.0);
        (r.situation, r.model_advice, r.fallback_reason) = (situation.into(), None, Some(reason.into()));
        r
    }

    /// A situation that waits for the model, where the model missed its
    /// deadline on most requests, is decided for the rules even with too few
    /// labels: each miss held the rules' answer back. With anytime advice,
    /// or with too few misses, or as many answers in time, the prior stays.
    #[test]
    fn a_model_too_slow_to_be_judged_gives_way_where_the_robot_waits_for_it() {
        let q = "q_table_enhancement";
        let mut rs: Vec<_> = (0..4).map(|_| late(q, "deadline")).collect();
        rs.push(late(q, "expired"));
        let mut in_time = rec(None, 0.0, 1.0);
        in_time.situation = q.into();
        rs.push(in_time.clone());
        let c = &calibrate(&rs, 5, &[], &[])[0];
        assert_eq!((c.decisions, c.in_time, c.late, c.too_slow), (1, 1, 5, true), "{c:?}");
        assert_eq!(c.threshold, Some(MARGIN_NEVER));
        assert_eq!(c.threshold_words(), "never (late 5 of 6)");
        let mut m = BTreeMap::new();
        apply(&calibrate(&rs, 5, &[], &[]), &mut m);
        assert_eq!(m.get(q), Some(&MARGIN_NEVER));
        // Anytime: the rules answered at once, the misses cost nothing.
        let c = &calibrate(&rs, 5, &[], &[q.to_string()])[0];
        assert_eq!((c.threshold, c.too_slow, c.threshold_words().as_str()), (None, false, "too few labels"));
        // Four misses are too few; five misses against five in time are not most.
        assert_eq!(calibrate(&rs[1..], 5, &[], &[])[0].threshold, None);
        let mut even = rs.clone();
        even.extend((0..4).map(|_| {
            let mut r = in_time.clone();
            r.oracle = None;
            r
        }));
        let c = &calibrate(&even, 5, &[], &[])[0];
        assert_eq!((c.in_time, c.late, c.threshold), (5, 5, None), "{c:?}");
        // Misses alone, no label at all and the situation not listed: a row.
        let c = &calibrate(&rs[..5], 5, &[], &[])[0];
        assert_eq!((c.situation.as_str(), c.decisions, c.too_slow), (q, 0, true), "{c:?}");
        // Other fallbacks (the margin, no model) are not misses.
        let margin: Vec<_> = (0..6).map(|_| late(q, "margin")).collect();
        let c = &calibrate(&margin, 5, &[Situation::QTableEnhancement], &[])[0];
        assert_eq!((c.late, c.threshold), (0, None), "{c:?}");
    }

    /// `rec` on the training map `map`.
    fn on(map: &str, margin: f32, gain: f32) -> DecisionRecord {
        DecisionRecord { map: Some(map.into()), ..rec(Some(margin), 0.0, gain) }
    }

    /// A threshold whose gain comes from one training map, while the
    /// decisions it keeps on every other map lose, is chosen in sample and
    /// refused by the leave-one-map-out rule: without that map, the others
    /// choose nothing or keep their losers.
    #[test]
    fn a_threshold_that_gains_only_on_the_map_it_was_chosen_on_gives_way_to_the_rules() {
        let mut rs: Vec<_> = [3.0, 2.95, 2.9, 2.85, 2.8, 2.75].iter().map(|m| on("a", *m, 1.0)).collect();
        for map in ["b", "c", "d"] {
            rs.extend([on(map, 2.99, -0.5), on(map, 2.78, -0.5)]);
        }
        let in_sample = &calibrate_by(&rs, 5, &[], &[], ModelScore::Content, Rule::InSample)[0];
        assert_eq!((in_sample.threshold, in_sample.kept, in_sample.held_out), (Some(2.8), 8, None), "{in_sample:?}");
        let c = &calibrate_by(&rs, 5, &[], &[], ModelScore::Content, Rule::LeaveOneMapOut)[0];
        assert_eq!((c.threshold, c.kept), (Some(MARGIN_NEVER), 0), "{c:?}");
        assert_eq!(c.held_out, Some(HeldOut { maps: 4, kept: 3, gain: -1.5, gains: false }));
        assert_eq!(c.threshold_words(), "never (held out -1.50 on 3)");
        let mut m = BTreeMap::new();
        apply(std::slice::from_ref(c), &mut m);
        assert_eq!(m.get("high_risk_avoidance"), Some(&MARGIN_NEVER));
    }

    /// Gains that hold on every map survive the rule: the threshold is the
    /// in-sample one. A threshold that keeps nothing is not tested.
    #[test]
    fn a_gain_on_every_training_map_keeps_its_threshold_out_of_sample() {
        let mut rs = Vec::new();
        for map in ["a", "b", "c", "d"] {
            rs.extend([on(map, 2.0, 0.9), on(map, 2.5, 1.1), on(map, 0.5, -1.0)]);
        }
        let in_sample = &calibrate_by(&rs, 5, &[], &[], ModelScore::Content, Rule::InSample)[0];
        let c = &calibrate_by(&rs, 5, &[], &[], ModelScore::Content, Rule::LeaveOneMapOut)[0];
        assert_eq!((c.threshold, c.kept), (in_sample.threshold, in_sample.kept));
        assert_eq!((c.threshold, c.kept), (Some(2.0), 8), "{c:?}");
        let h = c.held_out.expect("tested");
        assert_eq!((h.maps, h.kept, h.gains), (4, 8, true), "{h:?}");
        assert_eq!(c.threshold_words(), "2.00");
        let losers: Vec<_> = ["a", "b", "c"].iter().flat_map(|m| [on(m, 2.0, -1.0), on(m, 1.0, -0.5)]).collect();
        let c = &calibrate_by(&losers, 5, &[], &[], ModelScore::Content, Rule::LeaveOneMapOut)[0];
        assert_eq!((c.threshold, c.held_out), (Some(MARGIN_NEVER), None), "{c:?}");
    }

    /// Records without a map (files of runs that did not name it) fold by
    /// the run segment: trigger ids restart at 1 with every map.
    #[test]
    fn records_without_a_map_fold_where_their_trigger_ids_restart() {
        let ids = [1, 2, 5, 1, 3, 1, 1];
        let mut rs: Vec<_> = ids.iter().map(|id| DecisionRecord { trigger_id: *id, ..rec(None, 0.0, 1.0) }).collect();
        rs[4].map = Some("barn_1".into());
        let keys = fold_keys(&rs);
        assert_eq!(
            keys,
            ["segment 0", "segment 0", "segment 0", "segment 1", "barn_1", "segment 2", "segment 3"].map(String::from)
        );
    }

    /// Answer by answer: one kind of override that gains on every map is
    /// found under a margin that keeps nothing, another that gains on one
    /// map only is found in sample and refused out of it; a kind with too
    /// few decisions, or where the model agreed with the rules, gets no row.
    #[test]
    fn overrides_are_judged_answer_by_answer_on_the_maps_they_were_not_chosen_on() {
        let with = |mut r: DecisionRecord, model: &str| {
            r.model_advice = Some(model.into());
            if let Some(o) = r.oracle.as_mut() {
                o.candidates[1].advice = model.into();
            }
            r
        };
        let mut rs = Vec::new();
        for map in ["a", "b", "c", "d"] {
            rs.extend([on(map, 0.1, 0.8), on(map, 0.2, 1.2)].map(|r| with(r, "stop")));
            rs.extend([on(map, 3.0, -4.0), on(map, 2.9, -5.0)].map(|r| with(r, "forward")));
        }
        rs.extend((0..6).map(|i| with(on("a", 1.0, 1.0 + i as f32 * 0.1), "right")));
        rs.extend([on("b", 1.0, -1.0), on("c", 1.0, -1.0)].map(|r| with(r, "right")));
        rs.extend((0..4).map(|_| with(on("a", 1.0, 5.0), "forward,left")));
        rs.extend((0..6).map(|_| with(on("b", 1.0, 0.0), "left")));
        let pairs = by_answer(&rs, 5, ModelScore::Content);
        let got: Vec<(&str, usize, bool, usize, bool)> = pairs
            .iter()
            .map(|p| (p.model.as_str(), p.decisions, p.in_sample, p.held_out.kept, p.held_out.gains))
            .collect();
        assert_eq!(got, [("forward", 8, false, 0, false), ("right", 8, true, 2, false), ("stop", 8, true, 8, true)]);
        assert!(pairs.iter().all(|p| p.rules == "left" && p.situation == "high_risk_avoidance"));
        let margin = &calibrate_by(&rs, 5, &[], &[], ModelScore::Content, Rule::LeaveOneMapOut)[0];
        assert_eq!(margin.threshold, Some(MARGIN_NEVER), "by margin the confident losers hide the gain: {margin:?}");
    }
}
