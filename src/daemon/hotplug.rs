//! USB hot-plug in the daemon: a device opens the moment it appears and is lost the moment it
//! goes, instead of at the end of its back-off or at its next failed read.
//!
//! Two sources feed one channel, so a test injects events the same way: serial devices through
//! libusb's hot-plug callbacks (`sensorbox_usb::live::Watcher`), cameras through librealsense's
//! devices-changed callback (`sensorbox_realsense::sdk::watch`, with the `realsense` feature;
//! without it there are no real cameras to open). An arrival of a configured device that does
//! not stream wakes its producer: a serial device once its port exists (udev makes the
//! `/dev/sensorbox-*` link a moment after the USB device appears: it is polled for a short
//! time), a camera at once, by serial when the config names one. A departure marks a
//! streaming serial device lost once its port is gone, and a streaming camera whose serial
//! left (when librealsense cannot say which camera left, the ones still connected are asked).
//! Without either watcher (libusb has no hot-plug, no USB access here, no SDK) the back-off
//! stays as it was: every device is still retried every 5 s at most.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender};
use sensorbox_usb::known::{classify, Role};
use sensorbox_usb::live::{HotplugEvent, Usb, Watcher};
use tracing::{debug, info};

use super::events::Events;
use super::pipeline::DeviceRuntime;
use crate::config::{DeviceConfig, DeviceKind};

/// How long a serial device's port may take to appear after its USB device did.
pub const PORT_PATIENCE: Duration = Duration::from_secs(3);

/// What the hot-plug thread handles.
#[derive(Debug, Clone)]
pub enum PlugEvent {
    /// libusb saw a USB device come or go (serial devices).
    Usb(HotplugEvent),
    /// librealsense saw a camera connected (its serial; empty if it could not be read).
    CameraAdded { serial: String },
    /// librealsense saw a camera disconnected (its serial when librealsense still knew it).
    CameraRemoved { serial: Option<String> },
    /// The cameras connected now (asked after a departure librealsense could not attribute).
    CamerasPresent { serials: Vec<String> },
}

/// USB roles of the configured serial devices (cameras come through librealsense).
fn serial_roles(kind: DeviceKind) -> &'static [Role] {
    match kind {
        DeviceKind::Mti300 => &[Role::XsensMti, Role::XsensConverter, Role::UsbSerial],
        DeviceKind::ZedF9p => &[Role::UbloxGnss, Role::UsbSerial],
        _ => &[],
    }
}

fn is_camera(kind: DeviceKind) -> bool {
    matches!(kind, DeviceKind::D435 | DeviceKind::T265)
}

/// Whether any configured device is a real USB device (the simulated box needs no watcher).
pub fn wanted(devices: &[DeviceConfig]) -> bool {
    devices.iter().any(|d| is_camera(d.kind) || !serial_roles(d.kind).is_empty())
}

/// The running watchers; dropping them stops their events.
#[derive(Default)]
pub struct Watchers {
    pub usb: Option<Watcher>,
    #[cfg(feature = "realsense")]
    pub cameras: Option<sensorbox_realsense::sdk::watch::DeviceWatch>,
}

impl Watchers {
    pub fn any(&self) -> bool {
        #[cfg(feature = "realsense")]
        if self.cameras.is_some() {
            return true;
        }
        self.usb.is_some()
    }
}

/// Starts the watchers the configured devices need, feeding `tx`; each one that cannot start
/// (said once in the log) leaves its devices to the back-off.
pub fn start_watchers(devices: &[DeviceConfig], tx: Sender<PlugEvent>) -> Watchers {
    let mut w = Watchers::default();
    if devices.iter().any(|d| !serial_roles(d.kind).is_empty()) {
        w.usb = start_usb_watcher(tx.clone());
    }
    #[cfg(feature = "realsense")]
    if devices.iter().any(|d| is_camera(d.kind)) {
        w.cameras = start_camera_watch(tx);
    }
    w
}

