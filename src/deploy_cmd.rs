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
use r2rgen::policy::{LoadOptions, Policy, PolicyError};
use r2rgen::robot::builtin_rig;
use r2rgen::runtime::config::{ClockKind, DeployConfig, MergeKind};
use r2rgen::runtime::expert::ExpertPolicy;
use r2rgen::runtime::idp3::Idp3Policy;
use r2rgen::runtime::log::DeployLog;
use r2rgen::runtime::{ChunkPolicy, DeployLoop, EpisodeOutcome, Percentiles, StopHandle, homes};

use crate::{print_json, user};

/// `r2rgen deploy` arguments; each flag overrides the config's field.
#[derive(Args, Clone)]
pub struct DeployArgs {
    /// A deploy config (configs/deploy/*.toml); default: the built-in one
    /// (configs/deploy/ur5e.toml spells it out).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Backend: sim (the only one so far).
    #[arg(long)]
    pub backend: Option<String>,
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
    /// with the recorded one; exit 1 when they differ.
    #[arg(long, value_name = "LOG.mcap")]
    pub replay: Option<PathBuf>,
}

/// The config with the flags applied; the path names it in errors.
fn resolve(a: &DeployArgs) -> anyhow::Result<(DeployConfig, PathBuf)> {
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
    if let Some(v) = &a.policy {
        c.policy = v.clone();
    }
    if let Some(v) = &a.rotation {
        c.rotation = v.clone();
    }
    if let Some(v) = a.threads {
        c.threads = v;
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
        return replay(a, file);
    }
    let (c, task, episodes) = run(a)?;
    let successes = episodes.iter().filter(|e| e.success).count();
    eprintln!("{task}: {successes}/{} episodes succeeded", episodes.len());
    print_json(&serde_json::json!({
        "task": task,
        "config": c,
        "successes": successes,
        "episodes": episodes,
    }))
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
                format!("{:.3} / {:.3} / {:.3}", p.p50, p.p99, p.max)
            })
            .collect()
    };
    println!(
        "r2rgen bench deploy: {task}, policy {}, {:?} clock, {} episodes, built {}",
        c.policy,
        c.clock,
        episodes.len(),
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
                if e.success { "success" } else { "failed" },
                e.outcome.state
            )
        })
        .collect();
    println!("| outcome | {} |", ok.join(" | "));
    Ok(())
}

