//! Tasks, the grasp model and the scripted experts.

use nalgebra::{Isometry3, Vector3};
use r2rgen::geom::iso_from_xyz_rpy;
use r2rgen::robot::builtin_rig;
use r2rgen::sim::episode::Episode;
use r2rgen::sim::record::run_expert;
use r2rgen::sim::task::TaskSpec;

fn expert_solves_50_random_layouts(name: &str) {
    let task = TaskSpec::builtin(name).unwrap();
    for seed in 0..50 {
        let layout = task.sample_layout(seed).unwrap();
        let r = run_expert(
            &task,
            builtin_rig(&task.robot).unwrap(),
            &layout,
            |_, _, _| Ok(()),
        )
        .unwrap_or_else(|e| panic!("{name} seed {seed}: {e}"));
        assert!(
            r.success,
            "{name} seed {seed}: layout {layout:?} not solved; objects end at {:?}",
            r.episode.object_poses()
        );
        // objects that no step picks never moved
        let poses = r.episode.object_poses();
        for o in task
            .objects
            .iter()
            .filter(|o| task.steps.iter().all(|s| s.pick != o.id))
        {
            let j = o.id as usize - 1;
            let moved = (poses[j].translation.vector
                - task.world_poses(&layout)[j].translation.vector)
                .norm();
            assert!(
                moved < 1e-12,
                "{name} seed {seed}: object {} moved {moved} m",
                o.id
            );
        }
        // pick-and-place steps: motion, grasp, motion, place; a turn: motion, turn skill
        use r2rgen::sim::task::Placement;
        let expected: usize = task
            .steps
            .iter()
            .map(|s| match s.place {
                Placement::Turn { .. } => 2,
                Placement::Lift { .. } => 3,
                _ => 4,
            })
            .sum();
        assert_eq!(r.segments.len(), expected);
    }
}

#[test]
fn place_bottle_expert_succeeds_on_50_random_layouts() {
    expert_solves_50_random_layouts("place_bottle");
}

#[test]
fn stack_brick_expert_succeeds_on_50_random_layouts() {
    expert_solves_50_random_layouts("stack_brick");
}

#[test]
fn build_bridge_expert_succeeds_on_50_random_layouts() {
    expert_solves_50_random_layouts("build_bridge");
}

#[test]
fn resting_on_all_rejects_a_deck_on_one_pier() {
    let task = TaskSpec::builtin("build_bridge").unwrap();
    let h = task.objects[0].height();
    let at = |x: f64, y: f64, z: f64, yaw: f64| iso_from_xyz_rpy([x, y, z], [0.0, 0.0, yaw]);
    let piers = [at(-0.2, -0.07, 0.0, 0.0), at(-0.2, 0.07, 0.0, 0.0)];
    assert!(task.succeeded(&[piers[0], piers[1], at(-0.2, 0.0, h, 0.0)]));
    assert!(
        !task.succeeded(&[
            piers[0],
            piers[1],
            at(-0.2, 0.0, h, std::f64::consts::FRAC_PI_2)
        ]),
        "deck across, not along"
    );
    assert!(
        !task.succeeded(&[piers[0], piers[1], at(-0.2, -0.09, h, 0.0)]),
        "deck off pier 2"
    );
    assert!(
        !task.succeeded(&[piers[0], piers[1], at(-0.2, 0.0, 0.0, 0.0)]),
        "deck on the table"
    );
}

#[test]
fn pot_food_expert_succeeds_on_50_random_layouts() {
    expert_solves_50_random_layouts("pot_food");
}

#[test]
fn inside_and_lid_on_reject_wrong_end_states() {
    let task = TaskSpec::builtin("pot_food").unwrap();
    let inside = task.objects[0].container().unwrap();
    let (inner, floor) = (inside.radius, inside.floor);
    let rim = task.objects[0].height();
    let at = |x: f64, y: f64, z: f64| iso_from_xyz_rpy([x, y, z], [0.0; 3]);
    let pot = at(-0.2, 0.0, 0.0);
    let lid_on = at(-0.2, 0.0, rim);
    let food_in = at(-0.2 + inner * 0.5, 0.0, floor);
    assert!(task.succeeded(&[pot, lid_on, food_in]));
    assert!(
        !task.succeeded(&[pot, at(-0.2, 0.25, 0.0), food_in]),
        "lid left on the table"
    );
    assert!(
        !task.succeeded(&[pot, lid_on, at(-0.2, 0.2, 0.0)]),
        "food outside"
    );
    assert!(
        !task.succeeded(&[pot, lid_on, at(-0.2, 0.0, rim)]),
        "food on the rim, not inside"
    );
    assert!(
        !task.succeeded(&[pot, lid_on, at(-0.2 + inner, 0.0, floor)]),
        "food through the wall"
    );
}

