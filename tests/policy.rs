//! iDP3 inference against the committed fixtures (`models/tiny_*`, written
//! by `tools/idp3_export.py --tiny RIG`): PyTorch's full prediction for
//! stored inputs and noise, the cached-encoder history, and the errors.
//!
//! The ort tests need the onnxruntime shared library (`pip install
//! onnxruntime`); without it they skip and say so, unless
//! `R2RGEN_REQUIRE_ORT=1` (CI sets it) turns the skip into a failure.

use std::path::{Path, PathBuf};

use glam::Vec3;
use r2rgen::policy::{
    Backend, BackendKind, Device, LoadOptions, OrtSearch, Policy, PolicyError, PolicySpec,
    Precision, locate_onnxruntime,
};

#[derive(serde::Deserialize)]
struct Reference {
    sampler: String,
    points: Vec<f32>,
    state: Vec<f32>,
    noise: Vec<f32>,
    features: Vec<f32>,
    after_each_step: Vec<Vec<f32>>,
    action_pred: Vec<f32>,
    action: Vec<f32>,
}

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models")
        .join(name)
}

fn reference(dir: &Path) -> Reference {
    let text = std::fs::read_to_string(dir.join("reference.json")).expect("reference.json");
    serde_json::from_str(&text).expect("reference parses")
}

fn frames(r: &Reference, spec: &PolicySpec) -> (Vec<Vec<Vec3>>, Vec<Vec<f32>>) {
    let n = spec.num_points;
    let pts = r
        .points
        .chunks(n * 3)
        .map(|f| f.chunks(3).map(|p| Vec3::new(p[0], p[1], p[2])).collect())
        .collect();
    let st = r.state.chunks(spec.state_dim).map(|s| s.to_vec()).collect();
    (pts, st)
}

/// Loads a fixture with `backend`, or `None` (after saying why) when the
/// runtime is unavailable and CI did not require it.
fn load(name: &str, backend: BackendKind) -> Option<Policy> {
    load_with(name, backend, Precision::Float32)
}

fn load_with(name: &str, backend: BackendKind, precision: Precision) -> Option<Policy> {
    let opts = LoadOptions {
        backend,
        threads: 2,
        precision,
        ..LoadOptions::default()
    };
    match Policy::load(&fixture(name), opts) {
        Ok(p) => Some(p),
        Err(e @ (PolicyError::OrtLibrary { .. } | PolicyError::Runtime { .. }))
            if std::env::var("R2RGEN_REQUIRE_ORT").as_deref() != Ok("1") =>
        {
            eprintln!("SKIPPED: {} backend unavailable: {e}", backend.name());
            None
        }
        Err(e) => panic!("{name}: {e}"),
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(
            0.0,
            |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) },
        )
}

fn golden(name: &str, backend: BackendKind) {
    let Some(policy) = load(name, backend) else {
        return;
    };
    golden_of(name, policy);
}

/// The fixture's full prediction against PyTorch's, from `policy`.
fn golden_of(name: &str, mut policy: Policy) {
    let dir = fixture(name);
    let r = reference(&dir);
    let spec = policy.spec().clone();
    let (pts, st) = frames(&r, &spec);
    let p: Vec<&[Vec3]> = pts.iter().map(|v| v.as_slice()).collect();
    let s: Vec<&[f32]> = st.iter().map(|v| v.as_slice()).collect();
    let mut chunk = vec![0.0; spec.n_action_steps * spec.action_dim];
    policy.predict_window(&p, &s, &r.noise, &mut chunk).unwrap();
    let df = max_abs_diff(policy.global_cond(), &r.features);
    let dp = max_abs_diff(policy.action_pred(), &r.action_pred);
    let da = max_abs_diff(&chunk, &r.action);
    eprintln!(
        "{name} ({}; reference sampler: {}): features {df:.2e}, prediction {dp:.2e}, chunk {da:.2e}",
        policy.backend().describe(),
        r.sampler
    );
    assert!(df < 1e-4, "{name}: encoder features differ by {df}");
    assert!(
        dp < 1e-4,
        "{name}: full prediction differs from PyTorch by {dp}"
    );
    assert!(
        da < 1e-4,
        "{name}: action chunk differs from PyTorch by {da}"
    );
    assert_eq!(r.after_each_step.len(), spec.scheduler.num_inference_steps);
    // the chunk is the unnormalized prediction from To - 1
    let start = (spec.n_obs_steps - 1) * spec.action_dim;
    assert_eq!(
        &policy.action_pred()[start..start + chunk.len()],
        &chunk[..]
    );
}

