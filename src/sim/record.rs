//! Recording a task in the sim: the expert's commands executed frame by
//! frame, every frame rendered and captured by the sensor model, written as
//! a source bundle (the same layout a real recording produces).

use nalgebra::Isometry3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::episode::{Episode, EpisodeError};
use super::expert::{Command, plan};
use super::raster::{RenderTarget, TriangleSoup};
use super::sensor::SensorModel;
use super::task::{TablePose, TaskSpec};
use super::world::World;
use crate::geom::PointCloud;
use crate::robot::{Rig, sample_surface};
use crate::source::{
    Annotation, ArmFrame, BaseSection, Bundle, CameraSection, CameraSetup, EmptyScene, Frame,
    ObjectTrack, Recording, ScanArm, ScanCamera, ScanView, Setup, rows_from_iso,
};

/// What to record.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// Rig camera name.
    pub camera: String,
    /// Recordings of the same trajectory with independent noise (1 to 3).
    pub replays: usize,
    /// Seed: sensor noise and, with `layout: None`, the layout.
    pub seed: u64,
    /// Layout (one pose per object); `None` samples one from the seed.
    pub layout: Option<Vec<TablePose>>,
    /// Sensor model (its range is replaced by the camera profile's).
    pub sensor: SensorModel,
    /// Object template density, points per m² ([`TEMPLATE_DENSITY`] by default).
    pub template_density: f64,
}

/// The object template density the sim records by default (points per m²):
/// 2.5 mm between samples, as a meshed scan sampled for the template would
/// give. The generated object clouds are exactly this dense, so it sets
/// their fidelity floor: at 40k (5 mm) the object-region Chamfer against
/// the exact rendered truth was 2.24 mm on place_bottle, at 160k 1.70 mm.
pub const TEMPLATE_DENSITY: f64 = 160_000.0;

/// The result of running the expert without rendering.
#[derive(Debug)]
pub struct Rollout {
    /// Joint, gripper and object states per frame, with the commands.
    pub episode: Episode,
    /// Commands, per frame one per arm.
    pub commands: Vec<Vec<Command>>,
    /// Annotation segments over those frames.
    pub segments: Vec<crate::source::Segment>,
    /// Whether the task succeeded at the end.
    pub success: bool,
}

/// Runs the expert from `layout` without rendering; `on_frame` sees the
/// episode before each command is executed (frame `t` observation).
pub fn run_expert(
    task: &TaskSpec,
    rig: Rig,
    layout: &[TablePose],
    mut on_frame: impl FnMut(usize, &Episode, &[Command]) -> Result<(), EpisodeError>,
) -> Result<Rollout, EpisodeError> {
    let mut ep = Episode::new(task.clone(), rig, layout)?;
    let mut start = Vec::with_capacity(ep.arm_count());
    for arm in 0..ep.arm_count() {
        start.push(Command {
            world_from_ee: ep.robot().world_from_ee(arm)?,
            width: ep.robot().width[arm],
        });
    }
    let names: Vec<String> = ep.robot().rig.arms.iter().map(|a| a.name.clone()).collect();
    if let Some(bad) = task
        .steps
        .iter()
        .filter_map(|s| s.arm.as_ref())
        .find(|n| !names.contains(n))
    {
        return Err(EpisodeError::Robot(crate::robot::RobotError::UnknownName {
            kind: "arm",
            name: bad.clone(),
            known: names.join(", "),
        }));
    }
    let p = plan(task, &names, &start, &ep.object_poses());
    let mut commands = p.commands.clone();
    // the last frame holds its pose
    if let Some(last) = commands.last().cloned() {
        commands.push(last);
    }
    for (t, c) in commands.iter().enumerate() {
        on_frame(t, &ep, c)?;
        if t + 1 < commands.len() {
            let cmds: Vec<(Isometry3<f64>, f64)> =
                c.iter().map(|x| (x.world_from_ee, x.width)).collect();
            ep.step_all(t, &cmds)?;
        }
    }
    let success = ep.succeeded();
    let mut segments = p.annotation_segments();
    // the held last frame belongs to the last segment
    if let Some(last) = segments.last_mut() {
        last.frame = commands.len() - 1;
    }
    Ok(Rollout {
        episode: ep,
        commands,
        segments,
        success,
    })
}

