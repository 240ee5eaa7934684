//! A RealSense camera streaming: a live D435 or T265 opened by serial, or a `.bag` recording
//! played back through the SDK with real-time pacing off. Both yield the same frames and the
//! same description, through one conversion (`convert`).

use std::collections::{BTreeMap, HashSet};
use std::ffi::CString;
use std::path::Path;
use std::ptr::NonNull;
use std::time::{Duration, Instant};

use realsense_rust::config::Config;
use realsense_rust::context::Context;
use realsense_rust::device::Device;
use realsense_rust::kind::{Rs2CameraInfo, Rs2Format, Rs2Option, Rs2ProductLine, Rs2StreamKind};
use realsense_rust::pipeline::{ActivePipeline, InactivePipeline, PipelineProfile};
use realsense_sys as sys;
use tracing::{info, warn};

use super::{convert, new_context, runtime_version, take_error, RsError};
use crate::drops::{FrameGapCounter, FrameOrder};
use crate::description::{CameraDescription, StreamDescription};
use crate::frame::{Frame, StreamKind};
use crate::settings::{D435Settings, T265Settings};
use crate::time::RuntimeVersion;

/// The playback pipeline, built through the C API: realsense-rust 1.3.0 has no wrapper for
/// `rs2_playback_device_set_real_time`, and its `Device`/pipeline pointers are crate-private,
/// so the pipeline is started here and its profile and frames are handed to realsense-rust's
/// own types (`PipelineProfile::try_from`, `CompositeFrame::from`) for the common conversion.
struct Playback {
    ctx: NonNull<sys::rs2_context>,
    pipe: NonNull<sys::rs2_pipeline>,
    device: NonNull<sys::rs2_device>,
}

// SAFETY: librealsense objects may be used from any thread; this one is used by one at a time.
unsafe impl Send for Playback {}

impl Drop for Playback {
    fn drop(&mut self) {
        // SAFETY: the pointers were created by `Playback::start` and are released once, here.
        unsafe {
            let mut err = std::ptr::null_mut();
            sys::rs2_pipeline_stop(self.pipe.as_ptr(), &mut err);
            let _ = take_error(err);
            sys::rs2_delete_device(self.device.as_ptr());
            sys::rs2_delete_pipeline(self.pipe.as_ptr());
            sys::rs2_delete_context(self.ctx.as_ptr());
        }
    }
}

/// Calls a librealsense function that reports through `rs2_error**`.
macro_rules! rs2 {
    ($what:expr, $f:ident($($arg:expr),*)) => {{
        let mut err = std::ptr::null_mut();
        let r = sys::$f($($arg,)* &mut err);
        match take_error(err) {
            Some(e) => Err(format!("{}: {e}", $what)),
            None => Ok(r),
        }
    }};
}

impl Playback {
    fn start(path: &Path) -> Result<(Playback, PipelineProfile), String> {
        super::shim::ensure_linked();
        let cpath = CString::new(path.as_os_str().as_encoded_bytes()).map_err(|_| "the path contains a NUL byte".to_string())?;
        // SAFETY: each call gets valid pointers created just before; every object is owned by
        // `Playback` (or freed here on error) and released once.
        unsafe {
            let ctx = rs2!("creating a context", rs2_create_context(sys::RS2_API_VERSION as i32))?;
            let ctx = NonNull::new(ctx).ok_or("rs2_create_context returned null")?;
            let cfg = match rs2!("creating a config", rs2_create_config()) {
                Ok(c) if !c.is_null() => c,
                Ok(_) | Err(_) => {
                    sys::rs2_delete_context(ctx.as_ptr());
                    return Err("rs2_create_config failed".into());
                }
            };
            // Once `Playback` exists it owns the context (and frees it if a later step fails).
            let owned = std::cell::Cell::new(false);
            let result = (|| {
                rs2!("opening the file", rs2_config_enable_device_from_file_repeat_option(cfg, cpath.as_ptr(), 0))?;
                let pipe = rs2!("creating a pipeline", rs2_create_pipeline(ctx.as_ptr()))?;
                let pipe = NonNull::new(pipe).ok_or("rs2_create_pipeline returned null")?;
                let profile = match rs2!("starting playback", rs2_pipeline_start_with_config(pipe.as_ptr(), cfg)) {
                    Ok(p) if !p.is_null() => p,
                    other => {
                        sys::rs2_delete_pipeline(pipe.as_ptr());
                        return Err(other.err().unwrap_or_else(|| "rs2_pipeline_start_with_config returned null".into()));
                    }
                };
                let device = rs2!("getting the playback device", rs2_pipeline_profile_get_device(profile)).and_then(|d| NonNull::new(d).ok_or("no device".into()));
                let device = match device {
                    Ok(d) => d,
                    Err(e) => {
                        sys::rs2_delete_pipeline_profile(profile);
                        sys::rs2_delete_pipeline(pipe.as_ptr());
                        return Err(e);
                    }
                };
                let playback = Playback { ctx, pipe, device };
                owned.set(true);
                // Pacing off: the playback thread delivers frames as fast as they are taken.
                rs2!("turning real-time playback off", rs2_playback_device_set_real_time(device.as_ptr(), 0))?;
                let profile = PipelineProfile::try_from(NonNull::new(profile).expect("checked non-null")).map_err(|e| e.to_string())?;
                Ok((playback, profile))
            })();
            sys::rs2_delete_config(cfg);
            if result.is_err() && !owned.get() {
                sys::rs2_delete_context(ctx.as_ptr());
            }
            result
        }
    }

