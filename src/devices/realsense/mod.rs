//! RealSense cameras (D435, T265) as daemon producers, and `import-bag`, over the driver crate
//! `sensorbox-realsense`.
//!
//! Frames become samples exactly as the simulated cameras' do: the same topics
//! (`session::topics::camera_topics`: `/<cam>/color/image_raw`, `/<cam>/depth/image_rect_raw`,
//! `/<cam>/infra1|infra2/image_rect_raw`, `*/camera_info`), frame ids and optical frames
//! (`camera_streams`), one `camera_info` per image, frame numbers as sequence numbers (a
//! gap is a drop), plus a per-camera `/<cam>/metadata` topic (`diagnostic_msgs/DiagnosticStatus`,
//! one per frame: stream, frame number, timestamp and domain, sensor timestamp, time of
//! arrival, exposure...). The T265 writes `/<name>/odom/sample`.
//!
//! The conversion (description → manifest entry and streams, frames → samples) and the
//! producer over any [`FrameSource`] need no SDK and are unit tested here. Frame sources: a
//! live camera through the SDK (`live.rs`, feature `realsense`), and a `.bag` recording read
//! directly (`import.rs`, `import-bag`, every build).

use std::collections::BTreeMap;
use std::sync::Arc;

use sensorbox_realsense::{pose_covariance, CameraDescription, ClockDomain, Extrinsics, Frame, FrameMetadata, PoseSample, StreamKind, VideoFrame};

use crate::config::DeviceKind;
use super::camera_streams::depth_optical_in_link;
use crate::session::topics::{self, camera_topics, optical_frame};
use super::producer::{Clock, DeviceDescription, DeviceError, Producer};
use super::stream_with_qos;
use crate::geom::{Pose, Quat, Vec3};
use crate::sample::*;
use crate::session::manifest::DeviceInfo;
use crate::session::ros2::encode::StaticTransform;
use crate::session::ros2::Qos;
use crate::timesync::StampEstimator;

/// Topics and calibration of one image stream.
#[derive(Debug, Clone)]
struct ImageTopics {
    image: StreamId,
    info: StreamId,
    frame: Arc<str>,
    intrinsics: Arc<Intrinsics>,
    format: PixelFormat,
}

/// How a camera's frames become samples: topics per stream, stamp estimators, host clock.
pub struct FrameMapper {
    name: String,
    serial: String,
    images: BTreeMap<StreamKind, ImageTopics>,
    metadata: StreamId,
    metadata_seq: u64,
    link: Arc<str>,
    odom: StreamId,
    odom_frame: Arc<str>,
    pose_frame: Arc<str>,
    stamps: BTreeMap<StreamKind, StampEstimator>,
    clock: HostClock,
    /// Frames left out: a timestamp that is no number, a format the box does not record.
    pub rejected: u64,
}

/// Where host receive times come from.
#[derive(Debug, Clone)]
pub enum HostClock {
    /// A live camera: the clock it was opened with (the host clocks on the box), read as the
    /// frame set is taken from the SDK.
    Live(std::sync::Arc<dyn Clock>),
    /// A played-back recording: the frame's recorded time of arrival (host realtime ms) when
    /// the bag has it, else its timestamp when that is on the host clock, else `start` plus
    /// the time since the first frame. The monotonic reading equals the realtime one (a
    /// recording keeps no monotonic clock).
    Replay { start_real_ns: u64, first_ts_ms: Option<f64> },
}

impl HostClock {
    fn host(&mut self, ts_ms: f64, domain: ClockDomain, meta: &FrameMetadata) -> Option<HostTime> {
        match self {
            HostClock::Live(clock) => Some(clock.now()),
            HostClock::Replay { start_real_ns, first_ts_ms } => {
                let real = match meta.time_of_arrival_ms {
                    Some(ms) if ms > 0 => ms.checked_mul(1_000_000)?,
                    _ if domain.is_host_realtime() => sensorbox_realsense::time::timestamp_ns(ts_ms)?,
                    _ => {
                        let first = *first_ts_ms.get_or_insert(ts_ms);
                        *start_real_ns as i64 + sensorbox_realsense::time::timestamp_ns(ts_ms - first)?
                    }
                };
                let real = u64::try_from(real).ok()?;
                Some(HostTime { mono_ns: real, real_ns: real })
            }
        }
    }
}

