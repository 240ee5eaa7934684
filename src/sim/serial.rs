//! The simulated MTi-300 and ZED-F9P as byte-level emulators on pseudo-terminals, read by the
//! real producers of `crate::devices`, so the simulator and the daemon's simulated box run the
//! real Xbus and UBX driver code end to end.
//!
//! The emulators' content comes from the simulator's measurement models
//! ([`sensors::simulate_imu`], [`sensors::simulate_gnss`]): the emulator asks for the motion at
//! its device time (or for its next epoch) and gets the model's measurement for that time; it
//! only quantises it as the device does (float32 MTData2; 1e-7 deg / mm NAV-PVT, 1e-9 deg /
//! 0.1 mm HPPOSLLH, f32 NAV-COV).
//!
//! Two pacings:
//! - real time ([`open_emulated`], for the daemon): the emulators run on the wall clock, the
//!   producers read the pty and stamp with the real host clock;
//! - as fast as possible ([`OfflineImu`], [`OfflineGnss`], for `sensorbox sim`): the emulators
//!   stream on virtual time and the samples get the SIMULATED host time of the measurement
//!   they came from (`host(true_t + latency_s)`), found through the SampleTimeFine tick of the
//!   packet (IMU) or the GNSS time of the epoch.

use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use sensorbox_ublox::cfg::{keys, parse_items};
use sensorbox_ublox::device::ReceiverPort;
use sensorbox_ublox::emulator::{self as ubx_emu, EmulatedEpoch, EpochSource, Pace};
use sensorbox_ublox::frame::{FrameKind, FrameSplitter};
use sensorbox_ublox::ubx::{id as ubx_id, CarrierSolution as UbxCarrier, FixType as UbxFix};
use sensorbox_xsens::emulator::{
    spawn_on_pty, AsFastAsPossible, Emulator, EmulatorConfig as XsensEmulatorConfig, ImuTruthSample, MotionSource, PtyEmulator,
    RealTime, ScheduledFault,
};
use sensorbox_xsens::ids::BaudRate;
use serialport::TTYPort;
use tracing::debug;

use super::base_station::SimBaseStation;
use super::sensors::{ImuOutput, SimMeasurement};
use super::world::SimWorld;
use crate::config::{DeviceConfig, DeviceKind};
use crate::daemon::device::{DeviceDescription, DeviceError, Producer};
use crate::devices::mti300::{self, Mti300, Mti300Options};
use crate::devices::zed_f9p::{ZedF9p, ZedF9pOptions};
use crate::sample::*;

/// How long an offline source waits for its emulator before giving up (a loaded machine).
const OFFLINE_PATIENCE: Duration = Duration::from_secs(20);

/// Temperature the emulated MTi reports, °C (the model has none).
const EMULATED_TEMPERATURE_C: f64 = 25.0;

fn failed(cfg: &DeviceConfig, what: &str, e: impl std::fmt::Display) -> DeviceError {
    DeviceError::Failed { device: cfg.name.clone(), reason: format!("{what}: {e}") }
}

fn host_at(start: HostTime, t: f64) -> HostTime {
    let d = (t * 1e9).round() as i64;
    HostTime { mono_ns: (start.mono_ns as i64 + d) as u64, real_ns: (start.real_ns as i64 + d) as u64 }
}

// ---------------------------------------------------------------------------------------------
// MTi-300
// ---------------------------------------------------------------------------------------------

/// The IMU model's measurements, indexed by packet: packet `k` of the 400 Hz stream is
/// measurement `k`; the magnetometer's measurement `k / 4` is the latest one at packet `k`.
pub struct ImuTable {
    pub imu: Vec<SimMeasurement>,
    pub mag: Vec<SimMeasurement>,
    mag_every: usize,
}

impl ImuTable {
    pub fn new(out: ImuOutput) -> Self {
        // The model emits one magnetometer sample every IMU_RATE / MAG_RATE packets (4).
        let mag_every = (mti300::IMU_RATE_HZ / mti300::MAG_RATE_HZ) as usize;
        ImuTable { imu: out.imu, mag: out.mag, mag_every }
    }

