//! # hybridnav-capture — serial traffic captures as MCAP
//!
//! Owns the capture file format: an MCAP file (the robotics log container that
//! Foxglove and the `mcap` CLI read) holding the bytes that crossed the UART,
//! one channel per direction, each message the raw bytes of one frame
//! (delimiter included) or of a run of garbage, exactly as sent or received,
//! with the time it was sent or received — replaying the raw channels is
//! byte-exact — and beside them every decoded message as JSON on a topic of
//! its kind, with a JSON Schema generated from the protocol's types
//! (`schemars`), so that a viewer can name and plot its fields.
//!
//! | topic | message encoding | schema | content |
//! |---|---|---|---|
//! | `/serial/mcu_to_pi` | `hybridnav-frame` | none (raw bytes) | raw bytes, MCU → Pi |
//! | `/serial/pi_to_mcu` | `hybridnav-frame` | none (raw bytes) | raw bytes, Pi → MCU |
//! | `/mcu/hello`, `/mcu/heartbeat`, `/mcu/telemetry`, `/mcu/trigger`, `/mcu/outcome`, `/mcu/horizon` | `json` | `hybridnav.Hello`, … (`jsonschema`) | the decoded message of that kind |
//! | `/pi/advice` | `json` | `hybridnav.Advice` (`jsonschema`) | the decoded advice |
//!
//! `log_time` and `publish_time` are nanoseconds since the Unix epoch: the send
//! time for the recorder's own direction, the receive time for the other.
//!
//! Run information: the raw channels' metadata and a metadata record named
//! [`RUN_METADATA`] hold `protocol_version`, `recorder` (who wrote the file),
//! `hybridnav_version` and the keys given at creation (e.g. `method`, `seed`,
//! `map`); files given to [`CaptureWriter::attach`] (e.g. the map) are
//! attachments.
//!
//! **Crash-safe while recording, indexed once closed.** A recording is written
//! without chunks and flushed every heartbeat, so that everything written
//! before a crash is readable (the reader tolerates a missing footer; the
//! `mcap recover` CLI command also reads such a file). [`CaptureWriter::finish`]
//! then rewrites it, next to it and renamed over it, as zstd-compressed chunks
//! with message indexes and a summary — what Foxglove seeks in. Older captures
//! (decoded messages on `/decoded/mcu_to_pi` and `/decoded/pi_to_mcu`, no
//! chunks) read the same: [`read`] needs only the raw channels.
//!
//! **Damage loses only what it touched.** [`read`] keeps every intact record
//! before and after a damaged region (a flipped byte, a cut, a chunk that
//! fails its CRC), resuming at the next record that checks out, and counts
//! what it skipped ([`Damage`]).

pub mod foxglove;
mod reader;

pub use reader::{Damage, read};

use hybridnav_protocol::{Message, PROTOCOL_VERSION};
use mcap::records::{MessageHeader, Metadata};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Raw topic, MCU → Pi.
pub const TOPIC_MCU_TO_PI: &str = "/serial/mcu_to_pi";
/// Raw topic, Pi → MCU.
pub const TOPIC_PI_TO_MCU: &str = "/serial/pi_to_mcu";
/// Message encoding of the raw topics.
pub const RAW_ENCODING: &str = "hybridnav-frame";
/// Uncompressed bytes per chunk of a finished capture: small, so that damage
/// to a file (a truncation, a corrupt chunk) loses little — about 9 s of a
/// simulated run's telemetry and its decoded JSON; the reader keeps every
/// intact chunk, before and after the damage.
pub const CHUNK_SIZE: u64 = 64 * 1024;
/// The name of the metadata record that describes the run.
pub const RUN_METADATA: &str = "run";

/// The decoded topics: per message kind ([`Message::kind`]), its topic.
pub const DECODED_TOPICS: [(&str, &str); 7] = [
    ("hello", "/mcu/hello"),
    ("heartbeat", "/mcu/heartbeat"),
    ("telemetry", "/mcu/telemetry"),
    ("trigger", "/mcu/trigger"),
    ("outcome", "/mcu/outcome"),
    ("horizon", "/mcu/horizon"),
    ("advice", "/pi/advice"),
];

