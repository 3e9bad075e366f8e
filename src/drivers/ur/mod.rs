//! The UR5e (e-Series, PolyScope 5) with a WSG-50: RTDE for state and
//! setpoints, a control script r2rgen writes and sends, the dashboard
//! server for power, brakes and modes, and the gripper on its own socket.
//!
//! The control script ([`control_script`]) runs `servoj` in a thread
//! towards six joint targets the host writes into RTDE input registers of
//! the external-client range (24..47), and sets an RTDE watchdog on the
//! host's counter register: when the host stops writing (a crash, a
//! stalled loop, a pulled cable) the controller stops the program and the
//! arm holds. Registers:
//!
//! | register | meaning |
//! |---|---|
//! | `input_int_register_24` | 1 servo to the target, 0 hold (decelerate and stay) |
//! | `input_int_register_25` | counter, +1 per write (the watchdog's variable) |
//! | `input_double_register_24..29` | joint targets, radians, chain order |
//! | `output_int_register_24` | 1 once the script runs |
//!
//! Frames: joints are the controller's (equal to the URDF's chain order
//! and zero); `base_from_ee` is the rig URDF's forward kinematics of the
//! measured joints, so the TCP is the rig's (between the WSG pads), not
//! the pendant's. The controller's own `actual_TCP_pose` is in its base
//! frame, a half turn about z from the URDF's `base_link`; `driver check`
//! prints it as the controller reports it.

pub mod fake;
pub mod rtde;

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use rtde::{RtdeClient, Value};

use super::wsg::WsgClient;
use super::{
    ArmCommand, ArmTarget, Clock, DriverError, Lifecycle, RobotDriver, RobotMode, RobotState,
};
use crate::robot::Rig;

/// The output recipe r2rgen asks for, in order.
pub const OUTPUTS: [&str; 9] = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "speed_scaling",
    "output_int_register_24",
];

/// The input recipe: command, counter, six joint targets.
pub const INPUTS: [&str; 8] = [
    "input_int_register_24",
    "input_int_register_25",
    "input_double_register_24",
    "input_double_register_25",
    "input_double_register_26",
    "input_double_register_27",
    "input_double_register_28",
    "input_double_register_29",
];

/// `robot_mode` RUNNING.
pub const ROBOT_MODE_RUNNING: i64 = 7;
/// `runtime_state` PLAYING.
pub const RUNTIME_PLAYING: i64 = 2;

/// The name of a `robot_mode` value.
pub fn robot_mode_name(m: i64) -> &'static str {
    match m {
        -1 => "NO_CONTROLLER",
        0 => "DISCONNECTED",
        1 => "CONFIRM_SAFETY",
        2 => "BOOTING",
        3 => "POWER_OFF",
        4 => "POWER_ON",
        5 => "IDLE",
        6 => "BACKDRIVE",
        7 => "RUNNING",
        8 => "UPDATING_FIRMWARE",
        _ => "unknown",
    }
}

/// The name of a `safety_mode` value.
pub fn safety_mode_name(m: i64) -> &'static str {
    match m {
        1 => "NORMAL",
        2 => "REDUCED",
        3 => "PROTECTIVE_STOP",
        4 => "RECOVERY",
        5 => "SAFEGUARD_STOP",
        6 => "SYSTEM_EMERGENCY_STOP",
        7 => "ROBOT_EMERGENCY_STOP",
        8 => "VIOLATION",
        9 => "FAULT",
        10 => "VALIDATE_JOINT_ID",
        11 => "UNDEFINED",
        12 => "AUTOMATIC_MODE_SAFEGUARD_STOP",
        13 => "SYSTEM_THREE_POSITION_ENABLING_STOP",
        _ => "unknown",
    }
}

