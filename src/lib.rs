//! sensorbox: acquisition daemon and reader stage for a multi-view RGB-D agricultural sensor box.
//!
//! Layers, with dependencies pointing one way: `geom` and `sample` (the shared model) <- `session`
//! (the recording format, knows no pipeline) <- `sim` (the simulated box, writes through the
//! recorder) <- the CLI. Device drivers live in their own crates under `drivers/`.

pub mod geom;
pub mod disk;
pub mod sample;
pub mod session;
pub mod sim;
pub mod timefmt;
pub mod geodesy;
pub mod timesync;
pub mod config;
pub mod daemon;
pub mod ctl;
pub mod devices;
pub mod decode;
pub mod reader;
pub mod fusion;
pub mod mapping;