#[test]
fn device_names_parse_and_nothing_else_does() {
    for (s, d) in [
        ("cpu", Device::Cpu),
        ("cuda", Device::Cuda(0)),
        ("cuda:0", Device::Cuda(0)),
        ("cuda:3", Device::Cuda(3)),
        ("cuda:63", Device::Cuda(63)),
        ("tensorrt", Device::TensorRt(0)),
        ("tensorrt:1", Device::TensorRt(1)),
    ] {
        assert_eq!(Device::parse(s), Some(d), "{s}");
        assert_eq!(Device::parse(&d.name()), Some(d), "{}", d.name());
        assert_eq!(d.is_gpu(), s != "cpu", "{s}");
    }
    assert_eq!(Device::Cuda(2).name(), "cuda:2");
    assert_eq!(Device::TensorRt(0).name(), "tensorrt:0");
    for bad in [
        "",
        "gpu",
        "CUDA",
        "cpu:0",
        "cuda:",
        "cuda:-1",
        "cuda:+1",
        "cuda: 1",
        "cuda:64",
        "cuda:1:2",
        "cuda:x",
        "tensorrt:",
        "rocm",
        "cuda0",
    ] {
        assert_eq!(Device::parse(bad), None, "{bad:?} accepted");
    }
}

/// Whether the onnxruntime library r2rgen loads has the CUDA provider, as
/// Python's `onnxruntime` package (the same library when `ORT_DYLIB_PATH` is
/// unset) reports it; `None` when that cannot be told.
fn python_onnxruntime_has_cuda() -> Option<bool> {
    if std::env::var_os("ORT_DYLIB_PATH").is_some() {
        return None;
    }
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import onnxruntime; print('CUDAExecutionProvider' in onnxruntime.get_available_providers())",
        ])
        .output()
        .ok()?;
    match String::from_utf8_lossy(&out.stdout).trim() {
        "True" => Some(true),
        "False" => Some(false),
        _ => None,
    }
}

/// On a GPU (`--device cuda`) onnxruntime runs both graphs, in float32: the
/// full prediction is PyTorch's as on the CPU. Where onnxruntime is a CPU
/// build, or the GPU does not start, the load is one error naming the
/// device and what to install, never a silent CPU run; the test then says
/// it skipped, unless `R2RGEN_REQUIRE_CUDA=1` (set on a GPU machine) makes
/// that a failure.
#[test]
fn a_gpu_device_gives_pytorchs_prediction_or_one_clear_error() {
    let gpu = |backend, precision| LoadOptions {
        backend,
        threads: 1,
        precision,
        device: Device::Cuda(0),
    };
    let dir = fixture("tiny_ur5e");
    // the native float16 UNet runs on the CPU: refused before anything loads
    match Policy::load(&dir, gpu(BackendKind::Ort, Precision::Float16)) {
        Err(PolicyError::Invalid {
            name: "precision",
            why,
        }) => assert!(why.contains("f32") && why.contains("cuda:0"), "{why}"),
        Err(e) => panic!("float16 on cuda: {e}"),
        Ok(_) => panic!("float16 on cuda loaded"),
    }
    match Policy::load(&dir, gpu(BackendKind::Tract, Precision::Float32)) {
        Err(PolicyError::Invalid {
            name: "device",
            why,
        }) => {
            assert!(why.contains("ort"), "{why}")
        }
        Err(e) => panic!("tract on cuda: {e}"),
        Ok(_) => panic!("tract on cuda loaded"),
    }
    let require = std::env::var("R2RGEN_REQUIRE_CUDA").as_deref() == Ok("1");
    let has_cuda = python_onnxruntime_has_cuda();
    for name in ["tiny_ur5e", "tiny_dual_piper"] {
        match Policy::load(&fixture(name), gpu(BackendKind::Ort, Precision::Float32)) {
            Ok(p) => {
                // a library without the provider must not have loaded (a CPU run)
                assert_ne!(
                    has_cuda,
                    Some(false),
                    "{name} loaded on cuda:0 from a CPU build"
                );
                let d = p.backend().describe();
                assert!(d.contains("on cuda:0"), "{d}");
                golden_of(name, p);
            }
            Err(e @ PolicyError::OrtLibrary { .. })
                if std::env::var("R2RGEN_REQUIRE_ORT").as_deref() != Ok("1") =>
            {
                eprintln!("SKIPPED: no onnxruntime library: {e}");
                return;
            }
            Err(PolicyError::Device { device, why }) if !require => {
                assert_eq!(device, "cuda:0");
                if has_cuda == Some(false) {
                    assert!(why.contains("has no CUDAExecutionProvider"), "{why}");
                }
                // a CPU build says what to install; a GPU build that does not start says why
                assert!(
                    why.contains("pip install onnxruntime-gpu") || why.contains("did not start"),
                    "{why}"
                );
                eprintln!(
                    "SKIPPED: {name} on cuda:0 (no GPU here; R2RGEN_REQUIRE_CUDA=1 makes this a failure): {why}"
                );
            }
            Err(e) => panic!("{name} on cuda:0: {e}"),
        }
    }
}

