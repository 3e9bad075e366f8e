//! Deploy configuration files (`configs/deploy/*.toml`): the task, camera,
//! policy, backend, clock, rates, thresholds and safety limits of
//! `r2rgen deploy`, as one TOML file. Every field is optional (the
//! defaults are [`DeployConfig::default`], which is what
//! `configs/deploy/ur5e.toml` spells out); an unknown field is refused, and
//! every error names the file and the field.
//!
//! ```toml
//! task = "place_bottle"        # built-in task name or a task TOML
//! rig = "ur5e"                 # must be the task's robot (a check)
//! camera = "exterior"          # default: the task's first camera
//! policy = "expert"            # or an iDP3 model directory
//! backend = "sim"
//! clock = "virtual"            # or "wall": real time, threads for perception and inference
//! servo_hz = 500.0             # default: 500 for a UR e-Series, 200 for a PiPER
//!
//! [loop]
//! rate_hz = 5.0
//! merge = "latest_only"        # or "ensemble" (with ensemble_m)
//!
//! [limits]
//! reach_m = 1.2                # or one [[limits.box]] per arm
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{LoopConfig, Merge, SafetyLimits};
use crate::robot::Rig;

/// A deploy config that cannot be used; names the file and the field.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {field}: {why}")]
pub struct ConfigError {
    /// The file (`<built-in>` for the defaults).
    pub path: PathBuf,
    /// The field (`toml` for a syntax or schema error, which names its own).
    pub field: String,
    /// Why.
    pub why: String,
}

/// Which clock the loop runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ClockKind {
    /// Simulated time: deterministic, as fast as the computer allows
    /// (inference latency simulated by `loop.inference_latency_ms`).
    Virtual,
    /// Real time: perception and inference on their own threads.
    Wall,
}

/// The merge rule's name in a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MergeKind {
    /// [`Merge::LatestOnly`].
    LatestOnly,
    /// [`Merge::Ensemble`] with `ensemble_m`.
    Ensemble,
}

/// The `[loop]` table: rates and thresholds.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopSection {
    /// Policy rate (Hz).
    pub rate_hz: f64,
    /// A prediction starts when at most this many future rows are queued.
    pub replan_below: usize,
    /// Simulated inference time on the virtual clock (milliseconds).
    pub inference_latency_ms: f64,
    /// A prediction running longer holds the arm (milliseconds).
    pub inference_budget_ms: f64,
    /// Latency-aware splicing of chunks.
    pub splice: bool,
    /// The merge rule.
    pub merge: MergeKind,
    /// Temporal ensembling's decay `m`.
    pub ensemble_m: f64,
    /// Longest episode (ticks).
    pub max_ticks: usize,
    /// A frame older than this holds the arm (milliseconds).
    pub max_frame_age_ms: f64,
    /// SCHED_FIFO priority of the control thread on the wall clock, 1 to
    /// 99; 0 (default) runs it at normal priority. Refused by the OS (no
    /// CAP_SYS_NICE or rtprio limit), the loop says so and runs anyway.
    pub realtime_priority: u8,
    /// Lock the process's memory (mlockall) while an episode runs on the
    /// wall clock: no page fault in the servo stream.
    pub lock_memory: bool,
}

impl Default for LoopSection {
    fn default() -> Self {
        Self {
            rate_hz: 5.0,
            replan_below: 2,
            inference_latency_ms: 150.0,
            inference_budget_ms: 1000.0,
            splice: true,
            merge: MergeKind::LatestOnly,
            ensemble_m: 0.01,
            max_ticks: 600,
            max_frame_age_ms: 100.0,
            realtime_priority: 0,
            lock_memory: false,
        }
    }
}

/// One arm's workspace box in its base frame (metres).
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct BoxLimits {
    /// Min corner.
    pub min: [f64; 3],
    /// Max corner.
    pub max: [f64; 3],
}

/// The `[limits]` table: the safety filter's limits.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsSection {
    /// A box of ± this around each arm base (z from −reach/2), metres;
    /// ignored where `box` is given.
    pub reach_m: f64,
    /// One box per arm, rig order.
    #[serde(rename = "box")]
    pub boxes: Vec<BoxLimits>,
    /// Largest TCP speed (m/s).
    pub max_tcp_speed: f64,
    /// Largest joint speed (rad/s); default π (180°/s) or the rig's
    /// fastest URDF joint limit where that is lower, and never above it.
    pub max_joint_speed: f64,
    /// Largest TCP distance between consecutive rows (metres).
    pub max_row_step_m: f64,
}

impl Default for LimitsSection {
    fn default() -> Self {
        Self {
            reach_m: 1.2,
            boxes: Vec::new(),
            max_tcp_speed: 1.0,
            max_joint_speed: std::f64::consts::PI,
            max_row_step_m: 0.2,
        }
    }
}

