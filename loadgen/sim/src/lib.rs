//! # hybridnav-sim — the world the loadgen runs the real firmware against
//!
//! This crate owns the simulated robot's environment, stepped at 100 Hz (10 ms)
//! by the `loadgen` binary around the very `hybridnav-firmware` `Controller`:
//! ROS `map_server` maps, an AlphaBot2-like differential-drive robot, its three
//! time-of-flight sensors with noise and dropouts, moving obstacles for the
//! dynamic scenario, collisions, the episode-end rules, and the experiment's
//! metrics (defined once, here, for the loadgen report). It does not own the
//! controller, the serial link or the report: those are the loadgen's.
//!
//! | module | owns |
//! |---|---|
//! | [`geom`] | points, poses, angle wrapping (world frame: x right, y up, θ CCW) |
//! | [`map`] | map YAML + PGM/PNG → [`map::OccupancyGrid`]; `.start_goal` files |
//! | [`generate`] | BARN-style worlds from a seed (cellular automaton + path check), for training |
//! | [`robot`] | body, wheels (first-order lag), exact arc integration |
//! | [`sensors`] | three ToF cones, Amanatides–Woo ray casting, ray–disc, noise, dropouts |
//! | [`movers`] | the dynamic scenario's moving discs |
//! | [`collision`] | robot disc vs. occupied cells and movers |
//! | [`world`] | [`World`]: sense, step, reset, episode-end rules |
//! | [`metrics`] | outcomes, deadlocks and recovery, BARN score, reference path, confidence intervals |
//!
//! Every constant is documented where it is defined, with its justification;
//! the defaults are gathered in [`world::WorldConfig::default`].
//!
//! ## Determinism
//! Same map, seed and commands → the same numbers bit for bit: all randomness
//! comes from seeded PCG streams (`oorandom`), one per purpose, with a fixed
//! number of draws per event; nothing reads the clock or iterates a hash map.
//! State is `f64` throughout.
//!
//! ## Speed
//! `World::sense` + `World::step` allocate nothing (the `alloc` test counts);
//! the benchmark `cargo bench -p hybridnav-benches --bench sim` measures them. Measured on the 2-core
//! development VM in release: ≈ 2 µs per 10 ms step on a BARN map, the
//! firmware's `Controller::step` included (≈ 5000× real time); the ray casting
//! of `sense` is most of it (≈ 1.1 µs for 15 rays of up to 2 m).
#![deny(missing_docs)]

pub mod collision;
pub mod generate;
pub mod geom;
pub mod map;
pub mod metrics;
pub mod movers;
pub mod robot;
pub mod sensors;
pub mod world;

pub use geom::{Point, Pose};
pub use map::{MapError, OccupancyGrid, StartGoal};
pub use metrics::{EpisodeMetrics, EpisodeTracker, Outcome, Summary};
pub use world::{Scenario, StepResult, World, WorldConfig};