fn device_time(domain: ClockDomain, ts_ms: f64) -> Option<DeviceTime> {
    let ns = sensorbox_realsense::time::timestamp_ns(ts_ms)?;
    Some(DeviceTime { domain: if domain.is_host_realtime() { TimeDomain::Host } else { TimeDomain::Device }, ns })
}

fn intrinsics(k: &sensorbox_realsense::Intrinsics) -> Intrinsics {
    Intrinsics {
        width: k.width,
        height: k.height,
        fx: k.fx as f64,
        fy: k.fy as f64,
        ppx: k.ppx as f64,
        ppy: k.ppy as f64,
        model: k.ros_model().into(),
        coeffs: k.coeffs.iter().map(|&c| c as f64).collect(),
    }
}

/// A unit quaternion from a row-major rotation matrix (Shepperd's method, stable for every
/// rotation).
fn quat_from_rows(m: [[f64; 3]; 3]) -> Quat {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        Quat { w: 0.25 * s, x: (m[2][1] - m[1][2]) / s, y: (m[0][2] - m[2][0]) / s, z: (m[1][0] - m[0][1]) / s }
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        Quat { w: (m[2][1] - m[1][2]) / s, x: 0.25 * s, y: (m[0][1] + m[1][0]) / s, z: (m[0][2] + m[2][0]) / s }
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        Quat { w: (m[0][2] - m[2][0]) / s, x: (m[0][1] + m[1][0]) / s, y: 0.25 * s, z: (m[1][2] + m[2][1]) / s }
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        Quat { w: (m[1][0] - m[0][1]) / s, x: (m[0][2] + m[2][0]) / s, y: (m[1][2] + m[2][1]) / s, z: 0.25 * s }
    };
    q.normalized()
}

/// Pose of a stream's optical frame in the depth optical frame, from depth → stream extrinsics
/// (`p_stream = R p_depth + t`, so the stream frame sits at `-Rᵀ t` with orientation `Rᵀ`).
fn stream_in_depth(e: &Extrinsics) -> Pose {
    let inv = e.inverse();
    Pose::new(Vec3::from_array(inv.translation.map(|x| x as f64)), quat_from_rows(inv.rotation_rows()))
}

fn fmt3(v: [f32; 3]) -> String {
    format!("[{}, {}, {}]", v[0], v[1], v[2])
}

