//! The localization report: Table 1 of the paper per source, errors against ground truth when
//! there is one, what was used and what was rejected; as `report.json` (stable keys) and
//! `report.md`, plus PNG plots.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::reader::trajectory::Trajectory;

use super::eif::{EifParams, GnssRegime};
use super::input::StreamCount;
use super::metrics::{FixAgreement, LoopMetrics, Nees, TruthMetrics};
use super::plot::{self, Series};
use super::eif_run::EifStats;
use super::rts::SmootherStats;

/// One source's row. `D`, `D_EN`, `D_U`, `sigma_U` always (metres); `ape_rmse`, `rpe_rmse`
/// (and the rest) with ground truth.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SourceReport {
    #[serde(flatten)]
    pub table1: LoopMetrics,
    pub samples: usize,
    pub available: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ape_rmse: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ape_max: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rpe_rmse: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rpe_max: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<TruthMetrics>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub nees_position: Option<Nees>,
    /// Distance to the GNSS fixes (every session with fixes; the measure on recordings
    /// without ground truth).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fix_agreement: Option<FixAgreement>,
}

impl SourceReport {
    pub fn new(t: &Trajectory, truth: Option<TruthMetrics>) -> SourceReport {
        let Some(table1) = super::metrics::loop_metrics(t) else { return SourceReport::default() };
        SourceReport {
            table1,
            samples: t.samples.len(),
            available: true,
            ape_rmse: truth.as_ref().map(|m| m.ape.rmse),
            ape_max: truth.as_ref().map(|m| m.ape.max),
            rpe_rmse: truth.as_ref().map(|m| m.rpe.rmse),
            rpe_max: truth.as_ref().map(|m| m.rpe.max),
            truth,
            nees_position: None,
            fix_agreement: None,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Origin {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub height_m: f64,
    pub t_ns: i64,
    pub rtk_state: String,
}

/// Which sensors contributed.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Used {
    pub imu: bool,
    pub imu_orientation: bool,
    pub gnss: bool,
    pub gnss_velocity: bool,
    pub rtk_state: bool,
    pub t265: bool,
    pub ground_truth: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub session: String,
    pub duration_s: f64,
    /// Origin of `w` (first good fix); absent without GNSS (then `w` is level at the start).
    pub enu_origin: Option<Origin>,
    pub sources: BTreeMap<String, SourceReport>,
    /// The ground truth's own Table 1 metrics (simulated sessions).
    pub ground_truth: Option<LoopMetrics>,
    pub used: Used,
    pub streams: BTreeMap<String, StreamCount>,
    pub rejected_total: u64,
    pub damaged_files: Vec<String>,
    pub eif: EifStats,
    /// The RTS smoother's forward-pass record (nodes, scratch size, memory bound).
    pub smoother: SmootherStats,
    pub rtk_time_s: BTreeMap<String, f64>,
    pub notes: Vec<String>,
    pub params: EifParams,
    /// `built-in defaults`, or the configuration file `params` came from.
    pub params_source: String,
    pub timing_s: BTreeMap<String, f64>,
}

const ORDER: [(&str, &str); 7] = [("rtk_gps", "RTK-GPS"), ("rtk_fixed", "RTK fixed"), ("t265", "T265"), ("odometry", "Odometry"), ("gnss_imu", "GNSS+IMU"), ("eif", "EIF"), ("smoothed", "Smoothed")];

fn f3(x: Option<f64>) -> String {
    x.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into())
}

impl Report {
    /// The Table 1 rows (and APE/RPE) as plain text.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "| Source    | D [m]  | D_EN [m] | D_U [m] | sigma_U [m] | APE RMSE [m] | APE max [m] | RPE RMSE [m] |");
        let _ = writeln!(s, "|-----------|--------|----------|---------|-------------|--------------|-------------|--------------|");
        for (k, name) in ORDER {
            // A session has one relative-odometry source: T265 or imported odometry.
            let Some(r) = self.sources.get(k) else { continue };
            if !r.available {
                let _ = writeln!(s, "| {name:<9} | (not available) |");
                continue;
            }
            let t = &r.table1;
            let _ = writeln!(
                s,
                "| {name:<9} | {:>6.3} | {:>8.3} | {:>7.3} | {:>11.3} | {:>12} | {:>11} | {:>12} |",
                t.d,
                t.d_en,
                t.d_u,
                t.sigma_u,
                f3(r.ape_rmse),
                f3(r.ape_max),
                f3(r.rpe_rmse)
            );
        }
        if self.ground_truth.is_none() && self.sources.values().any(|r| r.fix_agreement.is_some()) {
            let _ = writeln!(s, "\nDistance to the GNSS fixes (no ground truth: how far each track strays from the fixes it was given; horizontal unless 3-D):\n");
            let _ = writeln!(s, "| Source    | fixes covered | median [m] | p95 [m] | max [m] | 3-D median [m] | 3-D max [m] |");
            let _ = writeln!(s, "|-----------|---------------|------------|---------|---------|----------------|-------------|");
            for (k, name) in ORDER {
                let Some(a) = self.sources.get(k).and_then(|r| r.fix_agreement.as_ref()) else { continue };
                let _ = writeln!(s, "| {name:<9} | {:>5} / {:<5} | {:>10.2} | {:>7.2} | {:>7.2} | {:>14.2} | {:>11.2} |", a.covered, a.fixes, a.median_m, a.p95_m, a.max_m, a.median_3d_m, a.max_3d_m);
            }
        }
        if let Some(t) = &self.ground_truth {
            let _ = writeln!(s, "| (truth)   | {:>6.3} | {:>8.3} | {:>7.3} | {:>11.3} | {:>12} | {:>11} | {:>12} |", t.d, t.d_en, t.d_u, t.sigma_u, "-", "-", "-");
        }
        s
    }

    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "# Localization report: {}\n", self.session);
        let _ = writeln!(s, "Duration {:.1} s. Frames: `w` ENU, `sb` the sensor box (docs/fusion.md).\n", self.duration_s);
        match &self.enu_origin {
            Some(o) => {
                let _ = writeln!(s, "ENU origin (first good fix, RTK {}): lat {:.9}, lon {:.9}, ellipsoidal height {:.3} m.\n", o.rtk_state, o.lat_deg, o.lon_deg, o.height_m);
            }
            None => s.push_str("No GNSS: `w` is the level frame where the box started (no geodetic outputs).\n\n"),
        }
        s.push_str("## Table 1 metrics\n\nD, D_EN, D_U: distance between the first and last position of the closed loop (3-D, east-north, up); sigma_U: standard deviation of the altitude along the path. With ground truth: APE (absolute position error, no alignment) and RPE (error of the displacement over 1 s). RTK fixed: the RTK-GPS track at its carrier-fixed epochs only; GNSS+IMU: the EIF with the T265 updates off; Smoothed: the fixed-interval (RTS) smoother over the EIF, every measurement of the session behind each pose.\n\n");
        s.push_str(&self.table());
        for (k, name) in [("eif", "EIF"), ("smoothed", "Smoothed"), ("gnss_imu", "GNSS+IMU")] {
            let Some(n) = self.sources.get(k).and_then(|r| r.nees_position.as_ref()) else { continue };
            let _ = writeln!(
                s,
                "\n{name} position NEES (after 10 s): mean {:.2} (3 expected), {:.1} % of {} samples inside the 95 % chi-square(3) interval [{:.3}, {:.3}].",
                n.mean,
                100.0 * n.fraction_within_95,
                n.samples,
                n.lower_95,
                n.upper_95
            );
        }
        let _ = writeln!(s, "\nFilter parameters: {} (report.json `params`).", self.params_source);
        let by: Vec<String> = ORDER
            .iter()
            .filter_map(|(k, name)| {
                let t = self.sources.get(*k)?.truth.as_ref()?;
                let parts: Vec<String> = t.ape_rmse_by_rtk_state.iter().map(|(st, v)| format!("{st} {v:.3} m")).collect();
                Some(format!("- {name}: {}", parts.join(", ")))
            })
            .collect();
        if !by.is_empty() {
            let _ = writeln!(s, "\nAPE RMSE by RTK state of the time:\n\n{}", by.join("\n"));
        }
        s.push_str("\n## What was used\n\n");
        let u = &self.used;
        let yn = |b: bool| if b { "yes" } else { "no" };
        let _ = writeln!(
            s,
            "- IMU rates and accelerations (prediction): {}\n- IMU orientation (AHRS): {}\n- GNSS position: {}, velocity: {}, RTK state: {}\n- T265 displacement: {}\n- Ground truth: {}",
            yn(u.imu),
            yn(u.imu_orientation),
            yn(u.gnss),
            yn(u.gnss_velocity),
            yn(u.rtk_state),
            yn(u.t265),
            yn(u.ground_truth)
        );
        let e = &self.eif;
        let _ = writeln!(
            s,
            "\nEIF updates (applied / gated / not fused by design): GNSS position {}/{}/{}, GNSS velocity {}/{}/{}, IMU orientation {}/{}/{}, T265 displacement {}/{}/{}; {} IMU predictions; {} GNSS re-initialisations; initial orientation from {}.",
            e.gnss_position.applied, e.gnss_position.gated, e.gnss_position.not_fused,
            e.gnss_velocity.applied, e.gnss_velocity.gated, e.gnss_velocity.not_fused,
            e.imu_orientation.applied, e.imu_orientation.gated, e.imu_orientation.not_fused,
            e.t265_displacement.applied, e.t265_displacement.gated, e.t265_displacement.not_fused,
            e.imu_predictions, e.gnss_reinitialisations, e.initial_orientation_source
        );
        let _ = writeln!(
            s,
            "Estimated at the end: T265 scale {:.4}, T265 vertical drift {:.4} m/m, gyro bias {:.1?} deg/h, accelerometer bias {:.5?} m/s².",
            e.final_t265_scale, e.final_t265_vertical_per_m, e.final_gyro_bias_dph, e.final_accel_bias
        );
        if !self.rtk_time_s.is_empty() {
            let parts: Vec<String> = self.rtk_time_s.iter().map(|(k, v)| format!("{k} {v:.1} s")).collect();
            let _ = writeln!(s, "\nRTK state over time: {}.", parts.join(", "));
        }
        s.push_str("\n## Rejected samples\n\n| stream | topic | read | kept | rejected | out of order (placed by time) | reasons |\n|---|---|---|---|---|---|---|\n");
        for (k, c) in &self.streams {
            let reasons: Vec<String> = c.rejected.iter().map(|(r, n)| format!("{r}: {n}")).collect();
            let _ = writeln!(s, "| {k} | {} | {} | {} | {} | {} | {} |", c.topic, c.read, c.kept, c.rejected_total(), c.out_of_order, reasons.join(", "));
        }
        if !self.damaged_files.is_empty() {
            let _ = writeln!(s, "\nDamaged or truncated files (their complete chunks were read):\n\n- {}", self.damaged_files.join("\n- "));
        }
        if !self.notes.is_empty() {
            let _ = writeln!(s, "\n## Notes\n\n- {}", self.notes.join("\n- "));
        }
        s.push_str("\n## Plots\n\n![east-north](tracks_en.png)\n![altitude](altitude.png)\n![rtk](rtk_state.png)\n");
        s
    }
}

