//! Intel RealSense driver for the sensor box: three D435 depth cameras and the T265 tracking
//! camera, through `realsense-rust` 1.3.0 (unmodified, from crates.io).
//!
//! The crate stands on its own and knows nothing of the sensorbox daemon. It has two layers:
//!
//! - always built, SDK-free and unit tested: the stream and option configuration
//!   ([`settings`]), frame-number gaps as drops ([`drops`]), timestamp domains ([`time`]), the
//!   per-frame metadata record and the plain frame structs frames are converted into
//!   ([`frame`]), and the T265 confidence → covariance mapping;
//! - always built too: librealsense `.bag` recordings decoded without the SDK ([`bag`]), from
//!   the messages of a ROS 1 bag reader into the same frames and description as the SDK's
//!   playback gives;
//! - behind the `sdk` cargo feature ([`sdk`]): the librealsense context with the
//!   `rs2_create_context` compatibility shim ([`sdk::shim`]) that lets the 2.56-compiled crate
//!   run on librealsense 2.53.1 (the last release that drives the T265), runtime version
//!   detection, device discovery and opening by serial, D435 and T265 configuration, and `.bag`
//!   playback with real-time pacing off.

pub mod bag;
pub mod description;
pub mod drops;
pub mod frame;
pub mod settings;
pub mod time;

#[cfg(feature = "sdk")]
pub mod sdk;

pub use description::{CameraDescription, StreamDescription};
pub use drops::{FrameGapCounter, FrameOrder};
pub use frame::{
    pose_covariance, Confidence, Extrinsics, Frame, FrameBuf, FrameMetadata, Intrinsics, PixelFormat, PoseSample, StreamKind, VideoFrame,
};
pub use settings::{D435Settings, T265Settings};
pub use time::{ClockDomain, RuntimeVersion};
