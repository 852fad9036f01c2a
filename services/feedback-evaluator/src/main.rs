//! # feedback-evaluator — did the advice work?
//!
//! Owns the paper's feedback loop (§4). It follows every Advice on the bus to
//! what the MCU measures for it: the Outcome (mean reward before and after,
//! stored for comparison) and the Horizon — what followed the trigger over the
//! next seconds — whose **label** (`hybridnav_firmware::horizon::label`: no
//! collision, clearance restored, the deadlock escaped, progress made, per
//! situation) says whether the advice worked. Every advice, outcome and label
//! goes into the RAG store (what later retrievals show the model, verified
//! good answers first). A condemned advice of a situation whose advice still
//! matters seconds later (Q-table, ε, α, speed) triggers a correction request
//! — the refinement prompt — to the prompt-builder, at most
//! `feedback.max_correction_rounds` per trigger; an answer the label did not
//! condemn is never corrected. Of the provisional and final advice of an
//! anytime trigger, the label goes to the one the MCU drove; the other is
//! stored unlabelled (`superseded`). Every advice is written to the store as
//! it arrives, so an outcome or horizon that comes after a restart of this
//! process is still recorded against it (`recovered`). An advice with neither
//! outcome nor horizon after `feedback.outcome_timeout_ms` is dropped from
//! memory and counted (`timed_out`).
//!
//! Every `feedback.report_every_s` it publishes (topic `dependence`) and logs
//! how dependent the robot still is on the LLM: the share of telemetry samples
//! under an active advice, triggers per minute, and the effectiveness rate.

use anyhow::Context;
use clap::Parser;
use hybridnav_bus::{
    Bus, BusAdvice, BusCorrection, BusDependence, BusHorizon, BusOutcome, BusTelemetry, BusTrigger, Publisher,
    Subscriber, now_ns, topic,
};
use hybridnav_config::{Config, Labels};
use hybridnav_firmware::horizon::{LabelRules, label};
use hybridnav_protocol::{AdviceSource, Horizon, Outcome, TelemetryFlags};
use hybridnav_rag::{RagError, Store, StoreOptions};
use hybridnav_service::{Every, Health, Shutdown, init_logging, load_config, rss_kb, state};
use iceoryx2::prelude::CallbackProgression;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tracing::{debug, error, info, warn};

/// Command line.
#[derive(Parser, Debug)]
#[command(version, about = "hybridnav feedback-evaluator: advice -> outcome -> RAG store / correction")]
struct Cli {
    /// Configuration file (TOML); defaults apply without one.
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Default, Debug)]
struct Totals {
    advice: u64,
    llm: u64,
    fallback: u64,
    measured: u64,
    effective: u64,
    labelled: u64,
    good: u64,
    superseded: u64,
    unadvised_horizons: u64,
    unknown_horizons: u64,
    recovered: u64,
    corrections: u64,
    timed_out: u64,
    unknown_outcomes: u64,
    no_trigger: u64,
    store_errors: u64,
    store_busy: u64,
    store_full: u64,
    bad_payloads: u64,
}

struct Pending {
    advice: BusAdvice,
    since: Instant,
    /// The advice row is in the store.
    stored: bool,
}

/// Samples of the current reporting window.
#[derive(Default)]
struct Window {
    telemetry: u64,
    under_advice: u64,
    triggers: u64,
}

struct Evaluator {
    cfg: Config,
    store: Option<Store>,
    store_retry: Every,
    corrections: Publisher<topic::Correction>,
    dependence: Publisher<topic::Dependence>,
    triggers: HashMap<u32, (BusTrigger, Instant)>,
    pending: HashMap<u32, Pending>,
    labels: LabelRules,
    totals: Totals,
    window: Window,
    window_start: Instant,
}

fn ms_now() -> i64 {
    (now_ns() / 1_000_000) as i64
}

impl Evaluator {
    fn ensure_store(&mut self) {
        if self.store.is_none() && self.store_retry.ready() {
            let opts = StoreOptions::from_config(&self.cfg.rag, false);
            match Store::open(Path::new(&self.cfg.rag.path), opts) {
                Ok(s) => {
                    info!(path = %self.cfg.rag.path, "RAG store open");
                    self.store = Some(s);
                }
                Err(e) => warn!(path = %self.cfg.rag.path, error = %e, "RAG store unavailable; outcomes are not kept"),
            }
        }
    }

    fn store_error(&mut self, e: &RagError) {
        self.totals.store_errors += 1;
        if e.is_busy() {
            self.totals.store_busy += 1;
        }
        if e.is_disk_full() {
            self.totals.store_full += 1;
        }
        warn!(error = %e, "RAG store write failed");
    }

