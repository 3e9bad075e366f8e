//! `r2rgen robot`: kinematics and arm clouds of a rig or a bare URDF.

use std::path::PathBuf;

use anyhow::{Context, anyhow, bail};
use clap::{Args, Subcommand};
use nalgebra::Isometry3;
use r2rgen::geom::{PlyFormat, PointCloud, iso_from_xyz_rpy, rpy_from_rotation, write_ply};
use r2rgen::robot::{
    Arm, ArmCloudSampler, Chain, DlsParams, IkConfig, IkError, IkSolver, Rig, RobotModel,
    UrAnalyticIk, builtin_rig, builtin_rig_names,
};
use serde::Serialize;

use super::{print_json, user};

#[derive(Subcommand)]
pub enum RobotCmd {
    /// Describe a robot: arms, joints with limits, cameras (JSON).
    Info(RobotArgs),
    /// Forward kinematics: base_from_ee of an arm (and every link with --links), JSON.
    Fk(FkArgs),
    /// Inverse kinematics of a base_from_ee pose (JSON; exit 1 when unreachable).
    Ik(IkArgs),
    /// Sample the arm point cloud at given joints and write it as PLY.
    Cloud(CloudArgs),
    /// Write a rig's files (rig.toml, URDFs, meshes, camera profiles) into a
    /// new directory: a built-in rig to start your own from, or a rig file
    /// made self-contained.
    Export(ExportArgs),
}

#[derive(Args)]
pub struct ExportArgs {
    /// Built-in rig (ur5e, piper, dual_piper) or a rig.toml.
    #[arg(long, default_value = "ur5e")]
    robot: String,
    /// Directory to write (must not exist).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args, Clone)]
pub struct RobotArgs {
    /// Built-in rig (ur5e, piper, dual_piper), a rig.toml, or any URDF file.
    #[arg(long, default_value = "ur5e")]
    robot: String,
    /// Arm of the rig (default: the first; dual_piper has left and right).
    #[arg(long)]
    arm: Option<String>,
    /// For a bare URDF: chain base link (default: the root).
    #[arg(long)]
    base_link: Option<String>,
    /// For a bare URDF: chain tip link (default: the deepest link).
    #[arg(long)]
    tip_link: Option<String>,
    /// Directory searched for package:// meshes (repeatable; ROS_PACKAGE_PATH is appended).
    #[arg(long = "package-path")]
    package_path: Vec<PathBuf>,
}

#[derive(Args)]
pub struct FkArgs {
    #[command(flatten)]
    robot: RobotArgs,
    /// Arm joints, comma-separated radians (base to tip).
    #[arg(long, allow_hyphen_values = true)]
    joints: String,
    /// Also print root_from_link of every link of the arm's URDF.
    #[arg(long)]
    links: bool,
    /// Gripper opening (metres) for --links.
    #[arg(long, default_value_t = 0.0)]
    width: f64,
}

#[derive(Args)]
pub struct IkArgs {
    #[command(flatten)]
    robot: RobotArgs,
    /// Target base_from_ee as "x,y,z,roll,pitch,yaw" (metres, radians, URDF rpy).
    #[arg(long, allow_hyphen_values = true)]
    pose: String,
    /// Seed joints (default: the rig's home configuration).
    #[arg(long, allow_hyphen_values = true)]
    seed: Option<String>,
    /// Print every closed-form solution (UR arms only), not just the one nearest the seed.
    #[arg(long)]
    all: bool,
}

#[derive(Args)]
pub struct CloudArgs {
    #[command(flatten)]
    robot: RobotArgs,
    /// Joints of one arm, comma-separated radians; repeat once per arm for a dual rig (rig order). Default: home.
    #[arg(long, allow_hyphen_values = true)]
    joints: Vec<String>,
    /// Gripper opening in metres; repeat per arm (default 0.04).
    #[arg(long)]
    width: Vec<f64>,
    /// Surface density, points per square metre.
    #[arg(long, default_value_t = 20000.0)]
    density: f64,
    /// Sampling seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Lift position in metres (rigs with a lift; default: the rig's default).
    #[arg(long, allow_hyphen_values = true)]
    lift: Option<f64>,
    /// Include the mobile base geometry (rigs only).
    #[arg(long)]
    with_base: bool,
    /// Output PLY path.
    #[arg(long, default_value = "arm_cloud.ply")]
    out: PathBuf,
    /// Write ASCII PLY instead of binary.
    #[arg(long)]
    ascii: bool,
}

/// The robot a command works on: a rig arm or a bare URDF chain.
pub struct Target {
    rig: Option<Rig>,
    arm_index: usize,
    arm: Arm,
    search_path: Vec<PathBuf>,
}

pub fn search_path(args: &RobotArgs) -> Vec<PathBuf> {
    let mut p = args.package_path.clone();
    if let Ok(env) = std::env::var("ROS_PACKAGE_PATH") {
        p.extend(std::env::split_paths(&env));
    }
    p
}

pub fn load_target(args: &RobotArgs) -> anyhow::Result<Target> {
    let search_path = search_path(args);
    let r = &args.robot;
    let rig = if builtin_rig_names().any(|n| n == r) {
        Some(builtin_rig(r).map_err(user)?)
    } else if r.ends_with(".toml") {
        Some(Rig::load(&PathBuf::from(r), &search_path).map_err(user)?)
    } else if r.ends_with(".urdf") {
        None
    } else {
        return Err(user(anyhow!(
            "--robot '{r}': not a built-in rig ({}), a rig .toml or a .urdf file",
            builtin_rig_names().collect::<Vec<_>>().join(", ")
        )));
    };
    match rig {
        Some(rig) => {
            if args.base_link.is_some() || args.tip_link.is_some() {
                return Err(user(anyhow!(
                    "--base-link/--tip-link apply to bare URDFs; a rig names its chains"
                )));
            }
            let arm_index = match &args.arm {
                Some(a) => rig.arm_index(a).map_err(user)?,
                None => 0,
            };
            let arm = rig.arms[arm_index].clone();
            Ok(Target {
                rig: Some(rig),
                arm_index,
                arm,
                search_path,
            })
        }
        None => {
            let path = PathBuf::from(r);
            let model = RobotModel::load(&path).map_err(user)?;
            let base = args
                .base_link
                .clone()
                .unwrap_or_else(|| model.links[0].name.clone());
            let tip = match &args.tip_link {
                Some(t) => t.clone(),
                None => deepest_link(&model),
            };
            let chain = model.chain(&base, &tip).map_err(user)?;
            let home = chain
                .joints
                .iter()
                .map(|j| 0.0f64.clamp(j.lower, j.upper))
                .collect();
            let arm = Arm {
                name: model.name.clone(),
                model,
                chain,
                ik: IkConfig::Dls(DlsParams::default()),
                gripper: None,
                mobile_base_from_base: Isometry3::identity(),
                on_lift: false,
                home,
            };
            Ok(Target {
                rig: None,
                arm_index: 0,
                arm,
                search_path,
            })
        }
    }
}

pub fn deepest_link(model: &RobotModel) -> String {
    let depth = |mut l: usize| {
        let mut d = 0;
        while let Some(j) = model.links[l].parent_joint {
            l = model.joints[j].parent;
            d += 1;
        }
        d
    };
    let best = (0..model.links.len())
        .max_by_key(|l| (depth(*l), usize::MAX - l))
        .unwrap_or(0);
    model.links[best].name.clone()
}

pub fn parse_list(s: &str, what: &str) -> anyhow::Result<Vec<f64>> {
    s.split(',')
        .map(|t| {
            let t = t.trim();
            t.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| user(anyhow!("{what}: '{t}' is not a finite number")))
        })
        .collect()
}

