//! The simulated ZED-F9P: the u-blox emulator fed by the GNSS model (and the simulated base
//! station's corrections), read by the real producer.

use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use sensorbox_ublox::cfg::{keys, parse_items};
use sensorbox_ublox::device::ReceiverPort;
use sensorbox_ublox::emulator::{self as ubx_emu, EmulatedEpoch, EpochSource, Pace};
use sensorbox_ublox::frame::{FrameKind, FrameSplitter};
use sensorbox_ublox::ubx::id as ubx_id;
use serialport::TTYPort;
use tracing::debug;

use super::super::base_station::SimBaseStation;
use super::super::sensors::SimMeasurement;
use super::super::world::SimWorld;
use crate::config::DeviceConfig;
use crate::devices::{DeviceDescription, DeviceError, LiveStatus, Producer};
use crate::devices::zed_f9p::{ZedF9p, ZedF9pOptions};
use crate::sample::*;
use crate::session::manifest::LinkCounters;
use super::failed;
use super::pace::{counted, GatedHost, PaceGate, VirtualPace};

/// A GNSS model measurement as the emulator's epoch, at GNSS time `utc_ns`.
pub fn emulated_epoch(m: &SimMeasurement, utc_ns: i64) -> EmulatedEpoch {
    let Payload::Fix(f) = &m.payload else { unreachable!("GNSS model yields Fix payloads") };
    let c = f.position_cov_enu; // ENU row-major
    let s2 = f.s_acc_mps * f.s_acc_mps;
    EmulatedEpoch {
        utc_ns,
        lat_deg: f.lat_deg,
        lon_deg: f.lon_deg,
        height_m: f.height_m,
        h_msl_m: f.h_msl_m,
        vel_ned_mps: [f.vel_enu.y, f.vel_enu.x, -f.vel_enu.z],
        fix_type: f.fix_type,
        carrier: f.carrier,
        h_acc_m: f.h_acc_m,
        v_acc_m: f.v_acc_m,
        s_acc_mps: f.s_acc_mps,
        // NED upper triangle [nn, ne, nd, ee, ed, dd] of the ENU matrix (N = y, E = x, D = -z).
        pos_cov_ned_m2: [c[4], c[1], -c[5], c[0], -c[2], c[8]],
        vel_cov_ned_m2s2: [s2, 0.0, 0.0, s2, 0.0, s2],
        num_sv: f.num_sv,
    }
}

/// The emulator's epochs from the model.
struct GnssEpochs {
    ms: Arc<Vec<SimMeasurement>>,
    /// Offline: set once the host has switched the navigation outputs on; until then the
    /// emulator emits nothing anyway (outputs off), and the model's epochs must not be used up.
    outputs_on: Arc<AtomicBool>,
    cursor: usize,
    /// Real time: epochs follow the wall clock on the GNSS grid (wrapping around the model).
    realtime: bool,
    last_k: Option<i64>,
    /// Offline pacing: each epoch leaves at its arrival instant.
    gate: Option<(Arc<SimWorld>, Arc<PaceGate>)>,
}

impl EpochSource for GnssEpochs {
    fn epoch(&mut self, _index: u64, period: Duration) -> Option<EmulatedEpoch> {
        let n = self.ms.len();
        let first_ns = self.ms[0].device_time.ns;
        if self.realtime {
            let period_ns = period.as_nanos().max(1) as i64;
            let now = HostTime::now().real_ns as i64;
            // The first epoch is the one due now; after it the receiver never skips one (the
            // emulator thread being late on a busy host is not a receiver losing an epoch).
            let k = match self.last_k {
                Some(last) => last + 1,
                None => (now - first_ns + period_ns / 2).div_euclid(period_ns),
            };
            self.last_k = Some(k);
            // The model is at 10 Hz; at another configured rate the nearest model epoch is used.
            let model_period = if n > 1 { (self.ms[1].device_time.ns - first_ns).max(1) } else { period_ns };
            let j = ((k * period_ns).div_euclid(model_period)).rem_euclid(n as i64) as usize;
            return Some(emulated_epoch(&self.ms[j], first_ns + k * period_ns));
        }
        if !self.outputs_on.load(Ordering::SeqCst) {
            return Some(emulated_epoch(&self.ms[0], first_ns));
        }
        let m = self.ms.get(self.cursor)?;
        self.cursor += 1;
        if let Some((world, gate)) = &self.gate {
            gate.send_at(world.host(m.true_t + m.latency_s));
        }
        Some(emulated_epoch(m, m.device_time.ns))
    }
}

