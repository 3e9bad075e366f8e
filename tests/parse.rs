//! Source pre-processing (`ParsedSource::new`) against the equations of its
//! module doc, evaluated here from the bundle's own fields for every frame,
//! arm and recording, and its errors on broken bundles, each naming the
//! field and frame. The bundle is a small sim rendering (a quarter-size
//! camera, six frames, the UR5e moving and a box sliding), so the file runs
//! in seconds even unoptimised (a mutation run's build).

use std::collections::BTreeSet;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use r2rgen::geom::PointCloud;
use r2rgen::parse::{ParseOptions, ParsedSource};
use r2rgen::robot::builtin_rig;
use r2rgen::source::{Bundle, CameraSetup, ScanArm, ScanView};

mod common;
use common::*;

/// The row-major index of the pixel a world point falls in (the nearest
/// pixel centre) and its range, or `None` behind the camera or off the image.
fn pixel_of(
    k: &r2rgen::camera::PinholeIntrinsics,
    world_from_cam: &Isometry3<f64>,
    w: Point3<f64>,
) -> Option<(usize, f64)> {
    let c = world_from_cam.inverse() * w;
    let (u, v) = (
        (c.x / c.z * k.fx + k.cx).round(),
        (c.y / c.z * k.fy + k.cy).round(),
    );
    if c.z <= 0.0 || u < 0.0 || v < 0.0 || u >= k.width as f64 || v >= k.height as f64 {
        return None;
    }
    Some((v as usize * k.width as usize + u as usize, c.z))
}

fn parse(b: &Bundle, opts: &ParseOptions) -> Result<ParsedSource, String> {
    ParsedSource::new(b, builtin_rig("ur5e").unwrap(), opts).map_err(|e| e.to_string())
}

fn assert_pose_eq(a: &Isometry3<f64>, b: &Isometry3<f64>, what: &str) {
    let (dt, dr) = r2rgen::geom::pose_error(a, b);
    assert!(dt < 1e-12 && dr < 1e-12, "{what}: {dt:e} m / {dr:e} rad");
}

/// The mean colour of frame 0's pixels under the mask, by its definition.
fn mask_colour(b: &Bundle) -> [u8; 3] {
    let o = &b.objects[0];
    let mut sum = [0u64; 3];
    let mut n = 0;
    for (m, c) in o.mask.iter().zip(&b.recordings[0].frames[0].colour) {
        if *m > 127 {
            (0..3).for_each(|i| sum[i] += c[i] as u64);
            n += 1;
        }
    }
    assert!(n > 20, "the box covers {n} pixels of frame 0");
    sum.map(|s| (s / n) as u8)
}

