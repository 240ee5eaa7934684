//! The simulated MTi-300: the Xsens emulator fed by the IMU model, read by the real producer.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use sensorbox_ublox::emulator as ubx_emu;
use sensorbox_xsens::emulator::{
    spawn_on_pty, AsFastAsPossible, Emulator, EmulatorConfig as XsensEmulatorConfig, EmulatorTxLog as XsensTxLog,
    ImuTruthSample, MotionSource, RealTime, ScheduledFault, TimeSource,
};
use sensorbox_xsens::ids::BaudRate;
use serialport::TTYPort;
use tracing::debug;

use super::super::sensors::{ImuOutput, SimMeasurement};
use super::super::world::SimWorld;
use crate::config::DeviceConfig;
use crate::devices::mti300::{self, Mti300, Mti300Options};
use crate::devices::{DeviceDescription, DeviceError, Producer};
use crate::sample::*;
use crate::session::manifest::LinkCounters;
use super::failed;
use super::pace::{CountedMaster, EmulatorThread, GatedHost, PaceGate, VirtualPace};

/// Temperature the emulated MTi reports, °C (the model has none).
const EMULATED_TEMPERATURE_C: f64 = 25.0;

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
    _emulator: Box<dyn Send>,
    tx_log: XsensTxLog,
}

/// The emulator side of the offline pacing: packet `k` (device time `k / 400 s`) leaves at
/// measurement `k`'s arrival instant; after the model's last one the emulator waits.
struct GatedTime {
    table: Arc<ImuTable>,
    world: Arc<SimWorld>,
    gate: Arc<PaceGate>,
    /// The device clock itself: jumps to each packet, as fast as the port takes the bytes.
    clock: AsFastAsPossible,
}

impl TimeSource for GatedTime {
    fn restart(&mut self) {
        self.clock.restart();
    }
    fn now_s(&mut self) -> f64 {
        self.clock.now_s()
    }
    fn wait_until(&mut self, t_s: f64) {
        self.clock.wait_until(t_s);
        let k = (t_s * mti300::IMU_RATE_HZ as f64).round() as usize;
        match self.table.imu.get(k) {
            Some(m) => self.gate.send_at(self.world.host(m.true_t + m.latency_s)),
            None => self.gate.park(),
        }
    }
}

impl EmulatedMti300 {
    /// `realtime_t0`: `Some(true time at power-up)` for wall-clock pacing, `None` for as fast
    /// as the host reads.
    pub fn spawn(cfg: &DeviceConfig, table: Arc<ImuTable>, realtime_t0: Option<f64>, faults: Vec<ScheduledFault>) -> Result<Self, DeviceError> {
        Self::spawn_with(cfg, table, realtime_t0, None, faults, None)
    }

    /// As [`spawn`](Self::spawn) in real time, the host's tty holding `host_rx_buffer_bytes`
    /// beyond the pty (default: a Linux tty's 640 KiB; tests give 0 so a stall loses soon).
    pub fn spawn_with_host_buffer(cfg: &DeviceConfig, table: Arc<ImuTable>, realtime_t0: f64, faults: Vec<ScheduledFault>, host_rx_buffer_bytes: usize) -> Result<Self, DeviceError> {
        Self::spawn_with(cfg, table, Some(realtime_t0), None, faults, Some(host_rx_buffer_bytes))
    }

    /// On the device's virtual clock (`sensorbox sim`, module docs).
    pub fn spawn_paced(cfg: &DeviceConfig, table: Arc<ImuTable>, pace: VirtualPace, faults: Vec<ScheduledFault>) -> Result<Self, DeviceError> {
        Self::spawn_with(cfg, table, None, Some(pace), faults, None)
    }