    /// Writes an advice (once), with its outcome or horizon label if given.
    fn persist(&mut self, p: &mut Pending, o: Option<&Outcome>, h: Option<(&Horizon, bool)>) {
        let Some(store) = self.store.as_mut() else { return };
        let Ok(advice) = p.advice.to_protocol() else {
            self.totals.bad_payloads += 1;
            return;
        };
        let mut r = Ok(());
        if !p.stored {
            r = store.insert_advice(&advice, p.advice.answer(), ms_now()).map(|_| ());
            p.stored = r.is_ok();
        }
        if let (Ok(()), Some(o)) = (&r, o) {
            r = store.insert_outcome(o, ms_now()).map(|_| ());
        }
        if let (Ok(()), Some((h, good))) = (&r, h) {
            r = store.insert_horizon(h, good, ms_now()).map(|_| ());
        }
        if let Err(e) = r {
            self.store_error(&e);
        }
    }

    fn on_trigger(&mut self, t: &BusTrigger) {
        self.window.triggers += 1;
        self.triggers.insert(t.id, (*t, Instant::now()));
    }

    fn on_advice(&mut self, a: &BusAdvice) {
        self.totals.advice += 1;
        if a.source == AdviceSource::Fallback as u8 {
            self.totals.fallback += 1;
        } else {
            self.totals.llm += 1;
        }
        // Into the store at once (its own transaction, synchronous = FULL): an
        // outcome or horizon that arrives after a restart of this process still
        // finds its advice there.
        let mut p = Pending { advice: *a, since: Instant::now(), stored: false };
        self.persist(&mut p, None, None);
        self.pending.insert(a.advice_id, p);
    }

    /// An outcome or horizon of an advice this process does not hold (it was
    /// restarted in between): recorded against the advice the store holds.
    fn recover(&mut self, o: Option<&Outcome>, h: Option<(&Horizon, bool)>) -> bool {
        let Some(store) = self.store.as_mut() else { return false };
        let r = match (o, h) {
            (Some(o), _) => store.insert_outcome(o, ms_now()).map(|x| x.is_some()),
            (None, Some((h, good))) => store.insert_horizon(h, good, ms_now()),
            (None, None) => Ok(false),
        };
        match r {
            Ok(found) => {
                self.totals.recovered += u64::from(found);
                found
            }
            Err(e) => {
                self.store_error(&e);
                false
            }
        }
    }

    fn on_outcome(&mut self, b: &BusOutcome) {
        let o = Outcome::from(b);
        let Some(mut p) = self.pending.remove(&o.advice_id) else {
            if !self.recover(Some(&o), None) {
                self.totals.unknown_outcomes += 1;
                debug!(advice = o.advice_id, "outcome of an advice neither held nor stored");
            }
            return;
        };
        self.totals.measured += 1;
        let effective = o.reward_after > o.reward_before && !o.refused;
        if effective {
            self.totals.effective += 1;
        }
        self.persist(&mut p, Some(&o), None);
        debug!(advice = o.advice_id, before = o.reward_before, after = o.reward_after, refused = o.refused, "outcome");
        if self.cfg.feedback.labels == Labels::Reward {
            // The ablation: the reward comparison is the label, every ineffective advice is corrected.
            if !effective {
                self.correct(&p, b);
            }
            return;
        }
        // The label comes with the horizon.
        self.pending.insert(o.advice_id, p);
    }

    /// Asks for a correction of `p`, measured by `o`, if rounds remain.
    fn correct(&mut self, p: &Pending, o: &BusOutcome) {
        if p.advice.round >= self.cfg.feedback.max_correction_rounds {
            return;
        }
        let Some((trigger, _)) = self.triggers.get(&o.trigger_id) else {
            self.totals.no_trigger += 1;
            return;
        };
        let c =
            BusCorrection { trigger: *trigger, advice: p.advice, outcome: *o, round: p.advice.round + 1, _pad: [0; 7] };
        match self.corrections.publish(&c, 0) {
            Ok(_) => self.totals.corrections += 1,
            Err(e) => warn!(error = %e, "correction request not published"),
        }
    }

