//! ROS `map_server` maps: the YAML description, its PGM or PNG image, the
//! occupancy grid built from them, and BARN's `.start_goal` files.
//!
//! ## The format, as honoured here
//!
//! A map is a YAML file with the keys `image` (path, relative to the YAML's
//! folder unless absolute), `resolution` (metres per pixel), `origin`
//! (`[x, y, yaw]`, the pose of the **lower-left** pixel's lower-left corner in the
//! world), `negate` (0/1 or false/true), `occupied_thresh`, `free_thresh` and the
//! optional `mode` (`trinary`, the default, `scale` or `raw`). Any other key is an
//! error (a misspelt optional key such as `Mode` would otherwise be silently
//! ignored); every required key must be present, as in ROS 1's `map_server`.
//!
//! Image row 0 is the **top** of the map: pixel (column c, row r) of an image
//! H pixels high is grid cell (i = c, j = H − 1 − r), covering
//! x ∈ [ox + i·res, ox + (i+1)·res), y ∈ [oy + j·res, oy + (j+1)·res).
//!
//! A pixel's gray value v (0–255; the mean of R, G, B for colour images, alpha
//! ignored except in `scale` mode) gives the occupancy probability
//! p = (255 − v)/255, or p = v/255 when `negate` is set. Then:
//! - p > `occupied_thresh` → [`Cell::Occupied`];
//! - p < `free_thresh` → [`Cell::Free`];
//! - otherwise → [`Cell::Unknown`] (in `scale` mode ROS would keep such a cell as a
//!   graded probability; the simulator's world is binary, so it is "not occupied"
//!   all the same). In `scale` mode a pixel with alpha < 255 is also Unknown.
//! - `raw` mode: the (negated if asked) value itself is the occupancy in percent;
//!   values above 100 are Unknown, the others are classified as above with
//!   p = value/100.
//!
//! **Unknown cells are free space in the simulator** (`is_occupied` is false):
//! the brief is "occupied if p > occupied_thresh", and the BARN maps have none.
//! **Outside the map is occupied**: beams stop at the map's edge and the robot
//! collides with it, so a map is a closed arena.
//!
//! A non-zero `origin` yaw is refused with [`MapError::Invalid`]: rotation is not
//! implemented (no map the project uses needs it).
//!
//! ## Choices of parsers
//!
//! - YAML through `serde_yaml_ng` (a maintained fork of `serde_yaml`): map files
//!   in the wild use comments, quoted strings, flow and block sequences and
//!   integer-valued floats; a full YAML parser gets all of them right where a
//!   hand-rolled subset parser would misread some.
//! - PNG through the `png` crate (pure Rust, the decoder the `image` crate itself
//!   uses), expanded to 8-bit gray/RGB(A). PGM (P5 binary and P2 ASCII, maxval up
//!   to 65535) through the small reader in this module: the format is four
//!   header fields and a raster, and the `image` crate would add a dozen
//!   transitive crates for it.

use crate::geom::{Point, Pose};
use serde::Deserialize;
use std::io::Cursor;
use std::path::{Path, PathBuf};

/// The largest image accepted, in pixels (64 Mi, e.g. 8192 × 8192): a 0.05 m map
/// of 400 m × 400 m. Anything larger is taken as a corrupt header rather than
/// allocated.
pub const MAX_PIXELS: usize = 64 * 1024 * 1024;

