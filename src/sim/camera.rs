//! Intel RealSense D435 sensor model: depth (Z16), colour (RGB8) and both infrared imagers (Y8)
//! rendered from the [`Vineyard`] scene, with the errors of the real camera.
//!
//! Frames and conventions follow librealsense: the depth stream is registered to the left IR
//! imager ("Infrared 1"); its optical frame has z forward, x right, y down (ROS optical
//! convention); pixel (i, j) has its centre at image coordinates (i, j); the right imager sits
//! `BASELINE_M` along +x, the colour imager 15 mm along -x, all with the same orientation.
//!
//! Rendering, per frame:
//! 1. one ray per depth pixel from the left imager gives geometry and surface attributes;
//! 2. the samples are forward-warped row by row into the right imager (rectified pair: same row,
//!    shifted by the disparity fx*B/z) with a disparity buffer; a left pixel the right imager
//!    cannot see (occlusion shadow beside foreground edges, left image border) gets no depth,
//!    as on the real ASIC which matches left against right;
//! 3. depth = fx*B / (disparity + disparity noise), then holes: range limits, dropouts;
//! 4. IR1 and IR2 are shaded from the same surface attributes plus the projector dot pattern,
//!    so IR2 is IR1 shifted by the disparity; holes of 1-2 px in the warped right image take the
//!    farther neighbour, wider ones (disocclusions, the right image border) are raycast;
//! 5. colour: samples are splatted into the colour image (z-buffer, footprint scaled by the
//!    focal-length ratio); 1-2 px holes take the farther neighbour, the rest is raycast from
//!    the colour imager. The colour image thus has the depth sampling's detail (about 1.4
//!    colour pixels per depth pixel) plus procedural soil detail.
//!
//! Error sources (figures cited at the constants): depth RMS error ≈ z²·subpixel/(fx·B) from
//! Intel's "Tuning depth cameras for best performance" / depth-quality whitepaper, subpixel 0.08
//! px; Min-Z = fx·B/126 (126-pixel disparity search, same source); ~10 m useful range (D435
//! datasheet); the correlated share of the noise, dropout rates, thin-wire fill and the
//! far-range fill decay are assumptions of this model, chosen to look like D435 data, not
//! datasheet figures.

use super::rng::Rng;
use super::scene::{value_noise2, Hit, Lighting, MaterialKind, Vineyard};
use crate::geom::{Pose, Quat, Vec3};

/// Pinhole intrinsics with Brown-Conrady distortion, as librealsense's `rs2_intrinsics`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraIntrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub ppx: f64,
    pub ppy: f64,
    /// Brown-Conrady [k1, k2, p1, p2, k3] (librealsense / OpenCV order). The D435 streams are
    /// rectified, so the device reports zeros.
    pub coeffs: [f64; 5],
}

impl CameraIntrinsics {
    /// Pixel coordinates of a point in the optical frame; None behind the camera.
    pub fn project(&self, p: Vec3) -> Option<[f64; 2]> {
        if p.z <= 0.0 {
            return None;
        }
        let (x, y) = self.distort(p.x / p.z, p.y / p.z);
        Some([x * self.fx + self.ppx, y * self.fy + self.ppy])
    }

    /// Point at optical-axis depth `depth` seen at pixel coordinates `pixel`.
    pub fn deproject(&self, pixel: [f64; 2], depth: f64) -> Vec3 {
        let xd = (pixel[0] - self.ppx) / self.fx;
        let yd = (pixel[1] - self.ppy) / self.fy;
        let (x, y) = self.undistort(xd, yd);
        Vec3::new(x * depth, y * depth, depth)
    }

    fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.coeffs;
        if self.coeffs == [0.0; 5] {
            return (x, y);
        }
        let r2 = x * x + y * y;
        let f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        (x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x), y * f + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y))
    }

    /// Fixed-point inversion of `distort` (converges for the mild distortion of real lenses).
    fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        if self.coeffs == [0.0; 5] {
            return (xd, yd);
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..30 {
            let (fx, fy) = self.distort(x, y);
            x += xd - fx;
            y += yd - fy;
        }
        (x, y)
    }

    pub fn hfov_deg(&self) -> f64 {
        (((self.width as f64 - 1.0 - self.ppx) / self.fx).atan() + (self.ppx / self.fx).atan()).to_degrees()
    }
    pub fn vfov_deg(&self) -> f64 {
        (((self.height as f64 - 1.0 - self.ppy) / self.fy).atan() + (self.ppy / self.fy).atan()).to_degrees()
    }
}

/// Stereo baseline of the D435, left to right imager (datasheet: 50 mm).
pub const BASELINE_M: f64 = 0.050;
/// Z16 unit: the D435's default depth scale, 1 mm per count.
pub const DEPTH_SCALE_M: f64 = 0.001;
/// Position of the colour imager in the depth (left IR) optical frame. Devices report the
/// depth-to-colour extrinsic translation as about (+0.015, 0, 0) m, identity rotation, so the
/// colour optical centre sits 15 mm along -x.
pub const COLOR_IN_DEPTH_M: [f64; 3] = [-0.015, 0.0, 0.0];
/// Projector position in the depth optical frame: between the two imagers (approximate).
const PROJECTOR_IN_DEPTH_M: [f64; 3] = [0.025, 0.0, 0.0];
/// Disparity search range of the D4 ASIC in its default mode, pixels; Min-Z = fx·B / 126
/// (Intel, "Tuning depth cameras for best performance").
pub const MAX_DISPARITY_PX: f64 = 126.0;

/// Stream configuration of one D435.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct D435Profile {
    pub depth_width: u32,
    pub depth_height: u32,
    pub color_width: u32,
    pub color_height: u32,
    pub fps: u32,
}

impl D435Profile {
    /// 848x480 depth + IR (Intel's recommended D435 depth mode) and 848x480 colour at 30 fps.
    pub fn full() -> Self {
        D435Profile { depth_width: 848, depth_height: 480, color_width: 848, color_height: 480, fps: 30 }
    }
    /// 424x240 everything at 15 fps.
    pub fn small() -> Self {
        D435Profile { depth_width: 424, depth_height: 240, color_width: 424, color_height: 240, fps: 15 }
    }

    /// The cameras of a simulated box's profile.
    pub fn of(profile: crate::config::SimProfile) -> Self {
        use crate::config::SimProfile;
        let base = match profile {
            SimProfile::Full | SimProfile::Full6 => Self::full(),
            SimProfile::Small => Self::small(),
        };
        D435Profile { fps: profile.fps(), ..base }
    }

