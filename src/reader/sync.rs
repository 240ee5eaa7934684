//! Resynchronisation of free-running image streams onto one reference timeline.
//!
//! 1. **Clocks** ([`ClockFit`]): every image frame carries its device's counter (MCAP
//!    `sequence`) and its host receive time (`log_time`). A D435 stream runs at a fixed rate on
//!    the camera's own clock, so `log_time = a + P·seq + latency` with a latency that is never
//!    negative. The lower envelope of (seq, log_time) (the line below every point with the least
//!    total distance to them: a linear programme whose optimum is an edge of the lower convex
//!    hull) gives `a` (first frame's acquisition time plus the minimum latency, on the session
//!    clock) and `P` (the frame period on the session clock, i.e. the device clock's drift against
//!    the host). A frame's session time is `a + P·seq`: free of delivery jitter and of the online
//!    estimator's start-up transient. Where a stream does not fit a fixed rate (variable frame
//!    rate, too few frames), its `header.stamp` is used and the fit says so.
//!    The minimum latency itself is not observable from one-way receive times: it stays in every
//!    time as a constant bias of the device (as in `header.stamp`, see `docs/time-model.md`).
//!    A stream whose stamps are on the host clock already (manifest time domain `host`: a D435
//!    with librealsense global time, the box's setting) is fitted the same way to its
//!    `header.stamp` instead of its receive time (`stamp-envelope`): those stamps carry no
//!    latency, and the receive-time line would add the minimum latency back (15-35 ms).
//! 2. **Assignment** ([`assign`]): for each reference time, at most one frame of each other stream
//!    within the tolerance, each frame used at most once, chosen globally (the monotone one-to-one
//!    assignment with the most matches and then the least total |delta|), never filled in.
//! 3. **Poses**: trajectories (T265, fused `eif.mcap`, ground truth) interpolated at the
//!    reference times (linear position, SLERP orientation).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::geom::Pose;
use crate::reader::session::{ReaderError, SessionReader, FUSED_TRAJECTORY_FILE, FUSED_TRAJECTORY_TOPIC};
use crate::reader::trajectory::Trajectory;
use crate::session::ros2::decode;

pub const IMAGE_TYPE: &str = "sensor_msgs/msg/Image";
/// A pose further than this from both trajectory samples around it is not interpolated.
pub const POSE_MAX_GAP_NS: i64 = 100_000_000;

#[derive(Debug, thiserror::Error)]
pub enum SyncError {
    #[error(transparent)]
    Reader(#[from] ReaderError),
    #[error("unknown stream {name:?} (image streams of this session: {available})")]
    UnknownStream { name: String, available: String },
    #[error("{session}: the reference stream {topic} has no frames in the files (image streams with frames: {available}){losses}")]
    NoReferenceFrames { session: PathBuf, topic: String, available: String, losses: String },
    #[error("{session}: no image streams (the manifest declares none of type {IMAGE_TYPE})")]
    NoImageStreams { session: PathBuf },
    #[error("--tolerance {0} ms: must be positive and finite")]
    Tolerance(f64),
    #[error("--increment {0}: must be at least 1")]
    Increment(usize),
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
}

/// One recorded image frame: where it is and its times.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// Position among this stream's messages in read order (how the export finds it again).
    pub ordinal: u64,
    /// Device counter, unwrapped from the 32-bit MCAP `sequence`.
    pub seq: u64,
    pub stamp_ns: i64,
    pub log_ns: i64,
    /// Time on the session clock from the stream's [`ClockFit`].
    pub t_ns: i64,
}

/// How a stream's frame times were mapped to the session clock, and how well.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ClockFit {
    /// `counter-envelope` (the fit above on receive times), `stamp-envelope` (on host-clock
    /// stamps) or `header-stamp` (fallback).
    pub method: String,
    /// Why the fallback was taken (empty for a fit).
    pub note: String,
    /// Session time of counter value `seq0`, ns.
    pub offset_ns: i64,
    pub seq0: u64,
    /// Frame period on the session clock, ns.
    pub period_ns: f64,
    /// Device clock rate against the host: `period / nominal period - 1`, in ppm.
    pub drift_ppm: f64,
    /// Receive time minus fitted time (the latency above the minimum; with `stamp-envelope`
    /// the whole latency), ms: mean and max.
    pub excess_latency_mean_ms: f64,
    pub excess_latency_max_ms: f64,
    /// `header.stamp` minus fitted time (what the online estimator differed by), ms.
    pub stamp_minus_fit_mean_ms: f64,
    pub stamp_minus_fit_max_abs_ms: f64,
}

/// One image stream with its frames in session-time order.
#[derive(Debug, Clone)]
pub struct ImageStream {
    pub topic: String,
    /// `cam_front/color`: the topic without its leading `/` and its `/image_*` suffix.
    pub short: String,
    pub device: String,
    /// `color`, `depth`, `infra1`, `infra2` (the topic's middle part).
    pub kind: String,
    pub frame_id: String,
    pub nominal_period_ns: f64,
    pub frames: Vec<Frame>,
    /// Sum of sequence gaps (frames lost before the recorder).
    pub sequence_gaps: u64,
    pub clock: ClockFit,
}

/// The short name of an image topic: `/cam_front/color/image_raw` -> `cam_front/color`.
pub fn short_name(topic: &str) -> String {
    let t = topic.trim_start_matches('/');
    let t = t.strip_suffix("/image_raw").or_else(|| t.strip_suffix("/image_rect_raw")).unwrap_or(t);
    t.to_string()
}

/// Image topics of a session in name order: the manifest's, plus any image channel the files hold.
pub fn image_topics(session: &SessionReader) -> Vec<String> {
    session.manifest.streams.iter().filter(|(_, s)| s.ros_type == IMAGE_TYPE).map(|(t, _)| t.clone()).collect()
}

/// Resolves a user's stream name (topic, or short name, with or without a leading `/`).
pub fn resolve_stream(topics: &[String], name: &str) -> Result<String, SyncError> {
    let want = name.trim_start_matches('/');
    topics
        .iter()
        .find(|t| t.trim_start_matches('/') == want || short_name(t) == want)
        .cloned()
        .ok_or_else(|| SyncError::UnknownStream {
            name: name.into(),
            available: topics.iter().map(|t| short_name(t)).collect::<Vec<_>>().join(", "),
        })
}

