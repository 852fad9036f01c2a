//! # loadgen — the robot when there is none
//!
//! * `loadgen sim`: a simulated AlphaBot2-like robot on a ROS map, with the real
//!   firmware crate as its virtual MCU and — for the `-llm` methods — the real
//!   service set behind a pseudo-terminal; reports the experiment's metrics
//!   (`--report-json`), plots (`--plot`), records captures (`--record`).
//! * `loadgen replay`: a capture through the real services with latency
//!   budgets; exits non-zero on a broken budget, a lost frame or an unanswered
//!   trigger.
//! * `loadgen soak`: the committed captures through the real services in a
//!   loop for a stated time; memory, descriptors, store size, drops, restarts
//!   and latency over time (`make soak`).
//! * `loadgen bench-llm`: the model's answer time per situation through the
//!   real services, the store filled (`make bench-llm`).
//! * `loadgen oracle`: agreement and regret per situation from decision files.
//! * `loadgen demo`: what `make demo` runs (see the README).
//! * `loadgen experiment`: the paper's Table 3 in the simulator (docs/experiment.md).
//! * `loadgen train-dqn`: trains the firmware's DQN (docs/experiment.md); `loadgen
//!   gen-maps`: BARN-style training worlds for it.

mod bench_llm;
mod calibrate;
mod corrupt;
mod decisions;
mod demo;
mod experiment;
mod gen_maps;
mod latency;
mod link;
mod oracle;
mod plot;
mod replay;
mod sim;
mod soak;
mod train_dqn;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand};
use hybridnav_config::Config;
use hybridnav_sim::{Point, Pose, StartGoal};
use std::path::{Path, PathBuf};

/// Command line.
#[derive(Parser, Debug)]
#[command(version, about = "hybridnav loadgen: simulator, capture replay, latency budgets, demo")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the simulated robot with the real firmware in the loop.
    Sim(SimArgs),
    /// Replay a capture through the real services and check latency budgets.
    Replay(ReplayArgs),
    /// The demo: a trained Q-table, Q+LLM among moving obstacles, a report.
    Demo(demo::DemoArgs),
    /// The paper's experiment: four methods, two scenarios, several maps, with CIs.
    Experiment(experiment::ExperimentArgs),
    /// Train the firmware's DQN in the simulator and write its blob.
    TrainDqn(train_dqn::TrainDqnArgs),
    /// Generate BARN-style training worlds (cellular automaton + path check).
    GenMaps(gen_maps::GenMapsArgs),
    /// Summarise oracle-labelled decisions (`sim --oracle --decisions` files):
    /// agreement and regret per situation, and the margin calibration they give.
    Oracle(OracleArgs),
    /// The model's answer time through the real services, per situation, with
    /// the store filled (`make bench-llm`; out/bench-llm.json).
    BenchLlm(bench_llm::BenchLlmArgs),
    /// Soak: the committed captures through the real services in a loop for a
    /// stated time; memory, descriptors, store size, drops and latency over time.
    Soak(soak::SoakArgs),
}

#[derive(Args, Debug, Clone)]
struct OracleArgs {
    /// Decision files (JSON lines).
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Also print the margin calibration these decisions give.
    #[arg(long)]
    calibrate: bool,
    /// How that calibration scores the model's answers (`content`, or
    /// `delivered`: as the robot got them).
    #[arg(long, value_enum, default_value_t = decisions::ModelScore::Content)]
    calibration_score: decisions::ModelScore,
    /// What a threshold must also gain on (`in-sample`, or
    /// `leave-one-map-out`: each training map under the threshold chosen on
    /// the others).
    #[arg(long, value_enum, default_value_t = calibrate::Rule::InSample)]
    calibration_rule: calibrate::Rule,
    /// Also the overrides answer by answer (`calibrate::by_answer`): the
    /// kinds of override (rules' answer, model's answer) that gain in sample
    /// or on the maps they were not chosen on, with a count of all kinds.
    #[arg(long)]
    by_answer: bool,
}

