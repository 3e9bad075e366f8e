//! The PiPER driver against a fake arm that speaks the CAN frames of the
//! published protocol (in memory: CI cannot open a CAN socket), with the
//! sim world as the arms' body: the worked examples encode byte for byte,
//! the dual-PiPER task is solved through the deploy loop over the bus, and
//! the faults a real arm and bus produce (a collision, an emergency stop,
//! a pulled cable, malformed and unknown frames, a motor that will not
//! enable) end where they should, without a panic.

#![cfg(feature = "piper")]

use r2rgen::camera::CameraAwareProcessor;
use r2rgen::dataset::{Rotation, StateLayout};
use r2rgen::drivers::can::{CanBus, CanFrame};
use r2rgen::drivers::piper::fake::FakePiper;
use r2rgen::drivers::piper::protocol::{self, Command, Feedback};
use r2rgen::drivers::piper::{PiperConfig, PiperRobot};
use r2rgen::drivers::sim::{SimBackend, SimCamera, SimProbe};
use r2rgen::drivers::{
    ArmCommand, ArmTarget, DriverError, Lifecycle, RobotDriver, RobotMode, VirtualClock,
};
use r2rgen::robot::{Rig, builtin_rig};
use r2rgen::runtime::expert::ExpertPolicy;
use r2rgen::runtime::{DeployLoop, EpisodeOutcome, LoopConfig, LoopState};
use r2rgen::sim::task::TaskSpec;

#[test]
fn the_reference_worked_examples_encode_byte_for_byte() {
    // J1 = +10.000 deg, J2 = -5.500 deg -> 0x155 00 00 27 10 FF FF EA 84
    let j1 = protocol::mdeg_of_rad(10f64.to_radians()).unwrap();
    let j2 = protocol::mdeg_of_rad((-5.5f64).to_radians()).unwrap();
    assert_eq!((j1, j2), (10_000, -5_500));
    let [f12, f34, f56] = protocol::joint_ctrl(&[j1, j2, 0, 0, 0, 0]);
    assert_eq!(f12.id, 0x155);
    assert_eq!(
        f12.bytes(),
        &[0x00, 0x00, 0x27, 0x10, 0xFF, 0xFF, 0xEA, 0x84]
    );
    assert_eq!((f34.id, f56.id), (0x156, 0x157));
    // gripper 50 mm, 1 N m, enable -> 0x159 00 00 C3 50 03 E8 01 00
    let g = protocol::gripper_ctrl(protocol::um_of_m(0.05).unwrap(), 1000, 0x01, 0);
    assert_eq!(g.id, 0x159);
    assert_eq!(g.bytes(), &[0x00, 0x00, 0xC3, 0x50, 0x03, 0xE8, 0x01, 0x00]);
    // mode: CAN command, MOVE J, 100 %, position-velocity
    let m = protocol::mode_ctrl(0x01, 0x01, 100, 0x00);
    assert_eq!((m.id, m.bytes()), (0x151, &[1, 1, 100, 0, 0, 0, 0, 0][..]));
    let e = protocol::motor_enable(7, true);
    assert_eq!((e.id, e.bytes()), (0x471, &[7, 2, 0, 0, 0, 0, 0, 0][..]));
    // and the fake arm reads back what was meant
    assert_eq!(
        protocol::decode_command(&f12).unwrap(),
        Command::Joints {
            pair: 0,
            mdeg: [10_000, -5_500]
        }
    );
    assert_eq!(
        protocol::decode_command(&g).unwrap(),
        Command::Gripper {
            stroke_um: 50_000,
            effort_mnm: 1000,
            code: 1,
            set_zero: 0
        }
    );
    // non-finite and out-of-range values have no wire form
    assert_eq!(protocol::mdeg_of_rad(f64::NAN), None);
    assert_eq!(protocol::mdeg_of_rad(1e9), None);
    assert_eq!(protocol::um_of_m(f64::INFINITY), None);
}

