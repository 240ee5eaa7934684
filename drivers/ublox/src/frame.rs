//! Sans-io splitter for a mixed UBX / NMEA / RTCM3 byte stream.
//!
//! Bytes are pushed in arbitrary chunks; complete frames come out once their checksum (UBX Fletcher-8,
//! NMEA XOR, RTCM3 CRC-24Q) verifies. After a bad checksum only the sync byte is dropped, so a real frame
//! hidden inside a corrupt candidate is still found (resynchronisation). Every byte that ends up in no
//! valid frame is counted as skipped.

use serde::Serialize;

use crate::rtcm3::crc24q;
use crate::ubx::ubx_checksum;

/// Largest UBX payload accepted; bigger lengths are taken as a false sync. RXM-RAWX with 64 measurements is
/// 2064 bytes, MON-VER 1240; 8 KiB leaves room without letting a corrupt length stall the stream for long.
pub const MAX_UBX_PAYLOAD: usize = 8192;
/// NMEA 0183 allows 82 characters; u-blox NMEA 4.11 GSV/GNS can be a little longer. Beyond this it is garbage.
pub const MAX_NMEA_LEN: usize = 160;

/// What a frame is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum FrameKind {
    Ubx { class: u8, id: u8 },
    Nmea,
    Rtcm3 { message_type: u16 },
}

/// One verified frame, with its complete bytes (sync to checksum) as received.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub kind: FrameKind,
    /// Stream offset of the first byte.
    pub offset: u64,
    pub bytes: Vec<u8>,
}

impl Frame {
    /// UBX payload (without header and checksum); empty for other kinds.
    pub fn ubx_payload(&self) -> &[u8] {
        match self.kind {
            FrameKind::Ubx { .. } => &self.bytes[6..self.bytes.len() - 2],
            _ => &[],
        }
    }
    /// RTCM3 message body (without the 3-byte header and CRC); empty for other kinds.
    pub fn rtcm3_body(&self) -> &[u8] {
        match self.kind {
            FrameKind::Rtcm3 { .. } => &self.bytes[3..self.bytes.len() - 3],
            _ => &[],
        }
    }
    /// NMEA sentence text without CR/LF (the splitter guarantees printable ASCII).
    pub fn nmea_str(&self) -> &str {
        match self.kind {
            FrameKind::Nmea => std::str::from_utf8(&self.bytes).unwrap_or("").trim_end(),
            _ => "",
        }
    }
}

/// A frame candidate that was rejected. The splitter keeps going; these are for logs and summaries.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error, Serialize)]
pub enum FrameError {
    #[error("UBX {class:02x}-{id:02x} at offset {offset}: checksum mismatch (expected {expected:04x}, got {got:04x})")]
    UbxChecksum { offset: u64, class: u8, id: u8, expected: u16, got: u16 },
    #[error("NMEA sentence at offset {offset}: checksum mismatch (expected {expected:02x}, got {got:02x})")]
    NmeaChecksum { offset: u64, expected: u8, got: u8 },
    #[error("RTCM3 frame at offset {offset}: CRC-24Q mismatch (expected {expected:06x}, got {got:06x})")]
    Rtcm3Crc { offset: u64, expected: u32, got: u32 },
    #[error("{kind} frame at offset {offset} truncated at end of input: have {have} of {need} bytes")]
    Truncated { offset: u64, kind: &'static str, have: usize, need: usize },
}

/// Counters kept by the splitter.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct SplitStats {
    pub bytes_in: u64,
    pub ubx_frames: u64,
    pub nmea_frames: u64,
    pub rtcm3_frames: u64,
    pub ubx_checksum_errors: u64,
    pub nmea_checksum_errors: u64,
    pub rtcm3_crc_errors: u64,
    /// Bytes that belong to no valid frame (garbage, corrupt frames, truncated tail).
    pub skipped_bytes: u64,
}