    pub fn len(&self) -> usize {
        self.imu.len()
    }

    pub fn is_empty(&self) -> bool {
        self.imu.is_empty()
    }

    /// What the emulated sensor measures at packet `k`.
    pub fn truth(&self, k: usize) -> ImuTruthSample {
        let Payload::Imu(imu) = &self.imu[k].payload else { unreachable!("IMU model yields Imu payloads") };
        let q = imu.orientation.unwrap_or(crate::geom::Quat::IDENTITY);
        let field = match self.mag.get((k / self.mag_every).min(self.mag.len().saturating_sub(1))).map(|m| &m.payload) {
            Some(Payload::MagneticField(m)) => m.field,
            _ => crate::geom::Vec3::ZERO,
        };
        // The MTi's normalised units: 1.0 = the site field the producer multiplies back.
        let au = field.scale(1.0 / (mti300::SITE_FIELD_UT * 1e-6));
        ImuTruthSample {
            specific_force_mps2: imu.linear_acceleration.to_array(),
            angular_rate_radps: imu.angular_velocity.to_array(),
            orientation_wxyz: [q.w, q.x, q.y, q.z],
            magnetic_field_au: au.to_array(),
            temperature_c: EMULATED_TEMPERATURE_C,
        }
    }
}

/// Feeds the emulator: `t_s` (its device time) picks the model's measurement.
struct ImuMotion {
    table: Arc<ImuTable>,
    /// Offline: packet `k` = `round(t_s * 400)`. Real time: true time `t0 + t_s` picks the
    /// measurement, wrapping around the model's run.
    realtime_t0: Option<f64>,
}

impl MotionSource for ImuMotion {
    fn sample(&mut self, t_s: f64) -> ImuTruthSample {
        let n = self.table.len();
        let k = match self.realtime_t0 {
            None => ((t_s * mti300::IMU_RATE_HZ as f64).round() as usize).min(n - 1),
            Some(t0) => {
                let first = self.table.imu[0].true_t;
                let dt = if n > 1 { (self.table.imu[n - 1].true_t - first) / (n - 1) as f64 } else { 1.0 };
                (((t0 + t_s - first) / dt).round().max(0.0) as usize) % n
            }
        };
        self.table.truth(k)
    }
}

/// Faults to inject into the emulators (tests).
#[derive(Debug, Clone, Default)]
pub struct EmulatorFaults {
    pub imu: Vec<ScheduledFault>,
    pub gnss: Vec<(u64, ubx_emu::Fault)>,
}

fn xsens_config(cfg: &DeviceConfig, faults: Vec<ScheduledFault>) -> Result<(XsensEmulatorConfig, BaudRate), DeviceError> {
    let opts = Mti300Options::for_config(cfg)?;
    // Powered up at the configured baud, so configuring needs no reset.
    let emu = XsensEmulatorConfig { baud_rate: opts.baud, faults, ..XsensEmulatorConfig::default() };
    Ok((emu, opts.baud))
}

/// The real [`Mti300`] producer reading an emulated MTi-300 on a pty.
pub struct EmulatedMti300 {
    // Dropped first: the host closes its port before the emulator is stopped.
    producer: Mti300,
    _emulator: PtyEmulator,
}

