//! # hybridnav-lora — oracle-labelled decisions distilled into a LoRA adapter
//!
//! Step 8 of the advice issue (docs/lora.md). Where the llm-worker ranks
//! candidate answers by the model's first-token logits, this crate trains a
//! low-rank adapter that moves those logits toward the candidates the oracle
//! found acceptable, and writes it as a GGUF adapter the worker loads
//! (`llm.lora`).
//!
//! The pipeline, one module per step:
//! 1. [`data`] reads `loadgen sim --oracle --decisions` records (the trigger
//!    and every candidate's counterfactual score) and rebuilds each prompt
//!    with the prompt-builder's own functions;
//! 2. [`probe`] evaluates it in llama.cpp, tokenised by the worker's own
//!    engine (`LlamaEngine::scoring_tokens`), and reads the last layer's
//!    activations at the last position out of llama.cpp's graph;
//! 3. [`head`] recomputes the candidates' logits from those (output norm and
//!    tied embeddings from the GGUF), [`train`] fits the adapter with candle;
//! 4. [`adapter`] writes the GGUF.
//!
//! Only the last layer's `ffn_down` is adapted: at the last position its
//! effect on the logits is a closed form of two cached vectors, so training
//! costs seconds, not a backward pass through 30 layers on two cores; and it
//! changes no key or value, so the worker's prefix KV cache stays valid.

pub mod adapter;
pub mod data;
pub mod head;
pub mod probe;
pub mod train;

use data::Labelled;
use llm_worker::engine::LlamaEngine;
use probe::{Activations, Probe, ProbeError};
use train::Example;

/// `l`'s prompt evaluated as the worker evaluates it: each candidate's first
/// token and the activations at the last position ([`example`] makes the
/// training example of them); `Ok(None)` when the worker could not rank its
/// candidates by their first tokens (it would generate instead).
pub fn featurise(
    engine: &LlamaEngine,
    probe: &mut Probe,
    l: &Labelled,
) -> Result<Option<(Vec<u32>, Activations)>, ProbeError> {
    let Some(st) = engine.scoring_tokens(&l.prefix, &l.tail, &l.prefill, &l.continuations) else {
        return Ok(None);
    };
    let all: Vec<i32> = engine.prompt_tokens(&st).iter().map(|t| t.0).collect();
    let (prefix, tail) = all.split_at(all.len() - st.tail.len());
    let act = probe.run(prefix, tail)?;
    Ok(Some((st.firsts.iter().map(|&i| i as u32).collect(), act)))
}

/// The training example of `l` from its features: the activations and the
/// candidates' first tokens, with the oracle's verdict on each candidate.
pub fn example(l: &Labelled, ffn_down_in: Vec<f32>, residual: Vec<f32>, ids: Vec<u32>) -> Example {
    Example {
        ffn_down_in,
        residual,
        ids,
        acceptable: (0..l.scores.len()).map(|i| l.acceptable(i)).collect(),
        regret: (0..l.scores.len()).map(|i| l.regret(i)).collect(),
    }
}

/// How often one advisor's choices were acceptable, and their mean regret.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Score {
    /// Decisions.
    pub decisions: usize,
    /// Of which the choice was acceptable.
    pub acceptable: usize,
    /// Mean regret of the choice (oracle score units).
    pub mean_regret: f32,
}

impl Score {
    fn add(&mut self, ok: bool, regret: f32) {
        self.mean_regret = (self.mean_regret * self.decisions as f32 + regret) / (self.decisions + 1) as f32;
        self.decisions += 1;
        self.acceptable += usize::from(ok);
    }
}

/// Per situation and over all: the choices `chosen` (candidate indices, one
/// per decision of `labelled`) scored against the oracle.
pub fn evaluate(labelled: &[Labelled], chosen: &[usize]) -> std::collections::BTreeMap<String, Score> {
    let mut out = std::collections::BTreeMap::<String, Score>::new();
    for (l, &c) in labelled.iter().zip(chosen) {
        for key in [l.situation.as_str(), "all"] {
            out.entry(key.to_string()).or_default().add(l.acceptable(c), l.regret(c));
        }
    }
    out
}
