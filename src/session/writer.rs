//! One device's MCAP files: the recorder's write path.
//!
//! Each device writes its own file (`<device>.mcap`), so a stuck or failing device cannot spoil
//! the others and per-device compression is possible (MCAP compresses per chunk, and a chunk
//! mixes the channels of one file). Every option is a trade-off, documented on [`WriterOptions`].

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, ErrorKind};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::sample::{Payload, Sample};
use crate::session::ros2::{self, encode, Qos};

/// Chunk compression of a device's files. The daemon's and `sensorbox sim`'s default is per
/// device kind ([`crate::config::DeviceKind::default_compression`]: lz4 for real cameras, none
/// for simulated ones, zstd for the rest); `None` here is only the library's default for a bare
/// [`WriterOptions`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    /// Raw chunks: the least CPU (about 0.5 CPU s per GB), the most disk (925 GB per hour at full load).
    #[default]
    None,
    /// zstd (level [`WriterOptions::zstd_level`], 1 by default): a real D435's colour and depth
    /// to 0.33 of raw at about 200 MB/s per core here (BENCHMARKS.md).
    Zstd,
    /// lz4: about a third cheaper than zstd 1, 0.45 of raw on the same frames (the real cameras' default).
    Lz4,
}

/// When a device's recording moves on to a new file.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitPolicy {
    /// Start a new file once the current one holds this many bytes.
    #[serde(default)]
    pub max_bytes: Option<u64>,
    /// Start a new file once the current one spans this many seconds of log time.
    #[serde(default)]
    pub max_seconds: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WriterOptions {
    pub compression: Compression,
    /// zstd level when `compression` is zstd (BENCHMARKS.md compares 1 and 3).
    pub zstd_level: u32,
    /// Uncompressed chunk size. Larger chunks cost fewer index records; a process crash loses
    /// the unfinished chunk, so this bounds the loss of a fast stream (4 MiB = ~16 ms of the
    /// full load).
    pub chunk_bytes: u64,
    /// A chunk is closed at least this often, in wall time and in log time, so a killed writer
    /// loses at most this much of a slow stream.
    pub flush_interval_ms: u64,
    /// `fdatasync` at least this often (on a thread of its own, so a slow disk never stalls the
    /// writer), so a power cut loses at most about this much plus the disk's sync latency.
    pub fsync_interval_ms: u64,
    pub split: SplitPolicy,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            compression: Compression::None,
            zstd_level: 1,
            chunk_bytes: 4 << 20,
            flush_interval_ms: 1000,
            fsync_interval_ms: 1000,
            split: SplitPolicy::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WriterError {
    #[error("{path}: disk full while writing {device}: the files up to the last flush are intact")]
    DiskFull { path: PathBuf, device: String },
    #[error("{path}: cannot write {device}: {source}")]
    Io {
        path: PathBuf,
        device: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: MCAP writer for {device} failed: {source}")]
    Mcap {
        path: PathBuf,
        device: String,
        #[source]
        source: mcap::McapError,
    },
    #[error("{device}: {source}")]
    Schema {
        device: String,
        #[source]
        source: ros2::UnknownType,
    },
    #[error("{device}: stream {topic} was not declared")]
    UnknownStream { device: String, topic: String },
}

/// A stream a device writes: topic, ROS type and QoS.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamDef {
    pub topic: String,
    pub ros_type: String,
    pub qos: Qos,
}

impl StreamDef {
    pub fn new(topic: &str, ros_type: &str, qos: Qos) -> Self {
        StreamDef { topic: topic.into(), ros_type: ros_type.into(), qos }
    }
}

/// Per-stream counters, kept across file splits.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StreamStats {
    pub messages: u64,
    pub bytes: u64,
    /// Sequence gaps seen (samples lost before they reached the recorder).
    pub source_drops: u64,
    pub last_seq: Option<u64>,
    pub first_log_ns: Option<u64>,
    pub last_log_ns: Option<u64>,
}

