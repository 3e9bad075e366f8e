//! Joins the parts of a sharded generation run (`generate --shard K/N`)
//! into the dataset the unsharded run writes: the same arrays byte for
//! byte (the episodes are streamed through the same [`ZarrWriter`], so
//! the chunks are cut and compressed as in one run), the same preview and
//! the same report but for its timings (summed over the parts) and its
//! path.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::dataset::report::Report;
use crate::dataset::zarr::{Codec, DATASET_FORMAT, DatasetReader, OutputClaim};
use crate::dataset::{ZarrError, ZarrWriter};

/// Errors of a merge; each names the part (or output) and the field.
#[derive(Debug, thiserror::Error)]
pub enum MergeError {
    /// A part cannot be merged (unreadable, not a part, or not of the same
    /// run as the others): the user's to fix.
    #[error("{path}: {why}")]
    Part {
        /// The part (or its file).
        path: PathBuf,
        /// Why.
        why: String,
    },
    /// The set of parts is not one whole run (a part missing or given twice).
    #[error("{0}")]
    Set(String),
    /// Reading a part's arrays or writing the output.
    #[error(transparent)]
    Zarr(#[from] ZarrError),
    /// No part holds a demo: nothing is written.
    #[error("no demo in any of the {parts} parts: all {candidates} candidates were rejected")]
    NoDemo {
        /// Parts.
        parts: usize,
        /// Candidates over all parts.
        candidates: usize,
    },
    /// Writing the preview.
    #[error("{path}: {what}")]
    Output {
        /// The file.
        path: PathBuf,
        /// What failed.
        what: String,
    },
    /// Stopped by [`crate::interrupt::request`]; the partial output was removed.
    #[error("interrupted: nothing was written")]
    Interrupted,
}

impl MergeError {
    /// True for errors of the user's input (exit code 2).
    pub fn is_user_error(&self) -> bool {
        match self {
            Self::Part { .. } | Self::Set(_) => true,
            Self::Zarr(e) => e.is_user_error() || matches!(e, ZarrError::Zarr { .. }),
            _ => false,
        }
    }
}

/// A part's report.json, at most this large.
const MAX_REPORT_BYTES: u64 = 256 << 20;

fn part_err(path: &Path, why: impl Into<String>) -> MergeError {
    MergeError::Part {
        path: path.to_path_buf(),
        why: why.into(),
    }
}

/// Reads and checks one part's report.
fn read_part(dir: &Path) -> Result<Report, MergeError> {
    let file = dir.join("report.json");
    let text = crate::fsutil::read_regular_to_string(&file, MAX_REPORT_BYTES)
        .map_err(|e| part_err(&file, format!("{e} (is {} a dataset part?)", dir.display())))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| part_err(&file, e.to_string()))?;
    if value.get("format").and_then(|f| f.as_str()) != Some(DATASET_FORMAT) {
        return Err(part_err(
            &file,
            format!("field format: not {DATASET_FORMAT:?}; not a dataset r2rgen wrote"),
        ));
    }
    let report: Report = serde_json::from_value(value).map_err(|e| {
        part_err(
            &file,
            format!("{e} (written by another version of r2rgen? merge parts of one version)"),
        )
    })?;
    if report.shard.is_none() {
        return Err(part_err(
            &file,
            "field shard: null; this dataset was generated whole (without --shard), it is not a part",
        ));
    }
    let n = report.written;
    if report.demos.len() != n || report.demo_transforms.len() != n {
        return Err(part_err(
            &file,
            format!(
                "fields demos ({}) and demo_transforms ({}) do not list the {n} written demos",
                report.demos.len(),
                report.demo_transforms.len()
            ),
        ));
    }
    Ok(report)
}

/// The report fields every part of one run shares, as (field, JSON value).
fn shared_fields(r: &Report) -> Vec<(&'static str, serde_json::Value)> {
    use serde_json::json;
    vec![
        ("sample_digest", json!(r.sample_digest)),
        ("shard.count", json!(r.shard.map(|s| s.count))),
        ("task", json!(r.task)),
        ("camera", json!(r.camera)),
        ("seed", json!(r.seed)),
        ("layouts", json!(r.layouts)),
        ("perturbations", json!(r.perturbations)),
        ("replays", json!(r.replays)),
        ("points_per_frame", json!(r.points_per_frame)),
        ("state_dims", json!(r.state_dims)),
        ("rotation", json!(r.rotation)),
        ("ablation", json!(r.ablation)),
        ("fill", json!(r.fill)),
        ("codec", json!(r.codec)),
        ("min_frame_points", json!(r.min_frame_points)),
        ("intrinsics", json!(r.intrinsics)),
    ]
}

