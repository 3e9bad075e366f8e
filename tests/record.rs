//! `r2rgen record`: a demonstration recorded through the driver traits is
//! what `sim record` writes for the same world (the sim's scripted hand
//! moves the arm, the recorder only measures), through the sim robot and
//! through the real PiPER and UR5e drivers against their fakes; the partial
//! bundle, completed with annotation, masks, templates and poses, is read
//! and generated from; bad requests and Ctrl-C leave nothing behind.

use std::path::Path;
use std::process::Command;

use nalgebra::Isometry3;
use r2rgen::source::{Bundle, Recording, Setup};

fn r2rgen(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn ok(args: &[&str]) -> serde_json::Value {
    let (code, out, err) = r2rgen(args);
    assert_eq!(code, 0, "r2rgen {args:?}: {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("not JSON ({e}): {out}"))
}

fn p(d: &Path) -> &str {
    d.to_str().unwrap()
}

fn pose_gap(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let d = a.inverse() * b;
    (d.translation.vector.norm(), d.rotation.angle())
}

fn read(dir: &Path) -> (Setup, Recording) {
    Bundle::read_recording(dir, 0).unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
}

/// Every frame of `got` measured what `want` (sim record's replay 0)
/// recorded: joints within `tol_q` rad, grippers within `tol_w` m, the TCP,
/// camera and arm bases within `tol_m` m / `tol_m` rad; the action of
/// frame k is `want`'s measured state at k + 1 (the last frame holds).
fn same_demo(got: &Recording, want: &Recording, tol_q: f64, tol_w: f64, tol_m: f64) {
    assert_eq!(got.frames.len(), want.frames.len(), "frame count");
    let n = got.frames.len();
    for (t, (g, w)) in got.frames.iter().zip(&want.frames).enumerate() {
        let (dt, dr) = pose_gap(&g.world_from_cam, &w.world_from_cam);
        assert!(
            dt < tol_m && dr < tol_m,
            "frame {t}: world_from_cam off by {dt} m {dr} rad"
        );
        assert_eq!(g.arms.len(), w.arms.len());
        for (k, (ga, wa)) in g.arms.iter().zip(&w.arms).enumerate() {
            assert_eq!(ga.name, wa.name);
            for (i, (x, y)) in ga.joints.iter().zip(&wa.joints).enumerate() {
                assert!(
                    (x - y).abs() <= tol_q,
                    "frame {t} arm {k} joint {i}: {x} vs {y}"
                );
            }
            assert!(
                (ga.gripper_width - wa.gripper_width).abs() <= tol_w,
                "frame {t} arm {k} gripper: {} vs {}",
                ga.gripper_width,
                wa.gripper_width
            );
            let (dt, dr) = pose_gap(&ga.base_from_ee, &wa.base_from_ee);
            assert!(
                dt < tol_m && dr < tol_m,
                "frame {t} arm {k}: base_from_ee off by {dt} m {dr} rad"
            );
            let (dt, dr) = pose_gap(&ga.world_from_base, &wa.world_from_base);
            assert!(dt < 1e-9 && dr < 1e-9, "frame {t} arm {k}: world_from_base");
            let next = &want.frames[(t + 1).min(n - 1)].arms[k];
            let (dt, dr) = pose_gap(&ga.action_base_from_ee, &next.base_from_ee);
            assert!(
                dt < tol_m && dr < tol_m,
                "frame {t} arm {k}: the action is not the next frame's state ({dt} m {dr} rad)"
            );
            assert!(
                (ga.action_gripper_width - next.gripper_width).abs() <= tol_w,
                "frame {t} arm {k}: action gripper width"
            );
        }
        // the same world seen by the same camera: colour is the render's
        // (no noise), depth differs by the sensor noise of another seed
        assert_eq!(g.colour.len(), w.colour.len());
        let same_colour = g
            .colour
            .iter()
            .zip(&w.colour)
            .filter(|(a, b)| a == b)
            .count();
        assert!(
            same_colour * 100 >= g.colour.len() * 99,
            "frame {t}: colour differs in {} of {} pixels",
            g.colour.len() - same_colour,
            g.colour.len()
        );
        let mut diffs: Vec<u32> = g
            .depth_mm
            .iter()
            .zip(&w.depth_mm)
            .filter(|(a, b)| **a > 0 && **b > 0)
            .map(|(a, b)| u32::from(a.abs_diff(*b)))
            .collect();
        let valid = |d: &[u16]| d.iter().filter(|v| **v > 0).count();
        let (vg, vw) = (valid(&g.depth_mm), valid(&w.depth_mm));
        assert!(
            vg.abs_diff(vw) <= vw / 20 + 200,
            "frame {t}: {vg} valid depth pixels against {vw}"
        );
        if diffs.len() < 500 {
            continue;
        }
        diffs.sort_unstable();
        let median = diffs[diffs.len() / 2];
        assert!(
            median <= 4,
            "frame {t}: median depth difference {median} mm"
        );
    }
}

/// Copies what a person adds to a recorded bundle (annotation, masks,
/// templates, poses) from sim record's bundle of the same world.
fn complete(recorded: &Path, truth: &Path, out: &Path) {
    let cp = |from: &Path, to: &Path| {
        let st = Command::new("cp")
            .arg("-r")
            .arg(from)
            .arg(to)
            .status()
            .unwrap();
        assert!(st.success());
    };
    cp(recorded, out);
    for part in ["annotation.json", "masks", "objects", "poses"] {
        cp(&truth.join(part), &out.join(part));
    }
}

#[test]
fn recording_in_the_sim_measures_what_sim_record_wrote_and_completes_into_a_bundle() {
    let d = tempfile::tempdir().unwrap();
    let (rec, truth, done) = (
        d.path().join("rec"),
        d.path().join("truth"),
        d.path().join("done"),
    );
    let v = ok(&[
        "record",
        "--task",
        "place_bottle",
        "--seed",
        "3",
        "--out",
        p(&rec),
    ]);
    ok(&[
        "sim",
        "record",
        "--task",
        "place_bottle",
        "--seed",
        "3",
        "--replays",
        "1",
        "--out",
        p(&truth),
    ]);
    // only the recording's parts were written, nothing half-written beside them
    let mut names: Vec<String> = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["empty_scene", "recording.mcap", "setup.toml"]);
    let leftovers = std::fs::read_dir(d.path())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .starts_with('.')
        })
        .count();
    assert_eq!(leftovers, 0);
    let (gs, g) = read(&rec);
    let (ws, w) = read(&truth);
    assert_eq!(gs.replays, 1);
    assert_eq!(
        Setup {
            replays: 1,
            ..ws.clone()
        },
        gs,
        "setup.toml"
    );
    same_demo(&g, &w, 1e-9, 1e-9, 1e-6);
    assert_eq!(
        v["stats"]["frames"].as_u64().unwrap() as usize,
        g.frames.len()
    );
    let missing = v["missing"].as_array().unwrap();
    assert_eq!(missing.len(), 2, "{missing:?}");
    assert!(
        missing[0]
            .as_str()
            .unwrap()
            .contains(&format!("{:06}.txt", g.frames.len() - 1))
    );
    assert!(missing[1].as_str().unwrap().contains("annotation.json"));
    // what needs only frames and states takes the fresh bundle: its actions
    // through the loop (the recorded policy gives exactly 0 error)
    let v = ok(&["deploy", "--replay", p(&rec)]);
    assert_eq!(v["action_errors"]["max_position_m"][0], 0.0, "{v}");
    assert!(v["action_errors"]["rows"].as_u64().unwrap() > 0, "{v}");
    // the sim replay needs the objects' poses: one line saying so, exit 2
    let (code, _, err) = r2rgen(&["sim", "replay", p(&rec)]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("poses") && err.contains("no annotation.json yet"),
        "{err}"
    );
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny_ur5e");
    let (code, _, err) = r2rgen(&["policy", "run", model, "--bundle", p(&rec), "--every", "40"]);
    if !err.contains("onnxruntime shared library was not found")
        || std::env::var("R2RGEN_REQUIRE_ORT").as_deref() == Ok("1")
    {
        assert_eq!(code, 0, "{err}");
    }
    // the empty scene: the table without the objects, from the start pose
    complete(&rec, &truth, &done);
    let bt = Bundle::read(&truth).unwrap();
    let e = Bundle::read(&done).unwrap().empty_scene.depth_mm;
    let mut diffs: Vec<u16> = e
        .iter()
        .zip(&bt.empty_scene.depth_mm)
        .filter(|(a, b)| **a > 0 && **b > 0)
        .map(|(a, b)| a.abs_diff(*b))
        .collect();
    diffs.sort_unstable();
    assert!(diffs.len() > e.len() / 2);
    assert!(diffs[diffs.len() / 2] <= 3, "empty scene median difference");
    assert!(
        diffs[diffs.len() * 99 / 100] <= 25,
        "empty scene p99 difference"
    );
    // where the objects stood in frame 0, the empty scene sees past them
    let mask = &bt.objects[0].mask;
    let first = &w.frames[0].depth_mm;
    let behind = mask
        .iter()
        .zip(e.iter().zip(first))
        .filter(|(m, (a, b))| **m > 0 && **a > 0 && **b > 0)
        .filter(|(_, (a, b))| **a > **b + 20)
        .count();
    let on = mask.iter().filter(|m| **m > 0).count();
    assert!(
        behind * 2 > on,
        "the empty scene still shows the object ({behind} of {on} pixels deeper)"
    );
    // completed with what a person adds, it is a source bundle generate reads
    ok(&["inspect", p(&done)]);
    let zarr = d.path().join("out.zarr");
    let (code, _, err) = r2rgen(&[
        "generate",
        "--source",
        p(&done),
        "--layouts",
        "1",
        "--out",
        p(&zarr),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(zarr.join("meta/episode_ends").is_dir(), "{err}");
}

#[test]
fn one_seed_records_byte_identical_bundles() {
    let d = tempfile::tempdir().unwrap();
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    for o in [&a, &b] {
        ok(&[
            "record",
            "--task",
            "stack_brick",
            "--seed",
            "9",
            "--frames",
            "12",
            "--out",
            p(o),
        ]);
    }
    for f in [
        "setup.toml",
        "recording.mcap",
        "empty_scene/depth.png",
        "empty_scene/colour.png",
    ] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs between two runs of one seed"
        );
    }
}

