//! `sensorbox`: the command line of the sensor box (see README.md, "Command line").

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

use sensorbox::config::{BoxConfig, SimProfile};
use sensorbox::session::inspect::{self, InspectReport};
use sensorbox::session::manifest::{Manifest, MANIFEST_FILE};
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
        #[arg(long, value_enum)]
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
    /// Finish the files of a session whose writer died; exit 3 when something was lost.
    Recover {
        session: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Run the simulated box into a session and show what it recorded.
    Demo {
        #[arg(long, default_value = "out")]
        out: PathBuf,
        #[arg(long, default_value_t = 60.0)]
        duration: f64,
        #[arg(long, value_enum, default_value = "small")]
        profile: SimProfile,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).init();
}

fn main() -> ExitCode {
    init_logging();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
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
        Command::Demo { out, duration, profile, seed } => {
            let mut cfg = BoxConfig::simulated();
            cfg.sim.profile = profile;
            cfg.sim.seed = seed;
            eprintln!("sensorbox demo: simulated vineyard loop, {duration} s, {profile:?} camera profile, seed {seed}");
            let outcome = simrun::run(&SimOptions { out_root: out, name: "demo".into(), duration: Some(duration), config: cfg })?;
            println!("session: {}\n", outcome.session_dir.display());
            let report = inspect_path(&outcome.session_dir)?;
            print_report(&report, false)?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// A session folder (manifest gives nominal rates) or a single MCAP file.
fn inspect_path(path: &Path) -> Result<InspectReport> {
    if path.is_dir() {
        let manifest = Manifest::load(path)?;
        let files = inspect::session_files(path)?;
        let mut report = inspect::inspect_files(&files, &manifest.nominal_rates())?;
        report.session = Some(manifest.session.id.clone());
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
    if !session.join(MANIFEST_FILE).is_file() {
        bail!("{} is not a session: it has no {MANIFEST_FILE}", session.display());
    }
    let reports = recover::recover_session(session).with_context(|| format!("recovering {}", session.display()))?;
    let lost = reports.iter().any(|(_, r)| r.lost_anything());
    // The manifest of a crashed session has no stop time; record what recovery did.
    if let Ok(mut m) = Manifest::load(session) {
        let replaced = reports.iter().filter(|(_, r)| matches!(r.action, recover::RecoverAction::Replaced { .. })).count();
        if replaced > 0 || !m.session.finished {
            let last = reports.iter().filter_map(|(_, r)| r.last_ns).max();
            if m.session.stop_ns.is_none() {
                if let Some(l) = last {
                    m.session.stop_ns = Some(l as i64);
                    m.session.stop_utc = Some(sensorbox::timefmt::iso8601(l as i64));
                }
            }
            m.session.recovered = Some(format!(
                "{replaced} file(s) recovered by sensorbox {}{}",
                env!("CARGO_PKG_VERSION"),
                if lost { "; data lost at the end of unfinished chunks (see recover report)" } else { "" }
            ));
            m.store(session)?;
        }
    }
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
