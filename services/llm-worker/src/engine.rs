//! The model, through llama.cpp (`llama-cpp-2`), with a KV cache per prompt prefix.
//!
//! A request's user message is `prefix + tail`; the model's chat template wraps
//! it with the system prompt. The rendered text is split where the user prefix
//! ends: the part before is the same for every request of a (situation,
//! policy, correction) and its KV state is computed once, snapshotted
//! (`state_seq_get`), and restored (`state_seq_set`) when that prefix comes
//! back — or simply kept when the same prefix is asked twice in a row (with
//! `llm.prefix_cache`, the states the warm-up computes are also written to
//! disk, and the next engine loads them instead of evaluating them:
//! [`crate::prefix_store`]; a prefix a request evaluated before the warm-up
//! reached it is stored by the next start's warm-up). When
//! another prefix takes the KV, the snapshot is taken again with the last tail
//! of the prefix it replaces, so it also holds that tail: a new tail is evaluated only from the first
//! token where it differs from that one (a tail opens with the retrieved
//! examples, which similar situations share; llama.cpp's server reuses a
//! common prompt start the same way). So per request only the tail's new part
//! is evaluated, followed by the answer's prefill (its fixed JSON opening, e.g.
//! `{"action":"`). Generation is greedy under the request's GBNF grammar for the
//! rest of the answer and stops as soon as the answer is a complete JSON object
//! (without evaluating that last token), at EOG, at `max_tokens`, or at the
//! deadline, which is checked before every `decode`. Before starting, the
//! engine estimates the request's cost from running averages (µs per tail
//! token, µs per generated token, tokens generated for this prefix) and gives
//! up at once when it cannot finish in time, so a late request does not take
//! the model from the next one.

use crate::prefix_store::PrefixStore;
use llama_cpp_2::context::LlamaContext;
use llama_cpp_2::context::params::LlamaContextParams;
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::{LlamaChatMessage, LlamaChatTemplate, LlamaModel};
use llama_cpp_2::sampling::LlamaSampler;
use llama_cpp_2::token::LlamaToken;
use llama_cpp_2::{LlamaStateSeqFlags, SeqState};
use std::collections::HashMap;
use std::num::NonZeroU32;
use std::path::Path;
use std::time::{Duration, Instant};

/// Why the model gave no answer.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The deadline came first.
    #[error("deadline reached after {0:?}")]
    Deadline(Duration),
    /// llama.cpp failed (or the grammar did not compile).
    #[error("llama.cpp: {0}")]
    Llama(String),
}

fn llama(e: impl std::fmt::Display) -> EngineError {
    EngineError::Llama(e.to_string())
}

/// How the model is run.
#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// Inference threads.
    pub threads: u32,
    /// Context size, tokens.
    pub context: u32,
    /// Most tokens generated.
    pub max_tokens: u32,
    /// A LoRA adapter (GGUF) and its scale, applied where candidates are
    /// scored ([`Engine::score`]); generation runs on the base model.
    pub lora: Option<(std::path::PathBuf, f32)>,
    /// A directory that keeps the prefixes' KV states across runs
    /// ([`crate::prefix_store`]; [`Engine::warm`] reads and writes it). Not
    /// used with a LoRA adapter: a prefix's state then depends on whether the
    /// adapter was applied when it was evaluated.
    pub prefix_cache: Option<std::path::PathBuf>,
    /// What the prefix cache is cut back to when the engine loads, MiB (0: no
    /// limit), least recently used first ([`crate::prefix_store::prune`]).
    pub prefix_cache_mb: u64,
    /// Where candidates share their first tokens, [`Engine::score`] walks
    /// their tokens ([`walk`], `llm.choice = "walk"`) instead of answering
    /// `None` (which makes the caller generate).
    pub walk: bool,
}

/// How [`Engine::warm`] made a prefix warm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Warmed {
    /// Its state was already kept.
    Kept,
    /// Its state was loaded from the prefix cache on disk.
    Restored,
    /// It was evaluated (and, with a prefix cache, stored there).
    Computed,
}

/// One answer and what it cost.
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    /// The generated text.
    pub text: String,
    /// Tokens of the rendered prompt.
    pub prompt_tokens: usize,
    /// Of which the KV cache held already (the prefix, and the start of the
    /// tail shared with the last request of that prefix).
    pub cached_tokens: usize,
    /// Tokens generated.
    pub generated: usize,
    /// Time spent.
    pub elapsed: Duration,
}

/// A choice among candidate answers by the model's own probabilities.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// Index of the most probable candidate.
    pub best: usize,
    /// Each candidate's log-probability at the tokens where it parted from
    /// the others, summed ([`walk`]); where the first tokens all differ, that
    /// of its first token.
    pub logprobs: Vec<f32>,
    /// Best minus second-best log-probability where the choice was made; over
    /// several branch points, the smallest (infinite with one candidate).
    pub margin: f32,
    /// Tokens of the rendered prompt.
    pub prompt_tokens: usize,
    /// Of which the KV cache held already (the prefix, and the start of the
    /// tail shared with the last request of that prefix).
    pub cached_tokens: usize,
    /// Time spent.
    pub elapsed: Duration,
}

/// The log-probability of each token in `ids` under `logits` (a log-softmax
/// over the whole vocabulary), the best index and its margin over the next.
pub fn rank(logits: &[f32], ids: &[usize]) -> Option<(usize, Vec<f32>, f32)> {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() || ids.is_empty() {
        return None;
    }
    let lse = max + logits.iter().map(|l| (l - max).exp()).sum::<f32>().ln();
    let lp: Vec<f32> = ids.iter().map(|i| logits.get(*i).map_or(f32::NEG_INFINITY, |l| l - lse)).collect();
    let best = (0..lp.len()).max_by(|a, b| lp[*a].total_cmp(&lp[*b]))?;
    let second = lp.iter().enumerate().filter(|(i, _)| *i != best).map(|(_, v)| *v).fold(f32::NEG_INFINITY, f32::max);
    Some((best, lp.clone(), lp[best] - second))
}

/// The choice of [`walk`]: which continuation, the log-probabilities it
/// compared (see [`Scored::logprobs`]) and its margin.
#[derive(Debug, Clone, PartialEq)]
pub struct Walked {
    /// Index of the chosen continuation.
    pub best: usize,
    /// Per continuation, its log-probabilities at the branch points it reached, summed.
    pub logprobs: Vec<f32>,
    /// The smallest best-minus-second margin over the branch points passed.
    pub margin: f32,
}

