//! Depth frame -> coloured points in `w` (the paper's equations 4-6).
//!
//! A depth pixel (u, v) with value d is the point `z * (x(u,v), y(u,v), 1)` in the depth
//! optical frame, z = d * depth_scale and (x, y) the undistorted normalised ray (tabulated once
//! per camera). It goes to `w` through `T_w-sb(t_depth) T_sb-depth` and is coloured by
//! projecting it into the colour camera at the colour frame's own time,
//! `(T_w-sb(t_color) T_sb-color)^-1`, with the colour intrinsics: the alignment.

use rayon::prelude::*;

use crate::geom::{Pose, Vec3};
use crate::reader::camera::CameraModel;

/// Per-pixel normalised rays of a depth camera: (x/z, y/z) of each pixel, row-major.
#[derive(Debug, Clone)]
pub struct RayTable {
    pub width: u32,
    pub height: u32,
    rays: Vec<[f32; 2]>,
}

impl RayTable {
    pub fn new(model: &CameraModel) -> RayTable {
        let mut rays = Vec::with_capacity((model.width * model.height) as usize);
        for v in 0..model.height {
            for u in 0..model.width {
                let p = model.deproject([u as f64, v as f64], 1.0);
                rays.push([p.x as f32, p.y as f32]);
            }
        }
        RayTable { width: model.width, height: model.height, rays }
    }
}

/// A colour image to sample, with the camera it was taken with.
pub struct ColorView<'a> {
    pub model: &'a CameraModel,
    pub rgb: &'a [u8],
    pub step: usize,
}

/// What to keep of a depth frame.
#[derive(Debug, Clone, Copy)]
pub struct DepthFilter {
    pub depth_scale: f64,
    pub min_m: f64,
    pub max_m: f64,
    /// Use every `stride`-th pixel in both directions.
    pub stride: u32,
}

/// Rigid transform as a row-major matrix and translation (faster than quaternion rotation
/// per point).
#[derive(Debug, Clone, Copy)]
pub struct Affine {
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
}

impl Affine {
    pub fn from_pose(p: &Pose) -> Affine {
        Affine { r: p.rotation.to_matrix(), t: p.translation.to_array() }
    }
    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.r;
        [
            r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + self.t[0],
            r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + self.t[1],
            r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + self.t[2],
        ]
    }
}

