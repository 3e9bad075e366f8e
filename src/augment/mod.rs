//! Group-wise augmentation (Aug): sampled object-group and base transforms,
//! backtracking, skill transforms, motion re-planning, IK and the in-hand
//! object bookkeeping. One [`DemoSpec`] → one [`AugmentedDemo`] or a
//! counted [`Rejection`].
//!
//! Frames (DESIGN.md): `X_i` and `X_b` act on the world (table) frame from
//! the left: `world_from_ee_hat(t) = X_i * world_from_ee(t)` in skills,
//! `world_from_mobile_base_hat = X_b * world_from_mobile_base`.

pub mod backtrack;
pub mod cloud;
pub mod collide;
pub mod observe;
pub mod plan;

use std::collections::{BTreeMap, BTreeSet};
use std::f64::consts::PI;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use backtrack::{
    Backtrack, BacktrackError, SkillObjects, TransformOrigin, backtrack, rest_skill,
};
pub use collide::{LinkShapes, ObstacleGrid};
pub use observe::{DeployCamera, Observer, SceneParts};
pub use plan::{MotionPlanner, PlanFailure};

use crate::parse::ParsedSource;
use crate::source::SegmentKind;

/// A planar range: x, y (metres, world) and yaw (radians).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanarRange {
    /// x range.
    pub x: [f64; 2],
    /// y range.
    pub y: [f64; 2],
    /// yaw range.
    pub yaw: [f64; 2],
}

impl PlanarRange {
    fn draw(&self, rng: &mut ChaCha8Rng) -> [f64; 3] {
        self.draw_inset(rng, 0.0)
    }

    /// A draw with x and y kept `inset` metres inside the range (the middle
    /// where the range is narrower than `2 * inset`), so a later
    /// perturbation of up to `inset` stays inside.
    fn draw_inset(&self, rng: &mut ChaCha8Rng, inset: f64) -> [f64; 3] {
        let pick = |rng: &mut ChaCha8Rng, a: [f64; 2], inset: f64| {
            let (lo, hi) = if a[1] - a[0] > 2.0 * inset {
                (a[0] + inset, a[1] - inset)
            } else {
                let m = 0.5 * (a[0] + a[1]);
                (m, m)
            };
            if hi > lo {
                rng.random_range(lo..=hi)
            } else {
                lo
            }
        };
        [
            pick(rng, self.x, inset),
            pick(rng, self.y, inset),
            pick(rng, self.yaw, 0.0),
        ]
    }

    /// Whether `(x, y)` lies inside (yaw is not checked: it is a sampling range).
    pub fn contains_xy(&self, x: f64, y: f64) -> bool {
        x >= self.x[0] - 1e-9
            && x <= self.x[1] + 1e-9
            && y >= self.y[0] - 1e-9
            && y <= self.y[1] + 1e-9
    }
}

/// Where things may go: per object id its workspace region (absolute
/// table poses), and the base's displacement range relative to the source
/// docking pose (x, y in the world frame, yaw about the base origin).
#[derive(Debug, Clone, PartialEq)]
pub struct Workspace {
    /// Object id → region of its resting pose.
    pub regions: BTreeMap<u32, PlanarRange>,
    /// Base displacement range.
    pub base: PlanarRange,
    /// Objects whose yaw a camera cannot see (rotationally symmetric about
    /// their vertical axis). A skill whose targets are all such objects
    /// gets no yaw of its own: its fresh transform turns with the base's
    /// sampled yaw only (so its motion keeps its heading relative to the
    /// robot) and its perturbations only translate. A sampled yaw there
    /// would turn the approach (and the wrist) by an amount no observation
    /// shows, giving one cloud many target motions.
    pub yaw_symmetric: BTreeSet<u32>,
}

impl Workspace {
    /// The workspace of `task`: its objects' regions, and the base range of
    /// its `[generation]` section (default ±5 cm in x, ±10 cm in y,
    /// ±0.15 rad, the docking spread of a mobile base).
    pub fn of_task(task: &crate::sim::task::TaskSpec) -> Self {
        let range = |r: &crate::sim::task::Region| PlanarRange {
            x: r.x,
            y: r.y,
            yaw: r.yaw,
        };
        Self {
            regions: task
                .objects
                .iter()
                .map(|o| (o.id, range(&o.region)))
                .collect(),
            base: task
                .generation
                .base
                .as_ref()
                .map(range)
                .unwrap_or(PlanarRange {
                    x: [-0.05, 0.05],
                    y: [-0.10, 0.10],
                    yaw: [-0.15, 0.15],
                }),
            yaw_symmetric: task
                .objects
                .iter()
                .filter(|o| o.is_yaw_symmetric())
                .map(|o| o.id)
                .collect(),
        }
    }
}