impl EmulatedMti300 {
    /// `realtime_t0`: `Some(true time at power-up)` for wall-clock pacing, `None` for offline.
    pub fn spawn(cfg: &DeviceConfig, table: Arc<ImuTable>, realtime_t0: Option<f64>, faults: Vec<ScheduledFault>) -> Result<Self, DeviceError> {
        if table.is_empty() {
            return Err(failed(cfg, "simulated MTi-300", "the IMU model produced no measurements"));
        }
        let (emu_cfg, _) = xsens_config(cfg, faults)?;
        let motion = ImuMotion { table, realtime_t0 };
        let spawned = match realtime_t0 {
            Some(_) => spawn_on_pty(Emulator::new(emu_cfg, motion, RealTime::default())),
            None => spawn_on_pty(Emulator::new(emu_cfg, motion, AsFastAsPossible::default())),
        };
        let mut emulator = spawned.map_err(|e| failed(cfg, "cannot start the MTi-300 emulator on a pty", e))?;
        let path = emulator.path.clone();
        let port = emulator.take_host_port().ok_or_else(|| failed(cfg, "MTi-300 emulator", "pty has no host side"))?;
        let mut opts = Mti300Options::for_config(cfg)?;
        // The emulator powers up like the device: WakeUp, and Config if it is acknowledged.
        opts.wakeup_wait = Some(Duration::from_secs(2));
        opts.simulated = true;
        let producer = Mti300::with_port(cfg, &path, port, opts)?;
        Ok(EmulatedMti300 { producer, _emulator: emulator })
    }

    pub fn producer(&self) -> &Mti300 {
        &self.producer
    }
}

impl Producer for EmulatedMti300 {
    fn describe(&self) -> DeviceDescription {
        self.producer.describe()
    }
    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        self.producer.next()
    }
}

/// `sensorbox sim`'s MTi-300: the emulator as fast as possible, samples re-timed to the
/// simulated host clock. Ends after the model's last measurement.
pub struct OfflineImu {
    dev: EmulatedMti300,
    table: Arc<ImuTable>,
    start: HostTime,
    done: bool,
}

impl OfflineImu {
    pub fn new(cfg: &DeviceConfig, out: ImuOutput, start: HostTime) -> Result<Self, DeviceError> {
        let table = Arc::new(ImuTable::new(out));
        // The emulator falls silent after the last measurement's packet, so the recorded raw
        // bytes end exactly there. (Not a hang-up: closing a pty master discards what the
        // host has not read yet.) It stops for good when this source is dropped.
        let n = table.len() as u64;
        let faults = vec![ScheduledFault { at_packet: n, fault: sensorbox_xsens::emulator::Fault::Stall(Duration::from_secs(24 * 3600)) }];
        let dev = EmulatedMti300::spawn(cfg, table.clone(), None, faults)?;
        Ok(OfflineImu { dev, table, start, done: false })
    }

    pub fn describe(&self) -> DeviceDescription {
        self.dev.describe()
    }

    /// The next packet's samples with their simulated host time; `None` at the end.
    pub fn next_arrival(&mut self) -> Result<Option<(HostTime, Vec<Sample>)>, DeviceError> {
        if self.done {
            return Ok(None);
        }
        let began = Instant::now();
        let (s, _) = loop {
            match self.dev.producer.next_packet() {
                Ok(p) => break p,
                // Offline the emulator streams without pause; silence is only a slow machine.
                Err(DeviceError::Silent { .. }) if began.elapsed() < OFFLINE_PATIENCE => continue,
                Err(e) => return Err(e),
            }
        };
        let ticks = s.device_ticks.ok_or_else(|| DeviceError::Failed { device: self.dev.producer.describe().name, reason: "packet without SampleTimeFine".into() })?;
        // One packet every 25 ticks of 10 kHz: packet index = measurement index.
        let k = (ticks / (10_000 / mti300::IMU_RATE_HZ as u64)) as usize;
        let k = k.min(self.table.len() - 1);
        if k + 1 == self.table.len() {
            self.done = true;
        }
        let m = &self.table.imu[k];
        let host = host_at(self.start, m.true_t + m.latency_s);
        let mut samples = self.dev.producer.samples_of(s, host);
        for x in &mut samples {
            x.host_time = host;
        }
        Ok(Some((host, samples)))
    }
}

// ---------------------------------------------------------------------------------------------
// ZED-F9P
// ---------------------------------------------------------------------------------------------

