//! What the console shows besides the control protocol's replies: downsampled thumbnails of
//! the colour and depth streams (depth colourised), the T265 and GNSS tracks so far, and the
//! data rate that gives the recording time the free disk leaves.
//!
//! One thread makes them, reading the pipeline's newest-image slots (`DeviceRuntime::latest`,
//! which the snapshot uses too): encoding runs once per preview period for all viewers, and
//! only while a page asked for a thumbnail within the last few seconds. Viewers read the newest
//! encoded thumbnail (a latest-value slot); a viewer that is slow simply skips frames.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::{json, Value};

use crate::daemon::core::{free_bytes, Daemon};
use crate::geodesy::EnuFrame;
use crate::sample::{FrameBuf, HostTime, Image, PixelFormat};
use crate::formats::png::{encode_png, PngKind};
use crate::formats::ImageRows;

/// Thumbnails are made while a page asked for one within this long.
const WANTED_FOR_NS: u64 = 5_000_000_000;
/// Track points kept per device; beyond it every second point is dropped (the whole track stays).
const TRACK_POINTS: usize = 8192;
/// A new track point once the device moved this far, m.
const TRACK_STEP_M: f64 = 0.05;

#[derive(Clone)]
pub struct Thumb {
    pub device: String,
    /// `color` or `depth`.
    pub kind: &'static str,
    pub png: Arc<Vec<u8>>,
    pub stamp_ns: i64,
    /// Counts the thumbnails made for this topic: a page sees whether it changed.
    pub seq: u64,
    pub width: u32,
    pub height: u32,
}

#[derive(Default)]
struct Track {
    points: Vec<[f64; 2]>,
}

impl Track {
    fn push(&mut self, p: [f64; 2]) {
        if let Some(last) = self.points.last() {
            if (last[0] - p[0]).hypot(last[1] - p[1]) < TRACK_STEP_M {
                return;
            }
        }
        if self.points.len() >= TRACK_POINTS {
            let kept: Vec<_> = self.points.iter().step_by(2).copied().collect();
            self.points = kept;
        }
        self.points.push(p);
    }
}

#[derive(Default)]
struct Tracks {
    /// Per odometry device: x, y in its odometry frame, m.
    odometry: BTreeMap<String, Track>,
    /// Per GNSS device: east, north from its first fix, m.
    gnss: BTreeMap<String, (EnuFrame, Track)>,
}

/// Recent (mono ns, total payload bytes) readings for the data rate.
#[derive(Default)]
struct Rate {
    readings: std::collections::VecDeque<(u64, u64)>,
}

pub struct Preview {
    daemon: Arc<Daemon>,
    width: u32,
    period: Duration,
    thumbs: Mutex<BTreeMap<String, Thumb>>,
    wanted_at_ns: AtomicU64,
    tracks: Mutex<Tracks>,
    rate: Mutex<Rate>,
    pub encoded: AtomicU64,
}

impl Preview {
    pub fn new(daemon: Arc<Daemon>) -> Arc<Preview> {
        let c = &daemon.config.console;
        let (width, period) = (c.preview_width, Duration::from_secs_f64(1.0 / c.preview_hz));
        Arc::new(Preview {
            daemon,
            width,
            period,
            thumbs: Mutex::new(BTreeMap::new()),
            wanted_at_ns: AtomicU64::new(0),
            tracks: Mutex::new(Tracks::default()),
            rate: Mutex::new(Rate::default()),
            encoded: AtomicU64::new(0),
        })
    }

    /// Runs the preview thread (until the process ends).
    pub fn spawn(self: &Arc<Self>) {
        let p = self.clone();
        std::thread::Builder::new()
            .name("console-preview".into())
            .spawn(move || {
                // Below the recording's threads: a busy host makes thumbnails late, not samples.
                super::lower_thread_priority();
                let mut last_track = 0u64;
                loop {
                    let now = HostTime::now().mono_ns;
                    if now.saturating_sub(p.wanted_at_ns.load(Ordering::Relaxed)) < WANTED_FOR_NS {
                        p.make_thumbnails();
                    }
                    if now.saturating_sub(last_track) >= 500_000_000 {
                        last_track = now;
                        p.sample_tracks_and_rate(now);
                    }
                    std::thread::sleep(p.period);
                }
            })
            .expect("spawn console preview");
    }

