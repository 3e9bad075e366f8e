//! Camera model: profiles, depth ↔ cloud, projection, mounts.

use glam::Vec3;
use nalgebra::Vector3;
use r2rgen::camera::{CameraMount, CameraProfile, DepthImage, DepthUnprojector, builtin_profile};
use r2rgen::geom::{PointCloud, iso_from_xyz_rpy};

#[test]
fn femto_bolt_profile_has_the_published_nfov_numbers() {
    let p = builtin_profile("femto_bolt_nfov").unwrap();
    let k = p.intrinsics;
    assert_eq!((k.width, k.height), (640, 576));
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (505.3, 505.2, 338.7, 325.5));
    assert_eq!((p.depth_range.min_m, p.depth_range.max_m), (0.5, 3.86));
    // pinhole field of view of these intrinsics: 64.6 x 59.2 degrees (the
    // vendor's nominal 75 x 65 includes the lens distortion of the raw sensor)
    let (h, v) = k.fov();
    let h_ref = (338.7f64 / 505.3).atan() + ((640.0 - 338.7f64) / 505.3).atan();
    let v_ref = (325.5f64 / 505.2).atan() + ((576.0 - 325.5f64) / 505.2).atan();
    assert!(
        (h - h_ref).abs() < 1e-12 && (v - v_ref).abs() < 1e-12,
        "fov {h} {v}"
    );
    assert!((h.to_degrees() - 64.6).abs() < 0.1 && (v.to_degrees() - 59.2).abs() < 0.1);
    // the shipped file and the built-in copy are the same profile
    let file = CameraProfile::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/cameras/femto_bolt_nfov.toml"
    )))
    .unwrap();
    assert_eq!(file, p);
}

#[test]
fn profile_errors_name_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, "name = \"x\"\n[intrinsics]\nwidth = 640\nheight = 0\nfx = 500.0\nfy = 500.0\ncx = 320.0\ncy = 240.0\n[depth_range]\nmin_m = 0.5\nmax_m = 3.0\n").unwrap();
    let e = CameraProfile::load(&path).unwrap_err().to_string();
    assert!(
        e.contains("bad.toml") && e.contains("intrinsics") && e.contains("height"),
        "{e}"
    );
    std::fs::write(&path, "name = \"x\"\n[intrinsics]\nwidth = 640\nheight = 480\nfx = 500.0\nfy = 500.0\ncx = 320.0\ncy = 240.0\n[depth_range]\nmin_m = 3.0\nmax_m = 0.5\n").unwrap();
    let e = CameraProfile::load(&path).unwrap_err().to_string();
    assert!(e.contains("depth_range"), "{e}");
    std::fs::write(&path, "name = \"x\"\nfocal = 3\n").unwrap();
    let e = CameraProfile::load(&path).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("focal"), "{e}");
    assert!(
        builtin_profile("nope")
            .unwrap_err()
            .to_string()
            .contains("femto_bolt_nfov")
    );
}

#[test]
fn depth_to_cloud_and_back_hits_the_same_pixels() {
    let p = builtin_profile("femto_bolt_nfov").unwrap();
    let k = p.intrinsics;
    let (w, h) = (k.width, k.height);
    // a slanted plane: depth grows with v, some pixels out of range, some with no return
    let mut data = vec![0u16; (w * h) as usize];
    for v in 0..h {
        for u in 0..w {
            let d = 400 + (v * 3) + (u % 7);
            data[(v * w + u) as usize] = if (u + v) % 11 == 0 { 0 } else { d as u16 };
        }
    }
    let img = DepthImage::Millimetres {
        width: w,
        height: h,
        data: data.clone(),
    };
    let un = DepthUnprojector::new(k, p.depth_range);
    let mut cloud = PointCloud::new();
    un.unproject(&img, &mut cloud).unwrap();
    let expected = data.iter().filter(|d| **d >= 500 && **d <= 3860).count();
    assert_eq!(cloud.len(), expected);
    // every point projects back to a pixel whose depth is the point's z
    for pt in cloud.xyz.iter().step_by(97) {
        let (u, v, z) = k.project_to_pixel(*pt).unwrap();
        let d = img.depth_m(u, v).unwrap();
        assert!((d - z).abs() < 1e-6, "pixel ({u},{v}) depth {d} vs z {z}");
        let (uf, vf, _) = k.project(*pt).unwrap();
        assert!((uf - u as f32).abs() < 1e-3 && (vf - v as f32).abs() < 1e-3);
    }
    // metres give the same cloud
    let metres = DepthImage::Metres {
        width: w,
        height: h,
        data: data.iter().map(|d| *d as f32 * 1e-3).collect(),
    };
    let mut cloud_m = PointCloud::new();
    un.unproject(&metres, &mut cloud_m).unwrap();
    assert_eq!(cloud_m.len(), cloud.len());
    let worst = cloud
        .xyz
        .iter()
        .zip(&cloud_m.xyz)
        .map(|(a, b)| (*a - *b).length())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-6, "{worst}");
    // the principal point back-projects onto the optical axis
    let c = k.unproject(k.cx, k.cy, 2.0);
    assert!((c - Vec3::new(0.0, 0.0, 2.0)).length() < 1e-6);
    // wrong size is refused
    let small = DepthImage::Millimetres {
        width: 320,
        height: 288,
        data: vec![0; 320 * 288],
    };
    assert!(un.unproject(&small, &mut cloud).is_err());
    // points behind the camera or outside the image do not project
    assert!(k.project_to_pixel(Vec3::new(0.0, 0.0, -1.0)).is_none());
    assert!(k.project_to_pixel(Vec3::new(5.0, 0.0, 1.0)).is_none());
}

