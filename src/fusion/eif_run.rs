//! The EIF run over a session's inputs: every sample merged by time (IMU predictions, GNSS
//! position and velocity, AHRS orientation, T265 displacements), the initial state, the
//! re-initialisation after a run of gated fixes, and the fused trajectory on a 50 Hz grid.

// Index loops are the clearest way to write small dense linear algebra.
#![allow(clippy::needless_range_loop)]

use std::collections::HashMap;
use std::path::Path;

use serde::Serialize;

use crate::geodesy::{self, EnuFrame};
use crate::geom::{Pose, Quat, Vec3};
use crate::reader::trajectory::{Trajectory, TrajectorySample};

use super::eif::{Eif, EifParams, InitState, Update};
use super::input::{Inputs, T265Sample};
use super::linalg::{self, M3};
use super::rts::{self, OutState, SmootherError, SmootherStats, Spill};

/// Per measurement kind: applied, gated out, skipped.
#[derive(Debug, Clone, Default, Serialize)]
pub struct UseCount {
    pub applied: u64,
    pub gated: u64,
    pub singular: u64,
    /// Samples not fused by design (AHRS decimation, T265 between keyframes, no anchor yet).
    pub not_fused: u64,
}

impl UseCount {
    fn add(&mut self, u: Update) {
        match u {
            Update::Applied => self.applied += 1,
            Update::Gated(_) => self.gated += 1,
            Update::Singular => self.singular += 1,
        }
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct EifStats {
    pub start_ns: i64,
    pub gnss_position: UseCount,
    pub gnss_velocity: UseCount,
    pub imu_orientation: UseCount,
    pub t265_displacement: UseCount,
    pub imu_predictions: u64,
    /// Heading taken from the direction of travel (no IMU orientation).
    pub yaw_from_motion_at_s: Option<f64>,
    /// Times the position was re-initialised from GNSS after a run of gated fixes.
    pub gnss_reinitialisations: u64,
    pub initial_orientation_source: String,
    pub final_accel_bias: [f64; 3],
    pub final_gyro_bias_dph: [f64; 3],
    pub final_t265_scale: f64,
    pub final_t265_vertical_per_m: f64,
}

/// The EIF's trajectory with the angular rate and velocity covariance of each sample.
#[derive(Debug, Clone)]
pub struct EifRun {
    pub traj: Trajectory,
    /// Angular rate in `sb` and velocity covariance in `w` (row-major 3x3) per sample.
    pub twist: Vec<(Vec3, [f64; 9])>,
    pub stats: EifStats,
}

const OUTPUT_PERIOD_NS: i64 = 20_000_000;
/// A T265 gap longer than this ends the chain of displacements (tracking was lost).
const T265_MAX_GAP_NS: i64 = 500_000_000;

#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Ev {
    // At equal stamps: predict first, then correct.
    Imu(usize),
    Gnss(usize),
    T265(usize),
}

/// Which measurements the run fuses (the IMU always: it drives the prediction).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sensors {
    /// T265 displacements; off for the GNSS + IMU baseline (`sources.gnss_imu`).
    pub t265: bool,
}

impl Sensors {
    pub const ALL: Sensors = Sensors { t265: true };
    pub const GNSS_IMU: Sensors = Sensors { t265: false };
}

/// The EIF over every sensor of the session.
pub fn run_eif(inp: &Inputs, origin: Option<&EnuFrame>, params: &EifParams) -> EifRun {
    run_eif_with(inp, origin, params, Sensors::ALL)
}

/// The EIF over the sensors `use_` selects, the rest of the session ignored.
pub fn run_eif_with(inp: &Inputs, origin: Option<&EnuFrame>, params: &EifParams, use_: Sensors) -> EifRun {
    run(inp, origin, params, use_, None).expect("no scratch file, no I/O")
}

/// The smoothed trajectory (`/smoothed/odom`), in the causal track's form.
#[derive(Debug, Clone)]
pub struct SmoothedRun {
    pub traj: Trajectory,
    pub twist: Vec<(Vec3, [f64; 9])>,
    pub stats: SmootherStats,
}

/// The EIF over every sensor (the causal track, exactly [`run_eif`]'s) and the fixed-interval
/// RTS smoother over it (`rts`), the forward pass spilled to a scratch file in `scratch_dir`
/// (removed before returning).
pub fn run_eif_smoothed(inp: &Inputs, origin: Option<&EnuFrame>, params: &EifParams, scratch_dir: &Path) -> Result<(EifRun, SmoothedRun), SmootherError> {
    run_smoothed_with(inp, origin, params, scratch_dir, rts::READ_BLOCK_RECORDS)
}

