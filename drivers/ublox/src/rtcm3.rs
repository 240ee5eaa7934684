//! RTCM 3 framing: CRC-24Q, a correction-stream framer, statistics, and a small decoder for the header fields
//! of the messages a ZED-F9P base sends (1005/1006 ARP, MSM4..7 headers, 1230).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::frame::{Frame, FrameError, FrameKind};

const CRC24Q_POLY: u32 = 0x0186_4CFB;

const fn crc24q_table() -> [u32; 256] {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u32) << 16;
        let mut bit = 0;
        while bit < 8 {
            crc <<= 1;
            if crc & 0x0100_0000 != 0 {
                crc ^= CRC24Q_POLY;
            }
            bit += 1;
        }
        table[i] = crc & 0x00FF_FFFF;
        i += 1;
    }
    table
}

static CRC24Q_TABLE: [u32; 256] = crc24q_table();

/// CRC-24Q (Qualcomm) over `data`, as used by RTCM 3 (RTCM 10403.x, section 4).
pub fn crc24q(data: &[u8]) -> u32 {
    data.iter().fold(0u32, |crc, &b| {
        ((crc << 8) & 0x00FF_FFFF) ^ CRC24Q_TABLE[(((crc >> 16) as u8) ^ b) as usize]
    })
}

/// Build a complete RTCM3 frame (preamble, length, body, CRC) around `body` (at most 1023 bytes).
pub fn rtcm3_frame(body: &[u8]) -> Vec<u8> {
    assert!(body.len() <= 1023, "RTCM3 body is at most 1023 bytes");
    let mut out = Vec::with_capacity(body.len() + 6);
    out.push(0xD3);
    out.push((body.len() >> 8) as u8 & 0x03);
    out.push(body.len() as u8);
    out.extend_from_slice(body);
    let crc = crc24q(&out);
    out.extend_from_slice(&[(crc >> 16) as u8, (crc >> 8) as u8, crc as u8]);
    out
}

/// Correction-stream statistics (for `ctl status`).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CorrectionStats {
    /// Frames that passed CRC-24Q (and were forwarded).
    pub frames: u64,
    /// Bytes of those frames.
    pub bytes: u64,
    pub crc_failures: u64,
    /// Bytes outside any valid frame.
    pub skipped_bytes: u64,
    pub per_message_type: BTreeMap<u16, u64>,
    /// RXM-RTCM confirmations from the receiver (total, and with crcFailed set).
    pub rxm_rtcm_confirmed: u64,
    pub rxm_rtcm_crc_failed: u64,
    /// Seconds since the last valid frame, when one has been seen.
    pub age_s: Option<f64>,
    pub reconnects: u64,
}

/// RTCM3-only framer for a correction link: everything that is not a CRC-valid RTCM3 frame is dropped.
#[derive(Debug)]
pub struct Rtcm3Framer {
    splitter: crate::frame::FrameSplitter,
    stats: CorrectionStats,
    last_frame_at: Option<Instant>,
}

impl Default for Rtcm3Framer {
    fn default() -> Self {
        Self::new()
    }
}

impl Rtcm3Framer {
    pub fn new() -> Self {
        Self { splitter: crate::frame::FrameSplitter::new(), stats: CorrectionStats::default(), last_frame_at: None }
    }

    /// Feed bytes; returns the CRC-valid RTCM3 frames completed by them.
    pub fn push(&mut self, data: &[u8]) -> Vec<Frame> {
        self.splitter.push(data);
        let mut out = Vec::new();
        while let Some(item) = self.splitter.next() {
            match item {
                Ok(frame) if matches!(frame.kind, FrameKind::Rtcm3 { .. }) => {
                    let FrameKind::Rtcm3 { message_type } = frame.kind else { unreachable!() };
                    self.stats.frames += 1;
                    self.stats.bytes += frame.bytes.len() as u64;
                    *self.stats.per_message_type.entry(message_type).or_default() += 1;
                    self.last_frame_at = Some(Instant::now());
                    out.push(frame);
                }
                Ok(other) => {
                    // A UBX or NMEA frame on a correction link is not forwarded.
                    tracing::debug!(kind = ?other.kind, "non-RTCM3 frame on correction link dropped");
                    self.stats.skipped_bytes += other.bytes.len() as u64;
                }
                Err(FrameError::Rtcm3Crc { offset, .. }) => {
                    tracing::warn!(offset, "RTCM3 CRC-24Q failure on correction link");
                    self.stats.crc_failures += 1;
                }
                Err(_) => {}
            }
        }
        out
    }

    /// Note an RXM-RTCM confirmation from the receiver.
    pub fn note_rxm_rtcm(&mut self, crc_failed: bool) {
        self.stats.rxm_rtcm_confirmed += 1;
        if crc_failed {
            self.stats.rxm_rtcm_crc_failed += 1;
        }
    }

    /// A link dropped: bytes of a frame begun on the old connection cannot continue on the new one.
    pub fn discard_partial(&mut self) {
        let pending = self.splitter.pending_len() as u64;
        self.stats.skipped_bytes += self.splitter.stats().skipped_bytes + pending;
        self.splitter = crate::frame::FrameSplitter::new();
    }

    pub fn note_reconnect(&mut self) {
        self.stats.reconnects += 1;
    }

    /// Statistics snapshot, with the correction age computed now.
    pub fn stats(&self) -> CorrectionStats {
        let mut s = self.stats.clone();
        s.skipped_bytes += self.splitter.stats().skipped_bytes;
        s.age_s = self.last_frame_at.map(|t| t.elapsed().as_secs_f64());
        s
    }