    /// The next frame set, or `None` after `timeout`.
    fn wait(&mut self, timeout: Duration) -> Result<Option<realsense_rust::frame::CompositeFrame>, String> {
        let mut frame = std::ptr::null_mut();
        // SAFETY: `pipe` is a started pipeline; a returned frame is owned by the CompositeFrame.
        let got = unsafe { rs2!("waiting for frames", rs2_pipeline_try_wait_for_frames(self.pipe.as_ptr(), &mut frame, timeout.as_millis() as u32))? };
        Ok((got != 0).then(|| NonNull::new(frame)).flatten().map(realsense_rust::frame::CompositeFrame::from))
    }

    fn stopped(&self) -> bool {
        // SAFETY: `device` is the playback device of the running pipeline.
        unsafe { rs2!("reading the playback status", rs2_playback_device_get_current_status(self.device.as_ptr())) }
            .map(|s| s == sys::rs2_playback_status_RS2_PLAYBACK_STATUS_STOPPED)
            .unwrap_or(true)
    }
}

enum Pipe {
    Live { ctx: Context, pipeline: ActivePipeline, serial: String },
    Bag(Playback),
}

/// An open, streaming camera.
pub struct Camera {
    pipe: Pipe,
    description: CameraDescription,
    gaps: BTreeMap<StreamKind, FrameGapCounter>,
    last_frames: Instant,
}

