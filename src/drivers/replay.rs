//! The `replay` backend: a deployment log written by this runtime
//! ([`crate::runtime::log`]) played back through the driver traits. The
//! camera returns the recorded frames in order, the robot the recorded
//! state of the tick the clock is in, and
//! every command the loop sends is compared with the recorded one of the
//! same servo period ([`Comparison`]); [`ReplayPolicy`] answers with the
//! recorded chunks, released after their recorded latency. A loop run on
//! these with the run's configuration must send the recorded commands
//! exactly: any difference is a change of the loop (or of the model, when
//! a model replaces the recorded chunks).
//!
//! Nothing moves: the robot state is the recording's whatever is
//! commanded, so a replay is only meaningful up to the first difference.
//!
//! A source bundle (a human demonstration) replays too ([`BundleReplay`]):
//! its frames and measured states drive the loop open loop, the policy is
//! a model or the recorded actions ([`RecordedActions`]), and every chunk
//! is compared with the recorded action rows ([`AgainstRecorded`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use foxglove::Decode;
use foxglove::messages::RawImage;

use super::{
    ArmCommand, ArmTarget, CameraDriver, CameraFrame, CameraInfo, Clock, DriverError, Lifecycle,
    RobotDriver, RobotMode, RobotState,
};
use nalgebra::Isometry3;

use crate::camera::{DepthImage, PinholeIntrinsics};
use crate::dataset::StateLayout;
use crate::geom::Rgb;
use crate::robot::Rig;
use crate::runtime::{ChunkPolicy, Observation, RuntimeError};

/// A deployment log that cannot be replayed; names the file and what.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {what}")]
pub struct ReplayError {
    /// The log.
    pub path: PathBuf,
    /// What is wrong (the topic and message index where one is).
    pub what: String,
}

/// One recorded camera frame.
#[derive(Debug, Clone)]
pub struct RecordedFrame {
    /// Capture stamp (nanoseconds, the run's clock).
    pub stamp_ns: u64,
    /// Depth as captured.
    pub depth: DepthImage,
    /// Colour, when recorded.
    pub colour: Option<Vec<Rgb>>,
}

/// One recorded tick's robot state.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedState {
    /// The tick.
    pub tick: usize,
    /// The camera frame's sequence number of that tick.
    pub seq: u64,
    /// The state's stamp (nanoseconds).
    pub stamp_ns: u64,
    /// When the loop had the tick's processed frame in hand (nanoseconds;
    /// `None` in logs that predate the field, and for a bundle).
    pub handled_ns: Option<u64>,
    /// Joints per arm (radians).
    pub q: Vec<Vec<f64>>,
    /// Gripper width per arm (metres).
    pub width: Vec<f64>,
}

/// One recorded chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedChunk {
    /// Its arrival (nanoseconds).
    pub t_ns: u64,
    /// The tick of its observation.
    pub tick: usize,
    /// Its rows.
    pub rows: Vec<Vec<f32>>,
}

/// One recorded servo command.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedCommand {
    /// When it was sent (nanoseconds).
    pub t_ns: u64,
    /// Joints per arm.
    pub q: Vec<Vec<f64>>,
    /// Gripper width per arm.
    pub width: Vec<f64>,
}

/// A deployment log, read.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The file.
    pub path: PathBuf,
    /// The `r2rgen.deploy` metadata (the run's config under `config`, its rig under `rig`).
    pub metadata: BTreeMap<String, String>,
    /// Camera frames, in order.
    pub frames: Vec<RecordedFrame>,
    /// States, one per tick.
    pub states: Vec<RecordedState>,
    /// Chunks, in order of arrival.
    pub chunks: Vec<RecordedChunk>,
    /// Commands, one per servo period.
    pub commands: Vec<RecordedCommand>,
    /// The state machine's transitions: `(t_ns, from, to, reason)`.
    pub events: Vec<(u64, String, String, String)>,
    /// Ticks whose `/timing` says the recorded run handled an earlier
    /// tick's frame in them (a loaded computer: perception took longer
    /// than a tick). A replay handles every frame in its own tick, so it
    /// cannot reproduce those ticks exactly.
    pub late_observations: usize,
}

