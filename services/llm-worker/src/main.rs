//! # llm-worker — prompt requests in, grammar-valid advice out, on time
//!
//! Owns the local language model. `llm-worker [run]` loads the GGUF model of
//! `[llm]` (SmolLM2-135M-Instruct by default; any llama.cpp model by path),
//! subscribes to prompt requests and publishes one Advice for each:
//!
//! * the model's answer, generated under the request's GBNF grammar, parsed and
//!   validated by `hybridnav-advice` — when it is valid and in time;
//! * otherwise the rule-based fallback's, marked `fallback` and counted by
//!   reason: expired before the model could start, deadline missed, no model
//!   (missing/corrupt file or `llm.fallback_only`), invalid answer, model error.
//!
//! Requests are served by priority (HighRiskAvoidance first) from a queue; one
//! inference thread runs the model, the main thread serves the bus. A request
//! of a situation calibrated to "never the model" skips the queue: the main
//! thread answers it with the rules as it arrives (`llm.never_waits`). While the
//! queue is empty the inference thread warms the KV cache of every prompt
//! prefix, so that requests evaluate only their tail.
//!
//! `llm-worker tokens` prints the token counts of every prompt template with the
//! configured model; `llm-worker bench` measures advice latency (HDR histogram).

use anyhow::Context;
use clap::{Parser, Subcommand};
use hybridnav_advice::{SYSTEM_PROMPT, prefixes, samples};
use hybridnav_bus::{Bus, BusAdvice, FallbackReason, PromptHeader, PromptRequest, Publisher, topic};
use hybridnav_config::{Choice, Config, LlmConfig};
use hybridnav_protocol::{Policy, Situation};
use hybridnav_service::{Health, Shutdown, init_logging, load_config, rss_kb, state};
use iceoryx2::prelude::CallbackProgression;
use llm_worker::engine::{Engine, EngineConfig, LlamaEngine, Warmed};
use llm_worker::worker::{self, Decision, Job, Queue, decide};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tracing::{debug, error, info, warn};

/// Command line.
#[derive(Parser, Debug)]
#[command(version, about = "hybridnav llm-worker: prompt requests -> advice, with a deadline and a fallback")]
struct Cli {
    /// Configuration file (TOML); defaults apply without one.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Serve prompt requests from the bus (the default).
    Run,
    /// Print the token counts of every prompt template with the configured model.
    Tokens,
    /// Measure advice latency with the configured model on sample requests.
    Bench {
        /// Requests to time (cycling through every situation and policy).
        #[arg(long, default_value_t = 200)]
        requests: usize,
        /// Deadline per request, ms.
        #[arg(long, default_value_t = 800)]
        deadline_ms: u64,
        /// Write the figures as JSON here.
        #[arg(long)]
        report_json: Option<PathBuf>,
        /// Only this situation (snake_case name, e.g. deadlock_resolution).
        #[arg(long)]
        situation: Option<String>,
    },
}

/// `model_state`: the model is loaded and answers (0, the default, while it loads).
const MODEL_LOADED: u64 = 1;
/// `model_state`: no model (missing, corrupt or `llm.fallback_only`): the
/// fallback answers everything.
const MODEL_UNAVAILABLE: u64 = 2;

/// Whether a request of a situation calibrated to "never the model" is
/// answered by the rules as it arrives (`llm.never_waits`, checked by
/// [`worker::calibrated_away`]): while the model is loaded or still loading —
/// the answer is the rules' either way, and a queued request would wait for
/// the load (seconds on a Pi with a larger model) or for the model's work on
/// another request. Without a model (`model_state` [`MODEL_UNAVAILABLE`], or
/// `llm.fallback_only` before the inference thread has said so) it queues:
/// the queue answers at once then, with the reason `no_model`.
fn answers_on_arrival(model_state: u64, fallback_only: bool) -> bool {
    !fallback_only && model_state != MODEL_UNAVAILABLE
}