/// Where the controller's services are and how the driver runs them.
#[derive(Debug, Clone, PartialEq)]
pub struct UrConfig {
    /// RTDE, `host:30004`.
    pub rtde: String,
    /// Where the control script is sent (`host:30003`, the script port).
    pub script: String,
    /// The dashboard server, `host:29999`.
    pub dashboard: String,
    /// The WSG-50, `gripper-host:1000`.
    pub gripper: String,
    /// Commands per second (Hz): 500 on an e-Series.
    pub servo_hz: f64,
    /// servoj lookahead time (s, 0.03..=0.2).
    pub lookahead_s: f64,
    /// servoj gain (100..=2000).
    pub gain: f64,
    /// The RTDE watchdog's minimum write rate (Hz): fewer host writes per
    /// second than this and the controller stops the script.
    pub watchdog_hz: f64,
    /// No RTDE package for this long means the link is gone (ms).
    pub feedback_timeout_ms: u64,
    /// Each connect step, power-on and brake release wait at most this (ms).
    pub connect_timeout_ms: u64,
    /// Whether `connect` powers the arm on and releases the brakes.
    pub power_on: bool,
    /// Gripper finger speed (m/s).
    pub gripper_speed_m_s: f64,
    /// Gripper force limit (N).
    pub gripper_force_n: f64,
    /// A gripper target this far from the last one sent is sent (m).
    pub gripper_deadband_m: f64,
    /// The arm alone, no WSG-50 (`driver check --no-gripper`): nothing is
    /// dialled at `gripper`, the state's width is 0 and width commands are
    /// dropped. For checking an arm; a deploy needs its gripper.
    pub no_gripper: bool,
}

impl UrConfig {
    /// The standard ports on `host` and the WSG-50 on `gripper_host:1000`.
    pub fn for_hosts(host: &str, gripper_host: &str) -> Self {
        Self {
            rtde: format!("{host}:30004"),
            script: format!("{host}:30003"),
            dashboard: format!("{host}:29999"),
            gripper: format!("{gripper_host}:1000"),
            servo_hz: 500.0,
            lookahead_s: 0.1,
            gain: 300.0,
            watchdog_hz: 10.0,
            feedback_timeout_ms: 50,
            connect_timeout_ms: 3000,
            power_on: true,
            gripper_speed_m_s: 0.1,
            gripper_force_n: 20.0,
            gripper_deadband_m: 0.002,
            no_gripper: false,
        }
    }
}

/// The URScript program the driver sends (see the module's register table).
pub fn control_script(cfg: &UrConfig) -> String {
    let dt = 1.0 / cfg.servo_hz;
    let q = (24..30)
        .map(|i| format!("read_input_float_register({i})"))
        .collect::<Vec<_>>()
        .join(", ");
    format!(
        "def r2rgen_control():\n\
         \x20 # r2rgen control script 1: servoj to input_double_register_24..29 while input_int_register_24 == 1\n\
         \x20 rtde_set_watchdog(\"input_int_register_25\", {wd}, \"STOP\")\n\
         \x20 global target = get_actual_joint_positions()\n\
         \x20 global mode = 0\n\
         \x20 thread servo_thread():\n\
         \x20   while True:\n\
         \x20     if mode == 1:\n\
         \x20       servoj(target, t={dt}, lookahead_time={la}, gain={gain})\n\
         \x20     else:\n\
         \x20       stopj(4.0)\n\
         \x20       sync()\n\
         \x20     end\n\
         \x20   end\n\
         \x20 end\n\
         \x20 thread_servo = run servo_thread()\n\
         \x20 write_output_integer_register(24, 1)\n\
         \x20 while True:\n\
         \x20   mode = read_input_integer_register(24)\n\
         \x20   if mode == 1:\n\
         \x20     target = [{q}]\n\
         \x20   end\n\
         \x20   sync()\n\
         \x20 end\n\
         end\n",
        wd = cfg.watchdog_hz,
        dt = dt,
        la = cfg.lookahead_s,
        gain = cfg.gain,
        q = q
    )
}

/// A dashboard server session (ASCII lines, `\n`-terminated).
pub struct Dashboard {
    addr: String,
    stream: BufReader<TcpStream>,
    /// The greeting line.
    pub greeting: String,
}

impl Dashboard {
    /// Connects and reads the greeting.
    pub fn connect(addr: &str, timeout: Duration) -> Result<Self, String> {
        let e = |w: String| format!("dashboard {addr}: {w}");
        let s = super::wsg::connect_tcp(addr, timeout).map_err(e)?;
        s.set_read_timeout(Some(timeout))
            .map_err(|x| e(x.to_string()))?;
        s.set_write_timeout(Some(timeout))
            .map_err(|x| e(x.to_string()))?;
        let mut d = Self {
            addr: addr.into(),
            stream: BufReader::new(s),
            greeting: String::new(),
        };
        d.greeting = d.line()?;
        Ok(d)
    }

    fn line(&mut self) -> Result<String, String> {
        let mut l = String::new();
        match self.stream.read_line(&mut l) {
            Ok(0) => Err(format!("dashboard {}: closed", self.addr)),
            Ok(_) => Ok(l.trim_end().to_string()),
            Err(x)
                if matches!(
                    x.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                Err(format!("dashboard {}: no reply in time", self.addr))
            }
            Err(x) => Err(format!("dashboard {}: {x}", self.addr)),
        }
    }

