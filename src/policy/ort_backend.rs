//! The ONNX Runtime backend: the `ort` crate with `load-dynamic`, so the
//! shared library is found at run time, not linked or downloaded at build
//! time. Inputs and outputs are tensors allocated once and bound with an
//! `IoBinding`; a step writes into them in place and runs the binding.

use std::path::{Path, PathBuf};

use ort::memory::Allocator;
use ort::session::{IoBinding, Session, builder::GraphOptimizationLevel};
use ort::value::Tensor;

use super::backend::{Backend, GraphIo, check_io, copy_checked, encoder_io, unet_io};
use super::{Device, PolicyError, PolicySpec};

/// Where [`locate_onnxruntime`] looks, made explicit so it can be tested.
#[derive(Debug, Clone)]
pub struct OrtSearch {
    /// `ORT_DYLIB_PATH` (a file, or a folder holding `libonnxruntime.so*`).
    pub env_path: Option<PathBuf>,
    /// The Python interpreter asked for its `onnxruntime` package (`capi/`).
    pub python: Option<String>,
    /// Standard library folders searched last.
    pub dirs: Vec<PathBuf>,
}

impl OrtSearch {
    /// The search of this process: `ORT_DYLIB_PATH`, then `python3`'s
    /// `onnxruntime` package, then `LD_LIBRARY_PATH` and the usual library folders.
    pub fn from_env() -> Self {
        let mut dirs: Vec<PathBuf> = std::env::var_os("LD_LIBRARY_PATH")
            .map(|v| std::env::split_paths(&v).collect())
            .unwrap_or_default();
        for d in [
            "/usr/local/lib",
            "/usr/lib",
            "/usr/lib/x86_64-linux-gnu",
            "/usr/lib/aarch64-linux-gnu",
            "/opt/onnxruntime/lib",
        ] {
            dirs.push(PathBuf::from(d));
        }
        Self {
            env_path: std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from),
            python: Some("python3".into()),
            dirs,
        }
    }
}

fn library_in(dir: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| {
                n == "libonnxruntime.so"
                    || n.starts_with("libonnxruntime.so.")
                    || n == "libonnxruntime.dylib"
            })
        })
        .collect();
    found.sort();
    found.into_iter().next()
}

/// Finds the onnxruntime shared library, or one error listing where it
/// looked and how to get it.
pub fn locate_onnxruntime(search: &OrtSearch) -> Result<PathBuf, PolicyError> {
    let mut looked = Vec::new();
    if let Some(p) = &search.env_path {
        if p.is_file() {
            return Ok(p.clone());
        }
        if p.is_dir()
            && let Some(f) = library_in(p)
        {
            return Ok(f);
        }
        // an explicit path that is wrong is an error, not a reason to guess
        return Err(PolicyError::OrtLibrary {
            looked: vec![format!("ORT_DYLIB_PATH={} (no such library)", p.display())],
        });
    }
    looked.push("ORT_DYLIB_PATH (unset)".to_string());
    if let Some(py) = &search.python {
        let out = std::process::Command::new(py)
            .args([
                "-c",
                "import onnxruntime, os; print(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi'))",
            ])
            .stderr(std::process::Stdio::null())
            .output();
        match out {
            Ok(o) if o.status.success() => {
                let dir = PathBuf::from(String::from_utf8_lossy(&o.stdout).trim());
                if let Some(f) = library_in(&dir) {
                    return Ok(f);
                }
                looked.push(format!("{py}'s onnxruntime package ({})", dir.display()));
            }
            _ => looked.push(format!("{py}'s onnxruntime package (not installed)")),
        }
    }
    for d in &search.dirs {
        if let Some(f) = library_in(d) {
            return Ok(f);
        }
        looked.push(d.display().to_string());
    }
    Err(PolicyError::OrtLibrary { looked })
}

fn ort_err(path: &Path, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Graph {
        path: path.to_path_buf(),
        why: e.to_string(),
    }
}

fn run_err(e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Runtime {
        backend: "ort",
        why: e.to_string(),
    }
}

/// The process-wide ONNX Runtime state: the environment with its one
/// intra-op thread pool (shared by every session, so the encoder's and the
/// UNet's threads never compete for the cores), the library path and version.
struct OrtEnv {
    env: ort::environment::Environment,
    lib: PathBuf,
    version: String,
    threads: usize,
    spin: bool,
}