    /// A page wants thumbnails: make them for the next few seconds.
    pub fn wanted(&self) {
        self.wanted_at_ns.store(HostTime::now().mono_ns, Ordering::Relaxed);
    }

    pub fn thumb(&self, topic: &str) -> Option<Thumb> {
        self.wanted();
        self.thumbs.lock().unwrap().get(topic).cloned()
    }

    pub fn thumbs_json(&self) -> Value {
        self.wanted();
        let t = self.thumbs.lock().unwrap();
        let list: Vec<Value> = t
            .iter()
            .map(|(topic, th)| json!({"topic": topic, "device": th.device, "kind": th.kind, "seq": th.seq, "stamp_ns": th.stamp_ns, "width": th.width, "height": th.height}))
            .collect();
        json!({"thumbs": list, "preview_hz": self.daemon.config.console.preview_hz})
    }

    fn make_thumbnails(&self) {
        for d in &self.daemon.devices {
            // Clone the newest images out (shared buffers) and let the producer go at once.
            let images: Vec<(String, i64, Image)> = d.latest.lock().unwrap().images.iter().map(|(t, (s, i))| (t.clone(), *s, i.clone())).collect();
            if images.is_empty() {
                continue;
            }
            let scale = d.desc.lock().unwrap().as_ref().and_then(|x| x.info.depth_scale).unwrap_or(0.001);
            for (topic, stamp, img) in images {
                let kind = match img.format {
                    PixelFormat::Rgb8 => "color",
                    PixelFormat::Z16 => "depth",
                    _ => continue,
                };
                let seq = match self.thumbs.lock().unwrap().get(&topic) {
                    Some(t) if t.stamp_ns == stamp => continue,
                    Some(t) => t.seq + 1,
                    None => 1,
                };
                let Some((w, h, rgb)) = thumbnail_rgb(&img, self.width, scale) else { continue };
                let Ok(png) = encode_png(ImageRows::packed(w, h, 3, &rgb), PngKind::Rgb8) else { continue };
                self.encoded.fetch_add(1, Ordering::Relaxed);
                let th = Thumb { device: d.name.clone(), kind, png: Arc::new(png), stamp_ns: stamp, seq, width: w, height: h };
                self.thumbs.lock().unwrap().insert(topic, th);
            }
        }
    }

    fn sample_tracks_and_rate(&self, now: u64) {
        let mut tracks = self.tracks.lock().unwrap();
        let mut total_bytes = 0;
        for d in &self.daemon.devices {
            total_bytes += d.streams.lock().unwrap().values().map(|s| s.bytes).sum::<u64>();
            let latest = d.latest.lock().unwrap();
            if let Some((_, o)) = &latest.odometry {
                tracks.odometry.entry(d.name.clone()).or_default().push([o.position.x, o.position.y]);
            }
            if let Some((_, f)) = &latest.fix {
                if f.lat_deg.is_finite() && f.lon_deg.is_finite() && f.lat_deg.abs() <= 90.0 && !matches!(f.fix_type, crate::sample::FixType::NoFix | crate::sample::FixType::TimeOnly) {
                    let (frame, track) = tracks.gnss.entry(d.name.clone()).or_insert_with(|| (EnuFrame::new(f.lat_deg, f.lon_deg, f.height_m), Track::default()));
                    let enu = frame.to_enu(f.lat_deg, f.lon_deg, f.height_m);
                    track.push([enu.x, enu.y]);
                }
            }
        }
        let mut rate = self.rate.lock().unwrap();
        rate.readings.push_back((now, total_bytes));
        while rate.readings.len() > 21 {
            rate.readings.pop_front();
        }
    }

    pub fn track_json(&self) -> Value {
        let t = self.tracks.lock().unwrap();
        let odometry: serde_json::Map<String, Value> = t.odometry.iter().map(|(k, tr)| (k.clone(), json!(tr.points))).collect();
        let gnss: serde_json::Map<String, Value> = t.gnss.iter().map(|(k, (_, tr))| (k.clone(), json!(tr.points))).collect();
        json!({"odometry": odometry, "gnss": gnss})
    }

