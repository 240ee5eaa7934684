//! `import-bag` without the SDK, on librealsense's own recording of a real D435 (serial
//! 728612070259, firmware 05.09.14.00: 2 depth frames, 1 colour frame; shared data), checked
//! against the `rosbags` package's reading of the same file (tests/python/dump_realsense_bag.py):
//! every frame in the session pixel for pixel, with its number, timestamp and metadata, and the
//! camera's serial, firmware, intrinsics, extrinsics and depth scale. Then the command on bad
//! files: each refused with the file and what is wrong.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sensorbox::devices::realsense::import_bags;
use sensorbox::session::manifest::Manifest;
use sensorbox::session::ros2::decode as cdr;
use sensorbox::session::scan;
use serde_json::Value;

mod common;
use common::{camera_info, Collect};

const BAG: &str = "real/realsense/librealsense/single_depth_color_640x480.bag";

fn python_with_rosbags() -> Option<PathBuf> {
    common::python_with("rosbags.rosbag1")
}

/// rosbags' reading of `bag`: bag.json and the image files, in a temporary folder.
fn dump(python: &Path, bag: &Path) -> (tempfile::TempDir, Value) {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(python).arg("tests/python/dump_realsense_bag.py").arg(bag).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "rosbags: {}", String::from_utf8_lossy(&out.stderr));
    let v = serde_json::from_slice(&std::fs::read(dir.path().join("bag.json")).unwrap()).unwrap();
    (dir, v)
}

fn f32_of(v: &Value) -> f64 {
    v.as_f64().unwrap() as f32 as f64
}

