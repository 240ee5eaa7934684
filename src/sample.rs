//! The one sample model shared by the daemon (producers, recorder) and the reader stage.
//!
//! A [`Sample`] is what a device produced, as it arrived at the host: which stream it belongs to,
//! the device's own sequence number (gaps are drops at the source), the device's timestamp in its
//! own time domain, the host's receive times, and the payload. Nothing here knows about files,
//! threads or devices: drivers fill it in, the recorder writes it, the reader gets it back.

use std::sync::Arc;

use crate::geom::{Quat, Vec3};

/// Name of a stream: its ROS 2 topic (`/cam_front/color/image_raw`, `/imu/data`, ...).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct StreamId(pub Arc<str>);

impl StreamId {
    pub fn new(topic: &str) -> Self {
        StreamId(Arc::from(topic))
    }
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for StreamId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// Which clock a device timestamp was read from. The reader stage maps every domain onto one
/// session clock (see `docs/time-model.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimeDomain {
    /// The device's free-running clock (RealSense hardware clock, Xsens SampleTimeFine, T265).
    /// Arbitrary epoch, its own rate: only differences are meaningful until mapped.
    Device,
    /// GNSS time of the receiver, expressed as nanoseconds since the Unix epoch (UTC).
    Gnss,
    /// The host's realtime clock (a device without a clock of its own, or RealSense global time).
    Host,
}

/// A timestamp read from a device, with its domain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceTime {
    pub domain: TimeDomain,
    /// Nanoseconds in `domain` (for `Device`, since the device's own epoch).
    pub ns: i64,
}

/// When the host received the sample, read as close to the read() as possible.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct HostTime {
    /// CLOCK_MONOTONIC, ns: for rates, gaps and latencies (never jumps).
    pub mono_ns: u64,
    /// CLOCK_REALTIME, ns since the Unix epoch: for the session clock and `log_time`.
    pub real_ns: u64,
}

impl HostTime {
    /// Both host clocks, read now.
    pub fn now() -> Self {
        HostTime { mono_ns: clock_ns(libc::CLOCK_MONOTONIC), real_ns: clock_ns(libc::CLOCK_REALTIME) }
    }
}

fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own; both clocks always exist on Linux.
    unsafe { libc::clock_gettime(clock, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// One sample of one stream.
#[derive(Debug, Clone)]
pub struct Sample {
    pub stream: StreamId,
    /// The device's own counter (frame number, packet counter, iTOW epoch index). A gap is a
    /// drop at the source; the recorder writes it as the MCAP message `sequence`.
    pub seq: u64,
    pub device_time: DeviceTime,
    pub host_time: HostTime,
    /// Best estimate of the acquisition time on the session clock (realtime ns), filled in by
    /// the producer (see `docs/time-model.md`); it becomes `header.stamp`.
    pub stamp_ns: i64,
    /// ROS `frame_id` of the sensor that produced it.
    pub frame_id: Arc<str>,
    pub payload: Payload,
}

impl Sample {
    /// Raw bytes that carry no device time of their own (a forwarded correction stream, a
    /// device's raw packets): device time and stamp are the host's real time of arrival.
    pub fn raw_at_host(stream: StreamId, seq: u64, host: HostTime, frame_id: Arc<str>, bytes: Arc<[u8]>) -> Sample {
        let ns = host.real_ns as i64;
        Sample { stream, seq, device_time: DeviceTime { domain: TimeDomain::Host, ns }, host_time: host, stamp_ns: ns, frame_id, payload: Payload::Raw(bytes) }
    }
}

/// What a sample carries.
#[derive(Debug, Clone)]
pub enum Payload {
    Image(Image),
    Imu(Imu),
    MagneticField(MagneticField),
    Odometry(Odometry),
    Fix(GnssFix),
    /// A position fix as another system recorded it (`sensor_msgs/NavSatFix`, written field
    /// for field: an imported ROS recording's status and covariance type are kept).
    NavSatFix(NavSatFix),
    /// Calibration of an image stream, sent with each of its frames (as `camera_info`).
    CameraInfo(Arc<Intrinsics>),
    /// Bytes exactly as read from a serial device, for decoding again later.
    Raw(Arc<[u8]>),
    /// A velocity with covariance (`geometry_msgs/TwistWithCovarianceStamped`), e.g. GNSS velocity.
    Twist(TwistWithCovariance),
    /// A component's status (`diagnostic_msgs/DiagnosticStatus`), e.g. the RTK state per epoch.
    Diagnostic(Arc<DiagnosticStatus>),
}

/// Linear and angular velocity with a row-major 6x6 covariance over (x, y, z, rot x, rot y,
/// rot z), in the sample's `frame_id`.
#[derive(Debug, Clone, PartialEq)]
pub struct TwistWithCovariance {
    /// m/s
    pub linear: Vec3,
    /// rad/s
    pub angular: Vec3,
    pub cov: [f64; 36],
}

/// Level values of `diagnostic_msgs/DiagnosticStatus`.
pub mod diagnostic_level {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;
    pub const STALE: u8 = 3;
}

/// `diagnostic_msgs/DiagnosticStatus`: a level, a name, a message and key/value pairs.
#[derive(Debug, Clone, PartialEq)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<(String, String)>,
}

/// Pixel layouts the cameras produce; names are the ROS `sensor_msgs/Image` encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum PixelFormat {
    #[serde(rename = "rgb8")]
    Rgb8,
    /// Depth in device units (multiply by the depth scale for metres); ROS `16UC1`.
    #[serde(rename = "16UC1")]
    Z16,
    #[serde(rename = "mono8")]
    Y8,
}

