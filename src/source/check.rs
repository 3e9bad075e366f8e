//! Do the objects' poses and templates agree with what the camera measured?
//! (`r2rgen inspect --png`.) Each template is re-projected with its
//! `cam_from_obj` into the source camera, per frame, and compared with the
//! measured depth pixel by pixel; frame 0's re-projection is compared with
//! the first-frame mask.
//!
//! Per object and frame, over the pixels the re-projected template covers
//! where the camera returned a depth:
//! - `occluded`: the measurement is more than [`OCCLUDED_M`] nearer (the
//!   gripper, another object in front): not evidence against the pose;
//! - the others give the residual `measured − template` (mm): its mean
//!   absolute value and its median. A right pose and calibration leave the
//!   sensor's noise and the template's error (a few mm); a wrong one leaves
//!   centimetres, or the object's pixels showing what lies behind it.
//!
//! A frame is flagged for an object when that mean exceeds the threshold
//! (10 mm by default), or when fewer than [`MIN_SEEN`] of its covered pixels
//! are either occluded or agree (the template sits where the camera sees
//! something else).

use glam::Vec3;
use nalgebra::Isometry3;

use super::Bundle;
use crate::camera::PinholeIntrinsics;
use crate::geom::{NearestNeighbors, PointCloud};

/// A measurement this much nearer than the re-projected template is
/// something in front of the object (metres).
pub const OCCLUDED_M: f32 = 0.02;

/// Pixels within this of the template agree (metres).
pub const AGREE_M: f32 = 0.01;

/// A frame is flagged when fewer than this fraction of the covered pixels
/// agree or are occluded.
pub const MIN_SEEN: f64 = 0.5;

/// The residuals of one object in one frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FrameResidual {
    /// Frame.
    pub frame: usize,
    /// Pixels the re-projected template covers.
    pub covered_px: usize,
    /// Of those, pixels with a measured depth.
    pub measured_px: usize,
    /// Of those, pixels where something is in front ([`OCCLUDED_M`]).
    pub occluded_px: usize,
    /// Of the measured, not occluded pixels, those within [`AGREE_M`].
    pub agree_px: usize,
    /// Mean |measured − template| over the measured, not occluded pixels (mm).
    pub mean_abs_mm: Option<f64>,
    /// Median of measured − template over the same pixels (mm; positive:
    /// the camera sees past where the template is).
    pub median_mm: Option<f64>,
    /// Whether the frame is flagged (see the module doc).
    pub flagged: bool,
}

/// The residuals of one object over the recording.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ObjectCheck {
    /// Object id.
    pub id: u32,
    /// Intersection over union of frame 0's re-projected template and the mask.
    pub mask_iou: f64,
    /// Mean over frames of [`FrameResidual::mean_abs_mm`] (mm).
    pub mean_abs_mm: Option<f64>,
    /// The worst frame's mean and the frame.
    pub worst: Option<(usize, f64)>,
    /// The flagged frames.
    pub flagged_frames: Vec<usize>,
    /// Every frame.
    pub frames: Vec<FrameResidual>,
}

/// The mean spacing of a template's points (metres): the mean nearest
/// distance from up to 2000 of its odd-numbered points to the even-numbered
/// ones, over √2 (half the points are √2 farther apart).
pub fn template_spacing_m(template: &PointCloud) -> f32 {
    let even: Vec<Vec3> = template.xyz.iter().step_by(2).copied().collect();
    let Ok(nn) = NearestNeighbors::build(&even) else {
        return 0.0025;
    };
    let odd: Vec<Vec3> = template.xyz.iter().skip(1).step_by(2).copied().collect();
    let step = (odd.len() / 2000).max(1);
    let (mut sum, mut n) = (0.0f64, 0usize);
    for q in odd.iter().step_by(step) {
        sum += nn.nearest(*q).1 as f64;
        n += 1;
    }
    if n == 0 {
        return 0.0025;
    }
    (sum / n as f64 / std::f64::consts::SQRT_2) as f32
}