#[cfg(feature = "realsense")]
fn start_camera_watch(tx: Sender<PlugEvent>) -> Option<sensorbox_realsense::sdk::watch::DeviceWatch> {
    use sensorbox_realsense::sdk::{self, watch::CameraChange};
    let started = sdk::watch::DeviceWatch::start(move |change| {
        let event = match change {
            CameraChange::Added { serial, .. } => PlugEvent::CameraAdded { serial },
            CameraChange::Removed { serial: Some(s) } => PlugEvent::CameraRemoved { serial: Some(s) },
            // A camera that is gone cannot always be asked who it was: ask who is still here
            // (off librealsense's callback thread, which must not be held up).
            CameraChange::Removed { serial: None } => {
                let tx = tx.clone();
                std::thread::spawn(move || {
                    if let Ok(ctx) = sdk::new_context() {
                        let serials = sdk::connected(&ctx, Default::default()).into_iter().map(|c| c.serial).collect();
                        let _ = tx.send(PlugEvent::CamerasPresent { serials });
                    }
                });
                return;
            }
        };
        let _ = tx.send(event);
    });
    match started {
        Ok(w) => {
            info!("camera hot-plug on (librealsense devices-changed callback)");
            Some(w)
        }
        Err(e) => {
            info!("camera hot-plug off ({e}): cameras are retried with back-off");
            None
        }
    }
}

/// libusb's watcher feeding `tx`; `None` (said once in the log) when there is no hot-plug here.
fn start_usb_watcher(tx: Sender<PlugEvent>) -> Option<Watcher> {
    let started = Usb::open().and_then(|usb| Watcher::start(usb, move |e| {
        let _ = tx.send(PlugEvent::Usb(e));
    }));
    match started {
        Ok(w) => {
            info!("USB hot-plug on: devices open as they are plugged in");
            Some(w)
        }
        Err(e) => {
            info!("USB hot-plug off ({e}): devices are retried with back-off");
            None
        }
    }
}

/// Handles the events of `rx` until it closes, on a thread of its own.
pub fn spawn(devices: Vec<(DeviceConfig, Arc<DeviceRuntime>)>, rx: Receiver<PlugEvent>, events: Arc<Events>) {
    std::thread::Builder::new()
        .name("hotplug".into())
        .spawn(move || {
            for e in rx {
                match &e {
                    PlugEvent::Usb(usb) => handle_usb(&devices, usb, &events),
                    _ => handle_camera(&devices, &e, &events),
                }
            }
        })
        .expect("spawn the hot-plug thread");
}

fn handle_camera(devices: &[(DeviceConfig, Arc<DeviceRuntime>)], e: &PlugEvent, events: &Arc<Events>) {
    debug!("camera hot-plug: {e:?}");
    for (cfg, rt) in devices.iter().filter(|(c, _)| is_camera(c.kind)) {
        match e {
            PlugEvent::CameraAdded { serial } => {
                // By serial when the config names one; a camera without one takes any arrival.
                if rt.is_streaming() || cfg.serial.as_ref().is_some_and(|want| want != serial) {
                    continue;
                }
                info!(device = rt.name, "camera {serial} connected: opening it now");
                rt.wake();
            }
            PlugEvent::CameraRemoved { serial: Some(serial) } => {
                if rt.is_streaming() && cfg.serial.as_ref() == Some(serial) {
                    rt.mark_lost(&format!("camera {serial} disconnected (librealsense)"), events);
                }
            }
            PlugEvent::CamerasPresent { serials } => {
                if let Some(want) = cfg.serial.as_ref().filter(|w| rt.is_streaming() && !serials.contains(w)) {
                    rt.mark_lost(&format!("camera {want} disconnected (librealsense)"), events);
                }
            }
            // A camera without a configured serial that left unnamed: its producer's failed
            // read says so a moment later.
            PlugEvent::CameraRemoved { serial: None } | PlugEvent::Usb(_) => {}
        }
    }
}

