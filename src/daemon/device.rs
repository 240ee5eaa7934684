//! A device as the daemon sees it: something that describes its streams once and then yields
//! samples, each call blocking until the device has produced some. One thread per device runs
//! it (see `producer.rs`); the device code itself never sees channels, files or sessions.

use std::sync::Arc;

use crate::geom::Pose;
use crate::sample::Sample;
use crate::session::manifest::{DeviceInfo, StreamInfo};
use crate::session::ros2::encode::StaticTransform;
use crate::session::writer::StreamDef;

/// What a device will write, known once it is open: manifest entry, streams, static frames.
#[derive(Debug, Clone)]
pub struct DeviceDescription {
    pub name: String,
    pub info: DeviceInfo,
    pub streams: Vec<(StreamDef, StreamInfo)>,
    pub frames: Vec<StaticTransform>,
}

impl DeviceDescription {
    pub fn mount(&self) -> Pose {
        self.info.extrinsics
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// The device is gone (unplugged, port closed): the daemon reports it lost and reopens it.
    #[error("{device}: lost: {reason}")]
    Lost { device: String, reason: String },
    /// No sample within the device's own timeout; the daemon counts it and keeps reading.
    #[error("{device}: no data for {seconds:.1} s")]
    Silent { device: String, seconds: f64 },
    /// The device cannot be opened or configured as the config asks.
    #[error("{device}: {reason}")]
    Failed { device: String, reason: String },
    /// This build has no driver for the kind.
    #[error("{device}: device kind {kind} is not built into this sensorbox ({why})")]
    NotBuiltIn { device: String, kind: String, why: String },
    /// A finite source (a simulated run) has no more samples.
    #[error("{device}: end of data")]
    Ended { device: String },
}

/// A device that produces samples. `next` blocks until the device has produced samples; it
/// returns them in arrival order with their host receive times already read.
pub trait Producer: Send {
    fn describe(&self) -> DeviceDescription;
    fn next(&mut self) -> Result<Vec<Sample>, DeviceError>;
    /// Live figures the device keeps besides its samples (e.g. the RTK correction link),
    /// shown by `status`; read from the control thread while the producer runs.
    fn live_status(&self) -> Option<Arc<dyn LiveStatus>> {
        None
    }
}

/// A device's own live status: `status` puts `snapshot()` under `key()` in the device's
/// object. Computed when asked, so ages are current; it must be cheap and never block long.
pub trait LiveStatus: Send + Sync {
    fn key(&self) -> &'static str;
    fn snapshot(&self) -> serde_json::Value;
}
