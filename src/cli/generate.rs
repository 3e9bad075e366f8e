//! `r2rgen generate`: the CLI of the generation pipeline.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, anyhow};
use clap::Args;
use r2rgen::augment::{AugmentOptions, Workspace};
use r2rgen::camera::FillMode;
use r2rgen::dataset::Rotation;
use r2rgen::dataset::zarr::OutputClaim;
use r2rgen::generate::{GenerateOptions, Pipeline, Shard, run, run_claimed};
use r2rgen::parse::{ParseOptions, ParsedSource};
use r2rgen::robot::builtin_rig;
use r2rgen::sim::task::TaskSpec;
use r2rgen::source::Bundle;

use super::{print_json, user};

/// `r2rgen generate` arguments.
#[derive(Args)]
pub struct GenerateArgs {
    /// Source bundle directory (default: record place_bottle in the sim into a temporary bundle).
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// Without --source: keep the recorded temporary bundle (deleted at the end otherwise).
    #[arg(long)]
    pub keep_source: bool,
    /// Task: a built-in name or a task TOML (workspace regions); default: the bundle's task.
    #[arg(long)]
    pub task: Option<String>,
    /// Output dataset directory (.zarr); default generated/place_bottle_seedS.zarr for the
    /// embedded default (replaced), generated/SOURCE_seedS.zarr for --source (refused if it exists).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Layouts N (demos = 3 × N × 3 before rejections).
    #[arg(long, default_value_t = 3)]
    pub layouts: usize,
    /// Master seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Deployment camera (rig camera name; default: the source's).
    #[arg(long)]
    pub camera: Option<String>,
    /// Switch one step off: crop, zbuffer, fill, completion, env, arm, base.
    #[arg(long)]
    pub ablate: Option<String>,
    /// State/action rotation: rotvec_home (default), rot6d, quat.
    #[arg(long, default_value = "rotvec_home")]
    pub rotation: String,
    /// Fill mode: shrink (crop every image to the profile's rectangle) or
    /// expand (whole image; pixels the source never saw are filled from the
    /// environment's planes); default: the camera profile's.
    #[arg(long)]
    pub fill: Option<String>,
    /// Replace an existing output.
    #[arg(long)]
    pub force: bool,
    /// Print the whole report (report.json) as JSON on stdout even on a
    /// terminal, where a short summary is printed otherwise (a pipe or a
    /// file always gets the JSON).
    #[arg(long)]
    pub json: bool,
    /// Also write every written demo as DIR/demo_NNNN.mcap (Foxglove: /points PointCloud, /tf FrameTransforms, /row state+action).
    #[arg(long, value_name = "DIR")]
    pub mcap: Option<PathBuf>,
    /// Blosc codec of the dataset's arrays, NAME:LEVEL (zstd, lz4, lz4hc, zlib, blosclz; level 1-9).
    #[arg(long, default_value_t = r2rgen::dataset::zarr::DEFAULT_CODEC.to_string())]
    pub codec: String,
    /// Write only part K (0-based) of N disjoint parts of the sample set
    /// (a Slurm array task id or a Kubernetes completion index); join the
    /// parts with `r2rgen dataset merge`. Default output: ..._shardKofN.zarr.
    #[arg(long, value_name = "K/N")]
    pub shard: Option<String>,
    /// Cloud sources only: DemoGen's grid, N demos per source episode
    /// spanning each moved group's x/y range end to end (N = s^(2G) for G
    /// independently moved groups: 9, 16, 100 for one; 16, 81 for two).
    /// Without it, --layouts random draws per source episode.
    #[arg(long, value_name = "N")]
    pub grid: Option<usize>,
}

/// `r2rgen dataset merge` arguments.
#[derive(Args)]
pub struct MergeArgs {
    /// Output dataset directory (.zarr); refused if it exists, unless --force
    /// and it is a dataset r2rgen wrote.
    pub out: PathBuf,
    /// The parts (`generate --shard K/N` outputs), in any order: every K of 0..N once.
    #[arg(required = true)]
    pub parts: Vec<PathBuf>,
    /// Replace an existing output.
    #[arg(long)]
    pub force: bool,
}