    /// Sends `cmd` and returns the reply line.
    pub fn command(&mut self, cmd: &str) -> Result<String, String> {
        self.stream
            .get_mut()
            .write_all(format!("{cmd}\n").as_bytes())
            .map_err(|x| format!("dashboard {}: {x}", self.addr))?;
        self.line()
    }

    /// `robotmode`: the mode's name (`RUNNING`).
    pub fn robot_mode(&mut self) -> Result<String, String> {
        let r = self.command("robotmode")?;
        r.strip_prefix("Robotmode: ")
            .map(str::to_string)
            .ok_or_else(|| format!("dashboard {}: robotmode answered {r:?}", self.addr))
    }

    /// `safetymode`: the mode's name (`NORMAL`).
    pub fn safety_mode(&mut self) -> Result<String, String> {
        let r = self.command("safetymode")?;
        r.strip_prefix("Safetymode: ")
            .map(str::to_string)
            .ok_or_else(|| format!("dashboard {}: safetymode answered {r:?}", self.addr))
    }

    /// Sends `cmd`, checks the reply starts with `expect`, then polls
    /// `robotmode` until it is `until` or `timeout` passes.
    pub fn until_mode(
        &mut self,
        cmd: &str,
        expect: &str,
        until: &str,
        timeout: Duration,
    ) -> Result<(), String> {
        let r = self.command(cmd)?;
        if !r.starts_with(expect) {
            return Err(format!("dashboard {}: {cmd:?} answered {r:?}", self.addr));
        }
        let start = Instant::now();
        loop {
            let m = self.robot_mode()?;
            if m == until {
                return Ok(());
            }
            if start.elapsed() > timeout {
                return Err(format!(
                    "dashboard {}: after {cmd:?} the robot mode is {m}, not {until}, after {} ms",
                    self.addr,
                    timeout.as_millis()
                ));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// `unlock protective stop`.
    pub fn unlock_protective_stop(&mut self) -> Result<(), String> {
        let r = self.command("unlock protective stop")?;
        if r.starts_with("Protective stop releasing") {
            Ok(())
        } else {
            Err(format!("dashboard {}: unlock answered {r:?}", self.addr))
        }
    }
}

/// The UR5e + WSG-50 driver.
pub struct Ur5eRobot {
    name: String,
    rig: Rig,
    cfg: UrConfig,
    clock: Box<dyn Clock>,
    lifecycle: Lifecycle,
    dashboard: Option<Dashboard>,
    rtde: Option<RtdeClient>,
    gripper: Option<WsgClient>,
    counter: i32,
    gripper_sent: Option<f64>,
}

fn field<'v>(rtde: &RtdeClient, values: &'v [Value], name: &str) -> Option<&'v Value> {
    rtde.output.index(name).and_then(|i| values.get(i))
}

impl Ur5eRobot {
    /// A driver for `rig` (one 6-joint arm with a gripper), stamping with `clock`.
    pub fn new(rig: &Rig, cfg: UrConfig, clock: Box<dyn Clock>) -> Result<Self, DriverError> {
        let name = format!("ur5e {}", cfg.rtde);
        let refused = |why: String| DriverError::Refused {
            device: name.clone(),
            why,
        };
        if rig.arms.len() != 1 || rig.arms[0].chain.dof() != 6 || rig.arms[0].gripper.is_none() {
            return Err(refused(format!(
                "rig {} is not one 6-joint arm with a gripper",
                rig.name
            )));
        }
        if !(cfg.servo_hz.is_finite() && cfg.servo_hz > 0.0 && cfg.servo_hz <= 500.0) {
            return Err(refused(format!(
                "servo rate {} Hz (an e-Series takes up to 500)",
                cfg.servo_hz
            )));
        }
        if !(cfg.watchdog_hz.is_finite() && cfg.watchdog_hz > 0.0 && cfg.watchdog_hz < cfg.servo_hz)
        {
            return Err(refused(format!("watchdog rate {} Hz", cfg.watchdog_hz)));
        }
        Ok(Self {
            name,
            rig: rig.clone(),
            cfg,
            clock,
            lifecycle: Lifecycle::Unconfigured,
            dashboard: None,
            rtde: None,
            gripper: None,
            counter: 0,
            gripper_sent: None,
        })
    }

    fn refused(&self, why: impl Into<String>) -> DriverError {
        DriverError::Refused {
            device: self.name.clone(),
            why: why.into(),
        }
    }

