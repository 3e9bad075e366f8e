//! A running task episode: the world, the robot following end-effector
//! commands through IK, and the kinematic grasp model.
//!
//! Grasp model (kinematic, deterministic): closing the gripper while the TCP
//! lies inside an object's grasp zone (within its footprint radius and
//! height) attaches that object with its current `ee_from_obj`, and the
//! fingers stop at the object's grasp width; while attached the object
//! follows the TCP; opening releases it, and it settles on the highest
//! support below its frame origin (tabletop or another object's top),
//! keeping its yaw and standing upright. Closing on air attaches nothing.

use nalgebra::{Isometry3, Translation3, UnitQuaternion};

use super::task::TaskSpec;
use super::world::{SimRobot, TableSpec, World, tabletop_environment};
use crate::robot::{IkError, IkSolver, RobotError};

/// Errors while running an episode.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// The commanded pose is unreachable or flips branch.
    #[error("frame {frame}: {error}")]
    Ik {
        /// Frame index.
        frame: usize,
        /// Why.
        error: IkError,
    },
    /// A robot model error.
    #[error(transparent)]
    Robot(#[from] RobotError),
}

/// An episode of one task on one arm.
pub struct Episode {
    /// The task.
    pub task: TaskSpec,
    /// The scene (environment bodies, then the task objects in id order).
    world: World,
    /// Index in `world.bodies` of object id 1.
    pub first_object: usize,
    /// Per arm, the attached object (index into the task objects) and `ee_from_obj`.
    pub attached: Vec<Option<(usize, Isometry3<f64>)>>,
    solvers: Vec<Box<dyn IkSolver + Send + Sync>>,
    /// Largest joint step per frame (rad).
    pub max_joint_step: f64,
}

impl Episode {
    /// The task at `layout` (one table pose per object) with its rig docked at the table.
    pub fn new(
        task: TaskSpec,
        rig: crate::robot::Rig,
        layout: &[super::task::TablePose],
    ) -> Result<Self, EpisodeError> {
        let table = TableSpec::default();
        let robot = SimRobot::docked(rig, &table)?;
        Self::with_robot(task, robot, layout)
    }

    /// The task at `layout` with the rig's mobile base at `world_from_mobile_base`
    /// (an augmented docking pose) instead of the default dock.
    pub fn with_base(
        task: TaskSpec,
        rig: crate::robot::Rig,
        layout: &[super::task::TablePose],
        world_from_mobile_base: Isometry3<f64>,
    ) -> Result<Self, EpisodeError> {
        let robot = SimRobot::new(rig, world_from_mobile_base)?;
        Self::with_robot(task, robot, layout)
    }

    fn with_robot(
        task: TaskSpec,
        robot: SimRobot,
        layout: &[super::task::TablePose],
    ) -> Result<Self, EpisodeError> {
        let table = TableSpec::default();
        let solvers = robot
            .rig
            .arms
            .iter()
            .map(|a| a.ik_solver())
            .collect::<Result<Vec<_>, _>>()?;
        let arms = robot.rig.arms.len();
        let mut bodies = tabletop_environment(&table);
        let first_object = bodies.len();
        bodies.extend(task.bodies(layout));
        // at 5 Hz a UR joint at 180 deg/s moves 0.63 rad per frame; stay well inside
        Ok(Self {
            task,
            world: World { bodies, robot },
            first_object,
            attached: vec![None; arms],
            solvers,
            max_joint_step: 0.5,
        })
    }

    /// The scene.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The robot.
    pub fn robot(&self) -> &SimRobot {
        &self.world.robot
    }

    fn robot_mut(&mut self) -> &mut SimRobot {
        &mut self.world.robot
    }

    /// `world_from_obj` of every task object, id order.
    pub fn object_poses(&self) -> Vec<Isometry3<f64>> {
        self.world.bodies[self.first_object..]
            .iter()
            .map(|b| b.world_from_body)
            .collect()
    }

    /// `world_from_ee` of arm 0 now.
    pub fn world_from_ee(&self) -> Result<Isometry3<f64>, RobotError> {
        self.robot().world_from_ee(0)
    }

    /// Executes one command on arm 0 (the other arms hold); see [`Self::step_all`].
    pub fn step(
        &mut self,
        frame: usize,
        world_from_ee: &Isometry3<f64>,
        width: f64,
    ) -> Result<(), EpisodeError> {
        let mut cmds: Vec<(Isometry3<f64>, f64)> = Vec::with_capacity(self.arm_count());
        for arm in 0..self.arm_count() {
            cmds.push((self.robot().world_from_ee(arm)?, self.robot().width[arm]));
        }
        cmds[0] = (*world_from_ee, width);
        self.step_all(frame, &cmds)
    }

