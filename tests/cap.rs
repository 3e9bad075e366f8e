//! Camera-aware processing against a reference written from its
//! definition (`camera/process.rs`'s documentation and DESIGN.md), not from
//! its code: every point is projected to its nearest pixel centre, every
//! point covers the `(2H+1)²` square around its pixel (`H` the patch radius,
//! or its footprint `ceil(0.5 · spacing · f / z)` where that is wider, at
//! most 12 px beyond the patch), a point is hidden when a point nearer by
//! more than the margin covers its pixel, then the shrink rectangle, the
//! near/far crop, the first point of every `floor(p / voxel)` cell (non-finite
//! points dropped), and
//! exactly N points. The processor's faster paths (separable minimum
//! filter, static prefix, the static environment's per-frame update, the
//! live frame's fused pass) must give the reference's answer bit for bit on
//! small random scenes built to reach every case.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;

use glam::Vec3;
use r2rgen::camera::{
    CameraAwareProcessor, CapSteps, DepthImage, DepthRange, DepthUnprojector, FillMode,
    PinholeIntrinsics, PixelRect, ProcessingConfig, StaticEnvFrame, StaticPrefix, xyzrgb_rows,
};
use r2rgen::geom::{PointCloud, Rgb};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A small camera, so the reference's per-point squares stay cheap.
const K: PinholeIntrinsics = PinholeIntrinsics {
    width: 96,
    height: 80,
    fx: 71.3,
    fy: 70.8,
    cx: 47.6,
    cy: 39.3,
};

/// The largest footprint beyond the patch (px), as documented on
/// `CameraAwareProcessor::view_frustum` and `set_point_spacing`.
const MAX_FOOTPRINT_PX: usize = 12;

/// What the caller declared about the points' sample spacing.
#[derive(Debug, Clone, Copy)]
struct Declared<'a> {
    /// `set_point_spacing` (metres).
    spacing: Option<f32>,
    /// Leading points of a static prefix in effect (0: none).
    prefix: usize,
    /// `set_prefix_spacing` (metres, per prefix point).
    prefix_spacing: Option<&'a [f32]>,
}

impl Declared<'_> {
    const NONE: Declared<'static> = Declared {
        spacing: None,
        prefix: 0,
        prefix_spacing: None,
    };

    /// The spacing point `j` covers its footprint with: its prefix entry
    /// (a non-positive or NaN entry: the patch alone), else the declared one.
    fn of(&self, j: usize) -> Option<f32> {
        if j < self.prefix
            && let Some(&s) = self.prefix_spacing.and_then(|ps| ps.get(j))
        {
            return (s > 0.0).then_some(s);
        }
        self.spacing.filter(|s| s.is_finite() && *s > 0.0)
    }
}

/// The reference's answer: the kept input indices (ascending) and the
/// voxel grid's points with their colours.
#[derive(Debug)]
struct Reference {
    kept: Vec<u32>,
    dense: PointCloud,
    voxels: PointCloud,
    /// Points with a pixel that the z-buffer hid.
    hidden: usize,
    /// Of those, the ones the patches alone (no footprints) would not hide.
    hidden_by_footprint: usize,
    /// Points in the image dropped for lying outside the shrink rectangle.
    outside_rect: usize,
    /// Points that passed every other test and fell to the near/far crop.
    out_of_range: usize,
}

fn reference(
    k: &PinholeIntrinsics,
    cfg: &ProcessingConfig,
    steps: CapSteps,
    declared: Declared,
    points: &PointCloud,
) -> Reference {
    let (w, h) = (k.width as usize, k.height as usize);
    let r = cfg.zbuffer_radius_px as usize;
    let f = k.fx.max(k.fy) as f32;
    let pixel: Vec<Option<(usize, usize)>> = points
        .xyz
        .iter()
        .map(|p| {
            k.project_to_pixel(*p)
                .filter(|_| p.is_finite())
                .map(|(u, v, _)| (u as usize, v as usize))
        })
        .collect();
    // the nearest depth covering each pixel: with footprints, and patches alone
    let mut cover = vec![f32::INFINITY; w * h];
    let mut cover_patch = vec![f32::INFINITY; w * h];
    for (j, (p, px)) in points.xyz.iter().zip(&pixel).enumerate() {
        let Some((u, v)) = *px else { continue };
        let half = match declared.of(j) {
            Some(s) => ((0.5 * s * f / p.z).ceil() as usize).clamp(r, r + MAX_FOOTPRINT_PX),
            None => r,
        };
        for (img, hw) in [(&mut cover, half), (&mut cover_patch, r)] {
            for vv in v.saturating_sub(hw)..=(v + hw).min(h - 1) {
                for uu in u.saturating_sub(hw)..=(u + hw).min(w - 1) {
                    let c = &mut img[vv * w + uu];
                    *c = c.min(p.z);
                }
            }
        }
    }
    let rect = match (steps.fill, cfg.fill) {
        (true, FillMode::Shrink) => cfg.shrink,
        _ => None,
    };
    let grey: Rgb = [128; 3];
    let rgb = |j: usize| points.rgb.as_ref().map_or(grey, |c| c[j]);
    let mut out = Reference {
        kept: Vec::new(),
        dense: PointCloud::with_capacity(0, true),
        voxels: PointCloud::with_capacity(0, true),
        hidden: 0,
        hidden_by_footprint: 0,
        outside_rect: 0,
        out_of_range: 0,
    };
    for (j, (p, px)) in points.xyz.iter().zip(&pixel).enumerate() {
        let passes = match *px {
            None => !steps.crop,
            Some((u, v)) => {
                let i = v * w + u;
                let hidden = steps.zbuffer && p.z > cover[i] + cfg.zbuffer_margin_m;
                if hidden {
                    out.hidden += 1;
                    if p.z <= cover_patch[i] + cfg.zbuffer_margin_m {
                        out.hidden_by_footprint += 1;
                    }
                }
                // [u0, u1) × [v0, v1), written out (not `PixelRect::contains`, under test)
                let (u, v) = (u as u32, v as u32);
                let inside = rect.is_none_or(|r| u >= r.u0 && u < r.u1 && v >= r.v0 && v < r.v1);
                if !hidden && !inside {
                    out.outside_rect += 1;
                }
                !hidden && inside
            }
        };
        if !passes {
            continue;
        }
        if p.z >= cfg.near_m && p.z <= cfg.far_m {
            out.kept.push(j as u32);
            out.dense.push(*p, Some(rgb(j)));
        } else {
            out.out_of_range += 1;
        }
    }
    let inv = 1.0 / cfg.voxel_m;
    let mut seen = HashSet::new();
    for (p, c) in out.dense.xyz.iter().zip(out.dense.rgb.as_ref().unwrap()) {
        let cell = (
            (p.x * inv).floor() as i32,
            (p.y * inv).floor() as i32,
            (p.z * inv).floor() as i32,
        );
        // the voxel grid drops non-finite points (a NaN x passes the
        // near/far crop with the crop step off)
        if p.is_finite() && seen.insert(cell) {
            out.voxels.push(*p, Some(*c));
        }
    }
    out
}