    /// Depth / IR intrinsics. Source: `rs-enumerate-devices -c` dumps of D435 units posted in
    /// realsense-ros issue #2788 and librealsense issue #3474: the 16:9 depth modes all share
    /// fx = fy ≈ 424.2 px at 848 wide (848x100: fx 424.23, ppx 423.43; 424x240: fx 211.4-212.1),
    /// FOV 89.97° x 58.99°, within the datasheet's 87°±3° x 58°±1°. Scaled by width here.
    pub fn depth_intrinsics(&self) -> CameraIntrinsics {
        let f = 424.23 * self.depth_width as f64 / 848.0;
        CameraIntrinsics {
            width: self.depth_width,
            height: self.depth_height,
            fx: f,
            fy: f,
            ppx: 0.5 * (self.depth_width as f64 - 1.0),
            ppy: 0.5 * (self.depth_height as f64 - 1.0),
            coeffs: [0.0; 5],
        }
    }

    /// Colour intrinsics. Source: a D435 dump in librealsense issue #7300: colour 1280x720
    /// fx 918.6, fy 916.0 (HFOV 69.7°, datasheet 69°±1° x 42°±1°); the 848x480 and 424x240
    /// modes are that image scaled (424x240 in the same dump: fx 306.2, fy 305.3).
    pub fn color_intrinsics(&self) -> CameraIntrinsics {
        let s = self.color_width as f64 / 1280.0;
        CameraIntrinsics {
            width: self.color_width,
            height: self.color_height,
            fx: 918.6 * s,
            fy: 916.0 * s,
            ppx: 0.5 * (self.color_width as f64 - 1.0),
            ppy: 0.5 * (self.color_height as f64 - 1.0),
            coeffs: [0.0; 5],
        }
    }

    /// Minimum depth the ASIC reports in this mode, m.
    pub fn min_z_m(&self) -> f64 {
        self.depth_intrinsics().fx * BASELINE_M / MAX_DISPARITY_PX
    }
}

/// Pose of the right IR imager in the depth optical frame (`T_{depth-ir2}`).
pub fn depth_from_ir2() -> Pose {
    Pose::new(Vec3::new(BASELINE_M, 0.0, 0.0), Quat::IDENTITY)
}

/// Pose of the colour imager in the depth optical frame (`T_{depth-color}`).
pub fn depth_from_color() -> Pose {
    Pose::new(Vec3::from_array(COLOR_IN_DEPTH_M), Quat::IDENTITY)
}

/// Depth error model. `d435()` has the figures of the module documentation; `ideal()` keeps only
/// the physics (range limits, occlusion shadows, image borders) and drops noise and dropouts.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthErrorModel {
    /// RMS disparity noise, px (whitepaper: ~0.08 on a well-textured target; grows on poor texture).
    pub subpixel_rms_px: f64,
    /// Share of the disparity noise variance that is spatially correlated over ~8 px (assumption).
    pub correlated_share: f64,
    /// Farthest reported depth, m (D435 datasheet: ~10 m, varies with scene and light).
    pub max_range_m: f64,
    /// Range from which fill rate starts to fall, reaching `1 - far_dropout` at max range.
    pub fade_start_m: f64,
    pub far_dropout: f64,
    /// Isolated invalid pixels (share of all pixels).
    pub random_dropout: f64,
    /// Share of the image covered by clustered invalid blobs ("speckle" holes).
    pub blob_dropout: f64,
    /// Probability that a pixel on a trellis wire gets a depth (thin, specular: poor fill).
    pub wire_fill: f64,
    /// Below this cosine of incidence the fill probability falls linearly to zero.
    pub grazing_cos: f64,
}

impl DepthErrorModel {
    pub fn d435() -> Self {
        DepthErrorModel {
            subpixel_rms_px: 0.08,
            correlated_share: 0.3,
            max_range_m: 10.0,
            fade_start_m: 6.0,
            far_dropout: 0.3,
            random_dropout: 0.01,
            blob_dropout: 0.02,
            wire_fill: 0.15,
            grazing_cos: 0.08,
        }
    }
    pub fn ideal() -> Self {
        DepthErrorModel {
            subpixel_rms_px: 0.0,
            correlated_share: 0.0,
            max_range_m: 10.0,
            fade_start_m: 10.0,
            far_dropout: 0.0,
            random_dropout: 0.0,
            blob_dropout: 0.0,
            wire_fill: 1.0,
            grazing_cos: 0.0,
        }
    }
    /// Depth RMS error the model gives at range `z` for focal length `fx` px.
    pub fn depth_rms_m(&self, z: f64, fx: f64) -> f64 {
        z * z * self.subpixel_rms_px / (fx * BASELINE_M)
    }
}

/// One frame set of one D435.
#[derive(Debug, Clone, PartialEq)]
pub struct D435Frames {
    pub t_s: f64,
    pub depth_intrinsics: CameraIntrinsics,
    pub color_intrinsics: CameraIntrinsics,
    /// Z16, row-major, `DEPTH_SCALE_M` per count, 0 = no depth.
    pub depth: Vec<u16>,
    /// RGB8, row-major.
    pub color: Vec<u8>,
    /// Y8 left (IR1, registered with depth) and right (IR2) imagers.
    pub ir1: Vec<u8>,
    pub ir2: Vec<u8>,
}

/// Per-pixel result of the geometry pass.
#[derive(Debug, Clone, Copy, Default)]
struct Sample {
    /// Optical-axis depth, m; 0 = nothing within range (sky).
    z: f32,
    cos_sun: f32,
    cos_view: f32,
    nz: f32,
    albedo: [u8; 3],
    ir: u8,
    kind: u8,
    sun: u8,
    sky: u8,
    /// Fine soil detail factor (x128).
    detail: u8,
}

const KIND_SKY: u8 = 255;
/// Rays are followed this far so the colour image shows the distant ground and not sky.
const RAY_RANGE_M: f64 = 80.0;