/// Chooses among candidate continuations (token ids) as greedy generation
/// restricted to them would: from `first`, the logits at the end of the
/// prompt, the likeliest of the next tokens the candidates still in the
/// running continue with; those that continue otherwise drop out; and so on
/// until one is left. Tokens every remaining candidate shares need no choice:
/// `extend(tokens)` evaluates the chosen path's tokens not yet evaluated (the
/// shared run and the token chosen before it, in one batch) and returns the
/// logits after the last. Where the first tokens all differ this is one
/// ranking of `first` and `extend` is never called.
///
/// Written here because it is a search over this engine's own KV state;
/// llama.cpp's grammar sampler would need a decode per token, forced or not.
/// `Ok(None)` when no token can decide: a candidate ends where another goes
/// on, two are the same, or the logits are not finite.
pub fn walk<E>(
    conts: &[Vec<usize>],
    first: &[f32],
    mut extend: impl FnMut(&[usize]) -> Result<Vec<f32>, E>,
) -> Result<Option<Walked>, E> {
    let mut alive: Vec<usize> = (0..conts.len()).collect();
    let mut logprobs = vec![0.0f32; conts.len()];
    let mut margin = f32::INFINITY;
    let mut owned: Option<Vec<f32>> = None;
    let (mut depth, mut evaluated) = (0usize, 0usize);
    while alive.len() > 1 {
        // The tokens every candidate still running shares.
        loop {
            let Some(next) = alive.iter().map(|&i| conts[i].get(depth).copied()).collect::<Option<Vec<_>>>() else {
                return Ok(None);
            };
            if next.iter().any(|t| *t != next[0]) {
                break;
            }
            depth += 1;
        }
        let path = &conts[alive[0]];
        if depth > evaluated {
            owned = Some(extend(&path[evaluated..depth])?);
            evaluated = depth;
        }
        let logits = owned.as_deref().unwrap_or(first);
        let mut tokens: Vec<usize> = alive.iter().map(|&i| conts[i][depth]).collect();
        tokens.sort_unstable();
        tokens.dedup();
        let Some((b, lps, m)) = rank(logits, &tokens) else { return Ok(None) };
        for &i in &alive {
            if let Ok(k) = tokens.binary_search(&conts[i][depth]) {
                logprobs[i] += lps[k];
            }
        }
        margin = margin.min(m);
        alive.retain(|&i| conts[i][depth] == tokens[b]);
        depth += 1;
    }
    Ok(alive.first().map(|&best| Walked { best, logprobs, margin }))
}

/// What the worker asks an engine (a trait so the worker's queueing and
/// fallback logic can be unit-tested without a model).
pub trait Engine {
    /// Answers the user message `prefix + tail`: the answer starts with
    /// `prefill` and continues under `grammar`, before `deadline`. The returned
    /// text includes the prefill.
    fn answer(
        &mut self,
        prefix: &str,
        tail: &str,
        prefill: &str,
        grammar: &str,
        deadline: Instant,
    ) -> Result<Generation, EngineError>;
    /// Ranks the candidate continuations of `prefill` by the model's
    /// probability of their first token, after one evaluation of the prompt.
    /// `Ok(None)` when their first tokens do not tell them apart (the caller
    /// generates instead) — unless the engine walks shared tokens
    /// ([`EngineConfig::walk`]): then it follows them ([`walk`]).
    fn score(
        &mut self,
        prefix: &str,
        tail: &str,
        prefill: &str,
        continuations: &[String],
        deadline: Instant,
    ) -> Result<Option<Scored>, EngineError>;
    /// Whether the next `score`s use the LoRA adapter, when one is loaded
    /// (it is trained for some situations only). Default: they do.
    fn adapt(&mut self, _on: bool) {}
    /// Computes (or loads from the prefix cache) and keeps the KV state of a
    /// prefix ahead of time.
    fn warm(&mut self, prefix: &str) -> Result<Warmed, EngineError>;
    /// Whether a prefix's KV state is kept.
    fn is_warm(&self, prefix: &str) -> bool;
    /// Token counts (rendered prefix, rendered tail) of a prompt.
    fn token_counts(&self, prefix: &str, tail: &str) -> (usize, usize);
}

/// A prefix's kept KV state: the prefix (`tokens` long), then the tail of
/// the last request that used it (`tail`), whose start the next request may
/// share (the retrieved examples come first in a tail).
struct Cached {
    state: SeqState,
    tokens: usize,
    tail: Vec<LlamaToken>,
}

/// What sequence 0 of the KV cache holds: a rendered prefix of `tokens`, then
/// `tail` (anything after those — generated tokens — is stale).
struct Current {
    prefix: String,
    tokens: usize,
    tail: Vec<LlamaToken>,
}

/// How many tokens at the start of `next` the KV already holds from `kept`:
/// their common start, but never all of `next` — its last token must be
/// decoded again for its logits.
fn reusable(kept: &[LlamaToken], next: &[LlamaToken]) -> usize {
    let common = kept.iter().zip(next).take_while(|(a, b)| a == b).count();
    common.min(next.len().saturating_sub(1))
}

/// The llama.cpp engine.
pub struct LlamaEngine {
    _backend: &'static LlamaBackend,
    model: &'static LlamaModel,
    ctx: LlamaContext<'static>,
    template: Option<LlamaChatTemplate>,
    system: String,
    cfg: EngineConfig,
    cache: HashMap<String, Cached>,
    current: Option<Current>,
    cost: CostModel,
    lora: Option<Lora>,
    /// Whether `score` applies the adapter ([`Engine::adapt`]).
    adapt: bool,
    /// Prefix lookups that found a kept or stored state.
    pub hits: u64,
    /// Prefix lookups that had to evaluate the prefix.
    pub misses: u64,
    /// The prefixes' KV states on disk, if kept there.
    store: Option<PrefixStore>,
}

/// A loaded LoRA adapter, its scale and whether the context applies it now.
struct Lora {
    adapter: llama_cpp_2::model::LlamaLoraAdapter,
    scale: f32,
    applied: bool,
}

/// The engine's running estimate of what a request costs, from which it
/// refuses at once a request it cannot finish in time.
///
/// Only requests that run update it — so one slow spike (a page fault storm,
/// another process on the cores) could otherwise shut a situation out for
/// good. Each refusal therefore moves the per-token costs a fifth of the way
/// back toward their priors: after a few refusals the estimate fits the
/// deadline again, the model runs, and what it measures then sets the estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct CostModel {
    /// Evaluation cost per prompt-tail token, µs.
    pub tail_us: f64,
    /// Cost per generated token, µs.
    pub gen_us: f64,
    gen_tokens: HashMap<String, f64>,
}

impl CostModel {
    const TAIL_PRIOR_US: f64 = 4_000.0;
    const GEN_PRIOR_US: f64 = 30_000.0;

    /// The priors (measured on the development VM with SmolLM2; the first
    /// requests correct them).
    pub fn new() -> CostModel {
        CostModel { tail_us: Self::TAIL_PRIOR_US, gen_us: Self::GEN_PRIOR_US, gen_tokens: HashMap::new() }
    }

    /// The predicted cost of `tail` tokens and the generation expected for `prefix`.
    pub fn predict(&self, tail: usize, prefix: &str, generates: bool) -> Duration {
        let generation =
            if generates { self.gen_tokens.get(prefix).copied().unwrap_or(6.0) * self.gen_us } else { 0.0 };
        Duration::from_micros((tail as f64 * self.tail_us + generation) as u64)
    }

    /// A request was refused on this estimate: decay toward the priors.
    pub fn refused(&mut self) {
        self.tail_us = 0.8 * self.tail_us + 0.2 * Self::TAIL_PRIOR_US.min(self.tail_us);
        self.gen_us = 0.8 * self.gen_us + 0.2 * Self::GEN_PRIOR_US.min(self.gen_us);
        for g in self.gen_tokens.values_mut() {
            *g *= 0.8;
        }
    }

    /// A tail was evaluated at `per_token_us`.
    pub fn tail(&mut self, per_token_us: f64) {
        self.tail_us = 0.8 * self.tail_us + 0.2 * per_token_us;
    }

    /// A token was generated in `us`.
    pub fn generated_token(&mut self, us: f64) {
        self.gen_us = 0.8 * self.gen_us + 0.2 * us;
    }