/// The topic of a decoded message.
pub fn decoded_topic(m: &Message) -> &'static str {
    DECODED_TOPICS.iter().find(|(k, _)| *k == m.kind()).map_or("/mcu/unknown", |(_, t)| t)
}

/// The JSON Schema of `T` as Foxglove reads it: draft 7, every subschema
/// inlined (Foxglove resolves no `$ref`), so that each field's type is where
/// the field is.
pub fn json_schema<T: schemars::JsonSchema>() -> schemars::Schema {
    schemars::generate::SchemaSettings::draft07()
        .with(|s| s.inline_subschemas = true)
        .into_generator()
        .into_root_schema_for::<T>()
}

/// The JSON Schema of each decoded topic's messages: `(schema name, schema)`,
/// generated from the protocol's types.
fn decoded_schema(kind: &str) -> (String, schemars::Schema) {
    use hybridnav_protocol as p;
    let schema = match kind {
        "hello" => json_schema::<p::Hello>(),
        "heartbeat" => json_schema::<p::Heartbeat>(),
        "telemetry" => json_schema::<p::Telemetry>(),
        "trigger" => json_schema::<p::Trigger>(),
        "outcome" => json_schema::<p::Outcome>(),
        "horizon" => json_schema::<p::Horizon>(),
        _ => json_schema::<p::Advice>(),
    };
    let mut name = kind.to_string();
    if let Some(c) = name.get_mut(0..1) {
        c.make_ascii_uppercase();
    }
    (format!("hybridnav.{name}"), schema)
}

/// A decoded topic as a capture (and the live view) carries it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodedChannel {
    /// The topic, e.g. `/mcu/telemetry`.
    pub topic: &'static str,
    /// The schema name, e.g. `hybridnav.Telemetry`.
    pub schema_name: String,
    /// The JSON Schema of its messages.
    pub schema: Vec<u8>,
}

/// Every decoded topic, in [`DECODED_TOPICS`] order, with its schema.
pub fn decoded_channels() -> Result<Vec<DecodedChannel>, CaptureError> {
    DECODED_TOPICS
        .iter()
        .map(|(kind, topic)| {
            let (schema_name, schema) = decoded_schema(kind);
            let schema = serde_json::to_vec(&schema).map_err(CaptureError::Json)?;
            Ok(DecodedChannel { topic, schema_name, schema })
        })
        .collect()
}

/// A decoded message as its topic carries it: the topic and the message's
/// own fields as JSON (not wrapped in its kind).
pub fn decoded_message(m: &Message) -> Result<(&'static str, Vec<u8>), CaptureError> {
    Ok((decoded_topic(m), decoded_json(m).map_err(CaptureError::Json)?))
}

/// The body of a decoded message as its topic carries it: the message's own
/// fields (not wrapped in its kind).
fn decoded_json(m: &Message) -> Result<Vec<u8>, serde_json::Error> {
    match m {
        Message::Hello(x) => serde_json::to_vec(x),
        Message::Heartbeat(x) => serde_json::to_vec(x),
        Message::Telemetry(x) => serde_json::to_vec(x),
        Message::Trigger(x) => serde_json::to_vec(x),
        Message::Advice(x) => serde_json::to_vec(x),
        Message::Outcome(x) => serde_json::to_vec(x),
        Message::Horizon(x) => serde_json::to_vec(x),
    }
}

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
    /// A message or schema could not be written as JSON.
    #[error("json: {0}")]
    Json(serde_json::Error),
    /// Damaged so that no raw record could be read at all.
    #[error("{path}: no readable record ({why})")]
    Unreadable {
        /// The file.
        path: String,
        /// The first damage.
        why: String,
    },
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

/// A file to attach to a capture.
#[derive(Debug, Clone)]
struct Attached {
    name: String,
    media_type: String,
    data: Vec<u8>,
    t_ns: u64,
}

