//! The AgileX PiPER driver: one arm per CAN bus (a dual rig is two buses,
//! `can0`/`can1` or the SDK's renamed `can_left`/`can_right`), joint
//! position streaming in MOVE J at the servo rate (about 200 Hz, the SDK
//! demo's loop), the gripper in the same period.
//!
//! Frames and units: joints in the URDF's chain order and zero, radians
//! (the public piper_description zero pose equals the SDK's zero pose:
//! link6 at (56.1, 0, 213.3) mm, `reference/robots.md`); the gripper
//! opening is the full distance between the fingers, metres. Poses are
//! the forward kinematics of the measured joints (`base_from_ee`).
//!
//! The bus is read on every driver call, so a loop that commands every
//! servo period keeps the kernel's receive queue empty (the arm sends
//! about 3000 frames per second); the newest value of every frame wins.
//!
//! What `deactivate` does not do: it leaves the motors enabled. A PiPER
//! whose motors are disabled drops under gravity; taking torque off is a
//! person's decision, with a hand on the arm.

pub mod fake;
pub mod protocol;

use protocol::{ArmStatus, Feedback, GripperFeedback};

use super::can::{CanBus, CanError};
use super::{
    ArmCommand, ArmTarget, Clock, DriverError, Lifecycle, RobotDriver, RobotMode, RobotState,
};
use crate::robot::Rig;

/// The driver's settings (defaults: the SDK demo's).
#[derive(Debug, Clone, PartialEq)]
pub struct PiperConfig {
    /// Commands per second the loop sends (Hz).
    pub servo_hz: f64,
    /// The arm's speed percentage in MOVE J (0x151 B2, 0..=100).
    pub speed_percent: u8,
    /// Gripper effort (N·m, 0..=5; the SDK demo uses 1).
    pub gripper_effort_nm: f64,
    /// No joint feedback for this long means the arm is gone (milliseconds).
    pub feedback_timeout_ms: u64,
    /// How long `connect` waits for the first feedback and `activate` for
    /// the motors to report enabled (milliseconds).
    pub connect_timeout_ms: u64,
}

impl Default for PiperConfig {
    fn default() -> Self {
        Self {
            servo_hz: 200.0,
            speed_percent: 100,
            gripper_effort_nm: 1.0,
            feedback_timeout_ms: 100,
            connect_timeout_ms: 2000,
        }
    }
}

/// What one arm last reported (each field the newest frame of its id).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ArmFeedback {
    /// 0x2A1.
    pub status: Option<ArmStatus>,
    /// 0x2A5..0x2A7, per joint (0.001°).
    pub joints_mdeg: [Option<i32>; 6],
    /// 0x2A8.
    pub gripper: Option<GripperFeedback>,
    /// 0x261..0x266 B5, per joint.
    pub foc_status: [Option<u8>; 6],
    /// When a joint frame last arrived (the driver's clock, nanoseconds).
    pub last_joint_ns: Option<u64>,
    /// Frames received.
    pub frames: u64,
    /// Joint feedback frames received.
    pub joint_frames: u64,
    /// Frames of a known id with a wrong length (ignored).
    pub malformed: u64,
    /// The last malformed frame, described.
    pub last_malformed: Option<String>,
}

impl ArmFeedback {
    fn complete(&self) -> bool {
        self.status.is_some()
            && self.gripper.is_some()
            && self.joints_mdeg.iter().all(Option::is_some)
    }

    fn enabled(&self) -> bool {
        self.foc_status
            .iter()
            .all(|s| s.is_some_and(|s| s & protocol::FOC_STATUS_ENABLED != 0))
    }

    /// The joints (radians), if every one has been reported.
    pub fn q(&self) -> Option<Vec<f64>> {
        self.joints_mdeg
            .iter()
            .map(|m| m.map(|m| f64::from(m) * protocol::RAD_PER_MDEG))
            .collect()
    }