fn field<'a>(
    v: &'a serde_json::Value,
    key: &str,
    topic: &str,
    i: usize,
) -> Result<&'a serde_json::Value, String> {
    v.get(key)
        .ok_or_else(|| format!("{topic} message {i}: no field {key}"))
}

fn as_u64(v: &serde_json::Value, key: &str, topic: &str, i: usize) -> Result<u64, String> {
    field(v, key, topic, i)?
        .as_u64()
        .ok_or_else(|| format!("{topic} message {i}: {key} is not a whole number"))
}

fn f64s(v: &serde_json::Value, what: &str) -> Result<Vec<f64>, String> {
    v.as_array()
        .ok_or_else(|| format!("{what} is not an array"))?
        .iter()
        .map(|x| {
            x.as_f64()
                .ok_or_else(|| format!("{what}: {x} is not a number"))
        })
        .collect()
}

fn f64_rows(v: &serde_json::Value, what: &str) -> Result<Vec<Vec<f64>>, String> {
    v.as_array()
        .ok_or_else(|| format!("{what} is not an array"))?
        .iter()
        .map(|r| f64s(r, what))
        .collect()
}

fn image(data: &[u8], topic: &str, i: usize) -> Result<(RawImage, u64), String> {
    let img = RawImage::decode(data).map_err(|e| format!("{topic} message {i}: {e}"))?;
    let stamp = img
        .timestamp
        .map(|t| t.sec() as u64 * 1_000_000_000 + t.nsec() as u64)
        .unwrap_or(0);
    Ok((img, stamp))
}