    fn on_horizon(&mut self, b: &BusHorizon) {
        if self.cfg.feedback.labels == Labels::Reward {
            return;
        }
        let h = match Horizon::try_from(b) {
            Ok(h) => h,
            Err(_) => {
                self.totals.bad_payloads += 1;
                return;
            }
        };
        // The advice of this trigger that the MCU did not drive is superseded.
        let others: Vec<u32> = self
            .pending
            .iter()
            .filter(|(id, p)| p.advice.trigger_id == h.trigger_id && **id != h.advice_id)
            .map(|(id, _)| *id)
            .collect();
        for id in others {
            if let Some(mut p) = self.pending.remove(&id) {
                self.totals.superseded += 1;
                self.persist(&mut p, None, None);
            }
        }
        if h.advice_id == 0 {
            self.totals.unadvised_horizons += 1;
            return;
        }
        let good = label(&h, &self.labels);
        let Some(mut p) = self.pending.remove(&h.advice_id) else {
            if !self.recover(None, Some((&h, good))) {
                self.totals.unknown_horizons += 1;
            }
            return;
        };
        self.totals.labelled += 1;
        self.totals.good += u64::from(good);
        self.persist(&mut p, None, Some((&h, good)));
        debug!(advice = h.advice_id, trigger = h.trigger_id, good, progress_mm = h.progress_mm, "horizon");
        if !hybridnav_advice::wants_correction(h.situation, good) {
            return;
        }
        let o = BusOutcome {
            t_us: 0,
            advice_id: h.advice_id,
            trigger_id: h.trigger_id,
            reward_before: 0.0,
            reward_after: h.reward,
            steps_active: 0,
            refused: 0,
            _pad: 0,
        };
        self.correct(&p, &o);
    }

    fn on_telemetry(&mut self, t: &BusTelemetry) {
        self.window.telemetry += 1;
        if t.flags & TelemetryFlags::ADVICE_ACTIVE != 0 {
            self.window.under_advice += 1;
        }
    }

    /// Gives up on advice without outcome and forgets old triggers.
    fn prune(&mut self) {
        let timeout = Duration::from_millis(self.cfg.feedback.outcome_timeout_ms);
        let expired: Vec<u32> =
            self.pending.iter().filter(|(_, p)| p.since.elapsed() > timeout).map(|(id, _)| *id).collect();
        for id in expired {
            if let Some(mut p) = self.pending.remove(&id) {
                self.totals.timed_out += 1;
                self.persist(&mut p, None, None);
            }
        }
        let keep = timeout * 3;
        self.triggers.retain(|_, (_, at)| at.elapsed() < keep);
    }

    fn report(&mut self) {
        let secs = self.window_start.elapsed().as_secs_f32().max(1e-3);
        let t = &self.totals;
        let d = BusDependence {
            advice: t.advice,
            effective: t.effective,
            llm: t.llm,
            fallback: t.fallback,
            corrections: t.corrections,
            timed_out: t.timed_out,
            advice_share: if self.window.telemetry == 0 {
                0.0
            } else {
                self.window.under_advice as f32 / self.window.telemetry as f32
            },
            triggers_per_min: self.window.triggers as f32 * 60.0 / secs,
            effectiveness: if t.labelled == 0 { 0.0 } else { t.good as f32 / t.labelled as f32 },
            window_s: secs,
        };
        if let Err(e) = self.dependence.publish(&d, 0) {
            warn!(error = %e, "dependence report not published");
        }
        if t.advice > 0 || self.window.telemetry > 0 {
            info!(
                advice_share = d.advice_share,
                triggers_per_min = d.triggers_per_min,
                effectiveness = d.effectiveness,
                advice = t.advice,
                llm = t.llm,
                fallback = t.fallback,
                corrections = t.corrections,
                "LLM dependence"
            );
        }
        self.window = Window::default();
        self.window_start = Instant::now();
    }

    fn counters(&self) -> Vec<(&'static str, u64)> {
        let t = &self.totals;
        vec![
            ("advice", t.advice),
            ("llm", t.llm),
            ("fallback", t.fallback),
            ("measured", t.measured),
            ("effective", t.effective),
            ("labelled", t.labelled),
            ("good", t.good),
            ("superseded", t.superseded),
            ("unadvised_horizons", t.unadvised_horizons),
            ("unknown_horizons", t.unknown_horizons),
            ("recovered", t.recovered),
            ("corrections", t.corrections),
            ("timed_out", t.timed_out),
            ("unknown_outcomes", t.unknown_outcomes),
            ("no_trigger", t.no_trigger),
            ("store_errors", t.store_errors),
            ("store_busy", t.store_busy),
            ("store_full", t.store_full),
            ("pending", self.pending.len() as u64),
            ("bad_payloads", t.bad_payloads),
            ("rss_kb", rss_kb()),
        ]
    }
}

/// The evaluator's subscriptions.
struct Inputs {
    advice: Subscriber<topic::Advice>,
    outcomes: Subscriber<topic::Outcome>,
    telemetry: Subscriber<topic::Telemetry>,
    triggers: Subscriber<topic::Trigger>,
    horizons: Subscriber<topic::Horizon>,
}

