//! Fidelity evaluation against the sim's ground truth: each generated demo's
//! layout and base pose are rebuilt in the sim, its actions are replayed
//! open loop (success predicate), and the true observation is rendered at
//! every checked frame and compared with the generated one after identical
//! preprocessing (the live path of [`crate::camera::CameraAwareProcessor`]).

use nalgebra::Isometry3;
use serde::Serialize;

use crate::augment::{AugmentedDemo, DeployCamera};
use crate::camera::{CameraAwareProcessor, DepthImage};
use crate::generate::{GenerateError, GeneratedDemo, Pipeline};
use crate::geom::{PointCloud, chamfer_against};
use crate::parse::ParsedSource;
use crate::sim::SensorModel;
use crate::sim::episode::Episode;
use crate::sim::raster::{RenderTarget, TriangleSoup};
use crate::sim::task::{TablePose, TaskSpec, yaw_of};

/// Chamfer figures of generated against true observations. Distances
/// compare the voxel-grid clouds of the generated and the rendered
/// observation (the same processing on both sides), each voxel
/// representative against the other side's dense pre-voxel cloud
/// ([`crate::geom::chamfer_against`]); means over the checked frames (of
/// one demo, or of a row's demos).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct FidelityStats {
    /// Symmetric mean Chamfer distance (mm).
    pub chamfer_mean_mm: f64,
    /// Symmetric median Chamfer distance (mm).
    pub chamfer_median_mm: f64,
    /// Fraction of generated points within 5 mm of the truth.
    pub within_5mm: f64,
    /// Mean Chamfer (mm) restricted to points within 3 cm of a task object
    /// (the part of the scene augmentation moves).
    pub object_chamfer_mean_mm: f64,
    /// Object-region fraction of generated points within 5 mm of the truth.
    pub object_within_5mm: f64,
}

impl FidelityStats {
    /// The field-wise mean of `all` (zeros when empty).
    pub fn mean<'a>(all: impl IntoIterator<Item = &'a FidelityStats>) -> Self {
        let (mut m, mut n) = (Self::default(), 0usize);
        for s in all {
            m.chamfer_mean_mm += s.chamfer_mean_mm;
            m.chamfer_median_mm += s.chamfer_median_mm;
            m.within_5mm += s.within_5mm;
            m.object_chamfer_mean_mm += s.object_chamfer_mean_mm;
            m.object_within_5mm += s.object_within_5mm;
            n += 1;
        }
        let k = n.max(1) as f64;
        Self {
            chamfer_mean_mm: m.chamfer_mean_mm / k,
            chamfer_median_mm: m.chamfer_median_mm / k,
            within_5mm: m.within_5mm / k,
            object_chamfer_mean_mm: m.object_chamfer_mean_mm / k,
            object_within_5mm: m.object_within_5mm / k,
        }
    }
}

/// Per-frame sums behind a [`FidelityStats`].
#[derive(Debug, Default)]
struct StatsSum {
    scene: FidelityStats,
    scene_frames: usize,
    object_frames: usize,
}

impl StatsSum {
    fn finish(&self) -> FidelityStats {
        let (c, o) = (
            self.scene_frames.max(1) as f64,
            self.object_frames.max(1) as f64,
        );
        FidelityStats {
            chamfer_mean_mm: self.scene.chamfer_mean_mm / c,
            chamfer_median_mm: self.scene.chamfer_median_mm / c,
            within_5mm: self.scene.within_5mm / c,
            object_chamfer_mean_mm: self.scene.object_chamfer_mean_mm / o,
            object_within_5mm: self.scene.object_within_5mm / o,
        }
    }
}

/// The outcome of one demo.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DemoFidelity {
    /// The task's success predicate after the open-loop replay.
    pub success: bool,
    /// Why the replay stopped early (IK or joint-step error), if it did.
    pub replay_error: Option<String>,
    /// Against the truth as the sensor model captures it (noise, edge
    /// dropouts): how realistic the generated cloud is.
    pub sensor: FidelityStats,
    /// Against the exact rendered depth (no sensor noise): the generation's
    /// geometric error alone. The sensor's noise (about 2.2 mm at the
    /// table) is a floor under every variant in `sensor`, which hides the
    /// differences between them; here it is absent on the truth side.
    pub exact: FidelityStats,
    /// Frames compared.
    pub frames_checked: usize,
}

