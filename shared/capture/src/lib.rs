//! # hybridnav-capture — serial traffic captures as MCAP
//!
//! Owns the capture file format: an MCAP file (the robotics log container that
//! Foxglove and ROS 2 tools read) holding the bytes that crossed the UART, one
//! channel per direction, each message the raw bytes of one frame (delimiter
//! included) or of a run of garbage, exactly as sent or received, with the
//! time it was sent or received. Replaying the raw channels is byte-exact.
//!
//! | topic | message encoding | schema | content |
//! |---|---|---|---|
//! | `/serial/mcu_to_pi` | `hybridnav-frame` | none | raw bytes, MCU → Pi |
//! | `/serial/pi_to_mcu` | `hybridnav-frame` | none | raw bytes, Pi → MCU |
//! | `/decoded/mcu_to_pi` | `json` | `hybridnav.Message` (jsonschema `{"type":"object"}`) | the decoded message, for viewing |
//! | `/decoded/pi_to_mcu` | `json` | the same | the decoded message, for viewing |
//!
//! `log_time` and `publish_time` are nanoseconds since the Unix epoch: the send
//! time for the recorder's own direction, the receive time for the other.
//! Channel metadata of the raw channels: `protocol_version`, `recorder` (who
//! wrote the file) and free-form keys given at creation. Files are written
//! without chunks so that everything written before a crash is readable (the
//! reader tolerates a missing footer).

use hybridnav_protocol::{Message, PROTOCOL_VERSION};
use mcap::records::MessageHeader;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

/// Raw topic, MCU → Pi.
pub const TOPIC_MCU_TO_PI: &str = "/serial/mcu_to_pi";
/// Raw topic, Pi → MCU.
pub const TOPIC_PI_TO_MCU: &str = "/serial/pi_to_mcu";
/// Decoded topic, MCU → Pi.
pub const TOPIC_DECODED_MCU_TO_PI: &str = "/decoded/mcu_to_pi";
/// Decoded topic, Pi → MCU.
pub const TOPIC_DECODED_PI_TO_MCU: &str = "/decoded/pi_to_mcu";
/// Message encoding of the raw topics.
pub const RAW_ENCODING: &str = "hybridnav-frame";

/// Why a capture could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    /// File I/O.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The MCAP layer.
    #[error("mcap: {0}")]
    Mcap(#[from] mcap::McapError),
    /// Not a hybridnav capture (no raw channels).
    #[error("{0}: no hybridnav serial channels")]
    NotACapture(String),
}

/// Which way bytes went.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// MCU → Pi.
    McuToPi,
    /// Pi → MCU.
    PiToMcu,
}

/// One captured chunk of bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Record {
    /// Direction.
    pub direction: Direction,
    /// Nanoseconds since the Unix epoch.
    pub t_ns: u64,
    /// The bytes, exactly as they crossed the port.
    pub bytes: Vec<u8>,
}

/// Writes a capture.
pub struct CaptureWriter {
    writer: mcap::Writer<BufWriter<File>>,
    raw: [u16; 2],
    decoded: [u16; 2],
    seq: u32,
}

impl CaptureWriter {
    /// Creates `path`. `recorder` names the writer (e.g. `loadgen sim`);
    /// `extra` is added to the raw channels' metadata.
    pub fn create(path: &Path, recorder: &str, extra: &[(&str, String)]) -> Result<Self, CaptureError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|source| CaptureError::Io { path: dir.display().to_string(), source })?;
        }
        let file =
            File::create(path).map_err(|source| CaptureError::Io { path: path.display().to_string(), source })?;
        let mut writer = mcap::WriteOptions::new()
            .use_chunks(false)
            .profile("hybridnav")
            .library(concat!("hybridnav-capture ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))?;
        let mut meta = BTreeMap::new();
        meta.insert("protocol_version".to_string(), PROTOCOL_VERSION.to_string());
        meta.insert("recorder".to_string(), recorder.to_string());
        for (k, v) in extra {
            meta.insert((*k).to_string(), v.clone());
        }
        let raw = [
            writer.add_channel(0, TOPIC_MCU_TO_PI, RAW_ENCODING, &meta)?,
            writer.add_channel(0, TOPIC_PI_TO_MCU, RAW_ENCODING, &meta)?,
        ];
        let schema = writer.add_schema("hybridnav.Message", "jsonschema", br#"{"type":"object"}"#)?;
        let none = BTreeMap::new();
        let decoded = [
            writer.add_channel(schema, TOPIC_DECODED_MCU_TO_PI, "json", &none)?,
            writer.add_channel(schema, TOPIC_DECODED_PI_TO_MCU, "json", &none)?,
        ];
        Ok(Self { writer, raw, decoded, seq: 0 })
    }

    fn put(&mut self, channel_id: u16, t_ns: u64, data: &[u8]) -> Result<(), CaptureError> {
        self.seq = self.seq.wrapping_add(1);
        let h = MessageHeader { channel_id, sequence: self.seq, log_time: t_ns, publish_time: t_ns };
        self.writer.write_to_known_channel(&h, data)?;
        Ok(())
    }

    /// Records raw bytes.
    pub fn raw(&mut self, d: Direction, t_ns: u64, bytes: &[u8]) -> Result<(), CaptureError> {
        self.put(self.raw[d as usize], t_ns, bytes)
    }

    /// Records a decoded message as JSON.
    pub fn decoded(&mut self, d: Direction, t_ns: u64, msg: &Message) -> Result<(), CaptureError> {
        let json = serde_json::to_vec(msg).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}").into_bytes());
        self.put(self.decoded[d as usize], t_ns, &json)
    }

    /// Pushes buffered records to the file (they stay readable after a crash).
    pub fn flush(&mut self) -> Result<(), CaptureError> {
        self.writer.flush()?;
        Ok(())
    }

    /// Writes the footer and closes the file.
    pub fn finish(mut self) -> Result<(), CaptureError> {
        self.writer.finish()?;
        Ok(())
    }
}

