//! DQN inference: a small f32 MLP (the Cortex-M4F has a single-precision FPU)
//! loaded from a versioned, CRC-checked weight blob. Training happens off
//! the board (paper §3.2); the MCU only runs the forward pass.
//!
//! ## Inputs
//!
//! A network reads [`DQN_INPUTS`] = 9 or [`DQN_HISTORY_INPUTS`] = 12 values
//! (its blob's first width says which), laid out by [`dqn_inputs`]:
//!
//! * 9, the reactive inputs: the three distances divided by the maximum range
//!   (0..1), sin and cos of the goal bearing (0 and 1 when unknown), and the
//!   previous action one-hot (4);
//! * 12: the same, with the change of each distance over the last
//!   [`HISTORY_STEPS`] control steps (200 ms, [`History`]) between the bearing
//!   and the one-hot: `5 · (now − then)` in range units, clamped to ±1 (0 until
//!   an episode has that many steps). One reading cannot tell a mover closing in
//!   from a wall the robot drives at; two can.
//!
//! Outputs: one value per action; the policy is the argmax.
//!
//! ## Blob format
//!
//! ```text
//! off       size     field
//!   0          4     magic "HNDQ"
//!   4          2     format version, u16 LE (1)
//!   6          1     L, number of layers (1..=4)
//!   7          1     flags: bit 0 = trained (written by `loadgen train-dqn`); other bits 0
//!   8         16     name, ASCII, zero-padded
//!  24     2(L+1)     widths, u16 LE: inputs (9 or 12), hidden…, outputs (4); each ≤ 64
//!   …          …     per layer l: W_l (out×in f32 LE, row-major, W[o][i]) then b_l (out f32 LE)
//!   …          4     CRC-32/ISO-HDLC of all bytes before it, u32 LE
//! ```
//!
//! Hidden layers use ReLU; the last layer is linear.

use crate::qlearning::BLOB_CRC;
use hybridnav_protocol::{Action, N_ACTIONS};

/// Inputs of a reactive network (distances, bearing, previous action).
pub const DQN_INPUTS: usize = 9;
/// Inputs of a network that also sees how each distance changed
/// ([`History`]).
pub const DQN_HISTORY_INPUTS: usize = 12;
/// The widest input a network may have: the length of [`Inputs`].
pub const MAX_DQN_INPUTS: usize = DQN_HISTORY_INPUTS;
/// A network's inputs; a network of `n` inputs reads the first `n`.
pub type Inputs = [f32; MAX_DQN_INPUTS];
/// Control steps (10 ms) between a reading and the earlier one it is
/// compared with in the 12-input layout: 200 ms, in which the robot at top
/// speed moves 60 mm — twice the readings' noise at 1 m (σ 20 mm each).
pub const HISTORY_STEPS: usize = 20;
/// The change of a normalised distance is multiplied by this before the
/// clamp to ±1: a change of 0.4 m in 200 ms (2 m/s) saturates.
const DELTA_GAIN: f32 = 5.0;
/// Widest layer accepted.
pub const MAX_WIDTH: usize = 64;
/// Most layers accepted.
pub const MAX_LAYERS: usize = 4;
/// Blob format version.
pub const DQN_FORMAT_VERSION: u16 = 1;
const MAGIC: &[u8; 4] = b"HNDQ";
const HEADER: usize = 24;
/// Blob flag: the weights were trained (not set by hand).
pub const FLAG_TRAINED: u8 = 1;

/// The blob the firmware ships: `dqn-trained-v5`, a 9-16-16-4 network trained
/// in the simulator on 200 generated BARN-style worlds and the training maps
/// (`loadgen train-dqn`: DQN from the demonstrations of the hand-set network
/// under a side guard, which also labels the learner's own states — DAgger;
/// command, seed, time and learning curve in docs/experiment.md). Its header
/// says it was trained.
pub static DEFAULT_BLOB: &[u8] = include_bytes!("../blobs/dqn-trained-v5.bin");

/// The hand-set reactive network (see `examples/write_reactive_blob.rs`): not
/// trained, the baseline a trained blob is compared with.
pub static REACTIVE_BLOB: &[u8] = include_bytes!("../blobs/dqn-reactive-v1.bin");

/// Why a blob was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BlobError {
    /// Shorter than its header says, or longer.
    Length,
    /// Not a DQN blob.
    Magic,
    /// Unknown format version.
    Version(u16),
    /// Layer count or widths out of range, or not 9 or 12 inputs / 4 outputs.
    Shape,
    /// CRC mismatch.
    Crc,
    /// A weight is NaN or infinite.
    NotFinite,
    /// Flag bits this firmware does not know.
    Flags(u8),
    /// More weights and biases than [`MAX_PARAMS`].
    TooLarge(usize),
}