/// Whether the device node `port` comes to be there (`present`) or gone within `patience`:
/// udev makes or removes the node and its link a little after the USB event.
fn port_becomes(port: &str, present: bool, patience: Duration) -> bool {
    let t0 = Instant::now();
    loop {
        if Path::new(port).exists() == present {
            return true;
        }
        if t0.elapsed() >= patience {
            return false;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn handle_usb(devices: &[(DeviceConfig, Arc<DeviceRuntime>)], e: &HotplugEvent, events: &Arc<Events>) {
    let (HotplugEvent::Arrived(usb) | HotplugEvent::Left(usb)) = e;
    let Some(known) = classify(usb.vid, usb.pid) else { return };
    debug!(id = usb.id(), bus = usb.bus, address = usb.address, "USB hot-plug: {e:?}");
    for (cfg, rt) in devices {
        if !serial_roles(cfg.kind).contains(&known.role) {
            continue;
        }
        match e {
            HotplugEvent::Arrived(_) => {
                if rt.is_streaming() {
                    continue;
                }
                // Once its port is there.
                let rt = rt.clone();
                let port = cfg.port.clone();
                let what = format!("{} {} plugged in", known.model, usb.id());
                std::thread::spawn(move || {
                    if let Some(port) = port {
                        // Opened in any case: the back-off would try it anyway.
                        port_becomes(&port, true, PORT_PATIENCE);
                    }
                    info!(device = rt.name, "{what}: opening it now");
                    rt.wake();
                });
            }
            HotplugEvent::Left(_) => {
                if !rt.is_streaming() {
                    continue;
                }
                let why = format!("{} {} unplugged (USB hot-plug)", known.model, usb.id());
                if let Some(port) = &cfg.port {
                    // Another adapter may have left: only this one's port going says it was it.
                    if port_becomes(port, false, Duration::from_secs(1)) {
                        rt.mark_lost(&why, events);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::BoxConfig;
    use crate::daemon::pipeline::{spawn_device, DeviceState};
    use crate::devices::{DeviceError, DeviceFamily};
    use crate::sample::HostTime;
    use crate::sim::devices::{Pacing, SimDevices};
    use crate::sim::world::SimWorld;
    use sensorbox_usb::UsbDevice;

    /// The simulated box's MTi-300 (the real Xsens producer on its emulator's pty), plugged in
    /// late: it is there once `link` exists, as udev's /dev/sensorbox-imu would be.
    #[test]
    fn an_arrival_opens_a_late_device_before_its_back_off_and_a_departure_loses_it_at_once() {
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("sensorbox-imu");
        let sim = BoxConfig::simulated();
        let sim_imu = sim.devices.iter().find(|d| d.kind == DeviceKind::SimMti300).unwrap().clone();
        let world = Arc::new(SimWorld::new(&sim.sim, Some(60.0), HostTime::now()));
        let family = SimDevices::new(world, Pacing::Live);
        let plugged = link.clone();
        let factory = Box::new(move || {
            if !plugged.exists() {
                return Err(DeviceError::failed("imu", format!("{} does not exist", plugged.display())));
            }
            family.open(&sim_imu)
        });
        let events = Arc::new(Events::default());
        let rt = spawn_device("imu", "mti300", factory, 4096, events.clone());
        let cfg = BoxConfig::parse(&format!("[[device]]\nname = \"imu\"\nkind = \"mti300\"\nport = \"{}\"\n", link.display()), Path::new("t.toml")).unwrap();
        let (tx, rx) = crossbeam_channel::unbounded();
        spawn(vec![(cfg.devices[0].clone(), rt.clone())], rx, events.clone());

        // Attempts at 0, 0.5, 1.5 and 3.5 s: at 4 s the back-off waits until 7.5 s.
        std::thread::sleep(Duration::from_secs(4));
        assert!(matches!(*rt.state.lock().unwrap(), DeviceState::Failed(_)), "{:?}", rt.state.lock().unwrap());
        let t0 = Instant::now();
        let mti = UsbDevice { bus: 3, address: 9, vid: 0x2639, pid: 0x0013, serial: Some("037003F4".into()), ..Default::default() };
        tx.send(PlugEvent::Usb(HotplugEvent::Arrived(mti.clone()))).unwrap();
        // udev's link a moment after the USB device: the wake waits for it.
        std::thread::sleep(Duration::from_millis(200));
        std::fs::write(&link, b"").unwrap();
        while !rt.is_streaming() && t0.elapsed() < Duration::from_secs(3) {
            std::thread::sleep(Duration::from_millis(20));
        }
        assert!(rt.is_streaming(), "opened {:.1} s after the arrival ({:?})", t0.elapsed().as_secs_f64(), rt.state.lock().unwrap());
        assert!(t0.elapsed() < Duration::from_millis(3400), "before the back-off's next attempt at 7.5 s: {:?}", t0.elapsed());

        // Unplugged: the link goes, then libusb says it left.
        std::fs::remove_file(&link).unwrap();
        let t1 = Instant::now();
        tx.send(PlugEvent::Usb(HotplugEvent::Left(mti))).unwrap();
        while rt.is_streaming() && t1.elapsed() < Duration::from_secs(2) {
            std::thread::sleep(Duration::from_millis(20));
        }
        assert!(matches!(&*rt.state.lock().unwrap(), DeviceState::Lost(why) if why.contains("unplugged")), "{:?}", rt.state.lock().unwrap());
        let lost: Vec<_> = events.journal.lock().unwrap().iter().filter(|(_, kind, _, _)| kind == "device-lost").map(|(_, _, _, t)| t.clone()).collect();
        assert_eq!(lost.len(), 1, "{lost:?}");
    }
}

#[cfg(test)]
mod camera_tests {
    use super::*;
    use crate::config::BoxConfig;
    use crate::daemon::pipeline::{spawn_device, DeviceState};
    use crate::devices::{DeviceError, DeviceFamily};
    use crate::sample::HostTime;
    use crate::sim::devices::{Pacing, SimDevices};
    use crate::sim::world::SimWorld;
    use std::sync::atomic::{AtomicBool, Ordering};

    fn wait_for(what: &str, limit: Duration, cond: impl Fn() -> bool) -> Duration {
        let t0 = Instant::now();
        while !cond() {
            assert!(t0.elapsed() < limit, "{what}: not within {limit:?}");
            std::thread::sleep(Duration::from_millis(20));
        }
        t0.elapsed()
    }

    /// A configured D435 (the simulated one stands in for the camera) that is connected late:
    /// librealsense's arrival of another serial leaves it waiting, its own serial opens it
    /// before the back-off would, and its departure loses it with one event.
    #[test]
    fn a_camera_opens_on_its_own_serial_arriving_and_is_lost_when_it_leaves() {
        let sim = BoxConfig::simulated();
        let sim_cam = sim.devices.iter().find(|d| d.kind == DeviceKind::SimD435).unwrap().clone();
        let world = Arc::new(SimWorld::new(&sim.sim, Some(60.0), HostTime::now()));
        let family = SimDevices::new(world, Pacing::Live);
        let connected = Arc::new(AtomicBool::new(false));
        let plugged = connected.clone();
        let factory = Box::new(move || {
            if !plugged.load(Ordering::SeqCst) {
                return Err(DeviceError::failed("cam_front", "no D435 with serial 728612070259 is connected"));
            }
            family.open(&sim_cam)
        });
        let events = Arc::new(Events::default());
        let rt = spawn_device("cam_front", "d435", factory, 4096, events.clone());
        let cfg = BoxConfig::parse("[[device]]\nname = \"cam_front\"\nkind = \"d435\"\nserial = \"728612070259\"\n", Path::new("t.toml")).unwrap();
        let (tx, rx) = crossbeam_channel::unbounded();
        spawn(vec![(cfg.devices[0].clone(), rt.clone())], rx, events.clone());

        // Attempts at 0, 0.5, 1.5 and 3.5 s: at 4 s the back-off waits until 7.5 s.
        std::thread::sleep(Duration::from_secs(4));
        assert!(matches!(*rt.state.lock().unwrap(), DeviceState::Failed(_)), "{:?}", rt.state.lock().unwrap());
        connected.store(true, Ordering::SeqCst);
        let t0 = Instant::now();
        tx.send(PlugEvent::CameraAdded { serial: "000000000001".into() }).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        assert!(!rt.is_streaming(), "another camera's arrival opened this one");
        tx.send(PlugEvent::CameraAdded { serial: "728612070259".into() }).unwrap();
        wait_for("streaming after its arrival", Duration::from_secs(3), || rt.is_streaming());
        assert!(t0.elapsed() < Duration::from_millis(3400), "before the back-off's next attempt at 7.5 s: {:?}", t0.elapsed());

        // Another camera leaving changes nothing; this one leaving loses it at once.
        tx.send(PlugEvent::CameraRemoved { serial: Some("000000000001".into()) }).unwrap();
        tx.send(PlugEvent::CamerasPresent { serials: vec!["728612070259".into()] }).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        assert!(rt.is_streaming(), "lost on another camera's departure: {:?}", rt.state.lock().unwrap());
        connected.store(false, Ordering::SeqCst);
        tx.send(PlugEvent::CameraRemoved { serial: Some("728612070259".into()) }).unwrap();
        wait_for("lost after its departure", Duration::from_secs(2), || !rt.is_streaming());
        assert!(matches!(&*rt.state.lock().unwrap(), DeviceState::Lost(why) if why.contains("disconnected")), "{:?}", rt.state.lock().unwrap());
        let lost = events.journal.lock().unwrap().iter().filter(|(_, kind, _, _)| kind == "device-lost").count();
        assert_eq!(lost, 1);
    }
}
