//! `r2rgen import`: recordings made elsewhere into source bundles.

use std::path::{Path, PathBuf};

use anyhow::anyhow;
use clap::{Args, Subcommand};
use r2rgen::source::objects;
use r2rgen::source::rosbag::{self, ImportOptions, Topics};

use super::{print_json, user};

#[derive(Subcommand)]
pub enum ImportCmd {
    /// A ROS 2 bag (MCAP, CDR): depth, colour, camera info, joint states and
    /// TF into a bundle's recording, setup.toml and empty scene; lists the
    /// bag's topics with --list.
    Rosbag(Box<RosbagArgs>),
    /// One object into a bundle: its poses from a FoundationPose output
    /// directory, its template from a mesh (OBJ, PLY, STL; sampled) or a
    /// completed cloud (PLY), its first-frame mask from a SAM-style PNG.
    Object(ObjectArgs),
    /// A DP3/DemoGen zarr (clouds in the base frame, 7-D state and delta
    /// actions) and its task file (first-frame object boxes, segments,
    /// camera) into a cloud source for `generate --source`.
    Demogen(super::cloud::DemogenArgs),
}

#[derive(Subcommand)]
pub enum ExportCmd {
    /// A bundle's frames in the layout FoundationPose and SAM read:
    /// rgb/%06d.png, depth/%06d.png (mm), cam_K.txt.
    Foundationpose(ExportFpArgs),
}

#[derive(Args)]
pub struct ExportFpArgs {
    /// The bundle (after `record` or `import rosbag`).
    bundle: PathBuf,
    /// Output directory (must not exist).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
pub struct ObjectArgs {
    /// The bundle to add the object to.
    bundle: PathBuf,
    /// Object id (1, 2, …; the annotation's).
    #[arg(long)]
    id: u32,
    /// FoundationPose's output for this object: the directory of one
    /// NAME.txt per frame, the 4x4 cam_from_obj in metres (its ob_in_cam/).
    #[arg(long)]
    poses: PathBuf,
    /// The object's template, in the frame FoundationPose tracked: a mesh
    /// (.obj, .stl, .ply with faces), sampled, or a completed cloud (.ply).
    #[arg(long)]
    template: PathBuf,
    /// Scale of the template file's units to metres (0.001 for millimetres).
    #[arg(long, default_value_t = 1.0)]
    scale: f64,
    /// Mesh sampling density, points per m² (the sim's templates': 2.5 mm apart).
    #[arg(long, default_value_t = r2rgen::sim::record::TEMPLATE_DENSITY)]
    density: f64,
    /// Mesh sampling seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The first frame's mask (SAM's output): any PNG; non-zero is the object.
    #[arg(long)]
    mask: PathBuf,
    /// In a grey label image, the value that is this object.
    #[arg(long)]
    mask_label: Option<u16>,
    /// Replace the object if the bundle has it.
    #[arg(long)]
    replace: bool,
}

#[derive(Args)]
pub struct RosbagArgs {
    /// The bag: a ROS 2 MCAP file (`ros2 bag record -s mcap`) or the
    /// directory `ros2 bag` wrote, holding one .mcap.
    bag: PathBuf,
    /// Output bundle directory (must not exist).
    #[arg(long, required_unless_present = "list")]
    out: Option<PathBuf>,
    /// Print the bag's topics (type, messages, pixel encoding) and exit.
    #[arg(long)]
    list: bool,
    /// The rig recorded with: a built-in name or a rig.toml (default: the task's).
    #[arg(long)]
    robot: Option<String>,
    /// The task, written into setup.toml (a built-in name or a task TOML).
    #[arg(long)]
    task: Option<String>,
    /// The rig camera the images come from (default: the task's first, else the rig's first).
    #[arg(long)]
    camera: Option<String>,
    /// Depth images (sensor_msgs/msg/Image, 16UC1 mm or 32FC1 m; default: the one such topic).
    #[arg(long)]
    depth_topic: Option<String>,
    /// Colour images registered to depth (rgb8, bgr8, rgba8, bgra8; default: the one such topic).
    #[arg(long)]
    color_topic: Option<String>,
    /// The depth camera's sensor_msgs/msg/CameraInfo (default: camera_info beside the depth topic).
    #[arg(long)]
    camera_info_topic: Option<String>,
    /// sensor_msgs/msg/JointState (default: the one such topic).
    #[arg(long)]
    joint_states_topic: Option<String>,
    /// tf2_msgs/msg/TFMessage, dynamic (default: /tf when present).
    #[arg(long)]
    tf_topic: Option<String>,
    /// tf2_msgs/msg/TFMessage, static (default: /tf_static when present).
    #[arg(long)]
    tf_static_topic: Option<String>,
    /// Frame rate of the recording (Hz): the policy's.
    #[arg(long, default_value_t = 5.0)]
    rate: f64,
    /// Largest gap (ms) from a depth image to its colour image and to the
    /// joint states interpolated at its stamp.
    #[arg(long, default_value_t = 20.0)]
    tolerance_ms: f64,
    /// The demonstration ends this many seconds after the first depth
    /// image; the images from then on (the table cleared) are the empty scene.
    #[arg(long, conflicts_with = "empty_bag")]
    empty_from: Option<f64>,
    /// A second bag of the same topics showing the empty scene.
    #[arg(long)]
    empty_bag: Option<PathBuf>,
    /// Depth images whose per-pixel median is the empty scene.
    #[arg(long, default_value_t = 5)]
    empty_frames: usize,
    /// Per arm (rig order), what precedes its URDF joint names in the joint
    /// states, comma-separated (default: nothing for one arm, ARM_ for several).
    #[arg(long, value_delimiter = ',')]
    joint_prefix: Option<Vec<String>>,
    /// TF frame of the camera's mount: the arm base for a camera on the
    /// base, the tool for a wrist camera (default: the chain's base or tip link).
    #[arg(long)]
    mount_frame: Option<String>,
    /// The mobile base in the world: x,y,z (m),roll,pitch,yaw (rad);
    /// default: docked as in the sim, where the built-in tasks' regions are.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    base_pose: Vec<f64>,
    /// The lift's position (metres) on a rig with a lift (default the rig's).
    #[arg(long)]
    lift: Option<f64>,
}

pub fn import_cmd(cmd: ImportCmd) -> anyhow::Result<()> {
    match cmd {
        ImportCmd::Rosbag(a) => import_rosbag(&a),
        ImportCmd::Object(a) => import_object(&a),
        ImportCmd::Demogen(a) => super::cloud::import(&a),
    }
}

pub fn export_cmd(cmd: ExportCmd) -> anyhow::Result<()> {
    match cmd {
        ExportCmd::Foundationpose(a) => {
            if a.out.exists() {
                return Err(user(anyhow!(
                    "--out {}: already exists; choose a new directory",
                    a.out.display()
                )));
            }
            // the bar draws only on a terminal: a log gets a line per tenth
            let bar = indicatif::ProgressBar::new(0);
            let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
            let n = objects::export_frames_with(&a.bundle, &a.out, |done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
                if !terminal && (done * 10 / total.max(1) > (done - 1) * 10 / total.max(1)) {
                    eprintln!("export foundationpose: {done}/{total} frames");
                }
            })
            .map_err(user)?;
            bar.finish_and_clear();
            eprintln!(
                "wrote {n} frames to {}: run SAM on rgb/000000.png for each object's mask and FoundationPose on the directory \
                 (its ob_in_cam/ then holds one pose per frame), then r2rgen import object",
                a.out.display()
            );
            print_json(&serde_json::json!({"bundle": a.bundle, "out": a.out, "frames": n}))
        }
    }
}

