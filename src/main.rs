//! `sensorbox`: the command line of the sensor box (see README.md, "Command line").

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};

use sensorbox::config::{BoxConfig, SimProfile};
use sensorbox::session::inspect::{self, InspectReport};
use sensorbox::session::scan;
use sensorbox::session::manifest::Manifest;
use sensorbox::session::recover;
use sensorbox::sim::run::{self as simrun, SimOptions};

#[derive(Parser)]
#[command(name = "sensorbox", version, about = "Acquisition daemon and reader stage of a multi-view RGB-D sensor box")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Record a session with the simulated sensor box (vineyard loop).
    Sim {
        /// Folder in which the session folder `<YYYYmmdd-HHMMSS>-<name>` is created.
        #[arg(long)]
        out: PathBuf,
        /// Seconds to record (default: the whole loop around the row, about 5.5 minutes).
        #[arg(long)]
        duration: Option<f64>,
        #[arg(long)]
        seed: Option<u64>,
        /// Camera profile: full, small or full6.
        #[arg(long)]
        profile: Option<SimProfile>,
        /// Box configuration (default: the built-in config/sim.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value = "sim")]
        name: String,
    },
    /// Per stream: messages, rate, span, gaps, drops, bytes; per file: finished or what was lost.
    Info {
        /// A session folder, or one MCAP file.
        session: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// What is plugged into the box: USB devices, permissions, config match, runtime, clock,
    /// disk; exit 1 when a problem is found (docs/usb.md).
    Doctor {
        /// The config to match (default: /etc/sensorbox/sensorbox.toml when installed).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Read a pasted `lsusb`, `lsusb -v`, `lsusb -t` and/or `dmesg` output instead of this
        /// machine's USB (a remote box).
        #[arg(long)]
        from: Option<PathBuf>,
        /// The user the service runs as, whose access to the device nodes is checked.
        #[arg(long, default_value = sensorbox::doctor::SERVICE_USER)]
        service_user: String,
        #[arg(long)]
        json: bool,
    },
    /// Finish the files of a session whose writer died; exit 3 when something was lost.
    Recover {
        session: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Decode a raw MTi-300 or ZED-F9P capture (or the raw topic of a recording) message by message.
    Decode(DecodeArgs),
    /// The acquisition daemon: opens every configured device, records on command (control socket).
    Daemon {
        /// Box configuration (default: the built-in simulated box, config/sim.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Control socket (overrides the config's [control] socket).
        #[arg(long)]
        socket: Option<PathBuf>,
        /// Where sessions go (overrides the config's data_root).
        #[arg(long)]
        data_root: Option<PathBuf>,
    },
    /// Talk to a running daemon: status, devices, start, stop, split, mark, snapshot, watch.
    Ctl {
        #[arg(long, env = "SENSORBOX_SOCKET", default_value = "/run/sensorbox/control.sock")]
        socket: PathBuf,
        /// Print the daemon's JSON replies as they are.
        #[arg(long, global = true)]
        json: bool,
        #[command(subcommand)]
        command: CtlCommand,
    },
    /// Pose fusion (EIF of IMU, RTK-GPS, T265): writes SESSION/eif.mcap and the localization
    /// report (Table 1 metrics, tracks as TUM/CSV/KML/GeoJSON, plots) into SESSION/fusion.
    Fuse {
        session: PathBuf,
        /// Folder for the report and exchange files (default SESSION/fusion).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print report.json instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Resynchronise a session's image streams on a reference stream's own timestamps; write
    /// sync.csv and sync.json (in SESSION/sync or --out) and print a summary.
    Sync {
        session: PathBuf,
        #[command(flatten)]
        sync: SyncArgs,
        /// Output folder (default SESSION/sync).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Export the synchronised sets: PNG, metric depth, raw with sidecars, aligned, PLY, poses, calibration.
    Export {
        session: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Comma list of color, depth, depth-preview, ir, raw, aligned, pose, ply, calib.
        #[arg(long, default_value = sensorbox::reader::export::Format::DEFAULT)]
        formats: String,
        /// Cameras (cam_left) or streams (cam_left/color) to export (default: all).
        #[arg(long, value_delimiter = ',', num_args = 1..)]
        streams: Vec<String>,
        #[command(flatten)]
        sync: SyncArgs,
        /// Frame of the PLY clouds: camera, sb or world (default: world when a world trajectory
        /// exists, else sb).
        #[arg(long)]
        frame: Option<sensorbox::reader::export::PlyFrame>,
        /// Trajectory for world clouds: eif, ground-truth, ... (default eif, else ground-truth).
        #[arg(long)]
        trajectory: Option<String>,
        /// PNG compression: fast (fdeflate after the Sub filter) or small (zlib level 6 after
        /// adaptive filters: smaller files, several times slower).
        #[arg(long, default_value = "fast")]
        png: sensorbox::reader::export::PngCompression,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        #[arg(long)]
        json: bool,
    },
    /// Turn librealsense .bag recordings (one per camera) into a session, every frame as
    /// recorded (read directly: no librealsense needed).
    ImportBag {
        /// .bag files; each one's file stem names its device (`cam_front.bag` -> `cam_front`).
        #[arg(required = true)]
        bags: Vec<PathBuf>,
        /// Folder in which the session folder `<YYYYmmdd-HHMMSS>-<name>` is created.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "imported")]
        name: String,
        /// Box configuration: devices named as the bags get their mount from it.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// The multi-view map of a session: depth of every camera in `w`, coloured, voxel-merged;
    /// PLY, LAS, optional PCD and top-view renders (RGB, GRVI, elevation). See docs/mapping.md.
    Map(MapArgs),
    /// Mesh a map (PLY): Poisson-disk sampling, normals, Ball Pivoting, colours and texture;
    /// OBJ + MTL + PNG and a PLY mesh, optionally a Gazebo model folder.
    Mesh(MeshArgs),
    /// The reader stage over many sessions: plan (one task per session and stage), run it on
    /// this machine or on Slurm, and see what is done and what failed (docs/batch.md).
    Batch {
        #[command(subcommand)]
        command: BatchCommand,
    },
    /// Run the simulated box through the daemon into a session and show what it recorded.
    Demo {
        #[arg(long, default_value = "out")]
        out: PathBuf,
        #[arg(long, default_value_t = 60.0)]
        duration: f64,
        /// Camera profile: full, small or full6.
        #[arg(long, default_value = "small")]
        profile: SimProfile,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

/// `sensorbox decode`.
#[derive(clap::Args)]
struct DecodeArgs {
    /// Which device's protocol to decode: mti300 (Xsens Xbus) or zed-f9p (UBX, NMEA, RTCM3).
    #[arg(long)]
    device: sensorbox::decode::DecodeDevice,
    /// Raw capture, MCAP file, or session folder.
    file: PathBuf,
    /// One JSON object per message (else one human-readable line per message).
    #[arg(long)]
    json: bool,
    /// Raw topic to read from an MCAP file or session (default: /imu/raw or /gnss/raw).
    #[arg(long)]
    topic: Option<String>,
}

#[derive(clap::Args)]
struct SyncArgs {
    /// Reference stream, as topic or short name (default: cam_front/color).
    #[arg(long)]
    reference: Option<String>,
    /// Matching tolerance in ms for every stream (default: half of each stream's frame period).
    #[arg(long)]
    tolerance: Option<f64>,
    /// Use every N-th reference frame.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    increment: u64,
}

impl SyncArgs {
    fn options(&self, streams: Vec<String>) -> sensorbox::reader::sync::SyncOptions {
        sensorbox::reader::sync::SyncOptions { reference: self.reference.clone(), tolerance_ms: self.tolerance, increment: self.increment as usize, streams }
    }
}

#[derive(clap::Args)]
struct MapArgs {
    session: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// Voxel size, metres (the paper: 0.01).
    #[arg(long, default_value_t = 0.01)]
    voxel: f64,
    /// Camera devices to use (comma list; default all with depth and colour).
    #[arg(long, value_delimiter = ',')]
    cameras: Vec<String>,
    /// Depth range kept, metres, MIN..MAX.
    #[arg(long, default_value = "0.3..3.0")]
    range: String,
    /// Use every N-th depth frame of each camera.
    #[arg(long, default_value_t = 1)]
    every: u32,
    /// Where the box poses come from: eif (the fused trajectory, `sensorbox fuse`), rtk-imu (GNSS
    /// position with IMU orientation) or ground-truth (the simulator's truth).
    #[arg(long, default_value = "eif")]
    poses: sensorbox::reader::poses::PoseSource,
    /// Also write map.pcd (PCL).
    #[arg(long)]
    pcd: bool,
    /// Memory the mapping may use, GiB: beyond it less 1 GiB for buffers, the voxel grid spills
    /// sorted runs into the output folder (more disk traffic, same map).
    #[arg(long, default_value_t = 3.0)]
    max_memory_gb: f64,
}

#[derive(clap::Args)]
struct MeshArgs {
    /// A map PLY (as `sensorbox map` writes).
    map: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// Also write a Gazebo model folder of this name.
    #[arg(long)]
    gazebo: Option<String>,
    /// Poisson-disk sample radius, metres (default: 1.5 x the map's mean point spacing).
    #[arg(long)]
    sample_radius: Option<f64>,
    /// Ball-Pivoting radii, metres, comma list (default: 1.5, 3 and 6 x the sample spacing).
    #[arg(long, value_delimiter = ',')]
    radii: Vec<f64>,
}

#[derive(Subcommand)]
enum BatchCommand {
    /// Find the sessions under ROOTS and write DIR/plan.json: one task per session and stage.
    Plan {
        /// Folders to look for sessions in (folders holding a session.toml), recursively.
        #[arg(required = true)]
        roots: Vec<PathBuf>,
        /// Comma list of fuse, map, export, mesh (default: [batch] stages, else fuse,map).
        #[arg(long, value_delimiter = ',')]
        stages: Vec<String>,
        /// The plan folder (plan.json, task states, logs, summary).
        #[arg(long)]
        out: PathBuf,
        /// A stage's options, as on its command line: map="--voxel 0.02" (over [batch.map] args).
        #[arg(long = "stage-args", value_name = "STAGE=OPTIONS")]
        stage_args: Vec<String>,
        /// A file with a [batch] section (stages, per-stage args/mem_gb/cpus, [batch.slurm]).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Recover unfinished sessions first (default: skip them, with the reason).
        #[arg(long)]
        recover: bool,
        /// The sensorbox the tasks run (default: this one); on a cluster, one on the shared file system.
        #[arg(long)]
        sensorbox: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Run the tasks that are not up to date; a failed task stops only those that depend on it.
    Run {
        plan: PathBuf,
        #[arg(long, value_enum, default_value = "local")]
        runner: Runner,
        /// local: cores to fill (default: all).
        #[arg(long)]
        cores: Option<usize>,
        /// local: memory to fill, GiB (default: what is available).
        #[arg(long)]
        mem_gb: Option<f64>,
        /// slurm: partition (over [batch.slurm]).
        #[arg(long)]
        partition: Option<String>,
        /// slurm: account (over [batch.slurm]).
        #[arg(long)]
        account: Option<String>,
        /// slurm: time limit per task, as sbatch takes it (over [batch.slurm]).
        #[arg(long)]
        time: Option<String>,
        /// slurm: seconds between looks at the queue.
        #[arg(long, default_value_t = 5.0)]
        poll_seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Each task's state (pending, running, done, failed, skipped) and the season summary.
    Status {
        plan: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Per session: APE / sigma_U and RTK share (fuse), voxels (map), bytes, failures; also
    /// written to DIR/summary.md and DIR/summary.json.
    Summary {
        plan: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Run one task of a plan (what each Slurm array element runs).
    #[command(hide = true)]
    Exec {
        plan: PathBuf,
        #[arg(long)]
        task: Option<String>,
        #[arg(long)]
        stage: Option<String>,
        #[arg(long, default_value_t = 0)]
        index_offset: usize,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Runner {
    Local,
    Slurm,
}

#[derive(Subcommand)]
enum CtlCommand {
    /// Per device: state, rate, last-sample age, drops, queue, RTK state.
    Status,
    /// Models, serials, firmware and streams of the devices.
    Devices,
    /// The sessions under the data root: size, duration, finished.
    Sessions,
    /// Start a recording. Devices not streaming yet join it when they open (the reply names them).
    Start {
        #[arg(long, default_value = "session")]
        name: String,
        #[arg(long, default_value = "")]
        notes: String,
        /// Wait up to SECONDS until every configured device streams, then start; if one still
        /// does not, start nothing, name it and exit 1.
        #[arg(long, value_name = "SECONDS")]
        wait_ready: Option<f64>,
    },
    /// Stop the recording (files finished).
    Stop,
    /// Continue every device in a new file, without a gap.
    Split,
    /// Write a labelled event into the session.
    Mark { text: String },
    /// Save the newest images (colour, metric depth, IR), pose and fix.
    Snapshot {
        #[arg(long)]
        dir: Option<String>,
    },
    /// Print events as they happen (recording started/stopped, split, device lost/back, drops, disk low).
    Watch,
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    // Under systemd, stderr goes to the journal, which stamps lines itself: no colours, no time.
    if std::env::var_os("JOURNAL_STREAM").is_some() {
        tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).with_ansi(false).without_time().init();
    } else {
        tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).init();
    }
}

fn main() -> ExitCode {
    init_logging();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_text(&e));
            ExitCode::from(1)
        }
    }
}

/// The error and its causes, each cause once: the library errors already name their source in
/// their own message ("{path}: {source}"), and `{:#}` would print it a second time.
fn error_text(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    out
}

fn load_config(path: Option<&Path>) -> Result<BoxConfig> {
    match path {
        Some(p) => Ok(BoxConfig::load(p)?),
        None => Ok(BoxConfig::simulated()),
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Sim { out, duration, seed, profile, config, name } => {
            let mut cfg = load_config(config.as_deref())?;
            if let Some(s) = seed {
                cfg.sim.seed = s;
            }
            if let Some(p) = profile {
                cfg.sim.profile = p;
            }
            let outcome = simrun::run(&SimOptions { out_root: out, name, duration, config: cfg })?;
            println!("session: {}", outcome.session_dir.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Info { session, json } => {
            let report = inspect_path(&session)?;
            print_report(&report, json)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Recover { session, json } => recover_cmd(&session, json),
        Command::Doctor { config, from, service_user, json } => doctor_cmd(config, from, service_user, json),
        Command::Daemon { config, socket, data_root } => {
            Ok(ExitCode::from(sensorbox::daemon::service::run(config.as_deref(), socket, data_root) as u8))
        }
        Command::Ctl { socket, json, command } => Ok(ctl_cmd(&socket, json, command)),
        Command::Decode(a) => sensorbox::decode::run(&sensorbox::decode::DecodeOptions { device: a.device, file: a.file, json: a.json, topic: a.topic }),
        Command::Fuse { session, out, json } => fuse_cmd(&session, out, json),
        Command::Demo { out, duration, profile, seed } => demo(out, duration, profile, seed),
        Command::Sync { session, sync, out, json } => sync_cmd(&session, &sync, out, json),
        Command::Export { session, out, formats, streams, sync, frame, trajectory, png, threads, json } => {
            export_cmd(&session, out, &formats, streams, &sync, frame, trajectory, png, threads, json)
        }
        Command::ImportBag { bags, out, name, config } => import_bag(&bags, &out, &name, config.as_deref()),
        Command::Map(args) => map_cmd(&args),
        Command::Mesh(args) => mesh_cmd(&args),
        Command::Batch { command } => batch_cmd(command),
    }
}

fn doctor_cmd(config: Option<PathBuf>, from: Option<PathBuf>, service_user: String, json: bool) -> Result<ExitCode> {
    let report = match sensorbox::doctor::run(&sensorbox::doctor::Options { config, from, service_user }) {
        Ok(r) => r,
        Err(e) => {
            // The check itself could not run: 2, as the daemon's invalid config.
            eprintln!("error: {}", error_text(&e.into()));
            return Ok(ExitCode::from(2));
        }
    };
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", sensorbox::doctor::render(&report));
    }
    Ok(ExitCode::from(report.exit_code()))
}

fn batch_cmd(command: BatchCommand) -> Result<ExitCode> {
    use sensorbox::batch::{self, config, local, slurm, state, Plan, PlanOptions, Stage};
    match command {
        BatchCommand::Plan { roots, stages, out, stage_args, config: config_path, recover, sensorbox, json } => {
            let cfg = config_path.as_deref().map(batch::BatchConfig::load).transpose()?.unwrap_or_default();
            let stages = stages.iter().filter(|s| !s.trim().is_empty()).map(|s| Stage::parse(s)).collect::<Result<Vec<_>, _>>()?;
            let opts = PlanOptions { roots, stages, stage_args: config::parse_stage_args(&stage_args)?, config: cfg, recover, sensorbox, ..Default::default() };
            let plan = batch::plan::plan(&opts)?;
            // Stage options are checked here, where the stages' command lines are defined.
            for &st in &plan.stages {
                if let Some(t) = plan.tasks.iter().find(|t| t.stage == st) {
                    let mut argv = vec!["sensorbox".to_string()];
                    argv.extend(t.argv[1..].iter().cloned());
                    if let Err(e) = Cli::try_parse_from(&argv) {
                        let first = e.to_string().lines().next().unwrap_or_default().trim_start_matches("error: ").to_string();
                        bail!("options of {}: {first}", st.as_str());
                    }
                }
            }
            batch::plan::write_plan(&plan, &out)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&plan)?);
            } else {
                for s in plan.sessions.iter().filter(|s| s.skipped.is_some()) {
                    println!("skipped {}: {}", s.name, s.skipped.as_deref().unwrap_or_default());
                }
                let done = plan.tasks.iter().filter(|t| t.done).count();
                println!("{} sessions, {} tasks ({} up to date): {}", plan.sessions.len(), plan.tasks.len(), done, out.join(batch::plan::PLAN_FILE).display());
            }
            Ok(ExitCode::SUCCESS)
        }
        BatchCommand::Run { plan: plan_path, runner, cores, mem_gb, partition, account, time, poll_seconds, json } => {
            let plan = Plan::load(&plan_path)?;
            batch::catch_interrupts();
            let dir = plan_path.parent().unwrap_or(Path::new("."));
            let report = match runner {
                Runner::Local => local::run(&plan, dir, &local::LocalOptions { cores, mem_mb: mem_gb.map(|g| (g * 1024.0) as u64) })?,
                Runner::Slurm => {
                    if !(poll_seconds > 0.0) {
                        bail!("--poll-seconds {poll_seconds}: must be positive");
                    }
                    let slurm_opts = batch::SlurmOptions { partition, account, time, extra: Vec::new() };
                    slurm::run(&plan, &plan_path, &slurm::SlurmRunOptions { slurm: slurm_opts, poll: std::time::Duration::from_secs_f64(poll_seconds), max_array_size: None })?
                }
            };
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!(
                    "{} ran, {} up to date, {} failed, {} skipped in {:.1} s; status: sensorbox batch status {}",
                    report.ran, report.up_to_date, report.failed, report.skipped, report.seconds, plan_path.display()
                );
            }
            Ok(if report.failed > 0 || batch::interrupted() { ExitCode::from(4) } else { ExitCode::SUCCESS })
        }
        BatchCommand::Status { plan: plan_path, json } => {
            let plan = Plan::load(&plan_path)?;
            let dir = plan_path.parent().unwrap_or(Path::new("."));
            let status = state::status(&plan, dir);
            let rows = state::summary(&plan, &status);
            if json {
                println!("{}", serde_json::to_string_pretty(&status)?);
            } else {
                print!("{}\n{}", status.to_text(), state::summary_markdown(&rows));
            }
            Ok(ExitCode::SUCCESS)
        }
        BatchCommand::Summary { plan: plan_path, json } => {
            let plan = Plan::load(&plan_path)?;
            let dir = plan_path.parent().unwrap_or(Path::new("."));
            let rows = state::write_summary(&plan, dir, &state::status(&plan, dir))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "sessions": rows }))?);
            } else {
                print!("{}", state::summary_markdown(&rows));
            }
            Ok(ExitCode::SUCCESS)
        }
        BatchCommand::Exec { plan, task, stage, index_offset } => {
            let stage = stage.as_deref().map(Stage::parse).transpose()?;
            let code = slurm::exec_element(&plan, task.as_deref(), stage, index_offset)?;
            Ok(ExitCode::from(code.clamp(0, 255) as u8))
        }
    }
}
fn parse_range(s: &str) -> Result<(f64, f64)> {
    let (a, b) = s.split_once("..").ok_or_else(|| anyhow::anyhow!("--range {s:?}: expected MIN..MAX in metres"))?;
    let p = |x: &str| x.trim().parse::<f64>().map_err(|_| anyhow::anyhow!("--range {s:?}: {x:?} is not a number"));
    Ok((p(a)?, p(b)?))
}

