//! Xbus framing: `FA | BID | MID | LEN | [LENH LENL] | payload | CS`.
//!
//! The [`Framer`] is sans-io: feed it bytes as they arrive in any chunking and pull
//! [`FramerEvent`]s. It resynchronises after garbage or a bad checksum by dropping one byte
//! and searching for the next preamble, and reports every byte it dropped.

use std::fmt;

/// First byte of every Xbus frame.
pub const PREAMBLE: u8 = 0xFA;
/// Bus identifier of the master device; a stand-alone MTi always uses it.
pub const BUS_ID_MASTER: u8 = 0xFF;
/// LEN value that announces a 16-bit extended length.
pub const EXTENDED_LENGTH_MARKER: u8 = 0xFF;
/// Largest payload the framer accepts. An MTi-300's largest message (MTData2 with every
/// output) is a few hundred bytes; a cap keeps a false preamble in garbage from making the
/// framer wait for up to 64 KiB before it can reject it, and bounds memory.
pub const DEFAULT_MAX_PAYLOAD: usize = 4096;

/// One checked frame (bus id was [`BUS_ID_MASTER`], checksum was correct).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawFrame {
    /// Offset of the preamble in the byte stream fed to the framer.
    pub offset: u64,
    pub mid: u8,
    pub payload: Vec<u8>,
    /// Length of the whole frame on the wire, preamble and checksum included.
    pub wire_len: usize,
}

/// What the framer found next in the stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FramerEvent {
    Frame(RawFrame),
    /// Bytes dropped while searching for a preamble (garbage, or the remains of a bad frame).
    Skipped { offset: u64, len: usize },
    /// A complete candidate frame whose checksum did not add up; its first byte is dropped
    /// and the search goes on from the next byte.
    BadChecksum { offset: u64, mid: u8, payload_len: usize },
}

/// Running totals of what the framer did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FramerStats {
    pub frames: u64,
    pub checksum_errors: u64,
    pub skipped_bytes: u64,
    /// Candidate frames rejected for a length above the framer's cap.
    pub oversized: u64,
}

/// Streaming Xbus frame decoder; memory is bounded by the payload cap.
pub struct Framer {
    buf: Vec<u8>,
    /// Index in `buf` of the first byte not yet consumed.
    start: usize,
    /// Stream offset of `buf[0]`.
    base_offset: u64,
    pending_skip: usize,
    pending_skip_offset: u64,
    max_payload: usize,
    stats: FramerStats,
}

impl fmt::Debug for Framer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Framer")
            .field("buffered", &(self.buf.len() - self.start))
            .field("stats", &self.stats)
            .finish()
    }
}

impl Default for Framer {
    fn default() -> Self {
        Self::new()
    }
}

impl Framer {
    pub fn new() -> Self {
        Self::with_max_payload(DEFAULT_MAX_PAYLOAD)
    }

    pub fn with_max_payload(max_payload: usize) -> Self {
        Framer {
            buf: Vec::with_capacity(1024),
            start: 0,
            base_offset: 0,
            pending_skip: 0,
            pending_skip_offset: 0,
            max_payload: max_payload.min(u16::MAX as usize),
            stats: FramerStats::default(),
        }
    }

    pub fn stats(&self) -> FramerStats {
        self.stats
    }

