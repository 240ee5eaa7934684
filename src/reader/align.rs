//! Registration of a depth image with a colour image of the same camera, from the session's
//! intrinsics and static transforms only (no librealsense): depth aligned to colour (each depth
//! pixel's footprint reprojected into the colour image, nearest surface kept by a z-buffer) and
//! colour aligned to depth (each depth pixel's colour, black where the colour camera does not see
//! that surface). Also the back-projection of a depth image to 3-D points.

use crate::geom::{Pose, Vec3};
use crate::reader::camera::CameraModel;

/// Two streams of one camera: depth and colour models and the pose of the depth optical frame
/// in the colour optical frame (`T_color-depth`).
#[derive(Debug, Clone, Copy)]
pub struct DepthColorRig {
    pub depth: CameraModel,
    pub color: CameraModel,
    pub color_from_depth: Pose,
}

/// Depth in metres per pixel of `model`'s image (row major); 0 = no depth.
pub type DepthMap = Vec<f32>;

impl DepthColorRig {
    /// Depth aligned to colour: for each colour pixel, the z (metres, along the colour camera's
    /// axis) of the nearest surface the depth image saw there; 0 where it saw none. Each depth
    /// pixel covers the colour pixels between the projections of its corners (so a colour image
    /// finer than the depth image has no holes), as librealsense's align does.
    pub fn depth_to_color(&self, depth_m: &[f32]) -> DepthMap {
        let (dw, dh) = (self.depth.width as usize, self.depth.height as usize);
        let (cw, ch) = (self.color.width as usize, self.color.height as usize);
        let mut out = vec![f32::INFINITY; cw * ch];
        for v in 0..dh {
            for u in 0..dw {
                let z = depth_m[v * dw + u];
                if z.is_nan() || z <= 0.0 {
                    continue;
                }
                let z = z as f64;
                let corner = |du: f64, dv: f64| {
                    let p = self.color_from_depth.transform_point(self.depth.deproject([u as f64 + du, v as f64 + dv], z));
                    self.color.project(p).map(|px| (px, p.z))
                };
                let (Some((a, za)), Some((b, zb))) = (corner(-0.5, -0.5), corner(0.5, 0.5)) else { continue };
                let zc = (0.5 * (za + zb)) as f32;
                let x0 = (a[0].min(b[0]) + 0.5).floor().max(0.0) as i64;
                let x1 = (a[0].max(b[0]) + 0.5).floor().min(cw as f64 - 1.0) as i64;
                let y0 = (a[1].min(b[1]) + 0.5).floor().max(0.0) as i64;
                let y1 = (a[1].max(b[1]) + 0.5).floor().min(ch as f64 - 1.0) as i64;
                for y in y0..=y1 {
                    for x in x0..=x1 {
                        let o = &mut out[y as usize * cw + x as usize];
                        if zc < *o {
                            *o = zc;
                        }
                    }
                }
            }
        }
        for z in &mut out {
            if !z.is_finite() {
                *z = 0.0;
            }
        }
        out
    }

    /// Colour aligned to depth: the RGB the colour camera saw at each depth pixel's surface point
    /// (nearest colour pixel), black where depth is missing, the point projects outside the
    /// colour image, or a nearer surface hides it from the colour camera (z-buffer from
    /// [`Self::depth_to_color`], `color_zbuffer`).
    pub fn color_to_depth(&self, depth_m: &[f32], color_rgb: &[u8], color_zbuffer: &[f32]) -> Vec<u8> {
        let (dw, dh) = (self.depth.width as usize, self.depth.height as usize);
        let cw = self.color.width as usize;
        let ch = self.color.height as usize;
        let mut out = vec![0u8; dw * dh * 3];
        for v in 0..dh {
            for u in 0..dw {
                let z = depth_m[v * dw + u];
                if z.is_nan() || z <= 0.0 {
                    continue;
                }
                let p = self.color_from_depth.transform_point(self.depth.deproject([u as f64, v as f64], z as f64));
                let Some(px) = self.color.project(p) else { continue };
                let (x, y) = ((px[0] + 0.5).floor(), (px[1] + 0.5).floor());
                if x < 0.0 || y < 0.0 || x >= cw as f64 || y >= ch as f64 {
                    continue;
                }
                let k = y as usize * cw + x as usize;
                // Occluded when the colour camera's nearest surface there is clearly nearer.
                let front = color_zbuffer[k] as f64;
                if front > 0.0 && p.z > front + (0.02f64).max(0.02 * front) {
                    continue;
                }
                out[(v * dw + u) * 3..][..3].copy_from_slice(&color_rgb[k * 3..][..3]);
            }
        }
        out
    }
}

