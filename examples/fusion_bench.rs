//! Fusion speed as a multiple of real time, against reading and decoding the same messages in
//! the same run.
//!
//! Times, on one session (best of 5 each): (a) reading the fused topics' raw messages from the
//! MCAP files, (b) reading + CDR decoding + checking them into the fusion's inputs
//! (`Inputs::load`), (c) the EIF alone over the merged streams (`run_eif`), (c') the same EIF
//! with the RTS smoother (`run_eif_smoothed`: the forward pass recorded and spilled to a scratch
//! file beside the session, the backward pass read back from it), (d) the whole computation
//! without files (EIF and smoother, GNSS + IMU baseline, RTK-only and T265-only tracks, metrics
//! against ground truth). Real time = the session's span.
//!
//! Make a 10-minute session with a 400 Hz IMU (the loop at 0.42 m/s, no cameras):
//!   sed 's/^speed = 0.8 .*/speed = 0.42/' tests/fixtures/sim-no-cameras.toml > /tmp/bench-sim.toml
//!   cargo run --release -- sim --out /tmp/fzb --config /tmp/bench-sim.toml --seed 5 --name bench10min
//! Run on one core:
//!   cargo build --release --example fusion_bench
//!   taskset -c 0 target/release/examples/fusion_bench /tmp/fzb/<session>

use std::time::Instant;

use sensorbox::fusion::{self, tracks, EifParams, Inputs};
use sensorbox::reader::session::SessionReader;

fn best<T>(runs: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut out = None;
    for _ in 0..runs {
        let t = Instant::now();
        let r = f();
        best = best.min(t.elapsed().as_secs_f64());
        out = Some(r);
    }
    (best, out.expect("at least one run"))
}

fn main() {
    let Some(dir) = std::env::args().nth(1).map(std::path::PathBuf::from) else {
        eprintln!("usage: fusion_bench SESSION (see the comment at the top of examples/fusion_bench.rs)");
        std::process::exit(2);
    };
    let session = SessionReader::open(&dir).expect("open session");
    let topics = ["/imu/data", "/gnss/fix", "/gnss/vel", "/gnss/rtk", "/t265/odom/sample"];
    let devices = ["imu", "gnss", "t265"];
    let (t_read, (n, bytes)) = best(5, || {
        let (mut n, mut bytes) = (0u64, 0u64);
        for d in devices {
            session
                .read_device(d, &topics, |m| -> Result<(), sensorbox::reader::session::ReaderError> {
                    n += 1;
                    bytes += m.data.len() as u64;
                    Ok(())
                })
                .expect("read");
        }
        (n, bytes)
    });
    let (t_load, inp) = best(5, || Inputs::load(&dir).expect("load"));
    let span = (inp.imu.last().unwrap().t_ns - inp.imu[0].t_ns) as f64 * 1e-9;
    let imu_rate = inp.imu.len() as f64 / span;
    let params = EifParams::default();
    let origin = tracks::choose_origin(&inp).map(|o| o.0);
    let (t_eif, run) = best(5, || sensorbox::fusion::eif_run::run_eif(&inp, origin.as_ref(), &params));
    let (t_rts, (_, smoothed)) = best(5, || sensorbox::fusion::eif_run::run_eif_smoothed(&inp, origin.as_ref(), &params, &dir).expect("smoother"));
    let (t_all, _) = best(3, || fusion::compute_in(&inp, &params, &dir).expect("fusion"));
    println!("session: {} ({span:.1} s, IMU {:.0} Hz: {} samples, T265 {}, GNSS fixes {})", dir.display(), imu_rate, inp.imu.len(), inp.t265.len(), inp.fixes.len());
    println!("messages of the fused topics: {n} ({:.1} MB of CDR)", bytes as f64 / 1e6);
    println!("(a) read raw messages            {t_read:8.3} s  {:8.0}x real time", span / t_read);
    println!("(b) read + decode + check        {t_load:8.3} s  {:8.0}x real time", span / t_load);
    println!("(c) EIF over the merged streams  {t_eif:8.3} s  {:8.0}x real time  ({} output poses)", span / t_eif, run.traj.samples.len());
    println!("(c') EIF + RTS smoother          {t_rts:8.3} s  {:8.0}x real time  ({} nodes, {:.0} MB scratch, at most {} nodes in memory)", span / t_rts, smoothed.stats.nodes, smoothed.stats.scratch_bytes as f64 / 1e6, smoothed.stats.max_nodes_in_memory);
    println!("(d) EIF + smoother + tracks + metrics {t_all:8.3} s  {:8.0}x real time", span / t_all);
    println!("(EIF + smoother) / EIF: {:.2}; whole computation without the smoother (d - c' + c): {:.3} s, so (d) is {:.2}x it", t_rts / t_eif, t_all - t_rts + t_eif, t_all / (t_all - t_rts + t_eif));
    println!("EIF / (read + decode): {:.2}", t_eif / t_load);
}
