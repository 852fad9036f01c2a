//! The advice oracle: at a trigger, fork the world and the controller and try
//! every answer.
//!
//! For each candidate the trigger admits ([`hybridnav_advice::candidates`]:
//! each shield-allowed action, each escape sequence, each parameter direction,
//! each speed) — and for "no advice at all" — a copy of the world (same seed,
//! same movers, the same future sensor noise) and of the controller (same
//! table, ε, windows, open horizons) runs on: the candidate is handed to the
//! controller `delay_ms` after the trigger, the local policy drives
//! afterwards, and the decision function stays quiet. The controller's own
//! Horizon frame for that trigger is the rollout's result, scored by
//! [`hybridnav_firmware::horizon::score`] (the horizon's return) and labelled
//! by [`hybridnav_firmware::horizon::label`] — the same measurement the MCU
//! sends for the real advice.
//!
//! The best-scoring candidate is the oracle's answer; every candidate within
//! `tolerance` of it is an acceptable one ("agrees with the oracle"); a
//! candidate's regret is the best score minus its own. All candidates arrive
//! at the same moment, so the oracle ranks content; what latency costs is
//! measured by the experiment's ablations (rules delayed by the model's
//! latency) and, for a trigger the model answered, by one more rollout of
//! what the controller actually received for it, each advice at the step it
//! arrived ([`OracleLabel::model_delivered`]: in anytime situations the
//! rules' provisional answer first, then the model's, late by its latency).

use crate::decisions::describe;
use hybridnav_advice::{Answer, candidates, to_advice};
use hybridnav_firmware::horizon::{LabelRules, label, score};
use hybridnav_firmware::{Controller, MotorCommand};
use hybridnav_protocol::{Advice, AdviceSource, Horizon, Message, Trigger, encode_to_vec};
use hybridnav_sim::World;
use serde::{Deserialize, Serialize};

/// How the oracle rolls out.
#[derive(Debug, Clone, Copy)]
pub struct OracleOptions {
    /// When a candidate reaches the controller after the trigger, ms (rounded
    /// up to a 10 ms step; at least the next step).
    pub delay_ms: u64,
    /// Candidates within this of the best score are acceptable.
    pub tolerance: f32,
}

impl Default for OracleOptions {
    fn default() -> Self {
        Self { delay_ms: 10, tolerance: 0.1 }
    }
}

/// One candidate's rollout.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Candidate {
    /// What it asks ([`describe`] of its advice).
    pub advice: String,
    /// The answer as the model would write it.
    pub answer: String,
    /// Its horizon's return.
    pub score: f32,
    /// Its horizon's label.
    pub good: bool,
}

/// The oracle's verdict on one trigger.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct OracleLabel {
    /// Every candidate, in [`candidates`] order.
    pub candidates: Vec<Candidate>,
    /// The best one's advice.
    pub best: String,
    /// Its score.
    pub best_score: f32,
    /// The score with no advice at all (the local policy alone).
    pub no_advice_score: f32,
    /// The acceptance tolerance used.
    pub tolerance: f32,
    /// Where the model answered this trigger: the horizon's return of what the
    /// controller received for it, each advice at the step it arrived — the
    /// model's answer as the robot got it. Compared with the rules'
    /// candidate (delivered at `delay_ms`, as the rules' answers arrive) it
    /// charges the model its latency (`loadgen experiment
    /// --calibration-score delivered`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_delivered: Option<f32>,
}

impl OracleLabel {
    /// The regret of an advice (by [`describe`]), if it is a candidate.
    pub fn regret(&self, advice: &str) -> Option<f32> {
        self.candidates.iter().find(|c| c.advice == advice).map(|c| self.best_score - c.score)
    }
}

/// Advice ids of rollouts: far from the worker's (which start at the clock's
/// low bits), and never 0 (which a Horizon uses for "no advice").
const ROLLOUT_ADVICE_ID: u32 = 0xfff0_0000;

/// When an advice handed over `delay_ms` after a trigger at `now_us` reaches
/// the controller: the step at or after it, at least the next one.
pub fn delivery_us(now_us: u64, delay_ms: u64) -> u64 {
    now_us + delay_ms.max(10).div_ceil(10) * 10_000
}

