//! Finding the sessions under the given folders and planning one task per session and stage.
//!
//! Outputs go into the session folder, as the single commands put them by default
//! (`SESSION/eif.mcap` + `SESSION/fusion/`, `SESSION/map/`, `SESSION/export/`, `SESSION/mesh/`),
//! so a batch leaves the same layout as running the commands by hand.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::config::{BatchConfig, SlurmOptions};
use super::fingerprint::{self, FileStamp, Fingerprint};
use super::{io_err, BatchError, Result};

pub const PLAN_FILE: &str = "plan.json";
pub const PLAN_FORMAT: u32 = 1;
/// The stamp a finished task leaves in its output folder.
pub const STAMP_FILE: &str = ".sensorbox-batch.json";

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// `sensorbox recover` for a session whose recorder died (only with `recover`).
    Recover,
    Fuse,
    Map,
    Export,
    Mesh,
}

impl Stage {
    pub const PLANNABLE: [Stage; 4] = [Stage::Fuse, Stage::Map, Stage::Export, Stage::Mesh];

    pub fn as_str(self) -> &'static str {
        match self {
            Stage::Recover => "recover",
            Stage::Fuse => "fuse",
            Stage::Map => "map",
            Stage::Export => "export",
            Stage::Mesh => "mesh",
        }
    }

    pub fn parse(s: &str) -> Result<Stage> {
        Stage::PLANNABLE
            .into_iter()
            .find(|st| st.as_str() == s.trim())
            .ok_or_else(|| BatchError::Options(format!("stage {s:?}: expected one of fuse, map, export, mesh")))
    }

    /// The stage of the same session this one reads the output of.
    fn input_stage(self) -> Option<Stage> {
        match self {
            Stage::Recover | Stage::Fuse => None,
            Stage::Map | Stage::Export => Some(Stage::Fuse),
            Stage::Mesh => Some(Stage::Map),
        }
    }

    /// The output folder within the session.
    pub fn out_dir_name(self) -> Option<&'static str> {
        match self {
            Stage::Recover => None,
            Stage::Fuse => Some("fusion"),
            Stage::Map => Some("map"),
            Stage::Export => Some("export"),
            Stage::Mesh => Some("mesh"),
        }
    }
}