fn cstr_info(d: &Device, k: Rs2CameraInfo) -> String {
    d.info(k).map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Finds a connected camera of `product` (by serial, or the only one).
fn find_device(ctx: &Context, product: Rs2ProductLine, label: &'static str, serial: Option<&str>) -> Result<Device, RsError> {
    let devices = ctx.query_devices(HashSet::from([product]));
    let found: Vec<Device> = devices.into_iter().filter(|d| serial.is_none_or(|s| cstr_info(d, Rs2CameraInfo::SerialNumber) == s)).collect();
    match (found.len(), serial) {
        (0, Some(s)) => Err(RsError::NotConnected { product: label, serial: s.to_string() }),
        (0, None) => Err(RsError::NoneConnected(label)),
        (n, None) if n > 1 => Err(RsError::Settings(format!("{n} {label} cameras are connected: give each one's serial in the config"))),
        _ => Ok(found.into_iter().next().expect("one device")),
    }
}

/// Sets `option` on every sensor of `device` that has it writable; an error names the sensor.
fn set_option(device: &Device, option: Rs2Option, value: f32) -> Result<usize, RsError> {
    let mut set = 0;
    for mut sensor in device.sensors() {
        if !sensor.supports_option(option) || sensor.is_option_read_only(option) {
            continue;
        }
        let name = sensor.info(Rs2CameraInfo::Name).map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        sensor.set_option(option, value).map_err(|e| RsError::Option { sensor: name, option: option.to_str(), value, reason: e.to_string() })?;
        set += 1;
    }
    if set == 0 {
        warn!(option = option.to_str(), "no sensor of the camera has this option writable; left as it is");
    }
    Ok(set)
}

fn bool_opt(v: bool) -> f32 {
    if v {
        1.0
    } else {
        0.0
    }
}

fn describe(profile: &PipelineProfile, playback: Option<&Path>, runtime: RuntimeVersion) -> CameraDescription {
    let d = profile.device();
    let mut streams = Vec::new();
    let mut depth_profile = None;
    for p in profile.streams() {
        let Some(kind) = convert::stream_kind(p) else { continue };
        let format = convert::pixel_format(p.format());
        let intrinsics = if kind == StreamKind::Pose { None } else { p.intrinsics().ok().map(|k| convert::intrinsics(&k)) };
        if kind == StreamKind::Depth {
            depth_profile = Some(p);
        }
        streams.push(StreamDescription { kind, format, fps: p.framerate().max(0) as u32, intrinsics });
    }
    streams.sort_by_key(|s| s.kind);
    let mut extrinsics_from_depth = BTreeMap::new();
    if let Some(dp) = depth_profile {
        for p in profile.streams() {
            let Some(kind) = convert::stream_kind(p) else { continue };
            if kind == StreamKind::Depth {
                continue;
            }
            if let Ok(e) = dp.extrinsics(p) {
                extrinsics_from_depth.insert(kind, convert::extrinsics(&e));
            }
        }
    }
    let depth_scale = d.sensors().iter().find_map(|s| s.supports_option(Rs2Option::DepthUnits).then(|| s.get_option(Rs2Option::DepthUnits)).flatten());
    CameraDescription {
        name: cstr_info(d, Rs2CameraInfo::Name),
        serial: cstr_info(d, Rs2CameraInfo::SerialNumber),
        firmware: cstr_info(d, Rs2CameraInfo::FirmwareVersion),
        usb_type: cstr_info(d, Rs2CameraInfo::UsbTypeDescriptor),
        product_line: cstr_info(d, Rs2CameraInfo::ProductLine),
        product_id: cstr_info(d, Rs2CameraInfo::ProductId),
        depth_to_color: extrinsics_from_depth.get(&StreamKind::Color).copied(),
        extrinsics_from_depth,
        streams,
        depth_scale,
        playback: playback.map(Path::to_path_buf),
        runtime,
    }
}

fn log_opened(d: &CameraDescription) {
    info!(serial = d.serial, name = d.name, firmware = d.firmware, usb = d.usb_type, playback = ?d.playback, "RealSense camera open");
    if d.is_usb2() && d.playback.is_none() {
        warn!(serial = d.serial, usb = d.usb_type, "camera is on a USB 2 link: librealsense limits it to low resolutions and rates; use a USB 3 port and cable");
    }
}

impl Camera {
    /// Opens a D435 by serial (or the only one connected) with `settings`.
    pub fn open_d435(serial: Option<&str>, settings: &D435Settings) -> Result<Camera, RsError> {
        settings.check().map_err(RsError::Settings)?;
        let runtime = runtime_version()?;
        let ctx = new_context()?;
        let device = find_device(&ctx, Rs2ProductLine::D400, "D400", serial)?;
        let serial = cstr_info(&device, Rs2CameraInfo::SerialNumber);
        // Options before streaming: inter-camera sync in particular only applies at start.
        if let Some(v) = settings.global_time {
            set_option(&device, Rs2Option::GlobalTimeEnabled, bool_opt(v))?;
        }
        if let Some(v) = settings.emitter {
            set_option(&device, Rs2Option::EmitterEnabled, bool_opt(v))?;
        }
        if let Some(v) = settings.laser_power {
            set_option(&device, Rs2Option::LaserPower, v)?;
        }
        if let Some(v) = settings.auto_exposure {
            set_option(&device, Rs2Option::EnableAutoExposure, bool_opt(v))?;
        }
        if let Some(v) = settings.inter_cam_sync_mode {
            set_option(&device, Rs2Option::InterCamSyncMode, v as f32)?;
        }
        let (w, h, fps) = (settings.width as usize, settings.height as usize, settings.fps as usize);
        let mut cfg = Config::new();
        let cserial = CString::new(serial.clone()).map_err(|_| RsError::Settings("serial contains a NUL byte".into()))?;
        cfg.enable_device_from_serial(&cserial).map_err(RsError::sdk)?;
        cfg.disable_all_streams().map_err(RsError::sdk)?;
        if settings.color {
            cfg.enable_stream(Rs2StreamKind::Color, None, w, h, Rs2Format::Rgb8, fps).map_err(RsError::sdk)?;
        }
        if settings.depth {
            cfg.enable_stream(Rs2StreamKind::Depth, None, w, h, Rs2Format::Z16, fps).map_err(RsError::sdk)?;
        }
        if settings.infrared {
            for i in [1, 2] {
                cfg.enable_stream(Rs2StreamKind::Infrared, Some(i), w, h, Rs2Format::Y8, fps).map_err(RsError::sdk)?;
            }
        }
        drop(device);
        Self::start_live(ctx, cfg, serial, runtime)
    }

    /// Opens a T265 by serial (or the only one); a runtime without T265 support is an error.
    pub fn open_t265(serial: Option<&str>, settings: &T265Settings) -> Result<Camera, RsError> {
        let runtime = runtime_version()?;
        if !runtime.t265_supported() {
            return Err(RsError::T265Unsupported(runtime));
        }
        let ctx = new_context()?;
        let device = find_device(&ctx, Rs2ProductLine::T200, "T265", serial)?;
        let serial = cstr_info(&device, Rs2CameraInfo::SerialNumber);
        for (opt, v) in [(Rs2Option::EnableMapping, settings.mapping), (Rs2Option::EnableRelocalization, settings.relocalization), (Rs2Option::EnablePoseJumping, settings.pose_jumping)] {
            if let Some(v) = v {
                set_option(&device, opt, bool_opt(v))?;
            }
        }
        let mut cfg = Config::new();
        let cserial = CString::new(serial.clone()).map_err(|_| RsError::Settings("serial contains a NUL byte".into()))?;
        cfg.enable_device_from_serial(&cserial).map_err(RsError::sdk)?;
        cfg.disable_all_streams().map_err(RsError::sdk)?;
        cfg.enable_stream(Rs2StreamKind::Pose, None, 0, 0, Rs2Format::_6Dof, 200).map_err(RsError::sdk)?;
        if settings.fisheye {
            for i in [1, 2] {
                cfg.enable_stream(Rs2StreamKind::Fisheye, Some(i), 848, 800, Rs2Format::Y8, 30).map_err(RsError::sdk)?;
            }
        }
        drop(device);
        Self::start_live(ctx, cfg, serial, runtime)
    }

    fn start_live(ctx: Context, cfg: Config, serial: String, runtime: RuntimeVersion) -> Result<Camera, RsError> {
        let pipeline = InactivePipeline::try_from(&ctx).map_err(RsError::sdk)?.start(Some(cfg)).map_err(RsError::sdk)?;
        let description = describe(pipeline.profile(), None, runtime);
        log_opened(&description);
        Ok(Camera { pipe: Pipe::Live { ctx, pipeline, serial }, description, gaps: BTreeMap::new(), last_frames: Instant::now() })
    }

    /// Plays a librealsense `.bag` recording (one camera) as fast as frames are taken.
    pub fn open_bag(path: &Path) -> Result<Camera, RsError> {
        let runtime = runtime_version()?;
        let bag_err = |reason: String| RsError::Bag { path: path.display().to_string(), reason };
        if !path.is_file() {
            return Err(bag_err("no such file".into()));
        }
        let (playback, profile) = Playback::start(path).map_err(bag_err)?;
        let description = describe(&profile, Some(path), runtime);
        log_opened(&description);
        Ok(Camera { pipe: Pipe::Bag(playback), description, gaps: BTreeMap::new(), last_frames: Instant::now() })
    }

    pub fn description(&self) -> &CameraDescription {
        &self.description
    }

    /// Frame-number bookkeeping per stream since the camera opened.
    pub fn gaps(&self) -> &BTreeMap<StreamKind, FrameGapCounter> {
        &self.gaps
    }

    /// The next frame set's new frames (re-delivered frames left out), waiting at most
    /// `timeout`. A live camera that stopped delivering and is no longer enumerated is
    /// [`RsError::Lost`]; a played-back file at its end is [`RsError::EndOfFile`].
    pub fn next(&mut self, timeout: Duration) -> Result<Vec<Frame>, RsError> {
        let set = match &mut self.pipe {
            Pipe::Live { ctx, pipeline, serial } => match pipeline.wait(Some(timeout)) {
                Ok(set) => set,
                Err(e) => {
                    let seconds = self.last_frames.elapsed().as_secs_f64();
                    let present = ctx.query_devices(HashSet::new()).iter().any(|d| cstr_info(d, Rs2CameraInfo::SerialNumber) == *serial);
                    return Err(if present {
                        tracing::debug!("{e}");
                        RsError::Timeout(seconds)
                    } else {
                        RsError::Lost { serial: serial.clone(), seconds }
                    });
                }
            },
            Pipe::Bag(p) => {
                // Short waits, so the end of the file is noticed at once rather than after a
                // whole `timeout` (the playback device stops after its last frame).
                let t0 = Instant::now();
                loop {
                    match p.wait(timeout.min(Duration::from_millis(20))).map_err(RsError::Sdk)? {
                        Some(set) => break set,
                        None if p.stopped() => return Err(RsError::EndOfFile),
                        None if t0.elapsed() >= timeout => return Err(RsError::Timeout(self.last_frames.elapsed().as_secs_f64())),
                        None => continue,
                    }
                }
            }
        };
        self.last_frames = Instant::now();
        let mut frames = convert::frames(&set);
        frames.retain(|f| self.gaps.entry(f.stream()).or_default().observe(f.frame_number()) != FrameOrder::Repeat);
        Ok(frames)
    }
}
