//! The deploy loop on the sim backend with the expert policy: the task is
//! solved through the whole loop (camera frames through the camera-aware
//! processing, state rows, chunks spliced after an injected inference
//! latency, 500 Hz interpolation, IK, the safety filter) on both rigs;
//! splicing matters; faults end in the documented state with the reason.

use r2rgen::camera::CameraAwareProcessor;
use r2rgen::dataset::{Rotation, StateLayout};
use r2rgen::drivers::sim::{SimBackend, SimFaults, SimProbe};
use r2rgen::drivers::{
    ArmCommand, ArmTarget, CameraDriver, Clock, DriverError, RobotDriver, VirtualClock, WallClock,
};
use r2rgen::robot::{Rig, builtin_rig};
use r2rgen::runtime::expert::ExpertPolicy;
use r2rgen::runtime::{
    ChunkPolicy, DeployLoop, EpisodeOutcome, LoopConfig, LoopState, Merge, Observation,
    RuntimeError, StopHandle,
};
use r2rgen::sim::task::TaskSpec;

struct Setup {
    rig: Rig,
    camera: String,
    task: TaskSpec,
}

fn setup(task: &str) -> Setup {
    let task = TaskSpec::builtin(task).unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let camera = task.cameras[0].clone();
    Setup { rig, camera, task }
}

fn config(rig: &Rig, latency_s: f64, splice: bool) -> LoopConfig {
    let mut c = LoopConfig::for_rig(rig);
    c.inference_latency_s = latency_s;
    c.splice = splice;
    c.max_ticks = 400;
    c
}

/// The expert with a schedule of simulated inference times (cycled).
struct Jittered {
    inner: ExpertPolicy,
    latencies: Vec<f64>,
    n: usize,
}

impl ChunkPolicy for Jittered {
    fn name(&self) -> &str {
        "jittered expert"
    }
    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        self.inner.observe(obs)
    }
    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        self.inner.predict(rows)
    }
    fn done(&self) -> bool {
        self.inner.done()
    }
    fn virtual_latency_s(&mut self) -> Option<f64> {
        self.n += 1;
        (!self.latencies.is_empty()).then(|| self.latencies[(self.n - 1) % self.latencies.len()])
    }
}

/// The expert, each chunk edited by `edit(prediction index, rows)` and
/// each observation shown to `seen(tick)`.
struct Edited<F, G> {
    inner: ExpertPolicy,
    n: usize,
    edit: F,
    seen: G,
}

impl<F, G> ChunkPolicy for Edited<F, G>
where
    F: FnMut(usize, &mut Vec<Vec<f32>>) + Send,
    G: FnMut(usize) + Send,
{
    fn name(&self) -> &str {
        "edited expert"
    }
    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        (self.seen)(obs.tick);
        self.inner.observe(obs)
    }
    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        self.inner.predict(rows)?;
        (self.edit)(self.n, rows);
        self.n += 1;
        Ok(())
    }
    fn done(&self) -> bool {
        self.inner.done()
    }
}

/// One episode of the edited expert on `s`'s default layout.
fn edited(
    s: &Setup,
    cfg: LoopConfig,
    stop: StopHandle,
    edit: impl FnMut(usize, &mut Vec<Vec<f32>>) + Send + 'static,
    seen: impl FnMut(usize) + Send + 'static,
) -> (EpisodeOutcome, usize) {
    let (out, _, sent) = run_loop_logged(
        s,
        None,
        cfg,
        SimFaults::default(),
        move |probe, layout, _| {
            Box::new(Edited {
                inner: ExpertPolicy::new(probe, layout, 8).unwrap(),
                n: 0,
                edit,
                seen,
            })
        },
        None,
        stop,
    )
    .unwrap();
    (out, sent)
}

/// The sim robot, every command it is sent kept (the loop's command log).
struct Logged<R> {
    inner: R,
    sent: Vec<Vec<ArmCommand>>,
}

impl<R: RobotDriver> RobotDriver for Logged<R> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn servo_hz(&self) -> f64 {
        self.inner.servo_hz()
    }
    fn lifecycle(&self) -> r2rgen::drivers::Lifecycle {
        self.inner.lifecycle()
    }
    fn connect(&mut self) -> Result<(), DriverError> {
        self.inner.connect()
    }
    fn activate(&mut self) -> Result<(), DriverError> {
        self.inner.activate()
    }
    fn state(&mut self) -> Result<r2rgen::drivers::RobotState, DriverError> {
        self.inner.state()
    }
    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
        self.sent.push(arms.to_vec());
        self.inner.command(arms)
    }
    fn stop(&mut self) -> Result<(), DriverError> {
        self.inner.stop()
    }
    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.inner.deactivate()
    }
}

/// Every command sent is inside the limits: the TCP (FK of the joints
/// sent) in its arm's box, no joint or TCP faster than allowed from the
/// previous command (or from the start), the gripper in its range.
fn check_commands(
    rig: &Rig,
    cfg: &LoopConfig,
    servo_hz: f64,
    start: &[Vec<f64>],
    sent: &[Vec<ArmCommand>],
) {
    let mut prev: Vec<Vec<f64>> = start.to_vec();
    for (i, cmds) in sent.iter().enumerate() {
        assert_eq!(cmds.len(), rig.arms.len(), "command {i}: one per arm");
        for (k, c) in cmds.iter().enumerate() {
            let ArmTarget::Joints(q) = &c.target else {
                panic!("command {i}: the loop sends joint targets")
            };
            let arm = &rig.arms[k];
            let p = arm.chain.fk(q).unwrap().translation.vector;
            let p0 = arm.chain.fk(&prev[k]).unwrap().translation.vector;
            let (lo, hi) = (cfg.limits.box_min[k], cfg.limits.box_max[k]);
            assert!(
                (0..3).all(|j| p[j] >= lo[j] - 1e-9 && p[j] <= hi[j] + 1e-9),
                "command {i} arm {k}: TCP {p:?} outside the box"
            );
            assert!(
                (p - p0).norm() <= cfg.limits.max_tcp_speed / servo_hz + 1e-7,
                "command {i} arm {k}: TCP step {}",
                (p - p0).norm()
            );
            for (a, b) in q.iter().zip(&prev[k]) {
                assert!(
                    (a - b).abs() <= cfg.limits.max_joint_speed / servo_hz + 1e-9,
                    "command {i} arm {k}: joint step {}",
                    (a - b).abs()
                );
            }
            let max_w = arm.gripper.as_ref().map_or(0.0, |g| g.max_width);
            assert!(
                c.gripper_width.is_finite() && (0.0..=max_w).contains(&c.gripper_width),
                "command {i} arm {k}: gripper {}",
                c.gripper_width
            );
            prev[k] = q.clone();
        }
    }
}

fn episode(
    s: &Setup,
    layout_seed: Option<u64>,
    cfg: LoopConfig,
    faults: SimFaults,
) -> (EpisodeOutcome, SimProbe) {
    episode_with(s, layout_seed, cfg, faults, &[])
}

