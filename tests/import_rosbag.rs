//! `r2rgen import rosbag` (issue 19, part 2) against bags this test writes
//! itself: a sim recording of place_bottle laid out as a ROS 2 robot
//! records it (a 15 Hz RGB-D camera, 100 Hz joint states at other stamps,
//! the camera's mount in `/tf_static`, the table cleared at the end), the
//! messages serialised here from the published `.msg` definitions with a
//! CDR writer of this test's own (not the importer's). Every field of every
//! frame must come back; truncated, mis-typed and missing data is refused
//! naming the file, the topic and the frame.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use r2rgen::source::{Bundle, iso_from_rows};

/// Little-endian CDR with its encapsulation header; alignment relative to
/// the payload after the header (OMG CDR as ROS 2's Fast-CDR writes it).
struct Cdr(Vec<u8>);

impl Cdr {
    fn new() -> Self {
        Cdr(vec![0, 1, 0, 0])
    }
    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    fn u8(&mut self, v: u8) -> &mut Self {
        self.0.push(v);
        self
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.0.extend(v.to_le_bytes());
        self
    }
    fn i32(&mut self, v: i32) -> &mut Self {
        self.align(4);
        self.0.extend(v.to_le_bytes());
        self
    }
    fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.0.extend(v.to_le_bytes());
        self
    }
    fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.0.extend(s.as_bytes());
        self.0.push(0);
        self
    }
    fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.u32(b.len() as u32);
        self.0.extend(b);
        self
    }
    fn f64s(&mut self, v: &[f64]) -> &mut Self {
        self.u32(v.len() as u32);
        for x in v {
            self.f64(*x);
        }
        self
    }
    fn strings(&mut self, v: &[String]) -> &mut Self {
        self.u32(v.len() as u32);
        for s in v {
            self.string(s);
        }
        self
    }
    /// std_msgs/Header: builtin_interfaces/Time stamp (int32 sec, uint32 nanosec), string frame_id.
    fn header(&mut self, ns: i64, frame: &str) -> &mut Self {
        self.i32((ns / 1_000_000_000) as i32)
            .u32((ns % 1_000_000_000) as u32)
            .string(frame)
    }
}

/// sensor_msgs/Image: header, uint32 height, uint32 width, string encoding,
/// uint8 is_bigendian, uint32 step, uint8[] data.
fn image(ns: i64, frame: &str, w: u32, h: u32, enc: &str, step: u32, data: &[u8]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.header(ns, frame)
        .u32(h)
        .u32(w)
        .string(enc)
        .u8(0)
        .u32(step)
        .bytes(data);
    c.0
}

/// sensor_msgs/CameraInfo: header, height, width, distortion_model,
/// float64[] d, float64[9] k, float64[9] r, float64[12] p, binning_x,
/// binning_y, RegionOfInterest roi (4 × uint32, bool do_rectify).
fn camera_info(ns: i64, frame: &str, k: &r2rgen::camera::PinholeIntrinsics, d: &[f64]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.header(ns, frame)
        .u32(k.height)
        .u32(k.width)
        .string("plumb_bob")
        .f64s(d);
    for v in [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0] {
        c.f64(v);
    }
    for v in [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] {
        c.f64(v);
    }
    for v in [
        k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
    ] {
        c.f64(v);
    }
    c.u32(0).u32(0).u32(0).u32(0).u32(0).u32(0).u8(0);
    c.0
}

/// sensor_msgs/JointState: header, string[] name, float64[] position, velocity, effort.
fn joint_state(ns: i64, names: &[String], q: &[f64]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.header(ns, "").strings(names).f64s(q).f64s(&[]).f64s(&[]);
    c.0
}

/// tf2_msgs/TFMessage: geometry_msgs/TransformStamped[] (header,
/// child_frame_id, Transform: Vector3 translation, Quaternion rotation x y z w).
fn tf_message(ns: i64, tfs: &[(&str, &str, Isometry3<f64>)]) -> Vec<u8> {
    let mut c = Cdr::new();
    c.u32(tfs.len() as u32);
    for (parent, child, iso) in tfs {
        let t = iso.translation.vector;
        let q = iso.rotation.quaternion();
        c.header(ns, parent).string(child);
        for v in [t.x, t.y, t.z, q.i, q.j, q.k, q.w] {
            c.f64(v);
        }
    }
    c.0
}

