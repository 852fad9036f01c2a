//! The model's own activations at the end of a prompt, read out of llama.cpp.
//!
//! The adapter acts on the last layer's `ffn_down` projection, so training
//! needs, at the prompt's last position, that projection's input (the SwiGLU
//! product, `ffn_swiglu-L`) and the layer's output (the residual stream
//! before the output norm, `l_out-L`). Reimplementing the forward pass to get
//! them would be slow and would only approximate llama.cpp's arithmetic; the
//! probe instead asks llama.cpp's graph scheduler for those two tensors by
//! name (its eval callback, `llama_context_params::cb_eval`). `llama-cpp-2`
//! does not expose that callback, so this module holds its own context
//! through `llama-cpp-sys-2`: the only unsafe code of the crate.

use llama_cpp_sys_2 as sys;
use std::ffi::{CStr, CString, c_void};
use std::path::Path;

/// Why the probe failed.
#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    /// The model file could not be loaded.
    #[error("cannot load {0} as a llama.cpp model")]
    Load(String),
    /// llama.cpp could not create the context.
    #[error("llama.cpp could not create a context")]
    Context,
    /// `llama_decode` failed.
    #[error("llama_decode returned {0}")]
    Decode(i32),
    /// A prompt too long for the context, or empty.
    #[error("a prompt of {0} tokens does not fit a context of {1}")]
    Length(usize, u32),
    /// The graph did not compute a tensor the probe reads.
    #[error("llama.cpp computed no tensor {0} for the last position")]
    Missing(String),
    /// The backend could not be initialised.
    #[error("llama.cpp backend: {0}")]
    Backend(String),
}

/// The last layer at the last prompt position, and the logits there.
#[derive(Debug, Clone, PartialEq)]
pub struct Activations {
    /// The input of the last layer's `ffn_down` (`n_ff` values).
    pub ffn_down_in: Vec<f32>,
    /// The last layer's output, the residual stream before the output norm
    /// (`n_embd` values).
    pub residual: Vec<f32>,
    /// The logits over the whole vocabulary.
    pub logits: Vec<f32>,
}

/// Names of the tensors read, and their last rows once computed.
struct Capture {
    names: [CString; 2],
    rows: [Vec<f32>; 2],
}

/// llama.cpp's eval callback: asked (`ask`) whether a node is wanted, then
/// handed each wanted node once it is computed.
unsafe extern "C" fn observe(t: *mut sys::ggml_tensor, ask: bool, user: *mut c_void) -> bool {
    // SAFETY: `user` is the `Capture` the probe registered and keeps alive
    // (boxed) for the context's lifetime; `t` is a live tensor of the graph
    // being computed, which the scheduler owns for the duration of the call.
    let (cap, t) = unsafe { (&mut *user.cast::<Capture>(), &*t) };
    // SAFETY: ggml tensor names are NUL-terminated within their 64 bytes.
    let name = unsafe { CStr::from_ptr(t.name.as_ptr()) };
    let Some(k) = cap.names.iter().position(|n| n.as_c_str() == name) else {
        // Not ours: not wanted when asked; computing goes on otherwise.
        return !ask;
    };
    if ask {
        return true;
    }
    // One row per output position; none while the prompt's prefix is
    // evaluated without logits. Only plain f32 rows are read.
    let (cols, rows) = (t.ne[0], t.ne[1]);
    if t.type_ != sys::GGML_TYPE_F32 || rows < 1 || cols < 1 || t.nb[0] != 4 {
        return true;
    }
    let mut v = vec![0f32; cols as usize];
    // SAFETY: the row lies inside the tensor (row < ne[1], nb[1] bytes per
    // row, ne[0] contiguous f32 values) and `v` holds exactly that many.
    unsafe {
        sys::ggml_backend_tensor_get(t, v.as_mut_ptr().cast(), (rows as usize - 1) * t.nb[1], v.len() * 4);
    }
    cap.rows[k] = v;
    true
}

/// A model and a context whose graph reports the last layer's activations.
pub struct Probe {
    model: *mut sys::llama_model,
    ctx: *mut sys::llama_context,
    /// Read by `observe` through the pointer the context holds: boxed so it
    /// does not move, dropped after the context.
    capture: Box<Capture>,
    n_ctx: u32,
    n_vocab: usize,
    /// The prefix whose KV sequence 0 holds now.
    prefix: Vec<i32>,
}

