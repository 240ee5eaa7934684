//! `sensorbox import-rosbag` on real ROS 1 recordings made by others (shared/data/real/rosbag1,
//! SOURCES.md 5a and 5b), then `sensorbox fuse` on what it made: a Husky outdoors with IMU,
//! SBAS GPS and wheel odometry, imported with no options; an MTi-G with GPS and no odometry,
//! fused from IMU and GNSS alone. Bad bags and wrong options give errors that name them.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{bin, run_ok, session_path};
use serde_json::Value;

fn import_to(bag: &Path, out: &Path, extra: &[&str]) -> PathBuf {
    session_path(&run_ok(bin().arg("import-rosbag").arg(bag).arg("--out").arg(out).args(extra)))
}

fn fuse(session: &Path) -> Value {
    run_ok(bin().arg("fuse").arg(session));
    serde_json::from_str(&std::fs::read_to_string(session.join("fusion/report.json")).unwrap()).unwrap()
}

fn agreement<'a>(r: &'a Value, source: &str) -> &'a Value {
    &r["sources"][source]["fix_agreement"]
}

/// The goal on the Husky recording (16.5): imported with no options, the fused path
/// within a median 2 m of the GPS fixes, none beyond 15 m, over at least 90 % of the fixes.
#[test]
fn the_husky_recording_imports_with_no_options_and_fuses_within_two_metres_of_its_fixes() {
    let Some(bag) = sensorbox_test_support::test_data("real/rosbag1/robot_localization/test1.bag") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let session = import_to(&bag, tmp.path(), &[]);
    let import: Value = serde_json::from_str(&std::fs::read_to_string(session.join("import.json")).unwrap()).unwrap();
    let topic = |role: &str| (import["imported"][role]["bag_topic"].as_str().unwrap().to_string(), import["imported"][role]["messages"].as_u64().unwrap());
    assert_eq!(topic("imu"), ("/imu/data".into(), 11865));
    assert_eq!(topic("gnss"), ("/fix".into(), 989));
    assert_eq!(topic("odom"), ("/husky_velocity_controller/odom".into(), 3952));
    // No /tf_static in the bag: the IMU's rotation estimated (it is mounted on its side: its y
    // axis points up, SOURCES.md), the odometry's child frame is `sb`.
    assert_eq!(import["mounts"]["imu"]["source"], "estimated");
    assert!((import["mounts"]["imu"]["roll_deg"].as_f64().unwrap().abs() - 90.0).abs() < 3.0, "{}", import["mounts"]["imu"]);
    assert_eq!(import["mounts"]["odom"]["source"], "assumed");

    let r = fuse(&session);
    assert!(r["params_source"].as_str().unwrap().contains("unknown IMU") && r["params_source"].as_str().unwrap().contains("reported covariances"), "{}", r["params_source"]);
    for s in ["eif", "smoothed"] {
        let a = agreement(&r, s);
        let (covered, fixes) = (a["covered"].as_f64().unwrap(), a["fixes"].as_f64().unwrap());
        assert_eq!(fixes, 989.0);
        assert!(covered / fixes >= 0.9, "{s}: {a}");
        assert!(a["median_m"].as_f64().unwrap() <= 2.0, "{s}: {a}");
        assert!(a["max_m"].as_f64().unwrap() <= 15.0, "{s}: {a}");
    }
    // The wheel odometry was fused (not gated away), and it is what the filter adds: alone it
    // drifts tens of metres from the fixes.
    let odo = &r["eif"]["t265_displacement"];
    let (applied, gated) = (odo["applied"].as_f64().unwrap(), odo["gated"].as_f64().unwrap());
    assert!(applied > 0.8 * (applied + gated), "{odo}");
    assert!(r["used"]["t265"].as_bool().unwrap());
    assert!(agreement(&r, "odometry")["median_m"].as_f64().unwrap() > 5.0 * agreement(&r, "eif")["median_m"].as_f64().unwrap());
    assert!(session.join("fusion/odometry.tum").is_file() && !session.join("fusion/t265.tum").exists());
}