#[test]
fn feedback_decodes_with_its_units_and_a_wrong_length_is_refused() {
    let f = protocol::joint_feedback(2, [-120_000, 45_500]);
    assert_eq!(f.id, 0x2A7);
    assert_eq!(
        protocol::decode(&f).unwrap(),
        Feedback::Joints {
            pair: 2,
            mdeg: [-120_000, 45_500]
        }
    );
    let status = protocol::ArmStatus {
        ctrl_mode: 1,
        arm_status: 7,
        move_mode: 1,
        teach_status: 0,
        motion_status: 1,
        trajectory_point: 0,
        err_code: 0x0102,
    };
    assert_eq!(
        protocol::decode(&status.frame()).unwrap(),
        Feedback::Status(status)
    );
    assert_eq!(
        status.frame().bytes()[6..],
        [0x01, 0x02],
        "big-endian err_code"
    );
    let g = protocol::GripperFeedback {
        stroke_um: 68_123,
        effort_mnm: -250,
        status: 0xC0,
    };
    assert_eq!(protocol::decode(&g.frame()).unwrap(), Feedback::Gripper(g));
    // every known id with a wrong length: an error naming id and lengths
    for id in [0x2A1u16, 0x2A5, 0x2A6, 0x2A7, 0x2A8, 0x261, 0x266] {
        for len in [0usize, 3, 7] {
            let bad = CanFrame::new(id, &vec![0xAB; len]);
            let e = protocol::decode(&bad).unwrap_err();
            assert_eq!((e.id, usize::from(e.len), e.want), (id, len, 8));
            assert!(e.to_string().contains(&format!("{id:#05x}")), "{e}");
        }
    }
    // ids the driver does not use are passed over, not errors
    assert_eq!(
        protocol::decode(&CanFrame::new(0x2A2, &[0; 8])).unwrap(),
        Feedback::Other(0x2A2)
    );
    assert_eq!(
        protocol::decode(&CanFrame::new(0x267, &[0; 3])).unwrap(),
        Feedback::Other(0x267)
    );
}

struct Bench {
    rig: Rig,
    camera: SimCamera,
    probe: SimProbe,
    fake: FakePiper,
    clock: VirtualClock,
    task: TaskSpec,
}

/// `task`'s rig in the sim behind the fake arms, and the PiPER driver on
/// their buses (`mem:left`, `mem:right`), on one virtual clock.
fn bench(task: &str, cfg: PiperConfig) -> (Bench, PiperRobot) {
    let task = TaskSpec::builtin(task).unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let clock = VirtualClock::default();
    let b = SimBackend::new(
        task.clone(),
        rig.clone(),
        task.default_layout(),
        &task.cameras[0],
        200.0,
    );
    let (camera, body, probe) = b.build(clock.clone()).unwrap();
    let fake = FakePiper::new(Box::new(body), Box::new(clock.clone()), rig.arms.len()).unwrap();
    let buses: Vec<Box<dyn CanBus>> = (0..rig.arms.len())
        .map(|k| Box::new(fake.bus(k, &format!("mem:{}", rig.arms[k].name))) as Box<dyn CanBus>)
        .collect();
    let robot = PiperRobot::new(&rig, buses, Box::new(clock.clone()), cfg).unwrap();
    (
        Bench {
            rig,
            camera,
            probe,
            fake,
            clock,
            task,
        },
        robot,
    )
}

/// The driver, with `at(command index, fake)` run before each command.
struct Scripted<F> {
    inner: PiperRobot,
    fake: FakePiper,
    n: usize,
    at: F,
}

impl<F: FnMut(usize, &FakePiper) + Send> RobotDriver for Scripted<F> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn servo_hz(&self) -> f64 {
        self.inner.servo_hz()
    }
    fn lifecycle(&self) -> Lifecycle {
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
        (self.at)(self.n, &self.fake);
        self.n += 1;
        self.inner.command(arms)
    }
    fn stop(&mut self) -> Result<(), DriverError> {
        self.inner.stop()
    }
    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.inner.deactivate()
    }
}

