//! `sensorbox import-rosbag`: recordings of standard messages made by other robots (ROS 1
//! `.bag`; ROS 2 MCAP, SQLite `.db3`, or a rosbag2 folder of them) into a session, so that the
//! reader stage (`fuse`, `sync`, `export`) runs on data nobody here made.
//!
//! What is imported, found by message type when no topic is given: `sensor_msgs/Imu` (device
//! `imu`, topic `/imu/data`), `sensor_msgs/NavSatFix` (`gnss`, `/gnss/fix`, status and
//! covariance type kept as recorded) and `nav_msgs/Odometry` (`odom`, `/odom`: relative
//! odometry, wheel or visual, fused as the T265 is). Stamps are the messages' `header.stamp`,
//! log times the recording's receive times. Anything else in it is listed as left out.
//!
//! Mounts: the box frame `sb` is the vehicle frame (`--base-frame`, else the odometry's child
//! frame, else `base_link`). A mount given with `--mount` wins; else `/tf_static` gives the
//! IMU's and the antenna's pose in it through any chain of transforms, else a `/tf` edge that
//! never moves; otherwise the IMU's rotation is estimated (`estimate_imu_mount`) and the
//! antenna's lever arm is taken as zero. The report says which, per device.
//!
//! The messages of the three types are held in memory between reading and writing (the mounts
//! need all of them first): about 200 bytes each, so a 400 Hz IMU costs about 300 MB an hour.
//! Images and camera calibration are not imported yet.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Serialize;
use sensorbox_rosbag1::ros1::msgs as ros1;
use sensorbox_rosbag1::Bag;

use super::manifest::{DeviceInfo, Manifest, StreamInfo};
use super::offline::{self, OfflineError, OfflineSource, Stop};
use super::recording::{Recording, RecordingError};
use super::ros2::decode as cdr;
use super::ros2::Qos;
use super::topics;
use super::writer::{StreamDef, WriterError, WriterOptions};
use crate::geodesy::EnuFrame;
use crate::geom::{Pose, Quat, Vec3};
use crate::sample::{DeviceTime, HostTime, Imu, NavSatFix, Odometry, Payload, Sample, StreamId, TimeDomain};

