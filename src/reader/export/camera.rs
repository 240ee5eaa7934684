//! One camera's part of the export: its frames read once from the session, then each
//! (set, camera) job encoded and written on the rayon pool.

use super::*;

/// An image of a set as read, owned.
pub(super) struct Img {
    pub(super) stream: usize,
    pub(super) frame: Frame,
    pub(super) width: u32,
    pub(super) height: u32,
    pub(super) step: u32,
    pub(super) format: PixelFormat,
    pub(super) data: Vec<u8>,
}

pub(super) struct Job {
    pub(super) set: usize,
    pub(super) camera: usize,
    pub(super) images: BTreeMap<String, Img>,
}

pub(super) struct Ctx<'a> {
    pub(super) sync: &'a SyncResult,
    pub(super) opts: &'a ExportOptions,
    pub(super) plans: &'a [CameraPlan],
    pub(super) world: Option<(usize, Pose)>,
    pub(super) ply_frame: PlyFrame,
}


/// Reads one camera's frames and exports its sets, in batches over the rayon pool.
pub(super) fn export_camera(session: &SessionReader, ctx: &Ctx, ci: usize, bar: &ProgressBar) -> Result<(BTreeMap<String, usize>, u64), ExportError> {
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
    session.read_tolerant(Some(&plan.device), &topic_refs, |m| -> Result<(), ExportError> {
        let Some((kind, si, map)) = lookup.get(m.topic) else { return Ok(()) };
        let ord = ordinals.entry(m.topic.to_string()).or_default();
        let ordinal = *ord;
        *ord += 1;
        let Some(&(set, frame_index)) = map.get(&ordinal) else { return Ok(()) };
        let frame = sync.streams[*si].frames[frame_index];
        let bad = |reason: String| ExportError::BadImage { path: m.path.to_path_buf(), topic: m.topic.into(), ordinal, reason };
        let img = decode::image(m.data).map_err(|source| ExportError::UndecodableImage { path: m.path.to_path_buf(), topic: m.topic.into(), ordinal, source })?;
        let format = check_image(&img).map_err(bad)?;
        let img = Img { stream: *si, frame, width: img.width, height: img.height, step: img.step, format, data: img.data[..(img.step * img.height) as usize].to_vec() };
        let job = pending.entry(set).or_insert_with(|| Job { set, camera: ci, images: BTreeMap::new() });
        job.images.insert(kind.clone(), img);
        if job.images.len() == expected_per_set[set] {
            ready.push(pending.remove(&set).expect("just inserted"));
        }
        if ready.len() >= batch_size {
            run_batch(&mut ready, &mut counts, &mut bytes)?;
        }
        Ok(())
    })?;
    // Sets whose frames a damaged file lost after sync read them: export what arrived.
    ready.extend(std::mem::take(&mut pending).into_values());
    ready.sort_by_key(|j| j.set);
    run_batch(&mut ready, &mut counts, &mut bytes)?;
    Ok((counts, bytes))
}

pub(super) fn check_image(img: &decode::ImageView) -> Result<PixelFormat, String> {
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
    /// The pixels as rows (borrowed; the row padding stays in place).
    pub(super) fn rows(&self) -> ImageRows<'_> {
        ImageRows { width: self.width, height: self.height, step: self.step as usize, data: &self.data }
    }
    /// Z16 as metres, row-major without padding.
    pub(super) fn depth_m(&self, scale: f64) -> Vec<f32> {
        let rows = self.rows();
        (0..self.height as usize)
            .flat_map(|y| rows.row(y, self.width as usize * 2).chunks_exact(2))
            .map(|c| (u16::from_le_bytes([c[0], c[1]]) as f64 * scale) as f32)
            .collect()
    }
}

pub(super) fn file_name(device: &str, what: &str, set: usize, t_ns: i64, ext: &str) -> String {
    format!("{device}_{what}_{set:06}_{t_ns}.{ext}")
}

pub(super) fn png_err(path: &Path) -> impl Fn(png::EncodingError) -> ExportError + '_ {
    move |source| ExportError::Png { path: path.to_path_buf(), source }
}

impl<'a> Ctx<'a> {
    /// The sidecar of a raw image of `job` written as stream `stream`, described after `src`: the
    /// frame whose topic, counter and times it carries (its own, or for an aligned image the depth
    /// frame that set its geometry). `layout` is (width, height, format, row stride), `depth_unit`
    /// the depth scale and unit of 16-bit data. Its `file` is the raw file's name.
    fn raw_sidecar(
        &self,
        job: &Job,
        src: &Img,
        stream: &'a str,
        (width, height, format, stride): (u32, u32, PixelFormat, u32),
        (depth_scale, unit): (Option<f64>, Option<&'static str>),
        intrinsics: Option<&'a Intrinsics>,
    ) -> RawSidecar<'a> {
        let camera = self.plans[job.camera].device.as_str();
        RawSidecar {
            file: file_name(camera, stream, job.set, src.frame.t_ns, "raw"),
            topic: &self.sync.streams[src.stream].topic,
            camera,
            stream,
            set: job.set,
            seq: src.frame.seq,
            t_ns: src.frame.t_ns,
            stamp_ns: src.frame.stamp_ns,
            width,
            height,
            format: format.ros_encoding(),
            stride,
            bytes_per_pixel: format.bytes_per_pixel(),
            endianness: "little",
            depth_scale,
            unit,
            intrinsics,
        }
    }
}

