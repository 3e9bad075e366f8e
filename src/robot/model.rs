//! URDF → kinematic tree, forward kinematics of every link.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};

use super::RobotError;
use super::chain::{Chain, ChainJoint, JointKind};
use super::geometry::VisualShape;
use crate::geom::iso_from_xyz_rpy;

/// A visual element of a link: a shape at `link_from_visual`, with a colour.
#[derive(Debug, Clone)]
pub struct Visual {
    /// Pose of the shape in the link frame.
    pub link_from_visual: Isometry3<f64>,
    /// The shape (primitive, or a mesh filename to resolve).
    pub shape: VisualShape,
    /// RGBA colour in [0, 1] (grey when the URDF gives none).
    pub rgba: [f64; 4],
}

/// A link of the tree.
#[derive(Debug, Clone)]
pub struct Link {
    /// Link name.
    pub name: String,
    /// Joint whose child this link is (`None` for the root).
    pub parent_joint: Option<usize>,
    /// Visual geometry.
    pub visuals: Vec<Visual>,
}

/// A joint of the tree, in topological order (parents before children).
#[derive(Debug, Clone)]
pub struct Joint {
    /// Joint name.
    pub name: String,
    /// Motion type.
    pub kind: JointKind,
    /// Parent link index.
    pub parent: usize,
    /// Child link index.
    pub child: usize,
    /// `parent_from_joint` at zero joint value (URDF `<origin>`).
    pub parent_from_joint: Isometry3<f64>,
    /// Motion axis in the joint frame (unit).
    pub axis: Unit<Vector3<f64>>,
    /// Lower limit (radians or metres; -inf for continuous).
    pub lower: f64,
    /// Upper limit (radians or metres; +inf for continuous).
    pub upper: f64,
    /// Velocity limit (rad/s or m/s; +inf when not given).
    pub velocity: f64,
    /// Index into the model's joint vector, for actuated joints.
    pub variable: Option<usize>,
    /// `(source joint variable, multiplier, offset)` for a mimic joint.
    pub mimic: Option<(usize, f64, f64)>,
}

/// A robot's kinematic tree from a URDF. Joint values form one vector over
/// the actuated joints (not fixed, not mimic) in topological order; mimic
/// joints follow their source as `multiplier * q + offset`.
#[derive(Debug, Clone)]
pub struct RobotModel {
    /// Robot name from the URDF.
    pub name: String,
    /// Where the URDF came from (for errors and mesh paths).
    pub source: PathBuf,
    /// Links; index 0 is the root.
    pub links: Vec<Link>,
    /// Joints in topological order.
    pub joints: Vec<Joint>,
    /// Joint index of each actuated variable.
    pub variables: Vec<usize>,
}

impl RobotModel {
    /// Loads a URDF file.
    pub fn load(path: &Path) -> Result<Self, RobotError> {
        let text = crate::fsutil::read_text(path).map_err(|source| RobotError::Io {
            path: path.into(),
            error: source,
        })?;
        Self::from_urdf_str(&text, path)
    }

