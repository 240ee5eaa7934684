//! Simulated devices running live inside the daemon, at real-time pace.
//!
//! They produce what the simulator's models produce (`sim::sensors`, `sim::camera`), on the
//! real cameras' schedules: frame numbers, device clocks, rates, sizes and drops are those of a
//! real device, and host times are read from the host clocks as samples are handed over. The
//! trajectory is one loop around the row; after it the robot drives the loop again (device
//! clocks keep running; the noise of a lap repeats, which is documented, not hidden).
//!
//! Rendering full-profile depth takes longer than a frame period on a small machine, so each
//! camera renders on a low-priority thread as fast as it can and the camera hands out the
//! newest rendered images at its own frame times (the issue allows re-used frames; timestamps,
//! rates and drops stay exact).

use std::collections::HashMap;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use super::device::{DeviceDescription, DeviceError, Producer};
use crate::config::{DeviceConfig, DeviceKind};
use crate::geom::Pose;
use crate::sample::*;
use crate::sim::camera::{D435Profile, D435Sim};
use crate::sim::rng::Rng;
use crate::sim::camera_time::CameraTimestamps;
use crate::sim::run::{camera_stream_topics, frameset_samples, plan_device, stream_pose_in_link, CameraTopics};
use crate::sim::sensors::{self, DeviceClock, SimMeasurement};
use crate::sim::world::{SimWorld, TRUTH_RATE};
use crate::timesync::StampEstimator;

fn mono_now() -> u64 {
    HostTime::now().mono_ns
}

/// Sleeps until the host monotonic clock reads `target_ns`.
fn sleep_until(target_ns: u64) {
    loop {
        let now = mono_now();
        if now >= target_ns {
            return;
        }
        std::thread::sleep(Duration::from_nanos((target_ns - now).min(50_000_000)));
    }
}

/// Length of one lap, rounded up to a whole 100 ms so GNSS epochs stay on their grid.
fn lap_seconds(world: &SimWorld) -> f64 {
    ((world.traj.duration() * 10.0).ceil() + 1.0) / 10.0
}

pub fn profile(world: &SimWorld) -> D435Profile {
    D435Profile::of(world.config.profile)
}

pub fn describe(cfg: &DeviceConfig, world: &SimWorld) -> Result<DeviceDescription, DeviceError> {
    let plan = plan_device(cfg, &profile(world)).map_err(|e| DeviceError::Failed { device: cfg.name.clone(), reason: e.to_string() })?;
    Ok(DeviceDescription { name: plan.name, info: plan.info, streams: plan.streams, frames: plan.frames })
}

/// Opens a simulated device of a `sim-*` kind.
pub fn open(cfg: &DeviceConfig, world: Arc<SimWorld>) -> Result<Box<dyn Producer>, DeviceError> {
    let desc = describe(cfg, &world)?;
    let name = cfg.name.as_str();
    let items: Vec<(StreamId, Arc<str>, SimMeasurement)> = match cfg.kind {
        DeviceKind::SimD435 => return Ok(Box::new(LiveCamera::new(cfg, desc, world))),
        DeviceKind::SimT265 => {
            let topic = StreamId::new(&format!("/{name}/odom/sample"));
            let frame: Arc<str> = Arc::from(format!("{name}_odom_frame"));
            world.t265_measurements(cfg).into_iter().map(|m| (topic.clone(), frame.clone(), m)).collect()
        }
        DeviceKind::SimGroundTruth => {
            let topic = StreamId::new("/ground_truth/odom");
            let frame: Arc<str> = Arc::from("w");
            sensors::simulate_ground_truth(&world.traj, TRUTH_RATE).into_iter().map(|m| (topic.clone(), frame.clone(), m)).collect()
        }
        other => {
            // sim-mti300 and sim-zed-f9p are byte-level emulators read by the real drivers
            // (`sim::serial`), not models replayed here.
            return Err(DeviceError::NotBuiltIn { device: name.into(), kind: other.as_str().into(), why: "not a model-replayed simulated kind".into() })
        }
    };
    let lap = lap_seconds(&world);
    let mut per_lap = HashMap::new();
    for (s, _, _) in &items {
        *per_lap.entry(s.clone()).or_insert(0u64) += 1;
    }
    Ok(Box::new(Replay { desc, world, items, idx: 0, lap: 0, lap_s: lap, per_lap, stamps: HashMap::new() }))
}