fn episode_with(
    s: &Setup,
    layout_seed: Option<u64>,
    cfg: LoopConfig,
    faults: SimFaults,
    latencies: &[f64],
) -> (EpisodeOutcome, SimProbe) {
    let latencies = latencies.to_vec();
    run_loop(s, layout_seed, cfg, faults, move |probe, layout, _| {
        Box::new(Jittered {
            inner: ExpertPolicy::new(probe, layout, 8).unwrap(),
            latencies,
            n: 0,
        })
    })
    .map(|(o, p, _)| (o, p))
    .unwrap()
}

type MakePolicy<'a> =
    dyn FnOnce(&SimProbe, &StateLayout, &CameraAwareProcessor) -> Box<dyn ChunkPolicy> + 'a;

/// One episode with the policy `make` builds; `None` when it builds none
/// (a model whose runtime is missing). The commands are checked.
fn run_loop<'a>(
    s: &Setup,
    layout_seed: Option<u64>,
    cfg: LoopConfig,
    faults: SimFaults,
    make: impl FnOnce(&SimProbe, &StateLayout, &CameraAwareProcessor) -> Box<dyn ChunkPolicy> + 'a,
) -> Option<(EpisodeOutcome, SimProbe, usize)> {
    run_loop_logged(s, layout_seed, cfg, faults, make, None, StopHandle::new())
}

/// [`run_loop`], every tick written to `log`, stoppable through `stop`.
fn run_loop_logged<'a>(
    s: &Setup,
    layout_seed: Option<u64>,
    cfg: LoopConfig,
    faults: SimFaults,
    make: impl FnOnce(&SimProbe, &StateLayout, &CameraAwareProcessor) -> Box<dyn ChunkPolicy> + 'a,
    log: Option<&mut r2rgen::runtime::log::DeployLog>,
    stop: StopHandle,
) -> Option<(EpisodeOutcome, SimProbe, usize)> {
    run_loop_on(
        s,
        layout_seed,
        cfg,
        faults,
        make,
        log,
        stop,
        VirtualClock::default(),
    )
}

/// [`run_loop_logged`] on `clock`.
#[allow(clippy::too_many_arguments)]
fn run_loop_on<'a, C: Clock + Clone + 'static>(
    s: &Setup,
    layout_seed: Option<u64>,
    cfg: LoopConfig,
    faults: SimFaults,
    make: impl FnOnce(&SimProbe, &StateLayout, &CameraAwareProcessor) -> Box<dyn ChunkPolicy> + 'a,
    log: Option<&mut r2rgen::runtime::log::DeployLog>,
    stop: StopHandle,
    mut clock: C,
) -> Option<(EpisodeOutcome, SimProbe, usize)> {
    let make: Box<MakePolicy<'a>> = Box::new(make);
    let layout = match layout_seed {
        Some(seed) => s.task.sample_layout(seed).unwrap(),
        None => s.task.default_layout(),
    };
    let servo = if s.rig.name.contains("piper") {
        200.0
    } else {
        500.0
    };
    let mut b = SimBackend::new(s.task.clone(), s.rig.clone(), layout, &s.camera, servo);
    b.faults = faults;
    let (mut cam, robot, probe) = b.build(clock.clone()).unwrap();
    let mut robot = Logged {
        inner: robot,
        sent: Vec::new(),
    };
    let layout = StateLayout::for_rig(&s.rig, Rotation::RotvecHome);
    let profile = s
        .rig
        .cameras
        .iter()
        .find(|c| c.name == s.camera)
        .unwrap()
        .profile
        .clone();
    let processing = profile.processing();
    let points = processing.points;
    let processor = CameraAwareProcessor::new(profile.intrinsics, processing).unwrap();
    let mut policy = make(&probe, &layout, &processor);
    let start: Vec<Vec<f64>> = s.rig.arms.iter().map(|a| a.home.clone()).collect();
    let check_cfg = cfg.clone();
    let mut lp = DeployLoop::new(cfg, &s.rig, layout, processor, points);
    lp.stop = stop;
    let out = lp
        .run_logged(&mut cam, &mut robot, policy.as_mut(), &mut clock, log)
        .unwrap();
    check_commands(&s.rig, &check_cfg, servo, &start, &robot.sent);
    // a command the driver refused (a fault) was sent but not counted
    assert!(
        robot.sent.len() == out.commands
            || (out.state == LoopState::Faulted && robot.sent.len() == out.commands + 1),
        "{} sent, {} counted",
        robot.sent.len(),
        out.commands
    );
    let n = robot.sent.len();
    Some((out, probe, n))
}

#[test]
fn the_expert_solves_place_bottle_through_the_loop_with_150_ms_inference() {
    let s = setup("place_bottle");
    for seed in [None, Some(3), Some(11)] {
        let (out, probe) = episode(&s, seed, config(&s.rig, 0.15, true), SimFaults::default());
        assert_eq!(
            out.state,
            LoopState::Stopped,
            "{seed:?}: {:?}",
            out.transitions
        );
        assert!(probe.succeeded(), "{seed:?}: the task failed: {out:?}");
        assert!(out.predictions >= out.ticks / 8, "{out:?}");
        // 100 servo periods per tick, every one commanded
        assert_eq!(out.commands, 100 * (out.ticks - 1), "{out:?}");
        assert!(out.max_tcp_speed <= 1.0 + 1e-9, "{out:?}");
        assert!(out.max_tracking_error_m < 1e-6, "{out:?}");
    }
}

#[test]
fn the_expert_solves_grasp_box_with_both_piper_arms_in_one_cycle() {
    let s = setup("grasp_box");
    assert_eq!(s.rig.arms.len(), 2);
    let (out, probe) = episode(&s, None, config(&s.rig, 0.15, true), SimFaults::default());
    assert_eq!(out.state, LoopState::Stopped, "{:?}", out.transitions);
    assert!(probe.succeeded(), "{out:?}");
    assert_eq!(
        out.commands,
        40 * (out.ticks - 1),
        "200 Hz: 40 periods a tick"
    );
}

#[test]
fn splicing_at_the_elapsed_time_keeps_the_command_smooth_under_latency_jitter() {
    let s = setup("place_bottle");
    // inference alternating 150 and 60 ms: executing each chunk from its
    // first row on arrival shifts the timeline by 90 ms at every boundary,
    // and the commanded velocity jumps there
    let jitter = [0.15, 0.06];
    let (spliced, p1) = episode_with(
        &s,
        None,
        config(&s.rig, 0.15, true),
        SimFaults::default(),
        &jitter,
    );
    let (naive, _) = episode_with(
        &s,
        None,
        config(&s.rig, 0.15, false),
        SimFaults::default(),
        &jitter,
    );
    assert!(p1.succeeded(), "{spliced:?}");
    assert!(
        naive.max_boundary_jump_m > 2.0 * spliced.max_boundary_jump_m,
        "spliced {} m, naive {} m",
        spliced.max_boundary_jump_m,
        naive.max_boundary_jump_m
    );
    // a constant latency gives the same smooth command both ways
    let (a, _) = episode(&s, None, config(&s.rig, 0.15, true), SimFaults::default());
    let (b, _) = episode(&s, None, config(&s.rig, 0.15, false), SimFaults::default());
    assert!((a.max_boundary_jump_m - b.max_boundary_jump_m).abs() < 1e-9);
}