/// `r2rgen dataset merge`: joins the parts of a sharded run.
pub fn merge(args: &MergeArgs) -> anyhow::Result<()> {
    use r2rgen::dataset::merge::MergeError;
    let t0 = std::time::Instant::now();
    let claim = OutputClaim::new(&args.out, args.force)
        .map_err(|e| if e.is_user_error() { user(e) } else { e.into() })?;
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("merging [{bar:30}] {pos}/{len} demos ({eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_tenth = 0;
    let report = r2rgen::dataset::merge::merge(&args.parts, claim, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
        if !terminal && (done * 10 / total.max(1) > last_tenth || done == total) {
            last_tenth = done * 10 / total.max(1);
            eprintln!("merging: {done}/{total} demos");
        }
    })
    .map_err(|e| match e {
        MergeError::Interrupted => super::interrupted(),
        e if e.is_user_error() => user(e),
        e => e.into(),
    })?;
    bar.finish_and_clear();
    eprintln!(
        "merged {} parts: {} demos ({} frames) of {} candidates into {} in {:.1} s",
        args.parts.len(),
        report.written,
        report.frames,
        report.candidates,
        args.out.display(),
        t0.elapsed().as_secs_f64()
    );
    print_json(&report)
}

/// `r2rgen dataset from-bundles` arguments.
#[derive(Args)]
pub struct FromBundlesArgs {
    /// Output dataset directory (.zarr); refused if it exists, unless --force
    /// and it is a dataset r2rgen wrote.
    pub out: PathBuf,
    /// Source bundles (`sim record`, `record`, `import rosbag`): every
    /// recording of each is one episode, in the order given.
    #[arg(required = true)]
    pub bundles: Vec<PathBuf>,
    /// State/action rotation: rotvec_home (default), rot6d, quat.
    #[arg(long, default_value = "rotvec_home")]
    pub rotation: String,
    /// Seed of the per-frame point sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Blosc codec of the dataset's arrays, NAME:LEVEL.
    #[arg(long, default_value_t = r2rgen::dataset::zarr::DEFAULT_CODEC.to_string())]
    pub codec: String,
    /// Replace an existing output.
    #[arg(long)]
    pub force: bool,
}

/// `r2rgen dataset from-bundles`: recordings through the live path into a dataset.
pub fn from_bundles(args: &FromBundlesArgs) -> anyhow::Result<()> {
    use r2rgen::dataset::from_bundles::{FromBundlesError, FromBundlesOptions, write_from_bundles};
    let t0 = std::time::Instant::now();
    let rotation = Rotation::parse(&args.rotation).ok_or_else(|| {
        user(anyhow!(
            "--rotation {}: expected rotvec_home, rot6d or quat",
            args.rotation
        ))
    })?;
    let opts = FromBundlesOptions {
        rotation,
        seed: args.seed,
        codec: parse_codec(&args.codec)?,
        replace: args.force,
    };
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("recordings [{bar:30}] {pos}/{len} ({eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last = usize::MAX;
    let report = write_from_bundles(&args.bundles, &args.out, &opts, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
        if !terminal && done != last {
            last = done;
            eprintln!("from-bundles: {done}/{total} recordings");
        }
    })
    .map_err(|e| match e {
        FromBundlesError::Interrupted => super::interrupted(),
        e if e.is_user_error() => user(e),
        e => e.into(),
    })?;
    bar.finish_and_clear();
    eprintln!(
        "wrote {}: {} episodes ({} frames) from {} bundles in {:.1} s",
        args.out.display(),
        report.written,
        report.frames,
        args.bundles.len(),
        t0.elapsed().as_secs_f64()
    );
    print_json(&report)
}

/// Loads a task by built-in name or TOML path.
pub fn load_task(name: &str) -> anyhow::Result<TaskSpec> {
    let p = PathBuf::from(name);
    // a directory of that name (a bundle called after its task) is not a task file
    if p.extension().is_some_and(|e| e == "toml") || p.is_file() {
        let text = r2rgen::fsutil::read_text(&p)
            .with_context(|| format!("{}: cannot read the task file", p.display()))
            .map_err(user)?;
        TaskSpec::from_toml_str(&text, &p).map_err(user)
    } else {
        TaskSpec::builtin(name).map_err(user)
    }
}

/// Applies an ablation name; returns (parse options, generate options) changes.
pub fn apply_ablation(
    ablate: Option<&str>,
    parse: &mut ParseOptions,
    gen_opts: &mut GenerateOptions,
) -> anyhow::Result<()> {
    match ablate {
        None => {}
        Some("crop") => gen_opts.parts.steps.crop = false,
        Some("zbuffer") => gen_opts.parts.steps.zbuffer = false,
        Some("fill") => gen_opts.parts.steps.fill = false,
        Some("completion") => parse.completion = false,
        Some("env") => gen_opts.parts.env = false,
        Some("arm") => gen_opts.parts.arm = false,
        Some("base") => gen_opts.augment.move_base = false,
        Some(other) => {
            return Err(user(anyhow!(
                "--ablate {other}: expected one of crop, zbuffer, fill, completion, env, arm, base"
            )));
        }
    }
    Ok(())
}