/// Encodes and writes one camera's files of one set; returns (kind, bytes) per file.
pub(super) fn export_job(ctx: &Ctx, job: &Job) -> Result<Vec<(String, u64)>, ExportError> {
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
        if f.contains(&Format::Raw) && selected(kind) {
            let depth_unit = (if kind == "depth" { plan.depth_scale } else { None }, (img.format == PixelFormat::Z16).then_some("device"));
            let side = ctx.raw_sidecar(job, img, kind, (img.width, img.height, img.format, img.step), depth_unit, plan.intrinsics.get(kind.as_str()));
            let name = side.file.clone();
            put("raw", dir.join("raw").join(&name), &img.data)?;
            put("raw-sidecar", dir.join("raw").join(format!("{name}.json")), side.to_json().as_bytes())?;
        }
        match kind.as_str() {
            "color" if f.contains(&Format::Color) && selected(kind) => {
                let path = dir.join("color").join(file_name(cam, "color", job.set, t, "png"));
                let png = encode_png_with(img.rows(), PngKind::Rgb8, ctx.opts.png).map_err(png_err(&path))?;
                put("color", path, &png)?;
            }
            "infra1" | "infra2" if f.contains(&Format::Ir) && selected(kind) => {
                let path = dir.join(kind.as_str()).join(file_name(cam, kind, job.set, t, "png"));
                let png = encode_png_with(img.rows(), PngKind::Gray8, ctx.opts.png).map_err(png_err(&path))?;
                put("ir", path, &png)?;
            }
            "depth" if selected(kind) => {
                if let Some(z) = &depth_m {
                    if f.contains(&Format::Depth) {
                        let path = dir.join("depth").join(file_name(cam, "depth_mm", job.set, t, "png"));
                        let mm: Vec<u16> = z.iter().map(|z| metres_to_mm(*z)).collect();
                        let png = encode_png_u16_with(img.width, img.height, &mm, ctx.opts.png).map_err(png_err(&path))?;
                        put("depth", path, &png)?;
                    }
                    if f.contains(&Format::DepthPreview) {
                        let path = dir.join("depth_preview").join(file_name(cam, "depth_preview", job.set, t, "png"));
                        let png = encode_png_with(ImageRows::packed(img.width, img.height, 3, &depth_preview(z)), PngKind::Rgb8, ctx.opts.png).map_err(png_err(&path))?;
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
            let rgb = rig.color_to_depth(z, c.rows(), &zbuf);
            Some((rig, zbuf, rgb, c))
        }
        _ => None,
    };
    if plan.do_aligned {
        if let Some((rig, zbuf, rgb, _)) = &aligned {
            let t = depth.frame.t_ns;
            let path = dir.join("depth_aligned_to_color").join(file_name(cam, "depth_mm_aligned", job.set, t, "png"));
            let mm: Vec<u16> = zbuf.iter().map(|z| metres_to_mm(*z)).collect();
            let png = encode_png_u16_with(rig.color.width, rig.color.height, &mm, ctx.opts.png).map_err(png_err(&path))?;
            put("aligned", path, &png)?;
            let path = dir.join("color_aligned_to_depth").join(file_name(cam, "color_aligned", job.set, t, "png"));
            let png = encode_png_with(ImageRows::packed(rig.depth.width, rig.depth.height, 3, rgb), PngKind::Rgb8, ctx.opts.png).map_err(png_err(&path))?;
            put("aligned", path, &png)?;
            if f.contains(&Format::Raw) {
                let mm_bytes: Vec<u8> = mm.iter().flat_map(|v| v.to_le_bytes()).collect();
                for (what, w, h, fmt, data, k) in [
                    ("depth_mm_aligned", rig.color.width, rig.color.height, PixelFormat::Z16, &mm_bytes, plan.intrinsics.get("color")),
                    ("color_aligned", rig.depth.width, rig.depth.height, PixelFormat::Rgb8, rgb, plan.intrinsics.get("depth")),
                ] {
                    // Named and described after the depth frame, which set the geometry of both.
                    let z16 = fmt == PixelFormat::Z16;
                    let side = ctx.raw_sidecar(job, depth, what, (w, h, fmt, w * fmt.bytes_per_pixel()), (z16.then_some(0.001), z16.then_some("mm")), k);
                    let name = side.file.clone();
                    let dirname = if fmt == PixelFormat::Z16 { "depth_aligned_to_color" } else { "color_aligned_to_depth" };
                    put("raw", dir.join(dirname).join(&name), data)?;
                    put("raw-sidecar", dir.join(dirname).join(format!("{name}.json")), side.to_json().as_bytes())?;
                }
            }
        }
    }
    if plan.do_ply {
        let rays = plan.depth_rays.as_ref().expect("do_ply implies a depth model");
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
        let pts = depth_points(rays, z);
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
        put("ply", path, &ply::encode_points(&comments, &points))?;
    }
    Ok(written)
}
