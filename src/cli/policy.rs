//! `r2rgen policy info | run | bench`.

use std::path::PathBuf;

use anyhow::{Context, anyhow};
use clap::{Args, Subcommand};
use r2rgen::camera::{CameraAwareProcessor, DepthImage};
use r2rgen::dataset::{Rotation, StateLayout};
use r2rgen::policy::{
    BackendKind, Device, LoadOptions, Policy, PolicyError, PolicySpec, Precision,
};
use r2rgen::source::Bundle;

use super::{print_json, user};

#[derive(Subcommand)]
pub enum PolicyCmd {
    /// Describe a model directory: horizons, dims, schedule, normalizers, preprocessing, graphs (JSON).
    Info(InfoArgs),
    /// Feed a recorded bundle's depth frames and states through the live path and print each predicted chunk next to the recorded actions.
    Run(RunArgs),
    /// Latency of the encoder, one UNet step and the full prediction (median and p99), and of the live preprocessing of one depth frame.
    Bench(BenchArgs),
    /// How far a reduced precision's full predictions are from float32's: the largest and mean |difference| per action column over many random observations and noises, in the action's units.
    Accuracy(AccuracyArgs),
}

#[derive(Args)]
pub struct Backend {
    /// Backend: ort (ONNX Runtime, found at run time) or tract (build with --features tract).
    #[arg(long, default_value = "ort")]
    backend: String,
    /// Intra-op threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// UNet weights: f16 (the float32 graph's weights in half precision, run by r2rgen's own kernels: half the bytes per step, checked against f32 at load; the default on the CPU), f32 (the float32 graph itself; the default on a GPU), int8 or int4 (weight-only graphs made by tools/weight_quantize.py).
    #[arg(long)]
    precision: Option<String>,
    /// Where onnxruntime runs the graphs: cpu (default), cuda[:N] or tensorrt[:N] (an NVIDIA GPU through the onnxruntime-gpu build; an error, not a CPU run, where that build or the GPU is missing).
    #[arg(long, default_value = "cpu")]
    device: String,
}

impl Backend {
    fn options(&self) -> anyhow::Result<LoadOptions> {
        let backend = BackendKind::parse(&self.backend)
            .ok_or_else(|| user(anyhow!("--backend {}: expected ort or tract", self.backend)))?;
        let device = Device::parse(&self.device).ok_or_else(|| {
            user(anyhow!(
                "--device {}: expected cpu, cuda, cuda:N, tensorrt or tensorrt:N",
                self.device
            ))
        })?;
        let precision = match &self.precision {
            Some(p) => Precision::parse(p)
                .ok_or_else(|| user(anyhow!("--precision {p}: expected f32, f16, int8 or int4")))?,
            // r2rgen's float16 UNet runs on the CPU; on a GPU onnxruntime runs the float32 graph
            None if device.is_gpu() => Precision::Float32,
            None => Precision::Float16,
        };
        let mut o = LoadOptions {
            backend,
            precision,
            device,
            ..LoadOptions::default()
        };
        if let Some(t) = self.threads {
            o.threads = t;
        }
        Ok(o)
    }
}

#[derive(Args)]
pub struct InfoArgs {
    /// Model directory (policy.json, encoder.onnx, unet.onnx).
    model: PathBuf,
    #[command(flatten)]
    backend: Backend,
}

#[derive(Args)]
pub struct RunArgs {
    /// Model directory.
    model: PathBuf,
    /// Source bundle (setup.toml and recordings; annotation.json is not needed).
    #[arg(long)]
    bundle: PathBuf,
    /// Recording of the bundle to feed.
    #[arg(long, default_value_t = 0)]
    recording: usize,
    /// Predict every k-th frame (default: Ta, the executed chunk length).
    #[arg(long)]
    every: Option<usize>,
    /// State/action rotation the policy was trained with.
    #[arg(long, default_value = "rotvec_home")]
    rotation: String,
    /// Noise seed (prediction k uses seed + k).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    backend: Backend,
}

