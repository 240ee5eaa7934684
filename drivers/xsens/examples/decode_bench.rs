//! Decode throughput of the sans-io path (framer + MTData2 decode + SI conversion) on
//! emulator-built streams, as a ratio against the MTi-300's output rates.
//!
//! `cargo run --release -p sensorbox-xsens --example decode_bench`

use sensorbox_xsens::config::{OutputConfig, OutputSchedule};
use sensorbox_xsens::ids::Precision;
use sensorbox_xsens::message::{Message, OutputSetting};
use sensorbox_xsens::mtdata2::{DataItem, DataValue, MtData2};
use sensorbox_xsens::{Framer, FramerEvent};
use std::time::Instant;

/// Stream of `seconds` of device output for `settings`, built on the emulator's schedule.
fn stream(settings: &[OutputSetting], seconds: u64) -> (Vec<u8>, u64) {
    let schedule = OutputSchedule::new(settings).expect("valid");
    let mut out = Vec::new();
    let mut packets = 0;
    let mut tick = 0u64;
    let end = seconds * 10_000;
    while tick < end {
        if let Some(due) = schedule.due_at(tick) {
            let t = tick as f64 * 1e-4;
            let items = due
                .iter()
                .filter_map(|s| {
                    use sensorbox_xsens::DataKind as K;
                    let v = match s.id.kind()? {
                        K::PacketCounter => DataValue::PacketCounter(packets as u16),
                        K::SampleTimeFine => DataValue::SampleTimeFine(tick as u32),
                        K::StatusWord => DataValue::StatusWord(3),
                        K::Quaternion => DataValue::Quaternion([t.cos(), 0.0, 0.0, t.sin()]),
                        K::Acceleration => DataValue::Acceleration([0.1, -0.2, 9.81]),
                        K::AccelerationHr => DataValue::AccelerationHr([0.1, -0.2, 9.81]),
                        K::RateOfTurn => DataValue::RateOfTurn([0.0, 0.01, t.sin()]),
                        K::RateOfTurnHr => DataValue::RateOfTurnHr([0.0, 0.01, t.sin()]),
                        K::MagneticField => DataValue::MagneticField([0.4, 0.0, -0.9]),
                        K::Temperature => DataValue::Temperature(25.0),
                        _ => return None,
                    };
                    Some(DataItem { id: s.id, value: v })
                })
                .collect();
            Message::MtData2(MtData2 { items, unknown: vec![] }).encode_into(&mut out);
            packets += 1;
        }
        tick = schedule.next_tick_after(tick);
    }
    (out, packets)
}

/// Decode `bytes` in 64-byte chunks (a USB serial read size); returns messages decoded.
fn decode(bytes: &[u8]) -> u64 {
    let mut framer = Framer::new();
    let mut n = 0;
    let mut checksum = 0.0;
    for chunk in bytes.chunks(64) {
        framer.push(chunk);
        while let Some(ev) = framer.next() {
            if let FramerEvent::Frame(f) = ev {
                let Ok(Message::MtData2(d)) = Message::from_frame(&f) else { panic!("bench stream is valid") };
                let r = d.to_imu_reading();
                checksum += r.acceleration_mps2.map_or(0.0, |a| a[2]) + r.rate_of_turn_hr_radps.map_or(0.0, |w| w[2]);
                n += 1;
            }
        }
    }
    std::hint::black_box(checksum);
    n
}

fn run(name: &str, outputs: &OutputConfig, required_msgs_per_s: f64, required_label: &str) {
    let settings = outputs.settings().expect("valid config");
    let seconds = 20;
    let (bytes, packets) = stream(&settings, seconds);
    let _ = decode(&bytes); // warm-up
    let reps = 5;
    let start = Instant::now();
    let mut decoded = 0;
    for _ in 0..reps {
        decoded += decode(&bytes);
    }
    let elapsed = start.elapsed().as_secs_f64();
    assert_eq!(decoded, packets * reps);
    let rate = decoded as f64 / elapsed;
    let device_rate = packets as f64 / seconds as f64;
    println!(
        "{name}: {packets} packets ({} B) x{reps}, {:.0} msgs/s decoded; device sends {device_rate:.0} msgs/s; \
         ratio vs requirement {required_label} = {:.0}x (vs actual packet rate {:.0}x)",
        bytes.len(),
        rate,
        rate / required_msgs_per_s,
        rate / device_rate,
    );
}

fn main() {
    let full_400 = OutputConfig { magnetic_field_hz: 400, temperature_hz: 400, ..OutputConfig::default() };
    run("400 Hz full output (float32)", &full_400, 400.0, "400 msgs/s");
    let full_400_fp = OutputConfig { precision: Precision::Fp1632, ..full_400.clone() };
    run("400 Hz full output (fp16.32)", &full_400_fp, 400.0, "400 msgs/s");
    let hr = OutputConfig {
        quaternion_hz: 0,
        acceleration_hz: 0,
        rate_of_turn_hz: 0,
        magnetic_field_hz: 0,
        temperature_hz: 0,
        acceleration_hr_hz: 1000,
        rate_of_turn_hr_hz: 1000,
        ..OutputConfig::default()
    };
    run("1000 Hz high-rate (accHR+gyrHR)", &hr, 1000.0, "1000 msgs/s");
    run("1000 Hz HR + 400 Hz full (1200 pkt/s)", &OutputConfig::full_rate(), 1000.0, "1000 msgs/s");
}