/// The `[hardware]` table: where a hardware backend's devices are.
#[derive(Debug, Clone, PartialEq, Default, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct HardwareSection {
    /// ur5e: the controller, `HOST` or `HOST:RTDE_PORT` (RTDE 30004,
    /// script 30003, dashboard 29999 on that host).
    pub host: Option<String>,
    /// ur5e: the controller's script port when it is not 30003 (URSim
    /// in a container with remapped ports).
    pub script_port: Option<u16>,
    /// ur5e: the controller's dashboard port when it is not 29999.
    pub dashboard_port: Option<u16>,
    /// ur5e: the WSG-50, `HOST` or `HOST:PORT` (default: `host`'s host, port 1000).
    pub gripper: Option<String>,
    /// piper / dual_piper: one CAN interface per arm, rig order.
    pub can: Vec<String>,
    /// The camera service (iceoryx2) the frames come from (default
    /// `r2rgen/camera/<camera>`).
    pub camera_service: Option<String>,
    /// iceoryx2 root directory of the camera service (default `/tmp/iceoryx2`).
    pub iox_root: Option<String>,
    /// iceoryx2 shared-memory file prefix of the camera service (default `iox2_`).
    pub iox_prefix: Option<String>,
    /// Run the real driver over its wire protocol against the built-in
    /// fakes, the sim world behind them and the sim camera in front.
    pub fake: bool,
}

/// A deploy configuration (see the module documentation).
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeployConfig {
    /// Task: a built-in name or a task TOML.
    pub task: String,
    /// The rig; when given, it must be the task's robot.
    pub rig: Option<String>,
    /// The camera the policy sees through (default: the task's first).
    pub camera: Option<String>,
    /// `expert` or an iDP3 model directory.
    pub policy: String,
    /// The backend: `sim`, or a rig's drivers (`ur5e`, `piper`, `dual_piper`).
    pub backend: String,
    /// The hardware backend's devices.
    pub hardware: HardwareSection,
    /// The clock.
    pub clock: ClockKind,
    /// Episodes (each from a layout sampled from the seed).
    pub episodes: usize,
    /// Seed of layouts, sensor noise and the policy's sampler.
    pub seed: u64,
    /// Rotation representation of the rows (`rotvec_home`, `rot6d`, `quat`);
    /// unset: the model's (policy.json `rotation`, else the one whose row
    /// width is its `state_dim`), `rotvec_home` for the expert.
    pub rotation: Option<String>,
    /// Rows per expert chunk (Ta).
    pub chunk: usize,
    /// Intra-op threads of an iDP3 model.
    pub threads: usize,
    /// UNet weights of an iDP3 model: `f16` (r2rgen's native half-precision
    /// UNet, checked against float32 at load) or `f32` (the float32 graph),
    /// `int8` / `int4` (weight-only graphs).
    pub precision: String,
    /// Where onnxruntime runs an iDP3 model: `cpu`, `cuda[:N]` or
    /// `tensorrt[:N]` (the onnxruntime-gpu build; on a GPU the precision
    /// is a graph's: `f32`, `int8` or `int4`).
    pub device: String,
    /// The driver's servo rate (Hz); default by rig.
    pub servo_hz: Option<f64>,
    /// Rates and thresholds.
    #[serde(rename = "loop")]
    pub loop_: LoopSection,
    /// Safety limits.
    pub limits: LimitsSection,
}

impl Default for DeployConfig {
    fn default() -> Self {
        Self {
            task: "place_bottle".into(),
            rig: None,
            camera: None,
            policy: "expert".into(),
            backend: "sim".into(),
            hardware: HardwareSection::default(),
            clock: ClockKind::Virtual,
            episodes: 3,
            seed: 0,
            rotation: None,
            chunk: 8,
            threads: 2,
            precision: "f16".into(),
            device: "cpu".into(),
            servo_hz: None,
            loop_: LoopSection::default(),
            limits: LimitsSection::default(),
        }
    }
}

/// Highest policy rate (Hz) a config may ask for: ACT-style policies run at 50.
pub const MAX_RATE_HZ: f64 = 100.0;
/// Lowest policy rate (Hz): a slower loop is a paused one.
pub const MIN_RATE_HZ: f64 = 0.5;
/// Highest servo rate (Hz): UR e-Series RTDE streams at 500, a PiPER's CAN loop at about 200.
pub const MAX_SERVO_HZ: f64 = 2000.0;
/// Longest budget, frame age or simulated latency (ms): a minute.
pub const MAX_WAIT_MS: f64 = 60_000.0;
/// Largest temporal-ensembling decay `m` (ACT: 0.01; at 100 older rows weigh nothing).
pub const MAX_ENSEMBLE_M: f64 = 100.0;
/// Longest episode (ticks): 55 hours at 5 Hz.
pub const MAX_TICKS: usize = 1_000_000;

