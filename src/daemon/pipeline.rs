//! The producer-consumer pipeline: per device one producer thread (the device) and one writer
//! thread (its MCAP files), joined by a bounded `crossbeam` queue. A full queue never blocks a
//! producer: the sample is dropped and counted. Devices stream whether or not a recording
//! runs; a recording only tells the writers to open files. A device that opens is announced
//! to the session lifecycle (`DeviceRuntime::on_open`) before its first sample is read, so a
//! device that opens during a recording joins it from its first sample.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use crossbeam_channel::{bounded, select, Receiver, Sender, TrySendError};
use serde_json::{json, Value};
use tracing::{error, info, warn};

use crate::devices::{DeviceDescription, DeviceError, LiveStatus, Producer};
use super::events::Events;
use super::tap::Tap;
use crate::sample::{FixType, GnssFix, HostTime, Image, Odometry, Payload, Sample};
use crate::session::manifest::LinkCounters;
use crate::session::ros2::encode::StaticTransform;
use crate::session::writer::{DeviceSummary, DeviceWriter, StreamDef, WriterError, WriterOptions};

pub type Factory = Box<dyn Fn() -> Result<Box<dyn Producer>, DeviceError> + Send + Sync>;

/// Called on the producer thread each time the device has opened (its description is set),
/// before its first sample is read: the session lifecycle opens its files here when a
/// recording runs, so none of the device's samples arrive before its writer is ready.
pub type OpenHook = Box<dyn Fn(&DeviceRuntime) + Send + Sync>;

/// Live figures of one stream, kept whether or not a recording runs.
#[derive(Debug, Default)]
pub struct LiveStream {
    pub messages: u64,
    /// Payload bytes (an estimate of the recorded size, for the disk time left).
    pub bytes: u64,
    pub source_drops: u64,
    pub last_seq: Option<u64>,
    pub last_mono_ns: u64,
    /// Receive times of the last two seconds, for the rate.
    window: VecDeque<u64>,
}

impl LiveStream {
    fn record(&mut self, seq: u64, mono_ns: u64) -> u64 {
        let mut gap = 0;
        if let Some(last) = self.last_seq {
            if seq > last + 1 {
                gap = seq - last - 1;
            }
        }
        self.source_drops += gap;
        self.last_seq = Some(seq);
        self.messages += 1;
        self.last_mono_ns = mono_ns;
        self.window.push_back(mono_ns);
        while self.window.front().is_some_and(|&t| t + 2_000_000_000 < mono_ns) {
            self.window.pop_front();
        }
        gap
    }

    pub fn rate_hz(&self, now_mono: u64) -> f64 {
        let recent = self.window.iter().filter(|&&t| t + 2_000_000_000 >= now_mono).count();
        if now_mono.saturating_sub(self.last_mono_ns) > 2_000_000_000 || recent < 2 {
            return 0.0;
        }
        let span = (self.window.back().unwrap() - self.window.front().unwrap()) as f64 * 1e-9;
        if span > 0.0 {
            (self.window.len() - 1) as f64 / span
        } else {
            0.0
        }
    }
}

