//! Forward and inverse kinematics of the built-in arms against independent
//! DH implementations written here from the published tables.

use std::f64::consts::PI;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use r2rgen::geom::pose_error;
use r2rgen::robot::{IkError, IkSolver, UrAnalyticIk, builtin_rig, solve_trajectory};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rot_x(a: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), a),
    )
}
fn rot_z(a: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a),
    )
}
fn trans(x: f64, y: f64, z: f64) -> Isometry3<f64> {
    Isometry3::translation(x, y, z)
}

/// UR5e standard DH (Universal Robots' published table): Rz(θ) Tz(d) Tx(a) Rx(α).
fn ur5e_standard_dh(q: &[f64]) -> Isometry3<f64> {
    let a = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0];
    let d = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996];
    let alpha = [PI / 2.0, 0.0, 0.0, PI / 2.0, -PI / 2.0, 0.0];
    (0..6).fold(Isometry3::identity(), |acc, i| {
        acc * rot_z(q[i]) * trans(0.0, 0.0, d[i]) * trans(a[i], 0.0, 0.0) * rot_x(alpha[i])
    })
}

/// PiPER modified (Craig) DH from the public piper_sdk: Rx(α_{i-1}) Tx(a_{i-1}) Rz(θ_i + offset_i) Tz(d_i).
fn piper_modified_dh(q: &[f64]) -> Isometry3<f64> {
    let a = [0.0, 0.0, 0.28503, -0.02198, 0.0, 0.0];
    let alpha = [0.0, -PI / 2.0, 0.0, PI / 2.0, -PI / 2.0, PI / 2.0];
    let d = [0.123, 0.0, 0.0, 0.25075, 0.0, 0.091];
    let offset = [
        0.0,
        (-172.22f64).to_radians(),
        (-102.78f64).to_radians(),
        0.0,
        0.0,
        0.0,
    ];
    (0..6).fold(Isometry3::identity(), |acc, i| {
        acc * rot_x(alpha[i])
            * trans(a[i], 0.0, 0.0)
            * rot_z(q[i] + offset[i])
            * trans(0.0, 0.0, d[i])
    })
}

/// The largest difference between two configurations, joint by joint.
fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn random_q(rng: &mut ChaCha8Rng, chain: &r2rgen::robot::Chain) -> Vec<f64> {
    chain
        .joints
        .iter()
        .map(|j| rng.random_range(j.lower..=j.upper))
        .collect()
}

#[test]
fn ur5e_tool0_at_zero_joints_matches_published_check() {
    let rig = builtin_rig("ur5e").unwrap();
    let arm = &rig.arms[0];
    let tool0 = arm.model.chain("base_link", "tool0").unwrap();
    let p = tool0.fk(&[0.0; 6]).unwrap().translation.vector;
    assert!(
        (p - Vector3::new(0.8172, 0.2329, 0.0628)).norm() < 1e-9,
        "tool0 at {p:?}"
    );
}

#[test]
fn ur5e_urdf_fk_equals_standard_dh_at_1000_configurations() {
    // base_link is UR's DH base yawed by π; tool0 coincides with DH frame 6.
    let rig = builtin_rig("ur5e").unwrap();
    let tool0 = rig.arms[0].model.chain("base_link", "tool0").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut worst = (0.0f64, 0.0f64);
    for _ in 0..1000 {
        let q = random_q(&mut rng, &tool0);
        let urdf = tool0.fk(&q).unwrap();
        let dh = rot_z(PI) * ur5e_standard_dh(&q);
        let (dt, dr) = pose_error(&urdf, &dh);
        worst = (worst.0.max(dt), worst.1.max(dr));
    }
    assert!(worst.0 < 1e-9 && worst.1 < 1e-9, "worst error {worst:?}");
}