/// The emulator's side of the pty, passing everything through and noting when the host
/// enables NAV-PVT output (a CFG-VALSET with that key), which opens the offline epoch gate.
struct GatedPort {
    inner: TTYPort,
    splitter: FrameSplitter,
    nav_pvt_key: u32,
    outputs_on: Arc<AtomicBool>,
    /// Offline pacing: counts what the emulator writes.
    gate: Option<Arc<PaceGate>>,
}

impl Read for GatedPort {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.splitter.push(&buf[..n]);
        while let Some(item) = self.splitter.next() {
            let Ok(frame) = item else { continue };
            if let FrameKind::Ubx { class, id } = frame.kind {
                if (class, id) == ubx_id::CFG_VALSET {
                    let p = frame.ubx_payload();
                    if parse_items(p, 4).is_ok_and(|items| items.iter().any(|i| i.key == self.nav_pvt_key && i.value > 0)) {
                        debug!("emulated ZED-F9P: host enabled NAV-PVT");
                        self.outputs_on.store(true, Ordering::SeqCst);
                    }
                }
            }
        }
        Ok(n)
    }
}

impl Write for GatedPort {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match &self.gate {
            Some(g) => counted(g, self.inner.write(buf), PaceGate::wrote),
            None => self.inner.write(buf),
        }
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

/// The real [`ZedF9p`] producer reading an emulated ZED-F9P on a pty.
pub struct EmulatedZedF9p {
    // Dropped in this order: the producer (and its correction link), then the receiver, then
    // the base station feeding the link.
    producer: ZedF9p,
    emulator: ubx_emu::EmulatorHandle,
    _base: Option<SimBaseStation>,
}

/// The simulated device's configuration with its correction source resolved: in real time a
/// `serial` source on port `pty` is the simulated base station's radio (started here; it stands
/// at the rover's first position); offline (`sensorbox sim`) there are no corrections, because
/// the offline source reads epochs itself and records no correction stream. An NTRIP source is
/// used as configured (a real caster).
fn with_sim_corrections(cfg: &DeviceConfig, ms: &[SimMeasurement], realtime: bool) -> Result<(DeviceConfig, Option<SimBaseStation>), DeviceError> {
    let mut cfg = cfg.clone();
    if !realtime {
        cfg.corrections = None;
        return Ok((cfg, None));
    }
    let Some(serial) = cfg.corrections.as_mut().and_then(|c| c.serial.as_mut()).filter(|s| s.port == "pty") else {
        return Ok((cfg, None));
    };
    let Payload::Fix(f) = &ms[0].payload else { unreachable!("GNSS model yields Fix payloads") };
    let base = SimBaseStation::spawn(f.lat_deg, f.lon_deg, f.height_m)
        .map_err(|e| DeviceError::failed_by(&cfg.name, "cannot start the simulated base station's radio on a pty", e))?;
    serial.port = base.path.clone();
    Ok((cfg, Some(base)))
}

impl EmulatedZedF9p {
    /// `realtime`: on the wall clock, else as fast as the host reads.
    pub fn spawn(cfg: &DeviceConfig, ms: Arc<Vec<SimMeasurement>>, realtime: bool, faults: Vec<(u64, ubx_emu::Fault)>) -> Result<Self, DeviceError> {
        Self::spawn_with(cfg, ms, realtime, None, faults)
    }

