//! `lora` — distils oracle-labelled advice decisions into a LoRA adapter for
//! the llm-worker's model (`llm.lora`), and reports what it changes on the
//! decisions it was trained on and on held-out ones (docs/lora.md; `make lora`).

use anyhow::{Context, bail};
use clap::Parser;
use hybridnav_advice::SYSTEM_PROMPT;
use hybridnav_lora::data::{Labelled, ReadCounts, read};
use hybridnav_lora::train::{Batch, Example, TrainConfig, train};
use hybridnav_lora::{adapter, evaluate, example, featurise, head::Head, probe::Probe};
use llm_worker::engine::{EngineConfig, LlamaEngine};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Parser, Debug)]
#[command(version, about = "Distil oracle-labelled decisions into a LoRA adapter for the advice model")]
struct Args {
    /// Decision files to train on (JSON lines of `loadgen sim --oracle --decisions`).
    #[arg(long, value_delimiter = ',', required = true)]
    train: Vec<PathBuf>,
    /// Held-out decision files: the training step whose argmax choices have the least regret on them is kept (the base model unless one beats it), and they are reported.
    #[arg(long, value_delimiter = ',')]
    validation: Vec<PathBuf>,
    /// The model (GGUF) the adapter is for.
    #[arg(long, default_value = "models/SmolLM2-135M-Instruct.Q4_1.gguf")]
    model: PathBuf,
    /// The adapter written.
    #[arg(long, default_value = "out/lora/adapter.gguf")]
    out: PathBuf,
    /// The JSON report written.
    #[arg(long, default_value = "out/lora/report.json")]
    report: PathBuf,
    /// Situations distilled (snake_case). Parameter advice is left out by
    /// default: the oracle's 3 s horizon misjudges it (docs/experiment.md).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "high_risk_avoidance,deadlock_resolution,navigation_optimization"
    )]
    situations: Vec<String>,
    /// LoRA rank.
    #[arg(long, default_value_t = 4)]
    rank: usize,
    /// LoRA alpha.
    #[arg(long, default_value_t = 8.0)]
    alpha: f32,
    /// Full-batch AdamW steps.
    #[arg(long, default_value_t = 600)]
    steps: usize,
    /// Learning rate.
    #[arg(long, default_value_t = 5e-3)]
    lr: f64,
    /// Weight decay.
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Seed of the adapter's initialisation.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// llama.cpp threads.
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Features of prompts evaluated before (by prompt text and model), so
    /// that a re-run evaluates only new prompts; "" for none.
    #[arg(long, default_value = "out/lora/features.json")]
    cache: String,
}

/// What the model gave for one prompt: its activations and the candidates'
/// first tokens, or `None` where the worker cannot rank them by those.
type Features = Option<(Vec<f32>, Vec<f32>, Vec<u32>)>;

/// Features by prompt, for one model file.
#[derive(serde::Serialize, serde::Deserialize, Default)]
struct Cache {
    model: String,
    features: HashMap<String, Features>,
}

impl Cache {
    /// The model's identity: its path and size.
    fn model_id(model: &Path) -> String {
        format!("{} {}", model.display(), std::fs::metadata(model).map(|m| m.len()).unwrap_or(0))
    }

    /// The cache at `path` if it is for `model`, else an empty one.
    fn load(path: &str, model: &Path) -> Cache {
        let id = Cache::model_id(model);
        let c = (!path.is_empty())
            .then(|| std::fs::read(path).ok())
            .flatten()
            .and_then(|b| serde_json::from_slice::<Cache>(&b).ok())
            .filter(|c| c.model == id);
        c.unwrap_or(Cache { model: id, features: HashMap::new() })
    }

    fn key(l: &Labelled) -> String {
        [l.prefix.as_str(), &l.tail, &l.prefill, &l.continuations.join("\u{1}")].join("\u{2}")
    }

    fn save(&self, path: &str) -> anyhow::Result<()> {
        if path.is_empty() {
            return Ok(());
        }
        write_file(Path::new(path), &serde_json::to_vec(self)?)
    }
}

/// The labelled decisions of `files`.
fn read_all(files: &[PathBuf], situations: &[String]) -> anyhow::Result<(Vec<Labelled>, ReadCounts)> {
    let mut counts = ReadCounts::default();
    let mut out = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(f).with_context(|| format!("cannot read {}", f.display()))?;
        out.extend(read(&text, situations, &mut counts));
    }
    // Prompts of one prefix in a row: the probe keeps the prefix's KV.
    out.sort_by(|a, b| a.prefix.cmp(&b.prefix));
    Ok((out, counts))
}

