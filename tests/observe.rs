//! Observation synthesis (`Observer`, `DeployCamera`) on the small sim
//! bundle of `tests/common`: an augmented demo is built here by hand (the
//! box moved, the mobile base turned), and every point of every frame's
//! observation is traced back to the scene it must come from: the parsed
//! environment, the box's cloud at its augmented pose, or the robot's
//! samples at that frame's joints, each moved into the deployment camera
//! that the test places itself. Runs in seconds unoptimised.

mod common;

use std::collections::{HashMap, HashSet};
use std::sync::OnceLock;

use common::*;
use glam::Vec3;
use std::f64::consts::PI;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use r2rgen::augment::{AugmentedArm, AugmentedDemo, DemoSpec, DeployCamera, Observer, SceneParts};
use r2rgen::camera::{CameraAwareProcessor, CapSteps, PixelRect, ProcessingConfig, StaticPrefix};
use r2rgen::geom::PointCloud;
use r2rgen::parse::{ParseOptions, ParsedSource};
use r2rgen::robot::{CameraAttach, builtin_rig};
use r2rgen::source::CameraSetup;

/// The bundle of `setup`, parsed once for all the tests of this file.
fn parsed(setup: CameraSetup) -> &'static ParsedSource {
    static PARSED: [OnceLock<ParsedSource>; 2] = [OnceLock::new(), OnceLock::new()];
    PARSED[usize::from(setup == CameraSetup::Wrist)].get_or_init(|| {
        let b = bundle(setup, 1);
        ParsedSource::new(&b, builtin_rig("ur5e").unwrap(), &ParseOptions::default()).unwrap()
    })
}

/// The box moved by `object_x` (world, left-multiplied) and the whole
/// robot with its trajectory by `base_x`, as generation composes them.
fn augmented(
    src: &ParsedSource,
    object_x: Isometry3<f64>,
    base_x: Isometry3<f64>,
) -> AugmentedDemo {
    let arm = &src.replays[0].arms[0];
    let world_from_arm_base =
        src.world_from_mobile_base * src.rig.mobile_base_from_arm_base(0, src.lift);
    AugmentedDemo {
        spec: DemoSpec {
            layout: 0,
            perturbation: 0,
            replay: 0,
            skill_x: vec![object_x],
            base_x,
            seed: 5,
        },
        world_from_mobile_base: base_x * src.world_from_mobile_base,
        arms: vec![AugmentedArm {
            world_from_base: base_x * world_from_arm_base,
            world_from_ee: arm.world_from_ee.iter().map(|p| base_x * p).collect(),
            width: arm.width.clone(),
            q: arm.joints.clone(),
            action_width: arm.action_width.clone(),
        }],
        world_from_obj: vec![
            src.objects[0]
                .world_from_obj
                .iter()
                .map(|p| object_x * p)
                .collect(),
        ],
        segments: vec![],
    }
}

fn config(src: &ParsedSource) -> ProcessingConfig {
    let mut c = ProcessingConfig::with_range(0.1, 2.0);
    c.points = 1024;
    c.shrink = None;
    assert!(
        src.profile.intrinsics.width < 400,
        "the quarter-size camera"
    );
    c
}

fn observer(src: &ParsedSource, camera: DeployCamera, parts: SceneParts) -> Observer {
    observer_with(src, camera, parts, config(src))
}

fn observer_with(
    src: &ParsedSource,
    camera: DeployCamera,
    parts: SceneParts,
    config: ProcessingConfig,
) -> Observer {
    let robot = Observer::robot_sampler(&src.rig).unwrap();
    Observer::new(&robot, camera, src.profile.intrinsics, config, parts, None).unwrap()
}

/// Points of a reference cloud by 1 mm cell, to find a point's twin.
struct Lookup(HashMap<(i32, i32, i32), Vec<Vec3>>);