    /// On the device's virtual clock (`sensorbox sim`, module docs).
    pub fn spawn_paced(cfg: &DeviceConfig, ms: Arc<Vec<SimMeasurement>>, pace: VirtualPace) -> Result<Self, DeviceError> {
        Self::spawn_with(cfg, ms, false, Some(pace), Vec::new())
    }

    fn spawn_with(cfg: &DeviceConfig, ms: Arc<Vec<SimMeasurement>>, realtime: bool, pace: Option<VirtualPace>, faults: Vec<(u64, ubx_emu::Fault)>) -> Result<Self, DeviceError> {
        if ms.is_empty() {
            return Err(DeviceError::failed(&cfg.name, "simulated ZED-F9P: the GNSS model produced no epochs"));
        }
        let (cfg, base) = with_sim_corrections(cfg, &ms, realtime)?;
        let cfg = &cfg;
        use serialport::SerialPort;
        let (mut master, slave) = TTYPort::pair().map_err(|e| failed(cfg, "cannot open a pty for the ZED-F9P emulator", e))?;
        master.set_timeout(Duration::from_millis(5)).map_err(|e| failed(cfg, "pty", e))?;
        // A host that does not read must not stop the receiver: its transmit buffer decides.
        sensorbox_serial_link::set_nonblocking(&master).map_err(|e| failed(cfg, "pty", e))?;
        let path = slave.name().unwrap_or_else(|| "pty".into());
        let outputs_on = Arc::new(AtomicBool::new(false));
        let gate = pace.as_ref().map(|p| PaceGate::new(p.clock.clone()));
        let port = GatedPort { inner: master, splitter: FrameSplitter::new(), nav_pvt_key: keys::NAV_PVT.usb, outputs_on: outputs_on.clone(), gate: gate.clone() };
        let source = GnssEpochs { ms, outputs_on, cursor: 0, realtime, last_k: None, gate: pace.as_ref().zip(gate.clone()).map(|(p, g)| (p.world.clone(), g)) };
        let config = ubx_emu::EmulatorConfig {
            pace: if realtime { Pace::RealTime } else { Pace::AsFastAsPossible },
            port: ReceiverPort::Usb,
            scheduled_faults: faults,
            ..ubx_emu::EmulatorConfig::default()
        };
        let emulator = ubx_emu::spawn(config, Box::new(source), port).map_err(|e| failed(cfg, "cannot start the ZED-F9P emulator", e))?;
        let mut opts = ZedF9pOptions::for_config(cfg, &path);
        let mut host: Box<dyn SerialPort> = match (pace, gate) {
            (Some(p), Some(gate)) => {
                opts.clock = p.clock;
                Box::new(GatedHost::new(slave, gate))
            }
            _ => Box::new(slave),
        };
        host.set_timeout(Duration::from_millis(100)).map_err(|e| failed(cfg, "pty", e))?;
        opts.rover.port = ReceiverPort::Usb;
        opts.simulated = true;
        let producer = ZedF9p::with_port(cfg, &path, host, opts)?;
        Ok(EmulatedZedF9p { producer, emulator, _base: base })
    }

    pub fn producer(&self) -> &ZedF9p {
        &self.producer
    }

    /// The emulator's account of every message it sent or lost.
    pub fn tx_log(&self) -> &ubx_emu::EmulatorTxLog {
        self.emulator.tx_log()
    }
}

impl Producer for EmulatedZedF9p {
    fn describe(&self) -> DeviceDescription {
        self.producer.describe()
    }
    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        self.producer.next()
    }
    fn live_status(&self) -> Option<Arc<dyn LiveStatus>> {
        self.producer.live_status()
    }
    fn link_counters(&self) -> Option<LinkCounters> {
        self.producer.link_counters()
    }
}
