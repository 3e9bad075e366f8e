//! Motion planning between skill endpoints: Cartesian candidates (lift,
//! transfer at a safe height, descend; a straight line; a higher lift),
//! re-timed at the source segment's speed, each frame solved by IK with
//! continuity and checked for collisions (arm links, gripper and the
//! in-hand object against the environment and the resting objects). The
//! first candidate that passes wins; when none does, a sampling planner in
//! joint space (RRT-Connect, shortcuts, re-timed at the source's speed)
//! tries once more. The gripper is held.

use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::collide::{LinkShapes, ObstacleGrid, hull_of, pose3};
use crate::geom::PointCloud;
use crate::parse::ParsedSource;
use crate::robot::{IkSolver, Rig, RobotError};

/// Why no motion was found (the failure of the last candidate tried).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlanFailure {
    /// Some frame has no IK solution within limits.
    Unreachable,
    /// IK solutions jump more than the joint-step limit.
    JointJump,
    /// Every candidate collides.
    Collision,
}

/// A planning request for all arms of a rig.
pub struct MotionRequest<'a> {
    /// The rig.
    pub rig: &'a Rig,
    /// Per arm `world_from_base_hat`.
    pub world_from_base: Vec<Isometry3<f64>>,
    /// Per arm, where the motion starts (`world_from_ee_hat`).
    pub begin: Vec<Isometry3<f64>>,
    /// Per arm, where the next skill starts.
    pub goal: Vec<Isometry3<f64>>,
    /// Emit the start pose as the first frame (the demo's first segment).
    pub include_begin: bool,
    /// Per arm, the source motion's poses (boundaries included) for speed and height.
    pub source_path: Vec<Vec<Isometry3<f64>>>,
    /// Per arm, joints at `begin`.
    pub seeds: Vec<Vec<f64>>,
    /// Per arm, gripper width held.
    pub widths: Vec<f64>,
    /// `(arm, object index, ee_from_obj)` of held objects.
    pub in_hand: Vec<(usize, usize, Isometry3<f64>)>,
    /// `(object index, world_from_obj_hat)` of resting objects.
    pub resting: Vec<(usize, Isometry3<f64>)>,
    /// The source (object clouds).
    pub objects: &'a ParsedSource,
    /// Largest joint step per frame (radians).
    pub max_joint_step: f64,
}

/// A planned motion: per frame, per arm pose and joints.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    /// `world_from_ee_hat` per frame per arm.
    pub world_from_ee: Vec<Vec<Isometry3<f64>>>,
    /// Joints per frame per arm.
    pub q: Vec<Vec<Vec<f64>>>,
    /// Which candidate was used (0 lift-transfer-descend, 1 straight, 2 high
    /// lift, 3 the joint-space sampling fallback).
    pub candidate: usize,
}

/// The planner of one source: IK solvers, link hulls, the environment grid
/// and the object hulls, built once and shared by all demos.
pub struct MotionPlanner {
    solvers: Vec<Box<dyn IkSolver + Send + Sync>>,
    links: Vec<LinkShapes>,
    env: ObstacleGrid,
    hulls: Vec<Option<parry3d::shape::ConvexPolyhedron>>,
    /// Grid cell (metres).
    pub cell_m: f32,
    /// Check collisions at all (off for ablations that need speed only).
    pub check_collisions: bool,
}

impl std::fmt::Debug for MotionPlanner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MotionPlanner")
            .field("env_cells", &self.env.occupied())
            .finish_non_exhaustive()
    }
}

impl MotionPlanner {
    /// Builds the planner of `src` (environment grid of `cell_m` metres).
    pub fn new(src: &ParsedSource, cell_m: f32) -> Result<Self, RobotError> {
        let solvers = src
            .rig
            .arms
            .iter()
            .map(|a| a.ik_solver())
            .collect::<Result<Vec<_>, _>>()?;
        let links = src
            .rig
            .arms
            .iter()
            .map(|a| LinkShapes::new(&a.model, &src.rig.search_path))
            .collect::<Result<Vec<_>, _>>()?;
        let env = ObstacleGrid::from_points(&src.env.xyz, cell_m, 0.05);
        let hulls = src.objects.iter().map(|o| hull_of(&o.cloud)).collect();
        Ok(Self {
            solvers,
            links,
            env,
            hulls,
            cell_m,
            check_collisions: true,
        })
    }

    /// The IK solver of arm `k`.
    pub fn solver(&self, k: usize) -> &dyn IkSolver {
        self.solvers[k].as_ref()
    }

