//! Foxglove's well-known message types, JSON-encoded, for the simulator's
//! view of a run: the robot's pose and transform, the three time-of-flight
//! beams as a scan, the map as a grid, the moving obstacles, and events as
//! log lines. Foxglove recognises a channel by its schema *name*
//! (`foxglove.PoseInFrame`, …) and reads JSON messages with the fields of
//! its schema reference (docs.foxglove.dev, *Schemas*); the structs below have
//! exactly those fields, and their JSON Schemas are generated from them
//! (`schemars`), like the protocol's.
//!
//! Written here rather than taken from the `foxglove` crate: that crate
//! encodes its types as protobuf and brings its own MCAP writer and a
//! WebSocket server with their dependency tree; the captures need six small
//! JSON types next to their own writer.

use schemars::JsonSchema;
use serde::Serialize;

/// A Foxglove message type: its schema name.
pub trait FoxgloveType: Serialize + JsonSchema {
    /// The schema name Foxglove recognises, e.g. `foxglove.PoseInFrame`.
    const NAME: &'static str;
}

/// A timestamp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct Time {
    /// Seconds.
    pub sec: u32,
    /// Nanoseconds within the second.
    pub nsec: u32,
}

impl Time {
    /// The time of `t_ns` nanoseconds since the Unix epoch.
    pub fn from_ns(t_ns: u64) -> Time {
        Time { sec: (t_ns / 1_000_000_000).min(u64::from(u32::MAX)) as u32, nsec: (t_ns % 1_000_000_000) as u32 }
    }
}

/// A vector in 3D.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// A vector in 2D.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct Vector2 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
}

/// An orientation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

impl Quaternion {
    /// A rotation by `yaw` radians about +z.
    pub fn yaw(yaw: f64) -> Quaternion {
        let h = yaw / 2.0;
        Quaternion { x: 0.0, y: 0.0, z: h.sin(), w: h.cos() }
    }
}

/// A position and orientation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, JsonSchema)]
pub struct Pose {
    /// Position.
    pub position: Vector3,
    /// Orientation.
    pub orientation: Quaternion,
}

impl Pose {
    /// A pose in the plane: at (x, y), heading `yaw` radians from +x.
    pub fn planar(x: f64, y: f64, yaw: f64) -> Pose {
        Pose { position: Vector3 { x, y, z: 0.0 }, orientation: Quaternion::yaw(yaw) }
    }
}

/// `foxglove.PoseInFrame`: a pose in a frame (the 3D panel draws an arrow).
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct PoseInFrame {
    /// When.
    pub timestamp: Time,
    /// The frame of reference.
    pub frame_id: String,
    /// The pose.
    pub pose: Pose,
}

impl FoxgloveType for PoseInFrame {
    const NAME: &'static str = "foxglove.PoseInFrame";
}

/// `foxglove.PosesInFrame`: several poses in a frame.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct PosesInFrame {
    /// When.
    pub timestamp: Time,
    /// The frame of reference.
    pub frame_id: String,
    /// The poses.
    pub poses: Vec<Pose>,
}

impl FoxgloveType for PosesInFrame {
    const NAME: &'static str = "foxglove.PosesInFrame";
}

/// `foxglove.FrameTransform`: where `child_frame_id` is in `parent_frame_id`.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct FrameTransform {
    /// When.
    pub timestamp: Time,
    /// The parent frame.
    pub parent_frame_id: String,
    /// The child frame.
    pub child_frame_id: String,
    /// The child's origin in the parent.
    pub translation: Vector3,
    /// The child's orientation in the parent.
    pub rotation: Quaternion,
}

impl FoxgloveType for FrameTransform {
    const NAME: &'static str = "foxglove.FrameTransform";
}

/// `foxglove.LaserScan`: ranges at evenly spaced angles from `start_angle`
/// to `end_angle` about +z of `pose` in `frame_id`.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct LaserScan {
    /// When.
    pub timestamp: Time,
    /// The frame of reference.
    pub frame_id: String,
    /// The scan's origin in the frame.
    pub pose: Pose,
    /// Angle of the first range, radians.
    pub start_angle: f64,
    /// Angle of the last range, radians.
    pub end_angle: f64,
    /// Ranges, metres.
    pub ranges: Vec<f64>,
    /// Intensities (none here).
    pub intensities: Vec<f64>,
}

impl FoxgloveType for LaserScan {
    const NAME: &'static str = "foxglove.LaserScan";
}

/// One field of a [`Grid`]'s cells.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct PackedElementField {
    /// Its name.
    pub name: String,
    /// Byte offset in a cell.
    pub offset: u32,
    /// Foxglove's `NumericType`: 1 = UINT8.
    #[serde(rename = "type")]
    pub numeric_type: u8,
}

/// Foxglove's `NumericType` UINT8.
pub const UINT8: u8 = 1;

/// `foxglove.Grid`: a 2D grid of cells in the x-y plane of `pose`.
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct Grid {
    /// When.
    pub timestamp: Time,
    /// The frame of reference.
    pub frame_id: String,
    /// The grid's corner (cell 0's lower-left) in the frame.
    pub pose: Pose,
    /// Columns.
    pub column_count: u32,
    /// Cell size, metres.
    pub cell_size: Vector2,
    /// Bytes per row in `data`.
    pub row_stride: u32,
    /// Bytes per cell in `data`.
    pub cell_stride: u32,
    /// What a cell holds.
    pub fields: Vec<PackedElementField>,
    /// The cells, row-major from the lowest row, base64 (Foxglove's JSON
    /// encoding of `bytes`).
    pub data: String,
}

