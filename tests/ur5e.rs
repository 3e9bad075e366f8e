//! The UR5e + WSG-50 driver against loopback fakes that speak RTDE v2,
//! the dashboard, the script port and the WSG-50 binary protocol (TCP on
//! 127.0.0.1, ports picked by the OS), with the sim robot as the arm's
//! body: the worked byte layouts, the handshake and its refusals, 500 Hz
//! streaming, the task solved through the deploy loop in real time, the
//! watchdog stopping the arm when the host stalls, a protective stop, a
//! dropped link and reconnecting, and malformed packages either way.

#![cfg(feature = "ur5e")]

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use r2rgen::camera::CameraAwareProcessor;
use r2rgen::dataset::{Rotation, StateLayout};
use r2rgen::drivers::sim::{SimBackend, SimCamera, SimProbe};
use r2rgen::drivers::ur::fake::{Body, FakeUr, FakeWsg};
use r2rgen::drivers::ur::rtde::{self, FieldType, Recipe, RtdeClient, RtdeError, Value};
use r2rgen::drivers::ur::{Ur5eRobot, UrConfig};
use r2rgen::drivers::wsg::{self, WsgClient};
use r2rgen::drivers::{ArmCommand, ArmTarget, Lifecycle, RobotDriver, RobotMode, WallClock};
use r2rgen::robot::{Rig, builtin_rig};
use r2rgen::runtime::expert::ExpertPolicy;
use r2rgen::runtime::{DeployLoop, LoopConfig, LoopState};
use r2rgen::sim::task::TaskSpec;

#[test]
fn rtde_packages_have_the_reference_layouts() {
    // 'V' request for protocol 2
    assert_eq!(
        rtde::package(b'V', &2u16.to_be_bytes()),
        [0x00, 0x05, 0x56, 0x00, 0x02]
    );
    // 'O' for 500 Hz timestamp,actual_q
    let mut o = 500f64.to_be_bytes().to_vec();
    o.extend_from_slice(b"timestamp,actual_q");
    let p = rtde::package(b'O', &o);
    assert_eq!(p.len(), 3 + 8 + 18);
    assert_eq!(&p[3..11], &[0x40, 0x7F, 0x40, 0, 0, 0, 0, 0]);
    // a data package for that recipe is 60 bytes: id at 3, timestamp at 4
    let r = Recipe {
        id: 7,
        names: vec!["timestamp".into(), "actual_q".into()],
        types: vec![FieldType::Double, FieldType::Vector6d],
    };
    let q = [0.1, -1.2, 1.3, -1.4, -1.5, 0.6];
    let d = r
        .encode(&[Value::Double(12.5), Value::Vector6d(q)])
        .unwrap();
    assert_eq!(d.len(), 60);
    assert_eq!(&d[..4], &[0x00, 60, b'U', 7]);
    assert_eq!(&d[4..12], &12.5f64.to_be_bytes());
    assert_eq!(&d[12 + 8..12 + 16], &(-1.2f64).to_be_bytes());
    let back = r.decode(&d[3..]).unwrap();
    assert_eq!(back, vec![Value::Double(12.5), Value::Vector6d(q)]);
    // what does not fit is refused, never guessed
    assert!(r.decode(&d[3..59]).unwrap_err().contains("56 bytes"));
    let mut other = d[3..].to_vec();
    other[0] = 8;
    assert!(r.decode(&other).unwrap_err().contains("recipe id 8"));
    assert!(r.encode(&[Value::Double(1.0)]).is_err());
    assert!(r.encode(&[Value::I32(1), Value::Vector6d(q)]).is_err());
    let mut bad: &[u8] = &[0x00, 0x02, b'U'];
    assert!(
        rtde::read_package(&mut bad)
            .unwrap()
            .unwrap_err()
            .contains("size field 2")
    );
    let mut huge: &[u8] = &[0xFF, 0xFF, b'U'];
    assert!(rtde::read_package(&mut huge).unwrap().is_err());
    let mut truncated: &[u8] = &[0x00, 0x09, b'U', 1, 2];
    assert_eq!(
        rtde::read_package(&mut truncated).unwrap_err().kind(),
        std::io::ErrorKind::UnexpectedEof
    );
}