/// The depth (metres, row-major, 0 where none) of `template` seen through
/// `k` at `cam_from_obj`: each point splats the nearest depth over its
/// footprint, `ceil(0.6 · spacing · f / z)` pixels around it (at least 1),
/// so a sampled surface renders closed and its back stays hidden.
pub fn template_depth(
    template: &PointCloud,
    spacing_m: f32,
    cam_from_obj: &Isometry3<f64>,
    k: &PinholeIntrinsics,
) -> Vec<f32> {
    let (w, h) = (k.width as i64, k.height as i64);
    let mut z = vec![f32::INFINITY; (w * h) as usize];
    let m = cam_from_obj.to_homogeneous().cast::<f32>();
    let f = k.fx.max(k.fy) as f32;
    for p in &template.xyz {
        let q = m.transform_point(&nalgebra::Point3::new(p.x, p.y, p.z));
        let Some((u, v, d)) = k.project(Vec3::new(q.x, q.y, q.z)) else {
            continue;
        };
        let r = ((0.6 * spacing_m * f / d).ceil() as i64).clamp(1, 12);
        let (uc, vc) = (u.round() as i64, v.round() as i64);
        for y in (vc - r).max(0)..=(vc + r).min(h - 1) {
            for x in (uc - r).max(0)..=(uc + r).min(w - 1) {
                let c = &mut z[(y * w + x) as usize];
                if d < *c {
                    *c = d;
                }
            }
        }
    }
    for c in &mut z {
        if !c.is_finite() {
            *c = 0.0;
        }
    }
    z
}

/// Pixels this near the re-projected silhouette's edge are not compared:
/// there the footprint and the sensor's mixed pixels straddle object and background.
pub const EDGE_PX: i64 = 2;

/// A pixel's residual counts at most this much in the mean (mm): one
/// pixel of the table behind the object is evidence, not 300 mm of it.
pub const CLIP_MM: f64 = 50.0;

/// Compares a rendered template depth (metres) with a measured one
/// (millimetres), both `width` pixels wide, over the rendered pixels at
/// least [`EDGE_PX`] inside the silhouette.
pub fn frame_residual(
    frame: usize,
    rendered_m: &[f32],
    measured_mm: &[u16],
    width: u32,
    flag_mm: f64,
) -> FrameResidual {
    let w = width as i64;
    let h = rendered_m.len() as i64 / w.max(1);
    let inside = |x: i64, y: i64| {
        (y - EDGE_PX..=y + EDGE_PX).all(|yy| {
            (x - EDGE_PX..=x + EDGE_PX).all(|xx| {
                xx >= 0 && yy >= 0 && xx < w && yy < h && rendered_m[(yy * w + xx) as usize] > 0.0
            })
        })
    };
    let mut res = Vec::new();
    let (mut covered, mut measured, mut occluded, mut agree) = (0, 0, 0, 0);
    for (i, (t, m)) in rendered_m.iter().zip(measured_mm).enumerate() {
        if *t <= 0.0 || !inside(i as i64 % w, i as i64 / w) {
            continue;
        }
        covered += 1;
        if *m == 0 {
            continue;
        }
        measured += 1;
        let d = *m as f32 * 0.001 - t;
        if d < -OCCLUDED_M {
            occluded += 1;
            continue;
        }
        if d.abs() <= AGREE_M {
            agree += 1;
        }
        res.push(d as f64 * 1000.0);
    }
    let mean_abs_mm = (!res.is_empty())
        .then(|| res.iter().map(|r| r.abs().min(CLIP_MM)).sum::<f64>() / res.len() as f64);
    let median_mm = (!res.is_empty()).then(|| {
        res.sort_by(f64::total_cmp);
        res[res.len() / 2]
    });
    let seen = (agree + occluded) as f64 / measured.max(1) as f64;
    let flagged = measured > 0 && (mean_abs_mm.is_some_and(|m| m > flag_mm) || seen < MIN_SEEN);
    FrameResidual {
        frame,
        covered_px: covered,
        measured_px: measured,
        occluded_px: occluded,
        agree_px: agree,
        mean_abs_mm,
        median_mm,
        flagged,
    }
}