impl Sample {
    fn from_hit(h: &Hit, d_world: Vec3, z: f64, light: &Lighting) -> Sample {
        let q = |c: f64| (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
        // Soil clods / stones below the 5 cm texel scale: hashed value noise at ~1.5 cm.
        let detail = match h.kind {
            MaterialKind::Soil | MaterialKind::Grass => {
                let s = 1.0 / 0.015;
                0.82 + 0.36 * value_noise2(h.point.x * s, h.point.y * s, 77)
            }
            _ => 1.0,
        };
        Sample {
            z: z as f32,
            cos_sun: h.normal.dot(light.sun_direction) as f32,
            cos_view: (-h.normal.dot(d_world)) as f32,
            nz: h.normal.z as f32,
            albedo: [q(h.albedo[0]), q(h.albedo[1]), q(h.albedo[2])],
            ir: q(h.ir_reflectance),
            kind: h.kind.index(),
            sun: q(h.sun_visibility),
            sky: q(h.sky_visibility),
            detail: (detail * 128.0 + 0.5).clamp(0.0, 255.0) as u8,
        }
    }
    fn sky() -> Sample {
        Sample { kind: KIND_SKY, ..Sample::default() }
    }
    fn is_hit(&self) -> bool {
        self.kind != KIND_SKY
    }
}

/// Simulated D435: intrinsics, error model and per-camera noise stream.
pub struct D435Sim {
    pub profile: D435Profile,
    pub errors: DepthErrorModel,
    /// Worker threads for `render` (1 = render on the caller's thread).
    pub threads: usize,
    depth_k: CameraIntrinsics,
    color_k: CameraIntrinsics,
    seed: u64,
    /// Unit ray directions of the depth pixels in the optical frame.
    depth_rays: Vec<[f32; 3]>,
    /// Wall-clock time of the stages of the last `render`, for benchmarks.
    pub last_timing: RenderTiming,
}

/// Stage times of one `render` call, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RenderTiming {
    pub geometry_ms: f64,
    pub warp_ms: f64,
    pub depth_ms: f64,
    pub infrared_ms: f64,
    pub color_ms: f64,
}

impl D435Sim {
    pub fn new(profile: D435Profile, rng: &mut Rng) -> D435Sim {
        let depth_k = profile.depth_intrinsics();
        let color_k = profile.color_intrinsics();
        let mut depth_rays = Vec::with_capacity((depth_k.width * depth_k.height) as usize);
        for j in 0..depth_k.height {
            for i in 0..depth_k.width {
                let d = depth_k.deproject([i as f64, j as f64], 1.0).normalized();
                depth_rays.push([d.x as f32, d.y as f32, d.z as f32]);
            }
        }
        D435Sim { profile, errors: DepthErrorModel::d435(), threads: 1, depth_k, color_k, seed: rng.next_u64(), depth_rays, last_timing: RenderTiming::default() }
    }

    pub fn depth_intrinsics(&self) -> CameraIntrinsics {
        self.depth_k
    }
    pub fn color_intrinsics(&self) -> CameraIntrinsics {
        self.color_k
    }

    /// Noise-free optical-axis depth (m) of every depth pixel, 0 where no surface lies within
    /// the error model's max range. No occlusion shadows, dropouts or Min-Z: the true geometry.
    pub fn truth_depth(&self, scene: &Vineyard, world_from_depth_optical: &Pose) -> Vec<f32> {
        let w = self.depth_k.width as usize;
        let m = world_from_depth_optical.rotation.to_matrix();
        let o = world_from_depth_optical.translation;
        let max_r = self.errors.max_range_m;
        let mut out = vec![0f32; self.depth_rays.len()];
        par_rows(&mut out, w, self.threads, |row0, band| {
            for (k, z) in band.iter_mut().enumerate() {
                let r = self.depth_rays[row0 * w + k];
                let d = mat_vec(&m, r);
                if let Some(h) = scene.raycast(o, d, max_r / r[2] as f64 + 1e-6) {
                    let zz = h.distance * r[2] as f64;
                    if zz <= max_r {
                        *z = zz as f32;
                    }
                }
            }
        });
        out
    }