pub(crate) fn run_smoothed_with(inp: &Inputs, origin: Option<&EnuFrame>, params: &EifParams, scratch_dir: &Path, block: usize) -> Result<(EifRun, SmoothedRun), SmootherError> {
    let mut spill = Spill::create(scratch_dir)?;
    let causal = run(inp, origin, params, Sensors::ALL, Some(&mut spill))?;
    let mut rev = Vec::with_capacity(causal.traj.samples.len());
    let stats = spill.backward(block, rts::compose, |node, e, ps| {
        if let Some(o) = &node.out {
            rev.push(rts::smoothed_sample(o, e, ps));
        }
    })?;
    drop(spill);
    // In time order, one sample per time as the causal track keeps them (the first).
    let (mut samples, mut twist) = (Vec::with_capacity(rev.len()), Vec::with_capacity(rev.len()));
    for (s, w, vc) in rev.into_iter().rev() {
        if samples.last().is_some_and(|l: &TrajectorySample| l.t_ns >= s.t_ns) {
            continue;
        }
        samples.push(s);
        twist.push((w, vc));
    }
    let traj = Trajectory { frame: "w".into(), child_frame: "sb".into(), samples };
    Ok((causal, SmoothedRun { traj, twist, stats }))
}

fn run(inp: &Inputs, origin: Option<&EnuFrame>, params: &EifParams, use_: Sensors, mut spill: Option<&mut Spill>) -> Result<EifRun, SmootherError> {
    let lat = origin.map(|o| o.lat_deg).unwrap_or(45.0);
    let g = geodesy::normal_gravity(lat);
    let l = lat.to_radians();
    let earth = Vec3::new(0.0, geodesy::EARTH_RATE * l.cos(), geodesy::EARTH_RATE * l.sin());
    let enu = |f: &super::input::FixSample| origin.map(|o| o.to_enu(f.lat, f.lon, f.height)).unwrap_or(Vec3::ZERO);
    let mut stats = EifStats::default();

    // GNSS epochs: a fix and the velocity of the same stamp.
    let vel_at: HashMap<i64, usize> = inp.vels.iter().enumerate().map(|(i, v)| (v.t_ns, i)).collect();
    let mut events: Vec<(i64, Ev)> = Vec::with_capacity(inp.imu.len() + inp.t265.len() + inp.fixes.len());
    events.extend(inp.imu.iter().enumerate().map(|(i, s)| (s.t_ns, Ev::Imu(i))));
    events.extend(inp.fixes.iter().enumerate().map(|(i, s)| (s.t_ns, Ev::Gnss(i))));
    if use_.t265 {
        events.extend(inp.t265.iter().enumerate().map(|(i, s)| (s.t_ns, Ev::T265(i))));
    }
    events.sort_unstable();

    // Initial state at the first IMU sample.
    let first = inp.imu[0];
    let t0 = first.t_ns;
    // The AHRS heading's variance, raised to the least the parameters allow.
    let heading_floor = |mut c: M3| {
        c[2][2] = c[2][2].max(params.ahrs_heading_sigma_min.powi(2));
        c
    };
    let (q0, tilt_sigma, yaw_sigma, mut yaw_unknown) = match inp.imu.iter().take_while(|s| s.t_ns - t0 < 1_000_000_000).find_map(|s| s.orientation) {
        Some((q, c)) => {
            let c = heading_floor(c);
            stats.initial_orientation_source = "IMU orientation (AHRS)".into();
            (q, c[0][0].max(c[1][1]).sqrt().max(1e-3), c[2][2].sqrt().max(1e-3), false)
        }
        None => {
            // Tilt from gravity (the specific force at rest points up); heading unknown until
            // the box moves.
            let a = first.acc;
            let roll = a.y.atan2(a.z);
            let pitch = (-a.x).atan2((a.y * a.y + a.z * a.z).sqrt());
            stats.initial_orientation_source = "accelerometer tilt; heading from the direction of travel".into();
            (Quat::from_euler(roll, pitch, 0.0), 2f64.to_radians(), std::f64::consts::PI, true)
        }
    };
    let first_fix = inp.fixes.iter().find(|f| (f.t_ns - t0).abs() < 1_000_000_000);
    let (p0, p_sigma) = match (origin, first_fix) {
        (Some(_), Some(f)) => (enu(f) - q0.rotate(inp.gnss_lever), f.cov[0][0].max(f.cov[2][2]).sqrt().max(0.01)),
        (Some(_), None) => (Vec3::ZERO, 1000.0),
        // No GNSS at all: `w` is the level frame where the box started.
        (None, _) => (Vec3::ZERO, 1e-3),
    };
    let init = InitState { t_ns: t0, position: p0, velocity: Vec3::ZERO, orientation: q0, position_sigma: p_sigma, velocity_sigma: 0.5, tilt_sigma, yaw_sigma };
    let mut f = Eif::new(params.clone(), init, g, earth);
    if spill.is_some() {
        f.record();
    }
    stats.start_ns = t0;

    let mut out = Vec::new();
    let mut twist = Vec::new();
    // Output on a fixed 50 Hz grid of the IMU's time (the first IMU sample at or after each
    // grid point), so the file's rate is exactly nominal.
    let mut next_out = t0;
    let mut hold = (first.gyro, first.acc);
    let mut last_ahrs = i64::MIN / 4;
    let mut gated_run = 0u32;
    let mut t265_base: Option<T265Sample> = None;
    let mut t265_prev: Option<T265Sample> = None;
    let mut last_body_course: Option<f64> = None;
    let (mt, mq) = (inp.t265_mount.translation, inp.t265_mount.rotation);
    let keyframe_ns = (params.t265_keyframe_s * 1e9) as i64;
    let ahrs_ns = (params.ahrs_interval_s * 1e9) as i64;
    let ahrs_inflation = (params.ahrs_correlation_s / params.ahrs_interval_s).max(1.0);

    // The covariance written is the present one (the pending block applied), and the instant is
    // a node of the smoother's record, whose nominal state the smoother corrects.
    let emit = |f: &mut Eif, out: &mut Vec<TrajectorySample>, twist: &mut Vec<(Vec3, [f64; 9])>| {
        f.flush_block();
        if let Some(t) = f.tape.as_mut() {
            t.emit(OutState { t_ns: f.t_ns, p: f.p, v: f.v, q: f.q, omega: f.omega });
        }
        let mut vc = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                vc[i * 3 + j] = f.cov[super::eif::IV + i][super::eif::IV + j];
            }
        }
        out.push(TrajectorySample { t_ns: f.t_ns, pose: Pose::new(f.p, f.q), velocity: f.q.conj().rotate(f.v), pose_cov: f.pose_cov6() });
        twist.push((f.omega, vc));
    };

    for &(t, ev) in &events {
        if let (Some(sp), Some(tape)) = (spill.as_deref_mut(), f.tape.as_mut()) {
            sp.drain(tape)?;
        }
        if t < t0 {
            continue;
        }
        match ev {
            Ev::Imu(i) => {
                let s = &inp.imu[i];
                f.propagate(t, s.gyro, s.acc);
                hold = (s.gyro, s.acc);
                stats.imu_predictions += 1;
                if let Some((q, c)) = s.orientation {
                    if t - last_ahrs >= ahrs_ns && !yaw_unknown {
                        last_ahrs = t;
                        let m = f.orientation(q, &linalg::scale3(&heading_floor(c), ahrs_inflation));
                        stats.imu_orientation.add(f.update(&[m])[0]);
                    } else {
                        stats.imu_orientation.not_fused += 1;
                    }
                }
                if t >= next_out {
                    emit(&mut f, &mut out, &mut twist);
                    next_out += OUTPUT_PERIOD_NS * ((t - next_out) / OUTPUT_PERIOD_NS + 1);
                }
            }
            Ev::Gnss(i) => {
                let fx = &inp.fixes[i];
                if origin.is_none() {
                    continue;
                }
                f.propagate(t, hold.0, hold.1);
                f.set_gnss_regime(fx.regime, &fx.cov);
                let z = enu(fx);
                let mut blocks = vec![f.gnss_position(z, &fx.cov, inp.gnss_lever)];
                let vel = vel_at.get(&t).map(|&k| &inp.vels[k]);
                if let Some(v) = vel {
                    blocks.push(f.gnss_velocity(v.vel, &v.cov, inp.gnss_lever));
                    if yaw_unknown && (v.vel.x.hypot(v.vel.y)) > 0.5 {
                        // Heading = course over ground minus the direction of travel in the
                        // box (from the T265 when it moves, else straight ahead, x forward).
                        let course = v.vel.y.atan2(v.vel.x);
                        f.reset_yaw(course - last_body_course.unwrap_or(0.0), 10f64.to_radians());
                        yaw_unknown = false;
                        stats.yaw_from_motion_at_s = Some((t - t0) as f64 * 1e-9);
                        continue;
                    }
                }
                let res = f.update(&blocks);
                stats.gnss_position.add(res[0]);
                if let Some(&r) = res.get(1) {
                    stats.gnss_velocity.add(r);
                }
                if matches!(res[0], Update::Gated(_)) {
                    gated_run += 1;
                    if gated_run >= 10 {
                        // Ten fixes in a row disagree: the estimate, not the receiver, has
                        // gone astray. Start the position again from the fix.
                        let p = z - f.q.rotate(inp.gnss_lever);
                        reinit_position(&mut f, p, &fx.cov);
                        stats.gnss_reinitialisations += 1;
                        gated_run = 0;
                    }
                } else {
                    gated_run = 0;
                }
            }
            Ev::T265(i) => {
                let s = inp.t265[i];
                let prev = t265_prev.replace(s);
                let Some(base) = t265_base.filter(|_| prev.is_some_and(|p| s.t_ns - p.t_ns <= T265_MAX_GAP_NS)) else {
                    f.propagate(t, hold.0, hold.1);
                    f.set_anchor();
                    t265_base = Some(s);
                    stats.t265_displacement.not_fused += 1;
                    continue;
                };
                if t - base.t_ns < keyframe_ns {
                    stats.t265_displacement.not_fused += 1;
                    continue;
                }
                f.propagate(t, hold.0, hold.1);
                let rc = base.pose.rotation;
                let dp_t = rc.conj().rotate(s.pose.translation - base.pose.translation);
                let up_t = rc.conj().rotate(Vec3::new(0.0, 0.0, 1.0));
                let d = dp_t.norm();
                let sigma = t265_sigma(params, s.var.max(base.var), d);
                if d > 0.05 {
                    let db = mq.rotate(dp_t);
                    last_body_course = Some(db.y.atan2(db.x));
                }
                if let Some(m) = f.t265_displacement(dp_t, up_t, mt, mq, sigma) {
                    stats.t265_displacement.add(f.update(&[m])[0]);
                }
                f.set_anchor();
                t265_base = Some(s);
            }
        }
    }
    f.flush_block();
    emit(&mut f, &mut out, &mut twist);
    if let (Some(sp), Some(tape)) = (spill, f.tape.take()) {
        sp.push_all(&tape.finish())?;
    }
    stats.final_accel_bias = f.ba.to_array();
    stats.final_gyro_bias_dph = f.bg.scale(3600.0f64.to_degrees()).to_array();
    stats.final_t265_scale = f.t265_scale;
    stats.final_t265_vertical_per_m = f.t265_kz;
    // The last sample may repeat a time already emitted; keep one per time.
    let mut keep = Vec::with_capacity(out.len());
    let mut tw = Vec::with_capacity(out.len());
    for (s, w) in out.into_iter().zip(twist) {
        if keep.last().is_some_and(|l: &TrajectorySample| l.t_ns >= s.t_ns) {
            continue;
        }
        keep.push(s);
        tw.push(w);
    }
    Ok(EifRun { traj: Trajectory { frame: "w".into(), child_frame: "sb".into(), samples: keep }, twist: tw, stats })
}