impl Lookup {
    /// The points of `points` whose cell is in `near` (the cells around
    /// the points to be looked up: the rest can match none of them).
    fn new(points: &[Vec3], near: &HashSet<(i32, i32, i32)>) -> Self {
        let mut m: HashMap<_, Vec<Vec3>> = HashMap::new();
        for p in points {
            let c = Self::cell(*p);
            if near.contains(&c) {
                m.entry(c).or_default().push(*p);
            }
        }
        Self(m)
    }
    /// The cells within one of `points`' cells.
    fn around(points: &[Vec3]) -> HashSet<(i32, i32, i32)> {
        let mut near = HashSet::new();
        for p in points {
            let (x, y, z) = Self::cell(*p);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        near.insert((x + dx, y + dy, z + dz));
                    }
                }
            }
        }
        near
    }
    fn cell(p: Vec3) -> (i32, i32, i32) {
        let c = (p * 1000.0).floor();
        (c.x as i32, c.y as i32, c.z as i32)
    }
    /// Whether a reference point lies within 10 µm of `p`.
    fn has(&self, p: Vec3) -> bool {
        let (x, y, z) = Self::cell(p);
        (-1..=1).any(|dx| {
            (-1..=1).any(|dy| {
                (-1..=1).any(|dz| {
                    self.0
                        .get(&(x + dx, y + dy, z + dz))
                        .is_some_and(|v| v.iter().any(|q| q.distance(p) < 1e-5))
                })
            })
        })
    }
}

/// What one observation is made of, point by point.
#[derive(Debug, Default, PartialEq)]
struct Sources {
    env: usize,
    object: usize,
    object_at_source_pose: usize,
    robot: usize,
    padding: usize,
    unknown: usize,
}

/// Traces each point of `obs` (camera frame) to the scene that the test
/// builds itself for frame `t` seen from `world_from_cam`.
fn sources(
    src: &ParsedSource,
    demo: &AugmentedDemo,
    t: usize,
    world_from_cam: &Isometry3<f64>,
    obs: &PointCloud,
) -> Sources {
    let cam_from_world = world_from_cam.inverse();
    let mut env = PointCloud::default();
    env.extend_transformed(&src.env, &cam_from_world, [0; 3]);
    let mut object = PointCloud::default();
    object.extend_transformed(
        &src.objects[0].cloud,
        &(cam_from_world * demo.world_from_obj[0][t]),
        [0; 3],
    );
    let mut object_src = PointCloud::default();
    object_src.extend_transformed(
        &src.objects[0].cloud,
        &(cam_from_world * src.objects[0].world_from_obj[t]),
        [0; 3],
    );
    // every sample of the robot, at full density and without the cull: a
    // superset of what the observer draws (the falloff keeps a prefix of
    // each cluster, the cull drops whole clusters)
    let mut robot = PointCloud::default();
    robot_at(src, demo, t, &cam_from_world, false, true, &mut robot);
    let near = Lookup::around(&obs.xyz);
    let (env, object, object_src, robot) = (
        Lookup::new(&env.xyz, &near),
        Lookup::new(&object.xyz, &near),
        Lookup::new(&object_src.xyz, &near),
        Lookup::new(&robot.xyz, &near),
    );
    let mut s = Sources::default();
    for p in &obs.xyz {
        if *p == Vec3::ZERO {
            s.padding += 1;
        } else if object.has(*p) {
            s.object += 1;
        } else if object_src.has(*p) {
            s.object_at_source_pose += 1;
        } else if env.has(*p) {
            s.env += 1;
        } else if robot.has(*p) {
            s.robot += 1;
        } else {
            s.unknown += 1;
        }
    }
    s
}

/// Appends the robot's samples at frame `t` of `demo` in the camera
/// `cam_from_world` to `out`: those the observer draws (`falloff`, the
/// density thinning with distance), or all of them, never culled by the
/// view; the far side of its solids only with `back_faces`.
fn robot_at(
    src: &ParsedSource,
    demo: &AugmentedDemo,
    t: usize,
    cam_from_world: &Isometry3<f64>,
    falloff: bool,
    back_faces: bool,
    out: &mut PointCloud,
) {
    let mut sampler = Observer::robot_sampler(&src.rig).unwrap();
    if !falloff {
        sampler.set_falloff(None);
    }
    sampler.set_back_faces(back_faces);
    let q: Vec<Vec<f64>> = demo.arms.iter().map(|a| a.q[t].clone()).collect();
    let w: Vec<f64> = demo.arms.iter().map(|a| a.width[t]).collect();
    sampler
        .sample_into(
            &src.rig,
            &demo.world_from_mobile_base,
            src.lift,
            &q,
            &w,
            true,
            cam_from_world,
            out,
        )
        .unwrap();
}

/// The box moved 6 cm along the table and turned by 0.3 rad about its own
/// vertical: far enough that no point of it stays where it was.
fn object_x(src: &ParsedSource) -> Isometry3<f64> {
    let c = src.objects[0].world_from_obj[0].translation.vector;
    Translation3::new(c.x + 0.06, c.y - 0.03, 0.0)
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3)
        * Translation3::new(-c.x, -c.y, 0.0)
}

