//! Depth rendering and the sensor model against analytic depth.

use nalgebra::Vector3;
use r2rgen::camera::{DepthImage, DepthRange, PinholeIntrinsics, builtin_profile};
use r2rgen::geom::{iso_from_xyz_rpy, look_at};
use r2rgen::robot::TriMesh;
use r2rgen::sim::{NO_BODY, RenderTarget, SensorModel, TriangleSoup, render};

const GREY: [u8; 3] = [200, 200, 200];

fn femto() -> (PinholeIntrinsics, DepthRange) {
    let p = builtin_profile("femto_bolt_nfov").unwrap();
    (p.intrinsics, p.depth_range)
}

/// Ray of pixel (u, v) in the optical frame (z = 1).
fn ray(k: &PinholeIntrinsics, u: u32, v: u32) -> Vector3<f64> {
    Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0)
}

#[test]
fn tilted_plane_depth_matches_ray_plane_intersection_to_1mm() {
    let (k, range) = femto();
    // a 4 m x 4 m floor slab (top at z = 0), seen obliquely from 1.1 m up
    let mut soup = TriangleSoup::default();
    soup.push_mesh(
        &TriMesh::cuboid([4.0, 4.0, 0.02]),
        &iso_from_xyz_rpy([0.0, 0.0, -0.01], [0.0; 3]),
        1,
        GREY,
    );
    let world_from_cam = look_at(
        Vector3::new(-0.6, 0.2, 1.1),
        Vector3::new(0.5, -0.1, 0.0),
        Vector3::z(),
    )
    .unwrap();
    let cam_from_world = world_from_cam.inverse();
    let mut t = RenderTarget::new(k.width, k.height);
    render(&soup, &cam_from_world, &k, 0.05, &mut t);
    // the plane z_world = 0 in the camera frame: n·p + d = 0
    let n = cam_from_world.rotation * Vector3::z();
    let d = -n.dot(&cam_from_world.translation.vector);
    let (mut hit, mut worst) = (0, 0.0f64);
    for v in 0..k.height {
        for u in 0..k.width {
            let r = ray(&k, u, v);
            let denom = n.dot(&r);
            let i = (v * k.width + u) as usize;
            if denom.abs() < 1e-9 || -d / denom <= 0.0 {
                continue;
            }
            let z = -d / denom; // depth along the optical axis (ray z = 1)
            let p_world = world_from_cam * nalgebra::Point3::from(r * z);
            if p_world.x.abs() > 1.99 || p_world.y.abs() > 1.99 {
                continue;
            }
            assert_eq!(t.body[i], 1, "pixel ({u},{v}) sees the plane");
            worst = worst.max((t.depth[i] as f64 - z).abs());
            hit += 1;
        }
    }
    assert!(hit > 200_000, "{hit} pixels on the plane");
    assert!(worst < 1e-3, "worst depth error {worst} m");
    // noise off, range applied: the sensor returns that depth to the millimetre
    let img = SensorModel::exact(range).capture(&t, 0);
    let DepthImage::Millimetres { data, .. } = &img else {
        panic!()
    };
    for (i, mm) in data.iter().enumerate() {
        let z = t.depth[i];
        if z.is_finite() && range.contains(z) {
            assert!(
                (*mm as f32 - z * 1000.0).abs() <= 0.5 + 1e-3,
                "pixel {i}: {mm} mm vs {z} m"
            );
        } else {
            assert_eq!(*mm, 0);
        }
    }
}

#[test]
fn box_in_front_of_a_wall_has_analytic_depth_and_ids() {
    let (k, _) = femto();
    // camera at the origin looking along +x of the world; optical frame: z = world x
    let world_from_cam = look_at(Vector3::zeros(), Vector3::x(), Vector3::z()).unwrap();
    let cam_from_world = world_from_cam.inverse();
    let mut soup = TriangleSoup::default();
    soup.push_mesh(
        &TriMesh::cuboid([0.1, 3.0, 3.0]),
        &iso_from_xyz_rpy([2.05, 0.0, 0.0], [0.0; 3]),
        1,
        GREY,
    ); // wall face at x = 2
    let (bx, by, bz) = (1.2, 0.1, -0.05);
    let (sx, sy, sz) = (0.2, 0.3, 0.25);
    soup.push_mesh(
        &TriMesh::cuboid([sx, sy, sz]),
        &iso_from_xyz_rpy([bx, by, bz], [0.0; 3]),
        2,
        GREY,
    ); // front face at x = 1.1
    let mut t = RenderTarget::new(k.width, k.height);
    render(&soup, &cam_from_world, &k, 0.05, &mut t);
    let mut counted = [0usize; 3];
    for v in 0..k.height {
        for u in 0..k.width {
            let r_cam = ray(&k, u, v);
            let r = world_from_cam.rotation * r_cam; // world direction with r.x = 1 (optical z = world x)
            let i = (v * k.width + u) as usize;
            // where the ray meets the box's front plane x = bx - sx/2
            let xf = bx - sx / 2.0;
            let (y, z) = (r.y * xf / r.x, r.z * xf / r.x);
            let margin = 2.0 * xf / k.fx; // two pixels at that depth
            let inside = (y - by).abs() < sy / 2.0 - margin && (z - bz).abs() < sz / 2.0 - margin;
            let outside = (y - by).abs() > sy / 2.0 + margin || (z - bz).abs() > sz / 2.0 + margin;
            if inside {
                assert_eq!(t.body[i], 2, "({u},{v}) should see the box");
                assert!(
                    (t.depth[i] as f64 - xf).abs() < 1e-3,
                    "box depth {} vs {xf}",
                    t.depth[i]
                );
                counted[2] += 1;
            } else if outside && (r.y * 2.0).abs() < 1.45 && (r.z * 2.0).abs() < 1.45 {
                assert_eq!(t.body[i], 1, "({u},{v}) should see the wall");
                assert!((t.depth[i] as f64 - 2.0).abs() < 1e-3);
                counted[1] += 1;
            }
            if t.body[i] == NO_BODY {
                counted[0] += 1;
                assert!(t.depth[i].is_infinite());
            }
        }
    }
    assert!(counted[2] > 2000 && counted[1] > 100_000, "{counted:?}");
}