impl FrameMapper {
    /// The manifest entry, streams and frames of a camera, and the mapper for its frames.
    /// `domains` are the timestamp domains seen in the first frame set (streams not in it are
    /// declared as device-clock streams).
    pub fn new(
        name: &str,
        kind: DeviceKind,
        mount: Pose,
        d: &CameraDescription,
        domains: &BTreeMap<StreamKind, ClockDomain>,
        clock: HostClock,
    ) -> (FrameMapper, DeviceDescription) {
        let link = topics::link_frame(name);
        let mut frames = vec![StaticTransform { parent: topics::BOX_FRAME.into(), child: link.clone(), pose: mount }];
        let mut streams = Vec::new();
        let mut images = BTreeMap::new();
        let time_domain = |k: StreamKind| match domains.get(&k) {
            Some(c) if c.is_host_realtime() => TimeDomain::Host,
            _ => TimeDomain::Device,
        };
        let mut info = DeviceInfo {
            kind: kind.as_str().into(),
            model: d.name.clone(),
            serial: d.serial.clone(),
            firmware: d.firmware.clone(),
            files: Vec::new(),
            extrinsics: mount,
            intrinsics: BTreeMap::new(),
            depth_scale: d.depth_scale.map(|s| s as f64),
            details: BTreeMap::new(),
            drops_source: 0,
            drops_queue: 0,
            link: None,
        };
        let depth_optical = depth_optical_in_link();
        let mut set_rate: f64 = 0.0;
        for s in &d.streams {
            let rate = s.fps as f64;
            if s.kind == StreamKind::Pose {
                continue;
            }
            let (Some(format), Some(k)) = (s.format, s.intrinsics.as_ref()) else { continue };
            let format = match format {
                sensorbox_realsense::PixelFormat::Rgb8 => PixelFormat::Rgb8,
                sensorbox_realsense::PixelFormat::Z16 => PixelFormat::Z16,
                sensorbox_realsense::PixelFormat::Y8 => PixelFormat::Y8,
            };
            let sname = s.kind.name();
            let (image, cinfo) = camera_topics(name, &sname);
            let frame = optical_frame(name, &sname);
            // Optical frames in the link from the camera's own extrinsics, the depth frame
            // placed as the simulated cameras place it.
            let pose = match d.extrinsics_from_depth.get(&s.kind) {
                Some(e) if s.kind != StreamKind::Depth => depth_optical.compose(&stream_in_depth(e)),
                _ => depth_optical,
            };
            frames.push(StaticTransform { parent: link.clone(), child: frame.clone(), pose });
            streams.push(stream_with_qos(&image, "sensor_msgs/msg/Image", Qos::SensorData, name, &frame, rate, time_domain(s.kind)));
            streams.push(stream_with_qos(&cinfo, "sensor_msgs/msg/CameraInfo", Qos::SensorData, name, &frame, rate, time_domain(s.kind)));
            let k = intrinsics(k);
            info.intrinsics.insert(sname.clone(), k.clone());
            set_rate = f64::max(set_rate, rate);
            images.insert(
                s.kind,
                ImageTopics { image: StreamId::new(&image), info: StreamId::new(&cinfo), frame: Arc::from(frame), intrinsics: Arc::new(k), format },
            );
        }
        let odom_frame = format!("{name}_odom_frame");
        let pose_frame = format!("{name}_pose_frame");
        let odom = topics::odometry_topic(name);
        if let Some(p) = d.stream(StreamKind::Pose) {
            // As the simulated T265: the pose frame is the device's mounted frame.
            frames[0].child = pose_frame.clone();
            streams.push(stream_with_qos(&odom, "nav_msgs/msg/Odometry", Qos::Reliable, name, &odom_frame, p.fps as f64, time_domain(StreamKind::Pose)));
        }
        let metadata = topics::metadata_topic(name);
        if set_rate > 0.0 {
            // One message per image, in bursts of one frame set: nominal at the frame-set rate.
            streams.push(stream_with_qos(&metadata, "diagnostic_msgs/msg/DiagnosticStatus", Qos::Reliable, name, &link, set_rate, TimeDomain::Host));
        }
        // A recording read directly involved no librealsense runtime.
        let runtime = if d.runtime == sensorbox_realsense::RuntimeVersion::NONE { String::new() } else { d.runtime.to_string() };
        for (k, v) in [("usb_type", d.usb_type.clone()), ("product_line", d.product_line.clone()), ("product_id", d.product_id.clone()), ("librealsense", runtime)] {
            if !v.is_empty() {
                info.details.insert(k.into(), v);
            }
        }
        if let Some(e) = &d.depth_to_color {
            info.details.insert("depth_to_color_rotation".into(), format!("{:?}", e.rotation));
            info.details.insert("depth_to_color_translation".into(), fmt3(e.translation));
        }
        for (k, e) in &d.extrinsics_from_depth {
            if *k != StreamKind::Color {
                info.details.insert(format!("depth_to_{}_translation", k.name()), fmt3(e.translation));
            }
        }
        if let Some(p) = &d.playback {
            info.details.insert("playback".into(), p.display().to_string());
        }
        let mapper = FrameMapper {
            name: name.into(),
            serial: d.serial.clone(),
            images,
            metadata: StreamId::new(&metadata),
            metadata_seq: 0,
            link: Arc::from(link),
            odom: StreamId::new(&odom),
            odom_frame: Arc::from(odom_frame),
            pose_frame: Arc::from(pose_frame),
            stamps: BTreeMap::new(),
            clock,
            rejected: 0,
        };
        (mapper, DeviceDescription { name: name.into(), info, streams, frames })
    }

    /// Samples of one frame set, in the SDK's order: per image its Image, CameraInfo and
    /// metadata samples; per pose an Odometry sample.
    pub fn samples(&mut self, frames: Vec<Frame>) -> Vec<Sample> {
        let mut out = Vec::with_capacity(frames.len() * 3);
        for f in frames {
            let ok = match f {
                Frame::Video(v) => self.video(v, &mut out),
                Frame::Pose(p) => self.pose(p, &mut out),
            };
            if ok.is_none() {
                self.rejected += 1;
            }
        }
        out
    }

