//! An indexed bag read through any `Read + Seek`: its connections and chunk index at open,
//! then every message in receive-time order, a chunk at a time.
//!
//! Messages come in time order across chunks (rosbag's own `View` order): chunks are taken by
//! their index start time and merged, so memory holds the chunks whose time spans overlap, not
//! the file. Equal times keep the file's order. Every length and offset read from the file is
//! checked against the file before anything is allocated for it, and the index is checked
//! against what the chunks hold (message counts per connection, time spans), so a damaged
//! file is an error that says where, never a panic or a silent gap.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;
use std::sync::Arc;

use crate::record::{self, op, BagHeader, ChunkHeader, ChunkInfo, Connection, MessageHeader, RecordError, Time, MAGIC};

/// Largest decompressed chunk accepted. rosbag closes a chunk at 768 KiB by default and
/// librealsense writes one frame per message, so real chunks are a few MiB; a larger claim is
/// a damaged header, refused before it is allocated.
pub const MAX_CHUNK_BYTES: u32 = 1 << 30;

/// Why a bag cannot be read; `offset` is the byte of the file where the problem is.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("reading at byte {offset}: {source}")]
    Io {
        offset: u64,
        #[source]
        source: std::io::Error,
    },
    #[error("not a ROS 1 bag of format 2.0 (the file does not start with \"#ROSBAG V2.0\")")]
    NotABag,
    #[error("the file ends at byte {len} inside {what} that needs bytes up to {need}: the file is truncated")]
    Truncated { what: String, need: u64, len: u64 },
    #[error("the bag is not indexed (index_pos 0: the recorder did not close it); `rosbag reindex` can rebuild the index")]
    Unindexed,
    #[error("{what} at byte {offset}: {source}")]
    Record {
        what: &'static str,
        offset: u64,
        #[source]
        source: RecordError,
    },
    #[error("the index does not match the file: {0}")]
    Index(String),
    #[error("chunk at byte {offset}: {compression} data does not decompress: {source}")]
    Decompress {
        offset: u64,
        compression: String,
        #[source]
        source: std::io::Error,
    },
    #[error("chunk at byte {offset}: {0}", .reason)]
    Chunk { offset: u64, reason: String },
}

/// A message: its connection, receive time and serialized bytes.
#[derive(Debug, Clone)]
pub struct Message {
    pub connection: Arc<Connection>,
    pub time: Time,
    pub data: Shared,
}

/// Bytes of a decompressed chunk, shared by its messages: a message is not copied out of its
/// chunk (a camera's chunk is megabytes of images; the importer copies each image once, into
/// the frame it hands on).
#[derive(Clone)]
pub struct Shared {
    chunk: Arc<Vec<u8>>,
    range: std::ops::Range<usize>,
}

impl std::ops::Deref for Shared {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        &self.chunk[self.range.clone()]
    }
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} bytes", self.range.len())
    }
}

/// An open bag: header, connections and chunk index read, messages not yet.
pub struct Bag<R> {
    src: R,
    len: u64,
    header: BagHeader,
    connections: BTreeMap<u32, Arc<Connection>>,
    /// Chunk infos in time order (start time, then file position).
    chunks: Vec<ChunkInfo>,
}

impl Bag<std::io::BufReader<std::fs::File>> {
    /// Opens a bag file (`std::io::Error` of the open itself as [`BagError::Io`] at byte 0).
    pub fn open(path: &Path) -> Result<Self, BagError> {
        let f = std::fs::File::open(path).map_err(|source| BagError::Io { offset: 0, source })?;
        Bag::new(std::io::BufReader::with_capacity(1 << 20, f))
    }
}

fn io(offset: u64) -> impl FnOnce(std::io::Error) -> BagError {
    move |source| BagError::Io { offset, source }
}

