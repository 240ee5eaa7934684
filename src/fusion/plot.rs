//! Minimal line plots as PNG (the `png` crate only): a frame with ticks and numbers, several
//! coloured series, a legend. Text is a built-in 5x7 bitmap font (upper case, digits, a few
//! signs), enough for axis labels and legends.

use std::path::Path;

pub type Rgb = [u8; 3];

pub const BLACK: Rgb = [0, 0, 0];
pub const GREY: Rgb = [200, 200, 200];
pub const RED: Rgb = [220, 40, 40];
pub const BLUE: Rgb = [40, 80, 220];
pub const GREEN: Rgb = [20, 150, 60];
pub const ORANGE: Rgb = [240, 150, 0];
pub const PURPLE: Rgb = [140, 0, 140];

pub struct Canvas {
    pub w: usize,
    pub h: usize,
    px: Vec<u8>,
}

impl Canvas {
    pub fn new(w: usize, h: usize) -> Canvas {
        Canvas { w, h, px: vec![255; w * h * 3] }
    }

    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Bresenham line, `thick` pixels wide.
    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: Rgb, thick: i64) {
        if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
            return;
        }
        let (mut x, mut y) = (x0.round() as i64, y0.round() as i64);
        let (xe, ye) = (x1.round() as i64, y1.round() as i64);
        let (dx, dy) = ((xe - x).abs(), -(ye - y).abs());
        let (sx, sy) = (if x < xe { 1 } else { -1 }, if y < ye { 1 } else { -1 });
        let mut err = dx + dy;
        let r = thick / 2;
        for _ in 0..100_000 {
            for ox in -r..=r {
                for oy in -r..=r {
                    self.set(x + ox, y + oy, c);
                }
            }
            if x == xe && y == ye {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    pub fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0..y1 {
            for x in x0..x1 {
                self.set(x, y, c);
            }
        }
    }

    /// Text at (x, y) top-left, scale `s` pixels per font pixel.
    pub fn text(&mut self, x: i64, y: i64, s: i64, t: &str, c: Rgb) {
        for (k, ch) in t.chars().enumerate() {
            let g = glyph(ch.to_ascii_uppercase());
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.rect(x + (k as i64 * 6 + col) * s, y + row as i64 * s, x + (k as i64 * 6 + col + 1) * s, y + (row as i64 + 1) * s, c);
                    }
                }
            }
        }
    }

    pub fn save(&self, path: &Path) -> Result<(), String> {
        use crate::formats::png::{encode_png, PngKind};
        let png = encode_png(crate::formats::ImageRows::packed(self.w as u32, self.h as u32, 3, &self.px), PngKind::Rgb8).map_err(|e| format!("{}: {e}", path.display()))?;
        std::fs::write(path, png).map_err(|e| format!("{}: {e}", path.display()))
    }
}

fn glyph(c: char) -> [u8; 7] {
    match c {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        _ => [0; 7],
    }
}

/// A named series of (x, y) points; NaN breaks the line.
pub struct Series<'a> {
    pub name: &'a str,
    pub colour: Rgb,
    pub points: Vec<(f64, f64)>,
}

/// A "nice" tick step for a range: 1, 2 or 5 times a power of ten, about 6 ticks.
fn tick_step(range: f64) -> f64 {
    let raw = (range / 6.0).max(1e-9);
    let p = 10f64.powf(raw.log10().floor());
    let m = raw / p;
    p * if m < 1.5 {
        1.0
    } else if m < 3.5 {
        2.0
    } else if m < 7.5 {
        5.0
    } else {
        10.0
    }
}

fn fmt_tick(v: f64, step: f64) -> String {
    let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
    let dec = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    format!("{v:.dec$}")
}

