//! `sensorbox map` and `sensorbox mesh` end to end on simulated sessions: the binary on a
//! recorded session, its files read back by independent readers (Python plyfile and laspy),
//! the Gazebo model parsed by libsdformat, and the map's distance to the simulator's true
//! surfaces with ground-truth, GNSS-only and fused poses.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use sensorbox::config::{BoxConfig, SimProfile};
use sensorbox::geodesy::EnuFrame;
use sensorbox::geom::Vec3;
use sensorbox::mapping::io::read_ply;
use sensorbox::sim::layout::VineyardLayout;
use sensorbox::rng::Rng;
use sensorbox::sim::run::{run, SimOptions};
use sensorbox::sim::scene::Vineyard;

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_sensorbox");

struct Session {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    seed: u64,
}

/// One short simulated session shared by the tests: the start of the loop (at rest, then
/// along the row). The RTK schedule puts its outages at 30 % and 65 % of any run, so even a
/// short one has them.
fn session() -> &'static Session {
    static S: OnceLock<Session> = OnceLock::new();
    S.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let mut config = BoxConfig::simulated();
        config.sim.profile = SimProfile::Small;
        config.sim.seed = 11;
        let out = run(&SimOptions { out_root: tmp.path().into(), name: "map".into(), duration: Some(14.0), config }).unwrap();
        Session { dir: out.session_dir.clone(), seed: 11, _tmp: tmp }
    })
}

fn sensorbox(args: &[&str]) -> std::process::Output {
    Command::new(BIN).args(args).output().expect("run sensorbox")
}

fn python() -> Option<PathBuf> {
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/test-venv/bin/python3");
    let ok = venv.is_file() && Command::new(&venv).args(["-c", "import plyfile, laspy, numpy"]).status().is_ok_and(|s| s.success());
    if ok {
        Some(venv)
    } else {
        sensorbox_test_support::skip("no target/test-venv with plyfile and laspy (tests/run-all.sh installs it): the independent-reader checks did not run");
        None
    }
}

/// Distances from the map's points to the true surfaces: (mean, 95th percentile, count).
fn quality(map_dir: &Path, seed: u64) -> (f64, f64, usize) {
    // Every 7th point: plenty for the statistics, and the distance queries stay fast.
    quality_every(map_dir, seed, 7)
}

/// [`quality`] on every `step`-th point (points far from every surface, as a GNSS-only map
/// through an outage has, are slow to query).
fn quality_every(map_dir: &Path, seed: u64, step: usize) -> (f64, f64, usize) {
    let root = Rng::new(seed);
    let layout = VineyardLayout::paper_block(&mut root.fork("layout"));
    let scene = Vineyard::new(&layout, &mut root.fork("scene"));
    let sim_w = EnuFrame::new(layout.origin_lat_deg, layout.origin_lon_deg, layout.origin_height_m);
    let cloud = read_ply(&map_dir.join("map.ply")).unwrap();
    let map_w = cloud.origin.expect("map.ply names its ENU origin");
    let same = (map_w.lat_deg - sim_w.lat_deg).abs() < 1e-12 && (map_w.lon_deg - sim_w.lon_deg).abs() < 1e-12 && (map_w.height_m - sim_w.height_m).abs() < 1e-9;
    let mut d: Vec<f64> = cloud
        .positions
        .iter()
        .step_by(step)
        .map(|p| {
            let p = Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let q = if same {
                p
            } else {
                let (la, lo, h) = map_w.to_geodetic(p);
                sim_w.to_enu(la, lo, h)
            };
            scene.distance_to_surface(q)
        })
        .collect();
    d.sort_by(f64::total_cmp);
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    (mean, d[(d.len() as f64 * 0.95) as usize], d.len())
}

fn map(s: &Session, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["map", s.dir.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    sensorbox(&args)
}

fn map_json(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("map.json")).unwrap()).unwrap()
}

