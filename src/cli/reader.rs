//! The reader stage's commands: `sync`, `export`, `fuse`, `map`, `mesh`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Result};

use crate::{MapArgs, MeshArgs, SyncArgs};

pub(crate) fn parse_range(s: &str) -> Result<(f64, f64)> {
    let (a, b) = s.split_once("..").ok_or_else(|| anyhow::anyhow!("--range {s:?}: expected MIN..MAX in metres"))?;
    let p = |x: &str| x.trim().parse::<f64>().map_err(|_| anyhow::anyhow!("--range {s:?}: {x:?} is not a number"));
    Ok((p(a)?, p(b)?))
}

pub(crate) fn map_cmd(a: &MapArgs) -> Result<ExitCode> {
    use sensorbox::mapping::build::{grid_budget_for, make_map, MapFiles, MapOptions};
    let (min_range_m, max_range_m) = parse_range(&a.range)?;
    if !(a.max_memory_gb.is_finite() && a.max_memory_gb > 0.0) {
        bail!("--max-memory-gb {}: must be positive", a.max_memory_gb);
    }
    if a.every == 0 {
        bail!("--every 0: must be at least 1");
    }
    let opts = MapOptions {
        voxel_m: a.voxel,
        cameras: a.cameras.clone(),
        min_range_m,
        max_range_m,
        every: a.every,
        poses: a.poses,
        memory_budget: grid_budget_for((a.max_memory_gb * (1u64 << 30) as f64) as usize),
        ..MapOptions::default()
    };
    let report = make_map(&a.session, &a.out, &opts, MapFiles { las: a.las, ply: a.ply, pcd: a.pcd })?;
    let spilled = if report.spill_runs > 0 { format!(", the grid spilled {} runs ({:.1} GB)", report.spill_runs, report.spill_bytes as f64 / 1e9) } else { String::new() };
    println!("map: {} voxels from {} points ({} poses) in {}{spilled}", report.voxels, report.points_in, report.poses, a.out.display());
    Ok(ExitCode::SUCCESS)
}

pub(crate) fn mesh_cmd(a: &MeshArgs) -> Result<ExitCode> {
    use sensorbox::mapping::mesh_export::{mesh_map, write_gazebo_model, write_mesh_files, MeshOptions};
    let opts = MeshOptions { sample_radius: a.sample_radius, radii: a.radii.clone(), gazebo: a.gazebo.clone(), tile_m: a.tile_size };
    let (mesh, mut report) = mesh_map(&a.map, &opts)?;
    report.outputs = write_mesh_files(&a.out, "mesh", &mesh)?;
    if let Some(name) = &a.gazebo {
        // Collision: about ten sample spacings a cell (a few percent of the triangles).
        let (dir, n) = write_gazebo_model(&a.out, name, &mesh, (report.sample_radius_m * 10.0).max(0.05))?;
        report.collision_triangles = n;
        report.outputs.push(format!("{}/", dir.file_name().unwrap_or_default().to_string_lossy()));
    }
    std::fs::write(a.out.join("mesh.json"), serde_json::to_string_pretty(&report)?)?;
    println!("mesh: {} triangles on {} of {} samples (area {:.2} m2) in {}", report.triangles, report.vertices_used, report.samples, report.area_m2, a.out.display());
    Ok(ExitCode::SUCCESS)
}


pub(crate) fn sync_cmd(session: &Path, args: &SyncArgs, out: Option<PathBuf>, json: bool) -> Result<ExitCode> {
    use sensorbox::reader::{session::SessionReader, sync};
    let reader = SessionReader::open(session)?;
    let spinner = reading_spinner(session);
    let result = sync::synchronise(&reader, &args.options(Vec::new()));
    spinner.finish_and_clear();
    let result = result?;
    let summary = result.write(&out.unwrap_or_else(|| session.join("sync")))?;
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print!("{}", summary.to_text());
    }
    Ok(ExitCode::SUCCESS)
}

/// A spinner on stderr while a session's timestamps are read (hidden when stderr is not a terminal).
pub(crate) fn reading_spinner(session: &Path) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let s = indicatif::ProgressBar::new_spinner().with_message(format!("reading {}", session.display()));
    s.enable_steady_tick(std::time::Duration::from_millis(120));
    s
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn export_cmd(
    session: &Path,
    out: PathBuf,
    formats: &str,
    streams: Vec<String>,
    args: &SyncArgs,
    frame: Option<sensorbox::reader::export::PlyFrame>,
    trajectory: Option<String>,
    png: sensorbox::reader::export::PngCompression,
    threads: Option<usize>,
    json: bool,
) -> Result<ExitCode> {
    use sensorbox::reader::{export, session::SessionReader, sync};
    use std::io::IsTerminal;
    let formats = export::Format::parse_list(formats)?;
    if let Some(n) = threads {
        rayon::ThreadPoolBuilder::new().num_threads(n.max(1)).build_global()?;
    }
    let reader = SessionReader::open(session)?;
    // Sync every stream the session has: the selection only limits what is written.
    let spinner = reading_spinner(session);
    let result = sync::synchronise(&reader, &args.options(Vec::new()));
    spinner.finish_and_clear();
    let result = result?;
    let opts = export::ExportOptions { out, formats, streams, ply_frame: frame, trajectory, png, progress: std::io::stderr().is_terminal() };
    let report = export::export(&reader, &result, &opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.to_text());
    }
    Ok(ExitCode::SUCCESS)
}

pub(crate) fn fuse_cmd(session: &Path, out: Option<PathBuf>, config: Option<&Path>, json: bool) -> Result<ExitCode> {
    let opts = sensorbox::fusion::FuseOptions::with_config(out, config)?;
    let r = sensorbox::fusion::fuse(session, &opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r.report)?);
    } else {
        print!("{}", r.report.table());
        println!("\nfused trajectory: {}\nreport: {}", r.mcap.display(), r.out_dir.join("report.md").display());
    }
    Ok(ExitCode::SUCCESS)
}
