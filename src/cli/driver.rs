//! `r2rgen driver check`: connect to a robot's devices, negotiate, read
//! what they report and how fast, print it as JSON, change nothing (no
//! power-on, no brake release, no motion). A device that refuses or does
//! not answer within the timeout is exit 2 with one line. `--fake` runs
//! the same check against the built-in loopback fakes with the sim world
//! behind them.

use std::time::{Duration, Instant};

use anyhow::anyhow;
use clap::{Args, Subcommand};
use serde::Serialize;

use r2rgen::drivers::RobotDriver;
use r2rgen::drivers::sim::SimBackend;
use r2rgen::robot::Rig;
use r2rgen::sim::task::TaskSpec;

use super::{print_json, user};

/// `r2rgen driver` subcommands.
#[derive(Subcommand)]
pub enum DriverCmd {
    /// Connect to a rig's devices and print their state and rates as JSON (exit 2 when a device refuses or does not answer).
    Check(CheckArgs),
}

/// `r2rgen driver check` arguments.
#[derive(Args)]
pub struct CheckArgs {
    /// The rig: ur5e (UR5e over RTDE + WSG-50), piper or dual_piper (CAN),
    /// or a rig.toml of one of those robots (its `name`).
    #[arg(long, required_unless_present = "camera", conflicts_with = "camera")]
    pub rig: Option<String>,
    /// The camera service (iceoryx2, e.g. r2rgen/camera/head): its frame
    /// rate, frame age at hand-over and valid-depth fraction.
    #[arg(long)]
    pub camera: Option<String>,
    /// iceoryx2 root directory of the camera service (default /tmp/iceoryx2).
    #[arg(long, requires = "camera")]
    pub iox_root: Option<std::path::PathBuf>,
    /// iceoryx2 shared-memory file prefix of the camera service (default iox2_).
    #[arg(long, requires = "camera")]
    pub iox_prefix: Option<String>,
    /// The UR controller, HOST or HOST:RTDE_PORT (dashboard 29999 and
    /// script 30003 on the same host).
    #[arg(long)]
    pub host: Option<String>,
    /// The UR dashboard server's port on --host (default 29999; URSim in
    /// a container often maps it elsewhere).
    #[arg(long, value_name = "PORT")]
    pub dashboard_port: Option<u16>,
    /// The UR's secondary-client port that takes the control script, on
    /// --host (default 30003).
    #[arg(long, value_name = "PORT")]
    pub script_port: Option<u16>,
    /// The WSG-50, HOST or HOST:PORT (default: --host's host, port 1000).
    #[arg(long, conflicts_with = "no_gripper")]
    pub gripper: Option<String>,
    /// Check the UR arm alone: no WSG-50 is dialled (its width reads null).
    #[arg(long)]
    pub no_gripper: bool,
    /// CAN interfaces, one per arm in rig order (dual_piper: can0,can1).
    #[arg(long, value_delimiter = ',')]
    pub can: Vec<String>,
    /// Check the built-in fakes (the sim world behind the wire protocols) instead of hardware.
    #[arg(long)]
    pub fake: bool,
    /// Seconds over which the rates are measured.
    #[arg(long, default_value_t = 0.5)]
    pub seconds: f64,
    /// How long a device may take to answer (milliseconds).
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u64,
}

/// Dispatch.
pub fn driver(cmd: &DriverCmd) -> anyhow::Result<()> {
    match cmd {
        DriverCmd::Check(a) => check(a),
    }
}

fn check(a: &CheckArgs) -> anyhow::Result<()> {
    if !(a.seconds.is_finite() && a.seconds > 0.0 && a.seconds <= 60.0) {
        return Err(user(anyhow!("--seconds {}: give 0 < s <= 60", a.seconds)));
    }
    let Some(name) = &a.rig else {
        return check_camera(a);
    };
    let rig = super::load_rig(name, "--rig")?;
    match rig.name.as_str() {
        "ur5e" => check_ur(a, &rig),
        "piper" | "dual_piper" => check_piper(a, &rig),
        other => Err(user(anyhow!(
            "--rig {other}: no driver for it (ur5e, piper, dual_piper)"
        ))),
    }
}