    /// Parses URDF text; `source` names it in errors and anchors relative mesh paths.
    pub fn from_urdf_str(text: &str, source: &Path) -> Result<Self, RobotError> {
        let err = |what: String| RobotError::Description {
            path: source.into(),
            what,
        };
        let robot = urdf_rs::read_from_string(text).map_err(|e| err(format!("URDF: {e}")))?;
        if robot.links.is_empty() {
            return Err(err("URDF has no links".into()));
        }
        let index: HashMap<&str, usize> = robot
            .links
            .iter()
            .enumerate()
            .map(|(i, l)| (l.name.as_str(), i))
            .collect();
        if index.len() != robot.links.len() {
            return Err(err("URDF has two links with the same name".into()));
        }
        let mut parent_of: Vec<Option<usize>> = vec![None; robot.links.len()];
        for (ji, j) in robot.joints.iter().enumerate() {
            let c = *index.get(j.child.link.as_str()).ok_or_else(|| {
                err(format!(
                    "joint {}: child link '{}' is not defined",
                    j.name, j.child.link
                ))
            })?;
            if !index.contains_key(j.parent.link.as_str()) {
                return Err(err(format!(
                    "joint {}: parent link '{}' is not defined",
                    j.name, j.parent.link
                )));
            }
            if let Some(other) = parent_of[c] {
                return Err(err(format!(
                    "link {} is the child of two joints ({} and {})",
                    j.child.link, robot.joints[other].name, j.name
                )));
            }
            parent_of[c] = Some(ji);
        }
        let roots: Vec<usize> = (0..robot.links.len())
            .filter(|i| parent_of[*i].is_none())
            .collect();
        if roots.len() != 1 {
            let names: Vec<&str> = roots
                .iter()
                .map(|i| robot.links[*i].name.as_str())
                .collect();
            return Err(err(format!(
                "URDF must have exactly one root link, found {}: {names:?}",
                roots.len()
            )));
        }
        // breadth-first from the root: parents before children, children in file order
        let mut children: Vec<Vec<usize>> = vec![Vec::new(); robot.links.len()];
        for (ji, j) in robot.joints.iter().enumerate() {
            children[index[j.parent.link.as_str()]].push(ji);
        }
        let mut order_links = vec![roots[0]];
        let mut order_joints = Vec::new();
        let mut k = 0;
        while k < order_links.len() {
            for &ji in &children[order_links[k]] {
                order_joints.push(ji);
                order_links.push(index[robot.joints[ji].child.link.as_str()]);
            }
            k += 1;
        }
        if order_links.len() != robot.links.len() {
            return Err(err("URDF joints contain a cycle".into()));
        }
        let new_link: HashMap<usize, usize> = order_links
            .iter()
            .enumerate()
            .map(|(n, o)| (*o, n))
            .collect();
        let mut links: Vec<Link> = order_links
            .iter()
            .map(|&o| {
                let l = &robot.links[o];
                let visuals = l
                    .visual
                    .iter()
                    .map(|v| Visual {
                        link_from_visual: iso_from_xyz_rpy(*v.origin.xyz, *v.origin.rpy),
                        shape: VisualShape::from_urdf(&v.geometry),
                        rgba: v
                            .material
                            .as_ref()
                            .and_then(|m| m.color.as_ref())
                            .map(|c| *c.rgba)
                            .or_else(|| material_colour(&robot, v.material.as_ref()))
                            .unwrap_or([0.6, 0.6, 0.6, 1.0]),
                    })
                    .collect();
                Link {
                    name: l.name.clone(),
                    parent_joint: None,
                    visuals,
                }
            })
            .collect();
        let mut joints = Vec::with_capacity(order_joints.len());
        let mut variables = Vec::new();
        let joint_pos: HashMap<&str, usize> = order_joints
            .iter()
            .enumerate()
            .map(|(n, o)| (robot.joints[*o].name.as_str(), n))
            .collect();
        for (n, &o) in order_joints.iter().enumerate() {
            let j = &robot.joints[o];
            let jerr = |what: &str| err(format!("joint {}: {what}", j.name));
            let kind = match j.joint_type {
                urdf_rs::JointType::Revolute => JointKind::Revolute,
                urdf_rs::JointType::Continuous => JointKind::Revolute,
                urdf_rs::JointType::Prismatic => JointKind::Prismatic,
                urdf_rs::JointType::Fixed => JointKind::Fixed,
                ref other => {
                    return Err(jerr(&format!(
                        "type {other:?} is not supported (revolute, continuous, prismatic, fixed)"
                    )));
                }
            };
            let axis_v = Vector3::from(*j.axis.xyz);
            let axis = Unit::try_new(axis_v, 1e-9).ok_or_else(|| jerr("axis has zero length"))?;
            let (lower, upper) = match j.joint_type {
                urdf_rs::JointType::Continuous => (f64::NEG_INFINITY, f64::INFINITY),
                urdf_rs::JointType::Fixed => (0.0, 0.0),
                _ => (j.limit.lower, j.limit.upper),
            };
            if kind != JointKind::Fixed && (lower.is_nan() || upper.is_nan() || lower > upper) {
                return Err(jerr(&format!("limit lower {lower} > upper {upper}")));
            }
            let mimic = match &j.mimic {
                Some(m) if kind != JointKind::Fixed => {
                    let src = *joint_pos
                        .get(m.joint.as_str())
                        .ok_or_else(|| jerr(&format!("mimics unknown joint '{}'", m.joint)))?;
                    Some((src, m.multiplier.unwrap_or(1.0), m.offset.unwrap_or(0.0)))
                }
                _ => None,
            };
            let variable = if kind != JointKind::Fixed && mimic.is_none() {
                variables.push(n);
                Some(variables.len() - 1)
            } else {
                None
            };
            let parent = new_link[&index[j.parent.link.as_str()]];
            let child = new_link[&index[j.child.link.as_str()]];
            links[child].parent_joint = Some(n);
            joints.push(Joint {
                name: j.name.clone(),
                kind,
                parent,
                child,
                parent_from_joint: iso_from_xyz_rpy(*j.origin.xyz, *j.origin.rpy),
                axis,
                lower,
                upper,
                velocity: if j.limit.velocity > 0.0 {
                    j.limit.velocity
                } else {
                    f64::INFINITY
                },
                variable,
                mimic,
            });
        }
        // resolve mimic sources (joint positions) to variables; a mimic of a mimic is refused
        for n in 0..joints.len() {
            if let Some((src, m, o)) = joints[n].mimic {
                let var = joints[src].variable.ok_or_else(|| {
                    err(format!(
                        "joint {}: mimics '{}', which is not an actuated joint",
                        joints[n].name, joints[src].name
                    ))
                })?;
                joints[n].mimic = Some((var, m, o));
            }
        }
        Ok(Self {
            name: robot.name.clone(),
            source: source.into(),
            links,
            joints,
            variables,
        })
    }

