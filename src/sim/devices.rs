//! The simulator as a device family: every `sim-*` kind opened through the one device table
//! (`devices::open`, via [`DeviceFamily`]), live in the daemon and offline in `sensorbox sim`
//! alike. The devices produce what the simulator's models produce (`sensors`, `camera`), on
//! the real devices' schedules: frame numbers, device clocks, rates, sizes and drops are those
//! of a real device, and host times are read from the device's [`Clock`] as samples are handed
//! over. The serial kinds are the real producers reading byte-level emulators (`serial`).
//!
//! Two pacings, one set of devices ([`Pacing`]):
//! - live: the wall clock; the trajectory is one loop around the row, driven again after each
//!   lap (device clocks keep running; the noise of a lap repeats, which is documented, not
//!   hidden). Each frame is rendered for its own instant, ahead of the camera's schedule, on a
//!   low-priority worker (`render_ahead`); a frame set not rendered by its delivery instant is
//!   dropped and counted, as a starved USB camera drops it (full-profile depth takes longer than
//!   a frame period on a small machine: there most frames are dropped, and `status` and the log
//!   say so);
//! - offline: each device on its own virtual clock (`clock::VirtualClock`), one pass over the
//!   trajectory, each frame rendered at its own instant.

use std::collections::HashMap;
use std::sync::Arc;

use super::camera::{self, D435Profile, D435Sim};
use crate::camera::CameraModel;
use super::camera_time::CameraTimestamps;
use super::clock::VirtualClock;
use super::render_ahead::{RenderAhead, Schedule};
use crate::rng::Rng;
use super::sensors::{self, DeviceClock, SimMeasurement};
use super::serial;
use super::world::{SimWorld, GNSS_RATE, IMU_RATE, MAG_RATE, T265_RATE, TRUTH_RATE};
use crate::config::{DeviceConfig, DeviceKind};
use crate::devices::camera_streams::depth_optical_in_link;
use crate::session::topics::{self, camera_topics, optical_frame, CAMERA_STREAMS};
use crate::devices::{stream_with_qos, wall_clock, Clock, DeviceDescription, DeviceError, DeviceFamily, Producer};
use crate::geom::Pose;
use crate::sample::*;
use crate::session::manifest::DeviceInfo;
use crate::session::ros2::encode::{StaticTransform, RAW_BYTES_TYPE};
use crate::session::ros2::Qos;
use crate::timesync::StampEstimator;

/// How the simulated devices keep time (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// The daemon's simulated box: the wall clock, lap after lap, frames rendered ahead.
    Live,
    /// `sensorbox sim`: a virtual clock per device, one pass, each frame rendered exactly.
    Offline,
}

/// The simulated devices of one world.
pub struct SimDevices {
    world: Arc<SimWorld>,
    pacing: Pacing,
}

impl SimDevices {
    pub fn new(world: Arc<SimWorld>, pacing: Pacing) -> Self {
        SimDevices { world, pacing }
    }

    pub fn world(&self) -> &Arc<SimWorld> {
        &self.world
    }

    /// A device's clock: the wall clock live; offline its own virtual clock, at true time 0.
    fn clock(&self) -> Arc<dyn Clock> {
        match self.pacing {
            Pacing::Live => wall_clock(),
            Pacing::Offline => Arc::new(VirtualClock::new(self.world.start)),
        }
    }
}