    fn stamp(&mut self, kind: StreamKind, dt: DeviceTime, host: HostTime) -> i64 {
        self.stamps.entry(kind).or_insert_with(|| StampEstimator::new(10.0)).stamp(dt, host.real_ns)
    }

    fn video(&mut self, v: VideoFrame, out: &mut Vec<Sample>) -> Option<()> {
        let t = self.images.get(&v.stream)?.clone();
        let dt = device_time(v.domain, v.timestamp_ms)?;
        let host = self.clock.host(v.timestamp_ms, v.domain, &v.metadata)?;
        let stamp_ns = self.stamp(v.stream, dt, host);
        let seq = v.frame_number;
        let mut values = vec![
            ("stream".to_string(), v.stream.name()),
            ("frame_number".into(), seq.to_string()),
            ("timestamp_ms".into(), format!("{:.6}", v.timestamp_ms)),
            ("timestamp_domain".into(), v.domain.as_str().into()),
        ];
        values.extend(v.metadata.fields().into_iter().map(|(k, x)| (k.to_string(), x.to_string())));
        // The pixels move into the sample: the Arc filled by the one copy out of the SDK.
        let image = Image { width: v.width, height: v.height, format: t.format, step: v.stride, data: v.data };
        let sample = |stream: &StreamId, frame: &Arc<str>, payload| Sample { stream: stream.clone(), seq, device_time: dt, host_time: host, stamp_ns, frame_id: frame.clone(), payload };
        out.push(sample(&t.image, &t.frame, Payload::Image(image)));
        out.push(sample(&t.info, &t.frame, Payload::CameraInfo(t.intrinsics.clone())));
        let diag = DiagnosticStatus { level: diagnostic_level::OK, name: t.image.to_string(), message: String::new(), hardware_id: self.serial.clone(), values };
        // The metadata topic numbers its own messages (frame numbers of several streams
        // interleave in it and are in the values), so its sequence never shows false drops.
        self.metadata_seq += 1;
        out.push(Sample { seq: self.metadata_seq, ..sample(&self.metadata, &self.link, Payload::Diagnostic(Arc::new(diag))) });
        Some(())
    }

    fn pose(&mut self, p: PoseSample, out: &mut Vec<Sample>) -> Option<()> {
        let dt = device_time(p.domain, p.timestamp_ms)?;
        let host = self.clock.host(p.timestamp_ms, p.domain, &p.metadata)?;
        let stamp_ns = self.stamp(StreamKind::Pose, dt, host);
        // The SDK's T265 axes are x right, y up, z backward; the recorded pose is in the ROS
        // convention (x forward, y left, z up; REP 103), as realsense-ros publishes it and as
        // the simulated T265, the mount in `sb` and the fusion assume: v_ros = (-z, -x, y).
        // The same change of axes applies to the odometry frame and the pose frame, so the
        // quaternion's vector part maps like a vector and w stays.
        let ros = |a: [f32; 3]| Vec3::new(-(a[2] as f64), -(a[0] as f64), a[1] as f64);
        let [x, y, z, w] = p.rotation;
        let v = ros([x, y, z]);
        let orientation = Quat { w: w as f64, x: v.x, y: v.y, z: v.z };
        let (pose_cov, twist_cov) = pose_covariance(p.tracker, p.mapper);
        // The SDK gives velocities in the odometry frame; nav_msgs/Odometry's twist is in the
        // child (pose) frame.
        let odom = Odometry {
            child_frame_id: self.pose_frame.clone(),
            position: ros(p.translation),
            orientation,
            pose_cov,
            linear_velocity: orientation.conj().rotate(ros(p.velocity)),
            angular_velocity: orientation.conj().rotate(ros(p.angular_velocity)),
            twist_cov,
        };
        out.push(Sample { stream: self.odom.clone(), seq: p.frame_number, device_time: dt, host_time: host, stamp_ns, frame_id: self.odom_frame.clone(), payload: Payload::Odometry(odom) });
        Some(())
    }

    pub fn name(&self) -> &str {
        &self.name
    }
}

