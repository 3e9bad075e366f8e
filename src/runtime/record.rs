//! Recording a demonstration on the robot into a source bundle, through
//! the same driver traits the deploy loop uses: while a person moves the
//! robot (freedrive, or another teleoperation program), every
//! `1 / rate_hz` the newest camera frame and the newest robot state are
//! taken and become one frame of `recording.mcap`; the action of frame `k`
//! is the state measured at frame `k + 1` (the last frame holds), as the
//! bundle documents. Then the recorder guides what generation needs
//! besides: the arm back at the first frame's joints (measured, within
//! [`RecordConfig::return_tolerance_rad`]), the table cleared for the
//! empty-scene capture (a per-pixel median of several frames), and, for a
//! wrist camera, the scan sweep's views (the same 3 × 3 grid as `sim
//! record`, each taken at the joints actually measured). What the bundle
//! still lacks (annotation, masks, templates, object poses) is listed by
//! [`RecordedDemo::missing`].
//!
//! The person is behind [`Operator`]: a terminal on the robot computer,
//! or, in the sim, [`SimOperator`], a hand that moves the sim arm along the
//! scripted expert's plan while the robot driver only measures.
//!
//! Frames: `world` is the frame `world_from_mobile_base` is given in
//! ([`RecordConfig::new`]: the mobile base's own frame; `r2rgen record`:
//! the rig docked at the sim's table, where the built-in tasks' regions
//! are); arm states are
//! `base_from_ee` per arm (metres, radians); depth in millimetres.

use nalgebra::Isometry3;

use super::StopHandle;
use crate::camera::DepthImage;
use crate::drivers::sim::SimProbe;
use crate::drivers::{
    ArmCommand, ArmTarget, CameraDriver, CameraFrame, Clock, DriverError, Lifecycle, RobotDriver,
    RobotMode, RobotState,
};
use crate::geom::Rgb;
use crate::robot::{CameraAttach, Rig};
use crate::source::{
    ArmFrame, BaseSection, CameraSection, CameraSetup, EmptyScene, Frame, Recording, ScanArm,
    ScanView, Setup, rows_from_iso,
};

/// Errors of recording; each says what to do.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A driver failed.
    #[error(transparent)]
    Driver(#[from] DriverError),
    /// The configuration does not fit the rig or the devices (names the field).
    #[error("{field}: {why}")]
    Config {
        /// The field.
        field: &'static str,
        /// Why.
        why: String,
    },
    /// A measurement or a step was refused (names the frame where it applies).
    #[error("{}{why}", frame.map(|f| format!("frame {f}: ")).unwrap_or_default())]
    Refused {
        /// The recorded frame.
        frame: Option<usize>,
        /// Why.
        why: String,
    },
    /// A stop was requested (Ctrl-C) or the operator gave up; nothing is kept.
    #[error("interrupted: {0}")]
    Interrupted(String),
}

/// How the arm reaches the start pose and the sweep poses after the demonstration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Moves {
    /// The person moves it (freedrive) and confirms; the robot never moves on its own.
    Person,
    /// The recorder moves it through the robot driver, in joint space, at
    /// [`RecordConfig::move_speed_rad_s`], after the person confirms each move.
    Robot,
}

/// What to record.
#[derive(Debug, Clone)]
pub struct RecordConfig {
    /// The rig (a built-in one, or a rig file: the bundle keeps a copy).
    pub rig: Rig,
    /// The rig camera the frames come from.
    pub camera: String,
    /// Frame rate of the recording (Hz): the policy's rate.
    pub rate_hz: f64,
    /// The task, written into `setup.toml`.
    pub task: Option<String>,
    /// Where the mobile base stands in the world (`world_from_mobile_base`).
    pub world_from_mobile_base: Isometry3<f64>,
    /// The lift position (metres); `None`: the rig's default.
    pub lift: Option<f64>,
    /// Most frames of the demonstration (`None`: until the operator ends it).
    pub max_frames: Option<usize>,
    /// Frames whose per-pixel median is the empty scene (and each sweep view).
    pub empty_frames: usize,
    /// Largest gap between a frame's capture and its state's measurement (ms).
    pub max_skew_ms: f64,
    /// How the arm is brought to the start pose and the sweep poses.
    pub moves: Moves,
    /// Largest joint error to the first frame's joints accepted for the
    /// empty scene (radians): generation removes the robot from it at those joints.
    pub return_tolerance_rad: f64,
    /// Largest gripper-width error accepted there (metres).
    pub return_tolerance_m: f64,
    /// Peak joint speed of the recorder's own moves (rad/s).
    pub move_speed_rad_s: f64,
    /// Capture a wrist camera's scan sweep.
    pub sweep: bool,
}

impl RecordConfig {
    /// `camera` of `rig` at 5 Hz, the mobile base at the world's origin,
    /// until the operator ends it; empty scene from 5 frames, 50 ms skew,
    /// person moves, 0.02 rad / 5 mm back at the start, 0.25 rad/s, sweep on.
    pub fn new(rig: Rig, camera: &str) -> Self {
        Self {
            rig,
            camera: camera.into(),
            rate_hz: 5.0,
            task: None,
            world_from_mobile_base: Isometry3::identity(),
            lift: None,
            max_frames: None,
            empty_frames: 5,
            max_skew_ms: 50.0,
            moves: Moves::Person,
            return_tolerance_rad: 0.02,
            return_tolerance_m: 0.005,
            move_speed_rad_s: 0.25,
            sweep: true,
        }
    }
}

/// Why the arm is asked to move.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MovePurpose {
    /// Back to the first frame's joints, for the empty scene.
    StartPose,
    /// To view `index` (from 0) of `of` of the scan sweep.
    SweepView {
        /// The view.
        index: usize,
        /// Views in the sweep.
        of: usize,
    },
}

