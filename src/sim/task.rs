//! Tasks: the objects of a task (composites of primitives), their default
//! layout and workspace regions, and the success predicate, from
//! `configs/tasks/NAME.toml`.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use super::world::{Body, BodyRole};
use crate::geom::{Rgb, iso_from_xyz_rpy};
use crate::robot::TriMesh;

/// Tasks compiled into the binary: name → TOML.
const BUILTIN: &[(&str, &str)] = &[
    (
        "place_bottle",
        include_str!("../../configs/tasks/place_bottle.toml"),
    ),
    (
        "stack_brick",
        include_str!("../../configs/tasks/stack_brick.toml"),
    ),
    (
        "build_bridge",
        include_str!("../../configs/tasks/build_bridge.toml"),
    ),
    (
        "pot_food",
        include_str!("../../configs/tasks/pot_food.toml"),
    ),
    (
        "open_jar",
        include_str!("../../configs/tasks/open_jar.toml"),
    ),
    (
        "grasp_box",
        include_str!("../../configs/tasks/grasp_box.toml"),
    ),
    (
        "store_item",
        include_str!("../../configs/tasks/store_item.toml"),
    ),
    (
        "hang_cup",
        include_str!("../../configs/tasks/hang_cup.toml"),
    ),
];

/// Names of the built-in tasks.
pub fn builtin_task_names() -> impl Iterator<Item = &'static str> {
    BUILTIN.iter().map(|(n, _)| *n)
}

/// Errors loading or using a task.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    /// The task file is malformed.
    #[error("{path}: {what}")]
    Config {
        /// The file (or `builtin:NAME`).
        path: PathBuf,
        /// What is wrong, naming the field.
        what: String,
    },
    /// No layout could be sampled.
    #[error("task {task}: no collision-free layout in {tries} tries")]
    NoLayout {
        /// Task name.
        task: String,
        /// Tries made.
        tries: usize,
    },
}

/// A primitive part of an object, in the object frame.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, tag = "shape", rename_all = "snake_case")]
pub enum Part {
    /// A box.
    Box {
        /// Edge lengths (m).
        size: [f64; 3],
        /// Centre (m).
        #[serde(default)]
        xyz: [f64; 3],
        /// Orientation (rad).
        #[serde(default)]
        rpy: [f64; 3],
    },
    /// An open-top container (pot, box with an opening) standing on z = 0:
    /// its bottom at `xyz`, rim `height` above, walls `wall` thick, floor `floor` thick.
    Cup {
        /// Outer radius (m).
        radius: f64,
        /// Height (m).
        height: f64,
        /// Wall thickness (m).
        wall: f64,
        /// Floor thickness (m).
        floor: f64,
        /// Bottom centre (m).
        #[serde(default)]
        xyz: [f64; 3],
    },
    /// An open-top rectangular container (a box with an opening) standing
    /// on z = 0: outer `size`, walls `wall` thick, floor `floor` thick, bottom centre at `xyz`.
    Tray {
        /// Outer size x, y, z (m).
        size: [f64; 3],
        /// Wall thickness (m).
        wall: f64,
        /// Floor thickness (m).
        floor: f64,
        /// Bottom centre (m).
        #[serde(default)]
        xyz: [f64; 3],
    },
    /// A cylinder along z (before `rpy`).
    Cylinder {
        /// Radius (m).
        radius: f64,
        /// Length (m).
        length: f64,
        /// Centre (m).
        #[serde(default)]
        xyz: [f64; 3],
        /// Orientation (rad).
        #[serde(default)]
        rpy: [f64; 3],
    },
}

/// The inside of a container, in the container's object frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Container {
    /// Centre of the opening (m, xy).
    pub centre: [f64; 2],
    /// Inner half extents of a rectangular container (m), `None` for a round one.
    pub half: Option<[f64; 2]>,
    /// Inner radius of a round container (m).
    pub radius: f64,
    /// Height of the inner floor (m).
    pub floor: f64,
}

impl Container {
    /// True when an object of footprint radius `r` centred at `xy` (container frame) fits inside.
    pub fn fits(&self, xy: [f64; 2], r: f64) -> bool {
        let (dx, dy) = (xy[0] - self.centre[0], xy[1] - self.centre[1]);
        match self.half {
            Some([hx, hy]) => dx.abs() + r <= hx + 1e-9 && dy.abs() + r <= hy + 1e-9,
            None => dx.hypot(dy) + r <= self.radius + 1e-9,
        }
    }
}

