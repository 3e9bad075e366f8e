//! The `r2rgen` binary: JSON outputs, PLY output, exit codes.

use std::process::Command;

fn r2rgen(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .env_remove("ROS_PACKAGE_PATH")
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn json(s: &str) -> serde_json::Value {
    serde_json::from_str(s).unwrap_or_else(|e| panic!("not JSON ({e}): {s}"))
}

#[test]
fn fk_prints_base_from_ee_json() {
    let (code, out, err) = r2rgen(&[
        "robot",
        "fk",
        "--robot",
        "ur5e",
        "--joints",
        "0,0,0,0,0,0",
        "--links",
    ]);
    assert_eq!(code, 0, "{err}");
    let v = json(&out);
    let tool0 = &v["root_from_link"]["tool0"]["xyz"];
    let xyz: Vec<f64> = tool0
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert!(
        (xyz[0] - 0.8172).abs() < 1e-9
            && (xyz[1] - 0.2329).abs() < 1e-9
            && (xyz[2] - 0.0628).abs() < 1e-9
    );
    // tcp is 0.14 m further along the tool axis
    let ee = v["base_from_ee"]["xyz"].as_array().unwrap()[1]
        .as_f64()
        .unwrap();
    assert!((ee - (0.2329 + 0.14)).abs() < 1e-9, "{ee}");
    assert_eq!(v["frame"], "base_link_from_tcp");
}

#[test]
fn ik_round_trips_fk_on_every_builtin_arm() {
    for (robot, joints) in [
        ("ur5e", "0.3,-1.2,1.4,-1.7,-1.5,0.2"),
        ("piper", "0.2,1.0,-0.9,0.1,0.5,0.3"),
        ("dual_piper", "-0.2,1.1,-1.0,0.0,0.4,0.0"),
    ] {
        let (code, out, err) = r2rgen(&["robot", "fk", "--robot", robot, "--joints", joints]);
        assert_eq!(code, 0, "{robot}: {err}");
        let v = json(&out);
        let xyz = v["base_from_ee"]["xyz"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap().to_string())
            .collect::<Vec<_>>();
        let rpy = v["base_from_ee"]["rpy"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap().to_string())
            .collect::<Vec<_>>();
        let pose = format!("{},{}", xyz.join(","), rpy.join(","));
        let (code, out, err) = r2rgen(&[
            "robot", "ik", "--robot", robot, "--pose", &pose, "--seed", joints,
        ]);
        assert_eq!(code, 0, "{robot}: {err}");
        let v = json(&out);
        assert!(v["residual_m"].as_f64().unwrap() < 1e-6, "{robot}: {out}");
        let q: Vec<f64> = v["joints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let q0: Vec<f64> = joints.split(',').map(|x| x.parse().unwrap()).collect();
        assert!(
            q.iter().zip(&q0).all(|(a, b)| (a - b).abs() < 1e-4),
            "{robot}: {q:?} vs {q0:?}"
        );
    }
    let (code, out, _) = r2rgen(&[
        "robot",
        "ik",
        "--robot",
        "ur5e",
        "--pose",
        "0.4,0.2,0.3,3.14159,0,0",
        "--all",
    ]);
    assert_eq!(code, 0);
    assert!(json(&out)["solutions"].as_array().unwrap().len() >= 4);
}

#[test]
fn unreachable_pose_exits_1_and_bad_input_exits_2() {
    let (code, _, err) = r2rgen(&["robot", "ik", "--robot", "ur5e", "--pose", "3,0,0,0,0,0"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("IK failed") && err.contains("3.0000"), "{err}");
    for (args, needle) in [
        (
            vec!["robot", "fk", "--robot", "ur5e", "--joints", "0,0,0"],
            "6 joint values",
        ),
        (
            vec!["robot", "fk", "--robot", "ur5e", "--joints", "0,0,x,0,0,0"],
            "'x'",
        ),
        (
            vec!["robot", "fk", "--robot", "ur5e", "--joints", "0,0,4,0,0,0"],
            "elbow_joint",
        ),
        (
            vec!["robot", "fk", "--robot", "kuka", "--joints", "0"],
            "kuka",
        ),
        (
            vec![
                "robot",
                "fk",
                "--robot",
                "/nonexistent/arm.urdf",
                "--joints",
                "0",
            ],
            "arm.urdf",
        ),
        (
            vec!["robot", "ik", "--robot", "ur5e", "--pose", "1,2,3"],
            "6 values",
        ),
        (
            vec![
                "robot",
                "fk",
                "--robot",
                "dual_piper",
                "--arm",
                "middle",
                "--joints",
                "0,0,0,0,0,0",
            ],
            "middle",
        ),
        (
            vec![
                "robot",
                "cloud",
                "--robot",
                "ur5e",
                "--density",
                "0",
                "--out",
                "/tmp/never.ply",
            ],
            "density",
        ),
    ] {
        let (code, _, err) = r2rgen(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: expected '{needle}' in {err}"
        );
    }
}

#[test]
fn cloud_writes_a_ply_of_both_arms_in_the_mobile_base_frame() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("dual.ply");
    let p = out_path.to_str().unwrap();
    let (code, out, err) = r2rgen(&[
        "robot",
        "cloud",
        "--robot",
        "dual_piper",
        "--density",
        "10000",
        "--out",
        p,
        "--with-base",
    ]);
    assert_eq!(code, 0, "{err}");
    let v = json(&out);
    assert_eq!(v["frame"], "mobile_base");
    let cloud = r2rgen::geom::read_ply(&out_path).unwrap();
    assert_eq!(cloud.len() as u64, v["points"].as_u64().unwrap());
    assert!(cloud.rgb.is_some());
    // both arms: points on each side of the base
    assert!(
        cloud.xyz.iter().any(|q| q.y > 0.25 && q.z > 0.7)
            && cloud.xyz.iter().any(|q| q.y < -0.25 && q.z > 0.7)
    );
    // same seed, byte-identical file
    let again = dir.path().join("again.ply");
    r2rgen(&[
        "robot",
        "cloud",
        "--robot",
        "dual_piper",
        "--density",
        "10000",
        "--out",
        again.to_str().unwrap(),
        "--with-base",
    ]);
    assert_eq!(
        std::fs::read(&out_path).unwrap(),
        std::fs::read(&again).unwrap()
    );
}

#[test]
fn bare_urdf_uses_its_deepest_link_and_dls() {
    let urdf = concat!(env!("CARGO_MANIFEST_DIR"), "/robots/piper/piper.urdf");
    let (code, out, err) = r2rgen(&[
        "robot",
        "fk",
        "--robot",
        urdf,
        "--tip-link",
        "tcp",
        "--joints",
        "0,1,-1,0,0.5,0",
    ]);
    assert_eq!(code, 0, "{err}");
    let v = json(&out);
    assert_eq!(v["frame"], "base_link_from_tcp");
    let (code, out, err) = r2rgen(&["robot", "info", "--robot", urdf]);
    assert_eq!(code, 0, "{err}");
    let info = json(&out);
    assert_eq!(info["arms"][0]["ik"], "dls");
}

#[test]
fn sim_record_writes_a_bundle_that_inspect_reads() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bottle");
    let o = out.to_str().unwrap();
    let (code, stdout, err) = r2rgen(&[
        "sim",
        "record",
        "--task",
        "place_bottle",
        "--seed",
        "3",
        "--replays",
        "2",
        "--out",
        o,
    ]);
    assert_eq!(code, 0, "{err}");
    let v = json(&stdout);
    let frames = v["frames"].as_u64().unwrap();
    assert!(frames > 20, "{frames} frames");
    let pics = dir.path().join("pics");
    let (code, stdout, err) = r2rgen(&[
        "inspect",
        o,
        "--png",
        pics.to_str().unwrap(),
        "--frames",
        "3",
    ]);
    let png = pics.join("frame_000003.png");
    assert_eq!(code, 0, "{err}");
    let info = json(&stdout);
    assert_eq!(info["frames"].as_u64().unwrap(), frames);
    assert_eq!(info["replays"], 2);
    assert_eq!(info["task"], "place_bottle");
    // motion, grasp skill on the bottle, motion, place skill on the coaster with the bottle in hand
    let seg = info["segments"].as_array().unwrap();
    assert_eq!(seg.len(), 4);
    assert_eq!(seg[1]["target"], serde_json::json!([1]));
    assert_eq!(seg[3]["target"], serde_json::json!([2]));
    assert_eq!(seg[3]["in_hand"], serde_json::json!([1]));
    assert!(
        info["objects"][0]["mask_pixels"].as_u64().unwrap() > 300,
        "the bottle is visible in frame 0"
    );
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    // executing the recorded actions from the first-frame layout solves the task again
    let (code, stdout, err) = r2rgen(&["sim", "replay", o]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(json(&stdout)["success"], true);
    // the same seed records the same bundle
    let out2 = dir.path().join("bottle2");
    r2rgen(&[
        "sim",
        "record",
        "--task",
        "place_bottle",
        "--seed",
        "3",
        "--replays",
        "2",
        "--out",
        out2.to_str().unwrap(),
    ]);
    assert_eq!(
        std::fs::read(out.join("recording_1.mcap")).unwrap(),
        std::fs::read(out2.join("recording_1.mcap")).unwrap()
    );
    // refusing to overwrite, unknown task / camera, missing bundle: user errors
    for (args, needle) in [
        (vec!["sim", "record", "--out", o], "already exists"),
        (
            vec![
                "sim",
                "record",
                "--task",
                "juggle",
                "--out",
                "/tmp/r2rgen-never",
            ],
            "juggle",
        ),
        (
            vec![
                "sim",
                "record",
                "--camera",
                "top",
                "--out",
                "/tmp/r2rgen-never",
            ],
            "top",
        ),
        (
            vec!["inspect", "/nonexistent/bundle"],
            "/nonexistent/bundle: no such file or directory",
        ),
    ] {
        let (code, _, err) = r2rgen(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn sim_render_writes_a_picture() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("r.png");
    let (code, out, err) = r2rgen(&[
        "sim",
        "render",
        "--robot",
        "dual_piper",
        "--exact",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let v = json(&out);
    assert!(v["valid_pixels"].as_u64().unwrap() > 100_000);
    let (code, _, err) = r2rgen(&[
        "sim",
        "render",
        "--camera",
        "nope",
        "--out",
        png.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(err.contains("exterior"), "{err}");
}

#[test]
fn policy_info_run_and_their_errors() {
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny_ur5e");
    let dual = concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny_dual_piper");
    // a device that is no device, and float16 (r2rgen's CPU UNet) on a GPU, are the user's
    for (args, says) in [
        (&["--device", "gpu"][..], "--device gpu"),
        (&["--device", "cuda", "--precision", "f16"][..], "f32"),
    ] {
        let mut a = vec!["policy", "info", model, "--threads", "1"];
        a.extend_from_slice(args);
        let (code, _, err) = r2rgen(&a);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
    // on a GPU the default precision is float32 (the graph), so the load goes as far as
    // the runtime: described on the GPU, or its failure there named, never a CPU load
    let (code, stdout, err) = r2rgen(&["policy", "info", model, "--device", "cuda"]);
    assert!(!err.contains("precision"), "{err}");
    if code == 0 {
        let backend = json(&stdout)["backend"].clone();
        assert!(
            backend.is_null() || backend.as_str().unwrap_or_default().contains("on cuda:0"),
            "{backend}"
        );
    } else {
        assert_eq!(code, 2, "{err}");
        assert!(err.contains("--device cuda:0"), "{err}");
    }
    let (code, stdout, err) = r2rgen(&["policy", "info", model, "--threads", "1"]);
    assert_eq!(code, 0, "{err}");
    // the fixture says it is untrained where a user meets it
    assert!(err.contains("records no training"), "{err}");
    let info = json(&stdout);
    assert_eq!(info["state_dim"], 7);
    assert_eq!(info["global_cond_dim"], 384);
    // without the library, `info` still describes the model from policy.json (exit 0, a note,
    // no backend); the rest needs the library
    if err.contains("onnxruntime shared library was not found")
        && std::env::var("R2RGEN_REQUIRE_ORT").as_deref() != Ok("1")
    {
        assert!(info["backend"].is_null(), "{stdout}");
        eprintln!("SKIPPED: no onnxruntime library: {err}");
        return;
    }
    assert_eq!(info["reduced"]["int8"]["unet"], "unet_int8.onnx");
    // the default UNet is the native float16 one; float32 is a flag away
    let backend = info["backend"].as_str().unwrap_or_default();
    assert!(backend.starts_with("native float16 UNet"), "{backend}");
    let (code, stdout, err) = r2rgen(&[
        "policy",
        "info",
        model,
        "--threads",
        "1",
        "--precision",
        "f32",
    ]);
    assert_eq!(code, 0, "{err}");
    let backend = json(&stdout)["backend"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    assert!(backend.starts_with("ort ("), "{backend}");
    // the float16 predictions against float32's, column by column
    let (code, stdout, err) = r2rgen(&[
        "policy",
        "accuracy",
        model,
        "--threads",
        "1",
        "--draws",
        "3",
    ]);
    assert_eq!(code, 0, "{err}");
    // stderr is a pipe: progress comes as lines, the last one at 3/3
    assert!(err.contains("policy accuracy: 3/3 draws"), "{err}");
    let acc = json(stdout.trim_start_matches(|c| c != '{'));
    assert_eq!(acc["precision"], "float16");
    assert_eq!(acc["draws"], 3);
    assert_eq!(acc["within_goal"], true, "{stdout}");
    let cols = acc["columns"].as_array().unwrap();
    let names: Vec<&str> = cols.iter().map(|c| c["column"].as_str().unwrap()).collect();
    assert_eq!(names, ["x", "y", "z", "rx", "ry", "rz", "gripper"]);
    for c in cols {
        let (max, mean) = (c["max"].as_f64().unwrap(), c["mean"].as_f64().unwrap());
        assert!(max > 0.0 && mean > 0.0 && mean <= max, "{c}");
        assert!(max <= c["goal"].as_f64().unwrap(), "{c}");
    }
    for bad in [
        ["--precision", "f32"],
        ["--draws", "0"],
        ["--precision", "f8"],
    ] {
        let (code, _, err) = r2rgen(&["policy", "accuracy", model, bad[0], bad[1]]);
        assert_eq!(code, 2, "{bad:?}: {err}");
        assert!(err.contains(bad[0]), "{bad:?}: {err}");
    }
    // a recorded UR5e bundle through the live path
    let dir = tempfile::tempdir().unwrap();
    let bundle = dir.path().join("bottle");
    let b = bundle.to_str().unwrap();
    let (code, _, err) = r2rgen(&[
        "sim",
        "record",
        "--task",
        "place_bottle",
        "--seed",
        "5",
        "--replays",
        "1",
        "--out",
        b,
    ]);
    assert_eq!(code, 0, "{err}");
    let (code, stdout, err) = r2rgen(&["policy", "run", model, "--bundle", b, "--threads", "1"]);
    assert_eq!(code, 0, "{err}");
    let lines: Vec<&str> = stdout.lines().filter(|l| l.starts_with("frame ")).collect();
    assert!(lines.len() >= 3, "{stdout}");
    assert!(lines[0].starts_with("frame    0:"), "{}", lines[0]);
    // 7 predicted and 7 recorded numbers per line
    let numbers = lines[0].matches(['+', '-']).count();
    assert!(numbers >= 14, "{}", lines[0]);
    // the dual-arm model cannot run on a one-arm bundle: a user error naming both sides
    let (code, _, err) = r2rgen(&["policy", "run", dual, "--bundle", b, "--threads", "1"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("state 14") && err.contains("7 columns"),
        "{err}"
    );
    // a missing model directory
    let (code, _, err) = r2rgen(&["policy", "info", "/nonexistent/model"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("policy.json"), "{err}");
    let (code, _, err) = r2rgen(&["policy", "bench", model, "--runs", "3"]);
    assert_eq!(code, 2, "{err}");
}

#[test]
fn policy_info_describes_a_model_without_the_onnx_runtime() {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(["policy", "info"])
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny_ur5e"))
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("graphs unchecked"), "{err}");
    let v = json(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(v["backend"], serde_json::Value::Null);
    assert_eq!(v["horizon"], 16);
    assert_eq!(v["state_dim"], 7);
    assert_eq!(v["reduced"]["int8"]["bits"], 8);
}
