//! A fake PiPER controller on the in-memory CAN bus, written from the
//! published frame layouts: it understands mode switch, motor enable,
//! joint and gripper control and quick stop, and reports status, joints,
//! gripper and driver status at 200 Hz. Behind it a [`RobotDriver`] (the
//! sim robot) is the arm's body: an accepted joint set moves it, and
//! feedback is read from it. One fake serves every arm of a rig (one bus
//! each), and steps the body once every arm has sent its joint set, as
//! the loop commands them together.
//!
//! What it will not do, as the arm does not: move before its motors are
//! enabled, outside CAN command mode or MOVE J, or in a quick stop. Faults
//! are injected through [`FakePiper`]'s methods (an arm status, silence,
//! raw frames).

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use super::protocol::{self, ArmStatus, Command, GripperFeedback, LowSpeed};
use crate::drivers::can::{CanDevice, CanFrame, MemBus};
use crate::drivers::{ArmCommand, ArmTarget, Clock, RobotDriver};

/// Feedback period of the arm (nanoseconds): 200 Hz.
pub const FEEDBACK_PERIOD_NS: u64 = 5_000_000;

/// What the fake saw of one arm's host (for tests).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FakeArmStats {
    /// Frames received.
    pub frames: u64,
    /// Frames of a known id with a wrong length (ignored, as the arm does).
    pub malformed: u64,
    /// Joint sets that moved the body.
    pub applied: u64,
    /// Joint sets ignored (motors off, wrong mode, quick stop).
    pub ignored: u64,
    /// Enable requests received.
    pub enable_requests: u64,
    /// The last control mode set (0x151 B0).
    pub ctrl_mode: u8,
    /// The last move mode set (0x151 B1).
    pub move_mode: u8,
    /// The last speed percentage set.
    pub speed_percent: u8,
    /// The last joint target (0.001°).
    pub target_mdeg: [i32; 6],
    /// The last gripper target (0.001 mm).
    pub gripper_um: i32,
    /// The last gripper effort (0.001 N·m).
    pub effort_mnm: u16,
}

#[derive(Default)]
struct Arm {
    stats: FakeArmStats,
    enabled: [bool; 6],
    gripper_enabled: bool,
    arm_status: u8,
    got: [bool; 3],
    pending: bool,
    last_fb_ns: Option<u64>,
    silent: bool,
    /// Frames to send before the next feedback (injected).
    inject: VecDeque<CanFrame>,
    /// Whether enable requests are ignored (a motor that will not enable).
    refuse_enable: bool,
}

struct Inner {
    body: Box<dyn RobotDriver>,
    clock: Box<dyn Clock>,
    arms: Vec<Arm>,
    /// Steps the body refused (the sim's own checks).
    body_errors: Vec<String>,
}

impl Inner {
    fn step(&mut self) {
        let Ok(state) = self.body.state() else {
            return;
        };
        let cmds: Vec<ArmCommand> = self
            .arms
            .iter()
            .zip(&state.arms)
            .map(|(a, s)| {
                if a.pending {
                    ArmCommand {
                        target: ArmTarget::Joints(
                            a.stats
                                .target_mdeg
                                .iter()
                                .map(|&m| f64::from(m) * protocol::RAD_PER_MDEG)
                                .collect(),
                        ),
                        gripper_width: f64::from(a.stats.gripper_um) * protocol::M_PER_UM,
                    }
                } else {
                    ArmCommand {
                        target: ArmTarget::Joints(s.q.clone()),
                        gripper_width: s.gripper_width,
                    }
                }
            })
            .collect();
        for a in &mut self.arms {
            if a.pending {
                a.stats.applied += 1;
            }
            a.pending = false;
        }
        if let Err(e) = self.body.command(&cmds) {
            // the body would not go there: what the arm reports as a collision
            self.body_errors.push(e.to_string());
            for a in &mut self.arms {
                a.arm_status = 0x07;
            }
        }
    }

    fn on_frame(&mut self, k: usize, f: &CanFrame) {
        let a = &mut self.arms[k];
        a.stats.frames += 1;
        let cmd = match protocol::decode_command(f) {
            Ok(c) => c,
            Err(_) => {
                a.stats.malformed += 1;
                return;
            }
        };
        match cmd {
            Command::MotionCtrl1 { emergency } => match emergency {
                protocol::QUICK_STOP => a.arm_status = 0x01,
                protocol::RESUME if a.arm_status == 0x01 => a.arm_status = 0x00,
                _ => {}
            },
            Command::Mode {
                ctrl_mode,
                move_mode,
                speed_percent,
                ..
            } => {
                a.stats.ctrl_mode = ctrl_mode;
                a.stats.move_mode = move_mode;
                a.stats.speed_percent = speed_percent;
            }
            Command::MotorEnable { motor, enable } => {
                a.stats.enable_requests += 1;
                if a.refuse_enable && enable {
                    return;
                }
                match motor {
                    1..=6 => a.enabled[usize::from(motor - 1)] = enable,
                    protocol::ALL_JOINT_MOTORS => a.enabled = [enable; 6],
                    0xFF => {
                        a.enabled = [enable; 6];
                        a.gripper_enabled = enable;
                    }
                    _ => {}
                }
            }
            Command::Gripper {
                stroke_um,
                effort_mnm,
                code,
                ..
            } => {
                a.stats.gripper_um = stroke_um;
                a.stats.effort_mnm = effort_mnm;
                a.gripper_enabled = code & 0x01 != 0;
            }
            Command::Joints { pair, mdeg } => {
                a.stats.target_mdeg[2 * pair] = mdeg[0];
                a.stats.target_mdeg[2 * pair + 1] = mdeg[1];
                a.got[pair] = true;
                if pair == 2 {
                    let complete = a.got == [true; 3];
                    a.got = [false; 3];
                    let moves = complete
                        && a.stats.ctrl_mode == protocol::CTRL_MODE_CAN
                        && a.stats.move_mode == protocol::MOVE_J
                        && a.enabled == [true; 6]
                        && a.arm_status == 0x00;
                    if !moves {
                        a.stats.ignored += 1;
                        return;
                    }
                    if a.pending {
                        // a second set before the other arm's: step with what is in
                        self.step();
                    }
                    self.arms[k].pending = true;
                    if self.arms.iter().all(|a| a.pending) {
                        self.step();
                    }
                }
            }
            Command::Other(_) => {}
        }
    }

