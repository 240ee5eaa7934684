//! WGS84 geodetic <-> ECEF <-> local ENU conversions.

use crate::geom::Vec3;

const A: f64 = 6_378_137.0;
const F: f64 = 1.0 / 298.257_223_563;
const E2: f64 = F * (2.0 - F);

/// Geodetic (degrees, ellipsoidal height m) to ECEF (m).
pub fn geodetic_to_ecef(lat_deg: f64, lon_deg: f64, h: f64) -> Vec3 {
    let (lat, lon) = (lat_deg.to_radians(), lon_deg.to_radians());
    let n = A / (1.0 - E2 * lat.sin().powi(2)).sqrt();
    Vec3::new((n + h) * lat.cos() * lon.cos(), (n + h) * lat.cos() * lon.sin(), (n * (1.0 - E2) + h) * lat.sin())
}

/// ECEF to geodetic (Bowring's iteration, sub-millimetre after a few steps).
pub fn ecef_to_geodetic(p: Vec3) -> (f64, f64, f64) {
    let lon = p.y.atan2(p.x);
    let r = (p.x * p.x + p.y * p.y).sqrt();
    let mut lat = p.z.atan2(r * (1.0 - E2));
    let mut h = 0.0;
    for _ in 0..6 {
        let n = A / (1.0 - E2 * lat.sin().powi(2)).sqrt();
        h = r / lat.cos() - n;
        lat = p.z.atan2(r * (1.0 - E2 * n / (n + h)));
    }
    (lat.to_degrees(), lon.to_degrees(), h)
}

/// A local East-North-Up frame anchored at a geodetic origin.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnuFrame {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub height_m: f64,
}

impl EnuFrame {
    pub fn new(lat_deg: f64, lon_deg: f64, height_m: f64) -> Self {
        EnuFrame { lat_deg, lon_deg, height_m }
    }

    fn basis(&self) -> (Vec3, Vec3, Vec3) {
        let (lat, lon) = (self.lat_deg.to_radians(), self.lon_deg.to_radians());
        let e = Vec3::new(-lon.sin(), lon.cos(), 0.0);
        let n = Vec3::new(-lat.sin() * lon.cos(), -lat.sin() * lon.sin(), lat.cos());
        let u = Vec3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin());
        (e, n, u)
    }

    pub fn to_enu(&self, lat_deg: f64, lon_deg: f64, h: f64) -> Vec3 {
        let d = geodetic_to_ecef(lat_deg, lon_deg, h) - geodetic_to_ecef(self.lat_deg, self.lon_deg, self.height_m);
        let (e, n, u) = self.basis();
        Vec3::new(d.dot(e), d.dot(n), d.dot(u))
    }

    pub fn to_geodetic(&self, enu: Vec3) -> (f64, f64, f64) {
        let (e, n, u) = self.basis();
        let o = geodetic_to_ecef(self.lat_deg, self.lon_deg, self.height_m);
        ecef_to_geodetic(o + e.scale(enu.x) + n.scale(enu.y) + u.scale(enu.z))
    }
}

/// Normal gravity on the WGS84 ellipsoid (Somigliana), m/s^2.
pub fn normal_gravity(lat_deg: f64) -> f64 {
    let s2 = lat_deg.to_radians().sin().powi(2);
    9.780_325_335_9 * (1.0 + 0.001_931_852_652_41 * s2) / (1.0 - E2 * s2).sqrt()
}

/// Earth's rotation rate, rad/s.
pub const EARTH_RATE: f64 = 7.292_115e-5;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enu_round_trip_and_scale() {
        let f = EnuFrame::new(40.4545, 17.9085, 80.0);
        let p = Vec3::new(120.0, 3.75, 1.2);
        let (la, lo, h) = f.to_geodetic(p);
        let q = f.to_enu(la, lo, h);
        assert!((p - q).norm() < 1e-6);
        // One degree of latitude is about 111 km there.
        let n = f.to_enu(41.4545, 17.9085, 80.0);
        assert!((n.y - 111_050.0).abs() < 200.0, "{n:?}");
        assert!((normal_gravity(40.4545) - 9.8017).abs() < 1e-3);
    }
}
