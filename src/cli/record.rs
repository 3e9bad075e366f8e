//! `r2rgen record`: record a demonstration on the robot into a source
//! bundle (recording, empty scene, a wrist camera's sweep) through the
//! driver traits; the sim backend (and a rig's drivers against their fakes)
//! has a scripted hand move the arm, hardware has a person at the terminal.

use std::path::PathBuf;
use std::sync::mpsc::{Receiver, TryRecvError};
use std::time::Duration;

use anyhow::anyhow;
use clap::{Args, ValueEnum};

use r2rgen::drivers::sim::SimBackend;
use r2rgen::drivers::{CameraDriver, Clock, RobotDriver, VirtualClock, WallClock};
use r2rgen::runtime::StopHandle;
use r2rgen::runtime::record::{
    MovePurpose, Moves, Operator, Prompt, RecordConfig, RecordError, RecordPhase, SimOperator,
    record_demonstration,
};

use super::{interrupted, print_json, user};

/// How the arm is brought back to the start pose and to the sweep poses.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum MovesArg {
    /// The person moves it (freedrive) and presses Enter; the robot never moves on its own.
    Person,
    /// r2rgen moves it (joint space, slowly) after the person presses Enter for each move.
    Robot,
}

/// Which clock the recorder runs on.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum RecordClock {
    /// Simulated time (sim backends only): as fast as the sim renders.
    Virtual,
    /// Real time.
    Wall,
}

/// `r2rgen record` arguments.
#[derive(Args)]
pub struct RecordArgs {
    /// Where frames and states come from: sim (the task's sim world, a
    /// scripted hand moving the arm), or a rig's drivers: ur5e, piper,
    /// dual_piper (hardware, or with --fake the built-in fakes over the
    /// wire protocol with the sim world and hand behind them).
    #[arg(long, default_value = "sim")]
    pub backend: String,
    /// Run a driver backend against the built-in fakes.
    #[arg(long)]
    pub fake: bool,
    /// The task (a built-in name or a task TOML): its rig, and on the sim its world; on
    /// hardware it is only written into setup.toml.
    #[arg(long, default_value = "place_bottle")]
    pub task: String,
    /// The rig: a built-in name or a rig.toml (default: the backend's on
    /// hardware, else the task's). It must be the robot the task runs on
    /// (the same rig `name`); one that is not built in is copied into the
    /// bundle's `rig/`.
    #[arg(long)]
    pub robot: Option<String>,
    /// The rig camera the frames come from (default: the task's first).
    #[arg(long)]
    pub camera: Option<String>,
    /// The bundle to write (must not exist).
    #[arg(long)]
    pub out: PathBuf,
    /// Frame rate of the recording (Hz): the policy's rate.
    #[arg(long, default_value_t = 5.0)]
    pub rate: f64,
    /// Stop the demonstration after this many frames (default: the
    /// scripted hand's plan on the sim; Enter on hardware).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Who brings the arm back to the start pose and to the sweep poses.
    #[arg(long, value_enum, default_value = "person")]
    pub moves: MovesArg,
    /// Frames whose per-pixel median is the empty scene (and each sweep view).
    #[arg(long, default_value_t = 5)]
    pub empty_frames: usize,
    /// Leave out a wrist camera's scan sweep.
    #[arg(long)]
    pub no_sweep: bool,
    /// The mobile base in the world: x,y,z (m),roll,pitch,yaw (rad);
    /// default: docked as in the sim (the table top at z = 0, its near
    /// edge in front of the robot), where the built-in tasks' regions are.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub base_pose: Vec<f64>,
    /// The lift's position (metres) on a rig with a lift (hardware: the
    /// drivers do not report it; default the rig's). The sim knows its own.
    #[arg(long)]
    pub lift: Option<f64>,
    /// Seed of the sim's layout and sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The clock (default: virtual on sim backends, wall on hardware).
    #[arg(long, value_enum)]
    pub clock: Option<RecordClock>,
    /// The UR controller, HOST or HOST:RTDE_PORT (ur5e hardware).
    #[arg(long)]
    pub host: Option<String>,
    /// The controller's script port when not 30003 (URSim with remapped ports).
    #[arg(long)]
    pub script_port: Option<u16>,
    /// The controller's dashboard port when not 29999.
    #[arg(long)]
    pub dashboard_port: Option<u16>,
    /// The WSG-50, HOST or HOST:PORT (ur5e hardware; default: --host, port 1000).
    #[arg(long)]
    pub gripper: Option<String>,
    /// CAN interfaces, one per arm (piper / dual_piper hardware).
    #[arg(long, value_delimiter = ',')]
    pub can: Vec<String>,
    /// The camera service (iceoryx2) on hardware (default r2rgen/camera/CAMERA).
    #[arg(long)]
    pub camera_service: Option<String>,
    /// iceoryx2 root directory of the camera service.
    #[arg(long)]
    pub iox_root: Option<PathBuf>,
    /// iceoryx2 shared-memory file prefix of the camera service.
    #[arg(long)]
    pub iox_prefix: Option<String>,
}

