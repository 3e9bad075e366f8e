//! Generation from a cloud source ([`crate::source::cloud`]): the
//! group-wise backtracking and the camera-aware processing on recorded
//! point clouds, where no URDF, object poses or environment scan exist.
//!
//! Per generated demo (all in the source's `base` frame, metres):
//! - *Transforms*: the backtracking ([`super::backtrack`]) gives each skill
//!   a fresh or inherited transform `X_i`. Cloud sources do not state
//!   their rotation convention (DemoGen's three rotation values), so `X_i`
//!   is an x/y translation: a z rotation would have to rewrite those
//!   columns, and a guessed convention would write wrong states silently.
//! - *Skills*: every frame of skill `i` is the source frame with the robot
//!   (everything outside the resting objects' boxes: arm, tool, held
//!   object) and the skill's group moved by `X_i`; the states' positions
//!   move by `X_i` too.
//! - *Motions*: the correction `C(t)` of the robot's points and positions
//!   goes from the previous skill's `X` (the identity before the first
//!   skill) to the next skill's, and the motion is re-timed: `K =
//!   ceil(|ΔX| / v)` frames are inserted, `v` the motion's fastest source
//!   step (at least 5 mm), each moving the correction by `ΔX / K` while
//!   the source frame holds, spread evenly among the source's own steps.
//!   No generated step is then faster than the source's fastest. (Without
//!   re-timing, DemoGen's way, the correction is spread over the source's
//!   frames and adds to their speed.) The arm is kept as recorded points
//!   carried by `C(t)`: the cloud has no joints to regenerate it from.
//! - *Resting objects*: the transform of the next skill that involves them
//!   (after their last skill, that one's). An object's box classifies
//!   points only until the skill before the one that holds it ends (the
//!   grasp); after that it travels with the robot.
//! - *Camera-aware processing*: the scene is moved into the source camera's
//!   optical frame and goes through [`CameraAwareProcessor`]'s crop and
//!   z-buffer, each point hiding deeper points within its footprint (the
//!   source's measured point spacing). The kept points, in their exact
//!   base-frame values, are resampled to the source's N per frame: a
//!   uniform choice when there are more, every point plus duplicates drawn
//!   uniformly when there are fewer (a duplicate leaves PointNet's max
//!   pooling unchanged; a zero pad would add a point at the origin).
//! - *States and actions*: the first six action columns are recomputed as
//!   `state[t] - state[t-1]` (the source's relation, checked on import),
//!   the first frame keeps the source's action, the gripper column is the
//!   source frame's.
//! - *Rejections* (counted, never written): two resting objects whose
//!   moved boxes overlap in x/y, an object of which under a quarter of its
//!   points stay visible in the first frame, a frame with no visible point.

use std::collections::BTreeMap;

use glam::Vec3;
use nalgebra::{Isometry3, Point3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::backtrack::{Backtrack, SkillObjects, backtrack};
use crate::camera::{CameraAwareProcessor, CapSteps, PinholeIntrinsics, ProcessingConfig};
use crate::geom::PointCloud;
use crate::source::SegmentKind;
use crate::source::cloud::{CLOUD_STATE_DIMS, CloudSource};

/// Errors setting up a cloud generation.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    /// The options or the source do not fit together; names the option.
    #[error("{0}")]
    Options(String),
    /// The camera-aware processor refused the camera.
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraError),
}

/// Options of a cloud generation.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudOptions {
    /// Master seed.
    pub seed: u64,
    /// Random mode: demos per source episode.
    pub per_source: usize,
    /// Grid mode (DemoGen's `grid`): demos per source episode, a perfect
    /// `2G`-th power for `G` fresh transforms (`s` values per axis and
    /// transform, `s ≥ 2`, spanning each range end to end).
    pub grid: Option<usize>,
    /// Camera-aware processing on (false: DemoGen's behaviour, every
    /// moved point kept, for ablations and comparisons).
    pub cap: bool,
    /// The z-buffer's image is the camera's divided by this (footprints
    /// scale with it, so only the pixel grid coarsens).
    pub downscale: u32,
    /// Re-time motions at the source's speed (false: DemoGen's source frame count).
    pub retime: bool,
    /// The sample spacing declared to the z-buffer, as a multiple of the
    /// source's measured spacing (each point's footprint scales with it).
    pub footprint: f32,
    /// Depth margin of the z-buffer (metres): nearer points within it do not hide.
    pub margin_m: f32,
}

