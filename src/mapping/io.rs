//! Map files: binary PLY (write and read back), LAS 1.4 (point format 7, UTM with its CRS as
//! a WKT VLR, GRVI and height as extra bytes) and PCD v0.7. Layouts are written by hand: each
//! is a header and fixed-size records (reference notes §5.2).

use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use crate::formats::ply::{self, parse_ply, PlyCloud};
use crate::geodesy::EnuFrame;

use super::cloud::MapPoint;
use super::utm::UtmZone;

#[derive(Debug, thiserror::Error)]
pub enum MapIoError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a PLY file this reader handles: {reason}")]
    Ply { path: PathBuf, reason: String },
    #[error("{path}: LAZ compression: {source}")]
    Laz {
        path: PathBuf,
        #[source]
        source: laz::LasZipError,
    },
    #[error("{path}: not a LAS/LAZ/COPC file this reader handles, or cut short: {source}")]
    Las {
        path: PathBuf,
        #[source]
        source: las::Error,
    },
}

pub(super) fn io(path: &Path) -> impl Fn(std::io::Error) -> MapIoError + '_ {
    move |source| MapIoError::Io { path: path.to_path_buf(), source }
}

pub(super) fn create(path: &Path) -> Result<BufWriter<std::fs::File>, MapIoError> {
    Ok(BufWriter::with_capacity(1 << 20, std::fs::File::create(path).map_err(io(path))?))
}

/// Binary little-endian PLY, one point at a time: float x y z (metres in `w`, ENU from the
/// origin), uchar red green blue, float scalar_GRVI, float scalar_height (CloudCompare turns
/// `scalar_*` into scalar fields); the origin in a comment. The count goes in the header, so it
/// is given first.
pub struct PlyWriter {
    w: BufWriter<std::fs::File>,
    path: PathBuf,
    expected: u64,
    written: u64,
}

impl PlyWriter {
    pub fn create(path: &Path, points: u64, origin: &EnuFrame) -> Result<PlyWriter, MapIoError> {
        let mut w = create(path)?;
        let comments = ["sensorbox map: x y z in metres, East-North-Up".to_string(), format!("enu_origin lat_deg {:.9} lon_deg {:.9} height_m {:.4}", origin.lat_deg, origin.lon_deg, origin.height_m)];
        let [x, y, z, r, g, b] = ply::XYZ_RGB;
        let header = ply::header(&comments, &[ply::Element { name: "vertex", count: points, properties: &[x, y, z, r, g, b, "float scalar_GRVI", "float scalar_height"] }]);
        w.write_all(header.as_bytes()).map_err(io(path))?;
        Ok(PlyWriter { w, path: path.into(), expected: points, written: 0 })
    }

    pub fn push(&mut self, p: &MapPoint) -> Result<(), MapIoError> {
        let mut rec = [0u8; 23];
        rec[..15].copy_from_slice(&ply::xyz_rgb_record(p.position, p.rgb));
        rec[15..19].copy_from_slice(&p.grvi.to_le_bytes());
        rec[19..23].copy_from_slice(&p.height.to_le_bytes());
        self.written += 1;
        self.w.write_all(&rec).map_err(io(&self.path))
    }

    pub fn finish(self) -> Result<(), MapIoError> {
        finish_points(self.w, &self.path, self.expected, self.written)
    }
}

/// Flushes and syncs a point file whose header promised `expected` points.
pub(super) fn finish_points(w: BufWriter<std::fs::File>, path: &Path, expected: u64, written: u64) -> Result<(), MapIoError> {
    if written != expected {
        return Err(MapIoError::Io { path: path.into(), source: std::io::Error::other(format!("{written} points written where the header says {expected}")) });
    }
    w.into_inner().map_err(|e| MapIoError::Io { path: path.into(), source: e.into_error() })?.sync_all().map_err(io(path))
}