/// `r2rgen record`.
/// `--base-pose x,y,z,roll,pitch,yaw` as `world_from_mobile_base`; none:
/// docked as in the sim (the table top at z = 0), where the built-in
/// tasks' regions are.
pub fn base_pose(p: &[f64], rig: &r2rgen::robot::Rig) -> anyhow::Result<nalgebra::Isometry3<f64>> {
    if p.is_empty() {
        return Ok(
            r2rgen::sim::SimRobot::docked(rig.clone(), &r2rgen::sim::TableSpec::default())
                .map_err(user)?
                .world_from_mobile_base,
        );
    }
    if p.len() != 6 {
        return Err(user(anyhow!(
            "--base-pose: {} numbers; give x,y,z,roll,pitch,yaw (m, rad)",
            p.len()
        )));
    }
    if p.iter().any(|v| !v.is_finite()) {
        return Err(user(anyhow!("--base-pose {p:?}: not finite")));
    }
    Ok(r2rgen::geom::iso_from_xyz_rpy(
        [p[0], p[1], p[2]],
        [p[3], p[4], p[5]],
    ))
}

pub fn record(a: &RecordArgs) -> anyhow::Result<()> {
    if a.out.exists() {
        return Err(user(anyhow!(
            "--out {}: already exists; choose a new directory",
            a.out.display()
        )));
    }
    if !["sim", "ur5e", "piper", "dual_piper"].contains(&a.backend.as_str()) {
        return Err(user(anyhow!(
            "--backend {}: expected sim, ur5e, piper or dual_piper",
            a.backend
        )));
    }
    let task = super::generate::load_task(&a.task)
        .map_err(|e| user(anyhow!("--task {}: {e:#}", a.task)))?;
    // --robot, else the backend's rig on hardware, else the task's
    let rig = match (&a.robot, a.backend.as_str()) {
        (Some(r), _) => super::load_rig(r, "--robot")?,
        (None, "sim") => super::load_rig(&task.robot, &format!("task {} robot", task.name))?,
        (None, backend) => super::load_rig(backend, "--backend")?,
    };
    super::check_task_rig(&task, &rig, "--robot")?;
    if a.backend != "sim" && rig.name != a.backend {
        return Err(user(anyhow!(
            "--backend {}: drives a {} rig, and the rig is '{}' ({})",
            a.backend,
            a.backend,
            rig.name,
            rig.source.display()
        )));
    }
    let camera = a
        .camera
        .clone()
        .unwrap_or_else(|| task.cameras.first().cloned().unwrap_or_default());
    rig.camera_index(&camera)
        .map_err(|e| user(anyhow!("--camera {camera}: rig {}: {e}", rig.name)))?;
    let sim = a.backend == "sim" || a.fake;
    if sim && a.lift.is_some() {
        return Err(user(anyhow!(
            "--lift: the sim knows its own lift; --lift is for hardware, whose drivers do not report it"
        )));
    }
    let clock = a.clock.unwrap_or(if sim && a.backend != "ur5e" {
        RecordClock::Virtual
    } else {
        RecordClock::Wall
    });
    if !sim && matches!(clock, RecordClock::Virtual) {
        return Err(user(anyhow!(
            "--clock virtual: hardware records in real time (--clock wall)"
        )));
    }
    if a.backend == "ur5e" && matches!(clock, RecordClock::Virtual) {
        return Err(user(anyhow!(
            "--clock virtual: the ur5e backend talks to its controller in real time (--clock wall)"
        )));
    }
    let mut cfg = RecordConfig::new(rig.clone(), &camera);
    cfg.task = Some(task.name.clone());
    cfg.rate_hz = a.rate;
    cfg.max_frames = a.frames;
    cfg.lift = a.lift;
    cfg.empty_frames = a.empty_frames;
    cfg.sweep = !a.no_sweep;
    cfg.moves = match a.moves {
        MovesArg::Person => Moves::Person,
        MovesArg::Robot => Moves::Robot,
    };
    cfg.world_from_mobile_base = base_pose(&a.base_pose, &rig)?;
    let stop = StopHandle::new();
    let watcher = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            while !r2rgen::interrupt::requested() {
                std::thread::sleep(Duration::from_millis(20));
                if stop.pending().is_some() {
                    return;
                }
            }
            stop.request("interrupted (Ctrl-C)");
        })
    };
    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_message(format!(
        "recording {} on {} ({camera})",
        task.name, a.backend
    ));
    let mut progress = |p: RecordPhase| {
        bar.set_message(match p {
            RecordPhase::Frame(k) => format!("demonstration: frame {k}"),
            RecordPhase::EmptyScene => "empty scene captured".into(),
            RecordPhase::SweepView(k) => format!("scan sweep: view {k}"),
        });
        bar.tick();
    };
    let t0 = std::time::Instant::now();
    let result = if sim {
        let servo_hz = if a.backend.contains("piper") {
            200.0
        } else {
            500.0
        };
        let layout = task.sample_layout(a.seed).map_err(user)?;
        let mut b = SimBackend::new(task.clone(), rig.clone(), layout, &camera, servo_hz);
        b.seed = a.seed;
        if !a.base_pose.is_empty() {
            // the sim's robot stands where --base-pose says
            b.world_from_mobile_base = Some(cfg.world_from_mobile_base);
        }
        match clock {
            RecordClock::Virtual => {
                let c = VirtualClock::default();
                run_sim(a, &mut cfg, b, c, &stop, &mut progress)
            }
            RecordClock::Wall => {
                let c = WallClock::default();
                run_sim(a, &mut cfg, b, c, &stop, &mut progress)
            }
        }
    } else {
        run_hardware(a, &cfg, &stop, &mut progress)
    };
    bar.finish_and_clear();
    stop.request("done");
    let _ = watcher.join();
    let demo = match result {
        Ok(d) => d,
        Err(RecordError::Interrupted(_)) if r2rgen::interrupt::requested() => {
            return Err(interrupted());
        }
        Err(e @ RecordError::Driver(_)) => return Err(anyhow!("{e}")),
        Err(e) => return Err(user(anyhow!("{e}"))),
    };
    demo.write(&a.out)
        .map_err(|e| user(anyhow!("--out {}: {e}", a.out.display())))?;
    let frames = &demo.recording.frames;
    let px: usize = frames.iter().map(|f| f.depth_mm.len()).sum();
    let valid = frames
        .iter()
        .map(|f| f.depth_mm.iter().filter(|d| **d > 0).count())
        .sum::<usize>() as f64
        / px.max(1) as f64;
    let missing = demo.missing();
    eprintln!(
        "recorded {} frames into {}; before `r2rgen generate` it still needs:",
        frames.len(),
        a.out.display()
    );
    for m in &missing {
        eprintln!("  - {m}");
    }
    print_json(&serde_json::json!({
        "out": a.out,
        "backend": a.backend,
        "fake": a.fake,
        "task": task.name,
        "camera": camera,
        "rate_hz": a.rate,
        "stats": demo.stats,
        "valid_depth_fraction": valid,
        "seconds": t0.elapsed().as_secs_f64(),
        "missing": missing,
    }))
}