/// iDP3's sampling rule on the voxels: `n` distinct voxels when there are
/// that many, else every voxel once and black origins up to `n`.
fn check_sample(out: &PointCloud, voxels: &PointCloud, n: usize, what: &str) {
    assert_eq!(out.len(), n, "{what}: output size");
    let orgb = out.rgb.as_ref().expect("coloured output");
    assert_eq!(orgb.len(), n, "{what}: colours");
    let vrgb = voxels.rgb.as_ref().unwrap();
    let index: HashMap<[u32; 3], usize> = voxels
        .xyz
        .iter()
        .enumerate()
        .map(|(i, p)| ([p.x.to_bits(), p.y.to_bits(), p.z.to_bits()], i))
        .collect();
    let mut taken = vec![false; voxels.len()];
    let mut padding = 0;
    for (p, c) in out.xyz.iter().zip(orgb) {
        if *p == Vec3::ZERO && *c == [0; 3] && voxels.len() < n {
            padding += 1;
            continue;
        }
        let i = *index
            .get(&[p.x.to_bits(), p.y.to_bits(), p.z.to_bits()])
            .unwrap_or_else(|| panic!("{what}: {p} is not a voxel"));
        assert_eq!(*c, vrgb[i], "{what}: colour of {p}");
        assert!(!taken[i], "{what}: voxel {i} taken twice");
        taken[i] = true;
    }
    assert_eq!(padding, n.saturating_sub(voxels.len()), "{what}: padding");
}

/// Asserts two clouds are equal, bit for bit, naming the first difference
/// (the clouds themselves are too long to print).
fn assert_same(got: &PointCloud, want: &PointCloud, what: &str) {
    let bits = |p: &Vec3| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
    let first = (0..got.len().min(want.len())).find(|&i| {
        bits(&got.xyz[i]) != bits(&want.xyz[i])
            || got.rgb.as_ref().map(|c| c[i]) != want.rgb.as_ref().map(|c| c[i])
    });
    if let Some(i) = first {
        panic!(
            "{what}: point {i} of {} (want {}) is {} {:?}, want {} {:?}",
            got.len(),
            want.len(),
            got.xyz[i],
            got.rgb.as_ref().map(|c| c[i]),
            want.xyz[i],
            want.rgb.as_ref().map(|c| c[i]),
        );
    }
    assert_eq!(got.len(), want.len(), "{what}: length");
    assert_eq!(got.rgb.is_some(), want.rgb.is_some(), "{what}: colours");
}

/// Asserts two index lists are equal, naming the first difference.
fn assert_same_indices(got: &[u32], want: &[u32], what: &str) {
    if let Some(i) = (0..got.len().min(want.len())).find(|&i| got[i] != want[i]) {
        panic!(
            "{what}: entry {i} of {} (want {}) is {}, want {}",
            got.len(),
            want.len(),
            got[i],
            want[i]
        );
    }
    assert_eq!(got.len(), want.len(), "{what}: length");
}

/// Asserts the processor's last call gave the reference's answer.
fn assert_matches(p: &CameraAwareProcessor, want: &Reference, out: &PointCloud, what: &str) {
    assert_same_indices(
        p.last_kept_indices(),
        &want.kept,
        &format!("{what}: kept indices"),
    );
    assert_same(
        p.last_cropped(),
        &want.dense,
        &format!("{what}: dense cloud"),
    );
    assert_same(p.last_voxels(), &want.voxels, &format!("{what}: voxels"));
    assert_eq!(
        p.last_voxel_count(),
        want.voxels.len(),
        "{what}: voxel count"
    );
    check_sample(out, &want.voxels, p.config().points, what);
}

/// The last call's timings: two parts of the call's `wall` seconds, each
/// above zero, as any work measured by a monotonic clock is (a larger lower
/// bound would be flaky on a loaded machine).
fn check_timings(p: &CameraAwareProcessor, wall: f64, what: &str) {
    let t = p.timings();
    assert!(
        t.cap_s > 0.0 && t.downsample_s > 0.0 && t.cap_s + t.downsample_s <= wall,
        "{what}: {t:?} in {wall} s"
    );
}

/// Surface samples of the axis-aligned box `[lo, hi]` (optical frame),
/// `step` apart, coloured `rgb`.
fn box_samples(lo: Vec3, hi: Vec3, step: f32, rgb: Rgb, out: &mut PointCloud) {
    let n = ((hi - lo) / step).ceil().as_uvec3() + 1;
    for a in 0..n.x {
        for b in 0..n.y {
            for c in 0..n.z {
                let on_face =
                    a == 0 || b == 0 || c == 0 || a == n.x - 1 || b == n.y - 1 || c == n.z - 1;
                if on_face {
                    let t = Vec3::new(a as f32, b as f32, c as f32) * step;
                    out.push((lo + t).min(hi), Some(rgb));
                }
            }
        }
    }
}

/// A static environment: a floor rising away from the camera and a back
/// wall, 1 cm apart, plus points off the image, behind the camera and not
/// finite.
fn environment(rng: &mut ChaCha8Rng) -> PointCloud {
    let mut env = PointCloud::with_capacity(0, true);
    for a in 0..110 {
        for b in 0..40 {
            let x = -0.8 + a as f32 * 0.0146;
            let z = 0.6 + b as f32 * 0.035;
            let y = 0.45 - 0.2 * (z - 0.6) + rng.random_range(-0.002..0.002);
            env.push(Vec3::new(x, y, z), Some([a as u8, b as u8, 40]));
        }
    }
    for a in 0..90 {
        for b in 0..70 {
            let p = Vec3::new(-1.2 + a as f32 * 0.027, -1.0 + b as f32 * 0.021, 2.05);
            env.push(p, Some([200, a as u8, b as u8]));
        }
    }
    for p in [
        Vec3::new(0.0, 0.0, -1.0),
        Vec3::new(5.0, 0.0, 1.0),
        Vec3::new(0.0, -9.0, 1.0),
        Vec3::new(f32::NAN, 0.0, 1.0),
        Vec3::new(0.0, 0.0, f32::INFINITY),
        Vec3::new(0.0, 0.0, 0.0),
    ] {
        env.push(p, Some([1, 2, 3]));
    }
    env
}