/// The trajectory, the cameras, the objects and the segments of both
/// camera setups, for every frame, arm and recording.
#[test]
fn every_frame_is_moved_into_the_world_by_the_module_equations() {
    for setup in [CameraSetup::Exterior, CameraSetup::Wrist] {
        let b = bundle(setup, 2);
        let src = parse(&b, &ParseOptions::default()).unwrap();
        assert_eq!(src.frames, FRAMES);
        assert_eq!(src.camera_setup, setup);
        assert_eq!(src.camera_name, b.setup.camera.name);
        assert_eq!(src.rate_hz, 5.0);
        assert_eq!(src.lift, b.setup.base.lift);
        assert!(src.completion);
        let cal = r2rgen::source::iso_from_rows(&b.setup.camera.calibration).unwrap();
        assert_pose_eq(
            &src.world_from_mobile_base,
            &r2rgen::source::iso_from_rows(&b.setup.base.world_from_mobile_base).unwrap(),
            "world_from_mobile_base",
        );
        assert_eq!(src.replays.len(), 2);
        for (r, (rep, rec)) in src.replays.iter().zip(&b.recordings).enumerate() {
            assert_eq!(rep.arms.len(), 1);
            let t = &rep.arms[0];
            assert_eq!(t.name, "arm");
            for (f, fr) in rec.frames.iter().enumerate() {
                let a = &fr.arms[0];
                let at = format!("{setup:?} recording {r} frame {f}");
                assert_pose_eq(
                    &t.world_from_ee[f],
                    &(a.world_from_base * a.base_from_ee),
                    &at,
                );
                assert_pose_eq(
                    &t.action_world_from_ee[f],
                    &(a.world_from_base * a.action_base_from_ee),
                    &at,
                );
                assert_eq!(t.width[f], width_at(f), "{at}");
                assert_eq!(t.action_width[f], width_at(f + 1), "{at}");
                assert_eq!(t.joints[f], a.joints, "{at}");
            }
            assert_eq!(t.world_from_ee.len(), FRAMES);
            assert_eq!(t.action_world_from_ee.len(), FRAMES);
        }
        // the source camera: on the base it stays, on the wrist it rides the
        // first recording's measured TCP; both equal the rendering camera
        assert_eq!(src.world_from_cam.len(), FRAMES);
        for f in 0..FRAMES {
            let a = &b.recordings[0].frames[f].arms[0];
            let want = match setup {
                CameraSetup::Exterior => b.recordings[0].frames[0].arms[0].world_from_base * cal,
                CameraSetup::Wrist => a.world_from_base * a.base_from_ee * cal,
            };
            assert_pose_eq(
                &src.world_from_cam[f],
                &want,
                &format!("{setup:?} world_from_cam {f}"),
            );
            let (dt, dr) = r2rgen::geom::pose_error(
                &src.world_from_cam[f],
                &b.recordings[0].frames[f].world_from_cam,
            );
            assert!(
                dt < 1e-9 && dr < 1e-9,
                "{setup:?} frame {f}: {dt:e} m / {dr:e} rad"
            );
        }
        assert_pose_eq(
            &src.env_view.world_from_cam,
            &src.world_from_cam[0],
            "env_view",
        );
        assert_eq!(src.env_view.intrinsics, b.setup.camera.profile.intrinsics);
        assert_eq!(src.env_view.depth_m.len(), b.empty_scene.depth_mm.len());
        for (m, d) in src.env_view.depth_m.iter().zip(&b.empty_scene.depth_mm) {
            assert_eq!(*m, *d as f32 * 1e-3);
        }
        // the object: the template, coloured by its mask, carried by the tracked poses
        assert_eq!(src.objects.len(), 1);
        let o = &src.objects[0];
        assert_eq!(o.id, 1);
        assert_eq!(src.object_index(1), Some(0));
        assert_eq!(src.object_index(2), None);
        assert_eq!(o.cloud.xyz, b.objects[0].template.xyz);
        let rgb = mask_colour(&b);
        assert_eq!(o.cloud.rgb.as_deref(), Some(&vec![rgb; o.cloud.len()][..]));
        // the box is red: the mean of its pixels says so
        assert!(rgb[0] > 2 * rgb[1] && rgb[0] > 2 * rgb[2], "{rgb:?}");
        for f in 0..FRAMES {
            let want = src.world_from_cam[f] * b.objects[0].cam_from_obj[f];
            assert_pose_eq(
                &o.world_from_obj[f],
                &want,
                &format!("{setup:?} world_from_obj {f}"),
            );
            let (dt, dr) = r2rgen::geom::pose_error(&o.world_from_obj[f], &world_from_box(f));
            assert!(
                dt < 1e-9 && dr < 1e-9,
                "{setup:?} box at frame {f}: {dt:e} m / {dr:e} rad"
            );
        }
        // segments: (first, last) from the annotation's last frames
        let segs: Vec<(usize, usize, bool)> = src
            .segments
            .iter()
            .map(|s| (s.first, s.last, s.is_skill()))
            .collect();
        assert_eq!(segs, [(0, 2, false), (3, FRAMES - 1, true)]);
        assert_eq!(src.segments[1].segment.target, [1]);
    }
}