/// Stream splitter. `push` bytes, then call `next` until it returns `None`.
#[derive(Debug, Default)]
pub struct FrameSplitter {
    buf: Vec<u8>,
    start: usize,
    /// Stream offset of `buf[start]`.
    offset: u64,
    stats: SplitStats,
}

enum Scan {
    NeedMore,
    Frame(FrameKind, usize),
    Bad(FrameError),
    NotAFrame,
}

impl FrameSplitter {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn stats(&self) -> &SplitStats {
        &self.stats
    }

    /// Bytes held waiting for the rest of a frame.
    pub fn pending_len(&self) -> usize {
        self.buf.len() - self.start
    }

    pub fn push(&mut self, data: &[u8]) {
        if self.start > 0 && self.start >= self.buf.len() / 2 {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(data);
        self.stats.bytes_in += data.len() as u64;
    }

    fn skip(&mut self, n: usize) {
        self.start += n;
        self.offset += n as u64;
        self.stats.skipped_bytes += n as u64;
    }

    /// Next verified frame or rejected candidate; `None` when more bytes are needed.
    pub fn next(&mut self) -> Option<Result<Frame, FrameError>> {
        loop {
            let avail = &self.buf[self.start..];
            if avail.is_empty() {
                return None;
            }
            // Jump over garbage to the next possible sync byte in one step.
            let Some(pos) = avail.iter().position(|&b| b == 0xB5 || b == b'$' || b == 0xD3) else {
                let n = avail.len();
                self.skip(n);
                return None;
            };
            if pos > 0 {
                self.skip(pos);
                continue;
            }
            let scan = match avail[0] {
                0xB5 => scan_ubx(avail, self.offset),
                b'$' => scan_nmea(avail, self.offset),
                _ => scan_rtcm3(avail, self.offset),
            };
            match scan {
                Scan::NeedMore => return None,
                Scan::NotAFrame => self.skip(1),
                Scan::Bad(err) => {
                    match err {
                        FrameError::UbxChecksum { .. } => self.stats.ubx_checksum_errors += 1,
                        FrameError::NmeaChecksum { .. } => self.stats.nmea_checksum_errors += 1,
                        FrameError::Rtcm3Crc { .. } => self.stats.rtcm3_crc_errors += 1,
                        FrameError::Truncated { .. } => {}
                    }
                    self.skip(1);
                    return Some(Err(err));
                }
                Scan::Frame(kind, len) => {
                    let bytes = avail[..len].to_vec();
                    let frame = Frame { kind, offset: self.offset, bytes };
                    match kind {
                        FrameKind::Ubx { .. } => self.stats.ubx_frames += 1,
                        FrameKind::Nmea => self.stats.nmea_frames += 1,
                        FrameKind::Rtcm3 { .. } => self.stats.rtcm3_frames += 1,
                    }
                    self.start += len;
                    self.offset += len as u64;
                    return Some(Ok(frame));
                }
            }
        }
    }

    /// End of input: whatever is left is an incomplete frame or garbage. Returns the truncation error (if
    /// the tail began like a frame) and counts the tail as skipped. Frames still inside the tail (after a
    /// false sync) are returned by calling `next` again until it gives `None`.
    pub fn finish(&mut self) -> Option<FrameError> {
        let avail = &self.buf[self.start..];
        if avail.is_empty() {
            return None;
        }
        let (kind, need) = match avail[0] {
            0xB5 if avail.len() >= 6 => ("UBX", 8 + u16::from_le_bytes([avail[4], avail[5]]) as usize),
            0xB5 => ("UBX", 8),
            b'$' => ("NMEA", avail.len() + 1),
            0xD3 if avail.len() >= 3 => ("RTCM3", 6 + ((((avail[1] & 0x03) as usize) << 8) | avail[2] as usize)),
            0xD3 => ("RTCM3", 6),
            _ => ("unknown", avail.len() + 1),
        };
        let err = FrameError::Truncated { offset: self.offset, kind, have: avail.len(), need };
        // Drop only the false/truncated sync byte, so later complete frames can still come out.
        self.skip(1);
        Some(err)
    }

    /// Convenience: flush completely at end of input, collecting every remaining frame and error.
    pub fn drain_end(&mut self) -> Vec<Result<Frame, FrameError>> {
        let mut out = Vec::new();
        loop {
            while let Some(item) = self.next() {
                out.push(item);
            }
            match self.finish() {
                Some(err) => out.push(Err(err)),
                None => return out,
            }
        }
    }
}

fn scan_ubx(avail: &[u8], offset: u64) -> Scan {
    if avail.len() < 2 {
        return Scan::NeedMore;
    }
    if avail[1] != 0x62 {
        return Scan::NotAFrame;
    }
    if avail.len() < 6 {
        return Scan::NeedMore;
    }
    let len = u16::from_le_bytes([avail[4], avail[5]]) as usize;
    if len > MAX_UBX_PAYLOAD {
        return Scan::NotAFrame;
    }
    let total = len + 8;
    if avail.len() < total {
        return Scan::NeedMore;
    }
    let (ck_a, ck_b) = ubx_checksum(&avail[2..6 + len]);
    let got = u16::from_le_bytes([avail[6 + len], avail[7 + len]]);
    let expected = u16::from_le_bytes([ck_a, ck_b]);
    if got != expected {
        return Scan::Bad(FrameError::UbxChecksum { offset, class: avail[2], id: avail[3], expected, got });
    }
    Scan::Frame(FrameKind::Ubx { class: avail[2], id: avail[3] }, total)
}

fn hex_val(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'A'..=b'F' => Some(b - b'A' + 10),
        b'a'..=b'f' => Some(b - b'a' + 10),
        _ => None,
    }
}

