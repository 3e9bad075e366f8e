//! The deploy loop: camera frames through the one camera-aware processing
//! function generation uses, state rows through the dataset's own layout
//! code, a chunked policy off the control thread, latency-aware splicing
//! of chunks, interpolation to the driver's servo rate, per-arm IK, a
//! safety filter and a state machine with the reason of every transition.
//!
//! Timing (the dataset's convention): the observation of tick `t` (time
//! `t / rate`) yields a chunk whose row `k` is the commanded TCP and
//! gripper for time `(t + k + 1) / rate`. The first chunk runs from its
//! arrival, and its delay `L₀` becomes the loop's fixed lag; every later
//! chunk is spliced at its rows' times `t_obs + L₀ + (k + 1) / rate`
//! whatever its own inference took: rows already past at its arrival are
//! skipped, the rest are merged with the queued rows ([`Merge`]: the
//! latest chunk only, or ACT's temporal ensembling); the commanded pose is
//! interpolated from where the arm is commanded now through the queued
//! rows (linear position and width, spherical orientation), one servo
//! period at a time, so the arm never stops between chunks.
//!
//! Inference: on a wall clock the policy runs on a worker thread (the
//! control thread sends it every observation and, when at most
//! [`LoopConfig::replan_below`] future rows are queued, a request to
//! predict; it polls for the chunk every servo period). On a
//! [`crate::drivers::VirtualClock`] a prediction is computed at its
//! observation and released `inference_latency` later, which is what the
//! worker does on a real clock, deterministically.
//!
//! Watchdogs and the state each ends in (the reason is logged):
//!
//! | condition | state |
//! |---|---|
//! | a stop or emergency-stop request ([`StopHandle`]), checked every servo period | `stopped` |
//! | the camera errs or stalls; a frame older than `max_frame_age_s` | `holding` |
//! | a frame without one valid depth pixel (all NaN, inf or 0) | `holding` |
//! | a prediction running longer than `inference_budget_s`, or arriving after all its rows' times | `holding` |
//! | a target outside the workspace box, a chunk row farther than `max_row_step_m` from the one before (an action jump), IK failing, a joint outside its limits or faster than `max_joint_speed` | `holding` |
//! | a non-finite value in a chunk or a target; the policy erring | `faulted` |
//! | the robot driver erring (a disconnect, a protective stop) | `faulted` |
//!
//! Holding keeps the last commanded pose: the loop ends and the driver's
//! controlled `stop` holds the arm where it is; nothing drops torque.

pub mod config;
pub mod embed;
pub mod expert;
pub mod idp3;
pub mod log;
pub mod realtime;
pub mod record;

use std::collections::VecDeque;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use nalgebra::{Isometry3, Vector3};

use crate::camera::{CameraAwareProcessor, DepthImage};
use crate::dataset::StateLayout;
use crate::drivers::{
    ArmCommand, ArmTarget, CameraDriver, CameraFrame, Clock, DriverError, Lifecycle, RobotDriver,
    RobotMode, RobotState,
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

/// A request to end the episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StopRequest {
    /// An emergency stop (reported as such; both end in `stopped` within
    /// one servo period with the driver's controlled stop).
    pub emergency: bool,
    /// Who asked and why (in the transition's reason).
    pub reason: String,
}

/// Asks a running loop to stop, from any thread (a Ctrl-C handler, a
/// service's stop key). Clones share the request.
#[derive(Debug, Clone, Default)]
pub struct StopHandle(Arc<Mutex<Option<StopRequest>>>);

impl StopHandle {
    /// A handle with no request.
    pub fn new() -> Self {
        Self::default()
    }

    fn set(&self, emergency: bool, reason: String) {
        let mut r = self.0.lock().unwrap_or_else(|p| p.into_inner());
        // an emergency overrides a plain stop, never the other way round
        if r.as_ref().is_none_or(|old| emergency && !old.emergency) {
            *r = Some(StopRequest { emergency, reason });
        }
    }

    /// Requests a stop.
    pub fn request(&self, reason: impl Into<String>) {
        self.set(false, reason.into());
    }

    /// Requests an emergency stop.
    pub fn emergency(&self, reason: impl Into<String>) {
        self.set(true, reason.into());
    }

    /// The request, if any.
    pub fn pending(&self) -> Option<StopRequest> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Forgets the request (before the next episode).
    pub fn clear(&self) {
        *self.0.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }
}

/// A running episode's progress, readable from any thread while the loop
/// runs (a service's status publisher). Clones share it; the loop resets
/// it when an episode starts.
#[derive(Debug, Clone, Default)]
pub struct Progress(Arc<ProgressInner>);

#[derive(Debug, Default)]
struct ProgressInner {
    tick: std::sync::atomic::AtomicUsize,
    commands: std::sync::atomic::AtomicUsize,
    state: std::sync::atomic::AtomicU8,
    first_command: Mutex<Option<std::time::Instant>>,
    first_chunk_command: Mutex<Option<std::time::Instant>>,
    preview_on: std::sync::atomic::AtomicBool,
    /// The newest observation's cloud (camera frame), its tick, and
    /// whether it was taken already.
    preview: Mutex<(usize, Vec<glam::Vec3>, bool)>,
}

impl Progress {
    /// A progress at nothing (no tick, idle).
    pub fn new() -> Self {
        Self::default()
    }

    /// Back to nothing: no tick, idle, no command, no preview (the loop
    /// calls it when an episode starts; a watcher may call it earlier, when
    /// it accepts the work, so that it never shows the last episode's figures).
    pub fn reset(&self) {
        use std::sync::atomic::Ordering::SeqCst;
        self.0.tick.store(0, SeqCst);
        self.0.commands.store(0, SeqCst);
        self.0.state.store(LoopState::Idle as u8, SeqCst);
        *self
            .0
            .first_command
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = None;
        *self
            .0
            .first_chunk_command
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = None;
        let mut p = self.0.preview.lock().unwrap_or_else(|p| p.into_inner());
        p.1.clear();
        p.2 = true;
    }

    /// Ticks started in the episode (the tick running is `ticks() - 1`).
    pub fn ticks(&self) -> usize {
        self.0.tick.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Servo commands sent in the episode.
    pub fn commands(&self) -> usize {
        self.0.commands.load(std::sync::atomic::Ordering::SeqCst)
    }

    /// The loop's state.
    pub fn state(&self) -> LoopState {
        match self.0.state.load(std::sync::atomic::Ordering::SeqCst) {
            1 => LoopState::Running,
            2 => LoopState::Holding,
            3 => LoopState::Stopped,
            4 => LoopState::Faulted,
            _ => LoopState::Idle,
        }
    }

    /// When (the process's monotonic clock) the episode's first servo
    /// command was sent (the loop in control, holding the measured pose
    /// until the first chunk arrives).
    pub fn first_command_at(&self) -> Option<std::time::Instant> {
        *self
            .0
            .first_command
            .lock()
            .unwrap_or_else(|p| p.into_inner())
    }

    /// When the first servo command taken from the policy's first chunk
    /// was sent (the one before it held the measured pose).
    pub fn first_chunk_command_at(&self) -> Option<std::time::Instant> {
        *self
            .0
            .first_chunk_command
            .lock()
            .unwrap_or_else(|p| p.into_inner())
    }

    fn chunk_command_sent(&self) {
        let mut f = self
            .0
            .first_chunk_command
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        f.get_or_insert_with(std::time::Instant::now);
    }

    /// Keeps a copy of every observation's cloud from now on, for
    /// [`Self::take_preview`] (a remote viewer's low-rate preview).
    pub fn enable_preview(&self) {
        self.0
            .preview_on
            .store(true, std::sync::atomic::Ordering::SeqCst);
    }

    /// The newest observation's tick and processed cloud (the policy's
    /// points, camera frame, metres) when one arrived since the last call.
    pub fn take_preview(&self) -> Option<(usize, Vec<glam::Vec3>)> {
        let mut p = self.0.preview.lock().unwrap_or_else(|p| p.into_inner());
        if p.2 || p.1.is_empty() {
            return None;
        }
        p.2 = true;
        Some((p.0, p.1.clone()))
    }

    /// Copies `cloud` for the preview when one is wanted (into the kept
    /// buffer: no allocation once it has the cloud's size).
    fn offer_preview(&self, tick: usize, cloud: &PointCloud) {
        if !self.0.preview_on.load(std::sync::atomic::Ordering::SeqCst) {
            return;
        }
        let mut p = self.0.preview.lock().unwrap_or_else(|p| p.into_inner());
        p.0 = tick;
        p.1.clear();
        p.1.extend_from_slice(&cloud.xyz);
        p.2 = false;
    }

    fn set_tick(&self, ticks: usize) {
        self.0
            .tick
            .store(ticks, std::sync::atomic::Ordering::SeqCst);
    }

    fn set_state(&self, s: LoopState) {
        self.0
            .state
            .store(s as u8, std::sync::atomic::Ordering::SeqCst);
    }

    fn command_sent(&self) {
        if self
            .0
            .commands
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst)
            == 0
        {
            *self
                .0
                .first_command
                .lock()
                .unwrap_or_else(|p| p.into_inner()) = Some(std::time::Instant::now());
        }
    }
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
    /// Largest TCP distance (metres) between consecutive rows of a chunk,
    /// and from the commanded pose to the first row executed: a larger
    /// one is an action jump, and the arm holds.
    pub max_row_step_m: f64,
}

