//! Pose fusion on simulated sessions: the issue's accuracy goals on whole vineyard loops with RTK
//! outages (seeds chosen here, never used to tune the filter), each sensor missing in turn, bad
//! input (NaN / absurd samples, a truncated file), and `sensorbox fuse` end to end with the
//! report's stable keys and `eif.mcap` checked by independent ROS 2 readers.
//!
//! The sessions use `tests/fixtures/sim-no-cameras.toml` (config/sim.toml without the D435s) so
//! a whole ~5.5 min loop simulates in seconds.

use std::path::{Path, PathBuf};
use std::process::Command;

use sensorbox::config::BoxConfig;
use sensorbox::fusion::{self, EifParams, Inputs};
use sensorbox::geom::Vec3;
use sensorbox::reader::session::SessionReader;
use sensorbox::sample::{Imu, Payload};
use sensorbox::session::ros2::{decode, encode, Qos};
use sensorbox::session::writer::{DeviceWriter, StreamDef, WriterOptions};
use sensorbox::sim::run::{run, SimOptions};

mod common;
use common::{bin, python_readers_available};

fn fixture() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sim-no-cameras.toml")).unwrap()
}

/// Config text without the `[[device]]` block named `name`.
fn without_device(text: &str, name: &str) -> String {
    let mut parts = text.split("[[device]]");
    let mut out = parts.next().unwrap().to_string();
    for p in parts {
        if !p.contains(&format!("name = \"{name}\"")) {
            out.push_str("[[device]]");
            out.push_str(p);
        }
    }
    out
}

fn simulate(root: &Path, text: &str, seed: u64, duration: Option<f64>) -> PathBuf {
    let mut config = BoxConfig::parse(text, Path::new("tests/fixtures/sim-no-cameras.toml")).unwrap();
    config.sim.seed = seed;
    let out = run(&SimOptions { out_root: root.into(), name: format!("fusion{seed}"), duration, config }).unwrap();
    out.session_dir
}

fn ape(c: &fusion::Computed, source: &str) -> f64 {
    c.sources[source].ape_rmse.unwrap()
}