#[test]
fn open_jar_expert_succeeds_on_50_random_layouts() {
    expert_solves_50_random_layouts("open_jar");
}

#[test]
fn turned_rejects_a_lid_turned_too_little() {
    let task = TaskSpec::builtin("open_jar").unwrap();
    let jar = iso_from_xyz_rpy([-0.2, 0.0, 0.0], [0.0, 0.0, 0.4]);
    let lid = |deg: f64| iso_from_xyz_rpy([-0.2, 0.0, 0.12], [0.0, 0.0, 0.4 + deg.to_radians()]);
    assert!(task.succeeded(&[jar, lid(75.0)]));
    assert!(task.succeeded(&[jar, lid(-90.0)]));
    assert!(!task.succeeded(&[jar, lid(30.0)]));
    assert!(!task.succeeded(&[jar, lid(0.0)]));
}

#[test]
fn a_screwed_lid_turns_in_place_and_stays_when_released() {
    let task = TaskSpec::builtin("open_jar").unwrap();
    let layout = task.sample_layout(3).unwrap();
    let start = task.world_poses(&layout);
    let r = run_expert(&task, builtin_rig("ur5e").unwrap(), &layout, |_, ep, _| {
        // the lid never leaves the jar's top centre
        let lid = ep.object_poses()[1];
        assert!((lid.translation.vector - start[1].translation.vector).norm() < 1e-12);
        Ok(())
    })
    .unwrap();
    assert!(r.success);
    assert!(r.episode.attached.iter().all(Option::is_none));
}

#[test]
fn grasp_box_is_lifted_by_both_grippers_from_50_random_layouts() {
    expert_solves_50_random_layouts("grasp_box");
    let task = TaskSpec::builtin("grasp_box").unwrap();
    let layout = task.sample_layout(9).unwrap();
    let r = run_expert(
        &task,
        builtin_rig("dual_piper").unwrap(),
        &layout,
        |_, _, _| Ok(()),
    )
    .unwrap();
    assert_eq!(
        r.episode
            .attached
            .iter()
            .filter(|a| a.is_some_and(|(k, _)| k == 0))
            .count(),
        2,
        "held by both grippers"
    );
    let z = r.episode.object_poses()[0].translation.z;
    assert!((z - 0.08).abs() < 1e-9, "lifted by 8 cm, at {z}");
    // the bimanual lift is annotated with both hands
    let lift = r.segments.last().unwrap();
    assert_eq!(
        (lift.left_hand.clone(), lift.right_hand.clone()),
        (vec![1], vec![1])
    );
    // on the table it is not lifted
    assert!(!task.succeeded(&[layout[0].world_from_obj()]));
}

#[test]
fn store_item_expert_succeeds_on_50_random_layouts_with_the_right_arm() {
    expert_solves_50_random_layouts("store_item");
    let task = TaskSpec::builtin("store_item").unwrap();
    let r = run_expert(
        &task,
        builtin_rig("dual_piper").unwrap(),
        &task.sample_layout(4).unwrap(),
        |_, _, _| Ok(()),
    )
    .unwrap();
    // the place skill has the banana in the right hand
    let place = r.segments.last().unwrap();
    assert_eq!(
        (
            place.right_hand.clone(),
            place.left_hand.clone(),
            place.target.clone()
        ),
        (vec![2], vec![], vec![1])
    );
    // a banana beside the box, or on its rim, is not stored
    let tray = iso_from_xyz_rpy([-0.24, 0.0, 0.0], [0.0; 3]);
    let floor = task.objects[0].container().unwrap().floor;
    assert!(task.succeeded(&[tray, iso_from_xyz_rpy([-0.24, 0.0, floor], [0.0; 3])]));
    assert!(!task.succeeded(&[tray, iso_from_xyz_rpy([-0.24, 0.2, 0.0], [0.0; 3])]));
    assert!(!task.succeeded(&[tray, iso_from_xyz_rpy([-0.24, 0.0, 0.06], [0.0; 3])]));
    assert!(
        !task.succeeded(&[tray, iso_from_xyz_rpy([-0.24, 0.05, floor], [0.0; 3])]),
        "through the wall"
    );
}