impl SafetyLimits {
    /// Limits for `rig`: a box of ± `reach` metres around each arm base
    /// (z from −`reach`/2), 1 m/s TCP, π rad/s joints (180°/s, every UR5e
    /// joint's limit in its manual; the PiPER's public velocity limits are
    /// placeholders, so it gets the same), rows at most 0.2 m apart (1 m/s
    /// at 5 Hz).
    pub fn for_rig(rig: &Rig, reach: f64) -> Self {
        let n = rig.arms.len();
        Self {
            box_min: vec![[-reach, -reach, -reach / 2.0]; n],
            box_max: vec![[reach, reach, reach]; n],
            max_tcp_speed: 1.0,
            max_joint_speed: std::f64::consts::PI,
            max_row_step_m: 0.2,
        }
    }
}

/// How a newly arrived chunk is merged with the rows still queued.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case", tag = "rule")]
pub enum Merge {
    /// The new chunk replaces the queue (the default).
    LatestOnly,
    /// ACT's temporal ensembling: a row time covered by `i` earlier
    /// predictions gets the new one with weight `exp(−m·i)` against the
    /// sum of theirs (older predictions weigh more); positions and widths
    /// are averaged, orientations slerped by the new weight's share.
    Ensemble {
        /// The decay `m` (ACT uses 0.01; larger trusts new chunks less).
        m: f64,
    },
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
    /// A prediction running longer than this holds the arm (seconds).
    pub inference_budget_s: f64,
    /// Splice chunks at the row matching the time passed since their
    /// observation (true, the default); false executes every chunk from
    /// its first row on arrival (what a loop unaware of latency does).
    pub splice: bool,
    /// The merge rule.
    pub merge: Merge,
    /// Longest episode (ticks).
    pub max_ticks: usize,
    /// The safety filter's limits.
    pub limits: SafetyLimits,
    /// A frame older than this is stale (seconds): the loop holds.
    pub max_frame_age_s: f64,
    /// Real-time scheduling of the control thread on the wall clock (none:
    /// normal priority).
    pub realtime: Option<realtime::Realtime>,
}

impl LoopConfig {
    /// The defaults for `rig`: 5 Hz, replan at 2 rows left, 150 ms
    /// simulated inference, a 1 s budget, splicing, latest-only,
    /// 600 ticks (2 minutes), [`SafetyLimits::for_rig`] with a 1.2 m
    /// reach, frames at most 100 ms old.
    pub fn for_rig(rig: &Rig) -> Self {
        Self {
            rate_hz: 5.0,
            replan_below: 2,
            inference_latency_s: 0.15,
            inference_budget_s: 1.0,
            splice: true,
            merge: Merge::LatestOnly,
            max_ticks: 600,
            limits: SafetyLimits::for_rig(rig, 1.2),
            max_frame_age_s: 0.1,
            realtime: None,
        }
    }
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

/// A policy answering in chunks of rows. It runs on the loop's inference
/// thread, hence `Send`.
pub trait ChunkPolicy: Send {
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
    /// Whether the policy wants warm-up predictions before the episode
    /// (a learned model's first inferences are slow: allocation, caches).
    fn wants_warm_up(&self) -> bool {
        false
    }
    /// Warm-up predictions on `obs`, leaving the history empty; the loop
    /// calls it before the episode's clock starts, so they count neither
    /// in the lag nor in the latency figures. Returns how many it ran.
    fn warm_up(&mut self, _obs: &Observation<'_>) -> Result<usize, RuntimeError> {
        Ok(0)
    }
    /// Forgets the previous episode (its history, its sampler's sequence):
    /// the loop calls it when an episode starts, so that a policy kept
    /// loaded across episodes (a service's) starts each one as if new.
    fn reset(&mut self) {}
}

/// A commanded point of the trajectory: every arm's TCP and gripper, and
/// (temporal ensembling) the predictions merged into it and their weight.
#[derive(Debug, Clone, PartialEq)]
struct Keypoint {
    t_ns: u64,
    arms: Vec<(Isometry3<f64>, f64)>,
    merged: u32,
    weight: f64,
}

fn interpolate(a: &Keypoint, b: &Keypoint, t_ns: u64) -> Vec<(Isometry3<f64>, f64)> {
    let span = b.t_ns.saturating_sub(a.t_ns).max(1) as f64;
    let s = ((t_ns.saturating_sub(a.t_ns)) as f64 / span).clamp(0.0, 1.0);
    blend(&a.arms, &b.arms, s)
}

/// `a` moved by `s` (0..1) towards `b`: positions and widths linearly,
/// orientations by slerp.
fn blend(
    a: &[(Isometry3<f64>, f64)],
    b: &[(Isometry3<f64>, f64)],
    s: f64,
) -> Vec<(Isometry3<f64>, f64)> {
    a.iter()
        .zip(b)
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

/// The queued trajectory at a time: every arm's pose and width, and the
/// ensemble count and weight of the keypoint after it.
type Queued = (Vec<(Isometry3<f64>, f64)>, u32, f64);

/// Merges `f` into the queued trajectory's `(pose, merged, weight)` at
/// its time by ACT's rule: the `i`-th prediction of a time gets weight
/// `exp(−m·i)` (`i` from 0), the result is the weighted mean of all of
/// them (orientations slerped by the new one's share).
fn ensemble(
    f: &mut Keypoint,
    (old, merged, weight): (Vec<(Isometry3<f64>, f64)>, u32, f64),
    m: f64,
) {
    let w = (-m * merged as f64).exp();
    f.arms = blend(&old, &f.arms, w / (weight + w));
    f.merged = merged + 1;
    f.weight = weight + w;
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
    /// The control thread's compute per tick (the robot state and every
    /// servo period of the tick; perception and inference excluded, they
    /// have their own threads on a wall clock): the loop's overhead.
    pub control_ms: Percentiles,
    /// The driver's `command` call alone, per servo period (the sim
    /// backend steps its world in it; a real driver writes a socket).
    pub command_ms: Percentiles,
    /// From an observation to its chunk's arrival on the loop's clock
    /// (the injected latency on a virtual clock).
    pub inference_ms: Percentiles,
    /// From a frame's capture stamp to the first servo command from its
    /// chunk, on the loop's clock.
    pub obs_to_command_ms: Percentiles,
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
    /// Servo periods that started more than one period late (wall clock).
    pub overruns: usize,
    /// Warm-up predictions run before the episode (excluded from every figure).
    pub warm_up: usize,
    /// Compute time per stage.
    pub timings: StageTimings,
}

/// The loop: the rig, the row layout and the processing; drivers, a
/// policy and a clock are lent to each episode ([`Self::run_episode`]).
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
    /// Stop requests; clone it to stop the loop from another thread.
    pub stop: StopHandle,
    /// The running episode's progress; clone it to watch from another thread.
    pub progress: Progress,
}

/// Compute times collected over an episode (milliseconds).
#[derive(Default)]
struct Samples {
    capture: Vec<f64>,
    processing: Vec<f64>,
    observe: Vec<f64>,
    predict: Vec<f64>,
    servo: Vec<f64>,
    control: Vec<f64>,
    driver: Vec<f64>,
    inference: Vec<f64>,
    obs_to_command: Vec<f64>,
}

fn ms_since(t: std::time::Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// A tick's frame, processed (or why not).
struct Perceived {
    tick: usize,
    seq: u64,
    stamp_ns: u64,
    /// The frame as captured (logged).
    frame: CameraFrame,
    cloud: PointCloud,
    capture_ms: f64,
    processing_ms: f64,
}

/// A frame, checked for valid depth and processed into exactly `points`
/// points; the state and reason of the watchdog otherwise.
fn perceive(
    camera: &mut dyn CameraDriver,
    processor: &mut CameraAwareProcessor,
    points: usize,
    tick: usize,
    mut cloud: PointCloud,
) -> Result<Perceived, (LoopState, String)> {
    let tw = std::time::Instant::now();
    let frame = camera
        .next_frame()
        .map_err(|e| (LoopState::Holding, format!("camera: {e}")))?;
    let capture_ms = ms_since(tw);
    if valid_pixels(&frame.depth) == 0 {
        return Err((
            LoopState::Holding,
            format!(
                "frame {}: no valid depth pixel (every one NaN, infinite or 0)",
                frame.seq
            ),
        ));
    }
    let tw = std::time::Instant::now();
    processor
        .process_depth(&frame.depth, frame.colour.as_deref(), frame.seq, &mut cloud)
        .map_err(|e| {
            (
                LoopState::Holding,
                format!("frame {}: processing: {e}", frame.seq),
            )
        })?;
    if cloud.len() != points {
        return Err((
            LoopState::Holding,
            format!(
                "frame {}: processing gave {} points, the policy wants {points}",
                frame.seq,
                cloud.len()
            ),
        ));
    }
    Ok(Perceived {
        tick,
        seq: frame.seq,
        stamp_ns: frame.stamp_ns,
        frame,
        cloud,
        capture_ms,
        processing_ms: ms_since(tw),
    })
}

type PerceiveResult = Result<Perceived, (LoopState, String)>;

/// Where frames are captured and processed: inline (virtual clock), or on
/// the perception thread (wall clock), so that the servo stream never
/// waits for a frame.
enum Perception<'c> {
    Inline {
        camera: &'c mut dyn CameraDriver,
        processor: &'c mut CameraAwareProcessor,
        points: usize,
        /// Frames processed, in order, each with when it may be handed
        /// over (a replay's recorded handling time; 0 otherwise).
        ready: VecDeque<(u64, PerceiveResult)>,
        spare: PointCloud,
    },
    Background {
        requests: mpsc::Sender<(usize, PointCloud)>,
        results: mpsc::Receiver<PerceiveResult>,
        spare: PointCloud,
    },
}

impl Perception<'_> {
    /// Asks for tick `tick`'s frame.
    fn request(&mut self, tick: usize) -> Result<(), (LoopState, String)> {
        match self {
            Self::Inline {
                camera,
                processor,
                points,
                ready,
                spare,
            } => {
                let r = perceive(
                    &mut **camera,
                    processor,
                    *points,
                    tick,
                    std::mem::take(spare),
                );
                let at = match &r {
                    Ok(p) => camera.handled_ns(p.seq).unwrap_or(0),
                    Err(_) => 0,
                };
                ready.push_back((at, r));
                Ok(())
            }
            Self::Background {
                requests, spare, ..
            } => requests
                .send((tick, std::mem::take(spare)))
                .map_err(|_| (LoopState::Faulted, "the perception thread ended".into())),
        }
    }

