//! The source-demonstration bundle: a directory holding one demonstration
//! as a real recording or the sim writes it.
//!
//! ```text
//! DIR/
//!   setup.toml               robot, camera setup + calibration, base pose, profile, rate
//!   annotation.json          masks, arms, segments (see annotation.rs)
//!   recording.mcap           replay 0: per frame depth, colour, calibration, transforms, state, action
//!   recording_1.mcap …       replays 1, 2: the same trajectory, independent sensor noise
//!   masks/<id>.png           first-frame object masks (8-bit, 255 = object)
//!   objects/<id>.ply         complete object templates, object frame
//!   poses/<id>/<frame>.txt   4x4 cam_from_obj per frame (FoundationPose layout, %06d)
//!   empty_scene/depth.png    the scene without objects: 16-bit depth, millimetres
//!   empty_scene/colour.png   and its colour
//!   empty_scene/views/NN/    optional further views of the empty scene (a wrist
//!                            camera's scan sweep), NN = 00, 01, …: depth.png,
//!                            colour.png as above, view.json (`world_from_cam`,
//!                            each arm's joints and gripper width, and the
//!                            camera's intrinsics and range if not the source's)
//!   rig/                     a copy of the rig when it is not built in (setup.toml
//!                            robot = "rig/rig.toml"): rig.toml, its URDFs,
//!                            meshes/ and profiles/ (see robot::RigSnapshot)
//! ```
//!
//! MCAP topics (Foxglove well-known schemas, protobuf; state and action JSON):
//! `/camera/depth` (foxglove.RawImage, 16UC1 mm), `/camera/color`
//! (foxglove.RawImage, rgb8, registered to depth), `/camera/calibration`
//! (foxglove.CameraCalibration), `/tf` (foxglove.FrameTransforms: world →
//! each arm base, base → ee, world → camera), `/robot/state` and
//! `/robot/action` (JSON: per arm joints, gripper width, `base_from_ee`).
//! Message `k` of every topic belongs to frame `k`; log time is `k / rate`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use foxglove::schemas::{
    CameraCalibration, FrameTransform, FrameTransforms, Quaternion, RawImage, Timestamp, Vector3,
};
use foxglove::{Decode, Encode};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use super::SourceError;
use super::annotation::Annotation;
use super::image::{PngKind, encode_depth_png, encode_png, encode_rgb_png, read_png};
use super::setup::{Setup, iso_from_rows, rows_from_iso};
use crate::geom::{PlyFormat, PointCloud, Rgb, read_ply, write_ply};
use crate::robot::{Rig, RigSnapshot, SNAPSHOT_DIR, SNAPSHOT_RIG};

/// One arm's state and commanded action in a frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmFrame {
    /// Arm name (`arm`, `left`, `right`).
    pub name: String,
    /// Joint positions, chain order (radians).
    pub joints: Vec<f64>,
    /// Gripper opening (metres).
    pub gripper_width: f64,
    /// Measured `base_from_ee`.
    #[serde(with = "pose_json")]
    pub base_from_ee: Isometry3<f64>,
    /// `world_from_base` of this arm.
    #[serde(with = "pose_json")]
    pub world_from_base: Isometry3<f64>,
    /// Commanded `base_from_ee` (the action).
    #[serde(with = "pose_json")]
    pub action_base_from_ee: Isometry3<f64>,
    /// Commanded gripper width (metres).
    pub action_gripper_width: f64,
}

/// One recorded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Depth, millimetres, row-major (0 = no return).
    pub depth_mm: Vec<u16>,
    /// Colour registered to depth.
    pub colour: Vec<Rgb>,
    /// `world_from_cam` at this frame.
    pub world_from_cam: Isometry3<f64>,
    /// Per-arm state and action.
    pub arms: Vec<ArmFrame>,
}

/// A recording: frames at the setup's rate.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Recording {
    /// Frames in order.
    pub frames: Vec<Frame>,
}

/// An object: complete template, first-frame mask and per-frame pose.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectTrack {
    /// Object id (1..K).
    pub id: u32,
    /// Template cloud in the object frame (metres).
    pub template: PointCloud,
    /// First-frame mask, row-major, 255 = object.
    pub mask: Vec<u8>,
    /// `cam_from_obj` per frame.
    pub cam_from_obj: Vec<Isometry3<f64>>,
}

/// The empty-scene scan: the source camera's view at frame 0, and any
/// further views of the same empty scene.
#[derive(Debug, Clone, PartialEq)]
pub struct EmptyScene {
    /// Depth, millimetres.
    pub depth_mm: Vec<u16>,
    /// Colour.
    pub colour: Vec<Rgb>,
    /// Further views: a wrist camera swept over the workspace (the source
    /// camera, or for an exterior source the rig's wrist camera; may be empty).
    pub views: Vec<ScanView>,
}

/// One arm's joints while a [`ScanView`] was taken.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanArm {
    /// Arm name (`arm`, `left`, `right`).
    pub name: String,
    /// Joint positions, chain order (radians).
    pub joints: Vec<f64>,
    /// Gripper opening (metres).
    pub gripper_width: f64,
}

/// A further view of the empty scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanView {
    /// The camera's pose: `world_from_cam` (optical frame).
    #[serde(with = "pose_json")]
    pub world_from_cam: Isometry3<f64>,
    /// Every arm's joints and gripper width (to remove the robot from the view).
    pub arms: Vec<ScanArm>,
    /// The camera that took the view, when it is not the source camera
    /// (an exterior source's wrist camera): its intrinsics (the images'
    /// size) and the depth range it returns. `None`: the source camera's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<ScanCamera>,
    /// Depth, millimetres (`depth.png`).
    #[serde(skip)]
    pub depth_mm: Vec<u16>,
    /// Colour (`colour.png`).
    #[serde(skip)]
    pub colour: Vec<Rgb>,
}

/// The camera of a [`ScanView`] taken by another camera than the source's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanCamera {
    /// Pinhole intrinsics of the view's images.
    pub intrinsics: crate::camera::PinholeIntrinsics,
    /// The depth it returns, metres.
    pub depth_range: crate::camera::DepthRange,
}

impl ScanView {
    /// Intrinsics of the view's images: its own camera's, else `source`.
    pub fn intrinsics(
        &self,
        source: &crate::camera::PinholeIntrinsics,
    ) -> crate::camera::PinholeIntrinsics {
        self.camera.map_or(*source, |c| c.intrinsics)
    }
}

/// Directory of further empty-scene view `k`, relative to the bundle.
pub fn scan_view_dir(k: usize) -> String {
    format!("empty_scene/views/{k:02}")
}

impl Recording {
    /// Sets every frame's action to the next frame's measured state (its
    /// `base_from_ee` and gripper width); the last frame holds. What a
    /// recording on the robot stores as actions (`record`, `import rosbag`).
    pub fn actions_from_next_states(&mut self) {
        for k in 1..self.frames.len() {
            let next: Vec<(Isometry3<f64>, f64)> = self.frames[k]
                .arms
                .iter()
                .map(|a| (a.base_from_ee, a.gripper_width))
                .collect();
            for (a, (p, w)) in self.frames[k - 1].arms.iter_mut().zip(next) {
                a.action_base_from_ee = p;
                a.action_gripper_width = w;
            }
        }
        if let Some(last) = self.frames.last_mut() {
            for a in &mut last.arms {
                a.action_base_from_ee = a.base_from_ee;
                a.action_gripper_width = a.gripper_width;
            }
        }
    }
}