/// What the recorder asks of the person.
#[derive(Debug, Clone, PartialEq)]
pub enum Prompt<'a> {
    /// Get ready to demonstrate; the recording starts when [`Operator::ready`] returns.
    Demonstration {
        /// The recording's rate (Hz).
        rate_hz: f64,
        /// The frame limit, if any.
        max_frames: Option<usize>,
    },
    /// Bring the arms to `joints` (per arm, chain order, radians) with the
    /// grippers at `widths` (metres), by hand; `error_rad` is the largest
    /// joint error measured at the last try, if there was one.
    MoveArm {
        /// Why.
        purpose: MovePurpose,
        /// Per arm, the joints to reach.
        joints: &'a [Vec<f64>],
        /// Per arm, the gripper width.
        widths: &'a [f64],
        /// Per arm, the TCP there (`base_from_ee`).
        base_from_ee: &'a [Isometry3<f64>],
        /// The error left at the last try.
        error_rad: Option<f64>,
    },
    /// The recorder is about to move the arms to `joints` itself: confirm.
    RobotMove {
        /// Why.
        purpose: MovePurpose,
        /// Per arm, the joints it moves to.
        joints: &'a [Vec<f64>],
    },
    /// Take every task object off the table (the arm stays where it is).
    ClearTable,
}

/// The person at the robot.
pub trait Operator {
    /// Returns when the person is ready for `prompt` (an error aborts the recording).
    fn ready(&mut self, prompt: &Prompt<'_>) -> Result<(), RecordError>;
    /// Asked before frame `frame` of the demonstration is taken: whether
    /// the demonstration has ended (frame `frame` is then not taken).
    fn demonstration_over(&mut self, frame: usize) -> Result<bool, RecordError>;
}

/// What happened while recording.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RecordStats {
    /// Frames of the demonstration.
    pub frames: usize,
    /// Its duration on the recorder's clock (s).
    pub duration_s: f64,
    /// Ticks taken more than one period late.
    pub late_ticks: usize,
    /// Median and largest |frame capture − state measurement| (ms).
    pub skew_ms_p50: f64,
    /// See `skew_ms_p50`.
    pub skew_ms_max: f64,
    /// Camera frames the device produced between two recorded ones that
    /// were not recorded (the camera runs faster than the policy rate).
    pub camera_frames_skipped: u64,
    /// Largest joint error to the start pose at the empty-scene capture (rad).
    pub start_pose_error_rad: f64,
    /// Scan-sweep views captured, and how many poses were out of reach.
    pub sweep_views: usize,
    /// See `sweep_views`.
    pub sweep_unreachable: usize,
}

/// A recorded demonstration, not yet written.
#[derive(Debug, Clone)]
pub struct RecordedDemo {
    /// `setup.toml`.
    pub setup: Setup,
    /// Replay 0.
    pub recording: Recording,
    /// The empty scene and its views.
    pub empty_scene: EmptyScene,
    /// The copy of a rig that is not built in, for the bundle's `rig/`.
    pub rig: Option<crate::robot::RigSnapshot>,
    /// What happened.
    pub stats: RecordStats,
}

impl RecordedDemo {
    /// Writes the partial bundle into `dir` (which must not exist), through
    /// a temporary directory renamed into place.
    pub fn write(&self, dir: &std::path::Path) -> Result<(), crate::source::SourceError> {
        crate::source::Bundle::write_recorded(
            dir,
            &self.setup,
            &self.recording,
            &self.empty_scene,
            self.rig.as_ref(),
        )
    }

    /// What the bundle lacks before `generate` can use it, one line each.
    pub fn missing(&self) -> Vec<String> {
        crate::source::recorded_missing(self.recording.frames.len())
    }
}

/// The scripted expert as the person's hand in the sim: during the
/// demonstration it moves the sim arm along the plan the expert makes from
/// the world at the start (one plan row per frame, the robot driver only
/// measures), clears the table when asked, and moves the arm by hand to
/// the poses the recorder asks for.
pub struct SimOperator {
    probe: SimProbe,
    plan: Vec<Vec<(Isometry3<f64>, f64)>>,
}

impl SimOperator {
    /// Plans the probe's task from its state now.
    pub fn new(probe: SimProbe) -> Result<Self, RecordError> {
        let task = probe.task();
        let start: Vec<crate::sim::expert::Command> = probe
            .tcps()?
            .into_iter()
            .map(|(world_from_ee, width)| crate::sim::expert::Command {
                world_from_ee,
                width,
            })
            .collect();
        let p = crate::sim::expert::plan(&task, &probe.arm_names(), &start, &probe.object_poses());
        if p.commands.is_empty() {
            return Err(RecordError::Config {
                field: "task",
                why: format!("the expert has no plan for {}", task.name),
            });
        }
        let plan = p
            .commands
            .iter()
            .map(|c| c.iter().map(|x| (x.world_from_ee, x.width)).collect())
            .collect();
        Ok(Self { probe, plan })
    }

    /// Frames the demonstration will have (the plan's rows and the start).
    pub fn frames(&self) -> usize {
        self.plan.len() + 1
    }
}

impl Operator for SimOperator {
    fn ready(&mut self, prompt: &Prompt<'_>) -> Result<(), RecordError> {
        match prompt {
            Prompt::ClearTable => self.probe.clear_objects(),
            Prompt::MoveArm { joints, widths, .. } => {
                self.probe.hand_guide_joints(joints, widths)?;
            }
            Prompt::Demonstration { .. } | Prompt::RobotMove { .. } => {}
        }
        Ok(())
    }

    fn demonstration_over(&mut self, frame: usize) -> Result<bool, RecordError> {
        if frame > self.plan.len() {
            return Ok(true);
        }
        if frame > 0 {
            // the row executed between frames `frame - 1` and `frame`
            self.probe.hand_guide(&self.plan[frame - 1])?;
        }
        Ok(false)
    }
}

/// What the recorder tells its caller as it goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordPhase {
    /// Demonstration frame `k` taken.
    Frame(usize),
    /// The empty scene captured.
    EmptyScene,
    /// Sweep view `k` captured.
    SweepView(usize),
}

