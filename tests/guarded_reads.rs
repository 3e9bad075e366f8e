//! Every file r2rgen reads goes through one guarded reader: a FIFO, a
//! symlink to `/dev/zero` or a metadata file that lies about its array's
//! size is refused with one line naming the file, at once, never read
//! until memory runs out or blocked on forever (issue 48's first family).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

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
fn cli(args: &[&str]) -> (i32, String) {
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
    let (code, err) = cli(args);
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
    let (code, err) = cli(&["inspect", z.to_str().unwrap()]);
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