/// Why a map (or its image, or a start/goal file) could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// An error while loading a file, with the file's path.
    #[error("{path}: {error}")]
    InFile {
        /// The file.
        path: PathBuf,
        /// What went wrong in it.
        error: Box<MapError>,
    },
    /// The file could not be read.
    #[error("cannot read: {0}")]
    Io(#[from] std::io::Error),
    /// The YAML does not parse or lacks a key or has an unknown one.
    #[error("map YAML: {0}")]
    Yaml(#[from] serde_yaml_ng::Error),
    /// A key has a value the simulator cannot use.
    #[error("map YAML key `{key}`: {reason}")]
    Invalid {
        /// The key.
        key: &'static str,
        /// What is wrong with its value.
        reason: String,
    },
    /// The PGM image is malformed.
    #[error("PGM image: {0}")]
    Pgm(String),
    /// The PNG image is malformed.
    #[error("PNG image: {0}")]
    Png(#[from] png::DecodingError),
    /// The image is neither PGM nor PNG, or has an unusable shape.
    #[error("image: {0}")]
    Image(String),
    /// A grid was built from inconsistent parts (see [`OccupancyGrid::from_cells`]).
    #[error("grid: {0}")]
    Grid(String),
    /// A `.start_goal` line is malformed.
    #[error("start/goal: {0}")]
    StartGoal(String),
}

impl MapError {
    pub(crate) fn in_file(self, path: &Path) -> MapError {
        MapError::InFile { path: path.to_path_buf(), error: Box::new(self) }
    }
}

/// How pixel values map to occupancy (the YAML's `mode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum MapMode {
    /// Occupied / free / unknown by the two thresholds (the default).
    #[default]
    Trinary,
    /// As trinary for the simulator's binary world, but a transparent pixel is unknown.
    Scale,
    /// The pixel value is the occupancy in percent (above 100: unknown).
    Raw,
}

/// The parsed and validated YAML of a map.
#[derive(Clone, Debug, PartialEq)]
pub struct MapMeta {
    /// The image, as written in the YAML (relative to the YAML's folder unless absolute).
    pub image: PathBuf,
    /// Metres per pixel, > 0.
    pub resolution: f64,
    /// World position of the lower-left corner of the lower-left pixel (the yaw,
    /// which must be 0, is not kept).
    pub origin: Point,
    /// Whether white means occupied.
    pub negate: bool,
    /// Occupancy probability above which a cell is occupied, in [0, 1].
    pub occupied_thresh: f64,
    /// Occupancy probability below which a cell is free, in [0, `occupied_thresh`].
    pub free_thresh: f64,
    /// Pixel interpretation.
    pub mode: MapMode,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMeta {
    image: String,
    resolution: f64,
    origin: Vec<f64>,
    negate: serde_yaml_ng::Value,
    occupied_thresh: f64,
    free_thresh: f64,
    #[serde(default)]
    mode: Option<String>,
}

fn invalid(key: &'static str, reason: impl Into<String>) -> MapError {
    MapError::Invalid { key, reason: reason.into() }
}

impl MapMeta {
    /// Parses and validates a map YAML document.
    pub fn from_yaml_str(yaml: &str) -> Result<MapMeta, MapError> {
        let raw: RawMeta = serde_yaml_ng::from_str(yaml)?;
        if raw.image.trim().is_empty() {
            return Err(invalid("image", "empty path"));
        }
        if !(raw.resolution.is_finite() && raw.resolution > 0.0) {
            return Err(invalid("resolution", format!("{} is not a positive number of metres", raw.resolution)));
        }
        let [ox, oy, yaw] = raw.origin[..] else {
            return Err(invalid("origin", format!("expected [x, y, yaw], got {} numbers", raw.origin.len())));
        };
        if !(ox.is_finite() && oy.is_finite() && yaw.is_finite()) {
            return Err(invalid("origin", "not finite"));
        }
        if yaw != 0.0 {
            return Err(invalid(
                "origin",
                format!("yaw {yaw} rad is not supported: the simulator only handles axis-aligned maps (yaw 0)"),
            ));
        }
        let negate = match &raw.negate {
            serde_yaml_ng::Value::Bool(b) => *b,
            serde_yaml_ng::Value::Number(n) => match n.as_i64() {
                Some(0) => false,
                Some(1) => true,
                _ => return Err(invalid("negate", format!("{n} is neither 0 nor 1"))),
            },
            other => return Err(invalid("negate", format!("{other:?} is neither 0/1 nor a boolean"))),
        };
        for (key, v) in [("occupied_thresh", raw.occupied_thresh), ("free_thresh", raw.free_thresh)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(invalid(key, format!("{v} is not a probability in [0, 1]")));
            }
        }
        if raw.free_thresh > raw.occupied_thresh {
            return Err(invalid(
                "free_thresh",
                format!("{} is above occupied_thresh {}", raw.free_thresh, raw.occupied_thresh),
            ));
        }
        let mode = match raw.mode.as_deref() {
            None | Some("trinary") => MapMode::Trinary,
            Some("scale") => MapMode::Scale,
            Some("raw") => MapMode::Raw,
            Some(other) => return Err(invalid("mode", format!("`{other}` is not trinary, scale or raw"))),
        };
        Ok(MapMeta {
            image: PathBuf::from(raw.image),
            resolution: raw.resolution,
            origin: Point::new(ox, oy),
            negate,
            occupied_thresh: raw.occupied_thresh,
            free_thresh: raw.free_thresh,
            mode,
        })
    }

    /// Reads and validates a map YAML file.
    pub fn load(path: &Path) -> Result<MapMeta, MapError> {
        let text = std::fs::read_to_string(path).map_err(|e| MapError::Io(e).in_file(path))?;
        MapMeta::from_yaml_str(&text).map_err(|e| e.in_file(path))
    }

    /// Classifies one pixel (gray value, and alpha where the image has one).
    pub fn classify(&self, gray: u8, alpha: Option<u8>) -> Cell {
        let p = match self.mode {
            MapMode::Raw => {
                let value = if self.negate { 255 - gray } else { gray };
                if value > 100 {
                    return Cell::Unknown;
                }
                f64::from(value) / 100.0
            }
            MapMode::Trinary | MapMode::Scale => {
                if self.mode == MapMode::Scale && alpha.is_some_and(|a| a < 255) {
                    return Cell::Unknown;
                }
                let v = f64::from(gray);
                if self.negate { v / 255.0 } else { (255.0 - v) / 255.0 }
            }
        };
        if p > self.occupied_thresh {
            Cell::Occupied
        } else if p < self.free_thresh {
            Cell::Free
        } else {
            Cell::Unknown
        }
    }
}

/// An image reduced to one gray channel (plus alpha if it had one), row 0 at the top.
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Gray values, 0 = black, row-major from the top row.
    pub gray: Vec<u8>,
    /// Alpha values (255 = opaque), if the image had an alpha channel.
    pub alpha: Option<Vec<u8>>,
}