#[derive(Args)]
pub struct BenchArgs {
    /// Model directory.
    model: PathBuf,
    /// Timed runs per figure (at least 50).
    #[arg(long, default_value_t = 50)]
    runs: usize,
    #[command(flatten)]
    backend: Backend,
}

#[derive(Args)]
pub struct AccuracyArgs {
    /// Model directory.
    model: PathBuf,
    /// Random observation windows (each with its own noise).
    #[arg(long, default_value_t = 64)]
    draws: usize,
    /// Seed of the observations and noises.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The precision compared with float32 (--precision) and how it runs.
    #[command(flatten)]
    backend: Backend,
}

/// Loads a policy; a missing runtime or a broken directory is the user's to fix.
fn load(model: &std::path::Path, b: &Backend) -> anyhow::Result<Policy> {
    Policy::load(model, b.options()?).map_err(|e| match e {
        PolicyError::Runtime { .. } => anyhow::Error::new(e),
        other => user(other),
    })
}

pub fn policy(cmd: &PolicyCmd) -> anyhow::Result<()> {
    match cmd {
        PolicyCmd::Info(a) => info(a),
        PolicyCmd::Run(a) => run(a),
        PolicyCmd::Bench(a) => bench(a),
        PolicyCmd::Accuracy(a) => accuracy(a),
    }
}

/// Goal bounds of r2rgen's action layout (per arm: x y z in metres, the
/// rotation vector in radians, gripper width in metres).
const ACCURACY_GOAL: [(&str, f32); 7] = [
    ("x", 1e-3),
    ("y", 1e-3),
    ("z", 1e-3),
    ("rx", 5e-3),
    ("ry", 5e-3),
    ("rz", 5e-3),
    ("gripper", 5e-4),
];