/// The defaults were chosen on the DemoGen sources by what the camera saw
/// must stay seen: `eval clouds` on the source clouds themselves hides
/// 1.4 % (mug) and 2.3 % (egg) of their points with them; a 2 cm margin
/// hid 6.1 % / 9.9 %, a footprint of 0.7 spacings with 4 cm 1.0 % / 1.3 %
/// (but covers less of what lies behind a surface), the full 1920x1080
/// grid about the same at a third of the speed.
impl Default for CloudOptions {
    fn default() -> Self {
        Self {
            seed: 0,
            per_source: 10,
            grid: None,
            cap: true,
            downscale: 2,
            retime: true,
            footprint: 1.0,
            margin_m: 0.04,
        }
    }
}

/// Most demos per source episode (grid or random).
pub const MAX_PER_SOURCE: usize = 10_000;

/// The slowest step a re-timed motion's corrections take (metres per frame).
const MIN_STEP_M: f64 = 0.005;

/// One demo to generate: its source episode and each skill's x/y shift.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CloudSpec {
    /// Source episode.
    pub source: usize,
    /// Index in the sample set.
    pub index: usize,
    /// Per skill (time order), the x/y translation it takes (metres).
    pub shift: Vec<[f64; 2]>,
}

/// Why a cloud demo is not written.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CloudRejection {
    /// Two resting objects' moved boxes overlap in x/y.
    #[error("objects {a} and {b} overlap in frame {frame}")]
    ObjectsOverlap {
        /// First object id.
        a: u32,
        /// Second object id.
        b: u32,
        /// Generated frame.
        frame: usize,
    },
    /// Under a quarter of an object's points stay visible in the first frame.
    #[error("object {object}: {visible:.0}% of its points visible in the first frame")]
    ObjectHidden {
        /// Object id.
        object: u32,
        /// Percent visible.
        visible: f64,
    },
    /// The spec does not fit the source (an episode it does not have, a
    /// shift per skill missing).
    #[error("demo spec does not fit the source: {0}")]
    BadSpec(String),
    /// A frame with no visible point.
    #[error("frame {frame}: no point visible")]
    NothingVisible {
        /// Generated frame.
        frame: usize,
    },
}

impl CloudRejection {
    /// The counted reason's name.
    pub fn name(&self) -> &'static str {
        match self {
            Self::ObjectsOverlap { .. } => "objects_overlap",
            Self::ObjectHidden { .. } => "object_hidden",
            Self::NothingVisible { .. } => "nothing_visible",
            Self::BadSpec(_) => "bad_spec",
        }
    }
}

/// A generated cloud demo (base frame).
#[derive(Debug, Clone, PartialEq)]
pub struct CloudEpisode {
    /// Frames.
    pub frames: usize,
    /// `frames × N × 6` rows: x, y, z (base frame, metres), r, g, b (0-255).
    pub points: Vec<f32>,
    /// `frames × 7` state rows.
    pub state: Vec<f32>,
    /// `frames × 7` action rows.
    pub action: Vec<f32>,
    /// The source frame of each generated frame.
    pub source_frame: Vec<usize>,
    /// Per frame, the points the camera-aware processing kept (before resampling to N).
    pub visible: Vec<usize>,
}

/// One source episode's segments as frame ranges.
#[derive(Debug, Clone)]
struct Seg {
    first: usize,
    last: usize,
    /// Skill index (time order) for skills.
    skill: Option<usize>,
}

/// The generator of one cloud source.
pub struct CloudGenerator<'a> {
    src: &'a CloudSource,
    opts: CloudOptions,
    bt: Backtrack,
    skills: Vec<SkillObjects>,
    /// Per segment index, per object (id order): the skill whose X it rests
    /// with (`None`: an object no skill involves stays where it is).
    rest_skill: Vec<Vec<Option<usize>>>,
    /// Per object: segments (index) after which its box no longer classifies.
    box_until: Vec<Option<usize>>,
    proc: CameraAwareProcessor,
    cam_from_base: Isometry3<f32>,
    /// Per source episode: the measured point spacing (metres).
    pub spacing_m: Vec<f32>,
    scratch: PointCloud,
    out: PointCloud,
}

