//! Universal Robots RTDE, protocol version 2, on TCP port 30004: the
//! package framing, the recipes and their wire types, and a client that
//! negotiates, sets up one output and any number of input recipes,
//! starts, and then reads the controller's stream continuously on its own
//! thread (the controller drops a client that does not read).
//!
//! Facts (from UR's RTDE guide and its two public clients, as gathered in
//! the project's reference notes): a package is `u16 size` (big-endian,
//! counting the 3 header bytes), `u8 type`, payload; every field is
//! big-endian; a data package carries its recipe id first. No maintained
//! Rust RTDE crate exists, so this is written here.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// 'V': protocol version request / reply.
pub const REQUEST_PROTOCOL_VERSION: u8 = b'V';
/// 'v': controller version.
pub const GET_URCONTROL_VERSION: u8 = b'v';
/// 'M': text message.
pub const TEXT_MESSAGE: u8 = b'M';
/// 'U': data package.
pub const DATA_PACKAGE: u8 = b'U';
/// 'O': output recipe setup.
pub const SETUP_OUTPUTS: u8 = b'O';
/// 'I': input recipe setup.
pub const SETUP_INPUTS: u8 = b'I';
/// 'S': start.
pub const START: u8 = b'S';
/// 'P': pause.
pub const PAUSE: u8 = b'P';
/// The largest package accepted (the controller's packages are at most
/// 2048 bytes; this leaves room and still refuses a garbage size).
pub const MAX_PACKAGE: usize = 4096;

/// Errors of the RTDE link.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RtdeError {
    /// The socket failed or closed.
    #[error("RTDE {addr}: {why}")]
    Io {
        /// The controller's address.
        addr: String,
        /// Why.
        why: String,
    },
    /// A package that does not parse (a wrong size, a truncated field,
    /// an unknown type where a reply was due).
    #[error("RTDE {addr}: malformed package: {why}")]
    Malformed {
        /// The controller's address.
        addr: String,
        /// What was wrong.
        why: String,
    },
    /// The controller refused (a protocol version, a field name not
    /// found, an input register another client holds).
    #[error("RTDE {addr}: refused: {why}")]
    Refused {
        /// The controller's address.
        addr: String,
        /// Why.
        why: String,
    },
}

/// An RTDE field type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldType {
    /// `BOOL`, 1 byte.
    Bool,
    /// `UINT8`.
    U8,
    /// `UINT32`.
    U32,
    /// `UINT64`.
    U64,
    /// `INT32`.
    I32,
    /// `DOUBLE`.
    Double,
    /// `VECTOR3D`, 3 doubles.
    Vector3d,
    /// `VECTOR6D`, 6 doubles.
    Vector6d,
    /// `VECTOR6INT32`.
    Vector6i32,
    /// `VECTOR6UINT32`.
    Vector6u32,
}

impl FieldType {
    /// The type's name on the wire.
    pub fn name(self) -> &'static str {
        match self {
            Self::Bool => "BOOL",
            Self::U8 => "UINT8",
            Self::U32 => "UINT32",
            Self::U64 => "UINT64",
            Self::I32 => "INT32",
            Self::Double => "DOUBLE",
            Self::Vector3d => "VECTOR3D",
            Self::Vector6d => "VECTOR6D",
            Self::Vector6i32 => "VECTOR6INT32",
            Self::Vector6u32 => "VECTOR6UINT32",
        }
    }

    /// The type of a wire name.
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "BOOL" => Self::Bool,
            "UINT8" => Self::U8,
            "UINT32" => Self::U32,
            "UINT64" => Self::U64,
            "INT32" => Self::I32,
            "DOUBLE" => Self::Double,
            "VECTOR3D" => Self::Vector3d,
            "VECTOR6D" => Self::Vector6d,
            "VECTOR6INT32" => Self::Vector6i32,
            "VECTOR6UINT32" => Self::Vector6u32,
            _ => return None,
        })
    }

    /// Bytes on the wire.
    pub fn size(self) -> usize {
        match self {
            Self::Bool | Self::U8 => 1,
            Self::U32 | Self::I32 => 4,
            Self::U64 | Self::Double => 8,
            Self::Vector3d => 24,
            Self::Vector6d => 48,
            Self::Vector6i32 | Self::Vector6u32 => 24,
        }
    }
}