fn check_size(width: usize, height: usize) -> Result<usize, MapError> {
    if width == 0 || height == 0 {
        return Err(MapError::Image(format!("empty image ({width} × {height})")));
    }
    match width.checked_mul(height) {
        Some(n) if n <= MAX_PIXELS => Ok(n),
        _ => Err(MapError::Image(format!("{width} × {height} pixels is more than the {MAX_PIXELS} accepted"))),
    }
}

impl GrayImage {
    /// Decodes a PGM (P5/P2) or PNG image, recognised by its first bytes.
    pub fn decode(bytes: &[u8]) -> Result<GrayImage, MapError> {
        if bytes.starts_with(b"P5") || bytes.starts_with(b"P2") {
            GrayImage::decode_pgm(bytes)
        } else if bytes.starts_with(&[0x89, b'P', b'N', b'G']) {
            GrayImage::decode_png(bytes)
        } else {
            Err(MapError::Image("not a PGM (P5/P2) or PNG file".into()))
        }
    }

    /// Decodes a binary (P5) or ASCII (P2) PGM image. Maxval 1–65535; samples are
    /// scaled to 0–255 (rounded) when maxval is not 255. Bytes after the raster
    /// (further images of a multi-image file) are ignored.
    pub fn decode_pgm(bytes: &[u8]) -> Result<GrayImage, MapError> {
        let mut cur = PgmCursor { bytes, pos: 2 };
        let binary = match bytes.get(..2) {
            Some(b"P5") => true,
            Some(b"P2") => false,
            _ => return Err(MapError::Pgm("missing P5/P2 magic".into())),
        };
        let width = cur.header_number("width")?;
        let height = cur.header_number("height")?;
        let maxval = cur.header_number("maxval")?;
        if maxval == 0 || maxval > 65535 {
            return Err(MapError::Pgm(format!("maxval {maxval} is not in 1..=65535")));
        }
        let n = check_size(width, height)?;
        let scale = |v: usize| -> Result<u8, MapError> {
            if v > maxval {
                return Err(MapError::Pgm(format!("sample {v} exceeds maxval {maxval}")));
            }
            // v ≤ maxval ≤ 65535: the product fits and the quotient is ≤ 255.
            Ok(u8::try_from((v * 255 + maxval / 2) / maxval).unwrap_or(u8::MAX))
        };
        let mut gray = Vec::with_capacity(n);
        if binary {
            // Exactly one whitespace byte separates maxval from the raster.
            match bytes.get(cur.pos) {
                Some(b) if b.is_ascii_whitespace() => cur.pos += 1,
                _ => return Err(MapError::Pgm("no whitespace after maxval".into())),
            }
            let bps = if maxval < 256 { 1 } else { 2 };
            let raster = bytes
                .get(cur.pos..)
                .filter(|r| r.len() >= n * bps)
                .ok_or_else(|| MapError::Pgm(format!("raster shorter than {width} × {height} × {bps} bytes")))?;
            if bps == 1 {
                for &b in &raster[..n] {
                    gray.push(scale(usize::from(b))?);
                }
            } else {
                for s in raster[..2 * n].chunks_exact(2) {
                    gray.push(scale(usize::from(u16::from_be_bytes([s[0], s[1]])))?);
                }
            }
        } else {
            for k in 0..n {
                let v = cur.number().ok_or_else(|| MapError::Pgm(format!("only {k} of {n} samples")))?;
                gray.push(scale(v)?);
            }
        }
        Ok(GrayImage { width, height, gray, alpha: None })
    }

