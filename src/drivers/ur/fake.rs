//! Loopback fakes of a UR e-Series controller and a WSG-50, written from
//! the published wire formats, with a [`RobotDriver`] (the sim robot) as
//! the body they move. For tests and for trying `driver check` without
//! hardware; they listen on 127.0.0.1 only, on ports the OS picks.
//!
//! The fake controller speaks RTDE v2 (version, controller version,
//! output and input recipes with `NOT_FOUND` / `IN_USE`, start, pause,
//! data packages at the recipe's frequency, text messages), the dashboard
//! commands r2rgen uses, and accepts r2rgen's control script on its script
//! port. It runs that script's semantics in a 500 Hz control thread:
//! servoj towards the registers' target (at most the UR5e's 180°/s per
//! joint), hold otherwise, and the RTDE watchdog that stops the program
//! when the counter register is not written often enough. A protective
//! stop is injected on demand. Malformed packages (a size under 3 or over
//! 4096, an unknown type, a data package of the wrong length) are
//! refused without a panic, as the controller does: a size error closes
//! the connection, the others answer a text message.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, UnitQuaternion, Vector3};

use super::rtde::{self, FieldType, Value};
use crate::drivers::wsg::{self, Deframer};
use crate::drivers::{ArmCommand, ArmTarget, RobotDriver};

/// The UR5e's joint speed limit used by the fake servo (rad/s).
pub const MAX_JOINT_SPEED: f64 = std::f64::consts::PI;
/// The fake's control period (s): 500 Hz.
pub const CONTROL_PERIOD_S: f64 = 0.002;

/// The arm's body shared by the fakes: joints from the controller, the
/// opening from the gripper, each command one step of the body.
#[derive(Clone)]
pub struct Body(Arc<Mutex<BodyInner>>);

struct BodyInner {
    driver: Box<dyn RobotDriver>,
    q: Vec<f64>,
    width: f64,
    errors: Vec<String>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Body {
    /// `driver` (connected and activated here) as the body of one arm.
    pub fn new(mut driver: Box<dyn RobotDriver>) -> Result<Self, crate::drivers::DriverError> {
        if driver.lifecycle() == crate::drivers::Lifecycle::Unconfigured {
            driver.connect()?;
        }
        driver.activate()?;
        let s = driver.state()?;
        let a = s
            .arms
            .first()
            .ok_or_else(|| crate::drivers::DriverError::Refused {
                device: "fake body".into(),
                why: "no arm".into(),
            })?;
        Ok(Self(Arc::new(Mutex::new(BodyInner {
            q: a.q.clone(),
            width: a.gripper_width,
            driver,
            errors: Vec::new(),
        }))))
    }

    fn step(b: &mut BodyInner) {
        let cmd = ArmCommand {
            target: ArmTarget::Joints(b.q.clone()),
            gripper_width: b.width,
        };
        if let Err(e) = b.driver.command(&[cmd])
            && b.errors.len() < 64
        {
            b.errors.push(e.to_string());
        }
    }

    fn set_joints(&self, q: &[f64]) {
        let mut b = lock(&self.0);
        b.q = q.to_vec();
        Self::step(&mut b);
    }

    fn set_width(&self, w: f64) {
        let mut b = lock(&self.0);
        // the joints where the arm is now (a hand may have moved it)
        Self::measure(&mut b);
        b.width = w;
        Self::step(&mut b);
    }

    /// The body's measured joints into `q` (a person moving the arm in
    /// freedrive moves the body, not the controller's target); the
    /// measured opening is returned.
    fn measure(b: &mut BodyInner) -> Option<f64> {
        let s = b.driver.state().ok()?;
        let a = s.arms.first()?;
        b.q.clone_from(&a.q);
        Some(a.gripper_width)
    }

    /// The joints now, as measured (freedrive included).
    fn q(&self) -> Vec<f64> {
        let mut b = lock(&self.0);
        Self::measure(&mut b);
        b.q.clone()
    }

    /// The opening now, as measured (a grasped object stops the fingers).
    fn width(&self) -> f64 {
        let mut b = lock(&self.0);
        Self::measure(&mut b).unwrap_or(b.width)
    }

    /// The opening last commanded.
    fn commanded_width(&self) -> f64 {
        lock(&self.0).width
    }

    /// `base_from_ee` of the body now (the URDF's frames).
    fn base_from_ee(&self) -> Option<Isometry3<f64>> {
        let mut b = lock(&self.0);
        b.driver.state().ok()?.arms.first().map(|a| a.base_from_ee)
    }

    /// What the body refused (the sim's own checks).
    pub fn errors(&self) -> Vec<String> {
        lock(&self.0).errors.clone()
    }
}

/// What the fake controller counted (for tests).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FakeUrStats {
    /// Output packages sent.
    pub packages_sent: u64,
    /// Input packages taken.
    pub inputs: u64,
    /// Malformed packages received.
    pub malformed: u64,
    /// Connections the controller closed (a size error, a slow reader).
    pub dropped: u64,
    /// Control scripts accepted.
    pub scripts: u64,
    /// Scripts refused (not r2rgen's, robot not running).
    pub scripts_refused: u64,
    /// Times the watchdog stopped the program.
    pub watchdog_trips: u64,
    /// Control periods the servo moved the arm.
    pub servo_periods: u64,
    /// Dashboard commands received, in order.
    pub dashboard: Vec<String>,
    /// The watchdog rate the last script set (Hz).
    pub watchdog_hz: Option<f64>,
}

