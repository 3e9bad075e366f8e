//! The deployment log: every tick of an episode as MCAP with Foxglove
//! schemas, so that a deployment opens in Foxglove.
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/depth` | foxglove.RawImage | the camera frame's depth as captured: `16UC1` millimetres or `32FC1` metres, its capture stamp |
//! | `/color` | foxglove.RawImage | its colour, `rgb8`, when the camera streams it |
//! | `/points` | foxglove.PointCloud | the processed policy cloud in the camera frame `cam` (x, y, z float32) |
//! | `/tf` | foxglove.FrameTransforms | measured `base` → `ee` of every arm (`left_base` → `left_ee` ... on a dual rig) |
//! | `/state` | JSON | `{"tick", "seq", "stamp_ns", "row", "q": [[...]...], "width": [...]}`: the state row the policy saw and the joints |
//! | `/chunk` | JSON | `{"tick", "rows"}` for every prediction, at its observation's time |
//! | `/command` | JSON | `{"q": [[...]...], "width": [...], "limited": bool}` every servo period: what was sent, and whether the safety filter shortened it |
//! | `/event` | JSON | `{"from", "to", "reason"}` for every state transition |
//!
//! A metadata record `r2rgen.deploy` holds what the run was (the deploy
//! config as JSON under `config`, the rig under `rig`), which the `replay`
//! backend reads back.
//!
//! Log and publish times are the loop's clock (nanoseconds; a virtual
//! clock starts at 0). Nothing in the log depends on the computer's speed, so
//! under the virtual clock one seed gives one byte-identical file. It is
//! written to `FILE.partial` and renamed when the episode ends.

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};

use foxglove::Encode;
use foxglove::messages::{
    FrameTransforms, PackedElementField, PointCloud, RawImage, packed_element_field::NumericType,
};

use super::{LoopState, RuntimeError};
use crate::camera::DepthImage;
use crate::drivers::{CameraFrame, RobotState};
use crate::source::bundle::{base_frame_name, ee_frame_name, tf};

fn err(path: &Path, e: impl std::fmt::Display) -> RuntimeError {
    RuntimeError::Log(format!("{}: {e}", path.display()))
}

/// Channels of the log.
struct Channels {
    depth: u16,
    color: u16,
    points: u16,
    tf: u16,
    state: u16,
    chunk: u16,
    timing: u16,
    command: u16,
    event: u16,
}

/// One tick's figures on `/timing` (milliseconds). The compute times are
/// measured on the computer and so differ run to run: on a virtual clock
/// they are `None`, which keeps one seed's log byte-identical.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct TickTiming {
    /// The tick.
    pub tick: usize,
    /// Its servo periods that started more than one period late (loop clock).
    pub late_periods: usize,
    /// The tick whose observation was handled in this one, if any.
    pub observed_tick: Option<usize>,
    /// That frame's age at its tick's start (loop clock).
    pub frame_age_ms: Option<f64>,
    /// Control-thread compute of the tick (state read and every servo period).
    pub control_ms: Option<f64>,
    /// The longest servo period's compute.
    pub servo_max_ms: Option<f64>,
    /// Capture (frame and state) of the handled observation.
    pub capture_ms: Option<f64>,
    /// Its processing (depth to the policy cloud).
    pub processing_ms: Option<f64>,
}

/// An episode's MCAP log being written.
pub struct DeployLog {
    path: PathBuf,
    partial: PathBuf,
    writer: Option<mcap::Writer<BufWriter<std::fs::File>>>,
    ch: Channels,
    arm_names: Vec<String>,
    seq: u32,
    buf: Vec<u8>,
    data: Vec<u8>,
}

impl std::fmt::Debug for DeployLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DeployLog")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

fn json_schema<W: Write + Seek>(
    w: &mut mcap::Writer<W>,
    name: &str,
) -> Result<u16, mcap::McapError> {
    w.add_schema(name, "jsonschema", br#"{"type":"object"}"#)
}

impl DeployLog {
    /// Starts `path` (its directory is created; an existing `path` is
    /// refused) for a rig whose arms are `arm_names`.
    pub fn create(path: &Path, arm_names: &[String]) -> Result<Self, RuntimeError> {
        if std::fs::symlink_metadata(path).is_ok() {
            return Err(err(
                path,
                "exists; a log is never overwritten (choose another directory)",
            ));
        }
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| err(dir, e))?;
        }
        let mut partial = path.as_os_str().to_owned();
        partial.push(".partial");
        let partial = PathBuf::from(partial);
        // create_new: a second run logging to the same path at the same
        // time is refused instead of truncating the first one's file
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&partial)
            .map_err(|e| match e.kind() {
                std::io::ErrorKind::AlreadyExists => err(
                    &partial,
                    "exists: another run is writing this log, or a killed one left it (remove it)",
                ),
                _ => err(&partial, e),
            })?;
        let opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("");
        let e = |x: mcap::McapError| err(&partial, x);
        let mut w = opts.create(BufWriter::new(file)).map_err(e)?;
        let pc = PointCloud::get_schema().ok_or_else(|| err(&partial, "no PointCloud schema"))?;
        let ft = FrameTransforms::get_schema()
            .ok_or_else(|| err(&partial, "no FrameTransforms schema"))?;
        let img = RawImage::get_schema().ok_or_else(|| err(&partial, "no RawImage schema"))?;
        let img_sid = w
            .add_schema(&img.name, &img.encoding, &img.data)
            .map_err(e)?;
        let pc_sid = w.add_schema(&pc.name, &pc.encoding, &pc.data).map_err(e)?;
        let tf_sid = w.add_schema(&ft.name, &ft.encoding, &ft.data).map_err(e)?;
        let meta = BTreeMap::new();
        let json = |w: &mut mcap::Writer<_>, schema: &str, topic: &str| {
            let sid = json_schema(w, schema)?;
            w.add_channel(sid, topic, "json", &meta)
        };
        let ch = Channels {
            depth: w
                .add_channel(img_sid, "/depth", "protobuf", &BTreeMap::new())
                .map_err(e)?,
            color: w
                .add_channel(img_sid, "/color", "protobuf", &BTreeMap::new())
                .map_err(e)?,
            points: w
                .add_channel(pc_sid, "/points", "protobuf", &BTreeMap::new())
                .map_err(e)?,
            tf: w
                .add_channel(tf_sid, "/tf", "protobuf", &BTreeMap::new())
                .map_err(e)?,
            state: json(&mut w, "r2rgen.DeployState", "/state").map_err(e)?,
            chunk: json(&mut w, "r2rgen.Chunk", "/chunk").map_err(e)?,
            timing: json(&mut w, "r2rgen.Timing", "/timing").map_err(e)?,
            command: json(&mut w, "r2rgen.Command", "/command").map_err(e)?,
            event: json(&mut w, "r2rgen.Event", "/event").map_err(e)?,
        };
        Ok(Self {
            path: path.to_path_buf(),
            partial,
            writer: Some(w),
            ch,
            arm_names: arm_names.to_vec(),
            seq: 0,
            buf: Vec::new(),
            data: Vec::new(),
        })
    }

    fn write(&mut self, channel: u16, t_ns: u64, bytes_of: Which) -> Result<(), RuntimeError> {
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.seq,
            log_time: t_ns,
            publish_time: t_ns,
        };
        self.seq = self.seq.wrapping_add(1);
        let bytes = match bytes_of {
            Which::Buf => &self.buf,
            Which::Data => &self.data,
        };
        match self.writer.as_mut() {
            Some(w) => w
                .write_to_known_channel(&header, bytes)
                .map_err(|e| err(&self.partial, e)),
            None => Err(err(&self.partial, "the log was finished")),
        }
    }

    fn json(&mut self, channel: u16, t_ns: u64, v: &serde_json::Value) -> Result<(), RuntimeError> {
        self.data.clear();
        serde_json::to_writer(&mut self.data, v).map_err(|e| err(&self.partial, e))?;
        self.write(channel, t_ns, Which::Data)
    }

    /// What the run was, as the `r2rgen.deploy` metadata record (written
    /// once, before the first tick).
    pub fn metadata(&mut self, fields: &BTreeMap<String, String>) -> Result<(), RuntimeError> {
        let m = mcap::records::Metadata {
            name: "r2rgen.deploy".into(),
            metadata: fields.clone(),
        };
        match self.writer.as_mut() {
            Some(w) => w.write_metadata(&m).map_err(|e| err(&self.partial, e)),
            None => Err(err(&self.partial, "the log was finished")),
        }
    }

    /// A tick's camera frame as captured (depth and colour).
    pub fn frame(&mut self, t_ns: u64, frame: &CameraFrame) -> Result<(), RuntimeError> {
        let ts = foxglove::messages::Timestamp::new(
            (frame.stamp_ns / 1_000_000_000) as u32,
            (frame.stamp_ns % 1_000_000_000) as u32,
        );
        let (w, h) = frame.depth.size();
        self.data.clear();
        let (encoding, step) = match &frame.depth {
            DepthImage::Millimetres { data, .. } => {
                for d in data {
                    self.data.extend_from_slice(&d.to_le_bytes());
                }
                ("16UC1", w * 2)
            }
            DepthImage::Metres { data, .. } => {
                for d in data {
                    self.data.extend_from_slice(&d.to_le_bytes());
                }
                ("32FC1", w * 4)
            }
        };
        let msg = RawImage {
            timestamp: Some(ts),
            frame_id: "cam".into(),
            width: w,
            height: h,
            encoding: encoding.into(),
            step,
            data: std::mem::take(&mut self.data).into(),
        };
        self.buf.clear();
        msg.encode(&mut self.buf)
            .map_err(|e| err(&self.partial, e))?;
        self.write(self.ch.depth, t_ns, Which::Buf)?;
        if let Some(rgb) = &frame.colour {
            let mut data = Vec::with_capacity(rgb.len() * 3);
            for p in rgb {
                data.extend_from_slice(p);
            }
            let msg = RawImage {
                timestamp: Some(ts),
                frame_id: "cam".into(),
                width: w,
                height: h,
                encoding: "rgb8".into(),
                step: w * 3,
                data: data.into(),
            };
            self.buf.clear();
            msg.encode(&mut self.buf)
                .map_err(|e| err(&self.partial, e))?;
            self.write(self.ch.color, t_ns, Which::Buf)?;
        }
        Ok(())
    }

    /// One tick's observation: the processed cloud, the measured TCPs, the
    /// state row; `handled_ns` when the loop had it in hand (loop clock).
    #[allow(clippy::too_many_arguments)]
    pub fn observation(
        &mut self,
        t_ns: u64,
        handled_ns: u64,
        tick: usize,
        seq: u64,
        cloud: &crate::geom::PointCloud,
        state: &RobotState,
        row: &[f32],
    ) -> Result<(), RuntimeError> {
        let ts = foxglove::messages::Timestamp::new(
            (t_ns / 1_000_000_000) as u32,
            (t_ns % 1_000_000_000) as u32,
        );
        self.data.clear();
        for p in &cloud.xyz {
            for v in [p.x, p.y, p.z] {
                self.data.extend_from_slice(&v.to_le_bytes());
            }
        }
        let field = |name: &str, offset: u32| PackedElementField {
            name: name.into(),
            offset,
            r#type: NumericType::Float32 as i32,
        };
        let msg = PointCloud {
            timestamp: Some(ts),
            frame_id: "cam".into(),
            pose: None,
            point_stride: 12,
            fields: vec![field("x", 0), field("y", 4), field("z", 8)],
            data: std::mem::take(&mut self.data).into(),
        };
        self.buf.clear();
        msg.encode(&mut self.buf)
            .map_err(|e| err(&self.partial, e))?;
        self.write(self.ch.points, t_ns, Which::Buf)?;
        let n = state.arms.len();
        let transforms = state
            .arms
            .iter()
            .map(|a| {
                tf(
                    &base_frame_name(&a.name, n),
                    &ee_frame_name(&a.name, n),
                    &a.base_from_ee,
                    ts,
                )
            })
            .collect();
        self.buf.clear();
        FrameTransforms { transforms }
            .encode(&mut self.buf)
            .map_err(|e| err(&self.partial, e))?;
        self.write(self.ch.tf, t_ns, Which::Buf)?;
        let v = serde_json::json!({
            "tick": tick,
            "seq": seq,
            "stamp_ns": state.stamp_ns,
            "handled_ns": handled_ns,
            "row": row,
            "q": state.arms.iter().map(|a| a.q.clone()).collect::<Vec<_>>(),
            "width": state.arms.iter().map(|a| a.gripper_width).collect::<Vec<_>>(),
        });
        self.json(self.ch.state, t_ns, &v)
    }

    /// A prediction made from the observation of `tick`, arriving at
    /// `t_ns`, `latency_ms` after that observation's time (loop clock).
    pub fn chunk(
        &mut self,
        t_ns: u64,
        tick: usize,
        latency_ms: f64,
        rows: &[Vec<f32>],
    ) -> Result<(), RuntimeError> {
        let v = serde_json::json!({ "tick": tick, "latency_ms": latency_ms, "rows": rows });
        self.json(self.ch.chunk, t_ns, &v)
    }

    /// One tick's figures, logged at its last servo period.
    pub fn timing(&mut self, t_ns: u64, timing: &TickTiming) -> Result<(), RuntimeError> {
        let v = serde_json::to_value(timing).map_err(|e| err(&self.partial, e))?;
        self.json(self.ch.timing, t_ns, &v)
    }

    /// One servo period's command as sent, and per arm what the safety
    /// filter changed (`[TCP metres the speed limit took off the step,
    /// gripper metres the range clamp took off]`).
    pub fn command(
        &mut self,
        t_ns: u64,
        q: &[Vec<f64>],
        width: &[f64],
        limited: bool,
        changed: &[[f64; 2]],
    ) -> Result<(), RuntimeError> {
        let tcp: Vec<f64> = changed.iter().map(|c| c[0]).collect();
        let grip: Vec<f64> = changed.iter().map(|c| c[1]).collect();
        let v = serde_json::json!({
            "q": q,
            "width": width,
            "limited": limited,
            "tcp_shortened_m": tcp,
            "width_clamped_m": grip,
        });
        self.json(self.ch.command, t_ns, &v)
    }

    /// A state transition.
    pub fn event(
        &mut self,
        t_ns: u64,
        from: LoopState,
        to: LoopState,
        reason: &str,
    ) -> Result<(), RuntimeError> {
        let v = serde_json::json!({ "from": from, "to": to, "reason": reason });
        self.json(self.ch.event, t_ns, &v)
    }

    /// Finishes the file and renames it into place; returns its path.
    pub fn finish(mut self) -> Result<PathBuf, RuntimeError> {
        if let Some(mut w) = self.writer.take() {
            w.finish().map_err(|e| err(&self.partial, e))?;
            let mut inner = w.into_inner();
            inner.flush().map_err(|e| err(&self.partial, e))?;
        }
        std::fs::rename(&self.partial, &self.path).map_err(|e| err(&self.path, e))?;
        Ok(self.path.clone())
    }

    /// The rig's arm names.
    pub fn arm_names(&self) -> &[String] {
        &self.arm_names
    }
}

enum Which {
    Buf,
    Data,
}

impl Drop for DeployLog {
    fn drop(&mut self) {
        // unfinished (an error, an interruption): nothing half-written stays
        if self.writer.is_some() {
            self.writer = None;
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}
