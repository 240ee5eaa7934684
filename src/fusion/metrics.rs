//! How a trajectory is judged: the paper's Table 1 metrics (start/end discrepancy of a closed
//! loop, altitude spread) and, against ground truth, absolute and relative trajectory error
//! (evo's APE/RPE, translation part, no alignment: every source is already in `w`) and the
//! EIF's normalised estimation error squared (NEES).

// Index loops are the clearest way to write small dense linear algebra.
#![allow(clippy::needless_range_loop)]

use std::collections::BTreeMap;

use serde::Serialize;

use crate::geodesy::EnuFrame;
use crate::geom::{Pose, Vec3};
use crate::reader::trajectory::{Trajectory, TrajectorySample};

use super::eif::GnssRegime;
use super::linalg;

/// Table 1 of the paper for one source.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LoopMetrics {
    #[serde(rename = "D")]
    pub d: f64,
    #[serde(rename = "D_EN")]
    pub d_en: f64,
    #[serde(rename = "D_U")]
    pub d_u: f64,
    #[serde(rename = "sigma_U")]
    pub sigma_u: f64,
}

/// How close a track stays to the GNSS fixes (the measure for a recording without ground
/// truth): the distance of the box's position, interpolated at each fix's stamp, to that fix
/// (moved to `sb` by the lever arm as the fix was fused). Fixes the track does not span, or
/// where it has a gap, are not covered.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct FixAgreement {
    pub fixes: usize,
    pub covered: usize,
    /// Horizontal distance, m.
    pub median_m: f64,
    pub p95_m: f64,
    pub max_m: f64,
    /// 3-D distance, m.
    pub median_3d_m: f64,
    pub max_3d_m: f64,
}

impl FixAgreement {
    pub fn covered_share(&self) -> f64 {
        if self.fixes == 0 { 0.0 } else { self.covered as f64 / self.fixes as f64 }
    }
}

/// Track samples further apart than this around a fix leave it uncovered.
const FIX_AGREEMENT_GAP_NS: i64 = 500_000_000;

/// [`FixAgreement`] of `t` with fixes given as (stamp, position of `sb` in `w`).
pub fn fix_agreement(t: &Trajectory, fixes: &[(i64, Vec3)]) -> Option<FixAgreement> {
    let (mut h, mut d3) = (Vec::with_capacity(fixes.len()), Vec::with_capacity(fixes.len()));
    for &(ts, p) in fixes {
        if let Some(q) = t.interpolate(ts, FIX_AGREEMENT_GAP_NS) {
            let d = q.translation - p;
            h.push(d.x.hypot(d.y));
            d3.push(d.norm());
        }
    }
    if h.is_empty() {
        return None;
    }
    let q = |v: &mut Vec<f64>, p: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * p).round() as usize]
    };
    Some(FixAgreement {
        fixes: fixes.len(),
        covered: h.len(),
        median_m: q(&mut h, 0.5),
        p95_m: q(&mut h, 0.95),
        max_m: q(&mut h, 1.0),
        median_3d_m: q(&mut d3, 0.5),
        max_3d_m: q(&mut d3, 1.0),
    })
}

/// Discrepancy between the first and last positions (a closed loop ends where it started) and
/// the standard deviation of the altitude over the whole path.
pub fn loop_metrics(t: &Trajectory) -> Option<LoopMetrics> {
    let (a, b) = (t.samples.first()?.pose.translation, t.samples.last()?.pose.translation);
    let d = b - a;
    let n = t.samples.len() as f64;
    let mean = t.samples.iter().map(|s| s.pose.translation.z).sum::<f64>() / n;
    let var = t.samples.iter().map(|s| (s.pose.translation.z - mean).powi(2)).sum::<f64>() / n;
    Some(LoopMetrics { d: d.norm(), d_en: d.x.hypot(d.y), d_u: d.z.abs(), sigma_u: var.sqrt() })
}

/// Error statistics (metres).
#[derive(Debug, Clone, Default, Serialize)]
pub struct ErrorStats {
    pub rmse: f64,
    pub max: f64,
    pub mean: f64,
    pub samples: usize,
}

fn stats(e: &[f64]) -> ErrorStats {
    if e.is_empty() {
        return ErrorStats::default();
    }
    let n = e.len() as f64;
    ErrorStats {
        rmse: (e.iter().map(|x| x * x).sum::<f64>() / n).sqrt(),
        max: e.iter().cloned().fold(0.0, f64::max),
        mean: e.iter().sum::<f64>() / n,
        samples: e.len(),
    }
}