    /// Number of actuated joint variables.
    pub fn dof(&self) -> usize {
        self.variables.len()
    }

    /// Names of the actuated joints, in joint-vector order.
    pub fn variable_names(&self) -> Vec<&str> {
        self.variables
            .iter()
            .map(|j| self.joints[*j].name.as_str())
            .collect()
    }

    /// Index of a link by name.
    pub fn link_index(&self, name: &str) -> Result<usize, RobotError> {
        self.links
            .iter()
            .position(|l| l.name == name)
            .ok_or_else(|| RobotError::UnknownName {
                kind: "link",
                name: name.into(),
                known: self
                    .links
                    .iter()
                    .map(|l| l.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// Index of a joint by name.
    pub fn joint_index(&self, name: &str) -> Result<usize, RobotError> {
        self.joints
            .iter()
            .position(|j| j.name == name)
            .ok_or_else(|| RobotError::UnknownName {
                kind: "joint",
                name: name.into(),
                known: self
                    .joints
                    .iter()
                    .map(|j| j.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// Position of joint `j` given the joint vector `q` (mimic joints follow their source).
    fn joint_value(&self, j: &Joint, q: &[f64]) -> f64 {
        match (j.variable, j.mimic) {
            (Some(v), _) => q[v],
            (None, Some((v, m, o))) => m * q[v] + o,
            _ => 0.0,
        }
    }

    /// `root_from_link` of every link (indexed like `links`) at joint vector
    /// `q` (length [`Self::dof`], radians / metres), written into `out`.
    pub fn link_poses_into(
        &self,
        q: &[f64],
        out: &mut Vec<Isometry3<f64>>,
    ) -> Result<(), RobotError> {
        if q.len() != self.dof() {
            return Err(RobotError::JointCount {
                what: "model joint vector",
                expected: self.dof(),
                got: q.len(),
            });
        }
        out.clear();
        out.resize(self.links.len(), Isometry3::identity());
        for j in &self.joints {
            let motion = joint_motion(j.kind, &j.axis, self.joint_value(j, q));
            out[j.child] = out[j.parent] * j.parent_from_joint * motion;
        }
        Ok(())
    }

    /// `root_from_link` of every link at `q` (see [`Self::link_poses_into`]).
    pub fn link_poses(&self, q: &[f64]) -> Result<Vec<Isometry3<f64>>, RobotError> {
        let mut out = Vec::new();
        self.link_poses_into(q, &mut out)?;
        Ok(out)
    }

    /// Checks that every value of `q` is finite and inside its joint's limits (with `tol`).
    pub fn check_limits(&self, q: &[f64], tol: f64) -> Result<(), RobotError> {
        if q.len() != self.dof() {
            return Err(RobotError::JointCount {
                what: "model joint vector",
                expected: self.dof(),
                got: q.len(),
            });
        }
        for (v, &ji) in self.variables.iter().enumerate() {
            let j = &self.joints[ji];
            if !q[v].is_finite() || q[v] < j.lower - tol || q[v] > j.upper + tol {
                return Err(RobotError::JointLimit {
                    joint: j.name.clone(),
                    value: q[v],
                    lower: j.lower,
                    upper: j.upper,
                });
            }
        }
        Ok(())
    }

    /// The serial chain from `base_link` to `tip_link` (`base_link` must be
    /// an ancestor of `tip_link`); fixed joints are folded into constant
    /// transforms. Mimic joints inside the chain are refused.
    pub fn chain(&self, base_link: &str, tip_link: &str) -> Result<Chain, RobotError> {
        let base = self.link_index(base_link)?;
        let tip = self.link_index(tip_link)?;
        let mut path = Vec::new();
        let mut cur = tip;
        while cur != base {
            let ji = self.links[cur]
                .parent_joint
                .ok_or_else(|| RobotError::Description {
                    path: self.source.clone(),
                    what: format!("link {base_link} is not an ancestor of link {tip_link}"),
                })?;
            path.push(ji);
            cur = self.joints[ji].parent;
        }
        path.reverse();
        let mut acc = Isometry3::identity();
        let mut joints = Vec::new();
        for ji in path {
            let j = &self.joints[ji];
            acc *= j.parent_from_joint;
            if j.kind == JointKind::Fixed {
                continue;
            }
            let variable = j.variable.ok_or_else(|| RobotError::Description {
                path: self.source.clone(),
                what: format!(
                    "joint {} is a mimic joint inside chain {base_link} -> {tip_link}",
                    j.name
                ),
            })?;
            joints.push(ChainJoint {
                name: j.name.clone(),
                kind: j.kind,
                prev_from_joint: acc,
                axis: j.axis,
                lower: j.lower,
                upper: j.upper,
                velocity: j.velocity,
                model_variable: variable,
            });
            acc = Isometry3::identity();
        }
        Ok(Chain::new(base_link.into(), tip_link.into(), joints, acc))
    }
}

/// The joint-frame motion of a joint at value `v` (radians or metres).
#[inline]
pub(crate) fn joint_motion(kind: JointKind, axis: &Unit<Vector3<f64>>, v: f64) -> Isometry3<f64> {
    match kind {
        JointKind::Revolute => Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(axis, v),
        ),
        JointKind::Prismatic => Isometry3::from_parts(
            Translation3::from(axis.into_inner() * v),
            UnitQuaternion::identity(),
        ),
        JointKind::Fixed => Isometry3::identity(),
    }
}

fn material_colour(robot: &urdf_rs::Robot, m: Option<&urdf_rs::Material>) -> Option<[f64; 4]> {
    let name = &m?.name;
    robot
        .materials
        .iter()
        .find(|g| &g.name == name)
        .and_then(|g| g.color.as_ref())
        .map(|c| *c.rgba)
}
