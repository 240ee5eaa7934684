//! `map.copc.laz`: COPC 1.0 (LAS 1.4, point format 7 plus the map's two extra-bytes floats,
//! LAZ-compressed, one LAZ chunk per octree node, the octree's hierarchy as an EVLR), the
//! same fields and CRS as `map.las` in about 0.27 of its bytes (BENCHMARKS.md).
//!
//! Not `copc-rs`'s writer: it keeps every octree node that has not reached its maximum size
//! in memory until the file closes (on a surface map nearly every node, so nearly the whole
//! cloud), takes one heap-allocated `las::Point` per point, and in its streaming (greedy)
//! mode puts the first points that arrive into the root instead of a sample of the whole
//! map. Here the points go through a bounded external sort into Morton order of the octree
//! cube, in which every node at every level is one contiguous stretch, so only the nodes on
//! the path from the root to the current point are open: memory is the sort's buffer plus a
//! few nodes, whatever the size of the map. `copc-rs`'s reader checks the files in the tests.
//!
//! Chunks are compressed over all cores a batch of closed nodes at a time.
//!
//! Level of detail: a node's cube is divided into `GRID`^3 cells; a point goes to the
//! shallowest node on its path whose cell holding it is still empty (so every level is an
//! even sample of the map at the node's spacing), the deepest level takes the rest.

use std::collections::BinaryHeap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::geodesy::EnuFrame;

use super::cloud::MapPoint;
use super::io::{self, MapIoError, LAS_EVLR_AT, LAS_RECORD_LEN, LAS_SCALE};
use super::utm::{EnuToUtm, UtmZone};

/// Bits of each axis of a point's position in the octree cube (3 x 21 = a 63-bit Morton key).
const KEY_BITS: u32 = 21;
/// Cells per node side for the level of detail, as a power of two (128: a node holds at most
/// about 128^2 points on a surface, a few tens of thousands, as PDAL's writer aims for).
const GRID_BITS: u32 = 7;
/// Deepest level (so that the cells still fit in the key's bits).
const MAX_DEPTH: u32 = KEY_BITS - GRID_BITS;
/// Records the sort holds before it spills a sorted run (32 bytes each: 128 MB).
const SORT_BUFFER: usize = 4 << 20;
/// The COPC info VLR starts right after the 375-byte header (the spec requires it first).
const INFO_AT: u64 = 375 + 54;

/// A point on its way through the sort: Morton key, scaled LAS coordinates, the rest of the
/// record's fields.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Rec {
    key: u64,
    q: [i32; 3],
    rgb: [u8; 3],
    grvi: f32,
    height: f32,
}

const REC_BYTES: usize = 32;

impl Rec {
    fn encode(&self) -> [u8; REC_BYTES] {
        let mut b = [0u8; REC_BYTES];
        b[..8].copy_from_slice(&self.key.to_le_bytes());
        for k in 0..3 {
            b[8 + 4 * k..12 + 4 * k].copy_from_slice(&self.q[k].to_le_bytes());
        }
        b[20..23].copy_from_slice(&self.rgb);
        b[24..28].copy_from_slice(&self.grvi.to_le_bytes());
        b[28..32].copy_from_slice(&self.height.to_le_bytes());
        b
    }

    fn decode(b: &[u8; REC_BYTES]) -> Rec {
        let u = |i: usize| [b[i], b[i + 1], b[i + 2], b[i + 3]];
        Rec {
            key: u64::from_le_bytes(b[..8].try_into().expect("8 bytes")),
            q: [0, 1, 2].map(|k| i32::from_le_bytes(u(8 + 4 * k))),
            rgb: [b[20], b[21], b[22]],
            grvi: f32::from_le_bytes(u(24)),
            height: f32::from_le_bytes(u(28)),
        }
    }

    fn record(&self) -> [u8; LAS_RECORD_LEN] {
        io::las_record(self.q, &MapPoint { position: [0.0; 3], rgb: self.rgb, grvi: self.grvi, height: self.height })
    }
}

/// Spreads the low 21 bits of `v` to every third bit.
fn spread(v: u64) -> u64 {
    let mut x = v & 0x1f_ffff;
    x = (x | x << 32) & 0x1f00000000ffff;
    x = (x | x << 16) & 0x1f0000ff0000ff;
    x = (x | x << 8) & 0x100f00f00f00f00f;
    x = (x | x << 4) & 0x10c30c30c30c30c3;
    (x | x << 2) & 0x1249249249249249
}