#[test]
fn triangles_crossing_the_near_plane_are_clipped_not_dropped() {
    let (k, _) = femto();
    // a floor that starts behind the camera: without clipping its big triangles would vanish
    let mut soup = TriangleSoup::default();
    soup.push_mesh(
        &TriMesh::cuboid([20.0, 20.0, 0.02]),
        &iso_from_xyz_rpy([0.0, 0.0, -0.01], [0.0; 3]),
        3,
        GREY,
    );
    let world_from_cam = look_at(
        Vector3::new(0.0, 0.0, 1.0),
        Vector3::new(1.0, 0.0, 0.3),
        Vector3::z(),
    )
    .unwrap();
    let mut t = RenderTarget::new(k.width, k.height);
    render(&soup, &world_from_cam.inverse(), &k, 0.05, &mut t);
    // the lower image rows see the floor
    let bottom = &t.body[((k.height - 1) * k.width) as usize..];
    assert!(bottom.iter().all(|b| *b == 3));
}

fn plane_at(distance: f64) -> (RenderTarget, PinholeIntrinsics) {
    let (k, _) = femto();
    let mut soup = TriangleSoup::default();
    soup.push_mesh(
        &TriMesh::cuboid([0.02, 6.0, 6.0]),
        &iso_from_xyz_rpy([distance + 0.01, 0.0, 0.0], [0.0; 3]),
        1,
        GREY,
    );
    let world_from_cam = look_at(Vector3::zeros(), Vector3::x(), Vector3::z()).unwrap();
    let mut t = RenderTarget::new(k.width, k.height);
    render(&soup, &world_from_cam.inverse(), &k, 0.05, &mut t);
    (t, k)
}

#[test]
fn sensor_noise_has_the_configured_spread_and_is_seeded() {
    let (t, _) = plane_at(1.0);
    let s = SensorModel::default();
    let a = s.capture(&t, 7);
    let b = s.capture(&t, 7);
    let c = s.capture(&t, 8);
    assert_eq!(a, b, "same seed, same image");
    assert_ne!(a, c);
    let DepthImage::Millimetres { data, .. } = &a else {
        panic!()
    };
    let errs: Vec<f64> = data
        .iter()
        .zip(&t.depth)
        .filter(|(d, _)| **d > 0)
        .map(|(d, z)| *d as f64 - *z as f64 * 1000.0)
        .collect();
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let std =
        (errs.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / errs.len() as f64).sqrt();
    // 1.5 mm at 1 m (fronto-parallel plane: z = 1 at the centre, up to ~1.16 at the corners),
    // plus the 1 mm quantisation (0.29 mm in quadrature)
    assert!(mean.abs() < 0.05, "bias {mean} mm");
    assert!((1.5..1.9).contains(&std), "noise std {std} mm");
}

#[test]
fn flying_pixels_are_dropped_only_at_depth_discontinuities() {
    let (k, range) = femto();
    let world_from_cam = look_at(Vector3::zeros(), Vector3::x(), Vector3::z()).unwrap();
    let mut soup = TriangleSoup::default();
    soup.push_mesh(
        &TriMesh::cuboid([0.02, 6.0, 6.0]),
        &iso_from_xyz_rpy([2.01, 0.0, 0.0], [0.0; 3]),
        1,
        GREY,
    );
    soup.push_mesh(
        &TriMesh::cuboid([0.2, 0.4, 0.4]),
        &iso_from_xyz_rpy([1.0, 0.0, 0.0], [0.0; 3]),
        2,
        GREY,
    );
    let mut t = RenderTarget::new(k.width, k.height);
    render(&soup, &world_from_cam.inverse(), &k, 0.05, &mut t);
    let s = SensorModel {
        edge_drop_prob: 1.0,
        noise_at_1m_m: 0.0,
        range,
        ..Default::default()
    };
    let DepthImage::Millimetres { data, .. } = s.capture(&t, 1) else {
        panic!()
    };
    let w = k.width as usize;
    let mut dropped = 0;
    for v in 1..k.height as usize - 1 {
        for u in 1..w - 1 {
            let i = v * w + u;
            let edge = [i - 1, i + 1, i - w, i + w]
                .iter()
                .any(|j| t.body[*j] != t.body[i]);
            if edge {
                assert_eq!(data[i], 0, "edge pixel ({u},{v}) kept");
                dropped += 1;
            } else {
                assert!(data[i] > 0, "interior pixel ({u},{v}) dropped");
            }
        }
    }
    assert!(dropped > 400, "{dropped}");
}
