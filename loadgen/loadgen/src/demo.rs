//! `loadgen demo` — what `make demo` runs.
//!
//! 1. A Q-table: the one shipped in `loadgen/tables/` for the map, or, when
//!    there is none, trained on the spot (`--train-episodes` plain Q-learning
//!    episodes in the dynamic scenario; seconds).
//! 2. The same episodes twice from that table: plain Q-learning, then Q+LLM
//!    with the real service set (real pty, real bus, the default model) — so the
//!    summary compares the two on identical worlds.
//! 3. `out/demo/`: `report.json` (both runs), `trajectories.svg` (Q+LLM) and
//!    `trajectories-q.svg`, `latency.svg` (trigger-to-advice histogram), and
//!    the services' log under `services/`.

use crate::sim::{self, Method, ScenarioArg, SimOptions, SimReport};
use crate::{plot, service_config, start_goal, write_json};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;

/// Flags of `loadgen demo`.
#[derive(Args, Debug, Clone)]
pub struct DemoArgs {
    /// Report folder.
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// Map.
    #[arg(long, default_value = "loadgen/maps/barn-dev/barn_1.yaml")]
    map: PathBuf,
    /// Measured episodes of each method.
    #[arg(long, default_value_t = 5)]
    episodes: usize,
    /// Seed.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Q-table to start from (default: the shipped one for the map, else train).
    #[arg(long)]
    q_table: Option<PathBuf>,
    /// Training episodes when no table is shipped.
    #[arg(long, default_value_t = 800)]
    train_episodes: usize,
    /// Service config (TOML).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run the Q+LLM episodes at wall-clock speed.
    #[arg(long)]
    realtime: bool,
    /// Serve the Q+LLM run live to Foxglove (ws://HOST:PORT, default
    /// 127.0.0.1:8765; best with --realtime).
    #[arg(long, num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    viz: Option<String>,
}

fn f(v: Option<f64>, pct: bool) -> String {
    match v {
        Some(x) if pct => format!("{:.0}%", x * 100.0),
        Some(x) => format!("{x:.1}"),
        None => "-".into(),
    }
}

/// Prints the summary table of one or more runs.
pub fn print_summary(reports: &[&SimReport]) {
    let cols: Vec<String> =
        reports.iter().map(|r| format!("{} ({:?})", r.method.name(), r.scenario).to_lowercase()).collect();
    let mut t = crate::table(std::iter::once(String::new()).chain(cols));
    let mut row = |name: &str, vals: Vec<String>| {
        t.add_row(std::iter::once(name.to_string()).chain(vals));
    };
    row("episodes", reports.iter().map(|r| r.episodes.to_string()).collect());
    row("success", reports.iter().map(|r| f(r.success_rate, true)).collect());
    row("collisions", reports.iter().map(|r| f(r.collision_rate, true)).collect());
    row("timeouts", reports.iter().map(|r| f(r.timeout_rate, true)).collect());
    row(
        "deadlocks (recovered)",
        reports.iter().map(|r| format!("{} ({})", r.deadlocks, r.deadlocks_recovered)).collect(),
    );
    row("time to goal, s", reports.iter().map(|r| f(r.mean_time_to_goal_s, false)).collect());
    row("BARN score", reports.iter().map(|r| r.barn_score.map_or("-".into(), |b| format!("{b:.3}"))).collect());
    row(
        "advice model/fallback/rules",
        reports.iter().map(|r| format!("{} / {} / {}", r.advice_llm, r.advice_fallback, r.advice_rules)).collect(),
    );
    if reports.iter().any(|r| r.advice_oracle > 0) {
        row("answered by the oracle", reports.iter().map(|r| r.advice_oracle.to_string()).collect());
    }
    for (name, path) in [("first answer p50/p99", "trigger_to_advice"), ("final answer p50/p99", "trigger_to_final")] {
        row(
            name,
            reports
                .iter()
                .map(|r| match r.latency_us.get(path) {
                    Some(s) if s.count > 0 => format!("{} / {} ms", s.p50 / 1000, s.p99 / 1000),
                    _ => "-".into(),
                })
                .collect(),
        );
    }
    row(
        "sim speed (x real time)",
        reports.iter().map(|r| format!("{:.0}", r.timing.get("speedup").copied().unwrap_or(0.0))).collect(),
    );
    println!("{t}");
}

