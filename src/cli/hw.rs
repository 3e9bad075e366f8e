//! A rig's hardware, shared by `deploy` and `record`: the robot driver
//! from a `[hardware]` table and the camera from its iceoryx2 service.
//! Errors are one line naming the field.

use r2rgen::drivers::{CameraDriver, Clock, RobotDriver};
use r2rgen::robot::Rig;
use r2rgen::runtime::config::HardwareSection;

/// `HOST` or `HOST:PORT` into its parts (`default` when no port is given).
fn host_port(field: &str, v: &str, default: u16) -> Result<(String, u16), String> {
    match v.rsplit_once(':') {
        Some((h, p)) => {
            let port = p
                .parse::<u16>()
                .map_err(|_| format!("{field} {v}: the port is not a number"))?;
            if h.is_empty() {
                return Err(format!("{field} {v}: no host"));
            }
            Ok((h.to_string(), port))
        }
        None if v.is_empty() => Err(format!("{field}: empty")),
        None => Ok((v.to_string(), default)),
    }
}

/// The robot driver of `backend` (`ur5e`, `piper`, `dual_piper`) for
/// `rig` on the devices of `hw`, on `clock`; `servo_hz` where the backend
/// takes one.
pub fn robot<C: Clock + Clone + 'static>(
    backend: &str,
    rig: &Rig,
    hw: &HardwareSection,
    servo_hz: f64,
    clock: &C,
) -> Result<Box<dyn RobotDriver>, String> {
    match backend {
        #[cfg(feature = "ur5e")]
        "ur5e" => {
            use r2rgen::drivers::ur::{Ur5eRobot, UrConfig};
            let host = hw
                .host
                .as_deref()
                .ok_or("hardware.host: the ur5e backend needs the controller (--host HOST[:PORT], or --fake)")?;
            let (h, port) = host_port("hardware.host", host, 30004)?;
            let mut c = UrConfig::for_hosts(&h, &h);
            c.rtde = format!("{h}:{port}");
            if let Some(p) = hw.script_port {
                c.script = format!("{h}:{p}");
            }
            if let Some(p) = hw.dashboard_port {
                c.dashboard = format!("{h}:{p}");
            }
            if let Some(g) = &hw.gripper {
                let (gh, gp) = host_port("hardware.gripper", g, 1000)?;
                c.gripper = format!("{gh}:{gp}");
            }
            c.servo_hz = servo_hz;
            let r = Ur5eRobot::new(rig, c, Box::new(clock.clone())).map_err(|e| e.to_string())?;
            Ok(Box::new(r))
        }
        #[cfg(all(feature = "piper", feature = "socketcan"))]
        "piper" | "dual_piper" => {
            use r2rgen::drivers::piper::{PiperConfig, PiperRobot};
            let n = rig.arms.len();
            if hw.can.len() != n {
                return Err(format!(
                    "hardware.can: {} interfaces for the {n} arms of {} (e.g. --can {})",
                    hw.can.len(),
                    rig.name,
                    if n == 2 { "can0,can1" } else { "can0" }
                ));
            }
            let mut buses: Vec<Box<dyn r2rgen::drivers::can::CanBus>> = Vec::new();
            for name in &hw.can {
                let b = r2rgen::drivers::can::SocketCanBus::open(name)
                    .map_err(|e| format!("hardware.can {name}: {e}"))?;
                buses.push(Box::new(b));
            }
            let cfg = PiperConfig {
                servo_hz,
                ..PiperConfig::default()
            };
            let r = PiperRobot::new(rig, buses, Box::new(clock.clone()), cfg)
                .map_err(|e| e.to_string())?;
            Ok(Box::new(r))
        }
        #[cfg(all(feature = "piper", not(feature = "socketcan")))]
        "piper" | "dual_piper" => Err(
            "backend: this r2rgen was built without SocketCAN: cargo build --release --features socketcan (or --fake)"
                .into(),
        ),
        other => Err(format!(
            "backend {other}: this r2rgen was built without its driver (features ur5e, piper), or use --fake"
        )),
    }
}

/// The camera `camera` of `rig` from its iceoryx2 service (`hw`'s
/// `camera_service`, default `r2rgen/camera/<camera>`): the header's camera
/// name and depth size must be the rig camera's.
#[cfg(feature = "iceoryx2")]
pub fn camera<C: Clock + Clone + 'static>(
    rig: &Rig,
    camera: &str,
    hw: &HardwareSection,
    clock: &C,
) -> Result<Box<dyn CameraDriver>, String> {
    use r2rgen::drivers::iox::{IoxCamera, IoxCameraConfig};
    let cam = rig
        .camera_index(camera)
        .map_err(|e| format!("camera {camera}: {e}"))?;
    let k = rig.cameras[cam].profile.intrinsics;
    let mut c = IoxCameraConfig::for_camera(camera, Some((k.width, k.height)));
    if let Some(s) = &hw.camera_service {
        c.iox.service = s.clone();
    }
    c.iox.root = hw.iox_root.as_ref().map(std::path::PathBuf::from);
    c.iox.prefix = hw.iox_prefix.clone();
    Ok(Box::new(IoxCamera::new(c, Box::new(clock.clone()))))
}

/// Without the camera service: the error that says how to build it.
#[cfg(not(feature = "iceoryx2"))]
pub fn camera<C: Clock + Clone + 'static>(
    _: &Rig,
    _: &str,
    _: &HardwareSection,
    _: &C,
) -> Result<Box<dyn CameraDriver>, String> {
    Err("hardware.camera_service: on hardware the frames come through the iceoryx2 camera service, which this build lacks: cargo build --release --features iceoryx2 (or --fake)".into())
}
