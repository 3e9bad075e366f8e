//! The deploy loop: camera frames through the one camera-aware processing
//! function generation uses, state rows through the dataset's own layout
//! code, a chunked policy, latency-aware splicing of chunks, interpolation
//! to the driver's servo rate, per-arm IK, a safety filter and a state
//! machine with the reason of every transition.
//!
//! Timing (the dataset's convention): the observation of tick `t` (time
//! `t / rate`) yields a chunk whose row `k` is the commanded TCP and
//! gripper for time `(t + k + 1) / rate`. The first chunk runs from its
//! arrival, and its delay `L₀` becomes the loop's fixed lag; every later
//! chunk is spliced at its rows' times `t_obs + L₀ + (k + 1) / rate`
//! whatever its own inference took: rows already past at its arrival are
//! skipped (all of them: the chunk was over budget, the loop holds), the
//! rest replace the queued rows (latest-only merge); the commanded pose is
//! interpolated from where the arm is commanded now through the queued
//! rows (linear position and width, spherical orientation), one servo
//! period at a time, so the arm never stops between chunks.
//!
//! On a [`crate::drivers::VirtualClock`] a prediction is computed at its
//! observation and released `inference_latency` later, which is what a
//! background inference thread does on a real clock, deterministically.

pub mod expert;
pub mod idp3;
pub mod log;

use std::collections::VecDeque;

use nalgebra::{Isometry3, UnitQuaternion, Vector3};

use crate::camera::{CameraAwareProcessor, DepthImage};
use crate::dataset::StateLayout;
use crate::drivers::{
    ArmCommand, ArmTarget, CameraDriver, Clock, DriverError, RobotDriver, RobotState,
};
use crate::geom::PointCloud;
use crate::robot::{IkSolver, Rig};

/// Errors that stop the loop before or outside an episode (inside one,
/// faults are state transitions, see [`LoopState`]).
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A driver failed.
    #[error(transparent)]
    Driver(#[from] DriverError),
    /// The configuration is inconsistent (names the field).
    #[error("{field}: {why}")]
    Config {
        /// The field.
        field: &'static str,
        /// Why.
        why: String,
    },
    /// The policy failed.
    #[error("policy: {0}")]
    Policy(String),
    /// Writing the deployment log.
    #[error("deployment log {0}")]
    Log(String),
}

/// The loop's state machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LoopState {
    /// Not started.
    Idle,
    /// Executing the policy.
    Running,
    /// Holding the last safe pose (a safety limit, a stale frame, a late
    /// chunk); never drops torque.
    Holding,
    /// Ended on request or at the end of the episode.
    Stopped,
    /// A fault: non-finite values, a driver error.
    Faulted,
}

/// One state transition with its reason.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Transition {
    /// Time on the loop's clock (nanoseconds).
    pub t_ns: u64,
    /// From.
    pub from: LoopState,
    /// To.
    pub to: LoopState,
    /// Why.
    pub reason: String,
}

/// Limits the safety filter enforces on every servo command.
#[derive(Debug, Clone, PartialEq)]
pub struct SafetyLimits {
    /// Per arm, the TCP workspace box in its base frame: min corner (metres).
    pub box_min: Vec<[f64; 3]>,
    /// Per arm, max corner (metres).
    pub box_max: Vec<[f64; 3]>,
    /// Largest TCP speed (m/s); a faster step is shortened to it (and counted).
    pub max_tcp_speed: f64,
    /// Largest joint speed (rad/s); a faster IK step holds the arm.
    pub max_joint_speed: f64,
}

impl SafetyLimits {
    /// Limits for `rig`: a box of ± `reach` metres around each arm base
    /// (z from −`reach`/2), 1 m/s TCP, π rad/s joints (180°/s, every UR5e
    /// joint's limit in its manual; the PiPER's public velocity limits are
    /// placeholders, so it gets the same).
    pub fn for_rig(rig: &Rig, reach: f64) -> Self {
        let n = rig.arms.len();
        Self {
            box_min: vec![[-reach, -reach, -reach / 2.0]; n],
            box_max: vec![[reach, reach, reach]; n],
            max_tcp_speed: 1.0,
            max_joint_speed: std::f64::consts::PI,
        }
    }
}

