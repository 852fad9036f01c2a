//! # prompt-builder — from a trigger to a prompt request
//!
//! Owns the prompt of every request and the situations of the RAG store. On
//! each Trigger from the bus it retrieves the `prompt.retrieval_k` most similar
//! past situations (with what was advised and whether it worked), renders the
//! situation's prompt (`hybridnav-advice`: fixed prefix + variable tail) and its
//! grammar, and publishes a prompt request whose deadline is the trigger's
//! arrival at serial-ingress plus `prompt.deadline_ms`. Only then does it record
//! the situation in the store, so the SQLite write (an fsync) is off the
//! latency path. On each correction request from the feedback-evaluator it
//! renders the refinement prompt, whose grammar excludes the action that failed.
//!
//! The store failing (locked, disk full, unwritable) never stops prompts: the
//! failure is counted and logged, and the service reports itself degraded.

use anyhow::Context;
use clap::Parser;
use hybridnav_advice::{Example, Grammar, correction_prompt_with, grammar, parse, prompt_with};
use hybridnav_bus::{
    Bus, BusCorrection, BusMcuStatus, BusTrigger, PromptHeader, PromptPublisher, Stamp, Subscriber, now_ns, topic,
};
use hybridnav_config::Config;
use hybridnav_protocol::{Outcome, Trigger};
use hybridnav_rag::{RagError, Store, StoreOptions};
use hybridnav_service::{Every, Health, Shutdown, init_logging, load_config, state};
use iceoryx2::prelude::CallbackProgression;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tracing::{debug, error, info, warn};

/// Command line.
#[derive(Parser, Debug)]
#[command(version, about = "hybridnav prompt-builder: trigger -> prompt request, with RAG retrieval")]
struct Cli {
    /// Configuration file (TOML); defaults apply without one.
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Default, Debug)]
struct Counters {
    triggers: u64,
    corrections: u64,
    prompts: u64,
    invalid: u64,
    examples: u64,
    store_writes: u64,
    store_errors: u64,
    store_busy: u64,
    store_full: u64,
    publish_errors: u64,
    retrieve_us_max: u64,
}

struct Builder {
    cfg: Config,
    prompts: PromptPublisher,
    store: Option<Store>,
    store_retry: Every,
    boot_id: u32,
    counters: Counters,
}

fn ms_now() -> i64 {
    (now_ns() / 1_000_000) as i64
}

impl Builder {
    fn open_store(cfg: &Config) -> Result<Store, RagError> {
        let opts = StoreOptions::from_config(&cfg.rag, true);
        Store::open(Path::new(&cfg.rag.path), opts)
    }

    fn ensure_store(&mut self) {
        if self.store.is_none() && self.store_retry.ready() {
            match Self::open_store(&self.cfg) {
                Ok(s) => {
                    info!(path = %self.cfg.rag.path, "RAG store open");
                    self.store = Some(s);
                }
                Err(e) => {
                    warn!(path = %self.cfg.rag.path, error = %e, "RAG store unavailable; prompts go without retrieval")
                }
            }
        }
    }

    fn count_store_error(&mut self, e: &RagError, what: &str) {
        self.counters.store_errors += 1;
        if e.is_busy() {
            self.counters.store_busy += 1;
        }
        if e.is_disk_full() {
            self.counters.store_full += 1;
        }
        warn!(error = %e, what, "RAG store write failed");
    }

    fn examples(&mut self, t: &Trigger) -> Vec<Example> {
        let Some(store) = self.store.as_ref() else { return Vec::new() };
        let started = Instant::now();
        let r = store.retrieve(t, self.cfg.prompt.retrieval_k);
        self.counters.retrieve_us_max = self.counters.retrieve_us_max.max(started.elapsed().as_micros() as u64);
        match r {
            Ok(v) => {
                self.counters.examples += v.len() as u64;
                v.into_iter()
                    .map(|r| Example { summary: r.summary, answer: r.answer, effective: r.effective })
                    .collect()
            }
            Err(e) => {
                warn!(error = %e, "retrieval failed");
                Vec::new()
            }
        }
    }

    fn publish(&mut self, bt: &BusTrigger, round: u8, p: &hybridnav_advice::Prompt, g: &Grammar, origin_ns: u64) {
        let header = PromptHeader {
            deadline_ns: origin_ns + self.cfg.prompt.deadline_ms * 1_000_000,
            trigger: *bt,
            round,
            priority: bt.situation,
            ..PromptHeader::default()
        };
        match self.prompts.publish(header, p.prefix.len(), &p.text(), &g.prefill, &g.rest, origin_ns) {
            Ok(_) => self.counters.prompts += 1,
            Err(e) => {
                self.counters.publish_errors += 1;
                error!(error = %e, trigger = bt.id, "prompt request not published");
            }
        }
    }

