//! The reader stage's one pose loader: where the sensor box was (the pose of `sb` in `w` over
//! time) from one of its sources, the geodetic origin of that `w`, and the rules every part of
//! the reader stage shares for both (fusion, sync/export, map).
//!
//! Sources ([`PoseSource`], spelled as on the command line):
//! * `smoothed`: the fixed-interval (RTS) smoothed trajectory `sensorbox fuse` writes beside the
//!   causal one (`eif.mcap`, `/smoothed/odom`), in the same `w`: every pose informed by the
//!   whole session. The default of `map` (and of `export`'s world poses). A session fused before
//!   the smoother has none: `load` then says so in a log line and returns the `eif` poses.
//! * `eif`: the causal fused trajectory `sensorbox fuse` writes (`eif.mcap`, `/eif/odom`), in
//!   the `w` of its `/eif/origin`: the paper's filter, each pose from the data up to its time.
//! * `rtk-imu`: GNSS position with IMU orientation, no fusion (the paper's Fig. 16(a)): the
//!   antenna position of each `/gnss/fix` (whatever its RTK state) moved to `sb` through the
//!   lever arm of the manifest, with the orientation the IMU reports (`/imu/data`, ENU), at the
//!   IMU's rate (decimated to 100 Hz), the antenna position interpolated linearly between fixes.
//!   (The fusion's GNSS-alone comparison track, `rtk_gps` in its report, is another one: level,
//!   heading along the course over ground, at the fixes' rate; see `fusion::tracks`.)
//! * `ground-truth`: the simulator's `/ground_truth/odom` (simulated sessions only), in the
//!   simulator's `w` ([`sim_origin`]).
//!
//! The origin rule ([`gnss_origin`]): the first fix with RTK (float or fixed), else the first
//! fix. The fusion anchors `w` there and writes it as `/eif/origin`; `rtk-imu` anchors there too,
//! so its `w` is the fusion's.

use std::collections::HashMap;
use std::path::PathBuf;
use std::str::FromStr;

use crate::geodesy::EnuFrame;
use crate::geom::{Pose, Quat, Vec3};
use crate::reader::camera::{frame_pose, FramePoseError};
use crate::sample::CarrierSolution;
use crate::reader::session::{ReadLosses, ReaderError, SessionReader, FUSED_ORIGIN_TOPIC, FUSED_TRAJECTORY_FILE, FUSED_TRAJECTORY_TOPIC, SMOOTHED_TRAJECTORY_TOPIC};
use crate::reader::trajectory::{Trajectory, TrajectorySample};
use crate::session::manifest::Manifest;
use crate::session::ros2::decode;

/// Ground truth of simulated sessions: `sb` in the simulator's `w`.
pub const TRUTH_TOPIC: &str = crate::session::topics::GROUND_TRUTH_ODOM;