/// The environment: the empty scene (and a wrist source's later frames)
/// in the world, without the robot, without the tracked box, thinned to
/// the voxel, each point with the spacing of the view that saw it.
#[test]
fn the_environment_is_the_scene_without_the_robot_or_the_box() {
    for setup in [CameraSetup::Exterior, CameraSetup::Wrist] {
        let b = bundle(setup, 1);
        let opts = ParseOptions::default();
        let src = parse(&b, &opts).unwrap();
        let env = &src.env;
        assert!(
            env.len() > 500,
            "{setup:?}: {} environment points",
            env.len()
        );
        assert_eq!(src.env_spacing_m.len(), env.len());
        let rgb = env.rgb.as_ref().expect("the environment is coloured");
        assert_eq!(rgb.len(), env.len());
        // every point is a depth pixel of the empty scene (or, for the
        // wrist, of a frame it fuses), moved into the world: seen from
        // that camera it lies on that view's depth
        let k = b.setup.camera.profile.intrinsics;
        let mut views: Vec<(Isometry3<f64>, &Vec<u16>)> =
            vec![(src.world_from_cam[0], &b.empty_scene.depth_mm)];
        let mut colours = vec![&b.empty_scene.colour];
        if setup == CameraSetup::Wrist {
            for t in (1..FRAMES).step_by(3) {
                views.push((src.world_from_cam[t], &b.recordings[0].frames[t].depth_mm));
                colours.push(&b.recordings[0].frames[t].colour);
            }
        }
        let voxel = opts.env_voxel_m as f64;
        for (i, p) in env.xyz.iter().enumerate() {
            let w = Point3::new(p.x as f64, p.y as f64, p.z as f64);
            // ... and has the colour of that pixel
            let on_a_view = views
                .iter()
                .zip(&colours)
                .any(|((world_from_cam, depth), colour)| {
                    let Some((px, z)) = pixel_of(&k, world_from_cam, w) else {
                        return false;
                    };
                    let d = depth[px] as f64 * 1e-3;
                    (d - z).abs() < 1e-4 && colour[px] == rgb[i]
                });
            assert!(
                on_a_view,
                "{setup:?}: point {i} {p} (colour {:?}) is no pixel of a view",
                rgb[i]
            );
        }
        // thinned: no two points share a voxel of the grid
        let mut cells = BTreeSet::new();
        for p in &env.xyz {
            // the grid's cell of a point: floor(p · (1 / edge)), as the format defines
            let c = (p * (1.0 / opts.env_voxel_m)).floor().as_ivec3();
            assert!(
                cells.insert((c.x, c.y, c.z)),
                "{setup:?}: two points in voxel {c}"
            );
        }
        // no point within the clearance of the robot at frame 0 (its surface
        // sampled densely here), though the empty scene sees the robot
        let rig = builtin_rig("ur5e").unwrap();
        let mut robot = PointCloud::new();
        r2rgen::robot::RigCloudSampler::new(&rig, 200_000.0, 3)
            .unwrap()
            .sample_into(
                &rig,
                &src.world_from_mobile_base,
                src.lift,
                &[q_at(&rig, 0)],
                &[width_at(0)],
                true,
                &Isometry3::identity(),
                &mut robot,
            )
            .unwrap();
        let grid =
            r2rgen::geom::ProximityGrid::new(&robot.xyz, opts.robot_clearance_m - 0.002).unwrap();
        for p in &env.xyz {
            assert!(!grid.is_near(*p), "{setup:?}: {p} is on the robot");
        }
        let mut seen = PointCloud::new();
        r2rgen::camera::DepthUnprojector::new(k, b.setup.camera.profile.depth_range)
            .unproject(
                &r2rgen::camera::DepthImage::Millimetres {
                    width: k.width,
                    height: k.height,
                    data: b.empty_scene.depth_mm.clone(),
                },
                &mut seen,
            )
            .unwrap();
        seen.transform_in_place(&src.world_from_cam[0]);
        let on_robot = seen.xyz.iter().filter(|p| grid.is_near(**p)).count();
        if setup == CameraSetup::Exterior {
            assert!(
                on_robot > 50,
                "the exterior camera sees the arm: {on_robot} pixels"
            );
        }
        // the box is in the wrist frames the environment fuses, never in it
        for p in &env.xyz {
            for f in 0..FRAMES {
                let c =
                    world_from_box(f).inverse() * Point3::new(p.x as f64, p.y as f64, p.z as f64);
                let inside = (0..3).all(|i| c[i].abs() < BOX[i] / 2.0 + 0.004);
                assert!(
                    !inside || c.z < -BOX[2] / 2.0 + 0.008,
                    "{setup:?}: {p} is on the box at frame {f}"
                );
            }
        }
        // spacing: the voxel plus the larger of it and the range over the focal length
        let f = k.fx.min(k.fy);
        for (p, s) in env.xyz.iter().zip(&src.env_spacing_m) {
            let best = views
                .iter()
                .filter_map(|(world_from_cam, depth)| {
                    let w = Point3::new(p.x as f64, p.y as f64, p.z as f64);
                    let (px, z) = pixel_of(&k, world_from_cam, w)?;
                    let d = depth[px] as f64 * 1e-3;
                    (d > 0.0 && (d - z).abs() < 0.005).then_some(d / f)
                })
                .fold(f64::INFINITY, f64::min);
            let want = voxel + best.max(voxel);
            assert!(
                (*s as f64 - want).abs() < 1e-5,
                "{setup:?}: spacing {s} against {want}"
            );
            assert!(*s as f64 > 2.0 * voxel - 1e-6);
        }
    }
}