impl PixelFormat {
    pub fn ros_encoding(self) -> &'static str {
        match self {
            PixelFormat::Rgb8 => "rgb8",
            PixelFormat::Z16 => "16UC1",
            PixelFormat::Y8 => "mono8",
        }
    }
    pub fn from_ros_encoding(s: &str) -> Option<Self> {
        match s {
            "rgb8" => Some(PixelFormat::Rgb8),
            "16UC1" | "mono16" => Some(PixelFormat::Z16),
            "mono8" | "8UC1" => Some(PixelFormat::Y8),
            _ => None,
        }
    }
    pub fn bytes_per_pixel(self) -> u32 {
        match self {
            PixelFormat::Rgb8 => 3,
            PixelFormat::Z16 => 2,
            PixelFormat::Y8 => 1,
        }
    }
}

/// A camera frame's pixels: shared, with room in front for the recorder's message header
/// (`crates/framebuf` says why). Producers build them with `FrameBuf::new` or
/// `FrameBuf::copy_from_slice`; the realsense driver's frames are already one.
pub use sensorbox_framebuf::FrameBuf;

/// A camera frame. `data` is shared so a frame can go to the recorder and to a live preview
/// without a copy.
#[derive(Debug, Clone)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// Bytes per row.
    pub step: u32,
    pub data: FrameBuf,
}

/// Pinhole intrinsics of one image stream, as `sensor_msgs/CameraInfo` carries them.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub ppx: f64,
    pub ppy: f64,
    /// ROS distortion model name (`plumb_bob` for RealSense Brown-Conrady).
    pub model: String,
    pub coeffs: Vec<f64>,
}

/// An IMU sample in the sensor's frame. Covariances are row-major 3x3; a first element of -1
/// means "not provided", as in `sensor_msgs/Imu`.
#[derive(Debug, Clone, PartialEq)]
pub struct Imu {
    pub orientation: Option<Quat>,
    pub orientation_cov: [f64; 9],
    /// rad/s
    pub angular_velocity: Vec3,
    pub angular_velocity_cov: [f64; 9],
    /// m/s^2, specific force (gravity included, as accelerometers measure).
    pub linear_acceleration: Vec3,
    pub linear_acceleration_cov: [f64; 9],
}

/// Magnetic field in tesla.
#[derive(Debug, Clone, PartialEq)]
pub struct MagneticField {
    pub field: Vec3,
    pub cov: [f64; 9],
}

/// A pose with twist, as `nav_msgs/Odometry`: pose of `child_frame_id` in `frame_id`.
#[derive(Debug, Clone, PartialEq)]
pub struct Odometry {
    pub child_frame_id: Arc<str>,
    pub position: Vec3,
    pub orientation: Quat,
    /// Row-major 6x6 over (x, y, z, rot x, rot y, rot z).
    pub pose_cov: [f64; 36],
    /// Linear velocity in the child frame, m/s.
    pub linear_velocity: Vec3,
    /// Angular velocity in the child frame, rad/s.
    pub angular_velocity: Vec3,
    pub twist_cov: [f64; 36],
}

/// The RTK carrier-phase solution and the kind of position fix: the receiver's own types (one
/// definition from the driver to the file and back; `session::topics` names the RTK states).
pub use sensorbox_ublox::ubx::{CarrierSolution, FixType};

/// A GNSS position solution.
#[derive(Debug, Clone, PartialEq)]
pub struct GnssFix {
    /// WGS84 degrees.
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Height above the WGS84 ellipsoid, m (what NavSatFix's `altitude` means).
    pub height_m: f64,
    /// Height above mean sea level, m.
    pub h_msl_m: f64,
    pub fix_type: FixType,
    pub carrier: CarrierSolution,
    pub num_sv: u8,
    /// 1-sigma horizontal and vertical accuracy estimates, m.
    pub h_acc_m: f64,
    pub v_acc_m: f64,
    /// Position covariance in ENU, row-major 3x3, m^2 (NavSatFix's convention).
    pub position_cov_enu: [f64; 9],
    /// Velocity in ENU, m/s.
    pub vel_enu: Vec3,
    /// 1-sigma speed accuracy, m/s.
    pub s_acc_mps: f64,
}

/// `sensor_msgs/NavSatFix` as recorded by any receiver: status -1 no fix, 0 fix, 1 SBAS, 2
/// GBAS (RTK); covariance type 0 unknown, 1 approximated, 2 diagonal known, 3 known.
#[derive(Debug, Clone, PartialEq)]
pub struct NavSatFix {
    pub status: i8,
    pub service: u16,
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    /// ENU, row-major 3x3, m².
    pub position_covariance: [f64; 9],
    pub position_covariance_type: u8,
}

/// An unset covariance (`-1` in the first element), as `sensor_msgs` defines it.
pub const COV3_UNKNOWN: [f64; 9] = [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];

/// A diagonal 3x3 covariance from 1-sigma values.
pub fn cov3_diag(s: [f64; 3]) -> [f64; 9] {
    let mut c = [0.0; 9];
    for i in 0..3 {
        c[i * 4] = s[i] * s[i];
    }
    c
}

/// A diagonal 6x6 covariance from 1-sigma values.
pub fn cov6_diag(s: [f64; 6]) -> [f64; 36] {
    let mut c = [0.0; 36];
    for i in 0..6 {
        c[i * 7] = s[i] * s[i];
    }
    c
}
