//! iDP3 inference: a model directory (`policy.json` + `encoder.onnx` +
//! `unet.onnx`, written by `tools/idp3_export.py`), the DDIM sampler, the
//! normalizers, the observation history with cached encoder features, and
//! the live path from a depth frame through the one camera-aware
//! preprocessing function ([`crate::camera::CameraAwareProcessor::process_depth`]).
//!
//! Frames: point clouds are in the deployment camera's optical frame
//! (metres), states and actions in the layout the dataset was written with
//! (see [`crate::dataset::StateLayout`]).

mod backend;
mod ddim;
mod native;
mod normalizer;
mod onnx;
#[cfg(feature = "ort")]
mod ort_backend;
mod spec;
#[cfg(feature = "tract")]
mod tract_backend;

use std::path::{Path, PathBuf};

pub use backend::{Backend, BackendKind, Device, Precision};
pub use ddim::{DdimScheduler, PredictionType, SampleDirection};
pub use native::{LOAD_CHECKS, NativeBackend, NativeUnet, WeightFormat};
pub use normalizer::Normalizer;
#[cfg(feature = "ort")]
pub use ort_backend::{OrtBackend, OrtSearch, locate_onnxruntime};
pub use spec::{
    AffineSpec, NormalizerSpec, PolicySpec, PreprocessSpec, ReducedSpec, SchedulerSpec,
};
#[cfg(feature = "tract")]
pub use tract_backend::TractBackend;

use crate::camera::{CameraAwareProcessor, DepthImage};
use crate::geom::{PointCloud, Rgb};

/// Errors of the policy module.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A parameter is out of range or inconsistent.
    #[error("invalid {name}: {why}")]
    Invalid {
        /// The parameter.
        name: &'static str,
        /// Why.
        why: String,
    },
    /// An input holds NaN or infinity.
    #[error("{what} contains a non-finite value at index {index}")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// First bad index.
        index: usize,
    },
    /// A file could not be read.
    #[error("{path}: {why}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        why: String,
    },
    /// A file the model directory names does not exist.
    #[error("{path}: missing (the model directory needs policy.json, encoder.onnx and unet.onnx)")]
    Missing {
        /// The file.
        path: PathBuf,
    },
    /// `policy.json` is malformed or inconsistent.
    #[error("{path}: field {field}: {why}")]
    Spec {
        /// The file.
        path: PathBuf,
        /// The field (`-` when the JSON itself is malformed).
        field: String,
        /// What is wrong.
        why: String,
    },
    /// A graph does not load or does not match `policy.json`.
    #[error("{path}: {why}")]
    Graph {
        /// The graph file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// A buffer of the wrong length.
    #[error("{what}: {found} values, expected {expected}")]
    Dims {
        /// Which buffer.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// The onnxruntime shared library was not found.
    #[error(
        "the onnxruntime shared library was not found (looked in: {}); install it with \
         `pip install onnxruntime` (r2rgen finds the package's capi/ folder) or point \
         ORT_DYLIB_PATH at libonnxruntime.so",
        looked.join("; ")
    )]
    OrtLibrary {
        /// Where it looked.
        looked: Vec<String>,
    },
    /// The onnxruntime library cannot run on the requested GPU: it is a
    /// build without that execution provider, or the provider failed to
    /// start (no GPU, driver, CUDA or cuDNN library).
    #[error("--device {device}: {why}")]
    Device {
        /// The device asked for (`cuda:0`, ...).
        device: String,
        /// Why it cannot run there, and what to install.
        why: String,
    },
    /// A backend failed at run time (or is not compiled in).
    #[error("{backend} backend: {why}")]
    Runtime {
        /// `ort` or `tract`.
        backend: &'static str,
        /// What failed.
        why: String,
    },
    /// The live preprocessing failed.
    #[error("live preprocessing: {0}")]
    Camera(#[from] crate::camera::CameraError),
}

/// How to load a policy.
#[derive(Debug, Clone, Copy)]
pub struct LoadOptions {
    /// Which backend runs the graphs.
    pub backend: BackendKind,
    /// Intra-op threads (≥ 1).
    pub threads: usize,
    /// Which UNet weights run (default: float16, r2rgen's native UNet,
    /// checked against the float32 graph at load; float32 is the graph
    /// itself).
    pub precision: Precision,
    /// Where onnxruntime runs the graphs (default: the CPU). On a GPU both
    /// graphs run in onnxruntime, so the precision is a graph's (`Float32`,
    /// `Int8`, `Int4`), not the native float16 UNet, which runs on the CPU.
    pub device: Device,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            backend: BackendKind::Ort,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            precision: Precision::Float16,
            device: Device::Cpu,
        }
    }
}