    /// Render one frame set seen from `world_from_depth_optical` (`T_{w-depth}`) at time `t_s`.
    /// The noise depends only on the camera's seed and `t_s`, not on call order or threads.
    pub fn render(&mut self, scene: &Vineyard, world_from_depth_optical: &Pose, t_s: f64) -> D435Frames {
        let frame_seed = hash2(self.seed, t_s.to_bits());
        let (w, h) = (self.depth_k.width as usize, self.depth_k.height as usize);
        let m = world_from_depth_optical.rotation.to_matrix();
        let o = world_from_depth_optical.translation;
        let light = scene.lighting;

        let clock = std::time::Instant::now();
        let lap = |since: &mut f64| {
            let now = clock.elapsed().as_secs_f64() * 1e3;
            let d = now - *since;
            *since = now;
            d
        };
        let mut since = 0.0;
        let mut timing = RenderTiming::default();
        // 1. Geometry pass from the left imager.
        let mut samples = vec![Sample::default(); w * h];
        par_rows(&mut samples, w, self.threads, |row0, band| {
            for (k, s) in band.iter_mut().enumerate() {
                let r = self.depth_rays[row0 * w + k];
                let d = mat_vec(&m, r);
                *s = match scene.raycast(o, d, RAY_RANGE_M) {
                    Some(hit) => Sample::from_hit(&hit, d, hit.distance * r[2] as f64, &light),
                    None => Sample::sky(),
                };
            }
        });

        timing.geometry_ms = lap(&mut since);
        // 2. Warp into the right imager, row by row: disparity buffer + source position.
        let fb = self.depth_k.fx * BASELINE_M;
        // right[x] = [disparity of the nearest surface seen there, source left column].
        let mut right = vec![[-1f32, 0f32]; w * h];
        par_rows(&mut right, w, self.threads, |row0, band| {
            for (r, out) in band.chunks_mut(w).enumerate() {
                warp_row_right(&samples[(row0 + r) * w..(row0 + r + 1) * w], fb, out);
            }
        });

        timing.warp_ms = lap(&mut since);
        // 3. Depth with errors.
        let errors = self.errors;
        let min_z = self.profile.min_z_m();
        let mut depth = vec![0u16; w * h];
        let noise_field = CorrelatedField::new(w, h, 8, hash2(frame_seed, 1));
        let blob_field = CorrelatedField::new(w, h, 6, hash2(frame_seed, 2));
        // Threshold on the unit-variance blob field giving the requested covered share.
        let blob_threshold = inverse_normal_tail(errors.blob_dropout);
        par_rows(&mut depth, w, self.threads, |row0, band| {
            for (k, out) in band.iter_mut().enumerate() {
                let idx = row0 * w + k;
                let (u, v) = (k % w, row0 + k / w);
                let s = &samples[idx];
                if !s.is_hit() || s.z <= 0.0 {
                    continue;
                }
                let d_true = fb / s.z as f64;
                // Seen by the right imager? (occlusion shadows, left border band)
                let x = ffloor(u as f64 - d_true + 0.5);
                if x < 0.0 || x >= w as f64 {
                    continue;
                }
                let rd = right[v * w + x as usize][0] as f64;
                if rd > d_true + 0.5 + 0.03 * d_true {
                    continue;
                }
                let mut hs = PixelHash::new(frame_seed, idx as u64, 3);
                let n = errors.subpixel_rms_px
                    * ((1.0 - errors.correlated_share).sqrt() * hs.gauss()
                        + errors.correlated_share.sqrt() * noise_field.at(u, v));
                let d_meas = d_true + n;
                if d_meas <= 0.0 {
                    continue;
                }
                let z = fb / d_meas;
                if z < min_z || z > errors.max_range_m {
                    continue;
                }
                let mut fill = 1.0;
                if z > errors.fade_start_m {
                    let a = ((z - errors.fade_start_m) / (errors.max_range_m - errors.fade_start_m).max(1e-9)).min(1.0);
                    fill *= 1.0 - errors.far_dropout * a * a;
                }
                if s.kind == MaterialKind::Wire.index() {
                    fill *= errors.wire_fill;
                }
                let c = s.cos_view as f64;
                if c < errors.grazing_cos {
                    fill *= (c / errors.grazing_cos).max(0.0);
                }
                fill *= 1.0 - errors.random_dropout;
                if errors.blob_dropout > 0.0 && blob_field.at(u, v) > blob_threshold {
                    continue;
                }
                if fill < 1.0 && hs.uniform() >= fill {
                    continue;
                }
                *out = (z / DEPTH_SCALE_M + 0.5).min(65535.0) as u16;
            }
        });

        timing.depth_ms = lap(&mut since);
        // 4. Infrared images.
        let dk = self.depth_k;
        let mut ir1 = vec![0u8; w * h];
        par_rows(&mut ir1, w, self.threads, |row0, band| {
            for (k, out) in band.iter_mut().enumerate() {
                let idx = row0 * w + k;
                let (u, v) = (k % w, row0 + k / w);
                let s = &samples[idx];
                let p = if s.is_hit() { Some(dk.deproject([u as f64, v as f64], s.z as f64)) } else { None };
                *out = ir_pixel(s, p, &mut PixelHash::new(frame_seed, idx as u64, 4));
            }
        });
        let mut ir2 = vec![0u8; w * h];
        let right_origin = world_from_depth_optical.compose(&depth_from_ir2());
        par_rows(&mut ir2, w, self.threads, |row0, band| {
            for (k, out) in band.iter_mut().enumerate() {
                let idx = row0 * w + k;
                let (u, v) = (k % w, row0 + k / w);
                let [disp, src_u] = right[idx];
                let mut hs = PixelHash::new(frame_seed, idx as u64, 5);
                if disp > 0.0 {
                    let src = ((src_u + 0.5) as usize).min(w - 1);
                    let s = &samples[v * w + src];
                    // The surface point at this right pixel, in the depth (left) frame.
                    let p = dk.deproject([u as f64, v as f64], fb / disp as f64) + Vec3::new(BASELINE_M, 0.0, 0.0);
                    *out = ir_pixel(s, Some(p), &mut hs);
                } else if disp == 0.0 {
                    *out = ir_pixel(&Sample::sky(), None, &mut hs);
                } else {
                    // Only the right imager sees this: cast its own ray.
                    let dc = dk.deproject([u as f64, v as f64], 1.0).normalized();
                    let d = mat_vec(&m, [dc.x as f32, dc.y as f32, dc.z as f32]);
                    let (s, p) = match scene.raycast(right_origin.translation, d, RAY_RANGE_M) {
                        Some(hit) => {
                            let z = hit.distance * dc.z;
                            let s = Sample::from_hit(&hit, d, z, &light);
                            (s, Some(dk.deproject([u as f64, v as f64], z) + Vec3::new(BASELINE_M, 0.0, 0.0)))
                        }
                        None => (Sample::sky(), None),
                    };
                    *out = ir_pixel(&s, p, &mut hs);
                }
            }
        });

        timing.infrared_ms = lap(&mut since);
        // 5. Colour.
        let color = self.render_color(scene, world_from_depth_optical, &samples, frame_seed);
        timing.color_ms = lap(&mut since);
        self.last_timing = timing;

        D435Frames { t_s, depth_intrinsics: self.depth_k, color_intrinsics: self.color_k, depth, color, ir1, ir2 }
    }

