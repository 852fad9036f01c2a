//! `loadgen experiment`: the paper's experiment (Table 3) in the simulator, at
//! a scale that can tell methods apart, on maps that trained nothing.
//!
//! * **Split.** `--train-maps` train and tune: the Q-table (plain Q-learning,
//!   `--train-episodes` episodes cycling over them), the RAG store of every
//!   advised cell (`--store-episodes` advised episodes per training map), and
//!   (elsewhere) the DQN and the model's margin thresholds. `--maps` are only
//!   measured. Both lists are in the results.
//! * **Cells.** Each (method, scenario) starts, on every measured map, from a
//!   copy of the scenario's trained table (Q methods) or the DQN blob, on the
//!   same worlds (`--episodes` per map, the same seeds for every method), with
//!   a RAG store of its own (`services/<cell>/`), filled on training maps
//!   first; the table keeps learning across a map's episodes, as on the robot.
//! * **Comparisons.** Each advised method against its base (Q or DQN) and
//!   against the rules alone, paired by map and episode: the mean difference in
//!   success and collision with a percentile-bootstrap 95 % interval.
//! * **Ablations** (`--ablations`): the Q+LLM cell with one lever of the advice
//!   work removed at a time (docs/experiment.md lists them).
//! * **Learning curve** (`--curve-episodes`): Q and Q+LLM from an empty table,
//!   success and return per block of episodes.
//! * Output in `--out`: `results.md` (Table 3 layout beside the paper's),
//!   `results.csv`, `episodes.jsonl`, `results.json`, plots (`success.svg`,
//!   `collision.svg`, `trajectories-<method>-<scenario>.svg`, `learning-curve.svg`).
//!
//! Non-LLM methods are bit-for-bit reproducible from config and seed.

use crate::calibrate::{Calibration, calibrate_by};
use crate::decisions::{DecisionRecord, ModelScore};
use crate::plot::{self, Bar};
use crate::sim::{self, EpisodeRecord, Method, ScenarioArg, SimOptions, SimReport, SimRun};
use crate::{service_config, start_goal, write_json, write_jsonl};
use anyhow::{Context, bail};
use clap::Args;
use hybridnav_config::{Config, Labels};
use hybridnav_firmware::ControllerConfig;
use hybridnav_protocol::Situation;
use hybridnav_sim::metrics::{Estimate, mean_interval, paired_bootstrap, wilson_interval};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Training and tuning maps by default: every other BARN development world.
pub const TRAIN_MAPS: &str = "loadgen/maps/barn-dev/barn_1.yaml,loadgen/maps/barn-dev/barn_61.yaml,\
loadgen/maps/barn-dev/barn_121.yaml,loadgen/maps/barn-dev/barn_181.yaml,loadgen/maps/barn-dev/barn_241.yaml";
/// Measured maps by default: the other five.
pub const MEASURED_MAPS: &str = "loadgen/maps/barn-dev/barn_31.yaml,loadgen/maps/barn-dev/barn_91.yaml,\
loadgen/maps/barn-dev/barn_151.yaml,loadgen/maps/barn-dev/barn_211.yaml,loadgen/maps/barn-dev/barn_271.yaml";

/// Learning curves by method: (episodes so far, success rate, mean return) per block.
type Curves = BTreeMap<String, Vec<(f64, f64, f64)>>;

/// One lever of the advice work taken away from Q+LLM.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Ablation {
    /// The rules alone, each answer held back by the model's measured latency
    /// (timing vs content).
    RulesDelayed,
    /// No anytime advice: the urgent situations wait for the model.
    NoAnytime,
    /// Advised ε, α and speed kept until changed, as before they were lent.
    PermanentParams,
    /// Prompts without the rules' facts.
    NoFacts,
    /// Labels by "the mean reward rose", every ineffective advice corrected.
    RewardLabels,
    /// No store filled on training maps before measuring (so no oracle
    /// examples and no calibration either).
    EmptyStore,
    /// Generated answers instead of candidate scoring.
    Generate,
    /// No margin thresholds: the model's answer is always used.
    NoCalibration,
    /// The store holds the robot's own training experience, not the oracle's best answers.
    NoOracleExamples,
}

impl Ablation {
    fn name(self) -> &'static str {
        match self {
            Ablation::RulesDelayed => "rules-delayed",
            Ablation::NoAnytime => "no-anytime",
            Ablation::PermanentParams => "permanent-params",
            Ablation::NoFacts => "no-facts",
            Ablation::RewardLabels => "reward-labels",
            Ablation::EmptyStore => "empty-store",
            Ablation::Generate => "generate",
            Ablation::NoCalibration => "no-calibration",
            Ablation::NoOracleExamples => "no-oracle-examples",
        }
    }
}

/// Flags of `loadgen experiment`.
#[derive(Args, Debug, Clone)]
pub struct ExperimentArgs {
    /// Training and tuning maps (comma-separated YAML paths, or folders of
    /// them such as `loadgen gen-maps`'s): they train the
    /// Q-table and fill the stores, and are never measured.
    #[arg(long, value_delimiter = ',', default_value = TRAIN_MAPS)]
    train_maps: Vec<PathBuf>,
    /// Measured maps (YAML paths or folders); start and goal from their .start_goal files.
    #[arg(long, value_delimiter = ',', default_value = MEASURED_MAPS)]
    maps: Vec<PathBuf>,
    /// Methods.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "q,q-llm,q-rules,dqn,dqn-llm,dqn-rules")]
    methods: Vec<Method>,
    /// Scenarios.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "static,dynamic")]
    scenarios: Vec<ScenarioArg>,
    /// Measured episodes per method, scenario and measured map (each a seed of its own).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Plain Q-learning training episodes per scenario, cycling over the training maps.
    #[arg(long, default_value_t = 2000)]
    train_episodes: usize,
    /// Advised episodes per training map that fill each advised cell's RAG store first.
    #[arg(long, default_value_t = 3)]
    store_episodes: usize,
    /// Advised episodes per training map, with the filled store, on whose
    /// oracle-labelled decisions the model's margin thresholds are calibrated.
    #[arg(long, default_value_t = 2)]
    calibration_episodes: usize,
    /// Earlier runs' `--out` folders whose labelled decisions on the training
    /// maps each calibrated cell adds to its own: the same cell's
    /// `decisions/<cell>-training.jsonl` and `<cell>-calibration.jsonl`
    /// (e.g. `q-llm-static-…`), never a measured map's file. A handful of
    /// labels per situation decides by chance (docs/experiment.md, *A
    /// calibration on more labels*); with these the thresholds rest on every
    /// run's. With them, `--calibration-episodes 0` calibrates on them alone.
    #[arg(long, value_delimiter = ',')]
    calibration_from: Vec<PathBuf>,
    /// How the calibration scores the model's answers: `content` (its
    /// candidate delivered right after the trigger, as the rules' answers
    /// arrive) or `delivered` (what the robot got: late by the model's
    /// latency, after the rules' provisional answer in anytime situations;
    /// needs labels with a delivered score, which every calibration run
    /// writes). Default `delivered`: the content score gave the model
    /// answers that arrive too late to count (docs/experiment.md, *Scored as
    /// the robot got it*).
    #[arg(long, value_enum, default_value_t = ModelScore::Delivered)]
    calibration_score: ModelScore,
    /// What a calibrated threshold must also gain on: `in-sample` (the
    /// decisions it was chosen on) or `leave-one-map-out` (also each training
    /// map's decisions under the threshold chosen on the other maps; else the
    /// rules answer). docs/experiment.md, *Sixteen thousand labels*.
    #[arg(long, value_enum, default_value_t = crate::calibrate::Rule::InSample)]
    calibration_rule: crate::calibrate::Rule,
    /// Q+LLM with one lever removed at a time (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',')]
    ablations: Vec<Ablation>,
    /// Measured episodes per map of each ablation cell.
    #[arg(long, default_value_t = 6)]
    ablation_episodes: usize,
    /// Scenarios the ablations run in.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "dynamic")]
    ablation_scenarios: Vec<ScenarioArg>,
    /// Rules delayed by this much, ms; 0: by the Q+LLM cell's measured median
    /// trigger-to-final latency (or 400 ms if it did not run).
    #[arg(long, default_value_t = 0)]
    rules_delay_ms: u64,
    /// Learning curve: Q and Q+LLM from an empty table for this many episodes
    /// (static, cycling over the measured maps); 0: skip.
    #[arg(long, default_value_t = 0)]
    curve_episodes: usize,
    /// Episodes per point of the learning curve.
    #[arg(long, default_value_t = 10)]
    curve_block: usize,
    /// DQN weight blob (default: the firmware's).
    #[arg(long)]
    dqn_blob: Option<PathBuf>,
    /// Label every trigger of the measured advised cells with the oracle.
    #[arg(long)]
    oracle: bool,
    /// The measured advised cells' triggers answered by the oracle's best
    /// candidate instead of their advisor (`loadgen sim --oracle-advisor`):
    /// with `--methods q-rules` or `dqn-rules`, the most that advice can add
    /// (docs/experiment.md, *The oracle as the advisor*).
    #[arg(long)]
    oracle_advisor: bool,
    /// With `--oracle-advisor`: the situations the oracle answers
    /// (comma-separated, as `--situations`); the others keep the cell's
    /// advisor. Default: all.
    #[arg(long, value_delimiter = ',', value_parser = parse_situation)]
    oracle_situations: Vec<Situation>,
    /// Smoke profile: one training and one measured map, a few episodes, Q and Q+LLM, static.
    #[arg(long)]
    quick: bool,
    /// Seed.
    #[arg(long, default_value_t = 21)]
    seed: u64,
    /// Output folder.
    #[arg(long, default_value = "out/experiment")]
    out: PathBuf,
    /// Service config (TOML).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The situations the decision function may ask for help in, in every
    /// cell (comma-separated names as in the protocol: high_risk_avoidance,
    /// deadlock_resolution, navigation_optimization, q_table_enhancement,
    /// adaptive_exploration, learning_rate_optimization, adaptive_speed).
    /// Default: all seven.
    #[arg(long, value_delimiter = ',', value_parser = parse_situation)]
    situations: Vec<Situation>,
    /// High-risk avoidance fires at a reading at or below this, mm, in every
    /// advised cell. Default: the firmware's (80).
    #[arg(long)]
    critical_mm: Option<u16>,
    /// High-risk avoidance does not fire again within this time of its last
    /// trigger, ms, in every advised cell. Default: the firmware's
    /// (`HIGH_RISK_COOLDOWN_MS`, 500).
    #[arg(long)]
    high_risk_cooldown_ms: Option<u32>,
    /// How long after an advice the controller measures its outcome (the
    /// Horizon frame, which labels it and against which the oracle rolls
    /// out), ms, in every cell. Default: the firmware's (3 000).
    #[arg(long)]
    horizon_ms: Option<u16>,
    /// Charge every answer at least this much simulated time, ms, in every
    /// advised cell: the rules' answers (~1 ms through the services) then
    /// land on the same step in every cell, and cells differ only where their
    /// answers differ in content or take longer (docs/loadgen.md). Default 0:
    /// what each took.
    #[arg(long, default_value_t = 0)]
    latency_floor_ms: u64,
}

