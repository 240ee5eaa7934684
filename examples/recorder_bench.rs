//! Recorder throughput on the box's full load, against a raw sequential write of the same bytes.
//!
//! Load (per 10 s): three D435 at 848x480, 30 fps (RGB8 + Z16 + 2 x Y8), T265 at 200 Hz, IMU at
//! 400 Hz, GNSS at 10 Hz: about 257 MB/s. The recorder path is the daemon's: one
//! `DeviceWriter` per device, CDR encoding, 4 MiB chunks, a flush and an fdatasync at least once
//! a second, summary and footer at the end. The baseline is `dd bs=4M conv=fdatasync`: the same
//! number of bytes with `write_all` in 4 MiB blocks into one file and one sync at the end (the
//! fastest way to put those bytes on this disk). Both end with a full sync.
//! A second baseline repeats the recorder's I/O pattern without the recorder: the same bytes per
//! device file in the same order, synced as often. Runs alternate so disk state affects all alike.
//!
//! `--frames-from BAG_OR_SESSION` builds the cameras' frame pool from recorded frames (a
//! librealsense `.bag`, read by the project's own importer, or a session folder) instead of the
//! synthetic one, and first measures every chunk codec on those frames, each distinct frame
//! written once through the recorder (so zstd finds no repeat the real camera would not give it).
//! `--paced` replays the load in real time into per-device queues and writer threads sized as
//! the daemon's, and counts the samples the queues drop.
//!
//! cargo run --release --example recorder_bench -- [--seconds 10] [--reps 3] [--dir DIR]
//!     [--compression default|none|zstd|lz4] [--zstd-level N] [--frames-from PATH] [--frames-max N] [--fps 30] [--paced]

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use sensorbox::config::DeviceKind;

use sensorbox::geom::{Quat, Vec3};
use sensorbox::sample::*;
use sensorbox::session::ros2::Qos;
use sensorbox::session::writer::{Compression, DeviceWriter, StreamDef, WriterOptions};
use sensorbox::rng::Rng;

struct Msg {
    device: usize,
    topic: StreamId,
    t_ns: u64,
    seq: u64,
    payload: Payload,
}

fn cpu_seconds() -> f64 {
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(u.ru_utime) + tv(u.ru_stime)
}

fn peak_rss_mib() -> f64 {
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    u.ru_maxrss as f64 / 1024.0
}

/// Eight distinct frames per stream and camera (textured, noisy: pessimistic for compression).
fn image_pool(rng: &mut Rng, w: u32, h: u32, fmt: PixelFormat) -> Vec<Image> {
    let bpp = fmt.bytes_per_pixel();
    (0..8)
        .map(|k| {
            let n = (w * h * bpp) as usize;
            let mut x = rng.next_u64();
            // Filled in place, with the room for the header in front, as a driver builds a frame.
            let data = FrameBuf::new(n, |v| {
                for (i, b) in v.iter_mut().enumerate() {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    let px = (i as u32 / bpp) % w;
                    *b = ((px + k * 13) % 200) as u8 / 2 + (x & 0x1f) as u8;
                }
            });
            Image { width: w, height: h, format: fmt, step: w * bpp, data }
        })
        .collect()
}

/// The four image streams of a D435, in the order the camera delivers a frame set.
const KINDS: [(&str, &str, PixelFormat); 4] = [
    ("color", "color/image_raw", PixelFormat::Rgb8),
    ("depth", "depth/image_rect_raw", PixelFormat::Z16),
    ("infra1", "infra1/image_rect_raw", PixelFormat::Y8),
    ("infra2", "infra2/image_rect_raw", PixelFormat::Y8),
];

/// Recorded frames: per camera (topic prefix), per stream kind, distinct frames in file order.
type Recorded = BTreeMap<String, BTreeMap<&'static str, Vec<Image>>>;

/// A session folder, or a librealsense `.bag` imported into `tmp` with the project's own
/// importer (`sensorbox import-bag`).
fn session_of(path: &Path, tmp: &Path) -> PathBuf {
    if path.extension().is_some_and(|e| e == "bag") {
        sensorbox::devices::realsense::import_bags(&[path.to_path_buf()], tmp, "frames", None).unwrap().session_dir
    } else {
        path.to_path_buf()
    }
}