impl DeviceFamily for SimDevices {
    fn open(&self, cfg: &DeviceConfig) -> Result<Box<dyn Producer>, DeviceError> {
        let world = &self.world;
        let name = cfg.name.as_str();
        let repeat = self.pacing == Pacing::Live;
        let (items, desc): (Vec<(StreamId, Arc<str>, SimMeasurement)>, _) = match cfg.kind {
            DeviceKind::SimD435 => return Ok(Box::new(SimD435::new(cfg, describe(cfg, &profile(world))?, world.clone(), self.clock(), self.pacing))),
            DeviceKind::SimMti300 | DeviceKind::SimZedF9p => return serial::open(cfg, world, self.pacing),
            DeviceKind::SimT265 => {
                let topic = StreamId::new(&topics::odometry_topic(name));
                let frame: Arc<str> = Arc::from(format!("{name}_odom_frame"));
                (world.t265_measurements(cfg).into_iter().map(|m| (topic.clone(), frame.clone(), m)).collect(), describe(cfg, &profile(world))?)
            }
            DeviceKind::SimGroundTruth => {
                let topic = StreamId::new(topics::GROUND_TRUTH_ODOM);
                let frame: Arc<str> = Arc::from("w");
                (sensors::simulate_ground_truth(&world.traj, TRUTH_RATE).into_iter().map(|m| (topic.clone(), frame.clone(), m)).collect(), describe(cfg, &profile(world))?)
            }
            other => {
                return Err(DeviceError::NotBuiltIn { device: name.into(), kind: other.as_str().into(), why: "a real device kind, not a simulated one".into() })
            }
        };
        let mut per_lap = HashMap::new();
        for (s, _, _) in &items {
            *per_lap.entry(s.clone()).or_insert(0u64) += 1;
        }
        Ok(Box::new(Replay { desc, world: world.clone(), clock: self.clock(), items, idx: None, lap: 0, lap_s: lap_seconds(world), repeat, per_lap, stamps: HashMap::new() }))
    }
}

/// Length of one lap, rounded up to a whole 100 ms so GNSS epochs stay on their grid.
pub(crate) fn lap_seconds(world: &SimWorld) -> f64 {
    ((world.traj.duration() * 10.0).ceil() + 1.0) / 10.0
}

pub fn profile(world: &SimWorld) -> D435Profile {
    D435Profile::of(world.config.profile)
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

fn to_intrinsics(k: &CameraModel) -> Intrinsics {
    Intrinsics { width: k.width, height: k.height, fx: k.fx, fy: k.fy, ppx: k.ppx, ppy: k.ppy, model: "plumb_bob".into(), coeffs: k.coeffs.to_vec() }
}

/// Intrinsics of one of a D435's streams (`color`, `depth`, `infra1`, `infra2`).
pub(crate) fn stream_intrinsics(p: &D435Profile, stream: &str) -> Intrinsics {
    match stream {
        "color" => to_intrinsics(&p.color_intrinsics()),
        // Depth is registered to the left imager; both imagers share the rectified intrinsics.
        _ => to_intrinsics(&p.depth_intrinsics()),
    }
}

/// Pose of a simulated D435 stream's optical frame in the camera's `<cam>_link`.
pub(crate) fn stream_pose_in_link(stream: &str) -> Pose {
    let depth = depth_optical_in_link();
    match stream {
        "color" => depth.compose(&camera::depth_from_color()),
        "infra2" => depth.compose(&camera::depth_from_ir2()),
        _ => depth,
    }
}

/// The real devices' manifest entry, but for the firmware: the simulator's version.
fn base_info(d: &DeviceConfig, model: &str) -> DeviceInfo {
    DeviceInfo { firmware: format!("sensorbox-sim {}", env!("CARGO_PKG_VERSION")), ..crate::devices::base_info(d, model) }
}

/// What a simulated device will write, before it is open. The serial kinds' entry is replaced
/// by their producer's own once they are open (it names what the emulator answered).
pub fn describe(d: &DeviceConfig, profile: &D435Profile) -> Result<DeviceDescription, DeviceError> {
    let name = d.name.as_str();
    let link = topics::link_frame(name);
    let mut frames = vec![StaticTransform { parent: topics::BOX_FRAME.into(), child: link.clone(), pose: d.mount.pose() }];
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
                let frame = optical_frame(name, s);
                frames.push(StaticTransform { parent: link.clone(), child: frame.clone(), pose: stream_pose_in_link(s) });
                let (image, cinfo) = camera_topics(name, s);
                streams.push(stream_with_qos(&image, "sensor_msgs/msg/Image", Qos::SensorData, name, &frame, fps, domain));
                streams.push(stream_with_qos(&cinfo, "sensor_msgs/msg/CameraInfo", Qos::SensorData, name, &frame, fps, domain));
                info.intrinsics.insert(s.to_string(), stream_intrinsics(profile, s));
            }
            info.details.insert("profile".into(), profile_name(profile).to_string());
            info.details.insert("usb_type".into(), "3.2 (simulated)".into());
            info
        }
        DeviceKind::SimT265 => {
            let frame = format!("{name}_pose_frame");
            frames[0].child = frame.clone();
            streams.push(stream_with_qos(&topics::odometry_topic(name), "nav_msgs/msg/Odometry", Qos::Reliable, name, &format!("{name}_odom_frame"), T265_RATE, TimeDomain::Device));
            base_info(d, "Intel RealSense T265")
        }
        DeviceKind::SimMti300 => {
            streams.push(stream_with_qos(topics::IMU_DATA, "sensor_msgs/msg/Imu", Qos::Reliable, name, &link, IMU_RATE, TimeDomain::Device));
            streams.push(stream_with_qos(topics::IMU_MAG, "sensor_msgs/msg/MagneticField", Qos::Reliable, name, &link, MAG_RATE, TimeDomain::Device));
            streams.push(stream_with_qos(topics::IMU_RAW, RAW_BYTES_TYPE, Qos::Reliable, name, &link, 0.0, TimeDomain::Host));
            let mut info = base_info(d, "Xsens MTi-300-2A8G4");
            info.details.insert("baud".into(), d.baud.unwrap_or(460_800).to_string());
            info
        }
        DeviceKind::SimZedF9p => {
            streams.push(stream_with_qos(topics::GNSS_FIX, "sensor_msgs/msg/NavSatFix", Qos::Reliable, name, &link, GNSS_RATE, TimeDomain::Gnss));
            streams.push(stream_with_qos(topics::GNSS_VEL, "geometry_msgs/msg/TwistWithCovarianceStamped", Qos::Reliable, name, &link, GNSS_RATE, TimeDomain::Gnss));
            streams.push(stream_with_qos(topics::GNSS_RTK, "diagnostic_msgs/msg/DiagnosticStatus", Qos::Reliable, name, &link, GNSS_RATE, TimeDomain::Gnss));
            streams.push(stream_with_qos(topics::GNSS_RAW, RAW_BYTES_TYPE, Qos::Reliable, name, &link, 0.0, TimeDomain::Host));
            base_info(d, "u-blox ZED-F9P")
        }
        DeviceKind::SimGroundTruth => {
            frames.clear();
            streams.push(stream_with_qos(topics::GROUND_TRUTH_ODOM, "nav_msgs/msg/Odometry", Qos::Reliable, name, topics::WORLD_FRAME, TRUTH_RATE, TimeDomain::Host));
            base_info(d, "simulator ground truth")
        }
        other => return Err(DeviceError::NotBuiltIn { device: name.into(), kind: other.as_str().into(), why: "a real device kind, not a simulated one".into() }),
    };
    Ok(DeviceDescription { name: name.to_string(), info, streams, frames })
}