fn cmd_oracle(a: OracleArgs) -> anyhow::Result<()> {
    let mut records = Vec::new();
    for f in &a.files {
        records.extend(decisions::read_jsonl(f)?);
    }
    println!(
        "{} decisions, {} oracle-labelled\n",
        records.len(),
        records.iter().filter(|r| r.oracle.is_some()).count()
    );
    print!("{}", oracle::table(&records));
    if a.calibrate {
        println!(
            "\n| situation | labelled | model ≠ rules | of which better | mean gain | threshold | kept |\n|---|---|---|---|---|---|---|"
        );
        let anytime = hybridnav_config::LlmConfig::default().anytime;
        for c in calibrate::calibrate_by(
            &records,
            calibrate::MIN_KEPT,
            &[],
            &anytime,
            a.calibration_score,
            a.calibration_rule,
        ) {
            let th = c.threshold_words();
            println!(
                "| {} | {} | {} | {} | {:+.2} | {th} | {} |",
                c.situation, c.decisions, c.overrides, c.overrides_helped, c.mean_gain, c.kept
            );
        }
    }
    if a.by_answer {
        print!("{}", answer_pairs_md(&calibrate::by_answer(&records, calibrate::MIN_KEPT, a.calibration_score)));
    }
    Ok(())
}

/// The kinds of override that gain in sample or held out, and a count of all.
fn answer_pairs_md(pairs: &[calibrate::AnswerPair]) -> String {
    use std::fmt::Write as _;
    let mut md = String::from(
        "\n| situation | rules | model | labelled | mean gain | in sample | held out: kept · gain · clearly |\n|---|---|---|---|---|---|---|\n",
    );
    for p in pairs.iter().filter(|p| p.in_sample || p.held_out.gains) {
        let h = p.held_out;
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {:+.2} | {} | {} · {:+.1} · {} |",
            p.situation,
            p.rules,
            p.model,
            p.decisions,
            p.mean_gain,
            if p.in_sample { "gains" } else { "no" },
            h.kept,
            h.gain,
            if h.gains { "yes" } else { "no" }
        );
    }
    let _ = writeln!(
        md,
        "\n{} kinds of override with at least {} labelled decisions; {} gain in sample, {} held out \
         ({} decisions, {:+.1} in all).",
        pairs.len(),
        calibrate::MIN_KEPT,
        pairs.iter().filter(|p| p.in_sample).count(),
        pairs.iter().filter(|p| p.held_out.gains).count(),
        pairs.iter().filter(|p| p.held_out.gains).map(|p| p.held_out.kept).sum::<usize>(),
        pairs.iter().filter(|p| p.held_out.gains).map(|p| p.held_out.gain).sum::<f32>()
    );
    md
}

/// Parses `X,Y,THETA`.
fn parse_pose(s: &str) -> Result<Pose, String> {
    let v: Vec<f64> =
        s.split(',').map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}"))).collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y, t] if v.iter().all(|a| a.is_finite()) => Ok(Pose::new(*x, *y, *t)),
        _ => Err(format!("{s:?} is not X,Y,THETA")),
    }
}

/// Parses `X,Y`.
fn parse_point(s: &str) -> Result<Point, String> {
    let v: Vec<f64> =
        s.split(',').map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}"))).collect::<Result<_, _>>()?;
    match v.as_slice() {
        [x, y] if v.iter().all(|a| a.is_finite()) => Ok(Point::new(*x, *y)),
        _ => Err(format!("{s:?} is not X,Y")),
    }
}