fn scan_nmea(avail: &[u8], offset: u64) -> Scan {
    // `$`, address, fields, `*hh`, CR LF. Any non-printable byte before the `*` means this was not NMEA.
    let limit = avail.len().min(MAX_NMEA_LEN);
    let mut star = None;
    for (i, &b) in avail[..limit].iter().enumerate().skip(1) {
        if b == b'*' {
            star = Some(i);
            break;
        }
        if !(0x20..0x7f).contains(&b) || b == b'$' {
            return Scan::NotAFrame;
        }
    }
    let Some(star) = star else {
        return if avail.len() >= MAX_NMEA_LEN { Scan::NotAFrame } else { Scan::NeedMore };
    };
    if avail.len() < star + 5 {
        return Scan::NeedMore;
    }
    let (Some(h), Some(l)) = (hex_val(avail[star + 1]), hex_val(avail[star + 2])) else {
        return Scan::NotAFrame;
    };
    if avail[star + 3] != b'\r' || avail[star + 4] != b'\n' {
        return Scan::NotAFrame;
    }
    let got = (h << 4) | l;
    let expected = avail[1..star].iter().fold(0u8, |acc, &b| acc ^ b);
    if got != expected {
        return Scan::Bad(FrameError::NmeaChecksum { offset, expected, got });
    }
    Scan::Frame(FrameKind::Nmea, star + 5)
}