/// Timestamp domains of the streams in a frame set.
pub fn domains_of(frames: &[Frame]) -> BTreeMap<StreamKind, ClockDomain> {
    frames
        .iter()
        .map(|f| match f {
            Frame::Video(v) => (v.stream, v.domain),
            Frame::Pose(p) => (StreamKind::Pose, p.domain),
        })
        .collect()
}

/// Where a camera's frames come from: a live camera (the SDK) or a recording.
pub trait FrameSource: Send {
    fn description(&self) -> &CameraDescription;
    /// The next frames (one frame set of a camera; the frames of one receive time of a
    /// recording, or the first ones read ahead); [`DeviceError::Ended`] at a recording's end.
    /// `device` names the device in errors.
    fn next_frames(&mut self, device: &str) -> Result<Vec<Frame>, DeviceError>;
}

/// A RealSense camera streaming into the daemon (or into `import-bag`).
pub struct RealSenseProducer {
    source: Box<dyn FrameSource>,
    mapper: FrameMapper,
    desc: DeviceDescription,
    /// The first frames, read at open to learn the streams' timestamp domains.
    pending: Option<Vec<Frame>>,
    /// Samples converted ahead (the first frames, by `first_host_time`).
    converted: Vec<Sample>,
}

impl RealSenseProducer {
    /// Wraps an open source: reads its first frames and builds the description.
    pub fn new(name: &str, kind: DeviceKind, mount: Pose, mut source: Box<dyn FrameSource>, clock: HostClock) -> Result<RealSenseProducer, DeviceError> {
        let first = loop {
            let f = source.next_frames(name)?;
            if !f.is_empty() {
                break f;
            }
        };
        let (mapper, desc) = FrameMapper::new(name, kind, mount, source.description(), &domains_of(&first), clock);
        Ok(RealSenseProducer { source, mapper, desc, pending: Some(first), converted: Vec::new() })
    }

    /// Host time of the first frame (for a replayed recording's session start).
    pub fn first_host_time(&mut self) -> Option<HostTime> {
        let first = self.pending.take()?;
        let samples = self.mapper.samples(first);
        let t = samples.first().map(|s| s.host_time);
        // Keep the converted samples: `next` returns them first.
        self.converted = samples;
        t
    }

    /// Frames left out: a timestamp that is no number, a stream the box does not record.
    pub fn rejected(&self) -> u64 {
        self.mapper.rejected
    }
}

impl Producer for RealSenseProducer {
    fn describe(&self) -> DeviceDescription {
        self.desc.clone()
    }

    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        if !self.converted.is_empty() {
            return Ok(std::mem::take(&mut self.converted));
        }
        let frames = match self.pending.take() {
            Some(f) => f,
            None => self.source.next_frames(self.mapper.name())?,
        };
        Ok(self.mapper.samples(frames))
    }
}

mod import;
pub use import::{import_bags, BagSource, ImportError, ImportOutcome};

#[cfg(feature = "realsense")]
pub use live::*;

/// The SDK side: live cameras as frame sources, runtime report.
#[cfg(feature = "realsense")]
mod live;

#[cfg(test)]
mod tests {
    use super::*;
    use sensorbox_realsense::{Confidence, RuntimeVersion, StreamDescription};

    fn description() -> CameraDescription {
        let k = sensorbox_realsense::Intrinsics { width: 4, height: 2, fx: 3.5, fy: 3.25, ppx: 2.0, ppy: 1.0, model: "brown-conrady", coeffs: [0.1, 0.0, 0.0, 0.0, 0.0] };
        let (s, c) = (0.02f32.sin(), 0.02f32.cos());
        let color_ext = Extrinsics { rotation: [c, 0.0, -s, 0.0, 1.0, 0.0, s, 0.0, c], translation: [0.015, 0.0, 0.0] };
        CameraDescription {
            name: "Intel RealSense D435".into(),
            serial: "123".into(),
            firmware: "5.13.0.50".into(),
            usb_type: "3.2".into(),
            product_line: "D400".into(),
            product_id: "0B07".into(),
            streams: [StreamKind::Color, StreamKind::Depth]
                .map(|kind| StreamDescription { kind, format: Some(if kind == StreamKind::Color { sensorbox_realsense::PixelFormat::Rgb8 } else { sensorbox_realsense::PixelFormat::Z16 }), fps: 30, intrinsics: Some(k) })
                .to_vec(),
            depth_scale: Some(0.001),
            depth_to_color: Some(color_ext),
            extrinsics_from_depth: BTreeMap::from([(StreamKind::Color, color_ext)]),
            playback: None,
            runtime: RuntimeVersion { major: 2, minor: 53, patch: 1 },
        }
    }

