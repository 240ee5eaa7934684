//! What the fusion reads from a session: the IMU, GNSS (fix, velocity, RTK state), T265 and,
//! in simulated sessions, ground truth, each checked sample by sample. A sample that cannot be
//! decoded, carries NaN/inf, or is physically absurd is rejected and counted by reason; the
//! rest are kept in stream order and merged by `header.stamp` later.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use serde::Serialize;

use crate::geodesy::EnuFrame;
use crate::geom::{Pose, Quat, Vec3};
use crate::reader::session::{ReaderError, SessionReader};
use crate::reader::trajectory::{Trajectory, TrajectorySample};

/// Ground truth of simulated sessions: `sb` in the simulator's `w`.
pub const TRUTH_TOPIC: &str = "/ground_truth/odom";
use crate::session::ros2::decode;

use super::eif::GnssRegime;
use super::linalg::{m3_from_row_major, M3};

#[derive(Debug, thiserror::Error)]
pub enum FusionError {
    #[error(transparent)]
    Reader(#[from] ReaderError),
    #[error("{session}: no usable IMU samples (stream {topic}): the EIF's prediction needs the IMU's rates and accelerations")]
    NoImu { session: PathBuf, topic: String },
    #[error("{session}: neither GNSS fixes nor T265 poses: nothing to fuse with the IMU")]
    NothingToFuse { session: PathBuf },
    #[error("{path}: {what}: {source}")]
    Io { path: PathBuf, what: String, source: std::io::Error },
    #[error("{path}: writing the fused trajectory: {reason}")]
    Write { path: PathBuf, reason: String },
}

#[derive(Debug, Clone, Copy)]
pub struct ImuSample {
    pub t_ns: i64,
    /// Rate and specific force in `sb`.
    pub gyro: Vec3,
    pub acc: Vec3,
    /// `q_w-sb` from the AHRS, with its error covariance (rotation vector, roll/pitch/heading).
    pub orientation: Option<(Quat, M3)>,
}

#[derive(Debug, Clone, Copy)]
pub struct FixSample {
    pub t_ns: i64,
    pub seq: u32,
    pub log_ns: u64,
    pub lat: f64,
    pub lon: f64,
    pub height: f64,
    pub cov: M3,
    pub regime: GnssRegime,
}

#[derive(Debug, Clone, Copy)]
pub struct VelSample {
    pub t_ns: i64,
    pub vel: Vec3,
    pub cov: M3,
}

#[derive(Debug, Clone, Copy)]
pub struct T265Sample {
    pub t_ns: i64,
    /// Pose of the T265 in its odometry frame (gravity aligned, origin where it started).
    pub pose: Pose,
    /// Position variance it reports (tracker confidence), m².
    pub var: f64,
}

/// Per stream: what was read, used and rejected (by reason).
#[derive(Debug, Clone, Default, Serialize)]
pub struct StreamCount {
    pub topic: String,
    pub read: u64,
    pub kept: u64,
    pub rejected: BTreeMap<String, u64>,
    /// Samples whose stamp was earlier than the previous one of the same stream (placed by
    /// time in the merge).
    pub out_of_order: u64,
}

impl StreamCount {
    fn new(topic: &str) -> Self {
        StreamCount { topic: topic.into(), ..Default::default() }
    }
    pub fn reject(&mut self, why: &str) {
        *self.rejected.entry(why.into()).or_default() += 1;
    }
    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }
}

/// The inputs of one fusion run.
#[derive(Debug, Default)]
pub struct Inputs {
    pub session: PathBuf,
    pub imu: Vec<ImuSample>,
    pub fixes: Vec<FixSample>,
    pub vels: Vec<VelSample>,
    pub t265: Vec<T265Sample>,
    /// `T_sb-t265` and the antenna lever arm (`p_sb-gnss`).
    pub t265_mount: Pose,
    pub gnss_lever: Vec3,
    pub imu_mount: Pose,
    pub truth: Option<Trajectory>,
    /// The simulator's world origin (ground truth is in that ENU frame).
    pub sim_origin: Option<EnuFrame>,
    pub counts: BTreeMap<String, StreamCount>,
    /// Files that were damaged or truncated, and what was lost.
    pub losses: Vec<(PathBuf, String)>,
    /// Session span (stamps outside it, with a margin, are absurd).
    pub span_ns: (i64, i64),
    /// The session's static transforms (written again beside the fused trajectory).
    pub frames: Vec<crate::session::ros2::encode::StaticTransform>,
}

/// A T265 step faster than this is a relocalisation jump, not motion.
const MAX_T265_SPEED: f64 = 20.0;