#[derive(Serialize)]
pub struct PoseJson {
    xyz: [f64; 3],
    /// quaternion x, y, z, w
    quat_xyzw: [f64; 4],
    rpy: [f64; 3],
    matrix: [[f64; 4]; 4],
}

pub fn pose_json(p: &Isometry3<f64>) -> PoseJson {
    let m = p.to_homogeneous();
    let q = p.rotation.coords;
    PoseJson {
        xyz: [p.translation.x, p.translation.y, p.translation.z],
        quat_xyzw: [q.x, q.y, q.z, q.w],
        rpy: rpy_from_rotation(&p.rotation),
        matrix: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
    }
}

pub fn solver(arm: &Arm) -> anyhow::Result<Box<dyn IkSolver + Send + Sync>> {
    arm.ik_solver().map_err(user)
}

pub fn robot_cmd(cmd: RobotCmd) -> anyhow::Result<()> {
    match cmd {
        RobotCmd::Info(args) => info(&args),
        RobotCmd::Fk(args) => fk(&args),
        RobotCmd::Ik(args) => ik(&args),
        RobotCmd::Cloud(args) => cloud(&args),
        RobotCmd::Export(args) => export(&args),
    }
}

/// `robot export`: the rig's self-contained copy, written through a
/// temporary sibling renamed into place.
fn export(args: &ExportArgs) -> anyhow::Result<()> {
    let rig = super::load_rig(&args.robot, "--robot")?;
    let snap = rig.snapshot().map_err(user)?;
    let out = &args.out;
    if out.exists() {
        return Err(user(anyhow!(
            "--out {}: already exists; choose a new directory",
            out.display()
        )));
    }
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "rig".into());
    let tmp = out.with_file_name(format!(".{name}.tmp.{}", std::process::id()));
    let written = snap
        .write_into(&tmp)
        .and_then(|()| std::fs::rename(&tmp, out));
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(user(anyhow!("--out {}: {e}", out.display())));
    }
    print_json(&serde_json::json!({
        "robot": args.robot, "name": rig.name, "out": out,
        "files": snap.files.keys().collect::<Vec<_>>(),
    }))
}

