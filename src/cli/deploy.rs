//! `r2rgen deploy`: the deploy loop on a backend with a policy: the `sim`
//! backend (on a virtual clock, or in real time on the wall clock with
//! perception and inference on their own threads) with the `expert` policy
//! (the whole loop without hardware or a trained model) or an iDP3 model
//! directory. Settings come from a deploy config (`--config`,
//! `configs/deploy/*.toml`, defaults built in); flags override it.

use std::path::{Path, PathBuf};

use anyhow::anyhow;
use clap::Args;
use r2rgen::camera::CameraAwareProcessor;
use r2rgen::dataset::{Rotation, StateLayout};
use r2rgen::drivers::sim::SimBackend;
use r2rgen::drivers::{Clock, VirtualClock, WallClock};
use r2rgen::policy::{Device, LoadOptions, Policy, PolicyError, PolicySpec, Precision};
use r2rgen::runtime::config::{ClockKind, DeployConfig, MergeKind};
use r2rgen::runtime::expert::ExpertPolicy;
use r2rgen::runtime::idp3::Idp3Policy;
use r2rgen::runtime::log::DeployLog;
use r2rgen::runtime::{ChunkPolicy, DeployLoop, EpisodeOutcome, Percentiles, Progress, StopHandle};

use super::{print_json, user};

/// `r2rgen deploy` arguments; each flag overrides the config's field.
#[derive(Args, Clone, Default)]
pub struct DeployArgs {
    /// A deploy config (configs/deploy/*.toml); default: the built-in one
    /// (configs/deploy/ur5e.toml spells it out).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Backend: sim, or the rig's drivers: ur5e (RTDE + WSG-50), piper or
    /// dual_piper (CAN), on hardware (an iDP3 model, the wall clock, the
    /// camera through its iceoryx2 service, one episode) or with --fake.
    #[arg(long)]
    pub backend: Option<String>,
    /// A driver backend against the built-in fakes (the real driver over
    /// its wire protocol, the sim world behind the fakes, the sim camera).
    #[arg(long)]
    pub fake: bool,
    /// ur5e hardware: the controller, HOST or HOST:RTDE_PORT (hardware.host).
    #[arg(long)]
    pub host: Option<String>,
    /// ur5e hardware: the WSG-50, HOST or HOST:PORT (hardware.gripper).
    #[arg(long)]
    pub gripper: Option<String>,
    /// piper / dual_piper hardware: CAN interfaces, one per arm (hardware.can).
    #[arg(long, value_delimiter = ',')]
    pub can: Vec<String>,
    /// Hardware: the iceoryx2 camera service (hardware.camera_service;
    /// default r2rgen/camera/CAMERA).
    #[arg(long)]
    pub camera_service: Option<String>,
    /// Hardware: the camera service's iceoryx2 root directory (hardware.iox_root).
    #[arg(long)]
    pub iox_root: Option<String>,
    /// Hardware: the camera service's iceoryx2 file prefix (hardware.iox_prefix).
    #[arg(long)]
    pub iox_prefix: Option<String>,
    /// Policy: expert (the sim's scripted expert through the chunked
    /// interface) or an iDP3 model directory (tools/idp3_export.py).
    #[arg(long)]
    pub policy: Option<String>,
    /// State/action rotation of the rows (the dataset's): rotvec_home, rot6d, quat.
    #[arg(long)]
    pub rotation: Option<String>,
    /// Intra-op threads of an iDP3 model.
    #[arg(long)]
    pub threads: Option<usize>,
    /// UNet weights of an iDP3 model: f16 (default: r2rgen's half-precision UNet, checked against f32 at load), f32, int8, int4.
    #[arg(long)]
    pub precision: Option<String>,
    /// Where onnxruntime runs an iDP3 model: cpu (default), cuda[:N], tensorrt[:N] (onnxruntime-gpu; there the precision is f32, int8 or int4).
    #[arg(long)]
    pub device: Option<String>,
    /// Task (built-in name or task TOML).
    #[arg(long)]
    pub task: Option<String>,
    /// Camera (default: the task's first).
    #[arg(long)]
    pub camera: Option<String>,
    /// Episodes, each from a layout sampled from the seed.
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Seed of the layouts and the sensor noise.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Clock: virtual (deterministic, as fast as possible) or wall (real time).
    #[arg(long)]
    pub clock: Option<String>,
    /// Simulated inference time per chunk (ms, virtual clock).
    #[arg(long)]
    pub latency_ms: Option<f64>,
    /// Merge rule of chunks: latest_only or ensemble.
    #[arg(long)]
    pub merge: Option<String>,
    /// Longest episode (ticks at the policy rate).
    #[arg(long)]
    pub max_ticks: Option<usize>,
    /// Write each episode's deployment log as DIR/episode_NNNN.mcap (Foxglove).
    #[arg(long, value_name = "DIR")]
    pub log: Option<PathBuf>,
    /// Actions per expert chunk (Ta).
    #[arg(long)]
    pub chunk: Option<usize>,
    /// Replay a deployment log (`--log`'s episode_NNNN.mcap) through the
    /// loop: its frames and states, its chunks (or `--policy MODEL` on its
    /// frames), its config (flags override); every command is compared
    /// with the recorded one; exit 1 when they differ. Or a source bundle
    /// (a directory): its frames and states open loop, the policy (a model,
    /// default its recorded actions) compared with the recorded actions.
    #[arg(long, value_name = "LOG.mcap|BUNDLE")]
    pub replay: Option<PathBuf>,
    /// With `--replay BUNDLE`: which of its recordings (0-based).
    #[arg(long, default_value_t = 0)]
    pub recording: usize,
}

/// The config with the flags applied; the path names it in errors.
pub(super) fn resolve(a: &DeployArgs) -> anyhow::Result<(DeployConfig, PathBuf)> {
    let (mut c, path) = match &a.config {
        Some(p) => (DeployConfig::load(p).map_err(user)?, p.clone()),
        None => (
            DeployConfig::default(),
            PathBuf::from("<built-in deploy config>"),
        ),
    };
    apply_flags(&mut c, a)?;
    Ok((c, path))
}