fn ubx_fix(f: FixType) -> UbxFix {
    match f {
        FixType::NoFix => UbxFix::NoFix,
        FixType::DeadReckoning => UbxFix::DeadReckoning,
        FixType::Fix2D => UbxFix::Fix2D,
        FixType::Fix3D => UbxFix::Fix3D,
        FixType::GnssDeadReckoning => UbxFix::GnssDeadReckoning,
        FixType::TimeOnly => UbxFix::TimeOnly,
    }
}

fn ubx_carrier(c: CarrierSolution) -> UbxCarrier {
    match c {
        CarrierSolution::None => UbxCarrier::None,
        CarrierSolution::Float => UbxCarrier::Float,
        CarrierSolution::Fixed => UbxCarrier::Fixed,
    }
}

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
        fix_type: ubx_fix(f.fix_type),
        carrier: ubx_carrier(f.carrier),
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
        self.inner.write(buf)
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
    _emulator: ubx_emu::EmulatorHandle,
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
    let base = SimBaseStation::spawn(f.lat_deg, f.lon_deg, f.height_m).map_err(|e| DeviceError::Failed {
        device: cfg.name.clone(),
        reason: format!("cannot start the simulated base station's radio on a pty: {e}"),
    })?;
    serial.port = base.path.clone();
    Ok((cfg, Some(base)))
}

impl EmulatedZedF9p {
    pub fn spawn(cfg: &DeviceConfig, ms: Arc<Vec<SimMeasurement>>, realtime: bool, faults: Vec<(u64, ubx_emu::Fault)>) -> Result<Self, DeviceError> {
        if ms.is_empty() {
            return Err(failed(cfg, "simulated ZED-F9P", "the GNSS model produced no epochs"));
        }
        let (cfg, base) = with_sim_corrections(cfg, &ms, realtime)?;
        let cfg = &cfg;
        use serialport::SerialPort;
        let (mut master, slave) = TTYPort::pair().map_err(|e| failed(cfg, "cannot open a pty for the ZED-F9P emulator", e))?;
        master.set_timeout(Duration::from_millis(5)).map_err(|e| failed(cfg, "pty", e))?;
        let path = slave.name().unwrap_or_else(|| "pty".into());
        let outputs_on = Arc::new(AtomicBool::new(false));
        let port = GatedPort { inner: master, splitter: FrameSplitter::new(), nav_pvt_key: keys::NAV_PVT.usb, outputs_on: outputs_on.clone() };
        let source = GnssEpochs { ms, outputs_on, cursor: 0, realtime, last_k: None };
        let config = ubx_emu::EmulatorConfig {
            pace: if realtime { Pace::RealTime } else { Pace::AsFastAsPossible },
            port: ReceiverPort::Usb,
            scheduled_faults: faults,
            ..ubx_emu::EmulatorConfig::default()
        };
        let emulator = ubx_emu::spawn(config, Box::new(source), port).map_err(|e| failed(cfg, "cannot start the ZED-F9P emulator", e))?;
        let mut host: Box<dyn SerialPort> = Box::new(slave);
        host.set_timeout(Duration::from_millis(100)).map_err(|e| failed(cfg, "pty", e))?;
        let mut opts = ZedF9pOptions::for_config(cfg, &path);
        opts.rover.port = ReceiverPort::Usb;
        opts.simulated = true;
        let producer = ZedF9p::with_port(cfg, &path, host, opts)?;
        Ok(EmulatedZedF9p { producer, _emulator: emulator, _base: base })
    }

    pub fn producer(&self) -> &ZedF9p {
        &self.producer
    }
}

impl Producer for EmulatedZedF9p {
    fn describe(&self) -> DeviceDescription {
        self.producer.describe()
    }
    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        self.producer.next()
    }
    fn live_status(&self) -> Option<Arc<dyn crate::daemon::device::LiveStatus>> {
        self.producer.live_status()
    }
}