impl Recording {
    /// Reads the deployment log at `path`.
    pub fn read(path: &Path) -> Result<Self, ReplayError> {
        let bytes =
            crate::fsutil::read_regular(path, crate::fsutil::MAX_FILE_BYTES).map_err(|e| {
                ReplayError {
                    path: path.into(),
                    what: e.to_string(),
                }
            })?;
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| Self::parse(&bytes)))
            .unwrap_or_else(|_| Err("corrupt MCAP file (the reader failed)".into()))
            .map(|mut r| {
                r.path = path.into();
                r
            })
            .map_err(|what| ReplayError {
                path: path.into(),
                what,
            })
    }

    fn parse(bytes: &[u8]) -> Result<Self, String> {
        let mut metadata = BTreeMap::new();
        if let Some(summary) = mcap::Summary::read(bytes).map_err(|e| format!("mcap: {e}"))? {
            for idx in &summary.metadata_indexes {
                if idx.name == "r2rgen.deploy" {
                    metadata = mcap::read::metadata(bytes, idx)
                        .map_err(|e| format!("mcap metadata: {e}"))?
                        .metadata;
                }
            }
        }
        let mut rec = Recording {
            path: PathBuf::new(),
            metadata,
            frames: Vec::new(),
            states: Vec::new(),
            chunks: Vec::new(),
            commands: Vec::new(),
            events: Vec::new(),
            late_observations: 0,
        };
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        let stream = mcap::MessageStream::new_with_options(
            bytes,
            mcap::read::Options::ValidateChunkCrcs.into(),
        )
        .map_err(|e| format!("mcap: {e}"))?;
        for m in stream {
            let m = m.map_err(|e| format!("mcap: {e}"))?;
            let topic = m.channel.topic.as_str();
            let i = {
                let c = counts.entry(topic.to_string()).or_default();
                *c += 1;
                *c - 1
            };
            let json = || -> Result<serde_json::Value, String> {
                serde_json::from_slice(&m.data).map_err(|e| format!("{topic} message {i}: {e}"))
            };
            match topic {
                "/depth" => {
                    let (img, stamp_ns) = image(&m.data, topic, i)?;
                    let n = img.width as usize * img.height as usize;
                    let depth = match img.encoding.as_str() {
                        "16UC1" if img.data.len() == n * 2 => DepthImage::Millimetres {
                            width: img.width,
                            height: img.height,
                            data: img
                                .data
                                .chunks_exact(2)
                                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                                .collect(),
                        },
                        "32FC1" if img.data.len() == n * 4 => DepthImage::Metres {
                            width: img.width,
                            height: img.height,
                            data: img
                                .data
                                .chunks_exact(4)
                                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                                .collect(),
                        },
                        e => {
                            return Err(format!(
                                "{topic} message {i}: {e} with {} bytes for {}x{} pixels (want 16UC1 or 32FC1)",
                                img.data.len(),
                                img.width,
                                img.height
                            ));
                        }
                    };
                    rec.frames.push(RecordedFrame {
                        stamp_ns,
                        depth,
                        colour: None,
                    });
                }
                "/color" => {
                    let (img, _) = image(&m.data, topic, i)?;
                    let n = img.width as usize * img.height as usize;
                    if img.encoding != "rgb8" || img.data.len() != n * 3 {
                        return Err(format!(
                            "{topic} message {i}: {} with {} bytes (want rgb8, {} bytes)",
                            img.encoding,
                            img.data.len(),
                            n * 3
                        ));
                    }
                    let f = rec.frames.last_mut().ok_or_else(|| {
                        format!("{topic} message {i}: a colour image before any depth image")
                    })?;
                    f.colour = Some(
                        img.data
                            .chunks_exact(3)
                            .map(|p| [p[0], p[1], p[2]])
                            .collect(),
                    );
                }
                "/state" => {
                    let v = json()?;
                    let what = format!("{topic} message {i}");
                    rec.states.push(RecordedState {
                        tick: as_u64(&v, "tick", topic, i)? as usize,
                        seq: as_u64(&v, "seq", topic, i)?,
                        stamp_ns: as_u64(&v, "stamp_ns", topic, i)?,
                        handled_ns: v.get("handled_ns").and_then(|h| h.as_u64()),
                        q: f64_rows(field(&v, "q", topic, i)?, &format!("{what}: q"))?,
                        width: f64s(field(&v, "width", topic, i)?, &format!("{what}: width"))?,
                    });
                }
                "/chunk" => {
                    let v = json()?;
                    let what = format!("{topic} message {i}: rows");
                    rec.chunks.push(RecordedChunk {
                        t_ns: m.log_time,
                        tick: as_u64(&v, "tick", topic, i)? as usize,
                        rows: f64_rows(field(&v, "rows", topic, i)?, &what)?
                            .into_iter()
                            .map(|r| r.into_iter().map(|x| x as f32).collect())
                            .collect(),
                    });
                }
                "/command" => {
                    let v = json()?;
                    let what = format!("{topic} message {i}");
                    rec.commands.push(RecordedCommand {
                        t_ns: m.log_time,
                        q: f64_rows(field(&v, "q", topic, i)?, &format!("{what}: q"))?,
                        width: f64s(field(&v, "width", topic, i)?, &format!("{what}: width"))?,
                    });
                }
                "/timing" => {
                    let v = json()?;
                    let tick = as_u64(&v, "tick", topic, i)?;
                    if v.get("observed_tick")
                        .and_then(|t| t.as_u64())
                        .is_some_and(|o| o < tick)
                    {
                        rec.late_observations += 1;
                    }
                }
                "/event" => {
                    let v = json()?;
                    let s = |k: &str| -> Result<String, String> {
                        Ok(field(&v, k, topic, i)?
                            .as_str()
                            .unwrap_or_default()
                            .to_string())
                    };
                    rec.events
                        .push((m.log_time, s("from")?, s("to")?, s("reason")?));
                }
                _ => {}
            }
        }
        if rec.frames.len() != rec.states.len() {
            return Err(format!(
                "{} depth frames for {} states: a log of this runtime has one of each per tick",
                rec.frames.len(),
                rec.states.len()
            ));
        }
        if rec.states.is_empty() {
            return Err("no /state message: not a deployment log, or an empty one".into());
        }
        Ok(rec)
    }
}

impl Recording {
    /// When the recorded episode started on its clock (its first event,
    /// "episode start"; 0 for a virtual clock, the wall clock's reading
    /// for a real-time run).
    pub fn t0_ns(&self) -> u64 {
        self.events.first().map_or(0, |e| e.0)
    }
}

