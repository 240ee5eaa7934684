//! Files the fusion writes: the fused trajectories as a ROS 2 MCAP file in the session
//! (`eif.mcap`: `/eif/odom` the causal filter and `/smoothed/odom` the smoother, each
//! nav_msgs/Odometry of `sb` in `w` with covariance, `/eif/origin` the geodetic origin of `w` as
//! a NavSatFix, and the session's `/tf_static`), and for people and tools: TUM (evo), CSV, KML
//! (Google Earth) and GeoJSON per source.

// Index loops are the clearest way to write small dense linear algebra.
#![allow(clippy::needless_range_loop)]

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::geodesy::EnuFrame;
use crate::reader::session::{FUSED_TRAJECTORY_FILE, FUSED_TRAJECTORY_TOPIC, SMOOTHED_TRAJECTORY_TOPIC};
use crate::reader::trajectory::Trajectory;
use crate::sample::*;
use crate::session::ros2::encode::StaticTransform;
use crate::session::ros2::Qos;
use crate::session::writer::{DeviceWriter, StreamDef, WriterOptions};

use super::input::FusionError;

/// Topic of the geodetic origin of `w` in `eif.mcap`.
pub const ORIGIN_TOPIC: &str = crate::reader::session::FUSED_ORIGIN_TOPIC;
pub const FUSED_TOPIC: &str = FUSED_TRAJECTORY_TOPIC;
pub const SMOOTHED_TOPIC: &str = SMOOTHED_TRAJECTORY_TOPIC;

/// One trajectory of `eif.mcap`: its topic, poses, and per pose the angular rate in `sb` and the
/// velocity covariance in `w` (row-major 3x3).
pub struct Track<'a> {
    pub topic: &'static str,
    pub traj: &'a Trajectory,
    pub twist: &'a [(crate::geom::Vec3, [f64; 9])],
}

fn io(path: &Path, what: &str) -> impl FnOnce(std::io::Error) -> FusionError {
    let path = path.to_path_buf();
    let what = what.to_string();
    move |source| FusionError::Io { path, what, source }
}

/// Writes `eif.mcap` into `session` (through a temporary folder, renamed when finished, so a
/// reader never sees half a file).
pub fn write_mcap(session: &Path, tracks: &[Track<'_>], origin: Option<&EnuFrame>, frames: &[StaticTransform]) -> Result<PathBuf, FusionError> {
    let device = FUSED_TRAJECTORY_FILE.trim_end_matches(".mcap");
    let tmp = session.join(format!(".{device}.tmp"));
    let target = session.join(FUSED_TRAJECTORY_FILE);
    let werr = |source: crate::session::writer::WriterError| FusionError::Write { path: target.clone(), source };
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp, "removing a stale temporary folder"))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp, "creating a temporary folder"))?;
    let mut streams: Vec<StreamDef> = tracks.iter().map(|t| StreamDef::new(t.topic, "nav_msgs/msg/Odometry", Qos::Reliable)).collect();
    streams.push(StreamDef::new(ORIGIN_TOPIC, "sensor_msgs/msg/NavSatFix", Qos::Latched));
    let mut w = DeviceWriter::create(&tmp, device, WriterOptions::default(), streams, frames.to_vec()).map_err(werr)?;
    let w_frame: Arc<str> = Arc::from("w");
    let sb: Arc<str> = Arc::from("sb");
    let first_t = tracks.iter().filter_map(|t| t.traj.samples.first()).map(|s| s.t_ns).min().unwrap_or(0);
    let sample = |topic: &str, seq: u64, t: i64, payload: Payload| Sample {
        stream: StreamId::new(topic),
        seq,
        device_time: DeviceTime { domain: TimeDomain::Host, ns: t },
        host_time: HostTime { mono_ns: t.max(0) as u64, real_ns: t.max(0) as u64 },
        stamp_ns: t,
        frame_id: w_frame.clone(),
        payload,
    };
    if let Some(o) = origin {
        let fix = GnssFix {
            lat_deg: o.lat_deg,
            lon_deg: o.lon_deg,
            height_m: o.height_m,
            h_msl_m: o.height_m,
            fix_type: FixType::Fix3D,
            carrier: CarrierSolution::None,
            num_sv: 0,
            h_acc_m: 0.0,
            v_acc_m: 0.0,
            position_cov_enu: [0.0; 9],
            vel_enu: crate::geom::Vec3::ZERO,
            s_acc_mps: 0.0,
        };
        w.write(&sample(ORIGIN_TOPIC, 0, first_t, Payload::Fix(fix))).map_err(werr)?;
    }
    // Both tracks interleaved by time, as a recorder would have written them.
    let mut order: Vec<(i64, usize, usize)> = tracks.iter().enumerate().flat_map(|(ti, t)| t.traj.samples.iter().enumerate().map(move |(k, s)| (s.t_ns, ti, k))).collect();
    order.sort_unstable();
    for (_, ti, k) in order {
        let Track { topic, traj, twist } = &tracks[ti];
        let (s, (omega, vc)) = (&traj.samples[k], &twist[k]);
        // Twist in the child frame (nav_msgs/Odometry): velocity covariance rotated into `sb`.
        let r = s.pose.rotation.to_matrix();
        let mut twist_cov = [0.0; 36];
        for i in 0..3 {
            for j in 0..3 {
                let mut acc = 0.0;
                for a in 0..3 {
                    for b in 0..3 {
                        acc += r[a][i] * vc[a * 3 + b] * r[b][j];
                    }
                }
                twist_cov[i * 6 + j] = acc;
            }
            twist_cov[(i + 3) * 7] = -1.0;
        }
        let odo = Odometry {
            child_frame_id: sb.clone(),
            position: s.pose.translation,
            orientation: s.pose.rotation,
            pose_cov: s.pose_cov,
            linear_velocity: s.velocity,
            angular_velocity: *omega,
            twist_cov,
        };
        w.write(&sample(topic, k as u64, s.t_ns, Payload::Odometry(odo))).map_err(werr)?;
    }
    w.finish().map_err(werr)?;
    std::fs::rename(tmp.join(FUSED_TRAJECTORY_FILE), &target).map_err(io(&target, "moving the finished file into the session"))?;
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(target)
}