/// Who gave each trigger's final answer: `model`, `rules (REASON)` (the
/// fallback, with its reason: `deadline`, `expired`, `margin`, …), or `none`
/// (no final answer reached the robot; the provisional rules answer of an
/// anytime situation, if any, was driven).
fn answer_tally(decisions: &[DecisionRecord]) -> BTreeMap<String, usize> {
    let mut tally = BTreeMap::new();
    for d in decisions {
        let key = match (d.answer_source.as_deref(), d.fallback_reason.as_deref()) {
            (None, _) => "none".to_string(),
            (Some("fallback"), reason) => format!("rules ({})", reason.unwrap_or("unknown")),
            (Some("llm" | "correction"), _) => "model".to_string(),
            (Some(other), _) => other.to_string(),
        };
        *tally.entry(key).or_insert(0) += 1;
    }
    tally
}

/// The store-filling runs' answers per cell: how often the model answered
/// and how often, and why, the rules did (the misses of the model before
/// anything is calibrated).
fn fill_md(fill: &BTreeMap<String, BTreeMap<String, usize>>) -> String {
    let mut md = String::new();
    if fill.is_empty() {
        return md;
    }
    let _ = writeln!(md, "\n### Store filling on training maps (who answered)\n");
    let _ = writeln!(md, "| cell | triggers | final answers |");
    let _ = writeln!(md, "|---|---|---|");
    for (cell, tally) in fill {
        let n: usize = tally.values().sum();
        let parts: Vec<String> = tally.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let _ = writeln!(md, "| {cell} | {n} | {} |", parts.join(", "));
    }
    md
}

/// Whether two paths name one folder (an absent one only by its text).
fn same_dir(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => a == b,
    }
}

/// Where a run writes `cell`'s (`q-llm/static`) decisions of one `part`: a
/// measured map's stem, `training` (store filling) or `calibration`.
fn decisions_file(run: &Path, cell: &str, part: &str) -> PathBuf {
    run.join("decisions").join(format!("{}-{part}.jsonl", cell.replace('/', "-")))
}

/// The labelled training-map decisions of `cell` (`q-llm/static`) in earlier
/// runs' `folders` (`--calibration-from`): each folder's
/// `decisions/<cell>-training.jsonl` and `<cell>-calibration.jsonl`, where
/// they exist. No other file is read, so no measured map's decision reaches a
/// calibration.
fn prior_decisions(folders: &[PathBuf], cell: &str) -> anyhow::Result<Vec<DecisionRecord>> {
    let mut out = Vec::new();
    for d in folders {
        for part in ["training", "calibration"] {
            let f = decisions_file(d, cell, part);
            if f.is_file() {
                out.extend(crate::decisions::read_jsonl(&f)?);
            }
        }
    }
    Ok(out)
}

fn parse_situation(name: &str) -> Result<Situation, String> {
    Situation::ALL.into_iter().find(|s| s.name() == name).ok_or_else(|| {
        let names: Vec<&str> = Situation::ALL.iter().map(|s| s.name()).collect();
        format!("unknown situation '{name}' (one of {})", names.join(", "))
    })
}

impl ExperimentArgs {
    /// Refuses arguments that leave nothing to measure or break the split,
    /// before anything trains.
    fn check(&self) -> anyhow::Result<()> {
        if self.maps.is_empty() {
            bail!("--maps is empty: nothing to measure");
        }
        if self.episodes == 0 {
            bail!("--episodes is 0: nothing to measure (at least 1 per method, scenario and map)");
        }
        if let Some(m) = self.maps.iter().find(|m| self.train_maps.contains(m)) {
            bail!("{} is both a training and a measured map: the split must be disjoint", m.display());
        }
        if self.critical_mm == Some(0) {
            bail!("--critical-mm is 0: high-risk avoidance would never fire");
        }
        for d in &self.calibration_from {
            if !d.join("decisions").is_dir() {
                bail!("--calibration-from {}: no decisions/ folder there (an experiment's --out)", d.display());
            }
            if same_dir(d, &self.out) {
                bail!("--calibration-from {} is this run's --out: its decisions would be counted twice", d.display());
            }
        }
        Ok(())
    }

    /// The situations `--situations` enables (all seven without it), each
    /// once, in priority order.
    fn enabled_situations(&self) -> Vec<Situation> {
        Situation::ALL.into_iter().filter(|s| self.situations.is_empty() || self.situations.contains(s)).collect()
    }

    /// The controller of every cell: the firmware's defaults, asking for help
    /// only in `--situations`.
    fn controller(&self) -> ControllerConfig {
        let mut c = crate::sim::controller_with_horizon(self.horizon_ms);
        c.decision.situation_enabled = [false; Situation::ALL.len()];
        for s in self.enabled_situations() {
            c.decision.situation_enabled[s.index()] = true;
        }
        if let Some(mm) = self.critical_mm {
            c.decision.critical_mm = mm;
        }
        if let Some(ms) = self.high_risk_cooldown_ms {
            c.decision.cooldown_ms[Situation::HighRiskAvoidance.index()] = ms;
        }
        c
    }

    fn apply_quick(&mut self) {
        if !self.quick {
            return;
        }
        self.train_maps.truncate(1);
        self.maps.truncate(1);
        self.methods = vec![Method::Q, Method::QLlm];
        self.scenarios = vec![ScenarioArg::Static];
        self.ablation_scenarios = vec![ScenarioArg::Static];
        self.episodes = self.episodes.min(2);
        self.train_episodes = self.train_episodes.min(20);
        self.store_episodes = self.store_episodes.min(1);
        self.calibration_episodes = self.calibration_episodes.min(1);
        self.ablation_episodes = self.ablation_episodes.min(1);
        self.curve_episodes = self.curve_episodes.min(4);
        self.curve_block = self.curve_block.min(2);
    }
}

/// One measured episode, as written to `episodes.jsonl` and `results.csv`.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// The cell: method, or method/ablation.
    pub cell: String,
    /// Scenario.
    pub scenario: ScenarioArg,
    /// Measured map (file stem).
    pub map: String,
    /// Episode index within the map's run (pairs with other cells).
    pub index: usize,
    /// The episode.
    #[serde(flatten)]
    pub episode: EpisodeRecord,
}

/// Aggregates of one cell over all measured maps.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    /// Episodes.
    pub episodes: usize,
    /// Success rate.
    pub success: Option<Estimate>,
    /// Collision rate.
    pub collision: Option<Estimate>,
    /// Timeout rate.
    pub timeout: Option<Estimate>,
    /// Time to goal, s.
    pub time_to_goal_s: Option<Estimate>,
    /// Deadlocks / recovered.
    pub deadlocks: (usize, usize),
    /// Recovery rate.
    pub recovery: Option<Estimate>,
    /// Mean episode return.
    pub episode_return: Option<Estimate>,
    /// Advice: model / fallback / provisional rules.
    pub advice: (u64, u64, u64),
    /// Final-answer latency p50 / p99 over maps, µs (trigger-to-final with
    /// anytime advice, else trigger-to-advice; max over maps): every final
    /// answer, the model's and the fallback's — what the model's pipeline
    /// costs, not only the answers it won. (JSON key `model_latency_us`, its
    /// name in the reports already written.)
    #[serde(rename = "model_latency_us")]
    pub final_latency_us: (u64, u64),
    /// Trigger-to-first-answer p50 / p99, µs (max over maps).
    pub trigger_to_advice_us: (u64, u64),
    /// What the collisions hit.
    pub hits: Hits,
}

