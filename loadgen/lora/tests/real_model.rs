//! The distiller against the real model (installed by `make test`; its
//! absence fails these tests): what the probe reads is what llama.cpp
//! computes, and an adapter written here changes the worker's logits as the
//! trainer predicts.

use candle_core::{Device, Tensor};
use hybridnav_advice::{SYSTEM_PROMPT, grammar, prompt_with, samples};
use hybridnav_lora::data::Labelled;
use hybridnav_lora::head::Head;
use hybridnav_lora::probe::Probe;
use hybridnav_lora::train::Adapter;
use hybridnav_lora::{adapter, featurise};
use hybridnav_protocol::{Policy, Situation};
use llm_worker::engine::{Engine, EngineConfig, LlamaEngine};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/SmolLM2-135M-Instruct.Q4_1.gguf")
}

fn engine(lora: Option<(PathBuf, f32)>) -> LlamaEngine {
    LlamaEngine::load(
        &model(),
        SYSTEM_PROMPT,
        EngineConfig {
            threads: 2,
            context: 2048,
            max_tokens: 48,
            lora,
            prefix_cache: None,
            prefix_cache_mb: 0,
            walk: false,
        },
    )
    .expect("the default model is installed by make model")
}

/// A high-risk trigger's request, labelled arbitrarily (labels do not matter here).
fn request() -> Labelled {
    let t =
        samples::all(Policy::QLearning).into_iter().find(|t| t.situation() == Situation::HighRiskAvoidance).unwrap();
    let p = prompt_with(&t, &[], true);
    let prefill = grammar(&t, None).prefill;
    let (_, continuations) = llm_worker::worker::scoring_candidates(&t, &prefill).unwrap();
    let scores = (0..continuations.len()).map(|i| i as f32).collect();
    Labelled {
        situation: "high_risk_avoidance".into(),
        prefix: p.prefix,
        tail: p.tail,
        prefill,
        continuations,
        scores,
        tolerance: 0.1,
        rules: None,
    }
}

/// Both tests evaluate the model on two cores: one at a time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn rows(head: &Head, ids: &[u32]) -> Tensor {
    head.rows(&Tensor::from_vec(ids.to_vec(), (1, ids.len()), &Device::Cpu).unwrap()).unwrap()
}

fn vec1(v: &[f32]) -> Tensor {
    Tensor::from_vec(v.to_vec(), (1, v.len()), &Device::Cpu).unwrap()
}

/// The 20 most likely tokens under `logits`, and the candidates' first tokens.
fn tokens_to_check(logits: &[f32], firsts: &[u32]) -> Vec<u32> {
    let mut order: Vec<u32> = (0..logits.len() as u32).collect();
    order.sort_by(|a, b| logits[*b as usize].total_cmp(&logits[*a as usize]));
    order.truncate(20);
    order.extend(firsts.iter().filter(|f| !order.contains(f)).copied().collect::<Vec<_>>());
    order
}

#[test]
fn the_probe_reads_what_the_worker_scores_and_the_head_recomputes_its_logits() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut eng = engine(None);
    let mut probe = Probe::load(&model(), 2048, 2).unwrap();
    let head = Head::load(&model()).unwrap();
    let req = request();
    let (firsts, act) =
        featurise(&eng, &mut probe, &req).unwrap().expect("high-risk candidates differ in their first token");
    assert_eq!((act.ffn_down_in.len(), act.residual.len()), (1536, 576), "SmolLM2-135M's n_ff and n_embd");

    // The worker's own ranking: log-softmax of the same logits at the candidates.
    let deadline = Instant::now() + Duration::from_secs(30);
    let sc = eng.score(&req.prefix, &req.tail, &req.prefill, &req.continuations, deadline).unwrap().unwrap();
    let lse = {
        let m = act.logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        m + act.logits.iter().map(|l| (l - m).exp()).sum::<f32>().ln()
    };
    for (id, lp) in firsts.iter().zip(&sc.logprobs) {
        let probed = act.logits[*id as usize] - lse;
        assert!((probed - lp).abs() < 0.05, "token {id}: probe {probed} vs worker {lp}");
    }

    // From the probed residual the head gives llama.cpp's logits.
    let ids = tokens_to_check(&act.logits, &firsts);
    let got = head.logits(&vec1(&act.residual), &rows(&head, &ids)).unwrap().to_vec2::<f32>().unwrap().remove(0);
    for (id, g) in ids.iter().zip(&got) {
        let want = act.logits[*id as usize];
        assert!((g - want).abs() < 0.05 * want.abs().max(1.0), "token {id}: head {g} vs llama.cpp {want}");
    }
}

