//! The file encoders of the export: PNG (8-bit RGB and grey, 16-bit grey), a colourised depth
//! preview, binary PLY point clouds, calibration YAML, ROS `camera_info` YAML, TUM and the
//! original SensorBox tab-separated pose files. Everything encodes into memory, so the same
//! input gives the same bytes whichever thread encodes it.

use std::fmt::Write as _;

use crate::geom::{Pose, Vec3};
use crate::session::manifest::Intrinsics;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PngKind {
    Rgb8,
    Gray8,
    /// 16-bit grey; samples given native-endian, written big-endian as PNG requires.
    Gray16,
}

/// Encodes one image as PNG (fast deflate, adaptive filters: deterministic for given bytes).
pub fn encode_png(width: u32, height: u32, kind: PngKind, data: &[u8]) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::with_capacity(data.len() / 2 + 1024);
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        let (color, depth) = match kind {
            PngKind::Rgb8 => (png::ColorType::Rgb, png::BitDepth::Eight),
            PngKind::Gray8 => (png::ColorType::Grayscale, png::BitDepth::Eight),
            PngKind::Gray16 => (png::ColorType::Grayscale, png::BitDepth::Sixteen),
        };
        enc.set_color(color);
        enc.set_depth(depth);
        enc.set_compression(png::Compression::Fast);
        let mut w = enc.write_header()?;
        w.write_image_data(data)?;
        w.finish()?;
    }
    Ok(out)
}

/// 16-bit samples as PNG wants them (big-endian).
pub fn u16_be_bytes(samples: &[u16]) -> Vec<u8> {
    samples.iter().flat_map(|v| v.to_be_bytes()).collect()
}

/// Metres to whole millimetres for a 16-bit PNG: 0 stays "no depth", beyond 65.535 m saturates.
pub fn metres_to_mm(z: f32) -> u16 {
    if z > 0.0 {
        (z as f64 * 1000.0).round().clamp(1.0, 65535.0) as u16
    } else {
        0
    }
}

/// Range of the depth preview colour map, metres (fixed, so previews of a session compare).
pub const PREVIEW_RANGE_M: (f32, f32) = (0.3, 10.0);

/// A colourised depth preview (not metric: for looking at). Near is red, far is blue, no
/// depth is black; a fixed range ([`PREVIEW_RANGE_M`]).
pub fn depth_preview(depth_m: &[f32]) -> Vec<u8> {
    let (lo, hi) = PREVIEW_RANGE_M;
    let mut out = Vec::with_capacity(depth_m.len() * 3);
    for &z in depth_m {
        if z.is_nan() || z <= 0.0 {
            out.extend_from_slice(&[0, 0, 0]);
            continue;
        }
        let u = ((z - lo) / (hi - lo)).clamp(0.0, 1.0);
        // Piecewise-linear jet: red -> yellow -> green -> cyan -> blue.
        let (r, g, b) = match u {
            u if u < 0.25 => (1.0, u * 4.0, 0.0),
            u if u < 0.5 => (1.0 - (u - 0.25) * 4.0, 1.0, 0.0),
            u if u < 0.75 => (0.0, 1.0, (u - 0.5) * 4.0),
            u => (0.0, 1.0 - (u - 0.75) * 4.0, 1.0),
        };
        out.extend_from_slice(&[(r * 255.0f32).round() as u8, (g * 255.0f32).round() as u8, (b * 255.0f32).round() as u8]);
    }
    out
}

