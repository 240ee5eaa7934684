//! End-to-end: the real `sensorbox` binary records a simulated session, resynchronises it
//! (`sync --json`) and exports every format (`export`); an independent reader (Python
//! `plyfile`) opens the point clouds; bad input gets clear errors.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

mod common;
use common::{bin, run_ok, session_path};

fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().expect("run sensorbox");
    assert!(!out.status.success(), "{cmd:?} should fail");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn simulate(root: &Path) -> PathBuf {
    let out = run_ok(bin().args(["sim", "--duration", "3", "--seed", "2", "--profile", "small", "--out"]).arg(root));
    session_path(&out)
}

fn python_with_plyfile() -> Option<PathBuf> {
    common::python_with("plyfile")
}

fn files_in(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    v.sort();
    v
}

#[test]
fn sync_and_export_a_simulated_session_end_to_end() {
    let tmp = tempfile::tempdir().unwrap();
    let session = simulate(tmp.path());

    // sync: summary in JSON, sync.csv beside it, one row per reference frame.
    let out = run_ok(bin().arg("sync").arg(&session).arg("--json"));
    let summary: Value = serde_json::from_slice(&out.stdout).expect("sync --json is JSON");
    assert_eq!(summary["reference"], "cam_front/color");
    let sets = summary["sets"].as_u64().unwrap() as usize;
    assert!((40..=46).contains(&sets), "{sets} sets in 3 s at 15 fps");
    for s in summary["streams"].as_array().unwrap() {
        let (matched, missed) = (s["matched"].as_u64().unwrap(), s["missed"].as_u64().unwrap());
        assert_eq!(matched + missed, sets as u64, "{}", s["stream"]);
        assert!(s["max_abs_delta_ms"].as_f64().unwrap() <= s["tolerance_ms"].as_f64().unwrap());
        assert!(s["clock"]["method"].is_string() && s["clock"]["drift_ppm"].is_number());
    }
    let csv = std::fs::read_to_string(session.join("sync/sync.csv")).unwrap();
    assert_eq!(csv.lines().count(), sets + 1);
    assert!(csv.lines().next().unwrap().starts_with("set,ref_t_ns,cam_front_color_seq,"));
    let text = run_ok(bin().arg("sync").arg(&session).args(["--reference", "cam_left/depth", "--increment", "3"]));
    assert!(String::from_utf8_lossy(&text.stdout).starts_with("reference cam_left/depth"));

    // export every format, clouds in sb.
    let dir = tmp.path().join("export");
    let out = run_ok(
        bin().arg("export").arg(&session).arg("--out").arg(&dir)
            .args(["--formats", "color,depth,depth-preview,ir,raw,aligned,pose,ply,calib", "--frame", "sb", "--json", "--increment", "5"]),
    );
    let report: Value = serde_json::from_slice(&out.stdout).expect("export --json is JSON");
    assert_eq!(report["ply_frame"], "sb");
    for kind in ["color", "depth", "depth-preview", "ir", "raw", "raw-sidecar", "aligned", "pose", "ply", "calib"] {
        assert!(report["files"][kind].as_u64().unwrap_or(0) > 0, "no {kind} files: {report}");
    }
    for sub in ["color", "depth", "depth_preview", "infra1", "infra2", "raw", "depth_aligned_to_color", "color_aligned_to_depth", "ply"] {
        assert!(!files_in(&dir.join("cam_front").join(sub)).is_empty(), "cam_front/{sub} empty");
    }
    let tum = std::fs::read_to_string(dir.join("poses/t265.tum")).unwrap();
    let line = tum.lines().find(|l| !l.starts_with('#')).unwrap();
    assert_eq!(line.split(' ').count(), 8, "TUM: t tx ty tz qx qy qz qw");
    let tab = std::fs::read_to_string(dir.join("poses/t265_Pose.txt")).unwrap();
    assert!(tab.starts_with("FrameID\tTimeStamp [ms]\tTx\tTy\tTz\tRw\tRx\tRy\tRz\n"));
    let calib = std::fs::read_to_string(dir.join("calib/cam_front.yaml")).unwrap();
    assert!(calib.contains("depth_scale_m: 0.001") && calib.contains("depth_to_color:"));
    let info = std::fs::read_to_string(dir.join("calib/cam_front_color_camera_info.yaml")).unwrap();
    assert!(info.contains("distortion_model: plumb_bob") && info.contains("projection_matrix:"));
    assert!(dir.join("export.json").is_file() && dir.join("sync/sync.csv").is_file());

    // The PLY clouds open in an independent reader, with as many points as the depth PNG of
    // the same set has pixels with depth, in the box frame (metres, within the cameras' range).
    let plys = files_in(&dir.join("cam_front/ply"));
    let depth_pngs = files_in(&dir.join("cam_front/depth"));
    assert_eq!(plys.len(), depth_pngs.len());
    let mut valid = Vec::new();
    for p in &depth_pngs {
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(p).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        valid.push(buf[..info.buffer_size()].chunks(2).filter(|c| c != &[0, 0]).count());
    }
    if let Some(py) = python_with_plyfile() {
        let script = r#"
import sys, json
from plyfile import PlyData
out = []
for path in sys.argv[1:]:
    ply = PlyData.read(path)
    v = ply['vertex']
    x, y, z = v['x'], v['y'], v['z']
    r = (x * x + y * y + z * z) ** 0.5
    out.append({"n": int(v.count), "fmt": ply.text, "le": ply.byte_order, "props": [p.name for p in v.properties],
                "rmax": float(r.max()), "zmin": float(z.min()), "zmax": float(z.max()), "red": int(v['red'].max())})
print(json.dumps(out))
"#;
        let out = run_ok(Command::new(py).arg("-c").arg(script).args(&plys));
        let clouds: Vec<Value> = serde_json::from_slice(&out.stdout).unwrap();
        for (c, n) in clouds.iter().zip(&valid) {
            assert_eq!(c["n"].as_u64().unwrap() as usize, *n, "PLY points = depth pixels");
            assert_eq!(c["props"], serde_json::json!(["x", "y", "z", "red", "green", "blue"]));
            assert_eq!((c["fmt"].as_bool(), c["le"].as_str()), (Some(false), Some("<")));
            assert!(c["rmax"].as_f64().unwrap() < 20.0, "points within the D435's range of sb: {c}");
            // sb is 1 m above the ground: nothing far below it.
            assert!(c["zmin"].as_f64().unwrap() > -3.0, "{c}");
            assert!(c["red"].as_u64().unwrap() > 0, "coloured from the colour image");
        }
    }

    // Bad input: clear errors naming what is wrong.
    let e = run_err(bin().arg("sync").arg(&session).args(["--reference", "cam_back/color"]));
    assert!(e.contains("unknown stream \"cam_back/color\"") && e.contains("cam_front/color"), "{e}");
    let e = run_err(bin().arg("export").arg(&session).arg("--out").arg(tmp.path().join("x")).args(["--formats", "color,tiff"]));
    assert!(e.contains("unknown export format \"tiff\"") && e.contains("depth-preview"), "{e}");
    let e = run_err(bin().arg("export").arg(&session).arg("--out").arg(tmp.path().join("x")).args(["--png", "zip"]));
    assert!(e.contains("unknown PNG compression \"zip\"") && e.contains("fast, small"), "{e}");
    let e = run_err(bin().arg("sync").arg(tmp.path()));
    assert!(e.contains("is not a session"), "{e}");
    let e = run_err(bin().arg("sync").arg(&session).args(["--increment", "0"]));
    assert!(e.contains("increment"), "{e}");

    // A partial session: the front camera's file empty, the right one garbage. Sync on the
    // front camera fails and says why; on the left camera the export writes what exists and
    // names what is missing.
    let partial = tmp.path().join("partial");
    std::fs::create_dir(&partial).unwrap();
    for f in files_in(&session).into_iter().filter(|p| p.is_file()) {
        std::fs::copy(&f, partial.join(f.file_name().unwrap())).unwrap();
    }
    std::fs::write(partial.join("cam_front.mcap"), b"").unwrap();
    std::fs::write(partial.join("cam_right.mcap"), b"this is not an MCAP file at all").unwrap();
    let e = run_err(bin().arg("sync").arg(&partial));
    assert!(e.contains("reference stream /cam_front/color/image_raw has no frames") && e.contains("empty file"), "{e}");
    let out = run_ok(bin().arg("export").arg(&partial).arg("--out").arg(tmp.path().join("partial-export")).args(["--reference", "cam_left/color"]));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("missing: cam_front/color") && text.contains("missing: cam_right/depth"), "{text}");
    assert!(text.contains("cam_right.mcap: not read (not an MCAP file"), "{text}");
    assert!(!files_in(&tmp.path().join("partial-export/cam_left/color")).is_empty());
}
