//! Demo augmentation (`sample_specs`, `augment`) on the small sim bundle of
//! `tests/common`, annotated as a pick and place: reach, grasp the box
//! (skill 1), carry it, place it on a second object (skill 2, the box in
//! hand), retreat (the copy after the last skill). Every column of every
//! frame of an augmented demo is checked against the method's equations
//! written here: skill frames `X_i · world_from_ee · turn`, the base moved
//! by `X_b`, objects at rest under the transform of their next skill, held
//! objects with the hand, widths held through motions, joints that reach
//! every pose; each rejection against a sample built to cause it; the
//! samples against their regions and their laws (uniform over each range,
//! perturbations uniform over their disc and yaw range, independent of the
//! layout's draws); objects stacked at the start tied to their support;
//! one half-turn choice for skills an arm carries an object between; on
//! the dual PiPER, the left hand carrying what the left hand holds; with
//! collisions checked, resting objects in the hand's way and held ones
//! not; the half-turn choice against a home that is not a level flip.
//! Runs in seconds unoptimised (a mutation run's build).

mod common;

use std::collections::BTreeMap;
use std::f64::consts::PI;
use std::sync::OnceLock;

use common::*;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use r2rgen::augment::{
    AugmentOptions, AugmentedDemo, DemoSpec, MotionPlanner, PlanarRange, ROTATION_SHELL_RAD,
    Rejection, SkillPlan, TransformOrigin, Workspace, augment, planar_about, sample_specs,
};
use r2rgen::geom::pose_error;
use r2rgen::parse::{ParseOptions, ParsedSource, SourceObject};
use r2rgen::robot::builtin_rig;
use r2rgen::source::{CameraSetup, Segment, SegmentKind};

/// Where the second object (the place target) starts, world (metres).
const PLATE: [f64; 3] = [0.1, -0.15, 0.04];

/// The pick-and-place source: two replays (the second 1 cm higher, its
/// gripper 5 mm wider), the box (id 1) and a second object (id 2) that
/// drifts 1 cm in x a frame.
fn source() -> &'static ParsedSource {
    static SRC: OnceLock<ParsedSource> = OnceLock::new();
    SRC.get_or_init(|| {
        let mut b = bundle(CameraSetup::Exterior, 2);
        let seg = |frame, kind, target: Vec<u32>, hand: Vec<u32>| Segment {
            frame,
            kind,
            target,
            hand,
            left_hand: vec![],
            right_hand: vec![],
        };
        b.annotation.annotations = vec![
            seg(0, SegmentKind::Motion, vec![], vec![]),
            seg(1, SegmentKind::Skill, vec![1], vec![]),
            seg(2, SegmentKind::Motion, vec![], vec![]),
            seg(4, SegmentKind::Skill, vec![], vec![1]),
            seg(5, SegmentKind::Motion, vec![], vec![]),
        ];
        let rig = builtin_rig("ur5e").unwrap();
        let mut src = ParsedSource::new(&b, rig, &ParseOptions::default()).unwrap();
        let frames = src.frames;
        src.objects.push(SourceObject {
            id: 2,
            cloud: src.objects[0].cloud.clone(),
            world_from_obj: (0..frames)
                .map(|t| Isometry3::translation(PLATE[0] + 0.01 * t as f64, PLATE[1], PLATE[2]))
                .collect(),
        });
        // the place lands on object 2
        src.segments[3].segment.target = vec![2];
        // the second replay: 1 cm higher, 5 mm wider
        let arm = &mut src.replays[1].arms[0];
        for t in 0..frames {
            let up = Isometry3::translation(0.0, 0.0, 0.01);
            arm.world_from_ee[t] = up * arm.world_from_ee[t];
            arm.action_world_from_ee[t] = up * arm.action_world_from_ee[t];
            arm.width[t] += 0.005;
            arm.action_width[t] += 0.005;
        }
        solve_replay_joints(&mut src, 1);
        src
    })
}

/// Re-solves replay `r`'s joints for its (edited) TCP poses, each frame
/// seeded by its old joints.
fn solve_replay_joints(src: &mut ParsedSource, r: usize) {
    let world_from_base =
        src.world_from_mobile_base * src.rig.mobile_base_from_arm_base(0, src.lift);
    let solver = src.rig.arms[0].ik_solver().unwrap();
    let arm = &mut src.replays[r].arms[0];
    for (q, world_from_ee) in arm.joints.iter_mut().zip(&arm.world_from_ee) {
        *q = solver
            .solve(&(world_from_base.inverse() * world_from_ee), q)
            .unwrap();
    }
}

fn workspace() -> Workspace {
    Workspace {
        regions: BTreeMap::from([
            (
                1,
                PlanarRange {
                    x: [-0.2, 0.0],
                    y: [-0.1, 0.1],
                    yaw: [-0.5, 0.5],
                },
            ),
            (
                2,
                PlanarRange {
                    x: [0.05, 0.15],
                    y: [-0.25, -0.1],
                    yaw: [-0.3, 0.3],
                },
            ),
        ]),
        base: PlanarRange {
            x: [-0.05, 0.05],
            y: [-0.1, 0.1],
            yaw: [-0.15, 0.15],
        },
        yaw_symmetric: Default::default(),
    }
}

/// A planner that checks no collisions: the composition is under test here
/// (`tests/plan.rs` tests the planner), and this bundle's "held" box rests
/// on the table 40 cm from the gripper.
fn planner(src: &ParsedSource) -> MotionPlanner {
    let mut p = MotionPlanner::new(src, 0.01).unwrap();
    p.check_collisions = false;
    p
}

fn spec(x: [Isometry3<f64>; 2], base_x: Isometry3<f64>, replay: usize) -> DemoSpec {
    DemoSpec {
        layout: 0,
        perturbation: 0,
        replay,
        skill_x: x.to_vec(),
        base_x,
        seed: 1,
    }
}

fn assert_pose(got: &Isometry3<f64>, want: &Isometry3<f64>, tol: f64, what: &str) {
    let (dt, dr) = pose_error(got, want);
    assert!(dt < tol && dr < tol, "{what}: {dt} m, {dr} rad off");
}

/// The half turn about the TCP's approach (z) axis.
fn half_turn() -> Isometry3<f64> {
    Isometry3::rotation(Vector3::z() * PI)
}

/// Angle of a TCP orientation (world) from the arm's home orientation (its base frame).
fn from_home(
    src: &ParsedSource,
    world_from_base: &Isometry3<f64>,
    world_from_ee: &Isometry3<f64>,
) -> f64 {
    let home = src.rig.arms[0].home_base_from_ee().rotation;
    home.angle_to(&(world_from_base.inverse() * world_from_ee).rotation)
}

