//! Motion planning (`MotionPlanner::plan`) on the small sim bundle of
//! `tests/common`: every frame of a planned motion is checked against the
//! path written here from the module's definition (lift to the source's
//! height, cross, descend; the straight line; the higher lift; the
//! joint-space fallback), its frame count against the source's speed and
//! turn rate, its joints against forward kinematics, and the reasons for a
//! refusal against scenes built to cause each one. Runs in seconds
//! unoptimised (a mutation run's build).

mod common;

use std::sync::OnceLock;

use common::*;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use r2rgen::augment::plan::{Motion, MotionPlanner, MotionRequest, PlanFailure};
use r2rgen::geom::pose_error;
use r2rgen::parse::{ParseOptions, ParsedSource};
use r2rgen::robot::builtin_rig;
use r2rgen::source::CameraSetup;

/// Largest joint step per frame in these requests (radians).
const MAX_STEP: f64 = 0.35;

fn parsed() -> &'static ParsedSource {
    static PARSED: OnceLock<ParsedSource> = OnceLock::new();
    PARSED.get_or_init(|| {
        let b = bundle(CameraSetup::Exterior, 1);
        ParsedSource::new(&b, builtin_rig("ur5e").unwrap(), &ParseOptions::default()).unwrap()
    })
}

fn planner(src: &ParsedSource) -> MotionPlanner {
    MotionPlanner::new(src, 0.01).unwrap()
}

/// One arm's request: from the home pose, closed gripper, nothing held or resting.
struct Request {
    world_from_base: Isometry3<f64>,
    begin: Isometry3<f64>,
    goal: Isometry3<f64>,
    source_path: Vec<Isometry3<f64>>,
    seed: Vec<f64>,
    width: f64,
    include_begin: bool,
    in_hand: Vec<(usize, usize, Isometry3<f64>)>,
    resting: Vec<(usize, Isometry3<f64>)>,
    max_joint_step: f64,
}

impl Request {
    /// From the home pose to `goal_from_begin` applied in the world (a
    /// translation and a turn about world z through the TCP), along a
    /// source path of `steps` equal steps that rises `rise` metres midway.
    fn new(src: &ParsedSource, shift: [f64; 3], turn_z: f64, steps: usize, rise: f64) -> Self {
        let arm = &src.rig.arms[0];
        let world_from_base =
            src.world_from_mobile_base * src.rig.mobile_base_from_arm_base(0, src.lift);
        let seed = arm.home.clone();
        let begin = world_from_base * arm.chain.fk(&seed).unwrap();
        let goal = moved(&begin, shift, turn_z);
        let source_path = path(&begin, &goal, steps, rise);
        Self {
            world_from_base,
            begin,
            goal,
            source_path,
            seed,
            width: 0.0,
            include_begin: true,
            in_hand: vec![],
            resting: vec![],
            max_joint_step: MAX_STEP,
        }
    }

    fn get<'a>(&self, src: &'a ParsedSource) -> MotionRequest<'a> {
        MotionRequest {
            rig: &src.rig,
            world_from_base: vec![self.world_from_base],
            begin: vec![self.begin],
            goal: vec![self.goal],
            include_begin: self.include_begin,
            source_path: vec![self.source_path.clone()],
            seeds: vec![self.seed.clone()],
            widths: vec![self.width],
            in_hand: self.in_hand.clone(),
            resting: self.resting.clone(),
            objects: src,
            max_joint_step: self.max_joint_step,
        }
    }
}

/// `steps` equal steps from `a` to `b`, raised by `rise` metres midway (a half sine).
fn path(a: &Isometry3<f64>, b: &Isometry3<f64>, steps: usize, rise: f64) -> Vec<Isometry3<f64>> {
    (0..=steps)
        .map(|i| {
            let s = i as f64 / steps as f64;
            let mut p = a.lerp_slerp(b, s);
            p.translation.z += rise * (std::f64::consts::PI * s).sin();
            p
        })
        .collect()
}

/// `x` translated by `shift` (world) and turned by `turn_z` about the world z axis through its origin.
fn moved(x: &Isometry3<f64>, shift: [f64; 3], turn_z: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(x.translation.vector + Vector3::from(shift)),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn_z) * x.rotation,
    )
}

