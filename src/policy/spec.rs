//! `policy.json`: what `tools/idp3_export.py` writes beside the two graphs.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{DdimScheduler, Normalizer, PolicyError, PredictionType, SampleDirection};

/// The `format` field of every model directory r2rgen reads.
pub const FORMAT: &str = "r2rgen-idp3";
/// The `version` this build reads.
pub const VERSION: u32 = 1;

/// The DDIM schedule as exported: training `alphas_cumprod` and the
/// inference timesteps (descending).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchedulerSpec {
    /// Training timesteps (iDP3: 50).
    pub num_train_timesteps: usize,
    /// Inference steps (iDP3: 10).
    pub num_inference_steps: usize,
    /// `sample` (the net predicts x0) or `epsilon`.
    pub prediction_type: PredictionType,
    /// Whether x0 is clipped to `[-clip_sample_range, clip_sample_range]`.
    pub clip_sample: bool,
    /// The clipping bound.
    pub clip_sample_range: f64,
    /// The beta schedule the alphas came from (informational).
    pub beta_schedule: String,
    /// Cumulative product of `1 - beta`, one per training timestep.
    pub alphas_cumprod: Vec<f64>,
    /// Inference timesteps, descending (45, 40, …, 0).
    pub timesteps: Vec<usize>,
    /// `alphas_cumprod` before timestep 0 (`set_alpha_to_one`: 1).
    pub final_alpha_cumprod: f64,
    /// DDIM eta (only 0 is supported).
    pub eta: f64,
    /// The noise direction of a `sample` step: `epsilon` (diffusers ≥ 0.12,
    /// the default) or `model_output` (diffusers ≤ 0.11.1, as pinned by the
    /// official iDP3 README; `tools/idp3_export.py` records which).
    #[serde(default)]
    pub sample_direction: SampleDirection,
}

/// One input's or the action's affine normalizer, `n = x * scale + offset`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AffineSpec {
    /// Scale per dimension.
    pub scale: Vec<f32>,
    /// Offset per dimension.
    pub offset: Vec<f32>,
}

/// The three normalizers of an iDP3 policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormalizerSpec {
    /// Action rows (unnormalized on the way out).
    pub action: AffineSpec,
    /// State rows (`agent_pos`).
    pub agent_pos: AffineSpec,
    /// Point xyz (camera frame, metres).
    pub point_cloud: AffineSpec,
}

/// The live-frame preprocessing the policy was trained with; must agree
/// with the deployment camera profile's `[processing]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessSpec {
    /// Nearest optical-axis depth kept (metres).
    pub near_m: f32,
    /// Farthest optical-axis depth kept (metres).
    pub far_m: f32,
    /// Voxel edge (metres).
    pub voxel_m: f32,
    /// Points per observation the live path delivers (the camera profile's
    /// `[processing] points`, what the training clouds hold). When it is
    /// more than the encoder's `num_points`, the policy takes a uniform
    /// random `num_points` of them, as iDP3's encoder does
    /// (`point_downsample`) and as its training data loader did.
    pub num_points: usize,
}

/// A reduced-precision UNet offered beside the float32 one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReducedSpec {
    /// Graph file, relative to the directory (same inputs and outputs as `unet`).
    pub unet: String,
    /// How it was made (free text).
    #[serde(default)]
    pub method: String,
    /// Max |error| of the full prediction (unnormalized action units)
    /// against PyTorch's reference, measured by the export tool.
    #[serde(default)]
    pub max_abs_error: Option<f64>,
    /// The same for the float32 graph, for comparison.
    #[serde(default)]
    pub max_abs_error_float32: Option<f64>,
    /// Weight bits (8 or 4) of a weight-only graph.
    #[serde(default)]
    pub bits: Option<u32>,
    /// Weights per quantization block (along a MatMul's input dimension).
    #[serde(default)]
    pub block_size: Option<u32>,
    /// Max |error| of the full prediction against the float32 graph, per
    /// action dimension (unnormalized action units: metres, radians, metres
    /// of gripper width), over `draws` random inputs.
    #[serde(default)]
    pub max_abs_error_vs_float32: Vec<f64>,
    /// How many random inputs `max_abs_error_vs_float32` was measured over.
    #[serde(default)]
    pub draws: Option<u32>,
}