#[test]
fn faults_end_in_their_documented_state_with_the_reason() {
    let s = setup("place_bottle");
    // a camera that stalls at frame 5: holding, the camera named
    let stall = SimFaults {
        camera_stall_from_seq: Some(5),
        ..SimFaults::default()
    };
    let (out, probe) = episode(&s, None, config(&s.rig, 0.15, true), stall);
    assert_eq!(out.state, LoopState::Holding, "{:?}", out.transitions);
    assert_eq!(out.ticks, 6);
    let last = out.transitions.last().unwrap();
    assert!(
        last.reason.contains("camera") && last.reason.contains("nothing within"),
        "{last:?}"
    );
    assert!(!probe.succeeded());
    // the robot link drops at 2.5 s: faulted, the robot named
    let drop = SimFaults {
        robot_disconnect_at_ns: Some(2_500_000_000),
        ..SimFaults::default()
    };
    let (out, _) = episode(&s, None, config(&s.rig, 0.15, true), drop);
    assert_eq!(out.state, LoopState::Faulted, "{:?}", out.transitions);
    let last = out.transitions.last().unwrap();
    assert!(last.reason.contains("disconnected"), "{last:?}");
    assert!(
        last.t_ns >= 2_500_000_000 && last.t_ns < 2_500_000_000 + 2_000_000,
        "{last:?}"
    );
    // an inference spike of 2 s on the fourth prediction: every row of
    // its chunk is late when it arrives
    let spike = [0.15, 0.15, 0.15, 2.0];
    let (out, _) = episode_with(
        &s,
        None,
        config(&s.rig, 0.15, true),
        SimFaults::default(),
        &spike,
    );
    assert_eq!(out.state, LoopState::Holding, "{:?}", out.transitions);
    assert!(
        out.transitions
            .last()
            .unwrap()
            .reason
            .contains("inference over budget")
    );
    // a workspace box the plan leaves: holding before any command outside it
    let mut cfg = config(&s.rig, 0.15, true);
    for b in &mut cfg.limits.box_max {
        b[2] = 0.0;
    }
    let (out, _) = episode(&s, None, cfg, SimFaults::default());
    assert_eq!(out.state, LoopState::Holding, "{:?}", out.transitions);
    assert!(
        out.transitions
            .last()
            .unwrap()
            .reason
            .contains("outside the workspace box")
    );
}

#[test]
fn sim_drivers_refuse_calls_out_of_lifecycle_order() {
    let s = setup("place_bottle");
    let b = SimBackend::new(
        s.task.clone(),
        s.rig.clone(),
        s.task.default_layout(),
        &s.camera,
        500.0,
    );
    let (mut cam, mut robot, _) = b.build(VirtualClock::default()).unwrap();
    let hold = |robot: &mut dyn RobotDriver| {
        let st = robot.state().unwrap();
        st.arms
            .iter()
            .map(|a| ArmCommand {
                target: ArmTarget::Joints(a.q.clone()),
                gripper_width: a.gripper_width,
            })
            .collect::<Vec<_>>()
    };
    assert!(matches!(
        cam.next_frame(),
        Err(DriverError::Lifecycle {
            call: "next_frame",
            ..
        })
    ));
    assert!(matches!(robot.state(), Err(DriverError::Lifecycle { .. })));
    robot.connect().unwrap();
    let cmd = hold(&mut robot);
    assert!(matches!(
        robot.command(&cmd),
        Err(DriverError::Lifecycle {
            call: "command",
            ..
        })
    ));
    assert!(robot.connect().is_err(), "connect twice");
    robot.activate().unwrap();
    robot.command(&cmd).unwrap();
    // a joint jump is refused, the arm stays
    let mut jump = cmd.clone();
    if let ArmTarget::Joints(q) = &mut jump[0].target {
        q[0] += 1.0;
    }
    assert!(matches!(
        robot.command(&jump),
        Err(DriverError::Refused { .. })
    ));
    assert_eq!(hold(&mut robot), cmd);
    robot.stop().unwrap();
    assert!(robot.command(&cmd).is_err(), "stopped");
    cam.start().unwrap();
    let f0 = cam.next_frame().unwrap();
    let f1 = cam.next_frame().unwrap();
    assert_eq!((f0.seq, f1.seq), (0, 1));
}

fn tiny(name: &str) -> Option<r2rgen::policy::Policy> {
    tiny_at(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models")
            .join(name),
    )
}

/// The model directory `dir` on onnxruntime, `None` (loudly) without it.
fn tiny_at(dir: &std::path::Path) -> Option<r2rgen::policy::Policy> {
    use r2rgen::policy::{BackendKind, LoadOptions, Policy, PolicyError, Precision};
    let name = dir.display();
    let opts = LoadOptions {
        backend: BackendKind::Ort,
        threads: 2,
        precision: Precision::Float32,
        ..LoadOptions::default()
    };
    match Policy::load(dir, opts) {
        Ok(p) => Some(p),
        Err(e @ (PolicyError::OrtLibrary { .. } | PolicyError::Runtime { .. }))
            if std::env::var("R2RGEN_REQUIRE_ORT").as_deref() != Ok("1") =>
        {
            eprintln!("SKIPPED: onnxruntime unavailable: {e}");
            None
        }
        Err(e) => panic!("{name}: {e}"),
    }
}

#[test]
fn the_tiny_idp3_models_run_through_the_loop_on_both_rigs_and_stay_inside_the_limits() {
    use r2rgen::runtime::idp3::Idp3Policy;
    for (model, task) in [
        ("tiny_ur5e", "place_bottle"),
        ("tiny_dual_piper", "grasp_box"),
    ] {
        let Some(policy) = tiny(model) else { return };
        let Some(again) = tiny(model) else { return };
        let s = setup(task);
        let mut cfg = config(&s.rig, 0.15, true);
        cfg.max_ticks = 12;
        // random-init weights: the rows are arbitrary poses within the
        // normalizer's range; the first is farther from home than a row
        // step may be, which holds the arm at once
        let (out, _, _) = run_loop(
            &s,
            None,
            cfg.clone(),
            SimFaults::default(),
            move |_, layout, processor| {
                Box::new(Idp3Policy::new(policy, layout, processor, 7).unwrap())
            },
        )
        .unwrap();
        assert_eq!(
            out.state,
            LoopState::Holding,
            "{model}: {:?}",
            out.transitions
        );
        assert!(
            out.transitions
                .last()
                .unwrap()
                .reason
                .contains("action jump"),
            "{model}: {:?}",
            out.transitions
        );
        // two warm-up inferences before the clock started, in no figure
        assert_eq!(out.warm_up, 2, "{model}");
        assert_eq!(out.timings.predict_ms.n, out.predictions, "{model}");
        // with the row-step check off, the speed and joint limits are what
        // keep the arms in their limits (every command is checked in run_loop)
        cfg.limits.max_row_step_m = 100.0;
        let (out, _, sent) = run_loop(
            &s,
            None,
            cfg,
            SimFaults::default(),
            move |_, layout, processor| {
                Box::new(Idp3Policy::new(again, layout, processor, 7).unwrap())
            },
        )
        .unwrap();
        // commands from the chunk were sent (it arrived after 150 ms),
        // until a safety limit held the arm or the episode ended
        let servo = if s.rig.name.contains("piper") {
            200
        } else {
            500
        };
        assert!(sent > servo * 15 / 100, "{model}: {out:?}");
        assert!(
            !out.transitions
                .iter()
                .any(|t| t.reason.contains("action jump")),
            "{model}: {:?}",
            out.transitions
        );
        assert!(
            matches!(out.state, LoopState::Stopped | LoopState::Holding),
            "{model}: {:?}",
            out.transitions
        );
        eprintln!(
            "{model} on {task}: {:?} after {} ticks, {} predictions, {sent} commands, {} limited; {:?}",
            out.state,
            out.ticks,
            out.predictions,
            out.limited,
            out.transitions.last()
        );
    }
}