/// Time spent in the last [`Policy::predict`] (seconds).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PredictTimings {
    /// Encoder runs (0 or 1 with a warm history, To for a full window).
    pub encode_s: f64,
    /// All UNet evaluations and DDIM updates.
    pub denoise_s: f64,
    /// UNet evaluations.
    pub unet_steps: usize,
}

/// Largest difference (normalized action units) from the float32 graph
/// that the native float16 UNet may show in its load-time check
/// ([`NativeBackend::verified`]) before the load is refused.
pub const FLOAT16_LOAD_TOLERANCE: f32 = 0.05;

/// Most intra-op threads per available core a policy may be loaded with:
/// more only contend (and a typo such as 100000 would spawn threads for
/// minutes).
pub const MAX_THREADS_PER_CORE: usize = 4;

/// Op types of per-run activation quantization (onnxruntime's
/// `quantize_dynamic`): their u8·s8 integer GEMM saturates on x86-64 CPUs
/// with AVX2 but without VNNI (AMD EPYC before Zen 4, Intel before Cascade
/// Lake), so such a graph gives a different, wrong answer on those robots.
const ACTIVATION_QUANT_OPS: [&[u8]; 3] =
    [b"DynamicQuantizeLinear", b"MatMulInteger", b"ConvInteger"];

/// Refuses a reduced-precision graph that quantizes activations (see
/// [`ACTIVATION_QUANT_OPS`]); weight-only graphs (`MatMulNBits`, made by
/// `tools/weight_quantize.py`) keep float32 activations and pass.
///
/// An ONNX file stores each node's op type as a plain protobuf string, so a
/// byte search finds them without parsing the graph.
fn refuse_activation_quantization(path: &Path) -> Result<(), PolicyError> {
    let bytes = crate::fsutil::read_regular(path, crate::fsutil::MAX_MODEL_BYTES).map_err(|e| {
        PolicyError::Io {
            path: path.to_path_buf(),
            why: e.to_string(),
        }
    })?;
    for op in ACTIVATION_QUANT_OPS {
        if bytes.windows(op.len()).any(|w| w == op) {
            return Err(PolicyError::Graph {
                path: path.to_path_buf(),
                why: format!(
                    "quantizes activations per run ({} nodes): onnxruntime's u8*s8 integer GEMM \
                     saturates on CPUs without VNNI, so the answer depends on the robot's CPU; \
                     re-quantize the float32 UNet weight-only with tools/weight_quantize.py",
                    String::from_utf8_lossy(op)
                ),
            });
        }
    }
    Ok(())
}

/// Seed of the encoder's uniform subsampling (mixed with the observation's
/// index within the episode).
const SUBSAMPLE_SEED: u64 = 0x1D93_5A3B_0F2C_44E1;

/// A loaded iDP3 policy with its observation history.
///
/// Push one observation per control tick ([`Self::push_points`] or
/// [`Self::push_depth`]); each is encoded once and its features kept, so a
/// prediction encodes nothing that was seen before. Until To frames have
/// been pushed, the first frame fills the missing history slots (as the
/// training pipeline pads with edge replication).
pub struct Policy {
    spec: PolicySpec,
    dir: PathBuf,
    backend: Box<dyn Backend>,
    scheduler: DdimScheduler,
    action_norm: Normalizer,
    state_norm: Normalizer,
    point_norm: Normalizer,
    /// To × F features, oldest first.
    history: Vec<f32>,
    filled: usize,
    points: Vec<f32>,
    state: Vec<f32>,
    features: Vec<f32>,
    sample: Vec<f32>,
    model_out: Vec<f32>,
    action_pred: Vec<f32>,
    cloud: PointCloud,
    /// Index scratch of the encoder's uniform subsampling (capacity: the
    /// live path's points).
    subsample: Vec<u32>,
    /// Observations pushed since the last [`Self::reset`]: the
    /// subsampling's seed, so an episode draws the same subsets each run.
    pushes: u64,
    timings: PredictTimings,
}