/// `policy.json`: horizons, dims, graphs, schedule, normalizers, preprocessing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySpec {
    /// Always `"r2rgen-idp3"`.
    pub format: String,
    /// Always 1.
    pub version: u32,
    /// Where the weights came from (free text).
    #[serde(default)]
    pub source: String,
    /// Parameter count of encoder + UNet.
    #[serde(default)]
    pub parameters: u64,
    /// Observation horizon To.
    pub n_obs_steps: usize,
    /// Prediction horizon Tp.
    pub horizon: usize,
    /// Actions returned per prediction Ta (from index To − 1).
    pub n_action_steps: usize,
    /// State row width.
    pub state_dim: usize,
    /// Action row width.
    pub action_dim: usize,
    /// Points per frame N.
    pub num_points: usize,
    /// Channels per point fed to the encoder (3: xyz).
    pub point_dim: usize,
    /// Encoder features per frame F (the global condition is To × F).
    pub feature_dim: usize,
    /// Encoder graph file, relative to the directory.
    pub encoder: String,
    /// UNet graph file, relative to the directory.
    pub unet: String,
    /// The DDIM schedule.
    pub scheduler: SchedulerSpec,
    /// The normalizers.
    pub normalizer: NormalizerSpec,
    /// Live preprocessing.
    pub preprocess: PreprocessSpec,
    /// Reduced-precision UNets by name (`int8`), optional.
    #[serde(default)]
    pub reduced: std::collections::BTreeMap<String, ReducedSpec>,
    /// The rotation representation of the state and action rows the policy
    /// was trained on (the dataset's `report.json` `rotation`), when the
    /// exporter was told it; `deploy` builds its rows with it. Absent: the
    /// one representation whose row width is `state_dim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation: Option<crate::dataset::Rotation>,
    /// How the weights were trained (`tools/train_idp3.py`: the dataset,
    /// the preset and its hyperparameters, the steps, the best validation
    /// loss, the official code's commit); free-form, shown by `policy info`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<serde_json::Value>,
}

fn bad(path: &Path, field: &str, why: impl Into<String>) -> PolicyError {
    PolicyError::Spec {
        path: path.to_path_buf(),
        field: field.to_string(),
        why: why.into(),
    }
}

