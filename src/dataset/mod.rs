//! Dataset writers: the iDP3/DP3 zarr v2 replay buffer, the state/action
//! layout, and the generation report.
//!
//! State and action rows (float32), per arm in rig order (`arm`; or
//! `left`, `right`), in the augmented arm base frame (`base_from_ee`):
//!
//! | columns | meaning |
//! |---|---|
//! | 0..3 | TCP position x, y, z (metres) |
//! | 3..3+R | TCP orientation, `R` = 3 (`rotvec_home`, default), 6 (`rot6d`) or 4 (`quat`) |
//! | 3+R | gripper opening (metres) |
//!
//! `rotvec_home` is the rotation vector (axis × angle, radians) of
//! `R_home⁻¹ · R`, with `R_home` the TCP orientation at the arm's home
//! joints (a top-down gripper is near zero). It is one-to-one and
//! continuous for turns from home below π; generation keeps every written
//! orientation within [`crate::augment::ROTATION_SHELL_RAD`] (0.9 π) of
//! home, using a symmetric gripper's half turn where that turns the wrist
//! less, and rejects the rest (`rotation_shell`).
//! `rot6d` is the first two columns of the rotation matrix (Zhou et al.
//! 2019; continuous everywhere), `quat` is `x, y, z, w` of `R` with the
//! sign that puts it in the hemisphere of the home orientation
//! (`q · q_home ≥ 0`; it flips only where `rotvec_home` wraps). So one UR5e
//! arm gives 7 columns and the dual PiPER 14 with the default.
//! The state is the measured TCP at frame `t`; the action is the commanded
//! TCP (the next frame's) and the commanded gripper width.

pub mod demo;
pub mod digests;
pub mod from_bundles;
pub mod mcap;
pub mod merge;
pub mod preview;
pub mod report;
pub mod zarr;

use nalgebra::{Isometry3, UnitQuaternion};
use serde::{Deserialize, Serialize};

pub use demo::GeneratedDemo;
pub use zarr::{BloscReference, ZarrError, ZarrWriter, blosc_reference};

/// Rotation representation of state and action rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rotation {
    /// Rotation vector relative to the home TCP orientation (3 numbers).
    #[default]
    RotvecHome,
    /// First two rotation-matrix columns (6 numbers).
    Rot6d,
    /// Quaternion x, y, z, w in the hemisphere of the home orientation (4 numbers).
    Quat,
}

impl Rotation {
    /// Numbers per orientation.
    pub fn dims(&self) -> usize {
        match self {
            Rotation::RotvecHome => 3,
            Rotation::Rot6d => 6,
            Rotation::Quat => 4,
        }
    }

    /// The name [`Rotation::parse`] reads (`rotvec_home`, `rot6d`, `quat`).
    pub fn name(&self) -> &'static str {
        match self {
            Rotation::RotvecHome => "rotvec_home",
            Rotation::Rot6d => "rot6d",
            Rotation::Quat => "quat",
        }
    }

    /// Every representation, in the order of [`Rotation::parse`]'s names.
    pub const ALL: [Rotation; 3] = [Rotation::RotvecHome, Rotation::Rot6d, Rotation::Quat];

    /// The representation whose rows are `width` numbers wide for `arms`
    /// arms (position 3 + rotation + gripper 1 per arm), if exactly one is.
    pub fn of_row_width(width: usize, arms: usize) -> Option<Self> {
        let mut fits = Self::ALL
            .into_iter()
            .filter(|r| arms * (4 + r.dims()) == width);
        let first = fits.next();
        match fits.next() {
            None => first,
            Some(_) => None,
        }
    }

    /// Parses `rotvec_home`, `rot6d` or `quat`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "rotvec_home" => Some(Self::RotvecHome),
            "rot6d" => Some(Self::Rot6d),
            "quat" => Some(Self::Quat),
            _ => None,
        }
    }
}