/// How the loop runs.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopConfig {
    /// Policy rate (Hz): observations and chunk rows, 5 for iDP3.
    pub rate_hz: f64,
    /// A new prediction starts when at most this many future rows are queued.
    pub replan_below: usize,
    /// On a virtual clock: the inference time to simulate (seconds).
    pub inference_latency_s: f64,
    /// Splice chunks at the row matching the time passed since their
    /// observation (true, the default); false executes every chunk from
    /// its first row on arrival (what a loop unaware of latency does).
    pub splice: bool,
    /// Longest episode (ticks).
    pub max_ticks: usize,
    /// The safety filter's limits.
    pub limits: SafetyLimits,
    /// A frame older than this is stale (seconds): the loop holds.
    pub max_frame_age_s: f64,
}

/// What a policy sees each tick.
#[derive(Debug, Clone)]
pub struct Observation<'a> {
    /// The tick (0-based).
    pub tick: usize,
    /// The processed cloud (camera frame, exactly the policy's N points).
    pub cloud: &'a PointCloud,
    /// The state row ([`StateLayout`]).
    pub state: &'a [f32],
}

/// A policy answering in chunks of rows.
pub trait ChunkPolicy {
    /// Name in logs.
    fn name(&self) -> &str;
    /// Appends one observation to the policy's history.
    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError>;
    /// Predicts from the history: `rows` receives the chunk, each row one
    /// action of [`StateLayout::dims`] columns, row `k` for time
    /// `(tick + k + 1) / rate` where `tick` is the last observation's.
    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError>;
    /// True when the policy has nothing more to do (the expert at the end
    /// of its plan); a learned policy never is, the episode's length ends it.
    fn done(&self) -> bool {
        false
    }
    /// On a virtual clock: the inference time of the prediction just made,
    /// where the policy simulates its own (a test's jitter or spike);
    /// `None` takes [`LoopConfig::inference_latency_s`].
    fn virtual_latency_s(&mut self) -> Option<f64> {
        None
    }
}

/// A commanded point of the trajectory: every arm's TCP and gripper.
#[derive(Debug, Clone, PartialEq)]
struct Keypoint {
    t_ns: u64,
    arms: Vec<(Isometry3<f64>, f64)>,
}

fn interpolate(a: &Keypoint, b: &Keypoint, t_ns: u64) -> Vec<(Isometry3<f64>, f64)> {
    let span = b.t_ns.saturating_sub(a.t_ns).max(1) as f64;
    let s = ((t_ns.saturating_sub(a.t_ns)) as f64 / span).clamp(0.0, 1.0);
    a.arms
        .iter()
        .zip(&b.arms)
        .map(|((pa, wa), (pb, wb))| {
            let t = pa.translation.vector.lerp(&pb.translation.vector, s);
            let r = pa
                .rotation
                .try_slerp(&pb.rotation, s, 1e-9)
                .unwrap_or(pb.rotation);
            (Isometry3::from_parts(t.into(), r), wa + (wb - wa) * s)
        })
        .collect()
}

/// Percentiles of a stage's compute time (milliseconds of wall time, also
/// on a virtual clock: what the computer spent).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    /// Samples.
    pub n: usize,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

impl Percentiles {
    /// Of `ms` (nearest-rank percentiles).
    pub fn of(ms: &[f64]) -> Self {
        if ms.is_empty() {
            return Self::default();
        }
        let mut v = ms.to_vec();
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Self {
            n: v.len(),
            p50: at(0.5),
            p90: at(0.9),
            p99: at(0.99),
            max: v[v.len() - 1],
        }
    }
}

/// Compute time per stage over an episode.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct StageTimings {
    /// The driver calls for the frame and the state, and the state row.
    pub capture_ms: Percentiles,
    /// The camera-aware processing of a frame.
    pub processing_ms: Percentiles,
    /// The policy's observe (encoding) per tick.
    pub observe_ms: Percentiles,
    /// One prediction.
    pub predict_ms: Percentiles,
    /// One servo period: interpolation, safety filter, IK and the driver's command call.
    pub servo_ms: Percentiles,
}

