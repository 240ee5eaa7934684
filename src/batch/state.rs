//! Task states (`DIR/state/<task>.json`, written by whoever runs the task), the status of a
//! plan, and the summary of every session (from the stages' own report.json / map.json).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::plan::{state_dir, Plan, Stage, Task};
use super::{BatchError, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskState {
    Pending,
    Running,
    Done,
    Failed,
    Skipped,
}

impl TaskState {
    pub fn as_str(self) -> &'static str {
        match self {
            TaskState::Pending => "pending",
            TaskState::Running => "running",
            TaskState::Done => "done",
            TaskState::Failed => "failed",
            TaskState::Skipped => "skipped",
        }
    }
    pub fn is_final(self) -> bool {
        matches!(self, TaskState::Done | TaskState::Failed | TaskState::Skipped)
    }
}

/// The record of one task's last attempt.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StateRecord {
    pub state: TaskState,
    pub exit_code: Option<i32>,
    pub seconds: Option<f64>,
    pub error: Option<String>,
    /// Done without running: its stamp matched.
    #[serde(default)]
    pub up_to_date: bool,
    pub host: String,
    pub pid: u32,
    /// `JOBID_INDEX` under Slurm.
    pub job: Option<String>,
    pub updated_utc: String,
}

impl StateRecord {
    pub fn new(state: TaskState) -> StateRecord {
        StateRecord {
            state,
            exit_code: None,
            seconds: None,
            error: None,
            up_to_date: false,
            host: hostname(),
            pid: std::process::id(),
            job: slurm_job_from_env(),
            updated_utc: super::now_utc(),
        }
    }
}

pub fn hostname() -> String {
    let mut buf = [0u8; 256];
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr() as *mut libc::c_char, buf.len()) } == 0;
    let n = buf.iter().position(|&b| b == 0).unwrap_or(0);
    if ok { String::from_utf8_lossy(&buf[..n]).into_owned() } else { "unknown".into() }
}

fn slurm_job_from_env() -> Option<String> {
    let job = std::env::var("SLURM_ARRAY_JOB_ID").ok()?;
    Some(match std::env::var("SLURM_ARRAY_TASK_ID") {
        Ok(i) => format!("{job}_{i}"),
        Err(_) => job,
    })
}

pub fn state_path(dir: &Path, task: &Task) -> PathBuf {
    state_dir(dir).join(format!("{}.json", task.id))
}

pub fn write_state(dir: &Path, task: &Task, rec: &StateRecord) -> Result<()> {
    let path = state_path(dir, task);
    let bytes = serde_json::to_vec_pretty(rec).map_err(|source| BatchError::Json { path: path.clone(), source })?;
    super::write_atomic(&path, &bytes)
}

pub fn read_state(dir: &Path, task: &Task) -> Option<StateRecord> {
    serde_json::from_slice(&std::fs::read(state_path(dir, task)).ok()?).ok()
}

pub fn clear_state(dir: &Path, task: &Task) {
    let _ = std::fs::remove_file(state_path(dir, task));
}

/// One task as `batch status --json` shows it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskStatus {
    pub session: String,
    pub stage: Stage,
    pub state: TaskState,
    pub exit_code: Option<i32>,
    pub seconds: Option<f64>,
    pub error: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StatusReport {
    pub tasks: Vec<TaskStatus>,
}