/// Reads the times of every frame of `topics` (headers only are decoded).
/// Files that were damaged, truncated or not readable, with what happened.
pub type FileLosses = Vec<(PathBuf, String)>;

pub fn load_streams(session: &SessionReader, topics: &[String]) -> Result<(Vec<ImageStream>, FileLosses), SyncError> {
    #[derive(Default)]
    struct Raw {
        frames: Vec<(u32, i64, i64)>,
        frame_id: String,
    }
    let wanted: Vec<&str> = topics.iter().map(String::as_str).collect();
    let mut raw: BTreeMap<String, Raw> = topics.iter().map(|t| (t.clone(), Raw::default())).collect();
    let losses = session.read_tolerant(None, &wanted, |m| {
        let r = raw.get_mut(m.topic).expect("read only asked topics");
        let h = decode::header_of(m.data).map_err(|e| ReaderError::Decode {
            path: m.path.to_path_buf(),
            topic: m.topic.into(),
            index: r.frames.len() as u64,
            reason: e.to_string(),
        })?;
        if r.frames.is_empty() {
            r.frame_id = h.frame_id.to_string();
        }
        r.frames.push((m.sequence, h.stamp_ns, m.log_time as i64));
        Ok(())
    })?;
    let mut streams = Vec::new();
    for (topic, r) in raw {
        let info = session.manifest.streams.get(&topic);
        let short = short_name(&topic);
        let device = info.map(|s| s.device.clone()).unwrap_or_else(|| short.split('/').next().unwrap_or("").to_string());
        let kind = short.split('/').nth(1).unwrap_or("").to_string();
        let rate = info.map(|s| s.nominal_rate_hz).unwrap_or(0.0);
        let mut frames = Vec::with_capacity(r.frames.len());
        let mut unwrap = SeqUnwrap::default();
        for (ordinal, &(seq, stamp_ns, log_ns)) in r.frames.iter().enumerate() {
            frames.push(Frame { ordinal: ordinal as u64, seq: unwrap.next(seq), stamp_ns, log_ns, t_ns: stamp_ns });
        }
        let nominal_period_ns = if rate > 0.0 { 1e9 / rate } else { median_period(&frames) };
        let sequence_gaps = frames.windows(2).map(|w| w[1].seq.saturating_sub(w[0].seq + 1)).sum();
        let stamps_on_host = info.is_some_and(|s| s.time_domain == crate::sample::TimeDomain::Host);
        let clock = fit_clock(&mut frames, nominal_period_ns, stamps_on_host);
        frames.sort_by_key(|f| (f.t_ns, f.ordinal));
        let frame_id = if r.frame_id.is_empty() { info.map(|s| s.frame_id.clone()).unwrap_or_default() } else { r.frame_id };
        streams.push(ImageStream { topic, short, device, kind, frame_id, nominal_period_ns, frames, sequence_gaps, clock });
    }
    Ok((streams, losses.files))
}

/// 32-bit MCAP sequence numbers back to the device's counter (a wrap adds 2^32).
#[derive(Default)]
struct SeqUnwrap {
    last: Option<u32>,
    high: u64,
}

impl SeqUnwrap {
    fn next(&mut self, s: u32) -> u64 {
        if let Some(last) = self.last {
            // A drop of more than half the range is a wrap, not a reordering.
            if s < last && last - s > u32::MAX / 2 {
                self.high += 1 << 32;
            }
        }
        self.last = Some(s);
        self.high + s as u64
    }
}

fn median_period(frames: &[Frame]) -> f64 {
    let mut d: Vec<i64> = frames.windows(2).map(|w| w[1].stamp_ns - w[0].stamp_ns).filter(|d| *d > 0).collect();
    if d.is_empty() {
        return 0.0;
    }
    d.sort_unstable();
    d[d.len() / 2] as f64
}

/// The line `y = a + b·x` below every point with the least total vertical distance to them:
/// the lower-convex-hull edge above the mean abscissa. Points sorted by x, at least two distinct x.
pub fn lower_envelope(points: &[(f64, f64)]) -> Option<(f64, f64)> {
    let mut hull: Vec<(f64, f64)> = Vec::new();
    for &p in points {
        if let Some(last) = hull.last() {
            if last.0 == p.0 {
                // Same x: only the lower point can be on the lower hull.
                if p.1 < last.1 {
                    hull.pop();
                } else {
                    continue;
                }
            }
        }
        while hull.len() >= 2 {
            let (o, a) = (hull[hull.len() - 2], hull[hull.len() - 1]);
            // Keep a strictly convex lower chain: drop `a` when it is on or above o->p.
            if (a.0 - o.0) * (p.1 - o.1) - (a.1 - o.1) * (p.0 - o.0) <= 0.0 {
                hull.pop();
            } else {
                break;
            }
        }
        hull.push(p);
    }
    if hull.len() < 2 {
        return None;
    }
    let mean_x = points.iter().map(|p| p.0).sum::<f64>() / points.len() as f64;
    let k = hull.windows(2).position(|w| w[1].0 >= mean_x).unwrap_or(hull.len() - 2);
    let (p, q) = (hull[k], hull[k + 1]);
    let b = (q.1 - p.1) / (q.0 - p.0);
    Some((p.1 - b * p.0, b))
}

/// [`lower_envelope`] with the slope kept within `[b_lo, b_hi]`. The objective is convex in the
/// slope, so a constrained optimum lies on the nearer bound, with the offset then the lowest
/// point's. Returns the line and whether the bound was taken.
pub fn lower_envelope_bounded(points: &[(f64, f64)], b_lo: f64, b_hi: f64) -> Option<((f64, f64), bool)> {
    let (a, b) = lower_envelope(points)?;
    if (b_lo..=b_hi).contains(&b) {
        return Some(((a, b), false));
    }
    let b = b.clamp(b_lo, b_hi);
    let a = points.iter().map(|p| p.1 - b * p.0).fold(f64::INFINITY, f64::min);
    Some(((a, b), true))
}

/// Largest device clock rate error the fit accepts, as a fraction: crystal clocks are within
/// tens of ppm; a steeper envelope over a short span is latency noise, not drift.
pub const MAX_DRIFT: f64 = 100e-6;