/// Each flag given overrides its field of `c`.
fn apply_flags(c: &mut DeployConfig, a: &DeployArgs) -> anyhow::Result<()> {
    if let Some(v) = &a.backend {
        c.backend = v.clone();
    }
    if a.fake {
        c.hardware.fake = true;
    }
    let h = &mut c.hardware;
    for (field, v) in [
        (&mut h.host, &a.host),
        (&mut h.gripper, &a.gripper),
        (&mut h.camera_service, &a.camera_service),
        (&mut h.iox_root, &a.iox_root),
        (&mut h.iox_prefix, &a.iox_prefix),
    ] {
        if v.is_some() {
            field.clone_from(v);
        }
    }
    if !a.can.is_empty() {
        h.can.clone_from(&a.can);
    }
    if let Some(v) = &a.policy {
        c.policy = v.clone();
    }
    if let Some(v) = &a.rotation {
        c.rotation = Some(v.clone());
    }
    if let Some(v) = a.threads {
        c.threads = v;
    }
    if let Some(v) = &a.precision {
        c.precision = v.clone();
    }
    if let Some(v) = &a.device {
        c.device = v.clone();
    }
    if let Some(v) = &a.task {
        c.task = v.clone();
        c.rig = None; // the flag's task brings its own robot
        c.camera = None;
    }
    if let Some(v) = &a.camera {
        c.camera = Some(v.clone());
    }
    if let Some(v) = a.episodes {
        c.episodes = v;
    }
    if let Some(v) = a.seed {
        c.seed = v;
    }
    if let Some(v) = &a.clock {
        c.clock = match v.as_str() {
            "virtual" => ClockKind::Virtual,
            "wall" => ClockKind::Wall,
            _ => return Err(user(anyhow!("--clock {v}: expected virtual or wall"))),
        };
    }
    if let Some(v) = a.latency_ms {
        if !(0.0..60_000.0).contains(&v) {
            return Err(user(anyhow!("--latency-ms {v}: need 0 to 60000")));
        }
        c.loop_.inference_latency_ms = v;
    }
    if let Some(v) = &a.merge {
        c.loop_.merge = match v.as_str() {
            "latest_only" => MergeKind::LatestOnly,
            "ensemble" => MergeKind::Ensemble,
            _ => {
                return Err(user(anyhow!(
                    "--merge {v}: expected latest_only or ensemble"
                )));
            }
        };
    }
    if let Some(v) = a.max_ticks {
        c.loop_.max_ticks = v;
    }
    if let Some(v) = a.chunk {
        c.chunk = v;
    }
    Ok(())
}

/// Runs `r2rgen deploy`: per-episode lines on stderr, JSON on stdout.
pub fn deploy(a: &DeployArgs) -> anyhow::Result<()> {
    if let Some(file) = &a.replay {
        if file.is_dir() {
            if !file.join("setup.toml").exists() {
                // a directory of logs (deploy --log DIR) is the usual mix-up
                let mut logs: Vec<String> = std::fs::read_dir(file)
                    .map(|d| {
                        d.filter_map(|e| e.ok())
                            .map(|e| e.file_name().to_string_lossy().into_owned())
                            .filter(|n| n.ends_with(".mcap"))
                            .collect()
                    })
                    .unwrap_or_default();
                logs.sort();
                return Err(user(anyhow!(
                    "--replay {}: a directory without setup.toml, so not a source bundle; --replay takes a deployment log (a .mcap file) or a bundle{}",
                    file.display(),
                    match logs.first() {
                        Some(l) => format!(
                            ": it holds {} log(s), e.g. --replay {}",
                            logs.len(),
                            file.join(l).display()
                        ),
                        None => String::new(),
                    }
                )));
            }
            return replay_bundle(a, file);
        }
        return replay(a, file);
    }
    let (c, task, episodes) = run(a)?;
    let successes = episodes.iter().filter(|e| e.success == Some(true)).count();
    if episodes.iter().all(|e| e.success.is_some()) {
        eprintln!("{task}: {successes}/{} episodes succeeded", episodes.len());
    } else {
        eprintln!(
            "{task}: {} episodes on hardware (success is the person's to judge)",
            episodes.len()
        );
    }
    print_json(&serde_json::json!({
        "task": task,
        "config": c,
        "successes": successes,
        "episodes": episodes,
    }))?;
    ended_well(&episodes)
}

/// Exit 1, after the report, when an episode ended holding or faulted (a
/// safety limit, a stale frame, a driver error): the robot did not finish
/// what it was asked, whatever the task's predicate says.
fn ended_well(episodes: &[Episode]) -> anyhow::Result<()> {
    use r2rgen::runtime::LoopState;
    let bad: Vec<String> = episodes
        .iter()
        .filter(|e| matches!(e.outcome.state, LoopState::Holding | LoopState::Faulted))
        .map(|e| {
            let why = e
                .outcome
                .transitions
                .last()
                .map(|t| t.reason.as_str())
                .unwrap_or("no reason recorded");
            let state = format!("{:?}", e.outcome.state).to_lowercase();
            format!("episode {} ended {state}: {why}", e.episode)
        })
        .collect();
    match bad.first() {
        None => Ok(()),
        Some(first) => Err(anyhow!(
            "{} of {} episode(s) did not end stopped; {first}",
            bad.len(),
            episodes.len()
        )),
    }
}