#[test]
fn ort_full_prediction_matches_pytorch_on_the_ur5e_fixture() {
    golden("tiny_ur5e", BackendKind::Ort);
}

#[test]
fn ort_full_prediction_matches_pytorch_on_the_dual_piper_fixture() {
    golden("tiny_dual_piper", BackendKind::Ort);
}

/// The weight-only int8 UNet (float32 activations, `MatMulNBits`): its
/// error against PyTorch is the one `tools/weight_quantize.py` measured, on
/// every CPU. The bound does not depend on the CPU the tool ran on, because
/// nothing is quantized per run: the only CPU-dependent part is float32
/// rounding (the float graph's own error, ~1e-6). The graph it replaced
/// (onnxruntime's dynamic quantization) failed this test on AVX2 CPUs without
/// VNNI (0.455 against the 0.024 measured where it was made).
#[test]
fn the_int8_unet_stays_within_the_error_the_export_measured() {
    for name in ["tiny_ur5e", "tiny_dual_piper"] {
        let Some(mut policy) = load_with(name, BackendKind::Ort, Precision::Int8) else {
            return;
        };
        let Some(mut exact) = load(name, BackendKind::Ort) else {
            return;
        };
        let r = reference(&fixture(name));
        let spec = policy.spec().clone();
        assert_eq!(spec.unet, "unet_int8.onnx");
        let reduced = PolicySpec::load(&fixture(name)).unwrap().reduced["int8"].clone();
        assert_eq!(reduced.bits, Some(8), "{name}: a weight-only 8-bit graph");
        let measured = reduced
            .max_abs_error
            .expect("the quantization tool measured the int8 error");
        let (pts, st) = frames(&r, &spec);
        let p: Vec<&[Vec3]> = pts.iter().map(|v| v.as_slice()).collect();
        let s: Vec<&[f32]> = st.iter().map(|v| v.as_slice()).collect();
        let mut chunk = vec![0.0; spec.n_action_steps * spec.action_dim];
        policy.predict_window(&p, &s, &r.noise, &mut chunk).unwrap();
        let d = max_abs_diff(policy.action_pred(), &r.action_pred);
        exact.predict_window(&p, &s, &r.noise, &mut chunk).unwrap();
        let d32 = max_abs_diff(exact.action_pred(), &r.action_pred);
        eprintln!(
            "{name} int8: full prediction {d:.3e} from PyTorch (tool measured {measured:.3e}; float32 {d32:.2e})"
        );
        // the same graph through the same runtime: the tool's figure, up to
        // the float32 graph's own rounding
        assert!(
            (d as f64 - measured).abs() <= 0.05 * measured + 10.0 * d32 as f64 + 1e-5,
            "{name}: int8 error {d} vs measured {measured}"
        );
        // and it is a quantized graph, not the float one under another name
        assert!(
            d > 100.0 * d32.max(1e-6),
            "{name}: int8 prediction suspiciously exact ({d})"
        );
    }
}

#[test]
fn reduced_precision_needs_its_graph_and_refuses_quantized_activations() {
    let opts = |precision| LoadOptions {
        backend: BackendKind::Ort,
        threads: 1,
        precision,
        ..LoadOptions::default()
    };
    // a model without reduced graphs says which key and how to make it
    let d = copy_fixture("tiny_ur5e");
    edit_spec(d.path(), |v| {
        v.as_object_mut().unwrap().remove("reduced");
    });
    for (p, key, bits) in [
        (Precision::Int8, "reduced.int8", "--bits 8"),
        (Precision::Int4, "reduced.int4", "--bits 4"),
    ] {
        let e = Policy::load(d.path(), opts(p)).err().unwrap().to_string();
        assert!(e.contains(key) && e.contains(bits), "{e}");
    }
    // a graph that quantizes activations per run (onnxruntime's
    // quantize_dynamic: DynamicQuantizeLinear + MatMulInteger) is refused
    // before it is loaded, naming the file and the fix
    for op in ["DynamicQuantizeLinear", "MatMulInteger", "ConvInteger"] {
        let d = copy_fixture("tiny_ur5e");
        let mut g = std::fs::read(fixture("tiny_ur5e").join("unet.onnx")).unwrap();
        g.extend_from_slice(op.as_bytes());
        std::fs::write(d.path().join("unet_dyn.onnx"), g).unwrap();
        edit_spec(d.path(), |v| {
            v["reduced"] = serde_json::json!({"int8": {"unet": "unet_dyn.onnx"}});
        });
        let e = Policy::load(d.path(), opts(Precision::Int8))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("unet_dyn.onnx") && e.contains(op) && e.contains("weight_quantize.py"),
            "{e}"
        );
        // the float32 graph of the same directory still loads (or skips without the runtime)
        match Policy::load(d.path(), opts(Precision::Float32)) {
            Ok(_) | Err(PolicyError::OrtLibrary { .. } | PolicyError::Runtime { .. }) => {}
            Err(e) => panic!("float32 refused: {e}"),
        }
    }
    assert_eq!(Precision::parse("int4"), Some(Precision::Int4));
    assert_eq!(Precision::parse("int8"), Some(Precision::Int8));
    assert_eq!(Precision::parse("f32"), Some(Precision::Float32));
    assert_eq!(Precision::parse("fp16"), None);
}