#[derive(Args, Debug, Clone)]
struct SimArgs {
    /// ROS map_server map (YAML + PGM/PNG).
    #[arg(long)]
    map: PathBuf,
    /// Start pose X,Y,THETA (m, m, rad); default: the map's .start_goal file.
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
    start: Option<Pose>,
    /// Goal X,Y (m); default: the map's .start_goal file.
    #[arg(long, value_parser = parse_point, allow_hyphen_values = true)]
    goal: Option<Point>,
    /// static or dynamic (moving obstacles).
    #[arg(long, value_enum, default_value_t = sim::ScenarioArg::Static)]
    scenario: sim::ScenarioArg,
    /// q, q-llm, dqn or dqn-llm.
    #[arg(long, value_enum, default_value_t = sim::Method::Q)]
    method: sim::Method,
    /// Measured episodes.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Training episodes before the measured ones (local policy only unless --train-llm).
    #[arg(long, default_value_t = 0)]
    train_episodes: usize,
    /// Seed of the world, the sensors, the movers and exploration.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Run at wall-clock speed (demos, soak).
    #[arg(long)]
    realtime: bool,
    /// Charge every answer at least this much simulated time, ms (not with
    /// --realtime). Default 0: what each answer took.
    #[arg(long, default_value_t = 0)]
    latency_floor_ms: u64,
    /// Serial device whose other end runs the services; default: start them on a pty.
    #[arg(long)]
    port: Option<String>,
    /// Record the serial traffic to this MCAP capture.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Also run the live view while the services run (LLM and rules
    /// methods): Foxglove connects to ws://HOST:PORT (default 127.0.0.1:8765).
    #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    viz: Option<String>,
    /// Write the JSON report here.
    #[arg(long)]
    report_json: Option<PathBuf>,
    /// Draw the map, trajectories, movers and triggers here (.svg or .png).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Q-table in the firmware's flash format: loaded if it exists, saved at the end.
    #[arg(long)]
    q_table: Option<PathBuf>,
    /// DQN weight blob (default: the one the firmware ships).
    #[arg(long)]
    dqn_blob: Option<PathBuf>,
    /// Service config (TOML) for the services loadgen starts, or of those behind --port.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where the services' config, RAG store and log go (default: a temporary directory).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Inject this many random garbage bytes per simulated second into the link.
    #[arg(long, default_value_t = 0.0)]
    inject_garbage: f64,
    /// Episode timeout, simulated seconds.
    #[arg(long, default_value_t = 100.0)]
    timeout_s: f64,
    /// Ask the LLM during training episodes too.
    #[arg(long)]
    train_llm: bool,
    /// Show a progress bar.
    #[arg(long)]
    progress: bool,
    /// Label every trigger with counterfactual rollouts of every candidate answer
    /// (the advice oracle; docs/experiment.md). Needs an -llm method.
    #[arg(long)]
    oracle: bool,
    /// Oracle: when a candidate reaches the controller after its trigger, ms.
    #[arg(long, default_value_t = 10)]
    oracle_delay_ms: u64,
    /// Oracle: candidates within this much horizon return of the best are acceptable.
    #[arg(long, default_value_t = 0.1)]
    oracle_tolerance: f32,
    /// Answer every trigger with the oracle's best candidate at the next step
    /// instead of the services' answer (the ceiling of advice; docs/experiment.md,
    /// *The oracle as the advisor*). Needs an advised method.
    #[arg(long)]
    oracle_advisor: bool,
    /// How long after an advice the controller measures its outcome (the
    /// Horizon frame, and the oracle's rollouts), ms. Default: the firmware's
    /// (3 000).
    #[arg(long)]
    horizon_ms: Option<u16>,
    /// Write one JSON line per trigger here: situation, the rules' / model's /
    /// driven answers, horizon label and, with --oracle, every candidate's score.
    #[arg(long)]
    decisions: Option<PathBuf>,
}

#[derive(Args, Debug, Clone)]
struct ReplayArgs {
    /// The capture (MCAP) to replay.
    file: PathBuf,
    /// Serial device whose other end runs the services; default: start them on a pty.
    #[arg(long)]
    port: Option<String>,
    /// Time scale: 1 replays as recorded, 10 ten times faster.
    #[arg(long, conflicts_with = "max")]
    speed: Option<f64>,
    /// As fast as the port takes the bytes.
    #[arg(long)]
    max: bool,
    /// A budget NAME=DURATION@QUANTILE (repeatable); default controller_step=2ms@p100 trigger_to_advice=1s@p99.
    #[arg(long = "budget")]
    budgets: Vec<String>,
    /// Write the JSON report here.
    #[arg(long)]
    report_json: Option<PathBuf>,
    /// Service config (TOML) for the services loadgen starts, or of those behind --port.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where the services' config, RAG store and log go (default: a temporary directory).
    #[arg(long)]
    work_dir: Option<PathBuf>,
    /// Damage the wire: KIND=RATE[,...], kinds garbage, overlong, bitflip, empty,
    /// duplicate, or all; RATE per frame in [0, 1].
    #[arg(long)]
    corrupt: Option<String>,
    /// Seed of the damage.
    #[arg(long, default_value_t = 1)]
    corrupt_seed: u64,
    /// How long the services loadgen starts may take to load and warm the
    /// model (e.g. `20min` under emulation); default 120s.
    #[arg(long, value_parser = humantime::parse_duration)]
    ready_timeout: Option<std::time::Duration>,
}