/// TUM trajectory format (`t x y z qx qy qz qw`, seconds), as evo reads it.
pub fn tum(traj: &Trajectory) -> String {
    traj.samples.iter().map(|x| crate::formats::tum::tum_line(x.t_ns, &x.pose)).collect()
}

/// CSV with geodetic coordinates and 1-sigma position uncertainty.
pub fn csv(traj: &Trajectory, origin: Option<&EnuFrame>) -> String {
    let mut s = String::new();
    if let Some(o) = origin {
        let _ = writeln!(s, "# w: ENU, origin lat {:.9} lon {:.9} height {:.4} (WGS84 ellipsoid)", o.lat_deg, o.lon_deg, o.height_m);
    }
    s.push_str("t_ns,east_m,north_m,up_m,qw,qx,qy,qz,vx_sb,vy_sb,vz_sb,sigma_e_m,sigma_n_m,sigma_u_m,lat_deg,lon_deg,height_m\n");
    for x in &traj.samples {
        let (p, q, v) = (x.pose.translation, x.pose.rotation, x.velocity);
        let c = &x.pose_cov;
        let sd = |i: usize| if c[0] < 0.0 { f64::NAN } else { c[i * 7].max(0.0).sqrt() };
        let (la, lo, h) = origin.map(|o| o.to_geodetic(p)).unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        let _ = writeln!(
            s,
            "{},{:.4},{:.4},{:.4},{:.7},{:.7},{:.7},{:.7},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.9},{:.9},{:.4}",
            x.t_ns, p.x, p.y, p.z, q.w, q.x, q.y, q.z, v.x, v.y, v.z, sd(0), sd(1), sd(2), la, lo, h
        );
    }
    s
}

/// Decimated geodetic points (lon, lat, height) every `every_ns`.
fn geodetic_points(traj: &Trajectory, origin: &EnuFrame, every_ns: i64) -> Vec<(f64, f64, f64)> {
    let mut out = Vec::new();
    let mut last = i64::MIN / 4;
    for (i, s) in traj.samples.iter().enumerate() {
        if s.t_ns - last >= every_ns || i + 1 == traj.samples.len() {
            last = s.t_ns;
            let (la, lo, h) = origin.to_geodetic(s.pose.translation);
            out.push((lo, la, h));
        }
    }
    out
}

/// KML of one track (a LineString clamped to the ground, as shown over Google Earth; heights
/// are ellipsoidal, which Google Earth's "absolute" mode would read as above sea level).
pub fn kml(name: &str, colour_abgr: &str, traj: &Trajectory, origin: &EnuFrame) -> String {
    let mut s = String::new();
    let _ = write!(
        s,
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<kml xmlns=\"http://www.opengis.net/kml/2.2\">\n<Document>\n<name>{name}</name>\n<Style id=\"line\"><LineStyle><color>{colour_abgr}</color><width>3</width></LineStyle></Style>\n<Placemark>\n<name>{name}</name>\n<styleUrl>#line</styleUrl>\n<LineString>\n<tessellate>1</tessellate>\n<altitudeMode>clampToGround</altitudeMode>\n<coordinates>\n"
    );
    for (lo, la, h) in geodetic_points(traj, origin, 200_000_000) {
        let _ = writeln!(s, "{lo:.9},{la:.9},{h:.3}");
    }
    s.push_str("</coordinates>\n</LineString>\n</Placemark>\n</Document>\n</kml>\n");
    s
}

/// GeoJSON Feature (RFC 7946: WGS84 lon, lat, height) of one track.
pub fn geojson(name: &str, traj: &Trajectory, origin: &EnuFrame) -> String {
    let coords: Vec<[f64; 3]> = geodetic_points(traj, origin, 200_000_000).into_iter().map(|(lo, la, h)| [lo, la, (h * 1000.0).round() / 1000.0]).collect();
    let v = serde_json::json!({
        "type": "FeatureCollection",
        "features": [{
            "type": "Feature",
            "properties": {"name": name, "height": "WGS84 ellipsoidal, m"},
            "geometry": {"type": "LineString", "coordinates": coords},
        }],
    });
    serde_json::to_string(&v).unwrap_or_default()
}

pub fn write_file(path: &Path, data: &[u8]) -> Result<(), FusionError> {
    std::fs::write(path, data).map_err(io(path, "writing"))
}