    /// Plans a motion (see the module docs).
    pub fn plan(&self, req: MotionRequest<'_>) -> Result<Motion, PlanFailure> {
        let narms = req.begin.len();
        // resting objects as an obstacle grid
        let mut pts = PointCloud::new();
        for (k, pose) in &req.resting {
            pts.extend_transformed(&req.objects.objects[*k].cloud, pose, [0; 3]);
        }
        let objects = ObstacleGrid::from_points(&pts.xyz, self.cell_m, 0.02);
        // speed and height of the source motion
        let mut v = Vec::with_capacity(narms);
        let mut w = Vec::with_capacity(narms);
        let mut z_safe = f64::MIN;
        for k in 0..narms {
            let p = &req.source_path[k];
            let (mut len, mut ang) = (0.0, 0.0);
            for pair in p.windows(2) {
                let (dt, dr) = crate::geom::pose_error(&pair[0], &pair[1]);
                len += dt;
                ang += dr;
            }
            let n = p.len().saturating_sub(1).max(1) as f64;
            v.push((len / n).max(0.01));
            w.push((ang / n).max(0.1));
            z_safe = p
                .iter()
                .map(|x| x.translation.z)
                .chain([req.begin[k].translation.z, req.goal[k].translation.z])
                .fold(z_safe, f64::max);
        }
        // an object held by two hands: the second arm keeps its pose relative to the first
        let mut follower: Vec<Option<(usize, Isometry3<f64>)>> = vec![None; narms];
        for (a, ka, _) in &req.in_hand {
            for (b, kb, _) in &req.in_hand {
                if ka == kb && b > a && follower[*b].is_none() {
                    follower[*b] = Some((*a, req.begin[*a].inverse() * req.begin[*b]));
                }
            }
        }
        let mut last = PlanFailure::Collision;
        for candidate in 0..3 {
            let lift = match candidate {
                0 => Some(z_safe),
                1 => None,
                _ => Some(z_safe + 0.08),
            };
            let paths: Vec<CartesianPath> = (0..narms)
                .map(|k| CartesianPath::new(&req.begin[k], &req.goal[k], lift))
                .collect();
            let n = (0..narms)
                .map(|k| {
                    let by_len = (paths[k].length / v[k]).ceil() as usize;
                    let by_ang = (paths[k].angle / w[k]).ceil() as usize;
                    by_len.max(by_ang).max(1)
                })
                .max()
                .unwrap_or(1);
            match self.try_path(&req, &paths, &follower, n, &objects) {
                Ok((poses, q)) => {
                    return Ok(Motion {
                        world_from_ee: poses,
                        q,
                        candidate,
                    });
                }
                Err(f) => last = f,
            }
        }
        // every Cartesian candidate failed: a sampling planner in joint space
        match self.plan_joint_space(&req, &follower, &v, &w, &objects) {
            Ok((poses, q)) => Ok(Motion {
                world_from_ee: poses,
                q,
                candidate: 3,
            }),
            // a goal without an IK solution says the most; then the
            // Cartesian failure, when it was not a collision
            Err(PlanFailure::Unreachable) => Err(PlanFailure::Unreachable),
            Err(_) if last != PlanFailure::Collision => Err(last),
            Err(f) => Err(f),
        }
    }

    #[allow(clippy::type_complexity)]
    fn try_path(
        &self,
        req: &MotionRequest<'_>,
        paths: &[CartesianPath],
        follower: &[Option<(usize, Isometry3<f64>)>],
        n: usize,
        objects: &ObstacleGrid,
    ) -> Result<(Vec<Vec<Isometry3<f64>>>, Vec<Vec<Vec<f64>>>), PlanFailure> {
        let narms = paths.len();
        let first = if req.include_begin { 0 } else { 1 };
        let mut prev: Vec<Vec<f64>> = req.seeds.clone();
        let mut all_poses = Vec::new();
        let mut all_q = Vec::new();
        let mut link_poses = Vec::new();
        for j in first..n {
            let s = j as f64 / n as f64;
            let mut poses: Vec<Isometry3<f64>> = paths.iter().map(|p| p.at(s)).collect();
            for k in 0..narms {
                if let Some((lead, lead_from_k)) = follower[k] {
                    poses[k] = poses[lead] * lead_from_k;
                }
            }
            let mut qs = Vec::with_capacity(narms);
            for k in 0..narms {
                let target = req.world_from_base[k].inverse() * poses[k];
                let q = self.solvers[k]
                    .solve(&target, &prev[k])
                    .map_err(|_| PlanFailure::Unreachable)?;
                if q.iter()
                    .zip(&prev[k])
                    .any(|(a, b)| (a - b).abs() > req.max_joint_step)
                {
                    return Err(PlanFailure::JointJump);
                }
                if self.collides(req, k, &q, &poses[k], objects, &mut link_poses)? {
                    return Err(PlanFailure::Collision);
                }
                qs.push(q);
            }
            prev = qs.clone();
            all_poses.push(poses);
            all_q.push(qs);
        }
        Ok((all_poses, all_q))
    }

    /// Whether arm `k` at joints `q` (its TCP at `world_from_ee`), or an
    /// object it holds, touches the environment or the resting `objects`.
    fn collides(
        &self,
        req: &MotionRequest<'_>,
        k: usize,
        q: &[f64],
        world_from_ee: &Isometry3<f64>,
        objects: &ObstacleGrid,
        link_poses: &mut Vec<Isometry3<f64>>,
    ) -> Result<bool, PlanFailure> {
        if !self.check_collisions {
            return Ok(false);
        }
        let arm = &req.rig.arms[k];
        let full = arm
            .model_q(q, req.widths[k])
            .map_err(|_| PlanFailure::Unreachable)?;
        arm.model
            .link_poses_into(&full, link_poses)
            .map_err(|_| PlanFailure::Unreachable)?;
        for (li, hull) in &self.links[k].shapes {
            let pose = pose3(&(req.world_from_base[k] * link_poses[*li]));
            if self.env.hits(hull, &pose) || objects.hits(hull, &pose) {
                return Ok(true);
            }
        }
        for (_, j, ee_from_obj) in req.in_hand.iter().filter(|(a, _, _)| *a == k) {
            if let Some(h) = &self.hulls[*j] {
                let pose = pose3(&(world_from_ee * ee_from_obj));
                if self.env.hits(h, &pose) || objects.hits(h, &pose) {
                    return Ok(true);
                }
            }
        }
        Ok(false)
    }