    /// A generation for `prefix` took `n` tokens.
    pub fn generation(&mut self, prefix: &str, n: usize) {
        let g = self.gen_tokens.entry(prefix.to_string()).or_insert(n as f64);
        *g = 0.7 * *g + 0.3 * n as f64;
    }
}

impl Default for CostModel {
    fn default() -> Self {
        Self::new()
    }
}

/// Marks the end of the user prefix in the rendered chat; never part of a prompt.
const SPLIT_MARK: &str = "\u{1}HYBRIDNAV-SPLIT\u{1}";

/// The process's llama.cpp backend (its logs silenced): initialised once (llama.cpp refuses a
/// second initialisation) and kept, so that several engines may share it.
pub fn backend() -> Result<&'static LlamaBackend, EngineError> {
    static BACKEND: std::sync::Mutex<Option<&'static LlamaBackend>> = std::sync::Mutex::new(None);
    let mut b = BACKEND.lock().map_err(|_| llama("backend lock poisoned"))?;
    if let Some(b) = *b {
        return Ok(b);
    }
    let mut backend = LlamaBackend::init().map_err(llama)?;
    backend.void_logs();
    let backend: &'static LlamaBackend = Box::leak(Box::new(backend));
    *b = Some(backend);
    Ok(backend)
}

impl LlamaEngine {
    /// Loads the stored state of `rendered` into sequence 0 and keeps it, if
    /// the prefix cache holds a whole file whose tokens are this prefix's.
    /// Otherwise returns false: with no file, or one that fails its checksum,
    /// before touching the KV cache (the next store overwrites a damaged
    /// file); with one that llama.cpp cannot read or whose tokens differ,
    /// after emptying the KV cache and removing the file.
    fn restore_stored(&mut self, rendered: &str) -> bool {
        let Some(store) = self.store.clone() else { return false };
        let Some(path) = store.verified(rendered) else { return false };
        let tokens = self.tokenize(rendered, true);
        self.keep_current();
        self.ctx.clear_kv_cache();
        let loaded = self.ctx.state_seq_load_file(&path, 0, tokens.len() + 1).ok().filter(|(t, _)| *t == tokens);
        let state = loaded.and_then(|_| self.ctx.state_seq_get(0, LlamaStateSeqFlags::empty()).ok());
        let Some(state) = state else {
            tracing::warn!(path = %path.display(), "stored prefix state does not load; computing it again");
            self.ctx.clear_kv_cache();
            store.discard(rendered);
            return false;
        };
        self.cache.insert(rendered.to_string(), Cached { state, tokens: tokens.len(), tail: Vec::new() });
        self.current = Some(Current { prefix: rendered.to_string(), tokens: tokens.len(), tail: Vec::new() });
        true
    }

    /// Writes the state of `rendered`, just evaluated into sequence 0 with
    /// nothing after it, to the prefix cache. A failure is logged: the cache
    /// only saves time.
    fn store_current(&self, rendered: &str) {
        let Some(store) = &self.store else { return };
        let tokens = self.tokenize(rendered, true);
        let saved = store
            .save(rendered, |p| self.ctx.state_seq_save_file(p, 0, &tokens).map(|_| ()).map_err(|e| e.to_string()));
        if let Err(e) = saved {
            tracing::warn!(error = %e, "prefix state not stored");
        }
    }

    /// Loads `model` (any llama.cpp GGUF) and creates its context. The backend
    /// and model live for the rest of the process.
    pub fn load(model_path: &Path, system: &str, cfg: EngineConfig) -> Result<LlamaEngine, EngineError> {
        if !model_path.is_file() {
            return Err(EngineError::Llama(format!("model file {} does not exist", model_path.display())));
        }
        let backend = backend()?;
        let mut model = LlamaModel::load_from_file(backend, model_path, &LlamaModelParams::default()).map_err(|e| {
            EngineError::Llama(format!("cannot load {}: {e} (corrupt or not a GGUF model?)", model_path.display()))
        })?;
        // The adapter is created on the model before it is leaked (llama.cpp
        // frees it with the model) and set on the context below.
        let adapter = match &cfg.lora {
            Some((path, scale)) if path.is_file() => Some((
                model.lora_adapter_init(path).map_err(|e| {
                    EngineError::Llama(format!(
                        "cannot load the LoRA adapter {}: {e} (not for this model?)",
                        path.display()
                    ))
                })?,
                *scale,
            )),
            Some((path, _)) => {
                return Err(EngineError::Llama(format!("LoRA adapter {} does not exist", path.display())));
            }
            None => None,
        };
        // The cache only saves time: a directory that cannot be made leaves
        // the engine without it, not without the model.
        let store = match (&cfg.prefix_cache, &adapter) {
            (Some(dir), None) => PrefixStore::open(dir, model_path, cfg.context)
                .inspect(|_| {
                    let p = crate::prefix_store::prune(dir, cfg.prefix_cache_mb.saturating_mul(1 << 20));
                    if p.states > 0 {
                        tracing::info!(
                            removed = p.states,
                            removed_bytes = p.bytes,
                            kept_bytes = p.kept_bytes,
                            "prefix cache cut back to llm.prefix_cache_mb"
                        );
                    }
                })
                .inspect_err(|e| tracing::warn!(error = %e, "no prefix cache; every start evaluates the prefixes"))
                .ok(),
            _ => None,
        };
        let model: &'static LlamaModel = Box::leak(Box::new(model));
        let n_ctx = NonZeroU32::new(cfg.context).ok_or_else(|| llama("context must be > 0"))?;
        let threads = i32::try_from(cfg.threads).unwrap_or(1).max(1);
        let params = LlamaContextParams::default()
            .with_n_ctx(Some(n_ctx))
            .with_n_batch(512)
            .with_n_ubatch(512)
            .with_n_threads(threads)
            .with_n_threads_batch(threads);
        let ctx = model.new_context(backend, params).map_err(llama)?;
        // The model's own template when it has one (SmolLM2: ChatML; TinyLlama:
        // Zephyr); otherwise ChatML.
        let template = model.chat_template(None).ok().or_else(|| LlamaChatTemplate::new("chatml").ok());
        Ok(LlamaEngine {
            _backend: backend,
            model,
            ctx,
            template,
            system: system.to_string(),
            cfg,
            cache: HashMap::new(),
            current: None,
            cost: CostModel::new(),
            lora: adapter.map(|(adapter, scale)| Lora { adapter, scale, applied: false }),
            adapt: true,
            hits: 0,
            misses: 0,
            store,
        })
    }

    /// Applies the adapter (if there is one) or takes it off. It is trained
    /// for candidate scoring only (hybridnav-lora), so generation runs
    /// without it; it adapts only the last layer's `ffn_down`, which no key
    /// or value depends on, so the cached prefixes hold either way.
    fn use_lora(&mut self, on: bool) -> Result<(), EngineError> {
        let Some(l) = self.lora.as_mut() else { return Ok(()) };
        if l.applied != on {
            if on {
                self.ctx.lora_adapter_set(&mut l.adapter, l.scale).map_err(|e| llama(format!("LoRA adapter: {e}")))?;
            } else {
                self.ctx.lora_adapter_remove(&mut l.adapter).map_err(|e| llama(format!("LoRA adapter: {e}")))?;
            }
            l.applied = on;
        }
        Ok(())
    }