/// The grasp turn both skills share (the box is carried from one to the
/// next): the half turn when the gripper is symmetric and it keeps the
/// worst frame of both skills nearer the home orientation.
fn expected_turn(
    src: &ParsedSource,
    s: &DemoSpec,
    world_from_base: &Isometry3<f64>,
) -> Isometry3<f64> {
    let symmetric = src.rig.arms[0]
        .gripper
        .as_ref()
        .is_some_and(|g| g.half_turn_symmetric);
    let tr = &src.replays[s.replay].arms[0];
    let worst = |turn: &Isometry3<f64>| {
        [(0, 1..=1), (1, 3..=4)]
            .into_iter()
            .flat_map(|(i, ts)| ts.map(move |t| (i, t)))
            .map(|(i, t)| {
                from_home(
                    src,
                    world_from_base,
                    &(s.skill_x[i] * tr.world_from_ee[t] * turn),
                )
            })
            .fold(0.0, f64::max)
    };
    if symmetric && worst(&half_turn()) < worst(&Isometry3::identity()) {
        half_turn()
    } else {
        Isometry3::identity()
    }
}

/// Every column of every frame of `d` against the method's equations.
fn check_demo(src: &ParsedSource, s: &DemoSpec, opts: &AugmentOptions, d: &AugmentedDemo) {
    assert_eq!(&d.spec, s);
    let tr = &src.replays[s.replay].arms[0];
    let world_from_mobile_base = s.base_x * src.world_from_mobile_base;
    assert_pose(
        &d.world_from_mobile_base,
        &world_from_mobile_base,
        1e-12,
        "the mobile base",
    );
    let world_from_base = world_from_mobile_base * src.rig.mobile_base_from_arm_base(0, src.lift);
    assert_eq!(d.arms.len(), 1);
    let a = &d.arms[0];
    assert_pose(&a.world_from_base, &world_from_base, 1e-12, "the arm base");
    let n = d.len();
    for (what, len) in [
        ("widths", a.width.len()),
        ("actions", a.action_width.len()),
        ("joints", a.q.len()),
    ] {
        assert_eq!(len, n, "{what}");
    }
    // the segments: source order, back to back, covering every frame
    let kinds: Vec<SegmentKind> = d.segments.iter().map(|s| s.0).collect();
    use SegmentKind::{Motion, Skill};
    assert_eq!(kinds, [Motion, Skill, Motion, Skill, Motion]);
    assert_eq!(d.segments[0].1, 0);
    for w in d.segments.windows(2) {
        assert_eq!(w[1].1, w[0].2 + 1, "{:?}", d.segments);
    }
    assert_eq!(d.segments[4].2, n - 1);
    let turn = expected_turn(src, s, &world_from_base);
    let [x1, x2] = [s.skill_x[0], s.skill_x[1]];
    // skills and the copy after the last: the source frames, moved and turned
    for (seg, x, frames) in [(1, x1, 1..=1), (3, x2, 3..=4), (4, x2, 5..=5)] {
        let first = d.segments[seg].1;
        assert_eq!(
            d.segments[seg].2 + 1 - first,
            frames.clone().count(),
            "segment {seg}"
        );
        for (j, t) in frames.enumerate() {
            let f = first + j;
            let want = x * tr.world_from_ee[t] * turn;
            assert_pose(
                &a.world_from_ee[f],
                &want,
                1e-12,
                &format!("frame {f} (source {t})"),
            );
            assert_eq!(
                (a.width[f], a.action_width[f]),
                (tr.width[t], tr.action_width[t]),
                "frame {f}"
            );
        }
    }
    // the reach starts where the source did, moved with the base
    assert_pose(
        &a.world_from_ee[0],
        &(s.base_x * tr.world_from_ee[0]),
        1e-9,
        "the first frame",
    );
    // motions hold the width the segment began with
    for (seg, t) in [(0, 0), (2, 1)] {
        for f in d.segments[seg].1..=d.segments[seg].2 {
            assert_eq!(
                (a.width[f], a.action_width[f]),
                (tr.width[t], tr.action_width[t]),
                "frame {f}"
            );
        }
    }
    // objects: the box rests under X1 until it is picked, is carried with the
    // grip it has at the place's first frame, then moves with X2
    let (bx, plate) = (
        &src.objects[0].world_from_obj,
        &src.objects[1].world_from_obj,
    );
    let grip = turn.inverse() * tr.world_from_ee[3].inverse() * bx[3];
    let seg_of = |f: usize| {
        d.segments
            .iter()
            .position(|s| s.1 <= f && f <= s.2)
            .unwrap()
    };
    let mut source_frame = BTreeMap::new();
    for (seg, frames) in [(1, 1..=1), (3, 3..=4), (4, 5..=5)] {
        for (j, t) in frames.enumerate() {
            source_frame.insert(d.segments[seg].1 + j, t);
        }
    }
    assert_eq!(d.world_from_obj.len(), 2);
    for f in 0..n {
        let (want_box, want_plate) = match (seg_of(f), source_frame.get(&f)) {
            (0, _) => (x1 * bx[0], x2 * plate[0]),
            (1, Some(&t)) => (x1 * bx[t], x2 * plate[t]),
            (2, _) => (a.world_from_ee[f] * grip, x2 * plate[2]),
            (3 | 4, Some(&t)) => (x2 * bx[t], x2 * plate[t]),
            other => panic!("frame {f}: {other:?}"),
        };
        assert_pose(
            &d.world_from_obj[0][f],
            &want_box,
            1e-9,
            &format!("the box at frame {f}"),
        );
        assert_pose(
            &d.world_from_obj[1][f],
            &want_plate,
            1e-12,
            &format!("object 2 at frame {f}"),
        );
    }
    // joints: they reach every pose, within limits, no step above the limit
    let chain = &src.rig.arms[0].chain;
    let (lo, hi) = chain.limits();
    for f in 0..n {
        let reached = world_from_base * chain.fk(&a.q[f]).unwrap();
        assert_pose(
            &reached,
            &a.world_from_ee[f],
            1e-5,
            &format!("the joints at frame {f}"),
        );
        for (i, v) in a.q[f].iter().enumerate() {
            assert!(lo[i] <= *v && *v <= hi[i], "frame {f}: joint {i} at {v}");
            if f > 0 {
                let step = (v - a.q[f - 1][i]).abs();
                assert!(
                    step <= opts.max_joint_step,
                    "frame {f}: joint {i} steps {step}"
                );
            }
        }
        let angle = from_home(src, &world_from_base, &a.world_from_ee[f]);
        assert!(
            angle <= ROTATION_SHELL_RAD,
            "frame {f}: {angle} rad from home"
        );
    }
    // a motion ends a frame short of the next skill's first pose
    for seg in [0, 2] {
        let (last, next) = (d.segments[seg].2, d.segments[seg].2 + 1);
        let (dt, dr) = pose_error(&a.world_from_ee[last], &a.world_from_ee[next]);
        assert!(
            dt > 1e-6 || dr > 1e-6,
            "segment {seg} ends on the skill's first pose"
        );
    }
    // the command is the next frame's pose, the last frame holding
    assert_eq!(a.action_world_from_ee(0), a.world_from_ee[1]);
    assert_eq!(a.action_world_from_ee(n - 1), a.world_from_ee[n - 1]);
    assert_eq!(a.action_world_from_ee(n + 5), a.world_from_ee[n - 1]);
}