/// The same recording as ROS 2 bags, converted by an independent tool (`rosbags-convert`) to
/// both rosbag2 storages (MCAP and SQLite `.db3`), imported from their rosbag2 folders: the same
/// streams and the same fused path as the ROS 1 original.
#[test]
fn the_husky_recording_as_ros2_mcap_and_db3_imports_and_fuses_as_the_ros1_bag_does() {
    let Some(bag) = sensorbox_test_support::test_data("real/rosbag1/robot_localization/test1.bag") else { return };
    let Some(python) = common::python_with("rosbags.convert") else { return };
    let convert = python.with_file_name("rosbags-convert");
    let tmp = tempfile::tempdir().unwrap();
    let ros1 = fuse(&import_to(&bag, &tmp.path().join("ros1"), &[]));
    for storage in ["mcap", "sqlite3"] {
        let dst = tmp.path().join(format!("husky-{storage}"));
        let st = Command::new(&convert).arg("--src").arg(&bag).arg("--dst").arg(&dst).args(["--dst-storage", storage]).status().unwrap();
        assert!(st.success(), "rosbags-convert to {storage}");
        let session = import_to(&dst, &tmp.path().join(storage), &[]);
        if storage == "mcap" {
            // Cut short, the MCAP file is refused, saying what was lost, not imported in part.
            let file = std::fs::read_dir(&dst).unwrap().map(|e| e.unwrap().path()).find(|p| p.extension().is_some_and(|x| x == "mcap")).unwrap();
            let bytes = std::fs::read(&file).unwrap();
            let cut = tmp.path().join("cut.mcap");
            std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
            let e = import_fails(&[cut.as_os_str(), "--out".as_ref(), tmp.path().join("cut-out").as_os_str()]);
            assert!(e.contains("cut.mcap") && e.contains("damaged") && e.contains("unread"), "{e}");
        }
        let import: Value = serde_json::from_str(&std::fs::read_to_string(session.join("import.json")).unwrap()).unwrap();
        let n = |role: &str| import["imported"][role]["messages"].as_u64().unwrap();
        assert_eq!((n("imu"), n("gnss"), n("odom")), (11865, 989, 3952), "{storage}");
        let r = fuse(&session);
        for s in ["eif", "smoothed"] {
            let (a, b) = (agreement(&r, s), agreement(&ros1, s));
            for k in ["median_m", "max_m", "median_3d_m"] {
                assert!((a[k].as_f64().unwrap() - b[k].as_f64().unwrap()).abs() < 1e-6, "{storage} {s} {k}: {a} vs ROS 1 {b}");
            }
        }
    }
}

/// An MTi-G through an old ROS driver: covariances all zero ("unknown"), a standalone fix, no
/// odometry: every fix fused with the assumed accuracy, the orientation left out (its accuracy
/// unknown), the rates driving the prediction.
#[test]
fn the_mti_g_recording_fuses_from_imu_and_gnss_alone() {
    let Some(bag) = sensorbox_test_support::test_data("real/rosbag1/plotjuggler/tilt_laser.bag") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let session = import_to(&bag, tmp.path(), &[]);
    let r = fuse(&session);
    assert_eq!(r["streams"]["gnss_fix"]["assumed"]["covariance unknown: fix_sigma_unknown_h/_v"], 356);
    assert_eq!(r["streams"]["imu"]["assumed"]["orientation covariance unknown: orientation not fused"], 356);
    assert_eq!(r["eif"]["gnss_position"]["applied"], 356);
    assert_eq!(r["used"]["t265"], false);
    assert!(r["sources"].get("odometry").is_none() && r["sources"]["t265"]["available"] == false);
    for s in ["eif", "smoothed"] {
        let a = agreement(&r, s);
        assert_eq!(a["covered"], 356, "{s}: {a}");
        assert!(a["median_m"].as_f64().unwrap() <= 2.0 && a["max_m"].as_f64().unwrap() <= 5.0, "{s}: {a}");
    }
}