/// Errors of recording.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The episode failed.
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    /// The task or options are invalid.
    #[error("{0}")]
    Invalid(String),
}

/// Records `task` into a [`Bundle`] (not yet written).
pub fn record(
    task: &TaskSpec,
    rig: Rig,
    opts: &RecordOptions,
    mut progress: impl FnMut(usize),
) -> Result<Bundle, RecordError> {
    let cam = rig
        .cameras
        .iter()
        .position(|c| c.name == opts.camera)
        .ok_or_else(|| {
            RecordError::Invalid(format!("rig {} has no camera '{}'", rig.name, opts.camera))
        })?;
    if !(1..=3).contains(&opts.replays) {
        return Err(RecordError::Invalid(format!(
            "replays must be 1 to 3, got {}",
            opts.replays
        )));
    }
    // a rig that is not built in travels with the bundle; copied first, so
    // a rig that cannot be copied fails before the recording
    let rig_copy = crate::source::rig_copy(&rig)
        .map_err(|e| RecordError::Invalid(format!("the rig's copy for the bundle: {e}")))?;
    let layout = match &opts.layout {
        Some(l) => l.clone(),
        None => task
            .sample_layout(opts.seed)
            .map_err(|e| RecordError::Invalid(e.to_string()))?,
    };
    let profile = rig.cameras[cam].profile.clone();
    let sensor = SensorModel {
        range: profile.depth_range,
        ..opts.sensor
    };
    let k = profile.intrinsics;
    let mut soup = TriangleSoup::default();
    let mut target = RenderTarget::new(k.width, k.height);
    let mut recordings = vec![Recording::default(); opts.replays];
    let mut poses: Vec<Vec<Isometry3<f64>>> = vec![Vec::new(); task.objects.len()];
    let mut masks: Vec<Vec<u8>> = Vec::new();
    let mut first_world: Option<World> = None;
    let mut total = 0;
    let rollout = run_expert(task, rig.clone(), &layout, |t, ep, c| {
        let robot = ep.robot();
        let world_from_cam = robot.world_from_cam(cam)?;
        let cam_from_world = world_from_cam.inverse();
        ep.world()
            .render(&cam_from_world, &k, &mut soup, &mut target)?;
        if t == 0 {
            masks = (0..task.objects.len())
                .map(|j| {
                    let id = (ep.first_object + j + 1) as u16;
                    target
                        .body
                        .iter()
                        .map(|b| if *b == id { 255 } else { 0 })
                        .collect()
                })
                .collect();
            first_world = Some(ep.world().clone());
        }
        for (j, p) in ep.object_poses().iter().enumerate() {
            poses[j].push(cam_from_world * p);
        }
        let mut arms = Vec::with_capacity(c.len());
        for (k, cmd) in c.iter().enumerate() {
            let world_from_base = robot.world_from_arm_base(k);
            arms.push(ArmFrame {
                name: robot.rig.arms[k].name.clone(),
                joints: robot.q[k].clone(),
                gripper_width: robot.width[k],
                base_from_ee: robot.rig.arms[k].chain.fk(&robot.q[k])?,
                world_from_base,
                action_base_from_ee: world_from_base.inverse() * cmd.world_from_ee,
                action_gripper_width: cmd.width,
            });
        }
        for (r, rec) in recordings.iter_mut().enumerate() {
            let seed = opts
                .seed
                .wrapping_mul(1_000_003)
                .wrapping_add((r as u64) << 32)
                .wrapping_add(t as u64);
            rec.frames.push(Frame {
                depth_mm: sensor.capture_mm(&target, seed),
                colour: target.rgb.clone(),
                world_from_cam,
                arms: arms.clone(),
            });
        }
        total += 1;
        progress(total);
        Ok(())
    })?;
    if !rollout.success {
        return Err(RecordError::Invalid(format!(
            "the expert did not solve {} from layout {layout:?}",
            task.name
        )));
    }
    // the empty scene: the first frame's world without the task objects
    let mut empty = first_world.ok_or_else(|| RecordError::Invalid("no frames".into()))?;
    empty.bodies.truncate(rollout.episode.first_object);
    let robot0 = empty.robot.clone();
    let world_from_cam0 = robot0.world_from_cam(cam).map_err(EpisodeError::from)?;
    empty
        .render(&world_from_cam0.inverse(), &k, &mut soup, &mut target)
        .map_err(EpisodeError::from)?;
    let empty_depth = sensor.capture_mm(&target, opts.seed ^ 0xE3E3);
    let empty_colour = target.rgb.clone();
    // a wrist camera also sweeps the empty workspace: augmented wrist paths
    // look at table the demonstration never saw, or saw only behind
    // objects. The sweep camera is the source camera if it is a wrist
    // camera, else the rig's first wrist camera (an exterior source
    // deployed on the wrist).
    let is_wrist = |c: &crate::robot::MountedCamera| {
        matches!(c.attach, crate::robot::CameraAttach::Wrist { .. })
    };
    let sweep_cam = if is_wrist(&rig.cameras[cam]) {
        Some(cam)
    } else {
        rig.cameras.iter().position(is_wrist)
    };
    let views = match sweep_cam {
        Some(c) => scan_sweep(&empty, c, c != cam, &opts.sensor, opts.seed)?,
        None => Vec::new(),
    };
    let mut objects = Vec::new();
    for (j, o) in task.objects.iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(o.id as u64);
        let mut pts = Vec::new();
        sample_surface(&o.mesh(), opts.template_density, &mut rng, &mut pts);
        objects.push(ObjectTrack {
            id: o.id,
            template: PointCloud::from_xyz(pts),
            mask: masks[j].clone(),
            cam_from_obj: poses[j].clone(),
        });
    }
    let annotation = Annotation {
        masks: task
            .objects
            .iter()
            .map(|o| (o.id, format!("masks/{}.png", o.id)))
            .collect(),
        arms: rig.arms.iter().map(|a| a.name.clone()).collect(),
        annotations: rollout.segments.clone(),
    };
    let (setup_kind, calibration) = match rig.camera_mount(cam, 0, robot0.lift) {
        crate::camera::CameraMount::Exterior { base_from_cam } => {
            (CameraSetup::Exterior, base_from_cam)
        }
        crate::camera::CameraMount::Wrist { ee_from_cam } => (CameraSetup::Wrist, ee_from_cam),
    };
    // the arm the calibration refers to: the wrist camera's arm, else the first arm
    let camera_arm = match &rig.cameras[cam].attach {
        crate::robot::CameraAttach::Wrist { arm, .. } => rig.arms[*arm].name.clone(),
        crate::robot::CameraAttach::Base { .. } => rig.arms[0].name.clone(),
    };
    let setup = Setup {
        robot: crate::source::robot_field(&rig),
        task: Some(task.name.clone()),
        rate_hz: 5.0,
        replays: opts.replays,
        camera: CameraSection {
            name: opts.camera.clone(),
            setup: setup_kind,
            arm: camera_arm,
            calibration: rows_from_iso(&calibration),
            profile,
        },
        base: BaseSection {
            world_from_mobile_base: rows_from_iso(&robot0.world_from_mobile_base),
            lift: robot0.lift,
        },
    };
    Ok(Bundle {
        setup,
        annotation,
        recordings,
        objects,
        empty_scene: EmptyScene {
            depth_mm: empty_depth,
            colour: empty_colour,
            views,
        },
        rig: rig_copy,
    })
}