impl Inputs {
    /// Drops T265 poses that jump (relocalisation): the chain continues from the last good one.
    fn drop_t265_jumps(&mut self) {
        let mut kept: Vec<T265Sample> = Vec::with_capacity(self.t265.len());
        let mut jumps = 0;
        for s in self.t265.drain(..) {
            if let Some(p) = kept.last() {
                let dt = ((s.t_ns - p.t_ns) as f64 * 1e-9).max(1e-3);
                if (s.pose.translation - p.pose.translation).norm() / dt > MAX_T265_SPEED {
                    jumps += 1;
                    continue;
                }
            }
            kept.push(s);
        }
        self.t265 = kept;
        if let Some(c) = self.counts.get_mut("t265") {
            for _ in 0..jumps {
                c.reject("jump (relocalisation)");
            }
            c.kept -= jumps;
        }
    }
}

/// Which topic of which device, found by ROS type in the manifest.
fn find_stream(s: &SessionReader, ros_type: &str, pred: impl Fn(&str, &str) -> bool) -> Option<(String, String)> {
    s.manifest
        .streams
        .iter()
        .find(|(topic, info)| info.ros_type == ros_type && pred(topic, &info.device))
        .map(|(t, i)| (t.clone(), i.device.clone()))
}

fn finite3(v: Vec3) -> bool {
    v.x.is_finite() && v.y.is_finite() && v.z.is_finite()
}

fn finite_q(q: Quat) -> bool {
    q.w.is_finite() && q.x.is_finite() && q.y.is_finite() && q.z.is_finite()
}

/// A usable covariance: finite, positive diagonal.
fn cov_ok(c: &M3) -> bool {
    c.iter().flatten().all(|x| x.is_finite()) && c[0][0] > 0.0 && c[1][1] > 0.0 && c[2][2] > 0.0
}

/// Sensor ranges beyond which a sample is not a measurement: MTi-300 full scale is 20 g and
/// 450-2000 deg/s depending on the variant; a ground robot never comes near either.
const MAX_ACCEL: f64 = 200.0;
const MAX_GYRO: f64 = 35.0;
/// GNSS: speeds above this are not a robot's; heights outside +-10 km are not a field's.
const MAX_SPEED: f64 = 100.0;
const MAX_HEIGHT: f64 = 10_000.0;
/// Stamps further than this outside the session's span are clock garbage.
const STAMP_MARGIN_NS: i64 = 60_000_000_000;