/// Records one demonstration (see the module documentation) from `cam`
/// and `robot` on `clock`, asking `op`; a request on `stop` aborts it.
/// The robot is connected if it is not; it is only activated for
/// [`Moves::Robot`] moves and stopped after them.
pub fn record_demonstration(
    cfg: &RecordConfig,
    cam: &mut dyn CameraDriver,
    robot: &mut dyn RobotDriver,
    clock: &mut dyn Clock,
    op: &mut dyn Operator,
    stop: &StopHandle,
    progress: &mut dyn FnMut(RecordPhase),
) -> Result<RecordedDemo, RecordError> {
    let rig = &cfg.rig;
    let config = |field: &'static str, why: String| RecordError::Config { field, why };
    if !(cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0 && cfg.rate_hz <= 60.0) {
        return Err(config(
            "rate_hz",
            format!("{}: expected 0 < rate ≤ 60 Hz", cfg.rate_hz),
        ));
    }
    if !(1..=31).contains(&cfg.empty_frames) {
        return Err(config(
            "empty_frames",
            format!("{}: expected 1 to 31", cfg.empty_frames),
        ));
    }
    if cfg.max_frames.is_some_and(|n| n < 2) {
        return Err(config(
            "max_frames",
            "a demonstration needs at least 2 frames".into(),
        ));
    }
    let cam_index = rig
        .camera_index(&cfg.camera)
        .map_err(|e| config("camera", format!("rig {}: {e}", rig.name)))?;
    let lift = rig
        .lift_position(cfg.lift)
        .map_err(|e| config("lift", e.to_string()))?;
    // copied before the demonstration, so a rig that cannot be copied
    // costs the person nothing
    let rig_copy = crate::source::rig_copy(rig).map_err(|e| config("rig", e.to_string()))?;
    let rig_profile = rig.cameras[cam_index].profile.clone();
    if robot.lifecycle() == Lifecycle::Unconfigured {
        robot.connect()?;
    }
    let info = cam.start()?;
    let (w, h) = (info.intrinsics.width, info.intrinsics.height);
    if (w, h) != (rig_profile.intrinsics.width, rig_profile.intrinsics.height) {
        return Err(config(
            "camera",
            format!(
                "{} streams {w}x{h} ({}), rig {} camera {} is {}x{} ({}): start the camera in the rig's profile",
                cam.name(),
                info.profile,
                rig.name,
                cfg.camera,
                rig_profile.intrinsics.width,
                rig_profile.intrinsics.height,
                rig_profile.name
            ),
        ));
    }
    // the stream's own calibration is this unit's truth
    let mut profile = rig_profile.clone();
    profile.intrinsics = info.intrinsics;
    let rel = (info.intrinsics.fx / rig_profile.intrinsics.fx - 1.0).abs();
    if rel > 0.02 {
        tracing::warn!(
            stream_fx = info.intrinsics.fx,
            rig_fx = rig_profile.intrinsics.fx,
            "the camera's intrinsics differ from the rig profile's by {:.1} %; the bundle keeps the camera's",
            rel * 100.0
        );
    }
    let world_from_base: Vec<Isometry3<f64>> = (0..rig.arms.len())
        .map(|k| cfg.world_from_mobile_base * rig.mobile_base_from_arm_base(k, lift))
        .collect();
    let world_from_cam_at = |state: &RobotState| -> Isometry3<f64> {
        match (
            &rig.cameras[cam_index].attach,
            rig.mobile_base_from_cam(cam_index, lift),
        ) {
            (_, Some(mb_from_cam)) => cfg.world_from_mobile_base * mb_from_cam,
            (CameraAttach::Wrist { arm, ee_from_cam }, None) => {
                world_from_base[*arm] * state.arms[*arm].base_from_ee * ee_from_cam
            }
            (CameraAttach::Base { .. }, None) => cfg.world_from_mobile_base,
        }
    };
    let check_stop = || match stop.pending() {
        Some(r) => Err(RecordError::Interrupted(r.reason)),
        None => Ok(()),
    };

    // the demonstration
    op.ready(&Prompt::Demonstration {
        rate_hz: cfg.rate_hz,
        max_frames: cfg.max_frames,
    })?;
    let period_ns = (1e9 / cfg.rate_hz).round() as u64;
    let t0 = clock.now_ns();
    let mut rec = Recording::default();
    let mut skews = Vec::new();
    let mut late_ticks = 0;
    let mut skipped = 0;
    let mut last_seq: Option<u64> = None;
    loop {
        let k = rec.frames.len();
        check_stop()?;
        if cfg.max_frames.is_some_and(|n| k >= n) || op.demonstration_over(k)? {
            break;
        }
        let due = t0 + k as u64 * period_ns;
        clock.sleep_until(due);
        if clock.now_ns() > due + period_ns {
            late_ticks += 1;
        }
        let frame = cam.next_frame()?;
        let state = robot.state()?;
        let (depth_mm, colour) = frame_images(&frame, w, h, k)?;
        check_state(&state, rig, Some(k))?;
        let skew = frame.stamp_ns.abs_diff(state.stamp_ns) as f64 / 1e6;
        if skew > cfg.max_skew_ms {
            return Err(RecordError::Refused {
                frame: Some(k),
                why: format!(
                    "the camera frame and the robot state were measured {skew:.1} ms apart (max {} ms): are both clocks CLOCK_MONOTONIC on this computer?",
                    cfg.max_skew_ms
                ),
            });
        }
        skews.push(skew);
        if let Some(s) = last_seq {
            skipped += frame.seq.saturating_sub(s + 1);
        }
        last_seq = Some(frame.seq);
        let arms = state
            .arms
            .iter()
            .zip(&world_from_base)
            .map(|(a, wb)| ArmFrame {
                name: a.name.clone(),
                joints: a.q.clone(),
                gripper_width: a.gripper_width,
                base_from_ee: a.base_from_ee,
                world_from_base: *wb,
                action_base_from_ee: a.base_from_ee,
                action_gripper_width: a.gripper_width,
            })
            .collect();
        rec.frames.push(Frame {
            depth_mm,
            colour,
            world_from_cam: world_from_cam_at(&state),
            arms,
        });
        progress(RecordPhase::Frame(k));
    }
    let n = rec.frames.len();
    if n < 2 {
        return Err(RecordError::Refused {
            frame: None,
            why: format!("the demonstration has {n} frames; at least 2 are needed"),
        });
    }
    let duration_s = (clock.now_ns().saturating_sub(t0)) as f64 / 1e9;
    // the action of frame k is the state of frame k + 1; the last frame holds
    rec.actions_from_next_states();

    // back at the start pose, the table cleared: the empty scene
    let q0: Vec<Vec<f64>> = rec.frames[0]
        .arms
        .iter()
        .map(|a| a.joints.clone())
        .collect();
    let w0: Vec<f64> = rec.frames[0].arms.iter().map(|a| a.gripper_width).collect();
    let p0: Vec<Isometry3<f64>> = rec.frames[0].arms.iter().map(|a| a.base_from_ee).collect();
    let mut mover = Mover {
        cfg,
        robot,
        clock,
        stop,
    };
    mover.reach(op, MovePurpose::StartPose, &q0, &w0, &p0, true)?;
    op.ready(&Prompt::ClearTable)?;
    check_stop()?;
    let (depth_mm, colour, state) =
        capture(cam, mover.robot, mover.clock, cfg.empty_frames, w, h, rig)?;
    let start_error = joint_error(&state, &q0, &w0).0;
    if start_error > cfg.return_tolerance_rad {
        return Err(RecordError::Refused {
            frame: None,
            why: format!(
                "the arm moved while the empty scene was captured ({start_error:.3} rad from the first frame's joints)"
            ),
        });
    }
    progress(RecordPhase::EmptyScene);

    // a wrist camera sweeps the empty table (as `sim record` does)
    let mut views = Vec::new();
    let mut unreachable = 0;
    if cfg.sweep && matches!(rig.cameras[cam_index].attach, CameraAttach::Wrist { .. }) {
        let mut at_start =
            crate::sim::world::SimRobot::new(rig.clone(), cfg.world_from_mobile_base)
                .map_err(|e| config("rig", e.to_string()))?;
        at_start.lift = lift;
        at_start.q = q0.clone();
        let poses =
            crate::sim::record::scan_sweep_poses(&at_start, cam_index, false).map_err(|e| {
                RecordError::Refused {
                    frame: None,
                    why: format!("scan sweep: {e}"),
                }
            })?;
        unreachable = 8 - poses.len();
        let of = poses.len();
        for (i, pose) in poses.iter().enumerate() {
            let mut q = q0.clone();
            q[pose.arm] = pose.q.clone();
            let tcp: Vec<Isometry3<f64>> = rig
                .arms
                .iter()
                .zip(&q)
                .map(|(a, q)| a.chain.fk(q).unwrap_or_else(|_| Isometry3::identity()))
                .collect();
            mover.reach(
                op,
                MovePurpose::SweepView { index: i, of },
                &q,
                &w0,
                &tcp,
                false,
            )?;
            check_stop()?;
            let (depth_mm, colour, state) =
                capture(cam, mover.robot, mover.clock, cfg.empty_frames, w, h, rig)?;
            views.push(ScanView {
                world_from_cam: world_from_cam_at(&state),
                arms: state
                    .arms
                    .iter()
                    .map(|a| ScanArm {
                        name: a.name.clone(),
                        joints: a.q.clone(),
                        gripper_width: a.gripper_width,
                    })
                    .collect(),
                camera: None,
                depth_mm,
                colour,
            });
            progress(RecordPhase::SweepView(i));
        }
    }
    if mover.robot.lifecycle() == Lifecycle::Active {
        mover.robot.stop()?;
    }
    cam.stop()?;

    let camera_arm = match &rig.cameras[cam_index].attach {
        CameraAttach::Wrist { arm, .. } => *arm,
        CameraAttach::Base { .. } => 0,
    };
    let (setup_kind, calibration) = match rig.camera_mount(cam_index, camera_arm, lift) {
        crate::camera::CameraMount::Exterior { base_from_cam } => {
            (CameraSetup::Exterior, base_from_cam)
        }
        crate::camera::CameraMount::Wrist { ee_from_cam } => (CameraSetup::Wrist, ee_from_cam),
    };
    let mut sorted = skews.clone();
    sorted.sort_by(f64::total_cmp);
    let stats = RecordStats {
        frames: n,
        duration_s,
        late_ticks,
        skew_ms_p50: sorted[sorted.len() / 2],
        skew_ms_max: sorted.last().copied().unwrap_or(0.0),
        camera_frames_skipped: skipped,
        start_pose_error_rad: start_error,
        sweep_views: views.len(),
        sweep_unreachable: unreachable,
    };
    Ok(RecordedDemo {
        setup: Setup {
            robot: crate::source::robot_field(&cfg.rig),
            task: cfg.task.clone(),
            rate_hz: cfg.rate_hz,
            replays: 1,
            camera: CameraSection {
                name: cfg.camera.clone(),
                setup: setup_kind,
                arm: rig.arms[camera_arm].name.clone(),
                calibration: rows_from_iso(&calibration),
                profile,
            },
            base: BaseSection {
                world_from_mobile_base: rows_from_iso(&cfg.world_from_mobile_base),
                lift,
            },
        },
        recording: rec,
        empty_scene: EmptyScene {
            depth_mm,
            colour,
            views,
        },
        rig: rig_copy,
        stats,
    })
}