/// Ground truth (simulator `w`, origin `sim`) expressed in the fusion's `w` (origin `ours`):
/// through geodetic coordinates, so different origins cost nothing. The axes of two local ENU
/// frames some metres apart differ by about distance / Earth radius (1e-5 rad): orientations
/// are taken as they are.
pub fn truth_in(truth: &Trajectory, sim: &EnuFrame, ours: &EnuFrame) -> Trajectory {
    let samples = truth
        .samples
        .iter()
        .map(|s| {
            let (la, lo, h) = sim.to_geodetic(s.pose.translation);
            TrajectorySample { pose: Pose::new(ours.to_enu(la, lo, h), s.pose.rotation), ..*s }
        })
        .collect();
    Trajectory { frame: truth.frame.clone(), child_frame: truth.child_frame.clone(), samples }
}

/// Ground truth is at 100 Hz: never interpolate across more than a few of its periods.
const TRUTH_MAX_GAP_NS: i64 = 50_000_000;

#[derive(Debug, Clone, Default, Serialize)]
pub struct TruthMetrics {
    pub ape: ErrorStats,
    pub rpe: ErrorStats,
    /// APE RMSE per RTK state of the time (fixed / float / none).
    pub ape_rmse_by_rtk_state: BTreeMap<String, f64>,
    /// Horizontal and vertical APE RMSE.
    pub ape_rmse_en: f64,
    pub ape_rmse_u: f64,
}

/// RPE: the error of the displacement over `RPE_DELTA_NS` (translation, in `w`).
pub const RPE_DELTA_NS: i64 = 1_000_000_000;

pub fn truth_metrics(est: &Trajectory, truth: &Trajectory, regime_at: &dyn Fn(i64) -> Option<GnssRegime>) -> TruthMetrics {
    let mut ape = Vec::new();
    let (mut en2, mut u2) = (0.0, 0.0);
    let mut by: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    let mut pairs: Vec<(i64, Vec3, Vec3)> = Vec::new();
    for s in &est.samples {
        let Some(g) = truth.interpolate(s.t_ns, TRUTH_MAX_GAP_NS) else { continue };
        let e = s.pose.translation - g.translation;
        ape.push(e.norm());
        en2 += e.x * e.x + e.y * e.y;
        u2 += e.z * e.z;
        if let Some(r) = regime_at(s.t_ns) {
            let b = by.entry(r.as_str().into()).or_default();
            b.0 += e.dot(e);
            b.1 += 1;
        }
        pairs.push((s.t_ns, s.pose.translation, g.translation));
    }
    let mut rpe = Vec::new();
    let mut j = 0;
    for i in 0..pairs.len() {
        let target = pairs[i].0 + RPE_DELTA_NS;
        while j < pairs.len() && pairs[j].0 < target {
            j += 1;
        }
        if j >= pairs.len() {
            break;
        }
        if pairs[j].0 - target > RPE_DELTA_NS / 10 {
            continue;
        }
        let d_est = pairs[j].1 - pairs[i].1;
        let d_ref = pairs[j].2 - pairs[i].2;
        rpe.push((d_est - d_ref).norm());
    }
    let n = ape.len().max(1) as f64;
    TruthMetrics {
        ape: stats(&ape),
        rpe: stats(&rpe),
        ape_rmse_by_rtk_state: by.into_iter().map(|(k, (s, n))| (k, (s / n as f64).sqrt())).collect(),
        ape_rmse_en: (en2 / n).sqrt(),
        ape_rmse_u: (u2 / n).sqrt(),
    }
}

/// Position NEES `eᵀ P⁻¹ e` of the EIF against ground truth, after `skip_ns` of start-up.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Nees {
    pub samples: usize,
    pub mean: f64,
    /// Share of samples inside the two-sided 95 % chi-square(3) interval [0.216, 9.348].
    pub fraction_within_95: f64,
    pub lower_95: f64,
    pub upper_95: f64,
}

pub const CHI2_3_LOW_95: f64 = 0.2158;
pub const CHI2_3_HIGH_95: f64 = 9.348;

