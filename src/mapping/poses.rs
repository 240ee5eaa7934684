//! Where the sensor box was: the pose of `sb` in `w` over time, from one of three sources, and
//! the geodetic origin of that `w`.
//!
//! * `eif`: the fused trajectory `sensorbox fuse` writes (`eif.mcap`, `/eif/odom`).
//! * `rtk`: GNSS-only, what the paper's Fig. 16(a) shows: the antenna position of each
//!   `/gnss/fix` (whatever its RTK state) moved to `sb` through the lever arm of the manifest,
//!   with the orientation the IMU reports (`/imu/data`, ENU), at the IMU's rate (decimated to
//!   100 Hz) with the antenna position interpolated linearly between fixes.
//! * `ground-truth`: the simulator's `/ground_truth/odom` (simulated sessions only).

use crate::geodesy::EnuFrame;
use crate::geom::{Pose, Quat, Vec3};
use crate::reader::camera::frame_pose;
use crate::reader::session::{ReaderError, SessionReader, FUSED_TRAJECTORY_FILE, FUSED_TRAJECTORY_TOPIC};
use crate::reader::trajectory::{Trajectory, TrajectorySample};
use crate::session::ros2::decode;

use super::MappingError;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PoseSource {
    /// The fused EIF trajectory (`sensorbox fuse`).
    Eif,
    /// GNSS position through the lever arm, IMU orientation (no fusion).
    Rtk,
    /// The simulator's exact poses (simulated sessions).
    GroundTruth,
}

impl PoseSource {
    pub fn as_str(self) -> &'static str {
        match self {
            PoseSource::Eif => "eif",
            PoseSource::Rtk => "rtk",
            PoseSource::GroundTruth => "ground-truth",
        }
    }
}

/// Poses of `sb` in `w` and the geodetic point at the origin of `w`.
#[derive(Debug, Clone)]
pub struct BoxPoses {
    pub source: PoseSource,
    pub trajectory: Trajectory,
    pub origin: EnuFrame,
    /// Largest gap between samples that interpolation bridges, ns.
    pub max_gap_ns: i64,
}

impl BoxPoses {
    pub fn at(&self, t_ns: i64) -> Option<Pose> {
        self.trajectory.interpolate(t_ns, self.max_gap_ns)
    }

    /// Length of the path, metres.
    pub fn path_length(&self) -> f64 {
        self.trajectory.samples.windows(2).map(|w| (w[1].pose.translation - w[0].pose.translation).norm()).sum()
    }
}

/// Loads the poses of `source` from a session.
pub fn load(session: &SessionReader, source: PoseSource) -> Result<BoxPoses, MappingError> {
    let poses = match source {
        PoseSource::Eif => {
            if !session.dir.join(FUSED_TRAJECTORY_FILE).is_file() {
                return Err(MappingError::NoTrajectory { session: session.dir.clone() });
            }
            let trajectory = Trajectory::load_odometry(session, FUSED_TRAJECTORY_TOPIC)?;
            let origin = match fused_origin(session)? {
                Some(o) => o,
                None => first_good_fix(session)?,
            };
            BoxPoses { source, trajectory, origin, max_gap_ns: 200_000_000 }
        }
        PoseSource::GroundTruth => {
            let trajectory = Trajectory::load_odometry(session, "/ground_truth/odom").map_err(|e| match e {
                ReaderError::NoSuchTopic { .. } => MappingError::NoGroundTruth { session: session.dir.clone() },
                e => e.into(),
            })?;
            let origin = sim_origin(session).ok_or_else(|| MappingError::NoGroundTruth { session: session.dir.clone() })?;
            BoxPoses { source, trajectory, origin, max_gap_ns: 100_000_000 }
        }
        PoseSource::Rtk => rtk_poses(session)?,
    };
    if poses.trajectory.samples.len() < 2 {
        return Err(MappingError::EmptyTrajectory { session: session.dir.clone(), poses: source.as_str() });
    }
    Ok(poses)
}

/// The origin of the simulator's `w` (`config.sim_layout.origin_*` in the manifest).
fn sim_origin(session: &SessionReader) -> Option<EnuFrame> {
    let l = session.manifest.config.get("sim_layout")?.as_table()?;
    let f = |k: &str| l.get(k).and_then(|v| v.as_float());
    Some(EnuFrame::new(f("origin_lat_deg")?, f("origin_lon_deg")?, f("origin_height_m")?))
}

/// The origin the fusion wrote with its trajectory: the one `/eif/origin` NavSatFix in
/// `eif.mcap` (absent: `None`, and the caller uses the first good fix, as the fusion does).
fn fused_origin(session: &SessionReader) -> Result<Option<EnuFrame>, MappingError> {
    let mut origin = None;
    session.read_device(FUSED_TRAJECTORY_FILE.trim_end_matches(".mcap"), &[crate::reader::session::FUSED_ORIGIN_TOPIC], |m| {
        let f = decode::nav_sat_fix(m.data).map_err(|e| ReaderError::Decode { path: m.path.into(), topic: m.topic.into(), index: 0, reason: e.to_string() })?;
        if f.latitude.is_finite() && f.longitude.is_finite() && f.altitude.is_finite() {
            origin.get_or_insert(EnuFrame::new(f.latitude, f.longitude, f.altitude));
        }
        Ok(())
    })?;
    Ok(origin)
}

