//! Opening a session for the reader stage: its manifest, its files per device, and its messages
//! by topic. Works on unfinished and truncated files (through [`crate::session::scan`]):
//! what a damaged chunk held is lost and counted, the rest is read.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use mcap::records;

use crate::session::scan::{self, ChannelInfo, ScanError, ScanVisitor, Stop};
use crate::session::manifest::{Manifest, ManifestError};
use crate::session::ros2::cdr::CdrError;

/// Derived files the reader stage writes into a session folder (beside the device files).
pub const FUSED_TRAJECTORY_FILE: &str = "eif.mcap";
/// Topic of the fused trajectory: `nav_msgs/Odometry` of `sb` in `w`.
pub const FUSED_TRAJECTORY_TOPIC: &str = crate::session::topics::EIF_ODOM;
/// Topic of the smoothed trajectory in the same file (`nav_msgs/Odometry` of `sb` in `w`;
/// absent in sessions fused before the smoother).
pub const SMOOTHED_TRAJECTORY_TOPIC: &str = crate::session::topics::SMOOTHED_ODOM;
/// Topic of the geodetic origin of `w` in the fused trajectory file (`sensor_msgs/NavSatFix`,
/// one message): what every georeferenced output of the reader stage anchors to.
pub const FUSED_ORIGIN_TOPIC: &str = crate::session::topics::EIF_ORIGIN;

#[derive(Debug, thiserror::Error)]
pub enum ReaderError {
    #[error(transparent)]
    Manifest(#[from] ManifestError),
    #[error(transparent)]
    Scan(#[from] ScanError),
    #[error("{session}: no file holds topic {topic} (topics in this session: {available})")]
    NoSuchTopic { session: PathBuf, topic: String, available: String },
    #[error("{path}: message {index} on {topic} cannot be decoded: {source}")]
    Decode {
        path: PathBuf,
        topic: String,
        index: u64,
        #[source]
        source: CdrError,
    },
}

/// One message as read: where it came from and its bytes (CDR, borrowed for the call).
#[derive(Debug)]
pub struct Message<'a> {
    pub device: &'a str,
    pub path: &'a Path,
    pub topic: &'a str,
    pub log_time: u64,
    pub publish_time: u64,
    pub sequence: u32,
    pub data: &'a [u8],
}

impl Message<'_> {
    /// The error for this message when it does not decode (`index`: its position on its topic).
    pub fn decode_error(&self, index: u64, source: CdrError) -> ReaderError {
        ReaderError::Decode { path: self.path.to_path_buf(), topic: self.topic.into(), index, source }
    }
}

/// What a read lost to damaged or truncated files, per file (empty when nothing was lost).
#[derive(Debug, Default, Clone)]
pub struct ReadLosses {
    pub files: Vec<(PathBuf, String)>,
}

/// A session opened for reading.
#[derive(Debug, Clone)]
pub struct SessionReader {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// Device name and its MCAP files in order (as the manifest lists them; files the manifest
    /// does not know, such as derived outputs, under their file stem).
    pub files: Vec<(String, Vec<PathBuf>)>,
}

impl SessionReader {
    pub fn open(dir: &Path) -> Result<SessionReader, ReaderError> {
        let manifest = Manifest::load(dir)?;
        let on_disk: BTreeSet<PathBuf> = scan::session_files(dir)?.into_iter().collect();
        let mut listed = BTreeSet::new();
        let mut files = Vec::new();
        for (name, dev) in &manifest.devices {
            let mut paths: Vec<PathBuf> = dev.files.iter().map(|f| dir.join(f)).filter(|p| on_disk.contains(p)).collect();
            if paths.is_empty() {
                // A manifest written at start (crash before stop) may not list files yet.
                let plain = dir.join(format!("{name}.mcap"));
                if on_disk.contains(&plain) {
                    paths.push(plain);
                }
                paths.extend(on_disk.iter().filter(|p| is_split_file_of(p, name)).cloned());
            }
            listed.extend(paths.iter().cloned());
            files.push((name.clone(), paths));
        }
        for p in on_disk.difference(&listed) {
            let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            files.push((stem, vec![p.clone()]));
        }
        Ok(SessionReader { dir: dir.to_path_buf(), manifest, files })
    }

    /// Topics this session declares (manifest) or holds in derived files.
    pub fn topics(&self) -> Vec<String> {
        self.manifest.streams.keys().cloned().collect()
    }

