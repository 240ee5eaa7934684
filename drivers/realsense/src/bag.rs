//! librealsense `.bag` recordings read without the SDK, sans-io: the bag's messages in
//! (topic, type, receive time, serialised bytes, from any ROS 1 bag reader), the crate's
//! frames and camera description out, filled as the SDK's playback fills them (`sdk/convert.rs`,
//! `sdk/camera.rs`), so both paths give the same values.
//!
//! The layout is librealsense's `ros_file_format.h` (file versions 2 to 4; librealsense
//! 2.1x-2.5x write 3 or 4):
//!
//! | topic | type | what |
//! |---|---|---|
//! | `/file_version` | std_msgs/UInt32 | the layout version |
//! | `/device_0/info` | diagnostic_msgs/KeyValue | camera info: `Name`, `Serial Number`, `Firmware Version`, `Product Line`, ... one message each |
//! | `/device_0/sensor_N/info` | KeyValue | the sensor's `Name` |
//! | `/device_0/sensor_N/option/<name>/value` | std_msgs/Float32 | option values (`Depth Units`, ...; `_` for spaces in newer files); file version 2: `.../property` KeyValues |
//! | `/device_0/sensor_N/<Stream>_<i>/info` | realsense_msgs/StreamInfo | fps, encoding |
//! | `.../<Stream>_<i>/info/camera_info` | sensor_msgs/CameraInfo | intrinsics (`K`, `D`, distortion model by its librealsense name) |
//! | `.../<Stream>_<i>/tf/<g>` | geometry_msgs/Transform | extrinsics from the reference stream of group `g` to this stream |
//! | `.../<Stream>_<i>/image/data` | sensor_msgs/Image | a frame: `header.seq` its number, `header.stamp` its timestamp |
//! | `.../<Stream>_<i>/image/metadata` | KeyValue | the frame's metadata, at the frame's receive time: `timestamp_domain`, `system_time`, and `rs2_frame_metadata` names (`Time Of Arrival`, ...) |
//! | `.../Pose_<i>/pose/transform\|twist\|accel/data` | Transform, Twist, Accel | a T265 pose sample, its three parts at one receive time |
//! | `.../Pose_<i>/pose/metadata` | KeyValue | `Frame number`, `frame_timestamp` (ms), `Tracker Confidence`, `Mapper Confidence`, ... |
//!
//! The static part (info, options, stream infos, extrinsics) precedes the first frame; frame
//! messages are grouped by receive time, as librealsense's reader looks a frame's metadata up
//! by the frame's topic and time. Streams the box does not record (IMU, other formats) are
//! counted, never silently dropped.

use std::collections::BTreeMap;

use sensorbox_rosbag1::ros1::msgs::{self, Ros1Type};
use sensorbox_rosbag1::ros1::DecodeError;
use sensorbox_rosbag1::Time;

use crate::description::{CameraDescription, StreamDescription};
use crate::drops::FrameGapCounter;
use crate::frame::{Confidence, Extrinsics, Frame, FrameBuf, FrameMetadata, Intrinsics, PixelFormat, PoseSample, StreamKind, VideoFrame};
use crate::time::{ClockDomain, RuntimeVersion};

/// One message of the bag, as the container reader gives it.
#[derive(Debug, Clone, Copy)]
pub struct BagMessage<'a> {
    pub topic: &'a str,
    /// ROS 1 type name (`sensor_msgs/Image`).
    pub datatype: &'a str,
    pub md5sum: &'a str,
    /// Receive time: librealsense writes the time since the recording started.
    pub time: Time,
    pub data: &'a [u8],
}

/// Why messages are not a librealsense recording the box can import.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("not a librealsense recording: {0}")]
    NotLibrealsense(String),
    #[error("librealsense file version {0}: this reader knows versions 2 to 4 (version 1 is the T265 prototype layout)")]
    Version(u32),
    #[error("{topic}: a {found} message (md5 {md5}) where librealsense writes {want}")]
    Type { topic: String, found: String, md5: String, want: &'static str },
    #[error("{topic} at bag time {time}: {source}")]
    Decode {
        topic: String,
        time: Time,
        #[source]
        source: DecodeError,
    },
    #[error("{topic} at bag time {time}: {reason}")]
    Invalid { topic: String, time: Time, reason: String },
}

/// A stream as the topics name it: sensor index, librealsense stream type name, index.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
struct StreamId {
    sensor: u32,
    kind: String,
    index: u32,
}

impl StreamId {
    fn topic_prefix(&self) -> String {
        format!("/device_0/sensor_{}/{}_{}", self.sensor, self.kind, self.index)
    }

    /// The crate's stream kind, as `sdk::convert::stream_kind` maps librealsense's; `None` for
    /// streams the box does not record (gyro, accel, ...).
    fn stream_kind(&self) -> Option<StreamKind> {
        let index = self.index.min(255) as u8;
        Some(match self.kind.as_str() {
            "Color" => StreamKind::Color,
            "Depth" => StreamKind::Depth,
            "Infrared" => StreamKind::Infrared(index.max(1)),
            "Fisheye" => StreamKind::Fisheye(index.max(1)),
            "Pose" => StreamKind::Pose,
            _ => return None,
        })
    }
}

/// What a topic is.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Topic {
    FileVersion,
    DeviceInfo,
    SensorInfo(u32),
    OptionValue(u32, String),
    Property(u32),
    StreamInfo(StreamId),
    CameraInfo(StreamId),
    Extrinsics(StreamId, u32),
    Frame(StreamId, Part),
    /// Known to carry nothing the box imports (option descriptions, notifications, IMU
    /// intrinsics, recommended filters, other devices' topics).
    Other,
}

/// A part of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Part {
    Image,
    Metadata,
    PoseTransform,
    PoseTwist,
    PoseAccel,
    /// `imu/data` (a D435i's gyro or accel): not recorded by the box.
    Imu,
}

fn index_of(s: &str, prefix: &str) -> Option<u32> {
    s.strip_prefix(prefix)?.parse().ok()
}