/// What a channel is: enough to register it again in the same order.
#[derive(Debug, Clone)]
struct ChannelSpec {
    topic: String,
    encoding: &'static str,
    /// Schema name and data (`jsonschema`), or none (raw bytes).
    schema: Option<(String, Vec<u8>)>,
    meta: BTreeMap<String, String>,
}

/// The channels of a capture, as registered in a writer, in order: the two
/// raw ones, the decoded ones in [`DECODED_TOPICS`] order, then any added
/// on first use (the simulator's Foxglove topics).
struct Channels {
    specs: Vec<ChannelSpec>,
    ids: Vec<u16>,
}

impl Channels {
    /// The raw channels (with `meta`) and the decoded ones (with their schemas).
    fn base(meta: &BTreeMap<String, String>) -> Result<Vec<ChannelSpec>, CaptureError> {
        let mut specs: Vec<ChannelSpec> = [TOPIC_MCU_TO_PI, TOPIC_PI_TO_MCU]
            .into_iter()
            .map(|t| ChannelSpec { topic: t.into(), encoding: RAW_ENCODING, schema: None, meta: meta.clone() })
            .collect();
        for c in decoded_channels()? {
            let schema = Some((c.schema_name, c.schema));
            specs.push(ChannelSpec { topic: c.topic.into(), encoding: "json", schema, meta: BTreeMap::new() });
        }
        Ok(specs)
    }

    /// Registers `specs` in `writer`, in order.
    fn register<W: std::io::Write + std::io::Seek>(
        writer: &mut mcap::Writer<W>,
        specs: Vec<ChannelSpec>,
    ) -> Result<Channels, CaptureError> {
        let mut c = Channels { specs: Vec::new(), ids: Vec::new() };
        for spec in specs {
            c.add(writer, spec)?;
        }
        Ok(c)
    }

    /// Registers one more channel; its id.
    fn add<W: std::io::Write + std::io::Seek>(
        &mut self,
        writer: &mut mcap::Writer<W>,
        spec: ChannelSpec,
    ) -> Result<u16, CaptureError> {
        let schema_id = match &spec.schema {
            Some((name, data)) => writer.add_schema(name, "jsonschema", data)?,
            None => 0,
        };
        let id = writer.add_channel(schema_id, &spec.topic, spec.encoding, &spec.meta)?;
        self.specs.push(spec);
        self.ids.push(id);
        Ok(id)
    }

    /// The channel of `topic` in this writer.
    fn of(&self, topic: &str) -> Option<u16> {
        self.specs.iter().position(|s| s.topic == topic).map(|i| self.ids[i])
    }
}

/// Writes a capture.
pub struct CaptureWriter {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    channels: Channels,
    meta: BTreeMap<String, String>,
    attached: Vec<Attached>,
    seq: u32,
}

