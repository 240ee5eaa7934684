//! Pose fusion (paper section 4): the Extended Information Filter over the IMU, RTK-GPS and
//! T265, the RTK-only and T265-only tracks for comparison, and the localization report of
//! section 6.1 (Table 1). `sensorbox fuse SESSION` runs [`fuse`]. See `docs/fusion.md`.
//!
//! - [`input`]: the session's streams, checked sample by sample (rejections counted).
//! - [`eif`]: the filter (error state, information-form updates).
//! - [`params`]: the filter's noise model, `[fusion]` of `--config FILE` or built-in defaults.
//! - [`eif_run`]: the filter run over the merged streams: the fused trajectory of `sb` in `w`
//!   (and, with the T265 off, the GNSS + IMU baseline).
//! - [`rts`]: the offline fixed-interval (Rauch-Tung-Striebel) smoother over that filter, its
//!   forward pass spilled to a scratch file (`/smoothed/odom`, `sources.smoothed`).
//! - [`tracks`]: the comparison tracks (RTK-GPS alone, its RTK-fixed epochs, T265 alone) and
//!   the origin of `w`.
//! - [`metrics`], [`report`], [`plot`], [`output`]: judging and writing.

pub mod eif;
pub mod eif_run;
pub mod input;
pub mod linalg;
pub mod metrics;
pub mod output;
pub mod params;
pub mod plot;
pub mod report;
pub mod rts;
pub mod tracks;
#[cfg(test)]
mod tests_appendix;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::geom::Pose;
use crate::reader::trajectory::Trajectory;

pub use eif::{EifParams, GnssRegime};
pub use input::{FusionError, Inputs};
use report::{Origin, Report, SourceReport, Used};
use eif_run::{EifRun, SmoothedRun};

/// Folder (inside the session) for the report and the exchange files, unless `--out` is given.
pub const FUSION_DIR: &str = "fusion";

#[derive(Debug, Clone, Default)]
pub struct FuseOptions {
    /// Where report and exchange files go (default `SESSION/fusion`).
    pub out: Option<PathBuf>,
    /// A `[fusion]` file (its text, read once): its keys over the defaults of the session's
    /// sensors ([`params::SensorClass`]). None: those defaults.
    pub config: Option<(PathBuf, String)>,
}

impl FuseOptions {
    /// With the `[fusion]` section of `config`, read and checked now (a wrong key fails before
    /// any session is read).
    pub fn with_config(out: Option<PathBuf>, config: Option<&Path>) -> Result<FuseOptions, crate::config::ConfigError> {
        let Some(path) = config else { return Ok(FuseOptions { out, config: None }) };
        let text = std::fs::read_to_string(path).map_err(|source| crate::config::ConfigError::Read { path: path.into(), source })?;
        EifParams::parse(&text, path)?;
        Ok(FuseOptions { out, config: Some((path.to_path_buf(), text)) })
    }

    /// The parameters for a session whose IMU is of `class`, and where they came from.
    pub fn params_for(&self, class: params::SensorClass) -> (EifParams, String) {
        let base = class.defaults();
        match &self.config {
            None => (base, class.describe().into()),
            Some((path, text)) => {
                let p = EifParams::parse_over(text, path, &base).expect("checked when the options were made");
                (p, format!("{} over the {}", path.display(), class.describe()))
            }
        }
    }

    /// An IMU of unknown make that reports its own noise in its messages: its noise densities
    /// from those reports (unless the config file gives them), said in `source`. The box's
    /// MTi-300 keeps its datasheet figures (its driver writes no measured covariance).
    pub fn adopt_reported_noise(&self, class: params::SensorClass, inp: &Inputs, params: &mut EifParams, source: &mut String) {
        let (params::SensorClass::Unknown, Some(r)) = (class, inp.imu_noise_reported) else { return };
        let given = |key: &str| self.config.as_ref().is_some_and(|(_, text)| params::fusion_keys(text).iter().any(|k| k == key));
        let (g, a) = r.densities();
        let mut took = Vec::new();
        if !given("gyro_noise") {
            params.gyro_noise = g;
            took.push("gyro_noise");
        }
        if !given("accel_noise") {
            params.accel_noise = a;
            took.push("accel_noise");
        }
        if !took.is_empty() {
            source.push_str(&format!(
                "; {} from the IMU's reported covariances (per-sample sigma / sqrt({:.1} Hz), Kalibr's noise model)",
                took.join(" and "),
                r.rate_hz
            ));
        }
    }
}

