//! Scripted experts: from any valid layout, the end-effector commands (at
//! the policy rate) and the annotation segments that solve the task.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::task::{GraspAxis, Placement, TaskSpec, yaw_of};
use crate::source::{Segment, SegmentKind};

/// One command: TCP pose in the world and gripper width (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Target `world_from_ee`.
    pub world_from_ee: Isometry3<f64>,
    /// Target gripper width.
    pub width: f64,
}

/// One annotated segment of a plan.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanSegment {
    /// Skill or motion.
    pub kind: SegmentKind,
    /// Target objects.
    pub target: Vec<u32>,
    /// Objects in the single arm's hand.
    pub hand: Vec<u32>,
    /// Objects in the left hand (bimanual).
    pub left_hand: Vec<u32>,
    /// Objects in the right hand (bimanual).
    pub right_hand: Vec<u32>,
    /// Number of commands.
    pub count: usize,
}

/// An expert plan: per frame one command per arm, and the segments.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Commands; `commands[t][arm]` is the action recorded at frame `t`.
    pub commands: Vec<Vec<Command>>,
    /// Segments in order.
    pub segments: Vec<PlanSegment>,
}

impl Plan {
    /// The annotation segments (frame = last frame of each, inclusive).
    pub fn annotation_segments(&self) -> Vec<Segment> {
        let mut end = 0usize;
        self.segments
            .iter()
            .map(|p| {
                end += p.count;
                Segment {
                    frame: end - 1,
                    kind: p.kind,
                    target: p.target.clone(),
                    hand: p.hand.clone(),
                    left_hand: p.left_hand.clone(),
                    right_hand: p.right_hand.clone(),
                }
            })
            .collect()
    }
}

/// Speed limits of the expert's straight-line moves.
const MAX_STEP_M: f64 = 0.03; // per frame at 5 Hz: 0.15 m/s
const MAX_TURN_RAD: f64 = 0.25; // per frame

struct Builder {
    /// Current command of every arm.
    cur: Vec<Command>,
    /// The arm single-arm segments move.
    arm: usize,
    plan: Plan,
}

impl Builder {
    /// A segment moving the active arm through `moves` (the others hold).
    fn segment(
        &mut self,
        kind: SegmentKind,
        target: Vec<u32>,
        hand: Vec<u32>,
        moves: &[(Isometry3<f64>, f64)],
    ) {
        let start = self.plan.commands.len();
        for (pose, width) in moves {
            let mut all: Vec<(Isometry3<f64>, f64)> = self
                .cur
                .iter()
                .map(|c| (c.world_from_ee, c.width))
                .collect();
            all[self.arm] = (*pose, *width);
            self.move_all(&all);
        }
        let count = self.plan.commands.len() - start;
        // on a two-arm rig the in-hand objects are the active arm's
        let (hand, left_hand, right_hand) = match (self.cur.len(), self.arm) {
            (1, _) => (hand, vec![], vec![]),
            (_, 0) => (vec![], hand, vec![]),
            _ => (vec![], vec![], hand),
        };
        self.plan.segments.push(PlanSegment {
            kind,
            target,
            hand,
            left_hand,
            right_hand,
            count,
        });
    }

    /// A bimanual segment: every element of `moves` moves all arms together.
    fn segment_all(
        &mut self,
        kind: SegmentKind,
        target: Vec<u32>,
        (left_hand, right_hand): (Vec<u32>, Vec<u32>),
        moves: &[Vec<(Isometry3<f64>, f64)>],
    ) {
        let start = self.plan.commands.len();
        for m in moves {
            self.move_all(m);
        }
        let count = self.plan.commands.len() - start;
        self.plan.segments.push(PlanSegment {
            kind,
            target,
            hand: vec![],
            left_hand,
            right_hand,
            count,
        });
    }