/// `opts` with every object free to go anywhere on a 4 m square.
fn wide(opts: &AugmentOptions) -> AugmentOptions {
    let mut wide = opts.clone();
    for r in wide.workspace.regions.values_mut() {
        *r = PlanarRange {
            x: [-2.0, 2.0],
            y: [-2.0, 2.0],
            yaw: [-PI, PI],
        };
    }
    wide
}

/// `src` with a gripper that may not turn by half.
fn not_symmetric(src: &ParsedSource) -> ParsedSource {
    let mut plain = src.clone();
    plain.rig.arms[0]
        .gripper
        .as_mut()
        .unwrap()
        .half_turn_symmetric = false;
    plain
}

/// A turn by `yaw` about the vertical through the grasp's TCP (source frame 1).
fn about_grasp(src: &ParsedSource, yaw: f64) -> Isometry3<f64> {
    let c = src.replays[0].arms[0].world_from_ee[1].translation.vector;
    planar_about([c.x, c.y], [0.0, 0.0], yaw)
}

#[test]
fn an_augmented_demo_follows_the_method_in_every_column_of_every_frame() {
    let src = source();
    let plan = SkillPlan::new(src).unwrap();
    assert_eq!(plan.segment_of, vec![1, 3]);
    assert_eq!(plan.backtrack.origin, vec![TransformOrigin::Fresh; 2]);
    let p = planner(src);
    let opts = AugmentOptions::new(workspace(), 4, 7);
    let yaw = |c: [f64; 3], t: [f64; 2], a: f64| planar_about([c[0], c[1]], t, a);
    let box0 = src.objects[0].world_from_obj[0].translation.vector;
    let b = src.world_from_mobile_base.translation.vector;
    let cases = [
        spec([Isometry3::identity(); 2], Isometry3::identity(), 0),
        // both objects moved and turned, the base moved and turned, the second replay
        spec(
            [
                yaw(box0.into(), [-0.05, 0.04], 0.3),
                yaw(PLATE, [0.02, -0.03], -0.2),
            ],
            planar_about([b.x, b.y], [0.03, -0.06], 0.1),
            1,
        ),
        // turned so far about the grasp that the grasp turns by half
        spec([about_grasp(src, 0.95 * PI); 2], Isometry3::identity(), 0),
    ];
    let mut turned = 0;
    for (i, s) in cases.iter().enumerate() {
        let d =
            augment(src, &plan, &p, s, &wide(&opts)).unwrap_or_else(|r| panic!("case {i}: {r:?}"));
        check_demo(src, s, &wide(&opts), &d);
        let wfb = d.arms[0].world_from_base;
        turned += usize::from(expected_turn(src, s, &wfb) != Isometry3::identity());
    }
    assert_eq!(turned, 1, "only the half-turned case takes the turn");
    // and the samples the generator draws
    let plan = SkillPlan::new(src).unwrap();
    let specs = sample_specs(src, &plan, &opts);
    let mut written = 0;
    for s in &specs {
        if let Ok(d) = augment(src, &plan, &p, s, &opts) {
            check_demo(src, s, &opts, &d);
            written += 1;
        }
    }
    assert!(
        written * 2 > specs.len(),
        "{written} of {} written",
        specs.len()
    );
}

#[test]
fn each_rejection_comes_from_a_sample_that_breaks_its_rule() {
    let src = source();
    let plan = SkillPlan::new(src).unwrap();
    let p = planner(src);
    let opts = AugmentOptions::new(workspace(), 1, 7);
    let id = Isometry3::identity();
    let run = |s: &DemoSpec, o: &AugmentOptions| augment(src, &plan, &p, s, o).map(|_| ());
    assert_eq!(run(&spec([id; 2], id, 0), &opts), Ok(()));
    // the box 30 cm out of its region, or object 2 out of its own
    let out = Isometry3::translation(0.3, 0.0, 0.0);
    assert_eq!(
        run(&spec([out, id], id, 0), &opts),
        Err(Rejection::OutsideWorkspace)
    );
    assert_eq!(
        run(&spec([id, out], id, 0), &opts),
        Err(Rejection::OutsideWorkspace)
    );
    // with room everywhere: the box onto object 2 (footprints 4.2 cm in radius, 5 mm apart at least)
    let wide = wide(&opts);
    let box0 = src.objects[0].world_from_obj[0].translation.vector;
    let onto = |d: f64| Isometry3::translation(PLATE[0] - box0.x - d, PLATE[1] - box0.y, 0.0);
    assert_eq!(
        run(&spec([onto(0.088), id], id, 0), &wide),
        Err(Rejection::ObjectsOverlap)
    );
    assert_eq!(run(&spec([onto(0.092), id], id, 0), &wide), Ok(()));
    // objects that touched in the source may go on touching
    let mut touching = src.clone();
    touching.objects[1].world_from_obj[0].translation.vector = box0 + Vector3::new(0.08, 0.0, 0.0);
    let tp = planner(&touching);
    let close = spec([Isometry3::translation(0.0, 0.0, 0.0), id], id, 0);
    assert_eq!(
        augment(&touching, &plan, &tp, &close, &wide).map(|_| ()),
        Ok(())
    );
    // 1.5 m away: no UR5e reaches there
    let far = Isometry3::translation(1.5, 0.0, 0.0);
    assert_eq!(
        run(&spec([far, far], id, 0), &wide),
        Err(Rejection::Unreachable)
    );
    // joints that may step only a milliradian: the source's own skill frames jump
    let mut tight = opts.clone();
    tight.max_joint_step = 1e-3;
    assert_eq!(
        run(&spec([id; 2], id, 0), &tight),
        Err(Rejection::JointJump)
    );
    // turned 0.95 π about the approach axis: outside the shell unless the gripper may turn by half
    let s = spec([about_grasp(src, 0.95 * PI); 2], id, 0);
    assert_eq!(run(&s, &wide), Ok(()));
    let plain = not_symmetric(src);
    let pp = planner(&plain);
    assert_eq!(
        augment(&plain, &plan, &pp, &s, &wide).map(|_| ()),
        Err(Rejection::RotationShell)
    );
}

