//! Export of synchronised sets (`sensorbox export`): per camera colour PNG, metric depth as
//! 16-bit millimetre PNG, a colourised preview, IR PNG, raw bytes with a JSON sidecar, depth
//! aligned to colour and colour aligned to depth, PLY clouds in the camera, `sb` or world frame;
//! poses (TUM and the original SensorBox layout) and calibration (YAML, ROS camera_info).
//! Layout: `docs/export.md`.
//!
//! The session is read once per camera; frames of a set are collected and each (set, camera)
//! is encoded and written on the rayon pool. Every file depends only on its set's data, so the
//! output is the same byte for byte for any number of threads.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rayon::prelude::*;
use serde::Serialize;

use crate::geom::Pose;
use crate::reader::align::{depth_points, DepthColorRig};
use crate::reader::camera::{frame_pose, CameraModel};
use crate::reader::export_files::*;
use crate::reader::session::{ReaderError, SessionReader};
use crate::reader::sync::{Frame, SyncError, SyncResult};
use crate::sample::PixelFormat;
use crate::session::manifest::Intrinsics;
use crate::session::ros2::decode;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Format {
    Color,
    Depth,
    DepthPreview,
    Ir,
    Raw,
    Aligned,
    Pose,
    Ply,
    Calib,
}

impl Format {
    pub const ALL: [Format; 9] =
        [Format::Color, Format::Depth, Format::DepthPreview, Format::Ir, Format::Raw, Format::Aligned, Format::Pose, Format::Ply, Format::Calib];
    pub const DEFAULT: &'static str = "color,depth,pose,calib";

    pub fn name(self) -> &'static str {
        match self {
            Format::Color => "color",
            Format::Depth => "depth",
            Format::DepthPreview => "depth-preview",
            Format::Ir => "ir",
            Format::Raw => "raw",
            Format::Aligned => "aligned",
            Format::Pose => "pose",
            Format::Ply => "ply",
            Format::Calib => "calib",
        }
    }

    /// A comma list such as `color,depth,ply`.
    pub fn parse_list(list: &str) -> Result<BTreeSet<Format>, ExportError> {
        let mut out = BTreeSet::new();
        for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let f = Format::ALL.iter().find(|f| f.name() == item).ok_or_else(|| ExportError::UnknownFormat {
                name: item.into(),
                available: Format::ALL.iter().map(|f| f.name()).collect::<Vec<_>>().join(", "),
            })?;
            out.insert(*f);
        }
        if out.is_empty() {
            return Err(ExportError::UnknownFormat { name: list.into(), available: "a comma list, e.g. color,depth".into() });
        }
        Ok(out)
    }
}

/// The frame PLY points are written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PlyFrame {
    /// The depth camera's optical frame (z forward, x right, y down).
    Camera,
    /// The sensor box (`sb`), from the session's static transforms.
    Sb,
    /// The trajectory's frame (`w`), posed at each depth frame's time.
    World,
}

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Sync(#[from] SyncError),
    #[error(transparent)]
    Reader(#[from] ReaderError),
    #[error("unknown export format {name:?} (formats: {available})")]
    UnknownFormat { name: String, available: String },
    #[error("unknown camera or stream {name:?} (cameras: {cameras}; streams: {streams})")]
    UnknownStream { name: String, cameras: String, streams: String },
    #[error("--frame world needs a trajectory of sb in a world frame; {reason}")]
    NoWorldTrajectory { reason: String },
    #[error("{topic} message {ordinal} ({path}): {reason}")]
    BadImage { path: PathBuf, topic: String, ordinal: u64, reason: String },
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ExportError + '_ {
    move |e| ExportError::Io { path: path.to_path_buf(), reason: e.to_string() }
}

#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub out: PathBuf,
    pub formats: BTreeSet<Format>,
    /// Cameras (`cam_left`) or streams (`cam_left/color`) to export; empty = all.
    pub streams: Vec<String>,
    /// Default: world when a world trajectory exists, else `sb`.
    pub ply_frame: Option<PlyFrame>,
    /// Trajectory for world clouds (`eif`, `ground_truth`, ...); default `eif`, else ground truth.
    pub trajectory: Option<String>,
    /// Draw a progress bar on stderr when it is a terminal.
    pub progress: bool,
}

/// What an export wrote and what it could not.
#[derive(Debug, Clone, Serialize, Default)]
pub struct ExportReport {
    pub session: String,
    /// Not in export.json (which is in it), so the same session exports the same bytes anywhere.
    #[serde(skip)]
    pub out: String,
    pub reference: String,
    pub sets: usize,
    pub formats: Vec<String>,
    pub ply_frame: Option<PlyFrame>,
    pub trajectory: Option<String>,
    /// Files written per kind (`color`, `depth`, `raw`, `ply`, ...).
    pub files: BTreeMap<String, usize>,
    pub bytes: u64,
    /// What was asked for and is not in the session (per camera and format), and sets where a
    /// stream missed (counted per stream).
    pub missing: Vec<String>,
    pub missed_frames: BTreeMap<String, usize>,
    pub losses: Vec<String>,
}

/// One camera's streams in the sync result and its geometry.
struct CameraPlan {
    device: String,
    /// kind (`color`, `depth`, `infra1`, `infra2`) -> stream index in the sync result.
    streams: BTreeMap<String, usize>,
    /// Kinds written as images or raw (the `--streams` selection).
    selected: BTreeSet<String>,
    /// Kinds read from the files (selected, plus colour for aligned/PLY colouring).
    needed: BTreeSet<String>,
    intrinsics: BTreeMap<String, Intrinsics>,
    depth_model: Option<CameraModel>,
    depth_scale: Option<f64>,
    rig: Option<DepthColorRig>,
    depth_in_sb: Option<Pose>,
    do_aligned: bool,
    do_ply: bool,
}

/// An image of a set as read, owned.
struct Img {
    stream: usize,
    frame: Frame,
    width: u32,
    height: u32,
    step: u32,
    format: PixelFormat,
    data: Vec<u8>,
}

struct Job {
    set: usize,
    camera: usize,
    images: BTreeMap<String, Img>,
}

struct Ctx<'a> {
    sync: &'a SyncResult,
    opts: &'a ExportOptions,
    plans: &'a [CameraPlan],
    world: Option<(usize, Pose)>,
    ply_frame: PlyFrame,
}