    /// Straight lines (slerped rotations) of all arms to their poses in the
    /// same number of frames, then the grippers to their widths over two frames.
    fn move_all(&mut self, targets: &[(Isometry3<f64>, f64)]) {
        let from: Vec<Isometry3<f64>> = self.cur.iter().map(|c| c.world_from_ee).collect();
        let mut n = 0usize;
        for (a, (pose, _)) in from.iter().zip(targets) {
            let dist = (pose.translation.vector - a.translation.vector).norm();
            let turn = a.rotation.angle_to(&pose.rotation);
            if dist > 1e-9 || turn > 1e-9 {
                n = n.max(
                    ((dist / MAX_STEP_M).max(turn / MAX_TURN_RAD))
                        .ceil()
                        .max(1.0) as usize,
                );
            }
        }
        for k in 1..=n {
            let s = k as f64 / n as f64;
            for ((c, a), (pose, _)) in self.cur.iter_mut().zip(&from).zip(targets) {
                let t = a.translation.vector.lerp(&pose.translation.vector, s);
                c.world_from_ee = Isometry3::from_parts(
                    Translation3::from(t),
                    a.rotation.slerp(&pose.rotation, s),
                );
            }
            self.plan.commands.push(self.cur.clone());
        }
        if self
            .cur
            .iter()
            .zip(targets)
            .any(|(c, (_, w))| (w - c.width).abs() > 1e-9)
        {
            let w0: Vec<f64> = self.cur.iter().map(|c| c.width).collect();
            for k in 1..=2 {
                for ((c, w), (_, wt)) in self.cur.iter_mut().zip(&w0).zip(targets) {
                    c.width = w + (wt - w) * (k as f64 / 2.0);
                }
                self.plan.commands.push(self.cur.clone());
            }
        }
    }
}

/// A TCP pose pointing straight down at `xyz` with the fingers closing along world `yaw`.
fn down(xyz: Vector3<f64>, yaw: f64) -> Isometry3<f64> {
    let r = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)
        * UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
    Isometry3::from_parts(Translation3::from(xyz), r)
}