/// A session folder found under a root.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlannedSession {
    pub index: usize,
    /// The folder relative to its root (the root's own name when the root is the session).
    pub name: String,
    pub path: PathBuf,
    /// Bytes of its recorded files.
    pub bytes: u64,
    /// Why it gets no tasks (unreadable manifest, unfinished and not recovered, being recorded).
    pub skipped: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Task {
    /// `<session index>-<stage>`, also the name of its state and log files.
    pub id: String,
    pub session: String,
    pub session_index: usize,
    pub stage: Stage,
    /// The command line; the output folder on it is the temporary one, renamed on success.
    pub argv: Vec<String>,
    /// The stage's options (what the fingerprint compares).
    pub options: Vec<String>,
    pub inputs: Vec<PathBuf>,
    /// The output folder (holds the stamp) and other files the stage writes.
    pub out_dir: Option<PathBuf>,
    pub tmp_dir: Option<PathBuf>,
    pub outputs: Vec<PathBuf>,
    pub mem_mb: u64,
    pub cpus: u32,
    /// Ids of the tasks that must succeed first.
    pub after: Vec<String>,
    /// Up to date when the plan was made (its stamp matched): not run.
    pub done: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Plan {
    pub format_version: u32,
    pub created_utc: String,
    pub sensorbox: PathBuf,
    pub sensorbox_version: String,
    pub roots: Vec<PathBuf>,
    pub stages: Vec<Stage>,
    pub slurm: SlurmOptions,
    pub sessions: Vec<PlannedSession>,
    pub tasks: Vec<Task>,
}

/// Everything a plan is made from (the CLI's flags, merged with the `[batch]` section).
#[derive(Debug, Clone, Default)]
pub struct PlanOptions {
    pub roots: Vec<PathBuf>,
    /// Stages; empty: `[batch] stages`, else fuse and map.
    pub stages: Vec<Stage>,
    /// `--stage-args`, by stage name (over the config's `args`).
    pub stage_args: BTreeMap<String, Vec<String>>,
    pub config: BatchConfig,
    pub recover: bool,
    pub sensorbox: Option<PathBuf>,
    /// Version string of `sensorbox` (default: this build's).
    pub sensorbox_version: Option<String>,
    /// A session whose files changed less than this long ago and is not finished is being
    /// recorded (default 120 s).
    pub live_seconds: Option<f64>,
}

pub fn version() -> String {
    env!("CARGO_PKG_VERSION").to_string()
}

impl Plan {
    pub fn load(path: &Path) -> Result<Plan> {
        let plan: Plan = super::read_json(path)?;
        if plan.format_version != PLAN_FORMAT {
            return Err(BatchError::Invalid { path: path.into(), reason: format!("plan format {} (this sensorbox reads {PLAN_FORMAT}): make the plan again", plan.format_version) });
        }
        Ok(plan)
    }

    pub fn task(&self, id: &str) -> Option<&Task> {
        self.tasks.iter().find(|t| t.id == id)
    }

    /// The task of `stage` for the session at `index` (the Slurm array index).
    pub fn task_at(&self, stage: Stage, index: usize) -> Option<&Task> {
        self.tasks.iter().find(|t| t.stage == stage && t.session_index == index)
    }
}

/// The plan folder's layout.
pub fn state_dir(dir: &Path) -> PathBuf {
    dir.join("state")
}
pub fn log_dir(dir: &Path) -> PathBuf {
    dir.join("logs")
}

/// Finds the sessions, plans their tasks, writes `out/plan.json` and returns the plan.
pub fn make_plan(opts: &PlanOptions, out: &Path) -> Result<Plan> {
    let plan = plan(opts)?;
    write_plan(&plan, out)?;
    Ok(plan)
}

/// Writes `out/plan.json` (and the state and log folders beside it).
pub fn write_plan(plan: &Plan, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).map_err(io_err(out, "creating the plan folder"))?;
    for d in [state_dir(out), log_dir(out)] {
        std::fs::create_dir_all(&d).map_err(io_err(&d, "creating"))?;
    }
    let path = out.join(PLAN_FILE);
    let text = serde_json::to_vec_pretty(plan).map_err(|source| BatchError::Json { path: path.clone(), source })?;
    super::write_atomic(&path, &text)
}

