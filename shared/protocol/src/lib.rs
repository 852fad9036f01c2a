//! # hybridnav-protocol — the MCU ↔ Pi wire contract
//!
//! This crate owns everything that crosses the UART between the STM32 and the
//! Raspberry Pi: the [messages](Message), their framing, and a streaming
//! [`Decoder`] that survives garbage. It is `#![no_std]` and never allocates;
//! the `std` feature adds [`encode_to_vec`] and `std::error::Error` impls.
//!
//! ## Frame layout, byte by byte
//!
//! ```text
//! wire frame  = COBS(raw) ‖ 0x00
//! raw         = version:u8 ‖ body ‖ crc:u16-le
//! body        = postcard(Message)
//! crc         = CRC-16/IBM-3740 over version ‖ body
//!               (poly 0x1021, init 0xFFFF, refin/refout false, xorout 0;
//!                check("123456789") = 0x29B1)
//! ```
//!
//! * **COBS** (Consistent Overhead Byte Stuffing, Cheshire & Baker 1999) removes
//!   every 0x00 from `raw`, so 0x00 delimits frames. A receiver splits the stream
//!   at 0x00, unstuffs, and checks CRC and version. Two delimiters in a row form an
//!   empty frame, which is legal and ignored (a sender may emit one to flush).
//! * `version` is [`PROTOCOL_VERSION`] (currently 1). A frame whose CRC matches but
//!   whose version differs is counted and skipped. Within version 1 the
//!   protocol only grows by *appended* message variants and enum values
//!   (`Horizon`, `AdviceSource::Rules`), so every frame an older build wrote —
//!   the committed captures among them — still decodes; a new variant reaching
//!   an older receiver is counted as a postcard error and skipped.
//! * Sizes: `raw` is at most [`MAX_RAW_LEN`] = 250 bytes, so an encoded frame is at
//!   most [`MAX_FRAME_LEN`] = 252 bytes plus the delimiter. A receiver that sees
//!   more bytes than that before a delimiter drops them up to the next delimiter.
//!
//! ## The body: postcard encoding
//!
//! postcard is a compact, non-self-describing serde format. The rules used here:
//!
//! | type | encoding |
//! |---|---|
//! | `u8`, `bool` | one byte (`bool`: 0 or 1) |
//! | `u16`, `u32`, `u64` | unsigned LEB128 varint (7 bits per byte, least significant first, high bit = more) |
//! | `i16` | zigzag (`(n << 1) ^ (n >> 15)`), then varint |
//! | `f32` | 4 bytes, IEEE-754 little-endian |
//! | `[T; N]` | `N` elements, no length |
//! | `Vec<T, N>` (heapless) | varint length, then the elements |
//! | `Option<T>` | 0x00 for `None`; 0x01 then `T` for `Some` |
//! | enum | varint variant index (declaration order, from 0), then the variant's fields |
//! | struct | its fields in declaration order, nothing else |
//!
//! ## The messages
//!
//! `Message` variant index → payload (fields in wire order):
//!
//! | idx | message | direction | fields |
//! |---|---|---|---|
//! | 0 | [`Hello`] | MCU→Pi | firmware{major u8, minor u8, patch u8}, boot_id u32, policy enum, uptime_ms u64 |
//! | 1 | [`Heartbeat`] | MCU→Pi | firmware{..}, uptime_ms u64, counters{rx_frames, rx_errors, advice_applied, advice_refused, advice_ignored, telemetry_skipped, sensor_faults, safe_stop_steps: u32 each} |
//! | 2 | [`Telemetry`] | MCU→Pi | seq u32, t_us u64, distances_mm [u16;3], state u8, action enum, reward f32, q [f32;4], epsilon f32, alpha f32, speed f32, episode u32, step u32, flags u8 |
//! | 3 | [`Trigger`] | MCU→Pi | id u32, t_us u64, policy enum, state u8, distances_mm [u16;3], goal_bearing_cdeg i16, last_action enum, q [f32;4], episode u32, context enum |
//! | 4 | [`Advice`] | Pi→MCU | advice_id u32, trigger_id u32, round u8, source enum, actions Vec<action,4>, ttl_ms u16, q_adjust Vec<{state u8, action enum, delta f32},4>, epsilon Option<f32>, alpha Option<f32>, speed Option<f32> |
//! | 5 | [`Outcome`] | MCU→Pi | advice_id u32, trigger_id u32, reward_before f32, reward_after f32, refused bool, steps_active u16, t_us u64 |
//! | 6 | [`Horizon`] | MCU→Pi | trigger_id u32, advice_id u32, situation enum, elapsed_ms u16, end enum, min_distance_mm u16, final_distance_mm u16, near_miss_steps u16, progress_mm i16, reward f32 |
//!
//! Enums: `Action` 0 forward, 1 left, 2 right, 3 stop. `Policy` 0 Q-learning,
//! 1 DQN. `AdviceSource` 0 llm, 1 fallback, 2 correction, 3 rules (anytime).
//! `HorizonEnd` 0 elapsed, 1 goal, 2 collision, 3 timeout. `TriggerContext` (its
//! index is the [`Situation`]):
//!
//! | idx | situation | fields |
//! |---|---|---|
//! | 0 | HighRiskAvoidance | critical_mask u8 (bit0 front, bit1 left, bit2 right), threshold_mm u16 |
//! | 1 | DeadlockResolution | recent_states Vec<u8,16>, recent_actions Vec<action,16>, progress_mm i16 |
//! | 2 | NavigationOptimization | recent_actions Vec<action,16>, margin f32 |
//! | 3 | QTableEnhancement | low_q Vec<{state u8, action enum, q f32},4> |
//! | 4 | AdaptiveExploration | epsilon f32, recent_rewards Vec<f32,8> |
//! | 5 | LearningRateOptimization | alpha f32, td_error_abs f32, td_sign_flips f32 |
//! | 6 | AdaptiveSpeed | speed f32, obstacle_density f32 |
//!
//! A worked example, a `Heartbeat` of firmware 0.1.0 with uptime 1000 ms and all
//! counters zero: body = `01 00 01 00 e8 07 00 00 00 00 00 00 00 00` (variant 1,
//! version 0.1.0, varint 1000 = `e8 07`, eight zero counters); raw = `01` ‖ body ‖
//! CRC; the test `heartbeat_bytes_are_as_documented` pins these bytes.
//!
//! ## What an advice means over time
//!
//! * **Actions** are driven in order for `ttl_ms` in total, through the MCU's
//!   safety shield.
//! * **Parameters** (`epsilon`, `alpha`, `speed`) are *lent*: they hold for
//!   `ttl_ms` (the MCU caps it at its `max_ttl_ms`, 3 s by default), then the
//!   MCU's own values return — its ε schedule, its α, its speed; an episode
//!   end returns them too. `q_adjust` changes the table for good (the table
//!   keeps learning from there).
//! * **A newer advice** for the same trigger replaces the one being followed.
//! * **Anytime advice**: an advice of source `Rules` is provisional; the Pi
//!   sends a final advice (source `Llm`, or `Fallback` when the model could not
//!   answer) for the same trigger and round. Final content equal to the
//!   provisional's confirms it (the running advice goes on under the final's
//!   id); other content replaces it, but only while the provisional advice is
//!   still being driven — later, the final is ignored as too late.
//! * **Horizon**: a few seconds after each trigger (3 s by default) the MCU
//!   sends a [`Horizon`] frame with what followed — collision, goal, smallest
//!   readings, progress toward the goal, the rewards — tagged with the last
//!   advice it applied for that trigger; the Pi labels the advice from it.
//!
//! ## Decoding a stream
//!
//! [`Decoder::feed`] takes chunks of any size and yields one result per frame.
//! Errors are counted by kind in [`DecoderStats`] — COBS, length, CRC, version,
//! postcard — and never stop later frames. Fuzzing: see `fuzz/README.md` in the
//! repository.
#![no_std]
#![deny(missing_docs)]

#[cfg(feature = "std")]
extern crate std;

mod decoder;
mod frame;
mod message;

pub use decoder::{Decoder, DecoderStats, Feed, Framer, RawFrame};
#[cfg(feature = "std")]
pub use frame::encode_to_vec;
pub use frame::{
    DELIMITER, EncodeError, FRAME_CRC, FrameError, MAX_FRAME_LEN, MAX_RAW_LEN, MAX_WIRE_LEN, PROTOCOL_VERSION,
    decode_frame, encode,
};
pub use message::*;

/// The firmware version this crate's protocol ships with.
pub const FIRMWARE_VERSION: FirmwareVersion = FirmwareVersion { major: 0, minor: 1, patch: 0 };
