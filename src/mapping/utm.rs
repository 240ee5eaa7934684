//! WGS84 -> UTM (transverse Mercator, Krüger's series to n^3: sub-millimetre within a zone),
//! and the zone's CRS as OGC WKT for the LAS header.

use crate::geom::floor_fast;

const A: f64 = 6_378_137.0;
const F: f64 = 1.0 / 298.257_223_563;
const K0: f64 = 0.9996;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UtmZone {
    pub zone: u8,
    pub north: bool,
}

impl UtmZone {
    /// The standard zone of a longitude/latitude (without the Norway/Svalbard exceptions).
    pub fn of(lat_deg: f64, lon_deg: f64) -> UtmZone {
        let zone = (((lon_deg + 180.0) / 6.0).floor() as i64).rem_euclid(60) as u8 + 1;
        UtmZone { zone, north: lat_deg >= 0.0 }
    }

    pub fn central_meridian(&self) -> f64 {
        self.zone as f64 * 6.0 - 183.0
    }

    pub fn epsg(&self) -> u32 {
        if self.north {
            32600 + self.zone as u32
        } else {
            32700 + self.zone as u32
        }
    }

    /// Easting, northing (metres) of a geodetic point.
    pub fn project(&self, lat_deg: f64, lon_deg: f64) -> (f64, f64) {
        let n = F / (2.0 - F);
        let a_r = A / (1.0 + n) * (1.0 + n * n / 4.0 + n.powi(4) / 64.0);
        let alpha = [n / 2.0 - 2.0 * n * n / 3.0 + 5.0 * n.powi(3) / 16.0, 13.0 * n * n / 48.0 - 3.0 * n.powi(3) / 5.0, 61.0 * n.powi(3) / 240.0];
        let phi = lat_deg.to_radians();
        let dl = (lon_deg - self.central_meridian()).to_radians();
        let c = 2.0 * n.sqrt() / (1.0 + n);
        let t = (phi.sin().atanh() - c * (c * phi.sin()).atanh()).sinh();
        let xi = t.atan2(dl.cos());
        let eta = (dl.sin() / (1.0 + t * t).sqrt()).atanh();
        let (mut e, mut nn) = (eta, xi);
        for (j, a) in alpha.iter().enumerate() {
            let k = 2.0 * (j as f64 + 1.0);
            e += a * (k * xi).cos() * (k * eta).sinh();
            nn += a * (k * xi).sin() * (k * eta).cosh();
        }
        (500_000.0 + K0 * a_r * e, if self.north { 0.0 } else { 10_000_000.0 } + K0 * a_r * nn)
    }

    /// OGC WKT 1 of `WGS 84 / UTM zone NN{N,S}` (as EPSG publishes it).
    pub fn wkt(&self) -> String {
        format!(
            "PROJCS[\"WGS 84 / UTM zone {z}{h}\",GEOGCS[\"WGS 84\",DATUM[\"WGS_1984\",SPHEROID[\"WGS 84\",6378137,298.257223563,AUTHORITY[\"EPSG\",\"7030\"]],AUTHORITY[\"EPSG\",\"6326\"]],PRIMEM[\"Greenwich\",0,AUTHORITY[\"EPSG\",\"8901\"]],UNIT[\"degree\",0.0174532925199433,AUTHORITY[\"EPSG\",\"9122\"]],AUTHORITY[\"EPSG\",\"4326\"]],PROJECTION[\"Transverse_Mercator\"],PARAMETER[\"latitude_of_origin\",0],PARAMETER[\"central_meridian\",{cm}],PARAMETER[\"scale_factor\",0.9996],PARAMETER[\"false_easting\",500000],PARAMETER[\"false_northing\",{fn_}],UNIT[\"metre\",1,AUTHORITY[\"EPSG\",\"9001\"]],AXIS[\"Easting\",EAST],AXIS[\"Northing\",NORTH],AUTHORITY[\"EPSG\",\"{epsg}\"]]",
            z = self.zone,
            h = if self.north { "N" } else { "S" },
            cm = self.central_meridian(),
            fn_ = if self.north { 0 } else { 10_000_000 },
            epsg = self.epsg()
        )
    }
}