/// The outcome of one episode.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EpisodeOutcome {
    /// Ticks run.
    pub ticks: usize,
    /// The final state.
    pub state: LoopState,
    /// Every transition with its reason.
    pub transitions: Vec<Transition>,
    /// Predictions made.
    pub predictions: usize,
    /// Servo commands sent.
    pub commands: usize,
    /// Servo commands the safety filter shortened (TCP speed).
    pub limited: usize,
    /// Largest TCP speed commanded (m/s).
    pub max_tcp_speed: f64,
    /// Largest change of the commanded TCP step (metres per servo period)
    /// from one servo period to the next over the three periods from a
    /// chunk's arrival: the velocity jump a bad splice shows.
    pub max_boundary_jump_m: f64,
    /// Largest distance between the commanded and the measured TCP (metres).
    pub max_tracking_error_m: f64,
    /// Compute time per stage.
    pub timings: StageTimings,
}

/// The loop, borrowed drivers and a policy.
pub struct DeployLoop<'a> {
    /// Configuration.
    pub config: LoopConfig,
    /// The rig (arms for IK and limits).
    pub rig: &'a Rig,
    /// The row layout the policy was trained on.
    pub layout: StateLayout,
    /// The camera-aware processing of the deployment camera.
    pub processor: CameraAwareProcessor,
    /// Points per processed cloud.
    pub points: usize,
}

struct Run<'l> {
    state: LoopState,
    transitions: Vec<Transition>,
    log: Option<&'l mut log::DeployLog>,
    /// The first error writing the log (the episode goes on; it is returned at the end).
    log_error: Option<RuntimeError>,
}

impl Run<'_> {
    fn logged(&mut self, f: impl FnOnce(&mut log::DeployLog) -> Result<(), RuntimeError>) {
        if let Some(l) = self.log.as_deref_mut()
            && self.log_error.is_none()
            && let Err(e) = f(l)
        {
            self.log_error = Some(e);
        }
    }

    fn go(&mut self, t_ns: u64, to: LoopState, reason: impl Into<String>) {
        if self.state == to {
            return;
        }
        let reason = reason.into();
        tracing::info!(from = ?self.state, to = ?to, %reason, "deploy loop");
        let from = self.state;
        self.logged(|l| l.event(t_ns, from, to, &reason));
        self.transitions.push(Transition {
            t_ns,
            from: self.state,
            to,
            reason,
        });
        self.state = to;
    }
}

fn rows_of(state: &RobotState, layout: &StateLayout) -> Vec<f32> {
    let mut row = Vec::with_capacity(layout.dims());
    for (k, a) in state.arms.iter().enumerate() {
        layout.push_arm(k, &a.base_from_ee, a.gripper_width, &mut row);
    }
    row
}