/// Exports the synchronised sets of `sync` (computed on `session`).
pub fn export(session: &SessionReader, sync: &SyncResult, opts: &ExportOptions) -> Result<ExportReport, ExportError> {
    let mut report = ExportReport {
        session: session.dir.display().to_string(),
        out: opts.out.display().to_string(),
        reference: sync.streams[sync.reference].short.clone(),
        sets: sync.sets.len(),
        formats: opts.formats.iter().map(|f| f.name().to_string()).collect(),
        losses: sync.losses.iter().map(|(p, l)| format!("{}: {l}", p.display())).collect(),
        ..ExportReport::default()
    };
    for m in &sync.missing_streams {
        report.missing.push(format!("{m}: declared in the manifest, no frames in the files"));
    }
    let plans = plan_cameras(session, sync, opts, &mut report)?;
    let world = world_trajectory(session, sync, opts)?;
    let ply_frame = match (opts.ply_frame, &world) {
        (Some(PlyFrame::World), None) => {
            return Err(ExportError::NoWorldTrajectory {
                reason: format!(
                    "this session has {}",
                    if sync.trajectories.is_empty() { "no trajectory".to_string() } else { sync.trajectories.iter().map(|t| format!("{} ({} in {})", t.name, t.trajectory.child_frame, t.trajectory.frame)).collect::<Vec<_>>().join(", ") }
                ),
            })
        }
        (Some(f), _) => f,
        (None, Some(_)) => PlyFrame::World,
        (None, None) => PlyFrame::Sb,
    };
    if opts.formats.contains(&Format::Ply) {
        report.ply_frame = Some(ply_frame);
        if ply_frame == PlyFrame::World {
            report.trajectory = world.map(|(i, _)| sync.trajectories[i].name.clone());
        }
    }
    std::fs::create_dir_all(&opts.out).map_err(io_err(&opts.out))?;
    let ctx = Ctx { sync, opts, plans: &plans, world, ply_frame };

    let jobs_total: u64 = plans.iter().map(|p| sync.sets.iter().filter(|s| expected(p, s) > 0).count() as u64).sum();
    let bar = ProgressBar::with_draw_target(Some(jobs_total), if opts.progress { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() });
    bar.set_style(ProgressStyle::with_template("{msg:12} {wide_bar} {pos}/{len} sets·cameras, {per_sec}, eta {eta}").expect("valid template"));
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    let mut bytes = 0u64;
    for (ci, plan) in plans.iter().enumerate() {
        if plan.needed.is_empty() {
            continue;
        }
        bar.set_message(plan.device.clone());
        let (c, b) = export_camera(session, &ctx, ci, &bar)?;
        for (k, n) in c {
            *counts.entry(k).or_default() += n;
        }
        bytes += b;
    }
    bar.finish_and_clear();
    if opts.formats.contains(&Format::Pose) {
        let (c, b, missing) = write_poses(sync, &opts.out)?;
        for (k, n) in c {
            *counts.entry(k).or_default() += n;
        }
        bytes += b;
        report.missing.extend(missing);
    }
    if opts.formats.contains(&Format::Calib) {
        let (n, b) = write_calibration(session, sync, &plans, &opts.out)?;
        *counts.entry("calib".into()).or_default() += n;
        bytes += b;
    }
    for plan in &plans {
        for (kind, &si) in &plan.streams {
            if plan.selected.contains(kind) {
                let missed = sync.sets.iter().filter(|s| s.members[si].is_none()).count();
                if missed > 0 {
                    report.missed_frames.insert(sync.streams[si].short.clone(), missed);
                }
            }
        }
    }
    report.files = counts;
    report.bytes = bytes;
    let sync_dir = opts.out.join("sync");
    sync.write(&sync_dir)?;
    let json = serde_json::to_string_pretty(&report).expect("report serialises") + "\n";
    let path = opts.out.join("export.json");
    std::fs::write(&path, json).map_err(io_err(&path))?;
    Ok(report)
}

fn kinds_for(formats: &BTreeSet<Format>) -> BTreeSet<&'static str> {
    let mut k = BTreeSet::new();
    for f in formats {
        match f {
            Format::Color => {
                k.insert("color");
            }
            Format::Depth | Format::DepthPreview => {
                k.insert("depth");
            }
            Format::Ir => {
                k.extend(["infra1", "infra2"]);
            }
            Format::Raw => k.extend(["color", "depth", "infra1", "infra2"]),
            Format::Aligned | Format::Ply => {
                k.insert("depth");
            }
            Format::Pose | Format::Calib => {}
        }
    }
    k
}