#[cfg(feature = "tract")]
#[test]
fn tract_full_prediction_matches_pytorch_on_both_fixtures() {
    golden("tiny_ur5e", BackendKind::Tract);
    golden("tiny_dual_piper", BackendKind::Tract);
}

#[test]
fn the_cached_history_gives_the_chunk_of_recomputing_both_frames() {
    let Some(mut policy) = load("tiny_ur5e", BackendKind::Ort) else {
        return;
    };
    let r = reference(&fixture("tiny_ur5e"));
    let spec = policy.spec().clone();
    assert_eq!(spec.n_obs_steps, 2, "the fixture is To = 2");
    let (pts, st) = frames(&r, &spec);
    let n = spec.n_action_steps * spec.action_dim;
    let (mut window, mut cached, mut third) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    policy
        .predict_window(
            &[&pts[0], &pts[1]],
            &[&st[0], &st[1]],
            &r.noise,
            &mut window,
        )
        .unwrap();
    // a fresh episode: frame 1 alone fills the history with itself
    policy.reset();
    policy.push_points(&pts[1], &st[1]).unwrap();
    assert_eq!(policy.history_len(), 1);
    let f = spec.feature_dim;
    assert_eq!(policy.global_cond()[..f], policy.global_cond()[f..]);
    // then frames 0 and 1 pushed one by one: each encoded once
    policy.reset();
    policy.push_points(&pts[0], &st[0]).unwrap();
    policy.push_points(&pts[1], &st[1]).unwrap();
    policy.predict(&r.noise, &mut cached).unwrap();
    assert_eq!(
        window, cached,
        "cached features must give the recomputed chunk"
    );
    assert!(max_abs_diff(&cached, &r.action) < 1e-4);
    // a third frame shifts the oldest out: the window is now (1, 0)
    policy.push_points(&pts[0], &st[0]).unwrap();
    policy.predict(&r.noise, &mut third).unwrap();
    let mut swapped = vec![0.0; n];
    policy
        .predict_window(
            &[&pts[1], &pts[0]],
            &[&st[1], &st[0]],
            &r.noise,
            &mut swapped,
        )
        .unwrap();
    assert_eq!(third, swapped);
    assert_ne!(third, cached, "the order of the history matters");
}

/// A stand-in network: features and x0 are fixed functions of the inputs.
struct Stub {
    spec: PolicySpec,
}

impl Backend for Stub {
    fn describe(&self) -> String {
        "stub".into()
    }
    fn threads(&self) -> usize {
        1
    }
    fn encode(
        &mut self,
        points: &[f32],
        state: &[f32],
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        let s: f32 = points.iter().sum::<f32>() / points.len() as f32 + state.iter().sum::<f32>();
        out.iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = s + i as f32 * 1e-3);
        Ok(())
    }
    fn denoise(
        &mut self,
        x: &[f32],
        t: i64,
        c: &[f32],
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        assert_eq!(c.len(), self.spec.n_obs_steps * self.spec.feature_dim);
        for (o, v) in out.iter_mut().zip(x) {
            *o = 1.5 * (t as f32 / 50.0 + 0.2) * v.tanh() + 0.01 * c[0];
        }
        Ok(())
    }
}

fn stub_policy() -> Policy {
    let dir = fixture("tiny_ur5e");
    let spec = PolicySpec::load(&dir).unwrap();
    Policy::with_backend(spec.clone(), &dir, Box::new(Stub { spec }))
}