#[test]
fn ground_truth_poses_map_the_true_surfaces_and_independent_readers_agree() {
    let s = session();
    let out = tempfile::tempdir().unwrap();
    let o = map(s, out.path(), &["--poses", "ground-truth", "--pcd"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = map_json(out.path());
    for f in ["map.ply", "map.las", "map.pcd", "map_rgb.png", "map_grvi.png", "map_elevation.png", "map_path.csv"] {
        assert!(out.path().join(f).is_file(), "{f} missing");
    }
    let (mean, p95, n) = quality(out.path(), s.seed);
    eprintln!("ground-truth poses: mean {mean:.4} m, p95 {p95:.4} m over {n} points ({} voxels)", report["voxels"]);
    assert!(mean <= 0.02 && p95 <= 0.05, "mean {mean} p95 {p95}");

    let Some(py) = python() else { return };
    let script = r#"
import sys, json, numpy as np, plyfile, laspy
d = sys.argv[1]
ply = plyfile.PlyData.read(d + "/map.ply")["vertex"]
las = laspy.read(d + "/map.las")
xyz = np.stack([ply["x"], ply["y"], ply["z"]], 1)
# One point per voxel: the voxel indices of the PLY points are unique.
v = float(json.load(open(d + "/map.json"))["voxel_m"])
keys = np.floor(xyz.astype(np.float64) / v).astype(np.int64)
wkt = [r for r in las.header.vlrs if r.record_id == 2112 and r.user_id == "LASF_Projection"]
wkt = wkt[0].string if wkt else ""
import re
m = re.search(r'AUTHORITY\["EPSG","(\d+)"\]\]$', wkt.rstrip("\x00"))
print(json.dumps({
  "ply_points": int(len(ply)), "las_points": int(las.header.point_count),
  "unique_voxels": int(len(np.unique(keys, axis=0))),
  "las_version": str(las.header.version), "las_format": int(las.header.point_format.id),
  "epsg": int(m.group(1)) if m else None, "wkt_projcs": wkt.startswith("PROJCS["),
  "red_scaled": bool(np.array_equal(np.asarray(las.red), np.asarray(ply["red"]).astype(np.uint16) * 257)),
  "grvi_same": bool(np.allclose(np.asarray(las["GRVI"]), ply["scalar_GRVI"])),
  "height_same": bool(np.allclose(np.asarray(las["height_above_ground"]), ply["scalar_height"])),
  "las_x_span": float(las.x.max() - las.x.min()), "ply_x_span": float(ply["x"].max() - ply["x"].min()),
  "las_z_mean": float(np.mean(las.z)), "ply_z_mean": float(np.mean(ply["z"])),
}))
"#;
    let o = Command::new(&py).args(["-c", script, out.path().to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    eprintln!("{v}");
    let voxels = report["voxels"].as_u64().unwrap();
    assert_eq!(v["ply_points"].as_u64(), Some(voxels));
    assert_eq!(v["las_points"].as_u64(), Some(voxels));
    assert_eq!(v["unique_voxels"].as_u64(), Some(voxels), "two map points in one voxel");
    assert_eq!((v["las_version"].as_str(), v["las_format"].as_u64()), (Some("1.4"), Some(7)));
    assert_eq!(v["epsg"].as_u64(), Some(32633), "the WKT names UTM 33N");
    assert_eq!(v["wkt_projcs"], true);
    assert!(v["red_scaled"] == true && v["grvi_same"] == true && v["height_same"] == true, "{v}");
    // UTM and ENU differ by a rotation of about 2 degrees and a scale of 0.9996 there.
    let (lx, px) = (v["las_x_span"].as_f64().unwrap(), v["ply_x_span"].as_f64().unwrap());
    assert!((lx - px).abs() < 0.05 * px + 0.5, "{lx} vs {px}");
    // Heights: ellipsoidal in LAS = ENU up + origin height (80 m) to within the curvature.
    let (lz, pz) = (v["las_z_mean"].as_f64().unwrap(), v["ply_z_mean"].as_f64().unwrap());
    assert!((lz - pz - 80.0).abs() < 0.05, "{lz} vs {pz}");
}

/// The issue's goals with fused poses: mean <= 2 cm and p95 <= 5 cm from the true surfaces,
/// on the box's camera resolution (profile `full6`: 848x480, the full profile's optics and depth
/// noise, at 6 fps so that CI can render 30 s of it), seed 23, the start of the loop with the RTK
/// outage at 30 % of the run. The same session mapped with GNSS-only poses through the outage
/// shows what the fusion buys, and with true poses the floor the depth noise sets. (On the small
/// profile, half the focal length and twice the depth noise, the true-pose map alone is at 1.8 /
/// 4.5 cm and fused poses give 2.06 / 5.18 cm: docs/mapping.md.)
// Named to sort first: libtest starts tests in name order, and this one (its own 30 s full6
// session) is the longest of the file; started first, it overlaps the others instead of
// trailing them.
#[test]
fn a_map_with_fused_poses_meets_the_quality_goals() {
    // A session of its own: fuse writes eif.mcap into it.
    let tmp = tempfile::tempdir().unwrap();
    let mut config = BoxConfig::simulated();
    config.sim.profile = SimProfile::Full6;
    config.sim.seed = 23;
    let sim = run(&SimOptions { out_root: tmp.path().into(), name: "fused".into(), duration: Some(30.0), config }).unwrap();
    let session = sim.session_dir.to_str().unwrap();
    let o = sensorbox(&["fuse", session]);
    assert!(o.status.success(), "fuse: {}", String::from_utf8_lossy(&o.stderr));
    let mut figures = Vec::new();
    // "smoothed" is the default: no --poses.
    for poses in ["smoothed", "eif", "ground-truth", "rtk-imu"] {
        let out = tmp.path().join(format!("map-{poses}"));
        let mut args = vec!["map", session, "--out", out.to_str().unwrap()];
        if poses != "smoothed" {
            args.extend(["--poses", poses]);
        }
        let o = sensorbox(&args);
        assert!(o.status.success(), "{poses}: {}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(map_json(&out)["poses"], poses, "the map report names the poses used");
        let (mean, p95, n) = quality_every(&out, 23, if poses == "rtk-imu" { 97 } else { 7 });
        eprintln!("{poses} poses: mean {mean:.4} m, p95 {p95:.4} m over {n} points");
        figures.push((mean, p95));
        std::fs::remove_dir_all(&out).unwrap();
    }
    let [(s_mean, s_p95), (mean, p95), (t_mean, t_p95), (r_mean, r_p95)] = figures[..] else { unreachable!() };
    assert!(s_mean <= 0.02 && s_p95 <= 0.05, "smoothed poses: mean {s_mean} p95 {s_p95} (true poses {t_mean}/{t_p95})");
    assert!(t_mean <= s_mean && t_p95 <= s_p95, "true poses should be the floor: {t_mean}/{t_p95} vs smoothed {s_mean}/{s_p95}");
    assert!(mean <= 0.02 && p95 <= 0.05, "fused poses: mean {mean} p95 {p95} (true poses {t_mean}/{t_p95})");
    assert!(t_mean <= mean && t_p95 <= p95, "true poses should be the floor: {t_mean}/{t_p95} vs {mean}/{p95}");
    assert!(r_p95 > 2.0 * p95 && r_mean > mean, "GNSS-only through the outage {r_mean}/{r_p95} should be far worse than fused {mean}/{p95}");
}

/// The out-of-core path: a memory target that leaves the grid its floor (16 MB) makes it spill
/// runs to disk; the map must be the in-memory map (same voxels; means within the rounding of
/// partial means merged in another order) and leave no run behind.
#[test]
fn a_map_that_spills_to_disk_equals_the_map_held_in_memory() {
    let s = session();
    let (mem, disk) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    for (out, extra) in [(mem.path(), vec![]), (disk.path(), vec!["--max-memory-gb", "1.0"])] {
        let mut args = vec!["--poses", "ground-truth", "--pcd"];
        args.extend(extra);
        let o = map(s, out, &args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let (jm, jd) = (map_json(mem.path()), map_json(disk.path()));
    assert_eq!(jm["spill_runs"].as_u64(), Some(0), "{jm}");
    // Two runs or more: the merge of sorted runs and of a voxel's partial means across them.
    // (Since the map leaves out points the colour camera cannot see, this session spills 2 runs
    // at the grid's 16 MB floor, also with 8 mm voxels; it spilled 3 before.)
    assert!(jd["spill_runs"].as_u64().unwrap() >= 2, "expected several runs: {jd}");
    assert_eq!(jm["voxels"], jd["voxels"]);
    let (a, b) = (read_ply(&mem.path().join("map.ply")).unwrap(), read_ply(&disk.path().join("map.ply")).unwrap());
    assert_eq!(a.positions.len(), b.positions.len());
    let (ca, cb) = (a.rgb.unwrap(), b.rgb.unwrap());
    for i in 0..a.positions.len() {
        for k in 0..3 {
            // 0.01 m voxels: a few 1/65536 offset steps apart at most.
            assert!((a.positions[i][k] - b.positions[i][k]).abs() < 2e-6, "point {i}: {:?} vs {:?}", a.positions[i], b.positions[i]);
            assert!(ca[i][k].abs_diff(cb[i][k]) <= 1, "point {i}: {:?} vs {:?}", ca[i], cb[i]);
        }
    }
    for f in ["map.las", "map.pcd"] {
        assert_eq!(std::fs::metadata(mem.path().join(f)).unwrap().len(), std::fs::metadata(disk.path().join(f)).unwrap().len(), "{f}");
    }
    for d in [mem.path(), disk.path()] {
        assert!(!std::fs::read_dir(d).unwrap().any(|e| e.unwrap().file_name().to_string_lossy().starts_with(".voxel-spill")), "spill runs left in {}", d.display());
    }
}

#[test]
fn bad_input_gives_clear_errors() {
    let s = session();
    let out = tempfile::tempdir().unwrap();
    let stderr = |o: &std::process::Output| String::from_utf8_lossy(&o.stderr).into_owned();
    // No fused trajectory yet (default poses: smoothed, from eif.mcap).
    if !s.dir.join("eif.mcap").exists() {
        let o = map(s, out.path(), &[]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("sensorbox fuse") && stderr(&o).contains("--poses rtk"), "{}", stderr(&o));
    }
    for v in ["--voxel=0", "--voxel=-0.01", "--voxel=nan"] {
        let o = map(s, out.path(), &["--poses", "ground-truth", v]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("must be positive"), "{v}: {}", stderr(&o));
    }
    // A voxel so small the grid's keys cannot reach the scene (the memory never limits it: the
    // grid spills to disk; the disk is checked as frames go by, see the unit tests).
    let o = map(s, out.path(), &["--poses", "ground-truth", "--voxel", "0.000001"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("beyond the grid's extent") && stderr(&o).contains("use a larger --voxel"), "{}", stderr(&o));
    assert!(!std::fs::read_dir(out.path()).unwrap().any(|e| e.unwrap().file_name().to_string_lossy().starts_with(".voxel-spill")), "a failed map left its spill folder");
    // Depth range where nothing is: every frame is empty.
    let o = map(s, out.path(), &["--poses", "ground-truth", "--range", "25..26"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("gave no point in range"), "{}", stderr(&o));
    for r in ["3..1", "x..2", "1-2"] {
        let o = map(s, out.path(), &["--poses", "ground-truth", "--range", r]);
        assert!(!o.status.success() && stderr(&o).contains("--range"), "{r}: {}", stderr(&o));
    }
    let o = map(s, out.path(), &["--poses", "ground-truth", "--cameras", "cam_nowhere"]);
    assert!(!o.status.success() && stderr(&o).contains("cam_nowhere"), "{}", stderr(&o));
    let o = sensorbox(&["mesh", "/nonexistent/map.ply", "--out", out.path().to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("/nonexistent/map.ply"), "{}", stderr(&o));
}

#[test]
fn mesh_and_gazebo_model_from_a_map() {
    let s = session();
    let tmp = tempfile::tempdir().unwrap();
    let m = tmp.path().join("map");
    // A lighter map for meshing: front camera, every 4th frame, 2 cm voxels.
    let o = map(s, &m, &["--poses", "ground-truth", "--cameras", "cam_front", "--every", "4", "--voxel", "0.02"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = tmp.path().join("mesh");
    let o = sensorbox(&["mesh", m.join("map.ply").to_str().unwrap(), "--out", out.to_str().unwrap(), "--gazebo", "vineyard_test"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("mesh.json")).unwrap()).unwrap();
    eprintln!("{report}");
    let tris = report["triangles"].as_u64().unwrap();
    assert!(tris > 1000, "{report}");
    let model = out.join("vineyard_test");
    for f in ["model.config", "model.sdf", "meshes/vineyard_test.obj", "meshes/vineyard_test.mtl", "meshes/vineyard_test.png", "meshes/collision.stl"] {
        assert!(model.join(f).is_file(), "{f} missing");
    }
    // The mesh is on the true surfaces too: its vertices are map points.
    let (mean, _, _) = quality(&m, s.seed);
    assert!(mean < 0.03, "{mean}");
    if let Some(py) = python() {
        let script = "import sys, plyfile\nm = plyfile.PlyData.read(sys.argv[1])\nprint(len(m['vertex']), len(m['face']))";
        let o = Command::new(&py).args(["-c", script, out.join("mesh.ply").to_str().unwrap()]).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let t = String::from_utf8_lossy(&o.stdout);
        let faces: u64 = t.split_whitespace().nth(1).unwrap().parse().unwrap();
        assert_eq!(faces, tris);
    }
    sdformat_check(&model.join("model.sdf"));
}

/// Builds tests/sdformat/check_model.cpp against libsdformat and parses the model with it.
fn sdformat_check(sdf: &Path) {
    let flags = Command::new("pkg-config").args(["--cflags", "--libs", "sdformat12"]).output();
    let Some(flags) = flags.ok().filter(|o| o.status.success()) else {
        sensorbox_test_support::skip("libsdformat (pkg-config sdformat12) is missing: tests/run-all.sh installs libsdformat-dev");
        return;
    };
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/sdformat/check_model.cpp");
    let exe = Path::new(env!("CARGO_TARGET_TMPDIR")).join("check_model");
    let mut cmd = Command::new("g++");
    cmd.arg("-O1").arg("-o").arg(&exe).arg(&src);
    cmd.args(String::from_utf8_lossy(&flags.stdout).split_whitespace());
    let o = cmd.output().expect("g++");
    assert!(o.status.success(), "building the libsdformat checker: {}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(&exe).arg(sdf).output().unwrap();
    assert!(o.status.success(), "libsdformat: {}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    eprintln!("libsdformat: {}", String::from_utf8_lossy(&o.stdout).trim());
}
