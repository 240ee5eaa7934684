//! The driver against the emulator on a real pseudo-terminal (serialport::TTYPort::pair()).
mod common;

use std::time::{Duration, Instant};

use sensorbox_ublox::cfg::{keys, ReadLayer};
use sensorbox_ublox::device::{open_serial, DeviceError, Receiver, ReceiverEvent, RoverConfig};
use sensorbox_ublox::emulator::{spawn_pty, EmulatedEpoch, EmulatorConfig, EpochSource, Fault, Pace};
use sensorbox_ublox::ubx::{CarrierSolution, FixType};
use serialport::SerialPort;

/// A straight drive north at 1 m/s with RTK phases: float, fixed, outage (no carrier), fixed.
struct Drive {
    epochs: u64,
}

impl EpochSource for Drive {
    fn epoch(&mut self, i: u64, period: Duration) -> Option<EmulatedEpoch> {
        if i >= self.epochs {
            return None;
        }
        let t = i as f64 * period.as_secs_f64();
        let carrier = match i % 40 {
            0..=9 => CarrierSolution::Float,
            10..=24 => CarrierSolution::Fixed,
            25..=29 => CarrierSolution::None,
            _ => CarrierSolution::Fixed,
        };
        let acc = if carrier == CarrierSolution::Fixed { 0.014 } else { 0.35 };
        Some(EmulatedEpoch {
            utc_ns: 1_700_000_000_000_000_000 + (t * 1e9) as i64,
            lat_deg: 52.0 + t / 111_200.0,
            lon_deg: 5.0,
            height_m: 45.123_4,
            h_msl_m: 2.0,
            vel_ned_mps: [1.0, 0.0, 0.0],
            fix_type: FixType::Fix3D,
            carrier,
            h_acc_m: acc,
            v_acc_m: acc * 1.5,
            s_acc_mps: 0.03,
            pos_cov_ned_m2: [acc * acc, 0.0, 0.0, acc * acc, 0.0, 2.25 * acc * acc],
            vel_cov_ned_m2s2: [9e-4, 0.0, 0.0, 9e-4, 0.0, 1.6e-3],
            num_sv: 28,
        })
    }
}

fn collect_epochs<P: std::io::Read + std::io::Write>(rx: &mut Receiver<P>, n: usize, limit: Duration) -> Vec<sensorbox_ublox::sample::GnssSample> {
    let start = Instant::now();
    let mut out = Vec::new();
    while out.len() < n && start.elapsed() < limit {
        match rx.next_event() {
            Ok(Some(ReceiverEvent::Epoch(s))) => out.push(s),
            Ok(_) => {}
            Err(e) => panic!("{e}"),
        }
    }
    out
}

#[test]
fn configure_and_stream_over_pty_via_serialport_open() {
    let (emu, _slave) = spawn_pty(EmulatorConfig { pace: Pace::RealTime, ..Default::default() }, Box::new(Drive { epochs: 10_000 })).unwrap();
    // The real production path: open the pty by name through serialport.
    let port = open_serial(emu.path.as_deref().unwrap(), 460_800, Duration::from_millis(20)).unwrap();
    let mut rx = Receiver::new(port);
    let ver = rx.poll_version().unwrap();
    assert_eq!((ver.firmware(), ver.protocol_version(), ver.extension("MOD")), (Some("HPG 1.32"), Some((27, 31)), Some("ZED-F9P")));
    // Before configuration the receiver sends no UBX navigation output (1 Hz, outputs off).
    let report = rx.configure_rover(&RoverConfig::default()).unwrap();
    assert_eq!(report.acknowledged.len(), RoverConfig::default().items().unwrap().len());
    let got = rx.get_config(&[keys::RATE_MEAS, keys::NAV_PVT.usb, keys::NAVHPG_DGNSSMODE], ReadLayer::Ram).unwrap();
    assert_eq!(got.iter().map(|i| i.value).collect::<Vec<_>>(), vec![100, 1, 3]);
    rx.delete_config(&[keys::NAVHPG_DGNSSMODE], sensorbox_ublox::cfg::Layers::BBR).unwrap();
    let t0 = Instant::now();
    let epochs = collect_epochs(&mut rx, 30, Duration::from_secs(10));
    let dt = t0.elapsed().as_secs_f64();
    assert_eq!(epochs.len(), 30);
    // 10 Hz pacing: consecutive iTOW differ by 100 ms.
    for w in epochs.windows(2) {
        assert_eq!(w[1].itow_ms - w[0].itow_ms, 100);
    }
    assert!(epochs.iter().all(|e| e.high_precision && e.pos_cov_ned_m2.is_some()));
    assert!(epochs.iter().any(|e| e.carrier == CarrierSolution::Fixed));
    eprintln!("30 epochs in {dt:.2} s (real-time pace at 10 Hz)");
    let stats = emu.stats();
    assert!(stats.valset >= 17 && stats.mon_ver_polls == 1, "{stats:?}");
}

