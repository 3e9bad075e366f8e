//! Motion planning between skill endpoints: Cartesian candidates (lift,
//! transfer at a safe height, descend; a straight line; a higher lift),
//! re-timed at the source segment's speed, each frame solved by IK with
//! continuity and checked for collisions (arm links, gripper and the
//! in-hand object against the environment and the resting objects). The
//! first candidate that passes wins; the gripper is held.

use nalgebra::{Isometry3, Point3, Translation3, Vector3};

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
    /// Which candidate was used (0 lift-transfer-descend, 1 straight, 2 high lift).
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
        let mut steps = 1usize;
        let mut v = Vec::with_capacity(narms);
        let mut w = Vec::with_capacity(narms);
        let mut z_safe = f64::MIN;
        for k in 0..narms {
            let p = &req.source_path[k];
            steps = steps.max(p.len().saturating_sub(1));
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
        Err(last)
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
                if self.check_collisions {
                    let arm = &req.rig.arms[k];
                    let full = arm
                        .model_q(&q, req.widths[k])
                        .map_err(|_| PlanFailure::Unreachable)?;
                    arm.model
                        .link_poses_into(&full, &mut link_poses)
                        .map_err(|_| PlanFailure::Unreachable)?;
                    for (li, hull) in &self.links[k].shapes {
                        let pose = pose3(&(req.world_from_base[k] * link_poses[*li]));
                        if self.env.hits(hull, &pose) || objects.hits(hull, &pose) {
                            return Err(PlanFailure::Collision);
                        }
                    }
                }
                qs.push(q);
            }
            if self.check_collisions {
                for (arm, k, ee_from_obj) in &req.in_hand {
                    if let Some(h) = &self.hulls[*k] {
                        let pose = pose3(&(poses[*arm] * ee_from_obj));
                        if self.env.hits(h, &pose) || objects.hits(h, &pose) {
                            return Err(PlanFailure::Collision);
                        }
                    }
                }
            }
            prev = qs.clone();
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
