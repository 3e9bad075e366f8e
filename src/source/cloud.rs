//! Cloud sources: demonstrations that exist only as point clouds, such as
//! the DP3/DemoGen zarrs (`r2rgen import demogen`). No images, no
//! environment scan, no object poses: per frame a cropped, downsampled cloud
//! in the robot `base` frame, a 7-D state `[x, y, z, r1, r2, r3, gripper]`
//! (`base_from_ee` position in metres, three rotation values whose
//! convention the file does not state, gripper ±1) and the actions the
//! source wrote (`state[t] = state[t-1] + action[t]` in the first six
//! columns, the gripper column absolute).
//!
//! A cloud source on disk is a directory:
//!
//! ```text
//! SRC/
//!   cloud_source.toml   the task file (objects, boxes, segments, camera) + provenance
//!   clouds.zarr/        the source episodes (DP3 layout, r2rgen's writer)
//! ```
//!
//! The task file (`--task-boxes FILE`; the four DemoGen tasks are built in
//! by name: `egg`, `sauce`, `flower`, `mug`):
//!
//! ```toml
//! task = "mug"
//! [camera]                # where the clouds were seen from (base frame)
//! width = 1920
//! height = 1080
//! fx = 1354.8
//! fy = 1354.6
//! cx = 986.0
//! cy = 548.7
//! base_from_cam = [[..4..], [..4..], [..4..], [0, 0, 0, 1]]   # optical frame: x right, y down, z forward
//! [[object]]
//! id = 1
//! name = "mug"
//! range = [[-0.10, -0.10], [0.10, 0.10]]                     # x/y translation range (m)
//! boxes = [[[0.3945, 0.0995, 0.0], [0.4915, 0.2390, 0.1876]]] # one per source episode, base frame (m)
//! [[segment]]             # FIRST frame of each segment, the same for every episode
//! kind = "motion"
//! first = 0
//! [[segment]]
//! kind = "skill"
//! first = 5
//! target = [1]
//! ```
//!
//! Object segmentation is DemoGen's: a point inside an object's box (axis
//! aligned, base frame) belongs to that object while the object rests where
//! the box was drawn; everything else is the robot, its tool and what it holds.

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use super::{Annotation, Segment, SegmentKind, SourceError};
use crate::camera::PinholeIntrinsics;
use crate::dataset::zarr::{Codec, DatasetReader, EpisodeRows, ZarrWriter};

/// The task file's name inside a cloud source.
pub const CLOUD_SOURCE_FILE: &str = "cloud_source.toml";
/// The episodes' directory inside a cloud source.
pub const CLOUDS_DIR: &str = "clouds.zarr";
/// State (and action) columns of a cloud source.
pub const CLOUD_STATE_DIMS: usize = 7;

/// The built-in task files: DemoGen's four real-robot tasks (boxes,
/// segments, ranges and camera from `reference/demogen.md` and DemoGen's
/// `mask_util.py` / `config/*.yaml`, facts cited in each file).
pub const BUILTIN_CLOUD_TASKS: [(&str, &str); 4] = [
    ("egg", include_str!("../../configs/demogen/egg.toml")),
    ("sauce", include_str!("../../configs/demogen/sauce.toml")),
    ("flower", include_str!("../../configs/demogen/flower.toml")),
    ("mug", include_str!("../../configs/demogen/mug.toml")),
];

/// The camera the clouds were taken with: pinhole intrinsics and its pose
/// in the base frame (optical frame: x right, y down, z forward).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CloudCamera {
    /// Image width (pixels).
    pub width: u32,
    /// Image height (pixels).
    pub height: u32,
    /// Focal length x (pixels).
    pub fx: f64,
    /// Focal length y (pixels).
    pub fy: f64,
    /// Principal point x (pixels).
    pub cx: f64,
    /// Principal point y (pixels).
    pub cy: f64,
    /// `base_from_cam` as four rows of a 4x4 matrix (metres).
    pub base_from_cam: [[f64; 4]; 4],
    /// Where the numbers come from (free text).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<String>,
}

impl CloudCamera {
    /// The intrinsics.
    pub fn intrinsics(&self) -> PinholeIntrinsics {
        PinholeIntrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }

    /// `base_from_cam` as an isometry; the error says what is wrong.
    pub fn base_from_cam(&self) -> Result<Isometry3<f64>, String> {
        super::iso_from_rows(&self.base_from_cam)
    }
}

/// An object of a cloud task: its id, name, x/y translation range and one
/// first-frame box per source episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CloudObject {
    /// Object id (1..K), as the segments name it.
    pub id: u32,
    /// Name (for messages and reports).
    pub name: String,
    /// Translation range `[[x_min, y_min], [x_max, y_max]]` (metres) of the
    /// skills this object is the first target of.
    pub range: [[f64; 2]; 2],
    /// Per source episode, the axis-aligned box `[min, max]` (base frame,
    /// metres) holding the object's points where it rests.
    pub boxes: Vec<[[f64; 3]; 2]>,
}

/// A segment of a cloud task, by its FIRST frame (DemoGen's
/// `parsing_frames`), shared by all source episodes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CloudSegment {
    /// `skill` or `motion`.
    pub kind: SegmentKind,
    /// First frame (inclusive).
    pub first: usize,
    /// Objects the skill acts on.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub target: Vec<u32>,
    /// Objects in the hand during the skill.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hand: Vec<u32>,
}

/// Provenance written by the importer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CloudOrigin {
    /// The imported file.
    pub path: String,
    /// Episodes and frames imported.
    pub episodes: usize,
    /// Frames imported.
    pub frames: usize,
    /// Largest `|state[t] - state[t-1] - action[t]|` over the first six
    /// columns (the source's action convention, checked on import).
    pub action_residual: f64,
}

/// A cloud task file (`--task-boxes`), and inside a cloud source its copy
/// with the provenance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CloudTask {
    /// Task name.
    pub task: String,
    /// The camera of the clouds.
    pub camera: CloudCamera,
    /// Objects in id order.
    #[serde(rename = "object")]
    pub objects: Vec<CloudObject>,
    /// Segments in time order.
    #[serde(rename = "segment")]
    pub segments: Vec<CloudSegment>,
    /// Set by the importer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imported: Option<CloudOrigin>,
}

impl CloudTask {
    /// Parses a task file's text; `path` names it in errors.
    pub fn parse(path: &Path, text: &str) -> Result<Self, SourceError> {
        let t: Self = toml::from_str(text).map_err(|e| SourceError::Field {
            path: path.to_path_buf(),
            field: "toml".into(),
            frame: None,
            what: e.to_string().trim().replace('\n', " "),
        })?;
        t.check(path)?;
        Ok(t)
    }

    /// A built-in task by name, or a task file by path.
    pub fn load(name_or_path: &str) -> Result<Self, SourceError> {
        if let Some((name, text)) = BUILTIN_CLOUD_TASKS
            .iter()
            .find(|(n, _)| *n == name_or_path)
            .filter(|_| !Path::new(name_or_path).is_file())
        {
            return Self::parse(Path::new(&format!("<built-in {name}>")), text);
        }
        let path = Path::new(name_or_path);
        let text = crate::fsutil::read_text(path).map_err(|error| SourceError::Io {
            path: path.to_path_buf(),
            error: if error.kind() == std::io::ErrorKind::NotFound {
                std::io::Error::new(
                    error.kind(),
                    format!(
                        "no such task file (built-in cloud tasks: {})",
                        BUILTIN_CLOUD_TASKS.map(|(n, _)| n).join(", ")
                    ),
                )
            } else {
                error
            },
        })?;
        Self::parse(path, &text)
    }