/// The sim world (or a rig's drivers against the fakes with the sim body
/// behind them) with the scripted hand.
fn run_sim<C: Clock + Clone + 'static>(
    a: &RecordArgs,
    cfg: &mut RecordConfig,
    b: SimBackend,
    clock: C,
    stop: &StopHandle,
    progress: &mut dyn FnMut(RecordPhase),
) -> Result<r2rgen::runtime::record::RecordedDemo, RecordError> {
    let rig = b.rig.clone();
    let servo_hz = b.servo_hz;
    let (mut cam, sim_robot, probe) = b.build(clock.clone())?;
    let (w, lift) = probe.world_from_mobile_base();
    if a.base_pose.is_empty() {
        cfg.world_from_mobile_base = w;
    }
    cfg.lift = Some(lift);
    let (mut robot, _fakes) = super::deploy::fake_drivers(
        &a.backend, &rig, servo_hz, sim_robot, &clock,
    )
    .map_err(|e| RecordError::Config {
        field: "backend",
        why: format!("{e:#}"),
    })?;
    let mut op = SimOperator::new(probe)?;
    let mut clock = clock;
    let out = record_demonstration(
        cfg,
        &mut cam,
        robot.as_mut(),
        &mut clock,
        &mut op,
        stop,
        progress,
    );
    let _ = robot.deactivate();
    out
}