/// The ur5e rig's sim body behind a fake controller and a fake gripper.
struct Bench {
    rig: Rig,
    task: TaskSpec,
    camera: SimCamera,
    probe: SimProbe,
    ur: FakeUr,
    wsg: FakeWsg,
    body: Body,
    cfg: UrConfig,
}

fn bench() -> Bench {
    let task = TaskSpec::builtin("place_bottle").unwrap();
    let rig = builtin_rig(&task.robot).unwrap();
    let b = SimBackend::new(
        task.clone(),
        rig.clone(),
        task.default_layout(),
        &task.cameras[0],
        500.0,
    );
    let (camera, robot, probe) = b.build(WallClock::default()).unwrap();
    let body = Body::new(Box::new(robot)).unwrap();
    let ur = FakeUr::start(body.clone()).unwrap();
    let wsg = FakeWsg::start(body.clone()).unwrap();
    let mut cfg = UrConfig::for_hosts("127.0.0.1", "127.0.0.1");
    cfg.rtde = ur.rtde_addr.clone();
    cfg.script = ur.script_addr.clone();
    cfg.dashboard = ur.dashboard_addr.clone();
    cfg.gripper = wsg.addr.clone();
    Bench {
        rig,
        task,
        camera,
        probe,
        ur,
        wsg,
        body,
        cfg,
    }
}

/// Polls `f` until it holds; fails after 3 s (a loaded CI machine may
/// take a few periods longer than a quiet one, never seconds).
fn eventually(what: &str, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(
            t.elapsed() < Duration::from_secs(3),
            "not within 3 s: {what}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn robot(b: &Bench) -> Ur5eRobot {
    Ur5eRobot::new(&b.rig, b.cfg.clone(), Box::new(WallClock::default())).unwrap()
}

#[test]
fn the_handshake_reads_the_version_and_refuses_unknown_fields_and_a_second_writer() {
    let b = bench();
    let t = Duration::from_secs(2);
    let c = RtdeClient::connect(
        &b.cfg.rtde,
        t,
        500.0,
        &["timestamp", "actual_q"],
        &[&["input_int_register_24"]],
    )
    .unwrap();
    assert_eq!((c.version.major, c.version.minor), (5, 15));
    assert_eq!(c.output.types, vec![FieldType::Double, FieldType::Vector6d]);
    assert_eq!(c.inputs[0].types, vec![FieldType::I32]);
    let e = RtdeClient::connect(&b.cfg.rtde, t, 500.0, &["timestamp", "actual_qq"], &[])
        .err()
        .unwrap();
    assert!(
        matches!(&e, RtdeError::Refused { why, .. } if why.contains("output field actual_qq: NOT_FOUND")),
        "{e}"
    );
    // only one client writes inputs
    let e = RtdeClient::connect(
        &b.cfg.rtde,
        t,
        500.0,
        &["timestamp"],
        &[&["input_int_register_24"]],
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("IN_USE"), "{e}");
    drop(c);
    // released with the connection
    eventually("the inputs are free again", || {
        RtdeClient::connect(
            &b.cfg.rtde,
            t,
            500.0,
            &["timestamp"],
            &[&["input_int_register_24"]],
        )
        .is_ok()
    });
}

#[test]
fn the_stream_runs_at_500_hz_under_load() {
    let b = bench();
    let c = RtdeClient::connect(
        &b.cfg.rtde,
        Duration::from_secs(2),
        500.0,
        &r2rgen::drivers::ur::OUTPUTS,
        &[],
    )
    .unwrap();
    // two busy threads on a two-core machine
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let hogs: Vec<_> = (0..2)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                }
                x
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    let (n0, t0) = (c.stream().packages, Instant::now());
    let mut gaps = Vec::new();
    let mut last = c.stream().received;
    while t0.elapsed() < Duration::from_secs(2) {
        let s = c.stream();
        if s.received != last {
            if let (Some(a), Some(b)) = (last, s.received) {
                gaps.push(b.duration_since(a).as_secs_f64() * 1e3);
            }
            last = s.received;
        }
        std::thread::sleep(Duration::from_micros(300));
    }
    let n = c.stream().packages - n0;
    let rate = n as f64 / t0.elapsed().as_secs_f64();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for h in hogs {
        let _ = h.join();
    }
    gaps.sort_by(f64::total_cmp);
    let p99 = gaps.get(gaps.len() * 99 / 100).copied().unwrap_or(f64::NAN);
    eprintln!(
        "RTDE stream under load: {rate:.1} packages/s, gap p99 {p99:.2} ms, malformed {}",
        c.stream().malformed
    );
    assert!(rate > 400.0, "{rate} packages/s");
    assert_eq!(c.stream().malformed, 0);
}