/// The octree cube in the file's coordinates.
#[derive(Clone, Copy, Debug)]
struct Cube {
    min: [f64; 3],
    edge: f64,
}

impl Cube {
    /// Cell of each axis at `KEY_BITS` resolution of the stored (scaled) coordinates.
    fn cell(&self, q: [i32; 3], offset: [f64; 3]) -> [u32; 3] {
        let n = (1u64 << KEY_BITS) as f64;
        [0, 1, 2].map(|k| (((q[k] as f64 * LAS_SCALE + offset[k] - self.min[k]) / self.edge * n).floor()).clamp(0.0, n - 1.0) as u32)
    }
}

/// Sorts records by key within a memory bound: full buffers become sorted run files, merged
/// at the end.
struct Sorter {
    buf: Vec<Rec>,
    dir: PathBuf,
    runs: Vec<PathBuf>,
}

impl Sorter {
    fn push(&mut self, r: Rec) -> Result<(), MapIoError> {
        self.buf.push(r);
        if self.buf.len() == SORT_BUFFER {
            self.spill()?;
        }
        Ok(())
    }

    fn spill(&mut self) -> Result<(), MapIoError> {
        self.buf.sort_unstable_by_key(|r| r.key);
        let path = self.dir.join(format!(".map.copc-run-{}", self.runs.len()));
        let mut w = io::create(&path)?;
        for r in &self.buf {
            w.write_all(&r.encode()).map_err(io::io(&path))?;
        }
        w.flush().map_err(io::io(&path))?;
        self.runs.push(path);
        self.buf.clear();
        Ok(())
    }

    /// Calls `f` with every record in key order; the runs go when the sorter does.
    fn drain(mut self, mut f: impl FnMut(Rec) -> Result<(), MapIoError>) -> Result<(), MapIoError> {
        if self.runs.is_empty() {
            self.buf.sort_unstable_by_key(|r| r.key);
            return self.buf.iter().try_for_each(|r| f(*r));
        }
        if !self.buf.is_empty() {
            self.spill()?;
        }
        let result = (|| {
            let mut readers = Vec::with_capacity(self.runs.len());
            for p in &self.runs {
                readers.push(BufReader::with_capacity(1 << 16, File::open(p).map_err(io::io(p))?));
            }
            let next = |i: usize, readers: &mut Vec<BufReader<File>>| -> Result<Option<Rec>, MapIoError> {
                let mut b = [0u8; REC_BYTES];
                match readers[i].read_exact(&mut b) {
                    Ok(()) => Ok(Some(Rec::decode(&b))),
                    Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => Ok(None),
                    Err(e) => Err(io::io(&self.runs[i])(e)),
                }
            };
            let mut head: Vec<Option<Rec>> = (0..readers.len()).map(|i| next(i, &mut readers)).collect::<Result<_, _>>()?;
            let mut heap: BinaryHeap<_> = head.iter().enumerate().filter_map(|(i, r)| r.map(|r| std::cmp::Reverse((r.key, i)))).collect();
            while let Some(std::cmp::Reverse((_, i))) = heap.pop() {
                f(head[i].take().expect("a head for every heap entry"))?;
                if let Some(r) = next(i, &mut readers)? {
                    heap.push(std::cmp::Reverse((r.key, i)));
                    head[i] = Some(r);
                }
            }
            Ok(())
        })();
        result
    }
}

