//! Proposing a demonstration's segments (`r2rgen annotate`) from what the
//! recording measured: the gripper's width and the objects' poses.
//!
//! 1. **Events.** Per arm, a *close* is a run of frames over which the
//!    measured width falls by at least [`ProposeOptions::width_step_m`] in
//!    total (each step by more than 0.5 mm); it happens at the run's last
//!    frame. An *open* is such a rise; it happens at the run's first frame.
//! 2. **What is held.** After a close, until that arm's next open (or the
//!    end), an object is held when it keeps its pose in the gripper
//!    (`ee_from_obj` within [`ProposeOptions::rigid_m`] at every frame,
//!    measured at its template's bounding-box corners) and moves in the
//!    world by more than [`ProposeOptions::moved_m`] (the same corners, so
//!    a turn counts). Of several, the one that moves most. A close that
//!    holds nothing and is followed by another before the next open is the
//!    first half of one grasp, and is dropped.
//! 3. **Skills.** Around each event, the frames in which the tool centre
//!    stays within [`ProposeOptions::near_m`] of where it was at the event
//!    are a skill: a grasp targets the object it takes; a release targets
//!    the objects the held one touches (template points within
//!    [`ProposeOptions::contact_m`]) and rests on, in, or hangs from (its
//!    lowest point at least [`ABOVE_M`] above theirs: objects side by side
//!    on the table touch without being targets), with the held one in the hand. A grasp
//!    and release whose frames meet are one skill that targets the object
//!    (a turn, a press), or, when a second object is let go inside the
//!    other's bounding box (a pot), also that one; a second close while an object is held is the
//!    fingers settling, not a grasp; an object still held at the end makes the frames
//!    after its grasp a skill with it in the hand (a lift). Skills whose
//!    frames meet, of either arm, are merged.
//! 4. **Motions** fill the frames between skills; one shorter than
//!    [`MIN_MOTION`] frames joins the skill before it (at the start, the
//!    one after it). Where two skills of one arm would leave no motion
//!    between them (the next object within twice the radius), the radius
//!    halves on the sides that face each other.
//!
//! The result is a proposal to confirm or edit: it is validated as
//! annotation.json is ([`super::Annotation::validate`]).

use std::collections::BTreeSet;

use glam::Vec3;
use nalgebra::{Isometry3, Point3};

use super::{Annotation, Bundle, Frame, ObjectTrack, Segment, SegmentKind};
use crate::geom::PointCloud;

/// A proposed motion shorter than this (frames) joins the skill before it
/// (the first segment: the skill after it).
pub const MIN_MOTION: usize = 3;

/// The thresholds of [`propose`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ProposeOptions {
    /// The least total width change that is a close or an open (metres).
    pub width_step_m: f64,
    /// How far the tool centre may be from its pose at an event and still
    /// be in that event's skill (metres).
    pub near_m: f64,
    /// How far an object must move in the world to be carried (metres).
    pub moved_m: f64,
    /// How far its pose in the gripper may drift and it still be held (metres).
    pub rigid_m: f64,
    /// Template points this near another object's are in contact (metres).
    pub contact_m: f64,
}

impl Default for ProposeOptions {
    fn default() -> Self {
        Self {
            width_step_m: 0.005,
            near_m: 0.10,
            moved_m: 0.01,
            rigid_m: 0.01,
            contact_m: 0.015,
        }
    }
}

/// What happened at one frame, as the proposal saw it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Event {
    /// Frame.
    pub frame: usize,
    /// Arm name.
    pub arm: String,
    /// `close` or `open`.
    pub kind: &'static str,
    /// The object taken (close) or let go (open), when one was held.
    pub object: Option<u32>,
    /// The skill's frames `(first, last)` around the event.
    pub skill: (usize, usize),
}

/// A proposed annotation and the events it came from.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Proposal {
    /// The annotation (masks as `masks/ID.png`, the recording's arms).
    pub annotation: Annotation,
    /// Closes and opens, in frame order.
    pub events: Vec<Event>,
}

/// Width runs of `w`: `(first, last, change)` of every maximal run of
/// steps of one sign larger than 0.5 mm whose total is at least `step`.
fn width_runs(w: &[f64], step: f64) -> Vec<(usize, usize, f64)> {
    const EPS: f64 = 0.0005;
    let mut out = Vec::new();
    let mut k = 0;
    while k + 1 < w.len() {
        let d = w[k + 1] - w[k];
        if d.abs() <= EPS {
            k += 1;
            continue;
        }
        let s = d.signum();
        let first = k;
        while k + 1 < w.len() && (w[k + 1] - w[k]) * s > EPS {
            k += 1;
        }
        let change = w[k] - w[first];
        if change.abs() >= step {
            out.push((first, k, change));
        }
    }
    out
}

/// The 8 corners of a template's bounding box (object frame).
fn corners(objects: &[ObjectTrack], o: usize) -> Vec<Point3<f64>> {
    let Some((lo, hi)) = objects[o].template.bounds() else {
        return vec![Point3::origin()];
    };
    (0..8)
        .map(|i| {
            let p = Vec3::new(
                if i & 1 == 0 { lo.x } else { hi.x },
                if i & 2 == 0 { lo.y } else { hi.y },
                if i & 4 == 0 { lo.z } else { hi.z },
            );
            Point3::new(p.x as f64, p.y as f64, p.z as f64)
        })
        .collect()
}