    /// A processed frame, when one is ready in the servo period that ends
    /// at `period_end_ns` (a replayed frame: in the period the recorded
    /// run handled it in).
    fn poll(&mut self, period_end_ns: u64) -> Option<PerceiveResult> {
        match self {
            Self::Inline { ready, .. } => match ready.front() {
                Some((at, _)) if *at < period_end_ns => ready.pop_front().map(|(_, r)| r),
                _ => None,
            },
            Self::Background { results, .. } => match results.try_recv() {
                Ok(r) => Some(r),
                Err(mpsc::TryRecvError::Empty) => None,
                Err(mpsc::TryRecvError::Disconnected) => Some(Err((
                    LoopState::Faulted,
                    "the perception thread ended".into(),
                ))),
            },
        }
    }

    /// Gives a cloud's buffer back for the next frame.
    fn recycle(&mut self, cloud: PointCloud) {
        match self {
            Self::Inline { spare, .. } | Self::Background { spare, .. } => *spare = cloud,
        }
    }
}

/// The perception thread: one frame per request, in order, until the
/// loop drops its end of the channel.
fn perception_worker(
    camera: &mut dyn CameraDriver,
    processor: &mut CameraAwareProcessor,
    points: usize,
    requests: mpsc::Receiver<(usize, PointCloud)>,
    results: mpsc::Sender<PerceiveResult>,
) {
    for (tick, cloud) in requests {
        if results
            .send(perceive(camera, processor, points, tick, cloud))
            .is_err()
        {
            return;
        }
    }
}

/// Work for the inference thread.
enum Job {
    Observe {
        tick: usize,
        cloud: PointCloud,
        state: Vec<f32>,
    },
    Predict,
}

/// What the inference thread answers.
enum Reply {
    Observed { done: bool, ms: f64 },
    Chunk { rows: Vec<Vec<f32>>, ms: f64 },
    Failed(RuntimeError),
}

/// The inference thread: observations and predictions in the order sent,
/// until the loop drops its end of the channel.
fn worker(policy: &mut dyn ChunkPolicy, jobs: mpsc::Receiver<Job>, replies: mpsc::Sender<Reply>) {
    for job in jobs {
        let t = std::time::Instant::now();
        let reply = match job {
            Job::Observe { tick, cloud, state } => match policy.observe(&Observation {
                tick,
                cloud: &cloud,
                state: &state,
            }) {
                Ok(()) => Reply::Observed {
                    done: policy.done(),
                    ms: ms_since(t),
                },
                Err(e) => Reply::Failed(e),
            },
            Job::Predict => {
                let mut rows = Vec::new();
                match policy.predict(&mut rows) {
                    Ok(()) => Reply::Chunk {
                        rows,
                        ms: ms_since(t),
                    },
                    Err(e) => Reply::Failed(e),
                }
            }
        };
        let failed = matches!(reply, Reply::Failed(_));
        if replies.send(reply).is_err() || failed {
            return;
        }
    }
}

/// Where predictions run: inline with a simulated latency (virtual
/// clock), or on the worker thread (wall clock).
enum Inference<'p> {
    Inline {
        policy: &'p mut dyn ChunkPolicy,
        latency_ns: u64,
        /// (release time, rows)
        pending: Option<(u64, Vec<Vec<f32>>)>,
    },
    Background {
        jobs: mpsc::Sender<Job>,
        replies: mpsc::Receiver<Reply>,
        done: bool,
    },
}

fn thread_gone() -> RuntimeError {
    RuntimeError::Policy("the inference thread ended".into())
}