/// One field's value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    /// `BOOL`.
    Bool(bool),
    /// `UINT8`.
    U8(u8),
    /// `UINT32`.
    U32(u32),
    /// `UINT64`.
    U64(u64),
    /// `INT32`.
    I32(i32),
    /// `DOUBLE`.
    Double(f64),
    /// `VECTOR3D`.
    Vector3d([f64; 3]),
    /// `VECTOR6D`.
    Vector6d([f64; 6]),
    /// `VECTOR6INT32`.
    Vector6i32([i32; 6]),
    /// `VECTOR6UINT32`.
    Vector6u32([u32; 6]),
}

impl Value {
    /// Its type.
    pub fn field_type(&self) -> FieldType {
        match self {
            Self::Bool(_) => FieldType::Bool,
            Self::U8(_) => FieldType::U8,
            Self::U32(_) => FieldType::U32,
            Self::U64(_) => FieldType::U64,
            Self::I32(_) => FieldType::I32,
            Self::Double(_) => FieldType::Double,
            Self::Vector3d(_) => FieldType::Vector3d,
            Self::Vector6d(_) => FieldType::Vector6d,
            Self::Vector6i32(_) => FieldType::Vector6i32,
            Self::Vector6u32(_) => FieldType::Vector6u32,
        }
    }

    fn write(&self, out: &mut Vec<u8>) {
        match *self {
            Self::Bool(b) => out.push(u8::from(b)),
            Self::U8(v) => out.push(v),
            Self::U32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::U64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::I32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Double(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Vector3d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Vector6d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Vector6i32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Vector6u32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
        }
    }

    fn read(t: FieldType, b: &[u8]) -> Self {
        let f = |i: usize| f64::from_be_bytes(b[8 * i..8 * i + 8].try_into().unwrap_or([0; 8]));
        let i4 = |i: usize| i32::from_be_bytes(b[4 * i..4 * i + 4].try_into().unwrap_or([0; 4]));
        let u4 = |i: usize| u32::from_be_bytes(b[4 * i..4 * i + 4].try_into().unwrap_or([0; 4]));
        match t {
            FieldType::Bool => Self::Bool(b[0] != 0),
            FieldType::U8 => Self::U8(b[0]),
            FieldType::U32 => Self::U32(u4(0)),
            FieldType::U64 => Self::U64(u64::from_be_bytes(b[..8].try_into().unwrap_or([0; 8]))),
            FieldType::I32 => Self::I32(i4(0)),
            FieldType::Double => Self::Double(f(0)),
            FieldType::Vector3d => Self::Vector3d([f(0), f(1), f(2)]),
            FieldType::Vector6d => Self::Vector6d(std::array::from_fn(f)),
            FieldType::Vector6i32 => Self::Vector6i32(std::array::from_fn(i4)),
            FieldType::Vector6u32 => Self::Vector6u32(std::array::from_fn(u4)),
        }
    }

    /// The value as a double (`DOUBLE`, and the integer types widened).
    pub fn as_f64(&self) -> Option<f64> {
        Some(match *self {
            Self::Double(v) => v,
            Self::I32(v) => f64::from(v),
            Self::U32(v) => f64::from(v),
            Self::U8(v) => f64::from(v),
            _ => return None,
        })
    }

    /// The value as an integer (`INT32`, `UINT32`, `UINT8`, `BOOL`).
    pub fn as_i64(&self) -> Option<i64> {
        Some(match *self {
            Self::I32(v) => i64::from(v),
            Self::U32(v) => i64::from(v),
            Self::U8(v) => i64::from(v),
            Self::Bool(v) => i64::from(v),
            _ => return None,
        })
    }

    /// The value as six doubles (`VECTOR6D`).
    pub fn as_vec6(&self) -> Option<[f64; 6]> {
        match *self {
            Self::Vector6d(v) => Some(v),
            _ => None,
        }
    }
}

/// A recipe: the id the controller gave it and its fields, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Recipe {
    /// The recipe id.
    pub id: u8,
    /// Field names.
    pub names: Vec<String>,
    /// Field types.
    pub types: Vec<FieldType>,
}

impl Recipe {
    /// Bytes of a data package's fields (without header and id).
    pub fn data_len(&self) -> usize {
        self.types.iter().map(|t| t.size()).sum()
    }

    /// The index of field `name`.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    /// A data package ('U', with the id) of `values`, which must match
    /// the recipe's types in order.
    pub fn encode(&self, values: &[Value]) -> Result<Vec<u8>, String> {
        if values.len() != self.types.len() {
            return Err(format!(
                "{} values for the {} fields of recipe {}",
                values.len(),
                self.types.len(),
                self.id
            ));
        }
        let mut p = Vec::with_capacity(1 + self.data_len());
        p.push(self.id);
        for (k, (v, t)) in values.iter().zip(&self.types).enumerate() {
            if v.field_type() != *t {
                return Err(format!(
                    "field {} ({}) is {}, given {}",
                    k,
                    self.names[k],
                    t.name(),
                    v.field_type().name()
                ));
            }
            v.write(&mut p);
        }
        Ok(package(DATA_PACKAGE, &p))
    }