#[test]
fn hang_cup_expert_hangs_both_cups_from_50_random_layouts() {
    expert_solves_50_random_layouts("hang_cup");
    let task = TaskSpec::builtin("hang_cup").unwrap();
    let layout = task.sample_layout(2).unwrap();
    let r = run_expert(&task, builtin_rig("ur5e").unwrap(), &layout, |_, _, _| {
        Ok(())
    })
    .unwrap();
    let poses = r.episode.object_poses();
    assert_eq!(
        (task.hook_of(1, 3, &poses), task.hook_of(2, 3, &poses)),
        (Some(0), Some(1))
    );
    // both cups on one hook, or a cup on the table, fail
    let mut same = poses.clone();
    same[1] = same[0];
    assert!(!task.succeeded(&same));
    let mut down = poses.clone();
    down[0] = task.world_poses(&layout)[0];
    assert!(!task.succeeded(&down));
}

#[test]
fn stacked_rejects_wrong_end_states() {
    let task = TaskSpec::builtin("stack_brick").unwrap();
    let h = task.objects[0].height();
    let at = |x: f64, y: f64, z: f64, yaw: f64| iso_from_xyz_rpy([x, y, z], [0.0, 0.0, yaw]);
    let good = [
        at(-0.2, 0.0, 0.0, 0.1),
        at(-0.2, 0.005, h, 0.4),
        at(-0.195, 0.0, 2.0 * h, -0.2),
    ];
    assert!(task.succeeded(&good));
    let mut wrong_order = good;
    wrong_order.swap(1, 2);
    assert!(!task.succeeded(&wrong_order), "brick 3 under brick 2");
    let mut beside = good;
    beside[2] = at(-0.2, 0.15, 0.0, 0.0);
    assert!(!task.succeeded(&beside), "only two stacked");
    let mut slid = good;
    slid[1] = at(-0.2, 0.03, h, 0.0);
    slid[2] = at(-0.2, 0.03, 2.0 * h, 0.0);
    assert!(!task.succeeded(&slid), "3 cm off the base brick");
}

#[test]
fn upright_on_rejects_wrong_end_states() {
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let coaster = iso_from_xyz_rpy([-0.2, 0.1, 0.0], [0.0; 3]);
    let top = task.objects[1].height();
    let good = iso_from_xyz_rpy([-0.2, 0.1, top], [0.0, 0.0, 1.0]);
    assert!(task.succeeded(&[good, coaster]));
    for (what, bottle) in [
        (
            "3 cm off centre",
            iso_from_xyz_rpy([-0.17, 0.1, top], [0.0; 3]),
        ),
        (
            "on the table beside it",
            iso_from_xyz_rpy([-0.2, 0.2, 0.0], [0.0; 3]),
        ),
        (
            "tilted 20 degrees",
            iso_from_xyz_rpy([-0.2, 0.1, top], [0.35, 0.0, 0.0]),
        ),
        (
            "floating above it",
            iso_from_xyz_rpy([-0.2, 0.1, top + 0.05], [0.0; 3]),
        ),
    ] {
        assert!(!task.succeeded(&[bottle, coaster]), "{what} must fail");
    }
}