#[test]
fn place_bottle_is_solved_through_rtde_and_the_wsg_in_real_time() {
    let mut b = bench();
    let mut robot = robot(&b);
    let layout = StateLayout::for_rig(&b.rig, Rotation::RotvecHome);
    let profile = b.rig.cameras[b.rig.camera_index(&b.task.cameras[0]).unwrap()]
        .profile
        .clone();
    let processing = profile.processing();
    let points = processing.points;
    let processor = CameraAwareProcessor::new(profile.intrinsics, processing).unwrap();
    let mut policy = ExpertPolicy::new(&b.probe, &layout, 8).unwrap();
    let mut cfg = LoopConfig::for_rig(&b.rig);
    cfg.max_ticks = 200;
    let mut lp = DeployLoop::new(cfg, &b.rig, layout, processor, points);
    let mut clock = WallClock::default();
    let out = lp
        .run_logged(&mut b.camera, &mut robot, &mut policy, &mut clock, None)
        .unwrap();
    let st = b.ur.stats();
    eprintln!(
        "ur5e over RTDE: {} ticks, {} commands, {} overruns, tracking {:.4} m, fake: {st:?}, wsg: {:?}",
        out.ticks,
        out.commands,
        out.overruns,
        out.max_tracking_error_m,
        b.wsg.stats()
    );
    assert_eq!(out.state, LoopState::Stopped, "{:?}", out.transitions);
    assert!(b.probe.succeeded(), "{out:?}");
    // the dashboard powered the arm on and released the brakes
    assert!(
        st.dashboard.iter().any(|c| c == "power on"),
        "{:?}",
        st.dashboard
    );
    assert!(st.dashboard.iter().any(|c| c == "brake release"));
    assert_eq!(
        (st.scripts, st.scripts_refused, st.watchdog_trips),
        (1, 0, 0)
    );
    assert_eq!(st.watchdog_hz, Some(10.0));
    assert_eq!(st.malformed, 0);
    // every command reached the controller
    assert!(
        st.inputs as usize >= out.commands,
        "{} inputs, {} commands",
        st.inputs,
        out.commands
    );
    assert!(b.wsg.stats().moves >= 2, "{:?}", b.wsg.stats());
    assert_eq!(b.wsg.stats().force_n, Some(20.0));
    assert!(b.body.errors().is_empty(), "{:?}", b.body.errors());
}

/// The expert with a learned model's slow start: a warm-up of 400 ms,
/// four RTDE watchdog periods.
struct SlowStart(ExpertPolicy);