    pub fn age(&self) -> Option<Duration> {
        self.last_frame_at.map(|t| t.elapsed())
    }
}

/// Error decoding an RTCM3 message body.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("RTCM3 message {message_type}: body of {len} bytes too short for field `{field}`")]
pub struct Rtcm3DecodeError {
    pub message_type: u16,
    pub len: usize,
    pub field: &'static str,
}

/// Big-endian bit reader over an RTCM3 body.
struct Bits<'a> {
    data: &'a [u8],
    pos: usize,
    message_type: u16,
}

impl Bits<'_> {
    fn u(&mut self, n: usize, field: &'static str) -> Result<u64, Rtcm3DecodeError> {
        if self.pos + n > self.data.len() * 8 {
            return Err(Rtcm3DecodeError { message_type: self.message_type, len: self.data.len(), field });
        }
        let mut v = 0u64;
        for _ in 0..n {
            let bit = (self.data[self.pos / 8] >> (7 - self.pos % 8)) & 1;
            v = (v << 1) | bit as u64;
            self.pos += 1;
        }
        Ok(v)
    }
    fn i(&mut self, n: usize, field: &'static str) -> Result<i64, Rtcm3DecodeError> {
        let v = self.u(n, field)?;
        Ok(((v << (64 - n)) as i64) >> (64 - n))
    }
}

/// Decode the fields this project cares about into JSON (metres for ECEF).
pub fn decode_rtcm3_json(body: &[u8]) -> Result<serde_json::Value, Rtcm3DecodeError> {
    let mut b = Bits { data: body, pos: 0, message_type: 0 };
    let message_type = b.u(12, "message_number")? as u16;
    b.message_type = message_type;
    let mut obj = serde_json::Map::new();
    obj.insert("msg".into(), format!("RTCM3-{message_type}").into());
    obj.insert("message_type".into(), message_type.into());
    obj.insert("length".into(), body.len().into());
    match message_type {
        1005 | 1006 => {
            obj.insert("station_id".into(), b.u(12, "DF003 station id")?.into());
            b.u(6, "DF021 ITRF year")?;
            let gps = b.u(1, "DF022")?;
            let glo = b.u(1, "DF023")?;
            let gal = b.u(1, "DF024")?;
            b.u(1, "DF141")?;
            let x = b.i(38, "DF025 ARP ECEF-X")? as f64 * 1e-4;
            b.u(1, "DF142")?;
            b.u(1, "DF001")?;
            let y = b.i(38, "DF026 ARP ECEF-Y")? as f64 * 1e-4;
            b.u(2, "DF364")?;
            let z = b.i(38, "DF027 ARP ECEF-Z")? as f64 * 1e-4;
            obj.insert("ecef_x".into(), x.into());
            obj.insert("ecef_y".into(), y.into());
            obj.insert("ecef_z".into(), z.into());
            obj.insert("gps".into(), (gps == 1).into());
            obj.insert("glonass".into(), (glo == 1).into());
            obj.insert("galileo".into(), (gal == 1).into());
            if message_type == 1006 {
                obj.insert("antenna_height".into(), (b.u(16, "DF028 antenna height")? as f64 * 1e-4).into());
            }
        }
        1071..=1137 if matches!(message_type % 10, 1..=7) => {
            obj.insert("station_id".into(), b.u(12, "DF003 station id")?.into());
            // GLONASS (108x) epoch is day-of-week + ms of day; the others ms of week.
            let epoch = b.u(30, "GNSS epoch time")?;
            if (1081..=1087).contains(&message_type) {
                obj.insert("epoch_time".into(), ((epoch & 0x7FF_FFFF) as f64 * 1e-3).into());
            } else {
                obj.insert("epoch_time".into(), (epoch as f64 * 1e-3).into());
            }
            obj.insert("multiple_message".into(), (b.u(1, "DF393")? == 1).into());
            b.u(3 + 7 + 2 + 2 + 1 + 3, "MSM header flags")?;
            let sat_mask = b.u(64, "DF394 satellite mask")?;
            let sig_mask = b.u(32, "DF395 signal mask")?;
            obj.insert("num_sat".into(), sat_mask.count_ones().into());
            obj.insert("num_sig".into(), sig_mask.count_ones().into());
        }
        1230 => {
            obj.insert("station_id".into(), b.u(12, "DF003 station id")?.into());
            obj.insert("code_phase_bias_ind".into(), b.u(1, "DF421")?.into());
        }
        4072 => {
            obj.insert("sub_type".into(), b.u(12, "u-blox sub type")?.into());
        }
        _ => {}
    }
    Ok(obj.into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc24q_check_value() {
        // CRC-24Q of "123456789" is 0xCDE703 (reveng catalogue, CRC-24/LTE-A = Qualcomm 24Q parameters).
        assert_eq!(crc24q(b"123456789"), 0xCDE703);
    }

    #[test]
    fn framer_counts_and_rejects_bad_crc() {
        let good = rtcm3_frame(&[0x3E, 0xD0, 0, 0, 0, 0]);
        let mut bad = good.clone();
        bad[4] ^= 0x10;
        let mut f = Rtcm3Framer::new();
        let mut all = bad.clone();
        all.extend_from_slice(&good);
        let out = f.push(&all);
        assert_eq!(out.len(), 1);
        let s = f.stats();
        assert_eq!((s.frames, s.crc_failures, s.per_message_type[&1005]), (1, 1, 1));
    }

    #[test]
    fn short_1005_is_error_not_panic() {
        let e = decode_rtcm3_json(&[0x3E, 0xD0, 0x00]).unwrap_err();
        assert_eq!(e.message_type, 1005);
    }
}