#[test]
fn accuracy_goals_on_whole_loops_with_rtk_outages_and_each_sensor_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let text = fixture();
    let params = EifParams::default();
    for (k, seed) in [21u64, 22, 23].into_iter().enumerate() {
        let dir = simulate(tmp.path(), &text, seed, None);
        let inp = Inputs::load(&dir).unwrap();
        let c = fusion::compute(&inp, &params).unwrap();
        let (eif, rtk, t265) = (&c.sources["eif"], &c.sources["rtk_gps"], &c.sources["t265"]);
        let eif_truth = eif.truth.as_ref().unwrap();
        let nees = eif.nees_position.as_ref().unwrap();
        eprintln!(
            "seed {seed}: APE RMSE eif {:.3} rtk {:.3} t265 {:.3} m; sigma_U eif {:.3} rtk {:.3} t265 {:.3} m; EIF APE max {:.3} m, in outages {:.3} m; NEES mean {:.2}, {:.1} % inside 95 %",
            ape(&c, "eif"), ape(&c, "rtk_gps"), ape(&c, "t265"),
            eif.table1.sigma_u, rtk.table1.sigma_u, t265.table1.sigma_u,
            eif.ape_max.unwrap(), eif_truth.ape_rmse_by_rtk_state["none"], nees.mean, 100.0 * nees.fraction_within_95
        );
        assert!(ape(&c, "eif") < ape(&c, "rtk_gps"), "seed {seed}: EIF APE not below RTK-GPS alone");
        assert!(ape(&c, "eif") < ape(&c, "t265"), "seed {seed}: EIF APE not below T265 alone");
        assert!(eif.table1.sigma_u <= 0.5 * rtk.table1.sigma_u, "seed {seed}: EIF sigma_U {} not at most half of RTK-only {}", eif.table1.sigma_u, rtk.table1.sigma_u);
        // Through the 30 s outages of the corrections the EIF stays within a metre of the
        // truth everywhere, while the receiver alone is off by metres.
        assert!(eif.ape_max.unwrap() < 1.0, "seed {seed}: EIF diverged (max APE {})", eif.ape_max.unwrap());
        assert!(rtk.truth.as_ref().unwrap().ape_rmse_by_rtk_state["none"] > 3.0 * eif_truth.ape_rmse_by_rtk_state["none"]);
        assert!(nees.fraction_within_95 > 0.8, "seed {seed}: NEES inside its 95 % bounds only {:.1} % of the time", 100.0 * nees.fraction_within_95);
        assert_eq!(c.eif.stats.gnss_reinitialisations, 0);
        assert!(c.eif.stats.t265_displacement.applied > 1000 && c.eif.stats.imu_orientation.applied > 200);

        // The RTS smoother over the same filter: every pose sees the whole session, so the
        // outages are bridged from both ends.
        let sm = &c.sources["smoothed"];
        let sm_truth = sm.truth.as_ref().unwrap();
        let sm_nees = sm.nees_position.as_ref().unwrap();
        let (eif_out, sm_out) = (eif_truth.ape_rmse_by_rtk_state["none"], sm_truth.ape_rmse_by_rtk_state["none"]);
        eprintln!(
            "seed {seed} smoothed: APE RMSE {:.3} m ({:.2} of the EIF's), in outages {sm_out:.3} m ({:.2} of the EIF's {eif_out:.3} m), max {:.3} m; NEES mean {:.2}, {:.1} % inside 95 %; {} nodes, at most {} in memory",
            ape(&c, "smoothed"), ape(&c, "smoothed") / ape(&c, "eif"), sm_out / eif_out, sm.ape_max.unwrap(), sm_nees.mean, 100.0 * sm_nees.fraction_within_95,
            c.smoothed.stats.nodes, c.smoothed.stats.max_nodes_in_memory
        );
        assert_eq!(c.smoothed.traj.samples.len(), c.eif.traj.samples.len(), "same rate as the causal track");
        assert!(c.smoothed.traj.samples.iter().zip(&c.eif.traj.samples).all(|(a, b)| a.t_ns == b.t_ns));
        assert!(ape(&c, "smoothed") <= 0.8 * ape(&c, "eif"), "seed {seed}: smoothed APE {} not at most 0.8x the EIF's {}", ape(&c, "smoothed"), ape(&c, "eif"));
        assert!(sm_out <= 0.7 * eif_out, "seed {seed}: smoothed APE in the outages {sm_out} not at most 0.7x the EIF's {eif_out}");
        assert_eq!(c.smoothed.stats.singular, 0);

        // The baselines. RTK fixed: the RTK-only track where the carrier was fixed, so without
        // the outages' 1 m class fixes: well below the whole track's error, and every epoch of
        // it in the fixed state.
        let (fixed, gi) = (&c.sources["rtk_fixed"], &c.sources["gnss_imu"]);
        let fixed_by = &fixed.truth.as_ref().unwrap().ape_rmse_by_rtk_state;
        eprintln!(
            "seed {seed} baselines: RTK fixed APE {:.3} m over {} of {} fixes (EIF over RTK-fixed time {:.3} m); GNSS+IMU APE {:.3} m, in outages {:.3} m (EIF {:.3} m), NEES mean {:.2}",
            ape(&c, "rtk_fixed"), fixed.samples, rtk.samples, eif_truth.ape_rmse_by_rtk_state["fixed"], ape(&c, "gnss_imu"),
            gi.truth.as_ref().unwrap().ape_rmse_by_rtk_state["none"], eif_truth.ape_rmse_by_rtk_state["none"], gi.nees_position.as_ref().unwrap().mean
        );
        assert!(fixed.available && fixed.samples > rtk.samples / 2 && fixed.samples < rtk.samples);
        assert_eq!(fixed_by.keys().collect::<Vec<_>>(), ["fixed"]);
        assert!(ape(&c, "rtk_fixed") < 0.5 * ape(&c, "rtk_gps"), "seed {seed}: RTK fixed APE {} not well below RTK-only {}", ape(&c, "rtk_fixed"), ape(&c, "rtk_gps"));
        assert!(fixed.rpe_rmse.is_some_and(f64::is_finite));
        // Over the same epochs the EIF is better still: it knows the box's tilt (the RTK-only
        // pose is level, so its 0.36 m lever arm swings with the terrain) and the IMU and T265
        // average the receiver's noise.
        assert!(eif_truth.ape_rmse_by_rtk_state["fixed"] < ape(&c, "rtk_fixed"), "seed {seed}: EIF over RTK-fixed time not below RTK fixed alone");
        // GNSS + IMU: the same filter without the T265. Through the outages nothing but the
        // IMU carries it, so it does no better there than with the T265's displacements too.
        assert!(gi.available && gi.rpe_rmse.is_some_and(f64::is_finite) && gi.nees_position.is_some());
        assert!(
            gi.truth.as_ref().unwrap().ape_rmse_by_rtk_state["none"] >= eif_truth.ape_rmse_by_rtk_state["none"],
            "seed {seed}: GNSS+IMU better than the full EIF through the outages"
        );

        if k > 0 {
            continue;
        }
        // The simulated T265 writes the real driver's covariance convention (realsense-ros's
        // levels), so the filter weighs it as it would a real recording.
        let high = sensorbox_realsense::pose_covariance(sensorbox_realsense::Confidence::High, sensorbox_realsense::Confidence::High).0[0];
        assert!(inp.t265.iter().all(|s| s.var == high), "T265 pose variance not the driver's high-confidence level {high}");
        // Each sensor missing in turn (the same recording without its samples).
        let rtk_ape = ape(&c, "rtk_gps");
        let mut no_t265 = Inputs::load(&dir).unwrap();
        no_t265.t265.clear();
        let c1 = fusion::compute(&no_t265, &params).unwrap();
        assert!(!c1.sources["t265"].available && c1.eif.stats.t265_displacement.applied == 0);
        eprintln!("seed {seed} without T265: EIF APE {:.3} m", ape(&c1, "eif"));
        assert!(ape(&c1, "eif") < rtk_ape, "without the T265 the EIF still beats RTK alone");
        // The gnss_imu baseline is exactly that filter, on the full session.
        assert_eq!(ape(&c1, "eif"), ape(&c, "gnss_imu"));
        assert_eq!(c.gnss_imu.stats.t265_displacement.applied, 0);
        assert_eq!(c.gnss_imu.stats.gnss_position.applied, c1.eif.stats.gnss_position.applied);

        let mut no_orientation = Inputs::load(&dir).unwrap();
        no_orientation.imu.iter_mut().for_each(|s| s.orientation = None);
        let c2 = fusion::compute(&no_orientation, &params).unwrap();
        assert_eq!(c2.eif.stats.imu_orientation.applied, 0);
        assert!(c2.eif.stats.yaw_from_motion_at_s.is_some(), "heading from the direction of travel");
        eprintln!("seed {seed} without IMU orientation: EIF APE {:.3} m (heading from motion at {:.1} s)", ape(&c2, "eif"), c2.eif.stats.yaw_from_motion_at_s.unwrap());
        assert!(ape(&c2, "eif") < rtk_ape);

        // GNSS gone for 40 s in the middle of RTK fixed time (150-190 s after the start).
        let mut gap = Inputs::load(&dir).unwrap();
        let t0 = gap.imu[0].t_ns;
        let (a, b) = (t0 + 150_000_000_000, t0 + 190_000_000_000);
        gap.fixes.retain(|f| f.t_ns < a || f.t_ns > b);
        gap.vels.retain(|v| v.t_ns < a || v.t_ns > b);
        let c3 = fusion::compute(&gap, &params).unwrap();
        let truth = c3.truth.as_ref().unwrap();
        let worst = c3.eif.traj.samples.iter().filter(|s| s.t_ns > a && s.t_ns < b).filter_map(|s| truth.interpolate(s.t_ns, 50_000_000).map(|g| (s.pose.translation - g.translation).norm())).fold(0.0, f64::max);
        eprintln!("seed {seed} with 40 s without GNSS: EIF APE {:.3} m, worst in the gap {worst:.3} m", ape(&c3, "eif"));
        assert!(worst < 1.0, "the EIF bridges 40 s without GNSS on IMU and T265");

        // No GNSS at all: the trajectory still exists, in the level frame of the start.
        let mut no_gnss = Inputs::load(&dir).unwrap();
        no_gnss.fixes.clear();
        no_gnss.vels.clear();
        let c4 = fusion::compute(&no_gnss, &params).unwrap();
        assert!(c4.origin.is_none() && c4.truth.is_none() && !c4.sources["rtk_gps"].available);
        let last = c4.eif.traj.samples.last().unwrap().pose.translation;
        assert!(c4.eif.traj.samples.len() > 10_000 && last.norm().is_finite());
        // The loop closes within what T265 + IMU drift allow (the paper's T265: metres).
        assert!(c4.sources["eif"].table1.d < 10.0, "loop discrepancy without GNSS {}", c4.sources["eif"].table1.d);
    }
}

