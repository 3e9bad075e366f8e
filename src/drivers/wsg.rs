//! The Weiss / SCHUNK WSG-50 gripper over TCP (port 1000), binary "WSG
//! Command Set": `AA AA AA` preamble, command id, little-endian payload
//! length, payload, CRC-16 (little-endian). Every payload value is
//! little-endian; floats are IEEE-754 f32 in millimetres and mm/s. A reply
//! starts with a `u16` status; a motion command answers `E_CMD_PENDING`
//! first and its final status when the motion ends.
//!
//! Facts (frame layout, CRC, ids, ranges) from the public wsg50-ros-pkg
//! driver as gathered in the project's reference notes; the code is ours.
//!
//! Units in this module's API: metres and m/s (converted to the wire's
//! millimetres at the edge). Limits are enforced before sending: width
//! 0..=110 mm, speed 0.1..=420 mm/s.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Homing (u8 direction).
pub const CMD_HOMING: u8 = 0x20;
/// Pre-position / move (u8 flags, f32 width mm, f32 speed mm/s).
pub const CMD_MOVE: u8 = 0x21;
/// Stop.
pub const CMD_STOP: u8 = 0x22;
/// Fast stop (the gripper refuses motion until acknowledged).
pub const CMD_FAST_STOP: u8 = 0x23;
/// Acknowledge a fault or fast stop (payload `"ack"`).
pub const CMD_ACK: u8 = 0x24;
/// Grasp (f32 width, f32 speed).
pub const CMD_GRASP: u8 = 0x25;
/// Release (f32 width, f32 speed).
pub const CMD_RELEASE: u8 = 0x26;
/// Set the force limit (f32 N).
pub const CMD_SET_FORCE: u8 = 0x32;
/// Opening width (u8 flags: bit 0 auto-update; u16 period ms); replies f32 mm.
pub const CMD_WIDTH: u8 = 0x43;

/// Status: success.
pub const E_SUCCESS: u16 = 0;
/// Status: a command is being executed (the final status follows).
pub const E_CMD_PENDING: u16 = 26;
/// Status: the axis is blocked (an object in the way).
pub const E_AXIS_BLOCKED: u16 = 29;

/// Widest opening (metres).
pub const MAX_WIDTH_M: f64 = 0.110;
/// Speed range (m/s).
pub const SPEED_RANGE_M_S: (f64, f64) = (0.0001, 0.420);

const PREAMBLE: [u8; 3] = [0xAA; 3];

/// The CRC table: polynomial 0x1021, MSB-first.
const fn crc_table() -> [u16; 256] {
    let mut t = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = (i as u16) << 8;
        let mut b = 0;
        while b < 8 {
            c = if c & 0x8000 != 0 {
                (c << 1) ^ 0x1021
            } else {
                c << 1
            };
            b += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
}

static CRC_TABLE: [u16; 256] = crc_table();

/// The WSG's CRC-16 of `bytes` from `seed` (0xFFFF for a whole frame):
/// `crc = T[(crc ^ b) & 0xFF] ^ (crc >> 8)` with the MSB-first 0x1021
/// table, as the device computes it (not the CCITT standard's update).
pub fn crc16(seed: u16, bytes: &[u8]) -> u16 {
    bytes.iter().fold(seed, |crc, &b| {
        CRC_TABLE[usize::from((crc ^ u16::from(b)) & 0xFF)] ^ (crc >> 8)
    })
}

/// A whole frame of command `id` with `payload`.
pub fn frame(id: u8, payload: &[u8]) -> Vec<u8> {
    let mut f = Vec::with_capacity(8 + payload.len());
    f.extend_from_slice(&PREAMBLE);
    f.push(id);
    f.extend_from_slice(&(payload.len() as u16).to_le_bytes());
    f.extend_from_slice(payload);
    let crc = crc16(0xFFFF, &f);
    f.extend_from_slice(&crc.to_le_bytes());
    f
}

/// A MOVE frame to `width_m` at `speed_m_s`; refused outside the
/// gripper's range (width 0..=110 mm, speed 0.1..=420 mm/s).
pub fn move_frame(width_m: f64, speed_m_s: f64) -> Result<Vec<u8>, String> {
    check(width_m, speed_m_s)?;
    let mut p = vec![0u8];
    p.extend_from_slice(&((width_m * 1000.0) as f32).to_le_bytes());
    p.extend_from_slice(&((speed_m_s * 1000.0) as f32).to_le_bytes());
    Ok(frame(CMD_MOVE, &p))
}

fn check(width_m: f64, speed_m_s: f64) -> Result<(), String> {
    if !(width_m.is_finite() && (0.0..=MAX_WIDTH_M).contains(&width_m)) {
        return Err(format!("width {width_m} m outside 0..{MAX_WIDTH_M} m"));
    }
    let (lo, hi) = SPEED_RANGE_M_S;
    if !(speed_m_s.is_finite() && (lo..=hi).contains(&speed_m_s)) {
        return Err(format!("speed {speed_m_s} m/s outside {lo}..{hi} m/s"));
    }
    Ok(())
}

/// A parsed frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// The command id.
    pub id: u8,
    /// The payload.
    pub payload: Vec<u8>,
}

