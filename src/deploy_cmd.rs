//! `r2rgen deploy`: the deploy loop on a backend with a policy. This first
//! version runs the `sim` backend on a virtual clock with the `expert`
//! policy (the whole loop without hardware or a trained model) or an iDP3
//! model directory.

use anyhow::anyhow;
use clap::Args;
use r2rgen::camera::CameraAwareProcessor;
use r2rgen::dataset::{Rotation, StateLayout};
use r2rgen::drivers::VirtualClock;
use r2rgen::drivers::sim::SimBackend;
use r2rgen::policy::{LoadOptions, Policy, PolicyError};
use r2rgen::robot::builtin_rig;
use r2rgen::runtime::expert::ExpertPolicy;
use r2rgen::runtime::idp3::Idp3Policy;
use r2rgen::runtime::log::DeployLog;
use r2rgen::runtime::{ChunkPolicy, DeployLoop, LoopConfig, homes};

use crate::{print_json, user};

/// `r2rgen deploy` arguments.
#[derive(Args)]
pub struct DeployArgs {
    /// Backend: sim (the only one so far).
    #[arg(long, default_value = "sim")]
    pub backend: String,
    /// Policy: expert (the sim's scripted expert through the chunked
    /// interface) or an iDP3 model directory (tools/idp3_export.py).
    #[arg(long, default_value = "expert")]
    pub policy: String,
    /// State/action rotation of the rows (the dataset's): rotvec_home, rot6d, quat.
    #[arg(long, default_value = "rotvec_home")]
    pub rotation: String,
    /// Intra-op threads of an iDP3 model.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Task (built-in name or task TOML).
    #[arg(long, default_value = "place_bottle")]
    pub task: String,
    /// Camera (default: the task's first).
    #[arg(long)]
    pub camera: Option<String>,
    /// Episodes, each from a layout sampled from the seed.
    #[arg(long, default_value_t = 3)]
    pub episodes: usize,
    /// Seed of the layouts and the sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Simulated inference time per chunk (ms, virtual clock).
    #[arg(long, default_value_t = 150.0)]
    pub latency_ms: f64,
    /// Write each episode's deployment log as DIR/episode_NNNN.mcap (Foxglove).
    #[arg(long, value_name = "DIR")]
    pub log: Option<std::path::PathBuf>,
    /// Actions per chunk (Ta).
    #[arg(long, default_value_t = 8)]
    pub chunk: usize,
}

/// Runs `r2rgen deploy`.
pub fn deploy(a: &DeployArgs) -> anyhow::Result<()> {
    if a.backend != "sim" {
        return Err(user(anyhow!(
            "--backend {}: only sim exists so far (real drivers come with the drivers issue)",
            a.backend
        )));
    }
    let model = (a.policy != "expert").then(|| std::path::PathBuf::from(&a.policy));
    if let Some(dir) = &model
        && !dir.join("policy.json").is_file()
    {
        return Err(user(anyhow!(
            "--policy {}: neither expert nor a model directory (no policy.json in it)",
            a.policy
        )));
    }
    if a.threads == 0 || a.threads > 64 {
        return Err(user(anyhow!("--threads {}: need 1 to 64", a.threads)));
    }
    if a.episodes == 0 || a.episodes > 10_000 {
        return Err(user(anyhow!("--episodes {}: need 1 to 10000", a.episodes)));
    }
    if !(a.latency_ms >= 0.0 && a.latency_ms < 60_000.0) {
        return Err(user(anyhow!(
            "--latency-ms {}: need 0 to 60000",
            a.latency_ms
        )));
    }
    if a.chunk == 0 || a.chunk > 64 {
        return Err(user(anyhow!("--chunk {}: need 1 to 64", a.chunk)));
    }
    let rotation = Rotation::parse(&a.rotation).ok_or_else(|| {
        user(anyhow!(
            "--rotation {}: expected rotvec_home, rot6d or quat",
            a.rotation
        ))
    })?;
    let task = crate::generate_cmd::load_task(&a.task)?;
    let rig = builtin_rig(&task.robot).map_err(user)?;
    let camera = a
        .camera
        .clone()
        .or_else(|| task.cameras.first().cloned())
        .ok_or_else(|| user(anyhow!("task {} names no camera; give --camera", task.name)))?;
    let cam = rig
        .camera_index(&camera)
        .map_err(|e| user(anyhow!("--camera: rig {}: {e}", rig.name)))?;
    let profile = rig.cameras[cam].profile.clone();
    let servo_hz = if rig.name.contains("piper") {
        200.0
    } else {
        500.0
    };
    let mut outcomes = Vec::new();
    let mut successes = 0;
    for e in 0..a.episodes {
        if r2rgen::interrupt::requested() {
            return Err(crate::interrupted());
        }
        let layout = task
            .sample_layout(a.seed.wrapping_add(e as u64))
            .map_err(user)?;
        let mut backend = SimBackend::new(task.clone(), rig.clone(), layout, &camera, servo_hz);
        backend.seed = a.seed.wrapping_add(e as u64);
        let mut clock = VirtualClock::default();
        let (mut cam, mut robot, probe) = backend.build(clock.clone())?;
        let layout = StateLayout {
            rotation,
            home: homes(&rig),
        };
        let processing = profile.processing();
        let points = processing.points;
        let processor = CameraAwareProcessor::new(profile.intrinsics, processing).map_err(user)?;
        let expert = ExpertPolicy::new(&probe, &layout, a.chunk)?;
        let max_ticks = expert.len() + 40;
        let mut policy: Box<dyn ChunkPolicy> = match &model {
            None => Box::new(expert),
            Some(dir) => {
                let opts = LoadOptions {
                    threads: a.threads,
                    ..LoadOptions::default()
                };
                let p = Policy::load(dir, opts).map_err(|e| match e {
                    PolicyError::Runtime { .. } | PolicyError::OrtLibrary { .. } => {
                        anyhow::Error::new(e)
                    }
                    other => user(other),
                })?;
                Box::new(
                    Idp3Policy::new(p, &layout, &processor, a.seed.wrapping_add(e as u64))
                        .map_err(user)?,
                )
            }
        };
        let mut config = LoopConfig::for_rig(&rig);
        config.inference_latency_s = a.latency_ms / 1e3;
        config.max_ticks = max_ticks;
        let mut lp = DeployLoop::new(config, &rig, layout, processor, points);
        let mut log = match &a.log {
            Some(dir) => Some(
                DeployLog::create(
                    &dir.join(format!("episode_{e:04}.mcap")),
                    &rig.arms.iter().map(|x| x.name.clone()).collect::<Vec<_>>(),
                )
                .map_err(user)?,
            ),
            None => None,
        };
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
        let success = probe.succeeded();
        successes += success as usize;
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
        outcomes.push(serde_json::json!({
            "episode": e,
            "success": success,
            "log": log_path,
            "outcome": out,
        }));
    }
    eprintln!(
        "{}: {successes}/{} episodes succeeded",
        task.name, a.episodes
    );
    print_json(&serde_json::json!({
        "task": task.name,
        "backend": a.backend,
        "policy": a.policy,
        "successes": successes,
        "episodes": outcomes,
    }))
}
