//! Reading a capture that may be damaged: every intact record is kept, every
//! damaged region is skipped and counted.
//!
//! Why by hand: the `mcap` crate's readers stop at the first error (a bad
//! length, a chunk whose CRC fails), so one flipped byte near the start of a
//! file would lose everything after it. MCAP's top-level framing is trivial
//! (an opcode, a little-endian `u64` length, the body), so this module walks
//! it itself, and leaves parsing each record to [`mcap::parse_record`]. A chunk
//! is decompressed here too (zstd, bounded by the size its header states) and
//! its CRC checked before any of its records is parsed: the crate's chunk
//! reader trusts the lengths inside a chunk before the CRC is known, and a
//! damaged one makes it abort the process ("capacity overflow" — found by the
//! property test below). After damage it resynchronises on the next offset where a
//! record frames, parses and checks out — a chunk whose CRC holds, a message
//! on a channel already known, a schema or a channel — the same idea as the
//! `mcap recover` CLI command. A chunk that fails its CRC is dropped whole:
//! none of its records can be trusted.
//!
//! The schemas and channels of the file's summary (when its footer survived)
//! are known from the start, so messages after a damaged first chunk still
//! find their channel.

use crate::{Capture, CaptureError, Direction, Record, SchemaInfo, TOPIC_MCU_TO_PI, TOPIC_PI_TO_MCU};
use mcap::records::{Record as McapRecord, op};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

/// What a damaged file cost, beside [`Capture::damaged`] (the first damage, in words).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Damage {
    /// Damaged regions skipped over (one per resynchronisation, or a truncated end).
    pub regions: u64,
    /// Bytes of the file inside those regions.
    pub bytes_skipped: u64,
    /// Chunks dropped whole: their record did not parse, decompress or pass its CRC.
    pub chunks_dropped: u64,
    /// Messages on a channel whose record was lost, dropped.
    pub orphan_messages: u64,
}

impl Damage {
    /// Whether anything was lost.
    pub fn any(&self) -> bool {
        *self != Damage::default()
    }
}

/// The length of a record's opcode and length prefix.
const PREFIX: usize = 9;

/// A channel as far as reading needs it.
struct Channel {
    topic: String,
    schema: Option<Arc<SchemaInfo>>,
    metadata: BTreeMap<String, String>,
}

/// The walk's state: channels and schemas seen so far, and what is kept.
struct Walk {
    schemas: HashMap<u16, Arc<SchemaInfo>>,
    channels: HashMap<u16, Channel>,
    cap: Capture,
    seen_raw: bool,
    header_seen: bool,
}

/// What to do after a record.
enum Flow {
    Next,
    End,
}

/// A top-level record framed at `at`: its opcode, its body and where the next begins.
fn frame(buf: &[u8], at: usize) -> Option<(u8, &[u8], usize)> {
    let prefix = buf.get(at..at.checked_add(PREFIX)?)?;
    let len: [u8; 8] = prefix[1..].try_into().ok()?;
    let len = usize::try_from(u64::from_le_bytes(len)).ok()?;
    let end = (at + PREFIX).checked_add(len)?;
    Some((prefix[0], buf.get(at + PREFIX..end)?, end))
}

impl Walk {
    fn new() -> Self {
        Walk {
            schemas: HashMap::new(),
            channels: HashMap::new(),
            cap: Capture::default(),
            seen_raw: false,
            header_seen: false,
        }
    }

    /// Seeds the channels and schemas from the file's summary, if it has one that reads.
    fn seed_from_summary(&mut self, buf: &[u8]) {
        let Ok(Some(summary)) = mcap::Summary::read(buf) else { return };
        for (id, s) in &summary.schemas {
            self.schemas.insert(
                *id,
                Arc::new(SchemaInfo { name: s.name.clone(), encoding: s.encoding.clone(), data: s.data.to_vec() }),
            );
        }
        for (id, c) in &summary.channels {
            let schema = c.schema.as_ref().and_then(|s| self.schemas.get(&s.id).cloned());
            self.channels.insert(*id, Channel { topic: c.topic.clone(), schema, metadata: c.metadata.clone() });
        }
    }

