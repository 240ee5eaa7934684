//! `sensorbox map` and `sensorbox mesh` end to end on simulated sessions: the binary on a
//! recorded session, its files read back by independent readers (Python plyfile, laspy with
//! lazrs for COPC, and the copc-rs crate's reader),
//! the Gazebo model parsed by libsdformat, and the map's distance to the simulator's true
//! surfaces with ground-truth, GNSS-only and fused poses.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use sensorbox::config::{BoxConfig, SimProfile};
use sensorbox::geodesy::EnuFrame;
use sensorbox::geom::Vec3;
use sensorbox::mapping::io::{read_map, read_ply};
use sensorbox::sim::layout::VineyardLayout;
use sensorbox::rng::Rng;
use sensorbox::sim::run::{run, SimOptions};
use sensorbox::sim::scene::Vineyard;

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_sensorbox");

struct Session {
    dir: PathBuf,
    seed: u64,
}

/// One short simulated session shared by the tests: the start of the loop (at rest, then
/// along the row). The RTK schedule puts its outages at 30 % and 65 % of any run, so even a
/// short one has them.
fn session() -> &'static Session {
    static S: OnceLock<Session> = OnceLock::new();
    S.get_or_init(|| {
        let tmp = common::scratch(env!("CARGO_TARGET_TMPDIR"), "mapping-session");
        let mut config = BoxConfig::simulated();
        config.sim.profile = SimProfile::Small;
        config.sim.seed = 11;
        let out = run(&SimOptions { out_root: tmp, name: "map".into(), duration: Some(14.0), config }).unwrap();
        Session { dir: out.session_dir.clone(), seed: 11 }
    })
}

fn sensorbox(args: &[&str]) -> std::process::Output {
    Command::new(BIN).args(args).output().expect("run sensorbox")
}