impl<R: Read + Seek> Bag<R> {
    pub fn new(mut src: R) -> Result<Self, BagError> {
        let len = src.seek(SeekFrom::End(0)).map_err(io(0))?;
        src.seek(SeekFrom::Start(0)).map_err(io(0))?;
        let mut magic = [0u8; MAGIC.len()];
        let got = read_up_to(&mut src, &mut magic).map_err(io(0))?;
        if got < MAGIC.len() || magic != MAGIC {
            return Err(BagError::NotABag);
        }
        let mut bag = Bag { src, len, header: BagHeader { index_pos: 0, conn_count: 0, chunk_count: 0 }, connections: BTreeMap::new(), chunks: Vec::new() };
        let at = MAGIC.len() as u64;
        let b = bag.read_record_at(at, "the bag header record")?;
        let (raw, _) = record::parse_record(&b).map_err(|source| BagError::Record { what: "bag header", offset: at, source })?;
        bag.header = BagHeader::decode(&raw).map_err(|source| BagError::Record { what: "bag header", offset: at, source })?;
        if bag.header.index_pos == 0 {
            return Err(BagError::Unindexed);
        }
        if bag.header.index_pos > len {
            return Err(BagError::Truncated { what: "the index".into(), need: bag.header.index_pos, len });
        }
        bag.read_index()?;
        Ok(bag)
    }

    pub fn header(&self) -> BagHeader {
        self.header
    }

    /// Connections by id.
    pub fn connections(&self) -> &BTreeMap<u32, Arc<Connection>> {
        &self.connections
    }

    /// Chunk infos in time order.
    pub fn chunk_infos(&self) -> &[ChunkInfo] {
        &self.chunks
    }

    /// Messages the index counts.
    pub fn message_count(&self) -> u64 {
        self.chunks.iter().map(ChunkInfo::messages).sum()
    }

    /// Messages per connection id, from the index.
    pub fn message_counts(&self) -> BTreeMap<u32, u64> {
        let mut m = BTreeMap::new();
        for c in &self.chunks {
            for &(conn, n) in &c.counts {
                *m.entry(conn).or_insert(0) += n as u64;
            }
        }
        m
    }

    /// Every message in receive-time order (the iterator owns the bag; [`Messages::bag`]
    /// still shows its connections and index).
    pub fn into_messages(self) -> Messages<R> {
        Messages { bag: self, next_chunk: 0, pending: BinaryHeap::new() }
    }

    /// The whole record at `offset`, after checking that its lengths fit in the file.
    fn read_record_at(&mut self, offset: u64, what: &str) -> Result<Vec<u8>, BagError> {
        let truncated = |need: u64, len: u64| BagError::Truncated { what: format!("{what} at byte {offset}"), need, len };
        self.src.seek(SeekFrom::Start(offset)).map_err(io(offset))?;
        let mut len4 = [0u8; 4];
        let read_exact = |src: &mut R, buf: &mut [u8], at: u64, len: u64| -> Result<(), BagError> {
            if at + buf.len() as u64 > len {
                return Err(truncated(at + buf.len() as u64, len));
            }
            src.read_exact(buf).map_err(io(at))
        };
        read_exact(&mut self.src, &mut len4, offset, self.len)?;
        let header_len = u32::from_le_bytes(len4) as u64;
        if offset + 4 + header_len + 4 > self.len {
            return Err(truncated(offset + 4 + header_len + 4, self.len));
        }
        let mut b = vec![0u8; 4 + header_len as usize + 4];
        b[..4].copy_from_slice(&len4);
        read_exact(&mut self.src, &mut b[4..], offset + 4, self.len)?;
        let data_len = u32::from_le_bytes(b[b.len() - 4..].try_into().expect("4 bytes")) as u64;
        let data_at = offset + b.len() as u64;
        if data_at + data_len > self.len {
            return Err(truncated(data_at + data_len, self.len));
        }
        // Read into spare capacity (no zero-filling of megabytes first).
        b.reserve_exact(data_len as usize);
        let got = (&mut self.src).take(data_len).read_to_end(&mut b).map_err(io(data_at))?;
        if (got as u64) < data_len {
            return Err(truncated(data_at + data_len, data_at + got as u64));
        }
        Ok(b)
    }