/// An open-top box: floor slab and four walls, bottom at z = 0.
fn tray_mesh(size: [f64; 3], wall: f64, floor: f64) -> TriMesh {
    let [x, y, z] = size;
    let mut m = TriMesh::default();
    let mut add = |s: [f64; 3], c: [f64; 3]| {
        m.append_transformed(&TriMesh::cuboid(s), &iso_from_xyz_rpy(c, [0.0; 3]))
    };
    add([x, y, floor], [0.0, 0.0, floor / 2.0]);
    add([wall, y, z], [(x - wall) / 2.0, 0.0, z / 2.0]);
    add([wall, y, z], [-(x - wall) / 2.0, 0.0, z / 2.0]);
    add([x - 2.0 * wall, wall, z], [0.0, (y - wall) / 2.0, z / 2.0]);
    add([x - 2.0 * wall, wall, z], [0.0, -(y - wall) / 2.0, z / 2.0]);
    m
}

/// The least gap between two objects' footprints on the table in a layout (m).
pub const FOOTPRINT_GAP_M: f64 = 0.02;

/// One placement of the evaluation grid ([`TaskSpec::eval_grid`]).
#[derive(Debug, Clone, PartialEq)]
pub struct GridLayout {
    /// The position cell `(gx, gy)`.
    pub cell: (usize, usize),
    /// The rotation cell.
    pub rotation: usize,
    /// One table pose per object (id order; world frame, m and rad).
    pub layout: Vec<TablePose>,
}

/// A planar pose on the table: position of the object frame and yaw.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TablePose {
    /// x (m, world).
    pub x: f64,
    /// y (m, world).
    pub y: f64,
    /// Yaw about world z (rad).
    pub yaw: f64,
}

impl TablePose {
    /// `world_from_obj` of an object resting on the tabletop (z = 0).
    pub fn world_from_obj(&self) -> Isometry3<f64> {
        iso_from_xyz_rpy([self.x, self.y, 0.0], [0.0, 0.0, self.yaw])
    }
}

/// Yaw about world z of a pose's x axis (rad).
pub fn yaw_of(p: &Isometry3<f64>) -> f64 {
    let x = p.rotation * Vector3::x();
    x.y.atan2(x.x)
}

/// Where an object may be placed: ranges of x, y (m) and yaw (rad).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// x range.
    pub x: [f64; 2],
    /// y range.
    pub y: [f64; 2],
    /// yaw range.
    pub yaw: [f64; 2],
}

impl Region {
    /// True when `p` lies in the region.
    pub fn contains(&self, p: &TablePose) -> bool {
        (self.x[0]..=self.x[1]).contains(&p.x) && (self.y[0]..=self.y[1]).contains(&p.y)
    }
}

/// Which object axis the fingers close along.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GraspAxis {
    /// Rotationally symmetric object: any finger direction.
    #[default]
    Any,
    /// Fingers close along the object's x axis.
    X,
    /// Fingers close along the object's y axis.
    Y,
}

/// How the expert grasps an object from above.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspSpec {
    /// TCP height above the object frame (m).
    pub height: f64,
    /// Gripper width when closed on the object (m).
    pub width: f64,
    /// Object axis the fingers close along.
    #[serde(default)]
    pub across: GraspAxis,
}

/// Motion parameters of the scripted expert (metres).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertSpec {
    /// Height above a grasp or place pose where the straight descent starts.
    pub approach: f64,
    /// Clearance of a carried object over everything on the table.
    pub clearance: f64,
}

impl Default for ExpertSpec {
    fn default() -> Self {
        Self {
            approach: 0.10,
            clearance: 0.08,
        }
    }
}

