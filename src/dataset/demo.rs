//! One synthesized demo as the dataset writers take it.

use crate::augment::AugmentedDemo;

/// A synthesized demo: its augmented trajectory and its dataset rows.
#[derive(Debug, Clone)]
pub struct GeneratedDemo {
    /// The augmented demo (poses, joints, objects).
    pub demo: AugmentedDemo,
    /// Point rows, `frames × N × 6`.
    pub points: Vec<f32>,
    /// State rows, `frames × D`.
    pub state: Vec<f32>,
    /// Action rows, `frames × D`.
    pub action: Vec<f32>,
    /// Seconds spent augmenting (planning, IK) and observing.
    pub seconds: (f64, f64),
    /// Of the observing: CAP (projection, z-buffer, fill) and downsampling
    /// (near/far crop, voxel grid, N points) seconds; the rest assembles
    /// the scene (environment, objects, URDF arm cloud).
    pub cap_seconds: (f64, f64),
    /// Frames with fewer than `min_frame_points` real points.
    pub sparse_frames: usize,
}

impl GeneratedDemo {
    /// Frames.
    pub fn frames(&self) -> usize {
        self.demo.len()
    }
}
