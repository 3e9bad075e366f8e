//! The `sim` backend: the kinematic world of [`crate::sim`] (its depth
//! renderer, sensor model and grasp model) behind the driver traits, on a
//! [`super::VirtualClock`]. A camera frame renders the world as it is at the
//! clock's time; a robot command moves it one servo period (joint targets
//! directly, TCP targets through the arm's IK). [`SimProbe`] gives what
//! only a simulator knows (object poses, task success) to the expert
//! policy and to evaluation; the loop itself never uses it.

use std::sync::{Arc, Mutex, MutexGuard};

use nalgebra::Isometry3;

use super::{
    ArmCommand, ArmTarget, CameraDriver, CameraFrame, CameraInfo, Clock, DriverError, Lifecycle,
    RobotDriver, RobotMode, RobotState,
};
use crate::camera::DepthImage;
use crate::robot::Rig;
use crate::sim::episode::Episode;
use crate::sim::raster::{RenderTarget, TriangleSoup, render};
use crate::sim::sensor::SensorModel;
use crate::sim::task::{TablePose, TaskSpec};
use crate::sim::world::RENDER_NEAR_M;

/// Faults the sim backend injects on request (each test of the loop's
/// watchdogs turns one on).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimFaults {
    /// From this frame sequence number on, the camera returns
    /// [`DriverError::Timeout`] (a stalled stream).
    pub camera_stall_from_seq: Option<u64>,
    /// From this time on (virtual nanoseconds) the robot answers
    /// [`DriverError::Disconnected`].
    pub robot_disconnect_at_ns: Option<u64>,
    /// The frame with this sequence number is all NaN, in metres (what a
    /// float depth stream sends when the sensor saw nothing).
    pub nan_frame_at_seq: Option<u64>,
}

struct Shared {
    episode: Episode,
    cam: usize,
    info: CameraInfo,
    sensor: SensorModel,
    soup: TriangleSoup,
    target: RenderTarget,
    seed: u64,
    seq: u64,
    clock: Box<dyn Clock>,
    faults: SimFaults,
    camera: Lifecycle,
    robot: Lifecycle,
    /// Servo steps executed (the frame index of the episode's errors).
    steps: usize,
}

fn lock(s: &Arc<Mutex<Shared>>) -> MutexGuard<'_, Shared> {
    // a panic elsewhere cannot leave the kinematic state half-updated in a
    // way that matters more than stopping: take it as it is
    s.lock().unwrap_or_else(|p| p.into_inner())
}

/// The sim camera (one rig camera).
pub struct SimCamera(Arc<Mutex<Shared>>, String);

/// The sim robot (every arm of the rig).
pub struct SimRobot(Arc<Mutex<Shared>>, String, f64);

/// Privileged access to the sim world (for the expert policy and evaluation only).
#[derive(Clone)]
pub struct SimProbe(Arc<Mutex<Shared>>);

/// Builds the sim backend.
#[derive(Debug, Clone)]
pub struct SimBackend {
    /// The task.
    pub task: TaskSpec,
    /// The rig.
    pub rig: Rig,
    /// One table pose per task object.
    pub layout: Vec<TablePose>,
    /// The rig camera the loop sees through.
    pub camera: String,
    /// The sensor model (its range is replaced by the camera profile's).
    pub sensor: SensorModel,
    /// Seed of the sensor noise.
    pub seed: u64,
    /// The servo rate the robot expects (Hz).
    pub servo_hz: f64,
    /// The camera's frame rate (Hz).
    pub camera_hz: f64,
    /// Injected faults.
    pub faults: SimFaults,
    /// The mobile base's pose in the world (`None`: the default dock).
    pub world_from_mobile_base: Option<Isometry3<f64>>,
}

impl SimBackend {
    /// The task at `layout` on `rig`, seen through `camera`, commanded at
    /// `servo_hz`; the default sensor model, camera at 30 Hz, no faults.
    pub fn new(
        task: TaskSpec,
        rig: Rig,
        layout: Vec<TablePose>,
        camera: &str,
        servo_hz: f64,
    ) -> Self {
        Self {
            task,
            rig,
            layout,
            camera: camera.into(),
            sensor: SensorModel::default(),
            seed: 0,
            servo_hz,
            camera_hz: 30.0,
            faults: SimFaults::default(),
            world_from_mobile_base: None,
        }
    }