/// How the replayed commands compare with the recorded ones.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Comparison {
    /// Commands compared (sent while the recording had one for that period).
    pub compared: usize,
    /// Commands sent beyond the recording's.
    pub extra: usize,
    /// Recorded commands the replay did not send (filled by [`ReplayProbe::finish`]).
    pub missing: usize,
    /// Commands differing by more than `tolerance` in a joint or a width.
    pub differing: usize,
    /// The first differing command's index.
    pub first_difference: Option<usize>,
    /// Largest joint difference (radians).
    pub max_joint_diff: f64,
    /// Largest gripper width difference (metres).
    pub max_width_diff: f64,
    /// Commands whose send time differs from the recorded one's.
    pub mistimed: usize,
}

impl Comparison {
    /// True when every recorded command was sent again, and nothing else.
    pub fn identical(&self) -> bool {
        self.extra == 0 && self.missing == 0 && self.differing == 0 && self.mistimed == 0
    }
}

/// A difference above this (radians, metres) counts: the log stores
/// shortest round-trip decimals, so an unchanged loop differs by 0.
pub const TOLERANCE: f64 = 1e-12;

struct Shared {
    rec: Arc<Recording>,
    camera: Lifecycle,
    robot: Lifecycle,
    next_frame: usize,
    comparison: Comparison,
}

fn lock(s: &Arc<Mutex<Shared>>) -> std::sync::MutexGuard<'_, Shared> {
    s.lock().unwrap_or_else(|p| p.into_inner())
}

/// The replayed camera: the recorded frames in order, one per tick once the
/// replayed robot is active; a frame read before (a policy's warm-up) is the
/// first recorded frame, not consumed.
pub struct ReplayCamera {
    shared: Arc<Mutex<Shared>>,
    info: CameraInfo,
}

/// The replayed robot: the recorded states; commands compared.
pub struct ReplayRobot {
    shared: Arc<Mutex<Shared>>,
    rig: Rig,
    clock: Box<dyn Clock>,
    servo_hz: f64,
    t0: u64,
    tick_ns: u64,
}

/// The comparison of a replay, while and after it runs.
#[derive(Clone)]
pub struct ReplayProbe(Arc<Mutex<Shared>>);

impl ReplayProbe {
    /// The comparison so far, with the recorded commands not sent counted
    /// as missing.
    pub fn finish(&self) -> Comparison {
        let s = lock(&self.0);
        let mut c = s.comparison.clone();
        c.missing = s.rec.commands.len().saturating_sub(c.compared);
        c
    }
}

/// Builds the replay drivers of `rec` for `rig` (its arms' FK gives the
/// recorded states' TCPs), the camera streaming with `intrinsics`,
/// commanded at `servo_hz`, the policy at `rate_hz`, on `clock` (a virtual
/// clock shared with the loop, moved to the recording's start so that both
/// share one timeline).
pub fn drivers(
    rec: Arc<Recording>,
    rig: &Rig,
    camera: &str,
    intrinsics: PinholeIntrinsics,
    servo_hz: f64,
    rate_hz: f64,
    clock: impl Clock + 'static,
) -> (ReplayCamera, ReplayRobot, ReplayProbe) {
    let mut clock = clock;
    let t0 = rec.t0_ns();
    clock.sleep_until(t0);
    let shared = Arc::new(Mutex::new(Shared {
        rec,
        camera: Lifecycle::Unconfigured,
        robot: Lifecycle::Unconfigured,
        next_frame: 0,
        comparison: Comparison::default(),
    }));
    (
        ReplayCamera {
            shared: shared.clone(),
            info: CameraInfo {
                name: camera.into(),
                profile: "replay".into(),
                intrinsics,
                rate_hz: 30.0,
            },
        },
        ReplayRobot {
            shared: shared.clone(),
            rig: rig.clone(),
            clock: Box::new(clock),
            servo_hz,
            t0,
            tick_ns: (1e9 / rate_hz) as u64,
        },
        ReplayProbe(shared),
    )
}

impl CameraDriver for ReplayCamera {
    fn name(&self) -> &str {
        "replay camera"
    }

    fn start(&mut self) -> Result<CameraInfo, DriverError> {
        lock(&self.shared).camera = Lifecycle::Active;
        Ok(self.info.clone())
    }