#[derive(Debug, thiserror::Error)]
pub enum RosImportError {
    #[error("{}: {source}", .path.display())]
    Bag {
        path: PathBuf,
        #[source]
        source: sensorbox_rosbag1::BagError,
    },
    #[error("{}: {source}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", .path.display())]
    Mcap {
        path: PathBuf,
        #[source]
        source: super::scan::ScanError,
    },
    #[error("{}: {what}: only ROS 2 CDR messages are read from an MCAP file", .path.display())]
    NotCdr { path: PathBuf, what: String },
    #[error("{}: damaged: {what}; `sensorbox recover` or `mcap recover` can save what is whole", .path.display())]
    Damaged { path: PathBuf, what: String },
    #[error("{}: reading the ROS 2 SQLite bag: {source}", .path.display())]
    Sqlite {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },
    #[error("{}: no topic {topic} of type {datatype} (the bag has: {have})", .path.display())]
    NoSuchTopic { path: PathBuf, topic: String, datatype: &'static str, have: String },
    #[error("{}: topic {topic} is {found}, not {expected}", .path.display())]
    WrongType { path: PathBuf, topic: String, found: String, expected: &'static str },
    #[error("nothing to import: no sensor_msgs/Imu, sensor_msgs/NavSatFix or nav_msgs/Odometry in {0}")]
    NothingToImport(String),
    #[error("no bags given")]
    NoBags,
    #[error("{}: a folder without .mcap files (a rosbag2 folder holds its recording as .mcap or .db3 files)", .path.display())]
    EmptyFolder { path: PathBuf },
    #[error("{}: writing the import report: {source}", .path.display())]
    Report {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error(transparent)]
    Writer(#[from] WriterError),
}

/// Which topic feeds which role; `None`: found by type (the one with most messages).
#[derive(Debug, Clone, Default)]
pub struct TopicChoice {
    pub imu: Option<String>,
    pub fix: Option<String>,
    pub odometry: Option<String>,
}

/// What the person importing can say that the recording does not.
#[derive(Debug, Clone, Default)]
pub struct ImportOptions {
    pub topics: TopicChoice,
    /// The vehicle frame that becomes `sb` (default: the odometry's child frame, else
    /// `base_link` when the transforms name it).
    pub base_frame: Option<String>,
    /// Mounts given by hand, by role (`imu`, `gnss`, `odom`): pose of the sensor in `sb`. They
    /// win over the recording's transforms and over the estimate.
    pub mounts: BTreeMap<String, Pose>,
}

/// `ROLE=X,Y,Z,ROLL,PITCH,YAW` (metres, degrees) as a mount option.
pub fn parse_mount(s: &str) -> Result<(String, Pose), String> {
    let (role, v) = s.split_once('=').ok_or_else(|| format!("{s:?}: expected ROLE=X,Y,Z,ROLL,PITCH,YAW"))?;
    if ![ROLE_IMU, ROLE_GNSS, ROLE_ODOM].contains(&role) {
        return Err(format!("{role:?}: the roles are imu, gnss and odom"));
    }
    let n: Vec<f64> = v.split(',').map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?} in {s:?}: {e}"))).collect::<Result<_, _>>()?;
    let [x, y, z, r, p, w] = n[..] else { return Err(format!("{s:?}: six numbers (x, y, z in m; roll, pitch, yaw in deg), got {}", n.len())) };
    if n.iter().any(|v| !v.is_finite()) {
        return Err(format!("{s:?}: not a finite number"));
    }
    Ok((role.to_string(), Pose::new(Vec3::new(x, y, z), Quat::from_euler(r.to_radians(), p.to_radians(), w.to_radians()))))
}

/// What the import did, for the person who ran it (printed, and `import.json` in the session).
#[derive(Debug, Clone, Serialize)]
pub struct ImportReport {
    pub session_dir: PathBuf,
    pub bags: Vec<String>,
    /// Role (`imu`, `gnss`, `odom`) -> the bag topic, its type and the messages written.
    pub imported: BTreeMap<String, ImportedTopic>,
    /// Topics of the bags not imported, with their type and count.
    pub left_out: Vec<String>,
    /// How each mount was found.
    pub mounts: BTreeMap<String, MountReport>,
    /// Per topic: messages that did not decode (left out), with the first error.
    pub undecodable: BTreeMap<String, Undecodable>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Undecodable {
    pub messages: u64,
    pub first: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct ImportedTopic {
    pub bag_topic: String,
    pub datatype: String,
    pub frame_id: String,
    pub messages: u64,
    /// Messages of that topic found by type among several candidates: the others.
    pub other_candidates: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct MountReport {
    /// `option` (`--mount`), `tf_static`, `tf` (a constant `/tf` edge), `estimated` (the IMU's
    /// rotation), or `assumed` (identity / zero lever arm).
    pub source: String,
    pub roll_deg: f64,
    pub pitch_deg: f64,
    pub yaw_deg: f64,
    pub translation_m: [f64; 3],
    pub detail: String,
}

/// One message kept between the passes.
#[derive(Debug, Clone)]
struct Kept {
    receive_ns: u64,
    stamp_ns: i64,
    seq: u32,
    frame_id: Arc<str>,
    payload: Payload,
}

const ROLE_IMU: &str = "imu";
const ROLE_GNSS: &str = "gnss";
const ROLE_ODOM: &str = "odom";

/// The message types the importer reads, by their ROS 2 names (a ROS 1 bag's `pkg/Type` is
/// read as `pkg/msg/Type`).
const IMU_TYPE: &str = "sensor_msgs/msg/Imu";
const FIX_TYPE: &str = "sensor_msgs/msg/NavSatFix";
const ODOM_TYPE: &str = "nav_msgs/msg/Odometry";
const TF_TYPES: [&str; 2] = ["tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"];

/// How a recording's messages are serialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    /// A ROS 1 bag (format 2.0).
    Ros1,
    /// ROS 2 CDR, from an MCAP file (rosbag2's default storage).
    Cdr,
}

/// A ROS 1 type name as ROS 2 spells it (`sensor_msgs/Imu` -> `sensor_msgs/msg/Imu`).
fn ros2_name(datatype: &str) -> String {
    match datatype.split_once('/') {
        Some((pkg, ty)) if !ty.contains('/') => format!("{pkg}/msg/{ty}"),
        _ => datatype.to_string(),
    }
}

/// One message of a type the importer reads, as stored.
struct RawMessage {
    topic: Arc<str>,
    receive_ns: u64,
    data: Vec<u8>,
}

/// A recording file: every topic with its type and count, and the messages of the types the
/// importer reads, in the file's receive-time order.
struct Recorded {
    encoding: Encoding,
    topics: BTreeMap<String, (String, u64)>,
    messages: Vec<RawMessage>,
}

fn wanted_type(t: &str) -> bool {
    t == IMU_TYPE || t == FIX_TYPE || t == ODOM_TYPE || TF_TYPES.contains(&t)
}

/// Reads `path`: a ROS 1 bag, an MCAP file of ROS 2 CDR messages (by their first bytes), or a
/// rosbag2 folder (its `.mcap` files, in name order, are one recording: a split bag).
fn read_recording(path: &Path) -> Result<Recorded, RosImportError> {
    if path.is_dir() {
        let mut files: Vec<PathBuf> = std::fs::read_dir(path)
            .map_err(|source| RosImportError::Io { path: path.into(), source })?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "mcap" || x == "db3"))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(RosImportError::EmptyFolder { path: path.into() });
        }
        let mut all = Recorded { encoding: Encoding::Cdr, topics: BTreeMap::new(), messages: Vec::new() };
        for f in &files {
            let r = read_file(f)?;
            for (t, (dt, n)) in r.topics {
                all.topics.entry(t).or_insert((dt, 0)).1 += n;
            }
            all.messages.extend(r.messages);
        }
        all.messages.sort_by_key(|m| m.receive_ns);
        return Ok(all);
    }
    read_file(path)
}

fn read_file(path: &Path) -> Result<Recorded, RosImportError> {
    let mut magic = [0u8; 8];
    let n = std::fs::File::open(path).and_then(|mut f| std::io::Read::read(&mut f, &mut magic)).map_err(|source| RosImportError::Io { path: path.into(), source })?;
    if magic[..n] == mcap::MAGIC[..n.min(mcap::MAGIC.len())] && n == mcap::MAGIC.len() {
        return read_mcap(path);
    }
    if magic.starts_with(b"SQLite f") {
        return read_db3(path);
    }
    let bag = Bag::open(path).map_err(|source| RosImportError::Bag { path: path.into(), source })?;
    let counts = bag.message_counts();
    let mut topics: BTreeMap<String, (String, u64)> = BTreeMap::new();
    for (id, c) in bag.connections() {
        let e = topics.entry(c.topic.clone()).or_insert((ros2_name(&c.datatype), 0));
        e.1 += counts.get(id).copied().unwrap_or(0);
    }
    let mut messages = Vec::new();
    let mut names: BTreeMap<String, Arc<str>> = BTreeMap::new();
    for m in bag.into_messages() {
        let m = m.map_err(|source| RosImportError::Bag { path: path.into(), source })?;
        if !wanted_type(&ros2_name(&m.connection.datatype)) {
            continue;
        }
        let topic = names.entry(m.connection.topic.clone()).or_insert_with(|| Arc::from(m.connection.topic.as_str())).clone();
        messages.push(RawMessage { topic, receive_ns: m.time.ns(), data: m.data.to_vec() });
    }
    Ok(Recorded { encoding: Encoding::Ros1, topics, messages })
}

/// An MCAP file's CDR messages, read by the project's tolerant scanner (a file cut short
/// gives what its complete chunks hold, and the loss is an error, not a silent gap).
fn read_mcap(path: &Path) -> Result<Recorded, RosImportError> {
    use super::scan::{self, ChannelInfo, ScanVisitor, Stop};
    struct Collect {
        topics: BTreeMap<String, (String, u64)>,
        names: BTreeMap<u16, Arc<str>>,
        messages: Vec<RawMessage>,
        foreign: Option<String>,
    }
    impl ScanVisitor for Collect {
        fn channel(&mut self, c: &ChannelInfo) -> Result<(), Stop> {
            self.topics.entry(c.topic.clone()).or_insert((c.schema_name.clone(), 0));
            if wanted_type(&c.schema_name) {
                if c.message_encoding != "cdr" {
                    self.foreign = Some(format!("{} ({}) is encoded {:?}, not ROS 2 CDR", c.topic, c.schema_name, c.message_encoding));
                    return Err(Stop);
                }
                self.names.insert(c.id, Arc::from(c.topic.as_str()));
            }
            Ok(())
        }
        fn message(&mut self, c: &ChannelInfo, h: &mcap::records::MessageHeader, data: &[u8]) -> Result<(), Stop> {
            if let Some(e) = self.topics.get_mut(&c.topic) {
                e.1 += 1;
            }
            if let Some(t) = self.names.get(&c.id) {
                self.messages.push(RawMessage { topic: t.clone(), receive_ns: h.log_time, data: data.to_vec() });
            }
            Ok(())
        }
    }
    let mut v = Collect { topics: BTreeMap::new(), names: BTreeMap::new(), messages: Vec::new(), foreign: None };
    let scanned = scan::scan_file(path, &mut v).map_err(|source| RosImportError::Mcap { path: path.into(), source })?;
    if let Some(what) = v.foreign {
        return Err(RosImportError::NotCdr { path: path.into(), what });
    }
    if let Some(l) = scanned.loss.as_ref().filter(|l| l.lost_anything()) {
        let what = format!("{} ({} bytes unread from offset {}, {} bad chunks, {} messages lost)", l.reason, l.unread_bytes, l.stopped_at, l.bad_chunks.len(), l.messages_lost);
        return Err(RosImportError::Damaged { path: path.into(), what });
    }
    // A file's chunks may overlap in time: receive-time order, as a bag is read.
    v.messages.sort_by_key(|m| m.receive_ns);
    Ok(Recorded { encoding: Encoding::Cdr, topics: v.topics, messages: v.messages })
}

/// A rosbag2 SQLite file (`.db3`, the storage of ROS 2 Foxy to Humble): its `topics` and
/// `messages` tables, read only, messages of the wanted types in timestamp order.
fn read_db3(path: &Path) -> Result<Recorded, RosImportError> {
    use rusqlite::{Connection, OpenFlags};
    let err = |source| RosImportError::Sqlite { path: path.into(), source };
    let db = Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX).map_err(err)?;
    let mut topics: BTreeMap<String, (String, u64)> = BTreeMap::new();
    let mut by_id: BTreeMap<i64, Arc<str>> = BTreeMap::new();
    {
        let mut q = db.prepare("SELECT t.id, t.name, t.type, t.serialization_format, (SELECT COUNT(*) FROM messages m WHERE m.topic_id = t.id) FROM topics t").map_err(err)?;
        let rows = q.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?, r.get::<_, String>(2)?, r.get::<_, String>(3)?, r.get::<_, i64>(4)?))).map_err(err)?;
        for row in rows {
            let (id, name, ty, format, n) = row.map_err(err)?;
            if wanted_type(&ty) {
                if format != "cdr" {
                    return Err(RosImportError::NotCdr { path: path.into(), what: format!("{name} ({ty}) is serialised {format:?}") });
                }
                by_id.insert(id, Arc::from(name.as_str()));
            }
            topics.insert(name, (ty, n.max(0) as u64));
        }
    }
    let mut messages = Vec::new();
    let mut q = db.prepare("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id").map_err(err)?;
    let mut rows = q.query([]).map_err(err)?;
    while let Some(r) = rows.next().map_err(err)? {
        let Some(topic) = by_id.get(&r.get::<_, i64>(0).map_err(err)?) else { continue };
        let receive_ns = r.get::<_, i64>(1).map_err(err)?.max(0) as u64;
        messages.push(RawMessage { topic: topic.clone(), receive_ns, data: r.get::<_, Vec<u8>>(2).map_err(err)? });
    }
    Ok(Recorded { encoding: Encoding::Cdr, topics, messages })
}

