//! Camera frames over iceoryx2 shared memory (feature `iceoryx2`).
//!
//! The vendor SDK stays out of the runtime process: a camera process (the
//! Femto Bolt publisher `tools/femto_bolt_publish.py`, or `r2rgen camera
//! publish`, which replays a recording) publishes every frame into a
//! publish-subscribe service, and [`IoxCamera`] (a [`CameraDriver`])
//! subscribes. A crash in the SDK ends the camera process, not the loop:
//! the loop sees a camera that stops answering and stops the arm.
//!
//! # Wire format (version [`WIRE_VERSION`])
//!
//! Service: publish-subscribe, payload `[u8]` (iceoryx2 type name `u8`),
//! user header [`FrameHeader`] (type name [`HEADER_TYPE_NAME`], `repr(C)`,
//! 192 bytes, alignment 8). The payload is the depth image, row-major,
//! little-endian `u16` in units of `depth_unit_mm` millimetres (`0` = no
//! return), then, when `colour_width × colour_height > 0`, the colour image,
//! row-major RGB8. Its length must be exactly
//! `2·dw·dh + 3·cw·ch` bytes. `stamp_ns` is the capture time on the host's
//! `CLOCK_MONOTONIC` (Python: `time.monotonic_ns()`), so publisher and
//! subscriber on one computer agree on a frame's age. The service keeps no
//! history and overwrites a slow subscriber's oldest frame (a policy wants
//! the newest frame; a gap in `seq` is a dropped frame and is counted).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

/// The iceoryx2 service flavour: inter-process, ports usable from any thread.
type Ipc = iceoryx2::service::ipc_threadsafe::Service;

use super::{CameraDriver, CameraFrame, CameraInfo, Clock, DriverError, Lifecycle};
use crate::camera::{DepthImage, PinholeIntrinsics};
use crate::geom::Rgb;

/// The version of the frame wire format in [`FrameHeader::version`].
pub const WIRE_VERSION: u32 = 1;
/// The iceoryx2 type name of [`FrameHeader`] (other languages must use it).
pub const HEADER_TYPE_NAME: &str = "r2rgen::CameraFrameHeader";
/// [`FrameHeader::flags`]: the colour image is registered to the depth image
/// (same size, pixel `(u, v)` of both sees the same point).
pub const FLAG_COLOUR_REGISTERED: u32 = 1;
/// The largest image side accepted (pixels).
pub const MAX_SIDE: u32 = 4096;

/// The header sent next to each frame's bytes (see the module's wire format).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("r2rgen::CameraFrameHeader")]
pub struct FrameHeader {
    /// [`WIRE_VERSION`].
    pub version: u32,
    /// Bit set: [`FLAG_COLOUR_REGISTERED`].
    pub flags: u32,
    /// Frame number from the camera's start, +1 per captured frame.
    pub seq: u64,
    /// Capture time, host `CLOCK_MONOTONIC` (nanoseconds).
    pub stamp_ns: u64,
    /// Depth image width (pixels).
    pub depth_width: u32,
    /// Depth image height (pixels).
    pub depth_height: u32,
    /// Colour image width (pixels; 0 = no colour).
    pub colour_width: u32,
    /// Colour image height (pixels; 0 = no colour).
    pub colour_height: u32,
    /// Millimetres per depth unit (Femto Bolt Y16: 1.0).
    pub depth_unit_mm: f64,
    /// Depth intrinsics: focal length x (pixels).
    pub fx: f64,
    /// Depth intrinsics: focal length y (pixels).
    pub fy: f64,
    /// Depth intrinsics: principal point x (pixels).
    pub cx: f64,
    /// Depth intrinsics: principal point y (pixels).
    pub cy: f64,
    /// The camera's nominal frame rate (Hz).
    pub rate_hz: f64,
    /// The profile name, UTF-8, NUL-padded (e.g. `femto_bolt_nfov_unbinned`).
    pub profile: [u8; 64],
    /// The camera's name, UTF-8, NUL-padded (the rig camera it is, e.g. `head`).
    pub camera: [u8; 40],
}

const _: () = assert!(std::mem::size_of::<FrameHeader>() == 192);
const _: () = assert!(std::mem::align_of::<FrameHeader>() == 8);

impl Default for FrameHeader {
    fn default() -> Self {
        Self {
            version: WIRE_VERSION,
            flags: 0,
            seq: 0,
            stamp_ns: 0,
            depth_width: 0,
            depth_height: 0,
            colour_width: 0,
            colour_height: 0,
            depth_unit_mm: 1.0,
            fx: 0.0,
            fy: 0.0,
            cx: 0.0,
            cy: 0.0,
            rate_hz: 0.0,
            profile: [0; 64],
            camera: [0; 40],
        }
    }
}