/// Runs `r2rgen bench deploy`: the episodes of [`deploy`] (on the wall
/// clock unless `--clock` says otherwise), then the loop's figures.
pub fn bench_deploy(a: &DeployArgs) -> anyhow::Result<()> {
    let mut a = a.clone();
    a.clock.get_or_insert_with(|| "wall".into());
    let (c, task, episodes) = run(&a)?;
    let cat = |f: Figure| -> Vec<String> {
        episodes
            .iter()
            .map(|e| {
                let p = f(&e.outcome);
                if p.n == 0 {
                    "no sample".to_string()
                } else {
                    format!("{:.3} / {:.3} / {:.3}", p.p50, p.p99, p.max)
                }
            })
            .collect()
    };
    println!(
        "r2rgen bench deploy: {task}, policy {}, {:?} clock, {} episodes, control thread {}, built {}",
        c.policy,
        c.clock,
        episodes.len(),
        match (c.loop_.realtime_priority, c.loop_.lock_memory) {
            (0, false) => "at normal priority".to_string(),
            (p, m) => format!(
                "asking for {}{} (granted or refused: see the log line)",
                if p > 0 {
                    format!("SCHED_FIFO {p}")
                } else {
                    "normal priority".into()
                },
                if m { " and locked memory" } else { "" }
            ),
        },
        if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        }
    );
    println!(
        "| figure (ms: p50 / p99 / max) | {} |",
        (0..episodes.len())
            .map(|e| format!("episode {e}"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    println!("|---|{}", "---|".repeat(episodes.len()));
    let rows: [(&str, Figure); 9] = [
        (
            "control thread per tick (state + every servo period)",
            |o| &o.timings.control_ms,
        ),
        (
            "one servo period (interpolation, safety filter, IK, command)",
            |o| &o.timings.servo_ms,
        ),
        (
            "the driver's command call in it (sim: stepping the world)",
            |o| &o.timings.command_ms,
        ),
        ("capture (frame + robot state)", |o| &o.timings.capture_ms),
        ("processing (depth to the policy cloud)", |o| {
            &o.timings.processing_ms
        }),
        ("observe (policy encoding)", |o| &o.timings.observe_ms),
        ("predict (inference alone)", |o| &o.timings.predict_ms),
        ("observation to chunk (loop clock)", |o| {
            &o.timings.inference_ms
        }),
        ("frame to first command (loop clock)", |o| {
            &o.timings.obs_to_command_ms
        }),
    ];
    for (name, f) in rows {
        println!("| {name} | {} |", cat(f).join(" | "));
    }
    let late: Vec<String> = episodes
        .iter()
        .map(|e| format!("{} of {}", e.outcome.overruns, e.outcome.commands))
        .collect();
    println!(
        "| servo periods started > 1 period late | {} |",
        late.join(" | ")
    );
    let ok: Vec<String> = episodes
        .iter()
        .map(|e| {
            format!(
                "{} ({:?})",
                match e.success {
                    Some(true) => "success",
                    Some(false) => "failed",
                    None => "ended",
                },
                e.outcome.state
            )
        })
        .collect();
    println!("| outcome | {} |", ok.join(" | "));
    Ok(())
}

/// A deploy run, resolved and checked.
pub(super) struct Plan {
    pub c: DeployConfig,
    pub task: r2rgen::sim::task::TaskSpec,
    pub rig: r2rgen::robot::Rig,
    pub camera: String,
    pub profile: r2rgen::camera::CameraProfile,
    pub config: r2rgen::runtime::LoopConfig,
    pub servo_hz: f64,
    pub model: Option<PathBuf>,
    pub rotation: Rotation,
}

/// The rows' rotation representation: the config's or flag's when given
/// (checked against the model's `policy.json` `rotation`), else the
/// model's, else the one representation whose width for `arms` arms is the
/// model's `state_dim`; `rotvec_home` for the expert.
fn resolve_rotation(
    c: &DeployConfig,
    model: Option<&Path>,
    arms: usize,
    at: &dyn Fn(&str, String) -> anyhow::Error,
) -> anyhow::Result<Rotation> {
    let given = c
        .rotation
        .as_deref()
        .map(|r| {
            Rotation::parse(r).ok_or_else(|| {
                at(
                    "rotation",
                    format!("{r}: expected rotvec_home, rot6d or quat"),
                )
            })
        })
        .transpose()?;
    let Some(dir) = model else {
        return Ok(given.unwrap_or_default());
    };
    let spec = PolicySpec::load(dir).map_err(user)?;
    // a model whose rows fit no representation for this rig's arms is a
    // model for another robot: say so, not which widths would fit
    let w = spec.state_dim;
    let fits = |k: usize| Rotation::ALL.iter().any(|r| k * (4 + r.dims()) == w);
    if !fits(arms) {
        let other: Vec<String> = (1..=4)
            .filter(|k| fits(*k))
            .map(|k| {
                let names: Vec<&str> = Rotation::ALL
                    .iter()
                    .filter(|r| k * (4 + r.dims()) == w)
                    .map(|r| r.name())
                    .collect();
                format!("{k} arm(s) in {}", names.join(" or "))
            })
            .collect();
        return Err(at(
            "policy",
            format!(
                "{} is a model for another robot: its state rows are {w} wide ({}), and this task's rig has {arms} arm(s) (rows rotvec_home {}, rot6d {}, quat {}); use a model trained on a dataset of this rig, or the task it was trained for",
                dir.display(),
                if other.is_empty() {
                    "no arm count fits".to_string()
                } else {
                    other.join(", ")
                },
                arms * 7,
                arms * 10,
                arms * 8
            ),
        ));
    }
    match (given, spec.rotation) {
        (Some(g), Some(m)) if g != m => Err(at(
            "rotation",
            format!(
                "{}, but {} was trained on {} rows (its policy.json rotation)",
                g.name(),
                dir.display(),
                m.name()
            ),
        )),
        (Some(g), _) => Ok(g),
        (None, Some(m)) => Ok(m),
        (None, None) => Rotation::of_row_width(spec.state_dim, arms).ok_or_else(|| {
            at(
                "rotation",
                format!(
                    "unset, and {}'s state rows are {} wide: no representation gives that for {arms} arm(s) \
                     (rotvec_home {}, rot6d {}, quat {})",
                    dir.display(),
                    spec.state_dim,
                    arms * 7,
                    arms * 10,
                    arms * 8
                ),
            )
        }),
    }
}

/// Checks `c` (read from `path`) into a plan.
pub(super) fn plan(c: DeployConfig, path: &Path) -> anyhow::Result<Plan> {
    let at = |field: &str, why: String| user(anyhow!("{}: {field}: {why}", path.display()));
    if !["sim", "ur5e", "piper", "dual_piper"].contains(&c.backend.as_str()) {
        return Err(at(
            "backend",
            format!(
                "{}: expected sim, ur5e, piper or dual_piper (and --replay for logs and bundles)",
                c.backend
            ),
        ));
    }
    let hardware = c.backend != "sim" && !c.hardware.fake;
    if hardware {
        if c.policy == "expert" {
            return Err(at(
                "policy",
                "expert: the expert plans from the sim's true state; on hardware give an iDP3 model directory".into(),
            ));
        }
        if c.clock == ClockKind::Virtual {
            return Err(at(
                "clock",
                "virtual: hardware runs in real time (clock = \"wall\", --clock wall)".into(),
            ));
        }
        if c.episodes != 1 {
            return Err(at(
                "episodes",
                format!(
                    "{}: on hardware each episode is one `r2rgen deploy` run (the scene is reset by hand between them): episodes = 1",
                    c.episodes
                ),
            ));
        }
    }
    if c.backend == "ur5e" && c.clock == ClockKind::Virtual {
        return Err(at(
            "clock",
            "virtual: the ur5e backend talks to its controller in real time (clock = \"wall\", --clock wall)".into(),
        ));
    }
    let model = (c.policy != "expert").then(|| PathBuf::from(&c.policy));
    if let Some(dir) = &model
        && !dir.join("policy.json").is_file()
    {
        return Err(at(
            "policy",
            format!(
                "{}: neither expert nor a model directory (no policy.json in it)",
                c.policy
            ),
        ));
    }
    if c.threads == 0 || c.threads > 64 {
        return Err(at("threads", format!("{}: need 1 to 64", c.threads)));
    }
    let Some(precision) = Precision::parse(&c.precision) else {
        return Err(at(
            "precision",
            format!("{:?}: expected f16, f32, int8 or int4", c.precision),
        ));
    };
    let Some(device) = Device::parse(&c.device) else {
        return Err(at(
            "device",
            format!(
                "{:?}: expected cpu, cuda, cuda:N, tensorrt or tensorrt:N",
                c.device
            ),
        ));
    };
    if let Some(why) = device.refuses(precision) {
        return Err(at(
            "precision",
            format!(
                "{:?}: {why} (in a config: precision = \"f32\")",
                c.precision
            ),
        ));
    }
    if c.episodes == 0 || c.episodes > 10_000 {
        return Err(at("episodes", format!("{}: need 1 to 10000", c.episodes)));
    }
    if c.chunk == 0 || c.chunk > 64 {
        return Err(at("chunk", format!("{}: need 1 to 64", c.chunk)));
    }
    let task = super::generate::load_task(&c.task)?;
    // the config's rig (a built-in name or a rig.toml), else the task's
    let rig = match &c.rig {
        Some(r) => {
            let rig = r2rgen::robot::load_rig(r, &super::ros_package_path())
                .map_err(|e| at("rig", e.to_string()))?;
            super::check_task_rig(&task, &rig, &format!("{}: rig", path.display()))?;
            rig
        }
        None => super::load_rig(&task.robot, &format!("task {} robot", task.name))?,
    };
    let arms = rig.arms.len();
    let rotation = resolve_rotation(&c, model.as_deref(), arms, &at)?;
    let mut c = c;
    c.rotation = Some(rotation.name().to_string());
    if c.backend != "sim" && c.backend != rig.name {
        return Err(at(
            "backend",
            format!("{}, but task {} runs on {}", c.backend, task.name, rig.name),
        ));
    }
    let camera = c
        .camera
        .clone()
        .or_else(|| task.cameras.first().cloned())
        .ok_or_else(|| at("camera", format!("task {} names no camera", task.name)))?;
    let cam = rig
        .camera_index(&camera)
        .map_err(|e| at("camera", format!("rig {}: {e}", rig.name)))?;
    let profile = rig.cameras[cam].profile.clone();
    let config = c.loop_config(&rig, path).map_err(user)?;
    let servo_hz = c.servo_hz(&rig);
    Ok(Plan {
        c,
        task,
        rig,
        camera,
        profile,
        config,
        servo_hz,
        model,
        rotation,
    })
}

/// Runs `f` with a stop handle that Ctrl-C or SIGTERM trips: the episode
/// then stops within one servo period (the robot holds under control).
fn with_ctrl_c<T>(f: impl FnOnce(&StopHandle) -> anyhow::Result<T>) -> anyhow::Result<T> {
    let stop = StopHandle::new();
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let watcher = {
        let stop = stop.clone();
        let d = done.clone();
        std::thread::spawn(move || {
            while !d.load(std::sync::atomic::Ordering::SeqCst) {
                if r2rgen::interrupt::requested() {
                    stop.request("interrupted (Ctrl-C or SIGTERM)");
                }
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        })
    };
    let out = f(&stop);
    done.store(true, std::sync::atomic::Ordering::SeqCst);
    let _ = watcher.join();
    out
}

/// The episodes `a` asks for: the resolved config, the task's name, each episode.
fn run(a: &DeployArgs) -> anyhow::Result<(DeployConfig, String, Vec<Episode>)> {
    let (c, path) = resolve(a)?;
    let p = plan(c, &path)?;
    let episodes = with_ctrl_c(|stop| {
        let mut out = Vec::new();
        for e in 0..p.c.episodes {
            if r2rgen::interrupt::requested() {
                return Err(super::interrupted());
            }
            let layout = p
                .task
                .sample_layout(p.c.seed.wrapping_add(e as u64))
                .map_err(user)?;
            let ep = one_episode(&p, EpisodeRun::new(e, layout, stop, a.log.as_deref()))?;
            let stopped = ep
                .outcome
                .transitions
                .last()
                .is_some_and(|t| t.reason.starts_with("stop requested: interrupted"));
            out.push(ep);
            if stopped {
                return Err(super::interrupted());
            }
        }
        Ok(out)
    })?;
    Ok((p.c.clone(), p.task.name.clone(), episodes))
}

/// Which figure of an episode a bench row shows.
type Figure = fn(&EpisodeOutcome) -> &Percentiles;

/// One episode's result.
#[derive(serde::Serialize)]
pub(super) struct Episode {
    /// The episode's index.
    pub episode: usize,
    /// The task's success predicate at the end (sim); `None` on hardware.
    pub success: Option<bool>,
    /// The deployment log written.
    pub log: Option<PathBuf>,
    /// The loop's outcome.
    pub outcome: EpisodeOutcome,
}

/// One episode to run: what [`one_episode`] needs beyond the plan.
pub(super) struct EpisodeRun<'a> {
    /// The episode's index (its seed is the config's plus it, its log
    /// `episode_NNNN.mcap` under `log_dir`).
    pub e: usize,
    /// The seed of the layout, the noise and the policy's sampler; default
    /// the config's plus `e`.
    pub seed: Option<u64>,
    /// The objects' table poses (sim).
    pub layout: Vec<r2rgen::sim::task::TablePose>,
    /// The mobile base in the sim's world (`None`: the default dock).
    pub base: Option<nalgebra::Isometry3<f64>>,
    /// Stops the episode from another thread.
    pub stop: &'a StopHandle,
    /// The episode's deployment log.
    pub log: Option<PathBuf>,
    /// Per-episode lines on stderr.
    pub verbose: bool,
    /// A model kept loaded across episodes (a service's); `None` loads the
    /// plan's model (or builds the expert) for this episode.
    pub policy: Option<&'a mut dyn ChunkPolicy>,
    /// The loop's progress, shared with a watcher.
    pub progress: Option<Progress>,
}

impl<'a> EpisodeRun<'a> {
    /// Episode `e` at `layout`, its log in `log_dir` as `episode_NNNN.mcap`.
    fn new(
        e: usize,
        layout: Vec<r2rgen::sim::task::TablePose>,
        stop: &'a StopHandle,
        log_dir: Option<&Path>,
    ) -> Self {
        Self {
            e,
            seed: None,
            layout,
            base: None,
            stop,
            log: log_dir.map(|d| d.join(format!("episode_{e:04}.mcap"))),
            verbose: true,
            policy: None,
            progress: None,
        }
    }
}

/// Runs episode `r` of plan `p`: on the sim (or the fakes), or on the
/// rig's hardware.
pub(super) fn one_episode(p: &Plan, r: EpisodeRun<'_>) -> anyhow::Result<Episode> {
    let (c, task, rig, camera, profile) = (&p.c, &p.task, &p.rig, p.camera.as_str(), &p.profile);
    let seed = r.seed.unwrap_or(c.seed.wrapping_add(r.e as u64));
    if c.backend != "sim" && !c.hardware.fake {
        return hardware_episode(p, r, seed);
    }
    let mut backend = SimBackend::new(task.clone(), rig.clone(), r.layout, camera, p.servo_hz);
    backend.seed = seed;
    backend.world_from_mobile_base = r.base;
    let (mut clock, mut cam, mut robot, probe, _fakes): (Box<dyn Clock>, _, _, _, _) = match c.clock
    {
        ClockKind::Virtual => {
            let clock = VirtualClock::default();
            let (cam, sim, probe) = backend.build(clock.clone())?;
            let (robot, fakes) = drivers(p, sim, &clock)?;
            (Box::new(clock), cam, robot, probe, fakes)
        }
        ClockKind::Wall => {
            let clock = WallClock::default();
            let (cam, sim, probe) = backend.build(clock.clone())?;
            let (robot, fakes) = drivers(p, sim, &clock)?;
            (Box::new(clock), cam, robot, probe, fakes)
        }
    };
    let layout = StateLayout::for_rig(rig, p.rotation);
    let processing = profile.processing();
    let points = processing.points;
    let processor = CameraAwareProcessor::new(profile.intrinsics, processing).map_err(user)?;
    let mut owned: Box<dyn ChunkPolicy>;
    let policy: &mut dyn ChunkPolicy = match (r.policy, &p.model) {
        (Some(kept), _) => kept,
        (None, None) => {
            owned = Box::new(ExpertPolicy::new(&probe, &layout, c.chunk)?);
            owned.as_mut()
        }
        (None, Some(dir)) => {
            owned = load_model(dir, c, &layout, &processor, seed)?;
            owned.as_mut()
        }
    };
    let mut lp = DeployLoop::new(p.config.clone(), rig, layout, processor, points);
    lp.stop = r.stop.clone();
    if let Some(g) = r.progress {
        lp.progress = g;
    }
    let mut log = match &r.log {
        Some(path) => Some(create_log(path, c, rig, camera)?),
        None => None,
    };
    let out = lp.run_logged(
        &mut cam,
        robot.as_mut(),
        policy,
        clock.as_mut(),
        log.as_mut(),
    )?;
    let log_path = match log {
        Some(l) => Some(l.finish()?),
        None => None,
    };
    let success = probe.succeeded();
    if r.verbose {
        print_episode(r.e, Some(success), &out);
    }
    Ok(Episode {
        episode: r.e,
        success: Some(success),
        log: log_path,
        outcome: out,
    })
}

/// Episode `r` of plan `p` on the rig's hardware: the real driver on the
/// `[hardware]` devices, the camera from its iceoryx2 service, the model,
/// the wall clock. Nobody knows the task's success but the person watching:
/// `success` is then `None`.
fn hardware_episode(p: &Plan, r: EpisodeRun<'_>, seed: u64) -> anyhow::Result<Episode> {
    let (c, rig, camera, profile) = (&p.c, &p.rig, p.camera.as_str(), &p.profile);
    let mut clock = WallClock::default();
    let mut robot = super::hw::robot(&c.backend, rig, &c.hardware, p.servo_hz, &clock)
        .map_err(|e| user(anyhow!(e)))?;
    let mut cam =
        super::hw::camera(rig, camera, &c.hardware, &clock).map_err(|e| user(anyhow!(e)))?;
    let layout = StateLayout::for_rig(rig, p.rotation);
    let processing = profile.processing();
    let points = processing.points;
    let processor = CameraAwareProcessor::new(profile.intrinsics, processing).map_err(user)?;
    let mut owned: Box<dyn ChunkPolicy>;
    let policy: &mut dyn ChunkPolicy = match (r.policy, &p.model) {
        (Some(kept), _) => kept,
        (None, Some(dir)) => {
            owned = load_model(dir, c, &layout, &processor, seed)?;
            owned.as_mut()
        }
        (None, None) => return Err(user(anyhow!("policy: hardware needs an iDP3 model"))),
    };
    // an arm that cannot be reached (a wrong address, a cable, a
    // controller off) is the user's to fix: exit 2, as in `driver check`
    if robot.lifecycle() == r2rgen::drivers::Lifecycle::Unconfigured {
        robot.connect().map_err(|e| user(anyhow!("{e}")))?;
    }
    let mut lp = DeployLoop::new(p.config.clone(), rig, layout, processor, points);
    lp.stop = r.stop.clone();
    if let Some(g) = r.progress {
        lp.progress = g;
    }
    let mut log = match &r.log {
        Some(path) => Some(create_log(path, c, rig, camera)?),
        None => None,
    };
    let out = lp.run_logged(
        cam.as_mut(),
        robot.as_mut(),
        policy,
        &mut clock,
        log.as_mut(),
    );
    let _ = robot.deactivate();
    let out = out?;
    let log_path = match log {
        Some(l) => Some(l.finish()?),
        None => None,
    };
    if r.verbose {
        print_episode(r.e, None, &out);
    }
    Ok(Episode {
        episode: r.e,
        success: None,
        log: log_path,
        outcome: out,
    })
}

/// The robot driver of plan `p`'s backend on `clock`: the sim robot, or
/// the rig's real driver talking its wire protocol to the built-in fakes,
/// whose body is the sim robot (kept alive by the second value).
fn drivers<C: Clock + Clone + 'static>(
    p: &Plan,
    sim: r2rgen::drivers::sim::SimRobot,
    clock: &C,
) -> anyhow::Result<(
    Box<dyn r2rgen::drivers::RobotDriver>,
    Box<dyn std::any::Any>,
)> {
    fake_drivers(&p.c.backend, &p.rig, p.servo_hz, sim, clock)
}

/// The robot driver of `backend` for `rig` at `servo_hz` on `clock`: the
/// sim robot, or the rig's real driver talking its wire protocol to the
/// built-in fakes, whose body is the sim robot (kept alive by the second value).
pub(super) fn fake_drivers<C: Clock + Clone + 'static>(
    backend: &str,
    rig: &r2rgen::robot::Rig,
    servo_hz: f64,
    sim: r2rgen::drivers::sim::SimRobot,
    clock: &C,
) -> anyhow::Result<(
    Box<dyn r2rgen::drivers::RobotDriver>,
    Box<dyn std::any::Any>,
)> {
    match backend {
        #[cfg(feature = "ur5e")]
        "ur5e" => {
            use r2rgen::drivers::ur::fake::{Body, FakeUr, FakeWsg};
            use r2rgen::drivers::ur::{Ur5eRobot, UrConfig};
            let body = Body::new(Box::new(sim))?;
            let ur = FakeUr::start(body.clone())?;
            let wsg = FakeWsg::start(body)?;
            let mut cfg = UrConfig::for_hosts("127.0.0.1", "127.0.0.1");
            cfg.rtde = ur.rtde_addr.clone();
            cfg.script = ur.script_addr.clone();
            cfg.dashboard = ur.dashboard_addr.clone();
            cfg.gripper = wsg.addr.clone();
            cfg.servo_hz = servo_hz;
            let robot = Ur5eRobot::new(rig, cfg, Box::new(clock.clone())).map_err(user)?;
            Ok((Box::new(robot), Box::new((ur, wsg))))
        }
        #[cfg(feature = "piper")]
        "piper" | "dual_piper" => {
            use r2rgen::drivers::can::CanBus;
            use r2rgen::drivers::piper::fake::FakePiper;
            use r2rgen::drivers::piper::{PiperConfig, PiperRobot};
            let n = rig.arms.len();
            let fake = FakePiper::new(Box::new(sim), Box::new(clock.clone()), n)?;
            let buses = (0..n)
                .map(|k| {
                    Box::new(fake.bus(k, &format!("mem:{}", rig.arms[k].name))) as Box<dyn CanBus>
                })
                .collect();
            let cfg = PiperConfig {
                servo_hz,
                ..PiperConfig::default()
            };
            let robot = PiperRobot::new(rig, buses, Box::new(clock.clone()), cfg).map_err(user)?;
            Ok((Box::new(robot), Box::new(fake)))
        }
        "sim" => Ok((Box::new(sim), Box::new(()))),
        other => Err(user(anyhow!(
            "backend {other}: this r2rgen was built without its driver feature"
        ))),
    }
}