impl Probe {
    /// Loads the model at `path` with a context of `n_ctx` tokens on
    /// `threads` threads.
    pub fn load(path: &Path, n_ctx: u32, threads: i32) -> Result<Probe, ProbeError> {
        llm_worker::engine::backend().map_err(|e| ProbeError::Backend(e.to_string()))?;
        let load = || ProbeError::Load(path.display().to_string());
        let cpath = CString::new(path.to_str().ok_or_else(load)?).map_err(|_| load())?;
        // SAFETY: a NUL-terminated path and llama.cpp's default parameters;
        // a null result is handled.
        let model = unsafe { sys::llama_model_load_from_file(cpath.as_ptr(), sys::llama_model_default_params()) };
        if model.is_null() {
            return Err(load());
        }
        // SAFETY: `model` is a loaded model.
        let (layers, n_vocab) =
            unsafe { (sys::llama_model_n_layer(model), sys::llama_vocab_n_tokens(sys::llama_model_get_vocab(model))) };
        let names = [format!("ffn_swiglu-{}", layers - 1), format!("l_out-{}", layers - 1)]
            .map(|n| CString::new(n).unwrap_or_default());
        let mut capture = Box::new(Capture { names, rows: [Vec::new(), Vec::new()] });
        // SAFETY: default parameters, then plain fields; the callback's user
        // data is the boxed capture, which outlives the context (see Drop).
        let ctx = unsafe {
            let mut p = sys::llama_context_default_params();
            p.n_ctx = n_ctx;
            p.n_batch = n_ctx;
            p.n_ubatch = 512;
            p.n_threads = threads;
            p.n_threads_batch = threads;
            p.cb_eval = Some(observe);
            p.cb_eval_user_data = (&mut *capture as *mut Capture).cast();
            sys::llama_init_from_model(model, p)
        };
        if ctx.is_null() {
            // SAFETY: the model was loaded above and is not used again.
            unsafe { sys::llama_model_free(model) };
            return Err(ProbeError::Context);
        }
        Ok(Probe { model, ctx, capture, n_ctx, n_vocab: n_vocab.max(0) as usize, prefix: Vec::new() })
    }

    fn decode(&mut self, tokens: &[i32]) -> Result<(), ProbeError> {
        let mut t = tokens.to_vec();
        // SAFETY: `t` outlives the call; a batch from `llama_batch_get_one`
        // borrows it, continues the sequence's positions and asks for the
        // last token's logits only.
        let rc = unsafe { sys::llama_decode(self.ctx, sys::llama_batch_get_one(t.as_mut_ptr(), t.len() as i32)) };
        if rc != 0 { Err(ProbeError::Decode(rc)) } else { Ok(()) }
    }

    /// Evaluates `prefix` then `tail` (as the llm-worker does: the prefix's
    /// KV is kept while consecutive prompts share it) and returns the last
    /// position's activations.
    pub fn run(&mut self, prefix: &[i32], tail: &[i32]) -> Result<Activations, ProbeError> {
        let n = prefix.len() + tail.len();
        if tail.is_empty() || n + 1 >= self.n_ctx as usize {
            return Err(ProbeError::Length(n, self.n_ctx));
        }
        // SAFETY: the context is live; its memory handle is valid for it.
        let mem = unsafe { sys::llama_get_memory(self.ctx) };
        if self.prefix != prefix {
            // SAFETY: as above.
            unsafe { sys::llama_memory_clear(mem, true) };
            self.prefix.clear();
            if !prefix.is_empty() {
                self.decode(prefix)?;
            }
            self.prefix = prefix.to_vec();
        } else {
            // SAFETY: as above; removes the last tail's positions.
            unsafe { sys::llama_memory_seq_rm(mem, 0, prefix.len() as i32, -1) };
        }
        self.capture.rows = [Vec::new(), Vec::new()];
        self.decode(tail)?;
        // SAFETY: the last decode produced logits for its last token, a row
        // of n_vocab floats owned by the context until the next decode.
        let logits = unsafe {
            let p = sys::llama_get_logits_ith(self.ctx, -1);
            if p.is_null() {
                return Err(ProbeError::Missing("logits".into()));
            }
            std::slice::from_raw_parts(p, self.n_vocab).to_vec()
        };
        let [ffn_down_in, residual] = std::mem::take(&mut self.capture.rows);
        for (v, name) in [&ffn_down_in, &residual].into_iter().zip(&self.capture.names) {
            if v.is_empty() {
                return Err(ProbeError::Missing(name.to_string_lossy().into_owned()));
            }
        }
        Ok(Activations { ffn_down_in, residual, logits })
    }
}

impl Drop for Probe {
    fn drop(&mut self) {
        // SAFETY: both were created in `load` and are freed once, the context
        // (which calls back into `capture`) first.
        unsafe {
            sys::llama_free(self.ctx);
            sys::llama_model_free(self.model);
        }
    }
}
