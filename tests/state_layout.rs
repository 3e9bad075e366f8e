//! The state/action row layout against rotation math written here from the
//! definitions (Rodrigues' formula, the matrix logarithm, the quaternion's
//! matrix), not from nalgebra's quaternion code the library uses: random
//! homes and poses, both arms of a dual rig, both signs of a quaternion,
//! and the non-orthogonal 6-D rotations a network outputs.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use r2rgen::dataset::{Rotation, StateLayout};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Rodrigues: the rotation matrix of a turn `angle` (radians) about the unit `axis`.
fn rodrigues(axis: Vector3<f64>, angle: f64) -> Matrix3<f64> {
    let k = axis.normalize();
    let kx = Matrix3::new(0.0, -k.z, k.y, k.z, 0.0, -k.x, -k.y, k.x, 0.0);
    Matrix3::identity() + kx * angle.sin() + kx * kx * (1.0 - angle.cos())
}

/// The matrix logarithm as a rotation vector, for turns in (0, π).
fn log_so3(m: &Matrix3<f64>) -> Vector3<f64> {
    let angle = ((m.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
    let w = Vector3::new(
        m[(2, 1)] - m[(1, 2)],
        m[(0, 2)] - m[(2, 0)],
        m[(1, 0)] - m[(0, 1)],
    );
    w * (angle / (2.0 * angle.sin()))
}

/// The rotation matrix of the quaternion `x, y, z, w` (normalized here).
fn matrix_of_quat(x: f64, y: f64, z: f64, w: f64) -> Matrix3<f64> {
    let n = (x * x + y * y + z * z + w * w).sqrt();
    let (x, y, z, w) = (x / n, y / n, z / n, w / n);
    Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        1.0 - 2.0 * (x * x + y * y),
    )
}

fn random_axis(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if v.norm() > 0.2 && v.norm() < 1.0 {
            return v.normalize();
        }
    }
}

fn quat_of(m: &Matrix3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*m))
}

fn pose(t: Vector3<f64>, m: &Matrix3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(t), quat_of(m))
}

fn matrix_of(q: &UnitQuaternion<f64>) -> Matrix3<f64> {
    *q.to_rotation_matrix().matrix()
}

/// A random home (any orientation) and a pose turned from it by 0.05..3.0 rad
/// about a random axis, on either side (body or base frame).
struct Case {
    home: Matrix3<f64>,
    r: Matrix3<f64>,
    t: Vector3<f64>,
}

fn cases(seed: u64, n: usize) -> Vec<Case> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let home = rodrigues(random_axis(&mut rng), rng.random_range(0.3..3.1));
            let turn = rodrigues(random_axis(&mut rng), rng.random_range(0.05..3.0));
            let r = if i % 2 == 0 { home * turn } else { turn * home };
            let t = Vector3::new(
                rng.random_range(-0.8..0.8),
                rng.random_range(-0.8..0.8),
                rng.random_range(-0.2..1.2),
            );
            Case { home, r, t }
        })
        .collect()
}

fn layout(rotation: Rotation, homes: &[Matrix3<f64>]) -> StateLayout {
    StateLayout {
        rotation,
        home: homes.iter().map(quat_of).collect(),
    }
}

#[test]
fn rotvec_home_is_the_log_of_home_transposed_times_the_pose() {
    for c in cases(1, 200) {
        let l = layout(Rotation::RotvecHome, &[c.home]);
        let mut row = Vec::new();
        l.push_arm(0, &pose(c.t, &c.r), 0.031, &mut row);
        assert_eq!(row.len(), 7);
        let want = log_so3(&(c.home.transpose() * c.r));
        for i in 0..3 {
            assert!(
                (row[i] as f64 - c.t[i]).abs() < 1e-6,
                "position {i}: {row:?}"
            );
            assert!(
                (row[3 + i] as f64 - want[i]).abs() < 2e-6,
                "rotvec {i}: got {:?}, want {want:?}",
                &row[3..6]
            );
        }
        assert!((row[6] as f64 - 0.031).abs() < 1e-7);
    }
    // a number worked by hand: home is the tool pointing down (a half turn
    // about x); turning the tool 0.3 rad about its own z is the rotation
    // vector (0, 0, 0.3) from home
    let home = rodrigues(Vector3::x(), std::f64::consts::PI);
    let r = home * rodrigues(Vector3::z(), 0.3);
    let mut row = Vec::new();
    layout(Rotation::RotvecHome, &[home]).push_arm(0, &pose(Vector3::zeros(), &r), 0.0, &mut row);
    assert!(
        row[3].abs() < 1e-6 && row[4].abs() < 1e-6 && (row[5] - 0.3).abs() < 1e-6,
        "{row:?}"
    );
}

#[test]
fn rot6d_is_the_first_two_matrix_columns() {
    for c in cases(2, 100) {
        let mut row = Vec::new();
        layout(Rotation::Rot6d, &[c.home]).push_arm(0, &pose(c.t, &c.r), 0.02, &mut row);
        assert_eq!(row.len(), 10);
        for col in 0..2 {
            for r in 0..3 {
                let got = row[3 + 3 * col + r] as f64;
                assert!(
                    (got - c.r[(r, col)]).abs() < 1e-6,
                    "column {col} row {r}: {row:?}"
                );
            }
        }
        assert!((row[9] - 0.02).abs() < 1e-7);
    }
}

