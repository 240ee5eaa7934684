//! `sensorbox batch` end to end: three short simulated sessions (one camera: the map needs
//! depth, fusion does not need more) and one whose imu.mcap is garbage, planned for fuse and map,
//! run by the local pool and on a real one-node Slurm cluster (tests/slurm/start.sh: munged,
//! slurmctld and slurmd on this machine). The good sessions end with the same outputs as the
//! commands run by hand; the bad one's fusion fails with its error in `status` and its map is
//! skipped; a second run does nothing but retry the failed task. The test cluster's
//! `MaxArraySize` is 3, so the four sessions are cut into two chunks of arrays.
//!
//! The cluster needs root and Debian's slurm-wlm and munge (tests/run-all.sh installs them);
//! where it cannot start, the Slurm test fails with `SENSORBOX_REQUIRE_TEST_DATA` set (as `.ci/run` does)
//! and is skipped loudly elsewhere.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use common::{bin, run_ok};
use serde_json::Value;

const MAP_ARGS: &str = "--every 4";

/// The built-in simulated box with only the front camera.
fn one_camera_config(dir: &Path) -> PathBuf {
    let parts: Vec<&str> = sensorbox::config::SIM_CONFIG.split("[[device]]").collect();
    let kept: Vec<&str> = std::iter::once(parts[0]).chain(parts[1..].iter().copied().filter(|p| !p.contains("name = \"cam_left\"") && !p.contains("name = \"cam_right\""))).collect();
    let path = dir.join("one-camera.toml");
    std::fs::write(&path, kept.join("[[device]]")).unwrap();
    path
}

/// Three recorded sessions, made once per test binary; each test copies them.
fn recorded() -> &'static [PathBuf] {
    static SESSIONS: OnceLock<Vec<PathBuf>> = OnceLock::new();
    SESSIONS.get_or_init(|| {
            let dir = common::scratch(env!("CARGO_TARGET_TMPDIR"), "batch-sessions");
            let cfg = one_camera_config(&dir);
            let handles: Vec<_> = (1..=3u64)
                .map(|seed| {
                    let (out, cfg) = (dir.join(format!("rec{seed}")), cfg.clone());
                    std::thread::spawn(move || {
                        let o = run_ok(bin().args(["sim", "--profile", "small", "--duration", "3", "--seed", &seed.to_string(), "--name", "row"]).arg("--config").arg(&cfg).arg("--out").arg(&out));
                        common::session_path(&o)
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        })
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// `root/{a,b,c}`: the three sessions; `root/d-bad`: a copy of `a` whose imu.mcap is garbage.
fn season(root: &Path) -> Vec<PathBuf> {
    let rec = recorded();
    let names = ["a", "b", "c"];
    let mut out: Vec<PathBuf> = rec.iter().zip(names).map(|(s, n)| {
        let d = root.join(n);
        copy_dir(s, &d);
        d
    }).collect();
    let bad = root.join("d-bad");
    copy_dir(&rec[0], &bad);
    let garbage: Vec<u8> = (0..200_000u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
    std::fs::write(bad.join("imu.mcap"), garbage).unwrap();
    out.push(bad);
    out
}

fn plan(root: &Path, dir: &Path) -> PathBuf {
    run_ok(bin().args(["batch", "plan"]).arg(root).args(["--stages", "fuse,map", "--stage-args", &format!("map={MAP_ARGS}"), "--out"]).arg(dir));
    dir.join("plan.json")
}

fn status(plan: &Path) -> Vec<Value> {
    let out = run_ok(bin().args(["batch", "status", "--json"]).arg(plan));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v.as_object().unwrap().keys().collect::<Vec<_>>(), ["tasks"]);
    v["tasks"].as_array().unwrap().clone()
}

fn task<'a>(tasks: &'a [Value], session: &str, stage: &str) -> &'a Value {
    tasks.iter().find(|t| t["session"] == session && t["stage"] == stage).unwrap_or_else(|| panic!("no {session} {stage} in {tasks:?}"))
}

fn run_json(cmd: &mut Command) -> (Output, Value) {
    let out = cmd.output().unwrap();
    let v = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)));
    (out, v)
}

