//! The adapter — a LoRA on the last layer's `ffn_down` — and its training.
//!
//! At the last prompt position the adapter adds `(alpha / rank) · B (A x)` to
//! the residual stream, where `x` is `ffn_down`'s input there; the output
//! norm and the tied embeddings then give each candidate's logit
//! ([`Head::logits`]). The worker ranks candidates by those logits; the loss
//! is the **expected regret** of a choice drawn from their softmax among the
//! candidates (the oracle's best score minus the chosen one's). Regret, not
//! "was it acceptable": at a high-risk trigger one wrong answer costs ~1 and
//! another ~14 (a collision), and a loss that only counts acceptable answers
//! trades the first for the second. `B` starts at zero, so step 0 is the base
//! model.
//!
//! The last layer's `ffn_down` writes nothing the KV cache holds (keys and
//! values of every layer are computed from that layer's input), so the
//! adapter changes no cached prefix: only the logits at the positions where
//! the model is asked.

use crate::head::Head;
use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};

/// One decision as the trainer sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Example {
    /// `ffn_down`'s input at the last position.
    pub ffn_down_in: Vec<f32>,
    /// The residual stream there, before the output norm.
    pub residual: Vec<f32>,
    /// Each candidate's first token.
    pub ids: Vec<u32>,
    /// Which candidates are acceptable.
    pub acceptable: Vec<bool>,
    /// Each candidate's regret (oracle score units).
    pub regret: Vec<f32>,
}

/// The adapter's weights: `a` is `(rank, n_ff)`, `b` is `(n_embd, rank)`.
#[derive(Debug, Clone)]
pub struct Adapter {
    /// Rank.
    pub rank: usize,
    /// LoRA alpha (the delta is scaled by alpha / rank).
    pub alpha: f32,
    /// Down-projection, `(rank, n_ff)`.
    pub a: Tensor,
    /// Up-projection, `(n_embd, rank)`.
    pub b: Tensor,
}

impl Adapter {
    /// What it adds to the residual stream for inputs `x` (`(N, n_ff)`).
    pub fn delta(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.matmul(&self.a.t()?)?.matmul(&self.b.t()?)? * f64::from(self.alpha / self.rank as f32)
    }
}

/// Examples stacked for candle: candidates padded to the most any has.
pub struct Batch {
    x: Tensor,
    residual: Tensor,
    rows: Tensor,
    valid: Tensor,
    regret: Tensor,
    /// Candidates per example, before padding.
    sizes: Vec<usize>,
}

impl Batch {
    /// Stacks `examples` (all with the same feature sizes; none: an empty
    /// batch, whose loss is not defined).
    pub fn new(head: &Head, examples: &[Example]) -> candle_core::Result<Batch> {
        let dev = Device::Cpu;
        let n = examples.len();
        if n == 0 {
            let z = Tensor::zeros((0, 1), DType::F32, &dev)?;
            let rows = Tensor::zeros((0, 1, 1), DType::F32, &dev)?;
            let (x, residual, valid, regret) = (z.clone(), z.clone(), z.clone(), z);
            return Ok(Batch { x, residual, rows, valid, regret, sizes: Vec::new() });
        }
        let k = examples.iter().map(|e| e.ids.len()).max().unwrap_or(1).max(1);
        let (mut ids, mut valid, mut regret) = (Vec::with_capacity(n * k), Vec::new(), Vec::new());
        for e in examples {
            for j in 0..k {
                ids.push(e.ids.get(j).or(e.ids.first()).copied().unwrap_or(0));
                valid.push(if j < e.ids.len() { 1f32 } else { 0.0 });
                regret.push(e.regret.get(j).copied().filter(|r| r.is_finite()).unwrap_or(0.0));
            }
        }
        let stack = |f: fn(&Example) -> &Vec<f32>| -> candle_core::Result<Tensor> {
            let cols = examples.first().map_or(0, |e| f(e).len());
            Tensor::from_vec(examples.iter().flat_map(|e| f(e).iter().copied()).collect::<Vec<_>>(), (n, cols), &dev)
        };
        let ids = Tensor::from_vec(ids, (n, k), &dev)?;
        Ok(Batch {
            x: stack(|e| &e.ffn_down_in)?,
            residual: stack(|e| &e.residual)?,
            rows: head.rows(&ids)?,
            valid: Tensor::from_vec(valid, (n, k), &dev)?,
            regret: Tensor::from_vec(regret, (n, k), &dev)?,
            sizes: examples.iter().map(|e| e.ids.len()).collect(),
        })
    }