/// Runs one rollout: `ctl` and `world` as they were right after the step that
/// sent trigger `trigger_id` at `now_us`, whose motor command `motor` is still
/// to be driven; each of `deliveries` (simulated time, µs; wire bytes), in
/// time order, reaches the controller at the first step at or after its time.
pub fn rollout(
    mut ctl: Controller,
    mut world: World,
    motor: MotorCommand,
    now_us: u64,
    deliveries: &[(u64, &[u8])],
    trigger_id: u32,
) -> Option<Horizon> {
    ctl.set_assistance(false);
    let find = |frames: &[u8]| {
        let mut d: hybridnav_protocol::Decoder = hybridnav_protocol::Decoder::new();
        d.feed(frames).find_map(|r| match r {
            Ok(Message::Horizon(h)) if h.trigger_id == trigger_id => Some(h),
            _ => None,
        })
    };
    let mut pending = deliveries;
    let mut t = now_us;
    let mut motor = motor;
    // Enough steps for the longest horizon, with a margin.
    for _ in 0..(u64::from(ctl.config().advice.horizon_ms) / 10 + 20) {
        let res = world.step(motor, 0.01);
        if let Some(end) = res.end() {
            return find(ctl.end_episode(end, t));
        }
        t += 10_000;
        while let Some(((at, bytes), rest)) = pending.split_first()
            && t >= *at
        {
            ctl.receive(bytes);
            pending = rest;
        }
        let readings = world.sense();
        let out = ctl.step(&readings, t);
        if let Some(h) = find(out.frames) {
            return Some(h);
        }
        motor = out.motor;
    }
    None
}

/// The horizon's return of what the controller received for `trigger_id`
/// (`deliveries`: the step each advice reached it, its bytes), rolled out
/// from the trigger's fork as [`label_trigger`] rolls out a candidate.
pub fn delivered_score(
    ctl: &Controller,
    world: &World,
    motor: MotorCommand,
    now_us: u64,
    trigger_id: u32,
    deliveries: &[(u64, Vec<u8>)],
) -> Option<f32> {
    let d: Vec<(u64, &[u8])> = deliveries.iter().map(|(t, b)| (*t, b.as_slice())).collect();
    rollout(ctl.clone(), world.clone(), motor, now_us, &d, trigger_id).map(|h| score(&h))
}

/// Where a trigger's rollouts start: the controller right after the step
/// that sent it, the world before it moved, that step's motor command, its
/// time.
#[derive(Clone, Copy)]
struct At<'a> {
    ctl: &'a Controller,
    world: &'a World,
    motor: MotorCommand,
    now_us: u64,
}

/// Every candidate answer to `trigger` rolled out from `from` (see the
/// module docs), with the advice each was handed over as.
fn rollouts(from: At<'_>, trigger: &Trigger, opts: &OracleOptions) -> Option<Vec<(Candidate, Advice)>> {
    let At { ctl, world, motor, now_us } = from;
    let rules = LabelRules::default();
    let at = delivery_us(now_us, opts.delay_ms);
    let mut out = Vec::new();
    for (i, a) in candidates(trigger).iter().enumerate() {
        let advice = to_advice(trigger, a, ROLLOUT_ADVICE_ID + i as u32, 0, AdviceSource::Llm);
        let bytes = encode_to_vec(&Message::Advice(advice.clone())).ok()?;
        let Some(h) = rollout(ctl.clone(), world.clone(), motor, now_us, &[(at, &bytes)], trigger.id) else {
            continue;
        };
        let c = Candidate { advice: describe(&advice), answer: a.text(), score: score(&h), good: label(&h, &rules) };
        out.push((c, advice));
    }
    Some(out)
}

/// Rolls out every candidate answer to `trigger` (see the module docs).
pub fn label_trigger(
    ctl: &Controller,
    world: &World,
    motor: MotorCommand,
    now_us: u64,
    trigger: &Trigger,
    opts: &OracleOptions,
) -> Option<OracleLabel> {
    let none = rollout(ctl.clone(), world.clone(), motor, now_us, &[], trigger.id)?;
    let from = At { ctl, world, motor, now_us };
    let out: Vec<Candidate> = rollouts(from, trigger, opts)?.into_iter().map(|c| c.0).collect();
    let best = out.iter().max_by(|a, b| a.score.total_cmp(&b.score))?.clone();
    Some(OracleLabel {
        candidates: out,
        best: best.advice,
        best_score: best.score,
        no_advice_score: score(&none),
        tolerance: opts.tolerance,
        model_delivered: None,
    })
}