    /// Data rate of all devices over the last ~10 s, the free space and the recording time it
    /// leaves above the reserve.
    pub fn disk_json(&self) -> Value {
        let rate = {
            let r = self.rate.lock().unwrap();
            match (r.readings.front(), r.readings.back()) {
                (Some(a), Some(b)) if b.0 > a.0 => Some((b.1 - a.1) as f64 / ((b.0 - a.0) as f64 * 1e-9)),
                _ => None,
            }
        };
        let free = free_bytes(&self.daemon.data_root);
        let reserve = self.daemon.config.recording.disk_reserve_gb * 1e9;
        let left = match (free, rate) {
            (Some(f), Some(r)) if r > 0.0 => Some(((f as f64 - reserve).max(0.0) / r).round()),
            _ => None,
        };
        json!({"free_gb": free.map(|f| f as f64 / 1e9), "reserve_gb": self.daemon.config.recording.disk_reserve_gb, "data_rate_mb_s": rate.map(|r| r / 1e6), "recording_time_left_s": left})
    }
}

/// Colormap for depth: Google's Turbo (polynomial fit), near blue, far red.
fn turbo(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = 0.13572138 + t * (4.61539260 + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
    let g = 0.09140261 + t * (2.19418839 + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
    let b = 0.10667330 + t * (12.64194608 + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
    [r, g, b].map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// Depth shown from 0.3 m (blue) to 8 m (red); 0 (no depth) is black.
const DEPTH_NEAR_M: f64 = 0.3;
const DEPTH_FAR_M: f64 = 8.0;

/// The integer factor that brings `width` to at most `max_width`.
pub fn downsample_factor(width: u32, max_width: u32) -> u32 {
    width.div_ceil(max_width.max(1)).max(1)
}

/// Downsamples by the integer factor that brings the width to at most `max_width`, in the
/// image's own format: box average for colour and IR, the nearest valid depth of each box for
/// depth (averaging would invent depths between a leaf and the ground behind it). `None` for
/// an image whose buffer does not match its size.
pub fn downsample(img: &Image, max_width: u32) -> Option<Image> {
    let bpp = img.format.bytes_per_pixel();
    if img.width == 0 || img.height == 0 || (img.step as u64) < img.width as u64 * bpp as u64 || (img.data.len() as u64) < img.step as u64 * img.height as u64 {
        return None;
    }
    let f = downsample_factor(img.width, max_width);
    let (w, h) = (img.width / f, img.height / f);
    if w == 0 || h == 0 {
        return None;
    }
    let channels = match img.format {
        PixelFormat::Rgb8 => 3,
        _ => 1,
    };
    let mut out = Vec::with_capacity((w * h * bpp) as usize);
    for ty in 0..h {
        for tx in 0..w {
            let pixels = (ty * f..(ty + 1) * f).flat_map(|y| (tx * f..(tx + 1) * f).map(move |x| (y * img.step + x * bpp) as usize));
            if img.format == PixelFormat::Z16 {
                let nearest = pixels.map(|i| u16::from_le_bytes([img.data[i], img.data[i + 1]])).filter(|&z| z != 0).min().unwrap_or(0);
                out.extend(nearest.to_le_bytes());
            } else {
                let mut sum = [0u32; 3];
                for i in pixels {
                    for (c, s) in sum.iter_mut().enumerate().take(channels) {
                        *s += img.data[i + c] as u32;
                    }
                }
                out.extend(sum[..channels].iter().map(|s| (s / (f * f)) as u8));
            }
        }
    }
    Some(Image { width: w, height: h, format: img.format, step: w * bpp, data: FrameBuf::from(out) })
}

/// A downsampled image as RGB for a thumbnail: depth colourised (0 = no depth is black), IR
/// as grey.
pub fn thumbnail_rgb(img: &Image, max_width: u32, depth_scale: f64) -> Option<(u32, u32, Vec<u8>)> {
    let small = downsample(img, max_width)?;
    let rgb = match small.format {
        PixelFormat::Rgb8 => small.data.to_vec(),
        PixelFormat::Y8 => small.data.iter().flat_map(|&v| [v, v, v]).collect(),
        PixelFormat::Z16 => {
            let lut: Vec<[u8; 3]> = (0..256).map(|i| turbo(i as f64 / 255.0)).collect();
            small
                .data
                .chunks_exact(2)
                .flat_map(|c| match u16::from_le_bytes([c[0], c[1]]) {
                    0 => [0, 0, 0],
                    z => {
                        let t = (z as f64 * depth_scale - DEPTH_NEAR_M) / (DEPTH_FAR_M - DEPTH_NEAR_M);
                        lut[(t.clamp(0.0, 1.0) * 255.0).round() as usize]
                    }
                })
                .collect()
        }
        // Formats a camera may add later have no thumbnail yet.
        #[allow(unreachable_patterns)]
        _ => return None,
    };
    Some((small.width, small.height, rgb))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(format: PixelFormat, w: u32, h: u32, data: Vec<u8>) -> Image {
        let step = w * format.bytes_per_pixel();
        Image { width: w, height: h, format, step, data: FrameBuf::from(data) }
    }

    #[test]
    fn colour_is_box_averaged_to_an_integer_fraction() {
        // 4x2, left half black, right half white -> factor 2 -> 2x1: black, white.
        let mut d = Vec::new();
        for _y in 0..2 {
            for x in 0..4 {
                let v = if x < 2 { 0 } else { 255 };
                d.extend([v, v, v]);
            }
        }
        let (w, h, rgb) = thumbnail_rgb(&image(PixelFormat::Rgb8, 4, 2, d), 2, 0.001).unwrap();
        assert_eq!((w, h), (2, 1));
        assert_eq!(rgb, vec![0, 0, 0, 255, 255, 255]);
    }

    #[test]
    fn depth_takes_the_nearest_valid_point_and_shows_missing_as_black() {
        // 2x1 boxes of 2x2: first all zero (no depth), second 1 m and 8 m -> nearest 1 m.
        let z = |v: u16| v.to_le_bytes();
        let row: Vec<u8> = [0u16, 0, 1000, 8000].iter().flat_map(|&v| z(v)).collect();
        let data = [row.clone(), row].concat();
        let (w, h, rgb) = thumbnail_rgb(&image(PixelFormat::Z16, 4, 2, data), 2, 0.001).unwrap();
        assert_eq!((w, h), (2, 1));
        assert_eq!(&rgb[..3], &[0, 0, 0]);
        let t = ((1.0 - DEPTH_NEAR_M) / (DEPTH_FAR_M - DEPTH_NEAR_M) * 255.0).round() / 255.0;
        assert_eq!(&rgb[3..], &turbo(t));
        // Near is blue-ish, far red-ish.
        let (near, far) = (turbo(0.05), turbo(0.95));
        assert!(near[2] > near[0] && far[0] > far[2]);
    }

    #[test]
    fn a_buffer_shorter_than_its_size_is_refused() {
        assert!(thumbnail_rgb(&image(PixelFormat::Rgb8, 4, 4, vec![0; 10]), 2, 0.001).is_none());
        let png = encode_png(ImageRows::packed(2, 1, 3, &[0, 0, 0, 255, 255, 255]), PngKind::Rgb8).unwrap();
        let dec = png::Decoder::new(std::io::Cursor::new(png)).read_info().unwrap();
        assert_eq!((dec.info().width, dec.info().height), (2, 1));
    }

    #[test]
    fn a_track_keeps_its_whole_extent_when_thinned() {
        let mut t = Track::default();
        for i in 0..(TRACK_POINTS * 3) {
            t.push([i as f64 * 0.1, 0.0]);
        }
        assert!(t.points.len() <= TRACK_POINTS);
        assert_eq!(t.points[0], [0.0, 0.0]);
        assert!(t.points.last().unwrap()[0] > (TRACK_POINTS * 3 - 10) as f64 * 0.1);
        // Standing still adds nothing.
        let n = t.points.len();
        let last = *t.points.last().unwrap();
        t.push(last);
        assert_eq!(t.points.len(), n);
    }
}
