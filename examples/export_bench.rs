//! Export throughput (synchronised sets per second) for PNG and for raw output, on a fixed
//! number of threads, against a baseline in the same run: reading the same frames of the same
//! session and writing their image bytes unchanged, one file per frame (what the export costs
//! beyond moving the bytes).
//!
//! Run: `cargo run --release --example export_bench -- [SESSION] [--threads N] [--repeat R]`
//! (default: a 6 s small-profile simulated session in the temp dir, 2 threads, best of 3).
//! Output goes to the system temp dir and is deleted after each run. Exits 1 when PNG export at
//! the default setting runs at less than half the baseline's speed (issue 18's goal).

use std::path::{Path, PathBuf};
use std::time::Instant;

use sensorbox::config::{BoxConfig, SimProfile};
use sensorbox::reader::export::{export, ExportOptions, Format, PngCompression};
use sensorbox::reader::session::SessionReader;
use sensorbox::reader::sync::{synchronise, SyncOptions, SyncResult};
use sensorbox::session::ros2::decode;
use sensorbox::sim::run::{run, SimOptions};

fn main() {
    let mut session: Option<PathBuf> = None;
    let (mut threads, mut repeat) = (2usize, 3usize);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--threads" => threads = args.next().and_then(|s| s.parse().ok()).expect("--threads N"),
            "--repeat" => repeat = args.next().and_then(|s| s.parse().ok()).expect("--repeat R"),
            _ => session = Some(PathBuf::from(a)),
        }
    }
    let tmp = tempfile::tempdir().expect("temp dir");
    let session = session.unwrap_or_else(|| {
        let mut config = BoxConfig::simulated();
        config.sim.profile = SimProfile::Small;
        eprintln!("simulating a 6 s small-profile session...");
        run(&SimOptions { out_root: tmp.path().into(), name: "export-bench".into(), duration: Some(6.0), config }).expect("simulate").session_dir
    });
    let reader = SessionReader::open(&session).expect("open session");
    let sync = synchronise(&reader, &SyncOptions { increment: 1, ..SyncOptions::default() }).expect("sync");
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
    let sets = sync.sets.len() as f64;
    println!("session {} : {} sets, {} image streams, {threads} threads, best of {repeat}", session.display(), sync.sets.len(), sync.streams.len());

    let best = |f: &mut dyn FnMut(&Path) -> u64| {
        let mut times = Vec::new();
        let mut bytes = 0;
        for i in 0..repeat {
            let out = tmp.path().join(format!("out-{i}"));
            let t = Instant::now();
            bytes = f(&out);
            times.push(t.elapsed().as_secs_f64());
            std::fs::remove_dir_all(&out).ok();
        }
        (times.into_iter().fold(f64::INFINITY, f64::min), bytes)
    };
    let (t_base, b_base) = best(&mut |out| pool.install(|| baseline(&reader, &sync, out)));
    let run_export = |formats: &str, png: PngCompression| {
        let formats = Format::parse_list(formats).expect("formats");
        best(&mut |out| {
            let opts = ExportOptions { out: out.into(), formats: formats.clone(), streams: vec![], ply_frame: None, trajectory: None, png, progress: false };
            pool.install(|| export(&reader, &sync, &opts)).expect("export").bytes
        })
    };
    let (t_png, b_png) = run_export("color,depth,ir", PngCompression::Fast);
    let (t_small, b_small) = run_export("color,depth,ir", PngCompression::Small);
    let (t_raw, b_raw) = run_export("raw", PngCompression::Fast);
    let line = |name: &str, t: f64, b: u64| {
        println!(
            "{name:<44} {:>8.1} sets/s {:>8.1} MB/s written  {:>6.2} s  ratio to baseline {:.2}  bytes {:.2} of the baseline's",
            sets / t,
            b as f64 / 1e6 / t,
            t,
            (sets / t) / (sets / t_base),
            b as f64 / b_base as f64
        );
    };
    line("baseline: same frames, bytes written as read", t_base, b_base);
    line("export color,depth,ir (PNG, --png fast)", t_png, b_png);
    line("export color,depth,ir (PNG, --png small)", t_small, b_small);
    line("export raw (+ JSON sidecars)", t_raw, b_raw);
    // Issue 18's goal: PNG export (the default setting) at half the speed of the raw copy or better.
    let ratio = t_base / t_png;
    if ratio < 0.5 {
        eprintln!("goal missed: PNG export at {ratio:.2} of the raw copy (goal >= 0.5)");
        std::process::exit(1);
    }
}

/// Reads the sets' frames as the export does and writes each image's bytes, unencoded, one file
/// per frame, on the pool (frames are written as they arrive, in batches).
fn baseline(reader: &SessionReader, sync: &SyncResult, out: &Path) -> u64 {
    use rayon::prelude::*;
    use std::collections::HashMap;
    let mut wanted: HashMap<&str, HashMap<u64, usize>> = HashMap::new();
    for (si, s) in sync.streams.iter().enumerate() {
        let m = wanted.entry(s.topic.as_str()).or_default();
        for set in &sync.sets {
            if let Some(mm) = set.members[si] {
                m.insert(s.frames[mm.frame].ordinal, set.index);
            }
        }
    }
    let topics: Vec<&str> = wanted.keys().copied().collect();
    std::fs::create_dir_all(out).unwrap();
    let mut ordinals: HashMap<String, u64> = HashMap::new();
    let mut batch: Vec<(PathBuf, Vec<u8>)> = Vec::new();
    let mut bytes = 0u64;
    let flush = |batch: &mut Vec<(PathBuf, Vec<u8>)>| {
        batch.par_iter().for_each(|(p, b)| std::fs::write(p, b).unwrap());
        batch.clear();
    };
    for (device, _) in &reader.files {
        reader
            .read_device(device, &topics, |m| -> Result<(), sensorbox::reader::session::ReaderError> {
                let o = ordinals.entry(m.topic.to_string()).or_default();
                let ordinal = *o;
                *o += 1;
                if let Some(set) = wanted[m.topic].get(&ordinal) {
                    let img = decode::image(m.data).expect("image");
                    let name = format!("{}_{set:06}.bin", m.topic.trim_start_matches('/').replace('/', "_"));
                    bytes += img.data.len() as u64;
                    batch.push((out.join(name), img.data.to_vec()));
                    if batch.len() >= 64 {
                        flush(&mut batch);
                    }
                }
                Ok(())
            })
            .expect("read");
    }
    flush(&mut batch);
    bytes
}