/// The oracle as the advisor (`loadgen sim --oracle-advisor`): the advice of
/// the candidate whose rollout scores best, under the advice id `id`. It
/// has seen the next seconds of this world (the movers, the sensor noise), so
/// no advisor on the Pi can answer better with these triggers, candidates
/// and shield; what the robot gains from it is the most that advice can
/// add. `None` where no candidate rolls out.
pub fn best_advice(
    ctl: &Controller,
    world: &World,
    motor: MotorCommand,
    now_us: u64,
    trigger: &Trigger,
    id: u32,
) -> Option<Advice> {
    let out = rollouts(At { ctl, world, motor, now_us }, trigger, &OracleOptions::default())?;
    let (_, best) = out.into_iter().max_by(|a, b| a.0.score.total_cmp(&b.0.score))?;
    Some(Advice { advice_id: id, ..best })
}

/// The advice the rule-based advisor with the settings `rules`
/// (`llm.rules_speed`, `llm.rules_deadlock_steps`) gives to `t`, as
/// [`describe`] writes it.
pub fn rules_advice(t: &Trigger, rules: &hybridnav_advice::Rules) -> String {
    let a: Answer = hybridnav_advice::fallback_with(t, rules);
    describe(&to_advice(t, &a, 1, 0, AdviceSource::Fallback))
}