    fn check(&self, path: &Path) -> Result<(), SourceError> {
        let bad = |field: String, what: String| SourceError::Field {
            path: path.to_path_buf(),
            field,
            frame: None,
            what,
        };
        let c = &self.camera;
        let k = [c.fx, c.fy, c.cx, c.cy];
        if c.width == 0 || c.height == 0 || c.width > 8192 || c.height > 8192 {
            return Err(bad(
                "camera.width/height".into(),
                format!("{}x{}: need 1..8192 pixels", c.width, c.height),
            ));
        }
        if k.iter().any(|v| !v.is_finite()) || c.fx <= 0.0 || c.fy <= 0.0 {
            return Err(bad(
                "camera.fx/fy/cx/cy".into(),
                format!("{k:?}: need finite values and positive focal lengths"),
            ));
        }
        c.base_from_cam()
            .map_err(|w| bad("camera.base_from_cam".into(), w))?;
        if self.objects.is_empty() {
            return Err(bad("object".into(), "no objects".into()));
        }
        for (i, o) in self.objects.iter().enumerate() {
            let f = |x: &str| format!("object[{i}] ({}).{x}", o.name);
            if o.id as usize != i + 1 {
                return Err(bad(
                    f("id"),
                    format!("ids are 1..K in order; got {} at position {}", o.id, i + 1),
                ));
            }
            let [lo, hi] = o.range;
            if lo
                .iter()
                .chain(&hi)
                .any(|v| !v.is_finite() || v.abs() > 2.0)
                || lo[0] > hi[0]
                || lo[1] > hi[1]
            {
                return Err(bad(
                    f("range"),
                    format!(
                        "{:?}: need [[x_min, y_min], [x_max, y_max]], min <= max, within ±2 m",
                        o.range
                    ),
                ));
            }
            if o.boxes.is_empty() {
                return Err(bad(f("boxes"), "no boxes (one per source episode)".into()));
            }
            for (e, b) in o.boxes.iter().enumerate() {
                let [lo, hi] = b;
                if lo
                    .iter()
                    .chain(hi)
                    .any(|v| !v.is_finite() || v.abs() > 10.0)
                    || (0..3).any(|a| lo[a] >= hi[a])
                {
                    return Err(bad(
                        format!("{}[{e}]", f("boxes")),
                        format!("{b:?}: need [min, max] with min < max on every axis, within 10 m"),
                    ));
                }
            }
            if o.boxes.len() != self.objects[0].boxes.len() {
                return Err(bad(
                    f("boxes"),
                    format!(
                        "{} boxes, object 1 has {}: one per source episode for every object",
                        o.boxes.len(),
                        self.objects[0].boxes.len()
                    ),
                ));
            }
        }
        if self.segments.first().map(|s| s.first) != Some(0) {
            return Err(bad(
                "segment[0].first".into(),
                "the first segment starts at frame 0".into(),
            ));
        }
        for (i, w) in self.segments.windows(2).enumerate() {
            if w[1].first <= w[0].first {
                return Err(bad(
                    format!("segment[{}].first", i + 1),
                    format!(
                        "{} is not after the previous segment's first frame {}",
                        w[1].first, w[0].first
                    ),
                ));
            }
        }
        // the annotation rules (ids known, skills with objects, motions without
        // targets) on a nominal length
        let last = self.segments.last().map_or(0, |s| s.first);
        self.annotation(last + 1)
            .validate(last + 1)
            .map_err(|w| bad("segment".into(), w.replace("annotations[", "segment[")))?;
        // an object first in hand in a later skill was grasped in the skill
        // before, which must act on it: the generator's box classifies the
        // object until that grasp ends, resting where that skill's transform
        // puts it (held from the first skill on, it never classifies)
        let skills: Vec<(usize, &CloudSegment)> = self
            .segments
            .iter()
            .enumerate()
            .filter(|(_, s)| s.kind == SegmentKind::Skill)
            .collect();
        for o in &self.objects {
            let Some(h) = skills.iter().position(|(_, s)| s.hand.contains(&o.id)) else {
                continue;
            };
            if let Some(&(g, grasp)) = h.checked_sub(1).map(|g| &skills[g])
                && !grasp.target.contains(&o.id)
            {
                return Err(bad(
                    format!("segment[{g}].target"),
                    format!(
                        "object {} ({}) is first in hand in segment[{}], so the skill before (its grasp) must target it; targets {:?}",
                        o.id, o.name, skills[h].0, grasp.target
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Source episodes the boxes are given for.
    pub fn episodes(&self) -> usize {
        self.objects.first().map_or(0, |o| o.boxes.len())
    }

    /// The segments as a bundle annotation for an episode of `frames`
    /// frames (last frames inclusive); validate it with
    /// [`Annotation::validate`].
    pub fn annotation(&self, frames: usize) -> Annotation {
        let annotations = self
            .segments
            .iter()
            .enumerate()
            .map(|(i, s)| Segment {
                frame: self
                    .segments
                    .get(i + 1)
                    .map_or(frames.saturating_sub(1), |n| n.first.saturating_sub(1)),
                kind: s.kind,
                target: s.target.clone(),
                hand: s.hand.clone(),
                left_hand: Vec::new(),
                right_hand: Vec::new(),
            })
            .collect();
        Annotation {
            masks: self
                .objects
                .iter()
                .map(|o| (o.id, format!("box:{}", o.name)))
                .collect(),
            arms: vec!["arm".into()],
            annotations,
        }
    }
}

/// A cloud source read back: its task (with provenance) and episodes.
#[derive(Debug, Clone)]
pub struct CloudSource {
    /// The directory.
    pub dir: PathBuf,
    /// The task file as imported.
    pub task: CloudTask,
    /// Source episodes: `frames × N × 6` points (base frame, metres, rgb
    /// 0-255), `frames × 7` state and action rows.
    pub episodes: Vec<EpisodeRows>,
    /// Points per frame.
    pub points_per_frame: usize,
}

/// Whether `dir` holds a cloud source (its task file).
pub fn is_cloud_source(dir: &Path) -> bool {
    dir.join(CLOUD_SOURCE_FILE).is_file()
}

fn zarr_err(e: crate::dataset::zarr::ZarrError) -> SourceError {
    match e {
        crate::dataset::zarr::ZarrError::Zarr { path, what } => SourceError::Field {
            path: path.into(),
            field: "zarr".into(),
            frame: None,
            what,
        },
        e => SourceError::Field {
            path: PathBuf::from("zarr"),
            field: "write".into(),
            frame: None,
            what: e.to_string(),
        },
    }
}

/// `state[t] = state[t-1] + action[t]` holds in a frame within this (float32 rounding).
const RELATION_HOLDS: f64 = 1e-5;

/// A frame that misses the relation by more than this, in a source where
/// most frames hold it, is refused as corrupted (0.1 mm, 1e-4 rad).
const RELATION_BROKEN: f64 = 1e-4;

/// Reads a DP3/DemoGen zarr's episodes and checks them against `task`:
/// 7 state columns, one box per episode, every segment inside every
/// episode, finite values, positions within 10 m, colours within 0-255
/// (and whole numbers throughout when the first frame's are), the gripper
/// column -1, 0 or 1 (±1 or 0/1), the source's action relation measured
/// (and a frame breaking it refused where most frames hold it); the files
/// against `digests.json` where the zarr has one (r2rgen's). A foreign zarr
/// has no checksum: a corrupted value that passes these checks cannot be
/// told from a true one. Errors name the file, the array and the frame.
pub fn read_episodes(
    zarr: &Path,
    task: &CloudTask,
) -> Result<(Vec<EpisodeRows>, usize, f64), SourceError> {
    let rd = DatasetReader::open(zarr).map_err(zarr_err)?;
    let bad = |field: &str, frame: Option<usize>, what: String| SourceError::Field {
        path: zarr.to_path_buf(),
        field: field.into(),
        frame,
        what,
    };
    if rd.dims as usize != CLOUD_STATE_DIMS {
        return Err(bad(
            "data/state",
            None,
            format!(
                "{} columns; a DemoGen/DP3 cloud source has 7: x, y, z, three rotation values, gripper",
                rd.dims
            ),
        ));
    }
    if rd.points_per_frame == 0 || rd.points_per_frame > 1 << 20 {
        return Err(bad(
            "data/point_cloud",
            None,
            format!("{} points per frame", rd.points_per_frame),
        ));
    }
    let episodes = rd.episode_ends.len();
    if episodes != task.episodes() {
        return Err(bad(
            "meta/episode_ends",
            None,
            format!(
                "{episodes} episodes, the task file gives boxes for {} (one per episode)",
                task.episodes()
            ),
        ));
    }
    let mut out = Vec::with_capacity(episodes);
    let mut residual = 0f64;
    // per frame after an episode's first: (frame, column, the largest
    // |state[t] - state[t-1] - action[t]|)
    let mut residuals: Vec<(usize, usize, f64)> = Vec::new();
    // whether the colours are whole numbers (DemoGen's 0-255 are), judged
    // on the first frame
    let mut whole = None;
    let mut start = 0usize;
    for e in 0..episodes {
        let ep = rd.episode(e).map_err(zarr_err)?;
        let frames = ep.frames;
        if let Some((i, sg)) = task
            .segments
            .iter()
            .enumerate()
            .find(|(_, sg)| sg.first >= frames)
        {
            return Err(bad(
                "segment",
                None,
                format!(
                    "segment[{i}] starts at frame {}, but episode {e} has {frames} frames",
                    sg.first
                ),
            ));
        }
        task.annotation(frames).validate(frames).map_err(|w| {
            bad(
                "segment",
                None,
                format!("episode {e} ({frames} frames): {w}"),
            )
        })?;
        // a box that holds (almost) nothing: the boxes of another task, or another frame
        let n = rd.points_per_frame as usize;
        for o in &task.objects {
            let [lo, hi] = o.boxes[e];
            let inside = ep.points[..n * 6]
                .chunks_exact(6)
                .filter(|p| (0..3).all(|a| (lo[a]..=hi[a]).contains(&f64::from(p[a]))))
                .count();
            if inside < (n / 100).max(1) {
                return Err(bad(
                    "data/point_cloud",
                    Some(start),
                    format!(
                        "episode {e}: object {} ({})'s box {:?} holds {inside} of the first frame's {n} points: boxes of another task?",
                        o.id, o.name, o.boxes[e]
                    ),
                ));
            }
        }
        let d = CLOUD_STATE_DIMS;
        let whole = *whole.get_or_insert_with(|| {
            ep.points[..n * 6]
                .chunks_exact(6)
                .all(|p| p[3..].iter().all(|v| v.fract() == 0.0))
        });
        for t in 0..frames {
            let g = start + t;
            let (s, a) = (
                &ep.state[t * d..(t + 1) * d],
                &ep.action[t * d..(t + 1) * d],
            );
            if s.iter().chain(a).any(|v| !v.is_finite()) {
                return Err(bad("data/state|action", Some(g), "not finite".into()));
            }
            if let Some((what, v)) = [("data/state", s[6]), ("data/action", a[6])]
                .into_iter()
                .find(|(_, v)| ![-1.0, 0.0, 1.0].contains(v))
            {
                return Err(bad(
                    what,
                    Some(g),
                    format!("gripper column {v}: DemoGen/DP3 gripper values are -1, 0 or 1"),
                ));
            }
            if s[..3].iter().any(|v| v.abs() > 10.0) {
                return Err(bad(
                    "data/state",
                    Some(g),
                    format!(
                        "position {:?} is beyond 10 m of the base: not metres?",
                        &s[..3]
                    ),
                ));
            }
            if t > 0 {
                let p = &ep.state[(t - 1) * d..t * d];
                let (c, r) = (0..6)
                    .map(|c| (c, f64::from((s[c] - p[c] - a[c]).abs())))
                    .fold((0, 0.0), |m, x| if x.1 > m.1 { x } else { m });
                residual = residual.max(r);
                residuals.push((g, c, r));
            }
            let pts = &ep.points[t * n * 6..(t + 1) * n * 6];
            if let Some(i) = pts.iter().position(|v| !v.is_finite()) {
                return Err(bad(
                    "data/point_cloud",
                    Some(g),
                    format!("point {} is not finite", i / 6),
                ));
            }
            // colours 0-255; whole numbers throughout when the first
            // frame's are (DemoGen's are): a flipped bit in a colour's
            // mantissa makes a fraction, one in its sign a negative
            if let Some(i) = (0..n).find(|i| {
                pts[i * 6 + 3..i * 6 + 6]
                    .iter()
                    .any(|v| !(0.0..=255.0).contains(v) || (whole && v.fract() != 0.0))
            }) {
                return Err(bad(
                    "data/point_cloud",
                    Some(g),
                    format!(
                        "point {i}'s colour {:?} is {}: a corrupted chunk?",
                        &pts[i * 6 + 3..i * 6 + 6],
                        if whole {
                            "not whole numbers 0-255 as every colour of the first frame is"
                        } else {
                            "outside 0-255"
                        }
                    ),
                ));
            }
            if let Some(i) = (0..n).find(|i| pts[i * 6..i * 6 + 3].iter().any(|v| v.abs() > 10.0)) {
                return Err(bad(
                    "data/point_cloud",
                    Some(g),
                    format!(
                        "point {i} at {:?} is beyond 10 m of the base: not metres?",
                        &pts[i * 6..i * 6 + 3]
                    ),
                ));
            }
        }
        start += frames;
        out.push(ep);
    }
    // where the relation holds (DemoGen's four zarrs: to 1e-7 in every
    // frame), a frame that breaks it is a corrupted state or action value
    let holds = residuals.iter().filter(|r| r.2 < RELATION_HOLDS).count();
    if holds * 2 > residuals.len()
        && let Some((g, c, r)) = residuals.iter().find(|r| r.2 > RELATION_BROKEN)
    {
        return Err(bad(
            "data/state|action",
            Some(*g),
            format!(
                "column {c}: |state[t] - state[t-1] - action[t]| = {r:.2e}, where {holds} of {} frames hold it within {RELATION_HOLDS:.0e}: a corrupted value?",
                residuals.len()
            ),
        ));
    }
    Ok((out, rd.points_per_frame as usize, residual))
}

/// `r2rgen import demogen`: a DP3/DemoGen zarr and its task file into a
/// cloud source at `out` (written to a temporary sibling and renamed;
/// refused when `out` exists unless `replace`). Returns the task as written.
pub fn import_demogen(
    zarr: &Path,
    task: &CloudTask,
    out: &Path,
    replace: bool,
) -> Result<CloudTask, SourceError> {
    let (episodes, n, residual) = read_episodes(zarr, task)?;
    let io = |path: &Path, error: std::io::Error| SourceError::Io {
        path: path.to_path_buf(),
        error,
    };
    if out.exists() && !replace {
        return Err(io(
            out,
            std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "exists; choose another --out or pass --force",
            ),
        ));
    }
    if out.exists() && !is_cloud_source(out) {
        return Err(io(
            out,
            std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "exists and is not a cloud source: not replaced",
            ),
        ));
    }
    let mut task = task.clone();
    task.imported = Some(CloudOrigin {
        path: zarr.display().to_string(),
        episodes: episodes.len(),
        frames: episodes.iter().map(|e| e.frames).sum(),
        action_residual: residual,
    });
    let text = toml::to_string_pretty(&task).map_err(|e| SourceError::Field {
        path: out.join(CLOUD_SOURCE_FILE),
        field: "toml".into(),
        frame: None,
        what: e.to_string(),
    })?;
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(|e| io(out, e))?;
    }
    super::bundle::write_dir_atomically(out, |stage| {
        std::fs::create_dir_all(stage).map_err(|e| io(stage, e))?;
        std::fs::write(stage.join(CLOUD_SOURCE_FILE), &text)
            .map_err(|e| io(&stage.join(CLOUD_SOURCE_FILE), e))?;
        let mut w = ZarrWriter::create(
            &stage.join(CLOUDS_DIR),
            n,
            CLOUD_STATE_DIMS,
            Codec::default(),
            false,
        )
        .map_err(zarr_err)?;
        for ep in &episodes {
            w.push_episode(ep.frames, &ep.points, &ep.state, &ep.action)
                .map_err(zarr_err)?;
        }
        w.finish(&[]).map_err(zarr_err)?;
        Ok(())
    })?;
    Ok(task)
}

impl CloudSource {
    /// Reads the cloud source at `dir`, checking it as the importer did.
    pub fn read(dir: &Path) -> Result<Self, SourceError> {
        let file = dir.join(CLOUD_SOURCE_FILE);
        let text = crate::fsutil::read_text(&file).map_err(|error| SourceError::Io {
            path: file.clone(),
            error,
        })?;
        let task = CloudTask::parse(&file, &text)?;
        let (episodes, points_per_frame, _) = read_episodes(&dir.join(CLOUDS_DIR), &task)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            task,
            episodes,
            points_per_frame,
        })
    }
}