impl Inference<'_> {
    fn observe(
        &mut self,
        obs: &Observation<'_>,
        samples: &mut Samples,
    ) -> Result<(), RuntimeError> {
        match self {
            Self::Inline { policy, .. } => {
                let t = std::time::Instant::now();
                policy.observe(obs)?;
                samples.observe.push(ms_since(t));
                Ok(())
            }
            Self::Background { jobs, .. } => jobs
                .send(Job::Observe {
                    tick: obs.tick,
                    cloud: obs.cloud.clone(),
                    state: obs.state.to_vec(),
                })
                .map_err(|_| thread_gone()),
        }
    }

    fn predict(&mut self, t_obs: u64, samples: &mut Samples) -> Result<(), RuntimeError> {
        match self {
            Self::Inline {
                policy,
                latency_ns,
                pending,
            } => {
                let mut rows = Vec::new();
                let t = std::time::Instant::now();
                policy.predict(&mut rows)?;
                samples.predict.push(ms_since(t));
                let latency = policy
                    .virtual_latency_s()
                    .map_or(*latency_ns, |s| (s.max(0.0) * 1e9).round() as u64);
                *pending = Some((t_obs.saturating_add(latency), rows));
                Ok(())
            }
            Self::Background { jobs, .. } => jobs.send(Job::Predict).map_err(|_| thread_gone()),
        }
    }

    fn done(&self) -> bool {
        match self {
            Self::Inline { policy, .. } => policy.done(),
            Self::Background { done, .. } => *done,
        }
    }

    /// The chunk, when it has arrived by `tau`.
    fn poll(
        &mut self,
        tau: u64,
        samples: &mut Samples,
    ) -> Result<Option<Vec<Vec<f32>>>, RuntimeError> {
        match self {
            Self::Inline { pending, .. } => {
                Ok(pending.take_if(|p| p.0 <= tau).map(|(_, rows)| rows))
            }
            Self::Background { replies, done, .. } => loop {
                match replies.try_recv() {
                    Ok(Reply::Observed { done: d, ms }) => {
                        *done = d;
                        samples.observe.push(ms);
                    }
                    Ok(Reply::Chunk { rows, ms }) => {
                        samples.predict.push(ms);
                        return Ok(Some(rows));
                    }
                    Ok(Reply::Failed(e)) => return Err(e),
                    Err(mpsc::TryRecvError::Empty) => return Ok(None),
                    Err(mpsc::TryRecvError::Disconnected) => return Err(thread_gone()),
                }
            },
        }
    }
}

/// One episode's state between servo periods.
/// One record of the deployment log, owned, so that it can be written on
/// another thread.
enum LogRecord {
    Frame(u64, CameraFrame),
    Observation {
        t_ns: u64,
        handled_ns: u64,
        tick: usize,
        seq: u64,
        cloud: PointCloud,
        state: RobotState,
        row: Vec<f32>,
    },
    Chunk {
        t_ns: u64,
        tick: usize,
        latency_ms: f64,
        rows: Vec<Vec<f32>>,
    },
    Command {
        t_ns: u64,
        q: Vec<Vec<f64>>,
        widths: Vec<f64>,
        limited: bool,
        changed: Vec<[f64; 2]>,
    },
    Event {
        t_ns: u64,
        from: LoopState,
        to: LoopState,
        reason: String,
    },
    Timing(u64, log::TickTiming),
}

impl LogRecord {
    fn write(self, l: &mut log::DeployLog) -> Result<(), RuntimeError> {
        match self {
            LogRecord::Frame(t, f) => l.frame(t, &f),
            LogRecord::Observation {
                t_ns,
                handled_ns,
                tick,
                seq,
                cloud,
                state,
                row,
            } => l.observation(t_ns, handled_ns, tick, seq, &cloud, &state, &row),
            LogRecord::Chunk {
                t_ns,
                tick,
                latency_ms,
                rows,
            } => l.chunk(t_ns, tick, latency_ms, &rows),
            LogRecord::Command {
                t_ns,
                q,
                widths,
                limited,
                changed,
            } => l.command(t_ns, &q, &widths, limited, &changed),
            LogRecord::Event {
                t_ns,
                from,
                to,
                reason,
            } => l.event(t_ns, from, to, &reason),
            LogRecord::Timing(t, timing) => l.timing(t, &timing),
        }
    }
}

/// Records the writer thread may fall behind by (about 8 s of a 500 Hz
/// arm's commands) before records are dropped, counted, and the episode's
/// log is reported incomplete.
const LOG_BACKLOG: usize = 4096;

/// Where a cycle's log records go: written on the control thread (on a
/// virtual clock: nothing else runs, and the file stays deterministic), or
/// sent to a writer thread (on the wall clock: compressing a frame takes
/// milliseconds, and written inline it made one servo period in ten late).
enum LogSink<'l> {
    Off,
    Inline(&'l mut log::DeployLog),
    Thread {
        tx: mpsc::SyncSender<LogRecord>,
        dropped: usize,
    },
}

struct Cycle<'l> {
    cfg: LoopConfig,
    n_arms: usize,
    t0: u64,
    tick_ns: u64,
    servo_hz: f64,
    solvers: Vec<Box<dyn IkSolver + Send + Sync>>,
    state: LoopState,
    transitions: Vec<Transition>,
    log: LogSink<'l>,
    /// The first error writing the log (the episode goes on; it is returned at the end).
    log_error: Option<RuntimeError>,
    /// The joints last sent, per arm.
    q_sent: Vec<Vec<f64>>,
    /// The commanded keypoint the queue starts from.
    last: Keypoint,
    /// The pose and width last sent, per arm.
    last_sent: Vec<(Isometry3<f64>, f64)>,
    queue: VecDeque<Keypoint>,
    /// The delay of the first chunk: the fixed lag of the timeline.
    lag_ns: Option<u64>,
    /// Servo periods left to watch after a chunk arrived.
    watch: usize,
    prev_step: Option<Vec<Vector3<f64>>>,
    /// The frame stamp of every tick's observation.
    stamps: Vec<u64>,
    /// A chunk's frame stamp until its first command is sent.
    awaiting: Option<u64>,
    out: EpisodeOutcome,
    samples: Samples,
    progress: Progress,
}

type Flow = std::ops::ControlFlow<()>;
const END: Flow = Flow::Break(());
const GO: Flow = Flow::Continue(());

