//! The adapter as a GGUF file llama.cpp loads (`llama_adapter_lora_init`):
//! `general.type = adapter`, `adapter.type = lora`, `adapter.lora.alpha`, and
//! the tensors `blk.L.ffn_down.weight.lora_a` (`n_ff` × rank in ggml's
//! column-first order, i.e. `(rank, n_ff)` row-major) and `.lora_b`
//! (`(n_embd, rank)`), in f32. Written with candle's GGUF writer.

use crate::train::Adapter;
use candle_core::quantized::{GgmlDType, QTensor, gguf_file};
use std::path::Path;

/// Why the adapter could not be written.
#[derive(Debug, thiserror::Error)]
pub enum AdapterError {
    /// The file could not be created or written.
    #[error("cannot write {0}: {1}")]
    Io(String, std::io::Error),
    /// candle failed to serialise it.
    #[error("{0}")]
    Candle(#[from] candle_core::Error),
}

/// The base tensor the adapter modifies in a model of `layers` layers.
pub fn target_tensor(layers: usize) -> String {
    format!("blk.{}.ffn_down.weight", layers.saturating_sub(1))
}

/// Writes `adapter` for a llama-architecture model of `layers` layers to `path`.
pub fn write(adapter: &Adapter, layers: usize, path: &Path) -> Result<(), AdapterError> {
    let io = |e| AdapterError::Io(path.display().to_string(), e);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let base = target_tensor(layers);
    let a = QTensor::quantize(&adapter.a, GgmlDType::F32)?;
    let b = QTensor::quantize(&adapter.b, GgmlDType::F32)?;
    let (na, nb) = (format!("{base}.lora_a"), format!("{base}.lora_b"));
    let arch = gguf_file::Value::String("llama".into());
    let kind = gguf_file::Value::String("adapter".into());
    let lora = gguf_file::Value::String("lora".into());
    let alpha = gguf_file::Value::F32(adapter.alpha);
    let meta = [
        ("general.architecture", &arch),
        ("general.type", &kind),
        ("adapter.type", &lora),
        ("adapter.lora.alpha", &alpha),
    ];
    // Written beside and renamed, so that a failed write leaves no half file.
    let tmp = path.with_extension("gguf.partial");
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    gguf_file::write(&mut f, &meta, &[(na.as_str(), &a), (nb.as_str(), &b)])?;
    f.sync_all().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