fn parse_topic(topic: &str) -> Topic {
    let parts: Vec<&str> = topic.split('/').collect();
    match parts.as_slice() {
        ["", "file_version"] => Topic::FileVersion,
        ["", "device_0", "info"] => Topic::DeviceInfo,
        ["", "device_0", sensor, rest @ ..] => {
            let Some(s) = index_of(sensor, "sensor_") else { return Topic::Other };
            match rest {
                ["info"] => Topic::SensorInfo(s),
                ["property"] => Topic::Property(s),
                ["option", name, "value"] => Topic::OptionValue(s, name.replace('_', " ")),
                [stream, rest @ ..] => {
                    let Some((kind, index)) = stream.rsplit_once('_') else { return Topic::Other };
                    let Ok(index) = index.parse() else { return Topic::Other };
                    let id = StreamId { sensor: s, kind: kind.to_string(), index };
                    match rest {
                        ["info"] => Topic::StreamInfo(id),
                        ["info", "camera_info"] => Topic::CameraInfo(id),
                        ["tf", g] => g.parse().map_or(Topic::Other, |g| Topic::Extrinsics(id, g)),
                        ["image", "data"] => Topic::Frame(id, Part::Image),
                        ["image" | "pose" | "imu", "metadata"] => Topic::Frame(id, Part::Metadata),
                        ["pose", "transform", "data"] => Topic::Frame(id, Part::PoseTransform),
                        ["pose", "twist", "data"] => Topic::Frame(id, Part::PoseTwist),
                        ["pose", "accel", "data"] => Topic::Frame(id, Part::PoseAccel),
                        ["imu", "data"] => Topic::Frame(id, Part::Imu),
                        _ => Topic::Other,
                    }
                }
                _ => Topic::Other,
            }
        }
        _ => Topic::Other,
    }
}

/// What the bag says about one stream.
#[derive(Debug, Clone, Default)]
struct StreamMeta {
    fps: Option<u32>,
    encoding: Option<String>,
    intrinsics: Option<Intrinsics>,
    /// (group, reference stream of the group → this stream).
    extrinsics: Option<(u32, Extrinsics)>,
}

#[derive(Debug, Clone, Default)]
struct SensorMeta {
    options: BTreeMap<String, f32>,
}

/// An image message decoded, its pixels copied once (out of the bag's chunk, into the frame).
#[derive(Debug)]
struct Pixels {
    seq: u32,
    stamp: Time,
    width: u32,
    height: u32,
    step: u32,
    format: PixelFormat,
    data: FrameBuf,
}

/// The messages of one frame, gathered until the receive time moves on.
#[derive(Debug, Default)]
struct OpenFrame {
    topic: String,
    image: Option<Pixels>,
    /// An image of a stream or format the box does not record (`why`: the format).
    unrecorded: Option<String>,
    transform: Option<msgs::Transform>,
    twist: Option<msgs::Twist>,
    accel: Option<msgs::Twist>,
    metadata: Vec<(String, String)>,
    imu: bool,
}

/// Decodes a librealsense recording from its messages in receive-time order.
#[derive(Debug, Default)]
pub struct BagDecoder {
    version: Option<u32>,
    device_info: BTreeMap<String, String>,
    sensors: BTreeMap<u32, SensorMeta>,
    streams: BTreeMap<StreamId, StreamMeta>,
    /// A frame message was seen: the static part is over.
    streaming: bool,
    open_time: Option<Time>,
    open: Vec<(StreamId, OpenFrame)>,
    gaps: BTreeMap<StreamKind, FrameGapCounter>,
    /// Frames of streams (or formats) the box does not record, per librealsense stream name.
    not_recorded: BTreeMap<String, u64>,
    /// Metadata messages with no frame at their time.
    orphan_metadata: u64,
}

fn check_type<T: Ros1Type>(m: &BagMessage<'_>) -> Result<(), BagError> {
    // Newer writers spell types `pkg/msg/Type`; the MD5 decides the layout either way.
    if m.md5sum != T::MD5 || m.datatype.replace("/msg/", "/") != T::DATATYPE {
        return Err(BagError::Type { topic: m.topic.into(), found: m.datatype.into(), md5: m.md5sum.into(), want: T::DATATYPE });
    }
    Ok(())
}

fn decode<'a, T: Ros1Type, V>(m: &BagMessage<'a>, f: impl FnOnce(&'a [u8]) -> Result<V, DecodeError>) -> Result<V, BagError> {
    check_type::<T>(m)?;
    f(m.data).map_err(|source| BagError::Decode { topic: m.topic.into(), time: m.time, source })
}

/// `std::stoll` as librealsense parses a metadata value: leading blanks, a sign, the digits
/// up to the first other character; `None` without digits or on overflow.
fn stoll(s: &str) -> Option<i64> {
    let t = s.trim_start();
    let (neg, digits) = match t.as_bytes().first() {
        Some(b'-') => (true, &t[1..]),
        Some(b'+') => (false, &t[1..]),
        _ => (false, t),
    };
    let n = digits.bytes().take_while(u8::is_ascii_digit).count();
    if n == 0 {
        return None;
    }
    let v: i128 = digits[..n].parse().ok()?;
    i64::try_from(if neg { -v } else { v }).ok()
}

/// `std::strtod` on a whole number string (librealsense writes `frame_timestamp` with `%f`).
fn strtod(s: &str) -> Option<f64> {
    s.trim().parse().ok().filter(|v: &f64| v.is_finite())
}

fn domain(v: &str) -> Option<ClockDomain> {
    match v {
        "Hardware Clock" => Some(ClockDomain::HardwareClock),
        "System Time" => Some(ClockDomain::SystemTime),
        "Global Time" => Some(ClockDomain::GlobalTime),
        _ => None,
    }
}