    /// The drivers and the probe, sharing one world and `clock` (a
    /// [`super::VirtualClock`] shared with the loop, or a [`super::WallClock`]
    /// clone to run the sim in real time).
    pub fn build(
        self,
        clock: impl Clock + 'static,
    ) -> Result<(SimCamera, SimRobot, SimProbe), DriverError> {
        let device = |why: String| DriverError::Refused {
            device: "sim".into(),
            why,
        };
        let cam = self
            .rig
            .camera_index(&self.camera)
            .map_err(|e| device(format!("rig {}: {e}", self.rig.name)))?;
        let profile = self.rig.cameras[cam].profile.clone();
        let k = profile.intrinsics;
        let episode = match self.world_from_mobile_base {
            Some(b) => Episode::with_base(self.task, self.rig, &self.layout, b),
            None => Episode::new(self.task, self.rig, &self.layout),
        }
        .map_err(|e| device(e.to_string()))?;
        let shared = Shared {
            episode,
            cam,
            info: CameraInfo {
                name: self.camera.clone(),
                profile: profile.name.clone(),
                intrinsics: k,
                rate_hz: self.camera_hz,
            },
            sensor: SensorModel {
                range: profile.depth_range,
                ..self.sensor
            },
            soup: TriangleSoup::default(),
            target: RenderTarget::new(k.width, k.height),
            seed: self.seed,
            seq: 0,
            clock: Box::new(clock),
            faults: self.faults,
            camera: Lifecycle::Unconfigured,
            robot: Lifecycle::Unconfigured,
            steps: 0,
        };
        let s = Arc::new(Mutex::new(shared));
        Ok((
            SimCamera(s.clone(), format!("sim camera {}", self.camera)),
            SimRobot(s.clone(), "sim robot".into(), self.servo_hz),
            SimProbe(s),
        ))
    }
}

impl CameraDriver for SimCamera {
    fn name(&self) -> &str {
        &self.1
    }

    fn start(&mut self) -> Result<CameraInfo, DriverError> {
        let mut s = lock(&self.0);
        if s.camera != Lifecycle::Unconfigured && s.camera != Lifecycle::Stopped {
            return Err(DriverError::Lifecycle {
                device: self.1.clone(),
                call: "start",
                state: s.camera,
            });
        }
        s.camera = Lifecycle::Active;
        Ok(s.info.clone())
    }

    fn next_frame(&mut self) -> Result<CameraFrame, DriverError> {
        let refused = |why: String| DriverError::Refused {
            device: "sim camera".into(),
            why,
        };
        // the scene's triangles are taken under the lock (the world as it
        // is now: the frame's stamp); rasterizing and the sensor model run
        // outside it, so that the robot is commanded meanwhile, as a real
        // camera does not stop a real arm
        let (mut soup, mut target, cam_from_world, k, sensor, noise, seq, stamp_ns, nan) = {
            let s = &mut *lock(&self.0);
            if s.camera != Lifecycle::Active {
                return Err(DriverError::Lifecycle {
                    device: self.1.clone(),
                    call: "next_frame",
                    state: s.camera,
                });
            }
            if s.faults.camera_stall_from_seq.is_some_and(|k| s.seq >= k) {
                return Err(DriverError::Timeout {
                    device: self.1.clone(),
                    waited_ms: (1000.0 / s.info.rate_hz) as u64 * 3,
                });
            }
            let world_from_cam = s
                .episode
                .robot()
                .world_from_cam(s.cam)
                .map_err(|e| refused(e.to_string()))?;
            let mut soup = std::mem::take(&mut s.soup);
            s.episode
                .world()
                .triangles(&mut soup)
                .map_err(|e| refused(e.to_string()))?;
            let seq = s.seq;
            s.seq += 1;
            let k = s.info.intrinsics;
            let target = std::mem::replace(&mut s.target, RenderTarget::new(0, 0));
            (
                soup,
                target,
                world_from_cam.inverse(),
                k,
                s.sensor,
                s.seed.wrapping_mul(1_000_003).wrapping_add(seq),
                seq,
                s.clock.now_ns(),
                s.faults.nan_frame_at_seq == Some(seq),
            )
        };
        render(&soup, &cam_from_world, &k, RENDER_NEAR_M, &mut target);
        let depth = if nan {
            DepthImage::Metres {
                width: k.width,
                height: k.height,
                data: vec![f32::NAN; (k.width * k.height) as usize],
            }
        } else {
            DepthImage::Millimetres {
                width: k.width,
                height: k.height,
                data: sensor.capture_mm(&target, noise),
            }
        };
        let colour = Some(target.rgb.clone());
        soup.clear();
        let s = &mut *lock(&self.0);
        s.soup = soup;
        s.target = target;
        Ok(CameraFrame {
            seq,
            stamp_ns,
            depth,
            colour,
        })
    }

