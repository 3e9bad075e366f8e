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
    // the dense clouds are compared too
    plain.set_keep_dense(true);
    cached.set_keep_dense(true);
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
            CapSteps {
                crop: false,
                ..CapSteps::default()
            },
            CapSteps {
                fill: false,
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
            assert_eq!(plain.last_cropped(), cached.last_cropped(), "step {step}");
            assert_eq!(plain.last_voxels(), cached.last_voxels(), "step {step}");
        }
        // the z-buffer hides some environment behind the frame's points
        assert!(cached.last_cropped().len() < scene.len());
    }
}

/// Frames of one static environment through the processor with the
/// environment declared (its fast path from the second frame on) and
/// without: every output the same, bit for bit, while occluders come and
/// go, hide the first sample of a voxel (which passes to a later one) or
/// all of them (the voxel is vacated), and lie on the table in its voxels.
#[test]
fn the_static_environment_path_equals_the_full_path_frame_after_frame() {
    use r2rgen::camera::{CameraAwareProcessor, CapSteps, StaticPrefix};
    use rand::seq::SliceRandom;
    use rand::{Rng, SeedableRng};
    use std::sync::Arc;
    let profile = builtin_profile("femto_bolt_nfov").unwrap();
    let k = profile.intrinsics;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    // a tilted table sampled every 3 mm (several samples per 5 mm voxel),
    // and a sparse wall behind it, in a shuffled order: a voxel's first
    // sample is anywhere in it
    let table = |x: f32, y: f32| Vec3::new(x, y, 1.2 + 0.3 * y);
    let mut env: Vec<Vec3> = Vec::new();
    for i in 0..300 {
        for j in 0..240 {
            let (x, y) = (-0.45 + 0.003 * i as f32, -0.36 + 0.003 * j as f32);
            env.push(table(x, y) + Vec3::new(0.0, 0.0, rng.random_range(-0.0005..0.0005)));
        }
    }
    for _ in 0..20_000 {
        env.push(Vec3::new(
            rng.random_range(-1.2..1.2),
            rng.random_range(-1.0..1.0),
            1.9,
        ));
    }
    env.shuffle(&mut rng);
    let env_len = env.len();
    let rgb: Vec<[u8; 3]> = (0..env_len).map(|i| [(i % 251) as u8, 1, 2]).collect();
    let env = PointCloud {
        xyz: env,
        rgb: Some(rgb),
    };
    // per frame: a box in front of the table, a thin card 2 cm above it,
    // and a patch lying on it (inside the table's voxels)
    let frame = |rng: &mut rand_chacha::ChaCha8Rng, t: usize| -> PointCloud {
        let mut c = PointCloud::with_capacity(0, true);
        let dx = 0.07 * t as f32;
        for _ in 0..6_000 {
            let p = Vec3::new(
                rng.random_range(-0.3..-0.15) + dx,
                rng.random_range(-0.1..0.05),
                rng.random_range(0.7..0.75),
            );
            c.push(p, Some([200, 0, 0]));
        }
        for _ in 0..4_000 {
            let (x, y) = (
                rng.random_range(0.05..0.2) - dx,
                rng.random_range(0.0..0.12),
            );
            c.push(table(x, y) - Vec3::new(0.0, 0.0, 0.02), Some([0, 200, 0]));
        }
        for _ in 0..3_000 {
            let (x, y) = (
                rng.random_range(-0.1..0.0),
                rng.random_range(-0.3..-0.2) + 0.02 * t as f32,
            );
            c.push(table(x, y) + Vec3::new(0.0, 0.0, -0.001), Some([0, 0, 200]));
        }
        c
    };
    let mut plain = CameraAwareProcessor::new(k, profile.processing()).unwrap();
    let mut cached = CameraAwareProcessor::new(k, profile.processing()).unwrap();
    // the dense clouds are compared too
    plain.set_keep_dense(true);
    cached.set_keep_dense(true);
    // footprints: a declared spacing, and per-point ones for part of the table
    let spacing: Arc<[f32]> = (0..env_len / 2)
        .map(|i| 0.003 + 0.001 * (i % 3) as f32)
        .collect();
    for p in [&mut plain, &mut cached] {
        p.set_point_spacing(Some(0.004));
    }
    let (mut hidden, mut passed_on, mut vacated) = (0, 0, 0);
    // frames 0-3 move the occluders, frame 4 has none, frame 5 brings them back
    let dynamic: Vec<PointCloud> = (0..6)
        .map(|t| match t {
            4 => PointCloud::with_capacity(0, true),
            _ => frame(&mut rng, t),
        })
        .collect();
    for with_spacing in [false, true] {
        let prefix_spacing = with_spacing.then(|| spacing.clone());
        plain.set_prefix_spacing(None);
        cached.set_prefix_spacing(prefix_spacing.clone());
        for (t, d) in dynamic.iter().enumerate() {
            let mut scene = env.clone();
            scene.extend_from(d, [128; 3]);
            // the full path takes the per-point spacing as plain points cannot:
            // the same environment as a prefix that changes every frame
            plain.set_static_prefix(with_spacing.then_some(StaticPrefix {
                version: 1000 + t as u64,
                len: env_len,
            }));
            plain.set_prefix_spacing(prefix_spacing.clone());
            cached.set_static_prefix(Some(StaticPrefix {
                version: 1,
                len: env_len,
            }));
            let (mut a, mut b) = (PointCloud::new(), PointCloud::new());
            plain
                .process_points(&scene, CapSteps::default(), 7 + t as u64, &mut a)
                .unwrap();
            cached
                .process_points(&scene, CapSteps::default(), 7 + t as u64, &mut b)
                .unwrap();
            let what = format!("frame {t}, per-point spacing {with_spacing}");
            assert_eq!(
                plain.last_kept_indices(),
                cached.last_kept_indices(),
                "{what}"
            );
            assert_eq!(plain.last_cropped(), cached.last_cropped(), "{what}");
            assert_eq!(plain.last_voxels(), cached.last_voxels(), "{what}");
            assert_eq!(a, b, "{what}");
            assert_eq!(plain.last_static_env(), None, "{what}");
            let fast = cached.last_static_env();
            // the first frame under a prefix builds it the full way
            assert_eq!(fast.is_some(), t > 0, "{what}");
            if let Some(f) = fast {
                assert_eq!(f.hidden == 0, d.is_empty(), "{what}: {f:?}");
                hidden += f.hidden;
                passed_on += f.passed_on;
                vacated += f.vacated;
            }
        }
        // a new spacing declaration is a new prefix: the next run starts over
        cached.set_prefix_spacing(None);
    }
    // the cases the fast path handles apart all happened
    assert!(hidden > 10_000, "hidden {hidden}");
    assert!(passed_on > 50, "passed on {passed_on}");
    assert!(vacated > 500, "vacated {vacated}");
}