    fn next_frame(&mut self) -> Result<CameraFrame, DriverError> {
        let s = &mut *lock(&self.shared);
        if s.camera != Lifecycle::Active {
            return Err(DriverError::Lifecycle {
                device: "replay camera".into(),
                call: "next_frame",
                state: s.camera,
            });
        }
        let k = s.next_frame;
        let (Some(f), Some(st)) = (s.rec.frames.get(k), s.rec.states.get(k)) else {
            return Err(DriverError::Disconnected {
                device: "replay camera".into(),
                why: format!("the recording ends after {k} frames"),
            });
        };
        // a frame read before the replayed robot is activated is a policy's
        // warm-up (the loop warms a model up before the episode): it sees
        // the first recorded frame, which the episode's first tick then
        // observes again, as in the recorded run (whose warm-up frame was
        // not logged); advancing here put the replay one frame behind
        if s.robot == Lifecycle::Active {
            s.next_frame += 1;
        }
        Ok(CameraFrame {
            seq: st.seq,
            stamp_ns: f.stamp_ns,
            depth: f.depth.clone(),
            colour: f.colour.clone(),
        })
    }

    fn stop(&mut self) -> Result<(), DriverError> {
        lock(&self.shared).camera = Lifecycle::Stopped;
        Ok(())
    }

    fn handled_ns(&self, seq: u64) -> Option<u64> {
        let s = lock(&self.shared);
        s.rec
            .states
            .iter()
            .find(|st| st.seq == seq)
            .and_then(|st| st.handled_ns)
    }
}

impl ReplayRobot {
    fn device(&self, why: String) -> DriverError {
        DriverError::Refused {
            device: "replay robot".into(),
            why,
        }
    }
}

impl RobotDriver for ReplayRobot {
    fn name(&self) -> &str {
        "replay robot"
    }

    fn servo_hz(&self) -> f64 {
        self.servo_hz
    }

    fn lifecycle(&self) -> Lifecycle {
        lock(&self.shared).robot
    }

    fn connect(&mut self) -> Result<(), DriverError> {
        lock(&self.shared).robot = Lifecycle::Connected;
        Ok(())
    }

    fn activate(&mut self) -> Result<(), DriverError> {
        lock(&self.shared).robot = Lifecycle::Active;
        Ok(())
    }

    fn state(&mut self) -> Result<RobotState, DriverError> {
        let now = self.clock.now_ns();
        let s = lock(&self.shared);
        let states = &s.rec.states;
        // the state of the tick now is in (a state's stamp may be a little
        // after its tick's start on a wall clock)
        let k = (now.saturating_sub(self.t0) / self.tick_ns.max(1)) as usize;
        let st = &states[k.min(states.len() - 1)];
        if st.q.len() != self.rig.arms.len() || st.width.len() != self.rig.arms.len() {
            return Err(self.device(format!(
                "tick {}: {} arms recorded, rig {} has {}",
                st.tick,
                st.q.len(),
                self.rig.name,
                self.rig.arms.len()
            )));
        }
        let mode = if s.robot == Lifecycle::Active {
            RobotMode::Running
        } else {
            RobotMode::Idle
        };
        RobotState::from_joints(&self.rig, &st.q, &st.width, st.stamp_ns, mode)
            .map_err(|e| self.device(format!("tick {}: {e}", st.tick)))
    }

    fn command(&mut self, arms: &[ArmCommand]) -> Result<(), DriverError> {
        let now = self.clock.now_ns();
        let s = &mut *lock(&self.shared);
        if s.robot != Lifecycle::Active {
            return Err(DriverError::Lifecycle {
                device: "replay robot".into(),
                call: "command",
                state: s.robot,
            });
        }
        let n = s.comparison.compared + s.comparison.extra;
        let Some(want) = s.rec.commands.get(n) else {
            s.comparison.extra += 1;
            return Ok(());
        };
        let c = &mut s.comparison;
        c.compared += 1;
        if want.t_ns != now {
            c.mistimed += 1;
        }
        let mut differs = arms.len() != want.q.len() || arms.len() != want.width.len();
        for (k, a) in arms.iter().enumerate() {
            let (Some(q_want), Some(w_want)) = (want.q.get(k), want.width.get(k)) else {
                break;
            };
            match &a.target {
                ArmTarget::Joints(q) => {
                    differs |= q.len() != q_want.len();
                    for (x, y) in q.iter().zip(q_want) {
                        let d = (x - y).abs();
                        c.max_joint_diff = c.max_joint_diff.max(d);
                        differs |= d > TOLERANCE;
                    }
                }
                ArmTarget::Tcp(_) => differs = true,
            }
            let d = (a.gripper_width - w_want).abs();
            c.max_width_diff = c.max_width_diff.max(d);
            differs |= d > TOLERANCE;
        }
        if differs {
            c.differing += 1;
            c.first_difference.get_or_insert(n);
        }
        Ok(())
    }

