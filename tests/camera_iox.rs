//! The camera service over iceoryx2 shared memory (feature `iceoryx2`):
//! the replay publisher (`r2rgen camera publish`, another process) and the
//! Python Femto Bolt publisher (`tools/femto_bolt_publish.py --synthetic`)
//! against the runtime's camera driver, frame for frame and byte for byte;
//! a slow reader, malformed frames, the wrong camera, no publisher. Every
//! test has its own iceoryx2 root and file prefix, removed afterwards.
#![cfg(feature = "iceoryx2")]

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use r2rgen::camera::{DepthImage, PinholeIntrinsics, builtin_profile};
use r2rgen::drivers::iox::{
    FLAG_COLOUR_REGISTERED, FrameHeader, FramePublisher, IoxCamera, IoxCameraConfig, IoxConfig,
    WIRE_VERSION, monotonic_ns,
};
use r2rgen::drivers::{CameraDriver, DriverError, WallClock};
use r2rgen::robot::builtin_rig;
use r2rgen::sim::SensorModel;
use r2rgen::sim::record::{RecordOptions, record};
use r2rgen::sim::task::TaskSpec;

/// A private iceoryx2 root and prefix; its files go with it.
struct Private {
    iox: IoxConfig,
    _dir: tempfile::TempDir,
}

impl Private {
    fn new(service: &str) -> Self {
        static N: AtomicUsize = AtomicUsize::new(0);
        let dir = tempfile::tempdir().unwrap();
        let n = N.fetch_add(1, Ordering::Relaxed);
        Self {
            iox: IoxConfig {
                service: service.into(),
                root: Some(dir.path().join("iox")),
                prefix: Some(format!("r2rt{}_{n}_", std::process::id())),
            },
            _dir: dir,
        }
    }

    fn camera(&self, camera: Option<&str>, size: Option<(u32, u32)>) -> IoxCamera {
        IoxCamera::new(
            IoxCameraConfig {
                iox: self.iox.clone(),
                camera: camera.map(String::from),
                size,
                connect_timeout: Duration::from_secs(20),
                frame_timeout: Duration::from_secs(5),
                poll: Duration::from_micros(200),
            },
            Box::new(WallClock::default()),
        )
    }

    fn shm_files(&self) -> usize {
        let p = self.iox.prefix.clone().unwrap();
        std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.flatten()
                    .filter(|e| e.file_name().to_string_lossy().starts_with(&p))
                    .count()
            })
            .unwrap_or(0)
    }
}

impl Drop for Private {
    fn drop(&mut self) {
        self.iox.remove_files();
    }
}

/// A child process killed when the test ends, however it ends.
struct Reaped(Child);
impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn nfov() -> PinholeIntrinsics {
    builtin_profile("femto_bolt_nfov").unwrap().intrinsics
}

fn depth_of(f: &r2rgen::drivers::CameraFrame) -> &[u16] {
    match &f.depth {
        DepthImage::Millimetres { data, .. } => data,
        DepthImage::Metres { .. } => panic!("depth in metres"),
    }
}