/// The three good sessions done, the bad one's fuse failed with the stage's error, its map skipped.
fn assert_first_run(tasks: &[Value]) {
    assert_eq!(tasks.len(), 8, "{tasks:?}");
    for t in tasks {
        let keys: Vec<&String> = t.as_object().unwrap().keys().collect();
        assert_eq!(keys, ["error", "exit_code", "seconds", "session", "stage", "state"]);
    }
    for s in ["a", "b", "c"] {
        for st in ["fuse", "map"] {
            let t = task(tasks, s, st);
            assert_eq!((t["state"].as_str(), t["exit_code"].as_i64()), (Some("done"), Some(0)), "{t}");
            assert!(t["seconds"].as_f64().unwrap() > 0.0);
        }
    }
    let fuse = task(tasks, "d-bad", "fuse");
    assert_eq!(fuse["state"], "failed");
    assert_eq!(fuse["exit_code"], 1);
    let err = fuse["error"].as_str().unwrap();
    assert!(err.contains("d-bad/imu.mcap") && err.contains("not an MCAP file"), "the stage's own error, naming the file: {err}");
    let map = task(tasks, "d-bad", "map");
    assert_eq!(map["state"], "skipped");
    assert!(map["error"].as_str().unwrap().starts_with("fuse failed: ") && map["error"].as_str().unwrap().contains("imu.mcap"), "{map}");
}

/// The batch's outputs are the ones `sensorbox fuse S` and `sensorbox map S --out S/map` give.
fn assert_same_as_by_hand(session: &Path, scratch: &Path) {
    let hand = scratch.join(session.file_name().unwrap());
    copy_dir(session, &hand);
    for d in ["fusion", "map"] {
        std::fs::remove_dir_all(hand.join(d)).unwrap();
    }
    std::fs::remove_file(hand.join("eif.mcap")).unwrap();
    run_ok(bin().arg("fuse").arg(&hand));
    run_ok(bin().arg("map").arg(&hand).arg("--out").arg(hand.join("map")).args(MAP_ARGS.split(' ')));
    assert_eq!(std::fs::read(session.join("eif.mcap")).unwrap(), std::fs::read(hand.join("eif.mcap")).unwrap(), "eif.mcap of {}", session.display());
    for d in ["fusion", "map"] {
        let mut names: Vec<String> = std::fs::read_dir(hand.join(d)).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        names.sort();
        let mut batch: Vec<String> = std::fs::read_dir(session.join(d)).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).filter(|n| n != ".sensorbox-batch.json").collect();
        batch.sort();
        assert_eq!(batch, names, "{d}/ of {}", session.display());
        for n in &names {
            let (a, b) = (std::fs::read(session.join(d).join(n)).unwrap(), std::fs::read(hand.join(d).join(n)).unwrap());
            if n.ends_with(".json") {
                // Same content but for the session path and the run's own timings.
                let strip = |b: &[u8]| {
                    let mut v: Value = serde_json::from_slice(b).unwrap();
                    v.as_object_mut().unwrap().remove("session");
                    v.as_object_mut().unwrap().remove("timing_s");
                    v
                };
                assert_eq!(strip(&a), strip(&b), "{d}/{n} of {}", session.display());
            } else if n != "report.md" {
                assert!(a == b, "{d}/{n} of {} differs from the command run by hand", session.display());
            }
        }
    }
}