    /// Takes every task object off the table (what a person does before the
    /// empty-scene capture): the world keeps the environment and the robot;
    /// nothing stays attached.
    pub fn clear_objects(&mut self) {
        self.world.bodies.truncate(self.first_object);
        for a in &mut self.attached {
            *a = None;
        }
    }

    /// Number of arms.
    pub fn arm_count(&self) -> usize {
        self.robot().rig.arms.len()
    }

    /// Executes one command per arm: each TCP to its `world_from_ee` (IK
    /// seeded with the current joints; a jump larger than `max_joint_step`
    /// is an error) and each gripper to its width (limited by a grasped
    /// object). An object held by several grippers follows the first of
    /// them; it is released when the last one opens.
    pub fn step_all(
        &mut self,
        frame: usize,
        cmds: &[(Isometry3<f64>, f64)],
    ) -> Result<(), EpisodeError> {
        let n = self.arm_count();
        if cmds.len() != n {
            return Err(EpisodeError::Robot(RobotError::JointCount {
                what: "commands per arm",
                expected: n,
                got: cmds.len(),
            }));
        }
        let mut qs = Vec::with_capacity(n);
        for (arm, (world_from_ee, _)) in cmds.iter().enumerate() {
            let base_from_ee = self.robot().world_from_arm_base(arm).inverse() * world_from_ee;
            let seed = &self.robot().q[arm];
            let q = self.solvers[arm]
                .solve(&base_from_ee, seed)
                .map_err(|error| EpisodeError::Ik { frame, error })?;
            self.check_joint_step(frame, arm, &q, Some(base_from_ee))?;
            qs.push(q);
        }
        let widths: Vec<f64> = cmds.iter().map(|c| c.1).collect();
        self.apply_joints(qs, &widths)
    }

    /// A joint jump of arm `arm` to `q` larger than `max_joint_step` is an
    /// error ([`IkError::BranchFlip`], naming the joint).
    fn check_joint_step(
        &self,
        frame: usize,
        arm: usize,
        q: &[f64],
        target: Option<Isometry3<f64>>,
    ) -> Result<(), EpisodeError> {
        let seed = &self.robot().q[arm];
        for (i, (a, b)) in q.iter().zip(seed).enumerate() {
            if (a - b).abs() > self.max_joint_step {
                let joint = self.robot().rig.arms[arm].chain.joints[i].name.clone();
                let target = match target {
                    Some(t) => t,
                    None => self.robot().rig.arms[arm].chain.fk(q)?,
                };
                return Err(EpisodeError::Ik {
                    frame,
                    error: IkError::BranchFlip {
                        frame,
                        joint,
                        jump: (a - b).abs(),
                        max: self.max_joint_step,
                        target,
                    },
                });
            }
        }
        Ok(())
    }

    /// Executes one joint command per arm (chain order, radians; a jump
    /// larger than `max_joint_step` is an error, and so is a wrong joint
    /// count) and each gripper to its width, with the grasp model of
    /// [`Self::step_all`]: what a joint-position driver does.
    pub fn step_joints(
        &mut self,
        frame: usize,
        q: &[Vec<f64>],
        widths: &[f64],
    ) -> Result<(), EpisodeError> {
        let n = self.arm_count();
        if q.len() != n || widths.len() != n {
            return Err(EpisodeError::Robot(RobotError::JointCount {
                what: "commands per arm",
                expected: n,
                got: q.len().min(widths.len()),
            }));
        }
        for (arm, qa) in q.iter().enumerate() {
            let dof = self.robot().rig.arms[arm].chain.dof();
            if qa.len() != dof {
                return Err(EpisodeError::Robot(RobotError::JointCount {
                    what: "joints",
                    expected: dof,
                    got: qa.len(),
                }));
            }
            self.check_joint_step(frame, arm, qa, None)?;
        }
        self.apply_joints(q.to_vec(), widths)
    }

