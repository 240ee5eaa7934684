//! What a camera is once open: identity, streams, calibration. Plain data, filled in by the
//! `sdk` module from a live camera or a played-back recording.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::frame::{Extrinsics, Intrinsics, PixelFormat, StreamKind};
use crate::time::RuntimeVersion;

/// One stream as the pipeline runs it.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamDescription {
    pub kind: StreamKind,
    /// `None` for a stream the box does not record the pixels of (pose) or a format it does not
    /// know (then its frames are left out).
    pub format: Option<PixelFormat>,
    pub fps: u32,
    pub intrinsics: Option<Intrinsics>,
}

/// What a camera is, once open: identity, streams, calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraDescription {
    pub name: String,
    pub serial: String,
    pub firmware: String,
    /// USB type descriptor (`3.2`, `2.1`); empty when the device does not say.
    pub usb_type: String,
    pub product_line: String,
    pub product_id: String,
    pub streams: Vec<StreamDescription>,
    /// Metres per depth unit (`depth_units` of the stereo sensor).
    pub depth_scale: Option<f32>,
    /// Depth → colour (`p_color = R p_depth + t`).
    pub depth_to_color: Option<Extrinsics>,
    /// Depth → each other stream, for the stream frames.
    pub extrinsics_from_depth: BTreeMap<StreamKind, Extrinsics>,
    /// The `.bag` file, when played back.
    pub playback: Option<PathBuf>,
    pub runtime: RuntimeVersion,
}

impl CameraDescription {
    /// A camera on a USB 2 link: librealsense limits it to low resolutions and rates.
    pub fn is_usb2(&self) -> bool {
        self.usb_type.starts_with("2.")
    }
    pub fn stream(&self, kind: StreamKind) -> Option<&StreamDescription> {
        self.streams.iter().find(|s| s.kind == kind)
    }
}