    /// Takes one record (top-level or from a chunk).
    fn record(&mut self, rec: McapRecord<'_>) -> Result<Flow, String> {
        match rec {
            McapRecord::Schema { header, data } => {
                let s = SchemaInfo { name: header.name, encoding: header.encoding, data: data.into_owned() };
                self.schemas.insert(header.id, Arc::new(s));
            }
            McapRecord::Channel(c) => {
                let schema = match c.schema_id {
                    0 => None,
                    id => Some(
                        self.schemas.get(&id).cloned().ok_or(format!("channel {} names unknown schema {id}", c.id))?,
                    ),
                };
                self.channels.insert(c.id, Channel { topic: c.topic, schema, metadata: c.metadata });
            }
            McapRecord::Message { header, data } => self.message(header.channel_id, header.log_time, &data),
            McapRecord::Chunk { header, data } => self.chunk(header, &data)?,
            McapRecord::DataEnd(_) | McapRecord::Footer(_) => return Ok(Flow::End),
            // A header only opens the file; an unknown opcode here is a damaged one.
            McapRecord::Header(_) if self.header_seen => return Err("a second header".into()),
            McapRecord::Header(_) => self.header_seen = true,
            McapRecord::Unknown { opcode, .. } => return Err(format!("unknown opcode {opcode:#04x}")),
            _ => {}
        }
        Ok(Flow::Next)
    }

    fn message(&mut self, channel_id: u16, log_time: u64, data: &[u8]) {
        let Some(ch) = self.channels.get(&channel_id) else {
            self.cap.damage.orphan_messages += 1;
            return;
        };
        *self.cap.topics.entry(ch.topic.clone()).or_default() += 1;
        self.cap.schemas.entry(ch.topic.clone()).or_insert_with(|| ch.schema.as_deref().cloned());
        let direction = match ch.topic.as_str() {
            TOPIC_MCU_TO_PI => Direction::McuToPi,
            TOPIC_PI_TO_MCU => Direction::PiToMcu,
            _ => return,
        };
        if !self.seen_raw {
            self.cap.metadata = ch.metadata.clone();
            self.seen_raw = true;
        }
        self.cap.records.push(Record { direction, t_ns: log_time, bytes: data.to_vec() });
    }

    /// A chunk's records, all or none: they are decoded first and taken only
    /// if the whole chunk decompresses and its CRC holds.
    fn chunk(&mut self, header: mcap::records::ChunkHeader, data: &[u8]) -> Result<(), String> {
        let records = decode_chunk(header, data)?;
        for r in records {
            // A chunk holds no data end; its own records cannot end the walk.
            self.record(r)?;
        }
        Ok(())
    }

    /// Whether a record framed at `at` is a trustworthy place to resume.
    fn resumes_at(&self, buf: &[u8], at: usize) -> bool {
        let Ok((opcode, body, _)) = checked_frame(buf, at) else { return false };
        if !matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE | op::CHUNK | op::DATA_END) {
            return false;
        }
        match mcap::parse_record(opcode, body) {
            Ok(McapRecord::Chunk { header, data }) => decode_chunk(header, &data).is_ok(),
            Ok(McapRecord::Message { header, .. }) => self.channels.contains_key(&header.channel_id),
            Ok(McapRecord::Channel(c)) => c.schema_id == 0 || self.schemas.contains_key(&c.schema_id),
            Ok(McapRecord::DataEnd(_)) => body.len() == 4,
            Ok(McapRecord::Schema { header, .. }) => header.id != 0 && !header.name.is_empty(),
            _ => false,
        }
    }

    /// Notes a damaged region at byte `at`.
    fn damaged(&mut self, at: usize, why: String) {
        self.cap.damage.regions += 1;
        self.cap.damaged.get_or_insert_with(|| format!("byte {at}: {why}"));
    }

    /// The first offset after `from` where the walk can resume (the end of the buffer if none).
    fn resync(&self, buf: &[u8], from: usize) -> usize {
        (from..buf.len()).find(|&at| self.resumes_at(buf, at)).unwrap_or(buf.len())
    }
}