/// Half the angle the three sensors cover, degrees: the side beams' mounting
/// angle plus half their cone (30° + 12.5° in `hybridnav_sim::sensors`).
pub fn sensor_view_deg() -> f64 {
    use hybridnav_sim::sensors::{BEAM_MOUNT_RAD, CONE_FULL_ANGLE_RAD};
    (BEAM_MOUNT_RAD[1].abs() + CONE_FULL_ANGLE_RAD / 2.0).to_degrees()
}

/// What a cell's collisions hit, and how many the sensors never saw coming.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq)]
pub struct Hits {
    /// Collisions with a map cell or edge.
    pub obstacle: usize,
    /// Collisions with a mover.
    pub mover: usize,
    /// Of those, with the mover beyond the sensors' view at contact (more
    /// than [`sensor_view_deg`] off the heading): hit from the side or behind.
    pub mover_side: usize,
    /// Collisions with no valid reading at or below the high-risk threshold
    /// (`critical_mm`) in the last second before the contact: the decision
    /// function could not have asked for help on them.
    pub unseen: usize,
}

impl Hits {
    /// Counts the collisions of `rows`, `critical_mm` being the high-risk threshold.
    fn of(rows: &[&Row], critical_mm: u16) -> Self {
        let mut h = Hits::default();
        let view = sensor_view_deg();
        for e in rows.iter().map(|r| &r.episode).filter(|e| e.outcome == "collision") {
            match e.hit {
                Some("mover") => {
                    h.mover += 1;
                    h.mover_side += usize::from(e.hit_bearing_deg.is_some_and(|b| b.abs() > view));
                }
                _ => h.obstacle += 1,
            }
            h.unseen += usize::from(e.closest_seen_mm.is_none_or(|d| d > critical_mm));
        }
        h
    }
}

fn aggregate(rows: &[&Row], reports: &[&SimReport]) -> Cell {
    let n = rows.len();
    let count = |o: &str| rows.iter().filter(|r| r.episode.outcome == o).count();
    let times: Vec<f64> = rows.iter().filter_map(|r| r.episode.time_to_goal_s).collect();
    let returns: Vec<f64> = rows.iter().map(|r| f64::from(r.episode.episode_return)).collect();
    let dl: usize = rows.iter().map(|r| r.episode.deadlocks).sum();
    let rec: usize = rows.iter().map(|r| r.episode.deadlocks_recovered).sum();
    let lat = |path: &str, q: fn(&crate::latency::LatencySummary) -> u64| {
        reports.iter().filter_map(|r| r.latency_us.get(path)).filter(|s| s.count > 0).map(q).max().unwrap_or(0)
    };
    let final_or_first = |q: fn(&crate::latency::LatencySummary) -> u64| {
        let f = lat("trigger_to_final", q);
        if f > 0 { f } else { lat("trigger_to_advice", q) }
    };
    Cell {
        episodes: n,
        success: wilson_interval(count("success"), n),
        collision: wilson_interval(count("collision"), n),
        timeout: wilson_interval(count("timeout"), n),
        time_to_goal_s: mean_interval(&times),
        deadlocks: (dl, rec),
        recovery: wilson_interval(rec, dl),
        episode_return: mean_interval(&returns),
        advice: (
            reports.iter().map(|r| r.advice_llm).sum(),
            reports.iter().map(|r| r.advice_fallback).sum(),
            reports.iter().map(|r| r.advice_rules).sum(),
        ),
        final_latency_us: (final_or_first(|s| s.p50), final_or_first(|s| s.p99)),
        trigger_to_advice_us: (lat("trigger_to_advice", |s| s.p50), lat("trigger_to_advice", |s| s.p99)),
        hits: Hits::of(rows, ControllerConfig::default().decision.critical_mm),
    }
}

/// A paired comparison of two cells.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// `cell − against`.
    pub cell: String,
    /// The reference.
    pub against: String,
    /// Scenario.
    pub scenario: ScenarioArg,
    /// Pairs (same map, same episode index).
    pub pairs: usize,
    /// Success difference, with its bootstrap 95 % interval.
    pub success: Option<Estimate>,
    /// Collision difference.
    pub collision: Option<Estimate>,
}

fn compare(rows: &[Row], cell: &str, against: &str, scenario: ScenarioArg, seed: u64) -> Option<Comparison> {
    let key = |r: &Row| (r.map.clone(), r.index);
    let base: BTreeMap<_, &Row> =
        rows.iter().filter(|r| r.cell == against && r.scenario == scenario).map(|r| (key(r), r)).collect();
    let mut ds = Vec::new();
    let mut dc = Vec::new();
    for r in rows.iter().filter(|r| r.cell == cell && r.scenario == scenario) {
        if let Some(b) = base.get(&key(r)) {
            let is = |r: &Row, o: &str| f64::from(u8::from(r.episode.outcome == o));
            ds.push(is(r, "success") - is(b, "success"));
            dc.push(is(r, "collision") - is(b, "collision"));
        }
    }
    if ds.is_empty() {
        return None;
    }
    Some(Comparison {
        cell: cell.into(),
        against: against.into(),
        scenario,
        pairs: ds.len(),
        success: paired_bootstrap(&ds, 10_000, seed),
        collision: paired_bootstrap(&dc, 10_000, seed ^ 1),
    })
}

/// The paper's Table 3, by (method, scenario): recovery, time to goal (s),
/// collision, success.
fn paper(method: Method, scenario: ScenarioArg) -> Option<(f64, f64, f64, f64)> {
    use Method::*;
    use ScenarioArg::*;
    Some(match (method, scenario) {
        (Q, Static) => (0.55, 45.0, 0.18, 0.72),
        (QLlm, Static) => (0.88, 30.0, 0.07, 0.91),
        (Dqn, Static) => (0.70, 35.0, 0.12, 0.85),
        (DqnLlm, Static) => (0.92, 25.0, 0.05, 0.94),
        (Q, Dynamic) => (0.40, 58.0, 0.25, 0.66),
        (QLlm, Dynamic) => (0.81, 38.0, 0.11, 0.87),
        (Dqn, Dynamic) => (0.62, 44.0, 0.17, 0.78),
        (DqnLlm, Dynamic) => (0.89, 31.0, 0.08, 0.91),
        (QRules | DqnRules, _) => return None,
    })
}

fn pct(e: &Option<Estimate>) -> String {
    match e {
        Some(Estimate { value, ci95: Some((lo, hi)), .. }) => {
            format!("{:.0}% [{:.0}–{:.0}]", value * 100.0, lo * 100.0, hi * 100.0)
        }
        Some(e) => format!("{:.0}%", e.value * 100.0),
        None => "–".into(),
    }
}

fn signed_pct(e: &Option<Estimate>) -> String {
    match e {
        Some(Estimate { value, ci95: Some((lo, hi)), .. }) => {
            format!("{:+.0} [{:+.0}, {:+.0}]", value * 100.0, lo * 100.0, hi * 100.0)
        }
        Some(e) => format!("{:+.0}", e.value * 100.0),
        None => "–".into(),
    }
}

fn secs(e: &Option<Estimate>) -> String {
    match e {
        Some(Estimate { value, ci95: Some((lo, hi)), .. }) => format!("{value:.1} [{lo:.1}–{hi:.1}]"),
        Some(e) => format!("{:.1}", e.value),
        None => "–".into(),
    }
}

fn stem(p: &Path) -> String {
    p.file_stem().and_then(|s| s.to_str()).unwrap_or("map").to_string()
}

/// Where one cell runs: its scenario, the trained table or network it starts
/// from, its services' folder and its name (`method/scenario`).
#[derive(Clone, Copy)]
struct CellRun<'a> {
    scenario: ScenarioArg,
    trained: &'a Option<PathBuf>,
    work: &'a Path,
    cell: &'a str,
}

/// A cell to run: its name, method, service config, controller config and store filling.
#[derive(Clone)]
struct Variant {
    name: String,
    method: Method,
    service: Config,
    controller: ControllerConfig,
    store_episodes: usize,
    episodes: usize,
    /// Calibrate the model's margin thresholds on the store-filling decisions.
    calibrate: bool,
    /// Import the oracle's best answers of the store-filling decisions into the store.
    oracle_examples: bool,
    /// A DQN blob other than the experiment's (the hand-set baseline).
    dqn_blob: Option<PathBuf>,
}

/// Everything one experiment run shares.
struct Plan {
    a: ExperimentArgs,
    svc: Config,
    rows: Vec<Row>,
    reports: BTreeMap<String, Vec<SimReport>>,
    calibrations: BTreeMap<String, Vec<Calibration>>,
    /// Per calibrated cell, how many of its calibration's decisions came from
    /// earlier runs (`--calibration-from`).
    prior_decisions: BTreeMap<String, usize>,
    /// Per advised cell, who gave the final answers of its store-filling runs
    /// ([`answer_tally`]).
    fill_answers: BTreeMap<String, BTreeMap<String, usize>>,
    /// Per advised cell, the median final-answer latency of its store-filling
    /// runs, ms: the model answering every trigger (nothing calibrated yet).
    fill_latency_ms: BTreeMap<String, u64>,
    t0: Instant,
}