/// Reads a map's points for `mesh`: COPC, LAZ or LAS (by their `LASF` signature), else PLY.
/// LAS coordinates go back to ENU about the origin the map names in its `sensorbox` VLR (the
/// frame of the PLY and of `map_path.csv`); a LAS file without one is read about its header
/// offset (no origin: the mesh is then in that shifted frame).
pub fn read_map(path: &Path) -> Result<PlyCloud, MapIoError> {
    let mut magic = [0u8; 4];
    let n = std::fs::File::open(path).and_then(|mut f| f.read(&mut magic)).map_err(io(path))?;
    if n == 4 && &magic == b"LASF" {
        read_las(path)
    } else {
        read_ply(path)
    }
}

fn read_las(path: &Path) -> Result<PlyCloud, MapIoError> {
    use las::Reader;
    let las_err = |source| MapIoError::Las { path: path.to_path_buf(), source };
    let mut reader = Reader::from_path(path).map_err(las_err)?;
    let header = reader.header().clone();
    let origin = header.all_vlrs().find(|v| v.user_id == ORIGIN_VLR_USER && v.record_id == ORIGIN_VLR_RECORD).and_then(|v| parse_origin(&v.data));
    let offset = [header.transforms().x.offset, header.transforms().y.offset, header.transforms().z.offset];
    let n = header.number_of_points() as usize;
    let mut positions = Vec::with_capacity(n);
    let mut rgb = header.point_format().has_color.then(|| Vec::with_capacity(n));
    let mut utm = Vec::with_capacity(if origin.is_some() { n } else { 0 });
    for p in reader.points() {
        let p = p.map_err(las_err)?;
        if origin.is_some() {
            utm.push([p.x, p.y, p.z]);
        } else {
            positions.push([(p.x - offset[0]) as f32, (p.y - offset[1]) as f32, (p.z - offset[2]) as f32]);
        }
        if let (Some(out), Some(c)) = (rgb.as_mut(), p.color) {
            out.push([c.red, c.green, c.blue].map(|v| (v >> 8) as u8));
        }
    }
    if let Some(o) = &origin {
        positions = super::utm::utm_to_enu(&utm, o).into_iter().map(|p| p.map(|v| v as f32)).collect();
    }
    Ok(PlyCloud { positions, rgb, origin })
}

fn parse_origin(data: &[u8]) -> Option<EnuFrame> {
    let text = std::str::from_utf8(data).ok()?.trim_end_matches('\0');
    let v: Vec<f64> = text.split_whitespace().filter_map(|w| w.parse().ok()).collect();
    (v.len() == 3 && text.starts_with("enu_origin")).then(|| EnuFrame::new(v[0], v[1], v[2]))
}

/// Reads the vertex element of a binary little-endian or ASCII PLY file (any property list;
/// x, y, z required; red, green, blue used when present). Faces and other elements after the
/// vertices are ignored.
pub fn read_ply(path: &Path) -> Result<PlyCloud, MapIoError> {
    let mut bytes = Vec::new();
    std::fs::File::open(path).and_then(|mut f| f.read_to_end(&mut bytes)).map_err(io(path))?;
    parse_ply(&bytes).map_err(|reason| MapIoError::Ply { path: path.to_path_buf(), reason })
}


/// Byte offset of the bounds (max x, min x, max y, min y, max z, min z) in a LAS 1.4 header.
pub(super) const LAS_BOUNDS_AT: u64 = 179;
/// Byte offset of the first EVLR's offset (u64) and the EVLR count (u32).
pub(super) const LAS_EVLR_AT: u64 = 235;
pub(super) const LAS_SCALE: f64 = 0.001;

/// LAS 1.4, point data record format 7 (x y z as scaled int32, RGB as u16) plus two extra
/// bytes fields (float GRVI, float height_above_ground), in chunks. Coordinates are UTM in the
/// zone of the origin, heights ellipsoidal, 1 mm scale; the CRS is an OGC WKT VLR (global
/// encoding bit 4), as LAS 1.4 requires for formats 6-10. The count goes in the header first;
/// the bounds, known only at the end, are written into it by [`LasWriter::finish`].
pub struct LasWriter {
    w: BufWriter<std::fs::File>,
    path: PathBuf,
    origin: EnuFrame,
    zone: UtmZone,
    offset: [f64; 3],
    lo: [f64; 3],
    hi: [f64; 3],
    expected: u64,
    written: u64,
}

