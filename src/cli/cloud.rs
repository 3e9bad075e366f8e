//! Cloud sources on the command line: `import demogen`, `generate --source`
//! on a cloud source, `eval clouds`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::anyhow;
use clap::Args;
use r2rgen::augment::cloud::{CloudGenerator, CloudOptions, CloudVisibility, measure_visibility};
use r2rgen::dataset::zarr::{DatasetReader, OutputClaim, ZarrWriter};
use r2rgen::source::cloud::{CLOUD_STATE_DIMS, CloudSource, CloudTask, import_demogen};
use serde::Serialize;

use super::generate::GenerateArgs;
use super::{print_json, user};

/// `r2rgen import demogen` arguments.
#[derive(Args)]
pub struct DemogenArgs {
    /// The DP3/DemoGen zarr (data/point_cloud (T, N, 6) in the base frame,
    /// data/state and data/action (T, 7), meta/episode_ends).
    zarr: PathBuf,
    /// The task file: objects with one first-frame box per episode, the
    /// segments' first frames, the camera (see docs/formats.md), or a
    /// built-in DemoGen task: egg, sauce, flower, mug.
    #[arg(long, value_name = "FILE|NAME")]
    task_boxes: String,
    /// Output cloud source directory.
    #[arg(long)]
    out: PathBuf,
    /// Replace an existing cloud source.
    #[arg(long)]
    force: bool,
}

/// `r2rgen import demogen`.
pub fn import(a: &DemogenArgs) -> anyhow::Result<()> {
    let task = CloudTask::load(&a.task_boxes).map_err(user)?;
    let stem = a
        .zarr
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    if !stem.contains(&task.task) {
        eprintln!(
            "warning: the task file is for {:?}, the zarr is named {stem:?}: check that the boxes are this dataset's",
            task.task
        );
    }
    let t = import_demogen(&a.zarr, &task, &a.out, a.force).map_err(user)?;
    let o = t.imported.as_ref();
    eprintln!(
        "imported {} episodes ({} frames) of {} into the cloud source {} (largest |state[t]-state[t-1]-action[t]| {:.1e})",
        o.map_or(0, |o| o.episodes),
        o.map_or(0, |o| o.frames),
        t.task,
        a.out.display(),
        o.map_or(0.0, |o| o.action_residual)
    );
    if !a
        .zarr
        .join(r2rgen::dataset::digests::DIGESTS_FILE)
        .is_file()
    {
        eprintln!(
            "note: {} has no digests.json (not written by r2rgen), so its chunks carry no checksum: values were checked finite, positions within 10 m, colours within 0-255 (whole where the first frame's are), but a corrupted value that stays plausible cannot be detected",
            a.zarr.display()
        );
    }
    eprintln!(
        "next: r2rgen generate --source {} --out {}.zarr",
        a.out.display(),
        t.task
    );
    print_json(&t)
}

/// The report of a cloud generation (JSON on stdout, report.json in the dataset).
#[derive(Debug, Serialize)]
struct CloudReport {
    /// Marks a dataset r2rgen wrote (what `--force` may replace).
    format: &'static str,
    task: String,
    source: String,
    mode: String,
    cap: bool,
    retime: bool,
    seed: u64,
    codec: String,
    candidates: usize,
    written: usize,
    frames: usize,
    source_frames: usize,
    rejections: BTreeMap<String, usize>,
    point_spacing_m: Vec<f32>,
    visible_points_per_frame: [usize; 3],
    generate_s: f64,
    write_s: f64,
    total_s: f64,
    frames_per_s: f64,
}

