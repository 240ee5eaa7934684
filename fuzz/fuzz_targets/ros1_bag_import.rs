//! Any bytes as a ROS 1 bag to import (`sensorbox import-rosbag`): the bag reader, then every
//! message as each standard type the importer decodes (Imu, NavSatFix, Odometry, TFMessage),
//! whatever its connection claims: each returns a value or an error, never panics, and
//! allocates no more than the bytes allow (array counts are checked against what is left).
#![no_main]
use libfuzzer_sys::fuzz_target;
use sensorbox_rosbag1::ros1::msgs::{Imu, NavSatFix, Odometry, TfMessage};
use sensorbox_rosbag1::Bag;

fn decode_all(b: &[u8]) {
    let _ = Imu::decode(b);
    let _ = NavSatFix::decode(b);
    let _ = Odometry::decode(b);
    let _ = TfMessage::decode(b);
}

fuzz_target!(|data: &[u8]| {
    // The bytes as one message of each type, and as a bag.
    decode_all(data);
    let Ok(bag) = Bag::new(std::io::Cursor::new(data)) else { return };
    for m in bag.into_messages() {
        let Ok(m) = m else { return };
        decode_all(&m.data);
    }
});