    /// Bytes held that are not yet part of an event (an incomplete frame at the end).
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.start
    }

    /// Offset in the stream of the next byte `push` will receive.
    pub fn stream_offset(&self) -> u64 {
        self.base_offset + self.buf.len() as u64
    }

    pub fn push(&mut self, bytes: &[u8]) {
        // Compact before growing so the buffer never holds more than one frame plus a chunk.
        if self.start > 0 && (self.start >= 4096 || self.start * 2 >= self.buf.len()) {
            self.buf.drain(..self.start);
            self.base_offset += self.start as u64;
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    fn offset_of(&self, index: usize) -> u64 {
        self.base_offset + index as u64
    }

    fn skip(&mut self, n: usize) {
        if self.pending_skip == 0 {
            self.pending_skip_offset = self.offset_of(self.start);
        }
        self.pending_skip += n;
        self.stats.skipped_bytes += n as u64;
        self.start += n;
    }

    fn take_pending_skip(&mut self) -> Option<FramerEvent> {
        if self.pending_skip == 0 {
            return None;
        }
        let event = FramerEvent::Skipped { offset: self.pending_skip_offset, len: self.pending_skip };
        self.pending_skip = 0;
        Some(event)
    }

    /// Next event, or `None` when more bytes are needed.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Option<FramerEvent> {
        loop {
            let avail = &self.buf[self.start..];
            if avail.is_empty() {
                return None;
            }
            if avail[0] != PREAMBLE {
                let n = avail.iter().position(|&b| b == PREAMBLE).unwrap_or(avail.len());
                self.skip(n);
                continue;
            }
            if avail.len() < 2 {
                return None;
            }
            if avail[1] != BUS_ID_MASTER {
                self.skip(1);
                continue;
            }
            if avail.len() < 4 {
                return None;
            }
            let mid = avail[2];
            let (header_len, payload_len) = if avail[3] == EXTENDED_LENGTH_MARKER {
                if avail.len() < 6 {
                    return None;
                }
                (6, u16::from_be_bytes([avail[4], avail[5]]) as usize)
            } else {
                (4, avail[3] as usize)
            };
            if payload_len > self.max_payload {
                self.stats.oversized += 1;
                self.skip(1);
                continue;
            }
            let total = header_len + payload_len + 1;
            if avail.len() < total {
                return None;
            }
            // Report dropped bytes before the event that ended the drop.
            if let Some(skipped) = self.take_pending_skip() {
                return Some(skipped);
            }
            let avail = &self.buf[self.start..];
            let sum = avail[1..total].iter().fold(0u8, |acc, &b| acc.wrapping_add(b));
            let offset = self.offset_of(self.start);
            if sum != 0 {
                self.stats.checksum_errors += 1;
                tracing::debug!(offset, mid, payload_len, "xbus checksum error");
                self.skip(1);
                // The dropped byte belongs to the bad frame; report it with the next skip.
                return Some(FramerEvent::BadChecksum { offset, mid, payload_len });
            }
            let payload = avail[header_len..header_len + payload_len].to_vec();
            self.start += total;
            self.stats.frames += 1;
            return Some(FramerEvent::Frame(RawFrame { offset, mid, payload, wire_len: total }));
        }
    }

    /// End of stream: whatever is still buffered cannot become a frame. Returns the
    /// `Skipped` event covering it (and any pending skip), if any.
    pub fn finish(&mut self) -> Option<FramerEvent> {
        let rest = self.buf.len() - self.start;
        if rest > 0 {
            self.skip(rest);
        }
        self.take_pending_skip()
    }
}

/// Append a complete frame for `mid` and `payload` to `out` (extended length when the
/// payload is 255 bytes or more, as Xsens' own `Xbus_setPayloadLength` does).
///
/// # Panics
/// If the payload exceeds 65535 bytes, which no Xbus message can carry (a host-side bug).
pub fn encode_frame_into(mid: u8, payload: &[u8], out: &mut Vec<u8>) {
    assert!(payload.len() <= u16::MAX as usize, "Xbus payload too long: {}", payload.len());
    let start = out.len();
    out.push(PREAMBLE);
    out.push(BUS_ID_MASTER);
    out.push(mid);
    if payload.len() >= 255 {
        out.push(EXTENDED_LENGTH_MARKER);
        out.extend_from_slice(&(payload.len() as u16).to_be_bytes());
    } else {
        out.push(payload.len() as u8);
    }
    out.extend_from_slice(payload);
    let sum = out[start + 1..].iter().fold(0u8, |acc, &b| acc.wrapping_add(b));
    out.push(0u8.wrapping_sub(sum));
}

