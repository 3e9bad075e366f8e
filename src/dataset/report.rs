//! `report.json`: what a generation run (or a merge of its parts) wrote,
//! with the settings a reader of the dataset needs (camera, intrinsics,
//! rotation representation, fill mode, codec, shard) and the counted
//! rejections.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::camera::{FillMode, PinholeIntrinsics};
use crate::dataset::Rotation;

/// One of `count` disjoint parts of a run's sample set: part `index`
/// (0-based) holds the candidates `index·C/count .. (index+1)·C/count` of
/// the `C` candidates in spec order, so the parts in index order are the
/// unsharded run's candidates in its order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    /// This part, `0..count`.
    pub index: usize,
    /// Number of parts, at least 1.
    pub count: usize,
}

impl Shard {
    /// Parses `K/N` (`0 ≤ K < N`, `1 ≤ N ≤ 100000`): the form of a Slurm
    /// array task id or a Kubernetes completion index over a count.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (k, n) = s
            .split_once('/')
            .ok_or_else(|| format!("{s:?}: expected K/N, e.g. 0/4"))?;
        let num = |v: &str, what: &str| {
            v.trim()
                .parse::<usize>()
                .map_err(|e| format!("{s:?}: {what} {v:?}: {e}"))
        };
        let (index, count) = (num(k, "K")?, num(n, "N")?);
        if count == 0 || count > 100_000 {
            return Err(format!("{s:?}: N must be 1..=100000"));
        }
        if index >= count {
            return Err(format!(
                "{s:?}: K must be below N (parts are numbered 0..N-1)"
            ));
        }
        Ok(Self { index, count })
    }

    /// The candidate indices of this part among `candidates` in spec order.
    pub fn range(&self, candidates: usize) -> std::ops::Range<usize> {
        let at = |k: usize| k * candidates / self.count;
        at(self.index)..at(self.index + 1)
    }
}

/// One written demo's sampled transforms (see [`Report::demo_transforms`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoTransforms {
    /// Per skill (time order) `X_i` as `[x, y, yaw]`.
    pub skills: Vec<[f64; 3]>,
    /// The base's `X_b` as `[x, y, yaw]`.
    pub base: [f64; 3],
}

/// The generation report (`report.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Report {
    /// Always `"r2rgen-dataset"`: marks a directory this program wrote
    /// (`--force` replaces nothing else).
    pub format: String,
    /// Output dataset.
    pub dataset: PathBuf,
    /// Task name, when known.
    pub task: Option<String>,
    /// Deployment camera.
    pub camera: String,
    /// Master seed.
    pub seed: u64,
    /// Layouts N.
    pub layouts: usize,
    /// Perturbations per layout.
    pub perturbations: usize,
    /// Source recordings used.
    pub replays: usize,
    /// Samples tried (layouts × perturbations × replays).
    pub candidates: usize,
    /// Demos written.
    pub written: usize,
    /// Rejections by reason (all reasons listed; written + rejected = candidates).
    pub rejected: BTreeMap<String, usize>,
    /// Frames written.
    pub frames: u64,
    /// Points per frame.
    pub points_per_frame: usize,
    /// State/action columns.
    pub state_dims: usize,
    /// Rotation representation.
    pub rotation: Rotation,
    /// Ablation applied, if any.
    pub ablation: Option<String>,
    /// Fill mode of the camera-aware processing (`shrink` or `expand`).
    pub fill: FillMode,
    /// The Blosc codec of the arrays, `NAME:LEVEL` (e.g. `zstd:3`, `lz4:1`).
    pub codec: String,
    /// Per-stage seconds: `wall_*` and `write_s` are wall-clock; `thread_sum_*`
    /// are the wall seconds each worker thread spent in the stage, summed
    /// over threads (so they can exceed the run's wall time); `parse_s` the
    /// pre-processing (SP) before the run, when the caller timed it.
    pub timings: BTreeMap<String, f64>,
    /// Output frames per wall-clock second (whole run including writing).
    pub frames_per_s: f64,
    /// Layout, perturbation and replay of every written demo, in order.
    pub demos: Vec<[usize; 3]>,
    /// The sampled transforms of every written demo, in order: per skill
    /// `X_i` and the base's `X_b`, each as `[x m, y m, yaw rad]` of a planar
    /// transform acting on the world (table) frame from the left
    /// (`world_from_ee_hat = X_i * world_from_ee`).
    pub demo_transforms: Vec<DemoTransforms>,
    /// Written frames whose cloud has fewer than `min_frame_points` real
    /// points (zero padding fills the rest), and that threshold.
    pub sparse_frames: u64,
    /// The threshold of `sparse_frames`.
    pub min_frame_points: usize,
    /// The deployment camera's pinhole intrinsics (pixels), the model of
    /// the image the clouds were cut from; the clouds are in its optical
    /// frame (`cam`).
    pub intrinsics: PinholeIntrinsics,
    /// The part of a sharded run (`--shard K/N`), `null` for a whole run
    /// (and for a merged one, which equals it).
    pub shard: Option<Shard>,
    /// [`crate::generate::Pipeline::sample_digest`] of the run's whole sample set
    /// (empty for a dataset of recordings, [`crate::dataset::from_bundles`]).
    pub sample_digest: String,
    /// The live preprocessing the clouds went through (the deployment
    /// camera profile's crop range, voxel and points), which a policy
    /// trained on them must be deployed with; absent in reports written
    /// before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub processing: Option<ReportProcessing>,
    /// The source bundles whose recordings are the episodes, in order
    /// ([`crate::dataset::from_bundles`]); empty for a generated dataset.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub recorded_from: Vec<PathBuf>,
}

/// The preprocessing of a dataset's clouds (`report.json` `processing`):
/// what `policy.json` `preprocess` of a model trained on it must say.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReportProcessing {
    /// Nearest optical-axis depth kept (metres).
    pub near_m: f32,
    /// Farthest optical-axis depth kept (metres).
    pub far_m: f32,
    /// Voxel edge of the downsampling (metres).
    pub voxel_m: f32,
    /// Points per frame.
    pub points: usize,
}

impl ReportProcessing {
    /// The fields of a camera profile's processing.
    pub fn of(p: &crate::camera::ProcessingConfig) -> Self {
        Self {
            near_m: p.near_m,
            far_m: p.far_m,
            voxel_m: p.voxel_m,
            points: p.points,
        }
    }
}