impl core::fmt::Display for BlobError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            BlobError::Length => f.write_str("DQN blob length does not match its header"),
            BlobError::Magic => f.write_str("not a hybridnav DQN blob (magic)"),
            BlobError::Version(v) => write!(f, "unknown DQN blob format version {v}"),
            BlobError::Shape => f.write_str("DQN blob shape is not 9 or 12 inputs → ≤64-wide layers → 4 outputs"),
            BlobError::Crc => f.write_str("DQN blob CRC mismatch"),
            BlobError::NotFinite => f.write_str("DQN blob holds a NaN or infinite weight"),
            BlobError::Flags(v) => write!(f, "DQN blob has unknown flag bits {v:#04x}"),
            BlobError::TooLarge(n) => write!(f, "DQN blob has {n} weights, more than the firmware's {MAX_PARAMS}"),
        }
    }
}

/// Most weights and biases a network may hold: 4× the shipped 9-16-16-4
/// (500), e.g. 9-32-32-4 (1 540). The motor-path budget is the tighter bound:
/// at ~2 instructions per weight, 5 % of the 2 ms budget (≈ 2 100 instructions
/// at the CPI bound, docs/firmware-qemu.md) leaves room for about 600.
pub const MAX_PARAMS: usize = 2048;

/// A validated network. The weights are parsed once, at load, into an aligned
/// `f32` array in RAM, so that [`Mlp::forward`] reads them with one `VLDR`
/// each from zero-wait SRAM instead of unaligned byte groups from flash
/// (8 KiB of RAM; the blob itself is not kept).
#[derive(Clone, Debug)]
pub struct Mlp {
    params: [f32; MAX_PARAMS],
    widths: [usize; MAX_LAYERS + 1],
    layers: usize,
    name: [u8; 16],
    crc: u32,
    flags: u8,
}

fn params_of(widths: &[usize]) -> usize {
    widths.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
}

impl Mlp {
    /// Validates a blob (magic, version, shape, length, CRC, finite weights)
    /// and loads its weights.
    pub fn from_blob(blob: &[u8]) -> Result<Mlp, BlobError> {
        if blob.len() < HEADER + 4 {
            return Err(BlobError::Length);
        }
        if &blob[0..4] != MAGIC {
            return Err(BlobError::Magic);
        }
        let version = u16::from_le_bytes([blob[4], blob[5]]);
        if version != DQN_FORMAT_VERSION {
            return Err(BlobError::Version(version));
        }
        let layers = blob[6] as usize;
        let flags = blob[7];
        if flags & !FLAG_TRAINED != 0 {
            return Err(BlobError::Flags(flags));
        }
        if layers == 0 || layers > MAX_LAYERS {
            return Err(BlobError::Shape);
        }
        let widths_end = HEADER + 2 * (layers + 1);
        if blob.len() < widths_end + 4 {
            return Err(BlobError::Length);
        }
        let mut widths = [0usize; MAX_LAYERS + 1];
        for (i, w) in widths.iter_mut().take(layers + 1).enumerate() {
            *w = u16::from_le_bytes([blob[HEADER + 2 * i], blob[HEADER + 2 * i + 1]]) as usize;
            if *w == 0 || *w > MAX_WIDTH {
                return Err(BlobError::Shape);
            }
        }
        if !matches!(widths[0], DQN_INPUTS | DQN_HISTORY_INPUTS) || widths[layers] != N_ACTIONS {
            return Err(BlobError::Shape);
        }
        let n = params_of(&widths[..=layers]);
        if blob.len() != widths_end + 4 * n + 4 {
            return Err(BlobError::Length);
        }
        if n > MAX_PARAMS {
            return Err(BlobError::TooLarge(n));
        }
        let crc_at = blob.len() - 4;
        let crc = u32::from_le_bytes([blob[crc_at], blob[crc_at + 1], blob[crc_at + 2], blob[crc_at + 3]]);
        if BLOB_CRC.checksum(&blob[..crc_at]) != crc {
            return Err(BlobError::Crc);
        }
        let mut params = [0f32; MAX_PARAMS];
        let (words, _) = blob[widths_end..crc_at].as_chunks::<4>();
        for (p, w) in params.iter_mut().zip(words) {
            *p = f32::from_le_bytes(*w);
            if !p.is_finite() {
                return Err(BlobError::NotFinite);
            }
        }
        let mut name = [0u8; 16];
        name.copy_from_slice(&blob[8..24]);
        Ok(Mlp { params, widths, layers, name, crc, flags })
    }

    /// The blob's name (up to 16 ASCII bytes).
    pub fn name(&self) -> &str {
        let end = self.name.iter().position(|b| *b == 0).unwrap_or(16);
        core::str::from_utf8(&self.name[..end]).unwrap_or("?")
    }

    /// Whether the blob says its weights were trained (flag bit 0), read from
    /// its header — never assumed.
    pub fn trained(&self) -> bool {
        self.flags & FLAG_TRAINED != 0
    }

    /// The blob's CRC, which identifies it in reports.
    pub fn crc(&self) -> u32 {
        self.crc
    }

    /// Layer widths, inputs first.
    pub fn widths(&self) -> &[usize] {
        &self.widths[..=self.layers]
    }

