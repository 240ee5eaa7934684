//! The session's vocabulary, one place for every writer and reader: topic names, frame ids and
//! the RTK state names. The live devices, the simulator, the importers and the reader stage
//! all name streams through here, so a recording and the code that reads it cannot drift apart
//! (docs/session-format.md lists the same names for people).

use sensorbox_ublox::ubx::CarrierSolution;

/// MTi-300: orientation, angular rate and acceleration (`sensor_msgs/Imu`, 400 Hz).
pub const IMU_DATA: &str = "/imu/data";
/// MTi-300: magnetic field (`sensor_msgs/MagneticField`, 100 Hz).
pub const IMU_MAG: &str = "/imu/mag";
/// MTi-300: the Xbus bytes as read.
pub const IMU_RAW: &str = "/imu/raw";

/// ZED-F9P: position with covariance (`sensor_msgs/NavSatFix`, 10 Hz).
pub const GNSS_FIX: &str = "/gnss/fix";
/// ZED-F9P: velocity (`geometry_msgs/TwistWithCovarianceStamped`).
pub const GNSS_VEL: &str = "/gnss/vel";
/// ZED-F9P: the RTK state of each epoch (`diagnostic_msgs/DiagnosticStatus`, message
/// [`rtk_state_name`]).
pub const GNSS_RTK: &str = "/gnss/rtk";
/// ZED-F9P: the UBX/NMEA bytes as read.
pub const GNSS_RAW: &str = "/gnss/raw";
/// RTCM3 corrections forwarded to the receiver.
pub const GNSS_RTCM: &str = "/gnss/rtcm";

/// Relative odometry imported from a ROS recording (wheel or visual odometry,
/// `nav_msgs/Odometry`): fused as the T265's is.
pub const ODOMETRY: &str = "/odom";

/// The simulator's true pose of `sb` in `w` (`nav_msgs/Odometry`).
pub const GROUND_TRUTH_ODOM: &str = "/ground_truth/odom";
/// The fused pose of `sb` in `w` written by `sensorbox fuse` (`nav_msgs/Odometry`).
pub const EIF_ODOM: &str = "/eif/odom";
/// The fixed-interval smoothed pose of `sb` in `w` written by `sensorbox fuse` beside
/// [`EIF_ODOM`], same rate, frames and covariance convention (`nav_msgs/Odometry`).
pub const SMOOTHED_ODOM: &str = "/smoothed/odom";
/// The geodetic origin of `w` (`sensor_msgs/NavSatFix`).
pub const EIF_ORIGIN: &str = "/eif/origin";
/// The static transform tree.
pub const TF_STATIC: &str = "/tf_static";

/// The box frame every mount is given in.
pub const BOX_FRAME: &str = "sb";
/// The local ENU world frame, origin at the session's first RTK fix.
pub const WORLD_FRAME: &str = "w";

/// A tracking camera's odometry topic (`nav_msgs/Odometry`, realsense-ros's name).
pub fn odometry_topic(device: &str) -> String {
    format!("/{device}/odom/sample")
}

/// Whether `topic` is relative odometry: a tracking camera's, or [`ODOMETRY`] imported.
pub fn is_odometry_topic(topic: &str) -> bool {
    topic.ends_with("/odom/sample") || topic == ODOMETRY
}

/// A device's own frame, whose pose in [`BOX_FRAME`] is its mount.
pub fn link_frame(device: &str) -> String {
    format!("{device}_link")
}

/// Camera stream names in realsense-ros order.
pub const CAMERA_STREAMS: [&str; 4] = ["color", "depth", "infra1", "infra2"];

/// Image and camera_info topics of stream `s` of camera `cam` (realsense-ros names).
pub fn camera_topics(cam: &str, s: &str) -> (String, String) {
    let image = match s {
        "color" => format!("/{cam}/color/image_raw"),
        other => format!("/{cam}/{other}/image_rect_raw"),
    };
    (image, format!("/{cam}/{s}/camera_info"))
}

/// The image topic of stream `s` of camera `cam`.
pub fn image_topic(cam: &str, s: &str) -> String {
    camera_topics(cam, s).0
}

/// A camera's per-frame metadata topic.
pub fn metadata_topic(cam: &str) -> String {
    format!("/{cam}/metadata")
}

/// The frame id of stream `s`'s optical frame.
pub fn optical_frame(cam: &str, s: &str) -> String {
    format!("{cam}_{s}_optical_frame")
}

/// The RTK state's name on [`GNSS_RTK`] (the receiver's carrier solution: `fixed`, `float`,
/// `none`).
pub fn rtk_state_name(c: CarrierSolution) -> &'static str {
    match c {
        CarrierSolution::Fixed => "fixed",
        CarrierSolution::Float => "float",
        CarrierSolution::None => "none",
    }
}

/// The carrier solution an RTK state name stands for.
pub fn parse_rtk_state(name: &str) -> Option<CarrierSolution> {
    [CarrierSolution::Fixed, CarrierSolution::Float, CarrierSolution::None].into_iter().find(|c| rtk_state_name(*c) == name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        assert_eq!(camera_topics("cam_front", "depth"), ("/cam_front/depth/image_rect_raw".into(), "/cam_front/depth/camera_info".into()));
        assert_eq!(image_topic("cam_left", "color"), "/cam_left/color/image_raw");
        assert!(is_odometry_topic(&odometry_topic("t265")));
        for c in [CarrierSolution::Fixed, CarrierSolution::Float, CarrierSolution::None] {
            assert_eq!(parse_rtk_state(rtk_state_name(c)), Some(c));
        }
        assert_eq!(parse_rtk_state("FIXED"), None);
    }
}
