//! ROS 2 bag import: a recording on a real robot, stored by `ros2 bag
//! record -s mcap`, becomes the recorded part of a source bundle (what
//! `r2rgen record` writes: `setup.toml`, `recording.mcap`, `empty_scene/`).
//!
//! Messages are CDR (the encapsulation header, then OMG CDR with
//! alignment relative to the payload), decoded with the `cdr-encoding`
//! crate (RustDDS's serializer, maintained, serde-based: the message
//! layouts below are plain structs in the field order of their published
//! `.msg` definitions). Read: `sensor_msgs/msg/Image` (depth `16UC1`
//! millimetres or `32FC1` metres; colour `rgb8`, `bgr8`, `rgba8`, `bgra8`
//! registered to depth), `sensor_msgs/msg/CameraInfo`,
//! `sensor_msgs/msg/JointState` and `tf2_msgs/msg/TFMessage` (`/tf` and
//! `/tf_static`).
//!
//! Time: every message's `header.stamp` (a zero stamp falls back to the
//! bag's log time). Frame `k` is the depth image nearest `t0 + k / rate`
//! (within half a period), `t0` the first depth image with colour and
//! joint states around it; its colour is the colour image nearest the
//! depth's stamp (within the tolerance); its joints are interpolated
//! linearly at the depth's stamp between the joint states before and
//! after it (each within the tolerance). The action of frame `k` is the
//! state of frame `k + 1`, the last frame holding, as `record` writes it.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::Serialize;

use super::SourceError;
use super::bundle::{ArmFrame, EmptyScene, Frame, Recording, robot_field};
use super::setup::{BaseSection, CameraSection, CameraSetup, Setup, rows_from_iso};
use crate::camera::CameraMount;
use crate::geom::Rgb;
use crate::robot::{CameraAttach, Rig, RigSnapshot};

/// ROS 2 message layouts, in the field order of their `.msg` files
/// (`builtin_interfaces`, `std_msgs`, `sensor_msgs`, `geometry_msgs`,
/// `tf2_msgs`, ROS 2 Humble and later).
pub mod msg {
    use serde::{Deserialize, Serialize};

    /// `builtin_interfaces/msg/Time`.
    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct Time {
        /// Seconds.
        pub sec: i32,
        /// Nanoseconds, 0..1e9.
        pub nanosec: u32,
    }

    impl Time {
        /// Nanoseconds since the epoch of its clock.
        pub fn ns(&self) -> i64 {
            self.sec as i64 * 1_000_000_000 + self.nanosec as i64
        }
    }

    /// `std_msgs/msg/Header`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct Header {
        /// Measurement time.
        pub stamp: Time,
        /// The frame the data is in.
        pub frame_id: String,
    }

    /// `sensor_msgs/msg/Image`; `data` borrowed from the message.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    pub struct Image<'a> {
        /// Stamp and optical frame.
        pub header: Header,
        /// Rows.
        pub height: u32,
        /// Columns.
        pub width: u32,
        /// Pixel encoding (`16UC1`, `32FC1`, `rgb8`, …).
        pub encoding: String,
        /// 1 when multi-byte pixels are big-endian.
        pub is_bigendian: u8,
        /// Bytes per row.
        pub step: u32,
        /// Pixels, row-major.
        #[serde(borrow)]
        pub data: &'a [u8],
    }

    /// `sensor_msgs/msg/RegionOfInterest`.
    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct RegionOfInterest {
        /// Left column.
        pub x_offset: u32,
        /// Top row.
        pub y_offset: u32,
        /// Rows.
        pub height: u32,
        /// Columns.
        pub width: u32,
        /// Rectify the region.
        pub do_rectify: bool,
    }

    /// `sensor_msgs/msg/CameraInfo`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct CameraInfo {
        /// Stamp and optical frame.
        pub header: Header,
        /// Image rows.
        pub height: u32,
        /// Image columns.
        pub width: u32,
        /// `plumb_bob`, `rational_polynomial`, …
        pub distortion_model: String,
        /// Distortion coefficients.
        pub d: Vec<f64>,
        /// Intrinsic matrix, row-major (fx 0 cx; 0 fy cy; 0 0 1).
        pub k: [f64; 9],
        /// Rectification rotation, row-major.
        pub r: [f64; 9],
        /// Projection matrix 3 × 4, row-major.
        pub p: [f64; 12],
        /// Horizontal binning.
        pub binning_x: u32,
        /// Vertical binning.
        pub binning_y: u32,
        /// Region of interest.
        pub roi: RegionOfInterest,
    }

    /// `sensor_msgs/msg/JointState`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct JointState {
        /// Stamp.
        pub header: Header,
        /// Joint names.
        pub name: Vec<String>,
        /// Positions (radians or metres), one per name.
        pub position: Vec<f64>,
        /// Velocities (may be empty).
        pub velocity: Vec<f64>,
        /// Efforts (may be empty).
        pub effort: Vec<f64>,
    }

    /// `geometry_msgs/msg/Vector3`.
    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct Vector3 {
        /// x.
        pub x: f64,
        /// y.
        pub y: f64,
        /// z.
        pub z: f64,
    }

    /// `geometry_msgs/msg/Quaternion`.
    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct Quaternion {
        /// x.
        pub x: f64,
        /// y.
        pub y: f64,
        /// z.
        pub z: f64,
        /// w.
        pub w: f64,
    }

    /// `geometry_msgs/msg/Transform`: `parent_from_child`.
    #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
    pub struct Transform {
        /// Translation, metres.
        pub translation: Vector3,
        /// Rotation.
        pub rotation: Quaternion,
    }

    /// `geometry_msgs/msg/TransformStamped`: `header.frame_id` from `child_frame_id`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct TransformStamped {
        /// Stamp and parent frame.
        pub header: Header,
        /// Child frame.
        pub child_frame_id: String,
        /// `parent_from_child`.
        pub transform: Transform,
    }

    /// `tf2_msgs/msg/TFMessage`.
    #[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
    pub struct TfMessage {
        /// Transforms.
        pub transforms: Vec<TransformStamped>,
    }

    /// Decodes a CDR message (4-byte encapsulation header, then the body):
    /// plain CDR little- or big-endian; XCDR2 and unknown headers are refused.
    pub fn decode<'a, T: Deserialize<'a>>(data: &'a [u8]) -> Result<T, String> {
        if data.len() < 4 {
            return Err(format!("{} bytes: shorter than the CDR header", data.len()));
        }
        let body = &data[4..];
        let r = match (data[0], data[1]) {
            (0, 1) => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body),
            (0, 0) => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body),
            (a, b) => {
                return Err(format!(
                    "CDR representation {a:#04x}{b:02x}: only plain CDR (0x0000, 0x0001) is read"
                ));
            }
        };
        r.map(|(v, _)| v)
            .map_err(|e| format!("does not decode: {e}"))
    }

    /// Encodes a message as little-endian CDR with its header (what a
    /// ROS 2 publisher writes).
    pub fn encode<T: Serialize>(v: &T) -> Result<Vec<u8>, String> {
        let mut out = vec![0u8, 1, 0, 0];
        out.extend(
            cdr_encoding::to_vec::<_, byteorder::LittleEndian>(v).map_err(|e| e.to_string())?,
        );
        Ok(out)
    }

    /// The ROS 2 type names read, as `ros2 bag` writes them into schemas.
    pub const IMAGE: &str = "sensor_msgs/msg/Image";
    /// See [`IMAGE`].
    pub const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
    /// See [`IMAGE`].
    pub const JOINT_STATE: &str = "sensor_msgs/msg/JointState";
    /// See [`IMAGE`].
    pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";
}

