//! Online estimate of a sample's acquisition time on the session clock (`header.stamp`).
//!
//! A device clock and the host clock differ by an offset and a slow drift; each sample's
//! host receive time is its acquisition time plus a latency that is never negative and often
//! larger than its minimum (USB scheduling, serial bunching). The sliding minimum of
//! `host - device` over a window therefore tracks `offset + minimum latency` (the classic
//! one-way "minimum delay" filter); the window is short enough that drift (tens of ppm) moves
//! the minimum by microseconds. See `docs/time-model.md`.

use std::collections::VecDeque;

use crate::sample::{DeviceTime, TimeDomain};

/// Maps one stream's device timestamps to the session clock.
#[derive(Debug, Clone)]
pub struct StampEstimator {
    window_ns: i64,
    /// (device ns, host - device ns), with offsets increasing from front to back.
    mins: VecDeque<(i64, i64)>,
}

impl StampEstimator {
    pub fn new(window_s: f64) -> Self {
        StampEstimator { window_ns: (window_s * 1e9) as i64, mins: VecDeque::new() }
    }

    /// Best estimate of acquisition time (session clock ns) of a sample stamped `device` that
    /// arrived at `host_real_ns`.
    pub fn stamp(&mut self, device: DeviceTime, host_real_ns: u64) -> i64 {
        match device.domain {
            // Already on an absolute clock.
            TimeDomain::Gnss | TimeDomain::Host => device.ns,
            TimeDomain::Device => {
                let off = host_real_ns as i64 - device.ns;
                while self.mins.back().is_some_and(|&(_, o)| o >= off) {
                    self.mins.pop_back();
                }
                self.mins.push_back((device.ns, off));
                while self.mins.front().is_some_and(|&(d, _)| d < device.ns - self.window_ns) {
                    self.mins.pop_front();
                }
                device.ns + self.mins.front().map(|&(_, o)| o).unwrap_or(off)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_acquisition_time_within_the_minimum_latency() {
        let mut est = StampEstimator::new(10.0);
        let offset = 5_000_000_000_i64;
        let mut worst_late = 0;
        let mut x = 12345u64;
        for k in 0..4000 {
            let t = k * 5_000_000_i64; // 200 Hz for 20 s
            let device = t + t / 50_000; // +20 ppm
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let latency = 1_000_000 + (x >> 40) as i64 % 4_000_000; // 1..5 ms
            let stamp = est.stamp(DeviceTime { domain: TimeDomain::Device, ns: device }, (offset + t + latency) as u64);
            let err = stamp - (offset + t);
            assert!(err >= 0, "estimate earlier than acquisition by {err} ns");
            if k > 400 {
                worst_late = worst_late.max(err);
            }
        }
        // After the window fills, the error is the minimum latency plus drift within a window.
        assert!(worst_late < 1_400_000, "worst {worst_late} ns");
    }
}