pub fn info(args: &RobotArgs) -> anyhow::Result<()> {
    let t = load_target(args)?;
    #[derive(Serialize)]
    struct JointJson<'a> {
        name: &'a str,
        lower: f64,
        upper: f64,
        velocity: f64,
    }
    #[derive(Serialize)]
    struct ArmJson<'a> {
        name: &'a str,
        base_link: &'a str,
        tip_link: &'a str,
        ik: &'static str,
        joints: Vec<JointJson<'a>>,
        home: &'a [f64],
        gripper_max_width: Option<f64>,
        mobile_base_from_base: PoseJson,
    }
    fn arm_json(a: &Arm) -> ArmJson<'_> {
        ArmJson {
            name: &a.name,
            base_link: &a.chain.base_link,
            tip_link: &a.chain.tip_link,
            ik: match a.ik {
                IkConfig::UrAnalytic { .. } => "ur_analytic",
                IkConfig::Dls(_) => "dls",
            },
            joints: a
                .chain
                .joints
                .iter()
                .map(|j| JointJson {
                    name: &j.name,
                    lower: j.lower,
                    upper: j.upper,
                    velocity: j.velocity,
                })
                .collect(),
            home: &a.home,
            gripper_max_width: a.gripper.as_ref().map(|g| g.max_width),
            mobile_base_from_base: pose_json(&a.mobile_base_from_base),
        }
    }
    let out = match &t.rig {
        Some(rig) => serde_json::json!({
            "name": rig.name,
            "source": rig.source,
            "lift": rig.lift.map(|(lo, hi, d)| serde_json::json!({"range": [lo, hi], "default": d})),
            "arms": rig.arms.iter().map(arm_json).collect::<Vec<_>>(),
            "cameras": rig.cameras.iter().map(|c| serde_json::json!({
                "name": c.name, "profile": c.profile.name,
                "width": c.profile.intrinsics.width, "height": c.profile.intrinsics.height,
            })).collect::<Vec<_>>(),
        }),
        None => serde_json::json!({ "name": t.arm.model.name, "arms": [arm_json(&t.arm)] }),
    };
    print_json(&out)
}

pub fn fk(args: &FkArgs) -> anyhow::Result<()> {
    let t = load_target(&args.robot)?;
    let q = parse_list(&args.joints, "--joints")?;
    t.arm.chain.check_limits(&q, 1e-9).map_err(user)?;
    let base_from_ee = t.arm.chain.fk(&q).map_err(user)?;
    let mut out = serde_json::json!({
        "arm": t.arm.name,
        "frame": format!("{}_from_{}", t.arm.chain.base_link, t.arm.chain.tip_link),
        "joints": q,
        "base_from_ee": pose_json(&base_from_ee),
    });
    if let Some(rig) = &t.rig {
        let lift = rig.lift_position(None).map_err(user)?;
        out["mobile_base_from_ee"] = serde_json::to_value(pose_json(
            &(rig.mobile_base_from_arm_base(t.arm_index, lift) * base_from_ee),
        ))?;
    }
    if args.links {
        let full = t.arm.model_q(&q, args.width).map_err(user)?;
        let poses = t.arm.model.link_poses(&full).map_err(user)?;
        let links: serde_json::Map<String, serde_json::Value> = t
            .arm
            .model
            .links
            .iter()
            .zip(&poses)
            .map(|(l, p)| Ok((l.name.clone(), serde_json::to_value(pose_json(p))?)))
            .collect::<anyhow::Result<_>>()?;
        out["root_from_link"] = serde_json::Value::Object(links);
    }
    print_json(&out)
}