/// Replays a model's measurements at their true times plus latency.
struct Replay {
    desc: DeviceDescription,
    world: Arc<SimWorld>,
    items: Vec<(StreamId, Arc<str>, SimMeasurement)>,
    idx: usize,
    lap: u64,
    lap_s: f64,
    /// Samples per stream in one lap: sequence numbers continue across laps.
    per_lap: HashMap<StreamId, u64>,
    stamps: HashMap<StreamId, StampEstimator>,
}

impl Producer for Replay {
    fn describe(&self) -> DeviceDescription {
        self.desc.clone()
    }

    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        if self.items.is_empty() {
            return Err(DeviceError::Ended { device: self.desc.name.clone() });
        }
        if self.idx == 0 && self.lap == 0 {
            // A device that starts streaming does not emit the past: skip what was due before
            // the first call (building the world and the other devices takes a moment).
            let now_t = (mono_now().saturating_sub(self.world.start.mono_ns)) as f64 * 1e-9;
            self.idx = self.items.partition_point(|(_, _, m)| m.true_t + m.latency_s < now_t);
        }
        if self.idx >= self.items.len() {
            self.idx = 0;
            self.lap += 1;
        }
        let (stream, frame, m) = &self.items[self.idx];
        self.idx += 1;
        let lap_off = self.lap as f64 * self.lap_s;
        let arrive = self.world.host(lap_off + m.true_t + m.latency_s);
        sleep_until(arrive.mono_ns);
        let host = HostTime::now();
        let lap_ns = (lap_off * 1e9).round() as i64;
        let device_time = match m.device_time.domain {
            TimeDomain::Host => DeviceTime { domain: TimeDomain::Host, ns: self.world.host(lap_off + m.true_t).real_ns as i64 },
            d => DeviceTime { domain: d, ns: m.device_time.ns + lap_ns },
        };
        let per_lap = self.per_lap[stream];
        let stamp_ns = self.stamps.entry(stream.clone()).or_insert_with(|| StampEstimator::new(10.0)).stamp(device_time, host.real_ns);
        Ok(vec![Sample {
            stream: stream.clone(),
            seq: m.seq + self.lap * per_lap,
            device_time,
            host_time: host,
            stamp_ns,
            frame_id: frame.clone(),
            payload: m.payload.clone(),
        }])
    }
}

/// Newest rendered images of a camera.
struct Rendered {
    color: Arc<[u8]>,
    depth: Arc<[u8]>,
    ir1: Arc<[u8]>,
    ir2: Arc<[u8]>,
}

struct LiveCamera {
    desc: DeviceDescription,
    world: Arc<SimWorld>,
    latest: Arc<(Mutex<Option<Arc<Rendered>>>, Condvar)>,
    topics: CameraTopics,
    clock: DeviceClock,
    timestamps: CameraTimestamps,
    first: f64,
    period: f64,
    color_phase: f64,
    drop_p: f64,
    rng: Rng,
    k: u64,
    stamps: HashMap<StreamId, StampEstimator>,
}

