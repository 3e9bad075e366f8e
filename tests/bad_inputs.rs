//! Corrupt and hostile inputs: each case builds a broken copy of a sim
//! bundle (or model directory) in a temporary directory and asserts one
//! error naming the file and field, with no hang, no huge allocation and
//! no panic.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use r2rgen::policy::PolicySpec;
use r2rgen::robot::builtin_rig;
use r2rgen::sim::SensorModel;
use r2rgen::sim::record::{RecordOptions, record};
use r2rgen::sim::task::TaskSpec;
use r2rgen::source::Bundle;

/// A written place_bottle bundle (exterior, one replay) in a fresh temp dir.
fn bundle() -> tempfile::TempDir {
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let opts = RecordOptions {
        camera: "exterior".into(),
        replays: 1,
        seed: 0,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let b = record(&task, rig, &opts, |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    b.write(&dir.path().join("b")).unwrap();
    dir
}

/// The reader's error for a broken bundle, after checking that the CLI
/// refuses it the same way: exit 2 and that one line on stderr.
fn read_err(dir: &Path) -> String {
    let e = match Bundle::read(dir) {
        Ok(_) => panic!("{}: a broken bundle was accepted", dir.display()),
        Err(e) => e.to_string(),
    };
    let (code, err) = cli(&["inspect", dir.to_str().unwrap()]);
    assert_eq!(code, 2, "inspect: {err}");
    assert_eq!(
        err.trim_end(),
        format!("error: {e}"),
        "one line naming file and field"
    );
    e
}

#[test]
fn special_files_and_lying_headers_are_refused_without_reading_them() {
    let t = bundle();
    let b = t.path().join("b");
    assert!(Bundle::read(&b).is_ok());
    let ply = b.join("objects/1.ply");
    let good = std::fs::read(&ply).unwrap();
    // a symlink to /dev/zero: once read until memory ran out
    std::fs::remove_file(&ply).unwrap();
    std::os::unix::fs::symlink("/dev/zero", &ply).unwrap();
    let e = read_err(&b);
    assert!(
        e.contains("objects/1.ply") && e.contains("not a regular file"),
        "{e}"
    );
    // a FIFO: once blocked forever on open
    std::fs::remove_file(&ply).unwrap();
    let st = std::process::Command::new("mkfifo")
        .arg(&ply)
        .status()
        .unwrap();
    assert!(st.success());
    let e = read_err(&b);
    assert!(
        e.contains("objects/1.ply") && e.contains("not a regular file"),
        "{e}"
    );
    std::fs::remove_file(&ply).unwrap();
    // a header that claims a billion vertices over a short body
    let text = String::from_utf8_lossy(&good);
    let count = text
        .lines()
        .find(|l| l.starts_with("element vertex"))
        .unwrap()
        .to_string();
    let lying = [
        &good[..text.find(&count).unwrap()],
        b"element vertex 1000000000",
        &good[text.find(&count).unwrap() + count.len()..],
    ]
    .concat();
    std::fs::write(&ply, lying).unwrap();
    let e = read_err(&b);
    assert!(
        e.contains("objects/1.ply") && e.contains("1000000000 vertices"),
        "{e}"
    );
    std::fs::write(&ply, &good).unwrap();
    // the setup as a directory
    let setup = b.join("setup.toml");
    let s = std::fs::read(&setup).unwrap();
    std::fs::remove_file(&setup).unwrap();
    std::fs::create_dir(&setup).unwrap();
    let e = read_err(&b);
    assert!(e.contains("setup.toml"), "{e}");
    std::fs::remove_dir(&setup).unwrap();
    std::fs::write(&setup, s).unwrap();
    assert!(Bundle::read(&b).is_ok(), "the repaired bundle reads again");
}

/// A recording whose state or action holds an absurd value (a recorded
/// action at 1e300 m was accepted) is refused naming the recording, the
/// frame and the value.
#[test]
fn absurd_recorded_states_and_actions_are_refused_naming_the_frame() {
    let t = bundle();
    let good = Bundle::read(&t.path().join("b")).unwrap();
    type Edit = fn(&mut r2rgen::source::bundle::ArmFrame);
    let cases: [(&str, Edit); 5] = [
        ("beyond 1000 m", |a| {
            a.action_base_from_ee.translation.x = 1e300
        }),
        ("beyond 1000 m", |a| a.base_from_ee.translation.z = -5e3),
        ("joint 2", |a| a.joints[2] = 1e300),
        ("action_gripper_width", |a| a.action_gripper_width = 1e300),
        ("gripper_width", |a| a.gripper_width = -0.5),
    ];
    for (k, (what, edit)) in cases.into_iter().enumerate() {
        let mut b = good.clone();
        edit(&mut b.recordings[0].frames[4].arms[0]);
        let dir = t.path().join(format!("bad{k}"));
        b.write(&dir).unwrap();
        let e = read_err(&dir);
        assert!(
            e.contains("recording.mcap") && e.contains("frame 4") && e.contains(what),
            "{what}: {e}"
        );
    }
}

#[test]
fn a_corrupt_recording_is_an_error_naming_it_never_a_panic() {
    let t = bundle();
    let b = t.path().join("b");
    let rec = b.join("recording.mcap");
    let good = std::fs::read(&rec).unwrap();
    // one flipped byte early (record lengths) and one deep inside a chunk
    for at in [100, good.len() / 2, good.len() - 200] {
        let mut bad = good.clone();
        bad[at] ^= 0x5a;
        std::fs::write(&rec, &bad).unwrap();
        eprintln!("flipping byte {at} of {}", good.len());
        let e = read_err(&b);
        assert!(e.contains("recording.mcap"), "byte {at}: {e}");
    }
    // truncated
    std::fs::write(&rec, &good[..good.len() / 3]).unwrap();
    let e = read_err(&b);
    assert!(e.contains("recording.mcap"), "{e}");
    std::fs::write(&rec, &good).unwrap();
    assert!(Bundle::read(&b).is_ok());
}

#[test]
fn paths_read_from_files_stay_inside_their_directory() {
    let t = bundle();
    let b = t.path().join("b");
    let ann = b.join("annotation.json");
    let good = std::fs::read_to_string(&ann).unwrap();
    for bad in ["../../etc/passwd", "/etc/passwd", ""] {
        let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
        v["masks"]["1"] = bad.into();
        std::fs::write(&ann, v.to_string()).unwrap();
        let e = read_err(&b);
        assert!(
            e.contains("annotation.json")
                && e.contains("masks.1")
                && e.contains("inside the bundle"),
            "{bad:?}: {e}"
        );
    }
    // a model directory's graph names
    let m = tempfile::tempdir().unwrap();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny_ur5e");
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("policy.json")).unwrap()).unwrap();
    for (field, edit) in [
        ("unet", "unet"),
        ("encoder", "encoder"),
        ("reduced.int8.unet", "reduced"),
    ] {
        let mut v = spec.clone();
        match edit {
            "reduced" => v["reduced"]["int8"]["unet"] = "../x/unet_int8.onnx".into(),
            k => v[k] = "/tmp/evil.onnx".into(),
        }
        std::fs::write(m.path().join("policy.json"), v.to_string()).unwrap();
        let e = PolicySpec::load(m.path()).unwrap_err().to_string();
        assert!(
            e.contains("policy.json") && e.contains(&format!("field {field}")),
            "{field}: {e}"
        );
    }
}