/// Noise (1-sigma per axis, m) of a T265 displacement of length `d` between two samples the
/// worse of which reported the pose variance `var`. realsense-ros writes
/// `0.01 · 10^(3 - confidence)` m², a confidence code rather than a metric variance, so it
/// only scales the nominal noise: at the high level (or none reported) the noise is nominal,
/// each level below inflates the variance tenfold.
pub fn t265_sigma(params: &EifParams, var: f64, d: f64) -> f64 {
    let conf = (var / params.t265_pose_var_high).max(1.0).sqrt();
    (params.t265_noise_floor.powi(2) + (params.t265_noise_per_m * d).powi(2)).sqrt() * conf
}

fn reinit_position(f: &mut Eif, p: Vec3, cov: &M3) {
    use super::eif::{IP, IV};
    f.flush_block();
    f.p = p;
    for k in 0..6 {
        for j in 0..linalg::N {
            f.cov[IP + k][j] = 0.0;
            f.cov[j][IP + k] = 0.0;
        }
    }
    for k in 0..3 {
        f.cov[IP + k][IP + k] = cov[k][k];
        f.cov[IV + k][IV + k] = 0.25;
    }
    f.note_reset(&[IP, IP + 1, IP + 2, IV, IV + 1, IV + 2]);
    f.clear_anchor();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_t265_noise_is_nominal_at_realsense_ros_high_confidence_and_grows_tenfold_in_variance_per_level() {
        let p = EifParams::default();
        let nominal = (p.t265_noise_floor.powi(2) + (p.t265_noise_per_m * 0.2).powi(2)).sqrt();
        // The levels `drivers/realsense` (and realsense-ros) write for confidence 3, 2, 1, 0.
        let levels = [0.01, 0.1, 1.0, 10.0];
        for (k, var) in levels.into_iter().enumerate() {
            let s = t265_sigma(&p, var, 0.2);
            assert!((s / nominal - 10f64.powf(k as f64 / 2.0)).abs() < 1e-9, "level {var} m²: {s} vs nominal {nominal}");
        }
        // No covariance reported: as high confidence, never below nominal.
        assert_eq!(t265_sigma(&p, 0.0, 0.2), nominal);
        assert_eq!(t265_sigma(&p, 1e-4, 0.2), nominal);
    }
}
