//! `loadgen bench-llm`: the model's answer time through the real service set
//! (`make bench-llm`, docs/benchmarks.md).
//!
//! For each model it starts the four services on a pseudo-terminal (the real
//! serial-ingress, prompt-builder with its RAG store, llm-worker, and
//! feedback-evaluator), waits until the model is loaded and every prompt
//! prefix is warm, and then plays the MCU: it writes a Trigger frame of each
//! situation in turn and times the moment the final Advice frame for it
//! comes back. The prompts are the prompt builder's, with the examples it
//! retrieves: the store is filled first with `--examples` labelled rows per
//! situation (the sample trigger with its readings varied, the rule-based
//! answer, labelled good), as `loadgen experiment` fills a cell's store from
//! training.
//!
//! Per situation and overall: trigger-to-advice p50/p90/p99/max (HDR
//! histogram, the final advice: the model's, or the rules' when the model
//! missed its deadline), the share the model answered (`model_answer_share`:
//! the worker only uses a model answer that finished before the deadline), and
//! mean tokens per model run (a request the model finished before its
//! deadline) from the llm-worker's counters (`prompt_tokens_cold`: the rendered
//! prompt; `prompt_tokens_evaluated`: what was evaluated after the cached
//! prefix; `generated_tokens`); a request its cost estimate refused at once, or
//! one cut or finished after the deadline, is no run (0 when none finished). Anytime situations also get the rules'
//! provisional answer at once; it is not what is timed.

use anyhow::{Context, bail};
use clap::Args;
use hdrhistogram::Histogram;
use hybridnav_advice::{fallback, samples};
use hybridnav_harness::{Link, Monitor, ServiceOptions, ServiceSet};
use hybridnav_protocol::{AdviceSource, Decoder, Message, Policy, Trigger, encode_to_vec};
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// `loadgen bench-llm` arguments.
#[derive(Args, Debug, Clone)]
pub struct BenchLlmArgs {
    /// A model to measure, `LABEL=PATH` (repeatable); default: the configured
    /// model as `smollm2-135m`.
    #[arg(long = "model")]
    models: Vec<String>,
    /// Requests per situation.
    #[arg(long, default_value_t = 20)]
    requests: usize,
    /// Labelled examples per situation in the store before the run.
    #[arg(long, default_value_t = 40)]
    examples: usize,
    /// Pause between requests, ms (the MCU's cooldowns space triggers too).
    #[arg(long, default_value_t = 100)]
    pause_ms: u64,
    /// The advice deadline (`prompt.deadline_ms`) for the run, ms: the 1 s
    /// budget of DESIGN.md (the service default is 800).
    #[arg(long, default_value_t = 1000)]
    deadline_ms: u64,
    /// Service config (TOML) for the services loadgen starts (the model path
    /// is replaced by each `--model`'s).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where each model's services keep their config, store and log
    /// (`DIR/LABEL/`; default: a temporary directory, removed after the run).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Where the figures go (JSON list of rows).
    #[arg(long, default_value = "out/bench-llm.json")]
    pub out: PathBuf,
}

/// One row of `out/bench-llm.json` (names are a contract: issue 11).
#[derive(Serialize, Debug, Clone, PartialEq)]
pub struct Row {
    /// The model's label, e.g. `smollm2-135m`, `tinyllama-shape`.
    pub model: String,
    /// Snake-case situation name, or `all` for the model's overall row.
    pub situation: String,
    /// Requests timed.
    pub requests: usize,
    /// Trigger-to-advice percentiles and maximum, ms.
    pub p50_ms: f64,
    /// p90.
    pub p90_ms: f64,
    /// p99.
    pub p99_ms: f64,
    /// Maximum.
    pub max_ms: f64,
    /// Share of requests whose final advice was the model's (before the deadline).
    pub model_answer_share: f64,
    /// Mean tokens of the rendered prompt.
    pub prompt_tokens_cold: f64,
    /// Mean tokens evaluated: not held in the KV cache (the prefix and the
    /// start of the tail shared with the last request of that prefix are).
    pub prompt_tokens_evaluated: f64,
    /// Mean tokens generated.
    pub generated_tokens: f64,
    /// Mean time in the model per run (evaluation and generation), ms: the
    /// rest of `p50_ms`… is the services and the bus. An addition to the
    /// issue's keys, which says why a target is missed.
    pub model_ms: f64,
}