fn import_object(a: &ObjectArgs) -> anyhow::Result<()> {
    use r2rgen::source::Bundle;
    let (setup, rec) = Bundle::read_recording(&a.bundle, 0).map_err(user)?;
    let k = setup.camera.profile.intrinsics;
    let n = rec.frames.len();
    let (cam_from_obj, span) = objects::read_pose_dir(&a.poses, n).map_err(user)?;
    let (template, from) =
        objects::template(&a.template, a.scale, a.density, a.seed).map_err(user)?;
    let mask = objects::mask_from_png(&a.mask, k.width, k.height, a.mask_label).map_err(user)?;
    let obj = objects::ImportedObject {
        id: a.id,
        template,
        mask,
        mask_size: (k.width, k.height),
        cam_from_obj,
    };
    objects::write_object(&a.bundle, &obj, a.replace).map_err(user)?;
    let report = objects::ObjectReport {
        id: a.id,
        template_points: obj.template.len(),
        template_from: from,
        extent_m: obj
            .template
            .bounds()
            .map_or(0.0, |(lo, hi)| (hi - lo).max_element() as f64),
        mask_pixels: obj.mask.iter().filter(|m| **m > 0).count(),
        poses: span,
    };
    eprintln!(
        "object {} into {}: {} template points ({}), {} mask pixels, poses {}.txt .. {}.txt as frames 0 .. {}; \
         check them with r2rgen inspect {} --png DIR",
        a.id,
        a.bundle.display(),
        report.template_points,
        report.template_from,
        report.mask_pixels,
        report.poses.0,
        report.poses.1,
        n.saturating_sub(1),
        a.bundle.display()
    );
    print_json(&report)
}

