//! A noisy wire for `loadgen replay --corrupt KIND=RATE,...`: the capture's
//! MCU → Pi frames damaged on the way, seeded and counted, so that a replay
//! shows the services surviving them (every intact frame ingested, every
//! intact trigger answered, every damaged frame counted by serial-ingress).
//!
//! | kind | per frame, with probability RATE | what serial-ingress sees |
//! |---|---|---|
//! | `garbage` | a run of 1–64 random non-zero bytes and a delimiter before it | one bad frame (COBS/CRC/length/postcard) |
//! | `overlong` | 2 000–6 000 bytes without a delimiter before it (the frame is swallowed) | one length error, the frame lost |
//! | `bitflip` | one bit flipped (never in a Trigger, so the triggers stay answerable, nor in a swallowed frame) | one or two bad frames (CRC-16 catches every single-bit error) |
//! | `empty` | 2–5 empty frames (lone delimiters) before it | nothing (legal, ignored) |
//! | `duplicate` | the frame sent twice | the frame twice |
//! | `all` | every kind above at this rate | |
//!
//! A damaged frame no longer decodes, so the replay's own accounting
//! (`frames_sent`, `triggers_sent`) counts only intact ones.

use crate::link::{decode, frames};
use anyhow::bail;
use hybridnav_protocol::Message;
use serde::Serialize;
use std::collections::BTreeMap;

/// The kinds of damage.
pub const KINDS: [&str; 5] = ["garbage", "overlong", "bitflip", "empty", "duplicate"];

/// Per-frame rates by kind.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Corruption {
    /// Rate by kind (only the kinds given).
    pub rates: BTreeMap<&'static str, f64>,
    /// Seed of the damage.
    pub seed: u64,
}

impl Corruption {
    /// Parses `KIND=RATE[,KIND=RATE...]` (`all=RATE` sets every kind).
    pub fn parse(spec: &str, seed: u64) -> anyhow::Result<Corruption> {
        let mut rates = BTreeMap::new();
        for part in spec.split(',').filter(|p| !p.trim().is_empty()) {
            let Some((k, v)) = part.split_once('=') else { bail!("--corrupt {part:?}: expected KIND=RATE") };
            let rate: f64 = v.trim().parse().map_err(|e| anyhow::anyhow!("--corrupt {part:?}: {e}"))?;
            if !(0.0..=1.0).contains(&rate) {
                bail!("--corrupt {part:?}: the rate must be in [0, 1]");
            }
            match k.trim() {
                "all" => KINDS.iter().for_each(|k| {
                    rates.insert(*k, rate);
                }),
                other => {
                    let Some(kind) = KINDS.iter().find(|k| **k == other) else {
                        bail!("--corrupt: unknown kind {other:?} (one of {}, all)", KINDS.join(", "))
                    };
                    rates.insert(*kind, rate);
                }
            }
        }
        Ok(Corruption { rates, seed })
    }
}

/// Applies a [`Corruption`] frame by frame, counting what it did.
pub struct Corruptor {
    c: Corruption,
    rng: oorandom::Rand64,
    /// Damage done, by kind.
    pub counts: BTreeMap<&'static str, u64>,
}

impl Corruptor {
    /// A corruptor seeded from the corruption's seed.
    pub fn new(c: Corruption) -> Corruptor {
        let rng = oorandom::Rand64::new(u128::from(c.seed) ^ 0xc0_44_07);
        Corruptor { c, rng, counts: BTreeMap::new() }
    }

    fn hit(&mut self, kind: &'static str) -> bool {
        let rate = self.c.rates.get(kind).copied().unwrap_or(0.0);
        let hit = rate > 0.0 && self.rng.rand_float() < rate;
        if hit {
            *self.counts.entry(kind).or_default() += 1;
        }
        hit
    }

