//! The device layer: what a device is to everyone who reads one ([`producer`]: `Producer`,
//! `DeviceDescription`, `DeviceError`, `LiveStatus`, the injected `Clock`), the one table that
//! opens a device of any configured kind ([`open`]), and the producers of the box's real
//! devices: the Xsens MTi-300 IMU ([`mti300`]), the u-blox ZED-F9P RTK receiver ([`zed_f9p`],
//! with its correction link [`corrections`]) over the driver crates `sensorbox-xsens` and
//! `sensorbox-ublox`, and the RealSense cameras ([`realsense`]). Each opens its port, runs the
//! device's configuration dialogue, and then turns what it reads into
//! [`Sample`](crate::sample::Sample)s of the one sample model.
//!
//! Dependencies point one way: the daemon, `sensorbox sim` and `import-bag` use this layer;
//! it uses neither. The simulated kinds are a device family the caller brings to the table
//! ([`DeviceFamily`]; `sim::devices` is the simulator's), which runs these same producers
//! against byte-level emulators and on a virtual clock offline.

pub mod camera_streams;
pub mod corrections;
pub mod mti300;
pub mod producer;
pub mod realsense;
pub mod zed_f9p;

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::config::{DeviceConfig, DeviceKind};
use crate::sample::TimeDomain;
use crate::session::manifest::{DeviceInfo, StreamInfo};
use crate::session::ros2::encode::StaticTransform;
use crate::session::ros2::Qos;
use crate::session::writer::StreamDef;

pub use mti300::Mti300;
pub use producer::{wall_clock, Cause, Clock, DeviceDescription, DeviceError, LiveStatus, Producer, WallClock};
pub use zed_f9p::ZedF9p;

/// A family of device kinds opened outside this layer (the simulator's `sim-*` kinds), as a
/// driver table entry: given a configuration entry of one of its kinds, an open producer.
pub trait DeviceFamily: Send + Sync {
    fn open(&self, cfg: &DeviceConfig) -> Result<Box<dyn Producer>, DeviceError>;
}

/// What opening a device needs besides its configuration entry.
#[derive(Clone)]
pub struct OpenContext {
    /// Where the real producers read host time.
    pub clock: Arc<dyn Clock>,
    /// Opens the `sim-*` kinds; `None` where no simulated world exists.
    pub simulated: Option<Arc<dyn DeviceFamily>>,
}

impl OpenContext {
    /// Real devices on the wall clock, no simulated family.
    pub fn live() -> Self {
        OpenContext { clock: wall_clock(), simulated: None }
    }
}

/// Opens a device of any configured kind: the one driver table (as gpsd keeps one).
pub fn open(cfg: &DeviceConfig, ctx: &OpenContext) -> Result<Box<dyn Producer>, DeviceError> {
    match cfg.kind {
        DeviceKind::Mti300 => {
            let mut opts = mti300::Mti300Options::for_config(cfg)?;
            opts.clock = ctx.clock.clone();
            Ok(Box::new(Mti300::open_with(cfg, opts)?))
        }
        DeviceKind::ZedF9p => {
            let path = port_of(cfg)?;
            let mut opts = zed_f9p::ZedF9pOptions::for_config(cfg, &path);
            opts.clock = ctx.clock.clone();
            Ok(Box::new(ZedF9p::open_with(cfg, &path, opts)?))
        }
        #[cfg(feature = "realsense")]
        DeviceKind::D435 | DeviceKind::T265 => realsense::open(cfg, ctx.clock.clone()),
        #[cfg(not(feature = "realsense"))]
        DeviceKind::D435 | DeviceKind::T265 => Err(DeviceError::NotBuiltIn {
            device: cfg.name.clone(),
            kind: cfg.kind.as_str().into(),
            why: "RealSense support (realsense-rust behind the `realsense` cargo feature) is not in this build".into(),
        }),
        DeviceKind::SimD435 | DeviceKind::SimT265 | DeviceKind::SimMti300 | DeviceKind::SimZedF9p | DeviceKind::SimGroundTruth => match &ctx.simulated {
            Some(family) => family.open(cfg),
            None => Err(DeviceError::NotBuiltIn {
                device: cfg.name.clone(),
                kind: cfg.kind.as_str().into(),
                why: "simulated kinds need a simulated world (`sensorbox sim`, or the daemon with sim-* devices)".into(),
            }),
        },
    }
}

/// `<name>_link`: the ROS frame of a serial device, mounted in `sb` as the config says.
pub fn link_frame(cfg: &DeviceConfig) -> String {
    crate::session::topics::link_frame(&cfg.name)
}