    /// Renders the chat and splits it at the end of the user prefix.
    fn render(&self, prefix: &str, tail: &str) -> (String, String) {
        let fallback = || {
            (
                format!("<|im_start|>system\n{}<|im_end|>\n<|im_start|>user\n{prefix}", self.system),
                format!("{tail}<|im_end|>\n<|im_start|>assistant\n"),
            )
        };
        let Some(tmpl) = &self.template else { return fallback() };
        let user = format!("{prefix}{SPLIT_MARK}{tail}");
        let msgs = match (
            LlamaChatMessage::new("system".into(), self.system.clone()),
            LlamaChatMessage::new("user".into(), user),
        ) {
            (Ok(s), Ok(u)) => [s, u],
            _ => return fallback(),
        };
        match self.model.apply_chat_template(tmpl, &msgs, true) {
            Ok(text) => match text.split_once(SPLIT_MARK) {
                Some((a, b)) => (a.to_string(), b.to_string()),
                None => fallback(),
            },
            Err(_) => fallback(),
        }
    }

    fn tokenize(&self, text: &str, first: bool) -> Vec<LlamaToken> {
        self.model.vocab().tokenize(text.as_bytes(), first, true)
    }

    fn check(deadline: Instant, started: Instant) -> Result<(), EngineError> {
        if Instant::now() >= deadline { Err(EngineError::Deadline(started.elapsed())) } else { Ok(()) }
    }

    /// Decodes `tokens` at positions `from..`, in chunks no larger than the
    /// batch; logits only for the very last token when `want_logits`.
    fn decode(
        &mut self,
        tokens: &[LlamaToken],
        from: usize,
        want_logits: bool,
        deadline: Option<(Instant, Instant)>,
    ) -> Result<(), EngineError> {
        let n_batch = self.ctx.n_batch().max(1) as usize;
        let mut batch = LlamaBatch::new(n_batch, 1);
        for (c, chunk) in tokens.chunks(n_batch).enumerate() {
            if let Some((d, s)) = deadline {
                Self::check(d, s)?;
            }
            batch.clear();
            for (i, t) in chunk.iter().enumerate() {
                let pos = from + c * n_batch + i;
                let last = want_logits && c * n_batch + i + 1 == tokens.len();
                batch.add(*t, pos as i32, &[0], last).map_err(llama)?;
            }
            self.ctx.decode(&mut batch).map_err(llama)?;
        }
        Ok(())
    }

    /// Puts the KV state of `prefix` (rendered) in sequence 0, followed by the
    /// start of `tail` that the kept state shares with it; returns the prefix
    /// length, how many tail tokens are already there, and whether the prefix
    /// came from the cache.
    fn load_prefix(&mut self, rendered: &str, tail: &[LlamaToken]) -> Result<(usize, usize, bool), EngineError> {
        if let Some(c) = self.current.as_mut()
            && c.prefix == rendered
        {
            let (n, keep) = (c.tokens, reusable(&c.tail, tail));
            c.tail.truncate(keep);
            self.ctx.kv_cache_seq_rm(0, Some((n + keep) as u32), None).map_err(llama)?;
            self.hits += 1;
            return Ok((n, keep, true));
        }
        self.keep_current();
        self.ctx.clear_kv_cache();
        if let Some(c) = self.cache.get(rendered) {
            let (n, keep) = (c.tokens, reusable(&c.tail, tail));
            let restored = self
                .ctx
                .state_seq_set(&c.state, 0)
                .map_err(llama)
                .and_then(|_| self.ctx.kv_cache_seq_rm(0, Some((n + keep) as u32), None).map_err(llama));
            if restored.is_ok() {
                self.current = Some(Current { prefix: rendered.to_string(), tokens: n, tail: tail[..keep].to_vec() });
                self.hits += 1;
                return Ok((n, keep, true));
            }
            self.ctx.clear_kv_cache();
        }
        // A stored state (a few ms) beats evaluating the prefix (~1 s): at
        // warm-up, and for a request that came before the warm-up reached it.
        if self.restore_stored(rendered) {
            let n = self.current.as_ref().map_or(0, |c| c.tokens);
            self.hits += 1;
            return Ok((n, 0, true));
        }
        self.misses += 1;
        let tokens = self.tokenize(rendered, true);
        if tokens.len() + 64 >= self.cfg.context as usize {
            return Err(llama(format!("prefix of {} tokens does not fit the context", tokens.len())));
        }
        self.decode(&tokens, 0, false, None)?;
        let state = self.ctx.state_seq_get(0, LlamaStateSeqFlags::empty()).map_err(llama)?;
        self.cache.insert(rendered.to_string(), Cached { state, tokens: tokens.len(), tail: Vec::new() });
        self.current = Some(Current { prefix: rendered.to_string(), tokens: tokens.len(), tail: Vec::new() });
        Ok((tokens.len(), 0, false))
    }

    /// Before another prefix takes sequence 0: keeps what it holds — the
    /// current prefix and its last tail, without the generated tokens after
    /// them — as that prefix's snapshot (a few MB of KV copied, ~1–2 ms for
    /// SmolLM2), so that its next request starts from that tail's tokens even
    /// when other prefixes came in between. Taken once per switch, not once
    /// per request. A failed copy leaves the older snapshot, which its own
    /// `tail` still describes.
    fn keep_current(&mut self) {
        let Some(c) = self.current.take() else { return };
        let end = (c.tokens + c.tail.len()) as u32;
        if self.ctx.kv_cache_seq_rm(0, Some(end), None).is_err() {
            return;
        }
        if let (Ok(state), Some(kept)) =
            (self.ctx.state_seq_get(0, LlamaStateSeqFlags::empty()), self.cache.get_mut(&c.prefix))
        {
            kept.state = state;
            kept.tail = c.tail;
        }
    }
}

impl LlamaEngine {
    /// Evaluates a prompt: the rendered prefix `rp` from the cache, then
    /// `tail` (logits for its last token) from where the kept state's tail
    /// stops matching it, refusing at once what the cost estimate says cannot
    /// finish before `deadline` (with generation when `generates`) and what
    /// cannot fit the context with `reserve` tokens left. Returns the prefix
    /// length, the tail tokens reused, and whether the prefix came from the cache.
    fn evaluate(
        &mut self,
        rp: &str,
        tail: &[LlamaToken],
        reserve: usize,
        generates: bool,
        deadline: Instant,
        started: Instant,
    ) -> Result<(usize, usize, bool), EngineError> {
        if tail.is_empty() {
            return Err(llama("empty prompt tail"));
        }
        let (n_prefix, reused, cached) = self.load_prefix(rp, tail)?;
        if n_prefix + tail.len() + reserve >= self.cfg.context as usize {
            return Err(llama("prompt does not fit the context"));
        }
        let todo = &tail[reused..];
        if Instant::now() + self.cost.predict(todo.len(), rp, generates) > deadline {
            self.cost.refused();
            return Err(EngineError::Deadline(started.elapsed()));
        }
        let t_tail = Instant::now();
        self.decode(todo, n_prefix + reused, true, Some((deadline, started)))?;
        self.cost.tail(t_tail.elapsed().as_micros() as f64 / todo.len() as f64);
        if let Some(c) = self.current.as_mut() {
            c.tail = tail.to_vec();
        }
        Ok((n_prefix, reused, cached))
    }
}

/// What [`Engine::score`] evaluates for one request: the prompt's tokens as
/// the engine splits them, and each candidate continuation's first token.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoringTokens {
    /// The rendered chat up to the end of the user prefix (its KV is cached).
    pub rendered_prefix: String,
    /// The rest of the rendered chat and the answer's prefill.
    pub tail: Vec<LlamaToken>,
    /// Each continuation's first token id, all different.
    pub firsts: Vec<usize>,
}