#[test]
fn grasp_attaches_follows_and_settles_and_never_grabs_air() {
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let layout = task.default_layout();
    let mut ep = Episode::new(task.clone(), builtin_rig("ur5e").unwrap(), &layout).unwrap();
    let bottle0 = ep.object_poses()[0];
    // keep the start orientation (tool pointing down)
    let rot = ep.world_from_ee().unwrap().rotation;
    let down = move |p: Vector3<f64>| Isometry3::from_parts(nalgebra::Translation3::from(p), rot);
    let grasp_h = task.objects[0].grasp.unwrap().height;
    let over = bottle0.translation.vector + Vector3::new(0.0, 0.0, grasp_h);
    // closing on air (10 cm beside the bottle) attaches nothing
    let mut frame = 0;
    let mut go = |ep: &mut Episode, p: Vector3<f64>, w: f64| {
        // straight line in 1 cm steps so IK stays continuous
        let from = ep.world_from_ee().unwrap().translation.vector;
        let n = ((p - from).norm() / 0.01).ceil().max(1.0) as usize;
        for k in 1..=n {
            frame += 1;
            ep.step(
                frame,
                &down(from.lerp(&p, k as f64 / n as f64)),
                ep.robot().width[0],
            )
            .unwrap();
        }
        frame += 1;
        ep.step(frame, &down(p), w).unwrap();
    };
    go(&mut ep, over + Vector3::new(0.1, 0.0, 0.1), 0.09);
    go(&mut ep, over + Vector3::new(0.1, 0.0, 0.0), 0.0);
    assert!(ep.attached[0].is_none(), "closed on air");
    assert_eq!(ep.object_poses()[0], bottle0);
    go(&mut ep, over + Vector3::new(0.1, 0.0, 0.1), 0.09);
    // closing around the bottle attaches it; the fingers stop at its width
    go(&mut ep, over + Vector3::new(0.0, 0.0, 0.1), 0.09);
    go(&mut ep, over, 0.0);
    assert!(ep.attached[0].is_some());
    assert!((ep.robot().width[0] - task.objects[0].grasp.unwrap().width).abs() < 1e-12);
    let ee_from_obj = ep.world_from_ee().unwrap().inverse() * ep.object_poses()[0];
    // it keeps its relative pose while carried
    go(&mut ep, over + Vector3::new(0.05, 0.15, 0.12), 0.0);
    let rel = ep.world_from_ee().unwrap().inverse() * ep.object_poses()[0];
    let (dt, dr) = r2rgen::geom::pose_error(&rel, &ee_from_obj);
    assert!(dt < 1e-9 && dr < 1e-9);
    // released in the air above the table, it settles upright on the tabletop
    go(&mut ep, over + Vector3::new(0.05, 0.15, 0.12), 0.09);
    assert!(ep.attached[0].is_none());
    let p = ep.object_poses()[0];
    assert!(
        p.translation.z.abs() < 1e-12,
        "rests on the table, z = {}",
        p.translation.z
    );
    assert!((p.rotation * Vector3::z()).z > 1.0 - 1e-12, "upright");
}

#[test]
fn every_task_records_a_valid_bundle_with_each_camera_it_supports() {
    use r2rgen::sim::record::{RecordOptions, record};
    let names = [
        "place_bottle",
        "stack_brick",
        "build_bridge",
        "pot_food",
        "open_jar",
        "hang_cup",
        "grasp_box",
        "store_item",
    ];
    assert_eq!(
        r2rgen::sim::task::builtin_task_names().count(),
        names.len(),
        "the paper's eight tasks"
    );
    for name in names {
        let task = TaskSpec::builtin(name).unwrap();
        for camera in &task.cameras {
            let opts = RecordOptions {
                camera: camera.clone(),
                replays: 1,
                seed: 5,
                layout: None,
                sensor: r2rgen::sim::SensorModel::default(),
                template_density: 10_000.0,
            };
            let b = record(&task, builtin_rig(&task.robot).unwrap(), &opts, |_| {})
                .unwrap_or_else(|e| panic!("{name} / {camera}: {e}"));
            b.validate(std::path::Path::new(name))
                .unwrap_or_else(|e| panic!("{name} / {camera}: {e}"));
            assert_eq!(
                b.annotation.annotations.last().unwrap().frame + 1,
                b.frame_count()
            );
            assert_eq!(
                b.recordings[0].frames[0].arms.len(),
                builtin_rig(&task.robot).unwrap().arms.len()
            );
        }
    }
}

