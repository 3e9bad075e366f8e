//! The `r2rgen` command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, anyhow, bail};
use clap::{Args, Parser, Subcommand};
use nalgebra::Isometry3;
use r2rgen::geom::{PlyFormat, PointCloud, iso_from_xyz_rpy, rpy_from_rotation, write_ply};
use r2rgen::robot::{
    Arm, ArmCloudSampler, Chain, DlsParams, IkConfig, IkError, IkSolver, Rig, RobotModel,
    UrAnalyticIk, builtin_rig, builtin_rig_names,
};
use serde::Serialize;

mod deploy_cmd;
mod generate_cmd;
mod policy_cmd;

#[derive(Parser)]
#[command(
    name = "r2rgen",
    version,
    about = "R2RGen data generation and iDP3 deployment for mobile manipulators"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Robot models: forward and inverse kinematics, arm point clouds.
    #[command(subcommand)]
    Robot(RobotCmd),
    /// The kinematic tabletop simulator.
    #[command(subcommand)]
    Sim(SimCmd),
    /// Generate demonstrations from one source bundle (no arguments: the embedded place_bottle default).
    Generate(generate_cmd::GenerateArgs),
    /// Evaluations against the sim's ground truth.
    #[command(subcommand)]
    Eval(EvalCmd),
    /// Summarize a source bundle (and optionally write a PNG of a frame).
    Inspect(InspectArgs),
    /// Run the deploy loop: a backend, a policy, episodes (for now: the sim with the scripted expert).
    Deploy(deploy_cmd::DeployArgs),
    /// Generated datasets: join the parts of a sharded run.
    #[command(subcommand)]
    Dataset(DatasetCmd),
    /// Benchmarks that print figures.
    #[command(subcommand)]
    Bench(BenchCmd),
    /// iDP3 policies exported by tools/idp3_export.py: describe, run on a bundle, benchmark.
    #[command(subcommand)]
    Policy(policy_cmd::PolicyCmd),
}

#[derive(Subcommand)]
enum DatasetCmd {
    /// Join the parts of `generate --shard K/N` (every K once, any order) into the dataset the unsharded run writes.
    Merge(generate_cmd::MergeArgs),
}

#[derive(Subcommand)]
enum BenchCmd {
    /// End-to-end generation of place_bottle (exterior -> exterior): frames/s including writing, per-stage times, peak memory, and the same Blosc codec alone on the same bytes.
    Generate(generate_cmd::BenchGenerateArgs),
    /// The deploy loop's figures (wall clock unless --clock virtual): control-thread compute per tick and per servo period, late servo periods, capture, processing, inference alone, observation to chunk and frame to first command, per episode; takes every `deploy` flag.
    Deploy(Box<deploy_cmd::DeployArgs>),
}

#[derive(Subcommand)]
enum EvalCmd {
    /// Generate, replay every generated demo in the sim and compare its clouds with the rendered truth.
    Fidelity(generate_cmd::FidelityArgs),
    /// The paper's closed-loop protocol in the sim: one deploy episode per placement (an N x N grid over each object's region) x object rotation x base pose; the success rate per condition as a table on stderr, every episode as JSON on stdout.
    Policy(Box<deploy_cmd::EvalPolicyArgs>),
}

#[derive(Args)]
struct InspectArgs {
    /// Bundle directory.
    dir: PathBuf,
    /// Write depth / colour / first-frame masks of frame `--frame` as PNG.
    #[arg(long)]
    png: Option<PathBuf>,
    /// Frame for --png.
    #[arg(long, default_value_t = 0)]
    frame: usize,
}