/// `--fill`: `shrink`, `expand` or absent (the profile's).
/// Most layouts one run may ask for: 1,000 layouts are 9,000 candidates
/// with three replays, some 50 GB of point clouds before compression.
const MAX_LAYOUTS: usize = 1000;

/// Says before a run how much it will write: candidates × source frames ×
/// (points × 6 + 2 × columns) float32, uncompressed (Blosc roughly halves it).
fn print_expected_size(pipe: &Pipeline<'_>, src: &ParsedSource) {
    let frames = src
        .replays
        .first()
        .and_then(|r| r.arms.first())
        .map_or(0, |a| a.width.len());
    let candidates = pipe.specs().len();
    let row = pipe.points_per_frame() * 6 + 2 * pipe.layout().dims();
    let bytes = (candidates * frames * row * 4) as f64;
    eprintln!(
        "{candidates} candidates of about {frames} frames: at most {:.2} GB of arrays before compression",
        bytes / 1e9
    );
}

/// `--codec NAME:LEVEL`.
pub(crate) fn parse_codec(s: &str) -> anyhow::Result<r2rgen::dataset::zarr::Codec> {
    r2rgen::dataset::zarr::Codec::parse(s).map_err(|e| user(anyhow!("--codec {e}")))
}

/// Refuses `--layouts` of 0 (an empty dataset) or above [`MAX_LAYOUTS`].
fn check_layouts(n: usize) -> anyhow::Result<()> {
    if n == 0 || n > MAX_LAYOUTS {
        return Err(user(anyhow!(
            "--layouts {n}: need 1 to {MAX_LAYOUTS} (each layout is 3 perturbations x the source's replays)"
        )));
    }
    Ok(())
}

fn parse_fill(s: Option<&str>) -> anyhow::Result<Option<FillMode>> {
    s.map(|s| FillMode::parse(s).map_err(|e| user(anyhow!("--{e}"))))
        .transpose()
}

/// The output of `generate` and whether an existing dataset there may be
/// replaced: `--out` (with `--force`); without it
/// `generated/place_bottle_seedS.zarr` for the embedded default (replaced:
/// it is the default job's own), `generated/NAME_seedS.zarr` after the
/// source directory's name for `--source` (refused when it exists unless
/// `--force`, so two sources never overwrite each other).
fn output_of(args: &GenerateArgs, shard: Option<Shard>) -> anyhow::Result<(PathBuf, bool)> {
    let part = shard.map_or(String::new(), |s| format!("_shard{}of{}", s.index, s.count));
    let out = match (&args.out, &args.source) {
        (Some(o), _) => return Ok((o.clone(), args.force)),
        (None, None) => {
            return Ok((
                PathBuf::from(format!(
                    "generated/place_bottle_seed{}{part}.zarr",
                    args.seed
                )),
                true,
            ));
        }
        (None, Some(src)) => {
            let abs =
                std::fs::canonicalize(src).map_err(|e| user(anyhow!("{}: {e}", src.display())))?;
            let name: String = abs
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "source".into())
                .chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                        c
                    } else {
                        '_'
                    }
                })
                .collect();
            PathBuf::from(format!("generated/{name}_seed{}{part}.zarr", args.seed))
        }
    };
    Ok((out, args.force))
}

/// Refuses an output that is, holds or lies inside the source bundle.
pub(crate) fn check_apart(out: &std::path::Path, source: &std::path::Path) -> anyhow::Result<()> {
    let Ok(src) = std::fs::canonicalize(source) else {
        return Ok(());
    };
    // the output may not exist yet: resolve its parent
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    let Some(name) = out.file_name() else {
        return Ok(());
    };
    let Ok(dir) = std::fs::canonicalize(parent) else {
        return Ok(());
    };
    let out_abs = dir.join(name);
    if out_abs.starts_with(&src) || src.starts_with(&out_abs) {
        return Err(user(anyhow!(
            "{}: the output would replace or write into the source bundle {}; choose another --out",
            out.display(),
            source.display()
        )));
    }
    Ok(())
}

/// A generation or dataset error as the CLI reports it: the user's (exit 2)
/// when they can fix it, interruption (exit 130), or a failure (exit 1).
fn cli_error(e: r2rgen::generate::GenerateError) -> anyhow::Error {
    use r2rgen::generate::GenerateError;
    match e {
        GenerateError::Zarr(z) if z.is_user_error() => user(z),
        GenerateError::Interrupted => super::interrupted(),
        e => e.into(),
    }
}