#[test]
fn percentiles_are_nearest_rank() {
    use r2rgen::runtime::Percentiles;
    let v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
    let p = Percentiles::of(&v);
    assert_eq!(
        (p.n, p.p50, p.p90, p.p99, p.max),
        (100, 50.0, 90.0, 99.0, 100.0)
    );
    let p = Percentiles::of(&[3.0]);
    assert_eq!((p.p50, p.p99, p.max), (3.0, 3.0, 3.0));
    assert_eq!(Percentiles::of(&[]).n, 0);
}

#[test]
fn the_deployment_log_holds_every_tick_and_is_byte_identical_for_a_seed() {
    use r2rgen::runtime::log::DeployLog;
    let s = setup("place_bottle");
    let tmp = tempfile::tempdir().unwrap();
    let names: Vec<String> = s.rig.arms.iter().map(|a| a.name.clone()).collect();
    let run = |name: &str| {
        let path = tmp.path().join(name);
        let mut log = DeployLog::create(&path, &names).unwrap();
        let (out, _, _) = run_loop_logged(
            &s,
            None,
            config(&s.rig, 0.15, true),
            SimFaults::default(),
            |probe, rows, _| Box::new(ExpertPolicy::new(probe, rows, 8).unwrap()),
            Some(&mut log),
            StopHandle::new(),
        )
        .unwrap();
        assert!(
            path.with_extension("mcap.partial").exists(),
            "written to a partial file"
        );
        assert_eq!(log.finish().unwrap(), path);
        assert!(!path.with_extension("mcap.partial").exists());
        (out, std::fs::read(&path).unwrap())
    };
    let (out, bytes) = run("a.mcap");
    let (_, again) = run("b.mcap");
    assert!(bytes == again, "one seed, two different logs");
    let mut count = std::collections::BTreeMap::<String, usize>::new();
    let mut last_command = None;
    let mut timings = Vec::new();
    let mut latencies = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        *count.entry(m.channel.topic.clone()).or_default() += 1;
        let v = || serde_json::from_slice::<serde_json::Value>(&m.data).unwrap();
        match m.channel.topic.as_str() {
            "/command" => {
                // what the filter changed agrees with the limited flag
                let c = v();
                let cut: Vec<f64> = c["tcp_shortened_m"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                assert_eq!(cut.len(), 1, "{c}");
                assert!(cut.iter().all(|x| *x >= 0.0), "{c}");
                assert_eq!(
                    c["limited"].as_bool().unwrap(),
                    cut.iter().any(|x| *x > 0.0),
                    "{c}"
                );
                assert_eq!(c["width_clamped_m"][0].as_f64(), Some(0.0), "{c}");
                last_command = Some(c);
            }
            "/timing" => timings.push(v()),
            "/chunk" => latencies.push(v()["latency_ms"].as_f64().unwrap()),
            _ => {}
        }
    }
    // every tick that ran to its end has its figures; on the virtual clock
    // the compute times are left out (they would differ run to run) and the
    // loop-clock ones are exact: each frame is the one of its own tick,
    // taken at the tick's start, every chunk 150 ms after its observation
    assert!(
        timings.len() + 1 >= out.ticks && timings.len() <= out.ticks,
        "{count:?}"
    );
    for (k, t) in timings.iter().enumerate() {
        assert_eq!(t["tick"], k, "{t}");
        assert!(
            t["control_ms"].is_null() && t["capture_ms"].is_null(),
            "{t}"
        );
        if let Some(age) = t["frame_age_ms"].as_f64() {
            assert_eq!(t["observed_tick"], k, "{t}");
            assert!(age.abs() < 1e-9, "{t}");
        }
    }
    assert!(
        timings
            .iter()
            .filter(|t| t["frame_age_ms"].is_number())
            .count()
            + 1
            >= out.ticks
    );
    assert!(!latencies.is_empty());
    for l in &latencies {
        assert!((l - 150.0).abs() < 2.0, "chunk latency {l} ms");
    }
    assert_eq!(count["/points"], out.ticks - 1 + 1, "{count:?}");
    assert_eq!(count["/state"], count["/points"]);
    assert_eq!(count["/depth"], count["/points"]);
    assert_eq!(count["/color"], count["/points"]);
    assert_eq!(count["/tf"], count["/points"]);
    assert_eq!(count["/chunk"], out.predictions);
    assert_eq!(count["/command"], out.commands);
    assert_eq!(count["/event"], out.transitions.len());
    let c = last_command.unwrap();
    assert_eq!(c["q"][0].as_array().unwrap().len(), 6, "{c}");
    // a log is never overwritten, and two runs never write one file
    assert!(DeployLog::create(&tmp.path().join("a.mcap"), &names).is_err());
    let first = DeployLog::create(&tmp.path().join("c.mcap"), &names).unwrap();
    let e = DeployLog::create(&tmp.path().join("c.mcap"), &names).unwrap_err();
    assert!(e.to_string().contains("another run"), "{e}");
    assert_eq!(first.finish().unwrap(), tmp.path().join("c.mcap"));
}