/// A motion model's measurements handed out at their true times plus latency.
struct Replay {
    desc: DeviceDescription,
    world: Arc<SimWorld>,
    clock: Arc<dyn Clock>,
    items: Vec<(StreamId, Arc<str>, SimMeasurement)>,
    /// Next item; `None` before the first call.
    idx: Option<usize>,
    lap: u64,
    lap_s: f64,
    /// Live: drive the trajectory again after each lap; offline: end after one.
    repeat: bool,
    /// Samples per stream in one lap: sequence numbers continue across laps.
    per_lap: HashMap<StreamId, u64>,
    stamps: HashMap<StreamId, StampEstimator>,
}

impl Producer for Replay {
    fn describe(&self) -> DeviceDescription {
        self.desc.clone()
    }

    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        let ended = || DeviceError::Ended { device: self.desc.name.clone() };
        if self.items.is_empty() {
            return Err(ended());
        }
        // A device that starts streaming does not emit the past: skip what was due before the
        // first call (live, building the world and the other devices takes a moment).
        let mut idx = self.idx.unwrap_or_else(|| {
            let now_t = (self.clock.now().mono_ns.saturating_sub(self.world.start.mono_ns)) as f64 * 1e-9;
            self.items.partition_point(|(_, _, m)| m.true_t + m.latency_s < now_t)
        });
        if idx >= self.items.len() {
            if !self.repeat {
                return Err(ended());
            }
            idx = 0;
            self.lap += 1;
        }
        self.idx = Some(idx + 1);
        let (stream, frame, m) = &self.items[idx];
        let lap_off = self.lap as f64 * self.lap_s;
        self.clock.sleep_until(self.world.host(lap_off + m.true_t + m.latency_s).mono_ns);
        let host = self.clock.now();
        let lap_ns = (lap_off * 1e9).round() as i64;
        let device_time = match m.device_time.domain {
            // Ground truth is stamped with the exact time on the session clock.
            TimeDomain::Host => DeviceTime { domain: TimeDomain::Host, ns: self.world.host(lap_off + m.true_t).real_ns as i64 },
            d => DeviceTime { domain: d, ns: m.device_time.ns + lap_ns },
        };
        let stamp_ns = self.stamps.entry(stream.clone()).or_insert_with(|| StampEstimator::new(10.0)).stamp(device_time, host.real_ns);
        Ok(vec![Sample {
            stream: stream.clone(),
            seq: m.seq + self.lap * self.per_lap[stream],
            device_time,
            host_time: host,
            stamp_ns,
            frame_id: frame.clone(),
            payload: m.payload.clone(),
        }])
    }
}