/// The 3-D points (in the depth optical frame, metres) of every pixel with depth, in row-major
/// pixel order, with the pixel index.
pub fn depth_points(model: &CameraModel, depth_m: &[f32]) -> Vec<(usize, Vec3)> {
    let w = model.width as usize;
    depth_m
        .iter()
        .enumerate()
        .filter(|(_, z)| **z > 0.0)
        .map(|(i, z)| (i, model.deproject([(i % w) as f64, (i / w) as f64], *z as f64)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Quat;

    fn model(w: u32, h: u32, f: f64) -> CameraModel {
        CameraModel { width: w, height: h, fx: f, fy: f, ppx: (w as f64 - 1.0) / 2.0, ppy: (h as f64 - 1.0) / 2.0, coeffs: [0.0; 5] }
    }

    #[test]
    fn a_plane_aligns_to_the_same_plane_seen_from_the_colour_camera() {
        // Colour 15 mm to the right of depth, finer: a fronto-parallel plane at 2 m stays at 2 m,
        // every colour pixel inside the overlap gets depth (no holes).
        let rig = DepthColorRig {
            depth: model(80, 60, 60.0),
            color: model(160, 120, 120.0),
            color_from_depth: Pose::new(Vec3::new(-0.015, 0.0, 0.0), Quat::IDENTITY),
        };
        let depth = vec![2.0f32; 80 * 60];
        let aligned = rig.depth_to_color(&depth);
        let inner: Vec<f32> = (10..110).flat_map(|y| (10..150).map(move |x| (x, y))).map(|(x, y)| aligned[y * 160 + x]).collect();
        assert!(inner.iter().all(|z| (*z - 2.0).abs() < 1e-6), "holes or wrong depth");
        let rgb: Vec<u8> = (0..160 * 120).flat_map(|i| [(i % 160) as u8, (i / 160) as u8, 7]).collect();
        let back = rig.color_to_depth(&depth, &rgb, &aligned);
        // Depth pixel (40, 30) sees the point 2 m ahead; the colour camera sees it at x shifted by
        // -0.015 m * 120 / 2 m = -0.9 px from its principal point scaled by 2.
        let k = (30 * 80 + 40) * 3;
        let expect_x = ((40.0 - 39.5) * 2.0 + 79.5 - 0.9f64 + 0.5).floor() as u8;
        assert_eq!(back[k], expect_x);
        assert_eq!(back[k + 2], 7);
    }

    #[test]
    fn a_nearer_surface_hides_the_farther_one() {
        let rig = DepthColorRig { depth: model(40, 30, 30.0), color: model(40, 30, 30.0), color_from_depth: Pose::new(Vec3::new(-0.2, 0.0, 0.0), Quat::IDENTITY) };
        // A near box (1 m) in front of a wall (4 m): the wall just beside the box is occluded
        // for the colour camera 0.2 m to the side.
        let mut depth = vec![4.0f32; 40 * 30];
        for v in 10..20 {
            for u in 15..25 {
                depth[v * 40 + u] = 1.0;
            }
        }
        let z = rig.depth_to_color(&depth);
        let rgb = vec![255u8; 40 * 30 * 3];
        let c = rig.color_to_depth(&depth, &rgb, &z);
        // Box pixels are coloured. The colour camera 0.2 m to the right cannot see the wall just
        // left of the box (depth pixels 11-14 of this row, by similar triangles); further left
        // it can.
        assert_eq!(c[(15 * 40 + 20) * 3], 255);
        assert!((11..15).all(|u| c[(15 * 40 + u) * 3] == 0), "no occlusion shadow");
        assert!((4..9).all(|u| c[(15 * 40 + u) * 3] == 255), "visible wall left black");
        assert!(z.iter().any(|z| (*z - 1.0).abs() < 1e-6));
    }
}