/// The source path's mean step length (at least 1 cm) and turn (at least 0.1 rad).
fn source_rates(path: &[Isometry3<f64>]) -> (f64, f64) {
    let n = (path.len() - 1) as f64;
    let len: f64 = path.windows(2).map(|w| pose_error(&w[0], &w[1]).0).sum();
    let ang: f64 = path.windows(2).map(|w| pose_error(&w[0], &w[1]).1).sum();
    ((len / n).max(0.01), (ang / n).max(0.1))
}

/// The Cartesian candidate's corners: up to `lift` (no lower than either
/// end), across, down; or the straight line.
fn corners(r: &Request, lift: Option<f64>) -> Vec<Vector3<f64>> {
    let (a, b) = (r.begin.translation.vector, r.goal.translation.vector);
    match lift {
        Some(z) => vec![
            a,
            Vector3::new(a.x, a.y, z.max(a.z)),
            Vector3::new(b.x, b.y, z.max(b.z)),
            b,
        ],
        None => vec![a, b],
    }
}

/// The height the source motion reached (its poses and both ends).
fn source_height(r: &Request) -> f64 {
    r.source_path
        .iter()
        .chain([&r.begin, &r.goal])
        .map(|p| p.translation.z)
        .fold(f64::MIN, f64::max)
}

/// The poses of a Cartesian candidate, frame by frame, written from its
/// definition: `n` frames by the source's speed and turn rate, each at an
/// even share of the arc length; the rotation turns over the horizontal
/// crossing (over the whole path when straight).
fn expected_poses(r: &Request, lift: Option<f64>) -> Vec<Isometry3<f64>> {
    poses_at(r, lift, frame_count(r, lift))
}

/// The candidate's frame count: its length at the source's speed, its turn
/// at the source's turn rate, whichever takes longer.
fn frame_count(r: &Request, lift: Option<f64>) -> usize {
    let pts = corners(r, lift);
    let total: f64 = pts.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    let (v, w) = source_rates(&r.source_path);
    let angle = r.begin.rotation.angle_to(&r.goal.rotation);
    ((total / v).ceil() as usize)
        .max((angle / w).ceil() as usize)
        .max(1)
}

/// The candidate's poses at `n` frames.
fn poses_at(r: &Request, lift: Option<f64>, n: usize) -> Vec<Isometry3<f64>> {
    let pts = corners(r, lift);
    let lens: Vec<f64> = pts.windows(2).map(|w| (w[1] - w[0]).norm()).collect();
    let total: f64 = lens.iter().sum();
    let (t0, t1) = if pts.len() == 4 {
        (lens[0], lens[0] + lens[1])
    } else {
        (0.0, total)
    };
    let first = usize::from(!r.include_begin);
    (first..n)
        .map(|j| {
            let s = j as f64 / n as f64;
            let mut d = s * total;
            let mut p = pts[pts.len() - 1];
            for (i, l) in lens.iter().enumerate() {
                if d <= *l {
                    p = pts[i] + (pts[i + 1] - pts[i]) * if *l > 0.0 { d / l } else { 1.0 };
                    break;
                }
                d -= l;
            }
            let f = if t1 > t0 {
                ((s * total - t0) / (t1 - t0)).clamp(0.0, 1.0)
            } else {
                s
            };
            Isometry3::from_parts(
                Translation3::from(p),
                r.begin.rotation.slerp(&r.goal.rotation, f),
            )
        })
        .collect()
}