/// The frame's moving part: two boxes, a near "gripper" (some of it nearer
/// than the near crop), and loose points spread over the view.
fn dynamic(rng: &mut ChaCha8Rng) -> PointCloud {
    let mut d = PointCloud::with_capacity(0, true);
    for _ in 0..2 {
        let c = Vec3::new(
            rng.random_range(-0.3..0.3),
            rng.random_range(-0.2..0.25),
            rng.random_range(0.7..1.3),
        );
        let half = Vec3::new(
            rng.random_range(0.03..0.08),
            rng.random_range(0.03..0.08),
            rng.random_range(0.03..0.06),
        );
        let rgb = [rng.random(), rng.random(), rng.random()];
        box_samples(c - half, c + half, 0.012, rgb, &mut d);
    }
    let g = Vec3::new(
        rng.random_range(-0.05..0.05),
        rng.random_range(-0.05..0.05),
        0.0,
    );
    box_samples(
        g + Vec3::new(-0.04, 0.02, 0.08),
        g + Vec3::new(0.04, 0.05, 0.2),
        0.012,
        [250, 250, 0],
        &mut d,
    );
    for _ in 0..400 {
        let z = rng.random_range(0.05..2.3);
        let p = Vec3::new(
            rng.random_range(-0.75..0.75) * z,
            rng.random_range(-0.65..0.65) * z,
            z,
        );
        d.push(p, Some([rng.random(), 7, 7]));
    }
    d
}

/// Every combination of the three CAP steps.
fn all_steps() -> impl Iterator<Item = CapSteps> {
    (0..8u8).map(|b| CapSteps {
        crop: b & 1 != 0,
        zbuffer: b & 2 != 0,
        fill: b & 4 != 0,
    })
}

/// The processing settings the tests run: radii 0-3, margins, the shrink
/// rectangle or none, expand fill (which leaves the rectangle unused),
/// coarse and fine voxels, N above and below the voxel count.
fn configs() -> Vec<(&'static str, ProcessingConfig)> {
    let rect = PixelRect {
        u0: 9,
        v0: 6,
        u1: 81,
        v1: 71,
    };
    let base = ProcessingConfig {
        zbuffer_radius_px: 2,
        zbuffer_radius_range: [0, 8],
        zbuffer_margin_m: 0.0105,
        fill: FillMode::Shrink,
        shrink: Some(rect),
        near_m: 0.15,
        far_m: 1.9,
        voxel_m: 0.005,
        points: 512,
    };
    vec![
        ("default", base.clone()),
        (
            "per-pixel z-buffer, no margin, whole image",
            ProcessingConfig {
                zbuffer_radius_px: 0,
                zbuffer_margin_m: 0.0,
                shrink: None,
                ..base.clone()
            },
        ),
        (
            "radius 1, wide margin, coarse voxels, more points than voxels",
            ProcessingConfig {
                zbuffer_radius_px: 1,
                zbuffer_margin_m: 0.05,
                voxel_m: 0.03,
                points: 4096,
                ..base.clone()
            },
        ),
        (
            "radius 3, expand fill",
            ProcessingConfig {
                zbuffer_radius_px: 3,
                fill: FillMode::Expand,
                far_m: 2.2,
                ..base.clone()
            },
        ),
        (
            "a rectangle at the image's corner",
            ProcessingConfig {
                shrink: Some(PixelRect {
                    u0: 0,
                    v0: 0,
                    u1: 50,
                    v1: 41,
                }),
                near_m: 0.5,
                ..base
            },
        ),
    ]
}

#[test]
fn processing_points_equals_its_definition_for_every_setting_and_step() {
    let mut rng = ChaCha8Rng::seed_from_u64(71);
    let scenes: Vec<PointCloud> = (0..3)
        .map(|_| {
            let mut s = environment(&mut rng);
            s.extend_from(&dynamic(&mut rng), [0; 3]);
            s
        })
        .collect();
    // an uncoloured scene takes grey
    let mut grey = scenes[0].clone();
    grey.rgb = None;
    let (mut hidden, mut by_footprint, mut outside, mut out_of_range) = (0, 0, 0, 0);
    let mut short = 0;
    for (name, cfg) in configs() {
        // one processor per setting over every scene and step: what a call
        // leaves behind must not change the next
        let mut p = CameraAwareProcessor::new(K, cfg.clone()).unwrap();
        p.set_keep_dense(true);
        for (s, scene) in scenes.iter().chain([&grey]).enumerate() {
            for steps in all_steps() {
                // and, on the first scene, spacings that are not a
                // positive number, which declare nothing
                let odd = [Some(0.0), Some(-0.01), Some(f32::INFINITY), Some(f32::NAN)];
                let odd = odd.iter().take(if s == 0 { odd.len() } else { 0 });
                for &spacing in [None, Some(0.012), Some(0.03)].iter().chain(odd) {
                    p.set_point_spacing(spacing);
                    let declared = Declared {
                        spacing,
                        ..Declared::NONE
                    };
                    let mut out = PointCloud::new();
                    p.process_points(scene, steps, s as u64, &mut out).unwrap();
                    let want = reference(&K, &cfg, steps, declared, scene);
                    let what = format!("{name}, scene {s}, {steps:?}, spacing {spacing:?}");
                    assert_matches(&p, &want, &out, &what);
                    assert!(p.last_static_env().is_none(), "{what}: no prefix declared");
                    hidden += want.hidden;
                    by_footprint += want.hidden_by_footprint;
                    outside += want.outside_rect;
                    out_of_range += want.out_of_range;
                    short += usize::from(want.voxels.len() < cfg.points);
                }
            }
        }
    }
    // every case was reached, and not by a handful of points
    eprintln!(
        "hidden {hidden} (by footprints only {by_footprint}), outside the rectangle {outside}, \
         near/far {out_of_range}, padded outputs {short}"
    );
    assert!(hidden > 10_000, "hidden {hidden}");
    assert!(
        by_footprint > 1_000,
        "hidden by footprints only {by_footprint}"
    );
    assert!(outside > 10_000, "outside the rectangle {outside}");
    assert!(out_of_range > 10_000, "near/far {out_of_range}");
    assert!(short > 10, "padded outputs {short}");
}

/// One frame of a run under a static prefix.
struct Frame<'a> {
    /// Which environment leads the scene.
    env: usize,
    /// The static prefix's version.
    version: u64,
    /// `set_point_spacing`.
    spacing: Option<f32>,
    /// `set_prefix_spacing`.
    prefix_spacing: Option<&'a Arc<[f32]>>,
    steps: CapSteps,
}