    fn render_color(&self, scene: &Vineyard, world_from_depth: &Pose, samples: &[Sample], frame_seed: u64) -> Vec<u8> {
        let (dk, ck) = (self.depth_k, self.color_k);
        let (w, h) = (dk.width as usize, dk.height as usize);
        let (cw, ch) = (ck.width as usize, ck.height as usize);
        let t = Vec3::from_array(COLOR_IN_DEPTH_M);
        const EMPTY: u32 = u32::MAX;
        const SKY: u32 = u32::MAX - 1;
        let mut zbuf = vec![f32::INFINITY; cw * ch];
        let mut src = vec![EMPTY; cw * ch];
        let sx = ck.fx / dk.fx;
        let sy = ck.fy / dk.fy;
        for v in 0..h {
            for u in 0..w {
                let idx = v * w + u;
                let s = &samples[idx];
                let (pc, half_x, half_y, zc) = if s.is_hit() {
                    let p = dk.deproject([u as f64, v as f64], s.z as f64) - t;
                    let Some(pc) = ck.project(p) else { continue };
                    let ratio = s.z as f64 / p.z;
                    (pc, 0.5 * sx * ratio, 0.5 * sy * ratio, p.z as f32)
                } else {
                    // Same orientation: the sky direction maps by the intrinsics alone.
                    let Some(pc) = ck.project(dk.deproject([u as f64, v as f64], 1.0)) else { continue };
                    (pc, 0.5 * sx, 0.5 * sy, f32::INFINITY)
                };
                let x0 = fceil(pc[0] - half_x).max(0.0) as isize;
                let x1 = (fceil(pc[0] + half_x) as isize - 1).min(cw as isize - 1);
                let y0 = fceil(pc[1] - half_y).max(0.0) as isize;
                let y1 = (fceil(pc[1] + half_y) as isize - 1).min(ch as isize - 1);
                for y in y0..=y1 {
                    for x in x0..=x1 {
                        let c = y as usize * cw + x as usize;
                        if s.is_hit() {
                            if zc < zbuf[c] {
                                zbuf[c] = zc;
                                src[c] = idx as u32;
                            }
                        } else if src[c] == EMPTY {
                            src[c] = SKY;
                        }
                    }
                }
            }
        }
        // One- and two-pixel holes between splats (disocclusions, rounding): the farther
        // neighbour in the row fills them; larger holes get a ray of their own below.
        for row in 0..ch {
            let (zr, sr) = (&zbuf[row * cw..(row + 1) * cw], &mut src[row * cw..(row + 1) * cw]);
            let mut x = 1;
            while x + 1 < cw {
                if sr[x] == EMPTY && sr[x - 1] != EMPTY {
                    let mut e = x;
                    while e < cw && sr[e] == EMPTY && e - x < 3 {
                        e += 1;
                    }
                    if e < cw && e - x <= 2 && sr[e] != EMPTY {
                        let fill = if zr[x - 1] >= zr[e] { sr[x - 1] } else { sr[e] };
                        for v in &mut sr[x..e] {
                            *v = fill;
                        }
                    }
                    x = e;
                } else {
                    x += 1;
                }
            }
        }
        let light = scene.lighting;
        let m = world_from_depth.rotation.to_matrix();
        let origin = world_from_depth.transform_point(t);
        let srgb_lut: Vec<u8> = (0..SRGB_LUT_SIZE)
            .map(|i| (srgb_encode(i as f64 / (SRGB_LUT_SIZE - 1) as f64) * 255.0).round() as u8)
            .collect();
        let srgb_lut = &srgb_lut;
        let mut rgb = vec![0u8; cw * ch * 3];
        par_rows(&mut rgb, cw * 3, self.threads, |row0, band| {
            for (k, px) in band.chunks_mut(3).enumerate() {
                let c = row0 * cw + k;
                let (u, v) = (k % cw, row0 + k / cw);
                let ray = || {
                    let dir_cam = ck.deproject([u as f64, v as f64], 1.0).normalized();
                    (dir_cam, mat_vec(&m, [dir_cam.x as f32, dir_cam.y as f32, dir_cam.z as f32]))
                };
                let lin = match src[c] {
                    SKY => sky_rgb(ray().1),
                    EMPTY => {
                        let (dir_cam, d) = ray();
                        match scene.raycast(origin, d, RAY_RANGE_M) {
                            Some(hit) => shade_rgb(&Sample::from_hit(&hit, d, hit.distance * dir_cam.z, &light), &light),
                            None => sky_rgb(d),
                        }
                    }
                    i => shade_rgb(&samples[i as usize], &light),
                };
                let mut hs = PixelHash::new(frame_seed, c as u64, 6);
                for ch_i in 0..3 {
                    // Exposure, then shot + read noise in the linear domain, sRGB encoding.
                    let e = lin[ch_i] * COLOR_EXPOSURE;
                    let noisy = e + (0.0006 * e.max(0.0) + 0.00002).sqrt() * hs.gauss();
                    px[ch_i] = srgb_lut[(noisy.clamp(0.0, 1.0) * (SRGB_LUT_SIZE - 1) as f64) as usize];
                }
            }
        });
        rgb
    }
}

const COLOR_EXPOSURE: f64 = 0.95;
/// Linear-to-sRGB table size: 16k steps keep the darkest codes exact.
const SRGB_LUT_SIZE: usize = 16384;

fn shade_rgb(s: &Sample, light: &Lighting) -> [f64; 3] {
    if !s.is_hit() {
        return [0.0; 3];
    }
    let cs = s.cos_sun as f64;
    // Leaves pass light through: a backlit leaf glows at ~30% of its front-lit radiance.
    let direct = if cs > 0.0 {
        cs
    } else if s.kind == MaterialKind::Leaf.index() {
        -0.3 * cs
    } else {
        0.0
    };
    let e = light.sun_irradiance * direct * s.sun as f64 / 255.0
        + light.sky_irradiance * (s.sky as f64 / 255.0) * (0.55 + 0.45 * s.nz as f64);
    let detail = s.detail as f64 / 128.0;
    [
        s.albedo[0] as f64 / 255.0 * e * detail,
        s.albedo[1] as f64 / 255.0 * e * detail,
        s.albedo[2] as f64 / 255.0 * e * detail,
    ]
}

/// Clear-sky radiance in the colour camera's units, brighter and paler towards the horizon.
fn sky_rgb(d: Vec3) -> [f64; 3] {
    let e = d.z.clamp(0.0, 1.0).sqrt();
    [0.80 - 0.50 * e, 0.85 - 0.38 * e, 0.92 - 0.10 * e]
}

fn srgb_encode(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    }
}

/// Projector dot pattern: angular pitch of the pseudo-random dot lattice, rad (~3 px at
/// 848x480), and the angular radius of a dot (assumptions: the D435 pattern is a fixed
/// pseudo-random field of several thousand dots, no public map exists).
const DOT_PITCH_RAD: f64 = 0.0072;
const DOT_SIGMA_RAD: f64 = 0.0017;
/// Projector irradiance at 1 m relative to full sun (outdoors the pattern is weak beyond ~2 m).
const PROJECTOR_POWER: f64 = 0.5;
/// Auto-exposure stand-in: maps the typical sunlit scene to mid-grey on the Y8 scale.
const IR_GAIN: f64 = 420.0;

fn projector_dot(p_depth: Vec3) -> f64 {
    let q = p_depth - Vec3::from_array(PROJECTOR_IN_DEPTH_M);
    if q.z <= 0.0 {
        return 0.0;
    }
    let (ax, ay) = (q.x / q.z / DOT_PITCH_RAD, q.y / q.z / DOT_PITCH_RAD);
    let (cx, cy) = (ffloor(ax), ffloor(ay));
    let hsh = hash2(hash2(0xD07, cx as i64 as u64), cy as i64 as u64);
    if hsh & 0xFF > 190 {
        return 0.0; // ~25% of lattice cells are empty
    }
    let ox = 0.25 + 0.5 * ((hsh >> 8) & 0xFFFF) as f64 / 65535.0;
    let oy = 0.25 + 0.5 * ((hsh >> 24) & 0xFFFF) as f64 / 65535.0;
    let (dx, dy) = ((ax - cx - ox) * DOT_PITCH_RAD, (ay - cy - oy) * DOT_PITCH_RAD);
    (-(dx * dx + dy * dy) / (2.0 * DOT_SIGMA_RAD * DOT_SIGMA_RAD)).exp()
}