    fn stop(&mut self) -> Result<(), DriverError> {
        let mut s = lock(&self.0);
        s.camera = Lifecycle::Stopped;
        Ok(())
    }
}

impl SimRobot {
    fn check(&self, s: &Shared, call: &'static str, want: &[Lifecycle]) -> Result<(), DriverError> {
        if let Some(t) = s.faults.robot_disconnect_at_ns
            && s.clock.now_ns() >= t
        {
            return Err(DriverError::Disconnected {
                device: self.1.clone(),
                why: "the link went down (injected fault)".into(),
            });
        }
        if !want.contains(&s.robot) {
            return Err(DriverError::Lifecycle {
                device: self.1.clone(),
                call,
                state: s.robot,
            });
        }
        Ok(())
    }
}

impl RobotDriver for SimRobot {
    fn name(&self) -> &str {
        &self.1
    }

    fn servo_hz(&self) -> f64 {
        self.2
    }

    fn lifecycle(&self) -> Lifecycle {
        lock(&self.0).robot
    }

    fn connect(&mut self) -> Result<(), DriverError> {
        let mut s = lock(&self.0);
        self.check(&s, "connect", &[Lifecycle::Unconfigured])?;
        s.robot = Lifecycle::Connected;
        Ok(())
    }

    fn activate(&mut self) -> Result<(), DriverError> {
        let mut s = lock(&self.0);
        self.check(&s, "activate", &[Lifecycle::Connected, Lifecycle::Stopped])?;
        s.robot = Lifecycle::Active;
        Ok(())
    }

    fn state(&mut self) -> Result<RobotState, DriverError> {
        let s = lock(&self.0);
        self.check(
            &s,
            "state",
            &[Lifecycle::Connected, Lifecycle::Active, Lifecycle::Stopped],
        )?;
        let r = s.episode.robot();
        let mode = if s.robot == Lifecycle::Active {
            RobotMode::Running
        } else {
            RobotMode::Idle
        };
        RobotState::from_joints(&r.rig, &r.q, &r.width, s.clock.now_ns(), mode).map_err(|why| {
            DriverError::Refused {
                device: self.1.clone(),
                why,
            }
        })
    }

    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
        let s = &mut *lock(&self.0);
        self.check(s, "command", &[Lifecycle::Active])?;
        let refused = |why: String| DriverError::Refused {
            device: self.1.clone(),
            why,
        };
        let frame = s.steps;
        let widths: Vec<f64> = arms.iter().map(|a| a.gripper_width).collect();
        let joints: Option<Vec<Vec<f64>>> = arms
            .iter()
            .map(|a| match &a.target {
                ArmTarget::Joints(q) => Some(q.clone()),
                ArmTarget::Tcp(_) => None,
            })
            .collect();
        let r = match joints {
            Some(q) => s.episode.step_joints(frame, &q, &widths),
            None => {
                let mut cmds: Vec<(Isometry3<f64>, f64)> = Vec::with_capacity(arms.len());
                for (k, a) in arms.iter().enumerate() {
                    let world_from_base = s.episode.robot().world_from_arm_base(k);
                    let base_from_ee = match &a.target {
                        ArmTarget::Tcp(p) => *p,
                        ArmTarget::Joints(q) => s.episode.robot().rig.arms[k]
                            .chain
                            .fk(q)
                            .map_err(|e| refused(e.to_string()))?,
                    };
                    cmds.push((world_from_base * base_from_ee, a.gripper_width));
                }
                s.episode.step_all(frame, &cmds)
            }
        };
        s.steps += 1;
        r.map_err(|e| refused(e.to_string()))
    }

    fn stop(&mut self) -> Result<(), DriverError> {
        let mut s = lock(&self.0);
        self.check(&s, "stop", &[Lifecycle::Active, Lifecycle::Stopped])?;
        s.robot = Lifecycle::Stopped;
        Ok(())
    }

    fn deactivate(&mut self) -> Result<(), DriverError> {
        let mut s = lock(&self.0);
        s.robot = Lifecycle::Finalized;
        Ok(())
    }
}

