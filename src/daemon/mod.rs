//! The acquisition daemon: one producer thread per device, bounded queues, writer threads,
//! the session lifecycle and the control socket.

pub mod control;
pub mod console;
pub mod core;
pub mod device;
pub mod events;
#[cfg(feature = "foxglove")]
pub mod foxglove;
pub mod notify;
pub mod pipeline;
pub mod service;
pub mod simdev;
pub mod tap;