/// A fix usable as the origin: RTK (status GBAS) with a horizontal standard deviation below
/// 5 cm; when the session never has one, its first fix.
fn first_good_fix(session: &SessionReader) -> Result<EnuFrame, MappingError> {
    let fixes = read_fixes(session)?;
    let good = fixes.iter().find(|f| f.status >= 2 && f.position_cov[0] < 0.05 * 0.05 && f.position_cov[0] >= 0.0).or(fixes.first());
    good.map(|f| EnuFrame::new(f.latitude, f.longitude, f.altitude)).ok_or_else(|| MappingError::NoFix { session: session.dir.clone() })
}

fn read_fixes(session: &SessionReader) -> Result<Vec<decode::NavSatFixMsg>, MappingError> {
    let mut fixes = Vec::new();
    let mut index = 0u64;
    session.read(&["/gnss/fix"], |m| {
        let f = decode::nav_sat_fix(m.data).map_err(|e| ReaderError::Decode { path: m.path.into(), topic: m.topic.into(), index, reason: e.to_string() })?;
        index += 1;
        // status -1: no fix.
        if f.status >= 0 && f.latitude.is_finite() && f.longitude.is_finite() && f.altitude.is_finite() {
            fixes.push(f);
        }
        Ok(())
    })?;
    fixes.sort_by_key(|f| f.stamp_ns);
    Ok(fixes)
}

fn frame_of(session: &SessionReader, topic: &str) -> Result<String, MappingError> {
    session
        .manifest
        .streams
        .get(topic)
        .map(|s| s.frame_id.clone())
        .ok_or_else(|| MappingError::NoTopic { session: session.dir.clone(), topic: topic.into() })
}

fn rtk_poses(session: &SessionReader) -> Result<BoxPoses, MappingError> {
    let fixes = read_fixes(session)?;
    let origin = first_good_fix(session)?;
    let gnss_frame = frame_of(session, "/gnss/fix")?;
    let imu_frame = frame_of(session, "/imu/data")?;
    let lever = frame_pose(&session.manifest, &gnss_frame, "sb")?.translation;
    let imu_in_sb = frame_pose(&session.manifest, &imu_frame, "sb")?.rotation;
    let antenna: Vec<(i64, Vec3)> = fixes.iter().map(|f| (f.stamp_ns, origin.to_enu(f.latitude, f.longitude, f.altitude))).collect();
    let mut samples = Vec::new();
    let mut index = 0u64;
    let mut seen = false;
    session.read(&["/imu/data"], |m| {
        seen = true;
        index += 1;
        // 400 Hz orientation is finer than the 10 Hz positions need; 100 Hz keeps memory low.
        if !(index - 1).is_multiple_of(4) {
            return Ok(());
        }
        let imu = decode::imu(m.data).map_err(|e| ReaderError::Decode { path: m.path.into(), topic: m.topic.into(), index: index - 1, reason: e.to_string() })?;
        let q = imu.orientation;
        // orientation_cov[0] = -1: no orientation.
        if imu.orientation_cov[0] < 0.0 || !(q.norm() > 0.5 && q.norm() < 1.5) {
            return Ok(());
        }
        let r_w_sb: Quat = (q.normalized() * imu_in_sb.conj()).normalized();
        if let Some(p_ant) = interpolate_position(&antenna, imu.stamp_ns, 500_000_000) {
            let p_sb = p_ant - r_w_sb.rotate(lever);
            samples.push(TrajectorySample { t_ns: imu.stamp_ns, pose: Pose::new(p_sb, r_w_sb), velocity: Vec3::ZERO, pose_cov: unknown_cov() });
        }
        Ok(())
    })?;
    if !seen {
        return Err(MappingError::NoTopic { session: session.dir.clone(), topic: "/imu/data".into() });
    }
    Ok(BoxPoses { source: PoseSource::Rtk, trajectory: Trajectory::from_samples("w", "sb", samples), origin, max_gap_ns: 100_000_000 })
}

fn unknown_cov() -> [f64; 36] {
    let mut c = [0.0; 36];
    c[0] = -1.0;
    c
}

fn interpolate_position(track: &[(i64, Vec3)], t: i64, max_gap: i64) -> Option<Vec3> {
    let i = track.partition_point(|x| x.0 < t);
    if i < track.len() && track[i].0 == t {
        return Some(track[i].1);
    }
    if i == 0 || i == track.len() {
        return None;
    }
    let (a, b) = (track[i - 1], track[i]);
    if b.0 - a.0 > max_gap {
        return None;
    }
    let u = (t - a.0) as f64 / (b.0 - a.0) as f64;
    Some(a.1 + (b.1 - a.1).scale(u))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_interpolate_between_fixes_and_not_across_gaps() {
        let track = vec![(0, Vec3::new(0.0, 0.0, 0.0)), (100, Vec3::new(1.0, 2.0, 0.0)), (1000, Vec3::new(5.0, 0.0, 0.0))];
        let p = interpolate_position(&track, 25, 200).unwrap();
        assert!((p - Vec3::new(0.25, 0.5, 0.0)).norm() < 1e-12);
        assert!(interpolate_position(&track, 500, 200).is_none());
        assert!(interpolate_position(&track, -1, 200).is_none());
        assert_eq!(interpolate_position(&track, 1000, 200), Some(Vec3::new(5.0, 0.0, 0.0)));
    }
}