impl Frame {
    /// A reply's status (its first two bytes).
    pub fn status(&self) -> Option<u16> {
        Some(u16::from_le_bytes([
            *self.payload.first()?,
            *self.payload.get(1)?,
        ]))
    }

    /// The little-endian f32 at byte `off` of the payload.
    pub fn f32_at(&self, off: usize) -> Option<f32> {
        let b = self.payload.get(off..off + 4)?;
        Some(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
}

/// A byte stream cut into frames: the preamble is searched for, a frame
/// whose CRC fails is counted and skipped, a length over `max_payload`
/// is treated as noise (the search resumes after its preamble).
#[derive(Debug, Default)]
pub struct Deframer {
    buf: Vec<u8>,
    /// Frames whose CRC did not match.
    pub crc_errors: u64,
    /// Bytes skipped looking for a preamble.
    pub skipped: u64,
}

impl Deframer {
    /// The largest payload accepted.
    pub const MAX_PAYLOAD: usize = 1024;

    /// Adds received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// The next whole frame, if one has arrived.
    pub fn next_frame(&mut self) -> Option<Frame> {
        loop {
            let start = self.buf.windows(3).position(|w| w == PREAMBLE);
            match start {
                None => {
                    // keep up to two bytes: a preamble may be arriving
                    let keep = self.buf.len().min(2);
                    let drop = self.buf.len() - keep;
                    self.skipped += drop as u64;
                    self.buf.drain(..drop);
                    return None;
                }
                Some(s) if s > 0 => {
                    self.skipped += s as u64;
                    self.buf.drain(..s);
                }
                Some(_) => {}
            }
            if self.buf.len() < 6 {
                return None;
            }
            let len = usize::from(u16::from_le_bytes([self.buf[4], self.buf[5]]));
            if len > Self::MAX_PAYLOAD {
                self.skipped += 1;
                self.buf.drain(..1);
                continue;
            }
            if self.buf.len() < 8 + len {
                return None;
            }
            let body = &self.buf[..6 + len];
            let crc = u16::from_le_bytes([self.buf[6 + len], self.buf[7 + len]]);
            if crc16(0xFFFF, body) != crc {
                self.crc_errors += 1;
                self.buf.drain(..1);
                continue;
            }
            let f = Frame {
                id: self.buf[3],
                payload: self.buf[6..6 + len].to_vec(),
            };
            self.buf.drain(..8 + len);
            return Some(f);
        }
    }
}

/// Opens a TCP connection to `addr` within `timeout`; errors say which
/// (no such host, refused, no answer within the timeout).
pub fn connect_tcp(addr: &str, timeout: Duration) -> Result<TcpStream, String> {
    let sock = addr
        .to_socket_addrs()
        .map_err(|x| x.to_string())?
        .next()
        .ok_or_else(|| "no address".to_string())?;
    TcpStream::connect_timeout(&sock, timeout).map_err(|x| match x.kind() {
        std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock => {
            format!("no answer within {} ms", timeout.as_millis())
        }
        _ => x.to_string(),
    })
}

/// What the gripper last reported.
#[derive(Debug, Clone, Default)]
pub struct GripperStream {
    /// The newest opening width (metres).
    pub width_m: Option<f64>,
    /// When it arrived.
    pub received: Option<Instant>,
    /// Width reports received.
    pub reports: u64,
    /// The final status of the last MOVE (None while one is pending).
    pub move_status: Option<u16>,
    /// Whether a MOVE is pending (sent, final status not yet back).
    pub move_pending: bool,
    /// Frames whose CRC failed.
    pub crc_errors: u64,
    /// The newest 16 replies with a status other than success or pending (id, status).
    pub errors: Vec<(u8, u16)>,
    /// Why the link ended, once it has.
    pub ended: Option<String>,
}

/// A connected WSG-50 streaming its width.
pub struct WsgClient {
    addr: String,
    writer: TcpStream,
    stream: Arc<Mutex<GripperStream>>,
    stop: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl WsgClient {
    /// Connects to `addr`, sets the force limit (N), and asks for the
    /// width every `period_ms` (auto-update).
    pub fn connect(
        addr: &str,
        timeout: Duration,
        force_n: f64,
        period_ms: u16,
    ) -> Result<Self, String> {
        let e = |w: String| format!("WSG-50 {addr}: {w}");
        let s = connect_tcp(addr, timeout).map_err(e)?;
        s.set_nodelay(true).map_err(|x| e(x.to_string()))?;
        s.set_write_timeout(Some(timeout))
            .map_err(|x| e(x.to_string()))?;
        let mut r = s.try_clone().map_err(|x| e(x.to_string()))?;
        r.set_read_timeout(Some(Duration::from_millis(50)))
            .map_err(|x| e(x.to_string()))?;
        let stream = Arc::new(Mutex::new(GripperStream::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let reader = {
            let (stream, stop) = (stream.clone(), stop.clone());
            std::thread::Builder::new()
                .name("wsg-reader".into())
                .spawn(move || {
                    let mut d = Deframer::default();
                    let mut chunk = [0u8; 1024];
                    while !stop.load(Ordering::SeqCst) {
                        match r.read(&mut chunk) {
                            Ok(0) => {
                                lock(&stream).ended =
                                    Some("the gripper closed the connection".into());
                                return;
                            }
                            Ok(n) => d.push(&chunk[..n]),
                            Err(x)
                                if matches!(
                                    x.kind(),
                                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                                ) =>
                            {
                                continue;
                            }
                            Err(x) => {
                                lock(&stream).ended = Some(x.to_string());
                                return;
                            }
                        }
                        while let Some(f) = d.next_frame() {
                            let mut g = lock(&stream);
                            let status = f.status();
                            match (f.id, status) {
                                (CMD_WIDTH, Some(E_SUCCESS)) => {
                                    if let Some(w) = f.f32_at(2) {
                                        g.width_m = Some(f64::from(w) / 1000.0);
                                        g.received = Some(Instant::now());
                                        g.reports += 1;
                                    }
                                }
                                (CMD_MOVE, Some(E_CMD_PENDING)) => g.move_pending = true,
                                (CMD_MOVE, Some(s)) => {
                                    g.move_pending = false;
                                    g.move_status = Some(s);
                                    if s != E_SUCCESS {
                                        g.errors.push((f.id, s));
                                    }
                                }
                                (id, Some(s)) if s != E_SUCCESS && s != E_CMD_PENDING => {
                                    g.errors.push((id, s));
                                }
                                _ => {}
                            }
                            g.crc_errors = d.crc_errors;
                            // the newest 16: the stream is copied every servo period
                            let n = g.errors.len();
                            if n > 16 {
                                g.errors.drain(..n - 16);
                            }
                        }
                    }
                })
                .map_err(|x| e(x.to_string()))?
        };
        let mut c = Self {
            addr: addr.into(),
            writer: s,
            stream,
            stop,
            reader: Some(reader),
        };
        c.write(&frame(CMD_SET_FORCE, &(force_n as f32).to_le_bytes()))?;
        let mut p = vec![0x01u8];
        p.extend_from_slice(&period_ms.to_le_bytes());
        c.write(&frame(CMD_WIDTH, &p))?;
        Ok(c)
    }

    fn write(&mut self, f: &[u8]) -> Result<(), String> {
        self.writer
            .write_all(f)
            .map_err(|x| format!("WSG-50 {}: {x}", self.addr))
    }

    /// A copy of what the gripper last reported.
    pub fn stream(&self) -> GripperStream {
        lock(&self.stream).clone()
    }

    /// Moves to `width_m` at `speed_m_s` (checked against the range first).
    pub fn move_to(&mut self, width_m: f64, speed_m_s: f64) -> Result<(), String> {
        let f = move_frame(width_m, speed_m_s).map_err(|w| format!("WSG-50 {}: {w}", self.addr))?;
        lock(&self.stream).move_pending = true;
        self.write(&f)
    }

    /// Stops the fingers where they are.
    pub fn stop(&mut self) -> Result<(), String> {
        self.write(&frame(CMD_STOP, &[]))
    }
}

fn lock(m: &Mutex<GripperStream>) -> std::sync::MutexGuard<'_, GripperStream> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Drop for WsgClient {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        let _ = self.writer.shutdown(Shutdown::Both);
        if let Some(h) = self.reader.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_crc_of_the_preamble_is_the_receivers_seed_and_a_frame_checks_to_zero() {
        assert_eq!(crc16(0xFFFF, &[0xAA, 0xAA, 0xAA]), 0x50F5);
        let f = move_frame(0.05, 0.1).unwrap();
        // the reference's worked example: 50 mm at 100 mm/s
        assert_eq!(
            &f[..15],
            &[
                0xAA, 0xAA, 0xAA, 0x21, 0x09, 0x00, 0x00, 0x00, 0x00, 0x48, 0x42, 0x00, 0x00, 0xC8,
                0x42
            ]
        );
        assert_eq!(crc16(0x50F5, &f[3..]), 0, "the receiver's check");
    }

    #[test]
    fn the_deframer_resyncs_over_noise_and_skips_a_bad_crc() {
        let mut d = Deframer::default();
        let good = frame(CMD_WIDTH, &[0, 0, 0, 0, 0x48, 0x42]);
        let mut bad = frame(CMD_MOVE, &[0, 0]);
        let n = bad.len();
        bad[n - 1] ^= 0xFF;
        d.push(&[0x01, 0xAA, 0x02]);
        d.push(&bad);
        d.push(&good[..5]);
        assert_eq!(d.next_frame(), None);
        d.push(&good[5..]);
        let f = d.next_frame().unwrap();
        assert_eq!(f.id, CMD_WIDTH);
        assert_eq!(f.f32_at(2), Some(50.0));
        assert_eq!(d.crc_errors, 1);
        assert_eq!(d.next_frame(), None);
    }

    #[test]
    fn limits_are_enforced_before_sending() {
        assert!(move_frame(0.111, 0.1).unwrap_err().contains("width"));
        assert!(move_frame(-0.001, 0.1).is_err());
        assert!(move_frame(0.05, 0.5).unwrap_err().contains("speed"));
        assert!(move_frame(0.05, f64::NAN).is_err());
        assert!(move_frame(0.11, 0.42).is_ok());
    }
}
