//! Source bundles: write -> read round trip, and every reader error.

use std::path::Path;

use r2rgen::geom::{PointCloud, iso_from_xyz_rpy};
use r2rgen::robot::{TriMesh, builtin_rig};
use r2rgen::sim::{
    BodyRole, RenderTarget, SensorModel, SimRobot, TableSpec, TriangleSoup, World,
    tabletop_environment,
};
use r2rgen::source::{
    Annotation, ArmFrame, BaseSection, Bundle, CameraSection, CameraSetup, EmptyScene, Frame,
    ObjectTrack, Recording, ScanArm, ScanCamera, ScanView, Segment, SegmentKind, Setup,
    rows_from_iso,
};

const FRAMES: usize = 6;

/// A small bundle from the sim: a box slides across the table in front of the UR5e.
fn sim_bundle(replays: usize) -> Bundle {
    let table = TableSpec::default();
    let robot = SimRobot::docked(builtin_rig("ur5e").unwrap(), &table).unwrap();
    let cam = 0;
    let world_from_cam = robot.world_from_cam(cam).unwrap();
    let profile = robot.rig.cameras[cam].profile.clone();
    let mut world = World {
        bodies: tabletop_environment(&table),
        robot,
    };
    let obj_index = world.bodies.len();
    world.bodies.push(r2rgen::sim::Body {
        name: "box".into(),
        role: BodyRole::Object { id: 1 },
        mesh: TriMesh::cuboid([0.06, 0.06, 0.08]),
        rgb: [200, 40, 40],
        world_from_body: iso_from_xyz_rpy([-0.1, 0.0, 0.04], [0.0; 3]),
    });
    let k = profile.intrinsics;
    let mut soup = TriangleSoup::default();
    let mut t = RenderTarget::new(k.width, k.height);
    let sensor = SensorModel {
        range: profile.depth_range,
        ..Default::default()
    };
    let cam_from_world = world_from_cam.inverse();
    let robot = world.robot.clone();
    let arm = ArmFrame {
        name: "arm".into(),
        joints: robot.q[0].clone(),
        gripper_width: robot.width[0],
        base_from_ee: robot.rig.arms[0].chain.fk(&robot.q[0]).unwrap(),
        world_from_base: robot.world_from_arm_base(0),
        action_base_from_ee: robot.rig.arms[0].chain.fk(&robot.q[0]).unwrap(),
        action_gripper_width: 0.05,
    };
    let mut recordings = vec![Recording::default(); replays];
    let mut poses = Vec::new();
    let mut mask = Vec::new();
    for f in 0..FRAMES {
        world.bodies[obj_index].world_from_body = iso_from_xyz_rpy(
            [-0.1 + 0.02 * f as f64, 0.01 * f as f64, 0.04],
            [0.0, 0.0, 0.1 * f as f64],
        );
        world
            .render(&cam_from_world, &k, &mut soup, &mut t)
            .unwrap();
        if f == 0 {
            mask = t
                .body
                .iter()
                .map(|b| if *b as usize == obj_index + 1 { 255 } else { 0 })
                .collect();
        }
        poses.push(cam_from_world * world.bodies[obj_index].world_from_body);
        for (r, rec) in recordings.iter_mut().enumerate() {
            let r2rgen::camera::DepthImage::Millimetres { data, .. } =
                sensor.capture(&t, (r * 1000 + f) as u64)
            else {
                panic!()
            };
            rec.frames.push(Frame {
                depth_mm: data,
                colour: t.rgb.clone(),
                world_from_cam,
                arms: vec![arm.clone()],
            });
        }
    }
    // a half turn (a camera looking straight down at the box) survives the 4x4 text
    poses[3] = nalgebra::Isometry3::from_parts(
        poses[3].translation,
        nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Vector3::y_axis(),
            std::f64::consts::PI,
        ),
    );
    world.bodies.pop();
    world
        .render(&cam_from_world, &k, &mut soup, &mut t)
        .unwrap();
    let r2rgen::camera::DepthImage::Millimetres {
        data: empty_depth, ..
    } = sensor.capture(&t, 99)
    else {
        panic!()
    };
    let template = PointCloud::from_xyz(TriMesh::cuboid([0.06, 0.06, 0.08]).vertices);
    let annotation = Annotation {
        masks: [(1, "masks/1.png".to_string())].into_iter().collect(),
        arms: vec!["arm".into()],
        annotations: vec![
            Segment {
                frame: 2,
                kind: SegmentKind::Motion,
                target: vec![],
                hand: vec![],
                left_hand: vec![],
                right_hand: vec![],
            },
            Segment {
                frame: FRAMES - 1,
                kind: SegmentKind::Skill,
                target: vec![1],
                hand: vec![],
                left_hand: vec![],
                right_hand: vec![],
            },
        ],
    };
    let mb = robot.world_from_mobile_base;
    let base_from_cam = robot.world_from_arm_base(0).inverse() * world_from_cam;
    Bundle {
        setup: Setup {
            robot: "ur5e".into(),
            task: None,
            rate_hz: 5.0,
            replays,
            camera: CameraSection {
                name: "exterior".into(),
                setup: CameraSetup::Exterior,
                arm: "arm".into(),
                calibration: rows_from_iso(&base_from_cam),
                profile,
            },
            base: BaseSection {
                world_from_mobile_base: rows_from_iso(&mb),
                lift: robot.lift,
            },
        },
        annotation,
        recordings,
        objects: vec![ObjectTrack {
            id: 1,
            template,
            mask,
            cam_from_obj: poses,
        }],
        rig: None,
        empty_scene: EmptyScene {
            views: vec![
                ScanView {
                    world_from_cam: nalgebra::Translation3::new(0.1, 0.0, 0.0) * world_from_cam,
                    arms: vec![ScanArm {
                        name: "arm".into(),
                        joints: robot.q[0].clone(),
                        gripper_width: robot.width[0],
                    }],
                    camera: None,
                    depth_mm: empty_depth.iter().map(|d| d.saturating_add(3)).collect(),
                    colour: t.rgb.clone(),
                },
                {
                    // another camera's view (an exterior source's wrist sweep)
                    let wrist = r2rgen::camera::builtin_profile("femto_bolt_wfov_binned").unwrap();
                    let n = (wrist.intrinsics.width * wrist.intrinsics.height) as usize;
                    ScanView {
                        world_from_cam,
                        arms: vec![ScanArm {
                            name: "arm".into(),
                            joints: robot.q[0].clone(),
                            gripper_width: robot.width[0],
                        }],
                        camera: Some(ScanCamera {
                            intrinsics: wrist.intrinsics,
                            depth_range: wrist.depth_range,
                        }),
                        depth_mm: (0..n).map(|i| (400 + i % 700) as u16).collect(),
                        colour: vec![[9, 8, 7]; n],
                    }
                },
            ],
            depth_mm: empty_depth,
            colour: t.rgb.clone(),
        },
    }
}