#[test]
fn piper_urdf_fk_equals_sdk_modified_dh_at_1000_configurations() {
    // Convention found: the URDF zero pose is the SDK zero pose (the SDK's
    // θ offsets -172.22° / -102.78° are baked into the URDF joint origins),
    // joint directions agree, and link6 equals SDK frame 6 exactly (no
    // constant flange transform). The URDF's published origins are rounded
    // (1.5708 for π/2, -0.1359 rad for 7.78°, 4-5 digits), so the two
    // agree to the rounding: measured 0.14 mm and 6.6e-5 rad at worst, asserted
    // below 0.3 mm and 2e-4 rad.
    let rig = builtin_rig("piper").unwrap();
    let link6 = rig.arms[0].model.chain("base_link", "link6").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut worst = (0.0f64, 0.0f64);
    for _ in 0..1000 {
        let q = random_q(&mut rng, &link6);
        let (dt, dr) = pose_error(&link6.fk(&q).unwrap(), &piper_modified_dh(&q));
        worst = (worst.0.max(dt), worst.1.max(dr));
    }
    eprintln!(
        "PiPER URDF vs SDK modified DH, worst over 1000 configurations: {:.2e} m, {:.2e} rad",
        worst.0, worst.1
    );
    assert!(worst.0 < 3e-4 && worst.1 < 2e-4, "worst error {worst:?}");
    let zero = piper_modified_dh(&[0.0; 6]).translation.vector;
    assert!(
        (zero - Vector3::new(0.056128, 0.0, 0.213266)).norm() < 2e-4,
        "SDK zero pose {zero:?}"
    );
}

fn ur5e_solver() -> (UrAnalyticIk, r2rgen::robot::Chain) {
    let rig = builtin_rig("ur5e").unwrap();
    let arm = &rig.arms[0];
    let r2rgen::robot::IkConfig::UrAnalytic { dh, base_from_dh0 } = &arm.ik else {
        panic!("ur5e must be analytic")
    };
    (
        UrAnalyticIk::new(arm.chain.clone(), *dh, *base_from_dh0).unwrap(),
        arm.chain.clone(),
    )
}

#[test]
fn ur5e_analytic_ik_round_trip_10000_poses() {
    let (ik, chain) = ur5e_solver();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (lower, upper) = chain.limits();
    let (mut worst_t, mut worst_r, mut total) = (0.0f64, 0.0f64, 0usize);
    for n in 0..10_000 {
        let q = random_q(&mut rng, &chain);
        let target = chain.fk(&q).unwrap();
        // solve from an unrelated seed: every branch must still be found
        let seed: [f64; 6] = std::array::from_fn(|_| rng.random_range(-PI..PI));
        let sols = ik.solve_all(&target, &seed);
        assert!(
            !sols.is_empty() && sols.len() <= 8,
            "pose {n}: {} solutions",
            sols.len()
        );
        total += sols.len();
        let mut contains = false;
        for s in &sols {
            for i in 0..6 {
                assert!(
                    s[i] >= lower[i] && s[i] <= upper[i],
                    "pose {n}: joint {i} = {} outside limits",
                    s[i]
                );
            }
            let (dt, dr) = pose_error(&chain.fk(s).unwrap(), &target);
            worst_t = worst_t.max(dt);
            worst_r = worst_r.max(dr);
            // the generating configuration, modulo 2π per joint
            if (0..6).all(|i| r2rgen::robot::wrap_to_pi(s[i] - q[i]).abs() < 1e-6) {
                contains = true;
            }
        }
        assert!(
            contains,
            "pose {n}: solutions {sols:?} miss the generating configuration {q:?}"
        );
        // seeded with the generating configuration, solve() returns exactly it
        let best = ik.solve(&target, &q).unwrap();
        let d = max_abs_diff(&best, &q);
        assert!(
            d < 1e-6,
            "pose {n}: nearest-to-seed solution differs by {d}"
        );
    }
    eprintln!(
        "UR5e analytic IK: worst {worst_t:.2e} m / {worst_r:.2e} rad, {:.2} solutions per pose",
        total as f64 / 1e4
    );
    assert!(
        worst_t < 1e-9 && worst_r < 1e-9,
        "worst residual {worst_t:e} m, {worst_r:e} rad"
    );
}

#[test]
fn ur5e_unreachable_pose_is_an_error_with_target_and_residual() {
    let (ik, _) = ur5e_solver();
    let far = Isometry3::translation(1.5, 0.0, 0.3);
    match ik.solve(&far, &[0.0; 6]) {
        Err(IkError::Unreachable {
            target, residual_m, ..
        }) => {
            assert_eq!(target, far);
            assert!(residual_m.is_infinite() || residual_m > 0.1);
        }
        other => panic!("expected Unreachable, got {other:?}"),
    }
    assert!(ik.solve_all(&far, &[0.0; 6]).is_empty());
    // inside the wrist's dead zone (closer to the base axis than d4 allows):
    // on the axis, and 5 cm off it (the wrist centre, d6 below a flange
    // facing up, then lies 0.05 m from the axis, inside d4 = 0.1333 m)
    for x in [0.0, 0.05, -0.08] {
        let inside = Isometry3::translation(x, 0.02, 0.3);
        assert!(ik.solve(&inside, &[0.0; 6]).is_err(), "x = {x}");
        assert!(ik.solve_all(&inside, &[0.0; 6]).is_empty(), "x = {x}");
    }
}