/// Messages of one topic: (log time, CDR).
type Messages = Vec<(u64, Vec<u8>)>;

/// A bag under construction: topic → (type, messages).
#[derive(Default)]
struct Bag {
    topics: BTreeMap<String, (String, Messages)>,
}

impl Bag {
    fn put(&mut self, topic: &str, ty: &str, ns: i64, data: Vec<u8>) {
        self.topics
            .entry(topic.into())
            .or_insert_with(|| (ty.into(), Vec::new()))
            .1
            .push((ns as u64 + 1_000_000, data));
    }
    /// MCAP as `ros2 bag record -s mcap` writes it: ros2msg schemas, cdr
    /// channels, zstd chunks, messages in log-time order.
    fn write(&self, path: &Path) {
        let mut cursor = std::io::Cursor::new(Vec::new());
        {
            let mut w = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .profile("ros2")
                .create(&mut cursor)
                .unwrap();
            let mut all = Vec::new();
            for (topic, (ty, msgs)) in &self.topics {
                let sid = w
                    .add_schema(ty, "ros2msg", format!("# {ty}\n").as_bytes())
                    .unwrap();
                let ch = w.add_channel(sid, topic, "cdr", &BTreeMap::new()).unwrap();
                for (t, d) in msgs {
                    all.push((*t, ch, d));
                }
            }
            all.sort_by_key(|(t, ch, _)| (*t, *ch));
            for (i, (t, ch, d)) in all.into_iter().enumerate() {
                let h = mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: i as u32,
                    log_time: t,
                    publish_time: t,
                };
                w.write_to_known_channel(&h, d).unwrap();
            }
            w.finish().unwrap();
        }
        std::fs::write(path, cursor.into_inner()).unwrap();
    }
}