    fn poll(&mut self, k: usize, out: &mut VecDeque<CanFrame>) {
        let now = self.clock.now_ns();
        out.extend(self.arms[k].inject.drain(..));
        let a = &self.arms[k];
        if a.silent || a.last_fb_ns.is_some_and(|t| now < t + FEEDBACK_PERIOD_NS) {
            return;
        }
        let Ok(state) = self.body.state() else {
            return;
        };
        let Some(s) = state.arms.get(k) else {
            return;
        };
        let a = &mut self.arms[k];
        a.last_fb_ns = Some(now);
        out.push_back(
            ArmStatus {
                ctrl_mode: a.stats.ctrl_mode,
                arm_status: a.arm_status,
                move_mode: a.stats.move_mode,
                teach_status: 0,
                motion_status: 0,
                trajectory_point: 0,
                err_code: 0,
            }
            .frame(),
        );
        let mdeg: Vec<i32> =
            s.q.iter()
                .map(|&q| protocol::mdeg_of_rad(q).unwrap_or(0))
                .collect();
        for p in 0..3 {
            out.push_back(protocol::joint_feedback(p, [mdeg[2 * p], mdeg[2 * p + 1]]));
        }
        out.push_back(
            GripperFeedback {
                stroke_um: protocol::um_of_m(s.gripper_width).unwrap_or(0),
                effort_mnm: 0,
                status: if a.gripper_enabled {
                    protocol::GRIPPER_STATUS_ENABLED
                } else {
                    0
                },
            }
            .frame(),
        );
        for (j, &en) in a.enabled.iter().enumerate() {
            out.push_back(
                LowSpeed {
                    joint: j,
                    voltage_dv: 240,
                    driver_temp_c: 35,
                    motor_temp_c: 30,
                    foc_status: if en { protocol::FOC_STATUS_ENABLED } else { 0 },
                    bus_current_ma: 0,
                }
                .frame(),
            );
        }
    }
}

/// The fake controller of a rig's PiPERs (one bus per arm, see [`FakePiper::bus`]).
#[derive(Clone)]
pub struct FakePiper(Arc<Mutex<Inner>>);

struct Port(Arc<Mutex<Inner>>, usize);

impl CanDevice for Port {
    fn on_frame(&mut self, frame: &CanFrame) {
        lock(&self.0).on_frame(self.1, frame);
    }
    fn poll(&mut self, out: &mut VecDeque<CanFrame>) {
        lock(&self.0).poll(self.1, out);
    }
}

fn lock(m: &Arc<Mutex<Inner>>) -> MutexGuard<'_, Inner> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl FakePiper {
    /// A fake for `arms` arms moving `body` (connected and activated here),
    /// on `clock` (the loop's clock, so feedback comes at 200 Hz of it).
    /// Motors start disabled, in standby, as a PiPER powers up.
    pub fn new(
        mut body: Box<dyn RobotDriver>,
        clock: Box<dyn Clock>,
        arms: usize,
    ) -> Result<Self, crate::drivers::DriverError> {
        if body.lifecycle() == crate::drivers::Lifecycle::Unconfigured {
            body.connect()?;
        }
        body.activate()?;
        Ok(Self(Arc::new(Mutex::new(Inner {
            body,
            clock,
            arms: (0..arms).map(|_| Arm::default()).collect(),
            body_errors: Vec::new(),
        }))))
    }

    /// The host end of arm `k`'s bus, named `interface`.
    pub fn bus(&self, k: usize, interface: &str) -> MemBus {
        MemBus::new(interface, Arc::new(Mutex::new(Port(self.0.clone(), k))))
    }

    /// What arm `k`'s host sent (a default for an arm the fake does not have).
    pub fn stats(&self, k: usize) -> FakeArmStats {
        lock(&self.0)
            .arms
            .get(k)
            .map(|a| a.stats.clone())
            .unwrap_or_default()
    }

    /// Sets arm `k`'s status byte (0x01 emergency stop, 0x07 collision, ...).
    pub fn set_arm_status(&self, k: usize, status: u8) {
        if let Some(a) = lock(&self.0).arms.get_mut(k) {
            a.arm_status = status;
        }
    }

    /// Arm `k` stops (or resumes) sending feedback: a cable pulled.
    pub fn set_silent(&self, k: usize, silent: bool) {
        if let Some(a) = lock(&self.0).arms.get_mut(k) {
            a.silent = silent;
        }
    }

    /// Arm `k` ignores enable requests (a motor that will not enable).
    pub fn set_refuse_enable(&self, k: usize, refuse: bool) {
        if let Some(a) = lock(&self.0).arms.get_mut(k) {
            a.refuse_enable = refuse;
        }
    }

    /// Arm `k` sends `frame` before its next feedback (a malformed frame,
    /// an id nobody asked for).
    pub fn inject(&self, k: usize, frame: CanFrame) {
        if let Some(a) = lock(&self.0).arms.get_mut(k) {
            a.inject.push_back(frame);
        }
    }

    /// What the body refused (each made the arms report a collision).
    pub fn body_errors(&self) -> Vec<String> {
        lock(&self.0).body_errors.clone()
    }
}
