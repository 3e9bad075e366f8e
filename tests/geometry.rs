//! Geometry core: planes, downsampling, nearest neighbours, Chamfer, PLY, SE(3).

use glam::Vec3;
use nalgebra::{Isometry3, Matrix4, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use r2rgen::geom::{
    PlyFormat, PointCloud, RansacParams, VoxelDownsampler, chamfer, farthest_point_indices,
    fit_plane_ransac, iso_from_matrix4, iso_from_xyz_rpy, read_ply, uniform_sample_exact,
    write_ply,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    // Box-Muller
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[test]
fn plane_fit_recovers_noisy_tilted_table_with_30_percent_outliers() {
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    // a table tilted 25° about an oblique axis, 1.1 m in front of the camera
    let normal = Vector3::new(0.3, -0.8, -0.5).normalize();
    let point_on = Vector3::new(0.1, 0.2, 1.1);
    let u = normal.cross(&Vector3::x()).normalize();
    let v = normal.cross(&u);
    let mut pts = Vec::new();
    for _ in 0..7000 {
        let (a, b) = (rng.random_range(-0.5..0.5), rng.random_range(-0.4..0.4));
        let p = point_on + u * a + v * b + normal * (0.002 * gauss(&mut rng));
        pts.push(Vec3::new(p.x as f32, p.y as f32, p.z as f32));
    }
    for _ in 0..3000 {
        pts.push(Vec3::new(
            rng.random_range(-0.8..0.8),
            rng.random_range(-0.8..0.8),
            rng.random_range(0.5..2.0),
        ));
    }
    let fit = fit_plane_ransac(
        &pts,
        &RansacParams {
            inlier_threshold: 0.006,
            ..Default::default()
        },
    )
    .unwrap();
    let n = if fit.plane.normal.dot(&normal) < 0.0 {
        -fit.plane.normal
    } else {
        fit.plane.normal
    };
    let angle = n.dot(&normal).clamp(-1.0, 1.0).acos().to_degrees();
    let offset_err = fit.plane.signed_distance(point_on).abs();
    assert!(angle < 0.1, "normal off by {angle} deg");
    assert!(offset_err < 0.001, "offset off by {offset_err} m");
    assert!(
        fit.inliers >= 6900 && fit.inliers < 7300,
        "inliers {}",
        fit.inliers
    );
    // the frame built on it has z = normal and its origin on the plane
    let up = fit.plane.oriented_toward(Vector3::zeros());
    let cam_from_world = up.frame(point_on, Vector3::x());
    let z = cam_from_world.rotation * Vector3::z();
    assert!((z - up.normal).norm() < 1e-12);
    assert!(up.signed_distance(cam_from_world.translation.vector).abs() < 1e-12);
    assert!(
        up.signed_distance(Vector3::zeros()) > 0.0,
        "normal must point to the camera side"
    );
}

#[test]
fn plane_fit_rejects_degenerate_input() {
    assert!(fit_plane_ransac(&[Vec3::ZERO, Vec3::X], &RansacParams::default()).is_err());
    let line: Vec<Vec3> = (0..50).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect();
    assert!(fit_plane_ransac(&line, &RansacParams::default()).is_err());
}

#[test]
fn voxel_keeps_first_point_per_voxel_in_input_order() {
    let pts = vec![
        Vec3::new(0.001, 0.001, 0.001), // voxel (0,0,0): kept
        Vec3::new(0.004, 0.002, 0.0),   // (0,0,0): dropped
        Vec3::new(0.006, 0.0, 0.0),     // (1,0,0): kept
        Vec3::new(-0.001, 0.0, 0.0),    // (-1,0,0): kept (floor, not truncation)
        Vec3::new(f32::NAN, 0.0, 0.0),  // dropped
        Vec3::new(0.009, 0.004, 0.0),   // (1,0,0): dropped
        Vec3::new(0.0, 0.0, 0.0051),    // (0,0,1): kept
        Vec3::new(0.001, 0.001, 0.001), // duplicate of the first: dropped
    ];
    let rgb: Vec<[u8; 3]> = (0..pts.len() as u8).map(|i| [i, i, i]).collect();
    let cloud = PointCloud {
        xyz: pts.clone(),
        rgb: Some(rgb),
    };
    let mut vd = VoxelDownsampler::new();
    let mut out = PointCloud::new();
    vd.downsample(&cloud, 0.005, &mut out).unwrap();
    assert_eq!(out.xyz, vec![pts[0], pts[2], pts[3], pts[6]]);
    assert_eq!(
        out.rgb.as_ref().unwrap(),
        &vec![[0; 3], [2; 3], [3; 3], [6; 3]]
    );
    // reuse gives the same answer (scratch cleared between calls)
    vd.downsample(&cloud, 0.005, &mut out).unwrap();
    assert_eq!(out.len(), 4);
    // a far outlier switches to the sparse path with the same rule
    let mut wide = cloud.clone();
    wide.push(Vec3::new(900.0, -900.0, 900.0), Some([9; 3]));
    vd.downsample(&wide, 0.005, &mut out).unwrap();
    assert_eq!(out.len(), 5);
    assert_eq!(out.xyz[4], Vec3::new(900.0, -900.0, 900.0));
    assert!(vd.downsample(&cloud, 0.0, &mut out).is_err());
}

#[test]
fn voxel_matches_a_brute_force_reference_on_random_clouds() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let pts: Vec<Vec3> = (0..20_000)
        .map(|_| {
            Vec3::new(
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.2..0.2),
                rng.random_range(0.4..1.0),
            )
        })
        .collect();
    let mut seen = std::collections::HashSet::new();
    let expected: Vec<Vec3> = pts
        .iter()
        .copied()
        .filter(|p| {
            seen.insert((
                (p.x / 0.01).floor() as i64,
                (p.y / 0.01).floor() as i64,
                (p.z / 0.01).floor() as i64,
            ))
        })
        .collect();
    let mut out = PointCloud::new();
    VoxelDownsampler::new()
        .downsample(&PointCloud::from_xyz(pts), 0.01, &mut out)
        .unwrap();
    assert_eq!(out.xyz, expected);
}