fn edit_toml(path: &Path, edit: impl FnOnce(&mut toml::Table)) {
    let mut t: toml::Table = std::fs::read_to_string(path).unwrap().parse().unwrap();
    edit(&mut t);
    std::fs::write(path, toml::to_string(&t).unwrap()).unwrap();
}

/// Values that parse but mean nothing: each is refused, naming the file
/// and the field (before, each gave a quiet dataset or none).
#[test]
fn semantically_invalid_bundles_are_refused_naming_file_and_field() {
    let t = bundle();
    let b = t.path().join("b");
    let setup = b.join("setup.toml");
    let good_setup = std::fs::read_to_string(&setup).unwrap();
    type Edit = Box<dyn Fn(&mut toml::Table)>;
    let cases: Vec<(&str, Edit)> = vec![
        (
            "camera.profile.intrinsics",
            Box::new(|t| t["camera"]["profile"]["intrinsics"]["fx"] = 0.0.into()),
        ),
        ("rate_hz", Box::new(|t| t["rate_hz"] = 0.0.into())),
        ("rate_hz", Box::new(|t| t["rate_hz"] = (-5.0).into())),
        ("rate_hz", Box::new(|t| t["rate_hz"] = 1e300.into())),
        (
            "base.world_from_mobile_base",
            Box::new(|t| t["base"]["world_from_mobile_base"][0][3] = 1e300.into()),
        ),
        ("replays", Box::new(|t| t["replays"] = 0.into())),
        ("replays", Box::new(|t| t["replays"] = 7.into())),
        (
            "camera.profile.depth_range",
            Box::new(|t| t["camera"]["profile"]["depth_range"]["max_m"] = 0.1.into()),
        ),
    ];
    for (field, edit) in cases {
        std::fs::write(&setup, &good_setup).unwrap();
        edit_toml(&setup, |t| edit(t));
        let e = read_err(&b);
        assert!(
            e.contains("setup.toml") && e.contains(field),
            "{field}: {e}"
        );
    }
    std::fs::write(&setup, &good_setup).unwrap();
    // masks: empty, the whole image, another object's
    let ann: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.join("annotation.json")).unwrap()).unwrap();
    let ids: Vec<String> = ann["masks"].as_object().unwrap().keys().cloned().collect();
    assert!(ids.len() >= 2, "place_bottle has two objects");
    let mask = |id: &str| b.join(ann["masks"][id].as_str().unwrap());
    let good_mask = std::fs::read(mask(&ids[0])).unwrap();
    let img = |v: u8| {
        let p = mask(&ids[0]);
        let d = r2rgen::source::image::read_png(&p).unwrap();
        r2rgen::source::image::encode_png(
            d.width,
            d.height,
            r2rgen::source::image::PngKind::Grey8,
            &vec![v; d.bytes.len()],
        )
        .unwrap()
    };
    for (bytes, what) in [(img(0), "nothing"), (img(255), "the whole image")] {
        std::fs::write(mask(&ids[0]), bytes).unwrap();
        let e = read_err(&b);
        assert!(e.contains("mask") && e.contains(what), "{e}");
    }
    std::fs::write(mask(&ids[0]), &good_mask).unwrap();
    let other = std::fs::read(mask(&ids[1])).unwrap();
    std::fs::write(mask(&ids[1]), &good_mask).unwrap();
    let e = read_err(&b);
    assert!(e.contains("annotation.json") && e.contains("share"), "{e}");
    std::fs::write(mask(&ids[1]), &other).unwrap();
    // poses for an object that does not exist
    std::fs::create_dir_all(b.join("poses/9")).unwrap();
    let e = read_err(&b);
    assert!(e.contains("poses/9") && e.contains("do not name"), "{e}");
    std::fs::remove_dir(b.join("poses/9")).unwrap();
    // a template of NaN
    let ply = b.join(format!("objects/{}.ply", ids[0]));
    let good_ply = std::fs::read(&ply).unwrap();
    let mut cloud = r2rgen::geom::read_ply(&ply).unwrap();
    for p in cloud.xyz.iter_mut() {
        *p = glam::Vec3::NAN;
    }
    r2rgen::geom::write_ply(&ply, &cloud, r2rgen::geom::PlyFormat::BinaryLittleEndian).unwrap();
    let e = read_err(&b);
    assert!(e.contains(".ply") && e.contains("NaN"), "{e}");
    std::fs::write(&ply, good_ply).unwrap();
    // a pose file whose translation is 1e300 m
    let pose = b.join(format!("poses/{}/000003.txt", ids[0]));
    let good_pose = std::fs::read_to_string(&pose).unwrap();
    let mut rows: Vec<Vec<String>> = good_pose
        .lines()
        .map(|l| l.split_whitespace().map(String::from).collect())
        .collect();
    rows[0][3] = "1e300".into();
    let text: Vec<String> = rows.iter().map(|r| r.join(" ")).collect();
    std::fs::write(&pose, text.join("\n")).unwrap();
    let e = read_err(&b);
    assert!(
        e.contains("000003.txt") && e.contains("frame 3") && e.contains("beyond 1000 m"),
        "{e}"
    );
    std::fs::write(&pose, good_pose).unwrap();
    assert!(Bundle::read(&b).is_ok(), "the repaired bundle reads again");
}