/// The images of a session, at most `max` per camera and stream.
fn recorded_frames(session: &Path, max: usize) -> Recorded {
    let mut out = Recorded::new();
    for f in sensorbox::session::scan::session_files(session).unwrap() {
        let data = std::fs::read(&f).unwrap();
        for m in mcap::MessageStream::new(&data).unwrap() {
            let m = m.unwrap();
            if m.channel.schema.as_ref().is_none_or(|s| s.name != "sensor_msgs/msg/Image") {
                continue;
            }
            let topic = m.channel.topic.trim_start_matches('/');
            let Some((cam, rest)) = topic.split_once('/') else { continue };
            let Some(&(kind, _, fmt)) = KINDS.iter().find(|(k, _, _)| rest.starts_with(&format!("{k}/"))) else { continue };
            let v = sensorbox::session::ros2::decode::image(&m.data).unwrap();
            assert_eq!(v.format, Some(fmt), "{}: encoding {}", m.channel.topic, v.encoding);
            let frames = out.entry(cam.to_string()).or_default().entry(kind).or_default();
            if frames.len() < max {
                frames.push(Image { width: v.width, height: v.height, format: fmt, step: v.step, data: FrameBuf::from(v.data) });
            }
        }
    }
    assert!(!out.is_empty(), "{}: no sensor_msgs/Image frames", session.display());
    out
}

/// Per camera of the load: its four streams' frame pools and whether each is recorded.
type CameraPools = Vec<[(Vec<Image>, bool); 4]>;

fn camera_pools(rng: &mut Rng, recorded: Option<&Recorded>) -> CameraPools {
    (0..3)
        .map(|c| {
            let Some(rec) = recorded else {
                return KINDS.map(|(_, _, fmt)| (image_pool(rng, 848, 480, fmt), false));
            };
            // Camera c of the load takes recorded camera c (cycling when fewer were recorded).
            let cam = rec.values().nth(c % rec.len()).unwrap();
            let (w, h) = cam.values().next().map(|f| (f[0].width, f[0].height)).unwrap();
            KINDS.map(|(kind, _, fmt)| match cam.get(kind) {
                Some(frames) => (frames.clone(), true),
                // A stream the recording lacks: the synthetic frames at the recording's size.
                None => (image_pool(rng, w, h, fmt), false),
            })
        })
        .collect()
}

/// Device kinds of the load, for the per-kind default compression.
const CAMERA_KIND: DeviceKind = DeviceKind::D435;