/// The metadata the box keeps (`sdk::convert::metadata`'s fields), by librealsense's names.
fn metadata(kv: &[(String, String)]) -> (FrameMetadata, ClockDomain) {
    let mut m = FrameMetadata::default();
    // librealsense's default when a frame does not say.
    let mut d = ClockDomain::HardwareClock;
    for (k, v) in kv {
        if k == "timestamp_domain" {
            d = domain(v).unwrap_or(d);
            continue;
        }
        let slot = match k.as_str() {
            "Frame Timestamp" => &mut m.frame_timestamp_us,
            "Sensor Timestamp" => &mut m.sensor_timestamp_us,
            "Time Of Arrival" => &mut m.time_of_arrival_ms,
            "Backend Timestamp" => &mut m.backend_timestamp_ms,
            "Actual Exposure" => &mut m.exposure_us,
            "Gain Level" => &mut m.gain,
            "Frame Laser Power" => &mut m.laser_power,
            "Frame Emitter Mode" => &mut m.emitter_mode,
            "Actual Fps" => &mut m.actual_fps,
            "Frame Counter" => &mut m.frame_counter,
            _ => continue,
        };
        if let Some(v) = stoll(v) {
            *slot = Some(v);
        }
    }
    (m, d)
}

/// A librealsense distortion name (`rs2_distortion_to_string`) as the crate's model name.
fn distortion(name: &str) -> &'static str {
    match name {
        "Brown Conrady" => "brown-conrady",
        "Modified Brown Conrady" => "modified-brown-conrady",
        "Inverse Brown Conrady" => "inverse-brown-conrady",
        "Ftheta" => "ftheta",
        "Kannala Brandt4" => "kannala-brandt4",
        // librealsense's reader falls back to no distortion for a name it does not know.
        _ => "none",
    }
}

/// librealsense's `quat2rot`: the column-major rotation of a quaternion, used as it is (not
/// normalised) as the SDK does.
fn quat2rot(q: msgs::Quaternion) -> [f32; 9] {
    let (x, y, z, w) = (q.x as f32, q.y as f32, q.z as f32, q.w as f32);
    [
        1.0 - 2.0 * y * y - 2.0 * z * z,
        2.0 * x * y + 2.0 * z * w,
        2.0 * x * z - 2.0 * y * w,
        2.0 * x * y - 2.0 * z * w,
        1.0 - 2.0 * x * x - 2.0 * z * z,
        2.0 * y * z + 2.0 * x * w,
        2.0 * x * z + 2.0 * y * w,
        2.0 * y * z - 2.0 * x * w,
        1.0 - 2.0 * x * x - 2.0 * y * y,
    ]
}

/// `b ∘ a⁻¹`: given `a` (ref → A) and `b` (ref → B), the transform A → B.
fn relative(a: &Extrinsics, b: &Extrinsics) -> Extrinsics {
    let inv = a.inverse();
    let (ra, rb) = (inv.rotation_rows(), b.rotation_rows());
    let mut rotation = [0f32; 9];
    for i in 0..3 {
        for j in 0..3 {
            rotation[j * 3 + i] = (0..3).map(|k| rb[i][k] * ra[k][j]).sum::<f64>() as f32;
        }
    }
    let translation = std::array::from_fn(|i| ((0..3).map(|k| rb[i][k] * inv.translation[k] as f64).sum::<f64>() + b.translation[i] as f64) as f32);
    Extrinsics { rotation, translation }
}

fn is_identity(e: &Extrinsics) -> bool {
    e.translation == [0.0; 3] && e.rotation == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
}

fn pixel_format(encoding: &str) -> Option<PixelFormat> {
    // librealsense writes Z16 as `mono16`, RGB8 as `rgb8`, Y8 as `8UC1`.
    match encoding {
        "mono16" => Some(PixelFormat::Z16),
        "rgb8" => Some(PixelFormat::Rgb8),
        "8UC1" => Some(PixelFormat::Y8),
        _ => None,
    }
}

impl BagDecoder {
    pub fn new() -> BagDecoder {
        BagDecoder::default()
    }

    /// Takes the next message (in receive-time order); returns the frames completed by it (those
    /// of an earlier receive time).
    pub fn push(&mut self, m: &BagMessage<'_>) -> Result<Vec<Frame>, BagError> {
        let topic = parse_topic(m.topic);
        let invalid = |reason: String| BagError::Invalid { topic: m.topic.into(), time: m.time, reason };
        let Topic::Frame(id, part) = topic else {
            self.take_static(topic, m)?;
            return Ok(Vec::new());
        };
        if !self.streaming {
            self.streaming = true;
            self.check_librealsense()?;
        }
        let mut done = Vec::new();
        if self.open_time.is_some_and(|t| t != m.time) {
            done = self.flush()?;
        }
        self.open_time = Some(m.time);
        // A second image of a stream at one receive time starts a new frame.
        let starts_frame = matches!(part, Part::Image | Part::PoseTransform | Part::Imu);
        let found = self.open.iter().rposition(|(s, f)| *s == id && !(starts_frame && (f.image.is_some() || f.unrecorded.is_some() || f.transform.is_some() || f.imu)));
        let i = match found {
            Some(i) => i,
            None => {
                self.open.push((id.clone(), OpenFrame { topic: m.topic.to_string(), ..Default::default() }));
                self.open.len() - 1
            }
        };
        let f = &mut self.open[i].1;
        match part {
            Part::Image => {
                let img = decode::<msgs::Image, _>(m, msgs::Image::decode)?;
                f.topic = m.topic.into();
                let Some(encoding) = self.streams.get(&id).and_then(|s| s.encoding.as_deref()) else {
                    return Err(invalid(format!("an image of {} with no stream info ({}/info)", id.topic_prefix(), id.topic_prefix())));
                };
                // The SDK gives a frame its stream profile's format.
                match (id.stream_kind(), pixel_format(encoding)) {
                    (Some(_), Some(format)) => {
                        let len = img.step as u64 * img.height as u64;
                        if (img.data.len() as u64) < len || (img.width as u64) * (format.bytes_per_pixel() as u64) > img.step as u64 {
                            return Err(invalid(format!("{}x{} {} image with step {} has {} bytes of pixels", img.width, img.height, img.encoding, img.step, img.data.len())));
                        }
                        let h = &img.header;
                        f.image = Some(Pixels { seq: h.seq, stamp: h.stamp, width: img.width, height: img.height, step: img.step, format, data: FrameBuf::copy_from_slice(&img.data[..len as usize]) });
                    }
                    (None, _) => f.unrecorded = Some(String::new()),
                    (Some(_), None) => f.unrecorded = Some(format!(" ({encoding})")),
                }
            }
            Part::Metadata => {
                let kv = decode::<msgs::KeyValue, _>(m, msgs::KeyValue::decode)?;
                f.metadata.push((kv.key.to_string(), kv.value.to_string()));
            }
            Part::PoseTransform => {
                f.topic = m.topic.into();
                f.transform = Some(decode::<msgs::Transform, _>(m, msgs::Transform::decode)?);
            }
            Part::PoseTwist => f.twist = Some(decode::<msgs::Twist, _>(m, msgs::Twist::decode)?),
            Part::PoseAccel => f.accel = Some(decode::<msgs::Accel, _>(m, msgs::Twist::decode)?),
            Part::Imu => f.imu = true,
        }
        if f.image.is_some() && f.transform.is_some() {
            return Err(invalid("an image and a pose at one time on one stream".into()));
        }
        Ok(done)
    }

