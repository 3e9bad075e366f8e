//! Serial chains: FK and geometric Jacobian.

use nalgebra::{Isometry3, Matrix6xX, Unit, Vector3};

use super::RobotError;
use super::model::joint_motion;

/// Motion type of a joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the axis (URDF revolute or continuous), radians.
    Revolute,
    /// Translation along the axis, metres.
    Prismatic,
    /// No motion.
    Fixed,
}

/// One actuated joint of a chain.
#[derive(Debug, Clone)]
pub struct ChainJoint {
    /// Joint name.
    pub name: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// Constant transform from the previous joint's moving frame (or the
    /// chain base) to this joint's frame at zero value.
    pub prev_from_joint: Isometry3<f64>,
    /// Axis in the joint frame.
    pub axis: Unit<Vector3<f64>>,
    /// Lower limit (radians / metres).
    pub lower: f64,
    /// Upper limit (radians / metres).
    pub upper: f64,
    /// Velocity limit (rad/s or m/s, +inf when unknown).
    pub velocity: f64,
    /// Index of this joint in the model's joint vector.
    pub model_variable: usize,
}

/// A serial chain from a base link to a tip link with its actuated joints.
/// Joint vectors are ordered base → tip. FK gives `base_from_tip`.
#[derive(Debug, Clone)]
pub struct Chain {
    /// Base link name.
    pub base_link: String,
    /// Tip link name.
    pub tip_link: String,
    /// Actuated joints, base to tip.
    pub joints: Vec<ChainJoint>,
    /// Constant transform from the last joint's frame to the tip.
    pub last_from_tip: Isometry3<f64>,
}

impl Chain {
    pub(crate) fn new(
        base_link: String,
        tip_link: String,
        joints: Vec<ChainJoint>,
        last_from_tip: Isometry3<f64>,
    ) -> Self {
        Self {
            base_link,
            tip_link,
            joints,
            last_from_tip,
        }
    }

    /// Number of actuated joints.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// Lower and upper limits, in joint order.
    pub fn limits(&self) -> (Vec<f64>, Vec<f64>) {
        (
            self.joints.iter().map(|j| j.lower).collect(),
            self.joints.iter().map(|j| j.upper).collect(),
        )
    }

    fn check_len(&self, q: &[f64]) -> Result<(), RobotError> {
        if q.len() != self.dof() {
            return Err(RobotError::JointCount {
                what: "chain joint vector",
                expected: self.dof(),
                got: q.len(),
            });
        }
        Ok(())
    }

    /// `base_from_tip` at joint values `q` (radians / metres).
    pub fn fk(&self, q: &[f64]) -> Result<Isometry3<f64>, RobotError> {
        self.check_len(q)?;
        Ok(self.fk_unchecked(q))
    }

    /// `base_from_tip` without the length check (`q.len()` must equal [`Self::dof`]).
    #[inline]
    pub(crate) fn fk_unchecked(&self, q: &[f64]) -> Isometry3<f64> {
        let mut acc = Isometry3::identity();
        for (j, v) in self.joints.iter().zip(q) {
            acc = acc * j.prev_from_joint * joint_motion(j.kind, &j.axis, *v);
        }
        acc * self.last_from_tip
    }

    /// Checks `q` is finite and within limits (with `tol`).
    pub fn check_limits(&self, q: &[f64], tol: f64) -> Result<(), RobotError> {
        self.check_len(q)?;
        for (j, v) in self.joints.iter().zip(q) {
            if !v.is_finite() || *v < j.lower - tol || *v > j.upper + tol {
                return Err(RobotError::JointLimit {
                    joint: j.name.clone(),
                    value: *v,
                    lower: j.lower,
                    upper: j.upper,
                });
            }
        }
        Ok(())
    }

    /// `base_from_tip` and the geometric Jacobian at `q`, in the base frame:
    /// rows 0..3 the linear velocity of the tip origin, rows 3..6 the angular
    /// velocity, one column per joint (`[z × (p_tip − p_j); z]` for revolute,
    /// `[z; 0]` for prismatic).
    pub fn fk_jacobian(&self, q: &[f64]) -> Result<(Isometry3<f64>, Matrix6xX<f64>), RobotError> {
        self.check_len(q)?;
        let mut jac = Matrix6xX::zeros(self.dof());
        let tip = self.fk_jacobian_into(q, &mut jac);
        Ok((tip, jac))
    }

    /// Like [`Self::fk_jacobian`], writing into a preallocated `6 x dof` matrix.
    pub(crate) fn fk_jacobian_into(&self, q: &[f64], jac: &mut Matrix6xX<f64>) -> Isometry3<f64> {
        let mut acc = Isometry3::identity();
        let mut axes = [(Vector3::zeros(), Vector3::zeros()); 16];
        let n = self.dof();
        let mut heap = Vec::new();
        let store: &mut [(Vector3<f64>, Vector3<f64>)] = if n <= 16 {
            &mut axes[..n]
        } else {
            heap.resize(n, (Vector3::zeros(), Vector3::zeros()));
            &mut heap[..]
        };
        for ((j, v), slot) in self.joints.iter().zip(q).zip(store.iter_mut()) {
            acc *= j.prev_from_joint;
            *slot = (acc.rotation * j.axis.into_inner(), acc.translation.vector);
            acc *= joint_motion(j.kind, &j.axis, *v);
        }
        let tip = acc * self.last_from_tip;
        let p = tip.translation.vector;
        for (c, (j, (z, o))) in self.joints.iter().zip(store.iter()).enumerate() {
            let (lin, ang) = match j.kind {
                JointKind::Revolute => (z.cross(&(p - o)), *z),
                _ => (*z, Vector3::zeros()),
            };
            jac.fixed_view_mut::<3, 1>(0, c).copy_from(&lin);
            jac.fixed_view_mut::<3, 1>(3, c).copy_from(&ang);
        }
        tip
    }
}