/// One topic of a bag, as `import rosbag --list` prints it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TopicInfo {
    /// Topic name.
    pub topic: String,
    /// ROS 2 type (the schema name).
    pub r#type: String,
    /// Message encoding (`cdr`).
    pub encoding: String,
    /// Messages.
    pub messages: u64,
    /// Pixel encoding of the first message of an image topic.
    pub image_encoding: Option<String>,
    /// Seconds between the first and last log time.
    pub duration_s: f64,
}

/// The topics an import reads; `None`: found by type.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Topics {
    /// Depth images (`16UC1` mm or `32FC1` m).
    pub depth: Option<String>,
    /// Colour images registered to depth.
    pub color: Option<String>,
    /// The depth camera's CameraInfo.
    pub camera_info: Option<String>,
    /// Joint states.
    pub joint_states: Option<String>,
    /// Dynamic transforms (default `/tf` when present).
    pub tf: Option<String>,
    /// Static transforms (default `/tf_static` when present).
    pub tf_static: Option<String>,
}

/// How a bag becomes a recording.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Topics (unset ones are found by type).
    pub topics: Topics,
    /// Frame rate of the recording (Hz): the policy's.
    pub rate_hz: f64,
    /// Largest gap (ms) between a depth image and its colour image, and
    /// between it and the joint states interpolated at its stamp.
    pub tolerance_ms: f64,
    /// The rig camera the images come from.
    pub camera: String,
    /// The task written into setup.toml.
    pub task: Option<String>,
    /// The demonstration ends this many seconds after the first depth
    /// image; the frames from then on are the empty scene (the table
    /// cleared). `None`: the empty scene comes from another bag.
    pub empty_from_s: Option<f64>,
    /// Depth images whose per-pixel median is the empty scene.
    pub empty_frames: usize,
    /// Per arm (rig order), what precedes its URDF joint names in the bag's
    /// joint states (default: none for one arm, `ARM_` for several).
    pub joint_prefix: Option<Vec<String>>,
    /// TF frame of the camera's arm base (default: the prefix and the
    /// chain's base link) or, for a wrist camera, of its tool (default:
    /// the prefix and the chain's tip link).
    pub mount_frame: Option<String>,
    /// `world_from_mobile_base`.
    pub world_from_mobile_base: Isometry3<f64>,
    /// Lift position (metres); `None`: the rig's default.
    pub lift: Option<f64>,
}

impl ImportOptions {
    /// 5 Hz, 20 ms tolerance, `camera`, 5 empty-scene frames, the rest found.
    pub fn new(camera: &str) -> Self {
        Self {
            topics: Topics::default(),
            rate_hz: 5.0,
            tolerance_ms: 20.0,
            camera: camera.into(),
            task: None,
            empty_from_s: None,
            empty_frames: 5,
            joint_prefix: None,
            mount_frame: None,
            world_from_mobile_base: Isometry3::identity(),
            lift: None,
        }
    }
}

/// What an import found and did.
#[derive(Debug, Clone, Serialize)]
pub struct ImportReport {
    /// The topics read.
    pub topics: Topics,
    /// Frames of the recording.
    pub frames: usize,
    /// Seconds from the first to the last frame.
    pub duration_s: f64,
    /// Depth images in the bag.
    pub depth_images: usize,
    /// Largest depth-to-colour stamp gap of a frame (ms).
    pub colour_skew_ms_max: f64,
    /// Largest distance (ms) from a frame's stamp to a joint state it was interpolated from.
    pub joint_gap_ms_max: f64,
    /// Where the calibration came from: `tf` or `rig` (the rig's mount).
    pub calibration: String,
    /// The depth images' optical frame.
    pub camera_frame: String,
    /// Depth images of the empty scene.
    pub empty_scene_frames: usize,
    /// Things a person should look at (distortion ignored, …).
    pub warnings: Vec<String>,
}

/// A bag's recording, ready for [`super::Bundle::write_recorded`].
#[derive(Debug, Clone)]
pub struct ImportedBag {
    /// setup.toml.
    pub setup: Setup,
    /// Replay 0.
    pub recording: Recording,
    /// The empty scene.
    pub empty_scene: EmptyScene,
    /// The rig's copy when it is not built in.
    pub rig: Option<RigSnapshot>,
    /// What happened.
    pub report: ImportReport,
}

/// One image message: its ordinal in the file, its stamp and optical frame.
struct Seen {
    ordinal: usize,
    stamp: i64,
    frame: String,
}

/// One topic of a bag as the scan saw it.
struct Channel {
    /// ROS 2 type.
    ty: String,
    /// Message encoding.
    encoding: String,
    /// Messages.
    count: u64,
    /// First and last log time (ns).
    first: u64,
    last: u64,
    /// Pixel encoding of an image topic's first message.
    image_encoding: Option<String>,
}

/// A bag's topics.
struct Scan {
    channels: BTreeMap<String, Channel>,
}

fn field_err(path: &Path, field: &str, frame: Option<usize>, what: String) -> SourceError {
    SourceError::Field {
        path: path.into(),
        field: field.into(),
        frame,
        what,
    }
}

/// Runs `f` over every message of an MCAP file, in file order, with its
/// ordinal; the mcap reader's panics on corrupt input become errors.
fn each_message(
    bytes: &[u8],
    path: &Path,
    f: &mut dyn FnMut(usize, &mcap::Message) -> Result<(), SourceError>,
) -> Result<(), SourceError> {
    let run = || -> Result<(), SourceError> {
        let stream = mcap::MessageStream::new_with_options(
            bytes,
            mcap::read::Options::ValidateChunkCrcs.into(),
        )
        .map_err(|e| field_err(path, "mcap", None, e.to_string()))?;
        for (i, m) in stream.enumerate() {
            let m = m.map_err(|e| field_err(path, "mcap", None, e.to_string()))?;
            f(i, &m)?;
        }
        Ok(())
    };
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)).unwrap_or_else(|_| {
        Err(field_err(
            path,
            "mcap",
            None,
            "corrupt MCAP file (the reader failed)".into(),
        ))
    })
}

fn schema_name(m: &mcap::Message) -> String {
    m.channel
        .schema
        .as_ref()
        .map(|s| s.name.clone())
        .unwrap_or_default()
}

fn scan(bytes: &[u8], path: &Path) -> Result<Scan, SourceError> {
    let mut channels: BTreeMap<String, Channel> = BTreeMap::new();
    each_message(bytes, path, &mut |_, m| {
        let e = channels.entry(m.channel.topic.clone()).or_insert_with(|| {
            let ty = schema_name(m);
            let enc = if ty == msg::IMAGE {
                msg::decode::<msg::Image>(&m.data).ok().map(|i| i.encoding)
            } else {
                None
            };
            Channel {
                ty,
                encoding: m.channel.message_encoding.clone(),
                count: 0,
                first: m.log_time,
                last: m.log_time,
                image_encoding: enc,
            }
        });
        e.count += 1;
        e.first = e.first.min(m.log_time);
        e.last = e.last.max(m.log_time);
        Ok(())
    })?;
    Ok(Scan { channels })
}

