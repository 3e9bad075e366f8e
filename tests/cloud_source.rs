//! Cloud sources (DP3/DemoGen zarrs): import, generation with the
//! group-wise backtracking and the camera-aware processing on clouds,
//! and the visibility measure, on a scene this test builds itself.
//!
//! The scene (base frame, metres), seen by DemoGen's camera (built-in
//! `mug` task file: about 1.2 m in front of the base, 0.38 m up, looking
//! back at the table):
//! - object 1, a 6 x 6 cm square of 8 x 8 points facing the camera at
//!   x = 0.45, y = 0.15, z 0.10..0.16 (points 0..64);
//! - object 2, a 14 x 14 cm square of 16 x 16 points at x = 0.45,
//!   y = -0.15, z 0.08..0.22 (points 64..320);
//! - the robot, two 4 x 4 cm squares of 8 x 8 points at the end effector.
//!
//! Motion 0-9 to object 1, skill 10-19 grasps it (gripper -1 -> 1),
//! motion 20-29 carries it to object 2, skill 30-end places it. Two
//! episodes, 40 and 43 frames.

use std::path::{Path, PathBuf};
use std::process::Command;

use r2rgen::augment::cloud::{
    CloudGenerator, CloudOptions, CloudRejection, CloudSpec, measure_visibility,
};
use r2rgen::dataset::zarr::{Codec, DatasetReader, EpisodeRows, ZarrWriter};
use r2rgen::source::SegmentKind;
use r2rgen::source::cloud::{
    CloudCamera, CloudObject, CloudSegment, CloudSource, CloudTask, import_demogen,
};

const N: usize = 64 + 256 + 128;
const D: usize = 7;

/// A scratch directory, removed when the test ends (passing or failing).
struct Scratch(tempfile::TempDir);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        self.0.path()
    }
}

fn tmp(name: &str) -> Scratch {
    Scratch(
        tempfile::Builder::new()
            .prefix(&format!("r2rgen-cloud-{name}-"))
            .tempdir()
            .unwrap(),
    )
}

/// A square of k x k points facing +x (the camera), centre `c`, side `a`.
fn square(c: [f32; 3], a: f32, k: usize, rgb: [f32; 3], out: &mut Vec<f32>) {
    for i in 0..k {
        for j in 0..k {
            let y = c[1] - a / 2.0 + a * i as f32 / (k - 1) as f32;
            let z = c[2] - a / 2.0 + a * j as f32 / (k - 1) as f32;
            out.extend_from_slice(&[c[0], y, z, rgb[0], rgb[1], rgb[2]]);
        }
    }
}

const OBJ1: [f32; 3] = [0.45, 0.15, 0.13];
const OBJ2: [f32; 3] = [0.45, -0.15, 0.15];
const HOME: [f32; 3] = [0.5, 0.0, 0.30];

/// The end effector of episode `e` at frame `t` of `frames`, and whether object 1 is held.
fn ee(t: usize, frames: usize) -> ([f32; 3], bool) {
    let lerp = |a: [f32; 3], b: [f32; 3], s: f32| {
        [
            a[0] + (b[0] - a[0]) * s,
            a[1] + (b[1] - a[1]) * s,
            a[2] + (b[2] - a[2]) * s,
        ]
    };
    let above1 = [OBJ1[0] + 0.02, OBJ1[1], OBJ1[2] + 0.12];
    let at1 = [OBJ1[0] + 0.02, OBJ1[1], OBJ1[2] + 0.04];
    let above2 = [OBJ2[0] + 0.02, OBJ2[1], OBJ2[2] + 0.15];
    let at2 = [OBJ2[0] + 0.02, OBJ2[1], OBJ2[2] + 0.10];
    match t {
        // decelerating: the motion's first step (0 -> 1, 2.1 cm) is its fastest,
        // faster than the steps into and within the grasp (1.6 cm)
        0..=9 => (lerp(HOME, above1, ((t + 1) as f32 / 10.0).sqrt()), false),
        10..=19 => {
            let s = (t - 9) as f32 / 5.0;
            (
                if s <= 1.0 {
                    lerp(above1, at1, s)
                } else {
                    lerp(at1, above1, s - 1.0)
                },
                t >= 14,
            )
        }
        20..=29 => (lerp(above1, above2, (t - 19) as f32 / 10.0), true),
        _ => {
            // the step into the place (4 cm) is faster than the motion's (3 cm)
            let s = 0.8 + 0.2 * ((t - 30) as f32 / 4.0).min(1.0);
            (lerp(above2, at2, s), t < frames - 3)
        }
    }
}

/// Episode rows: points, state, action.
fn episode(frames: usize, jitter: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (mut pts, mut st, mut ac) = (Vec::new(), Vec::new(), Vec::new());
    let mut prev = [HOME[0], HOME[1], HOME[2], 0.0, 0.0, 0.0];
    for t in 0..frames {
        let (p, held) = ee(t, frames);
        let p = [p[0] + jitter, p[1], p[2]];
        let before = pts.len();
        // object 1 rests in its place until grasped, then hangs under the gripper
        let o1 = if t >= 20 || (held && t >= 15) {
            [p[0] - 0.02, p[1], p[2] - 0.04]
        } else {
            OBJ1
        };
        square(o1, 0.06, 8, [200.0, 60.0, 60.0], &mut pts);
        square(OBJ2, 0.14, 16, [60.0, 60.0, 200.0], &mut pts);
        square(
            [p[0], p[1] - 0.025, p[2] + 0.03],
            0.04,
            8,
            [180.0, 180.0, 180.0],
            &mut pts,
        );
        square(
            [p[0], p[1] + 0.025, p[2] + 0.03],
            0.04,
            8,
            [90.0, 90.0, 90.0],
            &mut pts,
        );
        assert_eq!(pts.len() - before, N * 6);
        let r = [0.01 * t as f32, -0.5 + 0.02 * t as f32, 0.003 * t as f32];
        let g = if held { 1.0 } else { -1.0 };
        let s = [p[0], p[1], p[2], r[0], r[1], r[2], g];
        st.extend_from_slice(&s);
        let mut a: Vec<f32> = (0..6).map(|c| s[c] - prev[c]).collect();
        a.push(g);
        ac.extend_from_slice(&a);
        prev = [s[0], s[1], s[2], s[3], s[4], s[5]];
    }
    (pts, st, ac)
}

fn task() -> CloudTask {
    let camera = CloudTask::load("mug").unwrap().camera;
    let bx = |c: [f32; 3], a: f32| {
        let h = f64::from(a / 2.0) + 0.01;
        [
            [f64::from(c[0]) - 0.01, f64::from(c[1]) - h, 0.0],
            [
                f64::from(c[0]) + 0.01,
                f64::from(c[1]) + h,
                f64::from(c[2]) + h,
            ],
        ]
    };
    CloudTask {
        task: "synthetic".into(),
        camera,
        objects: vec![
            CloudObject {
                id: 1,
                name: "small".into(),
                range: [[-0.1, -0.05], [0.1, 0.05]],
                boxes: vec![bx(OBJ1, 0.06); 2],
            },
            CloudObject {
                id: 2,
                name: "large".into(),
                range: [[-0.05, -0.05], [0.05, 0.05]],
                boxes: vec![bx(OBJ2, 0.14); 2],
            },
        ],
        segments: vec![
            CloudSegment {
                kind: SegmentKind::Motion,
                first: 0,
                target: vec![],
                hand: vec![],
            },
            CloudSegment {
                kind: SegmentKind::Skill,
                first: 10,
                target: vec![1],
                hand: vec![],
            },
            CloudSegment {
                kind: SegmentKind::Motion,
                first: 20,
                target: vec![],
                hand: vec![],
            },
            CloudSegment {
                kind: SegmentKind::Skill,
                first: 30,
                target: vec![2],
                hand: vec![1],
            },
        ],
        imported: None,
    }
}