impl std::fmt::Debug for CloudGenerator<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CloudGenerator")
            .field("task", &self.src.task.task)
            .finish_non_exhaustive()
    }
}

/// Median nearest-neighbour distance of the first frame's points (metres).
fn point_spacing(points: &[f32], n: usize) -> f32 {
    let p: Vec<Vec3> = (0..n)
        .map(|i| Vec3::new(points[i * 6], points[i * 6 + 1], points[i * 6 + 2]))
        .collect();
    let mut d: Vec<f32> = p
        .iter()
        .enumerate()
        .map(|(i, a)| {
            p.iter()
                .enumerate()
                .filter(|(j, b)| *j != i && **b != *a)
                .map(|(_, b)| a.distance_squared(*b))
                .fold(f32::INFINITY, f32::min)
                .sqrt()
        })
        .filter(|v| v.is_finite())
        .collect();
    if d.is_empty() {
        return 0.01;
    }
    d.sort_by(f32::total_cmp);
    d[d.len() / 2]
}

impl<'a> CloudGenerator<'a> {
    /// A generator for `src` with `opts`; errors name the option.
    pub fn new(src: &'a CloudSource, opts: CloudOptions) -> Result<Self, CloudError> {
        let task = &src.task;
        let skills: Vec<SkillObjects> = task
            .segments
            .iter()
            .filter(|s| s.kind == SegmentKind::Skill)
            .map(|s| SkillObjects {
                target: s.target.clone(),
                hand: s.hand.clone(),
            })
            .collect();
        let bt = backtrack(&skills).map_err(|e| CloudError::Options(e.to_string()))?;
        // per segment, per object: the next skill involving it, else its last
        let skill_at: Vec<Option<usize>> = {
            let mut k = 0;
            task.segments
                .iter()
                .map(|s| {
                    (s.kind == SegmentKind::Skill).then(|| {
                        k += 1;
                        k - 1
                    })
                })
                .collect()
        };
        let involves =
            |s: usize, id: u32| skills[s].target.contains(&id) || skills[s].hand.contains(&id);
        let mut rest_skill = Vec::with_capacity(task.segments.len());
        for seg in 0..task.segments.len() {
            let first_skill_from = skill_at[seg..]
                .iter()
                .flatten()
                .next()
                .copied()
                .unwrap_or(skills.len());
            rest_skill.push(
                task.objects
                    .iter()
                    .map(|o| {
                        (first_skill_from..skills.len())
                            .find(|s| involves(*s, o.id))
                            .or_else(|| (0..skills.len()).rev().find(|s| involves(*s, o.id)))
                    })
                    .collect(),
            );
        }
        // a box classifies until the skill before the first that holds the object ends
        // (its grasp, which the task file's check requires to target it)
        let box_until = task
            .objects
            .iter()
            .map(|o| {
                let held = skills.iter().position(|s| s.hand.contains(&o.id))?;
                let grasp = held.checked_sub(1);
                // the segment index of that skill; none: never (held from the start)
                Some(
                    grasp
                        .and_then(|g| skill_at.iter().position(|k| *k == Some(g)))
                        .unwrap_or(usize::MAX),
                )
            })
            .collect();
        if let Some(g) = opts.grid {
            let fresh = bt
                .origin
                .iter()
                .filter(|o| matches!(o, super::backtrack::TransformOrigin::Fresh))
                .count();
            grid_side(g, fresh).ok_or_else(|| {
                CloudError::Options(format!(
                    "--grid {g}: with {fresh} independently moved group(s) the demos per source must be s^{} for a whole s >= 2 (e.g. {})",
                    2 * fresh,
                    2usize.saturating_pow(2 * fresh as u32)
                ))
            })?;
        }
        if opts.grid.is_some_and(|g| g > MAX_PER_SOURCE) || opts.per_source > MAX_PER_SOURCE {
            return Err(CloudError::Options(format!(
                "--grid/--layouts: at most {MAX_PER_SOURCE} demos per source episode"
            )));
        }
        if opts.grid.is_none() && opts.per_source == 0 {
            return Err(CloudError::Options(
                "--layouts: need at least 1 demo per source".into(),
            ));
        }
        if !(1..=16).contains(&opts.downscale) {
            return Err(CloudError::Options("downscale: 1 to 16".into()));
        }
        let cam = &task.camera;
        let s = f64::from(opts.downscale);
        let k = PinholeIntrinsics {
            width: cam.width.div_ceil(opts.downscale),
            height: cam.height.div_ceil(opts.downscale),
            fx: cam.fx / s,
            fy: cam.fy / s,
            cx: (cam.cx + 0.5) / s - 0.5,
            cy: (cam.cy + 0.5) / s - 0.5,
        };
        let mut config = ProcessingConfig::with_range(0.05, 5.0);
        config.zbuffer_radius_px = 0;
        config.voxel_m = 1e-4;
        config.points = src.points_per_frame.max(1);
        let spacing_m: Vec<f32> = src
            .episodes
            .iter()
            .map(|e| point_spacing(&e.points, src.points_per_frame))
            .collect();
        config.zbuffer_margin_m = opts.margin_m;
        let proc = CameraAwareProcessor::new(k, config)?;
        let base_from_cam = cam.base_from_cam().map_err(CloudError::Options)?;
        Ok(Self {
            src,
            opts,
            bt,
            skills,
            rest_skill,
            box_until,
            proc,
            cam_from_base: nalgebra::convert(base_from_cam.inverse()),
            spacing_m,
            scratch: PointCloud::with_capacity(0, false),
            out: PointCloud::with_capacity(0, false),
        })
    }