/// Fits the stream's clock (module docs) and sets every frame's `t_ns`: the lower envelope of
/// receive times, or of the stamps when `stamps_on_host` (they are session-clock times already).
fn fit_clock(frames: &mut [Frame], nominal_period_ns: f64, stamps_on_host: bool) -> ClockFit {
    let fallback = |frames: &mut [Frame], note: String| {
        for f in frames.iter_mut() {
            f.t_ns = f.stamp_ns;
        }
        ClockFit {
            method: "header-stamp".into(),
            note,
            offset_ns: frames.first().map(|f| f.stamp_ns).unwrap_or(0),
            seq0: frames.first().map(|f| f.seq).unwrap_or(0),
            period_ns: nominal_period_ns,
            drift_ppm: 0.0,
            excess_latency_mean_ms: mean(frames.iter().map(|f| (f.log_ns - f.stamp_ns) as f64 / 1e6)),
            excess_latency_max_ms: frames.iter().map(|f| (f.log_ns - f.stamp_ns) as f64 / 1e6).fold(0.0, f64::max),
            stamp_minus_fit_mean_ms: 0.0,
            stamp_minus_fit_max_abs_ms: 0.0,
        }
    };
    if frames.len() < 10 {
        return fallback(frames, format!("{} frames: too few for a clock fit", frames.len()));
    }
    if nominal_period_ns.is_nan() || nominal_period_ns <= 0.0 {
        return fallback(frames, "no nominal rate".into());
    }
    let seq0 = frames.iter().map(|f| f.seq).min().unwrap_or(0);
    let observed = |f: &Frame| if stamps_on_host { f.stamp_ns } else { f.log_ns };
    let log0 = frames.iter().map(observed).min().unwrap_or(0);
    let mut pts: Vec<(f64, f64)> = frames.iter().map(|f| ((f.seq - seq0) as f64, (observed(f) - log0) as f64)).collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    let Some(((a, b), bounded)) = lower_envelope_bounded(&pts, nominal_period_ns * (1.0 - MAX_DRIFT), nominal_period_ns * (1.0 + MAX_DRIFT)) else {
        return fallback(frames, "counter does not advance".into());
    };
    let drift = b / nominal_period_ns - 1.0;
    // Relative to log0: an f64 holds epoch nanoseconds only to 256 ns.
    let fitted = |f: &Frame| log0 + (a + b * (f.seq - seq0) as f64).round() as i64;
    let excess: Vec<f64> = frames.iter().map(|f| (f.log_ns - fitted(f)) as f64 / 1e6).collect();
    let mut sorted = excess.clone();
    sorted.sort_by(f64::total_cmp);
    let mut above: Vec<f64> = frames.iter().map(|f| (observed(f) - fitted(f)) as f64 / 1e6).collect();
    above.sort_by(f64::total_cmp);
    let p95 = above[(above.len() * 95) / 100];
    // A fixed-rate stream: the period within 1000 ppm of nominal, and the fitted times (receive
    // times or stamps) near the line (95 % within half a period). Anything else is not this model.
    if p95 > nominal_period_ns / 2e6 {
        let what = if stamps_on_host { "stamps" } else { "receive times" };
        return fallback(
            frames,
            format!("not a fixed-rate stream: period {:.3} ms against nominal {:.3} ms, 95 % of {what} within {p95:.1} ms of the line", b / 1e6, nominal_period_ns / 1e6),
        );
    }
    let stamp_diff: Vec<f64> = frames.iter().map(|f| (f.stamp_ns - fitted(f)) as f64 / 1e6).collect();
    for f in frames.iter_mut() {
        f.t_ns = fitted(f);
    }
    ClockFit {
        method: if stamps_on_host { "stamp-envelope" } else { "counter-envelope" }.into(),
        note: if bounded { format!("drift not resolved over this span: held at the {:.0} ppm bound", drift * 1e6) } else { String::new() },
        offset_ns: log0 + a.round() as i64,
        seq0,
        period_ns: b,
        drift_ppm: drift * 1e6,
        excess_latency_mean_ms: mean(excess.iter().copied()),
        excess_latency_max_ms: sorted.last().copied().unwrap_or(0.0),
        stamp_minus_fit_mean_ms: mean(stamp_diff.iter().copied()),
        stamp_minus_fit_max_abs_ms: stamp_diff.iter().map(|d| d.abs()).fold(0.0, f64::max),
    }
}

fn mean(it: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = it.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { 0.0 } else { s / n as f64 }
}

/// The monotone one-to-one assignment of `candidates` to `reference` times (both sorted) within
/// `tol_ns`: no candidate is used twice, no two assignments cross, the number of matches is the
/// largest possible and, among those, the total |delta| the least. `result[i]` is the candidate
/// of reference `i`, or `None` (a miss).
pub fn assign(reference: &[i64], candidates: &[i64], tol_ns: i64) -> Vec<Option<usize>> {
    // Edges (i, j) with |c_j - r_i| <= tol; a chain of edges strictly increasing in i and j
    // is an assignment. Best chain by DP over i with a prefix-maximum (Fenwick) tree over j.
    type Score = (u64, i64); // (matches, -sum |delta|): compared lexicographically
    let m = candidates.len();
    let mut tree: Vec<Option<(Score, usize)>> = vec![None; m + 1];
    let query = |tree: &[Option<(Score, usize)>], j: usize| {
        // best over candidates 0..j (exclusive)
        let mut best: Option<(Score, usize)> = None;
        let mut k = j;
        while k > 0 {
            if let Some(v) = tree[k] {
                if best.is_none_or(|b| v.0 > b.0) {
                    best = Some(v);
                }
            }
            k &= k - 1;
        }
        best
    };
    // (reference, candidate, score, predecessor edge)
    let mut edges: Vec<(usize, usize, Score, Option<usize>)> = Vec::new();
    let mut lo = 0usize;
    for (i, &r) in reference.iter().enumerate() {
        while lo < m && candidates[lo] < r - tol_ns {
            lo += 1;
        }
        let start = edges.len();
        let mut j = lo;
        while j < m && candidates[j] <= r + tol_ns {
            let prev = query(&tree, j);
            let d = (candidates[j] - r).abs();
            let score = match prev {
                Some(((n, s), _)) => (n + 1, s - d),
                None => (1, -d),
            };
            edges.push((i, j, score, prev.map(|p| p.1)));
            j += 1;
        }
        // Insert after the whole group, so no chain uses reference i twice.
        for (e, &(_, j, score, _)) in edges.iter().enumerate().skip(start) {
            let mut k = j + 1;
            while k <= m {
                if tree[k].is_none_or(|b| score > b.0) {
                    tree[k] = Some((score, e));
                }
                k += k & k.wrapping_neg();
            }
        }
    }
    let mut out = vec![None; reference.len()];
    let mut best: Option<usize> = None;
    for (e, edge) in edges.iter().enumerate() {
        if best.is_none_or(|b| edge.2 > edges[b].2) {
            best = Some(e);
        }
    }
    while let Some(e) = best {
        let (i, j, _, prev) = edges[e];
        out[i] = Some(j);
        best = prev;
    }
    out
}