#[test]
fn uniform_sample_takes_distinct_points_or_pads_with_zeros() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let cloud = PointCloud::from_xyz(
        (0..100)
            .map(|i| Vec3::new(i as f32 + 1.0, 0.0, 0.0))
            .collect(),
    );
    let mut scratch = Vec::new();
    let mut out = PointCloud::new();
    uniform_sample_exact(&cloud, 40, &mut rng, &mut scratch, &mut out);
    assert_eq!(out.len(), 40);
    let mut xs: Vec<i32> = out.xyz.iter().map(|p| p.x as i32).collect();
    xs.sort();
    xs.dedup();
    assert_eq!(xs.len(), 40, "points must be distinct");
    // short input: all points kept, zero-padded, shuffled
    uniform_sample_exact(&cloud, 250, &mut rng, &mut scratch, &mut out);
    assert_eq!(out.len(), 250);
    assert_eq!(out.xyz.iter().filter(|p| **p == Vec3::ZERO).count(), 150);
    let kept: std::collections::HashSet<i32> = out
        .xyz
        .iter()
        .filter(|p| p.x > 0.0)
        .map(|p| p.x as i32)
        .collect();
    assert_eq!(kept.len(), 100);
    assert!(
        out.xyz[..100].contains(&Vec3::ZERO),
        "padding must be shuffled in"
    );
    // every point is equally likely: each of 10 points chosen ~half the time when taking 5
    let small = PointCloud::from_xyz((0..10).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect());
    let mut counts = [0usize; 10];
    for _ in 0..4000 {
        uniform_sample_exact(&small, 5, &mut rng, &mut scratch, &mut out);
        for p in &out.xyz {
            counts[p.x as usize] += 1;
        }
    }
    for c in counts {
        assert!((1800..2200).contains(&c), "counts {counts:?}");
    }
    // same seed, same sample
    let run = |seed| {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let mut o = PointCloud::new();
        uniform_sample_exact(&cloud, 30, &mut r, &mut Vec::new(), &mut o);
        o
    };
    assert_eq!(run(5), run(5));
    assert_ne!(run(5), run(6));
}