fn r2rgen(dir: &Path, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

const T0: i64 = 1_700_000_000_000_000_000;
const DEPTH: &str = "/camera/depth/image_raw";
const COLOUR: &str = "/camera/color/image_raw";
const INFO: &str = "/camera/depth/camera_info";
const CAM_FRAME: &str = "camera_depth_optical_frame";
const IMAGE: &str = "sensor_msgs/msg/Image";

/// How the bag is laid out.
#[derive(Clone, Copy, PartialEq)]
enum Variant {
    Mm16,
    Metres32,
}

/// The sim source and the bag made of it; returns the source and the
/// seconds after the first depth image at which the table is cleared.
fn sim_bag(dir: &Path, variant: Variant, tweak: impl Fn(&mut Bag)) -> (Bundle, f64) {
    use r2rgen::sim::SensorModel;
    use r2rgen::sim::record::{RecordOptions, record};
    let task = r2rgen::sim::task::TaskSpec::builtin("place_bottle").unwrap();
    let rig = r2rgen::robot::builtin_rig("ur5e").unwrap();
    let opts = RecordOptions {
        camera: "exterior".into(),
        replays: 1,
        seed: 4,
        layout: Some(task.default_layout()),
        sensor: SensorModel::default(),
        template_density: r2rgen::sim::record::TEMPLATE_DENSITY,
    };
    let b = record(&task, rig.clone(), &opts, |_| {}).unwrap();
    let k = b.setup.camera.profile.intrinsics;
    let frames = &b.recordings[0].frames;
    let arm = &rig.arms[0];
    let mut names: Vec<String> = arm.chain.joints.iter().map(|j| j.name.clone()).collect();
    names.push("wsg50_finger_left_joint".into());
    names.push("wheel_left_joint".into());
    names.reverse(); // a driver's order, not the chain's
    let mut bag = Bag::default();
    let depth_bytes = |d: &[u16], bump: u16| -> (String, Vec<u8>, u32) {
        match variant {
            Variant::Mm16 => (
                "16UC1".into(),
                d.iter()
                    .flat_map(|v| if *v == 0 { 0 } else { v.saturating_add(bump) }.to_le_bytes())
                    .collect(),
                k.width * 2,
            ),
            Variant::Metres32 => (
                "32FC1".into(),
                d.iter()
                    .flat_map(|v| {
                        let m = if *v == 0 {
                            f32::NAN
                        } else {
                            (*v + bump) as f32 / 1000.0
                        };
                        m.to_le_bytes()
                    })
                    .collect(),
                k.width * 4,
            ),
        }
    };
    let bgr = |c: &[[u8; 3]], bump: u8| -> Vec<u8> {
        c.iter()
            .flat_map(|p| [p[2], p[1].wrapping_add(bump), p[0]])
            .collect()
    };
    let period = 200_000_000i64;
    // 15 Hz: every third image is the sim's frame, the others differ
    for (f, fr) in frames.iter().enumerate() {
        for sub in 0..3 {
            if f + 1 == frames.len() && sub > 0 {
                break;
            }
            let ns = T0 + f as i64 * period + sub * period / 3;
            let bump = sub as u16 * 7;
            let (enc, data, step) = depth_bytes(&fr.depth_mm, bump);
            bag.put(
                DEPTH,
                IMAGE,
                ns,
                image(ns, CAM_FRAME, k.width, k.height, &enc, step, &data),
            );
            let cns = ns + 3_000_000; // the colour 3 ms after the depth
            bag.put(
                COLOUR,
                IMAGE,
                cns,
                image(
                    cns,
                    CAM_FRAME,
                    k.width,
                    k.height,
                    "bgr8",
                    k.width * 3,
                    &bgr(&fr.colour, sub as u8 * 9),
                ),
            );
        }
        bag.put(
            INFO,
            "sensor_msgs/msg/CameraInfo",
            T0 + f as i64 * period,
            camera_info(T0 + f as i64 * period, CAM_FRAME, &k, &[0.0; 5]),
        );
    }
    // 100 Hz joint states, linear between frames (the importer's
    // interpolation between them is unit-tested; here the frames' stamps
    // fall on samples, so the joints must come back exactly)
    let last = (frames.len() - 1) as i64 * period;
    let mut t = -100_000_000;
    while t <= last + 100_000_000 {
        let u = (t as f64 / period as f64).clamp(0.0, (frames.len() - 1) as f64);
        let (i, frac) = (u.floor() as usize, u - u.floor());
        let j = (i + 1).min(frames.len() - 1);
        let (a, bq) = (&frames[i].arms[0], &frames[j].arms[0]);
        let mut by_name: BTreeMap<String, f64> = BTreeMap::new();
        for (n, (x, y)) in arm.chain.joints.iter().zip(a.joints.iter().zip(&bq.joints)) {
            by_name.insert(n.name.clone(), x + (y - x) * frac);
        }
        let wdt = a.gripper_width + (bq.gripper_width - a.gripper_width) * frac;
        by_name.insert("wsg50_finger_left_joint".into(), wdt * 0.5);
        by_name.insert("wheel_left_joint".into(), 12.0);
        let q: Vec<f64> = names.iter().map(|n| by_name[n]).collect();
        bag.put(
            "/joint_states",
            "sensor_msgs/msg/JointState",
            T0 + t,
            joint_state(T0 + t, &names, &q),
        );
        t += 10_000_000;
    }
    // the camera's mount: base_link → camera_link → optical frame, static
    let base_from_cam = iso_from_rows(&b.setup.camera.calibration).unwrap();
    let base_from_link = Isometry3::from_parts(
        Translation3::new(0.1, -0.2, 0.3),
        UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3),
    );
    bag.put(
        "/tf_static",
        "tf2_msgs/msg/TFMessage",
        T0,
        tf_message(
            T0,
            &[
                ("base_link", "camera_link", base_from_link),
                (CAM_FRAME, "unrelated_child", Isometry3::identity()),
                (
                    "camera_link",
                    CAM_FRAME,
                    base_from_link.inverse() * base_from_cam,
                ),
            ],
        ),
    );
    bag.put(
        "/tf",
        "tf2_msgs/msg/TFMessage",
        T0,
        tf_message(T0, &[("odom", "mobile_base", Isometry3::identity())]),
    );
    // the table cleared: 5 images 2 s after the demonstration, 3 of them the truth
    let empty_at = last + 2 * period;
    let e = &b.empty_scene;
    for (i, bump) in [0u16, 40, 0, 0, 90].into_iter().enumerate() {
        let ns = T0 + empty_at + i as i64 * period / 3;
        let (enc, data, step) = depth_bytes(&e.depth_mm, bump);
        bag.put(
            DEPTH,
            IMAGE,
            ns,
            image(ns, CAM_FRAME, k.width, k.height, &enc, step, &data),
        );
        bag.put(
            COLOUR,
            IMAGE,
            ns,
            image(
                ns,
                CAM_FRAME,
                k.width,
                k.height,
                "bgr8",
                k.width * 3,
                &bgr(&e.colour, 0),
            ),
        );
    }
    tweak(&mut bag);
    bag.write(&dir.join("demo.mcap"));
    (b, (last + period) as f64 / 1e9)
}