    /// The fallback when every Cartesian candidate fails: per arm, a
    /// bidirectional RRT (RRT-Connect) in joint space from the start joints
    /// to an IK solution of the goal, inside the joint limits and a box 1
    /// rad around both, every edge checked each `EDGE_STEP` rad; then
    /// random shortcuts; then re-timed so the TCP keeps the source's speed
    /// (`speed` m and `turn` rad per frame) and no joint steps more than
    /// 70% of the limit. An object held by both hands (a `follower`) keeps
    /// the Cartesian plan only: this returns `Collision`.
    #[allow(clippy::type_complexity, clippy::too_many_arguments)]
    fn plan_joint_space(
        &self,
        req: &MotionRequest<'_>,
        follower: &[Option<(usize, Isometry3<f64>)>],
        speed: &[f64],
        turn: &[f64],
        objects: &ObstacleGrid,
    ) -> Result<(Vec<Vec<Isometry3<f64>>>, Vec<Vec<Vec<f64>>>), PlanFailure> {
        if follower.iter().any(Option::is_some) {
            return Err(PlanFailure::Collision);
        }
        let narms = req.begin.len();
        // one seed per request, from its poses: same request, same motion
        let seed = req.begin.iter().chain(&req.goal).fold(0x5eed_u64, |h, p| {
            let t = p.translation.vector;
            h.rotate_left(17)
                ^ t.x.to_bits()
                ^ t.y.to_bits().rotate_left(21)
                ^ t.z.to_bits().rotate_left(42)
        });
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut link_poses = Vec::new();
        let mut paths = Vec::with_capacity(narms);
        let mut frames = 1usize;
        for k in 0..narms {
            let arm = &req.rig.arms[k];
            let fk = |q: &[f64]| -> Result<Isometry3<f64>, PlanFailure> {
                arm.chain
                    .fk(q)
                    .map(|base_from_ee| req.world_from_base[k] * base_from_ee)
                    .map_err(|_| PlanFailure::Unreachable)
            };
            let start = req.seeds[k].clone();
            let goal = self.solvers[k]
                .solve(&(req.world_from_base[k].inverse() * req.goal[k]), &start)
                .map_err(|_| PlanFailure::Unreachable)?;
            let mut free = |q: &[f64]| -> Result<bool, PlanFailure> {
                let x = fk(q)?;
                Ok(!self.collides(req, k, q, &x, objects, &mut link_poses)?)
            };
            if !free(&goal)? {
                return Err(PlanFailure::Collision);
            }
            let (lo, hi) = arm.chain.limits();
            let bounds = search_box(&start, &goal, &lo, &hi);
            let path = rrt_connect(&start, &goal, &bounds, &mut rng, &mut free)?;
            let path = shortcut(path, &mut rng, &mut free)?;
            // frames: the TCP at the source's speed, joints within the step limit
            let (mut len, mut ang, mut joint) = (0.0, 0.0, 0.0);
            let mut prev = fk(&path[0])?;
            for w in path.windows(2) {
                let x = fk(&w[1])?;
                let (dt, dr) = crate::geom::pose_error(&prev, &x);
                len += dt;
                ang += dr;
                joint += max_norm(&w[0], &w[1]);
                prev = x;
            }
            let n = ((len / speed[k]).ceil() as usize)
                .max((ang / turn[k]).ceil() as usize)
                .max((joint / (0.7 * req.max_joint_step)).ceil() as usize)
                .max(1);
            frames = frames.max(n);
            paths.push(path);
        }
        let first = if req.include_begin { 0 } else { 1 };
        let mut all_poses = Vec::with_capacity(frames);
        let mut all_q = Vec::with_capacity(frames);
        for j in first..frames {
            let s = j as f64 / frames as f64;
            let mut poses = Vec::with_capacity(narms);
            let mut qs = Vec::with_capacity(narms);
            for (k, path) in paths.iter().enumerate() {
                let q = along(path, s);
                let x = req.rig.arms[k]
                    .chain
                    .fk(&q)
                    .map_err(|_| PlanFailure::Unreachable)?;
                poses.push(req.world_from_base[k] * x);
                qs.push(q);
            }
            all_poses.push(poses);
            all_q.push(qs);
        }
        Ok((all_poses, all_q))
    }
}

/// A Cartesian path: positions along waypoints (arc length), orientation
/// slerped over the horizontal transfer (or the whole path when straight).
struct CartesianPath {
    points: Vec<Vector3<f64>>,
    cumulative: Vec<f64>,
    length: f64,
    angle: f64,
    begin: Isometry3<f64>,
    goal: Isometry3<f64>,
    /// Arc-length interval over which the rotation happens.
    turn: (f64, f64),
}

impl CartesianPath {
    fn new(begin: &Isometry3<f64>, goal: &Isometry3<f64>, lift: Option<f64>) -> Self {
        let a = begin.translation.vector;
        let b = goal.translation.vector;
        let points = match lift {
            Some(z) => vec![
                a,
                Vector3::new(a.x, a.y, z.max(a.z)),
                Vector3::new(b.x, b.y, z.max(b.z)),
                b,
            ],
            None => vec![a, b],
        };
        let mut cumulative = vec![0.0];
        for p in points.windows(2) {
            let l = cumulative.last().copied().unwrap_or(0.0) + (p[1] - p[0]).norm();
            cumulative.push(l);
        }
        let length = cumulative.last().copied().unwrap_or(0.0);
        let turn = if points.len() == 4 {
            (cumulative[1], cumulative[2])
        } else {
            (0.0, length)
        };
        Self {
            points,
            cumulative,
            length,
            angle: begin.rotation.angle_to(&goal.rotation),
            begin: *begin,
            goal: *goal,
            turn,
        }
    }