#[test]
fn non_finite_inputs_are_refused_not_propagated() {
    let mut p = stub_policy();
    let spec = p.spec().clone();
    let mut pts = vec![Vec3::new(0.1, 0.0, 0.8); spec.num_points];
    let state = vec![0.3; spec.state_dim];
    pts[17].y = f32::NAN;
    let e = p.push_points(&pts, &state).unwrap_err();
    assert!(
        matches!(
            e,
            PolicyError::NonFinite {
                what: "points",
                index: 52
            }
        ),
        "{e}"
    );
    assert_eq!(
        p.history_len(),
        0,
        "a refused frame must not enter the history"
    );
    pts[17].y = 0.0;
    let mut bad_state = state.clone();
    bad_state[2] = f32::INFINITY;
    assert!(matches!(
        p.push_points(&pts, &bad_state).unwrap_err(),
        PolicyError::NonFinite {
            what: "state",
            index: 2
        }
    ));
    p.push_points(&pts, &state).unwrap();
    let mut noise = Vec::new();
    p.noise(7, &mut noise);
    noise[3] = f32::NAN;
    let mut chunk = vec![0.0; spec.n_action_steps * spec.action_dim];
    assert!(matches!(
        p.predict(&noise, &mut chunk).unwrap_err(),
        PolicyError::NonFinite {
            what: "noise",
            index: 3
        }
    ));
    // wrong sizes are named, not truncated
    let e = p.push_points(&pts[1..], &state).unwrap_err();
    assert!(
        e.to_string().contains("points: 4095 values, expected 4096"),
        "{e}"
    );
}

#[test]
fn the_sampler_inside_the_policy_is_the_reference_ddim() {
    // x0 = stub(x, t) (saturating early, not at the end); the policy's sample after all steps, unnormalized, must
    // equal an independent f64 evaluation of DDIM with eps from the
    // unclipped x0 (clipping first gives a different answer).
    let mut p = stub_policy();
    let spec = p.spec().clone();
    let pts = vec![Vec3::new(0.0, 0.1, 0.9); spec.num_points];
    p.push_points(&pts, &vec![0.4; spec.state_dim]).unwrap();
    let c0 = p.global_cond()[0] as f64;
    let mut noise = Vec::new();
    p.noise(3, &mut noise);
    let mut chunk = vec![0.0; spec.n_action_steps * spec.action_dim];
    p.predict(&noise, &mut chunk).unwrap();
    let acp = &spec.scheduler.alphas_cumprod;
    let ratio = spec.scheduler.num_train_timesteps / spec.scheduler.num_inference_steps;
    let run = |clip_first: bool| -> Vec<f64> {
        let mut x: Vec<f64> = noise.iter().map(|v| *v as f64).collect();
        for &t in &spec.scheduler.timesteps {
            let a = acp[t];
            let ap = if t >= ratio { acp[t - ratio] } else { 1.0 };
            for v in x.iter_mut() {
                let xf = *v as f32;
                let x0 = (1.5 * (t as f32 / 50.0 + 0.2) * xf.tanh() + 0.01 * c0 as f32) as f64;
                let x0c = x0.clamp(-1.0, 1.0);
                let eps =
                    (xf as f64 - a.sqrt() * if clip_first { x0c } else { x0 }) / (1.0 - a).sqrt();
                *v = ((ap.sqrt() * x0c + (1.0 - ap).sqrt() * eps) as f32) as f64;
            }
        }
        let n = &spec.normalizer.action;
        x.iter()
            .enumerate()
            .map(|(i, v)| {
                let d = i % spec.action_dim;
                ((*v as f32 - n.offset[d]) / n.scale[d]) as f64
            })
            .collect()
    };
    let right = run(false);
    let wrong = run(true);
    let got: Vec<f64> = p.action_pred().iter().map(|v| *v as f64).collect();
    let err = |r: &[f64]| {
        r.iter()
            .zip(&got)
            .map(|(a, b)| (a - b).abs())
            .fold(
                0.0,
                |m, d| if d.is_nan() { f64::INFINITY } else { m.max(d) },
            )
    };
    assert!(
        err(&right) < 1e-5,
        "policy DDIM differs from the reference by {}",
        err(&right)
    );
    assert!(
        err(&wrong) > 1e-3,
        "clip-first must be distinguishable ({})",
        err(&wrong)
    );
}

fn copy_fixture(name: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for f in ["policy.json", "encoder.onnx", "unet.onnx"] {
        std::fs::copy(fixture(name).join(f), dir.path().join(f)).unwrap();
    }
    dir
}