fn plan_cameras(session: &SessionReader, sync: &SyncResult, opts: &ExportOptions, report: &mut ExportReport) -> Result<Vec<CameraPlan>, ExportError> {
    let manifest = &session.manifest;
    let mut cameras: BTreeMap<String, BTreeMap<String, usize>> = BTreeMap::new();
    for (name, d) in &manifest.devices {
        if !d.intrinsics.is_empty() {
            cameras.entry(name.clone()).or_default();
        }
    }
    for (si, s) in sync.streams.iter().enumerate() {
        cameras.entry(s.device.clone()).or_default().insert(s.kind.clone(), si);
    }
    // Selection: camera names select all their streams, stream names one.
    let mut selection: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for name in &opts.streams {
        let n = name.trim_start_matches('/');
        if cameras.contains_key(n) {
            selection.entry(n.into()).or_default().extend(["color", "depth", "infra1", "infra2"].map(String::from));
        } else if let Some((cam, kind)) = stream_selector(n).filter(|(c, k)| {
            cameras.get(c).is_some_and(|s| s.contains_key(k)) || manifest.devices.get(c).is_some_and(|d| d.intrinsics.contains_key(k))
        }) {
            selection.entry(cam).or_default().insert(kind);
        } else {
            return Err(ExportError::UnknownStream {
                name: name.clone(),
                cameras: cameras.keys().cloned().collect::<Vec<_>>().join(", "),
                streams: sync.streams.iter().map(|s| s.short.clone()).collect::<Vec<_>>().join(", "),
            });
        }
    }
    let wanted = kinds_for(&opts.formats);
    let mut plans = Vec::new();
    for (device, streams) in cameras {
        if !opts.streams.is_empty() && !selection.contains_key(&device) {
            continue;
        }
        let dev = manifest.devices.get(&device);
        let selected: BTreeSet<String> = wanted
            .iter()
            .map(|k| k.to_string())
            .filter(|k| selection.get(&device).is_none_or(|s| s.contains(k)))
            .collect();
        for k in &selected {
            if !streams.contains_key(k) {
                let fmts: Vec<&str> = opts.formats.iter().filter(|f| kinds_for(&BTreeSet::from([**f])).contains(k.as_str())).map(|f| f.name()).collect();
                report.missing.push(format!("{device}/{k}: no frames in this session; not exported: {}", fmts.join(", ")));
            }
        }
        let intrinsics = dev.map(|d| d.intrinsics.clone()).unwrap_or_default();
        let depth_scale = dev.and_then(|d| d.depth_scale);
        let pose_of = |kind: &str| -> Option<Pose> {
            let si = *streams.get(kind)?;
            frame_pose(manifest, &sync.streams[si].frame_id, "sb").ok()
        };
        let model_of = |kind: &str| intrinsics.get(kind).and_then(|k| CameraModel::from_intrinsics(k).ok());
        let has_depth = streams.contains_key("depth") && selected.contains("depth");
        let depth_model = model_of("depth");
        let rig = match (depth_model, model_of("color"), pose_of("depth"), pose_of("color")) {
            (Some(depth), Some(color), Some(d), Some(c)) if streams.contains_key("color") => {
                Some(DepthColorRig { depth, color, color_from_depth: c.inverse().compose(&d) })
            }
            _ => None,
        };
        let metric = has_depth && depth_scale.is_some_and(|s| s > 0.0) && depth_model.is_some();
        if has_depth && !metric {
            report.missing.push(format!("{device}/depth: no depth_scale or depth intrinsics in the manifest; metric depth, aligned and PLY not exported"));
        }
        let do_aligned = opts.formats.contains(&Format::Aligned) && metric && rig.is_some();
        if opts.formats.contains(&Format::Aligned) && metric && rig.is_none() {
            report.missing.push(format!("{device}: no colour stream, intrinsics or static transforms for depth/colour; aligned not exported"));
        }
        let depth_in_sb = pose_of("depth");
        let do_ply = opts.formats.contains(&Format::Ply) && metric && depth_in_sb.is_some();
        let mut needed: BTreeSet<String> = selected.iter().filter(|k| streams.contains_key(*k)).cloned().collect();
        if !metric {
            // Depth is still read for raw, which needs no scale.
            if !opts.formats.contains(&Format::Raw) {
                needed.remove("depth");
            }
        }
        if (do_aligned || do_ply) && streams.contains_key("color") {
            needed.insert("color".into());
        }
        plans.push(CameraPlan { device, streams, selected, needed, intrinsics, depth_model, depth_scale, rig, depth_in_sb, do_aligned, do_ply });
    }
    Ok(plans)
}

/// `cam_left/color` or `/cam_left/color/image_raw` -> (`cam_left`, `color`).
fn stream_selector(name: &str) -> Option<(String, String)> {
    let short = crate::reader::sync::short_name(name);
    let (cam, kind) = short.split_once('/')?;
    (!kind.contains('/')).then(|| (cam.to_string(), kind.to_string()))
}

fn world_trajectory(session: &SessionReader, sync: &SyncResult, opts: &ExportOptions) -> Result<Option<(usize, Pose)>, ExportError> {
    let pick = match &opts.trajectory {
        Some(name) => Some(sync.trajectories.iter().position(|t| &t.name == name).ok_or_else(|| ExportError::NoWorldTrajectory {
            reason: format!("no trajectory {name:?} (trajectories: {})", sync.trajectories.iter().map(|t| t.name.as_str()).collect::<Vec<_>>().join(", ")),
        })?),
        None => ["eif", "ground_truth"].iter().find_map(|n| sync.trajectories.iter().position(|t| t.name == *n)),
    };
    let Some(i) = pick else { return Ok(None) };
    let t = &sync.trajectories[i].trajectory;
    // The trajectory's child frame in sb, so the box pose is T_frame-sb = T_frame-child * T_child-sb.
    match frame_pose(&session.manifest, &t.child_frame, "sb") {
        Ok(child_in_sb) => Ok(Some((i, child_in_sb.inverse()))),
        Err(_) if opts.trajectory.is_some() => Err(ExportError::NoWorldTrajectory {
            reason: format!("{}: its child frame {} is not connected to sb by the static transforms", sync.trajectories[i].name, t.child_frame),
        }),
        Err(_) => Ok(None),
    }
}

fn expected(plan: &CameraPlan, set: &crate::reader::sync::SyncSet) -> usize {
    plan.needed.iter().filter(|k| plan.streams.get(*k).is_some_and(|&si| set.members[si].is_some())).count()
}