fn ir_pixel(s: &Sample, p_depth: Option<Vec3>, hs: &mut PixelHash) -> u8 {
    let value = if !s.is_hit() {
        // Daylight sky through the 850 nm pass filter.
        0.55
    } else {
        let refl = s.ir as f64 / 255.0;
        let cs = (s.cos_sun as f64).max(0.0);
        let ambient = refl * (0.7 * cs * s.sun as f64 / 255.0 + 0.35 * (s.sky as f64 / 255.0) * (0.55 + 0.45 * s.nz as f64));
        let proj = match p_depth {
            Some(p) => {
                let r2 = p.dot(p).max(0.04);
                PROJECTOR_POWER * refl * (s.cos_view as f64).max(0.0) * projector_dot(p) / r2
            }
            None => 0.0,
        };
        ambient * (s.detail as f64 / 128.0) + proj
    };
    let dn = value * IR_GAIN;
    let noisy = dn + (1.0 + 0.02 * dn).sqrt() * hs.gauss();
    (noisy + 0.5).clamp(0.0, 255.0) as u8
}

/// Forward-warp one rectified row into the right imager: right pixel x sees left pixel
/// u = x + d(u). Neighbouring samples of one surface (disparity step < 1 px) cover the span
/// between their warped positions; the largest disparity (nearest surface) wins. Sky (no hit)
/// warps at disparity 0 and only fills pixels nothing else covers. -1 = no left sample.
fn warp_row_right(row: &[Sample], fb: f64, out: &mut [[f32; 2]]) {
    let w = row.len();
    out.fill([-1.0, 0.0]);
    let d = |s: &Sample| if s.is_hit() && s.z > 0.0 { fb / s.z as f64 } else { 0.0 };
    let put = |x: isize, dd: f64, su: f64, out: &mut [[f32; 2]]| {
        if x >= 0 && (x as usize) < w && (dd as f32) > out[x as usize][0] {
            out[x as usize] = [dd as f32, su as f32];
        }
    };
    for u in 0..w {
        let s = &row[u];
        let du = d(s);
        if !s.is_hit() {
            put(u as isize, 0.0, u as f64, out);
            continue;
        }
        let xu = u as f64 - du;
        put(ffloor(xu + 0.5) as isize, du, u as f64, out);
        if u + 1 < w && row[u + 1].is_hit() {
            let dn = d(&row[u + 1]);
            if (dn - du).abs() < 1.0 {
                let xn = (u + 1) as f64 - dn;
                let (a, b) = if xn > xu { (xu, xn) } else { (xn, xu) };
                let mut x = fceil(a);
                while x <= b {
                    let f = if (xn - xu).abs() > 1e-9 { (x - xu) / (xn - xu) } else { 0.0 };
                    put(x as isize, du + (dn - du) * f, u as f64 + f, out);
                    x += 1.0;
                }
            }
        }
    }
    // Holes of one or two pixels between covered pixels are disocclusions too narrow to be worth
    // a ray: take the farther (smaller-disparity) neighbour, as background shows there.
    let mut x = 1;
    while x + 1 < w {
        if out[x][0] < 0.0 && out[x - 1][0] >= 0.0 {
            let mut e = x;
            while e < w && out[e][0] < 0.0 && e - x < 3 {
                e += 1;
            }
            if e < w && e - x <= 2 && out[e][0] >= 0.0 {
                let fill = if out[x - 1][0] <= out[e][0] { out[x - 1] } else { out[e] };
                for o in &mut out[x..e] {
                    *o = fill;
                }
            }
            x = e;
        } else {
            x += 1;
        }
    }
}

/// floor / ceil by integer conversion: the baseline x86-64 target has no SSE4.1 `roundsd`, and
/// the libm calls cost more than the rest of a pixel's arithmetic. Valid for |x| < 2^62.
#[inline]
fn ffloor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}
#[inline]
fn fceil(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i < x {
        i + 1.0
    } else {
        i
    }
}

fn mat_vec(m: &[[f64; 3]; 3], r: [f32; 3]) -> Vec3 {
    let (x, y, z) = (r[0] as f64, r[1] as f64, r[2] as f64);
    Vec3::new(
        m[0][0] * x + m[0][1] * y + m[0][2] * z,
        m[1][0] * x + m[1][1] * y + m[1][2] * z,
        m[2][0] * x + m[2][1] * y + m[2][2] * z,
    )
}

/// Split `out` (rows of `row_len` items) into bands and run `f(first_row, band)` on up to
/// `threads` scoped threads.
fn par_rows<T: Send>(out: &mut [T], row_len: usize, threads: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let rows = out.len() / row_len.max(1);
    let threads = threads.max(1).min(rows.max(1));
    if threads == 1 {
        f(0, out);
        return;
    }
    let per = rows.div_ceil(threads) * row_len;
    std::thread::scope(|s| {
        for (i, band) in out.chunks_mut(per).enumerate() {
            let f = &f;
            s.spawn(move || f(i * per / row_len, band));
        }
    });
}

