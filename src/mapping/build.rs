//! `sensorbox map`: every depth frame of the chosen cameras, deprojected, coloured, moved to
//! `w` at its own timestamp and accumulated into one voxel grid, streaming (one frame of each
//! stream in memory at a time, plus the grid).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use serde::Serialize;
use tracing::{info, warn};

use crate::geom::Pose;
use crate::reader::camera::{frame_pose, CameraModel};
use crate::reader::session::SessionReader;
use crate::sample::PixelFormat;
use crate::session::ros2::decode;

use super::cloud::MapCloud;
use super::deproject::{deproject_frame, ColorView, DepthFilter, RayTable};
use super::poses::{self, BoxPoses, PoseSource};
use super::render::{render_top, Panel};
use super::voxel::{VoxelGrid, BYTES_PER_VOXEL};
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
    /// Memory for the merged voxels, bytes.
    pub memory_budget: usize,
    /// Points buffered before a sort-and-merge.
    pub batch_points: usize,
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
            poses: PoseSource::Eif,
            memory_budget: 3 << 30,
            batch_points: 8 << 20,
        }
    }
}

/// Surface seen per metre of travel at most, per metre of range (both sides of the box, ground
/// and canopy), times two for the thickness depth noise gives surfaces: the estimate behind
/// the up-front memory check.
const AREA_PER_METRE_PER_RANGE: f64 = 4.0;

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
    pub estimated_voxels: f64,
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
        let depth_topic = format!("/{name}/depth/image_rect_raw");
        let color_topic = format!("/{name}/color/image_raw");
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
    width: u32,
    height: u32,
    step: usize,
    data: Vec<u8>,
}