/// The sim world of `rig`'s default task, its robot as a fake's body. The
/// single PiPER has no task of its own: it stands at stack_brick's table,
/// seen (the camera is not checked here) by its own wrist camera.
fn sim_body(rig: &Rig, servo_hz: f64) -> anyhow::Result<Box<dyn RobotDriver>> {
    let task = match rig.name.as_str() {
        "ur5e" => "place_bottle",
        "piper" => "stack_brick",
        _ => "grasp_box",
    };
    let task = TaskSpec::builtin(task)?;
    let camera = if rig.cameras.iter().any(|c| c.name == task.cameras[0]) {
        task.cameras[0].clone()
    } else {
        rig.cameras
            .first()
            .map(|c| c.name.clone())
            .unwrap_or_else(|| task.cameras[0].clone())
    };
    let b = SimBackend::new(
        task.clone(),
        rig.clone(),
        task.default_layout(),
        &camera,
        servo_hz,
    );
    let (_, robot, _) = b.build(r2rgen::drivers::WallClock::default())?;
    Ok(Box::new(robot))
}

#[cfg(feature = "ur5e")]
fn check_ur(a: &CheckArgs, rig: &Rig) -> anyhow::Result<()> {
    use r2rgen::drivers::ur::fake::{Body, FakeUr, FakeWsg};
    use r2rgen::drivers::ur::{Ur5eRobot, UrConfig, robot_mode_name, safety_mode_name};

    #[derive(Serialize)]
    struct UrCheck {
        rig: String,
        rtde: String,
        gripper: String,
        controller_version: String,
        robot_mode: String,
        safety_mode: String,
        runtime_state: i64,
        joints_rad: Vec<f64>,
        /// The controller's TCP pose, its base frame: x y z (m), rotation vector (rad).
        controller_tcp_pose: Vec<f64>,
        /// The rig's TCP (URDF FK of the joints), the arm's base frame: x y z (m).
        base_from_ee_xyz_m: [f64; 3],
        gripper_width_m: Option<f64>,
        rtde_packages_per_s: f64,
        rtde_malformed: u64,
        gripper_reports_per_s: f64,
        messages: Vec<String>,
        fake: bool,
    }

    let mut fakes = None;
    let mut cfg = if a.fake {
        let body = Body::new(sim_body(rig, 500.0)?)?;
        let ur = FakeUr::start(body.clone())?;
        let wsg = FakeWsg::start(body)?;
        let mut c = UrConfig::for_hosts("127.0.0.1", "127.0.0.1");
        c.rtde = ur.rtde_addr.clone();
        c.script = ur.script_addr.clone();
        c.dashboard = ur.dashboard_addr.clone();
        c.gripper = wsg.addr.clone();
        fakes = Some((ur, wsg));
        c
    } else {
        let host = a
            .host
            .as_deref()
            .ok_or_else(|| user(anyhow!("--rig ur5e needs --host HOST[:PORT] (or --fake)")))?;
        let (h, port) = match host.rsplit_once(':') {
            Some((h, p)) => (
                h,
                p.parse::<u16>()
                    .map_err(|_| user(anyhow!("--host {host}: the port is not a number")))?,
            ),
            None => (host, 30004),
        };
        let mut c = UrConfig::for_hosts(h, h);
        c.rtde = format!("{h}:{port}");
        if let Some(p) = a.dashboard_port {
            c.dashboard = format!("{h}:{p}");
        }
        if let Some(p) = a.script_port {
            c.script = format!("{h}:{p}");
        }
        if let Some(g) = &a.gripper {
            c.gripper = if g.contains(':') {
                g.clone()
            } else {
                format!("{g}:1000")
            };
        }
        c
    };
    // a check changes nothing: no power-on, no brake release
    cfg.power_on = false;
    cfg.no_gripper = a.no_gripper;
    if a.no_gripper {
        cfg.gripper = "none".into();
    }
    cfg.connect_timeout_ms = a.timeout_ms;
    cfg.feedback_timeout_ms = a.timeout_ms;
    let (rtde, gripper) = (cfg.rtde.clone(), cfg.gripper.clone());
    let mut robot =
        Ur5eRobot::new(rig, cfg, Box::new(r2rgen::drivers::WallClock::default())).map_err(user)?;
    robot.connect().map_err(user)?;
    let (p0, _, _) = robot.stream_counts().unwrap_or_default();
    let g0 = robot.gripper_reports();
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(a.seconds));
    let dt = t0.elapsed().as_secs_f64();
    let (p1, malformed, messages) = robot.stream_counts().unwrap_or_default();
    let g1 = robot.gripper_reports();
    let state = robot.state().map_err(user)?;
    let latest = robot.latest().unwrap_or_default();
    let get = |n: &str| latest.iter().find(|(k, _)| k == n).map(|(_, v)| *v);
    let int = |n: &str| get(n).and_then(|v| v.as_i64()).unwrap_or(-1);
    let v = robot.controller_version();
    let arm = &state.arms[0];
    let t = arm.base_from_ee.translation.vector;
    let out = UrCheck {
        rig: rig.name.clone(),
        rtde,
        gripper,
        controller_version: v.map_or("?".into(), |v| {
            format!("{}.{}.{}.{}", v.major, v.minor, v.bugfix, v.build)
        }),
        robot_mode: robot_mode_name(int("robot_mode")).into(),
        safety_mode: safety_mode_name(int("safety_mode")).into(),
        runtime_state: int("runtime_state"),
        joints_rad: arm.q.clone(),
        controller_tcp_pose: get("actual_TCP_pose")
            .and_then(|v| v.as_vec6())
            .map_or(Vec::new(), |p| p.to_vec()),
        base_from_ee_xyz_m: [t.x, t.y, t.z],
        gripper_width_m: (!a.no_gripper).then_some(arm.gripper_width),
        rtde_packages_per_s: (p1 - p0) as f64 / dt,
        rtde_malformed: malformed,
        gripper_reports_per_s: (g1 - g0) as f64 / dt,
        messages,
        fake: a.fake,
    };
    let _ = robot.deactivate();
    drop(fakes);
    print_json(&out)
}