impl PolicySpec {
    /// Reads and validates `dir/policy.json`.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let path = dir.join("policy.json");
        let text = crate::fsutil::read_text(&path).map_err(|e| PolicyError::Io {
            path: path.clone(),
            why: e.to_string(),
        })?;
        let mut spec: Self =
            serde_json::from_str(&text).map_err(|e| bad(&path, "-", e.to_string()))?;
        spec.broadcast_normalizers();
        spec.validate(&path)?;
        Ok(spec)
    }

    /// Expands a normalizer given with ONE scale and ONE offset to its
    /// input's dimension, as PyTorch broadcasts it: the official iDP3
    /// workspace stores its identity normalizers (`agent_pos`,
    /// `point_cloud`) with shape (1,).
    pub fn broadcast_normalizers(&mut self) {
        let dims = [self.action_dim, self.state_dim, self.point_dim];
        let n = &mut self.normalizer;
        for (a, dim) in [&mut n.action, &mut n.agent_pos, &mut n.point_cloud]
            .into_iter()
            .zip(dims)
        {
            if a.scale.len() == 1 && a.offset.len() == 1 && dim > 1 {
                a.scale = vec![a.scale[0]; dim];
                a.offset = vec![a.offset[0]; dim];
            }
        }
    }

    /// Checks dims, horizons, schedule and normalizers against each other;
    /// errors name `path` and the field.
    pub fn validate(&self, path: &Path) -> Result<(), PolicyError> {
        if self.format != FORMAT {
            return Err(bad(
                path,
                "format",
                format!("{:?}, expected {FORMAT:?}", self.format),
            ));
        }
        if self.version != VERSION {
            return Err(bad(
                path,
                "version",
                format!("{}, this build reads {VERSION}", self.version),
            ));
        }
        for (field, v) in [
            ("n_obs_steps", self.n_obs_steps),
            ("horizon", self.horizon),
            ("n_action_steps", self.n_action_steps),
            ("state_dim", self.state_dim),
            ("action_dim", self.action_dim),
            ("num_points", self.num_points),
            ("feature_dim", self.feature_dim),
        ] {
            if v == 0 {
                return Err(bad(path, field, "must be positive"));
            }
        }
        if let Some(r) = self.rotation {
            let per_arm = 4 + r.dims();
            for (field, width) in [
                ("state_dim", self.state_dim),
                ("action_dim", self.action_dim),
            ] {
                if width % per_arm != 0 {
                    return Err(bad(
                        path,
                        "rotation",
                        format!(
                            "{}: rows are {per_arm} numbers per arm (xyz, rotation, width), {field} {width} is no whole number of arms",
                            r.name()
                        ),
                    ));
                }
            }
        }
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon {
            return Err(bad(
                path,
                "n_action_steps",
                format!(
                    "To - 1 + Ta = {} exceeds the horizon {}",
                    self.n_obs_steps - 1 + self.n_action_steps,
                    self.horizon
                ),
            ));
        }
        // graph names come from the file: they must name files inside the model directory
        let graphs = [("encoder", &self.encoder), ("unet", &self.unet)]
            .into_iter()
            .map(|(f, g)| (f.to_string(), g))
            .chain(
                self.reduced
                    .iter()
                    .map(|(k, r)| (format!("reduced.{k}.unet"), &r.unet)),
            );
        for (field, g) in graphs {
            if !crate::fsutil::stays_inside(g) {
                return Err(bad(
                    path,
                    &field,
                    format!(
                        "{g:?}: a graph must be a file inside the model directory (relative, no ..)"
                    ),
                ));
            }
        }
        if self.point_dim != 3 {
            return Err(bad(
                path,
                "point_dim",
                format!("{}: only xyz (3) is supported", self.point_dim),
            ));
        }
        let pre = &self.preprocess;
        crate::camera::check_range(
            f64::from(pre.near_m),
            f64::from(pre.far_m),
            f64::from(pre.voxel_m),
            pre.num_points,
        )
        .map_err(|(field, why)| {
            let field = if field == "points" {
                "num_points"
            } else {
                field
            };
            bad(path, &format!("preprocess.{field}"), why)
        })?;
        if self.preprocess.num_points < self.num_points {
            return Err(bad(
                path,
                "preprocess.num_points",
                format!(
                    "{} but the encoder takes num_points = {}: the live path must deliver at least as many",
                    self.preprocess.num_points, self.num_points
                ),
            ));
        }
        let n = &self.normalizer;
        for (field, a, dim) in [
            ("normalizer.action", &n.action, self.action_dim),
            ("normalizer.agent_pos", &n.agent_pos, self.state_dim),
            ("normalizer.point_cloud", &n.point_cloud, self.point_dim),
        ] {
            if a.scale.len() != dim || a.offset.len() != dim {
                return Err(bad(
                    path,
                    field,
                    format!(
                        "{} scales / {} offsets for dimension {dim}",
                        a.scale.len(),
                        a.offset.len()
                    ),
                ));
            }
            if a.scale.iter().chain(&a.offset).any(|v| !v.is_finite()) || a.scale.contains(&0.0) {
                return Err(bad(path, field, "non-finite value or zero scale"));
            }
        }
        let s = &self.scheduler;
        if s.alphas_cumprod.len() != s.num_train_timesteps {
            return Err(bad(
                path,
                "scheduler.alphas_cumprod",
                format!(
                    "{} values for {} training timesteps",
                    s.alphas_cumprod.len(),
                    s.num_train_timesteps
                ),
            ));
        }
        if s.alphas_cumprod
            .iter()
            .any(|a| a.is_nan() || *a <= 0.0 || *a > 1.0)
        {
            return Err(bad(
                path,
                "scheduler.alphas_cumprod",
                "values must lie in (0, 1]",
            ));
        }
        if s.num_inference_steps == 0 || s.num_inference_steps > s.num_train_timesteps {
            return Err(bad(
                path,
                "scheduler.num_inference_steps",
                "must be in 1..=num_train_timesteps",
            ));
        }
        let ratio = s.num_train_timesteps / s.num_inference_steps;
        let expected: Vec<usize> = (0..s.num_inference_steps)
            .rev()
            .map(|k| k * ratio)
            .collect();
        if s.timesteps != expected {
            return Err(bad(
                path,
                "scheduler.timesteps",
                format!(
                    "{:?}, expected the evenly spaced {:?}",
                    s.timesteps, expected
                ),
            ));
        }
        if s.final_alpha_cumprod != 1.0 {
            return Err(bad(
                path,
                "scheduler.final_alpha_cumprod",
                "only set_alpha_to_one (1.0) is supported",
            ));
        }
        if s.eta != 0.0 {
            return Err(bad(
                path,
                "scheduler.eta",
                "only deterministic DDIM (eta 0) is supported",
            ));
        }
        if s.clip_sample && (s.clip_sample_range.is_nan() || s.clip_sample_range <= 0.0) {
            return Err(bad(path, "scheduler.clip_sample_range", "must be positive"));
        }
        Ok(())
    }

    /// The sampler of this schedule.
    pub fn scheduler(&self) -> DdimScheduler {
        let s = &self.scheduler;
        DdimScheduler {
            alphas_cumprod: s.alphas_cumprod.clone(),
            timesteps: s.timesteps.clone(),
            step_ratio: s.num_train_timesteps / s.num_inference_steps,
            prediction: s.prediction_type,
            clip: s.clip_sample.then_some(s.clip_sample_range),
            direction: s.sample_direction,
        }
    }

    /// The action, state and point normalizers.
    pub fn normalizers(&self) -> (Normalizer, Normalizer, Normalizer) {
        let f = |a: &AffineSpec| Normalizer {
            scale: a.scale.clone(),
            offset: a.offset.clone(),
        };
        (
            f(&self.normalizer.action),
            f(&self.normalizer.agent_pos),
            f(&self.normalizer.point_cloud),
        )
    }
}