fn accuracy(a: &AccuracyArgs) -> anyhow::Result<()> {
    use rand::{Rng, SeedableRng};
    if a.draws == 0 {
        return Err(user(anyhow!("--draws 0: at least 1")));
    }
    let options = a.backend.options()?;
    if options.precision == Precision::Float32 {
        return Err(user(anyhow!(
            "--precision f32 is the reference; name the one to compare ({})",
            if options.device.is_gpu() {
                "int8 or int4: f16 runs on the CPU only"
            } else {
                "f16, int8 or int4"
            }
        )));
    }
    let mut reduced = load(&a.model, &a.backend)?;
    let mut exact = Policy::load(
        &a.model,
        LoadOptions {
            precision: Precision::Float32,
            ..options
        },
    )
    .map_err(|e| match e {
        PolicyError::Runtime { .. } => anyhow::Error::new(e),
        other => user(other),
    })?;
    let spec = exact.spec().clone();
    let da = spec.action_dim;
    let pre = &spec.preprocess;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let (mut max, mut sum) = (vec![0.0f64; da], vec![0.0f64; da]);
    let mut chunk = vec![0.0; spec.n_action_steps * da];
    let mut noise = Vec::new();
    let mut values = 0usize;
    let bar = indicatif::ProgressBar::new(a.draws as u64);
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let t0 = std::time::Instant::now();
    for k in 0..a.draws {
        // points inside the model's own near/far crop, states inside its
        // normalizer's limits (normalized [-1, 1])
        let frames: Vec<(Vec<glam::Vec3>, Vec<f32>)> = (0..spec.n_obs_steps)
            .map(|_| {
                let pts = (0..spec.num_points)
                    .map(|_| {
                        let z = rng.random_range(pre.near_m..pre.far_m);
                        glam::Vec3::new(
                            rng.random_range(-0.4..0.4) * z,
                            rng.random_range(-0.3..0.3) * z,
                            z,
                        )
                    })
                    .collect();
                let st = &spec.normalizer.agent_pos;
                let state = st
                    .scale
                    .iter()
                    .zip(&st.offset)
                    .map(|(s, o)| (rng.random_range(-1.0f32..1.0) - o) / s)
                    .collect();
                (pts, state)
            })
            .collect();
        let p: Vec<&[glam::Vec3]> = frames.iter().map(|f| f.0.as_slice()).collect();
        let s: Vec<&[f32]> = frames.iter().map(|f| f.1.as_slice()).collect();
        exact.noise(
            a.seed.wrapping_mul(1_000_003).wrapping_add(k as u64),
            &mut noise,
        );
        exact.predict_window(&p, &s, &noise, &mut chunk)?;
        let want = exact.action_pred().to_vec();
        reduced.predict_window(&p, &s, &noise, &mut chunk)?;
        for (i, (x, y)) in reduced.action_pred().iter().zip(&want).enumerate() {
            let d = f64::from((x - y).abs());
            max[i % da] = max[i % da].max(d);
            sum[i % da] += d;
        }
        values += want.len() / da;
        bar.inc(1);
        // the bar draws only on a terminal: a log gets a line per tenth
        if !terminal && ((k + 1) * 10 / a.draws.max(1) > k * 10 / a.draws.max(1)) {
            eprintln!(
                "policy accuracy: {}/{} draws ({:.0} s)",
                k + 1,
                a.draws,
                t0.elapsed().as_secs_f64()
            );
        }
    }
    bar.finish_and_clear();
    let layout = da % 7 == 0;
    println!(
        "{} against float32, {} draws of {} steps ({}):",
        options.precision.name(),
        a.draws,
        spec.horizon,
        reduced.backend().describe()
    );
    println!(
        "{:<10} {:>14} {:>14} {:>10}",
        "column", "max |diff|", "mean |diff|", "goal"
    );
    let mut within = true;
    let mut cols = Vec::new();
    for c in 0..da {
        let (name, goal) = if layout {
            let (n, g) = ACCURACY_GOAL[c % 7];
            (
                format!(
                    "{}{n}",
                    if da > 7 {
                        format!("arm{} ", c / 7)
                    } else {
                        String::new()
                    }
                ),
                Some(g),
            )
        } else {
            (format!("{c}"), None)
        };
        let mean = sum[c] / values as f64;
        if let Some(g) = goal {
            within &= max[c] <= f64::from(g);
        }
        println!(
            "{name:<10} {:>14.3e} {:>14.3e} {:>10}",
            max[c],
            mean,
            goal.map_or("-".to_string(), |g| format!("{g:.0e}"))
        );
        cols.push(serde_json::json!({"column": name, "max": max[c], "mean": mean, "goal": goal}));
    }
    if layout {
        println!(
            "within the goal (1 mm, 0.005 rad, 0.5 mm gripper) in every column: {}",
            if within { "yes" } else { "no" }
        );
    }
    print_json(&serde_json::json!({
        "precision": options.precision.name(),
        "draws": a.draws,
        "backend": reduced.backend().describe(),
        "columns": cols,
        "within_goal": layout.then_some(within),
    }))
}

fn range(v: &[f32]) -> [f32; 2] {
    let lo = v.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    [lo, hi]
}

/// A line on stderr when `spec` records no training (the shipped
/// `models/tiny_*` are random-init fixtures): its actions mean nothing.
pub(super) fn note_untrained(dir: &std::path::Path, spec: &PolicySpec) {
    if spec.training.is_none() {
        eprintln!(
            "note: {} records no training (policy.json has no `training`; source: {:?}): an untrained fixture has the right shapes and speed but no skill",
            dir.display(),
            spec.source
        );
    }
}