/// The plan without writing it.
pub fn plan(opts: &PlanOptions) -> Result<Plan> {
    if opts.roots.is_empty() {
        return Err(BatchError::Options("no folders given to look for sessions in".into()));
    }
    let mut stages = if !opts.stages.is_empty() {
        opts.stages.clone()
    } else if let Some(s) = &opts.config.stages {
        s.iter().map(|s| Stage::parse(s)).collect::<Result<_>>()?
    } else {
        vec![Stage::Fuse, Stage::Map]
    };
    stages.sort();
    stages.dedup();
    for name in opts.stage_args.keys() {
        let st = Stage::parse(name).map_err(|_| BatchError::Options(format!("--stage-args {name}=...: no such stage (fuse, map, export, mesh)")))?;
        if !stages.contains(&st) {
            return Err(BatchError::Options(format!("--stage-args {name}=...: {name} is not among the planned stages")));
        }
    }
    let sensorbox = match opts.sensorbox.clone().or_else(|| opts.config.sensorbox.clone()) {
        Some(p) => p,
        None => std::env::current_exe().map_err(io_err("sensorbox", "finding this executable"))?,
    };
    let sensorbox = sensorbox.canonicalize().map_err(io_err(&sensorbox, "finding the sensorbox executable"))?;
    let version = opts.sensorbox_version.clone().unwrap_or_else(version);
    let recover = opts.recover || opts.config.recover.unwrap_or(false);
    let live_s = opts.live_seconds.unwrap_or(120.0);

    let mut stage_opts = BTreeMap::new();
    for &st in &stages {
        let cfg = opts.config.stage(st.as_str());
        let args = match opts.stage_args.get(st.as_str()) {
            Some(a) => a.clone(),
            None => cfg.and_then(|c| c.args.as_ref()).map(|a| a.to_vec()).transpose()?.unwrap_or_default(),
        };
        for a in &args {
            let flag = a.split('=').next().unwrap_or(a);
            let why = match flag {
                "--out" => format!("outputs go to SESSION/{}", st.out_dir_name().unwrap_or("")),
                "--threads" => format!("cores come from [batch.{}] cpus", st.as_str()),
                "--json" => "the batch reads the stage's report files".into(),
                _ => continue,
            };
            return Err(BatchError::Options(format!("options of {}: {flag} is set by the batch ({why})", st.as_str())));
        }
        stage_opts.insert(st, (args, cfg.and_then(|c| c.mem_gb), cfg.and_then(|c| c.cpus)));
    }

    let mut found = Vec::new();
    for root in &opts.roots {
        let root = root.canonicalize().map_err(io_err(root, "looking for sessions"))?;
        find_sessions(&root, &root, &mut found)?;
    }
    found.sort_by(|a, b| a.1.cmp(&b.1));
    found.dedup_by(|a, b| a.1 == b.1);

    let mut sessions = Vec::with_capacity(found.len());
    let mut tasks = Vec::new();
    for (index, (name, path)) in found.into_iter().enumerate() {
        let mut s = PlannedSession { index, name, path, bytes: 0, skipped: None };
        match read_manifest(&s.path) {
            Err(reason) => s.skipped = Some(reason),
            Ok(m) => {
                s.bytes = m.files.iter().filter_map(|f| std::fs::metadata(s.path.join(f)).ok()).map(|m| m.len()).sum();
                let mut tasks_here = Vec::new();
                if !m.finished {
                    let age = newest_change_age_s(&s.path, &m.files);
                    if age < live_s {
                        s.skipped = Some(format!("not finished and written {age:.0} s ago: still being recorded?"));
                    } else if !recover {
                        s.skipped = Some("not finished (the recorder did not close its files): run `sensorbox recover` on it, or plan with --recover".into());
                    } else {
                        tasks_here.push(recover_task(&s, &sensorbox));
                    }
                }
                if s.skipped.is_none() {
                    for &st in &stages {
                        let (args, mem_gb, cpus) = &stage_opts[&st];
                        tasks_here.push(stage_task(&s, &m, st, args, *mem_gb, *cpus, &sensorbox, &stages, recover && !m.finished));
                    }
                    // Up to date: stamp matches and so did everything it depends on.
                    let mut done_ids: Vec<String> = Vec::new();
                    for t in &mut tasks_here {
                        if t.stage != Stage::Recover && t.after.iter().all(|a| done_ids.contains(a)) && is_current(t, &version) {
                            t.done = true;
                            done_ids.push(t.id.clone());
                        }
                    }
                    tasks.extend(tasks_here);
                }
            }
        }
        sessions.push(s);
    }
    Ok(Plan {
        format_version: PLAN_FORMAT,
        created_utc: super::now_utc(),
        sensorbox,
        sensorbox_version: version,
        roots: opts.roots.clone(),
        stages,
        slurm: opts.config.slurm.clone().unwrap_or_default(),
        sessions,
        tasks,
    })
}

fn find_sessions(root: &Path, dir: &Path, out: &mut Vec<(String, PathBuf)>) -> Result<()> {
    if dir.join("session.toml").is_file() {
        let rel = dir.strip_prefix(root).ok().filter(|r| !r.as_os_str().is_empty()).map(Path::to_path_buf);
        let name = rel.unwrap_or_else(|| PathBuf::from(dir.file_name().unwrap_or_default()));
        out.push((name.display().to_string(), dir.to_path_buf()));
        return Ok(());
    }
    let entries = std::fs::read_dir(dir).map_err(io_err(dir, "listing"))?;
    for e in entries {
        let e = e.map_err(io_err(dir, "listing"))?;
        let hidden = e.file_name().to_string_lossy().starts_with('.');
        if !hidden && e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
            find_sessions(root, &e.path(), out)?;
        }
    }
    Ok(())
}

/// What the plan needs of `session.toml`, read as plain TOML.
struct ManifestFacts {
    finished: bool,
    /// Recorded files (relative), cameras' and others'.
    files: Vec<String>,
    camera_files: Vec<String>,
}