    fn on_trigger(&mut self, stamp: &Stamp, bt: &BusTrigger) {
        self.counters.triggers += 1;
        let t = match Trigger::try_from(bt) {
            Ok(t) => t,
            Err(e) => {
                self.counters.invalid += 1;
                warn!(error = %e, "malformed trigger on the bus");
                return;
            }
        };
        let origin = if stamp.origin_ns == 0 { now_ns() } else { stamp.origin_ns };
        let examples = self.examples(&t);
        let p = prompt_with(&t, &examples, self.cfg.prompt.facts);
        let g = grammar(&t, None);
        self.publish(bt, 0, &p, &g, origin);
        debug!(id = t.id, situation = t.situation().name(), examples = examples.len(), "prompt published");
        if let Some(store) = self.store.as_mut() {
            match store.insert_situation(&t, self.boot_id, ms_now()) {
                Ok(_) => self.counters.store_writes += 1,
                Err(e) => self.count_store_error(&e, "situation"),
            }
        }
    }

    fn on_correction(&mut self, c: &BusCorrection) {
        self.counters.corrections += 1;
        let t = match Trigger::try_from(&c.trigger) {
            Ok(t) => t,
            Err(e) => {
                self.counters.invalid += 1;
                warn!(error = %e, "malformed correction request on the bus");
                return;
            }
        };
        let previous = c.advice.answer();
        let exclude = parse(&t, previous).ok().and_then(|a| a.first_action());
        let outcome = Outcome::from(&c.outcome);
        let examples = self.examples(&t);
        let p = correction_prompt_with(&t, previous, &outcome, &examples, self.cfg.prompt.facts);
        let g = grammar(&t, exclude);
        self.publish(&c.trigger, c.round, &p, &g, now_ns());
        debug!(id = t.id, round = c.round, "correction prompt published");
    }

    fn counters(&self) -> [(&'static str, u64); 11] {
        let c = &self.counters;
        [
            ("triggers", c.triggers),
            ("corrections", c.corrections),
            ("prompts", c.prompts),
            ("invalid", c.invalid),
            ("examples", c.examples),
            ("store_writes", c.store_writes),
            ("store_errors", c.store_errors),
            ("store_busy", c.store_busy),
            ("store_full", c.store_full),
            ("publish_errors", c.publish_errors),
            ("retrieve_us_max", c.retrieve_us_max),
        ]
    }
}

fn run(cfg: Config) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let bus = Bus::open("prompt-builder", &cfg.bus).context("cannot join the bus")?;
    let triggers: Subscriber<topic::Trigger> = bus.subscriber()?;
    let corrections: Subscriber<topic::Correction> = bus.subscriber()?;
    let mcu: Subscriber<topic::Mcu> = bus.subscriber()?;
    let mut health = Health::new(&bus, "prompt-builder", Duration::from_millis(cfg.bus.heartbeat_ms))?;
    let mut b = Builder {
        prompts: bus.prompt_publisher()?,
        store: None,
        store_retry: Every::new(Duration::from_secs(30)),
        boot_id: 0,
        counters: Counters::default(),
        cfg,
    };
    b.ensure_store();
    let ws = bus.waitset()?;
    let _g1 = ws.attach_notification(triggers.listener()).map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
    let _g2 = ws.attach_notification(corrections.listener()).map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
    let _g3 = ws.attach_notification(mcu.listener()).map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
    info!(namespace = %b.cfg.bus.namespace, store = %b.cfg.rag.path, "prompt-builder starting");
    while !shutdown.requested() {
        let timeout = health.until_due().max(Duration::from_millis(1));
        if let Err(e) = ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout) {
            warn!(error = ?e, "waitset");
        }
        // Whatever woke us, drain everything: cheap, and no event can be missed.
        let mut bad = 0u64;
        mcu.drain(|_, s: &BusMcuStatus| {
            if s.kind == 0 {
                b.boot_id = s.boot_id;
            }
        })
        .unwrap_or_else(|_| {
            bad += 1;
            0
        });
        let mut pending_triggers = Vec::new();
        triggers.drain(|st, t| pending_triggers.push((*st, *t))).unwrap_or_else(|_| {
            bad += 1;
            0
        });
        for (st, t) in &pending_triggers {
            b.on_trigger(st, t);
        }
        let mut pending_corrections = Vec::new();
        corrections.drain(|_, c| pending_corrections.push(*c)).unwrap_or_else(|_| {
            bad += 1;
            0
        });
        for c in &pending_corrections {
            b.on_correction(c);
        }
        if bad > 0 {
            warn!(bad, "bus receive failed");
        }
        b.ensure_store();
        if health.due() {
            let s = if b.store.is_some() && b.counters.store_errors == 0 { state::OK } else { state::DEGRADED };
            let mut c = b.counters().to_vec();
            c.push(("bus_lost", triggers.lost() + corrections.lost()));
            health.beat(s, &c);
        }
    }
    info!("prompt-builder stopping");
    health.beat(state::STOPPING, &b.counters());
    Ok(())
}

fn main() -> anyhow::Result<()> {
    hybridnav_service::private_files();
    let cli = Cli::parse();
    let (cfg, source) = load_config(cli.config.as_deref())?;
    init_logging(&cfg.log, "prompt-builder");
    tracing::info!(config = %source, "configuration");
    let r = run(cfg);
    if let Err(e) = &r {
        error!(error = format!("{e:#}"), "prompt-builder failed");
    }
    r
}
