//! `sensorbox demo`: the whole system on the simulated box.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Result};

use sensorbox::config::SimProfile;

use super::session::{inspect_path, print_report};

/// The whole system on the simulated box: the daemon is started as a service would be, a
/// recording is started and stopped through its control socket, and the session is summarised.
pub(crate) fn demo(out: PathBuf, duration: f64, profile: SimProfile, seed: u64) -> Result<ExitCode> {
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
    // The map of what was recorded: smoothed fused poses when `sensorbox fuse` has run, else GNSS-only.
    {
        use sensorbox::{mapping::build, reader::poses::PoseSource};
        let poses = if session.join(sensorbox::reader::session::FUSED_TRAJECTORY_FILE).is_file() { PoseSource::Smoothed } else { PoseSource::RtkImu };
        let map_dir = session.join("map");
        let map_report = build::make_map(&session, &map_dir, &build::MapOptions { poses, ..Default::default() }, build::MapFiles::default())?;
        println!("\nmap ({} poses): {} voxels in {} (map.copc.laz, map_rgb.png, map_grvi.png, map_elevation.png)", poses.as_str(), map_report.voxels, map_dir.display());
    }
    Ok(ExitCode::SUCCESS)
}
