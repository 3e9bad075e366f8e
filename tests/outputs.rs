//! `r2rgen generate`'s outputs: nothing destroyed, nothing mixed, nothing
//! half-written. `--force` replaces only a dataset r2rgen wrote; two runs
//! to one output cannot both write; an interrupted or failed run leaves no
//! `.partial`; a bad output path is refused before any work (exit 2).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_r2rgen"));
    c.env_remove("ROS_PACKAGE_PATH");
    c
}

fn r2rgen_in(dir: &Path, args: &[&str]) -> (i32, String) {
    let out = bin().current_dir(dir).args(args).output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// Names in `dir` (sorted), to assert that nothing was added or removed.
fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// A small sim bundle (place_bottle, exterior, one replay) in `dir/name`.
fn bundle(dir: &Path, name: &str) -> PathBuf {
    let b = dir.join(name);
    let (code, err) = r2rgen_in(
        dir,
        &[
            "sim",
            "record",
            "--task",
            "place_bottle",
            "--replays",
            "1",
            "--out",
            b.to_str().unwrap(),
        ],
    );
    assert_eq!(code, 0, "{err}");
    b
}

/// Regular files under `dir`, recursively.
fn listing_files(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| if p.is_dir() { listing_files(&p) } else { 1 })
        .sum()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let t = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &t);
        } else {
            std::fs::copy(&p, &t).unwrap();
        }
    }
}

fn leftovers(dir: &Path) -> Vec<String> {
    listing(dir)
        .into_iter()
        .filter(|n| n.contains(".partial") || n.contains(".lock") || n.contains(".old-"))
        .collect()
}