#[test]
fn samples_land_their_anchors_in_the_regions_and_share_what_a_layout_shares() {
    let src = source();
    let plan = SkillPlan::new(src).unwrap();
    let ws = workspace();
    let opts = AugmentOptions::new(ws.clone(), 2000, 11);
    let specs = sample_specs(src, &plan, &opts);
    // layouts × perturbations × replays
    assert_eq!(specs.len(), 2000 * 3 * 2);
    assert_eq!(
        sample_specs(src, &plan, &opts),
        specs,
        "one seed, one sample set"
    );
    let mut other = opts.clone();
    other.seed = 12;
    assert_ne!(sample_specs(src, &plan, &other), specs);
    let mut seeds: Vec<u64> = specs.iter().map(|s| s.seed).collect();
    seeds.sort_unstable();
    seeds.dedup();
    assert_eq!(
        seeds.len(),
        specs.len(),
        "every demo its own observation seed"
    );
    let start = |k: usize, s: &DemoSpec| s.skill_x[k] * src.objects[k].world_from_obj[0];
    let yaw = yaw_of;
    let mut xs = Vec::new();
    for (i, s) in specs.iter().enumerate() {
        let (l, p, r) = (i / 6, (i / 2) % 3, i % 2);
        assert_eq!((s.layout, s.perturbation, s.replay), (l, p, r), "spec {i}");
        // each object's starting pose in its region, within the yaw range widened by the perturbation
        for (k, id) in [(0, 1), (1, 2)] {
            let region = &ws.regions[&id];
            let q = start(k, s);
            assert!(
                region.contains_xy(q.translation.x, q.translation.y),
                "spec {i}: object {id} at {q}"
            );
            let y = yaw(&q);
            let slack = opts.perturb_yaw_rad + 1e-9;
            assert!(
                region.yaw[0] - slack <= y && y <= region.yaw[1] + slack,
                "spec {i}: yaw {y}"
            );
            // the transform is planar: the object stays on the table
            assert!(
                (q.translation.z - src.objects[k].world_from_obj[0].translation.z).abs() < 1e-12
            );
        }
        xs.push(start(0, s).translation.x);
        // the replays of a perturbation share everything but the replay
        if r == 1 {
            assert_eq!(s.skill_x, specs[i - 1].skill_x);
            assert_eq!(s.base_x, specs[i - 1].base_x);
        }
        // the perturbations of a layout share the base and lie within 2 × 1.5 cm, 2 × 20° of each other
        if p > 0 {
            let q = &specs[i - 2];
            assert_eq!(s.base_x, q.base_x, "spec {i}");
            for k in 0..2 {
                let (dt, dr) = pose_error(&start(k, s), &start(k, q));
                assert!(dt <= 2.0 * opts.perturb_radius_m + 1e-9, "spec {i}: {dt} m");
                assert!(
                    dr <= 2.0 * opts.perturb_yaw_rad + 1e-9,
                    "spec {i}: {dr} rad"
                );
            }
            assert_ne!(s.skill_x, q.skill_x, "spec {i}: perturbed");
        }
        // the base: moved within its range, about its own origin
        let moved = s.base_x * src.world_from_mobile_base;
        let d = moved.translation.vector - src.world_from_mobile_base.translation.vector;
        let turn = yaw(&moved) - yaw(&src.world_from_mobile_base);
        assert!(
            ws.base.contains_xy(d.x, d.y) && d.z.abs() < 1e-12,
            "spec {i}: base moved {d}"
        );
        assert!(
            ws.base.yaw[0] - 1e-9 <= turn && turn <= ws.base.yaw[1] + 1e-9,
            "spec {i}: {turn}"
        );
    }
    // uniform over the region's x kept 1.5 cm inside, [-0.185, -0.015],
    // plus the perturbation (mean 0, spread r/2): the mean within 4
    // standard errors of the 2000 layouts' draws, the spread within 5 %
    let (mean, sd) = mean_sd(&xs);
    let uniform_sd = 0.17 / 12f64.sqrt();
    assert!(
        (mean + 0.1).abs() < 4.0 * uniform_sd / 2000f64.sqrt(),
        "mean {mean}"
    );
    let want = (uniform_sd.powi(2) + (0.5 * opts.perturb_radius_m).powi(2)).sqrt();
    assert!((sd - want).abs() < 0.05 * want, "sd {sd} for {want}");
    // the base ablation leaves it where it was
    let mut still = opts.clone();
    still.move_base = false;
    assert!(
        sample_specs(src, &plan, &still)
            .iter()
            .all(|s| s.base_x == Isometry3::identity())
    );
    // the transform itself: a turn about the vertical through c, then a shift
    let x = planar_about([0.3, -0.2], [0.1, 0.05], 0.7);
    assert_pose(
        &(x * Isometry3::translation(0.3, -0.2, 0.5)),
        &Isometry3::from_parts(
            nalgebra::Translation3::new(0.4, -0.15, 0.5),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7),
        ),
        1e-12,
        "planar_about",
    );
}

/// Mean and standard deviation.
fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

/// `v` uniform over `[a, b]`: inside it, mean within 4 standard errors of
/// the middle, spread within 5 % of `(b - a) / sqrt(12)`.
fn assert_uniform(v: &[f64], [a, b]: [f64; 2], what: &str) {
    assert!(
        v.iter().all(|x| a - 1e-9 <= *x && *x <= b + 1e-9),
        "{what}: outside [{a}, {b}]"
    );
    let (m, sd) = mean_sd(v);
    let want = (b - a) / 12f64.sqrt();
    let se = want / (v.len() as f64).sqrt();
    assert!((m - 0.5 * (a + b)).abs() < 4.0 * se, "{what}: mean {m}");
    assert!(
        (sd - want).abs() < 0.05 * want,
        "{what}: sd {sd} for {want}"
    );
}

/// Yaw of a pose about the world's vertical.
fn yaw_of(p: &Isometry3<f64>) -> f64 {
    let x = p.rotation * Vector3::x();
    x.y.atan2(x.x)
}

/// The source with object 2 turned by 0.25 rad (so a draw's yaw is not the
/// source's plus the drawn one).
fn turned_source() -> ParsedSource {
    let mut src = source().clone();
    for p in &mut src.objects[1].world_from_obj {
        p.rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.25);
    }
    src
}

#[test]
fn without_perturbation_every_draw_is_uniform_over_its_range() {
    // each object's start and the base's move, drawn uniformly over their
    // ranges (x, y and yaw, absolute for objects, relative for the base)
    let src = turned_source();
    let plan = SkillPlan::new(&src).unwrap();
    let ws = workspace();
    let mut opts = AugmentOptions::new(ws.clone(), 2000, 5);
    opts.perturb_radius_m = 0.0;
    opts.perturb_yaw_rad = 0.0;
    let specs = sample_specs(&src, &plan, &opts);
    let firsts: Vec<&DemoSpec> = specs
        .iter()
        .filter(|s| s.perturbation == 0 && s.replay == 0)
        .collect();
    assert_eq!(firsts.len(), 2000);
    for (k, id) in [(0, 1), (1, 2)] {
        let region = &ws.regions[&id];
        let starts: Vec<Isometry3<f64>> = firsts
            .iter()
            .map(|s| s.skill_x[k] * src.objects[k].world_from_obj[0])
            .collect();
        let col = |f: &dyn Fn(&Isometry3<f64>) -> f64| starts.iter().map(f).collect::<Vec<_>>();
        assert_uniform(&col(&|p| p.translation.x), region.x, &format!("{id} x"));
        assert_uniform(&col(&|p| p.translation.y), region.y, &format!("{id} y"));
        assert_uniform(&col(&yaw_of), region.yaw, &format!("{id} yaw"));
    }
    let b0 = src.world_from_mobile_base;
    let moved: Vec<Isometry3<f64>> = firsts.iter().map(|s| s.base_x * b0).collect();
    let col = |f: &dyn Fn(&Isometry3<f64>) -> f64| moved.iter().map(f).collect::<Vec<_>>();
    assert_uniform(
        &col(&|p| p.translation.x - b0.translation.x),
        ws.base.x,
        "base x",
    );
    assert_uniform(
        &col(&|p| p.translation.y - b0.translation.y),
        ws.base.y,
        "base y",
    );
    assert_uniform(&col(&|p| yaw_of(p) - yaw_of(&b0)), ws.base.yaw, "base yaw");
}