impl Inputs {
    fn open(bus: &Bus) -> anyhow::Result<Self> {
        Ok(Self {
            advice: bus.subscriber()?,
            outcomes: bus.subscriber()?,
            telemetry: bus.subscriber()?,
            triggers: bus.subscriber()?,
            horizons: bus.subscriber()?,
        })
    }

    /// Hands `ev` everything waiting: telemetry as it is read, then triggers
    /// before advice before outcomes before horizons, since each depends on
    /// the one before. A failed receive is logged and the rest delivered.
    fn deliver(&self, ev: &mut Evaluator) {
        let mut buf_t = Vec::new();
        let mut buf_a = Vec::new();
        let mut buf_o = Vec::new();
        let mut buf_h = Vec::new();
        let mut failed = false;
        failed |= self.triggers.drain(|_, t| buf_t.push(*t)).is_err();
        failed |= self.advice.drain(|_, a| buf_a.push(*a)).is_err();
        failed |= self.outcomes.drain(|_, o| buf_o.push(*o)).is_err();
        failed |= self.horizons.drain(|_, h| buf_h.push(*h)).is_err();
        failed |= self.telemetry.drain(|_, t| ev.on_telemetry(t)).is_err();
        if failed {
            warn!("bus receive failed");
        }
        buf_t.iter().for_each(|t| ev.on_trigger(t));
        buf_a.iter().for_each(|a| ev.on_advice(a));
        buf_o.iter().for_each(|o| ev.on_outcome(o));
        buf_h.iter().for_each(|h| ev.on_horizon(h));
    }

    /// Samples lost on every subscription.
    fn lost(&self) -> u64 {
        self.advice.lost() + self.outcomes.lost() + self.telemetry.lost() + self.triggers.lost() + self.horizons.lost()
    }
}

impl Evaluator {
    /// An evaluator with nothing seen, its store opened if it can be.
    fn new(cfg: Config, bus: &Bus) -> anyhow::Result<Self> {
        let mut ev = Evaluator {
            store: None,
            store_retry: Every::new(Duration::from_secs(30)),
            corrections: bus.publisher()?,
            dependence: bus.publisher()?,
            triggers: HashMap::new(),
            pending: HashMap::new(),
            labels: LabelRules::default(),
            totals: Totals::default(),
            window: Window::default(),
            window_start: Instant::now(),
            cfg,
        };
        ev.ensure_store();
        Ok(ev)
    }
}

fn run(cfg: Config) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let bus = Bus::open("feedback-evaluator", &cfg.bus).context("cannot join the bus")?;
    let inputs = Inputs::open(&bus)?;
    let mut health = Health::new(&bus, "feedback-evaluator", Duration::from_millis(cfg.bus.heartbeat_ms))?;
    let mut report = Every::new(Duration::from_secs(cfg.feedback.report_every_s));
    report.ready();
    let mut ev = Evaluator::new(cfg, &bus)?;
    let ws = bus.waitset()?;
    let attach = |l| ws.attach_notification(l).map_err(|e| anyhow::anyhow!("waitset: {e:?}"));
    let _g = [
        attach(inputs.advice.listener())?,
        attach(inputs.outcomes.listener())?,
        attach(inputs.telemetry.listener())?,
        attach(inputs.triggers.listener())?,
        attach(inputs.horizons.listener())?,
    ];
    info!(namespace = %ev.cfg.bus.namespace, store = %ev.cfg.rag.path, "feedback-evaluator starting");
    while !shutdown.requested() {
        let timeout = health.until_due().clamp(Duration::from_millis(1), Duration::from_millis(250));
        if let Err(e) = ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout) {
            warn!(error = ?e, "waitset");
        }
        inputs.deliver(&mut ev);
        ev.prune();
        ev.ensure_store();
        if report.ready() {
            ev.report();
        }
        if health.due() {
            let mut c = ev.counters();
            c.push(("bus_lost", inputs.lost()));
            let s = if ev.store.is_some() && ev.totals.store_errors == 0 { state::OK } else { state::DEGRADED };
            health.beat(s, &c);
        }
    }
    info!("feedback-evaluator stopping");
    health.beat(state::STOPPING, &ev.counters());
    Ok(())
}

fn main() -> anyhow::Result<()> {
    hybridnav_service::private_files();
    let cli = Cli::parse();
    let (cfg, source) = load_config(cli.config.as_deref())?;
    init_logging(&cfg.log, "feedback-evaluator");
    tracing::info!(config = %source, "configuration");
    let r = run(cfg);
    if let Err(e) = &r {
        error!(error = format!("{e:#}"), "feedback-evaluator failed");
    }
    r
}
