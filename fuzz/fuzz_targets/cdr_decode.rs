//! Any bytes as a CDR message of each type the reader stage decodes: an error, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;
use sensorbox::session::ros2::decode;

fuzz_target!(|data: &[u8]| {
    let _ = decode::header_of(data);
    let _ = decode::image(data);
    let _ = decode::imu(data);
    let _ = decode::odometry(data);
    let _ = decode::nav_sat_fix(data);
    let _ = decode::uint8_multi_array(data);
});
