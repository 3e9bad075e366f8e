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
//!   frame 0): the arm is always regenerated, never taken from images. The
//!   scan's further views (a wrist camera's sweep, each with its own pose,
//!   joints and camera) and a wrist source's later frames (without the
//!   tracked objects) are fused in the same way; every point keeps its
//!   sample spacing ([`ParsedSource::env_spacing_m`]).
//! - Trajectory: per recording and arm, `world_from_ee(t)`, gripper widths,
//!   joints and the commanded actions; skills and motions from the annotation.

use glam::Vec3;
use nalgebra::Isometry3;

use crate::camera::{CameraProfile, DepthImage, DepthUnprojector};
use crate::geom::{PointCloud, Rgb, VoxelDownsampler};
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
    /// Sample spacing of each `env` point (metres, same order): the
    /// distance within which its neighbours lie, `v + max(v, p)` for the
    /// voxel edge `v` ([`ParseOptions::env_voxel_m`]) and the pixel spacing
    /// `p = z / f` (range over focal length) of the densest view that saw
    /// it. Thinning to a grid a little finer than the pixels leaves rows of
    /// empty voxels, so gaps reach `v + p`; a grid coarser than them leaves
    /// neighbours up to `2v` apart. (The slant is left out: measured along
    /// the surface, the spacing of a table seen obliquely over-hid what
    /// stands on it from a camera looking at a similar angle; place_bottle
    /// exterior scene Chamfer 4.09 → 4.33 mm.)
    pub env_spacing_m: Vec<f32>,
    /// The view the environment was scanned from (the source camera at
    /// frame 0 and the empty scene's depth, metres): what the source saw,
    /// for the expand fill.
    pub env_view: crate::camera::SourceView,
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
        // the setup's camera kind is the rig camera's of that name
        if let Some(rc) = rig.cameras.iter().find(|c| c.name == setup.camera.name) {
            let rig_kind = match &rc.attach {
                crate::robot::CameraAttach::Base { .. } => CameraSetup::Exterior,
                _ => CameraSetup::Wrist,
            };
            if rig_kind != setup.camera.setup {
                return Err(field(
                    "setup.toml camera.setup",
                    None,
                    format!(
                        "{:?}, but the rig's camera {:?} is mounted {}",
                        setup.camera.setup,
                        rc.name,
                        if rig_kind == CameraSetup::Exterior {
                            "on the base (exterior)"
                        } else {
                            "on a wrist"
                        }
                    ),
                ));
            }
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
            let rgb: Rgb = if n > 0 {
                sum.map(|s| (s / n) as u8)
            } else if opts.completion && !o.template.is_empty() {
                // unseen in the first frame (a wrist camera at its start
                // pose): the colour where the tracked template first agrees
                // with a frame's depth
                template_colour(&k, &o.template, &o.cam_from_obj, &rec0.frames).ok_or_else(
                    || {
                        field(
                            format!("masks/{}.png", o.id),
                            Some(0),
                            "the mask selects no pixel and the tracked template is seen in no frame",
                        )
                    },
                )?
            } else {
                return Err(field(
                    format!("masks/{}.png", o.id),
                    Some(0),
                    "the mask selects no pixel",
                ));
            };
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
        // environment: the empty scene without the robot; a wrist camera's
        // scan covers only its start view, so its later frames are fused
        // in too, without the robot and the (tracked) objects
        let lift = setup.base.lift;
        let mut sampler = RigCloudSampler::new(&rig, 40_000.0, 7)?;
        // the views the environment is fused from, in order: the empty
        // scene, a wrist source's later frames, the scan's further views
        let joints_at = |t: usize| -> (Vec<Vec<f64>>, Vec<f64>) {
            (
                replays[0]
                    .arms
                    .iter()
                    .map(|a| a.joints[t].clone())
                    .collect(),
                replays[0].arms.iter().map(|a| a.width[t]).collect(),
            )
        };
        let (q0, w0) = joints_at(0);
        let mut views = vec![EnvView {
            world_from_cam: &world_from_cam[0],
            depth_mm: &bundle.empty_scene.depth_mm,
            colour: &bundle.empty_scene.colour,
            camera: None,
            q: q0,
            width: w0,
            objects_at: None,
            file: "empty_scene/depth.png".into(),
            frame: None,
            robot_field: ("robot".into(), Some(0)),
            joints_field: None,
        }];
        if setup.camera.setup == CameraSetup::Wrist {
            for t in (1..frames).step_by(3) {
                let fr = &rec0.frames[t];
                let (q, width) = joints_at(t);
                views.push(EnvView {
                    world_from_cam: &world_from_cam[t],
                    depth_mm: &fr.depth_mm,
                    colour: &fr.colour,
                    camera: None,
                    q,
                    width,
                    objects_at: Some(t),
                    file: "/camera/depth".into(),
                    frame: Some(t),
                    robot_field: ("robot".into(), Some(t)),
                    joints_field: None,
                });
            }
        }
        for (i, v) in bundle.empty_scene.views.iter().enumerate() {
            let json = format!("{}/view.json", crate::source::scan_view_dir(i));
            let mut q = Vec::with_capacity(rig.arms.len());
            let mut width = Vec::with_capacity(rig.arms.len());
            for a in &rig.arms {
                let s = v.arms.iter().find(|s| s.name == a.name).ok_or_else(|| {
                    field(&json, None, format!("arms: no joints for arm '{}'", a.name))
                })?;
                q.push(s.joints.clone());
                width.push(s.gripper_width);
            }
            let file = format!("{}/depth.png", crate::source::scan_view_dir(i));
            views.push(EnvView {
                world_from_cam: &v.world_from_cam,
                depth_mm: &v.depth_mm,
                colour: &v.colour,
                // a view may come from another camera (an exterior source's wrist)
                camera: v.camera.map(|c| (c.intrinsics, c.depth_range)),
                q,
                width,
                objects_at: None,
                file: file.clone(),
                frame: None,
                robot_field: (file, None),
                joints_field: Some(json),
            });
        }
        // thinned per view first: the removals below then query ~10x fewer points
        let mut voxel = VoxelDownsampler::new();
        let mut raw = PointCloud::new();
        for v in &views {
            let (vk, own) = match v.camera {
                Some((vk, range)) => (vk, Some(DepthUnprojector::new(vk, range))),
                None => (k, None),
            };
            let cam = coloured_cloud(
                own.as_ref().unwrap_or(&unproject),
                &vk,
                v.depth_mm,
                v.colour,
            )
            .map_err(|e| field(&v.file, v.frame, e))?;
            let mut thinned = PointCloud::new();
            voxel
                .downsample(&cam, opts.env_voxel_m, &mut thinned)
                .map_err(|e| field(&v.file, v.frame, e.to_string()))?;
            thinned.transform_in_place(v.world_from_cam);
            let mut robot = PointCloud::new();
            let sampled = sampler.sample_into(
                &rig,
                &world_from_mobile_base,
                lift,
                &v.q,
                &v.width,
                true,
                &Isometry3::identity(),
                &mut robot,
            );
            match (&v.joints_field, sampled) {
                (Some(json), Err(e)) => return Err(field(json, None, format!("arms: {e}"))),
                (None, Err(e)) => return Err(e.into()),
                (_, Ok(())) => {}
            }
            let (what, t) = &v.robot_field;
            let mut cam = without_near(thinned, &robot, opts.robot_clearance_m)
                .map_err(|e| field(what, *t, e))?;
            if let Some(t) = v.objects_at {
                let mut objs = PointCloud::new();
                for o in &objects {
                    objs.extend_transformed(&o.cloud, &o.world_from_obj[t], [0; 3]);
                }
                cam = without_near(cam, &objs, 0.015).map_err(|e| field("objects", Some(t), e))?;
            }
            if raw.is_empty() {
                raw = cam;
            } else {
                raw.extend_from(&cam, [128; 3]);
            }
        }
        let mut env = PointCloud::new();
        VoxelDownsampler::new()
            .downsample(&raw, opts.env_voxel_m, &mut env)
            .map_err(|e| field("empty_scene/depth.png", None, e.to_string()))?;
        let env_spacing_m = env_point_spacing(&env, &views, &k, opts.env_voxel_m);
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
        let env_view = crate::camera::SourceView {
            world_from_cam: world_from_cam[0],
            intrinsics: k,
            depth_m: bundle
                .empty_scene
                .depth_mm
                .iter()
                .map(|d| *d as f32 * 1e-3)
                .collect(),
        };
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
            env_spacing_m,
            env_view,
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

/// A view the environment is fused from ([`ParsedSource::new`]), with
/// what its errors name.
struct EnvView<'a> {
    /// Where the camera was.
    world_from_cam: &'a Isometry3<f64>,
    /// Depth (millimetres) and registered colour.
    depth_mm: &'a [u16],
    colour: &'a [Rgb],
    /// Another camera's intrinsics and range than the source's, if any.
    camera: Option<(crate::camera::PinholeIntrinsics, crate::camera::DepthRange)>,
    /// Every arm's joints and gripper width then (the robot is removed).
    q: Vec<Vec<f64>>,
    width: Vec<f64>,
    /// The frame whose tracked objects are removed too.
    objects_at: Option<usize>,
    /// File and frame its image errors name.
    file: String,
    frame: Option<usize>,
    /// What the robot removal's errors name.
    robot_field: (String, Option<usize>),
    /// The file its joints came from, when not the recording.
    joints_field: Option<String>,
}