#[test]
fn a_nan_frame_a_nan_action_and_an_action_jump_end_in_their_documented_state() {
    let s = setup("place_bottle");
    // a frame of NaN depth (metres) at seq 7: holding, the frame named
    let nan = SimFaults {
        nan_frame_at_seq: Some(7),
        ..SimFaults::default()
    };
    let (out, _) = episode(&s, None, config(&s.rig, 0.15, true), nan);
    assert_eq!(out.state, LoopState::Holding, "{:?}", out.transitions);
    assert_eq!(out.ticks, 8);
    let last = out.transitions.last().unwrap();
    assert!(
        last.reason.contains("frame 7") && last.reason.contains("no valid depth"),
        "{last:?}"
    );
    // the policy's third chunk has a NaN: faulted, before any command from it
    let (out, sent) = edited(
        &s,
        config(&s.rig, 0.15, true),
        StopHandle::new(),
        |n, rows| {
            if n == 2 {
                rows[3][1] = f32::NAN;
            }
        },
        |_| {},
    );
    assert_eq!(out.state, LoopState::Faulted, "{:?}", out.transitions);
    let last = out.transitions.last().unwrap();
    assert!(last.reason.contains("non-finite action (row 3"), "{last:?}");
    assert_eq!(sent, out.commands);
    // the fourth chunk jumps 0.3 m in x from its fifth row on: holding
    // before any command towards it (every command is checked in run_loop)
    let (out, _) = edited(
        &s,
        config(&s.rig, 0.15, true),
        StopHandle::new(),
        |n, rows| {
            if n == 3 {
                for r in &mut rows[4..] {
                    r[0] += 0.3;
                }
            }
        },
        |_| {},
    );
    assert_eq!(out.state, LoopState::Holding, "{:?}", out.transitions);
    let last = out.transitions.last().unwrap();
    assert!(
        last.reason.contains("action jump: arm 0, row 4") && last.reason.contains("0.3"),
        "{last:?}"
    );
    // a jump just under the limit is executed (the speed limit shortens it)
    let mut cfg = config(&s.rig, 0.15, true);
    cfg.limits.max_row_step_m = 0.35;
    let (out, _) = edited(
        &s,
        cfg,
        StopHandle::new(),
        |n, rows| {
            if n == 3 {
                for r in &mut rows[4..] {
                    r[0] += 0.3;
                }
            }
        },
        |_| {},
    );
    assert!(out.limited > 0, "{out:?}");
    assert!(
        !out.transitions
            .iter()
            .any(|t| t.reason.contains("action jump")),
        "{:?}",
        out.transitions
    );
}

#[test]
fn a_stop_request_ends_the_episode_within_one_servo_period() {
    let s = setup("place_bottle");
    for emergency in [false, true] {
        let stop = StopHandle::new();
        let asker = stop.clone();
        let (out, sent) = edited(
            &s,
            config(&s.rig, 0.15, true),
            stop,
            |_, _| {},
            move |tick| {
                if tick == 9 {
                    if emergency {
                        asker.emergency("test e-stop");
                    } else {
                        asker.request("test");
                    }
                }
            },
        );
        assert_eq!(out.state, LoopState::Stopped, "{:?}", out.transitions);
        let last = out.transitions.last().unwrap();
        let want = if emergency {
            "emergency stop: test e-stop"
        } else {
            "stop requested: test"
        };
        assert_eq!(last.reason, want);
        // asked during tick 9's observation (t = 1.8 s, in its first servo
        // period): obeyed at the next servo period, nothing sent after it
        assert_eq!(last.t_ns, 1_802_000_000, "{last:?}");
        assert_eq!(sent, 9 * 100 + 1, "{out:?}");
    }
    // a plain stop does not replace an emergency one, an emergency
    // replaces a plain one, and the first request of a kind stays
    let h = StopHandle::new();
    h.emergency("first");
    h.request("second");
    assert_eq!(h.pending().unwrap().reason, "first");
    h.clear();
    assert!(h.pending().is_none());
    h.request("a");
    h.request("b");
    assert_eq!(h.pending().unwrap().reason, "a");
    h.emergency("e");
    h.emergency("f");
    let p = h.pending().unwrap();
    assert!(p.emergency && p.reason == "e", "{p:?}");
}

#[test]
fn temporal_ensembling_smooths_chunks_that_disagree() {
    let s = setup("place_bottle");
    let mut cfg = config(&s.rig, 0.15, true);
    cfg.replan_below = 5;
    let (plain, _) = edited(&s, cfg.clone(), StopHandle::new(), |_, _| {}, |_| {});
    // every chunk disagrees with the one before by 2 cm in x
    let zigzag = |n: usize, rows: &mut Vec<Vec<f32>>| {
        let dx = if n.is_multiple_of(2) { 0.01 } else { -0.01 };
        for r in rows.iter_mut() {
            r[0] += dx;
        }
    };
    let (latest, _) = edited(&s, cfg.clone(), StopHandle::new(), zigzag, |_| {});
    cfg.merge = Merge::Ensemble { m: 0.01 };
    let (ens, _) = edited(&s, cfg, StopHandle::new(), zigzag, |_| {});
    assert_eq!(ens.state, LoopState::Stopped, "{:?}", ens.transitions);
    // the disagreement shows as speed on top of the plan's: ensembling
    // (overlapping rows averaged) keeps less of it than latest-only
    let extra = |o: &EpisodeOutcome| o.max_tcp_speed - plain.max_tcp_speed;
    eprintln!(
        "max TCP speed: plan {:.4} m/s, latest-only +{:.4}, ensembled +{:.4}",
        plain.max_tcp_speed,
        extra(&latest),
        extra(&ens)
    );
    assert!(extra(&latest) > 0.02, "{latest:?}");
    assert!(extra(&ens) < 0.5 * extra(&latest), "{latest:?} vs {ens:?}");
}

/// The expert taking `sleep` of real time per prediction, on whichever
/// thread runs it.
struct Slow {
    inner: ExpertPolicy,
    sleep: std::time::Duration,
    threads: std::sync::Arc<std::sync::Mutex<Vec<std::thread::ThreadId>>>,
}

impl ChunkPolicy for Slow {
    fn name(&self) -> &str {
        "slow expert"
    }
    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        self.inner.observe(obs)
    }
    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        self.threads
            .lock()
            .unwrap()
            .push(std::thread::current().id());
        std::thread::sleep(self.sleep);
        self.inner.predict(rows)
    }
    fn done(&self) -> bool {
        self.inner.done()
    }
}

#[test]
fn on_the_wall_clock_inference_runs_off_the_control_thread_and_the_arm_never_waits() {
    let s = setup("place_bottle");
    let mut cfg = config(&s.rig, 0.0, true);
    cfg.max_ticks = 15; // 3 s of real time: two chunks even on a loaded machine
    let threads = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let seen = threads.clone();
    let (out, _, sent) = run_loop_on(
        &s,
        None,
        cfg,
        SimFaults::default(),
        move |probe, layout, _| {
            Box::new(Slow {
                inner: ExpertPolicy::new(probe, layout, 8).unwrap(),
                sleep: std::time::Duration::from_millis(120),
                threads: seen,
            })
        },
        None,
        StopHandle::new(),
        WallClock::default(),
    )
    .unwrap();
    assert_eq!(out.state, LoopState::Stopped, "{:?}", out.transitions);
    assert_eq!(out.transitions.last().unwrap().reason, "max_ticks reached");
    // a command every servo period of every tick, also while a prediction ran
    assert_eq!(sent, 15 * 100, "{out:?}");
    let t = &out.timings;
    assert!(t.inference_ms.n >= 2, "{t:?}");
    assert!(t.inference_ms.p50 >= 120.0, "{t:?}");
    assert!(t.predict_ms.p50 >= 120.0, "{t:?}");
    let ids = threads.lock().unwrap().clone();
    assert!(ids.len() >= 2);
    assert!(
        ids.iter().all(|id| *id != std::thread::current().id()),
        "a prediction ran on the control thread"
    );
    eprintln!(
        "wall clock: {} predictions, inference {:.1} ms p50, frame to command {:.1} ms p50, {} overruns",
        out.predictions, t.inference_ms.p50, t.obs_to_command_ms.p50, out.overruns
    );
}