    #[test]
    fn a_camera_writes_the_simulated_cameras_topics_and_its_own_calibration() {
        let d = description();
        let domains = BTreeMap::from([(StreamKind::Depth, ClockDomain::GlobalTime)]);
        let (mut m, desc) = FrameMapper::new("cam_a", DeviceKind::D435, Pose::IDENTITY, &d, &domains, HostClock::Replay { start_real_ns: 1_000, first_ts_ms: None });
        let topics: Vec<_> = desc.streams.iter().map(|(s, _)| s.topic.as_str()).collect();
        assert_eq!(topics, ["/cam_a/color/image_raw", "/cam_a/color/camera_info", "/cam_a/depth/image_rect_raw", "/cam_a/depth/camera_info", "/cam_a/metadata"]);
        assert_eq!(desc.streams[2].1.time_domain, TimeDomain::Host);
        assert_eq!(desc.streams[0].1.time_domain, TimeDomain::Device);
        assert_eq!(desc.info.depth_scale, Some(0.0010000000474974513));
        assert_eq!(desc.info.intrinsics["depth"].fx, 3.5);
        assert_eq!(desc.info.details["usb_type"], "3.2");
        // The colour optical frame is where the extrinsics put it: a depth-frame point p is
        // R p + t in colour coordinates, so colour-frame point q is at depth_from_color(q).
        let color = desc.frames.iter().find(|f| f.child == "cam_a_color_optical_frame").unwrap().pose;
        let depth = desc.frames.iter().find(|f| f.child == "cam_a_depth_optical_frame").unwrap().pose;
        let p_depth = Vec3::new(0.3, -0.2, 2.0);
        let e = d.depth_to_color.unwrap();
        let r = e.rotation_rows();
        let q = Vec3::new(
            (0..3).map(|k| r[0][k] * p_depth.to_array()[k]).sum::<f64>() + e.translation[0] as f64,
            (0..3).map(|k| r[1][k] * p_depth.to_array()[k]).sum::<f64>() + e.translation[1] as f64,
            (0..3).map(|k| r[2][k] * p_depth.to_array()[k]).sum::<f64>() + e.translation[2] as f64,
        );
        let via_color = color.transform_point(q);
        let via_depth = depth.transform_point(p_depth);
        assert!((via_color - via_depth).norm() < 1e-6, "{via_color:?} vs {via_depth:?}");

        // A frame: image, camera_info and metadata, the frame number as sequence, the time of
        // arrival as host time, the pixels shared (not copied) with the sample.
        let data = FrameBuf::from(vec![7u8; 16]);
        let v = VideoFrame {
            stream: StreamKind::Depth,
            frame_number: 42,
            timestamp_ms: 1_700_000_000_033.5,
            domain: ClockDomain::GlobalTime,
            metadata: FrameMetadata { time_of_arrival_ms: Some(1_700_000_000_040), sensor_timestamp_us: Some(99), ..Default::default() },
            width: 4,
            height: 2,
            stride: 8,
            format: sensorbox_realsense::PixelFormat::Z16,
            data: data.clone(),
        };
        let out = m.samples(vec![Frame::Video(v)]);
        assert_eq!(out.len(), 3);
        assert!(out[..2].iter().all(|s| s.seq == 42) && out[2].seq == 1);
        assert_eq!(out[0].device_time, DeviceTime { domain: TimeDomain::Host, ns: 1_700_000_000_033_500_000 });
        assert_eq!(out[0].host_time.real_ns, 1_700_000_000_040_000_000);
        match &out[0].payload {
            Payload::Image(img) => assert!(FrameBuf::ptr_eq(&img.data, &data) && img.step == 8 && img.format == PixelFormat::Z16),
            p => panic!("{p:?}"),
        }
        match &out[2].payload {
            Payload::Diagnostic(d) => {
                assert!(d.values.contains(&("sensor_timestamp_us".into(), "99".into())));
                assert!(d.values.contains(&("timestamp_domain".into(), "global-time".into())));
            }
            p => panic!("{p:?}"),
        }
        // A frame of a stream not declared is left out and counted.
        let mut ir = match &out[0].payload { Payload::Image(_) => VideoFrame { stream: StreamKind::Infrared(1), frame_number: 1, timestamp_ms: 0.0, domain: ClockDomain::HardwareClock, metadata: FrameMetadata::default(), width: 4, height: 2, stride: 4, format: sensorbox_realsense::PixelFormat::Y8, data: FrameBuf::from(vec![0u8; 8]) }, _ => unreachable!() };
        ir.frame_number = 2;
        assert!(m.samples(vec![Frame::Video(ir)]).is_empty());
        assert_eq!(m.rejected, 1);
    }

