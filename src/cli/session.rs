//! The commands on recorded sessions: `info`, `recover`, `import-bag`, `import-rosbag`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Result};

use sensorbox::config::BoxConfig;
use sensorbox::session::inspect::{self, InspectReport};
use sensorbox::session::manifest::Manifest;
use sensorbox::session::recover;
use sensorbox::session::scan;

pub(crate) fn import_bag(bags: &[PathBuf], out: &Path, name: &str, config: Option<&Path>) -> Result<ExitCode> {
    let cfg = config.map(BoxConfig::load).transpose()?;
    let outcome = sensorbox::devices::realsense::import_bags(bags, out, name, cfg.as_ref())?;
    for (device, n) in &outcome.samples {
        println!("{device}: {n} samples");
    }
    println!("session: {}", outcome.session_dir.display());
    Ok(ExitCode::SUCCESS)
}

pub(crate) fn import_rosbag(bags: &[PathBuf], out: &Path, name: &str, opts: sensorbox::session::import_ros::ImportOptions) -> Result<ExitCode> {
    let r = sensorbox::session::import_ros::import_rosbags(bags, out, name, &opts)?;
    for (role, t) in &r.imported {
        let others = if t.other_candidates.is_empty() { String::new() } else { format!(" (also of that type: {})", t.other_candidates.join(", ")) };
        println!("{role}: {} ({}, frame {}): {} messages{others}", t.bag_topic, t.datatype, t.frame_id, t.messages);
    }
    for (role, m) in &r.mounts {
        println!("mount of {role}: {} (roll {:.1}, pitch {:.1}, yaw {:.1} deg): {}", m.source, m.roll_deg, m.pitch_deg, m.yaw_deg, m.detail);
    }
    for l in &r.left_out {
        println!("left out: {l}");
    }
    for (topic, u) in &r.undecodable {
        println!("undecodable, left out: {topic}: {} messages (first {})", u.messages, u.first);
    }
    println!("session: {}", r.session_dir.display());
    Ok(ExitCode::SUCCESS)
}

/// A session folder (manifest gives nominal rates) or a single MCAP file.
pub(crate) fn inspect_path(path: &Path) -> Result<InspectReport> {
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

pub(crate) fn print_report(report: &InspectReport, json: bool) -> Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        print!("{}", report.to_text());
    }
    Ok(())
}

pub(crate) fn recover_cmd(session: &Path, json: bool) -> Result<ExitCode> {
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