/// Every frame of `m` (arm 0) at its expected pose; joints that reach it
/// (forward kinematics), within limits, no step above the limit; the first
/// frame's joints those of the seed when it is the begin pose.
fn assert_follows(src: &ParsedSource, r: &Request, m: &Motion, want: &[Isometry3<f64>]) {
    assert_eq!(m.world_from_ee.len(), want.len(), "frames");
    assert_eq!(m.q.len(), want.len(), "joint frames");
    let chain = &src.rig.arms[0].chain;
    let (lo, hi) = chain.limits();
    let mut prev = r.seed.clone();
    for (t, ((x, q), w)) in m.world_from_ee.iter().zip(&m.q).zip(want).enumerate() {
        assert_eq!(x.len(), 1);
        let (dt, dr) = pose_error(&x[0], w);
        assert!(
            dt < 1e-9 && dr < 1e-9,
            "frame {t}: {dt} m, {dr} rad from the path"
        );
        let reached = r.world_from_base * chain.fk(&q[0]).unwrap();
        let (dt, dr) = pose_error(&reached, w);
        assert!(
            dt < 1e-5 && dr < 1e-4,
            "frame {t}: the joints reach {dt} m, {dr} rad off"
        );
        for (i, v) in q[0].iter().enumerate() {
            assert!(lo[i] <= *v && *v <= hi[i], "frame {t}: joint {i} at {v}");
            let step = (v - prev[i]).abs();
            assert!(
                step <= r.max_joint_step,
                "frame {t}: joint {i} steps {step}"
            );
        }
        prev = q[0].clone();
    }
    if r.include_begin {
        let d = max_diff(&m.q[0][0], &r.seed);
        assert!(d < 1e-6, "the first frame is the seed's joints, {d} off");
    }
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn a_free_move_lifts_to_the_source_height_crosses_and_descends_at_the_source_speed() {
    let src = parsed();
    let p = planner(src);
    // 10 steps that rise 8 cm midway; the goal 15 cm over, 10 cm across, 5 cm down, turned 0.3 rad
    let mut r = Request::new(src, [0.15, 0.1, -0.05], 0.3, 10, 0.08);
    let z = source_height(&r);
    assert!(z > r.begin.translation.z + 0.04, "the source rose");
    let m = p.plan(r.get(src)).unwrap();
    assert_eq!(m.candidate, 0);
    let want = expected_poses(&r, Some(z));
    assert!(want.len() > 10, "{} frames", want.len());
    assert_follows(src, &r, &m, &want);
    // without the begin pose: the same frames less the first
    r.include_begin = false;
    let later = p.plan(r.get(src)).unwrap();
    assert_eq!(later.candidate, 0);
    assert_eq!(later.world_from_ee[..], m.world_from_ee[1..]);
    assert_eq!(later.q[..], m.q[1..]);
    // the same request, the same motion
    r.include_begin = true;
    assert_eq!(p.plan(r.get(src)).unwrap(), m);
}

#[test]
fn the_frame_count_follows_the_slower_of_the_source_speed_and_turn_rate() {
    let src = parsed();
    let p = planner(src);
    for (shift, turn, steps, rise) in [
        // slow source steps (2.5 mm): the 1 cm floor rules
        ([0.025, 0.0, 0.0], 0.0, 10, 0.0),
        // a turn of 0.75 rad over a short way at the 0.1 rad floor
        ([0.01, 0.0, 0.0], 0.75, 40, 0.0),
        // the source turned 0.25 rad a step
        ([0.01, 0.0, 0.0], 0.75, 3, 0.0),
        // a long, fast source that rose 2 cm
        ([0.25, -0.15, 0.05], 0.0, 6, 0.02),
    ] {
        let r = Request::new(src, shift, turn, steps, rise);
        let m = p.plan(r.get(src)).unwrap();
        assert_eq!(m.candidate, 0, "{shift:?} {turn}");
        let want = expected_poses(&r, Some(source_height(&r)));
        assert_follows(src, &r, &m, &want);
    }
    // the counts themselves, with no exact ratio for `ceil` to round up or not
    let count = |r: &Request| p.plan(r.get(src)).unwrap().q.len();
    // 2.5 cm at the 1 cm floor (2.5 mm source steps): 3 frames
    assert_eq!(
        count(&Request::new(src, [0.025, 0.0, 0.0], 0.0, 10, 0.0)),
        3
    );
    // 0.75 rad at the 0.1 rad floor: 8 frames
    assert_eq!(
        count(&Request::new(src, [0.01, 0.0, 0.0], 0.75, 40, 0.0)),
        8
    );
    // 0.75 rad where the source turned 0.3 rad a step: 3 frames
    let mut r = Request::new(src, [0.01, 0.0, 0.0], 0.75, 40, 0.0);
    r.source_path = path(&r.begin, &moved(&r.begin, [0.01, 0.0, 0.0], 1.2), 4, 0.0);
    assert_eq!(count(&r), 3);
    // 15 cm where the source stepped 6 cm: 3 frames
    let mut r = Request::new(src, [0.15, 0.0, 0.0], 0.0, 40, 0.0);
    r.source_path = path(&r.begin, &moved(&r.begin, [0.24, 0.0, 0.0], 0.0), 4, 0.0);
    assert_eq!(count(&r), 3);
}

#[test]
fn a_lift_out_of_reach_takes_the_straight_line() {
    let src = parsed();
    let p = planner(src);
    let mut r = Request::new(src, [0.1, 0.1, 0.0], 0.2, 200, 0.0);
    // the source passed 1 m above (once, in 200 steps): no UR5e lifts there
    r.source_path[100].translation.z += 1.0;
    let m = p.plan(r.get(src)).unwrap();
    assert_eq!(m.candidate, 1);
    assert_follows(src, &r, &m, &expected_poses(&r, None));
}

#[test]
fn a_resting_object_on_the_way_is_lifted_over_by_the_higher_lift() {
    let src = parsed();
    let mut p = planner(src);
    // level ends and a level source: the first candidate is the straight line too
    let mut r = Request::new(src, [0.2, 0.0, 0.0], 0.0, 10, 0.0);
    let (a, b) = (r.begin.translation.vector, r.goal.translation.vector);
    let mid = 0.5 * (a + b);
    // the 8 cm tall box stands across the way, its top 3 cm above the closed fingers' tip
    let world_from_box = Isometry3::translation(mid.x, mid.y, mid.z - 0.01);
    r.resting = vec![(0, world_from_box)];
    let m = p.plan(r.get(src)).unwrap();
    assert_eq!(m.candidate, 2, "8 cm above the source's height");
    let lifted = expected_poses(&r, Some(source_height(&r) + 0.08));
    assert_follows(src, &r, &m, &lifted);
    // the box is what the first two hit
    r.resting.clear();
    assert_eq!(p.plan(r.get(src)).unwrap().candidate, 0);
    r.resting = vec![(0, world_from_box)];
    p.check_collisions = false;
    assert_eq!(p.plan(r.get(src)).unwrap().candidate, 0);
}

#[test]
fn a_goal_out_of_reach_is_unreachable() {
    let src = parsed();
    let p = planner(src);
    let r = Request::new(src, [2.0, 0.0, 0.0], 0.0, 10, 0.0);
    assert_eq!(p.plan(r.get(src)), Err(PlanFailure::Unreachable));
}

#[test]
fn a_held_object_driven_into_the_table_is_a_collision() {
    let src = parsed();
    let mut p = planner(src);
    // down to 12 cm above the tabletop (the world's z = 0)
    let home_z = Request::new(src, [0.0; 3], 0.0, 1, 0.0).begin.translation.z;
    let mut r = Request::new(src, [0.05, 0.0, 0.12 - home_z], 0.0, 10, 0.0);
    assert_eq!(
        p.plan(r.get(src)).unwrap().candidate,
        0,
        "the empty hand passes"
    );
    // the box hangs 14 cm below the TCP: at the goal it is 6 cm into the table
    let world_from_box = Isometry3::translation(0.0, 0.0, -0.14) * r.begin;
    let world_from_box =
        Isometry3::from_parts(world_from_box.translation, UnitQuaternion::identity());
    r.in_hand = vec![(0, 0, r.begin.inverse() * world_from_box)];
    assert_eq!(p.plan(r.get(src)), Err(PlanFailure::Collision));
    // held by an arm that is not moving here, it does not count
    r.in_hand = vec![(1, 0, r.begin.inverse() * world_from_box)];
    assert!(p.plan(r.get(src)).is_ok());
    r.in_hand = vec![(0, 0, r.begin.inverse() * world_from_box)];
    p.check_collisions = false;
    assert_eq!(p.plan(r.get(src)).unwrap().candidate, 0);
}

#[test]
fn joints_that_cannot_step_so_little_go_to_the_joint_space_planner() {
    let src = parsed();
    let p = planner(src);
    let mut r = Request::new(src, [0.1, 0.05, 0.0], 0.3, 10, 0.0);
    r.max_joint_step = 0.004;
    let m = p.plan(r.get(src)).unwrap();
    assert_eq!(m.candidate, 3, "every Cartesian frame jumps");
    let chain = &src.rig.arms[0].chain;
    let goal_q = p
        .solver(0)
        .solve(&(r.world_from_base.inverse() * r.goal), &r.seed)
        .unwrap();
    // a straight joint-space line from the seed to the goal's joints, at
    // most 70 % of the step limit a frame, every pose that of its joints
    let d = max_diff(&r.seed, &goal_q);
    let frames = m.q.len();
    assert!(
        frames as f64 >= d / (0.7 * r.max_joint_step),
        "{frames} frames for {d} rad"
    );
    for (t, (x, q)) in m.world_from_ee.iter().zip(&m.q).enumerate() {
        let s = t as f64 / frames as f64;
        let line: Vec<f64> = r
            .seed
            .iter()
            .zip(&goal_q)
            .map(|(a, b)| a + (b - a) * s)
            .collect();
        assert!(max_diff(&q[0], &line) < 1e-9, "frame {t} leaves the line");
        let (dt, dr) = pose_error(&x[0], &(r.world_from_base * chain.fk(&q[0]).unwrap()));
        assert!(dt < 1e-12 && dr < 1e-12, "frame {t}");
        if t > 0 {
            let step = max_diff(&q[0], &m.q[t - 1][0]);
            assert!(step <= 0.7 * r.max_joint_step + 1e-12, "frame {t}: {step}");
        }
    }
    assert!(max_diff(&m.q[0][0], &r.seed) < 1e-12, "starts at the seed");
    // a resting box at the goal: the fallback collides, the Cartesian reason is the one given
    let world_from_box = Isometry3::from_parts(r.goal.translation, UnitQuaternion::identity());
    r.resting = vec![(0, world_from_box)];
    assert_eq!(p.plan(r.get(src)), Err(PlanFailure::JointJump));
}

/// `src` with a 12 cm wide, 2 cm thin wall across the middle of `r`'s way,
/// from the table to 15 cm above the TCP (7 cm above the highest lift).
fn walled(src: &ParsedSource, r: &Request) -> ParsedSource {
    let mut src = src.clone();
    let top = r.begin.translation.z + 0.15;
    let (a, g) = (r.begin.translation.vector, r.goal.translation.vector);
    let mid = 0.5 * (a + g);
    let along = Vector3::new(g.x - a.x, g.y - a.y, 0.0).normalize();
    let across = Vector3::new(-along.y, along.x, 0.0);
    for i in 0..=60 {
        for j in 0..=(top / 0.004) as usize {
            for l in 0..=2 {
                let p =
                    mid + across * (-0.06 + 0.002 * i as f64) + along * (-0.01 + 0.01 * l as f64);
                let z = 0.004 * j as f32;
                src.env
                    .push(glam::Vec3::new(p.x as f32, p.y as f32, z), Some([90; 3]));
            }
        }
    }
    src
}

/// The joint-space planner's frames keep the source's pace in all three
/// measures: the TCP's path at the source's speed, its rotation at the
/// source's turn rate, the joints within the step limit. Over the wall
/// after a source of two steps (12.5 cm a frame, the turn rate at its
/// 0.1 rad floor) with a 1 rad step limit, the turn is what bounds it.
#[test]
fn a_joint_space_move_turns_no_faster_than_the_source() {
    let base = parsed();
    let mut r = Request::new(base, [0.0, 0.25, 0.0], 0.0, 2, 0.0);
    r.max_joint_step = 1.0;
    let src = walled(base, &r);
    let p = planner(&src);
    let m = p.plan(r.get(&src)).unwrap();
    assert_eq!(m.candidate, 3, "every Cartesian candidate crosses the wall");
    let (v, w) = source_rates(&r.source_path);
    // the frames sample the path from the begin up to the goal, which the next frame takes
    let poses: Vec<Isometry3<f64>> = m
        .world_from_ee
        .iter()
        .map(|x| x[0])
        .chain([r.goal])
        .collect();
    let len: f64 = poses.windows(2).map(|p| pose_error(&p[0], &p[1]).0).sum();
    let ang: f64 = poses.windows(2).map(|p| pose_error(&p[0], &p[1]).1).sum();
    let joint: f64 = m.q.windows(2).map(|q| max_diff(&q[0][0], &q[1][0])).sum();
    let frames = m.q.len() as f64;
    eprintln!(
        "{frames} frames: {len:.3} m at {v:.3} m/frame, {ang:.3} rad at {w:.3}, {joint:.3} rad of joints"
    );
    assert!(frames >= len / v - 1e-9, "faster than the source's speed");
    assert!(
        frames >= ang / w - 1e-9,
        "faster than the source's turn rate"
    );
    // the turn is the binding limit here: a planner that ignored it would be seen
    assert!(
        ang / w > (len / v).max(joint / (0.7 * r.max_joint_step)) + 1.0,
        "the turn does not bound this motion"
    );
}

/// The joint-space planner searches beyond the box its two ends span: a
/// move of the base joint alone, whose straight joint line crosses a wall,
/// can only pass it by moving joints that are equal at both ends (up and
/// over, or around).
#[test]
fn a_wall_across_a_base_joint_move_is_passed_with_the_other_joints() {
    let base = parsed();
    let mut r = Request::new(base, [0.0, 0.0, 0.0], 0.0, 10, 0.0);
    let chain = &base.rig.arms[0].chain;
    let mut goal_q = r.seed.clone();
    goal_q[0] += 0.5;
    r.goal = r.world_from_base * chain.fk(&goal_q).unwrap();
    r.source_path = path(&r.begin, &r.goal, 10, 0.0);
    let src = walled(base, &r);
    let p = planner(&src);
    let m = p.plan(r.get(&src)).unwrap();
    assert_eq!(m.candidate, 3, "every Cartesian candidate crosses the wall");
    // the straight joint line is blocked, so some joint other than the base's leaves its value
    let left =
        m.q.iter()
            .map(|q| max_diff(&q[0][1..], &r.seed[1..]))
            .fold(0.0, f64::max);
    assert!(left > 0.05, "the other joints moved at most {left} rad");

    let last = m.world_from_ee.last().unwrap()[0];
    assert!(
        (last.translation.vector - r.goal.translation.vector).norm() < 0.08,
        "ends next to the goal"
    );
}

#[test]
fn a_wall_no_lift_clears_is_passed_in_joint_space() {
    let r = Request::new(parsed(), [0.0, 0.25, 0.0], 0.0, 10, 0.0);
    let src = walled(parsed(), &r);
    let top = r.begin.translation.z + 0.15;
    let (a, g) = (r.begin.translation.vector, r.goal.translation.vector);
    let mid = 0.5 * (a + g);
    let along = Vector3::new(g.x - a.x, g.y - a.y, 0.0).normalize();
    let across = Vector3::new(-along.y, along.x, 0.0);
    let p = planner(&src);
    let m = p.plan(r.get(&src)).unwrap();
    assert_eq!(m.candidate, 3, "every Cartesian candidate crosses the wall");
    let chain = &src.rig.arms[0].chain;
    assert!(max_diff(&m.q[0][0], &r.seed) < 1e-12, "starts at the seed");
    let last = m.world_from_ee.last().unwrap()[0];
    assert!(
        (last.translation.vector - g).norm() < 0.05,
        "ends next to the goal"
    );
    for (t, (x, q)) in m.world_from_ee.iter().zip(&m.q).enumerate() {
        let (dt, dr) = pose_error(&x[0], &(r.world_from_base * chain.fk(&q[0]).unwrap()));
        assert!(dt < 1e-12 && dr < 1e-12, "frame {t}");
        let d = x[0].translation.vector - mid;
        let inside =
            d.dot(&along).abs() <= 0.03 && d.dot(&across).abs() <= 0.08 && d.z <= top - mid.z;
        assert!(
            !inside,
            "frame {t}: the TCP is in the wall at {}",
            x[0].translation.vector
        );
        if t > 0 {
            let step = max_diff(&q[0], &m.q[t - 1][0]);
            assert!(step <= 0.7 * r.max_joint_step + 1e-12, "frame {t}: {step}");
        }
    }
    assert_eq!(
        p.plan(r.get(&src)).unwrap(),
        m,
        "the same request, the same motion"
    );
}

/// The UR5e source with the dual PiPER in its place, and arm `k`'s request.
fn dual_piper() -> (
    ParsedSource,
    impl Fn(&ParsedSource, usize, [f64; 3], usize) -> Request,
) {
    let mut src = parsed().clone();
    src.rig = builtin_rig("dual_piper").unwrap();
    src.lift = src.rig.lift_position(None).unwrap();
    let request = |src: &ParsedSource, k: usize, shift: [f64; 3], steps: usize| {
        let arm = &src.rig.arms[k];
        let world_from_base =
            src.world_from_mobile_base * src.rig.mobile_base_from_arm_base(k, src.lift);
        let seed = arm.home.clone();
        let begin = world_from_base * arm.chain.fk(&seed).unwrap();
        let goal = moved(&begin, shift, 0.0);
        Request {
            world_from_base,
            begin,
            goal,
            source_path: path(&begin, &goal, steps, 0.0),
            seed,
            width: 0.0,
            include_begin: true,
            in_hand: vec![],
            resting: vec![],
            max_joint_step: MAX_STEP,
        }
    };
    (src, request)
}

fn both<'a>(
    src: &'a ParsedSource,
    r: &[Request; 2],
    in_hand: Vec<(usize, usize, Isometry3<f64>)>,
) -> MotionRequest<'a> {
    MotionRequest {
        rig: &src.rig,
        world_from_base: r.iter().map(|r| r.world_from_base).collect(),
        begin: r.iter().map(|r| r.begin).collect(),
        goal: r.iter().map(|r| r.goal).collect(),
        include_begin: true,
        source_path: r.iter().map(|r| r.source_path.clone()).collect(),
        seeds: r.iter().map(|r| r.seed.clone()).collect(),
        widths: vec![0.0; 2],
        in_hand,
        resting: vec![],
        objects: src,
        max_joint_step: r[0].max_joint_step,
    }
}