#[test]
fn ur_analytic_refuses_a_chain_that_does_not_match_the_dh_table() {
    let rig = builtin_rig("ur5e").unwrap();
    let arm = &rig.arms[0];
    let r2rgen::robot::IkConfig::UrAnalytic { dh, base_from_dh0 } = &arm.ik else {
        panic!()
    };
    let mut wrong = *dh;
    wrong.a2 = -0.40;
    assert!(UrAnalyticIk::new(arm.chain.clone(), wrong, *base_from_dh0).is_err());
    // a non-UR chain (PiPER) is refused too
    let piper = builtin_rig("piper").unwrap();
    assert!(UrAnalyticIk::new(piper.arms[0].chain.clone(), *dh, *base_from_dh0).is_err());
}

#[test]
fn piper_dls_ik_round_trip_with_success_rate() {
    let rig = builtin_rig("piper").unwrap();
    let arm = &rig.arms[0];
    let ik = arm.ik_solver().unwrap();
    let chain = &arm.chain;
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let n = 10_000;
    let (mut ok, mut worst_t, mut worst_r) = (0usize, 0.0f64, 0.0f64);
    for _ in 0..n {
        let q = random_q(&mut rng, chain);
        let target = chain.fk(&q).unwrap();
        // seed: the home configuration, as a planner without history would
        match ik.solve(&target, &arm.home) {
            Ok(s) => {
                chain.check_limits(&s, 1e-12).unwrap();
                let (dt, dr) = pose_error(&chain.fk(&s).unwrap(), &target);
                assert!(
                    dt < 1e-5 && dr < 1e-4,
                    "accepted a solution with residual {dt:e} m / {dr:e} rad"
                );
                worst_t = worst_t.max(dt);
                worst_r = worst_r.max(dr);
                ok += 1;
            }
            Err(IkError::Unreachable { residual_m, .. }) => assert!(residual_m > 0.0),
            Err(e) => panic!("unexpected error {e}"),
        }
    }
    let rate = ok as f64 / n as f64;
    eprintln!(
        "PiPER DLS IK from home: {:.2}% of {n} reachable poses, worst {worst_t:.2e} m / {worst_r:.2e} rad",
        100.0 * rate
    );
    assert!(rate >= 0.99, "success rate {rate}");
    // an unreachable pose returns an error, never a wrong answer
    assert!(matches!(
        ik.solve(&Isometry3::translation(0.9, 0.0, 0.2), &arm.home),
        Err(IkError::Unreachable { .. })
    ));
}

#[test]
fn trajectory_ik_is_continuous_and_reports_branch_flips() {
    let (ik, chain) = ur5e_solver();
    let rig = builtin_rig("ur5e").unwrap();
    let home = rig.arms[0].home.clone();
    // a smooth straight-line move of the TCP, 40 frames
    let start = chain.fk(&home).unwrap();
    let targets: Vec<Isometry3<f64>> = (0..40)
        .map(|k| Isometry3::translation(0.0, -0.006 * k as f64, 0.002 * k as f64) * start)
        .collect();
    let qs = solve_trajectory(&ik, &targets, &home, 0.2).unwrap();
    assert_eq!(qs.len(), 40);
    for w in qs.windows(2) {
        let step = max_abs_diff(&w[0], &w[1]);
        assert!(step < 0.2, "step {step}");
    }
    // seeded on another branch (elbow down) the first frame still solves, but
    // a jump to it after frame 0 is a flip: emulate by seeding far away with a tiny max step
    let far_seed = [home[0] + 3.0, home[1], -home[2], home[3], home[4], home[5]];
    let mut seq = vec![targets[0]];
    seq.push(targets[1]);
    let r = solve_trajectory(&ik, &seq, &far_seed, 0.2);
    assert!(
        r.is_ok(),
        "frame 0 takes the branch nearest the seed, frame 1 follows it: {r:?}"
    );
    // a discontinuous target (a 90° wrist turn in one frame) must be reported
    let mut jumpy = targets[..3].to_vec();
    jumpy.push(targets[3] * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), PI / 2.0));
    match solve_trajectory(&ik, &jumpy, &home, 0.2) {
        Err(IkError::BranchFlip { frame, jump, .. }) => {
            assert_eq!(frame, 3);
            assert!(jump > 0.2);
        }
        other => panic!("expected a branch flip, got {other:?}"),
    }
}