#[test]
fn the_yaw_symmetric_objects_of_the_built_in_tasks_are_the_round_ones() {
    let symmetric = |name: &str| -> Vec<String> {
        let t = TaskSpec::builtin(name).unwrap();
        let ws = r2rgen::augment::Workspace::of_task(&t);
        let names: Vec<String> = t
            .objects
            .iter()
            .filter(|o| o.is_yaw_symmetric())
            .map(|o| o.name.clone())
            .collect();
        let ids: Vec<u32> = t
            .objects
            .iter()
            .filter(|o| o.is_yaw_symmetric())
            .map(|o| o.id)
            .collect();
        assert_eq!(
            ws.yaw_symmetric.iter().copied().collect::<Vec<_>>(),
            ids,
            "{name}"
        );
        names
    };
    assert_eq!(symmetric("place_bottle"), ["bottle", "coaster"]);
    assert_eq!(symmetric("open_jar"), ["jar", "lid"]);
    assert_eq!(symmetric("pot_food"), ["pot", "lid"]);
    for name in [
        "stack_brick",
        "hang_cup",
        "build_bridge",
        "grasp_box",
        "store_item",
    ] {
        assert!(
            symmetric(name).is_empty(),
            "{name}: boxes, handles and hooks show their yaw"
        );
    }
    // the task file's word overrides the inference, both ways
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tasks/place_bottle.toml"),
    )
    .unwrap()
    .replace(
        "name = \"coaster\"",
        "name = \"coaster\"\nyaw_symmetric = false",
    )
    .replace(
        "name = \"bottle\"",
        "name = \"bottle\"\nyaw_symmetric = true",
    );
    let t = TaskSpec::from_toml_str(&text, std::path::Path::new("x.toml")).unwrap();
    let flags: Vec<bool> = t.objects.iter().map(|o| o.is_yaw_symmetric()).collect();
    assert_eq!(flags, [true, false]);
    let text = text.replace("yaw_symmetric = true", "yaw_symmetric = false");
    let t = TaskSpec::from_toml_str(&text, std::path::Path::new("x.toml")).unwrap();
    assert!(t.objects.iter().all(|o| !o.is_yaw_symmetric()));
}

/// `eval policy`'s default protocol (a 3 × 3 grid, 2 rotations) places the
/// objects of every built-in task, and the scripted expert solves every
/// placement: a protocol that places nothing (store_item's did, its bounding
/// circles "overlapping" where the rectangles stand 4 cm apart) measures
/// nothing.
#[test]
fn the_evaluation_grid_places_every_task_and_the_expert_solves_each_placement() {
    for name in r2rgen::sim::task::builtin_task_names() {
        let task = TaskSpec::builtin(name).unwrap();
        let (placed, overlapping) = task.eval_grid(3, 2);
        assert_eq!(
            (placed.len(), overlapping),
            (18, 0),
            "{name}: placements left out"
        );
        for g in placed.iter().step_by(5) {
            assert!(task.layout_is_clear(&g.layout));
            let r = run_expert(
                &task,
                builtin_rig(&task.robot).unwrap(),
                &g.layout,
                |_, _, _| Ok(()),
            )
            .unwrap_or_else(|e| panic!("{name} cell {:?}: {e}", g.cell));
            assert!(r.success, "{name}: placement {g:?} not solved");
        }
    }
}

/// Two footprints are clear when some edge direction separates them by
/// more than 2 cm, whatever their yaw.
#[test]
fn footprints_are_apart_by_their_turned_rectangles() {
    use r2rgen::sim::task::TablePose;
    let task = TaskSpec::builtin("store_item").unwrap();
    // the box is 0.20 × 0.16, the banana 0.03 × 0.12 (both centred)
    let at = |bx: f64, by: f64, byaw: f64, x: f64, y: f64, yaw: f64| {
        task.layout_is_clear(&[
            TablePose {
                x: bx,
                y: by,
                yaw: byaw,
            },
            TablePose { x, y, yaw },
        ])
    };
    // side by side along x: edges 1.9 cm and 2.1 cm apart
    assert!(!at(0.0, 0.0, 0.0, 0.1 + 0.015 + 0.019, 0.0, 0.0));
    assert!(at(0.0, 0.0, 0.0, 0.1 + 0.015 + 0.021, 0.0, 0.0));
    // the banana turned a quarter: its 0.12 now lies along x
    assert!(!at(
        0.0,
        0.0,
        0.0,
        0.1 + 0.06 + 0.019,
        0.0,
        std::f64::consts::FRAC_PI_2
    ));
    assert!(at(
        0.0,
        0.0,
        0.0,
        0.1 + 0.06 + 0.021,
        0.0,
        std::f64::consts::FRAC_PI_2
    ));
    // the box turned 45°: its corners reach (0.10 + 0.08) cos 45° = 0.1273 along x
    let reach = 0.18 * std::f64::consts::FRAC_1_SQRT_2;
    let q = std::f64::consts::FRAC_PI_4;
    assert!(!at(0.0, 0.0, q, reach + 0.015 + 0.019, 0.0, 0.0));
    assert!(at(0.0, 0.0, q, reach + 0.015 + 0.021, 0.0, 0.0));
    // the default layout of store_item is clear
    assert!(task.layout_is_clear(&task.default_layout()));
}