    /// The frames still open at the end of the messages.
    pub fn finish(&mut self) -> Result<Vec<Frame>, BagError> {
        if !self.streaming {
            self.check_librealsense()?;
        }
        self.flush()
    }

    /// Frame-number bookkeeping per stream so far. Unlike the SDK's syncer, a bag holds each
    /// frame once, so a repeated number is a frame of its own and is kept (and counted).
    pub fn gaps(&self) -> &BTreeMap<StreamKind, FrameGapCounter> {
        &self.gaps
    }

    /// Frames of streams or formats the box does not record, per librealsense stream name
    /// (`Gyro_0`, `Color_0 (yuyv)`).
    pub fn not_recorded(&self) -> &BTreeMap<String, u64> {
        &self.not_recorded
    }

    /// Metadata messages that had no frame at their receive time (not data: librealsense's
    /// reader ignores them too).
    pub fn orphan_metadata(&self) -> u64 {
        self.orphan_metadata
    }

    /// The bag's layout version (`/file_version`).
    pub fn file_version(&self) -> Option<u32> {
        self.version
    }

    fn check_librealsense(&self) -> Result<(), BagError> {
        match self.version {
            None => Err(BagError::NotLibrealsense("no /file_version message before the first frame".into())),
            Some(v) if !(2..=4).contains(&v) => Err(BagError::Version(v)),
            Some(_) if self.device_info.is_empty() => Err(BagError::NotLibrealsense("no /device_0/info messages before the first frame".into())),
            Some(_) => Ok(()),
        }
    }

    fn take_static(&mut self, topic: Topic, m: &BagMessage<'_>) -> Result<(), BagError> {
        let invalid = |reason: String| BagError::Invalid { topic: m.topic.into(), time: m.time, reason };
        if self.streaming && !matches!(topic, Topic::Other | Topic::OptionValue(..) | Topic::Property(_)) {
            // The description is taken when the first frame arrives; a stream described later
            // would reach the session undeclared.
            tracing::warn!(topic = m.topic, time = %m.time, "stream information after the first frame: not in the camera description");
        }
        match topic {
            Topic::FileVersion => {
                let v = decode::<msgs::UInt32, _>(m, msgs::UInt32::decode)?;
                if self.version.is_some_and(|old| old != v) {
                    return Err(invalid(format!("a second file version {v}")));
                }
                self.version = Some(v);
            }
            Topic::DeviceInfo => {
                let kv = decode::<msgs::KeyValue, _>(m, msgs::KeyValue::decode)?;
                self.device_info.insert(kv.key.into(), kv.value.into());
            }
            Topic::SensorInfo(s) => {
                decode::<msgs::KeyValue, _>(m, msgs::KeyValue::decode)?;
                self.sensors.entry(s).or_default();
            }
            Topic::OptionValue(s, name) => {
                let v = decode::<msgs::Float32, _>(m, msgs::Float32::decode)?;
                let opts = &mut self.sensors.entry(s).or_default().options;
                if self.streaming && opts.get(&name).is_some_and(|&old| old != v) {
                    // Options are part of the description; a later change is not carried.
                    tracing::warn!(topic = m.topic, time = %m.time, old = opts[&name], new = v, "option changed during the recording; the description keeps the value at its start");
                } else if !self.streaming {
                    opts.insert(name, v);
                }
            }
            Topic::Property(s) => {
                // File version 2: options as KeyValues of the option's name and value.
                let kv = decode::<msgs::KeyValue, _>(m, msgs::KeyValue::decode)?;
                if let (false, Some(v)) = (self.streaming, strtod(kv.value)) {
                    self.sensors.entry(s).or_default().options.insert(kv.key.into(), v as f32);
                }
            }
            Topic::StreamInfo(id) => {
                check_type::<StreamInfo>(m)?;
                let (fps, encoding) = sensorbox_rosbag1::ros1::Reader::whole(m.data, |r| {
                    let v = (r.u32("fps")?, r.string("encoding")?.to_string());
                    r.bool("is_recommended")?;
                    Ok(v)
                })
                .map_err(|source| BagError::Decode { topic: m.topic.into(), time: m.time, source })?;
                let s = self.streams.entry(id).or_default();
                s.fps = Some(fps);
                s.encoding = Some(encoding);
            }
            Topic::CameraInfo(id) => {
                let ci = decode::<msgs::CameraInfo, _>(m, msgs::CameraInfo::decode)?;
                let mut coeffs = [0f32; 5];
                for (c, d) in coeffs.iter_mut().zip(&ci.d) {
                    *c = *d as f32;
                }
                let k = &ci.k;
                self.streams.entry(id).or_default().intrinsics = Some(Intrinsics {
                    width: ci.width,
                    height: ci.height,
                    fx: k[0] as f32,
                    fy: k[4] as f32,
                    ppx: k[2] as f32,
                    ppy: k[5] as f32,
                    model: distortion(ci.distortion_model),
                    coeffs,
                });
            }
            Topic::Extrinsics(id, group) => {
                let t = decode::<msgs::Transform, _>(m, msgs::Transform::decode)?;
                let v = t.translation;
                let e = Extrinsics { rotation: quat2rot(t.rotation), translation: [v.x as f32, v.y as f32, v.z as f32] };
                self.streams.entry(id).or_default().extrinsics = Some((group, e));
            }
            Topic::Frame(..) => unreachable!("frames are taken by push"),
            Topic::Other => {}
        }
        Ok(())
    }