fn read_manifest(session: &Path) -> std::result::Result<ManifestFacts, String> {
    let path = session.join("session.toml");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let v: toml::Table = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let info = v.get("session").and_then(|s| s.as_table()).ok_or_else(|| format!("{}: no [session] table: not a session manifest", path.display()))?;
    let finished = info.get("finished").and_then(|f| f.as_bool()).unwrap_or(false);
    let (mut files, mut camera_files) = (Vec::new(), Vec::new());
    if let Some(devices) = v.get("devices").and_then(|d| d.as_table()) {
        for dev in devices.values() {
            let is_camera = dev.get("intrinsics").is_some();
            for f in dev.get("files").and_then(|f| f.as_array()).into_iter().flatten().filter_map(|f| f.as_str()) {
                files.push(f.to_string());
                if is_camera {
                    camera_files.push(f.to_string());
                }
            }
        }
    }
    if files.is_empty() {
        return Err(format!("{}: lists no recorded files", path.display()));
    }
    files.sort();
    Ok(ManifestFacts { finished, files, camera_files })
}

fn newest_change_age_s(session: &Path, files: &[String]) -> f64 {
    let now = std::time::SystemTime::now();
    std::iter::once(session.join("session.toml"))
        .chain(files.iter().map(|f| session.join(f)))
        .filter_map(|p| std::fs::metadata(p).ok()?.modified().ok())
        .filter_map(|t| now.duration_since(t).ok())
        .map(|d| d.as_secs_f64())
        .fold(f64::INFINITY, f64::min)
}

fn task_id(index: usize, stage: Stage) -> String {
    format!("{index:05}-{}", stage.as_str())
}

fn recover_task(s: &PlannedSession, sensorbox: &Path) -> Task {
    let path = s.path.display().to_string();
    Task {
        id: task_id(s.index, Stage::Recover),
        session: s.name.clone(),
        session_index: s.index,
        stage: Stage::Recover,
        argv: vec![sensorbox.display().to_string(), "recover".into(), path],
        options: Vec::new(),
        inputs: vec![s.path.join("session.toml")],
        out_dir: None,
        tmp_dir: None,
        outputs: Vec::new(),
        mem_mb: 1024,
        cpus: 1,
        after: Vec::new(),
        done: false,
    }
}