/// Everything a fusion run produced.
#[derive(Debug)]
pub struct FusionOutcome {
    pub report: Report,
    pub out_dir: PathBuf,
    pub mcap: PathBuf,
    pub eif: EifRun,
    /// The RTS smoother over `eif` (`/smoothed/odom`).
    pub smoothed: SmoothedRun,
    pub rtk: Trajectory,
    pub t265: Trajectory,
    /// Ground truth in the fusion's `w`, when the session has it.
    pub truth: Option<Trajectory>,
}

/// The fusion on already loaded inputs: filter, comparison tracks, metrics (no files).
pub struct Computed {
    pub origin: Option<(crate::geodesy::EnuFrame, i64, GnssRegime)>,
    pub eif: EifRun,
    /// The fixed-interval RTS smoother over `eif` (`sources.smoothed`).
    pub smoothed: SmoothedRun,
    pub rtk: Trajectory,
    /// The RTK-only track at its carrier-fixed epochs only (`sources.rtk_fixed`).
    pub rtk_fixed: Trajectory,
    pub t265: Trajectory,
    /// The same filter with the T265 updates off (`sources.gnss_imu`).
    pub gnss_imu: EifRun,
    pub truth: Option<Trajectory>,
    pub sources: BTreeMap<String, SourceReport>,
    pub regimes: Vec<(i64, GnssRegime)>,
    /// Table 1 metrics of the ground truth itself over the EIF's span (its sigma_U is the
    /// terrain's, the floor any source can reach).
    pub truth_table1: Option<metrics::LoopMetrics>,
}

/// [`compute_in`] with the smoother's scratch file in the system's temporary folder.
pub fn compute(inp: &Inputs, params: &EifParams) -> Result<Computed, FusionError> {
    compute_in(inp, params, &std::env::temp_dir())
}

/// The fusion on loaded inputs; the smoother's scratch file goes into `scratch_dir` (and is
/// removed before this returns).
pub fn compute_in(inp: &Inputs, params: &EifParams, scratch_dir: &Path) -> Result<Computed, FusionError> {
    let origin = tracks::choose_origin(inp);
    let enu = origin.as_ref().map(|o| &o.0);
    let (eif, smoothed) = eif_run::run_eif_smoothed(inp, enu, params, scratch_dir)?;
    let gnss_imu = eif_run::run_eif_with(inp, enu, params, eif_run::Sensors::GNSS_IMU);
    let rtk = enu.map(|o| tracks::rtk_course_heading(inp, o)).unwrap_or_default();
    let start = inp
        .t265
        .first()
        .and_then(|s| eif.traj.interpolate(s.t_ns, 100_000_000))
        .or(eif.traj.samples.first().map(|s| s.pose))
        .unwrap_or(Pose::IDENTITY);
    let t265 = tracks::t265_only(inp, start);
    let truth = match (&inp.truth, &inp.sim_origin, enu) {
        (Some(t), Some(sim), Some(ours)) => Some(metrics::truth_in(t, sim, ours)),
        _ => None,
    };
    let regimes: Vec<(i64, GnssRegime)> = inp.fixes.iter().map(|f| (f.t_ns, f.regime)).collect();
    let regime_at = |t: i64| {
        let i = regimes.partition_point(|x| x.0 <= t);
        (i > 0).then(|| regimes[i - 1].1)
    };
    let rtk_fixed = Trajectory::from_samples(&rtk.frame, &rtk.child_frame, rtk.samples.iter().filter(|s| regime_at(s.t_ns) == Some(GnssRegime::Fixed)).cloned().collect());
    let mut sources = BTreeMap::new();
    // Each fix as `sb`'s position (the lever arm taken off along the fused orientation).
    let fixes_sb: Vec<(i64, crate::geom::Vec3)> = match enu {
        Some(o) => inp
            .fixes
            .iter()
            .map(|f| {
                let q = eif.traj.interpolate(f.t_ns, 1_000_000_000).map(|p| p.rotation).unwrap_or(crate::geom::Quat::IDENTITY);
                (f.t_ns, o.to_enu(f.lat, f.lon, f.height) - q.rotate(inp.gnss_lever))
            })
            .collect(),
        None => Vec::new(),
    };
    for (name, traj) in [("rtk_gps", &rtk), ("rtk_fixed", &rtk_fixed), (inp.relative.key(), &t265), ("gnss_imu", &gnss_imu.traj), ("eif", &eif.traj), ("smoothed", &smoothed.traj)] {
        let tm = truth.as_ref().map(|g| metrics::truth_metrics(traj, g, &regime_at));
        let mut r = SourceReport::new(traj, tm);
        if name != "rtk_gps" && name != "rtk_fixed" {
            r.fix_agreement = metrics::fix_agreement(traj, &fixes_sb);
        }
        sources.insert(name.to_string(), r);
    }
    for (name, traj) in [("eif", &eif.traj), ("gnss_imu", &gnss_imu.traj), ("smoothed", &smoothed.traj)] {
        if let (Some(g), Some(r)) = (&truth, sources.get_mut(name)) {
            r.nees_position = Some(metrics::position_nees(traj, g, 10_000_000_000).0);
        }
    }
    let truth_table1 = truth.as_ref().and_then(|g| {
        let (a, b) = eif.traj.span()?;
        let within: Vec<_> = g.samples.iter().filter(|s| s.t_ns >= a && s.t_ns <= b).cloned().collect();
        metrics::loop_metrics(&Trajectory::from_samples("w", "sb", within))
    });
    Ok(Computed { origin, eif, smoothed, rtk, rtk_fixed, t265, gnss_imu, truth, sources, regimes, truth_table1 })
}