/// Offsets of the wrist camera's scan sweep from its frame-0 pose (world
/// x and y, metres): a 3 × 3 grid 15 cm apart, about the workspace
/// regions' size, so the sweep covers where augmented objects and bases
/// take the camera.
pub const SCAN_SWEEP_STEP_M: f64 = 0.15;

/// One pose of a wrist camera's scan sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPose {
    /// The pose's number in the sweep before unreachable poses are left
    /// out (row-major over the 3 × 3 grid, the centre skipped unless the
    /// camera is foreign to the source).
    pub index: usize,
    /// The arm that carries the camera (rig order).
    pub arm: usize,
    /// Its offset from the start view (world x and y, metres).
    pub offset_m: [f64; 2],
    /// The arm's joints there (chain order, radians), solved from the start joints.
    pub q: Vec<f64>,
}

/// The reachable poses of wrist camera `cam`'s scan sweep for `robot` at
/// its current joints (the start view): the camera at its current height
/// and orientation moved over a [`SCAN_SWEEP_STEP_M`] 3 × 3 grid in world
/// x and y; `foreign` keeps the centre (the start view is not a source
/// frame then). Empty for a camera that is not on a wrist. Poses the arm
/// cannot reach are left out.
pub fn scan_sweep_poses(
    robot: &super::world::SimRobot,
    cam: usize,
    foreign: bool,
) -> Result<Vec<SweepPose>, RecordError> {
    let crate::robot::CameraAttach::Wrist { arm, ee_from_cam } = robot.rig.cameras[cam].attach
    else {
        return Ok(Vec::new());
    };
    let solver = robot.rig.arms[arm]
        .ik_solver()
        .map_err(EpisodeError::from)?;
    let world_from_cam0 = robot.world_from_cam(cam).map_err(EpisodeError::from)?;
    let q0 = robot.q[arm].clone();
    let g = SCAN_SWEEP_STEP_M;
    let mut out = Vec::new();
    for (index, (dx, dy)) in [-g, 0.0, g]
        .into_iter()
        .flat_map(|x| [-g, 0.0, g].map(|y| (x, y)))
        .filter(|(x, y)| foreign || *x != 0.0 || *y != 0.0)
        .enumerate()
    {
        let world_from_cam = nalgebra::Translation3::new(dx, dy, 0.0) * world_from_cam0;
        let base_from_ee =
            robot.world_from_arm_base(arm).inverse() * world_from_cam * ee_from_cam.inverse();
        let Ok(q) = solver.solve(&base_from_ee, &q0) else {
            tracing::debug!(dx, dy, "scan sweep: pose out of reach, left out");
            continue;
        };
        out.push(SweepPose {
            index,
            arm,
            offset_m: [dx, dy],
            q,
        });
    }
    Ok(out)
}