/// The iDP3 model in `dir` on the config's `threads` intra-op threads
/// with its `precision` UNet weights on its `device` (validated with the
/// config), checked against the loop's rows and processing. A missing
/// onnxruntime, a GPU that does not start or a runtime failure is exit 1;
/// a model that does not fit is the user's (exit 2).
pub(super) fn load_model(
    dir: &Path,
    c: &DeployConfig,
    layout: &StateLayout,
    processor: &CameraAwareProcessor,
    seed: u64,
) -> anyhow::Result<Box<dyn ChunkPolicy>> {
    let opts = LoadOptions {
        threads: c.threads,
        precision: Precision::parse(&c.precision).ok_or_else(|| {
            user(anyhow!(
                "precision {:?}: expected f16, f32, int8 or int4",
                c.precision
            ))
        })?,
        device: Device::parse(&c.device).ok_or_else(|| {
            user(anyhow!(
                "device {:?}: expected cpu, cuda, cuda:N, tensorrt or tensorrt:N",
                c.device
            ))
        })?,
        ..LoadOptions::default()
    };
    // a missing onnxruntime is the user's to install (exit 2, as `policy`
    // says); a runtime or GPU failure is not (exit 1)
    let m = Policy::load(dir, opts).map_err(|e| match e {
        PolicyError::Runtime { .. } | PolicyError::Device { .. } => anyhow::Error::new(e),
        other => user(other),
    })?;
    super::policy::note_untrained(dir, m.spec());
    Ok(Box::new(
        Idp3Policy::new(m, layout, processor, seed).map_err(user)?,
    ))
}