fn import_fails(args: &[&std::ffi::OsStr]) -> String {
    let out = bin().arg("import-rosbag").args(args).output().unwrap();
    assert!(!out.status.success());
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn damaged_bags_missing_topics_and_bags_without_these_messages_are_named_errors() {
    let Some(bag) = sensorbox_test_support::test_data("real/rosbag1/robot_localization/test1.bag") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    // Cut short: the bag's index is at its end, so the reader says where it stopped.
    let cut = tmp.path().join("cut.bag");
    std::fs::write(&cut, &std::fs::read(&bag).unwrap()[..200_000]).unwrap();
    let e = import_fails(&[cut.as_os_str(), "--out".as_ref(), out.as_os_str()]);
    assert!(e.contains("cut.bag"), "{e}");
    let garbage = tmp.path().join("garbage.bag");
    std::fs::write(&garbage, b"#ROSBAG V2.0\n\x01\x02\x03 not a bag at all").unwrap();
    let e = import_fails(&[garbage.as_os_str(), "--out".as_ref(), out.as_os_str()]);
    assert!(e.contains("garbage.bag"), "{e}");
    // A topic that is not there: the error lists what the bag has of that type.
    let e = import_fails(&[bag.as_os_str(), "--out".as_ref(), out.as_os_str(), "--imu".as_ref(), "/imu/raw".as_ref()]);
    assert!(e.contains("/imu/raw") && e.contains("/imu/data"), "{e}");
    // A topic of another type.
    let e = import_fails(&[bag.as_os_str(), "--out".as_ref(), out.as_os_str(), "--imu".as_ref(), "/fix".as_ref()]);
    assert!(e.contains("/fix") && e.contains("sensor_msgs/msg/NavSatFix") && e.contains("not sensor_msgs/msg/Imu"), "{e}");
    // A folder with no recording in it.
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = import_fails(&[empty.as_os_str(), "--out".as_ref(), out.as_os_str()]);
    assert!(e.contains("empty") && e.contains("without .mcap files"), "{e}");
    // A real bag with none of the three types (librealsense's D435 recording).
    if let Some(d435) = sensorbox_test_support::test_data("real/realsense/librealsense/single_depth_color_640x480.bag") {
        let e = import_fails(&[d435.as_os_str(), "--out".as_ref(), out.as_os_str()]);
        assert!(e.contains("nothing to import") && e.contains("single_depth_color_640x480.bag"), "{e}");
    }
    // Nothing was left half-made.
    assert!(!out.exists() || std::fs::read_dir(&out).unwrap().next().is_none());
}

/// A bag written by an independent writer (Python `rosbags`) with the IMU's mount on
/// `/tf_static` through a chain and the antenna's on a constant `/tf` edge: the mounts come from
/// them, not from the estimate, and a `--mount` wins over both; a damaged message is left out
/// and counted, the rest imported.
#[test]
fn mounts_come_from_the_recordings_transforms_or_from_options() {
    let Some(python) = common::python_with("rosbags") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("tf.bag");
    let st = Command::new(&python).arg("tests/python/write_tf_bag.py").arg(&bag).status().unwrap();
    assert!(st.success(), "the rosbags writer failed");
    let session = import_to(&bag, tmp.path(), &[]);
    let import: Value = serde_json::from_str(&std::fs::read_to_string(session.join("import.json")).unwrap()).unwrap();
    let m = &import["mounts"];
    assert_eq!(m["imu"]["source"], "tf_static", "{m}");
    assert!((m["imu"]["yaw_deg"].as_f64().unwrap() - 90.0).abs() < 1e-6 && m["imu"]["translation_m"][0].as_f64().unwrap() == 0.2, "{m}");
    assert_eq!(m["imu"]["translation_m"][2].as_f64().unwrap(), 0.1, "through base_link -> mast -> imu_link: {m}");
    assert_eq!(m["gnss"]["source"], "tf", "a constant /tf edge: {m}");
    assert_eq!(m["gnss"]["translation_m"][2].as_f64().unwrap(), 0.8);
    // A mount by hand wins over the recording's.
    let session = import_to(&bag, &tmp.path().join("given"), &["--mount", "gnss=0,0,1.5,0,0,0"]);
    let given: Value = serde_json::from_str(&std::fs::read_to_string(session.join("import.json")).unwrap()).unwrap();
    assert_eq!(given["mounts"]["gnss"]["source"], "option");
    assert_eq!(given["mounts"]["gnss"]["translation_m"][2].as_f64().unwrap(), 1.5);
    let out = bin().arg("import-rosbag").arg(&bag).arg("--out").arg(tmp.path()).args(["--mount", "gnss=0,0,1.5"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("six numbers"), "{}", String::from_utf8_lossy(&out.stderr));
    let manifest = std::fs::read_to_string(session.join("session.toml")).unwrap();
    assert!(manifest.contains("kind = \"ros-odom\"") && manifest.contains("kind = \"ros-imu\""), "{manifest}");
    // /tf_static is read for the mounts, not listed as left out.
    assert!(import["left_out"].as_array().unwrap().is_empty(), "{}", import["left_out"]);
    // The one damaged IMU message is left out and counted; the 200 others are imported.
    assert_eq!(import["undecodable"]["/imu"]["messages"], 1, "{}", import["undecodable"]);
    assert!(import["undecodable"]["/imu"]["first"].as_str().unwrap().contains("header.seq") && import["undecodable"]["/imu"]["first"].as_str().unwrap().contains("3"), "{}", import["undecodable"]);
    assert_eq!(import["imported"]["imu"]["messages"], 200);
}
