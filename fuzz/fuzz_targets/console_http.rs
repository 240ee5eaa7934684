//! Any bytes from a console client: the HTTP request head and body reader, and the control
//! request parser both transports share; an error, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;
use sensorbox::daemon::console::http;
use sensorbox::daemon::control;

fuzz_target!(|data: &[u8]| {
    let _ = http::parse_head(data);
    let mut buf = Vec::new();
    let mut src = data;
    while let Ok(Some((_req, body))) = http::read_request(&mut src, &mut buf) {
        let _ = control::parse_request(&body);
    }
    let _ = control::parse_request(data);
});
