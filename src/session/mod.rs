//! The recording session format: a folder with `session.toml` and one MCAP file per device,
//! written by the recorder, read (finished or crashed) by `inspect`, repaired by `recover`.
//! It knows nothing of the pipeline that fills it (see `docs/session-format.md`).

pub mod inspect;
pub mod manifest;
pub mod recording;
pub mod recover;
pub mod ros2;
pub mod writer;