impl Plan {
    fn base(&self, map: &Path, scenario: ScenarioArg, work_dir: PathBuf) -> anyhow::Result<SimOptions> {
        self.base_with(map, scenario, work_dir, self.a.dqn_blob.clone())
    }

    fn base_with(
        &self,
        map: &Path,
        scenario: ScenarioArg,
        work_dir: PathBuf,
        dqn_blob: Option<PathBuf>,
    ) -> anyhow::Result<SimOptions> {
        let (start, goal) = start_goal(map, None, None)?;
        Ok(SimOptions {
            scenario,
            seed: self.a.seed,
            dqn_blob,
            controller: self.a.controller(),
            latency_floor_ms: self.a.latency_floor_ms,
            ..SimOptions::new(map.to_path_buf(), start, goal, self.svc.clone(), work_dir)
        })
    }

    fn say(&self, what: impl AsRef<str>) {
        println!("[{:>5.0} s] {}", self.t0.elapsed().as_secs_f64(), what.as_ref());
    }

    /// Trains the scenario's Q-table on the training maps; returns its file.
    fn train_table(&self, scenario: ScenarioArg) -> anyhow::Result<Option<PathBuf>> {
        let table = self.a.out.join(format!("tables/q-{scenario:?}.bin").to_lowercase());
        let _ = std::fs::remove_file(&table);
        if self.a.train_episodes == 0 || self.a.train_maps.is_empty() {
            return Ok(None);
        }
        self.say(format!(
            "{scenario:?}: training the Q-table, {} episodes over the training maps",
            self.a.train_episodes
        ));
        let chunk = 50usize;
        let mut done = 0;
        let mut k = 0u64;
        while done < self.a.train_episodes {
            let map = &self.a.train_maps[k as usize % self.a.train_maps.len()];
            let n = chunk.min(self.a.train_episodes - done);
            sim::run(&SimOptions {
                episodes: 0,
                train_episodes: n,
                q_table: Some(table.clone()),
                seed: self.a.seed + 1000 + k,
                ..self.base(map, scenario, self.a.out.join("services/training"))?
            })?;
            done += n;
            k += 1;
        }
        Ok(Some(table))
    }

    /// A fresh copy of the trained table for one run (Q methods), or none.
    fn table_copy(&self, trained: &Option<PathBuf>, v: &Variant, tag: &str) -> anyhow::Result<Option<PathBuf>> {
        if v.method.dqn() {
            return Ok(None);
        }
        let copy = self.a.out.join(format!("tables/{}-{tag}.bin", v.name.replace('/', "-")));
        let _ = std::fs::remove_file(&copy);
        if let Some(t) = trained {
            std::fs::copy(t, &copy).with_context(|| format!("cannot copy {}", t.display()))?;
        }
        Ok(Some(copy))
    }

    /// One cell: its store filled (and calibrated) on the training maps when
    /// the model advises it, then its measured episodes on every map.
    fn run_variant(&mut self, v: &Variant, scenario: ScenarioArg, trained: &Option<PathBuf>) -> anyhow::Result<()> {
        let cell = format!("{}/{scenario:?}", v.name).to_lowercase();
        let work = self.a.out.join("services").join(cell.replace('/', "-"));
        let _ = std::fs::remove_dir_all(&work);
        let at = CellRun { scenario, trained, work: &work, cell: &cell };
        let mut v = v.clone();
        if v.method.llm() && !v.method.rules_only() && v.store_episodes > 0 {
            self.fill_store(&v, &at)?;
            if v.calibrate && (self.a.calibration_episodes > 0 || !self.a.calibration_from.is_empty()) {
                self.calibrate_cell(&mut v, &at)?;
            }
        }
        for map in self.a.maps.clone() {
            self.measure(&v, &at, &map)?;
        }
        Ok(())
    }

    /// Fills the cell's store from advised episodes on the training maps
    /// (oracle-labelled examples too, when the cell imports them), and keeps
    /// their decisions and the model's answer latency.
    fn fill_store(&mut self, v: &Variant, at: &CellRun<'_>) -> anyhow::Result<()> {
        let CellRun { scenario, trained, work, cell } = *at;
        self.say(format!("{cell}: filling its store, {} episodes per training map", v.store_episodes));
        let label = v.calibrate || v.oracle_examples;
        let (decisions, reports) = self.training_runs(v, scenario, trained, work, v.store_episodes, 2000, label)?;
        let c = aggregate(&[], &reports.iter().collect::<Vec<_>>());
        if c.final_latency_us.0 > 0 {
            self.fill_latency_ms.insert(cell.to_string(), c.final_latency_us.0 / 1000);
        }
        write_jsonl(&decisions_file(&self.a.out, cell, "training"), &decisions)?;
        self.fill_answers.insert(cell.to_string(), answer_tally(&decisions));
        if v.oracle_examples {
            let n = import_oracle_examples(work, &decisions)?;
            self.say(format!("{cell}: {n} oracle-labelled examples into its store"));
        }
        Ok(())
    }

    /// Calibrates the cell's margins on oracle-labelled episodes on the
    /// training maps — the model as it will be measured, with the filled
    /// store — and on the same cell's labelled training-map decisions of
    /// earlier runs (`--calibration-from`), and puts them into its service
    /// config.
    fn calibrate_cell(&mut self, v: &mut Variant, at: &CellRun<'_>) -> anyhow::Result<()> {
        let CellRun { scenario, trained, work, cell } = *at;
        let n = self.a.calibration_episodes;
        let mut decisions = Vec::new();
        if n > 0 {
            self.say(format!("{cell}: calibrating, {n} episodes per training map"));
            decisions = self.training_runs(v, scenario, trained, work, n, 2500, true)?.0;
            write_jsonl(&decisions_file(&self.a.out, cell, "calibration"), &decisions)?;
        }
        let prior = prior_decisions(&self.a.calibration_from, cell)?;
        if !self.a.calibration_from.is_empty() {
            self.say(format!("{cell}: {} decisions of earlier runs added to the calibration", prior.len()));
            self.prior_decisions.insert(cell.to_string(), prior.len());
        }
        decisions.extend(prior);
        let cal = calibrate_by(
            &decisions,
            crate::calibrate::MIN_KEPT,
            &self.a.enabled_situations(),
            &v.service.llm.anytime,
            self.a.calibration_score,
            self.a.calibration_rule,
        );
        crate::calibrate::apply(&cal, &mut v.service.llm.min_margin);
        self.calibrations.insert(cell.to_string(), cal);
        Ok(())
    }

    /// The cell's measured episodes on one map: their rows, report and
    /// decisions, and the trajectories plot for the first map.
    fn measure(&mut self, v: &Variant, at: &CellRun<'_>, map: &Path) -> anyhow::Result<()> {
        let CellRun { scenario, trained, work, cell } = *at;
        let m = stem(map);
        self.say(format!("{cell}: {m}, {} episodes", v.episodes));
        let q_table = self.table_copy(trained, v, &m)?;
        let run: SimRun = sim::run(&SimOptions {
            method: v.method,
            episodes: v.episodes,
            q_table,
            service_config: v.service.clone(),
            controller: v.controller,
            oracle: (self.a.oracle && v.method.llm()).then(Default::default),
            oracle_advisor: self.a.oracle_advisor && v.method.llm(),
            oracle_situations: self.a.oracle_situations.clone(),
            progress: true,
            ..self.base_with(
                map,
                scenario,
                work.to_path_buf(),
                v.dqn_blob.clone().or_else(|| self.a.dqn_blob.clone()),
            )?
        })?;
        if self.a.maps.first().map(PathBuf::as_path) == Some(map) {
            let (start, goal) = start_goal(map, None, None)?;
            let p =
                self.a.out.join(format!("trajectories-{}-{scenario:?}.svg", v.name.replace('/', "-")).to_lowercase());
            let title = format!("{} on {m}, {scenario:?}", v.name);
            plot::trajectories(&p, &run.grid, start, goal, &run.traces, &title)?;
        }
        if !run.decisions.is_empty() {
            write_jsonl(&decisions_file(&self.a.out, cell, &m), &run.decisions)?;
        }
        for (index, e) in run.report.per_episode.iter().enumerate() {
            self.rows.push(Row { cell: v.name.clone(), scenario, map: m.clone(), index, episode: e.clone() });
        }
        self.reports.entry(cell.to_string()).or_default().push(run.report);
        Ok(())
    }

    /// `episodes` advised episodes on every training map (seeds from
    /// `seed_base`), in the cell's store; their decisions, oracle-labelled
    /// when `label`, and their reports.
    #[allow(clippy::too_many_arguments)]
    fn training_runs(
        &self,
        v: &Variant,
        scenario: ScenarioArg,
        trained: &Option<PathBuf>,
        work: &Path,
        episodes: usize,
        seed_base: u64,
        label: bool,
    ) -> anyhow::Result<(Vec<DecisionRecord>, Vec<SimReport>)> {
        let mut decisions = Vec::new();
        let mut reports = Vec::new();
        for (i, map) in self.a.train_maps.iter().enumerate() {
            let q_table = self.table_copy(trained, v, &format!("train-{i}"))?;
            let run = sim::run(&SimOptions {
                method: v.method,
                episodes,
                q_table,
                seed: self.a.seed + seed_base + i as u64,
                service_config: v.service.clone(),
                controller: v.controller,
                oracle: label.then(Default::default),
                ..self.base(map, scenario, work.to_path_buf())?
            })?;
            let m = stem(map);
            decisions.extend(run.decisions.into_iter().map(|d| DecisionRecord { map: Some(m.clone()), ..d }));
            reports.push(run.report);
        }
        Ok((decisions, reports))
    }

