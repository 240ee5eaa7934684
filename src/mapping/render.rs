//! Top-view renders of a map, the three panels of the paper's Fig. 15: RGB, GRVI (vegetation
//! green, lighter for higher GRVI; non-vegetation blue) and elevation above ground (jet).
//! Each pixel shows the highest point over it (what a view from above sees).

use std::path::Path;

use super::cloud::MapCloud;
use super::io::MapIoError;

/// Longest image side, pixels.
pub const MAX_SIDE_PX: u32 = 4096;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Panel {
    Rgb,
    Grvi,
    Elevation,
}

/// GRVI colour: above 0 (vegetation) green, lighter with higher GRVI; at or below 0 blue.
pub fn grvi_colour(g: f32) -> [u8; 3] {
    if g > 0.0 {
        let s = (g / 0.3).clamp(0.0, 1.0);
        [(40.0 + 170.0 * s) as u8, (110.0 + 145.0 * s) as u8, (40.0 + 120.0 * s) as u8]
    } else {
        let s = (-g / 0.3).clamp(0.0, 1.0);
        [(60.0 - 40.0 * s) as u8, (90.0 - 50.0 * s) as u8, (200.0 + 55.0 * s) as u8]
    }
}

/// The jet colour map on [0, 1].
pub fn jet(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let f = |x: f32| ((1.5 - (4.0 * t - x).abs()).clamp(0.0, 1.0) * 255.0) as u8;
    [f(3.0), f(2.0), f(1.0)]
}

/// Renders `panel` to a PNG; returns (width, height, metres per pixel). Heights for the
/// elevation colours span `[0, max_height_m]`.
pub fn render_top(cloud: &MapCloud, panel: Panel, path: &Path, pixel_m: f64, max_height_m: f32) -> Result<(u32, u32, f64), MapIoError> {
    let (lo, hi) = cloud.bounds();
    let extent = ((hi[0] - lo[0]).max(hi[1] - lo[1]) as f64).max(pixel_m);
    let px = pixel_m.max(extent / MAX_SIDE_PX as f64);
    let w = (((hi[0] - lo[0]) as f64 / px).floor() as u32 + 1).min(MAX_SIDE_PX);
    let h = (((hi[1] - lo[1]) as f64 / px).floor() as u32 + 1).min(MAX_SIDE_PX);
    let mut top = vec![f32::NEG_INFINITY; (w * h) as usize];
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    for i in 0..cloud.len() {
        let p = cloud.positions[i];
        let u = (((p[0] - lo[0]) as f64 / px) as u32).min(w - 1);
        // North up: row 0 is the largest y.
        let v = h - 1 - (((p[1] - lo[1]) as f64 / px) as u32).min(h - 1);
        let k = (v * w + u) as usize;
        if p[2] <= top[k] {
            continue;
        }
        top[k] = p[2];
        let c = match panel {
            Panel::Rgb => cloud.rgb[i],
            Panel::Grvi => grvi_colour(cloud.grvi[i]),
            Panel::Elevation => jet(cloud.height[i] / max_height_m),
        };
        rgb[3 * k..3 * k + 3].copy_from_slice(&c);
    }
    let file = std::fs::File::create(path).map_err(|source| MapIoError::Io { path: path.into(), source })?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let to_io = |e: png::EncodingError| MapIoError::Io { path: path.into(), source: std::io::Error::other(e) };
    let mut writer = enc.write_header().map_err(to_io)?;
    writer.write_image_data(&rgb).map_err(to_io)?;
    writer.finish().map_err(to_io)?;
    Ok((w, h, px))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colour_maps_end_where_they_should() {
        assert_eq!(jet(0.0), [0, 0, 127]);
        assert_eq!(jet(1.0), [127, 0, 0]);
        assert!(grvi_colour(0.3)[1] > grvi_colour(0.05)[1]);
        assert!(grvi_colour(-0.1)[2] > 200);
    }

    #[test]
    fn the_highest_point_wins_its_pixel() {
        let dir = tempfile::tempdir().unwrap();
        let cloud = MapCloud {
            positions: vec![[0.0, 0.0, 0.0], [0.001, 0.001, 1.0], [1.0, 0.5, 0.0]],
            rgb: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]],
            grvi: vec![-1.0, 1.0, 0.0],
            height: vec![0.0, 1.0, 0.0],
        };
        let p = dir.path().join("t.png");
        let (w, h, _) = render_top(&cloud, Panel::Rgb, &p, 0.01, 2.0).unwrap();
        assert_eq!((w, h), (101, 51));
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&p).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        r.next_frame(&mut buf).unwrap();
        let k = ((h - 1) * w) as usize * 3;
        assert_eq!(&buf[k..k + 3], &[0, 255, 0]);
    }
}
