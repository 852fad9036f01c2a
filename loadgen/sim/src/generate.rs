//! BARN-style worlds generated from a seed: training worlds in any number,
//! none of them a benchmark world.
//!
//! BARN (Perille et al., 2020) made its 300 worlds with a cellular automaton
//! on a 30 × 30 grid of 0.15 m cells between two side walls, then kept only
//! the worlds with a path from start to goal. This module follows that recipe
//! with its own constants (the BARN generator is not in the repository):
//!
//! 1. every inner cell is occupied with probability `fill`, drawn uniformly
//!    from [[`FILL_MIN`], [`FILL_MAX`]] per world; the two side columns are wall;
//! 2. `smoothing` rounds (1–[`SMOOTHING_MAX`], drawn per world) of the automaton
//!    rule: a cell with ≥ 5 occupied neighbours (of 8; outside the field is free,
//!    the walls occupied) becomes occupied, one with ≤ 1 becomes free, the others
//!    keep their state — so isolated cells vanish and clusters grow, as in BARN;
//! 3. a world is kept only if a 4-connected path of free cells crosses the field
//!    from its bottom row to its top row (a free cell, 0.15 m, is wider than the
//!    robot's 0.13 m body); otherwise the generator draws again, at most
//!    [`MAX_ATTEMPTS`] times.
//!
//! The map has barn-dev's geometry exactly (`loadgen/maps/barn-dev/README.md`):
//! 90 × 240 pixels of 0.05 m, origin (−4.5, 2.0), the field's cells 3 × 3 pixels
//! from pixel row 88 (top first), start (−2.25, 3.0) heading +y, goal
//! (−2.25, 13.0). Over seeds 1000–1199 the inner occupied fraction spans 0.013–0.36
//! (barn-dev's ten: 0.05–0.27), so the generated set covers easier and harder
//! worlds than the development maps.
//!
//! Deterministic: one PCG stream (`oorandom`) per seed, the same draws in the
//! same order.

use crate::geom::{Point, Pose};
use crate::map::{Cell, MapError, OccupancyGrid, StartGoal};
use std::path::{Path, PathBuf};

/// Field cells per side (BARN's 30 × 30 grid, walls included).
pub const FIELD_CELLS: usize = 30;
/// Pixels per field cell (0.15 m at 0.05 m per pixel).
pub const CELL_PX: usize = 3;
/// Map width and height, pixels (barn-dev's).
pub const MAP_PX: (usize, usize) = (90, 240);
/// The field's first pixel row, counted from the top (barn-dev's).
pub const FIELD_TOP_PX: usize = 88;
/// Metres per pixel.
pub const RESOLUTION_M: f64 = 0.05;
/// The map's lower-left corner in the world, metres (barn-dev's origin).
pub const ORIGIN: (f64, f64) = (-4.5, 2.0);
/// Start position, metres (heading [`START_HEADING`]), and goal: barn-dev's.
pub const START: (f64, f64) = (-2.25, 3.0);
/// The goal, metres: 10 m ahead of the start, through the field.
pub const GOAL: (f64, f64) = (-2.25, 13.0);
/// Lowest initial fill probability.
pub const FILL_MIN: f64 = 0.10;
/// Highest initial fill probability.
pub const FILL_MAX: f64 = 0.30;
/// Most smoothing rounds.
pub const SMOOTHING_MAX: u32 = 4;
/// Draws per seed before the generator gives up on finding a passable world.
pub const MAX_ATTEMPTS: u32 = 1000;

/// The start heading, radians: +y, written as barn-dev's `.start_goal` files
/// write it (`1.5708`), so a generated world and its files are the same world.
#[allow(clippy::approx_constant)] // barn-dev's written value, deliberately not π/2
pub const START_HEADING: f64 = 1.5708;

/// PCG stream of the generator (distinct from the movers' and sensors').
const GENERATOR_STREAM: u128 = 0x6261_726e; // "barn"

/// A generated world: its field, the parameters it was drawn with, its grid
/// and its start and goal.
#[derive(Clone, Debug)]
pub struct Generated {
    /// The seed it was generated from.
    pub seed: u64,
    /// Initial fill probability.
    pub fill: f64,
    /// Smoothing rounds.
    pub smoothing: u32,
    /// Draws it took to find a passable field (1 = the first).
    pub attempts: u32,
    /// The field, top row first, `true` = occupied (walls included).
    pub field: Vec<[bool; FIELD_CELLS]>,
    /// The map.
    pub grid: OccupancyGrid,
    /// Start and goal (barn-dev's).
    pub start_goal: StartGoal,
}