    fn stop(&mut self) -> Result<(), DriverError> {
        lock(&self.shared).robot = Lifecycle::Stopped;
        Ok(())
    }

    fn deactivate(&mut self) -> Result<(), DriverError> {
        lock(&self.shared).robot = Lifecycle::Finalized;
        Ok(())
    }
}

/// The recorded chunks as a policy: the `i`-th prediction returns the
/// `i`-th recorded chunk, released after its recorded latency (arrival
/// minus its observation's tick time at `rate_hz`). A prediction past the
/// recorded ones (one that was still running when the recorded episode
/// ended, so never logged) never arrives. Where the recorded episode ended
/// because its policy was done, this one is done once its chunks are used
/// up: the loop then makes the recorded decisions (a prediction is asked
/// for exactly when the recorded policy was not done).
pub struct ReplayPolicy {
    rec: Arc<Recording>,
    next: usize,
    tick_ns: u64,
    latency: Option<f64>,
    ends_done: bool,
}

/// The latency of a prediction the recording does not hold (seconds):
/// longer than any episode.
const NEVER_S: f64 = 1e6;

impl ReplayPolicy {
    /// Over `rec`'s chunks, at the policy rate `rate_hz`.
    pub fn new(rec: Arc<Recording>, rate_hz: f64) -> Self {
        let ends_done = rec
            .events
            .last()
            .is_some_and(|e| e.3 == "the policy is done");
        Self {
            rec,
            next: 0,
            tick_ns: (1e9 / rate_hz) as u64,
            latency: None,
            ends_done,
        }
    }
}

impl ChunkPolicy for ReplayPolicy {
    fn name(&self) -> &str {
        "replay"
    }

    fn observe(&mut self, _obs: &Observation<'_>) -> Result<(), RuntimeError> {
        Ok(())
    }

    fn done(&self) -> bool {
        self.ends_done && self.next >= self.rec.chunks.len()
    }

    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        let Some(c) = self.rec.chunks.get(self.next) else {
            self.latency = Some(NEVER_S);
            return Ok(());
        };
        self.next += 1;
        rows.extend(c.rows.iter().cloned());
        let t_obs = self.rec.t0_ns() + c.tick as u64 * self.tick_ns;
        self.latency = Some(c.t_ns.saturating_sub(t_obs) as f64 / 1e9);
        Ok(())
    }

    fn virtual_latency_s(&mut self) -> Option<f64> {
        self.latency.take()
    }
}

/// A source bundle's recording played back: its frames and measured
/// states as a [`Recording`] (no chunks, commands or events: nothing of a
/// loop was recorded), and per frame every arm's recorded action.
#[derive(Debug, Clone)]
pub struct BundleReplay {
    /// Frames and states, one per bundle frame, stamped at the bundle's
    /// rate from 0 on the loop's clock (`seq` = the frame index).
    pub recording: Recording,
    /// Per frame, per arm (rig order): the commanded `base_from_ee` (the
    /// arm's base frame, metres) and gripper width (metres).
    pub actions: Vec<Vec<(Isometry3<f64>, f64)>>,
    /// The bundle's frame rate (Hz, setup.toml `rate_hz`).
    pub rate_hz: f64,
}