/// What to synchronise.
#[derive(Debug, Clone, Default)]
pub struct SyncOptions {
    /// Reference stream (topic or short name); default the front camera's colour, else the
    /// first colour stream.
    pub reference: Option<String>,
    /// Tolerance for every stream, ms; default half of each stream's frame period.
    pub tolerance_ms: Option<f64>,
    /// Use every N-th reference frame (1 = all).
    pub increment: usize,
    /// Streams to match (topics or short names); default every image stream.
    pub streams: Vec<String>,
}

/// One matched frame of a stream in a synchronised set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Index into the stream's `frames`.
    pub frame: usize,
    pub delta_ns: i64,
}

/// One synchronised set: a reference frame and, per stream, its match or a miss.
#[derive(Debug, Clone)]
pub struct SyncSet {
    /// Set number, from 0 in reference order.
    pub index: usize,
    pub t_ns: i64,
    /// Index into the reference stream's `frames`.
    pub reference_frame: usize,
    /// Per stream of [`SyncResult::streams`] (the reference included, with delta 0).
    pub members: Vec<Option<Match>>,
    /// Per trajectory of [`SyncResult::trajectories`].
    pub poses: Vec<Option<Pose>>,
}

/// A trajectory sampled at the reference times.
#[derive(Debug, Clone)]
pub struct PoseSource {
    /// `t265`, `eif`, `ground_truth`.
    pub name: String,
    pub topic: String,
    pub trajectory: Trajectory,
}

#[derive(Debug, Clone, Serialize)]
pub struct StreamSummary {
    pub stream: String,
    pub topic: String,
    pub device: String,
    pub frames: usize,
    pub sequence_gaps: u64,
    pub tolerance_ms: f64,
    pub matched: usize,
    pub missed: usize,
    pub matched_share: f64,
    pub mean_abs_delta_ms: f64,
    pub max_abs_delta_ms: f64,
    /// Frames of the stream no set uses.
    pub unused_frames: usize,
    pub clock: ClockFit,
}