/// One expert episode of `b` through `robot` (the PiPER driver, perhaps wrapped).
fn episode(b: &mut Bench, robot: &mut dyn RobotDriver) -> EpisodeOutcome {
    let layout = StateLayout::for_rig(&b.rig, Rotation::RotvecHome);
    let profile = b.rig.cameras[b.rig.camera_index(&b.task.cameras[0]).unwrap()]
        .profile
        .clone();
    let processing = profile.processing();
    let points = processing.points;
    let processor = CameraAwareProcessor::new(profile.intrinsics, processing).unwrap();
    let mut policy = ExpertPolicy::new(&b.probe, &layout, 8).unwrap();
    let mut cfg = LoopConfig::for_rig(&b.rig);
    cfg.inference_latency_s = 0.15;
    cfg.max_ticks = 400;
    let mut lp = DeployLoop::new(cfg, &b.rig, layout, processor, points);
    lp.run_logged(&mut b.camera, robot, &mut policy, &mut b.clock, None)
        .unwrap()
}

fn last_reason(out: &EpisodeOutcome) -> String {
    out.transitions
        .last()
        .map(|t| t.reason.clone())
        .unwrap_or_default()
}

#[test]
fn both_piper_arms_solve_grasp_box_over_the_can_frames() {
    let (mut b, mut robot) = bench("grasp_box", PiperConfig::default());
    assert_eq!(b.rig.arms.len(), 2);
    let out = episode(&mut b, &mut robot);
    assert_eq!(out.state, LoopState::Stopped, "{:?}", out.transitions);
    assert!(b.probe.succeeded(), "{out:?}");
    assert_eq!(
        out.commands,
        40 * (out.ticks - 1),
        "200 Hz: 40 periods a tick"
    );
    for k in 0..2 {
        let st = b.fake.stats(k);
        // every loop command moved the arm, plus the two holds (activate, stop)
        assert_eq!(st.applied, out.commands as u64 + 2, "arm {k}: {st:?}");
        assert_eq!((st.ignored, st.malformed), (0, 0), "arm {k}: {st:?}");
        assert_eq!((st.ctrl_mode, st.move_mode, st.speed_percent), (1, 1, 100));
        assert_eq!(st.effort_mnm, 1000);
        assert!(st.enable_requests >= 1);
        // the hold at the end is the measured pose: the last target is the
        // arm's joints to the wire's resolution
        let fb = &robot.feedback()[k];
        for j in 0..6 {
            assert_eq!(
                Some(st.target_mdeg[j]),
                fb.joints_mdeg[j],
                "arm {k} J{}",
                j + 1
            );
        }
        assert_eq!(fb.malformed, 0);
        // a feedback set (three joint frames among eleven) per servo period
        assert_eq!(fb.joint_frames % 3, 0);
        assert!(fb.joint_frames >= 3 * out.commands as u64, "{fb:?}");
        assert!(fb.frames >= fb.joint_frames / 3 * 11, "{fb:?}");
    }
    assert!(
        b.fake.body_errors().is_empty(),
        "{:?}",
        b.fake.body_errors()
    );
    assert_eq!(robot.lifecycle(), Lifecycle::Stopped);
    // what the driver reports is the body's state, to the wire's resolution
    let s = robot.state().unwrap();
    assert_eq!(s.mode, RobotMode::Idle, "stopped: not following commands");
    let truth = b.probe.tcps().unwrap();
    for (k, (a, (_, w))) in s.arms.iter().zip(&truth).enumerate() {
        assert!(
            (a.gripper_width - w).abs() < 1e-6,
            "arm {k}: {} vs {w}",
            a.gripper_width
        );
    }
    assert!(truth.iter().any(|(_, w)| *w > 0.01), "{truth:?}");
}

