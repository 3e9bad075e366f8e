//! The docking-point service's protocol, independent of its transport: the
//! site file (`configs/site/*.toml`: which task, model and deploy config
//! runs at which docking point), the key expressions under
//! `PREFIX/ROBOT/`, the JSON messages in and out (each with a `version`
//! field), and the ROS 2 encoding of a `std_msgs/msg/String` that a ROS 2
//! node sends through zenoh-bridge-ros2dds or rmw_zenoh.
//!
//! `r2rgen serve` (cargo feature `zenoh`) carries these messages over
//! zenoh; the protocol table is in the README. Every request is answered:
//! a malformed or unknown request gets an error [`Ack`], never a crash.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The protocol version every message carries (`"version": 1`).
pub const PROTOCOL_VERSION: u32 = 1;

/// A site file that cannot be used; names the file and the field.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {field}: {why}")]
pub struct SiteError {
    /// The file (`<built-in site>` for the default).
    pub path: PathBuf,
    /// The field (`toml` for a syntax or schema error, which names its own).
    pub field: String,
    /// Why.
    pub why: String,
}

/// A request that cannot be served: what the [`Ack`] says.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    /// Not JSON (or not UTF-8, or a broken CDR string), or not the schema.
    #[error("malformed payload: {0}")]
    Malformed(String),
    /// A `version` this build does not speak.
    #[error("version {0}: this service speaks version 1")]
    Version(u32),
    /// A field with a value outside what it accepts (names the field).
    #[error("{field}: {why}")]
    Field {
        /// The field.
        field: &'static str,
        /// Why.
        why: String,
    },
}

/// How the service's zenoh session joins the network.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSection {
    /// `peer` (default), `client` (through a router) or `router`.
    #[serde(default = "default_mode")]
    pub mode: String,
    /// Endpoints the session listens on (`tcp/HOST:PORT`); default
    /// `tcp/127.0.0.1:7447` (loopback: other machines must be let in by
    /// naming an address) in peer and router mode, none in client mode.
    #[serde(default)]
    pub listen: Option<Vec<String>>,
    /// Endpoints it connects to (a router, zenoh-bridge-ros2dds, another
    /// peer): `tcp/HOST:PORT`.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Multicast scouting (224.0.0.224:7446); off by default, so that only
    /// the endpoints given are reached.
    #[serde(default)]
    pub multicast_scouting: bool,
}

fn default_mode() -> String {
    "peer".into()
}

impl Default for ZenohSection {
    fn default() -> Self {
        Self {
            mode: default_mode(),
            listen: None,
            connect: Vec::new(),
            multicast_scouting: false,
        }
    }
}

/// One docking point of a site.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DockPoint {
    /// The point's id in dock requests (`[A-Za-z0-9_-]`, 1 to 64 characters).
    pub id: String,
    /// The task: a built-in name or a task TOML (relative to the site file).
    pub task: String,
    /// `expert` (sim only) or an iDP3 model directory (relative to the site
    /// file); default: the deploy config's.
    #[serde(default)]
    pub policy: Option<String>,
    /// A deploy config (relative to the site file); default: the built-in one.
    #[serde(default)]
    pub deploy: Option<PathBuf>,
    /// The docking pose navigation is asked to reach, in the map frame:
    /// `[x, y, yaw]` (metres, radians). Without it the reached pose is
    /// not checked.
    #[serde(default)]
    pub map_from_dock: Option<[f64; 3]>,
    /// How far the reached base may lie from `map_from_dock`, in the dock's
    /// frame: `[|x|, |y|, |yaw|]` (metres, radians); default: the task's
    /// generation spread of the base (what the policy was trained on).
    #[serde(default)]
    pub tolerance: Option<[f64; 3]>,
}

/// A site: one robot, its docking points, how it is reached.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SiteConfig {
    /// The site file's version: 1.
    pub version: u32,
    /// The robot's name in the keys (`PREFIX/ROBOT/...`).
    #[serde(default = "default_robot")]
    pub robot: String,
    /// The key prefix (one or more `/`-separated chunks).
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// The backend every point runs on: `sim`, `ur5e`, `piper`, `dual_piper`.
    #[serde(default = "default_backend")]
    pub backend: String,
    /// A driver backend against the built-in fakes (as `deploy --fake`).
    #[serde(default)]
    pub fake: bool,
    /// The clock of every point's episodes, replacing its deploy config's:
    /// `virtual` or `wall`. Unset: a point with its own deploy config keeps
    /// that config's clock; one without runs on the wall clock on a driver
    /// backend (fakes included: a controller talks in real time) and on the
    /// built-in config's virtual clock in the sim.
    #[serde(default)]
    pub clock: Option<crate::runtime::config::ClockKind>,
    /// The directories a generation request may read its bundle from and
    /// write its dataset into (relative to the site file); none (the
    /// default): generation requests are refused.
    #[serde(default)]
    pub generate_dirs: Vec<PathBuf>,
    /// Where each request's deployment log goes (`REQUEST_ID.mcap`),
    /// relative to the site file; none when unset.
    #[serde(default)]
    pub log_dir: Option<PathBuf>,
    /// Status messages per second (0.5 to 50).
    #[serde(default = "default_status_hz")]
    pub status_hz: f64,
    /// Preview clouds per second on `…/preview` while an episode runs (the
    /// policy's points; 0 turns it off, at most 5: the policy rate).
    #[serde(default = "default_preview_hz")]
    pub preview_hz: f64,
    /// The zenoh session.
    #[serde(default)]
    pub zenoh: ZenohSection,
    /// The docking points.
    #[serde(default, rename = "point")]
    pub points: Vec<DockPoint>,
}