/// The service config: the given file, or the defaults. A relative model path
/// that does not exist from the working directory is looked up in the checkout
/// the running binary was built in (`<checkout>/target/debug/loadgen`), never
/// in a path compiled into the binary: an installed loadgen uses the path as
/// configured.
pub(crate) fn service_config(path: Option<&Path>) -> anyhow::Result<Config> {
    let mut c = Config::load_or_default(path).context("service config")?;
    let model = PathBuf::from(&c.llm.model);
    if model.is_relative() && !model.exists() {
        let checkout = std::env::current_exe().ok().and_then(|e| Some(e.parent()?.parent()?.parent()?.to_path_buf()));
        if let Some(candidate) = checkout.map(|d| d.join(&model)).filter(|p| p.is_file()) {
            c.llm.model = candidate.canonicalize().unwrap_or(candidate).display().to_string();
        }
    }
    Ok(c)
}

/// A work directory: the given one, or a fresh temporary one kept for the run.
pub(crate) fn work_dir(given: Option<PathBuf>) -> anyhow::Result<(PathBuf, Option<tempfile::TempDir>)> {
    match given {
        Some(d) => Ok((d, None)),
        None => {
            let t = tempfile::Builder::new().prefix("loadgen-").tempdir()?;
            Ok((t.path().to_path_buf(), Some(t)))
        }
    }
}

/// Start and goal: the flags, or the map's `.start_goal` file.
pub(crate) fn start_goal(map: &Path, start: Option<Pose>, goal: Option<Point>) -> anyhow::Result<(Pose, Point)> {
    if let (Some(s), Some(g)) = (start, goal) {
        return Ok((s, g));
    }
    let sg_path = map.with_extension("start_goal");
    let sg = StartGoal::load(&sg_path)
        .with_context(|| format!("--start/--goal not given and {} unreadable", sg_path.display()))?;
    Ok((start.unwrap_or(sg.start), goal.unwrap_or(sg.goal)))
}

fn write_json(path: &Path, v: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let text = serde_json::to_string_pretty(v)?;
    std::fs::write(path, text + "\n").with_context(|| format!("cannot write {}", path.display()))
}

/// Writes one JSON object per line.
pub(crate) fn write_jsonl<T: serde::Serialize>(path: &Path, rows: &[T]) -> anyhow::Result<()> {
    use std::io::Write;
    if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let f = std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    let mut w = std::io::BufWriter::new(f);
    for r in rows {
        serde_json::to_writer(&mut w, r)?;
        w.write_all(b"\n")?;
    }
    w.flush().with_context(|| format!("cannot write {}", path.display()))
}