/// What a capture holds.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Capture {
    /// Raw records of both directions, in file order.
    pub records: Vec<Record>,
    /// Metadata of the raw channels.
    pub metadata: BTreeMap<String, String>,
    /// Why reading stopped early: the file is damaged (truncated, a corrupt
    /// record) after the records above, which are kept; `None` when whole.
    pub damaged: Option<String>,
    /// Messages read per topic, every topic (raw and decoded).
    pub topics: BTreeMap<String, u64>,
}

impl Capture {
    /// The records of one direction.
    pub fn direction(&self, d: Direction) -> impl Iterator<Item = &Record> {
        self.records.iter().filter(move |r| r.direction == d)
    }
}

/// Reads the raw records of a capture. A missing footer is tolerated (a
/// recorder that crashed); so is damage further on — a truncated file, a
/// corrupt record: reading stops there, keeps every record before it and says
/// why in [`Capture::damaged`]. A file with no readable raw record at all is
/// an error.
pub fn read(path: &Path) -> Result<Capture, CaptureError> {
    let name = path.display().to_string();
    let buf = std::fs::read(path).map_err(|source| CaptureError::Io { path: name.clone(), source })?;
    let stream = mcap::MessageStream::new_with_options(&buf, mcap::read::Options::IgnoreEndMagic.into())?;
    let mut cap = Capture::default();
    let mut seen = false;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) if seen => {
                cap.damaged = Some(e.to_string());
                break;
            }
            Err(e) => return Err(e.into()),
        };
        *cap.topics.entry(m.channel.topic.clone()).or_default() += 1;
        let direction = match m.channel.topic.as_str() {
            TOPIC_MCU_TO_PI => Direction::McuToPi,
            TOPIC_PI_TO_MCU => Direction::PiToMcu,
            _ => continue,
        };
        if !seen {
            cap.metadata = m.channel.metadata.clone();
            seen = true;
        }
        cap.records.push(Record { direction, t_ns: m.log_time, bytes: m.data.into_owned() });
    }
    if !seen {
        return Err(CaptureError::NotACapture(name));
    }
    Ok(cap)
}

/// Nanoseconds since the Unix epoch, now.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hybridnav_protocol::{FIRMWARE_VERSION, Heartbeat, McuCounters, encode_to_vec};

    #[test]
    fn a_truncated_capture_keeps_every_record_before_the_damage() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.mcap");
        let mut w = CaptureWriter::create(&path, "test", &[]).unwrap();
        for i in 0..50u64 {
            w.raw(Direction::McuToPi, 1000 + i, &[1, 2, 3, i as u8, 0]).unwrap();
        }
        w.finish().unwrap();
        let whole = std::fs::read(&path).unwrap();
        assert!(read(&path).unwrap().damaged.is_none());
        // Cut in the middle of the records: the ones before the cut survive.
        std::fs::write(&path, &whole[..whole.len() / 2]).unwrap();
        let c = read(&path).unwrap();
        assert!(c.damaged.is_some(), "the cut is reported");
        assert!(c.records.len() > 5 && c.records.len() < 50, "{}", c.records.len());
        assert!(c.records.iter().enumerate().all(|(i, r)| r.bytes == [1, 2, 3, i as u8, 0]));
        // Nothing readable at all is an error, not an empty capture.
        std::fs::write(&path, &whole[..40]).unwrap();
        assert!(read(&path).is_err());
    }

    #[test]
    fn raw_records_round_trip_byte_exact_with_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.mcap");
        let hb = Message::Heartbeat(Heartbeat {
            firmware: FIRMWARE_VERSION,
            uptime_ms: 5,
            counters: McuCounters::default(),
        });
        let frame = encode_to_vec(&hb).unwrap();
        let mut w = CaptureWriter::create(&path, "test", &[("method", "q".into())]).unwrap();
        w.raw(Direction::McuToPi, 10, &frame).unwrap();
        w.decoded(Direction::McuToPi, 10, &hb).unwrap();
        w.raw(Direction::McuToPi, 20, &[0xde, 0xad, 0x00]).unwrap();
        w.raw(Direction::PiToMcu, 30, &[1, 2, 0]).unwrap();
        w.finish().unwrap();
        let c = read(&path).unwrap();
        assert_eq!(
            c.records,
            vec![
                Record { direction: Direction::McuToPi, t_ns: 10, bytes: frame },
                Record { direction: Direction::McuToPi, t_ns: 20, bytes: vec![0xde, 0xad, 0x00] },
                Record { direction: Direction::PiToMcu, t_ns: 30, bytes: vec![1, 2, 0] },
            ]
        );
        assert_eq!(c.metadata.get("method").map(String::as_str), Some("q"));
        assert_eq!(c.metadata.get("protocol_version").map(String::as_str), Some("1"));
        assert_eq!(c.direction(Direction::PiToMcu).count(), 1);
    }

    #[test]
    fn a_capture_cut_short_is_still_readable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.mcap");
        let mut w = CaptureWriter::create(&path, "test", &[]).unwrap();
        w.raw(Direction::McuToPi, 1, &[9, 0]).unwrap();
        w.flush().unwrap();
        std::mem::forget(w); // as if the process died: no footer
        let c = read(&path).unwrap();
        assert_eq!(c.records.len(), 1);
    }

    #[test]
    fn a_foreign_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.mcap");
        std::fs::write(&path, b"not an mcap").unwrap();
        assert!(read(&path).is_err());
    }
}