/// A VLR: user id, record id, description, data.
pub(super) type Vlr<'a> = (&'a str, u16, &'a str, &'a [u8]);

/// Where a map's coordinates go in LAS: the origin's UTM zone and the header offset (the
/// origin rounded to a kilometre, its height to a metre).
pub(super) fn las_frame(origin: &EnuFrame) -> (UtmZone, [f64; 3]) {
    let zone = UtmZone::of(origin.lat_deg, origin.lon_deg);
    let (oe, on) = zone.project(origin.lat_deg, origin.lon_deg);
    (zone, [(oe / 1000.0).round() * 1000.0, (on / 1000.0).round() * 1000.0, origin.height_m.round()])
}

/// The map's own VLRs after any the format puts first: the CRS as OGC WKT (LAS 1.4 requires
/// it for formats 6-10), the two extra-bytes fields, and the ENU origin (so `mesh` can bring
/// UTM back to the frame of `map_path.csv`).
pub(super) fn map_vlr_data(origin: &EnuFrame, zone: UtmZone) -> [Vec<u8>; 3] {
    let mut wkt = zone.wkt().into_bytes();
    wkt.push(0);
    let mut extra = Vec::new();
    for (name, desc) in [("GRVI", "(G-R)/(G+R) of the mean colour"), ("height_above_ground", "metres above the ground estimate")] {
        let mut d = [0u8; 192];
        d[2] = 9; // float
        d[4..4 + name.len()].copy_from_slice(name.as_bytes());
        d[160..160 + desc.len()].copy_from_slice(desc.as_bytes());
        extra.extend_from_slice(&d);
    }
    [wkt, extra, enu_origin_text(origin).into_bytes()]
}

pub(super) fn map_vlrs(data: &[Vec<u8>; 3]) -> [Vlr<'_>; 3] {
    [("LASF_Projection", 2112, "OGC WKT coordinate system", &data[0]), ("LASF_Spec", 4, "Extra bytes", &data[1]), (ORIGIN_VLR_USER, ORIGIN_VLR_RECORD, "ENU origin of the map", &data[2])]
}

/// The VLR naming the ENU origin (the PLY's origin comment, as ASCII).
const ORIGIN_VLR_USER: &str = "sensorbox";
const ORIGIN_VLR_RECORD: u16 = 1;

fn enu_origin_text(o: &EnuFrame) -> String {
    format!("enu_origin lat_deg {:.9} lon_deg {:.9} height_m {:.4}", o.lat_deg, o.lon_deg, o.height_m)
}