/// A record framed at `at` whose length can be believed. A chunk's is checked
/// against its own sizes and CRC when it is decoded (and a message index only
/// points into the chunk before it); any other record has no check of its
/// own, so its end must be followed by two records that frame with known
/// opcodes — a damaged length almost never lands on such a place twice. (A
/// damaged length thus costs the two records before it too.)
fn checked_frame(buf: &[u8], at: usize) -> Result<(u8, &[u8], usize), String> {
    let (opcode, body, next) = frame(buf, at).ok_or("a record runs past the end of the file (truncated?)")?;
    // The two records that end the walk must be what they say: a data end is
    // 4 bytes; a footer is 20, and the closing magic follows it.
    let ends = match opcode {
        op::DATA_END => body.len() == 4,
        op::FOOTER => body.len() == 20 && buf[next..] == *mcap::MAGIC,
        _ => true,
    };
    if !ends {
        return Err(format!("a damaged record claims to end the data (opcode {opcode:#04x})"));
    }
    if matches!(opcode, op::CHUNK | op::MESSAGE_INDEX) || ends_on_records(buf, next, 2) {
        Ok((opcode, body, next))
    } else {
        Err(format!("a record's length is damaged (opcode {opcode:#04x})"))
    }
}

/// Whether `at` is the end of the file, its closing magic, or the start of
/// `depth` records in a row that frame with known opcodes (or reach the end).
fn ends_on_records(buf: &[u8], at: usize, depth: u32) -> bool {
    at == buf.len()
        || buf[at..] == *mcap::MAGIC
        || depth == 0
        || frame(buf, at).is_some_and(|(opcode, _, next)| {
            (op::HEADER..=op::DATA_END).contains(&opcode) && ends_on_records(buf, next, depth - 1)
        })
}

/// The most a chunk may inflate to: far above what a writer makes (ours: 64
/// KiB), far below what a damaged size field claims.
const MAX_CHUNK: u64 = 256 << 20;

fn decode_chunk(header: mcap::records::ChunkHeader, data: &[u8]) -> Result<Vec<McapRecord<'static>>, String> {
    if header.compressed_size != data.len() as u64 || header.uncompressed_size > MAX_CHUNK {
        return Err(format!(
            "a chunk's sizes are damaged ({} compressed in {} bytes, {} uncompressed)",
            header.compressed_size,
            data.len(),
            header.uncompressed_size
        ));
    }
    let plain = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, header.uncompressed_size as usize)
            .map_err(|e| format!("a chunk does not decompress: {e}"))?,
        other => return Err(format!("a chunk compressed with {other:?}, which this reader does not read")),
    };
    if plain.len() as u64 != header.uncompressed_size {
        return Err(format!("a chunk inflates to {} bytes, not {}", plain.len(), header.uncompressed_size));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&plain) != header.uncompressed_crc {
        return Err("a chunk fails its CRC".into());
    }
    // Its records, framed as the file's are; the CRC held, so a failure here
    // is a writer's fault, and the chunk is dropped all the same.
    let mut records = Vec::new();
    let mut at = 0;
    while at < plain.len() {
        let (opcode, body, next) = frame(&plain, at).ok_or("a record in a chunk runs past its end")?;
        records.push(mcap::parse_record(opcode, body).map_err(|e| e.to_string())?.into_owned());
        at = next;
    }
    Ok(records)
}