/// Rewrites the IMU's file with NaN in every 50th `/imu/data` sample and an impossible
/// acceleration in every 500th; returns how many of each.
fn spoil_imu(dir: &Path) -> (u64, u64) {
    let s = SessionReader::open(dir).unwrap();
    let mut msgs = Vec::new();
    s.read_device("imu", &[], |m| -> Result<(), sensorbox::reader::session::ReaderError> {
        msgs.push((m.topic.to_string(), m.sequence, m.log_time, m.data.to_vec()));
        Ok(())
    })
    .unwrap();
    let defs: Vec<StreamDef> = s.manifest.streams.iter().filter(|(_, i)| i.device == "imu").map(|(t, i)| StreamDef::new(t, &i.ros_type, Qos::Reliable)).collect();
    let frames = s.manifest.frames.iter().filter(|f| f.child.starts_with("imu")).cloned().collect();
    std::fs::remove_file(dir.join("imu.mcap")).unwrap();
    let mut w = DeviceWriter::create(dir, "imu", WriterOptions::default(), defs, frames).unwrap();
    let (mut k, mut nan, mut absurd) = (0u64, 0, 0);
    for (topic, seq, log, data) in msgs {
        if topic == "/tf_static" {
            continue;
        }
        let mut data = data;
        if topic == "/imu/data" {
            k += 1;
            if k % 50 == 0 || k % 500 == 7 {
                let d = decode::imu(&data).unwrap();
                let mut acc = d.linear_acceleration;
                if k % 50 == 0 {
                    acc.x = f64::NAN;
                    nan += 1;
                } else {
                    acc = Vec3::new(0.0, 0.0, 1e6);
                    absurd += 1;
                }
                let imu = Imu {
                    orientation: Some(d.orientation),
                    orientation_cov: d.orientation_cov,
                    angular_velocity: d.angular_velocity,
                    angular_velocity_cov: d.angular_velocity_cov,
                    linear_acceleration: acc,
                    linear_acceleration_cov: d.linear_acceleration_cov,
                };
                data = encode::encode_payload(Vec::new(), d.stamp_ns, &d.frame_id, &Payload::Imu(imu));
            }
        }
        w.write_encoded(&topic, seq as u64, log, &data).unwrap();
    }
    w.finish().unwrap();
    (nan, absurd)
}