/// Largest distance between the corners placed by `a` and by `b`.
fn corner_gap(c: &[Point3<f64>], a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    c.iter().map(|p| (a * p - b * p).norm()).fold(0.0, f64::max)
}

/// The frames around `e` in which `tcp` stays within `near` of `tcp[e]`.
fn window(tcp: &[Point3<f64>], e: usize, near: f64) -> (usize, usize) {
    let at = tcp[e];
    let mut s = e;
    while s > 0 && (tcp[s - 1] - at).norm() <= near {
        s -= 1;
    }
    let mut t = e;
    while t + 1 < tcp.len() && (tcp[t + 1] - at).norm() <= near {
        t += 1;
    }
    (s, t)
}

/// One proposed skill before merging.
#[derive(Debug, Clone)]
struct Skill {
    first: usize,
    last: usize,
    /// The frames of the first and last event in it (none: a lift's tail).
    at: Option<(usize, usize)>,
    target: BTreeSet<u32>,
    /// Per arm, the objects in that hand.
    hands: Vec<BTreeSet<u32>>,
}

/// Proposes the segments of `bundle`'s first recording (see the module
/// doc). The error says what the recording lacks (no frames, no arms).
pub fn propose(bundle: &Bundle, opts: &ProposeOptions) -> Result<Proposal, String> {
    let rec = bundle
        .recordings
        .first()
        .ok_or("the bundle has no recording")?;
    propose_from(&rec.frames, &bundle.objects, opts)
}