    /// The frames gathered at the open receive time.
    fn flush(&mut self) -> Result<Vec<Frame>, BagError> {
        let time = self.open_time.take().unwrap_or_default();
        let mut out = Vec::new();
        for (id, f) in std::mem::take(&mut self.open) {
            let invalid = |reason: String| BagError::Invalid { topic: f.topic.clone(), time, reason };
            let not_recorded = |this: &mut BagDecoder, why: &str| *this.not_recorded.entry(format!("{}_{}{why}", id.kind, id.index)).or_insert(0) += 1;
            if let Some(why) = f.unrecorded.as_deref().or(f.imu.then_some("")) {
                not_recorded(self, why);
                continue;
            }
            let Some(kind) = id.stream_kind() else {
                if f.transform.is_some() {
                    not_recorded(self, "");
                }
                continue;
            };
            let (metadata, domain) = metadata(&f.metadata);
            let frame = if let Some(p) = f.image {
                Frame::Video(VideoFrame {
                    stream: kind,
                    frame_number: p.seq as u64,
                    // As librealsense's reader: the stamp's seconds (roscpp `toSec`) in ms.
                    timestamp_ms: p.stamp.to_sec() * 1000.0,
                    domain,
                    metadata,
                    width: p.width,
                    height: p.height,
                    stride: p.step,
                    format: p.format,
                    data: p.data,
                })
            } else if let Some(t) = f.transform {
                let (Some(twist), Some(accel)) = (f.twist, f.accel) else {
                    return Err(invalid("a pose transform without its twist and accel at the same time".into()));
                };
                let value = |key: &str| f.metadata.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str());
                let timestamp_ms = value("frame_timestamp").and_then(strtod).ok_or_else(|| invalid("a pose without a frame_timestamp in its metadata".into()))?;
                let level = |key: &str| -> Result<Confidence, BagError> {
                    match value(key).map(|v| stoll(v).filter(|l| (0..=3).contains(l))) {
                        None => Ok(Confidence::Failed),
                        Some(Some(l)) => Ok(Confidence::from_level(l as u32)),
                        Some(None) => Err(invalid(format!("{key} {:?} is not 0 to 3", value(key).unwrap_or_default()))),
                    }
                };
                let v3 = |v: msgs::Vector3| [v.x as f32, v.y as f32, v.z as f32];
                let q = t.rotation;
                Frame::Pose(PoseSample {
                    frame_number: value("Frame number").and_then(stoll).map_or(0, |n| n.max(0) as u64),
                    timestamp_ms,
                    domain,
                    metadata,
                    translation: v3(t.translation),
                    velocity: v3(twist.linear),
                    acceleration: v3(accel.linear),
                    rotation: [q.x as f32, q.y as f32, q.z as f32, q.w as f32],
                    angular_velocity: v3(twist.angular),
                    angular_acceleration: v3(accel.angular),
                    tracker: level("Tracker Confidence")?,
                    mapper: level("Mapper Confidence")?,
                })
            } else {
                if f.twist.is_some() || f.accel.is_some() {
                    return Err(invalid("a pose twist or accel without its transform at the same time".into()));
                }
                self.orphan_metadata += f.metadata.len() as u64;
                continue;
            };
            self.gaps.entry(kind).or_default().observe(frame.frame_number());
            out.push(frame);
        }
        Ok(out)
    }

    /// The camera as the bag describes it (call after the first frame, or at the end), filled
    /// as `sdk::camera::describe` fills it from the SDK's playback device. `playback` is left
    /// for the caller; `runtime` is [`RuntimeVersion::NONE`]: no librealsense is involved.
    pub fn description(&self) -> Result<CameraDescription, BagError> {
        self.check_librealsense()?;
        let info = |k: &str| self.device_info.get(k).cloned().unwrap_or_default();
        let mut streams = Vec::new();
        let mut by_kind: BTreeMap<StreamKind, &StreamMeta> = BTreeMap::new();
        for (id, s) in &self.streams {
            let Some(kind) = id.stream_kind() else { continue };
            let (Some(fps), Some(encoding)) = (s.fps, s.encoding.as_deref()) else { continue };
            let intrinsics = match kind {
                StreamKind::Pose => None,
                // librealsense's reader refuses a video stream without its camera_info.
                _ => Some(s.intrinsics.ok_or_else(|| BagError::Invalid { topic: format!("{}/info", id.topic_prefix()), time: Time::default(), reason: "a video stream with no info/camera_info".into() })?),
            };
            if by_kind.insert(kind, s).is_some() {
                return Err(BagError::NotLibrealsense(format!("two streams are {} (one camera per bag)", kind.name())));
            }
            streams.push(StreamDescription { kind, format: pixel_format(encoding), fps, intrinsics });
        }
        streams.sort_by_key(|s| s.kind);
        // Extrinsics from depth to every other stream of depth's group. librealsense records
        // each stream's transform from the group's reference stream (depth on a D435, whose own
        // is then the identity); depth → X is X's after depth's undone.
        let mut extrinsics_from_depth = BTreeMap::new();
        if let Some((group, depth)) = by_kind.get(&StreamKind::Depth).and_then(|d| d.extrinsics) {
            for (kind, s) in &by_kind {
                match s.extrinsics {
                    Some((g, e)) if g == group && *kind != StreamKind::Depth => {
                        extrinsics_from_depth.insert(*kind, if is_identity(&depth) { e } else { relative(&depth, &e) });
                    }
                    _ => {}
                }
            }
        }
        let depth_scale = self.sensors.values().find_map(|s| s.options.get("Depth Units").copied());
        Ok(CameraDescription {
            name: info("Name"),
            serial: info("Serial Number"),
            firmware: info("Firmware Version"),
            usb_type: info("Usb Type Descriptor"),
            product_line: info("Product Line"),
            product_id: info("Product Id"),
            depth_to_color: extrinsics_from_depth.get(&StreamKind::Color).copied(),
            extrinsics_from_depth,
            streams,
            depth_scale,
            playback: None,
            runtime: RuntimeVersion::NONE,
        })
    }
}