fn schedule(seconds: f64, fps: f64, pools: &CameraPools) -> (Vec<Msg>, Vec<Device>) {
    let mut rng = Rng::new(7);
    let mut msgs = Vec::new();
    let mut devices = Vec::new();
    for (c, cam) in ["cam_left", "cam_front", "cam_right"].iter().enumerate() {
        let topics: Vec<String> = KINDS.iter().map(|(_, t, _)| format!("/{cam}/{t}")).collect();
        let defs = topics.iter().map(|t| StreamDef::new(t, "sensor_msgs/msg/Image", Qos::SensorData)).collect();
        devices.push((cam.to_string(), CAMERA_KIND, defs));
        let n = (seconds * fps) as u64;
        let phase = c as u64 * 11_000_000;
        for k in 0..n {
            for (topic, (pool, _)) in topics.iter().zip(&pools[c]) {
                let img = pool[k as usize % pool.len()].clone();
                let t_ns = phase + (k as f64 * 1e9 / fps) as u64;
                msgs.push(Msg { device: c, topic: StreamId::new(topic), t_ns, seq: k, payload: Payload::Image(img) });
            }
        }
    }
    // The low-rate devices' values vary per message as a real sensor's do (constant values
    // would flatter compression).
    let mut noise = move |s: f64| rng.range(-s, s);
    let mut imu = move || {
        Payload::Imu(Imu {
            orientation: Some(Quat::IDENTITY),
            orientation_cov: [0.0; 9],
            angular_velocity: Vec3::new(0.01 + noise(0.002), noise(0.002), noise(0.002)),
            angular_velocity_cov: [0.0; 9],
            linear_acceleration: Vec3::new(noise(0.05), noise(0.05), 9.8 + noise(0.05)),
            linear_acceleration_cov: [0.0; 9],
        })
    };
    let mut rng2 = Rng::new(8);
    let mut odom = move || {
        let mut r = |s: f64| rng2.range(-s, s);
        Payload::Odometry(Odometry {
            child_frame_id: Arc::from("t265_pose_frame"),
            position: Vec3::new(r(5.0), r(5.0), r(0.5)),
            orientation: Quat::from_euler(0.0, 0.0, r(3.0)),
            pose_cov: [0.0; 36],
            linear_velocity: Vec3::new(r(1.0), r(1.0), r(0.1)),
            angular_velocity: Vec3::new(r(0.1), r(0.1), r(0.1)),
            twist_cov: [0.0; 36],
        })
    };
    let mut rng3 = Rng::new(9);
    let mut fix = move || {
        let mut r = |s: f64| rng3.range(-s, s);
        Payload::Fix(GnssFix {
            lat_deg: 40.45 + r(1e-4),
            lon_deg: 17.9 + r(1e-4),
            height_m: 80.0 + r(0.1),
            h_msl_m: 40.0,
            fix_type: FixType::Fix3D,
            carrier: CarrierSolution::Fixed,
            num_sv: 28,
            h_acc_m: 0.01,
            v_acc_m: 0.02,
            position_cov_enu: [0.0; 9],
            vel_enu: Vec3::new(r(1.0), r(1.0), r(0.1)),
            s_acc_mps: 0.02,
        })
    };
    let low: [(&str, DeviceKind, &str, &str, f64, Values); 3] = [
        ("t265", DeviceKind::T265, "/t265/odom/sample", "nav_msgs/msg/Odometry", 200.0, &mut odom),
        ("imu", DeviceKind::Mti300, "/imu/data", "sensor_msgs/msg/Imu", 400.0, &mut imu),
        ("gnss", DeviceKind::ZedF9p, "/gnss/fix", "sensor_msgs/msg/NavSatFix", 10.0, &mut fix),
    ];
    for (d, kind, topic, ty, rate, payload) in low {
        let dev = devices.len();
        devices.push((d.to_string(), kind, vec![StreamDef::new(topic, ty, Qos::Reliable)]));
        let n = (seconds * rate) as u64;
        for k in 0..n {
            msgs.push(Msg { device: dev, topic: StreamId::new(topic), t_ns: (k as f64 * 1e9 / rate) as u64, seq: k, payload: payload() });
        }
    }
    msgs.sort_by_key(|m| m.t_ns);
    (msgs, devices)
}

fn encoded_sizes(msgs: &[Msg]) -> Vec<usize> {
    let mut buf = Vec::new();
    msgs.iter()
        .map(|m| {
            buf = sensorbox::session::ros2::encode::encode_payload(std::mem::take(&mut buf), 0, "frame", &m.payload);
            buf.len()
        })
        .collect()
}

fn raw_write(dir: &Path, bytes: u64) -> f64 {
    let path = dir.join("raw.bin");
    let block = vec![0x5au8; 4 << 20];
    let t0 = Instant::now();
    let mut f = File::create(&path).unwrap();
    let mut written = 0u64;
    while written < bytes {
        let n = (bytes - written).min(block.len() as u64) as usize;
        f.write_all(&block[..n]).unwrap();
        written += n as u64;
    }
    f.sync_all().unwrap();
    let dt = t0.elapsed().as_secs_f64();
    std::fs::remove_file(&path).unwrap();
    dt
}