/// Options of the augmentation.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentOptions {
    /// The workspace.
    pub workspace: Workspace,
    /// Number of layouts N.
    pub layouts: usize,
    /// Perturbations per layout (3 in the paper).
    pub perturbations: usize,
    /// Perturbation translation radius (metres; 0.015).
    pub perturb_radius_m: f64,
    /// Perturbation rotation bound (radians; 20°).
    pub perturb_yaw_rad: f64,
    /// Move the base (false: the `base` ablation).
    pub move_base: bool,
    /// Master seed.
    pub seed: u64,
    /// Largest joint step between frames (radians).
    pub max_joint_step: f64,
    /// Object footprints closer than this are "into each other" (metres).
    pub min_gap_m: f64,
}

impl AugmentOptions {
    /// Defaults for `workspace`: 3 perturbations of 1.5 cm / 20°, base moved.
    pub fn new(workspace: Workspace, layouts: usize, seed: u64) -> Self {
        Self {
            workspace,
            layouts,
            perturbations: 3,
            perturb_radius_m: 0.015,
            perturb_yaw_rad: 20f64.to_radians(),
            move_base: true,
            seed,
            max_joint_step: 0.5,
            min_gap_m: 0.005,
        }
    }
}

/// Why a sampled demo was not written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rejection {
    /// An object would rest outside its workspace region.
    OutsideWorkspace,
    /// Two resting objects would be inside each other.
    ObjectsOverlap,
    /// Backtracking: fixed objects carry different transforms.
    InconsistentGroups,
    /// IK found no solution within the joint limits for some frame.
    Unreachable,
    /// IK solutions jump more than the joint-step limit between frames.
    JointJump,
    /// No collision-free motion between two skills.
    Collision,
    /// A task object is not seen by the deployment camera: in the first
    /// frame (exterior camera) or in any frame (wrist camera).
    Unseen,
    /// Some TCP orientation is turned more than [`ROTATION_SHELL_RAD`] from
    /// the arm's home orientation (even with the gripper's half-turn
    /// symmetry used): near the rotation vector's wrap at π, where one
    /// orientation has two values and a step can jump by 2π.
    RotationShell,
}

/// Largest angle (radians) a written TCP orientation may be turned from its
/// arm's home orientation: 0.9 π. Inside it the `rotvec_home` columns (and
/// the home-hemisphere quaternion) are a continuous, one-to-one function of
/// the orientation, changing by at most 1.5× the angle the TCP turned
/// between two frames (the log map's Jacobian norm θ / (2 sin(θ/2)) is 1.43
/// at 0.9 π).
pub const ROTATION_SHELL_RAD: f64 = 0.9 * PI;

impl Rejection {
    /// All reasons, in report order.
    pub const ALL: [Rejection; 8] = [
        Rejection::OutsideWorkspace,
        Rejection::ObjectsOverlap,
        Rejection::InconsistentGroups,
        Rejection::Unreachable,
        Rejection::JointJump,
        Rejection::Collision,
        Rejection::Unseen,
        Rejection::RotationShell,
    ];

    /// snake_case name as in the report.
    pub fn name(&self) -> &'static str {
        match self {
            Rejection::OutsideWorkspace => "outside_workspace",
            Rejection::ObjectsOverlap => "objects_overlap",
            Rejection::InconsistentGroups => "inconsistent_groups",
            Rejection::Unreachable => "unreachable",
            Rejection::JointJump => "joint_jump",
            Rejection::Collision => "collision",
            Rejection::Unseen => "unseen",
            Rejection::RotationShell => "rotation_shell",
        }
    }
}

/// One sample: which layout, perturbation and replay, and its transforms.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSpec {
    /// Layout index (0..N).
    pub layout: usize,
    /// Perturbation index (0..3).
    pub perturbation: usize,
    /// Source recording used (0..3).
    pub replay: usize,
    /// Per skill (time order), its transform `X` (fresh or inherited).
    pub skill_x: Vec<Isometry3<f64>>,
    /// Base transform `X_b` (world frame, left-multiplied).
    pub base_x: Isometry3<f64>,
    /// Seed of this demo's observation sampling.
    pub seed: u64,
}