    /// Examples in the batch.
    pub fn len(&self) -> usize {
        self.sizes.len()
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.sizes.is_empty()
    }

    fn logits(&self, head: &Head, adapter: Option<&Adapter>) -> candle_core::Result<Tensor> {
        let residual = match adapter {
            Some(a) => (&self.residual + a.delta(&self.x)?)?,
            None => self.residual.clone(),
        };
        head.logits(&residual, &self.rows)
    }

    /// The mean expected regret of a choice drawn from the candidates'
    /// softmax under `adapter` (or the base model).
    pub fn loss(&self, head: &Head, adapter: Option<&Adapter>) -> candle_core::Result<Tensor> {
        // Padding pushed to -1e4: no probability.
        let l = (self.logits(head, adapter)? + ((&self.valid - 1.0)? * 1e4)?)?;
        let p = l.broadcast_sub(&l.log_sum_exp(D::Minus1)?.unsqueeze(1)?)?.exp()?;
        (p * &self.regret)?.sum(D::Minus1)?.mean_all()
    }

    /// The mean regret of the candidate each example's argmax picks: what
    /// the worker's ranking would cost under `adapter` (or the base model).
    /// 0 for an empty batch; infinite where a candidate's logit is not finite
    /// (a diverged step), so that such a step is never kept. A candidate
    /// whose regret was not finite counts as costless, as in [`Batch::loss`].
    pub fn choice_regret(&self, head: &Head, adapter: Option<&Adapter>) -> candle_core::Result<f32> {
        if self.is_empty() {
            return Ok(0.0);
        }
        let rows = self.candidate_logits(head, adapter)?;
        if rows.iter().flatten().any(|l| !l.is_finite()) {
            return Ok(f32::INFINITY);
        }
        let regret = self.regret.to_vec2::<f32>()?;
        let total: f32 = rows.iter().zip(&regret).map(|(row, r)| r.get(pick(row).0).copied().unwrap_or(0.0)).sum();
        Ok(total / self.len() as f32)
    }

    /// The candidate each example's argmax picks and its logit margin over
    /// the next best (infinite with one candidate).
    pub fn choices(&self, head: &Head, adapter: Option<&Adapter>) -> candle_core::Result<Vec<(usize, f32)>> {
        Ok(self.candidate_logits(head, adapter)?.iter().map(|row| pick(row)).collect())
    }

    /// Each example's logits at its own candidates (padding dropped).
    fn candidate_logits(&self, head: &Head, adapter: Option<&Adapter>) -> candle_core::Result<Vec<Vec<f32>>> {
        let mut l = self.logits(head, adapter)?.to_vec2::<f32>()?;
        for (row, &k) in l.iter_mut().zip(&self.sizes) {
            row.truncate(k);
        }
        Ok(l)
    }
}

/// The argmax of one example's candidate logits and its margin over the next
/// best (infinite with one candidate; NaN with none).
fn pick(row: &[f32]) -> (usize, f32) {
    let best = (0..row.len()).max_by(|a, b| row[*a].total_cmp(&row[*b])).unwrap_or(0);
    let second = row.iter().enumerate().filter(|(i, _)| *i != best).map(|(_, v)| *v).fold(f32::NEG_INFINITY, f32::max);
    (best, row.get(best).map_or(f32::NAN, |b| b - second))
}

/// How the adapter is trained.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrainConfig {
    /// LoRA rank.
    pub rank: usize,
    /// LoRA alpha.
    pub alpha: f32,
    /// Full-batch AdamW steps.
    pub steps: usize,
    /// Learning rate.
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Seed of `A`'s initialisation.
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self { rank: 4, alpha: 8.0, steps: 600, lr: 5e-3, weight_decay: 0.01, seed: 1 }
    }
}

/// The trained adapter and its curve.
#[derive(Debug, Clone)]
pub struct Trained {
    /// The adapter at the step whose argmax choices have the least mean
    /// regret on the validation examples (on the training examples without
    /// any); step 0, the base model, unless a later step is strictly better.
    pub adapter: Adapter,
    /// That step.
    pub step: usize,
    /// (step, training loss, validation choice regret) every 10 steps.
    pub curve: Vec<(usize, f32, f32)>,
}