/// Why the environment could not be made (kept for every later caller).
enum InitFailure {
    /// No library where it was looked for ([`PolicyError::OrtLibrary`]).
    Missing(Vec<String>),
    /// The library is there but failed ([`PolicyError::Runtime`]).
    Failed(String),
}

static ENV: std::sync::OnceLock<Result<OrtEnv, InitFailure>> = std::sync::OnceLock::new();

/// The environment; the library loads and the pool is made once per
/// process, with the `threads` of the first caller.
fn environment(threads: usize, spin: bool) -> Result<&'static OrtEnv, PolicyError> {
    let r = ENV.get_or_init(|| {
        let lib = locate_onnxruntime(&OrtSearch::from_env()).map_err(|e| match e {
            PolicyError::OrtLibrary { looked } => InitFailure::Missing(looked),
            e => InitFailure::Failed(e.to_string()),
        })?;
        let name = lib.display().to_string();
        let builder = ort::init_from(&lib).map_err(|e| {
            InitFailure::Failed(format!(
                "{name}: {e} (install onnxruntime >= 1.22: pip install onnxruntime)"
            ))
        })?;
        let pool = ort::environment::GlobalThreadPoolOptions::default()
            .with_intra_threads(threads)
            .and_then(|p| p.with_inter_threads(1))
            .and_then(|p| p.with_spin_control(spin))
            .map_err(|e| InitFailure::Failed(format!("{name}: thread pool: {e}")))?;
        let env = builder
            .with_name("r2rgen")
            .with_global_thread_pool(pool)
            .build()
            .map_err(|e| InitFailure::Failed(format!("{name}: {e}")))?;
        let version = lib
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_prefix("libonnxruntime.so."))
            .map(|v| format!("onnxruntime {v}"))
            .unwrap_or_else(|| "onnxruntime".into());
        Ok(OrtEnv {
            env,
            lib,
            version,
            threads,
            spin,
        })
    });
    let env = r.as_ref().map_err(|f| match f {
        InitFailure::Missing(looked) => PolicyError::OrtLibrary {
            looked: looked.clone(),
        },
        InitFailure::Failed(why) => PolicyError::Runtime {
            backend: "ort",
            why: why.clone(),
        },
    })?;
    if env.threads != threads {
        tracing::warn!(
            "ort: the process-wide pool has {} threads; {threads} requested",
            env.threads
        );
    }
    if env.spin != spin {
        tracing::debug!(
            "ort: the process-wide pool's idle threads {} spin; the policy loaded now would have them {}",
            if env.spin { "do" } else { "do not" },
            if spin { "spin" } else { "sleep" }
        );
    }
    Ok(env)
}

/// The CUDA execution provider on device `i`, in float32: TF32 (on by
/// default in onnxruntime on Ampere and later, a 10-bit mantissa in every
/// convolution and matrix product) is off, so `f32` means what it says.
fn cuda(i: i32) -> ort::ep::ExecutionProviderDispatch {
    ort::ep::CUDA::default()
        .with_device_id(i)
        .with_tf32(false)
        .build()
        .error_on_failure()
}

/// The execution providers of `device` (none for the CPU), each made to
/// fail the session rather than fall back to the CPU: a user who asked for
/// a GPU and got the CPU would see a slower policy and no error.
fn providers(
    env: &OrtEnv,
    device: Device,
) -> Result<Vec<ort::ep::ExecutionProviderDispatch>, PolicyError> {
    use ort::ep::ExecutionProvider;
    let missing = |name: &str| PolicyError::Device {
        device: device.name(),
        why: format!(
            "{} has no {name} (a CPU build of onnxruntime); install the GPU build \
             (`pip install onnxruntime-gpu`, which r2rgen finds like the CPU one) or point \
             ORT_DYLIB_PATH at its libonnxruntime.so",
            env.lib.display()
        ),
    };
    let available = |ok: ort::Result<bool>, name: &str| match ok {
        Ok(true) => Ok(()),
        Ok(false) => Err(missing(name)),
        Err(e) => Err(PolicyError::Device {
            device: device.name(),
            why: format!("{}: asking for {name}: {e}", env.lib.display()),
        }),
    };
    match device {
        Device::Cpu => Ok(Vec::new()),
        Device::Cuda(i) => {
            available(ort::ep::CUDA::is_available(), ort::ep::CUDA::NAME)?;
            Ok(vec![cuda(i)])
        }
        Device::TensorRt(i) => {
            available(ort::ep::TensorRT::is_available(), ort::ep::TensorRT::NAME)?;
            available(ort::ep::CUDA::is_available(), ort::ep::CUDA::NAME)?;
            Ok(vec![
                ort::ep::TensorRT::default()
                    .with_device_id(i)
                    .build()
                    .error_on_failure(),
                cuda(i),
            ])
        }
    }
}