#[test]
fn bad_samples_are_rejected_and_counted_and_a_truncated_file_is_read_up_to_its_damage() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = simulate(tmp.path(), &fixture(), 31, Some(40.0));
    let (nan, absurd) = spoil_imu(&dir);
    // The T265's file cut at 60 %: as after a power cut.
    let t265 = dir.join("t265.mcap");
    let len = std::fs::metadata(&t265).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&t265).unwrap().set_len(len * 6 / 10).unwrap();

    let inp = Inputs::load(&dir).unwrap();
    let imu = &inp.counts["imu"];
    assert_eq!(imu.rejected.get("not finite").copied(), Some(nan));
    assert_eq!(imu.rejected.get("beyond sensor range").copied(), Some(absurd));
    assert_eq!(imu.kept + nan + absurd, imu.read);
    assert!(inp.losses.iter().any(|(p, _)| p.ends_with("t265.mcap")), "the truncation is reported: {:?}", inp.losses);
    let span = |v: &[i64]| (v.last().unwrap() - v[0]) as f64 * 1e-9;
    let t265_span = span(&inp.t265.iter().map(|s| s.t_ns).collect::<Vec<_>>());
    assert!(t265_span > 15.0 && t265_span < 35.0, "the complete chunks before the cut are read ({t265_span} s)");

    let c = fusion::compute(&inp, &EifParams::default()).unwrap();
    let eif = c.sources["eif"].ape_rmse.unwrap();
    assert!(eif < 0.2, "the rejected samples do not spoil the estimate (APE {eif})");
    assert!(c.eif.traj.samples.iter().all(|s| s.pose.translation.norm().is_finite()));

    // Through the command: the report says what was rejected and which file was damaged.
    let out = bin().args(["fuse", "--json"]).arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["streams"]["imu"]["rejected"]["not finite"], nan);
    assert!(r["rejected_total"].as_u64().unwrap() >= nan + absurd);
    assert!(r["damaged_files"][0].as_str().unwrap().contains("t265.mcap"));
}

