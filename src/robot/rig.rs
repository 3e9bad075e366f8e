//! Rigs: one or two arms (with grippers) and cameras on a mobile base,
//! described by `rig.toml` next to the arms' URDFs.
//!
//! Frames: `mobile_base` is the rig's frame on the floor (x forward, z up,
//! origin on the floor under the base centre); each arm's `base` is the
//! first link of its chain (for a dual rig `left_base`, `right_base`);
//! `ee` is the chain's tip, the gripper's tool centre point.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Translation3, Vector3};
use serde::Deserialize;

use super::{Chain, DlsIk, DlsParams, IkSolver, RobotError, RobotModel, UrAnalyticIk, UrDhParams};
use crate::camera::{CameraMount, CameraProfile};
use crate::geom::{iso_from_xyz_rpy, look_at};

/// Built-in robot descriptions, compiled into the binary: path → text.
const FILES: &[(&str, &str)] = &[
    (
        "robots/ur5e/rig.toml",
        include_str!("../../robots/ur5e/rig.toml"),
    ),
    (
        "robots/ur5e/ur5e_wsg50.urdf",
        include_str!("../../robots/ur5e/ur5e_wsg50.urdf"),
    ),
    (
        "robots/ur5e/mobile_base.urdf",
        include_str!("../../robots/ur5e/mobile_base.urdf"),
    ),
    (
        "robots/piper/rig.toml",
        include_str!("../../robots/piper/rig.toml"),
    ),
    (
        "robots/piper/piper.urdf",
        include_str!("../../robots/piper/piper.urdf"),
    ),
    (
        "robots/dual_piper/rig.toml",
        include_str!("../../robots/dual_piper/rig.toml"),
    ),
    (
        "robots/dual_piper/mobile_base.urdf",
        include_str!("../../robots/dual_piper/mobile_base.urdf"),
    ),
];

/// Names of the built-in rigs (`robots/NAME/rig.toml`).
pub fn builtin_rig_names() -> impl Iterator<Item = &'static str> {
    FILES
        .iter()
        .filter_map(|(p, _)| p.strip_prefix("robots/")?.strip_suffix("/rig.toml"))
}

/// A rig by built-in name (`ur5e`, `piper`, `dual_piper`) or by the path
/// of a `rig.toml` (URDFs, profiles and relative meshes next to it;
/// `package://` meshes through `search_path`).
pub fn load_rig(spec: &str, search_path: &[PathBuf]) -> Result<Rig, RobotError> {
    if builtin_rig_names().any(|n| n == spec) {
        return builtin_rig(spec);
    }
    let path = Path::new(spec);
    if !path.is_file() {
        return Err(RobotError::Description {
            path: path.into(),
            what: format!(
                "neither a built-in rig ({}) nor a rig.toml file",
                builtin_rig_names().collect::<Vec<_>>().join(", ")
            ),
        });
    }
    Rig::load(path, search_path)
}

/// A built-in rig by name (`ur5e`, `piper`, `dual_piper`).
pub fn builtin_rig(name: &str) -> Result<Rig, RobotError> {
    let path = PathBuf::from(format!("robots/{name}/rig.toml"));
    if !FILES.iter().any(|(p, _)| Path::new(p) == path) {
        return Err(RobotError::UnknownName {
            kind: "built-in robot",
            name: name.into(),
            known: builtin_rig_names().collect::<Vec<_>>().join(", "),
        });
    }
    let mut rig = Rig::load_with(&path, &[], &|p: &Path| {
        builtin_file(p)
            .map(str::to_string)
            .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::NotFound, "not a built-in file"))
    })?;
    rig.builtin = true;
    Ok(rig)
}

/// The text of a built-in rig's file (`robots/NAME/…`, `..` resolved).
pub(crate) fn builtin_file(p: &Path) -> Option<&'static str> {
    let norm = normalize(p);
    FILES
        .iter()
        .find(|(f, _)| Path::new(f) == norm)
        .map(|(_, t)| *t)
}

fn normalize(p: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            std::path::Component::ParentDir => {
                out.pop();
            }
            std::path::Component::CurDir => {}
            other => out.push(other),
        }
    }
    out
}