/// One decoded message: its header's sequence number (ROS 2 has none: the count), stamp,
/// frame and payload.
type Decoded = (u32, i64, String, Payload);

fn decode_message(enc: Encoding, role: &str, data: &[u8], count: u32) -> Result<Decoded, DecodeFailure> {
    let v = |v: ros1::Vector3| Vec3::new(v.x, v.y, v.z);
    Ok(match (enc, role) {
        (Encoding::Ros1, ROLE_IMU) => {
            let d = ros1::Imu::decode(data)?;
            let q = d.orientation;
            let imu = Imu {
                orientation: Some(Quat::new(q.w, q.x, q.y, q.z)),
                orientation_cov: d.orientation_covariance,
                angular_velocity: v(d.angular_velocity),
                angular_velocity_cov: d.angular_velocity_covariance,
                linear_acceleration: v(d.linear_acceleration),
                linear_acceleration_cov: d.linear_acceleration_covariance,
            };
            (d.header.seq, d.header.stamp.ns() as i64, d.header.frame_id.into(), Payload::Imu(imu))
        }
        (Encoding::Ros1, ROLE_GNSS) => {
            let d = ros1::NavSatFix::decode(data)?;
            let f = NavSatFix { status: d.status, service: d.service, latitude: d.latitude, longitude: d.longitude, altitude: d.altitude, position_covariance: d.position_covariance, position_covariance_type: d.position_covariance_type };
            (d.header.seq, d.header.stamp.ns() as i64, d.header.frame_id.into(), Payload::NavSatFix(f))
        }
        (Encoding::Ros1, _) => {
            let d = ros1::Odometry::decode(data)?;
            let (p, q) = (d.position, d.orientation);
            let o = Odometry {
                child_frame_id: Arc::from(strip_slash(d.child_frame_id)),
                position: Vec3::new(p.x, p.y, p.z),
                orientation: Quat::new(q.w, q.x, q.y, q.z),
                pose_cov: d.pose_covariance,
                linear_velocity: v(d.twist.linear),
                angular_velocity: v(d.twist.angular),
                twist_cov: d.twist_covariance,
            };
            (d.header.seq, d.header.stamp.ns() as i64, d.header.frame_id.into(), Payload::Odometry(o))
        }
        (Encoding::Cdr, ROLE_IMU) => {
            let d = cdr::imu(data)?;
            let imu = Imu {
                orientation: Some(d.orientation),
                orientation_cov: d.orientation_cov,
                angular_velocity: d.angular_velocity,
                angular_velocity_cov: d.angular_velocity_cov,
                linear_acceleration: d.linear_acceleration,
                linear_acceleration_cov: d.linear_acceleration_cov,
            };
            (count, d.stamp_ns, d.frame_id, Payload::Imu(imu))
        }
        (Encoding::Cdr, ROLE_GNSS) => {
            let d = cdr::nav_sat_fix(data)?;
            let f = NavSatFix { status: d.status, service: d.service, latitude: d.latitude, longitude: d.longitude, altitude: d.altitude, position_covariance: d.position_cov, position_covariance_type: d.position_cov_type };
            (count, d.stamp_ns, d.frame_id, Payload::NavSatFix(f))
        }
        (Encoding::Cdr, _) => {
            let d = cdr::odometry(data)?;
            let mut o = d.odometry;
            o.child_frame_id = Arc::from(strip_slash(&o.child_frame_id));
            (count, d.stamp_ns, d.frame_id, Payload::Odometry(o))
        }
    })
}