/// The task (`--task`, else the bundle's) and the rig of a bundle, checked
/// against each other: the first half of the validation `generate` and
/// `inspect` share ([`validate_bundle`]).
fn source_task_and_rig(
    bundle: &Bundle,
    source_dir: &std::path::Path,
    task_arg: Option<&str>,
) -> anyhow::Result<(TaskSpec, r2rgen::robot::Rig)> {
    let task_name = match (task_arg, &bundle.setup.task) {
        (Some(t), _) => t.to_string(),
        (None, Some(t)) => t.clone(),
        (None, None) => {
            return Err(user(anyhow!(
                "{}: setup.toml names no task; pass --task",
                source_dir.display()
            )));
        }
    };
    let task = load_task(&task_name)?;
    // the bundle's rig is the one it was recorded with; the task must run on that robot
    let rig = super::bundle_rig(source_dir, &bundle.setup)?;
    super::check_task_rig(
        &task,
        &rig,
        &format!("{} (setup.toml robot)", source_dir.display()),
    )?;
    Ok((task, rig))
}

/// What `generate` checks of a bundle before it generates, with its default
/// options: the task and rig, the pre-processing (SP) and the pipeline's
/// set-up. `inspect` runs this, so a bundle that inspects clean generates.
/// Returns the bundle's rig.
pub fn validate_bundle(
    bundle: &Bundle,
    source_dir: &std::path::Path,
    task_arg: Option<&str>,
) -> anyhow::Result<r2rgen::robot::Rig> {
    let (task, rig) = source_task_and_rig(bundle, source_dir, task_arg)?;
    let src = ParsedSource::new(bundle, rig.clone(), &ParseOptions::default()).map_err(user)?;
    let opts = GenerateOptions::new(
        AugmentOptions::new(Workspace::of_task(&task), 1, 0),
        &bundle.setup.camera.name,
    );
    Pipeline::new(&src, opts).map_err(user)?;
    Ok(rig)
}

/// Runs `r2rgen generate`.
pub fn generate(args: &GenerateArgs) -> anyhow::Result<()> {
    if let Some(src) = &args.source
        && r2rgen::source::cloud::is_cloud_source(src)
    {
        return super::cloud::generate(args, src);
    }
    generate_with(args, &mut |_, _| {})
}