    /// The connection and chunk info records after the chunks.
    fn read_index(&mut self) -> Result<(), BagError> {
        let mut at = self.header.index_pos;
        while at < self.len {
            let b = self.read_record_at(at, "an index record")?;
            let rec_err = |what, source| BagError::Record { what, offset: at, source };
            let (raw, used) = record::parse_record(&b).map_err(|e| rec_err("index record", e))?;
            match raw.header.op().map_err(|e| rec_err("index record", e))? {
                op::CONNECTION => {
                    let c = Connection::decode(&raw).map_err(|e| rec_err("connection", e))?;
                    self.connections.insert(c.id, Arc::new(c));
                }
                op::CHUNK_INFO => {
                    let ci = ChunkInfo::decode(&raw).map_err(|e| rec_err("chunk info", e))?;
                    if ci.chunk_pos < MAGIC.len() as u64 || ci.chunk_pos >= self.header.index_pos {
                        return Err(BagError::Index(format!("chunk info at byte {at} puts its chunk at byte {}, outside the chunk section", ci.chunk_pos)));
                    }
                    if ci.start_time > ci.end_time {
                        return Err(BagError::Index(format!("chunk info at byte {at}: start time {} after end time {}", ci.start_time, ci.end_time)));
                    }
                    self.chunks.push(ci);
                }
                other => return Err(BagError::Index(format!("a record of op {other:#04x} at byte {at} in the index section"))),
            }
            at += used as u64;
        }
        if self.connections.len() != self.header.conn_count as usize {
            return Err(BagError::Index(format!("the header counts {} connections, the index holds {}", self.header.conn_count, self.connections.len())));
        }
        if self.chunks.len() != self.header.chunk_count as usize {
            return Err(BagError::Index(format!("the header counts {} chunks, the index holds {}", self.header.chunk_count, self.chunks.len())));
        }
        for ci in &self.chunks {
            if let Some((conn, _)) = ci.counts.iter().find(|(c, _)| !self.connections.contains_key(c)) {
                return Err(BagError::Index(format!("chunk at byte {} counts messages of connection {conn}, which the index does not have", ci.chunk_pos)));
            }
        }
        self.chunks.sort_by_key(|c| (c.start_time, c.chunk_pos));
        Ok(())
    }

    /// The messages of chunk `i` (in time order), checked against its chunk info.
    fn read_chunk(&mut self, i: usize) -> Result<Vec<(Time, usize, Message)>, BagError> {
        let info = self.chunks[i].clone();
        let at = info.chunk_pos;
        let b = self.read_record_at(at, "a chunk")?;
        let (raw, _) = record::parse_record(&b).map_err(|source| BagError::Record { what: "chunk", offset: at, source })?;
        let h = ChunkHeader::decode(&raw).map_err(|source| BagError::Record { what: "chunk", offset: at, source })?;
        let chunk_err = |reason: String| BagError::Chunk { offset: at, reason };
        if h.size > MAX_CHUNK_BYTES {
            return Err(chunk_err(format!("claims {} bytes decompressed, more than the {MAX_CHUNK_BYTES} accepted", h.size)));
        }
        let data = Arc::new(decompress(h.compression, raw.data, h.size).map_err(|e| match e {
            Decompress::Unknown => chunk_err(format!("unknown compression {:?} (rosbag writes none, bz2 or lz4)", h.compression)),
            Decompress::Failed(source) => BagError::Decompress { offset: at, compression: h.compression.to_string(), source },
        })?);
        if data.len() != h.size as usize {
            return Err(chunk_err(format!("{} bytes once decompressed, its header says {}", data.len(), h.size)));
        }
        let mut out = Vec::with_capacity(message_capacity(info.messages(), data.len()));
        let mut counts: BTreeMap<u32, u32> = BTreeMap::new();
        let mut pos = 0;
        while pos < data.len() {
            let inner = |source| BagError::Chunk { offset: at, reason: format!("record at byte {pos} of the decompressed chunk: {source}") };
            let (r, used) = record::parse_record(&data[pos..]).map_err(inner)?;
            match r.header.op().map_err(inner)? {
                op::MESSAGE_DATA => {
                    let m = MessageHeader::decode(&r).map_err(inner)?;
                    let Some(connection) = self.connections.get(&m.conn) else {
                        return Err(chunk_err(format!("a message of connection {} at byte {pos}, which the index does not have", m.conn)));
                    };
                    if m.time < info.start_time || m.time > info.end_time {
                        return Err(chunk_err(format!("a message at time {} outside the chunk's indexed span {}..{}", m.time, info.start_time, info.end_time)));
                    }
                    *counts.entry(m.conn).or_insert(0) += 1;
                    let seq = out.len();
                    // The record's data is its last bytes.
                    let start = pos + used - r.data.len();
                    let data = Shared { chunk: data.clone(), range: start..start + r.data.len() };
                    out.push((m.time, seq, Message { connection: connection.clone(), time: m.time, data }));
                }
                // Each connection is also in the index, which is what the reader uses.
                op::CONNECTION => {}
                other => return Err(chunk_err(format!("a record of op {other:#04x} at byte {pos} inside the chunk"))),
            }
            pos += used;
        }
        let indexed: BTreeMap<u32, u32> = info.counts.iter().copied().filter(|&(_, n)| n > 0).collect();
        if counts != indexed {
            return Err(chunk_err(format!("holds messages per connection {counts:?}, the index says {indexed:?}")));
        }
        out.sort_by_key(|(t, seq, _)| (*t, *seq));
        Ok(out)
    }
}