impl FrameHeader {
    /// A header for a `depth` image of `k`'s size, colour `colour` (width,
    /// height; `(0, 0)` none), stamped `stamp_ns` (host monotonic).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        camera: &str,
        profile: &str,
        k: &PinholeIntrinsics,
        rate_hz: f64,
        seq: u64,
        stamp_ns: u64,
        colour: (u32, u32),
        registered: bool,
    ) -> Self {
        Self {
            version: WIRE_VERSION,
            flags: if registered {
                FLAG_COLOUR_REGISTERED
            } else {
                0
            },
            seq,
            stamp_ns,
            depth_width: k.width,
            depth_height: k.height,
            colour_width: colour.0,
            colour_height: colour.1,
            depth_unit_mm: 1.0,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            rate_hz,
            profile: padded(profile),
            camera: padded(camera),
        }
    }

    /// The payload length this header announces (bytes).
    pub fn payload_len(&self) -> usize {
        2 * self.depth_width as usize * self.depth_height as usize
            + 3 * self.colour_width as usize * self.colour_height as usize
    }

    /// The depth intrinsics.
    pub fn intrinsics(&self) -> PinholeIntrinsics {
        PinholeIntrinsics {
            width: self.depth_width,
            height: self.depth_height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }

    /// The profile name.
    pub fn profile_name(&self) -> String {
        unpadded(&self.profile)
    }

    /// The camera's name.
    pub fn camera_name(&self) -> String {
        unpadded(&self.camera)
    }

    /// Why this header cannot describe a frame of `len` payload bytes; `None` if it can.
    pub fn problem(&self, len: usize) -> Option<String> {
        if self.version != WIRE_VERSION {
            return Some(format!(
                "wire version {}, this r2rgen reads {WIRE_VERSION}",
                self.version
            ));
        }
        let side = |w: u32, h: u32| (1..=MAX_SIDE).contains(&w) && (1..=MAX_SIDE).contains(&h);
        if !side(self.depth_width, self.depth_height) {
            return Some(format!(
                "depth {}x{} (1 to {MAX_SIDE} pixels a side)",
                self.depth_width, self.depth_height
            ));
        }
        let none = self.colour_width == 0 && self.colour_height == 0;
        if !none && !side(self.colour_width, self.colour_height) {
            return Some(format!(
                "colour {}x{} (0x0, or 1 to {MAX_SIDE} pixels a side)",
                self.colour_width, self.colour_height
            ));
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if ![self.fx, self.fy, self.depth_unit_mm, self.rate_hz]
            .into_iter()
            .all(positive)
            || !self.cx.is_finite()
            || !self.cy.is_finite()
        {
            return Some(format!(
                "fx {} fy {} cx {} cy {} depth_unit_mm {} rate_hz {} (finite; fx, fy, unit and rate > 0)",
                self.fx, self.fy, self.cx, self.cy, self.depth_unit_mm, self.rate_hz
            ));
        }
        if len != self.payload_len() {
            return Some(format!(
                "payload {len} bytes, the header's sizes need {}",
                self.payload_len()
            ));
        }
        None
    }
}

fn padded<const N: usize>(s: &str) -> [u8; N] {
    let mut out = [0u8; N];
    // keep whole UTF-8 characters
    let mut end = s.len().min(N);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&s.as_bytes()[..end]);
    out
}