/// The per-pixel median of the returns (non-zero values) of depth images
/// of one size, 0 where none returned: an empty scene from several frames.
pub fn median_depth(depths: &[Vec<u16>]) -> Vec<u16> {
    let n = depths.first().map_or(0, Vec::len);
    let mut out = vec![0u16; n];
    let mut px = Vec::with_capacity(depths.len());
    for (i, o) in out.iter_mut().enumerate() {
        px.clear();
        px.extend(depths.iter().filter_map(|d| d.get(i)).filter(|v| **v > 0));
        if !px.is_empty() {
            px.sort_unstable();
            *o = px[px.len() / 2];
        }
    }
    out
}

/// A source demonstration.
#[derive(Debug, Clone, PartialEq)]
pub struct Bundle {
    /// setup.toml.
    pub setup: Setup,
    /// annotation.json.
    pub annotation: Annotation,
    /// One to three recordings of the same trajectory.
    pub recordings: Vec<Recording>,
    /// Objects, by id order.
    pub objects: Vec<ObjectTrack>,
    /// The empty-scene scan.
    pub empty_scene: EmptyScene,
    /// The copy of the rig it was recorded with, under `rig/`, when that
    /// rig is not built in (`setup.toml` `robot = "rig/rig.toml"`).
    pub rig: Option<RigSnapshot>,
}

/// What a bundle of `frames` frames that holds only its recording
/// (`record`, `import rosbag`) still lacks before `generate` can use it,
/// one line each.
pub fn recorded_missing(frames: usize) -> Vec<String> {
    vec![
        format!(
            "per object ID: objects/ID.ply (a template), masks/ID.png (its first-frame mask), poses/ID/000000.txt .. {:06}.txt (cam_from_obj per frame): \
             r2rgen export foundationpose writes the frames FoundationPose and SAM run on, r2rgen import object brings their output in",
            frames.saturating_sub(1)
        ),
        "annotation.json: the skill/motion segments over frames 0..: r2rgen annotate proposes them from the gripper and the object poses".into(),
    ]
}

/// What `setup.toml`'s `robot` says of `rig`: its name when built in,
/// else `rig/rig.toml`, the bundle's copy ([`rig_copy`]).
pub fn robot_field(rig: &Rig) -> String {
    if rig.builtin {
        rig.name.clone()
    } else {
        SNAPSHOT_RIG.into()
    }
}

/// The copy a bundle keeps of `rig`: none for a built-in rig.
pub fn rig_copy(rig: &Rig) -> Result<Option<RigSnapshot>, crate::robot::RobotError> {
    if rig.builtin {
        Ok(None)
    } else {
        rig.snapshot().map(Some)
    }
}

/// The rig of the bundle in `dir` whose `setup.toml` is `setup`: the
/// built-in one it names, or its own copy under `rig/`.
pub fn bundle_rig(dir: &Path, setup: &Setup) -> Result<Rig, SourceError> {
    let bad = |what: String| SourceError::Field {
        path: dir.join("setup.toml"),
        field: "robot".into(),
        frame: None,
        what,
    };
    if setup.robot == SNAPSHOT_RIG {
        let copy = dir.join(SNAPSHOT_DIR);
        let snap = RigSnapshot::read_dir(&copy).map_err(|e| bad(format!("the rig copy: {e}")))?;
        // checks every mesh lies inside the copy, then loads it from disk
        // (meshes resolve relative to its URDFs)
        snap.load(&copy)
            .map_err(|e| bad(format!("the rig copy: {e}")))?;
        Rig::load(&dir.join(SNAPSHOT_RIG), &[]).map_err(|e| bad(format!("the rig copy: {e}")))
    } else {
        crate::robot::builtin_rig(&setup.robot).map_err(|e| bad(e.to_string()))
    }
}

/// File name of replay `k`'s MCAP.
pub fn recording_name(k: usize) -> String {
    if k == 0 {
        "recording.mcap".into()
    } else {
        format!("recording_{k}.mcap")
    }
}

mod pose_json {
    use nalgebra::{Isometry3, Quaternion, Translation3};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    struct Pose {
        xyz: [f64; 3],
        quat_xyzw: [f64; 4],
    }

    pub fn serialize<S: Serializer>(p: &Isometry3<f64>, s: S) -> Result<S::Ok, S::Error> {
        let q = p.rotation.coords;
        Pose {
            xyz: p.translation.vector.into(),
            quat_xyzw: [q.x, q.y, q.z, q.w],
        }
        .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Isometry3<f64>, D::Error> {
        let p = Pose::deserialize(d)?;
        let [x, y, z, w] = p.quat_xyzw;
        if p.xyz.iter().chain(&p.quat_xyzw).any(|v| !v.is_finite()) {
            return Err(serde::de::Error::custom("pose has a non-finite value"));
        }
        if p.xyz.iter().any(|v| v.abs() > super::MAX_POSE_M) {
            return Err(serde::de::Error::custom(format!(
                "pose translation {:?} lies beyond {} m: not a pose in a robot's workspace",
                p.xyz,
                super::MAX_POSE_M
            )));
        }
        let q = Quaternion::new(w, x, y, z);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return Err(serde::de::Error::custom(format!(
                "quaternion norm {} is not 1",
                q.norm()
            )));
        }
        Ok(Isometry3::from_parts(
            Translation3::from(p.xyz),
            super::unit_quaternion(q),
        ))
    }
}

#[derive(Serialize, Deserialize)]
struct ArmsMessage {
    arms: Vec<ArmFrame>,
}

pub(crate) fn timestamp(k: usize, rate_hz: f64) -> (Timestamp, u64) {
    let ns = (k as f64 / rate_hz * 1e9).round() as u64;
    (
        Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32),
        ns,
    )
}