/// Chamfer of generated voxels `a` (dense cloud `a_ref`) against true
/// voxels `b` (dense `b_ref`): (mean mm, median mm, fraction of `a` within
/// 5 mm of `b_ref`).
fn stats(
    a: &[glam::Vec3],
    a_ref: &[glam::Vec3],
    b: &[glam::Vec3],
    b_ref: &[glam::Vec3],
) -> Option<(f64, f64, f64)> {
    if a.is_empty() || b.is_empty() || a_ref.is_empty() || b_ref.is_empty() {
        return None;
    }
    let c = chamfer_against(a, a_ref, b, b_ref, 0.005).ok()?;
    Some((
        c.mean * 1e3,
        0.5 * (c.median_ab + c.median_ba) * 1e3,
        c.within_ab,
    ))
}

/// Initial table poses of an augmented demo's objects.
pub fn layout_of(demo: &AugmentedDemo) -> Vec<TablePose> {
    demo.world_from_obj
        .iter()
        .map(|p| {
            let w = p[0];
            TablePose {
                x: w.translation.x,
                y: w.translation.y,
                yaw: yaw_of(&w),
            }
        })
        .collect()
}

/// Replays the generated actions of `demo` open loop in the sim, from its
/// augmented layout and base pose, without rendering. Returns whether the
/// task's success predicate holds at the end, and why the replay stopped
/// early (an IK or joint-step error), if it did.
pub fn replay_demo(
    task: &TaskSpec,
    src: &ParsedSource,
    demo: &AugmentedDemo,
) -> Result<(bool, Option<String>), GenerateError> {
    let mut ep = Episode::with_base(
        task.clone(),
        src.rig.clone(),
        &layout_of(demo),
        demo.world_from_mobile_base,
    )
    .map_err(|e| GenerateError::Source(e.to_string()))?;
    for t in 0..demo.len().saturating_sub(1) {
        let cmds: Vec<(Isometry3<f64>, f64)> = demo
            .arms
            .iter()
            .map(|a| (a.action_world_from_ee(t), a.action_width[t]))
            .collect();
        if let Err(e) = ep.step_all(t, &cmds) {
            return Ok((false, Some(e.to_string())));
        }
    }
    Ok((ep.succeeded(), None))
}

