//! CDR encoders for the ROS 2 messages the recorder writes. Field order follows the Humble
//! `.msg` files embedded in `msgs/` (geometry_msgs/Quaternion is x, y, z, w).

use super::cdr::CdrWriter;
use crate::geom::{Pose, Quat, Vec3};
use crate::sample::{CarrierSolution, DiagnosticStatus, FixType, GnssFix, Image, Imu, MagneticField, NavSatFix, Odometry, Payload, TwistWithCovariance};
use crate::sample::Intrinsics;

/// ROS 2 type (`pkg/msg/Type`) of the message a payload becomes.
pub fn ros_type(payload: &Payload) -> &'static str {
    match payload {
        Payload::Image(_) => "sensor_msgs/msg/Image",
        Payload::Imu(_) => "sensor_msgs/msg/Imu",
        Payload::MagneticField(_) => "sensor_msgs/msg/MagneticField",
        Payload::Odometry(_) => "nav_msgs/msg/Odometry",
        Payload::Fix(_) | Payload::NavSatFix(_) => "sensor_msgs/msg/NavSatFix",
        Payload::CameraInfo(_) => "sensor_msgs/msg/CameraInfo",
        Payload::Raw(_) => RAW_BYTES_TYPE,
        Payload::Twist(_) => "geometry_msgs/msg/TwistWithCovarianceStamped",
        Payload::Diagnostic(_) => "diagnostic_msgs/msg/DiagnosticStatus",
    }
}

/// Raw device bytes travel as `std_msgs/UInt8MultiArray`: an existing type every ROS 2 tool
/// decodes, with the bytes in `data` and no layout.
pub const RAW_BYTES_TYPE: &str = "std_msgs/msg/UInt8MultiArray";

fn header(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str) {
    let sec = stamp_ns.div_euclid(1_000_000_000);
    let nsec = stamp_ns.rem_euclid(1_000_000_000);
    w.i32(sec as i32);
    w.u32(nsec as u32);
    w.string(frame_id);
}

fn vec3(w: &mut CdrWriter, v: Vec3) {
    w.f64(v.x);
    w.f64(v.y);
    w.f64(v.z);
}

fn quat(w: &mut CdrWriter, q: Quat) {
    w.f64(q.x);
    w.f64(q.y);
    w.f64(q.z);
    w.f64(q.w);
}

/// Encode a sample's payload with its header into `buf` (reused between calls).
pub fn encode_payload(buf: Vec<u8>, stamp_ns: i64, frame_id: &str, payload: &Payload) -> Vec<u8> {
    let mut w = CdrWriter::new(buf);
    match payload {
        Payload::Image(img) => image(&mut w, stamp_ns, frame_id, img),
        Payload::Imu(imu) => imu_msg(&mut w, stamp_ns, frame_id, imu),
        Payload::MagneticField(m) => mag(&mut w, stamp_ns, frame_id, m),
        Payload::Odometry(o) => odometry(&mut w, stamp_ns, frame_id, o),
        Payload::Fix(f) => nav_sat_fix(&mut w, stamp_ns, frame_id, f),
        Payload::NavSatFix(f) => nav_sat_fix_as_recorded(&mut w, stamp_ns, frame_id, f),
        Payload::Raw(bytes) => uint8_multi_array(&mut w, bytes),
        Payload::CameraInfo(k) => camera_info(&mut w, stamp_ns, frame_id, k),
        Payload::Twist(t) => twist_with_covariance(&mut w, stamp_ns, frame_id, t),
        // DiagnosticStatus has no header: its time is the MCAP log time.
        Payload::Diagnostic(d) => diagnostic_status(&mut w, d),
    }
    w.into_inner()
}

fn image(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str, img: &Image) {
    w.reserve(img.data.len() + 64);
    image_fields(w, stamp_ns, frame_id, img);
    w.bytes(&img.data);
}

/// Every field of `sensor_msgs/Image` before `data`.
fn image_fields(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str, img: &Image) {
    header(w, stamp_ns, frame_id);
    w.u32(img.height);
    w.u32(img.width);
    w.string(img.format.ros_encoding());
    w.u8(0); // is_bigendian: all formats are little-endian on x86
    w.u32(img.step);
}

/// The bytes of an image's `sensor_msgs/Image` message in front of its pixels (encapsulation,
/// every field, `data`'s count), into `buf`: this followed by `img.data` is exactly what
/// [`encode_payload`] gives, because `data` is a `uint8[]` and needs no alignment. The recorder
/// writes it into the frame's room ([`crate::sample::FrameBuf::with_prefix`]) instead of copying
/// the pixels behind it.
pub fn image_header(buf: Vec<u8>, stamp_ns: i64, frame_id: &str, img: &Image) -> Vec<u8> {
    let mut w = CdrWriter::new(buf);
    image_fields(&mut w, stamp_ns, frame_id, img);
    w.u32(img.data.len() as u32);
    w.into_inner()
}

fn imu_msg(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str, imu: &Imu) {
    header(w, stamp_ns, frame_id);
    match imu.orientation {
        Some(q) => {
            quat(w, q);
            w.f64s(&imu.orientation_cov);
        }
        None => {
            // sensor_msgs/Imu: "set element 0 of the covariance to -1" when there is no estimate.
            quat(w, Quat::IDENTITY);
            w.f64s(&crate::sample::COV3_UNKNOWN);
        }
    }
    vec3(w, imu.angular_velocity);
    w.f64s(&imu.angular_velocity_cov);
    vec3(w, imu.linear_acceleration);
    w.f64s(&imu.linear_acceleration_cov);
}