#[test]
fn the_real_d435_bag_arrives_whole_pixel_for_pixel() {
    let Some(bag) = sensorbox_test_support::test_data(BAG) else { return };
    let Some(python) = python_with_rosbags() else { return };
    let (dumped, truth) = dump(&python, &bag);
    let out = tempfile::tempdir().unwrap();
    let outcome = import_bags(std::slice::from_ref(&bag), out.path(), "real", None).unwrap();
    let cam = "single_depth_color_640x480";
    let m = Manifest::load(&outcome.session_dir).unwrap();
    assert!(m.session.finished);
    let dev = &m.devices[cam];
    let info = &truth["info"];
    assert_eq!((dev.kind.as_str(), dev.model.as_str()), ("d435", info["Name"].as_str().unwrap()));
    assert_eq!((dev.serial.as_str(), dev.firmware.as_str()), ("728612070259", "05.09.14.00"));
    assert_eq!((info["Serial Number"].as_str(), info["Firmware Version"].as_str()), (Some("728612070259"), Some("05.09.14.00")));
    assert_eq!(dev.details["usb_type"], "3.2");
    assert_eq!(dev.details["product_id"], "0B07");
    assert!(!dev.details.contains_key("librealsense"), "no librealsense runtime was involved");
    assert_eq!(dev.details["playback"], bag.display().to_string());
    assert_eq!(dev.depth_scale, Some(f32_of(&truth["options"]["/device_0/sensor_0/option/Depth Units/value"])));
    assert_eq!(dev.drops_source, 0);
    // Extrinsics: depth is the reference (identity), so depth → colour is the colour tf.
    let tf = &truth["tf"]["/device_0/sensor_1/Color_0/tf/0"]["translation"];
    let got: Vec<f64> = dev.details["depth_to_color_translation"].trim_matches(['[', ']']).split(',').map(|x| x.trim().parse::<f32>().unwrap() as f64).collect();
    assert_eq!(got, tf.as_array().unwrap().iter().map(f32_of).collect::<Vec<_>>());
    assert_eq!(truth["tf"]["/device_0/sensor_0/Depth_0/tf/0"]["translation"], serde_json::json!([0.0, 0.0, 0.0]));

    let mut c = Collect::default();
    for f in scan::session_files(&outcome.session_dir).unwrap() {
        scan::scan_file(&f, &mut c).unwrap();
    }
    let metadata: Vec<BTreeMap<String, String>> = c.0[&format!("/{cam}/metadata")]
        .iter()
        .map(|(_, _, d)| cdr::diagnostic_status(d).unwrap().values.into_iter().collect())
        .collect();
    let mut images_checked = 0;
    for (stream, topic, bag_topic) in [("depth", "depth/image_rect_raw", "Depth_0"), ("color", "color/image_raw", "Color_0")] {
        let want: Vec<&Value> = truth["images"].as_array().unwrap().iter().filter(|i| i["topic"].as_str().unwrap().contains(bag_topic)).collect();
        let got = &c.0[&format!("/{cam}/{topic}")];
        assert_eq!(got.len(), want.len(), "{stream}: every frame of the bag");
        assert_eq!(want.len(), if stream == "depth" { 2 } else { 1 });
        let ci = &truth["camera_info"][format!("/device_0/sensor_{}/{bag_topic}/info/camera_info", if stream == "depth" { 0 } else { 1 })];
        for ((seq, log_time, data), w) in got.iter().zip(&want) {
            assert_eq!(*seq as u64, w["seq"].as_u64().unwrap(), "{stream}: frame number");
            let img = cdr::image(data).unwrap();
            assert_eq!((img.width, img.height, img.step), (w["width"].as_u64().unwrap() as u32, w["height"].as_u64().unwrap() as u32, w["step"].as_u64().unwrap() as u32));
            let pixels = std::fs::read(dumped.path().join(w["file"].as_str().unwrap())).unwrap();
            assert!(img.data == pixels.as_slice(), "{stream} #{seq}: pixels differ from rosbags' reading");
            // The frame's metadata message: the bag's values by librealsense's names.
            let md: BTreeMap<&str, &str> = truth["metadata"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|k| k["topic"].as_str().unwrap().contains(bag_topic) && k["time_ns"] == w["time_ns"])
                .map(|k| (k["key"].as_str().unwrap(), k["value"].as_str().unwrap()))
                .collect();
            let v = metadata.iter().find(|v| v["stream"] == stream && v["frame_number"] == seq.to_string()).unwrap_or_else(|| panic!("{stream} #{seq}: no metadata"));
            for (ours, theirs) in [
                ("frame_timestamp_us", "Frame Timestamp"),
                ("sensor_timestamp_us", "Sensor Timestamp"),
                ("time_of_arrival_ms", "Time Of Arrival"),
                ("backend_timestamp_ms", "Backend Timestamp"),
                ("exposure_us", "Actual Exposure"),
                ("gain", "Gain Level"),
                ("actual_fps", "Actual Fps"),
                ("frame_counter", "Frame Counter"),
            ] {
                assert_eq!(v.get(ours).map(String::as_str), Some(md[theirs]), "{stream} #{seq}: {ours}");
            }
            if stream == "depth" {
                assert_eq!(v["laser_power"], md["Frame Laser Power"]);
            }
            assert_eq!((v["timestamp_domain"].as_str(), md["timestamp_domain"]), ("hardware-clock", "Hardware Clock"));
            let ts: f64 = v["timestamp_ms"].parse().unwrap();
            let want_ts = (w["sec"].as_f64().unwrap() + 1e-9 * w["nanosec"].as_f64().unwrap()) * 1000.0;
            assert!((ts - want_ts).abs() < 1e-6, "{stream} #{seq}: timestamp {ts} vs {want_ts}");
            // Host receive time: the recorded time of arrival.
            assert_eq!(*log_time, md["Time Of Arrival"].parse::<u64>().unwrap() * 1_000_000);
            images_checked += 1;
        }
        let infos = &c.0[&format!("/{cam}/{stream}/camera_info")];
        assert_eq!(infos.len(), want.len());
        let (w, h, model, d, k) = camera_info(&infos[0].2);
        let kk: Vec<f64> = ci["K"].as_array().unwrap().iter().map(f32_of).collect();
        assert_eq!((w, h, model.as_str(), d), (640, 480, "plumb_bob", vec![0.0; 5]));
        assert_eq!(k.to_vec(), kk, "{stream}: K");
        assert_eq!(dev.intrinsics[stream].fx, kk[0]);
        assert_eq!((dev.intrinsics[stream].ppx, dev.intrinsics[stream].ppy), (kk[2], kk[5]));
    }
    assert_eq!(images_checked, 3);
    assert_eq!(outcome.samples[cam], 9, "image, camera_info and metadata per frame");
}