proptest::proptest! {
    #[test]
    fn wrap_to_pi_lands_in_the_half_open_interval(a in -1e4f64..1e4) {
        let r = r2rgen::robot::wrap_to_pi(a);
        proptest::prop_assert!(r > -PI - 1e-12 && r <= PI + 1e-12, "{a} -> {r}");
        let k = (a - r) / (2.0 * PI);
        proptest::prop_assert!((k - k.round()).abs() < 1e-9, "{a} -> {r}");
    }
}

#[test]
fn wrap_to_pi_keeps_pi_and_maps_minus_pi_to_it() {
    use r2rgen::robot::wrap_to_pi;
    // the interval (-π, π] holds π and not -π, exactly
    assert_eq!(wrap_to_pi(PI), PI);
    assert_eq!(wrap_to_pi(-PI), PI);
    for k in -5..=5 {
        let a = PI + f64::from(k) * 2.0 * PI;
        let r = wrap_to_pi(a);
        assert!(r > -PI && r <= PI, "{a} -> {r}");
    }
}

#[test]
fn geometric_jacobian_matches_finite_differences() {
    for robot in ["ur5e", "piper"] {
        let rig = builtin_rig(robot).unwrap();
        let chain = &rig.arms[0].chain;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..50 {
            let q: Vec<f64> = chain
                .joints
                .iter()
                .map(|j| rng.random_range((j.lower + 0.01).max(-3.0)..=(j.upper - 0.01).min(3.0)))
                .collect();
            let (tip, jac) = chain.fk_jacobian(&q).unwrap();
            assert!(pose_error(&tip, &chain.fk(&q).unwrap()).0 < 1e-12);
            let h = 1e-6;
            for c in 0..chain.dof() {
                let mut qp = q.clone();
                qp[c] += h;
                let mut qm = q.clone();
                qm[c] -= h;
                let (tp, tm) = (chain.fk(&qp).unwrap(), chain.fk(&qm).unwrap());
                let lin = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                let ang = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
                for r in 0..3 {
                    assert!(
                        (jac[(r, c)] - lin[r]).abs() < 1e-6,
                        "{robot} linear J[{r},{c}]"
                    );
                    assert!(
                        (jac[(r + 3, c)] - ang[r]).abs() < 1e-6,
                        "{robot} angular J[{r},{c}]"
                    );
                }
            }
        }
    }
}