/// A LAS 1.4 header (375 bytes, `points` points, bounds at the offset until the writer puts
/// the real ones in, no EVLR yet) followed by `vlrs`. `format` is the point data format byte
/// as written (bit 7 set for LAZ).
pub(super) fn las_header(format: u8, record_len: u16, points: u64, offset: [f64; 3], vlrs: &[Vlr]) -> Vec<u8> {
    let vlr_bytes: usize = vlrs.iter().map(|v| 54 + v.3.len()).sum();
    let header_size = 375u16;
    let mut h = Vec::with_capacity(375 + vlr_bytes);
    h.extend_from_slice(b"LASF");
    h.extend_from_slice(&0u16.to_le_bytes()); // file source id
    h.extend_from_slice(&16u16.to_le_bytes()); // global encoding: WKT
    h.extend_from_slice(&[0u8; 16]); // project GUID
    h.extend_from_slice(&[1, 4]);
    h.extend_from_slice(&fixed::<32>("sensorbox"));
    h.extend_from_slice(&fixed::<32>(&format!("sensorbox map {}", env!("CARGO_PKG_VERSION"))));
    let (doy, year) = today();
    h.extend_from_slice(&doy.to_le_bytes());
    h.extend_from_slice(&year.to_le_bytes());
    h.extend_from_slice(&header_size.to_le_bytes());
    h.extend_from_slice(&((header_size as usize + vlr_bytes) as u32).to_le_bytes());
    h.extend_from_slice(&(vlrs.len() as u32).to_le_bytes());
    h.push(format);
    h.extend_from_slice(&record_len.to_le_bytes());
    h.extend_from_slice(&0u32.to_le_bytes()); // legacy count: 0 for formats 6-10
    h.extend_from_slice(&[0u8; 20]);
    for _ in 0..3 {
        h.extend_from_slice(&LAS_SCALE.to_le_bytes());
    }
    for o in offset {
        h.extend_from_slice(&o.to_le_bytes());
    }
    debug_assert_eq!(h.len() as u64, LAS_BOUNDS_AT);
    // Bounds: the offset until the writer puts the real ones in (an empty file keeps them).
    for o in offset {
        h.extend_from_slice(&o.to_le_bytes());
        h.extend_from_slice(&o.to_le_bytes());
    }
    h.extend_from_slice(&0u64.to_le_bytes()); // waveform
    debug_assert_eq!(h.len() as u64, LAS_EVLR_AT);
    h.extend_from_slice(&0u64.to_le_bytes()); // first EVLR
    h.extend_from_slice(&0u32.to_le_bytes()); // EVLR count
    h.extend_from_slice(&points.to_le_bytes());
    let mut by_return = [0u64; 15];
    by_return[0] = points;
    for c in by_return {
        h.extend_from_slice(&c.to_le_bytes());
    }
    debug_assert_eq!(h.len(), header_size as usize);
    for (user, id, desc, data) in vlrs {
        h.extend_from_slice(&0u16.to_le_bytes());
        h.extend_from_slice(&fixed::<16>(user));
        h.extend_from_slice(&id.to_le_bytes());
        h.extend_from_slice(&(data.len() as u16).to_le_bytes());
        h.extend_from_slice(&fixed::<32>(desc));
        h.extend_from_slice(data);
    }
    h
}

/// The 44-byte point record of format 7 plus the two extra-bytes floats: `q` the scaled
/// coordinates.
pub(super) fn las_record(q: [i32; 3], p: &MapPoint) -> [u8; LAS_RECORD_LEN] {
    let mut rec = [0u8; LAS_RECORD_LEN];
    for k in 0..3 {
        rec[4 * k..4 * k + 4].copy_from_slice(&q[k].to_le_bytes());
    }
    // intensity 0; return 1 of 1; no flags; class 0 (never classified); user 0; angle 0;
    // point source 0; GPS time 0.
    rec[14] = 0x11;
    for k in 0..3 {
        rec[30 + 2 * k..32 + 2 * k].copy_from_slice(&(p.rgb[k] as u16 * 257).to_le_bytes());
    }
    rec[36..40].copy_from_slice(&p.grvi.to_le_bytes());
    rec[40..44].copy_from_slice(&p.height.to_le_bytes());
    rec
}

pub(super) const LAS_RECORD_LEN: usize = 44;

/// The scaled coordinates of UTM point `g`; `lo`/`hi` grow to the coordinates as stored
/// (readers compare the header's bounds with those, not with the unrounded ones).
pub(super) fn scaled(g: [f64; 3], offset: [f64; 3], lo: &mut [f64; 3], hi: &mut [f64; 3]) -> [i32; 3] {
    let mut q = [0i32; 3];
    for k in 0..3 {
        q[k] = ((g[k] - offset[k]) / LAS_SCALE).round() as i32;
        let v = q[k] as f64 * LAS_SCALE + offset[k];
        lo[k] = lo[k].min(v);
        hi[k] = hi[k].max(v);
    }
    q
}

/// Writes the real bounds (max, min per axis) into a LAS header at the start of `f`.
pub(super) fn write_las_bounds(f: &mut std::fs::File, lo: [f64; 3], hi: [f64; 3]) -> std::io::Result<()> {
    use std::io::{Seek, SeekFrom};
    let mut b = Vec::with_capacity(48);
    for k in 0..3 {
        b.extend_from_slice(&hi[k].to_le_bytes());
        b.extend_from_slice(&lo[k].to_le_bytes());
    }
    f.seek(SeekFrom::Start(LAS_BOUNDS_AT))?;
    f.write_all(&b)?;
    f.seek(SeekFrom::End(0))?;
    Ok(())
}

