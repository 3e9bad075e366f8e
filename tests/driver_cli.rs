//! `r2rgen driver check` end to end: against the built-in fakes it prints
//! what the devices report, measured rates, and changes nothing; a device
//! that is not there, or a wrong argument, is exit 2 with one line.

#![cfg(all(feature = "ur5e", feature = "piper"))]

use std::process::Command;

fn r2rgen(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn the_ur5e_check_reads_version_modes_joints_and_rates_and_powers_nothing_on() {
    // 1.5 s: the rate is a count over the window, and a loaded machine
    // delays the fake's packages and then sends them together
    let (rc, out, err) = r2rgen(&[
        "driver",
        "check",
        "--rig",
        "ur5e",
        "--fake",
        "--seconds",
        "1.5",
    ]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["controller_version"], "5.15.0.1234");
    // the fake boots powered off, and a check leaves it so
    assert_eq!(v["robot_mode"], "POWER_OFF");
    assert_eq!(v["safety_mode"], "NORMAL");
    assert_eq!(v["runtime_state"], 1);
    let q: Vec<f64> = serde_json::from_value(v["joints_rad"].clone()).unwrap();
    assert_eq!(q.len(), 6);
    assert!((q[1] + 1.5449).abs() < 1e-3, "the rig's home: {q:?}");
    // the rig's TCP at home is (0.50, 0.133, 0.30) m in the URDF base; the
    // controller's base is a half turn about z from it
    let p: Vec<f64> = serde_json::from_value(v["base_from_ee_xyz_m"].clone()).unwrap();
    let c: Vec<f64> = serde_json::from_value(v["controller_tcp_pose"].clone()).unwrap();
    assert!(
        (p[0] - 0.5).abs() < 1e-6 && (p[2] - 0.3).abs() < 1e-6,
        "{p:?}"
    );
    assert!((c[0] + p[0]).abs() < 1e-9 && (c[1] + p[1]).abs() < 1e-9 && (c[2] - p[2]).abs() < 1e-9);
    let rate = v["rtde_packages_per_s"].as_f64().unwrap();
    // the recipe's 500 Hz, not a quarter or twice that
    assert!(rate > 400.0 && rate < 600.0, "{rate}");
    assert_eq!(v["rtde_malformed"], 0);
    assert!(v["gripper_reports_per_s"].as_f64().unwrap() > 20.0);
    assert!((v["gripper_width_m"].as_f64().unwrap() - 0.055).abs() < 1e-6);
}

#[test]
fn the_dual_piper_check_reads_both_arms_and_enables_nothing() {
    let (rc, out, err) = r2rgen(&["driver", "check", "--rig", "dual_piper", "--fake"]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let arms = v["arms"].as_array().unwrap();
    assert_eq!(arms.len(), 2);
    // the single PiPER (docs/robots.md's command): no task of its own, its
    // fake body stands at another task's table, seen by its wrist camera
    let (rc, single, err) = r2rgen(&["driver", "check", "--rig", "piper", "--fake"]);
    assert_eq!(rc, 0, "{err}");
    let s: serde_json::Value = serde_json::from_str(&single).unwrap();
    assert_eq!(s["arms"].as_array().map(Vec::len), Some(1), "{single}");
    assert_eq!(s["arms"][0]["arm_status_name"], "normal", "{single}");
    for (a, name) in arms.iter().zip(["left", "right"]) {
        assert_eq!(a["arm"], name);
        assert_eq!(a["interface"], format!("mem:{name}"));
        assert_eq!(a["arm_status_name"], "normal");
        assert_eq!(a["ctrl_mode"], 0, "standby: nothing switched it");
        assert_eq!(
            a["motors_enabled"],
            serde_json::json!([false, false, false, false, false, false])
        );
        let q: Vec<f64> = serde_json::from_value(a["joints_rad"].clone()).unwrap();
        // the rig's home, to the wire's 0.001 deg
        for (x, h) in q.iter().zip([0.0, 1.2, -1.0, 0.0, 0.6, 0.0]) {
            assert!((x - h).abs() < 1e-5, "{q:?}");
        }
        let hz = a["joint_feedback_per_s"].as_f64().unwrap();
        assert!(hz > 100.0 && hz <= 201.0, "{hz}");
        assert_eq!(a["malformed"], 0);
    }
}

#[test]
fn a_device_that_is_not_there_or_a_wrong_argument_is_exit_2_with_one_line() {
    // a port nobody listens on (bound, then closed)
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let host = format!("127.0.0.1:{port}");
    for (args, want) in [
        (
            vec![
                "--rig",
                "ur5e",
                "--host",
                "127.0.0.1",
                "--timeout-ms",
                "300",
            ],
            "dashboard 127.0.0.1:29999",
        ),
        (vec!["--rig", "ur5e", "--host", host.as_str()], "refused"),
        (vec!["--rig", "ur5e"], "needs --host"),
        (
            vec!["--rig", "ur5e", "--host", "127.0.0.1:x"],
            "the port is not a number",
        ),
        (
            vec!["--rig", "dual_piper", "--can", "can0"],
            "1 interfaces for the 2 arms",
        ),
        (vec!["--rig", "nope", "--fake"], "--rig nope"),
        (
            vec!["--rig", "ur5e", "--fake", "--seconds", "0"],
            "--seconds 0",
        ),
    ] {
        let mut a = vec!["driver", "check"];
        a.extend(args.iter());
        let (rc, out, err) = r2rgen(&a);
        assert_eq!(rc, 2, "{a:?}: {err}");
        assert!(out.is_empty(), "{a:?}: {out}");
        assert_eq!(err.trim().lines().count(), 1, "{a:?}: {err}");
        assert!(err.contains(want), "{a:?}: {err}");
    }
}

#[test]
fn deploy_runs_the_rigs_real_drivers_against_the_fakes_and_refuses_what_cannot_run() {
    // the dual PiPER over CAN frames, on the virtual clock: solved, and in
    // the same number of commands as the sim backend (one per servo period)
    let args = ["deploy", "--task", "grasp_box", "--episodes", "1"];
    let run = |extra: &[&str]| {
        let mut a = args.to_vec();
        a.extend_from_slice(extra);
        let (rc, out, err) = r2rgen(&a);
        assert_eq!(rc, 0, "{a:?}: {err}");
        serde_json::from_str::<serde_json::Value>(&out).unwrap()
    };
    let can = run(&["--backend", "dual_piper", "--fake"]);
    let sim = run(&[]);
    assert_eq!(can["config"]["backend"], "dual_piper");
    assert_eq!(can["config"]["hardware"]["fake"], true);
    assert_eq!(can["episodes"][0]["success"], true, "{can}");
    let (c, s) = (
        &can["episodes"][0]["outcome"],
        &sim["episodes"][0]["outcome"],
    );
    assert_eq!(c["state"], "stopped");
    let ticks = c["ticks"].as_u64().unwrap();
    assert_eq!(c["commands"].as_u64().unwrap(), 40 * (ticks - 1));
    assert!(
        ticks.abs_diff(s["ticks"].as_u64().unwrap()) <= 1,
        "{c} vs {s}"
    );
    // the UR5e over RTDE and the WSG-50 protocol, in real time: 10 ticks
    let (rc, out, err) = r2rgen(&[
        "deploy",
        "--backend",
        "ur5e",
        "--fake",
        "--clock",
        "wall",
        "--episodes",
        "1",
        "--max-ticks",
        "10",
    ]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let o = &v["episodes"][0]["outcome"];
    assert_eq!(o["state"], "stopped", "{o}");
    assert_eq!(o["commands"], 10 * 100, "500 Hz: 100 periods a tick");
    for (args, want) in [
        (
            vec!["--backend", "ur5e"],
            "expert: the expert plans from the sim's true state",
        ),
        (
            vec!["--backend", "ur5e", "--policy", "models/tiny_ur5e"],
            "hardware runs in real time",
        ),
        (
            vec![
                "--backend",
                "ur5e",
                "--policy",
                "models/tiny_ur5e",
                "--clock",
                "wall",
                "--episodes",
                "2",
            ],
            "episodes = 1",
        ),
        (
            vec![
                "--backend",
                "ur5e",
                "--policy",
                "models/tiny_ur5e",
                "--clock",
                "wall",
            ],
            "hardware.host",
        ),
        #[cfg(not(feature = "iceoryx2"))]
        (
            vec![
                "--backend",
                "ur5e",
                "--policy",
                "models/tiny_ur5e",
                "--clock",
                "wall",
                "--host",
                "127.0.0.1:9",
            ],
            "iceoryx2 camera service",
        ),
        (vec!["--backend", "ur5e", "--fake"], "clock = \"wall\""),
        (
            vec!["--backend", "dual_piper", "--fake"],
            "but task place_bottle runs on ur5e",
        ),
        (
            vec!["--backend", "kuka"],
            "kuka: expected sim, ur5e, piper or dual_piper",
        ),
    ] {
        let mut a = vec!["deploy"];
        a.extend(args.iter());
        if !a.contains(&"--episodes") {
            a.extend(["--episodes", "1"]);
        }
        let (rc, _, err) = r2rgen(&a);
        assert_eq!(rc, 2, "{a:?}: {err}");
        assert!(err.contains(want), "{a:?}: {err}");
    }
}

/// URSim in a container maps its ports elsewhere: `--dashboard-port` and
/// `--script-port` reach them (the check always dialled 29999 and 30003).
#[test]
fn the_ur_check_reaches_a_controller_on_remapped_ports() {
    use r2rgen::drivers::WallClock;
    use r2rgen::drivers::sim::SimBackend;
    use r2rgen::drivers::ur::fake::{Body, FakeUr, FakeWsg};
    use r2rgen::robot::builtin_rig;
    use r2rgen::sim::task::TaskSpec;
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let b = SimBackend::new(task.clone(), rig, task.default_layout(), "exterior", 500.0);
    let (_, robot, _) = b.build(WallClock::default()).unwrap();
    let body = Body::new(Box::new(robot)).unwrap();
    let (ur, wsg) = (
        FakeUr::start(body.clone()).unwrap(),
        FakeWsg::start(body).unwrap(),
    );
    let port = |a: &str| a.rsplit_once(':').unwrap().1.to_string();
    let (dashboard, script) = (port(&ur.dashboard_addr), port(&ur.script_addr));
    // the check on the fake's own ports, with `extra`
    let on_ports = |extra: &[&str]| {
        let mut a = vec![
            "driver",
            "check",
            "--rig",
            "ur5e",
            "--host",
            &ur.rtde_addr,
            "--dashboard-port",
            &dashboard,
            "--script-port",
            &script,
            "--timeout-ms",
            "500",
        ];
        a.extend_from_slice(extra);
        r2rgen(&a)
    };
    let (rc, out, err) = on_ports(&["--gripper", &wsg.addr]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    // the fake answered on its own ports (a check powers nothing on)
    assert_eq!(v["robot_mode"], "POWER_OFF", "{out}");
    assert!(
        v["joints_rad"].as_array().is_some_and(|q| q.len() == 6),
        "{out}"
    );
    // the arm alone: no WSG-50 dialled (by default its host's port 1000,
    // where nobody answers here)
    let (rc, out, err) = on_ports(&["--no-gripper"]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["gripper"], "none", "{out}");
    assert!(v["gripper_width_m"].is_null(), "{out}");
    assert!(v["rtde_packages_per_s"].as_f64().unwrap() > 100.0, "{out}");
    let (rc, _, err) = on_ports(&[]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("127.0.0.1:1000"), "{err}");
    // without the flag it dials 29999, where nobody answers here
    let (rc, _, err) = r2rgen(&[
        "driver",
        "check",
        "--rig",
        "ur5e",
        "--host",
        &ur.rtde_addr,
        "--timeout-ms",
        "300",
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains(":29999"), "{err}");
}
