//! The `r2rgen` command line.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cli;

use cli::{
    Interrupted, UserError, annotate, camera, deploy, driver, generate, import, inspect, policy,
    record, robot, serve, sim,
};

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
    Robot(robot::RobotCmd),
    /// The kinematic tabletop simulator.
    #[command(subcommand)]
    Sim(sim::SimCmd),
    /// Generate demonstrations from one source bundle (no arguments: the embedded place_bottle default).
    Generate(generate::GenerateArgs),
    /// Evaluations against the sim's ground truth.
    #[command(subcommand)]
    Eval(EvalCmd),
    /// Recordings made elsewhere into source bundles: ROS 2 bags, objects from FoundationPose and SAM.
    #[command(subcommand)]
    Import(import::ImportCmd),
    /// A bundle's frames for the tools that make its objects (FoundationPose, SAM).
    #[command(subcommand)]
    Export(import::ExportCmd),
    /// Propose a bundle's annotation.json (skills and motions) from the gripper and the object poses; print, write or check it.
    Annotate(annotate::AnnotateArgs),
    /// Check and summarize a source bundle (or a generated dataset); --png draws the objects' poses over frames, with their depth residuals.
    Inspect(inspect::InspectArgs),
    /// Run the deploy loop: a backend, a policy, episodes (for now: the sim with the scripted expert).
    Deploy(Box<deploy::DeployArgs>),
    /// Record a demonstration on the robot (or in the sim) into a source bundle: the recording at the policy rate, the empty scene, a wrist camera's sweep; lists what the bundle still lacks.
    Record(Box<record::RecordArgs>),
    /// The camera service (iceoryx2): publish a recording or synthetic frames as a camera process does.
    #[command(subcommand)]
    Camera(camera::CameraCmd),
    /// The docking-point service over zenoh (--features zenoh): dock events run a point's task, with status, results, stops, health and generation on the robot computer.
    Serve(Box<serve::ServeArgs>),
    /// Robot devices (UR5e over RTDE + WSG-50, PiPER over CAN): check a connection without moving anything.
    #[command(subcommand)]
    Driver(driver::DriverCmd),
    /// Generated datasets: join the parts of a sharded run.
    #[command(subcommand)]
    Dataset(DatasetCmd),
    /// Benchmarks that print figures.
    #[command(subcommand)]
    Bench(BenchCmd),
    /// iDP3 policies exported by tools/idp3_export.py: describe, run on a bundle, benchmark.
    #[command(subcommand)]
    Policy(policy::PolicyCmd),
}

#[derive(Subcommand)]
enum DatasetCmd {
    /// Join the parts of `generate --shard K/N` (every K once, any order) into the dataset the unsharded run writes.
    Merge(generate::MergeArgs),
    /// Recorded demonstrations as they are (every recording of every bundle an episode, its frames through the live path): the baselines a generated dataset is compared with.
    FromBundles(generate::FromBundlesArgs),
}

#[derive(Subcommand)]
enum BenchCmd {
    /// End-to-end generation of place_bottle (exterior -> exterior): frames/s including writing, per-stage times, peak memory, and the same Blosc codec alone on the same bytes.
    Generate(generate::BenchGenerateArgs),
    /// The deploy loop's figures (wall clock unless --clock virtual): control-thread compute per tick and per servo period, late servo periods, capture, processing, inference alone, observation to chunk and frame to first command, per episode; takes every `deploy` flag.
    Deploy(Box<deploy::DeployArgs>),
}

#[derive(Subcommand)]
enum EvalCmd {
    /// Generate, replay every generated demo in the sim and compare its clouds with the rendered truth.
    Fidelity(generate::FidelityArgs),
    /// The paper's closed-loop protocol in the sim: one deploy episode per placement (an N x N grid over each object's region) x object rotation x base pose; the success rate per condition as a table on stderr, every episode as JSON on stdout.
    Policy(Box<deploy::EvalPolicyArgs>),
    /// How a dataset's clouds look from a cloud source's camera: points outside what the source saw, out of view, hidden behind nearer points (the DemoGen comparison).
    Clouds(cli::cloud::EvalCloudsArgs),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("R2RGEN_LOG")
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        // colour codes only for a terminal (serve's stderr goes to journald)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    cli::install_interrupt_handler(match &cli.command {
        Command::Deploy(_)
        | Command::Eval(EvalCmd::Policy(_))
        | Command::Bench(BenchCmd::Deploy(_)) => cli::OnInterrupt::ROBOT,
        Command::Serve(_) => cli::OnInterrupt::SERVICE,
        Command::Camera(_) => cli::OnInterrupt::PUBLISHER,
        _ => cli::OnInterrupt::WRITER,
    });
    let result = match cli.command {
        Command::Robot(cmd) => robot::robot_cmd(cmd),
        Command::Sim(sim::SimCmd::Render(args)) => sim::sim_render(&args),
        Command::Sim(sim::SimCmd::Record(args)) => sim::sim_record(&args),
        Command::Sim(sim::SimCmd::Replay(args)) => sim::sim_replay(&args),
        Command::Inspect(args) => inspect::inspect(&args),
        Command::Annotate(args) => annotate::annotate(&args),
        Command::Import(cmd) => import::import_cmd(cmd),
        Command::Export(cmd) => import::export_cmd(cmd),
        Command::Generate(args) => generate::generate(&args),
        Command::Dataset(DatasetCmd::Merge(args)) => generate::merge(&args),
        Command::Dataset(DatasetCmd::FromBundles(args)) => generate::from_bundles(&args),
        Command::Deploy(args) => deploy::deploy(&args),
        Command::Serve(args) => serve::serve(&args),
        Command::Driver(cmd) => driver::driver(&cmd),
        Command::Camera(cmd) => camera::camera(&cmd),
        Command::Record(args) => record::record(&args),
        Command::Eval(EvalCmd::Fidelity(args)) => generate::eval_fidelity(&args),
        Command::Eval(EvalCmd::Policy(args)) => deploy::eval_policy(&args),
        Command::Eval(EvalCmd::Clouds(args)) => cli::cloud::eval(&args),
        Command::Bench(BenchCmd::Generate(args)) => generate::bench_generate(&args),
        Command::Bench(BenchCmd::Deploy(args)) => deploy::bench_deploy(&args),
        Command::Policy(cmd) => policy::policy(&cmd),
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