#[test]
fn quat_is_x_y_z_w_of_the_pose_in_the_home_hemisphere_whatever_sign_comes_in() {
    let mut flipped_seen = 0;
    for c in cases(3, 200) {
        let l = layout(Rotation::Quat, &[c.home]);
        let q = quat_of(&c.r);
        // the same orientation given with both quaternion signs
        let minus = UnitQuaternion::new_unchecked(-q.into_inner());
        let mut rows = Vec::new();
        for given in [q, minus] {
            let mut row = Vec::new();
            let p = Isometry3::from_parts(Translation3::from(c.t), given);
            l.push_arm(0, &p, 0.05, &mut row);
            assert_eq!(row.len(), 8);
            let m = matrix_of_quat(row[3] as f64, row[4] as f64, row[5] as f64, row[6] as f64);
            assert!(
                (m - c.r).abs().max() < 1e-6,
                "not the pose's rotation: {row:?}"
            );
            let h = l.home[0].quaternion();
            let dot = row[3] as f64 * h.i
                + row[4] as f64 * h.j
                + row[5] as f64 * h.k
                + row[6] as f64 * h.w;
            assert!(
                dot >= 0.0,
                "outside the home hemisphere: {row:?} home {h:?}"
            );
            if given.quaternion().dot(h) < 0.0 {
                flipped_seen += 1;
            }
            rows.push(row);
        }
        assert_eq!(rows[0], rows[1], "q and -q must give one row");
    }
    assert!(
        flipped_seen >= 150,
        "the sign flip was exercised {flipped_seen} times"
    );
}

#[test]
fn every_layout_round_trips_random_poses_on_both_arms_of_a_dual_rig() {
    let a = cases(4, 60);
    let b = cases(5, 60);
    for rotation in [Rotation::RotvecHome, Rotation::Rot6d, Rotation::Quat] {
        for (ca, cb) in a.iter().zip(&b) {
            // two arms with different homes, as the dual PiPER's left and right
            let l = layout(rotation, &[ca.home, cb.home]);
            let d = 4 + rotation.dims();
            assert_eq!(l.dims(), 2 * d);
            let mut row = Vec::new();
            l.push_arm(0, &pose(ca.t, &ca.r), 0.011, &mut row);
            l.push_arm(1, &pose(cb.t, &cb.r), 0.067, &mut row);
            assert_eq!(row.len(), 2 * d);
            for (k, c, w) in [(0, ca, 0.011), (1, cb, 0.067)] {
                let (back, width) = l.decode_arm(k, &row).unwrap();
                let dt = (back.translation.vector - c.t).norm();
                let dr = (matrix_of(&back.rotation) - c.r).abs().max();
                assert!(
                    dt < 1e-6 && dr < 2e-6 && (width - w).abs() < 1e-7,
                    "{rotation:?} arm {k}: {dt} {dr} {width}"
                );
            }
            assert!(l.decode_arm(2, &row).is_none(), "there is no third arm");
            assert!(l.decode_arm(1, &row[..2 * d - 1]).is_none(), "a short row");
        }
    }
}

#[test]
fn rot6d_decoding_orthonormalizes_what_a_network_outputs() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let l = layout(Rotation::Rot6d, &[Matrix3::identity()]);
    for c in cases(7, 100) {
        let (c1, c2) = (c.r.column(0).into_owned(), c.r.column(1).into_owned());
        // a first column of any length, and a second one leaning towards it:
        // Gram-Schmidt recovers the rotation exactly
        let a = c1 * rng.random_range(0.3..3.0);
        let b = c2 * rng.random_range(0.3..3.0) + c1 * rng.random_range(-0.8..0.8);
        let row: Vec<f32> = [c.t.x, c.t.y, c.t.z, a.x, a.y, a.z, b.x, b.y, b.z, 0.04]
            .iter()
            .map(|v| *v as f32)
            .collect();
        let (back, _) = l.decode_arm(0, &row).unwrap();
        let m = matrix_of(&back.rotation);
        assert!((m - c.r).abs().max() < 1e-5, "{m} vs {}", c.r);
    }
}

#[test]
fn rotation_names_parse_to_their_layouts_and_match_the_serde_names() {
    for (name, r, dims) in [
        ("rotvec_home", Rotation::RotvecHome, 3),
        ("rot6d", Rotation::Rot6d, 6),
        ("quat", Rotation::Quat, 4),
    ] {
        assert_eq!(Rotation::parse(name), Some(r), "{name}");
        assert_eq!(r.dims(), dims, "{name}");
        assert_eq!(serde_json::to_string(&r).unwrap(), format!("\"{name}\""));
        assert_eq!(
            serde_json::from_str::<Rotation>(&format!("\"{name}\"")).unwrap(),
            r
        );
    }
    for bad in ["", "rotvec", "Rot6d", "quaternion", "euler"] {
        assert_eq!(Rotation::parse(bad), None, "{bad}");
    }
    assert_eq!(Rotation::default(), Rotation::RotvecHome);
}

#[test]
fn a_row_width_names_its_rotation_for_a_given_number_of_arms() {
    // xyz 3 + rotation + gripper width 1 per arm
    for (width, arms, want) in [
        (7, 1, Some(Rotation::RotvecHome)),
        (10, 1, Some(Rotation::Rot6d)),
        (8, 1, Some(Rotation::Quat)),
        (14, 2, Some(Rotation::RotvecHome)),
        (20, 2, Some(Rotation::Rot6d)),
        (16, 2, Some(Rotation::Quat)),
        (7, 2, None),
        (9, 1, None),
        (32, 1, None),
    ] {
        assert_eq!(
            Rotation::of_row_width(width, arms),
            want,
            "{width} wide, {arms} arms"
        );
    }
    for r in Rotation::ALL {
        assert_eq!(Rotation::parse(r.name()), Some(r));
    }
}