    /// The model's median answer latency, ms, for the rules-delayed ablation:
    /// the median final-answer latency of the Q+LLM cell's store-filling
    /// runs, where the model answers every trigger it can in time (the measured runs answer most with the rules at once once the
    /// margins are calibrated, so their median says little about the model);
    /// else from its measured runs.
    fn model_latency_ms(&self, scenario: ScenarioArg) -> Option<u64> {
        let cell = format!("q-llm/{scenario:?}").to_lowercase();
        if let Some(ms) = self.fill_latency_ms.get(&cell) {
            return Some(*ms);
        }
        let reps = self.reports.get(&cell)?;
        let refs: Vec<&SimReport> = reps.iter().collect();
        let c = aggregate(&[], &refs);
        (c.final_latency_us.0 > 0).then_some(c.final_latency_us.0 / 1000)
    }

    fn ablation(&self, ab: Ablation, scenario: ScenarioArg) -> Variant {
        let mut v = Variant {
            name: format!("q-llm/{}", ab.name()),
            method: Method::QLlm,
            service: self.svc.clone(),
            controller: self.a.controller(),
            store_episodes: self.a.store_episodes,
            episodes: self.a.ablation_episodes,
            calibrate: true,
            oracle_examples: true,
            dqn_blob: None,
        };
        match ab {
            Ablation::RulesDelayed => {
                v.method = Method::QRules;
                let d = if self.a.rules_delay_ms > 0 {
                    self.a.rules_delay_ms
                } else {
                    self.model_latency_ms(scenario).unwrap_or(400)
                };
                v.service.llm.rules_delay_ms = d;
                v.service.llm.anytime.clear();
                v.name = format!("q-rules/delayed-{d}ms");
            }
            Ablation::NoAnytime => v.service.llm.anytime.clear(),
            Ablation::PermanentParams => v.controller.advice.lend_parameters = false,
            Ablation::NoFacts => v.service.prompt.facts = false,
            Ablation::RewardLabels => v.service.feedback.labels = Labels::Reward,
            Ablation::EmptyStore => v.store_episodes = 0,
            Ablation::Generate => v.service.llm.choice = hybridnav_config::Choice::Generate,
            Ablation::NoCalibration => v.calibrate = false,
            Ablation::NoOracleExamples => v.oracle_examples = false,
        }
        v
    }

    fn learning_curve(&mut self) -> anyhow::Result<Curves> {
        let mut out = BTreeMap::new();
        if self.a.curve_episodes == 0 {
            return Ok(out);
        }
        for method in [Method::Q, Method::QLlm] {
            self.say(format!(
                "learning curve: {} from an empty table, {} episodes",
                method.name(),
                self.a.curve_episodes
            ));
            let table = self.a.out.join(format!("tables/curve-{}.bin", method.name()));
            let _ = std::fs::remove_file(&table);
            let work = self.a.out.join(format!("services/curve-{}", method.name()));
            let _ = std::fs::remove_dir_all(&work);
            let mut eps: Vec<EpisodeRecord> = Vec::new();
            let mut k = 0usize;
            // The model as calibrated for the static Q+LLM cell, when it ran.
            let mut service = self.svc.clone();
            if let Some(cal) = self.calibrations.get("q-llm/static") {
                crate::calibrate::apply(cal, &mut service.llm.min_margin);
            }
            while eps.len() < self.a.curve_episodes {
                let map = &self.a.maps[k % self.a.maps.len()];
                let n = self.a.curve_block.min(self.a.curve_episodes - eps.len());
                let r = sim::run(&SimOptions {
                    method,
                    episodes: n,
                    q_table: Some(table.clone()),
                    seed: self.a.seed + 3000 + k as u64,
                    service_config: service.clone(),
                    ..self.base(map, ScenarioArg::Static, work.clone())?
                })?;
                eps.extend(r.report.per_episode);
                k += 1;
            }
            let blocks: Vec<(f64, f64, f64)> = eps
                .chunks(self.a.curve_block.max(1))
                .enumerate()
                .map(|(i, b)| {
                    let n = b.len() as f64;
                    let s = b.iter().filter(|e| e.outcome == "success").count() as f64 / n;
                    let ret = b.iter().map(|e| f64::from(e.episode_return)).sum::<f64>() / n;
                    (((i + 1) * self.a.curve_block) as f64, s, ret)
                })
                .collect();
            out.insert(method.name().to_string(), blocks);
        }
        Ok(out)
    }
}

fn variants(a: &ExperimentArgs, svc: &Config) -> anyhow::Result<Vec<Variant>> {
    let mut out: Vec<Variant> = a
        .methods
        .iter()
        .map(|m| Variant {
            name: m.name().to_string(),
            method: *m,
            service: svc.clone(),
            controller: a.controller(),
            store_episodes: a.store_episodes,
            episodes: a.episodes,
            calibrate: true,
            oracle_examples: true,
            dqn_blob: None,
        })
        .collect();
    // The trained DQN against the hand-set network it replaces, on the same worlds.
    if a.methods.contains(&Method::Dqn) && a.dqn_blob.is_none() {
        let p = a.out.join("tables/dqn-reactive-v1.bin");
        if let Some(d) = p.parent() {
            std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
        }
        std::fs::write(&p, hybridnav_firmware::dqn::REACTIVE_BLOB)
            .with_context(|| format!("cannot write {}", p.display()))?;
        out.push(Variant {
            name: "dqn-handset".into(),
            method: Method::Dqn,
            service: svc.clone(),
            controller: a.controller(),
            store_episodes: 0,
            episodes: a.episodes,
            calibrate: false,
            oracle_examples: false,
            dqn_blob: Some(p),
        });
    }
    Ok(out)
}

/// Puts the oracle's best answer of every labelled training decision into the
/// cell's store (`services/<cell>/rag.sqlite`) as a verified example.
fn import_oracle_examples(work: &Path, decisions: &[DecisionRecord]) -> anyhow::Result<usize> {
    let rows: Vec<_> = decisions
        .iter()
        .filter_map(|d| {
            let o = d.oracle.as_ref()?;
            let best = o.candidates.iter().find(|c| c.advice == o.best)?;
            Some((d.trigger.clone()?, best.answer.clone(), true))
        })
        .collect();
    let path = work.join("rag.sqlite");
    let mut store =
        hybridnav_rag::Store::open(&path, hybridnav_rag::StoreOptions { index: false, ..Default::default() })
            .with_context(|| format!("cannot open {}", path.display()))?;
    Ok(store.import_labelled(&rows, 0)?)
}

fn comparisons(plan: &Plan) -> Vec<Comparison> {
    let cells: Vec<String> = {
        let mut v: Vec<String> = plan.rows.iter().map(|r| r.cell.clone()).collect();
        v.sort();
        v.dedup();
        v
    };
    let mut out = Vec::new();
    for scenario in &plan.a.scenarios {
        for (cell, against) in [
            ("q-llm", "q"),
            ("q-rules", "q"),
            ("q-llm", "q-rules"),
            ("dqn-llm", "dqn"),
            ("dqn-rules", "dqn"),
            ("dqn-llm", "dqn-rules"),
            ("dqn", "dqn-handset"),
        ] {
            if let Some(c) = compare(&plan.rows, cell, against, *scenario, plan.a.seed) {
                out.push(c);
            }
        }
        for c in cells.iter().filter(|c| c.starts_with("q-llm/") || c.starts_with("q-rules/")) {
            if let Some(x) = compare(&plan.rows, c, "q-llm", *scenario, plan.a.seed) {
                out.push(x);
            }
        }
    }
    out
}

fn csv(rows: &[Row]) -> String {
    let mut s = String::from(
        "cell,scenario,map,index,episode,outcome,duration_s,time_to_goal_s,deadlocks,deadlocks_recovered,barn_score,distance_m,triggers,advice,fallbacks,epsilon,return,hit,closest_seen_mm,hit_bearing_deg\n",
    );
    for r in rows {
        let e = &r.episode;
        let _ = writeln!(
            s,
            "{},{:?},{},{},{},{},{:.2},{},{},{},{:.4},{:.2},{},{},{},{:.4},{:.3},{},{},{}",
            r.cell,
            r.scenario,
            r.map,
            r.index,
            e.episode,
            e.outcome,
            e.duration_s,
            e.time_to_goal_s.map_or(String::new(), |t| format!("{t:.2}")),
            e.deadlocks,
            e.deadlocks_recovered,
            e.barn_score,
            e.distance_m,
            e.triggers,
            e.advice,
            e.fallbacks,
            e.epsilon,
            e.episode_return,
            e.hit.unwrap_or(""),
            e.closest_seen_mm.map_or(String::new(), |d| d.to_string()),
            e.hit_bearing_deg.map_or(String::new(), |b| format!("{b:.1}"))
        );
    }
    s.replace("Static", "static").replace("Dynamic", "dynamic")
}

