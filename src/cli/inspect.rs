//! `r2rgen inspect`: a source bundle or a generated dataset.

use std::path::PathBuf;

use anyhow::anyhow;
use clap::Args;

use super::{print_json, user};

#[derive(Args)]
pub struct InspectArgs {
    /// Bundle directory (or a generated dataset).
    dir: PathBuf,
    /// Write, into this directory, a picture per frame of --frames (the
    /// templates re-projected with their poses over the colour and the
    /// depth, coloured by residual, and frame 0's masks) and residuals.csv
    /// (every object and frame).
    #[arg(long)]
    png: Option<PathBuf>,
    /// Frames to draw (comma-separated; default: first, a third, two
    /// thirds, last, and up to 4 flagged frames).
    #[arg(long, value_delimiter = ',', alias = "frame")]
    frames: Vec<usize>,
    /// Flag a frame when an object's mean depth residual exceeds this (mm).
    #[arg(long, default_value_t = 10.0)]
    flag_mm: f64,
}

/// `inspect` on a generated dataset: shapes, episodes, per-column ranges,
/// and the iDP3 / DP3 task-config `shape_meta` that trains on it.
pub fn inspect_dataset(dir: &std::path::Path) -> anyhow::Result<()> {
    let s = r2rgen::dataset::zarr::summarize(dir).map_err(user)?;
    let yaml = format!(
        "shape_meta:\n  obs:\n    point_cloud:\n      shape: [{}, {}]\n      type: point_cloud\n    agent_pos:\n      shape: [{}]\n      type: low_dim\n  action:\n    shape: [{}]\n",
        s.point_cloud[0], s.point_cloud[1], s.dims, s.dims
    );
    let integrity = match s.integrity {
        r2rgen::dataset::digests::Integrity::Verified { files, bytes } => format!(
            "{files} files ({:.1} MB) match digests.json",
            bytes as f64 / 1e6
        ),
        r2rgen::dataset::digests::Integrity::Unverified => "no digests.json (not written by r2rgen): chunks decode and are present, but a corrupted value cannot be told from a true one".into(),
    };
    eprintln!(
        "{}: {} episodes, {} frames; {integrity}; for the official iDP3 / DP3 training code, the task yaml's\n{yaml}",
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
    use r2rgen::source::{Bundle, check};
    // a mistyped path is neither a dataset nor a bundle: say so, not that
    // its setup.toml is missing
    if std::fs::symlink_metadata(&args.dir).is_err() {
        return Err(user(anyhow!(
            "{}: no such file or directory (inspect takes a source bundle, a cloud source or a dataset .zarr)",
            args.dir.display()
        )));
    }
    if args.dir.join("data/state/.zarray").is_file()
        || args.dir.join("data/agent_pos/.zarray").is_file()
    {
        return inspect_dataset(&args.dir);
    }
    if r2rgen::source::cloud::is_cloud_source(&args.dir) {
        return super::cloud::inspect(&args.dir);
    }
    let draft = Bundle::read_draft(&args.dir).map_err(user)?;
    let b = &draft.bundle;
    // exactly what generate checks before it starts (with the annotation)
    let rig = if draft.complete {
        super::generate::validate_bundle(b, &args.dir, None)?
    } else {
        super::bundle_rig(&args.dir, &b.setup)?
    };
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
    if !(args.flag_mm.is_finite() && args.flag_mm > 0.0) {
        return Err(user(anyhow!(
            "--flag-mm {}: give a positive number of millimetres",
            args.flag_mm
        )));
    }
    if let Some(f) = args.frames.iter().find(|f| **f >= n) {
        return Err(user(anyhow!(
            "--frames: frame {f} is out of range ({n} frames)"
        )));
    }
    let checks = check::check_objects(b, args.flag_mm);
    for c in &checks {
        let flagged = if c.flagged_frames.is_empty() {
            "none".to_string()
        } else {
            format!("{} of {n}: {:?}", c.flagged_frames.len(), c.flagged_frames)
        };
        eprintln!(
            "object {}: frame-0 mask IoU {:.2}; depth residual mean {} mm, worst {}; flagged frames (over {} mm or mostly not where the camera sees it): {flagged}",
            c.id,
            c.mask_iou,
            c.mean_abs_mm.map_or("-".into(), |m| format!("{m:.1}")),
            c.worst
                .map_or("-".into(), |(f, m)| format!("{m:.1} mm at frame {f}")),
            args.flag_mm
        );
    }
    if let Some(dir) = &args.png {
        write_pictures(dir, b, &checks, &args.frames)?;
    }
    let missing: Vec<String> = if draft.complete {
        Vec::new()
    } else if b.objects.is_empty() {
        r2rgen::source::recorded_missing(n)
    } else {
        vec!["annotation.json: the skill/motion segments: r2rgen annotate proposes them from the gripper and the object poses".into()]
    };
    print_json(&serde_json::json!({
        "dir": args.dir, "robot": b.setup.robot, "rig": rig.name, "task": b.setup.task, "camera": b.setup.camera.name,
        "setup": b.setup.camera.setup, "rate_hz": b.setup.rate_hz, "frames": n, "replays": b.recordings.len(),
        "resolution": [k.width, k.height],
        "objects": b.objects.iter().zip(&checks).map(|(o, c)| serde_json::json!({
            "id": o.id, "template_points": o.template.len(), "mask_pixels": o.mask.iter().filter(|m| **m > 0).count(),
            "mask_iou": c.mask_iou, "residual_mean_mm": c.mean_abs_mm, "residual_worst": c.worst, "flagged_frames": c.flagged_frames,
        })).collect::<Vec<_>>(),
        "segments": segments, "scan_views": b.empty_scene.views.len(),
        "valid_depth_fraction": {"min": valid.iter().cloned().fold(1.0, f64::min), "max": valid.iter().cloned().fold(0.0, f64::max)},
        "complete": draft.complete, "missing": missing,
    }))?;
    if !draft.complete {
        return Err(user(anyhow!(
            "{}: not ready for generate yet: {}",
            args.dir.display(),
            missing.join("; ")
        )));
    }
    Ok(())
}

/// The frames `inspect --png` draws: those asked for, else the first, a
/// third, two thirds and the last, and up to 4 flagged frames (worst first).
fn frames_to_draw(
    n: usize,
    asked: &[usize],
    checks: &[r2rgen::source::check::ObjectCheck],
) -> Vec<usize> {
    if !asked.is_empty() {
        let mut f = asked.to_vec();
        f.sort_unstable();
        f.dedup();
        return f;
    }
    let mut f = vec![0, n / 3, 2 * n / 3, n.saturating_sub(1)];
    let mut flagged: Vec<(usize, f64)> = checks
        .iter()
        .flat_map(|c| {
            c.frames
                .iter()
                .filter(|r| r.flagged)
                .map(|r| (r.frame, r.mean_abs_mm.unwrap_or(f64::MAX)))
        })
        .collect();
    flagged.sort_by(|a, b| b.1.total_cmp(&a.1));
    f.extend(flagged.iter().map(|x| x.0).take(4));
    f.sort_unstable();
    f.dedup();
    f
}

/// `inspect --png DIR`: a picture per frame and residuals.csv.
fn write_pictures(
    dir: &std::path::Path,
    b: &r2rgen::source::Bundle,
    checks: &[r2rgen::source::check::ObjectCheck],
    asked: &[usize],
) -> anyhow::Result<()> {
    use r2rgen::sim::preview;
    use r2rgen::source::check;
    let k = b.setup.camera.profile.intrinsics;
    let n = b.frame_count();
    let np = (k.width * k.height) as usize;
    std::fs::create_dir_all(dir).map_err(|e| user(anyhow!("--png {}: {e}", dir.display())))?;
    let colour_of = |j: usize| preview::ramp(((j as f32 + 1.0) * 0.618_034).fract());
    let spacing: Vec<f32> = b
        .objects
        .iter()
        .map(|o| check::template_spacing_m(&o.template))
        .collect();
    let mut written = Vec::new();
    for f in frames_to_draw(n, asked, checks) {
        let fr = &b.recordings[0].frames[f];
        let mut over = fr.colour.clone();
        // the depth in grey (near light), so the residual's colours stand out
        let near = b.setup.camera.profile.depth_range.min_m;
        let mut resid: Vec<[u8; 3]> = fr
            .depth_mm
            .iter()
            .map(|d| {
                if *d == 0 {
                    [0, 0, 0]
                } else {
                    let t = ((*d as f32 * 0.001 - near) / (2.5 - near)).clamp(0.0, 1.0);
                    let g = (220.0 - 160.0 * t) as u8;
                    [g, g, g]
                }
            })
            .collect();
        let mut masks: Vec<[u8; 3]> = fr
            .colour
            .iter()
            .map(|c| {
                let g = ((c[0] as u32 + c[1] as u32 + c[2] as u32) / 6) as u8;
                [g, g, g]
            })
            .collect();
        for (j, o) in b.objects.iter().enumerate() {
            let c = colour_of(j);
            for (m, px) in o.mask.iter().zip(masks.iter_mut()) {
                if *m > 0 {
                    *px = c;
                }
            }
        }
        for (j, o) in b.objects.iter().enumerate() {
            let z = check::template_depth(&o.template, spacing[j], &o.cam_from_obj[f], &k);
            let c = colour_of(j);
            for i in 0..np {
                if z[i] <= 0.0 {
                    continue;
                }
                over[i] = std::array::from_fn(|q| ((over[i][q] as u16 + c[q] as u16) / 2) as u8);
                let m = fr.depth_mm[i];
                let d = m as f32 * 0.001 - z[i];
                resid[i] = if m == 0 {
                    [128, 128, 128]
                } else if d < -check::OCCLUDED_M {
                    [40, 80, 255]
                } else if d.abs() <= check::AGREE_M {
                    [0, 220, 0]
                } else {
                    [255, 0, 0]
                };
                // the silhouette's outline over the masks
                let (x, y) = (i % k.width as usize, i / k.width as usize);
                let edge = [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)]
                    .iter()
                    .any(|(dx, dy)| {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        xx < 0
                            || yy < 0
                            || xx >= k.width as i64
                            || yy >= k.height as i64
                            || z[(yy * k.width as i64 + xx) as usize] <= 0.0
                    });
                if edge {
                    masks[i] = [255, 255, 255];
                }
            }
        }
        let pic = preview::Picture::side_by_side(&[
            preview::Picture {
                width: k.width,
                height: k.height,
                rgb: over,
            },
            preview::Picture {
                width: k.width,
                height: k.height,
                rgb: resid,
            },
            preview::Picture {
                width: k.width,
                height: k.height,
                rgb: masks,
            },
        ]);
        let p = dir.join(format!("frame_{f:06}.png"));
        pic.write_png(&p)
            .map_err(|e| user(anyhow!("{}: {e}", p.display())))?;
        written.push(p);
    }
    let mut csv = String::from(
        "object,frame,covered_px,measured_px,occluded_px,agree_px,mean_abs_mm,median_mm,flagged\n",
    );
    for c in checks {
        for r in &c.frames {
            let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.3}"));
            csv.push_str(&format!(
                "{},{},{},{},{},{},{},{},{}\n",
                c.id,
                r.frame,
                r.covered_px,
                r.measured_px,
                r.occluded_px,
                r.agree_px,
                opt(r.mean_abs_mm),
                opt(r.median_mm),
                r.flagged as u8
            ));
        }
    }
    let p = dir.join("residuals.csv");
    r2rgen::fsutil::write_atomic(&p, csv.as_bytes())
        .map_err(|e| user(anyhow!("{}: {e}", p.display())))?;
    eprintln!(
        "wrote {} pictures and residuals.csv to {}: left, the templates re-projected over the colour; middle, over the depth \
         (in grey, near light; the templates green within {} mm, red farther off, blue something in front, mid-grey no return); right, frame 0's masks with the re-projection's outline",
        written.len(),
        dir.display(),
        check::AGREE_M * 1000.0
    );
    Ok(())
}
