//! `sensorbox`: the command line of the sensor box (see README.md, "Command line"). Here the
//! arguments (clap) and the dispatch; in `cli/` the subcommands' bodies.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

mod cli;

use cli::batch::{batch_cmd, BatchCommand};
use cli::ctl::{ctl_cmd, CtlCommand};
use cli::demo::demo;
use cli::reader::{export_cmd, fuse_cmd, map_cmd, mesh_cmd, sync_cmd};
use cli::session::{import_bag, import_rosbag, inspect_path, print_report, recover_cmd};

use sensorbox::config::{BoxConfig, SimProfile};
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
    /// Pose fusion (EIF of IMU, RTK-GPS, T265) and the offline RTS smoother over it: writes
    /// SESSION/eif.mcap (/eif/odom causal, /smoothed/odom smoothed) and the localization report
    /// (Table 1 metrics, tracks as TUM/CSV/KML/GeoJSON, plots) into SESSION/fusion.
    Fuse {
        session: PathBuf,
        /// Folder for the report and exchange files (default SESSION/fusion).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The filter's noise and correlation parameters: the `[fusion]` section of this TOML
        /// file (keys not given keep their defaults; every key: config/fusion.toml). Default:
        /// the built-in parameters (docs/fusion.md gives their sources).
        #[arg(long)]
        config: Option<PathBuf>,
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
        /// Trajectory for world clouds: smoothed, eif, ground-truth, ... (default smoothed, else
        /// eif for a session fused before the smoother, else ground-truth).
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
    /// Turn ROS 1 (.bag) or ROS 2 (.mcap, .db3, rosbag2 folder) recordings of sensor_msgs/Imu,
    /// sensor_msgs/NavSatFix and nav_msgs/Odometry into a session for `fuse` (topics found by
    /// type unless given; mounts from /tf_static, else the IMU's estimated; what was done in
    /// SESSION/import.json).
    ImportRosbag {
        /// Recordings (a role found in an earlier one is not taken again).
        #[arg(required = true)]
        bags: Vec<PathBuf>,
        /// Folder in which the session folder `<YYYYmmdd-HHMMSS>-<name>` is created.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "rosbag")]
        name: String,
        /// The sensor_msgs/Imu topic (default: the one with most messages).
        #[arg(long)]
        imu: Option<String>,
        /// The sensor_msgs/NavSatFix topic.
        #[arg(long)]
        fix: Option<String>,
        /// The nav_msgs/Odometry topic (relative odometry: wheel or visual).
        #[arg(long)]
        odom: Option<String>,
        /// The vehicle frame that becomes `sb` (default: the odometry's child frame, else
        /// base_link).
        #[arg(long)]
        base_frame: Option<String>,
        /// A mount by hand, winning over the recording's transforms and the estimate:
        /// ROLE=X,Y,Z,ROLL,PITCH,YAW (role imu, gnss or odom; metres, degrees; repeatable).
        #[arg(long = "mount", value_parser = sensorbox::session::import_ros::parse_mount)]
        mounts: Vec<(String, sensorbox::geom::Pose)>,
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
    /// Where the box poses come from: smoothed (the RTS-smoothed fused trajectory, `sensorbox
    /// fuse`; a session fused before the smoother falls back to eif, said in a log line), eif
    /// (the causal fused trajectory, the paper's filter), rtk-imu (GNSS position with IMU
    /// orientation) or ground-truth (the simulator's truth).
    #[arg(long, default_value = "smoothed")]
    poses: sensorbox::reader::poses::PoseSource,
    /// Also write map.las (plain LAS 1.4, the points of map.copc.laz uncompressed, ~4x its size).
    #[arg(long)]
    las: bool,
    /// Also write map.ply (ENU about the origin, binary).
    #[arg(long)]
    ply: bool,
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
    /// A map as `sensorbox map` writes it: map.copc.laz (or map.las, map.ply); any COPC, LAZ,
    /// LAS or PLY point cloud.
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
    /// Tiles meshed independently (in parallel), side in metres (default 4): smaller tiles
    /// hold less memory each and add more seam work.
    #[arg(long)]
    tile_size: Option<f64>,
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
        Command::Fuse { session, out, config, json } => fuse_cmd(&session, out, config.as_deref(), json),
        Command::Demo { out, duration, profile, seed } => demo(out, duration, profile, seed),
        Command::Sync { session, sync, out, json } => sync_cmd(&session, &sync, out, json),
        Command::Export { session, out, formats, streams, sync, frame, trajectory, png, threads, json } => {
            export_cmd(&session, out, &formats, streams, &sync, frame, trajectory, png, threads, json)
        }
        Command::ImportBag { bags, out, name, config } => import_bag(&bags, &out, &name, config.as_deref()),
        Command::ImportRosbag { bags, out, name, imu, fix, odom, base_frame, mounts } => {
            use sensorbox::session::import_ros::{ImportOptions, TopicChoice};
            import_rosbag(&bags, &out, &name, ImportOptions { topics: TopicChoice { imu, fix, odometry: odom }, base_frame, mounts: mounts.into_iter().collect() })
        }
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
