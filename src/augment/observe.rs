//! Observation synthesis: per frame of an augmented demo, the environment,
//! the objects at their augmented poses and the arm regenerated from URDF,
//! moved into the deployment camera and run through the one camera-aware
//! processing function ([`crate::camera::CameraAwareProcessor`]).

use std::sync::Arc;

use nalgebra::Isometry3;

use super::AugmentedDemo;
use crate::camera::{
    CameraAwareProcessor, CameraError, CapSteps, EnvExpander, ExpandScratch, PinholeIntrinsics,
    ProcessingConfig, StaticPrefix,
};
use crate::geom::PointCloud;
use crate::parse::ParsedSource;
use crate::robot::{CameraAttach, DensityFalloff, RigCloudSampler, RobotError};
use crate::source::CameraSetup;

/// Where the deployment camera sits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DeployCamera {
    /// Fixed to the mobile base: `mobile_base_from_cam`.
    Exterior {
        /// Optical frame in the mobile base frame.
        mobile_base_from_cam: Isometry3<f64>,
    },
    /// On arm `arm`'s TCP: `ee_from_cam`.
    Wrist {
        /// Arm index.
        arm: usize,
        /// Optical frame in the TCP frame.
        ee_from_cam: Isometry3<f64>,
    },
}

impl DeployCamera {
    /// The rig camera `name` of the source's rig; an exterior camera that
    /// recorded the source keeps the source's calibration.
    pub fn of_rig(src: &ParsedSource, name: &str) -> Result<Self, RobotError> {
        let cam = src
            .rig
            .cameras
            .iter()
            .position(|c| c.name == name)
            .ok_or_else(|| RobotError::UnknownName {
                kind: "camera",
                name: name.into(),
                known: src
                    .rig
                    .cameras
                    .iter()
                    .map(|c| c.name.clone())
                    .collect::<Vec<_>>()
                    .join(", "),
            })?;
        if name == src.camera_name && src.camera_setup == CameraSetup::Exterior {
            return Ok(Self::Exterior {
                mobile_base_from_cam: src.world_from_mobile_base.inverse() * src.world_from_cam[0],
            });
        }
        Ok(
            match (
                &src.rig.cameras[cam].attach,
                src.rig.mobile_base_from_cam(cam, src.lift),
            ) {
                (_, Some(mobile_base_from_cam)) => Self::Exterior {
                    mobile_base_from_cam,
                },
                (CameraAttach::Wrist { arm, ee_from_cam }, None) => Self::Wrist {
                    arm: *arm,
                    ee_from_cam: *ee_from_cam,
                },
                (CameraAttach::Base { .. }, None) => {
                    return Err(RobotError::InvalidArgument {
                        name: "camera",
                        why: format!("camera {name} has no pose"),
                    });
                }
            },
        )
    }

    /// `world_from_cam` at frame `t` of `demo`.
    pub fn world_from_cam(&self, demo: &AugmentedDemo, t: usize) -> Isometry3<f64> {
        match self {
            Self::Exterior {
                mobile_base_from_cam,
            } => demo.world_from_mobile_base * mobile_base_from_cam,
            Self::Wrist { arm, ee_from_cam } => demo.arms[*arm].world_from_ee[t] * ee_from_cam,
        }
    }
}

/// What goes into the synthetic scene (the `env`/`arm` ablations switch parts off).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SceneParts {
    /// The environment cloud.
    pub env: bool,
    /// The regenerated robot.
    pub arm: bool,
    /// CAP steps.
    pub steps: CapSteps,
}

impl Default for SceneParts {
    fn default() -> Self {
        Self {
            env: true,
            arm: true,
            steps: CapSteps::default(),
        }
    }
}

/// Per-demo observation synthesis with the environment cached in the
/// camera frame while the camera is fixed to the base.
#[derive(Debug)]
pub struct Observer {
    processor: CameraAwareProcessor,
    camera: DeployCamera,
    parts: SceneParts,
    robot: RigCloudSampler,
    env_cam: PointCloud,
    env_for: Option<Isometry3<f64>>,
    /// Expand fill of the environment (per camera pose, with `env_cam`).
    expander: Option<Arc<EnvExpander>>,
    expand_scratch: ExpandScratch,
    /// Points the expand fill added for the current camera pose.
    filled: usize,
    /// Bumped whenever `env_cam` changes: the processor caches its projection.
    env_version: u64,
    scene: PointCloud,
    /// `(first, end)` index range of each object in the last scene.
    object_ranges: Vec<(usize, usize)>,
    visible: Vec<usize>,
    /// Joints and gripper width per arm of the current frame (reused).
    q: Vec<Vec<f64>>,
    width: Vec<f64>,
}