/// Replays `g` in the sim and compares every `stride`-th frame's
/// observation with the truth rendered through `sensor`.
pub fn demo_fidelity(
    task: &TaskSpec,
    src: &ParsedSource,
    pipe: &Pipeline<'_>,
    g: &GeneratedDemo,
    sensor: &SensorModel,
    stride: usize,
) -> Result<DemoFidelity, GenerateError> {
    let demo = &g.demo;
    let err = |e: String| GenerateError::Source(e);
    let mut ep = Episode::with_base(
        task.clone(),
        src.rig.clone(),
        &layout_of(demo),
        demo.world_from_mobile_base,
    )
    .map_err(|e| err(e.to_string()))?;
    let cam = pipe.camera;
    let mut processor = CameraAwareProcessor::new(pipe.intrinsics, pipe.processing.clone())?;
    // the sensor side's dense cloud is scored too
    processor.set_keep_dense(true);
    let k = pipe.intrinsics;
    let mut soup = TriangleSoup::default();
    let mut target = RenderTarget::new(k.width, k.height);
    let n = pipe.processing.points;
    let mut truth = PointCloud::with_capacity(n, true);
    let mut observer = pipe.observer()?;
    // the generated dense cloud is scored too
    observer.set_keep_dense(true);
    let mut scratch = PointCloud::with_capacity(n, true);
    let exact_sensor = SensorModel::exact(sensor.range);
    let mut sums = [StatsSum::default(), StatsSum::default()];
    let mut checked = 0usize;
    let templates: Vec<PointCloud> = task
        .objects
        .iter()
        .map(|o| {
            let mut pts = Vec::new();
            let mut rng =
                <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(o.id as u64);
            crate::robot::sample_surface(&o.mesh(), 20_000.0, &mut rng, &mut pts);
            PointCloud::from_xyz(pts)
        })
        .collect();
    let mut replay_error = None;
    let frames = demo.len();
    for t in 0..frames {
        if t % stride.max(1) == 0 || t + 1 == frames {
            // the camera where the robot really is now
            let world_from_cam: Isometry3<f64> = match cam {
                DeployCamera::Exterior {
                    mobile_base_from_cam,
                } => ep.robot().world_from_mobile_base * mobile_base_from_cam,
                DeployCamera::Wrist { arm, ee_from_cam } => {
                    ep.robot()
                        .world_from_ee(arm)
                        .map_err(|e| err(e.to_string()))?
                        * ee_from_cam
                }
            };
            ep.world()
                .render(&world_from_cam.inverse(), &k, &mut soup, &mut target)
                .map_err(|e| err(e.to_string()))?;
            observer.observe(src, demo, t, g.demo.spec.seed ^ t as u64, &mut scratch)?;
            let generated = observer.processor().last_voxels().xyz.clone();
            let generated_dense = observer.processor().last_cropped().xyz.clone();
            // around the task objects (true poses, camera frame)
            let cam_from_world = world_from_cam.inverse();
            let mut objs = PointCloud::new();
            for (tmpl, p) in templates.iter().zip(ep.object_poses()) {
                objs.extend_transformed(tmpl, &(cam_from_world * p), [0; 3]);
            }
            let nn = crate::geom::NearestNeighbors::build(&objs.xyz).ok();
            let near = |v: &[glam::Vec3]| -> Vec<glam::Vec3> {
                nn.as_ref().map_or_else(Vec::new, |nn| {
                    v.iter()
                        .copied()
                        .filter(|p| nn.nearest(*p).1 < 0.03)
                        .collect()
                })
            };
            let (gen_near, gen_dense_near) = (near(&generated), near(&generated_dense));
            checked += 1;
            for (model, sum) in [sensor, &exact_sensor].into_iter().zip(&mut sums) {
                let depth: DepthImage = model.capture(&target, g.demo.spec.seed ^ t as u64);
                processor.process_depth(
                    &depth,
                    Some(&target.rgb),
                    g.demo.spec.seed ^ t as u64,
                    &mut truth,
                )?;
                // the deterministic part of the preprocessing (voxel grid) on
                // both sides, each voxel representative measured against the
                // other side's dense cloud (after the same crops): the score
                // is then the surfaces' disagreement, not the 5 mm voxel spacing
                let real = &processor.last_voxels().xyz;
                let real_dense = &processor.last_cropped().xyz;
                if let Some((m, md, w)) = stats(&generated, &generated_dense, real, real_dense) {
                    sum.scene.chamfer_mean_mm += m;
                    sum.scene.chamfer_median_mm += md;
                    sum.scene.within_5mm += w;
                    sum.scene_frames += 1;
                }
                if let Some((m, _, w)) =
                    stats(&gen_near, &gen_dense_near, &near(real), &near(real_dense))
                {
                    sum.scene.object_chamfer_mean_mm += m;
                    sum.scene.object_within_5mm += w;
                    sum.object_frames += 1;
                }
            }
        }
        if t + 1 < frames && replay_error.is_none() {
            let cmds: Vec<(Isometry3<f64>, f64)> = demo
                .arms
                .iter()
                .map(|a| (a.action_world_from_ee(t), a.action_width[t]))
                .collect();
            if let Err(e) = ep.step_all(t, &cmds) {
                replay_error = Some(e.to_string());
            }
        }
    }
    Ok(DemoFidelity {
        success: replay_error.is_none() && ep.succeeded(),
        replay_error,
        sensor: sums[0].finish(),
        exact: sums[1].finish(),
        frames_checked: checked,
    })
}

/// One row of the fidelity table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FidelityRow {
    /// Task.
    pub task: String,
    /// Source camera → deployment camera.
    pub setup: String,
    /// Fill mode (`shrink` or `expand`).
    pub fill: String,
    /// Ablation (`none` for the full method).
    pub ablation: String,
    /// Samples tried.
    pub candidates: usize,
    /// Demos generated (not rejected).
    pub demos: usize,
    /// Fraction of generated demos whose open-loop replay succeeds.
    pub success_rate: f64,
    /// Against the sensor model's truth, averaged over demos.
    pub sensor: FidelityStats,
    /// Against the exact rendered depth, averaged over demos.
    pub exact: FidelityStats,
    /// Rejected samples by reason ([`crate::augment::Rejection::name`]).
    pub rejected: std::collections::BTreeMap<String, usize>,
}
