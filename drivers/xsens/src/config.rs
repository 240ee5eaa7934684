//! Output configuration from the daemon's config file, its validation against the MTi-300's
//! rates, and the packet schedule it implies.

use crate::ids::{BaudRate, CoordinateFrame, DataId, DataKind, Precision};
use crate::message::{OutputSetting, FREQUENCY_EVERY_PACKET};
use serde::{Deserialize, Serialize};

/// Base rate of orientation, acceleration, angular velocity, magnetic and temperature
/// outputs on an MTi-x00 (xspublic `mtix00device.cpp`).
pub const BASE_RATE_HZ: u16 = 400;
/// Rate of the high-rate outputs AccelerationHR and RateOfTurnHR.
pub const HIGH_RATE_HZ: u16 = 1000;
/// SampleTimeFine ticks per second.
pub const SAMPLE_TIME_FINE_HZ: u32 = 10_000;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    #[error("{output}: {hz} Hz is not allowed; use a divisor of {max} Hz (or 0 to disable)")]
    BadRate { output: &'static str, hz: u16, max: u16 },
    #[error("the output configuration enables no output")]
    Empty,
    #[error("output configuration entry {id} with frequency {frequency} cannot be represented: {reason}")]
    BadSetting { id: DataId, frequency: u16, reason: &'static str },
}

/// Which outputs the MTi streams and how fast; 0 Hz disables an output. Deserialises from
/// the daemon config, e.g. `{ quaternion_hz = 400, precision = "fp1632", frame = "NED" }`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputConfig {
    pub precision: Precision,
    pub frame: CoordinateFrame,
    pub quaternion_hz: u16,
    pub acceleration_hz: u16,
    pub rate_of_turn_hz: u16,
    pub magnetic_field_hz: u16,
    pub temperature_hz: u16,
    pub acceleration_hr_hz: u16,
    pub rate_of_turn_hr_hz: u16,
    pub sample_time_fine: bool,
    pub packet_counter: bool,
    pub status_word: bool,
}

impl Default for OutputConfig {
    fn default() -> Self {
        OutputConfig {
            precision: Precision::Float32,
            frame: CoordinateFrame::Enu,
            quaternion_hz: 400,
            acceleration_hz: 400,
            rate_of_turn_hz: 400,
            magnetic_field_hz: 100,
            temperature_hz: 10,
            acceleration_hr_hz: 0,
            rate_of_turn_hr_hz: 0,
            sample_time_fine: true,
            packet_counter: true,
            status_word: true,
        }
    }
}

impl OutputConfig {
    /// Every output at its maximum rate.
    pub fn full_rate() -> Self {
        OutputConfig {
            magnetic_field_hz: 400,
            temperature_hz: 400,
            acceleration_hr_hz: 1000,
            rate_of_turn_hr_hz: 1000,
            ..OutputConfig::default()
        }
    }

    /// The SetOutputConfiguration entries, after checking every rate.
    pub fn settings(&self) -> Result<Vec<OutputSetting>, ConfigError> {
        let rated = [
            (DataKind::Quaternion, self.quaternion_hz, BASE_RATE_HZ),
            (DataKind::Acceleration, self.acceleration_hz, BASE_RATE_HZ),
            (DataKind::RateOfTurn, self.rate_of_turn_hz, BASE_RATE_HZ),
            (DataKind::MagneticField, self.magnetic_field_hz, BASE_RATE_HZ),
            (DataKind::Temperature, self.temperature_hz, BASE_RATE_HZ),
            (DataKind::AccelerationHr, self.acceleration_hr_hz, HIGH_RATE_HZ),
            (DataKind::RateOfTurnHr, self.rate_of_turn_hr_hz, HIGH_RATE_HZ),
        ];
        let mut out = Vec::new();
        let flags = [
            (DataKind::PacketCounter, self.packet_counter),
            (DataKind::SampleTimeFine, self.sample_time_fine),
            (DataKind::StatusWord, self.status_word),
        ];
        for (kind, on) in flags {
            if on {
                out.push(OutputSetting { id: DataId::new(kind, self.precision, self.frame), frequency: FREQUENCY_EVERY_PACKET });
            }
        }
        let mut any_rated = false;
        for (kind, hz, max) in rated {
            if hz == 0 {
                continue;
            }
            if hz > max || max % hz != 0 {
                return Err(ConfigError::BadRate { output: kind.name(), hz, max });
            }
            any_rated = true;
            out.push(OutputSetting { id: DataId::new(kind, self.precision, self.frame), frequency: hz });
        }
        if !any_rated {
            return Err(ConfigError::Empty);
        }
        Ok(out)
    }
}

/// What the driver sets up before measuring.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeviceSetup {
    /// Baud rate to switch to; `None` keeps the current one. 400 Hz of full output needs
    /// at least 460800.
    pub baud_rate: Option<BaudRate>,
    pub outputs: OutputConfig,
}

impl Default for DeviceSetup {
    fn default() -> Self {
        DeviceSetup { baud_rate: Some(BaudRate::B921600), outputs: OutputConfig::default() }
    }
}

/// The packets an output configuration produces, on the 10 kHz SampleTimeFine grid: a
/// packet goes out at every tick where some rated output is due and carries every output
/// due at that tick plus the "every packet" items. This is how the emulator schedules.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutputSchedule {
    /// (setting, period in ticks; 0 = every packet)
    entries: Vec<(OutputSetting, u32)>,
}