impl r2rgen::runtime::ChunkPolicy for SlowStart {
    fn name(&self) -> &str {
        "slow start"
    }
    fn observe(
        &mut self,
        obs: &r2rgen::runtime::Observation<'_>,
    ) -> Result<(), r2rgen::runtime::RuntimeError> {
        self.0.observe(obs)
    }
    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), r2rgen::runtime::RuntimeError> {
        self.0.predict(rows)
    }
    fn done(&self) -> bool {
        self.0.done()
    }
    fn wants_warm_up(&self) -> bool {
        true
    }
    fn warm_up(
        &mut self,
        _obs: &r2rgen::runtime::Observation<'_>,
    ) -> Result<usize, r2rgen::runtime::RuntimeError> {
        std::thread::sleep(Duration::from_millis(400));
        Ok(1)
    }
}

#[test]
fn a_slow_model_warm_up_happens_before_the_control_script_starts() {
    // found by deploying a model on the fake controller: warmed up after
    // activation, the host wrote nothing for longer than the watchdog's
    // 100 ms and the controller stopped the program before the first tick
    let mut b = bench();
    let mut robot = robot(&b);
    let layout = StateLayout::for_rig(&b.rig, Rotation::RotvecHome);
    let profile = b.rig.cameras[b.rig.camera_index(&b.task.cameras[0]).unwrap()]
        .profile
        .clone();
    let processing = profile.processing();
    let points = processing.points;
    let processor = CameraAwareProcessor::new(profile.intrinsics, processing).unwrap();
    let mut policy = SlowStart(ExpertPolicy::new(&b.probe, &layout, 8).unwrap());
    let mut cfg = LoopConfig::for_rig(&b.rig);
    cfg.max_ticks = 5;
    let mut lp = DeployLoop::new(cfg, &b.rig, layout, processor, points);
    let mut clock = WallClock::default();
    let out = lp
        .run_logged(&mut b.camera, &mut robot, &mut policy, &mut clock, None)
        .unwrap();
    assert_eq!(out.warm_up, 1);
    assert_eq!(out.state, LoopState::Stopped, "{:?}", out.transitions);
    assert_eq!(out.ticks, 5, "{:?}", out.transitions);
    assert_eq!(b.ur.stats().watchdog_trips, 0, "{:?}", b.ur.stats());
}

fn active(b: &Bench) -> Ur5eRobot {
    let mut r = robot(b);
    r.connect().unwrap();
    r.activate().unwrap();
    r
}

fn hold_command(r: &mut Ur5eRobot) -> ArmCommand {
    let s = r.state().unwrap();
    ArmCommand {
        target: ArmTarget::Joints(s.arms[0].q.clone()),
        gripper_width: s.arms[0].gripper_width,
    }
}