/// Writes the two-episode source zarr (DP3 layout) at `dir`.
fn write_zarr(dir: &Path) {
    let mut w = ZarrWriter::create(dir, N, D, Codec::default(), false).unwrap();
    for (frames, jitter) in [(40, 0.0), (43, 0.004)] {
        let (p, s, a) = episode(frames, jitter);
        w.push_episode(frames, &p, &s, &a).unwrap();
    }
    w.finish(&[]).unwrap();
}

fn imported(name: &str) -> (Scratch, CloudSource) {
    let d = tmp(name);
    write_zarr(&d.join("src.zarr"));
    let task = task();
    std::fs::write(d.join("task.toml"), toml::to_string(&task).unwrap()).unwrap();
    import_demogen(&d.join("src.zarr"), &task, &d.join("cloud"), false).unwrap();
    let src = CloudSource::read(&d.join("cloud")).unwrap();
    (d, src)
}

fn row(v: &[f32], t: usize, w: usize) -> &[f32] {
    &v[t * w..(t + 1) * w]
}

#[test]
fn import_keeps_every_value_of_every_frame() {
    let (d, src) = imported("roundtrip");
    assert_eq!(src.episodes.len(), 2);
    assert_eq!(src.points_per_frame, N);
    for (e, (frames, jitter)) in [(40, 0.0), (43, 0.004)].into_iter().enumerate() {
        let (p, s, a) = episode(frames, jitter);
        let ep = &src.episodes[e];
        assert_eq!(ep.frames, frames);
        assert_eq!(ep.points, p, "episode {e} points");
        assert_eq!(ep.state, s, "episode {e} state");
        assert_eq!(ep.action, a, "episode {e} action");
    }
    let text = std::fs::read_to_string(d.join("cloud/cloud_source.toml")).unwrap();
    let back: CloudTask = toml::from_str(&text).unwrap();
    let o = back.imported.expect("provenance");
    assert_eq!((o.episodes, o.frames), (2, 83));
    assert!(o.action_residual < 1e-6, "{}", o.action_residual);
    // an existing source is left alone without replace
    let again = import_demogen(&d.join("src.zarr"), &task(), &d.join("cloud"), false).unwrap_err();
    assert!(again.to_string().contains("exists"), "{again}");
    import_demogen(&d.join("src.zarr"), &task(), &d.join("cloud"), true).unwrap();
}

#[test]
fn import_refuses_what_does_not_fit_naming_the_field_and_frame() {
    let d = tmp("refuse");
    write_zarr(&d.join("src.zarr"));
    let out = d.join("cloud");
    let err = |t: &CloudTask, z: &Path| import_demogen(z, t, &out, false).unwrap_err().to_string();
    // boxes for three episodes, the zarr has two
    let mut t = task();
    for o in &mut t.objects {
        o.boxes.push(o.boxes[0]);
    }
    let e = err(&t, &d.join("src.zarr"));
    assert!(
        e.contains("meta/episode_ends") && e.contains("2 episodes"),
        "{e}"
    );
    // a segment past the end of an episode
    let mut t = task();
    t.segments[3].first = 41;
    let e = err(&t, &d.join("src.zarr"));
    assert!(
        e.contains("segment[3] starts at frame 41, but episode 0 has 40 frames"),
        "{e}"
    );
    // boxes that hold nothing of the first frame (another task's)
    let mut t = task();
    t.objects[1].boxes[1] = [[1.0, 1.0, 0.0], [1.1, 1.1, 0.1]];
    let e = err(&t, &d.join("src.zarr"));
    assert!(
        e.contains("episode 1: object 2 (large)'s box") && e.contains("frame 40"),
        "{e}"
    );
    // a missing path
    let e = err(&task(), &d.join("nope.zarr"));
    assert!(
        e.contains("nope.zarr") && e.contains("no such file or directory"),
        "{e}"
    );
    // a directory that is no zarr, a file
    std::fs::create_dir_all(d.join("empty.zarr")).unwrap();
    let e = err(&task(), &d.join("empty.zarr"));
    assert!(
        e.contains("empty.zarr") && e.contains("no data/ group"),
        "{e}"
    );
    std::fs::write(d.join("file.zarr"), "x").unwrap();
    let e = err(&task(), &d.join("file.zarr"));
    assert!(e.contains("file.zarr") && e.contains("is a file"), "{e}");
    // a NaN point in frame 45 (episode 1, frame 5)
    let bad = d.join("nan.zarr");
    let mut w = ZarrWriter::create(&bad, N, D, Codec::default(), false).unwrap();
    for (k, (frames, jitter)) in [(40, 0.0), (43, 0.004)].into_iter().enumerate() {
        let (mut p, s, a) = episode(frames, jitter);
        if k == 1 {
            p[5 * N * 6 + 7 * 6 + 1] = f32::NAN; // frame 5, point 7, y
        }
        w.push_episode(frames, &p, &s, &a).unwrap();
    }
    w.finish(&[]).unwrap();
    let e = err(&task(), &bad);
    assert!(
        e.contains("data/point_cloud") && e.contains("frame 45") && e.contains("point 7"),
        "{e}"
    );
    // six state columns
    let six = d.join("six.zarr");
    let mut w = ZarrWriter::create(&six, N, 6, Codec::default(), false).unwrap();
    let (p, s, a) = episode(40, 0.0);
    let cut = |v: &[f32]| {
        v.chunks(7)
            .flat_map(|r| r[..6].to_vec())
            .collect::<Vec<f32>>()
    };
    w.push_episode(40, &p, &cut(&s), &cut(&a)).unwrap();
    w.finish(&[]).unwrap();
    let mut t = task();
    for o in &mut t.objects {
        o.boxes.truncate(1);
    }
    let e = err(&t, &six);
    assert!(e.contains("data/state") && e.contains("6 columns"), "{e}");
    // a corrupt chunk
    let corrupt = d.join("corrupt.zarr");
    write_zarr(&corrupt);
    std::fs::write(corrupt.join("data/point_cloud/0.0.0"), b"not blosc").unwrap();
    let e = err(&task(), &corrupt);
    assert!(e.contains("point_cloud"), "{e}");
    // one flipped byte that still decodes: r2rgen's own zarr names it by its CRC-32
    let flipped = d.join("flipped.zarr");
    write_zarr(&flipped);
    let chunk = flipped.join("data/point_cloud/0.0.0");
    let mut b = std::fs::read(&chunk).unwrap();
    let k = b.len() / 2;
    b[k] ^= 0x01;
    std::fs::write(&chunk, b).unwrap();
    let e = err(&task(), &flipped);
    assert!(
        e.contains("flipped.zarr/data/point_cloud/0.0.0") && e.contains("CRC-32"),
        "{e}"
    );
    // a foreign zarr (no digests.json) with values a corrupted bit makes:
    // a fractional or negative colour, a gripper of 0.5
    let foreign = |name: &str, edit: &dyn Fn(&mut [f32], &mut [f32])| {
        let z = d.join(name);
        let mut w = ZarrWriter::create(&z, N, D, Codec::default(), false).unwrap();
        for (k, (frames, jitter)) in [(40, 0.0), (43, 0.004)].into_iter().enumerate() {
            let (mut p, mut s, a) = episode(frames, jitter);
            if k == 1 {
                edit(&mut p[6 * N * 6..7 * N * 6], &mut s[6 * D..7 * D]);
            }
            w.push_episode(frames, &p, &s, &a).unwrap();
        }
        w.finish(&[]).unwrap();
        std::fs::remove_file(z.join("digests.json")).unwrap();
        err(&task(), &z)
    };
    let e = foreign("fraction.zarr", &|p, _| p[3 * 6 + 4] = 60.000004);
    assert!(
        e.contains("frame 46") && e.contains("point 3's colour") && e.contains("whole"),
        "{e}"
    );
    let e = foreign("negative.zarr", &|p, _| p[9 * 6 + 5] = -200.0);
    assert!(
        e.contains("frame 46") && e.contains("point 9's colour"),
        "{e}"
    );
    let e = foreign("gripper.zarr", &|_, s| s[6] = 0.5);
    assert!(
        e.contains("data/state") && e.contains("frame 46") && e.contains("gripper column 0.5"),
        "{e}"
    );
    // a state value off by 1 cm where every other frame holds
    // state[t] = state[t-1] + action[t] to float rounding
    let e = foreign("relation.zarr", &|_, s| s[1] += 0.01);
    assert!(
        e.contains("data/state|action") && e.contains("frame 46") && e.contains("column 1"),
        "{e}"
    );
    assert!(!out.exists(), "nothing half-written");
    // task files: ids out of order, a box with min >= max
    let mut t = task();
    t.objects[1].id = 3;
    let e = CloudTask::parse(Path::new("t.toml"), &toml::to_string(&t).unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("t.toml") && e.contains("object[1] (large).id"),
        "{e}"
    );
    let mut t = task();
    t.objects[0].boxes[1][1][2] = -1.0;
    let e = CloudTask::parse(Path::new("t.toml"), &toml::to_string(&t).unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("object[0] (small).boxes[1]"), "{e}");
    // object 1 first in hand in segment[3], the skill before (its grasp) on object 2
    let mut t = task();
    t.segments[1].target = vec![2];
    let e = CloudTask::parse(Path::new("t.toml"), &toml::to_string(&t).unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("segment[1].target")
            && e.contains("object 1 (small)")
            && e.contains("segment[3]"),
        "{e}"
    );
    // held from the first skill on, there is no grasp to name
    let mut t = task();
    t.segments[1].hand = vec![2];
    CloudTask::parse(Path::new("t.toml"), &toml::to_string(&t).unwrap()).unwrap();
    let e = CloudTask::load("no-such-task").unwrap_err().to_string();
    assert!(e.contains("egg, sauce, flower, mug"), "{e}");
}