#[test]
fn farthest_point_sampling_picks_the_extremes() {
    // a square's corners plus inner points: FPS from a corner takes the opposite corner next
    let pts = vec![
        Vec3::new(0.0, 0.0, 0.0),
        Vec3::new(0.5, 0.5, 0.0),
        Vec3::new(1.0, 1.0, 0.0),
        Vec3::new(1.0, 0.0, 0.0),
        Vec3::new(0.4, 0.6, 0.0),
        Vec3::new(0.0, 1.0, 0.0),
    ];
    assert_eq!(
        farthest_point_indices(&pts, 4, 0).unwrap(),
        vec![0, 2, 3, 5]
    );
    assert_eq!(farthest_point_indices(&pts, 5, 0).unwrap()[4], 1);
    assert_eq!(farthest_point_indices(&pts, 99, 0).unwrap().len(), 6);
    assert!(farthest_point_indices(&pts, 2, 6).is_err());
}

#[test]
fn chamfer_of_hand_computed_sets() {
    let a = vec![Vec3::new(0.0, 0.0, 0.0), Vec3::new(1.0, 0.0, 0.0)];
    let b = vec![
        Vec3::new(0.0, 0.1, 0.0),
        Vec3::new(1.0, 0.0, 0.3),
        Vec3::new(5.0, 0.0, 0.0),
    ];
    let c = chamfer(&a, &b, 0.2).unwrap();
    // a→b: 0.1, 0.3; b→a: 0.1, 0.3, 4.0
    assert!((c.mean_ab - 0.2).abs() < 1e-6);
    assert!((c.median_ab - 0.2).abs() < 1e-6);
    assert!((c.mean_ba - 4.4 / 3.0).abs() < 1e-6);
    assert!((c.median_ba - 0.3).abs() < 1e-6);
    assert!((c.mean - 0.5 * (0.2 + 4.4 / 3.0)).abs() < 1e-6);
    assert!((c.within_ab - 0.5).abs() < 1e-12);
    assert!((c.within_ba - 1.0 / 3.0).abs() < 1e-12);
    let same = chamfer(&b, &b, 0.0).unwrap();
    assert_eq!((same.mean, same.within_ab), (0.0, 1.0));
    assert!(chamfer(&a, &[], 0.1).is_err());
}

fn sample_cloud(coloured: bool) -> PointCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let mut c = PointCloud::with_capacity(0, coloured);
    for i in 0..500 {
        let p = Vec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(0.0..3.0),
        );
        c.push(p, Some([i as u8, (i * 7) as u8, 255 - i as u8]));
    }
    c
}

#[test]
fn ply_round_trips_in_every_format() {
    let dir = tempfile::tempdir().unwrap();
    for coloured in [false, true] {
        for fmt in [
            PlyFormat::Ascii,
            PlyFormat::BinaryLittleEndian,
            PlyFormat::BinaryBigEndian,
        ] {
            let c = sample_cloud(coloured);
            let path = dir.path().join(format!("c_{coloured}_{fmt:?}.ply"));
            write_ply(&path, &c, fmt).unwrap();
            let back = read_ply(&path).unwrap();
            assert_eq!(back, c, "{fmt:?} coloured={coloured}");
        }
    }
    // no temporary file left behind
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert!(
        names
            .iter()
            .all(|n| n.ends_with(".ply") && !n.starts_with('.')),
        "{names:?}"
    );
}