/// ENU positions of a chunk projected to UTM over all cores.
pub(super) fn project_chunk(points: &[MapPoint], origin: &EnuFrame, zone: UtmZone) -> Vec<[f64; 3]> {
    use rayon::prelude::*;
    points
        .par_chunks(1 << 16)
        .flat_map_iter(|chunk| {
            let mut conv = super::utm::EnuToUtm::new(origin, zone);
            chunk.iter().map(move |p| conv.convert(p.position.map(|v| v as f64))).collect::<Vec<_>>()
        })
        .collect()
}

impl LasWriter {
    pub fn create(path: &Path, points: u64, origin: &EnuFrame) -> Result<LasWriter, MapIoError> {
        let (zone, offset) = las_frame(origin);
        let data = map_vlr_data(origin, zone);
        let h = las_header(7, LAS_RECORD_LEN as u16, points, offset, &map_vlrs(&data));
        let mut w = create(path)?;
        w.write_all(&h).map_err(io(path))?;
        Ok(LasWriter { w, path: path.into(), origin: *origin, zone, offset, lo: [f64::INFINITY; 3], hi: [f64::NEG_INFINITY; 3], expected: points, written: 0 })
    }

    /// Projects a chunk to UTM (over all cores) and writes it.
    pub fn push_chunk(&mut self, points: &[MapPoint]) -> Result<(), MapIoError> {
        let geo = project_chunk(points, &self.origin, self.zone);
        let e = io(&self.path);
        for (p, g) in points.iter().zip(&geo) {
            let q = scaled(*g, self.offset, &mut self.lo, &mut self.hi);
            self.w.write_all(&las_record(q, p)).map_err(&e)?;
        }
        self.written += points.len() as u64;
        Ok(())
    }

    /// Writes the bounds into the header, flushes and syncs; the UTM zone used.
    pub fn finish(mut self) -> Result<UtmZone, MapIoError> {
        let e = io(&self.path);
        self.w.flush().map_err(&e)?;
        if self.written > 0 {
            write_las_bounds(self.w.get_mut(), self.lo, self.hi).map_err(&e)?;
        }
        let zone = self.zone;
        finish_points(self.w, &self.path, self.expected, self.written)?;
        Ok(zone)
    }
}

fn fixed<const N: usize>(s: &str) -> [u8; N] {
    let mut b = [0u8; N];
    let n = s.len().min(N);
    b[..n].copy_from_slice(&s.as_bytes()[..n]);
    b
}

/// Day of year and year (UTC) of now.
fn today() -> (u16, u16) {
    let now_ns = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0);
    let (year, doy) = crate::timefmt::year_and_day_of_year(now_ns);
    (doy as u16, year as u16)
}

/// PCD v0.7, binary, one point at a time: x y z (float, ENU) and rgb packed into a float as
/// PCL's PointXYZRGB.
pub struct PcdWriter {
    w: BufWriter<std::fs::File>,
    path: PathBuf,
    expected: u64,
    written: u64,
}

impl PcdWriter {
    pub fn create(path: &Path, points: u64) -> Result<PcdWriter, MapIoError> {
        let mut w = create(path)?;
        let n = points;
        write!(w, "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n").map_err(io(path))?;
        Ok(PcdWriter { w, path: path.into(), expected: points, written: 0 })
    }

    pub fn push(&mut self, p: &MapPoint) -> Result<(), MapIoError> {
        let mut rec = [0u8; 16];
        for k in 0..3 {
            rec[4 * k..4 * k + 4].copy_from_slice(&p.position[k].to_le_bytes());
        }
        let c = p.rgb;
        let packed = ((c[0] as u32) << 16) | ((c[1] as u32) << 8) | c[2] as u32;
        rec[12..16].copy_from_slice(&packed.to_le_bytes());
        self.written += 1;
        self.w.write_all(&rec).map_err(io(&self.path))
    }