fn import_args<'a>(empty_from: &'a str, pose: &'a str, lift: &'a str) -> Vec<&'a str> {
    vec![
        "import",
        "rosbag",
        "demo.mcap",
        "--out",
        "b",
        "--task",
        "place_bottle",
        "--empty-from",
        empty_from,
        "--base-pose",
        pose,
        "--lift",
        lift,
    ]
}

fn pose_arg(b: &Bundle) -> String {
    let w = iso_from_rows(&b.setup.base.world_from_mobile_base).unwrap();
    let t = w.translation.vector;
    let r = r2rgen::geom::rpy_from_rotation(&w.rotation);
    format!("{},{},{},{},{},{}", t.x, t.y, t.z, r[0], r[1], r[2])
}

fn close(a: &Isometry3<f64>, b: &Isometry3<f64>, tol: f64) -> bool {
    let (dt, dr) = r2rgen::geom::pose_error(a, b);
    dt < tol && dr < tol
}

/// Every field of every frame of the import against the sim's recording.
fn check_round_trip(dir: &Path, src: &Bundle) {
    let (setup, rec) = Bundle::read_recording(&dir.join("b"), 0).unwrap();
    let want = &src.recordings[0];
    assert_eq!(rec.frames.len(), want.frames.len(), "frames");
    assert_eq!(setup.rate_hz, 5.0);
    assert_eq!(setup.robot, "ur5e");
    assert_eq!(setup.task.as_deref(), Some("place_bottle"));
    assert_eq!(
        setup.camera.profile.intrinsics,
        src.setup.camera.profile.intrinsics
    );
    assert_eq!(setup.camera.setup, src.setup.camera.setup);
    assert!(close(
        &iso_from_rows(&setup.camera.calibration).unwrap(),
        &iso_from_rows(&src.setup.camera.calibration).unwrap(),
        1e-9
    ));
    for (t, (g, w)) in rec.frames.iter().zip(&want.frames).enumerate() {
        assert!(g.depth_mm == w.depth_mm, "frame {t}: depth");
        assert!(g.colour == w.colour, "frame {t}: colour");
        assert!(
            close(&g.world_from_cam, &w.world_from_cam, 1e-9),
            "frame {t}: world_from_cam"
        );
        for (ga, wa) in g.arms.iter().zip(&w.arms) {
            assert_eq!(ga.name, wa.name);
            for (x, y) in ga.joints.iter().zip(&wa.joints) {
                assert!(
                    (x - y).abs() < 1e-9,
                    "frame {t}: joints {:?} vs {:?}",
                    ga.joints,
                    wa.joints
                );
            }
            assert!(
                (ga.gripper_width - wa.gripper_width).abs() < 1e-9,
                "frame {t}: width"
            );
            assert!(
                close(&ga.base_from_ee, &wa.base_from_ee, 1e-9),
                "frame {t}: base_from_ee"
            );
            assert!(
                close(&ga.world_from_base, &wa.world_from_base, 1e-9),
                "frame {t}: world_from_base"
            );
            // the action is the next frame's state (the last holds)
            let next = &rec.frames[(t + 1).min(rec.frames.len() - 1)].arms[0];
            assert!(
                close(&ga.action_base_from_ee, &next.base_from_ee, 1e-12),
                "frame {t}: action"
            );
            assert_eq!(
                ga.action_gripper_width, next.gripper_width,
                "frame {t}: action width"
            );
        }
    }
}