/// A rig's real drivers, the camera service, a person at the terminal.
fn run_hardware(
    a: &RecordArgs,
    cfg: &RecordConfig,
    stop: &StopHandle,
    progress: &mut dyn FnMut(RecordPhase),
) -> Result<r2rgen::runtime::record::RecordedDemo, RecordError> {
    let clock = WallClock::default();
    let mut robot = hardware_robot(a, cfg, &clock)?;
    let mut cam = camera_service(a, cfg, &clock)?;
    let mut op = TerminalOperator::new(stop.clone());
    let mut c = clock;
    let out = record_demonstration(
        cfg,
        cam.as_mut(),
        robot.as_mut(),
        &mut c,
        &mut op,
        stop,
        progress,
    );
    let _ = robot.deactivate();
    out
}

fn config(field: &'static str, why: impl Into<String>) -> RecordError {
    RecordError::Config {
        field,
        why: why.into(),
    }
}

/// The `[hardware]` table the flags describe.
fn hardware_section(a: &RecordArgs) -> r2rgen::runtime::config::HardwareSection {
    r2rgen::runtime::config::HardwareSection {
        host: a.host.clone(),
        script_port: a.script_port,
        dashboard_port: a.dashboard_port,
        gripper: a.gripper.clone(),
        can: a.can.clone(),
        camera_service: a.camera_service.clone(),
        iox_root: a
            .iox_root
            .as_ref()
            .map(|p| p.to_string_lossy().into_owned()),
        iox_prefix: a.iox_prefix.clone(),
        ..Default::default()
    }
}

fn hardware_robot(
    a: &RecordArgs,
    cfg: &RecordConfig,
    clock: &WallClock,
) -> Result<Box<dyn RobotDriver>, RecordError> {
    let servo_hz = if a.backend.contains("piper") {
        200.0
    } else {
        500.0
    };
    super::hw::robot(&a.backend, &cfg.rig, &hardware_section(a), servo_hz, clock)
        .map_err(|e| config("backend", e))
}

fn camera_service(
    a: &RecordArgs,
    cfg: &RecordConfig,
    clock: &WallClock,
) -> Result<Box<dyn CameraDriver>, RecordError> {
    super::hw::camera(&cfg.rig, &cfg.camera, &hardware_section(a), clock)
        .map_err(|e| config("camera", e))
}