/// Plans the task from the current state: `start` is the TCP now, `objects`
/// the object poses (id order). Each step of the task's program grasps its
/// object from above (fingers across the grasp axis, the turn nearest the
/// current wrist), lifts, carries at a safe height, places it on top of its
/// target and retreats. Later steps use the poses earlier steps leave.
pub fn plan(
    task: &TaskSpec,
    arm_names: &[String],
    start: &[Command],
    objects: &[Isometry3<f64>],
) -> Plan {
    let mut b = Builder {
        cur: start.to_vec(),
        arm: 0,
        plan: Plan {
            commands: Vec::new(),
            segments: Vec::new(),
        },
    };
    let mut poses = objects.to_vec();
    for step in &task.steps {
        b.arm = step
            .arm
            .as_ref()
            .and_then(|n| arm_names.iter().position(|a| a == n))
            .unwrap_or(0)
            .min(b.cur.len() - 1);
        let pi = step.pick as usize - 1;
        let obj = &task.objects[pi];
        let Some(grasp) = obj.grasp else { continue };
        let open = (grasp.width + 0.03).min(0.105);
        if let Placement::Lift { lift } = &step.place {
            // both arms: above the handles, down, close, lift together, hold
            let o_pose = poses[pi];
            let obj_yaw = yaw_of(&o_pose);
            let arms = b.cur.len().min(obj.handles.len());
            let mut above = Vec::new();
            let mut at = Vec::new();
            let mut lifted = Vec::new();
            for arm in 0..b.cur.len() {
                if arm >= arms {
                    let c = b.cur[arm];
                    above.push((c.world_from_ee, c.width));
                    at.push((c.world_from_ee, c.width));
                    lifted.push((c.world_from_ee, c.width));
                    continue;
                }
                let h = obj.handles[arm];
                let p = o_pose * nalgebra::Point3::new(h[0], h[1], 0.0);
                let yaw = match grasp.across {
                    GraspAxis::Any => yaw_of(&b.cur[arm].world_from_ee),
                    GraspAxis::X => nearest_turn(yaw_of(&b.cur[arm].world_from_ee), obj_yaw),
                    GraspAxis::Y => nearest_turn(
                        yaw_of(&b.cur[arm].world_from_ee),
                        obj_yaw + std::f64::consts::FRAC_PI_2,
                    ),
                };
                let z = p.z + grasp.height;
                above.push((
                    down(Vector3::new(p.x, p.y, z + task.expert.approach), yaw),
                    open,
                ));
                at.push((down(Vector3::new(p.x, p.y, z), yaw), open));
                lifted.push((down(Vector3::new(p.x, p.y, z + lift), yaw), 0.0));
            }
            let closed: Vec<(Isometry3<f64>, f64)> = at.iter().map(|(p, _)| (*p, 0.0)).collect();
            b.segment_all(SegmentKind::Motion, vec![], (vec![], vec![]), &[above]);
            b.segment_all(
                SegmentKind::Skill,
                vec![step.pick],
                (vec![], vec![]),
                &[at, closed],
            );
            b.segment_all(
                SegmentKind::Skill,
                vec![],
                (vec![step.pick], vec![step.pick]),
                &[lifted],
            );
            poses[pi] = Translation3::new(0.0, 0.0, *lift) * poses[pi];
            continue;
        }
        if let Placement::Hang { hang_on, hook } = &step.place {
            let ri = *hang_on as usize - 1;
            let rack = poses[ri];
            let Some(tip) = task.objects[ri].hooks.get(*hook).copied() else {
                continue;
            };
            let handle = obj.handle.unwrap_or([0.0; 3]);
            let o_pose = poses[pi];
            let o = o_pose.translation.vector;
            let obj_yaw = yaw_of(&o_pose);
            let yaw = yaw_of(&b.cur[b.arm].world_from_ee);
            // the handle (object +x) points along the peg toward the rack's post
            let turn = crate::robot::wrap_to_pi(yaw_of(&rack) - obj_yaw);
            let rot = UnitQuaternion::from_euler_angles(0.0, 0.0, obj_yaw + turn);
            let hang = rack * nalgebra::Point3::new(tip[0] + 0.02, tip[1], tip[2]);
            let cup = hang.coords - rot * Vector3::from(handle);
            let tcp = cup + Vector3::new(0.0, 0.0, grasp.height);
            let back = rack.rotation * Vector3::new(-0.08, 0.0, 0.0);
            let carry_top = highest_top(task, &poses);
            let carry = carry_top + task.expert.clearance + grasp.height;
            let at = |p: Vector3<f64>, z: f64, y: f64| down(Vector3::new(p.x, p.y, z), y);
            let (approach, place_yaw) = (task.expert.approach, yaw + turn);
            b.segment(
                SegmentKind::Motion,
                vec![],
                vec![],
                &[(at(o, o.z + grasp.height + approach, yaw), open)],
            );
            b.segment(
                SegmentKind::Skill,
                vec![step.pick],
                vec![],
                &[
                    (at(o, o.z + grasp.height, yaw), open),
                    (at(o, o.z + grasp.height, yaw), 0.0),
                    (at(o, carry, yaw), 0.0),
                ],
            );
            let front = tcp + back;
            b.segment(
                SegmentKind::Motion,
                vec![],
                vec![],
                &[
                    (at(front, carry.max(tcp.z), place_yaw), 0.0),
                    (at(front, tcp.z, place_yaw), 0.0),
                ],
            );
            b.segment(
                SegmentKind::Skill,
                vec![*hang_on],
                vec![step.pick],
                &[
                    (at(tcp, tcp.z, place_yaw), 0.0),
                    (at(tcp, tcp.z, place_yaw), open),
                    (at(front, tcp.z, place_yaw), open),
                    (at(front, tcp.z + approach, place_yaw), open),
                ],
            );
            poses[pi] = Isometry3::from_parts(Translation3::from(cup), rot);
            continue;
        }
        if let Placement::Turn { turn_deg } = &step.place {
            // grasp from above, turn the wrist about the vertical, release, retreat
            let o = poses[pi].translation.vector;
            let yaw = yaw_of(&b.cur[b.arm].world_from_ee);
            let turned = yaw + turn_deg.to_radians();
            let at = |z: f64, y: f64| down(Vector3::new(o.x, o.y, z), y);
            let grasp_z = o.z + grasp.height;
            b.segment(
                SegmentKind::Motion,
                vec![],
                vec![],
                &[(at(grasp_z + task.expert.approach, yaw), open)],
            );
            let mut targets: Vec<u32> = obj.rests_on.into_iter().collect();
            targets.push(step.pick);
            b.segment(
                SegmentKind::Skill,
                targets,
                vec![],
                &[
                    (at(grasp_z, yaw), open),
                    (at(grasp_z, yaw), 0.0),
                    (at(grasp_z, turned), 0.0),
                    (at(grasp_z, turned), open),
                    (at(grasp_z + task.expert.approach, turned), open),
                ],
            );
            poses[pi] = Isometry3::from_parts(
                poses[pi].translation,
                UnitQuaternion::from_euler_angles(0.0, 0.0, turn_deg.to_radians())
                    * poses[pi].rotation,
            );
            continue;
        }
        let o_pose = poses[pi];
        let o = o_pose.translation.vector;
        let obj_yaw = yaw_of(&o_pose);
        let current = yaw_of(&b.cur[b.arm].world_from_ee);
        let yaw = match grasp.across {
            GraspAxis::Any => current,
            GraspAxis::X => nearest_turn(current, obj_yaw),
            GraspAxis::Y => nearest_turn(current, obj_yaw + std::f64::consts::FRAC_PI_2),
        };
        // where the object's frame goes (s) and the height of its bottom there
        let top =
            |j: u32| poses[j as usize - 1].translation.z + task.objects[j as usize - 1].height();
        let (s, place_z) = match &step.place {
            Placement::Onto { onto, offset } => {
                let first = poses[onto[0] as usize - 1];
                let centre = onto.iter().fold(Vector3::zeros(), |c, j| {
                    c + poses[*j as usize - 1].translation.vector
                }) / onto.len() as f64;
                let off = first.rotation * Vector3::new(offset[0], offset[1], 0.0);
                (
                    centre + off,
                    onto.iter().map(|j| top(*j)).fold(0.0, f64::max),
                )
            }
            Placement::Beside { beside, offset } => {
                let r = poses[*beside as usize - 1];
                (
                    r.translation.vector + r.rotation * Vector3::new(offset[0], offset[1], 0.0),
                    0.0,
                )
            }
            Placement::At { at } => (Vector3::new(at[0], at[1], 0.0), 0.0),
            Placement::Turn { .. } | Placement::Lift { .. } | Placement::Hang { .. } => continue,
        };
        // spanning several supports: turn the object so its y axis runs from
        // the first support to the second (mod π), by turning the wrist
        let turn = match &step.place {
            Placement::Onto { onto, .. } if onto.len() >= 2 => {
                let d = poses[onto[1] as usize - 1].translation.vector
                    - poses[onto[0] as usize - 1].translation.vector;
                let want = d.y.atan2(d.x) - std::f64::consts::FRAC_PI_2;
                nearest_turn(obj_yaw, want) - obj_yaw
            }
            _ => 0.0,
        };
        let place_yaw = yaw + turn;
        let above = task.expert.approach;
        let carry_top = highest_top(task, &poses);
        let carry = carry_top.max(place_z + obj.height()) + task.expert.clearance + grasp.height;
        let at = |p: Vector3<f64>, z: f64| down(Vector3::new(p.x, p.y, z), yaw);
        b.segment(
            SegmentKind::Motion,
            vec![],
            vec![],
            &[(at(o, o.z + grasp.height + above), open)],
        );
        b.segment(
            SegmentKind::Skill,
            vec![step.pick],
            vec![],
            &[
                (at(o, o.z + grasp.height), open),
                (at(o, o.z + grasp.height), 0.0),
                (at(o, carry), 0.0),
            ],
        );
        let put = |p: Vector3<f64>, z: f64| down(Vector3::new(p.x, p.y, z), place_yaw);
        b.segment(
            SegmentKind::Motion,
            vec![],
            vec![],
            &[
                (put(s, carry), 0.0),
                (put(s, place_z + grasp.height + 0.02), 0.0),
            ],
        );
        b.segment(
            SegmentKind::Skill,
            step.place_targets(),
            vec![step.pick],
            &[
                (put(s, place_z + grasp.height), 0.0),
                (put(s, place_z + grasp.height), open),
                (put(s, place_z + grasp.height + above), open),
            ],
        );
        // the placed object turned with the wrist
        poses[pi] = Isometry3::from_parts(
            Translation3::new(s.x, s.y, place_z),
            UnitQuaternion::from_euler_angles(0.0, 0.0, obj_yaw + turn),
        );
    }
    b.plan
}

/// Height of the highest object top on the table (m, world z).
fn highest_top(task: &TaskSpec, poses: &[Isometry3<f64>]) -> f64 {
    poses
        .iter()
        .zip(&task.objects)
        .map(|(p, o)| p.translation.z + o.height())
        .fold(0.0, f64::max)
}

/// `target` shifted by a multiple of π (parallel fingers are symmetric) to lie nearest `current`.
fn nearest_turn(current: f64, target: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let d = (target - current).rem_euclid(pi);
    if d > pi / 2.0 {
        current + d - pi
    } else {
        current + d
    }
}
