//! A rig of one's own (issue 19, part 1): a copy of the UR5e rig with the
//! exterior camera moved and turned, given as a rig.toml path, records
//! (the bundle keeps a copy of the rig), generates and evaluates with the
//! same fidelity bounds as the built-in rig, after the user's rig
//! directory is gone.

use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::Isometry3;
use r2rgen::robot::{Rig, builtin_rig};
use r2rgen::source::iso_from_rows;

/// Where the moved exterior camera sits on the mobile base and where it
/// looks: 20 cm further right and 10 cm lower than the built-in mast
/// camera, turned about 30° towards the arm.
const MOVED_POSE: &str = "pose = { xyz = [-0.25, -0.60, 1.45], look_at = [0.75, 0.25, 0.78] }";

fn r2rgen_in(dir: &Path, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .current_dir(dir)
        .env_remove("ROS_PACKAGE_PATH")
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// The built-in UR5e rig as `robot export` writes it into `dir` (which
/// must not exist), the exterior camera moved and turned, its profile a
/// file of its own (`cams/mast.toml`).
fn moved_camera_rig(dir: &Path) -> PathBuf {
    let (code, out, err) = r2rgen_in(
        Path::new("."),
        &[
            "robot",
            "export",
            "--robot",
            "ur5e",
            "--out",
            dir.to_str().unwrap(),
        ],
    );
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("ur5e_wsg50.urdf"), "{out}");
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::fs::create_dir_all(dir.join("cams")).unwrap();
    std::fs::copy(
        root.join("configs/cameras/femto_bolt_nfov.toml"),
        dir.join("cams/mast.toml"),
    )
    .unwrap();
    let text = std::fs::read_to_string(dir.join("rig.toml")).unwrap();
    let builtin_pose = "pose = { xyz = [-0.30, -0.40, 1.55], look_at = [0.70, 0.05, 0.78] }";
    assert!(
        text.contains(builtin_pose),
        "the exported mast pose: {text}"
    );
    let text = text.replace(builtin_pose, MOVED_POSE).replacen(
        "profile = \"femto_bolt_nfov\"",
        "profile = \"cams/mast.toml\"",
        1,
    );
    std::fs::write(dir.join("rig.toml"), text).unwrap();
    dir.join("rig.toml")
}