#[test]
fn perturbations_are_uniform_over_their_disc_and_yaw_range() {
    // regions that are a point at yaw 0 (narrower than the perturbation:
    // the draw is the point), so each start is the perturbation itself
    let src = turned_source();
    let plan = SkillPlan::new(&src).unwrap();
    let mut ws = workspace();
    let at = |k: usize| {
        src.objects[k].world_from_obj[0].translation.vector + Vector3::new(0.01, -0.02, 0.0)
    };
    for (k, id) in [(0usize, 1u32), (1, 2)] {
        let p = at(k);
        ws.regions.insert(
            id,
            PlanarRange {
                x: [p.x, p.x],
                y: [p.y, p.y],
                yaw: [0.0, 0.0],
            },
        );
    }
    let opts = AugmentOptions::new(ws, 1500, 3);
    let (r, y) = (opts.perturb_radius_m, opts.perturb_yaw_rad);
    let specs = sample_specs(&src, &plan, &opts);
    for k in 0..2 {
        let mut offsets = Vec::new();
        let mut yaws = Vec::new();
        for s in specs.iter().filter(|s| s.replay == 0) {
            let q = s.skill_x[k] * src.objects[k].world_from_obj[0];
            let d = q.translation.vector - at(k);
            assert!(d.z.abs() < 1e-12 && d.xy().norm() <= r + 1e-12, "{d}");
            offsets.push(d.xy());
            yaws.push(yaw_of(&q));
        }
        let n = offsets.len() as f64;
        assert_eq!(n, 1500.0 * 3.0);
        // uniform over the disc: mean 0, E|d|² = r²/2, spread r/2 in each axis
        let xs: Vec<f64> = offsets.iter().map(|d| d.x).collect();
        let ys: Vec<f64> = offsets.iter().map(|d| d.y).collect();
        for (v, what) in [(&xs, "x"), (&ys, "y")] {
            let (m, sd) = mean_sd(v);
            assert!(
                m.abs() < 4.0 * 0.5 * r / n.sqrt(),
                "object {k} {what}: mean {m}"
            );
            assert!(
                (sd - 0.5 * r).abs() < 0.05 * 0.5 * r,
                "object {k} {what}: sd {sd}"
            );
        }
        let r2 = offsets.iter().map(|d| d.norm_squared()).sum::<f64>() / n;
        assert!(
            (r2 - 0.5 * r * r).abs() < 0.05 * 0.5 * r * r,
            "object {k}: E|d|² {r2}"
        );
        assert_uniform(&yaws, [-y, y], &format!("object {k} yaw"));
        // every layout and perturbation its own draw
        let mut keys: Vec<(i64, i64)> = offsets
            .iter()
            .map(|d| ((d.x * 1e9) as i64, (d.y * 1e9) as i64))
            .collect();
        keys.sort_unstable();
        keys.dedup();
        assert_eq!(keys.len() as f64, n, "object {k}: repeated perturbations");
    }
    // each perturbation's draws independent of the layout's (the base's
    // move here: the regions, being points, draw nothing)
    let b0 = src.world_from_mobile_base.translation.vector;
    for p in 0..3 {
        let pairs: Vec<(f64, f64)> = specs
            .iter()
            .filter(|s| s.replay == 0 && s.perturbation == p)
            .map(|s| {
                let q = s.skill_x[0] * src.objects[0].world_from_obj[0];
                let d = (q.translation.vector - at(0)).xy();
                (
                    (s.base_x * src.world_from_mobile_base).translation.x - b0.x,
                    d.norm_squared(),
                )
            })
            .collect();
        let (a, b): (Vec<f64>, Vec<f64>) = pairs.into_iter().unzip();
        let ((ma, sa), (mb, sb)) = (mean_sd(&a), mean_sd(&b));
        let corr = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - ma) * (y - mb))
            .sum::<f64>()
            / (a.len() as f64 * sa * sb);
        assert!(
            corr.abs() < 0.15,
            "perturbation {p}: correlation {corr} with the layout's draws"
        );
    }
}

#[test]
fn ranges_hold_their_edges_and_the_workspace_its_defaults() {
    let r = PlanarRange {
        x: [-0.2, 0.1],
        y: [0.05, 0.3],
        yaw: [0.0, 0.0],
    };
    for (x, y) in [
        (-0.2, 0.05),
        (0.1, 0.3),
        (-0.2, 0.3),
        (0.1, 0.05),
        (0.0, 0.1),
    ] {
        assert!(r.contains_xy(x, y), "({x}, {y}) is inside");
    }
    for (x, y) in [
        (-0.200001, 0.1),
        (0.100001, 0.1),
        (0.0, 0.049999),
        (0.0, 0.300001),
    ] {
        assert!(!r.contains_xy(x, y), "({x}, {y}) is outside");
    }
    // a task without a [generation] base range: the docking spread
    let task = r2rgen::sim::task::TaskSpec::builtin("place_bottle").unwrap();
    assert!(task.generation.base.is_none());
    let ws = Workspace::of_task(&task);
    assert_eq!(
        ws.base,
        PlanarRange {
            x: [-0.05, 0.05],
            y: [-0.10, 0.10],
            yaw: [-0.15, 0.15],
        }
    );
    for o in &task.objects {
        assert_eq!(ws.regions[&o.id].x, o.region.x);
        assert_eq!(ws.regions[&o.id].y, o.region.y);
        assert_eq!(ws.regions[&o.id].yaw, o.region.yaw);
    }
    assert_eq!(ws.regions.len(), task.objects.len());
    // a demo without frames is empty, one with frames is not
    let src = source();
    let plan = SkillPlan::new(src).unwrap();
    let id = Isometry3::identity();
    let d = augment(
        src,
        &plan,
        &planner(src),
        &spec([id; 2], id, 0),
        &AugmentOptions::new(workspace(), 1, 7),
    )
    .unwrap();
    assert!(!d.is_empty() && d.len() == d.arms[0].q.len());
    let none = AugmentedDemo {
        arms: vec![],
        ..d.clone()
    };
    assert!(none.is_empty());
    assert_eq!(none.len(), 0);
}