/// Reads one camera's frames and exports its sets, in batches over the rayon pool.
fn export_camera(session: &SessionReader, ctx: &Ctx, ci: usize, bar: &ProgressBar) -> Result<(BTreeMap<String, usize>, u64), ExportError> {
    let plan = &ctx.plans[ci];
    let sync = ctx.sync;
    // topic -> (kind, stream index, ordinal -> (set, frame index))
    type Lookup = HashMap<String, (String, usize, HashMap<u64, (usize, usize)>)>;
    let mut lookup: Lookup = HashMap::new();
    for kind in &plan.needed {
        let si = plan.streams[kind];
        let s = &sync.streams[si];
        let map = sync.sets.iter().filter_map(|set| set.members[si].map(|m| (s.frames[m.frame].ordinal, (set.index, m.frame)))).collect();
        lookup.insert(s.topic.clone(), (kind.clone(), si, map));
    }
    let topics: Vec<String> = lookup.keys().cloned().collect();
    let topic_refs: Vec<&str> = topics.iter().map(String::as_str).collect();
    let expected_per_set: Vec<usize> = sync.sets.iter().map(|s| expected(plan, s)).collect();
    let batch_size = rayon::current_num_threads() * 4;
    let mut ordinals: HashMap<String, u64> = HashMap::new();
    let mut pending: BTreeMap<usize, Job> = BTreeMap::new();
    let mut ready: Vec<Job> = Vec::new();
    let mut counts = BTreeMap::new();
    let mut bytes = 0u64;
    let mut failure: Option<ExportError> = None;
    let run_batch = |batch: &mut Vec<Job>, counts: &mut BTreeMap<String, usize>, bytes: &mut u64| -> Result<(), ExportError> {
        let results: Vec<Result<Vec<(String, u64)>, ExportError>> = batch.par_iter().map(|job| export_job(ctx, job)).collect();
        for r in results {
            for (kind, n) in r? {
                *counts.entry(kind).or_default() += 1;
                *bytes += n;
            }
        }
        bar.inc(batch.len() as u64);
        batch.clear();
        Ok(())
    };
    session.read_tolerant(Some(&plan.device), &topic_refs, |m| {
        let Some((kind, si, map)) = lookup.get(m.topic) else { return Ok(()) };
        let ord = ordinals.entry(m.topic.to_string()).or_default();
        let ordinal = *ord;
        *ord += 1;
        let Some(&(set, frame_index)) = map.get(&ordinal) else { return Ok(()) };
        let frame = sync.streams[*si].frames[frame_index];
        let bad = |reason: String| ExportError::BadImage { path: m.path.to_path_buf(), topic: m.topic.into(), ordinal, reason };
        let img = match decode::image(m.data) {
            Ok(v) => v,
            Err(e) => {
                failure = Some(bad(e.to_string()));
                return Err(ReaderError::Other { path: m.path.to_path_buf(), reason: "export stopped".into() });
            }
        };
        let checked = check_image(&img).map_err(bad);
        let img = match checked {
            Ok(format) => Img { stream: *si, frame, width: img.width, height: img.height, step: img.step, format, data: img.data[..(img.step * img.height) as usize].to_vec() },
            Err(e) => {
                failure = Some(e);
                return Err(ReaderError::Other { path: m.path.to_path_buf(), reason: "export stopped".into() });
            }
        };
        let job = pending.entry(set).or_insert_with(|| Job { set, camera: ci, images: BTreeMap::new() });
        job.images.insert(kind.clone(), img);
        if job.images.len() == expected_per_set[set] {
            ready.push(pending.remove(&set).expect("just inserted"));
        }
        if ready.len() >= batch_size {
            if let Err(e) = run_batch(&mut ready, &mut counts, &mut bytes) {
                failure = Some(e);
                return Err(ReaderError::Other { path: m.path.to_path_buf(), reason: "export stopped".into() });
            }
        }
        Ok(())
    })
    .map_err(|e| failure.take().unwrap_or(ExportError::Reader(e)))?;
    if let Some(e) = failure {
        return Err(e);
    }
    // Sets whose frames a damaged file lost after sync read them: export what arrived.
    ready.extend(std::mem::take(&mut pending).into_values());
    ready.sort_by_key(|j| j.set);
    run_batch(&mut ready, &mut counts, &mut bytes)?;
    Ok((counts, bytes))
}

fn check_image(img: &decode::ImageView) -> Result<PixelFormat, String> {
    let format = img.format.ok_or_else(|| format!("encoding {:?} is not rgb8, 16UC1 or mono8", img.encoding))?;
    let row = img.width as u64 * format.bytes_per_pixel() as u64;
    if (img.step as u64) < row {
        return Err(format!("step {} shorter than a row of {}x{} {}", img.step, img.width, img.height, img.encoding));
    }
    if (img.data.len() as u64) < img.step as u64 * img.height as u64 {
        return Err(format!("{} data bytes for {} rows of {} bytes", img.data.len(), img.height, img.step));
    }
    if img.is_bigendian && format == PixelFormat::Z16 {
        return Err("big-endian 16-bit depth is not supported".into());
    }
    Ok(format)
}

impl Img {
    /// Pixels without row padding.
    fn packed(&self) -> Vec<u8> {
        let row = (self.width * self.format.bytes_per_pixel()) as usize;
        if row == self.step as usize {
            return self.data.clone();
        }
        self.data.chunks(self.step as usize).flat_map(|r| &r[..row]).copied().collect()
    }
    fn depth_m(&self, scale: f64) -> Vec<f32> {
        self.packed().chunks_exact(2).map(|c| (u16::from_le_bytes([c[0], c[1]]) as f64 * scale) as f32).collect()
    }
}

fn file_name(device: &str, what: &str, set: usize, t_ns: i64, ext: &str) -> String {
    format!("{device}_{what}_{set:06}_{t_ns}.{ext}")
}

fn png_err(path: &Path) -> impl Fn(png::EncodingError) -> ExportError + '_ {
    move |e| ExportError::Io { path: path.to_path_buf(), reason: format!("PNG: {e}") }
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<u64, ExportError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    }
    std::fs::write(path, bytes).map_err(io_err(path))?;
    Ok(bytes.len() as u64)
}

#[derive(Serialize)]
struct RawSidecar<'a> {
    file: String,
    topic: &'a str,
    camera: &'a str,
    stream: &'a str,
    set: usize,
    seq: u64,
    t_ns: i64,
    stamp_ns: i64,
    width: u32,
    height: u32,
    /// ROS encoding: `rgb8`, `16UC1`, `mono8`.
    format: &'a str,
    stride: u32,
    bytes_per_pixel: u32,
    endianness: &'static str,
    /// Metres per depth unit (depth only).
    depth_scale: Option<f64>,
    /// For 16-bit data: what one unit is (`device` = depth_scale metres, `mm`).
    unit: Option<&'static str>,
    intrinsics: Option<&'a Intrinsics>,
}