/// `A` drawn uniformly in ±1/√n_ff from `seed` (oorandom, so that a seed
/// gives the same adapter on every machine), `B` zero.
fn init(rank: usize, n_ff: usize, n_embd: usize, seed: u64) -> candle_core::Result<(Var, Var)> {
    let mut rng = oorandom::Rand32::new(seed);
    let bound = 1.0 / (n_ff as f32).sqrt();
    let a: Vec<f32> = (0..rank * n_ff).map(|_| (rng.rand_float() * 2.0 - 1.0) * bound).collect();
    let a = Var::from_tensor(&Tensor::from_vec(a, (rank, n_ff), &Device::Cpu)?)?;
    let b = Var::from_tensor(&Tensor::zeros((n_embd, rank), DType::F32, &Device::Cpu)?)?;
    Ok((a, b))
}

/// Trains an adapter on `train`, keeping the step that does best on `val`.
///
/// The loss trained on is the expected regret of a softmax draw (smooth); the
/// step kept is judged by the regret of the argmax choice, which is what the
/// worker makes. The two can part: at the 500 ms cooldown's decisions the
/// step of least held-out loss chose worse than the base model
/// (docs/lora.md).
pub fn train(head: &Head, train: &Batch, val: &Batch, cfg: &TrainConfig) -> candle_core::Result<Trained> {
    let (n_ff, n_embd) = (train.x.dim(1)?, train.residual.dim(1)?);
    let (a, b) = init(cfg.rank, n_ff, n_embd, cfg.seed)?;
    let params = ParamsAdamW { lr: cfg.lr, weight_decay: cfg.weight_decay, ..Default::default() };
    let mut opt = AdamW::new(vec![a.clone(), b.clone()], params)?;
    // The adapter on the variables themselves (what the gradient flows
    // through), and a copy of it that later steps do not change.
    let current = || Adapter { rank: cfg.rank, alpha: cfg.alpha, a: a.as_tensor().clone(), b: b.as_tensor().clone() };
    let snapshot = || -> candle_core::Result<Adapter> {
        Ok(Adapter { a: a.as_tensor().copy()?, b: b.as_tensor().copy()?, ..current() })
    };
    let judge = |ad: &Adapter| -> candle_core::Result<f32> {
        let on = if val.is_empty() { train } else { val };
        on.choice_regret(head, Some(ad))
    };
    let first = snapshot()?;
    let mut best = (judge(&first)?, 0, first);
    let mut curve = Vec::new();
    for step in 1..=cfg.steps {
        let loss = train.loss(head, Some(&current()))?;
        opt.backward_step(&loss)?;
        if step % 10 == 0 || step == cfg.steps {
            let now = snapshot()?;
            let v = judge(&now)?;
            curve.push((step, loss.to_scalar::<f32>()?, v));
            if v < best.0 {
                best = (v, step, now);
            }
        }
    }
    Ok(Trained { adapter: best.2, step: best.1, curve })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small head: 6 tokens of 8 dimensions, unit norm weights.
    fn head() -> Head {
        let mut rng = oorandom::Rand32::new(7);
        let emb: Vec<f32> = (0..6 * 8).map(|_| rng.rand_float() * 2.0 - 1.0).collect();
        Head {
            norm: Tensor::ones(8, DType::F32, &Device::Cpu).unwrap(),
            eps: 1e-5,
            embeddings: Tensor::from_vec(emb, (6, 8), &Device::Cpu).unwrap(),
            layers: 1,
        }
    }

    /// Decisions among tokens 1, 2 and 3 where the acceptable one is 2 when
    /// the first feature is positive and 3 otherwise: something the base
    /// (random residuals) cannot know and a rank-2 adapter can learn.
    fn examples(n: usize, seed: u64) -> Vec<Example> {
        let mut rng = oorandom::Rand32::new(seed);
        (0..n)
            .map(|_| {
                let x: Vec<f32> = (0..16).map(|_| rng.rand_float() * 2.0 - 1.0).collect();
                let residual: Vec<f32> = (0..8).map(|_| rng.rand_float() * 2.0 - 1.0).collect();
                let up = x[0] > 0.0;
                let acceptable = vec![false, up, !up];
                let regret = acceptable.iter().map(|a| if *a { 0.0 } else { 1.0 }).collect();
                Example { ffn_down_in: x, residual, ids: vec![1, 2, 3], acceptable, regret }
            })
            .collect()
    }

    fn accuracy(b: &Batch, h: &Head, ad: Option<&Adapter>, ex: &[Example]) -> f32 {
        let c = b.choices(h, ad).unwrap();
        c.iter().zip(ex).filter(|((i, _), e)| e.acceptable[*i]).count() as f32 / ex.len() as f32
    }

    #[test]
    fn training_learns_what_the_features_tell_and_starts_from_the_base_model() {
        let h = head();
        let (tr, va) = (examples(200, 1), examples(100, 2));
        let (tb, vb) = (Batch::new(&h, &tr).unwrap(), Batch::new(&h, &va).unwrap());
        let cfg = TrainConfig { rank: 2, alpha: 2.0, steps: 300, lr: 2e-2, weight_decay: 0.0, seed: 3 };
        let (a, b) = init(cfg.rank, 16, 8, cfg.seed).unwrap();
        let zero = Adapter { rank: 2, alpha: 2.0, a: a.as_tensor().clone(), b: b.as_tensor().clone() };
        let base = vb.loss(&h, None).unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(vb.loss(&h, Some(&zero)).unwrap().to_scalar::<f32>().unwrap(), base, "B = 0: the base model");
        let before = accuracy(&vb, &h, None, &va);
        let t = train(&h, &tb, &vb, &cfg).unwrap();
        let after = accuracy(&vb, &h, Some(&t.adapter), &va);
        assert!(before < 0.7 && after > 0.85, "held-out accuracy {before} → {after}");
        let base_choice = vb.choice_regret(&h, None).unwrap();
        assert!(t.step > 0 && t.curve.last().unwrap().2 < base_choice, "{:?}", t.curve);
    }

    #[test]
    fn the_kept_step_is_the_one_whose_choices_regret_least_on_held_out_and_else_the_base() {
        let h = head();
        let cfg = TrainConfig { rank: 2, alpha: 2.0, steps: 100, lr: 2e-2, weight_decay: 0.0, seed: 3 };
        let tb = Batch::new(&h, &examples(200, 1)).unwrap();
        // Held out by the same rule: a later step is kept, and the curve's
        // figure for it is the regret of its argmax choices.
        let same = Batch::new(&h, &examples(100, 2)).unwrap();
        let t = train(&h, &tb, &same, &cfg).unwrap();
        let reported = t.curve.iter().find(|c| c.0 == t.step).map(|c| c.2);
        assert!(t.step > 0, "{:?}", t.curve);
        assert_eq!(reported, Some(same.choice_regret(&h, Some(&t.adapter)).unwrap()), "{:?}", t.curve);
        let least = t.curve.iter().map(|c| c.2).fold(f32::INFINITY, f32::min);
        let first_least = t.curve.iter().find(|c| c.2 == least).map(|c| c.0);
        assert_eq!(Some(t.step), first_least, "the first step of least held-out choice regret is kept: {:?}", t.curve);
        // Held out by the opposite rule: every step that learns chooses worse
        // there, so the base model is kept.
        let mut va = examples(100, 2);
        for e in &mut va {
            e.acceptable = vec![false, e.acceptable[2], e.acceptable[1]];
            e.regret = e.acceptable.iter().map(|a| if *a { 0.0 } else { 1.0 }).collect();
        }
        let opposite = Batch::new(&h, &va).unwrap();
        let t = train(&h, &tb, &opposite, &cfg).unwrap();
        let base = opposite.choice_regret(&h, None).unwrap();
        assert!(t.curve.last().unwrap().2 > base, "training learnt the training rule: {:?}", t.curve);
        assert_eq!((t.step, opposite.choice_regret(&h, Some(&t.adapter)).unwrap()), (0, base));
    }

    #[test]
    fn a_diverged_adapter_chooses_at_infinite_regret() {
        let h = head();
        let b = Batch::new(&h, &examples(10, 5)).unwrap();
        let nan = Tensor::full(f32::NAN, (8, 2), &Device::Cpu).unwrap();
        let (a, _) = init(2, 16, 8, 1).unwrap();
        let diverged = Adapter { rank: 2, alpha: 2.0, a: a.as_tensor().clone(), b: nan };
        assert_eq!(b.choice_regret(&h, Some(&diverged)).unwrap(), f32::INFINITY);
        assert!(b.choice_regret(&h, None).unwrap().is_finite());
    }

    #[test]
    fn padding_candidates_are_never_chosen_nor_count_as_acceptable() {
        let h = head();
        let mut ex = examples(2, 4);
        ex[0].ids = vec![4];
        ex[0].acceptable = vec![true];
        ex[0].regret = vec![0.0];
        let b = Batch::new(&h, &ex).unwrap();
        let c = b.choices(&h, None).unwrap();
        assert_eq!(c[0], (0, f32::INFINITY), "one candidate: chosen, margin infinite");
        // Its loss is zero: the one candidate has no regret, padding no weight.
        let one = Batch::new(&h, &ex[..1]).unwrap();
        assert!(one.loss(&h, None).unwrap().to_scalar::<f32>().unwrap().abs() < 1e-6);
    }
}