#[cfg(not(feature = "ur5e"))]
fn check_ur(_: &CheckArgs, _: &Rig) -> anyhow::Result<()> {
    Err(user(anyhow!(
        "this r2rgen was built without the ur5e feature"
    )))
}

#[cfg(feature = "piper")]
fn check_piper(a: &CheckArgs, rig: &Rig) -> anyhow::Result<()> {
    use r2rgen::drivers::can::CanBus;
    use r2rgen::drivers::piper::fake::FakePiper;
    use r2rgen::drivers::piper::{PiperConfig, PiperRobot};

    #[derive(Serialize)]
    struct ArmCheck {
        arm: String,
        interface: String,
        ctrl_mode: u8,
        arm_status: u8,
        arm_status_name: String,
        motion_status: u8,
        err_code: u16,
        joints_rad: Vec<f64>,
        gripper_width_m: f64,
        motors_enabled: Vec<bool>,
        joint_feedback_per_s: f64,
        frames_per_s: f64,
        malformed: u64,
    }
    #[derive(Serialize)]
    struct PiperCheck {
        rig: String,
        arms: Vec<ArmCheck>,
        fake: bool,
    }

    let n = rig.arms.len();
    let clock = r2rgen::drivers::WallClock::default();
    let mut _fake = None;
    let buses: Vec<Box<dyn CanBus>> = if a.fake {
        let fake = FakePiper::new(sim_body(rig, 200.0)?, Box::new(clock.clone()), n)?;
        let b = (0..n)
            .map(|k| Box::new(fake.bus(k, &format!("mem:{}", rig.arms[k].name))) as Box<dyn CanBus>)
            .collect();
        _fake = Some(fake);
        b
    } else {
        if a.can.len() != n {
            return Err(user(anyhow!(
                "--can: {} interfaces for the {n} arms of {} (e.g. --can {})",
                a.can.len(),
                rig.name,
                if n == 2 { "can0,can1" } else { "can0" }
            )));
        }
        open_can(&a.can)?
    };
    let cfg = PiperConfig {
        connect_timeout_ms: a.timeout_ms,
        feedback_timeout_ms: a.timeout_ms,
        ..PiperConfig::default()
    };
    let mut robot = PiperRobot::new(rig, buses, Box::new(clock), cfg).map_err(user)?;
    robot.connect().map_err(user)?;
    let before: Vec<(u64, u64)> = robot
        .feedback()
        .iter()
        .map(|f| (f.frames, f.joint_frames))
        .collect();
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < a.seconds {
        robot.state().map_err(user)?;
        std::thread::sleep(Duration::from_millis(1));
    }
    let dt = t0.elapsed().as_secs_f64();
    let state = robot.state().map_err(user)?;
    let interfaces = robot.interfaces();
    let arms = robot
        .feedback()
        .iter()
        .zip(&before)
        .zip(&state.arms)
        .zip(interfaces)
        .map(|(((f, b), s), interface)| {
            let st = f
                .status
                .unwrap_or(r2rgen::drivers::piper::protocol::ArmStatus {
                    ctrl_mode: 0,
                    arm_status: 0xFF,
                    move_mode: 0,
                    teach_status: 0,
                    motion_status: 0,
                    trajectory_point: 0,
                    err_code: 0,
                });
            ArmCheck {
                arm: s.name.clone(),
                interface,
                ctrl_mode: st.ctrl_mode,
                arm_status: st.arm_status,
                arm_status_name: st.arm_status_name().into(),
                motion_status: st.motion_status,
                err_code: st.err_code,
                joints_rad: s.q.clone(),
                gripper_width_m: s.gripper_width,
                motors_enabled: f
                    .foc_status
                    .iter()
                    .map(|x| {
                        x.is_some_and(|x| {
                            x & r2rgen::drivers::piper::protocol::FOC_STATUS_ENABLED != 0
                        })
                    })
                    .collect(),
                // three joint frames make one set
                joint_feedback_per_s: (f.joint_frames - b.1) as f64 / 3.0 / dt,
                frames_per_s: (f.frames - b.0) as f64 / dt,
                malformed: f.malformed,
            }
        })
        .collect();
    let _ = robot.deactivate();
    print_json(&PiperCheck {
        rig: rig.name.clone(),
        arms,
        fake: a.fake,
    })
}