/// Where a step puts its object down.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, untagged)]
pub enum Placement {
    /// On top of `onto` (one object, or several spanned by the object:
    /// centred between them), at `offset` (m, xy in the first one's frame).
    Onto {
        /// Supporting objects.
        onto: Vec<u32>,
        /// xy offset in the first support's frame.
        #[serde(default)]
        offset: [f64; 2],
    },
    /// On the table beside object `beside`, at `offset` (m, xy in its frame).
    Beside {
        /// Reference object.
        beside: u32,
        /// xy offset in its frame.
        offset: [f64; 2],
    },
    /// On the table at world `at` (m, xy).
    At {
        /// World xy.
        at: [f64; 2],
    },
    /// Hung by its `handle` on hook `hook` of object `hang_on` (a rack).
    Hang {
        /// The rack.
        hang_on: u32,
        /// Hook index on the rack.
        hook: usize,
    },
    /// Grasped by both arms at its `handles` (left, right) and lifted by
    /// `lift` metres, then held (bimanual).
    Lift {
        /// Lift height (m).
        lift: f64,
    },
    /// Not moved but turned in place about the vertical by `turn_deg`
    /// (a jar lid unscrewed): grasp, turn the wrist, release.
    Turn {
        /// Turn angle (deg, counter-clockwise seen from above).
        turn_deg: f64,
    },
}

/// One step of the expert's program: pick object `pick` (grasped from
/// above) and put it down at `place`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepSpec {
    /// Arm that does a one-arm step (rig arm name; default: the first arm).
    #[serde(default)]
    pub arm: Option<String>,
    /// Object to pick.
    pub pick: u32,
    /// Where it goes.
    pub place: Placement,
}

impl StepSpec {
    /// The objects the placement refers to (supports or reference).
    pub fn references(&self) -> Vec<u32> {
        match &self.place {
            Placement::Onto { onto, .. } => onto.clone(),
            Placement::Beside { beside, .. } => vec![*beside],
            Placement::Hang { hang_on, .. } => vec![*hang_on],
            Placement::At { .. } | Placement::Turn { .. } | Placement::Lift { .. } => Vec::new(),
        }
    }

    /// The annotated target of the place skill: the supports it rests on.
    pub fn place_targets(&self) -> Vec<u32> {
        match &self.place {
            Placement::Onto { onto, .. } => onto.clone(),
            Placement::Hang { hang_on, .. } => vec![*hang_on],
            _ => Vec::new(),
        }
    }
}

/// A task object.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    /// Annotation id (1..K).
    pub id: u32,
    /// Name.
    pub name: String,
    /// Flat colour.
    pub colour: Rgb,
    /// Primitive parts.
    pub parts: Vec<Part>,
    /// Default layout.
    pub layout: TablePose,
    /// Workspace region.
    pub region: Region,
    /// Grasp, for objects the expert picks up.
    #[serde(default)]
    pub grasp: Option<GraspSpec>,
    /// At the start the object rests on this object (a lid on its pot):
    /// centred on it, on its top, with its own yaw; `layout` x, y are ignored.
    #[serde(default)]
    pub rests_on: Option<u32>,
    /// Hook tips of a rack (object frame, m); each hook is a peg along the
    /// rack's +x axis ending at its tip, so things hang on it from the -x side.
    #[serde(default)]
    pub hooks: Vec<[f64; 3]>,
    /// Centre of the handle's opening (object frame, m), for hanging.
    #[serde(default)]
    pub handle: Option<[f64; 3]>,
    /// TCP positions (xy in the object frame) where the left and the right
    /// arm grasp the object for a bimanual lift.
    #[serde(default)]
    pub handles: Vec<[f64; 2]>,
    /// The object is screwed onto its `rests_on` support (a jar lid): held,
    /// it only turns about the support's vertical axis; released, it stays.
    #[serde(default)]
    pub screwed: bool,
    /// The object looks the same turned by any yaw about its frame's z
    /// axis (a bottle, a coaster, a plain pot): a camera cannot see its
    /// yaw, so generation does not turn the skill's motion with a sampled
    /// yaw ([`crate::augment::Workspace::yaw_symmetric`]). Default:
    /// inferred from the parts ([`ObjectSpec::is_yaw_symmetric`]).
    #[serde(default)]
    pub yaw_symmetric: Option<bool>,
}

impl ObjectSpec {
    /// Whether the object looks the same under any yaw about its z axis:
    /// `yaw_symmetric` when the task file says, else true when every part
    /// is a cylinder or cup on the z axis (centred at x = y = 0, not
    /// tilted) and the object has no hooks, handle or handles.
    pub fn is_yaw_symmetric(&self) -> bool {
        if let Some(s) = self.yaw_symmetric {
            return s;
        }
        let on_axis = |xyz: &[f64; 3]| xyz[0].abs() < 1e-9 && xyz[1].abs() < 1e-9;
        !self.parts.is_empty()
            && self.hooks.is_empty()
            && self.handle.is_none()
            && self.handles.is_empty()
            && self.parts.iter().all(|p| match p {
                Part::Cylinder { xyz, rpy, .. } => {
                    on_axis(xyz) && rpy[0].abs() < 1e-9 && rpy[1].abs() < 1e-9
                }
                Part::Cup { xyz, .. } => on_axis(xyz),
                Part::Box { .. } | Part::Tray { .. } => false,
            })
    }