fn python() -> Option<PathBuf> {
    common::python_with("plyfile, laspy, numpy")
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
    let cloud = read_map(&map_dir.join("map.copc.laz")).unwrap();
    let map_w = cloud.origin.expect("map.copc.laz names its ENU origin");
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
    let o = map(s, out.path(), &["--poses", "ground-truth", "--las", "--ply", "--pcd"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report = map_json(out.path());
    for f in ["map.copc.laz", "map.ply", "map.las", "map.pcd", "map_rgb.png", "map_grvi.png", "map_elevation.png", "map_path.csv"] {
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

/// The default map file, map.copc.laz, holds what map.las holds (same points, colours, extra
/// fields, CRS) in COPC 1.0: read by the las crate (its LAZ points against map.las, and every
/// point inside the octree node the COPC hierarchy EVLR gives its chunk, by the spec's node
/// bounds) and by laspy with lazrs (the points, and laspy's COPC reader's octree queries);
/// `mesh` names the file when it is cut short or garbage. (copc-rs 0.5's reader would be a
/// third reader, but it does not build against las >= 0.9.9.)
#[test]
fn the_copc_map_holds_the_las_map_and_independent_readers_agree() {
    let s = session();
    let out = tempfile::tempdir().unwrap();
    let o = map(s, out.path(), &["--poses", "ground-truth", "--las", "--ply"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let voxels = map_json(out.path())["voxels"].as_u64().unwrap() as usize;
    let (copc_path, las_path) = (out.path().join("map.copc.laz"), out.path().join("map.las"));
    type Rec = ([i32; 3], [u16; 3]);
    let read = |path: &Path| -> (las::Header, Vec<Rec>) {
        let mut r = las::Reader::from_path(path).unwrap();
        let h = r.header().clone();
        let t = *h.transforms();
        let raw = |t: &las::Transform, v: f64| t.inverse(v).unwrap();
        let pts = r.points().map(|p| p.unwrap()).map(|p| ([raw(&t.x, p.x), raw(&t.y, p.y), raw(&t.z, p.z)], p.color.map(|c| [c.red, c.green, c.blue]).unwrap())).collect();
        (h, pts)
    };
    let (lh, mut las_points) = read(&las_path);
    let (ch, copc_points) = read(&copc_path);
    assert_eq!((ch.number_of_points() as usize, copc_points.len(), las_points.len()), (voxels, voxels, voxels));
    assert_eq!(ch.bounds(), lh.bounds());
    // The octree: every point lies in its node's cube (info VLR centre and half size, halved
    // per level), the chunks follow each other in file order.
    let info = ch.vlrs().iter().find(|v| v.user_id == "copc" && v.record_id == 1).expect("COPC info VLR").data.clone();
    let f = |i: usize| f64::from_le_bytes(info[8 * i..8 * i + 8].try_into().unwrap());
    let (centre, half) = ([f(0), f(1), f(2)], f(3));
    let page = &ch.evlrs().iter().find(|v| v.user_id == "copc" && v.record_id == 1000).expect("hierarchy EVLR").data;
    let i32_at = |b: &[u8], i: usize| i32::from_le_bytes(b[i..i + 4].try_into().unwrap());
    let mut nodes: Vec<(u64, [i32; 4], usize)> = page.chunks_exact(32).map(|e| (u64::from_le_bytes(e[16..24].try_into().unwrap()), [i32_at(e, 0), i32_at(e, 4), i32_at(e, 8), i32_at(e, 12)], i32_at(e, 28) as usize)).collect();
    nodes.sort_by_key(|n| n.0);
    assert_eq!(nodes.iter().map(|n| n.2).sum::<usize>(), voxels);
    let keys: std::collections::HashSet<[i32; 4]> = nodes.iter().map(|n| n.1).collect();
    let t = *ch.transforms();
    let mut at = 0;
    for (_, [level, x, y, z], count) in &nodes {
        if *level > 0 {
            assert!(keys.contains(&[level - 1, x / 2, y / 2, z / 2]), "node {level}-{x}-{y}-{z} has no parent");
        }
        let side = 2.0 * half / (1 << level) as f64;
        let lo = [x, y, z].map(|v| *v as f64 * side);
        for (p, _) in &copc_points[at..at + count] {
            let v = [t.x.direct(p[0]), t.y.direct(p[1]), t.z.direct(p[2])];
            for k in 0..3 {
                let rel = v[k] - (centre[k] - half);
                assert!(rel >= lo[k] - 1e-6 && rel <= lo[k] + side + 1e-6, "point {v:?} outside node {level}-{x}-{y}-{z}");
            }
        }
        at += count;
    }
    let root = nodes.iter().find(|n| n.1 == [0, 0, 0, 0]).expect("a root node").2;
    assert!(root > 100 && root < voxels / 4, "root node: {root} of {voxels} points");
    let mut copc_points = copc_points;
    las_points.sort_unstable();
    copc_points.sort_unstable();
    assert!(las_points == copc_points, "map.copc.laz and map.las hold different points");
    // Read back to ENU as mesh does: the PLY's points to the LAS scale.
    let (enu, ply) = (read_map(&copc_path).unwrap(), read_ply(&out.path().join("map.ply")).unwrap());
    assert_eq!(enu.positions.len(), ply.positions.len());
    for k in 0..3 {
        let stats = |v: &[[f32; 3]]| v.iter().fold((f64::INFINITY, f64::NEG_INFINITY, 0.0), |(a, b, m), p| (a.min(p[k] as f64), b.max(p[k] as f64), m + p[k] as f64 / v.len() as f64));
        let (a, b) = (stats(&enu.positions), stats(&ply.positions));
        assert!((a.0 - b.0).abs() < 2e-3 && (a.1 - b.1).abs() < 2e-3 && (a.2 - b.2).abs() < 1e-3, "axis {k}: {a:?} vs {b:?}");
    }

    if let Some(py) = common::python_with("laspy, lazrs, numpy") {
        let script = r#"
import sys, json, numpy as np, laspy
d = sys.argv[1]
c = laspy.read(d + "/map.copc.laz")
l = laspy.read(d + "/map.las")
wkt = lambda f: [r.string for r in f.header.vlrs if r.user_id == "LASF_Projection" and r.record_id == 2112]
key = lambda f: np.lexsort((np.asarray(f.blue), np.asarray(f.green), np.asarray(f.red), np.asarray(f.Z), np.asarray(f.Y), np.asarray(f.X)))
kc, kl = key(c), key(l)
same = lambda name: bool(np.array_equal(np.asarray(c[name])[kc], np.asarray(l[name])[kl]))
with laspy.CopcReader.open(d + "/map.copc.laz") as r:
    queried = len(r.query())
    lo, hi = c.header.mins, c.header.maxs
    box = laspy.Bounds(mins=np.array([lo[0] + 0.3 * (hi[0] - lo[0]), lo[1] - 1]), maxs=np.array([lo[0] + 0.6 * (hi[0] - lo[0]), hi[1] + 1]))
    in_box = len(r.query(bounds=box))
    # The las file's points in the box, compared as laspy compares (scaled integers).
    X = np.asarray(l.X)
    m0, m1 = [int(np.round((v - l.header.offsets[0]) / l.header.scales[0])) for v in (box.mins[0], box.maxs[0])]
    truly_in_box = int(np.count_nonzero((X >= m0) & (X <= m1)))
print(json.dumps({
  "points": int(c.header.point_count), "las_points": int(l.header.point_count),
  "format": int(c.header.point_format.id), "version": str(c.header.version),
  "first_vlr": [c.header.vlrs[0].user_id, c.header.vlrs[0].record_id],
  "mins_same": bool(np.allclose(c.header.mins, l.header.mins, atol=1e-9)), "maxs_same": bool(np.allclose(c.header.maxs, l.header.maxs, atol=1e-9)),
  "mins_true": bool(np.allclose(c.header.mins, [c.x.min(), c.y.min(), c.z.min()], atol=1e-9)),
  "xyz_rgb_same": all(same(n) for n in ["X", "Y", "Z", "red", "green", "blue"]),
  "extra_same": same("GRVI") and same("height_above_ground"),
  "wkt_same": wkt(c) == wkt(l) and len(wkt(c)) == 1 and wkt(c)[0].startswith("PROJCS["),
  "queried": queried, "in_box": in_box, "truly_in_box": truly_in_box,
}))
"#;
        let o = Command::new(&py).args(["-c", script, out.path().to_str().unwrap()]).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        eprintln!("{v}");
        assert_eq!((v["points"].as_u64(), v["las_points"].as_u64(), v["queried"].as_u64()), (Some(voxels as u64), Some(voxels as u64), Some(voxels as u64)), "{v}");
        assert_eq!((v["format"].as_u64(), v["version"].as_str()), (Some(7), Some("1.4")));
        assert_eq!(v["first_vlr"], serde_json::json!(["copc", 1]), "the COPC info VLR comes first");
        assert!(v["truly_in_box"].as_u64().unwrap() > 1000 && v["in_box"] == v["truly_in_box"], "laspy's box query through the octree: {v}");
        for f in ["mins_same", "maxs_same", "mins_true", "xyz_rgb_same", "extra_same", "wkt_same"] {
            assert_eq!(v[f], true, "{f}: {v}");
        }
    }

    // Cut short and garbage: mesh fails naming the file.
    let bytes = std::fs::read(&copc_path).unwrap();
    let bad = out.path().join("bad.copc.laz");
    for (what, data) in [("truncated", bytes[..bytes.len() / 2].to_vec()), ("header only", bytes[..400].to_vec()), ("garbage", [b"LASF".as_slice(), &[0x5a; 5000]].concat())] {
        std::fs::write(&bad, &data).unwrap();
        let o = sensorbox(&["mesh", bad.to_str().unwrap(), "--out", out.path().join("mesh").to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("bad.copc.laz") && !err.contains("panicked"), "{what}: {err}");
    }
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
        let mut args = vec!["--poses", "ground-truth", "--las", "--ply", "--pcd"];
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
    // The default map file, COPC.
    let o = sensorbox(&["mesh", m.join("map.copc.laz").to_str().unwrap(), "--out", out.to_str().unwrap(), "--gazebo", "vineyard_test"]);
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