/// A binary little-endian PLY with `x y z` (float, metres) and `red green blue` (uchar).
pub fn encode_ply(comments: &[String], points: &[(Vec3, [u8; 3])]) -> Vec<u8> {
    let mut header = String::from("ply\nformat binary_little_endian 1.0\n");
    for c in comments {
        // One comment per line; a newline inside would end the header early.
        writeln!(header, "comment {}", c.replace(['\n', '\r'], " ")).unwrap();
    }
    write!(
        header,
        "element vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    )
    .unwrap();
    let mut out = header.into_bytes();
    out.reserve(points.len() * 15);
    for (p, c) in points {
        for v in [p.x, p.y, p.z] {
            out.extend_from_slice(&(v as f32).to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    out
}

fn yaml_list(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|x| fmt_f64(*x)).collect();
    format!("[{}]", items.join(", "))
}

/// Shortest round-trip form of a float, always with a decimal point or exponent (YAML float).
pub fn fmt_f64(x: f64) -> String {
    let s = format!("{x:?}");
    if s.contains(['.', 'e', 'E']) || !x.is_finite() { s } else { format!("{s}.0") }
}

/// ROS `camera_info` YAML (the `camera_calibration_parsers` layout `camera_info_manager`
/// loads): pinhole K, plumb_bob D, identity R, P from K.
pub fn camera_info_yaml(camera_name: &str, k: &Intrinsics) -> String {
    let mut d = k.coeffs.clone();
    if d.is_empty() {
        d = vec![0.0; 5];
    }
    let kmat = [k.fx, 0.0, k.ppx, 0.0, k.fy, k.ppy, 0.0, 0.0, 1.0];
    let pmat = [k.fx, 0.0, k.ppx, 0.0, 0.0, k.fy, k.ppy, 0.0, 0.0, 0.0, 1.0, 0.0];
    let model = if k.model.is_empty() || k.model == "brown_conrady" { "plumb_bob" } else { k.model.as_str() };
    format!(
        "image_width: {}\nimage_height: {}\ncamera_name: {camera_name}\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: {}\n\
         distortion_model: {model}\ndistortion_coefficients:\n  rows: 1\n  cols: {}\n  data: {}\n\
         rectification_matrix:\n  rows: 3\n  cols: 3\n  data: {}\nprojection_matrix:\n  rows: 3\n  cols: 4\n  data: {}\n",
        k.width,
        k.height,
        yaml_list(&kmat),
        d.len(),
        yaml_list(&d),
        yaml_list(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
        yaml_list(&pmat),
    )
}

/// One stream's calibration for the camera YAML.
pub struct StreamCalibration<'a> {
    pub stream: &'a str,
    pub topic: &'a str,
    pub frame_id: &'a str,
    pub intrinsics: &'a Intrinsics,
    /// Pose of the stream's optical frame in `sb`.
    pub in_sb: Pose,
}

fn pose_yaml(indent: &str, p: &Pose) -> String {
    let (t, q) = (p.translation, p.rotation);
    let r = q.to_matrix();
    format!(
        "{indent}translation: {}\n{indent}rotation_wxyz: {}\n{indent}matrix: {}\n",
        yaml_list(&[t.x, t.y, t.z]),
        yaml_list(&[q.w, q.x, q.y, q.z]),
        yaml_list(&[r[0][0], r[0][1], r[0][2], t.x, r[1][0], r[1][1], r[1][2], t.y, r[2][0], r[2][1], r[2][2], t.z, 0.0, 0.0, 0.0, 1.0]),
    )
}

/// The calibration of one camera: model, serial, depth scale; per stream intrinsics and its
/// optical frame's pose in `sb`; the extrinsics between its streams (`T_to-from`).
pub fn camera_calibration_yaml(device: &str, model: &str, serial: &str, depth_scale: Option<f64>, link_in_sb: &Pose, streams: &[StreamCalibration]) -> String {
    let mut s = format!("# sensorbox export: calibration of {device} (see docs/export.md)\ndevice: {device}\nmodel: {model:?}\nserial: {serial:?}\n");
    match depth_scale {
        Some(d) => writeln!(s, "depth_scale_m: {}", fmt_f64(d)).unwrap(),
        None => s.push_str("depth_scale_m: null\n"),
    }
    s.push_str("link_in_sb:\n");
    s.push_str(&pose_yaml("  ", link_in_sb));
    s.push_str("streams:\n");
    for st in streams {
        let k = st.intrinsics;
        writeln!(s, "  {}:\n    topic: {}\n    frame_id: {}", st.stream, st.topic, st.frame_id).unwrap();
        writeln!(
            s,
            "    width: {}\n    height: {}\n    fx: {}\n    fy: {}\n    ppx: {}\n    ppy: {}\n    model: {}\n    coeffs: {}",
            k.width, k.height, fmt_f64(k.fx), fmt_f64(k.fy), fmt_f64(k.ppx), fmt_f64(k.ppy), k.model, yaml_list(&k.coeffs)
        )
        .unwrap();
        s.push_str("    optical_in_sb:\n");
        s.push_str(&pose_yaml("      ", &st.in_sb));
    }
    s.push_str("extrinsics:\n");
    for from in streams {
        for to in streams {
            if from.stream == to.stream {
                continue;
            }
            writeln!(s, "  {}_to_{}:", from.stream, to.stream).unwrap();
            s.push_str(&pose_yaml("    ", &to.in_sb.inverse().compose(&from.in_sb)));
        }
    }
    s
}

/// TUM trajectory format: `timestamp tx ty tz qx qy qz qw` (seconds, metres).
pub fn tum_line(t_ns: i64, p: &Pose) -> String {
    let (t, q) = (p.translation, p.rotation);
    format!("{}.{:09} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}\n", t_ns.div_euclid(1_000_000_000), t_ns.rem_euclid(1_000_000_000), t.x, t.y, t.z, q.x, q.y, q.z, q.w)
}

/// The original SensorBox `Pose.txt` header (tab-separated; FrameID, time in ms, translation,
/// quaternion w first).
pub const SENSORBOX_POSE_HEADER: &str = "FrameID\tTimeStamp [ms]\tTx\tTy\tTz\tRw\tRx\tRy\tRz\n";

pub fn sensorbox_pose_line(set: usize, t_ns: i64, p: &Pose) -> String {
    let (t, q) = (p.translation, p.rotation);
    format!("{set}\t{:.3}\t{:.6}\t{:.6}\t{:.6}\t{:.9}\t{:.9}\t{:.9}\t{:.9}\n", t_ns as f64 / 1e6, t.x, t.y, t.z, q.w, q.x, q.y, q.z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Quat;

    #[test]
    fn sixteen_bit_png_reads_back_to_the_same_samples() {
        let samples: Vec<u16> = (0..64 * 48).map(|i| (i * 37 % 65536) as u16).collect();
        let bytes = encode_png(64, 48, PngKind::Gray16, &u16_be_bytes(&samples)).unwrap();
        let mut dec = png::Decoder::new(std::io::Cursor::new(&bytes)).read_info().unwrap();
        let mut buf = vec![0; dec.output_buffer_size().unwrap()];
        let info = dec.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height, info.bit_depth), (64, 48, png::BitDepth::Sixteen));
        let back: Vec<u16> = buf[..info.buffer_size()].chunks(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect();
        assert_eq!(back, samples);
        assert_eq!(bytes, encode_png(64, 48, PngKind::Gray16, &u16_be_bytes(&samples)).unwrap(), "deterministic");
    }

    #[test]
    fn millimetres_round_and_keep_no_depth() {
        assert_eq!(metres_to_mm(0.0), 0);
        assert_eq!(metres_to_mm(f32::NAN), 0);
        assert_eq!(metres_to_mm(1.2345), 1235);
        assert_eq!(metres_to_mm(0.0001), 1, "a real measurement never becomes 'no depth'");
        assert_eq!(metres_to_mm(100.0), 65535);
        let p = depth_preview(&[0.0, 0.3, 10.0]);
        assert_eq!(p, vec![0, 0, 0, 255, 0, 0, 0, 0, 255]);
    }

    #[test]
    fn ply_header_counts_its_vertices_and_body_is_15_bytes_each() {
        let pts = vec![(Vec3::new(1.0, 2.0, 3.0), [1, 2, 3]); 10];
        let ply = encode_ply(&["a\nb".into()], &pts);
        let text = String::from_utf8_lossy(&ply);
        let end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert!(text.contains("element vertex 10\n") && text.contains("comment a b\n"));
        assert_eq!(ply.len() - end, 150);
        assert_eq!(&ply[end..end + 4], &1.0f32.to_le_bytes());
    }

    #[test]
    fn calibration_and_camera_info_yaml_parse_back() {
        let k = Intrinsics { width: 424, height: 240, fx: 211.5, fy: 211.25, ppx: 212.0, ppy: 120.5, model: "plumb_bob".into(), coeffs: vec![0.1, -0.2, 0.0, 0.0, 0.05] };
        let ci: toml::Value = yaml_as_toml_check(&camera_info_yaml("cam_front_color", &k));
        assert_eq!(ci["image_width"].as_integer(), Some(424));
        let pose = Pose::new(Vec3::new(0.1, 0.2, 0.3), Quat::from_euler(0.1, 0.2, 0.3));
        let y = camera_calibration_yaml("cam_front", "D435", "123", Some(0.001), &pose, &[StreamCalibration { stream: "color", topic: "/c", frame_id: "f", intrinsics: &k, in_sb: pose }]);
        assert!(y.contains("depth_scale_m: 0.001\n") && y.contains("fx: 211.5\n"));
        assert_eq!(tum_line(1_500_000_000, &Pose::IDENTITY), "1.500000000 0.000000 0.000000 0.000000 0.000000000 0.000000000 0.000000000 1.000000000\n");
        assert_eq!(sensorbox_pose_line(3, 1_500_000_000, &Pose::IDENTITY).split('\t').count(), 9);
    }

    /// The flat `key: value` lines of the camera_info YAML, read as TOML-like values (enough to
    /// check the scalar keys without a YAML dependency).
    fn yaml_as_toml_check(y: &str) -> toml::Value {
        let mut t = toml::Table::new();
        for line in y.lines().filter(|l| !l.starts_with(' ')) {
            if let Some((k, v)) = line.split_once(": ") {
                let v = v.parse::<i64>().map(toml::Value::Integer).unwrap_or(toml::Value::String(v.into()));
                t.insert(k.into(), v);
            }
        }
        toml::Value::Table(t)
    }
}