/// The recorder's I/O pattern without the recorder: each message's CDR bytes written as they
/// come into its device's file, every file synced once a second and at the end.
fn raw_per_device_write(dir: &Path, msgs: &[Msg], sizes: &[usize], devices: usize) -> f64 {
    let sdir = dir.join("raw-session");
    std::fs::create_dir_all(&sdir).unwrap();
    let block = vec![0x5au8; *sizes.iter().max().unwrap()];
    let t0 = Instant::now();
    let mut files: Vec<File> = (0..devices).map(|d| File::create(sdir.join(format!("d{d}.bin"))).unwrap()).collect();
    let mut last_sync = Instant::now();
    for (m, &n) in msgs.iter().zip(sizes) {
        files[m.device].write_all(&block[..n]).unwrap();
        if last_sync.elapsed().as_secs_f64() >= 1.0 {
            for f in &files {
                f.sync_data().unwrap();
            }
            last_sync = Instant::now();
        }
    }
    for f in &files {
        f.sync_all().unwrap();
    }
    let dt = t0.elapsed().as_secs_f64();
    std::fs::remove_dir_all(&sdir).unwrap();
    dt
}

fn sample_of(m: &Msg, frame: &Arc<str>) -> Sample {
    Sample {
        stream: m.topic.clone(),
        seq: m.seq,
        device_time: DeviceTime { domain: TimeDomain::Device, ns: m.t_ns as i64 },
        host_time: HostTime { mono_ns: m.t_ns, real_ns: 1_700_000_000_000_000_000 + m.t_ns },
        stamp_ns: 1_700_000_000_000_000_000 + m.t_ns as i64,
        frame_id: frame.clone(),
        payload: m.payload.clone(),
    }
}

/// Writer options of every device: one compression for all, or each kind's default (the
/// daemon's and `sensorbox sim`'s).
#[derive(Clone, Copy, Debug)]
enum Codec {
    Default,
    Fixed(Compression, u32),
}

impl Codec {
    fn options(self, kind: DeviceKind) -> WriterOptions {
        match self {
            Codec::Default => WriterOptions { compression: kind.default_compression(), ..WriterOptions::default() },
            Codec::Fixed(compression, zstd_level) => WriterOptions { compression, zstd_level, ..WriterOptions::default() },
        }
    }
}

/// A device of the load: name, kind (for its default compression), streams.
type Device = (String, DeviceKind, Vec<StreamDef>);
type Devices = [Device];
/// A low-rate device's next message.
type Values<'a> = &'a mut dyn FnMut() -> Payload;

/// Bytes of the camera files and of the rest.
fn dir_bytes(dir: &Path) -> (u64, u64) {
    let mut out = (0, 0);
    for e in std::fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        let n = e.metadata().unwrap().len();
        if e.file_name().to_string_lossy().starts_with("cam_") {
            out.0 += n;
        } else {
            out.1 += n;
        }
    }
    out
}

/// Files' bytes against the CDR bytes: all, camera files, the rest.
fn size_text(size: (u64, u64), msgs: &[Msg], sizes: &[usize]) -> String {
    let cams: u64 = msgs.iter().zip(sizes).filter(|(m, _)| m.device < 3).map(|(_, &n)| n as u64).sum();
    let all: u64 = sizes.iter().map(|&n| n as u64).sum();
    format!(
        "files {:.1} MB ({:.3} of raw; camera files {:.3}, the rest {:.3} of {:.2} MB)",
        (size.0 + size.1) as f64 / 1e6, (size.0 + size.1) as f64 / all as f64, size.0 as f64 / cams as f64, size.1 as f64 / (all - cams) as f64, (all - cams) as f64 / 1e6
    )
}

/// Wall and CPU seconds, the files' bytes, and the images that took the writer's copying path.
fn recorder_write(dir: &Path, msgs: &[Msg], devices: &Devices, codec: Codec) -> (f64, f64, (u64, u64), u64) {
    let sdir = dir.join("session");
    std::fs::create_dir_all(&sdir).unwrap();
    let t0 = Instant::now();
    let c0 = cpu_seconds();
    let mut writers: Vec<DeviceWriter> =
        devices.iter().map(|(d, kind, defs)| DeviceWriter::create(&sdir, d, codec.options(*kind), defs.clone(), Vec::new()).unwrap()).collect();
    let frame: Arc<str> = Arc::from("frame");
    for m in msgs {
        writers[m.device].write(&sample_of(m, &frame)).unwrap();
    }
    let mut copied = 0;
    for w in writers {
        copied += w.images_copied();
        w.finish().unwrap();
    }
    let wall = t0.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - c0;
    let size = dir_bytes(&sdir);
    std::fs::remove_dir_all(&sdir).unwrap();
    (wall, cpu, size, copied)
}

