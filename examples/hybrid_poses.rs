//! Which part of the fused pose error costs the map (simulated sessions, after `sensorbox fuse`):
//! `cargo run --example hybrid_poses -- SESSION_DIR MODE` rewrites SESSION_DIR/eif.mcap with the
//! fused trajectory where one part is replaced by the truth, then `sensorbox map` of it shows
//! what that part cost. Work on a copy (`cp -al SESSION COPY`: eif.mcap is replaced, not
//! edited). MODE: `position` (true position, fused orientation), `orientation` (fused position,
//! true orientation), `up` (fused, with the true height), `yaw` (fused, with the true heading).

use sensorbox::fusion::output::{write_mcap, Track, FUSED_TOPIC};
use sensorbox::geom::{Quat, Vec3};
use sensorbox::reader::poses::{load, PoseSource};
use sensorbox::reader::session::SessionReader;
use sensorbox::reader::trajectory::Trajectory;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (dir, mode) = (std::path::Path::new(&args[1]), args[2].as_str());
    let session = SessionReader::open(dir).expect("session");
    let fused = load(&session, PoseSource::Eif).expect("fused poses");
    let truth = load(&session, PoseSource::GroundTruth).expect("ground truth");
    let mut samples = Vec::new();
    for s in &fused.trajectory.samples {
        let Some(g) = truth.at(s.t_ns) else { continue };
        // The true position on the fused `w` (another origin), through geodetic coordinates.
        let (la, lo, h) = truth.origin.to_geodetic(g.translation);
        let p_true = fused.origin.to_enu(la, lo, h);
        let mut out = *s;
        let (fr, fp, _) = s.pose.rotation.to_euler();
        let (_, _, ty) = g.rotation.to_euler();
        match mode {
            "position" => out.pose.translation = p_true,
            "orientation" => out.pose.rotation = g.rotation,
            "up" => out.pose.translation = Vec3::new(s.pose.translation.x, s.pose.translation.y, p_true.z),
            "yaw" => out.pose.rotation = Quat::from_euler(fr, fp, ty),
            other => panic!("unknown mode {other}"),
        }
        samples.push(out);
    }
    let traj = Trajectory::from_samples(&fused.trajectory.frame, &fused.trajectory.child_frame, samples);
    let twist = vec![(Vec3::ZERO, [0.0; 9]); traj.samples.len()];
    // The causal track only: `map` then falls back from the smoothed poses to these.
    let path = write_mcap(dir, &[Track { topic: FUSED_TOPIC, traj: &traj, twist: &twist }], Some(&fused.origin), &[]).expect("write eif.mcap");
    println!("{mode}: {} poses -> {}", traj.samples.len(), path.display());
}