/// Without completion an object is its first-frame mask's pixels,
/// back-projected and moved into the object frame; a mask that selects
/// nothing takes the colour where the tracked template meets the depth.
#[test]
fn partial_clouds_come_from_the_mask_and_an_unseen_object_from_its_template() {
    let b = bundle(CameraSetup::Exterior, 1);
    let opts = ParseOptions {
        completion: false,
        ..Default::default()
    };
    let src = parse(&b, &opts).unwrap();
    assert!(!src.completion);
    let k = b.setup.camera.profile.intrinsics;
    let range = b.setup.camera.profile.depth_range;
    let frame = &b.recordings[0].frames[0];
    let obj_from_cam = b.objects[0].cam_from_obj[0].inverse();
    let mut want = Vec::new();
    for v in 0..k.height as usize {
        for u in 0..k.width as usize {
            let i = v * k.width as usize + u;
            let z = frame.depth_mm[i] as f64 * 1e-3;
            if b.objects[0].mask[i] > 127 && z >= range.min_m as f64 && z <= range.max_m as f64 {
                let c = Point3::new(
                    (u as f64 - k.cx) / k.fx * z,
                    (v as f64 - k.cy) / k.fy * z,
                    z,
                );
                want.push(obj_from_cam * c);
            }
        }
    }
    let cloud = &src.objects[0].cloud;
    assert!(want.len() > 20);
    assert_eq!(cloud.len(), want.len());
    for (p, w) in cloud.xyz.iter().zip(&want) {
        let d = (Vector3::new(p.x as f64, p.y as f64, p.z as f64) - w.coords).norm();
        assert!(d < 1e-5, "{p} against {w}");
        // on the box's surface, in its frame
        assert!((0..3).all(|i| w[i].abs() < BOX[i] / 2.0 + 0.01), "{w}");
    }
    assert_eq!(
        cloud.rgb.as_deref(),
        Some(&vec![mask_colour(&b); cloud.len()][..])
    );

    // a mask that selects nothing: the template, seen in the frames, gives the colour
    let mut unseen = b.clone();
    unseen.objects[0].mask.fill(0);
    let src = parse(&unseen, &ParseOptions::default()).unwrap();
    let rgb = src.objects[0].cloud.rgb.as_ref().unwrap()[0];
    let want = mask_colour(&b);
    assert!(
        (0..3).all(|i| (rgb[i] as i32 - want[i] as i32).abs() <= 12),
        "{rgb:?} against the mask's {want:?}"
    );
    // the first frames where the template meets the depth count, not the
    // pixels it falls on: in frames 0 and 1 the box's pixels read 0.5 m
    // further and green, as if it were not there
    let mut hidden = unseen.clone();
    for f in &mut hidden.recordings[0].frames[..2] {
        for (i, m) in b.objects[0].mask.iter().enumerate() {
            if *m > 127 {
                f.depth_mm[i] += 500;
                f.colour[i] = [0, 255, 0];
            }
        }
    }
    let src = parse(&hidden, &ParseOptions::default()).unwrap();
    let rgb = src.objects[0].cloud.rgb.as_ref().unwrap()[0];
    assert!(
        (0..3).all(|i| (rgb[i] as i32 - want[i] as i32).abs() <= 12),
        "{rgb:?} against the mask's {want:?}"
    );
    // ... unless it is seen nowhere: moved a metre below the table
    let mut gone = unseen.clone();
    for p in &mut gone.objects[0].cam_from_obj {
        *p *= Translation3::new(0.0, 0.0, -1.0);
    }
    for f in &mut gone.recordings[0].frames {
        f.depth_mm.fill(0);
    }
    let e = parse(&gone, &ParseOptions::default()).unwrap_err();
    assert!(
        e.contains("masks/1.png") && e.contains("frame 0") && e.contains("seen in no frame"),
        "{e}"
    );
    let e = parse(&unseen, &opts).unwrap_err();
    assert!(
        e.contains("masks/1.png") && e.contains("selects no pixel"),
        "{e}"
    );
    let mut empty = b.clone();
    empty.objects[0].template = PointCloud::new();
    let e = parse(&empty, &ParseOptions::default()).unwrap_err();
    assert!(
        e.contains("objects/1.ply") && e.contains("empty template"),
        "{e}"
    );
    assert!(
        parse(&empty, &opts).is_ok(),
        "the ablation needs no template"
    );
}

