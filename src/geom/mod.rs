//! Geometry core: SE(3) helpers on nalgebra, the [`PointCloud`] type, plane
//! fitting, view-frustum culling, downsampling (voxel, uniform, farthest-point), nearest-neighbour
//! search, Chamfer distance and PLY input/output.
//!
//! Conventions: poses are `Isometry3<f64>` named `a_from_b` (maps coordinates
//! in frame `b` to frame `a`); points are `glam::Vec3` (`f32`, metres). A
//! cloud does not carry its frame: the variable holding it says it
//! (`cloud_cam`, `cloud_world`).

mod cloud;
mod frustum;
mod nn;
mod plane;
mod ply;
mod sample;
mod se3;

pub use cloud::{PointCloud, Rgb};
pub use frustum::ViewFrustum;
pub use nn::{ChamferStats, NearestNeighbors, ProximityGrid, chamfer, chamfer_against};
pub use plane::{Plane, PlaneFit, RansacParams, fit_plane_ransac};
pub use ply::{PlyFormat, read_ply, read_ply_mesh, write_ply};
pub(crate) use sample::{FAST_FLOOR_LIMIT, floor_i32, floor_i32_fast, voxel_cell};
pub use sample::{
    SAMPLE_PAD, VoxelDownsampler, farthest_point_indices, uniform_sample_exact,
    uniform_sample_order,
};
pub use se3::{
    affine_f32, iso_from_matrix4, iso_from_xyz_rpy, look_at, pose_error, rpy_from_rotation,
};

use std::path::PathBuf;

/// Errors of the geometry core.
#[derive(Debug, thiserror::Error)]
pub enum GeomError {
    /// A file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        error: std::io::Error,
    },
    /// A PLY file is malformed.
    #[error("{path}: PLY {what}")]
    Ply {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the header line, element or property.
        what: String,
    },
    /// Too few points (or too few inliers) for the requested operation.
    #[error("{what}: need at least {needed} points, got {got}")]
    TooFewPoints {
        /// The operation.
        what: &'static str,
        /// The minimum.
        needed: usize,
        /// What was given.
        got: usize,
    },
    /// A 4x4 matrix is not a rigid transform.
    #[error("matrix is not a rigid transform: {0}")]
    NotRigid(String),
    /// An argument is out of its valid range.
    #[error("invalid argument {name}: {why}")]
    InvalidArgument {
        /// The argument.
        name: &'static str,
        /// Why it is invalid.
        why: String,
    },
}