fn base_x() -> Isometry3<f64> {
    Translation3::new(0.02, -0.01, 0.0) * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.04)
}

/// Every point of every frame comes from the environment, the box at its
/// augmented pose or the robot at that frame's joints (never the box where
/// the source had it), seen from where the deployment camera is: the
/// exterior camera rides on the moved base, the wrist camera on the moved
/// TCP. The box is seen in every frame, the observation has exactly the
/// configured number of points, and the box's count of visible points lies
/// between what the observation keeps of it and its whole cloud.
#[test]
fn every_point_comes_from_the_scene_at_its_augmented_pose() {
    for setup in [CameraSetup::Exterior, CameraSetup::Wrist] {
        let src = parsed(setup);
        let demo = augmented(src, object_x(src), base_x());
        let camera = DeployCamera::of_rig(src, &src.camera_name).unwrap();
        let mut obs = observer(src, camera, SceneParts::default());
        let (mut robot_points, mut env_points, mut frames_with_box) = (0, 0, 0);
        for t in 0..demo.len() {
            let world_from_cam = match setup {
                // the source camera's calibration, carried by the moved base
                CameraSetup::Exterior => base_x() * src.world_from_cam[0],
                CameraSetup::Wrist => {
                    let ee_from_cam = match &src
                        .rig
                        .cameras
                        .iter()
                        .find(|c| c.name == src.camera_name)
                        .unwrap()
                        .attach
                    {
                        CameraAttach::Wrist { ee_from_cam, .. } => *ee_from_cam,
                        other => panic!("{other:?}"),
                    };
                    demo.arms[0].world_from_ee[t] * ee_from_cam
                }
            };
            let (dt, dr) =
                r2rgen::geom::pose_error(&camera.world_from_cam(&demo, t), &world_from_cam);
            assert!(
                dt < 1e-12 && dr < 1e-12,
                "{setup:?} frame {t}: camera off by {dt:e} m / {dr:e} rad"
            );
            let mut out = PointCloud::default();
            obs.observe(src, &demo, t, 17 + t as u64, &mut out).unwrap();
            assert_eq!(out.len(), 1024, "{setup:?} frame {t}");
            let s = sources(src, &demo, t, &world_from_cam, &out);
            assert_eq!(s.unknown, 0, "{setup:?} frame {t}: {s:?}");
            assert_eq!(s.object_at_source_pose, 0, "{setup:?} frame {t}: {s:?}");
            // the box is in view and not hidden in every frame; a few of its
            // voxels among thousands may all escape the 1024 draws
            let visible = obs.visible_object_points()[0];
            assert!(
                visible >= 1,
                "{setup:?} frame {t}: the box is not seen: {s:?}"
            );
            frames_with_box += usize::from(s.object >= 1);
            assert!(
                visible >= s.object && visible <= src.objects[0].cloud.len(),
                "{setup:?} frame {t}: {visible} visible box points, {} in the observation, {} in its cloud",
                s.object,
                src.objects[0].cloud.len()
            );
            robot_points += s.robot;
            env_points += s.env;
        }
        assert!(
            env_points > 1000,
            "{setup:?}: {env_points} environment points"
        );
        assert!(
            2 * frames_with_box >= demo.len(),
            "{setup:?}: the box is drawn in {frames_with_box} of {} frames",
            demo.len()
        );
        if setup == CameraSetup::Exterior {
            // the exterior camera sees the arm; the wrist camera at most its fingers
            assert!(robot_points > 100, "{setup:?}: {robot_points} robot points");
        }
    }
}

