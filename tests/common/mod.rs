//! The small sim source bundle that `tests/parse.rs` and `tests/observe.rs`
//! share: the UR5e at a quarter-size camera, six frames, the arm moving and
//! a red box sliding and turning on the table, the commands leading the
//! state by a frame. Small enough that both files run in seconds
//! unoptimised (a mutation run's build).
#![allow(dead_code)]

use nalgebra::Isometry3;
use r2rgen::camera::CameraProfile;
use r2rgen::geom::{PointCloud, iso_from_xyz_rpy};
use r2rgen::robot::{CameraAttach, Rig, TriMesh, builtin_rig};
use r2rgen::sim::{
    BodyRole, RenderTarget, SensorModel, SimRobot, TableSpec, TriangleSoup, World,
    tabletop_environment,
};
use r2rgen::source::{
    Annotation, ArmFrame, BaseSection, Bundle, CameraSection, CameraSetup, EmptyScene, Frame,
    ObjectTrack, Recording, Segment, SegmentKind, Setup, rows_from_iso,
};

pub const FRAMES: usize = 6;
pub const BOX: [f64; 3] = [0.06, 0.06, 0.08];

/// The box's surface, object frame: its faces on a 1 cm grid.
pub fn box_template() -> PointCloud {
    let mut xyz = Vec::new();
    let n: [i32; 3] = BOX.map(|e| (e / 0.01).round() as i32);
    for x in 0..=n[0] {
        for y in 0..=n[1] {
            for z in 0..=n[2] {
                let on_face = x == 0 || y == 0 || z == 0 || x == n[0] || y == n[1] || z == n[2];
                if on_face {
                    let c = [x, y, z];
                    xyz.push(glam::Vec3::from_array(std::array::from_fn(|i| {
                        (c[i] as f64 * 0.01 - BOX[i] / 2.0) as f32
                    })));
                }
            }
        }
    }
    PointCloud::from_xyz(xyz)
}

/// The box's pose at frame `f` (world): it slides and turns on the table.
pub fn world_from_box(f: usize) -> Isometry3<f64> {
    iso_from_xyz_rpy(
        [-0.1 + 0.02 * f as f64, 0.01 * f as f64, 0.04],
        [0.0, 0.0, 0.1 * f as f64],
    )
}

/// The arm's joints at frame `f`: home, shoulder and wrist turning.
pub fn q_at(rig: &Rig, f: usize) -> Vec<f64> {
    let mut q = rig.arms[0].home.clone();
    q[0] += 0.03 * f as f64;
    q[4] -= 0.02 * f as f64;
    q
}

pub fn width_at(f: usize) -> f64 {
    0.08 - 0.01 * f as f64
}

/// The rig camera of `setup`, its profile at a quarter of the resolution.
pub fn camera(rig: &Rig, setup: CameraSetup) -> (usize, CameraProfile) {
    let cam = rig
        .cameras
        .iter()
        .position(|c| {
            matches!(c.attach, CameraAttach::Wrist { .. }) == (setup == CameraSetup::Wrist)
        })
        .unwrap();
    let mut profile = rig.cameras[cam].profile.clone();
    let k = &mut profile.intrinsics;
    // a pixel's centre is at its integer coordinate: scaling keeps the rays
    k.width /= 4;
    k.height /= 4;
    k.fx /= 4.0;
    k.fy /= 4.0;
    k.cx = (k.cx + 0.5) / 4.0 - 0.5;
    k.cy = (k.cy + 0.5) / 4.0 - 0.5;
    (cam, profile)
}