/// The smallest message record: header length, `op`, `conn` and `time` fields, data length.
const MIN_MESSAGE_RECORD: usize = 4 + (4 + 4) + (4 + 9) + (4 + 13) + 4;

/// Room for the messages a chunk's index claims, but never more than its bytes can hold: the
/// index is read from the file, and a damaged one claiming billions made this allocate
/// gigabytes before the chunk was checked against it (found by fuzz/ros1_bag_import).
fn message_capacity(claimed: u64, chunk_bytes: usize) -> usize {
    claimed.min((chunk_bytes / MIN_MESSAGE_RECORD) as u64) as usize
}

fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

enum Decompress {
    Unknown,
    Failed(std::io::Error),
}

/// A chunk's records, decompressed; at most `size + 1` bytes are produced, so a stream that
/// inflates past its declared size is noticed without being inflated in full.
fn decompress(compression: &str, data: &[u8], size: u32) -> Result<Vec<u8>, Decompress> {
    let limit = size as u64 + 1;
    let mut out = Vec::with_capacity(size as usize);
    match compression {
        "none" => out.extend_from_slice(data),
        "lz4" => {
            let d = lz4::Decoder::new(data).map_err(Decompress::Failed)?;
            d.take(limit).read_to_end(&mut out).map_err(Decompress::Failed)?;
        }
        "bz2" => {
            bzip2::read::BzDecoder::new(data).take(limit).read_to_end(&mut out).map_err(Decompress::Failed)?;
        }
        _ => return Err(Decompress::Unknown),
    }
    Ok(out)
}

/// Messages of a bag in receive-time order (see the module docs).
pub struct Messages<R> {
    bag: Bag<R>,
    next_chunk: usize,
    pending: BinaryHeap<Reverse<Pending>>,
}

/// A message waiting in the merge, ordered by (time, chunk, place in the chunk).
struct Pending {
    key: (Time, usize, usize),
    msg: Message,
}

impl PartialEq for Pending {
    fn eq(&self, o: &Self) -> bool {
        self.key == o.key
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Pending {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.key.cmp(&o.key)
    }
}

impl<R> Messages<R> {
    pub fn bag(&self) -> &Bag<R> {
        &self.bag
    }
}

impl<R: Read + Seek> Iterator for Messages<R> {
    type Item = Result<Message, BagError>;

