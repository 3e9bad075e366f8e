//! Device drivers behind small traits with an explicit lifecycle, so that
//! the deploy loop ([`crate::runtime`]) cannot tell a simulator from a
//! robot. Nothing outside this module knows a wire protocol.
//!
//! Lifecycle (as ros2_control's hardware components): a driver is created
//! `Unconfigured`; `connect` (robot) / `start` (camera) opens the device,
//! `activate` lets the robot accept commands, `stop` ends motion under
//! control (the arm holds its pose; nothing drops torque), `deactivate`
//! releases the device. A call out of order is a
//! [`DriverError::Lifecycle`], never a silent no-op.
//!
//! Frames: a robot reports and is commanded per arm in that arm's base
//! frame (`base_from_ee`, metres and radians), joints in chain order
//! (radians), gripper widths in metres. Camera depth is in millimetres
//! (`0` = no return), stamped with the driver's monotonic clock
//! (nanoseconds).

#[cfg(feature = "piper")]
pub mod can;
#[cfg(feature = "iceoryx2")]
pub mod iox;
#[cfg(feature = "piper")]
pub mod piper;
pub mod replay;
pub mod sim;
#[cfg(feature = "ur5e")]
pub mod ur;
#[cfg(feature = "ur5e")]
pub mod wsg;

use nalgebra::Isometry3;

use crate::camera::{DepthImage, PinholeIntrinsics};
use crate::geom::Rgb;

/// Errors of a device; each names the device and says why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    /// A call out of lifecycle order (e.g. a command before `activate`).
    #[error("{device}: {call} while {state:?}")]
    Lifecycle {
        /// The device.
        device: String,
        /// The call.
        call: &'static str,
        /// Its state then.
        state: Lifecycle,
    },
    /// The device stopped answering (a cable, a crashed process, a closed socket).
    #[error("{device}: disconnected: {why}")]
    Disconnected {
        /// The device.
        device: String,
        /// Why.
        why: String,
    },
    /// No frame or state arrived in time.
    #[error("{device}: nothing within {waited_ms} ms")]
    Timeout {
        /// The device.
        device: String,
        /// How long it waited (milliseconds).
        waited_ms: u64,
    },
    /// The device refused a command (its own limits, a protective stop).
    #[error("{device}: refused: {why}")]
    Refused {
        /// The device.
        device: String,
        /// Why.
        why: String,
    },
}

/// Where a driver is in its lifecycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lifecycle {
    /// Created, not connected.
    Unconfigured,
    /// Connected (camera: streaming), not accepting commands.
    Connected,
    /// Accepting commands.
    Active,
    /// Stopped under control; `activate` again to resume.
    Stopped,
    /// Released; the driver cannot be used again.
    Finalized,
}

/// What a camera streams (known once started).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfo {
    /// The rig camera's name.
    pub name: String,
    /// The profile name (e.g. `femto_bolt_nfov_unbinned`).
    pub profile: String,
    /// Intrinsics of the depth image (colour is registered to it).
    pub intrinsics: PinholeIntrinsics,
    /// Nominal frame rate (Hz).
    pub rate_hz: f64,
}

/// One camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Sequence number from 0, +1 per frame the device produced (a gap is a dropped frame).
    pub seq: u64,
    /// Capture time on the driver's monotonic clock (nanoseconds).
    pub stamp_ns: u64,
    /// Depth in millimetres ([`DepthImage::Millimetres`]).
    pub depth: DepthImage,
    /// Colour registered to the depth image, row-major, if the camera streams it.
    pub colour: Option<Vec<Rgb>>,
}

/// A camera.
pub trait CameraDriver: Send {
    /// The device's name in errors and logs.
    fn name(&self) -> &str;
    /// Starts streaming.
    fn start(&mut self) -> Result<CameraInfo, DriverError>;
    /// The next frame (blocking up to the driver's timeout).
    fn next_frame(&mut self) -> Result<CameraFrame, DriverError>;
    /// Stops streaming.
    fn stop(&mut self) -> Result<(), DriverError>;
    /// For a replayed frame `seq`: when (the loop's clock, nanoseconds)
    /// the recorded run had it processed and in hand. On a virtual clock
    /// the loop hands a frame over no earlier, so a real-time run's
    /// decisions replay at their recorded times. A live camera: `None`.
    fn handled_ns(&self, _seq: u64) -> Option<u64> {
        None
    }
}

/// The robot controller's mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RobotMode {
    /// Powered, not moving under our control.
    Idle,
    /// Following our commands.
    Running,
    /// A protective stop (a collision, a limit): needs an unlock.
    ProtectiveStop,
    /// An emergency stop.
    EmergencyStop,
    /// A controller fault.
    Fault,
}

/// One arm's measured state.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmState {
    /// The arm's rig name (`arm`, `left`, `right`).
    pub name: String,
    /// Joint positions, chain order (radians).
    pub q: Vec<f64>,
    /// TCP pose in the arm's base frame (`base_from_ee`).
    pub base_from_ee: Isometry3<f64>,
    /// Gripper opening (metres).
    pub gripper_width: f64,
}