pub fn position_nees(est: &Trajectory, truth: &Trajectory, skip_ns: i64) -> (Nees, Vec<(i64, f64)>) {
    let t0 = est.samples.first().map(|s| s.t_ns).unwrap_or(0);
    let mut series = Vec::new();
    for s in est.samples.iter().filter(|s| s.t_ns - t0 >= skip_ns) {
        let Some(g) = truth.interpolate(s.t_ns, TRUTH_MAX_GAP_NS) else { continue };
        let c = &s.pose_cov;
        let p = [[c[0], c[1], c[2]], [c[6], c[7], c[8]], [c[12], c[13], c[14]]];
        let Some(pi) = linalg::inv3(&p) else { continue };
        let e = s.pose.translation - g.translation;
        series.push((s.t_ns, e.dot(linalg::mv3(&pi, e))));
    }
    let n = series.len();
    let within = series.iter().filter(|(_, x)| (CHI2_3_LOW_95..=CHI2_3_HIGH_95).contains(x)).count();
    let nees = Nees {
        samples: n,
        mean: series.iter().map(|x| x.1).sum::<f64>() / n.max(1) as f64,
        fraction_within_95: within as f64 / n.max(1) as f64,
        lower_95: CHI2_3_LOW_95,
        upper_95: CHI2_3_HIGH_95,
    };
    (nees, series)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Quat;

    fn traj(points: &[(i64, f64, f64, f64)]) -> Trajectory {
        let samples = points
            .iter()
            .map(|&(t, x, y, z)| TrajectorySample { t_ns: t, pose: Pose::new(Vec3::new(x, y, z), Quat::IDENTITY), velocity: Vec3::ZERO, pose_cov: [0.0; 36] })
            .collect();
        Trajectory::from_samples("w", "sb", samples)
    }

    #[test]
    fn table_1_metrics_of_a_loop_that_misses_its_start() {
        let t = traj(&[(0, 0.0, 0.0, 1.0), (1, 10.0, 0.0, 3.0), (2, 3.0, 4.0, 1.0), (3, 3.0, 4.0, 3.0)]);
        let m = loop_metrics(&t).unwrap();
        assert!((m.d_en - 5.0).abs() < 1e-12);
        assert!((m.d_u - 2.0).abs() < 1e-12);
        assert!((m.d - 29f64.sqrt()).abs() < 1e-12);
        assert!((m.sigma_u - 1.0).abs() < 1e-12);
    }

    #[test]
    fn ape_of_a_constant_offset_and_rpe_of_a_drift() {
        let s = 1_000_000_000;
        let truth = traj(&(0..=100).map(|k| (k * s / 10, k as f64 * 0.1, 0.0, 0.0)).collect::<Vec<_>>());
        let offset = traj(&(0..=100).map(|k| (k * s / 10, k as f64 * 0.1 + 0.3, 0.4, 0.0)).collect::<Vec<_>>());
        let m = truth_metrics(&offset, &truth, &|_| Some(GnssRegime::Fixed));
        assert!((m.ape.rmse - 0.5).abs() < 1e-9 && (m.ape.max - 0.5).abs() < 1e-9);
        assert!(m.rpe.rmse < 1e-9, "a constant offset has no relative error");
        assert!((m.ape_rmse_by_rtk_state["fixed"] - 0.5).abs() < 1e-9);
        // 1 % scale error: the displacement over 1 s (1 m) is off by 1 cm.
        let scaled = traj(&(0..=100).map(|k| (k * s / 10, k as f64 * 0.101, 0.0, 0.0)).collect::<Vec<_>>());
        let m = truth_metrics(&scaled, &truth, &|_| None);
        assert!((m.rpe.rmse - 0.01).abs() < 1e-9, "{}", m.rpe.rmse);
    }

    #[test]
    fn nees_of_errors_drawn_from_the_claimed_covariance_is_about_three() {
        let mut rng = crate::rng::Rng::new(4);
        let s = 10_000_000;
        let truth = traj(&(0..=2000).map(|k| (k * s, 0.0, 0.0, 0.0)).collect::<Vec<_>>());
        let mut est = traj(&(0..=2000).map(|k| (k * s, rng.normal(0.1), rng.normal(0.1), rng.normal(0.1))).collect::<Vec<_>>());
        for x in est.samples.iter_mut() {
            x.pose_cov[0] = 0.01;
            x.pose_cov[7] = 0.01;
            x.pose_cov[14] = 0.01;
        }
        let (n, _) = position_nees(&est, &truth, 0);
        assert!((n.mean - 3.0).abs() < 0.3, "{}", n.mean);
        assert!((n.fraction_within_95 - 0.95).abs() < 0.03, "{}", n.fraction_within_95);
    }
}