fn unpadded(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

/// The host's `CLOCK_MONOTONIC` (nanoseconds): the stamps of the wire format.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid pointer.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Where the camera service lives.
#[derive(Debug, Clone, PartialEq)]
pub struct IoxConfig {
    /// The service name (e.g. `r2rgen/camera/head`).
    pub service: String,
    /// iceoryx2's root directory for its management files (default
    /// `/tmp/iceoryx2`); tests give each run its own.
    pub root: Option<PathBuf>,
    /// The prefix of iceoryx2's shared-memory files (default `iox2_`).
    pub prefix: Option<String>,
}

impl IoxConfig {
    /// The default service of rig camera `camera`: `r2rgen/camera/<camera>`.
    pub fn for_camera(camera: &str) -> Self {
        Self {
            service: format!("r2rgen/camera/{camera}"),
            root: None,
            prefix: None,
        }
    }

    /// Removes this service's iceoryx2 files: the root directory (when
    /// one is set) and the shared-memory files `/dev/shm/<prefix>*` (when
    /// a prefix other than iceoryx2's default is set). For private
    /// services (tests, `driver check --fake`) once every port is gone.
    pub fn remove_files(&self) {
        if let Some(root) = &self.root {
            let _ = std::fs::remove_dir_all(root);
        }
        let Some(prefix) = self
            .prefix
            .as_deref()
            .filter(|p| !p.is_empty() && *p != "iox2_")
        else {
            return;
        };
        if let Ok(dir) = std::fs::read_dir("/dev/shm") {
            for e in dir.flatten() {
                if e.file_name().to_string_lossy().starts_with(prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
    }

    fn node(&self, device: &str) -> Result<Node<Ipc>, DriverError> {
        let refused = |why: String| DriverError::Refused {
            device: device.into(),
            why,
        };
        let mut config = Config::default();
        if let Some(root) = &self.root {
            let s = root.to_string_lossy();
            let p = Path::new(s.as_bytes())
                .map_err(|e| refused(format!("iceoryx2 root {s}: {e:?}")))?;
            config.global.set_root_path(&p);
        }
        if let Some(prefix) = &self.prefix {
            config.global.prefix = FileName::new(prefix.as_bytes())
                .map_err(|e| refused(format!("iceoryx2 prefix {prefix}: {e:?}")))?;
        }
        NodeBuilder::new()
            .config(&config)
            // r2rgen handles Ctrl-C itself (the loop stops the arm first)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Ipc>()
            .map_err(|e| refused(format!("iceoryx2 node: {e:?}")))
    }

    fn name(&self, device: &str) -> Result<ServiceName, DriverError> {
        ServiceName::new(&self.service).map_err(|e| DriverError::Refused {
            device: device.into(),
            why: format!("service name {:?}: {e:?}", self.service),
        })
    }
}

type Pub = iceoryx2::port::publisher::Publisher<Ipc, [u8], FrameHeader>;
type Sub = iceoryx2::port::subscriber::Subscriber<Ipc, [u8], FrameHeader>;

/// The publishing side of a camera service: one per camera process.
pub struct FramePublisher {
    service: String,
    publisher: Pub,
    port: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>,
    max_len: usize,
    _node: Node<Ipc>,
}

impl FramePublisher {
    /// Creates the service `cfg.service` for frames of at most `max_len`
    /// payload bytes (depth plus colour). Refused when another process
    /// already publishes on it.
    pub fn create(cfg: &IoxConfig, max_len: usize) -> Result<Self, DriverError> {
        let device = format!("camera service {}", cfg.service);
        let refused = |why: String| DriverError::Refused {
            device: device.clone(),
            why,
        };
        let node = cfg.node(&device)?;
        let port = node
            .service_builder(&cfg.name(&device)?)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .max_publishers(1)
            .max_subscribers(4)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| refused(format!("{e:?}")))?;
        let publisher = port
            .publisher_builder()
            .initial_max_slice_len(max_len.max(1))
            .max_loaned_samples(1)
            .create()
            .map_err(|e| {
                refused(format!(
                    "publisher (is another camera process publishing?): {e:?}"
                ))
            })?;
        Ok(Self {
            service: cfg.service.clone(),
            publisher,
            port,
            max_len,
            _node: node,
        })
    }

    /// The number of subscribers connected now.
    pub fn subscribers(&self) -> usize {
        self.port.dynamic_config().number_of_subscribers()
    }

    /// Sends one frame: `header` (its sizes must match), `depth` (row-major,
    /// units of `header.depth_unit_mm`), `colour` (row-major RGB8 bytes, or
    /// empty when the header announces none). Returns the number of
    /// subscribers it reached.
    pub fn send(
        &self,
        header: &FrameHeader,
        depth: &[u16],
        colour: &[u8],
    ) -> Result<usize, DriverError> {
        let refused = |why: String| DriverError::Refused {
            device: format!("camera service {}", self.service),
            why,
        };
        let len = 2 * depth.len() + colour.len();
        if let Some(p) = header.problem(len) {
            return Err(refused(format!("frame {}: {p}", header.seq)));
        }
        if len > self.max_len {
            return Err(refused(format!(
                "frame {}: {len} bytes, the service was created for at most {}",
                header.seq, self.max_len
            )));
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| refused(format!("loan: {e:?}")))?;
        *sample.user_header_mut() = *header;
        let out = sample.payload_mut();
        let (d, c) = out.split_at_mut(2 * depth.len());
        for (o, v) in d.chunks_exact_mut(2).zip(depth) {
            let b = v.to_le_bytes();
            o[0].write(b[0]);
            o[1].write(b[1]);
        }
        for (o, v) in c.iter_mut().zip(colour) {
            o.write(*v);
        }
        // SAFETY: every byte of the slice was written above (depth: 2 per
        // value over 2·len(depth) bytes; colour: the rest, len(colour) bytes).
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| refused(format!("send: {e:?}")))
    }

    /// Sends a [`CameraFrame`] (depth in millimetres; colour, if any,
    /// registered to it) as camera `camera` of profile `profile`, with
    /// depth intrinsics `k`, stamped `stamp_ns` (host monotonic).
    pub fn send_frame(
        &self,
        camera: &str,
        profile: &str,
        k: &PinholeIntrinsics,
        rate_hz: f64,
        frame: &CameraFrame,
        stamp_ns: u64,
    ) -> Result<usize, DriverError> {
        let DepthImage::Millimetres {
            width,
            height,
            data,
        } = &frame.depth
        else {
            return Err(DriverError::Refused {
                device: format!("camera service {}", self.service),
                why: format!(
                    "frame {}: depth in metres; the wire carries millimetres",
                    frame.seq
                ),
            });
        };
        let k = PinholeIntrinsics {
            width: *width,
            height: *height,
            ..*k
        };
        let colour: Vec<u8> = frame
            .colour
            .as_ref()
            .map(|c| c.iter().flatten().copied().collect())
            .unwrap_or_default();
        let size = if colour.is_empty() {
            (0, 0)
        } else {
            (*width, *height)
        };
        let header = FrameHeader::new(
            camera,
            profile,
            &k,
            rate_hz,
            frame.seq,
            stamp_ns,
            size,
            !colour.is_empty(),
        );
        self.send(&header, data, &colour)
    }
}

/// What an [`IoxCamera`] has seen since `start`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CameraStats {
    /// Frames handed to the loop.
    pub delivered: u64,
    /// Frames received but superseded by a newer one before the loop asked.
    pub superseded: u64,
    /// Frames the camera produced that never arrived (gaps in `seq`: the
    /// service overwrote them while the subscriber was slow).
    pub lost: u64,
    /// Frames refused (a header or size that does not fit; see the log).
    pub malformed: u64,
    /// Frames whose colour was dropped because it is not registered to depth.
    pub colour_dropped: u64,
    /// Times `seq` went backwards (the camera process restarted).
    pub restarts: u64,
}

/// Settings of an [`IoxCamera`].
#[derive(Debug, Clone, PartialEq)]
pub struct IoxCameraConfig {
    /// The service.
    pub iox: IoxConfig,
    /// The rig camera this must be (the header's camera name); `None`: any.
    pub camera: Option<String>,
    /// The depth image size the processing expects (pixels); `None`: any.
    pub size: Option<(u32, u32)>,
    /// How long `start` waits for the service and its first frame.
    pub connect_timeout: Duration,
    /// How long `next_frame` waits for a frame.
    pub frame_timeout: Duration,
    /// How often the subscriber looks for a frame while waiting.
    pub poll: Duration,
}

impl IoxCameraConfig {
    /// Defaults for rig camera `camera` of depth size `size`: service
    /// `r2rgen/camera/<camera>`, 5 s to connect, 500 ms per frame, polled
    /// every 200 µs.
    pub fn for_camera(camera: &str, size: Option<(u32, u32)>) -> Self {
        Self {
            iox: IoxConfig::for_camera(camera),
            camera: Some(camera.into()),
            size,
            connect_timeout: Duration::from_secs(5),
            frame_timeout: Duration::from_millis(500),
            poll: Duration::from_micros(200),
        }
    }
}

/// A camera read from an iceoryx2 frame service (see the module docs).
/// Frames are stamped on the loop's clock: the loop clock's now minus the
/// frame's age on the host monotonic clock.
pub struct IoxCamera {
    cfg: IoxCameraConfig,
    device: String,
    clock: Box<dyn Clock>,
    state: Lifecycle,
    sub: Option<(Node<Ipc>, Sub)>,
    info: Option<CameraInfo>,
    pending: Option<CameraFrame>,
    last_seq: Option<u64>,
    stats: CameraStats,
    last_problem: Option<String>,
}

impl IoxCamera {
    /// A camera on `cfg`, stamping on `clock` (the loop's).
    pub fn new(cfg: IoxCameraConfig, clock: Box<dyn Clock>) -> Self {
        let device = format!("camera {}", cfg.iox.service);
        Self {
            cfg,
            device,
            clock,
            state: Lifecycle::Unconfigured,
            sub: None,
            info: None,
            pending: None,
            last_seq: None,
            stats: CameraStats::default(),
            last_problem: None,
        }
    }

    /// What it has seen since `start`.
    pub fn stats(&self) -> CameraStats {
        self.stats
    }

    /// The stream's description (after `start`).
    pub fn info(&self) -> Option<&CameraInfo> {
        self.info.as_ref()
    }

    fn lifecycle(&self, call: &'static str) -> DriverError {
        DriverError::Lifecycle {
            device: self.device.clone(),
            call,
            state: self.state,
        }
    }

    fn open(&self, deadline: Instant) -> Result<(Node<Ipc>, Sub), DriverError> {
        let node = self.cfg.iox.node(&self.device)?;
        let name = self.cfg.iox.name(&self.device)?;
        loop {
            let opened = node
                .service_builder(&name)
                .publish_subscribe::<[u8]>()
                .user_header::<FrameHeader>()
                .open();
            match opened {
                Ok(port) => {
                    let sub =
                        port.subscriber_builder()
                            .create()
                            .map_err(|e| DriverError::Refused {
                                device: self.device.clone(),
                                why: format!("subscriber: {e:?}"),
                            })?;
                    return Ok((node, sub));
                }
                Err(e) => {
                    use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as E;
                    let retry = matches!(
                        e,
                        E::DoesNotExist
                            | E::InsufficientPermissions
                            | E::ServiceInCorruptedState
                            | E::IsMarkedForDestruction
                            | E::HangsInCreation
                    );
                    if !retry {
                        return Err(DriverError::Refused {
                            device: self.device.clone(),
                            why: format!(
                                "the service does not carry r2rgen camera frames (header {HEADER_TYPE_NAME}, payload [u8]): {e:?}"
                            ),
                        });
                    }
                    if Instant::now() >= deadline {
                        return Err(DriverError::Disconnected {
                            device: self.device.clone(),
                            why: format!(
                                "no camera process publishes on it ({e:?}); start tools/femto_bolt_publish.py or `r2rgen camera publish`"
                            ),
                        });
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
    }

    /// The newest well-formed frame waiting, decoded; `None` if none is.
    fn take_newest(&mut self) -> Result<Option<(FrameHeader, CameraFrame)>, DriverError> {
        let Some((_, sub)) = &self.sub else {
            return Err(self.lifecycle("next_frame"));
        };
        let mut newest = None;
        loop {
            let sample = sub.receive().map_err(|e| DriverError::Disconnected {
                device: self.device.clone(),
                why: format!("receive: {e:?}"),
            })?;
            let Some(sample) = sample else { break };
            let header = *sample.user_header();
            if let Some(p) = header.problem(sample.payload().len()) {
                self.stats.malformed += 1;
                if self.last_problem.as_deref() != Some(p.as_str()) {
                    tracing::warn!(camera = %self.device, seq = header.seq, "frame refused: {p}");
                }
                self.last_problem = Some(p);
                continue;
            }
            match self.last_seq {
                Some(last) if header.seq > last => self.stats.lost += header.seq - last - 1,
                Some(last) => {
                    self.stats.restarts += 1;
                    tracing::warn!(camera = %self.device, from = last, to = header.seq, "frame sequence restarted (the camera process restarted?)");
                }
                None => {}
            }
            self.last_seq = Some(header.seq);
            if newest.is_some() {
                self.stats.superseded += 1;
            }
            newest = Some(sample);
        }
        let Some(sample) = newest else {
            return Ok(None);
        };
        let h = *sample.user_header();
        let age_ns = monotonic_ns().saturating_sub(h.stamp_ns);
        let bytes = sample.payload();
        let n = h.depth_width as usize * h.depth_height as usize;
        let (d, c) = bytes.split_at(2 * n);
        let unit = h.depth_unit_mm;
        let data: Vec<u16> = d
            .chunks_exact(2)
            .map(|b| {
                let v = u16::from_le_bytes([b[0], b[1]]);
                if unit == 1.0 {
                    v
                } else {
                    (f64::from(v) * unit).round().min(f64::from(u16::MAX)) as u16
                }
            })
            .collect();
        let registered = h.flags & FLAG_COLOUR_REGISTERED != 0
            && h.colour_width == h.depth_width
            && h.colour_height == h.depth_height;
        let colour = if c.is_empty() {
            None
        } else if registered {
            Some(
                c.chunks_exact(3)
                    .map(|p| -> Rgb { [p[0], p[1], p[2]] })
                    .collect(),
            )
        } else {
            if self.stats.colour_dropped == 0 {
                tracing::warn!(
                    camera = %self.device,
                    "colour {}x{} is not registered to depth {}x{}: dropped (publish it aligned to depth)",
                    h.colour_width, h.colour_height, h.depth_width, h.depth_height
                );
            }
            self.stats.colour_dropped += 1;
            None
        };
        drop(sample);
        let frame = CameraFrame {
            seq: h.seq,
            stamp_ns: self.clock.now_ns().saturating_sub(age_ns),
            depth: DepthImage::Millimetres {
                width: h.depth_width,
                height: h.depth_height,
                data,
            },
            colour,
        };
        Ok(Some((h, frame)))
    }

    fn wait(&mut self, timeout: Duration) -> Result<(FrameHeader, CameraFrame), DriverError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(f) = self.take_newest()? {
                return Ok(f);
            }
            if Instant::now() >= deadline {
                let why = match &self.last_problem {
                    Some(p) if self.stats.malformed > 0 => {
                        format!("; {} frames refused, the last: {p}", self.stats.malformed)
                    }
                    _ => String::new(),
                };
                return Err(if why.is_empty() {
                    DriverError::Timeout {
                        device: self.device.clone(),
                        waited_ms: timeout.as_millis() as u64,
                    }
                } else {
                    DriverError::Disconnected {
                        device: self.device.clone(),
                        why: format!("no valid frame within {} ms{why}", timeout.as_millis()),
                    }
                });
            }
            std::thread::sleep(self.cfg.poll);
        }
    }

    fn check(&self, h: &FrameHeader) -> Result<(), DriverError> {
        let refused = |why: String| DriverError::Refused {
            device: self.device.clone(),
            why,
        };
        if let Some(want) = &self.cfg.camera {
            let got = h.camera_name();
            if &got != want {
                return Err(refused(format!(
                    "the frames are camera {got:?}'s, this rig camera is {want:?}"
                )));
            }
        }
        if let Some((w, hh)) = self.cfg.size
            && (h.depth_width, h.depth_height) != (w, hh)
        {
            return Err(refused(format!(
                "depth {}x{} (profile {}), the processing expects {w}x{hh}",
                h.depth_width,
                h.depth_height,
                h.profile_name()
            )));
        }
        Ok(())
    }
}

impl CameraDriver for IoxCamera {
    fn name(&self) -> &str {
        &self.device
    }

    fn start(&mut self) -> Result<CameraInfo, DriverError> {
        if !matches!(self.state, Lifecycle::Unconfigured | Lifecycle::Stopped) {
            return Err(self.lifecycle("start"));
        }
        let deadline = Instant::now() + self.cfg.connect_timeout;
        if self.sub.is_none() {
            self.sub = Some(self.open(deadline)?);
        }
        self.stats = CameraStats::default();
        self.last_seq = None;
        let left = deadline.saturating_duration_since(Instant::now());
        let (h, frame) = self.wait(left.max(self.cfg.poll))?;
        self.check(&h)?;
        let info = CameraInfo {
            name: h.camera_name(),
            profile: h.profile_name(),
            intrinsics: h.intrinsics(),
            rate_hz: h.rate_hz,
        };
        self.info = Some(info.clone());
        self.pending = Some(frame);
        self.state = Lifecycle::Active;
        Ok(info)
    }

    fn next_frame(&mut self) -> Result<CameraFrame, DriverError> {
        if self.state != Lifecycle::Active {
            return Err(self.lifecycle("next_frame"));
        }
        // a newer frame than the one start kept wins
        let frame = match self.take_newest()? {
            Some((h, f)) => {
                if self.pending.take().is_some() {
                    self.stats.superseded += 1;
                }
                self.check(&h)?;
                f
            }
            None => match self.pending.take() {
                Some(f) => f,
                None => {
                    let (h, f) = self.wait(self.cfg.frame_timeout)?;
                    self.check(&h)?;
                    f
                }
            },
        };
        self.stats.delivered += 1;
        Ok(frame)
    }

    fn stop(&mut self) -> Result<(), DriverError> {
        if self.state != Lifecycle::Active {
            return Err(self.lifecycle("stop"));
        }
        self.pending = None;
        self.state = Lifecycle::Stopped;
        Ok(())
    }
}