    fn at(&self, s: f64) -> Isometry3<f64> {
        let d = s * self.length;
        let mut p = self.points[self.points.len() - 1];
        for i in 0..self.points.len() - 1 {
            let (l0, l1) = (self.cumulative[i], self.cumulative[i + 1]);
            if d <= l1 || i + 2 == self.points.len() {
                let f = if l1 > l0 {
                    ((d - l0) / (l1 - l0)).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                p = self.points[i] + (self.points[i + 1] - self.points[i]) * f;
                break;
            }
        }
        let r = if self.turn.1 > self.turn.0 {
            ((d - self.turn.0) / (self.turn.1 - self.turn.0)).clamp(0.0, 1.0)
        } else {
            s
        };
        let rot = self
            .begin
            .rotation
            .try_slerp(&self.goal.rotation, r, 1e-9)
            .unwrap_or(if r < 0.5 {
                self.begin.rotation
            } else {
                self.goal.rotation
            });
        Isometry3::from_parts(Translation3::from(Point3::from(p).coords), rot)
    }
}

/// Collision checks along a joint-space edge: at most this many radians apart.
const EDGE_STEP: f64 = 0.04;
/// Largest RRT extension (radians, max-norm).
const RRT_STEP: f64 = 0.2;
/// RRT iterations before giving up.
const RRT_ITERATIONS: usize = 4000;

/// Largest per-joint difference (radians).
fn max_norm(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// `a + (b - a) f`.
fn lerp(a: &[f64], b: &[f64], f: f64) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x + (y - x) * f).collect()
}

/// Whether the straight joint-space edge `a → b` is free (its interior and
/// `b`, every [`EDGE_STEP`] rad).
fn edge_free(
    a: &[f64],
    b: &[f64],
    free: &mut impl FnMut(&[f64]) -> Result<bool, PlanFailure>,
) -> Result<bool, PlanFailure> {
    let n = (max_norm(a, b) / EDGE_STEP).ceil().max(1.0) as usize;
    for i in 1..=n {
        if !free(&lerp(a, b, i as f64 / n as f64))? {
            return Ok(false);
        }
    }
    Ok(true)
}

/// A tree of joint configurations (node, parent).
struct Tree(Vec<(Vec<f64>, usize)>);

impl Tree {
    fn nearest(&self, q: &[f64]) -> usize {
        let mut best = (f64::INFINITY, 0);
        for (i, (n, _)) in self.0.iter().enumerate() {
            let d: f64 = n.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum();
            if d < best.0 {
                best = (d, i);
            }
        }
        best.1
    }

    /// Steps from the nearest node toward `q` by at most [`RRT_STEP`];
    /// the new node's index, or `None` when the step collides.
    fn extend(
        &mut self,
        q: &[f64],
        free: &mut impl FnMut(&[f64]) -> Result<bool, PlanFailure>,
    ) -> Result<Option<usize>, PlanFailure> {
        let i = self.nearest(q);
        let from = self.0[i].0.clone();
        let d = max_norm(&from, q);
        let to = if d > RRT_STEP {
            lerp(&from, q, RRT_STEP / d)
        } else {
            q.to_vec()
        };
        if !edge_free(&from, &to, free)? {
            return Ok(None);
        }
        self.0.push((to, i));
        Ok(Some(self.0.len() - 1))
    }

    /// Root-to-node path.
    fn path_to(&self, mut i: usize) -> Vec<Vec<f64>> {
        let mut out = vec![self.0[i].0.clone()];
        while i != 0 {
            i = self.0[i].1;
            out.push(self.0[i].0.clone());
        }
        out.reverse();
        out
    }
}

/// RRT-Connect from `start` to `goal` with samples inside `bounds`; the
/// joint path, both ends included.
fn rrt_connect(
    start: &[f64],
    goal: &[f64],
    bounds: &[(f64, f64)],
    rng: &mut ChaCha8Rng,
    free: &mut impl FnMut(&[f64]) -> Result<bool, PlanFailure>,
) -> Result<Vec<Vec<f64>>, PlanFailure> {
    if edge_free(start, goal, free)? {
        return Ok(vec![start.to_vec(), goal.to_vec()]);
    }
    let mut a = Tree(vec![(start.to_vec(), 0)]);
    let mut b = Tree(vec![(goal.to_vec(), 0)]);
    let mut a_is_start = true;
    for _ in 0..RRT_ITERATIONS {
        let sample: Vec<f64> = bounds
            .iter()
            .map(|(lo, hi)| {
                if hi > lo {
                    rng.random_range(*lo..*hi)
                } else {
                    *lo
                }
            })
            .collect();
        if let Some(new) = a.extend(&sample, free)? {
            let target = a.0[new].0.clone();
            // connect: b grows toward the new node until it reaches or hits
            loop {
                match b.extend(&target, free)? {
                    Some(j) if max_norm(&b.0[j].0, &target) < 1e-12 => {
                        let (pa, mut pb) = (a.path_to(new), b.path_to(j));
                        pb.reverse();
                        let mut path = pa;
                        path.extend(pb.into_iter().skip(1));
                        if !a_is_start {
                            path.reverse();
                        }
                        return Ok(path);
                    }
                    Some(_) => continue,
                    None => break,
                }
            }
        }
        std::mem::swap(&mut a, &mut b);
        a_is_start = !a_is_start;
    }
    Err(PlanFailure::Collision)
}