impl CaptureWriter {
    /// Creates `path`. `recorder` names the writer (e.g. `loadgen sim`);
    /// `extra` is added to the run's metadata.
    pub fn create(path: &Path, recorder: &str, extra: &[(&str, String)]) -> Result<Self, CaptureError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|source| CaptureError::Io { path: dir.display().to_string(), source })?;
        }
        let file =
            File::create(path).map_err(|source| CaptureError::Io { path: path.display().to_string(), source })?;
        let mut writer = Self::options().use_chunks(false).create(BufWriter::new(file))?;
        let mut meta = BTreeMap::new();
        meta.insert("protocol_version".to_string(), PROTOCOL_VERSION.to_string());
        meta.insert("recorder".to_string(), recorder.to_string());
        meta.insert("hybridnav_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
        for (k, v) in extra {
            meta.insert((*k).to_string(), v.clone());
        }
        let channels = Channels::register(&mut writer, Channels::base(&meta)?)?;
        writer.write_metadata(&Metadata { name: RUN_METADATA.into(), metadata: meta.clone() })?;
        Ok(Self { writer, path: path.to_path_buf(), channels, meta, attached: Vec::new(), seq: 0 })
    }

    fn options() -> mcap::WriteOptions {
        mcap::WriteOptions::new().profile("hybridnav").library(concat!("hybridnav-capture ", env!("CARGO_PKG_VERSION")))
    }

    fn put(&mut self, channel_id: u16, t_ns: u64, data: &[u8]) -> Result<(), CaptureError> {
        self.seq = self.seq.wrapping_add(1);
        let h = MessageHeader { channel_id, sequence: self.seq, log_time: t_ns, publish_time: t_ns };
        self.writer.write_to_known_channel(&h, data)?;
        Ok(())
    }

    /// Records raw bytes.
    pub fn raw(&mut self, d: Direction, t_ns: u64, bytes: &[u8]) -> Result<(), CaptureError> {
        self.put(self.channels.ids[d as usize], t_ns, bytes)
    }

    /// Records a decoded message as JSON on its kind's topic (the topic says
    /// the direction: advice goes Pi → MCU, the rest MCU → Pi).
    pub fn decoded(&mut self, t_ns: u64, msg: &Message) -> Result<(), CaptureError> {
        let (topic, json) = decoded_message(msg)?;
        let channel = self.channels.of(topic).unwrap_or(self.channels.ids[2]);
        self.put(channel, t_ns, &json)
    }

    /// Records a Foxglove well-known message (its channel registered with its
    /// schema on first use; see [`foxglove`]).
    pub fn encoded(&mut self, t_ns: u64, e: &foxglove::Encoded) -> Result<(), CaptureError> {
        let channel = match self.channels.of(e.topic) {
            Some(id) => id,
            None => {
                let spec = ChannelSpec {
                    topic: e.topic.into(),
                    encoding: "json",
                    schema: Some((e.schema_name.into(), (e.schema)())),
                    meta: BTreeMap::new(),
                };
                self.channels.add(&mut self.writer, spec)?
            }
        };
        self.put(channel, t_ns, &e.json)
    }

    /// Attaches a file (e.g. the map the run drove on) under `name`.
    pub fn attach(&mut self, name: &str, media_type: &str, t_ns: u64, data: Vec<u8>) -> Result<(), CaptureError> {
        let a = Attached { name: name.into(), media_type: media_type.into(), data, t_ns };
        self.writer.attach(&attachment(&a))?;
        self.attached.push(a);
        Ok(())
    }

    /// Pushes buffered records to the file (they stay readable after a crash).
    pub fn flush(&mut self) -> Result<(), CaptureError> {
        self.writer.flush()?;
        Ok(())
    }

    /// Writes the footer and closes the file, then rewrites it as indexed,
    /// zstd-compressed chunks (see the crate docs). Should the rewrite fail,
    /// the unchunked file stays, whole, and the error says why.
    pub fn finish(mut self) -> Result<(), CaptureError> {
        self.writer.finish()?;
        drop(self.writer);
        compact(&self.path, &self.meta, self.channels.specs, &self.attached)
    }
}

fn attachment(a: &Attached) -> mcap::Attachment<'_> {
    mcap::Attachment {
        log_time: a.t_ns,
        create_time: a.t_ns,
        name: a.name.clone(),
        media_type: a.media_type.clone(),
        data: std::borrow::Cow::Borrowed(&a.data),
    }
}