/// [`generate`], telling `on_progress(done, total)` after each batch of
/// demos (the docking service's status).
pub fn generate_with(
    args: &GenerateArgs,
    on_progress: &mut dyn FnMut(usize, usize),
) -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    if args.grid.is_some() {
        return Err(user(anyhow!(
            "--grid applies to cloud sources (import demogen); a bundle samples --layouts"
        )));
    }
    check_layouts(args.layouts)?;
    // a task file is read before any work (the default source is recorded first)
    if let Some(t) = args.task.as_deref() {
        load_task(t)?;
    }
    let shard = args
        .shard
        .as_deref()
        .map(Shard::parse)
        .transpose()
        .map_err(|e| user(anyhow!("--shard {e}")))?;
    if shard.is_some() && args.mcap.is_some() {
        return Err(user(anyhow!(
            "--mcap cannot be combined with --shard: MCAP files are numbered by the demo's place in the whole dataset, which a part does not know"
        )));
    }
    // the output is checked and locked before any work
    let (out, replace) = output_of(args, shard)?;
    if let Some(src) = &args.source {
        check_apart(&out, src)?;
    }
    let claim = OutputClaim::new(&out, replace)
        .map_err(|e| if e.is_user_error() { user(e) } else { e.into() })?;
    let tmp;
    // the recorded default source goes when generation ends (or fails), unless kept
    let mut _cleanup = RemoveOnDrop(None);
    let (bundle, source_dir) = match &args.source {
        Some(dir) => (Bundle::read(dir).map_err(user)?, dir.clone()),
        None => {
            let task = TaskSpec::builtin("place_bottle").map_err(user)?;
            eprintln!("recording the place_bottle source demonstration in the sim ...");
            let rig = builtin_rig(&task.robot).map_err(user)?;
            let b = record_source(&task, &rig, "exterior", 3, args.seed)?;
            tmp = tempdir_path("r2rgen-source")?;
            b.write(&tmp)?;
            if args.keep_source {
                eprintln!("source bundle: {} (kept)", tmp.display());
            } else {
                eprintln!(
                    "source bundle: {} (deleted at the end; --keep-source keeps it)",
                    tmp.display()
                );
                _cleanup = RemoveOnDrop(Some(tmp.clone()));
            }
            (b, tmp.clone())
        }
    };
    let (task, rig) = source_task_and_rig(&bundle, &source_dir, args.task.as_deref())?;
    let rotation = Rotation::parse(&args.rotation).ok_or_else(|| {
        user(anyhow!(
            "--rotation {}: expected rotvec_home, rot6d or quat",
            args.rotation
        ))
    })?;
    let camera = args
        .camera
        .clone()
        .unwrap_or_else(|| bundle.setup.camera.name.clone());
    let mut parse_opts = ParseOptions::default();
    let mut gen_opts = GenerateOptions::new(
        AugmentOptions::new(Workspace::of_task(&task), args.layouts, args.seed),
        &camera,
    );
    gen_opts.rotation = rotation;
    gen_opts.mcap_dir = args.mcap.clone();
    gen_opts.shard = shard;
    gen_opts.codec = parse_codec(&args.codec)?;
    gen_opts.fill = parse_fill(args.fill.as_deref())?;
    apply_ablation(args.ablate.as_deref(), &mut parse_opts, &mut gen_opts)?;
    let tp = std::time::Instant::now();
    let src = ParsedSource::new(&bundle, rig, &parse_opts).map_err(user)?;
    let parse_s = tp.elapsed().as_secs_f64();
    gen_opts.parse_s = Some(parse_s);
    let pipe = Pipeline::new(&src, gen_opts).map_err(user)?;
    print_expected_size(&pipe, &src);
    // the length arrives with the first progress call (run samples the specs)
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} demos ({eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("generating {}", task.name));
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_tenth = 0;
    let report = run_claimed(
        &pipe,
        claim,
        args.ablate.clone(),
        Some(task.name.clone()),
        |done, total| {
            on_progress(done, total);
            bar.set_length(total as u64);
            bar.set_position(done as u64);
            // the bar draws only on a terminal: a log gets a line per tenth
            if !terminal && (done * 10 / total.max(1) > last_tenth || done == total) {
                last_tenth = done * 10 / total.max(1);
                eprintln!("generating {}: {done}/{total} demos", task.name);
            }
        },
    )
    .map_err(cli_error)?;
    bar.finish_and_clear();
    if report.sparse_frames > 0 {
        eprintln!(
            "note: {} of {} frames have fewer than {} real points (the rest of each cloud is zero padding; report.json sparse_frames)",
            report.sparse_frames, report.frames, report.min_frame_points
        );
    }
    tracing::info!(written = report.written, "generated");
    eprintln!(
        "wrote {} demos ({} frames) of {} candidates to {} (report.json, preview.png inside) in {:.1} s",
        report.written,
        report.frames,
        report.candidates,
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    if args.json || !std::io::IsTerminal::is_terminal(&std::io::stdout()) {
        return print_json(&report);
    }
    // a person at a terminal: what was rejected and where the rest is
    let rejected: Vec<String> = report
        .rejected
        .iter()
        .filter(|(_, n)| **n > 0)
        .map(|(why, n)| format!("{n} {why}"))
        .collect();
    println!(
        "{}: {} of {} demos written ({} frames, {} points each, {} state columns, {:.0} frames/s){}",
        out.display(),
        report.written,
        report.candidates,
        report.frames,
        report.points_per_frame,
        report.state_dims,
        report.frames_per_s,
        if rejected.is_empty() {
            String::new()
        } else {
            format!("; rejected: {}", rejected.join(", "))
        }
    );
    println!(
        "the full report: {}/report.json (or --json); next: r2rgen inspect {}",
        out.display(),
        out.display()
    );
    Ok(())
}

/// Removes a directory when dropped (the default run's temporary source).
struct RemoveOnDrop(Option<PathBuf>);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        if let Some(p) = &self.0
            && let Err(e) = std::fs::remove_dir_all(p)
        {
            tracing::warn!("could not remove {}: {e}", p.display());
        }
    }
}

/// A fresh directory path under the system temp dir (not created).
pub fn tempdir_path(prefix: &str) -> anyhow::Result<PathBuf> {
    let base = std::env::temp_dir();
    for i in 0..10_000u32 {
        let p = base.join(format!("{prefix}-{}-{i}", std::process::id()));
        if !p.exists() {
            return Ok(p);
        }
    }
    Err(anyhow!(
        "{}: no free temporary directory name",
        base.display()
    ))
}