/// Margin of the joint-space search beyond the box its two ends span
/// (radians, per joint): a detour often moves a joint that is equal at
/// both ends (lifting over an obstacle, for a move of the base joint).
const SEARCH_MARGIN_RAD: f64 = 1.0;

/// The joint-space search box: per joint, the range `start` and `goal`
/// span, widened by [`SEARCH_MARGIN_RAD`] on both sides and clipped to the
/// joint limits `lo`, `hi` (radians).
fn search_box(start: &[f64], goal: &[f64], lo: &[f64], hi: &[f64]) -> Vec<(f64, f64)> {
    (0..start.len())
        .map(|i| {
            (
                (start[i].min(goal[i]) - SEARCH_MARGIN_RAD).max(lo[i]),
                (start[i].max(goal[i]) + SEARCH_MARGIN_RAD).min(hi[i]),
            )
        })
        .collect()
}

/// Random shortcuts: a straight free edge between two path nodes replaces
/// the nodes between them.
fn shortcut(
    mut path: Vec<Vec<f64>>,
    rng: &mut ChaCha8Rng,
    free: &mut impl FnMut(&[f64]) -> Result<bool, PlanFailure>,
) -> Result<Vec<Vec<f64>>, PlanFailure> {
    for _ in 0..60 {
        if path.len() < 3 {
            break;
        }
        let i = rng.random_range(0..path.len() - 2);
        let j = rng.random_range(i + 2..path.len());
        if edge_free(&path[i], &path[j], free)? {
            path.drain(i + 1..j);
        }
    }
    Ok(path)
}

/// The configuration at fraction `s` of the joint path's length.
fn along(path: &[Vec<f64>], s: f64) -> Vec<f64> {
    let lens: Vec<f64> = path.windows(2).map(|w| max_norm(&w[0], &w[1])).collect();
    let total: f64 = lens.iter().sum();
    let mut d = s.clamp(0.0, 1.0) * total;
    for (i, l) in lens.iter().enumerate() {
        if d <= *l || i + 1 == lens.len() {
            let f = if *l > 0.0 {
                (d / l).clamp(0.0, 1.0)
            } else {
                1.0
            };
            return lerp(&path[i], &path[i + 1], f);
        }
        d -= l;
    }
    path[0].clone()
}