/// Each task's state: its record, else done when it was up to date at planning, else skipped
/// when a task it depends on failed or was skipped (never left pending), else pending. A
/// `running` record without a run holding the plan's lock was interrupted: failed.
pub fn status(plan: &Plan, dir: &Path) -> StatusReport {
    let run_active = super::lock::is_held(dir);
    let mut by_id: BTreeMap<&str, TaskStatus> = BTreeMap::new();
    let mut tasks = Vec::with_capacity(plan.tasks.len());
    for t in &plan.tasks {
        let rec = read_state(dir, t);
        let mut st = TaskStatus { session: t.session.clone(), stage: t.stage, state: TaskState::Pending, exit_code: None, seconds: None, error: None };
        match rec {
            Some(r) if r.state == TaskState::Running && !run_active => {
                st.state = TaskState::Failed;
                st.error = Some(format!("interrupted: its run ended while it ran (on {}, pid {})", r.host, r.pid));
            }
            Some(r) => {
                st.state = r.state;
                st.exit_code = r.exit_code;
                st.seconds = r.seconds;
                st.error = r.error;
            }
            None if t.done => {
                st.state = TaskState::Done;
                st.exit_code = Some(0);
            }
            None => {}
        }
        if !st.state.is_final() || st.state == TaskState::Skipped {
            // A skipped dependency already says which task failed and why.
            let why = t.after.iter().filter_map(|a| by_id.get(a.as_str())).find_map(|d| match d.state {
                TaskState::Failed => Some(format!("{} failed: {}", d.stage.as_str(), d.error.as_deref().unwrap_or("no error recorded"))),
                TaskState::Skipped => Some(d.error.clone().unwrap_or_default()),
                _ => None,
            });
            if let Some(why) = why {
                st.state = TaskState::Skipped;
                st.exit_code = None;
                st.seconds = None;
                st.error = Some(why);
            }
        }
        by_id.insert(&t.id, st.clone());
        tasks.push(st);
    }
    StatusReport { tasks }
}

impl StatusReport {
    pub fn count(&self, s: TaskState) -> usize {
        self.tasks.iter().filter(|t| t.state == s).count()
    }

    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let w = self.tasks.iter().map(|t| t.session.len()).max().unwrap_or(7).max(7);
        let _ = writeln!(s, "{:<w$}  {:<7}  {:<7}  {:>4}  {:>8}  error", "session", "stage", "state", "exit", "seconds");
        for t in &self.tasks {
            let _ = writeln!(
                s,
                "{:<w$}  {:<7}  {:<7}  {:>4}  {:>8}  {}",
                t.session,
                t.stage.as_str(),
                t.state.as_str(),
                t.exit_code.map(|c| c.to_string()).unwrap_or_else(|| "-".into()),
                t.seconds.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into()),
                t.error.as_deref().unwrap_or("")
            );
        }
        let _ = writeln!(
            s,
            "\n{} tasks: {} done, {} failed, {} skipped, {} running, {} pending",
            self.tasks.len(),
            self.count(TaskState::Done),
            self.count(TaskState::Failed),
            self.count(TaskState::Skipped),
            self.count(TaskState::Running),
            self.count(TaskState::Pending)
        );
        s
    }
}

/// One session's line of the season summary.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SessionSummary {
    pub session: String,
    pub path: PathBuf,
    /// Bytes recorded.
    pub bytes: u64,
    pub duration_s: Option<f64>,
    /// EIF position error against ground truth (simulated sessions), RMSE, metres.
    pub ape_rmse_m: Option<f64>,
    /// The RTS-smoothed path's APE RMSE (what `map` and `export` use by default), metres; none
    /// for a session fused before the smoother.
    pub smoothed_ape_rmse_m: Option<f64>,
    /// EIF sigma_U (paper Table 1), metres.
    pub sigma_u_m: Option<f64>,
    /// Share of the time with RTK fixed.
    pub rtk_fixed_share: Option<f64>,
    pub voxels: Option<u64>,
    /// Bytes the stages wrote into the session.
    pub output_bytes: u64,
    /// `stage: error` of failed and skipped tasks, and why a session got no tasks.
    pub failures: Vec<String>,
}