/// The examples of `labelled` (those the worker can rank by first tokens),
/// from the cache where it has them.
fn featurise_all(
    engine: &LlamaEngine,
    probe: &mut Probe,
    cache: &mut Cache,
    labelled: Vec<Labelled>,
    what: &str,
) -> anyhow::Result<(Vec<Labelled>, Vec<Example>)> {
    let (mut kept, mut examples) = (Vec::new(), Vec::new());
    let (n, mut evaluated) = (labelled.len(), 0);
    for l in labelled {
        let key = Cache::key(&l);
        let f = match cache.features.get(&key) {
            Some(f) => f.clone(),
            None => {
                let f = featurise(engine, probe, &l)
                    .context("llama.cpp evaluation")?
                    .map(|(ids, act)| (act.ffn_down_in, act.residual, ids));
                cache.features.insert(key, f.clone());
                evaluated += 1;
                if evaluated % 200 == 0 {
                    eprintln!("lora: {what}: {evaluated} prompts evaluated ({n} decisions)");
                }
                f
            }
        };
        if let Some((ffn_down_in, residual, ids)) = f {
            examples.push(example(&l, ffn_down_in, residual, ids));
            kept.push(l);
        }
    }
    Ok((kept, examples))
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let (train_l, train_counts) = read_all(&a.train, &a.situations)?;
    let (val_l, val_counts) = read_all(&a.validation, &a.situations)?;
    if train_l.is_empty() {
        bail!(
            "no labelled decision of {} in {:?} ({train_counts:?}); they come from `loadgen sim --oracle --decisions`",
            a.situations.join(","),
            a.train
        );
    }
    let cfg = EngineConfig {
        threads: a.threads.max(1) as u32,
        context: 2048,
        max_tokens: 48,
        lora: None,
        prefix_cache: None,
        prefix_cache_mb: 0,
        // The adapter is trained on candidates whose first tokens differ.
        walk: false,
    };
    let engine = LlamaEngine::load(&a.model, SYSTEM_PROMPT, cfg).context("loading the model")?;
    let mut probe = Probe::load(&a.model, 2048, a.threads).context("loading the model's probe")?;
    let head = Head::load(&a.model).context("reading the model's output head")?;
    let mut cache = Cache::load(&a.cache, &a.model);
    let (train_l, train_ex) = featurise_all(&engine, &mut probe, &mut cache, train_l, "training")?;
    let (val_l, val_ex) = featurise_all(&engine, &mut probe, &mut cache, val_l, "validation")?;
    cache.save(&a.cache)?;
    let (tb, vb) = (Batch::new(&head, &train_ex)?, Batch::new(&head, &val_ex)?);
    let tc = TrainConfig {
        rank: a.rank,
        alpha: a.alpha,
        steps: a.steps,
        lr: a.lr,
        weight_decay: a.weight_decay,
        seed: a.seed,
    };
    let trained = train(&head, &tb, &vb, &tc)?;
    adapter::write(&trained.adapter, head.layers, &a.out)?;

    let mut evaluation = serde_json::Map::new();
    for (name, l, b) in [("training", &train_l, &tb), ("validation", &val_l, &vb)] {
        if b.is_empty() {
            continue;
        }
        let pick = |ad| -> anyhow::Result<Vec<usize>> { Ok(b.choices(&head, ad)?.into_iter().map(|c| c.0).collect()) };
        let rules: Vec<(Labelled, usize)> =
            l.iter().filter_map(|x| x.rules.map(|r| (x.clone(), r))).collect::<Vec<_>>();
        let (rl, rc): (Vec<Labelled>, Vec<usize>) = rules.into_iter().unzip();
        evaluation.insert(
            name.into(),
            serde_json::json!({
                "base": evaluate(l, &pick(None)?),
                "adapted": evaluate(l, &pick(Some(&trained.adapter))?),
                "rules": evaluate(&rl, &rc),
            }),
        );
    }
    let report = serde_json::json!({
        "model": a.model,
        "adapter": a.out,
        "target": adapter::target_tensor(head.layers),
        "situations": a.situations,
        "read": { "training": train_counts, "validation": val_counts },
        "examples": { "training": train_ex.len(), "validation": val_ex.len() },
        "config": tc,
        "kept_step": trained.step,
        "curve": trained.curve,
        "evaluation": evaluation,
    });
    write_file(&a.report, serde_json::to_string_pretty(&report)?.as_bytes())?;
    print_summary(&report);
    Ok(())
}

/// Writes `bytes` to `path`, creating its folder.
fn write_file(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// One line per split and situation: acceptable share and mean regret of
/// the base model, the adapted one and the rules.
fn print_summary(report: &serde_json::Value) {
    println!("kept step {} of the curve; adapter {}", report["kept_step"], report["adapter"]);
    println!("{:<11} {:<26} {:>16} {:>16} {:>16}", "split", "situation", "base", "adapted", "rules");
    let Some(ev) = report["evaluation"].as_object() else { return };
    for (split, e) in ev {
        let Some(base) = e["base"].as_object() else { continue };
        for sit in base.keys() {
            let cell = |who: &str| {
                let s = &e[who][sit];
                match (s["acceptable"].as_u64(), s["decisions"].as_u64(), s["mean_regret"].as_f64()) {
                    (Some(k), Some(n), Some(r)) if n > 0 => format!("{k}/{n} r{r:.2}"),
                    _ => "-".into(),
                }
            };
            println!("{split:<11} {sit:<26} {:>16} {:>16} {:>16}", cell("base"), cell("adapted"), cell("rules"));
        }
    }
}