fn markdown(
    a: &ExperimentArgs,
    cells: &BTreeMap<String, Cell>,
    cmp: &[Comparison],
    curve: &Curves,
    wall_s: f64,
) -> String {
    let mut md = setup_md(a);
    let mut cols: Vec<(String, Option<Method>)> = a.methods.iter().map(|m| (m.name().to_string(), Some(*m))).collect();
    if cells.keys().any(|k| k.starts_with("dqn-handset/")) {
        cols.push(("dqn-handset".into(), None));
    }
    for scenario in &a.scenarios {
        md.push_str(&scenario_md(*scenario, &cols, cells));
    }
    md.push_str(&comparisons_md(cmp));
    md.push_str(&ablations_md(cells));
    md.push_str(&curve_md(curve));
    let _ = writeln!(md, "\nWall time: {wall_s:.0} s.");
    md
}

/// The run's setup: maps, scale, training, seed, and what the flags changed
/// (`--situations`, `--critical-mm`, `--high-risk-cooldown-ms`,
/// `--latency-floor-ms`).
fn setup_md(a: &ExperimentArgs) -> String {
    let mut md = String::new();
    let names = |m: &[PathBuf]| m.iter().map(|p| stem(p)).collect::<Vec<_>>().join(", ");
    let _ = writeln!(
        md,
        "Training/tuning maps: {}. Measured maps: {}. {} measured episodes per map and cell ({} per cell); \
         Q-tables trained {} episodes over the training maps; {} advised episodes per training map fill each \
         advised cell's store; seed {}.\n",
        names(&a.train_maps),
        names(&a.maps),
        a.episodes,
        a.episodes * a.maps.len(),
        a.train_episodes,
        a.store_episodes,
        a.seed
    );
    let enabled = a.enabled_situations();
    if enabled.len() < Situation::ALL.len() {
        let names: Vec<&str> = enabled.iter().map(|s| s.name()).collect();
        let _ = writeln!(md, "Advice asked for only in: {} (`--situations`).\n", names.join(", "));
    }
    if let Some(mm) = a.critical_mm {
        let _ = writeln!(md, "High-risk avoidance fires at a reading of {mm} mm or less (`--critical-mm`).\n");
    }
    if let Some(ms) = a.high_risk_cooldown_ms {
        let _ = writeln!(
            md,
            "High-risk avoidance may fire again {ms} ms after its last trigger (`--high-risk-cooldown-ms`).\n"
        );
    }
    if let Some(ms) = a.horizon_ms {
        let _ = writeln!(md, "Advice outcomes measured over {ms} ms (`--horizon-ms`).\n");
    }
    if a.latency_floor_ms > 0 {
        let _ = writeln!(
            md,
            "Every answer is charged at least {} ms of simulated time (`--latency-floor-ms`).\n",
            a.latency_floor_ms
        );
    }
    if a.oracle_advisor {
        let only: Vec<&str> = a.oracle_situations.iter().map(|s| s.name()).collect();
        let _ = writeln!(
            md,
            "The advised cells' measured triggers{} answered by the oracle's best candidate, at the next step, \
             instead of their advisor (`--oracle-advisor`): the most that advice can add.\n",
            if only.is_empty() { String::new() } else { format!(" in {}", only.join(", ")) }
        );
    }
    md
}

/// One scenario's table: a row per metric, a column per cell (`cols`: name,
/// and the method whose paper figure is quoted).
fn scenario_md(scenario: ScenarioArg, cols: &[(String, Option<Method>)], cells: &BTreeMap<String, Cell>) -> String {
    let mut md = String::new();
    let s = format!("{scenario:?}").to_lowercase();
    let _ = writeln!(md, "### {scenario:?}\n");
    let header: Vec<&str> = cols.iter().map(|(n, _)| n.as_str()).collect();
    let _ = writeln!(md, "| metric | {} |", header.join(" | "));
    let _ = writeln!(md, "|---|{}", "---|".repeat(cols.len()));
    type Fmt = fn(&Cell, Option<(f64, f64, f64, f64)>) -> String;
    let metrics: [(&str, Fmt); 7] = [
        ("successful navigation", |c, p| {
            format!("{}{}", pct(&c.success), p.map_or(String::new(), |p| format!(" (paper {:.0}%)", p.3 * 100.0)))
        }),
        ("collision rate", |c, p| {
            format!("{}{}", pct(&c.collision), p.map_or(String::new(), |p| format!(" (paper {:.0}%)", p.2 * 100.0)))
        }),
        ("deadlock recovery", |c, p| {
            format!(
                "{} of {} = {}{}",
                c.deadlocks.1,
                c.deadlocks.0,
                pct(&c.recovery),
                p.map_or(String::new(), |p| format!(" (paper {:.0}%)", p.0 * 100.0))
            )
        }),
        ("time to goal, s", |c, p| {
            format!("{}{}", secs(&c.time_to_goal_s), p.map_or(String::new(), |p| format!(" (paper {:.0})", p.1)))
        }),
        ("timeout", |c, _| pct(&c.timeout)),
        ("collisions: with a mover (from the side) / unseen", |c, _| {
            let h = c.hits;
            format!("{} ({}) / {} of {}", h.mover, h.mover_side, h.unseen, h.mover + h.obstacle)
        }),
        ("advice model / fallback / provisional; final answer p50 / p99", |c, _| {
            if c.advice == (0, 0, 0) {
                "–".into()
            } else {
                format!(
                    "{} / {} / {}; {} / {} ms",
                    c.advice.0,
                    c.advice.1,
                    c.advice.2,
                    c.final_latency_us.0 / 1000,
                    c.final_latency_us.1 / 1000
                )
            }
        }),
    ];
    for (name, f) in metrics {
        let vals: Vec<String> = cols
            .iter()
            .map(|(n, m)| {
                cells.get(&format!("{n}/{s}")).map_or("–".into(), |c| f(c, m.and_then(|m| paper(m, scenario))))
            })
            .collect();
        let _ = writeln!(md, "| {name} | {} |", vals.join(" | "));
    }
    md.push('\n');
    md
}

/// The paired differences, one row per comparison.
fn comparisons_md(cmp: &[Comparison]) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "### Paired differences (same map, same episode; bootstrap 95 % interval, points)\n");
    let _ = writeln!(md, "| cell − reference | scenario | pairs | Δ success | Δ collision |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    for c in cmp {
        let _ = writeln!(
            md,
            "| {} − {} | {:?} | {} | {} | {} |",
            c.cell,
            c.against,
            c.scenario,
            c.pairs,
            signed_pct(&c.success),
            signed_pct(&c.collision)
        );
    }
    md
}

/// The ablation cells (keys `method/ablation/scenario`); empty without any.
fn ablations_md(cells: &BTreeMap<String, Cell>) -> String {
    let mut md = String::new();
    let ablations: Vec<(&String, &Cell)> = cells.iter().filter(|(k, _)| k.matches('/').count() == 2).collect();
    if ablations.is_empty() {
        return md;
    }
    let _ = writeln!(md, "\n### Ablations (Q+LLM with one lever removed)\n");
    let _ = writeln!(md, "| cell | episodes | success | collision | final answer p50 ms |");
    let _ = writeln!(md, "|---|---|---|---|---|");
    for (k, c) in ablations {
        let _ = writeln!(
            md,
            "| {k} | {} | {} | {} | {} |",
            c.episodes,
            pct(&c.success),
            pct(&c.collision),
            c.final_latency_us.0 / 1000
        );
    }
    md
}

/// The learning curve, a row per block of episodes; empty without one.
fn curve_md(curve: &Curves) -> String {
    let mut md = String::new();
    if curve.is_empty() {
        return md;
    }
    let _ = writeln!(md, "\n### Learning curve (static, from an empty table)\n");
    let _ = writeln!(
        md,
        "| episodes | {} |",
        curve.keys().map(|k| format!("{k} success / return")).collect::<Vec<_>>().join(" | ")
    );
    let _ = writeln!(md, "|---|{}", "---|".repeat(curve.len()));
    let n = curve.values().map(Vec::len).max().unwrap_or(0);
    for i in 0..n {
        let x = curve.values().find_map(|v| v.get(i)).map_or(0.0, |p| p.0);
        let vals: Vec<String> = curve
            .values()
            .map(|v| v.get(i).map_or("–".into(), |p| format!("{:.0}% / {:.1}", p.1 * 100.0, p.2)))
            .collect();
        let _ = writeln!(md, "| {x:.0} | {} |", vals.join(" | "));
    }
    md
}