fn default_robot() -> String {
    "robot1".into()
}
fn default_prefix() -> String {
    "r2rgen".into()
}
fn default_backend() -> String {
    "sim".into()
}
fn default_status_hz() -> f64 {
    4.0
}
fn default_preview_hz() -> f64 {
    1.0
}

impl SiteConfig {
    /// `path` of a generation request (`what`: `bundle`, `out`), checked
    /// against [`Self::generate_dirs`]: no `..`, and inside one of them
    /// once made absolute (against the service's working directory) and
    /// its deepest existing ancestor resolved (a symlink out is outside).
    /// The error is the ack's reason.
    pub fn confine(&self, what: &str, path: &Path) -> Result<PathBuf, String> {
        if self.generate_dirs.is_empty() {
            return Err("generation requests are off: the site names no generate_dirs".into());
        }
        if path
            .components()
            .any(|c| matches!(c, std::path::Component::ParentDir))
        {
            return Err(format!("{what} {}: `..` is not allowed", path.display()));
        }
        let abs = if path.is_absolute() {
            path.to_path_buf()
        } else {
            std::env::current_dir()
                .map_err(|e| format!("{what}: the working directory: {e}"))?
                .join(path)
        };
        // the deepest ancestor that exists, resolved, and the rest below it
        let mut base = abs.as_path();
        let real = loop {
            if let Ok(r) = std::fs::canonicalize(base) {
                break r.join(abs.strip_prefix(base).unwrap_or(Path::new("")));
            }
            match base.parent() {
                Some(p) => base = p,
                None => return Err(format!("{what} {}: no such place", path.display())),
            }
        };
        let inside = self.generate_dirs.iter().any(|d| {
            std::fs::canonicalize(d).is_ok_and(|root| real.starts_with(&root) && real != root)
        });
        if inside {
            Ok(abs)
        } else {
            Err(format!(
                "{what} {} is outside the site's generate_dirs ({})",
                path.display(),
                self.generate_dirs
                    .iter()
                    .map(|d| d.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        }
    }
}

/// The built-in site (`configs/site/lab.toml`).
pub const BUILTIN_SITE: &str = include_str!("../../configs/site/lab.toml");

/// True when `s` is a request or point id: 1 to 64 of `[A-Za-z0-9_-]`
/// (it names a log file and appears in keys).
pub fn is_id(s: &str) -> bool {
    (1..=64).contains(&s.len())
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// Why `s` is not a key expression of literal chunks (no wildcards, no
/// empty chunk, no leading or trailing `/`), if it is not.
fn key_chunks_error(s: &str) -> Option<String> {
    if s.is_empty() {
        return Some("empty".into());
    }
    for chunk in s.split('/') {
        if chunk.is_empty() {
            return Some(format!(
                "{s}: an empty chunk (a leading, trailing or double /)"
            ));
        }
        if chunk.contains(['*', '$', '#', '?']) {
            return Some(format!(
                "{s}: `{chunk}` has a zenoh wildcard or reserved character (* $ # ?)"
            ));
        }
    }
    None
}

/// Largest docking tolerance in x and y (metres): a base a metre off is not docked.
pub const MAX_TOLERANCE_M: f64 = 1.0;
/// Largest docking tolerance in yaw (radians): 90°.
pub const MAX_TOLERANCE_RAD: f64 = std::f64::consts::FRAC_PI_2;
/// Largest docking-point coordinate (metres): a 10 km map.
pub const MAX_MAP_M: f64 = 10_000.0;

impl SiteConfig {
    /// Reads and checks the site file at `path`.
    pub fn load(path: &Path) -> Result<Self, SiteError> {
        let text = crate::fsutil::read_text(path).map_err(|e| SiteError {
            path: path.into(),
            field: "file".into(),
            why: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// Parses and checks `text` (read from `path`, for errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, SiteError> {
        let c: Self = toml::from_str(text).map_err(|e| SiteError {
            path: path.into(),
            field: "toml".into(),
            why: e.to_string().trim_end().replace('\n', " "),
        })?;
        c.check(path)?;
        Ok(c)
    }

    fn check(&self, path: &Path) -> Result<(), SiteError> {
        let at = |field: String, why: String| SiteError {
            path: path.into(),
            field,
            why,
        };
        if self.version != 1 {
            return Err(at(
                "version".into(),
                format!("{}: this build reads version 1", self.version),
            ));
        }
        if let Some(why) = key_chunks_error(&self.prefix) {
            return Err(at("prefix".into(), why));
        }
        if !is_id(&self.robot) {
            return Err(at(
                "robot".into(),
                format!("{:?}: 1 to 64 of A-Z a-z 0-9 _ -", self.robot),
            ));
        }
        if !["sim", "ur5e", "piper", "dual_piper"].contains(&self.backend.as_str()) {
            return Err(at(
                "backend".into(),
                format!("{}: expected sim, ur5e, piper or dual_piper", self.backend),
            ));
        }
        if !(self.status_hz.is_finite() && (0.5..=50.0).contains(&self.status_hz)) {
            return Err(at(
                "status_hz".into(),
                format!("{}: need 0.5 to 50", self.status_hz),
            ));
        }
        if !(self.preview_hz.is_finite() && (0.0..=5.0).contains(&self.preview_hz)) {
            return Err(at(
                "preview_hz".into(),
                format!("{}: need 0 (off) to 5", self.preview_hz),
            ));
        }
        let z = &self.zenoh;
        if !["peer", "client", "router"].contains(&z.mode.as_str()) {
            return Err(at(
                "zenoh.mode".into(),
                format!("{}: expected peer, client or router", z.mode),
            ));
        }
        if z.mode == "client" && z.connect.is_empty() {
            return Err(at(
                "zenoh.connect".into(),
                "client mode needs a router to connect to (tcp/HOST:PORT)".into(),
            ));
        }
        for (field, eps) in [
            ("zenoh.listen", z.listen.clone().unwrap_or_default()),
            ("zenoh.connect", z.connect.clone()),
        ] {
            for e in eps {
                let ok = e
                    .strip_prefix("tcp/")
                    .and_then(|hp| hp.rsplit_once(':'))
                    .is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok());
                if !ok {
                    return Err(at(
                        field.into(),
                        format!(
                            "{e}: expected tcp/HOST:PORT (this build carries zenoh's TCP transport only)"
                        ),
                    ));
                }
            }
        }
        if self.points.is_empty() {
            return Err(at(
                "point".into(),
                "no docking point: add a [[point]] with id and task".into(),
            ));
        }
        for (i, p) in self.points.iter().enumerate() {
            let f = |name: &str| format!("point[{i}].{name}");
            if !is_id(&p.id) {
                return Err(at(
                    f("id"),
                    format!("{:?}: 1 to 64 of A-Z a-z 0-9 _ -", p.id),
                ));
            }
            if self.points[..i].iter().any(|q| q.id == p.id) {
                return Err(at(f("id"), format!("{}: given twice", p.id)));
            }
            if p.task.is_empty() {
                return Err(at(f("task"), "empty".into()));
            }
            if let Some(d) = p.map_from_dock
                && d.iter().any(|v| !v.is_finite())
            {
                return Err(at(f("map_from_dock"), format!("{d:?}: not finite")));
            }
            if let Some(d) = p.map_from_dock
                && (d[0].abs() > MAX_MAP_M
                    || d[1].abs() > MAX_MAP_M
                    || d[2].abs() > std::f64::consts::TAU)
            {
                return Err(at(
                    f("map_from_dock"),
                    format!("{d:?}: x, y within ±{MAX_MAP_M} m, yaw within ±2π"),
                ));
            }
            if let Some(t) = p.tolerance {
                if p.map_from_dock.is_none() {
                    return Err(at(
                        f("tolerance"),
                        "given without map_from_dock (the pose it is measured from)".into(),
                    ));
                }
                if t.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
                    return Err(at(f("tolerance"), format!("{t:?}: need finite values ≥ 0")));
                }
                // a base that may stop a metre off (or turned 90°) is not
                // docked: no policy is trained for that spread
                if t[0] > MAX_TOLERANCE_M || t[1] > MAX_TOLERANCE_M || t[2] > MAX_TOLERANCE_RAD {
                    return Err(at(
                        f("tolerance"),
                        format!(
                            "{t:?}: at most [{MAX_TOLERANCE_M}, {MAX_TOLERANCE_M}, {MAX_TOLERANCE_RAD:.4}] (m, m, rad)"
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The point with id `id`.
    pub fn point(&self, id: &str) -> Option<&DockPoint> {
        self.points.iter().find(|p| p.id == id)
    }

    /// The service's keys.
    pub fn keys(&self) -> Keys {
        Keys::new(&self.prefix, &self.robot)
    }

    /// `p` resolved against the directory of the site file `site`
    /// (absolute paths and the built-in site's paths stay as they are).
    pub fn resolve(site: Option<&Path>, p: &Path) -> PathBuf {
        // joining an absolute path gives that path
        match site.and_then(Path::parent) {
            Some(dir) => dir.join(p),
            None => p.to_path_buf(),
        }
    }

    /// A task or policy value resolved like [`Self::resolve`] when it names
    /// a file (a `.toml` task, a model directory), kept when it is a name.
    pub fn resolve_name(site: Option<&Path>, v: &str, names: &[&str]) -> String {
        if names.contains(&v) || !(v.ends_with(".toml") || v.contains('/')) {
            return v.to_string();
        }
        Self::resolve(site, Path::new(v)).display().to_string()
    }
}

/// The service's key expressions, all under `PREFIX/ROBOT/`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Keys {
    /// `…/dock`: dock events in (put, or get for the ack as the reply).
    pub dock: String,
    /// `…/stop`: stop the running episode (put, any payload).
    pub stop: String,
    /// `…/estop`: emergency stop (put, any payload); latched until `reset`.
    pub estop: String,
    /// `…/reset`: clears a latched emergency stop (put).
    pub reset: String,
    /// `…/generate`: generation requests in (put, or get).
    pub generate: String,
    /// `…/status`: the service's state, a few times a second (out).
    pub status: String,
    /// `…/preview`: the policy's cloud at a low rate while an episode
    /// runs (out; little-endian f32 x y z per point, camera frame, metres;
    /// a JSON attachment says which).
    pub preview: String,
    /// `…/ack`: every request's acceptance or refusal (out).
    pub ack: String,
    /// `…/result`: every accepted request's result (out).
    pub result: String,
    /// `…/health`: queryable: state, site, points and their models.
    pub health: String,
    /// `…/alive`: the liveliness token while the service runs.
    pub alive: String,
}

impl Keys {
    /// The keys under `prefix/robot`.
    pub fn new(prefix: &str, robot: &str) -> Self {
        let k = |s: &str| format!("{prefix}/{robot}/{s}");
        Self {
            dock: k("dock"),
            stop: k("stop"),
            estop: k("estop"),
            reset: k("reset"),
            generate: k("generate"),
            status: k("status"),
            preview: k("preview"),
            ack: k("ack"),
            result: k("result"),
            health: k("health"),
            alive: k("alive"),
        }
    }
}

/// A dock event: navigation reached point `point`; run its task.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DockRequest {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// The caller's id for this request (`[A-Za-z0-9_-]`, 1 to 64): in the
    /// ack, the status, the result and the log's file name.
    pub request_id: String,
    /// The docking point's id in the site.
    pub point: String,
    /// The base pose navigation reached, in the map frame: `[x, y, yaw]`
    /// (metres, radians). Checked against the point's `map_from_dock`
    /// and tolerance; in the sim the base is placed there.
    #[serde(default)]
    pub map_from_base: Option<[f64; 3]>,
    /// The sim's layout and noise seed (default 0; ignored on hardware).
    #[serde(default)]
    pub seed: Option<u64>,
}

/// A stop or emergency stop: any payload is obeyed (a stop is never
/// refused for its payload); a JSON one may give a reason.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
pub struct StopMessage {
    /// Who asked and why.
    #[serde(default)]
    pub reason: Option<String>,
}

/// A generation request: run `r2rgen generate` on the robot computer.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GenerateRequest {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// As [`DockRequest::request_id`].
    pub request_id: String,
    /// The source bundle (a directory on the robot computer).
    pub bundle: PathBuf,
    /// The dataset to write (a `.zarr` path on the robot computer; refused
    /// when it exists).
    pub out: PathBuf,
    /// Layouts to sample (default 10).
    #[serde(default)]
    pub layouts: Option<usize>,
    /// The seed (default 0).
    #[serde(default)]
    pub seed: Option<u64>,
}

/// The answer to every request: accepted, or why not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Ack {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// The request's id, when it could be read.
    pub request_id: Option<String>,
    /// `dock`, `generate`, `reset` (or `unknown` for a payload not read).
    pub request: String,
    /// Whether it runs.
    pub accepted: bool,
    /// Why not (`None` when accepted).
    pub reason: Option<String>,
}

/// The result of an accepted request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResultMessage {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// The request's id.
    pub request_id: String,
    /// `dock` or `generate`.
    pub request: String,
    /// The docking point (dock requests).
    pub point: Option<String>,
    /// `success` (the sim's success predicate held, or generation wrote its
    /// dataset), `failed` (it did not), `ended` (on hardware: the episode
    /// ran to its end; success is the person's to judge), `stopped` (a
    /// stop or emergency stop), `faulted` (a fault, a driver error), or
    /// `error` (the episode or generation could not start).
    pub outcome: String,
    /// The loop's last transition's reason, or the error.
    pub reason: String,
    /// Seconds from the request to the result.
    pub duration_s: f64,
    /// Ticks run.
    pub ticks: usize,
    /// Milliseconds from the request's arrival to the first servo command
    /// (dock requests that commanded the arm: the loop holding the pose).
    pub request_to_first_command_ms: Option<f64>,
    /// Milliseconds from the request's arrival to the first servo command
    /// taken from the policy's first chunk (the arm moving as the policy says).
    pub request_to_first_policy_command_ms: Option<f64>,
    /// The deployment log or the dataset written.
    pub path: Option<PathBuf>,
}

/// The service's state, published on `…/status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// Increases by one per message.
    pub seq: u64,
    /// The robot's name.
    pub robot: String,
    /// `idle`, `running` (an episode), `generating`, `estopped` (latched).
    pub state: String,
    /// The running request's id.
    pub request_id: Option<String>,
    /// The running episode's point.
    pub point: Option<String>,
    /// The deploy loop's state (`running`, `holding`, `stopped`, ...).
    pub loop_state: Option<String>,
    /// Ticks run in the episode, and its longest.
    pub tick: usize,
    /// The episode's longest (ticks).
    pub max_ticks: usize,
    /// Servo commands sent in the episode.
    pub commands: usize,
    /// Seconds since the running request arrived.
    pub elapsed_s: f64,
    /// Milliseconds from the running request's arrival to its first servo command.
    pub request_to_first_command_ms: Option<f64>,
    /// Milliseconds from the running request's arrival to the first servo
    /// command from the policy's first chunk.
    pub request_to_first_policy_command_ms: Option<f64>,
    /// Seconds since the service started.
    pub uptime_s: f64,
    /// Generation: demos done and the total (known after the first batch).
    pub demos: Option<[usize; 2]>,
}

/// Reads a payload's text: UTF-8 JSON as sent by a zenoh client, or the
/// CDR encoding of a ROS 2 `std_msgs/msg/String` carrying it (what
/// zenoh-bridge-ros2dds and rmw_zenoh put on the wire): a 4-byte
/// encapsulation header (`00 01 00 00` little-endian CDR, `00 00 00 00`
/// big-endian), then the string (a `uint32` length counting the NUL, the
/// bytes, the NUL), decoded with the `cdr-encoding` crate.
pub fn payload_text(bytes: &[u8]) -> Result<String, RequestError> {
    #[derive(Deserialize)]
    struct RosString {
        data: String,
    }
    let bad = |why: String| RequestError::Malformed(why);
    match bytes {
        [0, kind @ (0 | 1), _, _, body @ ..] => {
            let (s, _) = if *kind == 1 {
                cdr_encoding::from_bytes::<RosString, byteorder::LittleEndian>(body)
            } else {
                cdr_encoding::from_bytes::<RosString, byteorder::BigEndian>(body)
            }
            .map_err(|e| {
                bad(format!(
                    "a CDR std_msgs/msg/String that does not decode: {e}"
                ))
            })?;
            // the crate takes the declared length less one as the string
            // and does not look at the NUL: a length that overshoots the
            // string's end shows here
            if body.get(4 + s.data.len()) != Some(&0) {
                return Err(bad(
                    "a CDR std_msgs/msg/String whose length does not end at its NUL".into(),
                ));
            }
            Ok(s.data)
        }
        _ => String::from_utf8(bytes.to_vec()).map_err(|e| {
            bad(format!(
                "not UTF-8 at byte {}",
                e.utf8_error().valid_up_to()
            ))
        }),
    }
}

/// `text` as the CDR encoding (little-endian, with its encapsulation
/// header) of a ROS 2 `std_msgs/msg/String`.
pub fn ros_string(text: &str) -> Vec<u8> {
    #[derive(Serialize)]
    struct RosString<'a> {
        data: &'a str,
    }
    let mut out = vec![0u8, 1, 0, 0];
    // serialising a &str into a Vec cannot fail; an empty body is the
    // fallback that keeps this function total
    out.extend(
        cdr_encoding::to_vec::<_, byteorder::LittleEndian>(&RosString { data: text })
            .unwrap_or_default(),
    );
    out
}

/// The request id and version of a payload that failed to parse, as far
/// as they can be read (for the error's ack).
pub fn best_request_id(text: &str) -> Option<String> {
    let v: serde_json::Value = serde_json::from_str(text).ok()?;
    let id = v.get("request_id")?.as_str()?;
    is_id(id).then(|| id.to_string())
}

fn check_version_and_id(version: u32, id: &str) -> Result<(), RequestError> {
    if version != PROTOCOL_VERSION {
        return Err(RequestError::Version(version));
    }
    if !is_id(id) {
        return Err(RequestError::Field {
            field: "request_id",
            why: format!("{id:?}: 1 to 64 of A-Z a-z 0-9 _ -"),
        });
    }
    Ok(())
}

/// Parses JSON `text` as `T`, checking the version first (a newer
/// client's message is named as such, not as a schema error).
fn parse_versioned<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, RequestError> {
    let v: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| RequestError::Malformed(format!("not JSON: {e}")))?;
    match v.get("version") {
        None => {
            return Err(RequestError::Field {
                field: "version",
                why: "missing (this service speaks version 1)".into(),
            });
        }
        Some(n) => match n.as_u64() {
            Some(1) => {}
            Some(n) => return Err(RequestError::Version(u32::try_from(n).unwrap_or(u32::MAX))),
            None => {
                return Err(RequestError::Field {
                    field: "version",
                    why: format!("{n}: expected the number 1"),
                });
            }
        },
    }
    serde_json::from_value(v).map_err(|e| RequestError::Malformed(e.to_string()))
}

impl DockRequest {
    /// Parses a dock event's payload (JSON, or a ROS 2 string carrying it).
    pub fn parse(bytes: &[u8]) -> Result<Self, RequestError> {
        let r: Self = parse_versioned(&payload_text(bytes)?)?;
        check_version_and_id(r.version, &r.request_id)?;
        if let Some(p) = r.map_from_base
            && p.iter().any(|v| !v.is_finite())
        {
            return Err(RequestError::Field {
                field: "map_from_base",
                why: format!("{p:?}: not finite"),
            });
        }
        Ok(r)
    }
}

impl GenerateRequest {
    /// Parses a generation request's payload.
    pub fn parse(bytes: &[u8]) -> Result<Self, RequestError> {
        let r: Self = parse_versioned(&payload_text(bytes)?)?;
        check_version_and_id(r.version, &r.request_id)?;
        if let Some(n) = r.layouts
            && !(1..=10_000).contains(&n)
        {
            return Err(RequestError::Field {
                field: "layouts",
                why: format!("{n}: need 1 to 10000"),
            });
        }
        Ok(r)
    }
}

impl StopMessage {
    /// Reads a stop's payload; whatever it is, the stop is obeyed (an
    /// unreadable payload gives no reason).
    pub fn parse(bytes: &[u8]) -> Self {
        payload_text(bytes)
            .ok()
            .and_then(|t| serde_json::from_str::<Self>(&t).ok())
            .unwrap_or_default()
    }
}

/// The base's pose in the dock's frame, `dock_from_base = map_from_dock⁻¹ ·
/// map_from_base`, for planar poses `[x, y, yaw]` (metres, radians; the
/// yaw wrapped to (−π, π]).
pub fn dock_from_base(map_from_dock: [f64; 3], map_from_base: [f64; 3]) -> [f64; 3] {
    let [dx, dy, dyaw] = map_from_dock;
    let (s, c) = dyaw.sin_cos();
    let (ex, ey) = (map_from_base[0] - dx, map_from_base[1] - dy);
    let mut yaw = map_from_base[2] - dyaw;
    yaw = yaw.sin().atan2(yaw.cos());
    [c * ex + s * ey, -s * ex + c * ey, yaw]
}

/// Why `dock_from_base` lies outside `tolerance` (`[|x|, |y|, |yaw|]`),
/// if it does.
pub fn outside_tolerance(dock_from_base: [f64; 3], tolerance: [f64; 3]) -> Option<String> {
    let names = ["x", "y", "yaw"];
    let units = ["m", "m", "rad"];
    (0..3).find_map(|k| {
        (dock_from_base[k].abs() > tolerance[k]).then(|| {
            format!(
                "the base is {:+.3} {} off the docking point in {} (tolerance ±{:.3} {}: what the policy was trained for)",
                dock_from_base[k], units[k], names[k], tolerance[k], units[k]
            )
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn site(extra: &str) -> Result<SiteConfig, SiteError> {
        SiteConfig::parse(
            &format!("version = 1\n{extra}\n[[point]]\nid = \"a\"\ntask = \"place_bottle\"\n"),
            Path::new("site.toml"),
        )
    }

    #[test]
    fn the_builtin_site_parses() {
        let s = SiteConfig::parse(BUILTIN_SITE, Path::new("lab.toml")).unwrap();
        assert!(!s.points.is_empty());
        assert_eq!(s.keys().dock, format!("{}/{}/dock", s.prefix, s.robot));
    }

    #[test]
    fn a_minimal_site_takes_the_documented_defaults() {
        let s = site("").unwrap();
        assert_eq!((s.robot.as_str(), s.prefix.as_str()), ("robot1", "r2rgen"));
        assert_eq!(s.keys().dock, "r2rgen/robot1/dock");
        assert_eq!(s.backend, "sim");
        assert!(!s.fake && s.log_dir.is_none());
        assert_eq!((s.status_hz, s.preview_hz), (4.0, 1.0));
        assert_eq!(s.zenoh, ZenohSection::default());
        assert_eq!(s.zenoh.mode, "peer");
        assert!(!s.zenoh.multicast_scouting && s.zenoh.listen.is_none());
        let p = &s.points[0];
        assert_eq!(s.point("a"), Some(p));
        assert_eq!(s.point("b"), None);
        assert!(p.policy.is_none() && p.deploy.is_none());
        assert!(p.map_from_dock.is_none() && p.tolerance.is_none());
    }

    #[test]
    fn site_errors_name_the_field() {
        let field = |extra: &str| site(extra).unwrap_err().field;
        assert_eq!(field("prefix = \"a/*/b\""), "prefix");
        assert_eq!(field("prefix = \"a//b\""), "prefix");
        assert_eq!(field("prefix = \"/a\""), "prefix");
        assert_eq!(field("robot = \"r 1\""), "robot");
        assert_eq!(field("backend = \"gazebo\""), "backend");
        assert_eq!(field("status_hz = 0.1"), "status_hz");
        assert_eq!(field("status_hz = 51.0"), "status_hz");
        assert_eq!(field("preview_hz = -1.0"), "preview_hz");
        assert_eq!(field("preview_hz = 5.5"), "preview_hz");
        assert!(site("preview_hz = 0.0").is_ok() && site("preview_hz = 5.0").is_ok());
        assert_eq!(field("[zenoh]\nmode = \"p2p\""), "zenoh.mode");
        assert_eq!(field("[zenoh]\nmode = \"client\""), "zenoh.connect");
        assert_eq!(
            field("[zenoh]\nlisten = [\"udp/0.0.0.0:7447\"]"),
            "zenoh.listen"
        );
        assert_eq!(field("[zenoh]\nconnect = [\"tcp/host\"]"), "zenoh.connect");
        assert_eq!(field("[zenoh]\nconnect = [\"tcp/:7447\"]"), "zenoh.connect");
        assert_eq!(field("colour = 1"), "toml");
        // the boundaries are accepted
        assert!(site("status_hz = 0.5").is_ok());
        assert!(site("status_hz = 50.0").is_ok());
        assert!(site("[zenoh]\nmode = \"client\"\nconnect = [\"tcp/10.0.0.2:7447\"]").is_ok());
        let e = SiteConfig::parse("version = 2\n", Path::new("x/site.toml")).unwrap_err();
        assert_eq!(
            (e.field.as_str(), e.path.as_path()),
            ("version", Path::new("x/site.toml"))
        );
        let e = SiteConfig::parse("version = 1\n", Path::new("s.toml")).unwrap_err();
        assert_eq!(e.field, "point");
    }

    #[test]
    fn point_errors_name_the_point() {
        let two = "version = 1\n[[point]]\nid = \"a\"\ntask = \"t\"\n[[point]]\nid = \"a\"\ntask = \"t\"\n";
        let e = SiteConfig::parse(two, Path::new("s.toml")).unwrap_err();
        assert_eq!(e.field, "point[1].id");
        let one = |body: &str| {
            SiteConfig::parse(
                &format!("version = 1\n[[point]]\n{body}\n"),
                Path::new("s.toml"),
            )
            .map_err(|e| e.field)
        };
        assert_eq!(
            one("id = \"a b\"\ntask = \"t\"").unwrap_err(),
            "point[0].id"
        );
        assert_eq!(one("id = \"a\"\ntask = \"\"").unwrap_err(), "point[0].task");
        assert_eq!(
            one("id = \"a\"\ntask = \"t\"\ntolerance = [0.1, 0.1, 0.1]").unwrap_err(),
            "point[0].tolerance"
        );
        assert_eq!(
            one("id = \"a\"\ntask = \"t\"\nmap_from_dock = [0.0, 0.0, 0.0]\ntolerance = [0.1, -0.1, 0.1]")
                .unwrap_err(),
            "point[0].tolerance"
        );
        assert!(
            one("id = \"a\"\ntask = \"t\"\nmap_from_dock = [0.0, 0.0, 0.0]\ntolerance = [0.0, 0.0, 0.0]")
                .is_ok()
        );
        // absurd spreads and map poses (issue 48: 1e9 was accepted)
        for (text, field) in [
            (
                "map_from_dock = [0.0, 0.0, 0.0]\ntolerance = [1e9, 1e9, 1e9]",
                "point[0].tolerance",
            ),
            (
                "map_from_dock = [0.0, 0.0, 0.0]\ntolerance = [0.05, 1.01, 0.1]",
                "point[0].tolerance",
            ),
            (
                "map_from_dock = [0.0, 0.0, 0.0]\ntolerance = [0.05, 0.1, 1.6]",
                "point[0].tolerance",
            ),
            (
                "map_from_dock = [1e300, 0.0, 0.0]",
                "point[0].map_from_dock",
            ),
            ("map_from_dock = [0.0, 0.0, 7.0]", "point[0].map_from_dock"),
        ] {
            assert_eq!(
                one(&format!("id = \"a\"\ntask = \"t\"\n{text}")).unwrap_err(),
                field,
                "{text}"
            );
        }
        // the bounds themselves are allowed
        assert!(
            one("id = \"a\"\ntask = \"t\"\nmap_from_dock = [10000.0, -10000.0, 6.28]\ntolerance = [1.0, 1.0, 1.5707]")
                .is_ok()
        );
    }

    #[test]
    fn ids() {
        assert!(is_id("a") && is_id("Dock_3-b") && is_id(&"x".repeat(64)));
        for bad in ["", "a/b", "a b", "ä", "*", &"x".repeat(65)] {
            assert!(!is_id(bad), "{bad:?}");
        }
    }

    #[test]
    fn paths_resolve_against_the_site_file() {
        let site = Some(Path::new("/sites/lab/site.toml"));
        assert_eq!(
            SiteConfig::resolve(site, Path::new("logs")),
            PathBuf::from("/sites/lab/logs")
        );
        assert_eq!(
            SiteConfig::resolve(site, Path::new("/abs")),
            PathBuf::from("/abs")
        );
        assert_eq!(
            SiteConfig::resolve(None, Path::new("logs")),
            PathBuf::from("logs")
        );
        assert_eq!(
            SiteConfig::resolve_name(site, "expert", &["expert"]),
            "expert"
        );
        assert_eq!(
            SiteConfig::resolve_name(site, "place_bottle", &[]),
            "place_bottle"
        );
        assert_eq!(
            SiteConfig::resolve_name(site, "tasks/t.toml", &[]),
            "/sites/lab/tasks/t.toml"
        );
        assert_eq!(
            SiteConfig::resolve_name(site, "t.toml", &[]),
            "/sites/lab/t.toml"
        );
        assert_eq!(
            SiteConfig::resolve_name(site, "models/m", &["expert"]),
            "/sites/lab/models/m"
        );
    }

    /// The ROS 2 encoding of `std_msgs/msg/String` written byte by byte
    /// from the CDR rules (encapsulation header, uint32 length with the
    /// NUL, the bytes, the NUL), independent of the crate.
    fn cdr_by_hand(s: &str, big_endian: bool) -> Vec<u8> {
        let n = (s.len() + 1) as u32;
        let mut v = vec![0, if big_endian { 0 } else { 1 }, 0, 0];
        v.extend(if big_endian {
            n.to_be_bytes()
        } else {
            n.to_le_bytes()
        });
        v.extend(s.as_bytes());
        v.push(0);
        v
    }

    #[test]
    fn ros_strings_round_trip_and_match_the_layout() {
        let json = r#"{"version":1,"request_id":"r1","point":"a"}"#;
        assert_eq!(ros_string(json), cdr_by_hand(json, false));
        assert_eq!(payload_text(&cdr_by_hand(json, false)).unwrap(), json);
        assert_eq!(payload_text(&cdr_by_hand(json, true)).unwrap(), json);
        assert_eq!(payload_text(json.as_bytes()).unwrap(), json);
        let r = DockRequest::parse(&cdr_by_hand(json, false)).unwrap();
        assert_eq!((r.request_id.as_str(), r.point.as_str()), ("r1", "a"));
        assert_eq!(payload_text(&ros_string("")).unwrap(), "");
    }

    #[test]
    fn broken_ros_strings_are_malformed() {
        let good = cdr_by_hand("{}", false);
        for cut in 4..good.len() {
            assert!(
                matches!(payload_text(&good[..cut]), Err(RequestError::Malformed(_))),
                "cut at {cut}"
            );
        }
        // a length past the end, a missing NUL, a huge length
        let mut long = good.clone();
        long[4] = 200;
        assert!(payload_text(&long).is_err());
        let mut no_nul = good.clone();
        let last = no_nul.len() - 1;
        no_nul[last] = b'x';
        assert!(payload_text(&no_nul).is_err());
        assert!(payload_text(&[0, 1, 0, 0, 255, 255, 255, 255, 0]).is_err());
        assert!(payload_text(&[0xff, 0xfe, b'{']).is_err());
    }

    #[test]
    fn dock_requests_are_checked() {
        let ok = r#"{"version":1,"request_id":"r-1","point":"a","map_from_base":[1.0,2.0,0.5],"seed":3}"#;
        let r = DockRequest::parse(ok.as_bytes()).unwrap();
        assert_eq!(r.map_from_base, Some([1.0, 2.0, 0.5]));
        assert_eq!(r.seed, Some(3));
        let err = |s: &str| DockRequest::parse(s.as_bytes()).unwrap_err();
        assert!(matches!(err("dock at a"), RequestError::Malformed(_)));
        assert_eq!(
            err(r#"{"version":2,"request_id":"r","point":"a"}"#),
            RequestError::Version(2)
        );
        assert!(matches!(
            err(r#"{"request_id":"r","point":"a"}"#),
            RequestError::Field {
                field: "version",
                ..
            }
        ));
        assert!(matches!(
            err(r#"{"version":"1","request_id":"r","point":"a"}"#),
            RequestError::Field {
                field: "version",
                ..
            }
        ));
        assert!(matches!(
            err(r#"{"version":1,"request_id":"a/b","point":"a"}"#),
            RequestError::Field {
                field: "request_id",
                ..
            }
        ));
        assert!(matches!(
            err(r#"{"version":1,"request_id":"r"}"#),
            RequestError::Malformed(_)
        ));
        assert!(matches!(
            err(r#"{"version":1,"request_id":"r","point":"a","colour":1}"#),
            RequestError::Malformed(_)
        ));
        assert!(matches!(
            err(r#"{"version":1,"request_id":"r","point":"a","map_from_base":[1e999,0,0]}"#),
            RequestError::Malformed(_) | RequestError::Field { .. }
        ));
        assert_eq!(
            best_request_id(r#"{"version":9,"request_id":"r7"}"#),
            Some("r7".into())
        );
        assert_eq!(best_request_id(r#"{"request_id":"a b"}"#), None);
        assert_eq!(best_request_id("nope"), None);
    }

    #[test]
    fn generate_requests_are_checked() {
        let ok = r#"{"version":1,"request_id":"g","bundle":"/b","out":"/o.zarr","layouts":10000}"#;
        assert_eq!(
            GenerateRequest::parse(ok.as_bytes()).unwrap().layouts,
            Some(10000)
        );
        for n in [0, 10001] {
            let s = format!(
                r#"{{"version":1,"request_id":"g","bundle":"/b","out":"/o","layouts":{n}}}"#
            );
            assert!(matches!(
                GenerateRequest::parse(s.as_bytes()),
                Err(RequestError::Field {
                    field: "layouts",
                    ..
                })
            ));
        }
    }

    #[test]
    fn stops_are_obeyed_whatever_their_payload() {
        assert_eq!(
            StopMessage::parse(br#"{"reason":"person in the cell"}"#)
                .reason
                .as_deref(),
            Some("person in the cell")
        );
        assert_eq!(StopMessage::parse(b"").reason, None);
        assert_eq!(StopMessage::parse(&[0xff, 0x00]).reason, None);
        assert_eq!(
            StopMessage::parse(&ros_string(r#"{"reason":"bt"}"#))
                .reason
                .as_deref(),
            Some("bt")
        );
    }

    #[test]
    fn dock_from_base_against_isometries() {
        use nalgebra::{Isometry2, Vector2};
        let mut rng = 12345u64;
        let mut next = || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng >> 11) as f64 / (1u64 << 53) as f64) * 8.0 - 4.0
        };
        for _ in 0..200 {
            let d = [next(), next(), next()];
            let b = [next(), next(), next()];
            let map_from_dock = Isometry2::new(Vector2::new(d[0], d[1]), d[2]);
            let map_from_base = Isometry2::new(Vector2::new(b[0], b[1]), b[2]);
            let want = map_from_dock.inverse() * map_from_base;
            let got = dock_from_base(d, b);
            assert!((got[0] - want.translation.x).abs() < 1e-12);
            assert!((got[1] - want.translation.y).abs() < 1e-12);
            assert!((got[2] - want.rotation.angle()).abs() < 1e-12);
            assert!(got[2] > -std::f64::consts::PI && got[2] <= std::f64::consts::PI);
        }
    }

    #[test]
    fn tolerance_per_axis_with_its_boundary() {
        let t = [0.05, 0.10, 0.15];
        assert_eq!(outside_tolerance([0.05, -0.10, 0.15], t), None);
        assert!(
            outside_tolerance([0.051, 0.0, 0.0], t)
                .unwrap()
                .contains(" x ")
        );
        assert!(
            outside_tolerance([0.0, -0.101, 0.0], t)
                .unwrap()
                .contains(" y ")
        );
        assert!(
            outside_tolerance([0.0, 0.0, -0.151], t)
                .unwrap()
                .contains(" yaw ")
        );
    }

    /// A generation request's paths stay inside the site's generate_dirs:
    /// no `..`, no absolute path elsewhere, no symlink out; none named:
    /// generation is off.
    #[test]
    fn generation_paths_are_confined_to_the_sites_directories() {
        let t = tempfile::tempdir().unwrap();
        let root = t.path().join("data");
        std::fs::create_dir_all(root.join("bundles")).unwrap();
        let mut site = SiteConfig::parse(BUILTIN_SITE, Path::new("lab.toml")).unwrap();
        let e = site.confine("out", &root.join("x.zarr")).unwrap_err();
        assert!(e.contains("generation requests are off"), "{e}");
        site.generate_dirs = vec![root.clone()];
        // inside, existing or not yet
        for p in [root.join("bundles"), root.join("new/x.zarr")] {
            assert_eq!(site.confine("out", &p).unwrap(), p);
        }
        // outside: elsewhere, through .., the root itself, through a symlink
        std::os::unix::fs::symlink("/var/tmp", root.join("escape")).unwrap();
        for (p, says) in [
            (PathBuf::from("/var/tmp/x.zarr"), "outside"),
            (root.join("../../../../var/tmp/x.zarr"), "`..`"),
            (root.clone(), "outside"),
            (root.join("escape/x.zarr"), "outside"),
        ] {
            let e = site.confine("out", &p).unwrap_err();
            assert!(e.contains(says) && e.contains("out"), "{p:?}: {e}");
        }
    }
}