/// The PiPER's damped-least-squares solver on fewer poses than
/// `piper_dls_ik_round_trip_with_success_rate` (fast enough for a mutation
/// run at opt-level 0): seeded next to the generating configuration it
/// converges to that configuration (the seeded attempt comes first and
/// moves downhill); seeded from home it solves almost every reachable pose
/// within its tolerance and the limits; far away it reports a finite best
/// residual; a short seed is refused; the same call gives the same answer.
#[test]
fn dls_ik_converges_next_to_its_seed_and_reports_what_it_could_not_reach() {
    let rig = builtin_rig("piper").unwrap();
    let arm = &rig.arms[0];
    let chain = &arm.chain;
    let params = r2rgen::robot::DlsParams::default();
    let ik = r2rgen::robot::DlsIk::new(chain.clone(), params);
    let no_restart = r2rgen::robot::DlsIk::new(
        chain.clone(),
        r2rgen::robot::DlsParams {
            restarts: 0,
            ..params
        },
    );
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut from_home = 0usize;
    let n = 60;
    for k in 0..n {
        // well inside the limits, so a perturbed seed stays a valid one
        let q: Vec<f64> = chain
            .joints
            .iter()
            .map(|j| {
                let m = 0.1 * (j.upper - j.lower);
                rng.random_range(j.lower + m..=j.upper - m)
            })
            .collect();
        let target = chain.fk(&q).unwrap();
        let seed: Vec<f64> = q
            .iter()
            .map(|v| v + rng.random_range(-0.05..0.05))
            .collect();
        // next to the answer the seeded attempt alone converges: no restart
        let s = no_restart.solve(&target, &seed).unwrap();
        chain.check_limits(&s, 1e-12).unwrap();
        let (dt, dr) = pose_error(&chain.fk(&s).unwrap(), &target);
        assert!(
            dt <= params.tol_m * 1.0001 && dr <= params.tol_rad * 1.0001,
            "pose {k}: residual {dt:e} m / {dr:e} rad"
        );
        let d = max_abs_diff(&s, &q);
        assert!(
            d < 1e-3,
            "pose {k}: converged {d} rad away from the configuration next to the seed"
        );
        if let Ok(h) = ik.solve(&target, &arm.home) {
            chain.check_limits(&h, 1e-12).unwrap();
            let (dt, dr) = pose_error(&chain.fk(&h).unwrap(), &target);
            assert!(dt <= params.tol_m * 1.0001 && dr <= params.tol_rad * 1.0001);
            from_home += 1;
        }
    }
    assert!(
        from_home >= n - 1,
        "{from_home} of {n} poses solved from home"
    );
    // out of reach: the error carries the target and the best attempt's finite residual
    let far = Isometry3::translation(0.9, 0.0, 0.2);
    let from_home_m =
        (far.translation.vector - chain.fk(&arm.home).unwrap().translation.vector).norm();
    match ik.solve(&far, &arm.home) {
        Err(IkError::Unreachable {
            target,
            residual_m,
            residual_rad,
            ..
        }) => {
            assert_eq!(target, far);
            assert!(residual_m.is_finite() && residual_rad.is_finite());
            // the best attempt got nearer than the home pose it started from
            // (0.38 m against 0.56 when written), but not into reach
            assert!(
                residual_m > 0.1 && residual_m < 0.9 * from_home_m,
                "residual {residual_m}"
            );
        }
        other => panic!("expected Unreachable, got {other:?}"),
    }
    // one tolerance met alone is no solution: accepting any rotation, a
    // target out of reach is still refused
    let any_rotation = r2rgen::robot::DlsIk::new(
        chain.clone(),
        r2rgen::robot::DlsParams {
            tol_rad: 4.0,
            restarts: 2,
            ..params
        },
    );
    assert!(matches!(
        any_rotation.solve(&far, &arm.home),
        Err(IkError::Unreachable { .. })
    ));
    assert!(matches!(
        ik.solve(&far, &arm.home[..5]),
        Err(IkError::SeedLength {
            expected: 6,
            got: 5
        })
    ));
    let t = chain.fk(&arm.home).unwrap() * Isometry3::translation(0.03, -0.02, 0.01);
    assert_eq!(
        ik.solve(&t, &arm.home).unwrap(),
        ik.solve(&t, &arm.home).unwrap()
    );
}

/// Each tolerance is a bound on its own: with a loose position tolerance and
/// a tight rotation one (and the other way round) the seeded attempt keeps
/// going until both hold. And a failed solve reports its best attempt, not
/// its first.
#[test]
fn dls_ik_meets_each_tolerance_on_its_own_and_reports_its_best_attempt() {
    let (_, chain) = ur5e_solver();
    let params = r2rgen::robot::DlsParams::default();
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    for (tol_m, tol_rad) in [(1e-3, 1e-10), (1e-10, 1e-1)] {
        let ik = r2rgen::robot::DlsIk::new(
            chain.clone(),
            r2rgen::robot::DlsParams {
                restarts: 0,
                tol_m,
                tol_rad,
                ..params
            },
        );
        for k in 0..30 {
            let q: Vec<f64> = chain
                .joints
                .iter()
                .map(|j| rng.random_range(j.lower * 0.8..=j.upper * 0.8))
                .collect();
            let target = chain.fk(&q).unwrap();
            let seed: Vec<f64> = q.iter().map(|v| v + rng.random_range(-0.1..0.1)).collect();
            let s = ik
                .solve(&target, &seed)
                .unwrap_or_else(|e| panic!("tolerances {tol_m} m, {tol_rad} rad, pose {k}: {e}"));
            let (dt, dr) = pose_error(&chain.fk(&s).unwrap(), &target);
            assert!(
                dt <= tol_m * 1.0001 && dr <= tol_rad * 1.0001,
                "tolerances {tol_m} m, {tol_rad} rad, pose {k}: residual {dt:e} m / {dr:e} rad"
            );
        }
    }
    // three iterations per attempt cannot turn the arm half round from home:
    // every attempt fails, and of the 31 some random start ends nearer than
    // the home seed's own attempt does
    let arm = &builtin_rig("ur5e").unwrap().arms[0];
    let mut q = arm.home.clone();
    q[0] += 2.5;
    q[1] -= 0.6;
    let target = chain.fk(&q).unwrap();
    let residual = |restarts: usize| {
        let ik = r2rgen::robot::DlsIk::new(
            chain.clone(),
            r2rgen::robot::DlsParams {
                max_iters: 3,
                restarts,
                ..params
            },
        );
        match ik.solve(&target, &arm.home) {
            Err(IkError::Unreachable {
                residual_m,
                residual_rad,
                ..
            }) => residual_m + 0.1 * residual_rad,
            other => panic!("expected Unreachable in 3 iterations, got {other:?}"),
        }
    };
    let (seed_only, best) = (residual(0), residual(30));
    assert!(
        best < 0.5 * seed_only,
        "best of 31 attempts {best} against the seed's {seed_only}"
    );
}