fn edit_spec(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("policy.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn broken_model_directories_are_named_errors() {
    let opts = LoadOptions {
        backend: BackendKind::Ort,
        threads: 1,
        precision: Precision::Float32,
        ..LoadOptions::default()
    };
    // a missing graph
    let d = copy_fixture("tiny_ur5e");
    std::fs::remove_file(d.path().join("unet.onnx")).unwrap();
    let e = Policy::load(d.path(), opts).err().unwrap();
    assert!(matches!(e, PolicyError::Missing { .. }), "{e}");
    assert!(e.to_string().contains("unet.onnx"), "{e}");
    // no policy.json
    let e = Policy::load(&d.path().join("nowhere"), opts).err().unwrap();
    assert!(e.to_string().contains("policy.json"), "{e}");
    // a normalizer that does not fit the state
    let d = copy_fixture("tiny_ur5e");
    edit_spec(d.path(), |v| {
        v["normalizer"]["agent_pos"]["scale"]
            .as_array_mut()
            .unwrap()
            .pop();
    });
    let e = Policy::load(d.path(), opts).err().unwrap();
    assert!(e.to_string().contains("field normalizer.agent_pos"), "{e}");
    // timesteps that are not DDIM's
    let d = copy_fixture("tiny_ur5e");
    edit_spec(d.path(), |v| v["scheduler"]["timesteps"][0] = 44.into());
    let e = Policy::load(d.path(), opts).err().unwrap();
    assert!(e.to_string().contains("field scheduler.timesteps"), "{e}");
    // unknown format
    let d = copy_fixture("tiny_ur5e");
    edit_spec(d.path(), |v| v["format"] = "something-else".into());
    assert!(
        Policy::load(d.path(), opts)
            .err()
            .unwrap()
            .to_string()
            .contains("field format")
    );
}

#[test]
fn dims_in_policy_json_that_disagree_with_the_graphs_are_refused() {
    let d = copy_fixture("tiny_ur5e");
    edit_spec(d.path(), |v| v["feature_dim"] = 100.into());
    let opts = LoadOptions {
        backend: BackendKind::Ort,
        threads: 1,
        precision: Precision::Float32,
        ..LoadOptions::default()
    };
    match Policy::load(d.path(), opts) {
        Err(PolicyError::Graph { path, why }) => {
            assert!(path.ends_with("encoder.onnx"), "{}", path.display());
            assert!(
                why.contains("features") && why.contains("[1, 100]"),
                "{why}"
            );
        }
        Err(e @ (PolicyError::OrtLibrary { .. } | PolicyError::Runtime { .. }))
            if std::env::var("R2RGEN_REQUIRE_ORT").as_deref() != Ok("1") =>
        {
            eprintln!("SKIPPED: ort unavailable: {e}");
        }
        other => panic!("expected a graph mismatch, got {:?}", other.err()),
    }
}

#[test]
fn a_missing_onnxruntime_library_is_one_clear_error() {
    let empty = tempfile::tempdir().unwrap();
    let e = locate_onnxruntime(&OrtSearch {
        env_path: None,
        python: Some("r2rgen-no-such-python".into()),
        dirs: vec![empty.path().to_path_buf()],
    })
    .unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, PolicyError::OrtLibrary { .. }));
    assert!(
        msg.contains("pip install onnxruntime") && msg.contains("ORT_DYLIB_PATH"),
        "{msg}"
    );
    assert!(msg.contains(&empty.path().display().to_string()), "{msg}");
    // an explicit ORT_DYLIB_PATH that is wrong is reported as such
    let e = locate_onnxruntime(&OrtSearch {
        env_path: Some(empty.path().join("libonnxruntime.so.1.99")),
        python: None,
        dirs: vec![],
    })
    .unwrap_err();
    assert!(e.to_string().contains("ORT_DYLIB_PATH="), "{e}");
    // a folder holding the library is accepted
    std::fs::write(empty.path().join("libonnxruntime.so.1.22.0"), b"").unwrap();
    let found = locate_onnxruntime(&OrtSearch {
        env_path: None,
        python: None,
        dirs: vec![empty.path().to_path_buf()],
    })
    .unwrap();
    assert!(found.ends_with("libonnxruntime.so.1.22.0"));
}

