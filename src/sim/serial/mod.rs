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
//! Three pacings ([`open`] picks the first two, for the simulated device family `sim::devices`):
//! - real time ([`open_emulated`], for the daemon): the emulators run on the wall clock, the
//!   producers read the pty and stamp with the real host clock;
//! - offline ([`Paced`], for `sensorbox sim`): each emulator sends its packets on its device's
//!   virtual clock through a [`PaceGate`], a discrete-event model of the serial line: a packet
//!   leaves at its arrival instant (the model's true time plus latency) once the host has read
//!   everything before it, and the producer, reading that clock, stamps it with exactly that
//!   instant. The producers run unchanged; nothing is re-timed afterwards.
//! - as fast as possible (`spawn` without a clock, for tests): the emulators stream as fast as
//!   the host reads, stamped with the wall clock.
//!
//! In real time the emulated devices have their transmit buffers (`sensorbox-serial-link`): a
//! host that does not read in time loses packets as on the box, each one in the emulator's
//! transmit log ([`EmulatedMti300::tx_log`], [`EmulatedZedF9p::tx_log`]) and counted by the
//! producers as a gap. The other two pacings wait for the host and lose nothing.

mod mti300;
mod pace;
mod zed_f9p;

pub use mti300::{EmulatedMti300, EmulatorFaults, ImuTable};
pub use pace::{GatedHost, PaceGate, Paced, VirtualPace};
pub use zed_f9p::{emulated_epoch, EmulatedZedF9p};

use std::sync::Arc;

use pace::last_arrival;
use super::clock::VirtualClock;
use super::world::SimWorld;
use crate::config::{DeviceConfig, DeviceKind};
use super::devices::Pacing;
use crate::devices::{DeviceError, Producer};
use crate::sample::*;

pub(super) fn failed(cfg: &DeviceConfig, what: &str, e: impl Into<crate::devices::Cause>) -> DeviceError {
    DeviceError::failed_by(&cfg.name, what, e)
}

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

/// Opens a simulated serial device (`sim-mti300`, `sim-zed-f9p`) of `world` in `pacing`.
pub fn open(cfg: &DeviceConfig, world: &Arc<SimWorld>, pacing: Pacing) -> Result<Box<dyn Producer>, DeviceError> {
    match (pacing, cfg.kind) {
        (Pacing::Live, _) => open_emulated(cfg, world.clone()),
        (Pacing::Offline, DeviceKind::SimMti300) => {
            let table = Arc::new(ImuTable::new(world.imu_measurements(cfg)));
            let clock = Arc::new(VirtualClock::new(world.start));
            let last_mono_ns = last_arrival(world, &table.imu);
            // After the last measurement's packet the emulator falls silent (the gate holds it).
            let dev = EmulatedMti300::spawn_paced(cfg, table, VirtualPace { world: world.clone(), clock: clock.clone() }, Vec::new())?;
            Ok(Box::new(Paced::new(dev, clock, last_mono_ns)))
        }
        (Pacing::Offline, DeviceKind::SimZedF9p) => {
            let ms = Arc::new(world.gnss_measurements(cfg));
            let clock = Arc::new(VirtualClock::new(world.start));
            let last_mono_ns = last_arrival(world, &ms);
            let dev = EmulatedZedF9p::spawn_paced(cfg, ms, VirtualPace { world: world.clone(), clock: clock.clone() })?;
            Ok(Box::new(Paced::new(dev, clock, last_mono_ns)))
        }
        (Pacing::Offline, other) => Err(DeviceError::NotBuiltIn { device: cfg.name.clone(), kind: other.as_str().into(), why: "sim::serial emulates only sim-mti300 and sim-zed-f9p".into() }),
    }
}