pub(crate) fn tf(
    parent: &str,
    child: &str,
    parent_from_child: &Isometry3<f64>,
    ts: Timestamp,
) -> FrameTransform {
    let t = parent_from_child.translation.vector;
    let q = parent_from_child.rotation.coords;
    FrameTransform {
        timestamp: Some(ts),
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Some(Vector3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        rotation: Some(Quaternion {
            x: q.x,
            y: q.y,
            z: q.z,
            w: q.w,
        }),
    }
}

pub(crate) fn base_frame_name(arm: &str, arms: usize) -> String {
    if arms > 1 {
        format!("{arm}_base")
    } else {
        "base".into()
    }
}

pub(crate) fn ee_frame_name(arm: &str, arms: usize) -> String {
    if arms > 1 {
        format!("{arm}_ee")
    } else {
        "ee".into()
    }
}

/// Encodes one recording as MCAP bytes.
fn write_mcap(rec: &Recording, setup: &Setup) -> Result<Vec<u8>, String> {
    let e = |x: mcap::McapError| x.to_string();
    let mut cursor = std::io::Cursor::new(Vec::new());
    {
        let opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("");
        let mut w = opts.create(&mut cursor).map_err(e)?;
        let mut channel = |topic: &str,
                           schema: Option<foxglove::Schema>,
                           json_schema: &str|
         -> Result<u16, String> {
            let (sid, enc) = match schema {
                Some(s) => (
                    w.add_schema(&s.name, &s.encoding, &s.data).map_err(e)?,
                    "protobuf",
                ),
                None => (
                    w.add_schema("r2rgen.Arms", "jsonschema", json_schema.as_bytes())
                        .map_err(e)?,
                    "json",
                ),
            };
            w.add_channel(sid, topic, enc, &BTreeMap::new()).map_err(e)
        };
        let depth_ch = channel("/camera/depth", RawImage::get_schema(), "")?;
        let colour_ch = channel("/camera/color", RawImage::get_schema(), "")?;
        let calib_ch = channel("/camera/calibration", CameraCalibration::get_schema(), "")?;
        let tf_ch = channel("/tf", FrameTransforms::get_schema(), "")?;
        let arms_schema = r#"{"type":"object","properties":{"arms":{"type":"array"}}}"#;
        let state_ch = channel("/robot/state", None, arms_schema)?;
        let action_ch = channel("/robot/action", None, arms_schema)?;
        let k = &setup.camera.profile.intrinsics;
        let (wd, ht) = (k.width, k.height);
        let mut buf = Vec::new();
        for (i, f) in rec.frames.iter().enumerate() {
            let (ts, ns) = timestamp(i, setup.rate_hz);
            let put = |w: &mut mcap::Writer<_>, ch: u16, bytes: &[u8]| {
                let header = mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: i as u32,
                    log_time: ns,
                    publish_time: ns,
                };
                w.write_to_known_channel(&header, bytes).map_err(e)
            };
            let depth = RawImage {
                timestamp: Some(ts),
                frame_id: "cam".into(),
                width: wd,
                height: ht,
                encoding: "16UC1".into(),
                step: wd * 2,
                data: f
                    .depth_mm
                    .iter()
                    .flat_map(|d| d.to_le_bytes())
                    .collect::<Vec<u8>>()
                    .into(),
            };
            buf.clear();
            depth.encode(&mut buf).map_err(|x| x.to_string())?;
            put(&mut w, depth_ch, &buf)?;
            let colour = RawImage {
                timestamp: Some(ts),
                frame_id: "cam".into(),
                width: wd,
                height: ht,
                encoding: "rgb8".into(),
                step: wd * 3,
                data: f.colour.as_flattened().to_vec().into(),
            };
            buf.clear();
            colour.encode(&mut buf).map_err(|x| x.to_string())?;
            put(&mut w, colour_ch, &buf)?;
            let calib = CameraCalibration {
                timestamp: Some(ts),
                frame_id: "cam".into(),
                width: wd,
                height: ht,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                k: vec![k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
                r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: vec![
                    k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
                ],
            };
            buf.clear();
            calib.encode(&mut buf).map_err(|x| x.to_string())?;
            put(&mut w, calib_ch, &buf)?;
            let n = f.arms.len();
            let mut transforms = vec![tf("world", "cam", &f.world_from_cam, ts)];
            for a in &f.arms {
                transforms.push(tf(
                    "world",
                    &base_frame_name(&a.name, n),
                    &a.world_from_base,
                    ts,
                ));
                transforms.push(tf(
                    &base_frame_name(&a.name, n),
                    &ee_frame_name(&a.name, n),
                    &a.base_from_ee,
                    ts,
                ));
            }
            buf.clear();
            FrameTransforms { transforms }
                .encode(&mut buf)
                .map_err(|x| x.to_string())?;
            put(&mut w, tf_ch, &buf)?;
            let state = serde_json::to_vec(&ArmsMessage {
                arms: f.arms.clone(),
            })
            .map_err(|x| x.to_string())?;
            put(&mut w, state_ch, &state)?;
            put(&mut w, action_ch, &state)?;
        }
        w.finish().map_err(e)?;
    }
    Ok(cursor.into_inner())
}

/// `setup.toml` of the bundle in `dir`, parsed and checked: the values the
/// TOML types cannot check too (the rate, the replay count and the camera
/// profile: intrinsics, depth range, processing, exactly as a profile file
/// is checked).
pub fn read_setup(dir: &Path) -> Result<Setup, SourceError> {
    let path = dir.join("setup.toml");
    let field = |field: &str, what: String| SourceError::Field {
        path: path.clone(),
        field: field.into(),
        frame: None,
        what,
    };
    let text =
        crate::fsutil::read_regular_to_string(&path, TEXT_FILE_BYTES).map_err(io_err(&path))?;
    let setup: Setup = toml::from_str(&text).map_err(|e| field("toml", e.to_string()))?;
    iso_from_rows(&setup.camera.calibration).map_err(|w| field("camera.calibration", w))?;
    iso_from_rows(&setup.base.world_from_mobile_base)
        .map_err(|w| field("base.world_from_mobile_base", w))?;
    check_setup(&setup).map_err(|(f, w)| field(f, w))?;
    Ok(setup)
}

/// Largest pose translation a bundle may hold (metres): a robot's
/// workspace is metres across; 1 km is far beyond any, 1e300 is a corrupt file.
pub const MAX_POSE_M: f64 = 1000.0;

/// Highest recording rate (frames per second): depth cameras stream at
/// 5 to 90, a policy runs at 5 to 50.
pub const MAX_RATE_HZ: f64 = 1000.0;

/// Largest joint value (radians) a recorded arm may report: two turns
/// either way (the UR5e's joints span ±2π).
pub const MAX_JOINT_RAD: f64 = 4.0 * std::f64::consts::PI;

/// Largest gripper width (metres) a recording may hold.
pub const MAX_GRIPPER_WIDTH_M: f64 = 1.0;

/// One recorded arm state and action: finite, joints within
/// [`MAX_JOINT_RAD`], widths in `[0, MAX_GRIPPER_WIDTH_M]` (the poses were
/// bounded when they were read).
fn check_arm_frame(a: &ArmFrame) -> Result<(), String> {
    if let Some((j, q)) = a
        .joints
        .iter()
        .enumerate()
        .find(|(_, q)| !(q.is_finite() && q.abs() <= MAX_JOINT_RAD))
    {
        return Err(format!(
            "joint {j} = {q} rad: not within ±{MAX_JOINT_RAD:.3}"
        ));
    }
    for (what, w) in [
        ("gripper_width", a.gripper_width),
        ("action_gripper_width", a.action_gripper_width),
    ] {
        if !(w.is_finite() && (0.0..=MAX_GRIPPER_WIDTH_M).contains(&w)) {
            return Err(format!(
                "{what} = {w} m: not within 0..{MAX_GRIPPER_WIDTH_M}"
            ));
        }
    }
    Ok(())
}

fn check_setup(setup: &Setup) -> Result<(), (&'static str, String)> {
    if setup.robot != SNAPSHOT_RIG && !crate::robot::builtin_rig_names().any(|n| n == setup.robot) {
        return Err((
            "robot",
            format!(
                "'{}': a built-in rig ({}) or \"{SNAPSHOT_RIG}\", the bundle's own copy of its rig",
                setup.robot,
                crate::robot::builtin_rig_names()
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }
    if !(setup.rate_hz.is_finite() && setup.rate_hz > 0.0 && setup.rate_hz <= MAX_RATE_HZ) {
        return Err((
            "rate_hz",
            format!(
                "{}: must be a number of frames per second in (0, {MAX_RATE_HZ}]",
                setup.rate_hz
            ),
        ));
    }
    if !(1..=3).contains(&setup.replays) {
        return Err((
            "replays",
            format!("{}: a bundle holds 1 to 3 recordings", setup.replays),
        ));
    }
    let p = &setup.camera.profile;
    p.intrinsics
        .validate()
        .map_err(|w| ("camera.profile.intrinsics", w))?;
    p.depth_range
        .validate()
        .map_err(|w| ("camera.profile.depth_range", w))?;
    p.processing()
        .validate(&p.intrinsics)
        .map_err(|w| ("camera.profile.processing", w))?;
    Ok(())
}

/// Largest text file of a bundle (setup, annotation, poses, view files).
const TEXT_FILE_BYTES: u64 = crate::fsutil::MAX_TEXT_BYTES;

/// [`read_mcap`] with its chunk CRCs checked, and a panic inside the mcap
/// crate on a corrupt file turned into an error naming the file (a
/// corrupt file is the user's to fix, never a crash).
fn read_mcap_guarded(bytes: &[u8], setup: &Setup, path: &Path) -> Result<Recording, SourceError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        read_mcap(bytes, setup, path)
    }))
    .unwrap_or_else(|panic| {
        let why = panic
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| panic.downcast_ref::<&str>().copied())
            .unwrap_or("unknown");
        Err(SourceError::Field {
            path: path.into(),
            field: "mcap".into(),
            frame: None,
            what: format!("corrupt MCAP file (the reader failed: {why})"),
        })
    })
}