    /// The gripper opening (metres), if reported.
    pub fn gripper_width(&self) -> Option<f64> {
        self.gripper
            .map(|g| f64::from(g.stroke_um) * protocol::M_PER_UM)
    }

    /// The controller mode this feedback means.
    pub fn mode(&self, active: bool) -> RobotMode {
        match self.status.map(|s| s.arm_status) {
            Some(0x00) | None if active => RobotMode::Running,
            Some(0x00) | None => RobotMode::Idle,
            Some(0x01) => RobotMode::EmergencyStop,
            Some(0x07) => RobotMode::ProtectiveStop,
            // teach record / execute / pause: a person drives the arm
            Some(0x0B..=0x0D) => RobotMode::Idle,
            Some(_) => RobotMode::Fault,
        }
    }
}

/// One or two PiPERs, each on its own bus, commanded together.
pub struct PiperRobot {
    name: String,
    rig: Rig,
    buses: Vec<Box<dyn CanBus>>,
    clock: Box<dyn Clock>,
    cfg: PiperConfig,
    lifecycle: Lifecycle,
    fb: Vec<ArmFeedback>,
}

impl PiperRobot {
    /// A driver for `rig`'s arms, arm `k` on `buses[k]`, stamping with
    /// `clock`. Refuses a rig whose arms are not 6-joint arms with a
    /// gripper, or a bus count other than the arm count.
    pub fn new(
        rig: &Rig,
        buses: Vec<Box<dyn CanBus>>,
        clock: Box<dyn Clock>,
        cfg: PiperConfig,
    ) -> Result<Self, DriverError> {
        let name = format!(
            "piper [{}]",
            buses
                .iter()
                .map(|b| b.interface().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
        let refused = |why: String| DriverError::Refused {
            device: name.clone(),
            why,
        };
        if buses.len() != rig.arms.len() {
            return Err(refused(format!(
                "{} CAN interfaces for the {} arms of rig {}",
                buses.len(),
                rig.arms.len(),
                rig.name
            )));
        }
        for a in &rig.arms {
            if a.chain.dof() != 6 || a.gripper.is_none() {
                return Err(refused(format!(
                    "arm {} of rig {} is not a PiPER (6 joints and a gripper)",
                    a.name, rig.name
                )));
            }
        }
        if !(cfg.servo_hz.is_finite() && cfg.servo_hz > 0.0) {
            return Err(refused(format!("servo rate {} Hz", cfg.servo_hz)));
        }
        Ok(Self {
            fb: vec![ArmFeedback::default(); buses.len()],
            name,
            rig: rig.clone(),
            buses,
            clock,
            cfg,
            lifecycle: Lifecycle::Unconfigured,
        })
    }

    /// What every arm last reported (rig order).
    pub fn feedback(&self) -> &[ArmFeedback] {
        &self.fb
    }

    /// The interface of every arm (rig order).
    pub fn interfaces(&self) -> Vec<String> {
        self.buses
            .iter()
            .map(|b| b.interface().to_string())
            .collect()
    }

    fn lifecycle_error(&self, call: &'static str) -> DriverError {
        DriverError::Lifecycle {
            device: self.name.clone(),
            call,
            state: self.lifecycle,
        }
    }

    fn bus_error(&self, k: usize, e: CanError) -> DriverError {
        DriverError::Disconnected {
            device: format!("{} arm {}", self.name, self.rig.arms[k].name),
            why: e.to_string(),
        }
    }

    fn send(&mut self, k: usize, f: &super::can::CanFrame) -> Result<(), DriverError> {
        self.buses[k].send(f).map_err(|e| self.bus_error(k, e))
    }

    /// Reads every waiting frame of every bus.
    fn drain(&mut self) -> Result<(), DriverError> {
        let now = self.clock.now_ns();
        for k in 0..self.buses.len() {
            loop {
                let f = match self.buses[k].try_recv() {
                    Ok(Some(f)) => f,
                    Ok(None) => break,
                    Err(e) => return Err(self.bus_error(k, e)),
                };
                let fb = &mut self.fb[k];
                fb.frames += 1;
                match protocol::decode(&f) {
                    Ok(Feedback::Status(s)) => fb.status = Some(s),
                    Ok(Feedback::Joints { pair, mdeg }) => {
                        fb.joints_mdeg[2 * pair] = Some(mdeg[0]);
                        fb.joints_mdeg[2 * pair + 1] = Some(mdeg[1]);
                        fb.last_joint_ns = Some(now);
                        fb.joint_frames += 1;
                    }
                    Ok(Feedback::Gripper(g)) => fb.gripper = Some(g),
                    Ok(Feedback::LowSpeed(l)) => fb.foc_status[l.joint] = Some(l.foc_status),
                    Ok(Feedback::Other(_)) => {}
                    Err(m) => {
                        fb.malformed += 1;
                        fb.last_malformed = Some(m.to_string());
                        tracing::warn!("{}: arm {}: {m}", self.name, self.rig.arms[k].name);
                    }
                }
            }
        }
        Ok(())
    }

    /// Fails when an arm's joint feedback is older than the timeout.
    fn check_fresh(&self) -> Result<(), DriverError> {
        let now = self.clock.now_ns();
        for (k, fb) in self.fb.iter().enumerate() {
            let age_ms = fb
                .last_joint_ns
                .map_or(u64::MAX, |t| now.saturating_sub(t) / 1_000_000);
            if age_ms > self.cfg.feedback_timeout_ms {
                return Err(DriverError::Disconnected {
                    device: format!("{} arm {}", self.name, self.rig.arms[k].name),
                    why: format!(
                        "no joint feedback on {} for over {} ms",
                        self.buses[k].interface(),
                        self.cfg.feedback_timeout_ms
                    ),
                });
            }
        }
        Ok(())
    }

    /// Drains the buses until `done` holds or the connect timeout passes;
    /// `each` runs every few milliseconds meanwhile (a repeated request).
    fn wait(
        &mut self,
        what: &str,
        done: impl Fn(&Self) -> Option<String>,
        mut each: impl FnMut(&mut Self) -> Result<(), DriverError>,
    ) -> Result<(), DriverError> {
        let start = self.clock.now_ns();
        let timeout_ns = self.cfg.connect_timeout_ms * 1_000_000;
        loop {
            each(self)?;
            self.drain()?;
            let missing = match done(self) {
                None => return Ok(()),
                Some(m) => m,
            };
            let now = self.clock.now_ns();
            if now.saturating_sub(start) >= timeout_ns {
                return Err(DriverError::Refused {
                    device: self.name.clone(),
                    why: format!(
                        "{what}: not within {} ms: {missing}",
                        self.cfg.connect_timeout_ms
                    ),
                });
            }
            self.clock.sleep_until(now + 5_000_000);
        }
    }

    fn status_of(&self, k: usize) -> Option<String> {
        let s = self.fb[k].status?;
        (s.arm_status != 0).then(|| {
            format!(
                "arm {}: {} (arm status {:#04x})",
                self.rig.arms[k].name,
                s.arm_status_name(),
                s.arm_status
            )
        })
    }

    /// The wire frames of one arm's command: mode, gripper, then the joints
    /// (the arm takes a joint set when its last frame, J5 J6, arrives).
    fn frames_of(
        &self,
        k: usize,
        q: &[f64],
        width: f64,
    ) -> Result<Vec<super::can::CanFrame>, DriverError> {
        let arm = &self.rig.arms[k];
        let refused = |why: String| DriverError::Refused {
            device: format!("{} arm {}", self.name, arm.name),
            why,
        };
        if q.len() != 6 {
            return Err(refused(format!("{} joint targets for 6 joints", q.len())));
        }
        let mut mdeg = [0i32; 6];
        for (j, (&v, m)) in q.iter().zip(&mut mdeg).enumerate() {
            *m = protocol::mdeg_of_rad(v)
                .ok_or_else(|| refused(format!("joint {} target {v} rad", j + 1)))?;
        }
        let max_w = arm.gripper.as_ref().map_or(0.0, |g| g.max_width);
        if !(width.is_finite() && (-1e-9..=max_w + 1e-9).contains(&width)) {
            return Err(refused(format!(
                "gripper width {width} m outside 0..{max_w} m"
            )));
        }
        let stroke = protocol::um_of_m(width.clamp(0.0, max_w))
            .ok_or_else(|| refused(format!("gripper width {width} m")))?;
        let effort = (self.cfg.gripper_effort_nm.clamp(0.0, 5.0) * 1000.0).round() as u16;
        let mut out = vec![
            protocol::mode_ctrl(
                protocol::CTRL_MODE_CAN,
                protocol::MOVE_J,
                self.cfg.speed_percent,
                protocol::MIT_POSITION_VELOCITY,
            ),
            protocol::gripper_ctrl(stroke, effort, protocol::GRIPPER_ENABLE, 0),
        ];
        out.extend(protocol::joint_ctrl(&mdeg));
        Ok(out)
    }

    /// Sends every arm its measured joints and opening: the arms hold.
    fn hold(&mut self) -> Result<(), DriverError> {
        for k in 0..self.buses.len() {
            let (Some(q), Some(w)) = (self.fb[k].q(), self.fb[k].gripper_width()) else {
                continue;
            };
            let max_w = self.rig.arms[k]
                .gripper
                .as_ref()
                .map_or(0.0, |g| g.max_width);
            for f in self.frames_of(k, &q, w.clamp(0.0, max_w))? {
                self.send(k, &f)?;
            }
        }
        Ok(())
    }
}

impl RobotDriver for PiperRobot {
    fn name(&self) -> &str {
        &self.name
    }

    fn servo_hz(&self) -> f64 {
        self.cfg.servo_hz
    }

    fn lifecycle(&self) -> Lifecycle {
        self.lifecycle
    }

    fn connect(&mut self) -> Result<(), DriverError> {
        if self.lifecycle != Lifecycle::Unconfigured {
            return Err(self.lifecycle_error("connect"));
        }
        self.wait(
            "first feedback",
            |s| {
                let missing: Vec<String> =
                    s.fb.iter()
                        .enumerate()
                        .filter(|(_, f)| !f.complete())
                        .map(|(k, f)| {
                            format!(
                                "{} ({}): {} frames, status {}, joints {}/6, gripper {}",
                                s.rig.arms[k].name,
                                s.buses[k].interface(),
                                f.frames,
                                if f.status.is_some() { "yes" } else { "no" },
                                f.joints_mdeg.iter().filter(|j| j.is_some()).count(),
                                if f.gripper.is_some() { "yes" } else { "no" },
                            )
                        })
                        .collect();
                (!missing.is_empty()).then(|| missing.join("; "))
            },
            |_| Ok(()),
        )?;
        self.lifecycle = Lifecycle::Connected;
        Ok(())
    }

    fn activate(&mut self) -> Result<(), DriverError> {
        if !matches!(self.lifecycle, Lifecycle::Connected | Lifecycle::Stopped) {
            return Err(self.lifecycle_error("activate"));
        }
        self.drain()?;
        self.check_fresh()?;
        if let Some(why) = (0..self.fb.len()).find_map(|k| self.status_of(k)) {
            // a quick stop or a collision is cleared by a person, not by us
            return Err(DriverError::Refused {
                device: self.name.clone(),
                why,
            });
        }
        self.wait(
            "motor enable",
            |s| {
                let off: Vec<String> =
                    s.fb.iter()
                        .enumerate()
                        .filter(|(_, f)| !f.enabled())
                        .map(|(k, f)| {
                            let joints: Vec<String> = f
                                .foc_status
                                .iter()
                                .enumerate()
                                .filter(|(_, st)| {
                                    !st.is_some_and(|st| st & protocol::FOC_STATUS_ENABLED != 0)
                                })
                                .map(|(j, _)| format!("J{}", j + 1))
                                .collect();
                            format!("{}: {} not enabled", s.rig.arms[k].name, joints.join(" "))
                        })
                        .collect();
                (!off.is_empty()).then(|| off.join("; "))
            },
            |s| {
                for k in 0..s.buses.len() {
                    if !s.fb[k].enabled() {
                        s.send(k, &protocol::motor_enable(protocol::ALL_JOINT_MOTORS, true))?;
                    }
                }
                Ok(())
            },
        )?;
        // CAN command mode, MOVE J, at the measured pose: no jump to a
        // target the arm may still hold from another program
        self.hold()?;
        self.lifecycle = Lifecycle::Active;
        Ok(())
    }

    fn state(&mut self) -> Result<RobotState, DriverError> {
        if !matches!(
            self.lifecycle,
            Lifecycle::Connected | Lifecycle::Active | Lifecycle::Stopped
        ) {
            return Err(self.lifecycle_error("state"));
        }
        self.drain()?;
        self.check_fresh()?;
        let active = self.lifecycle == Lifecycle::Active;
        let mut q = Vec::with_capacity(self.fb.len());
        let mut widths = Vec::with_capacity(self.fb.len());
        let mut mode = if active {
            RobotMode::Running
        } else {
            RobotMode::Idle
        };
        for fb in &self.fb {
            let (Some(qa), Some(w)) = (fb.q(), fb.gripper_width()) else {
                return Err(DriverError::Refused {
                    device: self.name.clone(),
                    why: "incomplete feedback".into(),
                });
            };
            q.push(qa);
            widths.push(w);
            mode = worst(mode, fb.mode(active));
        }
        RobotState::from_joints(&self.rig, &q, &widths, self.clock.now_ns(), mode).map_err(|why| {
            DriverError::Refused {
                device: self.name.clone(),
                why,
            }
        })
    }

    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
        if self.lifecycle != Lifecycle::Active {
            return Err(self.lifecycle_error("command"));
        }
        self.drain()?;
        self.check_fresh()?;
        if let Some(why) = (0..self.fb.len()).find_map(|k| self.status_of(k)) {
            return Err(DriverError::Refused {
                device: self.name.clone(),
                why,
            });
        }
        if arms.len() != self.buses.len() {
            return Err(DriverError::Refused {
                device: self.name.clone(),
                why: format!("{} arm commands for {} arms", arms.len(), self.buses.len()),
            });
        }
        // every arm's frames are built (and checked) before any is sent
        let mut frames = Vec::with_capacity(arms.len());
        for (k, a) in arms.iter().enumerate() {
            let ArmTarget::Joints(q) = &a.target else {
                return Err(DriverError::Refused {
                    device: self.name.clone(),
                    why: "the PiPER driver takes joint targets (the loop solves IK)".into(),
                });
            };
            frames.push(self.frames_of(k, q, a.gripper_width)?);
        }
        for (k, fs) in frames.iter().enumerate() {
            for f in fs {
                self.send(k, f)?;
            }
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<(), DriverError> {
        match self.lifecycle {
            Lifecycle::Active => {
                self.drain()?;
                self.hold()?;
            }
            Lifecycle::Stopped => {}
            _ => return Err(self.lifecycle_error("stop")),
        }
        self.lifecycle = Lifecycle::Stopped;
        Ok(())
    }

    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.lifecycle = Lifecycle::Finalized;
        Ok(())
    }
}

/// The more severe of two modes.
fn worst(a: RobotMode, b: RobotMode) -> RobotMode {
    let rank = |m: RobotMode| match m {
        RobotMode::Running => 0,
        RobotMode::Idle => 1,
        RobotMode::ProtectiveStop => 2,
        RobotMode::Fault => 3,
        RobotMode::EmergencyStop => 4,
    };
    if rank(b) > rank(a) { b } else { a }
}