/// [`propose`] on a recording's frames (their arms and `world_from_cam`)
/// and the objects (templates and `cam_from_obj` per frame, as many as the frames).
pub fn propose_from(
    frames: &[Frame],
    objects: &[ObjectTrack],
    opts: &ProposeOptions,
) -> Result<Proposal, String> {
    let n = frames.len();
    if n == 0 {
        return Err("the recording has no frames".into());
    }
    if let Some(o) = objects.iter().find(|o| o.cam_from_obj.len() != n) {
        return Err(format!(
            "object {} has {} poses for {n} frames",
            o.id,
            o.cam_from_obj.len()
        ));
    }
    let arms: Vec<String> = frames[0].arms.iter().map(|a| a.name.clone()).collect();
    if arms.is_empty() {
        return Err("the recording's frames hold no arm".into());
    }
    let nobj = objects.len();
    let world_from_obj: Vec<Vec<Isometry3<f64>>> = objects
        .iter()
        .map(|o| {
            frames
                .iter()
                .zip(&o.cam_from_obj)
                .map(|(f, c)| f.world_from_cam * c)
                .collect()
        })
        .collect();
    let corner: Vec<Vec<Point3<f64>>> = (0..nobj).map(|o| corners(objects, o)).collect();
    let mut skills: Vec<Skill> = Vec::new();
    let mut events = Vec::new();
    for (ai, name) in arms.iter().enumerate() {
        let arm = |f: usize| frames[f].arms.get(ai);
        let mut world_from_ee = Vec::with_capacity(n);
        let mut width = Vec::with_capacity(n);
        for f in 0..n {
            let a = arm(f).ok_or_else(|| format!("frame {f} has no arm {name}"))?;
            world_from_ee.push(a.world_from_base * a.base_from_ee);
            width.push(a.gripper_width);
        }
        let tcp: Vec<Point3<f64>> = world_from_ee
            .iter()
            .map(|p| Point3::from(p.translation.vector))
            .collect();
        let runs = width_runs(&width, opts.width_step_m);
        let arm_start = skills.len();
        let closes: Vec<usize> = runs.iter().filter(|r| r.2 < 0.0).map(|r| r.1).collect();
        let opens: Vec<usize> = runs.iter().filter(|r| r.2 > 0.0).map(|r| r.0).collect();
        let hands = |id: Option<u32>| -> Vec<BTreeSet<u32>> {
            (0..arms.len())
                .map(|k| {
                    if k == ai {
                        id.into_iter().collect()
                    } else {
                        BTreeSet::new()
                    }
                })
                .collect()
        };
        let mut holding_until: Option<usize> = None;
        for &c in &closes {
            // a second close while holding (the fingers settling) is not a new grasp
            if holding_until.is_some_and(|u| c <= u) {
                continue;
            }
            // an open that starts where the close ended lets go at once
            let r = opens.iter().copied().find(|o| *o >= c);
            let until = r.unwrap_or(n - 1);
            // the object that keeps its pose in the gripper and moves most
            let mut held: Option<(usize, f64, usize)> = None;
            for o in 0..nobj {
                let ee_from_obj_c = world_from_ee[c].inverse() * world_from_obj[o][c];
                let mut rigid = true;
                let mut moved: f64 = 0.0;
                let mut first_moved = None;
                for f in c + 1..=until {
                    let ee_from_obj = world_from_ee[f].inverse() * world_from_obj[o][f];
                    if corner_gap(&corner[o], &ee_from_obj, &ee_from_obj_c) > opts.rigid_m {
                        rigid = false;
                        break;
                    }
                    moved = moved.max(corner_gap(
                        &corner[o],
                        &world_from_obj[o][f],
                        &world_from_obj[o][c],
                    ));
                    if moved > opts.moved_m && first_moved.is_none() {
                        first_moved = Some(f);
                    }
                }
                if rigid && moved > opts.moved_m && held.is_none_or(|h| moved > h.1) {
                    held = Some((o, moved, first_moved.unwrap_or(c + 1)));
                }
            }
            let Some((o, _, first_moved)) = held else {
                // the fingers closed in two runs: the later one is the grasp
                if closes.iter().any(|c2| *c2 > c && r.is_none_or(|r| *c2 < r)) {
                    continue;
                }
                // closed on nothing that moved with it: a grasp of the nearest object
                let near = (0..nobj)
                    .map(|o| {
                        (
                            o,
                            (Point3::from(world_from_obj[o][c].translation.vector) - tcp[c]).norm(),
                        )
                    })
                    .min_by(|a, b| a.1.total_cmp(&b.1));
                let gw = window(&tcp, c, opts.near_m);
                events.push(Event {
                    frame: c,
                    arm: name.clone(),
                    kind: "close",
                    object: None,
                    skill: gw,
                });
                if let Some((o, _)) = near {
                    skills.push(Skill {
                        first: gw.0,
                        last: gw.1,
                        at: Some((c, c)),
                        target: [objects[o].id].into(),
                        hands: hands(None),
                    });
                }
                continue;
            };
            holding_until = Some(r.unwrap_or(n));
            let id = objects[o].id;
            let gw = window(&tcp, c, opts.near_m);
            events.push(Event {
                frame: c,
                arm: name.clone(),
                kind: "close",
                object: Some(id),
                skill: gw,
            });
            match r {
                Some(r) => {
                    let rw = window(&tcp, r, opts.near_m);
                    events.push(Event {
                        frame: r,
                        arm: name.clone(),
                        kind: "open",
                        object: Some(id),
                        skill: rw,
                    });
                    let touching: BTreeSet<u32> = (0..nobj)
                        .filter(|q| *q != o)
                        .filter(|q| {
                            touches(
                                objects,
                                o,
                                *q,
                                &world_from_obj[o][r],
                                &world_from_obj[*q][r],
                                opts.contact_m,
                            ) && lowest_z(objects, o, &world_from_obj[o][r])
                                >= lowest_z(objects, *q, &world_from_obj[*q][r]) + ABOVE_M
                                || inside(
                                    objects,
                                    o,
                                    *q,
                                    &world_from_obj[o][r],
                                    &world_from_obj[*q][r],
                                    opts.contact_m,
                                )
                        })
                        .map(|q| objects[q].id)
                        .collect();
                    if rw.0 <= gw.1 + 1 {
                        // taken and let go without leaving: one skill on the object
                        let mut target = touching;
                        target.insert(id);
                        skills.push(Skill {
                            first: gw.0,
                            last: rw.1,
                            at: Some((c, r)),
                            target,
                            hands: hands(None),
                        });
                    } else {
                        skills.push(Skill {
                            first: gw.0,
                            last: gw.1,
                            at: Some((c, c)),
                            target: [id].into(),
                            hands: hands(None),
                        });
                        skills.push(Skill {
                            first: rw.0,
                            last: rw.1,
                            at: Some((r, r)),
                            target: touching,
                            hands: hands(Some(id)),
                        });
                    }
                }
                None => {
                    // held to the end: the grasp ends where the object starts to move
                    let gw = (gw.0, gw.1.min(first_moved.saturating_sub(1)).max(c));
                    skills.push(Skill {
                        first: gw.0,
                        last: gw.1,
                        at: Some((c, c)),
                        target: [id].into(),
                        hands: hands(None),
                    });
                    if gw.1 + 1 < n {
                        skills.push(Skill {
                            first: gw.1 + 1,
                            last: n - 1,
                            at: None,
                            target: BTreeSet::new(),
                            hands: hands(Some(id)),
                        });
                    }
                }
            }
        }
        // two of this arm's skills that leave no motion between them (the
        // next object lies within twice the radius): both radii halve on
        // the sides that face each other
        let mine = &mut skills[arm_start..];
        mine.sort_by_key(|s| (s.first, s.last));
        for i in 1..mine.len() {
            let (a, b) = mine.split_at_mut(i);
            let (a, b) = (&mut a[i - 1], &mut b[0]);
            if let (Some(x), Some(y)) = (a.at, b.at)
                && b.first <= a.last + MIN_MOTION
                && x.1 < y.0
            {
                a.last = window(&tcp, x.1, opts.near_m * 0.5).1.min(a.last);
                b.first = window(&tcp, y.0, opts.near_m * 0.5).0.max(b.first);
            }
        }
        // an open with nothing closed before it (the demo starts holding) is not a skill of its own
    }
    events.sort_by_key(|e| e.frame);
    skills.sort_by_key(|s| (s.first, s.last));
    // merge skills whose frames meet (one arm's, or both arms' at once)
    let mut merged: Vec<Skill> = Vec::new();
    for s in skills {
        match merged.last_mut() {
            Some(m) if s.first <= m.last => {
                m.last = m.last.max(s.last);
                m.target.extend(s.target);
                for (a, b) in m.hands.iter_mut().zip(s.hands) {
                    a.extend(b);
                }
            }
            _ => merged.push(s),
        }
    }
    // an object both targeted and in a hand is in the hand
    for m in &mut merged {
        for h in &m.hands {
            for id in h {
                m.target.remove(id);
            }
        }
    }
    let mut segments: Vec<Segment> = Vec::new();
    let mut next = 0;
    let two = arms.len() > 1;
    for m in &merged {
        if m.first > next {
            segments.push(Segment {
                frame: m.first - 1,
                kind: SegmentKind::Motion,
                target: vec![],
                hand: vec![],
                left_hand: vec![],
                right_hand: vec![],
            });
        }
        let hand_of = |name: &str| -> Vec<u32> {
            arms.iter()
                .position(|a| a == name)
                .map(|k| m.hands[k].iter().copied().collect())
                .unwrap_or_default()
        };
        segments.push(Segment {
            frame: m.last,
            kind: SegmentKind::Skill,
            target: m.target.iter().copied().collect(),
            hand: if two {
                vec![]
            } else {
                m.hands[0].iter().copied().collect()
            },
            left_hand: if two { hand_of("left") } else { vec![] },
            right_hand: if two { hand_of("right") } else { vec![] },
        });
        next = m.last + 1;
    }
    if next < n {
        segments.push(Segment {
            frame: n - 1,
            kind: SegmentKind::Motion,
            target: vec![],
            hand: vec![],
            left_hand: vec![],
            right_hand: vec![],
        });
    }
    // a motion of fewer than MIN_MOTION frames (a retreat that left the
    // skill's radius, a pause between two skills) is part of the skill before it
    let mut k = 0;
    while k < segments.len() {
        let first = if k == 0 { 0 } else { segments[k - 1].frame + 1 };
        let short =
            segments[k].kind == SegmentKind::Motion && segments[k].frame + 1 - first < MIN_MOTION;
        if short && segments.len() > 1 {
            let last = segments[k].frame;
            segments.remove(k);
            if k > 0 {
                segments[k - 1].frame = last;
            }
            continue;
        }
        k += 1;
    }
    let annotation = Annotation {
        masks: objects
            .iter()
            .map(|o| (o.id, format!("masks/{}.png", o.id)))
            .collect(),
        arms,
        annotations: segments,
    };
    Ok(Proposal { annotation, events })
}