    fn spawn_with(
        cfg: &DeviceConfig,
        table: Arc<ImuTable>,
        realtime_t0: Option<f64>,
        pace: Option<VirtualPace>,
        faults: Vec<ScheduledFault>,
        host_rx_buffer_bytes: Option<usize>,
    ) -> Result<Self, DeviceError> {
        if table.is_empty() {
            return Err(DeviceError::failed(&cfg.name, "simulated MTi-300: the IMU model produced no measurements"));
        }
        let (mut emu_cfg, _) = xsens_config(cfg, faults)?;
        if let Some(b) = host_rx_buffer_bytes {
            emu_cfg.host_rx_buffer_bytes = b;
        }
        let tx_log = emu_cfg.tx_log.clone();
        let motion = ImuMotion { table: table.clone(), realtime_t0 };
        let gate = pace.as_ref().map(|p| PaceGate::new(p.clock.clone()));
        let (emulator, path, port): (Box<dyn Send>, String, TTYPort) = match (realtime_t0, &pace, &gate) {
            (None, Some(p), Some(g)) => {
                // Our own pty, so the emulator's writes are counted for the gate.
                use serialport::SerialPort;
                let (master, mut slave) = TTYPort::pair().map_err(|e| failed(cfg, "cannot open a pty for the MTi-300 emulator", e))?;
                sensorbox_serial_link::set_nonblocking(&master).map_err(|e| failed(cfg, "pty", e))?;
                let path = slave.name().unwrap_or_else(|| "pty".into());
                slave.set_baud_rate(emu_cfg.baud_rate.bps()).map_err(|e| failed(cfg, "pty", e))?;
                let emulator = Emulator::new(emu_cfg, motion, GatedTime { table, world: p.world.clone(), gate: g.clone(), clock: AsFastAsPossible::default() });
                let stop = Arc::new(AtomicBool::new(false));
                let (stop_thread, master) = (stop.clone(), CountedMaster { inner: master, gate: g.clone() });
                let thread = std::thread::Builder::new()
                    .name("mti300-emulator".into())
                    .spawn(move || {
                        if let Err(e) = emulator.run(master, stop_thread) {
                            debug!(error = %e, "paced MTi-300 emulator stopped");
                        }
                    })
                    .map_err(|e| failed(cfg, "cannot start the MTi-300 emulator", e))?;
                (Box::new(EmulatorThread { stop, thread: Some(thread) }), path, slave)
            }
            _ => {
                let spawned = match realtime_t0 {
                    Some(_) => spawn_on_pty(Emulator::new(emu_cfg, motion, RealTime::default())),
                    None => spawn_on_pty(Emulator::new(emu_cfg, motion, AsFastAsPossible::default())),
                };
                let mut emulator = spawned.map_err(|e| failed(cfg, "cannot start the MTi-300 emulator on a pty", e))?;
                let path = emulator.path.clone();
                let port = emulator.take_host_port().ok_or_else(|| DeviceError::failed(&cfg.name, "MTi-300 emulator: pty has no host side"))?;
                (Box::new(emulator), path, port)
            }
        };
        let mut opts = Mti300Options::for_config(cfg)?;
        // The emulator powers up like the device: WakeUp, and Config if it is acknowledged.
        opts.wakeup_wait = Some(Duration::from_secs(2));
        opts.simulated = true;
        let producer = match (pace, gate) {
            (Some(p), Some(gate)) => {
                opts.clock = p.clock;
                let host: Box<dyn sensorbox_xsens::driver::BytePort> = Box::new(GatedHost::new(port, gate));
                Mti300::with_port(cfg, &path, host, opts)?
            }
            _ => Mti300::with_port(cfg, &path, port, opts)?,
        };
        Ok(EmulatedMti300 { producer, _emulator: emulator, tx_log })
    }

    pub fn producer(&self) -> &Mti300 {
        &self.producer
    }

    /// The emulator's account of every packet it sent or lost.
    pub fn tx_log(&self) -> &XsensTxLog {
        &self.tx_log
    }
}

impl Producer for EmulatedMti300 {
    fn describe(&self) -> DeviceDescription {
        self.producer.describe()
    }
    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        self.producer.next()
    }
    fn link_counters(&self) -> Option<LinkCounters> {
        self.producer.link_counters()
    }
}
