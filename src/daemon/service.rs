//! `sensorbox daemon`: the service's main loop around [`Daemon`].

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tracing::{error, info};

use super::console;
use super::control;
use super::core::Daemon;
use super::notify;
use crate::config::BoxConfig;

/// Exit statuses: 0 after a clean stop, 1 when the daemon could not run, 2 for a bad config.
pub fn run(config_path: Option<&Path>, socket: Option<PathBuf>, data_root: Option<PathBuf>) -> i32 {
    let (config, shown) = match config_path {
        Some(p) => match BoxConfig::load(p) {
            Ok(c) => (c, p.display().to_string()),
            Err(e) => {
                eprintln!("error: {e}");
                return 2;
            }
        },
        None => (BoxConfig::simulated(), "config/sim.toml (built in)".to_string()),
    };
    notify::install_signal_handlers();
    let socket = socket.unwrap_or_else(|| config.control.socket.clone());
    let root = data_root.unwrap_or_else(|| config.data_root.clone());
    info!(config = shown, socket = %socket.display(), data_root = %root.display(), devices = config.devices.len(), "sensorbox daemon starting");
    let listener = match control::bind(&socket) {
        Ok(l) => l,
        Err(e) => {
            error!("{e}");
            return 1;
        }
    };
    let daemon = match Daemon::start(config, &shown, root) {
        Ok(d) => d,
        Err(e) => {
            error!("{e}");
            return 1;
        }
    };
    let d = daemon.clone();
    std::thread::Builder::new().name("control".into()).spawn(move || control::serve(listener, d)).expect("spawn control");
    start_viewers(&daemon);

    // READY once every device has opened (or failed to): "devices are open".
    let t0 = Instant::now();
    while !daemon.devices_settled() && t0.elapsed() < Duration::from_secs(30) && !notify::stop_requested() {
        std::thread::sleep(Duration::from_millis(50));
    }
    notify::notify("READY=1");
    info!(socket = %socket.display(), "ready");
    main_loop(&daemon);

    notify::notify("STOPPING=1");
    let code = if daemon.is_recording() {
        match daemon.stop_recording("daemon stopping") {
            Ok(_) => 0,
            Err(e) => {
                error!("finishing the recording: {e}");
                1
            }
        }
    } else {
        0
    };
    let _ = std::fs::remove_file(&socket);
    info!("sensorbox daemon stopped");
    code
}

/// The web console and (feature `foxglove`) the Foxglove server. Either failing to bind is
/// logged and the daemon records without it: a viewer is never a reason not to record.
fn start_viewers(daemon: &Arc<Daemon>) {
    let c = &daemon.config.console;
    if c.enabled {
        match c.bind_addr().map_err(|e| e.to_string()).and_then(|a| console::bind(a).map_err(|e| e.to_string())) {
            Ok(listener) => {
                let addr = listener.local_addr().map(|a| a.to_string()).unwrap_or_default();
                info!(addr, token = c.token.is_some(), open_views = c.open_views, "web console at http://{addr}/");
                let d = daemon.clone();
                std::thread::Builder::new().name("console".into()).spawn(move || console::serve(listener, d)).expect("spawn console");
            }
            Err(e) => error!("{e}; the daemon runs without its web console"),
        }
    }
    match c.foxglove_addr() {
        Ok(None) => {}
        #[cfg(feature = "foxglove")]
        Ok(Some(addr)) => match super::foxglove::start(addr, daemon.clone()) {
            Ok(bound) => info!(addr = %bound, "Foxglove WebSocket server at ws://{bound}/ (foxglove.websocket.v1)"),
            Err(e) => error!("{e}; the daemon runs without its Foxglove server"),
        },
        #[cfg(not(feature = "foxglove"))]
        Ok(Some(addr)) => tracing::debug!(%addr, "console.foxglove_bind is set, but this build has no `foxglove` feature: no Foxglove server"),
        Err(e) => error!("{e}"),
    }
}

fn main_loop(daemon: &Arc<Daemon>) {
    let watchdog = notify::watchdog_interval();
    let mut last_tick = Instant::now() - Duration::from_secs(10);
    let mut last_watchdog = Instant::now();
    while !notify::stop_requested() {
        std::thread::sleep(Duration::from_millis(100));
        if last_tick.elapsed() >= Duration::from_secs(1) {
            last_tick = Instant::now();
            daemon.check_disk();
            notify::notify(&format!("STATUS={}", daemon.status_line()));
        }
        if let Some(iv) = watchdog {
            // Pet the watchdog only while every writer thread is looping: a stalled writer
            // stops the petting and systemd restarts the service.
            if last_watchdog.elapsed() >= iv / 2 && daemon.pipeline_alive(iv) {
                notify::notify("WATCHDOG=1");
                last_watchdog = Instant::now();
            }
        }
    }
}