/// Rewrites the closed capture at `path` as indexed zstd chunks: the same
/// channels, schemas, messages (in file order), metadata and attachments.
fn compact(
    path: &Path,
    meta: &BTreeMap<String, String>,
    specs: Vec<ChannelSpec>,
    attached: &[Attached],
) -> Result<(), CaptureError> {
    let io = |p: &Path| {
        let p = p.display().to_string();
        move |source| CaptureError::Io { path: p, source }
    };
    let buf = std::fs::read(path).map_err(io(path))?;
    let tmp = path.with_extension("mcap.compacting");
    let file = File::create(&tmp).map_err(io(&tmp))?;
    let mut w = CaptureWriter::options()
        .use_chunks(true)
        .chunk_size(Some(CHUNK_SIZE))
        .compression(Some(mcap::Compression::Zstd))
        .create(BufWriter::new(file))?;
    let channels = Channels::register(&mut w, specs)?;
    w.write_metadata(&Metadata { name: RUN_METADATA.into(), metadata: meta.clone() })?;
    for a in attached {
        w.attach(&attachment(a))?;
    }
    for m in mcap::MessageStream::new(&buf)? {
        let m = m?;
        let Some(channel_id) = channels.of(&m.channel.topic) else { continue };
        let h = MessageHeader { channel_id, sequence: m.sequence, log_time: m.log_time, publish_time: m.publish_time };
        w.write_to_known_channel(&h, &m.data)?;
    }
    w.finish()?;
    drop(w);
    std::fs::rename(&tmp, path).map_err(io(path))
}

/// What a capture holds.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Capture {
    /// Raw records of both directions, in file order.
    pub records: Vec<Record>,
    /// Metadata of the raw channels.
    pub metadata: BTreeMap<String, String>,
    /// The first damage met in the file (truncated, a corrupt record or
    /// chunk), in words with its byte offset; `None` when whole. The records
    /// above are every intact one, before and after it.
    pub damaged: Option<String>,
    /// What the damage cost: regions skipped, bytes, chunks and messages dropped.
    pub damage: Damage,
    /// Messages read per topic, every topic (raw and decoded).
    pub topics: BTreeMap<String, u64>,
    /// The schema of every topic that had a message (`None`: schemaless, as
    /// the raw channels are).
    pub schemas: BTreeMap<String, Option<SchemaInfo>>,
}

/// A channel's schema as the file holds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchemaInfo {
    /// Its name, e.g. `hybridnav.Telemetry`.
    pub name: String,
    /// Its encoding, e.g. `jsonschema`.
    pub encoding: String,
    /// The schema itself.
    pub data: Vec<u8>,
}

impl Capture {
    /// The records of one direction.
    pub fn direction(&self, d: Direction) -> impl Iterator<Item = &Record> {
        self.records.iter().filter(move |r| r.direction == d)
    }
}