/// What a rig can physically do, the ceiling of the limits a config may set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigBounds {
    /// The longest arm's length base to TCP (metres): the sum of its
    /// chain's link offsets, at least its reach.
    pub length_m: f64,
    /// The fastest revolute joint's URDF velocity limit (rad/s; 2π where no
    /// URDF gives one).
    pub joint_speed: f64,
    /// The fastest a TCP can move: `length_m · joint_speed` (m/s).
    pub tcp_speed: f64,
}

impl RigBounds {
    /// The bounds of `rig`'s arms.
    pub fn of(rig: &Rig) -> Self {
        let mut length_m: f64 = 0.0;
        let mut joint_speed: f64 = 0.0;
        for arm in &rig.arms {
            let c = &arm.chain;
            let len: f64 = c
                .joints
                .iter()
                .map(|j| j.prev_from_joint.translation.vector.norm())
                .sum::<f64>()
                + c.last_from_tip.translation.vector.norm();
            length_m = length_m.max(len);
            for j in &c.joints {
                if j.kind == crate::robot::JointKind::Revolute && j.velocity.is_finite() {
                    joint_speed = joint_speed.max(j.velocity);
                }
            }
        }
        if joint_speed <= 0.0 {
            joint_speed = std::f64::consts::TAU;
        }
        Self {
            length_m,
            joint_speed,
            tcp_speed: length_m * joint_speed,
        }
    }
}