/// Generates the world of `seed`.
///
/// # Errors
/// [`MapError::Grid`] if no passable field was drawn in [`MAX_ATTEMPTS`] tries
/// (not seen with these constants: the hardest worlds pass within a few).
pub fn barn_like(seed: u64) -> Result<Generated, MapError> {
    let mut rng = oorandom::Rand64::new_inc(u128::from(seed), GENERATOR_STREAM);
    for attempt in 1..=MAX_ATTEMPTS {
        let fill = FILL_MIN + (FILL_MAX - FILL_MIN) * rng.rand_float();
        let smoothing = 1 + rng.rand_range(0..u64::from(SMOOTHING_MAX)) as u32;
        let mut field: Vec<[bool; FIELD_CELLS]> =
            (0..FIELD_CELLS).map(|_| std::array::from_fn(|c| is_wall(c) || rng.rand_float() < fill)).collect();
        for _ in 0..smoothing {
            field = smooth(&field);
        }
        if crosses(&field) {
            let grid = grid_of(&field)?;
            let start_goal =
                StartGoal { start: Pose::new(START.0, START.1, START_HEADING), goal: Point::new(GOAL.0, GOAL.1) };
            return Ok(Generated { seed, fill, smoothing, attempts: attempt, field, grid, start_goal });
        }
    }
    Err(MapError::Grid(format!("seed {seed}: no passable field in {MAX_ATTEMPTS} draws")))
}

fn is_wall(c: usize) -> bool {
    c == 0 || c == FIELD_CELLS - 1
}

/// One round of the automaton rule (module docs, step 2).
fn smooth(field: &[[bool; FIELD_CELLS]]) -> Vec<[bool; FIELD_CELLS]> {
    let n = field.len() as i64;
    let occupied =
        |r: i64, c: i64| r >= 0 && r < n && c >= 0 && (c as usize) < FIELD_CELLS && field[r as usize][c as usize];
    (0..n)
        .map(|r| {
            std::array::from_fn(|c| {
                if is_wall(c) {
                    return true;
                }
                let c = c as i64;
                let around = (-1..=1)
                    .flat_map(|dr| (-1..=1).map(move |dc| (dr, dc)))
                    .filter(|&(dr, dc)| (dr, dc) != (0, 0) && occupied(r + dr, c + dc))
                    .count();
                match around {
                    5.. => true,
                    0 | 1 => false,
                    _ => field[r as usize][c as usize],
                }
            })
        })
        .collect()
}

/// Whether a 4-connected path of free cells joins the field's bottom row to
/// its top row (outside the field, above and below, is open floor).
pub fn crosses(field: &[[bool; FIELD_CELLS]]) -> bool {
    let Some(last) = field.len().checked_sub(1) else { return true };
    let mut seen = vec![[false; FIELD_CELLS]; field.len()];
    let mut todo: Vec<(usize, usize)> = (0..FIELD_CELLS).filter(|&c| !field[last][c]).map(|c| (last, c)).collect();
    for &(r, c) in &todo {
        seen[r][c] = true;
    }
    while let Some((r, c)) = todo.pop() {
        if r == 0 {
            return true;
        }
        let next = [(r - 1, c), (r + 1, c), (r, c.wrapping_sub(1)), (r, c + 1)];
        for (nr, nc) in next {
            if nr < field.len() && nc < FIELD_CELLS && !field[nr][nc] && !seen[nr][nc] {
                seen[nr][nc] = true;
                todo.push((nr, nc));
            }
        }
    }
    false
}

/// The map's pixels, top row first, `true` = occupied: the walls run the
/// map's whole height, the field sits at [`FIELD_TOP_PX`].
fn pixels(field: &[[bool; FIELD_CELLS]]) -> Vec<bool> {
    let (w, h) = MAP_PX;
    let mut px = vec![false; w * h];
    for row in 0..h {
        let in_field = row.checked_sub(FIELD_TOP_PX).map(|r| r / CELL_PX).filter(|&r| r < field.len());
        for col in 0..w {
            let c = col / CELL_PX;
            px[row * w + col] = is_wall(c) || in_field.is_some_and(|r| field[r][c]);
        }
    }
    px
}

fn grid_of(field: &[[bool; FIELD_CELLS]]) -> Result<OccupancyGrid, MapError> {
    let (w, h) = MAP_PX;
    let px = pixels(field);
    let cells = (0..h)
        .rev()
        .flat_map(|r| (0..w).map(move |c| (r, c)))
        .map(|(r, c)| if px[r * w + c] { Cell::Occupied } else { Cell::Free });
    OccupancyGrid::from_cells(w, h, RESOLUTION_M, Point::new(ORIGIN.0, ORIGIN.1), cells.collect())
}

impl Generated {
    /// The inner cells' occupied fraction (walls excluded): the world's density.
    pub fn density(&self) -> f64 {
        let inner = self.field.iter().map(|row| row[1..FIELD_CELLS - 1].iter().filter(|&&x| x).count()).sum::<usize>();
        inner as f64 / (self.field.len() * (FIELD_CELLS - 2)) as f64
    }