/// The llm-worker counters a situation's tokens come from.
#[derive(Default, Clone)]
struct Tokens {
    requests: u64,
    /// Requests the model finished before their deadline (the token counts are theirs).
    runs: u64,
    prompt: u64,
    evaluated: u64,
    generated: u64,
    /// Time in the model of those runs, µs.
    model_us: u64,
    /// Why the rules answered instead (`fb_*` counters: deadline, expired, invalid…).
    fallbacks: std::collections::BTreeMap<String, u64>,
}

impl Tokens {
    fn of(c: &HashMap<String, u64>) -> Tokens {
        let g = |k: &str| c.get(k).copied().unwrap_or(0);
        Tokens {
            requests: g("requests"),
            runs: g("model_runs"),
            prompt: g("prompt_tokens"),
            evaluated: g("evaluated_tokens"),
            generated: g("generated_tokens"),
            model_us: g("model_us"),
            fallbacks: c.iter().filter(|(k, _)| k.starts_with("fb_")).map(|(k, v)| (k.clone(), *v)).collect(),
        }
    }

    fn since(&self, before: &Tokens) -> Tokens {
        let d = |a: u64, b: u64| a.saturating_sub(b);
        Tokens {
            requests: d(self.requests, before.requests),
            runs: d(self.runs, before.runs),
            prompt: d(self.prompt, before.prompt),
            evaluated: d(self.evaluated, before.evaluated),
            generated: d(self.generated, before.generated),
            model_us: d(self.model_us, before.model_us),
            fallbacks: self
                .fallbacks
                .iter()
                .map(|(k, v)| (k.clone(), d(*v, before.fallbacks.get(k).copied().unwrap_or(0))))
                .filter(|(_, v)| *v > 0)
                .collect(),
        }
    }

    fn add(&mut self, o: &Tokens) {
        self.requests += o.requests;
        self.runs += o.runs;
        self.prompt += o.prompt;
        self.evaluated += o.evaluated;
        self.generated += o.generated;
        self.model_us += o.model_us;
        for (k, v) in &o.fallbacks {
            *self.fallbacks.entry(k.clone()).or_default() += v;
        }
    }
}

/// What one situation's requests measured.
struct Measured {
    hist: Histogram<u64>,
    by_model: usize,
    tokens: Tokens,
}

/// Runs the bench; returns the rows (also written to `--out`).
pub fn run(a: &BenchLlmArgs) -> anyhow::Result<Vec<Row>> {
    let base = crate::service_config(a.config.as_deref())?;
    let models = models_of(a, &base.llm.model)?;
    let mut rows = Vec::new();
    for (label, path) in &models {
        if !path.is_file() {
            bail!("model {label}: {} does not exist (make bench-llm creates the tinyllama-shape one)", path.display());
        }
        rows.extend(bench_model(a, &base, label, path)?);
    }
    if let Some(dir) = a.out.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let json = serde_json::to_string_pretty(&rows)?;
    std::fs::write(&a.out, json + "\n").with_context(|| format!("cannot write {}", a.out.display()))?;
    Ok(rows)
}

fn models_of(a: &BenchLlmArgs, configured: &str) -> anyhow::Result<Vec<(String, PathBuf)>> {
    if a.models.is_empty() {
        return Ok(vec![("smollm2-135m".into(), PathBuf::from(configured))]);
    }
    a.models
        .iter()
        .map(|m| match m.split_once('=') {
            Some((label, path)) if !label.is_empty() && !path.is_empty() => Ok((label.into(), PathBuf::from(path))),
            _ => bail!("--model takes LABEL=PATH, not '{m}'"),
        })
        .collect()
}

/// The sample trigger of each situation (Q-learning: it uses all seven).
fn situations() -> Vec<Trigger> {
    samples::all(Policy::QLearning)
}