/// Layouts per task of the closed-loop success test.
const LAYOUTS: u64 = 20;

#[test]
fn closed_loop_the_expert_solves_every_task_over_20_random_layouts() {
    // every built-in task, 20 sampled layouts each, through the whole loop:
    // 150 ms inference, Ta = 8 at 5 Hz, servo interpolation, IK, the safety
    // filter (every command checked in run_loop); two threads
    let tasks: Vec<&str> = r2rgen::sim::task::builtin_task_names().collect();
    let jobs: Vec<(usize, u64)> = (0..tasks.len())
        .flat_map(|t| (0..LAYOUTS).map(move |l| (t, l)))
        .collect();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|sc| {
        for _ in 0..2 {
            sc.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let Some(&(t, l)) = jobs.get(i) else { break };
                    let s = setup(tasks[t]);
                    let mut cfg = config(&s.rig, 0.15, true);
                    cfg.max_ticks = 600;
                    let (out, probe) = episode(&s, Some(1000 + l), cfg, SimFaults::default());
                    let why = out.transitions.last().map(|t| t.reason.clone());
                    results
                        .lock()
                        .unwrap()
                        .push((t, l, probe.succeeded(), out.state, why));
                }
            });
        }
    });
    let results = results.into_inner().unwrap();
    let mut failed = Vec::new();
    for (t, name) in tasks.iter().enumerate() {
        let ok = results.iter().filter(|r| r.0 == t && r.2).count();
        eprintln!("{name}: {ok}/{LAYOUTS}");
        failed.extend(
            results
                .iter()
                .filter(|r| r.0 == t && !r.2)
                .map(|r| format!("{name} layout {}: {:?} ({:?})", 1000 + r.1, r.3, r.4)),
        );
    }
    let total = results.len();
    let ok = total - failed.len();
    eprintln!("all tasks: {ok}/{total}");
    assert_eq!(total, tasks.len() * LAYOUTS as usize);
    assert!(
        ok as f64 >= 0.98 * total as f64,
        "{ok}/{total} succeeded; failures:\n{}",
        failed.join("\n")
    );
}

#[test]
fn a_deployment_log_replays_through_the_loop_to_the_same_commands() {
    use r2rgen::drivers::replay::{self, Recording, ReplayPolicy};
    use r2rgen::runtime::log::DeployLog;
    let s = setup("place_bottle");
    let tmp = tempfile::tempdir().unwrap();
    let names: Vec<String> = s.rig.arms.iter().map(|a| a.name.clone()).collect();
    let path = tmp.path().join("run.mcap");
    let mut log = DeployLog::create(&path, &names).unwrap();
    let cfg = config(&s.rig, 0.15, true);
    let (recorded, _, sent) = run_loop_logged(
        &s,
        None,
        cfg.clone(),
        SimFaults::default(),
        |probe, rows, _| Box::new(ExpertPolicy::new(probe, rows, 8).unwrap()),
        Some(&mut log),
        StopHandle::new(),
    )
    .unwrap();
    log.finish().unwrap();
    let rec = std::sync::Arc::new(Recording::read(&path).unwrap());
    assert_eq!(rec.states.len(), recorded.ticks);
    assert_eq!(rec.frames.len(), recorded.ticks);
    assert_eq!(rec.commands.len(), sent);
    assert_eq!(rec.chunks.len(), recorded.predictions);
    assert!(rec.frames.iter().all(|f| f.colour.is_some()));
    let replay_with = |cfg: LoopConfig| {
        let profile = s.rig.cameras[s.rig.camera_index(&s.camera).unwrap()]
            .profile
            .clone();
        let clock = VirtualClock::default();
        let (mut cam, mut robot, probe) = replay::drivers(
            rec.clone(),
            &s.rig,
            &s.camera,
            profile.intrinsics,
            500.0,
            5.0,
            clock.clone(),
        );
        let processing = profile.processing();
        let points = processing.points;
        let processor = CameraAwareProcessor::new(profile.intrinsics, processing).unwrap();
        let layout = StateLayout::for_rig(&s.rig, Rotation::RotvecHome);
        let mut lp = DeployLoop::new(cfg, &s.rig, layout, processor, points);
        let mut policy = ReplayPolicy::new(rec.clone(), 5.0);
        let mut clock = clock;
        let out = lp
            .run_episode(&mut cam, &mut robot, &mut policy, &mut clock)
            .unwrap();
        (out, probe.finish())
    };
    let (out, cmp) = replay_with(cfg.clone());
    assert!(cmp.identical(), "{cmp:?}");
    assert_eq!(cmp.compared, sent);
    assert_eq!(cmp.max_joint_diff, 0.0);
    assert_eq!(out.transitions, recorded.transitions);
    // a loop with a lower speed limit sends other commands, and the
    // comparison says where they start to differ
    let mut other = cfg.clone();
    other.limits.max_tcp_speed = 0.1;
    let (_, cmp) = replay_with(other);
    assert!(!cmp.identical() && cmp.differing > 0, "{cmp:?}");
    assert!(
        cmp.first_difference.is_some() && cmp.max_joint_diff > 1e-6,
        "{cmp:?}"
    );
    // a shorter replay leaves recorded commands unsent
    let mut short = cfg;
    short.max_ticks = 10;
    let (_, cmp) = replay_with(short);
    assert!(cmp.missing > 0 && !cmp.identical(), "{cmp:?}");
    // a truncated log, or a file that is not one, names the file
    let bytes = std::fs::read(&path).unwrap();
    let cut = tmp.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = Recording::read(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.mcap"), "{e}");
    let junk = tmp.path().join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file").unwrap();
    let e = Recording::read(&junk).unwrap_err().to_string();
    assert!(e.contains("junk.mcap"), "{e}");
    let e = Recording::read(&tmp.path().join("nope.mcap"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("nope.mcap"), "{e}");
}

#[test]
fn the_runtime_builder_owns_boxed_drivers_and_names_what_is_missing() {
    use r2rgen::runtime::embed::{Runtime, RuntimeBuilder};
    let s = setup("place_bottle");
    let missing = |b: RuntimeBuilder| match b.build() {
        Err(RuntimeError::Config { field, .. }) => field,
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("built without a part"),
    };
    let sim = || {
        let clock = VirtualClock::default();
        let b = SimBackend::new(
            s.task.clone(),
            s.rig.clone(),
            s.task.default_layout(),
            &s.camera,
            500.0,
        );
        let (cam, robot, probe) = b.build(clock.clone()).unwrap();
        (cam, robot, probe, clock)
    };
    let layout = StateLayout::for_rig(&s.rig, Rotation::RotvecHome);
    assert_eq!(missing(Runtime::builder(s.rig.clone(), "nope")), "camera");
    let (cam, robot, _, _) = sim();
    assert_eq!(
        missing(Runtime::builder(s.rig.clone(), &s.camera).camera(Box::new(cam))),
        "robot"
    );
    let (cam, _, _, _) = sim();
    assert_eq!(
        missing(
            Runtime::builder(s.rig.clone(), &s.camera)
                .camera(Box::new(cam))
                .robot(Box::new(robot))
        ),
        "policy"
    );
    // a whole episode through the builder, on the sim's clock
    let (cam, robot, probe, clock) = sim();
    let expert = ExpertPolicy::new(&probe, &layout, 8).unwrap();
    let mut rt = Runtime::builder(s.rig.clone(), &s.camera)
        .config(config(&s.rig, 0.15, true))
        .camera(Box::new(cam))
        .robot(Box::new(robot))
        .policy(Box::new(expert))
        .clock(Box::new(clock))
        .build()
        .unwrap();
    let out = rt.run_episode().unwrap();
    assert_eq!(out.state, LoopState::Stopped, "{:?}", out.transitions);
    assert!(probe.succeeded());
    // a stop asked before an episode is forgotten when the next one starts
    rt.stop_handle().request("old");
    let again = rt.run_episode().unwrap();
    assert!(
        again.transitions.iter().all(|t| !t.reason.contains("old")),
        "{:?}",
        again.transitions
    );
}

/// A policy that keeps every state row it is shown (and answers as `inner`).
struct SeesRows {
    inner: Box<dyn ChunkPolicy>,
    seen: Vec<(usize, Vec<f32>)>,
}

impl ChunkPolicy for SeesRows {
    fn name(&self) -> &str {
        "sees-rows"
    }
    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        self.seen.push((obs.tick, obs.state.to_vec()));
        self.inner.observe(obs)
    }
    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        self.inner.predict(rows)
    }
    fn done(&self) -> bool {
        self.inner.done()
    }
}