/// The wrist camera `cam` of `empty`'s robot moved, at its frame-0 height
/// and orientation, to the points of a [`SCAN_SWEEP_STEP_M`] 3 × 3 grid
/// around its frame-0 position, and the empty scene captured there by
/// `sensor` (its range replaced by the camera's). `foreign`: `cam` is not
/// the source camera, so its frame-0 pose is a view too, and the views carry
/// the camera's intrinsics and range. Poses the arm cannot reach are left out.
fn scan_sweep(
    empty: &World,
    cam: usize,
    foreign: bool,
    sensor: &SensorModel,
    seed: u64,
) -> Result<Vec<ScanView>, RecordError> {
    let rig_cam = &empty.robot.rig.cameras[cam];
    let crate::robot::CameraAttach::Wrist { arm, .. } = rig_cam.attach else {
        return Ok(Vec::new());
    };
    let profile = &rig_cam.profile;
    let k = profile.intrinsics;
    let sensor = SensorModel {
        range: profile.depth_range,
        ..*sensor
    };
    let camera = foreign.then_some(ScanCamera {
        intrinsics: k,
        depth_range: profile.depth_range,
    });
    let mut soup = TriangleSoup::default();
    let mut target = RenderTarget::new(k.width, k.height);
    let mut views = Vec::new();
    for pose in scan_sweep_poses(&empty.robot, cam, foreign)? {
        let (i, q) = (pose.index, pose.q);
        let mut world = empty.clone();
        world.robot.q[arm] = q;
        let world_from_cam = world
            .robot
            .world_from_cam(cam)
            .map_err(EpisodeError::from)?;
        world
            .render(&world_from_cam.inverse(), &k, &mut soup, &mut target)
            .map_err(EpisodeError::from)?;
        views.push(ScanView {
            world_from_cam,
            arms: world
                .robot
                .rig
                .arms
                .iter()
                .zip(world.robot.q.iter().zip(&world.robot.width))
                .map(|(a, (q, w))| ScanArm {
                    name: a.name.clone(),
                    joints: q.clone(),
                    gripper_width: *w,
                })
                .collect(),
            camera,
            depth_mm: sensor.capture_mm(&target, seed ^ (0x5CA0 + i as u64)),
            colour: target.rgb.clone(),
        });
    }
    Ok(views)
}