/// Deprojects one Z16 frame (little-endian, `step` bytes a row) into `w`. Pixels with no
/// depth (0), outside the range, or (with colour) not seen by the colour camera are skipped.
/// Rows are spread over the rayon pool; output order is row order (deterministic).
#[allow(clippy::too_many_arguments)]
pub fn deproject_frame(
    rays: &RayTable,
    depth: &[u8],
    step: usize,
    filter: &DepthFilter,
    world_from_depth: &Pose,
    color: Option<(&ColorView<'_>, &Pose)>,
    out_points: &mut Vec<[f64; 3]>,
    out_rgb: &mut Vec<[u8; 3]>,
) {
    let w = Affine::from_pose(world_from_depth);
    // Colour camera from depth camera for this frame pair.
    let c = color.map(|(view, world_from_color)| (view, Affine::from_pose(&world_from_color.inverse().compose(world_from_depth))));
    let (lo, hi) = ((filter.min_m / filter.depth_scale).ceil().max(1.0), (filter.max_m / filter.depth_scale).floor());
    let stride = filter.stride.max(1) as usize;
    let rows: Vec<usize> = (0..rays.height as usize).step_by(stride).filter(|v| v * step + rays.width as usize * 2 <= depth.len()).collect();
    type Chunk = (Vec<[f64; 3]>, Vec<[u8; 3]>);
    let chunks: Vec<Chunk> = rows
        .par_chunks(16)
        .map(|vs| {
            let mut pts = Vec::new();
            let mut cols = Vec::new();
            for &v in vs {
                let row = &depth[v * step..];
                for u in (0..rays.width as usize).step_by(stride) {
                    let d = u16::from_le_bytes([row[2 * u], row[2 * u + 1]]) as f64;
                    if d < lo || d > hi {
                        continue;
                    }
                    let z = d * filter.depth_scale;
                    let [rx, ry] = rays.rays[v * rays.width as usize + u];
                    let p = [rx as f64 * z, ry as f64 * z, z];
                    let rgb = match &c {
                        Some((view, cam_from_depth)) => match sample_color(view, cam_from_depth.apply(p)) {
                            Some(rgb) => rgb,
                            None => continue,
                        },
                        None => [255, 255, 255],
                    };
                    pts.push(w.apply(p));
                    cols.push(rgb);
                }
            }
            (pts, cols)
        })
        .collect();
    for (p, c) in chunks {
        out_points.extend_from_slice(&p);
        out_rgb.extend_from_slice(&c);
    }
}

#[inline]
fn sample_color(view: &ColorView<'_>, p: [f64; 3]) -> Option<[u8; 3]> {
    let px = view.model.project(Vec3::new(p[0], p[1], p[2]))?;
    let (u, v) = (px[0].round(), px[1].round());
    if !(u >= 0.0 && v >= 0.0 && u < view.model.width as f64 && v < view.model.height as f64) {
        return None;
    }
    let i = v as usize * view.step + 3 * u as usize;
    let s = view.rgb.get(i..i + 3)?;
    Some([s[0], s[1], s[2]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Quat;
    use crate::session::manifest::Intrinsics;

    fn model(coeffs: Vec<f64>) -> CameraModel {
        CameraModel::from_intrinsics(&Intrinsics { width: 160, height: 120, fx: 80.0, fy: 81.0, ppx: 79.5, ppy: 60.2, model: "plumb_bob".into(), coeffs }).unwrap()
    }

    /// The camera looks at a plane; the depth image is rendered analytically, the points must
    /// come back on the plane in `w` for any camera pose.
    #[test]
    fn a_plane_at_a_known_pose_gives_points_on_that_plane() {
        for coeffs in [vec![], vec![0.05, -0.02, 0.001, 0.0005, 0.0]] {
            let m = model(coeffs);
            let rays = RayTable::new(&m);
            let world_from_cam = Pose::new(Vec3::new(3.0, -2.0, 1.5), Quat::from_euler(-1.9, 0.2, 0.7));
            // Plane n.x = d in the camera frame.
            let n = Vec3::new(0.1, -0.2, 1.0).normalized();
            let d = 2.0;
            let mut depth = vec![0u8; 160 * 120 * 2];
            for v in 0..120 {
                for u in 0..160 {
                    let r = m.deproject([u as f64, v as f64], 1.0);
                    let z = d / n.dot(r);
                    let q = (z / 0.001).round() as u16;
                    depth[(v * 160 + u) * 2..][..2].copy_from_slice(&q.to_le_bytes());
                }
            }
            let filter = DepthFilter { depth_scale: 0.001, min_m: 0.1, max_m: 10.0, stride: 1 };
            let (mut pts, mut cols) = (Vec::new(), Vec::new());
            deproject_frame(&rays, &depth, 320, &filter, &world_from_cam, None, &mut pts, &mut cols);
            assert_eq!(pts.len(), 160 * 120);
            let n_w = world_from_cam.rotation.rotate(n);
            let d_w = d + n_w.dot(world_from_cam.translation);
            for p in &pts {
                let dist = n_w.dot(Vec3::from_array(*p)) - d_w;
                // Depth quantised to 1 mm.
                assert!(dist.abs() < 0.0006, "{dist}");
            }
        }
    }

    #[test]
    fn colour_comes_from_the_pixel_the_point_projects_to_and_range_filters() {
        let m = model(vec![]);
        let rays = RayTable::new(&m);
        // Colour camera 5 cm to the right of the depth camera, same orientation; each colour
        // pixel encodes its own coordinates.
        let world_from_depth = Pose::new(Vec3::new(1.0, 2.0, 3.0), Quat::from_euler(0.3, -0.1, 1.0));
        let world_from_color = world_from_depth.compose(&Pose::new(Vec3::new(0.05, 0.0, 0.0), Quat::IDENTITY));
        let rgb: Vec<u8> = (0..120).flat_map(|v| (0..160).flat_map(move |u| [u as u8, v as u8, 7])).collect();
        let view = ColorView { model: &m, rgb: &rgb, step: 480 };
        let mut depth = vec![0u8; 160 * 120 * 2];
        for (i, px) in depth.chunks_mut(2).enumerate() {
            let z: u16 = if i % 3 == 0 { 1000 } else if i % 3 == 1 { 5000 } else { 0 };
            px.copy_from_slice(&z.to_le_bytes());
        }
        let filter = DepthFilter { depth_scale: 0.001, min_m: 0.3, max_m: 3.0, stride: 1 };
        let (mut pts, mut cols) = (Vec::new(), Vec::new());
        deproject_frame(&rays, &depth, 320, &filter, &world_from_depth, Some((&view, &world_from_color)), &mut pts, &mut cols);
        assert!(!pts.is_empty());
        let depth_from_world = world_from_depth.inverse();
        for (p, c) in pts.iter().zip(&cols) {
            let pd = depth_from_world.transform_point(Vec3::from_array(*p));
            assert!((pd.z - 1.0).abs() < 1e-9, "only the 1 m pixels are in range");
            // At 1 m the 5 cm baseline is a 4 px shift (fx 80).
            let px = m.project(pd).unwrap();
            assert_eq!(c[0] as f64, (px[0] - 4.0).round());
            assert_eq!(c[1] as f64, px[1].round());
        }
    }
}