impl Grid {
    /// A one-byte-per-cell grid named `field` (UINT8), `columns` wide, rows
    /// from the lowest; `corner` is cell 0's lower-left corner in `frame_id`.
    pub fn of_bytes(
        t_ns: u64,
        frame_id: &str,
        corner: (f64, f64),
        cell_m: f64,
        columns: u32,
        field: &str,
        cells: &[u8],
    ) -> Grid {
        use base64::Engine;
        Grid {
            timestamp: Time::from_ns(t_ns),
            frame_id: frame_id.into(),
            pose: Pose::planar(corner.0, corner.1, 0.0),
            column_count: columns,
            cell_size: Vector2 { x: cell_m, y: cell_m },
            row_stride: columns,
            cell_stride: 1,
            fields: vec![PackedElementField { name: field.into(), offset: 0, numeric_type: UINT8 }],
            data: base64::engine::general_purpose::STANDARD.encode(cells),
        }
    }
}

impl FoxgloveType for Grid {
    const NAME: &'static str = "foxglove.Grid";
}

/// `foxglove.Log` levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// 2.
    Info,
    /// 3.
    Warning,
    /// 4.
    Error,
}

/// `foxglove.Log`: a log line (the Log panel lists them).
#[derive(Debug, Clone, PartialEq, Serialize, JsonSchema)]
pub struct Log {
    /// When.
    pub timestamp: Time,
    /// 2 info, 3 warning, 4 error (see [`Level`]).
    pub level: u8,
    /// The line.
    pub message: String,
    /// Who logged it.
    pub name: String,
    /// Source file (empty).
    pub file: String,
    /// Source line (0).
    pub line: u32,
}

impl Log {
    /// A line at `t_ns` from `name`.
    pub fn new(t_ns: u64, level: Level, name: &str, message: String) -> Log {
        let level = match level {
            Level::Info => 2,
            Level::Warning => 3,
            Level::Error => 4,
        };
        Log { timestamp: Time::from_ns(t_ns), level, message, name: name.into(), file: String::new(), line: 0 }
    }
}

impl FoxgloveType for Log {
    const NAME: &'static str = "foxglove.Log";
}

/// A message of a well-known type, encoded for a topic: what a capture and
/// the live view both write.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// The topic, e.g. `/sim/pose`.
    pub topic: &'static str,
    /// The schema name, e.g. `foxglove.PoseInFrame`.
    pub schema_name: &'static str,
    /// Its JSON Schema (generated when a channel is first opened).
    pub schema: fn() -> Vec<u8>,
    /// The message, JSON.
    pub json: Vec<u8>,
}

fn schema_of<T: FoxgloveType>() -> Vec<u8> {
    serde_json::to_vec(&crate::json_schema::<T>()).unwrap_or_default()
}

/// Encodes `msg` for `topic`.
pub fn encode<T: FoxgloveType>(topic: &'static str, msg: &T) -> Result<Encoded, serde_json::Error> {
    Ok(Encoded { topic, schema_name: T::NAME, schema: schema_of::<T>, json: serde_json::to_vec(msg)? })
}

/// The frame the map and the robot's pose are in.
pub const MAP_FRAME: &str = "map";
/// The robot's own frame (the beams are in it).
pub const ROBOT_FRAME: &str = "base_link";

/// The simulated robot at one instant as the 3D panel shows it: `/sim/pose`
/// (in `map`), `/tf` (`map` → `base_link`), `/sim/scan` (the three beams in
/// `base_link`, right to left) and, when there are any, `/sim/movers`.
///
/// `pose` is (x, y, heading); `ranges_m` the readings in the firmware's order
/// (front, front-left, front-right; 0 for a faulty one), the side beams
/// `side_rad` either side of the front; `movers` (x, y, heading of travel).
pub fn robot_view(
    t_ns: u64,
    pose: (f64, f64, f64),
    ranges_m: [f64; 3],
    side_rad: f64,
    movers: &[(f64, f64, f64)],
) -> Result<Vec<Encoded>, serde_json::Error> {
    let ts = Time::from_ns(t_ns);
    let p = Pose::planar(pose.0, pose.1, pose.2);
    let mut out = vec![
        encode("/sim/pose", &PoseInFrame { timestamp: ts, frame_id: MAP_FRAME.into(), pose: p })?,
        encode(
            "/tf",
            &FrameTransform {
                timestamp: ts,
                parent_frame_id: MAP_FRAME.into(),
                child_frame_id: ROBOT_FRAME.into(),
                translation: p.position,
                rotation: p.orientation,
            },
        )?,
        encode(
            "/sim/scan",
            &LaserScan {
                timestamp: ts,
                frame_id: ROBOT_FRAME.into(),
                pose: Pose::planar(0.0, 0.0, 0.0),
                start_angle: -side_rad,
                end_angle: side_rad,
                ranges: vec![ranges_m[2], ranges_m[0], ranges_m[1]],
                intensities: Vec::new(),
            },
        )?,
    ];
    if !movers.is_empty() {
        let poses = movers.iter().map(|(x, y, h)| Pose::planar(*x, *y, *h)).collect();
        out.push(encode("/sim/movers", &PosesInFrame { timestamp: ts, frame_id: MAP_FRAME.into(), poses })?);
    }
    Ok(out)
}

/// The map as `/sim/map` (a [`Grid`] in `map`): one byte per cell, rows from
/// the lowest, field `occupancy`.
pub fn map_view(
    t_ns: u64,
    corner: (f64, f64),
    cell_m: f64,
    columns: u32,
    cells: &[u8],
) -> Result<Encoded, serde_json::Error> {
    encode("/sim/map", &Grid::of_bytes(t_ns, MAP_FRAME, corner, cell_m, columns, "occupancy", cells))
}