/// How an arm's IK is solved.
#[derive(Debug, Clone)]
pub enum IkConfig {
    /// Closed-form UR solver.
    UrAnalytic {
        /// DH table.
        dh: UrDhParams,
        /// `base_from_dh0`.
        base_from_dh0: Isometry3<f64>,
    },
    /// Damped least squares.
    Dls(DlsParams),
}

/// A parallel gripper driven by one joint (the other finger mimics it).
#[derive(Debug, Clone)]
pub struct Gripper {
    /// Index of the driving joint variable in the arm model's joint vector.
    pub variable: usize,
    /// Joint value per metre of opening width.
    pub joint_per_width: f64,
    /// Widest opening (metres).
    pub max_width: f64,
    /// True when the gripper is the same under a half turn about its
    /// approach axis (the TCP's z axis), as a parallel-jaw gripper with
    /// mirror-image fingers is: a grasp and its half-turned twin are then
    /// the same grasp, and augmentation may pick the one that turns the
    /// wrist less (rig.toml `half_turn_symmetric`, default false).
    pub half_turn_symmetric: bool,
}

/// One arm of a rig.
#[derive(Debug, Clone)]
pub struct Arm {
    /// Arm name (`arm`, `left`, `right`).
    pub name: String,
    /// The arm's URDF model (arm + gripper).
    pub model: RobotModel,
    /// The IK chain, `base` → `ee` (TCP).
    pub chain: Chain,
    /// IK method.
    pub ik: IkConfig,
    /// Gripper, if any.
    pub gripper: Option<Gripper>,
    /// `mobile_base_from_base` with the lift at 0.
    pub mobile_base_from_base: Isometry3<f64>,
    /// True when the arm rides on the lift (height-adjustable table or lift column).
    pub on_lift: bool,
    /// Neutral joint configuration (IK seed when nothing better is known), chain order.
    pub home: Vec<f64>,
}

impl Arm {
    /// `base_from_ee` at the home joints (the rig validated their count).
    pub fn home_base_from_ee(&self) -> Isometry3<f64> {
        self.chain.fk_unchecked(&self.home)
    }

    /// A solver for this arm's chain.
    pub fn ik_solver(&self) -> Result<Box<dyn IkSolver + Send + Sync>, RobotError> {
        Ok(match &self.ik {
            IkConfig::UrAnalytic { dh, base_from_dh0 } => {
                Box::new(UrAnalyticIk::new(self.chain.clone(), *dh, *base_from_dh0)?)
            }
            IkConfig::Dls(p) => Box::new(DlsIk::new(self.chain.clone(), *p)),
        })
    }

    /// The arm model's full joint vector from chain joints `q` and gripper
    /// `width` (metres, checked against `[0, max_width]`).
    pub fn model_q(&self, q: &[f64], width: f64) -> Result<Vec<f64>, RobotError> {
        if q.len() != self.chain.dof() {
            return Err(RobotError::JointCount {
                what: "arm joint vector",
                expected: self.chain.dof(),
                got: q.len(),
            });
        }
        self.chain.check_limits(q, 1e-9)?;
        let mut full = vec![0.0; self.model.dof()];
        for (j, v) in self.chain.joints.iter().zip(q) {
            full[j.model_variable] = *v;
        }
        if let Some(g) = &self.gripper {
            if !(width.is_finite() && width >= 0.0 && width <= g.max_width + 1e-9) {
                return Err(RobotError::InvalidArgument {
                    name: "gripper width",
                    why: format!("{width} m is outside [0, {}] m", g.max_width),
                });
            }
            full[g.variable] = width * g.joint_per_width;
        }
        Ok(full)
    }
}

/// A camera of a rig.
#[derive(Debug, Clone)]
pub struct MountedCamera {
    /// Camera name.
    pub name: String,
    /// Camera profile (intrinsics and range).
    pub profile: CameraProfile,
    /// Where it is mounted. For an exterior camera, relative to the mobile base.
    pub attach: CameraAttach,
}

/// What a camera is fixed to.
#[derive(Debug, Clone)]
pub enum CameraAttach {
    /// The mobile base: `mobile_base_from_cam` (lift at 0), moving with the lift when `on_lift`.
    Base {
        /// Optical frame in the mobile base frame.
        mobile_base_from_cam: Isometry3<f64>,
        /// Rides the lift.
        on_lift: bool,
    },
    /// An arm's end-effector.
    Wrist {
        /// Arm index in [`Rig::arms`].
        arm: usize,
        /// Optical frame in the TCP frame.
        ee_from_cam: Isometry3<f64>,
    },
}