#[allow(clippy::too_many_arguments)]
fn stage_task(s: &PlannedSession, m: &ManifestFacts, st: Stage, args: &[String], mem_gb: Option<f64>, cpus: Option<u32>, sensorbox: &Path, stages: &[Stage], recovering: bool) -> Task {
    let dir = &s.path;
    let out_name = st.out_dir_name().unwrap();
    let out_dir = dir.join(out_name);
    let tmp_dir = dir.join(format!(".{out_name}.batch-tmp"));
    let recorded: Vec<PathBuf> = m.files.iter().map(|f| dir.join(f)).collect();
    let session_toml = dir.join("session.toml");
    let eif = dir.join("eif.mcap");
    let size = |files: &[String]| -> u64 { files.iter().filter_map(|f| std::fs::metadata(dir.join(f)).ok()).map(|m| m.len()).sum() };
    let mut cpus = cpus.unwrap_or(if st == Stage::Export { 2 } else { 1 }).max(1);
    let (mut inputs, mut outputs, positional, default_mem_mb): (Vec<PathBuf>, Vec<PathBuf>, PathBuf, u64) = match st {
        Stage::Fuse => {
            // Fusion holds the IMU, GNSS and T265 samples in memory: a few times their files.
            let non_camera: Vec<String> = m.files.iter().filter(|f| !m.camera_files.contains(f)).cloned().collect();
            (recorded.iter().filter(|p| !m.camera_files.iter().any(|c| p.ends_with(c))).cloned().collect(), vec![eif.clone()], dir.clone(), 512 + 4 * size(&non_camera) / (1 << 20))
        }
        Stage::Map => {
            // `--max-memory-gb` (default 3) bounds the whole process (docs/mapping.md).
            let gb = option_value(args, "--max-memory-gb").and_then(|v| v.parse::<f64>().ok()).unwrap_or(3.0);
            let mut inp = recorded.clone();
            if !matches!(option_value(args, "--poses").as_deref(), Some("rtk") | Some("ground-truth")) {
                inp.push(eif.clone());
            }
            (inp, Vec::new(), dir.clone(), (gb * 1024.0).ceil() as u64 + 256)
        }
        Stage::Export => {
            // Export uses the fused trajectory when there is one.
            let mut inp = recorded.clone();
            if stages.contains(&Stage::Fuse) || eif.is_file() {
                inp.push(eif.clone());
            }
            (inp, Vec::new(), dir.clone(), 2048 + 512 * cpus as u64)
        }
        Stage::Mesh => (vec![dir.join("map").join("map.copc.laz")], Vec::new(), dir.join("map").join("map.copc.laz"), 4096),
        Stage::Recover => unreachable!("planned by recover_task"),
    };
    inputs.push(session_toml);
    inputs.sort();
    outputs.insert(0, out_dir.clone());
    let mut argv = vec![sensorbox.display().to_string(), st.as_str().into(), positional.display().to_string(), "--out".into(), tmp_dir.display().to_string()];
    if st == Stage::Export {
        cpus = cpus.max(1);
        argv.extend(["--threads".into(), cpus.to_string()]);
    }
    argv.extend(args.iter().cloned());
    let mut after = Vec::new();
    if recovering {
        after.push(task_id(s.index, Stage::Recover));
    }
    if let Some(dep) = st.input_stage().filter(|d| stages.contains(d)) {
        after.push(task_id(s.index, dep));
    }
    Task {
        id: task_id(s.index, st),
        session: s.name.clone(),
        session_index: s.index,
        stage: st,
        argv,
        options: args.to_vec(),
        inputs,
        out_dir: Some(out_dir),
        tmp_dir: Some(tmp_dir),
        outputs,
        mem_mb: mem_gb.map(|g| (g * 1024.0).ceil() as u64).unwrap_or(default_mem_mb),
        cpus,
        after,
        done: false,
    }
}

/// The value of `--name V` or `--name=V` in an option list.
fn option_value(args: &[String], name: &str) -> Option<String> {
    let eq = format!("{name}=");
    args.iter().enumerate().find_map(|(i, a)| if a == name { args.get(i + 1).cloned() } else { a.strip_prefix(&eq).map(str::to_string) })
}

/// The fingerprint of a task's inputs as they are now (`None`: an input is missing).
pub fn current_fingerprint(t: &Task, version: &str) -> Option<Fingerprint> {
    let inputs: Option<Vec<FileStamp>> = t.inputs.iter().map(|p| fingerprint::stamp(p)).collect();
    Some(Fingerprint { sensorbox_version: version.to_string(), options: t.options.clone(), inputs: inputs? })
}

/// What a finished task leaves in its output folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stamp {
    pub task: String,
    pub stage: Stage,
    pub finished_utc: String,
    pub seconds: f64,
    pub fingerprint: Fingerprint,
    /// The stage's outputs beside the folder (fuse: `eif.mcap`) as they were written.
    pub outputs: Vec<FileStamp>,
}

pub fn read_stamp(t: &Task) -> Option<Stamp> {
    let dir = t.out_dir.as_ref()?;
    serde_json::from_slice(&std::fs::read(dir.join(STAMP_FILE)).ok()?).ok()
}