fn session(
    path: &Path,
    threads: usize,
    spin: bool,
    device: Device,
) -> Result<Session, PolicyError> {
    let env = environment(threads, spin)?;
    if !path.is_file() {
        return Err(PolicyError::Missing {
            path: path.to_path_buf(),
        });
    }
    let eps = providers(env, device)?;
    let builder = Session::builder(&env.env)
        .map_err(|e| ort_err(path, e))?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(|e| ort_err(path, e))?;
    let gpu_failed = |e: &dyn std::fmt::Display| PolicyError::Device {
        device: device.name(),
        why: format!(
            "{}: the execution provider did not start ({e}); is there an NVIDIA GPU with its \
             driver, and the CUDA and cuDNN libraries onnxruntime-gpu needs?",
            path.display()
        ),
    };
    let mut builder = if eps.is_empty() {
        builder
    } else {
        builder
            .with_execution_providers(eps)
            .map_err(|e| gpu_failed(&e))?
    };
    // on a GPU the provider starts (and may fail) with the session
    builder.commit_from_file(path).map_err(|e| {
        if device.is_gpu() {
            gpu_failed(&e)
        } else {
            ort_err(path, e)
        }
    })
}

fn declared(s: &Session, outputs: bool) -> Vec<(String, Vec<i64>)> {
    let list = if outputs { s.outputs() } else { s.inputs() };
    list.iter()
        .map(|o| {
            (
                o.name().to_string(),
                o.dtype()
                    .tensor_shape()
                    .map(|s| s.to_vec())
                    .unwrap_or_default(),
            )
        })
        .collect()
}

fn check(path: &Path, s: &Session, io: &GraphIo) -> Result<(), PolicyError> {
    check_io(path, "input", &declared(s, false), &io.inputs)?;
    check_io(
        path,
        "output",
        &declared(s, true),
        std::slice::from_ref(&io.output),
    )
}

/// The UNet graph's session with its bound tensors.
struct OrtUnet {
    session: Session,
    bind: IoBinding,
    sample: Tensor<f32>,
    timestep: Tensor<i64>,
    cond: Tensor<f32>,
    x0: Tensor<f32>,
}

/// The ONNX Runtime backend (see the module docs).
pub struct OrtBackend {
    encoder: Session,
    enc_bind: IoBinding,
    points: Tensor<f32>,
    state: Tensor<f32>,
    features: Tensor<f32>,
    /// `None` after [`Backend::release_unet`].
    unet: Option<OrtUnet>,
    threads: usize,
    library: String,
    device: Device,
}

impl OrtBackend {
    /// Loads `dir`'s graphs with `threads` intra-op threads and checks
    /// their inputs and outputs against `spec`.
    pub fn load(dir: &Path, spec: &PolicySpec, threads: usize) -> Result<Self, PolicyError> {
        Self::load_with(dir, spec, threads, true)
    }

    /// [`Self::load`], choosing whether the process-wide pool's idle
    /// threads spin (`spin`): fastest when onnxruntime runs every UNet
    /// step (21.9 against 17.6 ms per default-size step here without it),
    /// but when the native UNet runs the steps, spinning threads left by
    /// the encoder take its cores (a float16 prediction 134 against 106
    /// ms). The first load in a process sets it.
    pub fn load_with(
        dir: &Path,
        spec: &PolicySpec,
        threads: usize,
        spin: bool,
    ) -> Result<Self, PolicyError> {
        Self::load_on(dir, spec, threads, spin, Device::Cpu)
    }