/// The closed form's answer is checked by FK against the solver's own
/// tolerances, each on its own: a tolerance below the rounding of a double
/// refuses some answers, and what is refused reports its residual.
#[test]
fn ur5e_closed_form_refuses_an_answer_past_either_tolerance() {
    let (mut ik, chain) = ur5e_solver();
    let mut rng = ChaCha8Rng::seed_from_u64(32);
    for (tol_m, tol_rad) in [(1e-16, 1.0), (1.0, 1e-16)] {
        (ik.tol_m, ik.tol_rad) = (tol_m, tol_rad);
        let mut refused = 0;
        for n in 0..200 {
            let q = random_q(&mut rng, &chain);
            let target = chain.fk(&q).unwrap();
            match ik.solve(&target, &q) {
                Ok(s) => {
                    let (dt, dr) = pose_error(&chain.fk(&s).unwrap(), &target);
                    assert!(
                        dt <= tol_m && dr <= tol_rad,
                        "pose {n}: {dt:e} m / {dr:e} rad"
                    );
                }
                Err(IkError::Unreachable {
                    residual_m,
                    residual_rad,
                    ..
                }) => {
                    assert!(
                        residual_m > tol_m || residual_rad > tol_rad,
                        "pose {n}: refused at {residual_m:e} m / {residual_rad:e} rad"
                    );
                    assert!(residual_m < 1e-9 && residual_rad < 1e-9, "pose {n}");
                    refused += 1;
                }
                Err(e) => panic!("pose {n}: {e}"),
            }
        }
        assert!(
            refused > 0,
            "tolerances {tol_m} m, {tol_rad} rad: nothing refused"
        );
    }
}

/// `UrDhParams::UR5E` is Universal Robots' published UR5e table, the
/// built-in rig uses it, and its FK is the independent DH chain above.
#[test]
fn the_ur5e_dh_constant_is_the_published_table() {
    let p = r2rgen::robot::UrDhParams::UR5E;
    assert_eq!(
        [p.d1, p.a2, p.a3, p.d4, p.d5, p.d6],
        [0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996]
    );
    let rig = builtin_rig("ur5e").unwrap();
    let r2rgen::robot::IkConfig::UrAnalytic { dh, .. } = &rig.arms[0].ik else {
        panic!("ur5e must be analytic")
    };
    assert_eq!(*dh, p);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for _ in 0..200 {
        let q: [f64; 6] = std::array::from_fn(|_| rng.random_range(-PI..PI));
        let (dt, dr) = pose_error(&p.fk(&q), &ur5e_standard_dh(&q));
        assert!(dt < 1e-12 && dr < 1e-12, "{dt:e} m / {dr:e} rad at {q:?}");
    }
}

/// Each joint of each closed-form solution is, of its values 2π apart
/// within the limits (the UR5e's span ±2π), the one nearest the seed; seeds
/// near ±π put another value within reach on the other side.
#[test]
fn ur5e_solutions_take_the_turn_nearest_the_seed() {
    let (ik, chain) = ur5e_solver();
    let (lower, upper) = chain.limits();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut shifted = 0usize;
    for n in 0..2000 {
        let q = random_q(&mut rng, &chain);
        let target = chain.fk(&q).unwrap();
        // seeds near ±π, where the turn taken flips; near ±2π, where the
        // nearest turn lies past a limit of five joints and the one a turn
        // back must be taken; and beyond the limits (2π to 3.5π), where it
        // can be two turns back
        let centre = [PI, 2.0 * PI, 2.75 * PI][n % 3];
        let seed: [f64; 6] = std::array::from_fn(|_| {
            let s = if rng.random_bool(0.5) {
                centre
            } else {
                -centre
            };
            s + rng.random_range(-0.4..0.4) * (1 + n % 3) as f64
        });
        // every angle has a turn within the limits (each spans at least
        // 2π), so no seed, inside the limits or not, loses a branch
        let sols = ik.solve_all(&target, &seed);
        assert_eq!(
            sols.len(),
            ik.solve_all(&target, &[0.0; 6]).len(),
            "pose {n}: seed {seed:?}"
        );
        for s in sols {
            for i in 0..6 {
                for k in [-2.0, -1.0, 1.0, 2.0] {
                    let v = s[i] + k * 2.0 * PI;
                    if v >= lower[i] && v <= upper[i] {
                        shifted += 1;
                        assert!(
                            (v - seed[i]).abs() >= (s[i] - seed[i]).abs() - 1e-9,
                            "pose {n} joint {i}: {} taken, {v} is nearer the seed {}",
                            s[i],
                            seed[i]
                        );
                    }
                }
            }
        }
    }
    assert!(shifted > 1000, "{shifted} alternatives within the limits");
}

