//! What the fusion reads from a session: the IMU, GNSS (fix, velocity, RTK state), T265 and,
//! in simulated sessions, ground truth (through the reader stage's pose loader), each checked
//! sample by sample by one reader ([`read_checked`]). A sample that cannot be
//! decoded, carries NaN/inf, or is physically absurd is rejected and counted by reason; the
//! rest are kept in stream order and merged by `header.stamp` later.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use serde::Serialize;

use crate::geodesy::EnuFrame;
use crate::geom::{Pose, Quat, Vec3};
use crate::reader::session::{Message, ReaderError, SessionReader};
use crate::reader::poses;
use crate::reader::trajectory::Trajectory;

use crate::session::ros2::decode;

use super::eif::GnssRegime;
use super::params::{EifParams, SensorClass};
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
    Io {
        path: PathBuf,
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: writing the fused trajectory: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: crate::session::writer::WriterError,
    },
    #[error("{path}: drawing the report's plots: {reason}")]
    Plot { path: PathBuf, reason: String },
    #[error("smoothing the fused trajectory: {0}")]
    Smoother(#[from] super::rts::SmootherError),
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
    /// Position variance it reports, m²: realsense-ros's tracker-confidence levels
    /// (0.01 · 10^(3 - confidence)); 0 when it reports none.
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
    /// Samples kept with an assumption in place of a missing part, by what was assumed (a
    /// fix recorded without a covariance, an IMU orientation of unknown accuracy left out).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub assumed: BTreeMap<String, u64>,
}

impl StreamCount {
    fn new(topic: &str) -> Self {
        StreamCount { topic: topic.into(), ..Default::default() }
    }
    pub fn reject(&mut self, why: &str) {
        *self.rejected.entry(why.into()).or_default() += 1;
    }
    pub fn assume(&mut self, what: &str) {
        *self.assumed.entry(what.into()).or_default() += 1;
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
    /// The white noise the IMU's messages report, when they report one.
    pub imu_noise_reported: Option<ReportedImuNoise>,
    /// What the relative odometry (`t265`) is: the box's T265, or odometry imported from a
    /// recording (wheel or visual).
    pub relative: RelativeOdometry,
}

/// The relative-odometry source a session has; it names its comparison track.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RelativeOdometry {
    #[default]
    T265,
    /// `nav_msgs/Odometry` of another device (an imported recording's wheel odometry).
    Odometry,
}

impl RelativeOdometry {
    /// The report's key of its track (`sources.t265`, `sources.odometry`) and its file stem.
    pub fn key(self) -> &'static str {
        match self {
            RelativeOdometry::T265 => "t265",
            RelativeOdometry::Odometry => "odometry",
        }
    }
    /// The plots' label.
    pub fn label(self) -> &'static str {
        match self {
            RelativeOdometry::T265 => "T265",
            RelativeOdometry::Odometry => "ODOMETRY",
        }
    }
}

/// What an IMU's own messages say of its noise: the median per-sample variance of its rates
/// and accelerations (the mean of each covariance's diagonal) and its sample rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ReportedImuNoise {
    pub gyro_var: f64,
    pub accel_var: f64,
    pub rate_hz: f64,
}

