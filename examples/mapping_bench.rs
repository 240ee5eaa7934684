//! Mapping benchmark on the reference notes' synthetic clouds (§3): writes them for the
//! baselines (`DIR/*.pcd` for PCL, `DIR/*.f32` for Open3D, see examples/mapping_bench.py) and
//! times this crate's stages on them.
//!
//! `cargo run --release --example mapping_bench -- DIR [write|run|deproject]` (`deproject`: that
//! stage alone, to alternate with the Open3D script's); single core:
//! `RAYON_NUM_THREADS=1 taskset -c 0 target/release/examples/mapping_bench DIR run`.

use std::io::Write;
use std::time::Instant;

use sensorbox::geom::{Pose, Quat, Vec3};
use sensorbox::camera::{CameraModel, ColorView, RayTable};
use sensorbox::mapping::deproject::{deproject_frame, Affine, DepthFilter};
use sensorbox::mapping::kdtree::KdTree;
use sensorbox::mapping::mesh::{ball_pivoting, mean_spacing, normals, poisson_disk};
use sensorbox::mapping::cloud::MapPoint;
use sensorbox::mapping::io::PcdWriter;
use sensorbox::mapping::voxel::VoxelGrid;
use sensorbox::session::manifest::Intrinsics;

struct Lcg(u64);
impl Lcg {
    fn f(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn n(&mut self) -> f64 {
        // Sum of 4 uniforms: close enough to a normal for noise.
        (self.f() + self.f() + self.f() + self.f() - 2.0) * 1.7
    }
}

/// 120 m x 3 m strip: ground (a third, +-5 mm) and two 0.3 m thick canopy walls 0.5-2 m.
fn sparse(n: usize) -> Vec<[f32; 3]> {
    let mut r = Lcg(1);
    (0..n)
        .map(|i| {
            let x = r.f() * 120.0;
            if i % 3 == 0 {
                [x as f32, (r.f() * 3.0) as f32, (r.n() * 0.005) as f32]
            } else {
                let y = if i % 3 == 1 { 0.0 } else { 2.7 } + r.f() * 0.3;
                [x as f32, y as f32, (0.5 + r.f() * 1.5) as f32]
            }
        })
        .collect()
}

/// Surfaces of a 10 m row segment (ground and two canopy faces, 3 mm noise): many points a voxel.
fn dense(n: usize) -> Vec<[f32; 3]> {
    let mut r = Lcg(2);
    (0..n)
        .map(|i| {
            let x = r.f() * 10.0;
            let e = r.n() * 0.003;
            match i % 3 {
                0 => [x as f32, (r.f() * 2.5) as f32, e as f32],
                1 => [x as f32, e as f32, (0.5 + r.f() * 1.5) as f32],
                _ => [x as f32, (2.5 + e) as f32, (0.5 + r.f() * 1.5) as f32],
            }
        })
        .collect()
}

/// 200 k points on a wavy height field, 1 cm jittered spacing (BPA and Poisson-disk input).
fn height_field() -> (Vec<[f32; 3]>, usize) {
    let mut r = Lcg(3);
    let side = 447;
    let mut v = Vec::new();
    for i in 0..side {
        for j in 0..side {
            let (x, y) = (i as f64 * 0.01 + (r.f() - 0.5) * 0.004, j as f64 * 0.01 + (r.f() - 0.5) * 0.004);
            v.push([x as f32, y as f32, (0.05 * (x * 4.0).sin() * (y * 3.0).cos()) as f32]);
        }
    }
    (v, side)
}

fn colours(n: usize) -> Vec<[u8; 3]> {
    (0..n).map(|i| [(i % 251) as u8, (i % 241) as u8, (i % 239) as u8]).collect()
}

/// The cloud as PCL reads it, through the map's own PCD writer.
fn write_pcd(path: &std::path::Path, pts: &[[f32; 3]], rgb: &[[u8; 3]]) {
    let mut w = PcdWriter::create(path, pts.len() as u64).unwrap();
    for (p, c) in pts.iter().zip(rgb) {
        w.push(&MapPoint { position: *p, rgb: *c, grvi: 0.0, height: 0.0 }).unwrap();
    }
    w.finish().unwrap();
}

fn write_f32(path: &std::path::Path, pts: &[[f32; 3]]) {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    for p in pts {
        for v in p {
            w.write_all(&v.to_le_bytes()).unwrap();
        }
    }
}

fn depth_frame() -> Vec<u8> {
    let mut r = Lcg(4);
    (0..848 * 480).flat_map(|_| {
        let d: u16 = if r.f() < 0.1 { 0 } else { (300.0 + r.f() * 5700.0) as u16 };
        d.to_le_bytes()
    }).collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut ts = Vec::new();
    let mut last = None;
    for _ in 0..runs {
        let t = Instant::now();
        let out = f();
        ts.push(t.elapsed().as_secs_f64());
        last = Some(out);
    }
    (median(ts), last.expect("runs > 0"))
}

fn voxel(pts: &[[f32; 3]], rgb: &[[u8; 3]], pose: &Affine) -> usize {
    let mut g = VoxelGrid::new(0.01, pts.len(), usize::MAX).unwrap();
    for (p, c) in pts.iter().zip(rgb) {
        g.add(pose.apply([p[0] as f64, p[1] as f64, p[2] as f64]), *c).unwrap();
    }
    g.finish().unwrap().len()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).expect("DIR"));
    let mode = args.get(2).map(String::as_str).unwrap_or("run");
    std::fs::create_dir_all(&dir).unwrap();
    let threads = rayon::current_num_threads();
    let clouds = [("sparse_5m", sparse(5_000_000)), ("dense_5m", dense(5_000_000)), ("sparse_20m", sparse(20_000_000)), ("dense_20m", dense(20_000_000))];
    let (hf, side) = height_field();
    let normals_in = sparse(1_000_000);
    if mode == "write" {
        for (name, c) in &clouds {
            write_pcd(&dir.join(format!("{name}.pcd")), c, &colours(c.len()));
            write_f32(&dir.join(format!("{name}.f32")), c);
        }
        write_pcd(&dir.join("normals_1m.pcd"), &normals_in, &colours(normals_in.len()));
        write_f32(&dir.join("normals_1m.f32"), &normals_in);
        write_f32(&dir.join("height_field.f32"), &hf);
        std::fs::write(dir.join("height_field.side"), side.to_string()).unwrap();
        std::fs::write(dir.join("depth_848x480.u16"), depth_frame()).unwrap();
        println!("written to {}", dir.display());
        return;
    }
    println!("threads {threads}");
    // Deprojection of one 848x480 frame (no colour), transform included.
    let k = Intrinsics { width: 848, height: 480, fx: 425.0, fy: 425.0, ppx: 424.0, ppy: 240.0, model: "plumb_bob".into(), coeffs: vec![] };
    let rays = RayTable::new(&CameraModel::from_intrinsics(&k).unwrap());
    let depth = depth_frame();
    let pose = Pose::new(Vec3::new(10.0, 2.0, 1.0), Quat::from_euler(-1.6, 0.1, 0.5));
    let filter = DepthFilter { depth_scale: 0.001, min_m: 0.0, max_m: 100.0, stride: 1 };
    let (mut p, mut c) = (Vec::new(), Vec::new());
    let (t, n) = time(50, || {
        p.clear();
        c.clear();
        deproject_frame(&rays, &depth, 848 * 2, &filter, &pose, None, &mut p, &mut c);
        p.len()
    });
    println!("deproject 848x480: {:.3} ms -> {n} points", t * 1e3);
    // The map's form: coloured by a 848x480 colour camera 15 mm to the side, with the occlusion
    // test (no Open3D counterpart).
    let ck = Intrinsics { fx: 610.0, fy: 610.0, ..k.clone() };
    let color_model = CameraModel::from_intrinsics(&ck).unwrap();
    let rgb: Vec<u8> = (0..848 * 480 * 3).map(|i| (i * 7 % 251) as u8).collect();
    let view = ColorView { model: &color_model, rgb: &rgb, step: 848 * 3, zbuffer: None };
    let color_pose = pose.compose(&Pose::new(Vec3::new(0.015, 0.0, 0.0), Quat::IDENTITY));
    let (t, n) = time(20, || {
        p.clear();
        c.clear();
        deproject_frame(&rays, &depth, 848 * 2, &filter, &pose, Some((&view, &color_pose)), &mut p, &mut c);
        p.len()
    });
    println!("deproject 848x480 coloured, occlusion test: {:.3} ms -> {n} points", t * 1e3);
    if mode == "deproject" {
        return;
    }
    // `mesh`: only the Ball Pivoting and Poisson-disk lines (below), for before/after runs.
    let mesh_only = mode == "mesh";
    let aff = Affine::from_pose(&Pose::new(Vec3::new(0.3, -0.2, 0.1), Quat::from_euler(0.0, 0.0, 0.01)));
    for (name, cl) in clouds.iter().filter(|_| !mesh_only) {
        let rgb = colours(cl.len());
        let (t, n) = time(3, || voxel(cl, &rgb, &aff));
        println!("transform + voxel 0.01 {name}: {t:.3} s -> {n} voxels");
    }
    if !mesh_only {
        normals_lines(&dir, &normals_in);
    }
    let hf_tree = KdTree::new(&hf);
    let s = mean_spacing(&hf_tree, &hf);
    let hf_n: Vec<[f32; 3]> = normals(&hf_tree, &hf, 10, |q| [q[0], q[1], q[2] + 10.0]);
    let radii = [1.5 * s, 3.0 * s, 6.0 * s];
    let (t, tris) = time(3, || ball_pivoting(&hf, &hf_n, &radii));
    let area: f64 = tris.iter().map(|t| {
        let (a, b, c) = (hf[t[0] as usize], hf[t[1] as usize], hf[t[2] as usize]);
        let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        0.5 * ((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) as f64).sqrt()
    }).sum();
    println!("ball pivoting {} pts radii {:.4}/{:.4}/{:.4}: {t:.3} s -> {} triangles, area {area:.4} m2 (xy square {:.4})", hf.len(), radii[0], radii[1], radii[2], tris.len(), ((side - 1) as f64 * 0.01).powi(2));
    // Poisson-disk: the radius that leaves about 50 k of the 200 k points.
    let (t, keep) = time(3, || poisson_disk(&hf, 0.0178));
    println!("poisson-disk 200k -> {} samples (r 17.8 mm): {t:.3} s", keep.len());
}

/// The k-d tree and normals lines (1 M points), writing the normals for the Open3D comparison.
fn normals_lines(dir: &std::path::Path, normals_in: &[[f32; 3]]) {
    let (t, tree) = time(3, || KdTree::new(normals_in));
    println!("kd-tree build 1M: {t:.3} s");
    let (t, nrm) = time(3, || normals(&tree, normals_in, 10, |q| [q[0], q[1], q[2] + 10.0]));
    println!("normals knn-10 1M: {t:.3} s (tree not included)");
    let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join("normals_rust.f32")).unwrap());
    for v in &nrm {
        for x in v {
            f.write_all(&x.to_le_bytes()).unwrap();
        }
    }
    drop(f);
}