struct Ctl {
    robot_mode: i32,
    safety_mode: i32,
    runtime_state: u32,
    int_in: [i32; 48],
    double_in: [f64; 48],
    int_out: [i32; 48],
    qd: [f64; 6],
    /// (min rate Hz, last write of the counter register)
    watchdog: Option<(f64, Instant)>,
    inputs_owner: Option<u64>,
    stall_output: bool,
    stats: FakeUrStats,
    start: Instant,
}

/// A fake UR controller on 127.0.0.1 (RTDE, script, dashboard ports).
pub struct FakeUr {
    ctl: Arc<Mutex<Ctl>>,
    body: Body,
    stop: Arc<AtomicBool>,
    /// `127.0.0.1:port` of RTDE.
    pub rtde_addr: String,
    /// ... of the script port.
    pub script_addr: String,
    /// ... of the dashboard.
    pub dashboard_addr: String,
    threads: Vec<std::thread::JoinHandle<()>>,
}

fn listen() -> std::io::Result<(TcpListener, String)> {
    let l = TcpListener::bind("127.0.0.1:0")?;
    l.set_nonblocking(true)?;
    let a = l.local_addr()?.to_string();
    Ok((l, a))
}

/// Accepts connections until `stop`, handing each to `serve` on its own thread.
fn acceptor(
    l: TcpListener,
    stop: Arc<AtomicBool>,
    serve: impl Fn(TcpStream, u64) + Send + Sync + 'static,
) -> std::thread::JoinHandle<()> {
    let serve = Arc::new(serve);
    std::thread::spawn(move || {
        let ids = AtomicU64::new(1);
        while !stop.load(Ordering::SeqCst) {
            match l.accept() {
                Ok((s, _)) => {
                    let _ = s.set_nonblocking(false);
                    let serve = serve.clone();
                    let id = ids.fetch_add(1, Ordering::SeqCst);
                    std::thread::spawn(move || serve(s, id));
                }
                Err(_) => std::thread::sleep(Duration::from_millis(2)),
            }
        }
    })
}

