//! What follows the last layer: the output RMS norm and the (tied) token
//! embeddings, read from the model's GGUF with candle, so that a candidate's
//! logit can be recomputed — and differentiated — from the residual stream.

use candle_core::quantized::gguf_file;
use candle_core::{D, Device, Tensor};
use std::path::Path;

/// Why the head could not be read.
#[derive(Debug, thiserror::Error)]
pub enum HeadError {
    /// The file could not be opened.
    #[error("cannot open {0}: {1}")]
    Open(String, std::io::Error),
    /// The GGUF lacks a tensor or key the head needs, or candle failed.
    #[error("{0}")]
    Candle(#[from] candle_core::Error),
    /// A key is missing.
    #[error("the model has no {0}")]
    Missing(&'static str),
}

/// The output norm's weights, its epsilon and the embedding matrix.
#[derive(Debug, Clone)]
pub struct Head {
    /// Output norm weights, `(n_embd,)`.
    pub norm: Tensor,
    /// RMS norm epsilon.
    pub eps: f64,
    /// Token embeddings (= the output projection), `(n_vocab, n_embd)`.
    pub embeddings: Tensor,
    /// Layers of the model.
    pub layers: usize,
}

impl Head {
    /// Reads the head of a llama-architecture GGUF (dequantised to f32).
    pub fn load(path: &Path) -> Result<Head, HeadError> {
        let mut f = std::fs::File::open(path).map_err(|e| HeadError::Open(path.display().to_string(), e))?;
        let content = gguf_file::Content::read(&mut f)?;
        let eps = content
            .metadata
            .get("llama.attention.layer_norm_rms_epsilon")
            .ok_or(HeadError::Missing("llama.attention.layer_norm_rms_epsilon"))?
            .to_f32()?;
        let layers =
            content.metadata.get("llama.block_count").ok_or(HeadError::Missing("llama.block_count"))?.to_u32()?;
        let dev = Device::Cpu;
        let norm = content.tensor(&mut f, "output_norm.weight", &dev)?.dequantize(&dev)?;
        // SmolLM2 ties its output projection to the embeddings; a model with
        // its own `output.weight` uses that.
        let embeddings = match content.tensor(&mut f, "output.weight", &dev) {
            Ok(t) => t,
            Err(_) => content.tensor(&mut f, "token_embd.weight", &dev)?,
        }
        .dequantize(&dev)?;
        Ok(Head { norm, eps: f64::from(eps), embeddings, layers: layers as usize })
    }

    /// The rows of the output projection for `ids` (`(N, K)` u32), `(N, K, n_embd)`.
    pub fn rows(&self, ids: &Tensor) -> candle_core::Result<Tensor> {
        let (n, k) = ids.dims2()?;
        self.embeddings.index_select(&ids.flatten_all()?, 0)?.reshape((n, k, ()))
    }

    /// The logits of candidate rows `rows` (`(N, K, n_embd)`, from
    /// [`Head::rows`]) given the residual stream `residual` (`(N, n_embd)`):
    /// `rows · (norm ⊙ residual / rms(residual))`, `(N, K)`.
    pub fn logits(&self, residual: &Tensor, rows: &Tensor) -> candle_core::Result<Tensor> {
        let rms = (residual.sqr()?.mean_keepdim(D::Minus1)? + self.eps)?.sqrt()?;
        let normed = residual.broadcast_div(&rms)?.broadcast_mul(&self.norm)?;
        rows.broadcast_mul(&normed.unsqueeze(1)?)?.sum(D::Minus1)
    }
}