pub fn ik(args: &IkArgs) -> anyhow::Result<()> {
    let t = load_target(&args.robot)?;
    let p = parse_list(&args.pose, "--pose")?;
    if p.len() != 6 {
        return Err(user(anyhow!(
            "--pose needs 6 values x,y,z,roll,pitch,yaw; got {}",
            p.len()
        )));
    }
    let target = iso_from_xyz_rpy([p[0], p[1], p[2]], [p[3], p[4], p[5]]);
    let seed = match &args.seed {
        Some(s) => parse_list(s, "--seed")?,
        None => t.arm.home.clone(),
    };
    if seed.len() != t.arm.chain.dof() {
        return Err(user(anyhow!(
            "--seed has {} values, arm {} has {} joints",
            seed.len(),
            t.arm.name,
            t.arm.chain.dof()
        )));
    }
    let solver = solver(&t.arm)?;
    let chain: &Chain = solver.chain();
    let mut out =
        serde_json::json!({ "arm": t.arm.name, "target_base_from_ee": pose_json(&target) });
    if args.all {
        let IkConfig::UrAnalytic { dh, base_from_dh0 } = &t.arm.ik else {
            return Err(user(anyhow!("--all needs a closed-form (ur_analytic) arm")));
        };
        let ur = UrAnalyticIk::new(t.arm.chain.clone(), *dh, *base_from_dh0).map_err(user)?;
        let seed6: [f64; 6] = seed
            .as_slice()
            .try_into()
            .map_err(|_| user(anyhow!("--seed needs 6 values")))?;
        let sols = ur.solve_all(&target, &seed6);
        out["solutions"] = serde_json::to_value(&sols)?;
    }
    match solver.solve(&target, &seed) {
        Ok(q) => {
            let (dt, dr) = r2rgen::geom::pose_error(&chain.fk(&q)?, &target);
            out["joints"] = serde_json::to_value(&q)?;
            out["residual_m"] = dt.into();
            out["residual_rad"] = dr.into();
            print_json(&out)
        }
        Err(e @ IkError::Unreachable { .. }) => {
            print_json(&out)?;
            bail!("{e}")
        }
        Err(e) => Err(user(e)),
    }
}

pub fn cloud(args: &CloudArgs) -> anyhow::Result<()> {
    let t = load_target(&args.robot)?;
    let arms: Vec<(usize, Arm)> = match &t.rig {
        Some(rig) if args.robot.arm.is_none() => rig.arms.iter().cloned().enumerate().collect(),
        _ => vec![(t.arm_index, t.arm.clone())],
    };
    if !args.joints.is_empty() && args.joints.len() != arms.len() {
        return Err(user(anyhow!(
            "give --joints once per arm ({} arms), got {}",
            arms.len(),
            args.joints.len()
        )));
    }
    if args.width.len() > 1 && args.width.len() != arms.len() {
        return Err(user(anyhow!(
            "give --width once, or once per arm ({} arms)",
            arms.len()
        )));
    }
    let lift = match &t.rig {
        Some(rig) => rig.lift_position(args.lift).map_err(user)?,
        None if args.lift.is_some() => return Err(user(anyhow!("--lift needs a rig with a lift"))),
        None => 0.0,
    };
    let mut cloud = PointCloud::with_capacity(0, true);
    let mut poses = Vec::new();
    for (k, (index, arm)) in arms.iter().enumerate() {
        let q = match args.joints.get(k) {
            Some(s) => parse_list(s, "--joints")?,
            None => arm.home.clone(),
        };
        let width = args
            .width
            .get(k)
            .or(args.width.first())
            .copied()
            .unwrap_or(0.04);
        let width = match &arm.gripper {
            Some(g) => width.min(g.max_width),
            None => 0.0,
        };
        let full = arm.model_q(&q, width).map_err(user)?;
        arm.model.link_poses_into(&full, &mut poses).map_err(user)?;
        let sampler = ArmCloudSampler::new(&arm.model, &t.search_path, args.density, args.seed)
            .map_err(user)?;
        let frame_from_base = match &t.rig {
            Some(rig) if arms.len() > 1 || args.with_base => {
                rig.mobile_base_from_arm_base(*index, lift)
            }
            _ => Isometry3::identity(),
        };
        sampler.sample_into(&poses, &frame_from_base, &mut cloud);
    }
    if args.with_base {
        let rig = t
            .rig
            .as_ref()
            .ok_or_else(|| user(anyhow!("--with-base needs a rig")))?;
        if let Some(base) = &rig.base_model {
            let q = rig.base_joints(lift);
            base.link_poses_into(&q, &mut poses).map_err(user)?;
            let s = ArmCloudSampler::new(base, &t.search_path, args.density, args.seed)
                .map_err(user)?;
            s.sample_into(&poses, &Isometry3::identity(), &mut cloud);
        }
    }
    let format = if args.ascii {
        PlyFormat::Ascii
    } else {
        PlyFormat::BinaryLittleEndian
    };
    write_ply(&args.out, &cloud, format)
        .map_err(user)
        .context("writing the cloud")?;
    let frame = if t.rig.is_some() && (arms.len() > 1 || args.with_base) {
        "mobile_base"
    } else {
        "base"
    };
    print_json(
        &serde_json::json!({ "out": args.out, "points": cloud.len(), "frame": frame, "density": args.density }),
    )
}