/// Checks an MCAP file's whole-file CRCs (MCAP specification, "Footer"
/// and "Data End"): the data section's CRC32 (file start up to the Data
/// End record) and the summary's (summary start through the footer's
/// `summary_offset_start`), where the writer stored them (non-zero). The
/// mcap crate's reader checks only chunk CRCs, and a flipped byte in the
/// summary or outside chunks would pass it.
fn verify_mcap_crcs(bytes: &[u8]) -> Result<(), String> {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    // footer: opcode 0x02, length 20, summary_start, summary_offset_start, summary_crc
    const FOOTER: usize = 1 + 8 + 8 + 8 + 4;
    // data end: opcode 0x0F, length 4, data_section_crc
    const DATA_END: usize = 1 + 8 + 4;
    let n = bytes.len();
    if n < 2 * MAGIC.len() + FOOTER + DATA_END || &bytes[n - MAGIC.len()..] != MAGIC {
        return Err("no MCAP end magic (truncated file?)".into());
    }
    let f = n - MAGIC.len() - FOOTER;
    let u64_at = |i: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&bytes[i..i + 8]);
        u64::from_le_bytes(b)
    };
    let u32_at = |i: usize| {
        let mut b = [0u8; 4];
        b.copy_from_slice(&bytes[i..i + 4]);
        u32::from_le_bytes(b)
    };
    if bytes[f] != 0x02 || u64_at(f + 1) != 20 {
        return Err("no MCAP footer record before the end magic".into());
    }
    let summary_start = u64_at(f + 9);
    let summary_crc = u32_at(f + 25);
    let data_end_at = if summary_start == 0 {
        f
    } else {
        let s = usize::try_from(summary_start)
            .ok()
            .filter(|s| *s >= MAGIC.len() + DATA_END && *s <= f)
            .ok_or_else(|| format!("footer: summary start {summary_start} outside the file"))?;
        if summary_crc != 0 && crc32fast::hash(&bytes[s..f + 25]) != summary_crc {
            return Err("summary CRC mismatch (the file is corrupt)".into());
        }
        s
    } - DATA_END;
    if bytes[data_end_at] != 0x0F || u64_at(data_end_at + 1) != 4 {
        return Err("no Data End record before the summary".into());
    }
    let data_crc = u32_at(data_end_at + 9);
    if data_crc != 0 && crc32fast::hash(&bytes[..data_end_at]) != data_crc {
        return Err("data section CRC mismatch (the file is corrupt)".into());
    }
    Ok(())
}

/// Decodes one recording from MCAP bytes, checking every frame against the
/// setup; `path` names the file in errors.
fn read_mcap(bytes: &[u8], setup: &Setup, path: &Path) -> Result<Recording, SourceError> {
    let bad = |field: &str, frame: Option<usize>, what: String| SourceError::Field {
        path: path.into(),
        field: field.into(),
        frame,
        what,
    };
    let k = &setup.camera.profile.intrinsics;
    let pixels = (k.width * k.height) as usize;
    let mut depth: Vec<Vec<u16>> = Vec::new();
    let mut colour: Vec<Vec<Rgb>> = Vec::new();
    let mut cams: Vec<Isometry3<f64>> = Vec::new();
    let mut arms: Vec<Vec<ArmFrame>> = Vec::new();
    verify_mcap_crcs(bytes).map_err(|w| bad("mcap", None, w))?;
    // chunk CRCs checked: a flipped byte inside a chunk is an error, not corrupt depth
    let stream =
        mcap::MessageStream::new_with_options(bytes, mcap::read::Options::ValidateChunkCrcs.into())
            .map_err(|e| bad("mcap", None, e.to_string()))?;
    for msg in stream {
        let msg = msg.map_err(|e| bad("mcap", None, e.to_string()))?;
        let topic = msg.channel.topic.as_str();
        let frame = Some(msg.sequence as usize);
        match topic {
            "/camera/depth" | "/camera/color" => {
                let img = RawImage::decode(&msg.data[..])
                    .map_err(|e| bad(topic, frame, e.to_string()))?;
                if img.width != k.width || img.height != k.height {
                    return Err(bad(
                        topic,
                        frame,
                        format!(
                            "image is {}x{}, camera profile says {}x{}",
                            img.width, img.height, k.width, k.height
                        ),
                    ));
                }
                if topic == "/camera/depth" {
                    if img.encoding != "16UC1" || img.data.len() != pixels * 2 {
                        return Err(bad(
                            topic,
                            frame,
                            format!(
                                "expected 16UC1 with {} bytes, got {} with {}",
                                pixels * 2,
                                img.encoding,
                                img.data.len()
                            ),
                        ));
                    }
                    depth.push(
                        img.data
                            .chunks_exact(2)
                            .map(|b| u16::from_le_bytes([b[0], b[1]]))
                            .collect(),
                    );
                } else {
                    if img.encoding != "rgb8" || img.data.len() != pixels * 3 {
                        return Err(bad(
                            topic,
                            frame,
                            format!(
                                "expected rgb8 with {} bytes, got {} with {}",
                                pixels * 3,
                                img.encoding,
                                img.data.len()
                            ),
                        ));
                    }
                    colour.push(
                        img.data
                            .chunks_exact(3)
                            .map(|b| [b[0], b[1], b[2]])
                            .collect(),
                    );
                }
            }
            "/tf" => {
                let t = FrameTransforms::decode(&msg.data[..])
                    .map_err(|e| bad(topic, frame, e.to_string()))?;
                let cam = t
                    .transforms
                    .iter()
                    .find(|x| x.parent_frame_id == "world" && x.child_frame_id == "cam");
                let cam =
                    cam.ok_or_else(|| bad(topic, frame, "no world -> cam transform".into()))?;
                let (Some(tr), Some(q)) = (&cam.translation, &cam.rotation) else {
                    return Err(bad(
                        topic,
                        frame,
                        "world -> cam transform without translation or rotation".into(),
                    ));
                };
                let vals = [tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w];
                if vals.iter().any(|v| !v.is_finite()) {
                    return Err(bad(topic, frame, "world -> cam transform has a NaN".into()));
                }
                if [tr.x, tr.y, tr.z].iter().any(|v| v.abs() > MAX_POSE_M) {
                    return Err(bad(
                        topic,
                        frame,
                        format!("world -> cam translation lies beyond {MAX_POSE_M} m"),
                    ));
                }
                let rot = unit_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
                cams.push(Isometry3::from_parts(
                    Translation3::new(tr.x, tr.y, tr.z),
                    rot,
                ));
            }
            "/robot/state" => {
                let m: ArmsMessage = serde_json::from_slice(&msg.data)
                    .map_err(|e| bad(topic, frame, e.to_string()))?;
                for a in &m.arms {
                    check_arm_frame(a)
                        .map_err(|w| bad(topic, frame, format!("arm {}: {w}", a.name)))?;
                }
                arms.push(m.arms);
            }
            _ => {}
        }
    }
    let n = depth.len();
    for (what, len) in [
        ("/camera/color", colour.len()),
        ("/tf", cams.len()),
        ("/robot/state", arms.len()),
    ] {
        if len != n {
            return Err(bad(
                what,
                None,
                format!("{len} messages, but /camera/depth has {n} frames"),
            ));
        }
    }
    let frames = depth
        .into_iter()
        .zip(colour)
        .zip(cams)
        .zip(arms)
        .map(|(((depth_mm, colour), world_from_cam), arms)| Frame {
            depth_mm,
            colour,
            world_from_cam,
            arms,
        })
        .collect();
    Ok(Recording { frames })
}