fn scan_rtcm3(avail: &[u8], offset: u64) -> Scan {
    if avail.len() < 3 {
        return Scan::NeedMore;
    }
    // Six reserved bits after the preamble are zero in RTCM 3.x.
    if avail[1] & 0xFC != 0 {
        return Scan::NotAFrame;
    }
    let len = (((avail[1] & 0x03) as usize) << 8) | avail[2] as usize;
    let total = len + 6;
    if avail.len() < total {
        return Scan::NeedMore;
    }
    let expected = crc24q(&avail[..3 + len]);
    let got = ((avail[3 + len] as u32) << 16) | ((avail[4 + len] as u32) << 8) | avail[5 + len] as u32;
    if got != expected {
        return Scan::Bad(FrameError::Rtcm3Crc { offset, expected, got });
    }
    let message_type = if len >= 2 { ((avail[3] as u16) << 4) | (avail[4] as u16 >> 4) } else { 0 };
    Scan::Frame(FrameKind::Rtcm3 { message_type }, total)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rtcm3::rtcm3_frame;
    use crate::ubx::ubx_frame;

    fn split_all(chunks: &[&[u8]]) -> (Vec<Frame>, Vec<FrameError>, SplitStats) {
        let mut s = FrameSplitter::new();
        let (mut frames, mut errors) = (Vec::new(), Vec::new());
        for c in chunks {
            s.push(c);
            while let Some(item) = s.next() {
                match item {
                    Ok(f) => frames.push(f),
                    Err(e) => errors.push(e),
                }
            }
        }
        for item in s.drain_end() {
            match item {
                Ok(f) => frames.push(f),
                Err(e) => errors.push(e),
            }
        }
        (frames, errors, s.stats().clone())
    }

    #[test]
    fn mixed_stream_with_garbage() {
        let ubx = ubx_frame(0x01, 0x07, &[1, 2, 3]);
        let nmea = b"$GNGGA,hello*1F\r\n".to_vec();
        let nmea_ok = {
            let cs = b"GNGGA,hello".iter().fold(0u8, |a, &b| a ^ b);
            format!("$GNGGA,hello*{cs:02X}\r\n").into_bytes()
        };
        let rtcm = rtcm3_frame(&[0x3E, 0xD0, 0x00, 0x01]);
        let mut stream = vec![0x00, 0xFF, 0xB5];
        stream.extend_from_slice(&ubx);
        stream.extend_from_slice(b"junk$");
        stream.extend_from_slice(&nmea_ok);
        stream.extend_from_slice(&[0xD3, 0x99]);
        stream.extend_from_slice(&rtcm);
        let (frames, errors, stats) = split_all(&[&stream]);
        assert_eq!(frames.len(), 3, "{errors:?}");
        assert_eq!(frames[0].kind, FrameKind::Ubx { class: 1, id: 7 });
        assert_eq!(frames[1].kind, FrameKind::Nmea);
        assert_eq!(frames[2].kind, FrameKind::Rtcm3 { message_type: 1005 });
        assert_eq!(frames[2].rtcm3_body(), &[0x3E, 0xD0, 0x00, 0x01]);
        assert_eq!(stats.skipped_bytes, 3 + 5 + 2);
        // The wrong-checksum sentence is rejected with a clear error.
        let (f, e, _) = split_all(&[&nmea]);
        assert!(f.is_empty() && matches!(e[0], FrameError::NmeaChecksum { offset: 0, .. }), "{e:?}");
    }

    #[test]
    fn corrupt_ubx_resyncs_to_inner_frame() {
        let inner = ubx_frame(0x05, 0x01, &[0x06, 0x8A]);
        let mut outer = ubx_frame(0x01, 0x07, &[0u8; 4]);
        let n = outer.len();
        outer[n - 1] ^= 0xFF; // bad checksum
        let mut stream = outer.clone();
        stream.extend_from_slice(&inner);
        let (frames, errors, stats) = split_all(&[&stream]);
        assert_eq!(frames.len(), 1);
        assert_eq!(frames[0].bytes, inner);
        assert_eq!(stats.ubx_checksum_errors, 1);
        assert!(matches!(errors[0], FrameError::UbxChecksum { class: 1, id: 7, offset: 0, .. }));
        assert_eq!(stats.skipped_bytes, outer.len() as u64);
    }

    #[test]
    fn truncated_tail_reported() {
        let f = ubx_frame(0x01, 0x07, &[0u8; 92]);
        let (frames, errors, stats) = split_all(&[&f[..50]]);
        assert!(frames.is_empty());
        assert!(matches!(errors[0], FrameError::Truncated { kind: "UBX", have: 50, need: 100, .. }), "{errors:?}");
        assert_eq!(stats.skipped_bytes, 50);
    }
}
