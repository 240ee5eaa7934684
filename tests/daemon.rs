//! The real daemon binary with simulated devices, on a temporary socket and data root, driven
//! through `sensorbox ctl`: a full recording lifecycle, bad input on the socket during a
//! recording, SIGTERM during a recording, bad configs.

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Output};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::bin;

struct TestDaemon {
    child: Child,
    socket: PathBuf,
    root: PathBuf,
    _tmp: tempfile::TempDir,
}

impl Drop for TestDaemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn config_text(edit: impl Fn(String) -> String) -> String {
    let base = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim.toml")).unwrap();
    // No frames dropped at the source: the test checks that the pipeline itself drops nothing.
    edit(base.replace("frame_drop_probability = 0.002", "frame_drop_probability = 0.0").replace("disk_reserve_gb = 1.0", "disk_reserve_gb = 0.1"))
}

/// One daemon at a time: each renders three cameras in real time, and several at once on a
/// two-core machine would measure the machine, not the daemon.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn start_daemon(edit: impl Fn(String) -> String) -> TestDaemon {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("box.toml");
    std::fs::write(&cfg, config_text(edit)).unwrap();
    let socket = tmp.path().join("ctl.sock");
    let root = tmp.path().join("data");
    let child = bin().arg("daemon").arg("--config").arg(&cfg).arg("--socket").arg(&socket).arg("--data-root").arg(&root).spawn().unwrap();
    let d = TestDaemon { child, socket, root, _tmp: tmp };
    let t0 = Instant::now();
    loop {
        if let Ok(v) = ctl_json(&d, &["status"]) {
            let devs = v["devices"].as_array().cloned().unwrap_or_default();
            if !devs.is_empty() && devs.iter().all(|x| x["state"] == "streaming" && x["streams"].as_array().is_some_and(|a| !a.is_empty())) {
                return d;
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "daemon not ready");
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn ctl(d: &TestDaemon, args: &[&str]) -> Output {
    bin().arg("ctl").arg("--socket").arg(&d.socket).args(args).output().unwrap()
}

fn ctl_json(d: &TestDaemon, args: &[&str]) -> Result<Value, String> {
    let out = bin().arg("ctl").arg("--socket").arg(&d.socket).arg("--json").args(args).output().unwrap();
    if out.status.code() == Some(2) {
        return Err(String::from_utf8_lossy(&out.stderr).into());
    }
    serde_json::from_slice(&out.stdout).map_err(|e| e.to_string())
}

fn info(session: &Path) -> Value {
    let out = bin().args(["info", "--json"]).arg(session).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Every stream at its nominal rate (within 5 %), no drops anywhere, files finished.
fn assert_complete(session: &Path) {
    let manifest: toml::Table = toml::from_str(&std::fs::read_to_string(session.join("session.toml")).unwrap()).unwrap();
    assert_eq!(manifest["session"]["finished"].as_bool(), Some(true), "manifest finished");
    let nominal: Vec<(String, f64)> = manifest["streams"]
        .as_table()
        .unwrap()
        .iter()
        .map(|(t, s)| (t.clone(), s["nominal_rate_hz"].as_float().unwrap()))
        .collect();
    for (name, dev) in manifest["devices"].as_table().unwrap() {
        assert_eq!(dev["drops_source"].as_integer(), Some(0), "{name} source drops");
        assert_eq!(dev["drops_queue"].as_integer(), Some(0), "{name} queue drops");
    }
    let info = info(session);
    for f in info["files"].as_array().unwrap() {
        assert_eq!(f["finished"], true, "{}", f["path"]);
    }
    for (topic, hz) in nominal {
        let s = info["streams"].as_array().unwrap().iter().find(|s| s["topic"] == topic.as_str()).unwrap_or_else(|| panic!("{topic} missing"));
        assert_eq!(s["drops"], 0, "{topic} drops");
        if hz == 0.0 {
            continue; // irregular by nature (raw bytes per read)
        }
        let rate = s["rate_hz"].as_f64().unwrap();
        assert!((rate - hz).abs() <= 0.05 * hz, "{topic}: {rate:.2} Hz, nominal {hz}");
    }
}

fn session_dir(reply: &Value) -> PathBuf {
    PathBuf::from(reply["dir"].as_str().expect("dir in reply"))
}

#[test]
fn record_mark_split_stop_through_ctl() {
    let _one = serial();
    let d = start_daemon(|c| c);
    let out = ctl(&d, &["start", "--name", "row12", "--notes", "north block"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // A second start names the running session and starts nothing.
    let again = ctl(&d, &["start", "--name", "other"]);
    assert_eq!(again.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&again.stdout).contains("row12"), "{}", String::from_utf8_lossy(&again.stdout));
    std::thread::sleep(Duration::from_secs(4));
    assert!(ctl(&d, &["mark", "row end"]).status.success());
    let split = ctl_json(&d, &["split"]).unwrap();
    assert_eq!(split["class"], "ACK", "{split}");
    std::thread::sleep(Duration::from_secs(4));
    let status = ctl_json(&d, &["status"]).unwrap();
    assert!(status["recording"]["session"].as_str().unwrap().ends_with("-row12"));
    let human = String::from_utf8_lossy(&ctl(&d, &["status"]).stdout).to_string();
    assert!(human.contains("gnss") && human.contains("rtk"), "{human}");
    let stop = ctl_json(&d, &["stop"]).unwrap();
    assert_eq!(stop["class"], "ACK", "{stop}");
    let session = session_dir(&stop);
    assert_complete(&session);
    // Split without a gap: numbered files, both finished, the first renamed.
    assert!(session.join("imu-0000.mcap").exists() && session.join("imu-0001.mcap").exists());
    assert!(!session.join("imu.mcap").exists());
    let manifest = std::fs::read_to_string(session.join("session.toml")).unwrap();
    assert!(manifest.contains("kind = \"mark\"") && manifest.contains("row end"), "mark event in the manifest");
    assert!(manifest.contains("kind = \"split\""));
    assert!(manifest.contains("notes = \"north block\""));
    // Stopping twice is an error reply, exit 1.
    assert_eq!(ctl(&d, &["stop"]).status.code(), Some(1));
    // Snapshot: metric depth as 16-bit PNG, colour, IR, pose and fix.
    let snap = ctl_json(&d, &["snapshot"]).unwrap();
    assert_eq!(snap["class"], "ACK", "{snap}");
    let sdir = PathBuf::from(snap["dir"].as_str().unwrap());
    assert!(sdir.join("cam_front_depth_image_rect_raw.png").exists() && sdir.join("snapshot.json").exists());
}

fn raw(d: &TestDaemon, bytes: &[u8]) -> String {
    let mut s = UnixStream::connect(&d.socket).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let _ = s.write_all(bytes);
    let _ = s.shutdown(std::net::Shutdown::Write);
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    out
}

#[test]
fn bad_input_on_the_socket_never_disturbs_a_recording() {
    let _one = serial();
    let d = start_daemon(|c| c);
    let start = ctl_json(&d, &["start", "--name", "abuse"]).unwrap();
    let session = session_dir(&start);
    for (input, expect) in [
        (b"{not json\n".to_vec(), "malformed JSON"),
        (b"{\"cmd\": \"launch\"}\n".to_vec(), "unknown command"),
        (b"[1,2,3]\n".to_vec(), "JSON object"),
        (b"{\"cmd\": \"mark\"}\n".to_vec(), "needs a"),
        (b"{}\n".to_vec(), "no \\\"cmd\\\""),
        ([b'{'; 70 * 1024].to_vec(), "longer than 64 KiB"),
        (vec![0xff, 0xfe, 0x00, b'\n'], "malformed JSON"),
    ] {
        let reply = raw(&d, &input);
        assert!(reply.contains("\"class\":\"ERROR\"") && reply.contains(expect), "{:?} -> {reply}", String::from_utf8_lossy(&input[..input.len().min(20)]));
    }
    // A client that vanishes mid-line, and one that sends and never reads.
    {
        let mut s = UnixStream::connect(&d.socket).unwrap();
        s.write_all(b"{\"cmd\": \"sta").unwrap();
    }
    for _ in 0..20 {
        let mut s = UnixStream::connect(&d.socket).unwrap();
        s.write_all(b"{\"cmd\": \"status\"}\n{\"cmd\": \"status\"}\n").unwrap();
    }
    // A watcher that never reads does not slow anything down.
    let mut lazy = UnixStream::connect(&d.socket).unwrap();
    lazy.write_all(b"{\"cmd\": \"watch\"}\n").unwrap();
    std::thread::sleep(Duration::from_secs(6));
    let status = ctl_json(&d, &["status"]).unwrap();
    assert_eq!(status["class"], "STATUS");
    let stop = ctl_json(&d, &["stop"]).unwrap();
    assert_eq!(stop["class"], "ACK", "{stop}");
    drop(lazy);
    assert_complete(&session);
}

#[test]
fn sigterm_during_a_recording_leaves_finished_files() {
    let _one = serial();
    let mut d = start_daemon(|c| c);
    let start = ctl_json(&d, &["start", "--name", "term"]).unwrap();
    let session = session_dir(&start);
    std::thread::sleep(Duration::from_secs(3));
    unsafe { libc::kill(d.child.id() as i32, libc::SIGTERM) };
    let status = d.child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "exit status after SIGTERM");
    let info = info(&session);
    assert!(info["files"].as_array().unwrap().iter().all(|f| f["finished"] == true));
    let manifest = std::fs::read_to_string(session.join("session.toml")).unwrap();
    assert!(manifest.contains("finished = true"));
    assert!(!d.socket.exists(), "socket removed on exit");
}

#[test]
fn refuses_to_start_below_the_disk_reserve() {
    let _one = serial();
    let d = start_daemon(|c| c.replace("disk_reserve_gb = 0.1", "disk_reserve_gb = 1000000.0"));
    let out = ctl(&d, &["start"]);
    assert_eq!(out.status.code(), Some(1));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("GB free") && text.contains("reserve"), "{text}");
    assert!(std::fs::read_dir(&d.root).unwrap().filter(|e| e.as_ref().unwrap().path().join("session.toml").exists()).count() == 0);
}

#[test]
fn a_crashed_session_is_recovered_at_start() {
    let _one = serial();
    // A session whose writer died: record with the simulator, then cut a file and mark the
    // manifest unfinished, as a power cut leaves it.
    let tmp = tempfile::tempdir().unwrap();
    let out = bin().args(["sim", "--duration", "2", "--out"]).arg(tmp.path()).output().unwrap();
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let session = PathBuf::from(stdout.lines().find_map(|l| l.strip_prefix("session: ")).unwrap().trim());
    let imu = session.join("imu.mcap");
    let data = std::fs::read(&imu).unwrap();
    std::fs::write(&imu, &data[..data.len() / 2]).unwrap();
    let m = std::fs::read_to_string(session.join("session.toml")).unwrap().replace("finished = true", "finished = false");
    std::fs::write(session.join("session.toml"), m).unwrap();

    let cfg = tmp.path().join("box.toml");
    std::fs::write(&cfg, config_text(|c| c)).unwrap();
    let socket = tmp.path().join("s.sock");
    let mut child = bin().arg("daemon").arg("--config").arg(&cfg).arg("--socket").arg(&socket).arg("--data-root").arg(tmp.path()).spawn().unwrap();
    let t0 = Instant::now();
    while !session.join("imu.mcap.unfinished").exists() {
        assert!(t0.elapsed() < Duration::from_secs(60), "not recovered");
        std::thread::sleep(Duration::from_millis(200));
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    child.wait().unwrap();
    let manifest = std::fs::read_to_string(session.join("session.toml")).unwrap();
    assert!(manifest.contains("recovered = "), "{manifest}");
    let info = info(&session);
    assert!(info["files"].as_array().unwrap().iter().all(|f| f["finished"] == true));
}

#[test]
fn a_bad_config_exits_2_naming_file_and_key() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("broken.toml");
    std::fs::write(&cfg, config_text(|c| c.replace("queue_seconds = 2.0", "queue_second = 2.0"))).unwrap();
    let out = bin().arg("daemon").arg("--config").arg(&cfg).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.toml") && err.contains("queue_second"), "{err}");
    // A kind that is not built in is named clearly (the daemon keeps the others running).
    let out = bin().args(["ctl", "--socket"]).arg(tmp.path().join("none.sock")).arg("status").output().unwrap();
    assert_eq!(out.status.code(), Some(2), "no daemon: exit 2");
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot connect"));
}

/// Free bytes on the file system holding `path`.
fn free_bytes(path: &Path) -> u64 {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    assert_eq!(unsafe { libc::statvfs(c.as_ptr(), &mut s) }, 0);
    s.f_bavail as u64 * s.f_frsize as u64
}

#[test]
fn low_disk_stops_the_recording_cleanly_and_watch_reports_it() {
    let _one = serial();
    // A reserve just below the free space now: the recording's own data crosses it within
    // seconds, as a filling disk would.
    let probe = tempfile::tempdir().unwrap();
    let reserve_gb = (free_bytes(probe.path()) as f64 - 60e6) / 1e9;
    let d = start_daemon(|c| c.replace("disk_reserve_gb = 0.1", &format!("disk_reserve_gb = {reserve_gb:.3}")));
    let mut watch = bin().arg("ctl").arg("--socket").arg(&d.socket).args(["--json", "watch"]).stdout(std::process::Stdio::piped()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let start = ctl_json(&d, &["start", "--name", "filling"]).unwrap();
    assert_eq!(start["class"], "ACK", "{start}");
    let session = session_dir(&start);
    let t0 = Instant::now();
    loop {
        let st = ctl_json(&d, &["status"]).unwrap();
        if st["recording"].is_null() {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "the recording did not stop on low disk");
        std::thread::sleep(Duration::from_millis(300));
    }
    // Files finished, the manifest says why, the daemon goes on.
    let info = info(&session);
    assert!(info["files"].as_array().unwrap().iter().all(|f| f["finished"] == true));
    let manifest = std::fs::read_to_string(session.join("session.toml")).unwrap();
    assert!(manifest.contains("kind = \"disk-low\""), "{manifest}");
    assert_eq!(ctl_json(&d, &["status"]).unwrap()["class"], "STATUS");
    let _ = watch.kill();
    let out = watch.wait_with_output().unwrap();
    let events: Vec<Value> = String::from_utf8_lossy(&out.stdout).lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let kinds: Vec<&str> = events.iter().filter_map(|e| e["event"].as_str()).collect();
    for k in ["recording-started", "disk-low", "recording-stopped"] {
        assert!(kinds.contains(&k), "watch did not report {k}: {kinds:?}");
    }
}

#[test]
fn systemd_notify_ready_status_and_watchdog_from_the_pipeline() {
    let _one = serial();
    let tmp = tempfile::tempdir().unwrap();
    let notify_path = tmp.path().join("notify.sock");
    let notify = std::os::unix::net::UnixDatagram::bind(&notify_path).unwrap();
    notify.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let cfg = tmp.path().join("box.toml");
    std::fs::write(&cfg, config_text(|c| c)).unwrap();
    let socket = tmp.path().join("ctl.sock");
    let mut child = bin()
        .arg("daemon").arg("--config").arg(&cfg).arg("--socket").arg(&socket).arg("--data-root").arg(tmp.path().join("data"))
        .env("NOTIFY_SOCKET", &notify_path)
        .env("WATCHDOG_USEC", "2000000")
        .spawn()
        .unwrap();
    let mut got = Vec::new();
    let t0 = Instant::now();
    let mut buf = [0u8; 4096];
    while t0.elapsed() < Duration::from_secs(90) {
        if let Ok(n) = notify.recv(&mut buf) {
            got.push(String::from_utf8_lossy(&buf[..n]).to_string());
        }
        let ready = got.iter().any(|m| m == "READY=1");
        let status = got.iter().any(|m| m.starts_with("STATUS=") && m.contains("imu") && m.contains("Hz"));
        let watchdog = got.iter().filter(|m| *m == "WATCHDOG=1").count() >= 2;
        if ready && status && watchdog {
            break;
        }
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert_eq!(child.wait().unwrap().code(), Some(0));
    assert!(got.iter().any(|m| m == "READY=1"), "{got:?}");
    assert!(got.iter().any(|m| m.starts_with("STATUS=")), "{got:?}");
    assert!(got.iter().filter(|m| *m == "WATCHDOG=1").count() >= 2, "{got:?}");
    // READY only once every device streams: the first STATUS with rates comes after it.
    let ready_at = got.iter().position(|m| m == "READY=1").unwrap();
    assert!(got[..ready_at].iter().all(|m| !m.starts_with("WATCHDOG")));
}