#[test]
fn a_16_bit_bag_round_trips_every_field_of_every_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (src, clear) = sim_bag(d, Variant::Mm16, |_| {});
    // the topics are discovered and listed
    let (code, out, err) = r2rgen(d, &["import", "rosbag", "demo.mcap", "--list"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let topics = v["topics"].as_array().unwrap();
    let depth = topics.iter().find(|t| t["topic"] == DEPTH).unwrap();
    assert_eq!(depth["type"], IMAGE);
    assert_eq!(depth["image_encoding"], "16UC1");
    let n = src.recordings[0].frames.len() as u64;
    assert_eq!(depth["messages"], 3 * (n - 1) + 1 + 5);
    let (pose, lift) = (pose_arg(&src), src.setup.base.lift.to_string());
    let empty = (clear + 0.1).to_string();
    let (code, out, err) = r2rgen(d, &import_args(&empty, &pose, &lift));
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["report"]["calibration"], "tf", "{out}");
    assert_eq!(v["report"]["topics"]["depth"], DEPTH);
    assert_eq!(v["report"]["topics"]["camera_info"], INFO);
    assert_eq!(v["report"]["empty_scene_frames"], 5);
    assert!(
        (v["report"]["colour_skew_ms_max"].as_f64().unwrap() - 3.0).abs() < 1e-6,
        "{out}"
    );
    assert!(
        err.contains("annotation.json"),
        "lists what is missing: {err}"
    );
    check_round_trip(d, &src);
    // the empty scene is the per-pixel median: the truth, 3 of 5
    let e = r2rgen::source::image::read_png(&d.join("b/empty_scene/depth.png")).unwrap();
    let got: Vec<u16> = e
        .bytes
        .chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]))
        .collect();
    assert!(got == src.empty_scene.depth_mm, "empty scene depth");
    // with the parts a bag does not hold (the sim's annotation, masks,
    // templates and poses), the imported recording generates
    src.write(&d.join("sim")).unwrap();
    for part in ["annotation.json", "masks", "objects", "poses"] {
        let st = Command::new("cp")
            .arg("-r")
            .arg(d.join("sim").join(part))
            .arg(d.join("b").join(part))
            .status()
            .unwrap();
        assert!(st.success());
    }
    let (code, out, err) = r2rgen(d, &["inspect", "b"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("\"frames\""), "{out}");
    let (code, _, err) = r2rgen(
        d,
        &[
            "generate",
            "--source",
            "b",
            "--layouts",
            "1",
            "--out",
            "d.zarr",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let report = std::fs::read_to_string(d.join("d.zarr/report.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&report).unwrap();
    assert!(r["written"].as_u64().unwrap() >= 1, "{report}");
    // an existing output is refused, nothing is overwritten
    let (code, _, err) = r2rgen(d, &import_args(&empty, &pose, &lift));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("already exists"), "{err}");
}

#[test]
fn the_empty_scene_can_come_from_a_second_bag() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().to_path_buf();
    let dd = d.clone();
    // the images after the demonstration go into empty.mcap
    let (src, _) = sim_bag(&d, Variant::Mm16, move |b: &mut Bag| {
        let split = b.topics[DEPTH].1[b.topics[DEPTH].1.len() - 5].0;
        let mut empty = Bag::default();
        for t in [DEPTH, COLOUR] {
            let (ty, msgs) = b.topics.get_mut(t).unwrap();
            let later: Vec<_> = msgs.iter().filter(|m| m.0 >= split).cloned().collect();
            msgs.retain(|m| m.0 < split);
            empty.topics.insert(t.into(), (ty.clone(), later));
        }
        empty.write(&dd.join("empty.mcap"));
    });
    let (pose, lift) = (pose_arg(&src), src.setup.base.lift.to_string());
    let (code, out, err) = r2rgen(
        &d,
        &[
            "import",
            "rosbag",
            "demo.mcap",
            "--out",
            "b",
            "--task",
            "place_bottle",
            "--empty-bag",
            "empty.mcap",
            "--base-pose",
            &pose,
            "--lift",
            &lift,
        ],
    );
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("\"empty_scene_frames\": 5"), "{out}");
    check_round_trip(&d, &src);
    let e = r2rgen::source::image::read_png(&d.join("b/empty_scene/depth.png")).unwrap();
    let got: Vec<u16> = e
        .bytes
        .chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]))
        .collect();
    assert!(got == src.empty_scene.depth_mm, "empty scene depth");
}