/// A released object is on (or in, or hung from) one it touches only when
/// its lowest point is this much above that one's (metres): two objects
/// side by side on the table touch, but neither is the other's target.
pub const ABOVE_M: f64 = 0.004;

/// Object `o`'s template points placed at `world_from_o` (world frame, metres).
fn placed(objects: &[ObjectTrack], o: usize, world_from_o: &Isometry3<f64>) -> Vec<Vec3> {
    let m = world_from_o.to_homogeneous().cast::<f32>();
    objects[o]
        .template
        .xyz
        .iter()
        .map(|p| {
            let q = m.transform_point(&Point3::new(p.x, p.y, p.z));
            Vec3::new(q.x, q.y, q.z)
        })
        .collect()
}

/// Whether object `a` at `world_from_a` was let go in `b` at
/// `world_from_b` (a pot, a box): `a`'s centroid inside `b`'s world-axis
/// bounding box in x and y, its lowest point at least [`ABOVE_M`] above
/// `b`'s and at most `d` above `b`'s top.
fn inside(
    objects: &[ObjectTrack],
    a: usize,
    b: usize,
    world_from_a: &Isometry3<f64>,
    world_from_b: &Isometry3<f64>,
    d: f64,
) -> bool {
    let pa = PointCloud::from_xyz(placed(objects, a, world_from_a));
    let pb = PointCloud::from_xyz(placed(objects, b, world_from_b));
    let (Some(c), Some((alo, _)), Some((lo, hi))) = (pa.centroid(), pa.bounds(), pb.bounds())
    else {
        return false;
    };
    let d = d as f32;
    (lo.x..=hi.x).contains(&c.x)
        && (lo.y..=hi.y).contains(&c.y)
        && alo.z >= lo.z + ABOVE_M as f32
        && alo.z <= hi.z + d
}

/// The lowest world z of object `o`'s template at `world_from_o` (metres).
fn lowest_z(objects: &[ObjectTrack], o: usize, world_from_o: &Isometry3<f64>) -> f64 {
    placed(objects, o, world_from_o)
        .iter()
        .map(|p| p.z as f64)
        .fold(f64::INFINITY, f64::min)
}

/// Whether object `a`'s template at `world_from_a` comes within `d` of
/// object `b`'s at `world_from_b` (`a`'s points subsampled to about 2000).
fn touches(
    objects: &[ObjectTrack],
    a: usize,
    b: usize,
    world_from_a: &Isometry3<f64>,
    world_from_b: &Isometry3<f64>,
    d: f64,
) -> bool {
    let pa = placed(objects, a, world_from_a);
    let Ok(nn) = crate::geom::NearestNeighbors::build(&placed(objects, b, world_from_b)) else {
        return false;
    };
    let step = (pa.len() / 2000).max(1);
    pa.iter()
        .step_by(step)
        .any(|p| (nn.nearest(*p).1 as f64) <= d)
}

#[cfg(test)]
mod tests {
    use nalgebra::{Translation3, Vector3};

    use super::*;
    use crate::geom::PointCloud;
    use crate::source::ArmFrame;

    /// Points on the surface of a box `sx × sy × sz` with its base centred
    /// on the origin, about 2.5 mm apart.
    fn box_template(sx: f32, sy: f32, sz: f32) -> PointCloud {
        let mut pts = Vec::new();
        let n = |l: f32| ((l / 0.0025).ceil() as usize).max(1);
        let (nx, ny, nz) = (n(sx), n(sy), n(sz));
        for i in 0..=nx {
            for j in 0..=ny {
                for k in 0..=nz {
                    let on = i == 0 || i == nx || j == 0 || j == ny || k == 0 || k == nz;
                    if on {
                        pts.push(Vec3::new(
                            sx * (i as f32 / nx as f32 - 0.5),
                            sy * (j as f32 / ny as f32 - 0.5),
                            sz * k as f32 / nz as f32,
                        ));
                    }
                }
            }
        }
        PointCloud::from_xyz(pts)
    }