/// Fills the store at `path` with `n` labelled rows per situation.
fn fill_store(path: &Path, n: usize) -> anyhow::Result<usize> {
    let mut rows = Vec::new();
    let mut rng = oorandom::Rand32::new(5);
    for base in situations() {
        for k in 0..n {
            let mut t = base.clone();
            t.id = 1_000_000 + rows.len() as u32;
            t = samples::varied(&t, || rng.rand_float());
            t.episode = k as u32;
            rows.push((t.clone(), fallback(&t).text(), true));
        }
    }
    let mut store =
        hybridnav_rag::Store::open(path, hybridnav_rag::StoreOptions { index: false, ..Default::default() })
            .with_context(|| format!("cannot open {}", path.display()))?;
    Ok(store.import_labelled(&rows, 0)?)
}

fn bench_model(
    a: &BenchLlmArgs,
    base: &hybridnav_config::Config,
    label: &str,
    path: &Path,
) -> anyhow::Result<Vec<Row>> {
    let tmp = tempfile::tempdir().context("work dir")?;
    let work = match &a.work_dir {
        Some(d) => d.join(label),
        None => tmp.path().to_path_buf(),
    };
    std::fs::create_dir_all(&work).with_context(|| format!("cannot create {}", work.display()))?;
    let mut cfg = base.clone();
    cfg.llm.model = path.display().to_string();
    cfg.prompt.deadline_ms = a.deadline_ms;
    let store = work.join("rag.sqlite");
    for f in [store.clone(), work.join("rag.sqlite-wal"), work.join("rag.sqlite-shm")] {
        let _ = std::fs::remove_file(f);
    }
    let stored = fill_store(&store, a.examples)?;
    let opts = ServiceOptions::new(cfg, &work, "bench-llm");
    let load = Instant::now();
    let (set, pty) = ServiceSet::start_on_pty(&opts, Duration::from_secs(900), true)?;
    eprintln!(
        "bench-llm: {label}: services up, model loaded and prefixes warm in {:.1} s; {stored} examples stored",
        load.elapsed().as_secs_f64()
    );
    let mut link = Link::open(&pty)?;
    let mut mon = Monitor::new(&set.config, "bench-llm-mon")?;
    let wait = Duration::from_millis(set.config.prompt.deadline_ms) + Duration::from_secs(5);
    let mut all = Measured { hist: Histogram::new(3)?, by_model: 0, tokens: Tokens::default() };
    let mut rows = Vec::new();
    let mut next_id = 1;
    let mut rng = oorandom::Rand32::new(11);
    for t in situations() {
        let before = worker_tokens(&mut mon, None)?;
        let mut m = Measured { hist: Histogram::new(3)?, by_model: 0, tokens: Tokens::default() };
        for _ in 0..a.requests {
            let mut t = samples::varied(&t, || rng.rand_float());
            t.id = next_id;
            next_id += 1;
            let (elapsed, source) = ask(&mut link, &t, wait)?;
            m.hist.record(elapsed.as_micros() as u64)?;
            m.by_model += usize::from(matches!(source, AdviceSource::Llm | AdviceSource::Correction));
            std::thread::sleep(Duration::from_millis(a.pause_ms));
        }
        let after = worker_tokens(&mut mon, Some(before.requests + a.requests as u64))?;
        m.tokens = after.since(&before);
        all.hist.add(&m.hist)?;
        all.by_model += m.by_model;
        all.tokens.add(&m.tokens);
        let row = row_of(label, t.situation().name(), &m);
        eprintln!(
            "bench-llm: {label} {:<27} p50 {:>7.1} p99 {:>7.1} ms, model {:>3.0} %, {} runs: evaluated {:>5.1} of {:>5.1} tokens, {:>6.1} ms in the model, rules because {:?}",
            row.situation,
            row.p50_ms,
            row.p99_ms,
            100.0 * row.model_answer_share,
            m.tokens.runs,
            row.prompt_tokens_evaluated,
            row.prompt_tokens_cold,
            row.model_ms,
            m.tokens.fallbacks
        );
        rows.push(row);
    }
    rows.push(row_of(label, "all", &all));
    eprintln!("bench-llm: {label} all: rules because {:?}", all.tokens.fallbacks);
    drop(link);
    drop(set);
    Ok(rows)
}