/// A camera at `(x, 0, 1)` looking straight down at the table plane z = 0.
fn looking_down(x: f64) -> nalgebra::Isometry3<f64> {
    // optical x = world x, optical y = -world y, optical z = -world z
    iso_from_xyz_rpy([x, 0.0, 1.0], [std::f64::consts::PI, 0.0, 0.0])
}

#[test]
fn expand_fill_grows_the_table_only_where_the_source_did_not_look() {
    use r2rgen::camera::{EnvExpander, ExpandParams, ExpandScratch, PinholeIntrinsics, SourceView};
    let k = PinholeIntrinsics {
        width: 160,
        height: 120,
        fx: 100.0,
        fy: 100.0,
        cx: 79.5,
        cy: 59.5,
    };
    // the table x in [-0.5, 3], |y| <= 0.4; the source (x = 0) sees x up to
    // 0.8 (its image border cuts the +x side), a robot hides x in [-0.2, 0],
    // |y| <= 0.1, and a real hole at x in [0.3, 0.4] shows the floor far below
    let table = |x: f64, y: f64| (-0.5..=3.0).contains(&x) && y.abs() <= 0.4;
    let hole = |x: f64, y: f64| (0.3..=0.4).contains(&x) && y.abs() <= 0.1;
    let robot = |x: f64, y: f64| (-0.2..=0.0).contains(&x) && y.abs() <= 0.1;
    let world_from_src = looking_down(0.0);
    let mut depth = vec![0f32; 160 * 120];
    let mut env = PointCloud::with_capacity(0, true);
    for v in 0..120 {
        for u in 0..160 {
            let (dx, dy) = ((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy);
            let p = world_from_src * nalgebra::Point3::new(dx, dy, 1.0);
            let (x, y) = (p.x, p.y);
            let i = v * 160 + u;
            if robot(x, y) {
                depth[i] = 0.4;
            } else if hole(x, y) {
                depth[i] = 1.75;
            } else if table(x, y) {
                depth[i] = 1.0;
                env.push(Vec3::new(x as f32, y as f32, 0.0), Some([200, 150, 100]));
            }
        }
    }
    let view = SourceView {
        world_from_cam: world_from_src,
        intrinsics: k,
        depth_m: depth,
    };
    let e = EnvExpander::fit(
        &env,
        view,
        ExpandParams {
            env_voxel_m: 0.01,
            ..ExpandParams::default()
        },
    )
    .unwrap();
    assert_eq!(e.planes().len(), 1, "{:?}", e.planes());
    // seen: x from -0.5 to 0.8 (the image border), |y| <= 0.4; the open
    // +x side grows by 10 cm, the others stay
    let ext = e.planes()[0].extent;
    let sides = [ext[1] - ext[0], ext[3] - ext[2]];
    assert!(
        sides.iter().any(|s| (s - 1.39).abs() < 0.03)
            && sides.iter().any(|s| (s - 0.8).abs() < 0.03),
        "rectangle 1.3 m + 10 cm by 0.8 m: {ext:?}"
    );
    // the deployment camera moved 0.6 m along +x
    let world_from_cam = looking_down(0.6);
    let mut cam = env.clone();
    cam.transform_in_place(&world_from_cam.inverse());
    let before = cam.len();
    let added = e.fill(
        &mut cam,
        &world_from_cam,
        &k,
        2.0,
        &mut ExpandScratch::default(),
    );
    assert_eq!(cam.len(), before + added);
    let filled: Vec<nalgebra::Point3<f64>> = cam.xyz[before..]
        .iter()
        .map(|p| world_from_cam * nalgebra::Point3::new(p.x as f64, p.y as f64, p.z as f64))
        .collect();
    assert!(
        cam.rgb.as_ref().unwrap()[before..]
            .iter()
            .all(|c| *c == [200, 150, 100])
    );
    let count = |f: &dyn Fn(f64, f64) -> bool| filled.iter().filter(|p| f(p.x, p.y)).count();
    for p in &filled {
        assert!(p.z.abs() < 1e-6, "off the plane: {p}");
        // the sides the source saw whole do not grow (1 cm margin, 1 px)
        assert!(p.y.abs() <= 0.42 && p.x >= -0.52, "past a seen edge: {p}");
    }
    assert_eq!(
        count(&|x, y| hole(x, y) && (0.32..0.38).contains(&x) && y.abs() < 0.08),
        0,
        "the seen hole was filled"
    );
    // the robot's shadow and the part beyond the source's image are filled
    let shadow = count(&|x, y| (-0.17..-0.03).contains(&x) && y.abs() < 0.07);
    assert!(shadow >= 80, "robot shadow: {shadow} points");
    let beyond = count(&|x, y| (0.81..0.88).contains(&x) && y.abs() < 0.35);
    assert!(beyond >= 300, "beyond the source image: {beyond} points");
    assert!(filled.iter().all(|p| p.x <= 0.92), "grew past 10 cm");
    // a second camera pose seeing only what the scan covers gets nothing
    let mut cam0 = env.clone();
    // (close up: the 1 cm scan is 5 px sparse here and must still count as covering)
    let world_from_0 = iso_from_xyz_rpy([0.6, 0.0, 0.2], [std::f64::consts::PI, 0.0, 0.0]);
    cam0.transform_in_place(&world_from_0.inverse());
    let n0 = e.fill(
        &mut cam0,
        &world_from_0,
        &k,
        2.0,
        &mut ExpandScratch::default(),
    );
    assert_eq!(n0, 0, "a covered view needs no fill");
}

#[test]
fn live_frames_keep_the_whole_image_with_expand_fill_and_the_rectangle_with_shrink() {
    use r2rgen::camera::{CameraAwareProcessor, FillMode};
    let p = builtin_profile("femto_bolt_nfov").unwrap();
    let k = p.intrinsics;
    let rect = p.processing().shrink.unwrap();
    let depth = DepthImage::Millimetres {
        width: k.width,
        height: k.height,
        data: vec![1000; (k.width * k.height) as usize],
    };
    let kept = |fill: FillMode| {
        let mut cfg = p.processing();
        cfg.fill = fill;
        let mut proc_ = CameraAwareProcessor::new(k, cfg).unwrap();
        let mut out = PointCloud::new();
        proc_.process_depth(&depth, None, 0, &mut out).unwrap();
        // deployment's processor keeps no dense cloud
        assert!(proc_.last_kept_indices().is_empty());
        proc_.set_keep_dense(true);
        let mut dense = PointCloud::new();
        proc_.process_depth(&depth, None, 0, &mut dense).unwrap();
        assert_eq!(out.len(), 4096);
        assert_eq!(dense, out, "the dense cloud changes nothing");
        proc_.last_kept_indices().to_vec()
    };
    let inside = |i: &u32| rect.contains(i % k.width, i / k.width);
    let shrink = kept(FillMode::Shrink);
    assert!(!shrink.is_empty() && shrink.iter().all(inside));
    let expand = kept(FillMode::Expand);
    assert_eq!(
        expand.len(),
        (k.width * k.height) as usize,
        "every pixel of a flat 1 m frame"
    );
    assert!(
        FillMode::parse("grow")
            .unwrap_err()
            .contains("shrink or expand")
    );
}

#[test]
fn the_view_frustum_holds_every_point_the_crop_keeps() {
    use r2rgen::camera::{CameraAwareProcessor, CapSteps};
    use rand::{Rng, SeedableRng};
    let profile = builtin_profile("femto_bolt_nfov").unwrap();
    let k = profile.intrinsics;
    let config = profile.processing();
    let rect = config.shrink.expect("the profile has a shrink rectangle");
    let far = config.far_m;
    // a point hides others up to r pixels away: the frustum keeps that band
    let reach = config.zbuffer_radius_px as f32;
    let processor = CameraAwareProcessor::new(k, config.clone()).unwrap();
    let f = processor
        .view_frustum(CapSteps::default())
        .expect("the crop is on");
    assert!(
        processor
            .view_frustum(CapSteps {
                crop: false,
                ..CapSteps::default()
            })
            .is_none(),
        "without the crop nothing may be culled"
    );
    let whole = processor
        .view_frustum(CapSteps {
            fill: false,
            ..CapSteps::default()
        })
        .unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let (mut inside, mut outside) = (0, 0);
    for _ in 0..200_000 {
        let z = rng.random_range(-0.2f32..2.0 * far);
        let p = Vec3::new(
            rng.random_range(-1.0f32..1.0) * z.abs().max(0.1),
            rng.random_range(-1.0f32..1.0) * z.abs().max(0.1),
            z,
        );
        let px = k.project_to_pixel(p);
        let kept = px.is_some_and(|(u, v, z)| rect.contains(u, v) && z <= far);
        if kept {
            inside += 1;
            assert!(
                f.contains(p),
                "{p} is kept by the crop but outside the frustum"
            );
            // a sphere around a kept point is never culled
            assert!(!f.sphere_outside(p, 0.01), "{p}");
        }
        // beyond the patch's reach of the rectangle (r px, and one of
        // slack), behind the camera or past the far crop: outside
        let g = reach + 2.5;
        let far_off = match k.project(p) {
            None => true,
            Some((u, v, z)) => {
                u < rect.u0 as f32 - g
                    || u > rect.u1 as f32 + g - 1.0
                    || v < rect.v0 as f32 - g
                    || v > rect.v1 as f32 + g - 1.0
                    || z > far * 1.001
            }
        };
        if far_off && p.z != 0.0 {
            outside += 1;
            assert!(!f.contains(p), "{p} is far outside but in the frustum");
        }
        if px.is_some_and(|(_, _, z)| z <= far) {
            assert!(
                whole.contains(p),
                "{p}: in the image, outside the whole-image frustum"
            );
        }
    }
    assert!(inside > 10_000 && outside > 10_000, "{inside} {outside}");
}

#[test]
fn a_declared_sample_spacing_lets_a_sparse_near_surface_hide_what_is_behind_it() {
    use r2rgen::camera::{CameraAwareProcessor, CapSteps};
    let profile = builtin_profile("femto_bolt_nfov").unwrap();
    let k = profile.intrinsics;
    let mut config = profile.processing();
    config.near_m = 0.2;
    // a wall 1 m away, one point per pixel, and a 10 cm square card 0.3 m
    // from the lens sampled every 5 mm (8 px apart at this distance)
    let mut scene = PointCloud::with_capacity(0, true);
    for v in 0..k.height {
        for u in 0..k.width {
            scene.push(k.unproject(u as f64, v as f64, 1.0), Some([1, 1, 1]));
        }
    }
    let wall = scene.len();
    for i in 0..=20 {
        for j in 0..=20 {
            let p = Vec3::new(-0.05 + 0.005 * i as f32, -0.05 + 0.005 * j as f32, 0.3);
            scene.push(p, Some([2, 2, 2]));
        }
    }
    let behind_card =
        |p: &Vec3| p.z > 0.9 && (p.x / p.z).abs() < 0.05 / 0.3 && (p.y / p.z).abs() < 0.05 / 0.3;
    let far_from_card =
        |p: &Vec3| p.z > 0.9 && ((p.x / p.z).abs() > 0.07 / 0.3 || (p.y / p.z).abs() > 0.07 / 0.3);
    let mut proc_ = CameraAwareProcessor::new(k, config).unwrap();
    proc_.set_keep_dense(true);
    let mut out = PointCloud::new();
    let count = |proc_: &CameraAwareProcessor, f: &dyn Fn(&Vec3) -> bool| {
        proc_.last_cropped().xyz.iter().filter(|p| f(p)).count()
    };
    // the wall alone, for what must stay around the card
    let only_wall = PointCloud {
        xyz: scene.xyz[..wall].to_vec(),
        rgb: scene.rgb.as_ref().map(|c| c[..wall].to_vec()),
    };
    proc_
        .process_points(&only_wall, CapSteps::default(), 0, &mut out)
        .unwrap();
    let around = count(&proc_, &far_from_card);
    assert!(around > 100_000);
    // the patch alone (r = 2 px) leaves the wall visible between the card's samples
    proc_
        .process_points(&scene, CapSteps::default(), 0, &mut out)
        .unwrap();
    let leaked = count(&proc_, &behind_card);
    assert!(leaked > 1_000, "{leaked} wall points seen through the card");
    // with footprints nothing behind the card is seen, and the rest of the wall stays
    proc_.set_point_spacing(Some(0.005));
    proc_
        .process_points(&scene, CapSteps::default(), 0, &mut out)
        .unwrap();
    assert_eq!(count(&proc_, &behind_card), 0);
    assert_eq!(count(&proc_, &far_from_card), around);
    assert_eq!(
        count(&proc_, &|p: &Vec3| p.z < 0.5),
        21 * 21,
        "the card itself"
    );
    // the declaration does not reach the z-buffer ablation
    proc_
        .process_points(
            &scene,
            CapSteps {
                zbuffer: false,
                ..CapSteps::default()
            },
            0,
            &mut out,
        )
        .unwrap();
    assert!(count(&proc_, &behind_card) > 10_000);
    // the card as a static prefix with its own per-point spacing, the wall
    // after it and no spacing declared for the rest: the same hiding
    use r2rgen::camera::StaticPrefix;
    let mut card_first = PointCloud::with_capacity(0, true);
    for (p, c) in scene.xyz[wall..].iter().chain(&scene.xyz[..wall]).zip(
        scene.rgb.as_ref().unwrap()[wall..]
            .iter()
            .chain(&scene.rgb.as_ref().unwrap()[..wall]),
    ) {
        card_first.push(*p, Some(*c));
    }
    let card = scene.len() - wall;
    proc_.set_point_spacing(None);
    proc_.set_static_prefix(Some(StaticPrefix {
        version: 1,
        len: card,
    }));
    let run = |proc_: &mut CameraAwareProcessor, spacing: Vec<f32>| {
        proc_.set_prefix_spacing(Some(spacing.into()));
        proc_
            .process_points(&card_first, CapSteps::default(), 0, &mut PointCloud::new())
            .unwrap();
        count(proc_, &behind_card)
    };
    assert_eq!(run(&mut proc_, vec![0.005; card]), 0);
    assert_eq!(count(&proc_, &far_from_card), around);
    // a new declaration under the same prefix version is not served from the cache
    assert!(run(&mut proc_, vec![0.0; card]) > 1_000);
    assert_eq!(run(&mut proc_, vec![0.005; card]), 0);
}