#[test]
fn mounts_give_world_from_cam() {
    let world_from_base = iso_from_xyz_rpy([1.0, 2.0, 0.0], [0.0, 0.0, 0.5]);
    let world_from_ee = iso_from_xyz_rpy([0.3, 0.1, 0.9], [3.0, 0.1, -0.2]);
    let base_from_cam = iso_from_xyz_rpy([0.0, 0.3, 1.4], [-2.0, 0.0, -1.6]);
    let ext = CameraMount::Exterior { base_from_cam };
    let got = ext.world_from_cam(&world_from_base, &world_from_ee);
    assert!(
        (got.to_homogeneous() - (world_from_base * base_from_cam).to_homogeneous())
            .abs()
            .max()
            < 1e-12
    );
    let ee_from_cam = iso_from_xyz_rpy([0.0, 0.08, 0.03], [0.0; 3]);
    let wrist = CameraMount::Wrist { ee_from_cam };
    let got = wrist.world_from_cam(&world_from_base, &world_from_ee);
    let origin = got * nalgebra::Point3::origin();
    let expected = world_from_ee * nalgebra::Point3::from(Vector3::new(0.0, 0.08, 0.03));
    assert!((origin - expected).norm() < 1e-12);
}

#[test]
fn depth_to_cloud_equals_a_per_pixel_reference_on_mixed_images() {
    // valid runs longer than the converter's blocks, clustered holes, out-of-range spans
    let p = builtin_profile("femto_bolt_nfov").unwrap();
    let k = p.intrinsics;
    let (w, h) = (k.width, k.height);
    let mut data = vec![0u16; (w * h) as usize];
    for v in 0..h {
        for u in 0..w {
            let mut d = 600 + v as u16 + (u as u16 % 50);
            if (100..140).contains(&u) && v % 3 == 0 {
                d = 0; // a hole cluster
            }
            if u > 600 {
                d = 4200; // beyond max range
            }
            if u == 7 || (v == 5 && u % 16 == 3) {
                d = 200; // below min range, inside otherwise valid blocks
            }
            data[(v * w + u) as usize] = d;
        }
    }
    let mut expected = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let d = data[(v * w + u) as usize];
            if (500..=3860).contains(&d) {
                expected.push(k.unproject(u as f64, v as f64, d as f32 * 1e-3));
            }
        }
    }
    let un = DepthUnprojector::new(k, p.depth_range);
    let mut cloud = PointCloud::new();
    un.unproject(
        &DepthImage::Millimetres {
            width: w,
            height: h,
            data,
        },
        &mut cloud,
    )
    .unwrap();
    assert_eq!(cloud.len(), expected.len());
    let worst = cloud
        .xyz
        .iter()
        .zip(&expected)
        .map(|(a, b)| (*a - *b).length())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-6, "worst {worst}");
}

#[test]
fn a_declared_static_prefix_changes_nothing_but_the_work() {
    use r2rgen::camera::{CameraAwareProcessor, CapSteps, StaticPrefix};
    use rand::{Rng, SeedableRng};
    let profile = builtin_profile("femto_bolt_nfov").unwrap();
    let k = profile.intrinsics;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut cloud = |n: usize, z: std::ops::Range<f32>| -> PointCloud {
        let xyz = (0..n)
            .map(|_| {
                let z = rng.random_range(z.clone());
                glam::Vec3::new(
                    rng.random_range(-0.6..0.6) * z,
                    rng.random_range(-0.5..0.5) * z,
                    z,
                )
            })
            .collect();
        let rgb = Some((0..n).map(|i| [(i % 200) as u8, 9, 9]).collect());
        PointCloud { xyz, rgb }
    };
    let env_a = cloud(60_000, 0.9..1.9);
    // the same length: only the version tells the processor the points changed
    let env_b = cloud(60_000, 0.8..1.7);
    let frames: Vec<PointCloud> = (0..4).map(|_| cloud(8_000, 0.6..1.2)).collect();
    let mut plain = CameraAwareProcessor::new(k, profile.processing()).unwrap();
    let mut cached = CameraAwareProcessor::new(k, profile.processing()).unwrap();
    // two frames on environment A, then the camera moves (B, a new version), then back to A
    for (step, (env, version)) in [
        (&env_a, 1u64),
        (&env_a, 1),
        (&env_b, 2),
        (&env_b, 2),
        (&env_a, 3),
    ]
    .into_iter()
    .enumerate()
    {
        let mut scene = env.clone();
        scene.extend_from(&frames[step % frames.len()], [128; 3]);
        cached.set_static_prefix(Some(StaticPrefix {
            version,
            len: env.len(),
        }));
        for steps in [
            CapSteps::default(),
            CapSteps {
                zbuffer: false,
                ..CapSteps::default()
            },
        ] {
            let (mut a, mut b) = (PointCloud::new(), PointCloud::new());
            plain.process_points(&scene, steps, 3, &mut a).unwrap();
            cached.process_points(&scene, steps, 3, &mut b).unwrap();
            assert_eq!(a, b, "step {step}");
            assert_eq!(
                plain.last_kept_indices(),
                cached.last_kept_indices(),
                "step {step}"
            );
            assert_eq!(plain.last_visible(), cached.last_visible(), "step {step}");
        }
        // the z-buffer hides some environment behind the frame's points
        assert!(cached.last_visible().len() < scene.len());
    }
}