/// The robot's measured state.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotState {
    /// Measurement time on the driver's monotonic clock (nanoseconds).
    pub stamp_ns: u64,
    /// Every arm, rig order.
    pub arms: Vec<ArmState>,
    /// The controller's mode.
    pub mode: RobotMode,
}

impl RobotState {
    /// The state of `rig` at joints `q` (per arm, chain order, radians) and
    /// gripper widths `widths` (metres), every `base_from_ee` by the arm's
    /// forward kinematics: what a driver that measures joints reports.
    /// Errors name the arm (a wrong joint count, a non-finite joint).
    pub fn from_joints(
        rig: &crate::robot::Rig,
        q: &[Vec<f64>],
        widths: &[f64],
        stamp_ns: u64,
        mode: RobotMode,
    ) -> Result<Self, String> {
        if q.len() != rig.arms.len() || widths.len() != rig.arms.len() {
            return Err(format!(
                "{} joint vectors and {} widths for the {} arms of {}",
                q.len(),
                widths.len(),
                rig.arms.len(),
                rig.name
            ));
        }
        let mut arms = Vec::with_capacity(q.len());
        for ((arm, q), &gripper_width) in rig.arms.iter().zip(q).zip(widths) {
            let base_from_ee = arm
                .chain
                .fk(q)
                .map_err(|e| format!("arm {}: {e}", arm.name))?;
            arms.push(ArmState {
                name: arm.name.clone(),
                q: q.clone(),
                base_from_ee,
                gripper_width,
            });
        }
        Ok(Self {
            stamp_ns,
            arms,
            mode,
        })
    }
}

/// What one arm is commanded to.
#[derive(Debug, Clone, PartialEq)]
pub enum ArmTarget {
    /// Joint positions, chain order (radians).
    Joints(Vec<f64>),
    /// A TCP pose in the arm's base frame (`base_from_ee`); the driver solves IK.
    Tcp(Isometry3<f64>),
}

/// One arm's command for one servo period.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmCommand {
    /// The arm target.
    pub target: ArmTarget,
    /// Gripper width (metres).
    pub gripper_width: f64,
}

/// A robot (every arm of a rig, commanded together).
pub trait RobotDriver: Send {
    /// The device's name in errors and logs.
    fn name(&self) -> &str;
    /// The servo rate the driver expects commands at (Hz): 500 for a UR
    /// e-Series, about 200 for a PiPER.
    fn servo_hz(&self) -> f64;
    /// Where the driver is in its lifecycle (the loop connects an
    /// unconfigured robot and activates a connected or stopped one, so
    /// that one driver serves episode after episode).
    fn lifecycle(&self) -> Lifecycle;
    /// Opens the device.
    fn connect(&mut self) -> Result<(), DriverError>;
    /// Lets the robot accept commands.
    fn activate(&mut self) -> Result<(), DriverError>;
    /// The latest measured state.
    fn state(&mut self) -> Result<RobotState, DriverError>;
    /// One command per arm (rig order) for the current servo period.
    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError>;
    /// Ends motion under control: the arms hold where they are.
    fn stop(&mut self) -> Result<(), DriverError>;
    /// Releases the device.
    fn deactivate(&mut self) -> Result<(), DriverError>;
}

/// The loop's time source (nanoseconds since its start).
pub trait Clock: Send {
    /// Now.
    fn now_ns(&self) -> u64;
    /// Waits until `t_ns` (a virtual clock jumps there).
    fn sleep_until(&mut self, t_ns: u64);
    /// Whether time moves only when the loop sleeps (the deploy loop then
    /// computes predictions inline and releases them after the simulated
    /// latency, instead of on its inference thread).
    fn is_virtual(&self) -> bool {
        false
    }
}

/// A virtual clock shared by the loop and the sim backend: time moves
/// only when the loop sleeps, so a run is deterministic and as fast as the
/// computer allows.
#[derive(Debug, Clone, Default)]
pub struct VirtualClock(std::sync::Arc<std::sync::atomic::AtomicU64>);

impl Clock for VirtualClock {
    fn now_ns(&self) -> u64 {
        self.0.load(std::sync::atomic::Ordering::SeqCst)
    }
    fn sleep_until(&mut self, t_ns: u64) {
        self.0.fetch_max(t_ns, std::sync::atomic::Ordering::SeqCst);
    }
    fn is_virtual(&self) -> bool {
        true
    }
}

/// The wall clock (monotonic, from its creation).
#[derive(Debug, Clone)]
pub struct WallClock(std::time::Instant);

impl Default for WallClock {
    fn default() -> Self {
        Self(std::time::Instant::now())
    }
}

impl Clock for WallClock {
    fn now_ns(&self) -> u64 {
        self.0.elapsed().as_nanos() as u64
    }
    fn sleep_until(&mut self, t_ns: u64) {
        let now = self.now_ns();
        if t_ns > now {
            std::thread::sleep(std::time::Duration::from_nanos(t_ns - now));
        }
    }
}