impl FakeUr {
    /// Starts the fake with `body` as the arm; the arm is powered off, in
    /// normal safety mode, no program running (as after boot).
    pub fn start(body: Body) -> std::io::Result<Self> {
        let ctl = Arc::new(Mutex::new(Ctl {
            robot_mode: 3,
            safety_mode: 1,
            runtime_state: 1,
            int_in: [0; 48],
            double_in: [0.0; 48],
            int_out: [0; 48],
            qd: [0.0; 6],
            watchdog: None,
            inputs_owner: None,
            stall_output: false,
            stats: FakeUrStats::default(),
            start: Instant::now(),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (rl, rtde_addr) = listen()?;
        let (sl, script_addr) = listen()?;
        let (dl, dashboard_addr) = listen()?;
        let mut threads = Vec::new();
        {
            let (ctl, body, stop2) = (ctl.clone(), body.clone(), stop.clone());
            threads.push(acceptor(rl, stop.clone(), move |s, id| {
                rtde_session(s, id, &ctl, &body, &stop2);
            }));
        }
        {
            let ctl = ctl.clone();
            threads.push(acceptor(sl, stop.clone(), move |s, _| {
                script_session(s, &ctl)
            }));
        }
        {
            let ctl = ctl.clone();
            threads.push(acceptor(dl, stop.clone(), move |s, _| {
                dashboard_session(s, &ctl)
            }));
        }
        {
            let (ctl, body, stop) = (ctl.clone(), body.clone(), stop.clone());
            threads.push(std::thread::spawn(move || control_loop(&ctl, &body, &stop)));
        }
        Ok(Self {
            ctl,
            body,
            stop,
            rtde_addr,
            script_addr,
            dashboard_addr,
            threads,
        })
    }

    /// A snapshot of the counters.
    pub fn stats(&self) -> FakeUrStats {
        lock(&self.ctl).stats.clone()
    }

    /// A protective stop now (as a collision makes one): the arm halts,
    /// the program pauses.
    pub fn protective_stop(&self) {
        let mut c = lock(&self.ctl);
        c.safety_mode = 3;
        if c.runtime_state == 2 {
            c.runtime_state = 4;
        }
        c.qd = [0.0; 6];
    }

    /// Stops (or resumes) the output stream without closing it.
    pub fn stall_output(&self, stall: bool) {
        lock(&self.ctl).stall_output = stall;
    }

    /// The runtime state now (2 playing, 1 stopped, 4 paused).
    pub fn runtime_state(&self) -> u32 {
        lock(&self.ctl).runtime_state
    }

    /// The body's joints now.
    pub fn joints(&self) -> Vec<f64> {
        self.body.q()
    }
}

impl Drop for FakeUr {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn control_loop(ctl: &Mutex<Ctl>, body: &Body, stop: &AtomicBool) {
    let period = Duration::from_secs_f64(CONTROL_PERIOD_S);
    let mut next = Instant::now();
    while !stop.load(Ordering::SeqCst) {
        next += period;
        let target = {
            let mut c = lock(ctl);
            if c.runtime_state == 2
                && let Some((hz, last)) = c.watchdog
                && last.elapsed().as_secs_f64() > 1.0 / hz
            {
                // the RTDE watchdog's STOP action: the program ends
                c.runtime_state = 1;
                c.int_out[24] = 0;
                c.watchdog = None;
                c.stats.watchdog_trips += 1;
                c.qd = [0.0; 6];
            }
            let servo = c.runtime_state == 2 && c.safety_mode == 1 && c.int_in[24] == 1;
            servo.then(|| std::array::from_fn::<f64, 6, _>(|j| c.double_in[24 + j]))
        };
        if let Some(t) = target {
            let q = body.q();
            let step = MAX_JOINT_SPEED * CONTROL_PERIOD_S;
            let mut qd = [0.0; 6];
            let next_q: Vec<f64> = q
                .iter()
                .zip(&t)
                .enumerate()
                .map(|(j, (a, b))| {
                    let d = (b - a).clamp(-step, step);
                    qd[j] = d / CONTROL_PERIOD_S;
                    a + d
                })
                .collect();
            body.set_joints(&next_q);
            let mut c = lock(ctl);
            c.qd = qd;
            c.stats.servo_periods += 1;
        } else {
            lock(ctl).qd = [0.0; 6];
        }
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
}

/// The type of an output field the fake can send.
fn output_type(name: &str) -> Option<FieldType> {
    Some(match name {
        "timestamp" | "speed_scaling" | "target_speed_fraction" => FieldType::Double,
        "actual_q" | "actual_qd" | "actual_TCP_pose" | "target_q" => FieldType::Vector6d,
        "robot_mode" | "safety_mode" => FieldType::I32,
        "runtime_state" => FieldType::U32,
        n => {
            let r = |p: &str| {
                n.strip_prefix(p)
                    .and_then(|k| k.parse::<usize>().ok())
                    .filter(|k| *k < 48)
            };
            if r("output_int_register_").is_some() {
                FieldType::I32
            } else if r("output_double_register_").is_some() {
                FieldType::Double
            } else {
                return None;
            }
        }
    })
}

/// An input field: (is_int, register).
fn input_field(name: &str) -> Option<(bool, usize)> {
    let r = |p: &str| {
        name.strip_prefix(p)
            .and_then(|k| k.parse::<usize>().ok())
            .filter(|k| *k < 48)
    };
    r("input_int_register_")
        .map(|k| (true, k))
        .or_else(|| r("input_double_register_").map(|k| (false, k)))
}

fn text(msg: &str) -> Vec<u8> {
    let src = b"fake-controller";
    let mut p = vec![msg.len().min(255) as u8];
    p.extend_from_slice(&msg.as_bytes()[..msg.len().min(255)]);
    p.push(src.len() as u8);
    p.extend_from_slice(src);
    p.push(1);
    rtde::package(rtde::TEXT_MESSAGE, &p)
}

fn output_value(name: &str, c: &Ctl, body: &Body) -> Value {
    match name {
        "timestamp" => Value::Double(c.start.elapsed().as_secs_f64()),
        "speed_scaling" | "target_speed_fraction" => Value::Double(1.0),
        "actual_q" | "target_q" => {
            let q = body.q();
            Value::Vector6d(std::array::from_fn(|j| q.get(j).copied().unwrap_or(0.0)))
        }
        "actual_qd" => Value::Vector6d(c.qd),
        "actual_TCP_pose" => {
            // the controller's base is a half turn about z from the URDF's base_link
            let p = body.base_from_ee().map(|p| {
                Isometry3::from_parts(
                    Default::default(),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
                ) * p
            });
            match p {
                Some(p) => {
                    let t = p.translation.vector;
                    let r = p.rotation.scaled_axis();
                    Value::Vector6d([t.x, t.y, t.z, r.x, r.y, r.z])
                }
                None => Value::Vector6d([0.0; 6]),
            }
        }
        "robot_mode" => Value::I32(c.robot_mode),
        "safety_mode" => Value::I32(c.safety_mode),
        "runtime_state" => Value::U32(c.runtime_state),
        n => {
            if let Some(k) = n
                .strip_prefix("output_int_register_")
                .and_then(|k| k.parse::<usize>().ok())
            {
                Value::I32(c.int_out.get(k).copied().unwrap_or(0))
            } else {
                Value::Double(0.0)
            }
        }
    }
}

fn rtde_session(mut s: TcpStream, id: u64, ctl: &Mutex<Ctl>, body: &Body, stop: &AtomicBool) {
    let _ = s.set_nodelay(true);
    let _ = s.set_read_timeout(Some(Duration::from_secs(10)));
    let mut output: Option<(f64, rtde::Recipe)> = None;
    let mut inputs: InputRecipes = HashMap::new();
    let mut next_id = 1u8;
    // handshake: blocking requests and replies until start
    loop {
        let (t, p) = match rtde::read_package(&mut s) {
            Ok(Ok(x)) => x,
            Ok(Err(_)) => {
                let mut c = lock(ctl);
                c.stats.malformed += 1;
                c.stats.dropped += 1;
                return;
            }
            Err(_) => return,
        };
        let reply = match t {
            rtde::REQUEST_PROTOCOL_VERSION => {
                let ok = p.len() == 2 && u16::from_be_bytes([p[0], p[1]]) == 2;
                rtde::package(t, &[u8::from(ok)])
            }
            rtde::GET_URCONTROL_VERSION => {
                let mut v = Vec::new();
                for x in [5u32, 15, 0, 1_234] {
                    v.extend_from_slice(&x.to_be_bytes());
                }
                rtde::package(t, &v)
            }
            rtde::SETUP_OUTPUTS if p.len() >= 8 => {
                let freq = f64::from_be_bytes(p[..8].try_into().unwrap_or([0; 8]));
                let names: Vec<String> = String::from_utf8_lossy(&p[8..])
                    .split(',')
                    .map(str::to_string)
                    .collect();
                let types: Vec<Option<FieldType>> = names.iter().map(|n| output_type(n)).collect();
                let text: Vec<&str> = types
                    .iter()
                    .map(|t| t.map_or("NOT_FOUND", |t| t.name()))
                    .collect();
                let ok = types.iter().all(Option::is_some) && freq > 0.0 && freq <= 500.0;
                let rid = if ok { next_id } else { 0 };
                if ok {
                    output = Some((
                        freq,
                        rtde::Recipe {
                            id: rid,
                            names: names.clone(),
                            types: types.into_iter().flatten().collect(),
                        },
                    ));
                    next_id += 1;
                }
                let mut r = vec![rid];
                r.extend_from_slice(text.join(",").as_bytes());
                rtde::package(t, &r)
            }
            rtde::SETUP_INPUTS => {
                let names: Vec<String> = String::from_utf8_lossy(&p)
                    .split(',')
                    .map(str::to_string)
                    .collect();
                let owner = lock(ctl).inputs_owner;
                let in_use = owner.is_some_and(|o| o != id);
                let fields: Vec<Option<(bool, usize)>> =
                    names.iter().map(|n| input_field(n)).collect();
                let text: Vec<&str> = fields
                    .iter()
                    .map(|f| match f {
                        None => "NOT_FOUND",
                        Some(_) if in_use => "IN_USE",
                        Some((true, _)) => "INT32",
                        Some((false, _)) => "DOUBLE",
                    })
                    .collect();
                let ok = !in_use && fields.iter().all(Option::is_some);
                let rid = if ok { next_id } else { 0 };
                if ok {
                    let fs: Vec<(bool, usize)> = fields.into_iter().flatten().collect();
                    let types = fs
                        .iter()
                        .map(|f| {
                            if f.0 {
                                FieldType::I32
                            } else {
                                FieldType::Double
                            }
                        })
                        .collect();
                    inputs.insert(
                        rid,
                        (
                            rtde::Recipe {
                                id: rid,
                                names,
                                types,
                            },
                            fs,
                        ),
                    );
                    lock(ctl).inputs_owner = Some(id);
                    next_id += 1;
                }
                let mut r = vec![rid];
                r.extend_from_slice(text.join(",").as_bytes());
                rtde::package(t, &r)
            }
            rtde::START => {
                let ok = output.is_some();
                if s.write_all(&rtde::package(t, &[u8::from(ok)])).is_err() {
                    break;
                }
                if ok {
                    break;
                }
                continue;
            }
            _ => {
                lock(ctl).stats.malformed += 1;
                text(&format!("unknown package type {t}"))
            }
        };
        if s.write_all(&reply).is_err() {
            release(ctl, id);
            return;
        }
    }
    let Some((freq, out)) = output else {
        release(ctl, id);
        return;
    };
    stream(s, id, ctl, body, stop, freq, &out, &inputs);
    release(ctl, id);
}

/// Input recipes by id: the recipe and, per field, (is an int register, its number).
type InputRecipes = HashMap<u8, (rtde::Recipe, Vec<(bool, usize)>)>;

fn release(ctl: &Mutex<Ctl>, id: u64) {
    let mut c = lock(ctl);
    if c.inputs_owner == Some(id) {
        c.inputs_owner = None;
    }
}

#[allow(clippy::too_many_arguments)]
fn stream(
    mut s: TcpStream,
    _id: u64,
    ctl: &Mutex<Ctl>,
    body: &Body,
    stop: &AtomicBool,
    freq: f64,
    out: &rtde::Recipe,
    inputs: &InputRecipes,
) {
    if s.set_nonblocking(true).is_err() {
        return;
    }
    let period = Duration::from_secs_f64(1.0 / freq);
    let mut next = Instant::now();
    let mut buf: Vec<u8> = Vec::new();
    let mut outbox: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 4096];
    while !stop.load(Ordering::SeqCst) {
        // what the client sent
        loop {
            match s.read(&mut chunk) {
                Ok(0) => return,
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(_) => return,
            }
        }
        let mut off = 0;
        while buf.len() - off >= 3 {
            let size = usize::from(u16::from_be_bytes([buf[off], buf[off + 1]]));
            if !(3..=rtde::MAX_PACKAGE).contains(&size) {
                let mut c = lock(ctl);
                c.stats.malformed += 1;
                c.stats.dropped += 1;
                return;
            }
            if buf.len() - off < size {
                break;
            }
            let (t, p) = (buf[off + 2], &buf[off + 3..off + size]);
            match t {
                rtde::DATA_PACKAGE => {
                    let taken = p
                        .first()
                        .and_then(|rid| inputs.get(rid))
                        .and_then(|(r, fs)| r.decode(p).ok().map(|v| (v, fs)));
                    let mut c = lock(ctl);
                    match taken {
                        Some((vals, fs)) => {
                            for (v, &(is_int, k)) in vals.iter().zip(fs) {
                                if is_int {
                                    c.int_in[k] = v.as_i64().unwrap_or(0) as i32;
                                } else {
                                    c.double_in[k] = v.as_f64().unwrap_or(0.0);
                                }
                                if is_int
                                    && k == 25
                                    && let Some((hz, _)) = c.watchdog
                                {
                                    c.watchdog = Some((hz, Instant::now()));
                                }
                            }
                            c.stats.inputs += 1;
                        }
                        None => {
                            c.stats.malformed += 1;
                            outbox.extend(text(&format!(
                                "data package of {} bytes refused",
                                p.len()
                            )));
                        }
                    }
                }
                rtde::PAUSE => outbox.extend(rtde::package(rtde::PAUSE, &[1])),
                _ => {
                    lock(ctl).stats.malformed += 1;
                    outbox.extend(text(&format!("unknown package type {t}")));
                }
            }
            off += size;
        }
        buf.drain(..off);
        // the output package of this period
        if Instant::now() >= next {
            next += period;
            let c = lock(ctl);
            if !c.stall_output {
                let vals: Vec<Value> = out
                    .names
                    .iter()
                    .map(|n| output_value(n, &c, body))
                    .collect();
                drop(c);
                if let Ok(p) = out.encode(&vals) {
                    outbox.extend(p);
                    lock(ctl).stats.packages_sent += 1;
                }
            }
        }
        if !outbox.is_empty() {
            match s.write(&outbox) {
                Ok(n) => {
                    outbox.drain(..n);
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(_) => return,
            }
            // a client that does not read: the controller drops it
            if outbox.len() > 64 * 1024 {
                lock(ctl).stats.dropped += 1;
                return;
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
}

fn script_session(s: TcpStream, ctl: &Mutex<Ctl>) {
    let _ = s.set_read_timeout(Some(Duration::from_secs(2)));
    let mut text = String::new();
    let mut r = BufReader::new(s);
    let mut line = String::new();
    loop {
        line.clear();
        match r.read_line(&mut line) {
            Ok(0) | Err(_) => break,
            Ok(_) => {
                text.push_str(&line);
                if line.trim_end() == "end" && !line.starts_with(' ') {
                    break;
                }
            }
        }
    }
    let mut c = lock(ctl);
    let parsed = parse_script(&text);
    match parsed {
        Some(hz) if c.robot_mode == 7 && c.safety_mode == 1 => {
            c.watchdog = Some((hz, Instant::now()));
            c.runtime_state = 2;
            c.int_out[24] = 1;
            c.stats.scripts += 1;
            c.stats.watchdog_hz = Some(hz);
        }
        _ => c.stats.scripts_refused += 1,
    }
}

/// The watchdog rate of r2rgen's control script, if `text` is that script
/// (the registers it reads are the ones the fake's control loop serves).
fn parse_script(text: &str) -> Option<f64> {
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    if lines.next()?.trim() != "def r2rgen_control():" {
        return None;
    }
    let needed = [
        "read_input_integer_register(24)",
        "write_output_integer_register(24, 1)",
        "servoj(target",
    ];
    if !needed.iter().all(|n| text.contains(n))
        || !(24..30).all(|i| text.contains(&format!("read_input_float_register({i})")))
    {
        return None;
    }
    let key = "rtde_set_watchdog(\"input_int_register_25\", ";
    let at = text.find(key)? + key.len();
    let rest = &text[at..];
    let hz: f64 = rest[..rest.find(',')?].trim().parse().ok()?;
    (hz > 0.0).then_some(hz)
}

fn dashboard_session(s: TcpStream, ctl: &Mutex<Ctl>) {
    let Ok(mut w) = s.try_clone() else {
        return;
    };
    if w.write_all(b"Connected: Universal Robots Dashboard Server\n")
        .is_err()
    {
        return;
    }
    let mut r = BufReader::new(s);
    let mut line = String::new();
    loop {
        line.clear();
        match r.read_line(&mut line) {
            Ok(0) | Err(_) => return,
            Ok(_) => {}
        }
        let cmd = line.trim().to_string();
        let reply = {
            let mut c = lock(ctl);
            c.stats.dashboard.push(cmd.clone());
            match cmd.as_str() {
                "robotmode" => format!(
                    "Robotmode: {}",
                    super::robot_mode_name(i64::from(c.robot_mode))
                ),
                "safetymode" => format!(
                    "Safetymode: {}",
                    super::safety_mode_name(i64::from(c.safety_mode))
                ),
                "power on" => {
                    if c.robot_mode == 3 {
                        c.robot_mode = 5;
                    }
                    "Powering on".to_string()
                }
                "brake release" => {
                    if c.robot_mode == 5 {
                        c.robot_mode = 7;
                    }
                    "Brake releasing".to_string()
                }
                "power off" => {
                    c.robot_mode = 3;
                    c.runtime_state = 1;
                    "Powering off".to_string()
                }
                "unlock protective stop" if c.safety_mode == 3 => {
                    c.safety_mode = 1;
                    if c.runtime_state == 4 {
                        c.runtime_state = 1;
                    }
                    "Protective stop releasing".to_string()
                }
                "unlock protective stop" => {
                    "Cannot unlock protective stop: not in a protective stop".to_string()
                }
                "is in remote control" => "true".to_string(),
                "PolyscopeVersion" => "URSoftware 5.15.0.1234 (fake)".to_string(),
                "quit" => {
                    let _ = w.write_all(b"Disconnected\n");
                    return;
                }
                other => format!("could not understand: '{other}'"),
            }
        };
        if w.write_all(format!("{reply}\n").as_bytes()).is_err() {
            return;
        }
    }
}

/// What the fake gripper counted.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FakeWsgStats {
    /// MOVE commands accepted.
    pub moves: u64,
    /// Frames whose CRC failed (ignored, as the device does).
    pub crc_errors: u64,
    /// Commands refused (out of range, unknown id).
    pub refused: u64,
    /// The last force limit set (N).
    pub force_n: Option<f32>,
    /// The auto-update period asked for (ms).
    pub period_ms: Option<u16>,
}

struct Wsg {
    width_mm: f64,
    target: Option<(f64, f64)>,
    stats: FakeWsgStats,
}

/// A fake WSG-50 on 127.0.0.1 moving the body's gripper.
pub struct FakeWsg {
    state: Arc<Mutex<Wsg>>,
    stop: Arc<AtomicBool>,
    /// `127.0.0.1:port`.
    pub addr: String,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl FakeWsg {
    /// Starts the fake at the body's opening.
    pub fn start(body: Body) -> std::io::Result<Self> {
        let state = Arc::new(Mutex::new(Wsg {
            width_mm: body.width() * 1000.0,
            target: None,
            stats: FakeWsgStats::default(),
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (l, addr) = listen()?;
        let (st, st2, stop2, stop3) = (state.clone(), state.clone(), stop.clone(), stop.clone());
        let threads = vec![
            acceptor(l, stop.clone(), move |s, _| wsg_session(s, &st, &stop2)),
            std::thread::spawn(move || {
                // the fingers, at 500 Hz
                let dt = 0.002;
                while !stop3.load(Ordering::SeqCst) {
                    let w = {
                        let mut g = lock(&st2);
                        match g.target {
                            Some((t, v)) => {
                                let d = (t - g.width_mm).clamp(-v * dt, v * dt);
                                g.width_mm += d;
                                Some(g.width_mm)
                            }
                            None => None,
                        }
                    };
                    if let Some(w) = w
                        && (body.commanded_width() - w / 1000.0).abs() > 1e-9
                    {
                        body.set_width(w / 1000.0);
                    }
                    std::thread::sleep(Duration::from_secs_f64(dt));
                }
            }),
        ];
        Ok(Self {
            state,
            stop,
            addr,
            threads,
        })
    }

    /// A snapshot of the counters.
    pub fn stats(&self) -> FakeWsgStats {
        lock(&self.state).stats.clone()
    }

    /// The fingers' opening now (metres).
    pub fn width(&self) -> f64 {
        lock(&self.state).width_mm / 1000.0
    }
}

impl Drop for FakeWsg {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Status: an unknown command (the fake's answer; the code is not from a
/// primary source).
const E_CMD_UNKNOWN: u16 = 14;
/// Status: a parameter out of range (likewise).
const E_RANGE_ERROR: u16 = 5;

fn wsg_session(mut s: TcpStream, st: &Mutex<Wsg>, stop: &AtomicBool) {
    if s.set_nonblocking(true).is_err() {
        return;
    }
    let mut d = Deframer::default();
    let mut chunk = [0u8; 1024];
    let mut auto: Option<(Duration, Instant)> = None;
    let mut pending_move = false;
    // this session's CRC errors already counted (sessions add theirs)
    let mut counted = 0u64;
    let reply = |id: u8, status: u16, extra: &[u8]| {
        let mut p = status.to_le_bytes().to_vec();
        p.extend_from_slice(extra);
        wsg::frame(id, &p)
    };
    while !stop.load(Ordering::SeqCst) {
        let mut out = Vec::new();
        loop {
            match s.read(&mut chunk) {
                Ok(0) => return,
                Ok(n) => d.push(&chunk[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(_) => return,
            }
        }
        while let Some(f) = d.next_frame() {
            let mut g = lock(st);
            match f.id {
                wsg::CMD_MOVE if f.payload.len() == 9 => {
                    let w = f.f32_at(1).map_or(f64::NAN, f64::from);
                    let v = f.f32_at(5).map_or(f64::NAN, f64::from);
                    if (0.0..=110.0).contains(&w) && (0.1..=420.0).contains(&v) {
                        g.target = Some((w, v));
                        g.stats.moves += 1;
                        pending_move = true;
                        out.extend(reply(f.id, wsg::E_CMD_PENDING, &[]));
                    } else {
                        g.stats.refused += 1;
                        out.extend(reply(f.id, E_RANGE_ERROR, &[]));
                    }
                }
                wsg::CMD_SET_FORCE if f.payload.len() == 4 => {
                    g.stats.force_n = f.f32_at(0);
                    out.extend(reply(f.id, wsg::E_SUCCESS, &[]));
                }
                wsg::CMD_WIDTH if f.payload.len() == 3 => {
                    let period = u16::from_le_bytes([f.payload[1], f.payload[2]]);
                    if f.payload[0] & 1 != 0 && period > 0 {
                        g.stats.period_ms = Some(period);
                        auto = Some((Duration::from_millis(u64::from(period)), Instant::now()));
                    }
                    out.extend(reply(
                        f.id,
                        wsg::E_SUCCESS,
                        &(g.width_mm as f32).to_le_bytes(),
                    ));
                }
                wsg::CMD_STOP if f.payload.is_empty() => {
                    g.target = None;
                    if pending_move {
                        out.extend(reply(wsg::CMD_MOVE, 19, &[]));
                        pending_move = false;
                    }
                    out.extend(reply(f.id, wsg::E_SUCCESS, &[]));
                }
                id => {
                    g.stats.refused += 1;
                    out.extend(reply(id, E_CMD_UNKNOWN, &[]));
                }
            }
        }
        {
            let mut g = lock(st);
            g.stats.crc_errors += d.crc_errors - counted;
            counted = d.crc_errors;
            if pending_move
                && let Some((t, _)) = g.target
                && (g.width_mm - t).abs() < 1e-6
            {
                pending_move = false;
                g.target = None;
                out.extend(reply(wsg::CMD_MOVE, wsg::E_SUCCESS, &[]));
            }
            if let Some((period, last)) = auto
                && last.elapsed() >= period
            {
                auto = Some((period, Instant::now()));
                out.extend(reply(
                    wsg::CMD_WIDTH,
                    wsg::E_SUCCESS,
                    &(g.width_mm as f32).to_le_bytes(),
                ));
            }
        }
        if !out.is_empty() {
            let _ = s.set_nonblocking(false);
            if s.write_all(&out).is_err() {
                return;
            }
            let _ = s.set_nonblocking(true);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}