/// `r2rgen eval fidelity` arguments.
#[derive(Args)]
pub struct FidelityArgs {
    /// Task (built-in name or TOML; `all`: every built-in task with the source camera).
    #[arg(long, default_value = "place_bottle")]
    pub task: String,
    /// Source camera (exterior, wrist, head; default: the task's first camera).
    #[arg(long)]
    pub camera: Option<String>,
    /// Rig to record and generate with: a built-in name or a rig.toml
    /// (default: the task's); the robot the task runs on (the same rig `name`).
    #[arg(long)]
    pub robot: Option<String>,
    /// Deployment camera (default: the source camera).
    #[arg(long)]
    pub deploy_camera: Option<String>,
    /// Layouts N.
    #[arg(long, default_value_t = 2)]
    pub layouts: usize,
    /// Recordings of the source (1 to 3).
    #[arg(long, default_value_t = 1)]
    pub replays: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Ablations to compare besides the full method (comma list; `none` for only the full method).
    #[arg(long, default_value = "zbuffer,completion")]
    pub ablations: String,
    /// Compare every k-th frame.
    #[arg(long, default_value_t = 5)]
    pub stride: usize,
    /// Fill mode: shrink or expand (default: the camera profile's).
    #[arg(long)]
    pub fill: Option<String>,
    /// Output JSON (default fidelity_TASK.json).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Records a source for `task` in the sim.
pub fn record_source(
    task: &TaskSpec,
    rig: &r2rgen::robot::Rig,
    camera: &str,
    replays: usize,
    seed: u64,
) -> anyhow::Result<Bundle> {
    use r2rgen::sim::record::{RecordOptions, record};
    let opts = RecordOptions {
        camera: camera.into(),
        replays,
        seed,
        layout: Some(task.default_layout()),
        sensor: r2rgen::sim::SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    record(task, rig.clone(), &opts, |_| {}).map_err(user)
}

/// Runs `r2rgen eval fidelity`.
pub fn eval_fidelity(args: &FidelityArgs) -> anyhow::Result<()> {
    check_layouts(args.layouts)?;
    let tasks: Vec<String> = if args.task == "all" {
        r2rgen::sim::task::builtin_task_names()
            .map(String::from)
            .collect()
    } else {
        vec![args.task.clone()]
    };
    let mut rows = Vec::new();
    let mut failed = Vec::new();
    for name in &tasks {
        let task = load_task(name)?;
        if let Some(c) = &args.camera
            && args.task == "all"
            && !task.cameras.contains(c)
        {
            eprintln!("{}: no {c} camera, skipped", task.name);
            continue;
        }
        match fidelity_rows(&task, args) {
            Ok(r) => rows.extend(r),
            // with `all`, one task's failure is reported and the rest still run
            Err(e) if args.task == "all" => {
                eprintln!("{}: {e:#}", task.name);
                failed.push(task.name.clone());
            }
            Err(e) => return Err(e),
        }
    }
    print_fidelity(&rows);
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("fidelity_{}.json", args.task)));
    let json = serde_json::to_vec_pretty(&rows)?;
    r2rgen::write_atomic(&out, &json).map_err(|e| anyhow!("{}: {e}", out.display()))?;
    eprintln!("wrote {}", out.display());
    if failed.is_empty() {
        Ok(())
    } else {
        Err(anyhow!("failed: {}", failed.join(", ")))
    }
}