fn map_cmd(a: &MapArgs) -> Result<ExitCode> {
    use sensorbox::mapping::build::{grid_budget_for, make_map, MapOptions};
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
    let report = make_map(&a.session, &a.out, &opts, a.pcd)?;
    let spilled = if report.spill_runs > 0 { format!(", the grid spilled {} runs ({:.1} GB)", report.spill_runs, report.spill_bytes as f64 / 1e9) } else { String::new() };
    println!("map: {} voxels from {} points ({} poses) in {}{spilled}", report.voxels, report.points_in, report.poses, a.out.display());
    Ok(ExitCode::SUCCESS)
}

fn mesh_cmd(a: &MeshArgs) -> Result<ExitCode> {
    use sensorbox::mapping::mesh_export::{mesh_map, write_gazebo_model, write_mesh_files, MeshOptions};
    let opts = MeshOptions { sample_radius: a.sample_radius, radii: a.radii.clone(), gazebo: a.gazebo.clone() };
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


fn sync_cmd(session: &Path, args: &SyncArgs, out: Option<PathBuf>, json: bool) -> Result<ExitCode> {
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
fn reading_spinner(session: &Path) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let s = indicatif::ProgressBar::new_spinner().with_message(format!("reading {}", session.display()));
    s.enable_steady_tick(std::time::Duration::from_millis(120));
    s
}

#[allow(clippy::too_many_arguments)]
fn export_cmd(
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

fn import_bag(bags: &[PathBuf], out: &Path, name: &str, config: Option<&Path>) -> Result<ExitCode> {
    let cfg = config.map(BoxConfig::load).transpose()?;
    let outcome = sensorbox::devices::realsense::import_bags(bags, out, name, cfg.as_ref())?;
    for (device, n) in &outcome.samples {
        println!("{device}: {n} samples");
    }
    println!("session: {}", outcome.session_dir.display());
    Ok(ExitCode::SUCCESS)
}

/// A session folder (manifest gives nominal rates) or a single MCAP file.
fn inspect_path(path: &Path) -> Result<InspectReport> {
    if path.is_dir() {
        let manifest = Manifest::load(path)?;
        let files = scan::session_files(path)?;
        let mut report = inspect::inspect_files(&files, &manifest.nominal_rates())?;
        report.session = Some(manifest.session.id.clone());
        report.links = manifest.devices.iter().filter_map(|(name, d)| d.link.clone().map(|l| (name.clone(), l))).collect();
        Ok(report)
    } else if path.is_file() {
        Ok(inspect::inspect_files(&[path.to_path_buf()], &Default::default())?)
    } else {
        bail!("{}: no such session folder or MCAP file", path.display())
    }
}

fn print_report(report: &InspectReport, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        print!("{}", report.to_text());
    }
    Ok(())
}

fn recover_cmd(session: &Path, json: bool) -> Result<ExitCode> {
    let (reports, lost) = sensorbox::session::recording::recover_session_and_manifest(session)
        .map_err(|e| anyhow::anyhow!("recovering {}: {e}", session.display()))?;
    if json {
        let v: Vec<_> = reports.iter().map(|(_, r)| r).collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for (path, r) in &reports {
            let what = match &r.action {
                recover::RecoverAction::LeftAlone => "finished already, left alone".to_string(),
                recover::RecoverAction::Written => format!("written to {}", r.dst),
                recover::RecoverAction::Replaced { original_kept_as } => format!("recovered (original kept as {original_kept_as})"),
            };
            println!("{}: {what}; {} messages over {:.1} s kept", path.display(), r.messages_kept, r.span_s);
            if r.lost_anything() {
                println!("  lost: {} bytes, {} messages known{}", r.bytes_lost, r.messages_lost,
                    r.loss.as_ref().map(|l| format!(" ({})", l.reason)).unwrap_or_default());
            }
        }
    }
    Ok(if lost { ExitCode::from(3) } else { ExitCode::SUCCESS })
}

fn ctl_cmd(socket: &Path, json: bool, command: CtlCommand) -> ExitCode {
    use sensorbox::ctl;
    use serde_json::json;
    let req = match &command {
        CtlCommand::Status => json!({"cmd": "status"}),
        CtlCommand::Devices => json!({"cmd": "devices"}),
        CtlCommand::Sessions => json!({"cmd": "sessions"}),
        CtlCommand::Start { name, notes, wait_ready } => json!({"cmd": "start", "name": name, "notes": notes, "wait_ready_s": wait_ready}),
        CtlCommand::Stop => json!({"cmd": "stop"}),
        CtlCommand::Split => json!({"cmd": "split"}),
        CtlCommand::Mark { text } => json!({"cmd": "mark", "text": text}),
        CtlCommand::Snapshot { dir } => json!({"cmd": "snapshot", "dir": dir}),
        CtlCommand::Watch => {
            let r = ctl::watch(socket, |v| {
                println!("{}", if json { v.to_string() } else { ctl::render(v) });
                true
            });
            return match r {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("error: {e}");
                    ExitCode::from(ctl::EXIT_NO_CONNECTION as u8)
                }
            };
        }
    };
    match ctl::request(socket, &req) {
        Ok(reply) => {
            println!("{}", if json { serde_json::to_string_pretty(&reply).unwrap() } else { ctl::render(&reply) });
            if reply["class"] == "ERROR" {
                ExitCode::from(ctl::EXIT_ERROR_REPLY as u8)
            } else {
                ExitCode::SUCCESS
            }
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(ctl::EXIT_NO_CONNECTION as u8)
        }
    }
}