    /// Number of weights and biases.
    pub fn params(&self) -> usize {
        params_of(self.widths())
    }

    /// The forward pass. Every output is `b[o] + w[o][0]·x[0] + w[o][1]·x[1] + …`
    /// summed in that order (never reassociated, never fused), so it is
    /// bit-identical on the host and the MCU and to the blob's reference
    /// semantics (but for the sign of an exact zero where the first layer takes
    /// a one-hot as a lookup, [`dense_one_hot`]); only the instructions differ by
    /// layer width (see [`layer`]).
    pub fn forward(&self, input: &Inputs) -> [f32; N_ACTIONS] {
        self.forward_in(input, &mut Scratch::default())
    }

    /// [`Mlp::forward`] with the activations in `scratch`, which the caller
    /// keeps between calls: the controller's step then spends no instructions
    /// zeroing 512 bytes of stack (≈ 450 instructions under QEMU).
    pub fn forward_in(&self, input: &Inputs, scratch: &mut Scratch) -> [f32; N_ACTIONS] {
        let [x, y] = &mut scratch.0;
        // The first layer reads the input where it is, and takes the previous
        // action's one-hot as a lookup when it is one (see [`dense_one_hot`]).
        let (n0, n1) = (self.widths[0], self.widths[1]);
        let (w, bias) = self.params[..n0 * n1 + n1].split_at(n0 * n1);
        let relu = self.layers > 1;
        if n0 == DQN_HISTORY_INPUTS {
            first_layer::<DQN_HISTORY_INPUTS, { DQN_HISTORY_INPUTS - N_ACTIONS }>(w, bias, input, relu, &mut x[..n1]);
        } else {
            first_layer::<DQN_INPUTS, { DQN_INPUTS - N_ACTIONS }>(w, bias, input, relu, &mut x[..n1]);
        }
        let (mut a, mut b) = (x, y);
        let mut at = n0 * n1 + n1;
        for l in 1..self.layers {
            let (n_in, n_out) = (self.widths[l], self.widths[l + 1]);
            let w = &self.params[at..at + n_in * n_out];
            let bias = &self.params[at + n_in * n_out..at + n_in * n_out + n_out];
            at += n_in * n_out + n_out;
            let (x, y) = (&a[..n_in], &mut b[..n_out]);
            if l + 1 < self.layers {
                layer::<true>(w, bias, x, y);
            } else {
                layer::<false>(w, bias, x, y);
            }
            core::mem::swap(&mut a, &mut b);
        }
        let mut out = [0f32; N_ACTIONS];
        out.copy_from_slice(&a[..N_ACTIONS]);
        out
    }
}

/// The activations of [`Mlp::forward_in`]: two layers' worth, reused between
/// calls (their contents do not matter; every layer writes before it reads).
#[derive(Clone, Debug)]
pub struct Scratch([[f32; MAX_WIDTH]; 2]);

impl Default for Scratch {
    fn default() -> Self {
        Scratch([[0.0; MAX_WIDTH]; 2])
    }
}

/// One layer `y = act(W·x + b)`, by input width: the common widths get a
/// kernel of their own ([`dense`]), the rest the plain loop ([`dense_any`]).
#[inline(always)]
fn layer<const RELU: bool>(w: &[f32], b: &[f32], x: &[f32], y: &mut [f32]) {
    match x.len() {
        4 => dense::<4, RELU>(w, b, x, y),
        8 => dense::<8, RELU>(w, b, x, y),
        DQN_INPUTS => dense::<DQN_INPUTS, RELU>(w, b, x, y),
        12 => dense::<12, RELU>(w, b, x, y),
        16 => dense::<16, RELU>(w, b, x, y),
        32 => dense::<32, RELU>(w, b, x, y),
        _ => dense_any::<RELU>(w, b, x, y),
    }
}

/// [`layer`] for `N` inputs known at compile time: see [`rows`].
#[inline(always)]
fn dense<const N: usize, const RELU: bool>(w: &[f32], b: &[f32], x: &[f32], y: &mut [f32]) {
    rows::<N, N, false, RELU>(w, b, x, 0, y);
}

/// The first layer of a network of `N` inputs, `D = N − 4` of them before
/// the previous action's one-hot: [`dense_one_hot`] when the tail is one, the
/// plain sums otherwise.
#[inline(always)]
fn first_layer<const N: usize, const D: usize>(w: &[f32], b: &[f32], x: &Inputs, relu: bool, y: &mut [f32]) {
    match (one_hot::<N>(x), relu) {
        (Some(k), true) => dense_one_hot::<N, D, true>(w, b, x, k, y),
        (Some(k), false) => dense_one_hot::<N, D, false>(w, b, x, k, y),
        (None, true) => dense::<N, true>(w, b, x, y),
        (None, false) => dense::<N, false>(w, b, x, y),
    }
}

