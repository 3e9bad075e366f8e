//! Where a camera is mounted.

use nalgebra::Isometry3;
/// A camera mount: fixed to the mobile base (exterior/head camera) or to the
/// end-effector (wrist camera).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CameraMount {
    /// Fixed on the mobile base: `base_from_cam` (hand-eye calibration).
    Exterior {
        /// Camera optical frame in the base frame.
        base_from_cam: Isometry3<f64>,
    },
    /// On the wrist: `ee_from_cam` (hand-eye calibration).
    Wrist {
        /// Camera optical frame in the end-effector (TCP) frame.
        ee_from_cam: Isometry3<f64>,
    },
}

impl CameraMount {
    /// `world_from_cam` for this mount, given where the base and the
    /// end-effector are: `world_from_base * base_from_cam` (exterior) or
    /// `world_from_ee * ee_from_cam` (wrist).
    pub fn world_from_cam(
        &self,
        world_from_base: &Isometry3<f64>,
        world_from_ee: &Isometry3<f64>,
    ) -> Isometry3<f64> {
        match self {
            Self::Exterior { base_from_cam } => world_from_base * base_from_cam,
            Self::Wrist { ee_from_cam } => world_from_ee * ee_from_cam,
        }
    }
}
