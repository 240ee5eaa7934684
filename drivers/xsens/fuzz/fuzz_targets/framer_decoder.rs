//! Arbitrary bytes through the framer (in input-chosen chunks), the message and MTData2
//! decoders and the JSON decoder: no panic, and memory stays bounded by the framer's cap.
#![no_main]

use libfuzzer_sys::fuzz_target;
use sensorbox_xsens::json::CaptureDecoder;
use sensorbox_xsens::{Framer, FramerEvent, Message, MtData2};

fuzz_target!(|data: &[u8]| {
    let Some((&chunk_seed, rest)) = data.split_first() else { return };
    let chunk = 1 + chunk_seed as usize % 100;
    let mut framer = Framer::new();
    let mut json = CaptureDecoder::new();
    for piece in rest.chunks(chunk) {
        framer.push(piece);
        while let Some(ev) = framer.next() {
            if let FramerEvent::Frame(f) = ev {
                if let Ok(m) = Message::from_frame(&f) {
                    let _ = m.to_bytes();
                }
            }
        }
        assert!(framer.buffered() <= 4096 + 7 + piece.len());
        let _ = json.push(piece);
    }
    framer.finish();
    let s = json.finish();
    assert_eq!(s.frames, framer.stats().frames);
    // The MTData2 item decoder on its own, on the raw input.
    let _ = MtData2::decode(rest);
});