/// A frame's depth in millimetres and its colour, checked against the
/// stream's size (`w` × `h`).
fn frame_images(
    f: &CameraFrame,
    w: u32,
    h: u32,
    k: usize,
) -> Result<(Vec<u16>, Vec<Rgb>), RecordError> {
    let refused = |why: String| RecordError::Refused {
        frame: Some(k),
        why,
    };
    if f.depth.size() != (w, h) {
        let (fw, fh) = f.depth.size();
        return Err(refused(format!(
            "a {fw}x{fh} depth image from a {w}x{h} stream"
        )));
    }
    let depth_mm = match &f.depth {
        DepthImage::Millimetres { data, .. } => data.clone(),
        DepthImage::Metres { data, .. } => data
            .iter()
            .map(|m| {
                if m.is_finite() && *m > 0.0 {
                    (m * 1000.0).round().min(u16::MAX as f32) as u16
                } else {
                    0
                }
            })
            .collect(),
    };
    let colour = match &f.colour {
        Some(c) if c.len() == (w * h) as usize => c.clone(),
        Some(c) => {
            return Err(refused(format!(
                "{} colour pixels for a {w}x{h} depth image: colour must be registered to depth",
                c.len()
            )));
        }
        None => {
            return Err(refused(
                "the camera streams no colour registered to depth; a source bundle needs it (start the camera with colour aligned to depth)".into(),
            ));
        }
    };
    Ok((depth_mm, colour))
}

