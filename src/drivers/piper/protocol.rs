//! The PiPER's CAN messages (AgileX piper_sdk protocol "V2", SDK 0.6.1):
//! what the host sends and what the arm reports, with their units. Every
//! multi-byte integer is big-endian. Ids, byte layouts and units are facts
//! from the public SDK (`piper_msgs/msg_v2/can_id.py`,
//! `protocol/protocol_v2/piper_protocol_v2.py`, `feedback/*.py`), as
//! gathered in the project's reference notes; the code is ours.
//!
//! Units on the wire: joint angles 0.001° (i32), gripper stroke 0.001 mm
//! (i32, the full opening between the fingers), gripper effort 0.001 N·m.

use super::super::can::CanFrame;

/// Motion control 1: quick stop / resume (B0), track and teach control.
pub const ID_MOTION_CTRL_1: u16 = 0x150;
/// Motion control 2: control mode, move mode, speed, MIT mode.
pub const ID_MODE_CTRL: u16 = 0x151;
/// Joint control J1 J2 (then J3 J4 at +1, J5 J6 at +2).
pub const ID_JOINT_CTRL_12: u16 = 0x155;
/// Gripper control.
pub const ID_GRIPPER_CTRL: u16 = 0x159;
/// Motor enable / disable.
pub const ID_MOTOR_ENABLE: u16 = 0x471;
/// Arm status feedback.
pub const ID_STATUS: u16 = 0x2A1;
/// Joint feedback J1 J2 (then J3 J4 at +1, J5 J6 at +2).
pub const ID_JOINT_FB_12: u16 = 0x2A5;
/// Gripper feedback.
pub const ID_GRIPPER_FB: u16 = 0x2A8;
/// Low-speed driver feedback of joint 1 (joint k at +k-1, up to 0x266).
pub const ID_LOW_SPEED_1: u16 = 0x261;

/// Control mode 0x01: commands come over CAN.
pub const CTRL_MODE_CAN: u8 = 0x01;
/// Move mode 0x01: MOVE J (joint targets).
pub const MOVE_J: u8 = 0x01;
/// MIT mode byte 0x00: position-velocity control.
pub const MIT_POSITION_VELOCITY: u8 = 0x00;
/// 0x150 B0: quick stop.
pub const QUICK_STOP: u8 = 0x01;
/// 0x150 B0: resume after a quick stop.
pub const RESUME: u8 = 0x02;
/// 0x471 motor byte for every joint motor (what the SDK's `EnablePiper` sends).
pub const ALL_JOINT_MOTORS: u8 = 7;
/// 0x159 B6: gripper enabled.
pub const GRIPPER_ENABLE: u8 = 0x01;
/// 0x2A8 B6 bit 6: the gripper driver is enabled.
pub const GRIPPER_STATUS_ENABLED: u8 = 1 << 6;
/// 0x261..0x266 B5 bit 6: the joint's driver is enabled.
pub const FOC_STATUS_ENABLED: u8 = 1 << 6;

/// Radians per wire unit of joint angle (0.001°).
pub const RAD_PER_MDEG: f64 = std::f64::consts::PI / 180_000.0;
/// Metres per wire unit of gripper stroke (0.001 mm).
pub const M_PER_UM: f64 = 1e-6;

/// A joint angle (radians) on the wire (0.001°, rounded); `None` when it
/// is not finite or does not fit an i32.
pub fn mdeg_of_rad(rad: f64) -> Option<i32> {
    let v = (rad / RAD_PER_MDEG).round();
    (v.is_finite() && v >= f64::from(i32::MIN) && v <= f64::from(i32::MAX)).then_some(v as i32)
}

/// A gripper opening (metres) on the wire (0.001 mm, rounded); `None`
/// when it is not finite or does not fit an i32.
pub fn um_of_m(m: f64) -> Option<i32> {
    let v = (m / M_PER_UM).round();
    (v.is_finite() && v >= f64::from(i32::MIN) && v <= f64::from(i32::MAX)).then_some(v as i32)
}