/// The bundle as three skills, one per object (ids 1, 2, 3: the box and
/// two copies of its cloud), objects 2 and 3 starting at `offsets` from
/// the box (world, metres) and staying there.
fn three_objects(offsets: [Vector3<f64>; 2]) -> ParsedSource {
    let mut b = bundle(CameraSetup::Exterior, 1);
    b.annotation.annotations = vec![
        segment(0, SegmentKind::Motion, vec![]),
        segment(1, SegmentKind::Skill, vec![1]),
        segment(2, SegmentKind::Motion, vec![]),
        segment(3, SegmentKind::Skill, vec![1]),
        segment(4, SegmentKind::Motion, vec![]),
        segment(5, SegmentKind::Skill, vec![1]),
    ];
    let rig = builtin_rig("ur5e").unwrap();
    let mut src = ParsedSource::new(&b, rig, &ParseOptions::default()).unwrap();
    let box0 = src.objects[0].world_from_obj[0];
    for (id, d) in [(2u32, offsets[0]), (3, offsets[1])] {
        let at = Isometry3::from_parts((box0.translation.vector + d).into(), box0.rotation);
        src.objects.push(SourceObject {
            id,
            cloud: src.objects[0].cloud.clone(),
            world_from_obj: vec![at; src.frames],
        });
        src.segments[2 * id as usize - 1].segment.target = vec![id];
    }
    src
}

#[test]
fn an_object_resting_on_another_starts_under_its_supports_transform() {
    // objects 2 and 3 drawn into a spot far from the box: wherever the box
    // goes, what rests on it must go with it, not there
    let mut ws = workspace();
    let spot = PlanarRange {
        x: [0.3, 0.3],
        y: [0.3, 0.3],
        yaw: [0.0, 0.0],
    };
    ws.regions.insert(2, spot);
    ws.regions.insert(3, spot);
    let opts = AugmentOptions::new(ws.clone(), 40, 2);
    let near_spot = |q: &Isometry3<f64>| {
        (q.translation.vector.xy() - nalgebra::Vector2::new(0.3, 0.3)).norm()
            <= opts.perturb_radius_m + 1e-9
    };
    // a brick on the box (3 cm higher, 3 cm aside) and a brick on that one
    let up = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
    let stacked = three_objects([up(0.03, 0.0, 0.03), up(0.03, 0.03, 0.06)]);
    let plan = SkillPlan::new(&stacked).unwrap();
    assert_eq!(plan.backtrack.origin, vec![TransformOrigin::Fresh; 3]);
    let specs = sample_specs(&stacked, &plan, &opts);
    for s in &specs {
        assert_eq!(s.skill_x[1], s.skill_x[0], "the brick on the box");
        assert_eq!(
            s.skill_x[2], s.skill_x[0],
            "the brick on the brick: to the root"
        );
        let q = s.skill_x[0] * stacked.objects[0].world_from_obj[0];
        assert!(
            ws.regions[&1].contains_xy(q.translation.x, q.translation.y),
            "the box is the one drawn, in its own region"
        );
    }
    assert!(specs.iter().any(|s| s.skill_x[0] != Isometry3::identity()));
    // footprints (the largest horizontal reach of the cloud) within the
    // gap of each other count as on top, beyond it not
    let r = stacked.objects[0]
        .cloud
        .xyz
        .iter()
        .map(|p| (p.x as f64).hypot(p.y as f64))
        .fold(0.0, f64::max);
    for (f, tied) in [(0.5, true), (1.5, false)] {
        let edge = three_objects([
            up(2.0 * r + f * opts.min_gap_m, 0.0, 0.03),
            up(0.3, 0.3, 0.03),
        ]);
        let plan = SkillPlan::new(&edge).unwrap();
        for s in &sample_specs(&edge, &plan, &opts) {
            assert_eq!(s.skill_x[1] == s.skill_x[0], tied, "{f} gaps apart");
            assert_ne!(s.skill_x[2], s.skill_x[0]);
        }
    }
    // not on top: 3 mm higher (less than 5 mm), or higher but 30 cm aside;
    // each is drawn on its own, into the spot
    let apart = three_objects([up(0.02, 0.0, 0.003), up(0.3, 0.0, 0.03)]);
    let plan = SkillPlan::new(&apart).unwrap();
    for s in &sample_specs(&apart, &plan, &opts) {
        for k in 1..3 {
            assert_ne!(s.skill_x[k], s.skill_x[0]);
            assert!(near_spot(
                &(s.skill_x[k] * apart.objects[k].world_from_obj[0])
            ));
        }
        let q = s.skill_x[0] * apart.objects[0].world_from_obj[0];
        assert!(ws.regions[&1].contains_xy(q.translation.x, q.translation.y));
    }
}

#[test]
fn skills_an_arm_carries_between_share_one_turn() {
    // the grasp turned 0.95 π (the half turn brings it near home), the
    // place not (the half turn takes it away): the box in hand between
    // them, one choice must serve both, and either leaves one skill outside
    // the shell; turned apart, each skill would be near home
    let src = source();
    let plan = SkillPlan::new(src).unwrap();
    let p = planner(src);
    let wide = wide(&AugmentOptions::new(workspace(), 1, 7));
    let id = Isometry3::identity();
    let s = spec([about_grasp(src, 0.95 * PI), id], id, 0);
    let wfb = src.world_from_mobile_base * src.rig.mobile_base_from_arm_base(0, src.lift);
    let tr = &src.replays[0].arms[0];
    let worst = |i: usize, ts: std::ops::RangeInclusive<usize>, turn: &Isometry3<f64>| {
        ts.map(|t| from_home(src, &wfb, &(s.skill_x[i] * tr.world_from_ee[t] * turn)))
            .fold(0.0, f64::max)
    };
    // alone, the grasp takes the turn and the place does not, both inside the shell
    assert!(worst(0, 1..=1, &half_turn()) < worst(0, 1..=1, &id));
    assert!(worst(1, 3..=4, &id) < worst(1, 3..=4, &half_turn()));
    assert!(worst(0, 1..=1, &half_turn()).max(worst(1, 3..=4, &id)) < ROTATION_SHELL_RAD);
    // together, either choice leaves one of them outside
    for turn in [id, half_turn()] {
        assert!(worst(0, 1..=1, &turn).max(worst(1, 3..=4, &turn)) > ROTATION_SHELL_RAD);
    }
    assert_eq!(
        augment(src, &plan, &p, &s, &wide).map(|_| ()),
        Err(Rejection::RotationShell)
    );
}