fn mtime(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

#[test]
fn local_batch_matches_the_commands_by_hand_and_a_rerun_retries_only_the_failed_task() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("season");
    let sessions = season(&root);
    // An unfinished session (its recorder died an hour ago): skipped with the reason.
    let dead = root.join("e-unfinished");
    copy_dir(&recorded()[1], &dead);
    let toml = std::fs::read_to_string(dead.join("session.toml")).unwrap().replace("finished = true", "finished = false");
    std::fs::write(dead.join("session.toml"), toml).unwrap();
    run_ok(Command::new("touch").args(["-d", "1 hour ago"]).args(std::fs::read_dir(&dead).unwrap().map(|e| e.unwrap().path())));

    let dir = tmp.path().join("plan");
    let plan_path = plan(&root, &dir);
    let plan: Value = serde_json::from_slice(&std::fs::read(&plan_path).unwrap()).unwrap();
    let skipped = plan["sessions"].as_array().unwrap().iter().find(|s| s["name"] == "e-unfinished").unwrap();
    assert!(skipped["skipped"].as_str().unwrap().contains("not finished") && skipped["skipped"].as_str().unwrap().contains("sensorbox recover"), "{skipped}");
    let map_task = plan["tasks"].as_array().unwrap().iter().find(|t| t["stage"] == "map" && t["session"] == "a").unwrap();
    assert_eq!(map_task["after"], serde_json::json!(["00000-fuse"]));
    assert_eq!(map_task["mem_mb"], 3 * 1024 + 256, "--max-memory-gb default 3 plus buffers");

    // A run of this plan already going: a second one is refused, naming the holder.
    std::fs::write(dir.join("run.lock"), serde_json::json!({"host": hostname(), "pid": std::process::id(), "since": "now"}).to_string()).unwrap();
    let out = bin().args(["batch", "run"]).arg(&plan_path).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("is being run"), "{}", String::from_utf8_lossy(&out.stderr));
    std::fs::remove_file(dir.join("run.lock")).unwrap();

    let (out, report) = run_json(bin().args(["batch", "run", "--json"]).arg(&plan_path));
    assert_eq!(out.status.code(), Some(4), "a failed task: exit status 4");
    assert_eq!((report["ran"].as_u64(), report["failed"].as_u64(), report["skipped"].as_u64(), report["up_to_date"].as_u64()), (Some(6), Some(1), Some(1), Some(0)), "{report}");
    assert_first_run(&status(&plan_path));
    for s in &sessions[..3] {
        assert_same_as_by_hand(s, &tmp.path().join("hand"));
    }
    let summary: Value = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    let rows = summary["sessions"].as_array().unwrap();
    assert_eq!(rows.len(), 5);
    for r in &rows[..3] {
        assert!(r["ape_rmse_m"].as_f64().unwrap() < 0.5 && r["voxels"].as_u64().unwrap() > 1000 && r["failures"].as_array().unwrap().is_empty(), "{r}");
        // Present and within the causal path's bound; not "better than the causal one": on these
        // 3 s sessions the smoother is not (0.027 against 0.022 m on one; issue 16, open).
        assert!(r["smoothed_ape_rmse_m"].as_f64().unwrap() < 0.5, "{r}");
    }
    assert!(rows[3]["failures"][0].as_str().unwrap().starts_with("fuse: "), "{}", rows[3]);
    assert!(std::fs::read_to_string(dir.join("summary.md")).unwrap().contains("| d-bad |"));

    // Again: nothing done is touched; only the failed fusion is tried (and fails) again.
    let kept = [sessions[0].join("map/map.copc.laz"), sessions[1].join("eif.mcap"), sessions[2].join("fusion/.sensorbox-batch.json")].map(|p| (mtime(&p), p));
    let bad_state = dir.join("state/00003-fuse.json");
    let before = std::fs::read_to_string(&bad_state).unwrap();
    let (_, report) = run_json(bin().args(["batch", "run", "--json"]).arg(&plan_path));
    assert_eq!((report["ran"].as_u64(), report["failed"].as_u64(), report["skipped"].as_u64(), report["up_to_date"].as_u64()), (Some(0), Some(1), Some(1), Some(6)), "{report}");
    for (t, p) in &kept {
        assert_eq!(mtime(p), *t, "{} was rewritten", p.display());
    }
    assert_ne!(std::fs::read_to_string(&bad_state).unwrap(), before, "the failed task ran again");
    assert_first_run(&status(&plan_path));

    // The bad session repaired: its two tasks run, nothing else.
    std::fs::copy(recorded()[0].join("imu.mcap"), sessions[3].join("imu.mcap")).unwrap();
    let (out, report) = run_json(bin().args(["batch", "run", "--json"]).arg(&plan_path));
    assert!(out.status.success());
    assert_eq!((report["ran"].as_u64(), report["failed"].as_u64(), report["up_to_date"].as_u64()), (Some(2), Some(0), Some(6)), "{report}");
    // New stage options make the map tasks stale, not the fusion ones.
    let dir2 = tmp.path().join("plan2");
    run_ok(bin().args(["batch", "plan"]).arg(&root).args(["--stages", "fuse,map", "--stage-args", "map=--every 5", "--out"]).arg(&dir2));
    let p2: Value = serde_json::from_slice(&std::fs::read(dir2.join("plan.json")).unwrap()).unwrap();
    let done: Vec<(&str, bool)> = p2["tasks"].as_array().unwrap().iter().map(|t| (t["stage"].as_str().unwrap(), t["done"].as_bool().unwrap())).collect();
    assert_eq!(done, [("fuse", true), ("map", false)].repeat(4));
}