    /// Decodes a PNG image of any colour type and depth (palette expanded,
    /// 16-bit reduced to 8); colour is reduced to the mean of R, G and B.
    pub fn decode_png(bytes: &[u8]) -> Result<GrayImage, MapError> {
        let mut decoder = png::Decoder::new(Cursor::new(bytes));
        decoder.set_transformations(png::Transformations::normalize_to_color8());
        let mut reader = decoder.read_info()?;
        let (width, height) = {
            let info = reader.info();
            (info.width as usize, info.height as usize)
        };
        let n = check_size(width, height)?;
        let size = reader.output_buffer_size().ok_or_else(|| MapError::Image("PNG frame too large".into()))?;
        let mut buf = vec![0u8; size];
        let frame = reader.next_frame(&mut buf)?;
        if frame.bit_depth != png::BitDepth::Eight {
            return Err(MapError::Image(format!("unexpected decoded bit depth {:?}", frame.bit_depth)));
        }
        let (channels, has_alpha) = match frame.color_type {
            png::ColorType::Grayscale => (1, false),
            png::ColorType::GrayscaleAlpha => (2, true),
            png::ColorType::Rgb => (3, false),
            png::ColorType::Rgba => (4, true),
            png::ColorType::Indexed => return Err(MapError::Image("palette not expanded".into())),
        };
        let (fw, fh) = (frame.width as usize, frame.height as usize);
        if fw != width || fh != height || frame.line_size < fw * channels {
            return Err(MapError::Image("PNG frame does not match its header".into()));
        }
        let mut gray = Vec::with_capacity(n);
        let mut alpha = has_alpha.then(|| Vec::with_capacity(n));
        for row in buf.chunks(frame.line_size).take(height) {
            for px in row[..width * channels].chunks_exact(channels) {
                let g = match channels {
                    1 | 2 => px[0],
                    _ => {
                        let sum = u16::from(px[0]) + u16::from(px[1]) + u16::from(px[2]);
                        u8::try_from((sum + 1) / 3).unwrap_or(u8::MAX)
                    }
                };
                gray.push(g);
                if let Some(a) = alpha.as_mut() {
                    a.push(px[channels - 1]);
                }
            }
        }
        if gray.len() != n {
            return Err(MapError::Image("PNG frame shorter than its header".into()));
        }
        Ok(GrayImage { width, height, gray, alpha })
    }

    /// Reads and decodes an image file.
    pub fn load(path: &Path) -> Result<GrayImage, MapError> {
        let bytes = std::fs::read(path).map_err(|e| MapError::Io(e).in_file(path))?;
        GrayImage::decode(&bytes).map_err(|e| e.in_file(path))
    }
}