fn cmd_sim(a: SimArgs) -> anyhow::Result<()> {
    let (start, goal) = start_goal(&a.map, a.start, a.goal)?;
    let (dir, _keep) = work_dir(a.work_dir.clone())?;
    let o = sim::SimOptions {
        map: a.map.clone(),
        start,
        goal,
        scenario: a.scenario,
        method: a.method,
        episodes: a.episodes,
        train_episodes: a.train_episodes,
        seed: a.seed,
        realtime: a.realtime,
        latency_floor_ms: a.latency_floor_ms,
        port: a.port.clone(),
        record: a.record.clone(),
        viz: a.viz.clone(),
        q_table: a.q_table.clone(),
        dqn_blob: a.dqn_blob.clone(),
        service_config: service_config(a.config.as_deref())?,
        work_dir: dir,
        inject_garbage: a.inject_garbage,
        timeout_s: a.timeout_s,
        train_llm: a.train_llm,
        progress: a.progress,
        trace_every: 10,
        oracle: a
            .oracle
            .then_some(oracle::OracleOptions { delay_ms: a.oracle_delay_ms, tolerance: a.oracle_tolerance }),
        oracle_advisor: a.oracle_advisor,
        oracle_situations: Vec::new(),
        controller: sim::controller_with_horizon(a.horizon_ms),
    };
    if (a.oracle || a.decisions.is_some()) && !a.method.llm() {
        bail!("--oracle and --decisions follow triggers, which only the -llm methods send");
    }
    let run = sim::run(&o)?;
    if let Some(p) = &a.report_json {
        write_json(p, &run.report)?;
    }
    if let Some(p) = &a.decisions {
        write_jsonl(p, &run.decisions)?;
    }
    if let Some(p) = &a.plot {
        let title = format!("{} · {} · {} episodes", a.method.name(), a.map.display(), a.episodes);
        plot::trajectories(p, &run.grid, start, goal, &run.traces, &title)?;
    }
    demo::print_summary(&[&run.report]);
    Ok(())
}

fn cmd_replay(a: ReplayArgs) -> anyhow::Result<bool> {
    let budgets = if a.budgets.is_empty() {
        latency::default_budgets()
    } else {
        a.budgets.iter().map(|b| latency::parse_budget(b)).collect::<anyhow::Result<_>>()?
    };
    let speed = match (a.max, a.speed) {
        (true, _) => None,
        (false, Some(s)) if s > 0.0 && s.is_finite() => Some(s),
        (false, Some(s)) => bail!("--speed {s} must be a positive number"),
        (false, None) => Some(1.0),
    };
    let (dir, _keep) = work_dir(a.work_dir.clone())?;
    let o = replay::ReplayOptions {
        file: a.file.clone(),
        port: a.port.clone(),
        speed,
        budgets,
        service_config: service_config(a.config.as_deref())?,
        work_dir: dir,
        corrupt: a.corrupt.as_deref().map(|c| corrupt::Corruption::parse(c, a.corrupt_seed)).transpose()?,
        default_budgets: a.budgets.is_empty(),
        ready_timeout: a.ready_timeout.unwrap_or(replay::READY_TIMEOUT),
    };
    let r = replay::run(&o)?;
    if let Some(p) = &a.report_json {
        write_json(p, &r)?;
    }
    println!(
        "replay {}: frames sent {} ingested {} | decode errors {} | triggers {} advice {} (llm {}, fallback {}) unanswered {}",
        a.file.display(),
        r.frames_sent,
        r.frames_ingested,
        r.decode_errors,
        r.triggers_sent,
        r.advice_received,
        r.advice_llm,
        r.advice_fallback,
        r.unanswered_triggers
    );
    for (k, s) in &r.latency_us {
        println!("  {k:<18} n={:<6} p50={:>8} p99={:>8} max={:>8} us", s.count, s.p50, s.p99, s.max);
    }
    for b in &r.budgets {
        println!(
            "  budget {}={}us@{}: observed {} us over {} samples: {}",
            b.name, b.limit_us, b.quantile, b.observed_us, b.samples, b.status
        );
    }
    if !r.corrupted.is_empty() {
        println!(
            "  corrupted {:?}: serial-ingress counted {} bad frames (at least {} expected); services restarted {}",
            r.corrupted, r.decode_errors, r.expected_bad_frames, r.service_restarts
        );
    }
    println!("ok={}", r.ok);
    Ok(r.ok)
}

/// A summary table as loadgen prints them: Markdown pipes (pasteable into
/// docs), the first column left-aligned, the others right-aligned.
pub fn table<S: Into<comfy_table::Cell>>(header: impl IntoIterator<Item = S>) -> comfy_table::Table {
    let mut t = comfy_table::Table::new();
    t.load_preset(comfy_table::presets::ASCII_MARKDOWN).set_header(header);
    for c in t.column_iter_mut().skip(1) {
        c.set_cell_alignment(comfy_table::CellAlignment::Right);
    }
    t
}