#[test]
fn a_static_prefix_and_its_spacing_over_frames_equal_the_definition() {
    let mut rng = ChaCha8Rng::seed_from_u64(72);
    let envs = [environment(&mut rng), {
        // the camera moved: the same number of points, elsewhere
        let mut e = environment(&mut rng);
        e.xyz.iter_mut().for_each(|p| p.z -= 0.25);
        e
    }];
    let n_env = envs[0].len();
    // per-point spacing of the prefix: ordinary, wide near the camera's
    // left, the patch alone (0, negative, NaN), and shorter than the prefix
    let spacing_a: Arc<[f32]> = (0..n_env)
        .map(|j| match j % 7 {
            0 => 0.0,
            1 => -0.01,
            2 => f32::NAN,
            3 => 0.05,
            _ => 0.01,
        })
        .collect();
    let spacing_b: Arc<[f32]> = (0..n_env / 2)
        .map(|j| 0.02 + (j % 3) as f32 * 0.01)
        .collect();
    // the static environment's path keys voxel cells within ±2^20
    // (static_env.rs): a voxel whose cells at the far plane stay within a
    // third of that takes it, one beyond the range does not
    let base = configs().remove(0).1;
    let fine = |cells: f32| ProcessingConfig {
        voxel_m: base.far_m / cells,
        ..base.clone()
    };
    let settings = configs().into_iter().map(|(n, c)| (n, c, 9)).chain([
        (
            "voxel cells within a third of the keys' range",
            fine(349_525.0),
            9,
        ),
        ("voxel cells beyond the keys' range", fine(1_100_000.0), 0),
    ]);
    for (name, cfg, fast_expected) in settings {
        let mut p = CameraAwareProcessor::new(K, cfg.clone()).unwrap();
        p.set_keep_dense(true);
        // the same frames without the dense cloud's points: the same answer otherwise
        let mut lean = CameraAwareProcessor::new(K, cfg.clone()).unwrap();
        let mut fast_frames = 0;
        let all = CapSteps::default();
        let no_fill = CapSteps { fill: false, ..all };
        let no_zbuffer = CapSteps {
            zbuffer: false,
            ..all
        };
        let no_crop = CapSteps { crop: false, ..all };
        let (a, b) = (Some(&spacing_a), Some(&spacing_b));
        let frame = |env, version, spacing, prefix_spacing, steps| Frame {
            env,
            version,
            spacing,
            prefix_spacing,
            steps,
        };
        let plan = [
            frame(0, 1, None, None, all),
            frame(0, 1, None, None, all),
            frame(0, 1, None, None, all),
            // a new spacing under the same version must be taken up
            frame(0, 1, Some(0.012), None, all),
            frame(0, 1, Some(0.012), None, all),
            frame(0, 1, Some(0.012), a, all),
            frame(0, 1, Some(0.012), a, all),
            frame(0, 1, None, b, all),
            frame(0, 1, None, b, all),
            // other steps under the same version
            frame(0, 1, None, b, no_fill),
            frame(0, 1, None, b, no_fill),
            frame(0, 1, None, None, no_zbuffer),
            frame(0, 1, None, None, no_crop),
            // the camera moves, then comes back under a new version
            frame(1, 2, Some(0.012), None, all),
            frame(1, 2, Some(0.012), None, all),
            frame(1, 2, Some(0.012), None, all),
            frame(0, 3, None, a, all),
            frame(0, 3, None, a, all),
        ];
        let mut last_ps: Option<&Arc<[f32]>> = None;
        for (f, fr) in plan.iter().enumerate() {
            let (e, version, spacing, ps, steps) =
                (fr.env, fr.version, fr.spacing, fr.prefix_spacing, fr.steps);
            let mut scene = envs[e].clone();
            scene.extend_from(&dynamic(&mut rng), [0; 3]);
            for q in [&mut p, &mut lean] {
                q.set_static_prefix(Some(StaticPrefix {
                    version,
                    len: n_env,
                }));
                q.set_point_spacing(spacing);
            }
            if f == 0 || ps.map(Arc::as_ptr) != last_ps.map(Arc::as_ptr) {
                p.set_prefix_spacing(ps.cloned());
                lean.set_prefix_spacing(ps.cloned());
                last_ps = ps;
            }
            let declared = Declared {
                spacing,
                prefix: n_env,
                prefix_spacing: ps.map(|s| &s[..]),
            };
            let mut out = PointCloud::new();
            let t0 = std::time::Instant::now();
            p.process_points(&scene, steps, f as u64, &mut out).unwrap();
            check_timings(
                &p,
                t0.elapsed().as_secs_f64(),
                &format!("{name}, frame {f}"),
            );
            let want = reference(&K, &cfg, steps, declared, &scene);
            let what = format!("{name}, frame {f}, env {e} v{version}, {steps:?}");
            assert_matches(&p, &want, &out, &what);
            let mut lean_out = PointCloud::new();
            lean.process_points(&scene, steps, f as u64, &mut lean_out)
                .unwrap();
            assert_eq!(lean_out, out, "{what}: lean output");
            assert_eq!(
                lean.last_kept_indices(),
                p.last_kept_indices(),
                "{what}: lean kept indices"
            );
            assert_eq!(lean.last_voxels(), p.last_voxels(), "{what}: lean voxels");
            assert_eq!(
                lean.last_static_env(),
                p.last_static_env(),
                "{what}: lean path"
            );
            assert!(lean.last_cropped().is_empty(), "{what}: lean dense points");
            if let Some(env) = p.last_static_env() {
                fast_frames += 1;
                assert!(
                    env.hidden <= want.hidden,
                    "{what}: {env:?} hides more than all"
                );
            }
        }
        // the static environment's own path ran from each key's second
        // frame on, with the z-buffer and crop steps on: 9 of the plan's
        // frames (none beyond the keys' range)
        assert_eq!(
            fast_frames, fast_expected,
            "{name}: frames on the fast path"
        );
    }
}

