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

/// The outcome of one demo. Distances compare the voxel-grid clouds of
/// the generated and the rendered observation (the same processing on both
/// sides), each voxel representative against the other side's dense
/// pre-voxel cloud ([`crate::geom::chamfer_against`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DemoFidelity {
    /// The task's success predicate after the open-loop replay.
    pub success: bool,
    /// Why the replay stopped early (IK or joint-step error), if it did.
    pub replay_error: Option<String>,
    /// Mean over checked frames of the symmetric mean Chamfer distance (mm).
    pub chamfer_mean_mm: f64,
    /// Mean over checked frames of the symmetric median Chamfer distance (mm).
    pub chamfer_median_mm: f64,
    /// Mean over checked frames of the fraction of generated points within 5 mm of the truth.
    pub within_5mm: f64,
    /// The same three numbers restricted to points within 3 cm of a task
    /// object (the part of the scene augmentation moves): mean Chamfer (mm).
    pub object_chamfer_mean_mm: f64,
    /// Object-region fraction of generated points within 5 mm of the truth.
    pub object_within_5mm: f64,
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
    let k = pipe.intrinsics;
    let mut soup = TriangleSoup::default();
    let mut target = RenderTarget::new(k.width, k.height);
    let n = pipe.processing.points;
    let mut truth = PointCloud::with_capacity(n, true);
    let mut observer = pipe.observer()?;
    let mut scratch = PointCloud::with_capacity(n, true);
    let (mut mean, mut median, mut within, mut checked) = (0.0, 0.0, 0.0, 0usize);
    let (mut omean, mut owithin, mut ochecked) = (0.0, 0.0, 0usize);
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
            let depth: DepthImage = sensor.capture(&target, g.demo.spec.seed ^ t as u64);
            processor.process_depth(
                &depth,
                Some(&target.rgb),
                g.demo.spec.seed ^ t as u64,
                &mut truth,
            )?;
            // the deterministic part of the preprocessing (voxel grid) on
            // both sides, each voxel representative measured against the
            // other side's dense cloud (after the same crops): the score is
            // then the surfaces' disagreement, not the 5 mm voxel spacing
            let real = processor.last_voxels().xyz.clone();
            let real_dense = processor.last_cropped().xyz.clone();
            observer.observe(src, demo, t, g.demo.spec.seed ^ t as u64, &mut scratch)?;
            let generated = observer.processor().last_voxels().xyz.clone();
            let generated_dense = observer.processor().last_cropped().xyz.clone();
            if let Some((m, md, w)) = stats(&generated, &generated_dense, &real, &real_dense) {
                mean += m;
                median += md;
                within += w;
                checked += 1;
            }
            // around the task objects (true poses, camera frame)
            let cam_from_world = world_from_cam.inverse();
            let mut objs = PointCloud::new();
            for (tmpl, p) in templates.iter().zip(ep.object_poses()) {
                objs.extend_transformed(tmpl, &(cam_from_world * p), [0; 3]);
            }
            if let Ok(nn) = crate::geom::NearestNeighbors::build(&objs.xyz) {
                let near = |v: &[glam::Vec3]| -> Vec<glam::Vec3> {
                    v.iter()
                        .copied()
                        .filter(|p| nn.nearest(*p).1 < 0.03)
                        .collect()
                };
                if let Some((m, _, w)) = stats(
                    &near(&generated),
                    &near(&generated_dense),
                    &near(&real),
                    &near(&real_dense),
                ) {
                    omean += m;
                    owithin += w;
                    ochecked += 1;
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
    let c = checked.max(1) as f64;
    Ok(DemoFidelity {
        success: replay_error.is_none() && ep.succeeded(),
        replay_error,
        chamfer_mean_mm: mean / c,
        chamfer_median_mm: median / c,
        within_5mm: within / c,
        object_chamfer_mean_mm: omean / ochecked.max(1) as f64,
        object_within_5mm: owithin / ochecked.max(1) as f64,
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
    /// Mean Chamfer (mm), averaged over demos.
    pub chamfer_mean_mm: f64,
    /// Median Chamfer (mm), averaged over demos.
    pub chamfer_median_mm: f64,
    /// Fraction of generated points within 5 mm of the truth.
    pub within_5mm: f64,
    /// Object-region mean Chamfer (mm).
    pub object_chamfer_mean_mm: f64,
    /// Object-region fraction within 5 mm.
    pub object_within_5mm: f64,
    /// Rejected samples by reason ([`crate::augment::Rejection::name`]).
    pub rejected: std::collections::BTreeMap<String, usize>,
}