    /// A tool path: from the first waypoint, each next one reached over its
    /// number of frames (linear in position and width).
    fn path(way: &[([f64; 3], f64, usize)]) -> (Vec<Vector3<f64>>, Vec<f64>) {
        let mut tcp = vec![Vector3::from(way[0].0)];
        let mut w = vec![way[0].1];
        for pair in way.windows(2) {
            let (a, b) = (Vector3::from(pair[0].0), Vector3::from(pair[1].0));
            for s in 1..=pair[1].2 {
                let t = s as f64 / pair[1].2 as f64;
                tcp.push(a + (b - a) * t);
                w.push(pair[0].1 + (pair[1].1 - pair[0].1) * t);
            }
        }
        (tcp, w)
    }

    /// An arm's name, tool path and widths.
    type ArmPath<'a> = (&'a str, &'a [Vector3<f64>], &'a [f64]);

    /// Frames of one arm per tool path (the world is the camera's frame).
    fn frames(arms: &[ArmPath]) -> Vec<Frame> {
        (0..arms[0].1.len())
            .map(|f| Frame {
                depth_mm: vec![],
                colour: vec![],
                world_from_cam: Isometry3::identity(),
                arms: arms
                    .iter()
                    .map(|(name, tcp, w)| ArmFrame {
                        name: name.to_string(),
                        joints: vec![0.0; 6],
                        gripper_width: w[f],
                        base_from_ee: Isometry3::from_parts(
                            Translation3::from(tcp[f]),
                            Default::default(),
                        ),
                        world_from_base: Isometry3::identity(),
                        action_base_from_ee: Isometry3::identity(),
                        action_gripper_width: w[f],
                    })
                    .collect(),
            })
            .collect()
    }

    /// An object resting at `at` except while held: between each
    /// `(close, open)` frame pair it keeps its offset to `tcp`.
    fn track(
        id: u32,
        template: PointCloud,
        at: [f64; 3],
        tcp: &[Vector3<f64>],
        held: &[(usize, usize)],
    ) -> ObjectTrack {
        let mut p = Vector3::from(at);
        let mut poses = Vec::new();
        for f in 0..tcp.len() {
            if let Some((c, _)) = held.iter().find(|(c, r)| f > *c && f <= *r) {
                let off = Vector3::from(at) - tcp[*c];
                p = tcp[f] + off;
                let _ = off;
            }
            poses.push(Isometry3::from_parts(
                Translation3::from(p),
                Default::default(),
            ));
        }
        ObjectTrack {
            id,
            template,
            mask: vec![],
            cam_from_obj: poses,
        }
    }

    /// The contiguous frames around `e` whose tool centre is within `d` of
    /// `tcp[e]`, found by marking every frame (not by walking out from `e`).
    fn within(tcp: &[Vector3<f64>], e: usize, d: f64) -> (usize, usize) {
        let near: Vec<bool> = tcp.iter().map(|p| (p - tcp[e]).norm() <= d).collect();
        let first = (0..=e).rev().take_while(|f| near[*f]).last().unwrap_or(e);
        let last = (e..tcp.len()).take_while(|f| near[*f]).last().unwrap_or(e);
        (first, last)
    }

    fn kinds(a: &Annotation) -> Vec<(SegmentKind, Vec<u32>, Vec<u32>, usize)> {
        a.annotations
            .iter()
            .map(|s| (s.kind, s.target.clone(), s.in_hand().collect(), s.frame))
            .collect()
    }

    use SegmentKind::{Motion, Skill};

    /// Pick the 4 cm cube (object 1) at the origin, place it on the 1 cm
    /// slab (object 2) 30 cm away, go home.
    fn pick_and_place() -> (Vec<Vector3<f64>>, Vec<f64>, Vec<ObjectTrack>, usize, usize) {
        let (tcp, w) = path(&[
            ([0.0, 0.0, 0.40], 0.08, 0),
            ([0.0, 0.0, 0.15], 0.08, 10),
            ([0.0, 0.0, 0.04], 0.08, 5),
            ([0.0, 0.0, 0.04], 0.04, 3), // closes over frames 16..18
            ([0.0, 0.0, 0.20], 0.04, 6),
            ([0.3, 0.0, 0.20], 0.04, 10),
            ([0.3, 0.0, 0.051], 0.04, 6), // the cube's base 1 mm over the slab's top
            ([0.3, 0.0, 0.051], 0.08, 3), // opens over frames 41..43
            ([0.3, 0.0, 0.20], 0.08, 6),
            ([0.3, 0.3, 0.40], 0.08, 10),
        ]);
        let (close, open) = (18, 40);
        let objs = vec![
            track(
                1,
                box_template(0.04, 0.04, 0.04),
                [0.0, 0.0, 0.0],
                &tcp,
                &[(close, open)],
            ),
            track(
                2,
                box_template(0.10, 0.10, 0.01),
                [0.3, 0.0, 0.0],
                &tcp,
                &[],
            ),
        ];
        (tcp, w, objs, close, open)
    }

    #[test]
    fn a_pick_and_place_is_a_grasp_skill_and_a_place_skill_with_motions_around() {
        let (tcp, w, objs, close, open) = pick_and_place();
        let p = propose_from(&frames(&[("arm", &tcp, &w)]), &objs, &Default::default()).unwrap();
        let g = within(&tcp, close, 0.10);
        let r = within(&tcp, open, 0.10);
        // independent of the code's walk, by the geometry above: the descent
        // reaches 10 cm above the cube at frame 11 (12.8 cm high), the lift
        // leaves it after 21 (12 cm); the place is 36 (15.03 cm) .. 47 (15.03 cm)
        assert_eq!((g, r), ((11, 21), (36, 47)));
        assert_eq!(
            kinds(&p.annotation),
            vec![
                (Motion, vec![], vec![], g.0 - 1),
                (Skill, vec![1], vec![], g.1),
                (Motion, vec![], vec![], r.0 - 1),
                (Skill, vec![2], vec![1], r.1),
                (Motion, vec![], vec![], tcp.len() - 1),
            ]
        );
        let ev: Vec<(usize, &str, Option<u32>)> = p
            .events
            .iter()
            .map(|e| (e.frame, e.kind, e.object))
            .collect();
        assert_eq!(ev, [(close, "close", Some(1)), (open, "open", Some(1))]);
        assert_eq!(p.annotation.arms, ["arm"]);
        assert_eq!(
            p.annotation.masks.get(&2).map(String::as_str),
            Some("masks/2.png")
        );
        p.annotation.validate(tcp.len()).unwrap();
        // a wider radius takes in more frames on both sides
        let opts = ProposeOptions {
            near_m: 0.13,
            ..Default::default()
        };
        let q = propose_from(&frames(&[("arm", &tcp, &w)]), &objs, &opts).unwrap();
        assert_eq!(
            q.annotation.annotations[1].frame,
            within(&tcp, close, 0.13).1
        );
        assert_eq!(
            q.annotation.annotations[0].frame + 1,
            within(&tcp, close, 0.13).0
        );
    }

    #[test]
    fn the_widths_events_need_a_real_change_and_two_closing_runs_are_one_grasp() {
        assert_eq!(
            width_runs(&[0.08, 0.08, 0.06, 0.04, 0.04, 0.06, 0.08], 0.005),
            [(1, 3, -0.04), (4, 6, 0.04)]
        );
        // 3 mm in all is noise; steps of 0.5 mm or less are stillness
        assert!(width_runs(&[0.08, 0.079, 0.077, 0.077], 0.005).is_empty());
        assert!(
            width_runs(
                &[
                    0.08, 0.0796, 0.0792, 0.0788, 0.0784, 0.078, 0.0776, 0.0772, 0.0768, 0.0764,
                    0.076, 0.0756, 0.0752, 0.0748, 0.0744
                ],
                0.005
            )
            .is_empty()
        );
        // the last frame of a close, the first of an open
        assert_eq!(
            width_runs(&[0.0625, 0.046875, 0.046875], 0.005),
            [(0, 1, -0.015625)]
        );
        // the fingers close in two runs with a pause between (frames 16, 17)
        let (tcp, mut w, mut objs, close, _) = pick_and_place();
        w[17] = w[16];
        let runs = width_runs(&w, 0.005);
        assert_eq!(runs.iter().filter(|r| r.2 < 0.0).count(), 2, "{runs:?}");
        let closes = |objs: &[ObjectTrack]| -> Vec<(usize, Option<u32>)> {
            propose_from(&frames(&[("arm", &tcp, &w)]), objs, &Default::default())
                .unwrap()
                .events
                .iter()
                .filter(|e| e.kind == "close")
                .map(|e| (e.frame, e.object))
                .collect()
        };
        // the cube already keeps its place in the fingers after the first: one grasp, there
        assert_eq!(closes(&objs), [(16, Some(1))]);
        // the first run pushed it 1.5 cm before the second took it: one grasp, at the second
        objs[0].cam_from_obj[16].translation.x += 0.015;
        assert_eq!(closes(&objs), [(close, Some(1))]);
        let p = propose_from(&frames(&[("arm", &tcp, &w)]), &objs, &Default::default()).unwrap();
        assert_eq!(p.annotation.annotations.len(), 5);
    }

    #[test]
    fn an_object_held_to_the_end_is_lifted_in_a_skill_with_it_in_the_hand() {
        let (tcp, w) = path(&[
            ([0.0, 0.0, 0.30], 0.08, 0),
            ([0.0, 0.0, 0.04], 0.08, 10),
            ([0.0, 0.0, 0.04], 0.04, 3),
            ([0.0, 0.0, 0.10], 0.04, 5),
        ]);
        let objs = vec![track(
            1,
            box_template(0.04, 0.04, 0.04),
            [0.0; 3],
            &tcp,
            &[(13, 18)],
        )];
        let p = propose_from(&frames(&[("arm", &tcp, &w)]), &objs, &Default::default()).unwrap();
        // the close ends at frame 13; by frame 14 the cube has risen 1.2 cm (over moved_m):
        // the grasp ends at 13, the lift is 14..18
        assert!((tcp[14].z - 0.052).abs() < 1e-9);
        assert_eq!(
            kinds(&p.annotation),
            vec![
                (Motion, vec![], vec![], within(&tcp, 13, 0.10).0 - 1),
                (Skill, vec![1], vec![], 13),
                (Skill, vec![], vec![1], 18),
            ]
        );
    }

    #[test]
    fn turning_without_leaving_is_one_skill_on_the_object_and_what_it_stands_on() {
        // grasp a lid (object 2) on a jar (object 1), turn the wrist 90°, let go, leave
        let (tcp, w) = path(&[
            ([0.0, 0.0, 0.40], 0.08, 0),
            ([0.0, 0.0, 0.11], 0.08, 10),
            ([0.0, 0.0, 0.11], 0.04, 3),
            ([0.0, 0.0, 0.11], 0.04, 4),
            ([0.0, 0.0, 0.11], 0.08, 3),
            ([0.0, 0.0, 0.40], 0.08, 10),
        ]);
        let mut fr = frames(&[("arm", &tcp, &w)]);
        let turn = |f: usize| -> f64 {
            std::f64::consts::FRAC_PI_2 * ((f as f64 - 13.0) / 4.0).clamp(0.0, 1.0)
        };
        for (f, x) in fr.iter_mut().enumerate() {
            x.arms[0].base_from_ee.rotation =
                nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, turn(f));
        }
        let jar = track(1, box_template(0.08, 0.08, 0.08), [0.0; 3], &tcp, &[]);
        let mut lid = track(
            2,
            box_template(0.08, 0.08, 0.02),
            [0.0, 0.0, 0.08],
            &tcp,
            &[],
        );
        for (f, p) in lid.cam_from_obj.iter_mut().enumerate() {
            p.rotation = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, turn(f));
        }
        let p = propose_from(&fr, &[jar, lid], &Default::default()).unwrap();
        let s = &p.annotation.annotations;
        assert_eq!(s.len(), 3, "{s:?}");
        assert_eq!(
            (s[1].kind, s[1].target.clone(), s[1].hand.clone()),
            (Skill, vec![1, 2], vec![])
        );
        assert_eq!(
            p.events.iter().map(|e| e.object).collect::<Vec<_>>(),
            [Some(2), Some(2)]
        );
    }

    #[test]
    fn a_release_targets_what_the_object_rests_on_or_sits_in_not_what_it_stands_beside() {
        let (tcp, w, mut objs, _, open) = pick_and_place();
        // the slab moved 7 cm aside: the cube lands on the table beside it, touching its edge
        objs[1] = track(
            2,
            box_template(0.10, 0.10, 0.01),
            [0.37, 0.0, 0.0],
            &tcp,
            &[],
        );
        let mut low = tcp.clone();
        for p in &mut low[35..] {
            p.z -= 0.01;
        }
        objs[0] = track(
            1,
            box_template(0.04, 0.04, 0.04),
            [0.0, 0.0, -0.01],
            &low,
            &[(18, open)],
        );
        let p = propose_from(&frames(&[("arm", &low, &w)]), &objs, &Default::default()).unwrap();
        assert_eq!(p.annotation.annotations[3].target, Vec::<u32>::new());
        assert_eq!(p.annotation.annotations[3].hand, [1]);
        // dropped into a pot from 3 cm above its rim: inside, not touching
        let pot = track(
            2,
            box_template(0.20, 0.20, 0.05),
            [0.3, 0.0, 0.0],
            &tcp,
            &[],
        );
        let mut hi = tcp.clone();
        for p in &mut hi[35..] {
            p.z += 0.01;
        }
        let cube = track(
            1,
            box_template(0.04, 0.04, 0.04),
            [0.0; 3],
            &hi,
            &[(18, open)],
        );
        let mut pot_hollow = pot.clone();
        pot_hollow
            .template
            .xyz
            .retain(|p| p.z < 0.001 || p.x.abs() > 0.099 || p.y.abs() > 0.099);
        let p = propose_from(
            &frames(&[("arm", &hi, &w)]),
            &[cube, pot_hollow],
            &Default::default(),
        )
        .unwrap();
        assert_eq!(p.annotation.annotations[3].target, [2]);
    }

    #[test]
    fn two_arms_lifting_one_box_name_both_hands() {
        let left = path(&[
            ([0.0, 0.2, 0.3], 0.08, 0),
            ([0.0, 0.12, 0.05], 0.08, 10),
            ([0.0, 0.12, 0.05], 0.04, 3),
            ([0.0, 0.12, 0.15], 0.04, 5),
        ]);
        let right = path(&[
            ([0.0, -0.2, 0.3], 0.08, 0),
            ([0.0, -0.12, 0.05], 0.08, 10),
            ([0.0, -0.12, 0.05], 0.04, 3),
            ([0.0, -0.12, 0.15], 0.04, 5),
        ]);
        let fr = frames(&[("left", &left.0, &left.1), ("right", &right.0, &right.1)]);
        let b = track(
            1,
            box_template(0.2, 0.2, 0.1),
            [0.0; 3],
            &left.0,
            &[(13, 18)],
        );
        let p = propose_from(&fr, &[b], &Default::default()).unwrap();
        let s = p.annotation.annotations.last().unwrap();
        assert_eq!(
            (s.left_hand.clone(), s.right_hand.clone(), s.hand.clone()),
            (vec![1], vec![1], vec![])
        );
        assert_eq!(p.annotation.arms, ["left", "right"]);
        p.annotation.validate(fr.len()).unwrap();
    }

    /// A 20 cm box grasped at frame 5 (its window reaching frame 0) and
    /// turned with the gripper by `deg` over frames 6..=10 about `axis`
    /// through the point `through` (world): whether it counts as held.
    fn held_when_turned(deg: f64, axis: Vector3<f64>, through: Vector3<f64>) -> bool {
        let n = 14;
        let w: Vec<f64> = (0..n)
            .map(|f| {
                if f < 3 {
                    0.08
                } else if f < 5 {
                    0.06
                } else {
                    0.04
                }
            })
            .collect();
        let turn = |f: usize| -> Isometry3<f64> {
            let a = deg.to_radians() * ((f as f64 - 5.0) / 5.0).clamp(0.0, 1.0);
            let r =
                nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), a);
            Translation3::from(through) * r * Translation3::from(-through)
        };
        let ee0 = Isometry3::translation(0.0, 0.0, 0.25);
        let tcp: Vec<Vector3<f64>> = (0..n).map(|f| (turn(f) * ee0).translation.vector).collect();
        let mut fr = frames(&[("arm", &tcp, &w)]);
        for (f, x) in fr.iter_mut().enumerate() {
            x.arms[0].base_from_ee = turn(f) * ee0;
        }
        let obj = ObjectTrack {
            id: 1,
            template: box_template(0.2, 0.2, 0.2),
            mask: vec![],
            cam_from_obj: (0..n).map(turn).collect(),
        };
        let p = propose_from(&fr, &[obj], &Default::default()).unwrap();
        assert_eq!(
            p.annotation.annotations[0].kind, Skill,
            "the grasp's window reaches frame 0"
        );
        p.events
            .iter()
            .any(|e| e.kind == "close" && e.object == Some(1))
    }

    #[test]
    fn what_moves_is_measured_at_the_far_corner_whichever_it_is() {
        // the box spans x, y in ±0.1, z in 0..0.2. Turned about one of its
        // edges, the opposite edge moves most: 2.5° moves it 0.2828 m × 0.0436
        // = 1.23 cm (held), 2° 0.99 cm (not: under moved_m); the nearer
        // corners move 0.87 cm or less at 2.5°
        let z = Vector3::z();
        for (x, y) in [(0.1, 0.1), (0.1, -0.1), (-0.1, 0.1), (-0.1, -0.1)] {
            let at = Vector3::new(x, y, 0.0);
            assert!(
                held_when_turned(2.5, z, at),
                "about the vertical edge at {x}, {y}"
            );
            assert!(
                !held_when_turned(2.0, z, at),
                "2° about the vertical edge at {x}, {y}"
            );
        }
        // tilted about a horizontal edge along y, top or bottom, either side
        for (x, zz) in [(0.1, 0.2), (-0.1, 0.2), (0.1, 0.0), (-0.1, 0.0)] {
            let at = Vector3::new(x, 0.0, zz);
            assert!(
                held_when_turned(2.5, Vector3::y(), at),
                "about the edge at x {x}, z {zz}"
            );
            assert!(
                !held_when_turned(2.0, Vector3::y(), at),
                "2° about the edge at x {x}, z {zz}"
            );
        }
    }

    #[test]
    fn a_squeeze_that_opens_at_once_holds_nothing_and_closing_on_the_way_down_still_grasps() {
        // the fingers close over frames 13..15 and open from 15: then the open
        // tool pushes the cube 5 cm sideways: not carried
        let (tcp, w) = path(&[
            ([0.0, 0.0, 0.30], 0.08, 0),
            ([0.0, 0.0, 0.04], 0.08, 12),
            ([0.0, 0.0, 0.04], 0.04, 3),
            ([0.0, 0.0, 0.04], 0.08, 3),
            ([0.05, 0.0, 0.04], 0.08, 5),
        ]);
        assert_eq!(width_runs(&w, 0.005), [(12, 15, -0.04), (15, 18, 0.04)]);
        let cube = track(
            1,
            box_template(0.04, 0.04, 0.04),
            [0.0; 3],
            &tcp,
            &[(18, tcp.len() - 1)],
        );
        let p = propose_from(&frames(&[("arm", &tcp, &w)]), &[cube], &Default::default()).unwrap();
        let closes: Vec<_> = p
            .events
            .iter()
            .filter(|e| e.kind == "close")
            .map(|e| e.object)
            .collect();
        assert_eq!(closes, [None]);
        // the fingers close while the tool still descends 2 cm a frame: the
        // cube is held from the frame the close ends, not before
        let (tcp, w) = path(&[
            ([0.0, 0.0, 0.30], 0.08, 0),
            ([0.0, 0.0, 0.10], 0.08, 10),
            ([0.0, 0.0, 0.04], 0.04, 3),
            ([0.0, 0.0, 0.20], 0.04, 6),
        ]);
        let cube = track(
            1,
            box_template(0.04, 0.04, 0.04),
            [0.0; 3],
            &tcp,
            &[(13, tcp.len() - 1)],
        );
        let p = propose_from(&frames(&[("arm", &tcp, &w)]), &[cube], &Default::default()).unwrap();
        let closes: Vec<_> = p
            .events
            .iter()
            .filter(|e| e.kind == "close")
            .map(|e| (e.frame, e.object))
            .collect();
        assert_eq!(closes, [(13, Some(1))]);
    }

    #[test]
    fn a_recording_without_frames_arms_or_matching_poses_is_an_error() {
        assert!(
            propose_from(&[], &[], &Default::default())
                .unwrap_err()
                .contains("no frames")
        );
        let (tcp, w, mut objs, _, _) = pick_and_place();
        let mut fr = frames(&[("arm", &tcp, &w)]);
        objs[1].cam_from_obj.pop();
        let e = propose_from(&fr, &objs, &Default::default()).unwrap_err();
        assert!(
            e.contains("object 2") && e.contains("59 poses for 60 frames"),
            "{e}"
        );
        for f in &mut fr {
            f.arms.clear();
        }
        assert!(
            propose_from(&fr, &[], &Default::default())
                .unwrap_err()
                .contains("no arm")
        );
    }
}