/// Builds the map of a session; the grid and the poses it used.
pub fn build_map(dir: &Path, opts: &MapOptions) -> Result<(MapCloud, BoxPoses, MapReport), MappingError> {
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
    let estimated = (path_length + 2.0 * opts.max_range_m) * AREA_PER_METRE_PER_RANGE * opts.max_range_m / (opts.voxel_m * opts.voxel_m);
    if estimated * BYTES_PER_VOXEL as f64 > opts.memory_budget as f64 {
        return Err(MappingError::TooFine {
            voxel_m: opts.voxel_m,
            estimated_voxels: estimated,
            need_mb: estimated * BYTES_PER_VOXEL as f64 / 1048576.0,
            budget_mb: (opts.memory_budget >> 20) as u64,
        });
    }
    info!(session = %dir.display(), poses = opts.poses.as_str(), path_m = format!("{path_length:.1}"), cameras = cams.len(), "mapping");
    let mut grid = VoxelGrid::new(opts.voxel_m, opts.batch_points, opts.memory_budget)?;
    let mut report = MapReport {
        session: dir.to_path_buf(),
        poses: opts.poses.as_str().into(),
        enu_origin: [poses.origin.lat_deg, poses.origin.lon_deg, poses.origin.height_m],
        voxel_m: opts.voxel_m,
        range_m: [opts.min_range_m, opts.max_range_m],
        path_length_m: path_length,
        estimated_voxels: estimated,
        ..Default::default()
    };
    let filter = DepthFilter { depth_scale: 0.0, min_m: opts.min_range_m, max_m: opts.max_range_m, stride: opts.pixel_stride };
    let mut pts = Vec::new();
    let mut cols = Vec::new();
    for cam in &cams {
        let mut r = CameraReport { camera: cam.name.clone(), ..Default::default() };
        let filter = DepthFilter { depth_scale: cam.depth_scale, ..filter };
        let mut colours: VecDeque<Frame> = VecDeque::new();
        let mut pending: VecDeque<Frame> = VecDeque::new();
        let mut grid_err: Option<MappingError> = None;
        let tolerance = cam.period_ns / 2;
        let mut process = |d: Frame, colours: &VecDeque<Frame>, r: &mut CameraReport, grid: &mut VoxelGrid| -> Result<(), MappingError> {
            let Some(c) = colours.iter().min_by_key(|c| (c.stamp - d.stamp).abs()).filter(|c| (c.stamp - d.stamp).abs() <= tolerance) else {
                r.no_colour += 1;
                return Ok(());
            };
            let (Some(pd), Some(pc)) = (poses.at(d.stamp), poses.at(c.stamp)) else {
                r.no_pose += 1;
                return Ok(());
            };
            let view = ColorView { model: &cam.color_model, rgb: &c.data, step: c.step };
            pts.clear();
            cols.clear();
            deproject_frame(&cam.rays, &d.data, d.step, &filter, &pd.compose(&cam.sb_from_depth), Some((&view, &pc.compose(&cam.sb_from_color))), &mut pts, &mut cols);
            if pts.is_empty() {
                r.empty += 1;
                return Ok(());
            }
            r.used += 1;
            r.points += pts.len() as u64;
            grid.add_points(&pts, &cols)?;
            Ok(())
        };
        let mut index = 0u64;
        let losses = session.read_device(&cam.name, &[&cam.depth_topic, &cam.color_topic], |m| {
            index += 1;
            if grid_err.is_some() {
                return Ok(());
            }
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
            let frame = Frame { stamp: img.header.stamp_ns, width: img.width, height: img.height, step: img.step as usize, data: img.data.to_vec() };
            debug_assert!(frame.width > 0 && frame.height > 0);
            if is_depth {
                r.depth_frames += 1;
                if !(r.depth_frames - 1).is_multiple_of(opts.every.max(1) as u64) {
                    r.skipped_every += 1;
                    return Ok(());
                }
                pending.push_back(frame);
            } else {
                colours.push_back(frame);
                if colours.len() > 4 {
                    colours.pop_front();
                }
            }
            // A depth frame is resolved once a colour frame later than it by the tolerance
            // exists: no later colour frame can be nearer.
            let newest = colours.back().map(|c| c.stamp).unwrap_or(i64::MIN);
            while pending.front().is_some_and(|d| newest >= d.stamp + tolerance || pending.len() > 4) {
                let d = pending.pop_front().expect("front exists");
                if let Err(e) = process(d, &colours, &mut r, &mut grid) {
                    grid_err = Some(e);
                    break;
                }
            }
            Ok(())
        })?;
        if let Some(e) = grid_err {
            return Err(e);
        }
        while let Some(d) = pending.pop_front() {
            process(d, &colours, &mut r, &mut grid)?;
        }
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
    let voxels = grid.finish()?;
    report.voxels = voxels.len();
    info!(points = report.points_in, voxels = report.voxels, "voxel grid done");
    let cloud = MapCloud::from_voxels(&voxels, opts.voxel_m);
    Ok((cloud, poses, report))
}

/// Writes the map files into `out`: `map.ply`, `map.las`, optional `map.pcd`, the three
/// top-view renders, `map_path.csv` (where the box was) and `map.json` (the report).
pub fn write_map(out: &Path, cloud: &MapCloud, poses: &BoxPoses, report: &mut MapReport, pcd: bool) -> Result<(), MappingError> {
    std::fs::create_dir_all(out).map_err(|source| io::MapIoError::Io { path: out.into(), source })?;
    let o = &poses.origin;
    io::write_ply(&out.join("map.ply"), cloud, o)?;
    report.outputs.push("map.ply".into());
    let zone = io::write_las(&out.join("map.las"), cloud, o)?;
    report.utm_epsg = Some(zone.epsg());
    report.outputs.push("map.las".into());
    if pcd {
        io::write_pcd(&out.join("map.pcd"), cloud)?;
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
    let pixel = (report.voxel_m * 2.0).max(0.01);
    for (panel, name) in [(Panel::Rgb, "map_rgb.png"), (Panel::Grvi, "map_grvi.png"), (Panel::Elevation, "map_elevation.png")] {
        render_top(cloud, panel, &out.join(name), pixel, 2.5)?;
        report.outputs.push(name.into());
    }
    report.outputs.push("map.json".into());
    let json = serde_json::to_string_pretty(report).unwrap_or_default();
    std::fs::write(out.join("map.json"), json).map_err(|source| io::MapIoError::Io { path: out.join("map.json"), source })?;
    Ok(())
}
