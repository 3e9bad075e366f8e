//! Source pre-processing (SP): a source bundle turned into everything the
//! augmentation needs, in the world (table) frame.
//!
//! - Camera: exterior `world_from_cam = world_from_base * base_from_cam`
//!   (the setup's calibration); wrist `world_from_cam(t) =
//!   world_from_ee(t) * ee_from_cam`.
//! - Objects: per frame `world_from_obj(t) = world_from_cam(t) *
//!   cam_from_obj(t)`; the cloud is the template (completion) or, as the
//!   DemoGen ablation, the first-frame mask's partial cloud in the object
//!   frame, carried rigidly by the tracked poses.
//! - Environment: the empty-scene scan in `world`, minus the robot (points
//!   within [`ParseOptions::robot_clearance_m`] of the URDF surface at
//!   frame 0): the arm is always regenerated, never taken from images.
//! - Trajectory: per recording and arm, `world_from_ee(t)`, gripper widths,
//!   joints and the commanded actions; skills and motions from the annotation.

use glam::Vec3;
use nalgebra::Isometry3;

use crate::camera::{CameraProfile, DepthImage, DepthUnprojector};
use crate::geom::{NearestNeighbors, PointCloud, Rgb, VoxelDownsampler};
use crate::robot::{Rig, RigCloudSampler, RobotError};
use crate::source::{Bundle, CameraSetup, Segment, SegmentKind, iso_from_rows};

/// Errors of source pre-processing: each names the bundle field and frame.
#[derive(Debug, thiserror::Error)]
pub enum ParseError {
    /// The bundle is inconsistent with itself or with the rig.
    #[error("source {field}{}: {what}", frame.map(|f| format!(" (frame {f})")).unwrap_or_default())]
    Field {
        /// The field (setup.toml key, annotation segment, object id).
        field: String,
        /// The frame, when it applies.
        frame: Option<usize>,
        /// What is wrong.
        what: String,
    },
    /// The rig's kinematics failed.
    #[error(transparent)]
    Robot(#[from] RobotError),
}

fn field(field: impl Into<String>, frame: Option<usize>, what: impl Into<String>) -> ParseError {
    ParseError::Field {
        field: field.into(),
        frame,
        what: what.into(),
    }
}

/// Options of the pre-processing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParseOptions {
    /// Use the object templates (true) or the first-frame partial clouds.
    pub completion: bool,
    /// Voxel edge the environment cloud is thinned to (metres).
    pub env_voxel_m: f32,
    /// Environment points this close to the robot's surface are removed (metres).
    pub robot_clearance_m: f32,
}

impl Default for ParseOptions {
    fn default() -> Self {
        Self {
            completion: true,
            env_voxel_m: 0.003,
            robot_clearance_m: 0.03,
        }
    }
}

/// One arm's source trajectory, world frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmTrack {
    /// Arm name.
    pub name: String,
    /// Measured `world_from_ee` per frame.
    pub world_from_ee: Vec<Isometry3<f64>>,
    /// Measured gripper opening per frame (metres).
    pub width: Vec<f64>,
    /// Joints per frame (chain order, radians).
    pub joints: Vec<Vec<f64>>,
    /// Commanded `world_from_ee` per frame.
    pub action_world_from_ee: Vec<Isometry3<f64>>,
    /// Commanded gripper width per frame (metres).
    pub action_width: Vec<f64>,
}

/// One recording of the source trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    /// Per arm, rig order.
    pub arms: Vec<ArmTrack>,
}

/// An object of the source, world frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceObject {
    /// Object id (1..K).
    pub id: u32,
    /// Cloud in the object frame (template or partial), coloured.
    pub cloud: PointCloud,
    /// `world_from_obj` per frame.
    pub world_from_obj: Vec<Isometry3<f64>>,
}

/// Kind of a parsed segment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceSegment {
    /// First frame (inclusive).
    pub first: usize,
    /// Last frame (inclusive).
    pub last: usize,
    /// The annotation entry.
    pub segment: Segment,
}

impl SourceSegment {
    /// True for a skill.
    pub fn is_skill(&self) -> bool {
        self.segment.kind == SegmentKind::Skill
    }
}

/// The pre-processed source demonstration.
#[derive(Debug, Clone)]
pub struct ParsedSource {
    /// The rig.
    pub rig: Rig,
    /// Exterior or wrist source camera.
    pub camera_setup: CameraSetup,
    /// The source camera's profile.
    pub profile: CameraProfile,
    /// Name of the rig camera the source was recorded with.
    pub camera_name: String,
    /// Frame rate (Hz).
    pub rate_hz: f64,
    /// Where the mobile base stood: `world_from_mobile_base`.
    pub world_from_mobile_base: Isometry3<f64>,
    /// Lift position (metres).
    pub lift: f64,
    /// `world_from_cam` per frame of the source camera.
    pub world_from_cam: Vec<Isometry3<f64>>,
    /// Objects in id order.
    pub objects: Vec<SourceObject>,
    /// Environment cloud, world frame, coloured, without the robot.
    pub env: PointCloud,
    /// Recordings of the trajectory (1 to 3).
    pub replays: Vec<Replay>,
    /// Segments with their frame ranges.
    pub segments: Vec<SourceSegment>,
    /// Frames per recording.
    pub frames: usize,
    /// Whether object clouds are complete templates.
    pub completion: bool,
}