/// One arm of an augmented demo.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentedArm {
    /// `world_from_base_hat` of the arm.
    pub world_from_base: Isometry3<f64>,
    /// `world_from_ee_hat` per frame.
    pub world_from_ee: Vec<Isometry3<f64>>,
    /// Gripper opening per frame (metres).
    pub width: Vec<f64>,
    /// Joints per frame (chain order).
    pub q: Vec<Vec<f64>>,
    /// Commanded gripper width per frame (metres).
    pub action_width: Vec<f64>,
}

impl AugmentedArm {
    /// Commanded `world_from_ee` at frame `t`: the next frame's pose (the last frame holds).
    pub fn action_world_from_ee(&self, t: usize) -> Isometry3<f64> {
        let n = self.world_from_ee.len();
        self.world_from_ee[(t + 1).min(n.saturating_sub(1))]
    }
}

/// A generated demonstration before observation synthesis.
#[derive(Debug, Clone, PartialEq)]
pub struct AugmentedDemo {
    /// The sample.
    pub spec: DemoSpec,
    /// `world_from_mobile_base_hat`.
    pub world_from_mobile_base: Isometry3<f64>,
    /// Per arm (rig order).
    pub arms: Vec<AugmentedArm>,
    /// Per object (source order), `world_from_obj_hat` per frame.
    pub world_from_obj: Vec<Vec<Isometry3<f64>>>,
    /// Segments: `(kind, first, last)` frame ranges of the new timeline.
    pub segments: Vec<(SegmentKind, usize, usize)>,
}

impl AugmentedDemo {
    /// Frames.
    pub fn len(&self) -> usize {
        self.arms.first().map_or(0, |a| a.world_from_ee.len())
    }