impl Observer {
    /// Density the robot's samples are drawn at, where they are densest
    /// (points per m²; [`Self::robot_sampler`]).
    pub const ROBOT_DENSITY_PER_M2: f64 = 160_000.0;

    /// Mean spacing of the robot's samples where they are densest (metres):
    /// `1/sqrt(ROBOT_DENSITY_PER_M2)`.
    pub fn robot_spacing_m() -> f32 {
        (1.0 / Self::ROBOT_DENSITY_PER_M2.sqrt()) as f32
    }

    /// Declares the sample spacing of the synthetic scene's clouds (objects
    /// and robot, and the environment unless [`Self::set_env_spacing`]
    /// declares its own; metres) to the processor
    /// ([`CameraAwareProcessor::set_point_spacing`]), so near surfaces hide
    /// what lies behind them across their whole footprint.
    pub fn set_point_spacing(&mut self, spacing_m: Option<f32>) {
        self.processor.set_point_spacing(spacing_m);
        self.refresh_cull();
    }

    /// Footprints reach farther than the patch: so does what the robot's
    /// cull must keep ([`CameraAwareProcessor::view_frustum`]).
    fn refresh_cull(&mut self) {
        self.robot
            .set_cull(self.processor.view_frustum(self.parts.steps));
    }

    /// Declares the sample spacing of each environment point (metres, in
    /// [`ParsedSource::env`]'s order; [`ParsedSource::env_spacing_m`]) in
    /// place of [`Self::set_point_spacing`]'s for the environment
    /// ([`CameraAwareProcessor::set_prefix_spacing`]); points the expand
    /// fill adds take the declared one. `None`: the declared one for all.
    pub fn set_env_spacing(&mut self, spacing_m: Option<Arc<[f32]>>) {
        self.processor.set_prefix_spacing(spacing_m);
        self.refresh_cull();
    }

    /// The regenerated robot's samples for observers of `rig` (drawn once,
    /// shared by every observer): about as dense as the pixels it covers,
    /// 40k points/m² (5 mm apart, 2.5 px) at 1 m, growing with 1/d² up to
    /// the 160k drawn (0.5 m, the near end of the workspace crop). Sparser,
    /// the patch z-buffer lets what is behind a near link through.
    pub fn robot_sampler(rig: &crate::robot::Rig) -> Result<RigCloudSampler, CameraError> {
        let mut robot = RigCloudSampler::new(rig, Self::ROBOT_DENSITY_PER_M2, 11).map_err(|e| {
            CameraError::Profile {
                path: "rig".into(),
                what: e.to_string(),
            }
        })?;
        robot.set_falloff(Some(DensityFalloff {
            base_per_m2: 40_000.0,
            at_m: 1.0,
        }));
        Ok(robot)
    }

    /// An observer for the deployment `camera` and `config` drawing the
    /// robot from `robot` ([`Self::robot_sampler`]; shared, not copied);
    /// `expander` (the expand fill, when the configuration selects it)
    /// extends the environment per camera pose.
    pub fn new(
        robot: &RigCloudSampler,
        camera: DeployCamera,
        intrinsics: PinholeIntrinsics,
        config: ProcessingConfig,
        parts: SceneParts,
        expander: Option<Arc<EnvExpander>>,
    ) -> Result<Self, CameraError> {
        let processor = CameraAwareProcessor::new(intrinsics, config)?;
        let mut robot = robot.clone();
        // clusters of the robot that the crop would drop are never drawn,
        // nor, with the z-buffer on, the far side of its closed surfaces,
        // which its near side hides from a depth camera (where the samples
        // are dense enough to cover the pixels without it:
        // `ArmCloudSampler::sample_into_with`)
        robot.set_cull(processor.view_frustum(parts.steps));
        robot.set_back_faces(!parts.steps.zbuffer);
        Ok(Self {
            processor,
            camera,
            parts,
            robot,
            env_cam: PointCloud::with_capacity(0, true),
            env_for: None,
            expander,
            expand_scratch: ExpandScratch::default(),
            filled: 0,
            env_version: 0,
            scene: PointCloud::with_capacity(0, true),
            object_ranges: Vec::new(),
            visible: Vec::new(),
            q: Vec::new(),
            width: Vec::new(),
        })
    }