#[test]
fn a_collision_or_an_emergency_stop_on_either_arm_faults_the_episode_and_nothing_moves_after() {
    for (arm, status, word) in [(1usize, 0x07u8, "collision"), (0, 0x01, "emergency stop")] {
        let (mut b, inner) = bench("grasp_box", PiperConfig::default());
        let fake = b.fake.clone();
        let mut robot = Scripted {
            inner,
            fake: fake.clone(),
            n: 0,
            at: move |n: usize, f: &FakePiper| {
                if n == 300 {
                    f.set_arm_status(arm, status);
                }
            },
        };
        let out = episode(&mut b, &mut robot);
        assert_eq!(out.state, LoopState::Faulted, "{:?}", out.transitions);
        let why = last_reason(&out);
        assert!(why.contains(word), "{why}");
        assert!(!b.probe.succeeded());
        // the status arrives with the next feedback, one servo period later
        assert_eq!(out.commands, 300, "{why}");
        for k in 0..2 {
            let st = fake.stats(k);
            // the activate hold and 300 commands; the stop's hold is ignored
            assert_eq!(st.applied, 301, "arm {k}: {st:?}");
        }
        let s = robot.inner.state().unwrap();
        let want = if status == 0x07 {
            RobotMode::ProtectiveStop
        } else {
            RobotMode::EmergencyStop
        };
        assert_eq!(s.mode, want);
        // and the driver will not start again over it
        let e = robot.inner.activate().unwrap_err();
        assert!(e.to_string().contains(word), "{e}");
    }
}

#[test]
fn a_silent_arm_faults_the_episode_within_the_feedback_timeout() {
    let (mut b, inner) = bench("grasp_box", PiperConfig::default());
    let fake = b.fake.clone();
    let mut robot = Scripted {
        inner,
        fake: fake.clone(),
        n: 0,
        at: |n: usize, f: &FakePiper| {
            if n == 200 {
                f.set_silent(1, true);
            }
        },
    };
    let out = episode(&mut b, &mut robot);
    assert_eq!(out.state, LoopState::Faulted, "{:?}", out.transitions);
    let why = last_reason(&out);
    assert!(
        why.contains("right") && why.contains("no joint feedback on mem:right for over 100 ms"),
        "{why}"
    );
    // 100 ms at 200 Hz: the 20th period after the last feedback is refused
    assert!(
        (218..=222).contains(&out.commands),
        "{} commands: {why}",
        out.commands
    );
}

#[test]
fn malformed_and_unknown_frames_are_counted_and_passed_over() {
    let (mut b, mut robot) = bench("grasp_box", PiperConfig::default());
    // before the first feedback: each of these would corrupt a joint or the
    // gripper if it were taken
    let bad = [
        CanFrame::new(0x2A5, &[0x7F, 0xFF, 0xFF, 0xFF]),
        CanFrame::new(0x2A7, &[]),
        CanFrame::new(0x2A8, &[1, 2, 3]),
        CanFrame::new(0x2A1, &[0, 7, 0, 0, 0, 0, 0]),
    ];
    for f in bad {
        b.fake.inject(0, f);
    }
    b.fake.inject(1, CanFrame::new(0x7FF, &[0xFF; 8]));
    b.fake.inject(1, CanFrame::new(0x2A2, &[0xFF; 8]));
    let out = episode(&mut b, &mut robot);
    assert_eq!(out.state, LoopState::Stopped, "{:?}", out.transitions);
    assert!(b.probe.succeeded());
    let fb = robot.feedback();
    assert_eq!(fb[0].malformed, 4);
    assert!(
        fb[0].last_malformed.as_deref() == Some("frame 0x2a1: 7 data bytes, its layout has 8"),
        "{:?}",
        fb[0].last_malformed
    );
    assert_eq!(fb[1].malformed, 0, "unknown ids are not malformed");
    // and the fake arm passes over what the host gets wrong, too
    let mut bus = b.fake.bus(0, "mem:left");
    let before = b.fake.stats(0);
    bus.send(&CanFrame::new(0x155, &[1, 2, 3])).unwrap();
    bus.send(&CanFrame::new(0x3FF, &[0; 8])).unwrap();
    let after = b.fake.stats(0);
    assert_eq!(after.malformed, before.malformed + 1);
    assert_eq!(after.frames, before.frames + 2);
    assert_eq!(after.target_mdeg, before.target_mdeg);
}