fn hostname() -> String {
    String::from_utf8(Command::new("hostname").output().unwrap().stdout).unwrap().trim().to_string()
}

#[test]
fn bad_options_are_refused_at_planning_with_what_is_wrong() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("season");
    copy_dir(&recorded()[0], &root.join("a"));
    let err = |args: &[&str]| {
        let out = bin().args(["batch", "plan"]).arg(&root).args(args).arg("--out").arg(tmp.path().join("p")).output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    assert!(err(&["--stage-args", "map=--voxl 0.02"]).contains("options of map: unexpected argument '--voxl'"));
    assert!(err(&["--stage-args", "map=--out /x"]).contains("--out is set by the batch"));
    assert!(err(&["--stages", "fuse,mapp"]).contains("stage \"mapp\""));
    std::fs::write(tmp.path().join("batch.toml"), "[batch.map]\nvoxel = 0.02\n").unwrap();
    let e = err(&["--config", tmp.path().join("batch.toml").to_str().unwrap()]);
    assert!(e.contains("batch.toml") && e.contains("unknown field `voxel`"), "{e}");
    std::fs::write(tmp.path().join("batch.toml"), "[batch.map]\nargs = '--voxel 0.05'\nmem_gb = 1.5\n[batch.slurm]\npartition = 'cpu'\n").unwrap();
    run_ok(bin().args(["batch", "plan"]).arg(&root).arg("--config").arg(tmp.path().join("batch.toml")).arg("--out").arg(tmp.path().join("p")));
    let p: Value = serde_json::from_slice(&std::fs::read(tmp.path().join("p/plan.json")).unwrap()).unwrap();
    let map = p["tasks"].as_array().unwrap().iter().find(|t| t["stage"] == "map").unwrap();
    assert_eq!((map["options"].clone(), map["mem_mb"].clone(), p["slurm"]["partition"].clone()), (serde_json::json!(["--voxel", "0.05"]), serde_json::json!(1536), serde_json::json!("cpu")));
}

/// The one-node cluster of tests/slurm/start.sh, stopped when dropped.
struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
}

impl Cluster {
    fn start() -> Result<Cluster, String> {
        let dir = tempfile::Builder::new().prefix("sbx-slurm").tempdir().map_err(|e| e.to_string())?;
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/slurm/start.sh");
        let out = Command::new(&script)
            .arg(dir.path())
            .env("SLURM_TEST_CTLD_PORT", common::free_port().to_string())
            .env("SLURM_TEST_SLURMD_PORT", common::free_port().to_string())
            .env("SLURM_TEST_MAX_ARRAY_SIZE", "3")
            .output()
            .map_err(|e| format!("{}: {e}", script.display()))?;
        if !out.status.success() {
            let _ = Command::new(script.with_file_name("stop.sh")).arg(dir.path()).status();
            return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
        }
        let conf = PathBuf::from(String::from_utf8_lossy(&out.stdout).trim());
        Ok(Cluster { dir, conf })
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/slurm/stop.sh")).arg(self.dir.path()).status();
    }
}