/// An episode's lines on stderr.
fn print_episode(e: usize, success: Option<bool>, out: &EpisodeOutcome) {
    let reason = out
        .transitions
        .last()
        .map(|t| t.reason.clone())
        .unwrap_or_default();
    eprintln!(
        "episode {e}: {} after {} ticks ({:?}: {reason}), {} predictions, {} servo commands",
        match success {
            Some(true) => "success",
            Some(false) => "FAILED",
            None => "ended",
        },
        out.ticks,
        out.state,
        out.predictions,
        out.commands
    );
    let t = &out.timings;
    let p = |p: &Percentiles, digits: usize| {
        if p.n == 0 {
            "-".to_string()
        } else {
            format!("{:.digits$}/{:.digits$}", p.p50, p.p99)
        }
    };
    eprintln!(
        "  compute ms p50/p99: capture {}, processing {}, observe {}, predict {}, servo period {}",
        p(&t.capture_ms, 2),
        p(&t.processing_ms, 2),
        p(&t.observe_ms, 2),
        p(&t.predict_ms, 2),
        p(&t.servo_ms, 3),
    );
    eprintln!(
        "  loop-clock ms p50/p99: observation to chunk {}, frame to first command {}; {} late servo periods",
        p(&t.inference_ms, 1),
        p(&t.obs_to_command_ms, 1),
        out.overruns
    );
}