    /// The values of a data package's payload (starting with the id).
    pub fn decode(&self, payload: &[u8]) -> Result<Vec<Value>, String> {
        let want = 1 + self.data_len();
        if payload.len() != want {
            return Err(format!(
                "data package of {} bytes for recipe {} of {want}",
                payload.len(),
                self.id
            ));
        }
        if payload[0] != self.id {
            return Err(format!("recipe id {}, expected {}", payload[0], self.id));
        }
        let mut off = 1;
        Ok(self
            .types
            .iter()
            .map(|&t| {
                let v = Value::read(t, &payload[off..off + t.size()]);
                off += t.size();
                v
            })
            .collect())
    }
}

/// A whole package: header (size counting itself, type) and payload.
pub fn package(kind: u8, payload: &[u8]) -> Vec<u8> {
    let size = (3 + payload.len()) as u16;
    let mut p = Vec::with_capacity(3 + payload.len());
    p.extend_from_slice(&size.to_be_bytes());
    p.push(kind);
    p.extend_from_slice(payload);
    p
}

/// Reads one package: `(type, payload)`. A size under 3 or over
/// [`MAX_PACKAGE`] is malformed (the stream cannot be resynchronised
/// after it; the caller drops the connection).
pub fn read_package(r: &mut impl Read) -> std::io::Result<Result<(u8, Vec<u8>), String>> {
    let mut h = [0u8; 3];
    r.read_exact(&mut h)?;
    let size = usize::from(u16::from_be_bytes([h[0], h[1]]));
    if !(3..=MAX_PACKAGE).contains(&size) {
        return Ok(Err(format!(
            "size field {size} (type {:?})",
            char::from(h[2])
        )));
    }
    let mut p = vec![0u8; size - 3];
    r.read_exact(&mut p)?;
    Ok(Ok((h[2], p)))
}

/// A text message ('M', protocol 2): message, source, level.
pub fn text_message(payload: &[u8]) -> Option<(String, String, u8)> {
    let n = usize::from(*payload.first()?);
    let msg = payload.get(1..1 + n)?;
    let m = usize::from(*payload.get(1 + n)?);
    let src = payload.get(2 + n..2 + n + m)?;
    let level = *payload.get(2 + n + m)?;
    Some((
        String::from_utf8_lossy(msg).into_owned(),
        String::from_utf8_lossy(src).into_owned(),
        level,
    ))
}

/// The controller's software version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ControllerVersion {
    /// Major (5 for PolyScope 5).
    pub major: u32,
    /// Minor.
    pub minor: u32,
    /// Bugfix.
    pub bugfix: u32,
    /// Build.
    pub build: u32,
}

/// The newest output package and what the reader thread saw.
#[derive(Debug, Clone, Default)]
pub struct Stream {
    /// The newest output values (recipe order).
    pub values: Option<Vec<Value>>,
    /// Output packages received.
    pub packages: u64,
    /// When the newest arrived.
    pub received: Option<Instant>,
    /// Packages that did not parse (skipped; a size error ends the stream).
    pub malformed: u64,
    /// The last malformed package, described.
    pub last_malformed: Option<String>,
    /// Text messages from the controller (newest last, at most 16).
    pub messages: Vec<String>,
    /// Why the stream ended, once it has.
    pub ended: Option<String>,
}

/// A connected, started RTDE client.
pub struct RtdeClient {
    addr: String,
    writer: TcpStream,
    /// The output recipe.
    pub output: Recipe,
    /// The input recipes, in setup order.
    pub inputs: Vec<Recipe>,
    /// The controller's version.
    pub version: ControllerVersion,
    stream: Arc<Mutex<Stream>>,
    stop: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
}

fn io(addr: &str, e: impl std::fmt::Display) -> RtdeError {
    RtdeError::Io {
        addr: addr.into(),
        why: e.to_string(),
    }
}