/// Plots series on a frame with `x_label`/`y_label`; `equal` keeps metres square (maps).
/// Extra horizontal bands (y0, y1, colour) are drawn behind the data.
pub fn plot(path: &Path, title: &str, x_label: &str, y_label: &str, series: &[Series], equal: bool, y_labels: &[(f64, &str)]) -> Result<(), String> {
    let (w, h) = (1000usize, 700usize);
    let mut c = Canvas::new(w, h);
    let (l, r, t, b) = (90.0, 20.0, 40.0, 60.0);
    let pts = series.iter().flat_map(|s| s.points.iter()).filter(|p| p.0.is_finite() && p.1.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-9 {
        x1 = x0 + 1.0;
    }
    if y1 - y0 < 1e-9 {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let (pw, ph) = (w as f64 - l - r, h as f64 - t - b);
    let pad = |a: f64, z: f64| ((z - a) * 0.05, (z - a) * 0.05);
    let (px_, py_) = (pad(x0, x1), pad(y0, y1));
    x0 -= px_.0;
    x1 += px_.1;
    y0 -= py_.0;
    y1 += py_.1;
    if equal {
        let (sx, sy) = ((x1 - x0) / pw, (y1 - y0) / ph);
        let s = sx.max(sy);
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        x0 = cx - s * pw / 2.0;
        x1 = cx + s * pw / 2.0;
        y0 = cy - s * ph / 2.0;
        y1 = cy + s * ph / 2.0;
    }
    let fx = |x: f64| l + (x - x0) / (x1 - x0) * pw;
    let fy = |y: f64| t + (1.0 - (y - y0) / (y1 - y0)) * ph;
    // Grid and ticks.
    let xs = tick_step(x1 - x0);
    let mut v = (x0 / xs).ceil() * xs;
    while v <= x1 {
        c.line(fx(v), t, fx(v), t + ph, GREY, 1);
        let s = fmt_tick(v, xs);
        c.text(fx(v) as i64 - (s.len() as i64 * 6) , (t + ph) as i64 + 8, 2, &s, BLACK);
        v += xs;
    }
    if y_labels.is_empty() {
        let ys = tick_step(y1 - y0);
        let mut v = (y0 / ys).ceil() * ys;
        while v <= y1 {
            c.line(l, fy(v), l + pw, fy(v), GREY, 1);
            let s = fmt_tick(v, ys);
            c.text(l as i64 - 8 - s.len() as i64 * 12, fy(v) as i64 - 7, 2, &s, BLACK);
            v += ys;
        }
    } else {
        for &(v, s) in y_labels {
            c.line(l, fy(v), l + pw, fy(v), GREY, 1);
            c.text(l as i64 - 8 - s.len() as i64 * 12, fy(v) as i64 - 7, 2, s, BLACK);
        }
    }
    for s in series {
        let mut prev: Option<(f64, f64)> = None;
        for &(x, y) in &s.points {
            if !(x.is_finite() && y.is_finite()) {
                prev = None;
                continue;
            }
            let p = (fx(x), fy(y));
            if let Some(q) = prev {
                c.line(q.0, q.1, p.0, p.1, s.colour, 2);
            }
            prev = Some(p);
        }
        if s.points.len() == 1 {
            let (x, y) = s.points[0];
            c.rect(fx(x) as i64 - 2, fy(y) as i64 - 2, fx(x) as i64 + 3, fy(y) as i64 + 3, s.colour);
        }
    }
    // Frame, labels, legend.
    c.line(l, t, l + pw, t, BLACK, 1);
    c.line(l, t + ph, l + pw, t + ph, BLACK, 1);
    c.line(l, t, l, t + ph, BLACK, 1);
    c.line(l + pw, t, l + pw, t + ph, BLACK, 1);
    c.text((l + pw / 2.0) as i64 - title.len() as i64 * 6, 4, 2, title, BLACK);
    c.text((l + pw / 2.0) as i64 - x_label.len() as i64 * 6, h as i64 - 24, 2, x_label, BLACK);
    c.text(4, 22, 2, y_label, BLACK);
    for (k, s) in series.iter().enumerate() {
        let y = t as i64 + 12 + k as i64 * 22;
        let x = (l + pw) as i64 - 230;
        c.rect(x, y + 4, x + 30, y + 8, s.colour);
        c.text(x + 38, y, 2, s.name, s.colour);
    }
    c.save(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plot_is_a_readable_png_of_the_stated_size_with_the_series_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.png");
        let s = Series { name: "EIF", colour: RED, points: (0..100).map(|i| (i as f64, (i as f64 / 10.0).sin())).collect() };
        plot(&p, "TEST", "T (S)", "U (M)", &[s], false, &[]).unwrap();
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&p).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (1000, 700));
        let red = buf[..info.buffer_size()].chunks(3).filter(|p| p == &RED).count();
        assert!(red > 500, "the red series covers {red} pixels");
    }
}