pub fn summary(plan: &Plan, status: &StatusReport) -> Vec<SessionSummary> {
    let mut out = Vec::with_capacity(plan.sessions.len());
    for s in &plan.sessions {
        let mut row = SessionSummary {
            session: s.name.clone(),
            path: s.path.clone(),
            bytes: s.bytes,
            duration_s: None,
            ape_rmse_m: None,
            smoothed_ape_rmse_m: None,
            sigma_u_m: None,
            rtk_fixed_share: None,
            voxels: None,
            output_bytes: 0,
            failures: s.skipped.iter().map(|r| format!("not planned: {r}")).collect(),
        };
        for (t, st) in plan.tasks.iter().zip(&status.tasks).filter(|(t, _)| t.session_index == s.index) {
            if matches!(st.state, TaskState::Failed | TaskState::Skipped) {
                row.failures.push(format!("{}: {}", t.stage.as_str(), st.error.as_deref().unwrap_or(st.state.as_str())));
            }
            if st.state != TaskState::Done {
                continue;
            }
            for o in &t.outputs {
                row.output_bytes += tree_bytes(o);
            }
            let Some(dir) = &t.out_dir else { continue };
            match t.stage {
                Stage::Fuse => {
                    if let Ok(r) = serde_json::from_slice::<serde_json::Value>(&std::fs::read(dir.join("report.json")).unwrap_or_default()) {
                        row.duration_s = r["duration_s"].as_f64();
                        row.ape_rmse_m = r["sources"]["eif"]["ape_rmse"].as_f64();
                        row.smoothed_ape_rmse_m = r["sources"]["smoothed"]["ape_rmse"].as_f64();
                        row.sigma_u_m = r["sources"]["eif"]["sigma_U"].as_f64();
                        let rtk = r["rtk_time_s"].as_object();
                        let total: f64 = rtk.iter().flat_map(|m| m.values()).filter_map(|v| v.as_f64()).sum();
                        row.rtk_fixed_share = rtk.and_then(|m| m.get("fixed")).and_then(|v| v.as_f64()).filter(|_| total > 0.0).map(|f| f / total);
                    }
                }
                Stage::Map => {
                    if let Ok(r) = serde_json::from_slice::<serde_json::Value>(&std::fs::read(dir.join("map.json")).unwrap_or_default()) {
                        row.voxels = r["voxels"].as_u64();
                    }
                }
                _ => {}
            }
        }
        out.push(row);
    }
    out
}

fn tree_bytes(p: &Path) -> u64 {
    match std::fs::symlink_metadata(p) {
        Ok(m) if m.is_dir() => std::fs::read_dir(p).into_iter().flatten().flatten().map(|e| tree_bytes(&e.path())).sum(),
        Ok(m) => m.len(),
        Err(_) => 0,
    }
}

pub fn summary_markdown(rows: &[SessionSummary]) -> String {
    let f = |x: Option<f64>, scale: f64, prec: usize| x.map(|v| format!("{:.prec$}", v * scale)).unwrap_or_else(|| "-".into());
    let mut s = String::from("| session | GB | duration [s] | APE RMSE [m] | smoothed APE RMSE [m] | sigma_U [m] | RTK fixed [%] | voxels | output GB | failures |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---|\n");
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {:.2} | {} | {} | {} | {} | {} | {} | {:.2} | {} |",
            r.session,
            r.bytes as f64 / 1e9,
            f(r.duration_s, 1.0, 1),
            f(r.ape_rmse_m, 1.0, 3),
            f(r.smoothed_ape_rmse_m, 1.0, 3),
            f(r.sigma_u_m, 1.0, 3),
            f(r.rtk_fixed_share, 100.0, 0),
            r.voxels.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            r.output_bytes as f64 / 1e9,
            if r.failures.is_empty() { "".to_string() } else { r.failures.join("; ").replace('|', "\\|") }
        );
    }
    s
}

/// Writes `DIR/summary.md` and `DIR/summary.json`.
pub fn write_summary(plan: &Plan, dir: &Path, status: &StatusReport) -> Result<Vec<SessionSummary>> {
    let rows = summary(plan, status);
    super::write_atomic(&dir.join("summary.md"), summary_markdown(&rows).as_bytes())?;
    let path = dir.join("summary.json");
    let json = serde_json::to_vec_pretty(&serde_json::json!({ "sessions": rows })).map_err(|source| BatchError::Json { path: path.clone(), source })?;
    super::write_atomic(&path, &json)?;
    Ok(rows)
}