/// The fidelity rows (full method and each ablation) of one task.
fn fidelity_rows(
    task: &TaskSpec,
    args: &FidelityArgs,
) -> anyhow::Result<Vec<r2rgen::eval::FidelityRow>> {
    use r2rgen::eval::{DemoFidelity, FidelityRow, FidelityStats, demo_fidelity};
    let camera = match &args.camera {
        Some(c) => c.clone(),
        None => task
            .cameras
            .first()
            .cloned()
            .ok_or_else(|| user(anyhow!("task {} lists no camera", task.name)))?,
    };
    if !task.cameras.contains(&camera) {
        return Err(user(anyhow!(
            "task {} supports cameras {:?}, not '{}'",
            task.name,
            task.cameras,
            camera
        )));
    }
    eprintln!("recording the {} source ({} camera) ...", task.name, camera);
    let rig = match &args.robot {
        Some(r) => {
            let rig = super::load_rig(r, "--robot")?;
            super::check_task_rig(task, &rig, "--robot")?;
            rig
        }
        None => super::load_rig(&task.robot, &format!("task {} robot", task.name))?,
    };
    let bundle = record_source(task, &rig, &camera, args.replays, args.seed)?;
    let deploy = args.deploy_camera.clone().unwrap_or_else(|| camera.clone());
    let mut ablations: Vec<Option<String>> = vec![None];
    for a in args
        .ablations
        .split(',')
        .map(str::trim)
        .filter(|a| !a.is_empty() && *a != "none")
    {
        ablations.push(Some(a.to_string()));
    }
    let mut rows = Vec::new();
    let started = std::time::Instant::now();
    for (k, ablation) in ablations.iter().enumerate() {
        // after the first variant, the rest's time is known to about its own
        if k > 0 {
            let per = started.elapsed().as_secs_f64() / k as f64;
            eprintln!(
                "eval fidelity {}: variant {}/{} ({}); about {:.0} s left at {:.0} s a variant",
                task.name,
                k + 1,
                ablations.len(),
                ablation.as_deref().unwrap_or("full"),
                per * (ablations.len() - k) as f64,
                per
            );
        }
        let mut parse_opts = ParseOptions::default();
        let mut gen_opts = GenerateOptions::new(
            AugmentOptions::new(Workspace::of_task(task), args.layouts, args.seed),
            &deploy,
        );
        gen_opts.fill = parse_fill(args.fill.as_deref())?;
        apply_ablation(ablation.as_deref(), &mut parse_opts, &mut gen_opts)?;
        let src = ParsedSource::new(&bundle, rig.clone(), &parse_opts).map_err(user)?;
        let pipe = Pipeline::new(&src, gen_opts).map_err(user)?;
        let specs = pipe.specs();
        let sensor = r2rgen::sim::SensorModel {
            range: pipe_range(&pipe),
            ..r2rgen::sim::SensorModel::default()
        };
        let bar = indicatif::ProgressBar::new(specs.len() as u64);
        bar.set_message(format!(
            "{} {}",
            task.name,
            ablation.as_deref().unwrap_or("full")
        ));
        let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
        let finished = std::sync::atomic::AtomicUsize::new(0);
        let total = specs.len().max(1);
        let label = format!("{} {}", task.name, ablation.as_deref().unwrap_or("full"));
        // demos are independent: one observer per worker thread, results
        // in spec order
        use rayon::prelude::*;
        let outcomes: Vec<anyhow::Result<Result<DemoFidelity, &'static str>>> = specs
            .par_iter()
            .map_init(
                || pipe.observer(),
                |obs, spec| {
                    let obs = obs.as_mut().map_err(|e| anyhow!("{e}"))?;
                    let r = match pipe.synthesize(spec, obs)? {
                        Ok(g) => Ok(demo_fidelity(task, &src, &pipe, &g, &sensor, args.stride)?),
                        Err(r) => Err(r.name()),
                    };
                    bar.inc(1);
                    // the bar draws only on a terminal: a log gets a line per tenth
                    let done = finished.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                    if !terminal && (done * 10 / total) > ((done - 1) * 10 / total) {
                        eprintln!("{label}: {done}/{total} demos");
                    }
                    Ok(r)
                },
            )
            .collect();
        bar.finish_and_clear();
        let mut results = Vec::new();
        let mut rejected: BTreeMap<String, usize> = BTreeMap::new();
        for o in outcomes {
            match o? {
                Ok(f) => results.push(f),
                Err(reason) => *rejected.entry(reason.to_string()).or_default() += 1,
            }
        }
        let n = results.len().max(1) as f64;
        rows.push(FidelityRow {
            task: task.name.clone(),
            setup: format!("{camera} -> {deploy}"),
            fill: pipe.processing.fill.name().into(),
            ablation: ablation.clone().unwrap_or_else(|| "none".into()),
            candidates: specs.len(),
            demos: results.len(),
            success_rate: results.iter().filter(|r| r.success).count() as f64 / n,
            sensor: FidelityStats::mean(results.iter().map(|r| &r.sensor)),
            exact: FidelityStats::mean(results.iter().map(|r| &r.exact)),
            rejected,
        });
    }
    Ok(rows)
}

/// Prints the fidelity table (an empty row's figures print as `-`).
fn print_fidelity(rows: &[r2rgen::eval::FidelityRow]) {
    let fig = |demos: usize, v: f64, pct: bool| {
        if demos == 0 {
            "-".to_string()
        } else if pct {
            format!("{:.1}%", 100.0 * v)
        } else {
            format!("{v:.2}")
        }
    };
    eprintln!(
        "{:<14} {:<22} {:<11} {:>6} {:>8} {:>10} {:>10} {:>8} {:>10} {:>8} {:>10} {:>10}  rejected",
        "task",
        "setup",
        "ablation",
        "demos",
        "success",
        "mean mm",
        "median mm",
        "<5 mm",
        "obj mm",
        "obj<5mm",
        "exact mm",
        "exact obj"
    );
    for r in rows {
        let d = r.demos;
        let rejected: Vec<String> = r
            .rejected
            .iter()
            .filter(|(_, n)| **n > 0)
            .map(|(k, n)| format!("{k} {n}"))
            .collect();
        eprintln!(
            "{:<14} {:<22} {:<11} {:>6} {:>8} {:>10} {:>10} {:>8} {:>10} {:>8} {:>10} {:>10}  {}",
            r.task,
            r.setup,
            r.ablation,
            format!("{}/{}", r.demos, r.candidates),
            fig(d, r.success_rate, true),
            fig(d, r.sensor.chamfer_mean_mm, false),
            fig(d, r.sensor.chamfer_median_mm, false),
            fig(d, r.sensor.within_5mm, true),
            fig(d, r.sensor.object_chamfer_mean_mm, false),
            fig(d, r.sensor.object_within_5mm, true),
            fig(d, r.exact.chamfer_mean_mm, false),
            fig(d, r.exact.object_chamfer_mean_mm, false),
            rejected.join(", ")
        );
    }
}

