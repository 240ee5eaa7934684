//! CDR decoders for the messages the recorder writes, for the reader stage and for tests.
//! They read what any ROS 2 publisher writes for these types, not only this recorder.

use super::cdr::{CdrError, CdrReader};
use crate::geom::{Quat, Vec3};
use std::sync::Arc;

use crate::sample::{Odometry, PixelFormat};

#[derive(Debug, Clone, PartialEq)]
pub struct Header<'a> {
    pub stamp_ns: i64,
    pub frame_id: &'a str,
}

fn header<'a>(r: &mut CdrReader<'a>) -> Result<Header<'a>, CdrError> {
    let sec = r.i32()? as i64;
    let nsec = r.u32()? as i64;
    Ok(Header { stamp_ns: sec * 1_000_000_000 + nsec, frame_id: r.string()? })
}

fn vec3(r: &mut CdrReader) -> Result<Vec3, CdrError> {
    Ok(Vec3::new(r.f64()?, r.f64()?, r.f64()?))
}

fn quat(r: &mut CdrReader) -> Result<Quat, CdrError> {
    let (x, y, z, w) = (r.f64()?, r.f64()?, r.f64()?, r.f64()?);
    Ok(Quat::new(w, x, y, z))
}

/// Only the header of any message that starts with `std_msgs/Header`.
pub fn header_of(data: &[u8]) -> Result<Header<'_>, CdrError> {
    header(&mut CdrReader::new(data)?)
}

/// A `sensor_msgs/Image`, borrowing its pixels. The ROS 1 reader (`crates/rosbag1`) declares
/// its own `sensor_msgs` records: the same definitions but another wire format and another
/// `Header` (ROS 1 has `seq`), and the session format does not depend on the ROS 1 crate.
#[derive(Debug)]
pub struct ImageView<'a> {
    pub header: Header<'a>,
    pub height: u32,
    pub width: u32,
    pub encoding: &'a str,
    pub format: Option<PixelFormat>,
    pub is_bigendian: bool,
    pub step: u32,
    pub data: &'a [u8],
}

pub fn image(data: &[u8]) -> Result<ImageView<'_>, CdrError> {
    let mut r = CdrReader::new(data)?;
    let header = header(&mut r)?;
    let height = r.u32()?;
    let width = r.u32()?;
    let encoding = r.string()?;
    let is_bigendian = r.u8()? != 0;
    let step = r.u32()?;
    let data = r.bytes()?;
    Ok(ImageView {
        header,
        height,
        width,
        encoding,
        format: PixelFormat::from_ros_encoding(encoding),
        is_bigendian,
        step,
        data,
    })
}

#[derive(Debug, Clone, PartialEq)]
pub struct ImuMsg {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub orientation: Quat,
    pub orientation_cov: [f64; 9],
    pub angular_velocity: Vec3,
    pub angular_velocity_cov: [f64; 9],
    pub linear_acceleration: Vec3,
    pub linear_acceleration_cov: [f64; 9],
}

pub fn imu(data: &[u8]) -> Result<ImuMsg, CdrError> {
    let mut r = CdrReader::new(data)?;
    let h = header(&mut r)?;
    Ok(ImuMsg {
        stamp_ns: h.stamp_ns,
        frame_id: h.frame_id.to_string(),
        orientation: quat(&mut r)?,
        orientation_cov: r.f64_array()?,
        angular_velocity: vec3(&mut r)?,
        angular_velocity_cov: r.f64_array()?,
        linear_acceleration: vec3(&mut r)?,
        linear_acceleration_cov: r.f64_array()?,
    })
}

/// `nav_msgs/Odometry`: the header, and the sample the recorder wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryMsg {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub odometry: Odometry,
}

pub fn odometry(data: &[u8]) -> Result<OdometryMsg, CdrError> {
    let mut r = CdrReader::new(data)?;
    let h = header(&mut r)?;
    let odometry = Odometry {
        child_frame_id: Arc::from(r.string()?),
        position: vec3(&mut r)?,
        orientation: quat(&mut r)?,
        pose_cov: r.f64_array()?,
        linear_velocity: vec3(&mut r)?,
        angular_velocity: vec3(&mut r)?,
        twist_cov: r.f64_array()?,
    };
    Ok(OdometryMsg { stamp_ns: h.stamp_ns, frame_id: h.frame_id.to_string(), odometry })
}

#[derive(Debug, Clone, PartialEq)]
pub struct NavSatFixMsg {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub status: i8,
    pub service: u16,
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    pub position_cov: [f64; 9],
    pub position_cov_type: u8,
}