struct Paced {
    wall: f64,
    cpu: f64,
    size: (u64, u64),
    drops: u64,
    deepest: f64,
}

/// The load in real time, as the daemon records it: each device's samples go into a bounded
/// queue of `queue_seconds` of its samples (a full queue drops the sample and counts it, never
/// blocking the device), drained by the device's own writer thread.
fn paced_write(dir: &Path, msgs: &[Msg], devices: &Devices, codec: Codec, queue_seconds: f64, seconds: f64) -> Paced {
    let sdir = dir.join("session");
    std::fs::create_dir_all(&sdir).unwrap();
    let c0 = cpu_seconds();
    let mut txs = Vec::new();
    let mut threads = Vec::new();
    for (d, (name, kind, defs)) in devices.iter().enumerate() {
        let per_second = msgs.iter().filter(|m| m.device == d).count() as f64 / seconds;
        let cap = ((per_second * queue_seconds).ceil() as usize).max(16);
        let (tx, rx) = crossbeam_channel::bounded::<Sample>(cap);
        txs.push((tx, cap));
        let mut w = DeviceWriter::create(&sdir, name, codec.options(*kind), defs.clone(), Vec::new()).unwrap();
        threads.push(std::thread::spawn(move || loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(s) => w.write(&s).unwrap(),
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => w.tick().unwrap(),
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => return w.finish().unwrap(),
            }
        }));
    }
    let frame: Arc<str> = Arc::from("frame");
    let (mut drops, mut deepest) = (0u64, 0f64);
    let t0 = Instant::now();
    for m in msgs {
        let due = Duration::from_nanos(m.t_ns);
        if let Some(wait) = due.checked_sub(t0.elapsed()) {
            std::thread::sleep(wait);
        }
        let (tx, cap) = &txs[m.device];
        if tx.try_send(sample_of(m, &frame)).is_err() {
            drops += 1;
        }
        deepest = deepest.max(tx.len() as f64 / *cap as f64);
    }
    drop(txs);
    let written: u64 = threads.into_iter().map(|t| t.join().unwrap().streams.values().map(|s| s.messages).sum::<u64>()).sum();
    assert_eq!(written + drops, msgs.len() as u64);
    let wall = t0.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - c0;
    let size = dir_bytes(&sdir);
    std::fs::remove_dir_all(&sdir).unwrap();
    Paced { wall, cpu, size, drops, deepest }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// One device file's messages: its streams and every message's CDR bytes, in file order.
struct DeviceFile {
    name: String,
    camera: bool,
    streams: Vec<StreamDef>,
    messages: Vec<(String, Vec<u8>)>,
}

fn device_files(session: &Path) -> Vec<DeviceFile> {
    sensorbox::session::scan::session_files(session)
        .unwrap()
        .iter()
        .map(|f| {
            let data = std::fs::read(f).unwrap();
            let mut streams: Vec<StreamDef> = Vec::new();
            let mut messages = Vec::new();
            for m in mcap::MessageStream::new(&data).unwrap() {
                let m = m.unwrap();
                let ty = m.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
                if !streams.iter().any(|s| s.topic == m.channel.topic) {
                    streams.push(StreamDef::new(&m.channel.topic, &ty, Qos::Reliable));
                }
                messages.push((m.channel.topic.clone(), m.data.into_owned()));
            }
            let camera = streams.iter().any(|s| s.ros_type == "sensor_msgs/msg/Image");
            DeviceFile { name: f.file_stem().unwrap().to_string_lossy().into(), camera, streams, messages }
        })
        .collect()
}

const CODECS: [(&str, Compression, u32); 4] = [
    ("none", Compression::None, 1),
    ("zstd 1", Compression::Zstd, 1),
    ("zstd 3", Compression::Zstd, 3),
    ("lz4", Compression::Lz4, 1),
];

