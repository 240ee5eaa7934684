//! The acquisition daemon: one producer thread per device, bounded queues, writer threads,
//! the session lifecycle and the control socket.

pub mod device;
pub mod simdev;