    /// The object's surface, object frame.
    pub fn mesh(&self) -> TriMesh {
        let mut m = TriMesh::default();
        for p in &self.parts {
            let (local, xyz, rpy) = match p {
                Part::Box { size, xyz, rpy } => (TriMesh::cuboid(*size), xyz, rpy),
                Part::Cylinder {
                    radius,
                    length,
                    xyz,
                    rpy,
                } => (TriMesh::cylinder(*radius, *length, 32), xyz, rpy),
                Part::Cup {
                    radius,
                    height,
                    wall,
                    floor,
                    xyz,
                } => (
                    TriMesh::cup(*radius, *height, *wall, *floor, 32),
                    xyz,
                    &[0.0; 3],
                ),
                Part::Tray {
                    size,
                    wall,
                    floor,
                    xyz,
                } => (tray_mesh(*size, *wall, *floor), xyz, &[0.0; 3]),
            };
            m.append_transformed(&local, &iso_from_xyz_rpy(*xyz, *rpy));
        }
        m
    }

    /// The inside of the object when it is a container (a cup or tray part).
    pub fn container(&self) -> Option<Container> {
        self.parts.iter().find_map(|p| match p {
            Part::Cup {
                radius,
                wall,
                floor,
                xyz,
                ..
            } => Some(Container {
                centre: [xyz[0], xyz[1]],
                half: None,
                radius: radius - wall,
                floor: xyz[2] + floor,
            }),
            Part::Tray {
                size,
                wall,
                floor,
                xyz,
            } => Some(Container {
                centre: [xyz[0], xyz[1]],
                half: Some([size[0] / 2.0 - wall, size[1] / 2.0 - wall]),
                radius: 0.0,
                floor: xyz[2] + floor,
            }),
            _ => None,
        })
    }

    /// Radius of the object's footprint around its frame origin (m).
    pub fn footprint_radius(&self) -> f64 {
        self.mesh()
            .vertices
            .iter()
            .map(|v| (v.x as f64).hypot(v.y as f64))
            .fold(0.0, f64::max)
    }

    /// The object's footprint in its own frame: `([min x, min y], [max x, max y])` (m).
    pub fn footprint_box(&self) -> ([f64; 2], [f64; 2]) {
        let m = self.mesh();
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for v in &m.vertices {
            lo = [lo[0].min(v.x as f64), lo[1].min(v.y as f64)];
            hi = [hi[0].max(v.x as f64), hi[1].max(v.y as f64)];
        }
        (lo, hi)
    }

    /// Height of the object's top above its frame (m).
    pub fn height(&self) -> f64 {
        self.mesh()
            .vertices
            .iter()
            .map(|v| v.z as f64)
            .fold(0.0, f64::max)
    }
}

/// What counts as success.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum Success {
    /// `object` stands upright on `support`: its frame within `tolerance_m`
    /// (horizontally) of the support's centre, resting on the support's
    /// top, tilted less than `max_tilt_deg`.
    UprightOn {
        /// The placed object.
        object: u32,
        /// The support.
        support: u32,
        /// Horizontal tolerance (m).
        tolerance_m: f64,
        /// Largest tilt (deg).
        max_tilt_deg: f64,
    },
    /// `object` rests on all of `supports` at once (a deck on two piers):
    /// its bottom at their top, each support's centre under its footprint.
    RestingOnAll {
        /// The spanning object.
        object: u32,
        /// Its supports.
        supports: Vec<u32>,
        /// Largest tilt (deg).
        max_tilt_deg: f64,
    },
    /// `object` lies inside container `container`: within its inner radius,
    /// resting on its floor.
    Inside {
        /// The contained object.
        object: u32,
        /// The container.
        container: u32,
    },
    /// Every one of `objects` hangs by its handle on a different hook of `rack`.
    Hung {
        /// The hanging objects.
        objects: Vec<u32>,
        /// The rack.
        rack: u32,
    },
    /// `object` is lifted: its frame at least `min_height` above the
    /// tabletop, tilted less than `max_tilt_deg`.
    Lifted {
        /// The object.
        object: u32,
        /// Smallest height (m).
        min_height: f64,
        /// Largest tilt (deg).
        max_tilt_deg: f64,
    },
    /// `object` is turned by at least `min_deg` about the vertical
    /// relative to `reference` (a lid relative to its jar; both start aligned).
    Turned {
        /// The turned object.
        object: u32,
        /// The reference object.
        reference: u32,
        /// Smallest turn (deg).
        min_deg: f64,
    },
    /// Every listed predicate holds.
    All {
        /// The predicates.
        all: Vec<Success>,
    },
    /// `objects` form a stack, each resting on the previous one's top, their
    /// frames within `tolerance_m` horizontally, none tilted more than `max_tilt_deg`.
    Stacked {
        /// Bottom to top.
        objects: Vec<u32>,
        /// Horizontal tolerance between neighbours (m).
        tolerance_m: f64,
        /// Largest tilt (deg).
        max_tilt_deg: f64,
    },
}