#[derive(Args)]
struct RecordArgs {
    /// Task (built-in name: place_bottle).
    #[arg(long, default_value = "place_bottle")]
    task: String,
    /// Rig camera the source is recorded with (one the task lists, e.g.
    /// exterior, wrist or head; default: the task's first).
    #[arg(long)]
    camera: Option<String>,
    /// Seed of the layout and the sensor noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Recordings of the same trajectory with independent noise (1 to 3).
    #[arg(long, default_value_t = 3)]
    replays: usize,
    /// Use the task's default layout instead of a sampled one.
    #[arg(long)]
    default_layout: bool,
    /// Output bundle directory (must not exist; default TASK_seedN).
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Subcommand)]
enum SimCmd {
    /// Render one frame of the default scene and write a PNG: depth colour map, colour, segmentation.
    Render(RenderArgs),
    /// Run a task's scripted expert and write a source bundle.
    Record(RecordArgs),
    /// Execute a bundle's recorded actions in the sim from its first-frame layout; prints whether the task succeeded.
    Replay(ReplayArgs),
}

#[derive(Args)]
struct ReplayArgs {
    /// Bundle directory.
    dir: PathBuf,
}

#[derive(Args)]
struct RenderArgs {
    /// Built-in rig (ur5e, piper, dual_piper) or a rig.toml (default: the task's rig, else ur5e).
    #[arg(long)]
    robot: Option<String>,
    /// Put this task's objects on the table (its default layout, or a sampled one with --layout-seed).
    #[arg(long)]
    task: Option<String>,
    /// Sample the task layout from this seed instead of using the default layout.
    #[arg(long)]
    layout_seed: Option<u64>,
    /// Rig camera to render (default: the rig's first camera).
    #[arg(long)]
    camera: Option<String>,
    /// Sensor noise seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Exact depth: no noise, no dropped edge pixels (range limits still apply).
    #[arg(long)]
    exact: bool,
    /// Output PNG.
    #[arg(long, default_value = "render.png")]
    out: PathBuf,
}

#[derive(Subcommand)]
enum RobotCmd {
    /// Describe a robot: arms, joints with limits, cameras (JSON).
    Info(RobotArgs),
    /// Forward kinematics: base_from_ee of an arm (and every link with --links), JSON.
    Fk(FkArgs),
    /// Inverse kinematics of a base_from_ee pose (JSON; exit 1 when unreachable).
    Ik(IkArgs),
    /// Sample the arm point cloud at given joints and write it as PLY.
    Cloud(CloudArgs),
}

#[derive(Args, Clone)]
struct RobotArgs {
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
struct FkArgs {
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
struct IkArgs {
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
struct CloudArgs {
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

/// An error the user can fix (bad argument or file): exit code 2.
#[derive(Debug)]
struct UserError(anyhow::Error);

impl std::fmt::Display for UserError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:#}", self.0)
    }
}
impl std::error::Error for UserError {}

fn user<E: Into<anyhow::Error>>(e: E) -> anyhow::Error {
    anyhow::Error::new(UserError(e.into()))
}

/// Work stopped by Ctrl-C or SIGTERM: exit code 130.
#[derive(Debug)]
struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "interrupted; the partial output was removed")
    }
}
impl std::error::Error for Interrupted {}

fn interrupted() -> anyhow::Error {
    anyhow::Error::new(Interrupted)
}