impl Inputs {
    pub fn load(dir: &std::path::Path) -> Result<Inputs, FusionError> {
        let s = SessionReader::open(dir)?;
        let start = s.manifest.session.start_ns;
        let stop = s.manifest.session.stop_ns.unwrap_or(i64::MAX - STAMP_MARGIN_NS);
        let mut inp = Inputs {
            session: dir.to_path_buf(),
            span_ns: (start - STAMP_MARGIN_NS, stop + STAMP_MARGIN_NS),
            frames: s.manifest.frames.clone(),
            ..Default::default()
        };
        let in_span = |t: i64, span: (i64, i64)| t >= span.0 && t <= span.1;
        let mount_of = |dev: &str| s.manifest.devices.get(dev).map(|d| d.extrinsics).unwrap_or(Pose::IDENTITY);

        // IMU.
        if let Some((topic, dev)) = find_stream(&s, "sensor_msgs/msg/Imu", |_, _| true) {
            let mount = mount_of(&dev);
            inp.imu_mount = mount;
            let mut c = StreamCount::new(&topic);
            let mut last = i64::MIN;
            let span = inp.span_ns;
            let losses = s.read_device(&dev, &[topic.as_str()], |m| {
                c.read += 1;
                let Ok(d) = decode::imu(m.data) else {
                    c.reject("undecodable");
                    return Ok(());
                };
                if !finite3(d.angular_velocity) || !finite3(d.linear_acceleration) || !in_span(d.stamp_ns, span) {
                    c.reject(if in_span(d.stamp_ns, span) { "not finite" } else { "stamp outside the session" });
                    return Ok(());
                }
                if d.linear_acceleration.norm() > MAX_ACCEL || d.angular_velocity.norm() > MAX_GYRO {
                    c.reject("beyond sensor range");
                    return Ok(());
                }
                let oc = m3_from_row_major(&d.orientation_cov);
                let orientation = if d.orientation_cov[0] < 0.0 {
                    None // "no orientation estimate" (sensor_msgs/Imu convention)
                } else if !finite_q(d.orientation) || (d.orientation.norm() - 1.0).abs() > 0.05 || !cov_ok(&oc) {
                    c.reject("orientation not a unit quaternion (kept rates)");
                    None
                } else {
                    // q_w-sb = q_w-imu q_imu-sb (equation (1)).
                    Some(((d.orientation.normalized() * mount.rotation.conj()).normalized(), oc))
                };
                if d.stamp_ns < last {
                    c.out_of_order += 1;
                }
                last = last.max(d.stamp_ns);
                c.kept += 1;
                inp.imu.push(ImuSample {
                    t_ns: d.stamp_ns,
                    gyro: mount.rotation.rotate(d.angular_velocity),
                    acc: mount.rotation.rotate(d.linear_acceleration),
                    orientation,
                });
                Ok(())
            })?;
            inp.losses.extend(losses.files);
            inp.counts.insert("imu".into(), c);
        }

        // GNSS: fix, velocity, RTK state.
        if let Some((topic, dev)) = find_stream(&s, "sensor_msgs/msg/NavSatFix", |_, _| true) {
            inp.gnss_lever = mount_of(&dev).translation;
            let vel_topic = find_stream(&s, "geometry_msgs/msg/TwistWithCovarianceStamped", |_, d| d == dev).map(|x| x.0);
            let rtk_topic = find_stream(&s, "diagnostic_msgs/msg/DiagnosticStatus", |t, d| d == dev && t.ends_with("rtk")).map(|x| x.0);
            let mut topics = vec![topic.as_str()];
            topics.extend(vel_topic.as_deref());
            topics.extend(rtk_topic.as_deref());
            let mut cf = StreamCount::new(&topic);
            let mut cv = StreamCount::new(vel_topic.as_deref().unwrap_or("-"));
            let mut cr = StreamCount::new(rtk_topic.as_deref().unwrap_or("-"));
            // RTK state by the receiver's epoch counter (the MCAP sequence of all three).
            let mut rtk: HashMap<u32, (u64, GnssRegime)> = HashMap::new();
            let mut raw_fixes = Vec::new();
            let (mut last_f, mut last_v) = (i64::MIN, i64::MIN);
            let span = inp.span_ns;
            let losses = s.read_device(&dev, &topics, |m| {
                if m.topic == topic {
                    cf.read += 1;
                    let Ok(d) = decode::nav_sat_fix(m.data) else {
                        cf.reject("undecodable");
                        return Ok(());
                    };
                    let cov = m3_from_row_major(&d.position_cov);
                    if !d.latitude.is_finite() || !d.longitude.is_finite() || !d.altitude.is_finite() {
                        cf.reject("not finite");
                    } else if d.latitude.abs() > 90.0 || d.longitude.abs() > 180.0 || d.altitude.abs() > MAX_HEIGHT {
                        cf.reject("outside WGS84 / height range");
                    } else if d.status < 0 {
                        cf.reject("no fix");
                    } else if !in_span(d.stamp_ns, span) {
                        cf.reject("stamp outside the session");
                    } else if d.position_cov_type == 0 || !cov_ok(&cov) {
                        cf.reject("no usable covariance");
                    } else {
                        if d.stamp_ns < last_f {
                            cf.out_of_order += 1;
                        }
                        last_f = last_f.max(d.stamp_ns);
                        cf.kept += 1;
                        raw_fixes.push((d, m.sequence, m.log_time, cov));
                    }
                } else if Some(m.topic) == vel_topic.as_deref() {
                    cv.read += 1;
                    let Ok(d) = decode::twist_with_covariance(m.data) else {
                        cv.reject("undecodable");
                        return Ok(());
                    };
                    let cov = [[d.cov[0], d.cov[1], d.cov[2]], [d.cov[6], d.cov[7], d.cov[8]], [d.cov[12], d.cov[13], d.cov[14]]];
                    if !finite3(d.linear) {
                        cv.reject("not finite");
                    } else if d.linear.norm() > MAX_SPEED {
                        cv.reject("beyond a robot's speed");
                    } else if !in_span(d.stamp_ns, span) {
                        cv.reject("stamp outside the session");
                    } else if !cov_ok(&cov) {
                        cv.reject("no usable covariance");
                    } else {
                        if d.stamp_ns < last_v {
                            cv.out_of_order += 1;
                        }
                        last_v = last_v.max(d.stamp_ns);
                        cv.kept += 1;
                        inp.vels.push(VelSample { t_ns: d.stamp_ns, vel: d.linear, cov });
                    }
                } else {
                    cr.read += 1;
                    let Ok(d) = decode::diagnostic_status(m.data) else {
                        cr.reject("undecodable");
                        return Ok(());
                    };
                    let regime = match d.message.as_str() {
                        "fixed" => GnssRegime::Fixed,
                        "float" => GnssRegime::Float,
                        "none" => GnssRegime::Standalone,
                        _ => {
                            cr.reject("unknown RTK state");
                            return Ok(());
                        }
                    };
                    cr.kept += 1;
                    rtk.insert(m.sequence, (m.log_time, regime));
                }
                Ok(())
            })?;
            inp.losses.extend(losses.files);
            for (d, seq, log_ns, cov) in raw_fixes {
                // The receiver's RTK state of the same epoch when recorded (same counter,
                // received together); otherwise from the fix itself: NavSatFix status 2
                // (GBAS) is RTK, float and fixed told apart by the receiver's accuracy.
                let regime = match rtk.get(&seq) {
                    Some(&(t, r)) if t.abs_diff(log_ns) < 1_000_000_000 => r,
                    _ if d.status >= 2 && cov[0][0].max(cov[1][1]) < 0.05f64.powi(2) => GnssRegime::Fixed,
                    _ if d.status >= 2 => GnssRegime::Float,
                    _ => GnssRegime::Standalone,
                };
                inp.fixes.push(FixSample { t_ns: d.stamp_ns, seq, log_ns, lat: d.latitude, lon: d.longitude, height: d.altitude, cov, regime });
            }
            inp.counts.insert("gnss_fix".into(), cf);
            if vel_topic.is_some() {
                inp.counts.insert("gnss_vel".into(), cv);
            }
            if rtk_topic.is_some() {
                inp.counts.insert("gnss_rtk".into(), cr);
            }
        }

        // T265.
        let is_t265 = |t: &str, d: &str| t.ends_with("/odom/sample") || s.manifest.devices.get(d).is_some_and(|x| x.kind.contains("t265"));
        if let Some((topic, dev)) = find_stream(&s, "nav_msgs/msg/Odometry", is_t265) {
            inp.t265_mount = mount_of(&dev);
            let mut c = StreamCount::new(&topic);
            let mut last = i64::MIN;
            let span = inp.span_ns;
            let losses = s.read_device(&dev, &[topic.as_str()], |m| {
                c.read += 1;
                let Ok(d) = decode::odometry(m.data) else {
                    c.reject("undecodable");
                    return Ok(());
                };
                if !finite3(d.position) || !finite_q(d.orientation) {
                    c.reject("not finite");
                } else if (d.orientation.norm() - 1.0).abs() > 0.05 || d.position.norm() > 1e5 {
                    c.reject("not a pose");
                } else if !in_span(d.stamp_ns, span) {
                    c.reject("stamp outside the session");
                } else {
                    if d.stamp_ns < last {
                        c.out_of_order += 1;
                    }
                    last = last.max(d.stamp_ns);
                    c.kept += 1;
                    let var = if d.pose_cov[0].is_finite() && d.pose_cov[0] > 0.0 { d.pose_cov[0] } else { 1e-4 };
                    inp.t265.push(T265Sample { t_ns: d.stamp_ns, pose: Pose::new(d.position, d.orientation.normalized()), var });
                }
                Ok(())
            })?;
            inp.losses.extend(losses.files);
            inp.counts.insert("t265".into(), c);
        }

        // Ground truth (simulated sessions) and the simulator's origin.
        // (Read from its own device's files only: a session's camera files are large.)
        if let Some(info) = s.manifest.streams.get(TRUTH_TOPIC) {
            let mut samples = Vec::new();
            let losses = s.read_device(&info.device, &[TRUTH_TOPIC], |m| {
                if let Ok(o) = decode::odometry(m.data) {
                    if finite3(o.position) && finite_q(o.orientation) {
                        let pose = Pose::new(o.position, o.orientation.normalized());
                        samples.push(TrajectorySample { t_ns: o.stamp_ns, pose, velocity: o.linear_velocity, pose_cov: o.pose_cov });
                    }
                }
                Ok(())
            })?;
            inp.losses.extend(losses.files);
            if !samples.is_empty() {
                inp.truth = Some(Trajectory::from_samples("w", "sb", samples));
            }
        }
        if let Some(layout) = s.manifest.config.get("sim_layout").and_then(|v| v.as_table()) {
            let f = |k: &str| layout.get(k).and_then(|v| v.as_float());
            if let (Some(la), Some(lo), Some(h)) = (f("origin_lat_deg"), f("origin_lon_deg"), f("origin_height_m")) {
                inp.sim_origin = Some(EnuFrame::new(la, lo, h));
            }
        }

        // Merge order: by stamp (stable, so equal stamps keep stream order).
        inp.imu.sort_by_key(|x| x.t_ns);
        inp.fixes.sort_by_key(|x| x.t_ns);
        inp.vels.sort_by_key(|x| x.t_ns);
        inp.t265.sort_by_key(|x| x.t_ns);
        inp.drop_t265_jumps();
        if inp.imu.is_empty() {
            return Err(FusionError::NoImu { session: dir.into(), topic: inp.counts.get("imu").map(|c| c.topic.clone()).unwrap_or_else(|| "(none in the manifest)".into()) });
        }
        if inp.fixes.is_empty() && inp.t265.is_empty() {
            return Err(FusionError::NothingToFuse { session: dir.into() });
        }
        Ok(inp)
    }
}