/// The episodes `a` asks for: the resolved config, the task's name, each episode.
fn run(a: &DeployArgs) -> anyhow::Result<(DeployConfig, String, Vec<Episode>)> {
    let (c, path) = resolve(a)?;
    let at = |field: &str, why: String| user(anyhow!("{}: {field}: {why}", path.display()));
    if c.backend != "sim" {
        return Err(at(
            "backend",
            format!(
                "{}: only sim exists so far (real drivers come with the drivers issue)",
                c.backend
            ),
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
    if c.episodes == 0 || c.episodes > 10_000 {
        return Err(at("episodes", format!("{}: need 1 to 10000", c.episodes)));
    }
    if c.chunk == 0 || c.chunk > 64 {
        return Err(at("chunk", format!("{}: need 1 to 64", c.chunk)));
    }
    let rotation = Rotation::parse(&c.rotation).ok_or_else(|| {
        at(
            "rotation",
            format!("{}: expected rotvec_home, rot6d or quat", c.rotation),
        )
    })?;
    let task = crate::generate_cmd::load_task(&c.task)?;
    if let Some(r) = &c.rig
        && *r != task.robot
    {
        return Err(at(
            "rig",
            format!("{r}, but task {} runs on {}", task.name, task.robot),
        ));
    }
    let rig = builtin_rig(&task.robot).map_err(user)?;
    let camera = c
        .camera
        .clone()
        .or_else(|| task.cameras.first().cloned())
        .ok_or_else(|| at("camera", format!("task {} names no camera", task.name)))?;
    let cam = rig
        .camera_index(&camera)
        .map_err(|e| at("camera", format!("rig {}: {e}", rig.name)))?;
    let profile = rig.cameras[cam].profile.clone();
    let config = c.loop_config(&rig, &path).map_err(user)?;
    let servo_hz = c.servo_hz(&rig);
    // Ctrl-C or SIGTERM stops the episode within one servo period (the
    // robot holds under control), then the run ends as interrupted
    let stop = StopHandle::new();
    let watcher = {
        let stop = stop.clone();
        let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let d = done.clone();
        let h = std::thread::spawn(move || {
            while !d.load(std::sync::atomic::Ordering::SeqCst) {
                if r2rgen::interrupt::requested() {
                    stop.request("interrupted (Ctrl-C or SIGTERM)");
                }
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        });
        (done, h)
    };
    let result = run_episodes(
        &c,
        &task,
        &rig,
        &camera,
        &profile,
        config,
        servo_hz,
        model.as_deref(),
        rotation,
        &stop,
        a.log.as_deref(),
    );
    watcher.0.store(true, std::sync::atomic::Ordering::SeqCst);
    let _ = watcher.1.join();
    Ok((c, task.name.clone(), result?))
}

/// Which figure of an episode a bench row shows.
type Figure = fn(&EpisodeOutcome) -> &Percentiles;

/// One episode's result.
#[derive(serde::Serialize)]
struct Episode {
    episode: usize,
    success: bool,
    log: Option<PathBuf>,
    outcome: EpisodeOutcome,
}

/// Every episode.
#[allow(clippy::too_many_arguments)]
fn run_episodes(
    c: &DeployConfig,
    task: &r2rgen::sim::task::TaskSpec,
    rig: &r2rgen::robot::Rig,
    camera: &str,
    profile: &r2rgen::camera::CameraProfile,
    config: r2rgen::runtime::LoopConfig,
    servo_hz: f64,
    model: Option<&Path>,
    rotation: Rotation,
    stop: &StopHandle,
    log_dir: Option<&Path>,
) -> anyhow::Result<Vec<Episode>> {
    let mut outcomes = Vec::new();
    for e in 0..c.episodes {
        if r2rgen::interrupt::requested() {
            return Err(crate::interrupted());
        }
        let seed = c.seed.wrapping_add(e as u64);
        let layout = task.sample_layout(seed).map_err(user)?;
        let mut backend = SimBackend::new(task.clone(), rig.clone(), layout, camera, servo_hz);
        backend.seed = seed;
        let (mut clock, (mut cam, mut robot, probe)): (Box<dyn Clock>, _) = match c.clock {
            ClockKind::Virtual => {
                let clock = VirtualClock::default();
                let drivers = backend.build(clock.clone())?;
                (Box::new(clock), drivers)
            }
            ClockKind::Wall => {
                let clock = WallClock::default();
                let drivers = backend.build(clock.clone())?;
                (Box::new(clock), drivers)
            }
        };
        let layout = StateLayout {
            rotation,
            home: homes(rig),
        };
        let processing = profile.processing();
        let points = processing.points;
        let processor = CameraAwareProcessor::new(profile.intrinsics, processing).map_err(user)?;
        let mut policy: Box<dyn ChunkPolicy> = match model {
            None => Box::new(ExpertPolicy::new(&probe, &layout, c.chunk)?),
            Some(dir) => {
                let opts = LoadOptions {
                    threads: c.threads,
                    ..LoadOptions::default()
                };
                let p = Policy::load(dir, opts).map_err(|e| match e {
                    PolicyError::Runtime { .. } | PolicyError::OrtLibrary { .. } => {
                        anyhow::Error::new(e)
                    }
                    other => user(other),
                })?;
                Box::new(Idp3Policy::new(p, &layout, &processor, seed).map_err(user)?)
            }
        };
        let mut lp = DeployLoop::new(config.clone(), rig, layout, processor, points);
        lp.stop = stop.clone();
        let mut log = match log_dir {
            Some(dir) => Some(create_log(
                &dir.join(format!("episode_{e:04}.mcap")),
                c,
                rig,
                camera,
            )?),
            None => None,
        };
        let out = lp.run_logged(
            &mut cam,
            &mut robot,
            policy.as_mut(),
            clock.as_mut(),
            log.as_mut(),
        )?;
        let log_path = match log {
            Some(l) => Some(l.finish()?),
            None => None,
        };
        let success = probe.succeeded();
        let reason = out
            .transitions
            .last()
            .map(|t| t.reason.clone())
            .unwrap_or_default();
        eprintln!(
            "episode {e}: {} after {} ticks ({:?}: {reason}), {} predictions, {} servo commands",
            if success { "success" } else { "FAILED" },
            out.ticks,
            out.state,
            out.predictions,
            out.commands
        );
        let t = &out.timings;
        eprintln!(
            "  compute ms p50/p99: capture {:.2}/{:.2}, processing {:.2}/{:.2}, observe {:.2}/{:.2}, predict {:.2}/{:.2}, servo period {:.3}/{:.3}",
            t.capture_ms.p50,
            t.capture_ms.p99,
            t.processing_ms.p50,
            t.processing_ms.p99,
            t.observe_ms.p50,
            t.observe_ms.p99,
            t.predict_ms.p50,
            t.predict_ms.p99,
            t.servo_ms.p50,
            t.servo_ms.p99
        );
        eprintln!(
            "  loop-clock ms p50/p99: observation to chunk {:.1}/{:.1}, frame to first command {:.1}/{:.1}; {} late servo periods",
            t.inference_ms.p50,
            t.inference_ms.p99,
            t.obs_to_command_ms.p50,
            t.obs_to_command_ms.p99,
            out.overruns
        );
        let stopped = out
            .transitions
            .last()
            .is_some_and(|t| t.reason.starts_with("stop requested: interrupted"));
        outcomes.push(Episode {
            episode: e,
            success,
            log: log_path,
            outcome: out,
        });
        if stopped {
            return Err(crate::interrupted());
        }
    }
    Ok(outcomes)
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
    resolved.rig = Some(rig.name.clone());
    meta.insert("config".into(), serde_json::to_string(&resolved)?);
    meta.insert("rig".into(), rig.name.clone());
    meta.insert("camera".into(), camera.into());
    log.metadata(&meta)?;
    Ok(log)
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
    let rotation = Rotation::parse(&c.rotation).ok_or_else(|| {
        at(
            "config.rotation",
            format!("{} is not a rotation", c.rotation),
        )
    })?;
    let task = crate::generate_cmd::load_task(&c.task)?;
    let rig = builtin_rig(&task.robot).map_err(user)?;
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
        clock.clone(),
    );
    let layout = StateLayout {
        rotation,
        home: homes(&rig),
    };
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
        let opts = LoadOptions {
            threads: c.threads,
            ..LoadOptions::default()
        };
        let p = Policy::load(&dir, opts).map_err(|e| match e {
            PolicyError::Runtime { .. } | PolicyError::OrtLibrary { .. } => anyhow::Error::new(e),
            other => user(other),
        })?;
        Box::new(Idp3Policy::new(p, &layout, &processor, c.seed).map_err(user)?)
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
    eprintln!(
        "replay of {} ({} ticks, policy {}): {} commands compared, {} differing (largest joint difference {:.3e} rad), {} extra, {} missing, {} mistimed; ended {:?} ({}), recorded {}",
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
    print_json(&serde_json::json!({
        "replay": file,
        "config": c,
        "comparison": cmp,
        "identical": cmp.identical() && same_end,
        "recorded_end": recorded_end.map(|r| serde_json::json!({"t_ns": r.0, "to": r.2, "reason": r.3})),
        "log": log_path,
        "outcome": out,
    }))?;
    if !(cmp.identical() && same_end) {
        return Err(anyhow!(
            "the replayed commands differ from the recorded ones (see the comparison)"
        ));
    }
    Ok(())
}
