//! The timestamp a simulated D435 puts on a frame: what `rs2_get_frame_timestamp` would return
//! for the same frame on the real box (docs/time-model.md, "Simulated cameras").
//!
//! **Which instant.** With UVC metadata (the box's patched uvcvideo), librealsense's D400
//! timestamp is the metadata header's timestamp (`ds_timestamp_reader_from_metadata`,
//! `src/ds/ds-timestamp.cpp`), i.e. `RS2_FRAME_METADATA_FRAME_TIMESTAMP`, "set by device clock
//! when data readout and transmit commence" (`rs_frame.h`); RealSense support: "clocked at Start
//! of Frame from sensor readout" (librealsense#8470). Readout starts when the exposure ends, so
//! the frame timestamp is half an exposure after mid-exposure
//! (`RS2_FRAME_METADATA_SENSOR_TIMESTAMP`, "the middle of sensor's exposure", which the box
//! records in the metadata but does not stamp with). The simulator renders a frame at one
//! instant, which stands for mid-exposure; its stamp is therefore that instant plus half the
//! camera's exposure. The exposure is not in the sources for a sunlit vineyard: each camera
//! draws one in [`EXPOSURE_RANGE_S`] (our assumption: auto exposure in daylight, at most the
//! D435 stereo module's default manual exposure of 8500 µs, realsense-ros PR #2612).
//!
//! **Which clock.** `global_time = false`: the camera's free-running clock (domain `device`,
//! as before). `global_time = true` (the box's setting): librealsense's `time_diff_keeper`
//! reads the camera clock over USB (a hardware-monitor command) every 100 ms until it holds 15
//! samples, then every second; each sample pairs the reading with host time `finish - min half
//! round trip`, and a least-squares line through the last 15 samples maps frame timestamps to
//! host realtime, the coefficients blended over one second after each update
//! (`src/global_timestamp_reader.cpp`, 2.5x). So a frame's global timestamp is host realtime at
//! the frame timestamp instant plus the filter's error:
//! - a per-camera constant: the fastest sample's clock reading lies anywhere within its round
//!   trip, so the offset is uncertain by up to half the fastest round trip. A round trip over
//!   2 ms is what users call an unreliable reading (librealsense#13122's patch), so the half
//!   round trip is at most about 1 ms: uniform in ±[`GLOBAL_OFFSET_MAX_S`];
//! - a wander as the line is refitted each second from samples whose USB scheduling differs:
//!   the sources give no figure for it alone (PR #12430 logs 1.1-2.2 ms standard deviation of
//!   arrival minus global timestamp, which includes the frame transfer's own jitter, so it is an
//!   upper bound); chosen conservatively as an independent N(0, [`GLOBAL_WANDER_SIGMA_S`]) per
//!   one-second knot, linearly interpolated (the one-second blend), a 15-sample fit's
//!   end-of-window error for about 1 ms of per-sample scatter.
//!
//! Not modelled: the tens-of-ms excursions users report after a slow clock reading on a busy
//! USB bus (librealsense#11873, #10068, #13122) and the glitch at the camera clock's 32-bit wrap
//! every 71.6 minutes (#11320); both are faults the recorder cannot see either.

use crate::sample::{DeviceTime, TimeDomain};

use crate::rng::Rng;
use super::sensors::DeviceClock;

/// Exposure range a simulated camera draws its (constant) exposure from, seconds.
pub const EXPOSURE_RANGE_S: (f64, f64) = (0.001, 0.0085);
/// Largest per-camera constant error of the global-time mapping, seconds.
pub const GLOBAL_OFFSET_MAX_S: f64 = 0.001;
/// Standard deviation of the global-time mapping's wander at each refit, seconds.
pub const GLOBAL_WANDER_SIGMA_S: f64 = 0.0005;
/// Interval of the refits once the filter holds its 15 samples, seconds.
const GLOBAL_REFIT_S: f64 = 1.0;

/// The error librealsense's global-time filter leaves on one camera (module docs).
#[derive(Debug, Clone)]
pub struct GlobalTimeError {
    pub offset_s: f64,
    pub wander_sigma_s: f64,
    seed: u64,
}

impl GlobalTimeError {
    pub fn random(rng: &mut Rng) -> Self {
        GlobalTimeError { offset_s: rng.range(-GLOBAL_OFFSET_MAX_S, GLOBAL_OFFSET_MAX_S), wander_sigma_s: GLOBAL_WANDER_SIGMA_S, seed: rng.next_u64() }
    }

    /// Global timestamp minus host realtime at the frame-timestamp instant `t` (true seconds).
    pub fn at(&self, t: f64) -> f64 {
        let x = t / GLOBAL_REFIT_S;
        let k = x.floor();
        let f = x - k;
        self.offset_s + (1.0 - f) * self.knot(k as i64) + f * self.knot(k as i64 + 1)
    }

    /// The wander at refit `k`: a function of `k` alone, so any frame order gives the same value.
    fn knot(&self, k: i64) -> f64 {
        Rng::new(self.seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)).normal(self.wander_sigma_s)
    }
}

/// How one simulated D435 timestamps its frames.
#[derive(Debug, Clone)]
pub struct CameraTimestamps {
    /// The camera's free-running clock (its frames are timed on it in either domain).
    pub clock: DeviceClock,
    /// Frame timestamp minus the rendered instant (mid-exposure): half the exposure.
    pub readout_after_mid_exposure_s: f64,
    /// `Some` with `global_time = true`: timestamps on the host clock with this error.
    pub global: Option<GlobalTimeError>,
    /// Host realtime at true time 0, ns.
    host_real_at_zero_ns: i64,
}

