//! DDIM sampler and normalizer against values computed in Python (numpy,
//! tools/ddim_reference.py, stored in tests/fixtures/ddim_stub.json).

use r2rgen::policy::{DdimScheduler, Normalizer, PolicyError, PredictionType};

#[derive(serde::Deserialize)]
struct Fixture {
    num_train_timesteps: usize,
    num_inference_steps: usize,
    horizon: usize,
    dim: usize,
    alphas_cumprod: Vec<f64>,
    timesteps: Vec<usize>,
    initial: Vec<f64>,
    after_each_step: Vec<Vec<f64>>,
}

fn fixture() -> Fixture {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/ddim_stub.json"
    ))
    .unwrap();
    serde_json::from_str(&text).unwrap()
}

/// The stub network of the fixture: x0_hat = 1.4 tanh(1.7 x) + 0.05 t/50 - 0.02 (k mod 7).
fn stub(x: &[f32], t: usize, out: &mut [f32]) {
    for (k, (o, v)) in out.iter_mut().zip(x).enumerate() {
        *o = (1.4 * (1.7 * *v as f64).tanh() + 0.05 * (t as f64 / 50.0) - 0.02 * (k % 7) as f64)
            as f32;
    }
}

fn run(s: &DdimScheduler, f: &Fixture) -> Vec<Vec<f32>> {
    let mut x: Vec<f32> = f.initial.iter().map(|v| *v as f32).collect();
    let mut out = vec![0.0f32; x.len()];
    let mut trace = Vec::new();
    for &t in &s.timesteps {
        stub(&x, t, &mut out);
        s.step(&out, t, &mut x);
        trace.push(x.clone());
    }
    trace
}

#[test]
fn schedule_matches_diffusers_squaredcos_cap_v2() {
    let f = fixture();
    let s = DdimScheduler::squaredcos_cap_v2(
        f.num_train_timesteps,
        f.num_inference_steps,
        PredictionType::Sample,
        Some(1.0),
    )
    .unwrap();
    assert_eq!(s.timesteps, f.timesteps);
    assert_eq!(s.timesteps, vec![45, 40, 35, 30, 25, 20, 15, 10, 5, 0]);
    for (a, b) in s.alphas_cumprod.iter().zip(&f.alphas_cumprod) {
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }
}

#[test]
fn ten_ddim_steps_with_a_stub_network_match_the_python_reference() {
    let f = fixture();
    assert_eq!(f.initial.len(), f.horizon * f.dim);
    let s = DdimScheduler::squaredcos_cap_v2(50, 10, PredictionType::Sample, Some(1.0)).unwrap();
    let trace = run(&s, &f);
    for (k, (got, want)) in trace.iter().zip(&f.after_each_step).enumerate() {
        let worst = got
            .iter()
            .zip(want)
            .map(|(a, b)| (*a as f64 - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-5, "step {k}: worst difference {worst}");
    }
}

#[test]
fn clipping_before_computing_eps_is_caught() {
    // the classic mistake: clip x0 first, then derive eps from the clipped x0
    let f = fixture();
    let s = DdimScheduler::squaredcos_cap_v2(50, 10, PredictionType::Sample, None).unwrap();
    let mut x: Vec<f32> = f.initial.iter().map(|v| *v as f32).collect();
    let mut out = vec![0.0f32; x.len()];
    let mut worst = 0.0f64;
    for (&t, want) in s.timesteps.iter().zip(&f.after_each_step) {
        stub(&x, t, &mut out);
        for o in out.iter_mut() {
            *o = o.clamp(-1.0, 1.0);
        }
        s.step(&out, t, &mut x);
        worst = worst.max(
            x.iter()
                .zip(want)
                .map(|(a, b)| (*a as f64 - b).abs())
                .fold(0.0, f64::max),
        );
    }
    // (the last step lands on the clipped x0 either way; the trajectory before it differs)
    assert!(
        worst > 1e-2,
        "the wrong clip order must differ from the reference, differs by {worst}"
    );
}

#[test]
fn limits_normalizer_maps_to_unit_range_and_back_and_refuses_nan() {
    let n = Normalizer::from_limits(&[-0.5, 0.0, 2.0], &[0.5, 0.08, 2.00001]).unwrap();
    let mut x = vec![-0.5f32, 0.0, 2.0, 0.5, 0.08, 2.0];
    n.normalize("action", &mut x).unwrap();
    let want = [-1.0f32, -1.0, 0.0, 1.0, 1.0, 0.0];
    for (a, b) in x.iter().zip(want) {
        assert!((a - b).abs() < 1e-5, "{x:?}");
    }
    n.unnormalize("action", &mut x).unwrap();
    assert!((x[4] - 0.08).abs() < 1e-6 && (x[0] + 0.5).abs() < 1e-6);
    let mut bad = vec![0.0f32, f32::NAN, 0.0];
    assert!(matches!(
        n.normalize("state", &mut bad),
        Err(PolicyError::NonFinite { index: 1, .. })
    ));
    assert!(
        n.normalize("state", &mut [0.0f32; 4]).is_err(),
        "length not a multiple of the dimension"
    );
    assert!(Normalizer::from_limits(&[1.0], &[0.0]).is_err());
}