/// Done: its stamp matches its inputs now, and the files it wrote beside its folder are as written.
pub fn is_current(t: &Task, version: &str) -> bool {
    let Some(stamp) = read_stamp(t) else { return false };
    let Some(now) = current_fingerprint(t, version) else { return false };
    stamp.fingerprint == now && stamp.outputs.iter().all(|o| fingerprint::stamp(&o.path).as_ref() == Some(o))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fake_session(dir: &Path, finished: bool) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(
            dir.join("session.toml"),
            format!("[session]\nid = 'x'\nfinished = {finished}\n[devices.imu]\nfiles = ['imu.mcap']\n[devices.cam_front]\nfiles = ['cam_front.mcap']\n[devices.cam_front.intrinsics.color]\nwidth = 1\n"),
        )
        .unwrap();
        std::fs::write(dir.join("imu.mcap"), b"x").unwrap();
        std::fs::write(dir.join("cam_front.mcap"), b"yy").unwrap();
    }

    fn opts(root: &Path) -> PlanOptions {
        PlanOptions { roots: vec![root.into()], live_seconds: Some(0.0), sensorbox: Some("/bin/sh".into()), ..Default::default() }
    }

    #[test]
    fn sessions_found_nested_and_tasks_depend_per_session() {
        let root = tempfile::tempdir().unwrap();
        fake_session(&root.path().join("week1/a"), true);
        fake_session(&root.path().join("week2/b"), true);
        fake_session(&root.path().join("week2/.hidden"), true);
        std::fs::create_dir_all(root.path().join("empty/deeper")).unwrap();
        let p = plan(&opts(root.path())).unwrap();
        assert_eq!(p.sessions.iter().map(|s| s.name.as_str()).collect::<Vec<_>>(), ["week1/a", "week2/b"]);
        assert_eq!(p.tasks.len(), 4);
        let map = p.task_at(Stage::Map, 1).unwrap();
        assert_eq!(map.after, ["00001-fuse"]);
        assert_eq!(map.mem_mb, 3 * 1024 + 256);
        assert!(map.inputs.iter().any(|i| i.ends_with("eif.mcap")) && map.inputs.iter().any(|i| i.ends_with("cam_front.mcap")));
        let fuse = p.task_at(Stage::Fuse, 0).unwrap();
        assert!(!fuse.inputs.iter().any(|i| i.ends_with("cam_front.mcap")), "fusion does not read the cameras");
        assert!(fuse.argv.ends_with(&["--out".into(), root.path().canonicalize().unwrap().join("week1/a/.fusion.batch-tmp").display().to_string()]));
    }

    #[test]
    fn unfinished_sessions_are_skipped_with_the_reason_or_recovered_first() {
        let root = tempfile::tempdir().unwrap();
        fake_session(&root.path().join("a"), false);
        let p = plan(&opts(root.path())).unwrap();
        assert!(p.tasks.is_empty());
        assert!(p.sessions[0].skipped.as_deref().unwrap().contains("sensorbox recover"), "{:?}", p.sessions[0]);
        let p = plan(&PlanOptions { recover: true, ..opts(root.path()) }).unwrap();
        assert_eq!(p.tasks[0].stage, Stage::Recover);
        assert_eq!(p.task_at(Stage::Fuse, 0).unwrap().after, ["00000-recover"]);
        let live = plan(&PlanOptions { recover: true, live_seconds: Some(3600.0), ..opts(root.path()) }).unwrap();
        assert!(live.sessions[0].skipped.as_deref().unwrap().contains("being recorded"));
    }

    #[test]
    fn stage_options_and_their_errors() {
        let root = tempfile::tempdir().unwrap();
        fake_session(&root.path().join("a"), true);
        let mut o = opts(root.path());
        o.stage_args.insert("map".into(), vec!["--max-memory-gb".into(), "6".into(), "--poses".into(), "rtk".into()]);
        let p = plan(&o).unwrap();
        let map = p.task_at(Stage::Map, 0).unwrap();
        assert_eq!(map.mem_mb, 6 * 1024 + 256);
        assert!(!map.inputs.iter().any(|i| i.ends_with("eif.mcap")), "rtk poses do not read the fused trajectory");
        assert!(map.argv.ends_with(&["--poses".into(), "rtk".into()]));
        o.stage_args.insert("map".into(), vec!["--out".into(), "x".into()]);
        assert!(plan(&o).unwrap_err().to_string().contains("--out is set by the batch"));
        o.stage_args.clear();
        o.stage_args.insert("mesh".into(), vec![]);
        assert!(plan(&o).unwrap_err().to_string().contains("not among the planned stages"));
        let bad = root.path().join("bad");
        std::fs::create_dir_all(&bad).unwrap();
        std::fs::write(bad.join("session.toml"), "[session\n").unwrap();
        let p = plan(&opts(root.path())).unwrap();
        assert!(p.sessions.iter().find(|s| s.name == "bad").unwrap().skipped.as_deref().unwrap().contains("session.toml"));
    }
}