/// Encodes and writes one camera's files of one set; returns (kind, bytes) per file.
fn export_job(ctx: &Ctx, job: &Job) -> Result<Vec<(String, u64)>, ExportError> {
    let plan = &ctx.plans[job.camera];
    let f = &ctx.opts.formats;
    let cam = plan.device.as_str();
    let dir = ctx.opts.out.join(cam);
    let mut written = Vec::new();
    let selected = |k: &str| plan.selected.contains(k);
    let mut put = |kind: &str, path: PathBuf, bytes: &[u8]| -> Result<(), ExportError> {
        written.push((kind.to_string(), write_file(&path, bytes)?));
        Ok(())
    };
    let scale = plan.depth_scale.unwrap_or(0.0);
    let depth_m = job.images.get("depth").filter(|_| plan.depth_model.is_some() && scale > 0.0).map(|d| d.depth_m(scale));
    for (kind, img) in &job.images {
        let t = img.frame.t_ns;
        let pixels = img.packed();
        if f.contains(&Format::Raw) && selected(kind) {
            let name = file_name(cam, kind, job.set, t, "raw");
            let side = RawSidecar {
                file: name.clone(),
                topic: &ctx.sync.streams[img.stream].topic,
                camera: cam,
                stream: kind,
                set: job.set,
                seq: img.frame.seq,
                t_ns: t,
                stamp_ns: img.frame.stamp_ns,
                width: img.width,
                height: img.height,
                format: img.format.ros_encoding(),
                stride: img.step,
                bytes_per_pixel: img.format.bytes_per_pixel(),
                endianness: "little",
                depth_scale: if kind == "depth" { plan.depth_scale } else { None },
                unit: (img.format == PixelFormat::Z16).then_some("device"),
                intrinsics: plan.intrinsics.get(kind.as_str()),
            };
            put("raw", dir.join("raw").join(&name), &img.data)?;
            let json = serde_json::to_string_pretty(&side).expect("sidecar serialises") + "\n";
            put("raw-sidecar", dir.join("raw").join(format!("{name}.json")), json.as_bytes())?;
        }
        match kind.as_str() {
            "color" if f.contains(&Format::Color) && selected(kind) => {
                let path = dir.join("color").join(file_name(cam, "color", job.set, t, "png"));
                let png = encode_png(img.width, img.height, PngKind::Rgb8, &pixels).map_err(png_err(&path))?;
                put("color", path, &png)?;
            }
            "infra1" | "infra2" if f.contains(&Format::Ir) && selected(kind) => {
                let path = dir.join(kind.as_str()).join(file_name(cam, kind, job.set, t, "png"));
                let png = encode_png(img.width, img.height, PngKind::Gray8, &pixels).map_err(png_err(&path))?;
                put("ir", path, &png)?;
            }
            "depth" if selected(kind) => {
                if let Some(z) = &depth_m {
                    if f.contains(&Format::Depth) {
                        let path = dir.join("depth").join(file_name(cam, "depth_mm", job.set, t, "png"));
                        let mm: Vec<u16> = z.iter().map(|z| metres_to_mm(*z)).collect();
                        let png = encode_png(img.width, img.height, PngKind::Gray16, &u16_be_bytes(&mm)).map_err(png_err(&path))?;
                        put("depth", path, &png)?;
                    }
                    if f.contains(&Format::DepthPreview) {
                        let path = dir.join("depth_preview").join(file_name(cam, "depth_preview", job.set, t, "png"));
                        let png = encode_png(img.width, img.height, PngKind::Rgb8, &depth_preview(z)).map_err(png_err(&path))?;
                        put("depth-preview", path, &png)?;
                    }
                }
            }
            _ => {}
        }
    }
    let (Some(z), Some(depth)) = (&depth_m, job.images.get("depth")) else { return Ok(written) };
    let color = job.images.get("color");
    let aligned = match (&plan.rig, color) {
        (Some(rig), Some(c)) if plan.do_aligned || plan.do_ply => {
            let zbuf = rig.depth_to_color(z);
            let rgb = rig.color_to_depth(z, &c.packed(), &zbuf);
            Some((rig, zbuf, rgb, c))
        }
        _ => None,
    };
    if plan.do_aligned {
        if let Some((rig, zbuf, rgb, _)) = &aligned {
            let t = depth.frame.t_ns;
            let path = dir.join("depth_aligned_to_color").join(file_name(cam, "depth_mm_aligned", job.set, t, "png"));
            let mm: Vec<u16> = zbuf.iter().map(|z| metres_to_mm(*z)).collect();
            let png = encode_png(rig.color.width, rig.color.height, PngKind::Gray16, &u16_be_bytes(&mm)).map_err(png_err(&path))?;
            put("aligned", path, &png)?;
            let path = dir.join("color_aligned_to_depth").join(file_name(cam, "color_aligned", job.set, t, "png"));
            let png = encode_png(rig.depth.width, rig.depth.height, PngKind::Rgb8, rgb).map_err(png_err(&path))?;
            put("aligned", path, &png)?;
            if f.contains(&Format::Raw) {
                let mm_bytes: Vec<u8> = mm.iter().flat_map(|v| v.to_le_bytes()).collect();
                for (what, w, h, fmt, data, k) in [
                    ("depth_mm_aligned", rig.color.width, rig.color.height, PixelFormat::Z16, &mm_bytes, plan.intrinsics.get("color")),
                    ("color_aligned", rig.depth.width, rig.depth.height, PixelFormat::Rgb8, rgb, plan.intrinsics.get("depth")),
                ] {
                    // Named and described after the depth frame, which set the geometry of both.
                    let name = file_name(cam, what, job.set, t, "raw");
                    let side = RawSidecar {
                        file: name.clone(),
                        topic: &ctx.sync.streams[depth.stream].topic,
                        camera: cam,
                        stream: what,
                        set: job.set,
                        seq: depth.frame.seq,
                        t_ns: t,
                        stamp_ns: depth.frame.stamp_ns,
                        width: w,
                        height: h,
                        format: fmt.ros_encoding(),
                        stride: w * fmt.bytes_per_pixel(),
                        bytes_per_pixel: fmt.bytes_per_pixel(),
                        endianness: "little",
                        depth_scale: (fmt == PixelFormat::Z16).then_some(0.001),
                        unit: (fmt == PixelFormat::Z16).then_some("mm"),
                        intrinsics: k,
                    };
                    let dirname = if fmt == PixelFormat::Z16 { "depth_aligned_to_color" } else { "color_aligned_to_depth" };
                    put("raw", dir.join(dirname).join(&name), data)?;
                    let json = serde_json::to_string_pretty(&side).expect("sidecar serialises") + "\n";
                    put("raw-sidecar", dir.join(dirname).join(format!("{name}.json")), json.as_bytes())?;
                }
            }
        }
    }
    if plan.do_ply {
        let model = plan.depth_model.expect("do_ply implies a depth model");
        let depth_in_sb = plan.depth_in_sb.expect("do_ply implies the depth frame");
        let t = depth.frame.t_ns;
        let to_out = match ctx.ply_frame {
            PlyFrame::Camera => Some(Pose::IDENTITY),
            PlyFrame::Sb => Some(depth_in_sb),
            PlyFrame::World => {
                let (ti, sb_in_child) = ctx.world.expect("world frame implies a trajectory");
                let traj = &ctx.sync.trajectories[ti].trajectory;
                traj.interpolate(t, crate::reader::sync::POSE_MAX_GAP_NS).map(|p| p.compose(&sb_in_child).compose(&depth_in_sb))
            }
        };
        let Some(to_out) = to_out else {
            // No pose at this time: this set has no world cloud (counted in the report by its absence).
            return Ok(written);
        };
        let pts = depth_points(&model, z);
        let rgb = aligned.as_ref().map(|a| &a.2);
        let points: Vec<_> = pts
            .iter()
            .map(|(i, p)| (to_out.transform_point(*p), rgb.map(|c| [c[i * 3], c[i * 3 + 1], c[i * 3 + 2]]).unwrap_or([255, 255, 255])))
            .collect();
        let frame_name = match ctx.ply_frame {
            PlyFrame::Camera => ctx.sync.streams[depth.stream].frame_id.clone(),
            PlyFrame::Sb => "sb".into(),
            PlyFrame::World => ctx.sync.trajectories[ctx.world.expect("world").0].trajectory.frame.clone(),
        };
        let comments = vec![
            format!("sensorbox export: {cam} set {} depth t_ns {t}", job.set),
            format!("frame {frame_name}"),
            format!("colour {}", if rgb.is_some() { "from the colour image, aligned to depth" } else { "none (white)" }),
        ];
        let path = dir.join("ply").join(file_name(cam, "cloud", job.set, t, "ply"));
        put("ply", path, &encode_ply(&comments, &points))?;
    }
    Ok(written)
}