/// Writes `messages` once through the recorder with each codec, `reps` times: compressed / raw
/// bytes of the file's chunks (its chunk index records) and the median CPU seconds per GB.
fn codec_rows(dir: &Path, label: &str, streams: &[StreamDef], messages: &[(String, Vec<u8>)], reps: usize) {
    let raw: u64 = messages.iter().map(|(_, d)| d.len() as u64).sum();
    for (name, compression, zstd_level) in CODECS {
        let mut cpus = Vec::new();
        let mut ratio = 0.0;
        for _ in 0..reps {
            let sdir = dir.join("codec");
            std::fs::create_dir_all(&sdir).unwrap();
            let opts = WriterOptions { compression, zstd_level, ..WriterOptions::default() };
            let c0 = cpu_seconds();
            let mut w = DeviceWriter::create(&sdir, "dev", opts, streams.to_vec(), Vec::new()).unwrap();
            // Log times a millisecond apart: chunks close on size, as at full rate.
            for (k, (topic, data)) in messages.iter().enumerate() {
                w.write_encoded(topic, k as u64, 1_700_000_000_000_000_000 + k as u64 * 1_000_000, data).unwrap();
            }
            w.finish().unwrap();
            cpus.push(cpu_seconds() - c0);
            let data = std::fs::read(sdir.join("dev.mcap")).unwrap();
            let summary = mcap::Summary::read(&data).unwrap().unwrap();
            let (c, u) = summary.chunk_indexes.iter().fold((0u64, 0u64), |(c, u), i| (c + i.compressed_size, u + i.uncompressed_size));
            ratio = c as f64 / u as f64;
            std::fs::remove_dir_all(&sdir).unwrap();
        }
        let cpu = median(cpus);
        println!(
            "  {label:<24} {name:<7} {:>5} msgs {:>7.2} MB raw: compressed/raw {:.3} ({:.2}x), {:.2} CPU s per GB ({:.0} MB/s per core)",
            messages.len(), raw as f64 / 1e6, ratio, 1.0 / ratio, cpu / (raw as f64 / 1e9), raw as f64 / 1e6 / cpu
        );
    }
}

