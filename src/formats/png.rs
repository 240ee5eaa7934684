//! PNG: 8-bit RGB and grey, 16-bit grey (depth in millimetres), from borrowed rows. One
//! encoder, deterministic for given pixels, at one of two settings ([`PngCompression`]).

use super::ImageRows;

/// How hard the encoder compresses: a trade of export speed against file size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PngCompression {
    /// fdeflate's ultra-fast mode after the `Sub` filter: several times the speed of `Small` for
    /// files a tenth larger (BENCHMARKS.md, export). `Sub` rather than the png crate's pairing
    /// (`Compression::Fastest`, `Up`): in a one-off timing on 424x240 frames it gave the same
    /// sizes in less time for colour.
    #[default]
    Fast,
    /// zlib's default level (6) after the adaptive per-row filter choice (the png crate's
    /// `Compression::Balanced`): the smallest files of the two, the slowest.
    Small,
}

impl std::str::FromStr for PngCompression {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fast" => Ok(PngCompression::Fast),
            "small" => Ok(PngCompression::Small),
            _ => Err(format!("unknown PNG compression {s:?} (fast, small)")),
        }
    }
}

impl PngCompression {
    fn apply<W: std::io::Write>(self, enc: &mut png::Encoder<'_, W>) {
        match self {
            PngCompression::Fast => {
                enc.set_deflate_compression(png::DeflateCompression::FdeflateUltraFast);
                enc.set_filter(png::Filter::Sub);
            }
            PngCompression::Small => enc.set_compression(png::Compression::Balanced),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PngKind {
    Rgb8,
    Gray8,
}

impl PngKind {
    fn bytes_per_pixel(self) -> usize {
        match self {
            PngKind::Rgb8 => 3,
            PngKind::Gray8 => 1,
        }
    }
}

fn encode(width: u32, height: u32, color: png::ColorType, depth: png::BitDepth, packed: &[u8], c: PngCompression) -> Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::with_capacity(packed.len() / 2 + 1024);
    let mut enc = png::Encoder::new(&mut out, width, height);
    enc.set_color(color);
    enc.set_depth(depth);
    c.apply(&mut enc);
    let mut w = enc.write_header()?;
    w.write_image_data(packed)?;
    w.finish()?;
    Ok(out)
}

/// Encodes 8-bit rows as PNG ([`PngCompression::Fast`]).
pub fn encode_png(image: ImageRows<'_>, kind: PngKind) -> Result<Vec<u8>, png::EncodingError> {
    encode_png_with(image, kind, PngCompression::Fast)
}

/// Encodes 8-bit rows as PNG. Padded rows are packed once here; packed rows are encoded in place.
pub fn encode_png_with(image: ImageRows<'_>, kind: PngKind, c: PngCompression) -> Result<Vec<u8>, png::EncodingError> {
    let row = image.width as usize * kind.bytes_per_pixel();
    let (color, depth) = match kind {
        PngKind::Rgb8 => (png::ColorType::Rgb, png::BitDepth::Eight),
        PngKind::Gray8 => (png::ColorType::Grayscale, png::BitDepth::Eight),
    };
    let n = image.height as usize;
    if image.step == row {
        return encode(image.width, image.height, color, depth, &image.data[..row * n], c);
    }
    let mut packed = Vec::with_capacity(row * n);
    for y in 0..n {
        packed.extend_from_slice(image.row(y, row));
    }
    encode(image.width, image.height, color, depth, &packed, c)
}

/// Encodes 16-bit grey samples (row-major, no padding) as PNG ([`PngCompression::Fast`]).
pub fn encode_png_u16(width: u32, height: u32, samples: &[u16]) -> Result<Vec<u8>, png::EncodingError> {
    encode_png_u16_with(width, height, samples, PngCompression::Fast)
}

/// Encodes 16-bit grey samples (row-major, no padding) as PNG, big-endian as PNG requires.
pub fn encode_png_u16_with(width: u32, height: u32, samples: &[u16], c: PngCompression) -> Result<Vec<u8>, png::EncodingError> {
    let be: Vec<u8> = samples.iter().flat_map(|v| v.to_be_bytes()).collect();
    encode(width, height, png::ColorType::Grayscale, png::BitDepth::Sixteen, &be, c)
}

/// Metres to whole millimetres for a 16-bit depth PNG: 0 stays "no depth", beyond 65.535 m
/// saturates.
pub fn metres_to_mm(z: f32) -> u16 {
    if z > 0.0 {
        (z as f64 * 1000.0).round().clamp(1.0, 65535.0) as u16
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(bytes: &[u8]) -> (png::OutputInfo, Vec<u8>) {
        let mut dec = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().unwrap();
        let mut buf = vec![0; dec.output_buffer_size().unwrap()];
        let info = dec.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info, buf)
    }

    #[test]
    fn both_compressions_give_the_same_pixels_and_small_is_smaller() {
        // A smooth depth-like ramp with noise: what either setting must keep exactly.
        let samples: Vec<u16> = (0..160 * 120).map(|i| (800 + (i % 160) * 3 + (i * 7919 % 5)) as u16).collect();
        let rgb: Vec<u8> = (0..160 * 120 * 3).map(|i| ((i / 3 % 160) as u8).wrapping_add((i * 31 % 7) as u8)).collect();
        let (fast, small) = (encode_png_u16_with(160, 120, &samples, PngCompression::Fast).unwrap(), encode_png_u16_with(160, 120, &samples, PngCompression::Small).unwrap());
        assert_eq!(decode(&fast).1, decode(&small).1);
        assert!(small.len() < fast.len(), "small {} vs fast {}", small.len(), fast.len());
        let rows = ImageRows::packed(160, 120, 3, &rgb);
        let (fast, small) = (encode_png_with(rows, PngKind::Rgb8, PngCompression::Fast).unwrap(), encode_png_with(rows, PngKind::Rgb8, PngCompression::Small).unwrap());
        assert_eq!(decode(&fast).1, rgb);
        assert_eq!(decode(&small).1, rgb);
        assert_eq!("small".parse::<PngCompression>(), Ok(PngCompression::Small));
        assert!("zip".parse::<PngCompression>().unwrap_err().contains("fast, small"));
    }

    #[test]
    fn sixteen_bit_png_reads_back_to_the_same_samples() {
        let samples: Vec<u16> = (0..64 * 48).map(|i| (i * 37 % 65536) as u16).collect();
        let bytes = encode_png_u16(64, 48, &samples).unwrap();
        let (info, buf) = decode(&bytes);
        assert_eq!((info.width, info.height, info.bit_depth), (64, 48, png::BitDepth::Sixteen));
        let back: Vec<u16> = buf.chunks(2).map(|c| u16::from_be_bytes([c[0], c[1]])).collect();
        assert_eq!(back, samples);
        assert_eq!(bytes, encode_png_u16(64, 48, &samples).unwrap(), "deterministic");
    }

    #[test]
    fn padded_rows_encode_like_packed_ones() {
        let (w, h) = (5u32, 3u32);
        let packed: Vec<u8> = (0..w * h * 3).map(|i| i as u8).collect();
        // Each row followed by 4 padding bytes that must not reach the image.
        let padded: Vec<u8> = packed.chunks(15).flat_map(|r| r.iter().copied().chain([0xEE; 4])).collect();
        let a = encode_png(ImageRows::packed(w, h, 3, &packed), PngKind::Rgb8).unwrap();
        let b = encode_png(ImageRows { width: w, height: h, step: 19, data: &padded }, PngKind::Rgb8).unwrap();
        assert_eq!(a, b);
        let (info, buf) = decode(&a);
        assert_eq!((info.color_type, buf), (png::ColorType::Rgb, packed));
    }

    #[test]
    fn millimetres_round_and_keep_no_depth() {
        assert_eq!(metres_to_mm(0.0), 0);
        assert_eq!(metres_to_mm(f32::NAN), 0);
        assert_eq!(metres_to_mm(1.2345), 1235);
        assert_eq!(metres_to_mm(0.0001), 1, "a real measurement never becomes 'no depth'");
        assert_eq!(metres_to_mm(100.0), 65535);
    }
}