#[test]
fn the_watchdog_stops_the_arm_when_the_host_stops_writing() {
    let mut b = bench();
    // 4 Hz: a host silent for 250 ms is stopped (a margin for a loaded
    // machine's scheduling while the host does write)
    b.cfg.watchdog_hz = 4.0;
    let mut r = active(&b);
    // joint 1 towards +2 rad (over 640 ms at 180 deg/s) for 30 periods, then stall
    let mut c = hold_command(&mut r);
    let q0 = b.ur.joints()[0];
    if let ArmTarget::Joints(q) = &mut c.target {
        q[0] += 2.0;
    }
    for _ in 0..30 {
        r.command(std::slice::from_ref(&c)).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(b.ur.runtime_state(), 2);
    let stalled = Instant::now();
    eventually("the program stopped", || b.ur.runtime_state() == 1);
    assert!(
        stalled.elapsed() >= Duration::from_millis(200),
        "{:?}",
        stalled.elapsed()
    );
    assert_eq!(b.ur.stats().watchdog_hz, Some(4.0));
    assert_eq!(b.ur.stats().watchdog_trips, 1);
    let q1 = b.ur.joints();
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(b.ur.joints(), q1, "the arm holds");
    // it had moved, and stopped short of the target the registers still hold
    let moved = q1[0] - q0;
    assert!(moved > 0.05 && moved < 1.8, "joint 1 moved {moved} rad");
    let s = r.state().unwrap();
    assert_eq!(
        s.mode,
        RobotMode::Fault,
        "the script stopped under an active driver"
    );
    let e = r.command(std::slice::from_ref(&c)).unwrap_err().to_string();
    assert!(e.contains("control script is not running"), "{e}");
    // activating again restarts the script
    r.stop().unwrap();
    r.activate().unwrap();
    assert_eq!(b.ur.stats().scripts, 2);
    let h = hold_command(&mut r);
    r.command(std::slice::from_ref(&h)).unwrap();
}

#[test]
fn a_protective_stop_is_reported_refused_and_needs_a_person_to_unlock() {
    let b = bench();
    let mut r = active(&b);
    let c = hold_command(&mut r);
    r.command(std::slice::from_ref(&c)).unwrap();
    b.ur.protective_stop();
    eventually("a protective stop reported", || {
        r.state().unwrap().mode == RobotMode::ProtectiveStop
    });
    let e = r.command(std::slice::from_ref(&c)).unwrap_err().to_string();
    assert!(e.contains("PROTECTIVE_STOP"), "{e}");
    r.stop().unwrap();
    let e = r.activate().unwrap_err().to_string();
    assert!(e.contains("PROTECTIVE_STOP"), "{e}");
    // a new driver refuses to connect over it
    let e = robot(&b).connect().unwrap_err().to_string();
    assert!(e.contains("unlock protective stop"), "{e}");
    r.dashboard().unwrap().unlock_protective_stop().unwrap();
    eventually("normal safety mode again", || {
        r.state().unwrap().mode == RobotMode::Idle
    });
    r.activate().unwrap();
    let h = hold_command(&mut r);
    r.command(std::slice::from_ref(&h)).unwrap();
}

#[test]
fn a_stalled_stream_and_a_dropped_link_are_disconnections_and_a_new_driver_reconnects() {
    let b = bench();
    let mut r = active(&b);
    b.ur.stall_output(true);
    std::thread::sleep(Duration::from_millis(80));
    let e = r.state().unwrap_err().to_string();
    assert!(
        e.contains("no RTDE package for") && e.contains("limit 50 ms"),
        "{e}"
    );
    b.ur.stall_output(false);
    eventually("fresh packages again", || r.state().is_ok());
    // the link goes: the driver is released, a new one connects (the
    // input registers are free again)
    drop(r);
    let mut again = None;
    eventually("a new driver connects", || {
        let mut r = robot(&b);
        let ok = r.connect().is_ok();
        if ok {
            again = Some(r);
        }
        ok
    });
    let mut r = again.unwrap();
    r.activate().unwrap();
    let h = hold_command(&mut r);
    r.command(std::slice::from_ref(&h)).unwrap();
    assert_eq!(r.lifecycle(), Lifecycle::Active);
}

/// A controller that handshakes properly, then sends `tail` raw.
fn broken_controller(tail: Vec<u8>) -> String {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        let (mut s, _) = l.accept().unwrap();
        loop {
            let Ok(Ok((t, p))) = rtde::read_package(&mut s) else {
                return;
            };
            let reply = match t {
                b'V' => vec![1],
                b'v' => [5u32, 15, 0, 1]
                    .iter()
                    .flat_map(|x| x.to_be_bytes())
                    .collect(),
                b'O' => {
                    let mut r = vec![1u8];
                    r.extend_from_slice(b"DOUBLE");
                    let _ = p;
                    r
                }
                b'S' => {
                    s.write_all(&rtde::package(b'S', &[1])).unwrap();
                    break;
                }
                _ => return,
            };
            s.write_all(&rtde::package(t, &reply)).unwrap();
        }
        s.write_all(&tail).unwrap();
        std::thread::sleep(Duration::from_millis(500));
    });
    addr
}