/// A task.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskSpec {
    /// Task name.
    pub name: String,
    /// Rig the task is for: a built-in name, or a rig.toml path (relative
    /// to the task file as written; made so when the file is parsed).
    pub robot: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
    /// Camera setups the expert supports.
    pub cameras: Vec<String>,
    /// Objects.
    pub objects: Vec<ObjectSpec>,
    /// The expert's motion parameters.
    #[serde(default)]
    pub expert: ExpertSpec,
    /// The expert's program.
    pub steps: Vec<StepSpec>,
    /// Success predicate.
    pub success: Success,
    /// Generation settings (`[generation]`).
    #[serde(default)]
    pub generation: GenerationSpec,
}

/// The `[generation]` section of a task: augmentation ranges beyond the
/// objects' regions.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenerationSpec {
    /// Base displacement range relative to the source docking pose: x, y
    /// (metres, world) and yaw (radians, about the base origin); default
    /// ±5 cm, ±10 cm, ±0.15 rad.
    #[serde(default)]
    pub base: Option<Region>,
}

impl Success {
    /// Every object id the predicate mentions.
    pub fn object_ids(&self) -> Vec<u32> {
        match self {
            Success::UprightOn {
                object, support, ..
            } => vec![*object, *support],
            Success::Stacked { objects, .. } => objects.clone(),
            Success::RestingOnAll {
                object, supports, ..
            } => [vec![*object], supports.clone()].concat(),
            Success::Inside { object, container } => vec![*object, *container],
            Success::Turned {
                object, reference, ..
            } => vec![*object, *reference],
            Success::Lifted { object, .. } => vec![*object],
            Success::Hung { objects, rack } => [objects.clone(), vec![*rack]].concat(),
            Success::All { all } => all.iter().flat_map(Success::object_ids).collect(),
        }
    }
}

impl TaskSpec {
    /// A built-in task by name.
    pub fn builtin(name: &str) -> Result<Self, TaskError> {
        let (_, text) =
            BUILTIN
                .iter()
                .find(|(n, _)| *n == name)
                .ok_or_else(|| TaskError::Config {
                    path: PathBuf::from(format!("builtin:{name}")),
                    what: format!(
                        "no built-in task '{name}' (have: {})",
                        builtin_task_names().collect::<Vec<_>>().join(", ")
                    ),
                })?;
        Self::from_toml_str(text, Path::new(&format!("builtin:{name}")))
    }