#[test]
fn nak_is_reported_with_key_name() {
    let (emu, mut slave) = spawn_pty(EmulatorConfig::default(), Box::new(Drive { epochs: 0 })).unwrap();
    slave.set_timeout(Duration::from_millis(20)).unwrap();
    emu.inject(Fault::NakKey(keys::NAVHPG_DGNSSMODE));
    std::thread::sleep(Duration::from_millis(50));
    let mut rx = Receiver::new(slave);
    let err = rx.configure_rover(&RoverConfig::default()).unwrap_err();
    assert!(matches!(&err, DeviceError::Rejected { what } if what.contains("CFG-NAVHPG-DGNSSMODE")), "{err}");
}

#[test]
fn faults_garbage_corrupt_stall_disconnect() {
    let cfg = EmulatorConfig { pace: Pace::AsFastAsPossible, nmea: true, ..Default::default() };
    let (emu, mut slave) = spawn_pty(cfg, Box::new(Drive { epochs: 100_000 })).unwrap();
    slave.set_timeout(Duration::from_millis(20)).unwrap();
    let mut rx = Receiver::new(slave);
    rx.configure_rover(&RoverConfig { nmea: true, ..Default::default() }).unwrap();
    let a = collect_epochs(&mut rx, 20, Duration::from_secs(10));
    assert_eq!(a.len(), 20);
    emu.inject(Fault::Garbage(500));
    emu.inject(Fault::CorruptChecksum);
    let b = collect_epochs(&mut rx, 20, Duration::from_secs(10));
    assert_eq!(b.len(), 20);
    let st = rx.stream_stats().clone();
    assert!(st.skipped_bytes >= 500, "{st:?}");
    assert!(st.ubx_checksum_errors + st.nmea_checksum_errors >= 1, "{st:?}");
    assert!(st.nmea_frames > 0);
    // Stall: nothing arrives for a while, then data resumes.
    emu.inject(Fault::Stall(Duration::from_millis(400)));
    std::thread::sleep(Duration::from_millis(30));
    // drain what was in flight, then observe the gap
    let t0 = Instant::now();
    let mut gap = Duration::ZERO;
    let mut last = Instant::now();
    while t0.elapsed() < Duration::from_secs(3) {
        if let Ok(Some(_)) = rx.next_event() {
            gap = gap.max(last.elapsed());
            last = Instant::now();
        }
    }
    assert!(gap >= Duration::from_millis(250), "stall not visible: max gap {gap:?}");
    emu.inject(Fault::Disconnect);
    let t0 = Instant::now();
    let end = loop {
        match rx.next_event() {
            Err(e) => break e,
            Ok(_) => assert!(t0.elapsed() < Duration::from_secs(10), "disconnect not seen"),
        }
    };
    assert!(matches!(end, DeviceError::Io(_) | DeviceError::EndOfStream), "{end}");
}