/// The pick and place on the dual PiPER: each arm's replay moves its
/// joints away from home by its own steps (left forward, right back), and
/// the left hand carries the box to the place.
fn dual_source() -> ParsedSource {
    let mut src = source().clone();
    src.rig = builtin_rig("dual_piper").unwrap();
    src.lift = src.rig.lift_position(None).unwrap();
    assert_eq!(src.rig.arms[0].name, "left");
    src.segments[3].segment.hand = vec![];
    src.segments[3].segment.left_hand = vec![1];
    let n = src.frames;
    for r in &mut src.replays {
        let width = r.arms[0].width.clone();
        r.arms = (0..2)
            .map(|k| {
                let arm = &src.rig.arms[k];
                let world_from_base =
                    src.world_from_mobile_base * src.rig.mobile_base_from_arm_base(k, src.lift);
                let sign = if k == 0 { 1.0 } else { -1.0 };
                let joints: Vec<Vec<f64>> = (0..n)
                    .map(|t| {
                        arm.home
                            .iter()
                            .enumerate()
                            .map(|(j, h)| h + sign * 0.03 * t as f64 * (1.0 + 0.3 * j as f64))
                            .collect()
                    })
                    .collect();
                let world_from_ee: Vec<Isometry3<f64>> = joints
                    .iter()
                    .map(|q| world_from_base * arm.chain.fk(q).unwrap())
                    .collect();
                let next = |t: usize| (t + 1).min(n - 1);
                r2rgen::parse::ArmTrack {
                    name: arm.name.clone(),
                    action_world_from_ee: (0..n).map(|t| world_from_ee[next(t)]).collect(),
                    action_width: (0..n).map(|t| width[next(t)]).collect(),
                    world_from_ee,
                    width: width.clone(),
                    joints,
                }
            })
            .collect();
    }
    src
}

#[test]
fn on_two_arms_the_left_hand_carries_what_the_left_hand_holds() {
    let src = dual_source();
    let plan = SkillPlan::new(&src).unwrap();
    let p = planner(&src);
    let id = Isometry3::identity();
    let d = augment(
        &src,
        &plan,
        &p,
        // the place 8 cm aside: a carry of several frames
        &spec([id, Isometry3::translation(0.0, 0.08, 0.0)], id, 0),
        &wide(&AugmentOptions::new(workspace(), 1, 7)),
    )
    .unwrap();
    assert_eq!(d.arms.len(), 2);
    // the carry: the motion into the place
    let (kind, a, b) = d.segments[2];
    assert_eq!(kind, SegmentKind::Motion);
    let place = d.segments[3].1;
    let grip =
        |arm: usize, t: usize| d.arms[arm].world_from_ee[t].inverse() * d.world_from_obj[0][t];
    let rel = |t: usize| d.arms[0].world_from_ee[t].inverse() * d.arms[1].world_from_ee[t];
    let mut apart = 0.0f64;
    for t in a..=b {
        // the box keeps the left hand's grip at the place
        let (dt, dr) = pose_error(&grip(0, t), &grip(0, place));
        assert!(
            dt < 1e-9 && dr < 1e-9,
            "frame {t}: {dt} m, {dr} rad from the left grip"
        );
        // object 2 rests
        assert_pose(
            &d.world_from_obj[1][t],
            &d.world_from_obj[1][a],
            1e-12,
            "object 2",
        );
        // the right hand holds nothing: it goes its own way
        apart = apart.max(pose_error(&rel(t), &rel(a)).0);
    }
    assert!(
        b >= a + 2 && apart > 0.005,
        "frames {a}..={b}: the hands moved {apart} m apart; {:?}",
        d.segments
    );
}

#[test]
fn rejections_carry_the_names_the_report_documents_and_replays_clamp() {
    // docs/cli.md's counted reasons, in the report's order
    let names: Vec<&str> = Rejection::ALL.iter().map(|r| r.name()).collect();
    assert_eq!(
        names,
        [
            "outside_workspace",
            "objects_overlap",
            "inconsistent_groups",
            "unreachable",
            "joint_jump",
            "collision",
            "unseen",
            "rotation_shell"
        ]
    );
    // a replay index past the source's replays takes its last one
    let src = source();
    let plan = SkillPlan::new(src).unwrap();
    let p = planner(src);
    let opts = AugmentOptions::new(workspace(), 1, 7);
    let id = Isometry3::identity();
    let last = augment(src, &plan, &p, &spec([id; 2], id, 1), &opts).unwrap();
    let past = augment(src, &plan, &p, &spec([id; 2], id, 7), &opts).unwrap();
    assert_eq!(past.arms, last.arms);
    assert_eq!(past.world_from_obj, last.world_from_obj);
}

#[test]
fn a_motion_with_nothing_to_do_adds_no_segment() {
    // the place's first pose where the grasp ended: the carry has no frame,
    // and the place follows the grasp directly
    let src = source();
    let plan = SkillPlan::new(src).unwrap();
    let tr = &src.replays[0].arms[0];
    let id = Isometry3::identity();
    let x2 = tr.world_from_ee[1] * tr.world_from_ee[3].inverse();
    let s = spec([id, x2], id, 0);
    let opts = wide(&AugmentOptions::new(workspace(), 1, 7));
    let d = augment(src, &plan, &planner(src), &s, &opts).unwrap();
    use SegmentKind::{Motion, Skill};
    assert_eq!(
        d.segments,
        [(Motion, 0, 1), (Skill, 2, 2), (Skill, 3, 4), (Motion, 5, 5)]
    );
    assert_eq!(d.len(), 6);
}

#[test]
fn the_rotation_shell_holds_at_its_edge() {
    // a gripper that may not turn by half, the grasp turned about its
    // approach axis: 0.85 π from the source is inside the 0.9 π shell
    // (every frame checked by the definition), 0.92 π is not
    let src = source();
    let plain = not_symmetric(src);
    let plan = SkillPlan::new(&plain).unwrap();
    let opts = wide(&AugmentOptions::new(workspace(), 1, 7));
    let id = Isometry3::identity();
    let inside = spec([about_grasp(src, 0.85 * PI); 2], id, 0);
    let d = augment(&plain, &plan, &planner(&plain), &inside, &opts).unwrap();
    let wfb = d.arms[0].world_from_base;
    let worst = d.arms[0]
        .world_from_ee
        .iter()
        .map(|p| from_home(&plain, &wfb, p))
        .fold(0.0, f64::max);
    assert!(worst > 0.8 * PI && worst <= ROTATION_SHELL_RAD, "{worst}");
    let outside = spec([about_grasp(src, 0.92 * PI); 2], id, 0);
    assert_eq!(
        augment(&plain, &plan, &planner(&plain), &outside, &opts).map(|_| ()),
        Err(Rejection::RotationShell)
    );
}

#[test]
fn the_rotation_shell_is_measured_in_the_turned_arm_base() {
    // the base turned ±0.15 rad and the grasp turned about its approach
    // axis near the shell's edge: the verdict is the skill frames' largest
    // angle from home in the arm's own (turned) base frame; with the home a
    // level flip and the base turned about the vertical, that angle is the
    // same composed either way round, so also with the wrist's home turned
    let level = not_symmetric(source());
    for src in [off_level_home(&level, [0.0, 1.5]), level] {
        let plan = SkillPlan::new(&src).unwrap();
        let p = planner(&src);
        let opts = wide(&AugmentOptions::new(workspace(), 1, 7));
        let tr = &src.replays[0].arms[0];
        let b = src.world_from_mobile_base.translation.vector;
        let (mut inside, mut outside) = (0, 0);
        for psi in [-0.15, 0.15] {
            let base_x = planar_about([b.x, b.y], [0.0, 0.0], psi);
            let wfb = base_x
                * src.world_from_mobile_base
                * src.rig.mobile_base_from_arm_base(0, src.lift);
            for f in 60..100 {
                let x = about_grasp(&src, f as f64 * 0.01 * PI);
                let s = spec([x; 2], base_x, 0);
                let worst = [1, 3, 4, 5]
                    .iter()
                    .map(|&t| from_home(&src, &wfb, &(x * tr.world_from_ee[t])))
                    .fold(0.0, f64::max);
                let got = augment(&src, &plan, &p, &s, &opts).map(|_| ());
                if worst < ROTATION_SHELL_RAD - 0.01 {
                    assert_eq!(got, Ok(()), "base {psi}, grasp {f}% of π: {worst}");
                    inside += 1;
                } else if worst > ROTATION_SHELL_RAD + 0.01 {
                    assert_eq!(
                        got,
                        Err(Rejection::RotationShell),
                        "base {psi}, {f}%: {worst}"
                    );
                    outside += 1;
                }
            }
        }
        assert!(
            inside > 4 && outside > 4,
            "{inside} inside, {outside} outside"
        );
    }
}

