//! `sensorbox map`: every depth frame of the chosen cameras, deprojected, coloured, moved to
//! `w` at its own timestamp and accumulated into one voxel grid, streaming: one frame of each
//! stream in memory at a time, the grid within its memory budget (beyond it the grid spills
//! sorted runs into the output folder), and an output stage that reads the finished grid twice
//! (ground estimate, then the files and renders) without holding the cloud.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rayon::prelude::*;

use serde::Serialize;
use tracing::{info, warn};

use crate::geom::Pose;
use crate::camera::{CameraModel, ColorView, RayTable};
use crate::reader::camera::frame_pose;
use crate::reader::session::SessionReader;
use crate::sample::PixelFormat;
use crate::session::ros2::decode;
use crate::session::topics;

use super::cloud::{grvi, voxel_position_f32, GroundEstimator, MapPoint};
use super::deproject::{deproject_frame, DepthFilter};
use crate::reader::poses::{self, BoxPoses, PoseSource};
use super::render::{Panel, TopRenderer};
use super::voxel::{FinishedGrid, VoxelGrid, RUN_RECORD_BYTES};
use super::{io, MappingError};

#[derive(Debug, Clone)]
pub struct MapOptions {
    pub voxel_m: f64,
    /// Camera device names; empty: every camera with depth.
    pub cameras: Vec<String>,
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// Use every N-th depth frame of each camera.
    pub every: u32,
    /// Use every N-th pixel in both directions.
    pub pixel_stride: u32,
    pub poses: PoseSource,
    /// Memory for the merged voxels before the grid spills them, bytes (see
    /// [`grid_budget_for`]).
    pub memory_budget: usize,
    /// Points buffered before a sort-and-merge.
    pub batch_points: usize,
    /// Folder the grid spills runs into beyond its budget (`None`: beyond it is an error).
    pub spill_dir: Option<PathBuf>,
}

/// Memory the mapping uses besides the voxel grid's budget: the item buffer and its sort
/// scratch (2 x 8 M items of 32 bytes), frames in flight, the output stage's chunk, ground
/// histograms and the render raster (4096^2 x 13 bytes). Peak figures: BENCHMARKS.md.
pub const MEMORY_RESERVE: usize = 1 << 30;

/// The voxel grid's budget for a total memory target.
pub fn grid_budget_for(total_bytes: usize) -> usize {
    total_bytes.saturating_sub(MEMORY_RESERVE).max(16 << 20)
}

impl Default for MapOptions {
    fn default() -> Self {
        MapOptions {
            voxel_m: 0.01,
            cameras: Vec::new(),
            min_range_m: 0.3,
            max_range_m: 3.0,
            every: 1,
            pixel_stride: 1,
            poses: PoseSource::Smoothed,
            memory_budget: grid_budget_for(DEFAULT_MEMORY),
            batch_points: 8 << 20,
            spill_dir: None,
        }
    }
}

/// Default total memory target of `sensorbox map` (`--max-memory-gb`).
pub const DEFAULT_MEMORY: usize = 3 << 30;

/// The map files `write_map` writes besides `map.copc.laz` (always written).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MapFiles {
    /// `map.las`: plain LAS 1.4, the COPC file's points uncompressed in voxel order.
    pub las: bool,
    /// `map.ply`: ENU about the origin, as `sensorbox mesh` and CloudCompare read it.
    pub ply: bool,
    /// `map.pcd` (PCL).
    pub pcd: bool,
}

/// Bytes each map voxel takes on disk while the files are written: COPC 16 (11.9 measured,
/// BENCHMARKS.md) plus its sort runs (32, removed at the end; none below 4 M points), LAS 44,
/// PLY 23, PCD 16 when asked for.
fn output_bytes_per_voxel(files: MapFiles) -> u64 {
    16 + 32 + if files.las { 44 } else { 0 } + if files.ply { 23 } else { 0 } + if files.pcd { 16 } else { 0 }
}

