//! `loadgen train-dqn`: trains the firmware's DQN in the simulator on
//! BARN-style generated worlds and the training maps (static and dynamic
//! worlds alternating) with
//! `hybridnav-dqn`, and writes the firmware blob, the per-episode log and the
//! learning curve (success and mean return per block of episodes).

use crate::experiment::TRAIN_MAPS;
use crate::{plot, start_goal, write_json};
use anyhow::Context;
use clap::Args;
use hybridnav_dqn::{TrainConfig, Trained, train};
use hybridnav_sim::{OccupancyGrid, Scenario, World, WorldConfig};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// Flags of `loadgen train-dqn`.
#[derive(Args, Debug, Clone)]
pub struct TrainDqnArgs {
    /// Training maps (comma-separated YAML paths, or folders of them, e.g.
    /// `loadgen gen-maps`'s); never the measured ones.
    #[arg(long, value_delimiter = ',', default_value = TRAIN_MAPS)]
    maps: Vec<PathBuf>,
    /// BARN-style worlds generated for training (`hybridnav_sim::generate`,
    /// the worlds `loadgen gen-maps` writes), placed before the `--maps`; 0: none.
    #[arg(long, default_value_t = 200)]
    generated: u64,
    /// Seed of the first generated world (world k has seed `generated_seed + k`).
    #[arg(long, default_value_t = 1000)]
    generated_seed: u64,
    /// The blob's name (in its header).
    #[arg(long, default_value = "dqn-trained-v5")]
    name: String,
    /// Training episodes (cycling over maps × {static, dynamic}).
    #[arg(long, default_value_t = 2000)]
    episodes: usize,
    /// Seed.
    #[arg(long, default_value_t = 9)]
    seed: u64,
    /// Network inputs: 9 (distances, goal bearing, last action) or 12 (also
    /// the change of each distance over the last 200 ms).
    /// Anything else is refused.
    #[arg(long, default_value_t = 9)]
    inputs: usize,
    /// Hidden layer widths (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "16,16")]
    hidden: Vec<usize>,
    /// Episode timeout, simulated seconds.
    #[arg(long, default_value_t = 60.0)]
    timeout_s: f64,
    /// Discount per agent step (10 Hz).
    #[arg(long, default_value_t = 0.9)]
    gamma: f32,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Updates between target-network copies.
    #[arg(long, default_value_t = 1000)]
    target_every: usize,
    /// Episodes in which the hand-set reactive network (`reactive-v1`, the
    /// firmware's baseline) acts instead of the learner, ε-greedily; its
    /// greedy choices become demonstrations (DQfD); 0: none. The shipped
    /// blob was trained with 500.
    #[arg(long, default_value_t = 500)]
    teacher_episodes: usize,
    /// ε of the teacher while it acts.
    #[arg(long, default_value_t = 0.1)]
    teacher_epsilon: f32,
    /// Weight of the large-margin loss on the teacher's demonstrations; 0: plain TD on them.
    #[arg(long, default_value_t = 1.0)]
    demo_weight: f32,
    /// Agent steps (100 ms each) the teacher looks ahead on a copy of the
    /// world: where its own action then crashes, it tries the others and
    /// takes the best (a rollout correction); 0: the network as is.
    #[arg(long, default_value_t = 0)]
    teacher_lookahead: usize,
    /// The teacher's side guard, millimetres: a turn toward a side closer
    /// than this, or forward with a side closer than half of it, becomes the
    /// way away (`hybridnav_dqn`'s `guard`); 0: the network as is. The
    /// shipped `dqn-trained-v5` was trained with 500 (v3 with 0).
    #[arg(long, default_value_t = 500)]
    teacher_guard_mm: u16,
    /// After the teacher's episodes, the teacher labels every state the
    /// learner visits (DAgger) and the large-margin loss teaches those too;
    /// on by default (v5), `--dagger false` for v3's recipe.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set, num_args = 0..=1, default_missing_value = "true")]
    dagger: bool,
    /// The learner's initial ε (after the teacher's episodes).
    #[arg(long, default_value_t = 0.3)]
    epsilon_start: f32,
    /// Every N episodes, score the greedy network on the training maps and
    /// keep the best one instead of the last (early stopping; 0: off).
    #[arg(long, default_value_t = 0)]
    select_every: usize,
    /// Greedy episodes per training world (map × scenario) in each selection round.
    #[arg(long, default_value_t = 3)]
    select_episodes: usize,
    /// Where the blob goes.
    #[arg(long, default_value = "out/dqn/dqn-trained.bin")]
    out: PathBuf,
    /// Episodes per point of the learning curve.
    #[arg(long, default_value_t = 50)]
    block: usize,
    /// Show progress.
    #[arg(long)]
    progress: bool,
}

/// Runs the training: builds the worlds and the configuration, trains, and
/// writes the blob, its log and the learning curves.
pub fn run(mut a: TrainDqnArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    a.maps = crate::gen_maps::expand(&a.maps)?;
    let mut worlds = training_worlds(&a)?;
    let cfg = train_config(&a);
    let bar = a.progress.then(|| indicatif::ProgressBar::new(a.episodes as u64));
    let trained = train(&mut worlds, &cfg, |e| {
        if let Some(b) = &bar {
            b.set_message(format!("ε {:.2} {}", e.epsilon, e.outcome));
            b.inc(1);
        }
    })?;
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let wall_s = t0.elapsed().as_secs_f64();
    if let Some(d) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    std::fs::write(&a.out, &trained.blob).with_context(|| format!("cannot write {}", a.out.display()))?;
    let blocks = learning_blocks(&trained, a.block);
    write_log_and_curves(&a, &cfg, &trained, &blocks, wall_s)?;
    print_summary(&a, &trained, &blocks, wall_s);
    Ok(())
}