/// Reads replies until one of `kind` (text messages in between are logged).
fn reply(addr: &str, s: &mut TcpStream, kind: u8) -> Result<Vec<u8>, RtdeError> {
    loop {
        let (t, p) = read_package(s)
            .map_err(|e| {
                let e = match e.kind() {
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => {
                        "no reply in time".to_string()
                    }
                    _ => e.to_string(),
                };
                io(addr, format!("waiting for {:?}: {e}", char::from(kind)))
            })?
            .map_err(|why| RtdeError::Malformed {
                addr: addr.into(),
                why,
            })?;
        if t == kind {
            return Ok(p);
        }
        if t == TEXT_MESSAGE {
            if let Some((m, src, level)) = text_message(&p) {
                tracing::info!("RTDE {addr}: {src} (level {level}): {m}");
            }
            continue;
        }
        return Err(RtdeError::Malformed {
            addr: addr.into(),
            why: format!(
                "package type {:?} while waiting for {:?}",
                char::from(t),
                char::from(kind)
            ),
        });
    }
}

fn parse_types(addr: &str, names: &[&str], p: &[u8], what: &str) -> Result<Recipe, RtdeError> {
    let id = *p.first().ok_or_else(|| RtdeError::Malformed {
        addr: addr.into(),
        why: format!("empty {what} setup reply"),
    })?;
    let text = String::from_utf8_lossy(&p[1..]).into_owned();
    let types: Vec<&str> = text.split(',').collect();
    if types.len() != names.len() {
        return Err(RtdeError::Malformed {
            addr: addr.into(),
            why: format!(
                "{} types for {} {what} fields: {text}",
                types.len(),
                names.len()
            ),
        });
    }
    let mut out = Vec::with_capacity(types.len());
    for (n, t) in names.iter().zip(&types) {
        match FieldType::parse(t) {
            Some(t) => out.push(t),
            None => {
                return Err(RtdeError::Refused {
                    addr: addr.into(),
                    why: format!("{what} field {n}: {t}"),
                });
            }
        }
    }
    if id == 0 {
        return Err(RtdeError::Refused {
            addr: addr.into(),
            why: format!("{what} recipe refused: {text}"),
        });
    }
    Ok(Recipe {
        id,
        names: names.iter().map(|s| s.to_string()).collect(),
        types: out,
    })
}