    /// True without frames.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A planar transform `T(c + t) Rz(yaw) T(-c)` (world frame): rotation by
/// `yaw` about the vertical through `c`, then translation by `t`.
pub fn planar_about(c: [f64; 2], t: [f64; 2], yaw: f64) -> Isometry3<f64> {
    Translation3::new(c[0] + t[0], c[1] + t[1], 0.0)
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * Translation3::new(-c[0], -c[1], 0.0)
}

fn yaw_of(p: &Isometry3<f64>) -> f64 {
    let x = p.rotation * Vector3::x();
    x.y.atan2(x.x)
}

/// The source's skills, their backtracking and per-skill anchors.
#[derive(Debug, Clone)]
pub struct SkillPlan {
    /// Skill objects in time order.
    pub skills: Vec<SkillObjects>,
    /// Segment index of each skill.
    pub segment_of: Vec<usize>,
    /// The backtracking result.
    pub backtrack: Backtrack,
}

impl SkillPlan {
    /// From the parsed source's segments.
    pub fn new(src: &ParsedSource) -> Result<Self, BacktrackError> {
        let mut skills = Vec::new();
        let mut segment_of = Vec::new();
        for (i, s) in src.segments.iter().enumerate() {
            if s.is_skill() {
                skills.push(SkillObjects {
                    target: s.segment.target.clone(),
                    hand: s.segment.in_hand().collect(),
                });
                segment_of.push(i);
            }
        }
        let backtrack = backtrack(&skills)?;
        Ok(Self {
            skills,
            segment_of,
            backtrack,
        })
    }
}

impl SkillPlan {
    /// The anchor of fresh skill `i`: the object (id) whose pose at the
    /// returned source frame is drawn uniformly in its workspace region.
    ///
    /// Preferably an object whose *initial* resting pose (frame 0) carries
    /// `X_i` — the regions are where objects start, so e.g. in stack_brick
    /// the last skill's transform is anchored on the tower's bottom brick
    /// at frame 0, not on the brick lying on it. When no object starts
    /// under `X_i` (build_bridge's deck placement), the skill's first
    /// target at the skill's start, else its first in-hand object at the
    /// skill's end.
    pub fn anchor_of(&self, src: &ParsedSource, i: usize) -> (u32, usize) {
        let s = &self.skills[i];
        let carries_at_start = |id: u32| {
            rest_skill(&self.skills, &self.segment_of, id, 0)
                .map(|r| self.backtrack.transform_of[r] == i)
                .unwrap_or(false)
        };
        let group = s.target.iter().chain(&s.hand).copied();
        let others = src.objects.iter().map(|o| o.id);
        if let Some(id) = group.chain(others).find(|id| carries_at_start(*id)) {
            return (id, 0);
        }
        let seg = &src.segments[self.segment_of[i]];
        match s.target.first() {
            Some(a) => (*a, seg.first),
            None => (s.hand.first().copied().unwrap_or(0), seg.last),
        }
    }
}

/// Largest horizontal distance of each object's template points from its
/// frame origin (metres), in `src.objects` order: the footprint radius.
fn footprint_radius(src: &ParsedSource) -> Vec<f64> {
    src.objects
        .iter()
        .map(|o| {
            o.cloud
                .xyz
                .iter()
                .map(|p| (p.x as f64).hypot(p.y as f64))
                .fold(0.0, f64::max)
        })
        .collect()
}

/// Fresh transforms that must equal another one because of how the
/// objects start: an object resting *on* another at frame 0 (footprints
/// overlapping, frame origin — the bottom face — at least 5 mm higher)
/// starts under its support's transform (pot_food: the lid that is lifted
/// off first moves with the pot it lies on). Map: fresh skill → the fresh
/// skill whose transform it takes.
fn start_ties(src: &ParsedSource, plan: &SkillPlan, min_gap_m: f64) -> BTreeMap<usize, usize> {
    let radius = footprint_radius(src);
    let start_of = |k: usize| {
        rest_skill(&plan.skills, &plan.segment_of, src.objects[k].id, 0)
            .map(|r| plan.backtrack.transform_of[r])
    };
    let mut tie = BTreeMap::new();
    let n = src.objects.len();
    for up in 0..n {
        for down in 0..n {
            let (pu, pd) = (
                src.objects[up].world_from_obj[0].translation.vector,
                src.objects[down].world_from_obj[0].translation.vector,
            );
            let on_top = up != down
                && pu.z > pd.z + 0.005
                && (pu - pd).xy().norm() < radius[up] + radius[down] + min_gap_m;
            if let (true, Some(a), Some(b)) = (on_top, start_of(up), start_of(down))
                && a != b
            {
                tie.insert(a, b);
            }
        }
    }
    // follow chains (a brick on a brick on a brick) to their root
    let keys: Vec<usize> = tie.keys().copied().collect();
    for a in keys {
        let mut root = a;
        for _ in 0..n {
            match tie.get(&root) {
                Some(&b) if b != a => root = b,
                _ => break,
            }
        }
        if root != a {
            tie.insert(a, root);
        } else {
            tie.remove(&a);
        }
    }
    tie
}

/// Samples the `3 × N × 3` specs (layouts × perturbations × replays) of
/// `src`, deterministic in `opts.seed`. Each fresh transform is drawn so
/// its anchor ([`SkillPlan::anchor_of`]) lands uniformly in its region.
pub fn sample_specs(src: &ParsedSource, plan: &SkillPlan, opts: &AugmentOptions) -> Vec<DemoSpec> {
    let mut specs = Vec::new();
    let replays = src.replays.len().clamp(1, 3);
    let tie = start_ties(src, plan, opts.min_gap_m);
    // a fresh transform's yaw is invisible when every object it moves as a
    // target (over every skill that uses it, start ties included) is
    // yaw-symmetric: objects in hand ride the motion, whatever its heading
    let free_yaw = |i: usize| -> bool {
        let mut targets = plan
            .backtrack
            .transform_of
            .iter()
            .enumerate()
            .filter(|(_, x)| tie.get(*x).copied().unwrap_or(**x) == i)
            .flat_map(|(j, _)| plan.skills[j].target.iter())
            .peekable();
        targets.peek().is_some() && targets.all(|t| opts.workspace.yaw_symmetric.contains(t))
    };
    for l in 0..opts.layouts {
        let mut rng =
            ChaCha8Rng::seed_from_u64(opts.seed ^ (l as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        // fresh transforms per skill, with their anchor positions after the
        // move; a yaw-free group's rotation is set once the base's is drawn
        let mut fresh: BTreeMap<usize, (Isometry3<f64>, [f64; 2])> = BTreeMap::new();
        let mut yaw_free: BTreeMap<usize, ([f64; 2], [f64; 2])> = BTreeMap::new();
        for (i, origin) in plan.backtrack.origin.iter().enumerate() {
            if *origin != TransformOrigin::Fresh || tie.contains_key(&i) {
                continue;
            }
            let (anchor, frame) = plan.anchor_of(src, i);
            let x = match (
                src.object_index(anchor),
                opts.workspace.regions.get(&anchor),
            ) {
                (Some(k), Some(region)) => {
                    // the draw is the anchor's new *starting* pose; the
                    // displacement from its source start moves its pose at
                    // `frame` (the same pose when frame = 0), so a spot
                    // that is not a start (a put-aside place, a finished
                    // tower) moves like the start would
                    let p0 = src.objects[k].world_from_obj[0];
                    let p = src.objects[k].world_from_obj[frame];
                    let [nx, ny, nyaw] = region.draw_inset(&mut rng, opts.perturb_radius_m);
                    let c = [p.translation.x, p.translation.y];
                    let t = [nx - p0.translation.x, ny - p0.translation.y];
                    if free_yaw(i) {
                        yaw_free.insert(i, (c, t));
                    }
                    let x = planar_about(c, t, wrap(nyaw - yaw_of(&p0)));
                    (x, [c[0] + t[0], c[1] + t[1]])
                }
                _ => (Isometry3::identity(), [0.0, 0.0]),
            };
            fresh.insert(i, x);
        }
        let base_draw = opts.workspace.base.draw(&mut rng);
        let base_yaw = if opts.move_base { base_draw[2] } else { 0.0 };
        for (i, (c, t)) in &yaw_free {
            if let Some(f) = fresh.get_mut(i) {
                f.0 = planar_about(*c, *t, base_yaw);
            }
        }
        for p in 0..opts.perturbations {
            let mut prng = ChaCha8Rng::seed_from_u64(
                opts.seed ^ (l as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((p as u64 + 1) << 48),
            );
            let mut perturbed: BTreeMap<usize, Isometry3<f64>> = BTreeMap::new();
            for (i, (x, c)) in &fresh {
                let r = opts.perturb_radius_m * prng.random::<f64>().sqrt();
                let a = prng.random_range(0.0..2.0 * PI);
                let yaw = prng.random_range(-opts.perturb_yaw_rad..=opts.perturb_yaw_rad);
                let yaw = if yaw_free.contains_key(i) { 0.0 } else { yaw };
                perturbed.insert(*i, planar_about(*c, [r * a.cos(), r * a.sin()], yaw) * x);
            }
            let skill_x: Vec<Isometry3<f64>> = plan
                .backtrack
                .transform_of
                .iter()
                .map(|j| {
                    perturbed
                        .get(tie.get(j).unwrap_or(j))
                        .copied()
                        .unwrap_or_else(Isometry3::identity)
                })
                .collect();
            let base_x = if opts.move_base {
                let b = src.world_from_mobile_base.translation.vector;
                planar_about([b.x, b.y], [base_draw[0], base_draw[1]], base_draw[2])
            } else {
                Isometry3::identity()
            };
            for r in 0..replays {
                specs.push(DemoSpec {
                    layout: l,
                    perturbation: p,
                    replay: r,
                    skill_x: skill_x.clone(),
                    base_x,
                    seed: opts
                        .seed
                        .wrapping_mul(6_364_136_223_846_793_005)
                        .wrapping_add(((l * 16 + p * 4 + r) as u64) << 20),
                });
            }
        }
    }
    specs
}

fn wrap(a: f64) -> f64 {
    crate::robot::wrap_to_pi(a)
}

/// Builds the augmented demo of `spec`, or says why it is rejected.
pub fn augment(
    src: &ParsedSource,
    plan: &SkillPlan,
    planner: &MotionPlanner,
    spec: &DemoSpec,
    opts: &AugmentOptions,
) -> Result<AugmentedDemo, Rejection> {
    let nobj = src.objects.len();
    // transform of each object at rest in segment `seg`
    let rest_x = |k: usize, seg: usize| -> Isometry3<f64> {
        rest_skill(&plan.skills, &plan.segment_of, src.objects[k].id, seg)
            .map(|i| spec.skill_x[i])
            .unwrap_or_else(Isometry3::identity)
    };
    // 1. initial resting poses: regions and overlaps
    let init: Vec<Isometry3<f64>> = (0..nobj)
        .map(|k| rest_x(k, 0) * src.objects[k].world_from_obj[0])
        .collect();
    for (k, p) in init.iter().enumerate() {
        if let Some(r) = opts.workspace.regions.get(&src.objects[k].id)
            && !r.contains_xy(p.translation.x, p.translation.y)
        {
            return Err(Rejection::OutsideWorkspace);
        }
    }
    let radius = footprint_radius(src);
    for a in 0..nobj {
        for b in a + 1..nobj {
            let d_src = (src.objects[a].world_from_obj[0].translation.vector
                - src.objects[b].world_from_obj[0].translation.vector)
                .xy()
                .norm();
            let d = (init[a].translation.vector - init[b].translation.vector)
                .xy()
                .norm();
            let need = radius[a] + radius[b] + opts.min_gap_m;
            // objects that touched in the source (stacked, nested) may keep doing so
            if d < need && d_src >= need {
                return Err(Rejection::ObjectsOverlap);
            }
        }
    }
    // 2. the trajectory, segment by segment
    let replay = &src.replays[spec.replay.min(src.replays.len() - 1)];
    let world_from_mobile_base = spec.base_x * src.world_from_mobile_base;
    let narms = src.rig.arms.len();
    let mut arms: Vec<AugmentedArm> = (0..narms)
        .map(|k| AugmentedArm {
            world_from_base: world_from_mobile_base
                * src.rig.mobile_base_from_arm_base(k, src.lift),
            world_from_ee: Vec::new(),
            width: Vec::new(),
            q: Vec::new(),
            action_width: Vec::new(),
        })
        .collect();
    let home: Vec<UnitQuaternion<f64>> = src
        .rig
        .arms
        .iter()
        .map(|a| a.home_base_from_ee().rotation)
        .collect();
    let world_from_base: Vec<Isometry3<f64>> = arms.iter().map(|a| a.world_from_base).collect();
    let turns = half_turns(src, plan, spec, replay, &world_from_base, &home);
    let mut objs: Vec<Vec<Isometry3<f64>>> = vec![Vec::new(); nobj];
    let mut segments = Vec::new();
    let mut skill_idx = 0usize;
    for (si, seg) in src.segments.iter().enumerate() {
        let start = arms[0].world_from_ee.len();
        if seg.is_skill() {
            let x = spec.skill_x[skill_idx];
            let hand: Vec<u32> = seg.segment.in_hand().collect();
            let turn = &turns[skill_idx];
            for t in seg.first..=seg.last {
                for (k, a) in arms.iter_mut().enumerate() {
                    let tr = &replay.arms[k];
                    let target = x * tr.world_from_ee[t] * turn[k];
                    solve_push(planner, k, a, target, &tr.joints[0], opts)?;
                    a.width.push(tr.width[t]);
                    a.action_width.push(tr.action_width[t]);
                }
                for (k, o) in src.objects.iter().enumerate() {
                    let xo = if hand.contains(&o.id) {
                        x
                    } else {
                        rest_x(k, si)
                    };
                    objs[k].push(xo * o.world_from_obj[t]);
                }
            }
            skill_idx += 1;
        } else {
            // a motion: from where the last segment ended (or the start pose) to
            // the next skill's first frame; after the last skill, it copies
            let next_skill = plan.segment_of.get(skill_idx).copied();
            let begin: Vec<Isometry3<f64>> = if start == 0 {
                (0..narms)
                    .map(|k| spec.base_x * replay.arms[k].world_from_ee[seg.first])
                    .collect()
            } else {
                arms.iter().map(|a| a.world_from_ee[start - 1]).collect()
            };
            match next_skill {
                Some(ns) => {
                    let x = spec.skill_x[skill_idx];
                    let turn = &turns[skill_idx];
                    let first = src.segments[ns].first;
                    let goal: Vec<Isometry3<f64>> = (0..narms)
                        .map(|k| x * replay.arms[k].world_from_ee[first] * turn[k])
                        .collect();
                    // objects held during the motion: those in hand in the next skill
                    let held: Vec<(usize, u32)> = (0..narms)
                        .flat_map(|k| {
                            hand_of_arm(src, &src.segments[ns].segment, k)
                                .into_iter()
                                .map(move |id| (k, id))
                        })
                        .collect();
                    let resting: Vec<(usize, Isometry3<f64>)> = (0..nobj)
                        .filter(|k| !held.iter().any(|(_, id)| *id == src.objects[*k].id))
                        .map(|k| (k, rest_x(k, si) * src.objects[k].world_from_obj[seg.first]))
                        .collect();
                    let in_hand: Vec<(usize, usize, Isometry3<f64>)> = held
                        .iter()
                        .filter_map(|(arm, id)| {
                            let k = src.object_index(*id)?;
                            // grip as in the source at the start of the next skill,
                            // seen from the (possibly half-turned) gripper
                            let ee_from_obj = turn[*arm].inverse()
                                * replay.arms[*arm].world_from_ee[first].inverse()
                                * src.objects[k].world_from_obj[first];
                            Some((*arm, k, ee_from_obj))
                        })
                        .collect();
                    let widths: Vec<(f64, f64)> = (0..narms)
                        .map(|k| {
                            if start == 0 {
                                (
                                    replay.arms[k].width[seg.first],
                                    replay.arms[k].action_width[seg.first],
                                )
                            } else {
                                (arms[k].width[start - 1], arms[k].action_width[start - 1])
                            }
                        })
                        .collect();
                    let seeds: Vec<Vec<f64>> = (0..narms)
                        .map(|k| {
                            if start == 0 {
                                replay.arms[k].joints[seg.first].clone()
                            } else {
                                arms[k].q[start - 1].clone()
                            }
                        })
                        .collect();
                    let src_path: Vec<Vec<Isometry3<f64>>> = (0..narms)
                        .map(|k| {
                            let lo = seg.first.saturating_sub(1);
                            replay.arms[k].world_from_ee[lo..=first].to_vec()
                        })
                        .collect();
                    let motion = planner
                        .plan(plan::MotionRequest {
                            rig: &src.rig,
                            world_from_base: arms.iter().map(|a| a.world_from_base).collect(),
                            begin,
                            goal,
                            include_begin: start == 0,
                            source_path: src_path,
                            seeds,
                            widths: widths.iter().map(|w| w.0).collect(),
                            in_hand: in_hand.clone(),
                            resting: resting.clone(),
                            objects: src,
                            max_joint_step: opts.max_joint_step,
                        })
                        .map_err(|f| match f {
                            PlanFailure::Unreachable => Rejection::Unreachable,
                            PlanFailure::JointJump => Rejection::JointJump,
                            PlanFailure::Collision => Rejection::Collision,
                        })?;
                    for (poses, qs) in motion.world_from_ee.iter().zip(&motion.q) {
                        for (k, a) in arms.iter_mut().enumerate() {
                            a.world_from_ee.push(poses[k]);
                            a.q.push(qs[k].clone());
                            a.width.push(widths[k].0);
                            a.action_width.push(widths[k].1);
                        }
                        for (k, track) in objs.iter_mut().enumerate() {
                            let p = match in_hand.iter().find(|(_, j, _)| *j == k) {
                                Some((arm, _, ee_from_obj)) => poses[*arm] * ee_from_obj,
                                None => rest_x(k, si) * src.objects[k].world_from_obj[seg.first],
                            };
                            track.push(p);
                        }
                    }
                }
                None => {
                    let x = spec
                        .skill_x
                        .last()
                        .copied()
                        .unwrap_or_else(Isometry3::identity);
                    // the copy after the last skill keeps that skill's grasp turn
                    let no_turn = vec![Isometry3::identity(); narms];
                    let turn = turns.last().unwrap_or(&no_turn);
                    for t in seg.first..=seg.last {
                        for (k, a) in arms.iter_mut().enumerate() {
                            let tr = &replay.arms[k];
                            let target = x * tr.world_from_ee[t] * turn[k];
                            solve_push(planner, k, a, target, &tr.joints[0], opts)?;
                            a.width.push(tr.width[t]);
                            a.action_width.push(tr.action_width[t]);
                        }
                        for (k, o) in src.objects.iter().enumerate() {
                            objs[k].push(rest_x(k, si) * o.world_from_obj[t]);
                        }
                    }
                }
            }
        }
        let end = arms[0].world_from_ee.len();
        if end > start {
            segments.push((seg.segment.kind, start, end - 1));
        }
    }
    // every written orientation stays inside the representation's shell
    for (a, h) in arms.iter().zip(&home) {
        let base_from_world = a.world_from_base.inverse();
        if a.world_from_ee
            .iter()
            .any(|p| home_angle(h, &(base_from_world * p)) > ROTATION_SHELL_RAD)
        {
            return Err(Rejection::RotationShell);
        }
    }
    Ok(AugmentedDemo {
        spec: spec.clone(),
        world_from_mobile_base,
        arms,
        world_from_obj: objs,
        segments,
    })
}

/// The objects (ids) arm `k` holds in `segment`: all in-hand objects on a
/// one-arm rig, `left_hand` for the left arm, `right_hand` and `hand` for
/// the right.
fn hand_of_arm(src: &ParsedSource, segment: &crate::source::Segment, k: usize) -> Vec<u32> {
    if src.rig.arms.len() == 1 {
        segment.in_hand().collect()
    } else if src.rig.arms[k].name == "left" {
        segment.left_hand.clone()
    } else {
        segment
            .right_hand
            .iter()
            .chain(&segment.hand)
            .copied()
            .collect()
    }
}

/// Angle (radians, 0..=π) between `base_from_ee`'s orientation and `home`
/// (both in the arm's base frame): the length of the `rotvec_home` columns.
fn home_angle(home: &UnitQuaternion<f64>, base_from_ee: &Isometry3<f64>) -> f64 {
    home.angle_to(&base_from_ee.rotation)
}

/// The half turn about the TCP's z axis (the approach axis), `ee_from_ee'`.
fn half_turn() -> Isometry3<f64> {
    Isometry3::rotation(Vector3::z() * PI)
}

/// Per skill (time order) and arm, the TCP turn `ee_from_ee'` the skill's
/// frames are executed with: the identity, or, for a gripper declared
/// `half_turn_symmetric`, a half turn about the approach axis when that
/// keeps the wrist nearer its home orientation: the largest angle from home
/// over the skill's frames is smaller. A turn cannot change while the arm
/// holds an object (the object would turn with it), so the skills an arm
/// carries an object between (skill `i` with objects in this arm's hand
/// joins skill `i - 1`) share one choice, made over all their frames.
fn half_turns(
    src: &ParsedSource,
    plan: &SkillPlan,
    spec: &DemoSpec,
    replay: &crate::parse::Replay,
    world_from_base: &[Isometry3<f64>],
    home: &[UnitQuaternion<f64>],
) -> Vec<Vec<Isometry3<f64>>> {
    let n = plan.segment_of.len();
    let narms = world_from_base.len();
    let mut out = vec![vec![Isometry3::identity(); narms]; n];
    let turn = half_turn();
    for k in 0..narms {
        let symmetric = src.rig.arms[k]
            .gripper
            .as_ref()
            .is_some_and(|g| g.half_turn_symmetric);
        if !symmetric {
            continue;
        }
        let base_from_world = world_from_base[k].inverse();
        let worst = |skills: std::ops::RangeInclusive<usize>, ee_from_tcp: &Isometry3<f64>| {
            skills
                .flat_map(|i| {
                    let seg = &src.segments[plan.segment_of[i]];
                    (seg.first..=seg.last).map(move |t| (i, t))
                })
                .map(|(i, t)| {
                    let p = base_from_world
                        * spec.skill_x[i]
                        * replay.arms[k].world_from_ee[t]
                        * ee_from_tcp;
                    home_angle(&home[k], &p)
                })
                .fold(0.0, f64::max)
        };
        let mut i = 0;
        while i < n {
            let mut j = i;
            while j + 1 < n
                && !hand_of_arm(src, &src.segments[plan.segment_of[j + 1]].segment, k).is_empty()
            {
                j += 1;
            }
            if worst(i..=j, &turn) < worst(i..=j, &Isometry3::identity()) {
                for row in &mut out[i..=j] {
                    row[k] = turn;
                }
            }
            i = j + 1;
        }
    }
    out
}

/// Solves IK for `world_from_ee` on arm `k` seeded by the previous frame
/// (or `first_seed`), checks the joint step, and appends pose and joints.
fn solve_push(
    planner: &MotionPlanner,
    k: usize,
    a: &mut AugmentedArm,
    world_from_ee: Isometry3<f64>,
    first_seed: &[f64],
    opts: &AugmentOptions,
) -> Result<(), Rejection> {
    let target = a.world_from_base.inverse() * world_from_ee;
    let prev = a.q.last().map(|q| q.as_slice()).unwrap_or(first_seed);
    let q = planner
        .solver(k)
        .solve(&target, prev)
        .map_err(|_| Rejection::Unreachable)?;
    if !a.q.is_empty()
        && q.iter()
            .zip(prev)
            .any(|(x, y)| (x - y).abs() > opts.max_joint_step)
    {
        return Err(Rejection::JointJump);
    }
    a.world_from_ee.push(world_from_ee);
    a.q.push(q);
    Ok(())
}