impl DeployConfig {
    /// Reads `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = crate::fsutil::read_text(path).map_err(|e| ConfigError {
            path: path.into(),
            field: "file".into(),
            why: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// Parses `text` (read from `path`, for errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError {
            path: path.into(),
            field: "toml".into(),
            why: e.to_string().trim_end().replace('\n', " "),
        })
    }

    /// The servo rate for `rig`: the file's, else 200 Hz for a PiPER rig
    /// (its CAN control loop) and 500 Hz otherwise (UR e-Series RTDE).
    pub fn servo_hz(&self, rig: &Rig) -> f64 {
        self.servo_hz.unwrap_or(if rig.name.contains("piper") {
            200.0
        } else {
            500.0
        })
    }

    /// The loop's configuration for `rig`, every value checked (`path`
    /// names the file in errors).
    pub fn loop_config(&self, rig: &Rig, path: &Path) -> Result<LoopConfig, ConfigError> {
        let bad = |field: &str, why: String| ConfigError {
            path: path.into(),
            field: field.into(),
            why,
        };
        let l = &self.loop_;
        let m = &self.limits;
        for (field, v) in [
            ("loop.rate_hz", l.rate_hz),
            ("loop.inference_budget_ms", l.inference_budget_ms),
            ("loop.max_frame_age_ms", l.max_frame_age_ms),
            ("limits.reach_m", m.reach_m),
            ("limits.max_tcp_speed", m.max_tcp_speed),
            ("limits.max_joint_speed", m.max_joint_speed),
            ("limits.max_row_step_m", m.max_row_step_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(field, format!("{v} is not a positive number")));
            }
        }
        for (field, v) in [
            ("loop.inference_latency_ms", l.inference_latency_ms),
            ("loop.ensemble_m", l.ensemble_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(field, format!("{v} is not 0 or more")));
            }
        }
        if l.realtime_priority > 99 {
            return Err(bad(
                "loop.realtime_priority",
                format!(
                    "{}: SCHED_FIFO priorities are 1 to 99 (0: normal scheduling)",
                    l.realtime_priority
                ),
            ));
        }
        if l.max_ticks == 0 {
            return Err(bad("loop.max_ticks", "0: need at least 1".into()));
        }
        if !(MIN_RATE_HZ..=MAX_RATE_HZ).contains(&l.rate_hz) {
            return Err(bad(
                "loop.rate_hz",
                format!(
                    "{} is outside {MIN_RATE_HZ}..{MAX_RATE_HZ} Hz (a policy rate; iDP3 runs at 5)",
                    l.rate_hz
                ),
            ));
        }
        if let Some(hz) = self.servo_hz
            && !(hz.is_finite() && hz >= l.rate_hz)
        {
            return Err(bad(
                "servo_hz",
                format!(
                    "{hz} is not a rate of at least loop.rate_hz ({})",
                    l.rate_hz
                ),
            ));
        }
        let b = RigBounds::of(rig);
        let servo = self.servo_hz(rig);
        // the built-in default (180°/s, the UR5e's) is capped at the rig's
        // own limit; a value the file sets must be within it
        let joint_speed = if m.max_joint_speed == LimitsSection::default().max_joint_speed {
            m.max_joint_speed.min(b.joint_speed)
        } else {
            m.max_joint_speed
        };
        for (field, v, hi, why) in [
            (
                "servo_hz",
                servo,
                MAX_SERVO_HZ,
                "Hz (UR e-Series RTDE: 500, PiPER CAN: about 200)".to_string(),
            ),
            (
                "loop.inference_budget_ms",
                l.inference_budget_ms,
                MAX_WAIT_MS,
                "ms".into(),
            ),
            (
                "loop.max_frame_age_ms",
                l.max_frame_age_ms,
                MAX_WAIT_MS,
                "ms".into(),
            ),
            (
                "loop.inference_latency_ms",
                l.inference_latency_ms,
                MAX_WAIT_MS,
                "ms".into(),
            ),
            (
                "loop.ensemble_m",
                l.ensemble_m,
                MAX_ENSEMBLE_M,
                "(ACT uses 0.01)".into(),
            ),
            (
                "loop.max_ticks",
                l.max_ticks as f64,
                MAX_TICKS as f64,
                "ticks".into(),
            ),
            (
                "limits.max_joint_speed",
                joint_speed,
                b.joint_speed,
                format!(
                    "rad/s, the fastest joint velocity limit in rig {}'s URDFs",
                    rig.name
                ),
            ),
            (
                "limits.max_tcp_speed",
                m.max_tcp_speed,
                b.tcp_speed,
                format!(
                    "m/s, the arm's length ({:.2} m) times its fastest joint ({:.2} rad/s)",
                    b.length_m, b.joint_speed
                ),
            ),
            (
                "limits.reach_m",
                m.reach_m,
                2.0 * b.length_m,
                format!(
                    "m, twice the arm's length base to TCP ({:.2} m)",
                    b.length_m
                ),
            ),
            (
                "limits.max_row_step_m",
                m.max_row_step_m,
                2.0 * b.length_m,
                format!(
                    "m, twice the arm's length base to TCP ({:.2} m)",
                    b.length_m
                ),
            ),
        ] {
            if v > hi {
                // whole bounds as they are, derived ones to the millimetre
                let hi = if hi.fract() == 0.0 {
                    format!("{hi}")
                } else {
                    format!("{hi:.3}")
                };
                return Err(bad(field, format!("{v} is above {hi} {why}")));
            }
        }

        let mut limits = SafetyLimits::for_rig(rig, m.reach_m);
        if !m.boxes.is_empty() {
            if m.boxes.len() != rig.arms.len() {
                return Err(bad(
                    "limits.box",
                    format!(
                        "{} boxes for the {} arms of rig {}",
                        m.boxes.len(),
                        rig.arms.len(),
                        rig.name
                    ),
                ));
            }
            let far = 2.0 * b.length_m;
            for (i, b) in m.boxes.iter().enumerate() {
                if !(0..3)
                    .all(|j| b.min[j].is_finite() && b.max[j].is_finite() && b.min[j] < b.max[j])
                {
                    return Err(bad(
                        &format!("limits.box[{i}]"),
                        format!("min {:?} is not below max {:?} on every axis", b.min, b.max),
                    ));
                }
                if b.min.iter().chain(&b.max).any(|v| v.abs() > far) {
                    return Err(bad(
                        &format!("limits.box[{i}]"),
                        format!(
                            "min {:?} / max {:?}: a corner farther than {far:.2} m (twice the arm's length) from the arm base",
                            b.min, b.max
                        ),
                    ));
                }
            }
            limits.box_min = m.boxes.iter().map(|b| b.min).collect();
            limits.box_max = m.boxes.iter().map(|b| b.max).collect();
        }
        limits.max_tcp_speed = m.max_tcp_speed;
        limits.max_joint_speed = joint_speed;
        limits.max_row_step_m = m.max_row_step_m;
        Ok(LoopConfig {
            rate_hz: l.rate_hz,
            replan_below: l.replan_below,
            inference_latency_s: l.inference_latency_ms / 1e3,
            inference_budget_s: l.inference_budget_ms / 1e3,
            splice: l.splice,
            merge: match l.merge {
                MergeKind::LatestOnly => Merge::LatestOnly,
                MergeKind::Ensemble => Merge::Ensemble { m: l.ensemble_m },
            },
            max_ticks: l.max_ticks,
            limits,
            max_frame_age_s: l.max_frame_age_ms / 1e3,
            realtime: (l.realtime_priority > 0 || l.lock_memory).then(|| {
                crate::runtime::realtime::Realtime {
                    priority: i32::from(l.realtime_priority),
                    lock_memory: l.lock_memory,
                }
            }),
        })
    }
}
