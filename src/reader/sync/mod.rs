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

mod assign;
mod clock;
mod summary;

use std::collections::BTreeMap;
use std::path::PathBuf;

pub use assign::assign;
pub use clock::{lower_envelope, lower_envelope_bounded, ClockFit, MAX_DRIFT};
use clock::{fit_clock, median_period, SeqUnwrap};
pub use summary::{DeviceClockSummary, PoseSummary, StreamSummary, SyncSummary, CLOCK_MODEL};

use crate::geom::Pose;
use crate::reader::session::{ReaderError, SessionReader, FUSED_TRAJECTORY_FILE, FUSED_TRAJECTORY_TOPIC, SMOOTHED_TRAJECTORY_TOPIC};
use crate::reader::poses::{PoseSource, TRUTH_TOPIC};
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
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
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
    let losses = session.read_tolerant(None, &wanted, |m| -> Result<(), SyncError> {
        let r = raw.get_mut(m.topic).expect("read only asked topics");
        let h = decode::header_of(m.data).map_err(|e| m.decode_error(r.frames.len() as u64, e))?;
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
pub struct NamedTrajectory {
    /// `t265`, `eif`, `ground-truth`.
    pub name: String,
    pub topic: String,
    pub trajectory: Trajectory,
}

#[derive(Debug, Clone)]
pub struct SyncResult {
    pub session_dir: PathBuf,
    pub reference: usize,
    pub increment: usize,
    pub streams: Vec<ImageStream>,
    pub tolerances_ns: Vec<i64>,
    pub trajectories: Vec<NamedTrajectory>,
    pub sets: Vec<SyncSet>,
    pub missing_streams: Vec<String>,
    pub losses: Vec<(PathBuf, String)>,
}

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

/// The session's trajectories: T265 odometry, the fused `eif.mcap` when present (the causal
/// `eif` and the smoothed `smoothed`), simulated ground truth. A source the session does not
/// have is left out (an `eif.mcap` from before the smoother has no `smoothed`: said in a log line).
pub fn load_trajectories(session: &SessionReader) -> Result<Vec<NamedTrajectory>, SyncError> {
    let mut out = Vec::new();
    let mut sources: Vec<(&str, &str)> = Vec::new();
    for (topic, s) in &session.manifest.streams {
        if s.ros_type == "nav_msgs/msg/Odometry" {
            let name = if topic == TRUTH_TOPIC { PoseSource::GroundTruth.as_str() } else { s.device.as_str() };
            sources.push((name, topic.as_str()));
        }
    }
    if session.dir.join(FUSED_TRAJECTORY_FILE).is_file() {
        sources.push((PoseSource::Eif.as_str(), FUSED_TRAJECTORY_TOPIC));
        sources.push((PoseSource::Smoothed.as_str(), SMOOTHED_TRAJECTORY_TOPIC));
    }
    for (name, topic) in sources {
        match Trajectory::load_odometry_partial(session, topic, true) {
            Ok(t) if !t.is_empty() => out.push(NamedTrajectory { name: name.into(), topic: topic.into(), trajectory: t }),
            Err(ReaderError::NoSuchTopic { .. }) if topic == SMOOTHED_TRAJECTORY_TOPIC => {
                tracing::warn!("{FUSED_TRAJECTORY_FILE} has no smoothed track {topic} (fused before the smoother; run `sensorbox fuse` again for it): the causal eif poses only")
            }
            Ok(_) | Err(ReaderError::NoSuchTopic { .. }) => tracing::warn!("{topic}: no poses in the files"),
            Err(e) => return Err(e.into()),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_names_resolve_by_topic_or_short_name() {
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
        session.read(&[topic], |m| -> Result<(), ReaderError> {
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
        assert!(summary.poses.iter().any(|p| p.name == "ground-truth" && p.interpolated == result.sets.len()));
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