    /// The shift object `k` (index) takes while resting in segment `seg`.
    fn rest_shift(&self, spec: &CloudSpec, seg: usize, k: usize) -> [f64; 2] {
        self.rest_skill[seg][k].map_or([0.0; 2], |s| spec.shift[s])
    }

    /// Skills whose transform is fresh (time order).
    fn fresh(&self) -> Vec<usize> {
        (0..self.skills.len())
            .filter(|i| self.bt.transform_of[*i] == *i)
            .collect()
    }

    /// The x/y range a fresh skill samples: its first target's (else its first held object's).
    fn range_of(&self, skill: usize) -> [[f64; 2]; 2] {
        let s = &self.skills[skill];
        let id = s.target.first().or(s.hand.first()).copied().unwrap_or(1);
        self.src
            .task
            .objects
            .iter()
            .find(|o| o.id == id)
            .map_or([[0.0; 2]; 2], |o| o.range)
    }

    /// The sample set: per source episode, the grid or `per_source` random draws.
    pub fn specs(&self) -> Vec<CloudSpec> {
        let fresh = self.fresh();
        let mut rng = ChaCha8Rng::seed_from_u64(self.opts.seed);
        let mut out = Vec::new();
        for e in 0..self.src.episodes.len() {
            let draws: Vec<Vec<[f64; 2]>> = match self.opts.grid {
                Some(g) => {
                    let side = grid_side(g, fresh.len()).unwrap_or(2);
                    let axis =
                        |lo: f64, hi: f64, i: usize| lo + (hi - lo) * i as f64 / (side - 1) as f64;
                    (0..g)
                        .map(|mut n| {
                            fresh
                                .iter()
                                .map(|f| {
                                    let [lo, hi] = self.range_of(*f);
                                    let (ix, iy) = (n % side, (n / side) % side);
                                    n /= side * side;
                                    [axis(lo[0], hi[0], ix), axis(lo[1], hi[1], iy)]
                                })
                                .collect()
                        })
                        .collect()
                }
                None => (0..self.opts.per_source)
                    .map(|_| {
                        fresh
                            .iter()
                            .map(|f| {
                                let [lo, hi] = self.range_of(*f);
                                [
                                    rng.random_range(lo[0]..=hi[0]),
                                    rng.random_range(lo[1]..=hi[1]),
                                ]
                            })
                            .collect()
                    })
                    .collect(),
            };
            for d in draws {
                let shift = (0..self.skills.len())
                    .map(|i| {
                        let f = self.bt.transform_of[i];
                        fresh
                            .iter()
                            .position(|x| *x == f)
                            .map_or([0.0; 2], |p| d[p])
                    })
                    .collect();
                out.push(CloudSpec {
                    source: e,
                    index: out.len(),
                    shift,
                });
            }
        }
        out
    }