impl LiveCamera {
    fn new(cfg: &DeviceConfig, desc: DeviceDescription, world: Arc<SimWorld>) -> LiveCamera {
        let profile = profile(&world);
        let mut rng = world.root.fork(&cfg.name);
        let clock = DeviceClock::random(&mut rng, 30.0);
        let timestamps = CameraTimestamps::new(&rng, clock, cfg.sim_global_time(), world.start.real_ns as i64);
        let latest: Arc<(Mutex<Option<Arc<Rendered>>>, Condvar)> = Arc::new((Mutex::new(None), Condvar::new()));
        let topics = camera_stream_topics(&cfg.name, &profile);
        // Renderer: newest pose first, as fast as the machine allows, at low priority so it
        // never competes with the writers.
        let (w, l, mount) = (world.clone(), Arc::downgrade(&latest), cfg.mount.pose());
        let mut render_rng = rng.fork("render");
        let name = cfg.name.clone();
        std::thread::Builder::new()
            .name(format!("render-{name}"))
            .spawn(move || {
                // SAFETY: setpriority on this thread's own id; failure only leaves the default.
                unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 15) };
                let mut cam = D435Sim::new(profile, &mut render_rng);
                cam.threads = 1;
                let depth_optical = mount.compose(&stream_pose_in_link("depth"));
                let lap = lap_seconds(&w);
                loop {
                    let Some(latest) = l.upgrade() else { return };
                    let t = ((mono_now() as i64 - w.start.mono_ns as i64) as f64 * 1e-9).max(0.0) % lap;
                    let truth = w.traj.at(t);
                    let f = cam.render(&w.scene, &Pose::new(truth.position, truth.orientation).compose(&depth_optical), t);
                    let r = Rendered {
                        color: Arc::from(f.color),
                        depth: f.depth.iter().flat_map(|d| d.to_le_bytes()).collect::<Vec<u8>>().into(),
                        ir1: Arc::from(f.ir1),
                        ir2: Arc::from(f.ir2),
                    };
                    *latest.0.lock().unwrap() = Some(Arc::new(r));
                    latest.1.notify_all();
                }
            })
            .expect("spawn render thread");
        let period = 1.0 / profile.fps as f64;
        LiveCamera {
            desc,
            first: rng.range(0.0, period),
            color_phase: rng.range(0.0005, 0.003),
            drop_p: world.config.frame_drop_probability,
            world,
            latest,
            topics,
            clock,
            timestamps,
            period,
            rng,
            k: 0,
            stamps: HashMap::new(),
        }
    }
}

impl Producer for LiveCamera {
    fn describe(&self) -> DeviceDescription {
        self.desc.clone()
    }

    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        if self.k == 0 {
            // Start at the current frame, not at the world's time 0.
            let now_t = (mono_now().saturating_sub(self.world.start.mono_ns)) as f64 * 1e-9;
            let device_now = self.clock.offset_s + now_t * (1.0 + self.clock.drift);
            self.k = ((device_now - self.clock.offset_s - self.first) / self.period).ceil().max(0.0) as u64;
        }
        loop {
            let k = self.k;
            self.k += 1;
            let t = self.clock.true_time(self.clock.offset_s + self.first + k as f64 * self.period);
            let (drop_stereo, drop_color) = (self.rng.chance(self.drop_p), self.rng.chance(self.drop_p));
            let latency = 0.015 + self.rng.range(0.0, 0.02);
            sleep_until(self.world.host(t + latency).mono_ns);
            if drop_stereo && drop_color {
                continue;
            }
            let rendered = {
                let (m, cv) = &*self.latest;
                let mut g = m.lock().unwrap();
                while g.is_none() {
                    g = cv.wait(g).unwrap();
                }
                g.clone().unwrap()
            };
            let host = HostTime::now();
            let images = [
                (!drop_color, self.color_phase, rendered.color.clone()),
                (!drop_stereo, 0.0, rendered.depth.clone()),
                (!drop_stereo, 0.0, rendered.ir1.clone()),
                (!drop_stereo, 0.0, rendered.ir2.clone()),
            ];
            let mut out = frameset_samples(&self.topics, images, &self.timestamps, t, k, host);
            for s in &mut out {
                s.stamp_ns = self.stamps.entry(s.stream.clone()).or_insert_with(|| StampEstimator::new(10.0)).stamp(s.device_time, host.real_ns);
            }
            return Ok(out);
        }
    }
}