    /// Sets the joints, then releases, grasps and moves held objects.
    fn apply_joints(&mut self, qs: Vec<Vec<f64>>, widths: &[f64]) -> Result<(), EpisodeError> {
        let n = self.arm_count();
        let mut was_width = Vec::with_capacity(n);
        for (arm, q) in qs.into_iter().enumerate() {
            was_width.push(self.robot().width[arm]);
            self.robot_mut().q[arm] = q;
        }
        let mut ees = Vec::with_capacity(n);
        for arm in 0..n {
            ees.push(self.robot().world_from_ee(arm)?);
        }
        // releases first, then grasps
        for arm in 0..n {
            if widths[arm] > was_width[arm] + 1e-6
                && let Some((k, _)) = self.attached[arm].take()
                && !self.attached.iter().flatten().any(|(j, _)| *j == k)
            {
                self.settle(k);
            }
        }
        for arm in 0..n {
            if widths[arm] < was_width[arm] - 1e-6 && self.attached[arm].is_none() {
                self.attached[arm] = self.object_between_fingers(&ees[arm]).map(|k| {
                    let obj = self.world.bodies[self.first_object + k].world_from_body;
                    (k, ees[arm].inverse() * obj)
                });
            }
        }
        let mut moved: Vec<usize> = Vec::new();
        for arm in 0..n {
            let mut w = widths[arm];
            if let Some((k, ee_from_obj)) = self.attached[arm] {
                if let Some(g) = self.task.objects[k].grasp {
                    w = w.max(g.width);
                }
                if !moved.contains(&k) {
                    moved.push(k);
                    let follow = ees[arm] * ee_from_obj;
                    let body = &mut self.world.bodies[self.first_object + k].world_from_body;
                    *body = if self.task.objects[k].screwed {
                        // a screwed lid only turns about its own vertical axis, in place
                        let yaw = super::task::yaw_of(&follow);
                        Isometry3::from_parts(
                            body.translation,
                            UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
                        )
                    } else {
                        follow
                    };
                }
            }
            let max_w = self.robot().rig.arms[arm]
                .gripper
                .as_ref()
                .map_or(0.0, |g| g.max_width);
            self.robot_mut().width[arm] = w.clamp(0.0, max_w);
        }
        Ok(())
    }

    /// The graspable object whose grasp zone holds the TCP, if any.
    fn object_between_fingers(&self, world_from_ee: &Isometry3<f64>) -> Option<usize> {
        let tcp = world_from_ee.translation.vector;
        self.task.objects.iter().enumerate().find_map(|(k, o)| {
            o.grasp?;
            let obj = self.world.bodies[self.first_object + k].world_from_body;
            let local = obj.inverse() * nalgebra::Point3::from(tcp);
            let inside = local.coords.xy().norm() <= o.footprint_radius()
                && local.z >= 0.0
                && local.z <= o.height();
            inside.then_some(k)
        })
    }

    /// Drops task object `k` onto the highest support below its origin, upright, same yaw.
    fn settle(&mut self, k: usize) {
        if self.task.objects[k].screwed {
            return;
        }
        // released with its handle on a hook, it hangs there
        let poses = self.object_poses();
        let id = self.task.objects[k].id;
        if self
            .task
            .objects
            .iter()
            .any(|r| !r.hooks.is_empty() && self.task.hook_of(id, r.id, &poses).is_some())
        {
            return;
        }
        let pose = self.world.bodies[self.first_object + k].world_from_body;
        let p = pose.translation.vector;
        let mut support = 0.0f64; // the tabletop
        let (lo, hi) = self.task.objects[k].footprint_box();
        for (j, o) in self.task.objects.iter().enumerate() {
            if j == k {
                continue;
            }
            let other = self.world.bodies[self.first_object + j].world_from_body;
            let top = other.translation.z + o.height();
            // under the released object: its centre within the other's footprint,
            // or the other's centre within the released object's footprint
            let d = (p.xy() - other.translation.vector.xy()).norm();
            let c = pose.inverse() * nalgebra::Point3::from(other.translation.vector);
            let under = d <= o.footprint_radius()
                || (c.x >= lo[0] && c.x <= hi[0] && c.y >= lo[1] && c.y <= hi[1]);
            // an object that fits through a container's opening drops onto its floor
            let local = other.inverse() * nalgebra::Point3::from(p);
            let top = match o.container() {
                Some(inside)
                    if inside.fits([local.x, local.y], self.task.objects[k].footprint_radius()) =>
                {
                    other.translation.z + inside.floor
                }
                _ => top,
            };
            if under && top <= p.z + 0.02 && top > support {
                support = top;
            }
        }
        let yaw = super::task::yaw_of(&pose);
        self.world.bodies[self.first_object + k].world_from_body = Isometry3::from_parts(
            Translation3::new(p.x, p.y, support),
            UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
        );
    }

    /// Whether the task's success predicate holds now.
    pub fn succeeded(&self) -> bool {
        self.task.succeeded(&self.object_poses())
    }
}

impl std::fmt::Debug for Episode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Episode")
            .field("task", &self.task.name)
            .field("attached", &self.attached)
            .finish_non_exhaustive()
    }
}