/// Every chunk codec on a recorded session, each distinct message written once through the
/// recorder (the MCAP writer's own chunks at the default chunk size, so zstd finds no repeat a
/// real device would not give it): each image stream alone, then each device file whole.
fn codec_table(dir: &Path, session: &Path, reps: usize) {
    println!("codecs on {}, each recorded message once ({reps} repetitions, CPU: median):", session.display());
    let files = device_files(session);
    for (kind, _, _) in KINDS {
        let mut streams = Vec::new();
        let mut messages = Vec::new();
        for f in files.iter().filter(|f| f.camera) {
            for s in f.streams.iter().filter(|s| s.ros_type == "sensor_msgs/msg/Image" && s.topic.contains(&format!("/{kind}/"))) {
                streams.push(s.clone());
                messages.extend(f.messages.iter().filter(|(t, _)| *t == s.topic).cloned());
            }
        }
        if !messages.is_empty() {
            let img = sensorbox::session::ros2::decode::image(&messages[0].1).unwrap();
            codec_rows(dir, &format!("{kind} {}x{}", img.width, img.height), &streams, &messages, reps);
        }
    }
    for f in &files {
        codec_rows(dir, &format!("{} file{}", f.name, if f.camera { " (camera)" } else { "" }), &f.streams, &f.messages, reps);
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let seconds: f64 = arg("--seconds").map(|s| s.parse().unwrap()).unwrap_or(10.0);
    let reps: usize = arg("--reps").map(|s| s.parse().unwrap()).unwrap_or(3);
    let dir = PathBuf::from(arg("--dir").unwrap_or_else(|| "target/bench".into()));
    let zstd_level: u32 = arg("--zstd-level").map(|s| s.parse().unwrap()).unwrap_or(1);
    let codec = match arg("--compression").as_deref() {
        Some("default") => Codec::Default,
        None | Some("none") => Codec::Fixed(Compression::None, zstd_level),
        Some("zstd") => Codec::Fixed(Compression::Zstd, zstd_level),
        Some("lz4") => Codec::Fixed(Compression::Lz4, zstd_level),
        Some(o) => panic!("unknown compression {o}"),
    };
    let paced = args.iter().any(|a| a == "--paced");
    std::fs::create_dir_all(&dir).unwrap();
    let tmp = tempfile::tempdir_in(&dir).unwrap();
    let recorded = arg("--frames-from").map(|p| {
        let session = session_of(Path::new(&p), tmp.path());
        codec_table(&dir, &session, 5);
        recorded_frames(&session, arg("--frames-max").map(|s| s.parse().unwrap()).unwrap_or(16))
    });
    let pools = camera_pools(&mut Rng::new(7), recorded.as_ref());
    let streams: Vec<String> = KINDS
        .iter()
        .zip(&pools[0])
        .map(|((k, _, _), (p, real))| format!("{k} {}x{} {} {}", p[0].width, p[0].height, p.len(), if *real { "recorded" } else { "synthetic" }))
        .collect();
    println!("camera frame pool (per camera): {}", streams.join(", "));
    // Recorded frames smaller than the box's 848x480 reach its bytes per second at a higher rate
    // (640x480 at 40 fps: 258 MB/s).
    let fps: f64 = arg("--fps").map(|s| s.parse().unwrap()).unwrap_or(30.0);
    let (msgs, devices) = schedule(seconds, fps, &pools);
    drop(pools);
    let sizes = encoded_sizes(&msgs);
    let bytes: u64 = sizes.iter().map(|&n| n as u64).sum();
    let pool_rss = peak_rss_mib();
    println!("load: {} messages, {:.1} MB of CDR for {seconds} s of data = {:.1} MB/s; frame pool + schedule RSS {:.0} MiB; compression {codec:?}",
        msgs.len(), bytes as f64 / 1e6, bytes as f64 / 1e6 / seconds, pool_rss);
    // Deleting gigabytes makes the file system discard (TRIM) them, which slows whatever runs
    // next; let it settle before each timed run and alternate which goes first.
    let settle = || {
        unsafe { libc::sync() };
        std::thread::sleep(std::time::Duration::from_secs(3));
    };
    if paced {
        for rep in 0..reps {
            settle();
            let p = paced_write(&dir, &msgs, &devices, codec, 2.0, seconds);
            println!(
                "paced rep {rep}: {:.2} s for {seconds} s of data, drops {} of {} samples, deepest queue {:.0} %, {:.2} CPU s/GB = {:.2} cores, {}",
                p.wall, p.drops, msgs.len(), p.deepest * 100.0, p.cpu / (bytes as f64 / 1e9), p.cpu / p.wall, size_text(p.size, &msgs, &sizes)
            );
        }
        println!("peak RSS {:.0} MiB", peak_rss_mib());
        return;
    }
    let (mut ratios, mut ratios_pattern) = (Vec::new(), Vec::new());
    for rep in 0..reps {
        let (raw, (wall, cpu, size, copied)) = if rep % 2 == 0 {
            settle();
            let raw = raw_write(&dir, bytes);
            settle();
            (raw, recorder_write(&dir, &msgs, &devices, codec))
        } else {
            settle();
            let rec = recorder_write(&dir, &msgs, &devices, codec);
            settle();
            (raw_write(&dir, bytes), rec)
        };
        settle();
        let pattern = raw_per_device_write(&dir, &msgs, &sizes, devices.len());
        let ratio = raw / wall;
        ratios.push(ratio);
        ratios_pattern.push(pattern / wall);
        println!(
            "rep {rep}: dd-like raw {:.2} s ({:.0} MB/s) | raw per-device {:.2} s ({:.0} MB/s) | recorder {:.2} s ({:.0} MB/s, {:.2} x real time), {:.2} CPU s/GB, {}, {copied} images copied | recorder/dd {:.2}, recorder/per-device {:.2}",
            raw, bytes as f64 / 1e6 / raw, pattern, bytes as f64 / 1e6 / pattern, wall, bytes as f64 / 1e6 / wall, seconds / wall,
            cpu / (bytes as f64 / 1e9), size_text(size, &msgs, &sizes), ratio, pattern / wall
        );
    }
    println!(
        "median throughput ratio ({codec:?}): recorder/dd-like raw {:.2}, recorder/raw per-device {:.2}; peak RSS {:.0} MiB (of which pool {:.0} MiB)",
        median(ratios), median(ratios_pattern), peak_rss_mib(), pool_rss
    );
}