/// The state/action row layout of a rig.
#[derive(Debug, Clone, PartialEq)]
pub struct StateLayout {
    /// Rotation representation.
    pub rotation: Rotation,
    /// Per arm the home TCP orientation `base_from_ee` rotation.
    pub home: Vec<UnitQuaternion<f64>>,
}

impl StateLayout {
    /// The rows of `rig` in `rotation`: every arm in rig order, homed at
    /// its home configuration's TCP orientation. The one constructor that
    /// generation (the dataset's rows), `policy run` and the deploy loop
    /// (the rows the policy sees) all use, so the two sides cannot differ.
    pub fn for_rig(rig: &crate::robot::Rig, rotation: Rotation) -> Self {
        Self {
            rotation,
            home: rig
                .arms
                .iter()
                .map(|a| a.home_base_from_ee().rotation)
                .collect(),
        }
    }

    /// Columns per row.
    pub fn dims(&self) -> usize {
        self.home.len() * (4 + self.rotation.dims())
    }

    /// Appends arm `k`'s columns for `base_from_ee` and `width`.
    pub fn push_arm(
        &self,
        k: usize,
        base_from_ee: &Isometry3<f64>,
        width: f64,
        out: &mut Vec<f32>,
    ) {
        let t = base_from_ee.translation.vector;
        out.extend_from_slice(&[t.x as f32, t.y as f32, t.z as f32]);
        let r = base_from_ee.rotation;
        match self.rotation {
            Rotation::RotvecHome => {
                let rel = self.home[k].inverse() * r;
                let v = rel.scaled_axis();
                out.extend_from_slice(&[v.x as f32, v.y as f32, v.z as f32]);
            }
            Rotation::Rot6d => {
                let m = r.to_rotation_matrix();
                let m = m.matrix();
                for c in 0..2 {
                    for row in 0..3 {
                        out.push(m[(row, c)] as f32);
                    }
                }
            }
            Rotation::Quat => {
                // the sign of the hemisphere around home: `q` and `-q` are one
                // orientation, and this choice flips only 180° from home
                // (where `w ≥ 0` flipped at every top-down grasp)
                let q = r.quaternion();
                let s = if q.dot(self.home[k].quaternion()) < 0.0 {
                    -1.0
                } else {
                    1.0
                };
                out.extend_from_slice(&[
                    (s * q.i) as f32,
                    (s * q.j) as f32,
                    (s * q.k) as f32,
                    (s * q.w) as f32,
                ]);
            }
        }
        out.push(width as f32);
    }

    /// Inverse of [`Self::push_arm`] for arm `k`: `(base_from_ee, width)` of a row slice.
    pub fn decode_arm(&self, k: usize, row: &[f32]) -> Option<(Isometry3<f64>, f64)> {
        let d = 4 + self.rotation.dims();
        let c = row.get(k * d..(k + 1) * d)?;
        let t = nalgebra::Translation3::new(c[0] as f64, c[1] as f64, c[2] as f64);
        let r = match self.rotation {
            Rotation::RotvecHome => {
                self.home[k]
                    * UnitQuaternion::from_scaled_axis(nalgebra::Vector3::new(
                        c[3] as f64,
                        c[4] as f64,
                        c[5] as f64,
                    ))
            }
            Rotation::Rot6d => {
                let a = nalgebra::Vector3::new(c[3] as f64, c[4] as f64, c[5] as f64).normalize();
                let b = nalgebra::Vector3::new(c[6] as f64, c[7] as f64, c[8] as f64);
                let b = (b - a * a.dot(&b)).normalize();
                let m = nalgebra::Matrix3::from_columns(&[a, b, a.cross(&b)]);
                // orthonormal by construction; `from_matrix` would iterate
                // from the identity and stay there for a half turn
                UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m))
            }
            Rotation::Quat => UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                c[6] as f64,
                c[3] as f64,
                c[4] as f64,
                c[5] as f64,
            )),
        };
        Some((Isometry3::from_parts(t, r), c[d - 1] as f64))
    }
}