/// `r2rgen generate --source CLOUD_SOURCE`.
pub fn generate(args: &GenerateArgs, source: &std::path::Path) -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    for (set, name) in [
        (args.camera.is_some(), "--camera"),
        (args.fill.is_some(), "--fill"),
        (args.mcap.is_some(), "--mcap"),
        (args.shard.is_some(), "--shard"),
        (args.task.is_some(), "--task"),
        (args.rotation != "rotvec_home", "--rotation"),
    ] {
        if set {
            return Err(user(anyhow!(
                "{name} does not apply to a cloud source ({}): its camera, task and state columns come from the source",
                source.display()
            )));
        }
    }
    let mut opts = CloudOptions {
        seed: args.seed,
        per_source: args.layouts,
        grid: args.grid,
        ..CloudOptions::default()
    };
    match args.ablate.as_deref() {
        None => {}
        Some("cap") => opts.cap = false,
        Some("retime") => opts.retime = false,
        Some("demogen") => {
            opts.cap = false;
            opts.retime = false;
        }
        Some(o) => {
            return Err(user(anyhow!(
                "--ablate {o}: a cloud source switches off cap (camera-aware processing), retime (motion re-timing) or demogen (both)"
            )));
        }
    }
    let codec = super::generate::parse_codec(&args.codec)?;
    let out = args.out.clone().unwrap_or_else(|| {
        let name = source
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "cloud".into());
        PathBuf::from(format!("generated/{name}_seed{}.zarr", args.seed))
    });
    super::generate::check_apart(&out, source)?;
    let claim = OutputClaim::new(&out, args.force)
        .map_err(|e| if e.is_user_error() { user(e) } else { e.into() })?;
    let src = CloudSource::read(source).map_err(user)?;
    let mut cg = CloudGenerator::new(&src, opts.clone()).map_err(user)?;
    let specs = cg.specs();
    let n = src.points_per_frame;
    let mut w = ZarrWriter::create_claimed(claim, n, CLOUD_STATE_DIMS, codec)?;
    // DemoGen's own training code reads the state as agent_pos
    w.alias_state("agent_pos");
    let bar = indicatif::ProgressBar::new(specs.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} demos ({eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(format!("generating {}", src.task.task));
    let mut rejections: BTreeMap<String, usize> = BTreeMap::new();
    let (mut gen_s, mut write_s, mut frames) = (0.0, 0.0, 0usize);
    let mut visible: Vec<usize> = Vec::new();
    for spec in &specs {
        if r2rgen::interrupt::requested() {
            bar.abandon();
            return Err(super::interrupted());
        }
        let tg = std::time::Instant::now();
        let r = cg.generate(spec);
        gen_s += tg.elapsed().as_secs_f64();
        match r {
            Ok(ep) => {
                let tw = std::time::Instant::now();
                w.push_episode(ep.frames, &ep.points, &ep.state, &ep.action)?;
                write_s += tw.elapsed().as_secs_f64();
                frames += ep.frames;
                visible.extend(&ep.visible);
            }
            Err(why) => {
                tracing::debug!(demo = spec.index, %why, "rejected");
                *rejections.entry(why.name().into()).or_default() += 1;
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if w.episodes() == 0 {
        return Err(user(anyhow!(
            "every one of the {} candidates was rejected ({rejections:?}); nothing written",
            specs.len()
        )));
    }
    visible.sort_unstable();
    let pct = |q: usize| {
        visible
            .get((visible.len() - 1) * q / 100)
            .copied()
            .unwrap_or(0)
    };
    let mut report = CloudReport {
        format: r2rgen::dataset::zarr::DATASET_FORMAT,
        task: src.task.task.clone(),
        source: source.display().to_string(),
        mode: args
            .grid
            .map_or(format!("random {} per source", args.layouts), |g| {
                format!("grid {g}")
            }),
        cap: opts.cap,
        retime: opts.retime,
        seed: args.seed,
        codec: codec.to_string(),
        candidates: specs.len(),
        written: w.episodes(),
        frames,
        source_frames: src.episodes.iter().map(|e| e.frames).sum(),
        rejections,
        point_spacing_m: cg.spacing_m.clone(),
        visible_points_per_frame: [pct(0), pct(50), pct(100)],
        generate_s: gen_s,
        write_s: 0.0,
        total_s: 0.0,
        frames_per_s: 0.0,
    };
    let tw = std::time::Instant::now();
    let json = serde_json::to_vec_pretty(&report)?;
    let path = w.finish(&[("report.json", json)])?;
    report.write_s = write_s + tw.elapsed().as_secs_f64();
    report.total_s = t0.elapsed().as_secs_f64();
    report.frames_per_s = frames as f64 / report.total_s;
    eprintln!(
        "wrote {} demos ({} frames) of {} candidates to {} in {:.2} s ({:.0} frames/s end to end; visible points per frame min/median/max {}/{}/{} of {n})",
        report.written,
        frames,
        report.candidates,
        path.display(),
        report.total_s,
        report.frames_per_s,
        report.visible_points_per_frame[0],
        report.visible_points_per_frame[1],
        report.visible_points_per_frame[2],
    );
    print_json(&report)
}

/// `r2rgen eval clouds` arguments.
#[derive(Args)]
pub struct EvalCloudsArgs {
    /// A dataset of clouds in the source's base frame: r2rgen's output for
    /// a cloud source, DemoGen's output, or the source zarr itself.
    dataset: PathBuf,
    /// The cloud source (its camera and its clouds: what was seen).
    #[arg(long)]
    source: PathBuf,
}

#[derive(Serialize)]
struct EvalCloudsReport {
    dataset: String,
    episodes: usize,
    #[serde(flatten)]
    visibility: CloudVisibility,
}

/// `r2rgen eval clouds`: how a dataset's clouds look from the source camera.
pub fn eval(a: &EvalCloudsArgs) -> anyhow::Result<()> {
    let src = CloudSource::read(&a.source).map_err(user)?;
    let rd = DatasetReader::open(&a.dataset).map_err(user)?;
    let n = rd.points_per_frame as usize;
    let mut all = Vec::new();
    for e in 0..rd.episode_ends.len() {
        all.extend(rd.episode(e)?.points);
    }
    let v = measure_visibility(&src, &all, n).map_err(user)?;
    eprintln!(
        "{}: {} frames, {:.1} distinct points per frame; outside the source's box {:.1} %, out of view {:.1} %, hidden from the camera {:.1} %",
        a.dataset.display(),
        v.frames,
        v.distinct_per_frame,
        100.0 * v.outside_source_box,
        100.0 * v.out_of_view,
        100.0 * v.hidden
    );
    print_json(&EvalCloudsReport {
        dataset: a.dataset.display().to_string(),
        episodes: rd.episode_ends.len(),
        visibility: v,
    })
}

/// `r2rgen inspect CLOUD_SRC`: the source read as generate reads it, each
/// episode's object point counts, and how its own clouds fit its camera.
pub fn inspect(dir: &std::path::Path) -> anyhow::Result<()> {
    let src = CloudSource::read(dir).map_err(user)?;
    let cg = CloudGenerator::new(&src, CloudOptions::default()).map_err(user)?;
    let n = src.points_per_frame;
    let mut episodes = Vec::new();
    for (e, ep) in src.episodes.iter().enumerate() {
        let objects: Vec<serde_json::Value> = src
            .task
            .objects
            .iter()
            .map(|o| {
                let [lo, hi] = o.boxes[e];
                let inside = ep.points[..n * 6]
                    .chunks_exact(6)
                    .filter(|p| (0..3).all(|a| (lo[a]..=hi[a]).contains(&f64::from(p[a]))))
                    .count();
                serde_json::json!({"id": o.id, "name": o.name, "points_in_box_frame0": inside})
            })
            .collect();
        for o in &objects {
            if o["points_in_box_frame0"] == 0 {
                eprintln!(
                    "warning: episode {e}: no point of frame 0 lies in object {}'s box",
                    o["name"]
                );
            }
        }
        episodes.push(serde_json::json!({
            "episode": e,
            "frames": ep.frames,
            "point_spacing_m": cg.spacing_m[e],
            "objects": objects,
            "segments": src.task.annotation(ep.frames).ranges(),
        }));
    }
    let all: Vec<f32> = src
        .episodes
        .iter()
        .flat_map(|e| e.points.iter().copied())
        .collect();
    let own = measure_visibility(&src, &all, n).map_err(user)?;
    eprintln!(
        "{}: cloud source {}, {} episodes, {} points per frame; its own clouds from its camera: {:.1} % out of view, {:.1} % hidden",
        dir.display(),
        src.task.task,
        src.episodes.len(),
        n,
        100.0 * own.out_of_view,
        100.0 * own.hidden
    );
    if own.out_of_view > 0.01 {
        eprintln!(
            "warning: {:.1} % of the source's points project off the camera's image: its [camera] may not be the one the clouds were taken with (generation crops them)",
            100.0 * own.out_of_view
        );
    }
    print_json(&serde_json::json!({
        "source": dir,
        "task": src.task.task,
        "imported": src.task.imported,
        "episodes": episodes,
        "own_visibility": own,
    }))
}