#[test]
fn connect_and_activate_name_what_is_missing_when_an_arm_does_not_answer() {
    // an arm that sends nothing: connect times out naming it
    let (b, mut robot) = bench("grasp_box", PiperConfig::default());
    b.fake.set_silent(1, true);
    let e = robot.connect().unwrap_err().to_string();
    assert!(
        e.contains("first feedback: not within 2000 ms")
            && e.contains("right (mem:right): 0 frames")
            && !e.contains("left (mem:left)"),
        "{e}"
    );
    assert_eq!(robot.lifecycle(), Lifecycle::Unconfigured);
    // an arm that reports status and gripper but not every joint: not connected
    for frames in [
        vec![
            protocol::ArmStatus {
                ctrl_mode: 0,
                arm_status: 0,
                move_mode: 0,
                teach_status: 0,
                motion_status: 0,
                trajectory_point: 0,
                err_code: 0,
            }
            .frame(),
            protocol::GripperFeedback {
                stroke_um: 1000,
                effort_mnm: 0,
                status: 0,
            }
            .frame(),
            protocol::joint_feedback(0, [0, 0]),
            protocol::joint_feedback(1, [0, 0]),
        ],
        vec![
            protocol::joint_feedback(0, [0, 0]),
            protocol::joint_feedback(1, [0, 0]),
            protocol::joint_feedback(2, [0, 0]),
        ],
    ] {
        let (b, mut robot) = bench("grasp_box", PiperConfig::default());
        b.fake.set_silent(1, true);
        let n = frames.len();
        for f in frames {
            b.fake.inject(1, f);
        }
        let e = robot.connect().unwrap_err().to_string();
        assert!(e.contains(&format!("right (mem:right): {n} frames")), "{e}");
    }
    // motors that do not enable: activate names the joints, keeps asking
    let (b, mut robot) = bench("grasp_box", PiperConfig::default());
    b.fake.set_refuse_enable(0, true);
    robot.connect().unwrap();
    let e = robot.activate().unwrap_err().to_string();
    assert!(
        e.contains("motor enable: not within 2000 ms: left: J1 J2 J3 J4 J5 J6 not enabled"),
        "{e}"
    );
    assert!(
        b.fake.stats(0).enable_requests >= 100,
        "{:?}",
        b.fake.stats(0)
    );
    assert_eq!(robot.lifecycle(), Lifecycle::Connected);
    let e = robot.command(&[]).unwrap_err();
    assert!(matches!(e, DriverError::Lifecycle { .. }), "{e}");
}

#[test]
fn a_command_out_of_range_sends_nothing_to_either_arm() {
    let (b, mut robot) = bench("grasp_box", PiperConfig::default());
    robot.connect().unwrap();
    assert_eq!(
        robot.state().unwrap().mode,
        RobotMode::Idle,
        "connected, not active"
    );
    robot.activate().unwrap();
    let s = robot.state().unwrap();
    assert_eq!(s.mode, RobotMode::Running);
    let good = |k: usize| ArmCommand {
        target: ArmTarget::Joints(s.arms[k].q.clone()),
        gripper_width: s.arms[k].gripper_width,
    };
    let before = [b.fake.stats(0), b.fake.stats(1)];
    let mut nan = good(1);
    if let ArmTarget::Joints(q) = &mut nan.target {
        q[3] = f64::NAN;
    }
    let mut wide = good(1);
    wide.gripper_width = 0.0701;
    let tcp = ArmCommand {
        target: ArmTarget::Tcp(s.arms[1].base_from_ee),
        gripper_width: 0.02,
    };
    for (bad, word) in [
        (nan, "joint 4 target NaN rad"),
        (wide, "gripper width 0.0701 m outside 0..0.07 m"),
        (tcp, "joint targets"),
    ] {
        let e = robot.command(&[good(0), bad]).unwrap_err().to_string();
        assert!(e.contains(word), "{e}");
        assert_eq!([b.fake.stats(0), b.fake.stats(1)], before, "{e}");
    }
    let e = robot.command(&[good(0)]).unwrap_err().to_string();
    assert!(e.contains("1 arm commands for 2 arms"), "{e}");
    // and a good one moves both
    robot.command(&[good(0), good(1)]).unwrap();
    assert_eq!(b.fake.stats(0).applied, before[0].applied + 1);
    assert_eq!(b.fake.stats(1).applied, before[1].applied + 1);
}

