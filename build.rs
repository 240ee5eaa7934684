// Records the git revision the binary was built from, for session manifests.
fn main() {
    let rev = std::process::Command::new("git")
        .args(["describe", "--always", "--dirty", "--abbrev=12"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=SENSORBOX_GIT_REVISION={rev}");
    println!("cargo:rerun-if-changed=.git/HEAD");
    println!("cargo:rerun-if-changed=.git/index");
    // With RealSense: keep the C symbols of static libraries (lz4 and xxhash, from the mcap
    // crate's lz4-sys) out of the executables' dynamic symbol tables. Exported, they interpose
    // on the lz4 librealsense2 carries inside itself, and its bag reader then fails with
    // "ROSLZ4_DATA_ERROR: malformed data to decompress" (seen with both runtimes). The
    // rs2_create_context shim needs no export: realsense-rust's call binds to it at link time.
    if std::env::var_os("CARGO_FEATURE_REALSENSE").is_some() {
        println!("cargo:rustc-link-arg=-Wl,--exclude-libs,ALL");
    }
}
