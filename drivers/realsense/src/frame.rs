//! Plain frame structs: what a RealSense frame becomes once it is out of the SDK. Nothing here
//! refers to librealsense; the `sdk` module fills these in.


pub use sensorbox_framebuf::FrameBuf;

use crate::time::ClockDomain;

/// A stream of a RealSense camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum StreamKind {
    Color,
    Depth,
    /// Infrared imager 1 (left) or 2 (right).
    Infrared(u8),
    /// T265 fisheye imager 1 or 2.
    Fisheye(u8),
    Pose,
}

impl StreamKind {
    /// realsense-ros stream name: `color`, `depth`, `infra1`, `infra2`, `fisheye1`, `pose`.
    pub fn name(self) -> String {
        match self {
            StreamKind::Color => "color".into(),
            StreamKind::Depth => "depth".into(),
            StreamKind::Infrared(i) => format!("infra{i}"),
            StreamKind::Fisheye(i) => format!("fisheye{i}"),
            StreamKind::Pose => "pose".into(),
        }
    }
}

/// Pixel layouts the box records.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    Rgb8,
    /// Depth in device units (times the depth scale = metres), little-endian u16.
    Z16,
    Y8,
}

impl PixelFormat {
    pub fn bytes_per_pixel(self) -> u32 {
        match self {
            PixelFormat::Rgb8 => 3,
            PixelFormat::Z16 => 2,
            PixelFormat::Y8 => 1,
        }
    }
}

/// Pinhole intrinsics with the SDK's distortion model, values as the SDK gives them (f32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub ppx: f32,
    pub ppy: f32,
    /// librealsense's model name (`brown-conrady`, `inverse-brown-conrady`, `kannala-brandt4`,
    /// `none`, ...).
    pub model: &'static str,
    pub coeffs: [f32; 5],
}

impl Intrinsics {
    /// The ROS `distortion_model` name realsense-ros writes for this model.
    pub fn ros_model(&self) -> &'static str {
        match self.model {
            "kannala-brandt4" | "ftheta" => "equidistant",
            _ => "plumb_bob",
        }
    }
}

/// A rigid transform between two streams as librealsense defines it: a point `p` in the `from`
/// stream's frame is `R p + t` in the `to` stream's frame; `rotation` is column-major.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extrinsics {
    pub rotation: [f32; 9],
    /// Metres.
    pub translation: [f32; 3],
}

impl Extrinsics {
    /// `R` as a row-major 3x3 in f64.
    pub fn rotation_rows(&self) -> [[f64; 3]; 3] {
        let r = &self.rotation;
        // Column-major storage: element (row i, col j) is r[j*3 + i].
        std::array::from_fn(|i| std::array::from_fn(|j| r[j * 3 + i] as f64))
    }

    /// The inverse transform (`to` → `from`): `Rᵀ`, `-Rᵀ t`.
    pub fn inverse(&self) -> Extrinsics {
        let m = self.rotation_rows();
        let t = self.translation.map(|x| x as f64);
        let mut rotation = [0f32; 9];
        for i in 0..3 {
            for j in 0..3 {
                // Inverse is Rᵀ: inverse(i,j) = R(j,i), stored column-major at j*3+i.
                rotation[j * 3 + i] = m[j][i] as f32;
            }
        }
        let translation = std::array::from_fn(|i| -(0..3).map(|k| m[k][i] * t[k]).sum::<f64>() as f32);
        Extrinsics { rotation, translation }
    }
}

/// The per-frame metadata the box keeps (librealsense `rs2_frame_metadata_value`). `None` when
/// the frame does not carry it (unpatched kernel, a stream without it, a bag without it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameMetadata {
    /// Camera clock at the middle of exposure, µs (`FRAME_TIMESTAMP`).
    pub frame_timestamp_us: Option<i64>,
    /// Camera clock at the start of exposure... as the firmware reports it, µs
    /// (`SENSOR_TIMESTAMP`).
    pub sensor_timestamp_us: Option<i64>,
    /// Host realtime ms when the frame reached librealsense (`TIME_OF_ARRIVAL`).
    pub time_of_arrival_ms: Option<i64>,
    /// Host kernel timestamp of the UVC payload, ms (`BACKEND_TIMESTAMP`).
    pub backend_timestamp_ms: Option<i64>,
    /// Exposure time, µs (`ACTUAL_EXPOSURE`).
    pub exposure_us: Option<i64>,
    pub gain: Option<i64>,
    pub laser_power: Option<i64>,
    pub emitter_mode: Option<i64>,
    pub actual_fps: Option<i64>,
    /// Hardware frame counter (`FRAME_COUNTER`); `frame_number` is what the SDK numbers.
    pub frame_counter: Option<i64>,
}

impl FrameMetadata {
    /// Present fields as (name, value), for a key/value metadata message.
    pub fn fields(&self) -> Vec<(&'static str, i64)> {
        [
            ("frame_timestamp_us", self.frame_timestamp_us),
            ("sensor_timestamp_us", self.sensor_timestamp_us),
            ("time_of_arrival_ms", self.time_of_arrival_ms),
            ("backend_timestamp_ms", self.backend_timestamp_ms),
            ("exposure_us", self.exposure_us),
            ("gain", self.gain),
            ("laser_power", self.laser_power),
            ("emitter_mode", self.emitter_mode),
            ("actual_fps", self.actual_fps),
            ("frame_counter", self.frame_counter),
        ]
        .into_iter()
        .filter_map(|(k, v)| v.map(|v| (k, v)))
        .collect()
    }
}