#[derive(Debug, thiserror::Error)]
pub enum PoseError {
    #[error("{session}: no fused trajectory (eif.mcap): run `sensorbox fuse {session}` first, or map with GNSS-only poses: `--poses rtk-imu`", session = .session.display())]
    NoTrajectory { session: PathBuf },
    #[error("{session}: no ground truth (/ground_truth/odom and the simulator's origin exist only in simulated sessions)", session = .session.display())]
    NoGroundTruth { session: PathBuf },
    #[error("{session}: the {poses} trajectory has fewer than two poses", session = .session.display())]
    EmptyTrajectory { session: PathBuf, poses: &'static str },
    #[error("{session}: no usable /gnss/fix message (for the origin of w and the rtk-imu poses)", session = .session.display())]
    NoFix { session: PathBuf },
    #[error("{session}: the session has no topic {topic}", session = .session.display())]
    NoTopic { session: PathBuf, topic: String },
    #[error(transparent)]
    Reader(#[from] ReaderError),
    #[error(transparent)]
    Frame(#[from] FramePoseError),
}

/// Where the box poses come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseSource {
    /// The RTS-smoothed trajectory (`sensorbox fuse`), else (older sessions) the EIF's.
    Smoothed,
    /// The causal fused EIF trajectory (`sensorbox fuse`).
    Eif,
    /// GNSS position through the lever arm, IMU orientation (no fusion).
    RtkImu,
    /// The simulator's exact poses (simulated sessions).
    GroundTruth,
}

impl PoseSource {
    pub const ALL: [PoseSource; 4] = [PoseSource::Smoothed, PoseSource::Eif, PoseSource::RtkImu, PoseSource::GroundTruth];

    pub fn as_str(self) -> &'static str {
        match self {
            PoseSource::Smoothed => "smoothed",
            PoseSource::Eif => "eif",
            PoseSource::RtkImu => "rtk-imu",
            PoseSource::GroundTruth => "ground-truth",
        }
    }
}

/// Old spellings still accepted (with a deprecation warning): the new name, and why.
const DEPRECATED_NAMES: [(&str, PoseSource); 2] = [("rtk", PoseSource::RtkImu), ("ground_truth", PoseSource::GroundTruth)];

/// A source name that is not one.
#[derive(Debug, thiserror::Error)]
#[error("unknown pose source {0:?} (sources: smoothed, eif, rtk-imu, ground-truth)")]
pub struct UnknownPoseSource(pub String);

impl FromStr for PoseSource {
    type Err = UnknownPoseSource;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if let Some(p) = PoseSource::ALL.into_iter().find(|p| p.as_str() == s) {
            return Ok(p);
        }
        match DEPRECATED_NAMES.iter().find(|(old, _)| *old == s) {
            Some(&(old, p)) => {
                tracing::warn!("pose source {old:?} is deprecated: it is now spelled {:?}", p.as_str());
                Ok(p)
            }
            None => Err(UnknownPoseSource(s.into())),
        }
    }
}

/// What the GNSS receiver says of its own solution; each has its own error correlation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, PartialOrd, Ord)]
#[serde(rename_all = "kebab-case")]
pub enum GnssRegime {
    Fixed,
    Float,
    Standalone,
}

impl GnssRegime {
    /// The receiver's carrier solution this regime is.
    pub fn of_carrier(c: CarrierSolution) -> GnssRegime {
        match c {
            CarrierSolution::Fixed => GnssRegime::Fixed,
            CarrierSolution::Float => GnssRegime::Float,
            CarrierSolution::None => GnssRegime::Standalone,
        }
    }

    /// Its name: the RTK state topic's (`fixed`, `float`, `none`; `session::topics`).
    pub fn as_str(self) -> &'static str {
        let carrier = match self {
            GnssRegime::Fixed => CarrierSolution::Fixed,
            GnssRegime::Float => CarrierSolution::Float,
            GnssRegime::Standalone => CarrierSolution::None,
        };
        crate::session::topics::rtk_state_name(carrier)
    }

    /// The RTK state topic's message (`fixed`, `float`, `none`).
    pub fn parse(s: &str) -> Option<GnssRegime> {
        crate::session::topics::parse_rtk_state(s).map(GnssRegime::of_carrier)
    }

    /// The regime of a fix: the receiver's RTK state of the same epoch when recorded;
    /// otherwise from the fix itself: NavSatFix status 2 (GBAS) is RTK, float and fixed told
    /// apart by the receiver's accuracy (horizontal sigma below 5 cm: fixed).
    pub fn of_fix(status: i8, horizontal_var: f64, recorded: Option<GnssRegime>) -> GnssRegime {
        match recorded {
            Some(r) => r,
            None if status >= 2 && horizontal_var < 0.05f64.powi(2) => GnssRegime::Fixed,
            None if status >= 2 => GnssRegime::Float,
            None => GnssRegime::Standalone,
        }
    }
}

/// The origin rule of `w`: the first fix (in time order) with RTK, float or fixed; else the
/// first fix at all. `fixes` yields (stamp, latitude, longitude, height, regime).
pub fn gnss_origin(fixes: impl IntoIterator<Item = (i64, f64, f64, f64, GnssRegime)>) -> Option<(EnuFrame, i64, GnssRegime)> {
    let mut first = None;
    for f in fixes {
        if f.4 != GnssRegime::Standalone {
            return Some((EnuFrame::new(f.1, f.2, f.3), f.0, f.4));
        }
        first.get_or_insert(f);
    }
    first.map(|f| (EnuFrame::new(f.1, f.2, f.3), f.0, f.4))
}