#[test]
fn two_arms_move_together_at_the_slower_ones_pace_and_a_shared_object_keeps_their_grip() {
    let (src, request) = dual_piper();
    let mut p = planner(&src);
    // kinematics alone: the PiPERs' reach, not this scene, is under test
    p.check_collisions = false;
    // the left arm 6.5 cm forward at 3 mm source steps, the right 4.5 cm up at 1.5 cm steps
    let r = [
        request(&src, 0, [0.065, 0.0, 0.0], 20),
        request(&src, 1, [0.0, 0.0, 0.045], 3),
    ];
    let m = p.plan(both(&src, &r, vec![])).unwrap();
    assert_eq!(m.candidate, 0);
    // one lift height for both: the higher of the two arms' motions
    let z = source_height(&r[0]).max(source_height(&r[1]));
    let n = frame_count(&r[0], Some(z)).max(frame_count(&r[1], Some(z)));
    // the left arm lifts to the right's height: 4.5 + 6.5 + 4.5 cm at 1 cm a frame
    assert_eq!(n, 16);
    for (k, rk) in r.iter().enumerate() {
        let want = poses_at(rk, Some(z), n);
        let chain = &src.rig.arms[k].chain;
        assert_eq!(m.world_from_ee.len(), n);
        for (t, (x, q)) in m.world_from_ee.iter().zip(&m.q).enumerate() {
            let (dt, dr) = pose_error(&x[k], &want[t]);
            assert!(
                dt < 1e-9 && dr < 1e-9,
                "arm {k} frame {t}: {dt} m, {dr} rad"
            );
            let (dt, dr) = pose_error(&(rk.world_from_base * chain.fk(&q[k]).unwrap()), &want[t]);
            assert!(
                dt < 1e-4 && dr < 1e-3,
                "arm {k} frame {t}: joints {dt} m, {dr} rad off"
            );
        }
    }
    // both hands on the box: the right hand keeps its pose relative to the left, whatever its own goal
    let world_from_box = Isometry3::translation(0.0, 0.0, -0.05) * r[0].begin;
    let hold = vec![
        (0, 0, r[0].begin.inverse() * world_from_box),
        (1, 0, r[1].begin.inverse() * world_from_box),
    ];
    let m = p.plan(both(&src, &r, hold.clone())).unwrap();
    assert_eq!(m.candidate, 0);
    let left_from_right = r[0].begin.inverse() * r[1].begin;
    for (t, x) in m.world_from_ee.iter().enumerate() {
        let (dt, dr) = pose_error(&x[1], &(x[0] * left_from_right));
        assert!(
            dt < 1e-12 && dr < 1e-12,
            "frame {t}: the grip moved {dt} m, {dr} rad"
        );
        let want = poses_at(&r[0], Some(z), n);
        let (dt, dr) = pose_error(&x[0], &want[t]);
        assert!(
            dt < 1e-9 && dr < 1e-9,
            "frame {t}: the leading arm left its path"
        );
    }
    // held by both, the joint-space planner is not tried: it moves the hands apart
    let tight = r.map(|mut rk| {
        rk.max_joint_step = 0.002;
        rk
    });
    assert_eq!(
        p.plan(both(&src, &tight, hold)),
        Err(PlanFailure::JointJump)
    );
    assert_eq!(p.plan(both(&src, &tight, vec![])).unwrap().candidate, 3);
}