#[test]
fn a_32_bit_metres_bag_round_trips_too() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (src, clear) = sim_bag(d, Variant::Metres32, |_| {});
    let (pose, lift) = (pose_arg(&src), src.setup.base.lift.to_string());
    let empty = (clear + 0.1).to_string();
    let (code, _, err) = r2rgen(d, &import_args(&empty, &pose, &lift));
    assert_eq!(code, 0, "{err}");
    check_round_trip(d, &src);
}

#[test]
fn truncated_mistyped_and_missing_data_is_refused_naming_file_topic_and_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (src, clear) = sim_bag(d, Variant::Mm16, |_| {});
    let (pose, lift) = (pose_arg(&src), src.setup.base.lift.to_string());
    let empty = (clear + 0.1).to_string();
    let base = import_args(&empty, &pose, &lift);
    let run = |extra: &[&str]| {
        let mut a = base.clone();
        a.extend_from_slice(extra);
        let r = r2rgen(d, &a);
        assert!(!d.join("b").exists(), "{extra:?}: a bundle was written");
        r
    };
    // a colour topic given as the depth
    let (code, _, err) = run(&["--depth-topic", COLOUR]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("demo.mcap")
            && err.contains(COLOUR)
            && err.contains("bgr8")
            && err.contains("16UC1"),
        "{err}"
    );
    // a topic that is not there, and no empty scene
    let (code, _, err) = run(&["--joint-states-topic", "/nope"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("/nope") && err.contains("/joint_states"),
        "{err}"
    );
    let (code, _, err) = r2rgen(
        d,
        &[
            "import",
            "rosbag",
            "demo.mcap",
            "--out",
            "b",
            "--task",
            "place_bottle",
        ],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--empty-from"), "{err}");
    // a joint the rig needs is not in the joint states
    let (code, _, err) = run(&["--joint-prefix", "ur_"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("/joint_states") && err.contains("frame 0") && err.contains("ur_shoulder"),
        "{err}"
    );

    // the bag broken in the ways real bags break
    for (name, tweak, needles) in [
        (
            "truncated image",
            Box::new(|b: &mut Bag| {
                let m = &mut b.topics.get_mut(DEPTH).unwrap().1[6].1;
                m.truncate(m.len() / 2);
            }) as Box<dyn Fn(&mut Bag)>,
            vec![DEPTH],
        ),
        (
            "a gap in the depth stream",
            Box::new(|b: &mut Bag| {
                b.topics.get_mut(DEPTH).unwrap().1.drain(8..14);
            }),
            vec![DEPTH, "frame 3", "gap"],
        ),
        (
            "a second depth topic",
            Box::new(|b: &mut Bag| {
                let dup = b.topics[DEPTH].clone();
                b.topics
                    .insert("/camera/aligned_depth/image_raw".into(), dup);
            }),
            vec![
                "--depth-topic",
                "2 depth topics",
                "/camera/aligned_depth/image_raw",
            ],
        ),
        (
            "joint states that stop",
            Box::new(|b: &mut Bag| {
                let js = &mut b.topics.get_mut("/joint_states").unwrap().1;
                js.truncate(js.len() / 2);
            }),
            vec!["/joint_states", "no joint state after it"],
        ),
        (
            "XCDR2 camera info",
            Box::new(|b: &mut Bag| {
                for m in &mut b.topics.get_mut(INFO).unwrap().1 {
                    m.1[1] = 7;
                }
            }),
            vec![INFO, "0x0007"],
        ),
    ] {
        std::fs::remove_file(d.join("demo.mcap")).unwrap();
        sim_bag(d, Variant::Mm16, tweak);
        let (code, _, err) = run(&[]);
        assert_eq!(code, 2, "{name}: {err}");
        for n in needles {
            assert!(
                err.contains(n) && err.contains("demo.mcap"),
                "{name}: no {n:?} in {err}"
            );
        }
    }
    // not an MCAP file at all
    std::fs::write(d.join("demo.mcap"), b"\x89MCAP0\r\nnot really").unwrap();
    let (code, _, err) = run(&[]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("demo.mcap") && err.contains("mcap"), "{err}");
    let (code, _, err) = r2rgen(d, &["import", "rosbag", "missing.mcap", "--list"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("missing.mcap"), "{err}");
}