    fn next(&mut self) -> Option<Self::Item> {
        // A chunk must be read before any message later than its start time is handed out: one
        // of its messages may be earlier. Chunks starting at the same time as the earliest
        // pending message are read too, so equal times come in file order.
        while let Some(info) = self.bag.chunks.get(self.next_chunk) {
            let earliest = self.pending.peek().map(|Reverse(p)| p.key.0);
            if earliest.is_some_and(|t| t < info.start_time) {
                break;
            }
            let i = self.next_chunk;
            self.next_chunk += 1;
            match self.bag.read_chunk(i) {
                Ok(msgs) => self.pending.extend(msgs.into_iter().map(|(t, seq, msg)| Reverse(Pending { key: (t, i, seq), msg }))),
                Err(e) => {
                    // Nothing after a damaged chunk: its messages could not be placed in order.
                    self.next_chunk = self.bag.chunks.len();
                    self.pending.clear();
                    return Some(Err(e));
                }
            }
        }
        self.pending.pop().map(|Reverse(p)| Ok(p.msg))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    #[test]
    fn the_room_for_a_chunks_messages_is_bounded_by_its_bytes_not_by_its_index() {
        assert_eq!(super::message_capacity(3, 10_000), 3);
        assert_eq!(super::message_capacity(u64::from(u32::MAX) * 40, 4096), 4096 / super::MIN_MESSAGE_RECORD);
        assert_eq!(super::message_capacity(5, 0), 0);
    }

    use super::*;
    use crate::record::write;
    use std::io::{Cursor, Write};

    /// A bag as rosbag lays it out: magic, a 4096-byte header record, chunks each followed by
    /// their index data records, then connections and chunk infos. `chunks`: compression and
    /// (connection, time in ns, data) per message, in file order.
    pub(crate) fn build_bag(conns: &[(u32, &str, &str)], chunks: &[(&str, Vec<(u32, u64, Vec<u8>)>)]) -> Vec<u8> {
        let t = |ns: u64| Time { sec: (ns / 1_000_000_000) as u32, nsec: (ns % 1_000_000_000) as u32 };
        let conn_record = |&(id, topic, ty): &(u32, &str, &str)| {
            let data: Vec<u8> = [write::field("topic", topic.as_bytes()), write::field("type", ty.as_bytes()), write::field("md5sum", b"0123456789abcdef0123456789abcdef"), write::field("message_definition", b"")].concat();
            write::record(&[("op", &[op::CONNECTION]), ("conn", &id.to_le_bytes()), ("topic", topic.as_bytes())], &data)
        };
        let mut body = Vec::new();
        let mut infos = Vec::new();
        let start = MAGIC.len() as u64 + 4096;
        for (compression, msgs) in chunks {
            let mut plain: Vec<u8> = conns.iter().map(conn_record).collect::<Vec<_>>().concat();
            for (conn, ns, data) in msgs {
                plain.extend(write::record(&[("op", &[op::MESSAGE_DATA]), ("conn", &conn.to_le_bytes()), ("time", &write::time(t(*ns)))], data));
            }
            let packed = match *compression {
                "lz4" => {
                    let mut e = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
                    e.write_all(&plain).unwrap();
                    e.finish().0
                }
                "bz2" => {
                    let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::default());
                    e.write_all(&plain).unwrap();
                    e.finish().unwrap()
                }
                _ => plain.clone(),
            };
            let pos = start + body.len() as u64;
            body.extend(write::record(&[("op", &[op::CHUNK]), ("compression", compression.as_bytes()), ("size", &(plain.len() as u32).to_le_bytes())], &packed));
            let mut counts: BTreeMap<u32, u32> = BTreeMap::new();
            for (conn, _, _) in msgs {
                *counts.entry(*conn).or_default() += 1;
            }
            let (lo, hi) = (msgs.iter().map(|m| m.1).min().unwrap_or(0), msgs.iter().map(|m| m.1).max().unwrap_or(0));
            infos.push((pos, lo, hi, counts));
        }
        let index_pos = start + body.len() as u64;
        for c in conns {
            body.extend(conn_record(c));
        }
        for (pos, lo, hi, counts) in &infos {
            let data: Vec<u8> = counts.iter().flat_map(|(c, n)| [c.to_le_bytes(), n.to_le_bytes()].concat()).collect();
            body.extend(write::record(
                &[
                    ("op", &[op::CHUNK_INFO]),
                    ("ver", &1u32.to_le_bytes()),
                    ("chunk_pos", &pos.to_le_bytes()),
                    ("start_time", &write::time(t(*lo))),
                    ("end_time", &write::time(t(*hi))),
                    ("count", &(counts.len() as u32).to_le_bytes()),
                ],
                &data,
            ));
        }
        let mut header = write::record(
            &[("index_pos", &index_pos.to_le_bytes()), ("conn_count", &(conns.len() as u32).to_le_bytes()), ("chunk_count", &(chunks.len() as u32).to_le_bytes()), ("op", &[op::BAG_HEADER])],
            &[],
        );
        // rosbag pads the header record's data with spaces to 4096 bytes in all.
        let pad = 4096 - header.len();
        header.truncate(header.len() - 4);
        header.extend_from_slice(&(pad as u32).to_le_bytes());
        header.extend(std::iter::repeat_n(b' ', pad));
        [MAGIC.to_vec(), header, body].concat()
    }

    fn times(bag: &[u8]) -> Result<Vec<(u32, u64, Vec<u8>)>, BagError> {
        Bag::new(Cursor::new(bag.to_vec()))?
            .into_messages().map(|m| m.map(|m| (m.connection.id, m.time.ns(), m.data.to_vec()))).collect()
    }