#[test]
fn the_import_bag_command_needs_no_sdk_and_refuses_bad_files() {
    let Some(bag) = sensorbox_test_support::test_data(BAG) else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let run = |file: &Path| common::bin().arg("import-bag").arg(file).arg("--out").arg(&out).output().unwrap();
    let ok = run(&bag);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(String::from_utf8_lossy(&ok.stdout).contains("single_depth_color_640x480: 9 samples"), "{}", String::from_utf8_lossy(&ok.stdout));

    let refused = |name: &str, bytes: Option<&[u8]>, why: &str| {
        let path = dir.path().join(name);
        if let Some(b) = bytes {
            std::fs::write(&path, b).unwrap();
        }
        let r = run(&path);
        let stderr = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success(), "{name} was imported");
        assert!(stderr.contains(&path.display().to_string()) && stderr.contains(why), "{name}: {stderr}");
    };
    let real = std::fs::read(&bag).unwrap();
    refused("missing.bag", None, "no such file");
    refused("garbage.bag", Some(b"#ROSBAG V2.0\nnot really"), "the file is truncated");
    refused("text.bag", Some(b"hello, this is not a bag at all"), "not a ROS 1 bag");
    refused("half.bag", Some(&real[..real.len() / 2]), "the file is truncated");
    // Damage inside the second chunk's compressed data: the chunk fails to decompress or its
    // records do not parse (the index is intact).
    let mut flipped = real.clone();
    for b in &mut flipped[800_000..800_064] {
        *b ^= 0x5a;
    }
    refused("flipped.bag", Some(&flipped), "chunk at byte 756751");
}

/// A ROS 1 bag that librealsense did not write is refused before any chunk is read; one with
/// librealsense's header but no frame is refused as such. Both written by `rosbags` (bz2
/// chunks, so that compression is read on a file of another writer too).
#[test]
fn a_ros_bag_of_other_data_is_not_a_camera() {
    let Some(python) = python_with_rosbags() else { return };
    let dir = tempfile::tempdir().unwrap();
    let script = r#"
import sys
from pathlib import Path
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore
ts = get_typestore(Stores.ROS1_NOETIC)
String = ts.types['std_msgs/msg/String']
UInt32 = ts.types['std_msgs/msg/UInt32']
KeyValue = ts.types['diagnostic_msgs/msg/KeyValue']
def bag(name):
    w = Writer(Path(sys.argv[1]) / name)
    w.set_compression(Writer.CompressionFormat.BZ2)
    return w
with bag('chatter.bag') as w:
    c = w.add_connection('/chatter', String.__msgtype__, typestore=ts)
    for i in range(3):
        w.write(c, 1000 + i, ts.serialize_ros1(String(data=f'hello {i}'), String.__msgtype__))
with bag('empty_camera.bag') as w:
    v = w.add_connection('/file_version', UInt32.__msgtype__, typestore=ts)
    w.write(v, 1, ts.serialize_ros1(UInt32(data=4), UInt32.__msgtype__))
    i = w.add_connection('/device_0/info', KeyValue.__msgtype__, typestore=ts)
    w.write(i, 1, ts.serialize_ros1(KeyValue(key='Serial Number', value='728612070259'), KeyValue.__msgtype__))
"#;
    let st = std::process::Command::new(&python).args(["-c", script]).arg(dir.path()).output().unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let out = tempfile::tempdir().unwrap();
    let e = import_bags(&[dir.path().join("chatter.bag")], out.path(), "x", None).unwrap_err().to_string();
    assert!(e.contains("chatter.bag") && e.contains("not a librealsense recording") && e.contains("/chatter"), "{e}");
    let e = import_bags(&[dir.path().join("empty_camera.bag")], out.path(), "x", None).unwrap_err().to_string();
    assert!(e.contains("empty_camera.bag") && e.contains("no frames"), "{e}");
}
