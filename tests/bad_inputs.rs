//! Corrupt and hostile inputs: each case builds a broken copy of a sim
//! bundle (or model directory) in a temporary directory and asserts one
//! error naming the file and field, with no hang, no huge allocation and
//! no panic.

use std::path::Path;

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

fn read_err(dir: &Path) -> String {
    match Bundle::read(dir) {
        Ok(_) => panic!("{}: a broken bundle was accepted", dir.display()),
        Err(e) => e.to_string(),
    }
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