/// Which action the four inputs before `N` name, when they are a one-hot (one
/// exact 1.0, the rest zeros) — as [`dqn_inputs`] always makes them.
#[inline(always)]
fn one_hot<const N: usize>(x: &Inputs) -> Option<usize> {
    let t = &x[N - N_ACTIONS..N];
    match (t[0] == 1.0, t[1] == 1.0, t[2] == 1.0, t[3] == 1.0) {
        (true, false, false, false) if t[1] == 0.0 && t[2] == 0.0 && t[3] == 0.0 => Some(0),
        (false, true, false, false) if t[0] == 0.0 && t[2] == 0.0 && t[3] == 0.0 => Some(1),
        (false, false, true, false) if t[0] == 0.0 && t[1] == 0.0 && t[3] == 0.0 => Some(2),
        (false, false, false, true) if t[0] == 0.0 && t[1] == 0.0 && t[2] == 0.0 => Some(3),
        _ => None,
    }
}

/// The first layer when the previous action enters as a one-hot: each row's
/// sum is `b + w[0]·x[0] + … + w[D−1]·x[D−1] + w[D + k]` — four columns become
/// a lookup instead of four multiply-accumulates (~80 instructions of a
/// forward pass on the Cortex-M4). The same value as the plain sum: `1·w` is
/// exact and adding `0·w` leaves a sum unchanged, except that `−0 + +0` gives
/// `+0`, so an output can differ only in the sign of an exact zero (which
/// neither ReLU, the next layer's sums nor the argmax can tell apart).
#[inline(always)]
fn dense_one_hot<const N: usize, const D: usize, const RELU: bool>(
    w: &[f32],
    b: &[f32],
    x: &Inputs,
    k: usize,
    y: &mut [f32],
) {
    rows::<N, D, true, RELU>(w, b, x, D + k.min(N_ACTIONS - 1), y);
}

/// The kernel of [`dense`] and [`dense_one_hot`]: rows of `STRIDE` weights,
/// of which the first `N` multiply the inputs in order and, with `HOT`, the
/// one at `hot` is added last (its input is 1). `N`, `STRIDE` and `HOT` are
/// known at compile time, so the inputs stay in FPU registers; rows go four at
/// a time (four sums in flight, one loop trip per four rows), so each weight
/// costs one load and one multiply-accumulate (`VLDR` + chained `VMLA`, which
/// rounds the product before the add, as `acc += w * x` does on the host).
/// Each sum keeps its own order.
#[inline(always)]
fn rows<const STRIDE: usize, const N: usize, const HOT: bool, const RELU: bool>(
    w: &[f32],
    b: &[f32],
    x: &[f32],
    hot: usize,
    y: &mut [f32],
) {
    let Some((xs, _)) = x.split_first_chunk::<N>() else { return };
    let (rows, _) = w.as_chunks::<STRIDE>();
    let (quads, rest) = rows.as_chunks::<4>();
    let (b_quads, b_rest) = b.as_chunks::<4>();
    let (y_quads, y_rest) = y.as_chunks_mut::<4>();
    let last = |acc: f32, row: &[f32; STRIDE]| if HOT { acc + row[hot] } else { acc };
    for ((r, bq), yq) in quads.iter().zip(b_quads).zip(y_quads.iter_mut()) {
        let mut acc = *bq;
        for i in 0..N {
            for k in 0..4 {
                acc[k] += r[k][i] * xs[i];
            }
        }
        for k in 0..4 {
            yq[k] = act::<RELU>(last(acc[k], &r[k]));
        }
    }
    for ((row, bo), yo) in rest.iter().zip(b_rest).zip(y_rest.iter_mut()) {
        let mut acc = *bo;
        for i in 0..N {
            acc += row[i] * xs[i];
        }
        *yo = act::<RELU>(last(acc, row));
    }
}

/// ReLU or the identity.
#[inline(always)]
fn act<const RELU: bool>(v: f32) -> f32 {
    if RELU && v < 0.0 { 0.0 } else { v }
}

/// [`dense`] for widths without a kernel of their own: the same sums, in the
/// same order.
fn dense_any<const RELU: bool>(w: &[f32], b: &[f32], x: &[f32], y: &mut [f32]) {
    for ((row, bo), yo) in w.chunks_exact(x.len()).zip(b).zip(y.iter_mut()) {
        let mut acc = *bo;
        for (wi, xi) in row.iter().zip(x) {
            acc += wi * xi;
        }
        *yo = act::<RELU>(acc);
    }
}