/// A unit quaternion from `q`, bit-exact when `q` already has unit norm (as
/// written by this module), renormalised otherwise.
fn unit_quaternion(q: nalgebra::Quaternion<f64>) -> UnitQuaternion<f64> {
    if (q.norm_squared() - 1.0).abs() < 1e-12 {
        UnitQuaternion::new_unchecked(q)
    } else {
        UnitQuaternion::from_quaternion(q)
    }
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> SourceError + '_ {
    move |source| SourceError::Io {
        path: path.into(),
        error: source,
    }
}

impl Bundle {
    /// Number of frames (of the first recording).
    pub fn frame_count(&self) -> usize {
        self.recordings.first().map_or(0, |r| r.frames.len())
    }

    /// Checks internal consistency (the same checks the reader applies).
    pub fn validate(&self, dir: &Path) -> Result<(), SourceError> {
        let field =
            |file: &str, field: &str, frame: Option<usize>, what: String| SourceError::Field {
                path: dir.join(file),
                field: field.into(),
                frame,
                what,
            };
        if (self.setup.robot == SNAPSHOT_RIG) != self.rig.is_some() {
            return Err(field(
                "setup.toml",
                "robot",
                None,
                format!(
                    "says '{}' but the bundle {} a rig copy",
                    self.setup.robot,
                    if self.rig.is_some() {
                        "holds"
                    } else {
                        "has no"
                    }
                ),
            ));
        }
        let n = self.frame_count();
        if self.recordings.is_empty() || self.recordings.len() > 3 {
            return Err(field(
                "setup.toml",
                "replays",
                None,
                format!("need 1 to 3 recordings, have {}", self.recordings.len()),
            ));
        }
        if self.setup.replays != self.recordings.len() {
            return Err(field(
                "setup.toml",
                "replays",
                None,
                format!(
                    "says {}, bundle has {} recordings",
                    self.setup.replays,
                    self.recordings.len()
                ),
            ));
        }
        for (r, rec) in self.recordings.iter().enumerate() {
            if rec.frames.len() != n {
                return Err(field(
                    &recording_name(r),
                    "frames",
                    None,
                    format!(
                        "{} frames, but {} has {n}",
                        rec.frames.len(),
                        recording_name(0)
                    ),
                ));
            }
        }
        self.annotation
            .validate(n)
            .map_err(|w| field("annotation.json", "annotations", None, w))?;
        let ids: Vec<u32> = self.objects.iter().map(|o| o.id).collect();
        let masks: Vec<u32> = self.annotation.masks.keys().copied().collect();
        if ids != masks {
            return Err(field(
                "annotation.json",
                "masks",
                None,
                format!("objects {ids:?} do not match masks {masks:?}"),
            ));
        }
        let pixels = (self.setup.camera.profile.intrinsics.width
            * self.setup.camera.profile.intrinsics.height) as usize;
        for o in &self.objects {
            if o.cam_from_obj.len() != n {
                return Err(field(
                    &format!("poses/{}", o.id),
                    "poses",
                    None,
                    format!(
                        "{} pose files, recording has {n} frames",
                        o.cam_from_obj.len()
                    ),
                ));
            }
            if o.mask.len() != pixels {
                return Err(field(
                    &format!("masks/{}.png", o.id),
                    "size",
                    None,
                    format!("{} pixels, camera has {pixels}", o.mask.len()),
                ));
            }
        }
        for (i, v) in self.empty_scene.views.iter().enumerate() {
            let d = scan_view_dir(i);
            let vk = v.intrinsics(&self.setup.camera.profile.intrinsics);
            let pixels = (vk.width * vk.height) as usize;
            if v.depth_mm.len() != pixels || v.colour.len() != pixels {
                return Err(field(
                    &d,
                    "size",
                    None,
                    format!(
                        "{} depth and {} colour pixels, camera has {pixels}",
                        v.depth_mm.len(),
                        v.colour.len()
                    ),
                ));
            }
            let names: Vec<&str> = v.arms.iter().map(|a| a.name.as_str()).collect();
            let want: Vec<&str> = self.annotation.arms.iter().map(String::as_str).collect();
            if names != want {
                return Err(field(
                    &format!("{d}/view.json"),
                    "arms",
                    None,
                    format!("arms {names:?}, annotation.json has {want:?}"),
                ));
            }
        }
        Ok(())
    }

    /// Writes the bundle to `dir` (which must not exist): everything goes
    /// into a temporary sibling directory renamed into place at the end, so
    /// a failure leaves no half-written bundle.
    pub fn write(&self, dir: &Path) -> Result<(), SourceError> {
        self.validate(dir)?;
        write_dir_atomically(dir, |tmp| self.write_into(tmp))
    }

    /// Writes what a recording on the robot produces, the bundle less its
    /// annotation, masks, templates and poses: `setup.toml`, replay 0's
    /// `recording.mcap` and `empty_scene/` (with its views), into `dir`
    /// (which must not exist), through a temporary sibling renamed into
    /// place. [`Bundle::read_recording`] reads it back.
    pub fn write_recorded(
        dir: &Path,
        setup: &Setup,
        recording: &Recording,
        empty_scene: &EmptyScene,
        rig: Option<&RigSnapshot>,
    ) -> Result<(), SourceError> {
        if (setup.robot == SNAPSHOT_RIG) != rig.is_some() {
            return Err(SourceError::Field {
                path: dir.join("setup.toml"),
                field: "robot".into(),
                frame: None,
                what: format!("says '{}', and the rig copy does not agree", setup.robot),
            });
        }
        let k = &setup.camera.profile.intrinsics;
        let px = (k.width * k.height) as usize;
        let bad = |field: &str, frame: Option<usize>, what: String| SourceError::Field {
            path: dir.into(),
            field: field.into(),
            frame,
            what,
        };
        if recording.frames.is_empty() {
            return Err(bad("recording", None, "no frames".into()));
        }
        for (t, f) in recording.frames.iter().enumerate() {
            if f.depth_mm.len() != px || f.colour.len() != px {
                return Err(bad(
                    "recording",
                    Some(t),
                    format!(
                        "{} depth and {} colour pixels for a {}x{} camera",
                        f.depth_mm.len(),
                        f.colour.len(),
                        k.width,
                        k.height
                    ),
                ));
            }
        }
        if empty_scene.depth_mm.len() != px || empty_scene.colour.len() != px {
            return Err(bad(
                "empty_scene",
                None,
                format!("not {}x{}", k.width, k.height),
            ));
        }
        write_dir_atomically(dir, |tmp| {
            write_recorded_into(
                tmp,
                setup,
                std::slice::from_ref(recording),
                empty_scene,
                rig,
            )
        })
    }

