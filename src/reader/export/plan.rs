//! What the export will write per camera: its streams in the sync result, the kinds to read,
//! its geometry (depth model, rays, depth-colour rig), and the trajectory that places sets in `w`.

use super::*;

/// One camera's streams in the sync result and its geometry.
pub(super) struct CameraPlan {
    pub(super) device: String,
    /// kind (`color`, `depth`, `infra1`, `infra2`) -> stream index in the sync result.
    pub(super) streams: BTreeMap<String, usize>,
    /// Kinds written as images or raw (the `--streams` selection).
    pub(super) selected: BTreeSet<String>,
    /// Kinds read from the files (selected, plus colour for aligned/PLY colouring).
    pub(super) needed: BTreeSet<String>,
    pub(super) intrinsics: BTreeMap<String, Intrinsics>,
    pub(super) depth_model: Option<CameraModel>,
    /// The depth camera's ray table, for its clouds.
    pub(super) depth_rays: Option<RayTable>,
    pub(super) depth_scale: Option<f64>,
    pub(super) rig: Option<DepthColorRig>,
    pub(super) depth_in_sb: Option<Pose>,
    pub(super) do_aligned: bool,
    pub(super) do_ply: bool,
}


pub(super) fn kinds_for(formats: &BTreeSet<Format>) -> BTreeSet<&'static str> {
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

pub(super) fn plan_cameras(session: &SessionReader, sync: &SyncResult, opts: &ExportOptions, report: &mut ExportReport) -> Result<Vec<CameraPlan>, ExportError> {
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
                Some(DepthColorRig::new(depth, color, c.inverse().compose(&d)))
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
        let depth_rays = depth_model.filter(|_| do_ply).map(|m| RayTable::new(&m));
        plans.push(CameraPlan { device, streams, selected, needed, intrinsics, depth_model, depth_rays, depth_scale, rig, depth_in_sb, do_aligned, do_ply });
    }
    Ok(plans)
}

/// `cam_left/color` or `/cam_left/color/image_raw` -> (`cam_left`, `color`).
pub(super) fn stream_selector(name: &str) -> Option<(String, String)> {
    let short = crate::reader::sync::short_name(name);
    let (cam, kind) = short.split_once('/')?;
    (!kind.contains('/')).then(|| (cam.to_string(), kind.to_string()))
}

pub(super) fn world_trajectory(session: &SessionReader, sync: &SyncResult, opts: &ExportOptions) -> Result<Option<(usize, Pose)>, ExportError> {
    let wanted = opts.trajectory.as_deref().map(|name| {
        if name == "ground_truth" {
            tracing::warn!("--trajectory ground_truth is deprecated: it is now spelled ground-truth");
            PoseSource::GroundTruth.as_str()
        } else {
            name
        }
    });
    let pick = match wanted {
        Some(name) => Some(sync.trajectories.iter().position(|t| t.name == name).ok_or_else(|| ExportError::NoWorldTrajectory {
            reason: format!("no trajectory {name:?} (trajectories: {})", sync.trajectories.iter().map(|t| t.name.as_str()).collect::<Vec<_>>().join(", ")),
        })?),
        // The smoothed poses, else (a session fused before the smoother: said by the sync's log
        // line) the causal ones, else the simulator's truth.
        None => [PoseSource::Smoothed.as_str(), PoseSource::Eif.as_str(), PoseSource::GroundTruth.as_str()].iter().find_map(|n| sync.trajectories.iter().position(|t| t.name == *n)),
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

pub(super) fn expected(plan: &CameraPlan, set: &crate::reader::sync::SyncSet) -> usize {
    plan.needed.iter().filter(|k| plan.streams.get(*k).is_some_and(|&si| set.members[si].is_some())).count()
}