impl ReportedImuNoise {
    /// Noise densities (rad/s/√Hz, m/s²/√Hz) of a per-sample sigma at the sample rate, as
    /// Kalibr's IMU noise model relates them (`sigma_discrete = density · √rate`).
    pub fn densities(&self) -> (f64, f64) {
        ((self.gyro_var / self.rate_hz).sqrt(), (self.accel_var / self.rate_hz).sqrt())
    }
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// A T265 step faster than this is a relocalisation jump, not motion.
const MAX_T265_SPEED: f64 = 20.0;

/// `sensor_msgs/NavSatFix` `position_covariance_type` UNKNOWN.
const COVARIANCE_TYPE_UNKNOWN: u8 = 0;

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

/// One stream read by [`read_checked`]: its counts and its check. `check` decodes and judges a
/// message: it keeps a good sample itself and returns its stamp (`None`: a stream without
/// one), or says why the sample is rejected; it may also note a partial rejection in the
/// counts (a sample kept without one of its parts).
struct CheckedStream<'a> {
    count: StreamCount,
    last_stamp: i64,
    #[allow(clippy::type_complexity)]
    check: Box<dyn FnMut(&Message<'_>, &mut StreamCount) -> Result<Option<i64>, &'static str> + 'a>,
}

impl<'a> CheckedStream<'a> {
    fn new(topic: &str, check: impl FnMut(&Message<'_>, &mut StreamCount) -> Result<Option<i64>, &'static str> + 'a) -> Self {
        CheckedStream { count: StreamCount::new(topic), last_stamp: i64::MIN, check: Box::new(check) }
    }

    /// The counts, the check (and what it borrows) let go.
    fn into_count(self) -> StreamCount {
        self.count
    }
}

/// Reads the streams of one device in one pass over its files, sample by sample: each is
/// counted as read, then kept or rejected by its stream's check; kept stamps earlier than the
/// one before are counted out of order. Returns what damaged files lost.
fn read_checked(s: &SessionReader, device: &str, streams: &mut [&mut CheckedStream<'_>]) -> Result<Vec<(PathBuf, String)>, FusionError> {
    let topics: Vec<String> = streams.iter().map(|c| c.count.topic.clone()).collect();
    let topics: Vec<&str> = topics.iter().map(String::as_str).collect();
    let losses = s.read_device(device, &topics, |m| -> Result<(), FusionError> {
        let Some(c) = streams.iter_mut().find(|c| c.count.topic == m.topic) else { return Ok(()) };
        c.count.read += 1;
        match (c.check)(m, &mut c.count) {
            Ok(stamp) => {
                if let Some(t) = stamp {
                    if t < c.last_stamp {
                        c.count.out_of_order += 1;
                    }
                    c.last_stamp = c.last_stamp.max(t);
                }
                c.count.kept += 1;
            }
            Err(why) => c.count.reject(why),
        }
        Ok(())
    })?;
    Ok(losses.files)
}

impl Inputs {
    /// Which sensors' defaults suit the session: by its IMU's device kind.
    pub fn sensor_class(dir: &std::path::Path) -> Result<SensorClass, FusionError> {
        let m = crate::session::manifest::Manifest::load(dir).map_err(ReaderError::from)?;
        let kind = m.streams.values().find(|i| i.ros_type == "sensor_msgs/msg/Imu").and_then(|i| m.devices.get(&i.device)).map(|d| d.kind.clone()).unwrap_or_default();
        Ok(if kind.is_empty() { SensorClass::Box } else { SensorClass::of_imu_kind(&kind) })
    }

    /// [`Inputs::load_with`] with the box's default parameters.
    pub fn load(dir: &std::path::Path) -> Result<Inputs, FusionError> {
        Inputs::load_with(dir, &EifParams::default())
    }

    /// The session's streams, checked; `params` gives what is assumed where a sample lacks a
    /// part (the accuracy of a fix recorded without a covariance).
    pub fn load_with(dir: &std::path::Path, params: &EifParams) -> Result<Inputs, FusionError> {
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
            let span = inp.span_ns;
            let imu = &mut inp.imu;
            let (mut gyro_vars, mut accel_vars) = (Vec::new(), Vec::new());
            let mut stream = CheckedStream::new(&topic, |m, c| {
                let d = decode::imu(m.data).map_err(|_| "undecodable")?;
                let diag = |c: &[f64; 9]| (c[0] + c[4] + c[8]) / 3.0;
                let (gv, av) = (diag(&d.angular_velocity_cov), diag(&d.linear_acceleration_cov));
                if gv.is_finite() && gv > 0.0 && d.angular_velocity_cov[0] > 0.0 {
                    gyro_vars.push(gv);
                }
                if av.is_finite() && av > 0.0 && d.linear_acceleration_cov[0] > 0.0 {
                    accel_vars.push(av);
                }
                if !in_span(d.stamp_ns, span) {
                    return Err("stamp outside the session");
                }
                if !finite3(d.angular_velocity) || !finite3(d.linear_acceleration) {
                    return Err("not finite");
                }
                if d.linear_acceleration.norm() > MAX_ACCEL || d.angular_velocity.norm() > MAX_GYRO {
                    return Err("beyond sensor range");
                }
                let oc = m3_from_row_major(&d.orientation_cov);
                let orientation = if d.orientation_cov[0] < 0.0 {
                    None // "no orientation estimate" (sensor_msgs/Imu convention)
                } else if d.orientation_cov.iter().all(|&x| x == 0.0) {
                    // "Covariance unknown" (sensor_msgs/Imu): an orientation of unknown
                    // accuracy is not fused; the rates and accelerations are.
                    c.assume("orientation covariance unknown: orientation not fused");
                    None
                } else if !finite_q(d.orientation) || (d.orientation.norm() - 1.0).abs() > 0.05 || !cov_ok(&oc) {
                    c.reject("orientation not a unit quaternion (kept rates)");
                    None
                } else {
                    // q_w-sb = q_w-imu q_imu-sb (equation (1)).
                    Some(((d.orientation.normalized() * mount.rotation.conj()).normalized(), oc))
                };
                imu.push(ImuSample {
                    t_ns: d.stamp_ns,
                    gyro: mount.rotation.rotate(d.angular_velocity),
                    acc: mount.rotation.rotate(d.linear_acceleration),
                    orientation,
                });
                Ok(Some(d.stamp_ns))
            });
            inp.losses.extend(read_checked(&s, &dev, &mut [&mut stream])?);
            inp.counts.insert("imu".into(), stream.into_count());
            let (first, last) = (inp.imu.iter().map(|x| x.t_ns).min(), inp.imu.iter().map(|x| x.t_ns).max());
            if let (Some(g), Some(a), Some(t0), Some(t1)) = (median(gyro_vars), median(accel_vars), first, last) {
                if t1 > t0 && inp.imu.len() > 1 {
                    inp.imu_noise_reported = Some(ReportedImuNoise { gyro_var: g, accel_var: a, rate_hz: (inp.imu.len() - 1) as f64 / ((t1 - t0) as f64 * 1e-9) });
                }
            }
        }

        // GNSS: fix, velocity, RTK state.
        if let Some((topic, dev)) = find_stream(&s, "sensor_msgs/msg/NavSatFix", |_, _| true) {
            inp.gnss_lever = mount_of(&dev).translation;
            let vel_topic = find_stream(&s, "geometry_msgs/msg/TwistWithCovarianceStamped", |_, d| d == dev).map(|x| x.0);
            let rtk_topic = find_stream(&s, "diagnostic_msgs/msg/DiagnosticStatus", |t, d| d == dev && t.ends_with("rtk")).map(|x| x.0);
            // RTK state by the receiver's epoch counter (the MCAP sequence of all three).
            let mut rtk: HashMap<u32, (u64, GnssRegime)> = HashMap::new();
            let mut raw_fixes = Vec::new();
            let span = inp.span_ns;
            let vels = &mut inp.vels;
            let unknown_cov = {
                let (h, v) = (params.fix_sigma_unknown_h.powi(2), params.fix_sigma_unknown_v.powi(2));
                [[h, 0.0, 0.0], [0.0, h, 0.0], [0.0, 0.0, v]]
            };
            let mut fix_stream = CheckedStream::new(&topic, |m, c| {
                let d = decode::nav_sat_fix(m.data).map_err(|_| "undecodable")?;
                let cov = m3_from_row_major(&d.position_cov);
                if !d.latitude.is_finite() || !d.longitude.is_finite() || !d.altitude.is_finite() {
                    return Err("not finite");
                }
                if d.latitude.abs() > 90.0 || d.longitude.abs() > 180.0 || d.altitude.abs() > MAX_HEIGHT {
                    return Err("outside WGS84 / height range");
                }
                if d.status < 0 {
                    return Err("no fix");
                }
                if !in_span(d.stamp_ns, span) {
                    return Err("stamp outside the session");
                }
                let cov = if d.position_cov_type == COVARIANCE_TYPE_UNKNOWN {
                    c.assume("covariance unknown: fix_sigma_unknown_h/_v");
                    unknown_cov
                } else if cov_ok(&cov) {
                    cov
                } else {
                    return Err("no usable covariance");
                };
                let t = d.stamp_ns;
                raw_fixes.push((d, m.sequence, m.log_time, cov));
                Ok(Some(t))
            });
            let mut vel_stream = CheckedStream::new(vel_topic.as_deref().unwrap_or("-"), |m, _| {
                let d = decode::twist_with_covariance(m.data).map_err(|_| "undecodable")?;
                let cov = [[d.cov[0], d.cov[1], d.cov[2]], [d.cov[6], d.cov[7], d.cov[8]], [d.cov[12], d.cov[13], d.cov[14]]];
                if !finite3(d.linear) {
                    return Err("not finite");
                }
                if d.linear.norm() > MAX_SPEED {
                    return Err("beyond a robot's speed");
                }
                if !in_span(d.stamp_ns, span) {
                    return Err("stamp outside the session");
                }
                if !cov_ok(&cov) {
                    return Err("no usable covariance");
                }
                vels.push(VelSample { t_ns: d.stamp_ns, vel: d.linear, cov });
                Ok(Some(d.stamp_ns))
            });
            let mut rtk_stream = CheckedStream::new(rtk_topic.as_deref().unwrap_or("-"), |m, _| {
                let d = decode::diagnostic_status(m.data).map_err(|_| "undecodable")?;
                let regime = GnssRegime::parse(&d.message).ok_or("unknown RTK state")?;
                rtk.insert(m.sequence, (m.log_time, regime));
                // Matched to its fix by epoch counter, not by time: no order to check.
                Ok(None)
            });
            let mut streams: Vec<&mut CheckedStream> = vec![&mut fix_stream];
            if vel_topic.is_some() {
                streams.push(&mut vel_stream);
            }
            if rtk_topic.is_some() {
                streams.push(&mut rtk_stream);
            }
            inp.losses.extend(read_checked(&s, &dev, &mut streams)?);
            let (cf, cv, cr) = (fix_stream.into_count(), vel_stream.into_count(), rtk_stream.into_count());
            for (d, seq, log_ns, cov) in raw_fixes {
                // The receiver's RTK state of the same epoch when recorded (same counter,
                // received together), else from the fix itself.
                let recorded = rtk.get(&seq).filter(|(t, _)| t.abs_diff(log_ns) < 1_000_000_000).map(|s| s.1);
                let regime = GnssRegime::of_fix(d.status, cov[0][0].max(cov[1][1]), recorded);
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
        let is_t265 = |t: &str, d: &str| crate::session::topics::is_odometry_topic(t) || s.manifest.devices.get(d).is_some_and(|x| x.kind.contains("t265"));
        if let Some((topic, dev)) = find_stream(&s, "nav_msgs/msg/Odometry", is_t265) {
            inp.t265_mount = mount_of(&dev);
            if !s.manifest.devices.get(&dev).is_some_and(|x| x.kind.contains("t265")) {
                inp.relative = RelativeOdometry::Odometry;
            }
            let span = inp.span_ns;
            let t265 = &mut inp.t265;
            let mut stream = CheckedStream::new(&topic, |m, _| {
                let msg = decode::odometry(m.data).map_err(|_| "undecodable")?;
                let d = &msg.odometry;
                if !finite3(d.position) || !finite_q(d.orientation) {
                    return Err("not finite");
                }
                if (d.orientation.norm() - 1.0).abs() > 0.05 || d.position.norm() > 1e5 {
                    return Err("not a pose");
                }
                if !in_span(msg.stamp_ns, span) {
                    return Err("stamp outside the session");
                }
                // Not reported (zero, unknown): 0, which the filter takes as high confidence.
                let var = if d.pose_cov[0].is_finite() && d.pose_cov[0] > 0.0 { d.pose_cov[0] } else { 0.0 };
                t265.push(T265Sample { t_ns: msg.stamp_ns, pose: Pose::new(d.position, d.orientation.normalized()), var });
                Ok(Some(msg.stamp_ns))
            });
            inp.losses.extend(read_checked(&s, &dev, &mut [&mut stream])?);
            inp.counts.insert("t265".into(), stream.into_count());
        }

        // Ground truth (simulated sessions) and the simulator's origin.
        let (truth, losses) = poses::load_ground_truth(&s)?;
        inp.truth = truth;
        inp.losses.extend(losses.files);
        inp.sim_origin = poses::sim_origin(&s.manifest);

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