/// A configuration with one joint exactly at a limit is solved to itself:
/// the closed form's value may round a hair past the limit, and must be
/// taken there, not a turn away.
#[test]
fn ur5e_a_joint_at_its_limit_is_solved_to_itself() {
    let (ik, chain) = ur5e_solver();
    let (lower, upper) = chain.limits();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for i in 0..6 {
        for limit in [lower[i], upper[i]] {
            for n in 0..50 {
                let mut q = random_q(&mut rng, &chain);
                q[i] = limit;
                let target = chain.fk(&q).unwrap();
                let got = ik.solve(&target, &q).unwrap();
                let d = max_abs_diff(&got, &q);
                assert!(
                    d < 1e-6,
                    "joint {i} at {limit}, pose {n}: {got:?} for {q:?}"
                );
            }
        }
    }
}

/// At a wrist singularity (θ5 = 0 or π: joint axes 4 and 6 in line) the
/// pose leaves one degree of freedom (θ6, with θ2-θ4 following), and the
/// solver keeps the seed's θ6 so a trajectory through the singularity does
/// not spin the wrist. Just off
/// it (|sin θ5| from 1e-8 up) θ6 is determined again and the solution is
/// the generating one, whatever the seed's θ6.
#[test]
fn ur5e_at_a_wrist_singularity_keeps_the_seeds_wrist_roll() {
    let (ik, chain) = ur5e_solver();
    let (lower, upper) = chain.limits();
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (mut on, mut near, mut kept) = (0usize, 0usize, 0usize);
    for n in 0..400 {
        let mut q = random_q(&mut rng, &chain);
        let off: f64 = [0.0, 1e-8, 1e-6, 1e-4][n % 4];
        q[4] = if rng.random_bool(0.5) { 0.0 } else { PI } + off;
        let target = chain.fk(&q).unwrap();
        // the seed: the generating configuration with the wrist rolled by up to
        // ±1.5 rad on the singularity (often where it has no solution), ±0.5 off it
        let roll = if off == 0.0 {
            rng.random_range(-1.5..1.5)
        } else {
            rng.random_range(-0.5..0.5)
        };
        let mut seed: [f64; 6] = q.clone().try_into().unwrap();
        seed[5] = (seed[5] + roll).clamp(lower[5], upper[5]);
        let s = ik
            .solve(&target, &seed)
            .unwrap_or_else(|e| panic!("pose {n}, θ5 = {}: {e}", q[4]));
        let (dt, dr) = pose_error(&chain.fk(&s).unwrap(), &target);
        assert!(
            dt < 1e-9 && dr < 1e-9,
            "pose {n}: residual {dt:e} m / {dr:e} rad"
        );
        if off == 0.0 {
            let d: Vec<f64> = (0..6).map(|i| s[i] - q[i]).collect();
            on += 1;
            // only θ1 and θ5 are fixed there (joints 2-4 move the wrist to
            // where the roll puts it: joint 4's axis is parallel to 2 and 3);
            // θ6 is the seed's, or where that has no solution within reach
            // and limits, one nearer it than the generating configuration's
            // (or another branch is nearer the seed)
            let branch = d[0].abs() < 1e-7 && d[4].abs() < 1e-7;
            // whichever θ6 it takes, the generating configuration's branch
            // is never lost (q shows it has solutions), and no solution is
            // there twice (the two wrist branches are one there)
            let all = ik.solve_all(&target, &seed);
            for (i, a) in all.iter().enumerate() {
                for b in &all[..i] {
                    let d = max_abs_diff(a, b);
                    assert!(d > 1e-6, "pose {n}: {a:?} twice in {all:?}");
                }
            }
            assert!(
                all.iter()
                    .any(|s| (s[0] - q[0]).abs() < 1e-7 && (s[4] - q[4]).abs() < 1e-7),
                "pose {n}: no solution on q's branch: {all:?} for {q:?}"
            );
            let (got, had) = ((s[5] - seed[5]).abs(), (q[5] - seed[5]).abs());
            if got < 1e-9 {
                kept += 1;
                assert!(
                    branch,
                    "pose {n}: θ6 kept on another branch: {s:?} for {q:?}"
                );
            } else if branch {
                assert!(
                    got <= had + 1e-9,
                    "pose {n}, θ5 = {}: θ6 = {} for the seed's {} (q {q:?})",
                    q[4],
                    s[5],
                    seed[5]
                );
            }
        } else {
            near += 1;
            // off the singularity the pose fixes θ6 again: whatever the
            // seed's roll, one solution is the generating configuration, to
            // what the pose says of θ6 (a roll δ moves it by about δ·θ5, and
            // the URDF's chain equals the DH table to about 1e-12)
            let tol = (1e-11 / off).max(1e-6);
            let sols = ik.solve_all(&target, &seed);
            assert!(
                sols.iter()
                    .any(|s| (0..6).all(|i| (s[i] - q[i]).abs() < tol)),
                "pose {n}, θ5 off by {off:e}: {sols:?} miss {q:?}"
            );
        }
    }
    eprintln!("{kept} of {on} poses on the singularity keep the seed's θ6");
    assert!(
        on == 100 && near == 300,
        "{on} on, {near} near the singularity"
    );
    assert!(kept >= 50, "only {kept} of {on} keep the seed's θ6");
}