/// sin and cos of `x` in f32: range reduction to [−π/2, π/2] and odd/even
/// Taylor polynomials to x¹¹/x¹⁰ (error below 1e-6 there; checked against std
/// in the tests). Written here because `libm::sinf`/`cosf` compute in f64,
/// which the Cortex-M4F's single-precision FPU lacks: ~1 200 instructions each
/// under QEMU, against ~40 for this.
pub fn sin_cos(x: f32) -> (f32, f32) {
    use core::f32::consts::{FRAC_PI_2, PI, TAU};
    if !x.is_finite() {
        return (0.0, 1.0);
    }
    // Into (−π, π].
    let mut r = x - TAU * libm::floorf((x + PI) / TAU);
    if r <= -PI {
        r += TAU;
    }
    // sin(π − r) = sin r, cos(π − r) = −cos r: fold into [−π/2, π/2].
    let (r, cos_sign) = if r > FRAC_PI_2 {
        (PI - r, -1.0)
    } else if r < -FRAC_PI_2 {
        (-PI - r, -1.0)
    } else {
        (r, 1.0)
    };
    let r2 = r * r;
    let sin = r
        * (1.0
            + r2 * (-1.0 / 6.0
                + r2 * (1.0 / 120.0 + r2 * (-1.0 / 5040.0 + r2 * (1.0 / 362_880.0 - r2 / 39_916_800.0)))));
    let cos = 1.0 + r2 * (-0.5 + r2 * (1.0 / 24.0 + r2 * (-1.0 / 720.0 + r2 * (1.0 / 40_320.0 - r2 / 3_628_800.0))));
    (sin, cos_sign * cos)
}

/// The network inputs of a situation in the layout of a network of `width`
/// inputs (see the module docs): `earlier_mm` is the reading
/// [`HISTORY_STEPS`] steps before `distances_mm` ([`History::earlier`]; `None`
/// reads as no change), used by the 12-input layout alone. The entries a
/// network does not read are 0.
pub fn dqn_inputs(
    width: usize,
    distances_mm: [u16; 3],
    earlier_mm: Option<[u16; 3]>,
    max_range_mm: u16,
    bearing_rad: Option<f32>,
    prev: Action,
) -> Inputs {
    let range = f32::from(max_range_mm.max(1));
    let unit = |mm: u16| {
        let d = f32::from(mm) / range;
        if d > 1.0 { 1.0 } else { d }
    };
    let mut x = [0f32; MAX_DQN_INPUTS];
    for i in 0..3 {
        x[i] = unit(distances_mm[i]);
    }
    let (s, c) = match bearing_rad {
        Some(b) => sin_cos(b),
        None => (0.0, 1.0),
    };
    x[3] = s;
    x[4] = c;
    let hot = if width == DQN_HISTORY_INPUTS {
        if let Some(e) = earlier_mm {
            for i in 0..3 {
                x[5 + i] = (DELTA_GAIN * (x[i] - unit(e[i]))).clamp(-1.0, 1.0);
            }
        }
        DQN_HISTORY_INPUTS - N_ACTIONS
    } else {
        DQN_INPUTS - N_ACTIONS
    };
    x[hot + prev.index()] = 1.0;
    x
}

/// The sanitised readings of the last [`HISTORY_STEPS`] control steps, for
/// the 12-input layout: the controller (and the trainer's model of it) pushes
/// each step's readings after the step has used them, so that
/// [`History::earlier`] at a step is the reading [`HISTORY_STEPS`] steps
/// before it. A ring of fixed size (120 bytes); cleared with each episode.
#[derive(Clone, Debug)]
pub struct History {
    buf: [[u16; 3]; HISTORY_STEPS],
    next: usize,
    len: usize,
}

impl Default for History {
    fn default() -> Self {
        History { buf: [[0; 3]; HISTORY_STEPS], next: 0, len: 0 }
    }
}

impl History {
    /// Keeps a step's readings, forgetting the oldest.
    pub fn push(&mut self, distances_mm: [u16; 3]) {
        self.buf[self.next] = distances_mm;
        self.next = if self.next + 1 == HISTORY_STEPS { 0 } else { self.next + 1 };
        if self.len < HISTORY_STEPS {
            self.len += 1;
        }
    }

    /// The reading [`HISTORY_STEPS`] steps before the current one, once that
    /// many have been pushed.
    pub fn earlier(&self) -> Option<[u16; 3]> {
        (self.len == HISTORY_STEPS).then(|| self.buf[self.next])
    }

    /// Forgets every reading (a new episode).
    pub fn clear(&mut self) {
        self.len = 0;
        self.next = 0;
    }
}

