//! The recording session format: a folder with `session.toml` and one MCAP file per device.
//! It knows nothing of the pipeline that fills it (see `docs/session-format.md`).

pub mod manifest;
pub mod recording;
pub mod ros2;
pub mod writer;
