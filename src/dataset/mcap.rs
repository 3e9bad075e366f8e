//! One generated demo as MCAP, for Foxglove: per frame the processed cloud
//! (`/points`, foxglove.PointCloud in the deployment camera frame `cam`),
//! the frame tree (`/tf`, foxglove.FrameTransforms: `world` → `cam`,
//! `mobile_base`, each arm's base and end effector, each object) and the
//! dataset row (`/row`, JSON: `state` and `action` as written to the zarr).
//! Timestamps at the source's rate from 0.

use std::collections::BTreeMap;

use foxglove::Encode;
use foxglove::messages::{
    FrameTransforms, PackedElementField, PointCloud, packed_element_field::NumericType,
};

use crate::augment::DeployCamera;
use crate::dataset::GeneratedDemo;
use crate::source::bundle::{base_frame_name, ee_frame_name, tf, timestamp};

/// Encodes `g` as MCAP bytes: `points` points per frame (x, y, z float32
/// metres in `cam`, colour 8-bit), `dims` state/action columns, frames at
/// `rate_hz`; `arm_names` and `object_ids` in the demo's arm and object
/// order (object frames are `object_ID`).
pub fn demo_mcap(
    g: &GeneratedDemo,
    camera: &DeployCamera,
    arm_names: &[String],
    object_ids: &[u32],
    points: usize,
    dims: usize,
    rate_hz: f64,
) -> Result<Vec<u8>, String> {
    let e = |x: mcap::McapError| x.to_string();
    let frames = g.demo.len();
    if g.points.len() != frames * points * 6 || g.state.len() != frames * dims {
        return Err(format!(
            "demo has {} point values and {} state values for {frames} frames of {points} points and {dims} columns",
            g.points.len(),
            g.state.len()
        ));
    }
    let mut cursor = std::io::Cursor::new(Vec::new());
    {
        let opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("");
        let mut w = opts.create(&mut cursor).map_err(e)?;
        let pc_schema = PointCloud::get_schema().ok_or("no PointCloud schema")?;
        let tf_schema = FrameTransforms::get_schema().ok_or("no FrameTransforms schema")?;
        let pc_sid = w
            .add_schema(&pc_schema.name, &pc_schema.encoding, &pc_schema.data)
            .map_err(e)?;
        let tf_sid = w
            .add_schema(&tf_schema.name, &tf_schema.encoding, &tf_schema.data)
            .map_err(e)?;
        let row_sid = w
            .add_schema(
                "r2rgen.Row",
                "jsonschema",
                br#"{"type":"object","properties":{"state":{"type":"array"},"action":{"type":"array"}}}"#,
            )
            .map_err(e)?;
        let pc_ch = w
            .add_channel(pc_sid, "/points", "protobuf", &BTreeMap::new())
            .map_err(e)?;
        let tf_ch = w
            .add_channel(tf_sid, "/tf", "protobuf", &BTreeMap::new())
            .map_err(e)?;
        let row_ch = w
            .add_channel(row_sid, "/row", "json", &BTreeMap::new())
            .map_err(e)?;
        let field = |name: &str, offset: u32, t: NumericType| PackedElementField {
            name: name.into(),
            offset,
            r#type: t as i32,
        };
        let fields = vec![
            field("x", 0, NumericType::Float32),
            field("y", 4, NumericType::Float32),
            field("z", 8, NumericType::Float32),
            field("red", 12, NumericType::Uint8),
            field("green", 13, NumericType::Uint8),
            field("blue", 14, NumericType::Uint8),
            field("alpha", 15, NumericType::Uint8),
        ];
        let narms = g.demo.arms.len();
        let mut buf = Vec::new();
        let mut data = Vec::with_capacity(points * 16);
        for t in 0..frames {
            let (ts, ns) = timestamp(t, rate_hz);
            let header = |ch: u16| mcap::records::MessageHeader {
                channel_id: ch,
                sequence: t as u32,
                log_time: ns,
                publish_time: ns,
            };
            data.clear();
            for row in g.points[t * points * 6..(t + 1) * points * 6].chunks_exact(6) {
                for v in &row[..3] {
                    data.extend_from_slice(&v.to_le_bytes());
                }
                for v in &row[3..6] {
                    data.push(v.clamp(0.0, 255.0) as u8);
                }
                data.push(255);
            }
            let cloud = PointCloud {
                timestamp: Some(ts),
                frame_id: "cam".into(),
                pose: None,
                point_stride: 16,
                fields: fields.clone(),
                data: data.clone().into(),
            };
            buf.clear();
            cloud.encode(&mut buf).map_err(|x| x.to_string())?;
            w.write_to_known_channel(&header(pc_ch), &buf).map_err(e)?;
            let mut transforms = vec![
                tf("world", "cam", &camera.world_from_cam(&g.demo, t), ts),
                tf("world", "mobile_base", &g.demo.world_from_mobile_base, ts),
            ];
            for (k, a) in g.demo.arms.iter().enumerate() {
                let name = arm_names.get(k).map_or("arm", String::as_str);
                let base = base_frame_name(name, narms);
                transforms.push(tf("world", &base, &a.world_from_base, ts));
                transforms.push(tf(
                    &base,
                    &ee_frame_name(name, narms),
                    &(a.world_from_base.inverse() * a.world_from_ee[t]),
                    ts,
                ));
            }
            for (k, track) in g.demo.world_from_obj.iter().enumerate() {
                if let Some(p) = track.get(t) {
                    let id = object_ids.get(k).map_or(k as u32, |i| *i);
                    transforms.push(tf("world", &format!("object_{id}"), p, ts));
                }
            }
            let msg = FrameTransforms { transforms };
            buf.clear();
            msg.encode(&mut buf).map_err(|x| x.to_string())?;
            w.write_to_known_channel(&header(tf_ch), &buf).map_err(e)?;
            let row = serde_json::json!({
                "state": &g.state[t * dims..(t + 1) * dims],
                "action": &g.action[t * dims..(t + 1) * dims],
            });
            let bytes = serde_json::to_vec(&row).map_err(|x| x.to_string())?;
            w.write_to_known_channel(&header(row_ch), &bytes)
                .map_err(e)?;
        }
        w.finish().map_err(e)?;
    }
    Ok(cursor.into_inner())
}