/// `base_from_cam` of `rig`'s exterior camera at lift 0.
fn exterior_base_from_cam(rig: &Rig) -> Isometry3<f64> {
    let cam = rig.camera_index("exterior").unwrap();
    match rig.camera_mount(cam, 0, 0.0) {
        r2rgen::camera::CameraMount::Exterior { base_from_cam } => base_from_cam,
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_user_rig_records_a_self_contained_bundle_that_generates_after_the_rig_moves() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let rig_path = moved_camera_rig(&d.join("myrig"));
    let rig = Rig::load(&rig_path, &[]).unwrap();
    let (moved, builtin) = (
        exterior_base_from_cam(&rig),
        exterior_base_from_cam(&builtin_rig("ur5e").unwrap()),
    );
    let (dt, dr) = r2rgen::geom::pose_error(&moved, &builtin);
    assert!(
        dt > 0.2 && dr > 0.3,
        "the camera moved {dt} m, turned {dr} rad"
    );

    // a task file of the user's naming the rig relative to itself, run from elsewhere
    let task = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tasks/place_bottle.toml"),
    )
    .unwrap();
    assert!(task.contains("robot = \"ur5e\""));
    std::fs::write(
        d.join("myrig/bottle.toml"),
        task.replace("robot = \"ur5e\"", "robot = \"rig.toml\""),
    )
    .unwrap();
    let elsewhere = d.join("work");
    std::fs::create_dir_all(&elsewhere).unwrap();
    let (code, out, err) = r2rgen_in(
        &elsewhere,
        &[
            "sim",
            "record",
            "--task",
            "../myrig/bottle.toml",
            "--replays",
            "1",
            "--seed",
            "2",
            "--default-layout",
            "--out",
            "b",
        ],
    );
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("\"frames\""), "{out}");
    let b = elsewhere.join("b");
    let setup = std::fs::read_to_string(b.join("setup.toml")).unwrap();
    assert!(setup.contains("robot = \"rig/rig.toml\""), "{setup}");
    for f in [
        "rig/rig.toml",
        "rig/ur5e_wsg50.urdf",
        "rig/mobile_base.urdf",
        "rig/profiles/mast.toml",
    ] {
        assert!(b.join(f).is_file(), "{f} missing from the bundle");
    }
    // the calibration the bundle holds is the moved camera's
    let bundle = r2rgen::source::Bundle::read(&b).unwrap();
    let calib = iso_from_rows(&bundle.setup.camera.calibration).unwrap();
    let (dt, dr) = r2rgen::geom::pose_error(&calib, &moved);
    assert!(
        dt < 1e-6 && dr < 1e-6,
        "calibration off the moved mount by {dt} m {dr} rad"
    );

    // the user's directory goes; the bundle still inspects, replays, generates
    std::fs::rename(d.join("myrig"), d.join("moved_away")).unwrap();
    let (code, out, err) = r2rgen_in(&elsewhere, &["inspect", "b"]);
    assert_eq!(code, 0, "{err}");
    let info: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(info["robot"], "rig/rig.toml");
    assert_eq!(info["rig"], "ur5e");
    let (code, out, err) = r2rgen_in(&elsewhere, &["sim", "replay", "b"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("\"success\": true"), "{out}");
    let (code, _, err) = r2rgen_in(
        &elsewhere,
        &[
            "generate",
            "--source",
            "b",
            "--task",
            "place_bottle",
            "--layouts",
            "1",
            "--out",
            "d.zarr",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let report = std::fs::read_to_string(elsewhere.join("d.zarr/report.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&report).unwrap();
    assert!(v["written"].as_u64().unwrap_or(0) >= 1, "{report}");

    // the copy is checked: a URDF gone, a mesh pointing out of it, a path
    // that is neither a built-in rig nor the copy
    let broken = elsewhere.join("broken");
    std::process::Command::new("cp")
        .args(["-r"])
        .arg(&b)
        .arg(&broken)
        .status()
        .unwrap();
    std::fs::remove_file(broken.join("rig/ur5e_wsg50.urdf")).unwrap();
    let (code, _, err) = r2rgen_in(&elsewhere, &["inspect", "broken"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("setup.toml") && err.contains("rig copy") && err.contains("ur5e_wsg50.urdf"),
        "{err}"
    );
    let elsewhere_rig = d.join("moved_away/rig.toml");
    let setup2 = setup.replace("rig/rig.toml", elsewhere_rig.to_str().unwrap());
    std::fs::write(broken.join("setup.toml"), setup2).unwrap();
    let (code, _, err) = r2rgen_in(&elsewhere, &["inspect", "broken"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("robot") && err.contains("the bundle's own copy"),
        "{err}"
    );
}

#[test]
fn a_rig_of_another_robot_or_no_rig_is_refused_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let rig_path = moved_camera_rig(&d.join("myrig"));
    let rig = rig_path.to_str().unwrap();
    for (args, needles) in [
        (
            vec![
                "sim",
                "record",
                "--task",
                "store_item",
                "--robot",
                rig,
                "--out",
                "x",
            ],
            vec!["--robot", "rig ur5e", "rig.toml", "runs on dual_piper"],
        ),
        (
            vec![
                "sim",
                "record",
                "--robot",
                "/nonexistent/rig.toml",
                "--out",
                "x",
            ],
            vec!["/nonexistent/rig.toml", "neither a built-in rig"],
        ),
        (
            vec!["sim", "record", "--robot", "ur5", "--out", "x"],
            vec!["ur5", "ur5e, piper, dual_piper"],
        ),
        (
            vec!["eval", "fidelity", "--task", "grasp_box", "--robot", rig],
            vec!["runs on dual_piper"],
        ),
    ] {
        let (code, _, err) = r2rgen_in(d, &args);
        assert_eq!(code, 2, "{args:?}: {err}");
        for n in needles {
            assert!(err.contains(n), "{args:?}: no {n:?} in {err}");
        }
        assert!(!d.join("x").exists());
    }
    // a rig file that does not parse names its field
    std::fs::write(d.join("myrig/rig.toml"), "name = \"ur5e\"\narms = 3\n").unwrap();
    let (code, _, err) = r2rgen_in(d, &["sim", "record", "--robot", rig, "--out", "x"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("rig.toml") && err.contains("arms"), "{err}");
}

/// The fidelity `eval fidelity` measures, on the moved camera: the same
/// bounds the built-in rig's test holds (tests/generate.rs), against the
/// sim's truth rendered through the moved camera.
#[test]
fn generated_demos_of_a_user_rig_match_the_truth_its_moved_camera_sees() {
    use r2rgen::augment::{AugmentOptions, Workspace};
    use r2rgen::eval::{FidelityStats, demo_fidelity};
    use r2rgen::generate::{GenerateOptions, Pipeline};
    use r2rgen::parse::{ParseOptions, ParsedSource};
    use r2rgen::sim::SensorModel;
    use r2rgen::sim::record::{RecordOptions, record};
    use r2rgen::sim::task::TaskSpec;
    let tmp = tempfile::tempdir().unwrap();
    let rig = Rig::load(&moved_camera_rig(&tmp.path().join("myrig")), &[]).unwrap();
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let opts = RecordOptions {
        camera: "exterior".into(),
        replays: 1,
        seed: 0,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let bundle = record(&task, rig, &opts, |_| {}).unwrap();
    let dir = tmp.path().join("b");
    bundle.write(&dir).unwrap();
    std::fs::remove_dir_all(tmp.path().join("myrig")).unwrap();
    let b = r2rgen::source::Bundle::read(&dir).unwrap();
    let rig = r2rgen::source::bundle_rig(&dir, &b.setup).unwrap();
    // generation sees the moved camera (the bundle's copy, not the built-in rig)
    let moved = Rig::load(&moved_camera_rig(&tmp.path().join("again")), &[]).unwrap();
    let (dt, dr) = r2rgen::geom::pose_error(
        &exterior_base_from_cam(&rig),
        &exterior_base_from_cam(&moved),
    );
    assert!(dt < 1e-12 && dr < 1e-12, "{dt} m {dr} rad");
    let src = ParsedSource::new(&b, rig, &ParseOptions::default()).unwrap();
    let pipe = Pipeline::new(
        &src,
        GenerateOptions::new(
            AugmentOptions::new(Workspace::of_task(&task), 2, 0),
            "exterior",
        ),
    )
    .unwrap();
    let mut obs = pipe.observer().unwrap();
    let sensor = SensorModel {
        range: src.profile.depth_range,
        ..SensorModel::default()
    };
    let (mut ok, mut all) = (0, Vec::new());
    for spec in pipe.specs() {
        let Ok(g) = pipe.synthesize(&spec, &mut obs).unwrap() else {
            continue;
        };
        let f = demo_fidelity(&task, &src, &pipe, &g, &sensor, 15).unwrap();
        ok += f.success as usize;
        all.push(f);
    }
    let n = all.len();
    assert!(n >= 2, "only {n} demos generated");
    let s = FidelityStats::mean(all.iter().map(|f| &f.sensor));
    let e = FidelityStats::mean(all.iter().map(|f| &f.exact));
    eprintln!(
        "moved camera: success {ok}/{n}, scene {:.2} mm, objects {:.2} mm, objects exact {:.2} mm",
        s.chamfer_mean_mm, s.object_chamfer_mean_mm, e.object_chamfer_mean_mm
    );
    assert!(ok as f64 / n as f64 >= 0.95, "replay success {ok}/{n}");
    assert!(
        s.object_chamfer_mean_mm < 4.0,
        "object-region Chamfer {} mm",
        s.object_chamfer_mean_mm
    );
    assert!(
        e.object_chamfer_mean_mm < 2.5,
        "exact {} mm",
        e.object_chamfer_mean_mm
    );
    assert!(
        s.chamfer_mean_mm < 6.0,
        "scene Chamfer {} mm",
        s.chamfer_mean_mm
    );
}