/// A source bundle of `replays` recordings seen by the `setup` camera.
pub fn bundle(setup: CameraSetup, replays: usize) -> Bundle {
    let table = TableSpec::default();
    let rig = builtin_rig("ur5e").unwrap();
    let (cam, profile) = camera(&rig, setup);
    let mut robot = SimRobot::docked(rig.clone(), &table).unwrap();
    let mut world = World {
        bodies: tabletop_environment(&table),
        robot: robot.clone(),
    };
    let obj_index = world.bodies.len();
    world.bodies.push(r2rgen::sim::Body {
        name: "box".into(),
        role: BodyRole::Object { id: 1 },
        mesh: TriMesh::cuboid(BOX),
        rgb: [200, 40, 40],
        world_from_body: world_from_box(0),
    });
    let k = profile.intrinsics;
    let mut soup = TriangleSoup::default();
    let mut t = RenderTarget::new(k.width, k.height);
    let sensor = SensorModel {
        range: profile.depth_range,
        ..Default::default()
    };
    let chain = &rig.arms[0].chain;
    let mut recordings = vec![Recording::default(); replays];
    let (mut poses, mut mask, mut cams) = (Vec::new(), Vec::new(), Vec::new());
    for f in 0..FRAMES {
        world.robot.q[0] = q_at(&rig, f);
        world.robot.width[0] = width_at(f);
        world.bodies[obj_index].world_from_body = world_from_box(f);
        let world_from_cam = world.robot.world_from_cam(cam).unwrap();
        let cam_from_world = world_from_cam.inverse();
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
        poses.push(cam_from_world * world_from_box(f));
        cams.push(world_from_cam);
        let arm = ArmFrame {
            name: "arm".into(),
            joints: q_at(&rig, f),
            gripper_width: width_at(f),
            base_from_ee: chain.fk(&q_at(&rig, f)).unwrap(),
            world_from_base: world.robot.world_from_arm_base(0),
            // the command leads the state by a frame
            action_base_from_ee: chain.fk(&q_at(&rig, f + 1)).unwrap(),
            action_gripper_width: width_at(f + 1),
        };
        for (r, rec) in recordings.iter_mut().enumerate() {
            let r2rgen::camera::DepthImage::Millimetres { data, .. } =
                sensor.capture(&t, (r * 1000 + f) as u64)
            else {
                panic!("the sensor returns millimetres")
            };
            rec.frames.push(Frame {
                depth_mm: data,
                colour: t.rgb.clone(),
                world_from_cam,
                arms: vec![arm.clone()],
            });
        }
    }
    // the empty scene: the first frame's view without the box
    world.bodies.pop();
    world.robot.q[0] = q_at(&rig, 0);
    world.robot.width[0] = width_at(0);
    world
        .render(&cams[0].inverse(), &k, &mut soup, &mut t)
        .unwrap();
    let r2rgen::camera::DepthImage::Millimetres {
        data: empty_depth, ..
    } = sensor.capture(&t, 99)
    else {
        panic!("the sensor returns millimetres")
    };
    robot.q[0] = q_at(&rig, 0);
    let world_from_base = robot.world_from_arm_base(0);
    let calibration = match setup {
        CameraSetup::Exterior => world_from_base.inverse() * cams[0],
        CameraSetup::Wrist => {
            (world_from_base * chain.fk(&q_at(&rig, 0)).unwrap()).inverse() * cams[0]
        }
    };
    Bundle {
        setup: Setup {
            robot: "ur5e".into(),
            task: None,
            rate_hz: 5.0,
            replays,
            camera: CameraSection {
                name: rig.cameras[cam].name.clone(),
                setup,
                arm: "arm".into(),
                calibration: rows_from_iso(&calibration),
                profile,
            },
            base: BaseSection {
                world_from_mobile_base: rows_from_iso(&robot.world_from_mobile_base),
                lift: robot.lift,
            },
        },
        annotation: Annotation {
            masks: [(1, "masks/1.png".to_string())].into_iter().collect(),
            arms: vec!["arm".into()],
            annotations: vec![
                segment(2, SegmentKind::Motion, vec![]),
                segment(FRAMES - 1, SegmentKind::Skill, vec![1]),
            ],
        },
        recordings,
        objects: vec![ObjectTrack {
            id: 1,
            template: box_template(),
            mask,
            cam_from_obj: poses,
        }],
        rig: None,
        empty_scene: EmptyScene {
            depth_mm: empty_depth,
            colour: t.rgb.clone(),
            views: vec![],
        },
    }
}

/// An annotation segment starting at `frame` on `target`, nothing in hand.
pub fn segment(frame: usize, kind: SegmentKind, target: Vec<u32>) -> Segment {
    Segment {
        frame,
        kind,
        target,
        hand: vec![],
        left_hand: vec![],
        right_hand: vec![],
    }
}