impl Cycle<'_> {
    /// Logs the record `make` builds (built only when there is a log).
    fn logged(&mut self, make: impl FnOnce() -> LogRecord) {
        if self.log_error.is_some() {
            return;
        }
        match &mut self.log {
            LogSink::Off => {}
            LogSink::Inline(l) => {
                if let Err(e) = make().write(l) {
                    self.log_error = Some(e);
                }
            }
            LogSink::Thread { tx, dropped } => match tx.try_send(make()) {
                Ok(()) => {}
                Err(mpsc::TrySendError::Full(_)) => *dropped += 1,
                Err(mpsc::TrySendError::Disconnected(_)) => {
                    self.log_error = Some(RuntimeError::Log(
                        "writer stopped (its error is reported at the end)".into(),
                    ));
                }
            },
        }
    }

    fn go(&mut self, t_ns: u64, to: LoopState, reason: impl Into<String>) {
        if self.state == to {
            return;
        }
        let reason = reason.into();
        tracing::info!(from = ?self.state, to = ?to, %reason, "deploy loop");
        let from = self.state;
        let r = reason.clone();
        self.logged(|| LogRecord::Event {
            t_ns,
            from,
            to,
            reason: r,
        });
        self.transitions.push(Transition {
            t_ns,
            from,
            to,
            reason,
        });
        self.state = to;
        self.progress.set_state(to);
    }

    /// Ends the episode in `to` with `reason`.
    fn end(&mut self, t_ns: u64, to: LoopState, reason: impl Into<String>) -> Flow {
        self.go(t_ns, to, reason);
        END
    }

    fn check_stop(&mut self, t_ns: u64, stop: &StopHandle) -> Flow {
        match stop.pending() {
            Some(r) if r.emergency => self.end(
                t_ns,
                LoopState::Stopped,
                format!("emergency stop: {}", r.reason),
            ),
            Some(r) => self.end(
                t_ns,
                LoopState::Stopped,
                format!("stop requested: {}", r.reason),
            ),
            None => GO,
        }
    }

    /// The commanded trajectory at `t_ns` (from the last keypoint towards the next).
    fn commanded(&self, t_ns: u64) -> Vec<(Isometry3<f64>, f64)> {
        match self.queue.front() {
            Some(next) => interpolate(&self.last, next, t_ns),
            None => self.last.arms.clone(),
        }
    }

    /// The queued keypoint pair around `t_ns`: the pose there and the later
    /// keypoint's ensemble count and weight; `None` past the queue's end.
    fn queued_at(&self, t_ns: u64) -> Option<Queued> {
        let mut a = &self.last;
        for b in &self.queue {
            if t_ns <= b.t_ns {
                return Some((interpolate(a, b, t_ns), b.merged, b.weight));
            }
            a = b;
        }
        None
    }

    /// Splices a chunk observed at `obs_tick` that arrived at `tau`.
    fn accept(
        &mut self,
        tau: u64,
        now_ns: u64,
        obs_tick: usize,
        chunk: &[Vec<f32>],
        layout: &StateLayout,
    ) -> Flow {
        let moving = !self.queue.is_empty();
        let t_obs = self.t0 + obs_tick as u64 * self.tick_ns;
        self.samples
            .inference
            .push(now_ns.saturating_sub(t_obs) as f64 / 1e6);
        let latency_ms = tau.saturating_sub(t_obs) as f64 / 1e6;
        self.logged(|| LogRecord::Chunk {
            t_ns: tau,
            tick: obs_tick,
            latency_ms,
            rows: chunk.to_vec(),
        });
        // the first chunk starts at its arrival (the arm does not race to
        // catch up with the time spent waiting for it); that delay is the
        // loop's fixed lag, and every later chunk is spliced at its
        // observation's time plus the lag, whatever its own inference took
        let lag = *self.lag_ns.get_or_insert(tau.saturating_sub(t_obs));
        let anchor = if self.cfg.splice { t_obs + lag } else { tau };
        let mut fresh: Vec<(usize, Keypoint)> = Vec::with_capacity(chunk.len());
        for (k, r) in chunk.iter().enumerate() {
            if r.iter().any(|v| !v.is_finite()) {
                return self.end(
                    tau,
                    LoopState::Faulted,
                    format!("the policy returned a non-finite action (row {k} of the chunk for tick {obs_tick})"),
                );
            }
            let t_row = anchor + (k as u64 + 1) * self.tick_ns;
            if t_row <= tau {
                continue; // its time has passed
            }
            let mut arms = Vec::with_capacity(self.n_arms);
            for arm in 0..self.n_arms {
                match layout.decode_arm(arm, r) {
                    Some(a) => arms.push(a),
                    None => {
                        return self.end(
                            tau,
                            LoopState::Faulted,
                            format!(
                                "the policy returned a row of {} columns for {} arms ({} each)",
                                r.len(),
                                self.n_arms,
                                layout.dims() / self.n_arms.max(1)
                            ),
                        );
                    }
                }
            }
            let kp = Keypoint {
                t_ns: t_row,
                arms,
                merged: 1,
                weight: 1.0,
            };
            fresh.push((k, kp));
        }
        if fresh.is_empty() {
            return self.end(
                tau,
                LoopState::Holding,
                format!(
                    "inference over budget: the chunk for tick {obs_tick} arrived after all of its rows' times"
                ),
            );
        }
        if let Merge::Ensemble { m } = self.cfg.merge {
            for (_, f) in &mut fresh {
                if let Some(old) = self.queued_at(f.t_ns) {
                    ensemble(f, old, m);
                }
            }
        }
        let now = self.commanded(tau);
        // an action jump: a row too far from the pose before it
        let mut prev: Vec<Vector3<f64>> = now.iter().map(|(p, _)| p.translation.vector).collect();
        for (k, f) in &fresh {
            for (arm, (p, _)) in f.arms.iter().enumerate() {
                let d = (p.translation.vector - prev[arm]).norm();
                if d > self.cfg.limits.max_row_step_m {
                    return self.end(
                        tau,
                        LoopState::Holding,
                        format!(
                            "action jump: arm {arm}, row {k} of the chunk for tick {obs_tick} is {d:.3} m from the pose before it (limit {:.3} m)",
                            self.cfg.limits.max_row_step_m
                        ),
                    );
                }
                prev[arm] = p.translation.vector;
            }
        }
        self.last = Keypoint {
            t_ns: tau,
            arms: now,
            merged: 1,
            weight: 1.0,
        };
        self.queue = fresh.into_iter().map(|(_, f)| f).collect();
        if moving {
            self.watch = 3;
        }
        self.awaiting = self.stamps.get(obs_tick).copied();
        GO
    }

    /// One servo period at `tau`: the target, the safety filter, IK and the command.
    fn servo(&mut self, tau: u64, now_ns: u64, rig: &Rig, robot: &mut dyn RobotDriver) -> Flow {
        while self.queue.front().is_some_and(|k| k.t_ns <= tau) {
            if let Some(k) = self.queue.pop_front() {
                self.last = k;
            }
        }
        let target = self.commanded(tau);
        let (max_tcp_speed, max_joint_speed) = (
            self.cfg.limits.max_tcp_speed,
            self.cfg.limits.max_joint_speed,
        );
        let mut cmds = Vec::with_capacity(self.n_arms);
        let mut step = Vec::with_capacity(self.n_arms);
        // what the safety filter changed, per arm: the TCP metres the speed
        // limit took off the step, the gripper metres the range clamp took
        let mut changed = Vec::with_capacity(self.n_arms);
        // counted once per command, and only for a command that is sent
        let mut limited = false;
        for (k, (pose, width)) in target.iter().enumerate() {
            let p = pose.translation.vector;
            if !p
                .iter()
                .chain(pose.rotation.coords.iter())
                .all(|v| v.is_finite())
                || !width.is_finite()
            {
                return self.end(
                    tau,
                    LoopState::Faulted,
                    format!("arm {k}: non-finite target"),
                );
            }
            let (lo, hi) = (self.cfg.limits.box_min[k], self.cfg.limits.box_max[k]);
            if (0..3).any(|i| p[i] < lo[i] || p[i] > hi[i]) {
                return self.end(
                    tau,
                    LoopState::Holding,
                    format!(
                        "arm {k}: target ({:.3}, {:.3}, {:.3}) m outside the workspace box",
                        p.x, p.y, p.z
                    ),
                );
            }
            let from = self.last_sent[k].0.translation.vector;
            let mut d = p - from;
            let max_step = max_tcp_speed / self.servo_hz;
            let asked = d.norm();
            if asked > max_step {
                d *= max_step / asked;
                limited = true;
            }
            self.out.max_tcp_speed = self.out.max_tcp_speed.max(d.norm() * self.servo_hz);
            let safe = Isometry3::from_parts((from + d).into(), pose.rotation);
            let q = match self.solvers[k].solve(&safe, &self.q_sent[k]) {
                Ok(q) => q,
                Err(e) => return self.end(tau, LoopState::Holding, format!("arm {k}: IK: {e}")),
            };
            if let Err(e) = rig.arms[k].chain.check_limits(&q, 1e-9) {
                return self.end(tau, LoopState::Holding, format!("arm {k}: {e}"));
            }
            let max_dq = max_joint_speed / self.servo_hz;
            if let Some((j, dq)) = q
                .iter()
                .zip(&self.q_sent[k])
                .map(|(a, b)| (a - b).abs())
                .enumerate()
                .find(|(_, dq)| *dq > max_dq)
            {
                return self.end(
                    tau,
                    LoopState::Holding,
                    format!("arm {k}: joint {j} would move {dq:.4} rad in one servo period (limit {max_dq:.4})"),
                );
            }
            let max_w = rig.arms[k].gripper.as_ref().map_or(0.0, |g| g.max_width);
            let clamped = width.clamp(0.0, max_w);
            changed.push([asked - d.norm(), width - clamped]);
            let width = clamped;
            cmds.push(ArmCommand {
                target: ArmTarget::Joints(q.clone()),
                gripper_width: width,
            });
            step.push(d);
            self.q_sent[k] = q;
            self.last_sent[k] = (safe, width);
        }
        if self.watch > 0 {
            if let Some(prev) = &self.prev_step {
                for (a, b) in step.iter().zip(prev) {
                    self.out.max_boundary_jump_m = self.out.max_boundary_jump_m.max((a - b).norm());
                }
            }
            self.watch -= 1;
        }
        self.prev_step = Some(step);
        let tw = std::time::Instant::now();
        let sent = robot.command(&cmds);
        self.samples.driver.push(ms_since(tw));
        if let Err(e) = sent {
            return self.end(tau, LoopState::Faulted, format!("robot: {e}"));
        }
        self.out.commands += 1;
        self.progress.command_sent();
        self.out.limited += usize::from(limited);
        if let Some(stamp) = self.awaiting.take() {
            self.progress.chunk_command_sent();
            self.samples
                .obs_to_command
                .push(now_ns.saturating_sub(stamp) as f64 / 1e6);
        }
        if !matches!(self.log, LogSink::Off) {
            let q = self.q_sent.clone();
            let widths: Vec<f64> = cmds.iter().map(|c| c.gripper_width).collect();
            self.logged(|| LogRecord::Command {
                t_ns: tau,
                q,
                widths,
                limited,
                changed,
            });
        }
        GO
    }
}