    /// The map as a binary PGM (P5, black = occupied), as barn-dev's files.
    pub fn pgm(&self) -> Vec<u8> {
        let (w, h) = MAP_PX;
        let mut out = format!("P5\n{w} {h}\n255\n").into_bytes();
        out.extend(pixels(&self.field).into_iter().map(|occupied| if occupied { 0u8 } else { 254 }));
        out
    }

    /// Writes `<stem>.yaml`, `<stem>.pgm` and `<stem>.start_goal` into `dir`
    /// (barn-dev's three files) and returns the YAML's path.
    ///
    /// # Errors
    /// [`MapError::Io`] if a file cannot be written.
    pub fn write(&self, dir: &Path, stem: &str) -> Result<PathBuf, MapError> {
        let io = |path: &Path, bytes: &[u8]| std::fs::write(path, bytes).map_err(|e| MapError::Io(e).in_file(path));
        io(&dir.join(format!("{stem}.pgm")), &self.pgm())?;
        let (ox, oy) = ORIGIN;
        let yaml = format!(
            "image: {stem}.pgm\nresolution: {RESOLUTION_M}\norigin: [{ox:.1}, {oy:.1}, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
        );
        let yaml_path = dir.join(format!("{stem}.yaml"));
        io(&yaml_path, yaml.as_bytes())?;
        let (s, g) = (self.start_goal.start, self.start_goal.goal);
        let sg = format!("--start={},{},{} --goal={},{}\n", s.x, s.y, s.theta, g.x, g.y);
        io(&dir.join(format!("{stem}.start_goal")), sg.as_bytes())?;
        Ok(yaml_path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_gives_one_world_and_another_seed_another() {
        let a = barn_like(7).unwrap();
        assert_eq!(a.field, barn_like(7).unwrap().field);
        assert_eq!(a.grid, barn_like(7).unwrap().grid);
        assert_ne!(a.field, barn_like(8).unwrap().field);
    }

    #[test]
    fn every_world_kept_is_crossable_and_the_set_spans_easy_to_hard() {
        let worlds: Vec<Generated> = (0..60).map(|s| barn_like(s).unwrap()).collect();
        assert!(worlds.iter().all(|w| crosses(&w.field)));
        let d: Vec<f64> = worlds.iter().map(Generated::density).collect();
        let (lo, hi) = d.iter().fold((1.0f64, 0.0f64), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        // barn-dev's ten span 0.05–0.27; the generated set must reach beyond both ends.
        assert!(lo < 0.05 && hi > 0.27, "densities {lo:.3}–{hi:.3}");
    }

    #[test]
    fn a_field_cut_by_a_row_of_obstacles_does_not_cross() {
        let mut field = vec![[false; FIELD_CELLS]; FIELD_CELLS];
        for row in field.iter_mut() {
            row[0] = true;
            row[FIELD_CELLS - 1] = true;
        }
        assert!(crosses(&field));
        field[12] = [true; FIELD_CELLS];
        assert!(!crosses(&field));
        // A single gap one cell wide lets the robot through …
        field[12][20] = false;
        assert!(crosses(&field));
        // … a diagonal step does not (two corners touching leave no gap).
        field[12][20] = true;
        field[12][19] = false;
        field[13] = [true; FIELD_CELLS];
        field[13][18] = false;
        assert!(!crosses(&field));
    }

    #[test]
    fn the_written_files_load_back_to_the_same_map_start_and_goal() {
        let dir = tempfile::tempdir().unwrap();
        let w = barn_like(3).unwrap();
        let yaml = w.write(dir.path(), "gen_3").unwrap();
        assert_eq!(OccupancyGrid::load(&yaml).unwrap(), w.grid);
        let sg = StartGoal::load(&dir.path().join("gen_3.start_goal")).unwrap();
        assert_eq!(sg, w.start_goal);
        // The field sits where barn-dev's does: an occupied field cell is occupied
        // in the map at its centre, and the start is on open floor.
        let (r, c) = (0..FIELD_CELLS)
            .flat_map(|r| (1..FIELD_CELLS - 1).map(move |c| (r, c)))
            .find(|&(r, c)| w.field[r][c])
            .unwrap();
        let top = ORIGIN.1 + MAP_PX.1 as f64 * RESOLUTION_M;
        let x = ORIGIN.0 + (c as f64 + 0.5) * 0.15;
        let y = top - (FIELD_TOP_PX as f64 * 0.05 + (r as f64 + 0.5) * 0.15);
        assert!(w.grid.is_occupied(x, y));
        assert!(!w.grid.is_occupied(START.0, START.1));
    }
}