/// `sensorbox sim`'s ZED-F9P: the emulator as fast as possible, epochs re-timed to the
/// simulated host clock and numbered by the model's epoch index. Ends after the last epoch.
pub struct OfflineGnss {
    dev: EmulatedZedF9p,
    ms: Arc<Vec<SimMeasurement>>,
    start: HostTime,
    period_ns: i64,
    done: bool,
}

impl OfflineGnss {
    pub fn new(cfg: &DeviceConfig, ms: Vec<SimMeasurement>, start: HostTime) -> Result<Self, DeviceError> {
        let ms = Arc::new(ms);
        let period_ns = if ms.len() > 1 { ms[1].device_time.ns - ms[0].device_time.ns } else { 100_000_000 };
        let dev = EmulatedZedF9p::spawn(cfg, ms.clone(), false, Vec::new())?;
        Ok(OfflineGnss { dev, ms, start, period_ns: period_ns.max(1), done: false })
    }

    pub fn describe(&self) -> DeviceDescription {
        self.dev.describe()
    }

    pub fn next_arrival(&mut self) -> Result<Option<(HostTime, Vec<Sample>)>, DeviceError> {
        if self.done {
            return Ok(None);
        }
        let began = Instant::now();
        let (g, _, raw) = loop {
            match self.dev.producer.next_epoch() {
                Ok(e) => break e,
                // Offline the emulator streams without pause; silence is only a slow machine.
                Err(DeviceError::Silent { .. }) if began.elapsed() < OFFLINE_PATIENCE => continue,
                Err(e) => return Err(e),
            }
        };
        let t = g.utc_ns.ok_or_else(|| DeviceError::Failed { device: self.dev.describe().name, reason: "emulated epoch without valid UTC".into() })?;
        let k = ((t - self.ms[0].device_time.ns) as f64 / self.period_ns as f64).round().clamp(0.0, (self.ms.len() - 1) as f64) as usize;
        if k + 1 == self.ms.len() {
            self.done = true;
        }
        let m = &self.ms[k];
        let host = host_at(self.start, m.true_t + m.latency_s);
        let mut samples = self.dev.producer.samples_of(&g, host, raw);
        for s in &mut samples {
            s.host_time = host;
            if !matches!(s.payload, Payload::Raw(_)) {
                s.seq = k as u64;
            }
        }
        Ok(Some((host, samples)))
    }
}

// ---------------------------------------------------------------------------------------------
// Real time, for the daemon
// ---------------------------------------------------------------------------------------------

/// The daemon's simulated serial devices (`sim-mti300`, `sim-zed-f9p`): the real producers
/// reading emulators that run on the wall clock, fed by `world`'s models.
pub fn open_emulated(cfg: &DeviceConfig, world: Arc<SimWorld>) -> Result<Box<dyn Producer>, DeviceError> {
    open_emulated_with(cfg, world, EmulatorFaults::default())
}

pub fn open_emulated_with(cfg: &DeviceConfig, world: Arc<SimWorld>, faults: EmulatorFaults) -> Result<Box<dyn Producer>, DeviceError> {
    match cfg.kind {
        DeviceKind::SimMti300 => {
            let table = Arc::new(ImuTable::new(world.imu_measurements(cfg)));
            // True time of the emulator's power-up on the world's clock.
            let t0 = (HostTime::now().real_ns as i64 - world.start.real_ns as i64) as f64 * 1e-9;
            Ok(Box::new(EmulatedMti300::spawn(cfg, table, Some(t0), faults.imu)?))
        }
        DeviceKind::SimZedF9p => {
            let ms = Arc::new(world.gnss_measurements(cfg));
            Ok(Box::new(EmulatedZedF9p::spawn(cfg, ms, true, faults.gnss)?))
        }
        other => Err(DeviceError::NotBuiltIn {
            device: cfg.name.clone(),
            kind: other.as_str().into(),
            why: "sim::serial emulates only sim-mti300 and sim-zed-f9p".into(),
        }),
    }
}
