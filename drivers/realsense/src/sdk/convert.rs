//! realsense-rust frames and profiles into the crate's plain structs. Live cameras deliver
//! `CompositeFrame`s (`frames`), bag playback single frames from its sensors' callbacks
//! (`frame`); both end in the same `video` and `pose` conversions.

use std::ptr::NonNull;

use realsense_rust::base::{Rs2Extrinsics, Rs2Intrinsics};
use realsense_rust::frame::{
    ColorFrame, CompositeFrame, DepthFrame, FisheyeFrame, FrameEx, ImageFrame, InfraredFrame, PoseFrame,
};
use realsense_rust::kind::{Rs2DistortionModel, Rs2Format, Rs2FrameMetadata, Rs2StreamKind, Rs2TimestampDomain};
use realsense_rust::stream_profile::StreamProfile;
use realsense_sys as sys;

use crate::frame::{Confidence, Extrinsics, Frame, FrameBuf, FrameMetadata, Intrinsics, PixelFormat, PoseSample, StreamKind, VideoFrame};
use crate::time::ClockDomain;

pub(crate) fn domain(d: Rs2TimestampDomain) -> ClockDomain {
    match d {
        Rs2TimestampDomain::HardwareClock => ClockDomain::HardwareClock,
        Rs2TimestampDomain::SystemTime => ClockDomain::SystemTime,
        Rs2TimestampDomain::GlobalTime => ClockDomain::GlobalTime,
    }
}

pub(crate) fn pixel_format(f: Rs2Format) -> Option<PixelFormat> {
    match f {
        Rs2Format::Rgb8 => Some(PixelFormat::Rgb8),
        Rs2Format::Z16 => Some(PixelFormat::Z16),
        Rs2Format::Y8 => Some(PixelFormat::Y8),
        _ => None,
    }
}

pub(crate) fn stream_kind(p: &StreamProfile) -> Option<StreamKind> {
    let index = p.index().min(255) as u8;
    Some(match p.kind() {
        Rs2StreamKind::Color => StreamKind::Color,
        Rs2StreamKind::Depth => StreamKind::Depth,
        Rs2StreamKind::Infrared => StreamKind::Infrared(index.max(1)),
        Rs2StreamKind::Fisheye => StreamKind::Fisheye(index.max(1)),
        Rs2StreamKind::Pose => StreamKind::Pose,
        _ => return None,
    })
}

pub(crate) fn intrinsics(k: &Rs2Intrinsics) -> Intrinsics {
    let d = k.distortion();
    let model = match d.model {
        Rs2DistortionModel::None => "none",
        Rs2DistortionModel::BrownConrady => "brown-conrady",
        Rs2DistortionModel::BrownConradyModified => "modified-brown-conrady",
        Rs2DistortionModel::BrownConradyInverse => "inverse-brown-conrady",
        Rs2DistortionModel::FThetaFisheye => "ftheta",
        Rs2DistortionModel::KannalaBrandt => "kannala-brandt4",
    };
    Intrinsics { width: k.width() as u32, height: k.height() as u32, fx: k.fx(), fy: k.fy(), ppx: k.ppx(), ppy: k.ppy(), model, coeffs: d.coeffs }
}

pub(crate) fn extrinsics(e: &Rs2Extrinsics) -> Extrinsics {
    Extrinsics { rotation: e.rotation(), translation: e.translation() }
}

fn metadata(f: &impl FrameEx) -> FrameMetadata {
    let m = |k| f.metadata(k);
    FrameMetadata {
        frame_timestamp_us: m(Rs2FrameMetadata::FrameTimestamp),
        sensor_timestamp_us: m(Rs2FrameMetadata::SensorTimestamp),
        time_of_arrival_ms: m(Rs2FrameMetadata::TimeOfArrival),
        backend_timestamp_ms: m(Rs2FrameMetadata::BackendTimestamp),
        exposure_us: m(Rs2FrameMetadata::ActualExposure),
        gain: m(Rs2FrameMetadata::GainLevel),
        laser_power: m(Rs2FrameMetadata::FrameLaserPower),
        emitter_mode: m(Rs2FrameMetadata::FrameEmitterMode),
        actual_fps: m(Rs2FrameMetadata::ActualFps),
        frame_counter: m(Rs2FrameMetadata::FrameCounter),
    }
}

/// The one copy out of the SDK: the frame's pixels into a shared buffer with room in front for
/// the recorder's message header (so the recorder does not copy them again).
fn video<K>(f: &ImageFrame<K>) -> Option<VideoFrame>
where
    ImageFrame<K>: FrameEx,
{
    let profile = f.stream_profile();
    let stream = stream_kind(profile)?;
    let format = pixel_format(profile.format())?;
    let (width, height, stride) = (f.width() as u32, f.height() as u32, f.stride() as u32);
    let len = (stride as usize * height as usize).min(f.get_data_size());
    // SAFETY: librealsense guarantees `get_data_size` bytes at `get_data` while the frame lives;
    // `len` is at most that and the slice is copied before `f` is released.
    let data = FrameBuf::copy_from_slice(unsafe { std::slice::from_raw_parts(f.get_data() as *const _ as *const u8, len) });
    Some(VideoFrame {
        stream,
        frame_number: f.frame_number(),
        timestamp_ms: f.timestamp(),
        domain: domain(f.timestamp_domain()),
        metadata: metadata(f),
        width,
        height,
        stride,
        format,
        data,
    })
}

