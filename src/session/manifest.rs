//! `session.toml`: everything needed to interpret a session's MCAP files without the daemon
//! or its configuration: who wrote it, when, on which host, with which devices, calibrations,
//! extrinsics and time model. Layout documented in `docs/session-format.md`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::geom::Pose;
pub use crate::sample::Intrinsics;
use crate::sample::TimeDomain;
use crate::session::ros2::encode::StaticTransform;

pub const MANIFEST_FILE: &str = "session.toml";
/// Version of the session layout; bumped on incompatible changes.
pub const FORMAT_VERSION: u32 = 1;

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub session: SessionInfo,
    pub time_model: TimeModel,
    /// Devices by name (the name is the MCAP file stem).
    #[serde(default)]
    pub devices: BTreeMap<String, DeviceInfo>,
    /// Streams by topic.
    #[serde(default)]
    pub streams: BTreeMap<String, StreamInfo>,
    /// Static transforms of the sensor box (`sb`) tree, as written to `/tf_static`.
    #[serde(default)]
    pub frames: Vec<StaticTransform>,
    /// Events (marks, splits, device lost/back) in time order.
    #[serde(default)]
    pub events: Vec<Event>,
    /// The effective configuration the recording ran with, verbatim.
    #[serde(default)]
    pub config: toml::Table,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SessionInfo {
    pub format_version: u32,
    pub name: String,
    /// Folder name: `<YYYYmmdd-HHMMSS>-<name>`.
    pub id: String,
    #[serde(default)]
    pub notes: String,
    pub start_utc: String,
    pub start_ns: i64,
    /// Absent while recording or after a crash (until recovered).
    #[serde(default)]
    pub stop_utc: Option<String>,
    #[serde(default)]
    pub stop_ns: Option<i64>,
    /// True once every file was finished cleanly.
    pub finished: bool,
    /// Set by `sensorbox recover` with what it did.
    #[serde(default)]
    pub recovered: Option<String>,
    pub host: String,
    /// `sensorbox daemon`, `sensorbox sim`, ...
    pub recorder: String,
    pub software_version: String,
    pub git_revision: String,
    /// Simulated sessions carry ground truth and their seed.
    #[serde(default)]
    pub simulated: bool,
    #[serde(default)]
    pub seed: Option<u64>,
}

/// How the timestamps in the files relate to each other (`docs/time-model.md`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TimeModel {
    /// The session clock: what `log_time` and `header.stamp` are expressed in.
    pub session_clock: String,
    pub log_time: String,
    pub header_stamp: String,
    pub sequence: String,
}

impl Default for TimeModel {
    fn default() -> Self {
        TimeModel {
            session_clock: "host CLOCK_REALTIME, ns since the Unix epoch (UTC)".into(),
            log_time: "host receive time on the session clock, read when the sample's bytes arrived".into(),
            header_stamp: "best estimate of acquisition time on the session clock: the device timestamp mapped \
                           through the per-stream offset of its time domain (streams[].time_domain)"
                .into(),
            sequence: "MCAP message sequence = the device's own sequence number (frame number, packet counter) \
                       truncated to 32 bits; gaps are drops at the source"
                .into(),
        }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DeviceInfo {
    /// Config kind: `d435`, `t265`, `mti300`, `zed-f9p`, or a `sim-` kind.
    pub kind: String,
    pub model: String,
    #[serde(default)]
    pub serial: String,
    #[serde(default)]
    pub firmware: String,
    /// MCAP files of this device in order (`<name>.mcap`, or `<name>-NNNN.mcap` when split).
    #[serde(default)]
    pub files: Vec<String>,
    /// Pose of the device's reference frame in `sb`.
    pub extrinsics: Pose,
    /// Intrinsics per stream (`color`, `depth`, `infra1`, `infra2`) for cameras.
    #[serde(default)]
    pub intrinsics: BTreeMap<String, Intrinsics>,
    /// Depth unit in metres (RealSense: 0.001).
    #[serde(default)]
    pub depth_scale: Option<f64>,
    /// Free-form facts a driver reports (USB type, PROTVER, product code...).
    #[serde(default)]
    pub details: BTreeMap<String, String>,
    /// Samples dropped: at the source (sequence gaps) and in the recorder's queues.
    #[serde(default)]
    pub drops_source: u64,
    #[serde(default)]
    pub drops_queue: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StreamInfo {
    pub device: String,
    /// ROS 2 type, `pkg/msg/Type`.
    #[serde(rename = "type")]
    pub ros_type: String,
    pub frame_id: String,
    /// Rate the device was configured for, Hz (0 for irregular streams).
    pub nominal_rate_hz: f64,
    pub time_domain: TimeDomain,
    /// Messages written (filled in at stop).
    #[serde(default)]
    pub messages: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Event {
    pub time_ns: i64,
    pub utc: String,
    /// `mark`, `split`, `device-lost`, `device-back`, `disk-low`, ...
    pub kind: String,
    #[serde(default)]
    pub device: Option<String>,
    #[serde(default)]
    pub text: String,
}

#[derive(Debug, thiserror::Error)]
pub enum ManifestError {
    #[error("{path}: cannot read: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a valid session manifest: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: cannot write: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("{dir} is not a session: it has no {MANIFEST_FILE}")]
    NotASession { dir: PathBuf },
}

impl Manifest {
    pub fn load(dir: &Path) -> Result<Manifest, ManifestError> {
        let path = dir.join(MANIFEST_FILE);
        if !path.is_file() {
            return Err(ManifestError::NotASession { dir: dir.to_path_buf() });
        }
        let text = std::fs::read_to_string(&path).map_err(|source| ManifestError::Read { path: path.clone(), source })?;
        toml::from_str(&text).map_err(|e| ManifestError::Parse { path, message: e.to_string() })
    }

    /// Writes atomically (temporary file, fsync, rename): a crash leaves the old or the new one.
    pub fn store(&self, dir: &Path) -> Result<(), ManifestError> {
        let path = dir.join(MANIFEST_FILE);
        let tmp = dir.join(format!(".{MANIFEST_FILE}.tmp"));
        let text = toml::to_string_pretty(self).map_err(|e| ManifestError::Parse { path: path.clone(), message: e.to_string() })?;
        let write = || -> std::io::Result<()> {
            use std::io::Write;
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(b"# sensorbox session manifest: see docs/session-format.md\n")?;
            f.write_all(text.as_bytes())?;
            f.sync_all()?;
            std::fs::rename(&tmp, &path)?;
            std::fs::File::open(dir)?.sync_all()
        };
        write().map_err(|source| ManifestError::Write { path, source })
    }

    /// Nominal rate per topic, for gap detection.
    pub fn nominal_rates(&self) -> BTreeMap<String, f64> {
        self.streams.iter().filter(|(_, s)| s.nominal_rate_hz > 0.0).map(|(t, s)| (t.clone(), s.nominal_rate_hz)).collect()
    }
}