/// Reads a session, fuses it, writes `SESSION/eif.mcap` and the report files.
pub fn fuse(session: &Path, opts: &FuseOptions) -> Result<FusionOutcome, FusionError> {
    let t_read = Instant::now();
    let class = Inputs::sensor_class(session)?;
    let (mut params, mut params_source) = opts.params_for(class);
    let inp = Inputs::load_with(session, &params)?;
    opts.adopt_reported_noise(class, &inp, &mut params, &mut params_source);
    let read_s = t_read.elapsed().as_secs_f64();
    let t_fuse = Instant::now();
    // The scratch file beside the output it serves (removed when the smoother is done).
    let c = compute_in(&inp, &params, session)?;
    let fuse_s = t_fuse.elapsed().as_secs_f64();
    let enu = c.origin.as_ref().map(|o| &o.0);

    let t_write = Instant::now();
    let tracks = [output::Track { topic: output::FUSED_TOPIC, traj: &c.eif.traj, twist: &c.eif.twist }, output::Track { topic: output::SMOOTHED_TOPIC, traj: &c.smoothed.traj, twist: &c.smoothed.twist }];
    let mcap = output::write_mcap(session, &tracks, enu, &inp.frames)?;
    let out_dir = opts.out.clone().unwrap_or_else(|| session.join(FUSION_DIR));
    std::fs::create_dir_all(&out_dir).map_err(|source| FusionError::Io { path: out_dir.clone(), what: "creating the output folder".into(), source })?;
    for (name, traj) in [("eif", &c.eif.traj), ("smoothed", &c.smoothed.traj), ("rtk_gps", &c.rtk), (inp.relative.key(), &c.t265), ("gnss_imu", &c.gnss_imu.traj)] {
        if traj.is_empty() {
            continue;
        }
        output::write_file(&out_dir.join(format!("{name}.tum")), output::tum(traj).as_bytes())?;
        output::write_file(&out_dir.join(format!("{name}.csv")), output::csv(traj, enu).as_bytes())?;
        if let Some(o) = enu {
            // KML colours are aabbggrr.
            let colour = match name {
                "eif" => "ff2828dc",
                "smoothed" => "ff28b428",
                "rtk_gps" => "ffdc5028",
                "gnss_imu" => "ff8c008c",
                _ => "ff0096f0",
            };
            output::write_file(&out_dir.join(format!("{name}.kml")), output::kml(name, colour, traj, o).as_bytes())?;
            output::write_file(&out_dir.join(format!("{name}.geojson")), output::geojson(name, traj, o).as_bytes())?;
        }
    }
    let t0 = c.eif.stats.start_ns;
    report::plots(&out_dir, &c.rtk, (&c.t265, inp.relative.label()), &c.eif.traj, &c.smoothed.traj, c.truth.as_ref(), &c.regimes, t0)
        .map_err(|reason| FusionError::Plot { path: out_dir.clone(), reason })?;
    let write_s = t_write.elapsed().as_secs_f64();

    let report = build_report(session, &inp, &c, (params, params_source), [("read", read_s), ("fuse", fuse_s), ("write", write_s)]);
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    output::write_file(&out_dir.join("report.json"), json.as_bytes())?;
    output::write_file(&out_dir.join("report.md"), report.markdown().as_bytes())?;
    tracing::info!(session = %session.display(), out = %out_dir.display(), read_s, fuse_s, write_s, "fusion done");
    Ok(FusionOutcome { report, out_dir, mcap, eif: c.eif, smoothed: c.smoothed, rtk: c.rtk, t265: c.t265, truth: c.truth })
}