    fn write_into(&self, tmp: &Path) -> Result<(), SourceError> {
        let enc = encode_err;
        write_recorded_into(
            tmp,
            &self.setup,
            &self.recordings,
            &self.empty_scene,
            self.rig.as_ref(),
        )?;
        for sub in ["masks", "objects", "poses"] {
            std::fs::create_dir_all(tmp.join(sub)).map_err(io_err(tmp))?;
        }
        let put = |rel: &str, bytes: &[u8]| {
            std::fs::write(tmp.join(rel), bytes).map_err(io_err(&tmp.join(rel)))
        };
        let ann = serde_json::to_string_pretty(&self.annotation)
            .map_err(|e| enc(&tmp.join("annotation.json"))(e.to_string()))?;
        put("annotation.json", ann.as_bytes())?;
        let k = &self.setup.camera.profile.intrinsics;
        for o in &self.objects {
            let mask = format!("masks/{}.png", o.id);
            put(
                &mask,
                &encode_png(k.width, k.height, PngKind::Grey8, &o.mask)
                    .map_err(enc(&tmp.join(&mask)))?,
            )?;
            write_ply(
                &tmp.join(format!("objects/{}.ply", o.id)),
                &o.template,
                PlyFormat::BinaryLittleEndian,
            )
            .map_err(|e| SourceError::Field {
                path: tmp.join("objects"),
                field: "template".into(),
                frame: None,
                what: e.to_string(),
            })?;
            let pdir = tmp.join(format!("poses/{}", o.id));
            std::fs::create_dir_all(&pdir).map_err(io_err(&pdir))?;
            for (f, p) in o.cam_from_obj.iter().enumerate() {
                let rows = rows_from_iso(p);
                let text: String = rows
                    .iter()
                    .map(|r| format!("{:.9} {:.9} {:.9} {:.9}\n", r[0], r[1], r[2], r[3]))
                    .collect();
                put(&format!("poses/{}/{f:06}.txt", o.id), text.as_bytes())?;
            }
        }
        Ok(())
    }

    /// Reads only `setup.toml` and replay `k`'s MCAP of the bundle in `dir`
    /// (a bundle just recorded on the robot has no annotation yet), checked
    /// as [`Bundle::read`] checks them.
    pub fn read_recording(dir: &Path, k: usize) -> Result<(Setup, Recording), SourceError> {
        let setup = read_setup(dir)?;
        let p = dir.join(recording_name(k));
        let bytes =
            crate::fsutil::read_regular(&p, crate::fsutil::MAX_FILE_BYTES).map_err(io_err(&p))?;
        let rec = read_mcap_guarded(&bytes, &setup, &p)?;
        Ok((setup, rec))
    }

    /// Reads and validates a bundle; the first problem is one error naming
    /// the file, the field and (where it applies) the frame.
    pub fn read(dir: &Path) -> Result<Self, SourceError> {
        // setup.toml first: a directory that is not a bundle is named by it
        read_setup(dir)?;
        let ap = dir.join("annotation.json");
        let text =
            crate::fsutil::read_regular_to_string(&ap, TEXT_FILE_BYTES).map_err(io_err(&ap))?;
        let annotation: Annotation =
            serde_json::from_str(&text).map_err(|e| SourceError::Field {
                path: ap.clone(),
                field: "json".into(),
                frame: None,
                what: e.to_string(),
            })?;
        let bundle = Self::read_with(dir, annotation)?;
        bundle.validate(dir)?;
        Ok(bundle)
    }

    /// Reads a bundle that may still lack its annotation (after `record`,
    /// `import rosbag` and `import object`, before `annotate`): with
    /// annotation.json, exactly as [`Self::read`]; without it, the objects
    /// found under `objects/`, `masks/` and `poses/` (each needs all three:
    /// `objects/ID.ply`, `masks/ID.png`, `poses/ID/`) and an annotation with
    /// those masks, the recording's arms and no segments. Every file is
    /// checked as [`Self::read`] checks it; the segments are not, and
    /// `complete` is `false`.
    pub fn read_draft(dir: &Path) -> Result<DraftBundle, SourceError> {
        read_setup(dir)?;
        if dir.join("annotation.json").exists() {
            return Ok(DraftBundle {
                bundle: Self::read(dir)?,
                complete: true,
            });
        }
        let ids = discover_objects(dir)?;
        let annotation = Annotation {
            masks: ids
                .iter()
                .map(|id| (*id, format!("masks/{id}.png")))
                .collect(),
            arms: Vec::new(),
            annotations: Vec::new(),
        };
        let mut bundle = Self::read_with(dir, annotation)?;
        // the arms the recording holds (read once, by read_with)
        bundle.annotation.arms = bundle
            .recordings
            .first()
            .and_then(|r| r.frames.first())
            .map(|f| f.arms.iter().map(|a| a.name.clone()).collect())
            .unwrap_or_default();
        Ok(DraftBundle {
            bundle,
            complete: false,
        })
    }