    #[test]
    fn messages_come_in_time_order_across_overlapping_chunks_of_every_compression() {
        let conns = [(0, "/a", "std_msgs/UInt32"), (1, "/b", "std_msgs/String")];
        let m = |c: u32, ns: u64| (c, ns, format!("{c}@{ns}").into_bytes());
        let bag = build_bag(&conns, &[("lz4", vec![m(0, 10), m(1, 30), m(0, 50)]), ("bz2", vec![m(1, 20), m(0, 30), m(1, 60)]), ("none", vec![m(0, 70)])]);
        let b = Bag::new(Cursor::new(bag.clone())).unwrap();
        assert_eq!(b.message_count(), 7);
        assert_eq!(b.message_counts(), BTreeMap::from([(0, 4), (1, 3)]));
        assert_eq!(b.connections()[&1].topic, "/b");
        let got: Vec<(u32, u64)> = times(&bag).unwrap().into_iter().map(|(c, t, d)| {
            assert_eq!(d, format!("{c}@{t}").into_bytes());
            (c, t)
        }).collect();
        // Equal times (30) keep the file's order: the first chunk's message first.
        assert_eq!(got, [(0, 10), (1, 20), (1, 30), (0, 30), (0, 50), (1, 60), (0, 70)]);
    }

    #[test]
    fn damaged_bags_are_errors_that_say_where() {
        let conns = [(0, "/a", "std_msgs/UInt32")];
        let bag = build_bag(&conns, &[("lz4", vec![(0, 5, vec![1, 2, 3, 4])])]);
        assert!(matches!(Bag::new(Cursor::new(b"#ROSBAG V1.2\n".to_vec())), Err(BagError::NotABag)));
        assert!(matches!(Bag::new(Cursor::new(Vec::new())), Err(BagError::NotABag)));
        // Cut anywhere: an error at open or while reading, never a panic, never fewer messages
        // reported as a success.
        for cut in 0..bag.len() {
            assert!(times(&bag[..cut]).is_err(), "a bag cut at {cut} of {} bytes was read", bag.len());
        }
        let cut = &bag[..bag.len() - 10];
        match Bag::new(Cursor::new(cut.to_vec())) {
            Err(BagError::Truncated { what, need, len }) => assert!(what.contains("index record") && need > len, "{what}"),
            other => panic!("{:?}", other.err()),
        }
        // Unindexed: the recorder never wrote index_pos.
        let mut open = bag.clone();
        let at = open.windows(10).position(|w| w == b"index_pos=").unwrap() + 10;
        open[at..at + 8].copy_from_slice(&0u64.to_le_bytes());
        assert!(matches!(Bag::new(Cursor::new(open)), Err(BagError::Unindexed)));
        // A flipped byte inside the compressed chunk.
        let mut bad = bag.clone();
        let chunk_data = MAGIC.len() + 4096 + 60;
        bad[chunk_data] ^= 0xff;
        let e = times(&bad).unwrap_err();
        assert!(matches!(e, BagError::Decompress { .. } | BagError::Chunk { .. }), "{e}");
        // An index that counts a message the chunk does not have.
        let mut lying = bag.clone();
        let ci = lying.windows(6).rposition(|w| w == b"count=").unwrap();
        let data_start = lying.len() - 8;
        assert!(data_start > ci);
        lying[data_start + 4..].copy_from_slice(&2u32.to_le_bytes());
        let e = times(&lying).unwrap_err();
        assert!(e.to_string().contains("the index says"), "{e}");
    }

    #[test]
    fn a_chunk_claiming_more_than_it_holds_is_refused_before_allocation() {
        let conns = [(0, "/a", "std_msgs/UInt32")];
        let mut bag = build_bag(&conns, &[("none", vec![(0, 5, vec![1, 2, 3, 4])])]);
        let at = bag.windows(5).position(|w| w == b"size=").unwrap() + 5;
        bag[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = times(&bag).unwrap_err();
        assert!(e.to_string().contains("more than the"), "{e}");
        bag[at..at + 4].copy_from_slice(&1000u32.to_le_bytes());
        let e = times(&bag).unwrap_err();
        assert!(e.to_string().contains("its header says 1000"), "{e}");
    }
}