pub fn encode_frame(mid: u8, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(payload.len() + 7);
    encode_frame_into(mid, payload, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn drain(framer: &mut Framer) -> Vec<FramerEvent> {
        std::iter::from_fn(|| framer.next()).collect()
    }

    #[test]
    fn known_command_bytes() {
        // Byte strings from the reference (xsens-mti and the Python encoder agree on them).
        assert_eq!(encode_frame(0x30, &[]), [0xFA, 0xFF, 0x30, 0x00, 0xD1]);
        assert_eq!(encode_frame(0x10, &[]), [0xFA, 0xFF, 0x10, 0x00, 0xF1]);
        let cfg = [0x10, 0x20, 0xFF, 0xFF, 0x10, 0x60, 0xFF, 0xFF, 0x20, 0x10, 0x00, 0x64, 0x40, 0x20, 0x01, 0x90];
        let want: Vec<u8> =
            [&[0xFA, 0xFF, 0xC0, 0x10][..], &cfg, &[0x10]].concat();
        assert_eq!(encode_frame(0xC0, &cfg), want);
    }

    #[test]
    fn extended_length_layout_and_checksum() {
        let payload: Vec<u8> = (0..300u32).map(|i| (i * 7) as u8).collect();
        let bytes = encode_frame(0x36, &payload);
        assert_eq!(&bytes[..6], &[0xFA, 0xFF, 0x36, 0xFF, 0x01, 0x2C]);
        assert_eq!(bytes.len(), 6 + 300 + 1);
        // Checksum covers BID, MID, all three length bytes and the payload.
        let sum = bytes[1..].iter().fold(0u8, |a, &b| a.wrapping_add(b));
        assert_eq!(sum, 0);
        let mut framer = Framer::new();
        framer.push(&bytes);
        match framer.next() {
            Some(FramerEvent::Frame(f)) => {
                assert_eq!(f.payload, payload);
                assert_eq!(f.wire_len, bytes.len());
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn garbage_is_skipped_and_counted() {
        let mut stream = vec![0x00, 0x11, 0xFA, 0x22, 0xFA];
        stream.extend(encode_frame(0x31, &[]));
        stream.extend([0x55; 3]);
        stream.extend(encode_frame(0x01, &[0x03, 0x70, 0x12, 0x34]));
        let mut framer = Framer::new();
        framer.push(&stream);
        let events = drain(&mut framer);
        assert_eq!(
            events[0],
            FramerEvent::Skipped { offset: 0, len: 5 },
            "two bytes, a preamble with a wrong bus id, then a lone preamble"
        );
        assert!(matches!(&events[1], FramerEvent::Frame(f) if f.mid == 0x31 && f.offset == 5));
        assert_eq!(events[2], FramerEvent::Skipped { offset: 10, len: 3 });
        assert!(matches!(&events[3], FramerEvent::Frame(f) if f.mid == 0x01 && f.payload == [0x03, 0x70, 0x12, 0x34]));
        assert_eq!(framer.stats(), FramerStats { frames: 2, checksum_errors: 0, skipped_bytes: 8, oversized: 0 });
    }

    #[test]
    fn bad_checksum_then_resync() {
        let mut bad = encode_frame(0x36, &[1, 2, 3]);
        *bad.last_mut().unwrap() ^= 0x01;
        let good = encode_frame(0x36, &[4, 5]);
        let mut framer = Framer::new();
        framer.push(&bad);
        framer.push(&good);
        let events = drain(&mut framer);
        assert_eq!(events[0], FramerEvent::BadChecksum { offset: 0, mid: 0x36, payload_len: 3 });
        assert_eq!(events[1], FramerEvent::Skipped { offset: 0, len: bad.len() });
        assert!(matches!(&events[2], FramerEvent::Frame(f) if f.payload == [4, 5] && f.offset == bad.len() as u64));
        assert_eq!(framer.stats().checksum_errors, 1);
    }

    #[test]
    fn oversized_length_is_rejected_quickly() {
        let mut stream = vec![0xFA, 0xFF, 0x36, 0xFF, 0xFF, 0xF0];
        stream.extend(encode_frame(0x11, &[]));
        let mut framer = Framer::new();
        framer.push(&stream);
        let events = drain(&mut framer);
        assert_eq!(events[0], FramerEvent::Skipped { offset: 0, len: 6 });
        assert!(matches!(&events[1], FramerEvent::Frame(f) if f.mid == 0x11));
        assert_eq!(framer.stats().oversized, 1);
    }

    #[test]
    fn finish_reports_trailing_partial_frame() {
        let mut framer = Framer::new();
        framer.push(&encode_frame(0x36, &[9; 10])[..8]);
        assert_eq!(framer.next(), None);
        assert_eq!(framer.finish(), Some(FramerEvent::Skipped { offset: 0, len: 8 }));
    }

    fn frames_strategy() -> impl Strategy<Value = Vec<(u8, Vec<u8>)>> {
        prop::collection::vec((any::<u8>(), prop::collection::vec(any::<u8>(), 0..400)), 1..12)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Frames separated by garbage without preambles come back intact in any chunking,
        /// and every garbage byte is counted.
        #[test]
        fn random_chunks_round_trip(
            frames in frames_strategy(),
            garbage in prop::collection::vec(prop::collection::vec(0u8..0xFA, 0..20), 12),
            chunk_sizes in prop::collection::vec(1usize..=100, 1..64),
        ) {
            let mut stream = Vec::new();
            let mut garbage_total = 0;
            for (i, (mid, payload)) in frames.iter().enumerate() {
                stream.extend(&garbage[i]);
                garbage_total += garbage[i].len();
                encode_frame_into(*mid, payload, &mut stream);
            }
            let mut framer = Framer::new();
            let mut got = Vec::new();
            let mut pos = 0;
            let mut k = 0;
            while pos < stream.len() {
                let n = chunk_sizes[k % chunk_sizes.len()].min(stream.len() - pos);
                framer.push(&stream[pos..pos + n]);
                pos += n;
                k += 1;
                while let Some(ev) = framer.next() {
                    if let FramerEvent::Frame(f) = ev { got.push((f.mid, f.payload)); }
                }
            }
            prop_assert_eq!(framer.finish(), None);
            prop_assert_eq!(got, frames);
            prop_assert_eq!(framer.stats().skipped_bytes, garbage_total as u64);
            prop_assert_eq!(framer.stats().checksum_errors, 0);
        }

        /// Arbitrary bytes never panic, and bytes are conserved: frame bytes + skipped = input.
        #[test]
        fn arbitrary_bytes_are_accounted(data in prop::collection::vec(any::<u8>(), 0..2000)) {
            let mut framer = Framer::new();
            framer.push(&data);
            let mut frame_bytes = 0u64;
            while let Some(ev) = framer.next() {
                if let FramerEvent::Frame(f) = ev { frame_bytes += f.wire_len as u64; }
            }
            framer.finish();
            prop_assert_eq!(frame_bytes + framer.stats().skipped_bytes, data.len() as u64);
        }
    }
}
