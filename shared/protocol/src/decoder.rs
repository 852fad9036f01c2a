//! Streaming decoding: byte chunks of any size in, messages and counted errors out.

use crate::frame::{DELIMITER, FrameError, MAX_FRAME_LEN, decode_frame};
use crate::message::Message;

/// Per-kind counts of what a [`Decoder`] or [`Framer`] has seen.
#[derive(Clone, Copy, PartialEq, Eq, Debug, Default)]
pub struct DecoderStats {
    /// Bytes fed.
    pub bytes: u64,
    /// Frames decoded into messages.
    pub frames: u32,
    /// Empty frames (two delimiters in a row); legal, used to flush a link.
    pub empty: u32,
    /// [`FrameError::Cobs`] frames.
    pub cobs_errors: u32,
    /// [`FrameError::Length`] frames (including over-long runs of bytes).
    pub length_errors: u32,
    /// [`FrameError::Crc`] frames.
    pub crc_errors: u32,
    /// [`FrameError::Version`] frames.
    pub version_errors: u32,
    /// [`FrameError::Postcard`] frames.
    pub postcard_errors: u32,
    /// Bytes that belonged to frames that failed.
    pub bytes_discarded: u64,
}

impl DecoderStats {
    /// All failed frames, whatever the kind.
    pub fn errors(&self) -> u32 {
        self.cobs_errors
            .wrapping_add(self.length_errors)
            .wrapping_add(self.crc_errors)
            .wrapping_add(self.version_errors)
            .wrapping_add(self.postcard_errors)
    }

    fn count(&mut self, e: FrameError, len: usize) {
        let c = match e {
            FrameError::Cobs => &mut self.cobs_errors,
            FrameError::Length => &mut self.length_errors,
            FrameError::Crc => &mut self.crc_errors,
            FrameError::Version(_) => &mut self.version_errors,
            FrameError::Postcard => &mut self.postcard_errors,
        };
        *c = c.wrapping_add(1);
        self.bytes_discarded = self.bytes_discarded.wrapping_add(len as u64);
    }
}

/// What a [`Framer`] hands out for each delimiter it sees.
#[derive(Debug, PartialEq, Eq)]
pub enum RawFrame<'a> {
    /// The COBS bytes of one frame, delimiter excluded.
    Frame(&'a mut [u8]),
    /// More than `N` bytes arrived before a delimiter; `len` of them were dropped.
    Overlong {
        /// Bytes dropped.
        len: usize,
    },
}

/// Splits a byte stream at delimiters into raw (still COBS-encoded) frames.
///
/// Holds at most `N` bytes; a run longer than that is dropped up to the next
/// delimiter and reported as [`RawFrame::Overlong`], which is how the decoder
/// resynchronises after garbage that contains no delimiter. No allocation.
#[derive(Clone)]
pub struct Framer<const N: usize = MAX_FRAME_LEN> {
    buf: [u8; N],
    len: usize,
    overflow: usize,
}

impl<const N: usize> Default for Framer<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> Framer<N> {
    /// An empty framer.
    pub const fn new() -> Self {
        Self { buf: [0; N], len: 0, overflow: 0 }
    }

    /// Feeds one byte; returns a frame when `byte` is a delimiter.
    pub fn push(&mut self, byte: u8) -> Option<RawFrame<'_>> {
        if byte == DELIMITER {
            let len = core::mem::replace(&mut self.len, 0);
            let overflow = core::mem::replace(&mut self.overflow, 0);
            if overflow > 0 {
                return Some(RawFrame::Overlong { len: len + overflow });
            }
            return Some(RawFrame::Frame(&mut self.buf[..len]));
        }
        if self.len < N {
            self.buf[self.len] = byte;
            self.len += 1;
        } else {
            self.overflow += 1;
        }
        None
    }

    /// Bytes held, waiting for a delimiter.
    pub fn pending(&self) -> usize {
        self.len + self.overflow
    }

    /// Drops the bytes held.
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflow = 0;
    }
}