/// Why a message did not decode (the ROS 1 or the CDR decoder's error).
type DecodeFailure = Box<dyn std::error::Error + Send + Sync>;

/// A transform: (parent frame, child frame, pose of child in parent).
type FrameEdge = (String, String, Pose);

/// A `/tf_static` message's transforms.
fn decode_tf(enc: Encoding, data: &[u8]) -> Result<Vec<FrameEdge>, DecodeFailure> {
    Ok(match enc {
        Encoding::Ros1 => ros1::TfMessage::decode(data)?
            .transforms
            .into_iter()
            .map(|t| {
                let (tr, r) = (t.transform.translation, t.transform.rotation);
                (strip_slash(t.header.frame_id).into(), strip_slash(t.child_frame_id).into(), Pose::new(Vec3::new(tr.x, tr.y, tr.z), Quat::new(r.w, r.x, r.y, r.z).normalized()))
            })
            .collect(),
        Encoding::Cdr => cdr::tf_message(data)?.into_iter().map(|t| (strip_slash(&t.parent).into(), strip_slash(&t.child).into(), Pose::new(t.translation, t.rotation.normalized()))).collect(),
    })
}

/// `sensorbox import-rosbag`: `bags` (ROS 1 `.bag`, or ROS 2 MCAP) into a session under
/// `out_root`.
pub fn import_rosbags(bags: &[PathBuf], out_root: &Path, name: &str, opts: &ImportOptions) -> Result<ImportReport, RosImportError> {
    let choice = &opts.topics;
    if bags.is_empty() {
        return Err(RosImportError::NoBags);
    }
    let mut kept: BTreeMap<&'static str, Vec<Kept>> = BTreeMap::new();
    let mut imported = BTreeMap::new();
    let mut left_out = Vec::new();
    let mut statics: Vec<FrameEdge> = Vec::new();
    // `/tf` edges: (parent, child) -> (first pose, constant so far).
    let mut tf_edges: BTreeMap<(String, String), (Pose, bool)> = BTreeMap::new();
    let mut undecodable: BTreeMap<String, Undecodable> = BTreeMap::new();
    for path in bags {
        let rec = read_recording(path)?;
        let topics_in = &rec.topics;
        let pick = |datatype: &'static str, given: &Option<String>| -> Result<Option<(String, Vec<String>)>, RosImportError> {
            if let Some(t) = given {
                return match topics_in.get(t) {
                    Some((dt, _)) if dt == datatype => Ok(Some((t.clone(), Vec::new()))),
                    Some((dt, _)) => Err(RosImportError::WrongType { path: path.clone(), topic: t.clone(), found: dt.clone(), expected: datatype }),
                    // Several files: the topic may be in another one.
                    None if bags.len() > 1 => Ok(None),
                    None => Err(RosImportError::NoSuchTopic {
                        path: path.clone(),
                        topic: t.clone(),
                        datatype,
                        have: topics_in.iter().filter(|(_, (dt, _))| dt == datatype).map(|(t, _)| t.as_str()).collect::<Vec<_>>().join(", "),
                    }),
                };
            }
            let mut c: Vec<(&String, u64)> = topics_in.iter().filter(|(_, (dt, _))| dt == datatype).map(|(t, (_, n))| (t, *n)).collect();
            c.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(b.0)));
            Ok(c.first().map(|(t, _)| ((*t).clone(), c[1..].iter().map(|(t, _)| (*t).clone()).collect())))
        };
        let roles = [(ROLE_IMU, IMU_TYPE, pick(IMU_TYPE, &choice.imu)?), (ROLE_GNSS, FIX_TYPE, pick(FIX_TYPE, &choice.fix)?), (ROLE_ODOM, ODOM_TYPE, pick(ODOM_TYPE, &choice.odometry)?)];
        let mut wanted: BTreeMap<String, &'static str> = BTreeMap::new();
        for (role, datatype, found) in &roles {
            let Some((topic, others)) = found else { continue };
            if imported.contains_key(*role) {
                // The first file that has the role gives it; the same role in a later file is
                // listed, not merged (two IMUs are not one stream).
                left_out.push(format!("{}: {topic} ({datatype}): {role} already imported from an earlier file", path.display()));
                continue;
            }
            wanted.insert(topic.clone(), role);
            imported.insert(role.to_string(), ImportedTopic { bag_topic: topic.clone(), datatype: datatype.to_string(), frame_id: String::new(), messages: 0, other_candidates: others.clone() });
        }
        for (t, (dt, n)) in topics_in {
            if !wanted.contains_key(t) && !((t == topics::TF_STATIC || t == TF) && TF_TYPES.contains(&dt.as_str())) {
                left_out.push(format!("{}: {t} ({dt}, {n} messages)", path.display()));
            }
        }
        let mut counts: BTreeMap<&str, u32> = BTreeMap::new();
        // A message that does not decode is left out and counted, with the first error: one
        // damaged message does not cost the rest of a recording.
        let mut note_undecodable = |topic: &str, receive_ns: u64, e: DecodeFailure| {
            let u = undecodable.entry(topic.to_string()).or_insert_with(|| Undecodable { messages: 0, first: format!("at {:.3} s: {e}", receive_ns as f64 * 1e-9) });
            u.messages += 1;
        };
        for m in &rec.messages {
            if &*m.topic == topics::TF_STATIC || &*m.topic == TF {
                match decode_tf(rec.encoding, &m.data) {
                    Ok(t) if &*m.topic == TF => {
                        for (p, c, pose) in t {
                            let e = tf_edges.entry((p, c)).or_insert((pose, true));
                            e.1 &= same_pose(&e.0, &pose);
                        }
                    }
                    Ok(t) => statics.extend(t),
                    Err(e) => note_undecodable(&m.topic, m.receive_ns, e),
                }
                continue;
            }
            let Some(&role) = wanted.get(&*m.topic) else { continue };
            let count = counts.entry(role).or_default();
            *count += 1;
            let (seq, stamp_ns, frame_id, payload) = match decode_message(rec.encoding, role, &m.data, *count - 1) {
                Ok(d) => d,
                Err(e) => {
                    note_undecodable(&m.topic, m.receive_ns, e);
                    continue;
                }
            };
            let frame_id = strip_slash(&frame_id).to_string();
            let entry = imported.get_mut(role).expect("a wanted role is imported");
            if entry.frame_id.is_empty() {
                entry.frame_id = frame_id.clone();
            }
            entry.messages += 1;
            kept.entry(role).or_default().push(Kept { receive_ns: m.receive_ns, stamp_ns, seq, frame_id: Arc::from(frame_id), payload });
        }
    }
    if kept.is_empty() {
        return Err(RosImportError::NothingToImport(bags.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")));
    }

    // Mounts in `sb`, the vehicle frame.
    let odom_child = kept.get(ROLE_ODOM).and_then(|v| v.first()).map(|k| match &k.payload {
        Payload::Odometry(o) => o.child_frame_id.to_string(),
        _ => unreachable!("odometry payloads"),
    });
    // Constant `/tf` edges count as static ones (a driver that publishes its mounts on /tf);
    // moving ones (a tilting laser) are not mounts.
    let tf_constant: Vec<FrameEdge> = tf_edges.into_iter().filter(|(_, (_, constant))| *constant).map(|((p, c), (pose, _))| (p, c, pose)).collect();
    let names_frame = |f: &str| statics.iter().chain(&tf_constant).any(|(p, c, _)| p == f || c == f);
    let base = opts.base_frame.clone().or(odom_child.clone()).or_else(|| names_frame("base_link").then(|| "base_link".to_string()));
    // /tf_static after the constant /tf edges, so that it wins where both give an edge.
    let all_edges: Vec<FrameEdge> = tf_constant.iter().chain(&statics).cloned().collect();
    let mut mounts = BTreeMap::new();
    let mut extrinsics: BTreeMap<&str, Pose> = BTreeMap::new();
    for role in [ROLE_IMU, ROLE_GNSS, ROLE_ODOM] {
        let Some(v) = kept.get(role) else { continue };
        let frame = v[0].frame_id.to_string();
        let b = base.as_deref().unwrap_or("?");
        let given = opts.mounts.get(role).copied();
        let from_static = base.as_deref().and_then(|b| static_pose(&statics, b, &frame));
        // Constant /tf edges only where /tf_static alone gives no chain.
        let from_tf = if from_static.is_some() { None } else { base.as_deref().and_then(|b| static_pose(&all_edges, b, &frame)) };
        let is_base = role == ROLE_ODOM && base.as_deref() == odom_child.as_deref();
        let (pose, report) = match (given, from_static, from_tf) {
            (Some(p), _, _) => (p, mount_report("option", p, "given with --mount".into())),
            _ if is_base => (Pose::IDENTITY, mount_report("assumed", Pose::IDENTITY, "sb is the odometry's child frame".into())),
            (_, Some(p), _) => (p, mount_report("tf_static", p, format!("{b} -> {frame} from /tf_static"))),
            (_, _, Some(p)) => (p, mount_report("tf", p, format!("{b} -> {frame} from /tf (constant over the recording)"))),
            _ if role == ROLE_IMU => {
                let e = estimate_imu_mount(v, kept.get(ROLE_GNSS).map(Vec::as_slice).unwrap_or(&[]), kept.get(ROLE_ODOM).map(Vec::as_slice).unwrap_or(&[]));
                let p = Pose::new(Vec3::ZERO, e.rotation);
                (p, mount_report("estimated", p, e.detail))
            }
            _ => (Pose::IDENTITY, mount_report("assumed", Pose::IDENTITY, format!("no transform from {b} to {frame}: taken as the identity (an antenna's lever arm as zero)"))),
        };
        extrinsics.insert(role, pose);
        mounts.insert(role.to_string(), report);
    }

    // The manifest: one device per role, one stream each.
    let mut manifest = Manifest::default();
    let stream_topic = |role: &str| match role {
        ROLE_IMU => topics::IMU_DATA,
        ROLE_GNSS => topics::GNSS_FIX,
        _ => topics::ODOMETRY,
    };
    let mut start_ns = u64::MAX;
    for (role, v) in &kept {
        let t = &imported[*role];
        let span_s = (v.last().map_or(0, |k| k.stamp_ns) - v[0].stamp_ns) as f64 * 1e-9;
        let rate = if span_s > 0.0 { ((v.len() - 1) as f64 / span_s * 10.0).round() / 10.0 } else { 0.0 };
        let mut details = BTreeMap::new();
        details.insert("bag_topic".into(), t.bag_topic.clone());
        details.insert("mount".into(), mounts[*role].source.clone());
        let kind = format!("ros-{role}");
        manifest.devices.insert(
            role.to_string(),
            DeviceInfo { kind, model: format!("{} from a ROS recording", t.datatype), extrinsics: extrinsics[*role], details, ..Default::default() },
        );
        let ros_type = super::ros2::encode::ros_type(&v[0].payload);
        manifest.streams.insert(
            stream_topic(role).into(),
            StreamInfo { device: role.to_string(), ros_type: ros_type.into(), frame_id: t.frame_id.clone(), nominal_rate_hz: rate, time_domain: TimeDomain::Host, messages: 0 },
        );
        start_ns = start_ns.min(v.iter().map(|k| k.receive_ns).min().unwrap_or(u64::MAX));
    }
    let start = HostTime { mono_ns: start_ns, real_ns: start_ns };
    let notes = format!("imported from {}", bags.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "));
    let recording = Recording::create(out_root, name, &notes, "sensorbox import-rosbag", start, manifest)?;
    let session_dir = recording.dir.clone();
    let sources: Vec<OfflineSource<RosImportError>> = kept
        .into_iter()
        .map(|(role, mut v)| {
            // The recorder merges by receive time; a bag is already in that order.
            v.sort_by_key(|k| k.receive_ns);
            let topic = stream_topic(role);
            let stream = StreamId::new(topic);
            let def = StreamDef::new(topic, super::ros2::encode::ros_type(&v[0].payload), Qos::Reliable);
            let samples = v.into_iter().map(move |k| {
                let host = HostTime { mono_ns: k.receive_ns, real_ns: k.receive_ns };
                Ok(vec![Sample { stream: stream.clone(), seq: k.seq as u64, device_time: DeviceTime { domain: TimeDomain::Host, ns: k.stamp_ns }, host_time: host, stamp_ns: k.stamp_ns, frame_id: k.frame_id, payload: k.payload }])
            });
            OfflineSource { device: role.to_string(), options: WriterOptions::default(), streams: vec![def], frames: Vec::new(), batches: Box::new(samples) }
        })
        .collect();
    offline::record(recording, sources, Stop::LastSample, |_| {}).map_err(|e| match e {
        OfflineError::Source { source, .. } => source,
        OfflineError::Writer(e) => RosImportError::Writer(e),
        OfflineError::Recording(e) => RosImportError::Recording(e),
    })?;
    for (topic, u) in &undecodable {
        tracing::warn!(topic = %topic, messages = u.messages, first = %u.first, "messages that did not decode were left out (import.json `undecodable`)");
    }
    let report = ImportReport { session_dir: session_dir.clone(), bags: bags.iter().map(|p| p.display().to_string()).collect(), imported, left_out, mounts, undecodable };
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    std::fs::write(session_dir.join("import.json"), json).map_err(|source| RosImportError::Report { path: session_dir.join("import.json"), source })?;
    Ok(report)
}

/// The `/tf` topic (its constant edges give mounts too).
const TF: &str = "/tf";

/// Equal within 1 mm and about 0.1 degree: a transform that does not move.
fn same_pose(a: &Pose, b: &Pose) -> bool {
    (a.translation - b.translation).norm() < 1e-3 && a.rotation.dot(b.rotation).abs() > 1.0 - 1e-6
}

fn strip_slash(frame: &str) -> &str {
    frame.strip_prefix('/').unwrap_or(frame)
}

/// `child`'s pose in `parent` from the static transforms: through any chain of them (a robot's
/// tree is `base_link -> sensor_mount -> imu_link`), walked either way (an edge read backwards
/// is its inverse). The latest transform of an edge given twice wins.
fn static_pose(statics: &[FrameEdge], parent: &str, child: &str) -> Option<Pose> {
    // Breadth first from `parent`: each frame reached with its pose in `parent`.
    let mut reached: BTreeMap<&str, Pose> = BTreeMap::new();
    reached.insert(parent, Pose::IDENTITY);
    let mut frontier = vec![parent];
    while let Some(f) = frontier.pop() {
        if f == child {
            return reached.get(child).copied();
        }
        let at = reached[f];
        for (p, c, pose) in statics.iter().rev() {
            let (next, step) = if p == f {
                (c.as_str(), *pose)
            } else if c == f {
                (p.as_str(), pose.inverse())
            } else {
                continue;
            };
            if !reached.contains_key(next) {
                reached.insert(next, at.compose(&step));
                frontier.insert(0, next);
            }
        }
    }
    None
}

fn mount_report(source: &str, p: Pose, detail: String) -> MountReport {
    let (r, pi, y) = p.rotation.to_euler();
    MountReport { source: source.into(), roll_deg: r.to_degrees(), pitch_deg: pi.to_degrees(), yaw_deg: y.to_degrees(), translation_m: p.translation.to_array(), detail }
}

/// The IMU's rotation to the vehicle, estimated.
#[derive(Debug, Clone)]
struct MountEstimate {
    /// `q_sb-imu` (the rotation of the IMU's mount in `sb`).
    rotation: Quat,
    detail: String,
}

/// Below this rate and this departure from 1 g the IMU is taken as at rest.
const REST_GYRO: f64 = 0.02;
const REST_ACCEL: f64 = 0.1;
/// A straight drive: GNSS displacement over this window, at least this long, with the
/// odometry's turn rate below this.
const COURSE_WINDOW_NS: i64 = 4_000_000_000;
const COURSE_MIN_M: f64 = 3.0;
const STRAIGHT_RATE: f64 = 0.05;
/// Estimates of the forward axis must agree within this (circular standard deviation).
const MAX_YAW_SPREAD_DEG: f64 = 30.0;

/// The IMU's rotation to the vehicle when no transform gives it.
///
/// - Roll and pitch (the IMU's up axis): the mean specific force at rest (the first second or
///   more with rates and accelerations of a still IMU), else over the whole recording (a
///   ground vehicle's mean acceleration is gravity).
/// - Yaw (the IMU's forward axis): on straight drives (odometry turn rate low, at least 3 m
///   of GNSS displacement in 4 s) the vehicle moves along its own x, so the GNSS course,
///   taken into the IMU's frame by its orientation, is the vehicle's forward axis there; the
///   circular mean of those. Without such drives, or when they disagree, the IMU's own x is
///   taken as forward and the detail says so.
fn estimate_imu_mount(imu: &[Kept], fixes: &[Kept], odom: &[Kept]) -> MountEstimate {
    let imus: Vec<(i64, &Imu)> = imu.iter().filter_map(|k| if let Payload::Imu(i) = &k.payload { Some((k.stamp_ns, i)) } else { None }).collect();
    // Up in the IMU's frame.
    let g = crate::geodesy::normal_gravity(45.0);
    let still = |i: &Imu| i.angular_velocity.norm() < REST_GYRO && (i.linear_acceleration.norm() - g).abs() < REST_ACCEL;
    let rest: Vec<&Imu> = imus.iter().map(|x| x.1).take_while(|i| still(i)).collect();
    let rest_s = if rest.len() >= 2 { (imus[rest.len() - 1].0 - imus[0].0) as f64 * 1e-9 } else { 0.0 };
    let (sum, n, how) = if rest_s >= 1.0 {
        (rest.iter().fold(Vec3::ZERO, |a, i| a + i.linear_acceleration), rest.len(), format!("up from gravity over {rest_s:.1} s at rest"))
    } else {
        (imus.iter().fold(Vec3::ZERO, |a, i| a + i.1.linear_acceleration), imus.len(), "no rest at the start: up from the mean specific force over the whole recording".to_string())
    };
    let up = if n > 0 && sum.norm() > 0.0 { sum.scale(1.0 / n as f64).normalized() } else { Vec3::new(0.0, 0.0, 1.0) };
    let z = Vec3::new(0.0, 0.0, 1.0);
    let axis = up.cross(z);
    let tilt = if axis.norm() < 1e-12 { if up.z > 0.0 { Quat::IDENTITY } else { Quat::from_axis_angle(Vec3::new(1.0, 0.0, 0.0), std::f64::consts::PI) } } else { Quat::from_axis_angle(axis.normalized(), up.dot(z).clamp(-1.0, 1.0).acos()) };

    // Forward, from straight drives.
    let fixes: Vec<(i64, f64, f64, f64)> = fixes.iter().filter_map(|k| if let Payload::NavSatFix(f) = &k.payload { (f.status >= 0).then_some((k.stamp_ns, f.latitude, f.longitude, f.altitude)) } else { None }).collect();
    let turn_rate = |t: i64| -> Option<f64> {
        let i = odom.partition_point(|k| k.stamp_ns < t);
        let k = odom.get(i).or(odom.last())?;
        if let Payload::Odometry(o) = &k.payload { Some(o.angular_velocity.z.abs()) } else { None }
    };
    let orientation_at = |t: i64| -> Option<Quat> {
        let i = imus.partition_point(|x| x.0 < t).min(imus.len().saturating_sub(1));
        imus.get(i).and_then(|x| x.1.orientation).filter(|_| imus[i].1.orientation_cov[0] >= 0.0)
    };
    let mut yaws = Vec::new();
    if let Some(first) = fixes.first() {
        let enu = EnuFrame::new(first.1, first.2, first.3);
        let mut j = 0;
        for i in 0..fixes.len() {
            while j < fixes.len() && fixes[j].0 - fixes[i].0 < COURSE_WINDOW_NS {
                j += 1;
            }
            let Some(b) = fixes.get(j) else { break };
            let a = &fixes[i];
            let (pa, pb) = (enu.to_enu(a.1, a.2, a.3), enu.to_enu(b.1, b.2, b.3));
            let (de, dn) = (pb.x - pa.x, pb.y - pa.y);
            if de.hypot(dn) < COURSE_MIN_M {
                continue;
            }
            let mid = (a.0 + b.0) / 2;
            // Straight: every odometry sample in the window turns slowly (no odometry: not known).
            let straight = !odom.is_empty() && [a.0, mid, b.0].iter().all(|&t| turn_rate(t).is_some_and(|w| w < STRAIGHT_RATE));
            if !straight {
                continue;
            }
            let Some(q) = orientation_at(mid) else { continue };
            let c = dn.atan2(de);
            let f_imu = q.conj().rotate(Vec3::new(c.cos(), c.sin(), 0.0));
            let f1 = tilt.rotate(f_imu);
            yaws.push(f1.y.atan2(f1.x));
        }
    }
    let (s, c) = yaws.iter().fold((0.0, 0.0), |(s, c), y| (s + y.sin(), c + y.cos()));
    let r = if yaws.is_empty() { 0.0 } else { (s * s + c * c).sqrt() / yaws.len() as f64 };
    let spread_deg = if r > 0.0 { (-2.0 * r.ln()).sqrt().to_degrees() } else { f64::INFINITY };
    let (psi, yaw_how) = if yaws.len() >= 5 && spread_deg <= MAX_YAW_SPREAD_DEG {
        let psi = s.atan2(c);
        (psi, format!("forward from the GNSS course on {} straight drives (spread {spread_deg:.1} deg)", yaws.len()))
    } else if yaws.is_empty() {
        (0.0, "yaw not estimated (no straight drive with odometry, GNSS and the IMU's orientation): the IMU's x taken as forward".into())
    } else {
        (0.0, format!("yaw not estimated ({} straight drives, spread {spread_deg:.1} deg): the IMU's x taken as forward", yaws.len()))
    };
    // q_sb-imu: tilt the IMU's up onto z, then turn its forward onto x.
    let rotation = (Quat::from_axis_angle(z, -psi) * tilt).normalized();
    MountEstimate { rotation, detail: format!("{how}; {yaw_how}") }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kept(t_ns: i64, payload: Payload) -> Kept {
        Kept { receive_ns: t_ns as u64, stamp_ns: t_ns, seq: 0, frame_id: Arc::from("f"), payload }
    }

    /// A vehicle driving straight legs on several headings, its IMU mounted turned on its side
    /// and backwards: the estimate recovers the mount (tilt from gravity, yaw from the course).
    #[test]
    fn the_imu_mount_is_recovered_from_gravity_and_the_gnss_course_on_straight_drives() {
        let mount = (Quat::from_euler(0.0, 0.0, 200f64.to_radians()) * Quat::from_euler(90f64.to_radians(), 0.0, 0.0)).normalized();
        let origin = EnuFrame::new(42.0, -71.0, 10.0);
        let (mut imu, mut fixes, mut odom) = (Vec::new(), Vec::new(), Vec::new());
        let mut p = Vec3::ZERO;
        let g = crate::geodesy::normal_gravity(45.0);
        for (leg, heading) in [30.0f64, 120.0, -60.0, 170.0].iter().enumerate() {
            let q_w_sb = Quat::from_euler(0.0, 0.0, heading.to_radians());
            let q_w_imu = q_w_sb * mount;
            for k in 0..400 {
                let t = (leg as i64 * 400 + k) * 25_000_000; // 40 Hz, 10 s a leg
                p += q_w_sb.rotate(Vec3::new(0.025, 0.0, 0.0)); // 1 m/s
                // At constant speed the specific force is gravity, up in the IMU's frame.
                let f_imu = q_w_imu.conj().rotate(Vec3::new(0.0, 0.0, g));
                imu.push(kept(t, Payload::Imu(Imu { orientation: Some(q_w_imu), orientation_cov: [0.001, 0.0, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0, 0.001], angular_velocity: Vec3::new(0.05, 0.0, 0.0), angular_velocity_cov: [0.0; 9], linear_acceleration: f_imu, linear_acceleration_cov: [0.0; 9] })));
                if k % 4 == 0 {
                    let o = Odometry { child_frame_id: Arc::from("base_link"), position: Vec3::ZERO, orientation: Quat::IDENTITY, pose_cov: [0.0; 36], linear_velocity: Vec3::new(1.0, 0.0, 0.0), angular_velocity: Vec3::ZERO, twist_cov: [0.0; 36] };
                    odom.push(kept(t, Payload::Odometry(o)));
                }
                if k % 10 == 0 {
                    let (lat, lon, h) = origin.to_geodetic(p);
                    fixes.push(kept(t, Payload::NavSatFix(NavSatFix { status: 1, service: 1, latitude: lat, longitude: lon, altitude: h, position_covariance: [0.8, 0.0, 0.0, 0.0, 0.8, 0.0, 0.0, 0.0, 3.0], position_covariance_type: 1 })));
                }
            }
        }
        let e = estimate_imu_mount(&imu, &fixes, &odom);
        let err = (e.rotation.conj() * mount).to_rotation_vector().norm().to_degrees();
        assert!(err < 0.5, "mount off by {err:.2} deg: {}", e.detail);
        assert!(e.detail.contains("no rest at the start") && e.detail.contains("straight drives"), "{}", e.detail);
        // Without odometry the drives are not known to be straight: the yaw is not guessed.
        let e = estimate_imu_mount(&imu, &fixes, &[]);
        assert!(e.detail.contains("yaw not estimated"), "{}", e.detail);
        let up = e.rotation.rotate(mount.conj().rotate(Vec3::new(0.0, 0.0, 1.0)));
        assert!((up.z - 1.0).abs() < 1e-6, "tilt still recovered: {up:?}");
    }

    /// A recorded fix goes to the file field for field: status, service and covariance type
    /// as the other system wrote them.
    #[test]
    fn a_navsatfix_is_written_as_recorded() {
        let f = NavSatFix { status: 1, service: 1, latitude: 42.375812, longitude: -71.147394667, altitude: 7.3, position_covariance: [0.81, 0.0, 0.0, 0.0, 0.81, 0.0, 0.0, 0.0, 3.24], position_covariance_type: 1 };
        let b = super::super::ros2::encode::encode_payload(Vec::new(), 1_432_235_498_039_089_918, "gps", &Payload::NavSatFix(f.clone()));
        let d = super::super::ros2::decode::nav_sat_fix(&b).unwrap();
        assert_eq!((d.stamp_ns, d.frame_id.as_str(), d.status, d.service, d.position_cov_type), (1_432_235_498_039_089_918, "gps", 1, 1, 1));
        assert_eq!((d.latitude, d.longitude, d.altitude, d.position_cov), (f.latitude, f.longitude, f.altitude, f.position_covariance));
    }

    #[test]
    fn static_transforms_give_a_mount_through_a_chain_either_way_and_none_when_unlinked() {
        let p = Pose::new(Vec3::new(0.1, 0.0, 0.3), Quat::from_euler(0.0, 0.0, 1.0));
        let q = Pose::new(Vec3::new(0.0, 0.2, 0.0), Quat::from_euler(0.3, 0.0, 0.0));
        let e = |a: &str, b: &str, p: Pose| (a.to_string(), b.to_string(), p);
        let statics = vec![e("base_link", "imu_link", p), e("base_link", "mast", q), e("gps", "mast", p)];
        assert_eq!(static_pose(&statics, "base_link", "imu_link"), Some(p));
        assert_eq!(static_pose(&statics, "base_link", "base_link"), Some(Pose::IDENTITY));
        assert_eq!(static_pose(&statics, "base_link", "camera"), None);
        // base_link -> mast, then gps -> mast read backwards.
        let g = static_pose(&statics, "base_link", "gps").unwrap();
        let want = q.compose(&p.inverse());
        assert!((g.translation - want.translation).norm() < 1e-12 && (g.rotation.dot(want.rotation).abs() - 1.0).abs() < 1e-12, "{g:?}");
    }
}