/// The official iDP3 workspace stores identity normalizers with shape (1,):
/// one scale and one offset, broadcast over the input as PyTorch does.
#[test]
fn a_length_one_normalizer_is_broadcast_over_its_input() {
    let d = copy_fixture("tiny_ur5e");
    edit_spec(d.path(), |v| {
        v["normalizer"]["point_cloud"] = serde_json::json!({"scale": [1.0], "offset": [0.0]});
        v["normalizer"]["agent_pos"] = serde_json::json!({"scale": [2.0], "offset": [-0.5]});
    });
    let spec = PolicySpec::load(d.path()).unwrap();
    assert_eq!(spec.normalizer.point_cloud.scale, vec![1.0; 3]);
    assert_eq!(spec.normalizer.point_cloud.offset, vec![0.0; 3]);
    assert_eq!(spec.normalizer.agent_pos.scale, vec![2.0; 7]);
    assert_eq!(spec.normalizer.agent_pos.offset, vec![-0.5; 7]);
    let (_, state, _) = spec.normalizers();
    let mut x = vec![1.0f32; 7];
    state.normalize("agent_pos", &mut x).unwrap();
    assert_eq!(x, vec![1.5; 7], "n = x * 2 - 0.5 on every dimension");
    // two values for a 7-D input are still refused
    edit_spec(d.path(), |v| {
        v["normalizer"]["agent_pos"] =
            serde_json::json!({"scale": [2.0, 1.0], "offset": [0.0, 0.0]});
    });
    let e = PolicySpec::load(d.path()).unwrap_err().to_string();
    assert!(
        e.contains("field normalizer.agent_pos") && e.contains("2 scales"),
        "{e}"
    );
    // one scale with seven offsets (or the reverse) is a broken file, not a
    // broadcast: refused, the given values never overwritten
    for (scale, offset) in [(vec![2.0], vec![0.0; 7]), (vec![2.0; 7], vec![0.5])] {
        edit_spec(d.path(), |v| {
            v["normalizer"]["agent_pos"] = serde_json::json!({"scale": scale, "offset": offset});
        });
        let e = PolicySpec::load(d.path()).unwrap_err().to_string();
        assert!(e.contains("field normalizer.agent_pos"), "{e}");
    }
}

/// `scheduler.sample_direction` in policy.json picks the DDIM variant a
/// checkpoint was validated with (diffusers 0.11.1 or >= 0.12).
#[test]
fn the_sample_direction_of_policy_json_reaches_the_sampler() {
    use r2rgen::policy::SampleDirection;
    let d = copy_fixture("tiny_ur5e");
    assert_eq!(
        PolicySpec::load(d.path()).unwrap().scheduler().direction,
        SampleDirection::Epsilon,
        "absent: diffusers >= 0.12"
    );
    edit_spec(d.path(), |v| {
        v["scheduler"]["sample_direction"] = "model_output".into()
    });
    assert_eq!(
        PolicySpec::load(d.path()).unwrap().scheduler().direction,
        SampleDirection::ModelOutput
    );
    edit_spec(d.path(), |v| {
        v["scheduler"]["sample_direction"] = "x0".into()
    });
    let e = PolicySpec::load(d.path()).unwrap_err().to_string();
    assert!(e.contains("policy.json") && e.contains("x0"), "{e}");
}

/// Each limit of policy.json's validation, at its boundary: the last valid
/// value loads, the first invalid one is refused naming its field.
#[test]
fn policy_json_limits_are_refused_at_their_boundaries() {
    let d = copy_fixture("tiny_ur5e");
    let original = std::fs::read_to_string(d.path().join("policy.json")).unwrap();
    let try_edit = |edit: &dyn Fn(&mut serde_json::Value)| {
        std::fs::write(d.path().join("policy.json"), &original).unwrap();
        edit_spec(d.path(), |v| edit(v));
        PolicySpec::load(d.path()).map_err(|e| e.to_string())
    };
    // To - 1 + Ta may fill the horizon (16) exactly, not exceed it
    assert!(try_edit(&|v| v["n_action_steps"] = 15.into()).is_ok());
    let e = try_edit(&|v| v["n_action_steps"] = 16.into()).unwrap_err();
    assert!(
        e.contains("field n_action_steps") && e.contains("exceeds the horizon 16"),
        "{e}"
    );
    // a zero scale alone (JSON cannot carry a non-finite number)
    let e = try_edit(&|v| v["normalizer"]["action"]["scale"][2] = 0.0.into()).unwrap_err();
    assert!(
        e.contains("field normalizer.action") && e.contains("zero scale"),
        "{e}"
    );
    // alphas_cumprod: each bound alone
    for (bad, why) in [(0.0, "zero"), (-0.1, "negative"), (1.0000001, "above one")] {
        let e = try_edit(&|v| v["scheduler"]["alphas_cumprod"][3] = bad.into()).unwrap_err();
        assert!(
            e.contains("field scheduler.alphas_cumprod") && e.contains("(0, 1]"),
            "{why}: {e}"
        );
    }
    assert!(try_edit(&|v| v["scheduler"]["alphas_cumprod"][0] = 1.0.into()).is_ok());
    // inference steps: 1..=num_train_timesteps (50), with their even timesteps
    let all: Vec<usize> = (0..50).rev().collect();
    assert!(
        try_edit(&|v| {
            v["scheduler"]["num_inference_steps"] = 50.into();
            v["scheduler"]["timesteps"] = serde_json::json!(all);
        })
        .is_ok()
    );
    for n in [0usize, 51] {
        let e = try_edit(&|v| v["scheduler"]["num_inference_steps"] = n.into()).unwrap_err();
        assert!(
            e.contains("field scheduler.num_inference_steps"),
            "{n}: {e}"
        );
    }
    // a clip range must be positive when clipping is on
    assert!(try_edit(&|v| v["scheduler"]["clip_sample_range"] = 0.5.into()).is_ok());
    for r in [0.0, -1.0] {
        let e = try_edit(&|v| v["scheduler"]["clip_sample_range"] = r.into()).unwrap_err();
        assert!(e.contains("field scheduler.clip_sample_range"), "{r}: {e}");
    }
    assert!(
        try_edit(&|v| {
            v["scheduler"]["clip_sample"] = false.into();
            v["scheduler"]["clip_sample_range"] = 0.0.into();
        })
        .is_ok(),
        "no clipping, no range to check"
    );
}