/// The .mcap file of a bag path: the file, or the one .mcap in its directory.
fn bag_file(p: &Path) -> anyhow::Result<PathBuf> {
    if !p.is_dir() {
        return Ok(p.to_path_buf());
    }
    let mut found: Vec<PathBuf> = std::fs::read_dir(p)
        .map_err(|e| user(anyhow!("{}: {e}", p.display())))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|f| f.extension().is_some_and(|x| x == "mcap"))
        .collect();
    found.sort();
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(user(anyhow!(
            "{}: no .mcap file in the bag directory",
            p.display()
        ))),
        n => Err(user(anyhow!(
            "{}: {n} .mcap files (a split bag); join them first (`ros2 bag convert`) or give one",
            p.display()
        ))),
    }
}

fn read_bag(p: &Path) -> anyhow::Result<(PathBuf, Vec<u8>)> {
    let f = bag_file(p)?;
    let bytes = r2rgen::fsutil::read_regular(&f, r2rgen::fsutil::MAX_FILE_BYTES)
        .map_err(|e| user(anyhow!("{}: {e}", f.display())))?;
    Ok((f, bytes))
}

fn import_rosbag(a: &RosbagArgs) -> anyhow::Result<()> {
    let (path, bytes) = read_bag(&a.bag)?;
    if a.list {
        let topics = rosbag::list_topics(&bytes, &path).map_err(user)?;
        return print_json(&serde_json::json!({"bag": path, "topics": topics}));
    }
    let Some(out) = &a.out else {
        return Err(user(anyhow!("--out: give the bundle directory to write")));
    };
    if out.exists() {
        return Err(user(anyhow!(
            "--out {}: already exists; choose a new directory",
            out.display()
        )));
    }
    let task = a
        .task
        .as_deref()
        .map(super::generate::load_task)
        .transpose()?;
    let rig = match (&a.robot, &task) {
        (Some(r), _) => super::load_rig(r, "--robot")?,
        (None, Some(t)) => super::load_rig(&t.robot, &format!("task {} robot", t.name))?,
        (None, None) => {
            return Err(user(anyhow!(
                "--robot: give the rig the bag was recorded with (or --task, whose robot it is)"
            )));
        }
    };
    if let Some(t) = &task {
        super::check_task_rig(t, &rig, "--robot")?;
    }
    let camera = match (&a.camera, &task) {
        (Some(c), _) => c.clone(),
        (None, Some(t)) if !t.cameras.is_empty() => t.cameras[0].clone(),
        _ => rig
            .cameras
            .first()
            .map(|c| c.name.clone())
            .ok_or_else(|| user(anyhow!("rig {} has no camera", rig.name)))?,
    };
    let empty = a.empty_bag.as_deref().map(read_bag).transpose()?;
    let mut opts = ImportOptions::new(&camera);
    opts.topics = Topics {
        depth: a.depth_topic.clone(),
        color: a.color_topic.clone(),
        camera_info: a.camera_info_topic.clone(),
        joint_states: a.joint_states_topic.clone(),
        tf: a.tf_topic.clone(),
        tf_static: a.tf_static_topic.clone(),
    };
    opts.rate_hz = a.rate;
    opts.tolerance_ms = a.tolerance_ms;
    opts.task = task.as_ref().map(|t| t.name.clone());
    opts.empty_from_s = a.empty_from;
    opts.empty_frames = a.empty_frames;
    opts.joint_prefix = a.joint_prefix.clone();
    opts.mount_frame = a.mount_frame.clone();
    opts.world_from_mobile_base = super::record::base_pose(&a.base_pose, &rig)?;
    opts.lift = a.lift;
    let t0 = std::time::Instant::now();
    let imported = rosbag::import(
        &bytes,
        &path,
        empty.as_ref().map(|(p, b)| (b.as_slice(), p.as_path())),
        &rig,
        &opts,
    )
    .map_err(user)?;
    for w in &imported.report.warnings {
        tracing::warn!("{w}");
    }
    r2rgen::source::Bundle::write_recorded(
        out,
        &imported.setup,
        &imported.recording,
        &imported.empty_scene,
        imported.rig.as_ref(),
    )
    .map_err(user)?;
    let missing = r2rgen::source::recorded_missing(imported.recording.frames.len());
    eprintln!(
        "wrote {} ({} frames at {} Hz); before `generate` it still needs:",
        out.display(),
        imported.recording.frames.len(),
        a.rate
    );
    for m in &missing {
        eprintln!("  {m}");
    }
    print_json(&serde_json::json!({
        "out": out, "bag": path, "robot": imported.setup.robot, "rig": rig.name,
        "camera": camera, "task": opts.task, "rate_hz": a.rate,
        "report": imported.report, "seconds": t0.elapsed().as_secs_f64(), "missing": missing,
    }))
}