#[test]
fn the_static_path_keys_voxels_only_when_every_kept_cell_is_in_their_range() {
    // the static environment's path keys a voxel by its cells, each within
    // ±(2^20 - 2) (static_env.rs); where the crop keeps a point beyond that,
    // the path must not run. Wide cameras with their principal point far
    // off centre see up to 1.9 times their depth sideways: at 600k-700k
    // cells to the far plane, their far corners lie beyond the range
    let max_cell = f64::from((1 << 20) - 2);
    let camera = |fx, fy, cx, cy| PinholeIntrinsics {
        width: 96,
        height: 80,
        fx,
        fy,
        cx,
        cy,
    };
    let wide_x = camera(45.5, 120.0, 86.0, 40.0);
    let wide_y = camera(120.0, 38.6, 48.0, 75.0);
    let base = ProcessingConfig {
        voxel_m: 1.0,
        ..configs().remove(1).1
    };
    let cells = |c: f32| ProcessingConfig {
        voxel_m: base.far_m / c,
        ..base.clone()
    };
    let cases = [
        (wide_x, cells(700_000.0), false),
        (wide_y, cells(600_000.0), false),
        // and a depth where even these corners stay inside: the path runs
        (wide_x, cells(100_000.0), true),
        (wide_y, cells(100_000.0), true),
        (K, cells(349_525.0), true),
    ];
    for (n, (k, cfg, runs)) in cases.into_iter().enumerate() {
        // the far plane seen through every third pixel
        let mut env = PointCloud::with_capacity(0, true);
        for (v, u) in (0..k.height)
            .step_by(3)
            .flat_map(|v| (0..k.width).step_by(3).map(move |u| (v, u)))
        {
            let z = 0.999 * cfg.far_m;
            let x = (u as f32 - k.cx as f32) / k.fx as f32 * z;
            let y = (v as f32 - k.cy as f32) / k.fy as f32 * z;
            env.push(Vec3::new(x, y, z), Some([1, 2, 3]));
        }
        let mut p = CameraAwareProcessor::new(k, cfg.clone()).unwrap();
        p.set_keep_dense(true);
        p.set_static_prefix(Some(StaticPrefix {
            version: 1,
            len: env.len(),
        }));
        let mut out = PointCloud::new();
        for f in 0..2 {
            p.process_points(&env, CapSteps::default(), f, &mut out)
                .unwrap();
        }
        let inv = 1.0 / f64::from(cfg.voxel_m);
        let widest = p
            .last_cropped()
            .xyz
            .iter()
            .flat_map(|q| q.to_array())
            .map(|c| (f64::from(c) * inv).floor().abs())
            .fold(0.0, f64::max);
        let what = format!("case {n}: widest kept cell {widest}");
        assert_eq!(widest > max_cell, !runs, "{what}");
        assert_eq!(p.last_static_env().is_some(), runs, "{what}");
    }
}

/// A compact box moving across the view in front of the static
/// environment: the tiles it writes lie away from the image's edges and
/// move from frame to frame, so each frame must restore the last one's
/// z-buffer, filter only its own tiles (their left and top columns
/// included) and re-test the candidates there. The loose points of
/// [`dynamic`] mark every tile, which these frames avoid.
#[test]
fn a_compact_box_moving_over_a_static_prefix_equals_the_definition() {
    let mut rng = ChaCha8Rng::seed_from_u64(74);
    let mut env = environment(&mut rng);
    // and a wall inside the far crop: the floor mostly hides itself, and
    // the default rectangle leaves out its nearest rows
    for a in 0..100 {
        for b in 0..65 {
            let p = Vec3::new(-1.0 + a as f32 * 0.02, -0.8 + b as f32 * 0.02, 1.5);
            env.push(p, Some([a as u8, b as u8, 99]));
        }
    }
    let n_env = env.len();
    for (name, cfg) in configs() {
        let mut hidden_frames = 0;
        let inv = 1.0 / cfg.voxel_m;
        let cell = |p: Vec3| {
            (
                (p.x * inv).floor() as i32,
                (p.y * inv).floor() as i32,
                (p.z * inv).floor() as i32,
            )
        };
        for spacing in [None, Some(0.012)] {
            let mut p = CameraAwareProcessor::new(K, cfg.clone()).unwrap();
            p.set_keep_dense(true);
            p.set_point_spacing(spacing);
            let mut fast_frames = 0;
            // the candidates: what passes every step against the environment alone
            let declared = Declared {
                spacing,
                prefix: n_env,
                prefix_spacing: None,
            };
            let alone = reference(&K, &cfg, CapSteps::default(), declared, &env).kept;
            // low and high in the view, from left to right, then back,
            // then gone (the corner rectangle holds the high ones)
            let centres = [
                Vec3::new(-0.2, 0.29, 0.7),
                Vec3::new(-0.1, 0.0, 0.7),
                Vec3::new(0.0, -0.05, 0.68),
                Vec3::new(0.12, 0.29, 0.7),
                Vec3::new(0.25, 0.3, 0.72),
                Vec3::new(-0.05, -0.08, 0.8),
                // over the image's top edge, away from its left: dirty runs in row 0
                // that do not start at column 0
                Vec3::new(0.1, -0.36, 0.7),
                Vec3::new(-0.08, 0.28, 0.7),
            ];
            for (f, c) in centres.iter().copied().map(Some).chain([None]).enumerate() {
                let mut scene = env.clone();
                if let Some(c) = c {
                    let mut d = PointCloud::with_capacity(0, true);
                    let half = Vec3::new(0.05, 0.04, 0.03);
                    box_samples(c - half, c + half, 0.012, [9, 90, 200], &mut d);
                    // the box lies inside the image, clear of the left tiles, and
                    // of the top ones but in the frame meant to cross them
                    let (u, v) = (
                        K.fx * (c.x / c.z) as f64 + K.cx,
                        K.fy * (c.y / c.z) as f64 + K.cy,
                    );
                    let top = c.y < -0.3;
                    assert!(u > 20.0 && u < 80.0, "frame {f}: ({u}, {v})");
                    assert!(
                        if top { v < 5.0 } else { v > 20.0 },
                        "frame {f}: ({u}, {v})"
                    );
                    scene.extend_from(&d, [0; 3]);
                }
                p.set_static_prefix(Some(StaticPrefix {
                    version: 1,
                    len: n_env,
                }));
                let mut out = PointCloud::new();
                p.process_points(&scene, CapSteps::default(), f as u64, &mut out)
                    .unwrap();
                let want = reference(&K, &cfg, CapSteps::default(), declared, &scene);
                let what = format!("{name}, spacing {spacing:?}, frame {f}");
                assert_matches(&p, &want, &out, &what);
                if let Some(e) = p.last_static_env() {
                    fast_frames += 1;
                    hidden_frames += (e.hidden > 0) as usize;
                    // its counts: candidates the box hid; voxels whose first
                    // candidate it hid, passed on to a later visible one or
                    // left with none
                    let visible: HashSet<u32> = want.kept.iter().copied().collect();
                    let mut first = HashMap::new();
                    let mut some_visible = HashSet::new();
                    for &j in &alone {
                        let c = cell(env.xyz[j as usize]);
                        first.entry(c).or_insert(j);
                        if visible.contains(&j) {
                            some_visible.insert(c);
                        }
                    }
                    let hidden_first = first.iter().filter(|(_, j)| !visible.contains(j));
                    let passed_on = hidden_first
                        .clone()
                        .filter(|(c, _)| some_visible.contains(*c));
                    let counts = StaticEnvFrame {
                        hidden: alone.iter().filter(|j| !visible.contains(j)).count(),
                        passed_on: passed_on.count(),
                        vacated: hidden_first
                            .filter(|(c, _)| !some_visible.contains(*c))
                            .count(),
                    };
                    assert_eq!(e, counts, "{what}: the static environment's counts");
                }
            }
            // every frame after the first takes the static environment's path
            assert_eq!(fast_frames, centres.len(), "{name}, spacing {spacing:?}");
        }
        // the box hides candidates in most frames of every setting
        assert!(
            hidden_frames >= 6,
            "{name}: {hidden_frames} frames hid candidates"
        );
    }
}