impl BundleReplay {
    /// Recording `k` of `bundle` (read from `dir`), for `rig`: every frame's
    /// arms must be the rig's, in its order.
    pub fn new(
        bundle: &crate::source::bundle::Bundle,
        dir: &Path,
        k: usize,
        rig: &Rig,
    ) -> Result<Self, ReplayError> {
        let err = |what: String| ReplayError {
            path: dir.to_path_buf(),
            what,
        };
        let rec = bundle.recordings.get(k).ok_or_else(|| {
            err(format!(
                "recording {k}: the bundle holds {} (0..{})",
                bundle.recordings.len(),
                bundle.recordings.len()
            ))
        })?;
        if rec.frames.is_empty() {
            return Err(err(format!("recording {k} has no frame")));
        }
        let rate_hz = bundle.setup.rate_hz;
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Err(err(format!("setup.toml rate_hz {rate_hz}: not a rate")));
        }
        let intr = bundle.setup.camera.profile.intrinsics;
        let tick_ns = 1e9 / rate_hz;
        let mut frames = Vec::with_capacity(rec.frames.len());
        let mut states = Vec::with_capacity(rec.frames.len());
        let mut actions = Vec::with_capacity(rec.frames.len());
        for (i, f) in rec.frames.iter().enumerate() {
            let names: Vec<&str> = f.arms.iter().map(|a| a.name.as_str()).collect();
            let want: Vec<&str> = rig.arms.iter().map(|a| a.name.as_str()).collect();
            if names != want {
                return Err(err(format!(
                    "recording {k} frame {i}: arms {names:?}, rig {} has {want:?}",
                    rig.name
                )));
            }
            let stamp_ns = (i as f64 * tick_ns).round() as u64;
            frames.push(RecordedFrame {
                stamp_ns,
                depth: DepthImage::Millimetres {
                    width: intr.width,
                    height: intr.height,
                    data: f.depth_mm.clone(),
                },
                colour: (!f.colour.is_empty()).then(|| f.colour.clone()),
            });
            states.push(RecordedState {
                tick: i,
                seq: i as u64,
                stamp_ns,
                handled_ns: None,
                q: f.arms.iter().map(|a| a.joints.clone()).collect(),
                width: f.arms.iter().map(|a| a.gripper_width).collect(),
            });
            actions.push(
                f.arms
                    .iter()
                    .map(|a| (a.action_base_from_ee, a.action_gripper_width))
                    .collect(),
            );
        }
        let mut metadata = BTreeMap::new();
        metadata.insert("source".into(), "bundle".into());
        metadata.insert("rig".into(), bundle.setup.robot.clone());
        metadata.insert("camera".into(), bundle.setup.camera.name.clone());
        Ok(Self {
            recording: Recording {
                path: dir.to_path_buf(),
                metadata,
                frames,
                states,
                chunks: Vec::new(),
                commands: Vec::new(),
                events: Vec::new(),
                late_observations: 0,
            },
            actions,
            rate_hz,
        })
    }

    /// The recorded actions as rows of `layout` (one per frame).
    pub fn action_rows(&self, layout: &StateLayout) -> Vec<Vec<f32>> {
        self.actions
            .iter()
            .map(|arms| {
                let mut row = Vec::with_capacity(layout.dims());
                for (k, (base_from_ee, width)) in arms.iter().enumerate() {
                    layout.push_arm(k, base_from_ee, *width, &mut row);
                }
                row
            })
            .collect()
    }
}

/// A policy answering with recorded action rows: the chunk for an
/// observation at tick `t` is rows `t .. t + chunk` (the dataset's
/// convention: row `t` is the action commanded at frame `t`). Done once a
/// chunk has reached the last row.
pub struct RecordedActions {
    rows: Vec<Vec<f32>>,
    chunk: usize,
    tick: usize,
    issued_to: usize,
}

impl RecordedActions {
    /// Over `rows`, `chunk` rows per prediction (at least 1).
    pub fn new(rows: Vec<Vec<f32>>, chunk: usize) -> Self {
        Self {
            rows,
            chunk: chunk.max(1),
            tick: 0,
            issued_to: 0,
        }
    }
}