    /// Parses and checks a task file.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, TaskError> {
        let err = |what: String| TaskError::Config {
            path: path.into(),
            what,
        };
        let mut t: Self = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        if !crate::robot::builtin_rig_names().any(|n| n == t.robot) {
            // a rig file next to the task file is found from anywhere
            if let Some(dir) = path.parent() {
                t.robot = dir.join(&t.robot).to_string_lossy().into_owned();
            }
        }
        for (i, o) in t.objects.iter().enumerate() {
            if o.id as usize != i + 1 {
                return Err(err(format!(
                    "objects[{i}]: ids must be 1..K in order, got {}",
                    o.id
                )));
            }
            if o.parts.is_empty() {
                return Err(err(format!("object {}: no parts", o.name)));
            }
            if o.rests_on.is_some_and(|j| {
                j == 0
                    || j == o.id
                    || j as usize > t.objects.len()
                    || t.objects[j as usize - 1].rests_on.is_some()
            }) {
                return Err(err(format!(
                    "object {}: rests_on must name another object that stands on the table",
                    o.name
                )));
            }
            if o.screwed && o.rests_on.is_none() {
                return Err(err(format!("object {}: screwed needs rests_on", o.name)));
            }
            if o.rests_on.is_none() && !o.region.contains(&o.layout) {
                return Err(err(format!(
                    "object {}: default layout is outside its region",
                    o.name
                )));
            }
        }
        let known = |id: u32| id >= 1 && id as usize <= t.objects.len();
        let ids = t.success.object_ids();
        if let Some(bad) = ids.iter().find(|i| !known(**i)) {
            return Err(err(format!(
                "success: unknown object id {bad} (have 1..{})",
                t.objects.len()
            )));
        }
        for (i, st) in t.steps.iter().enumerate() {
            let refs = st.references();
            if !known(st.pick) || refs.iter().any(|r| !known(*r) || *r == st.pick) {
                return Err(err(format!(
                    "steps[{i}]: pick {} and its placement {refs:?} must name different objects 1..{}",
                    st.pick,
                    t.objects.len()
                )));
            }
            if matches!(&st.place, Placement::Onto { onto, .. } if onto.is_empty()) {
                return Err(err(format!("steps[{i}]: place.onto is empty")));
            }
            if matches!(st.place, Placement::Lift { .. })
                && t.objects[st.pick as usize - 1].handles.len() != 2
            {
                return Err(err(format!(
                    "steps[{i}]: a bimanual lift needs two handles on object {}",
                    st.pick
                )));
            }
            if t.objects[st.pick as usize - 1].grasp.is_none() {
                return Err(err(format!("steps[{i}]: object {} has no grasp", st.pick)));
            }
        }
        Ok(t)
    }

    /// `world_from_obj` of every object at `layout`: on the table, or, for an
    /// object that `rests_on` another, centred on that object's top.
    pub fn world_poses(&self, layout: &[TablePose]) -> Vec<Isometry3<f64>> {
        let mut poses: Vec<Isometry3<f64>> = layout.iter().map(TablePose::world_from_obj).collect();
        for (i, o) in self.objects.iter().enumerate() {
            if let Some(j) = o.rests_on {
                let s = poses[j as usize - 1].translation.vector;
                let top = s.z + self.objects[j as usize - 1].height();
                let yaw = if o.screwed {
                    yaw_of(&poses[j as usize - 1])
                } else {
                    layout[i].yaw
                };
                poses[i] = iso_from_xyz_rpy([s.x, s.y, top], [0.0, 0.0, yaw]);
            }
        }
        poses
    }

    /// The task's bodies at `layout` (one pose per object, id order).
    pub fn bodies(&self, layout: &[TablePose]) -> Vec<Body> {
        self.objects
            .iter()
            .zip(self.world_poses(layout))
            .map(|(o, p)| Body {
                name: o.name.clone(),
                role: BodyRole::Object { id: o.id },
                mesh: o.mesh(),
                rgb: o.colour,
                world_from_body: p,
            })
            .collect()
    }

    /// The default layout.
    pub fn default_layout(&self) -> Vec<TablePose> {
        self.objects.iter().map(|o| o.layout).collect()
    }

    /// A random valid layout: each object uniformly in its region, footprints
    /// at least 2 cm apart; seeded.
    pub fn sample_layout(&self, seed: u64) -> Result<Vec<TablePose>, TaskError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let radii: Vec<f64> = self.objects.iter().map(|o| o.footprint_radius()).collect();
        let tries = 1000;
        for _ in 0..tries {
            let layout: Vec<TablePose> = self
                .objects
                .iter()
                .map(|o| {
                    let r = &o.region;
                    let pick = |rng: &mut ChaCha8Rng, a: [f64; 2]| {
                        if a[1] > a[0] {
                            rng.random_range(a[0]..=a[1])
                        } else {
                            a[0]
                        }
                    };
                    TablePose {
                        x: pick(&mut rng, r.x),
                        y: pick(&mut rng, r.y),
                        yaw: pick(&mut rng, r.yaw),
                    }
                })
                .collect();
            if self.clear_of(&layout, &radii) {
                return Ok(layout);
            }
        }
        Err(TaskError::NoLayout {
            task: self.name.clone(),
            tries,
        })
    }

    /// Whether `layout` (one pose per object) keeps the footprints of the
    /// objects standing on the table at least 2 cm apart: each footprint is
    /// its object's bounding rectangle ([`ObjectSpec::footprint_box`]) turned
    /// by its yaw, and two are apart when one of the four edge directions
    /// separates their projections by more than 2 cm (a gap along a
    /// direction never exceeds the distance, so this never passes a pair
    /// closer than 2 cm). The evaluation grid places objects by it;
    /// [`Self::sample_layout`] draws layouts with the wider bounding
    /// circles, which leaves the expert's fingers room on every side.
    pub fn layout_is_clear(&self, layout: &[TablePose]) -> bool {
        if layout.len() != self.objects.len() {
            return false;
        }
        let on_table: Vec<usize> = (0..layout.len())
            .filter(|i| self.objects[*i].rests_on.is_none())
            .collect();
        let corners: Vec<[[f64; 2]; 4]> = (0..layout.len())
            .map(|i| {
                let (lo, hi) = self.objects[i].footprint_box();
                let (sn, cs) = layout[i].yaw.sin_cos();
                [
                    [lo[0], lo[1]],
                    [hi[0], lo[1]],
                    [hi[0], hi[1]],
                    [lo[0], hi[1]],
                ]
                .map(|[x, y]| [layout[i].x + cs * x - sn * y, layout[i].y + sn * x + cs * y])
            })
            .collect();
        let apart = |a: usize, b: usize| {
            [layout[a].yaw, layout[b].yaw].iter().any(|yaw| {
                let (sn, cs) = yaw.sin_cos();
                [[cs, sn], [-sn, cs]].iter().any(|axis| {
                    let span = |k: usize| {
                        corners[k]
                            .iter()
                            .map(|p| p[0] * axis[0] + p[1] * axis[1])
                            .fold([f64::INFINITY, f64::NEG_INFINITY], |m, v| {
                                [m[0].min(v), m[1].max(v)]
                            })
                    };
                    let (sa, sb) = (span(a), span(b));
                    sb[0] - sa[1] > FOOTPRINT_GAP_M || sa[0] - sb[1] > FOOTPRINT_GAP_M
                })
            })
        };
        on_table
            .iter()
            .enumerate()
            .all(|(k, &a)| on_table[k + 1..].iter().all(|&b| apart(a, b)))
    }

    /// The placements of the closed-loop evaluation (`r2rgen eval policy`):
    /// every object at the centre of cell `(gx, gy)` of a `grid × grid`
    /// division of its own region (all objects in the same cell index),
    /// at the centre of rotation cell `r` of `rotations` divisions of its
    /// yaw range; placements whose footprints are not
    /// [clear](Self::layout_is_clear) are left out and counted (second value).
    pub fn eval_grid(&self, grid: usize, rotations: usize) -> (Vec<GridLayout>, usize) {
        let cell = |range: [f64; 2], i: usize, n: usize| {
            if range[1] > range[0] {
                range[0] + (i as f64 + 0.5) / n as f64 * (range[1] - range[0])
            } else {
                range[0]
            }
        };
        let mut out = Vec::new();
        let mut overlapping = 0;
        for gx in 0..grid {
            for gy in 0..grid {
                for r in 0..rotations {
                    let layout: Vec<TablePose> = self
                        .objects
                        .iter()
                        .map(|o| TablePose {
                            x: cell(o.region.x, gx, grid),
                            y: cell(o.region.y, gy, grid),
                            yaw: cell(o.region.yaw, r, rotations),
                        })
                        .collect();
                    if self.layout_is_clear(&layout) {
                        out.push(GridLayout {
                            cell: (gx, gy),
                            rotation: r,
                            layout,
                        });
                    } else {
                        overlapping += 1;
                    }
                }
            }
        }
        (out, overlapping)
    }

    /// The bounding circles of `layout`'s objects on the table at least
    /// [`FOOTPRINT_GAP_M`] apart ([`Self::sample_layout`]'s test).
    fn clear_of(&self, layout: &[TablePose], radii: &[f64]) -> bool {
        let on_table = |i: usize| self.objects[i].rests_on.is_none();
        (0..layout.len()).filter(|i| on_table(*i)).all(|i| {
            (i + 1..layout.len()).filter(|j| on_table(*j)).all(|j| {
                (layout[i].x - layout[j].x).hypot(layout[i].y - layout[j].y)
                    > radii[i] + radii[j] + FOOTPRINT_GAP_M
            })
        })
    }

    /// Whether the task is solved with the objects at `world_from_obj` (id order).
    pub fn succeeded(&self, world_from_obj: &[Isometry3<f64>]) -> bool {
        self.holds(&self.success, world_from_obj)
    }

    /// The hook of `rack` that object `object`'s handle hangs on (its handle
    /// within 1.5 cm of the hook's hanging point, 2 cm in from the tip), if any.
    pub fn hook_of(
        &self,
        object: u32,
        rack: u32,
        world_from_obj: &[Isometry3<f64>],
    ) -> Option<usize> {
        let handle = self.objects[object as usize - 1].handle?;
        let h = world_from_obj[object as usize - 1] * nalgebra::Point3::from(handle);
        let r = &world_from_obj[rack as usize - 1];
        self.objects[rack as usize - 1]
            .hooks
            .iter()
            .position(|tip| {
                let hang = r * nalgebra::Point3::new(tip[0] + 0.02, tip[1], tip[2]);
                (hang - h).norm() <= 0.015
            })
    }

    /// Whether predicate `p` holds with the objects at `world_from_obj`.
    pub fn holds(&self, p: &Success, world_from_obj: &[Isometry3<f64>]) -> bool {
        let pose = |id: u32| &world_from_obj[id as usize - 1];
        let spec = |id: u32| &self.objects[id as usize - 1];
        let tilt = |o: &Isometry3<f64>| {
            (o.rotation * Vector3::z())
                .z
                .clamp(-1.0, 1.0)
                .acos()
                .to_degrees()
        };
        let on = |upper: u32, lower: u32, tol: f64, max_tilt: f64| {
            let (o, s) = (pose(upper), pose(lower));
            let d = o.translation.vector - s.translation.vector;
            let support_top = s.translation.z + spec(lower).height();
            d.xy().norm() <= tol
                && (o.translation.z - support_top).abs() < 0.005
                && tilt(o) <= max_tilt
        };
        match p {
            Success::UprightOn {
                object,
                support,
                tolerance_m,
                max_tilt_deg,
            } => on(*object, *support, *tolerance_m, *max_tilt_deg),
            Success::Stacked {
                objects,
                tolerance_m,
                max_tilt_deg,
            } => objects
                .windows(2)
                .all(|w| on(w[1], w[0], *tolerance_m, *max_tilt_deg)),
            Success::RestingOnAll {
                object,
                supports,
                max_tilt_deg,
            } => {
                let o = pose(*object);
                let (lo, hi) = spec(*object).footprint_box();
                tilt(o) <= *max_tilt_deg
                    && supports.iter().all(|sid| {
                        let s = pose(*sid);
                        let top = s.translation.z + spec(*sid).height();
                        let c = o.inverse() * nalgebra::Point3::from(s.translation.vector);
                        (o.translation.z - top).abs() < 0.005
                            && c.x >= lo[0]
                            && c.x <= hi[0]
                            && c.y >= lo[1]
                            && c.y <= hi[1]
                    })
            }
            Success::Inside { object, container } => {
                let (o, c) = (pose(*object), pose(*container));
                let Some(inside) = spec(*container).container() else {
                    return false;
                };
                let local = c.inverse() * nalgebra::Point3::from(o.translation.vector);
                inside.fits([local.x, local.y], spec(*object).footprint_radius())
                    && (local.z - inside.floor).abs() < 0.005
            }
            Success::Turned {
                object,
                reference,
                min_deg,
            } => {
                let rel = pose(*reference).rotation.inverse() * pose(*object).rotation;
                let x = rel * Vector3::x();
                x.y.atan2(x.x).abs().to_degrees() >= *min_deg && tilt(pose(*object)) < 1.0
            }
            Success::Lifted {
                object,
                min_height,
                max_tilt_deg,
            } => pose(*object).translation.z >= *min_height && tilt(pose(*object)) <= *max_tilt_deg,
            Success::Hung { objects, rack } => {
                let mut used = Vec::new();
                objects
                    .iter()
                    .all(|o| match self.hook_of(*o, *rack, world_from_obj) {
                        Some(h) if !used.contains(&h) => {
                            used.push(h);
                            true
                        }
                        _ => false,
                    })
            }
            Success::All { all } => all.iter().all(|q| self.holds(q, world_from_obj)),
        }
    }
}