/// The newest sample of each kind, for status and snapshots.
#[derive(Debug, Default, Clone)]
pub struct Latest {
    pub images: BTreeMap<String, (i64, Image)>,
    pub odometry: Option<(i64, Odometry)>,
    pub fix: Option<(i64, GnssFix)>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum DeviceState {
    Opening,
    Streaming,
    Lost(String),
    Failed(String),
    Ended,
}

impl DeviceState {
    pub fn label(&self) -> String {
        match self {
            DeviceState::Opening => "opening".into(),
            DeviceState::Streaming => "streaming".into(),
            DeviceState::Lost(r) => format!("lost: {r}"),
            DeviceState::Failed(r) => format!("failed: {r}"),
            DeviceState::Ended => "ended".into(),
        }
    }
}

/// Commands from the session lifecycle to a writer thread.
pub enum WriterCmd {
    Open { dir: PathBuf, opts: WriterOptions, streams: Vec<StreamDef>, frames: Vec<StaticTransform>, reply: Sender<Result<(), String>> },
    Split { reply: Sender<Result<Vec<String>, String>> },
    Close { reply: Sender<Result<DeviceSummary, String>> },
}

/// Everything the daemon knows about one device.
pub struct DeviceRuntime {
    pub name: String,
    pub kind: String,
    pub desc: Mutex<Option<DeviceDescription>>,
    /// The producer's own live status (kept after the device is lost, showing its last state).
    pub live: Mutex<Option<Arc<dyn LiveStatus>>>,
    /// A serial device's link counters since the daemon started (a reopened device continues
    /// the counts of the one before), updated after every read.
    pub link: Mutex<Option<LinkCounters>>,
    pub state: Mutex<DeviceState>,
    pub streams: Mutex<BTreeMap<String, LiveStream>>,
    pub latest: Mutex<Latest>,
    pub queue_drops: AtomicU64,
    pub queue_max: AtomicUsize,
    pub queue_capacity: usize,
    /// Writer's lag behind the producer (receive to written), ns: last and maximum.
    pub lag_last_ns: AtomicU64,
    pub lag_max_ns: AtomicU64,
    /// Written during the current recording.
    pub written: AtomicU64,
    /// Monotonic ns of the writer thread's last loop: the watchdog checks it.
    pub writer_heartbeat: AtomicU64,
    pub tx: Sender<Sample>,
    pub cmd: Sender<WriterCmd>,
    /// Copies of the samples for live viewers (never blocks, never costs the recording).
    pub tap: Tap,
    /// See [`OpenHook`]; set once by the daemon after the devices are spawned.
    pub on_open: OnceLock<OpenHook>,
    /// Wakes the producer thread out of its back-off (USB hot-plug: the device just appeared).
    wake: Sender<()>,
}

impl DeviceRuntime {
    /// Tries to open the device now instead of at the end of its back-off (a no-op while it
    /// streams; one pending wake is enough).
    pub fn wake(&self) {
        let _ = self.wake.try_send(());
    }

    /// The device is gone (USB hot-plug said so): lost now, not when its next read fails. The
    /// producer's own failure that follows adds no second event.
    pub fn mark_lost(&self, why: &str, events: &Events) {
        let mut state = self.state.lock().unwrap();
        if *state != DeviceState::Streaming {
            return;
        }
        *state = DeviceState::Lost(why.to_string());
        drop(state);
        warn!(device = self.name, "{why}");
        events.publish("device-lost", Some(&self.name), why);
    }

    /// Sequence gaps seen at the source since the device opened, over all its streams.
    pub fn source_drops(&self) -> u64 {
        self.streams.lock().unwrap().values().map(|s| s.source_drops).sum()
    }

    pub fn link_counters(&self) -> Option<LinkCounters> {
        self.link.lock().unwrap().clone()
    }

    /// Open and delivering: its state is streaming and its description is known. The
    /// producer sets the state before the description, so a device whose description a
    /// session read (and opened files for) streams by this test too.
    pub fn is_streaming(&self) -> bool {
        // One lock at a time (each guard ends with its statement): the producer and the
        // control threads take these locks in different orders.
        let streaming = *self.state.lock().unwrap() == DeviceState::Streaming;
        streaming && self.desc.lock().unwrap().is_some()
    }