fn calibration_md(
    cal: &BTreeMap<String, Vec<Calibration>>,
    prior: &BTreeMap<String, usize>,
    a: &ExperimentArgs,
) -> String {
    let mut md = String::new();
    if cal.is_empty() {
        return md;
    }
    let _ = writeln!(md, "\n### Calibration on training maps (when the model may overrule the rules)\n");
    if a.calibration_score == ModelScore::Delivered {
        let _ = writeln!(
            md,
            "The model's answers scored as the robot got them (`--calibration-score delivered`): late by \
             their latency, after the rules' provisional answer in anytime situations.\n"
        );
    }
    if a.calibration_rule == crate::calibrate::Rule::LeaveOneMapOut {
        let _ = writeln!(
            md,
            "Each threshold tested on the maps it was not chosen on (`--calibration-rule leave-one-map-out`): \
             \"never (held out g on k)\" where the thresholds chosen without each training map kept k of \
             that map's decisions for the model, gaining g in all, not clearly.\n"
        );
    }
    if !a.calibration_from.is_empty() {
        let folders: Vec<String> = a.calibration_from.iter().map(|d| d.display().to_string()).collect();
        let counts: Vec<String> = prior.iter().map(|(c, n)| format!("{c} {n}")).collect();
        let _ = writeln!(
            md,
            "With the labelled training-map decisions of earlier runs (`--calibration-from {}`): {}.\n",
            folders.join(","),
            counts.join(", ")
        );
    }
    let _ = writeln!(
        md,
        "| cell | situation | labelled | model ≠ rules | of which better | mean gain | threshold | kept | kept gain |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|");
    for (cell, rows) in cal {
        for c in rows {
            let th = c.threshold_words();
            let _ = writeln!(
                md,
                "| {cell} | {} | {} | {} | {} | {:+.2} | {th} | {} | {:+.2} |",
                c.situation, c.decisions, c.overrides, c.overrides_helped, c.mean_gain, c.kept, c.kept_gain
            );
        }
    }
    let _ = writeln!(
        md,
        "\n\"too few labels\": fewer than {} labelled decisions, so the configured `llm.min_margin` \
         stays (without one, the model answers). \"never (late a of b)\": too few labels, but the \
         model missed its deadline in a of the b requests it was asked, in a situation that waits \
         for it (not `llm.anytime`), so the rules answer.",
        crate::calibrate::MIN_KEPT
    );
    md
}

fn plots(a: &ExperimentArgs, cells: &BTreeMap<String, Cell>, curve: &Curves) -> anyhow::Result<()> {
    for (metric, file, get) in [
        ("success", "success.svg", (|c: &Cell| c.success) as fn(&Cell) -> Option<Estimate>),
        ("collision", "collision.svg", |c: &Cell| c.collision),
    ] {
        let groups: Vec<(String, Vec<Bar>)> = a
            .scenarios
            .iter()
            .map(|s| {
                let s = format!("{s:?}").to_lowercase();
                let bars = a
                    .methods
                    .iter()
                    .filter_map(|m| {
                        let e = get(cells.get(&format!("{}/{s}", m.name()))?)?;
                        Some((m.name().to_string(), e.value, e.ci95))
                    })
                    .collect();
                (s, bars)
            })
            .collect();
        plot::grouped_bars(&a.out.join(file), &format!("{metric} rate, 95 % interval"), metric, &groups)?;
    }
    if !curve.is_empty() {
        let series = |k: usize| -> Vec<(String, Vec<(f64, f64)>)> {
            curve
                .iter()
                .map(|(m, v)| (m.clone(), v.iter().map(|p| (p.0, if k == 1 { p.1 } else { p.2 })).collect()))
                .collect()
        };
        plot::curves(
            &a.out.join("learning-curve.svg"),
            "success per block, from an empty table",
            ("episodes", "success"),
            &series(1),
        )?;
        plot::curves(
            &a.out.join("learning-curve-return.svg"),
            "mean return per block",
            ("episodes", "return"),
            &series(2),
        )?;
    }
    Ok(())
}