/// Files written per kind, bytes, and what could not be written.
type Written = (BTreeMap<String, usize>, u64, Vec<String>);

fn write_poses(sync: &SyncResult, out: &Path) -> Result<Written, ExportError> {
    let mut counts = BTreeMap::new();
    let mut bytes = 0;
    let mut missing = Vec::new();
    if sync.trajectories.is_empty() {
        missing.push("poses: this session has no trajectory (no T265, no eif.mcap, no ground truth)".into());
    }
    for (pi, p) in sync.trajectories.iter().enumerate() {
        let mut tum = format!("# {} ({}): {} in {}, at the reference times of {}; TUM: t tx ty tz qx qy qz qw\n", p.name, p.topic, p.trajectory.child_frame, p.trajectory.frame, sync.streams[sync.reference].short);
        let mut tab = String::from(SENSORBOX_POSE_HEADER);
        let mut n = 0;
        for set in &sync.sets {
            if let Some(pose) = &set.poses[pi] {
                tum.push_str(&tum_line(set.t_ns, pose));
                tab.push_str(&sensorbox_pose_line(set.index, set.t_ns, pose));
                n += 1;
            }
        }
        if n < sync.sets.len() {
            missing.push(format!("poses {}: {} of {} sets outside the trajectory or in a gap", p.name, sync.sets.len() - n, sync.sets.len()));
        }
        let dir = out.join("poses");
        bytes += write_file(&dir.join(format!("{}.tum", p.name)), tum.as_bytes())?;
        bytes += write_file(&dir.join(format!("{}_Pose.txt", p.name)), tab.as_bytes())?;
        *counts.entry("pose".to_string()).or_default() += 2;
    }
    Ok((counts, bytes, missing))
}

fn write_calibration(session: &SessionReader, sync: &SyncResult, plans: &[CameraPlan], out: &Path) -> Result<(usize, u64), ExportError> {
    let dir = out.join("calib");
    let (mut n, mut bytes) = (0, 0);
    for plan in plans {
        let Some(dev) = session.manifest.devices.get(&plan.device) else { continue };
        let mut streams = Vec::new();
        for (kind, k) in &plan.intrinsics {
            let (topic, frame_id) = match plan.streams.get(kind) {
                Some(&si) => (sync.streams[si].topic.clone(), sync.streams[si].frame_id.clone()),
                None => (String::new(), format!("{}_{kind}_optical_frame", plan.device)),
            };
            let in_sb = frame_pose(&session.manifest, &frame_id, "sb").unwrap_or(Pose::IDENTITY);
            streams.push((kind.clone(), topic, frame_id, k, in_sb));
        }
        let cal: Vec<StreamCalibration> = streams
            .iter()
            .map(|(kind, topic, frame_id, k, in_sb)| StreamCalibration { stream: kind, topic, frame_id, intrinsics: k, in_sb: *in_sb })
            .collect();
        let yaml = camera_calibration_yaml(&plan.device, &dev.model, &dev.serial, dev.depth_scale, &dev.extrinsics, &cal);
        bytes += write_file(&dir.join(format!("{}.yaml", plan.device)), yaml.as_bytes())?;
        n += 1;
        for (kind, _, _, k, _) in &streams {
            let ci = camera_info_yaml(&format!("{}_{kind}", plan.device), k);
            bytes += write_file(&dir.join(format!("{}_{kind}_camera_info.yaml", plan.device)), ci.as_bytes())?;
            n += 1;
        }
    }
    Ok((n, bytes))
}