/// Counters shared by the two threads.
#[derive(Default)]
struct Stats {
    requests: AtomicU64,
    llm: AtomicU64,
    expired: AtomicU64,
    deadline: AtomicU64,
    no_model: AtomicU64,
    invalid: AtomicU64,
    model_error: AtomicU64,
    margin: AtomicU64,
    provisional: AtomicU64,
    bad_requests: AtomicU64,
    publish_errors: AtomicU64,
    queue_max: AtomicU64,
    model_ms_max: AtomicU64,
    prefix_hits: AtomicU64,
    prefix_misses: AtomicU64,
    /// Requests the model finished before their deadline (an evaluation the
    /// deadline cut, or one that finished after it, returns no generation).
    model_runs: AtomicU64,
    /// Tokens of the rendered prompts of those runs, since start.
    prompt_tokens: AtomicU64,
    /// Of which evaluated (not restored from a cached prefix).
    evaluated_tokens: AtomicU64,
    /// Tokens generated.
    generated_tokens: AtomicU64,
    /// Time those runs spent in the model (evaluation and generation), µs.
    model_us: AtomicU64,
    /// Model answers dropped because the deadline had answered their request.
    late: AtomicU64,
    /// 0 loading, [`MODEL_LOADED`], or [`MODEL_UNAVAILABLE`] (the fallback answers everything).
    model_state: AtomicU64,
    warm_prefixes: AtomicU64,
    /// Of `warm_prefixes`, those loaded from the prefix cache on disk.
    warm_restored: AtomicU64,
}

impl Stats {
    fn count(&self, reason: FallbackReason) {
        let c = match reason {
            FallbackReason::None => &self.llm,
            FallbackReason::Expired => &self.expired,
            FallbackReason::Deadline => &self.deadline,
            FallbackReason::NoModel => &self.no_model,
            FallbackReason::Invalid => &self.invalid,
            FallbackReason::ModelError => &self.model_error,
            FallbackReason::Margin => &self.margin,
            FallbackReason::Anytime => &self.provisional,
        };
        c.fetch_add(1, Ordering::Relaxed);
    }

    fn fallbacks(&self) -> u64 {
        [&self.expired, &self.deadline, &self.no_model, &self.invalid, &self.model_error, &self.margin]
            .iter()
            .map(|c| c.load(Ordering::Relaxed))
            .sum()
    }

    /// The engine's prefix lookups so far.
    fn prefix_lookups(&self, e: &LlamaEngine) {
        self.prefix_hits.store(e.hits, Ordering::Relaxed);
        self.prefix_misses.store(e.misses, Ordering::Relaxed);
    }

    fn snapshot(&self) -> Vec<(&'static str, u64)> {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        vec![
            ("requests", g(&self.requests)),
            ("llm", g(&self.llm)),
            ("fallbacks", self.fallbacks()),
            ("fb_expired", g(&self.expired)),
            ("fb_deadline", g(&self.deadline)),
            ("fb_no_model", g(&self.no_model)),
            ("fb_invalid", g(&self.invalid)),
            ("fb_model_error", g(&self.model_error)),
            ("fb_margin", g(&self.margin)),
            ("provisional", g(&self.provisional)),
            ("bad_requests", g(&self.bad_requests)),
            ("publish_errors", g(&self.publish_errors)),
            ("queue_max", g(&self.queue_max)),
            ("model_ms_max", g(&self.model_ms_max)),
            ("prefix_hits", g(&self.prefix_hits)),
            ("prefix_misses", g(&self.prefix_misses)),
            ("model_runs", g(&self.model_runs)),
            ("prompt_tokens", g(&self.prompt_tokens)),
            ("evaluated_tokens", g(&self.evaluated_tokens)),
            ("generated_tokens", g(&self.generated_tokens)),
            ("model_us", g(&self.model_us)),
            ("late_dropped", g(&self.late)),
            ("model_state", g(&self.model_state)),
            ("warm_prefixes", g(&self.warm_prefixes)),
            ("warm_restored", g(&self.warm_restored)),
            ("rss_kb", rss_kb()),
        ]
    }
}

fn engine_config(cfg: &LlmConfig) -> EngineConfig {
    EngineConfig {
        threads: cfg.threads,
        context: cfg.context,
        max_tokens: cfg.max_tokens,
        lora: (!cfg.lora.is_empty()).then(|| (PathBuf::from(&cfg.lora), cfg.lora_scale)),
        prefix_cache: (!cfg.prefix_cache.is_empty()).then(|| PathBuf::from(&cfg.prefix_cache)),
        prefix_cache_mb: cfg.prefix_cache_mb,
        walk: cfg.choice == Choice::Walk,
    }
}