#[test]
fn a_wrist_recording_sweeps_the_empty_table_by_hand_and_by_the_robot() {
    let d = tempfile::tempdir().unwrap();
    let truth = d.path().join("truth");
    ok(&[
        "sim",
        "record",
        "--task",
        "stack_brick",
        "--camera",
        "wrist",
        "--seed",
        "4",
        "--replays",
        "1",
        "--out",
        p(&truth),
    ]);
    let bt = Bundle::read(&truth).unwrap();
    let want = &bt.empty_scene.views;
    assert_eq!(want.len(), 8);
    for (moves, tol) in [("person", 1e-6_f64), ("robot", 1e-6)] {
        let rec = d.path().join(moves);
        let v = ok(&[
            "record",
            "--task",
            "stack_brick",
            "--camera",
            "wrist",
            "--seed",
            "4",
            "--moves",
            moves,
            "--out",
            p(&rec),
        ]);
        let (_, g) = read(&rec);
        same_demo(&g, &bt.recordings[0], 1e-9, 1e-9, 1e-6);
        assert_eq!(v["stats"]["sweep_views"], 8, "{v}");
        assert!(v["stats"]["start_pose_error_rad"].as_f64().unwrap() <= 0.02);
        for (i, wv) in want.iter().enumerate() {
            let dir = rec.join(format!("empty_scene/views/{i:02}"));
            let j: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(dir.join("view.json")).unwrap())
                    .unwrap();
            let xyz: Vec<f64> = j["world_from_cam"]["xyz"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            let t = wv.world_from_cam.translation.vector;
            let gap =
                ((xyz[0] - t.x).powi(2) + (xyz[1] - t.y).powi(2) + (xyz[2] - t.z).powi(2)).sqrt();
            assert!(
                gap < tol.max(1e-4),
                "{moves}: view {i} camera {gap} m from sim record's"
            );
            let joints: Vec<f64> = j["arms"][0]["joints"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            for (a, b) in joints.iter().zip(&wv.arms[0].joints) {
                assert!((a - b).abs() < 1e-3, "{moves}: view {i} joints {joints:?}");
            }
            assert!(dir.join("depth.png").is_file() && dir.join("colour.png").is_file());
        }
        // completed, the sweep feeds parsing as sim record's does
        let done = d.path().join(format!("{moves}_done"));
        complete(&rec, &truth, &done);
        let i = ok(&["inspect", p(&done)]);
        assert_eq!(i["scan_views"], 8, "{i}");
    }
}

#[test]
fn the_piper_and_ur5e_drivers_record_over_their_wire_protocols() {
    let d = tempfile::tempdir().unwrap();
    let truth = d.path().join("truth");
    ok(&[
        "sim",
        "record",
        "--task",
        "grasp_box",
        "--seed",
        "2",
        "--replays",
        "1",
        "--out",
        p(&truth),
    ]);
    let rec = d.path().join("piper");
    ok(&[
        "record",
        "--backend",
        "dual_piper",
        "--fake",
        "--task",
        "grasp_box",
        "--seed",
        "2",
        "--out",
        p(&rec),
    ]);
    let (_, g) = read(&rec);
    let (_, w) = read(&truth);
    // CAN carries joints in 0.001 degrees and the gripper in 0.001 mm
    let mdeg = 0.001_f64.to_radians();
    same_demo(&g, &w, mdeg, 1e-6, 1e-4);

    let truth = d.path().join("truth_ur");
    ok(&[
        "sim",
        "record",
        "--task",
        "place_bottle",
        "--seed",
        "1",
        "--replays",
        "1",
        "--out",
        p(&truth),
    ]);
    let rec = d.path().join("ur");
    let v = ok(&[
        "record",
        "--backend",
        "ur5e",
        "--fake",
        "--task",
        "place_bottle",
        "--seed",
        "1",
        "--frames",
        "8",
        "--out",
        p(&rec),
    ]);
    let (_, g) = read(&rec);
    let (_, mut w) = read(&truth);
    w.frames.truncate(8);
    // the action of the last frame holds: compare it with a held truth
    let last = w.frames[7].arms[0].clone();
    w.frames[7].arms[0].action_base_from_ee = last.base_from_ee;
    // RTDE carries doubles; the WSG-50 floats in millimetres
    same_demo(&g, &w, 1e-9, 1e-4, 1e-6);
    assert_eq!(v["stats"]["frames"], 8);
    assert!(v["stats"]["skew_ms_max"].as_f64().unwrap() < 50.0, "{v}");
}

#[test]
fn bad_requests_are_refused_by_name_and_write_nothing() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("x");
    let o = p(&out);
    for (args, says) in [
        (
            vec!["record", "--backend", "kuka", "--out", o],
            "--backend kuka",
        ),
        (vec!["record", "--task", "nope", "--out", o], "--task nope"),
        (
            vec!["record", "--camera", "nose", "--out", o],
            "--camera nose",
        ),
        (
            vec![
                "record",
                "--backend",
                "ur5e",
                "--task",
                "grasp_box",
                "--out",
                o,
            ],
            "grasp_box",
        ),
        (
            vec!["record", "--frames", "1", "--out", o],
            "at least 2 frames",
        ),
        (vec!["record", "--rate", "0", "--out", o], "rate"),
        (vec!["record", "--lift", "0.3", "--out", o], "--lift"),
        (
            vec!["record", "--base-pose", "0,0,nan,0,0,0", "--out", o],
            "--base-pose",
        ),
        (
            vec!["record", "--empty-frames", "0", "--out", o],
            "empty_frames",
        ),
        (
            vec![
                "record",
                "--backend",
                "ur5e",
                "--fake",
                "--clock",
                "virtual",
                "--out",
                o,
            ],
            "real time",
        ),
        (
            vec![
                "record",
                "--backend",
                "ur5e",
                "--clock",
                "virtual",
                "--out",
                o,
            ],
            "real time",
        ),
    ] {
        let (code, _, err) = r2rgen(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: one line: {err}");
        assert!(!out.exists(), "{args:?} wrote {o}");
    }
    // an --out that cannot be written (under a regular file): one line
    // naming --out, and no temporary directory left behind
    let file = d.path().join("file");
    std::fs::write(&file, b"not a directory").unwrap();
    let under = file.join("x");
    let (code, _, err) = r2rgen(&["record", "--frames", "3", "--out", p(&under)]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains(&format!("--out {}", under.display())), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    let left: Vec<_> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        left,
        vec![std::ffi::OsString::from("file")],
        "nothing else written"
    );
    // hardware without a camera service (this build) or without a host
    #[cfg(not(feature = "iceoryx2"))]
    {
        let (code, _, err) = r2rgen(&[
            "record",
            "--backend",
            "ur5e",
            "--host",
            "127.0.0.1:9",
            "--out",
            o,
        ]);
        assert_eq!(code, 2, "{err}");
        assert!(err.contains("iceoryx2"), "{err}");
    }
    let (code, _, err) = r2rgen(&["record", "--backend", "ur5e", "--out", o]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--host"), "{err}");
    // an existing output is never touched
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep"), b"mine").unwrap();
    let (code, _, err) = r2rgen(&["record", "--out", o]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("already exists"), "{err}");
    assert_eq!(std::fs::read(out.join("keep")).unwrap(), b"mine");
}

#[cfg(unix)]
#[test]
fn ctrl_c_discards_the_recording() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("x");
    // in real time the demonstration takes 12 s; interrupt it after one
    let child = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(["record", "--clock", "wall", "--out", p(&out)])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(130), "{err}");
    assert!(!out.exists());
    assert_eq!(
        std::fs::read_dir(d.path()).unwrap().count(),
        0,
        "something was left behind"
    );
}