fn cmd_soak(a: soak::SoakArgs) -> anyhow::Result<bool> {
    let r = soak::run(&a)?;
    let json = a.out.join("soak.json");
    write_json(&json, &r)?;
    println!("soak: {:.0} s over {} captures, {} samples", r.seconds, r.captures.len(), r.samples.len());
    let mut t = table(["t_s", "loops", "frames", "triggers", "p50_ms", "p99_ms", "store_kb", "restarts"]);
    for s in &r.samples {
        let l = &s.trigger_to_advice;
        t.add_row([
            format!("{:.0}", s.t_s),
            s.loops.to_string(),
            s.frames_sent.to_string(),
            s.triggers.to_string(),
            format!("{:.1}", l.p50 as f64 / 1000.0),
            format!("{:.1}", l.p99 as f64 / 1000.0),
            (s.store_bytes / 1024).to_string(),
            s.restarts.to_string(),
        ]);
    }
    println!("{t}");
    if let (Some(first), Some(last)) = (r.samples.first(), r.samples.last()) {
        let mut t = table([
            "process",
            "rss_start_kb",
            "rss_end_kb",
            "fds0",
            "fds1",
            "drops",
            "peak_half1_kb",
            "peak_half2_kb",
            "bounded",
        ]);
        for (name, e) in &last.processes {
            let s = first.processes.get(name);
            let fd = |x: Option<u64>| x.map_or("?".into(), |v| v.to_string());
            let g = r.growth.get(name);
            t.add_row([
                name.clone(),
                s.map_or(0, |s| s.rss_kb).to_string(),
                e.rss_kb.to_string(),
                fd(s.and_then(|s| s.fds)),
                fd(e.fds),
                e.drops.to_string(),
                g.map_or("n/a".into(), |g| g.rss_kb.0.to_string()),
                g.map_or("n/a".into(), |g| g.rss_kb.1.to_string()),
                g.map_or("n/a (< 3 samples)".into(), |g| g.bounded.to_string()),
            ]);
        }
        println!("{t}");
    }
    let t = &r.trigger_to_advice;
    println!(
        "trigger_to_advice n={} p50={} p99={} max={} us | frames lost {} | report {}",
        t.count,
        t.p50,
        t.p99,
        t.max,
        r.frames_lost,
        json.display()
    );
    println!("ok={}", r.ok);
    Ok(r.ok)
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Sim(a) => cmd_sim(a),
        Command::Replay(a) => {
            if cmd_replay(a)? {
                Ok(())
            } else {
                std::process::exit(1)
            }
        }
        Command::Demo(a) => demo::run(a),
        Command::Experiment(a) => experiment::run(a),
        Command::TrainDqn(a) => train_dqn::run(a),
        Command::GenMaps(a) => gen_maps::run(a),
        Command::Oracle(a) => cmd_oracle(a),
        Command::BenchLlm(a) => {
            let rows = bench_llm::run(&a)?;
            println!("bench-llm: {} rows in {}", rows.len(), a.out.display());
            Ok(())
        }
        Command::Soak(a) => {
            if cmd_soak(a)? {
                Ok(())
            } else {
                std::process::exit(1)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sim_args(extra: &[&str]) -> SimArgs {
        match Cli::try_parse_from([&["loadgen", "sim", "--map", "m.yaml"], extra].concat()) {
            Ok(Cli { command: Command::Sim(a), .. }) => a,
            other => panic!("not a sim command: {other:?}"),
        }
    }

    #[test]
    fn the_sim_measures_advice_over_the_horizon_it_is_given_and_else_the_firmwares() {
        let default = hybridnav_firmware::ControllerConfig::default().advice.horizon_ms;
        assert_eq!(sim::controller_with_horizon(sim_args(&[]).horizon_ms).advice.horizon_ms, default);
        let c = sim::controller_with_horizon(sim_args(&["--horizon-ms", "12000"]).horizon_ms);
        assert_eq!(c.advice.horizon_ms, 12_000);
        assert_ne!(default, 12_000, "the test must move the horizon");
    }
}