fn info(a: &InfoArgs) -> anyhow::Result<()> {
    // the description comes from policy.json; the graphs are loaded and
    // checked against it when the runtime is there, and when it is not
    // (e.g. on a training machine) the model is still described
    let (spec, backend, threads) = match Policy::load(&a.model, a.backend.options()?) {
        Ok(p) => (
            p.spec().clone(),
            serde_json::Value::from(p.backend().describe()),
            serde_json::Value::from(p.backend().threads()),
        ),
        Err(e @ (PolicyError::OrtLibrary { .. } | PolicyError::Runtime { .. })) => {
            eprintln!("note: {e}; the model is described from policy.json, its graphs unchecked");
            (
                PolicySpec::load(&a.model).map_err(user)?,
                serde_json::Value::Null,
                serde_json::Value::Null,
            )
        }
        Err(e) => return Err(user(e)),
    };
    note_untrained(&a.model, &spec);
    let s = &spec;
    // the raw range that maps to [-1, 1]: x = (n - offset) / scale
    let raw = |n: &r2rgen::policy::AffineSpec| -> Vec<[f32; 2]> {
        n.scale
            .iter()
            .zip(&n.offset)
            .map(|(sc, of)| {
                let (a, b) = ((-1.0 - of) / sc, (1.0 - of) / sc);
                [a.min(b), a.max(b)]
            })
            .collect()
    };
    print_json(&serde_json::json!({
        "model": a.model,
        "source": s.source,
        "parameters": s.parameters,
        "backend": backend,
        "threads": threads,
        "n_obs_steps": s.n_obs_steps,
        "horizon": s.horizon,
        "n_action_steps": s.n_action_steps,
        "state_dim": s.state_dim,
        "action_dim": s.action_dim,
        "num_points": s.num_points,
        "feature_dim": s.feature_dim,
        "global_cond_dim": s.n_obs_steps * s.feature_dim,
        "scheduler": {
            "prediction_type": s.scheduler.prediction_type,
            "timesteps": s.scheduler.timesteps,
            "clip_sample": s.scheduler.clip_sample,
            "alphas_cumprod_range": range(&s.scheduler.alphas_cumprod.iter().map(|v| *v as f32).collect::<Vec<_>>()),
        },
        "action_range": raw(&s.normalizer.action),
        "state_range": raw(&s.normalizer.agent_pos),
        "preprocess": s.preprocess,
        "unet": s.unet,
        "reduced": s.reduced,
        "training": s.training,
    }))
}