/// Each continuation's first token, in order, when they all differ (then
/// one evaluation of the prompt ranks them); `None` otherwise.
fn distinct_firsts(conts: &[Vec<usize>]) -> Option<Vec<usize>> {
    let mut firsts: Vec<usize> = Vec::with_capacity(conts.len());
    for t in conts {
        let id = *t.first()?;
        if firsts.contains(&id) {
            return None;
        }
        firsts.push(id);
    }
    Some(firsts)
}

/// The prompt's tokens as [`ScoringTokens`] has them, and each candidate
/// continuation's whole token ids after them.
struct CandidateTokens {
    rendered_prefix: String,
    tail: Vec<LlamaToken>,
    conts: Vec<Vec<usize>>,
}

impl LlamaEngine {
    /// The tokens `score` evaluates for this request, and the first token of
    /// each continuation — `None` when the joint tokenisation does not keep
    /// the prompt's tokens intact or two continuations share a first token
    /// (then the candidates cannot be ranked by one evaluation).
    pub fn scoring_tokens(
        &self,
        prefix: &str,
        tail: &str,
        prefill: &str,
        continuations: &[String],
    ) -> Option<ScoringTokens> {
        let c = self.candidate_tokens(prefix, tail, prefill, continuations)?;
        let firsts = distinct_firsts(&c.conts)?;
        Some(ScoringTokens { rendered_prefix: c.rendered_prefix, tail: c.tail, firsts })
    }

    /// The prompt's tokens and each continuation's, tokenised jointly with
    /// the prompt — `None` when that changes the prompt's tokens or leaves a
    /// continuation without any.
    fn candidate_tokens(
        &self,
        prefix: &str,
        tail: &str,
        prefill: &str,
        continuations: &[String],
    ) -> Option<CandidateTokens> {
        let (rp, rt) = self.render(prefix, tail);
        let head = format!("{rt}{prefill}");
        let tail_tokens = self.tokenize(&head, false);
        let mut conts: Vec<Vec<usize>> = Vec::with_capacity(continuations.len());
        for c in continuations {
            let toks = self.tokenize(&format!("{head}{c}"), false);
            if toks.len() <= tail_tokens.len() || toks[..tail_tokens.len()] != tail_tokens[..] {
                return None;
            }
            conts.push(toks[tail_tokens.len()..].iter().map(|t| usize::try_from(t.0).ok()).collect::<Option<_>>()?);
        }
        Some(CandidateTokens { rendered_prefix: rp, tail: tail_tokens, conts })
    }

    /// The whole prompt of `s` as one token sequence: the rendered prefix's
    /// tokens (with BOS) and then the tail's, tokenised apart as `score` does.
    pub fn prompt_tokens(&self, s: &ScoringTokens) -> Vec<LlamaToken> {
        let mut t = self.tokenize(&s.rendered_prefix, true);
        t.extend_from_slice(&s.tail);
        t
    }

    /// The model's logits after `tokens` (a whole prompt, evaluated from an
    /// empty KV cache, with the adapter as `score` applies it), for checks of
    /// what an adapter changes.
    pub fn logits_after(&mut self, tokens: &[LlamaToken]) -> Result<Vec<f32>, EngineError> {
        self.use_lora(self.adapt)?;
        self.keep_current();
        self.ctx.clear_kv_cache();
        self.decode(tokens, 0, true, None)?;
        let logits = self.ctx.get_logits_ith(-1).to_vec();
        self.ctx.clear_kv_cache();
        Ok(logits)
    }
}

impl Engine for LlamaEngine {
    fn answer(
        &mut self,
        prefix: &str,
        tail: &str,
        prefill: &str,
        grammar: &str,
        deadline: Instant,
    ) -> Result<Generation, EngineError> {
        let started = Instant::now();
        self.use_lora(false)?;
        let (rp, rt) = self.render(prefix, tail);
        let tail_tokens = self.tokenize(&format!("{rt}{prefill}"), false);
        let (n_prefix, reused, cached) =
            self.evaluate(&rp, &tail_tokens, self.cfg.max_tokens as usize, true, deadline, started)?;
        let mut sampler = LlamaSampler::chain_simple([
            LlamaSampler::grammar(self.model, grammar, "root").map_err(|e| llama(format!("grammar: {e:?}")))?,
            LlamaSampler::greedy(),
        ]);
        let vocab = self.model.vocab();
        let mut text = prefill.as_bytes().to_vec();
        let mut pos = n_prefix + tail_tokens.len();
        let mut idx = -1;
        let mut generated = 0;
        let mut batch = LlamaBatch::new(1, 1);
        while generated < self.cfg.max_tokens as usize {
            let tok = sampler.sample(&self.ctx, idx);
            if vocab.is_eog(tok) {
                break;
            }
            text.extend(vocab.token_to_piece(tok, false, None));
            generated += 1;
            if std::str::from_utf8(&text).is_ok_and(hybridnav_advice::is_complete) {
                break;
            }
            Self::check(deadline, started)?;
            batch.clear();
            batch.add(tok, pos as i32, &[0], true).map_err(llama)?;
            let t_gen = Instant::now();
            self.ctx.decode(&mut batch).map_err(llama)?;
            self.cost.generated_token(t_gen.elapsed().as_micros() as f64);
            pos += 1;
            idx = 0;
        }
        self.cost.generation(&rp, generated);
        // The deadline is checked before each decode; the last token's sampling
        // may still cross it. A late answer is no answer: the caller's fallback
        // already stands in for it.
        Self::check(deadline, started)?;
        Ok(Generation {
            text: String::from_utf8_lossy(&text).into_owned(),
            prompt_tokens: n_prefix + tail_tokens.len(),
            cached_tokens: (if cached { n_prefix } else { 0 }) + reused,
            generated,
            elapsed: started.elapsed(),
        })
    }

    fn score(
        &mut self,
        prefix: &str,
        tail: &str,
        prefill: &str,
        continuations: &[String],
        deadline: Instant,
    ) -> Result<Option<Scored>, EngineError> {
        let started = Instant::now();
        self.use_lora(self.adapt)?;
        let Some(CandidateTokens { rendered_prefix: rp, tail: tail_tokens, conts }) =
            self.candidate_tokens(prefix, tail, prefill, continuations)
        else {
            return Ok(None);
        };
        if !self.cfg.walk && distinct_firsts(&conts).is_none() {
            return Ok(None);
        }
        // Room for the longest continuation the walk may evaluate.
        let reserve = conts.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let (n_prefix, reused, cached) = self.evaluate(&rp, &tail_tokens, reserve, false, deadline, started)?;
        // A batch is not interrupted: a ranking that finished after the deadline
        // is too late to be the model's answer (the rules' is used instead).
        Self::check(deadline, started)?;
        let end = n_prefix + tail_tokens.len();
        let first = self.ctx.get_logits_ith(-1).to_vec();
        let mut pos = end;
        let walked = walk(&conts, &first, |toks| {
            Self::check(deadline, started)?;
            let toks: Vec<LlamaToken> =
                toks.iter().map(|&t| i32::try_from(t).map(LlamaToken)).collect::<Result<_, _>>().map_err(llama)?;
            self.decode(&toks, pos, true, None)?;
            pos += toks.len();
            Ok(self.ctx.get_logits_ith(-1).to_vec())
        });
        // The walked tokens are not the prompt's: the kept state ends with the tail.
        if pos > end {
            self.ctx.kv_cache_seq_rm(0, Some(end as u32), None).map_err(llama)?;
        }
        // Candidates no token tells apart: the caller generates.
        let Some(Walked { best, logprobs, margin }) = walked? else { return Ok(None) };
        Self::check(deadline, started)?;
        Ok(Some(Scored {
            best,
            logprobs,
            margin,
            prompt_tokens: end,
            cached_tokens: (if cached { n_prefix } else { 0 }) + reused,
            elapsed: started.elapsed(),
        }))
    }

