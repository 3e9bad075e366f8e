//! The network backends behind one small trait: the encoder (one frame)
//! and the UNet (one denoising evaluation).

use std::path::Path;

use super::{PolicyError, PolicySpec};

/// Which backend runs the graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum BackendKind {
    /// ONNX Runtime, loaded at run time (`ort` crate, `load-dynamic`).
    #[default]
    Ort,
    /// tract, pure Rust (cargo feature `tract`).
    Tract,
}

impl BackendKind {
    /// Parses `ort` or `tract`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "ort" => Some(Self::Ort),
            "tract" => Some(Self::Tract),
            _ => None,
        }
    }

    /// `ort` or `tract`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Ort => "ort",
            Self::Tract => "tract",
        }
    }
}

/// Which UNet weights run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// The exact float32 graph (`unet` in policy.json).
    Float32,
    /// The 8-bit weight-only graph (`reduced.int8.unet`, made by
    /// `tools/weight_quantize.py`): float32 activations, weights dequantized
    /// per block.
    Int8,
    /// The 4-bit weight-only graph (`reduced.int4.unet`, `--bits 4`).
    Int4,
    /// The float32 graph's weights rounded to IEEE half precision, run by
    /// r2rgen's own UNet kernels (float32 activations and accumulation;
    /// see [`crate::policy::NativeUnet`]); needs no file beyond `unet.onnx`.
    /// The default: over 64 random observations of a default-size model its
    /// full predictions stay within 0.34 mm, 0.95 mrad and 0.034 mm of
    /// gripper of float32's (docs/benchmarks.md).
    #[default]
    Float16,
}

impl Precision {
    /// Parses `f32` / `float32`, `f16` / `float16`, `int8` or `int4`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "f32" | "float32" => Some(Self::Float32),
            "f16" | "float16" => Some(Self::Float16),
            "int8" => Some(Self::Int8),
            "int4" => Some(Self::Int4),
            _ => None,
        }
    }

    /// `float32`, `float16`, `int8` or `int4`; for a weight-only graph also
    /// its key in policy.json's `reduced`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Float32 => "float32",
            Self::Float16 => "float16",
            Self::Int8 => "int8",
            Self::Int4 => "int4",
        }
    }
}

/// Where onnxruntime runs the graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    /// The CPU (onnxruntime's CPU execution provider, or r2rgen's own
    /// float16 UNet kernels).
    #[default]
    Cpu,
    /// An NVIDIA GPU through onnxruntime's `CUDAExecutionProvider` (the
    /// `onnxruntime-gpu` build), by CUDA device index.
    Cuda(i32),
    /// An NVIDIA GPU through onnxruntime's `TensorrtExecutionProvider`,
    /// with the CUDA provider for the nodes TensorRT does not take, by CUDA
    /// device index. The first load builds TensorRT engines (minutes).
    TensorRt(i32),
}

impl Device {
    /// Parses `cpu`, `cuda`, `cuda:N`, `tensorrt` or `tensorrt:N` (`N`: a
    /// CUDA device index, 0 to 63; none: 0).
    pub fn parse(s: &str) -> Option<Self> {
        let (kind, index) = match s.split_once(':') {
            Some((k, i)) => (k, Some(i)),
            None => (s, None),
        };
        let index = match index {
            None => 0,
            // digits only: no sign, no spaces
            Some(i) if !i.is_empty() && i.bytes().all(|b| b.is_ascii_digit()) => {
                i.parse::<i32>().ok().filter(|&n| n < 64)?
            }
            Some(_) => return None,
        };
        match kind {
            "cpu" if s == "cpu" => Some(Self::Cpu),
            "cuda" => Some(Self::Cuda(index)),
            "tensorrt" => Some(Self::TensorRt(index)),
            _ => None,
        }
    }

    /// `cpu`, `cuda:N` or `tensorrt:N`.
    pub fn name(&self) -> String {
        match self {
            Self::Cpu => "cpu".into(),
            Self::Cuda(i) => format!("cuda:{i}"),
            Self::TensorRt(i) => format!("tensorrt:{i}"),
        }
    }

    /// Whether this is a GPU (where only onnxruntime runs the graphs).
    pub fn is_gpu(&self) -> bool {
        !matches!(self, Self::Cpu)
    }

