//! The native UNet (`--precision float16`) against the float32 graph run by
//! onnxruntime, on the committed fixtures (`models/tiny_*`):
//! - with float32 weights it is the graph (every output within float32
//!   rounding), at every timestep of the schedule, on one thread and two;
//! - with float16 weights every action column of the full prediction stays
//!   within the goal (1 mm of position, 0.005 rad of rotation, 0.5 mm of
//!   gripper) over many random observations and noises, and against
//!   PyTorch's stored reference;
//! - a file that is not the UNet it knows is refused, naming the file.
//!
//! Needs the onnxruntime shared library like `tests/policy.rs` (skips and
//! says so without it, unless `R2RGEN_REQUIRE_ORT=1`).

use std::path::{Path, PathBuf};

use glam::Vec3;
use r2rgen::policy::{
    BackendKind, LoadOptions, NativeUnet, Policy, PolicyError, Precision, WeightFormat,
};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models")
        .join(name)
}

fn load(dir: &Path, precision: Precision, threads: usize) -> Option<Policy> {
    let opts = LoadOptions {
        backend: BackendKind::Ort,
        threads,
        precision,
        ..LoadOptions::default()
    };
    match Policy::load(dir, opts) {
        Ok(p) => Some(p),
        Err(e @ (PolicyError::OrtLibrary { .. } | PolicyError::Runtime { .. }))
            if std::env::var("R2RGEN_REQUIRE_ORT").as_deref() != Ok("1") =>
        {
            eprintln!("SKIPPED: ort backend unavailable: {e}");
            None
        }
        Err(e) => panic!("{}: {e}", dir.display()),
    }
}

fn native(name: &str, policy: &Policy, format: WeightFormat, threads: usize) -> NativeUnet {
    let s = policy.spec();
    NativeUnet::load(
        &fixture(name).join(&s.unet),
        s.horizon,
        s.action_dim,
        s.n_obs_steps * s.feature_dim,
        format,
        threads,
    )
    .unwrap()
}

fn normal(rng: &mut impl Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

/// A random observation: `n` points in front of the camera (metres) and a
/// state inside the normalizer's limits.
fn observation(rng: &mut impl Rng, policy: &Policy) -> (Vec<Vec3>, Vec<f32>) {
    let s = policy.spec();
    let pts = (0..s.num_points)
        .map(|_| {
            Vec3::new(
                rng.random_range(-0.4..0.4),
                rng.random_range(-0.3..0.3),
                rng.random_range(0.5..2.0),
            )
        })
        .collect();
    let a = &s.normalizer.agent_pos;
    // n = x·scale + offset ∈ [−1, 1]  ⇔  x = (n − offset) / scale
    let state = a
        .scale
        .iter()
        .zip(&a.offset)
        .map(|(sc, of)| (rng.random_range(-1.0f32..1.0) - of) / sc)
        .collect();
    (pts, state)
}

#[test]
fn with_float32_weights_the_native_unet_is_the_graph_at_every_timestep() {
    for name in ["tiny_ur5e", "tiny_dual_piper"] {
        let Some(mut policy) = load(&fixture(name), Precision::Float32, 2) else {
            return;
        };
        let spec = policy.spec().clone();
        let (tp, da) = (spec.horizon, spec.action_dim);
        let cond_len = spec.n_obs_steps * spec.feature_dim;
        for threads in [1, 2] {
            let mut unet = native(name, &policy, WeightFormat::Float32, threads);
            assert_eq!(unet.format(), WeightFormat::Float32);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(threads as u64);
            let (mut a, mut b) = (vec![0.0; tp * da], vec![0.0; tp * da]);
            let mut worst = 0.0f32;
            let mut timesteps = spec.scheduler.timesteps.clone();
            // and timesteps the schedule never visits
            timesteps.extend([1, 49]);
            for &t in &timesteps {
                let sample = normal(&mut rng, tp * da);
                let cond: Vec<f32> = normal(&mut rng, cond_len).iter().map(|v| v.abs()).collect();
                policy
                    .backend_mut()
                    .denoise(&sample, t as i64, &cond, &mut a)
                    .unwrap();
                unet.denoise(&sample, t as i64, &cond, &mut b);
                let scale = a.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                let d = a
                    .iter()
                    .zip(&b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f32::max);
                worst = worst.max(d / scale);
                assert!(
                    d <= 2e-5 * scale,
                    "{name}, {threads} threads, t = {t}: native float32 differs from the graph by {d} (outputs up to {scale})"
                );
            }
            eprintln!(
                "{name}, {threads} threads: native float32 within {worst:.2e} (relative) of onnxruntime"
            );
            // every parameter of the file is used, and counted once
            let file_params = policy_parameters(&fixture(name).join("unet.onnx"));
            assert_eq!(unet.parameters(), file_params, "{name}: parameters");
        }
    }
}

/// The UNet's parameters counted independently of the native reader: the
/// initializers' dims, read with a protobuf walk of this test's own
/// (ModelProto field 7 the graph, GraphProto field 5 the initializers,
/// TensorProto field 1 the dims, field 8 the name).
fn policy_parameters(path: &Path) -> usize {
    let bytes = std::fs::read(path).unwrap();
    count_unet_parameters(&bytes)
}

fn varint(b: &[u8], i: &mut usize) -> u64 {
    let mut v = 0u64;
    let mut s = 0;
    loop {
        let x = b[*i];
        *i += 1;
        v |= u64::from(x & 0x7f) << s;
        if x & 0x80 == 0 {
            return v;
        }
        s += 7;
    }
}

/// Visits the length-delimited fields numbered `field` in `b`.
fn fields(b: &[u8], field: u64) -> Vec<&[u8]> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let key = varint(b, &mut i);
        match key & 7 {
            0 => {
                varint(b, &mut i);
            }
            1 => i += 8,
            5 => i += 4,
            2 => {
                let len = varint(b, &mut i) as usize;
                if key >> 3 == field {
                    out.push(&b[i..i + len]);
                }
                i += len;
            }
            w => panic!("wire type {w}"),
        }
    }
    out
}