#[test]
fn fuse_end_to_end_without_a_t265_and_refuses_a_session_without_an_imu() {
    let tmp = tempfile::tempdir().unwrap();
    let text = without_device(&fixture(), "t265");
    let dir = simulate(tmp.path(), &text, 41, Some(60.0));
    let out_dir = tmp.path().join("report");
    let out = bin().args(["fuse", "--json", "--out"]).arg(&out_dir).arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let on_disk: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(r["sources"], on_disk["sources"]);
    for src in ["rtk_gps", "rtk_fixed", "gnss_imu", "eif", "smoothed"] {
        for key in ["D", "D_EN", "D_U", "sigma_U", "ape_rmse", "rpe_rmse"] {
            assert!(r["sources"][src][key].as_f64().is_some_and(f64::is_finite), "sources.{src}.{key}");
        }
    }
    // Without a T265 the GNSS + IMU baseline is the EIF itself.
    assert_eq!(r["sources"]["gnss_imu"]["ape_rmse"], r["sources"]["eif"]["ape_rmse"]);
    assert!(r["sources"]["rtk_fixed"]["samples"].as_u64().unwrap() <= r["sources"]["rtk_gps"]["samples"].as_u64().unwrap());
    assert_eq!(r["params_source"], "built-in defaults (MTi-300, ZED-F9P, T265)");
    assert_eq!(r["params"]["t265_pose_var_high"], 0.01);
    assert_eq!(r["sources"]["t265"]["available"], false);
    assert_eq!(r["used"]["t265"], false);
    assert_eq!(r["used"]["imu_orientation"], true);
    assert!(r["notes"].as_array().unwrap().iter().any(|n| n.as_str().unwrap().contains("no relative odometry")));
    // The distance to the fixes is there for every session with fixes (the measure when there
    // is no ground truth); on RTK it is centimetres.
    assert!(r["sources"]["eif"]["fix_agreement"]["median_m"].as_f64().unwrap() < 0.1, "{}", r["sources"]["eif"]["fix_agreement"]);
    assert!((r["enu_origin"]["lat_deg"].as_f64().unwrap() - 40.4545).abs() < 0.01);
    // The smoothed source has the same keys as the causal one (NEES too).
    let keys = |v: &serde_json::Value| v.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    assert_eq!(keys(&r["sources"]["smoothed"]), keys(&r["sources"]["eif"]));
    assert!(r["sources"]["smoothed"]["ape_rmse"].as_f64().unwrap() < r["sources"]["eif"]["ape_rmse"].as_f64().unwrap());
    assert!(r["smoother"]["nodes"].as_u64().unwrap() > 3000 && r["smoother"]["singular"] == 0);
    assert!(!std::fs::read_dir(&dir).unwrap().any(|e| e.unwrap().file_name().to_string_lossy().starts_with(".rts-")), "the smoother's scratch file was left in the session");
    for f in ["report.md", "tracks_en.png", "altitude.png", "rtk_state.png", "eif.tum", "eif.csv", "eif.kml", "rtk_gps.kml", "eif.geojson", "rtk_gps.geojson", "smoothed.tum", "smoothed.csv", "smoothed.kml", "smoothed.geojson"] {
        assert!(out_dir.join(f).exists(), "{f}");
    }
    let gj: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("eif.geojson")).unwrap()).unwrap();
    let first = &gj["features"][0]["geometry"]["coordinates"][0];
    assert!((first[0].as_f64().unwrap() - 17.9085).abs() < 0.01 && (first[1].as_f64().unwrap() - 40.4545).abs() < 0.01, "lon, lat order");
    let md = std::fs::read_to_string(out_dir.join("report.md")).unwrap();
    assert!(md.contains("| EIF") && md.contains("| Smoothed") && md.contains("Smoothed position NEES") && md.contains("T265 displacement: no"));

    // The fused trajectory, as the reader stage reads it, and as other ROS 2 tools do.
    let s = SessionReader::open(&dir).unwrap();
    let traj = sensorbox::reader::trajectory::Trajectory::load_odometry(&s, sensorbox::reader::session::FUSED_TRAJECTORY_TOPIC).unwrap();
    assert_eq!((traj.frame.as_str(), traj.child_frame.as_str()), ("w", "sb"));
    assert!(traj.samples.len() > 2500 && traj.samples.iter().all(|x| x.pose_cov[0] > 0.0 && x.pose_cov[14] > 0.0));
    // The smoothed track beside it: same times and frames; its covariance is never above the
    // filter's (Pˢ = P⁺ + C (Pˢ - P⁻) Cᵀ with Pˢ ≤ P⁻), and at the end they agree.
    let sm = sensorbox::reader::trajectory::Trajectory::load_odometry(&s, sensorbox::reader::session::SMOOTHED_TRAJECTORY_TOPIC).unwrap();
    assert_eq!((sm.frame.as_str(), sm.child_frame.as_str()), ("w", "sb"));
    assert_eq!(sm.samples.len(), traj.samples.len());
    for (a, b) in sm.samples.iter().zip(&traj.samples) {
        assert_eq!(a.t_ns, b.t_ns);
        for i in [0, 7, 14, 21, 28, 35] {
            assert!(a.pose_cov[i] > 0.0 && a.pose_cov[i] <= b.pose_cov[i] * (1.0 + 1e-9) + 1e-15, "t {}: smoothed variance {} above the filter's {}", a.t_ns, a.pose_cov[i], b.pose_cov[i]);
        }
    }
    let (ea, eb) = (sm.samples.last().unwrap(), traj.samples.last().unwrap());
    assert!((ea.pose.translation - eb.pose.translation).norm() < 1e-9, "the last smoothed pose is the filter's");
    // The reader stage's poses: smoothed by default; an eif.mcap from before the smoother (only
    // /eif/odom) gives the causal poses instead, and sync lists no smoothed track.
    use sensorbox::reader::poses::{self, PoseSource};
    assert_eq!(poses::load(&s, PoseSource::Smoothed).unwrap().source, PoseSource::Smoothed);
    assert_eq!(poses::load(&s, PoseSource::Eif).unwrap().trajectory.samples.len(), traj.samples.len());
    let names = |s: &SessionReader| sensorbox::reader::sync::load_trajectories(s).unwrap().into_iter().map(|t| t.name).collect::<Vec<_>>();
    assert!(names(&s).contains(&"smoothed".to_string()) && names(&s).contains(&"eif".to_string()));
    let old = tmp.path().join("fused-before-the-smoother");
    std::fs::create_dir_all(&old).unwrap();
    for e in std::fs::read_dir(&dir).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() && e.file_name() != "eif.mcap" {
            std::fs::copy(e.path(), old.join(e.file_name())).unwrap();
        }
    }
    let origin = poses::load(&s, PoseSource::Eif).unwrap().origin;
    let causal_only = [fusion::output::Track { topic: fusion::output::FUSED_TOPIC, traj: &traj, twist: &vec![(Vec3::ZERO, [0.0; 9]); traj.samples.len()] }];
    fusion::output::write_mcap(&old, &causal_only, Some(&origin), &[]).unwrap();
    let so = SessionReader::open(&old).unwrap();
    let fallback = poses::load(&so, PoseSource::Smoothed).unwrap();
    assert_eq!(fallback.source, PoseSource::Eif);
    assert_eq!(fallback.trajectory.samples.len(), traj.samples.len());
    assert!(names(&so).contains(&"eif".to_string()) && !names(&so).contains(&"smoothed".to_string()));
    if python_readers_available() {
        let code = r#"
import sys, math
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from pathlib import Path
f = sys.argv[1]
r = make_reader(open(f, 'rb'), decoder_factories=[DecoderFactory()])
assert r.get_header().profile == 'ros2'
n = 0; origin = None; tf = 0; ns = 0
for schema, ch, m, msg in r.iter_decoded_messages():
    if ch.topic == '/smoothed/odom':
        assert schema.name == 'nav_msgs/msg/Odometry' and msg.header.frame_id == 'w' and msg.child_frame_id == 'sb'
        assert msg.pose.covariance[0] > 0 and msg.pose.covariance[35] > 0
        ns += 1
    if ch.topic == '/eif/odom':
        assert schema.name == 'nav_msgs/msg/Odometry' and msg.header.frame_id == 'w' and msg.child_frame_id == 'sb'
        q = msg.pose.pose.orientation
        assert abs(q.w*q.w + q.x*q.x + q.y*q.y + q.z*q.z - 1) < 1e-9
        assert msg.pose.covariance[0] > 0 and msg.pose.covariance[35] > 0
        n += 1
    elif ch.topic == '/eif/origin':
        origin = (msg.latitude, msg.longitude)
    elif ch.topic == '/tf_static':
        tf += len(msg.transforms)
with AnyReader([Path(f)]) as ar:
    k = sum(1 for c, t, raw in ar.messages() if c.topic == '/eif/odom' and ar.deserialize(raw, c.msgtype).child_frame_id == 'sb')
assert k == n, (k, n)
assert ns == n, (ns, n)
assert origin and abs(origin[0] - 40.4545) < 0.01, origin
assert tf >= 2, tf
print('ok', n)
"#;
        let out = Command::new("python3").args(["-c", code]).arg(dir.join("eif.mcap")).output().unwrap();
        assert!(out.status.success(), "independent readers: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), format!("ok {}", traj.samples.len()));
        // The project's shared checker too, on the fused file alone.
        if let Some(tool) = sensorbox_test_support::shared_tool("check-session") {
            let only = tmp.path().join("only-eif");
            std::fs::create_dir_all(&only).unwrap();
            std::fs::copy(dir.join("eif.mcap"), only.join("eif.mcap")).unwrap();
            let out = Command::new("python3").arg(tool).arg(&only).args(["--expect", "/eif/odom=50", "--expect", "/smoothed/odom=50"]).output().unwrap();
            assert!(out.status.success(), "check-session: {}", String::from_utf8_lossy(&out.stdout));
        }
    }

    // Filter parameters from `--config`: the values used are in the report; a misspelt key is
    // an error naming the file, its line and the key, before anything is written.
    let cfg = tmp.path().join("fusion.toml");
    std::fs::write(&cfg, "[batch]\nstages = ['fuse']\n\n[fusion]\ngnss_tau_float_s = 45.0\nt265_noise_floor = 0.008\n").unwrap();
    let out_cfg = tmp.path().join("report-cfg");
    let out = bin().args(["fuse", "--json", "--out"]).arg(&out_cfg).arg("--config").arg(&cfg).arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(rc["params"]["gnss_tau_float_s"], 45.0);
    assert_eq!(rc["params"]["t265_noise_floor"], 0.008);
    assert_eq!(rc["params"]["gnss_tau_fixed_s"], r["params"]["gnss_tau_fixed_s"], "keys not given keep their defaults");
    assert_eq!(rc["params_source"], format!("{} over the built-in defaults (MTi-300, ZED-F9P, T265)", cfg.display()));
    std::fs::write(&cfg, "[fusion]\ngnss_tau_float_s = 45.0\ngyro_nosie = 1e-4\n").unwrap();
    let out = bin().args(["fuse", "--out"]).arg(tmp.path().join("report-bad")).arg("--config").arg(&cfg).arg(&dir).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("fusion.toml") && err.contains("line 3") && err.contains("gyro_nosie"), "{err}");
    assert!(!tmp.path().join("report-bad").exists(), "a bad configuration writes nothing");

    // No IMU: the prediction has nothing to run on; a clear error, not a panic.
    let text = without_device(&fixture(), "imu");
    let dir = simulate(tmp.path(), &text, 42, Some(5.0));
    let out = bin().arg("fuse").arg(&dir).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no usable IMU samples"), "{err}");
}
