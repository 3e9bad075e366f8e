//! `r2rgen deploy`: the deploy loop on a backend with a policy. This first
//! version runs the `sim` backend with the `expert` policy on a virtual
//! clock (the whole loop without hardware or a trained model).

use anyhow::anyhow;
use clap::Args;
use r2rgen::camera::CameraAwareProcessor;
use r2rgen::dataset::{Rotation, StateLayout};
use r2rgen::drivers::VirtualClock;
use r2rgen::drivers::sim::SimBackend;
use r2rgen::robot::builtin_rig;
use r2rgen::runtime::expert::ExpertPolicy;
use r2rgen::runtime::{DeployLoop, LoopConfig, SafetyLimits, homes};

use crate::{print_json, user};

/// `r2rgen deploy` arguments.
#[derive(Args)]
pub struct DeployArgs {
    /// Backend: sim (the only one so far).
    #[arg(long, default_value = "sim")]
    pub backend: String,
    /// Policy: expert (the sim's scripted expert through the chunked interface).
    #[arg(long, default_value = "expert")]
    pub policy: String,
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
    if a.policy != "expert" {
        return Err(user(anyhow!(
            "--policy {}: only expert exists so far (the iDP3 policy through the loop comes next)",
            a.policy
        )));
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
    let task = crate::generate_cmd::load_task(&a.task)?;
    let rig = builtin_rig(&task.robot).map_err(user)?;
    let camera = a
        .camera
        .clone()
        .or_else(|| task.cameras.first().cloned())
        .ok_or_else(|| user(anyhow!("task {} names no camera; give --camera", task.name)))?;
    let profile = rig
        .cameras
        .iter()
        .find(|c| c.name == camera)
        .ok_or_else(|| {
            user(anyhow!(
                "--camera {camera}: rig {} has {}",
                rig.name,
                rig.cameras
                    .iter()
                    .map(|c| c.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })?
        .profile
        .clone();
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
            rotation: Rotation::RotvecHome,
            home: homes(&rig),
        };
        let processing = profile.processing();
        let points = processing.points;
        let mut policy = ExpertPolicy::new(&probe, &layout, a.chunk)?;
        let mut lp = DeployLoop {
            config: LoopConfig {
                rate_hz: 5.0,
                replan_below: 2,
                inference_latency_s: a.latency_ms / 1e3,
                splice: true,
                max_ticks: policy.len() + 40,
                limits: SafetyLimits::for_rig(&rig, 1.2),
                max_frame_age_s: 0.1,
            },
            rig: &rig,
            layout,
            processor: CameraAwareProcessor::new(profile.intrinsics, processing).map_err(user)?,
            points,
        };
        let out = lp.run_episode(&mut cam, &mut robot, &mut policy, &mut clock)?;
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
        outcomes.push(serde_json::json!({
            "episode": e,
            "success": success,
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