    fn run(&mut self, n: usize) -> impl Iterator<Item = u8> + '_ {
        (0..n).map(|_| self.rng.rand_range(1..256) as u8)
    }

    /// The bytes of one capture record as the damaged wire carries them.
    pub fn apply(&mut self, bytes: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(bytes.len() + 16);
        for f in frames(bytes) {
            if self.hit("garbage") {
                let n = self.rng.rand_range(1..65) as usize;
                let run: Vec<u8> = self.run(n).collect();
                out.extend(run);
                out.push(0);
            }
            if self.hit("empty") {
                let n = self.rng.rand_range(2..6) as usize;
                out.extend(std::iter::repeat_n(0u8, n));
            }
            // Right before the frame, so that it is the frame the run swallows.
            let swallowed = self.hit("overlong");
            if swallowed {
                let n = self.rng.rand_range(2000..6001) as usize;
                let run: Vec<u8> = self.run(n).collect();
                out.extend(run);
            }
            let trigger = matches!(decode(f), Some(Message::Trigger(_)));
            let start = out.len();
            out.extend_from_slice(f);
            if !trigger && !swallowed && f.len() > 1 && self.hit("bitflip") {
                let i = start + self.rng.rand_range(0..(f.len() - 1) as u64) as usize;
                out[i] ^= 1 << self.rng.rand_range(0..8);
            }
            if self.hit("duplicate") {
                out.extend_from_within(start..);
            }
        }
        out
    }

    /// Damage serial-ingress must count as bad frames: garbage runs, overlong
    /// runs and flipped frames, one each at least.
    pub fn expected_bad_frames(&self) -> u64 {
        ["garbage", "overlong", "bitflip"].iter().map(|k| self.counts.get(k).copied().unwrap_or(0)).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hybridnav_protocol::{Decoder, encode_to_vec};

    fn frames_of(n: usize) -> Vec<Vec<u8>> {
        let mut ts = hybridnav_advice::samples::all(hybridnav_protocol::Policy::QLearning);
        (0..n)
            .map(|i| {
                let mut t = ts.remove(0);
                t.id = i as u32;
                ts.push(t.clone());
                encode_to_vec(&Message::Trigger(t)).unwrap()
            })
            .collect()
    }

    #[test]
    fn specs_parse_and_bad_ones_are_named() {
        let c = Corruption::parse("garbage=0.1, bitflip=0.02", 1).unwrap();
        assert_eq!(c.rates.len(), 2);
        assert_eq!(Corruption::parse("all=0.5", 1).unwrap().rates.len(), 5);
        assert!(Corruption::parse("noise=0.1", 1).unwrap_err().to_string().contains("noise"));
        assert!(Corruption::parse("garbage=2", 1).is_err());
        assert!(Corruption::parse("garbage", 1).is_err());
    }

    #[test]
    fn the_damage_is_what_the_decoder_counts_and_intact_frames_survive() {
        let hb = hybridnav_protocol::Heartbeat {
            firmware: hybridnav_protocol::FIRMWARE_VERSION,
            uptime_ms: 5,
            counters: Default::default(),
        };
        let heartbeat = encode_to_vec(&Message::Heartbeat(hb)).unwrap();
        let mut records: Vec<Vec<u8>> = frames_of(200);
        records.extend(std::iter::repeat_n(heartbeat, 200));
        let mut c = Corruptor::new(Corruption::parse("all=0.1", 3).unwrap());
        let wire: Vec<u8> = records.iter().flat_map(|r| c.apply(r)).collect();
        for k in KINDS {
            assert!(c.counts.get(k).copied().unwrap_or(0) > 5, "{k}: {:?}", c.counts);
        }
        let mut d: Decoder = Decoder::new();
        let ok = d.feed(&wire).filter(|r| r.is_ok()).count() as u64;
        let bad = d.stats().errors() as u64;
        assert!(bad >= c.expected_bad_frames(), "{bad} < {}", c.expected_bad_frames());
        // Every frame that was neither flipped nor swallowed decodes (a
        // duplicate of a flipped frame is as bad as the original).
        let lost = c.counts["bitflip"] + c.counts["overlong"];
        assert!(ok >= 400 - lost && ok <= 400 - lost + c.counts["duplicate"], "{ok} {:?}", c.counts);
        // Triggers are never flipped.
        let mut d: Decoder = Decoder::new();
        let triggers = d.feed(&wire).filter(|r| matches!(r, Ok(Message::Trigger(_)))).count() as u64;
        assert!(triggers >= 200 - c.counts["overlong"]);
    }
}