fn cli(args: &[&str]) -> (i32, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// Mistakes only the rig or the task reveals: `inspect` refuses what
/// `generate` would (one validation), with exit 2.
#[test]
fn inspect_and_generate_refuse_a_bundle_the_rig_or_task_contradicts() {
    let t = bundle();
    let b = t.path().join("b");
    let bs = b.to_str().unwrap();
    let (code, err) = cli(&["inspect", bs]);
    assert_eq!(code, 0, "{err}");
    // a task of the other rig
    let (code, err) = cli(&[
        "generate",
        "--source",
        bs,
        "--task",
        "grasp_box",
        "--out",
        t.path().join("o.zarr").to_str().unwrap(),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("grasp_box") && err.contains("dual_piper"),
        "{err}"
    );
    let setup = b.join("setup.toml");
    let good = std::fs::read_to_string(&setup).unwrap();
    // an exterior recording declared as a wrist camera's
    edit_toml(&setup, |t| t["camera"]["setup"] = "wrist".into());
    for args in [
        vec!["inspect", bs],
        vec!["generate", "--source", bs, "--out", "/tmp/never.zarr"],
    ] {
        let (code, err) = cli(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains("camera.setup"), "{err}");
    }
    std::fs::write(&setup, &good).unwrap();
    // processing values generation would ignore
    edit_toml(&setup, |t| {
        t["camera"]["profile"]["processing"]["points"] = 1024.into()
    });
    let (code, err) = cli(&["inspect", bs]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("camera.profile.processing"), "{err}");
    std::fs::write(&setup, &good).unwrap();
    assert!(!Path::new("/tmp/never.zarr").exists());
}

/// A run in which every candidate is rejected writes nothing and says why
/// (exit 1: a valid request without a solution), instead of an empty dataset.
#[test]
fn a_run_that_writes_no_demo_fails_naming_the_reasons() {
    let t = bundle();
    let b = t.path().join("b");
    let task = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tasks/place_bottle.toml"),
    )
    .unwrap();
    // both objects' regions 3 m away: nothing is reachable
    let far = task
        .replace("x = [-0.30, -0.10]", "x = [2.9, 3.0]")
        .replace("x = -0.20,", "x = 2.95,")
        .replace("x = [-0.28, -0.08]", "x = [3.2, 3.3]")
        .replace("x = -0.18,", "x = 3.25,");
    assert_ne!(far, task);
    let tp = t.path().join("far.toml");
    std::fs::write(&tp, far).unwrap();
    let out = t.path().join("o.zarr");
    let (code, err) = cli(&[
        "generate",
        "--source",
        b.to_str().unwrap(),
        "--task",
        tp.to_str().unwrap(),
        "--layouts",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("no demo written") && err.contains("unreachable"),
        "{err}"
    );
    let left: Vec<_> = std::fs::read_dir(t.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("o.zarr"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn an_unknown_field_in_policy_json_is_refused() {
    let m = tempfile::tempdir().unwrap();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny_ur5e");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("policy.json")).unwrap()).unwrap();
    v["scheduler"]["clip_sampel"] = true.into();
    std::fs::write(m.path().join("policy.json"), v.to_string()).unwrap();
    let e = PolicySpec::load(m.path()).unwrap_err().to_string();
    assert!(
        e.contains("policy.json") && e.contains("clip_sampel"),
        "{e}"
    );
}

/// A model's live preprocessing outside what a camera can deliver is
/// refused naming the field (`preprocess.near_m = -1` was accepted).
#[test]
fn a_models_preprocessing_out_of_range_is_refused_naming_the_field() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny_ur5e");
    let base: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("policy.json")).unwrap()).unwrap();
    for (key, value, field) in [
        ("near_m", -1.0, "preprocess.near_m/far_m"),
        ("far_m", 1e9, "preprocess.far_m"),
        ("far_m", 0.1, "preprocess.near_m/far_m"),
        ("voxel_m", 0.0, "preprocess.voxel_m"),
        ("voxel_m", 3.0, "preprocess.voxel_m"),
        ("num_points", 1e8, "preprocess.num_points"),
    ] {
        let m = tempfile::tempdir().unwrap();
        let mut v = base.clone();
        v["preprocess"][key] = if key == "num_points" {
            (value as u64).into()
        } else {
            value.into()
        };
        std::fs::write(m.path().join("policy.json"), v.to_string()).unwrap();
        let e = PolicySpec::load(m.path()).unwrap_err().to_string();
        assert!(
            e.contains("policy.json") && e.contains(field),
            "{key} = {value}: {e}"
        );
    }
}

// ---- one guarded reader for every file (issue 48): a FIFO, a symlink to
// /dev/zero or a metadata file that lies about its array's size is refused
// with one line naming the file, at once, never read until memory runs out
// or blocked on forever

/// Longest a refusal may take: every case here is refused before a byte of
/// the hostile file is read, in milliseconds; the margin is for a loaded CI.
const LIMIT: Duration = Duration::from_secs(60);

/// The three hostile stand-ins for a file at `path`: a symlink to
/// `/dev/zero` (endless), a FIFO nobody writes (blocks an open) and a
/// directory.
#[derive(Debug, Clone, Copy)]
enum Hostile {
    Zero,
    Fifo,
    Dir,
}

const ALL: [Hostile; 3] = [Hostile::Zero, Hostile::Fifo, Hostile::Dir];

fn make(path: &Path, h: Hostile) {
    let _ = std::fs::remove_file(path);
    let _ = std::fs::remove_dir_all(path);
    match h {
        Hostile::Zero => std::os::unix::fs::symlink("/dev/zero", path).unwrap(),
        Hostile::Fifo => {
            let st = std::process::Command::new("mkfifo")
                .arg(path)
                .status()
                .unwrap();
            assert!(st.success(), "mkfifo {}", path.display());
        }
        Hostile::Dir => std::fs::create_dir(path).unwrap(),
    }
}

/// Runs the CLI with `args`, killed after [`LIMIT`]; returns the exit code
/// and stderr. A command still running at the limit fails the test.
fn cli_bounded(args: &[&str]) -> (i32, String) {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            let mut err = String::new();
            use std::io::Read;
            child
                .stderr
                .take()
                .unwrap()
                .read_to_string(&mut err)
                .unwrap();
            return (st.code().unwrap_or(-1), err);
        }
        if t0.elapsed() > LIMIT {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "r2rgen {args:?} still running after {LIMIT:?}: blocked or reading without bound"
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs `f` on a thread and fails the test if it has not returned within
/// [`LIMIT`] (a blocked open leaves that thread behind; the test fails).
fn bounded<T: Send + 'static>(what: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(LIMIT).unwrap_or_else(|_| {
        panic!("{what}: not returned after {LIMIT:?}: blocked or reading without bound")
    })
}

