//! Embedding the r2rgen deploy runtime in another program: a toy robot and
//! a toy camera of this program's own, behind the driver traits, a small
//! policy of its own, run by the runtime's loop (perception, splicing,
//! interpolation, IK, the safety filter, the state machine).
//!
//! `cargo run --release --example embed_toy_robot`

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use r2rgen::camera::{DepthImage, PinholeIntrinsics};
use r2rgen::drivers::{
    ArmCommand, ArmTarget, CameraDriver, CameraFrame, CameraInfo, Clock, DriverError, Lifecycle,
    RobotDriver, RobotMode, RobotState, VirtualClock,
};
use r2rgen::robot::{Rig, builtin_rig};
use r2rgen::runtime::embed::Runtime;
use r2rgen::runtime::{ChunkPolicy, LoopConfig, Observation, RuntimeError};

/// A robot that is wherever it was last commanded (a perfect servo).
struct ToyRobot {
    rig: Rig,
    q: Vec<Vec<f64>>,
    width: Vec<f64>,
    clock: VirtualClock,
    commands: Arc<AtomicU64>,
    lifecycle: Lifecycle,
}

impl RobotDriver for ToyRobot {
    fn name(&self) -> &str {
        "toy robot"
    }
    fn servo_hz(&self) -> f64 {
        500.0
    }
    fn lifecycle(&self) -> Lifecycle {
        self.lifecycle
    }
    fn connect(&mut self) -> Result<(), DriverError> {
        self.lifecycle = Lifecycle::Connected;
        Ok(())
    }
    fn activate(&mut self) -> Result<(), DriverError> {
        self.lifecycle = Lifecycle::Active;
        Ok(())
    }
    fn state(&mut self) -> Result<RobotState, DriverError> {
        RobotState::from_joints(
            &self.rig,
            &self.q,
            &self.width,
            self.clock.now_ns(),
            RobotMode::Running,
        )
        .map_err(|why| DriverError::Refused {
            device: "toy robot".into(),
            why,
        })
    }
    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
        for (k, a) in arms.iter().enumerate() {
            if let ArmTarget::Joints(q) = &a.target {
                self.q[k] = q.clone();
            }
            self.width[k] = a.gripper_width;
        }
        self.commands.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }
    fn stop(&mut self) -> Result<(), DriverError> {
        self.lifecycle = Lifecycle::Stopped;
        Ok(())
    }
    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.lifecycle = Lifecycle::Finalized;
        Ok(())
    }
}

/// A camera looking at a table 0.9 m away with a box on it.
struct ToyCamera {
    k: PinholeIntrinsics,
    seq: u64,
    clock: VirtualClock,
}

impl CameraDriver for ToyCamera {
    fn name(&self) -> &str {
        "toy camera"
    }
    fn start(&mut self) -> Result<CameraInfo, DriverError> {
        Ok(CameraInfo {
            name: "exterior".into(),
            profile: "toy".into(),
            intrinsics: self.k,
            rate_hz: 30.0,
        })
    }
    fn next_frame(&mut self) -> Result<CameraFrame, DriverError> {
        let (w, h) = (self.k.width, self.k.height);
        let data = (0..w * h)
            .map(|i| {
                let (u, v) = (i % w, i / w);
                if (w / 2 - 60..w / 2 + 60).contains(&u) && (h / 2 - 60..h / 2 + 60).contains(&v) {
                    800
                } else {
                    900
                }
            })
            .collect();
        self.seq += 1;
        Ok(CameraFrame {
            seq: self.seq - 1,
            stamp_ns: self.clock.now_ns(),
            depth: DepthImage::Millimetres {
                width: w,
                height: h,
                data,
            },
            colour: None,
        })
    }
    fn stop(&mut self) -> Result<(), DriverError> {
        Ok(())
    }
}

/// Sways the TCP ±2 cm along y around where it started, in chunks of 8
/// rows of the runtime's row layout (x, y, z, rotation vector, width).
struct Sway {
    start: Option<Vec<f32>>,
    tick: usize,
}

impl ChunkPolicy for Sway {
    fn name(&self) -> &str {
        "sway"
    }
    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        self.start.get_or_insert_with(|| obs.state.to_vec());
        self.tick = obs.tick;
        Ok(())
    }
    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        let start = self
            .start
            .clone()
            .ok_or_else(|| RuntimeError::Policy("no observation yet".into()))?;
        for k in 0..8 {
            let phase = (self.tick + k + 1) as f32 / 25.0 * std::f32::consts::TAU;
            let mut r = start.clone();
            r[1] += 0.02 * phase.sin();
            rows.push(r);
        }
        Ok(())
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let rig = builtin_rig("ur5e")?;
    let k = rig.cameras[rig.camera_index("exterior")?]
        .profile
        .intrinsics;
    // a virtual clock: the example runs as fast as the computer allows;
    // leave the clock out for real time (perception and inference threads)
    let clock = VirtualClock::default();
    let commands = Arc::new(AtomicU64::new(0));
    let robot = ToyRobot {
        q: rig.arms.iter().map(|a| a.home.clone()).collect(),
        width: vec![0.05; rig.arms.len()],
        rig: rig.clone(),
        clock: clock.clone(),
        commands: commands.clone(),
        lifecycle: Lifecycle::Unconfigured,
    };
    let camera = ToyCamera {
        k,
        seq: 0,
        clock: clock.clone(),
    };
    let mut config = LoopConfig::for_rig(&rig);
    config.max_ticks = 50; // 10 s at 5 Hz
    let mut rt = Runtime::builder(rig, "exterior")
        .config(config)
        .camera(Box::new(camera))
        .robot(Box::new(robot))
        .policy(Box::new(Sway {
            start: None,
            tick: 0,
        }))
        .clock(Box::new(clock))
        .build()?;
    let out = rt.run_episode()?;
    println!(
        "toy robot: {:?} after {} ticks ({}), {} predictions, {} servo commands received, largest TCP speed {:.3} m/s",
        out.state,
        out.ticks,
        out.transitions.last().map_or("", |t| t.reason.as_str()),
        out.predictions,
        commands.load(Ordering::Relaxed),
        out.max_tcp_speed
    );
    Ok(())
}