fn count_unet_parameters(model: &[u8]) -> usize {
    let graph = fields(model, 7)[0];
    let mut total = 0;
    for t in fields(graph, 5) {
        // dims (field 1) packed or not; name (field 8)
        let name = String::from_utf8(fields(t, 8)[0].to_vec()).unwrap();
        let mut n = 1usize;
        let mut i = 0;
        while i < t.len() {
            let key = varint(t, &mut i);
            match (key >> 3, key & 7) {
                (1, 0) => n *= varint(t, &mut i) as usize,
                (1, 2) => {
                    let len = varint(t, &mut i) as usize;
                    let end = i + len;
                    while i < end {
                        n *= varint(t, &mut i) as usize;
                    }
                }
                (_, 0) => {
                    varint(t, &mut i);
                }
                (_, 1) => i += 8,
                (_, 5) => i += 4,
                (_, 2) => {
                    let len = varint(t, &mut i) as usize;
                    i += len;
                }
                (_, w) => panic!("wire type {w}"),
            }
        }
        if !name.starts_with("onnx::") {
            total += n;
        }
        // each Conv1d block's GroupNorm has a scale and a bias per channel
        // (stored deduplicated under onnx:: names, so counted from the conv)
        if name.ends_with(".block.0.bias") {
            total += 2 * n;
        }
    }
    total
}

/// Largest |difference| per action column between two predictions.
fn column_errors(a: &[f32], b: &[f32], da: usize) -> Vec<f32> {
    let mut e = vec![0.0f32; da];
    for (k, (x, y)) in a.iter().zip(b).enumerate() {
        e[k % da] = e[k % da].max((x - y).abs());
    }
    e
}

#[test]
fn with_float16_weights_every_action_column_stays_within_the_goal() {
    for name in ["tiny_ur5e", "tiny_dual_piper"] {
        let Some(mut exact) = load(&fixture(name), Precision::Float32, 2) else {
            return;
        };
        let mut half = load(&fixture(name), Precision::Float16, 2).unwrap();
        let describe = half.backend().describe();
        assert!(describe.contains("native float16 UNet"), "{describe}");
        let spec = exact.spec().clone();
        let da = spec.action_dim;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20);
        let mut worst = vec![0.0f32; da];
        let mut chunk = vec![0.0; spec.n_action_steps * da];
        let mut noise = Vec::new();
        let draws = 24;
        for k in 0..draws {
            let frames: Vec<(Vec<Vec3>, Vec<f32>)> = (0..spec.n_obs_steps)
                .map(|_| observation(&mut rng, &exact))
                .collect();
            let p: Vec<&[Vec3]> = frames.iter().map(|f| f.0.as_slice()).collect();
            let s: Vec<&[f32]> = frames.iter().map(|f| f.1.as_slice()).collect();
            exact.noise(1000 + k, &mut noise);
            exact.predict_window(&p, &s, &noise, &mut chunk).unwrap();
            let want = exact.action_pred().to_vec();
            half.predict_window(&p, &s, &noise, &mut chunk).unwrap();
            for (w, e) in worst
                .iter_mut()
                .zip(column_errors(half.action_pred(), &want, da))
            {
                *w = w.max(e);
            }
        }
        eprintln!("{name}: float16 max error per column over {draws} draws: {worst:?}");
        // per arm: x y z (m), rotation vector (rad), gripper width (m)
        for (c, e) in worst.iter().enumerate() {
            let (bound, what) = match c % 7 {
                0..=2 => (1e-3, "position (m)"),
                3..=5 => (5e-3, "rotation (rad)"),
                _ => (5e-4, "gripper (m)"),
            };
            assert!(
                *e <= bound,
                "{name}: column {c} ({what}) errs by {e} (bound {bound})"
            );
        }
        // and it is a reduced path, not the float32 graph under another name
        assert!(
            worst.iter().any(|e| *e > 1e-6),
            "{name}: float16 suspiciously exact: {worst:?}"
        );
    }
}