/// The CLI's refusal of a hostile `file` in `args`: exit 2, within the
/// limit, one line that names the file and says why.
fn refused(args: &[&str], file: &Path, h: Hostile) {
    let (code, err) = cli_bounded(args);
    assert_eq!(code, 2, "{args:?} with {h:?}: {err}");
    let err = err.trim_end();
    assert!(
        !err.contains('\n'),
        "{args:?} with {h:?}: one line, got {err}"
    );
    let name = file.file_name().unwrap().to_string_lossy().into_owned();
    assert!(
        err.contains(&name),
        "{args:?} with {h:?}: the error names {name}: {err}"
    );
}

#[test]
fn config_task_rig_and_log_arguments_that_are_not_regular_files_are_refused_at_once() {
    let t = tempfile::tempdir().unwrap();
    let z = t.path().join("z.toml");
    let log = t.path().join("episode_0000.mcap");
    for h in ALL {
        make(&z, h);
        let zs = z.to_str().unwrap();
        refused(&["deploy", "--config", zs], &z, h);
        refused(&["deploy", "--task", zs], &z, h);
        refused(&["generate", "--task", zs], &z, h);
        refused(&["robot", "info", "--robot", zs], &z, h);
        make(&log, h);
        refused(&["deploy", "--replay", log.to_str().unwrap()], &log, h);
    }
}

