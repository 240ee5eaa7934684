#![no_main]
//! Arbitrary bytes through the splitter (split at an input-chosen point), the UBX/NMEA/RTCM3 decoders,
//! the JSON decoder, the epoch assembler and the VALGET walker: none may panic.
use libfuzzer_sys::fuzz_target;
use sensorbox_ublox::{cfg, decode, frame::FrameSplitter, sample::EpochAssembler, ubx};

fuzz_target!(|data: &[u8]| {
    let cut = data.first().map_or(0, |&b| b as usize).min(data.len());
    let mut s = FrameSplitter::new();
    let mut asm = EpochAssembler::new();
    s.push(&data[..cut]);
    let mut frames = Vec::new();
    while let Some(f) = s.next() {
        frames.push(f);
    }
    s.push(&data[cut..]);
    frames.extend(s.drain_end());
    for f in frames.into_iter().flatten() {
        if let Ok(m) = ubx::decode_ubx(&f) {
            asm.push(&m, 0);
        }
    }
    asm.flush();
    let _ = decode::decode_capture(data);
    let _ = cfg::parse_items(data, 0);
    let _ = ubx::parse_nav_svin(data);
});