pub fn nav_sat_fix(data: &[u8]) -> Result<NavSatFixMsg, CdrError> {
    let mut r = CdrReader::new(data)?;
    let h = header(&mut r)?;
    Ok(NavSatFixMsg {
        stamp_ns: h.stamp_ns,
        frame_id: h.frame_id.to_string(),
        status: r.i8()?,
        service: r.u16()?,
        latitude: r.f64()?,
        longitude: r.f64()?,
        altitude: r.f64()?,
        position_cov: r.f64_array()?,
        position_cov_type: r.u8()?,
    })
}

/// One transform of a `tf2_msgs/TFMessage`: the pose of `child` in `parent`.
#[derive(Debug, Clone, PartialEq)]
pub struct TransformMsg {
    pub stamp_ns: i64,
    pub parent: String,
    pub child: String,
    pub translation: Vec3,
    pub rotation: Quat,
}

/// A `tf2_msgs/TFMessage` (`/tf_static`, `/tf`). The transform count is checked against the
/// bytes left before anything is allocated (each takes at least 72 bytes).
pub fn tf_message(data: &[u8]) -> Result<Vec<TransformMsg>, CdrError> {
    let mut r = CdrReader::new(data)?;
    let n = r.u32()? as usize;
    if n > data.len() / 72 {
        return Err(CdrError::Truncated { at: 4, what: "transforms" });
    }
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let h = header(&mut r)?;
        let child = r.string()?.to_string();
        out.push(TransformMsg { stamp_ns: h.stamp_ns, parent: h.frame_id.to_string(), child, translation: vec3(&mut r)?, rotation: quat(&mut r)? });
    }
    Ok(out)
}

/// The bytes of a `std_msgs/UInt8MultiArray` (layout ignored).
pub fn uint8_multi_array(data: &[u8]) -> Result<&[u8], CdrError> {
    let mut r = CdrReader::new(data)?;
    let dims = r.u32()?;
    for _ in 0..dims {
        r.string()?;
        r.u32()?;
        r.u32()?;
    }
    r.u32()?; // data_offset
    r.bytes()
}

/// A `geometry_msgs/TwistWithCovarianceStamped`.
#[derive(Debug, Clone, PartialEq)]
pub struct TwistWithCovarianceMsg {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub linear: Vec3,
    pub angular: Vec3,
    pub cov: [f64; 36],
}

pub fn twist_with_covariance(data: &[u8]) -> Result<TwistWithCovarianceMsg, CdrError> {
    let mut r = CdrReader::new(data)?;
    let h = header(&mut r)?;
    let (stamp_ns, frame_id) = (h.stamp_ns, h.frame_id.to_string());
    let linear = vec3(&mut r)?;
    let angular = vec3(&mut r)?;
    let mut cov = [0.0; 36];
    for c in cov.iter_mut() {
        *c = r.f64()?;
    }
    Ok(TwistWithCovarianceMsg { stamp_ns, frame_id, linear, angular, cov })
}

/// A `diagnostic_msgs/DiagnosticStatus`.
#[derive(Debug, Clone, PartialEq)]
pub struct DiagnosticStatusMsg {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<(String, String)>,
}

