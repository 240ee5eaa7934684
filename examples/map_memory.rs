//! Memory and disk cost of mapping a long drive: the out-of-core voxel grid and the streaming
//! output stage of `sensorbox map` (the same `VoxelGrid` and `write_map`) on a synthetic
//! vineyard row driven straight at the demo's 0.77 m/s. The points stand in for the three
//! cameras' deprojected depth: ground and two canopy walls with a 1.5 cm depth noise, as many
//! points as give the voxel density the demo's map had (about 0.9 M voxels of 1 cm per metre
//! of path), far fewer points per voxel than 30 Hz cameras give (memory follows voxels; time
//! follows points, so the time here is not the time of a session).
//!
//! Prints peak RSS, the bytes the same voxels take in an in-memory grid, the phases' times, the
//! bytes spilled and written, and the time of a raw sequential write of those bytes into the
//! same folder (the baseline, same run).
//!
//! `cargo run --release --example map_memory -- --length-m 300 --out DIR [--max-memory-gb 3]`
//! `... --ingest-only`: the grid and the output stage's first pass (count, bounds, ground
//! histograms) without the files, for drives whose map files this disk cannot hold.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use sensorbox::geodesy::EnuFrame;
use sensorbox::geom::{Pose, Quat, Vec3};
use sensorbox::mapping::build::{grid_budget_for, write_map, MapFiles, MapReport};
use sensorbox::reader::poses::{BoxPoses, PoseSource};
use sensorbox::mapping::cloud::{voxel_position_f32, GroundEstimator};
use sensorbox::mapping::voxel::{VoxelError, VoxelGrid, BYTES_PER_VOXEL};
use sensorbox::reader::trajectory::{Trajectory, TrajectorySample};

const SPEED_M_S: f64 = 0.77;
const FRAME_HZ: f64 = 30.0;

struct Rng(u64);
impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.uniform()
    }
    fn gauss(&mut self) -> f64 {
        let (u, v) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

fn status_kb(field: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines().find(|l| l.starts_with(field)).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse().ok()).unwrap_or(0)
}

fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir).map(|rd| rd.flatten().filter_map(|e| e.metadata().ok()).filter(|m| m.is_file()).map(|m| m.len()).sum()).unwrap_or(0)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let length_m: f64 = arg("--length-m").map(|v| v.parse().expect("--length-m")).unwrap_or(50.0);
    let out = PathBuf::from(arg("--out").expect("--out DIR"));
    let total_gb: f64 = arg("--max-memory-gb").map(|v| v.parse().expect("--max-memory-gb")).unwrap_or(3.0);
    // Points per metre of path: chosen so the voxel density matches the demo's map.
    let points_per_m: f64 = arg("--points-per-m").map(|v| v.parse().expect("--points-per-m")).unwrap_or(2.4e6);
    std::fs::create_dir_all(&out).expect("create --out");
    let budget = grid_budget_for((total_gb * (1u64 << 30) as f64) as usize);

    let t0 = Instant::now();
    let mut grid = VoxelGrid::new(0.01, 8 << 20, budget).unwrap().spill_to(&out).unwrap();
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let frames = (length_m / SPEED_M_S * FRAME_HZ).ceil() as u64;
    let per_frame = (points_per_m * SPEED_M_S / FRAME_HZ) as usize;
    let step = SPEED_M_S / FRAME_HZ;
    let mut samples = Vec::new();
    let (mut pts, mut cols) = (Vec::with_capacity(per_frame), Vec::with_capacity(per_frame));
    let mut peak_ingest_kb = 0;
    for f in 0..frames {
        let x0 = f as f64 * step;
        pts.clear();
        cols.clear();
        for _ in 0..per_frame {
            let x = x0 + rng.uniform() * step;
            let noise = 0.015 * rng.gauss();
            let (p, c) = if rng.uniform() < 0.45 {
                // Ground between and under the rows, seen from above: noise along z.
                let y = rng.range(-1.6, 1.6);
                ([x, y, noise], [110 + (rng.uniform() * 30.0) as u8, 90, 60])
            } else {
                // Canopy: a 0.3 m deep leaf wall either side, seen sideways: noise along y.
                let side = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
                let y = side * (1.2 + rng.range(-0.15, 0.15)) + noise;
                ([x, y, rng.range(0.4, 2.0)], [60, 120 + (rng.uniform() * 80.0) as u8, 40])
            };
            pts.push(p);
            cols.push(c);
        }
        grid.add_points(&pts, &cols).unwrap();
        if f % 10 == 0 {
            samples.push(TrajectorySample { t_ns: (f as f64 / FRAME_HZ * 1e9) as i64, pose: Pose { translation: Vec3::new(x0, 0.0, 0.8), rotation: Quat::IDENTITY }, velocity: Vec3::new(SPEED_M_S, 0.0, 0.0), pose_cov: [-1.0; 36] });
        }
        if f % 300 == 0 {
            peak_ingest_kb = peak_ingest_kb.max(status_kb("VmRSS:"));
        }
    }
    let points = grid.points();
    let finished = grid.finish_stream().unwrap();
    let t_ingest = t0.elapsed().as_secs_f64();
    let spilled = finished.spilled_bytes();
    let runs = finished.runs();

    let poses = BoxPoses {
        source: PoseSource::GroundTruth,
        trajectory: Trajectory { frame: "w".into(), child_frame: "sb".into(), samples },
        origin: EnuFrame::new(40.4545, 17.9085, 80.0),
        max_gap_ns: 1_000_000_000,
    };
    let mut report = MapReport { voxel_m: 0.01, path_length_m: length_m, points_in: points, ..Default::default() };
    if args.iter().any(|a| a == "--ingest-only") {
        let t1 = Instant::now();
        let mut ground = GroundEstimator::default();
        let mut n = 0u64;
        finished
            .try_for_each(|v| {
                ground.add(voxel_position_f32(&v, 0.01));
                n += 1;
                Ok::<(), VoxelError>(())
            })
            .unwrap();
        let cells = ground.cells();
        let ground = ground.finish();
        let t_pass = t1.elapsed().as_secs_f64();
        println!("long drive (ingest and first output pass only): {length_m:.0} m = {:.1} min of driving, {points} points, {n} voxels ({:.2} M per metre), ground cells {cells}", length_m / SPEED_M_S / 60.0, n as f64 / length_m / 1e6);
        println!("memory: peak RSS {:.2} GiB, grid budget {:.2} GiB; the same voxels in memory would take {:.2} GiB", status_kb("VmHWM:") as f64 / 1048576.0, budget as f64 / (1u64 << 30) as f64, n as f64 * BYTES_PER_VOXEL as f64 / (1u64 << 30) as f64);
        println!("disk: {runs} runs, {:.2} GB spilled; time: ingest {t_ingest:.1} s, merge pass {t_pass:.1} s", spilled as f64 / 1e9);
        drop(ground);
        return;
    }
    let t1 = Instant::now();
    write_map(&out, &finished, &poses, &mut report, MapFiles::default()).unwrap();
    let t_write = t1.elapsed().as_secs_f64();
    drop(finished);
    let written = dir_bytes(&out);
    let hwm_kb = status_kb("VmHWM:");

    // Baseline: the same bytes (runs + files) written raw into the same folder, after the map
    // files are gone (the disk holds one copy at a time).
    for e in std::fs::read_dir(&out).unwrap().flatten() {
        if e.path().is_file() {
            std::fs::remove_file(e.path()).unwrap();
        }
    }
    let raw_path = out.join("raw-baseline.bin");
    let block = vec![0x5Au8; 1 << 20];
    let t2 = Instant::now();
    {
        let mut f = std::fs::File::create(&raw_path).unwrap();
        let mut left = spilled + written;
        while left > 0 {
            let n = left.min(block.len() as u64) as usize;
            f.write_all(&block[..n]).unwrap();
            left -= n as u64;
        }
        f.sync_all().unwrap();
    }
    let t_raw = t2.elapsed().as_secs_f64();
    std::fs::remove_file(&raw_path).unwrap();

    let voxels = report.voxels as f64;
    println!("long drive: {length_m:.0} m at {SPEED_M_S} m/s = {:.1} min of driving, {points} points, {:.3e} voxels ({:.2} M per metre)", length_m / SPEED_M_S / 60.0, voxels, voxels / length_m / 1e6);
    println!("memory: peak RSS {:.2} GiB (ingest {:.2} GiB), grid budget {:.2} GiB; the same voxels in memory would take {:.2} GiB", hwm_kb as f64 / 1048576.0, peak_ingest_kb as f64 / 1048576.0, budget as f64 / (1u64 << 30) as f64, voxels * BYTES_PER_VOXEL as f64 / (1u64 << 30) as f64);
    println!("disk: {runs} runs, {:.2} GB spilled, {:.2} GB of map files, ground cells {}", spilled as f64 / 1e9, written as f64 / 1e9, report.ground_cells);
    println!("time: ingest {t_ingest:.1} s, output {t_write:.1} s; raw write of the same {:.2} GB {t_raw:.1} s -> map/raw {:.2}", (spilled + written) as f64 / 1e9, (t_ingest + t_write) / t_raw);
}