/// The streaming decoder: feed it byte chunks of any size (down to single bytes)
/// and it yields one `Result` per delimiter-terminated frame. Errors are counted
/// by kind in [`Decoder::stats`]; after any error, decoding resumes at the next
/// delimiter. It never panics and never allocates.
///
/// ```
/// use hybridnav_protocol::{Decoder, Message, Heartbeat, FirmwareVersion, McuCounters, encode};
/// let msg = Message::Heartbeat(Heartbeat {
///     firmware: FirmwareVersion { major: 0, minor: 1, patch: 0 },
///     uptime_ms: 1234,
///     counters: McuCounters::default(),
/// });
/// let mut wire = [0u8; 64];
/// let n = encode(&msg, &mut wire).unwrap();
/// let mut dec: Decoder = Decoder::new();
/// let mut got = None;
/// // garbage first, then the frame split in two chunks
/// for chunk in [&[0x13, 0x37, 0x00][..], &wire[..3], &wire[3..n]] {
///     for r in dec.feed(chunk) {
///         if let Ok(m) = r { got = Some(m); }
///     }
/// }
/// assert_eq!(got, Some(msg));
/// assert_eq!(dec.stats().errors(), 1);
/// ```
#[derive(Clone)]
pub struct Decoder<const N: usize = MAX_FRAME_LEN> {
    framer: Framer<N>,
    stats: DecoderStats,
}

impl<const N: usize> Default for Decoder<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> Decoder<N> {
    /// A decoder with nothing buffered.
    pub const fn new() -> Self {
        Self {
            framer: Framer::new(),
            stats: DecoderStats {
                bytes: 0,
                frames: 0,
                empty: 0,
                cobs_errors: 0,
                length_errors: 0,
                crc_errors: 0,
                version_errors: 0,
                postcard_errors: 0,
                bytes_discarded: 0,
            },
        }
    }

    /// Feeds one byte; returns the result of a frame when `byte` ends one.
    /// Empty frames are counted in [`DecoderStats::empty`] and yield nothing.
    pub fn push(&mut self, byte: u8) -> Option<Result<Message, FrameError>> {
        self.stats.bytes = self.stats.bytes.wrapping_add(1);
        let result = match self.framer.push(byte)? {
            RawFrame::Frame([]) => {
                self.stats.empty = self.stats.empty.wrapping_add(1);
                return None;
            }
            RawFrame::Frame(f) => {
                let len = f.len();
                decode_frame(f).map_err(|e| (e, len))
            }
            RawFrame::Overlong { len } => Err((FrameError::Length, len)),
        };
        Some(match result {
            Ok(m) => {
                self.stats.frames = self.stats.frames.wrapping_add(1);
                Ok(m)
            }
            Err((e, len)) => {
                self.stats.count(e, len);
                Err(e)
            }
        })
    }

    /// Feeds a chunk; iterate the result to get each completed frame's outcome.
    /// Bytes not consumed when the iterator is dropped are not fed.
    pub fn feed<'a>(&'a mut self, chunk: &'a [u8]) -> Feed<'a, N> {
        Feed { decoder: self, chunk }
    }

    /// Counts since creation.
    pub fn stats(&self) -> &DecoderStats {
        &self.stats
    }

    /// Bytes held, waiting for a delimiter.
    pub fn pending(&self) -> usize {
        self.framer.pending()
    }

    /// Drops the bytes held (e.g. after the link was reopened); counts stay.
    pub fn reset(&mut self) {
        self.framer.reset();
    }
}

/// Iterator returned by [`Decoder::feed`].
pub struct Feed<'a, const N: usize> {
    decoder: &'a mut Decoder<N>,
    chunk: &'a [u8],
}

impl<const N: usize> Iterator for Feed<'_, N> {
    type Item = Result<Message, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        while let Some((&b, rest)) = self.chunk.split_first() {
            self.chunk = rest;
            if let Some(r) = self.decoder.push(b) {
                return Some(r);
            }
        }
        None
    }
}