impl CameraTimestamps {
    /// Draws from its own fork of `rng`, so the camera's other random streams stay as they were.
    pub fn new(rng: &Rng, clock: DeviceClock, global_time: bool, host_real_at_zero_ns: i64) -> Self {
        let mut r = rng.fork("timestamps");
        let exposure = r.range(EXPOSURE_RANGE_S.0, EXPOSURE_RANGE_S.1);
        let global = global_time.then(|| GlobalTimeError::random(&mut r));
        CameraTimestamps { clock, readout_after_mid_exposure_s: exposure / 2.0, global, host_real_at_zero_ns }
    }

    pub fn domain(&self) -> TimeDomain {
        if self.global.is_some() { TimeDomain::Host } else { TimeDomain::Device }
    }

    /// The timestamp of a frame rendered (mid-exposure) at true time `t_render`.
    pub fn device_time(&self, t_render: f64) -> DeviceTime {
        let t = t_render + self.readout_after_mid_exposure_s;
        match &self.global {
            None => DeviceTime { domain: TimeDomain::Device, ns: self.clock.device_ns(t) },
            Some(g) => DeviceTime { domain: TimeDomain::Host, ns: self.host_real_at_zero_ns + ((t + g.at(t)) * 1e9).round() as i64 },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clock() -> DeviceClock {
        DeviceClock { offset_s: 100.0, drift: 20e-6 }
    }

    #[test]
    fn device_domain_is_the_camera_clock_half_an_exposure_after_the_render() {
        let ts = CameraTimestamps::new(&Rng::new(3), clock(), false, 1_700_000_000_000_000_000);
        let d = ts.device_time(2.0);
        assert_eq!(d.domain, TimeDomain::Device);
        let half = ts.readout_after_mid_exposure_s;
        assert!((EXPOSURE_RANGE_S.0 / 2.0..=EXPOSURE_RANGE_S.1 / 2.0).contains(&half), "{half}");
        assert_eq!(d.ns, clock().device_ns(2.0 + half));
    }

    #[test]
    fn global_time_is_host_realtime_within_the_filter_error() {
        let host0 = 1_700_000_000_000_000_000i64;
        let mut offsets = Vec::new();
        for seed in 0..40 {
            let ts = CameraTimestamps::new(&Rng::new(seed), clock(), true, host0);
            let g = ts.global.clone().unwrap();
            assert!(g.offset_s.abs() <= GLOBAL_OFFSET_MAX_S);
            offsets.push(g.offset_s);
            let half = ts.readout_after_mid_exposure_s;
            let mut prev = f64::NAN;
            for i in 0..600 {
                let t = i as f64 / 30.0;
                let d = ts.device_time(t);
                assert_eq!(d.domain, TimeDomain::Host);
                let err = (d.ns - host0) as f64 * 1e-9 - (t + half);
                // Constant plus a wander of a few sigma at most.
                assert!((err - g.offset_s).abs() < 6.0 * GLOBAL_WANDER_SIGMA_S, "seed {seed} t {t}: {err}");
                // Continuous: the line is blended, never stepped, between frames 33 ms apart.
                if prev.is_finite() {
                    assert!((err - prev).abs() < 0.35 * GLOBAL_WANDER_SIGMA_S + 1e-9, "seed {seed} t {t}: step {}", err - prev);
                }
                prev = err;
            }
            // The same instant gives the same error whatever was asked before.
            assert_eq!(g.at(7.3), g.clone().at(7.3));
        }
        // Cameras differ in their constant error, both signs.
        assert!(offsets.iter().any(|&o| o > 0.0003) && offsets.iter().any(|&o| o < -0.0003));
    }

    #[test]
    fn the_config_key_sets_the_domain_of_every_camera_stream_and_sample() {
        use crate::config::{BoxConfig, DeviceKind};
        use crate::sim::camera::D435Profile;
        use crate::sim::devices::{camera_stream_topics, describe, frameset_samples};
        let profile = D435Profile::small();
        let mut cfg = BoxConfig::simulated();
        for global in [true, false] {
            let want = if global { TimeDomain::Host } else { TimeDomain::Device };
            for d in cfg.devices.iter_mut().filter(|d| d.kind == DeviceKind::SimD435) {
                d.d435 = Some(sensorbox_realsense::D435Settings { global_time: Some(global), ..Default::default() });
                let plan = describe(d, &profile).unwrap();
                assert!(plan.streams.iter().all(|(_, i)| i.time_domain == want), "{}: {:?}", d.name, plan.streams);
                assert_eq!(plan.info.details["global_time"], global.to_string());
                let ts = CameraTimestamps::new(&Rng::new(1), clock(), d.sim_global_time(), 0);
                let image = crate::sample::FrameBuf::from(vec![0u8; 4]);
                let samples = frameset_samples(&camera_stream_topics(&d.name, &profile), std::array::from_fn(|_| (true, 0.001, image.clone())), &ts, 1.0, 0, crate::sample::HostTime { mono_ns: 0, real_ns: 0 });
                assert_eq!(samples.len(), 8);
                assert!(samples.iter().all(|s| s.device_time.domain == want && s.device_time == ts.device_time(1.001)));
            }
        }
    }

    #[test]
    fn the_wander_has_the_stated_spread() {
        let g = GlobalTimeError::random(&mut Rng::new(9));
        let knots: Vec<f64> = (0..4000).map(|k| g.at(k as f64) - g.offset_s).collect();
        let sd = (knots.iter().map(|x| x * x).sum::<f64>() / knots.len() as f64).sqrt();
        assert!((sd / GLOBAL_WANDER_SIGMA_S - 1.0).abs() < 0.1, "{sd}");
    }
}