impl OutputSchedule {
    pub fn new(settings: &[OutputSetting]) -> Result<OutputSchedule, ConfigError> {
        let mut entries = Vec::with_capacity(settings.len());
        for &s in settings {
            let period = if s.frequency == FREQUENCY_EVERY_PACKET || s.frequency == 0 {
                0
            } else if SAMPLE_TIME_FINE_HZ.is_multiple_of(s.frequency as u32) {
                SAMPLE_TIME_FINE_HZ / s.frequency as u32
            } else {
                return Err(ConfigError::BadSetting {
                    id: s.id,
                    frequency: s.frequency,
                    reason: "frequency does not divide the 10 kHz sample clock",
                });
            };
            entries.push((s, period));
        }
        if entries.iter().all(|(_, p)| *p == 0) {
            return Err(ConfigError::Empty);
        }
        Ok(OutputSchedule { entries })
    }

    /// Outputs due at `tick`, or `None` when no packet goes out then.
    pub fn due_at(&self, tick: u64) -> Option<Vec<OutputSetting>> {
        let rated_due = self.entries.iter().any(|&(_, p)| p != 0 && tick.is_multiple_of(p as u64));
        rated_due.then(|| {
            self.entries
                .iter()
                .filter(|&&(_, p)| p == 0 || tick.is_multiple_of(p as u64))
                .map(|&(s, _)| s)
                .collect()
        })
    }

    /// Next tick after `tick` with a packet.
    pub fn next_tick_after(&self, tick: u64) -> u64 {
        self.entries
            .iter()
            .filter(|&&(_, p)| p != 0)
            .map(|&(_, p)| (tick / p as u64 + 1) * p as u64)
            .min()
            .expect("schedule has a rated output")
    }

    /// Packets and wire bytes per second (frame overhead included), counted over one second.
    pub fn load_per_second(&self) -> (u32, u64) {
        let mut packets = 0;
        let mut bytes = 0u64;
        let mut tick = 0;
        while tick < SAMPLE_TIME_FINE_HZ as u64 {
            if let Some(due) = self.due_at(tick) {
                packets += 1;
                let payload: usize = due
                    .iter()
                    .map(|s| 3 + s.id.kind().map_or(0, |k| k.payload_size(s.id.precision())))
                    .sum();
                bytes += (payload + if payload >= 255 { 7 } else { 5 }) as u64;
            }
            tick = self.next_tick_after(tick);
        }
        (packets, bytes)
    }
}

/// Whether a UART at `baud` (8N1: 10 bits per byte) carries `bytes_per_second`.
pub fn fits_baud(bytes_per_second: u64, baud: BaudRate) -> bool {
    bytes_per_second * 10 <= baud.bps() as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_settings_and_rates() {
        let s = OutputConfig::default().settings().unwrap();
        let ids: Vec<u16> = s.iter().map(|e| e.id.0).collect();
        assert_eq!(ids, vec![0x1020, 0x1060, 0xE020, 0x2010, 0x4020, 0x8020, 0xC020, 0x0810]);
        let cfg = OutputConfig { precision: Precision::Fp1632, frame: CoordinateFrame::Ned, ..OutputConfig::default() };
        let s = cfg.settings().unwrap();
        assert!(s.iter().any(|e| e.id.0 == 0x2016 && e.frequency == 400));
        assert!(s.iter().any(|e| e.id.0 == 0x0812 && e.frequency == 10), "temperature has no frame bits");
        let bad = OutputConfig { quaternion_hz: 300, ..OutputConfig::default() };
        assert_eq!(bad.settings().unwrap_err(), ConfigError::BadRate { output: "quaternion", hz: 300, max: 400 });
        let bad = OutputConfig { rate_of_turn_hr_hz: 2000, ..OutputConfig::default() };
        assert!(bad.settings().is_err());
    }

    #[test]
    fn deserialises_from_toml_like_json() {
        let cfg: OutputConfig =
            serde_json::from_str(r#"{"quaternion_hz": 100, "precision": "fp1220", "frame": "NWU"}"#).unwrap();
        assert_eq!(cfg.quaternion_hz, 100);
        assert_eq!(cfg.precision, Precision::Fp1220);
        assert_eq!(cfg.frame, CoordinateFrame::Nwu);
        assert_eq!(cfg.acceleration_hz, 400);
        assert!(serde_json::from_str::<OutputConfig>(r#"{"quaternion": 1}"#).is_err());
        let setup: DeviceSetup = serde_json::from_str(r#"{"baud_rate": 460800}"#).unwrap();
        assert_eq!(setup.baud_rate, Some(BaudRate::B460800));
        assert!(serde_json::from_str::<DeviceSetup>(r#"{"baud_rate": 123}"#).is_err());
    }

    #[test]
    fn schedule_union_of_400_and_1000_hz() {
        let s = OutputConfig::full_rate().settings().unwrap();
        let sched = OutputSchedule::new(&s).unwrap();
        // 400 Hz every 25 ticks, 1000 Hz every 10: they meet every 50 ticks (200 Hz).
        let (packets, bytes) = sched.load_per_second();
        assert_eq!(packets, 1000 + 400 - 200);
        assert!(bytes > 0);
        assert!(sched.due_at(25).unwrap().iter().all(|e| e.id.kind() != Some(DataKind::AccelerationHr)));
        assert_eq!(sched.due_at(50).unwrap().len(), s.len());
        assert_eq!(sched.due_at(5), None);
        assert_eq!(sched.next_tick_after(20), 25);
        // The reference: 400 Hz quaternion+acc+gyro needs >= 460800 baud.
        let base = OutputConfig { magnetic_field_hz: 0, temperature_hz: 0, ..OutputConfig::default() };
        let (_, bps) = OutputSchedule::new(&base.settings().unwrap()).unwrap().load_per_second();
        assert!(!fits_baud(bps, BaudRate::B115200) && !fits_baud(bps, BaudRate::B230400));
        assert!(fits_baud(bps, BaudRate::B460800));
    }
}