#[derive(Debug, Clone, Serialize)]
pub struct DeviceClockSummary {
    pub device: String,
    /// Median drift of the device's fitted streams, ppm.
    pub drift_ppm: f64,
    /// Session time of the device's first frame minus its first receive time: the minimum
    /// latency is in every time of the device (not observable from receive times).
    pub streams_fitted: usize,
    pub streams_stamped: usize,
    /// Fitted minus receive time of the device's first frame, ms (start-up check).
    pub first_frame_fit_minus_log_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PoseSummary {
    pub name: String,
    pub topic: String,
    pub frame: String,
    pub child_frame: String,
    pub samples: usize,
    pub interpolated: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct SyncSummary {
    pub session: String,
    pub reference: String,
    pub reference_topic: String,
    pub increment: usize,
    pub sets: usize,
    pub clock_model: String,
    pub streams: Vec<StreamSummary>,
    pub devices: Vec<DeviceClockSummary>,
    pub poses: Vec<PoseSummary>,
    /// Image streams the manifest declares but the files hold no frame of.
    pub missing_streams: Vec<String>,
    /// Files that were damaged or truncated, and what was lost.
    pub losses: Vec<String>,
}

/// The result of a synchronisation: streams, sets, trajectories.
#[derive(Debug, Clone)]
pub struct SyncResult {
    pub session_dir: PathBuf,
    pub reference: usize,
    pub increment: usize,
    pub streams: Vec<ImageStream>,
    pub tolerances_ns: Vec<i64>,
    pub trajectories: Vec<PoseSource>,
    pub sets: Vec<SyncSet>,
    pub missing_streams: Vec<String>,
    pub losses: Vec<(PathBuf, String)>,
}

pub const CLOCK_MODEL: &str = "per stream: session time = a + P*seq, the lower envelope of (device counter, host \
receive time) (minimum-latency line; P = frame period on the session clock, drift = P/nominal - 1); \
header.stamp where a stream is not fixed-rate. The devices' minimum latency stays as a constant bias.";

/// Synchronises a session's image streams and samples its trajectories at the reference times.
pub fn synchronise(session: &SessionReader, opts: &SyncOptions) -> Result<SyncResult, SyncError> {
    let increment = opts.increment.max(1);
    if let Some(t) = opts.tolerance_ms {
        if !(t.is_finite() && t > 0.0) {
            return Err(SyncError::Tolerance(t));
        }
    }
    let all = image_topics(session);
    if all.is_empty() {
        return Err(SyncError::NoImageStreams { session: session.dir.clone() });
    }
    let reference_topic = match &opts.reference {
        Some(r) => resolve_stream(&all, r)?,
        None => all
            .iter()
            .find(|t| short_name(t) == "cam_front/color")
            .or_else(|| all.iter().find(|t| short_name(t).ends_with("/color")))
            .unwrap_or(&all[0])
            .clone(),
    };
    let mut topics = if opts.streams.is_empty() {
        all.clone()
    } else {
        opts.streams.iter().map(|s| resolve_stream(&all, s)).collect::<Result<Vec<_>, _>>()?
    };
    if !topics.contains(&reference_topic) {
        topics.push(reference_topic.clone());
    }
    topics.sort();
    topics.dedup();
    let (loaded, losses) = load_streams(session, &topics)?;
    let missing_streams: Vec<String> = loaded.iter().filter(|s| s.frames.is_empty()).map(|s| s.short.clone()).collect();
    let streams: Vec<ImageStream> = loaded.into_iter().filter(|s| !s.frames.is_empty()).collect();
    let Some(reference) = streams.iter().position(|s| s.topic == reference_topic) else {
        return Err(SyncError::NoReferenceFrames {
            session: session.dir.clone(),
            topic: reference_topic,
            available: streams.iter().map(|s| s.short.clone()).collect::<Vec<_>>().join(", "),
            losses: losses.iter().map(|(p, l)| format!("; {}: {l}", p.display())).collect(),
        });
    };
    let tolerances_ns: Vec<i64> = streams
        .iter()
        .map(|s| match opts.tolerance_ms {
            Some(ms) => (ms * 1e6).round() as i64,
            None => (s.nominal_period_ns / 2.0).floor() as i64,
        })
        .collect();
    let ref_frames: Vec<usize> = (0..streams[reference].frames.len()).step_by(increment).collect();
    let ref_times: Vec<i64> = ref_frames.iter().map(|&k| streams[reference].frames[k].t_ns).collect();
    let assignments: Vec<Vec<Option<usize>>> = streams
        .iter()
        .enumerate()
        .map(|(si, s)| {
            if si == reference {
                (0..ref_frames.len()).map(|i| Some(ref_frames[i])).collect()
            } else {
                let c: Vec<i64> = s.frames.iter().map(|f| f.t_ns).collect();
                assign(&ref_times, &c, tolerances_ns[si])
            }
        })
        .collect();
    let trajectories = load_trajectories(session)?;
    let sets = ref_frames
        .iter()
        .enumerate()
        .map(|(i, &rf)| {
            let t_ns = ref_times[i];
            let members = streams
                .iter()
                .enumerate()
                .map(|(si, s)| assignments[si][i].map(|j| Match { frame: j, delta_ns: s.frames[j].t_ns - t_ns }))
                .collect();
            let poses = trajectories.iter().map(|p| p.trajectory.interpolate(t_ns, POSE_MAX_GAP_NS)).collect();
            SyncSet { index: i, t_ns, reference_frame: rf, members, poses }
        })
        .collect();
    Ok(SyncResult { session_dir: session.dir.clone(), reference, increment, streams, tolerances_ns, trajectories, sets, missing_streams, losses })
}

/// The session's trajectories: T265 odometry, the fused `eif.mcap` when present, simulated
/// ground truth. A source the session does not have is left out.
pub fn load_trajectories(session: &SessionReader) -> Result<Vec<PoseSource>, SyncError> {
    let mut out = Vec::new();
    let mut sources: Vec<(&str, &str)> = Vec::new();
    for (topic, s) in &session.manifest.streams {
        if s.ros_type == "nav_msgs/msg/Odometry" {
            let name = if topic == "/ground_truth/odom" { "ground_truth" } else { s.device.as_str() };
            sources.push((name, topic.as_str()));
        }
    }
    if session.dir.join(FUSED_TRAJECTORY_FILE).is_file() {
        sources.push(("eif", FUSED_TRAJECTORY_TOPIC));
    }
    for (name, topic) in sources {
        match Trajectory::load_odometry_partial(session, topic, true) {
            Ok(t) if !t.is_empty() => out.push(PoseSource { name: name.into(), topic: topic.into(), trajectory: t }),
            Ok(_) | Err(ReaderError::NoSuchTopic { .. }) => tracing::warn!("{topic}: no poses in the files"),
            Err(e) => return Err(e.into()),
        }
    }
    Ok(out)
}

impl SyncResult {
    pub fn summary(&self) -> SyncSummary {
        let streams = self
            .streams
            .iter()
            .enumerate()
            .map(|(si, s)| {
                let deltas: Vec<f64> = self.sets.iter().filter_map(|set| set.members[si]).map(|m| m.delta_ns.abs() as f64 / 1e6).collect();
                let matched = deltas.len();
                StreamSummary {
                    stream: s.short.clone(),
                    topic: s.topic.clone(),
                    device: s.device.clone(),
                    frames: s.frames.len(),
                    sequence_gaps: s.sequence_gaps,
                    tolerance_ms: self.tolerances_ns[si] as f64 / 1e6,
                    matched,
                    missed: self.sets.len() - matched,
                    matched_share: if self.sets.is_empty() { 0.0 } else { matched as f64 / self.sets.len() as f64 },
                    mean_abs_delta_ms: mean(deltas.iter().copied()),
                    max_abs_delta_ms: deltas.iter().copied().fold(0.0, f64::max),
                    unused_frames: s.frames.len() - matched,
                    clock: s.clock.clone(),
                }
            })
            .collect();
        let mut devices: BTreeMap<&str, Vec<&ImageStream>> = BTreeMap::new();
        for s in &self.streams {
            devices.entry(&s.device).or_default().push(s);
        }
        let devices = devices
            .into_iter()
            .map(|(d, ss)| {
                let mut drifts: Vec<f64> = ss.iter().filter(|s| s.clock.method != "header-stamp").map(|s| s.clock.drift_ppm).collect();
                drifts.sort_by(f64::total_cmp);
                let first = ss.iter().flat_map(|s| s.frames.first()).min_by_key(|f| f.log_ns);
                DeviceClockSummary {
                    device: d.into(),
                    drift_ppm: drifts.get(drifts.len() / 2).copied().unwrap_or(0.0),
                    streams_fitted: drifts.len(),
                    streams_stamped: ss.len() - drifts.len(),
                    first_frame_fit_minus_log_ms: first.map(|f| (f.t_ns - f.log_ns) as f64 / 1e6).unwrap_or(0.0),
                }
            })
            .collect();
        let poses = self
            .trajectories
            .iter()
            .enumerate()
            .map(|(pi, p)| PoseSummary {
                name: p.name.clone(),
                topic: p.topic.clone(),
                frame: p.trajectory.frame.clone(),
                child_frame: p.trajectory.child_frame.clone(),
                samples: p.trajectory.samples.len(),
                interpolated: self.sets.iter().filter(|s| s.poses[pi].is_some()).count(),
            })
            .collect();
        SyncSummary {
            session: self.session_dir.display().to_string(),
            reference: self.streams[self.reference].short.clone(),
            reference_topic: self.streams[self.reference].topic.clone(),
            increment: self.increment,
            sets: self.sets.len(),
            clock_model: CLOCK_MODEL.into(),
            streams,
            devices,
            poses,
            missing_streams: self.missing_streams.clone(),
            losses: self.losses.iter().map(|(p, l)| format!("{}: {l}", p.display())).collect(),
        }
    }

    /// `sync.csv`: one row per set; per stream its matched frame's counter, session time and
    /// delta to the reference (ms), or `miss`; per trajectory the interpolated pose.
    pub fn to_csv(&self) -> String {
        use std::fmt::Write;
        let mut s = String::from("set,ref_t_ns");
        for st in &self.streams {
            let n = st.short.replace('/', "_");
            write!(s, ",{n}_seq,{n}_t_ns,{n}_delta_ms").unwrap();
        }
        for p in &self.trajectories {
            for c in ["x", "y", "z", "qw", "qx", "qy", "qz"] {
                write!(s, ",{}_{c}", p.name).unwrap();
            }
        }
        s.push('\n');
        for set in &self.sets {
            write!(s, "{},{}", set.index, set.t_ns).unwrap();
            for (si, m) in set.members.iter().enumerate() {
                match m {
                    Some(m) => {
                        let f = &self.streams[si].frames[m.frame];
                        write!(s, ",{},{},{:.3}", f.seq, f.t_ns, m.delta_ns as f64 / 1e6).unwrap()
                    }
                    None => s.push_str(",miss,miss,miss"),
                }
            }
            for p in &set.poses {
                match p {
                    Some(p) => {
                        let (t, q) = (p.translation, p.rotation);
                        write!(s, ",{:.6},{:.6},{:.6},{:.9},{:.9},{:.9},{:.9}", t.x, t.y, t.z, q.w, q.x, q.y, q.z).unwrap()
                    }
                    None => s.push_str(",,,,,,,"),
                }
            }
            s.push('\n');
        }
        s
    }

    /// Writes `sync.csv` and `sync.json` (the summary) into `dir`.
    pub fn write(&self, dir: &Path) -> Result<SyncSummary, SyncError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |e: std::io::Error| SyncError::Io { path: path.clone(), reason: e.to_string() }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let summary = self.summary();
        let csv = dir.join("sync.csv");
        std::fs::write(&csv, self.to_csv()).map_err(io(&csv))?;
        let json = dir.join("sync.json");
        let text = serde_json::to_string_pretty(&summary).expect("summary serialises");
        std::fs::write(&json, text + "\n").map_err(io(&json))?;
        Ok(summary)
    }
}

impl SyncSummary {
    pub fn to_text(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        writeln!(s, "reference {} ({}), {} sets (every {} frame{})", self.reference, self.reference_topic, self.sets, self.increment, if self.increment == 1 { "" } else { "s" }).unwrap();
        writeln!(s, "{:<22} {:>6} {:>5} {:>7} {:>7} {:>7} {:>8} {:>8} {:>9}  clock", "stream", "frames", "gaps", "tol ms", "matched", "share", "mean|d|", "max|d|", "drift ppm").unwrap();
        for st in &self.streams {
            writeln!(
                s,
                "{:<22} {:>6} {:>5} {:>7.2} {:>7} {:>6.1}% {:>8.3} {:>8.3} {:>9.2}  {}",
                st.stream, st.frames, st.sequence_gaps, st.tolerance_ms, st.matched, st.matched_share * 100.0,
                st.mean_abs_delta_ms, st.max_abs_delta_ms, st.clock.drift_ppm, st.clock.method
            )
            .unwrap();
        }
        for p in &self.poses {
            writeln!(s, "poses {} ({}, {} in {}): {} of {} sets", p.name, p.topic, p.child_frame, p.frame, p.interpolated, self.sets).unwrap();
        }
        for m in &self.missing_streams {
            writeln!(s, "missing: {m} (declared, no frames in the files)").unwrap();
        }
        for l in &self.losses {
            writeln!(s, "lost: {l}").unwrap();
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn assignment_is_one_to_one_and_prefers_more_matches_then_smaller_deltas() {
        // Greedy nearest would give candidate 1 (at 12) to reference 0 (at 10) and leave
        // reference 1 (at 20) without: the global assignment matches both.
        let r = [10, 20];
        let c = [0, 12];
        assert_eq!(assign(&r, &c, 10), vec![Some(0), Some(1)]);
        // One candidate between two references: used once, by the nearer.
        assert_eq!(assign(&[0, 10], &[6], 5), vec![None, Some(0)]);
        // Nothing within tolerance: a miss, not a neighbour.
        assert_eq!(assign(&[0, 100], &[50], 10), vec![None, None]);
        assert_eq!(assign(&[], &[1, 2], 10), Vec::<Option<usize>>::new());
        assert_eq!(assign(&[1, 2], &[], 10), vec![None, None]);
    }

    #[test]
    fn assignment_on_random_streams_never_reuses_and_stays_within_tolerance() {
        let mut x = 99u64;
        let mut rnd = || {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (x >> 33) as i64
        };
        for _ in 0..200 {
            let n = (rnd() % 60) as usize;
            let mut r: Vec<i64> = (0..n).map(|k| k as i64 * 66_000 + rnd() % 3000).collect();
            let mut c: Vec<i64> = Vec::new();
            for k in 0..n as i64 {
                if rnd() % 10 != 0 {
                    c.push(k * 66_700 + 20_000 + rnd() % 9000);
                }
            }
            r.sort();
            c.sort();
            let tol = 33_000;
            let a = assign(&r, &c, tol);
            let mut used = std::collections::HashSet::new();
            let mut last = None;
            for (i, m) in a.iter().enumerate() {
                if let Some(j) = *m {
                    assert!(used.insert(j), "candidate {j} used twice");
                    assert!((c[j] - r[i]).abs() <= tol);
                    assert!(last.is_none_or(|l| j > l), "crossing");
                    last = Some(j);
                }
            }
            // Maximum matching size: compare with a brute-force greedy on an interval order
            // (for intervals of equal width, earliest-candidate greedy is maximum).
            let mut greedy = 0;
            let mut j = 0;
            for &ri in &r {
                while j < c.len() && c[j] < ri - tol {
                    j += 1;
                }
                if j < c.len() && c[j] <= ri + tol {
                    greedy += 1;
                    j += 1;
                }
            }
            assert_eq!(a.iter().flatten().count(), greedy);
        }
    }

    #[test]
    fn lower_envelope_finds_the_minimum_latency_line() {
        let mut x = 7u64;
        let pts: Vec<(f64, f64)> = (0..500)
            .map(|k| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let lat = 15e6 + ((x >> 40) % 20_000_000) as f64;
                (k as f64, 1e9 + 66_668_000.0 * k as f64 + lat)
            })
            .collect();
        let (a, b) = lower_envelope(&pts).unwrap();
        assert!((b - 66_668_000.0).abs() < 2_000.0, "period {b}");
        assert!((a - 1e9 - 15e6).abs() < 1e6, "offset {a}");
        for p in &pts {
            assert!(p.1 >= a + b * p.0 - 1e-3);
        }
        assert!(lower_envelope(&[(1.0, 2.0)]).is_none());
    }

    #[test]
    fn host_clock_stamps_are_fitted_on_the_stamps_not_the_receive_times() {
        // A global-time camera at 15 fps with 20 ppm of drift: stamps within 1.5 ms of the
        // acquisition, receive times 15-35 ms after it.
        let mut rng = crate::sim::rng::Rng::new(7);
        let mut uniform = || rng.uniform();
        let (t0, period) = (1_700_000_000_000_000_000i64, 1e9 / 15.0 * (1.0 + 20e-6));
        let acq: Vec<i64> = (0..200).map(|k| t0 + (k as f64 * period) as i64).collect();
        let frames = |on_host: bool, uniform: &mut dyn FnMut() -> f64| -> (Vec<Frame>, ClockFit) {
            let mut f: Vec<Frame> = acq
                .iter()
                .enumerate()
                .map(|(k, &t)| {
                    let stamp = t + ((uniform() - 0.5) * 3e6) as i64;
                    Frame { ordinal: k as u64, seq: k as u64, stamp_ns: stamp, log_ns: t + (15e6 + uniform() * 20e6) as i64, t_ns: stamp }
                })
                .collect();
            let c = fit_clock(&mut f, 1e9 / 15.0, on_host);
            (f, c)
        };
        let (f, c) = frames(true, &mut uniform);
        assert_eq!(c.method, "stamp-envelope", "{c:?}");
        assert!((c.drift_ppm - 20.0).abs() < 15.0, "{c:?}");
        for (fr, &t) in f.iter().zip(&acq) {
            assert!((fr.t_ns - t).abs() < 2_000_000, "fitted {} vs acquisition {t}", fr.t_ns);
        }
        assert!(c.excess_latency_mean_ms > 15.0 && c.stamp_minus_fit_max_abs_ms < 3.5, "{c:?}");
        // The receive-time fit of the same stream keeps the minimum latency (what it must not be used for).
        let (f, c) = frames(false, &mut uniform);
        assert_eq!(c.method, "counter-envelope");
        assert!(f.iter().zip(&acq).all(|(fr, &t)| fr.t_ns - t > 14_000_000), "{c:?}");
    }

    #[test]
    fn sequence_numbers_unwrap_past_32_bits() {
        let mut u = SeqUnwrap::default();
        assert_eq!(u.next(u32::MAX - 1), u32::MAX as u64 - 1);
        assert_eq!(u.next(1), (1u64 << 32) + 1);
        assert_eq!(short_name("/cam_front/depth/image_rect_raw"), "cam_front/depth");
        let topics = vec!["/cam_front/color/image_raw".to_string()];
        assert_eq!(resolve_stream(&topics, "cam_front/color").unwrap(), topics[0]);
        assert_eq!(resolve_stream(&topics, "/cam_front/color/image_raw").unwrap(), topics[0]);
        match resolve_stream(&topics, "cam_back/color") {
            Err(SyncError::UnknownStream { available, .. }) => assert_eq!(available, "cam_front/color"),
            other => panic!("{other:?}"),
        }
    }

    /// Sequence numbers and receive times of a stream read straight from the MCAP files (not
    /// through the sync code).
    fn raw_frames(session: &SessionReader, topic: &str) -> Vec<(u64, i64)> {
        let mut v = Vec::new();
        session.read(&[topic], |m| {
            v.push((m.sequence as u64, m.log_time as i64));
            Ok(())
        })
        .unwrap();
        v
    }

    #[test]
    fn simulated_session_frames_are_matched_once_and_misses_are_the_dropped_frames() {
        let dir = crate::reader::test_session::dir();
        let session = SessionReader::open(&dir).unwrap();
        let mut checked = 0;
        for tolerance_ms in [None, Some(20.0)] {
        let result = synchronise(&session, &SyncOptions { increment: 1, tolerance_ms, ..SyncOptions::default() }).unwrap();
        let reference = &result.streams[result.reference];
        assert_eq!(reference.topic, "/cam_front/color/image_raw");
        assert_eq!(result.sets.len(), reference.frames.len());
        let ref_raw = raw_frames(&session, &reference.topic);
        let total_gaps: u64 = result.streams.iter().map(|s| s.sequence_gaps).sum();
        assert!(total_gaps >= 10, "the test session should drop frames: {total_gaps} gaps");
        for (si, s) in result.streams.iter().enumerate() {
            let tol = result.tolerances_ns[si];
            // No frame used twice; every delta within tolerance; the reference matches itself.
            let mut used = std::collections::HashSet::new();
            for set in &result.sets {
                if let Some(m) = set.members[si] {
                    assert!(used.insert(m.frame), "{}: frame {} used twice", s.short, m.frame);
                    assert!(m.delta_ns.abs() <= tol, "{}: delta {} beyond {tol}", s.short, m.delta_ns);
                    if si == result.reference {
                        assert_eq!(m.delta_ns, 0);
                    }
                }
            }
            // Independent expectation from the files: an ordinary least-squares line of receive
            // time on the counter for both streams (mean latency is the same for every camera),
            // gives each reference frame's nearest counter value of this stream. Present: that
            // frame is the match; absent (a sequence gap) or outside the recording: a miss.
            let raw = raw_frames(&session, &s.topic);
            let fit = |v: &[(u64, i64)]| {
                let n = v.len() as f64;
                let (mx, my) = (v.iter().map(|p| p.0 as f64).sum::<f64>() / n, v.iter().map(|p| (p.1 - v[0].1) as f64).sum::<f64>() / n);
                let b = v.iter().map(|p| (p.0 as f64 - mx) * ((p.1 - v[0].1) as f64 - my)).sum::<f64>()
                    / v.iter().map(|p| (p.0 as f64 - mx).powi(2)).sum::<f64>();
                (v[0].1 as f64 + my - b * mx, b)
            };
            let (ra, rb) = fit(&ref_raw);
            let (a, b) = fit(&raw);
            let present: std::collections::HashSet<u64> = raw.iter().map(|p| p.0).collect();
            let (lo, hi) = (raw.iter().map(|p| p.0).min().unwrap(), raw.iter().map(|p| p.0).max().unwrap());
            let (mut expected_misses, mut misses, mut ambiguous) = (0, 0, 0);
            for set in &result.sets {
                let r = ra + rb * reference.frames[set.reference_frame].seq as f64;
                let k = ((r - a) / b).round();
                let pred = (a + b * k - r).abs();
                if (pred - tol as f64).abs() < 3e6 {
                    ambiguous += 1; // too near the tolerance for this independent estimate
                    continue;
                }
                let k = k as i64;
                let expect = (pred < tol as f64 && k >= lo as i64 && k <= hi as i64 && present.contains(&(k as u64))).then_some(k as u64);
                let got = set.members[si].map(|m| s.frames[m.frame].seq);
                assert_eq!(got, expect, "{} set {}", s.short, set.index);
                expected_misses += expect.is_none() as usize;
                misses += got.is_none() as usize;
                checked += 1;
            }
            assert_eq!(misses, expected_misses, "{}", s.short);
            tracing::debug!("{}: {ambiguous} sets too near the tolerance to check", s.short);
        }
        }
        assert!(checked > 800, "only {checked} of 2 x 12 streams x 45 sets checked");
        let result = synchronise(&session, &SyncOptions { increment: 1, ..SyncOptions::default() }).unwrap();
        // Summary and CSV agree with the sets.
        let summary = result.summary();
        for (si, st) in summary.streams.iter().enumerate() {
            assert_eq!(st.matched + st.missed, result.sets.len());
            assert_eq!(st.matched, result.sets.iter().filter(|s| s.members[si].is_some()).count());
            assert!(st.clock.method == "counter-envelope", "{}: {:?}", st.stream, st.clock);
            assert!(st.clock.drift_ppm.abs() <= 100.0 + 1e-6);
        }
        let csv = result.to_csv();
        assert_eq!(csv.lines().count(), result.sets.len() + 1);
        let misses_in_csv = csv.matches(",miss,miss,miss").count();
        assert_eq!(misses_in_csv, summary.streams.iter().map(|s| s.missed).sum::<usize>());
        // Poses: ground truth and T265 at every reference time of this 3 s session.
        assert!(summary.poses.iter().any(|p| p.name == "t265" && p.interpolated == result.sets.len()));
        assert!(summary.poses.iter().any(|p| p.name == "ground_truth" && p.interpolated == result.sets.len()));
    }

    #[test]
    fn fitted_times_are_nearer_the_acquisition_than_the_online_stamps() {
        // The simulator stamps ground truth exactly; the frames' acquisition times are not in the
        // files, but the start-up transient of the online estimator is: the fit removes it, so
        // fitted times are a line in the counter, while early stamps are late.
        let dir = crate::reader::test_session::dir();
        let session = SessionReader::open(&dir).unwrap();
        let (streams, losses) = load_streams(&session, &["/cam_left/depth/image_rect_raw".to_string()]).unwrap();
        assert!(losses.is_empty());
        let s = &streams[0];
        let period = s.clock.period_ns;
        assert!((period / (1e9 / 15.0) - 1.0).abs() <= MAX_DRIFT + 1e-12);
        for w in s.frames.windows(2) {
            let d = (w[1].t_ns - w[0].t_ns) as f64 - period * (w[1].seq - w[0].seq) as f64;
            assert!(d.abs() < 2.0, "fitted times on a line: {d} ns");
        }
        // Every receive time is at or after the fitted time (it is the lower envelope).
        assert!(s.frames.iter().all(|f| f.log_ns >= f.t_ns - 1));
        assert!(s.clock.stamp_minus_fit_max_abs_ms < 20.0);
    }

    #[test]
    fn bad_names_and_missing_reference_give_clear_errors() {
        let dir = crate::reader::test_session::dir();
        let session = SessionReader::open(&dir).unwrap();
        match synchronise(&session, &SyncOptions { reference: Some("cam_back/color".into()), ..SyncOptions::default() }) {
            Err(SyncError::UnknownStream { available, .. }) => assert!(available.contains("cam_front/color") && available.contains("cam_left/depth")),
            other => panic!("{other:?}"),
        }
        assert!(matches!(synchronise(&session, &SyncOptions { tolerance_ms: Some(-1.0), ..SyncOptions::default() }), Err(SyncError::Tolerance(_))));
        // A session whose front camera file is gone: the reference has no frames.
        let tmp = tempfile::tempdir().unwrap();
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_file() && p.file_name().unwrap() != "cam_front.mcap" {
                std::fs::copy(&p, tmp.path().join(p.file_name().unwrap())).unwrap();
            }
        }
        let partial = SessionReader::open(tmp.path()).unwrap();
        let e = synchronise(&partial, &SyncOptions::default()).unwrap_err();
        assert!(matches!(e, SyncError::NoReferenceFrames { .. }), "{e}");
        assert!(e.to_string().contains("cam_left/color"), "{e}");
        // With another reference the partial session synchronises and lists what is missing.
        let r = synchronise(&partial, &SyncOptions { reference: Some("cam_left/color".into()), ..SyncOptions::default() }).unwrap();
        assert!(r.missing_streams.contains(&"cam_front/color".to_string()));
        assert!(!r.sets.is_empty());
    }
}