/// `realsense_msgs/StreamInfo` (librealsense's own message).
struct StreamInfo;
impl Ros1Type for StreamInfo {
    const DATATYPE: &'static str = "realsense_msgs/StreamInfo";
    const MD5: &'static str = "311d7e24eac31bb87271d041bf70ff7d";
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ROS 1 serialisation of test messages.
    #[derive(Default)]
    struct W(Vec<u8>);
    impl W {
        fn u32(mut self, v: u32) -> W {
            self.0.extend_from_slice(&v.to_le_bytes());
            self
        }
        fn u8(mut self, v: u8) -> W {
            self.0.push(v);
            self
        }
        fn f32(mut self, v: f32) -> W {
            self.0.extend_from_slice(&v.to_le_bytes());
            self
        }
        fn f64s(mut self, v: &[f64]) -> W {
            for x in v {
                self.0.extend_from_slice(&x.to_le_bytes());
            }
            self
        }
        fn s(self, v: &str) -> W {
            let mut w = self.u32(v.len() as u32);
            w.0.extend_from_slice(v.as_bytes());
            w
        }
        fn bytes(self, v: &[u8]) -> W {
            let mut w = self.u32(v.len() as u32);
            w.0.extend_from_slice(v);
            w
        }
    }

    struct Msg {
        topic: String,
        ty: &'static str,
        md5: &'static str,
        ns: u64,
        data: Vec<u8>,
    }

    fn msg<T: Ros1Type>(topic: &str, ns: u64, data: W) -> Msg {
        Msg { topic: topic.into(), ty: T::DATATYPE, md5: T::MD5, ns, data: data.0 }
    }

    fn kv(topic: &str, ns: u64, k: &str, v: &str) -> Msg {
        msg::<msgs::KeyValue>(topic, ns, W::default().s(k).s(v))
    }

    fn camera_info(w: u32, h: u32, fx: f64, model: &str, d: &[f64]) -> W {
        let mut x = W::default().u32(0).u32(0).u32(0).s("").u32(h).u32(w).s(model).u32(d.len() as u32).f64s(d);
        x = x.f64s(&[fx, 0.0, w as f64 / 2.0, 0.0, fx + 1.0, h as f64 / 2.0, 0.0, 0.0, 1.0]).f64s(&[0.0; 9]).f64s(&[0.0; 12]);
        x.u32(0).u32(0).u32(0).u32(0).u32(0).u32(0).u8(0)
    }

    fn image(seq: u32, sec: u32, nsec: u32, w: u32, h: u32, enc: &str, bpp: u32, fill: u8) -> W {
        W::default().u32(seq).u32(sec).u32(nsec).s("0").u32(h).u32(w).s(enc).u8(0).u32(w * bpp).bytes(&vec![fill; (w * h * bpp) as usize])
    }

    fn transform(t: [f64; 3], q: [f64; 4]) -> W {
        W::default().f64s(&t).f64s(&q)
    }

    /// A D435 recording's static part (as librealsense writes it, at receive time 1 ns).
    fn d435_header() -> Vec<Msg> {
        let s = 0.02f64;
        vec![
            msg::<msgs::UInt32>("/file_version", 1, W::default().u32(4)),
            kv("/device_0/info", 1, "Name", "Intel RealSense D435"),
            kv("/device_0/info", 1, "Serial Number", "728612070259"),
            kv("/device_0/info", 1, "Firmware Version", "05.09.14.00"),
            kv("/device_0/info", 1, "Usb Type Descriptor", "3.2"),
            kv("/device_0/sensor_0/info", 1, "Name", "Stereo Module"),
            msg::<msgs::Float32>("/device_0/sensor_0/option/Depth_Units/value", 1, W::default().f32(0.001)),
            msg::<msgs::RosString>("/device_0/sensor_0/option/Depth_Units/description", 1, W::default().s("Number of meters represented by a single depth unit")),
            msg::<StreamInfo>("/device_0/sensor_0/Depth_0/info", 1, W::default().u32(30).s("mono16").u8(0)),
            msg::<msgs::CameraInfo>("/device_0/sensor_0/Depth_0/info/camera_info", 1, camera_info(4, 2, 390.5, "Brown Conrady", &[0.0; 5])),
            msg::<StreamInfo>("/device_0/sensor_1/Color_0/info", 1, W::default().u32(30).s("rgb8").u8(0)),
            msg::<msgs::CameraInfo>("/device_0/sensor_1/Color_0/info/camera_info", 1, camera_info(4, 2, 613.25, "Inverse Brown Conrady", &[0.125, -0.25, 0.001])),
            msg::<StreamInfo>("/device_0/sensor_2/Accel_0/info", 1, W::default().u32(250).s("MOTION_XYZ32F").u8(0)),
            msg::<msgs::Transform>("/device_0/sensor_0/Depth_0/tf/0", 1, transform([0.0; 3], [0.0, 0.0, 0.0, 1.0])),
            msg::<msgs::Transform>("/device_0/sensor_1/Color_0/tf/0", 1, transform([0.015, 0.0001, -0.0002], [0.0, (s / 2.0).sin(), 0.0, (s / 2.0).cos()])),
        ]
    }