#[cfg(test)]
mod tests {
    //! The path primitives against their definitions: arc length walked
    //! here independently, every checked configuration recorded, and joint
    //! spaces with walls whose gaps the planner must find.
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn pose(t: [f64; 3], axis_angle: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_scaled_axis(Vector3::from(axis_angle)),
        )
    }

    /// The point at arc length `d` of the polyline `pts`, walked segment by segment.
    fn on_polyline(pts: &[Vector3<f64>], mut d: f64) -> Vector3<f64> {
        for w in pts.windows(2) {
            let l = (w[1] - w[0]).norm();
            if d <= l {
                return if l > 0.0 {
                    w[0] + (w[1] - w[0]) * (d / l)
                } else {
                    w[0]
                };
            }
            d -= l;
        }
        pts[pts.len() - 1]
    }

    fn assert_pose(
        got: &Isometry3<f64>,
        want_t: &Vector3<f64>,
        want_r: &UnitQuaternion<f64>,
        at: f64,
    ) {
        let dt = (got.translation.vector - want_t).norm();
        let dr = got.rotation.angle_to(want_r);
        assert!(dt < 1e-12 && dr < 1e-9, "s = {at}: {dt} m, {dr} rad off");
    }

    #[test]
    fn a_lifted_path_rises_turns_only_while_crossing_and_descends_at_even_arc_length() {
        let begin = pose([0.1, -0.2, 0.3], [0.0, 0.0, 0.2]);
        let goal = pose([0.4, 0.2, 0.25], [0.3, 0.0, 1.0]);
        let path = CartesianPath::new(&begin, &goal, Some(0.5));
        // up 0.2 m, across 0.5 m (a 0.3-0.4-0.5 triangle), down 0.25 m
        let corners = [
            Vector3::new(0.1, -0.2, 0.3),
            Vector3::new(0.1, -0.2, 0.5),
            Vector3::new(0.4, 0.2, 0.5),
            Vector3::new(0.4, 0.2, 0.25),
        ];
        assert!((path.length - 0.95).abs() < 1e-12, "{}", path.length);
        let turn = (begin.rotation.inverse() * goal.rotation).angle();
        assert!((path.angle - turn).abs() < 1e-12);
        for i in 0..=190 {
            let s = i as f64 / 190.0;
            let d = s * 0.95;
            let r = ((d - 0.2) / 0.5).clamp(0.0, 1.0);
            let rot = begin.rotation.slerp(&goal.rotation, r);
            assert_pose(&path.at(s), &on_polyline(&corners, d), &rot, s);
        }
    }

    #[test]
    fn a_lift_takes_each_end_no_lower_than_it_is() {
        let begin = pose([0.0, 0.0, 0.3], [0.0, 0.0, 0.0]);
        let goal = pose([0.3, 0.0, 0.2], [0.0, 0.0, 0.5]);
        // above the goal, below the start: no rise, then a 5 cm drop at the end
        let path = CartesianPath::new(&begin, &goal, Some(0.25));
        let corners = [
            Vector3::new(0.0, 0.0, 0.3),
            Vector3::new(0.3, 0.0, 0.25),
            Vector3::new(0.3, 0.0, 0.2),
        ];
        let across: f64 = (corners[1] - corners[0]).norm();
        assert!((path.length - across - 0.05).abs() < 1e-12);
        for i in 0..=50 {
            let s = i as f64 / 50.0;
            let d = s * path.length;
            let rot = begin.rotation.slerp(&goal.rotation, (d / across).min(1.0));
            assert_pose(&path.at(s), &on_polyline(&corners, d), &rot, s);
        }
        // below both ends the lift is the straight line
        let low = CartesianPath::new(&begin, &goal, Some(0.1));
        let straight = CartesianPath::new(&begin, &goal, None);
        assert!((low.length - straight.length).abs() < 1e-12);
        for i in 0..=20 {
            let s = i as f64 / 20.0;
            let (a, b) = (low.at(s), straight.at(s));
            assert_pose(&a, &b.translation.vector, &b.rotation, s);
        }
    }

    #[test]
    fn a_straight_path_moves_and_turns_in_proportion() {
        let begin = pose([0.2, 0.1, 0.4], [0.0, 0.4, 0.0]);
        let goal = pose([-0.1, 0.5, 0.2], [0.0, -0.3, 2.0]);
        let path = CartesianPath::new(&begin, &goal, None);
        let (a, b) = (begin.translation.vector, goal.translation.vector);
        assert!((path.length - (b - a).norm()).abs() < 1e-12);
        for i in 0..=40 {
            let s = i as f64 / 40.0;
            let rot = begin.rotation.slerp(&goal.rotation, s);
            assert_pose(&path.at(s), &(a + (b - a) * s), &rot, s);
        }
    }

    #[test]
    fn a_turn_in_place_turns_over_the_whole_path() {
        let begin = pose([0.2, 0.1, 0.4], [0.0, 0.0, 0.0]);
        let goal = pose([0.2, 0.1, 0.4], [0.0, 0.0, 1.2]);
        for lift in [None, Some(0.5)] {
            let path = CartesianPath::new(&begin, &goal, lift);
            // lifted: 0.1 m up and back down, with no horizontal transfer to turn over
            let corners = [
                Vector3::new(0.2, 0.1, 0.4),
                Vector3::new(0.2, 0.1, 0.5),
                Vector3::new(0.2, 0.1, 0.4),
            ];
            let want_len = if lift.is_some() { 0.2 } else { 0.0 };
            assert!((path.length - want_len).abs() < 1e-12, "{lift:?}");
            for i in 0..=30 {
                let s = i as f64 / 30.0;
                let rot = begin.rotation.slerp(&goal.rotation, s);
                assert_pose(&path.at(s), &on_polyline(&corners, s * want_len), &rot, s);
            }
        }
    }

    #[test]
    fn a_turn_too_small_to_slerp_keeps_an_end_orientation() {
        // nalgebra refuses to slerp rotations closer than its epsilon
        let begin = pose([0.0; 3], [0.0, 0.0, 0.0]);
        let goal = pose([0.1, 0.0, 0.0], [0.0, 0.0, 1e-12]);
        let path = CartesianPath::new(&begin, &goal, None);
        for i in 0..=10 {
            let s = i as f64 / 10.0;
            let p = path.at(s);
            assert!(p.rotation.angle_to(&begin.rotation) < 1e-11, "s = {s}");
            assert!((p.translation.x - 0.1 * s).abs() < 1e-12, "s = {s}");
        }
    }

    #[test]
    fn the_largest_joint_difference_and_the_blend() {
        assert_eq!(max_norm(&[0.0, 1.0, -2.0], &[0.5, 0.0, 1.0]), 3.0);
        assert_eq!(max_norm(&[1.0, 2.0], &[1.0, 2.0]), 0.0);
        assert_eq!(lerp(&[1.0, -2.0], &[3.0, 2.0], 0.25), vec![1.5, -1.0]);
    }

    #[test]
    fn an_edge_is_checked_at_its_end_and_never_further_apart_than_the_edge_step() {
        let (a, b) = (vec![0.0, 0.0, 0.3], vec![0.1, -0.05, 0.3]);
        let mut seen = Vec::new();
        let ok = edge_free(&a, &b, &mut |q| {
            seen.push(q.to_vec());
            Ok(true)
        })
        .unwrap();
        assert!(ok);
        // 0.1 rad in the widest joint: three checks, the last at b
        assert_eq!(seen.len(), 3);
        assert_eq!(seen.last(), Some(&b));
        let mut prev = a.clone();
        for q in &seen {
            let step = max_norm(&prev, q);
            assert!(step > 0.0 && step <= EDGE_STEP + 1e-15, "{step}");
            prev = q.clone();
        }
        // the first blocked configuration ends the edge
        let mut calls = 0;
        let ok = edge_free(&a, &b, &mut |_| {
            calls += 1;
            Ok(calls < 2)
        })
        .unwrap();
        assert!(!ok);
        assert_eq!(calls, 2);
        // a zero-length edge checks its end once
        let mut calls = 0;
        edge_free(&a, &a, &mut |q| {
            calls += 1;
            assert_eq!(q, &a[..]);
            Ok(true)
        })
        .unwrap();
        assert_eq!(calls, 1);
        // a failure of the check is passed on
        let err = edge_free(&a, &b, &mut |_| Err(PlanFailure::Unreachable));
        assert_eq!(err, Err(PlanFailure::Unreachable));
    }

    #[test]
    fn a_tree_extends_from_its_nearest_node_by_at_most_one_step() {
        let mut t = Tree(vec![(vec![0.0, 0.0], 0)]);
        let free = &mut |_: &[f64]| Ok(true);
        // far away: one RRT_STEP (max-norm) toward the sample
        let i = t.extend(&[1.0, 0.5], free).unwrap().unwrap();
        assert_eq!(i, 1);
        let n = &t.0[1].0;
        assert!((n[0] - RRT_STEP).abs() < 1e-15 && (n[1] - RRT_STEP / 2.0).abs() < 1e-15);
        assert_eq!(t.0[1].1, 0);
        // near: the sample itself
        let j = t.extend(&[0.3, 0.15], free).unwrap().unwrap();
        assert_eq!(t.0[j].0, vec![0.3, 0.15]);
        assert_eq!(t.0[j].1, 1, "grown from the nearest node");
        // nearest is Euclidean: (0.35, 0) is nearer the origin than (0.3, 0.3)
        let u = Tree(vec![
            (vec![0.3, 0.3], 0),
            (vec![0.35, 0.0], 0),
            (vec![0.0, 0.5], 0),
        ]);
        assert_eq!(u.nearest(&[0.0, 0.0]), 1);
        assert_eq!(u.nearest(&[0.0, 0.6]), 2);
        assert_eq!(u.nearest(&[0.3, 0.31]), 0);
        // a blocked step adds nothing
        let before = t.0.len();
        assert_eq!(t.extend(&[-1.0, 0.0], &mut |_| Ok(false)).unwrap(), None);
        assert_eq!(t.0.len(), before);
        assert_eq!(
            t.path_to(j),
            vec![vec![0.0, 0.0], t.0[1].0.clone(), vec![0.3, 0.15]]
        );
        assert_eq!(t.path_to(0), vec![vec![0.0, 0.0]]);
    }

    /// A wall across the first joint, `|q0| <= 0.1`, open only where `q1 > 0.8`.
    fn wall(q: &[f64]) -> Result<bool, PlanFailure> {
        Ok(!(q[0].abs() <= 0.1 && q[1] <= 0.8))
    }

    /// Every edge of `path`, sampled every milliradian, outside the wall
    /// shrunk by half an [`EDGE_STEP`]: a point between two checked free
    /// configurations lies within half a step (max-norm) of one of them.
    fn checked_free(path: &[Vec<f64>]) -> bool {
        let m = EDGE_STEP / 2.0 + 1e-9;
        path.windows(2).all(|w| {
            let n = (max_norm(&w[0], &w[1]) / 0.001).ceil().max(1.0) as usize;
            (0..=n).all(|i| {
                let q = lerp(&w[0], &w[1], i as f64 / n as f64);
                !(q[0].abs() <= 0.1 - m && q[1] <= 0.8 - m)
            })
        })
    }

    #[test]
    fn rrt_connect_finds_the_gap_in_a_wall_from_either_tree() {
        let (start, goal) = (vec![-0.5, 0.0, 0.2], vec![0.5, 0.0, 0.2]);
        // the third joint is pinned: hi == lo
        let bounds = [(-1.0, 1.0), (-1.0, 1.0), (0.2, 0.2)];
        for seed in 0..12 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let path = rrt_connect(&start, &goal, &bounds, &mut rng, &mut wall).unwrap();
            assert_eq!(path.first(), Some(&start), "seed {seed}");
            assert_eq!(path.last(), Some(&goal), "seed {seed}");
            assert!(checked_free(&path), "seed {seed}: {path:?}");
            for w in path.windows(2) {
                let step = max_norm(&w[0], &w[1]);
                assert!(
                    step > 1e-9 && step <= RRT_STEP + 1e-12,
                    "seed {seed}: step {step}"
                );
            }
            for q in &path {
                assert!(
                    q.iter()
                        .zip(&bounds)
                        .all(|(x, (lo, hi))| lo <= x && x <= hi),
                    "{q:?}"
                );
            }
            // the only way through is above 0.8
            assert!(path.iter().any(|q| q[1] > 0.8), "seed {seed}");
        }
    }

    #[test]
    fn rrt_connect_takes_a_free_straight_edge_and_gives_up_on_an_enclosed_goal() {
        let (start, goal) = (vec![-0.5, 0.0], vec![0.5, 0.0]);
        let bounds = [(-1.0, 1.0), (-1.0, 1.0)];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let path = rrt_connect(&start, &goal, &bounds, &mut rng, &mut |_| Ok(true)).unwrap();
        assert_eq!(path, vec![start.clone(), goal.clone()]);
        // a closed ring around the goal
        let mut ring = |q: &[f64]| Ok(!(0.2..=0.3).contains(&max_norm(q, &[0.5, 0.0])));
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let r = rrt_connect(&start, &goal, &bounds, &mut rng, &mut ring);
        assert_eq!(r, Err(PlanFailure::Collision));
    }

    #[test]
    fn shortcuts_keep_the_ends_and_a_free_path_and_drop_what_free_space_allows() {
        // a zigzag of 40 nodes in free space: each shortcut drops at least one node
        let zigzag: Vec<Vec<f64>> = (0..40)
            .map(|i| vec![i as f64 * 0.05, if i % 2 == 0 { 0.0 } else { 0.1 }])
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let short = shortcut(zigzag.clone(), &mut rng, &mut |_| Ok(true)).unwrap();
        assert_eq!(short, vec![zigzag[0].clone(), zigzag[39].clone()]);
        // around the wall: a subsequence of the nodes, both ends, every edge free
        let around = vec![
            vec![-0.5, 0.0],
            vec![-0.5, 0.5],
            vec![-0.4, 0.9],
            vec![-0.2, 0.9],
            vec![0.0, 0.95],
            vec![0.2, 0.9],
            vec![0.4, 0.9],
            vec![0.5, 0.5],
            vec![0.5, 0.0],
        ];
        assert!(checked_free(&around));
        for seed in 0..8 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let short = shortcut(around.clone(), &mut rng, &mut wall).unwrap();
            assert_eq!(short.first(), around.first());
            assert_eq!(short.last(), around.last());
            assert!(checked_free(&short), "seed {seed}: {short:?}");
            let mut at = 0;
            for q in &short {
                at += around[at..]
                    .iter()
                    .position(|p| p == q)
                    .expect("a node of the path");
            }
            assert!(short.len() < around.len(), "seed {seed}: nothing shortened");
        }
        // two nodes stay two
        let two = vec![vec![0.0], vec![1.0]];
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert_eq!(
            shortcut(two.clone(), &mut rng, &mut |_| Ok(false)).unwrap(),
            two
        );
    }

    #[test]
    fn a_shortcut_is_tried_between_any_two_nodes_of_the_path() {
        // pillars (disks of 0.4) block every chord but the one from node 4 to node 6
        let pillars = [[1.0, 0.0], [2.0, 1.0], [3.0, 0.0], [4.0, 1.0]];
        let mut free = |q: &[f64]| {
            Ok(pillars
                .iter()
                .all(|p| (q[0] - p[0]).hypot(q[1] - p[1]) > 0.4))
        };
        let weave: Vec<Vec<f64>> = [
            [0.0, 0.0],
            [1.0, 1.0],
            [2.0, 0.0],
            [3.0, 1.0],
            [4.0, 0.0],
            [5.0, 0.3],
            [6.0, 0.0],
        ]
        .iter()
        .map(|p| p.to_vec())
        .collect();
        for (i, a) in weave.iter().enumerate() {
            for (j, b) in weave.iter().enumerate().skip(i + 1) {
                let open = edge_free(a, b, &mut free).unwrap();
                assert_eq!(open, j == i + 1 || (i, j) == (4, 6), "chord {i}-{j}");
            }
        }
        for seed in 0..4 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let short = shortcut(weave.clone(), &mut rng, &mut free).unwrap();
            let mut want = weave.clone();
            want.remove(5);
            assert_eq!(short, want, "seed {seed}");
        }
    }

    #[test]
    fn the_search_box_is_the_ends_span_a_radian_wider_each_side_within_the_limits() {
        let (lo, hi) = ([-6.0, -1.0, -3.0], [6.0, 1.0, 3.0]);
        // joint 0: apart, free; 1: equal, clipped above; 2: reversed, clipped below
        let b = search_box(&[0.5, 0.2, -2.5], &[-0.25, 0.2, 1.0], &lo, &hi);
        assert_eq!(b, vec![(-1.25, 1.5), (-0.8, 1.0), (-3.0, 2.0)]);
        // equal ends far from the limits: a 2 rad box around them
        assert_eq!(
            search_box(&[0.3], &[0.3], &[-9.0], &[9.0]),
            vec![(-0.7, 1.3)]
        );
    }

    #[test]
    fn along_a_joint_path_is_proportional_to_its_max_norm_length() {
        // lengths 1, 0 (a repeated node) and 2: total 3
        let path = vec![
            vec![0.0, 0.0],
            vec![1.0, 0.5],
            vec![1.0, 0.5],
            vec![1.0, 2.5],
        ];
        let cases: [(f64, [f64; 2]); 7] = [
            (0.0, [0.0, 0.0]),
            (1.0 / 6.0, [0.5, 0.25]),
            (1.0 / 3.0, [1.0, 0.5]),
            (0.5, [1.0, 1.0]),
            (1.0, [1.0, 2.5]),
            (-0.5, [0.0, 0.0]),
            (1.5, [1.0, 2.5]),
        ];
        for (s, want) in cases {
            let q = along(&path, s);
            assert!(max_norm(&q, &want) < 1e-12, "s = {s}: {q:?}, want {want:?}");
        }
        // a path of one repeated node stays there
        let still = vec![vec![0.3], vec![0.3]];
        assert_eq!(along(&still, 0.7), vec![0.3]);
        // the end, where the lengths do not subtract exactly (0.6 - 0.1 - 0.2 leaves
        // 0.30000000000000004 for a last segment of 0.3): the last node, not the first
        let uneven = vec![vec![0.0], vec![0.1], vec![0.3], vec![0.6]];
        assert_eq!(along(&uneven, 1.0), vec![0.6]);
    }
}