#[test]
fn malformed_packages_from_the_controller_are_counted_and_a_size_error_ends_the_stream() {
    let mut tail = Vec::new();
    // a good package, one of the wrong length, an unknown type, a text
    // message, another good one, then a size field of 2
    tail.extend(rtde::package(
        b'U',
        &[[1u8].as_slice(), &1.5f64.to_be_bytes()].concat(),
    ));
    tail.extend(rtde::package(b'U', &[1, 0, 0]));
    tail.extend(rtde::package(b'Z', &[1, 2, 3]));
    tail.extend(rtde::package(
        b'M',
        &[5, b'h', b'e', b'l', b'l', b'o', 3, b'f', b'o', b'o', 2],
    ));
    tail.extend(rtde::package(
        b'U',
        &[[1u8].as_slice(), &2.5f64.to_be_bytes()].concat(),
    ));
    tail.extend([0x00, 0x02, b'U']);
    let addr = broken_controller(tail);
    let c = RtdeClient::connect(&addr, Duration::from_secs(2), 500.0, &["timestamp"], &[]).unwrap();
    let start = Instant::now();
    while c.stream().ended.is_none() && start.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let s = c.stream();
    assert_eq!(s.packages, 2);
    assert_eq!(s.values, Some(vec![Value::Double(2.5)]));
    assert_eq!(s.malformed, 2, "{s:?}");
    assert_eq!(s.messages, vec!["foo: hello".to_string()]);
    assert!(
        s.ended.as_deref().unwrap_or("").contains("size field 2"),
        "{s:?}"
    );
}

#[test]
fn the_fake_controller_refuses_malformed_packages_without_dying() {
    let b = bench();
    let raw = |bytes: &[u8]| {
        let mut s = TcpStream::connect(&b.cfg.rtde).unwrap();
        s.set_read_timeout(Some(Duration::from_millis(500)))
            .unwrap();
        s.write_all(bytes).unwrap();
        let mut got = Vec::new();
        let mut chunk = [0u8; 256];
        while let Ok(n) = s.read(&mut chunk) {
            if n == 0 {
                break;
            }
            got.extend_from_slice(&chunk[..n]);
        }
        got
    };
    // an unknown type: a text message back
    let got = raw(&rtde::package(b'Z', &[]));
    assert_eq!(got.get(2), Some(&b'M'), "{got:?}");
    // a size under 3: the connection is closed
    let before = b.ur.stats().dropped;
    let got = raw(&[0x00, 0x01, b'V']);
    assert!(got.is_empty());
    assert_eq!(b.ur.stats().dropped, before + 1);
    // and it still serves a client
    active(&b);
}

#[test]
fn the_gripper_streams_its_width_moves_and_refuses_out_of_range_before_sending() {
    let b = bench();
    let mut g = WsgClient::connect(&b.cfg.gripper, Duration::from_secs(2), 15.0, 10).unwrap();
    eventually("width reports", || g.stream().reports >= 5);
    assert_eq!(b.wsg.stats().period_ms, Some(10));
    assert_eq!(b.wsg.stats().force_n, Some(15.0));
    let moves = b.wsg.stats().moves;
    assert!(g.move_to(0.111, 0.1).is_err());
    assert!(g.move_to(0.05, 0.5).is_err());
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(b.wsg.stats().moves, moves, "nothing was sent");
    g.move_to(0.03, 0.2).unwrap();
    let start = Instant::now();
    while g.stream().move_pending && start.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let s = g.stream();
    assert_eq!(s.move_status, Some(wsg::E_SUCCESS), "{s:?}");
    eventually("the width reported at the target", || {
        (g.stream().width_m.unwrap() - 0.03).abs() < 1e-4
    });
    // a frame with a bad CRC is ignored by the gripper
    let mut f = wsg::move_frame(0.08, 0.1).unwrap();
    let n = f.len();
    f[n - 2] ^= 0x55;
    let mut raw = TcpStream::connect(&b.cfg.gripper).unwrap();
    raw.write_all(&f).unwrap();
    eventually("the bad frame seen", || b.wsg.stats().crc_errors == 1);
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(b.wsg.stats().crc_errors, 1);
    assert_eq!(b.wsg.stats().moves, moves + 1);
}