#[test]
fn the_fake_arm_does_not_move_before_it_is_enabled_and_in_can_joint_mode() {
    let (b, _robot) = bench("grasp_box", PiperConfig::default());
    let mut bus = b.fake.bus(0, "mem:left");
    let send = |bus: &mut dyn CanBus, frames: &[CanFrame]| {
        for f in frames {
            bus.send(f).unwrap();
        }
    };
    let joints = protocol::joint_ctrl(&[1000, 90_000, -60_000, 0, 30_000, 0]);
    send(&mut bus, &joints);
    assert_eq!((b.fake.stats(0).applied, b.fake.stats(0).ignored), (0, 1));
    send(&mut bus, &[protocol::motor_enable(7, true)]);
    send(&mut bus, &joints);
    assert_eq!(b.fake.stats(0).ignored, 2, "standby mode");
    send(&mut bus, &[protocol::mode_ctrl(1, 0x02, 50, 0)]);
    send(&mut bus, &joints);
    assert_eq!(b.fake.stats(0).ignored, 3, "MOVE L");
    send(&mut bus, &[protocol::mode_ctrl(1, 1, 50, 0)]);
    send(&mut bus, &joints[1..]);
    assert_eq!(b.fake.stats(0).ignored, 4, "an incomplete set");
    send(&mut bus, &joints);
    // one arm of two: it waits for the other's set before the body moves
    assert_eq!(b.fake.stats(0).applied, 0);
    send(&mut bus, &joints);
    assert_eq!(b.fake.stats(0).applied, 1);
}

/// The driver, reporting `mode` in every state from state call `from` on
/// (commands still pass: only the loop's own check can stop it).
struct ModeFrom {
    inner: PiperRobot,
    n: usize,
    from: usize,
    mode: RobotMode,
    commands_after: usize,
}

impl RobotDriver for ModeFrom {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn servo_hz(&self) -> f64 {
        self.inner.servo_hz()
    }
    fn lifecycle(&self) -> Lifecycle {
        self.inner.lifecycle()
    }
    fn connect(&mut self) -> Result<(), DriverError> {
        self.inner.connect()
    }
    fn activate(&mut self) -> Result<(), DriverError> {
        self.inner.activate()
    }
    fn state(&mut self) -> Result<r2rgen::drivers::RobotState, DriverError> {
        let mut s = self.inner.state()?;
        self.n += 1;
        if self.n > self.from {
            s.mode = self.mode;
        }
        Ok(s)
    }
    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
        if self.n > self.from {
            self.commands_after += 1;
        }
        self.inner.command(arms)
    }
    fn stop(&mut self) -> Result<(), DriverError> {
        self.inner.stop()
    }
    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.inner.deactivate()
    }
}

#[test]
fn the_loop_faults_when_the_controller_reports_a_stop_and_commands_nothing_after() {
    for mode in [
        RobotMode::ProtectiveStop,
        RobotMode::EmergencyStop,
        RobotMode::Fault,
    ] {
        let (mut b, inner) = bench("grasp_box", PiperConfig::default());
        let mut robot = ModeFrom {
            inner,
            n: 0,
            from: 6,
            mode,
            commands_after: 0,
        };
        let out = episode(&mut b, &mut robot);
        assert_eq!(out.state, LoopState::Faulted, "{:?}", out.transitions);
        let why = last_reason(&out);
        assert!(why.contains(&format!("{mode:?}")), "{why}");
        assert_eq!(robot.commands_after, 0, "{why}");
    }
    // Idle and Running do not stop it
    let (mut b, inner) = bench("grasp_box", PiperConfig::default());
    let mut robot = ModeFrom {
        inner,
        n: 0,
        from: 6,
        mode: RobotMode::Idle,
        commands_after: 0,
    };
    let out = episode(&mut b, &mut robot);
    assert_eq!(out.state, LoopState::Stopped, "{:?}", out.transitions);
}