fn pair(id: u16, a: i32, b: i32) -> CanFrame {
    let mut d = [0u8; 8];
    d[..4].copy_from_slice(&a.to_be_bytes());
    d[4..].copy_from_slice(&b.to_be_bytes());
    CanFrame::new(id, &d)
}

/// 0x151: control mode, move mode, speed (percent, 0..=100) and MIT mode.
pub fn mode_ctrl(ctrl_mode: u8, move_mode: u8, speed_percent: u8, mit_mode: u8) -> CanFrame {
    CanFrame::new(
        ID_MODE_CTRL,
        &[
            ctrl_mode,
            move_mode,
            speed_percent.min(100),
            mit_mode,
            0,
            0,
            0,
            0,
        ],
    )
}

/// 0x155..0x157: the six joint targets (0.001°).
pub fn joint_ctrl(mdeg: &[i32; 6]) -> [CanFrame; 3] {
    [
        pair(ID_JOINT_CTRL_12, mdeg[0], mdeg[1]),
        pair(ID_JOINT_CTRL_12 + 1, mdeg[2], mdeg[3]),
        pair(ID_JOINT_CTRL_12 + 2, mdeg[4], mdeg[5]),
    ]
}

/// 0x159: gripper stroke (0.001 mm), effort (0.001 N·m, 0..=5000), enable
/// code (B6) and set-zero byte (B7, 0 = no).
pub fn gripper_ctrl(stroke_um: i32, effort_mnm: u16, code: u8, set_zero: u8) -> CanFrame {
    let mut d = [0u8; 8];
    d[..4].copy_from_slice(&stroke_um.to_be_bytes());
    d[4..6].copy_from_slice(&effort_mnm.min(5000).to_be_bytes());
    d[6] = code;
    d[7] = set_zero;
    CanFrame::new(ID_GRIPPER_CTRL, &d)
}

/// 0x471: enable (`true`) or disable a motor (1..=6 a joint,
/// [`ALL_JOINT_MOTORS`] every joint, 0xFF every motor with the gripper).
pub fn motor_enable(motor: u8, enable: bool) -> CanFrame {
    CanFrame::new(
        ID_MOTOR_ENABLE,
        &[motor, if enable { 0x02 } else { 0x01 }, 0, 0, 0, 0, 0, 0],
    )
}

/// 0x150 with B0 = [`QUICK_STOP`] or [`RESUME`].
pub fn motion_ctrl_1(emergency: u8) -> CanFrame {
    CanFrame::new(ID_MOTION_CTRL_1, &[emergency, 0, 0, 0, 0, 0, 0, 0])
}

/// The arm status (0x2A1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArmStatus {
    /// B0: control mode (0x00 standby, 0x01 CAN command, ...).
    pub ctrl_mode: u8,
    /// B1: arm status (0x00 normal, 0x01 emergency stop, 0x07 collision, ...).
    pub arm_status: u8,
    /// B2: move mode fed back (0x01 MOVE J).
    pub move_mode: u8,
    /// B3: teach status.
    pub teach_status: u8,
    /// B4: motion status (0 target reached, 1 not reached).
    pub motion_status: u8,
    /// B5: trajectory point number.
    pub trajectory_point: u8,
    /// B6..B7: error bits (joint angle over limit, joint communication error).
    pub err_code: u16,
}

impl ArmStatus {
    /// The arm status byte's name (SDK documentation).
    pub fn arm_status_name(&self) -> &'static str {
        match self.arm_status {
            0x00 => "normal",
            0x01 => "emergency stop",
            0x02 => "no solution",
            0x03 => "singularity",
            0x04 => "target angle over limit",
            0x05 => "joint communication error",
            0x06 => "joint brake not released",
            0x07 => "collision",
            0x08 => "overspeed while teaching",
            0x09 => "joint status abnormal",
            0x0A => "other error",
            0x0B => "teach record",
            0x0C => "teach execute",
            0x0D => "teach pause",
            0x0E => "main controller NTC over temperature",
            _ => "unknown",
        }
    }

    /// The encoded frame (what the arm sends; the fake arm uses it).
    pub fn frame(&self) -> CanFrame {
        let e = self.err_code.to_be_bytes();
        CanFrame::new(
            ID_STATUS,
            &[
                self.ctrl_mode,
                self.arm_status,
                self.move_mode,
                self.teach_status,
                self.motion_status,
                self.trajectory_point,
                e[0],
                e[1],
            ],
        )
    }
}