impl Policy {
    /// Loads `dir` (policy.json and the two graphs) with `options`; the
    /// graphs' inputs and outputs are checked against policy.json.
    pub fn load(dir: &Path, options: LoadOptions) -> Result<Self, PolicyError> {
        let mut spec = PolicySpec::load(dir)?;
        let weight_only = matches!(options.precision, Precision::Int8 | Precision::Int4);
        if weight_only {
            let key = options.precision.name();
            let r = spec.reduced.get(key).ok_or_else(|| PolicyError::Spec {
                path: dir.join("policy.json"),
                field: format!("reduced.{key}"),
                why: format!(
                    "no {key} UNet was made (tools/weight_quantize.py MODEL_DIR --bits {})",
                    if key == "int4" { 4 } else { 8 }
                ),
            })?;
            spec.unet = r.unet.clone();
        }
        for f in [&spec.encoder, &spec.unet] {
            let p = dir.join(f);
            if !p.exists() {
                return Err(PolicyError::Missing { path: p });
            }
            // a FIFO would block onnxruntime's open, a device never ends
            let (_, len) = crate::fsutil::open_regular(&p, crate::fsutil::MAX_MODEL_BYTES)
                .map_err(|e| PolicyError::Io {
                    path: p.clone(),
                    why: e.to_string(),
                })?;
            if len == 0 {
                return Err(PolicyError::Io {
                    path: p,
                    why: "an empty file, not an ONNX graph".into(),
                });
            }
        }
        if weight_only {
            refuse_activation_quantization(&dir.join(&spec.unet))?;
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        if options.threads == 0 || options.threads > MAX_THREADS_PER_CORE * cores {
            return Err(PolicyError::Invalid {
                name: "threads",
                why: format!(
                    "{}: need 1 to {} ({MAX_THREADS_PER_CORE} per core on this machine's {cores})",
                    options.threads,
                    MAX_THREADS_PER_CORE * cores
                ),
            });
        }
        if options.device.is_gpu() && options.backend != BackendKind::Ort {
            return Err(PolicyError::Invalid {
                name: "device",
                why: format!(
                    "{}: only the ort backend runs on a GPU (onnxruntime-gpu)",
                    options.device.name()
                ),
            });
        }
        if let Some(why) = options.device.refuses(options.precision) {
            return Err(PolicyError::Invalid {
                name: "precision",
                why,
            });
        }
        // the native UNet is read before the float32 graph loads beside it
        // for the check: the file's decoded weights are gone by then
        // (903 MB peak the other way round, on the default-size model)
        let native = if options.precision == Precision::Float16 {
            let path = dir.join(&spec.unet);
            Some(NativeUnet::load(
                &path,
                spec.horizon,
                spec.action_dim,
                spec.n_obs_steps * spec.feature_dim,
                WeightFormat::Float16,
                options.threads,
            )?)
        } else {
            None
        };
        let mut backend: Box<dyn Backend> = match options.backend {
            // onnxruntime's idle threads spin only where it runs the steps
            BackendKind::Ort => ort_backend_load(
                dir,
                &spec,
                options.threads,
                native.is_none(),
                options.device,
            )?,
            BackendKind::Tract => tract_backend_load(dir, &spec, options.threads)?,
        };
        if let Some(unet) = native {
            backend = Box::new(NativeBackend::verified(
                backend,
                unet,
                &spec,
                &dir.join(&spec.unet),
                FLOAT16_LOAD_TOLERANCE,
            )?);
        }
        Ok(Self::with_backend(spec, dir, backend))
    }

    /// A policy over an already built backend (tests use a stub network).
    pub fn with_backend(spec: PolicySpec, dir: &Path, backend: Box<dyn Backend>) -> Self {
        let scheduler = spec.scheduler();
        let (action_norm, state_norm, point_norm) = spec.normalizers();
        let f = spec.feature_dim;
        let a = spec.horizon * spec.action_dim;
        Self {
            history: vec![0.0; spec.n_obs_steps * f],
            filled: 0,
            points: Vec::with_capacity(spec.num_points * 3),
            state: Vec::with_capacity(spec.state_dim),
            features: vec![0.0; f],
            sample: vec![0.0; a],
            model_out: vec![0.0; a],
            action_pred: vec![0.0; a],
            cloud: PointCloud::with_capacity(spec.preprocess.num_points, true),
            subsample: Vec::with_capacity(spec.preprocess.num_points),
            pushes: 0,
            timings: PredictTimings::default(),
            dir: dir.to_path_buf(),
            scheduler,
            action_norm,
            state_norm,
            point_norm,
            backend,
            spec,
        }
    }

    /// The model's `policy.json`.
    pub fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    /// The model directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The backend (name, runtime, threads).
    pub fn backend(&self) -> &dyn Backend {
        self.backend.as_ref()
    }

    /// The backend, to run its graphs directly (benchmarks).
    pub fn backend_mut(&mut self) -> &mut dyn Backend {
        self.backend.as_mut()
    }

    /// Timings of the last prediction.
    pub fn timings(&self) -> PredictTimings {
        self.timings
    }

    /// Frames in the history (saturates at To).
    pub fn history_len(&self) -> usize {
        self.filled
    }

    /// Forgets the history (a new episode).
    pub fn reset(&mut self) {
        self.filled = 0;
        self.pushes = 0;
    }

    /// Refuses a processor whose near/far crop, voxel or point count differs
    /// from what the policy was trained with.
    pub fn check_processor(&self, processor: &CameraAwareProcessor) -> Result<(), PolicyError> {
        let c = processor.config();
        let p = &self.spec.preprocess;
        let same = (c.near_m - p.near_m).abs() < 1e-6
            && (c.far_m - p.far_m).abs() < 1e-6
            && (c.voxel_m - p.voxel_m).abs() < 1e-7
            && c.points == p.num_points;
        if !same {
            return Err(PolicyError::Spec {
                path: self.dir.join("policy.json"),
                field: "preprocess".into(),
                why: format!(
                    "near {} m, far {} m, voxel {} m, {} points, but the camera profile's \
                     [processing] gives near {} m, far {} m, voxel {} m, {} points",
                    p.near_m,
                    p.far_m,
                    p.voxel_m,
                    p.num_points,
                    c.near_m,
                    c.far_m,
                    c.voxel_m,
                    c.points
                ),
            });
        }
        Ok(())
    }

    /// Encodes one frame's `points` (exactly N, camera frame, metres) and
    /// raw `state` and appends the features to the history.
    pub fn push_points(&mut self, points: &[glam::Vec3], state: &[f32]) -> Result<(), PolicyError> {
        let t0 = std::time::Instant::now();
        self.encode_into_features(points, state)?;
        let f = self.spec.feature_dim;
        let to = self.spec.n_obs_steps;
        if self.filled == 0 {
            for k in 0..to {
                self.history[k * f..(k + 1) * f].copy_from_slice(&self.features);
            }
        } else {
            self.history.copy_within(f.., 0);
            self.history[(to - 1) * f..].copy_from_slice(&self.features);
        }
        self.filled = (self.filled + 1).min(to);
        self.timings.encode_s = t0.elapsed().as_secs_f64();
        Ok(())
    }

    /// The live path: one depth frame (with its registered colour or none)
    /// through `processor` (the deployment camera's camera-aware
    /// preprocessing, the function generation uses), then [`Self::push_points`].
    pub fn push_depth(
        &mut self,
        processor: &mut CameraAwareProcessor,
        depth: &DepthImage,
        colour: Option<&[Rgb]>,
        state: &[f32],
        seed: u64,
    ) -> Result<(), PolicyError> {
        self.check_processor(processor)?;
        let mut cloud = std::mem::take(&mut self.cloud);
        let r = processor.process_depth(depth, colour, seed, &mut cloud);
        let r = r
            .map_err(PolicyError::from)
            .and_then(|_| self.push_points(&cloud.xyz, state));
        self.cloud = cloud;
        r
    }

    fn encode_into_features(
        &mut self,
        points: &[glam::Vec3],
        state: &[f32],
    ) -> Result<(), PolicyError> {
        let (n, live) = (self.spec.num_points, self.spec.preprocess.num_points);
        if points.len() != n {
            backend::check_len("points", points.len(), live)?;
        }
        backend::check_len("state", state.len(), self.spec.state_dim)?;
        self.points.clear();
        if points.len() == n {
            for p in points {
                self.points.extend_from_slice(&[p.x, p.y, p.z]);
            }
        } else {
            // iDP3's encoder (point_downsample) and its training loader take
            // a uniform random n of the frame's points: a partial
            // Fisher-Yates shuffle, seeded by the observation's index
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                SUBSAMPLE_SEED ^ self.pushes.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            self.subsample.clear();
            self.subsample.extend(0..points.len() as u32);
            for i in 0..n {
                let j = rng.random_range(i..points.len());
                self.subsample.swap(i, j);
                let p = points[self.subsample[i] as usize];
                self.points.extend_from_slice(&[p.x, p.y, p.z]);
            }
        }
        self.pushes += 1;
        self.point_norm.normalize("points", &mut self.points)?;
        self.state.clear();
        self.state.extend_from_slice(state);
        self.state_norm.normalize("state", &mut self.state)?;
        self.backend
            .encode(&self.points, &self.state, &mut self.features)
    }

    /// Predicts from the history: DDIM from `noise` (Tp × D_action, standard
    /// normal), unnormalized; `chunk` receives the Ta actions starting at
    /// index To − 1 (Ta × D_action). Allocates nothing.
    pub fn predict(&mut self, noise: &[f32], chunk: &mut [f32]) -> Result<(), PolicyError> {
        if self.filled == 0 {
            return Err(PolicyError::Invalid {
                name: "history",
                why: "no observation pushed yet".into(),
            });
        }
        self.denoise_history(noise, chunk)
    }

    /// Predicts from a full window of To frames given at once (every frame
    /// encoded now, nothing cached): `points[k]` and `states[k]` oldest first.
    pub fn predict_window(
        &mut self,
        points: &[&[glam::Vec3]],
        states: &[&[f32]],
        noise: &[f32],
        chunk: &mut [f32],
    ) -> Result<(), PolicyError> {
        let to = self.spec.n_obs_steps;
        backend::check_len("window frames", points.len(), to)?;
        backend::check_len("window states", states.len(), to)?;
        let t0 = std::time::Instant::now();
        let f = self.spec.feature_dim;
        for k in 0..to {
            self.encode_into_features(points[k], states[k])?;
            self.history[k * f..(k + 1) * f].copy_from_slice(&self.features);
        }
        self.filled = to;
        self.timings.encode_s = t0.elapsed().as_secs_f64();
        self.denoise_history(noise, chunk)
    }

    /// The global condition of the current history (To × F), oldest first.
    pub fn global_cond(&self) -> &[f32] {
        &self.history
    }

    /// The whole unnormalized prediction of the last call (Tp × D_action).
    pub fn action_pred(&self) -> &[f32] {
        &self.action_pred
    }

    fn denoise_history(&mut self, noise: &[f32], chunk: &mut [f32]) -> Result<(), PolicyError> {
        let (tp, da, ta) = (
            self.spec.horizon,
            self.spec.action_dim,
            self.spec.n_action_steps,
        );
        backend::check_len("noise", noise.len(), tp * da)?;
        backend::check_len("action chunk", chunk.len(), ta * da)?;
        if let Some(index) = noise.iter().position(|v| !v.is_finite()) {
            return Err(PolicyError::NonFinite {
                what: "noise",
                index,
            });
        }
        let t0 = std::time::Instant::now();
        self.sample.copy_from_slice(noise);
        for k in 0..self.scheduler.timesteps.len() {
            let t = self.scheduler.timesteps[k];
            self.backend
                .denoise(&self.sample, t as i64, &self.history, &mut self.model_out)?;
            if let Some(index) = self.model_out.iter().position(|v| !v.is_finite()) {
                return Err(PolicyError::NonFinite {
                    what: "network output",
                    index,
                });
            }
            self.scheduler.step(&self.model_out, t, &mut self.sample);
        }
        self.action_pred.copy_from_slice(&self.sample);
        self.action_norm
            .unnormalize("action", &mut self.action_pred)?;
        let start = (self.spec.n_obs_steps - 1) * da;
        chunk.copy_from_slice(&self.action_pred[start..start + ta * da]);
        // encode_s stays what the last encoding set
        self.timings.denoise_s = t0.elapsed().as_secs_f64();
        self.timings.unet_steps = self.scheduler.timesteps.len();
        Ok(())
    }

    /// Standard-normal initial noise for one prediction from `seed`
    /// (ChaCha8; the same seed gives the same noise).
    pub fn noise(&self, seed: u64, out: &mut Vec<f32>) {
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        out.clear();
        let n = self.spec.horizon * self.spec.action_dim;
        out.extend((0..n).map(|_| -> f32 { rand_distr::StandardNormal.sample(&mut rng) }));
    }
}

#[cfg(feature = "ort")]
fn ort_backend_load(
    dir: &Path,
    spec: &PolicySpec,
    threads: usize,
    spin: bool,
    device: Device,
) -> Result<Box<dyn Backend>, PolicyError> {
    Ok(Box::new(OrtBackend::load_on(
        dir, spec, threads, spin, device,
    )?))
}

#[cfg(not(feature = "ort"))]
fn ort_backend_load(
    _: &Path,
    _: &PolicySpec,
    _: usize,
    _: bool,
    _: Device,
) -> Result<Box<dyn Backend>, PolicyError> {
    Err(PolicyError::Runtime {
        backend: "ort",
        why: "not compiled in (build with the `ort` cargo feature, on by default)".into(),
    })
}

#[cfg(feature = "tract")]
fn tract_backend_load(
    dir: &Path,
    spec: &PolicySpec,
    threads: usize,
) -> Result<Box<dyn Backend>, PolicyError> {
    Ok(Box::new(TractBackend::load(dir, spec, threads)?))
}

#[cfg(not(feature = "tract"))]
fn tract_backend_load(_: &Path, _: &PolicySpec, _: usize) -> Result<Box<dyn Backend>, PolicyError> {
    Err(PolicyError::Runtime {
        backend: "tract",
        why: "not compiled in (build with `--features tract`)".into(),
    })
}