/// Switching a part off takes its points out (the `env`/`arm` ablations),
/// and without crop or z-buffer more of the box is counted visible.
#[test]
fn scene_parts_switch_their_points_off() {
    let src = parsed(CameraSetup::Exterior);
    let demo = augmented(src, object_x(src), base_x());
    let camera = DeployCamera::of_rig(src, &src.camera_name).unwrap();
    let world_from_cam = base_x() * src.world_from_cam[0];
    let run = |parts: SceneParts| {
        let mut o = observer(src, camera, parts);
        let mut out = PointCloud::default();
        o.observe(src, &demo, 3, 1, &mut out).unwrap();
        (
            sources(src, &demo, 3, &world_from_cam, &out),
            o.visible_object_points()[0],
        )
    };
    let (all, visible) = run(SceneParts::default());
    assert!(all.env > 0 && all.robot > 0 && all.object > 0, "{all:?}");
    let (no_env, _) = run(SceneParts {
        env: false,
        ..Default::default()
    });
    assert_eq!(no_env.env, 0, "{no_env:?}");
    assert!(
        no_env.robot > 0 && no_env.object > 0 && no_env.unknown == 0,
        "{no_env:?}"
    );
    let (no_arm, _) = run(SceneParts {
        arm: false,
        ..Default::default()
    });
    assert_eq!(no_arm.robot, 0, "{no_arm:?}");
    assert!(
        no_arm.env > 0 && no_arm.object > 0 && no_arm.unknown == 0,
        "{no_arm:?}"
    );
    let (_, unhidden) = run(SceneParts {
        steps: CapSteps {
            zbuffer: false,
            ..Default::default()
        },
        ..Default::default()
    });
    assert!(
        unhidden > visible,
        "without the z-buffer {unhidden} box points, with it {visible}"
    );
    // the box's far faces are hidden by its near ones
    assert!(
        visible < src.objects[0].cloud.len(),
        "{visible} of {} visible",
        src.objects[0].cloud.len()
    );
}

/// An object moved out of the camera's view is counted invisible and
/// leaves no point.
#[test]
fn an_object_out_of_view_leaves_no_point() {
    let src = parsed(CameraSetup::Exterior);
    let away = Translation3::new(0.0, 0.0, -3.0).into();
    let demo = augmented(src, away, Isometry3::identity());
    let camera = DeployCamera::of_rig(src, &src.camera_name).unwrap();
    let mut o = observer(src, camera, SceneParts::default());
    let mut out = PointCloud::default();
    o.observe(src, &demo, 0, 1, &mut out).unwrap();
    assert_eq!(o.visible_object_points(), &[0]);
    let s = sources(src, &demo, 0, &src.world_from_cam[0], &out);
    assert_eq!(
        (s.object, s.object_at_source_pose, s.unknown),
        (0, 0, 0),
        "{s:?}"
    );
}

/// One observer over a whole demo (the environment cached while the camera
/// holds still, redrawn when it moves) gives, frame by frame, exactly what
/// a fresh observer gives for that frame alone.
#[test]
fn a_reused_observer_equals_a_fresh_one_every_frame() {
    for setup in [CameraSetup::Exterior, CameraSetup::Wrist] {
        let src = parsed(setup);
        let demo = augmented(src, object_x(src), base_x());
        let camera = DeployCamera::of_rig(src, &src.camera_name).unwrap();
        let mut reused = observer(src, camera, SceneParts::default());
        // also once the base has moved between demos: the cache must follow
        let moved = augmented(src, object_x(src), Isometry3::identity());
        for (d, demo) in [&demo, &moved].into_iter().enumerate() {
            for t in 0..demo.len() {
                let seed = 100 + t as u64;
                let (mut a, mut b) = (PointCloud::default(), PointCloud::default());
                reused.observe(src, demo, t, seed, &mut a).unwrap();
                let mut fresh = observer(src, camera, SceneParts::default());
                fresh.observe(src, demo, t, seed, &mut b).unwrap();
                assert!(
                    a.xyz == b.xyz && a.rgb == b.rgb,
                    "{setup:?} demo {d} frame {t}"
                );
                assert_eq!(
                    reused.visible_object_points(),
                    fresh.visible_object_points()
                );
            }
        }
    }
}

