//! The runtime as a library: a builder taking boxed drivers, a policy and a
//! clock, so that another Rust program runs the deploy loop on its own
//! devices (`examples/embed_toy_robot.rs` is one such program).
//!
//! ```no_run
//! # use r2rgen::runtime::embed::Runtime;
//! # fn demo(camera: Box<dyn r2rgen::drivers::CameraDriver>,
//! #         robot: Box<dyn r2rgen::drivers::RobotDriver>,
//! #         policy: Box<dyn r2rgen::runtime::ChunkPolicy>) -> Result<(), Box<dyn std::error::Error>> {
//! let rig = r2rgen::robot::builtin_rig("ur5e")?;
//! let mut rt = Runtime::builder(rig, "exterior")
//!     .camera(camera)
//!     .robot(robot)
//!     .policy(policy)
//!     .build()?;
//! let stop = rt.stop_handle(); // stop it from another thread
//! let outcome = rt.run_episode()?;
//! # let _ = (stop, outcome); Ok(()) }
//! ```

use super::{ChunkPolicy, DeployLoop, EpisodeOutcome, LoopConfig, RuntimeError, StopHandle};
use crate::camera::CameraAwareProcessor;
use crate::dataset::{Rotation, StateLayout};
use crate::drivers::{CameraDriver, Clock, RobotDriver, WallClock};
use crate::robot::Rig;

/// Builds a [`Runtime`]; see the module documentation.
pub struct RuntimeBuilder {
    rig: Rig,
    camera_name: String,
    rotation: Rotation,
    config: Option<LoopConfig>,
    camera: Option<Box<dyn CameraDriver>>,
    robot: Option<Box<dyn RobotDriver>>,
    policy: Option<Box<dyn ChunkPolicy>>,
    clock: Option<Box<dyn Clock>>,
}

/// A deploy loop that owns its drivers, policy and clock.
pub struct Runtime {
    rig: Rig,
    layout: StateLayout,
    processor: Option<CameraAwareProcessor>,
    points: usize,
    config: LoopConfig,
    stop: StopHandle,
    camera: Box<dyn CameraDriver>,
    robot: Box<dyn RobotDriver>,
    policy: Box<dyn ChunkPolicy>,
    clock: Box<dyn Clock>,
}

impl Runtime {
    /// A builder for `rig`, the policy seeing through its camera `camera`
    /// (the camera's profile gives the processing: crop, voxel, points).
    pub fn builder(rig: Rig, camera: &str) -> RuntimeBuilder {
        RuntimeBuilder {
            rig,
            camera_name: camera.into(),
            rotation: Rotation::RotvecHome,
            config: None,
            camera: None,
            robot: None,
            policy: None,
            clock: None,
        }
    }

    /// Stops a running episode from any thread (within one servo period).
    pub fn stop_handle(&self) -> StopHandle {
        self.stop.clone()
    }

    /// The rig.
    pub fn rig(&self) -> &Rig {
        &self.rig
    }

    /// Runs one episode (see [`DeployLoop::run_episode`]); clears an old
    /// stop request first.
    pub fn run_episode(&mut self) -> Result<EpisodeOutcome, RuntimeError> {
        self.stop.clear();
        let processor = self.processor.take().ok_or_else(|| RuntimeError::Config {
            field: "processor",
            why: "lost by an earlier episode's panic".into(),
        })?;
        let mut lp = DeployLoop::new(
            self.config.clone(),
            &self.rig,
            self.layout.clone(),
            processor,
            self.points,
        );
        lp.stop = self.stop.clone();
        let out = lp.run_episode(
            self.camera.as_mut(),
            self.robot.as_mut(),
            self.policy.as_mut(),
            self.clock.as_mut(),
        );
        self.processor = Some(lp.processor);
        out
    }
}

impl RuntimeBuilder {
    /// The loop's configuration (default: [`LoopConfig::for_rig`]).
    pub fn config(mut self, config: LoopConfig) -> Self {
        self.config = Some(config);
        self
    }

    /// The rotation representation of the policy's rows (default `rotvec_home`).
    pub fn rotation(mut self, rotation: Rotation) -> Self {
        self.rotation = rotation;
        self
    }

    /// The camera driver (required).
    pub fn camera(mut self, camera: Box<dyn CameraDriver>) -> Self {
        self.camera = Some(camera);
        self
    }

    /// The robot driver (required).
    pub fn robot(mut self, robot: Box<dyn RobotDriver>) -> Self {
        self.robot = Some(robot);
        self
    }

    /// The policy (required).
    pub fn policy(mut self, policy: Box<dyn ChunkPolicy>) -> Self {
        self.policy = Some(policy);
        self
    }

    /// The clock (default: the wall clock, with perception and inference
    /// on their own threads).
    pub fn clock(mut self, clock: Box<dyn Clock>) -> Self {
        self.clock = Some(clock);
        self
    }

    /// The runtime, or the first missing or inconsistent part.
    pub fn build(self) -> Result<Runtime, RuntimeError> {
        let missing = |field: &'static str| RuntimeError::Config {
            field,
            why: "not given to the builder".into(),
        };
        let cam = self
            .rig
            .camera_index(&self.camera_name)
            .map_err(|e| RuntimeError::Config {
                field: "camera",
                why: e.to_string(),
            })?;
        let profile = &self.rig.cameras[cam].profile;
        let processing = profile.processing();
        let points = processing.points;
        let processor = CameraAwareProcessor::new(profile.intrinsics, processing).map_err(|e| {
            RuntimeError::Config {
                field: "camera profile",
                why: e.to_string(),
            }
        })?;
        let layout = StateLayout::for_rig(&self.rig, self.rotation);
        let config = self
            .config
            .unwrap_or_else(|| LoopConfig::for_rig(&self.rig));
        Ok(Runtime {
            layout,
            processor: Some(processor),
            points,
            config,
            stop: StopHandle::new(),
            camera: self.camera.ok_or_else(|| missing("camera"))?,
            robot: self.robot.ok_or_else(|| missing("robot"))?,
            policy: self.policy.ok_or_else(|| missing("policy"))?,
            clock: self.clock.unwrap_or_else(|| Box::new(WallClock::default())),
            rig: self.rig,
        })
    }
}