/// `src` with the arm's home wrist turned (joints 4 and 5 by `wrist`,
/// radians): its TCP orientation is no longer a half turn about a
/// horizontal axis.
fn off_level_home(src: &ParsedSource, wrist: [f64; 2]) -> ParsedSource {
    let mut out = src.clone();
    out.rig.arms[0].home[3] += wrist[0];
    out.rig.arms[0].home[4] += wrist[1];
    out
}

/// The pick and place with the box in the gripper from the grasp on (5 cm
/// out along the tool axis, as a real pick holds it) and, if `third` is
/// given, a third object (id 3, the box's cloud) resting there untouched
/// (world, identity rotation).
fn held_source(third: Option<Vector3<f64>>) -> ParsedSource {
    let mut src = source().clone();
    let tr = src.replays[0].arms[0].world_from_ee.clone();
    src.objects[0].world_from_obj = (0..src.frames)
        .map(|t| tr[t.max(1)] * Isometry3::translation(0.0, 0.0, 0.05))
        .collect();
    if let Some(at) = third {
        src.objects.push(SourceObject {
            id: 3,
            cloud: src.objects[0].cloud.clone(),
            world_from_obj: vec![Isometry3::translation(at.x, at.y, at.z); src.frames],
        });
    }
    src
}

#[test]
fn resting_objects_are_obstacles_where_they_rest_and_held_ones_are_not() {
    // collisions on: the planner under the composition, with what
    // `augment` says rests and where
    let opts = wide(&AugmentOptions::new(workspace(), 4, 7));
    let s = spec([Isometry3::identity(); 2], Isometry3::identity(), 0);
    let run = |src: &ParsedSource| {
        let plan = SkillPlan::new(src).unwrap();
        let p = MotionPlanner::new(src, 0.01).unwrap();
        augment(src, &plan, &p, &s, &opts)
    };
    // the box in the hand is carried, not in the hand's way
    let held = held_source(None);
    let d = run(&held).expect("the held box is no obstacle");
    assert_eq!(d.segments.len(), 5);
    // where the box is carried, world
    let carried = held.objects[0].world_from_obj[2].translation.vector;
    // a third object resting there: every motion passes through it
    assert_eq!(
        run(&held_source(Some(carried))).err(),
        Some(Rejection::Collision),
        "an object resting in the carry's way"
    );
    // the same object at the point's mirror through the origin (under the
    // table, where an inverted pose would take the one above): no obstacle
    run(&held_source(Some(-carried))).expect("an object resting out of the way");
}

#[test]
fn the_half_turn_is_chosen_against_a_home_that_is_not_a_level_flip() {
    // with the TCP's home a half turn about a horizontal axis and every
    // skill transform a turn about the vertical, the choice comes out the
    // same whichever way round the frames are composed; so here the wrist
    // is turned out of that home, the grasp tilted 0.3 rad about y and
    // spun 1 rad about its axis, and the grasp turned -2.88 rad about the
    // vertical
    let mut src = off_level_home(source(), [0.3, 0.5]);
    let tilt = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.3);
    let spin = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 1.0);
    let arm = &mut src.replays[0].arms[0];
    for p in arm
        .world_from_ee
        .iter_mut()
        .chain(&mut arm.action_world_from_ee)
    {
        p.rotation = tilt * p.rotation * spin;
    }
    solve_replay_joints(&mut src, 0);
    let plan = SkillPlan::new(&src).unwrap();
    let s = spec(
        [about_grasp(&src, -2.88), Isometry3::identity()],
        Isometry3::identity(),
        0,
    );
    let opts = wide(&AugmentOptions::new(workspace(), 1, 7));
    let d = augment(&src, &plan, &planner(&src), &s, &opts).unwrap();
    check_demo(&src, &s, &opts, &d);
    assert_eq!(
        expected_turn(&src, &s, &d.arms[0].world_from_base),
        half_turn()
    );
}

/// Rotation angle about world z of a planar transform (radians).
fn z_angle(x: &Isometry3<f64>) -> f64 {
    let v = x.rotation * Vector3::x();
    v.y.atan2(v.x)
}

#[test]
fn a_group_of_yaw_symmetric_targets_turns_only_with_the_base_and_keeps_every_other_draw() {
    let src = source();
    let plan = SkillPlan::new(src).unwrap();
    let base = AugmentOptions::new(workspace(), 6, 11);
    let plain = sample_specs(src, &plan, &base);
    // the paper's draws: the skills turn by their own sampled yaws
    assert!(
        plain
            .iter()
            .any(|s| (z_angle(&s.skill_x[0]) - z_angle(&s.base_x)).abs() > 0.05),
        "without symmetric objects the groups turn on their own"
    );
    for sym in [vec![1u32], vec![2], vec![1, 2]] {
        let mut opts = base.clone();
        opts.workspace.yaw_symmetric = sym.iter().copied().collect();
        let specs = sample_specs(src, &plan, &opts);
        assert_eq!(specs.len(), plain.len());
        for (s, p) in specs.iter().zip(&plain) {
            assert_eq!(s.base_x, p.base_x, "the base draw is unchanged");
            for (k, id) in [(0usize, 1u32), (1, 2)] {
                if sym.contains(&id) {
                    // no yaw of its own: turned exactly as the base
                    let d = z_angle(&s.skill_x[k]) - z_angle(&s.base_x);
                    assert!(
                        d.abs() < 1e-12,
                        "{sym:?} skill {k}: turned {d} beyond the base"
                    );
                    // and its anchor lands where the plain draw put it
                    let o = src.objects[k].world_from_obj[0];
                    let (a, b) = (s.skill_x[k] * o, p.skill_x[k] * o);
                    let off = (a.translation.vector - b.translation.vector).xy().norm();
                    // (a yaw about the anchor does not move the anchor)
                    assert!(off < 1e-9, "{sym:?} skill {k}: moved {off} m");
                } else {
                    assert_eq!(
                        s.skill_x[k], p.skill_x[k],
                        "{sym:?} skill {k}: its draw is kept"
                    );
                }
            }
        }
    }
}