    /// [`Self::load_with`] on `device`: on a GPU both graphs run in
    /// onnxruntime's CUDA (or TensorRT) execution provider, with the
    /// inputs and outputs in host memory (onnxruntime copies them across
    /// each run). A library without the provider, or a provider that does
    /// not start, is [`PolicyError::Device`], never a silent CPU run.
    pub fn load_on(
        dir: &Path,
        spec: &PolicySpec,
        threads: usize,
        spin: bool,
        device: Device,
    ) -> Result<Self, PolicyError> {
        let enc_path = dir.join(&spec.encoder);
        let unet_path = dir.join(&spec.unet);
        let encoder = session(&enc_path, threads, spin, device)?;
        let session_u = session(&unet_path, threads, spin, device)?;
        let (eio, uio) = (encoder_io(spec), unet_io(spec));
        check(&enc_path, &encoder, &eio)?;
        check(&unet_path, &session_u, &uio)?;
        let alloc = Allocator::default();
        let f32t = |shape: &[i64]| Tensor::<f32>::new(&alloc, shape.to_vec()).map_err(run_err);
        let points = f32t(&eio.inputs[0].1)?;
        let state = f32t(&eio.inputs[1].1)?;
        let features = f32t(&eio.output.1)?;
        let mut unet = OrtUnet {
            bind: session_u.create_binding().map_err(run_err)?,
            session: session_u,
            sample: f32t(&uio.inputs[0].1)?,
            timestep: Tensor::<i64>::new(&alloc, vec![1_i64]).map_err(run_err)?,
            cond: f32t(&uio.inputs[2].1)?,
            x0: f32t(&uio.output.1)?,
        };
        unet.bind
            .bind_input("sample", &unet.sample)
            .map_err(run_err)?;
        unet.bind
            .bind_input("timestep", &unet.timestep)
            .map_err(run_err)?;
        unet.bind
            .bind_input("global_cond", &unet.cond)
            .map_err(run_err)?;
        unet.bind.bind_output("x0", &mut unet.x0).map_err(run_err)?;
        let mut enc_bind = encoder.create_binding().map_err(run_err)?;
        enc_bind
            .bind_input("point_cloud", &points)
            .map_err(run_err)?;
        enc_bind.bind_input("agent_pos", &state).map_err(run_err)?;
        let mut me = Self {
            encoder,
            enc_bind,
            points,
            state,
            features,
            unet: Some(unet),
            threads,
            library: String::new(),
            device,
        };
        me.enc_bind
            .bind_output("features", &mut me.features)
            .map_err(run_err)?;
        let env = environment(threads, spin)?;
        me.library = format!("{} from {}", env.version, env.lib.display());
        me.threads = env.threads;
        Ok(me)
    }
}

impl Backend for OrtBackend {
    fn describe(&self) -> String {
        match self.device {
            Device::Cpu => format!("ort ({})", self.library),
            d => format!("ort ({}, on {})", self.library, d.name()),
        }
    }

    fn threads(&self) -> usize {
        self.threads
    }

    fn encode(
        &mut self,
        points: &[f32],
        state: &[f32],
        features: &mut [f32],
    ) -> Result<(), PolicyError> {
        copy_checked("encoder points", points, self.points.extract_tensor_mut().1)?;
        copy_checked("encoder state", state, self.state.extract_tensor_mut().1)?;
        self.encoder.run_binding(&self.enc_bind).map_err(run_err)?;
        copy_checked(
            "encoder features",
            self.features.extract_tensor().1,
            features,
        )
    }

    fn denoise(
        &mut self,
        sample: &[f32],
        timestep: i64,
        global_cond: &[f32],
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        let u = self
            .unet
            .as_mut()
            .ok_or_else(|| run_err("the UNet session was released"))?;
        copy_checked("unet sample", sample, u.sample.extract_tensor_mut().1)?;
        u.timestep.extract_tensor_mut().1[0] = timestep;
        copy_checked(
            "unet global_cond",
            global_cond,
            u.cond.extract_tensor_mut().1,
        )?;
        u.session.run_binding(&u.bind).map_err(run_err)?;
        copy_checked("unet output", u.x0.extract_tensor().1, out)
    }

    fn release_unet(&mut self) {
        self.unet = None;
    }
}