/// A further view of the empty scene is fused in from its own pose, and
/// one that lacks an arm's joints is refused naming its view.json.
#[test]
fn a_scan_view_adds_what_the_source_view_missed() {
    let b = bundle(CameraSetup::Exterior, 1);
    let base = parse(&b, &ParseOptions::default()).unwrap();
    let rig = builtin_rig("ur5e").unwrap();
    let mut v = b.clone();
    // the same image seen from 0.3 m to the side: its points land 0.3 m over
    let shift = Translation3::new(0.0, 0.3, 0.0);
    v.empty_scene.views.push(ScanView {
        world_from_cam: shift * base.world_from_cam[0],
        arms: vec![ScanArm {
            name: "arm".into(),
            joints: q_at(&rig, 0),
            gripper_width: width_at(0),
        }],
        camera: None,
        depth_mm: b.empty_scene.depth_mm.clone(),
        colour: vec![[1, 2, 3]; b.empty_scene.colour.len()],
    });
    let src = parse(&v, &ParseOptions::default()).unwrap();
    let far: Vec<usize> = (0..src.env.len())
        .filter(|&i| src.env.rgb.as_ref().unwrap()[i] == [1, 2, 3])
        .collect();
    assert!(far.len() > 300, "{} points of the view", far.len());
    assert!(src.env.len() > base.env.len() + 100);
    // each of them is a pixel of the image, back-projected from the view's pose
    let k = b.setup.camera.profile.intrinsics;
    let mut raw = PointCloud::new();
    r2rgen::camera::DepthUnprojector::new(k, b.setup.camera.profile.depth_range)
        .unproject(
            &r2rgen::camera::DepthImage::Millimetres {
                width: k.width,
                height: k.height,
                data: b.empty_scene.depth_mm.clone(),
            },
            &mut raw,
        )
        .unwrap();
    raw.transform_in_place(&(shift * base.world_from_cam[0]));
    let grid = r2rgen::geom::ProximityGrid::new(&raw.xyz, 1e-4).unwrap();
    for &i in &far {
        let p = src.env.xyz[i];
        assert!(grid.is_near(p), "{p} is no pixel of the view");
    }
    let mut bad = v.clone();
    bad.empty_scene.views[0].arms[0].name = "left".into();
    let e = parse(&bad, &ParseOptions::default()).unwrap_err();
    assert!(
        e.contains("empty_scene/views/00/view.json") && e.contains("no joints for arm 'arm'"),
        "{e}"
    );
    let mut bad = v.clone();
    bad.empty_scene.views[0].arms[0].joints.truncate(4);
    let e = parse(&bad, &ParseOptions::default()).unwrap_err();
    assert!(
        e.contains("empty_scene/views/00/view.json") && e.contains("arms"),
        "{e}"
    );
}