    pub fn status(&self) -> Value {
        let streaming = self.is_streaming();
        // Read before the stream table is locked: holding both here and the other way round in
        // `Daemon::devices_settled` deadlocked the control socket.
        let state = self.state.lock().unwrap().label();
        let now = HostTime::now().mono_ns;
        let streams = self.streams.lock().unwrap();
        let list: Vec<Value> = streams
            .iter()
            .map(|(t, s)| {
                json!({
                    "topic": t,
                    "messages": s.messages,
                    "rate_hz": (s.rate_hz(now) * 100.0).round() / 100.0,
                    "last_age_s": if s.last_mono_ns == 0 { Value::Null } else { json!(((now.saturating_sub(s.last_mono_ns)) as f64 * 1e-9 * 1000.0).round() / 1000.0) },
                    "source_drops": s.source_drops,
                    "bytes": s.bytes,
                })
            })
            .collect();
        let source_drops: u64 = streams.values().map(|s| s.source_drops).sum();
        let latest = self.latest.lock().unwrap();
        let rtk = latest.fix.as_ref().map(|(_, f)| crate::session::topics::rtk_state_name(f.carrier));
        let mut v = json!({
            "name": self.name,
            "kind": self.kind,
            "state": state,
            "streaming": streaming,
            "streams": list,
            "source_drops": source_drops,
            "queue_drops": self.queue_drops.load(Ordering::Relaxed),
            "queue_max": self.queue_max.load(Ordering::Relaxed),
            "queue_capacity": self.queue_capacity,
            "writer_lag_max_ms": self.lag_max_ns.load(Ordering::Relaxed) as f64 * 1e-6,
            "rtk": rtk,
            "h_acc_m": latest.fix.as_ref().map(|(_, f)| f.h_acc_m),
            "fix": latest.fix.as_ref().map(|(_, f)| json!({
                "type": match f.fix_type {
                    FixType::NoFix => "none",
                    FixType::DeadReckoning => "dead-reckoning",
                    FixType::Fix2D => "2d",
                    FixType::Fix3D => "3d",
                    FixType::GnssDeadReckoning => "gnss+dead-reckoning",
                    FixType::TimeOnly => "time-only",
                },
                "satellites": f.num_sv,
                "lat_deg": f.lat_deg,
                "lon_deg": f.lon_deg,
                "height_m": f.height_m,
            })),
        });
        drop(latest);
        drop(streams);
        let live = self.live.lock().unwrap().clone();
        if let (Some(l), Some(obj)) = (live, v.as_object_mut()) {
            obj.insert(l.key().to_string(), l.snapshot());
        }
        if let (Some(c), Some(obj)) = (self.link_counters(), v.as_object_mut()) {
            obj.insert("link".into(), json!(c));
        }
        v
    }
}

/// Starts a device: its runtime, its producer thread and its writer thread.
pub fn spawn_device(name: &str, kind: &str, factory: Factory, queue: usize, events: Arc<Events>) -> Arc<DeviceRuntime> {
    let (tx, rx) = bounded::<Sample>(queue);
    let (ctx, crx) = bounded::<WriterCmd>(4);
    let (wake, wake_rx) = bounded::<()>(1);
    let rt = Arc::new(DeviceRuntime {
        name: name.into(),
        kind: kind.into(),
        desc: Mutex::new(None),
        live: Mutex::new(None),
        link: Mutex::new(None),
        state: Mutex::new(DeviceState::Opening),
        streams: Mutex::new(BTreeMap::new()),
        latest: Mutex::new(Latest::default()),
        queue_drops: AtomicU64::new(0),
        queue_max: AtomicUsize::new(0),
        queue_capacity: queue,
        lag_last_ns: AtomicU64::new(0),
        lag_max_ns: AtomicU64::new(0),
        written: AtomicU64::new(0),
        writer_heartbeat: AtomicU64::new(HostTime::now().mono_ns),
        tx,
        cmd: ctx,
        tap: Tap::default(),
        on_open: OnceLock::new(),
        wake,
    });
    let w = rt.clone();
    let ev = events.clone();
    std::thread::Builder::new().name(format!("write-{name}")).spawn(move || writer_thread(w, rx, crx, ev)).expect("spawn writer");
    let p = rt.clone();
    std::thread::Builder::new().name(format!("dev-{name}")).spawn(move || producer_thread(p, factory, events, wake_rx)).expect("spawn producer");
    rt
}

fn producer_thread(rt: Arc<DeviceRuntime>, factory: Factory, events: Arc<Events>, wake: Receiver<()>) {
    // The back-off's wait, cut short by a hot-plug wake-up (docs/usb.md).
    let wait = |backoff: Duration| {
        if wake.recv_timeout(backoff).is_ok() {
            info!(device = rt.name, "USB hot-plug: trying to open it now");
        }
    };
    let mut backoff = Duration::from_millis(500);
    let mut was_lost = false;
    let mut last_failure: Option<String> = None;
    // The link counts of the producers lost before this one.
    let mut link_before = LinkCounters::default();
    loop {
        let mut producer = match factory() {
            Ok(p) => p,
            Err(e @ DeviceError::NotBuiltIn { .. }) => {
                error!("{e}");
                *rt.state.lock().unwrap() = DeviceState::Failed(e.to_string());
                events.publish("device-failed", Some(&rt.name), &e.to_string());
                return;
            }
            // A device that cannot be opened now may be there later (a USB adapter still
            // enumerating, a cable plugged in after boot): try again with back-off, saying so
            // once per distinct reason.
            Err(e @ DeviceError::Failed { .. }) if !was_lost => {
                let why = e.to_string();
                if last_failure.as_deref() != Some(why.as_str()) {
                    error!("{why} (trying again every {} s at most)", MAX_BACKOFF.as_secs());
                    events.publish("device-failed", Some(&rt.name), &why);
                    last_failure = Some(why.clone());
                }
                *rt.state.lock().unwrap() = DeviceState::Failed(why);
                wait(backoff);
                backoff = (backoff * 2).min(MAX_BACKOFF);
                continue;
            }
            Err(e) => {
                *rt.state.lock().unwrap() = DeviceState::Lost(e.to_string());
                wait(backoff);
                backoff = (backoff * 2).min(MAX_BACKOFF);
                continue;
            }
        };
        // State before description: whoever reads the description (a starting session)
        // sees the device streaming (`is_streaming`).
        *rt.state.lock().unwrap() = DeviceState::Streaming;
        *rt.live.lock().unwrap() = producer.live_status();
        // Before the open hook: a session the device joins counts from here.
        let update_link = |producer: &dyn Producer| {
            if let Some(c) = producer.link_counters() {
                *rt.link.lock().unwrap() = Some(link_before.plus(&c));
            }
        };
        update_link(producer.as_ref());
        *rt.desc.lock().unwrap() = Some(producer.describe());
        if was_lost {
            info!(device = rt.name, "device back");
            events.publish("device-back", Some(&rt.name), "reopened");
        } else {
            info!(device = rt.name, kind = rt.kind, "device open");
        }
        if let Some(hook) = rt.on_open.get() {
            hook(&rt);
        }
        backoff = Duration::from_millis(500);
        // Wakes from before it opened are spent.
        while wake.try_recv().is_ok() {}
        loop {
            match producer.next() {
                Ok(samples) => {
                    // Counted before the samples go on, so a session stopped after a sample
                    // has the loss before it.
                    update_link(producer.as_ref());
                    for s in samples {
                        accept(&rt, s, &events);
                    }
                }
                Err(DeviceError::Silent { device, seconds }) => {
                    warn!("{device}: no data for {seconds:.1} s");
                }
                Err(DeviceError::Ended { .. }) => {
                    *rt.state.lock().unwrap() = DeviceState::Ended;
                    return;
                }
                Err(e) => {
                    warn!("{e}");
                    let mut state = rt.state.lock().unwrap();
                    // Hot-plug may have said it first (`mark_lost`): one event per loss.
                    let announced = matches!(*state, DeviceState::Lost(_));
                    *state = DeviceState::Lost(e.to_string());
                    drop(state);
                    if !announced {
                        events.publish("device-lost", Some(&rt.name), &e.to_string());
                    }
                    was_lost = true;
                    update_link(producer.as_ref());
                    break;
                }
            }
        }
        link_before = rt.link_counters().unwrap_or_default();
    }
}

/// The longest wait between attempts to open a device.
const MAX_BACKOFF: Duration = Duration::from_secs(5);

/// Live bookkeeping of one sample, then into the writer's queue (never blocking).
fn accept(rt: &DeviceRuntime, s: Sample, events: &Events) {
    let gap = {
        let mut streams = rt.streams.lock().unwrap();
        let live = streams.entry(s.stream.to_string()).or_default();
        live.bytes += payload_bytes(&s.payload);
        live.record(s.seq, s.host_time.mono_ns)
    };
    if gap > 0 {
        events.publish_drops(&rt.name, s.stream.as_str(), gap, "source");
    }
    match &s.payload {
        Payload::Image(img) => {
            rt.latest.lock().unwrap().images.insert(s.stream.to_string(), (s.stamp_ns, img.clone()));
        }
        Payload::Odometry(o) => rt.latest.lock().unwrap().odometry = Some((s.stamp_ns, o.clone())),
        Payload::Fix(f) => rt.latest.lock().unwrap().fix = Some((s.stamp_ns, f.clone())),
        _ => {}
    }
    rt.tap.offer(&s);
    match rt.tx.try_send(s) {
        Ok(()) => {
            rt.queue_max.fetch_max(rt.tx.len(), Ordering::Relaxed);
        }
        Err(TrySendError::Full(s)) => {
            let n = rt.queue_drops.fetch_add(1, Ordering::Relaxed) + 1;
            if n == 1 || n.is_power_of_two() {
                events.publish_drops(&rt.name, s.stream.as_str(), n, "queue");
            }
        }
        Err(TrySendError::Disconnected(_)) => {}
    }
}

/// About the CDR size of a payload: exact for images and raw bytes (nearly all of the data),
/// the fixed message sizes for the rest.
fn payload_bytes(p: &Payload) -> u64 {
    match p {
        Payload::Image(img) => img.data.len() as u64 + 64,
        Payload::Raw(b) => b.len() as u64 + 12,
        Payload::Imu(_) => 330,
        Payload::Odometry(_) => 730,
        Payload::Twist(_) => 370,
        Payload::CameraInfo(_) => 400,
        Payload::Fix(_) | Payload::NavSatFix(_) | Payload::MagneticField(_) | Payload::Diagnostic(_) => 140,
    }
}

fn writer_thread(rt: Arc<DeviceRuntime>, rx: Receiver<Sample>, cmd: Receiver<WriterCmd>, events: Arc<Events>) {
    let mut writer: Option<DeviceWriter> = None;
    let mut failed: Option<String> = None;
    loop {
        rt.writer_heartbeat.store(HostTime::now().mono_ns, Ordering::Relaxed);
        select! {
            recv(rx) -> s => {
                let Ok(s) = s else { return };
                if let Some(w) = writer.as_mut() {
                    match w.write(&s) {
                        Ok(()) => {
                            rt.written.fetch_add(1, Ordering::Relaxed);
                            let lag = HostTime::now().mono_ns.saturating_sub(s.host_time.mono_ns);
                            rt.lag_last_ns.store(lag, Ordering::Relaxed);
                            rt.lag_max_ns.fetch_max(lag, Ordering::Relaxed);
                        }
                        Err(e) => {
                            // Keep what is on disk: finish the file (it has the data up to the
                            // last flush) and stop writing this device, loudly.
                            error!("{e}");
                            let disk_full = matches!(e, WriterError::DiskFull { .. });
                            events.publish(if disk_full { "disk-full" } else { "write-error" }, Some(&rt.name), &e.to_string());
                            failed = Some(e.to_string());
                            if let Some(w) = writer.take() {
                                if let Err(e2) = w.finish() {
                                    error!("{}: could not finish its file after the error: {e2}", rt.name);
                                }
                            }
                        }
                    }
                }
            }
            recv(cmd) -> c => {
                let Ok(c) = c else { return };
                match c {
                    WriterCmd::Open { dir, opts, streams, frames, reply } => {
                        failed = None;
                        rt.lag_max_ns.store(0, Ordering::Relaxed);
                        rt.queue_max.store(rx.len(), Ordering::Relaxed);
                        rt.written.store(0, Ordering::Relaxed);
                        let r = DeviceWriter::create(&dir, &rt.name, opts, streams, frames);
                        let _ = reply.send(match r {
                            Ok(w) => { writer = Some(w); Ok(()) }
                            Err(e) => Err(e.to_string()),
                        });
                    }
                    WriterCmd::Split { reply } => {
                        let r = match writer.as_mut() {
                            Some(w) => w.split(HostTime::now().real_ns).map(|_| w.files().to_vec()).map_err(|e| e.to_string()),
                            None => Err(failed.clone().unwrap_or_else(|| "not recording".into())),
                        };
                        let _ = reply.send(r);
                    }
                    WriterCmd::Close { reply } => {
                        // Write what is queued, then finish the files.
                        while let Ok(s) = rx.try_recv() {
                            if let Some(w) = writer.as_mut() {
                                if w.write(&s).is_ok() { rt.written.fetch_add(1, Ordering::Relaxed); }
                            }
                        }
                        let r = match writer.take() {
                            Some(w) => w.finish().map_err(|e| e.to_string()),
                            None => Err(failed.take().unwrap_or_else(|| "not recording".into())),
                        };
                        let _ = reply.send(r);
                    }
                }
            }
            default(Duration::from_millis(200)) => {
                if let Some(w) = writer.as_mut() {
                    if let Err(e) = w.tick() {
                        error!("{e}");
                        events.publish("write-error", Some(&rt.name), &e.to_string());
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sample::StreamId;
    use std::sync::atomic::AtomicUsize;

    /// A device that streams `per_open` samples and is then unplugged; the factory counts how
    /// often it was (re)opened.
    struct Flaky {
        left: usize,
        seq: u64,
    }

    impl Producer for Flaky {
        fn describe(&self) -> DeviceDescription {
            DeviceDescription { name: "flaky".into(), info: Default::default(), streams: Vec::new(), frames: Vec::new() }
        }
        fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
            if self.left == 0 {
                return Err(DeviceError::lost("flaky", "unplugged"));
            }
            self.left -= 1;
            self.seq += 1;
            std::thread::sleep(Duration::from_millis(2));
            Ok(vec![Sample::raw_at_host(StreamId::new("/x"), self.seq, HostTime::now(), Arc::from("x"), Arc::from(&[1u8][..]))])
        }
    }

    #[test]
    fn a_lost_device_is_reported_reopened_and_reported_back() {
        let events = Arc::new(Events::default());
        let rx = events.subscribe();
        let opens = Arc::new(AtomicUsize::new(0));
        let o = opens.clone();
        let factory: Factory = Box::new(move || {
            let n = o.fetch_add(1, Ordering::SeqCst) as u64;
            Ok(Box::new(Flaky { left: 20, seq: n * 1000 }) as Box<dyn Producer>)
        });
        let rt = spawn_device("flaky", "test", factory, 64, events.clone());
        let mut kinds = Vec::new();
        let t0 = std::time::Instant::now();
        while !(kinds.contains(&"device-lost".to_string()) && kinds.contains(&"device-back".to_string())) {
            assert!(t0.elapsed() < Duration::from_secs(20), "events so far: {kinds:?}");
            if let Ok(ev) = rx.recv_timeout(Duration::from_millis(100)) {
                kinds.push(ev["event"].as_str().unwrap_or("").to_string());
            }
        }
        assert!(opens.load(Ordering::SeqCst) >= 2, "reopened");
        // Samples keep coming after the device is back.
        let before = rt.streams.lock().unwrap()["/x"].messages;
        std::thread::sleep(Duration::from_millis(200));
        assert!(rt.streams.lock().unwrap()["/x"].messages > before);
    }

    /// A device that opens on the third attempt; it records whether its open hook ran before
    /// its first sample was read.
    struct Late {
        hooked: Arc<std::sync::atomic::AtomicBool>,
        first_after_hook: Arc<Mutex<Option<bool>>>,
        seq: u64,
    }

    impl Producer for Late {
        fn describe(&self) -> DeviceDescription {
            DeviceDescription { name: "late".into(), info: Default::default(), streams: Vec::new(), frames: Vec::new() }
        }
        fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
            self.first_after_hook.lock().unwrap().get_or_insert(self.hooked.load(Ordering::SeqCst));
            self.seq += 1;
            std::thread::sleep(Duration::from_millis(5));
            Flaky { left: 1, seq: self.seq - 1 }.next()
        }
    }

    #[test]
    fn a_device_that_fails_to_open_is_tried_again_and_announced_before_its_first_sample() {
        let events = Arc::new(Events::default());
        let attempts = Arc::new(AtomicUsize::new(0));
        let hooked = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let first_after_hook = Arc::new(Mutex::new(None));
        let (a, h, f) = (attempts.clone(), hooked.clone(), first_after_hook.clone());
        let factory: Factory = Box::new(move || {
            if a.fetch_add(1, Ordering::SeqCst) < 2 {
                return Err(DeviceError::failed_by("late", "open /dev/ttyUSB7", std::io::Error::from(std::io::ErrorKind::NotFound)));
            }
            Ok(Box::new(Late { hooked: h.clone(), first_after_hook: f.clone(), seq: 0 }) as Box<dyn Producer>)
        });
        // The hook is set before the device opens, as the daemon sets it.
        let (tx, rx) = bounded::<(bool, bool)>(4);
        let rt = spawn_device_with_hook("late", "test", factory, events, {
            let hooked = hooked.clone();
            Box::new(move |dev: &DeviceRuntime| {
                hooked.store(true, Ordering::SeqCst);
                let _ = tx.send((dev.is_streaming(), dev.desc.lock().unwrap().is_some()));
            })
        });
        // Failed (and named) while it cannot be opened ...
        let t0 = std::time::Instant::now();
        while !matches!(&*rt.state.lock().unwrap(), DeviceState::Failed(why) if why.contains("ttyUSB7")) {
            assert!(t0.elapsed() < Duration::from_secs(5), "not failed: {:?}", rt.state.lock().unwrap());
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(!rt.is_streaming());
        // ... then opens after the back-off: the hook sees it streaming with its description,
        // before its first sample.
        let (streaming, described) = rx.recv_timeout(Duration::from_secs(10)).expect("the open hook ran");
        assert!(streaming && described);
        let t0 = std::time::Instant::now();
        while first_after_hook.lock().unwrap().is_none() {
            assert!(t0.elapsed() < Duration::from_secs(5));
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(*first_after_hook.lock().unwrap(), Some(true), "the first sample was read after the hook");
        assert_eq!(attempts.load(Ordering::SeqCst), 3);
        assert!(rt.is_streaming());
    }

    fn spawn_device_with_hook(name: &str, kind: &str, factory: Factory, events: Arc<Events>, hook: OpenHook) -> Arc<DeviceRuntime> {
        // Delay the first open until the hook is set: the factory waits for it.
        let gate = Arc::new(std::sync::Barrier::new(2));
        let g = gate.clone();
        let first = std::sync::atomic::AtomicBool::new(true);
        let gated: Factory = Box::new(move || {
            if first.swap(false, Ordering::SeqCst) {
                g.wait();
            }
            factory()
        });
        let rt = spawn_device(name, kind, gated, 16, events);
        assert!(rt.on_open.set(hook).is_ok());
        gate.wait();
        rt
    }

    #[test]
    fn a_device_that_cannot_be_built_is_failed_not_retried() {
        let events = Arc::new(Events::default());
        let factory: Factory = Box::new(|| Err(DeviceError::NotBuiltIn { device: "cam".into(), kind: "d435".into(), why: "no SDK".into() }));
        let rt = spawn_device("cam", "d435", factory, 16, events);
        let t0 = std::time::Instant::now();
        loop {
            if let DeviceState::Failed(why) = &*rt.state.lock().unwrap() {
                assert!(why.contains("not built into this sensorbox") && why.contains("d435"), "{why}");
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(5));
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}
