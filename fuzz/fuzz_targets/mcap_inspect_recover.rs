//! Any bytes as an MCAP file: `inspect` and `recover` must return a report or an error, never
//! panic, and stay within bounded memory (record lengths are checked before allocation).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::collections::BTreeMap;

fuzz_target!(|data: &[u8]| {
    // The readers take paths (they stream from disk); tmpfs keeps this fast.
    let dir = std::env::temp_dir().join(format!("sensorbox-fuzz-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let src = dir.join("in.mcap");
    let dst = dir.join("out.mcap");
    std::fs::write(&src, data).unwrap();
    let _ = sensorbox::session::inspect::inspect_files(&[src.clone()], &BTreeMap::new());
    let _ = std::fs::remove_file(&dst);
    if sensorbox::session::recover::recover_file(&src, &dst).is_ok() {
        // What recover writes must read back cleanly.
        let report = sensorbox::session::inspect::inspect_files(&[dst.clone()], &BTreeMap::new()).expect("recovered file reads");
        assert!(report.files[0].finished);
    }
});