#[test]
fn an_adapter_written_here_moves_the_workers_logits_as_the_trainer_predicts() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let base = engine(None);
    let mut probe = Probe::load(&model(), 2048, 2).unwrap();
    let head = Head::load(&model()).unwrap();
    let req = request();
    let (firsts, act) = featurise(&base, &mut probe, &req).unwrap().unwrap();

    // A random rank-4 adapter, large enough to move the logits by several units.
    let mut rng = oorandom::Rand32::new(11);
    let mut draw = |n: usize, s: f32| -> Vec<f32> { (0..n).map(|_| (rng.rand_float() * 2.0 - 1.0) * s).collect() };
    let a = Tensor::from_vec(draw(4 * 1536, 0.05), (4, 1536), &Device::Cpu).unwrap();
    let b = Tensor::from_vec(draw(576 * 4, 2.0), (576, 4), &Device::Cpu).unwrap();
    let ad = Adapter { rank: 4, alpha: 4.0, a, b };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("adapter.gguf");
    adapter::write(&ad, head.layers, &path).unwrap();

    let ids = tokens_to_check(&act.logits, &firsts);
    let residual = (vec1(&act.residual) + ad.delta(&vec1(&act.ffn_down_in)).unwrap()).unwrap();
    let predicted = head.logits(&residual, &rows(&head, &ids)).unwrap().to_vec2::<f32>().unwrap().remove(0);

    let mut adapted = engine(Some((path, 1.0)));
    let st = adapted.scoring_tokens(&req.prefix, &req.tail, &req.prefill, &req.continuations).unwrap();
    let tokens = adapted.prompt_tokens(&st);
    let got = adapted.logits_after(&tokens).unwrap();
    let mut moved = 0f32;
    for (id, p) in ids.iter().zip(&predicted) {
        let (before, after) = (act.logits[*id as usize], got[*id as usize]);
        moved = moved.max((after - before).abs());
        assert!(
            (after - p).abs() < 0.05 * p.abs().max(1.0),
            "token {id}: worker {after} vs predicted {p} (base {before})"
        );
    }
    assert!(moved > 1.0, "the adapter barely moved the logits ({moved}): was it applied?");

    // The worker's own ranking applies it: the candidates' log-probability
    // differences are the predicted logit differences.
    let deadline = Instant::now() + Duration::from_secs(30);
    let sc = adapted.score(&req.prefix, &req.tail, &req.prefill, &req.continuations, deadline).unwrap().unwrap();
    let pred = |k: usize| predicted[ids.iter().position(|i| *i == firsts[k]).unwrap()];
    for k in 1..firsts.len() {
        let (got, want) = (sc.logprobs[k] - sc.logprobs[0], pred(k) - pred(0));
        assert!((got - want).abs() < 0.25, "candidate {k} vs 0: worker {got}, predicted {want}");
    }

    // Generation (deadlock sequences, parameter answers) runs without it.
    let t =
        samples::all(Policy::QLearning).into_iter().find(|t| t.situation() == Situation::DeadlockResolution).unwrap();
    let (p, g) = (prompt_with(&t, &[], true), grammar(&t, None));
    let gbnf = g.rest.clone();
    let mut plain = engine(None);
    let deadline = Instant::now() + Duration::from_secs(60);
    let want = plain.answer(&p.prefix, &p.tail, &g.prefill, &gbnf, deadline).unwrap().text;
    let got = adapted.answer(&p.prefix, &p.tail, &g.prefill, &gbnf, deadline).unwrap().text;
    assert_eq!(got, want, "a generated answer changed under the adapter");
}