fn mag(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str, m: &MagneticField) {
    header(w, stamp_ns, frame_id);
    vec3(w, m.field);
    w.f64s(&m.cov);
}

fn odometry(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str, o: &Odometry) {
    header(w, stamp_ns, frame_id);
    w.string(&o.child_frame_id);
    vec3(w, o.position);
    quat(w, o.orientation);
    w.f64s(&o.pose_cov);
    vec3(w, o.linear_velocity);
    vec3(w, o.angular_velocity);
    w.f64s(&o.twist_cov);
}

/// NavSatStatus.status values.
const STATUS_NO_FIX: i8 = -1;
const STATUS_FIX: i8 = 0;
/// Ground-based augmentation: how RTK (float or fixed) is reported in NavSatFix.
const STATUS_GBAS_FIX: i8 = 2;
/// GPS | GLONASS | COMPASS (BeiDou) | GALILEO: the ZED-F9P tracks all four.
const SERVICE_ALL: u16 = 1 | 2 | 4 | 8;
/// NavSatFix.position_covariance_type: the receiver's full ENU covariance.
const COVARIANCE_TYPE_KNOWN: u8 = 3;

fn nav_sat_fix(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str, f: &GnssFix) {
    header(w, stamp_ns, frame_id);
    let status = match (f.fix_type, f.carrier) {
        (FixType::NoFix | FixType::TimeOnly, _) => STATUS_NO_FIX,
        (_, CarrierSolution::Float | CarrierSolution::Fixed) => STATUS_GBAS_FIX,
        _ => STATUS_FIX,
    };
    w.i8(status);
    w.u16(SERVICE_ALL);
    w.f64(f.lat_deg);
    w.f64(f.lon_deg);
    w.f64(f.height_m);
    w.f64s(&f.position_cov_enu);
    w.u8(COVARIANCE_TYPE_KNOWN);
}

fn nav_sat_fix_as_recorded(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str, f: &NavSatFix) {
    header(w, stamp_ns, frame_id);
    w.i8(f.status);
    w.u16(f.service);
    w.f64(f.latitude);
    w.f64(f.longitude);
    w.f64(f.altitude);
    w.f64s(&f.position_covariance);
    w.u8(f.position_covariance_type);
}

fn twist_with_covariance(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str, t: &TwistWithCovariance) {
    header(w, stamp_ns, frame_id);
    vec3(w, t.linear);
    vec3(w, t.angular);
    w.f64s(&t.cov);
}

fn diagnostic_status(w: &mut CdrWriter, d: &DiagnosticStatus) {
    w.u8(d.level);
    w.string(&d.name);
    w.string(&d.message);
    w.string(&d.hardware_id);
    w.u32(d.values.len() as u32);
    for (k, v) in &d.values {
        w.string(k);
        w.string(v);
    }
}

fn uint8_multi_array(w: &mut CdrWriter, bytes: &[u8]) {
    w.u32(0); // layout.dim: empty
    w.u32(0); // layout.data_offset
    w.bytes(bytes);
}

/// `sensor_msgs/CameraInfo` for a rectified stream (`plumb_bob`, R = I, P = [K | 0]).
fn camera_info(w: &mut CdrWriter, stamp_ns: i64, frame_id: &str, k: &Intrinsics) {
    header(w, stamp_ns, frame_id);
    w.u32(k.height);
    w.u32(k.width);
    w.string(&k.model);
    w.u32(k.coeffs.len() as u32);
    w.f64s(&k.coeffs);
    w.f64s(&[k.fx, 0.0, k.ppx, 0.0, k.fy, k.ppy, 0.0, 0.0, 1.0]);
    w.f64s(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    w.f64s(&[k.fx, 0.0, k.ppx, 0.0, 0.0, k.fy, k.ppy, 0.0, 0.0, 0.0, 1.0, 0.0]);
    w.u32(0); // binning_x
    w.u32(0); // binning_y
    for _ in 0..4 {
        w.u32(0); // roi: x_offset, y_offset, height, width (all zero = full frame)
    }
    w.bool(false); // roi.do_rectify
}

/// One static transform: pose of `child` in `parent`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StaticTransform {
    pub parent: String,
    pub child: String,
    pub pose: Pose,
}

/// `tf2_msgs/TFMessage` with the given transforms, all stamped `stamp_ns`.
pub fn tf_message(buf: Vec<u8>, stamp_ns: i64, transforms: &[StaticTransform]) -> Vec<u8> {
    let mut w = CdrWriter::new(buf);
    w.u32(transforms.len() as u32);
    for t in transforms {
        header(&mut w, stamp_ns, &t.parent);
        w.string(&t.child);
        vec3(&mut w, t.pose.translation);
        quat(&mut w, t.pose.rotation);
    }
    w.into_inner()
}

/// `std_msgs/String`.
pub fn string_msg(buf: Vec<u8>, s: &str) -> Vec<u8> {
    let mut w = CdrWriter::new(buf);
    w.string(s);
    w.into_inner()
}