/// A deployment log at `path` whose metadata says what the run was.
fn create_log(
    path: &Path,
    c: &DeployConfig,
    rig: &r2rgen::robot::Rig,
    camera: &str,
) -> anyhow::Result<DeployLog> {
    let mut log = DeployLog::create(
        path,
        &rig.arms.iter().map(|x| x.name.clone()).collect::<Vec<_>>(),
    )
    .map_err(user)?;
    let mut meta = std::collections::BTreeMap::new();
    let mut resolved = c.clone();
    resolved.camera = Some(camera.into());
    if resolved.rig.is_none() {
        resolved.rig = Some(rig.name.clone());
    }
    meta.insert("config".into(), serde_json::to_string(&resolved)?);
    meta.insert("rig".into(), rig.name.clone());
    meta.insert("camera".into(), camera.into());
    log.metadata(&meta)?;
    Ok(log)
}

/// `r2rgen deploy --replay BUNDLE`: the bundle's frames and measured
/// states through the loop (open loop: the robot is where the recording
/// was, whatever is commanded), the policy's chunks against the recorded
/// actions.
fn replay_bundle(a: &DeployArgs, dir: &Path) -> anyhow::Result<()> {
    use r2rgen::drivers::replay::{self, AgainstRecorded, BundleReplay, RecordedActions};
    use r2rgen::source::bundle::Bundle;
    // frames and measured states are all it needs: a bundle fresh from
    // `record` (no annotation yet) replays too
    let bundle = Bundle::read_draft(dir).map_err(user)?.bundle;
    let (mut c, path) = match &a.config {
        Some(p) => (DeployConfig::load(p).map_err(user)?, p.clone()),
        None => (DeployConfig::default(), dir.to_path_buf()),
    };
    c.policy = "recorded".into();
    if let Some(t) = &bundle.setup.task {
        c.task = t.clone();
    }
    c.rig = Some(if bundle.setup.robot == r2rgen::robot::SNAPSHOT_RIG {
        dir.join(r2rgen::robot::SNAPSHOT_RIG).display().to_string()
    } else {
        bundle.setup.robot.clone()
    });
    c.camera = Some(bundle.setup.camera.name.clone());
    apply_flags(&mut c, a)?;
    if c.policy == "expert" {
        return Err(user(anyhow!(
            "--policy expert with a bundle: the expert plans in the sim; give a model directory, or no --policy for the recorded actions"
        )));
    }
    let at = |field: &str, why: String| user(anyhow!("{}: {field}: {why}", path.display()));
    let rig = super::bundle_rig(dir, &bundle.setup)?;
    let model = (c.policy != "recorded").then(|| PathBuf::from(&c.policy));
    if let Some(m) = &model
        && !m.join("policy.json").is_file()
    {
        return Err(at(
            "policy",
            format!(
                "{}: not a model directory (no policy.json in it)",
                m.display()
            ),
        ));
    }
    let rotation = resolve_rotation(&c, model.as_deref(), rig.arms.len(), &at)?;
    c.rotation = Some(rotation.name().to_string());
    let mut config = c.loop_config(&rig, &path).map_err(user)?;
    let servo_hz = c.servo_hz(&rig);
    let replayed = BundleReplay::new(&bundle, dir, a.recording, &rig).map_err(user)?;
    if (replayed.rate_hz - config.rate_hz).abs() > 1e-9 {
        return Err(user(anyhow!(
            "{}: recorded at {} Hz (setup.toml rate_hz), the loop runs at {} Hz (loop.rate_hz of --config)",
            dir.display(),
            replayed.rate_hz,
            config.rate_hz
        )));
    }
    let frames = replayed.recording.frames.len();
    config.max_ticks = config.max_ticks.min(frames);
    let layout = StateLayout::for_rig(&rig, rotation);
    let recorded_rows = replayed.action_rows(&layout);
    // the recorded stream's own camera: its intrinsics and processing
    let profile = bundle.setup.camera.profile.clone();
    let processing = profile.processing();
    let points = processing.points;
    let processor = CameraAwareProcessor::new(profile.intrinsics, processing).map_err(user)?;
    let inner: Box<dyn ChunkPolicy> = match &model {
        None => Box::new(RecordedActions::new(recorded_rows.clone(), c.chunk)),
        Some(m) => load_model(m, &c, &layout, &processor, c.seed)?,
    };
    let mut policy = AgainstRecorded::new(inner, recorded_rows, &layout);
    let clock = VirtualClock::default();
    let rec = std::sync::Arc::new(replayed.recording);
    let (mut cam, mut robot, _probe) = replay::drivers(
        rec,
        &rig,
        &bundle.setup.camera.name,
        profile.intrinsics,
        servo_hz,
        config.rate_hz,
        clock.clone(),
    );
    let camera = bundle.setup.camera.name.clone();
    let mut lp = DeployLoop::new(config, &rig, layout, processor, points);
    let mut log = match &a.log {
        Some(d) => Some(create_log(&d.join("replay.mcap"), &c, &rig, &camera)?),
        None => None,
    };
    let mut clock = clock;
    let out = lp.run_logged(&mut cam, &mut robot, &mut policy, &mut clock, log.as_mut())?;
    let log_path = match log {
        Some(l) => Some(l.finish()?),
        None => None,
    };
    let e = &policy.errors;
    let mm = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{:.1}", x * 1e3))
            .collect::<Vec<_>>()
            .join(", ")
    };
    eprintln!(
        "replay of bundle {} recording {} ({frames} frames, policy {}): {} chunks, {} rows compared with the recorded actions; TCP position error per arm max [{}] mm, mean [{}] mm; {} servo commands; ended {:?} ({})",
        dir.display(),
        a.recording,
        if model.is_some() {
            c.policy.as_str()
        } else {
            "the recorded actions"
        },
        e.chunks,
        e.rows,
        mm(&e.max_position_m),
        mm(&e.mean_position_m),
        out.commands,
        out.state,
        out.transitions.last().map_or("", |t| t.reason.as_str()),
    );
    print_json(&serde_json::json!({
        "replay": dir,
        "recording": a.recording,
        "frames": frames,
        "config": c,
        "action_errors": e,
        "log": log_path,
        "outcome": out,
    }))
}