/// Loads the model, or explains in the log why the fallback will answer.
fn load_engine(cfg: &LlmConfig) -> Option<LlamaEngine> {
    if cfg.fallback_only {
        info!("llm.fallback_only: every request is answered by the fallback");
        return None;
    }
    let started = Instant::now();
    match LlamaEngine::load(Path::new(&cfg.model), SYSTEM_PROMPT, engine_config(cfg)) {
        Ok(e) => {
            info!(model = %cfg.model, lora = %cfg.lora, ms = started.elapsed().as_millis() as u64, "model loaded");
            Some(e)
        }
        Err(e) => {
            error!(model = %cfg.model, error = %e, "model unavailable; the fallback answers every request");
            None
        }
    }
}

/// Advice ids: unique per worker run (seeded from the clock, so a restarted
/// worker does not reuse the ids of the last run).
fn advice_ids() -> Arc<AtomicU64> {
    let seed = (hybridnav_bus::now_ns() / 1_000_000) as u32 & 0x7fff_0000;
    Arc::new(AtomicU64::new(u64::from(seed) + 1))
}

/// The next advice id.
fn next_id(ids: &AtomicU64) -> u32 {
    ids.fetch_add(1, Ordering::Relaxed) as u32
}

fn publish(p: &mut Publisher<topic::Advice>, job: &Job, d: &Decision, stats: &Stats) {
    let situation = Situation::from_index(usize::from(job.req.header.trigger.situation))
        .unwrap_or(Situation::NavigationOptimization);
    let mut b = BusAdvice::new(&d.advice, situation, &d.answer, d.reason);
    b.margin = d.margin.unwrap_or(f32::NAN);
    if let Some(g) = &d.generation {
        b.model_us = g.elapsed.as_micros() as u32;
        stats.model_ms_max.fetch_max(g.elapsed.as_millis() as u64, Ordering::Relaxed);
    }
    b.queue_us = job.received.elapsed().as_micros() as u32;
    stats.count(d.reason);
    if let Err(e) = p.publish(&b, job.req.header.stamp.origin_ns) {
        stats.publish_errors.fetch_add(1, Ordering::Relaxed);
        error!(error = %e, trigger = b.trigger_id, "advice not published");
    }
    if let Some(r) = &d.rejected {
        debug!(trigger = b.trigger_id, rejected = %r, "model answer rejected");
    }
    debug!(
        trigger = b.trigger_id,
        situation = situation.name(),
        source = d.advice.source.name(),
        reason = d.reason.name(),
        answer = %d.answer,
        "advice"
    );
}

/// Publishes a job's decision; counts a request whose trigger did not decode
/// (no decision) instead. Returns whether there was one.
fn answer(p: &mut Publisher<topic::Advice>, job: &Job, d: Option<Decision>, stats: &Stats) -> bool {
    match d {
        Some(d) => {
            publish(p, job, &d, stats);
            true
        }
        None => {
            stats.bad_requests.fetch_add(1, Ordering::Relaxed);
            false
        }
    }
}