/// A markdown table per situation of oracle-labelled decision records
/// (`--decisions` files): agreement with the oracle (share within tolerance
/// of the best, Wilson 95 %) and mean regret (Student-t 95 %) of the rules'
/// answer, the model's (where it gave one) and what was driven, and what an
/// answer is worth at best over no advice.
pub fn table(records: &[crate::decisions::DecisionRecord]) -> String {
    use crate::decisions::{Judged, summarize};
    use std::fmt::Write;
    let j = |x: &Judged| -> String {
        match (&x.agreement, &x.regret) {
            (Some(a), Some(r)) => {
                let ci = |e: &hybridnav_sim::metrics::Estimate, pct: bool| match e.ci95 {
                    Some((lo, hi)) if pct => format!(" [{:.0}–{:.0}]", lo * 100.0, hi * 100.0),
                    Some((lo, hi)) => format!(" [{lo:.2}, {hi:.2}]"),
                    None => String::new(),
                };
                format!("{} · {:.0}%{} · {:.2}{}", x.n, a.value * 100.0, ci(a, true), r.value, ci(r, false))
            }
            _ => "–".into(),
        }
    };
    let mut md = String::from(
        "| situation | labelled | rules: n · agree · regret | model: n · agree · regret | driven: n · agree · regret | best − no advice |\n|---|---|---|---|---|---|\n",
    );
    for (situation, s) in summarize(records) {
        let Some(o) = s.oracle else { continue };
        let value = o.value_of_advice.map_or("–".into(), |v| format!("{:.2}", v.value));
        let _ = writeln!(
            md,
            "| {situation} | {} | {} | {} | {} | {value} |",
            o.labelled,
            j(&o.rules),
            j(&o.model),
            j(&o.applied)
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;
    use hybridnav_firmware::config::ControllerConfig;
    use hybridnav_firmware::{PolicyKind, Readings};
    use hybridnav_protocol::Situation;
    use hybridnav_sim::map::Cell;
    use hybridnav_sim::{OccupancyGrid, Point, Pose, Scenario, WorldConfig};
    use std::sync::Arc;

    /// A 4 m × 4 m room, free but for a wall across x = 1.0 m from y = −2 to
    /// y = 0.25 m: the robot at the origin faces the wall (0.29 m to its
    /// face, inside the shield's Close band after a few steps) with the left
    /// (positive y) open beyond y = 0.25 m.
    fn wall_ahead_left_open() -> Arc<OccupancyGrid> {
        let res = 0.05;
        let (w, h) = (80usize, 80usize);
        let mut cells = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let (wx, wy) = (-2.0 + (x as f64 + 0.5) * res, -2.0 + (y as f64 + 0.5) * res);
                let wall = (0.35..0.45).contains(&wx) && wy < 0.15;
                let border = x == 0 || y == 0 || x == w - 1 || y == h - 1;
                cells.push(if wall || border { Cell::Occupied } else { Cell::Free });
            }
        }
        Arc::new(OccupancyGrid::from_cells(w, h, res, Point::new(-2.0, -2.0), cells).unwrap())
    }

    #[test]
    fn with_a_wall_ahead_and_the_left_open_turning_left_beats_driving_forward() {
        let grid = wall_ahead_left_open();
        let goal = Point::new(1.5, 0.0);
        let mut world =
            World::with_config(grid, Pose::new(0.0, 0.0, 0.0), goal, Scenario::Static, 3, WorldConfig::default())
                .unwrap();
        let mut cfg = ControllerConfig::default();
        cfg.decision.situation_enabled = [false; 7];
        cfg.decision.situation_enabled[Situation::NavigationOptimization.index()] = true;
        cfg.decision.navigation_margin = 1.0;
        cfg.decision.cooldown_ms = [0; 7];
        let mut ctl = Controller::new(cfg, PolicyKind::QLearning, 3);
        ctl.set_epsilon(0.0);
        // Drive (greedy on an empty table: forward) until the navigation trigger
        // fires with the wall within Medium range.
        let mut t = 0u64;
        let (trigger, motor) = loop {
            t += 10_000;
            assert!(t < 20_000_000, "no trigger");
            let r: Readings = world.sense();
            let out = ctl.step(&r, t);
            let motor = out.motor;
            let trig = {
                let mut d: hybridnav_protocol::Decoder = hybridnav_protocol::Decoder::new();
                d.feed(out.frames).find_map(|r| match r {
                    Ok(Message::Trigger(tr)) => Some(tr),
                    _ => None,
                })
            };
            if let Some(tr) = trig {
                break (tr, motor);
            }
            world.step(motor, 0.01);
        };
        let l = label_trigger(&ctl, &world, motor, t, &trigger, &OracleOptions::default()).unwrap();
        let s = |a: &str| l.candidates.iter().find(|c| c.advice == a).map(|c| c.score).unwrap();
        assert!(s("left") > s("forward"), "{l:#?}");
        assert!(s("left") > s("right"), "{l:#?}");
        assert_eq!(l.regret("left"), Some(l.best_score - s("left")));
        assert!(l.candidates.iter().find(|c| c.advice == "forward").is_some_and(|c| !c.good), "{l:#?}");

        // What the robot got: the same answer delivered as the oracle delivers
        // a candidate scores the same; delivered late, less.
        let left = candidates(&trigger)
            .iter()
            .map(|a| to_advice(&trigger, a, 7, 0, AdviceSource::Llm))
            .find(|a| describe(a) == "left")
            .unwrap();
        let bytes = encode_to_vec(&Message::Advice(left)).unwrap();
        let at = |ms| delivery_us(t, ms);
        let on_time = delivered_score(&ctl, &world, motor, t, trigger.id, &[(at(10), bytes.clone())]).unwrap();
        assert_eq!(on_time, s("left"));
        let late = delivered_score(&ctl, &world, motor, t, trigger.id, &[(at(1500), bytes.clone())]).unwrap();
        assert!(late < on_time, "late {late} on time {on_time}");
        let nothing = delivered_score(&ctl, &world, motor, t, trigger.id, &[]).unwrap();
        assert_eq!(nothing, l.no_advice_score);

        // The oracle as the advisor answers with the best candidate, under
        // the id it is given, and that answer delivered scores the best score.
        let best = best_advice(&ctl, &world, motor, t, &trigger, 42).unwrap();
        assert_eq!((describe(&best), best.advice_id, best.trigger_id), (l.best.clone(), 42, trigger.id));
        let bytes = encode_to_vec(&Message::Advice(best)).unwrap();
        assert_eq!(delivered_score(&ctl, &world, motor, t, trigger.id, &[(at(10), bytes)]), Some(l.best_score));
    }
}