/// Intersection over union of the pixels set in `a` (depth > 0) and `mask` (> 0).
pub fn silhouette_iou(rendered_m: &[f32], mask: &[u8]) -> f64 {
    let (mut i, mut u) = (0usize, 0usize);
    for (t, m) in rendered_m.iter().zip(mask) {
        let (a, b) = (*t > 0.0, *m > 0);
        i += (a && b) as usize;
        u += (a || b) as usize;
    }
    if u == 0 { 0.0 } else { i as f64 / u as f64 }
}

/// Checks every object of `bundle` against its first recording, frame by
/// frame (see the module doc); frames are flagged above `flag_mm`.
pub fn check_objects(bundle: &Bundle, flag_mm: f64) -> Vec<ObjectCheck> {
    let k = bundle.setup.camera.profile.intrinsics;
    let Some(rec) = bundle.recordings.first() else {
        return Vec::new();
    };
    bundle
        .objects
        .iter()
        .map(|o| {
            let s = template_spacing_m(&o.template);
            let mut frames = Vec::with_capacity(rec.frames.len());
            let mut mask_iou = 0.0;
            for (f, (fr, pose)) in rec.frames.iter().zip(&o.cam_from_obj).enumerate() {
                let z = template_depth(&o.template, s, pose, &k);
                if f == 0 {
                    mask_iou = silhouette_iou(&z, &o.mask);
                }
                frames.push(frame_residual(f, &z, &fr.depth_mm, k.width, flag_mm));
            }
            let means: Vec<(usize, f64)> = frames
                .iter()
                .filter_map(|r| r.mean_abs_mm.map(|m| (r.frame, m)))
                .collect();
            ObjectCheck {
                id: o.id,
                mask_iou,
                mean_abs_mm: (!means.is_empty())
                    .then(|| means.iter().map(|m| m.1).sum::<f64>() / means.len() as f64),
                worst: means.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1)),
                flagged_frames: frames
                    .iter()
                    .filter(|r| r.flagged)
                    .map(|r| r.frame)
                    .collect(),
                frames,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 12 × 12 image with a 7 × 7 square rendered at 1 m over pixels 2..=8.
    fn square() -> Vec<f32> {
        (0..144)
            .map(|i| {
                let (x, y) = (i % 12, i / 12);
                if (2..=8).contains(&x) && (2..=8).contains(&y) {
                    1.0
                } else {
                    0.0
                }
            })
            .collect()
    }

    #[test]
    fn residuals_count_the_silhouettes_inside_split_occluded_and_clip() {
        let r = square();
        // only the 3 × 3 pixels 4..=6 are 2 px inside the 7 × 7 square
        let measured = vec![1000u16; 144];
        let f = frame_residual(5, &r, &measured, 12, 10.0);
        assert_eq!(
            (
                f.frame,
                f.covered_px,
                f.measured_px,
                f.occluded_px,
                f.agree_px
            ),
            (5, 9, 9, 0, 9)
        );
        assert_eq!(
            (f.mean_abs_mm, f.median_mm, f.flagged),
            (Some(0.0), Some(0.0), false)
        );
        // 5 mm behind everywhere, one pixel 25 mm in front (the gripper), one without a return
        let mut m = vec![1005u16; 144];
        m[5 * 12 + 5] = 975;
        m[4 * 12 + 4] = 0;
        let f = frame_residual(0, &r, &m, 12, 10.0);
        assert_eq!(
            (f.covered_px, f.measured_px, f.occluded_px, f.agree_px),
            (9, 8, 1, 7)
        );
        assert!(
            (f.mean_abs_mm.unwrap() - 5.0).abs() < 1e-3
                && (f.median_mm.unwrap() - 5.0).abs() < 1e-3
        );
        assert!(!f.flagged);
        // 19 mm in front is not occluded: it counts, and is off
        let f = frame_residual(0, &r, &vec![981u16; 144], 12, 10.0);
        assert_eq!((f.occluded_px, f.agree_px), (0, 0));
        assert!(
            (f.mean_abs_mm.unwrap() - 19.0).abs() < 1e-3
                && (f.median_mm.unwrap() + 19.0).abs() < 1e-3
        );
        assert!(f.flagged);
        // the table 1 m behind: each pixel counts 50 mm in the mean, and the frame is flagged
        let f = frame_residual(0, &r, &vec![2000u16; 144], 12, 60.0);
        assert!((f.mean_abs_mm.unwrap() - CLIP_MM).abs() < 1e-9, "{f:?}");
        assert!((f.median_mm.unwrap() - 1000.0).abs() < 1e-3);
        assert!(f.flagged, "under half agree, over any --flag-mm");
        // the threshold: 5 mm off passes at 10 and is flagged at 4
        assert!(frame_residual(0, &r, &vec![1005u16; 144], 12, 4.0).flagged);
        // all occluded: nothing to judge, not flagged
        let f = frame_residual(0, &r, &vec![500u16; 144], 12, 10.0);
        assert_eq!((f.occluded_px, f.mean_abs_mm, f.flagged), (9, None, false));
        // no returns at all: not flagged
        assert!(!frame_residual(0, &r, &vec![0u16; 144], 12, 10.0).flagged);
    }

    #[test]
    fn the_silhouette_iou_and_a_rendered_template() {
        let r = square();
        let mask: Vec<u8> = r.iter().map(|z| if *z > 0.0 { 255 } else { 0 }).collect();
        assert_eq!(silhouette_iou(&r, &mask), 1.0);
        let mut half = mask.clone();
        for (i, m) in half.iter_mut().enumerate() {
            if i % 12 > 5 {
                *m = 0;
            }
        }
        // columns 2..=5 of 2..=8: 28 of 49
        assert!((silhouette_iou(&r, &half) - 28.0 / 49.0).abs() < 1e-12);
        assert_eq!(silhouette_iou(&[0.0; 4], &[0; 4]), 0.0);
        // a 10 cm square of points 2.5 mm apart at 1 m in front of a 100 px focal length,
        // and a second layer 5 cm behind it: the front one is what renders
        let k = PinholeIntrinsics {
            width: 40,
            height: 40,
            fx: 100.0,
            fy: 100.0,
            cx: 19.5,
            cy: 19.5,
        };
        let mut pts = Vec::new();
        for z in [0.0f32, 0.05] {
            for i in 0..=40 {
                for j in 0..=40 {
                    pts.push(Vec3::new(
                        -0.05 + i as f32 * 0.0025,
                        -0.05 + j as f32 * 0.0025,
                        z,
                    ));
                }
            }
        }
        let t = PointCloud::from_xyz(pts);
        let s = template_spacing_m(&t);
        assert!((0.0015..0.0035).contains(&s), "{s}");
        let pose = Isometry3::translation(0.0, 0.0, 1.0);
        let z = template_depth(&t, s, &pose, &k);
        // 10 cm at 1 m is 10 px: u 14.5 ..= 24.5, rounded to 15 ..= 25, and 1 px around each
        let on: Vec<usize> = (0..1600).filter(|i| z[*i] > 0.0).collect();
        assert!(
            on.iter().all(|i| (z[*i] - 1.0).abs() < 1e-6),
            "the front layer wins"
        );
        let xs: Vec<usize> = on.iter().map(|i| i % 40).collect();
        assert_eq!(
            (*xs.iter().min().unwrap(), *xs.iter().max().unwrap()),
            (14, 26)
        );
        // behind the camera: nothing
        let z = template_depth(&t, s, &Isometry3::translation(0.0, 0.0, -1.0), &k);
        assert!(z.iter().all(|v| *v == 0.0));
    }
}