/// [`ParsedSource::env_spacing_m`] of each point of `env` (world frame)
/// fused from `views` (intrinsics `source` unless a view has its own) on a
/// grid of edge `voxel_m`: a point takes the pixel spacing (range over focal
/// length) of the densest view whose depth at its pixel agrees with it
/// (within 5 mm; the view it came from is among them); one that no view
/// holds takes the voxel edge for it.
fn env_point_spacing(
    env: &PointCloud,
    views: &[EnvView<'_>],
    source: &crate::camera::PinholeIntrinsics,
    voxel_m: f32,
) -> Vec<f32> {
    let mut best = vec![f32::INFINITY; env.len()];
    for v in views {
        let (world_from_cam, depth_mm) = (v.world_from_cam, v.depth_mm);
        let k = v.camera.map_or(*source, |c| c.0);
        let w = k.width as usize;
        let f = k.fx.min(k.fy) as f32;
        let cam_from_world = crate::geom::affine_f32(&world_from_cam.inverse());
        for (p, b) in env.xyz.iter().zip(&mut best) {
            let q = cam_from_world.transform_point3(*p);
            let Some((u, v, z)) = k.project_to_pixel(q) else {
                continue;
            };
            let i = v as usize * w + u as usize;
            let d = depth_mm.get(i).map_or(0.0, |d| *d as f32 * 1e-3);
            if d > 0.0 && (d - z).abs() < 0.005 {
                *b = b.min(d / f);
            }
        }
    }
    best.into_iter()
        .map(|p| {
            voxel_m
                + if p.is_finite() {
                    p.max(voxel_m)
                } else {
                    voxel_m
                }
        })
        .collect()
}

/// A depth image (millimetres) back-projected with its registered colour
/// (grey where missing), camera frame.
fn coloured_cloud(
    unproject: &DepthUnprojector,
    k: &crate::camera::PinholeIntrinsics,
    depth_mm: &[u16],
    colour: &[Rgb],
) -> Result<PointCloud, String> {
    let depth = DepthImage::Millimetres {
        width: k.width,
        height: k.height,
        data: depth_mm.to_vec(),
    };
    let mut cam = PointCloud::new();
    unproject
        .unproject(&depth, &mut cam)
        .map_err(|e| e.to_string())?;
    let w = k.width as usize;
    let colours: Vec<Rgb> = cam
        .xyz
        .iter()
        .map(|p| {
            let (u, v) = pixel(k, *p);
            colour.get(v * w + u).copied().unwrap_or([128; 3])
        })
        .collect();
    cam.rgb = Some(colours);
    Ok(cam)
}

/// `cloud` without its points within `dist` metres of `near` (same frame).
fn without_near(cloud: PointCloud, near: &PointCloud, dist: f32) -> Result<PointCloud, String> {
    if near.is_empty() || cloud.is_empty() {
        return Ok(cloud);
    }
    let grid = crate::geom::ProximityGrid::new(&near.xyz, dist).map_err(|e| e.to_string())?;
    let keep: Vec<usize> = (0..cloud.len())
        .filter(|&i| !grid.is_near(cloud.xyz[i]))
        .collect();
    let mut kept = PointCloud::new();
    cloud.select_into(&keep, &mut kept);
    Ok(kept)
}

/// Mean colour of the pixels where `template` (object frame), placed by
/// `cam_from_obj[t]`, lies within 1 cm of frame `t`'s depth, for the first
/// frame with at least 20 such pixels; `None` when no frame has them.
fn template_colour(
    k: &crate::camera::PinholeIntrinsics,
    template: &PointCloud,
    cam_from_obj: &[Isometry3<f64>],
    frames: &[crate::source::Frame],
) -> Option<Rgb> {
    let w = k.width as usize;
    for (pose, frame) in cam_from_obj.iter().zip(frames) {
        let m = crate::geom::affine_f32(pose);
        let mut sum = [0u64; 3];
        let mut n = 0u64;
        for p in &template.xyz {
            // a point 5 cm or more in front of the lens, on the image
            let Some((u, v, z)) = k
                .project_to_pixel(m.transform_point3(*p))
                .filter(|q| q.2 > 0.05)
            else {
                continue;
            };
            let i = v as usize * w + u as usize;
            let (Some(&d), Some(rgb)) = (frame.depth_mm.get(i), frame.colour.get(i)) else {
                continue;
            };
            if d > 0 && (d as f32 * 1e-3 - z).abs() < 0.01 {
                for i in 0..3 {
                    sum[i] += rgb[i] as u64;
                }
                n += 1;
            }
        }
        if n >= 20 {
            return Some(sum.map(|s| (s / n) as u8));
        }
    }
    None
}

fn pixel(k: &crate::camera::PinholeIntrinsics, p: Vec3) -> (usize, usize) {
    let u = (p.x / p.z) as f64 * k.fx + k.cx;
    let v = (p.y / p.z) as f64 * k.fy + k.cy;
    (u.round().max(0.0) as usize, v.round().max(0.0) as usize)
}