/// Protobuf encoding of what the malformed-file tests append.
fn key(field: u64, wire: u64, out: &mut Vec<u8>) {
    put_varint((field << 3) | wire, out);
}

fn put_varint(mut v: u64, out: &mut Vec<u8>) {
    loop {
        let b = (v & 0x7f) as u8;
        v >>= 7;
        if v == 0 {
            out.push(b);
            return;
        }
        out.push(b | 0x80);
    }
}

fn len_field(field: u64, body: &[u8], out: &mut Vec<u8>) {
    key(field, 2, out);
    put_varint(body.len() as u64, out);
    out.extend_from_slice(body);
}

/// A `ModelProto.graph` to append to a file (protobuf merges a repeated
/// singular message field into the first): one float32 initializer
/// `name` of `values` and an `Add` node that reads it.
fn appended_weight(name: &str, values: &[f32], reads: &str) -> Vec<u8> {
    appended_tensor(name, values, reads, &[])
}

/// [`appended_weight`] with `extra` TensorProto fields after the others
/// (a later scalar field overrides, a later repeated one appends).
fn appended_tensor(name: &str, values: &[f32], reads: &str, extra: &[u8]) -> Vec<u8> {
    let mut tensor = Vec::new();
    key(1, 0, &mut tensor);
    put_varint(values.len() as u64, &mut tensor);
    key(2, 0, &mut tensor);
    put_varint(1, &mut tensor);
    let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    len_field(8, name.as_bytes(), &mut tensor);
    len_field(9, &raw, &mut tensor);
    tensor.extend_from_slice(extra);
    let mut node = Vec::new();
    len_field(1, reads.as_bytes(), &mut node);
    len_field(1, name.as_bytes(), &mut node);
    len_field(2, b"extra_out", &mut node);
    len_field(4, b"Add", &mut node);
    let mut graph = Vec::new();
    len_field(1, &node, &mut graph);
    len_field(5, &tensor, &mut graph);
    let mut model = Vec::new();
    len_field(7, &graph, &mut model);
    model
}

fn load_err(path: &Path, horizon: usize, action: usize, cond: usize) -> String {
    match NativeUnet::load(path, horizon, action, cond, WeightFormat::Float16, 1) {
        Ok(_) => panic!("{}: loaded", path.display()),
        Err(e) => {
            assert!(
                matches!(e, PolicyError::Graph { .. } | PolicyError::Io { .. }),
                "{e:?}"
            );
            e.to_string()
        }
    }
}

