//! `r2rgen inspect`: a source bundle or a generated dataset.

use std::path::PathBuf;

use anyhow::anyhow;
use clap::Args;

use super::{print_json, user};

#[derive(Args)]
pub struct InspectArgs {
    /// Bundle directory.
    dir: PathBuf,
    /// Write depth / colour / first-frame masks of frame `--frame` as PNG.
    #[arg(long)]
    png: Option<PathBuf>,
    /// Frame for --png.
    #[arg(long, default_value_t = 0)]
    frame: usize,
}

/// `inspect` on a generated dataset: shapes, episodes, per-column ranges,
/// and the iDP3 / DP3 task-config `shape_meta` that trains on it.
pub fn inspect_dataset(dir: &std::path::Path) -> anyhow::Result<()> {
    let s = r2rgen::dataset::zarr::summarize(dir).map_err(user)?;
    let yaml = format!(
        "shape_meta:\n  obs:\n    point_cloud:\n      shape: [{}, {}]\n      type: point_cloud\n    agent_pos:\n      shape: [{}]\n      type: low_dim\n  action:\n    shape: [{}]\n",
        s.point_cloud[0], s.point_cloud[1], s.dims, s.dims
    );
    eprintln!(
        "{}: {} episodes, {} frames; for the official iDP3 / DP3 training code, the task yaml's\n{yaml}",
        dir.display(),
        s.episodes,
        s.frames
    );
    print_json(&serde_json::json!({
        "dataset": dir,
        "summary": s,
        "idp3_shape_meta": yaml,
    }))
}

pub fn inspect(args: &InspectArgs) -> anyhow::Result<()> {
    use r2rgen::sim::preview;
    use r2rgen::source::Bundle;
    if args.dir.join("data/state/.zarray").is_file() {
        return inspect_dataset(&args.dir);
    }
    let b = Bundle::read(&args.dir).map_err(user)?;
    // exactly what generate checks before it starts
    let rig = super::generate::validate_bundle(&b, &args.dir, None)?;
    let k = b.setup.camera.profile.intrinsics;
    let n = b.frame_count();
    let ranges = b.annotation.ranges();
    let segments: Vec<serde_json::Value> = b
        .annotation
        .annotations
        .iter()
        .zip(&ranges)
        .map(|(s, (a, z))| serde_json::json!({"type": s.kind, "frames": [a, z], "target": s.target, "in_hand": s.in_hand().collect::<Vec<_>>()}))
        .collect();
    let valid: Vec<f64> = b.recordings[0]
        .frames
        .iter()
        .map(|f| f.depth_mm.iter().filter(|d| **d > 0).count() as f64 / f.depth_mm.len() as f64)
        .collect();
    if let Some(png) = &args.png {
        let f = b.recordings[0].frames.get(args.frame).ok_or_else(|| {
            user(anyhow!(
                "--frame {} is out of range ({n} frames)",
                args.frame
            ))
        })?;
        let depth = r2rgen::camera::DepthImage::Millimetres {
            width: k.width,
            height: k.height,
            data: f.depth_mm.clone(),
        };
        let mut masks = vec![[0u8, 0, 0]; (k.width * k.height) as usize];
        for (j, o) in b.objects.iter().enumerate() {
            let c = preview::ramp(((j as f32 + 1.0) * 0.618_034).fract());
            for (m, px) in o.mask.iter().zip(masks.iter_mut()) {
                if *m > 0 {
                    *px = c;
                }
            }
        }
        let pic = preview::Picture::side_by_side(&[
            preview::depth_picture(&depth, b.setup.camera.profile.depth_range.min_m, 2.5),
            preview::Picture {
                width: k.width,
                height: k.height,
                rgb: f.colour.clone(),
            },
            preview::Picture {
                width: k.width,
                height: k.height,
                rgb: masks,
            },
        ]);
        pic.write_png(png)
            .map_err(|e| user(anyhow!("{}: {e}", png.display())))?;
    }
    print_json(&serde_json::json!({
        "dir": args.dir, "robot": b.setup.robot, "rig": rig.name, "task": b.setup.task, "camera": b.setup.camera.name,
        "setup": b.setup.camera.setup, "rate_hz": b.setup.rate_hz, "frames": n, "replays": b.recordings.len(),
        "resolution": [k.width, k.height], "objects": b.objects.iter().map(|o| serde_json::json!({"id": o.id, "template_points": o.template.len(), "mask_pixels": o.mask.iter().filter(|m| **m > 0).count()})).collect::<Vec<_>>(),
        "segments": segments, "scan_views": b.empty_scene.views.len(),
        "valid_depth_fraction": {"min": valid.iter().cloned().fold(1.0, f64::min), "max": valid.iter().cloned().fold(0.0, f64::max)},
    }))
}