#[cfg(all(feature = "piper", feature = "socketcan"))]
fn open_can(names: &[String]) -> anyhow::Result<Vec<Box<dyn r2rgen::drivers::can::CanBus>>> {
    names
        .iter()
        .map(|n| {
            r2rgen::drivers::can::SocketCanBus::open(n)
                .map(|b| Box::new(b) as Box<dyn r2rgen::drivers::can::CanBus>)
                .map_err(user)
        })
        .collect()
}

#[cfg(all(feature = "piper", not(feature = "socketcan")))]
fn open_can(_: &[String]) -> anyhow::Result<Vec<Box<dyn r2rgen::drivers::can::CanBus>>> {
    Err(user(anyhow!(
        "this r2rgen was built without SocketCAN: cargo build --release --features socketcan (or --fake)"
    )))
}

#[cfg(not(feature = "piper"))]
fn check_piper(_: &CheckArgs, _: &Rig) -> anyhow::Result<()> {
    Err(user(anyhow!(
        "this r2rgen was built without the piper feature"
    )))
}

#[cfg(not(feature = "iceoryx2"))]
fn check_camera(_: &CheckArgs) -> anyhow::Result<()> {
    Err(user(anyhow!(
        "this r2rgen was built without the camera service: cargo build --release --features iceoryx2"
    )))
}

/// `--camera SERVICE`: subscribe, take frames for `--seconds`, print the
/// stream's description and figures. `--fake`: a synthetic Femto Bolt
/// NFOV stream published from this process on a private iceoryx2 root.
#[cfg(feature = "iceoryx2")]
fn check_camera(a: &CheckArgs) -> anyhow::Result<()> {
    use r2rgen::camera::DepthImage;
    use r2rgen::drivers::iox::{IoxCamera, IoxCameraConfig, IoxConfig};
    use r2rgen::drivers::{CameraDriver, Clock, DriverError, WallClock};

    #[derive(Serialize)]
    struct Figures {
        p50: f64,
        p99: f64,
        max: f64,
    }
    #[derive(Serialize)]
    struct Report {
        service: String,
        camera: String,
        profile: String,
        depth: [u32; 2],
        intrinsics: r2rgen::camera::PinholeIntrinsics,
        colour: bool,
        nominal_rate_hz: f64,
        frames: u64,
        rate_hz: Option<f64>,
        age_at_handover_ms: Option<Figures>,
        valid_depth_fraction: f64,
        lost: u64,
        malformed: u64,
        colour_dropped: u64,
        fake: bool,
    }

    let service = a.camera.clone().unwrap_or_default();
    let mut iox = IoxConfig {
        service: service.clone(),
        root: a.iox_root.clone(),
        prefix: a.iox_prefix.clone(),
    };
    let fake = if a.fake {
        let dir = tempfile_dir()?;
        iox.root = Some(dir.clone());
        iox.prefix = Some(format!("r2rchk{}_", std::process::id()));
        Some(FakeStream::start(iox.clone())?)
    } else {
        None
    };
    let cfg = IoxCameraConfig {
        iox,
        camera: None,
        size: None,
        connect_timeout: Duration::from_millis(a.timeout_ms),
        frame_timeout: Duration::from_millis(a.timeout_ms),
        poll: Duration::from_micros(200),
    };
    let clock = WallClock::default();
    let mut cam = IoxCamera::new(cfg, Box::new(clock.clone()));
    let fail = |e: DriverError| user(anyhow!("{e}"));
    let info = cam.start().map_err(fail)?;
    let t0 = Instant::now();
    let (mut ages, mut valid, mut pixels) = (Vec::new(), 0u64, 0u64);
    let mut seqs: Vec<(u64, Instant)> = Vec::new();
    let mut colour = false;
    while t0.elapsed().as_secs_f64() < a.seconds {
        let f = cam.next_frame().map_err(fail)?;
        let now = Instant::now();
        ages.push(clock.now_ns().saturating_sub(f.stamp_ns) as f64 / 1e6);
        if let DepthImage::Millimetres { data, .. } = &f.depth {
            valid += data.iter().filter(|&&d| d > 0).count() as u64;
            pixels += data.len() as u64;
        }
        colour |= f.colour.is_some();
        seqs.push((f.seq, now));
    }
    let stats = cam.stats();
    let _ = cam.stop();
    drop(cam);
    drop(fake);
    let rate_hz = match (seqs.first(), seqs.last()) {
        (Some(a), Some(b)) if b.0 > a.0 => {
            Some((b.0 - a.0) as f64 / b.1.duration_since(a.1).as_secs_f64())
        }
        _ => None,
    };
    ages.sort_by(f64::total_cmp);
    let q = |p: f64| ages[((ages.len() - 1) as f64 * p).round() as usize];
    print_json(&Report {
        service,
        camera: info.name,
        profile: info.profile,
        depth: [info.intrinsics.width, info.intrinsics.height],
        intrinsics: info.intrinsics,
        colour,
        nominal_rate_hz: info.rate_hz,
        frames: seqs.len() as u64,
        rate_hz,
        age_at_handover_ms: (!ages.is_empty()).then(|| Figures {
            p50: q(0.5),
            p99: q(0.99),
            max: q(1.0),
        }),
        valid_depth_fraction: if pixels == 0 {
            0.0
        } else {
            valid as f64 / pixels as f64
        },
        lost: stats.lost,
        malformed: stats.malformed,
        colour_dropped: stats.colour_dropped,
        fake: a.fake,
    })
}