    /// The processor (for timings and the configuration).
    pub fn processor(&self) -> &CameraAwareProcessor {
        &self.processor
    }

    /// Whether the processor keeps each frame's dense cloud's points
    /// ([`CameraAwareProcessor::set_keep_dense`]; off by default: only
    /// evaluation reads them).
    pub fn set_keep_dense(&mut self, keep: bool) {
        self.processor.set_keep_dense(keep);
    }

    /// Synthesizes the observation of frame `t` into `out` (camera frame,
    /// `config.points` points), seeded by `seed`.
    pub fn observe(
        &mut self,
        src: &ParsedSource,
        demo: &AugmentedDemo,
        t: usize,
        seed: u64,
        out: &mut PointCloud,
    ) -> Result<(), CameraError> {
        let world_from_cam = self.camera.world_from_cam(demo, t);
        let cam_from_world = world_from_cam.inverse();
        if self.scene.rgb.is_none() {
            self.scene.rgb = Some(Vec::new());
        }
        // the environment leads the scene and stays there while the camera
        // holds still: only the objects and the robot are redrawn
        self.scene.truncate(if self.parts.env {
            self.env_cam.len()
        } else {
            0
        });
        if self.parts.env {
            // the environment in the camera frame only changes with the camera
            if self.env_for != Some(world_from_cam) {
                self.env_cam.clear();
                self.env_cam
                    .extend_transformed(&src.env, &cam_from_world, [128; 3]);
                self.filled = match &self.expander {
                    Some(e) => e.fill(
                        &mut self.env_cam,
                        &world_from_cam,
                        self.processor.intrinsics(),
                        self.processor.config().far_m,
                        &mut self.expand_scratch,
                    ),
                    None => 0,
                };
                self.env_for = Some(world_from_cam);
                self.env_version += 1;
                self.scene.clear();
                self.scene.extend_from(&self.env_cam, [128; 3]);
            }
        }
        // the environment leads the scene: its projection and z-buffer are
        // computed once per camera pose
        self.processor
            .set_static_prefix(self.parts.env.then_some(StaticPrefix {
                version: self.env_version,
                len: self.env_cam.len(),
            }));
        self.object_ranges.clear();
        for (k, o) in src.objects.iter().enumerate() {
            let begin = self.scene.len();
            self.scene.extend_transformed(
                &o.cloud,
                &(cam_from_world * demo.world_from_obj[k][t]),
                [128; 3],
            );
            self.object_ranges.push((begin, self.scene.len()));
        }
        if self.parts.arm {
            // the joints of frame t, into buffers kept between frames
            self.q.resize_with(demo.arms.len(), Vec::new);
            for (q, a) in self.q.iter_mut().zip(&demo.arms) {
                q.clone_from(&a.q[t]);
            }
            self.width.clear();
            self.width.extend(demo.arms.iter().map(|a| a.width[t]));
            self.robot
                .sample_into(
                    &src.rig,
                    &demo.world_from_mobile_base,
                    src.lift,
                    &self.q,
                    &self.width,
                    true,
                    &cam_from_world,
                    &mut self.scene,
                )
                .map_err(|e| CameraError::Profile {
                    path: "rig".into(),
                    what: e.to_string(),
                })?;
        }
        self.processor
            .process_points(&self.scene, self.parts.steps, seed, out)?;
        let kept = self.processor.last_kept_indices();
        self.visible.clear();
        for (a, b) in &self.object_ranges {
            let lo = kept.partition_point(|i| (*i as usize) < *a);
            let hi = kept.partition_point(|i| (*i as usize) < *b);
            self.visible.push(hi - lo);
        }
        Ok(())
    }

    /// Points the expand fill added to the environment for the last
    /// frame's camera pose (0 without expand fill).
    pub fn expand_filled_points(&self) -> usize {
        self.filled
    }

    /// Per object, points of its cloud that survived the CAP steps and the
    /// near/far crop in the last frame (before downsampling).
    pub fn visible_object_points(&self) -> &[usize] {
        &self.visible
    }
}