/// The gripper feedback (0x2A8).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GripperFeedback {
    /// Opening (0.001 mm).
    pub stroke_um: i32,
    /// Effort (0.001 N·m).
    pub effort_mnm: i16,
    /// Status bits (b6 enabled, b7 zeroed; b0..b5 faults).
    pub status: u8,
}

impl GripperFeedback {
    /// The encoded frame (what the arm sends).
    pub fn frame(&self) -> CanFrame {
        let mut d = [0u8; 8];
        d[..4].copy_from_slice(&self.stroke_um.to_be_bytes());
        d[4..6].copy_from_slice(&self.effort_mnm.to_be_bytes());
        d[6] = self.status;
        CanFrame::new(ID_GRIPPER_FB, &d)
    }
}

/// One joint driver's low-speed feedback (0x261..0x266).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LowSpeed {
    /// Joint index (0..6).
    pub joint: usize,
    /// Driver voltage (0.1 V).
    pub voltage_dv: u16,
    /// Driver temperature (°C).
    pub driver_temp_c: i16,
    /// Motor temperature (°C).
    pub motor_temp_c: i8,
    /// Driver status bits (b6 enabled; b0..b5, b7 faults).
    pub foc_status: u8,
    /// Bus current (0.001 A).
    pub bus_current_ma: u16,
}

impl LowSpeed {
    /// The encoded frame (what the arm sends).
    pub fn frame(&self) -> CanFrame {
        let mut d = [0u8; 8];
        d[..2].copy_from_slice(&self.voltage_dv.to_be_bytes());
        d[2..4].copy_from_slice(&self.driver_temp_c.to_be_bytes());
        d[4] = self.motor_temp_c as u8;
        d[5] = self.foc_status;
        d[6..].copy_from_slice(&self.bus_current_ma.to_be_bytes());
        CanFrame::new(ID_LOW_SPEED_1 + self.joint as u16, &d)
    }
}

/// A decoded frame from the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feedback {
    /// 0x2A1.
    Status(ArmStatus),
    /// 0x2A5..0x2A7: joints `2 * pair` and `2 * pair + 1` (0.001°).
    Joints {
        /// 0, 1 or 2.
        pair: usize,
        /// The two angles (0.001°).
        mdeg: [i32; 2],
    },
    /// 0x2A8.
    Gripper(GripperFeedback),
    /// 0x261..0x266.
    LowSpeed(LowSpeed),
    /// An id this driver does not use (end pose, high-speed driver
    /// feedback, configuration answers, the host's own commands).
    Other(u16),
}

/// The joint feedback frame of joints `2 * pair`, `2 * pair + 1` (what the arm sends).
pub fn joint_feedback(pair_index: usize, mdeg: [i32; 2]) -> CanFrame {
    pair(ID_JOINT_FB_12 + pair_index as u16, mdeg[0], mdeg[1])
}

/// A frame of a known id with a data length other than its layout's.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("frame {id:#05x}: {len} data bytes, its layout has {want}")]
pub struct Malformed {
    /// The id.
    pub id: u16,
    /// Its data length.
    pub len: u8,
    /// The layout's.
    pub want: u8,
}

fn be_i32(b: &[u8]) -> i32 {
    i32::from_be_bytes([b[0], b[1], b[2], b[3]])
}

/// `f`'s data bytes when it has exactly `want` of them, else [`Malformed`].
fn sized(f: &CanFrame, want: u8) -> Result<&[u8], Malformed> {
    if f.len == want {
        Ok(f.bytes())
    } else {
        Err(Malformed {
            id: f.id,
            len: f.len,
            want,
        })
    }
}