#[test]
fn a_file_that_is_not_the_unet_it_knows_is_refused_naming_the_file() {
    let src = fixture("tiny_ur5e");
    let unet = std::fs::read(src.join("unet.onnx")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let at = |name: &str, bytes: &[u8]| {
        let p = tmp.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    };
    // the good file loads, with the policy's dims
    let ok = at("unet.onnx", &unet);
    let mut good = NativeUnet::load(&ok, 16, 7, 384, WeightFormat::Float16, 1).unwrap();
    assert_eq!(good.format(), WeightFormat::Float16);
    // float16: two bytes per weight, padded rows at most 8 columns longer
    assert!(
        good.weight_bytes() > good.parameters(),
        "{}",
        good.weight_bytes()
    );
    assert!(
        good.weight_bytes() < 3 * good.parameters(),
        "{}",
        good.weight_bytes()
    );
    let wide = NativeUnet::load(&ok, 16, 7, 384, WeightFormat::Float32, 1).unwrap();
    assert_eq!(wide.weight_bytes(), 2 * good.weight_bytes());
    assert_eq!(wide.parameters(), good.parameters());
    let mut out = vec![0.0; 16 * 7];
    good.denoise(&vec![0.1; 16 * 7], 5, &vec![0.2; 384], &mut out);
    assert!(out.iter().all(|v| v.is_finite()) && out.iter().any(|v| *v != 0.0));
    for (what, path, want) in [
        ("missing", tmp.path().join("none.onnx"), "none.onnx"),
        ("empty", at("empty.onnx", b""), "no graph"),
        (
            "truncated",
            at("cut.onnx", &unet[..unet.len() / 2]),
            "not an ONNX model",
        ),
        (
            "text",
            at("text.onnx", b"this is not protobuf at all\xff\xff\xff"),
            "not an ONNX model",
        ),
        (
            "the encoder",
            src.join("encoder.onnx"),
            "diffusion_step_encoder.1.weight",
        ),
    ] {
        let e = load_err(&path, 16, 7, 384);
        assert!(
            e.contains(path.file_name().unwrap().to_str().unwrap()),
            "{what}: {e}"
        );
        assert!(e.contains(want), "{what}: {e}");
    }
    // a weight this layout does not account for
    let mut extra = unet.clone();
    extra.extend(appended_weight(
        "down_modules.0.3.weight",
        &[1.0, 2.0],
        "/Transpose_output_0",
    ));
    let e = load_err(&at("extra.onnx", &extra), 16, 7, 384);
    assert!(
        e.contains("extra.onnx") && e.contains("down_modules.0.3.weight"),
        "{e}"
    );
    assert!(e.contains("--precision float32"), "{e}");
    // a weight of the layout stored twice with another shape (the merge
    // keeps the later value under the same name)
    let mut reshaped = unet.clone();
    reshaped.extend(appended_weight(
        "final_conv.1.bias",
        &[0.0; 3],
        "/Transpose_output_0",
    ));
    let e = load_err(&at("reshaped.onnx", &reshaped), 16, 7, 384);
    assert!(
        e.contains("final_conv.1.bias") && e.contains("3 values for 7 channels"),
        "{e}"
    );
    // initializers r2rgen cannot read, named: stored outside the file
    // (TensorProto field 14, data_location EXTERNAL), of another type
    // (field 2: DOUBLE), with fewer bytes than their dims (field 1 again)
    let varint_field = |field: u64, v: u64| {
        let mut b = Vec::new();
        key(field, 0, &mut b);
        put_varint(v, &mut b);
        b
    };
    for (extra, want) in [
        (varint_field(14, 1), "stored in an external file"),
        (varint_field(2, 11), "data type 11"),
        (varint_field(1, 2), "8 bytes of data for shape [2, 2]"),
    ] {
        let mut bad = unet.clone();
        bad.extend(appended_tensor(
            "final_conv.1.bias",
            &[0.5, 0.5],
            "/Transpose_output_0",
            &extra,
        ));
        let e = load_err(&at("bad_tensor.onnx", &bad), 16, 7, 384);
        assert!(
            e.contains("bad_tensor.onnx") && e.contains("final_conv.1.bias"),
            "{e}"
        );
        assert!(e.contains(want), "{want}: {e}");
    }
    // dims that disagree with the policy: action, horizon, global condition
    let e = load_err(&ok, 16, 8, 384);
    assert!(
        e.contains("reads 7 action channels; policy.json's action_dim is 8"),
        "{e}"
    );
    let e = load_err(&ok, 10, 7, 384);
    assert!(e.contains("must halve evenly"), "{e}");
    let e = load_err(&ok, 16, 7, 380);
    assert!(
        e.contains("FiLM Linear reads 448") && e.contains("global condition of 384"),
        "{e}"
    );
    assert!(e.contains("n_obs_steps × feature_dim is 380"), "{e}");
}

/// With the tract backend the encoder (and the load-time check's float32
/// graph) is tract's; the steps are the same native UNet.
#[cfg(feature = "tract")]
#[test]
fn the_native_unet_runs_beside_the_tract_encoder() {
    let opts = |precision| LoadOptions {
        backend: BackendKind::Tract,
        threads: 1,
        precision,
        ..LoadOptions::default()
    };
    let dir = fixture("tiny_ur5e");
    let mut exact = Policy::load(&dir, opts(Precision::Float32)).unwrap();
    let mut half = Policy::load(&dir, opts(Precision::Float16)).unwrap();
    let d = half.backend().describe();
    assert!(
        d.contains("native float16 UNet") && d.contains("tract"),
        "{d}"
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let spec = exact.spec().clone();
    let mut chunk = vec![0.0; spec.n_action_steps * spec.action_dim];
    let mut noise = Vec::new();
    for k in 0..4 {
        let frames: Vec<(Vec<Vec3>, Vec<f32>)> = (0..spec.n_obs_steps)
            .map(|_| observation(&mut rng, &exact))
            .collect();
        let p: Vec<&[Vec3]> = frames.iter().map(|f| f.0.as_slice()).collect();
        let s: Vec<&[f32]> = frames.iter().map(|f| f.1.as_slice()).collect();
        exact.noise(k, &mut noise);
        exact.predict_window(&p, &s, &noise, &mut chunk).unwrap();
        let want = exact.action_pred().to_vec();
        half.predict_window(&p, &s, &noise, &mut chunk).unwrap();
        let e = column_errors(half.action_pred(), &want, spec.action_dim);
        assert!(e[..3].iter().all(|v| *v <= 1e-3), "{e:?}");
        assert!(e[3..6].iter().all(|v| *v <= 5e-3), "{e:?}");
        assert!(e[6] <= 5e-4, "{e:?}");
    }
}