fn run(a: &RunArgs) -> anyhow::Result<()> {
    let mut policy = load(&a.model, &a.backend)?;
    let spec = policy.spec().clone();
    // frames and measured states are all it needs: a bundle fresh from
    // `record` (no annotation yet) runs too
    let bundle = Bundle::read_draft(&a.bundle).map_err(user)?.bundle;
    let rec = bundle.recordings.get(a.recording).ok_or_else(|| {
        user(anyhow!(
            "{}: --recording {} but the bundle holds {}",
            a.bundle.display(),
            a.recording,
            bundle.recordings.len()
        ))
    })?;
    let rig = super::bundle_rig(&a.bundle, &bundle.setup)?;
    let rotation = Rotation::parse(&a.rotation).ok_or_else(|| {
        user(anyhow!(
            "--rotation {}: expected rotvec_home, rot6d or quat",
            a.rotation
        ))
    })?;
    let layout = StateLayout::for_rig(&rig, rotation);
    if layout.dims() != spec.state_dim || layout.dims() != spec.action_dim {
        return Err(user(anyhow!(
            "{}: the {} rig with {} rows has {} columns; the policy wants state {} / action {}",
            a.model.display(),
            rig.name,
            a.rotation,
            layout.dims(),
            spec.state_dim,
            spec.action_dim
        )));
    }
    let profile = bundle.setup.camera.profile.clone();
    let mut processor =
        CameraAwareProcessor::new(profile.intrinsics, profile.processing()).map_err(user)?;
    policy.check_processor(&processor).map_err(user)?;
    let every = a.every.unwrap_or(spec.n_action_steps).max(1);
    let (w, h) = (profile.intrinsics.width, profile.intrinsics.height);
    let arm_names: Vec<&str> = rig.arms.iter().map(|arm| arm.name.as_str()).collect();
    let row = |frame: &r2rgen::source::Frame, action: bool| -> anyhow::Result<Vec<f32>> {
        let mut out = Vec::with_capacity(layout.dims());
        for (k, name) in arm_names.iter().enumerate() {
            let f =
                frame.arms.iter().find(|x| x.name == *name).ok_or_else(|| {
                    user(anyhow!("{}: a frame lacks arm {name}", a.bundle.display()))
                })?;
            if action {
                layout.push_arm(k, &f.action_base_from_ee, f.action_gripper_width, &mut out);
            } else {
                layout.push_arm(k, &f.base_from_ee, f.gripper_width, &mut out);
            }
        }
        Ok(out)
    };
    let (da, ta) = (spec.action_dim, spec.n_action_steps);
    let mut noise = Vec::new();
    let mut chunk = vec![0.0; ta * da];
    let mut predictions = 0usize;
    println!(
        "{} on {} recording {} ({} frames; predicting every {every}): per chunk the mean |xyz| gap (mm) to the recorded actions and the first action of each",
        policy.backend().describe(),
        a.bundle.display(),
        a.recording,
        rec.frames.len()
    );
    for (t, frame) in rec.frames.iter().enumerate() {
        let depth = DepthImage::Millimetres {
            width: w,
            height: h,
            data: frame.depth_mm.clone(),
        };
        let state = row(frame, false)?;
        policy
            .push_depth(
                &mut processor,
                &depth,
                Some(&frame.colour),
                &state,
                a.seed ^ t as u64,
            )
            .with_context(|| format!("frame {t}"))?;
        if t % every != 0 {
            continue;
        }
        policy.noise(a.seed + t as u64, &mut noise);
        policy
            .predict(&noise, &mut chunk)
            .with_context(|| format!("frame {t}"))?;
        let mut gap = 0.0;
        let mut n = 0;
        let mut recorded = Vec::new();
        for (j, f) in rec.frames[t..].iter().take(ta).enumerate() {
            let r = row(f, true)?;
            for arm in 0..arm_names.len() {
                let o = arm * (4 + rotation.dims());
                let p = &chunk[j * da + o..j * da + o + 3];
                gap +=
                    ((p[0] - r[o]).powi(2) + (p[1] - r[o + 1]).powi(2) + (p[2] - r[o + 2]).powi(2))
                        .sqrt();
                n += 1;
            }
            recorded.push(r);
        }
        let gap_mm = if n > 0 {
            1e3 * gap / n as f32
        } else {
            f32::NAN
        };
        let fmt = |v: &[f32]| {
            v.iter()
                .map(|x| format!("{x:+.3}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!(
            "frame {t:4}: gap {gap_mm:8.1} mm  predicted [{}]  recorded [{}]  ({:.1} ms)",
            fmt(&chunk[..da]),
            recorded.first().map(|r| fmt(r)).unwrap_or_default(),
            1e3 * (policy.timings().encode_s + policy.timings().denoise_s)
        );
        predictions += 1;
    }
    println!("{predictions} predictions");
    Ok(())
}

fn stats(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    (q(0.5) * 1e3, q(0.99) * 1e3)
}

fn time<F: FnMut() -> anyhow::Result<()>>(runs: usize, mut f: F) -> anyhow::Result<(f64, f64)> {
    for _ in 0..3 {
        f()?;
    }
    let mut v = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t0 = std::time::Instant::now();
        f()?;
        v.push(t0.elapsed().as_secs_f64());
    }
    Ok(stats(v))
}

fn bench(a: &BenchArgs) -> anyhow::Result<()> {
    if a.runs < 50 {
        return Err(user(anyhow!("--runs {}: at least 50", a.runs)));
    }
    let mut policy = load(&a.model, &a.backend)?;
    let spec = policy.spec().clone();
    let n = spec.num_points;
    // first (before ONNX Runtime's pool is busy), the live preprocessing of one rendered 640x576 frame (place_bottle, exterior)
    let frame = super::sim::render_frame(None, Some("place_bottle"), None, None, false, 0)?;
    let mut processor =
        CameraAwareProcessor::new(frame.profile.intrinsics, frame.profile.processing())
            .map_err(user)?;
    let colour: Vec<r2rgen::geom::Rgb> = frame.target.rgb.clone();
    let mut cloud = r2rgen::geom::PointCloud::with_capacity(n, true);
    let live = time(a.runs, || {
        Ok(processor.process_depth(&frame.depth, Some(&colour), 0, &mut cloud)?)
    })?;
    // inputs inside the normalizer's range; points 0.55..1.55 m in front
    let pts: Vec<glam::Vec3> = (0..n)
        .map(|i| {
            let f = i as f32 / n as f32;
            glam::Vec3::new((f * 37.0).sin() * 0.4, (f * 53.0).cos() * 0.3, 0.55 + f)
        })
        .collect();
    let state: Vec<f32> = spec
        .normalizer
        .agent_pos
        .scale
        .iter()
        .zip(&spec.normalizer.agent_pos.offset)
        .map(|(s, o)| (0.2 - o) / s)
        .collect();
    let mut noise = Vec::new();
    policy.noise(0, &mut noise);
    let mut chunk = vec![0.0; spec.n_action_steps * spec.action_dim];
    policy.push_points(&pts, &state)?;
    let encoder = time(a.runs, || Ok(policy.push_points(&pts, &state)?))?;
    let cond = policy.global_cond().to_vec();
    let mut out = vec![0.0; spec.horizon * spec.action_dim];
    let step = time(a.runs, || {
        Ok(policy.backend_mut().denoise(
            &noise,
            spec.scheduler.timesteps[0] as i64,
            &cond,
            &mut out,
        )?)
    })?;
    // the frames alternate between two clouds 1 mm apart, so that every
    // prediction has a new global condition (as live frames do)
    let shifted: Vec<glam::Vec3> = pts.iter().map(|p| *p + glam::Vec3::Z * 1e-3).collect();
    let mut flip = false;
    let full = time(a.runs, || {
        flip = !flip;
        policy.push_points(if flip { &shifted } else { &pts }, &state)?;
        Ok(policy.predict(&noise, &mut chunk)?)
    })?;
    let window: Vec<&[glam::Vec3]> = (0..spec.n_obs_steps).map(|_| pts.as_slice()).collect();
    let states: Vec<&[f32]> = (0..spec.n_obs_steps).map(|_| state.as_slice()).collect();
    let cold = time(a.runs, || {
        Ok(policy.predict_window(&window, &states, &noise, &mut chunk)?)
    })?;
    let (w, h) = frame.depth.size();
    let split = processor.timings();
    println!(
        "{} threads {} | {} | To {} Tp {} Ta {} | {} runs each",
        policy.backend().describe(),
        policy.backend().threads(),
        a.model.display(),
        spec.n_obs_steps,
        spec.horizon,
        spec.n_action_steps,
        a.runs
    );
    println!("{:<52} {:>10} {:>10}", "figure", "median ms", "p99 ms");
    let rows = [
        ("encoder (one frame)", encoder),
        ("UNet step", step),
        (
            "full prediction (1 encoder + 10 steps, cached history)",
            full,
        ),
        ("full prediction (To encoders + 10 steps, no cache)", cold),
    ];
    for (name, (med, p99)) in rows {
        println!("{name:<52} {med:>10.2} {p99:>10.2}");
    }
    println!(
        "{:<52} {:>10.2} {:>10.2}",
        format!("live preprocessing ({w}x{h} depth -> {n} points)"),
        live.0,
        live.1
    );
    println!(
        "  (last run: depth tests and back-projection {:.2} ms, voxel grid and sampling {:.2} ms; {} voxels)",
        split.cap_s * 1e3,
        split.downsample_s * 1e3,
        processor.last_voxel_count()
    );
    print_json(&serde_json::json!({
        "backend": policy.backend().describe(),
        "threads": policy.backend().threads(),
        "runs": a.runs,
        "encoder_ms": {"median": encoder.0, "p99": encoder.1},
        "unet_step_ms": {"median": step.0, "p99": step.1},
        "full_prediction_ms": {"median": full.0, "p99": full.1},
        "full_prediction_uncached_ms": {"median": cold.0, "p99": cold.1},
        "live_preprocessing_ms": {"median": live.0, "p99": live.1, "width": w, "height": h},
    }))
}