/// Reads the raw records of a capture. A missing footer is tolerated (a
/// recorder that crashed); so is damage anywhere — a truncated file, a
/// flipped byte, a chunk that fails its CRC, a lost channel record: every
/// intact record before and after it is kept, the first damage is described
/// in [`Capture::damaged`] and what it cost is counted in [`Capture::damage`].
/// A file with no readable raw record at all is an error.
pub fn read(path: &Path) -> Result<Capture, CaptureError> {
    let name = path.display().to_string();
    let buf = std::fs::read(path).map_err(|source| CaptureError::Io { path: name.clone(), source })?;
    let mut walk = Walk::new();
    walk.seed_from_summary(&buf);
    let mut at = mcap::MAGIC.len();
    if !buf.starts_with(mcap::MAGIC) {
        at = walk.resync(&buf, 0);
        walk.damaged(0, "no MCAP magic at the start".into());
        walk.cap.damage.bytes_skipped += at as u64;
    }
    while at < buf.len() {
        // A finished file ends with its footer's magic after the data end.
        if buf.len() - at == mcap::MAGIC.len() && buf[at..] == *mcap::MAGIC {
            break;
        }
        let outcome = match checked_frame(&buf, at) {
            Ok((opcode, body, next)) => match mcap::parse_record(opcode, body) {
                Ok(rec) => walk.record(rec).map(|flow| (flow, next)),
                Err(e) => Err(e.to_string()),
            },
            Err(why) => Err(why),
        };
        match outcome {
            Ok((Flow::Next, next)) => at = next,
            Ok((Flow::End, _)) => break,
            Err(why) => {
                // Whatever failed — the framing, the record, a chunk's CRC — the
                // bytes from here on are suspect up to the next record that checks out.
                if buf.get(at) == Some(&op::CHUNK) {
                    walk.cap.damage.chunks_dropped += 1;
                }
                let next = walk.resync(&buf, at + 1);
                walk.damaged(at, why);
                walk.cap.damage.bytes_skipped += (next - at) as u64;
                at = next;
            }
        }
    }
    if !walk.seen_raw {
        return Err(match walk.cap.damaged {
            Some(why) => CaptureError::Unreadable { path: name, why },
            None => CaptureError::NotACapture(name),
        });
    }
    Ok(walk.cap)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CaptureWriter;
    use proptest::prelude::*;

    const N: u64 = 20_000;

    /// Record `i`'s bytes: its index in digits, so that a kept record says which it was.
    fn bytes(i: u64) -> Vec<u8> {
        format!("{i:06}").into_bytes()
    }

    fn index(r: &Record) -> u64 {
        std::str::from_utf8(&r.bytes).ok().and_then(|s| s.parse().ok()).unwrap_or(u64::MAX)
    }

    /// The same N records unchunked (as while recording) and chunked (finished).
    fn layouts() -> (Vec<u8>, Vec<u8>) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.mcap");
        let mut w = CaptureWriter::create(&path, "test", &[]).unwrap();
        for i in 0..N {
            w.raw(Direction::McuToPi, 1000 + i, &bytes(i)).unwrap();
        }
        w.flush().unwrap();
        let unchunked = std::fs::read(&path).unwrap();
        w.finish().unwrap();
        (unchunked, std::fs::read(&path).unwrap())
    }

    fn read_bytes(file: &[u8]) -> Result<Capture, CaptureError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.mcap");
        std::fs::write(&path, file).unwrap();
        read(&path)
    }

    /// Where record `i`'s message record starts in the unchunked layout.
    fn record_start(file: &[u8], i: u64) -> usize {
        let data = file.windows(6).position(|w| w == bytes(i).as_slice()).unwrap();
        data - PREFIX - 22 // opcode and length, then channel, sequence, two times
    }

    /// Offsets of the chunk records of a finished file.
    fn chunk_starts(file: &[u8]) -> Vec<usize> {
        let mut at = mcap::MAGIC.len();
        let mut chunks = Vec::new();
        while let Some((opcode, _, next)) = frame(file, at) {
            if opcode == op::CHUNK {
                chunks.push(at);
            }
            if opcode == op::DATA_END {
                break;
            }
            at = next;
        }
        chunks
    }

    #[test]
    fn a_truncated_capture_keeps_every_record_before_the_damage() {
        let (unchunked, chunked) = layouts();
        assert!(read_bytes(&chunked).unwrap().damaged.is_none());
        for whole in [unchunked, chunked] {
            // Cut in the middle of the records: the ones before the cut survive.
            let c = read_bytes(&whole[..whole.len() / 2]).unwrap();
            assert!(c.damaged.is_some(), "the cut is reported");
            let kept = c.records.len() as u64;
            assert!(kept > N / 4 && kept < N, "{kept}");
            assert!(c.records.iter().enumerate().all(|(i, r)| r.bytes == bytes(i as u64)));
            // Nothing readable at all is an error, not an empty capture.
            assert!(read_bytes(&whole[..40]).is_err());
        }
    }

    #[test]
    fn a_damaged_magic_is_one_region_and_costs_no_record() {
        let (_, mut file) = layouts();
        file[1] = b'X';
        let c = read_bytes(&file).unwrap();
        assert_eq!(c.records.len() as u64, N);
        assert_eq!(c.damage.regions, 1, "{:?}", c.damage);
        assert!(c.damaged.as_deref().is_some_and(|d| d.contains("magic")), "{:?}", c.damaged);
    }

    #[test]
    fn a_broken_length_costs_three_records_and_reading_goes_on() {
        let (mut file, _) = layouts();
        let at = record_start(&file, N / 2);
        assert_eq!(file[at], op::MESSAGE);
        file[at + 1..at + PREFIX].fill(0xff);
        let c = read_bytes(&file).unwrap();
        let kept: Vec<u64> = c.records.iter().map(index).collect();
        // It and the two before it, whose ends the walk could not confirm.
        assert_eq!(kept, (0..N).filter(|&i| !(N / 2 - 2..=N / 2).contains(&i)).collect::<Vec<_>>());
        assert_eq!(c.damage.regions, 1, "{:?}", c.damage);
        assert!(c.damage.bytes_skipped > 0);
        // Named at the record before the broken one.
        let named: usize =
            c.damaged.as_deref().and_then(|d| d.strip_prefix("byte ")?.split(':').next()?.parse().ok()).unwrap();
        assert!(named < at && named + 128 > at, "{:?} (broken at {at})", c.damaged);
    }

    #[test]
    fn a_chunk_that_fails_its_crc_is_dropped_whole_and_the_next_ones_read() {
        let (_, finished) = layouts();
        let chunks = chunk_starts(&finished);
        assert!(chunks.len() >= 8, "{} chunks", chunks.len());
        // One flipped byte in the compressed data of the first chunk, and a
        // broken length on the fourth: both lost, every other chunk kept.
        let mut file = finished.clone();
        let (_, body, _) = frame(&file, chunks[0]).unwrap();
        let middle = chunks[0] + PREFIX + body.len() / 2;
        // The first chunk holds the schemas and channels (and maybe records).
        file[middle] ^= 0x40;
        file[chunks[3] + 1..chunks[3] + PREFIX].fill(0xff);
        let whole = read_bytes(&finished).unwrap();
        assert!(!whole.damage.any() && whole.damaged.is_none());
        let c = read_bytes(&file).unwrap();
        assert_eq!(c.damage.chunks_dropped, 2, "{:?}", c.damage);
        let kept: Vec<u64> = c.records.iter().map(index).collect();
        let lost = N as usize - kept.len();
        assert!(lost > 0 && lost < 2 * 2_000, "lost {lost} records");
        // In order, each one intact, nothing after the damage lost: the last
        // record is there.
        assert!(kept.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(kept.last(), Some(&(N - 1)));
        // The channels came from the summary: the raw channel's metadata is known.
        assert_eq!(c.metadata, whole.metadata);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

        /// Bytes overwritten anywhere never panic the reader; in a finished
        /// file no damaged record gets through (chunk CRCs), and each hit
        /// costs at most two chunks.
        #[test]
        fn damage_anywhere_keeps_the_intact_records(hits in proptest::collection::vec((0.0f64..1.0, any::<u8>()), 1..6)) {
            let (unchunked, chunked) = layouts();
            for (layout, whole) in [("unchunked", unchunked), ("chunked", chunked)] {
                let mut file = whole.clone();
                for (at, b) in &hits {
                    let i = (at * file.len() as f64) as usize;
                    file[i] = *b;
                }
                let Ok(c) = read_bytes(&file) else { continue };
                let kept: Vec<u64> = c.records.iter().map(index).collect();
                if layout == "chunked" {
                    prop_assert!(kept.windows(2).all(|w| w[0] < w[1]), "a damaged record got through");
                    prop_assert!(kept.iter().all(|&i| i < N));
                    prop_assert!(kept.len() as u64 + 2 * 2_000 * hits.len() as u64 >= N, "{layout}: kept {}", kept.len());
                }
                // Without chunks a hit in a record's data reaches the replay
                // (serial-ingress's CRC catches it); one in its length costs it
                // and the two before it — unless the new length lands on a
                // record boundary that checks out (records here are all 37
                // bytes, so a change by a multiple of 37 does): then the
                // records it spans are lost, at most 255·256/37 ≈ 1 800 for a
                // hit in the length's second byte (a third-byte hit runs past
                // the file). That is the layout without a CRC.
                if layout == "unchunked" && hits.iter().all(|(at, _)| *at > 0.01) {
                    prop_assert!(kept.len() as u64 + 1_800 * hits.len() as u64 >= N, "{layout}: kept {}", kept.len());
                }
            }
        }
    }
}