/// Merges `parts` (the directories `generate --shard K/N` wrote, in any
/// order; every K of `0..N` exactly once) into the claimed output.
/// `progress(done, total)` counts episodes. On any error or interruption
/// the partial output is removed.
pub fn merge(
    parts: &[PathBuf],
    claim: OutputClaim,
    mut progress: impl FnMut(usize, usize),
) -> Result<Report, MergeError> {
    let t0 = Instant::now();
    if parts.is_empty() {
        return Err(MergeError::Set("no part given".into()));
    }
    let out_abs = std::fs::canonicalize(claim.path().parent().unwrap_or(Path::new(".")))
        .ok()
        .and_then(|p| claim.path().file_name().map(|n| p.join(n)));
    let mut loaded: Vec<(PathBuf, Report)> = Vec::with_capacity(parts.len());
    for dir in parts {
        if let (Ok(abs), Some(out)) = (std::fs::canonicalize(dir), &out_abs)
            && (abs == *out || out.starts_with(&abs) || abs.starts_with(out))
        {
            return Err(part_err(dir, "is (or holds, or lies inside) the output"));
        }
        loaded.push((dir.clone(), read_part(dir)?));
    }
    loaded.sort_by_key(|(_, r)| r.shard.map_or(0, |s| s.index));
    let (first_path, first) = (&loaded[0].0, &loaded[0].1);
    let want = shared_fields(first);
    for (path, r) in &loaded[1..] {
        for ((field, a), (_, b)) in want.iter().zip(shared_fields(r)) {
            if *a != b {
                return Err(part_err(
                    &path.join("report.json"),
                    format!(
                        "field {field} is {b}, but {} in {}: not a part of the same run",
                        a,
                        first_path.join("report.json").display()
                    ),
                ));
            }
        }
    }
    let count = first.shard.map_or(1, |s| s.count);
    let mut seen: BTreeMap<usize, &PathBuf> = BTreeMap::new();
    for (path, r) in &loaded {
        let k = r.shard.map_or(0, |s| s.index);
        if let Some(other) = seen.insert(k, path) {
            return Err(MergeError::Set(format!(
                "part {k}/{count} is given twice: {} and {}",
                other.display(),
                path.display()
            )));
        }
    }
    let missing: Vec<String> = (0..count)
        .filter(|k| !seen.contains_key(k))
        .map(|k| k.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(MergeError::Set(format!(
            "{} of the {count} parts missing: K = {} (generate them with --shard K/{count})",
            missing.len(),
            missing.join(", ")
        )));
    }
    // every part's arrays agree with its report
    let mut readers = Vec::with_capacity(loaded.len());
    for (path, r) in &loaded {
        let rd = DatasetReader::open(path)?;
        let checks = [
            ("written", r.written as u64, rd.episode_ends.len() as u64),
            ("frames", r.frames, rd.frames),
            (
                "points_per_frame",
                r.points_per_frame as u64,
                rd.points_per_frame,
            ),
            ("state_dims", r.state_dims as u64, rd.dims),
        ];
        for (field, said, has) in checks {
            // an empty part's arrays carry no frame to measure
            if rd.frames == 0 && field != "written" && field != "frames" {
                continue;
            }
            if said != has {
                return Err(part_err(
                    &path.join("report.json"),
                    format!("field {field} is {said}, the arrays hold {has}"),
                ));
            }
        }
        readers.push(rd);
    }
    let candidates: usize = loaded.iter().map(|(_, r)| r.candidates).sum();
    let total_episodes: usize = loaded.iter().map(|(_, r)| r.written).sum();
    if total_episodes == 0 {
        return Err(MergeError::NoDemo {
            parts: loaded.len(),
            candidates,
        });
    }
    let (n, dims) = (first.points_per_frame, first.state_dims);
    let out = claim.path().to_path_buf();
    let codec = Codec::parse(&first.codec)
        .map_err(|e| part_err(&first_path.join("report.json"), format!("field codec: {e}")))?;
    let mut writer = ZarrWriter::create_claimed(claim, n, dims, codec)?;
    let mut previews: Vec<Vec<f32>> = Vec::new();
    let mut preview_layouts: Vec<usize> = Vec::new();
    let mut done = 0;
    for ((_, r), rd) in loaded.iter().zip(&readers) {
        for e in 0..rd.episode_ends.len() {
            if crate::interrupt::requested() {
                return Err(MergeError::Interrupted);
            }
            let rows = rd.episode(e)?;
            writer.push_episode(rows.frames, &rows.points, &rows.state, &rows.action)?;
            // as the generator: the first demo of each of the first 8 layouts
            let layout = r.demos[e][0];
            if previews.len() < 8 && !preview_layouts.contains(&layout) {
                preview_layouts.push(layout);
                previews.push(rows.points[..n * 6].to_vec());
            }
            done += 1;
            progress(done, total_episodes);
        }
    }
    let mut rejected: BTreeMap<String, usize> = BTreeMap::new();
    let mut timings: BTreeMap<String, f64> = BTreeMap::new();
    for (_, r) in &loaded {
        for (k, v) in &r.rejected {
            *rejected.entry(k.clone()).or_default() += v;
        }
        for (k, v) in &r.timings {
            let t = timings.entry(k.clone()).or_default();
            *t = if k == "threads" { t.max(*v) } else { *t + v };
        }
    }
    let wall: f64 = timings.get("wall_total_s").copied().unwrap_or(0.0);
    let frames: u64 = loaded.iter().map(|(_, r)| r.frames).sum();
    let mut report = Report {
        dataset: out.clone(),
        candidates,
        written: total_episodes,
        rejected,
        frames,
        frames_per_s: frames as f64 / wall.max(1e-9),
        demos: loaded.iter().flat_map(|(_, r)| r.demos.clone()).collect(),
        demo_transforms: loaded
            .iter()
            .flat_map(|(_, r)| r.demo_transforms.clone())
            .collect(),
        sparse_frames: loaded.iter().map(|(_, r)| r.sparse_frames).sum(),
        shard: None,
        ..first.clone()
    };
    let preview =
        crate::dataset::preview::preview_png(&previews, &preview_layouts, n, &report.intrinsics)
            .map_err(|what| MergeError::Output {
                path: out.join("preview.png"),
                what,
            })?;
    timings.insert("merge_s".into(), t0.elapsed().as_secs_f64());
    report.timings = timings;
    let json = serde_json::to_vec_pretty(&report).unwrap_or_default();
    if crate::interrupt::requested() {
        return Err(MergeError::Interrupted);
    }
    writer.finish(&[("report.json", json), ("preview.png", preview)])?;
    Ok(report)
}