/// Topic, camera_info topic, frame id and intrinsics of each of a D435's four image streams.
pub(crate) type CameraTopics = Vec<(StreamId, StreamId, Arc<str>, Arc<Intrinsics>)>;

pub(crate) fn camera_stream_topics(cam: &str, profile: &D435Profile) -> CameraTopics {
    CAMERA_STREAMS
        .iter()
        .map(|s| {
            let (i, c) = camera_topics(cam, s);
            (StreamId::new(&i), StreamId::new(&c), Arc::from(optical_frame(cam, s)), Arc::new(stream_intrinsics(profile, s)))
        })
        .collect()
}

/// The samples of one D435 frame set as they reach the host: each kept image (colour, depth,
/// IR1, IR2, in `CAMERA_STREAMS` order) with its camera_info, timestamped as librealsense would
/// for a frame rendered at true time `t` plus the stream's phase (device or global time,
/// [`CameraTimestamps`]). `stamp_ns` is left 0 for the caller's estimator.
pub(crate) fn frameset_samples(topics: &CameraTopics, images: [(bool, f64, FrameBuf); 4], timestamps: &CameraTimestamps, t: f64, seq: u64, host: HostTime) -> Vec<Sample> {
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

/// A camera's rendered images, as its streams carry them.
struct Rendered {
    color: FrameBuf,
    depth: FrameBuf,
    ir1: FrameBuf,
    ir2: FrameBuf,
}

impl Rendered {
    fn of(f: camera::D435Frames) -> Rendered {
        Rendered {
            color: FrameBuf::from(f.color),
            // Little-endian depth written straight into the frame (no Vec in between).
            depth: FrameBuf::new(f.depth.len() * 2, |p| p.chunks_exact_mut(2).zip(&f.depth).for_each(|(b, d)| b.copy_from_slice(&d.to_le_bytes()))),
            ir1: FrameBuf::from(f.ir1),
            ir2: FrameBuf::from(f.ir2),
        }
    }
}

/// Where a camera's images come from.
enum Render {
    /// Each frame rendered at its own instant (offline), from the depth optical frame's pose
    /// in `sb`.
    Exact(Box<D435Sim>, Pose),
    /// Rendered ahead for their own instants by a worker thread (live).
    Ahead(Arc<RenderAhead<Rendered>>),
}

/// The earliest a frame set reaches the host after its instant (USB 3 transfer of ~3 MB plus
/// librealsense's processing: 15-35 ms).
const MIN_LATENCY_S: f64 = 0.015;
const LATENCY_SPREAD_S: f64 = 0.02;

/// A camera's frame instants: frame `k` at device time `offset + first + k * period`.
#[derive(Debug, Clone, Copy)]
struct FrameTimes {
    clock: DeviceClock,
    first: f64,
    period: f64,
}

impl FrameTimes {
    /// True time of frame `k`.
    fn at(&self, k: u64) -> f64 {
        self.clock.true_time(self.clock.offset_s + self.first + k as f64 * self.period)
    }
}

/// The live worker's deadline: frame `k` must be ready by its earliest delivery.
struct LiveSchedule {
    times: FrameTimes,
    world: Arc<SimWorld>,
}

impl Schedule for LiveSchedule {
    fn seconds_until_due(&self, k: u64) -> f64 {
        let due = self.world.host(self.times.at(k) + MIN_LATENCY_S).mono_ns as i64;
        (due - HostTime::now().mono_ns as i64) as f64 * 1e-9
    }
}

/// The simulated D435: colour and stereo sensors free-running on the camera's clock, a few ms
/// apart, each frame set dropped as a whole or in part, delivered 15-35 ms after its instant.
struct SimD435 {
    desc: DeviceDescription,
    world: Arc<SimWorld>,
    clock: Arc<dyn Clock>,
    render: Render,
    topics: CameraTopics,
    dev_clock: DeviceClock,
    timestamps: CameraTimestamps,
    times: FrameTimes,
    color_phase: f64,
    drop_p: f64,
    rng: Rng,
    /// Next frame number; `None` before the first call.
    k: Option<u64>,
    /// Offline: the true time after which the camera has no more frames.
    end: Option<f64>,
    stamps: HashMap<StreamId, StampEstimator>,
    /// Live: the window of the late-rendering warning.
    late_window: LateWindow,
}

impl SimD435 {
    fn new(cfg: &DeviceConfig, desc: DeviceDescription, world: Arc<SimWorld>, clock: Arc<dyn Clock>, pacing: Pacing) -> SimD435 {
        let profile = profile(&world);
        let mut rng = world.root.fork(&cfg.name);
        let dev_clock = DeviceClock::random(&mut rng, 30.0);
        let timestamps = CameraTimestamps::new(&rng, dev_clock, cfg.sim_global_time(), world.start.real_ns as i64);
        let mut render_rng = rng.fork("render");
        let depth_optical = cfg.mount.pose().compose(&stream_pose_in_link("depth"));
        let color_phase = rng.range(0.0005, 0.003);
        let period = 1.0 / profile.fps as f64;
        let times = FrameTimes { clock: dev_clock, first: rng.range(0.0, period), period };
        let render = match pacing {
            Pacing::Offline => {
                let mut cam = D435Sim::new(profile, &mut render_rng);
                // One producer thread per camera already; more would only contend for the cores.
                cam.threads = 1;
                Render::Exact(Box::new(cam), depth_optical)
            }
            Pacing::Live => Render::Ahead(spawn_renderer(&cfg.name, profile, render_rng, depth_optical, times, world.clone())),
        };
        let end = (pacing == Pacing::Offline).then(|| world.traj.duration());
        SimD435 {
            desc,
            topics: camera_stream_topics(&cfg.name, &profile),
            drop_p: world.config.frame_drop_probability,
            world,
            clock,
            render,
            dev_clock,
            timestamps,
            times,
            color_phase,
            rng,
            k: None,
            end,
            stamps: HashMap::new(),
            late_window: LateWindow::default(),
        }
    }
}

/// Live: a worker rendering each frame for its own instant (`render_ahead`), at low priority
/// so it never competes with the writers; stops when the camera is dropped.
fn spawn_renderer(name: &str, profile: D435Profile, mut rng: Rng, depth_optical: Pose, times: FrameTimes, world: Arc<SimWorld>) -> Arc<RenderAhead<Rendered>> {
    let mut cam = D435Sim::new(profile, &mut rng);
    cam.threads = 1;
    let lap = lap_seconds(&world);
    let schedule = LiveSchedule { times, world: world.clone() };
    RenderAhead::spawn(name, 0, schedule, move |k| {
        // Lap after lap: the pose of the same place on the loop.
        let t = times.at(k);
        let truth = world.traj.at(t.max(0.0) % lap);
        Rendered::of(cam.render(&world.scene, &Pose::new(truth.position, truth.orientation).compose(&depth_optical), t))
    })
}

impl SimD435 {
    /// A warning when more than a tenth of the frame sets of the last 10 s (or more) were
    /// dropped for late rendering; at most one per window.
    fn warn_if_falling_behind(&mut self, host: HostTime) {
        let Render::Ahead(a) = &self.render else { return };
        let load = |c: &std::sync::atomic::AtomicU64| c.load(std::sync::atomic::Ordering::Relaxed);
        let (late, delivered) = (load(&a.counts.late), load(&a.counts.delivered));
        let window = &mut self.late_window;
        if window.start_ns == 0 {
            *window = LateWindow { start_ns: host.mono_ns, late, delivered };
            return;
        }
        if host.mono_ns.saturating_sub(window.start_ns) < 10_000_000_000 {
            return;
        }
        let (dl, dd) = (late - window.late, delivered - window.delivered);
        if dl * 10 > dl + dd {
            tracing::warn!(
                device = %self.desc.name,
                dropped_late = dl,
                delivered = dd,
                seconds = (host.mono_ns - window.start_ns) as f64 * 1e-9,
                "simulated camera: rendering falls behind, frame sets dropped (counted as source drops: sequence gaps); rendering needs more cores than this machine gives it"
            );
        }
        *window = LateWindow { start_ns: host.mono_ns, late, delivered };
    }
}

/// Counts at the start of the current warning window (live rendering).
#[derive(Debug, Default)]
struct LateWindow {
    start_ns: u64,
    late: u64,
    delivered: u64,
}

impl Producer for SimD435 {
    fn describe(&self) -> DeviceDescription {
        self.desc.clone()
    }

    fn live_status(&self) -> Option<Arc<dyn crate::devices::LiveStatus>> {
        match &self.render {
            Render::Ahead(a) => Some(a.counts.clone()),
            Render::Exact(..) => None,
        }
    }

    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        let c = self.dev_clock;
        let mut k = self.k.unwrap_or_else(|| {
            // Start at the current frame, not at the world's time 0.
            let now_t = (self.clock.now().mono_ns.saturating_sub(self.world.start.mono_ns)) as f64 * 1e-9;
            let device_now = c.offset_s + now_t * (1.0 + c.drift);
            ((device_now - c.offset_s - self.times.first) / self.times.period).ceil().max(0.0) as u64
        });
        loop {
            let t = self.times.at(k);
            if self.end.is_some_and(|end| t > end) {
                self.k = Some(k);
                return Err(DeviceError::Ended { device: self.desc.name.clone() });
            }
            let seq = k;
            k += 1;
            let (drop_stereo, drop_color) = (self.rng.chance(self.drop_p), self.rng.chance(self.drop_p));
            if drop_stereo && drop_color {
                if let Render::Ahead(a) = &self.render {
                    a.skip(seq);
                }
                continue;
            }
            let exact = match &mut self.render {
                Render::Exact(cam, depth_optical) => {
                    let truth = self.world.traj.at(t);
                    Some(Arc::new(Rendered::of(cam.render(&self.world.scene, &Pose::new(truth.position, truth.orientation).compose(depth_optical), t))))
                }
                Render::Ahead(_) => None,
            };
            let latency = MIN_LATENCY_S + self.rng.range(0.0, LATENCY_SPREAD_S);
            self.clock.sleep_until(self.world.host(t + latency).mono_ns);
            let host = self.clock.now();
            let rendered = match (&self.render, exact) {
                (_, Some(r)) => r,
                (Render::Ahead(a), None) => match a.take(seq) {
                    Some(r) => r,
                    // Not rendered in time: lost, as a starved camera loses it (a sequence gap,
                    // counted as a source drop, and under `rendering` in `status`).
                    None => {
                        self.warn_if_falling_behind(host);
                        continue;
                    }
                },
                (Render::Exact(..), None) => unreachable!("an exact camera renders every frame"),
            };
            let images = [
                (!drop_color, self.color_phase, rendered.color.clone()),
                (!drop_stereo, 0.0, rendered.depth.clone()),
                (!drop_stereo, 0.0, rendered.ir1.clone()),
                (!drop_stereo, 0.0, rendered.ir2.clone()),
            ];
            let mut out = frameset_samples(&self.topics, images, &self.timestamps, t, seq, host);
            for s in &mut out {
                s.stamp_ns = self.stamps.entry(s.stream.clone()).or_insert_with(|| StampEstimator::new(10.0)).stamp(s.device_time, host.real_ns);
            }
            self.k = Some(k);
            return Ok(out);
        }
    }
}