/// Runs the demo.
pub fn run(a: DemoArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let (start, goal) = start_goal(&a.map, None, None)?;
    let stem = a.map.file_stem().and_then(|s| s.to_str()).unwrap_or("map").to_string();
    let shipped = PathBuf::from("loadgen/tables").join(format!("{stem}-q.bin"));
    let table = a.out.join("q-table.bin");
    let base = SimOptions {
        scenario: ScenarioArg::Dynamic,
        episodes: a.episodes,
        seed: a.seed,
        progress: true,
        ..SimOptions::new(a.map.clone(), start, goal, service_config(a.config.as_deref())?, a.out.join("services"))
    };
    let source = a.q_table.clone().or_else(|| shipped.exists().then(|| shipped.clone()));
    match source {
        Some(p) => {
            std::fs::copy(&p, &table).with_context(|| format!("cannot copy {}", p.display()))?;
            println!("Q-table: {} (shipped; see loadgen/tables/README.md)", p.display());
        }
        None => {
            println!("Q-table: training {} episodes of plain Q-learning on {} ...", a.train_episodes, a.map.display());
            let t = Instant::now();
            let _ = std::fs::remove_file(&table);
            let o = SimOptions {
                episodes: 0,
                train_episodes: a.train_episodes,
                q_table: Some(table.clone()),
                seed: a.seed + 1000,
                ..base.clone()
            };
            sim::run(&o)?;
            println!("Q-table: trained in {:.1} s -> {}", t.elapsed().as_secs_f64(), table.display());
        }
    }
    // Both runs start from copies of the same table, on the same worlds.
    let q_table = a.out.join("q-table-q.bin");
    let llm_table = a.out.join("q-table-q-llm.bin");
    std::fs::copy(&table, &q_table)?;
    std::fs::copy(&table, &llm_table)?;
    println!("Plain Q-learning, {} episodes among moving obstacles ...", a.episodes);
    let q = sim::run(&SimOptions { q_table: Some(q_table), ..base.clone() })?;
    println!("Q+LLM, {} episodes with the real services and {} ...", a.episodes, base.service_config.llm.model);
    let llm = sim::run(&SimOptions {
        method: Method::QLlm,
        q_table: Some(llm_table),
        realtime: a.realtime,
        record: Some(a.out.join("run.mcap")),
        viz: a.viz.clone(),
        ..base.clone()
    })?;
    let report = serde_json::json!({ "q": q.report, "q-llm": llm.report });
    write_json(&a.out.join("report.json"), &report)?;
    plot::trajectories(
        &a.out.join("trajectories.svg"),
        &llm.grid,
        start,
        goal,
        &llm.traces,
        &format!("Q+LLM on {stem}, dynamic"),
    )?;
    plot::trajectories(
        &a.out.join("trajectories-q.svg"),
        &q.grid,
        start,
        goal,
        &q.traces,
        &format!("Q-learning on {stem}, dynamic"),
    )?;
    let latency_plot = a.out.join("latency.svg");
    if let Some(h) = llm.latencies.hist("trigger_to_advice").filter(|h| !h.is_empty()) {
        plot::latency_histogram(&latency_plot, h, "trigger-to-advice latency (Q+LLM)")?;
    }
    println!();
    print_summary(&[&q.report, &llm.report]);
    println!();
    println!(
        "{} episodes are a demonstration, not a measurement (intervals of ±40 points); the experiment with \
         confidence intervals is docs/experiment.md (`loadgen experiment`).",
        a.episodes
    );
    println!(
        "Report: {}/ (report.json, trajectories.svg, trajectories-q.svg, latency.svg, services/services.log; \
         run.mcap: the Q+LLM run's serial traffic, for `loadgen replay` or Foxglove, docs/captures.md)",
        a.out.display()
    );
    println!("Demo took {:.0} s.", t0.elapsed().as_secs_f64());
    Ok(())
}