/// The origin of the simulator's `w` (`config.sim_layout.origin_*` in the manifest): what
/// ground truth is expressed in.
pub fn sim_origin(manifest: &Manifest) -> Option<EnuFrame> {
    let l = manifest.config.get("sim_layout")?.as_table()?;
    let f = |k: &str| l.get(k).and_then(|v| v.as_float());
    Some(EnuFrame::new(f("origin_lat_deg")?, f("origin_lon_deg")?, f("origin_height_m")?))
}

/// Ground truth (`sb` in the simulator's `w`), when the session has it: read from its own
/// device's files only (a session's camera files are large); samples that do not decode or
/// are not finite are left out, as a damaged file's tail is. Also returns what damaged files lost.
pub fn load_ground_truth(session: &SessionReader) -> Result<(Option<Trajectory>, ReadLosses), ReaderError> {
    let Some(info) = session.manifest.streams.get(TRUTH_TOPIC) else { return Ok((None, ReadLosses::default())) };
    let mut samples = Vec::new();
    let losses = session.read_device(&info.device, &[TRUTH_TOPIC], |m| -> Result<(), ReaderError> {
        if let Ok(msg) = decode::odometry(m.data) {
            let o = &msg.odometry;
            let finite = [o.position.x, o.position.y, o.position.z, o.orientation.w, o.orientation.x, o.orientation.y, o.orientation.z].iter().all(|v| v.is_finite());
            if finite {
                let pose = Pose::new(o.position, o.orientation.normalized());
                samples.push(TrajectorySample { t_ns: msg.stamp_ns, pose, velocity: o.linear_velocity, pose_cov: o.pose_cov });
            }
        }
        Ok(())
    })?;
    Ok(((!samples.is_empty()).then(|| Trajectory::from_samples("w", "sb", samples)), losses))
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
pub fn load(session: &SessionReader, source: PoseSource) -> Result<BoxPoses, PoseError> {
    let poses = match source {
        PoseSource::Smoothed | PoseSource::Eif => {
            if !session.dir.join(FUSED_TRAJECTORY_FILE).is_file() {
                return Err(PoseError::NoTrajectory { session: session.dir.clone() });
            }
            let (source, trajectory) = match source {
                PoseSource::Smoothed => match Trajectory::load_odometry(session, SMOOTHED_TRAJECTORY_TOPIC) {
                    Ok(t) => (source, t),
                    Err(ReaderError::NoSuchTopic { .. }) => {
                        tracing::warn!(session = %session.dir.display(), "{FUSED_TRAJECTORY_FILE} has no smoothed track {SMOOTHED_TRAJECTORY_TOPIC} (fused before the smoother; run `sensorbox fuse` again for it): using the causal {FUSED_TRAJECTORY_TOPIC} poses");
                        (PoseSource::Eif, Trajectory::load_odometry(session, FUSED_TRAJECTORY_TOPIC)?)
                    }
                    Err(e) => return Err(e.into()),
                },
                _ => (source, Trajectory::load_odometry(session, FUSED_TRAJECTORY_TOPIC)?),
            };
            let origin = match fused_origin(session)? {
                Some(o) => o,
                None => origin_of_fixes(session, &read_fixes(session)?)?,
            };
            BoxPoses { source, trajectory, origin, max_gap_ns: 200_000_000 }
        }
        PoseSource::GroundTruth => {
            let no_truth = || PoseError::NoGroundTruth { session: session.dir.clone() };
            let trajectory = load_ground_truth(session)?.0.ok_or_else(no_truth)?;
            let origin = sim_origin(&session.manifest).ok_or_else(no_truth)?;
            BoxPoses { source, trajectory, origin, max_gap_ns: 100_000_000 }
        }
        PoseSource::RtkImu => rtk_imu_poses(session)?,
    };
    if poses.trajectory.samples.len() < 2 {
        return Err(PoseError::EmptyTrajectory { session: session.dir.clone(), poses: source.as_str() });
    }
    Ok(poses)
}

/// The origin the fusion wrote with its trajectory: the one `/eif/origin` NavSatFix in
/// `eif.mcap` (absent: `None`, and the caller applies [`gnss_origin`] itself, as the fusion did).
fn fused_origin(session: &SessionReader) -> Result<Option<EnuFrame>, PoseError> {
    let mut origin = None;
    session.read_device(FUSED_TRAJECTORY_FILE.trim_end_matches(".mcap"), &[FUSED_ORIGIN_TOPIC], |m| -> Result<(), ReaderError> {
        let f = decode::nav_sat_fix(m.data).map_err(|e| m.decode_error(0, e))?;
        if f.latitude.is_finite() && f.longitude.is_finite() && f.altitude.is_finite() {
            origin.get_or_insert(EnuFrame::new(f.latitude, f.longitude, f.altitude));
        }
        Ok(())
    })?;
    Ok(origin)
}

/// A usable fix (a fix, finite) and its regime.
struct Fix {
    msg: decode::NavSatFixMsg,
    regime: GnssRegime,
}

fn origin_of_fixes(session: &SessionReader, fixes: &[Fix]) -> Result<EnuFrame, PoseError> {
    gnss_origin(fixes.iter().map(|f| (f.msg.stamp_ns, f.msg.latitude, f.msg.longitude, f.msg.altitude, f.regime)))
        .map(|o| o.0)
        .ok_or_else(|| PoseError::NoFix { session: session.dir.clone() })
}

/// The session's fixes in time order, each with its regime (the RTK state topic of the same
/// device, matched by the receiver's epoch counter, else [`GnssRegime::of_fix`]).
fn read_fixes(session: &SessionReader) -> Result<Vec<Fix>, PoseError> {
    let fix_topic = crate::session::topics::GNSS_FIX;
    let Some(device) = session.manifest.streams.get(fix_topic).map(|s| s.device.clone()) else {
        return Err(PoseError::NoTopic { session: session.dir.clone(), topic: fix_topic.into() });
    };
    let rtk_topic = session
        .manifest
        .streams
        .iter()
        .find(|(t, s)| s.device == device && s.ros_type == "diagnostic_msgs/msg/DiagnosticStatus" && t.ends_with("rtk"))
        .map(|(t, _)| t.clone());
    let mut topics = vec![fix_topic];
    topics.extend(rtk_topic.as_deref());
    let mut fixes = Vec::new();
    let mut states: HashMap<u32, (u64, GnssRegime)> = HashMap::new();
    let mut index = 0u64;
    session.read_device(&device, &topics, |m| -> Result<(), ReaderError> {
        if m.topic != fix_topic {
            if let Some(r) = decode::diagnostic_status(m.data).ok().and_then(|d| GnssRegime::parse(&d.message)) {
                states.insert(m.sequence, (m.log_time, r));
            }
            return Ok(());
        }
        let f = decode::nav_sat_fix(m.data).map_err(|e| m.decode_error(index, e))?;
        index += 1;
        // status -1: no fix.
        if f.status >= 0 && f.latitude.is_finite() && f.longitude.is_finite() && f.altitude.is_finite() {
            fixes.push((f, m.sequence, m.log_time));
        }
        Ok(())
    })?;
    let mut fixes: Vec<Fix> = fixes
        .into_iter()
        .map(|(msg, seq, log_ns)| {
            let recorded = states.get(&seq).filter(|(t, _)| t.abs_diff(log_ns) < 1_000_000_000).map(|s| s.1);
            let regime = GnssRegime::of_fix(msg.status, msg.position_cov[0].max(msg.position_cov[4]), recorded);
            Fix { msg, regime }
        })
        .collect();
    fixes.sort_by_key(|f| f.msg.stamp_ns);
    Ok(fixes)
}

fn frame_of(session: &SessionReader, topic: &str) -> Result<String, PoseError> {
    session
        .manifest
        .streams
        .get(topic)
        .map(|s| s.frame_id.clone())
        .ok_or_else(|| PoseError::NoTopic { session: session.dir.clone(), topic: topic.into() })
}

fn rtk_imu_poses(session: &SessionReader) -> Result<BoxPoses, PoseError> {
    let fixes = read_fixes(session)?;
    let origin = origin_of_fixes(session, &fixes)?;
    let gnss_frame = frame_of(session, crate::session::topics::GNSS_FIX)?;
    let imu_frame = frame_of(session, crate::session::topics::IMU_DATA)?;
    let lever = frame_pose(&session.manifest, &gnss_frame, "sb")?.translation;
    let imu_in_sb = frame_pose(&session.manifest, &imu_frame, "sb")?.rotation;
    let antenna: Vec<(i64, Vec3)> = fixes.iter().map(|f| (f.msg.stamp_ns, origin.to_enu(f.msg.latitude, f.msg.longitude, f.msg.altitude))).collect();
    let mut samples = Vec::new();
    let mut index = 0u64;
    let imu_device = session.manifest.streams.get(crate::session::topics::IMU_DATA).map(|s| s.device.clone()).unwrap_or_default();
    session.read_device(&imu_device, &[crate::session::topics::IMU_DATA], |m| -> Result<(), ReaderError> {
        index += 1;
        // 400 Hz orientation is finer than the 10 Hz positions need; 100 Hz keeps memory low.
        if !(index - 1).is_multiple_of(4) {
            return Ok(());
        }
        let imu = decode::imu(m.data).map_err(|e| m.decode_error(index - 1, e))?;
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
    if index == 0 {
        return Err(PoseError::NoTopic { session: session.dir.clone(), topic: crate::session::topics::IMU_DATA.into() });
    }
    Ok(BoxPoses { source: PoseSource::RtkImu, trajectory: Trajectory::from_samples("w", "sb", samples), origin, max_gap_ns: 100_000_000 })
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

    #[test]
    fn origin_is_the_first_rtk_fix_else_the_first_fix() {
        use GnssRegime::*;
        let o = gnss_origin([(1, 45.0, 7.0, 0.0, Standalone), (2, 45.1, 7.0, 0.0, Float), (3, 45.2, 7.0, 0.0, Fixed)]).unwrap();
        assert_eq!((o.1, o.2, o.0.lat_deg), (2, Float, 45.1));
        let o = gnss_origin([(1, 45.0, 7.0, 0.0, Standalone), (2, 45.1, 7.0, 0.0, Standalone)]).unwrap();
        assert_eq!((o.1, o.2), (1, Standalone));
        assert!(gnss_origin([]).is_none());
    }

    #[test]
    fn names_parse_and_old_spellings_still_do() {
        for p in PoseSource::ALL {
            assert_eq!(p.as_str().parse::<PoseSource>().unwrap(), p);
        }
        assert_eq!("ground_truth".parse::<PoseSource>().unwrap(), PoseSource::GroundTruth);
        assert_eq!("rtk".parse::<PoseSource>().unwrap(), PoseSource::RtkImu);
        assert_eq!("smoothed".parse::<PoseSource>().unwrap(), PoseSource::Smoothed);
        assert!("gps".parse::<PoseSource>().is_err());
    }

    #[test]
    fn regime_from_the_recorded_state_else_from_the_fix() {
        assert_eq!(GnssRegime::of_fix(2, 1e-4, Some(GnssRegime::Standalone)), GnssRegime::Standalone);
        assert_eq!(GnssRegime::of_fix(2, 1e-4, None), GnssRegime::Fixed);
        assert_eq!(GnssRegime::of_fix(2, 0.1, None), GnssRegime::Float);
        assert_eq!(GnssRegime::of_fix(0, 1e-4, None), GnssRegime::Standalone);
        assert_eq!(GnssRegime::parse("none"), Some(GnssRegime::Standalone));
    }
}
