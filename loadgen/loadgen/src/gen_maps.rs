//! `loadgen gen-maps`: BARN-style training worlds from a seed
//! (`hybridnav_sim::generate`), written as barn-dev's three files per world
//! plus an index (`maps.json`: seed, fill, smoothing, density per world), so
//! `train-dqn --maps DIR` and `experiment --train-maps DIR` can use them.

use anyhow::Context;
use clap::Args;
use hybridnav_sim::generate::barn_like;
use std::path::PathBuf;

/// Flags of `loadgen gen-maps`.
#[derive(Args, Debug, Clone)]
pub struct GenMapsArgs {
    /// How many worlds.
    #[arg(long, default_value_t = 200)]
    count: u64,
    /// Seed of the first world (world k has seed `seed + k`).
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Folder the files go into (created).
    #[arg(long, default_value = "out/maps/generated")]
    out: PathBuf,
}

/// Writes the worlds and their index.
pub fn run(a: GenMapsArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let mut index = Vec::new();
    for k in 0..a.count {
        let seed = a.seed + k;
        let world = barn_like(seed)?;
        let stem = format!("gen_{seed}");
        world.write(&a.out, &stem).with_context(|| format!("cannot write {stem} into {}", a.out.display()))?;
        index.push(serde_json::json!({
            "map": format!("{stem}.yaml"), "seed": seed, "fill": world.fill, "smoothing": world.smoothing,
            "density": world.density(), "attempts": world.attempts,
        }));
    }
    crate::write_json(
        &a.out.join("maps.json"),
        &serde_json::json!({ "generator": "hybridnav_sim::generate::barn_like", "maps": index }),
    )?;
    println!("{} worlds (seeds {}–{}) -> {}", a.count, a.seed, a.seed + a.count.saturating_sub(1), a.out.display());
    Ok(())
}

/// Map arguments with folders expanded: a folder stands for the `*.yaml` maps
/// in it, in name order; a file stays as it is.
pub fn expand(maps: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for m in maps {
        if m.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(m)
                .with_context(|| format!("cannot list {}", m.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "yaml"))
                .collect();
            if found.is_empty() {
                anyhow::bail!("{} holds no *.yaml map", m.display());
            }
            found.sort();
            out.extend(found);
        } else {
            out.push(m.clone());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn names(paths: &[PathBuf]) -> Vec<String> {
        paths.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect()
    }

    #[test]
    fn a_folder_of_generated_worlds_expands_to_its_maps_in_order() {
        let dir = tempfile::tempdir().unwrap();
        run(GenMapsArgs { count: 3, seed: 8, out: dir.path().to_path_buf() }).unwrap();
        let file = Path::new("elsewhere/barn_1.yaml").to_path_buf();
        // A file passes through untouched (loading it is the caller's job).
        let got = expand(&[dir.path().to_path_buf(), file]).unwrap();
        assert_eq!(names(&got), ["gen_10.yaml", "gen_8.yaml", "gen_9.yaml", "barn_1.yaml"]);
        for m in &got[..3] {
            hybridnav_sim::OccupancyGrid::load(m).unwrap();
            crate::start_goal(m, None, None).unwrap();
        }
        let index: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("maps.json")).unwrap()).unwrap();
        assert_eq!(index["maps"].as_array().unwrap().len(), 3);
        let empty = tempfile::tempdir().unwrap();
        assert!(expand(&[empty.path().to_path_buf()]).is_err());
    }
}