/// ENU about `origin` to (UTM easting, northing, ellipsoidal height), trilinear between exact
/// conversions at the corners of `CELL_M` cells. The map is smooth to 1/R (R the Earth's
/// radius), so the interpolation is off by at most about CELL_M^2 / 8 / R = 0.3 um, far below
/// LAS's 1 mm scale, while an exact conversion per point (ENU -> ECEF -> geodetic -> Krueger
/// series) was most of the output stage's time. Points arriving in voxel order reuse a cell.
pub struct EnuToUtm {
    origin: crate::geodesy::EnuFrame,
    zone: UtmZone,
    cells: std::collections::HashMap<(i64, i64, i64), [[f64; 3]; 8]>,
    /// The last cell used (points in voxel order stay in one for long runs).
    last: Option<((i64, i64, i64), [[f64; 3]; 8])>,
}

impl EnuToUtm {
    pub const CELL_M: f64 = 4.0;
    /// Cells remembered before the cache starts again (bounds its memory to ~20 MB).
    const MAX_CELLS: usize = 100_000;

    pub fn new(origin: &crate::geodesy::EnuFrame, zone: UtmZone) -> EnuToUtm {
        EnuToUtm { origin: *origin, zone, cells: std::collections::HashMap::new(), last: None }
    }

    /// The exact conversion.
    pub fn exact(&self, p: [f64; 3]) -> [f64; 3] {
        let (lat, lon, h) = self.origin.to_geodetic(crate::geom::Vec3::new(p[0], p[1], p[2]));
        let (e, n) = self.zone.project(lat, lon);
        [e, n, h]
    }

    pub fn convert(&mut self, p: [f64; 3]) -> [f64; 3] {
        let c = p.map(|v| floor_fast(v / Self::CELL_M));
        let key = (c[0] as i64, c[1] as i64, c[2] as i64);
        if self.last.is_none_or(|(k, _)| k != key) {
            let corners = match self.cells.get(&key) {
                Some(corners) => *corners,
                None => {
                    if self.cells.len() >= Self::MAX_CELLS {
                        self.cells.clear();
                    }
                    let mut corners = [[0.0; 3]; 8];
                    for (k, corner) in corners.iter_mut().enumerate() {
                        let q = [0, 1, 2].map(|a| (c[a] + ((k >> a) & 1) as f64) * Self::CELL_M);
                        *corner = self.exact(q);
                    }
                    self.cells.insert(key, corners);
                    corners
                }
            };
            self.last = Some((key, corners));
        }
        let corners = &self.last.as_ref().expect("set above").1;
        let t = [0, 1, 2].map(|a| p[a] / Self::CELL_M - c[a]);
        let mut out = [0.0; 3];
        for (k, corner) in corners.iter().enumerate() {
            let w: f64 = (0..3).map(|a| if (k >> a) & 1 == 1 { t[a] } else { 1.0 - t[a] }).product();
            for a in 0..3 {
                out[a] += w * corner[a];
            }
        }
        out
    }
}

/// UTM (easting, northing, ellipsoidal height) in the zone of `origin` back to ENU about it:
/// `mesh` reading a LAS/COPC map. Solved by fixed-point steps with the inverse Jacobian at
/// the origin through [`EnuToUtm::convert`] (the map is within 1/R of affine, so each step
/// gains about five digits); stops below 1 nm.
pub fn utm_to_enu(points: &[[f64; 3]], origin: &crate::geodesy::EnuFrame) -> Vec<[f64; 3]> {
    use rayon::prelude::*;
    let zone = UtmZone::of(origin.lat_deg, origin.lon_deg);
    let conv = EnuToUtm::new(origin, zone);
    let o = conv.exact([0.0; 3]);
    let mut j = [[0.0; 3]; 3];
    for a in 0..3 {
        let (mut p, mut m) = ([0.0; 3], [0.0; 3]);
        p[a] = 1.0;
        m[a] = -1.0;
        let (fp, fm) = (conv.exact(p), conv.exact(m));
        for r in 0..3 {
            j[r][a] = (fp[r] - fm[r]) / 2.0;
        }
    }
    let inv = invert3(&j);
    let mul = |d: [f64; 3]| [0, 1, 2].map(|r| inv[r][0] * d[0] + inv[r][1] * d[1] + inv[r][2] * d[2]);
    points
        .par_chunks(1 << 16)
        .flat_map_iter(|chunk| {
            let mut conv = EnuToUtm::new(origin, zone);
            chunk.iter().map(move |t| {
                let mut p = mul([0, 1, 2].map(|k| t[k] - o[k]));
                for _ in 0..6 {
                    let f = conv.convert(p);
                    let d = mul([0, 1, 2].map(|k| t[k] - f[k]));
                    for k in 0..3 {
                        p[k] += d[k];
                    }
                    if d.iter().all(|v| v.abs() < 1e-9) {
                        break;
                    }
                }
                p
            }).collect::<Vec<_>>()
        })
        .collect()
}