    fn feed(d: &mut BagDecoder, msgs: &[Msg]) -> Result<Vec<Frame>, BagError> {
        let mut out = Vec::new();
        for m in msgs {
            out.extend(d.push(&BagMessage { topic: &m.topic, datatype: m.ty, md5sum: m.md5, time: Time { sec: (m.ns / 1_000_000_000) as u32, nsec: (m.ns % 1_000_000_000) as u32 }, data: &m.data })?);
        }
        out.extend(d.finish()?);
        Ok(out)
    }

    fn frames_of(extra: Vec<Msg>) -> (BagDecoder, Result<Vec<Frame>, BagError>) {
        let mut all = d435_header();
        all.extend(extra);
        let mut d = BagDecoder::new();
        let r = feed(&mut d, &all);
        (d, r)
    }

    #[test]
    fn a_d435_recording_gives_every_frame_with_its_metadata_and_the_description() {
        let depth = "/device_0/sensor_0/Depth_0/image";
        let color = "/device_0/sensor_1/Color_0/image";
        let (d, frames) = frames_of(vec![
            msg::<msgs::Image>(&format!("{depth}/data"), 1500, image(169, 360, 815_089_000, 4, 2, "mono16", 2, 7)),
            kv(&format!("{depth}/metadata"), 1500, "system_time", "1534232519732.935547"),
            kv(&format!("{depth}/metadata"), 1500, "timestamp_domain", "Global Time"),
            kv(&format!("{depth}/metadata"), 1500, "Time Of Arrival", "1534232519732"),
            kv(&format!("{depth}/metadata"), 1500, "Actual Exposure", "6452"),
            kv(&format!("{depth}/metadata"), 1500, "Exposure Roi Left", "80"),
            // The colour frame's metadata first, then its image, at one receive time.
            kv(&format!("{color}/metadata"), 54_424_400, "Frame Counter", "162"),
            msg::<msgs::Image>(&format!("{color}/data"), 54_424_400, image(162, 360, 713_523_000, 4, 2, "rgb8", 3, 9)),
            msg::<msgs::Image>(&format!("{depth}/data"), 167_934_700, image(171, 360, 981_765_000, 4, 2, "mono16", 2, 8)),
            msg::<msgs::Image>("/device_0/sensor_2/Accel_0/imu/data", 167_934_700, W::default()),
        ]);
        let frames = frames.unwrap();
        let v: Vec<&VideoFrame> = frames.iter().map(|f| match f { Frame::Video(v) => v, Frame::Pose(_) => panic!() }).collect();
        assert_eq!(v.iter().map(|v| (v.stream, v.frame_number)).collect::<Vec<_>>(), [(StreamKind::Depth, 169), (StreamKind::Color, 162), (StreamKind::Depth, 171)]);
        assert_eq!(v[0].timestamp_ms, (360.0 + 1e-9 * 815_089_000.0) * 1000.0);
        assert_eq!(v[0].domain, ClockDomain::GlobalTime);
        assert_eq!(v[0].metadata, FrameMetadata { time_of_arrival_ms: Some(1_534_232_519_732), exposure_us: Some(6452), ..Default::default() });
        assert_eq!((v[0].width, v[0].height, v[0].stride, v[0].format, &v[0].data[..]), (4, 2, 8, PixelFormat::Z16, &[7u8; 16][..]));
        assert_eq!((v[1].domain, v[1].metadata.frame_counter, v[1].format, v[1].data.len()), (ClockDomain::HardwareClock, Some(162), PixelFormat::Rgb8, 24));
        assert_eq!((d.gaps()[&StreamKind::Depth].dropped, d.gaps()[&StreamKind::Depth].frames), (1, 2));
        assert_eq!(d.not_recorded(), &BTreeMap::from([("Accel_0".to_string(), 1)]));
        assert_eq!(d.file_version(), Some(4));

        let desc = d.description().unwrap();
        assert_eq!((desc.name.as_str(), desc.serial.as_str(), desc.firmware.as_str(), desc.usb_type.as_str(), desc.product_line.as_str()), ("Intel RealSense D435", "728612070259", "05.09.14.00", "3.2", ""));
        assert_eq!(desc.depth_scale, Some(0.001));
        assert_eq!(desc.runtime, RuntimeVersion::NONE);
        assert_eq!(desc.streams.iter().map(|s| (s.kind, s.format, s.fps)).collect::<Vec<_>>(), [(StreamKind::Color, Some(PixelFormat::Rgb8), 30), (StreamKind::Depth, Some(PixelFormat::Z16), 30)]);
        let k = desc.stream(StreamKind::Color).unwrap().intrinsics.unwrap();
        assert_eq!((k.width, k.height, k.fx, k.fy, k.ppx, k.ppy, k.model, k.coeffs), (4, 2, 613.25, 614.25, 2.0, 1.0, "inverse-brown-conrady", [0.125, -0.25, 0.001, 0.0, 0.0]));
        // Depth is the reference: depth → colour is the colour stream's transform, R about y.
        let e = desc.depth_to_color.unwrap();
        assert_eq!(e.translation, [0.015, 0.0001, -0.0002]);
        let r = e.rotation_rows();
        assert!((r[0][2] - 0.02f64.sin()).abs() < 1e-6 && (r[2][0] + 0.02f64.sin()).abs() < 1e-6, "{r:?}");
        assert_eq!(desc.extrinsics_from_depth.keys().collect::<Vec<_>>(), [&StreamKind::Color]);
    }

    #[test]
    fn depth_to_colour_when_depth_is_not_the_reference() {
        let mut d = BagDecoder::new();
        let mut m = d435_header();
        // Reference: some other stream; depth 5 cm to its left, colour 2 cm to depth's right.
        m[13] = msg::<msgs::Transform>("/device_0/sensor_0/Depth_0/tf/0", 1, transform([0.05, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]));
        m[14] = msg::<msgs::Transform>("/device_0/sensor_1/Color_0/tf/0", 1, transform([0.03, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]));
        feed(&mut d, &m).unwrap();
        let e = d.description().unwrap().depth_to_color.unwrap();
        assert!((e.translation[0] + 0.02).abs() < 1e-7 && e.translation[1] == 0.0, "{e:?}");
    }