fn fuse_cmd(session: &Path, out: Option<PathBuf>, json: bool) -> Result<ExitCode> {
    let opts = sensorbox::fusion::FuseOptions { out, ..Default::default() };
    let r = sensorbox::fusion::fuse(session, &opts)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r.report)?);
    } else {
        print!("{}", r.report.table());
        println!("\nfused trajectory: {}\nreport: {}", r.mcap.display(), r.out_dir.join("report.md").display());
    }
    Ok(ExitCode::SUCCESS)
}

/// The whole system on the simulated box: the daemon is started as a service would be, a
/// recording is started and stopped through its control socket, and the session is summarised.
fn demo(out: PathBuf, duration: f64, profile: SimProfile, seed: u64) -> Result<ExitCode> {
    use sensorbox::ctl;
    use serde_json::json;
    use std::time::{Duration, Instant};
    if !(duration > 0.0) {
        bail!("--duration {duration}: must be positive");
    }
    std::fs::create_dir_all(&out)?;
    let out = out.canonicalize()?;
    let socket = out.join("demo.sock");
    let mut cfg_text = sensorbox::config::SIM_CONFIG.to_string();
    cfg_text = cfg_text.replace("profile = \"small\"", &format!("profile = \"{}\"", profile.as_str()));
    cfg_text = cfg_text.replace("seed = 1\n", &format!("seed = {seed}\n"));
    let cfg_path = out.join("demo-config.toml");
    std::fs::write(&cfg_path, cfg_text)?;
    eprintln!("sensorbox demo: starting the daemon on the simulated box ({profile:?} camera profile, seed {seed})");
    let exe = std::env::current_exe()?;
    let mut child = std::process::Command::new(exe)
        .arg("daemon").arg("--config").arg(&cfg_path).arg("--socket").arg(&socket).arg("--data-root").arg(&out)
        .spawn()?;
    let result = (|| -> Result<PathBuf> {
        let t0 = Instant::now();
        // Ready when every device streams.
        loop {
            if let Ok(s) = ctl::request(&socket, &json!({"cmd": "status"})) {
                let devices = s["devices"].as_array().cloned().unwrap_or_default();
                if !devices.is_empty() && devices.iter().all(|d| d["state"] == "streaming" && d["streams"].as_array().is_some_and(|a| !a.is_empty())) {
                    break;
                }
            }
            if let Some(st) = child.try_wait()? {
                bail!("the daemon exited early ({st})");
            }
            if t0.elapsed() > Duration::from_secs(120) {
                bail!("the simulated devices did not start within 120 s");
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        let started = ctl::request(&socket, &json!({"cmd": "start", "name": "demo", "notes": "sensorbox demo on the simulated box"})).map_err(anyhow::Error::msg)?;
        if started["class"] != "ACK" {
            bail!("start refused: {}", started["message"]);
        }
        eprintln!("recording {} for {duration} s (real time)...", started["session"].as_str().unwrap_or("?"));
        std::thread::sleep(Duration::from_secs_f64(duration / 2.0));
        ctl::request(&socket, &json!({"cmd": "mark", "text": "half way"})).map_err(anyhow::Error::msg)?;
        std::thread::sleep(Duration::from_secs_f64(duration / 2.0));
        let status = ctl::request(&socket, &json!({"cmd": "status"})).map_err(anyhow::Error::msg)?;
        eprint!("{}", ctl::render(&status));
        let stopped = ctl::request(&socket, &json!({"cmd": "stop"})).map_err(anyhow::Error::msg)?;
        if stopped["class"] != "ACK" {
            bail!("stop refused: {}", stopped["message"]);
        }
        Ok(PathBuf::from(stopped["dir"].as_str().unwrap_or_default()))
    })();
    // SIGTERM: the daemon finishes whatever is open and exits.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let _ = child.wait();
    let session = result?;
    println!("session: {}\n", session.display());
    let report = inspect_path(&session)?;
    print_report(&report, false)?;
    // The reader stage on what was recorded: pose fusion and its report.
    let fused = sensorbox::fusion::fuse(&session, &sensorbox::fusion::FuseOptions::default())?;
    println!("\nlocalization (sensorbox fuse):\n{}", fused.report.table());
    println!("report: {}", fused.out_dir.join("report.md").display());
    // The map of what was recorded: fused poses when `sensorbox fuse` has run, else GNSS-only.
    {
        use sensorbox::{mapping::build, reader::poses::PoseSource};
        let poses = if session.join(sensorbox::reader::session::FUSED_TRAJECTORY_FILE).is_file() { PoseSource::Eif } else { PoseSource::RtkImu };
        let map_dir = session.join("map");
        let map_report = build::make_map(&session, &map_dir, &build::MapOptions { poses, ..Default::default() }, false)?;
        println!("\nmap ({} poses): {} voxels in {} (map.ply, map.las, map_rgb.png, map_grvi.png, map_elevation.png)", poses.as_str(), map_report.voxels, map_dir.display());
    }
    Ok(ExitCode::SUCCESS)
}