pub fn diagnostic_status(data: &[u8]) -> Result<DiagnosticStatusMsg, CdrError> {
    let mut r = CdrReader::new(data)?;
    let level = r.u8()?;
    let name = r.string()?.to_string();
    let message = r.string()?.to_string();
    let hardware_id = r.string()?.to_string();
    let n = r.u32()?;
    let mut values = Vec::new();
    for _ in 0..n {
        let k = r.string()?.to_string();
        values.push((k, r.string()?.to_string()));
    }
    Ok(DiagnosticStatusMsg { level, name, message, hardware_id, values })
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_tf_message_decodes_as_written_and_a_count_beyond_the_bytes_is_refused() {
        use crate::geom::Pose;
        use crate::session::ros2::encode::{tf_message as encode_tf, StaticTransform};
        let t = [
            StaticTransform { parent: "base_link".into(), child: "imu_link".into(), pose: Pose::new(Vec3::new(0.1, 0.0, 0.2), Quat::from_euler(0.0, 0.0, 1.0)) },
            StaticTransform { parent: "base_link".into(), child: "gps".into(), pose: Pose::new(Vec3::new(0.0, 0.0, 0.8), Quat::IDENTITY) },
        ];
        let b = encode_tf(Vec::new(), 5, &t);
        let d = super::tf_message(&b).unwrap();
        assert_eq!(d.len(), 2);
        assert_eq!((d[0].parent.as_str(), d[0].child.as_str(), d[0].translation, d[0].stamp_ns), ("base_link", "imu_link", Vec3::new(0.1, 0.0, 0.2), 5));
        assert!((d[0].rotation.dot(t[0].pose.rotation) - 1.0).abs() < 1e-12);
        let mut huge = b.clone();
        huge[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(super::tf_message(&huge).is_err());
        for cut in 4..b.len() {
            assert!(super::tf_message(&b[..cut]).is_err(), "cut at {cut}");
        }
    }

    use super::*;
    use crate::sample::*;
    use crate::session::ros2::encode;
    use std::sync::Arc;

    #[test]
    fn image_round_trip() {
        let img = Image { width: 2, height: 2, format: PixelFormat::Z16, step: 4, data: FrameBuf::from(&[1u8, 2, 3, 4, 5, 6, 7, 8][..]) };
        let b = encode::encode_payload(Vec::new(), 1_700_000_000_123_456_789, "cam_depth", &Payload::Image(img));
        let v = image(&b).unwrap();
        assert_eq!(v.header.stamp_ns, 1_700_000_000_123_456_789);
        assert_eq!(v.header.frame_id, "cam_depth");
        assert_eq!((v.width, v.height, v.step, v.encoding), (2, 2, 4, "16UC1"));
        assert_eq!(v.data, &[1, 2, 3, 4, 5, 6, 7, 8]);
    }

    #[test]
    fn imu_and_odometry_round_trip() {
        let m = Imu {
            orientation: Some(Quat::from_euler(0.1, 0.2, 0.3)),
            orientation_cov: cov3_diag([0.01, 0.01, 0.02]),
            angular_velocity: Vec3::new(0.1, -0.2, 0.3),
            angular_velocity_cov: cov3_diag([1e-4; 3]),
            linear_acceleration: Vec3::new(0.0, 0.1, 9.81),
            linear_acceleration_cov: cov3_diag([1e-3; 3]),
        };
        let b = encode::encode_payload(Vec::new(), 5, "imu", &Payload::Imu(m.clone()));
        let d = imu(&b).unwrap();
        assert_eq!(d.orientation, m.orientation.unwrap());
        assert_eq!(d.linear_acceleration, m.linear_acceleration);
        assert_eq!(d.orientation_cov, m.orientation_cov);

        let o = Odometry {
            child_frame_id: Arc::from("t265_pose_frame"),
            position: Vec3::new(1.0, 2.0, 3.0),
            orientation: Quat::from_euler(0.0, 0.0, 1.0),
            pose_cov: cov6_diag([0.1; 6]),
            linear_velocity: Vec3::new(0.5, 0.0, 0.0),
            angular_velocity: Vec3::new(0.0, 0.0, 0.1),
            twist_cov: cov6_diag([0.2; 6]),
        };
        let b = encode::encode_payload(Vec::new(), 7, "t265_odom_frame", &Payload::Odometry(o.clone()));
        let d = odometry(&b).unwrap();
        assert_eq!((d.stamp_ns, d.frame_id.as_str()), (7, "t265_odom_frame"));
        assert_eq!(d.odometry, o);
    }

    #[test]
    fn twist_and_diagnostic_round_trip() {
        let t = TwistWithCovariance { linear: Vec3::new(0.5, -0.25, 0.01), angular: Vec3::ZERO, cov: cov6_diag([0.05, 0.05, 0.1, -1.0, -1.0, -1.0]) };
        let b = encode::encode_payload(Vec::new(), 9, "gnss_link", &Payload::Twist(t.clone()));
        let d = twist_with_covariance(&b).unwrap();
        assert_eq!((d.stamp_ns, d.frame_id.as_str(), d.linear, d.cov), (9, "gnss_link", t.linear, t.cov));
        let s = DiagnosticStatus {
            level: diagnostic_level::OK,
            name: "rtk".into(),
            message: "fixed".into(),
            hardware_id: "ZED-F9P".into(),
            values: vec![("num_sv".into(), "24".into()), ("h_acc".into(), "0.012".into())],
        };
        let b = encode::encode_payload(Vec::new(), 0, "", &Payload::Diagnostic(Arc::new(s.clone())));
        let d = diagnostic_status(&b).unwrap();
        assert_eq!((d.level, d.name, d.message, d.hardware_id, d.values), (s.level, s.name, s.message, s.hardware_id, s.values));
        for cut in 0..b.len() {
            assert!(diagnostic_status(&b[..cut]).is_err());
        }
    }

    #[test]
    fn truncated_message_is_an_error_not_a_panic() {
        let b = encode::encode_payload(Vec::new(), 5, "x", &Payload::Raw(Arc::from(&[1u8, 2, 3][..])));
        assert_eq!(uint8_multi_array(&b).unwrap(), &[1, 2, 3]);
        for cut in 0..b.len() {
            let _ = uint8_multi_array(&b[..cut]);
            let _ = imu(&b[..cut]);
        }
    }
}