#[test]
fn ply_reads_foreign_layouts_and_rejects_broken_files() {
    let dir = tempfile::tempdir().unwrap();
    // double coordinates, extra properties, a face element before the vertices
    let text = "ply\nformat ascii 1.0\ncomment other tool\nelement face 1\nproperty list uchar int vertex_indices\n\
                element vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty float nx\n\
                property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n3 0 1 1\n\
                1.5 2 3 0 10 20 30\n-1 -2 -3.25 1 1 2 3\n";
    let p = dir.path().join("foreign.ply");
    std::fs::write(&p, text).unwrap();
    let c = read_ply(&p).unwrap();
    assert_eq!(
        c.xyz,
        vec![Vec3::new(1.5, 2.0, 3.0), Vec3::new(-1.0, -2.0, -3.25)]
    );
    assert_eq!(c.rgb.unwrap(), vec![[10, 20, 30], [1, 2, 3]]);
    // truncated binary body names the element
    let good = dir.path().join("good.ply");
    write_ply(&good, &sample_cloud(false), PlyFormat::BinaryLittleEndian).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.path().join("cut.ply");
    std::fs::write(&cut, &bytes[..bytes.len() - 7]).unwrap();
    let e = read_ply(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.ply") && e.contains("vertex"), "{e}");
    let no_z = dir.path().join("noz.ply");
    std::fs::write(&no_z, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n").unwrap();
    assert!(
        read_ply(&no_z)
            .unwrap_err()
            .to_string()
            .contains("x, y or z")
    );
    assert!(read_ply(&dir.path().join("missing.ply")).is_err());
}

#[test]
fn matrix4_import_refuses_non_rigid_matrices() {
    let iso = iso_from_xyz_rpy([0.1, -0.2, 0.3], [0.4, -0.5, 0.6]);
    let back = iso_from_matrix4(&iso.to_homogeneous()).unwrap();
    assert!((back.to_homogeneous() - iso.to_homogeneous()).abs().max() < 1e-12);
    let mut scaled = iso.to_homogeneous();
    scaled[(0, 0)] *= 1.1;
    assert!(iso_from_matrix4(&scaled).is_err());
    let mut nan = iso.to_homogeneous();
    nan[(1, 3)] = f64::NAN;
    assert!(iso_from_matrix4(&nan).is_err());
    let mut reflect = Matrix4::identity();
    reflect[(2, 2)] = -1.0;
    assert!(iso_from_matrix4(&reflect).is_err());
}

#[test]
fn matrix4_import_keeps_half_turns() {
    // a wrist camera looking down at an object: cam_from_obj turns by π
    // about an axis in the image plane; an iterative polar decomposition
    // started at the identity returns the identity there
    for axis in [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.6, -0.8, 0.0],
        [0.3, 0.4, 0.866],
    ] {
        let a = nalgebra::Unit::new_normalize(nalgebra::Vector3::from(axis));
        for angle in [std::f64::consts::PI, std::f64::consts::PI - 1e-7, 3.0] {
            let iso = nalgebra::Isometry3::from_parts(
                nalgebra::Translation3::new(0.1, 0.2, 0.3),
                nalgebra::UnitQuaternion::from_axis_angle(&a, angle),
            );
            // through 9-decimal text, as poses/<id>/<frame>.txt stores it
            let m = iso
                .to_homogeneous()
                .map(|v| format!("{v:.9}").parse::<f64>().unwrap());
            let back = iso_from_matrix4(&m).unwrap();
            let (dt, dr) = r2rgen::geom::pose_error(&iso, &back);
            assert!(
                dt < 1e-8 && dr < 1e-7,
                "axis {axis:?} angle {angle}: {dt} {dr}"
            );
        }
    }
}

#[test]
fn cloud_transforms_move_points_between_frames() {
    let cam_from_obj = iso_from_xyz_rpy([0.0, 0.0, 1.0], [0.0, 0.0, std::f64::consts::FRAC_PI_2]);
    let mut c = PointCloud::from_xyz(vec![Vec3::X]);
    c.transform_in_place(&cam_from_obj);
    assert!((c.xyz[0] - Vec3::new(0.0, 1.0, 1.0)).length() < 1e-6);
    let mut world = PointCloud::with_capacity(4, true);
    world.extend_transformed(
        &PointCloud::from_xyz(vec![Vec3::X, Vec3::Y]),
        &cam_from_obj,
        [1, 2, 3],
    );
    assert_eq!(world.len(), 2);
    assert_eq!(world.rgb.as_ref().unwrap(), &vec![[1, 2, 3]; 2]);
    assert!(world.is_consistent());
    world.clear();
    assert!(world.is_empty() && world.xyz.capacity() >= 2);
}

fn iso_strategy() -> impl Strategy<Value = Isometry3<f64>> {
    (
        prop::array::uniform3(-2.0f64..2.0),
        prop::array::uniform3(-3.1f64..3.1),
    )
        .prop_map(|(t, r)| iso_from_xyz_rpy(t, r))
}

proptest! {
    #[test]
    fn composition_is_associative_and_names_cancel(a_from_b in iso_strategy(), b_from_c in iso_strategy(), p in prop::array::uniform3(-1.0f64..1.0)) {
        let p_c = nalgebra::Point3::from(Vector3::from(p));
        let a_from_c = a_from_b * b_from_c;
        let direct = a_from_c * p_c;
        let stepwise = a_from_b * (b_from_c * p_c);
        prop_assert!((direct - stepwise).norm() < 1e-12);
        // inverse: c_from_a * a_from_c = identity
        let id = a_from_c.inverse() * a_from_c;
        prop_assert!(id.translation.vector.norm() < 1e-12 && id.rotation.angle() < 1e-9);
        // the f32 batch path agrees with the f64 pose
        let mut cloud = PointCloud::from_xyz(vec![Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32)]);
        cloud.transform_in_place(&a_from_c);
        let q = cloud.xyz[0];
        prop_assert!((Vector3::new(q.x as f64, q.y as f64, q.z as f64) - direct.coords).norm() < 2e-6);
    }

    #[test]
    fn rpy_round_trips(r in -3.1f64..3.1, p in -1.5f64..1.5, y in -3.1f64..3.1) {
        let iso = iso_from_xyz_rpy([0.0; 3], [r, p, y]);
        let [r2, p2, y2] = r2rgen::geom::rpy_from_rotation(&iso.rotation);
        let back = Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_euler_angles(r2, p2, y2));
        prop_assert!(back.rotation.angle_to(&iso.rotation) < 1e-9);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn the_two_thread_voxel_grid_equals_the_serial_one(
        seed in 0u64..1000,
        n in 20_000usize..60_000,
        spread in 0.05f32..3.0,
        size in 0.002f32..0.02,
        repeat in 0usize..3,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut xyz: Vec<Vec3> = (0..n)
            .map(|_| Vec3::new(rng.random_range(-spread..spread), rng.random_range(-spread..spread), rng.random_range(0.3..0.3 + spread)))
            .collect();
        // the second half revisits voxels of the first (the case the merge must drop)
        for k in 0..repeat * n / 4 {
            let i = k % (n / 2);
            let j = n / 2 + (k * 7919) % (n / 2);
            xyz[j] = xyz[i] + Vec3::splat(size * 0.1);
        }
        xyz[n / 3] = Vec3::new(f32::NAN, 0.0, 1.0);
        let rgb = (0..n).map(|i| [(i % 251) as u8, (i % 13) as u8, 7]).collect();
        let cloud = PointCloud { xyz, rgb: Some(rgb) };
        let (mut a, mut b) = (PointCloud::new(), PointCloud::new());
        let mut d = VoxelDownsampler::new();
        d.downsample(&cloud, size, &mut a).unwrap();
        d.downsample_par(&cloud, size, &mut b).unwrap();
        prop_assert_eq!(&a, &b);
        // and again on the same downsampler (its bitsets were cleared)
        d.downsample_par(&cloud, size, &mut b).unwrap();
        prop_assert_eq!(&a, &b);
        prop_assert!(a.len() < n);
    }
}

#[test]
fn state_rows_decode_half_turns_in_every_rotation_layout() {
    use r2rgen::dataset::{Rotation, StateLayout};
    // the tool pointing down is a half turn about x from the base frame
    let tool_down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    for rotation in [Rotation::RotvecHome, Rotation::Rot6d, Rotation::Quat] {
        let layout = StateLayout {
            rotation,
            home: vec![UnitQuaternion::identity()],
        };
        for r in [
            tool_down,
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI),
            tool_down * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7),
        ] {
            let pose = Isometry3::from_parts(Translation3::new(0.3, -0.1, 0.2), r);
            let mut row = Vec::new();
            layout.push_arm(0, &pose, 0.04, &mut row);
            let (back, w) = layout.decode_arm(0, &row).unwrap();
            let (dt, dr) = r2rgen::geom::pose_error(&pose, &back);
            assert!(
                dt < 1e-6 && dr < 1e-5 && (w - 0.04).abs() < 1e-6,
                "{rotation:?}: {dt} {dr}"
            );
        }
    }
}
