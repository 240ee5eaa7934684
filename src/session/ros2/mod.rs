//! ROS 2 compatibility of the recording: `ros2msg` schema texts, QoS metadata and CDR.
//!
//! What rosbag2 writes, and so what `ros2 bag`, Foxglove, `rosbags` and `mcap-ros2-support`
//! expect, is summarised in `docs/session-format.md` (source: the reference notes on rosbag2's
//! `mcap_storage.cpp` and `local_message_definition_source.cpp`).

pub mod cdr;
pub mod decode;
pub mod encode;
mod msg_files;

use std::collections::BTreeSet;

/// The `.msg` text of a type given as `pkg/Type` or `pkg/msg/Type`.
pub fn msg_text(type_name: &str) -> Option<&'static str> {
    let short = short_name(type_name);
    msg_files::MSG_FILES.iter().find(|(n, _)| *n == short).map(|(_, t)| *t)
}

/// `sensor_msgs/msg/Image` -> `sensor_msgs/Image`.
pub fn short_name(type_name: &str) -> String {
    type_name.replacen("/msg/", "/", 1)
}

/// `sensor_msgs/Image` -> `sensor_msgs/msg/Image` (the MCAP schema name rosbag2 writes).
pub fn schema_name(type_name: &str) -> String {
    let short = short_name(type_name);
    match short.split_once('/') {
        Some((pkg, t)) => format!("{pkg}/msg/{t}"),
        None => short,
    }
}

const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
    "uint64", "string", "wstring",
];

/// The message types a `.msg` text refers to, as `pkg/Type`, in sorted order (rosbag2 keeps
/// them in a `std::set`).
fn dependencies(text: &str, package: &str) -> BTreeSet<String> {
    let mut deps = BTreeSet::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("").trim();
        let Some(ty) = line.split_whitespace().next() else { continue };
        if line.split_whitespace().count() < 2 {
            continue;
        }
        // Strip array and bound suffixes: `float64[9]`, `string<=8`, `Foo[<=3]`.
        let base = ty.split(['[', '<']).next().unwrap_or(ty);
        if PRIMITIVES.contains(&base) {
            continue;
        }
        let full = if base.contains('/') { short_name(base) } else { format!("{package}/{base}") };
        deps.insert(full);
    }
    deps
}

/// Full `ros2msg` schema text, as rosbag2 builds it: the root text, then every dependency once,
/// depth first in sorted order, each after `\n` + 80 `=` + `\nMSG: pkg/Type\n`.
pub fn schema_text(type_name: &str) -> Result<String, UnknownType> {
    fn append(ty: &str, seen: &mut BTreeSet<String>, out: &mut String) -> Result<(), UnknownType> {
        let text = msg_text(ty).ok_or_else(|| UnknownType(ty.to_string()))?;
        out.push_str(text);
        let package = ty.split('/').next().unwrap_or("");
        for dep in dependencies(text, package) {
            if !seen.insert(dep.clone()) {
                continue;
            }
            out.push('\n');
            out.push_str(&"=".repeat(80));
            out.push_str("\nMSG: ");
            out.push_str(&dep);
            out.push('\n');
            append(&dep, seen, out)?;
        }
        Ok(())
    }
    let mut out = String::new();
    append(&short_name(type_name), &mut BTreeSet::new(), &mut out)?;
    Ok(out)
}

#[derive(Debug, thiserror::Error)]
#[error("no ROS 2 message definition for `{0}` is built in")]
pub struct UnknownType(pub String);

/// Quality of service offered by a recorded topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Qos {
    /// Cameras: best effort, keep last 5 (what realsense-ros offers for images).
    SensorData,
    /// IMU, poses, GNSS, raw bytes: reliable, keep last 100.
    Reliable,
    /// `/tf_static`: reliable, transient local, keep last 1.
    Latched,
}

/// `offered_qos_profiles` in the integer (rosbag2 v8) YAML form, which Humble requires and
/// later distributions accept.
pub fn qos_yaml(qos: Qos) -> String {
    let (depth, reliability, durability) = match qos {
        Qos::SensorData => (5, 2, 2),
        Qos::Reliable => (100, 1, 2),
        Qos::Latched => (1, 1, 1),
    };
    let inf = "\n    sec: 9223372036\n    nsec: 854775807";
    format!(
        "- history: 1\n  depth: {depth}\n  reliability: {reliability}\n  durability: {durability}\n  deadline:{inf}\n  lifespan:{inf}\n  liveliness: 1\n  liveliness_lease_duration:{inf}\n  avoid_ros_namespace_conventions: false"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn imu_schema_has_rosbag2_dependency_order() {
        let t = schema_text("sensor_msgs/msg/Imu").unwrap();
        let order: Vec<&str> = t.lines().filter_map(|l| l.strip_prefix("MSG: ")).collect();
        assert_eq!(
            order,
            ["geometry_msgs/Quaternion", "geometry_msgs/Vector3", "std_msgs/Header", "builtin_interfaces/Time"]
        );
        assert!(t.starts_with(msg_text("sensor_msgs/Imu").unwrap()));
        assert!(t.contains(&format!("\n{}\nMSG: std_msgs/Header\n", "=".repeat(80))));
    }

    #[test]
    fn nested_dependencies_appear_once() {
        let t = schema_text("tf2_msgs/TFMessage").unwrap();
        let order: Vec<&str> = t.lines().filter_map(|l| l.strip_prefix("MSG: ")).collect();
        assert_eq!(order.iter().filter(|d| **d == "builtin_interfaces/Time").count(), 1);
        assert_eq!(order[0], "geometry_msgs/TransformStamped");
    }

    #[test]
    fn unknown_type_is_an_error() {
        assert!(schema_text("foo_msgs/Bar").is_err());
    }
}
