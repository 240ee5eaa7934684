//! The recording session format: a folder with `session.toml` and one MCAP file per device,
//! written by the recorder, read (finished or crashed) by `scan` (the tolerant MCAP reader),
//! reported on by `inspect`, repaired by `recover`; `import_ros` makes one from ROS 1 bags.
//! It knows nothing of the pipeline that fills it (see `docs/session-format.md`).

pub mod import_ros;
pub mod inspect;
pub mod manifest;
pub mod offline;
pub mod recording;
pub mod recover;
pub mod ros2;
pub mod scan;
pub mod topics;
pub mod writer;