/// Writes a blob from its parts (tools and tests; the MCU only reads blobs).
/// `params` holds each layer's W (row-major) then b; `flags` e.g.
/// [`FLAG_TRAINED`]. Returns the blob length, or `None` when the shape is
/// invalid or `out` is too small.
pub fn write_blob(name: &str, widths: &[usize], params: &[f32], flags: u8, out: &mut [u8]) -> Option<usize> {
    let layers = widths.len().checked_sub(1)?;
    if layers == 0 || layers > MAX_LAYERS || params.len() != params_of(widths) {
        return None;
    }
    let len = HEADER + 2 * widths.len() + 4 * params.len() + 4;
    if out.len() < len || name.len() > 16 || widths.iter().any(|w| *w == 0 || *w > MAX_WIDTH) {
        return None;
    }
    out[..len].fill(0);
    out[0..4].copy_from_slice(MAGIC);
    out[4..6].copy_from_slice(&DQN_FORMAT_VERSION.to_le_bytes());
    out[6] = layers as u8;
    out[7] = flags;
    out[8..8 + name.len()].copy_from_slice(name.as_bytes());
    let mut at = HEADER;
    for w in widths {
        out[at..at + 2].copy_from_slice(&(*w as u16).to_le_bytes());
        at += 2;
    }
    for p in params {
        out[at..at + 4].copy_from_slice(&p.to_le_bytes());
        at += 4;
    }
    let crc = BLOB_CRC.checksum(&out[..at]);
    out[at..at + 4].copy_from_slice(&crc.to_le_bytes());
    Some(len)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qlearning::argmax;

    /// 9 → 2 → 4, weights chosen so the outputs can be computed by hand:
    /// h0 = relu(x0 + 0.5·x3 − 0.1), h1 = relu(−x0 + x1 + 0.2);
    /// out = [2·h0, h1, 0.5 − h1, 0.25].
    fn test_blob(buf: &mut [u8; 256]) -> usize {
        #[rustfmt::skip]
        let params = [
            // W1 (2×9)
            1.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0,
            -1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            // b1
            -0.1, 0.2,
            // W2 (4×2)
            2.0, 0.0,
            0.0, 1.0,
            0.0, -1.0,
            0.0, 0.0,
            // b2
            0.0, 0.0, 0.5, 0.25,
        ];
        write_blob("test-9-2-4", &[9, 2, 4], &params, 0, buf).unwrap()
    }

    fn close(a: [f32; 4], b: [f32; 4]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn outputs_match_hand_computation() {
        let mut buf = [0u8; 256];
        let n = test_blob(&mut buf);
        let mlp = Mlp::from_blob(&buf[..n]).unwrap();
        assert_eq!(mlp.name(), "test-9-2-4");
        assert_eq!(mlp.params(), 9 * 2 + 2 + 2 * 4 + 4);
        // x = [0.5, 0.25, 1.0, sin 0 = 0, cos 0 = 1, 1, 0, 0, 0]
        // h0 = relu(0.5 + 0 - 0.1) = 0.4; h1 = relu(-0.5 + 0.25 + 0.2) = 0
        let x = dqn_inputs(9, [1000, 500, 2000], Some([0, 0, 0]), 2000, Some(0.0), Action::Forward);
        assert_eq!(x, [0.5, 0.25, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let y = mlp.forward(&x);
        assert!(close(y, [0.8, 0.0, 0.5, 0.25]), "{y:?}");
        assert_eq!(argmax(&y).0, Action::Forward);
        // x0 = 0.05, x1 = 0.9, x3 = sin(pi/2) = 1
        // h0 = relu(0.05 + 0.5 - 0.1) = 0.45; h1 = relu(-0.05 + 0.9 + 0.2) = 1.05
        let x = dqn_inputs(9, [100, 1800, 300], None, 2000, Some(core::f32::consts::FRAC_PI_2), Action::Left);
        let y = mlp.forward(&x);
        assert!(close(y, [0.9, 1.05, -0.55, 0.25]), "{y:?}");
        assert_eq!(argmax(&y).0, Action::Left);
    }

    /// The plain definition: each output's sum from its bias, inputs in order.
    fn reference(widths: &[usize], params: &[f32], x: &Inputs) -> [f32; N_ACTIONS] {
        let mut a: std::vec::Vec<f32> = x[..widths[0]].to_vec();
        let mut at = 0;
        for l in 0..widths.len() - 1 {
            let (n_in, n_out) = (widths[l], widths[l + 1]);
            let (w, b) = (&params[at..at + n_in * n_out], &params[at + n_in * n_out..at + n_in * n_out + n_out]);
            at += n_in * n_out + n_out;
            a = (0..n_out)
                .map(|o| {
                    let mut acc = b[o];
                    for i in 0..n_in {
                        acc += w[o * n_in + i] * a[i];
                    }
                    if l + 2 < widths.len() && acc < 0.0 { 0.0 } else { acc }
                })
                .collect();
        }
        [a[0], a[1], a[2], a[3]]
    }

    #[test]
    fn every_kernel_gives_the_bits_of_the_plain_sums() {
        // Widths with a kernel of their own (4, 8, 9, 12, 16, 32) and without (5, 13, 64),
        // with row counts that are and are not multiples of four; both input layouts.
        let shapes: [&[usize]; 10] = [
            &[9, 16, 16, 4],
            &[9, 8, 4],
            &[9, 4],
            &[9, 4, 4],
            &[9, 32, 5, 4],
            &[9, 13, 7, 4],
            &[9, 64, 9, 4],
            &[12, 16, 12, 4],
            &[12, 4],
            &[12, 13, 12, 4],
        ];
        let mut rng = oorandom::Rand32::new(11);
        let mut scratch = Scratch::default();
        let mut buf = std::vec![0u8; 64 * 1024];
        for widths in shapes {
            let params: std::vec::Vec<f32> = (0..params_of(widths)).map(|_| rng.rand_float() * 2.0 - 1.0).collect();
            let n = write_blob("k", widths, &params, 0, &mut buf).unwrap();
            let mlp = Mlp::from_blob(&buf[..n]).unwrap();
            for _ in 0..50 {
                let x: Inputs = core::array::from_fn(|_| rng.rand_float() * 2.0 - 1.0);
                let want = reference(widths, &params, &x).map(f32::to_bits);
                assert_eq!(mlp.forward_in(&x, &mut scratch).map(f32::to_bits), want, "{widths:?}");
                assert_eq!(mlp.forward(&x).map(f32::to_bits), want, "{widths:?}");
            }
        }
    }

    #[test]
    fn the_previous_action_as_a_lookup_gives_the_plain_sums() {
        // What the controller feeds (`dqn_inputs`: a one-hot tail), for every
        // previous action, against the plain definition; and tails that are not
        // a one-hot (two ones, a one and a half, no one) take the plain kernel.
        let shapes: [&[usize]; 6] = [&[9, 16, 16, 4], &[9, 8, 4], &[9, 4], &[9, 13, 7, 4], &[12, 16, 12, 4], &[12, 4]];
        let tails: [[f32; N_ACTIONS]; 3] = [[1.0, 1.0, 0.0, 0.0], [0.0, 1.0, 0.5, 0.0], [0.0; N_ACTIONS]];
        let mut rng = oorandom::Rand32::new(12);
        let mut scratch = Scratch::default();
        let mut buf = std::vec![0u8; 64 * 1024];
        for widths in shapes {
            let params: std::vec::Vec<f32> = (0..params_of(widths)).map(|_| rng.rand_float() * 2.0 - 1.0).collect();
            let n = write_blob("k", widths, &params, 0, &mut buf).unwrap();
            let mlp = Mlp::from_blob(&buf[..n]).unwrap();
            for _ in 0..20 {
                let d = core::array::from_fn(|_| rng.rand_range(0..2500) as u16);
                let e = core::array::from_fn(|_| rng.rand_range(0..2500) as u16);
                let bearing = rng.rand_float() * 6.0 - 3.0;
                let n = widths[0];
                let hot = |x: &Inputs| if n == 9 { one_hot::<9>(x) } else { one_hot::<12>(x) };
                for prev in Action::ALL {
                    let x = dqn_inputs(n, d, Some(e), 2000, Some(bearing), prev);
                    assert_eq!(hot(&x), Some(prev.index()));
                    let want = reference(widths, &params, &x).map(f32::to_bits);
                    assert_eq!(mlp.forward_in(&x, &mut scratch).map(f32::to_bits), want, "{widths:?} {prev:?}");
                }
                for tail in tails {
                    let mut x = dqn_inputs(n, d, Some(e), 2000, Some(bearing), Action::Stop);
                    x[n - N_ACTIONS..n].copy_from_slice(&tail);
                    assert_eq!(hot(&x), None);
                    let want = reference(widths, &params, &x).map(f32::to_bits);
                    assert_eq!(mlp.forward_in(&x, &mut scratch).map(f32::to_bits), want, "{widths:?} {tail:?}");
                }
            }
        }
    }

    #[test]
    fn a_blob_larger_than_the_firmware_holds_is_refused() {
        let widths = [9, 64, 64, 4];
        let params = std::vec![0.0f32; params_of(&widths)];
        let mut buf = std::vec![0u8; 64 * 1024];
        let n = write_blob("big", &widths, &params, 0, &mut buf).unwrap();
        assert_eq!(Mlp::from_blob(&buf[..n]).err(), Some(BlobError::TooLarge(params.len())));
    }

    #[test]
    fn the_history_layout_holds_the_clamped_change_of_each_reading() {
        // Now 1000/500/2000 mm, 200 ms before 1250/250/0: changes −0.125, +0.125, +1
        // of the range, times 5 (−0.625, +0.625, clamped +1); the one-hot moves behind them.
        let x = dqn_inputs(12, [1000, 500, 2000], Some([1250, 250, 0]), 2000, Some(0.0), Action::Right);
        assert_eq!(x, [0.5, 0.25, 1.0, 0.0, 1.0, -0.625, 0.625, 1.0, 0.0, 0.0, 1.0, 0.0]);
        // Readings beyond the range count as the range: no change from 2500 to 3000.
        let x = dqn_inputs(12, [3000, 500, 500], Some([2500, 500, 500]), 2000, None, Action::Forward);
        assert_eq!(&x[5..], &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        // No earlier reading yet: no change.
        let x = dqn_inputs(12, [1000, 500, 2000], None, 2000, None, Action::Forward);
        assert_eq!(&x[5..8], &[0.0; 3]);
    }

    #[test]
    fn history_gives_the_reading_twenty_steps_back_once_it_has_one() {
        let mut h = History::default();
        for k in 0..HISTORY_STEPS as u16 {
            assert_eq!(h.earlier(), None, "after {k}");
            h.push([k, k + 1, k + 2]);
        }
        assert_eq!(h.earlier(), Some([0, 1, 2]));
        for k in HISTORY_STEPS as u16..3 * HISTORY_STEPS as u16 {
            h.push([k, k + 1, k + 2]);
            let then = k + 1 - HISTORY_STEPS as u16;
            assert_eq!(h.earlier(), Some([then, then + 1, then + 2]));
        }
        h.clear();
        assert_eq!(h.earlier(), None);
    }

    #[test]
    fn a_twelve_input_network_reads_the_change_and_a_nine_input_one_does_not() {
        // 12 → 4: output k is the change of reading k (k < 3); output 3 a constant.
        let mut params = std::vec![0.0f32; 12 * 4 + 4];
        for k in 0..3 {
            params[k * 12 + 5 + k] = 1.0;
        }
        params[12 * 4 + 3] = 0.1;
        let mut buf = [0u8; 512];
        let n = write_blob("h", &[12, 4], &params, 0, &mut buf).unwrap();
        let mlp = Mlp::from_blob(&buf[..n]).unwrap();
        let x = dqn_inputs(12, [1000, 1000, 1000], Some([1000, 900, 1040]), 2000, None, Action::Stop);
        assert!(close(mlp.forward(&x), [0.0, 0.25, -0.1, 0.1]), "{:?}", mlp.forward(&x));
        // The hand-set network's outputs do not depend on what came before.
        let reactive = Mlp::from_blob(REACTIVE_BLOB).unwrap();
        let at = |e| reactive.forward(&dqn_inputs(9, [400, 900, 300], e, 2000, Some(0.3), Action::Left));
        assert_eq!(at(None), at(Some([2000, 100, 100])));
    }

    #[test]
    fn sin_cos_is_accurate_over_several_turns() {
        let mut worst = 0f32;
        for i in -2000..=2000 {
            let x = i as f32 * 0.01;
            let (s, c) = sin_cos(x);
            worst = worst.max((s - x.sin()).abs()).max((c - x.cos()).abs());
        }
        assert!(worst < 2e-6, "{worst}");
        assert_eq!(sin_cos(f32::NAN), (0.0, 1.0));
    }

    #[test]
    fn damaged_blobs_are_rejected() {
        let mut buf = [0u8; 256];
        let n = test_blob(&mut buf);
        let mut bad = buf;
        bad[40] ^= 0x10;
        assert_eq!(Mlp::from_blob(&bad[..n]).err(), Some(BlobError::Crc));
        assert_eq!(Mlp::from_blob(&buf[..n - 1]).err(), Some(BlobError::Length));
        assert_eq!(Mlp::from_blob(&buf[..10]).err(), Some(BlobError::Length));
        let mut bad = buf;
        bad[4] = 9;
        assert_eq!(Mlp::from_blob(&bad[..n]).err(), Some(BlobError::Version(9)));
        let mut wrong_shape = [0u8; 256];
        let m = write_blob("x", &[8, 4], &[0.0; 36], 0, &mut wrong_shape).unwrap();
        assert_eq!(Mlp::from_blob(&wrong_shape[..m]).err(), Some(BlobError::Shape));
        let mut nan = [0u8; 256];
        let mut p = [0.0f32; 40];
        p[3] = f32::NAN;
        let m = write_blob("nan", &[9, 4], &p, 0, &mut nan).unwrap();
        assert_eq!(Mlp::from_blob(&nan[..m]).err(), Some(BlobError::NotFinite));
    }

    #[test]
    fn the_shipped_blob_is_the_trained_one_and_says_so() {
        let mlp = Mlp::from_blob(DEFAULT_BLOB).unwrap();
        assert_eq!((mlp.name(), mlp.trained(), mlp.widths()), ("dqn-trained-v5", true, &[9, 16, 16, 4][..]));
        let act = |d: [u16; 3], b: f32| argmax(&mlp.forward(&dqn_inputs(9, d, None, 2000, Some(b), Action::Forward))).0;
        // What it learned: open road with the goal ahead, drive.
        assert_eq!(act([2000, 2000, 2000], 0.0), Action::Forward);
    }

    #[test]
    fn the_hand_set_blob_loads_and_reacts() {
        let mlp = Mlp::from_blob(REACTIVE_BLOB).unwrap();
        assert_eq!((mlp.name(), mlp.trained()), ("reactive-v1", false));
        let act = |d: [u16; 3], b: f32| argmax(&mlp.forward(&dqn_inputs(9, d, None, 2000, Some(b), Action::Forward))).0;
        // Open space, goal ahead: forward.
        assert_eq!(act([2000, 2000, 2000], 0.0), Action::Forward);
        // Wall ahead, more room on the left: turn left; mirrored: right.
        assert_eq!(act([100, 900, 300], 0.0), Action::Left);
        assert_eq!(act([100, 300, 900], 0.0), Action::Right);
        // Open space, goal far to the right: turn right.
        assert_eq!(act([2000, 2000, 2000], -1.5), Action::Right);
    }
}
