//! The simulated box's RTK base station: its radio as a pseudo-terminal on which RTCM3 frames
//! arrive at 1 Hz, so the simulated ZED-F9P's correction link (`serial = { port = "pty" }`)
//! runs the real serial correction code: open by path, read, CRC-24Q check, forward, count.
//!
//! Why generated frames and not a replayed capture: a capture is data outside the repository
//! that a user's machine does not have, and the simulated receiver does not compute an RTK
//! solution from observations anyway (its fix quality comes from the simulator's model). So the
//! frames are the smallest honest stream: a real 1005 (station ARP, from the simulated base
//! position) and the headers of MSM4 1074/1084/1094/1124 with empty satellite and signal masks,
//! each correctly framed with a valid CRC. They carry NO observations; a real receiver would
//! accept them and compute nothing from them.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use sensorbox_ublox::rtcm3::rtcm3_frame;
use serialport::{SerialPort, TTYPort};
use tracing::{debug, warn};

use crate::sample::HostTime;

/// The simulated reference station's id (DF003).
pub const STATION_ID: u16 = 2;
/// The MSM4 messages the base sends after the 1005, as a ZED-F9P base configured by the box.
pub const MSM4_TYPES: [u16; 4] = [1074, 1084, 1094, 1124];

const GPS_EPOCH_UNIX_S: i64 = 315_964_800;
const GPS_UTC_LEAP_S: i64 = 18;
const WEEK_MS: i64 = 604_800_000;
const DAY_MS: i64 = 86_400_000;

/// MSB-first bit writer for RTCM3 bodies.
#[derive(Default)]
struct Bits {
    out: Vec<u8>,
    len: usize,
}

impl Bits {
    fn put(&mut self, value: u64, n: usize) {
        for i in (0..n).rev() {
            if self.len.is_multiple_of(8) {
                self.out.push(0);
            }
            if (value >> i) & 1 == 1 {
                *self.out.last_mut().unwrap() |= 0x80 >> (self.len % 8);
            }
            self.len += 1;
        }
    }
    fn put_signed(&mut self, value: i64, n: usize) {
        self.put((value as u64) & ((1u64 << n) - 1), n);
    }
}

/// WGS-84 geodetic (deg, deg, m) to ECEF (m).
pub fn ecef(lat_deg: f64, lon_deg: f64, h_m: f64) -> [f64; 3] {
    crate::geodesy::geodetic_to_ecef(lat_deg, lon_deg, h_m).to_array()
}

/// RTCM 1005 (stationary antenna reference point, no height): GPS, GLONASS, Galileo, ECEF in 0.1 mm.
pub fn msg_1005(station: u16, ecef_m: [f64; 3]) -> Vec<u8> {
    let mut b = Bits::default();
    b.put(1005, 12);
    b.put(station as u64, 12);
    b.put(0, 6); // DF021 ITRF realisation year
    b.put(0b1110, 4); // DF022 GPS, DF023 GLONASS, DF024 Galileo, DF141 physical station
    b.put_signed((ecef_m[0] * 1e4).round() as i64, 38);
    b.put(0, 2); // DF142 single receiver oscillator, DF001 reserved
    b.put_signed((ecef_m[1] * 1e4).round() as i64, 38);
    b.put(0, 2); // DF364 quarter-cycle indicator
    b.put_signed((ecef_m[2] * 1e4).round() as i64, 38);
    rtcm3_frame(&b.out)
}

/// An MSM4 message header with empty satellite and signal masks (so no cell mask and no data):
/// a syntactically complete MSM4 that carries no observation. `epoch_ms` is the system's epoch
/// time field (GPS/Galileo/QZSS TOW ms, GLONASS day-of-week + ms of day, BeiDou TOW ms).
pub fn msm4_header(message_type: u16, station: u16, epoch_ms: u32, multiple_message: bool) -> Vec<u8> {
    let mut b = Bits::default();
    b.put(message_type as u64, 12);
    b.put(station as u64, 12);
    b.put(epoch_ms as u64 & 0x3FFF_FFFF, 30);
    b.put(multiple_message as u64, 1); // DF393: more MSMs of this epoch follow
    b.put(0, 3 + 7 + 2 + 2 + 1 + 3); // IODS, reserved, clock steering, external clock, smoothing
    b.put(0, 64); // DF394 satellite mask: none
    b.put(0, 32); // DF395 signal mask: none
    rtcm3_frame(&b.out)
}

/// The epoch time field of an MSM of `message_type` at UTC `utc_ns`.
pub fn msm_epoch_ms(message_type: u16, utc_ns: i64) -> u32 {
    let utc_ms = utc_ns.div_euclid(1_000_000);
    let gps_ms = utc_ms - GPS_EPOCH_UNIX_S * 1000 + GPS_UTC_LEAP_S * 1000;
    match message_type / 10 {
        // GLONASS: 3 bits day of week + 27 bits ms of day, Moscow time (UTC + 3 h).
        108 => {
            let msk = utc_ms + 3 * 3_600_000;
            let dow = (msk.div_euclid(DAY_MS) + 4).rem_euclid(7); // 1970-01-01 was a Thursday (4)
            ((dow as u32) << 27) | msk.rem_euclid(DAY_MS) as u32
        }
        // BeiDou time is GPS time - 14 s.
        112 => (gps_ms - 14_000).rem_euclid(WEEK_MS) as u32,
        _ => gps_ms.rem_euclid(WEEK_MS) as u32,
    }
}