/// The topics of a ROS 2 MCAP bag with their types and counts.
pub fn list_topics(bytes: &[u8], path: &Path) -> Result<Vec<TopicInfo>, SourceError> {
    Ok(scan(bytes, path)?
        .channels
        .into_iter()
        .map(|(topic, c)| TopicInfo {
            topic,
            r#type: c.ty,
            encoding: c.encoding,
            messages: c.count,
            image_encoding: c.image_encoding,
            duration_s: (c.last - c.first) as f64 / 1e9,
        })
        .collect())
}

const DEPTH_ENCODINGS: [&str; 2] = ["16UC1", "32FC1"];
const COLOUR_ENCODINGS: [&str; 4] = ["rgb8", "bgr8", "rgba8", "bgra8"];

/// Resolves each role's topic: the one given (checked), else the one
/// topic of its type (and pixel encoding), else an error listing them.
fn resolve_topics(scan: &Scan, given: &Topics, path: &Path) -> Result<Topics, SourceError> {
    let listing = || {
        scan.channels
            .iter()
            .map(|(t, c)| format!("{t} ({})", c.ty))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let pick = |role: &str,
                flag: &str,
                given: &Option<String>,
                ty: &str,
                encodings: &[&str],
                required: bool|
     -> Result<Option<String>, SourceError> {
        let fits = |c: &Channel| {
            c.ty == ty
                && (encodings.is_empty()
                    || c.image_encoding
                        .as_deref()
                        .is_some_and(|e| encodings.contains(&e)))
        };
        if let Some(t) = given {
            let c = scan.channels.get(t).ok_or_else(|| {
                field_err(
                    path,
                    flag,
                    None,
                    format!("{t}: no such topic (the bag has {})", listing()),
                )
            })?;
            if c.encoding != "cdr" {
                return Err(field_err(
                    path,
                    t,
                    None,
                    format!("message encoding {}: only cdr is read", c.encoding),
                ));
            }
            if !fits(c) {
                return Err(field_err(
                    path,
                    t,
                    None,
                    format!(
                        "is {}{}; {role} needs {ty}{}",
                        c.ty,
                        c.image_encoding
                            .as_ref()
                            .map(|e| format!(" ({e})"))
                            .unwrap_or_default(),
                        if encodings.is_empty() {
                            String::new()
                        } else {
                            format!(" ({})", encodings.join(", "))
                        }
                    ),
                ));
            }
            return Ok(Some(t.clone()));
        }
        let found: Vec<&String> = scan
            .channels
            .iter()
            .filter(|(_, c)| fits(c) && c.encoding == "cdr")
            .map(|(t, _)| t)
            .collect();
        match found.as_slice() {
            [one] => Ok(Some((*one).clone())),
            [] if !required => Ok(None),
            [] => Err(field_err(
                path,
                flag,
                None,
                format!("no {role} topic ({ty}) in the bag; it has {}", listing()),
            )),
            many => Err(field_err(
                path,
                flag,
                None,
                format!(
                    "{} {role} topics ({}): choose one with {flag}",
                    many.len(),
                    many.iter()
                        .map(|s| s.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )),
        }
    };
    let depth = pick(
        "depth",
        "--depth-topic",
        &given.depth,
        msg::IMAGE,
        &DEPTH_ENCODINGS,
        true,
    )?;
    let color = pick(
        "colour",
        "--color-topic",
        &given.color,
        msg::IMAGE,
        &COLOUR_ENCODINGS,
        true,
    )?;
    let joint_states = pick(
        "joint-state",
        "--joint-states-topic",
        &given.joint_states,
        msg::JOINT_STATE,
        &[],
        true,
    )?;
    // CameraInfo: the given one, else the one beside the depth topic, else the only one
    let camera_info = match &given.camera_info {
        Some(_) => pick(
            "camera-info",
            "--camera-info-topic",
            &given.camera_info,
            msg::CAMERA_INFO,
            &[],
            true,
        )?,
        None => {
            let d = depth.as_deref().unwrap_or_default();
            let beside = d
                .rsplit_once('/')
                .map(|(ns, _)| format!("{ns}/camera_info"))
                .filter(|t| {
                    scan.channels
                        .get(t)
                        .is_some_and(|c| c.ty == msg::CAMERA_INFO)
                });
            match beside {
                Some(t) => Some(t),
                None => pick(
                    "camera-info",
                    "--camera-info-topic",
                    &None,
                    msg::CAMERA_INFO,
                    &[],
                    true,
                )?,
            }
        }
    };
    let named =
        |name: &str, given: &Option<String>, flag: &str| -> Result<Option<String>, SourceError> {
            match given {
                Some(_) => pick("transform", flag, given, msg::TF_MESSAGE, &[], true),
                None => Ok(scan
                    .channels
                    .get(name)
                    .filter(|c| c.ty == msg::TF_MESSAGE)
                    .map(|_| name.to_string())),
            }
        };
    Ok(Topics {
        depth,
        color,
        camera_info,
        joint_states,
        tf: named("/tf", &given.tf, "--tf-topic")?,
        tf_static: named("/tf_static", &given.tf_static, "--tf-static-topic")?,
    })
}

/// Transforms by time: `parent_from_child` per child frame.
#[derive(Default)]
struct TfBuffer {
    statics: BTreeMap<String, (String, Isometry3<f64>)>,
    dynamic: BTreeMap<String, Vec<(i64, String, Isometry3<f64>)>>,
}

impl TfBuffer {
    fn add(&mut self, t: &msg::TransformStamped, is_static: bool) -> Result<(), String> {
        let tr = &t.transform;
        let q = Quaternion::new(tr.rotation.w, tr.rotation.x, tr.rotation.y, tr.rotation.z);
        let n = q.norm();
        let finite = [
            tr.translation.x,
            tr.translation.y,
            tr.translation.z,
            q.w,
            q.i,
            q.j,
            q.k,
        ]
        .iter()
        .all(|v| v.is_finite());
        if !finite || (n - 1.0).abs() > 1e-3 {
            return Err(format!(
                "{} → {}: not a rigid transform (quaternion norm {n})",
                t.header.frame_id, t.child_frame_id
            ));
        }
        let iso = Isometry3::from_parts(
            Translation3::new(tr.translation.x, tr.translation.y, tr.translation.z),
            UnitQuaternion::from_quaternion(q),
        );
        let parent = t.header.frame_id.trim_start_matches('/').to_string();
        let child = t.child_frame_id.trim_start_matches('/').to_string();
        if is_static {
            self.statics.insert(child, (parent, iso));
        } else {
            self.dynamic
                .entry(child)
                .or_default()
                .push((t.header.stamp.ns(), parent, iso));
        }
        Ok(())
    }

    /// `parent_from_child` at `t`: the static one, else the dynamic one nearest in time.
    fn parent_of(&self, child: &str, t: i64) -> Option<(&str, Isometry3<f64>)> {
        if let Some((p, iso)) = self.statics.get(child) {
            return Some((p, *iso));
        }
        let v = self.dynamic.get(child)?;
        let i = v.partition_point(|(s, _, _)| *s < t);
        let best = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| v.get(j))
            .min_by_key(|(s, _, _)| s.abs_diff(t))?;
        Some((&best.1, best.2))
    }

    /// `root_from_frame` and the root's name.
    fn to_root(&self, frame: &str, t: i64) -> (String, Isometry3<f64>) {
        let mut cur = frame.to_string();
        let mut root_from = Isometry3::identity();
        for _ in 0..64 {
            match self.parent_of(&cur, t) {
                Some((p, parent_from_cur)) => {
                    root_from = parent_from_cur * root_from;
                    cur = p.to_string();
                }
                None => break,
            }
        }
        (cur, root_from)
    }

    /// `a_from_b` at `t`, when both frames are in one tree.
    fn a_from_b(&self, a: &str, b: &str, t: i64) -> Option<Isometry3<f64>> {
        let (ra, root_from_a) = self.to_root(a, t);
        let (rb, root_from_b) = self.to_root(b, t);
        (ra == rb).then(|| root_from_a.inverse() * root_from_b)
    }

    fn frames(&self) -> Vec<String> {
        let mut f: Vec<String> = self
            .statics
            .keys()
            .chain(self.dynamic.keys())
            .cloned()
            .collect();
        for (p, _) in self.statics.values() {
            f.push(p.clone());
        }
        for v in self.dynamic.values() {
            f.extend(v.iter().map(|(_, p, _)| p.clone()));
        }
        f.sort();
        f.dedup();
        f
    }
}

/// A message's stamp: `header.stamp`, or the log time when the stamp is zero.
fn stamp_of(h: &msg::Header, log_time: u64) -> i64 {
    match h.stamp.ns() {
        0 => log_time as i64,
        s => s,
    }
}

/// Depth in millimetres from a `16UC1` or `32FC1` image of `w` × `h`.
fn depth_pixels(img: &msg::Image, w: u32, h: u32) -> Result<Vec<u16>, String> {
    let bpp = match img.encoding.as_str() {
        "16UC1" => 2,
        "32FC1" => 4,
        e => return Err(format!("depth encoding {e}: expected 16UC1 or 32FC1")),
    };
    let rows = rows(img, w, h, bpp)?;
    let mut out = Vec::with_capacity((w * h) as usize);
    let be = img.is_bigendian != 0;
    for row in rows {
        for p in row.chunks_exact(bpp) {
            out.push(if bpp == 2 {
                if be {
                    u16::from_be_bytes([p[0], p[1]])
                } else {
                    u16::from_le_bytes([p[0], p[1]])
                }
            } else {
                let b = [p[0], p[1], p[2], p[3]];
                let m = if be {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                };
                // no return (NaN, 0, negative) or beyond 16-bit millimetres: 0
                let mm = (m as f64 * 1000.0).round();
                if mm.is_finite() && mm > 0.0 && mm <= u16::MAX as f64 {
                    mm as u16
                } else {
                    0
                }
            });
        }
    }
    Ok(out)
}

/// The `h` rows of `w` pixels of `bpp` bytes, each `step` apart.
fn rows<'a>(img: &msg::Image<'a>, w: u32, h: u32, bpp: usize) -> Result<Vec<&'a [u8]>, String> {
    if img.width != w || img.height != h {
        return Err(format!(
            "{}x{} image, the camera info says {w}x{h}",
            img.width, img.height
        ));
    }
    let row = w as usize * bpp;
    let step = img.step as usize;
    if step < row {
        return Err(format!("step {step} is shorter than a row of {row} bytes"));
    }
    let need = step * (h as usize - 1) + row;
    if h == 0 || img.data.len() < need {
        return Err(format!(
            "{} bytes of pixel data, {w}x{h} {} needs {need}: truncated",
            img.data.len(),
            img.encoding
        ));
    }
    Ok((0..h as usize)
        .map(|r| &img.data[r * step..r * step + row])
        .collect())
}