#[test]
fn library_loaders_refuse_special_files_naming_them() {
    let t = tempfile::tempdir().unwrap();
    for h in ALL {
        let p = t.path().join("f.toml");
        make(&p, h);
        type Load = fn(&Path) -> Result<(), String>;
        let loaders: [(&str, Load); 6] = [
            ("DeployConfig::load", |p| {
                r2rgen::runtime::config::DeployConfig::load(p)
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
            ("SiteConfig::load", |p| {
                r2rgen::service::SiteConfig::load(p)
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
            ("CameraProfile::load", |p| {
                r2rgen::camera::CameraProfile::load(p)
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
            ("RobotModel::load", |p| {
                r2rgen::robot::RobotModel::load(p)
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
            ("Rig::load", |p| {
                r2rgen::robot::Rig::load(p, &[])
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
            ("CloudTask::load", |p| {
                r2rgen::source::cloud::CloudTask::load(p.to_str().unwrap())
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
        ];
        for (what, load) in loaders {
            let q: PathBuf = p.clone();
            let e = bounded(what, move || load(&q))
                .expect_err(&format!("{what}: a {h:?} was accepted"));
            assert!(
                e.contains("f.toml"),
                "{what} with {h:?}: names the file: {e}"
            );
        }
    }
}

#[test]
fn a_rig_whose_urdf_is_a_fifo_is_refused_naming_the_urdf() {
    let t = tempfile::tempdir().unwrap();
    let dir = t.path();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("robots/ur5e");
    for f in ["rig.toml", "ur5e_wsg50.urdf", "mobile_base.urdf"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    assert!(r2rgen::robot::Rig::load(&dir.join("rig.toml"), &[]).is_ok());
    for h in ALL {
        let urdf = dir.join("ur5e_wsg50.urdf");
        make(&urdf, h);
        let rig = dir.join("rig.toml");
        let e = bounded("Rig::load", move || {
            r2rgen::robot::Rig::load(&rig, &[])
                .map(drop)
                .map_err(|e| e.to_string())
        })
        .expect_err("a rig with a hostile URDF was accepted");
        assert!(e.contains("ur5e_wsg50.urdf"), "{h:?}: {e}");
    }
}

/// A minimal iDP3 zarr by hand (uncompressed chunks): state, action and
/// point cloud with `frames` declared frames and only chunk 0 on disk.
fn lying_zarr(dir: &Path, declared: u64) {
    let meta = |shape: &[u64], chunks: &[u64], dtype: &str| {
        serde_json::json!({
            "zarr_format": 2, "shape": shape, "chunks": chunks, "dtype": dtype,
            "compressor": null, "fill_value": 0, "order": "C", "filters": null
        })
        .to_string()
    };
    let write = |rel: &str, bytes: &[u8]| {
        let p = dir.join(rel);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, bytes).unwrap();
    };
    for g in ["", "data/", "meta/"] {
        write(&format!("{g}.zgroup"), br#"{"zarr_format": 2}"#);
    }
    for name in ["state", "action"] {
        write(
            &format!("data/{name}/.zarray"),
            meta(&[declared, 7], &[100, 7], "<f4").as_bytes(),
        );
        write(&format!("data/{name}/0.0"), &vec![0u8; 100 * 7 * 4]);
    }
    write(
        "data/point_cloud/.zarray",
        meta(&[declared, 4, 6], &[100, 4, 6], "<f4").as_bytes(),
    );
    write("data/point_cloud/0.0.0", &vec![0u8; 100 * 4 * 6 * 4]);
    write(
        "meta/episode_ends/.zarray",
        meta(&[1], &[1], "<i8").as_bytes(),
    );
    write("meta/episode_ends/0", &declared.to_le_bytes());
}

#[test]
fn a_zarr_whose_shape_claims_more_frames_than_its_chunks_hold_is_refused_at_once() {
    let t = tempfile::tempdir().unwrap();
    // the honest one first: 100 frames in one chunk reads back
    let ok = t.path().join("ok.zarr");
    lying_zarr(&ok, 100);
    let s = r2rgen::dataset::zarr::summarize(&ok).unwrap();
    assert_eq!((s.frames, s.episodes), (100, 1));
    assert!(r2rgen::dataset::zarr::DatasetReader::open(&ok).is_ok());
    // 10^15 frames over that one chunk: once spun for minutes in `inspect`
    let z = t.path().join("z.zarr");
    lying_zarr(&z, 1_000_000_000_000_000);
    let (code, err) = cli_bounded(&["inspect", z.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("chunk 1.0") && err.contains("missing") && err.contains("z.zarr"),
        "{err}"
    );
    let e = r2rgen::dataset::zarr::DatasetReader::open(&z)
        .unwrap_err()
        .to_string();
    assert!(e.contains("chunk 1.0") && e.contains("missing"), "{e}");
    // metadata that is a FIFO or endless is refused before zarr opens it
    for h in ALL {
        let meta = ok.join("data/action/.zarray");
        make(&meta, h);
        let d = ok.clone();
        let e = bounded("summarize", move || {
            r2rgen::dataset::zarr::summarize(&d)
                .map(drop)
                .map_err(|e| e.to_string())
        })
        .expect_err("hostile metadata accepted");
        assert!(e.contains("data/action/.zarray"), "{h:?}: {e}");
        let d = ok.clone();
        let e = bounded("DatasetReader::open", move || {
            r2rgen::dataset::zarr::DatasetReader::open(&d)
                .map(drop)
                .map_err(|e| e.to_string())
        })
        .expect_err("hostile metadata accepted");
        assert!(e.contains("data/action/.zarray"), "{h:?}: {e}");
    }
}

#[test]
fn a_model_whose_graph_is_a_fifo_endless_or_empty_is_refused_naming_the_graph() {
    use r2rgen::policy::{BackendKind, LoadOptions, Policy, Precision};
    let t = tempfile::tempdir().unwrap();
    let dir = t.path().join("m");
    std::fs::create_dir(&dir).unwrap();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny_ur5e");
    for f in ["policy.json", "encoder.onnx", "unet.onnx"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let opts = || LoadOptions {
        backend: BackendKind::Tract,
        threads: 1,
        precision: Precision::Float32,
        ..LoadOptions::default()
    };
    // the intact copy gets past the file checks (it loads where the
    // backend is built in; without it, the refusal names the backend)
    if let Err(e) = Policy::load(&dir, opts()) {
        let e = e.to_string();
        assert!(!e.contains(".onnx"), "the intact copy: {e}");
    }
    for graph in ["encoder.onnx", "unet.onnx"] {
        let good = std::fs::read(dir.join(graph)).unwrap();
        for h in ALL {
            make(&dir.join(graph), h);
            let d = dir.clone();
            let e = bounded("Policy::load", move || {
                Policy::load(&d, opts())
                    .map(drop)
                    .map_err(|e| e.to_string())
            })
            .expect_err("a hostile graph was accepted");
            assert!(
                e.contains(graph) && e.contains("not a regular file"),
                "{graph} {h:?}: {e}"
            );
        }
        let _ = std::fs::remove_dir_all(dir.join(graph));
        std::fs::write(dir.join(graph), b"").unwrap();
        let e = Policy::load(&dir, opts())
            .map(drop)
            .unwrap_err()
            .to_string();
        assert!(e.contains(graph) && e.contains("empty"), "{graph}: {e}");
        std::fs::write(dir.join(graph), good).unwrap();
    }
}

/// A write that fails under the dataset (a full disk, a lost mount; here a
/// file where the chunk directory should be) names the output's path, not
/// only the array's.
#[test]
fn a_failed_dataset_write_names_the_output() {
    use r2rgen::dataset::ZarrWriter;
    use r2rgen::dataset::zarr::Codec;
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("out.zarr");
    let mut w = ZarrWriter::create(&out, 2, 1, Codec::default(), false).unwrap();
    let chunks = w.partial_path().join("data/state");
    let _ = std::fs::remove_dir_all(&chunks);
    std::fs::write(&chunks, b"in the way").unwrap();
    let frames = 100;
    let e = w
        .push_episode(
            frames,
            &vec![0.0; frames * 12],
            &vec![0.0; frames],
            &vec![0.0; frames],
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("out.zarr.partial/data/state"), "{e}");
}