/// A state the recorder can use: every arm of the rig, a controller that
/// is not stopped or faulted.
fn check_state(s: &RobotState, rig: &Rig, frame: Option<usize>) -> Result<(), RecordError> {
    let refused = |why: String| RecordError::Refused { frame, why };
    if s.arms.len() != rig.arms.len() {
        return Err(refused(format!(
            "the robot reports {} arms, rig {} has {}",
            s.arms.len(),
            rig.name,
            rig.arms.len()
        )));
    }
    match s.mode {
        RobotMode::Idle | RobotMode::Running => Ok(()),
        m => Err(refused(format!(
            "the controller reports {m:?}; clear it and record again"
        ))),
    }
}

/// The largest joint error (radians) and gripper-width error (metres) of `s` to `q`, `widths`.
fn joint_error(s: &RobotState, q: &[Vec<f64>], widths: &[f64]) -> (f64, f64) {
    let mut dq = 0.0_f64;
    let mut dw = 0.0_f64;
    for ((a, q), w) in s.arms.iter().zip(q).zip(widths) {
        for (x, y) in a.q.iter().zip(q) {
            dq = dq.max((x - y).abs());
        }
        dw = dw.max((a.gripper_width - w).abs());
    }
    (dq, dw)
}

/// `n` frames' per-pixel median depth (of the pixels with a return; none:
/// 0), the last frame's colour, and the robot's state after them.
fn capture(
    cam: &mut dyn CameraDriver,
    robot: &mut dyn RobotDriver,
    clock: &mut dyn Clock,
    n: usize,
    w: u32,
    h: u32,
    rig: &Rig,
) -> Result<(Vec<u16>, Vec<Rgb>, RobotState), RecordError> {
    let mut depths = Vec::with_capacity(n);
    let mut colour = Vec::new();
    for _ in 0..n {
        let f = cam.next_frame()?;
        let (d, c) = frame_images(&f, w, h, 0).map_err(|e| match e {
            RecordError::Refused { why, .. } => RecordError::Refused {
                frame: None,
                why: format!("empty scene: {why}"),
            },
            e => e,
        })?;
        depths.push(d);
        colour = c;
    }
    let out = crate::source::median_depth(&depths);
    let state = fresh_state(robot, clock)?;
    check_state(&state, rig, None)?;
    Ok((out, colour, state))
}

/// The robot's state once what just happened (a person's Enter, a
/// capture) has reached its feedback: drivers stamp their newest feedback
/// when asked, and a feedback stream (200 Hz on a PiPER, 500 Hz on a UR)
/// may still carry the pose from before. Waits [`SETTLE_NS`], reading the
/// state every servo period meanwhile (a bus driver reads its feedback
/// only then), and returns the last one.
fn fresh_state(
    robot: &mut dyn RobotDriver,
    clock: &mut dyn Clock,
) -> Result<RobotState, RecordError> {
    let period = (1e9 / robot.servo_hz().max(1.0)) as u64;
    let t0 = clock.now_ns();
    let mut s = robot.state()?;
    let mut t = t0;
    while t < t0 + SETTLE_NS {
        t += period;
        clock.sleep_until(t);
        s = robot.state()?;
    }
    Ok(s)
}

/// How long [`fresh_state`] waits (nanoseconds): ten 200 Hz feedback periods.
pub const SETTLE_NS: u64 = 50_000_000;

/// Brings the arms to poses: the person by hand, or the robot driver.
struct Mover<'a> {
    cfg: &'a RecordConfig,
    robot: &'a mut dyn RobotDriver,
    clock: &'a mut dyn Clock,
    stop: &'a StopHandle,
}