/// Checks that the voxels projected for the whole session fit on the disk of `dir`: the runs
/// still to spill and the output files. `done` of `total` depth frames gave `records` voxel
/// records so far (`spilled` bytes of them already on disk).
fn check_disk(dir: &Path, voxel_m: f64, records: u64, spilled: u64, done: u64, total: u64, files: MapFiles) -> Result<(), MappingError> {
    let Some(free) = crate::disk::free_bytes(dir) else { return Ok(()) };
    match disk_shortfall(free, records, spilled, done, total, files) {
        None => Ok(()),
        Some((projected, need)) => Err(MappingError::DiskTooSmall {
            dir: dir.into(),
            voxel_m,
            voxels: projected,
            need_gb: need / 1e9,
            free_gb: free as f64 / 1e9,
            basis: format!("projected from {done} of {total} depth frames"),
        }),
    }
}

/// (projected voxels, bytes still needed) when they exceed `free`.
fn disk_shortfall(free: u64, records: u64, spilled: u64, done: u64, total: u64, files: MapFiles) -> Option<(f64, f64)> {
    let projected = records as f64 * total as f64 / done.max(1) as f64;
    let need = projected * (RUN_RECORD_BYTES as u64 + output_bytes_per_voxel(files)) as f64 - spilled as f64;
    (need > free as f64).then_some((projected, need))
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct CameraReport {
    pub camera: String,
    pub depth_frames: u64,
    pub used: u64,
    pub skipped_every: u64,
    pub no_pose: u64,
    pub no_colour: u64,
    pub empty: u64,
    pub bad: u64,
    pub points: u64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct MapReport {
    pub session: PathBuf,
    pub poses: String,
    pub enu_origin: [f64; 3],
    pub voxel_m: f64,
    pub range_m: [f64; 2],
    pub path_length_m: f64,
    pub cameras: Vec<CameraReport>,
    pub points_in: u64,
    pub voxels: usize,
    /// Runs the voxel grid spilled to disk (0: it stayed in memory) and their bytes.
    pub spill_runs: usize,
    pub spill_bytes: u64,
    pub ground_cells: usize,
    pub losses: Vec<String>,
    pub outputs: Vec<String>,
    pub utm_epsg: Option<u32>,
}

struct Camera {
    name: String,
    depth_topic: String,
    color_topic: String,
    rays: RayTable,
    color_model: CameraModel,
    depth_scale: f64,
    sb_from_depth: Pose,
    sb_from_color: Pose,
    period_ns: i64,
}

fn cameras(session: &SessionReader, wanted: &[String]) -> Result<Vec<Camera>, MappingError> {
    let m = &session.manifest;
    let mut out = Vec::new();
    for (name, dev) in &m.devices {
        if !wanted.is_empty() && !wanted.contains(name) {
            continue;
        }
        let depth_topic = topics::image_topic(name, "depth");
        let color_topic = topics::image_topic(name, "color");
        let (Some(ds), Some(cs)) = (m.streams.get(&depth_topic), m.streams.get(&color_topic)) else { continue };
        let (Some(dk), Some(ck)) = (dev.intrinsics.get("depth"), dev.intrinsics.get("color")) else {
            return Err(MappingError::Calibration { camera: name.clone(), reason: "no depth or colour intrinsics in the manifest".into() });
        };
        let depth_scale = dev.depth_scale.filter(|s| s.is_finite() && *s > 0.0).ok_or_else(|| MappingError::Calibration { camera: name.clone(), reason: format!("depth_scale {:?} is not a positive number", dev.depth_scale) })?;
        let depth_model = CameraModel::from_intrinsics(dk)?;
        let fps = if ds.nominal_rate_hz > 0.0 { ds.nominal_rate_hz } else { 30.0 };
        out.push(Camera {
            name: name.clone(),
            rays: RayTable::new(&depth_model),
            color_model: CameraModel::from_intrinsics(ck)?,
            depth_scale,
            sb_from_depth: frame_pose(m, &ds.frame_id, "sb")?,
            sb_from_color: frame_pose(m, &cs.frame_id, "sb")?,
            period_ns: (1e9 / fps) as i64,
            depth_topic,
            color_topic,
        });
    }
    for w in wanted {
        if !out.iter().any(|c| &c.name == w) {
            return Err(MappingError::NoCamera { session: session.dir.clone(), camera: w.clone() });
        }
    }
    if out.is_empty() {
        return Err(MappingError::NoCamera { session: session.dir.clone(), camera: "(any with depth and colour)".into() });
    }
    Ok(out)
}

struct Frame {
    stamp: i64,
    step: usize,
    data: Vec<u8>,
}

/// A depth frame, the colour frame nearest to it and both cameras' poses in `w`.
struct Job {
    depth: Frame,
    color: Arc<Frame>,
    world_from_depth: Pose,
    world_from_color: Pose,
}

/// Builds the voxel grid of a session; the finished grid and the poses it used. With
/// `opts.spill_dir` the grid spills there beyond its budget, and the projected size of the
/// map is checked against that disk's free space as frames go by (`files`: the files that
/// will be written).
pub fn build_map(dir: &Path, opts: &MapOptions, files: MapFiles) -> Result<(FinishedGrid, BoxPoses, MapReport), MappingError> {
    if !(opts.voxel_m.is_finite() && opts.voxel_m > 0.0) {
        return Err(MappingError::Voxel(super::voxel::VoxelError::BadSize(opts.voxel_m)));
    }
    if !(opts.min_range_m >= 0.0 && opts.max_range_m > opts.min_range_m && opts.max_range_m.is_finite()) {
        return Err(MappingError::Range { min: opts.min_range_m, max: opts.max_range_m });
    }
    let session = SessionReader::open(dir)?;
    let cams = cameras(&session, &opts.cameras)?;
    let poses = poses::load(&session, opts.poses)?;
    let path_length = poses.path_length();
    // Depth frames the session holds (the manifest's counts; 0 when a crash left them out,
    // and then the disk is only checked by the writes themselves).
    let total_frames: u64 = cams.iter().map(|c| session.manifest.streams.get(&c.depth_topic).map_or(0, |s| s.messages)).sum::<u64>() / opts.every.max(1) as u64;
    info!(session = %dir.display(), poses = poses.source.as_str(), path_m = format!("{path_length:.1}"), cameras = cams.len(), depth_frames = total_frames, "mapping");
    let mut grid = VoxelGrid::new(opts.voxel_m, opts.batch_points, opts.memory_budget)?;
    if let Some(d) = &opts.spill_dir {
        grid = grid.spill_to(d)?;
    }
    let mut report = MapReport {
        session: dir.to_path_buf(),
        poses: poses.source.as_str().into(),
        enu_origin: [poses.origin.lat_deg, poses.origin.lon_deg, poses.origin.height_m],
        voxel_m: opts.voxel_m,
        range_m: [opts.min_range_m, opts.max_range_m],
        path_length_m: path_length,
        ..Default::default()
    };
    let mut frames_done = 0u64;
    let filter = DepthFilter { depth_scale: 0.0, min_m: opts.min_range_m, max_m: opts.max_range_m, stride: opts.pixel_stride };
    // Depth frames are deprojected a batch at a time, a frame per core, and merged into the
    // grid in their order (the map does not depend on the number of cores).
    let batch = rayon::current_num_threads().max(1) * 2;
    let mut outputs: Vec<(Vec<[f64; 3]>, Vec<[u8; 3]>)> = Vec::new();
    for cam in &cams {
        let mut r = CameraReport { camera: cam.name.clone(), ..Default::default() };
        let filter = DepthFilter { depth_scale: cam.depth_scale, ..filter };
        let mut colours: VecDeque<Arc<Frame>> = VecDeque::new();
        let mut pending: VecDeque<Frame> = VecDeque::new();
        let mut jobs: Vec<Job> = Vec::with_capacity(batch);
        let tolerance = cam.period_ns / 2;
        // A depth frame becomes a job once its colour frame and both poses are known.
        let resolve = |d: Frame, colours: &VecDeque<Arc<Frame>>, r: &mut CameraReport, jobs: &mut Vec<Job>| {
            let Some(c) = colours.iter().min_by_key(|c| (c.stamp - d.stamp).abs()).filter(|c| (c.stamp - d.stamp).abs() <= tolerance) else {
                r.no_colour += 1;
                return;
            };
            let (Some(pd), Some(pc)) = (poses.at(d.stamp), poses.at(c.stamp)) else {
                r.no_pose += 1;
                return;
            };
            jobs.push(Job { world_from_depth: pd.compose(&cam.sb_from_depth), world_from_color: pc.compose(&cam.sb_from_color), depth: d, color: c.clone() });
        };
        let mut run = |jobs: &mut Vec<Job>, r: &mut CameraReport, grid: &mut VoxelGrid| -> Result<(), MappingError> {
            outputs.resize_with(outputs.len().max(jobs.len()), Default::default);
            jobs.par_iter().zip(outputs.par_iter_mut()).for_each(|(j, (pts, cols))| {
                let view = ColorView { model: &cam.color_model, rgb: &j.color.data, step: j.color.step, zbuffer: None };
                pts.clear();
                cols.clear();
                deproject_frame(&cam.rays, &j.depth.data, j.depth.step, &filter, &j.world_from_depth, Some((&view, &j.world_from_color)), pts, cols);
            });
            for (pts, cols) in &outputs[..jobs.len()] {
                if pts.is_empty() {
                    r.empty += 1;
                    continue;
                }
                r.used += 1;
                r.points += pts.len() as u64;
                grid.add_points(pts, cols)?;
                frames_done += 1;
                // From 5 % of the frames on, the projection is a fair guess (cameras come one
                // after the other; the grid counts a voxel once per run, so it errs large).
                if let Some(d) = &opts.spill_dir {
                    if total_frames > 0 && frames_done.is_multiple_of(64) && frames_done * 20 >= total_frames {
                        check_disk(d, opts.voxel_m, grid.records(), grid.spilled_bytes(), frames_done, total_frames, files)?;
                    }
                }
            }
            jobs.clear();
            Ok(())
        };
        let mut index = 0u64;
        // A grid error (memory, extent, disk) stops the read and is the map's error.
        let losses = session.read_device(&cam.name, &[&cam.depth_topic, &cam.color_topic], |m| -> Result<(), MappingError> {
            index += 1;
            let img = match decode::image(m.data) {
                Ok(i) => i,
                Err(e) => {
                    warn!(camera = %cam.name, topic = m.topic, index, error = %e, "undecodable image skipped");
                    r.bad += 1;
                    return Ok(());
                }
            };
            let is_depth = m.topic == cam.depth_topic;
            let (want, bpp, k) = if is_depth { (PixelFormat::Z16, 2, (cam.rays.width, cam.rays.height)) } else { (PixelFormat::Rgb8, 3, (cam.color_model.width, cam.color_model.height)) };
            let ok = img.format == Some(want) && !img.is_bigendian && (img.width, img.height) == k && img.step as usize >= bpp * img.width as usize && img.data.len() >= img.step as usize * img.height as usize;
            if !ok {
                warn!(camera = %cam.name, topic = m.topic, index, encoding = img.encoding, width = img.width, height = img.height, "image does not match its calibration; skipped");
                r.bad += 1;
                return Ok(());
            }
            let frame = Frame { stamp: img.header.stamp_ns, step: img.step as usize, data: img.data.to_vec() };
            if is_depth {
                r.depth_frames += 1;
                if !(r.depth_frames - 1).is_multiple_of(opts.every.max(1) as u64) {
                    r.skipped_every += 1;
                    return Ok(());
                }
                pending.push_back(frame);
            } else {
                colours.push_back(Arc::new(frame));
                if colours.len() > 4 {
                    colours.pop_front();
                }
            }
            // A depth frame is resolved once a colour frame later than it by the tolerance
            // exists: no later colour frame can be nearer.
            let newest = colours.back().map(|c| c.stamp).unwrap_or(i64::MIN);
            while pending.front().is_some_and(|d| newest >= d.stamp + tolerance || pending.len() > 4) {
                let d = pending.pop_front().expect("front exists");
                resolve(d, &colours, &mut r, &mut jobs);
                if jobs.len() == batch {
                    run(&mut jobs, &mut r, &mut grid)?;
                }
            }
            Ok(())
        })?;
        while let Some(d) = pending.pop_front() {
            resolve(d, &colours, &mut r, &mut jobs);
        }
        run(&mut jobs, &mut r, &mut grid)?;
        for (p, what) in losses.files {
            report.losses.push(format!("{}: {what}", p.display()));
        }
        info!(camera = %cam.name, frames = r.depth_frames, used = r.used, no_pose = r.no_pose, no_colour = r.no_colour, empty = r.empty, bad = r.bad, points = r.points, "camera merged");
        report.points_in += r.points;
        report.cameras.push(r);
    }
    if report.points_in == 0 {
        let frames: u64 = report.cameras.iter().map(|c| c.depth_frames).sum();
        return Err(MappingError::NoPoints { session: dir.to_path_buf(), frames, detail: serde_json::to_string(&report.cameras).unwrap_or_default() });
    }
    let items = grid.items();
    let grid = grid.finish_stream()?;
    report.voxels = grid.len_hint();
    report.spill_runs = grid.runs();
    report.spill_bytes = grid.spilled_bytes();
    info!(points = report.points_in, merged_per_frame = items, voxel_records = report.voxels, spill_runs = report.spill_runs, spill_mb = report.spill_bytes >> 20, "voxel grid done");
    Ok((grid, poses, report))
}

/// Points handed to the LAS and COPC writers at once (projected to UTM over all cores).
const OUTPUT_CHUNK: usize = 1 << 20;

/// Writes the map files into `out`: `map.copc.laz`, the optional `map.las`, `map.ply` and
/// `map.pcd`, the three top-view renders, `map_path.csv` (where the box was) and `map.json`
/// (the report). Reads the grid twice: count, bounds and ground first (the file headers, the
/// octree and the heights need them), then every point into every output at once.
pub fn write_map(out: &Path, grid: &FinishedGrid, poses: &BoxPoses, report: &mut MapReport, files: MapFiles) -> Result<(), MappingError> {
    std::fs::create_dir_all(out).map_err(|source| io::MapIoError::Io { path: out.into(), source })?;
    let size = grid.voxel_size();
    let mut n = 0u64;
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    let mut ground = GroundEstimator::default();
    grid.try_for_each(|v| {
        let p = voxel_position_f32(&v, size);
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
        ground.add(p);
        n += 1;
        Ok::<(), MappingError>(())
    })?;
    if n == 0 {
        (lo, hi) = ([0.0; 3], [0.0; 3]);
    }
    report.voxels = n as usize;
    report.ground_cells = ground.cells();
    // Only the files are still to write (the runs, if any, are on disk already).
    if let Some(free) = crate::disk::free_bytes(out) {
        let need = n * output_bytes_per_voxel(files);
        if need > free {
            return Err(MappingError::DiskTooSmall { dir: out.into(), voxel_m: size, voxels: n as f64, need_gb: need as f64 / 1e9, free_gb: free as f64 / 1e9, basis: "the finished grid".into() });
        }
    }
    let mut ground = ground.finish();
    let o = &poses.origin;
    let mut copc = super::copc::CopcWriter::create(&out.join("map.copc.laz"), n, o, lo, hi, size, out)?;
    let mut las = if files.las { Some(io::LasWriter::create(&out.join("map.las"), n, o)?) } else { None };
    let mut ply = if files.ply { Some(io::PlyWriter::create(&out.join("map.ply"), n, o)?) } else { None };
    let mut pcd_w = if files.pcd { Some(io::PcdWriter::create(&out.join("map.pcd"), n)?) } else { None };
    let pixel = (report.voxel_m * 2.0).max(0.01);
    let mut renderer = TopRenderer::new(lo, hi, pixel, 2.5);
    let mut chunk: Vec<MapPoint> = Vec::with_capacity(OUTPUT_CHUNK.min(n as usize));
    grid.try_for_each(|v| {
        let position = voxel_position_f32(&v, size);
        let p = MapPoint { position, rgb: v.rgb, grvi: grvi(v.rgb), height: ground.height(position) };
        if let Some(w) = ply.as_mut() {
            w.push(&p)?;
        }
        if let Some(w) = pcd_w.as_mut() {
            w.push(&p)?;
        }
        renderer.add(&p);
        chunk.push(p);
        if chunk.len() == OUTPUT_CHUNK {
            copc.push_chunk(&chunk)?;
            if let Some(w) = las.as_mut() {
                w.push_chunk(&chunk)?;
            }
            chunk.clear();
        }
        Ok::<(), MappingError>(())
    })?;
    copc.push_chunk(&chunk)?;
    if let Some(w) = las.as_mut() {
        w.push_chunk(&chunk)?;
    }
    drop(chunk);
    let zone = copc.finish()?;
    report.utm_epsg = Some(zone.epsg());
    report.outputs.push("map.copc.laz".into());
    if let Some(w) = las {
        w.finish()?;
        report.outputs.push("map.las".into());
    }
    if let Some(w) = ply {
        w.finish()?;
        report.outputs.push("map.ply".into());
    }
    if let Some(w) = pcd_w {
        w.finish()?;
        report.outputs.push("map.pcd".into());
    }
    // The sensor path (10 Hz) orients the mesh normals towards where the cameras were.
    let mut csv = String::from("t_ns,x,y,z\n");
    let mut next = i64::MIN;
    for s in &poses.trajectory.samples {
        if s.t_ns >= next {
            let p = s.pose.translation;
            csv.push_str(&format!("{},{:.4},{:.4},{:.4}\n", s.t_ns, p.x, p.y, p.z));
            next = s.t_ns + 100_000_000;
        }
    }
    std::fs::write(out.join("map_path.csv"), csv).map_err(|source| io::MapIoError::Io { path: out.join("map_path.csv"), source })?;
    report.outputs.push("map_path.csv".into());
    for (panel, name) in [(Panel::Rgb, "map_rgb.png"), (Panel::Grvi, "map_grvi.png"), (Panel::Elevation, "map_elevation.png")] {
        renderer.write(panel, &out.join(name))?;
        report.outputs.push(name.into());
    }
    report.outputs.push("map.json".into());
    let json = serde_json::to_string_pretty(report).unwrap_or_default();
    std::fs::write(out.join("map.json"), json).map_err(|source| io::MapIoError::Io { path: out.join("map.json"), source })?;
    Ok(())
}

/// `sensorbox map`: the grid of `session` (spilling into `out` beyond the budget), then its
/// files in `out`.
pub fn make_map(session: &Path, out: &Path, opts: &MapOptions, files: MapFiles) -> Result<MapReport, MappingError> {
    std::fs::create_dir_all(out).map_err(|source| io::MapIoError::Io { path: out.into(), source })?;
    let opts = MapOptions { spill_dir: Some(out.to_path_buf()), ..opts.clone() };
    let (grid, poses, mut report) = build_map(session, &opts, files)?;
    write_map(out, &grid, &poses, &mut report, files)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_disk_check_projects_the_voxels_to_the_whole_session() {
        // 1 M voxel records from a tenth of the frames: 10 M projected, 22 + 48 bytes each
        // (COPC and its sort runs), 44 more with map.las, 16 with map.pcd.
        let copc = MapFiles::default();
        let per = (RUN_RECORD_BYTES as u64 + 48) as f64;
        assert_eq!(disk_shortfall(1 << 40, 1_000_000, 0, 100, 1000, copc), None);
        let (projected, need) = disk_shortfall(100_000_000, 1_000_000, 0, 100, 1000, copc).unwrap();
        assert_eq!(projected, 1e7);
        assert!((need - 1e7 * per).abs() < 1.0);
        // What is spilled already is on the disk, not still needed.
        let (_, need2) = disk_shortfall(100_000_000, 1_000_000, 22_000_000, 100, 1000, copc).unwrap();
        assert!((need - need2 - 22e6).abs() < 1.0);
        let pcd = MapFiles { pcd: true, ..copc };
        assert!(disk_shortfall(710_000_000, 1_000_000, 0, 100, 1000, pcd).is_some(), "map.pcd adds 16 bytes a voxel");
        assert_eq!(disk_shortfall(710_000_000, 1_000_000, 0, 100, 1000, copc), None);
    }

    #[test]
    fn the_grid_budget_leaves_the_reserve() {
        assert_eq!(grid_budget_for(3 << 30), 2 << 30);
        assert_eq!(grid_budget_for(1 << 20), 16 << 20);
    }
}