#[test]
fn slurm_batch_runs_job_arrays_and_a_rerun_retries_only_the_failed_task() {
    let cluster = match Cluster::start() {
        Ok(c) => c,
        Err(why) => {
            sensorbox_test_support::skip(&format!("the one-node Slurm cluster did not start (tests/run-all.sh installs slurm-wlm and munge): {why}"));
            return;
        }
    };
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("season");
    let sessions = season(&root);
    let dir = tmp.path().join("plan");
    let plan_path = plan(&root, &dir);
    let slurm_run = || {
        let mut c = bin();
        c.env("SLURM_CONF", &cluster.conf).args(["batch", "run", "--runner", "slurm", "--poll-seconds", "1", "--json"]).arg(&plan_path);
        run_json(&mut c)
    };

    let (out, report) = slurm_run();
    assert_eq!(out.status.code(), Some(4), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!((report["ran"].as_u64(), report["failed"].as_u64(), report["skipped"].as_u64()), (Some(6), Some(1), Some(1)), "{report}");
    // MaxArraySize 3: sessions 0-2 in the first chunk, session 3 (the bad one) in the second.
    let jobs: Vec<&str> = report["jobs"].as_array().unwrap().iter().map(|j| j.as_str().unwrap()).collect();
    assert_eq!(jobs.len(), 4, "one array per stage and chunk: {report}");
    assert_first_run(&status(&plan_path));
    let script = |name: &str| std::fs::read_to_string(dir.join("slurm").join(name)).unwrap();
    let (fuse0, map0, fuse1, map1) = (script("fuse-0.sbatch"), script("map-0.sbatch"), script("fuse-1.sbatch"), script("map-1.sbatch"));
    assert!(fuse0.contains("#SBATCH --array=0-2\n") && fuse0.contains("#SBATCH --mem=") && fuse0.contains("#SBATCH --cpus-per-task=1\n") && !fuse0.contains("--dependency"), "{fuse0}");
    assert!(map0.contains(&format!("#SBATCH --dependency=aftercorr:{}\n", jobs[0])) && map0.contains("#SBATCH --mem=3328M\n") && map0.contains("--kill-on-invalid-dep=yes"), "{map0}");
    assert!(fuse1.contains("#SBATCH --array=0\n") && fuse1.contains("--stage fuse --index-offset 3\n"), "{fuse1}");
    assert!(map1.contains(&format!("#SBATCH --dependency=aftercorr:{}\n", jobs[2])), "{map1}");
    // Each task ran as its array element (the element's id is in its state record).
    let job_of = |task: &str| -> Value { serde_json::from_slice::<Value>(&std::fs::read(dir.join(format!("state/{task}.json"))).unwrap()).unwrap()["job"].clone() };
    assert_eq!(job_of("00002-map"), format!("{}_2", jobs[1]));
    assert_eq!(job_of("00003-fuse"), format!("{}_0", jobs[2]));
    for s in &sessions[..3] {
        assert_same_as_by_hand(s, &tmp.path().join("hand"));
    }

    // Again: only the bad session's chunk is submitted; nothing done runs.
    let kept = mtime(&sessions[1].join("map/map.copc.laz"));
    let (_, report) = slurm_run();
    assert_eq!((report["ran"].as_u64(), report["failed"].as_u64(), report["skipped"].as_u64(), report["up_to_date"].as_u64()), (Some(0), Some(1), Some(1), Some(6)), "{report}");
    assert_eq!(report["jobs"].as_array().unwrap().len(), 2, "{report}");
    let mut scripts: Vec<String> = std::fs::read_dir(dir.join("slurm")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).filter(|n| n.ends_with(".sbatch")).collect();
    scripts.sort();
    assert_eq!(scripts, ["fuse-1.sbatch", "map-1.sbatch"]);
    assert_eq!(mtime(&sessions[1].join("map/map.copc.laz")), kept);
    assert_first_run(&status(&plan_path));

    // Everything repaired and done: a run submits nothing.
    std::fs::copy(recorded()[0].join("imu.mcap"), sessions[3].join("imu.mcap")).unwrap();
    let (out, report) = slurm_run();
    assert!(out.status.success());
    assert_eq!((report["ran"].as_u64(), report["up_to_date"].as_u64()), (Some(2), Some(6)), "{report}");
    let (_, report) = slurm_run();
    assert_eq!((report["ran"].as_u64(), report["up_to_date"].as_u64(), report["jobs"].as_array().unwrap().len()), (Some(0), Some(8), 0), "{report}");
}