    fn adapt(&mut self, on: bool) {
        self.adapt = on;
    }

    fn warm(&mut self, prefix: &str) -> Result<Warmed, EngineError> {
        let (rp, _) = self.render(prefix, "");
        if self.cache.contains_key(&rp) {
            return Ok(Warmed::Kept);
        }
        // Not kept, so `load_prefix` finds it on disk (cached) or evaluates it.
        let (_, _, cached) = self.load_prefix(&rp, &[])?;
        if cached {
            return Ok(Warmed::Restored);
        }
        self.store_current(&rp);
        Ok(Warmed::Computed)
    }

    fn is_warm(&self, prefix: &str) -> bool {
        self.cache.contains_key(&self.render(prefix, "").0)
    }

    fn token_counts(&self, prefix: &str, tail: &str) -> (usize, usize) {
        let (rp, rt) = self.render(prefix, tail);
        (self.tokenize(&rp, true).len(), self.tokenize(&rt, false).len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The real engine, the default model (installed by `make test`; its
    /// absence fails the test rather than skipping it).
    /// The real-engine tests measure time: one at a time, or they slow each
    /// other down on two cores.
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

    fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
        ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn real_engine() -> LlamaEngine {
        real_engine_caching(None)
    }

    fn real_engine_caching(prefix_cache: Option<&Path>) -> LlamaEngine {
        real_engine_caching_at_most(prefix_cache, 64)
    }

    fn real_engine_caching_at_most(prefix_cache: Option<&Path>, prefix_cache_mb: u64) -> LlamaEngine {
        let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/SmolLM2-135M-Instruct.Q4_1.gguf");
        assert!(model.is_file(), "{} missing: make model", model.display());
        let prefix_cache = prefix_cache.map(Path::to_path_buf);
        let cfg = EngineConfig {
            threads: 2,
            context: 2048,
            max_tokens: 48,
            lora: None,
            prefix_cache,
            prefix_cache_mb,
            walk: true,
        };
        LlamaEngine::load(&model, hybridnav_advice::SYSTEM_PROMPT, cfg).unwrap()
    }

    /// Loading the engine cuts the prefix cache back to its limit, least
    /// recently used first: an old state (a stand-in of another model's,
    /// 6 MiB) that fits the 8 MiB limit alone stays; once a prefix's state
    /// (~3.5 MB) has been stored after it, the next load removes the old one
    /// and keeps the new.
    #[test]
    fn loading_cuts_the_prefix_cache_back_to_its_limit_least_recently_used_first() {
        let _one = one_at_a_time();
        let dir = tempfile::tempdir().unwrap();
        let old = dir.path().join("00000000000000ff.kv");
        std::fs::write(&old, vec![7u8; 6 << 20]).unwrap();
        std::fs::write(old.with_extension("sum"), b"6291456 0\n").unwrap();
        let a_day_ago = std::time::SystemTime::now() - Duration::from_secs(86_400);
        std::fs::File::options().write(true).open(&old).unwrap().set_modified(a_day_ago).unwrap();
        let mut e = real_engine_caching_at_most(Some(dir.path()), 8);
        assert!(old.exists(), "6 MiB within a limit of 8");
        let t = hybridnav_advice::samples::all(hybridnav_protocol::Policy::QLearning).remove(0);
        let p = hybridnav_advice::prompt(&t, &[]);
        assert_eq!(e.warm(&p.prefix).unwrap(), Warmed::Computed);
        let mut e = real_engine_caching_at_most(Some(dir.path()), 8);
        assert!(!old.exists() && !old.with_extension("sum").exists(), "the older state went");
        assert_eq!(e.warm(&p.prefix).unwrap(), Warmed::Restored, "the newer one stayed");
    }

    /// A prefix evaluated once is stored; the next engine (a restarted
    /// worker) loads it without evaluating anything and then ranks the
    /// candidates exactly as the engine that evaluated it. A damaged file is
    /// never loaded: it is evaluated and stored again.
    #[test]
    fn a_stored_prefix_warms_the_next_engine_with_the_same_scores_and_a_damaged_one_is_recomputed() {
        let _one = one_at_a_time();
        let dir = tempfile::tempdir().unwrap();
        let t = hybridnav_advice::samples::all(hybridnav_protocol::Policy::QLearning)
            .into_iter()
            .find(|t| t.situation() == hybridnav_protocol::Situation::HighRiskAvoidance)
            .unwrap();
        let p = hybridnav_advice::prompt(&t, &[]);
        let far = Instant::now() + Duration::from_secs(60);
        let conts = ["left\"}".to_string(), "right\"}".to_string(), "stop\"}".to_string()];
        let score = |e: &mut LlamaEngine| {
            e.score(&p.prefix, &p.tail, "{\"action\":\"", &conts, far).unwrap().expect("first tokens differ")
        };

        let mut a = real_engine_caching(Some(dir.path()));
        assert_eq!(a.warm(&p.prefix).unwrap(), Warmed::Computed);
        assert_eq!(a.warm(&p.prefix).unwrap(), Warmed::Kept);
        let computed = score(&mut a);
        let stored: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().path()).collect();
        assert_eq!(stored.len(), 2, "a state and its checksum: {stored:?}");

        let mut b = real_engine_caching(Some(dir.path()));
        assert_eq!(b.warm(&p.prefix).unwrap(), Warmed::Restored);
        assert_eq!(b.misses, 0, "nothing evaluated to warm it");
        let restored = score(&mut b);
        assert_eq!(restored.best, computed.best);
        for (x, y) in restored.logprobs.iter().zip(&computed.logprobs) {
            assert!((x - y).abs() < 1e-5, "{:?} vs {:?}", restored.logprobs, computed.logprobs);
        }

        let kv = stored.iter().find(|p| p.extension().is_some_and(|x| x == "kv")).unwrap();
        let mut bytes = std::fs::read(kv).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x5a;
        std::fs::write(kv, &bytes).unwrap();
        let mut c = real_engine_caching(Some(dir.path()));
        assert_eq!(c.warm(&p.prefix).unwrap(), Warmed::Computed, "a damaged state is not loaded");
        assert_eq!(real_engine_caching(Some(dir.path())).warm(&p.prefix).unwrap(), Warmed::Restored, "stored again");

        // A whole, checksummed file that holds another prefix's state (what a
        // key collision would give) is not loaded either: its tokens differ.
        // Here a longer prefix's file holds this shorter one's state, so that
        // llama.cpp's own token-capacity check cannot be what refuses it.
        let other = hybridnav_advice::samples::all(hybridnav_protocol::Policy::QLearning)
            .into_iter()
            .map(|t| hybridnav_advice::prompt(&t, &[]))
            .max_by_key(|o| c.token_counts(&o.prefix, "").0)
            .unwrap();
        assert!(c.token_counts(&other.prefix, "").0 > c.token_counts(&p.prefix, "").0);
        let store = c.store.clone().unwrap();
        let (rendered, _) = c.render(&p.prefix, "");
        let (other_rendered, _) = c.render(&other.prefix, "");
        let this_kv = store.verified(&rendered).unwrap();
        store.save(&other_rendered, |to| std::fs::copy(&this_kv, to).map(|_| ()).map_err(|e| e.to_string())).unwrap();
        let mut f = real_engine_caching(Some(dir.path()));
        assert_eq!(f.warm(&other.prefix).unwrap(), Warmed::Computed, "another prefix's tokens: not loaded");
        assert_eq!(
            real_engine_caching(Some(dir.path())).warm(&other.prefix).unwrap(),
            Warmed::Restored,
            "stored again"
        );
        // And a request that comes before the warm-up loads the stored state too.
        let mut g = real_engine_caching(Some(dir.path()));
        score(&mut g);
        assert_eq!((g.hits, g.misses), (1, 0), "the request's prefix came from disk");
    }

    /// A prefix cache that cannot be made (here: below a plain file) leaves
    /// the engine without the cache, not without the model.
    #[test]
    fn an_unusable_prefix_cache_costs_the_cache_not_the_model() {
        let _one = one_at_a_time();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("a-file");
        std::fs::write(&file, b"").unwrap();
        let mut e = real_engine_caching(Some(&file.join("cache")));
        let t = hybridnav_advice::samples::all(hybridnav_protocol::Policy::QLearning).remove(0);
        let p = hybridnav_advice::prompt(&t, &[]);
        assert_eq!(e.warm(&p.prefix).unwrap(), Warmed::Computed);
        assert_eq!(e.warm(&p.prefix).unwrap(), Warmed::Kept);
    }

    /// A deadline that expires while the real model is generating: the engine
    /// stops at the next token boundary with `Deadline` (the worker then lets
    /// the fallback answer), long before the whole answer would have taken.
    #[test]
    fn the_real_engine_gives_up_mid_generation_when_the_deadline_passes() {
        let _one = one_at_a_time();
        let mut e = real_engine();
        let t = hybridnav_advice::samples::all(hybridnav_protocol::Policy::QLearning)
            .into_iter()
            .find(|t| t.situation() == hybridnav_protocol::Situation::DeadlockResolution)
            .unwrap();
        let p = hybridnav_advice::prompt(&t, &[]);
        let g = hybridnav_advice::grammar(&t, None);
        let far = Instant::now() + Duration::from_secs(30);
        e.warm(&p.prefix).unwrap();
        // Once, so that every timed call below starts from the same KV: the
        // prefix and this tail (which the engine then reuses).
        e.answer(&p.prefix, &p.tail, &g.prefill, &g.rest, far).unwrap();
        // Whole answers, warm: how long the evaluation and the generation take.
        let whole = e.answer(&p.prefix, &p.tail, &g.prefill, &g.rest, far).unwrap();
        assert!(whole.generated >= 3, "{whole:?}");
        let sc = e.score(&p.prefix, &p.tail, "{\"action\":\"", &["left\"}".into(), "right\"}".into()], far).unwrap();
        let eval = sc.map(|s| s.elapsed).unwrap_or(whole.elapsed / 2);
        assert!(whole.elapsed > eval, "generation must cost something: {whole:?} vs {eval:?}");
        // The estimate must not refuse up front: this tests the deadline *during* the work.
        e.cost.tail_us = 1.0;
        e.cost.gen_us = 1.0;
        let budget = eval + (whole.elapsed - eval) / 3;
        let started = Instant::now();
        let r = e.answer(&p.prefix, &p.tail, &g.prefill, &g.rest, started + budget);
        let took = started.elapsed();
        assert!(matches!(r, Err(EngineError::Deadline(_))), "{r:?} (budget {budget:?}, whole {:?})", whole.elapsed);
        // It stopped at a token boundary after the deadline, not at the end.
        assert!(took < whole.elapsed, "took {took:?}, a whole answer takes {:?}", whole.elapsed);
    }

    /// The retrieved examples open every tail: a request whose examples match
    /// the last one's with the same prefix evaluates only what follows them —
    /// also when another prefix came in between — and the model ranks the
    /// answers as a fresh engine that evaluates everything does.
    #[test]
    fn a_tail_that_starts_like_the_last_one_reuses_its_tokens_and_ranks_the_same() {
        use hybridnav_advice::{Example, prompt_with};
        use hybridnav_protocol::{Policy, Situation};
        let _one = one_at_a_time();
        let all = hybridnav_advice::samples::all(Policy::QLearning);
        let of = |s: Situation| all.iter().find(|t| t.situation() == s).unwrap().clone();
        let (risk, speed) = (of(Situation::HighRiskAvoidance), of(Situation::AdaptiveSpeed));
        let ex = [
            Example {
                summary: "front close, left far".into(),
                answer: r#"{"action":"left"}"#.into(),
                effective: Some(true),
            },
            Example {
                summary: "front close, right far".into(),
                answer: r#"{"action":"right"}"#.into(),
                effective: Some(true),
            },
        ];
        let first = prompt_with(&risk, &ex, true);
        let mut other = risk.clone();
        other.distances_mm = [70, 1500, 300];
        let second = prompt_with(&other, &ex, true);
        assert_eq!(first.prefix, second.prefix);
        let between = prompt_with(&speed, &[], true);
        let far = Instant::now() + Duration::from_secs(30);
        let prefill = "{\"action\":\"";
        let cands = ["left\"}".to_string(), "right\"}".to_string(), "stop\"}".to_string()];
        let mut e = real_engine();
        let a = e.score(&first.prefix, &first.tail, prefill, &cands, far).unwrap().unwrap();
        assert_eq!(a.cached_tokens, 0, "a cold engine evaluates everything: {a:?}");
        let _ = e.score(&between.prefix, &between.tail, prefill, &cands, far).unwrap();
        let b = e.score(&second.prefix, &second.tail, prefill, &cands, far).unwrap().unwrap();
        let (n_prefix, n_tail) = e.token_counts(&second.prefix, &second.tail);
        let (_, n_examples) = e.token_counts(&second.prefix, second.tail.split("Now:").next().unwrap());
        assert!(
            b.cached_tokens >= n_prefix + n_examples - 1 && b.cached_tokens < n_prefix + n_tail,
            "prefix {n_prefix} + examples {n_examples} of {n_tail} tail tokens, reused {b:?}"
        );
        // Kept in place (no other prefix between) or restored from the
        // snapshot: the same KV, so the same bits.
        let mut kept = real_engine();
        let _ = kept.score(&first.prefix, &first.tail, prefill, &cands, far).unwrap();
        let k = kept.score(&second.prefix, &second.tail, prefill, &cands, far).unwrap().unwrap();
        assert_eq!(k.cached_tokens, b.cached_tokens);
        assert_eq!(k.logprobs, b.logprobs, "restored vs kept");
        // Against evaluating the whole tail: the same choice; the numbers move a
        // little, because a different split of the tail into batches runs
        // llama.cpp's matrix kernels with other roundings.
        let fresh = real_engine().score(&second.prefix, &second.tail, prefill, &cands, far).unwrap().unwrap();
        assert_eq!(fresh.cached_tokens, 0);
        assert_eq!(b.best, fresh.best);
        for (x, y) in b.logprobs.iter().zip(&fresh.logprobs) {
            assert!((x - y).abs() < 0.3, "{:?} vs {:?}", b.logprobs, fresh.logprobs);
        }
    }

    /// Logits that rank `order` (token ids) first to last, over a vocabulary of 8.
    fn logits(order: &[usize]) -> Vec<f32> {
        let mut l = vec![-10.0f32; 8];
        for (k, t) in order.iter().enumerate() {
            l[*t] = -(k as f32);
        }
        l
    }

    /// The walk follows the likeliest token among those the remaining
    /// candidates continue with, evaluates a shared run of tokens in one
    /// batch (with the token chosen before it), keeps the closest call as the
    /// margin, and gives up where no token can decide.
    #[test]
    fn the_walk_follows_the_likeliest_candidate_token_and_batches_the_shared_ones() {
        // 1 = "left", 2 = "right", 3 = '"]}', 4 = '","', 5 = "forward".
        let conts = vec![vec![1, 3], vec![1, 4, 1, 4, 5, 3], vec![1, 4, 5, 4, 5, 3], vec![2, 3]];
        let mut asked: Vec<Vec<usize>> = Vec::new();
        // After "left": '","' before '"]}' by 0.5; after 'left","': "forward" by 2.
        let w = walk(&conts, &logits(&[1, 2]), |toks: &[usize]| {
            asked.push(toks.to_vec());
            Ok::<_, ()>(match toks {
                [1] => vec![-10.0, -10.0, -10.0, -1.5, -1.0, -10.0, -10.0, -10.0],
                [4] => logits(&[5, 1]),
                other => panic!("asked for {other:?}"),
            })
        })
        .unwrap()
        .unwrap();
        assert_eq!(w.best, 2, "left, then the comma, then forward: {w:?}");
        assert_eq!(asked, vec![vec![1], vec![4]]);
        assert!((w.margin - 0.5).abs() < 1e-5, "the closest call was the comma's: {w:?}");
        assert!(w.logprobs[3] < w.logprobs[0] && w.logprobs[0] < w.logprobs[2], "{:?}", w.logprobs);

        // Distinct first tokens: one ranking, nothing else evaluated.
        let w = walk(&[vec![1, 3], vec![2, 3], vec![5, 3]], &logits(&[2, 5, 1]), |_: &[usize]| {
            Err::<Vec<f32>, _>("evaluated")
        })
        .unwrap()
        .unwrap();
        assert_eq!((w.best, w.margin), (1, 1.0));

        // Shared tokens before the first branch are evaluated together.
        let mut asked = Vec::new();
        let w = walk(&[vec![4, 4, 1], vec![4, 4, 2]], &logits(&[1]), |toks: &[usize]| {
            asked.push(toks.to_vec());
            Ok::<_, ()>(logits(&[2, 1]))
        })
        .unwrap()
        .unwrap();
        assert_eq!((w.best, asked), (1, vec![vec![4, 4]]));

        // One candidate ends where another goes on, or two are the same: no choice.
        let none = |c: &[Vec<usize>]| walk(c, &logits(&[1]), |_: &[usize]| Ok::<_, ()>(logits(&[3]))).unwrap();
        assert_eq!(none(&[vec![1], vec![1, 3]]), None);
        assert_eq!(none(&[vec![1, 3], vec![1, 3]]), None);
    }

    /// With the real model, a deadlock's candidates (which share first
    /// tokens, so scoring them by their first token is impossible) are
    /// ranked by walking: the engine answers where it would otherwise leave
    /// the choice to generation, its choice is the greedy one — at every
    /// point where it parted from another candidate, its token is at least as
    /// likely as the other's under a fresh evaluation of the whole prompt and
    /// path — and the walked tokens do not stay in the kept state (the same
    /// request again gives the same answer).
    #[test]
    fn the_real_engine_walks_a_deadlocks_candidates_to_the_greedy_choice() {
        use hybridnav_protocol::{Policy, Situation};
        let _one = one_at_a_time();
        let t = hybridnav_advice::samples::all(Policy::QLearning)
            .into_iter()
            .find(|t| t.situation() == Situation::DeadlockResolution)
            .unwrap();
        let p = hybridnav_advice::prompt(&t, &[]);
        let prefill = hybridnav_advice::grammar(&t, None).prefill;
        let (_, conts) = crate::worker::scoring_candidates(&t, &prefill).unwrap();
        let far = Instant::now() + Duration::from_secs(60);
        let mut e = real_engine();
        assert!(e.scoring_tokens(&p.prefix, &p.tail, &prefill, &conts).is_none(), "first tokens are shared");
        e.cfg.walk = false;
        assert_eq!(e.score(&p.prefix, &p.tail, &prefill, &conts, far).unwrap(), None, "without the walk");
        e.cfg.walk = true;
        let a = e.score(&p.prefix, &p.tail, &prefill, &conts, far).unwrap().expect("walked");
        // Asked again, the engine re-evaluates the tail's last token only (the
        // numbers move within the rounding of another batch split); a third
        // time, from the same kept state, the same bits.
        let b = e.score(&p.prefix, &p.tail, &prefill, &conts, far).unwrap().expect("walked");
        let again = e.score(&p.prefix, &p.tail, &prefill, &conts, far).unwrap().expect("walked");
        assert_eq!(a.best, b.best, "{a:?} vs {b:?}");
        assert_eq!((b.best, &b.logprobs), (again.best, &again.logprobs), "the walk left the kept state as it was");
        assert!(a.margin.is_finite() && a.margin >= 0.0, "{a:?}");

        let c = e.candidate_tokens(&p.prefix, &p.tail, &prefill, &conts).unwrap();
        let mut prompt = e.tokenize(&c.rendered_prefix, true);
        prompt.extend_from_slice(&c.tail);
        let chosen = &c.conts[a.best];
        let mut parted = 0;
        for (k, other) in c.conts.iter().enumerate().filter(|(k, _)| *k != a.best) {
            let d = chosen.iter().zip(other).take_while(|(x, y)| x == y).count();
            let mut toks = prompt.clone();
            toks.extend(chosen[..d].iter().map(|&t| LlamaToken(t as i32)));
            let l = e.logits_after(&toks).unwrap();
            assert!(l[chosen[d]] >= l[other[d]] - 0.3, "{} over {} at token {d}", conts[a.best], conts[k]);
            parted = parted.max(d);
        }
        assert!(parted > 0, "some candidate shares the chosen one's first token");
    }

    #[test]
    fn after_a_spike_the_estimate_recovers_and_the_model_runs_again() {
        let mut c = CostModel::new();
        let budget = Duration::from_millis(400);
        // Warm: 2 ms per tail token, 10 ms per generated token, 4 tokens.
        for _ in 0..20 {
            c.tail(2_000.0);
            c.generated_token(10_000.0);
            c.generation("p", 4);
        }
        assert!(c.predict(50, "p", true) < budget);
        // One spike: everything ten times slower, once.
        for _ in 0..5 {
            c.tail(60_000.0);
            c.generated_token(300_000.0);
        }
        assert!(c.predict(50, "p", true) > budget, "the spike shuts requests out");
        // Requests are refused on the estimate alone; each refusal decays it,
        // and within a few the model is allowed to run again.
        let mut refusals = 0;
        while c.predict(50, "p", true) > budget {
            c.refused();
            refusals += 1;
            assert!(refusals < 30, "never recovers: {c:?}");
        }
        assert!(refusals >= 1);
    }
}