    /// Reads every file of the bundle at `dir` for `annotation` (its masks
    /// name the objects), without [`Self::validate`].
    fn read_with(dir: &Path, annotation: Annotation) -> Result<Self, SourceError> {
        let field =
            |file: PathBuf, field: &str, frame: Option<usize>, what: String| SourceError::Field {
                path: file,
                field: field.into(),
                frame,
                what,
            };
        let text = |rel: &str| {
            crate::fsutil::read_regular_to_string(&dir.join(rel), TEXT_FILE_BYTES)
                .map_err(io_err(&dir.join(rel)))
        };
        let setup = read_setup(dir)?;
        let mut recordings = Vec::new();
        for r in 0..setup.replays {
            let p = dir.join(recording_name(r));
            let bytes = crate::fsutil::read_regular(&p, crate::fsutil::MAX_FILE_BYTES)
                .map_err(io_err(&p))?;
            recordings.push(read_mcap_guarded(&bytes, &setup, &p)?);
        }
        let n = recordings.first().map_or(0, |r| r.frames.len());
        let k = &setup.camera.profile.intrinsics;
        let mut objects = Vec::new();
        for (&id, mask_rel) in &annotation.masks {
            if !crate::fsutil::stays_inside(mask_rel) {
                return Err(field(
                    dir.join("annotation.json"),
                    &format!("masks.{id}"),
                    None,
                    format!(
                        "{mask_rel:?}: a mask path must stay inside the bundle (relative, no ..)"
                    ),
                ));
            }
            let mp = dir.join(mask_rel);
            let png = read_png(&mp).map_err(|w| field(mp.clone(), "mask", None, w))?;
            if png.width != k.width || png.height != k.height || png.kind != PngKind::Grey8 {
                return Err(field(
                    mp,
                    "mask",
                    Some(0),
                    format!(
                        "mask is {}x{} {:?}, camera is {}x{} (8-bit grey expected)",
                        png.width, png.height, png.kind, k.width, k.height
                    ),
                ));
            }
            let on = png.bytes.iter().filter(|v| **v > 0).count();
            if on == 0 || on * 10 > png.bytes.len() * 9 {
                return Err(field(
                    mp,
                    "mask",
                    Some(0),
                    format!(
                        "{on} of {} pixels set: a first-frame object mask must mark the object, not {}",
                        png.bytes.len(),
                        if on == 0 {
                            "nothing"
                        } else {
                            "the whole image"
                        }
                    ),
                ));
            }
            let tp = dir.join(format!("objects/{id}.ply"));
            let template =
                read_ply(&tp).map_err(|e| field(tp.clone(), "template", None, e.to_string()))?;
            let bad_points = template.xyz.iter().filter(|p| !p.is_finite()).count();
            if template.is_empty() || bad_points > 0 {
                return Err(field(
                    tp,
                    "template",
                    None,
                    format!(
                        "{} points, {bad_points} of them NaN or infinite: a template needs finite points",
                        template.len()
                    ),
                ));
            }
            let mut cam_from_obj = Vec::with_capacity(n);
            for f in 0..n {
                cam_from_obj.push(read_pose_file(
                    &dir.join(format!("poses/{id}/{f:06}.txt")),
                    f,
                )?);
            }
            // every .txt there must be one of the frames' (000123.txt, below
            // the frame count): another one is a pose of something else
            let pdir = dir.join(format!("poses/{id}"));
            let entries = std::fs::read_dir(&pdir).map_err(io_err(&pdir))?;
            let mut extra: Vec<String> = entries
                .filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|name| name.ends_with(".txt"))
                .filter(|name| {
                    let frame = name
                        .strip_suffix(".txt")
                        .filter(|s| s.len() == 6)
                        .and_then(|s| s.parse::<usize>().ok());
                    frame.is_none_or(|f| f >= n)
                })
                .collect();
            extra.sort();
            if let Some(first) = extra.first() {
                return Err(field(
                    pdir.join(first),
                    "pose",
                    None,
                    format!(
                        "{} pose file(s) beyond the {n} recorded frames' 000000.txt .. {:06}.txt (first: {first})",
                        extra.len(),
                        n.saturating_sub(1)
                    ),
                ));
            }
            objects.push(ObjectTrack {
                id,
                template,
                mask: png.bytes,
                cam_from_obj,
            });
        }
        // one object's mask is not another's
        for (i, a) in objects.iter().enumerate() {
            for b in &objects[i + 1..] {
                let both = a
                    .mask
                    .iter()
                    .zip(&b.mask)
                    .filter(|(x, y)| **x > 0 && **y > 0)
                    .count();
                let smaller = [&a.mask, &b.mask]
                    .map(|m| m.iter().filter(|v| **v > 0).count())
                    .into_iter()
                    .min()
                    .unwrap_or(0);
                if both * 2 > smaller {
                    return Err(field(
                        dir.join("annotation.json"),
                        &format!("masks.{}", b.id),
                        Some(0),
                        format!(
                            "the masks of objects {} and {} share {both} of the smaller's {smaller} pixels: \
                             each mask must mark its own object",
                            a.id, b.id
                        ),
                    ));
                }
            }
        }
        // pose tracks only for annotated objects
        let pdir = dir.join("poses");
        if pdir.is_dir() {
            for e in std::fs::read_dir(&pdir).map_err(io_err(&pdir))? {
                let e = e.map_err(io_err(&pdir))?;
                let name = e.file_name().to_string_lossy().into_owned();
                let known = name
                    .parse::<u32>()
                    .is_ok_and(|id| annotation.masks.contains_key(&id));
                if !known {
                    return Err(field(
                        pdir.join(&name),
                        "poses",
                        None,
                        format!(
                            "poses for object {name:?}, which annotation.json's masks do not name"
                        ),
                    ));
                }
            }
        }
        let read_img_of = |k: &crate::camera::PinholeIntrinsics,
                           rel: &str,
                           kind: PngKind|
         -> Result<Vec<u8>, SourceError> {
            let p = dir.join(rel);
            let png = read_png(&p).map_err(|w| field(p.clone(), "image", None, w))?;
            if png.width != k.width || png.height != k.height || png.kind != kind {
                return Err(field(
                    p,
                    "image",
                    None,
                    format!(
                        "{}x{} {:?}, camera is {}x{} ({kind:?} expected)",
                        png.width, png.height, png.kind, k.width, k.height
                    ),
                ));
            }
            Ok(png.bytes)
        };
        let depth =
            |k: &crate::camera::PinholeIntrinsics, rel: &str| -> Result<Vec<u16>, SourceError> {
                Ok(read_img_of(k, rel, PngKind::Grey16)?
                    .chunks_exact(2)
                    .map(|b| u16::from_be_bytes([b[0], b[1]]))
                    .collect())
            };
        let colour =
            |k: &crate::camera::PinholeIntrinsics, rel: &str| -> Result<Vec<Rgb>, SourceError> {
                Ok(read_img_of(k, rel, PngKind::Rgb8)?
                    .chunks_exact(3)
                    .map(|b| [b[0], b[1], b[2]])
                    .collect())
            };
        // further views: 00, 01, … with no gap
        let mut views = Vec::new();
        while dir.join(scan_view_dir(views.len())).is_dir() {
            let d = scan_view_dir(views.len());
            let jp = dir.join(format!("{d}/view.json"));
            let mut v: ScanView = serde_json::from_str(&text(&format!("{d}/view.json"))?)
                .map_err(|e| field(jp.clone(), "json", None, e.to_string()))?;
            if let Some(c) = &v.camera {
                c.intrinsics
                    .validate()
                    .map_err(|w| field(jp.clone(), "camera.intrinsics", None, w))?;
                c.depth_range
                    .validate()
                    .map_err(|w| field(jp.clone(), "camera.depth_range", None, w))?;
            }
            let vk = v.intrinsics(k);
            v.depth_mm = depth(&vk, &format!("{d}/depth.png"))?;
            v.colour = colour(&vk, &format!("{d}/colour.png"))?;
            views.push(v);
        }
        let vdir = dir.join("empty_scene/views");
        if vdir.is_dir() {
            let entries = std::fs::read_dir(&vdir).map_err(io_err(&vdir))?.count();
            if entries != views.len() {
                return Err(field(
                    vdir,
                    "views",
                    None,
                    format!(
                        "{entries} entries, but only 00..{:02} read: views are numbered 00, 01, … without a gap",
                        views.len().saturating_sub(1)
                    ),
                ));
            }
        }
        let empty_scene = EmptyScene {
            depth_mm: depth(k, "empty_scene/depth.png")?,
            colour: colour(k, "empty_scene/colour.png")?,
            views,
        };
        let rig = if setup.robot == SNAPSHOT_RIG {
            // the copy is read and checked as generation will load it
            bundle_rig(dir, &setup)?;
            let d = dir.join(SNAPSHOT_DIR);
            Some(RigSnapshot::read_dir(&d).map_err(|e| SourceError::Field {
                path: d,
                field: "rig".into(),
                frame: None,
                what: e.to_string(),
            })?)
        } else {
            None
        };
        Ok(Bundle {
            setup,
            annotation,
            recordings,
            objects,
            empty_scene,
            rig,
        })
    }
}

/// A bundle read by [`Bundle::read_draft`].
#[derive(Debug, Clone)]
pub struct DraftBundle {
    /// The bundle; without annotation.json its annotation has no segments.
    pub bundle: Bundle,
    /// Whether annotation.json was there (and the bundle passed [`Bundle::read`]).
    pub complete: bool,
}