    #[test]
    fn pose_goes_to_odometry_with_confidence_in_the_covariance() {
        let mut d = description();
        d.streams = vec![StreamDescription { kind: StreamKind::Pose, format: None, fps: 200, intrinsics: None }];
        d.depth_to_color = None;
        d.extrinsics_from_depth.clear();
        let (mut m, desc) = FrameMapper::new("t265", DeviceKind::T265, Pose::IDENTITY, &d, &BTreeMap::new(), HostClock::Replay { start_real_ns: 5_000_000_000, first_ts_ms: None });
        assert_eq!(desc.streams.len(), 1);
        assert_eq!(desc.streams[0].0.topic, "/t265/odom/sample");
        assert_eq!(desc.frames[0].child, "t265_pose_frame");
        let a = std::f32::consts::FRAC_PI_2;
        let p = PoseSample {
            frame_number: 7,
            timestamp_ms: 1000.0,
            domain: ClockDomain::HardwareClock,
            metadata: FrameMetadata::default(),
            // SDK axes (x right, y up, z back): yawed 90° left about up, moving forward (-z).
            translation: [1.0, 2.0, 3.0],
            velocity: [0.0, 0.0, -1.0],
            acceleration: [0.0; 3],
            rotation: [0.0, (a / 2.0).sin(), 0.0, (a / 2.0).cos()],
            angular_velocity: [0.0, 0.5, 0.0],
            angular_acceleration: [0.0; 3],
            tracker: Confidence::High,
            mapper: Confidence::Low,
        };
        let mut second = p.clone();
        second.frame_number = 8;
        second.timestamp_ms = 1005.0;
        let out = m.samples(vec![Frame::Pose(p), Frame::Pose(second)]);
        assert_eq!(out[0].host_time.real_ns, 5_000_000_000);
        assert_eq!(out[1].host_time.real_ns, 5_005_000_000);
        assert_eq!(out[0].device_time, DeviceTime { domain: TimeDomain::Device, ns: 1_000_000_000 });
        let Payload::Odometry(o) = &out[0].payload else { panic!() };
        // In ROS axes (x forward, y left, z up): (-z, -x, y).
        assert_eq!(o.position, Vec3::new(-3.0, -1.0, 2.0));
        assert!((o.orientation.to_euler().2 - std::f64::consts::FRAC_PI_2).abs() < 1e-6, "a yaw about up: {:?}", o.orientation.to_euler());
        // Yawed by 90°: odometry-frame +x (forward) velocity is -y in the pose frame.
        assert!((o.linear_velocity - Vec3::new(0.0, -1.0, 0.0)).norm() < 1e-6, "{:?}", o.linear_velocity);
        assert!((o.angular_velocity - Vec3::new(0.0, 0.0, 0.5)).norm() < 1e-6, "yaw rate about up: {:?}", o.angular_velocity);
        assert_eq!(o.pose_cov[0], 1.0); // min(high, low) = low: 0.01 * 10^2
        assert_eq!(o.twist_cov[0], 0.0001);
    }

    #[test]
    fn quaternions_from_matrices_round_trip() {
        for q in [Quat::from_euler(0.1, -0.4, 2.9), Quat::from_euler(3.0, 0.0, 0.0), Quat::from_euler(0.0, 3.1, 0.0), Quat::from_euler(0.0, 0.0, -3.1)] {
            let back = quat_from_rows(q.to_matrix());
            assert!(back.dot(q).abs() > 1.0 - 1e-9, "{q:?} vs {back:?}");
        }
    }
}