/// The deployment camera: an exterior source camera keeps the source's
/// calibration, the rig's wrist camera rides on its arm's TCP, and an
/// unknown name is refused naming the cameras there are.
#[test]
fn the_deployment_camera_is_where_the_rig_puts_it() {
    let src = parsed(CameraSetup::Exterior);
    match DeployCamera::of_rig(src, &src.camera_name).unwrap() {
        DeployCamera::Exterior {
            mobile_base_from_cam,
        } => {
            let want = src.world_from_mobile_base.inverse() * src.world_from_cam[0];
            let (dt, dr) = r2rgen::geom::pose_error(&mobile_base_from_cam, &want);
            assert!(dt < 1e-12 && dr < 1e-12);
        }
        other => panic!("{other:?}"),
    }
    let wrist = src
        .rig
        .cameras
        .iter()
        .find(|c| matches!(c.attach, CameraAttach::Wrist { .. }))
        .unwrap();
    let CameraAttach::Wrist { arm, ee_from_cam } = &wrist.attach else {
        unreachable!()
    };
    assert_eq!(
        DeployCamera::of_rig(src, &wrist.name).unwrap(),
        DeployCamera::Wrist {
            arm: *arm,
            ee_from_cam: *ee_from_cam
        }
    );
    // from a wrist recording, the rig's exterior camera sits where the
    // exterior recording's calibration put it (the same docked base)
    let from_wrist = parsed(CameraSetup::Wrist);
    match DeployCamera::of_rig(from_wrist, &src.camera_name).unwrap() {
        DeployCamera::Exterior {
            mobile_base_from_cam,
        } => {
            let want = src.world_from_mobile_base.inverse() * src.world_from_cam[0];
            let (dt, dr) = r2rgen::geom::pose_error(&mobile_base_from_cam, &want);
            assert!(dt < 1e-9 && dr < 1e-9, "{dt:e} m / {dr:e} rad");
        }
        other => panic!("{other:?}"),
    }
    let err = DeployCamera::of_rig(src, "nope").unwrap_err().to_string();
    for c in &src.rig.cameras {
        assert!(err.contains(&c.name), "{err}");
    }
    assert!(err.contains("nope"), "{err}");
}

/// Generation's observer (the samples' spacing and the environment's own
/// declared, the robot culled to the view) gives, bit for bit, what one
/// camera-aware processor gives for the whole scene that the test builds
/// itself: the environment, the box at its augmented pose and every robot
/// cluster, in that order, in the camera the test places; and it counts
/// as the box's visible points the processor's kept indices in the box's
/// range. The declared spacing changes the observation (so a declaration
/// that went missing would show). Also with a shrink rectangle, the middle
/// half of the image, and spacings wide enough that robot samples outside
/// it hide points inside (the wrist camera's gripper: so the robot's cull
/// must widen with the declared spacing).
#[test]
fn the_observation_is_the_processing_of_the_whole_scene() {
    // (camera, spacing, shrink rectangle, a second box: a copy of the first
    // upside down beside it, so its cloud's first point, a bottom corner,
    // faces the camera and follows the first box's last point: each box's
    // visible count must take it or leave it)
    let cases = [
        (CameraSetup::Exterior, 0.03f32, false, false),
        (CameraSetup::Wrist, 0.03, false, false),
        (CameraSetup::Exterior, 0.12, true, false),
        (CameraSetup::Wrist, 0.03, true, false),
        (CameraSetup::Wrist, 0.12, true, false),
        (CameraSetup::Exterior, 0.03, false, true),
    ];
    for (setup, spacing, shrink, two) in cases {
        let mut src = parsed(setup).clone();
        let mut second_seen = 0;
        let mut config = config(&src);
        if shrink {
            let k = &src.profile.intrinsics;
            config.shrink = Some(PixelRect {
                u0: k.width / 4,
                v0: k.height / 4,
                u1: 3 * k.width / 4,
                v1: 3 * k.height / 4,
            });
        }
        let mut demo = augmented(&src, object_x(&src), base_x());
        if two {
            // 8 cm further along y, half a turn about the box's own x axis
            let c = src.objects[0].world_from_obj[0];
            let x = Translation3::new(0.0, 0.08, 0.0)
                * object_x(&src)
                * c
                * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI)
                * c.inverse();
            let mut copy = src.objects[0].clone();
            copy.id = 2;
            demo.world_from_obj
                .push(copy.world_from_obj.iter().map(|p| x * p).collect());
            src.objects.push(copy);
        }
        let src = &src;
        let camera = DeployCamera::of_rig(src, &src.camera_name).unwrap();
        // wide enough that the footprints outgrow the patch at the quarter-size camera
        let env_spacing: std::sync::Arc<[f32]> = src.env_spacing_m.as_slice().into();
        let mut obs = observer_with(src, camera, SceneParts::default(), config.clone());
        obs.set_point_spacing(Some(spacing));
        obs.set_env_spacing(Some(env_spacing.clone()));
        let mut plain = observer_with(src, camera, SceneParts::default(), config.clone());
        let mut differs = 0;
        for t in 0..demo.len() {
            let cam_from_world = camera.world_from_cam(&demo, t).inverse();
            let mut scene = PointCloud::with_capacity(0, true);
            scene.extend_transformed(&src.env, &cam_from_world, [128; 3]);
            let env_len = scene.len();
            let mut ranges = Vec::new();
            for (k, o) in src.objects.iter().enumerate() {
                let begin = scene.len();
                scene.extend_transformed(
                    &o.cloud,
                    &(cam_from_world * demo.world_from_obj[k][t]),
                    [128; 3],
                );
                ranges.push(begin..scene.len());
            }
            // the robot as the observer draws it with the z-buffer on: its
            // near side
            robot_at(src, &demo, t, &cam_from_world, true, false, &mut scene);
            let mut p = CameraAwareProcessor::new(src.profile.intrinsics, config.clone()).unwrap();
            p.set_point_spacing(Some(spacing));
            p.set_prefix_spacing(Some(env_spacing.clone()));
            p.set_static_prefix(Some(StaticPrefix {
                version: 1,
                len: env_len,
            }));
            let seed = 40 + t as u64;
            let (mut want, mut got, mut without) = (
                PointCloud::default(),
                PointCloud::default(),
                PointCloud::default(),
            );
            p.process_points(&scene, CapSteps::default(), seed, &mut want)
                .unwrap();
            obs.observe(src, &demo, t, seed, &mut got).unwrap();
            assert!(
                got.xyz == want.xyz && got.rgb == want.rgb,
                "{setup:?} frame {t}"
            );
            let kept = p.last_kept_indices();
            let in_box: Vec<usize> = ranges
                .iter()
                .map(|r| kept.iter().filter(|i| r.contains(&(**i as usize))).count())
                .collect();
            assert_eq!(
                obs.visible_object_points(),
                in_box.as_slice(),
                "{setup:?} frame {t}"
            );
            if let Some(r) = ranges.get(1) {
                second_seen += usize::from(kept.contains(&(r.start as u32)));
            }
            plain.observe(src, &demo, t, seed, &mut without).unwrap();
            differs += usize::from(without.xyz != got.xyz);
        }
        assert!(
            differs > 0 || shrink,
            "{setup:?}: the declared spacing changed no frame"
        );
        assert!(
            !two || second_seen > 0,
            "the second box's first point is never kept"
        );
    }
}