/// The training worlds: the generated ones first, then the `--maps`, each
/// static and dynamic.
fn training_worlds(a: &TrainDqnArgs) -> anyhow::Result<Vec<World>> {
    let mut grids = Vec::new();
    for seed in a.generated_seed..a.generated_seed + a.generated {
        let g = hybridnav_sim::generate::barn_like(seed)?;
        grids.push((g.grid, g.start_goal.start, g.start_goal.goal));
    }
    for map in &a.maps {
        let grid = OccupancyGrid::load(map).with_context(|| format!("cannot load map {}", map.display()))?;
        let (start, goal) = start_goal(map, None, None)?;
        grids.push((grid, start, goal));
    }
    let mut worlds = Vec::new();
    for (grid, start, goal) in grids {
        let grid = Arc::new(grid);
        for scenario in [Scenario::Static, Scenario::Dynamic] {
            let cfg = WorldConfig { timeout_s: a.timeout_s, ..WorldConfig::default() };
            worlds.push(
                World::with_config(grid.clone(), start, goal, scenario, a.seed, cfg)
                    .map_err(|e| anyhow::anyhow!("{e}"))?,
            );
        }
    }
    Ok(worlds)
}

/// The trainer's configuration from the flags.
fn train_config(a: &TrainDqnArgs) -> TrainConfig {
    TrainConfig {
        episodes: a.episodes,
        seed: a.seed,
        inputs: a.inputs,
        hidden: a.hidden.clone(),
        timeout_s: a.timeout_s,
        gamma: a.gamma,
        lr: a.lr,
        target_every: a.target_every,
        teacher: (a.teacher_episodes > 0).then(|| hybridnav_firmware::dqn::REACTIVE_BLOB.to_vec()),
        teacher_episodes: a.teacher_episodes,
        teacher_epsilon: a.teacher_epsilon,
        demo_weight: a.demo_weight,
        epsilon_start: a.epsilon_start,
        teacher_lookahead: a.teacher_lookahead,
        teacher_guard_mm: a.teacher_guard_mm,
        dagger: a.dagger,
        select_every: a.select_every,
        select_episodes: a.select_episodes,
        name: a.name.clone(),
        ..TrainConfig::default()
    }
}

/// One point of the learning curve per `block` episodes: (episodes so far,
/// success share, mean return).
fn learning_blocks(trained: &Trained, block: usize) -> Vec<(f64, f64, f64)> {
    trained
        .episodes
        .chunks(block.max(1))
        .enumerate()
        .map(|(i, b)| {
            let n = b.len() as f64;
            let s = b.iter().filter(|e| e.outcome == "success").count() as f64 / n;
            let r = b.iter().map(|e| f64::from(e.episode_return)).sum::<f64>() / n;
            (((i + 1) * block.max(1)) as f64, s, r)
        })
        .collect()
}

/// The training log (`<out>.json`) and the two learning curves beside the blob.
fn write_log_and_curves(
    a: &TrainDqnArgs,
    cfg: &TrainConfig,
    trained: &Trained,
    blocks: &[(f64, f64, f64)],
    wall_s: f64,
) -> anyhow::Result<()> {
    let stem = a.out.with_extension("");
    write_json(
        &stem.with_extension("json"),
        &serde_json::json!({
            "config": cfg, "maps": a.maps, "generated": a.generated, "generated_seed": a.generated_seed, "wall_time_s": wall_s, "updates": trained.updates,
            "transitions": trained.transitions, "demonstrations": trained.demonstrations, "labelled": trained.labelled, "blob_bytes": trained.blob.len(),
            "selection": trained.selection, "chosen_after": trained.chosen_after,
            "blocks": blocks, "episodes": trained.episodes,
        }),
    )?;
    let curve =
        |k: usize| vec![("dqn".to_string(), blocks.iter().map(|p| (p.0, if k == 1 { p.1 } else { p.2 })).collect())];
    let name = stem.file_name().and_then(|s| s.to_str()).unwrap_or("dqn").to_string();
    plot::curves(
        &stem.with_file_name(format!("{name}-success.svg")),
        "DQN training: success per block",
        ("episodes", "success"),
        &curve(1),
    )?;
    plot::curves(
        &stem.with_file_name(format!("{name}-return.svg")),
        "DQN training: mean return per block",
        ("episodes", "return"),
        &curve(2),
    )
}

/// The learning curve, the selection rounds and the run's size on stdout.
fn print_summary(a: &TrainDqnArgs, trained: &Trained, blocks: &[(f64, f64, f64)], wall_s: f64) {
    for (x, s, r) in blocks {
        println!("episodes {x:>5.0}: success {:>3.0}%  mean return {r:>7.2}", s * 100.0);
    }
    for r in &trained.selection {
        let mark = if r.episode == trained.chosen_after { "  <- kept" } else { "" };
        println!(
            "selection after {:>5} episodes: {:>3} of {} greedy runs reached the goal, {} collided{mark}",
            r.episode, r.successes, r.runs, r.collisions
        );
    }
    println!(
        "trained {} episodes ({} updates) in {wall_s:.0} s -> {} ({} bytes)",
        a.episodes,
        trained.updates,
        a.out.display(),
        trained.blob.len()
    );
}