/// `r2rgen deploy --replay LOG.mcap`.
fn replay(a: &DeployArgs, file: &Path) -> anyhow::Result<()> {
    use r2rgen::drivers::replay::{self, Recording, ReplayPolicy};
    let rec = std::sync::Arc::new(Recording::read(file).map_err(user)?);
    let text = rec.metadata.get("config").ok_or_else(|| {
        user(anyhow!(
            "{}: no r2rgen.deploy metadata: not a log of r2rgen deploy --log",
            file.display()
        ))
    })?;
    let mut c: DeployConfig = serde_json::from_str(text)
        .map_err(|e| user(anyhow!("{}: metadata config: {e}", file.display())))?;
    let recorded_policy = c.policy.clone();
    c.policy = "replay".into();
    apply_flags(&mut c, a)?;
    if a.config.is_some() {
        return Err(user(anyhow!(
            "--config with --replay: the log's own config is used (flags override it)"
        )));
    }
    if c.policy == "expert" {
        return Err(user(anyhow!(
            "--policy expert with --replay: the expert plans in the sim; replay the recorded chunks (no --policy) or give a model directory"
        )));
    }
    let path = file.to_path_buf();
    let at = |field: &str, why: String| user(anyhow!("{}: {field}: {why}", path.display()));
    let rotation = c
        .rotation
        .as_deref()
        .map(|r| {
            Rotation::parse(r)
                .ok_or_else(|| at("config.rotation", format!("{r} is not a rotation")))
        })
        .transpose()?
        .ok_or_else(|| at("config.rotation", "missing".into()))?;
    let task = super::generate::load_task(&c.task)?;
    let rig = match &c.rig {
        Some(r) => {
            let rig = super::load_rig(r, "the log's config rig")?;
            super::check_task_rig(&task, &rig, "the log's config rig")?;
            rig
        }
        None => super::load_rig(&task.robot, &format!("task {} robot", task.name))?,
    };
    let camera = c
        .camera
        .clone()
        .ok_or_else(|| at("config.camera", "missing".into()))?;
    let cam = rig
        .camera_index(&camera)
        .map_err(|e| at("config.camera", format!("rig {}: {e}", rig.name)))?;
    let profile = rig.cameras[cam].profile.clone();
    let config = c.loop_config(&rig, &path).map_err(user)?;
    let servo_hz = c.servo_hz(&rig);
    let clock = VirtualClock::default();
    let (mut cam, mut robot, probe) = replay::drivers(
        rec.clone(),
        &rig,
        &camera,
        profile.intrinsics,
        servo_hz,
        config.rate_hz,
        clock.clone(),
    );
    let layout = StateLayout::for_rig(&rig, rotation);
    let processing = profile.processing();
    let points = processing.points;
    let processor = CameraAwareProcessor::new(profile.intrinsics, processing).map_err(user)?;
    let mut policy: Box<dyn ChunkPolicy> = if c.policy == "replay" {
        Box::new(ReplayPolicy::new(rec.clone(), config.rate_hz))
    } else {
        let dir = PathBuf::from(&c.policy);
        if !dir.join("policy.json").is_file() {
            return Err(at(
                "policy",
                format!("{}: not a model directory (no policy.json in it)", c.policy),
            ));
        }
        load_model(&dir, &c, &layout, &processor, c.seed)?
    };
    let mut config = config;
    // the recording's length bounds the replay
    config.max_ticks = config.max_ticks.min(rec.states.len());
    let mut lp = DeployLoop::new(config, &rig, layout, processor, points);
    let mut log = match &a.log {
        Some(dir) => Some(create_log(&dir.join("replay.mcap"), &c, &rig, &camera)?),
        None => None,
    };
    let mut clock = clock;
    let out = lp.run_logged(
        &mut cam,
        &mut robot,
        policy.as_mut(),
        &mut clock,
        log.as_mut(),
    )?;
    let log_path = match log {
        Some(l) => Some(l.finish()?),
        None => None,
    };
    let cmp = probe.finish();
    let recorded_end = rec.events.last().cloned();
    let replayed_end = out.transitions.last().cloned();
    let same_end = match (&recorded_end, &replayed_end) {
        (Some(r), Some(t)) => {
            r.3 == t.reason && serde_json::to_value(t.to).ok() == Some(serde_json::json!(r.2))
        }
        _ => false,
    };
    // on a wall clock a tick's frame is handled when perception delivers
    // it, a few servo periods into the tick; the replay handles it at the
    // tick's start, so an episode that ends on an observation ends those
    // few periods earlier: recorded commands of the last tick after the
    // replay's end are no difference of the loop
    let tick_ns = (1e9 / lp.config.rate_hz) as u64;
    let end_ns = replayed_end.as_ref().map_or(0, |t| t.t_ns);
    let tail = rec
        .commands
        .iter()
        .skip(cmp.compared)
        .filter(|c| c.t_ns >= end_ns && c.t_ns < end_ns + tick_ns)
        .count();
    let identical = cmp.differing == 0
        && cmp.extra == 0
        && cmp.mistimed == 0
        && cmp.missing == tail
        && same_end;
    eprintln!(
        "replay of {} ({} ticks, policy {}): {} commands compared, {} differing (largest joint difference {:.3e} rad), {} extra, {} missing ({tail} of them in the last tick after the replay's end), {} mistimed; ended {:?} ({}), recorded {}",
        file.display(),
        rec.states.len(),
        if c.policy == "replay" {
            format!("the recorded chunks of {recorded_policy}")
        } else {
            c.policy.clone()
        },
        cmp.compared,
        cmp.differing,
        cmp.max_joint_diff,
        cmp.extra,
        cmp.missing,
        cmp.mistimed,
        out.state,
        replayed_end.as_ref().map_or("", |t| t.reason.as_str()),
        recorded_end
            .as_ref()
            .map_or("nothing".to_string(), |r| format!("{} ({})", r.2, r.3)),
    );
    if !identical && rec.late_observations > 0 {
        eprintln!(
            "note: in {} ticks the recorded run handled an earlier tick's frame (perception took longer than a tick: a loaded computer); a replay handles every frame in its own tick, so it cannot reproduce those ticks",
            rec.late_observations
        );
    }
    print_json(&serde_json::json!({
        "replay": file,
        "config": c,
        "comparison": cmp,
        "identical": identical,
        "late_observations_recorded": rec.late_observations,
        "missing_in_last_tick": tail,
        "recorded_end": recorded_end.map(|r| serde_json::json!({"t_ns": r.0, "to": r.2, "reason": r.3})),
        "log": log_path,
        "outcome": out,
    }))?;
    if !identical {
        return Err(anyhow!(
            "the replayed commands differ from the recorded ones (see the comparison)"
        ));
    }
    Ok(())
}

/// `r2rgen eval policy` arguments: a deploy run (every `deploy` flag but
/// `--episodes` and `--log`) over a grid of conditions.
#[derive(Args, Clone)]
pub struct EvalPolicyArgs {
    /// The deploy run (config, task, policy, clock, ...).
    #[command(flatten)]
    pub deploy: DeployArgs,
    /// Placements: an N × N grid over every object's region (cell centres).
    #[arg(long, default_value_t = 3)]
    pub grid: usize,
    /// Object yaws per placement, cell centres of each region's yaw range.
    #[arg(long, default_value_t = 2)]
    pub rotations: usize,
    /// Base poses: B shifts along the docked base's y, centred on the dock.
    #[arg(long, default_value_t = 3)]
    pub bases: usize,
    /// Spacing of the base shifts (metres).
    #[arg(long, default_value_t = 0.05)]
    pub base_shift: f64,
}