/// Ctrl-C / SIGTERM: the first asks running work to stop (it removes what
/// it half-wrote and exits 130); a second one exits at once.
fn install_interrupt_handler() {
    let result = ctrlc::set_handler(|| {
        if r2rgen::interrupt::requested() {
            eprintln!("interrupted again: exiting now");
            std::process::exit(130);
        }
        eprintln!("interrupt: stopping after the current demos (again to exit at once) ...");
        r2rgen::interrupt::request();
    });
    if let Err(e) = result {
        tracing::warn!("no Ctrl-C handler: {e}");
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("R2RGEN_LOG")
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    install_interrupt_handler();
    let result = match cli.command {
        Command::Robot(cmd) => robot_cmd(cmd),
        Command::Sim(SimCmd::Render(args)) => sim_render(&args),
        Command::Sim(SimCmd::Record(args)) => sim_record(&args),
        Command::Sim(SimCmd::Replay(args)) => sim_replay(&args),
        Command::Inspect(args) => inspect(&args),
        Command::Generate(args) => generate_cmd::generate(&args),
        Command::Dataset(DatasetCmd::Merge(args)) => generate_cmd::merge(&args),
        Command::Deploy(args) => deploy_cmd::deploy(&args),
        Command::Eval(EvalCmd::Fidelity(args)) => generate_cmd::eval_fidelity(&args),
        Command::Eval(EvalCmd::Policy(args)) => deploy_cmd::eval_policy(&args),
        Command::Bench(BenchCmd::Generate(args)) => generate_cmd::bench_generate(&args),
        Command::Bench(BenchCmd::Deploy(args)) => deploy_cmd::bench_deploy(&args),
        Command::Policy(cmd) => policy_cmd::policy(&cmd),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<UserError>().is_some() {
                ExitCode::from(2)
            } else if e.downcast_ref::<Interrupted>().is_some() {
                ExitCode::from(130)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

/// The robot a command works on: a rig arm or a bare URDF chain.
struct Target {
    rig: Option<Rig>,
    arm_index: usize,
    arm: Arm,
    search_path: Vec<PathBuf>,
}

fn search_path(args: &RobotArgs) -> Vec<PathBuf> {
    let mut p = args.package_path.clone();
    if let Ok(env) = std::env::var("ROS_PACKAGE_PATH") {
        p.extend(std::env::split_paths(&env));
    }
    p
}

fn load_target(args: &RobotArgs) -> anyhow::Result<Target> {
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

fn deepest_link(model: &RobotModel) -> String {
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

fn parse_list(s: &str, what: &str) -> anyhow::Result<Vec<f64>> {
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
struct PoseJson {
    xyz: [f64; 3],
    /// quaternion x, y, z, w
    quat_xyzw: [f64; 4],
    rpy: [f64; 3],
    matrix: [[f64; 4]; 4],
}

fn pose_json(p: &Isometry3<f64>) -> PoseJson {
    let m = p.to_homogeneous();
    let q = p.rotation.coords;
    PoseJson {
        xyz: [p.translation.x, p.translation.y, p.translation.z],
        quat_xyzw: [q.x, q.y, q.z, q.w],
        rpy: rpy_from_rotation(&p.rotation),
        matrix: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
    }
}

fn solver(arm: &Arm) -> anyhow::Result<Box<dyn IkSolver + Send + Sync>> {
    arm.ik_solver().map_err(user)
}

fn robot_cmd(cmd: RobotCmd) -> anyhow::Result<()> {
    match cmd {
        RobotCmd::Info(args) => info(&args),
        RobotCmd::Fk(args) => fk(&args),
        RobotCmd::Ik(args) => ik(&args),
        RobotCmd::Cloud(args) => cloud(&args),
    }
}

fn print_json<T: Serialize>(v: &T) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let r = serde_json::to_writer_pretty(&mut out, v)
        .map_err(std::io::Error::from)
        .and_then(|()| writeln!(out));
    match r {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        other => Ok(other?),
    }
}

fn info(args: &RobotArgs) -> anyhow::Result<()> {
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

fn fk(args: &FkArgs) -> anyhow::Result<()> {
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

fn ik(args: &IkArgs) -> anyhow::Result<()> {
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

fn cloud(args: &CloudArgs) -> anyhow::Result<()> {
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

/// One rendered sim frame: what `sim render` and `policy bench` look at.
pub(crate) struct RenderedFrame {
    pub profile: r2rgen::camera::CameraProfile,
    pub target: r2rgen::sim::RenderTarget,
    pub depth: r2rgen::camera::DepthImage,
    pub triangles: usize,
    pub render_ms: f64,
}

/// Renders `task`'s layout (default, or sampled from `layout_seed`) on the
/// docked `robot` through rig camera `camera` (default: the first).
pub(crate) fn render_frame(
    robot: Option<&str>,
    task: Option<&str>,
    layout_seed: Option<u64>,
    camera: Option<&str>,
    exact: bool,
    seed: u64,
) -> anyhow::Result<RenderedFrame> {
    use r2rgen::sim::{
        RenderTarget, SensorModel, SimRobot, TableSpec, TriangleSoup, World, tabletop_environment,
    };
    let task = task
        .map(r2rgen::sim::task::TaskSpec::builtin)
        .transpose()
        .map_err(user)?;
    let robot_name = robot
        .map(str::to_string)
        .or_else(|| task.as_ref().map(|t| t.robot.clone()))
        .unwrap_or_else(|| "ur5e".into());
    let rig = if robot_name.ends_with(".toml") {
        Rig::load(&PathBuf::from(&robot_name), &[]).map_err(user)?
    } else {
        builtin_rig(&robot_name).map_err(user)?
    };
    let cam = match camera {
        Some(name) => rig
            .cameras
            .iter()
            .position(|c| c.name == name)
            .ok_or_else(|| {
                user(anyhow!(
                    "rig {} has no camera '{name}' (has: {})",
                    rig.name,
                    rig.cameras
                        .iter()
                        .map(|c| c.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            })?,
        None if rig.cameras.is_empty() => {
            return Err(user(anyhow!("rig {} has no camera", rig.name)));
        }
        None => 0,
    };
    let profile = rig.cameras[cam].profile.clone();
    let table = TableSpec::default();
    let robot = SimRobot::docked(rig, &table).map_err(user)?;
    let mut bodies = tabletop_environment(&table);
    if let Some(t) = &task {
        let layout = match layout_seed {
            Some(seed) => t.sample_layout(seed).map_err(user)?,
            None => t.default_layout(),
        };
        bodies.extend(t.bodies(&layout));
    }
    let world = World { bodies, robot };
    let world_from_cam = world.robot.world_from_cam(cam).map_err(user)?;
    let mut soup = TriangleSoup::default();
    let mut target = RenderTarget::new(profile.intrinsics.width, profile.intrinsics.height);
    let t0 = std::time::Instant::now();
    world.render(
        &world_from_cam.inverse(),
        &profile.intrinsics,
        &mut soup,
        &mut target,
    )?;
    let render_ms = t0.elapsed().as_secs_f64() * 1e3;
    let sensor = if exact {
        SensorModel::exact(profile.depth_range)
    } else {
        SensorModel {
            range: profile.depth_range,
            ..Default::default()
        }
    };
    let depth = sensor.capture(&target, seed);
    Ok(RenderedFrame {
        profile,
        target,
        depth,
        triangles: soup.len(),
        render_ms,
    })
}

fn sim_render(args: &RenderArgs) -> anyhow::Result<()> {
    use r2rgen::sim::preview;
    let RenderedFrame {
        profile,
        target,
        depth,
        triangles,
        render_ms,
    } = render_frame(
        args.robot.as_deref(),
        args.task.as_deref(),
        args.layout_seed,
        args.camera.as_deref(),
        args.exact,
        args.seed,
    )?;
    let (w, h) = (target.width, target.height);
    let pic = preview::Picture::side_by_side(&[
        preview::depth_picture(&depth, profile.depth_range.min_m, 2.5),
        preview::colour_picture(w, h, &target.rgb, &target.depth),
        preview::segmentation_picture(w, h, &target.body),
    ]);
    pic.write_png(&args.out)
        .map_err(|e| user(anyhow!("{}: {e}", args.out.display())))?;
    let valid = match &depth {
        r2rgen::camera::DepthImage::Millimetres { data, .. } => {
            data.iter().filter(|d| **d > 0).count()
        }
        r2rgen::camera::DepthImage::Metres { data, .. } => {
            data.iter().filter(|d| **d > 0.0).count()
        }
    };
    print_json(&serde_json::json!({
        "out": args.out, "camera": profile.name, "triangles": triangles,
        "valid_pixels": valid, "render_ms": render_ms,
    }))
}

fn sim_record(args: &RecordArgs) -> anyhow::Result<()> {
    use r2rgen::sim::record::{RecordOptions, record};
    use r2rgen::sim::task::TaskSpec;
    let task = TaskSpec::builtin(&args.task).map_err(user)?;
    let camera = match &args.camera {
        Some(c) => c.clone(),
        None => task.cameras.first().cloned().unwrap_or_default(),
    };
    if !task.cameras.iter().any(|c| c == &camera) {
        return Err(user(anyhow!(
            "task {} supports cameras {:?}, not '{}'",
            task.name,
            task.cameras,
            camera
        )));
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("{}_seed{}", task.name, args.seed)));
    if out.exists() {
        return Err(user(anyhow!(
            "{}: already exists; choose a new directory",
            out.display()
        )));
    }
    let rig = builtin_rig(&task.robot).map_err(user)?;
    let opts = RecordOptions {
        camera: camera.clone(),
        replays: args.replays,
        seed: args.seed,
        layout: args.default_layout.then(|| task.default_layout()),
        sensor: r2rgen::sim::SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_message(format!("recording {} ({} camera)", task.name, camera));
    let t0 = std::time::Instant::now();
    let bundle = record(&task, rig, &opts, |done| {
        bar.set_message(format!("recording {}: frame {done}", task.name));
        bar.tick();
    })
    .map_err(user)?;
    // a camera that sees little (too close for its depth range, looking away) makes a useless bundle
    let valid: f64 = {
        let frames = &bundle.recordings[0].frames;
        let px: usize = frames.iter().map(|f| f.depth_mm.len()).sum();
        frames
            .iter()
            .map(|f| f.depth_mm.iter().filter(|d| **d > 0).count())
            .sum::<usize>() as f64
            / px.max(1) as f64
    };
    if valid < 0.2 {
        tracing::warn!(
            "camera {} returns depth for only {:.0}% of the pixels (depth range {:.2}-{:.2} m): the scene is mostly out of range",
            camera,
            100.0 * valid,
            bundle.setup.camera.profile.depth_range.min_m,
            bundle.setup.camera.profile.depth_range.max_m
        );
    }
    bar.set_message("writing the bundle");
    bundle.write(&out).map_err(user)?;
    bar.finish_and_clear();
    tracing::info!(frames = bundle.frame_count(), "recorded");
    print_json(&serde_json::json!({
        "out": out, "task": task.name, "camera": args.camera, "frames": bundle.frame_count(),
        "replays": bundle.recordings.len(), "segments": bundle.annotation.annotations.len(),
        "seconds": t0.elapsed().as_secs_f64(), "valid_depth_fraction": valid,
    }))
}

/// `inspect` on a generated dataset: shapes, episodes, per-column ranges,
/// and the iDP3 / DP3 task-config `shape_meta` that trains on it.
fn inspect_dataset(dir: &std::path::Path) -> anyhow::Result<()> {
    let s = r2rgen::dataset::zarr::summarize(dir).map_err(user)?;
    let yaml = format!(
        "shape_meta:\n  obs:\n    point_cloud:\n      shape: [{}, {}]\n      type: point_cloud\n    agent_pos:\n      shape: [{}]\n      type: low_dim\n  action:\n    shape: [{}]\n",
        s.point_cloud[0], s.point_cloud[1], s.dims, s.dims
    );
    eprintln!(
        "{}: {} episodes, {} frames; for the official iDP3 / DP3 training code, the task yaml's\n{yaml}",
        dir.display(),
        s.episodes,
        s.frames
    );
    print_json(&serde_json::json!({
        "dataset": dir,
        "summary": s,
        "idp3_shape_meta": yaml,
    }))
}

fn inspect(args: &InspectArgs) -> anyhow::Result<()> {
    use r2rgen::sim::preview;
    use r2rgen::source::Bundle;
    if args.dir.join("data/state/.zarray").is_file() {
        return inspect_dataset(&args.dir);
    }
    let b = Bundle::read(&args.dir).map_err(user)?;
    // exactly what generate checks before it starts
    generate_cmd::validate_bundle(&b, &args.dir, None)?;
    let k = b.setup.camera.profile.intrinsics;
    let n = b.frame_count();
    let ranges = b.annotation.ranges();
    let segments: Vec<serde_json::Value> = b
        .annotation
        .annotations
        .iter()
        .zip(&ranges)
        .map(|(s, (a, z))| serde_json::json!({"type": s.kind, "frames": [a, z], "target": s.target, "in_hand": s.in_hand().collect::<Vec<_>>()}))
        .collect();
    let valid: Vec<f64> = b.recordings[0]
        .frames
        .iter()
        .map(|f| f.depth_mm.iter().filter(|d| **d > 0).count() as f64 / f.depth_mm.len() as f64)
        .collect();
    if let Some(png) = &args.png {
        let f = b.recordings[0].frames.get(args.frame).ok_or_else(|| {
            user(anyhow!(
                "--frame {} is out of range ({n} frames)",
                args.frame
            ))
        })?;
        let depth = r2rgen::camera::DepthImage::Millimetres {
            width: k.width,
            height: k.height,
            data: f.depth_mm.clone(),
        };
        let mut masks = vec![[0u8, 0, 0]; (k.width * k.height) as usize];
        for (j, o) in b.objects.iter().enumerate() {
            let c = preview::ramp(((j as f32 + 1.0) * 0.618_034).fract());
            for (m, px) in o.mask.iter().zip(masks.iter_mut()) {
                if *m > 0 {
                    *px = c;
                }
            }
        }
        let pic = preview::Picture::side_by_side(&[
            preview::depth_picture(&depth, b.setup.camera.profile.depth_range.min_m, 2.5),
            preview::Picture {
                width: k.width,
                height: k.height,
                rgb: f.colour.clone(),
            },
            preview::Picture {
                width: k.width,
                height: k.height,
                rgb: masks,
            },
        ]);
        pic.write_png(png)
            .map_err(|e| user(anyhow!("{}: {e}", png.display())))?;
    }
    print_json(&serde_json::json!({
        "dir": args.dir, "robot": b.setup.robot, "task": b.setup.task, "camera": b.setup.camera.name,
        "setup": b.setup.camera.setup, "rate_hz": b.setup.rate_hz, "frames": n, "replays": b.recordings.len(),
        "resolution": [k.width, k.height], "objects": b.objects.iter().map(|o| serde_json::json!({"id": o.id, "template_points": o.template.len(), "mask_pixels": o.mask.iter().filter(|m| **m > 0).count()})).collect::<Vec<_>>(),
        "segments": segments, "scan_views": b.empty_scene.views.len(),
        "valid_depth_fraction": {"min": valid.iter().cloned().fold(1.0, f64::min), "max": valid.iter().cloned().fold(0.0, f64::max)},
    }))
}

fn sim_replay(args: &ReplayArgs) -> anyhow::Result<()> {
    use r2rgen::sim::episode::Episode;
    use r2rgen::sim::task::{TablePose, TaskSpec};
    use r2rgen::source::Bundle;
    let b = Bundle::read(&args.dir).map_err(user)?;
    let task_name = b
        .setup
        .task
        .clone()
        .ok_or_else(|| user(anyhow!("{}: setup.toml names no task", args.dir.display())))?;
    let task = TaskSpec::builtin(&task_name).map_err(user)?;
    let rig = builtin_rig(&b.setup.robot).map_err(user)?;
    let frames = &b.recordings[0].frames;
    let first = frames
        .first()
        .ok_or_else(|| user(anyhow!("{}: no frames", args.dir.display())))?;
    // the initial layout: first-frame object poses in the world, as table poses
    let layout: Vec<TablePose> = b
        .objects
        .iter()
        .map(|o| {
            let w = first.world_from_cam * o.cam_from_obj[0];
            TablePose {
                x: w.translation.x,
                y: w.translation.y,
                yaw: r2rgen::sim::task::yaw_of(&w),
            }
        })
        .collect();
    let mut ep = Episode::new(task, rig, &layout).map_err(user)?;
    for (t, f) in frames
        .iter()
        .enumerate()
        .take(frames.len().saturating_sub(1))
    {
        let cmds: Vec<(nalgebra::Isometry3<f64>, f64)> = f
            .arms
            .iter()
            .map(|a| {
                (
                    a.world_from_base * a.action_base_from_ee,
                    a.action_gripper_width,
                )
            })
            .collect();
        ep.step_all(t, &cmds).map_err(user)?;
    }
    let success = ep.succeeded();
    print_json(
        &serde_json::json!({ "dir": args.dir, "task": task_name, "frames": frames.len(), "success": success }),
    )?;
    if success {
        Ok(())
    } else {
        bail!("the task did not succeed")
    }
}