impl ChunkPolicy for RecordedActions {
    fn name(&self) -> &str {
        "recorded actions"
    }

    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        self.tick = obs.tick;
        Ok(())
    }

    fn done(&self) -> bool {
        self.issued_to >= self.rows.len()
    }

    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        let start = self.tick.min(self.rows.len());
        let end = (start + self.chunk).min(self.rows.len());
        rows.extend(self.rows[start..end].iter().cloned());
        self.issued_to = self.issued_to.max(end);
        Ok(())
    }
}

/// How a policy's chunks compare with recorded action rows: every row `j`
/// of the chunk predicted at tick `t` against recorded row `t + j` (rows
/// past the recording are not compared).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct ActionErrors {
    /// Chunks seen.
    pub chunks: usize,
    /// Rows compared.
    pub rows: usize,
    /// Per column the largest |predicted − recorded| (the row's units:
    /// metres, the rotation representation's numbers, metres of width).
    pub max_abs: Vec<f64>,
    /// Per column the mean |predicted − recorded|.
    pub mean_abs: Vec<f64>,
    /// Per arm the largest TCP position error (metres, Euclidean over the
    /// arm's xyz columns).
    pub max_position_m: Vec<f64>,
    /// Per arm the mean TCP position error (metres).
    pub mean_position_m: Vec<f64>,
}

/// A policy whose chunks are compared with recorded rows as they are made
/// ([`ActionErrors`]); it answers as `inner` does.
pub struct AgainstRecorded {
    inner: Box<dyn ChunkPolicy>,
    recorded: Vec<Vec<f32>>,
    per_arm: usize,
    tick: usize,
    sums: (Vec<f64>, Vec<f64>),
    /// The comparison so far.
    pub errors: ActionErrors,
}

impl AgainstRecorded {
    /// `inner` against `recorded` rows of `layout`.
    pub fn new(inner: Box<dyn ChunkPolicy>, recorded: Vec<Vec<f32>>, layout: &StateLayout) -> Self {
        let d = layout.dims();
        let arms = layout.home.len();
        Self {
            inner,
            recorded,
            per_arm: d / arms.max(1),
            tick: 0,
            sums: (vec![0.0; d], vec![0.0; arms]),
            errors: ActionErrors {
                max_abs: vec![0.0; d],
                mean_abs: vec![0.0; d],
                max_position_m: vec![0.0; arms],
                mean_position_m: vec![0.0; arms],
                ..ActionErrors::default()
            },
        }
    }
}

impl ChunkPolicy for AgainstRecorded {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn observe(&mut self, obs: &Observation<'_>) -> Result<(), RuntimeError> {
        self.tick = obs.tick;
        self.inner.observe(obs)
    }

    fn done(&self) -> bool {
        self.inner.done()
    }

    fn virtual_latency_s(&mut self) -> Option<f64> {
        self.inner.virtual_latency_s()
    }

    fn wants_warm_up(&self) -> bool {
        self.inner.wants_warm_up()
    }

    fn warm_up(&mut self, obs: &Observation<'_>) -> Result<usize, RuntimeError> {
        self.inner.warm_up(obs)
    }

    fn predict(&mut self, rows: &mut Vec<Vec<f32>>) -> Result<(), RuntimeError> {
        let first = rows.len();
        self.inner.predict(rows)?;
        let e = &mut self.errors;
        e.chunks += 1;
        for (j, row) in rows[first..].iter().enumerate() {
            let Some(want) = self.recorded.get(self.tick + j) else {
                break;
            };
            e.rows += 1;
            for (c, (p, w)) in row.iter().zip(want).enumerate() {
                let d = (*p as f64 - *w as f64).abs();
                e.max_abs[c] = e.max_abs[c].max(d);
                self.sums.0[c] += d;
            }
            for k in 0..e.max_position_m.len() {
                let at = k * self.per_arm;
                let sq: f64 = (at..at + 3)
                    .map(|c| (row[c] as f64 - want[c] as f64).powi(2))
                    .sum();
                let d = sq.sqrt();
                e.max_position_m[k] = e.max_position_m[k].max(d);
                self.sums.1[k] += d;
            }
        }
        let n = e.rows.max(1) as f64;
        e.mean_abs = self.sums.0.iter().map(|s| s / n).collect();
        e.mean_position_m = self.sums.1.iter().map(|s| s / n).collect();
        Ok(())
    }
}