fn build_report(session: &Path, inp: &Inputs, c: &Computed, (params, params_source): (EifParams, String), timing: [(&str, f64); 3]) -> Report {
    let span = c.eif.traj.span().unwrap_or((0, 0));
    let mut notes = Vec::new();
    let used = Used {
        imu: !inp.imu.is_empty(),
        imu_orientation: c.eif.stats.imu_orientation.applied > 0,
        gnss: c.eif.stats.gnss_position.applied > 0,
        gnss_velocity: c.eif.stats.gnss_velocity.applied > 0,
        rtk_state: inp.counts.get("gnss_rtk").is_some_and(|x| x.kept > 0),
        t265: c.eif.stats.t265_displacement.applied > 0,
        ground_truth: c.truth.is_some(),
    };
    if inp.fixes.is_empty() {
        notes.push("no GNSS fixes: no RTK-GPS track, `w` anchored where the box started, no geodetic outputs".into());
    }
    for w in inp.fixes.windows(2) {
        let gap = (w[1].t_ns - w[0].t_ns) as f64 * 1e-9;
        if gap > 2.0 {
            notes.push(format!("no GNSS fix for {gap:.1} s from t = {:.1} s: IMU and {} carried the estimate", (w[0].t_ns - span.0) as f64 * 1e-9, inp.relative.label().to_lowercase()));
        }
    }
    if inp.t265.is_empty() {
        notes.push("no relative odometry (T265 or imported): no odometry-only track and no displacement updates".into());
    }
    if !used.imu_orientation {
        notes.push(format!("no IMU orientation: initial orientation from {}", c.eif.stats.initial_orientation_source));
    }
    if inp.truth.is_some() && c.truth.is_none() {
        notes.push(if inp.sim_origin.is_none() {
            "ground truth present but the manifest has no simulator origin (config.sim_layout): no APE/RPE".into()
        } else {
            "ground truth present but no GNSS origin to express it in: no APE/RPE".into()
        });
    }
    let mut rtk_time_s: BTreeMap<String, f64> = BTreeMap::new();
    for w in c.regimes.windows(2) {
        let dt = ((w[1].0 - w[0].0) as f64 * 1e-9).min(1.0);
        *rtk_time_s.entry(w[0].1.as_str().into()).or_default() += dt;
    }
    Report {
        session: session.display().to_string(),
        duration_s: (span.1 - span.0) as f64 * 1e-9,
        enu_origin: c.origin.as_ref().map(|(o, t, r)| Origin { lat_deg: o.lat_deg, lon_deg: o.lon_deg, height_m: o.height_m, t_ns: *t, rtk_state: r.as_str().into() }),
        sources: c.sources.clone(),
        ground_truth: c.truth_table1.clone(),
        used,
        rejected_total: inp.counts.values().map(|x| x.rejected_total()).sum(),
        streams: inp.counts.clone(),
        damaged_files: inp.losses.iter().map(|(p, why)| format!("{}: {why}", p.display())).collect(),
        eif: c.eif.stats.clone(),
        smoother: c.smoothed.stats.clone(),
        rtk_time_s,
        notes,
        params,
        params_source,
        timing_s: timing.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
    }
}