    /// The segments of source episode `e` as frame ranges.
    fn segs(&self, frames: usize) -> Vec<Seg> {
        let segs = &self.src.task.segments;
        let mut k = 0;
        segs.iter()
            .enumerate()
            .map(|(i, s)| {
                let last = segs.get(i + 1).map_or(frames - 1, |n| n.first - 1);
                let skill = (s.kind == SegmentKind::Skill).then(|| {
                    k += 1;
                    k - 1
                });
                Seg {
                    first: s.first,
                    last,
                    skill,
                }
            })
            .collect()
    }

    /// The timeline of a demo: per generated frame, the segment, the source
    /// frame and the robot's correction (x/y, metres).
    fn timeline(&self, spec: &CloudSpec) -> Vec<(usize, usize, [f64; 2])> {
        let ep = &self.src.episodes[spec.source];
        let d = CLOUD_STATE_DIMS;
        let segs = self.segs(ep.frames);
        let mut out: Vec<(usize, usize, [f64; 2])> = Vec::with_capacity(ep.frames * 2);
        for (si, seg) in segs.iter().enumerate() {
            if let Some(k) = seg.skill {
                let x = spec.shift[k];
                out.extend((seg.first..=seg.last).map(|t| (si, t, x)));
                continue;
            }
            let prev = out.last().map_or([0.0; 2], |f| f.2);
            let next = segs[si + 1..]
                .iter()
                .find_map(|s| s.skill)
                .map_or(prev, |k| spec.shift[k]);
            let m = seg.last - seg.first + 1;
            let delta = [next[0] - prev[0], next[1] - prev[1]];
            let dist = delta[0].hypot(delta[1]);
            if !self.opts.retime || dist == 0.0 {
                // DemoGen's timing: the correction spread over the source's frames
                for j in 0..m {
                    let s = j as f64 / m as f64;
                    out.push((
                        si,
                        seg.first + j,
                        [prev[0] + delta[0] * s, prev[1] + delta[1] * s],
                    ));
                }
                continue;
            }
            // re-timed: K correction steps of at most the motion's fastest
            // source step, spread evenly among its M source steps, so no
            // generated step is faster than the source's
            // (a motion with a next skill ends before the episode does, so
            // `seg.last + 1` is a frame)
            let v = (seg.first.max(1)..=seg.last + 1)
                .map(|t| {
                    (0..3)
                        .map(|c| f64::from(ep.state[t * d + c] - ep.state[(t - 1) * d + c]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .fold(MIN_STEP_M, f64::max);
            let k = (dist / v).ceil() as usize;
            let total = m + k;
            // the transitions between the motion's frames: k corrections and
            // m - 1 source steps; the step into the next skill is a source step
            let inner = total - 1;
            let (mut t, mut done) = (seg.first, 0usize);
            for i in 0..total {
                let s = done as f64 / k as f64;
                out.push((si, t, [prev[0] + delta[0] * s, prev[1] + delta[1] * s]));
                if (i + 1) * k / inner > i * k / inner {
                    done += 1;
                } else {
                    t += 1;
                }
            }
        }
        out
    }

    /// Generates one demo, or says why it is rejected.
    pub fn generate(&mut self, spec: &CloudSpec) -> Result<CloudEpisode, CloudRejection> {
        let src = self.src;
        if spec.source >= src.episodes.len() || spec.shift.len() != self.skills.len() {
            return Err(CloudRejection::BadSpec(format!(
                "episode {} of {}, {} shifts for {} skills",
                spec.source,
                src.episodes.len(),
                spec.shift.len(),
                self.skills.len()
            )));
        }
        let ep = &src.episodes[spec.source];
        let (n, d) = (src.points_per_frame, CLOUD_STATE_DIMS);
        let objects = &src.task.objects;
        let timeline = self.timeline(spec);
        let frames = timeline.len();
        let boxes: Vec<[[f64; 3]; 2]> = objects.iter().map(|o| o.boxes[spec.source]).collect();
        let valid =
            |k: usize, seg: usize| self.box_until[k].is_none_or(|u| u != usize::MAX && seg <= u);
        // moved boxes of resting objects must not overlap
        for (g, (seg, _, _)) in timeline.iter().enumerate() {
            if g > 0 && timeline[g - 1].0 == *seg {
                continue;
            }
            for a in 0..objects.len() {
                for b in a + 1..objects.len() {
                    if !(valid(a, *seg) && valid(b, *seg)) {
                        continue;
                    }
                    let (xa, xb) = (
                        self.rest_shift(spec, *seg, a),
                        self.rest_shift(spec, *seg, b),
                    );
                    let overlap = (0..2).all(|c| {
                        boxes[a][0][c] + xa[c] < boxes[b][1][c] + xb[c]
                            && boxes[b][0][c] + xb[c] < boxes[a][1][c] + xa[c]
                    });
                    if overlap {
                        return Err(CloudRejection::ObjectsOverlap {
                            a: objects[a].id,
                            b: objects[b].id,
                            frame: g,
                        });
                    }
                }
            }
        }
        let mut points = Vec::with_capacity(frames * n * 6);
        let mut state = Vec::with_capacity(frames * d);
        let mut action = Vec::with_capacity(frames * d);
        let mut source_frame = Vec::with_capacity(frames);
        let mut visible = Vec::with_capacity(frames);
        let mut moved: Vec<f32> = Vec::with_capacity(n * 6);
        let mut owner: Vec<u8> = Vec::with_capacity(n);
        self.proc
            .set_point_spacing(Some(self.spacing_m[spec.source] * self.opts.footprint));
        for (g, &(seg, t, c)) in timeline.iter().enumerate() {
            let rows = &ep.points[t * n * 6..(t + 1) * n * 6];
            moved.clear();
            owner.clear();
            for i in 0..n {
                let p = &rows[i * 6..i * 6 + 6];
                let k = (0..objects.len()).find(|k| {
                    valid(*k, seg)
                        && (0..3).all(|a| {
                            let v = f64::from(p[a]);
                            v >= boxes[*k][0][a] && v <= boxes[*k][1][a]
                        })
                });
                let x = match k {
                    Some(k) => self.rest_shift(spec, seg, k),
                    None => c,
                };
                owner.push(k.map_or(0, |k| k as u8 + 1));
                moved.extend_from_slice(&[
                    (f64::from(p[0]) + x[0]) as f32,
                    (f64::from(p[1]) + x[1]) as f32,
                    p[2],
                    p[3],
                    p[4],
                    p[5],
                ]);
            }
            let kept: Vec<u32> = if self.opts.cap {
                self.scratch.clear();
                for i in 0..n {
                    let q = self.cam_from_base
                        * Point3::new(moved[i * 6], moved[i * 6 + 1], moved[i * 6 + 2]);
                    self.scratch.push(Vec3::new(q.x, q.y, q.z), None);
                }
                let steps = CapSteps {
                    crop: true,
                    zbuffer: true,
                    fill: false,
                };
                // the processor's own sampling is not used: rows keep their exact base-frame values
                if self
                    .proc
                    .process_points(&self.scratch, steps, 0, &mut self.out)
                    .is_err()
                {
                    return Err(CloudRejection::NothingVisible { frame: g });
                }
                self.proc.last_kept_indices().to_vec()
            } else {
                (0..n as u32).collect()
            };
            if kept.is_empty() {
                return Err(CloudRejection::NothingVisible { frame: g });
            }
            if g == 0 && self.opts.cap {
                for (k, o) in objects.iter().enumerate() {
                    let total = owner.iter().filter(|w| **w as usize == k + 1).count();
                    let seen = kept
                        .iter()
                        .filter(|i| owner[**i as usize] as usize == k + 1)
                        .count();
                    if total > 0 && seen * 4 < total {
                        return Err(CloudRejection::ObjectHidden {
                            object: o.id,
                            visible: 100.0 * seen as f64 / total as f64,
                        });
                    }
                }
            }
            visible.push(kept.len());
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.opts.seed
                    ^ (spec.index as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
                    ^ (g as u64) << 40,
            );
            let chosen = resample(&kept, n, &mut rng);
            for i in chosen {
                points.extend_from_slice(&moved[i as usize * 6..i as usize * 6 + 6]);
            }
            let mut s: Vec<f32> = ep.state[t * d..(t + 1) * d].to_vec();
            s[0] = (f64::from(s[0]) + c[0]) as f32;
            s[1] = (f64::from(s[1]) + c[1]) as f32;
            let a: Vec<f32> = if g == 0 {
                // the first frame is the source's first (the first segment starts at 0)
                ep.action[..d].to_vec()
            } else {
                let p = &state[(g - 1) * d..g * d];
                let mut a: Vec<f32> = (0..6).map(|c| s[c] - p[c]).collect();
                a.push(ep.action[t * d + 6]);
                a
            };
            state.extend_from_slice(&s);
            action.extend_from_slice(&a);
            source_frame.push(t);
        }
        Ok(CloudEpisode {
            frames,
            points,
            state,
            action,
            source_frame,
            visible,
        })
    }
}

/// `n` of the `kept` indices (ascending input): a uniform choice without
/// replacement in input order when there are more, all of them followed
/// by uniform draws with replacement when there are fewer.
fn resample(kept: &[u32], n: usize, rng: &mut ChaCha8Rng) -> Vec<u32> {
    let m = kept.len();
    if m >= n {
        let mut idx: Vec<usize> = (0..m).collect();
        for i in 0..n {
            let j = rng.random_range(i..m);
            idx.swap(i, j);
        }
        let mut pick: Vec<usize> = idx[..n].to_vec();
        pick.sort_unstable();
        pick.into_iter().map(|i| kept[i]).collect()
    } else {
        let mut out = kept.to_vec();
        out.extend((m..n).map(|_| kept[rng.random_range(0..m)]));
        out
    }
}

/// `s` with `s^(2·groups) == demos`, `s ≥ 2`.
fn grid_side(demos: usize, groups: usize) -> Option<usize> {
    let p = 2 * groups.max(1) as u32;
    (2..=demos)
        .take_while(|s| s.checked_pow(p).is_some_and(|v| v <= demos))
        .find(|s| s.pow(p) == demos)
}

/// How a set of clouds looks from the source camera (DemoGen comparison).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct CloudVisibility {
    /// Frames measured.
    pub frames: usize,
    /// Points measured.
    pub points: usize,
    /// Fraction of points outside the axis-aligned box of every point the
    /// source episodes hold (where the source saw no surface).
    pub outside_source_box: f64,
    /// Fraction of points that project outside the camera's image, lie
    /// behind it or beyond the processing's depth range (0.05..5 m).
    pub out_of_view: f64,
    /// Fraction of points the camera could not see: hidden behind a nearer
    /// point of the same cloud (z-buffer with the source's point footprints),
    /// among those in view.
    pub hidden: f64,
    /// Distinct points per frame, mean (duplicates counted once).
    pub distinct_per_frame: f64,
}

/// Measures `clouds` (`frames × n × 6` rows, base frame) against the
/// source: see [`CloudVisibility`]. Exact duplicates count once.
pub fn measure_visibility(
    src: &CloudSource,
    clouds: &[f32],
    n: usize,
) -> Result<CloudVisibility, CloudError> {
    if n == 0 {
        return Ok(CloudVisibility::default());
    }
    let mut cg = CloudGenerator::new(src, CloudOptions::default())?;
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for e in &src.episodes {
        for p in e.points.chunks_exact(6) {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
    }
    let spacing = cg.spacing_m.iter().copied().fold(0.0, f32::max) * cg.opts.footprint;
    cg.proc.set_point_spacing(Some(spacing));
    let (mut outside, mut in_view, mut seen_total, mut total) = (0usize, 0usize, 0usize, 0usize);
    let frames = clouds.len() / (n * 6);
    let mut out = PointCloud::with_capacity(0, false);
    for f in 0..frames {
        let rows = &clouds[f * n * 6..(f + 1) * n * 6];
        let mut seen: BTreeMap<[u32; 3], ()> = BTreeMap::new();
        cg.scratch.clear();
        for p in rows.chunks_exact(6) {
            if seen
                .insert([p[0].to_bits(), p[1].to_bits(), p[2].to_bits()], ())
                .is_some()
            {
                continue;
            }
            if (0..3).any(|a| p[a] < lo[a] || p[a] > hi[a]) {
                outside += 1;
            }
            let q = cg.cam_from_base * Point3::new(p[0], p[1], p[2]);
            cg.scratch.push(Vec3::new(q.x, q.y, q.z), None);
        }
        total += cg.scratch.len();
        // in view: the processing's own crop; seen: its crop and z-buffer
        for (zbuffer, count) in [(false, &mut in_view), (true, &mut seen_total)] {
            let steps = CapSteps {
                crop: true,
                zbuffer,
                fill: false,
            };
            cg.proc.process_points(&cg.scratch, steps, 0, &mut out)?;
            *count += cg.proc.last_kept_indices().len();
        }
    }
    let frac = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    Ok(CloudVisibility {
        frames,
        points: total,
        outside_source_box: frac(outside, total),
        out_of_view: frac(total - in_view, total),
        hidden: frac(in_view - seen_total, in_view),
        distinct_per_frame: frac(total, frames),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(k: usize, step: f32, copies: usize) -> Vec<f32> {
        let mut v = Vec::new();
        for i in 0..k {
            for j in 0..k {
                for _ in 0..copies {
                    v.extend_from_slice(&[i as f32 * step, j as f32 * step, 0.5, 0.0, 0.0, 0.0]);
                }
            }
        }
        v
    }

    #[test]
    fn point_spacing_is_the_median_nearest_neighbour_distance() {
        let g = grid(10, 0.01, 1);
        assert!((point_spacing(&g, 100) - 0.01).abs() < 1e-6);
        let g = grid(10, 0.007, 1);
        assert!((point_spacing(&g, 100) - 0.007).abs() < 1e-6);
        // duplicates (resampled clouds) are not their own neighbours
        let g = grid(10, 0.01, 2);
        assert!((point_spacing(&g, 200) - 0.01).abs() < 1e-6);
        // one point has no neighbour: the 1 cm default
        assert_eq!(point_spacing(&grid(1, 0.01, 1), 1), 0.01);
        // a row of 13 mm along x, away from the origin and coloured: each point's x, y and z
        // come from its own six values, not from a neighbour's colour
        let row: Vec<f32> = (0..40)
            .flat_map(|i| [0.3 + i as f32 * 0.013, 0.2, 0.7, 0.9, 0.1, 0.4])
            .collect();
        assert!((point_spacing(&row, 40) - 0.013).abs() < 1e-6);
        // 61 random coloured points: the median (the 31st) of each point's distance to
        // its nearest other point, by brute force
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let cloud: Vec<f32> = (0..61 * 6).map(|_| rng.random::<f32>() * 0.2).collect();
        let xyz = |i: usize| [cloud[i * 6], cloud[i * 6 + 1], cloud[i * 6 + 2]];
        let mut nearest: Vec<f64> = (0..61)
            .map(|i| {
                (0..61)
                    .filter(|&j| j != i)
                    .map(|j| {
                        let (a, b) = (xyz(i), xyz(j));
                        (0..3)
                            .map(|c| (f64::from(a[c]) - f64::from(b[c])).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        nearest.sort_by(f64::total_cmp);
        let got = f64::from(point_spacing(&cloud, 61));
        assert!((got - nearest[30]).abs() < 1e-6, "{got} vs {}", nearest[30]);
    }

    #[test]
    fn grid_sides_are_whole_roots_of_at_least_two() {
        assert_eq!(grid_side(9, 1), Some(3));
        assert_eq!(grid_side(100, 1), Some(10));
        assert_eq!(grid_side(16, 1), Some(4));
        assert_eq!(grid_side(16, 2), Some(2));
        assert_eq!(grid_side(81, 2), Some(3));
        assert_eq!(grid_side(9, 2), None);
        assert_eq!(grid_side(10, 1), None);
        assert_eq!(grid_side(1, 1), None);
        assert_eq!(grid_side(0, 1), None);
    }

    #[test]
    fn resampling_chooses_without_replacement_or_fills_with_visible_duplicates() {
        let kept: Vec<u32> = (0..50).map(|i| i * 3).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let few = resample(&kept, 20, &mut rng);
        assert_eq!(few.len(), 20);
        assert!(
            few.windows(2).all(|w| w[0] < w[1]),
            "distinct, in input order"
        );
        assert!(few.iter().all(|i| kept.contains(i)));
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(resample(&kept, 20, &mut rng), few, "one seed, one choice");
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let many = resample(&kept, 80, &mut rng);
        assert_eq!(many.len(), 80);
        assert_eq!(
            &many[..50],
            &kept[..],
            "every visible point, then duplicates"
        );
        assert!(many[50..].iter().all(|i| kept.contains(i)));
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        assert_eq!(resample(&kept, 50, &mut rng), kept);
    }
}