fn assert_close(a: &Bundle, b: &Bundle) {
    // poses go through 9-decimal text files and MCAP float64; everything else is exact
    assert_eq!(a.setup, b.setup);
    assert_eq!(a.annotation, b.annotation);
    assert_eq!(a.recordings.len(), b.recordings.len());
    for (r, (x, y)) in a.recordings.iter().zip(&b.recordings).enumerate() {
        assert_eq!(x.frames.len(), y.frames.len());
        for (f, (p, q)) in x.frames.iter().zip(&y.frames).enumerate() {
            assert!(
                p.depth_mm == q.depth_mm,
                "recording {r} frame {f}: depth differs"
            );
            assert!(
                p.colour == q.colour,
                "recording {r} frame {f}: colour differs"
            );
            assert_eq!(
                p.world_from_cam, q.world_from_cam,
                "recording {r} frame {f}"
            );
            assert_eq!(p.arms, q.arms, "recording {r} frame {f}");
        }
    }
    assert!(a.empty_scene == b.empty_scene, "empty scene differs");
    for (x, y) in a.objects.iter().zip(&b.objects) {
        assert_eq!((x.id, &x.template, &x.mask), (y.id, &y.template, &y.mask));
        for (p, q) in x.cam_from_obj.iter().zip(&y.cam_from_obj) {
            let (dt, dr) = r2rgen::geom::pose_error(p, q);
            assert!(dt < 1e-8 && dr < 1e-7, "{dt} {dr}");
        }
    }
}