/// A robot rig: arms and cameras on a mobile base, from `rig.toml`.
#[derive(Debug, Clone)]
pub struct Rig {
    /// Rig name.
    pub name: String,
    /// The rig file.
    pub source: PathBuf,
    /// Geometry of the mobile base and fixtures (table, lift column), root `mobile_base`.
    pub base_model: Option<RobotModel>,
    /// Arms.
    pub arms: Vec<Arm>,
    /// Cameras.
    pub cameras: Vec<MountedCamera>,
    /// Lift travel `(min, max)` in metres along the mobile base's z and its default position.
    pub lift: Option<(f64, f64, f64)>,
    /// Directories searched for `package://` meshes of its URDFs.
    pub search_path: Vec<PathBuf>,
    /// True for a rig compiled into the binary ([`builtin_rig`]): a bundle
    /// names it; any other rig a bundle copies ([`Rig::snapshot`]).
    pub builtin: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RigFile {
    name: String,
    #[serde(default)]
    #[allow(dead_code)]
    description: String,
    base_urdf: Option<String>,
    lift: Option<LiftFile>,
    arms: Vec<ArmFile>,
    #[serde(default)]
    cameras: Vec<CameraFile>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LiftFile {
    range: [f64; 2],
    default: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PoseFile {
    xyz: [f64; 3],
    rpy: Option<[f64; 3]>,
    look_at: Option<[f64; 3]>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ArmFile {
    name: String,
    urdf: String,
    base_link: String,
    tip_link: String,
    mount: PoseFile,
    #[serde(default)]
    on_lift: bool,
    home: Option<Vec<f64>>,
    ik: IkFile,
    gripper: Option<GripperFile>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
enum IkFile {
    UrAnalytic {
        dh: UrDhParams,
        base_from_dh0_rpy: [f64; 3],
    },
    Dls {
        #[serde(default)]
        params: DlsParams,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GripperFile {
    joint: String,
    joint_per_width: f64,
    max_width: f64,
    #[serde(default)]
    half_turn_symmetric: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    name: String,
    profile: String,
    /// "base" or "wrist:ARM".
    attach: String,
    #[serde(default)]
    on_lift: bool,
    pose: PoseFile,
    /// This mount's shrink rectangle, replacing the profile's.
    shrink: Option<crate::camera::PixelRect>,
}

impl PoseFile {
    fn iso(&self, what: &str) -> Result<Isometry3<f64>, String> {
        match (self.rpy, self.look_at) {
            (Some(rpy), None) => Ok(iso_from_xyz_rpy(self.xyz, rpy)),
            (None, Some(t)) => look_at(Vector3::from(self.xyz), Vector3::from(t), Vector3::z())
                .map_err(|e| format!("{what}: look_at: {e}")),
            _ => Err(format!("{what}: give exactly one of rpy or look_at")),
        }
    }
}

impl Rig {
    /// Loads `rig.toml` and the URDFs it names (paths relative to it);
    /// meshes resolve through `search_path`.
    pub fn load(path: &Path, search_path: &[PathBuf]) -> Result<Self, RobotError> {
        Self::load_with(path, search_path, &|p: &Path| crate::fsutil::read_text(p))
    }

    /// [`Rig::load`] reading every file (rig.toml, URDFs, camera profiles)
    /// through `read`.
    pub(crate) fn load_with(
        path: &Path,
        search_path: &[PathBuf],
        read: &dyn Fn(&Path) -> std::io::Result<String>,
    ) -> Result<Self, RobotError> {
        let err = |what: String| RobotError::Description {
            path: path.into(),
            what,
        };
        let text = read(path).map_err(|source| RobotError::Io {
            path: path.into(),
            error: source,
        })?;
        let f: RigFile = toml::from_str(&text).map_err(|e| err(e.to_string()))?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        let load_urdf = |rel: &str| -> Result<RobotModel, RobotError> {
            let p = dir.join(rel);
            let t = read(&p).map_err(|source| RobotError::Io {
                path: p.clone(),
                error: source,
            })?;
            RobotModel::from_urdf_str(&t, &p)
        };
        let base_model = f.base_urdf.as_deref().map(load_urdf).transpose()?;
        let lift = match &f.lift {
            Some(l) => {
                if !(l.range[0] <= l.default && l.default <= l.range[1]) {
                    return Err(err(format!(
                        "field lift: default {} is outside range {:?}",
                        l.default, l.range
                    )));
                }
                Some((l.range[0], l.range[1], l.default))
            }
            None => None,
        };
        let mut arms: Vec<Arm> = Vec::new();
        for a in &f.arms {
            let aerr = |what: String| err(format!("arm {}: {what}", a.name));
            let model = load_urdf(&a.urdf)?;
            let chain = model
                .chain(&a.base_link, &a.tip_link)
                .map_err(|e| aerr(e.to_string()))?;
            let ik = match &a.ik {
                IkFile::UrAnalytic {
                    dh,
                    base_from_dh0_rpy,
                } => IkConfig::UrAnalytic {
                    dh: *dh,
                    base_from_dh0: iso_from_xyz_rpy([0.0; 3], *base_from_dh0_rpy),
                },
                IkFile::Dls { params } => {
                    params.check().map_err(|w| aerr(format!("ik.params.{w}")))?;
                    IkConfig::Dls(*params)
                }
            };
            let gripper = match &a.gripper {
                Some(g) => {
                    let ji = model
                        .joint_index(&g.joint)
                        .map_err(|e| aerr(format!("gripper: {e}")))?;
                    let variable = model.joints[ji].variable.ok_or_else(|| {
                        aerr(format!("gripper joint {} is not actuated", g.joint))
                    })?;
                    if !(g.max_width > 0.0
                        && g.joint_per_width.is_finite()
                        && g.joint_per_width != 0.0)
                    {
                        return Err(aerr(
                            "gripper: need max_width > 0 and joint_per_width != 0".into(),
                        ));
                    }
                    Some(Gripper {
                        variable,
                        joint_per_width: g.joint_per_width,
                        max_width: g.max_width,
                        half_turn_symmetric: g.half_turn_symmetric,
                    })
                }
                None => None,
            };
            let home = a.home.clone().unwrap_or_else(|| vec![0.0; chain.dof()]);
            if home.len() != chain.dof() {
                return Err(aerr(format!(
                    "home has {} values, chain has {} joints",
                    home.len(),
                    chain.dof()
                )));
            }
            chain
                .check_limits(&home, 1e-9)
                .map_err(|e| aerr(format!("home: {e}")))?;
            let mount = a.mount.iso("mount").map_err(&aerr)?;
            let arm = Arm {
                name: a.name.clone(),
                model,
                chain,
                ik,
                gripper,
                mobile_base_from_base: mount,
                on_lift: a.on_lift,
                home,
            };
            arm.ik_solver().map_err(|e| aerr(e.to_string()))?;
            arms.push(arm);
        }
        if arms.is_empty() {
            return Err(err("a rig needs at least one [[arms]] entry".into()));
        }
        let mut cameras = Vec::new();
        for c in &f.cameras {
            let cerr = |what: String| err(format!("camera {}: {what}", c.name));
            let mut profile = match crate::camera::builtin_profile(&c.profile) {
                Ok(p) => p,
                Err(_) => {
                    let p = dir.join(&c.profile);
                    let text =
                        read(&p).map_err(|e| cerr(format!("profile: {}: {e}", p.display())))?;
                    CameraProfile::from_toml_str(&text, &p)
                        .map_err(|e| cerr(format!("profile: {e}")))?
                }
            };
            if let Some(rect) = c.shrink {
                // the mount's crop replaces the profile's, for generation
                // and live frames alike (both read the mounted profile)
                let mut processing = profile.processing();
                processing.shrink = Some(rect);
                processing
                    .validate(&profile.intrinsics)
                    .map_err(|e| cerr(format!("shrink: {e}")))?;
                profile.processing = Some(processing);
            }
            let pose = c.pose.iso("pose").map_err(&cerr)?;
            let attach = if c.attach == "base" {
                CameraAttach::Base {
                    mobile_base_from_cam: pose,
                    on_lift: c.on_lift,
                }
            } else if let Some(arm_name) = c.attach.strip_prefix("wrist:") {
                let arm = arms
                    .iter()
                    .position(|a| a.name == arm_name)
                    .ok_or_else(|| cerr(format!("attach: no arm named '{arm_name}'")))?;
                CameraAttach::Wrist {
                    arm,
                    ee_from_cam: pose,
                }
            } else {
                return Err(cerr(format!(
                    "attach must be 'base' or 'wrist:ARM', got '{}'",
                    c.attach
                )));
            };
            cameras.push(MountedCamera {
                name: c.name.clone(),
                profile,
                attach,
            });
        }
        Ok(Self {
            name: f.name,
            source: path.into(),
            base_model,
            arms,
            cameras,
            lift,
            search_path: search_path.to_vec(),
            builtin: false,
        })
    }

    /// The lift position to use: `lift` if given (checked against the range), else the default (0 without a lift).
    pub fn lift_position(&self, lift: Option<f64>) -> Result<f64, RobotError> {
        match (self.lift, lift) {
            (None, None) => Ok(0.0),
            (None, Some(_)) => Err(RobotError::InvalidArgument {
                name: "lift",
                why: format!("rig {} has no lift", self.name),
            }),
            (Some((_, _, d)), None) => Ok(d),
            (Some((lo, hi, _)), Some(v)) if v >= lo && v <= hi && v.is_finite() => Ok(v),
            (Some((lo, hi, _)), Some(v)) => Err(RobotError::InvalidArgument {
                name: "lift",
                why: format!("{v} m is outside [{lo}, {hi}] m"),
            }),
        }
    }

    /// The base model's joint vector at lift position `lift` (the joint
    /// named `lift` takes it, any other base joint is 0); empty without a base model.
    pub fn base_joints(&self, lift: f64) -> Vec<f64> {
        self.base_model
            .as_ref()
            .map(|b| {
                b.variable_names()
                    .iter()
                    .map(|n| if *n == "lift" { lift } else { 0.0 })
                    .collect()
            })
            .unwrap_or_default()
    }

    /// Index of a camera by name (the error lists the rig's cameras).
    pub fn camera_index(&self, name: &str) -> Result<usize, RobotError> {
        self.cameras
            .iter()
            .position(|c| c.name == name)
            .ok_or_else(|| RobotError::UnknownName {
                kind: "camera",
                name: name.into(),
                known: self
                    .cameras
                    .iter()
                    .map(|c| c.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// Index of an arm by name.
    pub fn arm_index(&self, name: &str) -> Result<usize, RobotError> {
        self.arms
            .iter()
            .position(|a| a.name == name)
            .ok_or_else(|| RobotError::UnknownName {
                kind: "arm",
                name: name.into(),
                known: self
                    .arms
                    .iter()
                    .map(|a| a.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// `mobile_base_from_base` of arm `arm` at lift position `lift` (metres).
    pub fn mobile_base_from_arm_base(&self, arm: usize, lift: f64) -> Isometry3<f64> {
        let a = &self.arms[arm];
        if a.on_lift {
            Translation3::new(0.0, 0.0, lift) * a.mobile_base_from_base
        } else {
            a.mobile_base_from_base
        }
    }

    /// `mobile_base_from_cam` of a base-mounted camera at lift position
    /// `lift`; `None` for a wrist camera.
    pub fn mobile_base_from_cam(&self, cam: usize, lift: f64) -> Option<Isometry3<f64>> {
        match &self.cameras[cam].attach {
            CameraAttach::Base {
                mobile_base_from_cam,
                on_lift,
            } => Some(if *on_lift {
                Translation3::new(0.0, 0.0, lift) * mobile_base_from_cam
            } else {
                *mobile_base_from_cam
            }),
            CameraAttach::Wrist { .. } => None,
        }
    }

    /// The mount of camera `cam` as seen by arm `arm` at lift position `lift`:
    /// exterior `base_from_cam` (base = that arm's base) or wrist `ee_from_cam`.
    pub fn camera_mount(&self, cam: usize, arm: usize, lift: f64) -> CameraMount {
        match &self.cameras[cam].attach {
            CameraAttach::Wrist { ee_from_cam, .. } => CameraMount::Wrist {
                ee_from_cam: *ee_from_cam,
            },
            CameraAttach::Base { .. } => {
                let mb_from_cam = self
                    .mobile_base_from_cam(cam, lift)
                    .unwrap_or_else(Isometry3::identity);
                CameraMount::Exterior {
                    base_from_cam: self.mobile_base_from_arm_base(arm, lift).inverse()
                        * mb_from_cam,
                }
            }
        }
    }
}
