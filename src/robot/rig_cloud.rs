//! The whole rig as a point cloud: every arm (with its gripper) and the
//! mobile base's fixtures, sampled once from the URDF visuals and posed per
//! frame by FK.

use std::sync::Arc;

use nalgebra::Isometry3;

use super::{ArmCloudSampler, DensityFalloff, Rig, RobotError};
use crate::geom::{PointCloud, ViewFrustum};

/// Surface samples of a rig's arms and base model, drawn once and shared:
/// a clone (one per thread) copies the settings and shares the samples.
#[derive(Debug, Clone)]
pub struct RigCloudSampler {
    arms: Arc<Vec<ArmCloudSampler>>,
    base: Option<Arc<ArmCloudSampler>>,
    falloff: Option<DensityFalloff>,
    cull: Option<ViewFrustum>,
    back_faces: bool,
    poses: Vec<Isometry3<f64>>,
}

impl RigCloudSampler {
    /// Samples every arm model and the base model of `rig` at
    /// `density_per_m2` points per square metre with `seed`.
    pub fn new(rig: &Rig, density_per_m2: f64, seed: u64) -> Result<Self, RobotError> {
        let arms = rig
            .arms
            .iter()
            .enumerate()
            .map(|(k, a)| {
                ArmCloudSampler::new(&a.model, &rig.search_path, density_per_m2, seed + k as u64)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let base = match &rig.base_model {
            Some(m) => Some(ArmCloudSampler::new(
                m,
                &rig.search_path,
                density_per_m2,
                seed + 100,
            )?),
            None => None,
        };
        Ok(Self {
            arms: Arc::new(arms),
            base: base.map(Arc::new),
            falloff: None,
            cull: None,
            back_faces: true,
            poses: Vec::new(),
        })
    }

    /// Camera-distance-dependent density for every arm and the base
    /// ([`super::DensityFalloff`]; `sample_into`'s frame is then a camera's).
    pub fn set_falloff(&mut self, falloff: Option<DensityFalloff>) {
        self.falloff = falloff;
    }

    /// Skips the sample clusters of every arm and the base that lie wholly
    /// outside `frustum` (in `sample_into`'s frame, a camera's optical frame).
    pub fn set_cull(&mut self, frustum: Option<ViewFrustum>) {
        self.cull = frustum;
    }

    /// Whether samples on the far side of the rig's closed surfaces (facing
    /// away from `sample_into`'s frame origin, a camera) are drawn; on by
    /// default ([`ArmCloudSampler::sample_into_with`]).
    pub fn set_back_faces(&mut self, draw: bool) {
        self.back_faces = draw;
    }

    /// Points of one full rig cloud.
    pub fn len(&self) -> usize {
        self.arms.iter().map(|a| a.len()).sum::<usize>() + self.base.as_ref().map_or(0, |b| b.len())
    }

    /// True when the rig has no visual surface.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Appends the rig at `world_from_mobile_base`, `lift`, chain joints `q`
    /// and gripper widths `width` (one per arm) to `out` in frame `frame`
    /// given `frame_from_world`. With `with_base` false only the arms are drawn.
    #[allow(clippy::too_many_arguments)]
    pub fn sample_into(
        &mut self,
        rig: &Rig,
        world_from_mobile_base: &Isometry3<f64>,
        lift: f64,
        q: &[Vec<f64>],
        width: &[f64],
        with_base: bool,
        frame_from_world: &Isometry3<f64>,
        out: &mut PointCloud,
    ) -> Result<(), RobotError> {
        if q.len() != rig.arms.len() || width.len() != rig.arms.len() {
            return Err(RobotError::JointCount {
                what: "arms in the rig cloud",
                expected: rig.arms.len(),
                got: q.len().min(width.len()),
            });
        }
        for (k, arm) in rig.arms.iter().enumerate() {
            let full = arm.model_q(&q[k], width[k])?;
            arm.model.link_poses_into(&full, &mut self.poses)?;
            let frame_from_root =
                frame_from_world * world_from_mobile_base * rig.mobile_base_from_arm_base(k, lift);
            self.arms[k].sample_into_with(
                &self.poses,
                &frame_from_root,
                self.falloff,
                self.cull.as_ref(),
                self.back_faces,
                out,
            );
        }
        if with_base && let (Some(model), Some(s)) = (&rig.base_model, &self.base) {
            model.link_poses_into(&rig.base_joints(lift), &mut self.poses)?;
            s.sample_into_with(
                &self.poses,
                &(frame_from_world * world_from_mobile_base),
                self.falloff,
                self.cull.as_ref(),
                self.back_faces,
                out,
            );
        }
        Ok(())
    }
}