impl RtdeClient {
    /// Connects to `addr` (`host:port`), negotiates protocol 2, reads the
    /// controller version, sets up `outputs` at `frequency_hz` and every
    /// input recipe of `inputs`, starts, and reads the stream from then
    /// on. Each step waits at most `timeout`.
    pub fn connect(
        addr: &str,
        timeout: Duration,
        frequency_hz: f64,
        outputs: &[&str],
        inputs: &[&[&str]],
    ) -> Result<Self, RtdeError> {
        let mut s = crate::drivers::wsg::connect_tcp(addr, timeout).map_err(|e| io(addr, e))?;
        s.set_nodelay(true).map_err(|e| io(addr, e))?;
        s.set_read_timeout(Some(timeout)).map_err(|e| io(addr, e))?;
        s.set_write_timeout(Some(timeout))
            .map_err(|e| io(addr, e))?;
        s.write_all(&package(REQUEST_PROTOCOL_VERSION, &2u16.to_be_bytes()))
            .map_err(|e| io(addr, e))?;
        let p = reply(addr, &mut s, REQUEST_PROTOCOL_VERSION)?;
        if p != [1] {
            return Err(RtdeError::Refused {
                addr: addr.into(),
                why: format!("protocol version 2 not accepted (reply {p:?})"),
            });
        }
        s.write_all(&package(GET_URCONTROL_VERSION, &[]))
            .map_err(|e| io(addr, e))?;
        let p = reply(addr, &mut s, GET_URCONTROL_VERSION)?;
        if p.len() != 16 {
            return Err(RtdeError::Malformed {
                addr: addr.into(),
                why: format!("controller version of {} bytes", p.len()),
            });
        }
        let w = |i: usize| u32::from_be_bytes([p[4 * i], p[4 * i + 1], p[4 * i + 2], p[4 * i + 3]]);
        let version = ControllerVersion {
            major: w(0),
            minor: w(1),
            bugfix: w(2),
            build: w(3),
        };
        let mut o = frequency_hz.to_be_bytes().to_vec();
        o.extend_from_slice(outputs.join(",").as_bytes());
        s.write_all(&package(SETUP_OUTPUTS, &o))
            .map_err(|e| io(addr, e))?;
        let output = parse_types(
            addr,
            outputs,
            &reply(addr, &mut s, SETUP_OUTPUTS)?,
            "output",
        )?;
        let mut recipes = Vec::with_capacity(inputs.len());
        for names in inputs {
            s.write_all(&package(SETUP_INPUTS, names.join(",").as_bytes()))
                .map_err(|e| io(addr, e))?;
            recipes.push(parse_types(
                addr,
                names,
                &reply(addr, &mut s, SETUP_INPUTS)?,
                "input",
            )?);
        }
        s.write_all(&package(START, &[])).map_err(|e| io(addr, e))?;
        if reply(addr, &mut s, START)? != [1] {
            return Err(RtdeError::Refused {
                addr: addr.into(),
                why: "start refused".into(),
            });
        }
        let stream = Arc::new(Mutex::new(Stream::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let r = s.try_clone().map_err(|e| io(addr, e))?;
        // the reader blocks; a short timeout lets it see `stop`
        r.set_read_timeout(Some(Duration::from_millis(50)))
            .map_err(|e| io(addr, e))?;
        let reader = {
            let (stream, stop, output, a) = (
                stream.clone(),
                stop.clone(),
                output.clone(),
                addr.to_string(),
            );
            std::thread::Builder::new()
                .name("rtde-reader".into())
                .spawn(move || read_loop(&a, r, &output, &stream, &stop))
                .map_err(|e| io(addr, e))?
        };
        Ok(Self {
            addr: addr.into(),
            writer: s,
            output,
            inputs: recipes,
            version,
            stream,
            stop,
            reader: Some(reader),
        })
    }

    /// What the reader has seen so far (a copy).
    pub fn stream(&self) -> Stream {
        self.stream
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Sends input recipe `k` (setup order) with `values`.
    pub fn send(&mut self, k: usize, values: &[Value]) -> Result<(), RtdeError> {
        let r = self.inputs.get(k).ok_or_else(|| RtdeError::Refused {
            addr: self.addr.clone(),
            why: format!("no input recipe {k}"),
        })?;
        let p = r.encode(values).map_err(|why| RtdeError::Refused {
            addr: self.addr.clone(),
            why,
        })?;
        self.writer.write_all(&p).map_err(|e| io(&self.addr, e))
    }

    /// The controller's address.
    pub fn addr(&self) -> &str {
        &self.addr
    }
}

impl Drop for RtdeClient {
    fn drop(&mut self) {
        let _ = self.writer.write_all(&package(PAUSE, &[]));
        self.stop.store(true, Ordering::SeqCst);
        let _ = self.writer.shutdown(Shutdown::Both);
        if let Some(h) = self.reader.take() {
            let _ = h.join();
        }
    }
}

fn read_loop(
    addr: &str,
    mut r: TcpStream,
    output: &Recipe,
    stream: &Mutex<Stream>,
    stop: &AtomicBool,
) {
    let end = |why: String| {
        let mut s = stream.lock().unwrap_or_else(|p| p.into_inner());
        if s.ended.is_none() {
            s.ended = Some(why);
        }
    };
    // bytes of a package in progress survive a read timeout
    let mut buf: Vec<u8> = Vec::with_capacity(2 * MAX_PACKAGE);
    let mut chunk = [0u8; 8192];
    while !stop.load(Ordering::SeqCst) {
        match r.read(&mut chunk) {
            Ok(0) => {
                end("the controller closed the connection".into());
                return;
            }
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(e) => {
                end(format!("RTDE {addr}: {e}"));
                return;
            }
        }
        let now = Instant::now();
        let mut off = 0;
        while buf.len() - off >= 3 {
            let size = usize::from(u16::from_be_bytes([buf[off], buf[off + 1]]));
            if !(3..=MAX_PACKAGE).contains(&size) {
                end(format!(
                    "RTDE {addr}: malformed package: size field {size}; the stream cannot be followed"
                ));
                return;
            }
            if buf.len() - off < size {
                break;
            }
            let kind = buf[off + 2];
            let payload = &buf[off + 3..off + size];
            let mut s = stream.lock().unwrap_or_else(|p| p.into_inner());
            match kind {
                DATA_PACKAGE => match output.decode(payload) {
                    Ok(v) => {
                        s.values = Some(v);
                        s.packages += 1;
                        s.received = Some(now);
                    }
                    Err(why) => {
                        s.malformed += 1;
                        s.last_malformed = Some(why);
                    }
                },
                TEXT_MESSAGE => {
                    if let Some((m, src, level)) = text_message(payload) {
                        tracing::warn!("RTDE {addr}: {src} (level {level}): {m}");
                        s.messages.push(format!("{src}: {m}"));
                        if s.messages.len() > 16 {
                            s.messages.remove(0);
                        }
                    } else {
                        s.malformed += 1;
                        s.last_malformed = Some("text message".into());
                    }
                }
                // replies to pause, and anything else: not for the stream
                _ => {
                    if !matches!(kind, PAUSE | START) {
                        s.malformed += 1;
                        s.last_malformed = Some(format!("package type {kind}"));
                    }
                }
            }
            drop(s);
            off += size;
        }
        buf.drain(..off);
    }
}