struct PgmCursor<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl PgmCursor<'_> {
    /// Skips whitespace and `#` comments (to the end of their line).
    fn skip_space(&mut self) {
        while let Some(&b) = self.bytes.get(self.pos) {
            if b == b'#' {
                while self.bytes.get(self.pos).is_some_and(|&c| c != b'\n' && c != b'\r') {
                    self.pos += 1;
                }
            } else if b.is_ascii_whitespace() {
                self.pos += 1;
            } else {
                break;
            }
        }
    }

    /// A decimal number after optional whitespace/comments; `None` if there is
    /// none, it overflows, or it runs into a non-delimiter.
    fn number(&mut self) -> Option<usize> {
        self.skip_space();
        let start = self.pos;
        let mut v: usize = 0;
        while let Some(&b) = self.bytes.get(self.pos) {
            if !b.is_ascii_digit() {
                break;
            }
            v = v.checked_mul(10)?.checked_add(usize::from(b - b'0'))?;
            self.pos += 1;
        }
        let delimited = self.bytes.get(self.pos).is_none_or(|b| b.is_ascii_whitespace() || *b == b'#');
        (self.pos > start && delimited).then_some(v)
    }

    fn header_number(&mut self, what: &str) -> Result<usize, MapError> {
        self.number().ok_or_else(|| MapError::Pgm(format!("bad or missing {what} in the header")))
    }
}

/// What a grid cell holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cell {
    /// Free space.
    Free,
    /// Neither free nor occupied by the thresholds; free space in the simulator.
    Unknown,
    /// An obstacle.
    Occupied,
}

/// An axis-aligned rectangle of the world, metres.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    /// Lower-left corner.
    pub min: Point,
    /// Upper-right corner.
    pub max: Point,
}

impl Bounds {
    /// Whether `p` lies inside (edges included).
    pub fn contains(&self, p: Point) -> bool {
        p.x >= self.min.x && p.x <= self.max.x && p.y >= self.min.y && p.y <= self.max.y
    }
}

/// An occupancy grid in world metres. Cells are stored bottom row first
/// (row j = 0 is the lowest y); see the module docs for the pixel ↔ cell rule.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyGrid {
    width: usize,
    height: usize,
    resolution: f64,
    origin: Point,
    cells: Vec<Cell>,
    /// Occupancy with a one-cell occupied border around the grid, row-major from
    /// the bottom, (width + 2) per row: the ray caster's inner loop is one load
    /// and no bounds check, and the border stops every ray at the map's edge.
    blocked: Vec<bool>,
}