fn invert3(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let c = |r: usize, k: usize| m[(r + 1) % 3][(k + 1) % 3] * m[(r + 2) % 3][(k + 2) % 3] - m[(r + 1) % 3][(k + 2) % 3] * m[(r + 2) % 3][(k + 1) % 3];
    let det = m[0][0] * c(0, 0) + m[0][1] * c(0, 1) + m[0][2] * c(0, 2);
    [0, 1, 2].map(|r| [0, 1, 2].map(|k| c(k, r) / det))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zone_and_reference_points() {
        let z = UtmZone::of(40.4545, 17.9085);
        assert_eq!((z.zone, z.north, z.epsg()), (33, true, 32633));
        // On the central meridian easting is the false easting; at the equator northing is 0.
        let (e, n) = z.project(0.0, 15.0);
        assert!((e - 500_000.0).abs() < 1e-6 && n.abs() < 1e-6);
        // Meridian arc length to 45 deg on WGS84 is 4 984 944.378 m; times k0.
        let (_, n) = z.project(45.0, 15.0);
        assert!((n - 4_984_944.378 * 0.9996).abs() < 0.01, "{n}");
        // pyproj 3.7 (EPSG:4326 -> EPSG:32633, always_xy) for the paper's field and a point
        // 1.5 deg off the central meridian.
        for ((lat, lon), (we, wn)) in [((40.4545, 17.9085), (746_631.786_45, 4_482_267.836_72)), ((41.0, 16.5), (626_154.332_33, 4_539_840.582_49))] {
            let (e, n) = z.project(lat, lon);
            assert!((e - we).abs() < 1e-3 && (n - wn).abs() < 1e-3, "{e} {n}");
        }
        assert!(z.wkt().contains("central_meridian\",15]") && z.wkt().ends_with("\"32633\"]]"));
    }

    #[test]
    fn interpolated_conversion_is_the_exact_one_to_a_micrometre() {
        let origin = crate::geodesy::EnuFrame::new(40.4545, 17.9085, 80.0);
        let zone = UtmZone::of(origin.lat_deg, origin.lon_deg);
        let mut conv = EnuToUtm::new(&origin, zone);
        let mut seed = 11u64;
        let mut rnd = |span: f64| {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * span
        };
        let mut worst = 0.0f64;
        for _ in 0..20_000 {
            // Up to 10 km from the origin (the grid reaches 10.5 km at 1 cm), 200 m up or down.
            let p = [rnd(20_000.0), rnd(20_000.0), rnd(400.0)];
            let (a, b) = (conv.convert(p), conv.exact(p));
            for k in 0..3 {
                worst = worst.max((a[k] - b[k]).abs());
            }
        }
        assert!(worst < 1e-5, "worst {worst} m");
    }

    #[test]
    fn utm_goes_back_to_the_same_enu() {
        let origin = crate::geodesy::EnuFrame::new(40.4545, 17.9085, 80.0);
        let zone = UtmZone::of(origin.lat_deg, origin.lon_deg);
        let conv = EnuToUtm::new(&origin, zone);
        let enu: Vec<[f64; 3]> = [[0.0, 0.0, 0.0], [30.0, -12.5, 1.5], [-900.0, 2500.0, -40.0], [7000.0, 7000.0, 100.0]].to_vec();
        let utm: Vec<[f64; 3]> = enu.iter().map(|p| conv.exact(*p)).collect();
        for (a, b) in enu.iter().zip(utm_to_enu(&utm, &origin)) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-5, "{a:?} -> {b:?}");
            }
        }
    }
}