/// The inference thread: pops jobs by priority, decides, publishes; warms
/// prefixes while idle.
fn inference(
    bus_cfg: hybridnav_config::BusConfig,
    llm: LlmConfig,
    queue: Arc<Queue>,
    stats: Arc<Stats>,
    ids: Arc<AtomicU64>,
    shutdown: Shutdown,
) -> anyhow::Result<()> {
    let bus = Bus::open("llm-worker-inference", &bus_cfg).context("inference thread cannot join the bus")?;
    let mut advice: Publisher<topic::Advice> = bus.publisher()?;
    let mut engine = load_engine(&llm);
    stats.model_state.store(if engine.is_some() { MODEL_LOADED } else { MODEL_UNAVAILABLE }, Ordering::Relaxed);
    let rules_delay = Duration::from_millis(llm.rules_delay_ms);
    let mut to_warm: Vec<String> = prefixes().into_iter().map(|(_, _, _, p)| p).collect();
    while !shutdown.requested() {
        let idle = if to_warm.is_empty() || engine.is_none() { Duration::from_millis(100) } else { Duration::ZERO };
        let Some(job) = queue.pop(idle) else {
            if let Some(e) = engine.as_mut()
                && let Some(p) = to_warm.pop()
            {
                match e.warm(&p) {
                    Ok(w) => {
                        stats.warm_prefixes.fetch_add(1, Ordering::Relaxed);
                        if w == Warmed::Restored {
                            stats.warm_restored.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Err(err) => warn!(error = %err, "prefix warm-up failed"),
                }
                stats.prefix_lookups(e);
            }
            continue;
        };
        let id = next_id(&ids);
        if engine.is_none() && !rules_delay.is_zero() {
            // The rules at the model's latency (llm.rules_delay_ms): an ablation.
            if let Some(left) = (job.received + rules_delay).checked_duration_since(Instant::now()) {
                std::thread::sleep(left);
            }
        }
        if engine.is_some() {
            queue.begin(&job);
        }
        let d = decide(engine.as_mut().map(|e| e as &mut dyn Engine), &job.req, &llm, id);
        if let Some(e) = engine.as_ref() {
            stats.prefix_lookups(e);
        }
        if let Some(g) = d.as_ref().and_then(|d| d.generation.as_ref()) {
            stats.model_runs.fetch_add(1, Ordering::Relaxed);
            stats.prompt_tokens.fetch_add(g.prompt_tokens as u64, Ordering::Relaxed);
            stats.evaluated_tokens.fetch_add(g.prompt_tokens.saturating_sub(g.cached_tokens) as u64, Ordering::Relaxed);
            stats.generated_tokens.fetch_add(g.generated as u64, Ordering::Relaxed);
            stats.model_us.fetch_add(g.elapsed.as_micros() as u64, Ordering::Relaxed);
        }
        if queue.end() {
            // The bus thread answered it with the rules at its deadline.
            stats.late.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        if !answer(&mut advice, &job, d, &stats) {
            warn!("prompt request with a malformed trigger dropped");
        }
    }
    Ok(())
}

/// Whether a request gets a provisional rules answer first (`llm.anytime`):
/// first answers of the listed situations, unless the rules answer anyway.
fn anytime(cfg: &LlmConfig, req: &PromptRequest) -> bool {
    req.header.round == 0
        && !cfg.fallback_only
        && Situation::from_index(usize::from(req.header.trigger.situation)).is_some_and(|s| cfg.is_anytime(s))
}

fn run(cfg: Config) -> anyhow::Result<()> {
    let shutdown = Shutdown::install()?;
    let bus = Bus::open("llm-worker", &cfg.bus).context("cannot join the bus")?;
    let prompts = bus.prompt_subscriber()?;
    let mut advice: Publisher<topic::Advice> = bus.publisher()?;
    let mut health = Health::new(&bus, "llm-worker", Duration::from_millis(cfg.bus.heartbeat_ms))?;
    let queue = Arc::new(Queue::default());
    let stats = Arc::new(Stats::default());
    let ids = advice_ids();
    let margin = Duration::from_millis(cfg.llm.deadline_margin_ms);
    let thread = {
        let (b, l, q, s, i, sd) =
            (cfg.bus.clone(), cfg.llm.clone(), queue.clone(), stats.clone(), ids.clone(), shutdown.clone());
        std::thread::Builder::new().name("inference".into()).spawn(move || {
            let r = inference(b, l, q, s, i, sd.clone());
            if let Err(e) = &r {
                error!(error = format!("{e:#}"), "inference thread failed");
                sd.request();
            }
            r
        })?
    };
    let ws = bus.waitset()?;
    let _g = ws.attach_notification(prompts.listener()).map_err(|e| anyhow::anyhow!("waitset: {e:?}"))?;
    info!(namespace = %cfg.bus.namespace, model = %cfg.llm.model, "llm-worker starting");
    let mut seq = 0u64;
    while !shutdown.requested() {
        // While requests wait or the model works, wake often enough to answer
        // the ones that expire.
        let idle = queue.is_empty() && !queue.busy();
        let cap = if idle { Duration::from_millis(250) } else { Duration::from_millis(10) };
        let timeout = health.until_due().clamp(Duration::from_millis(1), cap);
        if let Err(e) = ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout) {
            warn!(error = ?e, "waitset");
        }
        if let Some(job) = queue.take_overdue(margin) {
            let id = next_id(&ids);
            answer(&mut advice, &job, worker::overdue(&job.req, &cfg.llm, id), &stats);
        }
        for job in queue.take_expired(margin) {
            let id = next_id(&ids);
            answer(&mut advice, &job, decide(None, &job.req, &cfg.llm, id), &stats);
        }
        match prompts.drain() {
            Ok(reqs) => {
                for req in reqs {
                    stats.requests.fetch_add(1, Ordering::Relaxed);
                    let mut job = Job { req, received: Instant::now(), seq };
                    seq += 1;
                    if worker::deadline_of(&job.req, margin).is_none() {
                        // Already too late: the fallback answers now, the queue never sees it.
                        let id = next_id(&ids);
                        answer(&mut advice, &job, decide(None, &job.req, &cfg.llm, id), &stats);
                        continue;
                    }
                    if answers_on_arrival(stats.model_state.load(Ordering::Relaxed), cfg.llm.fallback_only)
                        && let Some(d) = worker::calibrated_away(&job.req, &cfg.llm, || next_id(&ids))
                    {
                        // The rules answer this situation anyway (llm.never_waits): now, not
                        // after the model's work on another request or its loading.
                        answer(&mut advice, &job, Some(d), &stats);
                        continue;
                    }
                    if anytime(&cfg.llm, &job.req) {
                        // The rules answer now; the model's answer follows as the final one.
                        let id = next_id(&ids);
                        if let Some(d) = worker::provisional(&job.req, &cfg.llm, id) {
                            publish(&mut advice, &job, &d, &stats);
                            if cfg.llm.final_within_ttl {
                                job.cap_deadline(Duration::from_millis(u64::from(d.advice.ttl_ms)));
                            }
                        }
                    }
                    let n = queue.push(job) as u64;
                    stats.queue_max.fetch_max(n, Ordering::Relaxed);
                }
            }
            Err(e) => warn!(error = %e, "prompt receive failed"),
        }
        if health.due() {
            let degraded = stats.no_model.load(Ordering::Relaxed) > 0 || cfg.llm.fallback_only;
            let mut c = stats.snapshot();
            c.push(("bus_lost", prompts.lost()));
            health.beat(if degraded { state::DEGRADED } else { state::OK }, &c);
        }
    }
    info!("llm-worker stopping");
    queue.close();
    let _ = thread.join();
    health.beat(state::STOPPING, &stats.snapshot());
    Ok(())
}

/// The configured model without the prefix cache, for the diagnostics
/// (`tokens`, `bench`): they neither read nor cut back the cache, and the
/// bench's "cold prefix" means evaluated, not loaded from disk.
fn engine_without_cache(cfg: &LlmConfig) -> anyhow::Result<LlamaEngine> {
    let ec = EngineConfig { prefix_cache: None, ..engine_config(cfg) };
    LlamaEngine::load(Path::new(&cfg.model), SYSTEM_PROMPT, ec).map_err(|e| anyhow::anyhow!("{e}"))
}

fn tokens(cfg: &Config) -> anyhow::Result<()> {
    let engine = engine_without_cache(&cfg.llm)?;
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    writeln!(out, "model: {}", cfg.llm.model)?;
    writeln!(out, "| situation | policy | prompt | prefix tokens | tail tokens (sample, no retrieval) |")?;
    writeln!(out, "|---|---|---|---|---|")?;
    for policy in [Policy::QLearning, Policy::Dqn] {
        for t in samples::all(policy) {
            let p = hybridnav_advice::prompt(&t, &[]);
            let (np, nt) = engine.token_counts(&p.prefix, &p.tail);
            writeln!(out, "| {} | {} | first | {np} | {nt} |", t.situation().name(), policy.name())?;
            let o = hybridnav_protocol::Outcome {
                advice_id: 1,
                trigger_id: t.id,
                reward_before: 0.1,
                reward_after: -0.1,
                refused: false,
                steps_active: 40,
                t_us: 0,
            };
            let answer = hybridnav_advice::fallback(&t).text();
            let c = hybridnav_advice::correction_prompt(&t, &answer, &o, &[]);
            let (np, nt) = engine.token_counts(&c.prefix, &c.tail);
            writeln!(out, "| {} | {} | correction | {np} | {nt} |", t.situation().name(), policy.name())?;
        }
    }
    Ok(())
}

fn bench(
    cfg: &Config,
    requests: usize,
    deadline_ms: u64,
    report: Option<&Path>,
    only: Option<&str>,
) -> anyhow::Result<()> {
    let load = Instant::now();
    let mut engine = engine_without_cache(&cfg.llm)?;
    let load_ms = load.elapsed().as_millis();
    let triggers: Vec<_> = [Policy::QLearning, Policy::Dqn]
        .into_iter()
        .flat_map(samples::all)
        .filter(|t| only.is_none_or(|s| t.situation().name() == s))
        .collect();
    if triggers.is_empty() {
        anyhow::bail!("no sample trigger of situation {only:?}");
    }
    let b = bench_requests(&mut engine, &triggers, &cfg.llm, requests, deadline_ms)?;
    println!(
        "model {} | threads {} | load {load_ms} ms | {} requests, deadline {deadline_ms} ms",
        cfg.llm.model, cfg.llm.threads, requests
    );
    print_bench(&b, requests);
    if let Some(path) = report {
        let json = bench_report(&cfg.llm, requests, deadline_ms, &b, rss_kb());
        std::fs::write(path, format!("{json}\n")).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// What `bench` measured: answer latency with a warm and a cold prefix, µs,
/// the answers by reason, and tokens summed over the requests (prompt,
/// evaluated, generated).
struct Bench {
    warm: hdrhistogram::Histogram<u64>,
    cold: hdrhistogram::Histogram<u64>,
    reasons: std::collections::BTreeMap<&'static str, u64>,
    tokens: (usize, usize, usize),
}

/// Answers `requests` sample triggers, cycling over `triggers`, each moved a
/// little, timing every answer.
fn bench_requests(
    engine: &mut LlamaEngine,
    triggers: &[hybridnav_protocol::Trigger],
    llm: &LlmConfig,
    requests: usize,
    deadline_ms: u64,
) -> anyhow::Result<Bench> {
    let mut b = Bench {
        warm: hdrhistogram::Histogram::new(3)?,
        cold: hdrhistogram::Histogram::new(3)?,
        reasons: Default::default(),
        tokens: (0, 0, 0),
    };
    let mut rng = oorandom::Rand32::new(3);
    for i in 0..requests {
        // The sample moved a little each time, as a robot's readings are: the
        // engine reuses a tail's start that repeats, not a whole prompt.
        let t = &samples::varied(&triggers[i % triggers.len()], || rng.rand_float());
        let p = hybridnav_advice::prompt(t, &[]);
        let header = PromptHeader {
            deadline_ns: hybridnav_bus::now_ns() + deadline_ms * 1_000_000,
            trigger: (t).into(),
            priority: t.situation() as u8,
            prefix_len: p.prefix.len() as u32,
            ..PromptHeader::default()
        };
        let g = hybridnav_advice::grammar(t, None);
        let req = PromptRequest { header, prompt: p.text(), prefill: g.prefill, grammar: g.rest };
        let was_warm = engine.is_warm(&p.prefix);
        let started = Instant::now();
        let d = decide(Some(engine), &req, llm, i as u32).context("sample trigger does not decode")?;
        let us = started.elapsed().as_micros() as u64;
        if was_warm {
            b.warm.record(us)?
        } else {
            b.cold.record(us)?
        };
        *b.reasons.entry(d.reason.name()).or_default() += 1;
        if let Some(g) = &d.generation {
            b.tokens.0 += g.prompt_tokens;
            b.tokens.1 += g.prompt_tokens - g.cached_tokens;
            b.tokens.2 += g.generated;
        }
    }
    Ok(b)
}

/// The latency lines (ms) and the answers and tokens line.
fn print_bench(b: &Bench, requests: usize) {
    let q = |h: &hdrhistogram::Histogram<u64>, p: f64| h.value_at_quantile(p) as f64 / 1000.0;
    for (name, h) in [("warm prefix", &b.warm), ("cold prefix", &b.cold)] {
        if h.is_empty() {
            continue;
        }
        println!(
            "{name}: n={} p50={:.1} ms p90={:.1} ms p99={:.1} ms max={:.1} ms",
            h.len(),
            q(h, 0.5),
            q(h, 0.9),
            q(h, 0.99),
            h.max() as f64 / 1000.0
        );
    }
    let n = requests.max(1) as f64;
    println!(
        "answers: {:?}; mean tokens per request: prompt {:.0} (evaluated {:.0}), generated {:.1}; rss {} MiB",
        b.reasons,
        b.tokens.0 as f64 / n,
        b.tokens.1 as f64 / n,
        b.tokens.2 as f64 / n,
        rss_kb() / 1024
    );
}

/// `bench --report-json`'s JSON: the model, threads, requests, deadline, warm and
/// cold latency (count, p50, p90, p99, max, µs), answers by reason, RSS
/// (keys as before serde_json wrote it; serde_json sorts them).
fn bench_report(llm: &LlmConfig, requests: usize, deadline_ms: u64, b: &Bench, rss_kb: u64) -> serde_json::Value {
    let hist = |h: &hdrhistogram::Histogram<u64>| {
        serde_json::json!({
            "count": h.len(),
            "p50": h.value_at_quantile(0.5),
            "p90": h.value_at_quantile(0.9),
            "p99": h.value_at_quantile(0.99),
            "max": h.max(),
        })
    };
    serde_json::json!({
        "model": llm.model,
        "threads": llm.threads,
        "requests": requests,
        "deadline_ms": deadline_ms,
        "warm_us": hist(&b.warm),
        "cold_us": hist(&b.cold),
        "answers": b.reasons,
        "rss_kb": rss_kb,
    })
}

/// KV snapshots (3–10 MB each) get mappings of their own, so that a freed
/// one leaves no resident hole ([`hybridnav_service::map_large_blocks`], set
/// first thing in `main`, before any thread starts).
const MAPPED_BLOCK_BYTES: usize = 1 << 20;

fn main() -> anyhow::Result<()> {
    hybridnav_service::private_files();
    let mapped = hybridnav_service::map_large_blocks(MAPPED_BLOCK_BYTES);
    let cli = Cli::parse();
    let (cfg, source) = load_config(cli.config.as_deref())?;
    init_logging(&cfg.log, "llm-worker");
    tracing::info!(config = %source, mapped_large_blocks = mapped, "configuration");
    let r = match cli.command.unwrap_or(Command::Run) {
        Command::Run => run(cfg),
        Command::Tokens => tokens(&cfg),
        Command::Bench { requests, deadline_ms, report_json, situation } => {
            bench(&cfg, requests, deadline_ms, report_json.as_deref(), situation.as_deref())
        }
    };
    if let Err(e) = &r {
        error!(error = format!("{e:#}"), "llm-worker failed");
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_calibrated_away_skips_the_queue_while_the_model_loads_but_not_without_a_model() {
        assert!(answers_on_arrival(0, false), "loading: the rules answer now, not after the load");
        assert!(answers_on_arrival(MODEL_LOADED, false));
        assert!(!answers_on_arrival(MODEL_UNAVAILABLE, false), "no model: the queue answers no_model");
        assert!(!answers_on_arrival(0, true), "fallback_only: no_model, even before the thread has said so");
    }

    #[test]
    fn the_bench_report_is_json_whatever_the_model_path_holds() {
        let mut b = Bench {
            warm: hdrhistogram::Histogram::new(3).unwrap(),
            cold: hdrhistogram::Histogram::new(3).unwrap(),
            reasons: [("model", 2), ("deadline", 1)].into_iter().collect(),
            tokens: (0, 0, 0),
        };
        b.warm.record(180_000).unwrap();
        b.warm.record(220_000).unwrap();
        let llm = LlmConfig { model: r#"models/a "quoted" \ name.gguf"#.into(), ..LlmConfig::default() };
        let text = bench_report(&llm, 3, 800, &b, 4096).to_string();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["model"], r#"models/a "quoted" \ name.gguf"#);
        assert_eq!(v["requests"], 3);
        assert_eq!(v["deadline_ms"], 800);
        assert_eq!(v["warm_us"]["count"], 2);
        assert_eq!(v["cold_us"]["count"], 0);
        assert_eq!(v["answers"]["deadline"], 1);
        assert_eq!(v["rss_kb"], 4096);
        assert!(v["warm_us"]["p99"].as_u64().unwrap() >= 219_000);
    }
}
