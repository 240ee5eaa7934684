//! `sensorbox sim`: the simulated sensor box recording a session.
//!
//! Every device is a source of timed samples on its own clock; the sources are merged by host
//! receive time, as they would reach a live recorder, and written through the same
//! [`DeviceWriter`] the daemon uses. Camera frames are rendered on one thread per camera ahead
//! of the writer (bounded queues), so rendering overlaps writing.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap, HashMap};
use std::path::PathBuf;
use std::sync::Arc;

use crossbeam_channel::{bounded, Receiver};
use tracing::info;

use super::camera::{self, CameraIntrinsics, D435Frames, D435Profile, D435Sim};
use super::camera_time::CameraTimestamps;
use super::layout::VineyardLayout;
use super::rng::Rng;
use super::scene::Vineyard;
use super::sensors::{self, DeviceClock, SimMeasurement};
use super::serial;
use super::trajectory::{Trajectory, TrajectoryParams};
use crate::config::{BoxConfig, DeviceConfig, DeviceKind};
use crate::geom::{Pose, Quat};
use crate::sample::*;
use crate::session::manifest::{DeviceInfo, Manifest, StreamInfo};
use crate::session::recording::{Recording, RecordingError};
use crate::session::ros2::encode::StaticTransform;
use crate::session::ros2::Qos;
use crate::session::writer::{DeviceWriter, StreamDef, WriterError};
use crate::timesync::StampEstimator;