impl OccupancyGrid {
    /// A grid from its cells, **bottom row first** (`cells[j * width + i]` is
    /// column i of row j counted from the bottom). `origin` is the world position
    /// of cell (0, 0)'s lower-left corner.
    pub fn from_cells(
        width: usize,
        height: usize,
        resolution: f64,
        origin: Point,
        cells: Vec<Cell>,
    ) -> Result<OccupancyGrid, MapError> {
        let n = check_size(width, height).map_err(|e| MapError::Grid(e.to_string()))?;
        if cells.len() != n {
            return Err(MapError::Grid(format!("{} cells for {width} × {height}", cells.len())));
        }
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(MapError::Grid(format!("resolution {resolution} is not positive")));
        }
        if !origin.is_finite() {
            return Err(MapError::Grid("origin is not finite".into()));
        }
        let stride = width + 2;
        let mut blocked = vec![true; stride * (height + 2)];
        for j in 0..height {
            for i in 0..width {
                blocked[(j + 1) * stride + i + 1] = cells[j * width + i] == Cell::Occupied;
            }
        }
        Ok(OccupancyGrid { width, height, resolution, origin, cells, blocked })
    }

    /// A grid drawn in text, **top row first** like an image: `#` occupied, `.`
    /// free, `?` unknown. All rows must have the same length. For tests and
    /// hand-made scenarios.
    pub fn from_ascii(rows: &[&str], resolution: f64, origin: Point) -> Result<OccupancyGrid, MapError> {
        let height = rows.len();
        let width = rows.first().map_or(0, |r| r.chars().count());
        let mut cells = Vec::with_capacity(width * height);
        for row in rows.iter().rev() {
            if row.chars().count() != width {
                return Err(MapError::Grid(format!("row `{row}` is not {width} cells long")));
            }
            for c in row.chars() {
                cells.push(match c {
                    '#' => Cell::Occupied,
                    '.' => Cell::Free,
                    '?' => Cell::Unknown,
                    other => return Err(MapError::Grid(format!("cell character `{other}` is not #, . or ?"))),
                });
            }
        }
        OccupancyGrid::from_cells(width, height, resolution, origin, cells)
    }

    /// A grid from a parsed YAML and its decoded image.
    pub fn from_image(meta: &MapMeta, image: &GrayImage) -> Result<OccupancyGrid, MapError> {
        let n = check_size(image.width, image.height)?;
        if image.gray.len() != n || image.alpha.as_ref().is_some_and(|a| a.len() != n) {
            return Err(MapError::Image("pixel buffer does not match the image size".into()));
        }
        let mut cells = Vec::with_capacity(n);
        for r in (0..image.height).rev() {
            let row = r * image.width..(r + 1) * image.width;
            for k in row {
                let alpha = image.alpha.as_ref().map(|a| a[k]);
                cells.push(meta.classify(image.gray[k], alpha));
            }
        }
        OccupancyGrid::from_cells(image.width, image.height, meta.resolution, meta.origin, cells)
    }

    /// Loads a map from its YAML file (the image path is taken relative to the
    /// YAML's folder unless absolute).
    pub fn load(yaml_path: &Path) -> Result<OccupancyGrid, MapError> {
        let meta = MapMeta::load(yaml_path)?;
        let image_path = match yaml_path.parent() {
            Some(dir) if meta.image.is_relative() => dir.join(&meta.image),
            _ => meta.image.clone(),
        };
        let image = GrayImage::load(&image_path)?;
        OccupancyGrid::from_image(&meta, &image).map_err(|e| e.in_file(yaml_path))
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Metres per cell.
    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    /// World position of the lower-left corner of cell (0, 0).
    pub fn origin(&self) -> Point {
        self.origin
    }

    /// Width in metres.
    pub fn width_m(&self) -> f64 {
        self.width as f64 * self.resolution
    }

    /// Height in metres.
    pub fn height_m(&self) -> f64 {
        self.height as f64 * self.resolution
    }

    /// The rectangle the map covers.
    pub fn bounds(&self) -> Bounds {
        Bounds { min: self.origin, max: Point::new(self.origin.x + self.width_m(), self.origin.y + self.height_m()) }
    }

    /// The cell (column, row from the bottom) containing `p`; may lie outside the
    /// grid. Non-finite coordinates give `i64::MIN`, which is outside.
    pub fn cell_of(&self, p: Point) -> (i64, i64) {
        let f = |v: f64, o: f64| {
            let c = ((v - o) / self.resolution).floor();
            if c.is_finite() { c as i64 } else { i64::MIN }
        };
        (f(p.x, self.origin.x), f(p.y, self.origin.y))
    }

    /// The centre of cell (i, j) in world metres.
    pub fn cell_center(&self, i: i64, j: i64) -> Point {
        Point::new(
            self.origin.x + (i as f64 + 0.5) * self.resolution,
            self.origin.y + (j as f64 + 0.5) * self.resolution,
        )
    }

    /// One byte per cell, bottom row first, as a viewer's occupancy grid
    /// holds it: 0 free, 100 occupied, 50 unknown.
    pub fn occupancy_bytes(&self) -> Vec<u8> {
        self.cells
            .iter()
            .map(|c| match c {
                Cell::Free => 0,
                Cell::Occupied => 100,
                Cell::Unknown => 50,
            })
            .collect()
    }

    /// Cell (i, j), or `None` outside the grid.
    pub fn cell(&self, i: i64, j: i64) -> Option<Cell> {
        if i < 0 || j < 0 {
            return None;
        }
        let (i, j) = (i as usize, j as usize);
        if i >= self.width || j >= self.height {
            return None;
        }
        Some(self.cells[j * self.width + i])
    }

    /// Whether cell (i, j) is an obstacle; cells outside the grid are.
    #[inline]
    pub fn is_occupied_cell(&self, i: i64, j: i64) -> bool {
        self.cell(i, j).is_none_or(|c| c == Cell::Occupied)
    }

    /// Whether the world point (x, y) metres is inside an obstacle; outside the
    /// map (and non-finite coordinates) is.
    pub fn is_occupied(&self, x: f64, y: f64) -> bool {
        let (i, j) = self.cell_of(Point::new(x, y));
        self.is_occupied_cell(i, j)
    }

    /// Row length of the padded occupancy.
    #[inline]
    pub(crate) fn padded_stride(&self) -> usize {
        self.width + 2
    }

    /// Index into the padded occupancy of cell (i, j), if (i, j) lies in the
    /// grid or its border ring.
    #[inline]
    pub(crate) fn padded_index(&self, i: i64, j: i64) -> Option<usize> {
        let (pi, pj) = (i.checked_add(1)?, j.checked_add(1)?);
        if pi < 0 || pj < 0 || pi as usize >= self.width + 2 || pj as usize >= self.height + 2 {
            return None;
        }
        Some(pj as usize * self.padded_stride() + pi as usize)
    }

    /// Whether the padded cell at `index` (from [`OccupancyGrid::padded_index`]
    /// plus whole steps that stay within the padded grid) is blocked.
    #[inline]
    pub(crate) fn padded_blocked(&self, index: usize) -> bool {
        self.blocked[index]
    }

    /// Number of occupied cells (inside the grid).
    pub fn occupied_count(&self) -> usize {
        self.cells.iter().filter(|&&c| c == Cell::Occupied).count()
    }
}