#[test]
fn bundle_round_trips_and_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let b = sim_bundle(3);
    let out = dir.path().join("demo");
    b.write(&out).unwrap();
    let back = Bundle::read(&out).unwrap();
    assert_eq!(back.frame_count(), FRAMES);
    assert_eq!(back.recordings.len(), 3);
    assert_ne!(
        back.recordings[0].frames[0].depth_mm, back.recordings[1].frames[0].depth_mm,
        "replays have their own noise"
    );
    assert_close(&b, &back);
    // same content, byte-identical files
    let out2 = dir.path().join("demo2");
    b.write(&out2).unwrap();
    for f in [
        "recording.mcap",
        "recording_2.mcap",
        "setup.toml",
        "annotation.json",
        "masks/1.png",
        "poses/1/000003.txt",
        "empty_scene/depth.png",
        "empty_scene/views/00/depth.png",
        "empty_scene/views/00/view.json",
        "empty_scene/views/01/depth.png",
    ] {
        assert_eq!(
            std::fs::read(out.join(f)).unwrap(),
            std::fs::read(out2.join(f)).unwrap(),
            "{f}"
        );
    }
    // an existing directory is never overwritten
    assert!(
        b.write(&out)
            .unwrap_err()
            .to_string()
            .contains("already exists")
    );
    // the mask marks the box's first-frame pixels
    assert!(back.objects[0].mask.iter().filter(|m| **m == 255).count() > 500);
    // CI keeps a copy for tools/check_mcap.py (the Python `mcap` reader)
    if let Ok(keep) = std::env::var("R2RGEN_BUNDLE_OUT") {
        let keep = std::path::PathBuf::from(keep);
        let _ = std::fs::remove_dir_all(&keep);
        b.write(&keep).unwrap();
    }
}

fn expect_error(dir: &Path, needles: &[&str]) {
    let e = Bundle::read(dir).unwrap_err().to_string();
    for n in needles {
        assert!(e.contains(n), "expected '{n}' in: {e}");
    }
}

fn fresh(root: &Path, name: &str, replays: usize) -> std::path::PathBuf {
    let p = root.join(name);
    sim_bundle(replays).write(&p).unwrap();
    p
}

