//! Robot models: URDF loading into a kinematic tree, forward kinematics of
//! every link, serial chains with geometric Jacobians, inverse kinematics
//! (closed-form for UR arms, damped least squares for any chain),
//! trajectory IK with continuity, visual geometry (primitives and STL / OBJ /
//! COLLADA meshes) and arm point clouds, and rigs (one or two arms on a
//! mobile base with cameras), loaded from `robots/*/rig.toml` or a user's
//! rig file, and self-contained copies of a user's rig for bundles.
//!
//! Frames: every link pose is `root_from_link` of its model; a chain's FK is
//! `base_from_tip` where `base` is the chain's first link.

mod chain;
mod cloud;
mod geometry;
mod ik;
mod model;
mod rig;
mod rig_cloud;
mod snapshot;

pub use chain::{Chain, ChainJoint, JointKind};
pub use cloud::{
    ArmCloudSampler, CLUSTER_M, DensityFalloff, LinkSamples, SampleCluster, is_closed_outward,
    sample_surface,
};
pub use geometry::{TriMesh, VisualShape, resolve_mesh_path};
pub use ik::{
    DlsIk, DlsParams, IkError, IkSolver, UrAnalyticIk, UrDhParams, solve_trajectory, wrap_to_pi,
};
pub use model::{Joint, Link, RobotModel, Visual};
pub use rig::{
    Arm, CameraAttach, Gripper, IkConfig, MountedCamera, Rig, builtin_rig, builtin_rig_names,
    load_rig,
};
pub use rig_cloud::RigCloudSampler;
pub use snapshot::{RigSnapshot, SNAPSHOT_DIR, SNAPSHOT_RIG};

use std::path::PathBuf;

/// Errors of robot loading and kinematics.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// A file could not be read.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        error: std::io::Error,
    },
    /// A URDF or rig file is malformed or inconsistent.
    #[error("{path}: {what}")]
    Description {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the link, joint or field.
        what: String,
    },
    /// A mesh referenced by a URDF could not be found or read.
    #[error("{urdf}: link {link}: mesh '{filename}': {what}")]
    Mesh {
        /// The URDF.
        urdf: PathBuf,
        /// The link whose visual references it.
        link: String,
        /// The filename as written in the URDF.
        filename: String,
        /// What went wrong (tried paths, parse error).
        what: String,
    },
    /// A link or joint name is unknown to the model.
    #[error("unknown {kind} '{name}' (model has: {known})")]
    UnknownName {
        /// "link" or "joint".
        kind: &'static str,
        /// The name asked for.
        name: String,
        /// The names the model has.
        known: String,
    },
    /// A joint vector has the wrong length.
    #[error("{what}: expected {expected} joint values, got {got}")]
    JointCount {
        /// What was given.
        what: &'static str,
        /// Expected count.
        expected: usize,
        /// Given count.
        got: usize,
    },
    /// A joint value is non-finite or outside its limits.
    #[error("joint {joint}: {value} is outside [{lower}, {upper}]")]
    JointLimit {
        /// Joint name.
        joint: String,
        /// Value given (radians or metres).
        value: f64,
        /// Lower limit.
        lower: f64,
        /// Upper limit.
        upper: f64,
    },
    /// An invalid parameter (density, width, …).
    #[error("invalid {name}: {why}")]
    InvalidArgument {
        /// Parameter name.
        name: &'static str,
        /// Why.
        why: String,
    },
}