/// A map that fails before its file is written leaves no run behind.
impl Drop for Sorter {
    fn drop(&mut self) {
        for p in self.runs.drain(..) {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// An octree node being filled: its key (level and x y z), the level-of-detail cells taken
/// (a bitset of `GRID`^3 bits, 256 KB: a hash set cost more time than the LAZ coding; none at
/// the deepest level, which takes every point), its point records.
struct Node {
    level: u32,
    xyz: [u32; 3],
    taken: Vec<u64>,
    points: Vec<u8>,
}

impl Node {
    fn new(level: u32, xyz: [u32; 3], deepest: bool) -> Node {
        let taken = if deepest { Vec::new() } else { vec![0u64; 1 << (3 * GRID_BITS - 6)] };
        Node { level, xyz, taken, points: Vec::new() }
    }

    /// Takes `cell`; false when it was taken already.
    fn take(&mut self, cell: u32) -> bool {
        let (w, b) = ((cell >> 6) as usize, 1u64 << (cell & 63));
        let free = self.taken[w] & b == 0;
        self.taken[w] |= b;
        free
    }
}

/// Points of closed nodes compressed at once, over all cores (44 MB of records).
const COMPRESS_BATCH: usize = 1 << 20;

/// One node's points as one LAZ chunk (chunks are independent: each starts the coders anew).
fn compress_chunk(points: &[u8], vlr: &laz::LazVlr) -> Result<Vec<u8>, laz::LasZipError> {
    use laz::record::RecordCompressor;
    let mut c = laz::record::LayeredPointRecordCompressor::new(std::io::Cursor::new(Vec::with_capacity(points.len() / 3)));
    c.set_fields_from(vlr.items())?;
    for p in points.chunks_exact(LAS_RECORD_LEN) {
        c.compress_next(p)?;
    }
    c.done()?;
    Ok(Box::new(c).box_into_inner().into_inner())
}

/// A hierarchy entry: key, chunk offset, chunk bytes, points.
struct Entry {
    level: u32,
    xyz: [u32; 3],
    offset: u64,
    bytes: u64,
    points: u64,
}

/// Streams the map's points into `map.copc.laz`. The count, given first, and the ENU bounds
/// of the map (from the output stage's first pass) fix the octree cube before any point.
pub struct CopcWriter {
    path: PathBuf,
    origin: EnuFrame,
    zone: UtmZone,
    offset: [f64; 3],
    cube: Cube,
    depth: u32,
    sorter: Sorter,
    lo: [f64; 3],
    hi: [f64; 3],
    expected: u64,
    written: u64,
}

impl CopcWriter {
    /// `enu_lo`/`enu_hi` bound the points in ENU; `voxel_m` sets the deepest level (its
    /// cells no larger than a voxel); sort runs beyond memory go into `scratch`.
    pub fn create(path: &Path, points: u64, origin: &EnuFrame, enu_lo: [f32; 3], enu_hi: [f32; 3], voxel_m: f64, scratch: &Path) -> Result<CopcWriter, MapIoError> {
        let (zone, offset) = io::las_frame(origin);
        // The cube holds the UTM images of the ENU box's corners (ENU to UTM turns by the
        // meridian convergence and scales by about 1; over the map it is affine to well
        // under a millimetre), with a margin.
        let conv = EnuToUtm::new(origin, zone);
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for c in 0..8 {
            let p = [0, 1, 2].map(|k| if (c >> k) & 1 == 1 { enu_hi[k] as f64 } else { enu_lo[k] as f64 });
            let g = conv.exact(p);
            for k in 0..3 {
                lo[k] = lo[k].min(g[k]);
                hi[k] = hi[k].max(g[k]);
            }
        }
        let edge = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f64, f64::max) * 1.01 + 1.0;
        let centre = [0, 1, 2].map(|k| (lo[k] + hi[k]) / 2.0);
        let cube = Cube { min: centre.map(|c| c - edge / 2.0), edge };
        let depth = ((edge / ((1 << GRID_BITS) as f64 * voxel_m.max(1e-6))).log2().ceil().max(0.0) as u32).min(MAX_DEPTH);
        // Created now so that a path that cannot be written fails before the work.
        File::create(path).map_err(io::io(path))?;
        Ok(CopcWriter {
            path: path.into(),
            origin: *origin,
            zone,
            offset,
            cube,
            depth,
            sorter: Sorter { buf: Vec::with_capacity((points as usize).min(SORT_BUFFER)), dir: scratch.into(), runs: Vec::new() },
            lo: [f64::INFINITY; 3],
            hi: [f64::NEG_INFINITY; 3],
            expected: points,
            written: 0,
        })
    }

    /// Projects a chunk to UTM (over all cores) and hands it to the sort.
    pub fn push_chunk(&mut self, points: &[MapPoint]) -> Result<(), MapIoError> {
        let geo = io::project_chunk(points, &self.origin, self.zone);
        for (p, g) in points.iter().zip(&geo) {
            let q = io::scaled(*g, self.offset, &mut self.lo, &mut self.hi);
            let c = self.cube.cell(q, self.offset);
            let key = spread(c[0] as u64) << 2 | spread(c[1] as u64) << 1 | spread(c[2] as u64);
            self.sorter.push(Rec { key, q, rgb: p.rgb, grvi: p.grvi, height: p.height })?;
        }
        self.written += points.len() as u64;
        Ok(())
    }

    /// Sorts, writes the nodes, the chunk table, the hierarchy and the header's final fields;
    /// syncs. The UTM zone used.
    pub fn finish(self) -> Result<UtmZone, MapIoError> {
        let path = self.path.clone();
        let e = io::io(&path);
        if self.written != self.expected {
            return Err(MapIoError::Io { path: path.clone(), source: std::io::Error::other(format!("{} points written where the header says {}", self.written, self.expected)) });
        }
        let data = io::map_vlr_data(&self.origin, self.zone);
        let laz_vlr = laz::LazVlrBuilder::default()
            .with_point_format(7, 8)
            .map_err(|source| MapIoError::Laz { path: path.clone(), source })?
            .with_variable_chunk_size()
            .build();
        let mut laz_data = Vec::new();
        laz_vlr.write_to(&mut laz_data).map_err(&e)?;
        let info = [0u8; 160];
        let [a, b, c] = io::map_vlrs(&data);
        let vlrs = [("copc", 1, "COPC info", &info[..]), ("laszip encoded", 22204, "laz variable chunks", &laz_data[..]), a, b, c];
        let header = io::las_header(7 | 0x80, LAS_RECORD_LEN as u16, self.expected, self.offset, &vlrs);
        let mut w = BufWriter::with_capacity(1 << 20, File::create(&path).map_err(&e)?);
        w.write_all(&header).map_err(&e)?;
        // LAZ point data: the offset of the chunk table (written last), then the chunks.
        let table_offset_at = header.len() as u64;
        w.write_all(&(-1i64).to_le_bytes()).map_err(&e)?;
        let mut at = table_offset_at + 8;
        let mut table = laz::laszip::ChunkTable::default();
        let mut entries: Vec<Entry> = Vec::new();
        let mut open: Vec<Node> = Vec::new();
        let mut closed: Vec<Node> = Vec::new();
        let mut closed_points = 0usize;
        let (cube, offset, depth) = (self.cube, self.offset, self.depth);
        // Compresses the closed nodes over all cores and writes them in order.
        let mut write_closed = |closed: &mut Vec<Node>, w: &mut BufWriter<File>| -> Result<(), MapIoError> {
            use rayon::prelude::*;
            let chunks: Vec<Vec<u8>> = closed.par_iter().map(|n| compress_chunk(&n.points, &laz_vlr)).collect::<Result<_, _>>().map_err(|source| MapIoError::Laz { path: path.clone(), source })?;
            for (n, c) in closed.drain(..).zip(chunks) {
                w.write_all(&c).map_err(&e)?;
                let points = (n.points.len() / LAS_RECORD_LEN) as u64;
                table.push(laz::laszip::ChunkTableEntry { point_count: points, byte_count: c.len() as u64 });
                entries.push(Entry { level: n.level, xyz: n.xyz, offset: at, bytes: c.len() as u64, points });
                at += c.len() as u64;
            }
            Ok(())
        };
        self.sorter.drain(|r| {
            let c = cube.cell(r.q, offset);
            let at = |level: u32| c.map(|v| v >> (KEY_BITS - level));
            // Nodes the point is outside of are complete (Morton order): close them.
            let keep = open.iter().take_while(|n| n.xyz == at(n.level)).count();
            while open.len() > keep {
                let n = open.pop().expect("an open node");
                if !n.points.is_empty() {
                    closed_points += n.points.len() / LAS_RECORD_LEN;
                    closed.push(n);
                }
            }
            if closed_points >= COMPRESS_BATCH {
                write_closed(&mut closed, &mut w)?;
                closed_points = 0;
            }
            let rec = r.record();
            for level in 0..=depth {
                if open.len() == level as usize {
                    open.push(Node::new(level, at(level), level == depth));
                }
                let node = &mut open[level as usize];
                let s = KEY_BITS - level - GRID_BITS;
                let m = (1 << GRID_BITS) - 1;
                let cell = ((c[0] >> s) & m) << (2 * GRID_BITS) | ((c[1] >> s) & m) << GRID_BITS | ((c[2] >> s) & m);
                if level == depth || node.take(cell) {
                    node.points.extend_from_slice(&rec);
                    break;
                }
            }
            Ok(())
        })?;
        closed.extend(open.drain(..).rev().filter(|n| !n.points.is_empty()));
        write_closed(&mut closed, &mut w)?;
        let table_at = at;
        table.write_to(&mut w, &laz_vlr).map_err(&e)?;
        // The hierarchy: one page with every node.
        let evlr_at = w.stream_position().map_err(&e)?;
        let mut page = Vec::with_capacity(entries.len() * 32);
        for n in &entries {
            for v in [n.level, n.xyz[0], n.xyz[1], n.xyz[2]] {
                page.extend_from_slice(&(v as i32).to_le_bytes());
            }
            page.extend_from_slice(&n.offset.to_le_bytes());
            page.extend_from_slice(&(n.bytes as i32).to_le_bytes());
            page.extend_from_slice(&(n.points as i32).to_le_bytes());
        }
        let mut evlr = Vec::with_capacity(60);
        evlr.extend_from_slice(&0u16.to_le_bytes());
        evlr.extend_from_slice(&fixed16("copc"));
        evlr.extend_from_slice(&1000u16.to_le_bytes());
        evlr.extend_from_slice(&(page.len() as u64).to_le_bytes());
        let mut desc = [0u8; 32];
        desc[..19].copy_from_slice(b"EPT hierarchy pages");
        evlr.extend_from_slice(&desc);
        w.write_all(&evlr).map_err(&e)?;
        w.write_all(&page).map_err(&e)?;
        w.flush().map_err(&e)?;
        let mut f = w.into_inner().map_err(|err| MapIoError::Io { path: path.clone(), source: err.into_error() })?;
        io::write_las_bounds(&mut f, self.lo, self.hi).map_err(&e)?;
        let patch = |f: &mut File, at: u64, bytes: &[u8]| -> std::io::Result<()> {
            f.seek(SeekFrom::Start(at))?;
            f.write_all(bytes)
        };
        patch(&mut f, table_offset_at, &(table_at as i64).to_le_bytes()).map_err(&e)?;
        let mut ev = evlr_at.to_le_bytes().to_vec();
        ev.extend_from_slice(&1u32.to_le_bytes());
        patch(&mut f, LAS_EVLR_AT, &ev).map_err(&e)?;
        let half = cube.edge / 2.0;
        let mut info = Vec::with_capacity(160);
        for v in [cube.min[0] + half, cube.min[1] + half, cube.min[2] + half, half, cube.edge / (1 << GRID_BITS) as f64] {
            info.extend_from_slice(&v.to_le_bytes());
        }
        info.extend_from_slice(&(evlr_at + 60).to_le_bytes());
        info.extend_from_slice(&(page.len() as u64).to_le_bytes());
        info.extend_from_slice(&0f64.to_le_bytes()); // GPS time range: the points carry none
        info.extend_from_slice(&0f64.to_le_bytes());
        patch(&mut f, INFO_AT, &info).map_err(&e)?;
        f.sync_all().map_err(&e)?;
        Ok(self.zone)
    }
}

fn fixed16(s: &str) -> [u8; 16] {
    let mut b = [0u8; 16];
    b[..s.len()].copy_from_slice(s.as_bytes());
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    #[test]
    fn morton_keys_order_every_octree_node_contiguously() {
        let key = |c: [u32; 3]| spread(c[0] as u64) << 2 | spread(c[1] as u64) << 1 | spread(c[2] as u64);
        assert_eq!(spread(0x1f_ffff), 0x1249249249249249);
        let mut seed = 3u64;
        let mut cells: Vec<[u32; 3]> = (0..5000)
            .map(|_| {
                [0; 3].map(|_| {
                    seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (seed >> 43) as u32 & 0x1f_ffff
                })
            })
            .collect();
        cells.sort_by_key(|c| key(*c));
        for level in [1, 2, 3, 5] {
            let node = |c: &[u32; 3]| c.map(|v| v >> (KEY_BITS - level));
            let mut seen = HashSet::new();
            let mut last = None;
            for c in &cells {
                let n = node(c);
                if last != Some(n) {
                    assert!(seen.insert(n), "node {n:?} at level {level} in two stretches");
                    last = Some(n);
                }
            }
        }
    }

    #[test]
    fn records_survive_the_run_files() {
        let r = Rec { key: 0x1234_5678_9abc, q: [-5, 7, 1 << 30], rgb: [1, 2, 255], grvi: -0.25, height: 1.5 };
        assert_eq!(Rec::decode(&r.encode()), r);
    }

    #[test]
    fn the_sort_spills_and_merges_in_key_order() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = Sorter { buf: Vec::new(), dir: dir.path().into(), runs: Vec::new() };
        let n = SORT_BUFFER * 2 + 1000;
        let mut seed = 9u64;
        for _ in 0..n {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            s.push(Rec { key: seed >> 2, q: [0; 3], rgb: [0; 3], grvi: 0.0, height: 0.0 }).unwrap();
        }
        assert_eq!(s.runs.len(), 2);
        let (mut count, mut last) = (0usize, 0u64);
        s.drain(|r| {
            assert!(r.key >= last);
            last = r.key;
            count += 1;
            Ok(())
        })
        .unwrap();
        assert_eq!(count, n);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "runs removed");
    }
}