/// The three plots of the report.
#[allow(clippy::too_many_arguments)]
pub fn plots(dir: &Path, rtk: &Trajectory, (t265, relative_label): (&Trajectory, &'static str), eif: &Trajectory, smoothed: &Trajectory, truth: Option<&Trajectory>, regimes: &[(i64, GnssRegime)], t0: i64) -> Result<(), String> {
    let en = |t: &Trajectory| t.samples.iter().map(|s| (s.pose.translation.x, s.pose.translation.y)).collect::<Vec<_>>();
    let tu = |t: &Trajectory| t.samples.iter().map(|s| ((s.t_ns - t0) as f64 * 1e-9, s.pose.translation.z)).collect::<Vec<_>>();
    let mut series = vec![
        Series { name: "RTK-GPS", colour: plot::BLUE, points: en(rtk) },
        Series { name: relative_label, colour: plot::ORANGE, points: en(t265) },
        Series { name: "EIF", colour: plot::RED, points: en(eif) },
        Series { name: "SMOOTHED", colour: plot::PURPLE, points: en(smoothed) },
    ];
    if let Some(g) = truth {
        series.push(Series { name: "TRUTH", colour: plot::GREEN, points: en(g) });
    }
    plot::plot(&dir.join("tracks_en.png"), "EAST-NORTH TRACKS", "EAST (M)", "NORTH (M)", &series, true, &[])?;
    let mut series = vec![
        Series { name: "RTK-GPS", colour: plot::BLUE, points: tu(rtk) },
        Series { name: relative_label, colour: plot::ORANGE, points: tu(t265) },
        Series { name: "EIF", colour: plot::RED, points: tu(eif) },
        Series { name: "SMOOTHED", colour: plot::PURPLE, points: tu(smoothed) },
    ];
    if let Some(g) = truth {
        series.push(Series { name: "TRUTH", colour: plot::GREEN, points: tu(g) });
    }
    plot::plot(&dir.join("altitude.png"), "ALTITUDE (UP IN W)", "TIME (S)", "U (M)", &series, false, &[])?;
    let level = |r: GnssRegime| match r {
        GnssRegime::Fixed => 2.0,
        GnssRegime::Float => 1.0,
        GnssRegime::Standalone => 0.0,
    };
    let mut pts = Vec::new();
    for (k, &(t, r)) in regimes.iter().enumerate() {
        let x = (t - t0) as f64 * 1e-9;
        if k > 0 {
            pts.push((x, level(regimes[k - 1].1)));
        }
        pts.push((x, level(r)));
    }
    let s = [Series { name: "RTK STATE", colour: plot::BLUE, points: pts }];
    plot::plot(&dir.join("rtk_state.png"), "RTK STATE", "TIME (S)", "", &s, false, &[(0.0, "NONE"), (1.0, "FLOAT"), (2.0, "FIXED")])
}