#[test]
fn a_prefix_longer_than_the_points_is_ignored() {
    let mut rng = ChaCha8Rng::seed_from_u64(73);
    let mut scene = environment(&mut rng);
    scene.extend_from(&dynamic(&mut rng), [0; 3]);
    let cfg = configs().remove(0).1;
    let mut p = CameraAwareProcessor::new(K, cfg.clone()).unwrap();
    p.set_keep_dense(true);
    p.set_static_prefix(Some(StaticPrefix {
        version: 1,
        len: scene.len() + 1,
    }));
    // a prefix spacing without a prefix in effect changes nothing
    p.set_prefix_spacing(Some(vec![0.2; scene.len()].into()));
    for f in 0..3 {
        let mut out = PointCloud::new();
        p.process_points(&scene, CapSteps::default(), f, &mut out)
            .unwrap();
        let want = reference(&K, &cfg, CapSteps::default(), Declared::NONE, &scene);
        assert_matches(&p, &want, &out, &format!("frame {f}"));
        assert!(p.last_static_env().is_none());
    }
}

/// A depth frame of `K` with holes, depths nearer than near and beyond
/// far, a step and a slanted floor; in millimetres or metres (with the
/// invalid values a float image carries).
fn depth_frame(rng: &mut ChaCha8Rng, metres: bool) -> DepthImage {
    let (w, h) = (K.width as usize, K.height as usize);
    let mm: Vec<u16> = (0..w * h)
        .map(|i| {
            let (u, v) = (i % w, i / w);
            if rng.random_range(0..11) == 0 {
                return 0;
            }
            let base = match (u / 16 + v / 20) % 4 {
                0 => 100 + 7 * u as u32,               // partly nearer than near
                1 => 1_700 + 9 * v as u32,             // partly beyond far
                2 => 500 + 12 * v as u32,              // a floor
                _ => 800 + 150 * ((u / 6) as u32 % 2), // steps
            };
            (base + rng.random_range(0..4)) as u16
        })
        .collect();
    if !metres {
        return DepthImage::Millimetres {
            width: K.width,
            height: K.height,
            data: mm,
        };
    }
    let data = mm
        .iter()
        .enumerate()
        .map(|(i, &d)| match (d, i % 97) {
            (0, 0) => f32::NAN,
            (0, 1) => f32::INFINITY,
            (0, 2) => -0.5,
            (0, _) => 0.0,
            (d, _) => d as f32 * 1e-3 + 1e-4,
        })
        .collect();
    DepthImage::Metres {
        width: K.width,
        height: K.height,
        data,
    }
}

#[test]
fn a_depth_frame_equals_the_definition_on_its_back_projected_pixels() {
    let mut rng = ChaCha8Rng::seed_from_u64(74);
    let every_depth = DepthRange {
        min_m: f32::MIN_POSITIVE,
        max_m: f32::MAX,
    };
    let unprojector = DepthUnprojector::new(K, every_depth);
    let (mut hidden, mut outside) = (0, 0);
    // and one whose view is too deep for the fused pass's voxel bitset:
    // the general voxel grid's fallback
    let deep = ProcessingConfig {
        far_m: 20.0,
        ..configs().remove(0).1
    };
    // and a rectangle in the image's lower right, whose first row lies
    // below a third of the image: the two threads' bands split its rows
    let low = ProcessingConfig {
        shrink: Some(PixelRect {
            u0: 30,
            v0: 52,
            u1: 96,
            v1: 80,
        }),
        ..configs().remove(0).1
    };
    let settings = configs().into_iter().chain([
        ("beyond the fused pass's bitset", deep),
        ("a rectangle in the image's lower right", low),
    ]);
    for (name, cfg) in settings {
        for keep_dense in [false, true] {
            let mut p = CameraAwareProcessor::new(K, cfg.clone()).unwrap();
            p.set_keep_dense(keep_dense);
            for f in 0..4u64 {
                let depth = depth_frame(&mut rng, f % 2 == 1);
                let colour: Option<Vec<Rgb>> = (f != 2).then(|| {
                    (0..(K.width * K.height) as usize)
                        .map(|i| [(i % 251) as u8, (i / 96) as u8, f as u8])
                        .collect()
                });
                let mut out = PointCloud::new();
                let t0 = std::time::Instant::now();
                p.process_depth(&depth, colour.as_deref(), f, &mut out)
                    .unwrap();
                check_timings(
                    &p,
                    t0.elapsed().as_secs_f64(),
                    &format!("{name}, frame {f}"),
                );
                // the frame's valid pixels, row-major, coloured by their pixel
                let mut cloud = PointCloud::new();
                unprojector.unproject(&depth, &mut cloud).unwrap();
                let valid: Vec<usize> = match &depth {
                    DepthImage::Millimetres { data, .. } => {
                        (0..data.len()).filter(|&i| data[i] > 0).collect()
                    }
                    DepthImage::Metres { data, .. } => (0..data.len())
                        .filter(|&i| data[i] > 0.0 && data[i].is_finite())
                        .collect(),
                };
                assert_eq!(valid.len(), cloud.len());
                cloud.rgb = Some(
                    valid
                        .iter()
                        .map(|&i| colour.as_ref().map_or([128; 3], |c| c[i]))
                        .collect(),
                );
                let want = reference(&K, &cfg, CapSteps::default(), Declared::NONE, &cloud);
                let what = format!("{name}, frame {f}, dense {keep_dense}");
                // the lean path makes only the sampled points: the voxel
                // cloud is there with the dense one
                assert_eq!(
                    p.last_voxel_count(),
                    want.voxels.len(),
                    "{what}: voxel count"
                );
                check_sample(&out, &want.voxels, cfg.points, &what);
                if keep_dense {
                    assert_same(p.last_voxels(), &want.voxels, &format!("{what}: voxels"));
                    let pixels: Vec<u32> = want
                        .kept
                        .iter()
                        .map(|&j| valid[j as usize] as u32)
                        .collect();
                    assert_same_indices(p.last_kept_indices(), &pixels, &format!("{what}: pixels"));
                    assert_same(p.last_cropped(), &want.dense, &format!("{what}: dense"));
                } else {
                    assert!(p.last_kept_indices().is_empty() && p.last_cropped().is_empty());
                    assert!(p.last_voxels().is_empty(), "{what}: voxels made");
                }
                hidden += want.hidden;
                outside += want.outside_rect;
            }
        }
    }
    eprintln!("depth frames: hidden {hidden}, outside {outside}");
    assert!(
        hidden > 1_000 && outside > 1_000,
        "hidden {hidden}, outside {outside}"
    );
    // a frame of another size is refused, naming both sizes
    let mut p = CameraAwareProcessor::new(K, configs().remove(0).1).unwrap();
    let small = DepthImage::Millimetres {
        width: 95,
        height: 80,
        data: vec![1000; 95 * 80],
    };
    let err = p
        .process_depth(&small, None, 0, &mut PointCloud::new())
        .unwrap_err()
        .to_string();
    assert!(err.contains("95") && err.contains("96"), "{err}");
    // so is one whose data does not fill its declared size
    let short = DepthImage::Millimetres {
        width: 96,
        height: 80,
        data: vec![1000; 96 * 80 - 1],
    };
    assert!(
        p.process_depth(&short, None, 0, &mut PointCloud::new())
            .is_err()
    );
}