fn no_cap() -> CloudOptions {
    CloudOptions {
        cap: false,
        ..CloudOptions::default()
    }
}

/// The source's per-frame end-effector steps (metres), all episodes.
fn max_step(state: &[f32], frames: usize) -> f32 {
    (1..frames)
        .map(|t| {
            (0..3)
                .map(|c| (state[t * D + c] - state[(t - 1) * D + c]).powi(2))
                .sum::<f32>()
                .sqrt()
        })
        .fold(0.0, f32::max)
}

#[test]
fn groups_move_with_their_skill_and_the_arm_follows_the_correction() {
    let (_d, src) = imported("physics");
    let mut cg = CloudGenerator::new(&src, no_cap()).unwrap();
    let (s1, s2) = ([0.08, 0.04], [-0.05, 0.03]);
    let spec = CloudSpec {
        source: 1,
        index: 0,
        shift: vec![s1, s2],
    };
    let ep = cg.generate(&spec).unwrap();
    let s = &src.episodes[1];
    let near = |a: f32, b: f64| (f64::from(a) - b).abs() < 1e-6;
    // the skills keep their frames; the motions gain K = ceil(|dX| / v) frames
    let skill1: Vec<usize> = (0..ep.frames)
        .filter(|g| (10..=19).contains(&ep.source_frame[*g]))
        .collect();
    let skill2: Vec<usize> = (0..ep.frames)
        .filter(|g| ep.source_frame[*g] >= 30)
        .collect();
    assert_eq!(skill1.len(), 10);
    assert_eq!(skill2.len(), 13);
    assert!(ep.frames > 43, "re-timed motions add frames: {}", ep.frames);
    // every frame: the state relation, the rotation and gripper columns of its source frame
    for g in 0..ep.frames {
        let t = ep.source_frame[g];
        let (st, src_st) = (row(&ep.state, g, D), row(&s.state, t, D));
        assert_eq!(
            &st[2..],
            &src_st[2..],
            "frame {g}: z, rotation and gripper are the source's"
        );
        assert_eq!(
            row(&ep.action, g, D)[6],
            row(&s.action, t, D)[6],
            "frame {g}: gripper action"
        );
        if g > 0 {
            let p = row(&ep.state, g - 1, D);
            for c in 0..6 {
                assert_eq!(
                    row(&ep.action, g, D)[c],
                    st[c] - p[c],
                    "frame {g} column {c}: state[t] = state[t-1] + action[t]"
                );
            }
        }
    }
    assert_eq!(
        row(&ep.action, 0, D),
        row(&s.action, 0, D),
        "the first action is the source's"
    );
    assert_eq!(
        row(&ep.state, 0, D),
        row(&s.state, 0, D),
        "the robot starts where the source did"
    );
    // frame 0: object 1 rests at X1 and object 2 at X2, the robot unmoved
    let p0 = row(&ep.points, 0, N * 6);
    let q0 = row(&s.points, 0, N * 6);
    for i in 0..N {
        let (p, q) = (&p0[i * 6..i * 6 + 6], &q0[i * 6..i * 6 + 6]);
        let x = match i {
            0..64 => s1,
            64..320 => s2,
            _ => [0.0, 0.0],
        };
        assert!(
            near(p[0], f64::from(q[0]) + x[0]) && near(p[1], f64::from(q[1]) + x[1]),
            "frame 0 point {i}: {p:?} from {q:?}"
        );
        assert_eq!(&p[2..], &q[2..], "frame 0 point {i}: z and colour kept");
    }
    // skill 1: everything moved by X1 except the resting object 2 (X2)
    for &g in &skill1 {
        let t = ep.source_frame[g];
        let (p, q) = (row(&ep.points, g, N * 6), row(&s.points, t, N * 6));
        assert!(near(
            row(&ep.state, g, D)[0],
            f64::from(row(&s.state, t, D)[0]) + s1[0]
        ));
        for i in 0..N {
            let x = if (64..320).contains(&i) { s2 } else { s1 };
            assert!(
                near(p[i * 6], f64::from(q[i * 6]) + x[0])
                    && near(p[i * 6 + 1], f64::from(q[i * 6 + 1]) + x[1]),
                "skill-1 frame {g} point {i}"
            );
        }
    }
    // skill 2: the whole scene by X2
    for &g in &skill2 {
        let t = ep.source_frame[g];
        let (p, q) = (row(&ep.points, g, N * 6), row(&s.points, t, N * 6));
        for i in 0..N {
            assert!(
                near(p[i * 6], f64::from(q[i * 6]) + s2[0])
                    && near(p[i * 6 + 1], f64::from(q[i * 6 + 1]) + s2[1]),
                "skill-2 frame {g} point {i}"
            );
        }
    }
    // no generated step is faster than the source's fastest
    let fastest = max_step(&s.state, s.frames);
    assert!(
        max_step(&ep.state, ep.frames) <= fastest + 1e-6,
        "{} > {fastest}",
        max_step(&ep.state, ep.frames)
    );
    // the correction of each motion frame (state minus its source frame's):
    // on the line from the previous skill's shift to the next one's, never
    // going back, from exactly the previous shift to exactly the next
    let corr = |e: &r2rgen::augment::cloud::CloudEpisode, g: usize| {
        let (a, b) = (row(&e.state, g, D), row(&s.state, e.source_frame[g], D));
        [
            f64::from(a[0]) - f64::from(b[0]),
            f64::from(a[1]) - f64::from(b[1]),
        ]
    };
    for (first, last, from, to) in [(0, 9, [0.0, 0.0], s1), (20, 29, s1, s2)] {
        let frames: Vec<usize> = (0..ep.frames)
            .filter(|g| (first..=last).contains(&ep.source_frame[*g]))
            .collect();
        // K = ceil(|dX| / v) frames added, v the fastest source step of the
        // motion and into the next skill (at least 5 mm)
        let v = ((first.max(1))..=last + 1)
            .map(|t| {
                (0..3)
                    .map(|c| f64::from(s.state[t * D + c] - s.state[(t - 1) * D + c]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .fold(0.005, f64::max);
        let k = ((to[0] - from[0]).hypot(to[1] - from[1]) / v).ceil() as usize;
        assert_eq!(
            frames.len(),
            last - first + 1 + k,
            "motion {first}-{last}: v {v}"
        );
        let param = |c: [f64; 2]| {
            let d = [to[0] - from[0], to[1] - from[1]];
            let u =
                ((c[0] - from[0]) * d[0] + (c[1] - from[1]) * d[1]) / (d[0] * d[0] + d[1] * d[1]);
            let off = (c[0] - from[0] - u * d[0]).hypot(c[1] - from[1] - u * d[1]);
            assert!(off < 1e-5, "frame {frames:?}: off the line by {off}");
            u
        };
        let us: Vec<f64> = frames.iter().map(|g| param(corr(&ep, *g))).collect();
        assert!(
            us[0].abs() < 1e-5 && (us[us.len() - 1] - 1.0).abs() < 1e-5,
            "motion {first}-{last}: {us:?}"
        );
        assert!(
            us.windows(2).all(|w| w[1] >= w[0] - 1e-5),
            "motion {first}-{last} goes back: {us:?}"
        );
        // the k corrections spread evenly over the motion's transitions: after
        // j of them, j k / (frames - 1) corrections done, to within one
        let inner = (frames.len() - 1) as f64;
        for (j, u) in us.iter().enumerate() {
            let due = j as f64 * k as f64 / inner;
            assert!(
                (u * k as f64 - due).abs() < 1.0 + 1e-6,
                "motion {first}-{last}, frame {j}: {} corrections done, {due} due",
                u * k as f64
            );
        }
        let src_frames: Vec<usize> = frames.iter().map(|g| ep.source_frame[*g]).collect();
        assert!(
            src_frames
                .windows(2)
                .all(|w| w[1] == w[0] || w[1] == w[0] + 1),
            "{src_frames:?}"
        );
    }
    // without re-timing (DemoGen's way) the frame count is the source's, the
    // correction grows by equal steps over the motion's frames, and steps get faster
    let mut dg = CloudGenerator::new(
        &src,
        CloudOptions {
            retime: false,
            ..no_cap()
        },
    )
    .unwrap();
    let fast = dg.generate(&spec).unwrap();
    assert_eq!(fast.frames, 43);
    assert_eq!(fast.source_frame, (0..43).collect::<Vec<_>>());
    for g in 0..43 {
        let want = match g {
            0..=9 => [s1[0] * g as f64 / 10.0, s1[1] * g as f64 / 10.0],
            10..=19 => s1,
            20..=29 => {
                let u = (g - 20) as f64 / 10.0;
                [s1[0] + (s2[0] - s1[0]) * u, s1[1] + (s2[1] - s1[1]) * u]
            }
            _ => s2,
        };
        let c = corr(&fast, g);
        assert!(
            (c[0] - want[0]).abs() < 1e-6 && (c[1] - want[1]).abs() < 1e-6,
            "frame {g}: {c:?} != {want:?}"
        );
    }
    assert!(max_step(&fast.state, fast.frames) > fastest + 0.001);
}

#[test]
fn the_camera_keeps_what_it_saw_and_hides_what_is_behind() {
    let (_d, src) = imported("cap");
    let mut cg = CloudGenerator::new(&src, CloudOptions::default()).unwrap();
    // unmoved: every point of every frame stays (the squares face the camera)
    let ep = cg
        .generate(&CloudSpec {
            source: 0,
            index: 0,
            shift: vec![[0.0; 2]; 2],
        })
        .unwrap();
    let least = ep.visible.iter().min().copied().unwrap();
    assert!(
        least >= N * 98 / 100,
        "unmoved frames keep what the camera saw: {least} of {N}"
    );
    // object 1 moved right behind object 2 (from the camera): hidden, rejected
    let r = cg
        .generate(&CloudSpec {
            source: 0,
            index: 1,
            shift: vec![[-0.10, -0.31], [0.0, 0.0]],
        })
        .unwrap_err();
    assert!(
        matches!(r, CloudRejection::ObjectHidden { object: 1, .. }),
        "{r:?}"
    );
    assert_eq!(r.name(), "object_hidden");
    // out of the image: rejected
    let r = cg
        .generate(&CloudSpec {
            source: 0,
            index: 3,
            shift: vec![[0.0, 1.5], [0.0, 0.0]],
        })
        .unwrap_err();
    assert!(
        matches!(r, CloudRejection::ObjectHidden { object: 1, .. }),
        "{r:?}"
    );
    // object 1 moved onto object 2, and object 2 onto object 1 (its box moves
    // with its own shift): the boxes overlap
    for (index, shift) in [
        (4, [[0.0, -0.30], [0.0, 0.0]]),
        (5, [[0.0, 0.0], [0.0, 0.30]]),
    ] {
        let r = cg
            .generate(&CloudSpec {
                source: 0,
                index,
                shift: shift.to_vec(),
            })
            .unwrap_err();
        assert!(
            matches!(
                r,
                CloudRejection::ObjectsOverlap {
                    a: 1,
                    b: 2,
                    frame: 0
                }
            ),
            "{shift:?}: {r:?}"
        );
    }
    // and moved past it, 1 cm clear of its far edge (object 2's box: 16 cm wide,
    // object 1's: 8 cm): no overlap
    let past = cg.generate(&CloudSpec {
        source: 0,
        index: 6,
        shift: vec![[0.0, 0.0], [0.0, 0.43]],
    });
    assert!(
        !matches!(past, Err(CloudRejection::ObjectsOverlap { .. })),
        "{:?}",
        past.err()
    );
    // the same with the camera-aware processing off: written, hidden points kept
    let mut raw = CloudGenerator::new(&src, no_cap()).unwrap();
    let behind = CloudSpec {
        source: 0,
        index: 1,
        shift: vec![[-0.10, -0.31], [0.0, 0.0]],
    };
    let kept = raw.generate(&behind).unwrap();
    let v = measure_visibility(&src, &kept.points[..N * 6 * 5], N).unwrap();
    assert!(
        v.hidden > 0.9 * 64.0 / N as f64,
        "DemoGen's behaviour keeps the hidden square (64 of {N} points): {v:?}"
    );
    // a spec that does not fit the source
    let r = cg
        .generate(&CloudSpec {
            source: 2,
            index: 5,
            shift: vec![[0.0; 2]; 2],
        })
        .unwrap_err();
    assert_eq!(r.name(), "bad_spec");
}

#[test]
fn every_frame_has_n_points_from_what_stayed_visible() {
    let (_d, src) = imported("resample");
    let mut cg = CloudGenerator::new(&src, CloudOptions::default()).unwrap();
    // object 1 partly behind object 2: fewer than N visible, filled with duplicates of visible points
    let spec = CloudSpec {
        source: 0,
        index: 7,
        shift: vec![[-0.10, -0.24], [0.0, 0.0]],
    };
    let ep = cg.generate(&spec).unwrap();
    assert!(
        ep.visible[0] < N - 16 && ep.visible[0] > N - 56,
        "about half of object 1 hidden: {}",
        ep.visible[0]
    );
    let f0 = row(&ep.points, 0, N * 6);
    let mut distinct: Vec<[u32; 6]> = f0
        .chunks(6)
        .map(|p| std::array::from_fn(|i| p[i].to_bits()))
        .collect();
    distinct.sort_unstable();
    distinct.dedup();
    assert_eq!(
        distinct.len(),
        ep.visible[0],
        "distinct points are exactly the visible ones"
    );
    assert!(
        f0.chunks(6).all(|p| p[..3] != [0.0, 0.0, 0.0]),
        "no zero padding"
    );
    assert_eq!(ep.points.len(), ep.frames * N * 6);
}

#[test]
fn grids_span_the_ranges_end_to_end_and_random_draws_stay_inside() {
    let (_d, src) = imported("grid");
    let cg = CloudGenerator::new(&src, CloudOptions::default()).unwrap();
    assert!(format!("{cg:?}").contains("synthetic"), "{cg:?}");
    // a grid's specs, and a shift in whole millimetres
    let grid = |g: usize| {
        CloudGenerator::new(
            &src,
            CloudOptions {
                grid: Some(g),
                ..CloudOptions::default()
            },
        )
        .unwrap()
        .specs()
    };
    let mm = |v: [f64; 2]| v.map(|c| (c * 1000.0).round() as i64);
    // two fresh transforms (skill 1: object 1; skill 2: object 2 with 1 in hand)
    let specs = grid(16);
    assert_eq!(specs.len(), 32);
    let firsts: std::collections::BTreeSet<[i64; 2]> =
        specs.iter().map(|s| mm(s.shift[0])).collect();
    let seconds: std::collections::BTreeSet<[i64; 2]> =
        specs.iter().map(|s| mm(s.shift[1])).collect();
    assert_eq!(
        firsts.into_iter().collect::<Vec<_>>(),
        vec![[-100, -50], [-100, 50], [100, -50], [100, 50]]
    );
    assert_eq!(
        seconds.into_iter().collect::<Vec<_>>(),
        vec![[-50, -50], [-50, 50], [50, -50], [50, 50]]
    );
    // a side of 3 (81 = 3^4): the ends and the middle on each axis, every
    // combination of the two transforms' nodes once per source episode
    let specs3 = grid(81);
    assert_eq!(specs3.len(), 162);
    let nodes: std::collections::BTreeSet<[i64; 4]> = specs3
        .iter()
        .map(|s| {
            let ([a, b], [c, d]) = (mm(s.shift[0]), mm(s.shift[1]));
            [a, b, c, d]
        })
        .collect();
    let mut want = std::collections::BTreeSet::new();
    for a in [-100, 0, 100] {
        for b in [-50, 0, 50] {
            for c in [-50, 0, 50] {
                for d in [-50, 0, 50] {
                    want.insert([a, b, c, d]);
                }
            }
        }
    }
    assert_eq!(nodes, want);
    assert!(
        CloudGenerator::new(
            &src,
            CloudOptions {
                grid: Some(9),
                ..CloudOptions::default()
            }
        )
        .is_err(),
        "9 is not s^4"
    );
    let r = CloudGenerator::new(
        &src,
        CloudOptions {
            per_source: 50,
            seed: 3,
            ..CloudOptions::default()
        },
    )
    .unwrap();
    let specs = r.specs();
    assert_eq!(specs.len(), 100);
    for s in &specs {
        assert!((-0.1..=0.1).contains(&s.shift[0][0]) && (-0.05..=0.05).contains(&s.shift[0][1]));
        assert!((-0.05..=0.05).contains(&s.shift[1][0]) && (-0.05..=0.05).contains(&s.shift[1][1]));
    }
    assert_eq!(specs, r.specs(), "same seed, same draws");
    let other = CloudGenerator::new(
        &src,
        CloudOptions {
            per_source: 50,
            seed: 4,
            ..CloudOptions::default()
        },
    )
    .unwrap();
    assert_ne!(specs, other.specs());
}

// Small scenes built in memory, each isolating one rule of `generate`, seen
// by a camera of their own: at (0, 0, 0.3) in the base frame looking along
// base +x (optical x = base -y, optical y = base -z), 320 x 240 pixels with
// a focal length of 300 (150 at the default downscale of 2), so a square at
// base x faces it at depth x.

/// The scenes' camera.
fn ahead() -> CloudCamera {
    CloudCamera {
        width: 320,
        height: 240,
        fx: 300.0,
        fy: 300.0,
        cx: 159.5,
        cy: 119.5,
        base_from_cam: [
            [0.0, 0.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0, 0.0],
            [0.0, -1.0, 0.0, 0.3],
            [0.0, 0.0, 0.0, 1.0],
        ],
        origin: None,
    }
}

/// A box 2 cm deep around a square facing the camera (centre `c`, side `a`), 1 cm wider.
fn square_box(c: [f32; 3], a: f32) -> [[f64; 3]; 2] {
    let h = f64::from(a / 2.0) + 0.01;
    let c = c.map(f64::from);
    [
        [c[0] - 0.01, c[1] - h, c[2] - h],
        [c[0] + 0.01, c[1] + h, c[2] + h],
    ]
}

/// A scene's task: its objects (id order, boxes for one episode, no range to
/// sample) and its segments (kind, first frame, targets, held objects).
fn scene_task(
    objects: &[[[f64; 3]; 2]],
    segments: &[(SegmentKind, usize, &[u32], &[u32])],
) -> CloudTask {
    CloudTask {
        task: "scene".into(),
        camera: ahead(),
        objects: objects
            .iter()
            .enumerate()
            .map(|(i, b)| CloudObject {
                id: i as u32 + 1,
                name: format!("o{}", i + 1),
                range: [[0.0; 2]; 2],
                boxes: vec![*b],
            })
            .collect(),
        segments: segments
            .iter()
            .map(|(kind, first, target, hand)| CloudSegment {
                kind: *kind,
                first: *first,
                target: target.to_vec(),
                hand: hand.to_vec(),
            })
            .collect(),
        imported: None,
    }
}

/// A one-episode source of `task` whose frame `t` holds `points(t)` (the
/// same count every frame) with the end effector at `ee(t)`, rotation zero,
/// gripper closed; actions are the state's steps (the first zero).
fn scene(
    task: CloudTask,
    frames: usize,
    points: impl Fn(usize) -> Vec<f32>,
    ee: impl Fn(usize) -> [f32; 3],
) -> CloudSource {
    // the task as a file would give it: the annotation rules hold
    CloudTask::parse(Path::new("scene.toml"), &toml::to_string(&task).unwrap()).unwrap();
    let n = points(0).len() / 6;
    let (mut pts, mut state, mut action) = (Vec::new(), Vec::new(), Vec::new());
    for t in 0..frames {
        let p = points(t);
        assert_eq!(p.len(), n * 6, "frame {t}");
        pts.extend(p);
        let (e, prev) = (ee(t), ee(t.saturating_sub(1)));
        state.extend([e[0], e[1], e[2], 0.0, 0.0, 0.0, 1.0]);
        action.extend([
            e[0] - prev[0],
            e[1] - prev[1],
            e[2] - prev[2],
            0.0,
            0.0,
            0.0,
            1.0,
        ]);
    }
    CloudSource {
        dir: PathBuf::new(),
        task,
        episodes: vec![EpisodeRows {
            frames,
            points: pts,
            state,
            action,
        }],
        points_per_frame: n,
    }
}

/// The distinct points of frame `g` (bit patterns of x, y, z).
fn drawn(
    ep: &r2rgen::augment::cloud::CloudEpisode,
    n: usize,
    g: usize,
) -> std::collections::HashSet<[u32; 3]> {
    row(&ep.points, g, n * 6)
        .chunks(6)
        .map(|p| [p[0].to_bits(), p[1].to_bits(), p[2].to_bits()])
        .collect()
}

/// Whether `drawn` holds the point `p` (a source row).
fn holds(drawn: &std::collections::HashSet<[u32; 3]>, p: &[f32]) -> bool {
    drawn.contains(&[p[0].to_bits(), p[1].to_bits(), p[2].to_bits()])
}

#[test]
fn the_first_frame_must_show_each_object_and_later_frames_need_not() {
    // object 1: a 12 cm square of 4 x 4 points (4 cm apart) 0.8 m ahead; its
    // columns at y = -6, -2, 2, 6 cm lie at 7.5 px from each other in the image.
    // In front of it, 0.4 m ahead: a square of 1 cm spacing (the scene's
    // measured spacing, its points the most), reaching 2 px beyond its edge.
    // Covering y >= -8 cm up to 2 cm at 0.4 m, it ends midway between the
    // object's third and fourth columns (3.75 px from each) and hides 12 of
    // the 16 points; up to 6 cm, all 16. Where it is absent, it is parked
    // 1 m to the side, out of the image.
    let (obj, side) = ([0.8, 0.0, 0.3], 0.12);
    let task = scene_task(
        &[square_box(obj, side)],
        &[
            (SegmentKind::Motion, 0, &[], &[]),
            (SegmentKind::Skill, 5, &[1], &[]),
        ],
    );
    // with `blocker`, one more point in front of the object's 13th (fourth column, lowest)
    let source = |k: usize, present: fn(usize) -> bool, blocker: bool| {
        // a (k - 1) cm wide square from y = -8 cm
        let a = (k - 1) as f32 / 100.0;
        scene(
            task.clone(),
            10,
            |t| {
                let mut p = Vec::new();
                square(obj, side, 4, [200.0, 60.0, 60.0], &mut p);
                let y = if present(t) { -0.08 + a / 2.0 } else { 1.0 };
                square([0.4, y, 0.3], a, k, [90.0; 3], &mut p);
                if blocker {
                    // halfway from the camera (0, 0, 0.3) to (0.8, 0.06, 0.24)
                    p.extend([0.4, 0.03, 0.27, 90.0, 90.0, 90.0]);
                }
                p
            },
            |_| HOME,
        )
    };
    let generate_seeded = |src: &CloudSource, index: usize, seed: u64| {
        CloudGenerator::new(
            src,
            CloudOptions {
                seed,
                ..CloudOptions::default()
            },
        )
        .unwrap()
        .generate(&CloudSpec {
            source: 0,
            index,
            shift: vec![[0.0; 2]],
        })
    };
    let generate = |src: &CloudSource, index: usize| generate_seeded(src, index, 0);
    let run = |k: usize, present: fn(usize) -> bool, blocker: bool| {
        let src = source(k, present, blocker);
        let ep = generate(&src, 0);
        (src, ep)
    };
    // exactly a quarter of the object seen: kept, with its fourth column alone
    let (src, ep) = run(11, |_| true, false);
    let (ep, n) = (ep.unwrap(), src.points_per_frame);
    assert_eq!(n, 16 + 121);
    let seen = drawn(&ep, n, 0);
    for (i, p) in row(&src.episodes[0].points, 0, n * 6)[..16 * 6]
        .chunks(6)
        .enumerate()
    {
        assert_eq!(
            holds(&seen, p),
            i >= 12,
            "object point {i} (column {})",
            i / 4
        );
    }
    // the scene never changes and 12 of its 137 points are hidden: each frame of
    // each demo fills the 12 with its own draws of the 125 seen, the same on a rerun
    let frame = |ep: &r2rgen::augment::cloud::CloudEpisode, g: usize| {
        let mut v: Vec<[u32; 6]> = row(&ep.points, g, n * 6)
            .chunks(6)
            .map(|p| std::array::from_fn(|i| p[i].to_bits()))
            .collect();
        v.sort_unstable();
        v
    };
    // (any seed: one with every bit set too)
    for seed in [0, u64::MAX] {
        let mut firsts = Vec::new();
        for index in 0..4 {
            let e = generate_seeded(&src, index, seed).unwrap();
            assert_eq!(e.visible, vec![125; 10], "demo {index}");
            let frames: Vec<_> = (0..e.frames).map(|g| frame(&e, g)).collect();
            for a in 0..frames.len() {
                for b in a + 1..frames.len() {
                    assert_ne!(
                        frames[a], frames[b],
                        "seed {seed}, demo {index}: frames {a} and {b} drew alike"
                    );
                }
            }
            firsts.push(frames[0].clone());
        }
        for a in 0..4 {
            for b in a + 1..4 {
                assert_ne!(
                    firsts[a], firsts[b],
                    "seed {seed}: demos {a} and {b} drew alike"
                );
            }
        }
    }
    assert_eq!(generate(&src, 0).unwrap(), ep, "one seed, one output");
    // one point fewer, 3 of 16 (18.75 %): refused, saying how much was seen
    let r = run(11, |_| true, true).1.unwrap_err();
    assert!(
        matches!(r, CloudRejection::ObjectHidden { object: 1, visible } if visible == 18.75),
        "{r:?}"
    );
    // all of it covered in the first frame only: rejected, nothing of it seen
    let r = run(15, |t| t == 0, false).1.unwrap_err();
    assert!(
        matches!(r, CloudRejection::ObjectHidden { object: 1, visible } if visible == 0.0),
        "{r:?}"
    );
    // covered from frame 3 on (the robot in front of it later): kept, and hidden there
    let (src, ep) = run(15, |t| t >= 3, false);
    let (ep, n) = (ep.unwrap(), src.points_per_frame);
    for g in 0..ep.frames {
        let seen = drawn(&ep, n, g);
        let t = ep.source_frame[g];
        let object = &row(&src.episodes[0].points, t, n * 6)[..16 * 6];
        let shown = object.chunks(6).filter(|p| holds(&seen, p)).count();
        assert_eq!(
            shown,
            if t >= 3 { 0 } else { 16 },
            "frame {g} (source frame {t})"
        );
    }
}

#[test]
fn the_footprint_scales_how_far_each_sample_hides_what_is_behind() {
    // a 20 cm wall of 21 x 21 points (1 cm apart, the measured spacing) 0.8 m
    // ahead, and in front of it, 0.4 m ahead, object 1: an 8 cm square of
    // 5 x 5 points 2 cm apart, 7.5 px from each other in the image. Each
    // sample hides what is deeper within ceil(0.5 x footprint x 1 cm x 375 px/m)
    // pixels: at a footprint of 0.25, 1 px, so the wall shows through the
    // gaps; at 4, 8 px, so the square is solid and hides the 17 x 17 wall
    // points behind it (|y|, |z - 0.3| <= 8 cm).
    let obj = [0.4, 0.0, 0.3];
    let task = scene_task(
        &[square_box(obj, 0.08)],
        &[
            (SegmentKind::Motion, 0, &[], &[]),
            (SegmentKind::Skill, 1, &[1], &[]),
        ],
    );
    let src = scene(
        task,
        3,
        |_| {
            let mut p = Vec::new();
            square(obj, 0.08, 5, [200.0, 60.0, 60.0], &mut p);
            square([0.8, 0.0, 0.3], 0.2, 21, [90.0; 3], &mut p);
            p
        },
        |_| HOME,
    );
    let n = 25 + 441;
    let wall = &row(&src.episodes[0].points, 0, n * 6)[25 * 6..];
    let behind = |p: &[f32]| p[1].abs() <= 0.08 + 1e-4 && (p[2] - 0.3).abs() <= 0.08 + 1e-4;
    assert_eq!(wall.chunks(6).filter(|p| behind(p)).count(), 17 * 17);
    let shown = |footprint: f32| {
        let mut cg = CloudGenerator::new(
            &src,
            CloudOptions {
                footprint,
                ..CloudOptions::default()
            },
        )
        .unwrap();
        let ep = cg
            .generate(&CloudSpec {
                source: 0,
                index: 0,
                shift: vec![[0.0; 2]],
            })
            .unwrap();
        let seen = drawn(&ep, n, 0);
        let object = &row(&src.episodes[0].points, 0, n * 6)[..25 * 6];
        assert!(
            object.chunks(6).all(|p| holds(&seen, p)),
            "footprint {footprint}: the object is in front"
        );
        let far = |p: &[f32]| p[1].abs() > 0.12 || (p[2] - 0.3).abs() > 0.12;
        assert!(
            wall.chunks(6).filter(|p| far(p)).all(|p| holds(&seen, p)),
            "footprint {footprint}: the wall beyond the object's reach is seen"
        );
        (
            wall.chunks(6)
                .filter(|p| behind(p) && holds(&seen, p))
                .count(),
            ep.visible[0],
        )
    };
    let ((thin, _), (wide, _)) = (shown(0.25), shown(4.0));
    assert!(
        thin > 17 * 17 / 2,
        "footprint 0.25: {thin} of 289 wall points behind the object seen"
    );
    assert_eq!(wide, 0, "footprint 4: the object hides the wall behind it");
    // `eval clouds` hides by the same z-buffer, at the default footprint of 1:
    // on the source's own frame it hides exactly what generation hides
    let (between, visible) = shown(1.0);
    assert!(between > 0 && between < 17 * 17, "footprint 1: {between}");
    let v = measure_visibility(&src, row(&src.episodes[0].points, 0, n * 6), n).unwrap();
    assert_eq!(v.out_of_view, 0.0);
    assert_eq!(v.hidden, (n - visible) as f64 / n as f64, "{v:?}");
    // the source's own points, its box's corners among them, lie in its box; 3
    // moved 10 cm beyond its farthest x and 2 below its lowest z do not
    assert_eq!((v.outside_source_box, v.points, v.frames), (0.0, n, 1));
    let mut moved = row(&src.episodes[0].points, 0, n * 6).to_vec();
    for (i, (a, to)) in [(0, 0.9), (0, 0.9), (0, 0.9), (2, 0.15), (2, 0.15)]
        .into_iter()
        .enumerate()
    {
        moved[(25 + i * 20) * 6 + a] = to;
    }
    let v = measure_visibility(&src, &moved, n).unwrap();
    assert_eq!(v.outside_source_box, 5.0 / n as f64, "{v:?}");
}

#[test]
fn an_object_held_from_the_start_moves_with_the_arm_and_its_box_never_classifies() {
    // object 1, a 4 cm square, hangs 5 cm under the end effector, which starts
    // above object 2 (a 10 cm square on the table, 0.5 m ahead) and lowers
    // object 1 onto it over frames 0..9 (the skill: frames 5..9, target 2 in
    // hand 1). Object 1's box, at its first frame, is over object 2's in x
    // and y: held, it must neither classify points nor count as resting.
    let ee = |t: usize| [0.5, 0.0, 0.40 - 0.01 * t as f32];
    let held = |t: usize| {
        let e = ee(t);
        [e[0], e[1], e[2] - 0.05]
    };
    let plate = [0.5, 0.0, 0.12];
    let task = scene_task(
        &[square_box(held(0), 0.04), square_box(plate, 0.10)],
        &[
            (SegmentKind::Motion, 0, &[], &[]),
            (SegmentKind::Skill, 5, &[2], &[1]),
        ],
    );
    let src = scene(
        task,
        10,
        |t| {
            let mut p = Vec::new();
            square(held(t), 0.04, 4, [200.0, 60.0, 60.0], &mut p);
            square(plate, 0.10, 6, [60.0, 60.0, 200.0], &mut p);
            square(ee(t), 0.04, 4, [90.0; 3], &mut p);
            p
        },
        ee,
    );
    let n = 16 + 36 + 16;
    let x = [0.03, 0.02];
    let mut cg = CloudGenerator::new(&src, no_cap()).unwrap();
    let ep = cg
        .generate(&CloudSpec {
            source: 0,
            index: 0,
            shift: vec![x],
        })
        .unwrap();
    // per frame: the plate at X, the robot and what it holds at its correction
    let s = &src.episodes[0];
    for g in 0..ep.frames {
        let t = ep.source_frame[g];
        let c = [
            f64::from(row(&ep.state, g, D)[0]) - f64::from(row(&s.state, t, D)[0]),
            f64::from(row(&ep.state, g, D)[1]) - f64::from(row(&s.state, t, D)[1]),
        ];
        if g == 0 || t >= 5 {
            let want = if t >= 5 { x } else { [0.0; 2] };
            assert!(
                (c[0] - want[0]).abs() < 1e-6 && (c[1] - want[1]).abs() < 1e-6,
                "frame {g}: {c:?}"
            );
        }
        let (p, q) = (row(&ep.points, g, n * 6), row(&s.points, t, n * 6));
        for i in 0..n {
            let shift = if (16..52).contains(&i) { x } else { c };
            for a in 0..2 {
                assert!(
                    (f64::from(p[i * 6 + a]) - (f64::from(q[i * 6 + a]) + shift[a])).abs() < 1e-6,
                    "frame {g} point {i} axis {a}: {} from {}",
                    p[i * 6 + a],
                    q[i * 6 + a]
                );
            }
        }
    }
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_r2rgen"))
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for sub in [
        "data/point_cloud",
        "data/state",
        "data/action",
        "meta/episode_ends",
    ] {
        let mut names: Vec<_> = std::fs::read_dir(dir.join(sub))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        names.sort();
        for n in names {
            out.push((
                n.strip_prefix(dir).unwrap().display().to_string(),
                std::fs::read(&n).unwrap(),
            ));
        }
    }
    out
}

#[test]
fn the_commands_import_generate_and_measure_deterministically() {
    let d = tmp("cli");
    write_zarr(&d.join("src.zarr"));
    std::fs::write(d.join("task.toml"), toml::to_string(&task()).unwrap()).unwrap();
    let ok = |args: &[&str]| {
        let o = bin().args(args).output().unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        o
    };
    let p = |x: &str| d.join(x).display().to_string();
    ok(&[
        "import",
        "demogen",
        &p("src.zarr"),
        "--task-boxes",
        &p("task.toml"),
        "--out",
        &p("cloud"),
    ]);
    for out in ["a.zarr", "b.zarr"] {
        ok(&[
            "generate",
            "--source",
            &p("cloud"),
            "--layouts",
            "4",
            "--seed",
            "7",
            "--out",
            &p(out),
        ]);
    }
    assert_eq!(
        files(&d.join("a.zarr")),
        files(&d.join("b.zarr")),
        "one seed, one dataset"
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("a.zarr/report.json")).unwrap()).unwrap();
    let rd = DatasetReader::open(&d.join("a.zarr")).unwrap();
    assert_eq!(
        report["written"].as_u64().unwrap() as usize,
        rd.episode_ends.len()
    );
    let rejected: u64 = report["rejections"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(report["written"].as_u64().unwrap() + rejected, 8);
    // --force replaces a dataset r2rgen wrote
    ok(&[
        "generate",
        "--source",
        &p("cloud"),
        "--layouts",
        "4",
        "--seed",
        "8",
        "--out",
        &p("a.zarr"),
        "--force",
    ]);
    assert_ne!(files(&d.join("a.zarr")), files(&d.join("b.zarr")));
    // the state is also there under DemoGen's name, byte for byte
    for f in ["data/state/.zarray", "data/state/0.0"] {
        assert_eq!(
            std::fs::read(d.join("b.zarr").join(f)).unwrap(),
            std::fs::read(d.join("b.zarr").join(f.replace("state", "agent_pos"))).unwrap()
        );
    }
    // and the measure reads a dataset that has only agent_pos (DemoGen's output)
    // (DemoGen writes no digests.json; r2rgen's own, with an array
    // deleted, is refused as damaged)
    std::fs::remove_dir_all(d.join("b.zarr/data/state")).unwrap();
    let o = bin()
        .args(["eval", "clouds", &p("b.zarr"), "--source", &p("cloud")])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("b.zarr/data/state/.zarray") && err.contains("missing"),
        "{err}"
    );
    std::fs::remove_file(d.join("b.zarr/digests.json")).unwrap();
    let o = ok(&["eval", "clouds", &p("b.zarr"), "--source", &p("cloud")]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["out_of_view"].as_f64(), Some(0.0), "{v}");
    assert!(v["frames"].as_u64().unwrap() > 0);
    // user errors: exit 2, naming what is wrong
    let fails = |args: &[&str], want: &str| {
        let o = bin().args(args).output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {e}");
        assert!(e.contains(want), "{args:?}: {e}");
    };
    fails(
        &[
            "import",
            "demogen",
            &p("missing.zarr"),
            "--task-boxes",
            "mug",
            "--out",
            &p("x"),
        ],
        "missing.zarr",
    );
    fails(
        &[
            "import",
            "demogen",
            &p("src.zarr"),
            "--task-boxes",
            "mug",
            "--out",
            &p("x"),
        ],
        "boxes for 3",
    );
    fails(
        &[
            "generate",
            "--source",
            &p("cloud"),
            "--camera",
            "exterior",
            "--out",
            &p("c.zarr"),
        ],
        "--camera does not apply",
    );
    fails(
        &[
            "generate",
            "--source",
            &p("cloud"),
            "--grid",
            "9",
            "--out",
            &p("c.zarr"),
        ],
        "--grid 9",
    );
    fails(
        &[
            "generate",
            "--source",
            &p("cloud"),
            "--layouts",
            "4",
            "--seed",
            "7",
            "--out",
            &p("b.zarr"),
        ],
        "b.zarr",
    );
    assert!(!d.join("x").exists() && !d.join("c.zarr").exists());
    // CI keeps a copy for tools/check_zarr.py (Python zarr 2.x and 3.x)
    if let Ok(keep) = std::env::var("R2RGEN_CLOUD_DATASET_OUT") {
        let keep = PathBuf::from(keep);
        let _ = std::fs::remove_dir_all(&keep);
        std::fs::rename(d.join("a.zarr"), &keep).unwrap();
    }
}

/// The four DemoGen datasets in `../shared/reference/demogen` (CI has
/// them; a user's checkout does not, and then this says so and passes).
#[test]
fn demogen_real_datasets_import_and_generate() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/reference/demogen");
    if !dir.is_dir() {
        eprintln!(
            "SKIPPED demogen_real_datasets_import_and_generate: {} is absent",
            dir.display()
        );
        return;
    }
    let d = tmp("real");
    for (name, grid) in [("egg", 9), ("sauce", 9), ("flower", 16), ("mug", 16)] {
        let task = CloudTask::load(name).unwrap();
        import_demogen(
            &dir.join(format!("{name}.zarr")),
            &task,
            &d.join(name),
            false,
        )
        .unwrap();
        let src = CloudSource::read(&d.join(name)).unwrap();
        // what the camera saw stays seen: the source through the same processing
        let all: Vec<f32> = src.episodes.iter().flat_map(|e| e.points.clone()).collect();
        let own = measure_visibility(&src, &all, src.points_per_frame).unwrap();
        assert!(
            own.hidden < 0.03,
            "{name}: the source hides {:.3} of itself",
            own.hidden
        );
        let mut cg = CloudGenerator::new(
            &src,
            CloudOptions {
                grid: Some(grid),
                ..CloudOptions::default()
            },
        )
        .unwrap();
        let (mut written, mut frames) = (0, 0);
        for spec in cg.specs() {
            let Ok(ep) = cg.generate(&spec) else { continue };
            let s = &src.episodes[spec.source];
            assert!(
                max_step(&ep.state, ep.frames) <= max_step(&s.state, s.frames) + 1e-6,
                "{name} demo {}",
                spec.index
            );
            for g in 1..ep.frames {
                for c in 0..6 {
                    assert_eq!(
                        row(&ep.action, g, D)[c],
                        row(&ep.state, g, D)[c] - row(&ep.state, g - 1, D)[c]
                    );
                }
            }
            let v = measure_visibility(&src, &ep.points, src.points_per_frame).unwrap();
            assert_eq!(v.out_of_view, 0.0, "{name} demo {}", spec.index);
            assert!(v.hidden < 0.01, "{name} demo {}: {v:?}", spec.index);
            written += 1;
            frames += ep.frames;
        }
        eprintln!("{name}: {written} demos, {frames} frames");
        assert!(
            written * 10 >= cg.specs().len() * 8,
            "{name}: {written} of {}",
            cg.specs().len()
        );
    }
}