impl Mover<'_> {
    /// The arms to `q` with grippers at `widths`; `strict`: the measured
    /// joints must end within the return tolerance (a person gets three tries).
    fn reach(
        &mut self,
        op: &mut dyn Operator,
        purpose: MovePurpose,
        q: &[Vec<f64>],
        widths: &[f64],
        tcp: &[Isometry3<f64>],
        strict: bool,
    ) -> Result<(), RecordError> {
        let cfg = self.cfg;
        let within = |s: &RobotState| {
            let (dq, dw) = joint_error(s, q, widths);
            (
                dq <= cfg.return_tolerance_rad && dw <= cfg.return_tolerance_m,
                dq,
                dw,
            )
        };
        match cfg.moves {
            Moves::Person => {
                let mut error = None;
                for _ in 0..3 {
                    op.ready(&Prompt::MoveArm {
                        purpose,
                        joints: q,
                        widths,
                        base_from_ee: tcp,
                        error_rad: error,
                    })?;
                    let s = fresh_state(self.robot, self.clock)?;
                    check_state(&s, &cfg.rig, None)?;
                    let (ok, dq, _) = within(&s);
                    if ok || !strict {
                        return Ok(());
                    }
                    error = Some(dq);
                }
                let s = fresh_state(self.robot, self.clock)?;
                let (_, dq, dw) = within(&s);
                Err(RecordError::Refused {
                    frame: None,
                    why: format!(
                        "the arm is not back at the first frame's pose ({dq:.3} rad, gripper {:.1} mm off; tolerance {} rad, {} mm)",
                        dw * 1e3,
                        cfg.return_tolerance_rad,
                        cfg.return_tolerance_m * 1e3
                    ),
                })
            }
            Moves::Robot => {
                op.ready(&Prompt::RobotMove { purpose, joints: q })?;
                self.drive(q, widths)?;
                let s = fresh_state(self.robot, self.clock)?;
                let (ok, dq, dw) = within(&s);
                if strict && !ok {
                    return Err(RecordError::Refused {
                        frame: None,
                        why: format!(
                            "the robot stopped {dq:.3} rad (gripper {:.1} mm) from the first frame's pose",
                            dw * 1e3
                        ),
                    });
                }
                Ok(())
            }
        }
    }

    /// Joint-space interpolation from the measured joints to `q` at the
    /// move speed, one command per servo period, then a short hold.
    fn drive(&mut self, q: &[Vec<f64>], widths: &[f64]) -> Result<(), RecordError> {
        let r = &mut *self.robot;
        if r.lifecycle() != Lifecycle::Active {
            r.activate()?;
        }
        let from: Vec<Vec<f64>> = r.state()?.arms.iter().map(|a| a.q.clone()).collect();
        let span = from
            .iter()
            .zip(q)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
            .fold(0.0_f64, f64::max);
        let hz = r.servo_hz();
        // the cosine profile's peak speed is pi/2 times its mean: the move
        // speed bounds the peak
        let seconds = span * std::f64::consts::FRAC_PI_2 / self.cfg.move_speed_rad_s;
        let steps = (seconds * hz).ceil().max(1.0) as usize;
        let hold = (0.2 * hz).ceil() as usize;
        let period = (1e9 / hz) as u64;
        let t0 = self.clock.now_ns();
        for i in 1..=steps + hold {
            if let Some(s) = self.stop.pending() {
                r.stop()?;
                return Err(RecordError::Interrupted(s.reason));
            }
            let f = (i as f64 / steps as f64).min(1.0);
            // smooth start and end: the cosine profile's position
            let f = 0.5 - 0.5 * (std::f64::consts::PI * f).cos();
            let cmds: Vec<ArmCommand> = from
                .iter()
                .zip(q)
                .zip(widths)
                .map(|((a, b), w)| ArmCommand {
                    target: ArmTarget::Joints(
                        a.iter().zip(b).map(|(x, y)| x + f * (y - x)).collect(),
                    ),
                    gripper_width: *w,
                })
                .collect();
            self.clock.sleep_until(t0 + i as u64 * period);
            r.command(&cmds)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drivers::{CameraInfo, VirtualClock};
    use std::sync::{Arc, Mutex};

    /// A camera whose frames are made by `make(seq, now_ns)`.
    struct Cam {
        clock: VirtualClock,
        info: CameraInfo,
        seq: u64,
        make: Box<dyn FnMut(u64, u64, u32, u32) -> CameraFrame + Send>,
    }

    impl CameraDriver for Cam {
        fn name(&self) -> &str {
            "test camera"
        }
        fn start(&mut self) -> Result<CameraInfo, DriverError> {
            Ok(self.info.clone())
        }
        fn next_frame(&mut self) -> Result<CameraFrame, DriverError> {
            let (w, h) = (self.info.intrinsics.width, self.info.intrinsics.height);
            let f = (self.make)(self.seq, self.clock.now_ns(), w, h);
            self.seq += 1;
            Ok(f)
        }
        fn stop(&mut self) -> Result<(), DriverError> {
            Ok(())
        }
    }

    /// A robot whose joints a test (the "hand") sets; `mode_at(k)` is the
    /// mode reported at its k-th state read; commands are kept.
    #[derive(Clone)]
    struct Arm(Arc<Mutex<ArmInner>>);
    struct ArmInner {
        q: Vec<f64>,
        width: f64,
        reads: usize,
        protective_from_read: Option<usize>,
        commands: Vec<Vec<f64>>,
        lifecycle: Lifecycle,
        stopped: bool,
    }
    struct Robot(Arm, VirtualClock, Rig);

    impl RobotDriver for Robot {
        fn name(&self) -> &str {
            "test robot"
        }
        fn servo_hz(&self) -> f64 {
            100.0
        }
        fn lifecycle(&self) -> Lifecycle {
            self.0.0.lock().unwrap().lifecycle
        }
        fn connect(&mut self) -> Result<(), DriverError> {
            self.0.0.lock().unwrap().lifecycle = Lifecycle::Connected;
            Ok(())
        }
        fn activate(&mut self) -> Result<(), DriverError> {
            self.0.0.lock().unwrap().lifecycle = Lifecycle::Active;
            Ok(())
        }
        fn state(&mut self) -> Result<RobotState, DriverError> {
            let mut a = self.0.0.lock().unwrap();
            a.reads += 1;
            let mode = match a.protective_from_read {
                Some(k) if a.reads > k => RobotMode::ProtectiveStop,
                _ => RobotMode::Idle,
            };
            let s =
                RobotState::from_joints(&self.2, &[a.q.clone()], &[a.width], self.1.now_ns(), mode)
                    .unwrap();
            Ok(s)
        }
        fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
            let mut a = self.0.0.lock().unwrap();
            let ArmTarget::Joints(q) = &arms[0].target else {
                panic!("joint targets expected");
            };
            a.q = q.clone();
            a.commands.push(q.clone());
            Ok(())
        }
        fn stop(&mut self) -> Result<(), DriverError> {
            let mut a = self.0.0.lock().unwrap();
            a.lifecycle = Lifecycle::Stopped;
            a.stopped = true;
            Ok(())
        }
        fn deactivate(&mut self) -> Result<(), DriverError> {
            Ok(())
        }
    }

    /// The hand: moves joint 0 by 0.1 rad per frame for `frames` frames;
    /// on a MoveArm prompt it goes there when `obliging`.
    struct Hand {
        arm: Arm,
        frames: usize,
        obliging: bool,
        prompts: Vec<String>,
        stop_at: Option<(usize, StopHandle)>,
    }

    impl Operator for Hand {
        fn ready(&mut self, p: &Prompt<'_>) -> Result<(), RecordError> {
            self.prompts.push(
                format!("{p:?}")
                    .split([' ', '{'])
                    .next()
                    .unwrap()
                    .to_string(),
            );
            if let Prompt::MoveArm { joints, widths, .. } = p
                && self.obliging
            {
                let mut a = self.arm.0.lock().unwrap();
                a.q = joints[0].clone();
                a.width = widths[0];
            }
            Ok(())
        }
        fn demonstration_over(&mut self, frame: usize) -> Result<bool, RecordError> {
            if let Some((k, s)) = &self.stop_at
                && *k == frame
            {
                s.request("test stop");
            }
            if frame >= self.frames {
                return Ok(true);
            }
            if frame > 0 {
                self.arm.0.lock().unwrap().q[0] += 0.1;
            }
            Ok(false)
        }
    }

    struct Setup {
        cfg: RecordConfig,
        cam: Cam,
        robot: Robot,
        clock: VirtualClock,
        hand: Hand,
    }

    fn setup(make: Box<dyn FnMut(u64, u64, u32, u32) -> CameraFrame + Send>) -> Setup {
        let rig = crate::robot::builtin_rig("ur5e").unwrap();
        let mut cfg = RecordConfig::new(rig.clone(), "exterior");
        cfg.empty_frames = 3;
        let clock = VirtualClock::default();
        let k = rig.cameras[rig.camera_index("exterior").unwrap()]
            .profile
            .intrinsics;
        let cam = Cam {
            clock: clock.clone(),
            info: CameraInfo {
                name: "exterior".into(),
                profile: "test".into(),
                intrinsics: k,
                rate_hz: 30.0,
            },
            seq: 0,
            make,
        };
        let arm = Arm(Arc::new(Mutex::new(ArmInner {
            q: rig.arms[0].home.clone(),
            width: 0.05,
            reads: 0,
            protective_from_read: None,
            commands: Vec::new(),
            lifecycle: Lifecycle::Unconfigured,
            stopped: false,
        })));
        Setup {
            cfg,
            cam,
            robot: Robot(arm.clone(), clock.clone(), rig),
            clock: clock.clone(),
            hand: Hand {
                arm,
                frames: 4,
                obliging: true,
                prompts: Vec::new(),
                stop_at: None,
            },
        }
    }

    fn flat(mm: u16) -> Box<dyn FnMut(u64, u64, u32, u32) -> CameraFrame + Send> {
        Box::new(move |seq, now, w, h| CameraFrame {
            seq,
            stamp_ns: now,
            depth: DepthImage::Millimetres {
                width: w,
                height: h,
                data: vec![mm; (w * h) as usize],
            },
            colour: Some(vec![[1, 2, 3]; (w * h) as usize]),
        })
    }

    fn run(s: &mut Setup, stop: &StopHandle) -> Result<RecordedDemo, RecordError> {
        record_demonstration(
            &s.cfg,
            &mut s.cam,
            &mut s.robot,
            &mut s.clock,
            &mut s.hand,
            stop,
            &mut |_| {},
        )
    }

    #[test]
    fn frames_at_the_rate_actions_from_the_next_state_and_the_prompts_in_order() {
        let mut s = setup(flat(800));
        let d = run(&mut s, &StopHandle::new()).unwrap();
        let f = &d.recording.frames;
        assert_eq!(f.len(), 4);
        for (k, fr) in f.iter().enumerate() {
            let q0 = fr.arms[0].joints[0];
            assert!((q0 - (s.cfg.rig.arms[0].home[0] + 0.1 * k as f64)).abs() < 1e-12);
            let next = &f[(k + 1).min(3)].arms[0];
            assert_eq!(
                fr.arms[0].action_base_from_ee, next.base_from_ee,
                "frame {k}"
            );
        }
        // four frames at 5 Hz: 0.6 s from the first to the last
        assert!(
            (d.stats.duration_s - 0.6).abs() < 1e-9,
            "{}",
            d.stats.duration_s
        );
        assert_eq!(
            s.hand.prompts,
            ["Demonstration", "MoveArm", "ClearTable"],
            "an exterior camera has no sweep"
        );
        assert_eq!(d.stats.start_pose_error_rad, 0.0);
        assert_eq!(d.setup.camera.setup, CameraSetup::Exterior);
        assert_eq!(d.setup.replays, 1);
        assert_eq!(d.missing().len(), 2);
        // four frames: poses 000000 .. 000003, and where each missing part comes from
        assert!(d.missing()[0].contains("000003.txt"));
        assert!(d.missing()[0].contains("r2rgen import object"));
        assert!(d.missing()[1].contains("r2rgen annotate"));
    }

    #[test]
    fn camera_and_arm_bases_are_placed_in_the_world_as_the_sim_places_them() {
        // independent of the recorder's own compositions: the sim's robot model
        let w = crate::geom::iso_from_xyz_rpy([-0.7, 0.2, -0.75], [0.0, 0.0, 0.3]);
        for camera in ["exterior", "wrist"] {
            let mut s = setup(flat(800));
            s.cfg.camera = camera.into();
            s.cfg.sweep = false;
            s.cfg.world_from_mobile_base = w;
            let k = s.cfg.rig.cameras[s.cfg.rig.camera_index(camera).unwrap()]
                .profile
                .intrinsics;
            s.cam.info.intrinsics = k;
            let d = run(&mut s, &StopHandle::new()).unwrap();
            let mut sim = crate::sim::world::SimRobot::new(s.cfg.rig.clone(), w).unwrap();
            for (t, f) in d.recording.frames.iter().enumerate() {
                sim.q[0] = f.arms[0].joints.clone();
                let want = sim
                    .world_from_cam(s.cfg.rig.camera_index(camera).unwrap())
                    .unwrap();
                let gap = f.world_from_cam.inverse() * want;
                assert!(
                    gap.translation.vector.norm() < 1e-9 && gap.rotation.angle() < 1e-9,
                    "{camera} frame {t}"
                );
                let gap = f.arms[0].world_from_base.inverse() * sim.world_from_arm_base(0);
                assert!(gap.translation.vector.norm() < 1e-9, "{camera} frame {t}");
            }
        }
    }

    #[test]
    fn the_empty_scene_is_the_median_of_the_returns_and_metres_become_millimetres() {
        // pixel 0: 0, 0.49, 0.5, 0.52 m over the frames; pixel 1 never returns; pixel 2: NaN then 0.6 m
        let mut s = setup(Box::new(|seq, now, w, h| {
            let n = (w * h) as usize;
            let mut d = vec![0.7_f32; n];
            d[0] = [0.0, 0.49, 0.5004, 0.52][(seq % 4) as usize];
            d[1] = 0.0;
            d[2] = if seq % 2 == 0 { f32::NAN } else { 0.6 };
            CameraFrame {
                seq,
                stamp_ns: now,
                depth: DepthImage::Metres {
                    width: w,
                    height: h,
                    data: d,
                },
                colour: Some(vec![[9, 9, 9]; n]),
            }
        }));
        s.cfg.empty_frames = 4;
        let d = run(&mut s, &StopHandle::new()).unwrap();
        // four demo frames took seq 0..3; the empty scene seq 4..7
        let e = &d.empty_scene.depth_mm;
        assert_eq!(e[0], 500, "median of 490, 500, 520 (the 0 is no return)");
        assert_eq!(e[1], 0);
        assert_eq!(e[2], 600);
        assert_eq!(e[3], 700);
        assert_eq!(d.recording.frames[1].depth_mm[0], 490);
        assert_eq!(
            d.recording.frames[2].depth_mm[0], 500,
            "0.5004 m rounds to 500 mm"
        );
        assert_eq!(d.recording.frames[0].depth_mm[2], 0, "NaN is no return");
    }

    #[test]
    fn a_protective_stop_names_the_frame() {
        let mut s = setup(flat(800));
        s.robot.0.0.lock().unwrap().protective_from_read = Some(2);
        let e = run(&mut s, &StopHandle::new()).unwrap_err();
        assert!(
            matches!(&e, RecordError::Refused { frame: Some(2), why } if why.contains("ProtectiveStop")),
            "{e}"
        );
    }

    #[test]
    fn frames_far_from_their_states_are_refused() {
        let mut s = setup(Box::new(|seq, now, w, h| {
            let mut f = flat(800)(seq, now, w, h);
            if seq == 2 {
                f.stamp_ns = now.saturating_sub(80_000_000);
            }
            f
        }));
        let e = run(&mut s, &StopHandle::new()).unwrap_err();
        assert!(
            matches!(&e, RecordError::Refused { frame: Some(2), why } if why.contains("80.0 ms")),
            "{e}"
        );
    }

    #[test]
    fn a_camera_without_registered_colour_is_refused() {
        let mut s = setup(Box::new(|seq, now, w, h| CameraFrame {
            colour: None,
            ..flat(800)(seq, now, w, h)
        }));
        let e = run(&mut s, &StopHandle::new()).unwrap_err();
        assert!(
            matches!(&e, RecordError::Refused { frame: Some(0), why } if why.contains("colour")),
            "{e}"
        );
        let mut s = setup(Box::new(|seq, now, w, h| CameraFrame {
            colour: Some(vec![[0, 0, 0]; 10]),
            ..flat(800)(seq, now, w, h)
        }));
        let e = run(&mut s, &StopHandle::new()).unwrap_err();
        assert!(e.to_string().contains("registered"), "{e}");
    }

    #[test]
    fn an_arm_not_brought_back_is_asked_three_times_then_refused() {
        let mut s = setup(flat(800));
        s.hand.obliging = false;
        let e = run(&mut s, &StopHandle::new()).unwrap_err();
        assert!(
            e.to_string()
                .contains("not back at the first frame's pose (0.300 rad"),
            "{e}"
        );
        assert_eq!(
            s.hand.prompts,
            ["Demonstration", "MoveArm", "MoveArm", "MoveArm"]
        );
        // within the tolerance it is accepted
        let mut s = setup(flat(800));
        s.hand.obliging = false;
        s.cfg.return_tolerance_rad = 0.31;
        let d = run(&mut s, &StopHandle::new()).unwrap();
        assert!((d.stats.start_pose_error_rad - 0.3).abs() < 1e-9);
    }

    #[test]
    fn the_robot_drives_back_smoothly_at_the_move_speed_and_stops() {
        let mut s = setup(flat(800));
        s.hand.obliging = false;
        s.cfg.moves = Moves::Robot;
        s.cfg.move_speed_rad_s = 0.5;
        let d = run(&mut s, &StopHandle::new()).unwrap();
        assert!(d.stats.start_pose_error_rad < 1e-12);
        let a = s.robot.0.0.lock().unwrap();
        assert!(a.stopped, "the robot is stopped after its own moves");
        // 0.3 rad peaking at 0.5 rad/s (a cosine profile: 0.3 * pi/2 / 0.5
        // = 0.94 s) at 100 Hz: 95 steps, then 20 periods holding
        assert_eq!(a.commands.len(), 95 + 20);
        let n = 95;
        let home = s.cfg.rig.arms[0].home[0];
        let steps: Vec<f64> = a
            .commands
            .windows(2)
            .map(|w| (w[1][0] - w[0][0]).abs())
            .collect();
        let peak = steps.iter().cloned().fold(0.0, f64::max);
        assert!(peak * 100.0 <= 0.5 && peak * 100.0 > 0.49, "{peak}");
        assert!(steps[0] < peak / 10.0 && steps[n - 2] < peak / 10.0);
        assert!((a.commands[n - 1][0] - home).abs() < 1e-12);
        assert!(
            a.commands[n..].iter().all(|q| (q[0] - home).abs() < 1e-12),
            "holds"
        );
        assert_eq!(s.hand.prompts, ["Demonstration", "RobotMove", "ClearTable"]);
    }

    #[test]
    fn a_stop_request_ends_the_recording_with_nothing_kept() {
        let mut s = setup(flat(800));
        let stop = StopHandle::new();
        s.hand.stop_at = Some((2, stop.clone()));
        s.hand.frames = 10;
        let e = run(&mut s, &stop).unwrap_err();
        assert!(matches!(e, RecordError::Interrupted(_)), "{e}");
    }

    #[test]
    fn bad_configurations_name_their_field() {
        for (f, want) in [
            (
                (|c: &mut RecordConfig| c.rate_hz = 0.0) as fn(&mut RecordConfig),
                "rate_hz",
            ),
            (|c| c.empty_frames = 0, "empty_frames"),
            (|c| c.max_frames = Some(1), "max_frames"),
            (|c| c.camera = "nose".into(), "camera"),
            (|c| c.lift = Some(0.3), "lift"),
        ] {
            let mut s = setup(flat(800));
            f(&mut s.cfg);
            match run(&mut s, &StopHandle::new()) {
                Err(RecordError::Config { field, .. }) => assert_eq!(field, want),
                other => panic!("{want}: {other:?}"),
            }
        }
        // a stream of another size than the rig camera's
        let mut s = setup(flat(800));
        s.cam.info.intrinsics.width = 320;
        let e = run(&mut s, &StopHandle::new()).unwrap_err();
        assert!(e.to_string().contains("320x576"), "{e}");
    }
}
