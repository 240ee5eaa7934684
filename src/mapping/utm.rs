//! WGS84 -> UTM (transverse Mercator, Krüger's series to n^3: sub-millimetre within a zone),
//! and the zone's CRS as OGC WKT for the LAS header.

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
}