/// The camera a service is named for: its last `/` chunk
/// (`r2rgen/camera/exterior` → `exterior`), `head` for an empty name.
#[cfg(feature = "iceoryx2")]
fn service_camera(service: &str) -> String {
    match service.rsplit('/').next() {
        Some(c) if !c.is_empty() => c.to_string(),
        _ => "head".into(),
    }
}

/// A private directory for a fake camera service's iceoryx2 files.
#[cfg(feature = "iceoryx2")]
fn tempfile_dir() -> anyhow::Result<std::path::PathBuf> {
    let dir = std::env::temp_dir().join(format!("r2rgen-camera-check-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// A synthetic 30 Hz Femto Bolt NFOV stream (640x576 depth, 1280x720
/// colour) published from a thread; stops and removes its files on drop.
#[cfg(feature = "iceoryx2")]
struct FakeStream {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    iox: r2rgen::drivers::iox::IoxConfig,
}

#[cfg(feature = "iceoryx2")]
impl FakeStream {
    fn start(iox: r2rgen::drivers::iox::IoxConfig) -> anyhow::Result<Self> {
        use r2rgen::drivers::iox::{FrameHeader, FramePublisher, monotonic_ns};
        use std::sync::atomic::Ordering;
        let k = r2rgen::camera::builtin_profile("femto_bolt_nfov")?.intrinsics;
        let colour = vec![128u8; 1280 * 720 * 3];
        let depth: Vec<u16> = (0..k.width * k.height)
            .map(|i| {
                if i % 13 == 0 {
                    0
                } else {
                    1000 + (i % 500) as u16
                }
            })
            .collect();
        let publisher = FramePublisher::create(&iox, 2 * depth.len() + colour.len())
            .map_err(|e| anyhow!("{e}"))?;
        let iox_service = iox.service.clone();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let t0 = Instant::now();
            let period = Duration::from_secs_f64(1.0 / 30.0);
            let mut seq = 0u64;
            // the camera the service is named for (r2rgen/camera/exterior: exterior)
            let name = service_camera(&iox_service);
            while !flag.load(Ordering::Relaxed) {
                let h = FrameHeader::new(
                    &name,
                    "femto_bolt_nfov",
                    &k,
                    30.0,
                    seq,
                    monotonic_ns(),
                    (1280, 720),
                    false,
                );
                if publisher.send(&h, &depth, &colour).is_err() {
                    break;
                }
                seq += 1;
                std::thread::sleep(
                    (t0 + period * seq as u32).saturating_duration_since(Instant::now()),
                );
            }
        });
        Ok(Self {
            stop,
            thread: Some(thread),
            iox,
        })
    }
}

#[cfg(feature = "iceoryx2")]
impl Drop for FakeStream {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.iox.remove_files();
    }
}