/// One second's output of the base: 1005, then the MSM4s of the epoch.
pub fn epoch_frames(ecef_m: [f64; 3], utc_ns: i64) -> Vec<u8> {
    let mut out = msg_1005(STATION_ID, ecef_m);
    for (i, t) in MSM4_TYPES.iter().enumerate() {
        out.extend(msm4_header(*t, STATION_ID, msm_epoch_ms(*t, utc_ns), i + 1 < MSM4_TYPES.len()));
    }
    out
}

/// The base's radio on a pty: `path` is what the correction link opens.
pub struct SimBaseStation {
    pub path: String,
    stop: Arc<AtomicBool>,
    join: Option<JoinHandle<()>>,
}

impl SimBaseStation {
    /// Starts sending at 1 Hz on the wall clock's whole seconds.
    pub fn spawn(lat_deg: f64, lon_deg: f64, h_m: f64) -> std::io::Result<Self> {
        let (mut master, slave) = TTYPort::pair().map_err(std::io::Error::other)?;
        let path = slave.name().ok_or_else(|| std::io::Error::other("pty without a name"))?;
        // This end stays open so the pty lives while the link (re)opens it by path. `pair`
        // takes no lock on it; `set_exclusive(false)` would take a shared flock and lock the
        // link's exclusive open out.
        master.set_timeout(Duration::from_millis(200)).map_err(std::io::Error::other)?;
        let ecef_m = ecef(lat_deg, lon_deg, h_m);
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let join = std::thread::Builder::new().name("sim-base-radio".into()).spawn(move || {
            let _slave = slave;
            while !s.load(Ordering::Relaxed) {
                let now = HostTime::now().real_ns as i64;
                let next = (now.div_euclid(1_000_000_000) + 1) * 1_000_000_000;
                // Sleep in short steps so a stop is seen quickly.
                let mut left = Duration::from_nanos((next - now).max(0) as u64);
                while left > Duration::ZERO && !s.load(Ordering::Relaxed) {
                    let step = left.min(Duration::from_millis(50));
                    std::thread::sleep(step);
                    left -= step;
                }
                if s.load(Ordering::Relaxed) {
                    break;
                }
                let frames = epoch_frames(ecef_m, next);
                match master.write_all(&frames) {
                    Ok(()) => debug!(bytes = frames.len(), "simulated base: RTCM3 epoch sent"),
                    // Nobody reads (the pty buffer is full): a real radio loses these too.
                    Err(e) => warn!("simulated base station radio: {e}"),
                }
            }
        })?;
        Ok(SimBaseStation { path, stop, join: Some(join) })
    }
}

impl Drop for SimBaseStation {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sensorbox_ublox::frame::{FrameKind, FrameSplitter};
    use sensorbox_ublox::rtcm3::decode_rtcm3_json;

    #[test]
    fn generated_frames_are_valid_rtcm3_and_decode_back() {
        let utc = 1_704_067_200_000_000_000i64 + 12_345_000_000; // 2024-01-01T00:00:12.345Z (a Monday)
        let arp = ecef(52.0, 5.0, 50.0);
        let bytes = epoch_frames(arp, utc);
        let mut s = FrameSplitter::new();
        s.push(&bytes);
        let mut msgs = Vec::new();
        while let Some(f) = s.next() {
            let f = f.expect("valid frame");
            let FrameKind::Rtcm3 { message_type } = f.kind else { panic!("not RTCM3") };
            let v = decode_rtcm3_json(f.rtcm3_body()).unwrap();
            assert_eq!(v["station_id"], STATION_ID as u64);
            msgs.push((message_type, v));
        }
        assert_eq!(s.stats().skipped_bytes, 0);
        assert_eq!(msgs.iter().map(|m| m.0).collect::<Vec<_>>(), vec![1005, 1074, 1084, 1094, 1124]);
        let v = &msgs[0].1;
        for (k, x) in ["ecef_x", "ecef_y", "ecef_z"].iter().zip(arp) {
            assert!((v[*k].as_f64().unwrap() - x).abs() <= 0.5e-4, "{k}: {v}");
        }
        for (t, v) in &msgs[1..] {
            assert_eq!((v["num_sat"].as_u64(), v["num_sig"].as_u64()), (Some(0), Some(0)), "{t}: no observations");
        }
        // GPS TOW: Monday 00:00:12.345 UTC + 18 s = 1 day + 30.345 s.
        assert_eq!(msgs[1].1["epoch_time"].as_f64().unwrap(), 86_430.345);
        // BeiDou: 14 s behind GPS.
        assert!((msgs[4].1["epoch_time"].as_f64().unwrap() - 86_416.345).abs() < 1e-9);
        // GLONASS: Moscow time of day 03:00:12.345.
        assert!((msgs[2].1["epoch_time"].as_f64().unwrap() - 10_812.345).abs() < 1e-9);
        assert_eq!(msgs[4].1["multiple_message"], false);
        assert_eq!(msgs[1].1["multiple_message"], true);
    }

    #[test]
    fn ecef_of_known_points() {
        let [x, y, z] = ecef(0.0, 0.0, 0.0);
        assert!((x - 6_378_137.0).abs() < 1e-6 && y.abs() < 1e-6 && z.abs() < 1e-6);
        let [_, _, z] = ecef(90.0, 0.0, 0.0);
        assert!((z - 6_356_752.314_245).abs() < 1e-3);
    }
}