    fn gone(&self, why: impl Into<String>) -> DriverError {
        DriverError::Disconnected {
            device: self.name.clone(),
            why: why.into(),
        }
    }

    fn lifecycle_error(&self, call: &'static str) -> DriverError {
        DriverError::Lifecycle {
            device: self.name.clone(),
            call,
            state: self.lifecycle,
        }
    }

    fn timeout(&self) -> Duration {
        Duration::from_millis(self.cfg.connect_timeout_ms)
    }

    /// The controller's version (once connected).
    pub fn controller_version(&self) -> Option<rtde::ControllerVersion> {
        self.rtde.as_ref().map(|r| r.version)
    }

    /// The newest output package by field name (once connected).
    pub fn latest(&self) -> Option<Vec<(String, Value)>> {
        let r = self.rtde.as_ref()?;
        let s = r.stream();
        let v = s.values?;
        Some(r.output.names.iter().cloned().zip(v).collect())
    }

    /// RTDE packages received and malformed so far, and text messages.
    pub fn stream_counts(&self) -> Option<(u64, u64, Vec<String>)> {
        let s = self.rtde.as_ref()?.stream();
        Some((s.packages, s.malformed, s.messages))
    }

    /// Width reports the gripper has sent so far.
    pub fn gripper_reports(&self) -> u64 {
        self.gripper.as_ref().map_or(0, |g| g.stream().reports)
    }

    /// The dashboard session (once connected), for `unlock protective stop`
    /// and the like: a person's decision, never the loop's.
    pub fn dashboard(&mut self) -> Option<&mut Dashboard> {
        self.dashboard.as_mut()
    }

    /// The newest values, failing when the link is gone or stale.
    fn fresh(&self) -> Result<Vec<Value>, DriverError> {
        let r = self
            .rtde
            .as_ref()
            .ok_or_else(|| self.gone("not connected"))?;
        let s = r.stream();
        if let Some(why) = s.ended {
            return Err(self.gone(why));
        }
        let limit = Duration::from_millis(self.cfg.feedback_timeout_ms);
        match (s.values, s.received) {
            (Some(v), Some(t)) if t.elapsed() <= limit => Ok(v),
            (Some(_), Some(t)) => Err(self.gone(format!(
                "no RTDE package for {} ms (limit {} ms)",
                t.elapsed().as_millis(),
                self.cfg.feedback_timeout_ms
            ))),
            _ => Err(self.gone("no RTDE package yet")),
        }
    }

    fn modes(&self, v: &[Value]) -> (i64, i64, i64, i64) {
        let Some(r) = self.rtde.as_ref() else {
            return (-1, 11, 0, 0);
        };
        let i = |n: &str| field(r, v, n).and_then(Value::as_i64).unwrap_or(-1);
        (
            i("robot_mode"),
            i("safety_mode"),
            i("runtime_state"),
            i("output_int_register_24"),
        )
    }

    fn send_inputs(&mut self, mode: i32, q: [f64; 6]) -> Result<(), DriverError> {
        self.counter = self.counter.wrapping_add(1);
        let mut v = vec![Value::I32(mode), Value::I32(self.counter)];
        v.extend(q.iter().map(|&x| Value::Double(x)));
        let addr = self.cfg.rtde.clone();
        self.rtde
            .as_mut()
            .ok_or_else(|| DriverError::Disconnected {
                device: addr.clone(),
                why: "not connected".into(),
            })?
            .send(0, &v)
            .map_err(|e| DriverError::Disconnected {
                device: format!("ur5e {addr}"),
                why: e.to_string(),
            })
    }

    fn measured_q(&self, v: &[Value]) -> Result<[f64; 6], DriverError> {
        let r = self
            .rtde
            .as_ref()
            .ok_or_else(|| self.gone("not connected"))?;
        field(r, v, "actual_q")
            .and_then(Value::as_vec6)
            .ok_or_else(|| self.refused("no actual_q in the output recipe"))
    }

    fn send_script(&self) -> Result<(), DriverError> {
        let e = |w: String| self.refused(format!("control script to {}: {w}", self.cfg.script));
        let mut s = super::wsg::connect_tcp(&self.cfg.script, self.timeout()).map_err(e)?;
        s.set_write_timeout(Some(self.timeout()))
            .map_err(|x| e(x.to_string()))?;
        s.write_all(control_script(&self.cfg).as_bytes())
            .map_err(|x| e(x.to_string()))?;
        Ok(())
    }