    pub fn finish(self) -> Result<(), MapIoError> {
        finish_points(self.w, &self.path, self.expected, self.written)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<MapPoint> {
        let p = |position, rgb, height| MapPoint { position, rgb, grvi: super::super::cloud::grvi(rgb), height };
        vec![p([1.0, 2.0, 3.0], [10, 200, 30], 0.5), p([-1.5, 0.25, 0.0], [255, 0, 0], 0.0)]
    }

    fn write_ply(path: &Path, points: &[MapPoint], origin: &EnuFrame) -> Result<(), MapIoError> {
        let mut w = PlyWriter::create(path, points.len() as u64, origin)?;
        for p in points {
            w.push(p)?;
        }
        w.finish()
    }

    fn write_las(path: &Path, points: &[MapPoint], origin: &EnuFrame) -> Result<UtmZone, MapIoError> {
        let mut w = LasWriter::create(path, points.len() as u64, origin)?;
        w.push_chunk(points)?;
        w.finish()
    }

    #[test]
    fn ply_round_trips_through_the_reader() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.ply");
        let o = EnuFrame::new(40.4545, 17.9085, 80.0);
        write_ply(&p, &cloud(), &o).unwrap();
        let back = read_ply(&p).unwrap();
        assert_eq!(back.positions, cloud().iter().map(|p| p.position).collect::<Vec<_>>());
        assert_eq!(back.rgb.unwrap(), cloud().iter().map(|p| p.rgb).collect::<Vec<_>>());
        let bo = back.origin.unwrap();
        assert!((bo.lat_deg - o.lat_deg).abs() < 1e-9 && (bo.height_m - 80.0).abs() < 1e-9);
    }

    #[test]
    fn ply_reader_survives_every_truncation_and_corrupted_headers() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.ply");
        write_ply(&p, &cloud(), &EnuFrame::new(1.0, 2.0, 3.0)).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        for n in 0..bytes.len() {
            let r = parse_ply(&bytes[..n]);
            assert!(r.is_err(), "truncated at {n} of {} parsed", bytes.len());
        }
        let mut seed = 5u64;
        for _ in 0..2000 {
            let mut b = bytes.clone();
            for _ in 0..3 {
                seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let i = (seed >> 33) as usize % b.len();
                b[i] = (seed >> 20) as u8;
            }
            let _ = parse_ply(&b);
        }
    }

    #[test]
    fn las_header_fields_are_where_the_spec_puts_them() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.las");
        let o = EnuFrame::new(40.4545, 17.9085, 80.0);
        let zone = write_las(&p, &cloud(), &o).unwrap();
        assert_eq!(zone.epsg(), 32633);
        let b = std::fs::read(&p).unwrap();
        assert_eq!(&b[..4], b"LASF");
        assert_eq!((b[24], b[25]), (1, 4));
        assert_eq!(u16::from_le_bytes([b[94], b[95]]), 375);
        let data_at = u32::from_le_bytes(b[96..100].try_into().unwrap()) as usize;
        assert_eq!(b[104], 7);
        assert_eq!(u16::from_le_bytes([b[105], b[106]]), 44);
        assert_eq!(u64::from_le_bytes(b[247..255].try_into().unwrap()), 2);
        assert_eq!(b.len(), data_at + 2 * 44);
        // Bounds (max, min per axis) cover the points: UTM easting/northing and the height.
        let f = |i: usize| f64::from_le_bytes(b[179 + 8 * i..187 + 8 * i].try_into().unwrap());
        let (max_x, min_x, max_z, min_z) = (f(0), f(1), f(4), f(5));
        assert!(max_x - min_x > 2.0 && max_x - min_x < 3.0, "{min_x}..{max_x}");
        assert!((max_z - 83.0).abs() < 0.01 && (min_z - 80.0).abs() < 0.01, "{min_z}..{max_z}");
        let (doy, year) = today();
        assert!((1..=366).contains(&doy) && year >= 2024);
    }
}