/// An image frame, copied once out of the SDK's buffer (librealsense's frame pool is small: a
/// frame held in the recorder's queue would stall the camera, so the bytes are copied out).
#[derive(Debug, Clone)]
pub struct VideoFrame {
    pub stream: StreamKind,
    pub frame_number: u64,
    /// librealsense timestamp, ms, in `domain`.
    pub timestamp_ms: f64,
    pub domain: ClockDomain,
    pub metadata: FrameMetadata,
    pub width: u32,
    pub height: u32,
    /// Bytes per row.
    pub stride: u32,
    pub format: PixelFormat,
    /// With room in front for the recorder's message header (`sensorbox_framebuf`).
    pub data: FrameBuf,
}

/// T265 tracking confidence (`tracker_confidence`, `mapper_confidence`: 0..=3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Confidence {
    Failed = 0,
    Low = 1,
    Medium = 2,
    High = 3,
}

impl Confidence {
    pub fn from_level(v: u32) -> Confidence {
        match v {
            0 => Confidence::Failed,
            1 => Confidence::Low,
            2 => Confidence::Medium,
            _ => Confidence::High,
        }
    }
}

/// A T265 pose sample, in the T265's pose frame conventions (as the SDK gives it).
#[derive(Debug, Clone, PartialEq)]
pub struct PoseSample {
    pub frame_number: u64,
    pub timestamp_ms: f64,
    pub domain: ClockDomain,
    pub metadata: FrameMetadata,
    /// m
    pub translation: [f32; 3],
    /// m/s
    pub velocity: [f32; 3],
    pub acceleration: [f32; 3],
    /// Quaternion x, y, z, w.
    pub rotation: [f32; 4],
    /// rad/s
    pub angular_velocity: [f32; 3],
    pub angular_acceleration: [f32; 3],
    pub tracker: Confidence,
    pub mapper: Confidence,
}

/// A frame out of a camera.
#[derive(Debug, Clone)]
pub enum Frame {
    Video(VideoFrame),
    Pose(PoseSample),
}

impl Frame {
    pub fn stream(&self) -> StreamKind {
        match self {
            Frame::Video(v) => v.stream,
            Frame::Pose(_) => StreamKind::Pose,
        }
    }
    pub fn frame_number(&self) -> u64 {
        match self {
            Frame::Video(v) => v.frame_number,
            Frame::Pose(p) => p.frame_number,
        }
    }
}

/// Base variances of realsense-ros (`linear_accel_cov`, `angular_velocity_cov` defaults).
const POSE_VAR: f64 = 0.01;
const TWIST_VAR: f64 = 0.01;

/// Pose and twist covariances (row-major 6x6, diagonal) for a T265 sample.
///
/// realsense-ros scales a base variance by `10^(3 - tracker_confidence)` for the pose and
/// `10^(1 - tracker_confidence)` for the twist. The pose here uses the lower of tracker and
/// mapper confidence: without a confident map the position drifts even when tracking is good.
/// The twist depends on tracking only.
pub fn pose_covariance(tracker: Confidence, mapper: Confidence) -> ([f64; 36], [f64; 36]) {
    let pose_level = tracker.min(mapper) as i32;
    let pose_var = POSE_VAR * 10f64.powi(3 - pose_level);
    let twist_var = TWIST_VAR * 10f64.powi(1 - tracker as i32);
    let diag = |v: f64| {
        let mut c = [0.0; 36];
        for i in 0..6 {
            c[i * 7] = v;
        }
        c
    };
    (diag(pose_var), diag(twist_var))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_names_follow_realsense_ros() {
        let names: Vec<_> = [StreamKind::Color, StreamKind::Depth, StreamKind::Infrared(1), StreamKind::Infrared(2), StreamKind::Fisheye(1), StreamKind::Pose]
            .iter()
            .map(|s| s.name())
            .collect();
        assert_eq!(names, ["color", "depth", "infra1", "infra2", "fisheye1", "pose"]);
    }

    #[test]
    fn extrinsics_inverse_round_trips_a_point() {
        // About y by 0.3 rad, stored column-major, plus a translation.
        let (s, c) = (0.3f32.sin(), 0.3f32.cos());
        let e = Extrinsics { rotation: [c, 0.0, -s, 0.0, 1.0, 0.0, s, 0.0, c], translation: [0.015, -0.002, 0.1] };
        let apply = |e: &Extrinsics, p: [f64; 3]| {
            let r = e.rotation_rows();
            std::array::from_fn::<f64, 3, _>(|i| (0..3).map(|k| r[i][k] * p[k]).sum::<f64>() + e.translation[i] as f64)
        };
        let p = [0.5, -1.0, 2.0];
        let back = apply(&e.inverse(), apply(&e, p));
        for i in 0..3 {
            assert!((back[i] - p[i]).abs() < 1e-6, "{back:?}");
        }
        // Row 0 of R is (c, 0, s): x' = c x + s z.
        assert_eq!(e.rotation_rows()[0], [c as f64, 0.0, s as f64]);
    }

    #[test]
    fn covariance_grows_as_confidence_falls() {
        let (p_high, t_high) = pose_covariance(Confidence::High, Confidence::High);
        let (p_low, _) = pose_covariance(Confidence::High, Confidence::Low);
        let (p_fail, t_fail) = pose_covariance(Confidence::Failed, Confidence::High);
        assert_eq!(p_high[0], 0.01);
        assert_eq!(t_high[7], 0.0001);
        assert_eq!(p_low[14], 1.0);
        assert_eq!(p_fail[35], 10.0);
        assert_eq!(t_fail[0], 0.1);
        assert_eq!(p_high[1], 0.0);
    }

    #[test]
    fn metadata_fields_list_only_present_values() {
        let m = FrameMetadata { sensor_timestamp_us: Some(5), exposure_us: Some(8000), ..Default::default() };
        assert_eq!(m.fields(), [("sensor_timestamp_us", 5), ("exposure_us", 8000)]);
    }
}