/// A robot driver that keeps every state it reports.
struct ReportsStates<R> {
    inner: R,
    states: Vec<r2rgen::drivers::RobotState>,
}

impl<R: RobotDriver> RobotDriver for ReportsStates<R> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn servo_hz(&self) -> f64 {
        self.inner.servo_hz()
    }
    fn lifecycle(&self) -> r2rgen::drivers::Lifecycle {
        self.inner.lifecycle()
    }
    fn connect(&mut self) -> Result<(), DriverError> {
        self.inner.connect()
    }
    fn activate(&mut self) -> Result<(), DriverError> {
        self.inner.activate()
    }
    fn state(&mut self) -> Result<r2rgen::drivers::RobotState, DriverError> {
        let s = self.inner.state()?;
        self.states.push(s.clone());
        Ok(s)
    }
    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
        self.inner.command(arms)
    }
    fn stop(&mut self) -> Result<(), DriverError> {
        self.inner.stop()
    }
    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.inner.deactivate()
    }
}

/// The rows the policy is shown in the loop are, bit for bit, the rows the
/// dataset stores for the same measured states: a sim episode's states go
/// through the dataset writer (its layout for the rig and rotation, the
/// zarr writer, read back) and through the loop (driver state → the
/// observation), on both rigs and in every rotation representation.
#[test]
fn the_rows_the_policy_sees_are_the_datasets_rows_bit_for_bit() {
    use r2rgen::dataset::ZarrWriter;
    use r2rgen::dataset::zarr::{Codec, DatasetReader};
    let tmp = tempfile::tempdir().unwrap();
    for task in ["place_bottle", "grasp_box"] {
        let s = setup(task);
        for rotation in Rotation::ALL {
            let mut clock = VirtualClock::default();
            let servo = if s.rig.name.contains("piper") {
                200.0
            } else {
                500.0
            };
            let b = SimBackend::new(
                s.task.clone(),
                s.rig.clone(),
                s.task.sample_layout(7).unwrap(),
                &s.camera,
                servo,
            );
            let (mut cam, robot, probe) = b.build(clock.clone()).unwrap();
            let mut robot = ReportsStates {
                inner: robot,
                states: Vec::new(),
            };
            let layout = StateLayout::for_rig(&s.rig, rotation);
            let profile = s.rig.cameras[s.rig.camera_index(&s.camera).unwrap()]
                .profile
                .clone();
            let processing = profile.processing();
            let points = processing.points;
            let processor = CameraAwareProcessor::new(profile.intrinsics, processing).unwrap();
            let mut policy = SeesRows {
                inner: Box::new(ExpertPolicy::new(&probe, &layout, 8).unwrap()),
                seen: Vec::new(),
            };
            let mut cfg = config(&s.rig, 0.15, true);
            cfg.max_ticks = 25;
            let mut lp = DeployLoop::new(cfg, &s.rig, layout, processor, points);
            lp.run_logged(&mut cam, &mut robot, &mut policy, &mut clock, None)
                .unwrap();
            let what = format!("{task} {rotation:?}");
            assert!(
                policy.seen.len() >= 20,
                "{what}: {} observations",
                policy.seen.len()
            );
            // the dataset side: the state read at each observed tick (the
            // first state is read before tick 0), written and read back
            let layout = StateLayout::for_rig(&s.rig, rotation);
            let d = layout.dims();
            let mut state = Vec::new();
            for (tick, _) in &policy.seen {
                let m = &robot.states[tick + 1];
                for (k, a) in m.arms.iter().enumerate() {
                    layout.push_arm(k, &a.base_from_ee, a.gripper_width, &mut state);
                }
            }
            let frames = policy.seen.len();
            let out = tmp.path().join(format!("{task}_{rotation:?}.zarr"));
            let mut w = ZarrWriter::create(&out, points, d, Codec::default(), false).unwrap();
            w.push_episode(frames, &vec![1.0; frames * points * 6], &state, &state)
                .unwrap();
            w.finish(&[]).unwrap();
            let stored = DatasetReader::open(&out).unwrap().episode(0).unwrap().state;
            assert_eq!(stored.len(), frames * d, "{what}");
            let moved = policy.seen.first().map(|r| &r.1) != policy.seen.last().map(|r| &r.1);
            assert!(
                moved,
                "{what}: the arm never moved, the comparison would be weak"
            );
            for (f, (tick, row)) in policy.seen.iter().enumerate() {
                let want = &stored[f * d..(f + 1) * d];
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(
                    bits(row),
                    bits(want),
                    "{what}: tick {tick}: loop {row:?}, dataset {want:?}"
                );
            }
        }
    }
}