/// The elbow straight (θ3 = 0: the 2R problem at the edge of its reach,
/// where cos θ3 rounds to either side of 1) is solved, not refused.
#[test]
fn ur5e_with_the_elbow_straight_is_solved() {
    let (ik, chain) = ur5e_solver();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for n in 0..300 {
        let mut q = random_q(&mut rng, &chain);
        q[2] = 0.0;
        let target = chain.fk(&q).unwrap();
        let s = ik
            .solve(&target, &q)
            .unwrap_or_else(|e| panic!("pose {n}: {e}"));
        let d = max_abs_diff(&s, &q);
        assert!(d < 1e-6, "pose {n}: {s:?} for {q:?}");
    }
}

/// The same at the singularity when joint 4's limits (narrowed to ±1.2
/// rad, as a user's rig may) rather than the reach rule the seed's θ6 out:
/// the solver searches on, so no branch that has solutions is lost.
#[test]
fn ur5e_singular_wrist_within_narrow_limits_keeps_every_branch() {
    let rig = builtin_rig("ur5e").unwrap();
    let arm = &rig.arms[0];
    let r2rgen::robot::IkConfig::UrAnalytic { dh, base_from_dh0 } = &arm.ik else {
        panic!("ur5e must be analytic")
    };
    let mut chain = arm.chain.clone();
    chain.joints[3].lower = -1.2;
    chain.joints[3].upper = 1.2;
    let ik = UrAnalyticIk::new(chain.clone(), *dh, *base_from_dh0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut searched = 0;
    for n in 0..300 {
        let mut q = random_q(&mut rng, &chain);
        q[4] = if rng.random_bool(0.5) { 0.0 } else { PI };
        let target = chain.fk(&q).unwrap();
        let mut seed: [f64; 6] = q.clone().try_into().unwrap();
        seed[5] += rng.random_range(-1.5..1.5);
        let all = ik.solve_all(&target, &seed);
        assert!(
            all.iter()
                .any(|s| (s[0] - q[0]).abs() < 1e-7 && (s[4] - q[4]).abs() < 1e-7),
            "pose {n}: no solution on q's branch: {all:?} for {q:?}"
        );
        for s in &all {
            assert!(s[3].abs() <= 1.2, "pose {n}: θ4 = {} outside ±1.2", s[3]);
            let (dt, dr) = pose_error(&chain.fk(s).unwrap(), &target);
            assert!(dt < 1e-9 && dr < 1e-9, "pose {n}: {dt:e} m / {dr:e} rad");
        }
        searched += usize::from(
            all.iter()
                .any(|s| (s[0] - q[0]).abs() < 1e-7 && (s[5] - seed[5]).abs() > 1e-9),
        );
    }
    assert!(searched > 20, "only {searched} poses needed the search");
}