/// A benchmark episode's start pose and goal, as in BARN's `.start_goal` files.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StartGoal {
    /// Start pose (x, y metres, heading radians).
    pub start: Pose,
    /// Goal position.
    pub goal: Point,
}

impl StartGoal {
    /// Parses `--start=X,Y,THETA --goal=X,Y` (whitespace-separated, in any order,
    /// each exactly once; nothing else allowed).
    pub fn parse(text: &str) -> Result<StartGoal, MapError> {
        let err = |m: String| MapError::StartGoal(m);
        let numbers = |key: &str, v: &str, n: usize| -> Result<Vec<f64>, MapError> {
            let parts: Vec<&str> = v.split(',').map(str::trim).collect();
            if parts.len() != n {
                return Err(err(format!("--{key} needs {n} comma-separated numbers, got `{v}`")));
            }
            parts
                .iter()
                .map(|p| match p.parse::<f64>() {
                    Ok(x) if x.is_finite() => Ok(x),
                    _ => Err(err(format!("--{key}: `{p}` is not a finite number"))),
                })
                .collect()
        };
        let (mut start, mut goal) = (None, None);
        for token in text.split_whitespace() {
            if let Some(v) = token.strip_prefix("--start=") {
                if start.replace(numbers("start", v, 3)?).is_some() {
                    return Err(err("--start given twice".into()));
                }
            } else if let Some(v) = token.strip_prefix("--goal=") {
                if goal.replace(numbers("goal", v, 2)?).is_some() {
                    return Err(err("--goal given twice".into()));
                }
            } else {
                return Err(err(format!("unexpected `{token}` (expected --start=X,Y,THETA --goal=X,Y)")));
            }
        }
        match (start, goal) {
            (Some(s), Some(g)) => Ok(StartGoal { start: Pose::new(s[0], s[1], s[2]), goal: Point::new(g[0], g[1]) }),
            (None, _) => Err(err("no --start=X,Y,THETA".into())),
            (_, None) => Err(err("no --goal=X,Y".into())),
        }
    }

    /// Reads and parses a `.start_goal` file.
    pub fn load(path: &Path) -> Result<StartGoal, MapError> {
        let text = std::fs::read_to_string(path).map_err(|e| MapError::Io(e).in_file(path))?;
        StartGoal::parse(&text).map_err(|e| e.in_file(path))
    }
}
