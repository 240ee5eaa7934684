//! The reader stage: everything that works on a finished (or recovered, or truncated) session
//! without the daemon: resynchronisation and export, pose fusion, mapping. It reads sessions
//! through [`session::SessionReader`] and shares trajectories through [`trajectory`].

pub mod camera;
pub mod session;
pub mod trajectory;