/// The `sb -> <name>_link` static transform.
pub fn mount_frames(cfg: &DeviceConfig) -> Vec<StaticTransform> {
    vec![StaticTransform { parent: crate::session::topics::BOX_FRAME.into(), child: link_frame(cfg), pose: cfg.mount.pose() }]
}

/// A stream definition with its manifest entry (reliable QoS).
pub fn stream(topic: &str, ros_type: &str, device: &str, frame: &str, rate_hz: f64, domain: TimeDomain) -> (StreamDef, StreamInfo) {
    stream_with_qos(topic, ros_type, Qos::Reliable, device, frame, rate_hz, domain)
}

/// [`stream`] with its QoS (camera images are `SensorData`: best effort, as realsense-ros).
pub fn stream_with_qos(topic: &str, ros_type: &str, qos: Qos, device: &str, frame: &str, rate_hz: f64, domain: TimeDomain) -> (StreamDef, StreamInfo) {
    (
        StreamDef::new(topic, ros_type, qos),
        StreamInfo { device: device.into(), ros_type: ros_type.into(), frame_id: frame.into(), nominal_rate_hz: rate_hz, time_domain: domain, messages: 0 },
    )
}

/// A manifest entry with what every device has; drivers add serial, firmware and details.
pub fn base_info(cfg: &DeviceConfig, model: &str) -> DeviceInfo {
    DeviceInfo {
        kind: cfg.kind.as_str().into(),
        model: model.into(),
        serial: cfg.serial.clone().unwrap_or_default(),
        firmware: String::new(),
        files: Vec::new(),
        extrinsics: cfg.mount.pose(),
        intrinsics: BTreeMap::new(),
        depth_scale: None,
        details: BTreeMap::new(),
        drops_source: 0,
        drops_queue: 0,
        link: None,
    }
}

/// The configured port, or a `Failed` error naming the missing key.
pub fn port_of(cfg: &DeviceConfig) -> Result<String, DeviceError> {
    cfg.port
        .clone()
        .ok_or_else(|| DeviceError::failed(&cfg.name, format!("device kind {} needs `port` (e.g. /dev/ttyUSB0) in its [[device]] table", cfg.kind.as_str())))
}

/// Unwraps a counter of `bits` bits into a monotonically increasing u64 (a wrap is a step
/// back by more than half the range; smaller steps back are resets and are kept as they are).
#[derive(Debug, Clone, Copy, Default)]
pub struct CounterUnwrap {
    last: Option<u64>,
    high: u64,
}

impl CounterUnwrap {
    pub fn push(&mut self, value: u64, bits: u32) -> u64 {
        let range = 1u64 << bits;
        if let Some(last) = self.last {
            if value < last && last - value > range / 2 {
                self.high += range;
            }
        }
        self.last = Some(value);
        self.high + value
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counter_unwraps_across_wrap() {
        let mut u = CounterUnwrap::default();
        let seq: Vec<u64> = [65534u64, 65535, 0, 1, 3].iter().map(|&v| u.push(v, 16)).collect();
        assert_eq!(seq, vec![65534, 65535, 65536, 65537, 65539]);
    }

    #[test]
    fn simulated_kinds_without_a_world_are_not_built_in_and_a_missing_port_is_named() {
        let text = "[[device]]\nname = \"cam\"\nkind = \"sim-d435\"\n[[device]]\nname = \"imu\"\nkind = \"mti300\"\n";
        let cfg = crate::config::BoxConfig::parse(text, std::path::Path::new("t.toml")).unwrap();
        let e = open(&cfg.devices[0], &OpenContext::live()).err().unwrap();
        assert!(matches!(e, DeviceError::NotBuiltIn { .. }), "{e}");
        let e = open(&cfg.devices[1], &OpenContext::live()).err().unwrap().to_string();
        assert!(e.contains("imu") && e.contains("`port`"), "{e}");
    }

    #[test]
    fn an_absent_port_is_a_clear_failure() {
        let text = "[[device]]\nname = \"gnss\"\nkind = \"zed-f9p\"\nport = \"/dev/does-not-exist-sensorbox\"\n";
        let cfg = crate::config::BoxConfig::parse(text, std::path::Path::new("t.toml")).unwrap();
        let e = open(&cfg.devices[0], &OpenContext::live()).err().unwrap();
        assert!(std::error::Error::source(&e).is_some(), "the port's own error is kept: {e:?}");
        let e = e.to_string();
        assert!(e.contains("gnss") && e.contains("/dev/does-not-exist-sensorbox"), "{e}");
    }
}