#[test]
fn replay_publisher_in_another_process_delivers_the_recording_byte_for_byte() {
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let opts = RecordOptions {
        camera: "exterior".into(),
        replays: 1,
        seed: 3,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let bundle = record(&task, rig, &opts, |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let bdir = dir.path().join("bundle");
    bundle.write(&bdir).unwrap();
    let frames = &bundle.recordings[0].frames;
    let n = frames.len();
    assert!(n > 10, "{n} frames");

    let p = Private::new("r2rgen/camera/exterior");
    let child = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(["camera", "publish", "--bundle"])
        .arg(&bdir)
        .args(["--rate", "50", "--wait-subscriber", "30", "--iox-root"])
        .arg(p.iox.root.as_ref().unwrap())
        .args(["--iox-prefix", p.iox.prefix.as_ref().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut child = Reaped(child);
    let mut cam = p.camera(Some("exterior"), Some((640, 576)));
    let info = cam.start().unwrap();
    let k = &bundle.setup.camera.profile.intrinsics;
    assert_eq!(info.name, "exterior");
    assert_eq!(info.profile, bundle.setup.camera.profile.name);
    assert_eq!(info.intrinsics, *k);
    assert_eq!(info.rate_hz, 50.0);
    let mut seen = vec![false; n];
    let mut last = None;
    loop {
        let f = cam.next_frame().unwrap();
        let s = f.seq as usize;
        assert!(s < n, "seq {s} of {n}");
        assert!(last.is_none_or(|l| s > l), "seq {s} after {last:?}");
        last = Some(s);
        let want = &frames[s];
        assert_eq!(f.depth.size(), (k.width, k.height), "frame {s}");
        assert!(
            depth_of(&f) == want.depth_mm.as_slice(),
            "frame {s}: depth differs"
        );
        assert_eq!(
            f.colour.as_ref(),
            Some(&want.colour),
            "frame {s}: colour differs"
        );
        seen[s] = true;
        if s == n - 1 {
            break;
        }
    }
    let st = cam.stats();
    let delivered = seen.iter().filter(|v| **v).count() as u64;
    assert_eq!(st.delivered, delivered);
    assert_eq!(delivered + st.lost + st.superseded, n as u64, "{st:?}");
    assert_eq!((st.malformed, st.restarts, st.colour_dropped), (0, 0, 0));
    // at 50 Hz a polling reader keeps up (a loaded CI machine may miss a few)
    assert!(
        delivered as usize * 10 >= n * 9,
        "{delivered} of {n}: {st:?}"
    );
    cam.stop().unwrap();
    let out = child.0.wait_with_output_ref();
    assert!(out.0.success(), "publisher: {}", out.2);
    let summary: serde_json::Value = serde_json::from_str(&out.1).unwrap();
    assert_eq!(summary["frames_sent"], n as u64);
    assert_eq!(summary["camera"], "exterior");
    assert_eq!(summary["colour_registered"], true);
    assert_eq!(summary["bytes_per_frame"], 640 * 576 * 5);
    drop(cam);
    drop(child);
    assert!(p.shm_files() > 0 || p.iox.root.as_ref().unwrap().exists());
    let iox = p.iox.clone();
    drop(p);
    assert!(!iox.root.unwrap().exists(), "root left behind");
}

trait WaitRef {
    fn wait_with_output_ref(&mut self) -> (std::process::ExitStatus, String, String);
}
impl WaitRef for Child {
    fn wait_with_output_ref(&mut self) -> (std::process::ExitStatus, String, String) {
        use std::io::Read;
        let (mut o, mut e) = (String::new(), String::new());
        if let Some(s) = self.stdout.as_mut() {
            s.read_to_string(&mut o).unwrap();
        }
        if let Some(s) = self.stderr.as_mut() {
            s.read_to_string(&mut e).unwrap();
        }
        (self.wait().unwrap(), o, e)
    }
}

fn header(seq: u64, k: &PinholeIntrinsics, colour: (u32, u32), registered: bool) -> FrameHeader {
    FrameHeader::new(
        "head",
        "femto_bolt_nfov",
        k,
        30.0,
        seq,
        monotonic_ns(),
        colour,
        registered,
    )
}

fn pattern(k: &PinholeIntrinsics, seq: u64) -> Vec<u16> {
    (0..k.width * k.height)
        .map(|i| (i as u64 * 3 + seq) as u16 % 4000)
        .collect()
}

#[test]
fn a_slow_reader_gets_the_newest_frame_and_counts_what_it_missed() {
    let p = Private::new("r2rgen/camera/head");
    let k = nfov();
    let publisher = FramePublisher::create(&p.iox, 2 * 640 * 576).unwrap();
    let clock = WallClock::default();
    std::thread::sleep(Duration::from_millis(50));
    let mut cam = IoxCamera::new(
        IoxCameraConfig {
            iox: p.iox.clone(),
            camera: Some("head".into()),
            size: Some((640, 576)),
            connect_timeout: Duration::from_secs(20),
            frame_timeout: Duration::from_millis(300),
            poll: Duration::from_micros(200),
        },
        Box::new(clock.clone()),
    );
    std::thread::scope(|s| {
        s.spawn(|| {
            // frame 0 until the camera has started and taken it
            for _ in 0..200 {
                if publisher.subscribers() > 0 {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            publisher
                .send(&header(0, &k, (0, 0), false), &pattern(&k, 0), &[])
                .unwrap();
        });
        cam.start().unwrap();
    });
    // the loop is busy: ten frames arrive meanwhile (the service keeps 2)
    for seq in 1..=10 {
        publisher
            .send(&header(seq, &k, (0, 0), false), &pattern(&k, seq), &[])
            .unwrap();
    }
    let f = cam.next_frame().unwrap();
    assert_eq!(f.seq, 10, "the newest frame, not the oldest");
    assert!(depth_of(&f) == pattern(&k, 10).as_slice());
    assert_eq!(f.colour, None);
    let st = cam.stats();
    // 0 (kept by start) and 9 superseded, 1..=8 overwritten in the service
    assert_eq!((st.delivered, st.superseded, st.lost), (1, 2, 8), "{st:?}");
    // its stamp is on the loop's clock: as old as the frame (sent just now)
    let age_ms = (clock.now_ns() as i128 - f.stamp_ns as i128) as f64 / 1e6;
    assert!((0.0..2_000.0).contains(&age_ms), "{age_ms}");
    // nothing new: it waits for the next frame, then times out
    let e = cam.next_frame().unwrap_err();
    assert!(matches!(e, DriverError::Timeout { .. }), "{e}");
    publisher
        .send(&header(11, &k, (0, 0), false), &pattern(&k, 11), &[])
        .unwrap();
    assert_eq!(cam.next_frame().unwrap().seq, 11);
    // a restarted camera process starts again from 0: delivered, counted
    publisher
        .send(&header(0, &k, (0, 0), false), &pattern(&k, 0), &[])
        .unwrap();
    assert_eq!(cam.next_frame().unwrap().seq, 0);
    assert_eq!(cam.stats().restarts, 1);
}

use r2rgen::drivers::Clock;

/// A raw publisher on the same service, to send what FramePublisher refuses.
fn raw_publisher(
    iox: &IoxConfig,
) -> (
    iceoryx2::node::Node<iceoryx2::service::ipc_threadsafe::Service>,
    iceoryx2::port::publisher::Publisher<
        iceoryx2::service::ipc_threadsafe::Service,
        [u8],
        FrameHeader,
    >,
) {
    use iceoryx2::prelude::*;
    let mut config = Config::default();
    let root = iox.root.as_ref().unwrap().to_string_lossy().into_owned();
    config
        .global
        .set_root_path(&Path::new(root.as_bytes()).unwrap());
    config.global.prefix = FileName::new(iox.prefix.as_ref().unwrap().as_bytes()).unwrap();
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<iceoryx2::service::ipc_threadsafe::Service>()
        .unwrap();
    let port = node
        .service_builder(&ServiceName::new(&iox.service).unwrap())
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .max_publishers(1)
        .max_subscribers(1)
        .subscriber_max_buffer_size(8)
        .history_size(0)
        .enable_safe_overflow(true)
        .open_or_create()
        .unwrap();
    let publisher = port
        .publisher_builder()
        .initial_max_slice_len(640 * 576 * 2 + 1280 * 720 * 3)
        .create()
        .unwrap();
    (node, publisher)
}

fn send_raw(
    p: &iceoryx2::port::publisher::Publisher<
        iceoryx2::service::ipc_threadsafe::Service,
        [u8],
        FrameHeader,
    >,
    h: FrameHeader,
    bytes: &[u8],
) {
    let mut s = p.loan_slice_uninit(bytes.len()).unwrap();
    *s.user_header_mut() = h;
    let s = s.write_from_slice(bytes);
    s.send().unwrap();
}

#[test]
fn malformed_frames_are_refused_counted_and_named_without_stopping_the_stream() {
    let p = Private::new("r2rgen/camera/head");
    let (_node, raw) = raw_publisher(&p.iox);
    let k = nfov();
    let good = |seq| {
        let d = pattern(&k, seq);
        let mut b: Vec<u8> = d.iter().flat_map(|v| v.to_le_bytes()).collect();
        b.extend(std::iter::repeat_n(7u8, 640 * 576 * 3));
        b
    };
    let mut cam = p.camera(Some("head"), Some((640, 576)));
    std::thread::scope(|s| {
        s.spawn(|| {
            std::thread::sleep(Duration::from_millis(300));
            // garbage first: the start must skip it and take the good frame
            let mut h = header(0, &k, (640, 576), true);
            h.version = 9;
            send_raw(&raw, h, &good(0));
            let h = header(1, &k, (640, 576), true);
            send_raw(&raw, h, &good(1)[..1000]); // truncated
            let mut h = header(2, &k, (640, 576), true);
            h.fx = f64::NAN;
            send_raw(&raw, h, &good(2));
            let mut h = header(3, &k, (640, 576), true);
            h.depth_width = 100_000;
            send_raw(&raw, h, &good(3));
            send_raw(&raw, header(4, &k, (640, 576), true), &good(4));
        });
        cam.start().unwrap();
    });
    let f = cam.next_frame().unwrap();
    assert_eq!(f.seq, 4);
    assert!(depth_of(&f) == pattern(&k, 4).as_slice());
    assert_eq!(f.colour.as_ref().map(Vec::len), Some(640 * 576));
    assert!(f.colour.unwrap().iter().all(|c| *c == [7, 7, 7]));
    assert_eq!(cam.stats().malformed, 4);
    // only garbage within the timeout: an error that says what was wrong
    let mut h = header(5, &k, (640, 576), true);
    h.depth_unit_mm = 0.0;
    send_raw(&raw, h, &good(5));
    let e = cam.next_frame().unwrap_err().to_string();
    assert!(
        e.contains("refused") && e.contains("depth_unit_mm 0"),
        "{e}"
    );
    // depth in other units is converted to millimetres (RealSense: 0.25 mm)
    let mut h = header(6, &k, (0, 0), false);
    h.depth_unit_mm = 0.25;
    let raw_depth: Vec<u8> = (0..640 * 576).flat_map(|_| 4000u16.to_le_bytes()).collect();
    send_raw(&raw, h, &raw_depth);
    let f = cam.next_frame().unwrap();
    assert!(depth_of(&f).iter().all(|d| *d == 1000));
    assert_eq!(f.colour, None);
    // unregistered colour (1280x720 next to 640x576 depth) is dropped, counted
    let mut b = good(7)[..2 * 640 * 576].to_vec();
    b.extend(std::iter::repeat_n(1u8, 1280 * 720 * 3));
    send_raw(&raw, header(7, &k, (1280, 720), false), &b);
    let f = cam.next_frame().unwrap();
    assert_eq!((f.seq, f.colour), (7, None));
    assert_eq!(cam.stats().colour_dropped, 1);
    // a registered flag on a colour of another size is not believed either
    let mut b = good(8)[..2 * 640 * 576].to_vec();
    b.extend(std::iter::repeat_n(1u8, 1280 * 720 * 3));
    send_raw(&raw, header(8, &k, (1280, 720), true), &b);
    assert_eq!(cam.next_frame().unwrap().colour, None);
}

#[test]
fn the_wrong_camera_a_wrong_size_or_no_publisher_is_refused_by_name() {
    let p = Private::new("r2rgen/camera/head");
    let k = nfov();
    let publisher = FramePublisher::create(&p.iox, 2 * 640 * 576).unwrap();
    let feed = |publisher: &FramePublisher| {
        for seq in 0..400 {
            if publisher
                .send(&header(seq, &k, (0, 0), false), &pattern(&k, seq), &[])
                .is_err()
            {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    std::thread::scope(|s| {
        s.spawn(|| feed(&publisher));
        let e = p
            .camera(Some("wrist"), None)
            .start()
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"head\"") && e.contains("\"wrist\""), "{e}");
        let e = p
            .camera(None, Some((320, 288)))
            .start()
            .unwrap_err()
            .to_string();
        assert!(e.contains("640x576") && e.contains("320x288"), "{e}");
        // a second camera process on the same service is refused
        let e = FramePublisher::create(&p.iox, 2 * 640 * 576)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("another camera process"), "{e}");
    });
    // a frame larger than the service was made for, or with wrong sizes
    let e = publisher
        .send(
            &header(0, &k, (640, 576), true),
            &pattern(&k, 0),
            &vec![0; 640 * 576 * 3],
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("at most 737280"), "{e}");
    let e = publisher
        .send(&header(0, &k, (0, 0), false), &pattern(&k, 0)[..10], &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("payload 20 bytes"), "{e}");
    drop(publisher);
    let q = Private::new("r2rgen/camera/nobody");
    let mut cfg = IoxCameraConfig::for_camera("head", None);
    cfg.iox = q.iox.clone();
    cfg.connect_timeout = Duration::from_millis(200);
    let mut cam = IoxCamera::new(cfg, Box::new(WallClock::default()));
    let e = cam.start().unwrap_err().to_string();
    assert!(
        e.contains("r2rgen/camera/nobody") && e.contains("no camera process"),
        "{e}"
    );
    // out of order
    let e = cam.next_frame().unwrap_err();
    assert!(matches!(e, DriverError::Lifecycle { .. }), "{e}");
}

/// The Python interpreter with iceoryx2 installed: R2RGEN_IOX_PYTHON, or
/// python3 when it imports iceoryx2.
fn iox_python() -> Option<PathBuf> {
    let cand = std::env::var_os("R2RGEN_IOX_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| "python3".into());
    let ok = Command::new(&cand)
        .args(["-c", "import iceoryx2"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    ok.then_some(cand)
}

#[test]
fn the_python_femto_bolt_publisher_agrees_with_the_rust_subscriber_byte_for_byte() {
    let Some(python) = iox_python() else {
        let msg = "SKIPPED: no Python with iceoryx2 (pip install iceoryx2==0.10.0; R2RGEN_IOX_PYTHON=path/to/python)";
        if std::env::var_os("R2RGEN_REQUIRE_IOX_PYTHON").is_some() {
            panic!("{msg}, and R2RGEN_REQUIRE_IOX_PYTHON is set");
        }
        eprintln!("{msg}");
        return;
    };
    let p = Private::new("r2rgen/camera/head");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/femto_bolt_publish.py");
    let child = Command::new(&python)
        .arg(script)
        .args([
            "--synthetic",
            "--frames",
            "4",
            "--fps",
            "5",
            "--wait-subscriber",
            "30",
        ])
        .arg("--iox-root")
        .arg(p.iox.root.as_ref().unwrap())
        .args(["--iox-prefix", p.iox.prefix.as_ref().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut child = Reaped(child);
    let mut cam = p.camera(Some("head"), Some((640, 576)));
    let info = cam.start().unwrap();
    assert_eq!(info.profile, "femto_bolt_nfov");
    assert_eq!(info.intrinsics, nfov());
    assert_eq!(info.rate_hz, 5.0);
    let n = 640 * 576;
    let mut got = Vec::new();
    while got.len() < 4 {
        let f = cam.next_frame().unwrap();
        let s = f.seq;
        // the script's documented pattern
        let depth: Vec<u16> = (0..n as u64)
            .map(|i| {
                if (i + s).is_multiple_of(13) {
                    0
                } else {
                    (500 + (i * 7 + s) % 3000) as u16
                }
            })
            .collect();
        assert!(depth_of(&f) == depth.as_slice(), "frame {s}: depth differs");
        let colour = f.colour.as_ref().expect("registered colour");
        let flat: Vec<u8> = colour.iter().flatten().copied().collect();
        assert!(
            flat.iter()
                .enumerate()
                .all(|(j, b)| *b as u64 == (j as u64 + 3 * s) % 251),
            "frame {s}: colour differs"
        );
        got.push(s);
        if s == 3 {
            break;
        }
    }
    assert_eq!(got.last(), Some(&3));
    assert_eq!(cam.stats().malformed, 0);
    let out = child.0.wait_with_output_ref();
    assert!(out.0.success(), "python: {}", out.2);
    assert!(out.1.contains("\"frames_sent\": 4"), "{}", out.1);
    let _ = (FLAG_COLOUR_REGISTERED, WIRE_VERSION);
}

#[test]
fn driver_check_camera_reports_the_stream_and_exits_2_without_one() {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args([
            "driver",
            "check",
            "--camera",
            "r2rgen/camera/exterior",
            "--fake",
            "--seconds",
            "0.5",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // the fake calls itself what the service is named for (it said head)
    assert_eq!(v["camera"], "exterior", "{v}");
    assert_eq!(v["depth"], serde_json::json!([640, 576]));
    assert_eq!(v["profile"], "femto_bolt_nfov");
    let rate = v["rate_hz"].as_f64().unwrap();
    assert!((20.0..40.0).contains(&rate), "{rate}");
    let valid = v["valid_depth_fraction"].as_f64().unwrap();
    assert!((valid - 12.0 / 13.0).abs() < 0.01, "{valid}");
    assert!(v["age_at_handover_ms"]["p50"].as_f64().unwrap() > 0.0);
    assert!(
        v["colour_dropped"].as_u64().unwrap() > 0,
        "1280x720 is not registered"
    );
    assert_eq!(v["colour"], false);
    let p = Private::new("r2rgen/camera/none");
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args([
            "driver",
            "check",
            "--camera",
            "r2rgen/camera/none",
            "--timeout-ms",
            "300",
        ])
        .arg("--iox-root")
        .arg(p.iox.root.as_ref().unwrap())
        .args(["--iox-prefix", p.iox.prefix.as_ref().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("no camera process"), "{err}");
}

/// The fake UR controller and WSG-50 on loopback with the sim's place_bottle
/// world as their body, as hardware would be reached: by host and port.
fn fake_ur5e() -> (
    r2rgen::drivers::ur::fake::FakeUr,
    r2rgen::drivers::ur::fake::FakeWsg,
) {
    use r2rgen::drivers::sim::SimBackend;
    use r2rgen::drivers::ur::fake::{Body, FakeUr, FakeWsg};
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let b = SimBackend::new(task.clone(), rig, task.default_layout(), "exterior", 500.0);
    let (_, robot, _) = b.build(WallClock::default()).unwrap();
    let body = Body::new(Box::new(robot)).unwrap();
    (
        FakeUr::start(body.clone()).unwrap(),
        FakeWsg::start(body).unwrap(),
    )
}

/// A replay publisher of a place_bottle exterior recording, looping at 30 Hz.
fn looping_publisher(p: &Private, dir: &std::path::Path) -> Reaped {
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let opts = RecordOptions {
        camera: "exterior".into(),
        replays: 1,
        seed: 3,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: 1000.0,
    };
    let bdir = dir.join("bundle");
    record(&task, rig, &opts, |_| {})
        .unwrap()
        .write(&bdir)
        .unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(["camera", "publish", "--bundle"])
        .arg(&bdir)
        .args(["--rate", "30", "--loops", "0", "--wait-subscriber", "30"])
        .args(["--service", &p.iox.service, "--iox-root"])
        .arg(p.iox.root.as_ref().unwrap())
        .args(["--iox-prefix", p.iox.prefix.as_ref().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    Reaped(child)
}

#[test]
fn deploy_on_hardware_runs_a_model_on_camera_service_frames_over_rtde() {
    let dir = tempfile::tempdir().unwrap();
    let p = Private::new("r2rgen/camera/exterior");
    let _publisher = looping_publisher(&p, dir.path());
    let (ur, wsg) = fake_ur5e();
    let port = |a: &str| a.rsplit_once(':').unwrap().1.to_string();
    let config = dir.path().join("hw.toml");
    std::fs::write(
        &config,
        format!(
            "task = \"place_bottle\"\npolicy = \"{}/models/tiny_ur5e\"\nbackend = \"ur5e\"\nclock = \"wall\"\nepisodes = 1\n\
             [hardware]\nhost = \"{}\"\nscript_port = {}\ndashboard_port = {}\ngripper = \"{}\"\n\
             camera_service = \"{}\"\niox_root = \"{}\"\niox_prefix = \"{}\"\n",
            env!("CARGO_MANIFEST_DIR"),
            ur.rtde_addr,
            port(&ur.script_addr),
            port(&ur.dashboard_addr),
            wsg.addr,
            p.iox.service,
            p.iox.root.as_ref().unwrap().display(),
            p.iox.prefix.as_ref().unwrap(),
        ),
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(["deploy", "--config"])
        .arg(&config)
        .args(["--max-ticks", "8", "--log"])
        .arg(dir.path().join("logs"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    if out.status.code() == Some(2)
        && err.contains("onnxruntime shared library was not found")
        && std::env::var_os("R2RGEN_REQUIRE_ORT").is_none()
    {
        eprintln!("SKIPPED: no onnxruntime library: {err}");
        return;
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let e = &v["episodes"][0];
    assert!(
        e["success"].is_null(),
        "nobody but a person knows on hardware: {e}"
    );
    let o = &e["outcome"];
    // the fixture model is untrained: the safety filter may hold on its
    // first chunk (a jump from the measured pose), as it must on a robot,
    // and the run then exits 1 saying so (after the report)
    let state = o["state"].as_str().unwrap();
    assert!(state == "stopped" || state == "holding", "{o}");
    if state == "holding" {
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(err.contains("ended holding"), "{err}");
        let why = o["transitions"].as_array().unwrap().last().unwrap()["reason"].to_string();
        assert!(why.contains("action jump"), "{o}");
    } else {
        assert_eq!(out.status.code(), Some(0), "{err}");
        assert_eq!(o["ticks"], 8, "{o}");
    }
    // the model's chunk from camera-service frames, commands over RTDE
    assert!(o["predictions"].as_u64().unwrap() >= 1, "{o}");
    assert!(o["commands"].as_u64().unwrap() >= 10, "{o}");
    assert!(
        o["timings"]["processing_ms"]["n"].as_u64().unwrap() >= 1,
        "{o}"
    );
    // the control script ran on the fake controller from the RTDE registers
    let st = ur.stats();
    assert!(st.servo_periods >= 10, "{st:?}");
    assert!(st.inputs >= 10, "{st:?}");
    assert!(dir.path().join("logs/episode_0000.mcap").is_file());
    assert!(err.contains("on hardware"), "{err}");
    // an arm nobody answers for (a port bound, then closed) is the user's
    // to fix: exit 2 naming it, as `driver check` says (deploy said 1)
    let closed = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(["deploy", "--config"])
        .arg(&config)
        .args(["--max-ticks", "8", "--host", &closed.to_string()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains(&closed.to_string()), "{err}");
}

#[test]
fn record_on_hardware_asks_the_person_at_the_terminal_and_reads_rtde_and_the_camera_service() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let p = Private::new("r2rgen/camera/exterior");
    let _publisher = looping_publisher(&p, dir.path());
    let (ur, wsg) = fake_ur5e();
    let port = |a: &str| a.rsplit_once(':').unwrap().1.to_string();
    let out = dir.path().join("rec");
    let mut child = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args([
            "record",
            "--backend",
            "ur5e",
            "--task",
            "place_bottle",
            "--frames",
            "4",
        ])
        .args(["--host", &ur.rtde_addr, "--gripper", &wsg.addr])
        .args(["--script-port", &port(&ur.script_addr)])
        .args(["--dashboard-port", &port(&ur.dashboard_addr)])
        .args(["--camera-service", &p.iox.service, "--iox-root"])
        .arg(p.iox.root.as_ref().unwrap())
        .args(["--iox-prefix", p.iox.prefix.as_ref().unwrap(), "--out"])
        .arg(&out)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    // Enter: the demonstration starts; 4 frames at 5 Hz end it; then Enter
    // for "back at the start" (the arm never moved) and "table cleared"
    stdin.write_all(b"\n").unwrap();
    std::thread::sleep(Duration::from_millis(2500));
    stdin.write_all(b"\n\n").unwrap();
    drop(stdin);
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(
        err.contains("freedrive"),
        "the person was told what to do: {err}"
    );
    assert!(err.contains("Take every object off the table"), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["stats"]["frames"], 4, "{v}");
    let (setup, rec) = r2rgen::source::Bundle::read_recording(&out, 0).unwrap();
    assert_eq!(setup.robot, "ur5e");
    assert_eq!(rec.frames.len(), 4);
    let q0 = &rec.frames[0].arms[0].joints;
    let home = &builtin_rig("ur5e").unwrap().arms[0].home;
    for (a, b) in q0.iter().zip(home) {
        assert!(
            (a - b).abs() < 1e-9,
            "RTDE joints {q0:?}, the body is at home"
        );
    }
    assert!(rec.frames.iter().all(|f| f.depth_mm.iter().any(|d| *d > 0)));
    // the world is the sim's (docked at its table), where the built-in tasks' regions are
    let docked = r2rgen::sim::SimRobot::docked(
        builtin_rig("ur5e").unwrap(),
        &r2rgen::sim::TableSpec::default(),
    )
    .unwrap();
    let gap = rec.frames[0].arms[0].world_from_base.inverse() * docked.world_from_arm_base(0);
    assert!(gap.translation.vector.norm() < 1e-9 && gap.rotation.angle() < 1e-9);
}
