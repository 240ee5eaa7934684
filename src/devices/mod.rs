//! Producers for the box's serial devices: the Xsens MTi-300 IMU ([`mti300`]) and the u-blox
//! ZED-F9P RTK receiver ([`zed_f9p`]), over the driver crates `sensorbox-xsens` and
//! `sensorbox-ublox`. Each opens its port, runs the device's configuration dialogue, and then
//! turns what it reads into [`Sample`](crate::sample::Sample)s of the one sample model. The
//! simulated box runs the same producers against byte-level emulators (`sim::serial`).

pub mod corrections;
pub mod mti300;
pub mod realsense;
pub mod zed_f9p;

use std::collections::BTreeMap;

use crate::config::{DeviceConfig, DeviceKind};
use crate::daemon::device::{DeviceError, Producer};
use crate::sample::TimeDomain;
use crate::session::manifest::{DeviceInfo, StreamInfo};
use crate::session::ros2::encode::StaticTransform;
use crate::session::ros2::Qos;
use crate::session::writer::StreamDef;

pub use mti300::Mti300;
pub use zed_f9p::ZedF9p;

/// Open a real serial device of the box from its configuration entry.
pub fn open(cfg: &DeviceConfig) -> Result<Box<dyn Producer>, DeviceError> {
    match cfg.kind {
        DeviceKind::Mti300 => Ok(Box::new(Mti300::open(cfg)?)),
        DeviceKind::ZedF9p => Ok(Box::new(ZedF9p::open(cfg)?)),
        other => Err(DeviceError::NotBuiltIn {
            device: cfg.name.clone(),
            kind: other.as_str().into(),
            why: "src/devices opens only the serial devices mti300 and zed-f9p".into(),
        }),
    }
}

/// `<name>_link`: the ROS frame of a serial device, mounted in `sb` as the config says.
pub fn link_frame(cfg: &DeviceConfig) -> String {
    format!("{}_link", cfg.name)
}

/// The `sb -> <name>_link` static transform.
pub fn mount_frames(cfg: &DeviceConfig) -> Vec<StaticTransform> {
    vec![StaticTransform { parent: "sb".into(), child: link_frame(cfg), pose: cfg.mount.pose() }]
}

/// A stream definition with its manifest entry.
pub fn stream(topic: &str, ros_type: &str, device: &str, frame: &str, rate_hz: f64, domain: TimeDomain) -> (StreamDef, StreamInfo) {
    (
        StreamDef::new(topic, ros_type, Qos::Reliable),
        StreamInfo {
            device: device.into(),
            ros_type: ros_type.into(),
            frame_id: frame.into(),
            nominal_rate_hz: rate_hz,
            time_domain: domain,
            messages: 0,
        },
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
    }
}

/// The configured port, or a `Failed` error naming the missing key.
pub fn port_of(cfg: &DeviceConfig) -> Result<String, DeviceError> {
    cfg.port.clone().ok_or_else(|| DeviceError::Failed {
        device: cfg.name.clone(),
        reason: format!("device kind {} needs `port` (e.g. /dev/ttyUSB0) in its [[device]] table", cfg.kind.as_str()),
    })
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
    fn other_kinds_are_not_built_in_and_a_missing_port_is_named() {
        let text = "[[device]]\nname = \"cam\"\nkind = \"d435\"\n[[device]]\nname = \"imu\"\nkind = \"mti300\"\n";
        let cfg = crate::config::BoxConfig::parse(text, std::path::Path::new("t.toml")).unwrap();
        let e = open(&cfg.devices[0]).err().unwrap();
        assert!(matches!(e, DeviceError::NotBuiltIn { .. }), "{e}");
        let e = open(&cfg.devices[1]).err().unwrap().to_string();
        assert!(e.contains("imu") && e.contains("`port`"), "{e}");
    }

    #[test]
    fn an_absent_port_is_a_clear_failure() {
        let text = "[[device]]\nname = \"gnss\"\nkind = \"zed-f9p\"\nport = \"/dev/does-not-exist-sensorbox\"\n";
        let cfg = crate::config::BoxConfig::parse(text, std::path::Path::new("t.toml")).unwrap();
        let e = open(&cfg.devices[0]).err().unwrap().to_string();
        assert!(e.contains("gnss") && e.contains("/dev/does-not-exist-sensorbox"), "{e}");
    }
}