#[derive(Debug, Clone)]
pub struct SimOptions {
    pub out_root: PathBuf,
    pub name: String,
    /// Seconds to record; `None` drives the whole loop.
    pub duration: Option<f64>,
    pub config: BoxConfig,
}

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error(transparent)]
    Writer(#[from] WriterError),
    #[error("device {0}: kind {1} is a real device; the simulator runs only sim-* kinds")]
    RealDevice(String, &'static str),
    #[error("duration {0} s: must be positive")]
    Duration(f64),
    #[error("simulated serial device: {0}")]
    Device(#[from] crate::daemon::device::DeviceError),
}

/// A batch of samples that reach the host together (a camera's frameset, one IMU packet).
struct Arrival {
    host: HostTime,
    samples: Vec<Sample>,
}

type Source = Box<dyn Iterator<Item = Arrival> + Send>;

/// The session clock of a simulated run: realtime and monotonic readings at true time 0.
#[derive(Debug, Clone, Copy)]
struct SimClock {
    start: HostTime,
}

impl SimClock {
    fn host(&self, t: f64) -> HostTime {
        let d = (t * 1e9).round() as i64;
        HostTime { mono_ns: (self.start.mono_ns as i64 + d) as u64, real_ns: (self.start.real_ns as i64 + d) as u64 }
    }
}

/// The optical frame of a camera stream in its `<cam>_link` frame (x forward, y left, z up):
/// z forward, x right, y down.
pub fn optical_in_link() -> Quat {
    Quat::from_euler(-std::f64::consts::FRAC_PI_2, 0.0, -std::f64::consts::FRAC_PI_2)
}

fn arc(s: &str) -> Arc<str> {
    Arc::from(s)
}

pub(crate) fn profile_name(p: &D435Profile) -> &'static str {
    if *p == D435Profile::full() {
        "full"
    } else if *p == D435Profile::small() {
        "small"
    } else {
        "custom"
    }
}

fn to_intrinsics(k: &CameraIntrinsics) -> Intrinsics {
    Intrinsics {
        width: k.width,
        height: k.height,
        fx: k.fx,
        fy: k.fy,
        ppx: k.ppx,
        ppy: k.ppy,
        model: "plumb_bob".into(),
        coeffs: k.coeffs.to_vec(),
    }
}

/// Intrinsics of one of a D435's streams (`color`, `depth`, `infra1`, `infra2`).
pub(crate) fn stream_intrinsics(p: &D435Profile, stream: &str) -> Intrinsics {
    match stream {
        "color" => to_intrinsics(&p.color_intrinsics()),
        // Depth is registered to the left imager; both imagers share the rectified intrinsics.
        _ => to_intrinsics(&p.depth_intrinsics()),
    }
}

/// Pose of a stream's optical frame in the camera's `<cam>_link`.
pub(crate) fn stream_pose_in_link(stream: &str) -> Pose {
    let depth = Pose::new(crate::geom::Vec3::ZERO, optical_in_link());
    match stream {
        "color" => depth.compose(&camera::depth_from_color()),
        "infra2" => depth.compose(&camera::depth_from_ir2()),
        _ => depth,
    }
}

/// What a device contributes to the manifest and to its file.
pub(crate) struct DevicePlan {
    pub name: String,
    pub info: DeviceInfo,
    pub streams: Vec<(StreamDef, StreamInfo)>,
    pub frames: Vec<StaticTransform>,
}

fn stream(topic: &str, ty: &str, qos: Qos, device: &str, frame: &str, rate: f64, domain: TimeDomain) -> (StreamDef, StreamInfo) {
    (
        StreamDef::new(topic, ty, qos),
        StreamInfo {
            device: device.into(),
            ros_type: ty.into(),
            frame_id: frame.into(),
            nominal_rate_hz: rate,
            time_domain: domain,
            messages: 0,
        },
    )
}

fn base_info(d: &DeviceConfig, model: &str) -> DeviceInfo {
    DeviceInfo {
        kind: d.kind.as_str().into(),
        model: model.into(),
        serial: d.serial.clone().unwrap_or_default(),
        firmware: format!("sensorbox-sim {}", env!("CARGO_PKG_VERSION")),
        files: Vec::new(),
        extrinsics: d.mount.pose(),
        intrinsics: BTreeMap::new(),
        depth_scale: None,
        details: BTreeMap::new(),
        drops_source: 0,
        drops_queue: 0,
    }
}

const IMU_RATE: f64 = 400.0;
const MAG_RATE: f64 = 100.0;
const T265_RATE: f64 = 200.0;
const GNSS_RATE: f64 = 10.0;
const TRUTH_RATE: f64 = 100.0;

/// Camera stream names in realsense-ros order.
pub(crate) const CAMERA_STREAMS: [&str; 4] = ["color", "depth", "infra1", "infra2"];

pub(crate) fn camera_topics(cam: &str, s: &str) -> (String, String) {
    let image = match s {
        "color" => format!("/{cam}/color/image_raw"),
        other => format!("/{cam}/{other}/image_rect_raw"),
    };
    (image, format!("/{cam}/{s}/camera_info"))
}

pub(crate) fn plan_device(d: &DeviceConfig, profile: &D435Profile) -> Result<DevicePlan, SimError> {
    let name = d.name.as_str();
    let link = format!("{name}_link");
    let mut frames = vec![StaticTransform { parent: "sb".into(), child: link.clone(), pose: d.mount.pose() }];
    let mut streams = Vec::new();
    let info = match d.kind {
        DeviceKind::SimD435 => {
            let mut info = base_info(d, "Intel RealSense D435");
            info.depth_scale = Some(camera::DEPTH_SCALE_M);
            let fps = profile.fps as f64;
            // librealsense global time puts the frames on the host clock (camera_time.rs).
            let domain = if d.sim_global_time() { TimeDomain::Host } else { TimeDomain::Device };
            info.details.insert("global_time".into(), d.sim_global_time().to_string());
            for s in CAMERA_STREAMS {
                let frame = format!("{name}_{s}_optical_frame");
                frames.push(StaticTransform { parent: link.clone(), child: frame.clone(), pose: stream_pose_in_link(s) });
                let (image, cinfo) = camera_topics(name, s);
                streams.push(stream(&image, "sensor_msgs/msg/Image", Qos::SensorData, name, &frame, fps, domain));
                streams.push(stream(&cinfo, "sensor_msgs/msg/CameraInfo", Qos::SensorData, name, &frame, fps, domain));
                info.intrinsics.insert(s.to_string(), stream_intrinsics(profile, s));
            }
            info.details.insert("profile".into(), profile_name(profile).to_string());
            info.details.insert("usb_type".into(), "3.2 (simulated)".into());
            info
        }
        DeviceKind::SimT265 => {
            let frame = format!("{name}_pose_frame");
            frames[0].child = frame.clone();
            streams.push(stream(&format!("/{name}/odom/sample"), "nav_msgs/msg/Odometry", Qos::Reliable, name, &format!("{name}_odom_frame"), T265_RATE, TimeDomain::Device));
            base_info(d, "Intel RealSense T265")
        }
        // The serial devices run their real producers against emulators (`sim::serial`); the
        // manifest entry is replaced by the producer's own once it is open.
        DeviceKind::SimMti300 => {
            streams.push(stream("/imu/data", "sensor_msgs/msg/Imu", Qos::Reliable, name, &link, IMU_RATE, TimeDomain::Device));
            streams.push(stream("/imu/mag", "sensor_msgs/msg/MagneticField", Qos::Reliable, name, &link, MAG_RATE, TimeDomain::Device));
            streams.push(stream("/imu/raw", crate::session::ros2::encode::RAW_BYTES_TYPE, Qos::Reliable, name, &link, 0.0, TimeDomain::Host));
            let mut info = base_info(d, "Xsens MTi-300-2A8G4");
            info.details.insert("baud".into(), d.baud.unwrap_or(460_800).to_string());
            info
        }
        DeviceKind::SimZedF9p => {
            streams.push(stream("/gnss/fix", "sensor_msgs/msg/NavSatFix", Qos::Reliable, name, &link, GNSS_RATE, TimeDomain::Gnss));
            streams.push(stream("/gnss/vel", "geometry_msgs/msg/TwistWithCovarianceStamped", Qos::Reliable, name, &link, GNSS_RATE, TimeDomain::Gnss));
            streams.push(stream("/gnss/rtk", "diagnostic_msgs/msg/DiagnosticStatus", Qos::Reliable, name, &link, GNSS_RATE, TimeDomain::Gnss));
            streams.push(stream("/gnss/raw", crate::session::ros2::encode::RAW_BYTES_TYPE, Qos::Reliable, name, &link, 0.0, TimeDomain::Host));
            base_info(d, "u-blox ZED-F9P")
        }
        DeviceKind::SimGroundTruth => {
            frames.clear();
            streams.push(stream("/ground_truth/odom", "nav_msgs/msg/Odometry", Qos::Reliable, name, "w", TRUTH_RATE, TimeDomain::Host));
            base_info(d, "simulator ground truth")
        }
        other => return Err(SimError::RealDevice(d.name.clone(), other.as_str())),
    };
    Ok(DevicePlan { name: name.to_string(), info, streams, frames })
}

/// Turns motion-sensor measurements into arrivals on the host.
fn measurement_source(ms: Vec<SimMeasurement>, topic: &str, frame: &str, clock: SimClock) -> Source {
    let (topic, frame) = (StreamId::new(topic), arc(frame));
    Box::new(ms.into_iter().map(move |m| {
        let host = clock.host(m.true_t + m.latency_s);
        let device_time = match m.device_time.domain {
            // Ground truth is stamped with the exact time on the session clock.
            TimeDomain::Host => DeviceTime { domain: TimeDomain::Host, ns: clock.host(m.true_t).real_ns as i64 },
            _ => m.device_time,
        };
        Arrival {
            host,
            samples: vec![Sample { stream: topic.clone(), seq: m.seq, device_time, host_time: host, stamp_ns: 0, frame_id: frame.clone(), payload: m.payload }],
        }
    }))
}

/// The first error of an emulator-backed source; the run fails with it at the end.
type SourceError = Arc<std::sync::Mutex<Option<crate::daemon::device::DeviceError>>>;

/// An emulator-backed serial device (`sim::serial`) as a source. A device error ends the
/// source and is kept in `error`, so the run reports it instead of a short stream.
fn serial_source(
    d: &DeviceConfig,
    error: SourceError,
    mut next: impl FnMut() -> Result<Option<(HostTime, Vec<Sample>)>, crate::daemon::device::DeviceError> + Send + 'static,
) -> Source {
    let name = d.name.clone();
    Box::new(std::iter::from_fn(move || match next() {
        Ok(Some((host, samples))) => Some(Arrival { host, samples }),
        Ok(None) => None,
        Err(e) => {
            tracing::error!(device = %name, error = %e, "simulated serial device stopped");
            if let Ok(mut slot) = error.lock() {
                slot.get_or_insert(e);
            }
            None
        }
    }))
}

/// Topic, camera_info topic, frame id and intrinsics of each of a D435's four image streams.
pub(crate) type CameraTopics = Vec<(StreamId, StreamId, Arc<str>, Arc<Intrinsics>)>;

pub(crate) fn camera_stream_topics(cam: &str, profile: &D435Profile) -> CameraTopics {
    CAMERA_STREAMS
        .iter()
        .map(|s| {
            let (i, c) = camera_topics(cam, s);
            (StreamId::new(&i), StreamId::new(&c), arc(&format!("{cam}_{s}_optical_frame")), Arc::new(stream_intrinsics(profile, s)))
        })
        .collect()
}

/// The samples of one D435 frame set as they reach the host: each kept image (colour, depth,
/// IR1, IR2, in `CAMERA_STREAMS` order) with its camera_info, timestamped as librealsense would
/// for a frame rendered at true time `t` plus the stream's phase (device or global time,
/// [`CameraTimestamps`]). `stamp_ns` is left 0 for the caller's estimator.
pub(crate) fn frameset_samples(
    topics: &CameraTopics,
    images: [(bool, f64, Arc<[u8]>); 4],
    timestamps: &CameraTimestamps,
    t: f64,
    seq: u64,
    host: HostTime,
) -> Vec<Sample> {
    const FORMATS: [PixelFormat; 4] = [PixelFormat::Rgb8, PixelFormat::Z16, PixelFormat::Y8, PixelFormat::Y8];
    let mut samples = Vec::with_capacity(8);
    for (i, (keep, phase, data)) in images.into_iter().enumerate() {
        if !keep {
            continue;
        }
        let (image_topic, info_topic, frame, k_info) = &topics[i];
        let format = FORMATS[i];
        let device_time = timestamps.device_time(t + phase);
        let image = Image { width: k_info.width, height: k_info.height, format, step: k_info.width * format.bytes_per_pixel(), data };
        for (stream, payload) in [(image_topic, Payload::Image(image)), (info_topic, Payload::CameraInfo(k_info.clone()))] {
            samples.push(Sample { stream: stream.clone(), seq, device_time, host_time: host, stamp_ns: 0, frame_id: frame.clone(), payload });
        }
    }
    samples
}

/// A camera rendering its framesets on its own thread, `queue` framesets ahead of the writer.
#[allow(clippy::too_many_arguments)]
fn camera_source(
    d: &DeviceConfig,
    profile: D435Profile,
    mount: Pose,
    scene: Arc<Vineyard>,
    traj: Arc<Trajectory>,
    clock: SimClock,
    drop_p: f64,
    mut rng: Rng,
) -> Source {
    let (tx, rx) = bounded::<Arrival>(2);
    let name = d.name.clone();
    let global_time = d.sim_global_time();
    std::thread::Builder::new()
        .name(format!("render-{name}"))
        .spawn(move || {
            let dev_clock = DeviceClock::random(&mut rng, 30.0);
            let timestamps = CameraTimestamps::new(&rng, dev_clock, global_time, clock.start.real_ns as i64);
            let mut cam = D435Sim::new(profile, &mut rng.fork("render"));
            // One render thread per camera already; more would only contend for the cores.
            cam.threads = 1;
            let topics = camera_stream_topics(&name, &profile);
            let depth_optical = mount.compose(&stream_pose_in_link("depth"));
            // Colour and stereo sensors free-run on the camera's clock, a few ms apart.
            let color_phase = rng.range(0.0005, 0.003);
            let period = 1.0 / profile.fps as f64;
            let first = rng.range(0.0, period);
            for k in 0u64.. {
                let t = dev_clock.true_time(dev_clock.offset_s + first + k as f64 * period);
                if t > traj.duration() {
                    break;
                }
                let drop_stereo = rng.chance(drop_p);
                let drop_color = rng.chance(drop_p);
                if drop_stereo && drop_color {
                    continue;
                }
                let truth = traj.at(t);
                let world_from_depth = Pose::new(truth.position, truth.orientation).compose(&depth_optical);
                let frames: D435Frames = cam.render(&scene, &world_from_depth, t);
                // USB 3 transfer of ~3 MB plus librealsense's processing: 15-35 ms.
                let latency = 0.015 + rng.range(0.0, 0.02);
                let host = clock.host(t + latency);
                let depth: Vec<u8> = frames.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
                let images = [
                    (!drop_color, color_phase, Arc::from(frames.color)),
                    (!drop_stereo, 0.0, Arc::from(depth)),
                    (!drop_stereo, 0.0, Arc::from(frames.ir1)),
                    (!drop_stereo, 0.0, Arc::from(frames.ir2)),
                ];
                let samples = frameset_samples(&topics, images, &timestamps, t, k, host);
                if tx.send(Arrival { host, samples }).is_err() {
                    return; // the writer stopped
                }
            }
        })
        .expect("spawn render thread");
    Box::new(ReceiverIter(rx))
}

struct ReceiverIter(Receiver<Arrival>);
impl Iterator for ReceiverIter {
    type Item = Arrival;
    fn next(&mut self) -> Option<Arrival> {
        self.0.recv().ok()
    }
}

/// What a run produced.
#[derive(Debug)]
pub struct SimOutcome {
    pub session_dir: PathBuf,
    pub manifest: Manifest,
    pub duration: f64,
}

pub fn run(opts: &SimOptions) -> Result<SimOutcome, SimError> {
    let cfg = &opts.config;
    let sim = &cfg.sim;
    let root = Rng::new(sim.seed);
    let layout = VineyardLayout::paper_block(&mut root.fork("layout"));
    let params = TrajectoryParams { speed: sim.speed, ..TrajectoryParams::default() };
    let duration = match opts.duration {
        Some(d) if d <= 0.0 || !d.is_finite() => return Err(SimError::Duration(d)),
        Some(d) => d,
        None => f64::INFINITY,
    };
    let traj = Arc::new(Trajectory::generate(&layout, &params, duration));
    let duration = traj.duration();
    let profile = D435Profile::of(sim.profile);
    info!(seed = sim.seed, duration_s = duration, loop_m = traj.loop_length, profile = profile_name(&profile), "simulating the vineyard loop");
    let scene = Arc::new(Vineyard::new(&layout, &mut root.fork("scene")));

    let mut manifest = Manifest::default();
    manifest.session.simulated = true;
    manifest.session.seed = Some(sim.seed);
    manifest.config = toml::Table::try_from(cfg).unwrap_or_default();
    let mut plans = Vec::new();
    for d in &cfg.devices {
        let plan = plan_device(d, &profile)?;
        manifest.devices.insert(plan.name.clone(), plan.info.clone());
        for (def, info) in &plan.streams {
            manifest.streams.insert(def.topic.clone(), info.clone());
        }
        manifest.frames.extend(plan.frames.iter().cloned());
        plans.push(plan);
    }
    // The simulated run starts on a whole second of the session clock, so GNSS epochs (on the
    // GNSS time grid) fall at the same simulated instants for a seed, run after run.
    let now = HostTime::now();
    let shift = 1_000_000_000 - now.real_ns % 1_000_000_000;
    let start = HostTime { mono_ns: now.mono_ns + shift, real_ns: now.real_ns + shift };
    let clock = SimClock { start };
    let mut recording = Recording::create(&opts.out_root, &opts.name, "", "sensorbox sim", start, manifest)?;
    recording.manifest.config.insert("sim_layout".into(), toml::Value::try_from(&layout).unwrap_or(toml::Value::Boolean(false)));

    let mut writers = Vec::new();
    let mut sources: Vec<Source> = Vec::new();
    let schedule = sensors::rtk_schedule(duration);
    let source_error: SourceError = Arc::default();
    for (plan, d) in plans.iter().zip(&cfg.devices) {
        let opts_w = cfg.recording.writer_options(d.compression);
        let defs = plan.streams.iter().map(|(s, _)| s.clone()).collect();
        writers.push(DeviceWriter::create(&recording.dir, &plan.name, opts_w, defs, plan.frames.clone())?);
        let mount = d.mount.pose();
        let mut rng = root.fork(&d.name);
        let source: Source = match d.kind {
            DeviceKind::SimD435 => camera_source(d, profile, mount, scene.clone(), traj.clone(), clock, sim.frame_drop_probability, rng),
            DeviceKind::SimT265 => {
                let ms = sensors::simulate_t265(&traj, &mount, T265_RATE, &sensors::T265Errors::default(), &mut rng);
                measurement_source(ms, &format!("/{}/odom/sample", d.name), &format!("{}_odom_frame", d.name), clock)
            }
            DeviceKind::SimMti300 => {
                let out = sensors::simulate_imu(&traj, &layout, &mount, IMU_RATE, MAG_RATE, &sensors::ImuErrors::default(), &mut rng);
                let mut imu = serial::OfflineImu::new(d, out, start)?;
                let info = imu.describe().info;
                recording.manifest.devices.insert(plan.name.clone(), info);
                serial_source(d, source_error.clone(), move || imu.next_arrival())
            }
            DeviceKind::SimZedF9p => {
                let errors = sensors::GnssErrors { baseline_km: sim.rtk_baseline_km, ..Default::default() };
                let ms = sensors::simulate_gnss(&traj, &layout, &mount, start.real_ns as i64, GNSS_RATE, &errors, &schedule, &mut rng);
                let mut gnss = serial::OfflineGnss::new(d, ms, start)?;
                let info = gnss.describe().info;
                recording.manifest.devices.insert(plan.name.clone(), info);
                serial_source(d, source_error.clone(), move || gnss.next_arrival())
            }
            DeviceKind::SimGroundTruth => measurement_source(sensors::simulate_ground_truth(&traj, TRUTH_RATE), "/ground_truth/odom", "w", clock),
            other => return Err(SimError::RealDevice(d.name.clone(), other.as_str())),
        };
        sources.push(source);
    }
    recording.manifest.config.insert(
        "sim_rtk_schedule".into(),
        toml::Value::try_from(BTreeMap::from([("spans", schedule.iter().map(|s| vec![s.start, s.end.min(1e12)]).collect::<Vec<_>>())]))
            .unwrap_or(toml::Value::Boolean(false)),
    );

    // Merge every source by host receive time, as a live recorder would see them.
    let mut heads: Vec<Option<Arrival>> = sources.iter_mut().map(|s| s.next()).collect();
    let mut heap: BinaryHeap<Reverse<(u64, usize)>> =
        heads.iter().enumerate().filter_map(|(i, h)| h.as_ref().map(|a| Reverse((a.host.real_ns, i)))).collect();
    let mut stamps: HashMap<StreamId, StampEstimator> = HashMap::new();
    let mut next_progress = 0.1;
    let mut result = Ok(());
    while let Some(Reverse((_, i))) = heap.pop() {
        let arrival = heads[i].take().expect("queued head");
        for mut s in arrival.samples {
            s.stamp_ns = stamps.entry(s.stream.clone()).or_insert_with(|| StampEstimator::new(10.0)).stamp(s.device_time, s.host_time.real_ns);
            if let Err(e) = writers[i].write(&s) {
                result = Err(e);
                break;
            }
        }
        if result.is_err() {
            break;
        }
        let t = (arrival.host.real_ns - start.real_ns) as f64 * 1e-9;
        if t >= next_progress * duration {
            info!(progress = format!("{:.0} %", next_progress * 100.0), sim_time_s = format!("{t:.1}"), "recording");
            next_progress += 0.1;
        }
        heads[i] = sources[i].next();
        if let Some(a) = &heads[i] {
            heap.push(Reverse((a.host.real_ns, i)));
        }
    }
    drop(sources); // stops the render threads and the emulators
    let device_err = source_error.lock().ok().and_then(|mut s| s.take());
    let mut finish_err = None;
    for w in writers {
        match w.finish() {
            Ok(summary) => recording.apply_summary(&summary),
            Err(e) => finish_err = Some(e),
        }
    }
    let stop = clock.host(duration);
    let ok = result.is_ok() && finish_err.is_none() && device_err.is_none();
    let dir = recording.dir.clone();
    let manifest = recording.finish(stop, ok)?;
    result?;
    if let Some(e) = device_err {
        return Err(e.into());
    }
    if let Some(e) = finish_err {
        return Err(e.into());
    }
    Ok(SimOutcome { session_dir: dir, manifest, duration })
}