fn hash2(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(29) ^ 0x632B_E59B_D9B4_E019;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Counter-based random numbers for one pixel of one stream: independent of evaluation order.
struct PixelHash {
    state: u64,
}

impl PixelHash {
    fn new(frame_seed: u64, pixel: u64, stream: u64) -> Self {
        PixelHash { state: hash2(hash2(frame_seed, stream), pixel) }
    }
    fn next(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        hash2(self.state, 0)
    }
    fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    /// Unit-variance, zero-mean approximately normal draw: Irwin-Hall sum of four 16-bit
    /// uniforms (tails cut at ±3.46σ). Cheap enough for several draws per pixel.
    fn gauss(&mut self) -> f64 {
        let x = self.next();
        let s = (x & 0xFFFF) + ((x >> 16) & 0xFFFF) + ((x >> 32) & 0xFFFF) + (x >> 48);
        (s as f64 / 65536.0 - 2.0) * 3f64.sqrt()
    }
}

/// Unit-variance Gaussian field correlated over `cell` pixels: Gaussian lattice values,
/// bilinearly interpolated and renormalised per pixel (sum of squared weights) so the marginal
/// variance is exactly 1 everywhere.
struct CorrelatedField {
    cell: usize,
    nx: usize,
    values: Vec<f32>,
}

impl CorrelatedField {
    fn new(w: usize, h: usize, cell: usize, seed: u64) -> Self {
        let nx = w / cell + 2;
        let ny = h / cell + 2;
        let values = (0..nx * ny).map(|i| PixelHash::new(seed, i as u64, 0).gauss() as f32).collect();
        CorrelatedField { cell, nx, values }
    }
    fn at(&self, u: usize, v: usize) -> f64 {
        let (i, j) = (u / self.cell, v / self.cell);
        let ax = (u % self.cell) as f64 / self.cell as f64;
        let ay = (v % self.cell) as f64 / self.cell as f64;
        let w = [(1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay];
        let g = |a: usize, b: usize| self.values[b * self.nx + a] as f64;
        let s = w[0] * g(i, j) + w[1] * g(i + 1, j) + w[2] * g(i, j + 1) + w[3] * g(i + 1, j + 1);
        s / (w.iter().map(|x| x * x).sum::<f64>()).sqrt()
    }
}

/// z with P(N(0,1) > z) = p (Acklam-style rational approximation is overkill here: bisection).
fn inverse_normal_tail(p: f64) -> f64 {
    if p <= 0.0 {
        return f64::INFINITY;
    }
    let tail = |z: f64| 0.5 * erfc(z / std::f64::consts::SQRT_2);
    let (mut lo, mut hi) = (-8.0, 8.0);
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        if tail(mid) > p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Complementary error function (Numerical Recipes erfcc, |error| < 1.2e-7).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t
        * (-z * z - 1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98 + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77)))))))))
            .exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::layout::VineyardLayout;

    /// A bare, perfectly flat field at z = 0 (no rows).
    fn flat_field() -> Vineyard {
        let mut l = VineyardLayout::paper_block(&mut Rng::new(1));
        l.rows = 0;
        l.relief.clear();
        l.slope_x = 0.0;
        l.slope_y = 0.0;
        Vineyard::new(&l, &mut Rng::new(1))
    }

    /// Optical frame looking straight down from `height` (optical x = world +x, y = world -y).
    fn looking_down(height: f64) -> Pose {
        Pose::new(Vec3::new(10.0, 0.0, height), Quat::from_axis_angle(Vec3::new(1.0, 0.0, 0.0), std::f64::consts::PI))
    }

    /// Optical frame at `p` looking horizontally along +x, pitched down by `pitch` rad.
    fn looking_along_x(p: Vec3, pitch: f64) -> Pose {
        // Optical (x right, y down, z forward) -> world (z fwd = +x, x right = -y, y down = -z).
        let base = Quat::from_euler(-std::f64::consts::FRAC_PI_2, 0.0, -std::f64::consts::FRAC_PI_2);
        let tilt = Quat::from_axis_angle(Vec3::new(1.0, 0.0, 0.0), -pitch);
        Pose::new(p, base * tilt)
    }

    #[test]
    fn intrinsics_match_the_d435_fields_of_view() {
        let full = D435Profile::full();
        let dk = full.depth_intrinsics();
        let ck = full.color_intrinsics();
        assert!((dk.hfov_deg() - 90.0).abs() < 1.0, "depth hfov {}", dk.hfov_deg());
        assert!((dk.vfov_deg() - 59.0).abs() < 1.0, "depth vfov {}", dk.vfov_deg());
        assert!((ck.hfov_deg() - 69.5).abs() < 1.0, "colour hfov {}", ck.hfov_deg());
        assert!((ck.vfov_deg() - 43.0).abs() < 1.5, "colour vfov {}", ck.vfov_deg());
        let small = D435Profile::small().depth_intrinsics();
        assert!((small.fx - 212.1).abs() < 0.1);
        assert!((full.min_z_m() - 0.168).abs() < 0.002);
    }

    #[test]
    fn project_deproject_round_trip_with_and_without_distortion() {
        let mut k = D435Profile::full().color_intrinsics();
        let mut r = Rng::new(3);
        for coeffs in [[0.0; 5], [0.12, -0.25, 0.001, -0.0015, 0.1]] {
            k.coeffs = coeffs;
            for _ in 0..500 {
                let px = [r.range(0.0, 847.0), r.range(0.0, 479.0)];
                let z = r.range(0.2, 10.0);
                let p = k.deproject(px, z);
                assert!((p.z - z).abs() < 1e-12);
                let back = k.project(p).unwrap();
                assert!((back[0] - px[0]).abs() < 1e-6 && (back[1] - px[1]).abs() < 1e-6, "{px:?} -> {back:?}");
            }
        }
        assert!(k.project(Vec3::new(0.0, 0.0, -1.0)).is_none());
    }

    fn depth_error_stats(scene: &Vineyard, height: f64, frames: usize) -> (f64, f64, usize) {
        let mut sim = D435Sim::new(D435Profile::full(), &mut Rng::new(5));
        sim.errors.blob_dropout = 0.0;
        let (mut s, mut s2, mut n) = (0.0, 0.0, 0usize);
        for f in 0..frames {
            let fr = sim.render(scene, &looking_down(height), f as f64 / 30.0);
            let w = fr.depth_intrinsics.width as usize;
            for (i, &d) in fr.depth.iter().enumerate() {
                // Central region, away from the left border band.
                let (u, v) = (i % w, i / w);
                if d == 0 || !(100..748).contains(&u) || !(60..420).contains(&v) {
                    continue;
                }
                let e = d as f64 * DEPTH_SCALE_M - height;
                s += e;
                s2 += e * e;
                n += 1;
            }
        }
        let mean = s / n as f64;
        (mean, (s2 / n as f64 - mean * mean).sqrt(), n)
    }

    #[test]
    fn flat_ground_depth_matches_the_plane_within_the_noise_model() {
        let scene = flat_field();
        let model = DepthErrorModel::d435();
        let fx = D435Profile::full().depth_intrinsics().fx;
        for height in [1.0, 3.0] {
            let (mean, std, n) = depth_error_stats(&scene, height, 2);
            let expected = model.depth_rms_m(height, fx);
            eprintln!("flat ground at {height} m: depth error std {std:.5} m (model {expected:.5}), mean {mean:.5}, {n} px");
            assert!(n > 200_000, "only {n} valid pixels at {height} m");
            assert!((std / expected - 1.0).abs() < 0.3, "at {height} m: std {std} vs model {expected}");
            // Unbiased to well within one sigma (second-order bias of 1/d is tiny here).
            assert!(mean.abs() < 0.2 * expected + 0.0006, "at {height} m: mean error {mean}");
        }
    }

    #[test]
    fn no_depth_below_min_z_and_fill_beyond_it() {
        let scene = flat_field();
        let mut sim = D435Sim::new(D435Profile::full(), &mut Rng::new(6));
        let min_z_mm = (D435Profile::full().min_z_m() / DEPTH_SCALE_M) as u16;
        let too_close = sim.render(&scene, &looking_down(0.12), 0.0);
        assert!(too_close.depth.iter().all(|&d| d == 0));
        let close = sim.render(&scene, &looking_down(0.25), 0.0);
        let valid: Vec<u16> = close.depth.iter().copied().filter(|&d| d != 0).collect();
        assert!(valid.len() > close.depth.len() / 2, "only {} valid", valid.len());
        assert!(valid.iter().all(|&d| d >= min_z_mm));
    }

    #[test]
    fn ir_right_is_ir_left_shifted_by_the_disparity() {
        let scene = flat_field();
        let mut sim = D435Sim::new(D435Profile::full(), &mut Rng::new(7));
        let fx = sim.depth_intrinsics().fx;
        // A 12-pixel disparity.
        let z = fx * BASELINE_M / 12.0;
        let fr = sim.render(&scene, &looking_down(z), 0.0);
        let w = 848;
        let score = |shift: usize| {
            let mut sad = 0.0;
            let mut n = 0.0;
            for v in (40..440).step_by(2) {
                for u in 100..700 {
                    sad += (fr.ir2[v * w + u] as f64 - fr.ir1[v * w + u + shift] as f64).abs();
                    n += 1.0;
                }
            }
            sad / n
        };
        let scores: Vec<f64> = (0..30).map(score).collect();
        let best = (0..30).min_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap();
        assert_eq!(best, 12, "scores {scores:?}");
        // The match is good (noise-level residual), and clearly better than nearby shifts.
        assert!(scores[12] < 0.6 * scores[10].min(scores[14]), "{scores:?}");
        // The left border band (no right-image counterpart) has no depth.
        assert!((0..480).all(|v| (0..11).all(|u| fr.depth[v * w + u] == 0)));
    }

    #[test]
    fn view_along_a_row_sees_canopy_and_ground() {
        let mut rng = Rng::new(21);
        let layout = VineyardLayout::paper_block(&mut rng);
        let scene = Vineyard::new(&layout, &mut rng);
        let mut sim = D435Sim::new(D435Profile::small(), &mut rng);
        let y = 0.5 * layout.row_spacing;
        let x = 20.0;
        let pose = looking_along_x(Vec3::new(x, y, layout.ground_height(x, y) + 0.9), 0.25);
        let fr = sim.render(&scene, &pose, 1.0);
        let (mut green, mut brown, mut n) = (0, 0, 0);
        for px in fr.color.chunks(3) {
            let (r, g, b) = (px[0] as i32, px[1] as i32, px[2] as i32);
            n += 1;
            if g > r + 8 && g > b + 15 {
                green += 1;
            } else if r > b + 15 && r >= g - 5 {
                brown += 1;
            }
        }
        let (gs, bs) = (green as f64 / n as f64, brown as f64 / n as f64);
        assert!(gs > 0.1 && gs < 0.7, "green share {gs}");
        assert!(bs > 0.15 && bs < 0.8, "brown share {bs}");
        // Depth is mostly valid on such a view (D435 fill rate outdoors is high on vegetation).
        let fill = fr.depth.iter().filter(|&&d| d != 0).count() as f64 / fr.depth.len() as f64;
        assert!(fill > 0.6 && fill < 0.99, "fill {fill}");
    }

    #[test]
    fn occlusion_shadow_lies_left_of_a_foreground_post() {
        // Look across the row at a post: left of its silhouette, the background the right
        // imager cannot see has no depth; right of it, depth is valid.
        let mut rng = Rng::new(31);
        let mut layout = VineyardLayout::paper_block(&mut rng);
        layout.rows = 1;
        layout.row_length = 12.0;
        layout.canopy_width = 0.0; // no leaves: only posts, trunks, wires
        let scene = Vineyard::new(&layout, &mut rng);
        let mut sim = D435Sim::new(D435Profile::full(), &mut rng);
        sim.errors = DepthErrorModel::ideal();
        // Camera at y = -1, 1.7 m up, looking along +y and 0.3 rad down at the post at x = 6:
        // the centre row crosses the post between the wires, then meets the ground ~5 m away.
        let base = Quat::from_euler(-std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let tilt = Quat::from_axis_angle(Vec3::new(1.0, 0.0, 0.0), -0.3);
        let pose = Pose::new(Vec3::new(6.0, -1.0, layout.ground_height(6.0, -1.0) + 1.7), base * tilt);
        let truth = sim.truth_depth(&scene, &pose);
        let fr = sim.render(&scene, &pose, 0.0);
        let w = 848;
        let v = 240;
        let row: Vec<f32> = truth[v * w..(v + 1) * w].to_vec();
        // The post's silhouette: the nearest run of pixels around the centre column.
        let post: Vec<usize> = (0..w).filter(|&u| row[u] > 0.0 && row[u] < 1.2).collect();
        assert!(!post.is_empty(), "post not in view");
        let (left, right) = (*post.first().unwrap(), *post.last().unwrap());
        let fb = sim.depth_intrinsics().fx * BASELINE_M;
        let bg = row[left - 30];
        assert!(bg > 2.0, "background {bg}");
        let shadow = (fb / row[left] as f64 - fb / bg as f64) as usize;
        assert!(shadow >= 3, "shadow width {shadow}");
        for u in left - shadow + 1..left {
            assert_eq!(fr.depth[v * w + u], 0, "pixel {u} in the shadow has depth");
        }
        for u in right + 2..right + 10 {
            assert_ne!(fr.depth[v * w + u], 0, "pixel {u} right of the post has no depth");
        }
        for u in left..=right {
            let d = fr.depth[v * w + u] as f64 * DEPTH_SCALE_M;
            assert!((d - row[u] as f64).abs() < 0.002, "post depth {d} vs {}", row[u]);
        }
    }

    #[test]
    fn same_seed_same_frames_threads_do_not_matter() {
        let mut rng = Rng::new(41);
        let mut layout = VineyardLayout::paper_block(&mut rng);
        layout.rows = 2;
        layout.row_length = 20.0;
        let scene = Vineyard::new(&layout, &mut rng);
        let pose = looking_along_x(Vec3::new(5.0, 1.25, 1.0), 0.2);
        let mut a = D435Sim::new(D435Profile::small(), &mut Rng::new(9));
        let mut b = D435Sim::new(D435Profile::small(), &mut Rng::new(9));
        b.threads = 2;
        let fa = a.render(&scene, &pose, 0.5);
        let fb = b.render(&scene, &pose, 0.5);
        assert_eq!(fa, fb);
        let fc = a.render(&scene, &pose, 0.6);
        assert_ne!(fa.depth, fc.depth, "noise must change from frame to frame");
    }
}