fn row_of(model: &str, situation: &str, m: &Measured) -> Row {
    let q = |p: f64| m.hist.value_at_quantile(p) as f64 / 1000.0;
    let n = m.hist.len() as usize;
    let per = |x: u64| if m.tokens.runs == 0 { 0.0 } else { x as f64 / m.tokens.runs as f64 };
    Row {
        model: model.into(),
        situation: situation.into(),
        requests: n,
        p50_ms: q(0.5),
        p90_ms: q(0.9),
        p99_ms: q(0.99),
        max_ms: m.hist.max() as f64 / 1000.0,
        model_answer_share: if n == 0 { 0.0 } else { m.by_model as f64 / n as f64 },
        prompt_tokens_cold: per(m.tokens.prompt),
        prompt_tokens_evaluated: per(m.tokens.evaluated),
        generated_tokens: per(m.tokens.generated),
        model_ms: per(m.tokens.model_us) / 1000.0,
    }
}

/// Writes `t` as the MCU would and waits for its final advice (not the rules'
/// provisional one); returns the time from the write and the final's source.
fn ask(link: &mut Link, t: &Trigger, wait: Duration) -> anyhow::Result<(Duration, AdviceSource)> {
    let frame = encode_to_vec(&Message::Trigger(t.clone())).context("encode trigger")?;
    let start = Instant::now();
    link.write(&frame)?;
    let mut dec: Decoder = Decoder::new();
    while let Some(left) = wait.checked_sub(start.elapsed()) {
        let Some((at, bytes)) = link.recv(left) else { break };
        for msg in dec.feed(&bytes).flatten() {
            if let Message::Advice(adv) = msg
                && adv.trigger_id == t.id
                && adv.source != AdviceSource::Rules
            {
                return Ok((at.saturating_duration_since(start), adv.source));
            }
        }
    }
    bail!("no advice for trigger {} ({}) within {:?}", t.id, t.situation().name(), wait)
}

/// The llm-worker's token counters from its next heartbeat — once it has
/// counted `requests` requests, when given.
fn worker_tokens(mon: &mut Monitor, requests: Option<u64>) -> anyhow::Result<Tokens> {
    let started = Instant::now();
    let mut seen = None;
    while started.elapsed() < Duration::from_secs(30) {
        mon.poll(Duration::from_millis(100))?;
        let t = Tokens::of(&mon.counters("llm-worker"));
        if mon.latest.contains_key("llm-worker") && requests.is_none_or(|n| t.requests >= n) {
            return Ok(t);
        }
        seen = Some(t.requests);
    }
    bail!("the llm-worker's heartbeat did not count {requests:?} requests within 30 s (last: {seen:?})")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn models_take_label_equals_path() {
        let mut a = BenchLlmArgs {
            models: vec![],
            requests: 1,
            examples: 0,
            pause_ms: 0,
            deadline_ms: 1000,
            config: None,
            work_dir: None,
            out: PathBuf::from("x.json"),
        };
        assert_eq!(models_of(&a, "m.gguf").unwrap(), vec![("smollm2-135m".to_string(), PathBuf::from("m.gguf"))]);
        a.models = vec!["tinyllama-shape=models/t.gguf".into()];
        assert_eq!(
            models_of(&a, "m.gguf").unwrap()[0],
            ("tinyllama-shape".to_string(), PathBuf::from("models/t.gguf"))
        );
        a.models = vec!["no-path".into()];
        assert!(models_of(&a, "m.gguf").is_err());
    }

    #[test]
    fn the_store_gets_every_situation_and_retrieves_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rag.sqlite");
        assert_eq!(fill_store(&path, 3).unwrap(), 3 * 7);
        let store = hybridnav_rag::Store::open(&path, hybridnav_rag::StoreOptions::default()).unwrap();
        for t in situations() {
            assert!(!store.retrieve(&t, 2).unwrap().is_empty(), "{}", t.situation().name());
        }
    }
}