/// Colour of an `rgb8`, `bgr8`, `rgba8` or `bgra8` image.
fn colour_pixels(img: &msg::Image, w: u32, h: u32) -> Result<Vec<Rgb>, String> {
    let (bpp, bgr) = match img.encoding.as_str() {
        "rgb8" => (3, false),
        "bgr8" => (3, true),
        "rgba8" => (4, false),
        "bgra8" => (4, true),
        e => {
            return Err(format!(
                "colour encoding {e}: expected rgb8, bgr8, rgba8 or bgra8"
            ));
        }
    };
    let mut out = Vec::with_capacity((w * h) as usize);
    for row in rows(img, w, h, bpp)? {
        for p in row.chunks_exact(bpp) {
            out.push(if bgr {
                [p[2], p[1], p[0]]
            } else {
                [p[0], p[1], p[2]]
            });
        }
    }
    Ok(out)
}

/// The joint states of a bag: per message its stamp, names and positions.
struct JointTrack {
    stamps: Vec<i64>,
    states: Vec<msg::JointState>,
}

impl JointTrack {
    /// `names`' positions at `t`, interpolated between the states around it;
    /// also the larger of the two gaps (ns).
    fn at(&self, t: i64, names: &[String], tol_ns: i64) -> Result<(Vec<f64>, i64), String> {
        let i = self.stamps.partition_point(|s| *s <= t);
        if i == 0 {
            return Err("no joint state before it".into());
        }
        let (a, sa) = (&self.states[i - 1], self.stamps[i - 1]);
        let (b, sb) = match self.states.get(i) {
            Some(b) => (b, self.stamps[i]),
            None if sa == t => (a, sa),
            None => return Err("no joint state after it".into()),
        };
        let gap = (t - sa).max(sb - t);
        if t - sa > tol_ns || (sb - t > tol_ns && sa != t) {
            return Err(format!(
                "the joint states around it are {:.1} ms and {:.1} ms away (tolerance {:.1} ms)",
                (t - sa) as f64 / 1e6,
                (sb - t) as f64 / 1e6,
                tol_ns as f64 / 1e6
            ));
        }
        let u = if sb > sa {
            (t - sa) as f64 / (sb - sa) as f64
        } else {
            0.0
        };
        let get = |s: &msg::JointState, n: &str| -> Result<f64, String> {
            let k = s.name.iter().position(|x| x == n).ok_or_else(|| {
                format!(
                    "no joint '{n}' in the joint states (they name {})",
                    s.name
                        .iter()
                        .take(16)
                        .cloned()
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })?;
            let v =
                s.position.get(k).copied().ok_or_else(|| {
                    format!("{} names, {} positions", s.name.len(), s.position.len())
                })?;
            if !v.is_finite() {
                return Err(format!("joint '{n}' is {v}"));
            }
            Ok(v)
        };
        let mut out = Vec::with_capacity(names.len());
        for n in names {
            let (va, vb) = (get(a, n)?, get(b, n)?);
            out.push(va + (vb - va) * u);
        }
        Ok((out, if sa == t { 0 } else { gap }))
    }
}

/// Indexes an image message of `topic` (ordinal, stamp, frame) into `v`.
fn index_image(
    v: &mut Vec<Seen>,
    i: usize,
    m: &mcap::Message,
    path: &Path,
    topic: &str,
) -> Result<(), SourceError> {
    let img: msg::Image = msg::decode(&m.data)
        .map_err(|e| field_err(path, topic, None, format!("message {}: {e}", v.len())))?;
    v.push(Seen {
        ordinal: i,
        stamp: stamp_of(&img.header, m.log_time),
        frame: img.header.frame_id.trim_start_matches('/').to_string(),
    });
    Ok(())
}

/// The depth and colour images of a bag, each in stamp order.
fn image_index(
    bytes: &[u8],
    path: &Path,
    depth: &str,
    colour: &str,
) -> Result<(Vec<Seen>, Vec<Seen>), SourceError> {
    let (mut d, mut c) = (Vec::new(), Vec::new());
    each_message(bytes, path, &mut |i, m| {
        let t = m.channel.topic.as_str();
        if t == depth {
            index_image(&mut d, i, m, path, t)?;
        } else if t == colour {
            index_image(&mut c, i, m, path, t)?;
        }
        Ok(())
    })?;
    d.sort_by_key(|s| s.stamp);
    c.sort_by_key(|s| s.stamp);
    Ok((d, c))
}

/// Depth (mm) and colour of the images at the given ordinals, in one pass.
type Pixels = (BTreeMap<usize, Vec<u16>>, BTreeMap<usize, Vec<Rgb>>);

/// Decodes the depth images at `depth_at` and the colour images at
/// `colour_at` (ordinals) of `w` × `h`, in one pass over the bag.
fn pixels(
    bytes: &[u8],
    path: &Path,
    (depth, colour): (&str, &str),
    depth_at: &std::collections::BTreeSet<usize>,
    colour_at: &std::collections::BTreeSet<usize>,
    (w, h): (u32, u32),
) -> Result<Pixels, SourceError> {
    let (mut d, mut c) = (BTreeMap::new(), BTreeMap::new());
    each_message(bytes, path, &mut |i, m| {
        let t = m.channel.topic.as_str();
        let is_depth = t == depth && depth_at.contains(&i);
        if is_depth || (t == colour && colour_at.contains(&i)) {
            let img: msg::Image = msg::decode(&m.data).map_err(|e| field_err(path, t, None, e))?;
            if is_depth {
                d.insert(
                    i,
                    depth_pixels(&img, w, h).map_err(|e| field_err(path, t, None, e))?,
                );
            } else {
                c.insert(
                    i,
                    colour_pixels(&img, w, h).map_err(|e| field_err(path, t, None, e))?,
                );
            }
        }
        Ok(())
    })?;
    Ok((d, c))
}

/// Imports a ROS 2 MCAP bag (`bag`, read from `bag_path`) recorded on
/// `rig`; the empty scene comes from the same bag after
/// `opts.empty_from_s`, or from `empty` (another bag of the same topics).
pub fn import(
    bag: &[u8],
    bag_path: &Path,
    empty: Option<(&[u8], &Path)>,
    rig: &Rig,
    opts: &ImportOptions,
) -> Result<ImportedBag, SourceError> {
    let path = bag_path;
    let opt_err = |field: &str, what: String| field_err(path, field, None, what);
    if !(opts.rate_hz.is_finite() && opts.rate_hz > 0.0 && opts.rate_hz <= 60.0) {
        return Err(opt_err(
            "--rate",
            format!("{}: expected 0 < rate ≤ 60 Hz", opts.rate_hz),
        ));
    }
    if !(opts.tolerance_ms.is_finite() && opts.tolerance_ms > 0.0 && opts.tolerance_ms <= 1000.0) {
        return Err(opt_err(
            "--tolerance-ms",
            format!("{}: expected 0 < ms ≤ 1000", opts.tolerance_ms),
        ));
    }
    if !(1..=31).contains(&opts.empty_frames) {
        return Err(opt_err(
            "--empty-frames",
            format!("{}: expected 1 to 31", opts.empty_frames),
        ));
    }
    match (opts.empty_from_s, empty) {
        (None, None) => {
            return Err(opt_err(
                "--empty-from",
                "no empty scene: give --empty-from SECONDS (the table cleared at the end of the bag) or --empty-bag FILE".into(),
            ));
        }
        (Some(_), Some(_)) => {
            return Err(opt_err(
                "--empty-from",
                "give --empty-from or --empty-bag, not both".into(),
            ));
        }
        (Some(s), None) if !(s.is_finite() && s > 0.0) => {
            return Err(opt_err(
                "--empty-from",
                format!("{s}: expected seconds > 0"),
            ));
        }
        _ => {}
    }
    let cam_index = rig
        .camera_index(&opts.camera)
        .map_err(|e| opt_err("--camera", format!("rig {}: {e}", rig.name)))?;
    let lift = rig
        .lift_position(opts.lift)
        .map_err(|e| opt_err("--lift", e.to_string()))?;
    let prefixes: Vec<String> = match &opts.joint_prefix {
        Some(p) if p.len() == rig.arms.len() => p.clone(),
        Some(p) => {
            return Err(opt_err(
                "--joint-prefix",
                format!("{} prefixes for a rig of {} arms", p.len(), rig.arms.len()),
            ));
        }
        None if rig.arms.len() == 1 => vec![String::new()],
        None => rig.arms.iter().map(|a| format!("{}_", a.name)).collect(),
    };
    let rig_copy = super::bundle::rig_copy(rig).map_err(|e| opt_err("rig", e.to_string()))?;

    let scanned = scan(bag, path)?;
    let topics = resolve_topics(&scanned, &opts.topics, path)?;
    let (depth_t, colour_t, info_t, js_t) = match (
        &topics.depth,
        &topics.color,
        &topics.camera_info,
        &topics.joint_states,
    ) {
        (Some(a), Some(b), Some(c), Some(d)) => (a.clone(), b.clone(), c.clone(), d.clone()),
        _ => return Err(opt_err("topics", "a required topic is missing".into())),
    };

    // the small streams, decoded whole
    let mut info: Option<msg::CameraInfo> = None;
    let mut joints = JointTrack {
        stamps: Vec::new(),
        states: Vec::new(),
    };
    let mut tf = TfBuffer::default();
    let mut tf_count = 0usize;
    let (mut depth_idx, mut colour_idx) = (Vec::new(), Vec::new());
    each_message(bag, path, &mut |i, m| {
        let t = m.channel.topic.as_str();
        if t == depth_t {
            index_image(&mut depth_idx, i, m, path, t)?;
        } else if t == colour_t {
            index_image(&mut colour_idx, i, m, path, t)?;
        } else if t == info_t {
            if info.is_none() {
                info = Some(msg::decode(&m.data).map_err(|e| field_err(path, t, None, e))?);
            }
        } else if t == js_t {
            let s: msg::JointState = msg::decode(&m.data).map_err(|e| {
                field_err(
                    path,
                    t,
                    None,
                    format!("message {}: {e}", joints.states.len()),
                )
            })?;
            joints.stamps.push(stamp_of(&s.header, m.log_time));
            joints.states.push(s);
        } else if Some(t) == topics.tf.as_deref() || Some(t) == topics.tf_static.as_deref() {
            let is_static = Some(t) == topics.tf_static.as_deref();
            let tm: msg::TfMessage =
                msg::decode(&m.data).map_err(|e| field_err(path, t, None, e))?;
            for x in &tm.transforms {
                tf.add(x, is_static)
                    .map_err(|e| field_err(path, t, None, e))?;
                tf_count += 1;
            }
        }
        Ok(())
    })?;
    // joint states in stamp order (a bag interleaves by receive time)
    let mut order: Vec<usize> = (0..joints.stamps.len()).collect();
    order.sort_by_key(|&i| joints.stamps[i]);
    joints = JointTrack {
        stamps: order.iter().map(|&i| joints.stamps[i]).collect(),
        states: order.iter().map(|&i| joints.states[i].clone()).collect(),
    };
    for v in tf.dynamic.values_mut() {
        v.sort_by_key(|x| x.0);
    }
    let info = info.ok_or_else(|| field_err(path, &info_t, None, "no messages".into()))?;
    if joints.states.is_empty() {
        return Err(field_err(path, &js_t, None, "no messages".into()));
    }
    let (w, h) = (info.width, info.height);
    let [fx, _, cx, _, fy, cy, ..] = info.k;
    let intrinsics = crate::camera::PinholeIntrinsics {
        width: w,
        height: h,
        fx,
        fy,
        cx,
        cy,
    };
    intrinsics
        .validate()
        .map_err(|e| field_err(path, &info_t, None, format!("k: {e}")))?;
    let mut warnings = Vec::new();
    if info.d.iter().any(|d| d.abs() > 1e-9) {
        warnings.push(format!(
            "{info_t}: distortion coefficients {:?} ({}) are ignored: r2rgen's camera is a pinhole; record the rectified depth topic if the camera's depth is not already undistorted",
            info.d, info.distortion_model
        ));
    }
    let mut profile = rig.cameras[cam_index].profile.clone();
    profile.intrinsics = intrinsics;
    profile
        .processing()
        .validate(&profile.intrinsics)
        .map_err(|e| {
            field_err(
                path,
                &info_t,
                None,
                format!("the rig profile's processing does not fit this camera: {e}"),
            )
        })?;

    // the frames: depth images at the rate, colour and joints around each
    depth_idx.sort_by_key(|s| s.stamp);
    colour_idx.sort_by_key(|s| s.stamp);
    let first_depth = depth_idx
        .first()
        .ok_or_else(|| field_err(path, &depth_t, None, "no messages".into()))?
        .stamp;
    let period = (1e9 / opts.rate_hz).round() as i64;
    let tol = (opts.tolerance_ms * 1e6).round() as i64;
    let end = match opts.empty_from_s {
        Some(s) => first_depth + (s * 1e9).round() as i64,
        None => i64::MAX,
    };
    let nearest = |idx: &[Seen], t: i64| -> Option<usize> {
        let i = idx.partition_point(|s| s.stamp < t);
        [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter(|&j| j < idx.len())
            .min_by_key(|&j| idx[j].stamp.abs_diff(t))
    };
    let names: Vec<Vec<String>> = rig
        .arms
        .iter()
        .zip(&prefixes)
        .map(|(a, p)| {
            a.chain
                .joints
                .iter()
                .map(|j| format!("{p}{}", j.name))
                .collect()
        })
        .collect();
    let gripper_names: Vec<Option<String>> = rig
        .arms
        .iter()
        .zip(&prefixes)
        .map(|(a, p)| {
            a.gripper.as_ref().and_then(|g| {
                a.model
                    .joints
                    .iter()
                    .find(|j| j.variable == Some(g.variable))
                    .map(|j| format!("{p}{}", j.name))
            })
        })
        .collect();
    // t0: the first depth image with colour and joint states around it
    let usable = |d: &Seen| -> bool {
        nearest(&colour_idx, d.stamp)
            .is_some_and(|c| colour_idx[c].stamp.abs_diff(d.stamp) as i64 <= tol)
            && joints.stamps.first().is_some_and(|s| *s <= d.stamp)
    };
    let start = depth_idx
        .iter()
        .filter(|d| d.stamp < end)
        .find(|d| usable(d))
        .ok_or_else(|| {
            field_err(
                path,
                &depth_t,
                None,
                format!(
                    "no depth image has a colour image within {} ms and joint states before it",
                    opts.tolerance_ms
                ),
            )
        })?
        .stamp;
    let last = depth_idx
        .iter()
        .rev()
        .find(|d| d.stamp < end)
        .map_or(start, |d| d.stamp);
    let mut picks: Vec<(usize, usize, i64)> = Vec::new(); // depth ordinal, colour ordinal, stamp
    let mut colour_skew = 0i64;
    let mut joint_gap = 0i64;
    let mut states: Vec<Vec<(Vec<f64>, f64)>> = Vec::new();
    let mut k = 0i64;
    loop {
        let tick = start + k * period;
        if tick > last + period / 2 {
            break;
        }
        let frame = Some(picks.len());
        let d = nearest(&depth_idx, tick)
            .filter(|&d| depth_idx[d].stamp.abs_diff(tick) as i64 <= period / 2 && depth_idx[d].stamp < end)
            .ok_or_else(|| {
                field_err(path, &depth_t, frame, format!(
                    "no depth image within half a period ({:.1} ms) of {:.3} s: the stream has a gap",
                    period as f64 / 2e6,
                    (tick - first_depth) as f64 / 1e9
                ))
            })?;
        let ds = depth_idx[d].stamp;
        if picks.last().is_some_and(|p| p.0 == depth_idx[d].ordinal) {
            return Err(field_err(
                path,
                &depth_t,
                frame,
                format!(
                    "the depth stream is slower than {} Hz: one image would be two frames",
                    opts.rate_hz
                ),
            ));
        }
        let c = nearest(&colour_idx, ds)
            .filter(|&c| colour_idx[c].stamp.abs_diff(ds) as i64 <= tol)
            .ok_or_else(|| {
                field_err(
                    path,
                    &colour_t,
                    frame,
                    format!(
                        "no colour image within {} ms of the depth image at {:.3} s",
                        opts.tolerance_ms,
                        (ds - first_depth) as f64 / 1e9
                    ),
                )
            })?;
        colour_skew = colour_skew.max(colour_idx[c].stamp.abs_diff(ds) as i64);
        let mut arms = Vec::new();
        for (a, arm) in rig.arms.iter().enumerate() {
            let mut want = names[a].clone();
            want.extend(gripper_names[a].iter().cloned());
            let (v, gap) = joints
                .at(ds, &want, tol)
                .map_err(|e| field_err(path, &js_t, frame, format!("arm {}: {e}", arm.name)))?;
            joint_gap = joint_gap.max(gap);
            let q = v[..names[a].len()].to_vec();
            arm.chain
                .check_limits(&q, 1e-6)
                .map_err(|e| field_err(path, &js_t, frame, format!("arm {}: {e}", arm.name)))?;
            let width = match &arm.gripper {
                Some(g) => v[names[a].len()] / g.joint_per_width,
                None => 0.0,
            };
            arms.push((q, width));
        }
        states.push(arms);
        picks.push((depth_idx[d].ordinal, colour_idx[c].ordinal, ds));
        k += 1;
    }
    if picks.len() < 2 {
        return Err(field_err(
            path,
            &depth_t,
            None,
            format!(
                "{} frame(s) at {} Hz: a demonstration needs at least 2",
                picks.len(),
                opts.rate_hz
            ),
        ));
    }

    // the calibration: TF from the mount frame to the depth images' optical frame, else the rig's mount
    let cam_frame = depth_idx
        .iter()
        .find(|d| d.ordinal == picks[0].0)
        .map(|d| d.frame.clone())
        .unwrap_or_default();
    let (setup_kind, camera_arm, mount_default) = match &rig.cameras[cam_index].attach {
        CameraAttach::Wrist { arm, .. } => (
            CameraSetup::Wrist,
            *arm,
            format!("{}{}", prefixes[*arm], rig.arms[*arm].chain.tip_link),
        ),
        CameraAttach::Base { .. } => (
            CameraSetup::Exterior,
            0,
            format!("{}{}", prefixes[0], rig.arms[0].chain.base_link),
        ),
    };
    let mount_frame = opts.mount_frame.clone().unwrap_or(mount_default);
    let from_tf = |t: i64| tf.a_from_b(&mount_frame, &cam_frame, t);
    let (calibration, source) = match from_tf(picks[0].2) {
        Some(c) => {
            if setup_kind == CameraSetup::Exterior {
                // a camera on the base does not move relative to the arm base
                for (f, p) in picks.iter().enumerate() {
                    if let Some(x) = from_tf(p.2) {
                        let (dt, dr) = crate::geom::pose_error(&x, &c);
                        if dt > 1e-3 || dr > 1e-3 {
                            return Err(field_err(
                                path,
                                "tf",
                                Some(f),
                                format!(
                                    "{mount_frame} → {cam_frame} moves by {:.1} mm / {:.2}° during the demonstration: rig camera {} is on the base",
                                    dt * 1e3,
                                    dr.to_degrees(),
                                    opts.camera
                                ),
                            ));
                        }
                    }
                }
            }
            (c, "tf")
        }
        None => {
            if tf_count > 0 {
                warnings.push(format!(
                    "the transforms do not connect {mount_frame} and {cam_frame} (frames: {}): the rig's mount is the calibration",
                    tf.frames().join(", ")
                ));
            }
            let c = match rig.camera_mount(cam_index, camera_arm, lift) {
                CameraMount::Exterior { base_from_cam } => base_from_cam,
                CameraMount::Wrist { ee_from_cam } => ee_from_cam,
            };
            (c, "rig")
        }
    };

    // the empty scene: the first depth images at or after the split, or another bag's
    let (ebytes, epath, from) = match empty {
        Some((b, p)) => (b, p, i64::MIN),
        None => (bag, path, end),
    };
    let other = match empty {
        None => None,
        Some(_) => Some(image_index(ebytes, epath, &depth_t, &colour_t)?),
    };
    let (e_depth, e_colour) = match &other {
        None => (&depth_idx, &colour_idx),
        Some((d, c)) => (d, c),
    };
    let mut e_picks = Vec::new();
    for d in e_depth.iter().filter(|d| d.stamp >= from) {
        if let Some(c) = nearest(e_colour, d.stamp)
            .filter(|&c| e_colour[c].stamp.abs_diff(d.stamp) as i64 <= tol)
        {
            e_picks.push((d.ordinal, e_colour[c].ordinal));
        }
        if e_picks.len() == opts.empty_frames {
            break;
        }
    }
    if e_picks.is_empty() {
        return Err(field_err(
            epath,
            &depth_t,
            None,
            match empty {
                Some(_) => format!(
                    "no depth image with colour within {} ms: no empty scene",
                    opts.tolerance_ms
                ),
                None => format!(
                    "no depth image with colour after --empty-from {} s: no empty scene",
                    opts.empty_from_s.unwrap_or_default()
                ),
            },
        ));
    }

    // the pixels: one pass over the bag (and one over the empty scene's)
    let topics2 = (depth_t.as_str(), colour_t.as_str());
    let mut want_d: std::collections::BTreeSet<usize> = picks.iter().map(|p| p.0).collect();
    let mut want_c: std::collections::BTreeSet<usize> = picks.iter().map(|p| p.1).collect();
    if empty.is_none() {
        want_d.extend(e_picks.iter().map(|p| p.0));
        want_c.extend(e_picks.iter().map(|p| p.1));
    }
    let (depths, colours) = pixels(bag, path, topics2, &want_d, &want_c, (w, h))?;
    let other_px = match empty {
        None => None,
        Some(_) => Some(pixels(
            ebytes,
            epath,
            topics2,
            &e_picks.iter().map(|p| p.0).collect(),
            &e_picks.iter().map(|p| p.1).collect(),
            (w, h),
        )?),
    };
    let (e_depths, e_colours) = match &other_px {
        None => (&depths, &colours),
        Some((d, c)) => (d, c),
    };
    let world_from_base: Vec<Isometry3<f64>> = (0..rig.arms.len())
        .map(|a| opts.world_from_mobile_base * rig.mobile_base_from_arm_base(a, lift))
        .collect();
    let mut rec = Recording::default();
    for (f, (p, arms)) in picks.iter().zip(&states).enumerate() {
        let mut arm_frames = Vec::new();
        for (a, (q, width)) in arms.iter().enumerate() {
            let arm = &rig.arms[a];
            let base_from_ee = arm
                .chain
                .fk(q)
                .map_err(|e| field_err(path, &js_t, Some(f), format!("arm {}: {e}", arm.name)))?;
            arm_frames.push(ArmFrame {
                name: arm.name.clone(),
                joints: q.clone(),
                gripper_width: *width,
                base_from_ee,
                world_from_base: world_from_base[a],
                action_base_from_ee: base_from_ee,
                action_gripper_width: *width,
            });
        }
        let world_from_cam = match setup_kind {
            CameraSetup::Exterior => world_from_base[camera_arm] * calibration,
            CameraSetup::Wrist => {
                world_from_base[camera_arm] * arm_frames[camera_arm].base_from_ee * calibration
            }
        };
        let (Some(depth_mm), Some(colour)) = (depths.get(&p.0), colours.get(&p.1)) else {
            return Err(field_err(
                path,
                &depth_t,
                Some(f),
                "the image went missing on the second read".into(),
            ));
        };
        rec.frames.push(Frame {
            depth_mm: depth_mm.clone(),
            colour: colour.clone(),
            world_from_cam,
            arms: arm_frames,
        });
    }
    let n = rec.frames.len();
    // the action of frame k is the state of frame k + 1; the last frame holds
    rec.actions_from_next_states();

    let ed: Vec<Vec<u16>> = e_picks
        .iter()
        .filter_map(|p| e_depths.get(&p.0).cloned())
        .collect();
    let ec: Vec<Vec<Rgb>> = e_picks
        .iter()
        .filter_map(|p| e_colours.get(&p.1).cloned())
        .collect();
    let e_depth_mm = super::bundle::median_depth(&ed);
    let e_colour_px = ec.get(ec.len() / 2).cloned().unwrap_or_default();

    let report = ImportReport {
        topics: topics.clone(),
        frames: n,
        duration_s: (picks[n - 1].2 - picks[0].2) as f64 / 1e9,
        depth_images: scanned
            .channels
            .get(&depth_t)
            .map_or(0, |c| c.count as usize),
        colour_skew_ms_max: colour_skew as f64 / 1e6,
        joint_gap_ms_max: joint_gap as f64 / 1e6,
        calibration: source.into(),
        camera_frame: cam_frame,
        empty_scene_frames: ed.len(),
        warnings,
    };
    let setup = Setup {
        robot: robot_field(rig),
        task: opts.task.clone(),
        rate_hz: opts.rate_hz,
        replays: 1,
        camera: CameraSection {
            name: opts.camera.clone(),
            setup: setup_kind,
            arm: rig.arms[camera_arm].name.clone(),
            calibration: rows_from_iso(&calibration),
            profile,
        },
        base: BaseSection {
            world_from_mobile_base: rows_from_iso(&opts.world_from_mobile_base),
            lift,
        },
    };
    Ok(ImportedBag {
        setup,
        recording: rec,
        empty_scene: EmptyScene {
            depth_mm: e_depth_mm,
            colour: e_colour_px,
            views: Vec::new(),
        },
        rig: rig_copy,
        report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cdr_header_chooses_the_byte_order_and_xcdr2_is_refused() {
        let t = msg::Time { sec: 7, nanosec: 9 };
        let le = msg::encode(&t).unwrap();
        assert_eq!(le, [0, 1, 0, 0, 7, 0, 0, 0, 9, 0, 0, 0]);
        assert_eq!(msg::decode::<msg::Time>(&le).unwrap(), t);
        let be = [0u8, 0, 0, 0, 0, 0, 0, 7, 0, 0, 0, 9];
        assert_eq!(msg::decode::<msg::Time>(&be).unwrap(), t);
        let e = msg::decode::<msg::Time>(&[0, 7, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8]).unwrap_err();
        assert!(e.contains("0x0007"), "{e}");
        assert!(
            msg::decode::<msg::Time>(&[0, 1])
                .unwrap_err()
                .contains("shorter")
        );
        assert!(msg::decode::<msg::Time>(&le[..9]).is_err());
        // a message with no fields (std_msgs/Empty) is the header alone
        msg::decode::<()>(&[0, 1, 0, 0]).unwrap();
        assert_eq!(t.ns(), 7_000_000_009);
    }

    #[test]
    fn a_zero_stamp_falls_back_to_the_log_time_and_metres_out_of_range_are_no_return() {
        let h = |sec, nanosec| msg::Header {
            stamp: msg::Time { sec, nanosec },
            frame_id: String::new(),
        };
        assert_eq!(stamp_of(&h(2, 5), 77), 2_000_000_005);
        assert_eq!(stamp_of(&h(0, 0), 77), 77);
        let metres = [-1.0f32, 70.0, f32::INFINITY, 0.0, 65.535, 0.0004];
        let data: Vec<u8> = metres.iter().flat_map(|m| m.to_le_bytes()).collect();
        let img = msg::Image {
            header: msg::Header::default(),
            height: 1,
            width: 6,
            encoding: "32FC1".into(),
            is_bigendian: 0,
            step: 24,
            data: &data,
        };
        assert_eq!(depth_pixels(&img, 6, 1).unwrap(), [0, 0, 0, 0, 65535, 0]);
    }

    #[test]
    fn transforms_chain_through_the_tree_and_the_nearest_stamp_wins() {
        let mut tf = TfBuffer::default();
        let ts = |parent: &str, child: &str, x: f64, stamp: i32| msg::TransformStamped {
            header: msg::Header {
                stamp: msg::Time {
                    sec: stamp,
                    nanosec: 0,
                },
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            transform: msg::Transform {
                translation: msg::Vector3 { x, y: 0.0, z: 0.0 },
                rotation: msg::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
        };
        tf.add(&ts("base_link", "mast", 1.0, 0), true).unwrap();
        tf.add(&ts("/mast", "cam", 0.5, 0), true).unwrap();
        tf.add(&ts("base_link", "tool", 2.0, 1), false).unwrap();
        tf.add(&ts("base_link", "tool", 3.0, 2), false).unwrap();
        let c = tf.a_from_b("base_link", "cam", 0).unwrap();
        assert!((c.translation.x - 1.5).abs() < 1e-12);
        let c = tf.a_from_b("tool", "cam", 1_200_000_000).unwrap();
        assert!((c.translation.x - (1.5 - 2.0)).abs() < 1e-12);
        let c = tf.a_from_b("tool", "cam", 1_800_000_000).unwrap();
        assert!((c.translation.x - (1.5 - 3.0)).abs() < 1e-12);
        assert!(tf.a_from_b("base_link", "elsewhere", 0).is_none());
        // what a warning lists: every frame once, parents too
        assert_eq!(tf.frames(), ["base_link", "cam", "mast", "tool"]);
        let mut bad = ts("a", "b", 0.0, 0);
        bad.transform.rotation.w = 2.0;
        assert!(tf.add(&bad, true).unwrap_err().contains("not a rigid"));
    }

    #[test]
    fn joints_interpolate_between_the_states_around_a_stamp_and_gaps_are_refused() {
        let js = |v: f64| msg::JointState {
            header: msg::Header::default(),
            name: vec!["a".into(), "b".into()],
            position: vec![v, -v],
            velocity: vec![],
            effort: vec![],
        };
        let track = JointTrack {
            stamps: vec![0, 10, 20],
            states: vec![js(0.0), js(1.0), js(3.0)],
        };
        let names = ["b".to_string(), "a".to_string()];
        let (q, gap) = track.at(15, &names, 10).unwrap();
        assert_eq!(q, [-2.0, 2.0]);
        assert_eq!(gap, 5);
        assert_eq!(track.at(20, &names, 10).unwrap(), (vec![-3.0, 3.0], 0));
        assert!(track.at(21, &names, 10).unwrap_err().contains("after"));
        assert!(track.at(-1, &names, 10).unwrap_err().contains("before"));
        assert!(track.at(15, &names, 4).unwrap_err().contains("tolerance"));
        // the gap is the farther neighbour, on either side; at the tolerance is within it
        assert_eq!(track.at(12, &names, 10).unwrap().1, 8);
        assert_eq!(track.at(18, &names, 10).unwrap().1, 8);
        assert!(track.at(15, &names, 5).is_ok());
        assert!(track.at(18, &names, 5).unwrap_err().contains("tolerance"));
        assert!(track.at(12, &names, 5).unwrap_err().contains("tolerance"));
        let e = track.at(15, &["c".to_string()], 10).unwrap_err();
        assert!(e.contains("'c'") && e.contains("a, b"), "{e}");
    }

    #[test]
    fn depth_and_colour_pixels_follow_encoding_step_and_byte_order() {
        let img = |enc: &str, be: u8, step: u32, data: &'static [u8]| msg::Image {
            header: msg::Header::default(),
            height: 1,
            width: 2,
            encoding: enc.into(),
            is_bigendian: be,
            step,
            data,
        };
        assert_eq!(
            depth_pixels(&img("16UC1", 0, 4, &[1, 2, 3, 4]), 2, 1).unwrap(),
            [0x0201, 0x0403]
        );
        assert_eq!(
            depth_pixels(&img("16UC1", 1, 4, &[1, 2, 3, 4]), 2, 1).unwrap(),
            [0x0102, 0x0304]
        );
        // two padded rows: each starts a step after the last
        let two = msg::Image {
            height: 2,
            ..img("16UC1", 0, 6, &[1, 0, 2, 0, 9, 9, 3, 0, 4, 0])
        };
        assert_eq!(depth_pixels(&two, 2, 2).unwrap(), [1, 2, 3, 4]);
        let short = msg::Image {
            height: 2,
            ..img("16UC1", 0, 6, &[1, 0, 2, 0, 9, 9, 3, 0, 4])
        };
        assert!(depth_pixels(&short, 2, 2).unwrap_err().contains("needs 10"));
        // padded rows: step 6 for 4 bytes of pixels
        assert_eq!(
            depth_pixels(&img("16UC1", 0, 6, &[1, 0, 2, 0, 9, 9]), 2, 1).unwrap(),
            [1, 2]
        );
        const M: [u8; 8] = {
            let a = 1.25f32.to_le_bytes();
            let b = f32::NAN.to_le_bytes();
            [a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]]
        };
        assert_eq!(
            depth_pixels(&img("32FC1", 0, 8, &M), 2, 1).unwrap(),
            [1250, 0]
        );
        let e = depth_pixels(&img("16UC1", 0, 4, &[1, 2, 3]), 2, 1).unwrap_err();
        assert!(e.contains("truncated"), "{e}");
        assert!(
            depth_pixels(&img("mono8", 0, 2, &[1, 2]), 2, 1)
                .unwrap_err()
                .contains("mono8")
        );
        assert!(
            depth_pixels(&img("16UC1", 0, 4, &[1, 2, 3, 4]), 3, 1)
                .unwrap_err()
                .contains("2x1")
        );
        assert_eq!(
            colour_pixels(&img("bgr8", 0, 6, &[1, 2, 3, 4, 5, 6]), 2, 1).unwrap(),
            [[3, 2, 1], [6, 5, 4]]
        );
        assert_eq!(
            colour_pixels(&img("rgba8", 0, 8, &[1, 2, 3, 0, 4, 5, 6, 0]), 2, 1).unwrap(),
            [[1, 2, 3], [4, 5, 6]]
        );
    }
}