impl ParsedSource {
    /// Runs SP on `bundle` with its `rig`.
    pub fn new(bundle: &Bundle, rig: Rig, opts: &ParseOptions) -> Result<Self, ParseError> {
        let setup = &bundle.setup;
        let frames = bundle.frame_count();
        if frames == 0 {
            return Err(field("recording.mcap", None, "no frames"));
        }
        bundle
            .annotation
            .validate(frames)
            .map_err(|w| field("annotation.json", None, w))?;
        let cal = iso_from_rows(&setup.camera.calibration)
            .map_err(|w| field("setup.toml camera.calibration", None, w))?;
        let world_from_mobile_base = iso_from_rows(&setup.base.world_from_mobile_base)
            .map_err(|w| field("setup.toml base.world_from_mobile_base", None, w))?;
        let cam_arm = rig
            .arm_index(&setup.camera.arm)
            .map_err(|e| field("setup.toml camera.arm", None, e.to_string()))?;
        let rec0 = &bundle.recordings[0];
        // replays: measured and commanded TCP in the world
        let mut replays = Vec::with_capacity(bundle.recordings.len());
        for (r, rec) in bundle.recordings.iter().enumerate() {
            if rec.frames.len() != frames {
                return Err(field(
                    crate::source::recording_name(r),
                    None,
                    format!("{} frames, recording 0 has {frames}", rec.frames.len()),
                ));
            }
            let mut arms = Vec::new();
            for arm in &rig.arms {
                let mut t = ArmTrack {
                    name: arm.name.clone(),
                    world_from_ee: Vec::with_capacity(frames),
                    width: Vec::with_capacity(frames),
                    joints: Vec::with_capacity(frames),
                    action_world_from_ee: Vec::with_capacity(frames),
                    action_width: Vec::with_capacity(frames),
                };
                for (f, fr) in rec.frames.iter().enumerate() {
                    let a = fr.arms.iter().find(|a| a.name == arm.name).ok_or_else(|| {
                        field(
                            format!("/robot/state arm '{}'", arm.name),
                            Some(f),
                            "missing from the recording",
                        )
                    })?;
                    if a.joints.len() != arm.chain.dof() {
                        return Err(field(
                            format!("/robot/state {}.joints", arm.name),
                            Some(f),
                            format!("{} joints, the rig has {}", a.joints.len(), arm.chain.dof()),
                        ));
                    }
                    t.world_from_ee.push(a.world_from_base * a.base_from_ee);
                    t.width.push(a.gripper_width);
                    t.joints.push(a.joints.clone());
                    t.action_world_from_ee
                        .push(a.world_from_base * a.action_base_from_ee);
                    t.action_width.push(a.action_gripper_width);
                }
                arms.push(t);
            }
            replays.push(Replay { arms });
        }
        // the source camera per frame
        let world_from_base = rec0.frames[0]
            .arms
            .iter()
            .find(|a| a.name == setup.camera.arm)
            .map(|a| a.world_from_base)
            .ok_or_else(|| field("setup.toml camera.arm", Some(0), "arm not in the recording"))?;
        let world_from_cam: Vec<Isometry3<f64>> = match setup.camera.setup {
            CameraSetup::Exterior => vec![world_from_base * cal; frames],
            CameraSetup::Wrist => replays[0].arms[cam_arm]
                .world_from_ee
                .iter()
                .map(|w| w * cal)
                .collect(),
        };
        let profile = setup.camera.profile.clone();
        let k = profile.intrinsics;
        let unproject = DepthUnprojector::new(k, profile.depth_range);
        // objects
        let mut objects = Vec::with_capacity(bundle.objects.len());
        for o in &bundle.objects {
            let name = format!("objects/{}", o.id);
            if o.cam_from_obj.len() != frames {
                return Err(field(
                    format!("poses/{}", o.id),
                    None,
                    format!("{} poses for {frames} frames", o.cam_from_obj.len()),
                ));
            }
            let world_from_obj: Vec<Isometry3<f64>> = o
                .cam_from_obj
                .iter()
                .zip(&world_from_cam)
                .map(|(c, w)| w * c)
                .collect();
            // colour: mean of the first-frame mask's pixels
            let mut sum = [0u64; 3];
            let mut n = 0u64;
            for (m, c) in o.mask.iter().zip(&rec0.frames[0].colour) {
                if *m > 127 {
                    for i in 0..3 {
                        sum[i] += c[i] as u64;
                    }
                    n += 1;
                }
            }
            if n == 0 {
                return Err(field(
                    format!("masks/{}.png", o.id),
                    Some(0),
                    "the mask selects no pixel",
                ));
            }
            let rgb: Rgb = sum.map(|s| (s / n) as u8);
            let mut cloud = if opts.completion {
                if o.template.is_empty() {
                    return Err(field(
                        format!("{name}.ply"),
                        None,
                        "empty template (use the no-completion ablation without templates)",
                    ));
                }
                PointCloud::from_xyz(o.template.xyz.clone())
            } else {
                // the first-frame mask's pixels, back-projected, into the object frame
                let depth = DepthImage::Millimetres {
                    width: k.width,
                    height: k.height,
                    data: rec0.frames[0]
                        .depth_mm
                        .iter()
                        .zip(&o.mask)
                        .map(|(d, m)| if *m > 127 { *d } else { 0 })
                        .collect(),
                };
                let mut cam = PointCloud::new();
                unproject
                    .unproject(&depth, &mut cam)
                    .map_err(|e| field(format!("masks/{}.png", o.id), Some(0), e.to_string()))?;
                cam.transform_in_place(&o.cam_from_obj[0].inverse());
                cam
            };
            cloud.rgb = Some(vec![rgb; cloud.len()]);
            objects.push(SourceObject {
                id: o.id,
                cloud,
                world_from_obj,
            });
        }
        // environment: the empty scene without the robot
        let depth = DepthImage::Millimetres {
            width: k.width,
            height: k.height,
            data: bundle.empty_scene.depth_mm.clone(),
        };
        let mut cam = PointCloud::new();
        unproject
            .unproject(&depth, &mut cam)
            .map_err(|e| field("empty_scene/depth.png", None, e.to_string()))?;
        let w = k.width as usize;
        let colours: Vec<Rgb> = cam
            .xyz
            .iter()
            .map(|p| {
                let (u, v) = pixel(&k, *p);
                bundle
                    .empty_scene
                    .colour
                    .get(v * w + u)
                    .copied()
                    .unwrap_or([128; 3])
            })
            .collect();
        cam.rgb = Some(colours);
        cam.transform_in_place(&world_from_cam[0]);
        let mut env = PointCloud::new();
        VoxelDownsampler::new()
            .downsample(&cam, opts.env_voxel_m, &mut env)
            .map_err(|e| field("empty_scene/depth.png", None, e.to_string()))?;
        let lift = setup.base.lift;
        let q0: Vec<Vec<f64>> = replays[0]
            .arms
            .iter()
            .map(|a| a.joints[0].clone())
            .collect();
        let w0: Vec<f64> = replays[0].arms.iter().map(|a| a.width[0]).collect();
        let mut robot = PointCloud::new();
        RigCloudSampler::new(&rig, 40_000.0, 7)?.sample_into(
            &rig,
            &world_from_mobile_base,
            lift,
            &q0,
            &w0,
            true,
            &Isometry3::identity(),
            &mut robot,
        )?;
        if !robot.is_empty() {
            let nn = NearestNeighbors::build(&robot.xyz)
                .map_err(|e| field("robot", None, e.to_string()))?;
            let keep: Vec<usize> = (0..env.len())
                .filter(|&i| nn.nearest(env.xyz[i]).1 > opts.robot_clearance_m)
                .collect();
            let mut kept = PointCloud::new();
            env.select_into(&keep, &mut kept);
            env = kept;
        }
        let segments = bundle
            .annotation
            .ranges()
            .into_iter()
            .zip(&bundle.annotation.annotations)
            .map(|((first, last), s)| SourceSegment {
                first,
                last,
                segment: s.clone(),
            })
            .collect();
        Ok(Self {
            rig,
            camera_setup: setup.camera.setup,
            profile,
            camera_name: setup.camera.name.clone(),
            rate_hz: setup.rate_hz,
            world_from_mobile_base,
            lift,
            world_from_cam,
            objects,
            env,
            replays,
            segments,
            frames,
            completion: opts.completion,
        })
    }

    /// Index of object `id`.
    pub fn object_index(&self, id: u32) -> Option<usize> {
        self.objects.iter().position(|o| o.id == id)
    }
}

fn pixel(k: &crate::camera::PinholeIntrinsics, p: Vec3) -> (usize, usize) {
    let u = (p.x / p.z) as f64 * k.fx + k.cx;
    let v = (p.y / p.z) as f64 * k.fy + k.cy;
    (u.round().max(0.0) as usize, v.round().max(0.0) as usize)
}