    #[test]
    fn a_t265_pose_is_assembled_from_its_parts() {
        let p = "/device_0/sensor_0/Pose_0/pose";
        let mut m = vec![
            msg::<msgs::UInt32>("/file_version", 1, W::default().u32(4)),
            kv("/device_0/info", 1, "Product Line", "T200"),
            msg::<StreamInfo>("/device_0/sensor_0/Pose_0/info", 1, W::default().u32(200).s("6DOF").u8(0)),
        ];
        for (n, ns) in [(1u32, 1743u64), (2, 637_585)] {
            m.push(msg::<msgs::Transform>(&format!("{p}/transform/data"), ns, transform([0.01 * n as f64, -0.002, 0.0005], [0.0, 0.0, 0.0005, 1.0])));
            m.push(msg::<msgs::Accel>(&format!("{p}/accel/data"), ns, W::default().f64s(&[0.0, 0.0, 0.01, 0.0, 0.0, 0.0])));
            m.push(msg::<msgs::Twist>(&format!("{p}/twist/data"), ns, W::default().f64s(&[0.3, -0.06, 0.015, 0.0, 0.0, 0.2])));
            m.push(kv(&format!("{p}/metadata"), ns, "Tracker Confidence", "3"));
            m.push(kv(&format!("{p}/metadata"), ns, "Mapper Confidence", &(n - 1).to_string()));
            m.push(kv(&format!("{p}/metadata"), ns, "frame_timestamp", &format!("{:.6}", 987_654.0 + 5.0 * (n - 1) as f64)));
            m.push(kv(&format!("{p}/metadata"), ns, "Frame number", &n.to_string()));
        }
        let mut d = BagDecoder::new();
        let frames = feed(&mut d, &m).unwrap();
        let poses: Vec<&PoseSample> = frames.iter().map(|f| match f { Frame::Pose(p) => p, Frame::Video(_) => panic!() }).collect();
        assert_eq!(poses.len(), 2);
        assert_eq!((poses[1].frame_number, poses[1].timestamp_ms, poses[1].tracker, poses[1].mapper), (2, 987_659.0, Confidence::High, Confidence::Low));
        assert_eq!((poses[0].translation, poses[0].velocity, poses[0].acceleration), ([0.01, -0.002, 0.0005], [0.3, -0.06, 0.015], [0.0, 0.0, 0.01]));
        assert_eq!((poses[0].rotation, poses[0].angular_velocity, poses[0].domain), ([0.0, 0.0, 0.0005, 1.0], [0.0, 0.0, 0.2], ClockDomain::HardwareClock));
        let desc = d.description().unwrap();
        assert_eq!(desc.streams, [StreamDescription { kind: StreamKind::Pose, format: None, fps: 200, intrinsics: None }]);
        assert_eq!(desc.product_line, "T200");
        // A pose whose twist is missing, or whose confidence is out of range, is an error.
        m.retain(|x| !(x.topic.ends_with("twist/data") && x.ns == 637_585));
        let e = feed(&mut BagDecoder::new(), &m).unwrap_err();
        assert!(e.to_string().contains("without its twist and accel"), "{e}");
    }

    #[test]
    fn bags_that_are_not_librealsense_or_damaged_are_refused_by_name() {
        let depth = "/device_0/sensor_0/Depth_0/image/data";
        let mut d = BagDecoder::new();
        let e = feed(&mut d, &[msg::<msgs::Image>(depth, 5, image(1, 0, 0, 4, 2, "mono16", 2, 0))]).unwrap_err();
        assert!(matches!(e, BagError::NotLibrealsense(_)), "{e}");
        assert!(BagDecoder::new().finish().is_err(), "an empty bag is not a recording");
        // Pixels cut short.
        let mut img = image(1, 0, 0, 4, 2, "mono16", 2, 0).0;
        img.truncate(img.len() - 3);
        let (_, r) = frames_of(vec![Msg { topic: depth.into(), ty: "sensor_msgs/Image", md5: msgs::Image::MD5, ns: 5, data: img }]);
        assert!(matches!(r, Err(BagError::Decode { ref topic, .. }) if topic == depth), "{r:?}");
        // Another definition under the same name.
        let (_, r) = frames_of(vec![Msg { topic: depth.into(), ty: "sensor_msgs/Image", md5: "00000000000000000000000000000000", ns: 5, data: image(1, 0, 0, 4, 2, "mono16", 2, 0).0 }]);
        assert!(matches!(r, Err(BagError::Type { .. })), "{r:?}");
        // A step too small for the width.
        let bad = W::default().u32(1).u32(0).u32(0).s("0").u32(2).u32(4).s("mono16").u8(0).u32(4).bytes(&[0; 8]);
        let (_, r) = frames_of(vec![msg::<msgs::Image>(depth, 5, bad)]);
        assert!(r.unwrap_err().to_string().contains("step 4"));
        // A file version this reader does not know.
        let mut m = d435_header();
        m[0] = msg::<msgs::UInt32>("/file_version", 1, W::default().u32(1));
        assert!(matches!(feed(&mut BagDecoder::new(), &m), Err(BagError::Version(1))));
    }

    #[test]
    fn metadata_values_parse_as_librealsense_parses_them() {
        assert_eq!(stoll(" 1534232519732.935547"), Some(1_534_232_519_732));
        assert_eq!(stoll("-5x"), Some(-5));
        assert_eq!(stoll("3284992741519392768"), Some(3_284_992_741_519_392_768));
        assert_eq!(stoll("99999999999999999999"), None);
        assert_eq!(stoll("Hardware Clock"), None);
        assert_eq!(strtod("987654.000000"), Some(987_654.0));
        assert_eq!(parse_topic("/device_0/sensor_0/option/Depth Units/value"), Topic::OptionValue(0, "Depth Units".into()));
        assert_eq!(parse_topic("/device_0/sensor_1/Infrared_2/tf/1"), Topic::Extrinsics(StreamId { sensor: 1, kind: "Infrared".into(), index: 2 }, 1));
        assert_eq!(parse_topic("/camera/rs_stream_info/0"), Topic::Other);
    }
}