fn pipe_range(pipe: &Pipeline<'_>) -> r2rgen::camera::DepthRange {
    // the deployment camera's sensor sees the truth (exterior -> wrist:
    // the wrist camera returns depth from 0.25 m, the exterior from 0.5 m)
    pipe.depth_range
}

/// `r2rgen bench generate` arguments.
#[derive(Args)]
pub struct BenchGenerateArgs {
    /// Layouts N (demos = 3 × N × replays before rejections).
    #[arg(long, default_value_t = 3)]
    pub layouts: usize,
    /// Recordings of the source (1 to 3).
    #[arg(long, default_value_t = 3)]
    pub replays: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Blosc codec of the dataset, NAME:LEVEL (as generate's).
    #[arg(long, default_value_t = r2rgen::dataset::zarr::DEFAULT_CODEC.to_string())]
    pub codec: String,
}

/// Peak resident memory of this process (bytes), from /proc (Linux).
fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Runs `r2rgen bench generate`.
pub fn bench_generate(args: &BenchGenerateArgs) -> anyhow::Result<()> {
    check_layouts(args.layouts)?;
    let codec = parse_codec(&args.codec)?;
    use r2rgen::dataset::blosc_reference;
    let task = load_task("place_bottle")?;
    eprintln!(
        "recording place_bottle (exterior, {} replays) in the sim ...",
        args.replays
    );
    let rig = builtin_rig(&task.robot).map_err(user)?;
    let bundle = record_source(&task, &rig, "exterior", args.replays, args.seed)?;
    let t0 = std::time::Instant::now();
    let src = ParsedSource::new(&bundle, rig, &ParseOptions::default()).map_err(user)?;
    let parse_s = t0.elapsed().as_secs_f64();
    let t1 = std::time::Instant::now();
    let mut opts = GenerateOptions::new(
        AugmentOptions::new(Workspace::of_task(&task), args.layouts, args.seed),
        "exterior",
    );
    opts.codec = codec;
    let pipe = Pipeline::new(&src, opts).map_err(user)?;
    let setup_s = t1.elapsed().as_secs_f64();
    let dir = tempdir_path("r2rgen-bench")?;
    let out = dir.join("bench.zarr");
    std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
    let result = (|| -> anyhow::Result<()> {
        let report = run(&pipe, &out, true, None, Some(task.name.clone()), |_, _| {})?;
        let blosc = blosc_reference(&out)?;
        let t = |k: &str| report.timings.get(k).copied().unwrap_or(0.0);
        let wall = t("wall_total_s");
        let k = pipe.intrinsics;
        println!(
            "generate place_bottle exterior -> exterior, {}x{} depth, {} points/frame, {} threads",
            k.width,
            k.height,
            pipe.processing.points,
            t("threads")
        );
        println!(
            "  demos {} of {} candidates, {} frames",
            report.written, report.candidates, report.frames
        );
        println!("  parse (SP)            {parse_s:>8.3} s wall");
        println!("  planner setup         {setup_s:>8.3} s wall");
        println!(
            "  augmentation          {:>8.3} s summed over threads",
            t("thread_sum_augment_s")
        );
        println!(
            "  observation           {:>8.3} s summed over threads",
            t("thread_sum_observe_s")
        );
        println!(
            "    scene assembly      {:>8.3} s summed over threads (environment, objects, URDF arm cloud)",
            t("thread_sum_observe_scene_s")
        );
        println!(
            "    CAP                 {:>8.3} s summed over threads (project, crop, z-buffer, fill)",
            t("thread_sum_observe_cap_s")
        );
        println!(
            "    downsampling        {:>8.3} s summed over threads (near/far, voxel, N points)",
            t("thread_sum_observe_downsample_s")
        );
        println!("  zarr writing          {:>8.3} s wall", t("write_s"));
        println!(
            "  end to end            {wall:>8.3} s wall = {:.1} frames/s (generation + writing)",
            report.frames as f64 / wall.max(1e-9)
        );
        println!(
            "  Blosc {codec:<8} alone {:>8.3} s wall on the same {:.1} MB ({:.1} MB compressed) = {:.1} frames/s",
            blosc.seconds,
            blosc.bytes as f64 / 1e6,
            blosc.compressed_bytes as f64 / 1e6,
            report.frames as f64 / blosc.seconds.max(1e-9)
        );
        println!(
            "  total / Blosc alone   {:>8.1}x",
            wall / blosc.seconds.max(1e-9)
        );
        if let Some(b) = peak_rss_bytes() {
            println!("  peak memory (RSS)     {:>8.1} MB", b as f64 / 1e6);
        }
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result
}