    /// Reads every message on `topics` (all topics when empty), file by file in each device's
    /// order, devices in name order. Messages of one device arrive in file order (log time);
    /// a caller that needs a global time order merges by `log_time` or `header.stamp`.
    ///
    /// `f` fails with the caller's own error type `E` (any error a [`ReaderError`] converts
    /// into): its first error stops the read and is returned as it is.
    pub fn read<E, F>(&self, topics: &[&str], f: F) -> Result<ReadLosses, E>
    where
        E: From<ReaderError>,
        F: FnMut(&Message<'_>) -> Result<(), E>,
    {
        self.read_files(None, topics, false, f)
    }

    /// [`Self::read`] restricted to one device's files.
    pub fn read_device<E, F>(&self, device: &str, topics: &[&str], f: F) -> Result<ReadLosses, E>
    where
        E: From<ReaderError>,
        F: FnMut(&Message<'_>) -> Result<(), E>,
    {
        self.read_files(Some(device), topics, false, f)
    }

    /// [`Self::read`] for a partial session: a file that cannot be read at all (empty, not
    /// MCAP, unreadable) is skipped and reported in the losses with its error, instead of
    /// failing the read; `device` restricts the read to one device's files.
    pub fn read_tolerant<E, F>(&self, device: Option<&str>, topics: &[&str], f: F) -> Result<ReadLosses, E>
    where
        E: From<ReaderError>,
        F: FnMut(&Message<'_>) -> Result<(), E>,
    {
        self.read_files(device, topics, true, f)
    }

    fn read_files<E, F>(&self, device: Option<&str>, topics: &[&str], skip_unreadable: bool, mut f: F) -> Result<ReadLosses, E>
    where
        E: From<ReaderError>,
        F: FnMut(&Message<'_>) -> Result<(), E>,
    {
        let mut losses = ReadLosses::default();
        for (name, paths) in self.files.iter().filter(|(n, _)| device.is_none_or(|d| d == n)) {
            for path in paths {
                let mut v = Visitor { device: name, path, topics, f: &mut f, error: None };
                let scan = scan::scan_file(path, &mut v);
                if let Some(e) = v.error {
                    return Err(e);
                }
                match scan {
                    Ok(scan) => {
                        if let Some(loss) = scan.loss.as_ref().filter(|l| l.lost_anything()) {
                            losses.files.push((path.clone(), format!("{loss:?}")));
                        }
                    }
                    // The error names the file itself; keep only what went wrong.
                    Err(e) if skip_unreadable => losses.files.push((path.clone(), format!("not read ({})", e.to_string().trim_start_matches(&format!("{}: ", path.display()))))),
                    Err(e) => return Err(ReaderError::from(e).into()),
                }
            }
        }
        Ok(losses)
    }
}

fn is_split_file_of(p: &Path, device: &str) -> bool {
    let Some(stem) = p.file_stem().and_then(|s| s.to_str()) else { return false };
    stem.strip_prefix(device)
        .and_then(|rest| rest.strip_prefix('-'))
        .is_some_and(|n| n.len() == 4 && n.bytes().all(|b| b.is_ascii_digit()))
}

struct Visitor<'a, F, E> {
    device: &'a str,
    path: &'a Path,
    topics: &'a [&'a str],
    f: &'a mut F,
    error: Option<E>,
}

impl<F, E> ScanVisitor for Visitor<'_, F, E>
where
    F: FnMut(&Message<'_>) -> Result<(), E>,
{
    fn message(&mut self, channel: &ChannelInfo, header: &records::MessageHeader, data: &[u8]) -> Result<(), Stop> {
        if !self.topics.is_empty() && !self.topics.contains(&channel.topic.as_str()) {
            return Ok(());
        }
        let m = Message {
            device: self.device,
            path: self.path,
            topic: &channel.topic,
            log_time: header.log_time,
            publish_time: header.publish_time,
            sequence: header.sequence,
            data,
        };
        (self.f)(&m).map_err(|e| {
            self.error = Some(e);
            Stop
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{BoxConfig, SimProfile};
    use crate::reader::trajectory::Trajectory;
    use crate::sim::run::{run, SimOptions};

    #[test]
    fn reads_a_simulated_session_by_topic_and_loads_its_trajectories() {
        let tmp = tempfile::tempdir().unwrap();
        let mut config = BoxConfig::simulated();
        config.sim.profile = SimProfile::Small;
        let out = run(&SimOptions { out_root: tmp.path().into(), name: "reader".into(), duration: Some(2.0), config }).unwrap();
        let s = SessionReader::open(&out.session_dir).unwrap();
        let mut imu = 0;
        let mut last = 0;
        let losses = s
            .read(&["/imu/data"], |m| -> Result<(), ReaderError> {
                assert_eq!(m.topic, "/imu/data");
                assert!(m.log_time >= last, "one device's messages come in log-time order");
                last = m.log_time;
                imu += 1;
                Ok(())
            })
            .unwrap();
        assert!(losses.files.is_empty());
        assert_eq!(imu, out.manifest.streams["/imu/data"].messages);

        let truth = Trajectory::load_odometry(&s, "/ground_truth/odom").unwrap();
        assert_eq!((truth.frame.as_str(), truth.child_frame.as_str()), ("w", "sb"));
        let (t0, t1) = truth.span().unwrap();
        assert!(t1 - t0 > 1_500_000_000);
        assert!(truth.interpolate((t0 + t1) / 2, 50_000_000).is_some());
        let t265 = Trajectory::load_odometry(&s, "/t265/odom/sample").unwrap();
        assert!(t265.samples.len() > 300);

        match Trajectory::load_odometry(&s, "/eif/odom") {
            Err(ReaderError::NoSuchTopic { topic, .. }) => assert_eq!(topic, "/eif/odom"),
            other => panic!("expected NoSuchTopic, got {other:?}"),
        }
    }
}
