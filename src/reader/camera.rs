//! Camera geometry for the reader stage, from what a session records (manifest intrinsics and
//! `/tf_static` frames), independent of the simulator that rendered the images: pixel <-> ray
//! with the Brown-Conrady model librealsense reports, and the pose of any recorded frame in `sb`.

use crate::geom::{Pose, Vec3};
use crate::session::manifest::{Intrinsics, Manifest};

/// A pinhole camera with Brown-Conrady distortion `[k1, k2, p1, p2, k3]` (librealsense and
/// OpenCV order). D435 depth and IR streams are rectified and report zeros.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub ppx: f64,
    pub ppy: f64,
    pub coeffs: [f64; 5],
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CameraModelError {
    #[error("intrinsics {width}x{height}: focal lengths must be positive and finite (fx {fx}, fy {fy})")]
    BadFocal { width: u32, height: u32, fx: f64, fy: f64 },
    #[error("distortion model {model:?} with {n} coefficients is not supported (expected plumb_bob / brown_conrady with 5, or none)")]
    Distortion { model: String, n: usize },
    #[error("frame {frame} is not connected to {root} by the session's static transforms")]
    NoFrame { frame: String, root: String },
}

impl CameraModel {
    pub fn from_intrinsics(k: &Intrinsics) -> Result<CameraModel, CameraModelError> {
        if !(k.fx.is_finite() && k.fy.is_finite() && k.fx > 0.0 && k.fy > 0.0) {
            return Err(CameraModelError::BadFocal { width: k.width, height: k.height, fx: k.fx, fy: k.fy });
        }
        let mut coeffs = [0.0; 5];
        match (k.model.as_str(), k.coeffs.len()) {
            (_, 0) => {}
            ("plumb_bob" | "brown_conrady" | "inverse_brown_conrady" | "modified_brown_conrady", 5) => {
                coeffs.copy_from_slice(&k.coeffs)
            }
            _ if k.coeffs.iter().all(|c| *c == 0.0) => {}
            _ => return Err(CameraModelError::Distortion { model: k.model.clone(), n: k.coeffs.len() }),
        }
        Ok(CameraModel { width: k.width, height: k.height, fx: k.fx, fy: k.fy, ppx: k.ppx, ppy: k.ppy, coeffs })
    }

    pub fn is_rectified(&self) -> bool {
        self.coeffs == [0.0; 5]
    }

    /// Pixel coordinates (x right, y down, origin at the centre of the top-left pixel) of a
    /// point in the optical frame (z forward); `None` behind the camera.
    pub fn project(&self, p: Vec3) -> Option<[f64; 2]> {
        if p.z <= 0.0 || !p.z.is_finite() {
            return None;
        }
        let (x, y) = self.distort(p.x / p.z, p.y / p.z);
        Some([x * self.fx + self.ppx, y * self.fy + self.ppy])
    }

    /// The point at optical-axis depth `z` (metres) seen at `pixel`.
    pub fn deproject(&self, pixel: [f64; 2], z: f64) -> Vec3 {
        let (x, y) = self.undistort((pixel[0] - self.ppx) / self.fx, (pixel[1] - self.ppy) / self.fy);
        Vec3::new(x * z, y * z, z)
    }

    fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        if self.is_rectified() {
            return (x, y);
        }
        let [k1, k2, p1, p2, k3] = self.coeffs;
        let r2 = x * x + y * y;
        let f = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        (x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x), y * f + 2.0 * p2 * x * y + p1 * (r2 + 2.0 * y * y))
    }

    /// Inverts [`Self::distort`] by fixed-point iteration (as librealsense does; converges for
    /// the mild distortion of real lenses).
    fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        if self.is_rectified() {
            return (xd, yd);
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let (fx, fy) = self.distort(x, y);
            x += xd - fx;
            y += yd - fy;
        }
        (x, y)
    }
}

/// The pose of `frame` in `root` (`T_root-frame`), chaining the session's static transforms
/// (`manifest.frames`, the `/tf_static` tree). `frame == root` is the identity.
pub fn frame_pose(manifest: &Manifest, frame: &str, root: &str) -> Result<Pose, CameraModelError> {
    let mut pose = Pose::IDENTITY;
    let mut current = frame.to_string();
    // A tree has at most as many edges as transforms; more steps mean a cycle.
    for _ in 0..=manifest.frames.len() {
        if current == root {
            return Ok(pose);
        }
        let Some(t) = manifest.frames.iter().find(|t| t.child == current) else { break };
        pose = t.pose.compose(&pose);
        current = t.parent.clone();
    }
    Err(CameraModelError::NoFrame { frame: frame.into(), root: root.into() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Quat;
    use crate::session::ros2::encode::StaticTransform;

    fn intrinsics(coeffs: Vec<f64>) -> Intrinsics {
        Intrinsics { width: 848, height: 480, fx: 424.2, fy: 424.2, ppx: 423.4, ppy: 240.6, model: "plumb_bob".into(), coeffs }
    }

    #[test]
    fn project_inverts_deproject_with_and_without_distortion() {
        for coeffs in [vec![], vec![0.0; 5], vec![0.12, -0.25, 0.001, -0.0007, 0.1]] {
            let m = CameraModel::from_intrinsics(&intrinsics(coeffs)).unwrap();
            for px in [[0.0, 0.0], [423.4, 240.6], [847.0, 479.0], [100.5, 300.25]] {
                let p = m.deproject(px, 2.5);
                assert!((p.z - 2.5).abs() < 1e-12);
                let back = m.project(p).unwrap();
                assert!((back[0] - px[0]).abs() < 1e-6 && (back[1] - px[1]).abs() < 1e-6, "{px:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn principal_point_is_on_the_optical_axis() {
        let m = CameraModel::from_intrinsics(&intrinsics(vec![])).unwrap();
        let p = m.deproject([423.4, 240.6], 1.0);
        assert_eq!((p.x, p.y), (0.0, 0.0));
        assert!(m.project(Vec3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn bad_intrinsics_are_refused() {
        let mut k = intrinsics(vec![]);
        k.fx = 0.0;
        assert!(matches!(CameraModel::from_intrinsics(&k), Err(CameraModelError::BadFocal { .. })));
        let k = Intrinsics { model: "equidistant".into(), coeffs: vec![0.1, 0.2, 0.3, 0.4], ..intrinsics(vec![]) };
        assert!(matches!(CameraModel::from_intrinsics(&k), Err(CameraModelError::Distortion { .. })));
    }

    #[test]
    fn frame_pose_chains_static_transforms_to_the_root() {
        let link = Pose::new(Vec3::new(0.3, 0.0, 0.5), Quat::from_euler(0.0, 0.4, 0.0));
        let optical = Pose::new(Vec3::new(0.0, 0.015, 0.0), Quat::from_euler(-1.0, 0.0, -1.5));
        let manifest = Manifest {
            frames: vec![
                StaticTransform { parent: "sb".into(), child: "cam_link".into(), pose: link },
                StaticTransform { parent: "cam_link".into(), child: "cam_depth_optical_frame".into(), pose: optical },
            ],
            ..Manifest::default()
        };
        let p = frame_pose(&manifest, "cam_depth_optical_frame", "sb").unwrap();
        let x = Vec3::new(0.1, -0.2, 2.0);
        let want = link.transform_point(optical.transform_point(x));
        assert!((p.transform_point(x) - want).norm() < 1e-12);
        assert_eq!(frame_pose(&manifest, "sb", "sb").unwrap(), Pose::IDENTITY);
        assert!(frame_pose(&manifest, "nowhere", "sb").is_err());
    }
}