/// The robot's declared sample spacing is what its densest samples are:
/// random samples at `ROBOT_DENSITY_PER_M2` per m² lie a mean
/// nearest-neighbour distance of `0.5 / sqrt(density)` apart (a Poisson
/// process on the surface), half of `robot_spacing_m`.
#[test]
fn the_robot_spacing_is_that_of_its_samples() {
    let src = parsed(CameraSetup::Exterior);
    let spacing = Observer::robot_spacing_m();
    assert!(
        (spacing - 1.0 / (Observer::ROBOT_DENSITY_PER_M2 as f32).sqrt()).abs() < 1e-9,
        "{spacing}"
    );
    let mut sampler = Observer::robot_sampler(&src.rig).unwrap();
    sampler.set_falloff(None);
    let mut cloud = PointCloud::default();
    let q = vec![src.replays[0].arms[0].joints[0].clone()];
    let w = vec![src.replays[0].arms[0].width[0]];
    sampler
        .sample_into(
            &src.rig,
            &src.world_from_mobile_base,
            src.lift,
            &q,
            &w,
            true,
            &Isometry3::identity(),
            &mut cloud,
        )
        .unwrap();
    // nearest neighbours on a 1 cm grid, for every 97th point
    let cell = |p: Vec3| {
        let c = (p * 100.0).floor();
        (c.x as i32, c.y as i32, c.z as i32)
    };
    let mut grid: HashMap<(i32, i32, i32), Vec<Vec3>> = HashMap::new();
    for p in &cloud.xyz {
        grid.entry(cell(*p)).or_default().push(*p);
    }
    let (mut sum, mut n) = (0.0f64, 0usize);
    for p in cloud.xyz.iter().step_by(97) {
        let (x, y, z) = cell(*p);
        let mut best = f32::INFINITY;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for o in grid.get(&(x + dx, y + dy, z + dz)).into_iter().flatten() {
                        let d = o.distance(*p);
                        if d > 0.0 && d < best {
                            best = d;
                        }
                    }
                }
            }
        }
        if best.is_finite() {
            sum += best as f64;
            n += 1;
        }
    }
    let mean = sum / n as f64;
    let want = 0.5 * spacing as f64;
    assert!(n > 500, "{n} points measured");
    assert!(
        mean > 0.7 * want && mean < 1.3 * want,
        "mean nearest-neighbour distance {mean:.5} m, want about {want:.5} m"
    );
}