/// Runs the experiment.
pub fn run(mut a: ExperimentArgs) -> anyhow::Result<()> {
    a.maps = crate::gen_maps::expand(&a.maps)?;
    a.train_maps = crate::gen_maps::expand(&a.train_maps)?;
    a.apply_quick();
    a.check()?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let svc = service_config(a.config.as_deref())?;
    let mut plan = Plan {
        a: a.clone(),
        svc: svc.clone(),
        rows: Vec::new(),
        reports: BTreeMap::new(),
        calibrations: BTreeMap::new(),
        prior_decisions: BTreeMap::new(),
        fill_answers: BTreeMap::new(),
        fill_latency_ms: BTreeMap::new(),
        t0: Instant::now(),
    };
    for scenario in &a.scenarios {
        let trained = if a.methods.iter().any(|m| !m.dqn()) || !a.ablations.is_empty() {
            plan.train_table(*scenario)?
        } else {
            None
        };
        for v in variants(&a, &svc)? {
            plan.run_variant(&v, *scenario, &trained)?;
        }
        for ab in a.ablations.iter().filter(|_| a.ablation_scenarios.contains(scenario)) {
            let v = plan.ablation(*ab, *scenario);
            plan.run_variant(&v, *scenario, &trained)?;
        }
    }
    let curve = plan.learning_curve()?;
    let mut cells: BTreeMap<String, Cell> = BTreeMap::new();
    let keys: Vec<String> = plan.reports.keys().cloned().collect();
    for k in keys {
        let (name, scen) = k.rsplit_once('/').unwrap_or((k.as_str(), ""));
        let rows: Vec<&Row> =
            plan.rows.iter().filter(|r| r.cell == name && format!("{:?}", r.scenario).to_lowercase() == scen).collect();
        let reps: Vec<&SimReport> = plan.reports[&k].iter().collect();
        cells.insert(k.clone(), aggregate(&rows, &reps));
    }
    let cmp = comparisons(&plan);
    let wall_s = plan.t0.elapsed().as_secs_f64();
    write_json(
        &a.out.join("results.json"),
        &serde_json::json!({
            "train_maps": a.train_maps, "measured_maps": a.maps, "seed": a.seed,
            "episodes_per_map": a.episodes, "train_episodes": a.train_episodes, "store_episodes": a.store_episodes,
            "model": svc.llm.model,
            "situations": a.enabled_situations().iter().map(|s| s.name()).collect::<Vec<_>>(),
            "cells": cells, "comparisons": cmp, "learning_curve": curve,
            "calibration": plan.calibrations,
            "store_fill_answers": plan.fill_answers,
            "calibration_from": a.calibration_from, "calibration_score": a.calibration_score, "calibration_rule": a.calibration_rule, "oracle_advisor": a.oracle_advisor, "calibration_prior_decisions": plan.prior_decisions,
            "wall_time_s": wall_s,
            "runs": plan.reports,
        }),
    )?;
    write_jsonl(&a.out.join("episodes.jsonl"), &plan.rows)?;
    std::fs::write(a.out.join("results.csv"), csv(&plan.rows)).context("cannot write results.csv")?;
    plots(&a, &cells, &curve)?;
    let mut md = markdown(&a, &cells, &cmp, &curve, wall_s);
    md.push_str(&fill_md(&plan.fill_answers));
    md.push_str(&calibration_md(&plan.calibrations, &plan.prior_decisions, &a));
    std::fs::write(a.out.join("results.md"), &md).context("cannot write results.md")?;
    println!("{md}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        a: ExperimentArgs,
    }

    fn args(extra: &[&str]) -> ExperimentArgs {
        Cli::try_parse_from([&["experiment"], extra].concat()).unwrap().a
    }

    /// The calibration scores the model's answers as the robot got them
    /// unless told otherwise (docs/experiment.md, *Sixteen seeds, and the
    /// delivered score made the default*); `content` stays selectable.
    #[test]
    fn the_calibration_scores_answers_as_delivered_by_default() {
        assert_eq!(args(&[]).calibration_score, ModelScore::Delivered);
        assert_eq!(args(&["--calibration-score", "content"]).calibration_score, ModelScore::Content);
        assert_eq!(args(&[]).calibration_rule, crate::calibrate::Rule::InSample);
        assert_eq!(
            args(&["--calibration-rule", "leave-one-map-out"]).calibration_rule,
            crate::calibrate::Rule::LeaveOneMapOut
        );
    }

    /// `--horizon-ms` reaches every cell's controller, with the situations
    /// and the other overrides kept; without it the firmware's horizon.
    #[test]
    fn every_cell_measures_advice_over_the_horizon_it_is_given() {
        let default = ControllerConfig::default().advice.horizon_ms;
        assert_eq!(args(&[]).controller().advice.horizon_ms, default);
        let c = args(&["--horizon-ms", "6000", "--high-risk-cooldown-ms", "700"]).controller();
        assert_eq!(c.advice.horizon_ms, 6_000);
        assert_ne!(default, 6_000, "the test must move the horizon");
        assert_eq!(c.decision.cooldown_ms[Situation::HighRiskAvoidance.index()], 700);
    }

    #[test]
    fn earlier_runs_give_the_calibration_their_training_map_decisions_of_the_same_cell_only() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().join("decisions");
        std::fs::create_dir_all(&d).unwrap();
        let line = |id: usize| {
            format!(
                "{{\"trigger_id\":{id},\"situation\":\"deadlock_resolution\",\"sim_us\":0,\"episode\":0,\"applied\":\"llm\",\"overrode_rules\":false}}\n"
            )
        };
        let write = |name: &str, n: usize| std::fs::write(d.join(name), (0..n).map(line).collect::<String>()).unwrap();
        write("q-llm-static-training.jsonl", 3);
        write("q-llm-static-calibration.jsonl", 2);
        write("q-llm-static-barn_31.jsonl", 7); // a measured map: never read
        write("q-llm-dynamic-training.jsonl", 11); // another cell
        write("dqn-llm-static-training.jsonl", 13); // another method
        let folders = vec![dir.path().to_path_buf()];
        assert_eq!(prior_decisions(&folders, "q-llm/static").unwrap().len(), 5);
        assert_eq!(prior_decisions(&folders, "q-llm/dynamic").unwrap().len(), 11);
        assert_eq!(prior_decisions(&folders, "dqn-rules/static").unwrap().len(), 0, "absent files are none");
        std::fs::write(d.join("q-llm-static-calibration.jsonl"), "{\"trigger_id\":\n").unwrap();
        let err = prior_decisions(&folders, "q-llm/static").unwrap_err().to_string();
        assert!(err.contains("q-llm-static-calibration.jsonl:1"), "{err}");

        let from = dir.path().display().to_string();
        assert!(args(&["--calibration-from", &from]).check().is_ok());
        let err = |extra: &[&str]| args(extra).check().unwrap_err().to_string();
        assert!(err(&["--calibration-from", "/nonexistent/run"]).contains("no decisions/ folder"));
        assert!(err(&["--calibration-from", &from, "--out", &from]).contains("counted twice"));
    }

    #[test]
    fn the_store_filling_runs_report_who_answered_and_why_the_model_did_not() {
        let rec = |source: Option<&str>, reason: Option<&str>| {
            let j = serde_json::json!({
                "trigger_id": 1, "situation": "adaptive_speed", "sim_us": 0, "episode": 0,
                "applied": "fallback", "overrode_rules": false,
                "answer_source": source, "fallback_reason": reason,
            });
            serde_json::from_value::<crate::decisions::DecisionRecord>(j).unwrap()
        };
        let decisions = [
            rec(Some("llm"), None),
            rec(Some("llm"), None),
            rec(Some("correction"), None),
            rec(Some("fallback"), Some("deadline")),
            rec(Some("fallback"), Some("deadline")),
            rec(Some("fallback"), Some("margin")),
            rec(None, None),
        ];
        let tally = answer_tally(&decisions);
        let want: BTreeMap<String, usize> = [("model", 3), ("rules (deadline)", 2), ("rules (margin)", 1), ("none", 1)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        assert_eq!(tally, want);
        let md = fill_md(&BTreeMap::from([("q-llm/static".to_string(), tally)]));
        assert!(md.contains("| q-llm/static | 7 | model 3, none 1, rules (deadline) 2, rules (margin) 1 |"), "{md}");
        assert_eq!(fill_md(&BTreeMap::new()), "", "no advised cell, no section");
    }

    #[test]
    fn arguments_that_measure_nothing_or_break_the_split_are_refused_up_front() {
        assert!(args(&[]).check().is_ok());
        let err = |extra: &[&str]| args(extra).check().unwrap_err().to_string();
        assert!(err(&["--episodes", "0"]).contains("--episodes is 0"));
        assert!(err(&["--maps", "a.yaml", "--train-maps", "b.yaml,a.yaml"]).contains("a.yaml is both"));
        assert!(err(&["--critical-mm", "0"]).contains("--critical-mm is 0"));
        let mut empty = args(&[]);
        empty.maps.clear();
        assert!(empty.check().unwrap_err().to_string().contains("--maps is empty"));
    }

    #[test]
    fn the_situations_flag_decides_where_every_cell_may_ask_for_help() {
        let enabled = |a: &ExperimentArgs| a.controller().decision.situation_enabled;
        assert_eq!(enabled(&args(&[])), [true; 7], "all seven by default");
        assert_eq!(args(&[]).controller().decision.critical_mm, 80, "the firmware's threshold by default");
        assert_eq!(args(&["--critical-mm", "120"]).controller().decision.critical_mm, 120);
        let hr_cooldown =
            |a: &ExperimentArgs| a.controller().decision.cooldown_ms[Situation::HighRiskAvoidance.index()];
        assert_eq!(
            hr_cooldown(&args(&[])),
            hybridnav_firmware::config::HIGH_RISK_COOLDOWN_MS,
            "the firmware's by default"
        );
        assert_eq!(hr_cooldown(&args(&["--high-risk-cooldown-ms", "2000"])), 2000);
        let a = args(&["--situations", "high_risk_avoidance,adaptive_speed", "--methods", "q-llm,dqn-llm"]);
        let want = [true, false, false, false, false, false, true];
        assert_eq!(enabled(&a), want);
        let cells = variants(&a, &Config::default()).unwrap();
        assert!(cells.len() >= 2);
        for v in &cells {
            assert_eq!(v.controller.decision.situation_enabled, want, "{}", v.name);
        }
        // The ablation cells, and what training, store filling and the
        // learning curve start from.
        let plan = Plan {
            a: args(&["--situations", "high_risk_avoidance,adaptive_speed"]),
            svc: Config::default(),
            rows: Vec::new(),
            reports: BTreeMap::new(),
            calibrations: BTreeMap::new(),
            prior_decisions: BTreeMap::new(),
            fill_answers: BTreeMap::new(),
            fill_latency_ms: BTreeMap::new(),
            t0: Instant::now(),
        };
        for ab in <Ablation as clap::ValueEnum>::value_variants() {
            let v = plan.ablation(*ab, ScenarioArg::Static);
            assert_eq!(v.controller.decision.situation_enabled, want, "{}", v.name);
        }
        let map = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../maps/barn-dev/barn_1.yaml"));
        let base = plan.base(&map, ScenarioArg::Static, PathBuf::from("unused")).unwrap();
        assert_eq!(base.controller.decision.situation_enabled, want, "base");
        assert_eq!(base.latency_floor_ms, 0, "answers charged what they took by default");
        let floored = Plan { a: args(&["--latency-floor-ms", "20"]), ..plan };
        assert_eq!(floored.base(&map, ScenarioArg::Static, PathBuf::from("unused")).unwrap().latency_floor_ms, 20);
        let repeated = args(&["--situations", "adaptive_speed,high_risk_avoidance,adaptive_speed"]);
        assert_eq!(repeated.enabled_situations(), [Situation::HighRiskAvoidance, Situation::AdaptiveSpeed]);
        let bad = Cli::try_parse_from(["experiment", "--situations", "speed"]).err().unwrap().to_string();
        assert!(bad.contains("unknown situation 'speed'"), "{bad}");
        assert!(Cli::try_parse_from(["experiment", "--situations", ""]).is_err(), "an empty list is refused");
    }

    #[test]
    fn the_report_says_where_advice_was_restricted_and_leaves_out_sections_it_has_nothing_for() {
        let mut row = ended("success", None, None, None);
        row.scenario = ScenarioArg::Static;
        let cells = BTreeMap::from([("q/static".to_string(), aggregate(&[&row], &[]))]);
        let all = markdown(&args(&["--methods", "q"]), &cells, &[], &Curves::new(), 1.0);
        assert!(!all.contains("Advice asked for only in"), "{all}");
        assert!(!all.contains("### Ablations") && !all.contains("### Learning curve"), "{all}");
        assert!(all.contains("| successful navigation | 100% "), "{all}");
        let some =
            markdown(&args(&["--methods", "q", "--situations", "adaptive_speed"]), &cells, &[], &Curves::new(), 1.0);
        assert!(some.contains("Advice asked for only in: adaptive_speed (`--situations`)."), "{some}");
        assert!(!all.contains("--latency-floor-ms"), "{all}");
        let floored =
            markdown(&args(&["--methods", "q", "--latency-floor-ms", "20"]), &cells, &[], &Curves::new(), 1.0);
        assert!(floored.contains("charged at least 20 ms of simulated time (`--latency-floor-ms`)"), "{floored}");
        let curve = Curves::from([("q".to_string(), vec![(10.0, 0.5, 3.25)])]);
        let with_curve = markdown(&args(&["--methods", "q"]), &cells, &[], &curve, 1.0);
        assert!(with_curve.contains("| 10 | 50% / 3.2 |"), "{with_curve}");
    }

    fn ended(outcome: &'static str, hit: Option<&'static str>, seen: Option<u16>, bearing: Option<f64>) -> Row {
        Row {
            cell: "q".into(),
            scenario: ScenarioArg::Dynamic,
            map: "m".into(),
            index: 0,
            episode: EpisodeRecord {
                episode: 0,
                outcome,
                duration_s: 1.0,
                time_to_goal_s: None,
                deadlocks: 0,
                deadlocks_recovered: 0,
                barn_score: 0.0,
                distance_m: 0.0,
                triggers: 0,
                advice: 0,
                fallbacks: 0,
                epsilon: 0.0,
                episode_return: 0.0,
                hit,
                closest_seen_mm: seen,
                hit_bearing_deg: bearing,
            },
        }
    }

    #[test]
    fn collisions_are_counted_by_what_they_hit_and_whether_the_sensors_saw_it_coming() {
        let rows = [
            ended("collision", Some("mover"), Some(40), Some(95.0)), // side, seen
            ended("collision", Some("mover"), Some(300), Some(-10.0)), // front, unseen
            ended("collision", Some("mover"), Some(20), Some(-150.0)), // behind, seen
            ended("collision", Some("obstacle"), Some(80), None),    // at the threshold: seen
            ended("collision", Some("obstacle"), None, None),        // no valid reading: unseen
            ended("success", None, None, None),
            ended("timeout", None, None, None),
        ];
        let h = Hits::of(&rows.iter().collect::<Vec<_>>(), 80);
        assert_eq!(h, Hits { obstacle: 2, mover: 3, mover_side: 2, unseen: 2 });
        assert!((sensor_view_deg() - 42.5).abs() < 1e-9);
    }
}
