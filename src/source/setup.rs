//! `setup.toml` of a source bundle: robot, camera setup and calibration,
//! base pose, camera profile, rate.

use nalgebra::{Isometry3, Matrix4};
use serde::{Deserialize, Serialize};

use crate::camera::CameraProfile;
use crate::geom::iso_from_matrix4;

/// Exterior (fixed to the base) or wrist camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraSetup {
    /// Fixed to the mobile base; calibration `base_from_cam`.
    Exterior,
    /// On the wrist of `camera.arm`; calibration `ee_from_cam`.
    Wrist,
}

/// A 4x4 homogeneous matrix, row-major, as written in TOML.
pub type Matrix4Rows = [[f64; 4]; 4];

/// Rows of an isometry's matrix.
pub fn rows_from_iso(a_from_b: &Isometry3<f64>) -> Matrix4Rows {
    let m = a_from_b.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// The isometry of matrix rows (checked rigid, its translation within
/// [`super::bundle::MAX_POSE_M`]).
pub fn iso_from_rows(rows: &Matrix4Rows) -> Result<Isometry3<f64>, String> {
    let m = Matrix4::from_fn(|r, c| rows[r][c]);
    let max = super::bundle::MAX_POSE_M;
    if (0..3).any(|r| rows[r][3].abs() > max) {
        return Err(format!(
            "translation [{}, {}, {}] lies beyond {max} m: not a pose in a robot's workspace",
            rows[0][3], rows[1][3], rows[2][3]
        ));
    }
    iso_from_matrix4(&m).map_err(|e| e.to_string())
}

/// The camera of the recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    /// Rig camera name.
    pub name: String,
    /// Exterior or wrist.
    pub setup: CameraSetup,
    /// Arm the calibration refers to (the arm whose base or ee holds the camera).
    pub arm: String,
    /// Hand-eye calibration: `base_from_cam` (exterior) or `ee_from_cam` (wrist).
    pub calibration: Matrix4Rows,
    /// Intrinsics and depth range of the recorded stream.
    pub profile: CameraProfile,
}

/// Where the mobile base stood.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaseSection {
    /// `world_from_mobile_base`.
    pub world_from_mobile_base: Matrix4Rows,
    /// Lift position, metres.
    pub lift: f64,
}

/// The bundle's `setup.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Setup {
    /// Built-in rig name or a rig.toml path.
    pub robot: String,
    /// Task name, when recorded from a task.
    #[serde(default)]
    pub task: Option<String>,
    /// Frame rate, Hz.
    pub rate_hz: f64,
    /// Number of recordings of the same trajectory (1 to 3).
    pub replays: usize,
    /// The camera.
    pub camera: CameraSection,
    /// The base.
    pub base: BaseSection,
}
