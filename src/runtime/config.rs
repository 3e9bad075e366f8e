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
    /// Largest joint speed (rad/s).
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
        if l.max_ticks == 0 {
            return Err(bad("loop.max_ticks", "0: need at least 1".into()));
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
            for (i, b) in m.boxes.iter().enumerate() {
                if !(0..3)
                    .all(|j| b.min[j].is_finite() && b.max[j].is_finite() && b.min[j] < b.max[j])
                {
                    return Err(bad(
                        &format!("limits.box[{i}]"),
                        format!("min {:?} is not below max {:?} on every axis", b.min, b.max),
                    ));
                }
            }
            limits.box_min = m.boxes.iter().map(|b| b.min).collect();
            limits.box_max = m.boxes.iter().map(|b| b.max).collect();
        }
        limits.max_tcp_speed = m.max_tcp_speed;
        limits.max_joint_speed = m.max_joint_speed;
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
        })
    }
}