/// Object ids of a bundle without annotation.json: those of
/// `objects/ID.ply`, `masks/ID.png` and `poses/ID/`, each of which must
/// have the other two; the error names the first that lacks one.
fn discover_objects(dir: &Path) -> Result<Vec<u32>, SourceError> {
    let mut found: std::collections::BTreeMap<u32, [bool; 3]> = Default::default();
    for (slot, sub, ext) in [
        (0, "objects", Some("ply")),
        (1, "masks", Some("png")),
        (2, "poses", None),
    ] {
        let d = dir.join(sub);
        if !d.is_dir() {
            continue;
        }
        for e in std::fs::read_dir(&d).map_err(io_err(&d))? {
            let e = e.map_err(io_err(&d))?;
            let name = e.file_name().to_string_lossy().into_owned();
            let stem = match ext {
                Some(x) => name.strip_suffix(&format!(".{x}")),
                None => Some(name.as_str()),
            };
            // hidden files (an editor's, a staging directory) are not objects
            if name.starts_with('.') {
                continue;
            }
            match stem
                .and_then(|s| s.parse::<u32>().ok())
                .filter(|id| *id > 0)
            {
                Some(id) => found.entry(id).or_default()[slot] = true,
                None => {
                    return Err(SourceError::Field {
                        path: d.join(&name),
                        field: sub.into(),
                        frame: None,
                        what: format!(
                            "not an object file: expected {sub}/ID{} with ID 1, 2, …",
                            ext.map(|x| format!(".{x}")).unwrap_or("/".into())
                        ),
                    });
                }
            }
        }
    }
    for (id, has) in &found {
        let names = [
            format!("objects/{id}.ply"),
            format!("masks/{id}.png"),
            format!("poses/{id}/"),
        ];
        let roles = ["its template", "its first-frame mask", "its poses"];
        if let Some(k) = has.iter().position(|h| !h) {
            let present: Vec<&str> = names
                .iter()
                .zip(has)
                .filter(|(_, h)| **h)
                .map(|(n, _)| n.as_str())
                .collect();
            return Err(SourceError::Field {
                path: dir.into(),
                field: format!("object {id}"),
                frame: None,
                what: format!(
                    "has {} but no {} ({}): r2rgen import object writes all three",
                    present.join(" and "),
                    names[k],
                    roles[k]
                ),
            });
        }
    }
    Ok(found.into_keys().collect())
}

/// Reads one pose file: 16 numbers, a rigid 4x4 `cam_from_obj` in rows
/// (FoundationPose's `ob_in_cam/*.txt`, metres); `frame` names the frame in errors.
pub fn read_pose_file(path: &Path, frame: usize) -> Result<Isometry3<f64>, SourceError> {
    let field = |what: String| SourceError::Field {
        path: path.into(),
        field: "pose".into(),
        frame: Some(frame),
        what,
    };
    let t = crate::fsutil::read_regular_to_string(path, TEXT_FILE_BYTES)
        .map_err(|e| field(format!("missing or unreadable: {e}")))?;
    let vals: Vec<f64> = t
        .split_whitespace()
        .map(|s| s.parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| field(format!("not a number: {e}")))?;
    if vals.len() != 16 {
        return Err(field(format!(
            "expected 16 numbers (4x4), got {}",
            vals.len()
        )));
    }
    let rows: [[f64; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| vals[r * 4 + c]));
    iso_from_rows(&rows).map_err(field)
}

/// Runs `write` on a temporary sibling of `dir` (which must not exist) and
/// renames it into place; on failure the temporary directory is removed.
pub(crate) fn write_dir_atomically(
    dir: &Path,
    write: impl FnOnce(&Path) -> Result<(), SourceError>,
) -> Result<(), SourceError> {
    if dir.exists() {
        return Err(SourceError::Field {
            path: dir.into(),
            field: "output".into(),
            frame: None,
            what: "already exists; choose a new directory".into(),
        });
    }
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "bundle".into());
    let tmp = dir.with_file_name(format!(".{name}.tmp.{}", std::process::id()));
    let result = write(&tmp).and_then(|()| {
        std::fs::rename(&tmp, dir).map_err(|e| {
            if dir.exists() {
                // another run finished first: its bundle stays, ours goes
                SourceError::Field {
                    path: dir.into(),
                    field: "output".into(),
                    frame: None,
                    what: "another run wrote it while this one ran; choose a new directory".into(),
                }
            } else {
                io_err(dir)(e)
            }
        })
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

/// An encoder's failure for the file at `path`.
fn encode_err(path: &Path) -> impl Fn(String) -> SourceError + use<> {
    let p = path.to_path_buf();
    move |what: String| SourceError::Field {
        path: p.clone(),
        field: "encode".into(),
        frame: None,
        what,
    }
}

/// Writes `setup.toml`, the recordings and `empty_scene/` into `tmp`.
fn write_recorded_into(
    tmp: &Path,
    setup: &Setup,
    recordings: &[Recording],
    empty_scene: &EmptyScene,
    rig: Option<&RigSnapshot>,
) -> Result<(), SourceError> {
    let enc = encode_err;
    if let Some(r) = rig {
        let d = tmp.join(SNAPSHOT_DIR);
        r.write_into(&d).map_err(io_err(&d))?;
    }
    std::fs::create_dir_all(tmp.join("empty_scene")).map_err(io_err(tmp))?;
    let put = |rel: &str, bytes: &[u8]| {
        std::fs::write(tmp.join(rel), bytes).map_err(io_err(&tmp.join(rel)))
    };
    let text = toml::to_string(setup).map_err(|e| enc(&tmp.join("setup.toml"))(e.to_string()))?;
    put("setup.toml", text.as_bytes())?;
    for (r, rec) in recordings.iter().enumerate() {
        let name = recording_name(r);
        put(
            &name,
            &write_mcap(rec, setup).map_err(enc(&tmp.join(&name)))?,
        )?;
    }
    let k = &setup.camera.profile.intrinsics;
    put(
        "empty_scene/depth.png",
        &encode_depth_png(k.width, k.height, &empty_scene.depth_mm)
            .map_err(enc(&tmp.join("empty_scene")))?,
    )?;
    put(
        "empty_scene/colour.png",
        &encode_rgb_png(k.width, k.height, &empty_scene.colour)
            .map_err(enc(&tmp.join("empty_scene")))?,
    )?;
    for (i, v) in empty_scene.views.iter().enumerate() {
        let d = scan_view_dir(i);
        std::fs::create_dir_all(tmp.join(&d)).map_err(io_err(&tmp.join(&d)))?;
        let vk = v.intrinsics(k);
        put(
            &format!("{d}/depth.png"),
            &encode_depth_png(vk.width, vk.height, &v.depth_mm).map_err(enc(&tmp.join(&d)))?,
        )?;
        put(
            &format!("{d}/colour.png"),
            &encode_rgb_png(vk.width, vk.height, &v.colour).map_err(enc(&tmp.join(&d)))?,
        )?;
        let json =
            serde_json::to_string_pretty(v).map_err(|e| enc(&tmp.join(&d))(e.to_string()))?;
        put(&format!("{d}/view.json"), json.as_bytes())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_median_takes_returns_only_and_actions_are_the_next_states() {
        let d = median_depth(&[vec![0, 5, 7, 1], vec![0, 9, 7, 2], vec![3, 0, 7, 3]]);
        assert_eq!(d, [3, 9, 7, 2]);
        assert!(median_depth(&[]).is_empty());
        let frame = |x: f64, w: f64| Frame {
            depth_mm: vec![],
            colour: vec![],
            world_from_cam: Isometry3::identity(),
            arms: vec![ArmFrame {
                name: "arm".into(),
                joints: vec![],
                gripper_width: w,
                base_from_ee: Isometry3::translation(x, 0.0, 0.0),
                world_from_base: Isometry3::identity(),
                action_base_from_ee: Isometry3::translation(-9.0, 0.0, 0.0),
                action_gripper_width: -9.0,
            }],
        };
        let mut rec = Recording {
            frames: vec![frame(1.0, 0.1), frame(2.0, 0.2), frame(3.0, 0.3)],
        };
        rec.actions_from_next_states();
        let got: Vec<(f64, f64)> = rec
            .frames
            .iter()
            .map(|f| {
                let a = &f.arms[0];
                (a.action_base_from_ee.translation.x, a.action_gripper_width)
            })
            .collect();
        assert_eq!(got, [(2.0, 0.2), (3.0, 0.3), (3.0, 0.3)]);
    }
}