fn rows_of(state: &RobotState, layout: &StateLayout) -> Vec<f32> {
    let mut row = Vec::with_capacity(layout.dims());
    for (k, a) in state.arms.iter().enumerate() {
        layout.push_arm(k, &a.base_from_ee, a.gripper_width, &mut row);
    }
    row
}

/// Pixels of `depth` that are a return (finite and positive).
fn valid_pixels(depth: &DepthImage) -> usize {
    match depth {
        DepthImage::Millimetres { data, .. } => data.iter().filter(|&&d| d > 0).count(),
        DepthImage::Metres { data, .. } => {
            data.iter().filter(|d| d.is_finite() && **d > 0.0).count()
        }
    }
}

impl<'a> DeployLoop<'a> {
    /// A loop for `rig` with `config`, rows in `layout`, frames processed
    /// by `processor` into clouds of `points` points.
    pub fn new(
        config: LoopConfig,
        rig: &'a Rig,
        layout: StateLayout,
        processor: CameraAwareProcessor,
        points: usize,
    ) -> Self {
        Self {
            config,
            rig,
            layout,
            processor,
            points,
            stop: StopHandle::new(),
            progress: Progress::new(),
        }
    }

    /// Runs one episode: connects and activates the robot, starts the
    /// camera, warms the policy up if it asks, loops until the policy is
    /// done, `max_ticks`, a stop request or a fault; stops under control
    /// at the end whatever happened.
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
        self.progress.reset();
        policy.reset();
        let cfg = &self.config;
        let n_arms = self.rig.arms.len();
        if cfg.limits.box_min.len() != n_arms || cfg.limits.box_max.len() != n_arms {
            return Err(RuntimeError::Config {
                field: "limits.box_min/box_max",
                why: format!("one box per arm: the rig has {n_arms}"),
            });
        }
        for (field, v) in [
            ("rate_hz", cfg.rate_hz),
            ("inference_budget_s", cfg.inference_budget_s),
            ("limits.max_tcp_speed", cfg.limits.max_tcp_speed),
            ("limits.max_joint_speed", cfg.limits.max_joint_speed),
            ("limits.max_row_step_m", cfg.limits.max_row_step_m),
        ] {
            if !v.is_finite() || v <= 0.0 {
                return Err(RuntimeError::Config {
                    field,
                    why: format!("{v} is not positive"),
                });
            }
        }
        if !(cfg.inference_latency_s.is_finite() && cfg.inference_latency_s >= 0.0) {
            return Err(RuntimeError::Config {
                field: "inference_latency_s",
                why: format!("{} is not 0 or more", cfg.inference_latency_s),
            });
        }
        if let Merge::Ensemble { m } = cfg.merge
            && !(m.is_finite() && m >= 0.0)
        {
            return Err(RuntimeError::Config {
                field: "merge.m",
                why: format!("{m} is not 0 or more"),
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
        match robot.lifecycle() {
            Lifecycle::Unconfigured => robot.connect()?,
            Lifecycle::Finalized => {
                return Err(DriverError::Lifecycle {
                    device: robot.name().into(),
                    call: "run_episode",
                    state: Lifecycle::Finalized,
                }
                .into());
            }
            Lifecycle::Connected | Lifecycle::Active | Lifecycle::Stopped => {}
        }
        // the policy warms up on a frame and the measured state before the
        // robot is activated: an activated UR's control script stops when
        // the host writes nothing for 100 ms (its RTDE watchdog), and a
        // model's first inferences take longer than that
        let stop_if_active = |robot: &mut dyn RobotDriver| {
            if robot.lifecycle() == Lifecycle::Active {
                let _ = robot.stop();
            }
        };
        if let Err(e) = camera.start() {
            stop_if_active(robot);
            return Err(e.into());
        }
        let mut warm = 0;
        if policy.wants_warm_up() {
            match self.warm_up(camera, robot, policy) {
                Ok(n) => warm = n,
                Err(e) => {
                    stop_if_active(robot);
                    let _ = camera.stop();
                    return Err(e);
                }
            }
        }
        if robot.lifecycle() != Lifecycle::Active
            && let Err(e) = robot.activate()
        {
            let _ = robot.stop();
            let _ = camera.stop();
            return Err(e.into());
        }
        let latency_ns = (self.config.inference_latency_s * 1e9).round() as u64;
        let DeployLoop {
            config,
            rig,
            layout,
            processor,
            points,
            stop,
            progress,
        } = self;
        let ctx = Ctx {
            cfg: config.clone(),
            rig,
            layout,
            stop,
            progress,
        };
        let points = *points;
        let out = if clock.is_virtual() {
            let perception = Perception::Inline {
                camera: &mut *camera,
                processor,
                points,
                ready: VecDeque::new(),
                spare: PointCloud::new(),
            };
            let inference = Inference::Inline {
                policy,
                latency_ns,
                pending: None,
            };
            let log = match log {
                Some(l) => LogSink::Inline(l),
                None => LogSink::Off,
            };
            cycle(&ctx, robot, clock, perception, inference, log, solvers)
        } else {
            let cam: &mut dyn CameraDriver = &mut *camera;
            // the control thread (this one) asks for real-time scheduling
            // where the config opts in; restored when the episode ends
            let _realtime = ctx.cfg.realtime.map(|r| {
                let g = r.enter();
                if g.scheduled() {
                    tracing::info!("control thread: {}", g.report);
                } else {
                    tracing::warn!("control thread: {}", g.report);
                }
                g
            });
            std::thread::scope(|s| {
                let (jobs, job_rx) = mpsc::channel();
                let (reply_tx, replies) = mpsc::channel();
                s.spawn(move || worker(policy, job_rx, reply_tx));
                let (requests, request_rx) = mpsc::channel();
                let (result_tx, results) = mpsc::channel();
                s.spawn(move || perception_worker(cam, processor, points, request_rx, result_tx));
                let perception = Perception::Background {
                    requests,
                    results,
                    spare: PointCloud::new(),
                };
                let inference = Inference::Background {
                    jobs,
                    replies,
                    done: false,
                };
                let (sink, writer) = match log {
                    Some(l) => {
                        let (tx, rx) = mpsc::sync_channel::<LogRecord>(LOG_BACKLOG);
                        let writer = s.spawn(move || -> Result<(), RuntimeError> {
                            let mut first = None;
                            for r in rx {
                                if first.is_none()
                                    && let Err(e) = r.write(l)
                                {
                                    first = Some(e);
                                }
                            }
                            first.map_or(Ok(()), Err)
                        });
                        (LogSink::Thread { tx, dropped: 0 }, Some(writer))
                    }
                    None => (LogSink::Off, None),
                };
                // returning drops every channel: the threads end after the
                // frame or the prediction they may be working on, the log
                // writer once it has written every record
                let out = cycle(&ctx, robot, clock, perception, inference, sink, solvers);
                let written = match writer.map(|w| w.join()) {
                    None | Some(Ok(Ok(()))) => Ok(()),
                    Some(Ok(Err(e))) => Err(e),
                    Some(Err(_)) => Err(RuntimeError::Log("writer panicked".into())),
                };
                match (out, written) {
                    (Ok(_), Err(e)) => Err(e),
                    (out, _) => out,
                }
            })
        };
        let _ = camera.stop();
        let mut out = out?;
        out.warm_up = warm;
        Ok(out)
    }

    /// One observation for the policy's warm-up (before the episode).
    fn warm_up(
        &mut self,
        camera: &mut dyn CameraDriver,
        robot: &mut dyn RobotDriver,
        policy: &mut dyn ChunkPolicy,
    ) -> Result<usize, RuntimeError> {
        let frame = camera.next_frame()?;
        let state = robot.state()?;
        let row = rows_of(&state, &self.layout);
        let mut cloud = PointCloud::new();
        self.processor
            .process_depth(&frame.depth, frame.colour.as_deref(), frame.seq, &mut cloud)
            .map_err(|e| RuntimeError::Policy(format!("warm-up frame {}: {e}", frame.seq)))?;
        policy.warm_up(&Observation {
            tick: 0,
            cloud: &cloud,
            state: &row,
        })
    }
}

/// What an episode reads of its loop.
struct Ctx<'x> {
    cfg: LoopConfig,
    rig: &'x Rig,
    layout: &'x StateLayout,
    stop: &'x StopHandle,
    progress: &'x Progress,
}

/// One episode: ticks of observation, prediction and servo periods.
fn cycle(
    ctx: &Ctx<'_>,
    robot: &mut dyn RobotDriver,
    clock: &mut dyn Clock,
    mut perception: Perception<'_>,
    mut inference: Inference<'_>,
    log: LogSink<'_>,
    solvers: Vec<Box<dyn IkSolver + Send + Sync>>,
) -> Result<EpisodeOutcome, RuntimeError> {
    let cfg = ctx.cfg.clone();
    let servo_hz = robot.servo_hz();
    let tick_ns = (1e9 / cfg.rate_hz) as u64;
    let servo_per_tick = (servo_hz / cfg.rate_hz).round().max(1.0) as usize;
    let servo_ns = tick_ns / servo_per_tick as u64;
    let budget_ns = (cfg.inference_budget_s * 1e9) as u64;
    let max_age_ns = (cfg.max_frame_age_s * 1e9) as u64;
    let t0 = clock.now_ns();
    let virtual_clock = clock.is_virtual();
    let measured = match robot.state() {
        Ok(m) => m,
        Err(e) => {
            let _ = robot.stop();
            return Err(e.into());
        }
    };
    let arms: Vec<(Isometry3<f64>, f64)> = measured
        .arms
        .iter()
        .map(|a| (a.base_from_ee, a.gripper_width))
        .collect();
    let mut c = Cycle {
        n_arms: ctx.rig.arms.len(),
        t0,
        tick_ns,
        servo_hz,
        solvers,
        state: LoopState::Idle,
        transitions: Vec::new(),
        log,
        log_error: None,
        q_sent: measured.arms.iter().map(|a| a.q.clone()).collect(),
        last: Keypoint {
            t_ns: t0,
            arms: arms.clone(),
            merged: 1,
            weight: 1.0,
        },
        last_sent: arms,
        queue: VecDeque::new(),
        lag_ns: None,
        watch: 0,
        prev_step: None,
        stamps: Vec::new(),
        awaiting: None,
        out: EpisodeOutcome {
            ticks: 0,
            state: LoopState::Idle,
            transitions: Vec::new(),
            predictions: 0,
            commands: 0,
            limited: 0,
            max_tcp_speed: 0.0,
            max_boundary_jump_m: 0.0,
            max_tracking_error_m: 0.0,
            overruns: 0,
            warm_up: 0,
            timings: StageTimings::default(),
        },
        samples: Samples::default(),
        progress: ctx.progress.clone(),
        cfg,
    };
    // the state and row of every tick whose frame is being processed
    let mut measured_at: VecDeque<(usize, RobotState, Vec<f32>)> = VecDeque::new();
    // the tick and start time of the prediction underway
    let mut in_flight: Option<(usize, u64)> = None;
    c.go(t0, LoopState::Running, "episode start");
    'ticks: for tick in 0..c.cfg.max_ticks {
        let t_tick = t0 + tick as u64 * tick_ns;
        clock.sleep_until(t_tick);
        c.out.ticks = tick + 1;
        c.progress.set_tick(tick + 1);
        if c.check_stop(t_tick, ctx.stop).is_break() {
            break;
        }
        let tw = std::time::Instant::now();
        let state = match robot.state() {
            Ok(s) => s,
            Err(e) => {
                c.go(clock.now_ns(), LoopState::Faulted, format!("robot: {e}"));
                break;
            }
        };
        // a stop the controller made itself (a collision, a person's
        // emergency stop, a fault): the episode ends; the robot is not
        // commanded again until a person has cleared it
        if matches!(
            state.mode,
            RobotMode::ProtectiveStop | RobotMode::EmergencyStop | RobotMode::Fault
        ) {
            c.go(
                clock.now_ns(),
                LoopState::Faulted,
                format!("{}: {:?}", robot.name(), state.mode),
            );
            break;
        }
        for (k, a) in state.arms.iter().enumerate() {
            if let Some((sent, _)) = c.last_sent.get(k) {
                let e = (a.base_from_ee.translation.vector - sent.translation.vector).norm();
                c.out.max_tracking_error_m = c.out.max_tracking_error_m.max(e);
            }
        }
        let row = rows_of(&state, ctx.layout);
        let state_ms = ms_since(tw);
        let mut control_ms = state_ms;
        let mut timing = log::TickTiming {
            tick,
            ..log::TickTiming::default()
        };
        let mut servo_max_ms = 0.0f64;
        measured_at.push_back((tick, state, row));
        if let Err((to, why)) = perception.request(tick) {
            c.go(clock.now_ns(), to, why);
            break;
        }
        for s in 0..servo_per_tick {
            let tau = t_tick + s as u64 * servo_ns;
            clock.sleep_until(tau);
            let now = clock.now_ns();
            if now > tau + servo_ns {
                c.out.overruns += 1;
                timing.late_periods += 1;
            }
            if c.check_stop(tau, ctx.stop).is_break() {
                break 'ticks;
            }
            let tw = std::time::Instant::now();
            // a processed frame: the observation
            if let Some(p) = perception.poll(tau + servo_ns) {
                let p = match p {
                    Ok(p) => p,
                    Err((to, why)) => {
                        c.go(now, to, why);
                        break 'ticks;
                    }
                };
                let t_obs = t0 + p.tick as u64 * tick_ns;
                let age = t_obs.saturating_sub(p.stamp_ns);
                if age > max_age_ns {
                    c.go(
                        now,
                        LoopState::Holding,
                        format!("stale frame {}: {:.3} s old", p.seq, age as f64 / 1e9),
                    );
                    break 'ticks;
                }
                let Some((_, state, row)) = measured_at
                    .iter()
                    .position(|m| m.0 == p.tick)
                    .and_then(|i| measured_at.drain(..=i).next_back())
                else {
                    c.go(
                        now,
                        LoopState::Faulted,
                        format!("a frame for tick {} nobody asked for", p.tick),
                    );
                    break 'ticks;
                };
                c.samples.capture.push(p.capture_ms + state_ms);
                c.samples.processing.push(p.processing_ms);
                timing.observed_tick = Some(p.tick);
                timing.frame_age_ms = Some(age as f64 / 1e6);
                if !virtual_clock {
                    timing.capture_ms = Some(p.capture_ms + state_ms);
                    timing.processing_ms = Some(p.processing_ms);
                }
                c.stamps.push(p.stamp_ns);
                let frame = p.frame;
                c.logged(|| LogRecord::Frame(t_obs, frame));
                c.logged(|| LogRecord::Observation {
                    t_ns: t_obs,
                    handled_ns: now,
                    tick: p.tick,
                    seq: p.seq,
                    cloud: p.cloud.clone(),
                    state: state.clone(),
                    row: row.clone(),
                });
                c.progress.offer_preview(p.tick, &p.cloud);
                let obs = Observation {
                    tick: p.tick,
                    cloud: &p.cloud,
                    state: &row,
                };
                if let Err(e) = inference.observe(&obs, &mut c.samples) {
                    c.go(now, LoopState::Faulted, format!("policy: {e}"));
                    break 'ticks;
                }
                perception.recycle(p.cloud);
                if inference.done() && c.queue.is_empty() && in_flight.is_none() {
                    c.go(now, LoopState::Stopped, "the policy is done");
                    break 'ticks;
                }
                let future = c.queue.iter().filter(|k| k.t_ns > t_obs).count();
                if in_flight.is_none() && future <= c.cfg.replan_below && !inference.done() {
                    if let Err(e) = inference.predict(t_obs, &mut c.samples) {
                        c.go(now, LoopState::Faulted, format!("policy: {e}"));
                        break 'ticks;
                    }
                    c.out.predictions += 1;
                    in_flight = Some((p.tick, t_obs));
                }
            }
            match inference.poll(tau, &mut c.samples) {
                Err(e) => {
                    c.go(tau, LoopState::Faulted, format!("policy: {e}"));
                    break 'ticks;
                }
                Ok(Some(rows)) => {
                    let obs_tick = in_flight.take().map_or(tick, |f| f.0);
                    if c.accept(tau, now, obs_tick, &rows, ctx.layout).is_break() {
                        break 'ticks;
                    }
                }
                Ok(None) => {}
            }
            if let Some((obs_tick, started)) = in_flight
                && tau.saturating_sub(started) > budget_ns
            {
                c.go(
                    tau,
                    LoopState::Holding,
                    format!(
                        "inference over budget: the prediction for tick {obs_tick} has run {:.3} s (budget {:.3} s)",
                        tau.saturating_sub(started) as f64 / 1e9,
                        c.cfg.inference_budget_s
                    ),
                );
                break 'ticks;
            }
            if c.servo(tau, now, ctx.rig, robot).is_break() {
                break 'ticks;
            }
            let servo_ms = ms_since(tw);
            c.samples.servo.push(servo_ms);
            servo_max_ms = servo_max_ms.max(servo_ms);
            control_ms += servo_ms;
        }
        c.samples.control.push(control_ms);
        if !virtual_clock {
            timing.control_ms = Some(control_ms);
            timing.servo_max_ms = Some(servo_max_ms);
        }
        let t_last = t_tick + (servo_per_tick as u64 - 1) * servo_ns;
        c.logged(|| LogRecord::Timing(t_last, timing));
    }
    if c.state == LoopState::Running {
        c.go(clock.now_ns(), LoopState::Stopped, "max_ticks reached");
    }
    // a controlled stop whatever happened (the arm holds where it is)
    let _ = robot.stop();
    if let Some(e) = c.log_error.take() {
        return Err(e);
    }
    if let LogSink::Thread { dropped, .. } = c.log
        && dropped > 0
    {
        return Err(RuntimeError::Log(format!(
            "incomplete: {dropped} records dropped (its writer fell {LOG_BACKLOG} records behind: the disk is too slow)"
        )));
    }
    let s = &c.samples;
    let mut out = c.out;
    out.state = c.state;
    out.transitions = c.transitions;
    out.timings = StageTimings {
        capture_ms: Percentiles::of(&s.capture),
        processing_ms: Percentiles::of(&s.processing),
        observe_ms: Percentiles::of(&s.observe),
        predict_ms: Percentiles::of(&s.predict),
        servo_ms: Percentiles::of(&s.servo),
        control_ms: Percentiles::of(&s.control),
        command_ms: Percentiles::of(&s.driver),
        inference_ms: Percentiles::of(&s.inference),
        obs_to_command_ms: Percentiles::of(&s.obs_to_command),
    };
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x: f64, w: f64) -> Vec<(Isometry3<f64>, f64)> {
        vec![(Isometry3::translation(x, 0.0, 0.0), w)]
    }

    #[test]
    fn ensembling_is_acts_weighted_mean() {
        // three predictions of one time: 0, then 1, then 1, with m = ln 2:
        // weights 1, 1/2, 1/4, so the mean is (1/2 + 1/4) / (7/4) = 3/7
        let m = std::f64::consts::LN_2;
        let mut f = Keypoint {
            t_ns: 5,
            arms: at(1.0, 0.08),
            merged: 1,
            weight: 1.0,
        };
        ensemble(&mut f, (at(0.0, 0.0), 1, 1.0), m);
        assert!((f.arms[0].0.translation.x - 1.0 / 3.0).abs() < 1e-12);
        assert!((f.arms[0].1 - 0.08 / 3.0).abs() < 1e-12);
        assert_eq!(f.merged, 2);
        assert!((f.weight - 1.5).abs() < 1e-12);
        let prev = f.clone();
        let mut g = Keypoint {
            arms: at(1.0, 0.08),
            ..prev.clone()
        };
        ensemble(&mut g, (prev.arms, prev.merged, prev.weight), m);
        assert!(
            (g.arms[0].0.translation.x - 3.0 / 7.0).abs() < 1e-12,
            "{g:?}"
        );
        assert_eq!(g.merged, 3);
        assert!((g.weight - 1.75).abs() < 1e-12);
        // m = 0: the plain mean
        let mut h = Keypoint {
            arms: at(3.0, 0.0),
            ..prev
        };
        ensemble(&mut h, (at(0.0, 0.0), 2, 2.0), 0.0);
        assert!((h.arms[0].0.translation.x - 1.0).abs() < 1e-12);
    }

    #[test]
    fn progress_counts_resets_and_hands_each_preview_once() {
        let p = Progress::new();
        let cloud = PointCloud::from_xyz(vec![glam::Vec3::new(0.0, 0.0, 1.0); 3]);
        // off by default: nothing kept
        p.offer_preview(0, &cloud);
        assert!(p.take_preview().is_none());
        p.enable_preview();
        p.offer_preview(4, &cloud);
        let (tick, xyz) = p.take_preview().unwrap();
        assert_eq!((tick, xyz.len()), (4, 3));
        assert!(p.take_preview().is_none(), "each cloud once");
        p.set_tick(7);
        p.set_state(LoopState::Holding);
        assert!(p.first_command_at().is_none() && p.first_chunk_command_at().is_none());
        p.command_sent();
        let first = p.first_command_at().unwrap();
        p.command_sent();
        assert_eq!(
            p.first_command_at(),
            Some(first),
            "the first stays the first"
        );
        p.chunk_command_sent();
        let chunk = p.first_chunk_command_at().unwrap();
        p.chunk_command_sent();
        assert_eq!(p.first_chunk_command_at(), Some(chunk));
        assert!(chunk >= first);
        assert_eq!(
            (p.ticks(), p.commands(), p.state()),
            (7, 2, LoopState::Holding)
        );
        for s in [
            LoopState::Idle,
            LoopState::Running,
            LoopState::Stopped,
            LoopState::Faulted,
        ] {
            p.set_state(s);
            assert_eq!(p.state(), s);
        }
        p.offer_preview(9, &cloud);
        p.reset();
        assert_eq!(
            (p.ticks(), p.commands(), p.state()),
            (0, 0, LoopState::Idle)
        );
        assert!(p.first_command_at().is_none() && p.first_chunk_command_at().is_none());
        assert!(p.take_preview().is_none(), "no cloud of the last episode");
        // clones share it
        let q = p.clone();
        q.set_tick(3);
        assert_eq!(p.ticks(), 3);
    }
}