/// Nanoseconds since the Unix epoch, now.
pub fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hybridnav_protocol::{FIRMWARE_VERSION, Heartbeat, McuCounters, encode_to_vec};

    fn heartbeat() -> Message {
        Message::Heartbeat(Heartbeat { firmware: FIRMWARE_VERSION, uptime_ms: 5, counters: McuCounters::default() })
    }

    #[test]
    fn raw_records_round_trip_byte_exact_with_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.mcap");
        let hb = heartbeat();
        let frame = encode_to_vec(&hb).unwrap();
        let mut w = CaptureWriter::create(&path, "test", &[("method", "q".into())]).unwrap();
        w.raw(Direction::McuToPi, 10, &frame).unwrap();
        w.decoded(10, &hb).unwrap();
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

    fn telemetry() -> Message {
        Message::Telemetry(hybridnav_protocol::Telemetry {
            seq: 3,
            t_us: 30_000,
            distances_mm: [400, 1200, 2000],
            state: 7,
            action: hybridnav_protocol::Action::Left,
            reward: -0.5,
            q: [0.1, 0.2, 0.3, 0.4],
            epsilon: 0.2,
            alpha: 0.1,
            speed: 0.7,
            episode: 1,
            step: 3,
            flags: 0,
        })
    }

    /// The field names a JSON Schema declares at its top level.
    fn schema_fields(data: &[u8]) -> Vec<String> {
        let v: serde_json::Value = serde_json::from_slice(data).unwrap();
        v["properties"].as_object().map(|o| o.keys().cloned().collect()).unwrap_or_default()
    }

    #[test]
    fn decoded_messages_go_to_their_kinds_topic_with_a_schema_that_names_their_fields() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.mcap");
        let hb = heartbeat();
        let advice = Message::Advice(hybridnav_protocol::Advice { advice_id: 4, ttl_ms: 500, ..Default::default() });
        let mut w = CaptureWriter::create(&path, "test", &[]).unwrap();
        for (i, m) in [&hb, &telemetry(), &advice].into_iter().enumerate() {
            w.raw(Direction::McuToPi, i as u64, &encode_to_vec(m).unwrap()).unwrap();
            w.decoded(i as u64, m).unwrap();
        }
        w.finish().unwrap();
        let c = read(&path).unwrap();
        for topic in ["/mcu/heartbeat", "/mcu/telemetry", "/pi/advice"] {
            assert_eq!(c.topics.get(topic), Some(&1), "{:?}", c.topics);
        }
        assert_eq!(c.schemas[TOPIC_MCU_TO_PI], None, "the raw channel carries bytes");
        let tel = c.schemas["/mcu/telemetry"].as_ref().expect("a schema");
        assert_eq!((tel.name.as_str(), tel.encoding.as_str()), ("hybridnav.Telemetry", "jsonschema"));
        let fields = schema_fields(&tel.data);
        for f in ["distances_mm", "q", "epsilon", "action", "flags"] {
            assert!(fields.iter().any(|x| x == f), "{f} not in {fields:?}");
        }
        assert!(schema_fields(&c.schemas["/pi/advice"].as_ref().unwrap().data).iter().any(|f| f == "actions"));
        // Inlined: no reference for a viewer to resolve (Foxglove resolves none).
        for (topic, s) in &c.schemas {
            let text = s.as_ref().map(|s| String::from_utf8_lossy(&s.data).into_owned()).unwrap_or_default();
            assert!(!text.contains("$ref"), "{topic}: {text}");
        }
        // The message is the struct's own fields, which the schema names.
        let buf = std::fs::read(&path).unwrap();
        let m =
            mcap::MessageStream::new(&buf).unwrap().map(Result::unwrap).find(|m| m.channel.topic == "/mcu/telemetry");
        let v: serde_json::Value = serde_json::from_slice(&m.unwrap().data).unwrap();
        assert_eq!(v["distances_mm"][0], 400);
        assert!(v.as_object().unwrap().keys().all(|k| fields.contains(k)), "{v}");
    }

    #[test]
    fn a_finished_capture_is_indexed_zstd_chunks_with_the_run_and_its_attachments() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.mcap");
        let mut w = CaptureWriter::create(&path, "test", &[("method", "q".into())]).unwrap();
        w.attach("barn_1.yaml", "application/yaml", 0, b"resolution: 0.15\n".to_vec()).unwrap();
        for i in 0..200u64 {
            w.raw(Direction::McuToPi, 1000 + i, &encode_to_vec(&telemetry()).unwrap()).unwrap();
            w.decoded(1000 + i, &telemetry()).unwrap();
        }
        w.finish().unwrap();
        let buf = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&buf).unwrap().expect("a summary");
        assert!(!summary.chunk_indexes.is_empty(), "chunked");
        assert!(summary.chunk_indexes.iter().all(|c| c.compression == "zstd"));
        assert!(summary.stats.as_ref().is_some_and(|s| s.message_count == 400));
        let run = summary.metadata_indexes.iter().find(|m| m.name == RUN_METADATA).expect("the run's record");
        let run = mcap::read::metadata(&buf, run).unwrap();
        assert_eq!(run.metadata.get("method").map(String::as_str), Some("q"));
        assert_eq!(run.metadata.get("recorder").map(String::as_str), Some("test"));
        let att = summary.attachment_indexes.iter().find(|a| a.name == "barn_1.yaml").expect("the attachment");
        assert_eq!(&*mcap::read::attachment(&buf, att).unwrap().data, b"resolution: 0.15\n");
        // And the raw records read back as written.
        let c = read(&path).unwrap();
        assert_eq!(c.records.len(), 200);
        assert!(c.records.iter().enumerate().all(|(i, r)| r.t_ns == 1000 + i as u64));
        assert!(!dir.path().join("c.mcap.compacting").exists());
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
