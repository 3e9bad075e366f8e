//! Generation on every task and supported setup (issue 4): the written demos
//! replay successfully in the sim from their augmented layouts and base
//! poses; build_bridge's piers keep their relative pose; the dual PiPER's
//! two grippers keep theirs while both hold the box, and each arm's joints
//! reach its own target.

use r2rgen::augment::{AugmentOptions, Workspace};
use r2rgen::eval::replay_demo;
use r2rgen::generate::{GenerateOptions, GeneratedDemo, Pipeline};
use r2rgen::geom::pose_error;
use r2rgen::parse::{ParseOptions, ParsedSource};
use r2rgen::robot::builtin_rig;
use r2rgen::sim::SensorModel;
use r2rgen::sim::record::{RecordOptions, record};
use r2rgen::sim::task::TaskSpec;

/// Records `task` with `camera` (1 replay, default layout), generates
/// `layouts` layouts for `deploy`, replays every written demo. Returns the
/// source and the written demos; asserts at least one was written and
/// that ≥ 95 % of them succeed.
fn generate_and_replay(
    task: &str,
    camera: &str,
    deploy: &str,
    layouts: usize,
) -> (ParsedSource, Vec<GeneratedDemo>) {
    let task = TaskSpec::builtin(task).unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let opts = RecordOptions {
        camera: camera.into(),
        replays: 1,
        seed: 0,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let t0 = std::time::Instant::now();
    let bundle = record(&task, rig.clone(), &opts, |_| {}).unwrap();
    let t1 = std::time::Instant::now();
    let src = ParsedSource::new(&bundle, rig, &ParseOptions::default()).unwrap();
    let t2 = std::time::Instant::now();
    let gen_opts = GenerateOptions::new(
        AugmentOptions::new(Workspace::of_task(&task), layouts, 0),
        deploy,
    );
    let mut written = Vec::new();
    let mut rejected = Vec::new();
    {
        let pipe = Pipeline::new(&src, gen_opts).unwrap();
        let mut obs = pipe.observer().unwrap();
        for spec in pipe.specs() {
            match pipe.synthesize(&spec, &mut obs).unwrap() {
                Ok(g) => written.push(g),
                Err(r) => rejected.push(r.name()),
            }
        }
    }
    let t3 = std::time::Instant::now();
    let setup = format!("{} {camera} -> {deploy}", task.name);
    assert!(
        !written.is_empty(),
        "{setup}: nothing written; rejected {rejected:?}"
    );
    let mut ok = 0;
    for g in &written {
        let (success, why) = replay_demo(&task, &src, &g.demo).unwrap();
        if success {
            ok += 1;
        } else {
            eprintln!("{setup}: demo {:?} failed: {why:?}", g.demo.spec.layout);
        }
    }
    let rate = ok as f64 / written.len() as f64;
    eprintln!(
        "{setup}: record {:.1} s, parse {:.1} s, generate {:.1} s, replay {:.1} s",
        (t1 - t0).as_secs_f64(),
        (t2 - t1).as_secs_f64(),
        (t3 - t2).as_secs_f64(),
        t3.elapsed().as_secs_f64()
    );
    eprintln!(
        "{setup}: {ok}/{} written demos replay successfully; rejected {rejected:?}",
        written.len()
    );
    assert!(rate >= 0.95, "{setup}: replay success {rate}");
    (src, written)
}

#[test]
fn place_bottle_replays_on_every_setup() {
    generate_and_replay("place_bottle", "exterior", "exterior", 1);
    generate_and_replay("place_bottle", "wrist", "wrist", 1);
    // exterior source, wrist deployment: the wrist view is synthesized
    let (src, demos) = generate_and_replay("place_bottle", "exterior", "wrist", 1);
    assert_eq!(demos[0].points.len(), demos[0].demo.len() * 4096 * 6);
    assert!(src.objects.len() == 2);
}

#[test]
fn stack_brick_replays_on_every_setup() {
    generate_and_replay("stack_brick", "exterior", "exterior", 1);
    generate_and_replay("stack_brick", "wrist", "wrist", 1);
}

#[test]
fn build_bridge_replays_and_keeps_the_piers_relative_pose() {
    for camera in ["exterior", "wrist"] {
        let (src, demos) = generate_and_replay("build_bridge", camera, camera, 1);
        let (p1, p2) = (src.object_index(1).unwrap(), src.object_index(2).unwrap());
        let end = src.frames - 1;
        let source =
            src.objects[p1].world_from_obj[end].inverse() * src.objects[p2].world_from_obj[end];
        for g in &demos {
            let d = &g.demo;
            let t = d.len() - 1;
            let now = d.world_from_obj[p1][t].inverse() * d.world_from_obj[p2][t];
            let (dt, dr) = pose_error(&now, &source);
            assert!(dt < 1e-9 && dr < 1e-9, "piers moved apart: {dt} m {dr} rad");
            // and the piers did move: the layout is not the source's
            let (mt, _) = pose_error(&d.world_from_obj[p1][0], &src.objects[p1].world_from_obj[0]);
            assert!(mt > 1e-4, "pier 1 not moved");
        }
    }
}

#[test]
fn pot_food_open_jar_and_hang_cup_replay() {
    for task in ["pot_food", "open_jar", "hang_cup"] {
        generate_and_replay(task, "exterior", "exterior", 1);
        generate_and_replay(task, "wrist", "wrist", 1);
    }
}

#[test]
fn dual_piper_tasks_replay_and_keep_the_grippers_relative_pose() {
    generate_and_replay("store_item", "head", "head", 2);
    let (src, demos) = generate_and_replay("grasp_box", "head", "head", 2);
    let (l, r) = (
        src.rig.arm_index("left").unwrap(),
        src.rig.arm_index("right").unwrap(),
    );
    // the last segment lifts the box held by both hands
    let src_last = src.segments.last().unwrap();
    assert!(!src_last.segment.left_hand.is_empty() && !src_last.segment.right_hand.is_empty());
    let replay = &src.replays[0];
    for g in &demos {
        let d = &g.demo;
        let (_, first, last) = *d.segments.last().unwrap();
        for (i, t) in (first..=last).enumerate() {
            let s = src_last.first + i;
            let gen_rel = d.arms[l].world_from_ee[t].inverse() * d.arms[r].world_from_ee[t];
            let src_rel =
                replay.arms[l].world_from_ee[s].inverse() * replay.arms[r].world_from_ee[s];
            let (dt, dr) = pose_error(&gen_rel, &src_rel);
            assert!(
                dt < 1e-9 && dr < 1e-9,
                "frame {t}: grippers' relative pose changed"
            );
        }
        // IK per arm: each arm's joints reach its own target
        for a in [l, r] {
            let arm = &d.arms[a];
            for t in 0..d.len() {
                let fk = arm.world_from_base * src.rig.arms[a].chain.fk(&arm.q[t]).unwrap();
                let (dt, _) = pose_error(&fk, &arm.world_from_ee[t]);
                assert!(dt < 2e-3, "arm {a} frame {t}: IK off by {dt} m");
            }
        }
    }
}

/// Wrist -> wrist Chamfer (scene mean, mm, sensor truth) of up to
/// `demos` generated demos of `task`, with the source parsed from `bundle`
/// and `tweak` applied to the pipeline.
fn wrist_scene_mm(
    task: &TaskSpec,
    bundle: &r2rgen::source::Bundle,
    demos: usize,
    tweak: impl Fn(&mut Pipeline),
) -> f64 {
    use r2rgen::eval::{FidelityStats, demo_fidelity};
    let rig = builtin_rig(&task.robot).unwrap();
    let src = ParsedSource::new(bundle, rig, &ParseOptions::default()).unwrap();
    let mut pipe = Pipeline::new(
        &src,
        GenerateOptions::new(AugmentOptions::new(Workspace::of_task(task), 1, 0), "wrist"),
    )
    .unwrap();
    tweak(&mut pipe);
    let mut obs = pipe.observer().unwrap();
    let generated: Vec<GeneratedDemo> = pipe
        .specs()
        .iter()
        .filter_map(|s| pipe.synthesize(s, &mut obs).unwrap().ok())
        .take(demos)
        .collect();
    assert!(generated.len() >= 2);
    let sensor = SensorModel {
        range: src.profile.depth_range,
        ..SensorModel::default()
    };
    let f: Vec<FidelityStats> = generated
        .iter()
        .map(|g| {
            demo_fidelity(task, &src, &pipe, g, &sensor, 10)
                .unwrap()
                .sensor
        })
        .collect();
    FidelityStats::mean(f.iter()).chamfer_mean_mm
}

#[test]
fn wrist_clouds_match_the_truth_with_footprints_and_a_scan_sweep() {
    let task = TaskSpec::builtin("stack_brick").unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let opts = RecordOptions {
        camera: "wrist".into(),
        replays: 1,
        seed: 0,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let bundle = record(&task, rig.clone(), &opts, |_| {}).unwrap();
    // the sweep: the eight other points of the 3 x 3 grid around frame 0
    assert_eq!(bundle.empty_scene.views.len(), 8, "unreachable sweep poses");
    // the robot the views saw (the gripper in front of the lens) is not
    // fused into the environment
    let src = ParsedSource::new(&bundle, rig.clone(), &ParseOptions::default()).unwrap();
    let env = r2rgen::geom::NearestNeighbors::build(&src.env.xyz).unwrap();
    let mut sampler = r2rgen::robot::RigCloudSampler::new(&rig, 40_000.0, 3).unwrap();
    for v in &bundle.empty_scene.views {
        let q: Vec<Vec<f64>> = v.arms.iter().map(|a| a.joints.clone()).collect();
        let w: Vec<f64> = v.arms.iter().map(|a| a.gripper_width).collect();
        let mut robot = r2rgen::geom::PointCloud::new();
        sampler
            .sample_into(
                &rig,
                &src.world_from_mobile_base,
                src.lift,
                &q,
                &w,
                true,
                &nalgebra::Isometry3::identity(),
                &mut robot,
            )
            .unwrap();
        let near = robot
            .xyz
            .iter()
            .filter(|p| env.nearest(**p).1 < 0.01)
            .count();
        assert!(
            near < robot.len() / 200,
            "{near} of {} robot samples",
            robot.len()
        );
    }
    drop(src);
    let full = wrist_scene_mm(&task, &bundle, 2, |pipe| {
        // objects and robot: 1.2 x the 2.5 mm mean spacing of their samples;
        // the environment: per point, from its voxels and its views' pixels
        assert!((pipe.spacing_m - 0.003).abs() < 1e-4, "{}", pipe.spacing_m);
        let env = pipe.env_spacing_m.as_ref().unwrap();
        assert_eq!(env.len(), pipe.src.env.len());
        assert!(env.iter().all(|s| (0.006..0.02).contains(s)), "env spacing");
    });
    // without footprints: near samples of the table and the gripper land
    // pixels apart and the floor shows through them
    let sparse = wrist_scene_mm(&task, &bundle, 2, |pipe| {
        pipe.spacing_m = 0.0;
        pipe.env_spacing_m = None;
    });
    // without the sweep: the augmented paths look at table the source only
    // saw behind the bricks or never, and the floor shows there
    let mut unswept = bundle.clone();
    unswept.empty_scene.views.clear();
    let unscanned = wrist_scene_mm(&task, &unswept, 2, |_| {});
    eprintln!(
        "stack_brick wrist -> wrist scene Chamfer {full:.2} mm, without footprints \
         {sparse:.2} mm, without the sweep {unscanned:.2} mm"
    );
    // the bound of the exterior test (noise floor plus the unseen tail)
    assert!(full < 6.0, "wrist scene Chamfer {full} mm");
    assert!(sparse > 2.0 * full, "{sparse} vs {full}");
    assert!(unscanned > 3.0 * full, "{unscanned} vs {full}");
}