#[test]
fn a_depth_frame_of_another_size_is_refused_naming_both_sizes() {
    let mut rng = ChaCha8Rng::seed_from_u64(75);
    let (w, h) = (K.width, K.height);
    let n = (w * h) as usize;
    let unprojector = DepthUnprojector::new(
        K,
        DepthRange {
            min_m: 0.1,
            max_m: 5.0,
        },
    );
    let mut p = CameraAwareProcessor::new(K, configs().remove(0).1).unwrap();
    // images of another width, another height, width and height swapped
    // (the same count), and sizes their pixels do not fill (a count that
    // is the camera's with another width, one pixel short), in
    // millimetres and metres
    let sizes = [
        (w + 1, h, n + h as usize),
        (w, h - 1, n - w as usize),
        (h, w, n),
        (w + 1, h, n),
        (w, h, n - 1),
    ];
    for metres in [false, true] {
        for (gw, gh, len) in sizes {
            let depth = if metres {
                DepthImage::Metres {
                    width: gw,
                    height: gh,
                    data: vec![0.8; len],
                }
            } else {
                DepthImage::Millimetres {
                    width: gw,
                    height: gh,
                    data: vec![800; len],
                }
            };
            let what = format!("{gw}x{gh} with {len} pixels, metres {metres}");
            let mut out = PointCloud::new();
            let err = p.process_depth(&depth, None, 1, &mut out).unwrap_err();
            let msg = err.to_string();
            assert_eq!(
                msg,
                format!("depth image is {gw}x{gh} with {len} pixels, camera expects {w}x{h}"),
                "{what}"
            );
            assert_eq!(
                unprojector
                    .unproject(&depth, &mut out)
                    .unwrap_err()
                    .to_string(),
                msg,
                "{what}: the unprojector"
            );
        }
        // and the processor goes on with a frame of the right size
        let mut out = PointCloud::new();
        p.process_depth(&depth_frame(&mut rng, metres), None, 2, &mut out)
            .unwrap();
        assert_eq!(out.len(), p.config().points);
    }
}

#[test]
fn the_view_frustum_holds_everything_that_changes_the_output_and_little_else() {
    let mut rng = ChaCha8Rng::seed_from_u64(75);
    let mut culled_total = 0;
    for (name, cfg) in configs() {
        let mut p = CameraAwareProcessor::new(K, cfg.clone()).unwrap();
        p.set_keep_dense(true);
        for spacing in [None, Some(0.03)] {
            p.set_point_spacing(spacing);
            for steps in all_steps() {
                let Some(frustum) = p.view_frustum(steps) else {
                    assert!(!steps.crop, "{name}: a frustum with the crop step on");
                    continue;
                };
                assert!(steps.crop, "{name}: no frustum without the crop step");
                let mut scene = environment(&mut rng);
                scene.extend_from(&dynamic(&mut rng), [0; 3]);
                let inside: Vec<usize> = (0..scene.len())
                    .filter(|&j| frustum.contains(scene.xyz[j]))
                    .collect();
                let mut culled = PointCloud::with_capacity(0, true);
                for &j in &inside {
                    culled.push(scene.xyz[j], Some(scene.rgb.as_ref().unwrap()[j]));
                }
                culled_total += scene.len() - culled.len();
                let (mut a, mut b) = (PointCloud::new(), PointCloud::new());
                p.process_points(&scene, steps, 1, &mut a).unwrap();
                let whole = (p.last_voxels().clone(), p.last_kept_indices().to_vec());
                p.process_points(&culled, steps, 1, &mut b).unwrap();
                let what = format!("{name}, {steps:?}, spacing {spacing:?}");
                assert_same(p.last_voxels(), &whole.0, &what);
                let kept: Vec<u32> = p
                    .last_kept_indices()
                    .iter()
                    .map(|&j| inside[j as usize] as u32)
                    .collect();
                assert_same_indices(&kept, &whole.1, &what);
                assert_same(&a, &b, &what);
                // and it is tight: 3 px beyond the rectangle and the reach, out
                let rect = match (steps.fill, cfg.fill) {
                    (true, FillMode::Shrink) => cfg.shrink,
                    _ => None,
                };
                let reach = match (steps.zbuffer, spacing) {
                    (false, _) => 0,
                    (true, None) => cfg.zbuffer_radius_px,
                    (true, Some(_)) => cfg.zbuffer_radius_px + MAX_FOOTPRINT_PX as u32,
                };
                let r = rect.unwrap_or(PixelRect {
                    u0: 0,
                    v0: 0,
                    u1: K.width,
                    v1: K.height,
                });
                let at = |u: f64, v: f64, z: f32| K.unproject(u, v, z);
                let (u_mid, v_mid) = ((r.u0 + r.u1) as f64 / 2.0, (r.v0 + r.v1) as f64 / 2.0);
                let left = r.u0 as f64 - reach as f64 - 3.0;
                let below = r.v1 as f64 + reach as f64 + 2.0;
                if r.u0 > reach + 3 {
                    assert!(!frustum.contains(at(left, v_mid, 1.0)), "{what}: left");
                    assert!(
                        frustum.contains(at(left + 3.0, v_mid, 1.0)),
                        "{what}: left edge"
                    );
                }
                if r.v1 + reach + 3 < K.height {
                    assert!(!frustum.contains(at(u_mid, below, 1.0)), "{what}: below");
                    assert!(
                        frustum.contains(at(u_mid, below - 2.0, 1.0)),
                        "{what}: bottom edge"
                    );
                }
                assert!(
                    frustum.contains(at(u_mid, v_mid, cfg.far_m - 1e-3)),
                    "{what}: far"
                );
                assert!(
                    !frustum.contains(at(u_mid, v_mid, cfg.far_m + 0.01)),
                    "{what}: beyond far"
                );
                assert!(
                    !frustum.contains(Vec3::new(0.0, 0.0, -0.1)),
                    "{what}: behind"
                );
            }
        }
    }
    eprintln!("culled {culled_total}");
    assert!(culled_total > 10_000, "{culled_total}");
}