impl SimProbe {
    /// Whether the task's success predicate holds now.
    pub fn succeeded(&self) -> bool {
        lock(&self.0).episode.succeeded()
    }

    /// `world_from_obj` of every task object, id order.
    pub fn object_poses(&self) -> Vec<Isometry3<f64>> {
        lock(&self.0).episode.object_poses()
    }

    /// `world_from_base` of every arm.
    pub fn world_from_arm_bases(&self) -> Vec<Isometry3<f64>> {
        let s = lock(&self.0);
        (0..s.episode.arm_count())
            .map(|k| s.episode.robot().world_from_arm_base(k))
            .collect()
    }

    /// The task.
    pub fn task(&self) -> TaskSpec {
        lock(&self.0).episode.task.clone()
    }

    /// `world_from_ee` and gripper width of every arm now.
    pub fn tcps(&self) -> Result<Vec<(Isometry3<f64>, f64)>, DriverError> {
        let s = lock(&self.0);
        let r = s.episode.robot();
        (0..s.episode.arm_count())
            .map(|k| {
                r.world_from_ee(k)
                    .map(|p| (p, r.width[k]))
                    .map_err(|e| DriverError::Refused {
                        device: "sim".into(),
                        why: e.to_string(),
                    })
            })
            .collect()
    }

    /// Moves the arms as a person's hand does (freedrive, another
    /// teleoperation program): each TCP to its `world_from_ee` with the
    /// gripper at its width (metres), whatever the robot driver's lifecycle;
    /// the sim's grasp model applies. One call is one servo step.
    pub fn hand_guide(&self, world_from_ee: &[(Isometry3<f64>, f64)]) -> Result<(), DriverError> {
        let s = &mut *lock(&self.0);
        let frame = s.steps;
        s.steps += 1;
        s.episode
            .step_all(frame, world_from_ee)
            .map_err(|e| DriverError::Refused {
                device: "sim hand".into(),
                why: e.to_string(),
            })
    }

    /// Moves the arms by hand to joints `q` (per arm, chain order, radians)
    /// with the grippers at `widths` (metres), in steps the sim accepts.
    pub fn hand_guide_joints(&self, q: &[Vec<f64>], widths: &[f64]) -> Result<(), DriverError> {
        let s = &mut *lock(&self.0);
        let refused = |why: String| DriverError::Refused {
            device: "sim hand".into(),
            why,
        };
        let from = s.episode.robot().q.clone();
        if from.len() != q.len() || from.iter().zip(q).any(|(a, b)| a.len() != b.len()) {
            return Err(refused(format!(
                "joints for {} arms of the wrong size",
                q.len()
            )));
        }
        let span = from
            .iter()
            .zip(q)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
            .fold(0.0_f64, f64::max);
        let step = 0.5 * s.episode.max_joint_step;
        let n = (span / step).ceil().max(1.0) as usize;
        for i in 1..=n {
            let f = i as f64 / n as f64;
            let qi: Vec<Vec<f64>> = from
                .iter()
                .zip(q)
                .map(|(a, b)| a.iter().zip(b).map(|(x, y)| x + f * (y - x)).collect())
                .collect();
            let frame = s.steps;
            s.steps += 1;
            s.episode
                .step_joints(frame, &qi, widths)
                .map_err(|e| refused(e.to_string()))?;
        }
        Ok(())
    }

    /// Takes every task object off the table (the empty-scene capture).
    pub fn clear_objects(&self) {
        lock(&self.0).episode.clear_objects();
    }

    /// The mobile base's pose in the world now (`world_from_mobile_base`)
    /// and the lift position (metres).
    pub fn world_from_mobile_base(&self) -> (Isometry3<f64>, f64) {
        let s = lock(&self.0);
        let r = s.episode.robot();
        (r.world_from_mobile_base, r.lift)
    }

    /// The rig's arm names, rig order.
    pub fn arm_names(&self) -> Vec<String> {
        lock(&self.0)
            .episode
            .robot()
            .rig
            .arms
            .iter()
            .map(|a| a.name.clone())
            .collect()
    }
}
