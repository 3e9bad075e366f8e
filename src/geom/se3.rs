//! SE(3) helpers on nalgebra: URDF-style xyz/rpy, 4x4 matrices, pose errors,
//! conversion to `f32` affine maps for point batches.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::GeomError;

/// Builds `parent_from_child` from a URDF origin: translation `xyz` (metres)
/// and fixed-axis roll-pitch-yaw `rpy` (radians), `R = Rz(yaw) * Ry(pitch) * Rx(roll)`.
pub fn iso_from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

/// Roll-pitch-yaw (radians, URDF convention, see [`iso_from_xyz_rpy`]) of a rotation.
pub fn rpy_from_rotation(rotation: &UnitQuaternion<f64>) -> [f64; 3] {
    let (r, p, y) = rotation.euler_angles();
    [r, p, y]
}

/// Converts a homogeneous 4x4 matrix (`a_from_b`, metres) into an isometry,
/// refusing matrices that are not rigid: non-finite entries, a last row other
/// than `0 0 0 1`, or a rotation block that is not orthonormal with
/// determinant +1 (tolerance 1e-4, so matrices printed with 6 digits pass).
/// The rotation is re-orthonormalised.
pub fn iso_from_matrix4(m: &Matrix4<f64>) -> Result<Isometry3<f64>, GeomError> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(GeomError::NotRigid("non-finite entry".into()));
    }
    let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > 1e-6 {
        return Err(GeomError::NotRigid(format!(
            "last row is {last:?}, expected [0, 0, 0, 1]"
        )));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let orth = (r.transpose() * r - Matrix3::identity()).abs().max();
    if orth > 1e-4 {
        return Err(GeomError::NotRigid(format!(
            "rotation block is not orthonormal (|RᵀR - I| = {orth:.2e})"
        )));
    }
    if r.determinant() < 0.0 {
        return Err(GeomError::NotRigid(
            "rotation block is a reflection (det < 0)".into(),
        ));
    }
    // not `Rotation3::from_matrix`: that iterates from the identity and
    // stays there for a half turn (a wrist camera looking down at an
    // object), whose gradient from the identity is zero
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let rot = UnitQuaternion::new_normalize(q.into_inner());
    Ok(Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        rot,
    ))
}

/// Translation error (metres) and rotation error (radians, angle of
/// `a⁻¹ b`) between two poses expressed in the same frame.
pub fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let dt = (a.translation.vector - b.translation.vector).norm();
    let dr = a.rotation.angle_to(&b.rotation);
    (dt, dr)
}

/// `frame_from_cam` for an optical camera frame (z forward, x right, y down)
/// at `eye` looking at `target`, with image "up" as close as possible to
/// `up` (all three in the parent frame, metres). Fails when the view
/// direction is parallel to `up` or `eye == target`.
pub fn look_at(
    eye: Vector3<f64>,
    target: Vector3<f64>,
    up: Vector3<f64>,
) -> Result<Isometry3<f64>, GeomError> {
    let z = target - eye;
    if z.norm() < 1e-9 {
        return Err(GeomError::InvalidArgument {
            name: "look_at",
            why: "eye equals target".into(),
        });
    }
    let z = z.normalize();
    let x = z.cross(&up);
    if x.norm() < 1e-9 {
        return Err(GeomError::InvalidArgument {
            name: "look_at",
            why: "view direction is parallel to up".into(),
        });
    }
    let x = x.normalize();
    let y = z.cross(&x);
    let r = Matrix3::from_columns(&[x, y, z]);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(Translation3::from(eye), rot))
}

/// The `f32` affine map of an isometry, for transforming batches of points.
pub fn affine_f32(a_from_b: &Isometry3<f64>) -> glam::Affine3A {
    let r = a_from_b.rotation.to_rotation_matrix();
    let m = r.matrix();
    let t = a_from_b.translation.vector;
    let col = |j: usize| glam::Vec3A::new(m[(0, j)] as f32, m[(1, j)] as f32, m[(2, j)] as f32);
    glam::Affine3A::from_cols(
        col(0),
        col(1),
        col(2),
        glam::Vec3A::new(t.x as f32, t.y as f32, t.z as f32),
    )
}