#[test]
fn every_bad_setting_is_refused_naming_its_field_and_the_edges_are_taken() {
    let ok = configs().remove(0).1;
    let with = |f: &dyn Fn(&mut ProcessingConfig)| {
        let mut c = ok.clone();
        f(&mut c);
        c
    };
    let rect = |u0, v0, u1, v1| Some(PixelRect { u0, v0, u1, v1 });
    let refused: Vec<(&str, ProcessingConfig)> = vec![
        (
            "zbuffer_radius_range",
            with(&|c| c.zbuffer_radius_range = [3, 2]),
        ),
        (
            "zbuffer_radius_range",
            with(&|c| c.zbuffer_radius_range = [0, 65]),
        ),
        (
            "zbuffer_radius_px",
            with(&|c| c.zbuffer_radius_range = [3, 8]),
        ),
        (
            "zbuffer_radius_px",
            with(&|c| c.zbuffer_radius_range = [0, 1]),
        ),
        ("zbuffer_margin_m", with(&|c| c.zbuffer_margin_m = -1e-6)),
        ("zbuffer_margin_m", with(&|c| c.zbuffer_margin_m = f32::NAN)),
        (
            "zbuffer_margin_m",
            with(&|c| c.zbuffer_margin_m = f32::INFINITY),
        ),
        ("near_m/far_m", with(&|c| c.near_m = 0.0)),
        ("near_m/far_m", with(&|c| c.near_m = f32::NAN)),
        ("near_m/far_m", with(&|c| c.near_m = f32::INFINITY)),
        ("near_m/far_m", with(&|c| c.far_m = c.near_m)),
        ("near_m/far_m", with(&|c| c.far_m = f32::NAN)),
        ("voxel_m", with(&|c| c.voxel_m = 0.0)),
        ("voxel_m", with(&|c| c.voxel_m = f32::INFINITY)),
        ("voxel_m", with(&|c| c.voxel_m = f32::NAN)),
        ("points", with(&|c| c.points = 0)),
        ("shrink", with(&|c| c.shrink = rect(10, 0, 10, 80))),
        ("shrink", with(&|c| c.shrink = rect(0, 10, 96, 10))),
        ("shrink", with(&|c| c.shrink = rect(11, 0, 10, 80))),
        ("shrink", with(&|c| c.shrink = rect(0, 0, 97, 80))),
        ("shrink", with(&|c| c.shrink = rect(0, 0, 96, 81))),
    ];
    for (field, cfg) in &refused {
        let err = cfg.validate(&K).expect_err(field);
        assert!(
            err.contains(&format!("processing.{field}")),
            "{field}: {err}"
        );
        let err = CameraAwareProcessor::new(K, cfg.clone())
            .unwrap_err()
            .to_string();
        assert!(err.contains(field), "{field}: {err}");
    }
    let taken = [
        with(&|c| c.zbuffer_radius_range = [0, 64]),
        with(&|c| c.zbuffer_radius_range = [2, 2]),
        with(&|c| c.zbuffer_margin_m = 0.0),
        with(&|c| c.near_m = 1e-6),
        with(&|c| c.points = 1),
        with(&|c| c.shrink = rect(0, 0, 96, 80)),
        with(&|c| c.shrink = rect(95, 79, 96, 80)),
        with(&|c| c.shrink = None),
    ];
    for cfg in &taken {
        assert_eq!(cfg.validate(&K), Ok(()), "{cfg:?}");
    }
    // the defaults: iDP3's preprocessing and the paper's patch z-buffer
    let d = ProcessingConfig::with_range(0.2, 1.5);
    assert_eq!(
        (
            d.zbuffer_radius_px,
            d.zbuffer_radius_range,
            d.voxel_m,
            d.points
        ),
        (2, [0, 8], 0.005, 4096)
    );
    assert_eq!(
        (d.near_m, d.far_m, d.fill, d.shrink),
        (0.2, 1.5, FillMode::Shrink, None)
    );
    assert!((d.zbuffer_margin_m - 0.0105).abs() < 1e-9);
    assert_eq!(d.validate(&K), Ok(()));
    for m in [FillMode::Shrink, FillMode::Expand] {
        assert_eq!(FillMode::parse(m.name()), Ok(m));
    }
    assert_eq!(FillMode::Expand.name(), "expand");
    let err = FillMode::parse("grow").unwrap_err();
    assert!(
        err.contains("shrink") && err.contains("expand") && err.contains("grow"),
        "{err}"
    );
}

#[test]
fn a_processed_cloud_becomes_xyzrgb_rows() {
    let mut c = PointCloud::with_capacity(0, true);
    c.push(Vec3::new(0.1, -0.2, 0.3), Some([1, 2, 255]));
    c.push(Vec3::new(-1.5, 2.5, 0.75), Some([0, 128, 7]));
    let mut rows = vec![9.0];
    xyzrgb_rows(&c, &mut rows);
    assert_eq!(
        rows,
        [
            9.0, 0.1, -0.2, 0.3, 1.0, 2.0, 255.0, -1.5, 2.5, 0.75, 0.0, 128.0, 7.0
        ]
    );
    // uncoloured points are black
    let mut rows = Vec::new();
    xyzrgb_rows(
        &PointCloud::from_xyz(vec![Vec3::new(1.0, 2.0, 3.0)]),
        &mut rows,
    );
    assert_eq!(rows, [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]);
}
