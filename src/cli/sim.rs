//! `r2rgen sim`: render a frame, record a source bundle, replay one.

use std::path::PathBuf;

use anyhow::{anyhow, bail};
use clap::{Args, Subcommand};

use super::{print_json, user};

#[derive(Args)]
pub struct RecordArgs {
    /// Task (built-in name, e.g. place_bottle, or a task TOML).
    #[arg(long, default_value = "place_bottle")]
    task: String,
    /// Rig to record with: a built-in name or a rig.toml (default: the
    /// task's). It must be the robot the task runs on (the same rig
    /// `name`); one that is not built in is copied into the bundle's `rig/`.
    #[arg(long)]
    robot: Option<String>,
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
pub enum SimCmd {
    /// Render one frame of the default scene and write a PNG: depth colour map, colour, segmentation.
    Render(RenderArgs),
    /// Run a task's scripted expert and write a source bundle.
    Record(RecordArgs),
    /// Execute a bundle's recorded actions in the sim from its first-frame layout; prints whether the task succeeded.
    Replay(ReplayArgs),
}

#[derive(Args)]
pub struct ReplayArgs {
    /// Bundle directory.
    dir: PathBuf,
}

#[derive(Args)]
pub struct RenderArgs {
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
    let task = task.map(super::generate::load_task).transpose()?;
    let robot_name = robot
        .map(str::to_string)
        .or_else(|| task.as_ref().map(|t| t.robot.clone()))
        .unwrap_or_else(|| "ur5e".into());
    let rig = super::load_rig(&robot_name, "--robot")?;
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

pub fn sim_render(args: &RenderArgs) -> anyhow::Result<()> {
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

pub fn sim_record(args: &RecordArgs) -> anyhow::Result<()> {
    use r2rgen::sim::record::{RecordOptions, record};
    let task = super::generate::load_task(&args.task)?;
    let rig = match &args.robot {
        Some(r) => {
            let rig = super::load_rig(r, "--robot")?;
            super::check_task_rig(&task, &rig, "--robot")?;
            rig
        }
        None => super::load_rig(&task.robot, &format!("task {} robot", task.name))?,
    };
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
    // the spinner draws only on a terminal: a log gets a line per 25 frames
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let bundle = record(&task, rig, &opts, |done| {
        bar.set_message(format!("recording {}: frame {done}", task.name));
        bar.tick();
        if !terminal && done > 0 && done % 25 == 0 {
            eprintln!(
                "sim record {}: {done} frames ({:.0} s)",
                task.name,
                t0.elapsed().as_secs_f64()
            );
        }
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

pub fn sim_replay(args: &ReplayArgs) -> anyhow::Result<()> {
    use r2rgen::sim::episode::Episode;
    use r2rgen::sim::task::TablePose;
    use r2rgen::source::Bundle;
    let draft = Bundle::read_draft(&args.dir).map_err(user)?;
    let b = draft.bundle;
    let task_name = b
        .setup
        .task
        .clone()
        .ok_or_else(|| user(anyhow!("{}: setup.toml names no task", args.dir.display())))?;
    let task = super::generate::load_task(&task_name)?;
    // the objects are placed where their first-frame poses put them: a
    // bundle fresh from `record` has none yet
    if b.objects.len() != task.objects.len() {
        return Err(user(anyhow!(
            "{}: the replay places the task's {} objects where their poses (poses/ID/) put them in frame 0, and the bundle has poses for {}{}: add them (import object, annotate), or replay the recording with deploy --replay {}",
            args.dir.display(),
            task.objects.len(),
            b.objects.len(),
            if draft.complete {
                ""
            } else {
                " (no annotation.json yet)"
            },
            args.dir.display()
        )));
    }
    let rig = super::bundle_rig(&args.dir, &b.setup)?;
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