#[test]
fn reader_errors_name_file_field_and_frame() {
    let root = tempfile::tempdir().unwrap();
    let r = root.path();
    // a missing pose file
    let d = fresh(r, "missing_pose", 1);
    std::fs::remove_file(d.join("poses/1/000004.txt")).unwrap();
    expect_error(&d, &["000004.txt", "pose", "frame 4", "missing"]);
    // a NaN pose
    let d = fresh(r, "nan_pose", 1);
    std::fs::write(
        d.join("poses/1/000002.txt"),
        "1 0 0 NaN\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    expect_error(&d, &["000002.txt", "frame 2", "non-finite"]);
    // an unknown object id in a segment
    let d = fresh(r, "unknown_id", 1);
    let a = std::fs::read_to_string(d.join("annotation.json"))
        .unwrap()
        .replace(
            "\"target\": [\n        1\n      ]",
            "\"target\": [\n        7\n      ]",
        );
    std::fs::write(d.join("annotation.json"), a).unwrap();
    expect_error(&d, &["annotation.json", "unknown object id 7"]);
    // overlapping segments
    let d = fresh(r, "overlap", 1);
    let mut ann: Annotation =
        serde_json::from_str(&std::fs::read_to_string(d.join("annotation.json")).unwrap()).unwrap();
    ann.annotations.insert(
        1,
        Segment {
            frame: 1,
            kind: SegmentKind::Motion,
            target: vec![],
            hand: vec![],
            left_hand: vec![],
            right_hand: vec![],
        },
    );
    std::fs::write(
        d.join("annotation.json"),
        serde_json::to_string(&ann).unwrap(),
    )
    .unwrap();
    expect_error(&d, &["annotation.json", "annotations[1]", "overlap"]);
    // out-of-range segment
    let mut ann2: Annotation = serde_json::from_str(
        &std::fs::read_to_string(fresh(r, "range", 1).join("annotation.json")).unwrap(),
    )
    .unwrap();
    ann2.annotations.last_mut().unwrap().frame = 40;
    std::fs::write(
        r.join("range/annotation.json"),
        serde_json::to_string(&ann2).unwrap(),
    )
    .unwrap();
    expect_error(&r.join("range"), &["annotation.json", "out of range"]);
    // a skill with no objects
    let mut ann3 = ann2.clone();
    ann3.annotations.last_mut().unwrap().frame = FRAMES - 1;
    ann3.annotations.last_mut().unwrap().target.clear();
    std::fs::write(
        r.join("range/annotation.json"),
        serde_json::to_string(&ann3).unwrap(),
    )
    .unwrap();
    expect_error(&r.join("range"), &["skill with no objects"]);
    // a mask of the wrong size
    let d = fresh(r, "small_mask", 1);
    std::fs::write(
        d.join("masks/1.png"),
        r2rgen::source::image::encode_png(
            320,
            288,
            r2rgen::source::image::PngKind::Grey8,
            &vec![0; 320 * 288],
        )
        .unwrap(),
    )
    .unwrap();
    expect_error(&d, &["masks/1.png", "320x288", "640x576"]);
    // frame counts that disagree: replay 1 taken from a shorter recording
    let d = fresh(r, "counts", 2);
    let mut short = sim_bundle(1);
    short.recordings[0].frames.truncate(4);
    for o in &mut short.objects {
        o.cam_from_obj.truncate(4);
    }
    short.annotation.annotations.last_mut().unwrap().frame = 3;
    short.write(&r.join("short")).unwrap();
    std::fs::copy(r.join("short/recording.mcap"), d.join("recording_1.mcap")).unwrap();
    expect_error(&d, &["recording_1.mcap", "4 frames", "6"]);
    // more pose files than frames
    let d = fresh(r, "extra_pose", 1);
    std::fs::copy(d.join("poses/1/000000.txt"), d.join("poses/1/000006.txt")).unwrap();
    expect_error(&d, &["poses/1/000006.txt", "beyond the 6 recorded frames"]);
    // one far past the end (only the next frame's was looked for), and one
    // not named for a frame at all
    for name in ["000050.txt", "pose_extra.txt"] {
        let d = fresh(r, &format!("extra_{name}"), 1);
        std::fs::copy(d.join("poses/1/000000.txt"), d.join("poses/1").join(name)).unwrap();
        expect_error(
            &d,
            &[&format!("poses/1/{name}"), "beyond the 6 recorded frames"],
        );
    }
    // scan views: a gap in their numbering, an arm the annotation lacks, a wrong size
    let d = fresh(r, "view_gap", 1);
    std::fs::rename(
        d.join("empty_scene/views/01"),
        d.join("empty_scene/views/02"),
    )
    .unwrap();
    expect_error(&d, &["empty_scene/views", "without a gap"]);
    // view 00's view.json with `from` replaced by `to`, and what the reader must say
    let edited_view = |name: &str, from: &str, to: &str, needles: &[&str]| {
        let d = fresh(r, name, 1);
        let json = d.join("empty_scene/views/00/view.json");
        let v = std::fs::read_to_string(&json).unwrap().replace(from, to);
        std::fs::write(&json, v).unwrap();
        expect_error(&d, needles);
    };
    edited_view(
        "view_arm",
        "\"arm\"",
        "\"left\"",
        &["empty_scene/views/00/view.json", "arms", "left"],
    );
    edited_view(
        "view_typo",
        "gripper_width",
        "gripper_widht",
        &["empty_scene/views/00/view.json", "unknown field"],
    );
    let d = fresh(r, "view_size", 1);
    std::fs::write(
        d.join("empty_scene/views/00/depth.png"),
        r2rgen::source::image::encode_depth_png(320, 288, &vec![0; 320 * 288]).unwrap(),
    )
    .unwrap();
    expect_error(&d, &["empty_scene/views/00/depth.png", "320x288"]);
    // a view of another camera is read at that camera's size
    let d = fresh(r, "view_camera_size", 1);
    std::fs::copy(
        d.join("empty_scene/views/00/depth.png"),
        d.join("empty_scene/views/01/depth.png"),
    )
    .unwrap();
    expect_error(&d, &["empty_scene/views/01/depth.png", "camera is 512x512"]);
    // a corrupt MCAP
    let d = fresh(r, "corrupt", 1);
    std::fs::write(d.join("recording.mcap"), b"not an mcap").unwrap();
    expect_error(&d, &["recording.mcap", "mcap"]);
}

#[test]
fn a_segment_lists_the_objects_of_every_hand() {
    let s = Segment {
        frame: 9,
        kind: SegmentKind::Skill,
        target: vec![7],
        hand: vec![1],
        left_hand: vec![2, 4],
        right_hand: vec![3],
    };
    assert_eq!(s.in_hand().collect::<Vec<_>>(), vec![1, 2, 4, 3]);
    let bare = Segment {
        hand: vec![],
        left_hand: vec![],
        right_hand: vec![],
        ..s.clone()
    };
    assert_eq!(bare.in_hand().count(), 0, "the target is not in hand");
}
