//! What the end-to-end test files share (`mod common;`): the binary, running it, and the test
//! environment's tools (which `tests/run-all.sh` installs; a missing one skips the check, logged,
//! or fails with `SENSORBOX_REQUIRE_TEST_DATA` set: tests/support).
// Each test binary uses a different part of this module.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Command, Output};

use sensorbox::session::scan::{ChannelInfo, ScanVisitor, Stop};

/// The `sensorbox` binary of this build, logging warnings only.
pub fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sensorbox"));
    c.env("RUST_LOG", "warn");
    c
}

/// Runs `cmd`, which must succeed; its output.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("run sensorbox");
    assert!(out.status.success(), "{:?} failed: {}\n{}", cmd, String::from_utf8_lossy(&out.stderr), String::from_utf8_lossy(&out.stdout));
    out
}

/// The session folder named by the `session: PATH` line `sensorbox sim` and `demo` print.
pub fn session_path(out: &Output) -> PathBuf {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().find_map(|l| l.strip_prefix("session: ")).expect("session path printed");
    PathBuf::from(line.trim())
}

/// python3 with the independent ROS 2 MCAP readers (mcap, mcap-ros2-support, rosbags).
pub fn python_readers_available() -> bool {
    let ok = Command::new("python3")
        .args(["-c", "import mcap, mcap_ros2.decoder, rosbags.highlevel"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        sensorbox_test_support::skip("python3 with mcap, mcap-ros2-support and rosbags is missing (tests/run-all.sh installs them)");
    }
    ok
}

/// The test venv's python3 (tests/run-all.sh makes it), else python3 on PATH, if it imports
/// `modules` (`"plyfile, numpy"`); else a logged skip (a failure with
/// SENSORBOX_REQUIRE_TEST_DATA set: tests/support).
pub fn python_with(modules: &str) -> Option<PathBuf> {
    let venv = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/test-venv/bin/python3");
    for py in [venv, PathBuf::from("python3")] {
        if Command::new(&py).args(["-c", &format!("import {modules}")]).output().is_ok_and(|o| o.status.success()) {
            return Some(py);
        }
    }
    sensorbox_test_support::skip(&format!("python3 with {modules} is missing (tests/run-all.sh installs it in target/test-venv): the independent check did not run"));
    None
}

/// A TCP port free on the loopback now.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// (topic -> [(sequence, log_time, data)]) of every message of a session.
#[derive(Default)]
pub struct Collect(pub BTreeMap<String, Vec<(u32, u64, Vec<u8>)>>);

impl ScanVisitor for Collect {
    fn message(&mut self, c: &ChannelInfo, h: &mcap::records::MessageHeader, data: &[u8]) -> Result<(), Stop> {
        self.0.entry(c.topic.clone()).or_default().push((h.sequence, h.log_time, data.to_vec()));
        Ok(())
    }
}

/// A session's `sensor_msgs/CameraInfo` (CDR): (width, height, distortion model, D, K).
pub fn camera_info(data: &[u8]) -> (u32, u32, String, Vec<f64>, [f64; 9]) {
    let mut r = sensorbox::session::ros2::cdr::CdrReader::new(data).unwrap();
    r.i32().unwrap();
    r.u32().unwrap();
    r.string().unwrap();
    let (height, width) = (r.u32().unwrap(), r.u32().unwrap());
    let model = r.string().unwrap().to_string();
    let n = r.u32().unwrap() as usize;
    let d = (0..n).map(|_| r.f64().unwrap()).collect();
    (width, height, model, d, r.f64_array::<9>().unwrap())
}

/// A scratch folder shared by the tests of one binary (`target_tmp` is the test's
/// `env!("CARGO_TARGET_TMPDIR")`), emptied at first use. Why not a `TempDir` in a static:
/// statics are never dropped, so each run left its sessions in /tmp (435 MB a run for
/// tests/mapping.rs) until the disk filled; this folder is replaced by the next run instead.
pub fn scratch(target_tmp: &str, name: &str) -> PathBuf {
    let dir = std::path::Path::new(target_tmp).join(name);
    match std::fs::remove_dir_all(&dir) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => panic!("{}: clearing the shared scratch folder: {e}", dir.display()),
    }
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    dir
}
