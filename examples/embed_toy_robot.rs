//! The runtime embedded in another program, with devices r2rgen has never
//! heard of: a toy arm that follows every joint command exactly, a toy
//! depth camera that sees a flat table 1 m away, and a toy policy that
//! lowers the TCP 2 mm per row. They are handed to
//! `r2rgen::runtime::embed::Runtime` as boxed trait objects, with a
//! virtual clock, and one episode runs through the same loop `r2rgen
//! deploy` runs: interpolation, IK, the safety filter, the state machine.
//!
//! ```sh
//! cargo run --release --example embed_toy_robot
//! ```
//!
//! It prints how the episode ended and where the TCP went, and exits 1
//! when the loop did not end stopped or the arm did not go down.

use r2rgen::camera::{DepthImage, PinholeIntrinsics};
use r2rgen::drivers::{
    ArmCommand, ArmTarget, CameraDriver, CameraFrame, CameraInfo, Clock, DriverError, Lifecycle,
    RobotDriver, RobotMode, RobotState, VirtualClock,
};
use r2rgen::robot::{Rig, builtin_rig};
use r2rgen::runtime::embed::Runtime;
use r2rgen::runtime::{ChunkPolicy, LoopConfig, LoopState, Observation, RuntimeError};

/// A one-arm robot whose joints are wherever it was last commanded.
struct ToyArm {
    rig: Rig,
    q: Vec<f64>,
    width: f64,
    lifecycle: Lifecycle,
    clock: VirtualClock,
}

impl RobotDriver for ToyArm {
    fn name(&self) -> &str {
        "toy arm"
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
        let mode = if self.lifecycle == Lifecycle::Active {
            RobotMode::Running
        } else {
            RobotMode::Idle
        };
        RobotState::from_joints(
            &self.rig,
            std::slice::from_ref(&self.q),
            &[self.width],
            self.clock.now_ns(),
            mode,
        )
        .map_err(|why| DriverError::Refused {
            device: "toy arm".into(),
            why,
        })
    }
    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
        let [cmd] = arms else {
            return Err(DriverError::Refused {
                device: "toy arm".into(),
                why: format!("{} arm commands for one arm", arms.len()),
            });
        };
        match &cmd.target {
            ArmTarget::Joints(q) => self.q.clone_from(q),
            ArmTarget::Tcp(_) => {
                return Err(DriverError::Refused {
                    device: "toy arm".into(),
                    why: "this toy takes joint targets only".into(),
                });
            }
        }
        self.width = cmd.gripper_width;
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

/// A depth camera looking at a flat surface 1 m away (every pixel 1000 mm).
struct ToyCamera {
    intrinsics: PinholeIntrinsics,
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
            intrinsics: self.intrinsics,
            rate_hz: 30.0,
        })
    }
    fn next_frame(&mut self) -> Result<CameraFrame, DriverError> {
        let k = self.intrinsics;
        self.seq += 1;
        Ok(CameraFrame {
            seq: self.seq,
            stamp_ns: self.clock.now_ns(),
            depth: DepthImage::Millimetres {
                width: k.width,
                height: k.height,
                data: vec![1000; (k.width * k.height) as usize],
            },
            colour: None,
        })
    }
    fn stop(&mut self) -> Result<(), DriverError> {
        Ok(())
    }
}

/// Eight rows a chunk: the last state with its z 2 mm lower per row. The
/// last state it saw is shared with `main` (the runtime owns the policy).
struct Lower {
    state: std::sync::Arc<std::sync::Mutex<Vec<f32>>>,
}

impl ChunkPolicy for Lower {
    fn name(&self) -> &str {
        "lower"
    }
    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        if let Ok(mut s) = self.state.lock() {
            *s = obs.state.to_vec();
        }
        Ok(())
    }
    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        let state = self.state.lock().map(|s| s.clone()).unwrap_or_default();
        if state.len() < 3 {
            return Err(RuntimeError::Policy("no state observed yet".into()));
        }
        for k in 1..=8 {
            let mut row = state.clone();
            row[2] -= 0.002 * k as f32;
            rows.push(row);
        }
        Ok(())
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let rig = builtin_rig("ur5e")?;
    let camera = rig
        .cameras
        .iter()
        .find(|c| c.name == "exterior")
        .ok_or("the ur5e rig has no exterior camera")?;
    let clock = VirtualClock::default();
    let home = rig.arms[0].home.clone();
    let robot = ToyArm {
        rig: rig.clone(),
        q: home,
        width: 0.05,
        lifecycle: Lifecycle::Unconfigured,
        clock: clock.clone(),
    };
    let cam = ToyCamera {
        intrinsics: camera.profile.intrinsics,
        seq: 0,
        clock: clock.clone(),
    };
    let config = LoopConfig {
        max_ticks: 10,
        ..LoopConfig::for_rig(&rig)
    };
    let z0 = rig.arms[0].home_base_from_ee().translation.z;
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let mut rt = Runtime::builder(rig, "exterior")
        .config(config)
        .camera(Box::new(cam))
        .robot(Box::new(robot))
        .policy(Box::new(Lower {
            state: seen.clone(),
        }))
        .clock(Box::new(clock))
        .build()?;
    let out = rt.run_episode()?;
    println!(
        "toy robot: ended {:?} after {} ticks, {} predictions, {} servo commands",
        out.state, out.ticks, out.predictions, out.commands
    );
    // the state row's column 2 is the TCP's z in the arm's base frame
    let z1 = seen
        .lock()
        .ok()
        .and_then(|s| s.get(2).copied())
        .map_or(f64::NAN, f64::from);
    println!("TCP z (base frame): {z0:.4} m at home, {z1:.4} m at the last observation");
    let lowered = z1.is_finite() && z1 < z0 - 0.005;
    if out.state != LoopState::Stopped || !lowered {
        return Err(format!("the loop did not lower the toy arm: {:?}", out.transitions).into());
    }
    Ok(())
}