/// `fdatasync` on its own thread: on a busy disk one call can take seconds, and the writer
/// thread must never wait for it (its queue would overflow and samples would be dropped).
/// Requests coalesce: while a sync runs, further requests are no-ops, because the running or
/// next sync covers their data too.
struct Syncer {
    request: Option<crossbeam_channel::Sender<()>>,
    error: std::sync::Arc<std::sync::Mutex<Option<std::io::Error>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Syncer {
    fn spawn(file: File, name: &str) -> std::io::Result<Syncer> {
        let (tx, rx) = crossbeam_channel::bounded::<()>(1);
        let error = std::sync::Arc::new(std::sync::Mutex::new(None));
        let err = error.clone();
        let thread = std::thread::Builder::new().name(format!("fsync-{name}")).spawn(move || {
            while rx.recv().is_ok() {
                if let Err(e) = file.sync_data() {
                    *err.lock().unwrap() = Some(e);
                }
            }
        })?;
        Ok(Syncer { request: Some(tx), error, thread: Some(thread) })
    }

    fn request(&self) {
        if let Some(tx) = &self.request {
            let _ = tx.try_send(());
        }
    }

    fn take_error(&self) -> Option<std::io::Error> {
        self.error.lock().unwrap().take()
    }

    /// Waits for a sync in progress and stops the thread.
    fn stop(&mut self) {
        self.request = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Syncer {
    fn drop(&mut self) {
        self.stop();
    }
}

struct OpenFile {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    /// A second handle on the file for the final `fsync`: the crate offers no access to its
    /// writer.
    sync_handle: File,
    syncer: Syncer,
    channel_ids: Vec<u16>,
    first_log_ns: Option<u64>,
    bytes: u64,
}

/// Writes one device's streams into its MCAP file(s).
pub struct DeviceWriter {
    dir: PathBuf,
    device: String,
    opts: WriterOptions,
    library: String,
    streams: Vec<StreamDef>,
    index: HashMap<String, usize>,
    stats: Vec<StreamStats>,
    /// Written at the start of every file so each file alone has the device's frames.
    tf_static: Vec<encode::StaticTransform>,
    file: Option<OpenFile>,
    files: Vec<String>,
    buf: Vec<u8>,
    /// Images that took the copying path (see [`DeviceWriter::write`]).
    images_copied: u64,
    last_flush_wall: Instant,
    last_flush_log_ns: u64,
    last_sync_wall: Instant,
    unflushed: bool,
}

impl DeviceWriter {
    /// Opens `<dir>/<device>.mcap` and declares `streams` in it.
    pub fn create(
        dir: &Path,
        device: &str,
        opts: WriterOptions,
        streams: Vec<StreamDef>,
        tf_static: Vec<encode::StaticTransform>,
    ) -> Result<DeviceWriter, WriterError> {
        let mut w = DeviceWriter {
            dir: dir.to_path_buf(),
            device: device.to_string(),
            opts,
            library: format!("sensorbox {}", env!("CARGO_PKG_VERSION")),
            streams: Vec::new(),
            index: HashMap::new(),
            stats: Vec::new(),
            tf_static,
            file: None,
            files: Vec::new(),
            buf: Vec::new(),
            images_copied: 0,
            last_flush_wall: Instant::now(),
            last_flush_log_ns: 0,
            last_sync_wall: Instant::now(),
            unflushed: false,
        };
        for s in streams {
            w.index.insert(s.topic.clone(), w.streams.len());
            w.streams.push(s);
            w.stats.push(StreamStats::default());
        }
        w.open_file(&format!("{device}.mcap"), None)?;
        Ok(w)
    }

    pub fn device(&self) -> &str {
        &self.device
    }

    fn io_err(&self, path: &Path, e: std::io::Error) -> WriterError {
        if e.kind() == ErrorKind::StorageFull || e.raw_os_error() == Some(libc::ENOSPC) {
            WriterError::DiskFull { path: path.to_path_buf(), device: self.device.clone() }
        } else {
            WriterError::Io { path: path.to_path_buf(), device: self.device.clone(), source: e }
        }
    }

    fn mcap_err(&self, path: &Path, e: mcap::McapError) -> WriterError {
        match e {
            mcap::McapError::Io(io) => self.io_err(path, io),
            other => WriterError::Mcap { path: path.to_path_buf(), device: self.device.clone(), source: other },
        }
    }

    fn open_file(&mut self, name: &str, log_ns: Option<u64>) -> Result<(), WriterError> {
        let path = self.dir.join(name);
        let file = File::create_new(&path).map_err(|e| self.io_err(&path, e))?;
        let sync_handle = file.try_clone().map_err(|e| self.io_err(&path, e))?;
        let syncer = file.try_clone().and_then(|f| Syncer::spawn(f, &self.device)).map_err(|e| self.io_err(&path, e))?;
        let compression = match self.opts.compression {
            Compression::None => None,
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
        };
        let options = mcap::WriteOptions::new()
            .profile("ros2")
            .library(self.library.clone())
            .compression(compression)
            // lz4 takes the level too: 1 is its fast mode (3 and up are its slow HC modes).
            .compression_level(if self.opts.compression == Compression::Zstd { self.opts.zstd_level } else { 1 })
            // Compression runs on the writer thread; extra zstd workers only compete for the cores.
            .compression_threads(0)
            // Chunk CRCs stay: `recover` and readers use them to reject a damaged chunk. The
            // data-section CRC would hash every byte a second time for no reader's benefit.
            .calculate_data_section_crc(false)
            .chunk_size(Some(self.opts.chunk_bytes));
        // A write of at least the buffer's capacity goes past it to the file; a smaller one is
        // copied into it. Uncompressed chunks carry the frames as they are, so their buffer is
        // smaller than any camera frame (a 424x240 IR frame is 100 KB): a frame goes from its
        // own buffer to the file in one write, and the buffer gathers only the small records
        // (IMU messages, record headers, indexes). A compressor's output comes in blocks of tens
        // of KB, which the larger buffer gathers into fewer writes.
        let buffer = if compression.is_none() { 64 << 10 } else { 1 << 20 };
        let writer = options
            .create(BufWriter::with_capacity(buffer, file))
            .map_err(|e| self.mcap_err(&path, e))?;
        self.file = Some(OpenFile { path, writer, sync_handle, syncer, channel_ids: Vec::new(), first_log_ns: log_ns, bytes: 0 });
        self.files.push(name.to_string());
        for i in 0..self.streams.len() {
            self.add_channel(i)?;
        }
        if !self.tf_static.is_empty() {
            self.write_tf_static(log_ns.unwrap_or(0))?;
        }
        // Make the file self-describing at once: schemas and channels live in the first chunk.
        self.flush()?;
        Ok(())
    }

    fn add_channel(&mut self, i: usize) -> Result<(), WriterError> {
        let def = self.streams[i].clone();
        let text = ros2::schema_text(&def.ros_type).map_err(|source| WriterError::Schema { device: self.device.clone(), source })?;
        let f = self.file.as_mut().expect("file open");
        let schema = f.writer.add_schema(&ros2::schema_name(&def.ros_type), "ros2msg", text.as_bytes());
        let schema = match schema {
            Ok(id) => id,
            Err(e) => {
                let path = f.path.clone();
                return Err(self.mcap_err(&path, e));
            }
        };
        let meta = BTreeMap::from([("offered_qos_profiles".to_string(), ros2::qos_yaml(def.qos))]);
        let f = self.file.as_mut().expect("file open");
        match f.writer.add_channel(schema, &def.topic, "cdr", &meta) {
            Ok(id) => {
                f.channel_ids.push(id);
                Ok(())
            }
            Err(e) => {
                let path = f.path.clone();
                Err(self.mcap_err(&path, e))
            }
        }
    }

    /// Declares a stream after creation (a device that reports its streams late).
    pub fn declare(&mut self, def: StreamDef) -> Result<(), WriterError> {
        if self.index.contains_key(&def.topic) {
            return Ok(());
        }
        self.index.insert(def.topic.clone(), self.streams.len());
        self.streams.push(def);
        self.stats.push(StreamStats::default());
        self.add_channel(self.streams.len() - 1)
    }

    fn write_tf_static(&mut self, log_ns: u64) -> Result<(), WriterError> {
        let topic = super::topics::TF_STATIC;
        if !self.index.contains_key(topic) {
            self.declare(StreamDef::new(topic, "tf2_msgs/msg/TFMessage", Qos::Latched))?;
        }
        let buf = encode::tf_message(std::mem::take(&mut self.buf), log_ns as i64, &self.tf_static);
        let r = self.write_encoded_inner(topic, 0, log_ns, &buf, false);
        self.buf = buf;
        r
    }

    /// Writes one sample; its payload is encoded as the stream's ROS type.
    pub fn write(&mut self, sample: &Sample) -> Result<(), WriterError> {
        let topic = sample.stream.as_str();
        if !self.index.contains_key(topic) {
            let qos = match sample.payload {
                Payload::Image(_) | Payload::CameraInfo(_) => Qos::SensorData,
                _ => Qos::Reliable,
            };
            self.declare(StreamDef::new(topic, encode::ros_type(&sample.payload), qos))?;
        }
        let (seq, log_ns) = (sample.seq, sample.host_time.real_ns);
        if let Payload::Image(img) = &sample.payload {
            // The header goes into the room in front of the pixels and header and pixels go to
            // the chunk as one slice: the pixels' one copy. A frame without room for this header
            // (a long frame_id, a buffer built with none) or whose room another writer is using
            // right now (one pooled frame recorded by two devices) takes the copying path below,
            // which gives the same bytes.
            let head = encode::image_header(std::mem::take(&mut self.buf), sample.stamp_ns, &sample.frame_id, img);
            let written = img.data.with_prefix(&head, |message| self.write_encoded(topic, seq, log_ns, message));
            self.buf = head;
            if let Some(r) = written {
                return r;
            }
            self.images_copied += 1;
        }
        let buf = encode::encode_payload(std::mem::take(&mut self.buf), sample.stamp_ns, &sample.frame_id, &sample.payload);
        let r = self.write_encoded(topic, seq, log_ns, &buf);
        self.buf = buf;
        r
    }

    /// Writes an already CDR-encoded message on a declared stream.
    pub fn write_encoded(&mut self, topic: &str, seq: u64, log_ns: u64, data: &[u8]) -> Result<(), WriterError> {
        self.write_encoded_inner(topic, seq, log_ns, data, true)
    }

    fn write_encoded_inner(&mut self, topic: &str, seq: u64, log_ns: u64, data: &[u8], count: bool) -> Result<(), WriterError> {
        let Some(&i) = self.index.get(topic) else {
            return Err(WriterError::UnknownStream { device: self.device.clone(), topic: topic.into() });
        };
        if count {
            self.maybe_split(log_ns)?;
        }
        let f = self.file.as_mut().expect("file open");
        let header = mcap::records::MessageHeader {
            channel_id: f.channel_ids[i],
            sequence: seq as u32,
            log_time: log_ns,
            publish_time: log_ns,
        };
        if let Err(e) = f.writer.write_to_known_channel(&header, data) {
            let path = f.path.clone();
            return Err(self.mcap_err(&path, e));
        }
        f.bytes += data.len() as u64 + 31; // record overhead: opcode, length, header fields
        f.first_log_ns.get_or_insert(log_ns);
        self.unflushed = true;
        if count {
            let s = &mut self.stats[i];
            if let Some(last) = s.last_seq {
                if seq > last + 1 {
                    s.source_drops += seq - last - 1;
                }
            }
            s.last_seq = Some(seq);
            s.messages += 1;
            s.bytes += data.len() as u64;
            s.first_log_ns.get_or_insert(log_ns);
            s.last_log_ns = Some(log_ns);
        }
        if self.last_flush_log_ns == 0 {
            self.last_flush_log_ns = log_ns;
        }
        let interval = self.opts.flush_interval_ms;
        if log_ns.saturating_sub(self.last_flush_log_ns) >= interval * 1_000_000 {
            self.last_flush_log_ns = log_ns;
            self.flush()?;
        } else {
            self.tick()?;
        }
        Ok(())
    }

    /// Flushes and syncs on the wall-clock schedule; call it when idle too (the daemon's writer
    /// threads call it on every receive timeout), so a quiet stream is still on disk.
    pub fn tick(&mut self) -> Result<(), WriterError> {
        if self.unflushed && self.last_flush_wall.elapsed() >= Duration::from_millis(self.opts.flush_interval_ms) {
            self.flush()?;
        }
        Ok(())
    }

    /// Closes the current chunk, writes it out and, on the fsync schedule, syncs the file.
    pub fn flush(&mut self) -> Result<(), WriterError> {
        let f = self.file.as_mut().expect("file open");
        if let Err(e) = f.writer.flush() {
            let path = f.path.clone();
            return Err(self.mcap_err(&path, e));
        }
        self.unflushed = false;
        self.last_flush_wall = Instant::now();
        let f = self.file.as_mut().expect("file open");
        if let Some(e) = f.syncer.take_error() {
            let path = f.path.clone();
            return Err(self.io_err(&path, e));
        }
        if self.last_sync_wall.elapsed() >= Duration::from_millis(self.opts.fsync_interval_ms) {
            f.syncer.request();
            self.last_sync_wall = Instant::now();
        }
        Ok(())
    }

    fn maybe_split(&mut self, log_ns: u64) -> Result<(), WriterError> {
        let f = self.file.as_ref().expect("file open");
        let by_size = self.opts.split.max_bytes.is_some_and(|m| f.bytes >= m);
        let by_time = match (self.opts.split.max_seconds, f.first_log_ns) {
            (Some(s), Some(first)) => log_ns.saturating_sub(first) as f64 >= s * 1e9,
            _ => false,
        };
        if by_size || by_time {
            self.split(log_ns)?;
        }
        Ok(())
    }

    /// Finishes the current file and continues in the next (`<device>-NNNN.mcap`); the first
    /// file is renamed to `-0000` at the first split so the numbering covers every file.
    pub fn split(&mut self, log_ns: u64) -> Result<PathBuf, WriterError> {
        self.finish_file()?;
        if self.files.len() == 1 {
            let old = self.dir.join(&self.files[0]);
            let name = format!("{}-0000.mcap", self.device);
            let new = self.dir.join(&name);
            std::fs::rename(&old, &new).map_err(|e| self.io_err(&old, e))?;
            self.files[0] = name;
        }
        let name = format!("{}-{:04}.mcap", self.device, self.files.len());
        self.open_file(&name, Some(log_ns))?;
        Ok(self.dir.join(name))
    }

    fn finish_file(&mut self) -> Result<(), WriterError> {
        if let Some(mut f) = self.file.take() {
            if let Err(e) = f.writer.finish() {
                return Err(self.mcap_err(&f.path, e));
            }
            let path = f.path.clone();
            // Dropping the writer after finish() writes nothing more; sync what it wrote.
            drop(f.writer);
            f.syncer.stop();
            f.sync_handle.sync_all().map_err(|e| self.io_err(&path, e))?;
        }
        Ok(())
    }

    /// Finishes the last file (summary, indexes, footer) and returns what was written.
    pub fn finish(mut self) -> Result<DeviceSummary, WriterError> {
        self.finish_file()?;
        let streams = self.streams.iter().map(|s| s.topic.clone()).zip(self.stats.iter().cloned()).collect();
        Ok(DeviceSummary { device: self.device.clone(), files: std::mem::take(&mut self.files), streams })
    }

    /// Images written so far through the copying path: their frame had no room for the header
    /// or another writer was using it (0 when every frame went behind its header).
    pub fn images_copied(&self) -> u64 {
        self.images_copied
    }

    pub fn stats(&self, topic: &str) -> Option<&StreamStats> {
        self.index.get(topic).map(|&i| &self.stats[i])
    }

    /// Files written so far (names relative to the session folder).
    pub fn files(&self) -> &[String] {
        &self.files
    }
}

/// What a device wrote, for the manifest.
#[derive(Debug, Clone)]
pub struct DeviceSummary {
    pub device: String,
    pub files: Vec<String>,
    pub streams: BTreeMap<String, StreamStats>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sample::{DeviceTime, HostTime, StreamId, TimeDomain};
    use std::sync::Arc;

    fn sample(seq: u64, t_ns: u64) -> Sample {
        Sample {
            stream: StreamId::new("/imu/raw"),
            seq,
            device_time: DeviceTime { domain: TimeDomain::Host, ns: t_ns as i64 },
            host_time: HostTime { mono_ns: t_ns, real_ns: 1_700_000_000_000_000_000 + t_ns },
            stamp_ns: 1_700_000_000_000_000_000 + t_ns as i64,
            frame_id: Arc::from("imu_link"),
            payload: Payload::Raw(Arc::from(vec![7u8; 1000])),
        }
    }

    #[test]
    fn split_policy_numbers_files_without_a_gap() {
        let dir = tempfile::tempdir().unwrap();
        let opts = WriterOptions { split: SplitPolicy { max_bytes: None, max_seconds: Some(2.0) }, ..Default::default() };
        let mut w = DeviceWriter::create(dir.path(), "imu", opts, Vec::new(), Vec::new()).unwrap();
        // 7 s of a 100 Hz stream: files of 2 s of log time each.
        for k in 0..700u64 {
            w.write(&sample(k, k * 10_000_000)).unwrap();
        }
        let summary = w.finish().unwrap();
        assert_eq!(summary.files, ["imu-0000.mcap", "imu-0001.mcap", "imu-0002.mcap", "imu-0003.mcap"]);
        assert!(!dir.path().join("imu.mcap").exists());
        // Every message is in exactly one file, in order, and every file is finished.
        let mut seqs = Vec::new();
        for f in &summary.files {
            let data = std::fs::read(dir.path().join(f)).unwrap();
            assert!(mcap::Summary::read(&data).unwrap().is_some(), "{f} finished");
            seqs.extend(mcap::MessageStream::new(&data).unwrap().map(|m| m.unwrap()).filter(|m| m.channel.topic == "/imu/raw").map(|m| m.sequence));
        }
        assert_eq!(seqs, (0..700u32).collect::<Vec<_>>());
        assert_eq!(summary.streams["/imu/raw"].source_drops, 0);
    }

    /// A camera-like frame: a ramp with a little noise (compressible, and different per `k`).
    fn frame(k: u64, w: u32, h: u32, format: crate::sample::PixelFormat) -> Payload {
        let bpp = format.bytes_per_pixel();
        let mut x = 0x9e37_79b9_7f4a_7c15u64 ^ k;
        let data: Vec<u8> = (0..w * h * bpp)
            .map(|i| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                ((i / bpp % w) / 4 + (i / bpp / w) / 8 + k as u32) as u8 ^ u8::from(x & 7 == 0)
            })
            .collect();
        Payload::Image(crate::sample::Image { width: w, height: h, format, step: w * bpp, data: crate::sample::FrameBuf::from(data) })
    }

    #[test]
    fn default_files_are_compressed_decode_bit_exactly_and_a_cut_loses_at_most_the_open_chunk() {
        use crate::sample::PixelFormat;
        // The defaults of camera files (lz4) and the rest (zstd) with the default chunk size
        // (the shipped configs choose them: `config::tests`).
        for (compression, name) in [(Compression::Lz4, "lz4"), (Compression::Zstd, "zstd")] {
            let opts = WriterOptions { compression, ..WriterOptions::default() };
            assert_eq!((opts.zstd_level, opts.chunk_bytes), (1, 4 << 20));
            let dir = tempfile::tempdir().unwrap();
            let topics = ["/cam/color/image_raw", "/cam/depth/image_rect_raw"];
            let defs = topics.iter().map(|t| StreamDef::new(t, "sensor_msgs/msg/Image", Qos::SensorData)).collect();
            let mut w = DeviceWriter::create(dir.path(), "cam", opts, defs, Vec::new()).unwrap();
            let mut sent = Vec::new();
            for k in 0..40u64 {
                for (topic, format) in topics.iter().zip([PixelFormat::Rgb8, PixelFormat::Z16]) {
                    let s = Sample { stream: StreamId::new(topic), payload: frame(k, 424, 240, format), ..sample(k, k * 33_333_333) };
                    w.write(&s).unwrap();
                    sent.push((topic.to_string(), encode::encode_payload(Vec::new(), s.stamp_ns, &s.frame_id, &s.payload)));
                }
            }
            w.finish().unwrap();
            let data = std::fs::read(dir.path().join("cam.mcap")).unwrap();
            let summary = mcap::Summary::read(&data).unwrap().unwrap();
            let image_chunks: Vec<_> = summary.chunk_indexes.iter().filter(|c| !c.message_index_offsets.is_empty()).collect();
            assert!(image_chunks.len() >= 4, "{name}: {} chunks", image_chunks.len());
            assert!(summary.chunk_indexes.iter().all(|c| c.compression == name), "{name}");
            let (c, u) = image_chunks.iter().fold((0, 0), |(c, u), i| (c + i.compressed_size, u + i.uncompressed_size));
            assert!((c as f64) < 0.9 * u as f64, "{name}: {c} of {u} bytes");
            // Every message comes back byte for byte, in order.
            let read = |d: &[u8]| -> Vec<(String, Vec<u8>)> {
                mcap::MessageStream::new(d).unwrap().map(|m| m.unwrap()).filter(|m| m.channel.topic.starts_with("/cam/")).map(|m| (m.channel.topic.clone(), m.data.into_owned())).collect()
            };
            assert!(read(&data) == sent, "{name}: the file's messages differ from the ones written");

            // A crash cut inside each chunk: recovery keeps every message of the chunks before
            // it, bit-exact, and loses only the open chunk's.
            let in_chunk = |i: &mcap::records::ChunkIndex| summary.stream_chunk(&data, i).unwrap().filter(|m| m.as_ref().unwrap().channel.topic.starts_with("/cam/")).count();
            let per_chunk: Vec<usize> = image_chunks.iter().map(|i| in_chunk(i)).collect();
            for (n, chunk) in image_chunks.iter().enumerate() {
                let cut = dir.path().join(format!("cut{n}.mcap"));
                std::fs::write(&cut, &data[..(chunk.chunk_start_offset + chunk.chunk_length / 2) as usize]).unwrap();
                let dst = dir.path().join(format!("rec{n}.mcap"));
                let r = crate::session::recover::recover_file(&cut, &dst).unwrap();
                assert_eq!(r.compression, name);
                let kept: usize = per_chunk[..n].iter().sum();
                let got = read(&std::fs::read(&dst).unwrap());
                assert!(got[..] == sent[..kept], "{name}, cut in chunk {n}: {} messages back, {kept} expected", got.len());
            }
        }
    }

    #[test]
    fn images_written_behind_their_header_are_the_bytes_of_the_copying_path() {
        use crate::sample::{FrameBuf, Image, PixelFormat};
        let dir = tempfile::tempdir().unwrap();
        let topic = "/cam/image";
        let defs = vec![StreamDef::new(topic, "sensor_msgs/msg/Image", Qos::SensorData)];
        let mut w = DeviceWriter::create(dir.path(), "cam", WriterOptions::default(), defs, Vec::new()).unwrap();
        let mut sent = Vec::new();
        let mut pixels_of = Vec::new();
        let mut k = 0u64;
        let mut write = |w: &mut DeviceWriter, frame_id: &str, img: Image, hold_room: bool| {
            k += 1;
            let s = Sample { stream: StreamId::new(topic), frame_id: Arc::from(frame_id), payload: Payload::Image(img.clone()), ..sample(k, k * 33_333_333) };
            let want = encode::encode_payload(Vec::new(), s.stamp_ns, &s.frame_id, &s.payload);
            // Both encoders agree before either reaches a file.
            assert_eq!([encode::image_header(Vec::new(), s.stamp_ns, &s.frame_id, &img), img.data.to_vec()].concat(), want, "frame_id {frame_id:?}");
            if hold_room {
                img.data.with_prefix(&[], |_| w.write(&s).unwrap()).unwrap();
            } else {
                w.write(&s).unwrap();
            }
            sent.push(want);
            pixels_of.push((img.data.clone(), img.data.to_vec()));
        };
        // frame_ids of 0 to 8 bytes put the fields after the frame_id at every offset mod 4, with
        // each encoding (4 or 5 bytes with its NUL: the step's alignment moves too) and odd
        // pixel counts; the longest frame_id still fits the room.
        let fitting = "f".repeat(sensorbox_framebuf::HEAD_ROOM - 64);
        let frame_ids: Vec<String> = (0..=8).map(|n| "abcdefgh"[..n].to_string()).chain([fitting]).collect();
        for id in &frame_ids {
            for (format, width) in [(PixelFormat::Rgb8, 5u32), (PixelFormat::Z16, 3), (PixelFormat::Y8, 7)] {
                let n = (width * 3 * format.bytes_per_pixel()) as usize;
                let data = FrameBuf::new(n, |p| p.iter_mut().enumerate().for_each(|(i, b)| *b = (i * 31 + id.len() + width as usize) as u8));
                write(&mut w, id, Image { width, height: 3, format, step: width * format.bytes_per_pixel(), data }, false);
            }
        }
        assert_eq!(w.images_copied(), 0, "every frame had room");
        // The copying path: a frame_id too long for the room, a buffer without room, a room in use.
        let long = "l".repeat(sensorbox_framebuf::HEAD_ROOM);
        let img = |room| Image { width: 3, height: 1, format: PixelFormat::Rgb8, step: 9, data: FrameBuf::with_room(room, 9, |p| p.fill(0x5a)) };
        write(&mut w, &long, img(sensorbox_framebuf::HEAD_ROOM), false);
        write(&mut w, "cam_link", img(0), false);
        write(&mut w, "cam_link", img(sensorbox_framebuf::HEAD_ROOM), true);
        assert_eq!(w.images_copied(), 3);
        w.finish().unwrap();
        let data = std::fs::read(dir.path().join("cam.mcap")).unwrap();
        let got: Vec<Vec<u8>> = mcap::MessageStream::new(&data).unwrap().map(|m| m.unwrap()).filter(|m| m.channel.topic == topic).map(|m| m.data.into_owned()).collect();
        assert_eq!(got.len(), sent.len());
        for (i, (g, s)) in got.iter().zip(&sent).enumerate() {
            assert!(g == s, "message {i}: {} bytes written, {} by the copying encoder", g.len(), s.len());
            assert_eq!(crate::session::ros2::decode::image(g).unwrap().data, &pixels_of[i].1[..]);
        }
        // Writing left every frame's pixels as they were.
        assert!(pixels_of.iter().all(|(buf, before)| buf[..] == before[..]));
    }

    #[test]
    fn size_policy_splits_and_sequence_gaps_count_as_source_drops() {
        let dir = tempfile::tempdir().unwrap();
        let opts = WriterOptions { split: SplitPolicy { max_bytes: Some(100_000), max_seconds: None }, ..Default::default() };
        let mut w = DeviceWriter::create(dir.path(), "gnss", opts, Vec::new(), Vec::new()).unwrap();
        for k in (0..400u64).filter(|k| k % 100 != 50) {
            w.write(&sample(k, k * 1_000_000)).unwrap();
        }
        let summary = w.finish().unwrap();
        assert!(summary.files.len() >= 4, "{:?}", summary.files);
        assert_eq!(summary.streams["/imu/raw"].source_drops, 4);
    }
}