impl DeployLoop<'_> {
    /// Runs one episode: connects and activates the robot, starts the
    /// camera, loops until the policy is done, `max_ticks`, or a fault;
    /// stops under control at the end.
    pub fn run_episode(
        &mut self,
        camera: &mut dyn CameraDriver,
        robot: &mut dyn RobotDriver,
        policy: &mut dyn ChunkPolicy,
        clock: &mut dyn Clock,
    ) -> Result<EpisodeOutcome, RuntimeError> {
        self.run_logged(camera, robot, policy, clock, None)
    }

    /// [`Self::run_episode`], every tick written to `log` (see [`log`]).
    pub fn run_logged(
        &mut self,
        camera: &mut dyn CameraDriver,
        robot: &mut dyn RobotDriver,
        policy: &mut dyn ChunkPolicy,
        clock: &mut dyn Clock,
        log: Option<&mut log::DeployLog>,
    ) -> Result<EpisodeOutcome, RuntimeError> {
        let cfg = self.config.clone();
        let n_arms = self.rig.arms.len();
        if cfg.limits.box_min.len() != n_arms || cfg.limits.box_max.len() != n_arms {
            return Err(RuntimeError::Config {
                field: "limits.box_min/box_max",
                why: format!("one box per arm: the rig has {n_arms}"),
            });
        }
        if !cfg.rate_hz.is_finite() || cfg.rate_hz <= 0.0 {
            return Err(RuntimeError::Config {
                field: "rate_hz",
                why: format!("{} is not positive", cfg.rate_hz),
            });
        }
        let solvers: Vec<Box<dyn IkSolver + Send + Sync>> = self
            .rig
            .arms
            .iter()
            .map(|a| a.ik_solver())
            .collect::<Result<_, _>>()
            .map_err(|e| RuntimeError::Config {
                field: "rig",
                why: e.to_string(),
            })?;
        robot.connect()?;
        robot.activate()?;
        camera.start()?;
        let servo_hz = robot.servo_hz();
        let tick_ns = (1e9 / cfg.rate_hz) as u64;
        let servo_per_tick = (servo_hz / cfg.rate_hz).round().max(1.0) as usize;
        let servo_ns = tick_ns / servo_per_tick as u64;
        let latency_ns = (cfg.inference_latency_s * 1e9) as u64;
        let mut run = Run {
            state: LoopState::Idle,
            transitions: Vec::new(),
            log,
            log_error: None,
        };
        let t0 = clock.now_ns();
        let measured = robot.state()?;
        let mut q_sent: Vec<Vec<f64>> = measured.arms.iter().map(|a| a.q.clone()).collect();
        let mut last = Keypoint {
            t_ns: t0,
            arms: measured
                .arms
                .iter()
                .map(|a| (a.base_from_ee, a.gripper_width))
                .collect(),
        };
        let mut last_sent = last.arms.clone();
        let mut queue: VecDeque<Keypoint> = VecDeque::new();
        let mut pending: Option<(u64, usize, Vec<Vec<f32>>)> = None;
        let mut cloud = PointCloud::new();
        let mut rows: Vec<Vec<f32>> = Vec::new();
        let mut out = EpisodeOutcome {
            ticks: 0,
            state: LoopState::Idle,
            transitions: Vec::new(),
            predictions: 0,
            commands: 0,
            limited: 0,
            max_tcp_speed: 0.0,
            max_boundary_jump_m: 0.0,
            max_tracking_error_m: 0.0,
            timings: StageTimings::default(),
        };
        let (mut cap_ms, mut proc_ms, mut obs_ms, mut pred_ms, mut servo_ms) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let ms = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3;
        let mut prev_step: Option<Vec<Vector3<f64>>> = None;
        // the delay of the first chunk: the fixed lag of the timeline
        let mut lag_ns: Option<u64> = None;
        // servo periods left to watch after a chunk arrived
        let mut watch = 0usize;
        run.go(t0, LoopState::Running, "episode start");
        'ticks: for tick in 0..cfg.max_ticks {
            let t_tick = t0 + tick as u64 * tick_ns;
            clock.sleep_until(t_tick);
            out.ticks = tick + 1;
            // observe
            let tw = std::time::Instant::now();
            let frame = match camera.next_frame() {
                Ok(f) => f,
                Err(e) => {
                    run.go(clock.now_ns(), LoopState::Holding, format!("camera: {e}"));
                    break;
                }
            };
            let age = clock.now_ns().saturating_sub(frame.stamp_ns) as f64 / 1e9;
            if age > cfg.max_frame_age_s {
                run.go(
                    clock.now_ns(),
                    LoopState::Holding,
                    format!("stale frame {}: {age:.3} s old", frame.seq),
                );
                break;
            }
            let state = match robot.state() {
                Ok(s) => s,
                Err(e) => {
                    run.go(clock.now_ns(), LoopState::Faulted, format!("robot: {e}"));
                    break;
                }
            };
            for (k, a) in state.arms.iter().enumerate() {
                let e =
                    (a.base_from_ee.translation.vector - last_sent[k].0.translation.vector).norm();
                out.max_tracking_error_m = out.max_tracking_error_m.max(e);
            }
            let row = rows_of(&state, &self.layout);
            cap_ms.push(ms(tw));
            let tw = std::time::Instant::now();
            if let Err(e) =
                self.process(&frame.depth, frame.colour.as_deref(), frame.seq, &mut cloud)
            {
                run.go(
                    clock.now_ns(),
                    LoopState::Holding,
                    format!("processing: {e}"),
                );
                break;
            }
            if cloud.len() != self.points {
                run.go(
                    clock.now_ns(),
                    LoopState::Holding,
                    format!(
                        "processing gave {} points, the policy wants {}",
                        cloud.len(),
                        self.points
                    ),
                );
                break;
            }
            proc_ms.push(ms(tw));
            let t_obs = clock.now_ns();
            run.logged(|l| l.observation(t_obs, tick, frame.seq, &cloud, &state, &row));
            let tw = std::time::Instant::now();
            policy.observe(&Observation {
                tick,
                cloud: &cloud,
                state: &row,
            })?;
            obs_ms.push(ms(tw));
            if policy.done() && queue.is_empty() && pending.is_none() {
                run.go(clock.now_ns(), LoopState::Stopped, "the policy is done");
                break;
            }
            let future = queue.iter().filter(|k| k.t_ns > t_tick).count();
            if pending.is_none() && future <= cfg.replan_below && !policy.done() {
                rows.clear();
                let tw = std::time::Instant::now();
                policy.predict(&mut rows)?;
                pred_ms.push(ms(tw));
                out.predictions += 1;
                run.logged(|l| l.chunk(t_tick, tick, &rows));
                let latency = policy
                    .virtual_latency_s()
                    .map_or(latency_ns, |s| (s.max(0.0) * 1e9) as u64);
                pending = Some((t_tick + latency, tick, rows.clone()));
            }
            // execute this tick's servo periods
            for s in 0..servo_per_tick {
                let tau = t_tick + s as u64 * servo_ns;
                clock.sleep_until(tau);
                let tw = std::time::Instant::now();
                if let Some((ready, obs_tick, chunk)) = pending.take_if(|p| p.0 <= tau) {
                    let _ = ready;
                    // the first chunk starts at its arrival (the arm does not
                    // race to catch up with the time spent waiting for it);
                    // that delay is the loop's fixed lag, and every later
                    // chunk is spliced at its observation's time plus the
                    // lag, whatever its own inference took
                    let moving = !queue.is_empty();
                    let t_obs = t0 + obs_tick as u64 * tick_ns;
                    let lag = *lag_ns.get_or_insert(tau.saturating_sub(t_obs));
                    let anchor = if cfg.splice { t_obs + lag } else { tau };
                    let mut fresh = Vec::with_capacity(chunk.len());
                    for (k, r) in chunk.iter().enumerate() {
                        if r.iter().any(|v| !v.is_finite()) {
                            run.go(
                                tau,
                                LoopState::Faulted,
                                format!("the policy returned a non-finite action (row {k})"),
                            );
                            break 'ticks;
                        }
                        let t_row = anchor + (k as u64 + 1) * tick_ns;
                        if t_row <= tau {
                            continue; // its time has passed
                        }
                        let mut arms = Vec::with_capacity(n_arms);
                        for arm in 0..n_arms {
                            match self.layout.decode_arm(arm, r) {
                                Some(a) => arms.push(a),
                                None => {
                                    return Err(RuntimeError::Policy(format!(
                                        "a row of {} columns for {n_arms} arms",
                                        r.len()
                                    )));
                                }
                            }
                        }
                        fresh.push(Keypoint { t_ns: t_row, arms });
                    }
                    if fresh.is_empty() {
                        run.go(
                            tau,
                            LoopState::Holding,
                            "a chunk arrived after all of its rows' times (inference over budget)",
                        );
                        break 'ticks;
                    }
                    // latest-only: from the commanded pose now through the new rows
                    let now = match queue.front() {
                        Some(next) => interpolate(&last, next, tau),
                        None => last.arms.clone(),
                    };
                    last = Keypoint {
                        t_ns: tau,
                        arms: now,
                    };
                    queue = fresh.into();
                    if moving {
                        watch = 3;
                    }
                }
                while queue.front().is_some_and(|k| k.t_ns <= tau) {
                    if let Some(k) = queue.pop_front() {
                        last = k;
                    }
                }
                let target = match queue.front() {
                    Some(next) => interpolate(&last, next, tau),
                    None => last.arms.clone(),
                };
                // the safety filter
                let mut cmds = Vec::with_capacity(n_arms);
                let mut step = Vec::with_capacity(n_arms);
                let limited_before = out.limited;
                for (k, (pose, width)) in target.iter().enumerate() {
                    let p = pose.translation.vector;
                    if !p
                        .iter()
                        .chain(pose.rotation.coords.iter())
                        .all(|v| v.is_finite())
                        || !width.is_finite()
                    {
                        run.go(
                            tau,
                            LoopState::Faulted,
                            format!("arm {k}: non-finite target"),
                        );
                        break 'ticks;
                    }
                    let (lo, hi) = (cfg.limits.box_min[k], cfg.limits.box_max[k]);
                    if (0..3).any(|i| p[i] < lo[i] || p[i] > hi[i]) {
                        run.go(
                            tau,
                            LoopState::Holding,
                            format!(
                                "arm {k}: target ({:.3}, {:.3}, {:.3}) m outside the workspace box",
                                p.x, p.y, p.z
                            ),
                        );
                        break 'ticks;
                    }
                    let from = last_sent[k].0.translation.vector;
                    let mut d = p - from;
                    let max_step = cfg.limits.max_tcp_speed / servo_hz;
                    if d.norm() > max_step {
                        d *= max_step / d.norm();
                        out.limited += 1;
                    }
                    out.max_tcp_speed = out.max_tcp_speed.max(d.norm() * servo_hz);
                    let safe = Isometry3::from_parts((from + d).into(), pose.rotation);
                    let q = match solvers[k].solve(&safe, &q_sent[k]) {
                        Ok(q) => q,
                        Err(e) => {
                            run.go(tau, LoopState::Holding, format!("arm {k}: IK: {e}"));
                            break 'ticks;
                        }
                    };
                    let max_dq = cfg.limits.max_joint_speed / servo_hz;
                    if let Some((j, dq)) = q
                        .iter()
                        .zip(&q_sent[k])
                        .map(|(a, b)| (a - b).abs())
                        .enumerate()
                        .find(|(_, dq)| *dq > max_dq)
                    {
                        run.go(
                            tau,
                            LoopState::Holding,
                            format!("arm {k}: joint {j} would move {dq:.4} rad in one servo period (limit {max_dq:.4})"),
                        );
                        break 'ticks;
                    }
                    let max_w = self.rig.arms[k]
                        .gripper
                        .as_ref()
                        .map_or(0.0, |g| g.max_width);
                    cmds.push(ArmCommand {
                        target: ArmTarget::Joints(q.clone()),
                        gripper_width: width.clamp(0.0, max_w),
                    });
                    step.push(d);
                    q_sent[k] = q;
                    last_sent[k] = (safe, width.clamp(0.0, max_w));
                }
                if watch > 0 {
                    if let Some(prev) = &prev_step {
                        for (a, b) in step.iter().zip(prev) {
                            out.max_boundary_jump_m = out.max_boundary_jump_m.max((a - b).norm());
                        }
                    }
                    watch -= 1;
                }
                prev_step = Some(step);
                if let Err(e) = robot.command(&cmds) {
                    run.go(tau, LoopState::Faulted, format!("robot: {e}"));
                    break 'ticks;
                }
                servo_ms.push(ms(tw));
                out.commands += 1;
                let limited = out.limited > limited_before;
                run.logged(|l| {
                    let widths: Vec<f64> = cmds.iter().map(|c| c.gripper_width).collect();
                    l.command(tau, &q_sent, &widths, limited)
                });
            }
        }
        if run.state == LoopState::Running {
            run.go(clock.now_ns(), LoopState::Stopped, "max_ticks reached");
        }
        // a controlled stop whatever happened (the arm holds where it is)
        let _ = robot.stop();
        let _ = camera.stop();
        if let Some(e) = run.log_error.take() {
            return Err(e);
        }
        out.state = run.state;
        out.transitions = run.transitions;
        out.timings = StageTimings {
            capture_ms: Percentiles::of(&cap_ms),
            processing_ms: Percentiles::of(&proc_ms),
            observe_ms: Percentiles::of(&obs_ms),
            predict_ms: Percentiles::of(&pred_ms),
            servo_ms: Percentiles::of(&servo_ms),
        };
        Ok(out)
    }

    fn process(
        &mut self,
        depth: &DepthImage,
        colour: Option<&[crate::geom::Rgb]>,
        seq: u64,
        cloud: &mut PointCloud,
    ) -> Result<(), crate::camera::CameraError> {
        self.processor.process_depth(depth, colour, seq, cloud)
    }
}

/// The home orientations of a rig's arms (the rows' `rotvec_home` origin).
pub fn homes(rig: &Rig) -> Vec<UnitQuaternion<f64>> {
    rig.arms
        .iter()
        .map(|a| a.home_base_from_ee().rotation)
        .collect()
}