impl ExportReport {
    pub fn to_text(&self) -> String {
        use std::fmt::Write;
        let mut s = format!("exported {} sets (reference {}) to {}\n", self.sets, self.reference, self.out);
        for (k, n) in &self.files {
            writeln!(s, "  {k}: {n} files").unwrap();
        }
        writeln!(s, "  {:.1} MB", self.bytes as f64 / 1e6).unwrap();
        if let Some(f) = self.ply_frame {
            writeln!(s, "  point clouds in the {} frame{}", serde_json::to_value(f).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default(), self.trajectory.as_ref().map(|t| format!(" (trajectory {t})")).unwrap_or_default()).unwrap();
        }
        for (st, n) in &self.missed_frames {
            writeln!(s, "  {st}: no frame within tolerance in {n} sets (not exported for those sets)").unwrap();
        }
        for m in &self.missing {
            writeln!(s, "missing: {m}").unwrap();
        }
        for l in &self.losses {
            writeln!(s, "lost: {l}").unwrap();
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reader::sync::{synchronise, SyncOptions};
    use crate::reader::test_session;

    fn opts(out: &Path, formats: &str) -> ExportOptions {
        ExportOptions { out: out.into(), formats: Format::parse_list(formats).unwrap(), streams: vec![], ply_frame: None, trajectory: None, progress: false }
    }

    fn read_png(path: &Path) -> (png::OutputInfo, Vec<u8>) {
        let mut dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap())).read_info().unwrap();
        let mut buf = vec![0; dec.output_buffer_size().unwrap()];
        let info = dec.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info, buf)
    }

    fn files_under(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
        let mut out = BTreeMap::new();
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    out.insert(p.strip_prefix(dir).unwrap().to_path_buf(), std::fs::read(&p).unwrap());
                }
            }
        }
        out
    }

    #[test]
    fn depth_pngs_read_back_to_the_recorded_metric_depth() {
        let session = SessionReader::open(&test_session::dir()).unwrap();
        let sync = synchronise(&session, &SyncOptions { increment: 7, ..SyncOptions::default() }).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let report = export(&session, &sync, &opts(tmp.path(), "depth,raw")).unwrap();
        let scale = session.manifest.devices["cam_front"].depth_scale.unwrap();
        // The recorded depth of each exported frame, read independently of the export.
        let si = sync.streams.iter().position(|s| s.topic == "/cam_front/depth/image_rect_raw").unwrap();
        let mut recorded: HashMap<u64, Vec<u16>> = HashMap::new();
        session
            .read(&["/cam_front/depth/image_rect_raw"], |m| {
                let img = decode::image(m.data).unwrap();
                recorded.insert(m.sequence as u64, img.data.chunks(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect());
                Ok(())
            })
            .unwrap();
        let mut checked = 0;
        for set in &sync.sets {
            let Some(m) = set.members[si] else { continue };
            let f = sync.streams[si].frames[m.frame];
            let path = tmp.path().join("cam_front/depth").join(file_name("cam_front", "depth_mm", set.index, f.t_ns, "png"));
            let (info, buf) = read_png(&path);
            assert_eq!((info.bit_depth, info.color_type), (png::BitDepth::Sixteen, png::ColorType::Grayscale));
            let mm: Vec<u16> = buf.chunks(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect();
            let units = &recorded[&f.seq];
            assert_eq!(mm.len(), units.len());
            for (a, u) in mm.iter().zip(units) {
                assert_eq!(*a, metres_to_mm((*u as f64 * scale) as f32));
                assert!((*a as f64 / 1000.0 - *u as f64 * scale).abs() <= 0.0005 + 1e-9, "metric millimetres");
            }
            assert!(units.iter().filter(|u| **u > 0).count() > units.len() / 2, "mostly valid depth");
            // The raw file is the recorded bytes; its sidecar says how to read them.
            let raw = tmp.path().join("cam_front/raw").join(file_name("cam_front", "depth", set.index, f.t_ns, "raw"));
            let bytes = std::fs::read(&raw).unwrap();
            let side: serde_json::Value = serde_json::from_slice(&std::fs::read(raw.with_extension("raw.json")).unwrap()).unwrap();
            assert_eq!(side["format"], "16UC1");
            assert_eq!(side["depth_scale"].as_f64(), Some(scale));
            assert_eq!(side["stride"].as_u64().unwrap() * side["height"].as_u64().unwrap(), bytes.len() as u64);
            assert_eq!(side["intrinsics"]["fx"].as_f64(), Some(session.manifest.devices["cam_front"].intrinsics["depth"].fx));
            assert_eq!(bytes.chunks(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect::<Vec<_>>(), *units);
            checked += 1;
        }
        assert_eq!(checked, std::fs::read_dir(tmp.path().join("cam_front/depth")).unwrap().count());
        assert!(checked >= 5 && report.files["depth"] >= checked);
    }

    #[test]
    fn depth_aligned_to_colour_matches_the_simulated_scene_seen_from_the_colour_camera() {
        use crate::sim::{layout::VineyardLayout, rng::Rng, scene::Vineyard};
        let session = SessionReader::open(&test_session::dir()).unwrap();
        let sync = synchronise(&session, &SyncOptions { increment: 15, streams: vec!["cam_left/color".into(), "cam_left/depth".into()], ..SyncOptions::default() }).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let mut o = opts(tmp.path(), "aligned");
        o.streams = vec!["cam_left".into()];
        export(&session, &sync, &o).unwrap();
        // The simulator's own scene for this seed, and the box's true pose (at rest in the first
        // seconds, so frame timing does not matter).
        let root = Rng::new(test_session::SEED);
        let scene = Vineyard::new(&VineyardLayout::paper_block(&mut root.fork("layout")), &mut root.fork("scene"));
        let truth = crate::reader::trajectory::Trajectory::load_odometry(&session, "/ground_truth/odom").unwrap();
        let manifest = &session.manifest;
        let color_in_sb = frame_pose(manifest, "cam_left_color_optical_frame", "sb").unwrap();
        let color = CameraModel::from_intrinsics(&manifest.devices["cam_left"].intrinsics["color"]).unwrap();
        let depth = CameraModel::from_intrinsics(&manifest.devices["cam_left"].intrinsics["depth"]).unwrap();
        let ci = sync.streams.iter().position(|s| s.short == "cam_left/color").unwrap();
        let di = sync.streams.iter().position(|s| s.short == "cam_left/depth").unwrap();
        let mut sets = 0;
        for set in &sync.sets {
            let (Some(_), Some(dm)) = (set.members[ci], set.members[di]) else { continue };
            let t = sync.streams[di].frames[dm.frame].t_ns;
            let (_, buf) = read_png(&tmp.path().join("cam_left/depth_aligned_to_color").join(file_name("cam_left", "depth_mm_aligned", set.index, t, "png")));
            let aligned: Vec<f64> = buf.chunks(2).map(|c| u16::from_be_bytes([c[0], c[1]]) as f64 / 1000.0).collect();
            let world_from_color = truth.interpolate(t, i64::MAX).unwrap().compose(&color_in_sb);
            let (mut err_aligned, mut err_naive) = (Vec::new(), Vec::new());
            for y in (0..color.height).step_by(4) {
                for x in (0..color.width).step_by(4) {
                    let z = aligned[(y * color.width + x) as usize];
                    let ray = color.deproject([x as f64, y as f64], 1.0);
                    let dir = world_from_color.rotation.rotate(ray);
                    let Some(hit) = scene.raycast(world_from_color.translation, dir, 8.0) else { continue };
                    let z_true = hit.distance / ray.norm();
                    if z <= 0.0 || z_true > 6.0 {
                        continue;
                    }
                    err_aligned.push((z - z_true).abs() / z_true);
                    // Without alignment: the depth pixel at the same image position (scaled),
                    // which is what using depth in colour geometry unregistered gives.
                    let (u, v) = ((x as f64 * depth.width as f64 / color.width as f64) as u32, (y as f64 * depth.height as f64 / color.height as f64) as u32);
                    let zn = depth_raw_at(&session, &sync, di, dm.frame, u, v);
                    if zn > 0.0 {
                        err_naive.push((zn - z_true).abs() / z_true);
                    }
                }
            }
            let median = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            assert!(err_aligned.len() > 500, "{} colour pixels with depth and truth", err_aligned.len());
            let (ma, mn) = (median(&mut err_aligned), median(&mut err_naive));
            eprintln!("set {}: median relative error aligned {ma:.4}, unregistered {mn:.4} ({} pixels)", set.index, err_aligned.len());
            assert!(ma < 0.03, "median relative error of aligned depth {ma}");
            assert!(mn > 2.0 * ma, "unregistered depth ({mn}) should be clearly worse than aligned ({ma})");
            sets += 1;
        }
        assert!(sets >= 2);
    }

    #[test]
    fn world_clouds_lie_on_the_simulated_scene() {
        use crate::sim::{layout::VineyardLayout, rng::Rng, scene::Vineyard};
        let session = SessionReader::open(&test_session::dir()).unwrap();
        let sync = synchronise(&session, &SyncOptions { increment: 20, ..SyncOptions::default() }).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let report = export(&session, &sync, &opts(tmp.path(), "ply")).unwrap();
        assert_eq!((report.ply_frame, report.trajectory.as_deref()), (Some(PlyFrame::World), Some("ground_truth")));
        let root = Rng::new(test_session::SEED);
        let scene = Vineyard::new(&VineyardLayout::paper_block(&mut root.fork("layout")), &mut root.fork("scene"));
        let mut clouds = 0;
        for cam in ["cam_left", "cam_front", "cam_right"] {
            for e in std::fs::read_dir(tmp.path().join(cam).join("ply")).unwrap() {
                let bytes = std::fs::read(e.unwrap().path()).unwrap();
                let end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
                let body = &bytes[end..];
                assert_eq!(body.len() % 15, 0);
                // Every 50th point: its distance to the nearest true surface.
                let mut d: Vec<f64> = body
                    .chunks_exact(15)
                    .step_by(50)
                    .map(|c| {
                        let f = |k: usize| f32::from_le_bytes(c[k..k + 4].try_into().unwrap()) as f64;
                        scene.distance_to_surface(crate::geom::Vec3::new(f(0), f(4), f(8)))
                    })
                    .collect();
                d.sort_by(f64::total_cmp);
                let median = d[d.len() / 2];
                eprintln!("{cam}: median distance of world points to the scene {median:.4} m ({} sampled)", d.len());
                // Depth noise of the small profile is a few cm at the ranges seen; a wrong
                // extrinsic or pose would put points decimetres off.
                assert!(median < 0.05, "{cam}: median distance {median} m");
                clouds += 1;
            }
        }
        assert!(clouds >= 6);
    }

    /// Recorded depth (metres) of one frame at one pixel, read straight from the file.
    fn depth_raw_at(session: &SessionReader, sync: &SyncResult, si: usize, frame: usize, u: u32, v: u32) -> f64 {
        type Frames = HashMap<(String, u64), (u32, Vec<u16>)>;
        thread_local! {
            static CACHE: std::cell::RefCell<Frames> = Default::default();
        }
        let s = &sync.streams[si];
        let ord = s.frames[frame].ordinal;
        let scale = session.manifest.devices[&s.device].depth_scale.unwrap();
        CACHE.with(|c| {
            let mut c = c.borrow_mut();
            let key = (s.topic.clone(), ord);
            if !c.contains_key(&key) {
                let mut n = 0;
                session
                    .read(&[s.topic.as_str()], |m| {
                        if n == ord {
                            let img = decode::image(m.data).unwrap();
                            c.insert(key.clone(), (img.width, img.data.chunks(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect()));
                        }
                        n += 1;
                        Ok(())
                    })
                    .unwrap();
            }
            let (w, d) = &c[&key];
            d[(v * w + u) as usize] as f64 * scale
        })
    }

    #[test]
    fn output_is_the_same_bytes_for_one_and_two_threads() {
        let session = SessionReader::open(&test_session::dir()).unwrap();
        let sync = synchronise(&session, &SyncOptions { increment: 9, ..SyncOptions::default() }).unwrap();
        let formats = "color,depth,depth-preview,ir,raw,aligned,pose,ply,calib";
        let mut outs = Vec::new();
        for threads in [1, 2] {
            let tmp = tempfile::tempdir().unwrap();
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| export(&session, &sync, &opts(tmp.path(), formats))).unwrap();
            outs.push((files_under(tmp.path()), tmp));
        }
        assert!(outs[0].0.len() > 100);
        assert_eq!(outs[0].0.keys().collect::<Vec<_>>(), outs[1].0.keys().collect::<Vec<_>>());
        for (k, v) in &outs[0].0 {
            assert!(outs[1].0[k] == *v, "{} differs between 1 and 2 threads", k.display());
        }
    }

    #[test]
    fn a_truncated_camera_file_exports_what_it_holds_and_says_what_is_missing() {
        let src = test_session::dir();
        let tmp = tempfile::tempdir().unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let p = e.unwrap().path();
            if p.is_file() {
                std::fs::copy(&p, tmp.path().join(p.file_name().unwrap())).unwrap();
            }
        }
        // cam_right cut at 60 %: its later frames are gone; cam_left's file is gone entirely.
        let f = tmp.path().join("cam_right.mcap");
        let len = std::fs::metadata(&f).unwrap().len();
        std::fs::OpenOptions::new().write(true).open(&f).unwrap().set_len(len * 6 / 10).unwrap();
        std::fs::remove_file(tmp.path().join("cam_left.mcap")).unwrap();
        let session = SessionReader::open(tmp.path()).unwrap();
        let sync = synchronise(&session, &SyncOptions::default()).unwrap();
        assert!(sync.losses.iter().any(|(p, _)| p.ends_with("cam_right.mcap")), "{:?}", sync.losses);
        let out = tempfile::tempdir().unwrap();
        let report = export(&session, &sync, &opts(out.path(), "color,depth")).unwrap();
        assert!(report.missing.iter().any(|m| m.starts_with("cam_left/color")), "{:?}", report.missing);
        assert!(report.missing.iter().any(|m| m.starts_with("cam_left/depth")), "{:?}", report.missing);
        assert!(report.losses.iter().any(|l| l.contains("cam_right.mcap")));
        let right = report.missed_frames["cam_right/color"];
        assert!(right > sync.sets.len() / 5, "the cut part of cam_right is missed: {right} of {}", sync.sets.len());
        let n_right = std::fs::read_dir(out.path().join("cam_right/color")).unwrap().count();
        assert_eq!(n_right, sync.sets.len() - right);
        assert!(!out.path().join("cam_left").exists());
        // Unknown names are refused with the list of what exists.
        let mut o = opts(out.path(), "color");
        o.streams = vec!["cam_back".into()];
        match export(&session, &sync, &o) {
            Err(ExportError::UnknownStream { cameras, .. }) => assert!(cameras.contains("cam_front")),
            other => panic!("{other:?}"),
        }
        assert!(matches!(Format::parse_list("color,jpeg"), Err(ExportError::UnknownFormat { .. })));
    }
}