    /// Waits (up to the connect timeout) until `ok` holds for the stream's values.
    fn wait_for(
        &mut self,
        what: &str,
        ok: impl Fn(&Self, &[Value]) -> bool,
        mut each: impl FnMut(&mut Self) -> Result<(), DriverError>,
    ) -> Result<(), DriverError> {
        let start = Instant::now();
        loop {
            each(self)?;
            if let Ok(v) = self.fresh()
                && ok(self, &v)
            {
                return Ok(());
            }
            if start.elapsed() > self.timeout() {
                let now = self
                    .fresh()
                    .map(|v| {
                        let (rm, sm, rs, reg) = self.modes(&v);
                        format!(
                            "robot mode {}, safety mode {}, runtime state {rs}, output_int_register_24 {reg}",
                            robot_mode_name(rm),
                            safety_mode_name(sm)
                        )
                    })
                    .unwrap_or_else(|e| e.to_string());
                return Err(self.refused(format!(
                    "{what}: not within {} ms ({now})",
                    self.cfg.connect_timeout_ms
                )));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

impl RobotDriver for Ur5eRobot {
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
        let t = self.timeout();
        let mut d = Dashboard::connect(&self.cfg.dashboard, t).map_err(|w| self.gone(w))?;
        let safety = d.safety_mode().map_err(|w| self.gone(w))?;
        if safety != "NORMAL" && safety != "REDUCED" {
            return Err(self.refused(format!(
                "safety mode {safety}: clear it on the pendant (a protective stop: `unlock protective stop`)"
            )));
        }
        if self.cfg.power_on {
            let mode = d.robot_mode().map_err(|w| self.gone(w))?;
            if mode == "POWER_OFF" {
                d.until_mode("power on", "Powering on", "IDLE", t)
                    .map_err(|w| self.refused(w))?;
            }
            if d.robot_mode().map_err(|w| self.gone(w))? != "RUNNING" {
                d.until_mode("brake release", "Brake releasing", "RUNNING", t)
                    .map_err(|w| self.refused(w))?;
            }
        }
        let inputs: Vec<&str> = INPUTS.to_vec();
        let rtde = RtdeClient::connect(&self.cfg.rtde, t, self.cfg.servo_hz, &OUTPUTS, &[&inputs])
            .map_err(|e| self.refused(e.to_string()))?;
        let gripper = if self.cfg.no_gripper {
            None
        } else {
            Some(
                WsgClient::connect(&self.cfg.gripper, t, self.cfg.gripper_force_n, 10)
                    .map_err(|w| self.gone(w))?,
            )
        };
        self.dashboard = Some(d);
        self.rtde = Some(rtde);
        self.gripper = gripper;
        // the first package and the first width
        let start = Instant::now();
        loop {
            let width = self.gripper.as_ref().and_then(|g| g.stream().width_m);
            if self.fresh().is_ok() && (width.is_some() || self.cfg.no_gripper) {
                break;
            }
            if start.elapsed() > t {
                let why = match (self.fresh(), width) {
                    (Err(e), _) => e.to_string(),
                    _ => format!("no width from the WSG-50 at {}", self.cfg.gripper),
                };
                self.rtde = None;
                self.gripper = None;
                return Err(self.refused(format!("first state: {why}")));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        self.lifecycle = Lifecycle::Connected;
        Ok(())
    }

    fn activate(&mut self) -> Result<(), DriverError> {
        if !matches!(self.lifecycle, Lifecycle::Connected | Lifecycle::Stopped) {
            return Err(self.lifecycle_error("activate"));
        }
        let v = self.fresh()?;
        let (rm, sm, _, _) = self.modes(&v);
        if rm != ROBOT_MODE_RUNNING || !(sm == 1 || sm == 2) {
            return Err(self.refused(format!(
                "robot mode {}, safety mode {}: the arm must be running in normal safety mode",
                robot_mode_name(rm),
                safety_mode_name(sm)
            )));
        }
        // hold at the measured joints while the script starts
        let q = self.measured_q(&v)?;
        self.send_inputs(0, q)?;
        self.send_script()?;
        self.wait_for(
            "the control script",
            |s, v| {
                let (_, _, rs, reg) = s.modes(v);
                rs == RUNTIME_PLAYING && reg == 1
            },
            |s| {
                // keep the watchdog fed while waiting
                let q = s.fresh().and_then(|v| s.measured_q(&v))?;
                s.send_inputs(0, q)
            },
        )?;
        self.gripper_sent = None;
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
        let v = self.fresh()?;
        let q = self.measured_q(&v)?;
        let (rm, sm, rs, _) = self.modes(&v);
        let mode = match sm {
            3 | 5 | 12 | 13 => RobotMode::ProtectiveStop,
            6 | 7 => RobotMode::EmergencyStop,
            1 | 2 if rm == ROBOT_MODE_RUNNING => {
                if self.lifecycle != Lifecycle::Active {
                    RobotMode::Idle
                } else if rs == RUNTIME_PLAYING {
                    RobotMode::Running
                } else {
                    // the script stopped under us (its watchdog, a person)
                    RobotMode::Fault
                }
            }
            1 | 2 => RobotMode::Idle,
            _ => RobotMode::Fault,
        };
        let width = if self.cfg.no_gripper {
            0.0
        } else {
            let g = self
                .gripper
                .as_ref()
                .ok_or_else(|| self.gone("no gripper"))?
                .stream();
            if let Some(why) = g.ended {
                return Err(self.gone(format!("WSG-50 {}: {why}", self.cfg.gripper)));
            }
            g.width_m.ok_or_else(|| {
                self.gone(format!("no width from the WSG-50 {}", self.cfg.gripper))
            })?
        };
        RobotState::from_joints(
            &self.rig,
            &[q.to_vec()],
            &[width],
            self.clock.now_ns(),
            mode,
        )
        .map_err(|w| self.refused(w))
    }

    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
        if self.lifecycle != Lifecycle::Active {
            return Err(self.lifecycle_error("command"));
        }
        let [a] = arms else {
            return Err(self.refused(format!("{} arm commands for 1 arm", arms.len())));
        };
        let ArmTarget::Joints(q) = &a.target else {
            return Err(self.refused("the UR5e driver takes joint targets (the loop solves IK)"));
        };
        let q: [f64; 6] = q
            .as_slice()
            .try_into()
            .map_err(|_| self.refused(format!("{} joint targets for 6 joints", q.len())))?;
        if let Some(j) = q.iter().position(|x| !x.is_finite()) {
            return Err(self.refused(format!("joint {} target {}", j + 1, q[j])));
        }
        let max_w = self.rig.arms[0]
            .gripper
            .as_ref()
            .map_or(0.0, |g| g.max_width);
        let w = a.gripper_width;
        if !(w.is_finite() && (-1e-9..=max_w + 1e-9).contains(&w)) {
            return Err(self.refused(format!("gripper width {w} m outside 0..{max_w} m")));
        }
        let v = self.fresh()?;
        let (_, sm, rs, _) = self.modes(&v);
        if !(sm == 1 || sm == 2) {
            return Err(self.refused(format!("safety mode {}", safety_mode_name(sm))));
        }
        if rs != RUNTIME_PLAYING {
            return Err(self.refused(format!(
                "the control script is not running (runtime state {rs}; its watchdog stops it when commands stop for over {:.0} ms)",
                1000.0 / self.cfg.watchdog_hz
            )));
        }
        self.send_inputs(1, q)?;
        // the gripper: a new target once the last move has ended
        let wanted = w.clamp(0.0, max_w);
        let (speed, band) = (self.cfg.gripper_speed_m_s, self.cfg.gripper_deadband_m);
        let addr = self.cfg.gripper.clone();
        if let Some(g) = self.gripper.as_mut() {
            let s = g.stream();
            let far = self
                .gripper_sent
                .is_none_or(|sent| (sent - wanted).abs() > band);
            if far && !s.move_pending {
                g.move_to(wanted.min(super::wsg::MAX_WIDTH_M), speed)
                    .map_err(|why| DriverError::Disconnected {
                        device: format!("wsg50 {addr}"),
                        why,
                    })?;
                self.gripper_sent = Some(wanted);
            }
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<(), DriverError> {
        match self.lifecycle {
            Lifecycle::Active => {
                let q = self.fresh().and_then(|v| self.measured_q(&v))?;
                self.send_inputs(0, q)?;
            }
            Lifecycle::Stopped => {}
            _ => return Err(self.lifecycle_error("stop")),
        }
        self.lifecycle = Lifecycle::Stopped;
        Ok(())
    }

    fn deactivate(&mut self) -> Result<(), DriverError> {
        if self.lifecycle == Lifecycle::Active {
            let _ = self.stop();
        }
        self.rtde = None;
        self.gripper = None;
        self.dashboard = None;
        self.lifecycle = Lifecycle::Finalized;
        Ok(())
    }
}