/// Runs `r2rgen eval policy`: the paper's closed-loop protocol in the sim.
pub fn eval_policy(a: &EvalPolicyArgs) -> anyhow::Result<()> {
    use r2rgen::sim::task::TablePose;
    for (flag, v) in [
        ("--grid", a.grid),
        ("--rotations", a.rotations),
        ("--bases", a.bases),
    ] {
        if v == 0 || v > 20 {
            return Err(user(anyhow!("{flag} {v}: need 1 to 20")));
        }
    }
    if !(a.base_shift.is_finite() && (0.0..=1.0).contains(&a.base_shift)) {
        return Err(user(anyhow!(
            "--base-shift {}: need 0 to 1 m",
            a.base_shift
        )));
    }
    if a.deploy.log.is_some() || a.deploy.replay.is_some() || a.deploy.episodes.is_some() {
        return Err(user(anyhow!(
            "--log, --replay and --episodes are deploy's; eval policy runs one episode per condition"
        )));
    }
    let (c, path) = resolve(&a.deploy)?;
    let p = plan(c, &path)?;
    let dock = r2rgen::sim::SimRobot::docked(p.rig.clone(), &r2rgen::sim::TableSpec::default())
        .map_err(user)?
        .world_from_mobile_base;
    struct Condition {
        cell: (usize, usize),
        rotation: usize,
        base: usize,
        base_y_m: f64,
        layout: Vec<TablePose>,
    }
    let (placements, overlapping) = p.task.eval_grid(a.grid, a.rotations);
    if placements.is_empty() {
        return Err(user(anyhow!(
            "eval policy: none of the {} placements ({} cells × {} rotations) of {}'s objects keeps their footprints {} cm apart: the protocol cannot place them (the regions in its task file overlap cell by cell)",
            overlapping,
            a.grid * a.grid,
            a.rotations,
            p.task.name,
            r2rgen::sim::task::FOOTPRINT_GAP_M * 100.0
        )));
    }
    let overlapping = overlapping * a.bases;
    let mut conditions = Vec::new();
    for g in placements {
        for b in 0..a.bases {
            let base_y_m = (b as f64 - (a.bases - 1) as f64 / 2.0) * a.base_shift;
            conditions.push(Condition {
                cell: g.cell,
                rotation: g.rotation,
                base: b,
                base_y_m,
                layout: g.layout.clone(),
            });
        }
    }
    let bar = indicatif::ProgressBar::new(conditions.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} episodes {msg} [{elapsed}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    // without a terminal (a log, CI, a pipe) the bar draws nothing: a line
    // per tenth of the episodes instead
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let t0 = std::time::Instant::now();
    let mut last_tenth = 0;
    let mut succeeded = 0;
    let results = with_ctrl_c(|stop| {
        let mut out = Vec::new();
        for (e, cond) in conditions.iter().enumerate() {
            if r2rgen::interrupt::requested() {
                return Err(super::interrupted());
            }
            let base = dock * nalgebra::Translation3::new(0.0, cond.base_y_m, 0.0);
            // a condition the sim cannot set up (the base in the table, an
            // arm that cannot reach home) is a failure with its reason
            let ep = one_episode(
                &p,
                EpisodeRun {
                    base: Some(base),
                    verbose: false,
                    ..EpisodeRun::new(e, cond.layout.clone(), stop, None)
                },
            )
            .map_err(|e| format!("setup: {e:#}"));
            if let Ok(ep) = &ep
                && ep
                    .outcome
                    .transitions
                    .last()
                    .is_some_and(|t| t.reason.starts_with("stop requested: interrupted"))
            {
                return Err(super::interrupted());
            }
            bar.inc(1);
            succeeded += usize::from(ep.as_ref().is_ok_and(|x| x.success == Some(true)));
            out.push(ep);
            let (done, total) = (e + 1, conditions.len());
            if !terminal && (done * 10 / total > last_tenth || done == total) {
                last_tenth = done * 10 / total;
                eprintln!(
                    "eval policy: {done}/{total} episodes, {succeeded} succeeded ({:.0} s)",
                    t0.elapsed().as_secs_f64()
                );
            }
        }
        Ok(out)
    });
    bar.finish_and_clear();
    let results = results?;
    let rate = |f: &dyn Fn(&Condition) -> bool| -> (usize, usize) {
        let mut n = 0;
        let mut ok = 0;
        for (cond, r) in conditions.iter().zip(&results) {
            if f(cond) {
                n += 1;
                ok += r.as_ref().is_ok_and(|r| r.success == Some(true)) as usize;
            }
        }
        (ok, n)
    };
    let pct = |(ok, n): (usize, usize)| {
        format!(
            "{ok}/{n} ({:.0} %)",
            if n == 0 {
                0.0
            } else {
                100.0 * ok as f64 / n as f64
            }
        )
    };
    eprintln!(
        "r2rgen eval policy: {}, policy {}, {} placements × {} rotations × {} base poses ({} conditions skipped: objects overlap)",
        p.task.name,
        p.c.policy,
        a.grid * a.grid,
        a.rotations,
        a.bases,
        overlapping
    );
    eprintln!("| condition | success |");
    eprintln!("|---|---|");
    for gx in 0..a.grid {
        for gy in 0..a.grid {
            eprintln!(
                "| placement cell ({gx}, {gy}) | {} |",
                pct(rate(&|c| c.cell == (gx, gy)))
            );
        }
    }
    for r in 0..a.rotations {
        eprintln!("| rotation {r} | {} |", pct(rate(&|c| c.rotation == r)));
    }
    for b in 0..a.bases {
        let y = (b as f64 - (a.bases - 1) as f64 / 2.0) * a.base_shift;
        eprintln!(
            "| base {b} ({:+.3} m along y) | {} |",
            y,
            pct(rate(&|c| c.base == b))
        );
    }
    let all = rate(&|_| true);
    eprintln!("| all | {} |", pct(all));
    let json = serde_json::json!({
        "task": p.task.name,
        "config": p.c,
        "grid": a.grid,
        "rotations": a.rotations,
        "bases": a.bases,
        "base_shift_m": a.base_shift,
        "skipped_overlapping": overlapping,
        "successes": all.0,
        "episodes": all.1,
        "conditions": conditions.iter().zip(&results).map(|(c, r)| serde_json::json!({
            "cell": [c.cell.0, c.cell.1],
            "rotation": c.rotation,
            "base": c.base,
            "base_y_m": c.base_y_m,
            "layout": c.layout.iter().map(|l| [l.x, l.y, l.yaw]).collect::<Vec<_>>(),
            "success": r.as_ref().is_ok_and(|r| r.success == Some(true)),
            "state": r.as_ref().ok().map(|r| r.outcome.state),
            "reason": match r {
                Ok(r) => r.outcome.transitions.last().map(|t| t.reason.clone()),
                Err(e) => Some(e.clone()),
            },
            "ticks": r.as_ref().map_or(0, |r| r.outcome.ticks),
        })).collect::<Vec<_>>(),
    });
    print_json(&json)
}