#[test]
fn force_replaces_only_a_dataset_r2rgen_wrote() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    // a directory of someone's files
    let thesis = d.join("thesis");
    std::fs::create_dir(&thesis).unwrap();
    std::fs::write(thesis.join("thesis.txt"), "four years").unwrap();
    let (code, err) = r2rgen_in(d, &["generate", "--out", "thesis", "--force"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("not a dataset r2rgen wrote"), "{err}");
    assert_eq!(listing(&thesis), ["thesis.txt"]);
    // a regular file, refused before any work (no recording, nothing beside it)
    std::fs::write(d.join("notes.zarr"), "x").unwrap();
    let (code, err) = r2rgen_in(d, &["generate", "--out", "notes.zarr", "--force"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        !err.contains("recording"),
        "refused after work began: {err}"
    );
    assert_eq!(std::fs::read_to_string(d.join("notes.zarr")).unwrap(), "x");
    // a path under a regular file cannot be created: exit 2, not 1
    let (code, err) = r2rgen_in(d, &["generate", "--out", "notes.zarr/out.zarr"]);
    assert_eq!(code, 2, "{err}");
    assert!(leftovers(d).is_empty(), "{:?}", leftovers(d));
    // the source bundle itself, and a path inside it
    let src = bundle(d, "src");
    let before = listing(&src);
    for out in ["src", "src/out.zarr"] {
        let (code, err) = r2rgen_in(d, &["generate", "--source", "src", "--out", out, "--force"]);
        assert_eq!(code, 2, "{out}: {err}");
        assert!(err.contains("source bundle"), "{err}");
        assert_eq!(listing(&src), before, "{out}: the bundle changed");
    }
    // without --out the dataset is named after the source; a second run is
    // refused, --force replaces it (it is r2rgen's own)
    let args = ["generate", "--source", "src", "--layouts", "1"];
    let (code, err) = r2rgen_in(d, &args);
    assert_eq!(code, 0, "{err}");
    let out = d.join("generated/src_seed0.zarr");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["format"], "r2rgen-dataset");
    let written = report["written"].as_u64().unwrap() as usize;
    assert_eq!(report["demo_transforms"].as_array().unwrap().len(), written);
    assert_eq!(report["demos"].as_array().unwrap().len(), written);
    assert!(report["timings"]["parse_s"].as_f64().unwrap() > 0.0);
    assert!(report["timings"]["thread_sum_observe_s"].as_f64().is_some());
    // inspect reads it as a training script would: shapes, ranges, shape_meta
    let o = bin()
        .current_dir(d)
        .args(["inspect", "generated/src_seed0.zarr"])
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["summary"]["frames"], report["frames"]);
    assert_eq!(v["summary"]["episodes"], report["written"]);
    assert_eq!(v["summary"]["dims"], 7);
    assert_eq!(v["summary"]["point_cloud"], serde_json::json!([4096, 6]));
    let shape_meta = v["idp3_shape_meta"].as_str().unwrap();
    assert!(
        shape_meta.contains("agent_pos:\n      shape: [7]"),
        "{shape_meta}"
    );
    assert!(
        shape_meta.contains("action:\n    shape: [7]"),
        "{shape_meta}"
    );
    for col in 3..6 {
        let r = &v["summary"]["state_range"][col];
        let (lo, hi) = (r[0].as_f64().unwrap(), r[1].as_f64().unwrap());
        assert!(
            lo <= hi && lo > -2.9 && hi < 2.9,
            "rotvec column {col}: {lo}..{hi}"
        );
    }
    assert_eq!(
        v["summary"]["integrity"]["verified"]["files"],
        listing_files(&out.join("data")) + listing_files(&out.join("meta")) + 1,
        "every array file and the root .zgroup are checked: {v}"
    );
    // damage that decodes: inspect refuses it by the file's CRC-32
    let damage = |name: &str, edit: &dyn Fn(&Path)| -> (i32, String) {
        let copy = d.join(name);
        copy_dir(&out, &copy);
        edit(&copy);
        r2rgen_in(d, &["inspect", name])
    };
    let flip = |dir: &Path| {
        let chunk = dir.join("data/state/0.0");
        let mut b = std::fs::read(&chunk).unwrap();
        let k = b.len() - 5;
        b[k] ^= 0x10;
        std::fs::write(&chunk, b).unwrap();
    };
    let (code, err) = damage("flipped.zarr", &flip);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("flipped.zarr/data/state/0.0") && err.contains("CRC-32"),
        "{err}"
    );
    let (code, err) = damage("holed.zarr", &|dir| {
        std::fs::remove_file(dir.join("data/point_cloud/0.0.0")).unwrap()
    });
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("holed.zarr/data/point_cloud/0.0.0") && err.contains("missing"),
        "{err}"
    );
    // without digests (another program's zarr) a hole is still found, and
    // inspect says what it could not check
    let (code, err) = damage("bare.zarr", &|dir| {
        std::fs::remove_file(dir.join("digests.json")).unwrap();
        std::fs::remove_file(dir.join("data/point_cloud/0.0.0")).unwrap()
    });
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("chunk 0.0.0") && err.contains("missing"),
        "{err}"
    );
    let (code, err) = damage("unchecked.zarr", &|dir| {
        std::fs::remove_file(dir.join("digests.json")).unwrap()
    });
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("no digests.json"), "{err}");
    // a mistyped path is named as such, not as a bundle missing setup.toml
    let (code, err) = r2rgen_in(d, &["inspect", "generated/nope.zarr"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("generated/nope.zarr: no such file or directory"),
        "{err}"
    );
    for name in ["flipped.zarr", "holed.zarr", "bare.zarr", "unchecked.zarr"] {
        std::fs::remove_dir_all(d.join(name)).unwrap();
    }
    let (code, err) = r2rgen_in(d, &args);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("already exists"), "{err}");
    std::fs::write(out.join("marker"), "old").unwrap();
    // the replacement is written in another rotation layout: --rotation
    // reaches the rows (3 + 6 + 1 columns) and the shape_meta
    let (code, err) = r2rgen_in(
        d,
        &[&args[..], &["--force", "--rotation", "rot6d"]].concat(),
    );
    assert_eq!(code, 0, "{err}");
    assert!(!out.join("marker").exists(), "the old dataset was replaced");
    assert!(out.join("report.json").is_file());
    let o = bin()
        .current_dir(d)
        .args(["inspect", "generated/src_seed0.zarr"])
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["summary"]["dims"], 10, "{v}");
    for col in 3..9 {
        let r = &v["summary"]["state_range"][col];
        let (lo, hi) = (r[0].as_f64().unwrap(), r[1].as_f64().unwrap());
        assert!(
            lo >= -1.0001 && hi <= 1.0001,
            "rot6d column {col}: {lo}..{hi}"
        );
    }
    let (code, err) = r2rgen_in(
        d,
        &[&args[..], &["--force", "--rotation", "euler"]].concat(),
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("euler"), "{err}");
    assert!(
        leftovers(&d.join("generated")).is_empty(),
        "{:?}",
        leftovers(&d.join("generated"))
    );
}

fn wait_for(path: &Path, child: &mut Child) {
    let t0 = Instant::now();
    while !path.exists() {
        if let Some(status) = child.try_wait().unwrap() {
            panic!(
                "the run ended ({status}) before {} appeared",
                path.display()
            );
        }
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "{} never appeared",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_second_run_is_locked_out_and_signals_leave_nothing_half_written() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    bundle(d, "src");
    for signal in ["-INT", "-TERM"] {
        let mut a = bin()
            .current_dir(d)
            .args([
                "generate",
                "--source",
                "src",
                "--out",
                "x.zarr",
                "--layouts",
                "6",
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // the lock is taken first, the partial dataset once generation starts
        wait_for(&d.join("x.zarr.lock"), &mut a);
        let (code, err) = r2rgen_in(
            d,
            &["generate", "--source", "src", "--out", "x.zarr", "--force"],
        );
        assert_eq!(code, 2, "{err}");
        assert!(err.contains("another run is writing"), "{err}");
        wait_for(&d.join("x.zarr.partial"), &mut a);
        let k = Command::new("kill")
            .args([signal, &a.id().to_string()])
            .status()
            .unwrap();
        assert!(k.success());
        let out = a.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(130), "{signal}: {err}");
        assert!(err.contains("interrupted"), "{err}");
        assert!(
            !d.join("x.zarr").exists(),
            "{signal}: a dataset was written"
        );
        assert!(leftovers(d).is_empty(), "{signal}: {:?}", leftovers(d));
    }
}
