//! The reader on a real bag: librealsense's own D435 test recording (two LZ4 chunks).

use sensorbox_rosbag1::ros1::msgs::{Image, KeyValue, Ros1Type};
use sensorbox_rosbag1::Bag;

#[test]
fn the_real_d435_bag_reads_whole_and_in_time_order() {
    let Some(path) = sensorbox_test_support::test_data("real/realsense/librealsense/single_depth_color_640x480.bag") else { return };
    let bag = Bag::open(&path).unwrap();
    assert_eq!((bag.connections().len(), bag.chunk_infos().len(), bag.message_count()), (70, 2, 135));
    let msgs: Vec<_> = bag.into_messages().collect::<Result<_, _>>().unwrap();
    assert_eq!(msgs.len(), 135);
    assert!(msgs.windows(2).all(|w| w[0].time <= w[1].time), "receive-time order");
    let images: Vec<_> = msgs.iter().filter(|m| m.connection.topic.ends_with("/image/data")).collect();
    assert!(images.iter().all(|m| m.connection.datatype == Image::DATATYPE && m.connection.md5sum == Image::MD5));
    let decoded: Vec<_> = images.iter().map(|m| Image::decode(&m.data).unwrap()).collect();
    let seqs: Vec<_> = decoded.iter().map(|i| (i.encoding, i.header.seq, i.data.len())).collect();
    assert_eq!(seqs, [("mono16", 169, 614_400), ("rgb8", 162, 921_600), ("mono16", 170, 614_400)]);
    let serial = msgs.iter().filter(|m| m.connection.topic == "/device_0/info").map(|m| KeyValue::decode(&m.data).unwrap()).find(|kv| kv.key == "Serial Number");
    assert_eq!(serial.map(|kv| kv.value), Some("728612070259"));
}

/// robot_localization's Husky recording: every IMU, fix and odometry message decodes whole,
/// and the first fix is the one `shared/data/real/SOURCES.md` gives (5a).
#[test]
fn the_husky_bag_decodes_its_imu_fixes_and_odometry() {
    use sensorbox_rosbag1::ros1::msgs::{Imu, NavSatFix, Odometry};
    let Some(path) = sensorbox_test_support::test_data("real/rosbag1/robot_localization/test1.bag") else { return };
    let bag = Bag::open(&path).unwrap();
    let (mut imu, mut fixes, mut odom) = (0, Vec::new(), 0);
    for m in bag.into_messages() {
        let m = m.unwrap();
        match m.connection.datatype.as_str() {
            Imu::DATATYPE => {
                assert_eq!(m.connection.md5sum, Imu::MD5);
                Imu::decode(&m.data).unwrap();
                imu += 1;
            }
            NavSatFix::DATATYPE => {
                let f = NavSatFix::decode(&m.data).unwrap();
                fixes.push((f.header.seq, f.header.stamp.to_sec(), f.header.frame_id.to_string(), f.status, f.latitude, f.longitude, f.altitude, f.position_covariance_type));
            }
            Odometry::DATATYPE => {
                let o = Odometry::decode(&m.data).unwrap();
                assert_eq!((o.header.frame_id, o.child_frame_id), ("odom", "base_link"));
                odom += 1;
            }
            t => panic!("unexpected type {t}"),
        }
    }
    assert_eq!((imu, fixes.len(), odom), (11865, 989, 3952));
    let f = &fixes[0];
    assert_eq!((f.0, f.2.as_str(), f.3, f.7), (101, "/gps", 1, 1));
    assert!((f.1 - 1432235498.039).abs() < 1e-3 && (f.4 - 42.375812).abs() < 1e-9 && (f.5 + 71.147394667).abs() < 1e-9 && (f.6 - 7.3).abs() < 1e-9, "{f:?}");
    let l = fixes.last().unwrap();
    assert!((l.4 - 42.375799833).abs() < 1e-9 && (l.5 + 71.147232167).abs() < 1e-9 && (l.6 + 14.8).abs() < 1e-9, "{l:?}");
}

/// PlotJuggler's MTi-G recording: the first IMU sample and fix as SOURCES.md gives them (5b),
/// and its `/tf` (the older `tf/tfMessage` name) decodes.
#[test]
fn the_mti_g_bag_decodes_its_imu_fix_and_tf() {
    use sensorbox_rosbag1::ros1::msgs::{Imu, NavSatFix, TfMessage};
    let Some(path) = sensorbox_test_support::test_data("real/rosbag1/plotjuggler/tilt_laser.bag") else { return };
    let msgs: Vec<_> = Bag::open(&path).unwrap().into_messages().collect::<Result<_, _>>().unwrap();
    let imu = msgs.iter().find(|m| m.connection.topic == "/imu_data").map(|m| Imu::decode(&m.data).unwrap()).unwrap();
    let q = imu.orientation;
    assert!((q.x - 0.001574).abs() < 1e-6 && (q.y + 0.009861).abs() < 1e-6 && (q.z + 0.592350).abs() < 1e-6 && (q.w - 0.805619).abs() < 1e-6, "{q:?}");
    assert!((imu.linear_acceleration.x - 0.0528).abs() < 1e-4 && (imu.linear_acceleration.z - 9.8107).abs() < 1e-4);
    assert_eq!(imu.orientation_covariance, [0.0; 9], "this driver writes unknown covariances");
    let fix = msgs.iter().find(|m| m.connection.topic == "/position_gps").map(|m| NavSatFix::decode(&m.data).unwrap()).unwrap();
    assert_eq!((fix.status, fix.position_covariance_type, fix.header.frame_id), (0, 0, "/base_imu"));
    assert!((fix.latitude - 47.3763275).abs() < 1e-6 && (fix.longitude - 8.5502882).abs() < 1e-6 && (fix.altitude - 499.54).abs() < 1e-2);
    let tf: Vec<_> = msgs.iter().filter(|m| m.connection.topic == "/tf").collect();
    assert_eq!(tf.len(), 711);
    assert!(tf.iter().all(|m| m.connection.datatype == TfMessage::TF_DATATYPE && m.connection.md5sum == TfMessage::MD5));
    let t = TfMessage::decode(&tf[0].data).unwrap();
    assert!(!t.transforms.is_empty() && t.transforms.iter().all(|x| !x.child_frame_id.is_empty()));
}