/// Decodes one frame from the arm; a known id with the wrong length is
/// [`Malformed`] (never a panic, never a guess).
pub fn decode(f: &CanFrame) -> Result<Feedback, Malformed> {
    let want = |n: u8| sized(f, n);
    Ok(match f.id {
        ID_STATUS => {
            let d = want(8)?;
            Feedback::Status(ArmStatus {
                ctrl_mode: d[0],
                arm_status: d[1],
                move_mode: d[2],
                teach_status: d[3],
                motion_status: d[4],
                trajectory_point: d[5],
                err_code: u16::from_be_bytes([d[6], d[7]]),
            })
        }
        id if (ID_JOINT_FB_12..ID_JOINT_FB_12 + 3).contains(&id) => {
            let d = want(8)?;
            Feedback::Joints {
                pair: usize::from(id - ID_JOINT_FB_12),
                mdeg: [be_i32(&d[..4]), be_i32(&d[4..])],
            }
        }
        ID_GRIPPER_FB => {
            let d = want(8)?;
            Feedback::Gripper(GripperFeedback {
                stroke_um: be_i32(&d[..4]),
                effort_mnm: i16::from_be_bytes([d[4], d[5]]),
                status: d[6],
            })
        }
        id if (ID_LOW_SPEED_1..ID_LOW_SPEED_1 + 6).contains(&id) => {
            let d = want(8)?;
            Feedback::LowSpeed(LowSpeed {
                joint: usize::from(id - ID_LOW_SPEED_1),
                voltage_dv: u16::from_be_bytes([d[0], d[1]]),
                driver_temp_c: i16::from_be_bytes([d[2], d[3]]),
                motor_temp_c: d[4] as i8,
                foc_status: d[5],
                bus_current_ma: u16::from_be_bytes([d[6], d[7]]),
            })
        }
        id => Feedback::Other(id),
    })
}

/// A decoded frame from the host (what the fake arm understands).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// 0x150 B0.
    MotionCtrl1 {
        /// 0x01 quick stop, 0x02 resume, 0x00 nothing.
        emergency: u8,
    },
    /// 0x151.
    Mode {
        /// B0.
        ctrl_mode: u8,
        /// B1.
        move_mode: u8,
        /// B2 (percent).
        speed_percent: u8,
        /// B3.
        mit_mode: u8,
    },
    /// 0x155..0x157.
    Joints {
        /// 0, 1 or 2.
        pair: usize,
        /// The two targets (0.001°).
        mdeg: [i32; 2],
    },
    /// 0x159.
    Gripper {
        /// Stroke (0.001 mm).
        stroke_um: i32,
        /// Effort (0.001 N·m).
        effort_mnm: u16,
        /// B6 enable code.
        code: u8,
        /// B7 set-zero.
        set_zero: u8,
    },
    /// 0x471.
    MotorEnable {
        /// B0 motor.
        motor: u8,
        /// B1 = 0x02.
        enable: bool,
    },
    /// Any other id.
    Other(u16),
}

/// Decodes one frame from the host.
pub fn decode_command(f: &CanFrame) -> Result<Command, Malformed> {
    let want = |n: u8| sized(f, n);
    Ok(match f.id {
        ID_MOTION_CTRL_1 => Command::MotionCtrl1 {
            emergency: want(8)?[0],
        },
        ID_MODE_CTRL => {
            let d = want(8)?;
            Command::Mode {
                ctrl_mode: d[0],
                move_mode: d[1],
                speed_percent: d[2],
                mit_mode: d[3],
            }
        }
        id if (ID_JOINT_CTRL_12..ID_JOINT_CTRL_12 + 3).contains(&id) => {
            let d = want(8)?;
            Command::Joints {
                pair: usize::from(id - ID_JOINT_CTRL_12),
                mdeg: [be_i32(&d[..4]), be_i32(&d[4..])],
            }
        }
        ID_GRIPPER_CTRL => {
            let d = want(8)?;
            Command::Gripper {
                stroke_um: be_i32(&d[..4]),
                effort_mnm: u16::from_be_bytes([d[4], d[5]]),
                code: d[6],
                set_zero: d[7],
            }
        }
        ID_MOTOR_ENABLE => {
            let d = want(8)?;
            Command::MotorEnable {
                motor: d[0],
                enable: d[1] == 0x02,
            }
        }
        id => Command::Other(id),
    })
}