/// The pose, read through the C API: realsense-rust 1.3.0's `PoseFrame::mapper_confidence`
/// returns the *tracker* confidence (it reads `tracker_confidence` in both getters), and both
/// getters panic on a value outside 0..=3, which a corrupt recording can hold.
fn pose(f: PoseFrame) -> Option<PoseSample> {
    let (frame_number, timestamp_ms, domain, metadata) = (f.frame_number(), f.timestamp(), domain(f.timestamp_domain()), metadata(&f));
    // SAFETY: the frame is ours (taken out of `f`), read once and released once.
    let data = unsafe {
        let raw = f.get_owned_raw();
        let mut pose = std::mem::zeroed::<sys::rs2_pose>();
        let mut err = std::ptr::null_mut();
        sys::rs2_pose_frame_get_pose_data(raw.as_ptr(), &mut pose, &mut err);
        let failed = super::take_error(err);
        sys::rs2_release_frame(raw.as_ptr());
        if let Some(e) = failed {
            tracing::warn!("pose frame {frame_number}: {e}");
            return None;
        }
        pose
    };
    let level = |v: u32| (v <= 3).then(|| Confidence::from_level(v));
    let v3 = |v: sys::rs2_vector| [v.x, v.y, v.z];
    let q = data.rotation;
    Some(PoseSample {
        frame_number,
        timestamp_ms,
        domain,
        metadata,
        translation: v3(data.translation),
        velocity: v3(data.velocity),
        acceleration: v3(data.acceleration),
        rotation: [q.x, q.y, q.z, q.w],
        angular_velocity: v3(data.angular_velocity),
        angular_acceleration: v3(data.angular_acceleration),
        tracker: level(data.tracker_confidence)?,
        mapper: level(data.mapper_confidence)?,
    })
}

/// A typed frame that owns `ptr`; on failure `ptr` is released here (`try_from` leaves it ours).
fn typed<F>(ptr: NonNull<sys::rs2_frame>) -> Option<F>
where
    F: TryFrom<NonNull<sys::rs2_frame>>,
    F::Error: std::fmt::Display,
{
    match F::try_from(ptr) {
        Ok(f) => Some(f),
        Err(e) => {
            tracing::warn!("a played-back frame could not be read: {e}");
            // SAFETY: the frame is ours and was not taken by a wrapper.
            unsafe { sys::rs2_release_frame(ptr.as_ptr()) };
            None
        }
    }
}

/// One frame as a sensor callback hands it over (ours to release): converted, and released
/// before this returns, so no SDK frame outlives the callback (librealsense's frame pool is
/// small). `None` for a stream or format the box does not record.
pub(crate) fn frame(ptr: NonNull<sys::rs2_frame>) -> Option<Frame> {
    // SAFETY: a valid frame; its profile belongs to the frame and is only read here.
    let stream = unsafe {
        let mut err = std::ptr::null_mut();
        let profile = sys::rs2_get_frame_stream_profile(ptr.as_ptr(), &mut err);
        let (mut stream, mut format, mut index, mut uid, mut fps) = (0, 0, 0, 0, 0);
        if super::take_error(err).is_none() && !profile.is_null() {
            sys::rs2_get_stream_profile_data(profile, &mut stream, &mut format, &mut index, &mut uid, &mut fps, &mut err);
        }
        super::take_error(err).is_none().then_some(stream)
    };
    match stream {
        Some(sys::rs2_stream_RS2_STREAM_COLOR) => typed::<ColorFrame>(ptr).and_then(|f| video(&f)).map(Frame::Video),
        Some(sys::rs2_stream_RS2_STREAM_DEPTH) => typed::<DepthFrame>(ptr).and_then(|f| video(&f)).map(Frame::Video),
        Some(sys::rs2_stream_RS2_STREAM_INFRARED) => typed::<InfraredFrame>(ptr).and_then(|f| video(&f)).map(Frame::Video),
        Some(sys::rs2_stream_RS2_STREAM_FISHEYE) => typed::<FisheyeFrame>(ptr).and_then(|f| video(&f)).map(Frame::Video),
        Some(sys::rs2_stream_RS2_STREAM_POSE) => typed::<PoseFrame>(ptr).and_then(pose).map(Frame::Pose),
        _ => {
            // SAFETY: the frame is ours; nothing else refers to it.
            unsafe { sys::rs2_release_frame(ptr.as_ptr()) };
            None
        }
    }
}

/// Every frame of a frame set, in stream order (colour, depth, IR, fisheye, pose). Frames in a
/// format the box does not record are left out (`video` returns `None`).
pub(crate) fn frames(set: &CompositeFrame) -> Vec<Frame> {
    let mut out = Vec::with_capacity(set.count());
    out.extend(set.frames_of_type::<ColorFrame>().iter().filter_map(video).map(Frame::Video));
    out.extend(set.frames_of_type::<DepthFrame>().iter().filter_map(video).map(Frame::Video));
    out.extend(set.frames_of_type::<InfraredFrame>().iter().filter_map(video).map(Frame::Video));
    out.extend(set.frames_of_type::<FisheyeFrame>().iter().filter_map(video).map(Frame::Video));
    out.extend(set.frames_of_type::<PoseFrame>().into_iter().filter_map(pose).map(Frame::Pose));
    out
}
