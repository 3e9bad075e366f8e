//! Deploy configs (`configs/deploy/*.toml`) and `r2rgen deploy` as a user
//! runs it: the shipped files parse and run, the built-in defaults are
//! what `ur5e.toml` spells out, mistakes are refused naming file and field
//! with exit code 2.

use std::path::Path;
use std::process::Command;

use r2rgen::robot::builtin_rig;
use r2rgen::runtime::Merge;
use r2rgen::runtime::config::{ClockKind, DeployConfig, MergeKind};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn r2rgen(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(args)
        .current_dir(root())
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

#[test]
fn the_shipped_configs_parse_and_ur5e_toml_is_the_built_in_default() {
    let ur5e = DeployConfig::load(&root().join("configs/deploy/ur5e.toml")).unwrap();
    // the file names what the defaults leave to the task and the rig
    let want = DeployConfig {
        rig: Some("ur5e".into()),
        camera: Some("exterior".into()),
        servo_hz: Some(500.0),
        ..DeployConfig::default()
    };
    assert_eq!(ur5e, want);
    let rig = builtin_rig("ur5e").unwrap();
    let p = Path::new("ur5e.toml");
    assert_eq!(
        ur5e.loop_config(&rig, p).unwrap(),
        DeployConfig::default().loop_config(&rig, p).unwrap()
    );
    assert_eq!(ur5e.servo_hz(&rig), 500.0);
    let piper = DeployConfig::load(&root().join("configs/deploy/dual_piper.toml")).unwrap();
    let rig = builtin_rig("dual_piper").unwrap();
    let c = piper.loop_config(&rig, p).unwrap();
    assert_eq!(c.limits.box_min, vec![[-0.7, -0.7, -0.3]; 2]);
    assert_eq!(c.limits.box_max, vec![[0.7, 0.7, 0.7]; 2]);
    assert_eq!(piper.servo_hz(&rig), 200.0);
    assert_eq!(DeployConfig::default().servo_hz(&rig), 200.0);
    assert_eq!(piper.task, "grasp_box");
}

#[test]
fn every_field_reaches_the_loop_config() {
    let text = r#"
[loop]
rate_hz = 10.0
replan_below = 3
inference_latency_ms = 80.0
inference_budget_ms = 400.0
splice = false
merge = "ensemble"
ensemble_m = 0.2
max_ticks = 50
max_frame_age_ms = 40.0

[limits]
reach_m = 0.9
max_tcp_speed = 0.5
max_joint_speed = 1.5
max_row_step_m = 0.05
"#;
    let c = DeployConfig::parse(text, Path::new("x.toml")).unwrap();
    assert_eq!(c.loop_.merge, MergeKind::Ensemble);
    assert_eq!(c.clock, ClockKind::Virtual);
    let rig = builtin_rig("ur5e").unwrap();
    let l = c.loop_config(&rig, Path::new("x.toml")).unwrap();
    assert_eq!(l.rate_hz, 10.0);
    assert_eq!(l.replan_below, 3);
    assert!((l.inference_latency_s - 0.08).abs() < 1e-12);
    assert!((l.inference_budget_s - 0.4).abs() < 1e-12);
    assert!(!l.splice);
    assert_eq!(l.merge, Merge::Ensemble { m: 0.2 });
    assert_eq!(l.max_ticks, 50);
    assert!((l.max_frame_age_s - 0.04).abs() < 1e-12);
    assert_eq!(l.limits.box_min, vec![[-0.9, -0.9, -0.45]]);
    assert_eq!(l.limits.box_max, vec![[0.9, 0.9, 0.9]]);
    assert_eq!(l.limits.max_tcp_speed, 0.5);
    assert_eq!(l.limits.max_joint_speed, 1.5);
    assert_eq!(l.limits.max_row_step_m, 0.05);
}

#[test]
fn config_mistakes_name_the_file_and_the_field() {
    let rig = builtin_rig("ur5e").unwrap();
    let p = Path::new("bad.toml");
    let parse = |t: &str| DeployConfig::parse(t, p).map_err(|e| e.to_string());
    let e = parse("[loop]\nrate_hz = 5.0\nreplan_belo = 2\n").unwrap_err();
    assert!(
        e.starts_with("bad.toml: ") && e.contains("replan_belo"),
        "{e}"
    );
    let e = parse("polcy = \"expert\"\n").unwrap_err();
    assert!(e.contains("polcy"), "{e}");
    let e = parse("clock = \"sundial\"\n").unwrap_err();
    assert!(e.contains("sundial"), "{e}");
    let e = parse("[limits]\nmax_tcp_speed = \"fast\"\n").unwrap_err();
    assert!(e.contains("max_tcp_speed"), "{e}");
    let checked = |t: &str| {
        DeployConfig::parse(t, p)
            .unwrap()
            .loop_config(&rig, p)
            .map_err(|e| e.to_string())
    };
    for (text, field) in [
        ("[loop]\nrate_hz = 0.0\n", "loop.rate_hz"),
        ("[loop]\nrate_hz = -5.0\n", "loop.rate_hz"),
        (
            "[loop]\ninference_budget_ms = 0.0\n",
            "loop.inference_budget_ms",
        ),
        ("[loop]\nmax_frame_age_ms = -1.0\n", "loop.max_frame_age_ms"),
        (
            "[loop]\ninference_latency_ms = -1.0\n",
            "loop.inference_latency_ms",
        ),
        ("[loop]\nensemble_m = -0.5\n", "loop.ensemble_m"),
        ("[loop]\nmax_ticks = 0\n", "loop.max_ticks"),
        ("[limits]\nreach_m = 0.0\n", "limits.reach_m"),
        ("[limits]\nmax_tcp_speed = 0.0\n", "limits.max_tcp_speed"),
        (
            "[limits]\nmax_joint_speed = -1.0\n",
            "limits.max_joint_speed",
        ),
        ("[limits]\nmax_row_step_m = 0.0\n", "limits.max_row_step_m"),
        ("servo_hz = 2.0\n", "servo_hz"),
        (
            "[[limits.box]]\nmin = [0.0, 0.0, 0.0]\nmax = [1.0, 1.0, 1.0]\n[[limits.box]]\nmin = [0.0, 0.0, 0.0]\nmax = [1.0, 1.0, 1.0]\n",
            "limits.box",
        ),
        (
            "[[limits.box]]\nmin = [0.0, 0.0, 1.0]\nmax = [1.0, 1.0, 1.0]\n",
            "limits.box[0]",
        ),
    ] {
        let e = checked(text).unwrap_err();
        assert!(
            e.starts_with(&format!("bad.toml: {field}: ")),
            "{text}: {e}"
        );
    }
    // the bounds themselves are allowed
    assert!(
        checked("[loop]\ninference_latency_ms = 0.0\nensemble_m = 0.0\nmax_ticks = 1\n").is_ok()
    );
    assert!(checked("servo_hz = 5.0\n").is_ok());
}

#[test]
fn deploy_runs_a_shipped_config_and_refuses_bad_ones_with_exit_2() {
    let (code, out, err) = r2rgen(&[
        "deploy",
        "--config",
        "configs/deploy/dual_piper.toml",
        "--episodes",
        "1",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["task"], "grasp_box");
    assert_eq!(v["successes"], 1, "{err}");
    assert_eq!(v["config"]["servo_hz"], 200.0);
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "task = \"place_bottle\"\n[loop]\nrate_hz = 0.0\n").unwrap();
    let (code, _, err) = r2rgen(&["deploy", "--config", bad.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("bad.toml") && err.contains("loop.rate_hz"),
        "{err}"
    );
    std::fs::write(&bad, "rig = \"dual_piper\"\n").unwrap();
    let (code, _, err) = r2rgen(&["deploy", "--config", bad.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("rig") && err.contains("runs on ur5e"), "{err}");
    let (code, _, err) = r2rgen(&["deploy", "--config", "configs/deploy/nope.toml"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("nope.toml"), "{err}");
    for (flag, value) in [
        ("--clock", "sundial"),
        ("--merge", "average"),
        ("--latency-ms", "-3"),
        ("--episodes", "0"),
        ("--policy", "no/such/model"),
        ("--camera", "nope"),
        ("--device", "gpu"),
        ("--device", "cuda:x"),
    ] {
        let (code, _, err) = r2rgen(&["deploy", flag, value]);
        assert_eq!(code, 2, "{flag} {value}: {err}");
    }
    // the native float16 UNet (the default precision) runs on the CPU only
    let (code, _, err) = r2rgen(&["deploy", "--device", "cuda"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("precision") && err.contains("\"f32\""),
        "{err}"
    );
    // a model on a GPU this machine lacks: the runtime's failure (exit 1), naming the
    // device, not a run on the CPU; where a GPU is there, it runs
    let (code, _, err) = r2rgen(&[
        "deploy",
        "--policy",
        "models/tiny_ur5e",
        "--clock",
        "wall",
        "--device",
        "cuda",
        "--precision",
        "f32",
        "--episodes",
        "1",
        "--max-ticks",
        "2",
    ]);
    // whether this machine runs a model on cuda at all, from the policy command
    let (gpu, _, gpu_err) = r2rgen(&["policy", "info", "models/tiny_ur5e", "--device", "cuda"]);
    if err.contains("onnxruntime shared library was not found") {
        eprintln!("SKIPPED: a model on cuda: no onnxruntime library: {err}");
    } else if gpu == 0 {
        assert_eq!(code, 0, "{err}");
    } else {
        assert!(gpu_err.contains("--device cuda:0"), "{gpu_err}");
        assert_eq!(code, 1, "{err}");
        assert!(err.contains("--device cuda:0"), "{err}");
    }
}

#[test]
fn deploy_replay_reproduces_a_logged_episode_and_says_when_it_does_not() {
    let tmp = tempfile::tempdir().unwrap();
    let logs = tmp.path().join("logs");
    let (code, _, err) = r2rgen(&[
        "deploy",
        "--config",
        "configs/deploy/dual_piper.toml",
        "--episodes",
        "1",
        "--log",
        logs.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let log = logs.join("episode_0000.mcap");
    let (code, out, err) = r2rgen(&["deploy", "--replay", log.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["identical"], true, "{err}");
    assert!(v["comparison"]["compared"].as_u64().unwrap() > 100);
    assert!(err.contains("0 differing"), "{err}");
    // a change of the loop shows: exit 1, the comparison on stdout
    let (code, out, err) = r2rgen(&[
        "deploy",
        "--replay",
        log.to_str().unwrap(),
        "--max-ticks",
        "5",
    ]);
    assert_eq!(code, 1, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["identical"], false);
    assert!(v["comparison"]["missing"].as_u64().unwrap() > 0);
    // a real-time run replays too (on its own timeline: the wall clock's
    // start is not 0, frames are handled a few servo periods into a tick)
    let wall = tmp.path().join("wall");
    let (code, _, err) = r2rgen(&[
        "deploy",
        "--config",
        "configs/deploy/dual_piper.toml",
        "--episodes",
        "1",
        "--clock",
        "wall",
        "--log",
        wall.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let (code, out, err) = r2rgen(&[
        "deploy",
        "--replay",
        wall.join("episode_0000.mcap").to_str().unwrap(),
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    if code == 1 && v["late_observations_recorded"].as_u64() > Some(0) {
        // the recorded run was starved of CPU (other tests, another job):
        // a frame handled a tick late cannot be replayed exactly, and the
        // replay must say so
        assert!(err.contains("cannot reproduce those ticks"), "{err}");
        eprintln!(
            "SKIPPED the real-time replay's exactness: the recording has late frames ({err})"
        );
        return;
    }
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["comparison"]["differing"], 0, "{err}");
    assert_eq!(v["comparison"]["mistimed"], 0, "{err}");
    // the user's mistakes: exit 2, the file named
    let junk = tmp.path().join("junk.mcap");
    std::fs::write(&junk, b"junk").unwrap();
    for (file, extra) in [
        (junk.to_str().unwrap(), None),
        ("no/such/log.mcap", None),
        (log.to_str().unwrap(), Some("expert")),
    ] {
        let mut args = vec!["deploy", "--replay", file];
        if let Some(p) = extra {
            args.extend(["--policy", p]);
        }
        let (code, _, err) = r2rgen(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
    }
    // the directory of logs instead of a log: the error points at one
    let (code, _, err) = r2rgen(&["deploy", "--replay", logs.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("not a source bundle") && err.contains("episode_0000.mcap"),
        "{err}"
    );
}

/// A log recorded with a model replays with that model to the same
/// commands: the model's warm-up (before the episode) reads the first
/// recorded frame without consuming it, as the recorded run's warm-up read
/// a frame that was never logged.
#[test]
fn deploy_replay_with_the_recorded_model_reproduces_its_commands() {
    let tmp = tempfile::tempdir().unwrap();
    let logs = tmp.path().join("logs");
    let (code, _, err) = r2rgen(&[
        "deploy",
        "--policy",
        "models/tiny_ur5e",
        "--task",
        "place_bottle",
        "--episodes",
        "1",
        "--log",
        logs.to_str().unwrap(),
    ]);
    if err.contains("onnxruntime shared library was not found")
        && std::env::var("R2RGEN_REQUIRE_ORT").as_deref() != Ok("1")
    {
        eprintln!("SKIPPED: a model's replay: no onnxruntime library: {err}");
        return;
    }
    // the fixture model is untrained: it may hold on its first chunk (an
    // action jump), and deploy then exits 1 after writing its log
    assert!(
        code == 0 || (code == 1 && err.contains("ended holding")),
        "{err}"
    );
    let log = logs.join("episode_0000.mcap");
    let (code, out, err) = r2rgen(&[
        "deploy",
        "--replay",
        log.to_str().unwrap(),
        "--policy",
        "models/tiny_ur5e",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(code, 0, "{err}");
    assert_eq!(v["identical"], true, "{err}");
    let c = &v["comparison"];
    assert!(c["compared"].as_u64().unwrap() > 0, "{err}");
    assert_eq!(c["differing"], 0, "{err}");
    assert_eq!(c["missing"], 0, "{err}");
}

#[test]
fn eval_policy_runs_the_grid_and_counts_every_condition() {
    let (code, out, err) = r2rgen(&[
        "eval",
        "policy",
        "--config",
        "configs/deploy/dual_piper.toml",
        "--grid",
        "2",
        "--rotations",
        "1",
        "--bases",
        "3",
        "--base-shift",
        "0.6",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let conds = v["conditions"].as_array().unwrap();
    assert_eq!(conds.len(), 2 * 2 * 3);
    assert_eq!(v["episodes"], 12);
    // four distinct placements, each at three base poses
    let mut layouts: Vec<String> = conds.iter().map(|c| c["layout"].to_string()).collect();
    layouts.sort();
    layouts.dedup();
    assert_eq!(layouts.len(), 4);
    let ys: Vec<f64> = conds
        .iter()
        .map(|c| c["base_y_m"].as_f64().unwrap())
        .collect();
    assert_eq!(&ys[..3], &[-0.6, 0.0, 0.6]);
    // the expert solves every docked condition; 0.6 m off the dock it
    // cannot reach, and each such failure is counted with its reason
    for c in conds {
        let docked = c["base_y_m"].as_f64().unwrap() == 0.0;
        assert_eq!(c["success"], docked, "{c}");
        assert!(c["reason"].as_str().is_some_and(|r| !r.is_empty()), "{c}");
    }
    assert_eq!(v["successes"], 4);
    assert!(err.contains("| all | 4/12 (33 %) |"), "{err}");
    // stderr is a pipe here: progress comes as lines, each tenth and the last
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("eval policy: "))
        .collect();
    assert!(lines.len() >= 10, "{err}");
    assert!(
        lines
            .last()
            .is_some_and(|l| l.starts_with("eval policy: 12/12 episodes, 4 succeeded (")),
        "{err}"
    );
    assert!(
        err.contains("| base 1 (+0.000 m along y) | 4/4 (100 %) |"),
        "{err}"
    );
    for bad in [
        ["--grid", "0"],
        ["--bases", "21"],
        ["--base-shift", "-1"],
        ["--episodes", "3"],
    ] {
        let (code, _, err) = r2rgen(&["eval", "policy", bad[0], bad[1]]);
        assert_eq!(code, 2, "{bad:?}: {err}");
    }
    // a task whose objects share one region cannot be placed: exit 2, not "0/0"
    let tmp = tempfile::tempdir().unwrap();
    let task = tmp.path().join("crowded.toml");
    let text = std::fs::read_to_string(root().join("configs/tasks/store_item.toml")).unwrap();
    let mut t: toml::Table = toml::from_str(&text).unwrap();
    let objects = t["objects"].as_array_mut().unwrap();
    for key in ["region", "layout"] {
        let v = objects[0][key].clone();
        objects[1].as_table_mut().unwrap().insert(key.into(), v);
    }
    std::fs::write(&task, toml::to_string(&t).unwrap()).unwrap();
    // a 2 x 2 grid, one rotation, one base pose
    let eval_once = |task: &str| {
        r2rgen(&[
            "eval",
            "policy",
            "--config",
            "configs/deploy/dual_piper.toml",
            "--task",
            task,
            "--grid",
            "2",
            "--rotations",
            "1",
            "--bases",
            "1",
        ])
    };
    let (code, _, err) = eval_once(task.to_str().unwrap());
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("none of the 4 placements") && err.contains("cannot place"),
        "{err}"
    );
    // store_item's own protocol places its objects
    let (code, out, err) = eval_once("store_item");
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["episodes"], 4, "{err}");
    assert_eq!(v["successes"], 4, "the expert stores the banana: {err}");
}

/// A copy of `models/NAME` whose policy.json gets `edit`.
fn model_copy(name: &str, dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) -> String {
    std::fs::create_dir_all(dir).unwrap();
    for e in std::fs::read_dir(root().join("models").join(name)).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.join(e.file_name())).unwrap();
    }
    let path = dir.join("policy.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    dir.to_str().unwrap().to_string()
}

#[test]
fn the_rows_rotation_comes_from_the_model_and_a_different_one_is_refused() {
    // the expert's rows: rotvec_home, recorded resolved in the run's config
    let (code, out, err) = r2rgen(&["deploy", "--episodes", "1", "--max-ticks", "2"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["config"]["rotation"], "rotvec_home", "{out}");
    let tmp = tempfile::tempdir().unwrap();
    // a rotation whose per-arm width does not divide the rows: refused on load
    let m = model_copy("tiny_ur5e", &tmp.path().join("rot6d"), |v| {
        v["rotation"] = "rot6d".into();
    });
    let (code, _, err) = r2rgen(&["deploy", "--policy", &m, "--episodes", "1"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("policy.json") && err.contains("rotation") && err.contains("rot6d"),
        "{err}"
    );
    // the model says rotvec_home: asking for quat rows is refused, naming both
    let m = model_copy("tiny_ur5e", &tmp.path().join("rotvec"), |v| {
        v["rotation"] = "rotvec_home".into();
    });
    let (code, _, err) = r2rgen(&["deploy", "--policy", &m, "--rotation", "quat"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("rotation") && err.contains("quat") && err.contains("trained on rotvec_home"),
        "{err}"
    );
    // unset: the model's, through the loop (needs onnxruntime); given and
    // the same as the model's: accepted
    let plain = root().join("models/tiny_ur5e");
    for (model, flag) in [
        (m.as_str(), None),
        (m.as_str(), Some("rotvec_home")),
        (plain.to_str().unwrap(), None),
    ] {
        let mut args = vec![
            "deploy",
            "--policy",
            model,
            "--episodes",
            "1",
            "--max-ticks",
            "3",
        ];
        if let Some(r) = flag {
            args.extend(["--rotation", r]);
        }
        let (code, out, err) = r2rgen(&args);
        if code == 2
            && err.contains("onnxruntime shared library was not found")
            && std::env::var_os("R2RGEN_REQUIRE_ORT").is_none()
        {
            eprintln!("SKIPPED the model half: no onnxruntime ({err})");
            return;
        }
        // the untrained fixture holds on its first chunk (an action jump):
        // exit 1 after the report, which still says the rows' rotation
        assert!(
            code == 0 || (code == 1 && err.contains("ended holding")),
            "{model}: {err}"
        );
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(v["config"]["rotation"], "rotvec_home", "{model}: {out}");
    }
}

#[test]
fn deploy_replays_a_source_bundle_against_its_recorded_actions() {
    let tmp = tempfile::tempdir().unwrap();
    let b = tmp.path().join("bundle");
    let b = b.to_str().unwrap();
    let (code, _, err) = r2rgen(&["sim", "record", "--replays", "2", "--out", b]);
    assert_eq!(code, 0, "{err}");
    // the recorded actions through the loop: every chunk row is the
    // recorded row of its time (an off-by-one tick would differ: the arm moves)
    for recording in ["0", "1"] {
        let (code, out, err) = r2rgen(&["deploy", "--replay", b, "--recording", recording]);
        assert_eq!(code, 0, "{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        let e = &v["action_errors"];
        let frames = v["frames"].as_u64().unwrap();
        assert!(frames > 20, "{out}");
        assert_eq!(v["outcome"]["ticks"].as_u64(), Some(frames), "{err}");
        assert!(e["rows"].as_u64().unwrap() >= frames, "{e}");
        for x in e["max_abs"].as_array().unwrap() {
            assert_eq!(x.as_f64(), Some(0.0), "{e}");
        }
        assert!(
            v["outcome"]["commands"].as_u64().unwrap() > 100 * (frames - 2),
            "{err}"
        );
        assert_eq!(v["config"]["rotation"], "rotvec_home");
    }
    // what a user gets wrong: a recording the bundle lacks, the expert, a broken bundle
    let (code, _, err) = r2rgen(&["deploy", "--replay", b, "--recording", "5"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("recording 5") && err.contains("bundle"),
        "{err}"
    );
    let (code, _, err) = r2rgen(&["deploy", "--replay", b, "--policy", "expert"]);
    assert_eq!(code, 2, "{err}");
    let broken = tmp.path().join("broken");
    std::fs::create_dir(&broken).unwrap();
    let (code, _, err) = r2rgen(&["deploy", "--replay", broken.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("setup.toml"), "{err}");
    // a model on the human demo's frames: its chunks measured against the
    // recorded actions (random weights: far from them, but finite)
    let model = root().join("models/tiny_ur5e");
    let (code, out, err) = r2rgen(&["deploy", "--replay", b, "--policy", model.to_str().unwrap()]);
    if code == 2
        && err.contains("onnxruntime shared library was not found")
        && std::env::var_os("R2RGEN_REQUIRE_ORT").is_none()
    {
        eprintln!("SKIPPED the model half: no onnxruntime ({err})");
        return;
    }
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let e = &v["action_errors"];
    assert!(e["rows"].as_u64().unwrap() > 0, "{e}");
    let worst = e["max_position_m"][0].as_f64().unwrap();
    assert!(worst.is_finite() && worst > 1e-4, "{e}");
}

/// `configs/deploy/NAME.toml` with `table.key` set to `value`.
fn shipped_with(name: &str, table: Option<&str>, key: &str, value: toml::Value) -> String {
    let text = std::fs::read_to_string(root().join(format!("configs/deploy/{name}.toml"))).unwrap();
    let mut t: toml::Table = text.parse().unwrap();
    match table {
        Some(tb) => {
            t.entry(tb)
                .or_insert_with(|| toml::Value::Table(Default::default()))
                .as_table_mut()
                .unwrap()
                .insert(key.into(), value);
        }
        None => {
            t.insert(key.into(), value);
        }
    }
    toml::to_string(&t).unwrap()
}

#[test]
fn absurd_values_in_a_shipped_config_are_refused_naming_the_field_and_the_rigs_limit() {
    use r2rgen::runtime::config::RigBounds;
    let p = Path::new("absurd.toml");
    // the bounds come from the rig's own description
    let ur = builtin_rig("ur5e").unwrap();
    let b = RigBounds::of(&ur);
    assert!(
        (b.joint_speed - std::f64::consts::PI).abs() < 1e-12,
        "{b:?}"
    );
    // UR5e: 0.85 m reach; its links' offsets base to TCP sum to more
    assert!(b.length_m > 0.85 && b.length_m < 2.0, "{b:?}");
    assert!((b.tcp_speed - b.length_m * b.joint_speed).abs() < 1e-12);
    let piper = builtin_rig("dual_piper").unwrap();
    assert!((RigBounds::of(&piper).joint_speed - 3.0).abs() < 1e-12);
    let f = toml::Value::Float;
    for (name, rig) in [("ur5e", &ur), ("dual_piper", &piper)] {
        // the shipped file itself passes, and so do the defaults on this rig
        let ok = DeployConfig::load(&root().join(format!("configs/deploy/{name}.toml"))).unwrap();
        ok.loop_config(rig, p).unwrap();
        let l = DeployConfig::default().loop_config(rig, p).unwrap();
        assert!(l.limits.max_joint_speed <= RigBounds::of(rig).joint_speed + 1e-12);
        for (table, key, v, field) in [
            (
                Some("limits"),
                "max_tcp_speed",
                f(1e9),
                "limits.max_tcp_speed",
            ),
            (
                Some("limits"),
                "max_joint_speed",
                f(1e9),
                "limits.max_joint_speed",
            ),
            (
                Some("limits"),
                "max_joint_speed",
                f(3.3),
                "limits.max_joint_speed",
            ),
            (Some("limits"), "reach_m", f(1e9), "limits.reach_m"),
            (
                Some("limits"),
                "max_row_step_m",
                f(1e9),
                "limits.max_row_step_m",
            ),
            (Some("loop"), "rate_hz", f(1e-9), "loop.rate_hz"),
            (Some("loop"), "rate_hz", f(1e4), "loop.rate_hz"),
            (None, "servo_hz", f(1e12), "servo_hz"),
            (
                Some("loop"),
                "inference_budget_ms",
                f(1e9),
                "loop.inference_budget_ms",
            ),
            (
                Some("loop"),
                "max_frame_age_ms",
                f(1e9),
                "loop.max_frame_age_ms",
            ),
            (
                Some("loop"),
                "inference_latency_ms",
                f(1e9),
                "loop.inference_latency_ms",
            ),
            (Some("loop"), "ensemble_m", f(1e9), "loop.ensemble_m"),
            (
                Some("loop"),
                "max_ticks",
                toml::Value::Integer(1 << 40),
                "loop.max_ticks",
            ),
        ] {
            let text = shipped_with(name, table, key, v.clone());
            let e = DeployConfig::parse(&text, p)
                .unwrap()
                .loop_config(rig, p)
                .map(drop)
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with(&format!("absurd.toml: {field}: "))
                    && (e.contains("above") || e.contains("outside")),
                "{name}: {key} = {v}: {e}"
            );
        }
    }
    // a box corner a kilometre away
    let text = "[[limits.box]]\nmin = [-1000.0, -0.5, -0.5]\nmax = [0.5, 0.5, 0.5]\n";
    let e = DeployConfig::parse(text, p)
        .unwrap()
        .loop_config(&ur, p)
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("absurd.toml: limits.box[0]: "), "{e}");
    // the CLI refuses it with exit 2 before anything runs, for the sim and
    // for hardware alike
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("fast.toml");
    std::fs::write(
        &bad,
        shipped_with("ur5e", Some("limits"), "max_joint_speed", f(1e9)),
    )
    .unwrap();
    for extra in [
        &[][..],
        &[
            "--backend",
            "ur5e",
            "--host",
            "127.0.0.1:1",
            "--policy",
            "models/tiny_ur5e",
            "--clock",
            "wall",
            "--episodes",
            "1",
        ][..],
    ] {
        let mut args = vec!["deploy", "--config", bad.to_str().unwrap()];
        args.extend_from_slice(extra);
        let (code, _, err) = r2rgen(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains("limits.max_joint_speed"), "{args:?}: {err}");
    }
}

/// A one-arm model on a two-arm task is named as a model for another robot
/// (it was a puzzle of row widths).
#[test]
fn a_model_for_another_robot_is_refused_as_such() {
    let (code, _, err) = r2rgen(&[
        "deploy",
        "--policy",
        "models/tiny_ur5e",
        "--task",
        "grasp_box",
        "--episodes",
        "1",
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("a model for another robot")
            && err.contains("7 wide (1 arm(s) in rotvec_home)")
            && err.contains("2 arm(s)"),
        "{err}"
    );
}

/// A missing onnxruntime is the user's to install: exit 2 with the install
/// line, in deploy as in policy (deploy said 1).
#[test]
fn a_missing_onnxruntime_is_the_users_to_install() {
    let out = Command::new(env!("CARGO_BIN_EXE_r2rgen"))
        .args(["deploy", "--policy", "models/tiny_ur5e", "--episodes", "1"])
        .args(["--max-ticks", "1"])
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .current_dir(root())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("onnxruntime shared library was not found") && err.contains("pip install"),
        "{err}"
    );
}

/// The control thread's real-time scheduling is opt-in from the config and
/// bounded to SCHED_FIFO's priorities.
#[test]
fn realtime_scheduling_is_opt_in_and_bounded() {
    use r2rgen::runtime::config::DeployConfig;
    let rig = r2rgen::robot::builtin_rig("ur5e").unwrap();
    let p = std::path::Path::new("rt.toml");
    let c = DeployConfig::parse("[loop]\nrealtime_priority = 80\nlock_memory = true\n", p).unwrap();
    let l = c.loop_config(&rig, p).unwrap();
    let r = l.realtime.expect("asked for");
    assert_eq!((r.priority, r.lock_memory), (80, true));
    let c = DeployConfig::parse("", p).unwrap();
    assert!(
        c.loop_config(&rig, p).unwrap().realtime.is_none(),
        "off by default"
    );
    let c = DeployConfig::parse("[loop]\nrealtime_priority = 100\n", p).unwrap();
    let e = c.loop_config(&rig, p).unwrap_err().to_string();
    assert!(
        e.contains("rt.toml") && e.contains("loop.realtime_priority"),
        "{e}"
    );
}
