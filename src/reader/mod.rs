//! The reader stage: everything that works on a finished (or recovered, or truncated) session
//! without the daemon: resynchronisation and export, pose fusion, mapping. It reads sessions
//! through [`session::SessionReader`], shares trajectories through [`trajectory`] and loads the
//! box's poses and the origin of `w` through one loader, [`poses`].

pub mod align;
pub mod camera;
pub mod export;
pub mod export_files;
pub mod poses;
pub mod session;
pub mod sync;
pub mod trajectory;

/// One simulated session shared by the reader stage's tests (rendering is the cost): small
/// profile, 3 s at rest, frame drops raised to 5 % so that misses are many and countable. The
/// cameras stamp on their own clocks (`global_time = false`), so the tests exercise the
/// receive-time clock fit; host-clock stamps are tested in `sync` on synthetic frames.
#[cfg(test)]
pub(crate) mod test_session {
    use std::path::PathBuf;
    use std::sync::OnceLock;

    use crate::config::{BoxConfig, SimProfile};
    use crate::sim::run::{run, SimOptions};

    pub const SEED: u64 = 5;
    pub const DROP_PROBABILITY: f64 = 0.05;

    pub fn dir() -> PathBuf {
        static DIR: OnceLock<PathBuf> = OnceLock::new();
        DIR.get_or_init(|| {
            // Not a `TempDir` in the static: statics are never dropped, so every run left its
            // session in /tmp. One folder per test binary (named by its path), replaced by the
            // next run of that binary, so at most one copy stays.
            use std::hash::{Hash, Hasher};
            let mut h = std::collections::hash_map::DefaultHasher::new();
            std::env::current_exe().unwrap().hash(&mut h);
            let tmp = std::env::temp_dir().join(format!("sensorbox-reader-tests-{:016x}", h.finish()));
            let _ = std::fs::remove_dir_all(&tmp);
            std::fs::create_dir_all(&tmp).unwrap();
            let mut config = BoxConfig::simulated();
            config.sim.profile = SimProfile::Small;
            config.sim.seed = SEED;
            config.sim.frame_drop_probability = DROP_PROBABILITY;
            for d in config.devices.iter_mut().filter(|d| d.kind == crate::config::DeviceKind::SimD435) {
                d.d435 = Some(sensorbox_realsense::D435Settings { global_time: Some(false), ..Default::default() });
            }
            let out = run(&SimOptions { out_root: tmp, name: "reader-tests".into(), duration: Some(3.0), config }).unwrap();
            out.session_dir
        })
        .clone()
    }
}