/// A stand-in encoder that keeps every cloud it was given.
struct Recorder {
    seen: std::sync::Arc<std::sync::Mutex<Vec<Vec<f32>>>>,
}

impl Backend for Recorder {
    fn describe(&self) -> String {
        "recorder".into()
    }
    fn threads(&self) -> usize {
        1
    }
    fn encode(&mut self, p: &[f32], _s: &[f32], out: &mut [f32]) -> Result<(), PolicyError> {
        self.seen.lock().unwrap().push(p.to_vec());
        out.iter_mut().for_each(|o| *o = 0.0);
        Ok(())
    }
    fn denoise(
        &mut self,
        x: &[f32],
        _t: i64,
        _c: &[f32],
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        out.copy_from_slice(x);
        Ok(())
    }
}

#[test]
fn an_encoder_on_fewer_points_takes_a_uniform_subset_of_each_live_cloud() {
    // iDP3's encoder (point_downsample) and its training loader take a
    // uniform random num_points of the frame's points: a model trained on
    // 64 of the live path's 4096 must get 64 distinct points of each frame,
    // a fresh subset per frame, the same subsets after a reset
    let dir = fixture("tiny_ur5e");
    let mut spec = PolicySpec::load(&dir).unwrap();
    assert_eq!(spec.preprocess.num_points, 4096);
    spec.num_points = 64;
    spec.validate(&dir.join("policy.json")).unwrap();
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let mut p = Policy::with_backend(
        spec.clone(),
        &dir,
        Box::new(Recorder { seen: seen.clone() }),
    );
    // point i carries its index in x (the point normalizer is the identity)
    assert_eq!(spec.normalizer.point_cloud.scale, vec![1.0; 3]);
    let pts: Vec<Vec3> = (0..4096).map(|i| Vec3::new(i as f32, 0.5, 1.0)).collect();
    let state = vec![0.3; spec.state_dim];
    let frames = 50;
    for _ in 0..frames {
        p.push_points(&pts, &state).unwrap();
    }
    let first: Vec<Vec<f32>> = seen.lock().unwrap().drain(..).collect();
    assert_eq!(first.len(), frames);
    let mut low = 0;
    for cloud in &first {
        assert_eq!(cloud.len(), 64 * 3);
        let mut idx: Vec<u32> = cloud.chunks(3).map(|c| c[0] as u32).collect();
        for c in cloud.chunks(3) {
            assert_eq!((c[1], c[2]), (0.5, 1.0), "a point of the frame, whole");
            assert_eq!(c[0].fract(), 0.0);
            assert!(c[0] < 4096.0);
        }
        low += idx.iter().filter(|&&i| i < 2048).count();
        idx.sort_unstable();
        idx.dedup();
        assert_eq!(idx.len(), 64, "drawn without replacement");
    }
    assert_ne!(first[0], first[1], "a fresh subset per frame");
    // 3,200 draws, half of them below 2048 if uniform (sd 28)
    assert!(
        (1500..=1700).contains(&low),
        "{low} of 3200 in the lower half"
    );
    p.reset();
    for _ in 0..frames {
        p.push_points(&pts, &state).unwrap();
    }
    assert_eq!(
        *seen.lock().unwrap(),
        first,
        "an episode draws the same subsets"
    );
    // the encoder's own count passes through whole; any other is refused
    seen.lock().unwrap().clear();
    p.push_points(&pts[..64], &state).unwrap();
    assert_eq!(seen.lock().unwrap()[0][..3], [0.0, 0.5, 1.0]);
    let e = p.push_points(&pts[..100], &state).unwrap_err();
    assert!(
        e.to_string().contains("points: 100 values, expected 4096"),
        "{e}"
    );
    // a live path delivering fewer than the encoder takes is refused at load
    spec.preprocess.num_points = 32;
    let e = spec.validate(&dir.join("policy.json")).unwrap_err();
    assert!(e.to_string().contains("preprocess.num_points"), "{e}");
}