/// A model that says which rows it was trained on (policy.json `rotation`)
/// is refused by a loop building other rows, naming both, before any
/// column count is compared.
#[test]
fn an_embedded_idp3_policy_refuses_rows_of_another_rotation() {
    use r2rgen::runtime::idp3::Idp3Policy;
    let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny_ur5e");
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), tmp.path().join(e.file_name())).unwrap();
    }
    let path = tmp.path().join("policy.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    v["rotation"] = "rotvec_home".into();
    std::fs::write(&path, v.to_string()).unwrap();
    let s = setup("place_bottle");
    let profile = s.rig.cameras[s.rig.camera_index(&s.camera).unwrap()]
        .profile
        .clone();
    let processor = CameraAwareProcessor::new(profile.intrinsics, profile.processing()).unwrap();
    for (rotation, ok) in [
        (Rotation::RotvecHome, true),
        (Rotation::Quat, false),
        (Rotation::Rot6d, false),
    ] {
        let Some(policy) = tiny_at(tmp.path()) else {
            return;
        };
        let layout = StateLayout::for_rig(&s.rig, rotation);
        match Idp3Policy::new(policy, &layout, &processor, 0) {
            Ok(_) => assert!(ok, "{rotation:?} rows accepted"),
            Err(e) => {
                assert!(!ok, "{rotation:?}: {e}");
                let e = e.to_string();
                assert!(
                    e.contains("trained on rotvec_home") && e.contains(rotation.name()),
                    "{e}"
                );
            }
        }
    }
}

/// The log says what the safety filter changed: a chunk that jumps 0.3 m
/// (under the action-jump limit) is executed at the TCP speed limit, and
/// exactly the commands it shortened say by how much.
#[test]
fn the_log_records_what_the_safety_filter_took_off_each_command() {
    use r2rgen::runtime::log::DeployLog;
    let s = setup("place_bottle");
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("limited.mcap");
    let names: Vec<String> = s.rig.arms.iter().map(|a| a.name.clone()).collect();
    let mut log = DeployLog::create(&path, &names).unwrap();
    let mut cfg = config(&s.rig, 0.15, true);
    cfg.limits.max_row_step_m = 0.35;
    cfg.max_ticks = 30;
    let max_step = cfg.limits.max_tcp_speed / 500.0;
    let (out, _, _) = run_loop_logged(
        &s,
        None,
        cfg,
        SimFaults::default(),
        move |probe, layout, _| {
            Box::new(Edited {
                inner: ExpertPolicy::new(probe, layout, 8).unwrap(),
                n: 0,
                edit: |n: usize, rows: &mut Vec<Vec<f32>>| {
                    if n == 3 {
                        for r in &mut rows[4..] {
                            r[0] += 0.3;
                        }
                    }
                },
                seen: |_| {},
            })
        },
        Some(&mut log),
        StopHandle::new(),
    )
    .unwrap();
    log.finish().unwrap();
    assert!(out.limited > 0, "{out:?}");
    let bytes = std::fs::read(&path).unwrap();
    let (mut limited, mut cut_total) = (0, 0.0);
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic != "/command" {
            continue;
        }
        let c: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        let cut = c["tcp_shortened_m"][0].as_f64().unwrap();
        assert!(cut >= 0.0, "{c}");
        if c["limited"].as_bool().unwrap() {
            limited += 1;
            assert!(cut > 0.0, "{c}");
            cut_total += cut;
        } else {
            assert_eq!(cut, 0.0, "{c}");
        }
    }
    assert_eq!(limited, out.limited);
    // the interpolation spreads the 0.3 m over a tick's periods, each one
    // asking more than the limit allows by less than the jump
    assert!(cut_total > max_step, "{cut_total}");
}

/// [`AgainstRecorded`] from its definition: a policy that answers the
/// recorded rows moved by known offsets has exactly those errors, per
/// column and per arm, over exactly the rows inside the recording.
#[test]
fn chunks_are_scored_against_the_recorded_row_of_their_time() {
    use r2rgen::drivers::replay::{AgainstRecorded, RecordedActions};
    let rig = builtin_rig("dual_piper").unwrap();
    let layout = StateLayout::for_rig(&rig, Rotation::RotvecHome);
    let d = layout.dims();
    assert_eq!(d, 14);
    // 12 recorded rows; row t holds t in every column
    let recorded: Vec<Vec<f32>> = (0..12).map(|t| vec![t as f32; d]).collect();
    // the answer: rows t.. of the recording with x of arm 0 moved 3 cm,
    // y of arm 1 moved 4 cm and z of arm 1 moved 3 cm (5 cm in all),
    // arm 1's gripper 1 cm
    let mut moved = recorded.clone();
    for r in &mut moved {
        r[0] += 0.03;
        r[7 + 1] += 0.04;
        r[7 + 2] += 0.03;
        r[13] += 0.01;
    }
    let mut p = AgainstRecorded::new(Box::new(RecordedActions::new(moved, 8)), recorded, &layout);
    let cloud = r2rgen::geom::PointCloud::new();
    let state = vec![0.0; d];
    for tick in [0, 8] {
        p.observe(&Observation {
            tick,
            cloud: &cloud,
            state: &state,
        })
        .unwrap();
        let mut rows = Vec::new();
        p.predict(&mut rows).unwrap();
        // the chunk is the recorded rows of its time (moved)
        assert_eq!(rows[0][1], tick as f32, "tick {tick}");
    }
    let e = &p.errors;
    assert_eq!(e.chunks, 2);
    // 8 rows from tick 0, then rows 8..12 from tick 8 (the rest is past the end)
    assert_eq!(e.rows, 12);
    let near = |a: f64, b: f64| (a - b).abs() < 1e-6;
    for (c, want) in [
        (0, 0.03),
        (1, 0.0),
        (8, 0.04),
        (9, 0.03),
        (13, 0.01),
        (6, 0.0),
    ] {
        assert!(near(e.max_abs[c], want), "column {c}: max {}", e.max_abs[c]);
        assert!(
            near(e.mean_abs[c], want),
            "column {c}: mean {}",
            e.mean_abs[c]
        );
    }
    assert!(
        near(e.max_position_m[0], 0.03) && near(e.mean_position_m[0], 0.03),
        "{e:?}"
    );
    assert!(
        near(e.max_position_m[1], 0.05) && near(e.mean_position_m[1], 0.05),
        "{e:?}"
    );
    // a single row inside the recording, 10 cm off in x: the means are over that row alone
    let mut once = vec![vec![0.0f32; d]; 1];
    once[0][0] = 0.1;
    let mut p = AgainstRecorded::new(
        Box::new(RecordedActions::new(once, 8)),
        vec![vec![0.0f32; d]; 13],
        &layout,
    );
    p.observe(&Observation {
        tick: 0,
        cloud: &cloud,
        state: &state,
    })
    .unwrap();
    let mut rows = Vec::new();
    p.predict(&mut rows).unwrap();
    assert_eq!(p.errors.rows, 1);
    assert!(near(p.errors.mean_position_m[0], 0.1) && near(p.errors.mean_position_m[1], 0.0));
    assert!(
        p.done(),
        "a chunk that reached the last row ends the recorded actions"
    );
}
