//! DDIM sampler and normalizer against values computed in Python (numpy,
//! tools/ddim_reference.py, stored in tests/fixtures/ddim_stub.json).

use r2rgen::policy::{DdimScheduler, Normalizer, PolicyError, PredictionType, SampleDirection};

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
    after_each_step_model_output_direction: Vec<Vec<f64>>,
    after_each_step_epsilon_prediction: Vec<Vec<f64>>,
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

/// The fixture's noise-predicting stub: eps_hat = 0.6 tanh(1.3 x) - 0.03 t/50.
fn eps_stub(x: &[f32], t: usize, out: &mut [f32]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o = (0.6 * (1.3 * *v as f64).tanh() - 0.03 * (t as f64 / 50.0)) as f32;
    }
}

fn run_with(s: &DdimScheduler, f: &Fixture, net: fn(&[f32], usize, &mut [f32])) -> Vec<Vec<f32>> {
    let mut x: Vec<f32> = f.initial.iter().map(|v| *v as f32).collect();
    let mut out = vec![0.0f32; x.len()];
    let mut trace = Vec::new();
    for &t in &s.timesteps {
        net(&x, t, &mut out);
        s.step(&out, t, &mut x);
        trace.push(x.clone());
    }
    trace
}

fn run(s: &DdimScheduler, f: &Fixture) -> Vec<Vec<f32>> {
    run_with(s, f, stub)
}

/// Largest |difference| over all steps.
fn worst_of(trace: &[Vec<f32>], want: &[Vec<f64>]) -> f64 {
    assert_eq!(trace.len(), want.len());
    trace
        .iter()
        .zip(want)
        .flat_map(|(g, w)| g.iter().zip(w).map(|(a, b)| (*a as f64 - b).abs()))
        .fold(0.0, f64::max)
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

/// diffusers 0.11.1 (pinned by the official iDP3 README) takes the model
/// output itself as the noise direction of a `sample` step; a checkpoint
/// validated there must be deployed with the same sampler. Both variants
/// against their numpy references, and each against the other's.
#[test]
fn both_diffusers_sample_directions_match_their_references() {
    let f = fixture();
    let mut s =
        DdimScheduler::squaredcos_cap_v2(50, 10, PredictionType::Sample, Some(1.0)).unwrap();
    assert_eq!(
        s.direction,
        SampleDirection::Epsilon,
        "the default is diffusers >= 0.12"
    );
    let new = run(&s, &f);
    s.direction = SampleDirection::ModelOutput;
    let old = run(&s, &f);
    let d_old = worst_of(&old, &f.after_each_step_model_output_direction);
    assert!(d_old < 1e-5, "diffusers 0.11.1 variant differs by {d_old}");
    assert!(worst_of(&new, &f.after_each_step) < 1e-5);
    // the two really differ (by far more than rounding)
    let apart = worst_of(&old, &f.after_each_step);
    assert!(apart > 1e-2, "the variants differ by only {apart}");
}

/// prediction_type `epsilon`: x0 from eps, clipped, eps the model output;
/// the direction setting does not apply to it.
#[test]
fn epsilon_prediction_matches_its_reference() {
    let f = fixture();
    for direction in [SampleDirection::Epsilon, SampleDirection::ModelOutput] {
        let mut s =
            DdimScheduler::squaredcos_cap_v2(50, 10, PredictionType::Epsilon, Some(1.0)).unwrap();
        s.direction = direction;
        let trace = run_with(&s, &f, eps_stub);
        let d = worst_of(&trace, &f.after_each_step_epsilon_prediction);
        assert!(d < 1e-5, "{direction:?}: epsilon prediction differs by {d}");
    }
    // and it is not the sample path under another name
    let s = DdimScheduler::squaredcos_cap_v2(50, 10, PredictionType::Sample, Some(1.0)).unwrap();
    let wrong = run_with(&s, &f, eps_stub);
    assert!(worst_of(&wrong, &f.after_each_step_epsilon_prediction) > 1e-2);
}

#[test]
fn a_timestep_past_the_schedule_steps_as_its_last_one() {
    let s = DdimScheduler::squaredcos_cap_v2(50, 10, PredictionType::Sample, Some(1.0)).unwrap();
    let out = [0.3f32, -0.2, 0.9];
    let (mut a, mut b) = ([0.5f32, 0.1, -0.4], [0.5f32, 0.1, -0.4]);
    s.step(&out, 49, &mut a);
    s.step(&out, 50, &mut b);
    assert_eq!(a, b);
    s.step(&out, 10_000, &mut b);
    s.step(&out, 49, &mut a);
    assert_eq!(a, b);
}

#[test]
fn the_schedule_refuses_impossible_step_counts() {
    for (train, inference) in [(0, 0), (50, 0), (0, 10), (10, 50)] {
        let e = DdimScheduler::squaredcos_cap_v2(train, inference, PredictionType::Sample, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("steps"), "{train}/{inference}: {e}");
    }
    assert!(DdimScheduler::squaredcos_cap_v2(10, 10, PredictionType::Sample, None).is_ok());
    assert!(DdimScheduler::squaredcos_cap_v2(50, 1, PredictionType::Sample, None).is_ok());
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
    // a non-finite limit on either side, in any one dimension, is refused
    for (lo, hi) in [
        ([0.0f32, f32::NAN], [1.0f32, 1.0]),
        ([0.0, 0.0], [1.0, f32::NAN]),
        ([f32::NEG_INFINITY, 0.0], [1.0, 1.0]),
        ([0.0, 0.0], [f32::INFINITY, 1.0]),
    ] {
        assert!(
            Normalizer::from_limits(&lo, &hi).is_err(),
            "{lo:?} {hi:?} accepted"
        );
    }
    assert!(Normalizer::from_limits(&[0.0, 0.0], &[1.0]).is_err());
}

/// diffusers-style `LinearNormalizer` (range_eps 1e-4, iDP3's fit): a
/// dimension whose data never varies (min == max, e.g. a gripper that never
/// moved) is shifted, not scaled, so its value maps to 0 and back; a range
/// just above the epsilon is still scaled to [-1, 1].
#[test]
fn constant_dimensions_are_centred_and_narrow_ones_still_scaled() {
    let n = Normalizer::from_limits(&[0.04, -1.0, 5.0], &[0.04, -0.9998, 5.00005]).unwrap();
    let mut x = vec![0.04f32, -1.0, 5.0, 0.05, -0.9998, 5.00005];
    n.normalize("state", &mut x).unwrap();
    let want = [0.0f32, -1.0, 0.0, 0.01, 1.0, 0.00005];
    for (k, (a, b)) in x.iter().zip(want).enumerate() {
        assert!((a - b).abs() < 2e-3, "column {k}: {x:?}");
    }
    n.unnormalize("state", &mut x).unwrap();
    for (a, b) in x.iter().zip([0.04f32, -1.0, 5.0, 0.05, -0.9998, 5.00005]) {
        assert!((a - b).abs() < 1e-5, "{x:?}");
    }
    // exactly the epsilon is a range (iDP3: `input_range < range_eps` is constant)
    let n = Normalizer::from_limits(&[0.0], &[1e-4]).unwrap();
    let mut x = vec![1e-4f32];
    n.normalize("state", &mut x).unwrap();
    assert!((x[0] - 1.0).abs() < 1e-3, "{x:?}");
}
