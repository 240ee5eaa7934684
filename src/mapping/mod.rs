//! Mapping (paper §4-5): the multi-view geo-referenced point cloud of a session, its
//! vegetation index and elevation renders, and the mesh and Gazebo model made from it.
//! Pipeline and formats: `docs/mapping.md`.

pub mod build;
pub mod cloud;
pub mod copc;
pub mod deproject;
pub mod io;
pub mod kdtree;
pub mod mesh;
pub mod mesh_export;
pub mod mesh_tiles;
pub mod render;
pub mod utm;
pub mod voxel;

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum MappingError {
    #[error("{session}: no camera {camera} with depth and colour streams", session = .session.display())]
    NoCamera { session: PathBuf, camera: String },
    #[error("camera {camera}: {reason}")]
    Calibration { camera: String, reason: String },
    #[error("{session}: {frames} depth frames gave no point in range (per camera: {detail})", session = .session.display())]
    NoPoints { session: PathBuf, frames: u64, detail: String },
    #[error("--range {min}..{max}: need 0 <= MIN < MAX, finite")]
    Range { min: f64, max: f64 },
    #[error("--voxel {voxel_m} m: the map needs about {need_gb:.1} GB more on {dir} ({voxels:.3e} voxels, {basis}) and {free_gb:.1} GB are free; use a larger --voxel, fewer frames (--every) or free space", dir = .dir.display())]
    DiskTooSmall { dir: PathBuf, voxel_m: f64, voxels: f64, need_gb: f64, free_gb: f64, basis: String },
    #[error("mesh: {0}")]
    Mesh(String),
    #[error(transparent)]
    Voxel(#[from] voxel::VoxelError),
    #[error(transparent)]
    Io(#[from] io::MapIoError),
    #[error(transparent)]
    Reader(#[from] crate::reader::session::ReaderError),
    #[error(transparent)]
    Poses(#[from] crate::reader::poses::PoseError),
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraModelError),
    #[error(transparent)]
    Frame(#[from] crate::reader::camera::FramePoseError),
}