/// Every inconsistency is an error naming the bundle field and frame.
#[test]
fn broken_bundles_are_refused_naming_the_field_and_frame() {
    let b = bundle(CameraSetup::Exterior, 2);
    let refuse = |b: &Bundle, needles: &[&str]| {
        let e = parse(b, &ParseOptions::default()).unwrap_err();
        for n in needles {
            assert!(e.contains(n), "{n:?} missing from: {e}");
        }
    };
    let mut x = b.clone();
    x.recordings[1].frames.pop();
    refuse(&x, &["recording_1.mcap", "5 frames, recording 0 has 6"]);
    let mut x = b.clone();
    x.recordings[1].frames[3].arms[0].name = "left".into();
    refuse(&x, &["/robot/state arm 'arm'", "(frame 3)", "missing"]);
    let mut x = b.clone();
    x.recordings[0].frames[4].arms[0].joints.push(0.0);
    refuse(
        &x,
        &[
            "/robot/state arm.joints",
            "(frame 4)",
            "7 joints, the rig has 6",
        ],
    );
    let mut x = b.clone();
    x.setup.camera.setup = CameraSetup::Wrist;
    refuse(&x, &["setup.toml camera.setup", "on the base"]);
    let w = bundle(CameraSetup::Wrist, 1);
    let mut x = w.clone();
    x.setup.camera.setup = CameraSetup::Exterior;
    refuse(&x, &["setup.toml camera.setup", "on a wrist"]);
    let mut x = b.clone();
    x.setup.camera.arm = "left".into();
    refuse(&x, &["setup.toml camera.arm"]);
    let mut x = b.clone();
    x.objects[0].cam_from_obj.pop();
    refuse(&x, &["poses/1", "5 poses for 6 frames"]);
    let mut x = b.clone();
    x.setup.camera.calibration[0][0] = 2.0;
    refuse(&x, &["setup.toml camera.calibration"]);
    let mut x = b.clone();
    x.setup.base.world_from_mobile_base[3][3] = 0.5;
    refuse(&x, &["setup.toml base.world_from_mobile_base"]);
    let mut x = b.clone();
    x.annotation.annotations[1].frame = FRAMES + 2;
    refuse(&x, &["annotation.json"]);
    let mut x = b.clone();
    for r in &mut x.recordings {
        r.frames.clear();
    }
    refuse(&x, &["recording.mcap", "no frames"]);
    let mut x = b.clone();
    x.empty_scene.depth_mm.pop();
    refuse(&x, &["empty_scene/depth.png"]);
    // a rotation of the base about z moves every pose, and parsing follows it
    let mut turned = b.clone();
    let r = Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3),
    );
    for rec in &mut turned.recordings {
        for f in &mut rec.frames {
            f.arms[0].world_from_base = r * f.arms[0].world_from_base;
        }
    }
    let a = parse(&b, &ParseOptions::default()).unwrap();
    let t = parse(&turned, &ParseOptions::default()).unwrap();
    for f in 0..FRAMES {
        assert_pose_eq(
            &t.replays[0].arms[0].world_from_ee[f],
            &(r * a.replays[0].arms[0].world_from_ee[f]),
            "turned",
        );
        assert_pose_eq(
            &t.world_from_cam[f],
            &(r * a.world_from_cam[f]),
            "turned camera",
        );
    }
}