    /// Why `precision` cannot run here, if it cannot: on a GPU onnxruntime
    /// runs the graphs, and float16 is r2rgen's own UNet, which runs on the
    /// CPU.
    pub fn refuses(&self, precision: Precision) -> Option<String> {
        (self.is_gpu() && precision == Precision::Float16).then(|| {
            format!(
                "float16 is r2rgen's own UNet, which runs on the CPU; on {} onnxruntime runs \
                 the graphs: use f32 (or a weight-only int8 / int4 graph)",
                self.name()
            )
        })
    }
}

/// The two graphs of a policy, run one frame / one step at a time. All
/// buffers are flat row-major f32 (timestep i64), batch 1.
pub trait Backend: Send {
    /// The backend's name and the runtime it loaded (e.g. `ort (onnxruntime 1.32.0)`).
    fn describe(&self) -> String;
    /// Intra-op threads it was configured with.
    fn threads(&self) -> usize;
    /// Encoder: normalized `points` (N × 3, camera frame) and normalized
    /// `state` (D_state) of ONE frame into `features` (F).
    fn encode(
        &mut self,
        points: &[f32],
        state: &[f32],
        features: &mut [f32],
    ) -> Result<(), PolicyError>;
    /// UNet: `sample` (Tp × D_action) at diffusion `timestep` with
    /// `global_cond` (To × F) into `out` (the prediction, Tp × D_action).
    fn denoise(
        &mut self,
        sample: &[f32],
        timestep: i64,
        global_cond: &[f32],
        out: &mut [f32],
    ) -> Result<(), PolicyError>;
    /// Frees the UNet graph once another implementation runs the steps
    /// (the native float16 UNet keeps only the encoder); [`Self::denoise`]
    /// fails afterwards. The default keeps it.
    fn release_unet(&mut self) {}
}

/// The I/O a graph must have: (name, shape) per input, then the output.
pub(crate) struct GraphIo {
    pub inputs: Vec<(&'static str, Vec<i64>)>,
    pub output: (&'static str, Vec<i64>),
}

/// What `encoder.onnx` must look like for `spec`.
pub(crate) fn encoder_io(spec: &PolicySpec) -> GraphIo {
    GraphIo {
        inputs: vec![
            (
                "point_cloud",
                vec![1, spec.num_points as i64, spec.point_dim as i64],
            ),
            ("agent_pos", vec![1, spec.state_dim as i64]),
        ],
        output: ("features", vec![1, spec.feature_dim as i64]),
    }
}

/// What `unet.onnx` must look like for `spec`.
pub(crate) fn unet_io(spec: &PolicySpec) -> GraphIo {
    GraphIo {
        inputs: vec![
            (
                "sample",
                vec![1, spec.horizon as i64, spec.action_dim as i64],
            ),
            ("timestep", vec![1]),
            (
                "global_cond",
                vec![1, (spec.n_obs_steps * spec.feature_dim) as i64],
            ),
        ],
        output: ("x0", vec![1, spec.horizon as i64, spec.action_dim as i64]),
    }
}

/// Compares a graph's declared `(name, shape)` list with what the spec
/// implies; a dynamic dimension (negative) matches anything.
pub(crate) fn check_io(
    path: &Path,
    kind: &str,
    declared: &[(String, Vec<i64>)],
    wanted: &[(&'static str, Vec<i64>)],
) -> Result<(), PolicyError> {
    for (name, shape) in wanted {
        let Some((_, got)) = declared.iter().find(|(n, _)| n == name) else {
            return Err(PolicyError::Graph {
                path: path.to_path_buf(),
                why: format!(
                    "no {kind} named {name:?} (it has {:?})",
                    declared.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>()
                ),
            });
        };
        let fits = got.len() == shape.len() && got.iter().zip(shape).all(|(g, w)| *g < 0 || g == w);
        if !fits {
            return Err(PolicyError::Graph {
                path: path.to_path_buf(),
                why: format!("{kind} {name:?} has shape {got:?}, policy.json implies {shape:?}"),
            });
        }
    }
    Ok(())
}

/// Copies `src` into `dst` when their lengths agree, else names `what`.
pub(crate) fn copy_checked(
    what: &'static str,
    src: &[f32],
    dst: &mut [f32],
) -> Result<(), PolicyError> {
    check_len(what, src.len(), dst.len())?;
    dst.copy_from_slice(src);
    Ok(())
}

/// Checks a buffer's length before it reaches a backend.
pub(crate) fn check_len(what: &'static str, got: usize, want: usize) -> Result<(), PolicyError> {
    if got != want {
        return Err(PolicyError::Dims {
            what,
            expected: want,
            found: got,
        });
    }
    Ok(())
}