/// A person at the terminal: prompts on stderr, Enter on stdin.
struct TerminalOperator {
    lines: Receiver<Option<String>>,
    stop: StopHandle,
}

impl TerminalOperator {
    fn new(stop: StopHandle) -> Self {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let stdin = std::io::stdin();
            loop {
                let mut s = String::new();
                match stdin.read_line(&mut s) {
                    Ok(0) | Err(_) => {
                        let _ = tx.send(None);
                        return;
                    }
                    Ok(_) => {
                        if tx.send(Some(s)).is_err() {
                            return;
                        }
                    }
                }
            }
        });
        Self { lines: rx, stop }
    }

    /// Waits for Enter; `confirm`: a closed stdin is a refusal, not a yes.
    fn enter(&mut self, confirm: bool) -> Result<(), RecordError> {
        loop {
            if let Some(s) = self.stop.pending() {
                return Err(RecordError::Interrupted(s.reason));
            }
            match self.lines.recv_timeout(Duration::from_millis(50)) {
                Ok(Some(_)) => return Ok(()),
                Ok(None) | Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    return if confirm {
                        Err(RecordError::Interrupted(
                            "stdin closed: nobody confirmed the robot's move".into(),
                        ))
                    } else {
                        Ok(())
                    };
                }
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            }
        }
    }
}

fn purpose(p: MovePurpose) -> String {
    match p {
        MovePurpose::StartPose => "back to the first frame's pose (for the empty scene)".into(),
        MovePurpose::SweepView { index, of } => format!("to scan-sweep view {}/{of}", index + 1),
    }
}

impl Operator for TerminalOperator {
    fn ready(&mut self, prompt: &Prompt<'_>) -> Result<(), RecordError> {
        match prompt {
            Prompt::Demonstration {
                rate_hz,
                max_frames,
            } => {
                eprintln!(
                    "Put the robot in freedrive (or start the teleoperation program). Recording at {rate_hz} Hz starts on Enter and ends on Enter{}; Ctrl-C discards it.",
                    max_frames
                        .map(|n| format!(" or after {n} frames"))
                        .unwrap_or_default()
                );
                self.enter(false)
            }
            Prompt::MoveArm {
                purpose: p,
                joints,
                widths,
                base_from_ee,
                error_rad,
            } => {
                if let Some(e) = error_rad {
                    eprintln!("not there yet: {e:.3} rad off; move closer and press Enter");
                }
                eprintln!("Move the arm {}, then press Enter:", purpose(*p));
                for (k, ((q, w), t)) in joints.iter().zip(*widths).zip(*base_from_ee).enumerate() {
                    let x = t.translation.vector;
                    eprintln!(
                        "  arm {k}: joints [{}] rad, gripper {:.1} mm, TCP at ({:.3}, {:.3}, {:.3}) m in its base",
                        q.iter()
                            .map(|v| format!("{v:.3}"))
                            .collect::<Vec<_>>()
                            .join(", "),
                        w * 1e3,
                        x.x,
                        x.y,
                        x.z
                    );
                }
                self.enter(false)
            }
            Prompt::RobotMove { purpose: p, .. } => {
                eprintln!(
                    "r2rgen will move the arm {} slowly; clear the workspace and press Enter (Ctrl-C stops it)",
                    purpose(*p)
                );
                self.enter(true)
            }
            Prompt::ClearTable => {
                eprintln!(
                    "Take every object off the table (leave the arm where it is), then press Enter"
                );
                self.enter(false)
            }
        }
    }

    fn demonstration_over(&mut self, _frame: usize) -> Result<bool, RecordError> {
        match self.lines.try_recv() {
            Ok(_) => Ok(true),
            Err(TryRecvError::Empty) => Ok(false),
            Err(TryRecvError::Disconnected) => Ok(false),
        }
    }
}
