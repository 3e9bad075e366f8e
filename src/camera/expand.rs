//! Expand fill: the environment extended into what the source never saw.
//!
//! When the base (and so an exterior camera) or a wrist camera moves, the
//! deployment camera looks at parts of the scene the source's one
//! empty-scene scan did not cover: beyond its image border, behind the
//! robot that stood in front of the table, under objects. Shrink fill
//! crops every image (generated and live) to a rectangle; expand fill
//! instead fills those pixels, so the whole image can be used:
//!
//! 1. at setup, the environment's dominant planes are fitted (sequential
//!    RANSAC in the world frame: the tabletop, the floor, a wall), each
//!    with its mean colour;
//! 2. per deployment camera pose, a pixel is *uncovered* when no
//!    environment point projects within `coverage_radius_px` of it;
//! 3. each uncovered pixel's ray is cut with every plane; a hit is
//!    accepted only where the source did not look: it projects outside the
//!    source image, onto a pixel without a return, or behind the surface
//!    the source measured there (occluded, e.g. by the robot). Where the
//!    source saw free space in front of its measured depth, nothing is
//!    invented (the table does not grow past an edge the source saw);
//! 4. the nearest accepted hit within `max_depth` becomes one point of
//!    the plane's colour, appended to the environment before the z-buffer,
//!    so objects and the arm hide it like any other environment point.
//!
//! Live frames are never filled: with expand the deployment keeps the
//! whole image, which is what the filled generated frames imitate.

use glam::Vec3;
use nalgebra::{Isometry3, Point3, Vector3};

use super::PinholeIntrinsics;
use crate::geom::{Plane, PointCloud, RansacParams, Rgb, fit_plane_ransac};

/// Parameters of the expand fill.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpandParams {
    /// Most planes fitted.
    pub max_planes: usize,
    /// A plane must hold at least this fraction of the environment's points.
    pub min_inlier_fraction: f64,
    /// RANSAC inlier distance (metres).
    pub inlier_m: f64,
    /// A pixel is covered when an environment point projects within this
    /// many pixels of it, or within half the point's scan spacing.
    pub coverage_radius_px: u32,
    /// Voxel edge the environment cloud was thinned to (metres): the
    /// smallest spacing of its points.
    pub env_voxel_m: f32,
    /// A hit nearer the source camera than its measured depth by more than
    /// this (metres) lies in free space the source saw: rejected.
    pub free_margin_m: f64,
    /// A plane grows this far (metres) past a side the source saw whole.
    pub edge_margin_m: f64,
    /// A rectangle side is open when at least this fraction of the inliers
    /// near it project within `border_px` of the source image border.
    pub open_fraction: f64,
    /// Pixels from the image border that count as "cut off by the image".
    pub border_px: f64,
    /// How far (metres) a plane grows past an open side: what lies further
    /// beyond the source's image is too uncertain to invent (a table seen
    /// cut by the image border may end just past it).
    pub open_growth_m: f64,
}

impl Default for ExpandParams {
    fn default() -> Self {
        Self {
            max_planes: 3,
            min_inlier_fraction: 0.05,
            inlier_m: 0.008,
            coverage_radius_px: 2,
            env_voxel_m: 0.003,
            free_margin_m: 0.02,
            edge_margin_m: 0.01,
            open_fraction: 0.3,
            border_px: 6.0,
            open_growth_m: 0.10,
        }
    }
}

/// The view the environment was scanned from: what the source saw.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceView {
    /// The scanning camera's optical frame in the world.
    pub world_from_cam: Isometry3<f64>,
    /// Its intrinsics.
    pub intrinsics: PinholeIntrinsics,
    /// Its depth image (metres along the optical axis, row-major, 0 = no return).
    pub depth_m: Vec<f32>,
}

/// One fitted environment plane (world frame) and how far it may grow.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupportPlane {
    /// The plane in the world frame.
    pub plane: Plane,
    /// `world_from_plane`: z is the normal; x, y the axes of the inliers'
    /// smallest bounding rectangle.
    pub world_from_plane: Isometry3<f64>,
    /// The inliers' rectangle in the plane frame: `[x_min, x_max, y_min,
    /// y_max]` (metres), grown by `open_growth_m` on the sides the source
    /// image cut off (their inliers lie at the image border).
    pub extent: [f64; 4],
    /// Mean colour of its inliers.
    pub rgb: Rgb,
    /// Inliers among the fitted points.
    pub inliers: usize,
}

impl SupportPlane {
    /// Whether world point `p` (on the plane) lies within the extent
    /// grown by `margin` metres.
    pub fn admits(&self, p: &Point3<f64>, margin: f64) -> bool {
        let q = self.world_from_plane.inverse_transform_point(p);
        let [x0, x1, y0, y1] = self.extent;
        q.x >= x0 - margin && q.x <= x1 + margin && q.y >= y0 - margin && q.y <= y1 + margin
    }
}

/// The expand fill of one source environment (immutable, shared by threads).
#[derive(Debug, Clone, PartialEq)]
pub struct EnvExpander {
    planes: Vec<SupportPlane>,
    /// Per environment point, its spacing in the scan (metres): the voxel
    /// edge or the source pixel's footprint there, whichever is larger.
    spacing: Vec<f32>,
    view: SourceView,
    params: ExpandParams,
}

/// Per-thread scratch of [`EnvExpander::fill`].
#[derive(Debug, Default, Clone)]
pub struct ExpandScratch {
    marks: Vec<u8>,
}

impl EnvExpander {
    /// Fits the planes of `env` (world frame, the cloud whose camera-frame
    /// copy [`Self::fill`] extends) and keeps `view`. A
    /// depth image whose size differs from the intrinsics is an error
    /// naming both.
    pub fn fit(env: &PointCloud, view: SourceView, params: ExpandParams) -> Result<Self, String> {
        let (w, h) = (
            view.intrinsics.width as usize,
            view.intrinsics.height as usize,
        );
        if view.depth_m.len() != w * h {
            return Err(format!(
                "expand fill: source depth has {} pixels, the camera {w}x{h}",
                view.depth_m.len()
            ));
        }
        // RANSAC on at most ~40k points: the planes are large
        let stride = env.len().div_ceil(40_000).max(1);
        let mut pts: Vec<(Vec3, Rgb)> = env
            .xyz
            .iter()
            .enumerate()
            .step_by(stride)
            .map(|(i, p)| (*p, env.rgb.as_ref().map_or([128; 3], |c| c[i])))
            .collect();
        let total = pts.len();
        let mut planes = Vec::new();
        for k in 0..params.max_planes {
            if pts.len() < 3 {
                break;
            }
            let xyz: Vec<Vec3> = pts.iter().map(|p| p.0).collect();
            let Ok(fit) = fit_plane_ransac(
                &xyz,
                &RansacParams {
                    iterations: 400,
                    inlier_threshold: params.inlier_m,
                    refine_passes: 2,
                    seed: 0x5eed_0000 + k as u64,
                },
            ) else {
                break;
            };
            if (fit.inliers as f64) < params.min_inlier_fraction * total as f64 {
                break;
            }
            let on = |p: &Vec3| {
                fit.plane
                    .signed_distance(Vector3::new(p.x as f64, p.y as f64, p.z as f64))
                    .abs()
                    <= params.inlier_m
            };
            let mut sum = [0u64; 3];
            let mut n = 0u64;
            for (p, c) in &pts {
                if on(p) {
                    for (s, v) in sum.iter_mut().zip(c) {
                        *s += *v as u64;
                    }
                    n += 1;
                }
            }
            let n1 = n.max(1);
            let inl: Vec<Point3<f64>> = pts
                .iter()
                .filter(|(p, _)| on(p))
                .map(|(p, _)| Point3::new(p.x as f64, p.y as f64, p.z as f64))
                .collect();
            let (world_from_plane, extent) = rectangle(&fit.plane, &inl, &view, &params);
            planes.push(SupportPlane {
                plane: fit.plane,
                world_from_plane,
                extent,
                rgb: [
                    (sum[0] / n1) as u8,
                    (sum[1] / n1) as u8,
                    (sum[2] / n1) as u8,
                ],
                inliers: n as usize,
            });
            pts.retain(|(p, _)| !on(p));
        }
        let c = view.world_from_cam.translation.vector;
        let f = view.intrinsics.fx.max(view.intrinsics.fy);
        let spacing = env
            .xyz
            .iter()
            .map(|p| {
                let d = (Vector3::new(p.x as f64, p.y as f64, p.z as f64) - c).norm();
                ((d / f) as f32).max(params.env_voxel_m)
            })
            .collect();
        Ok(Self {
            planes,
            spacing,
            view,
            params,
        })
    }

    /// The fitted planes, largest first.
    pub fn planes(&self) -> &[SupportPlane] {
        &self.planes
    }

    /// Whether the source saw free space at world point `p`: it projects
    /// into the source image onto a return deeper than it by more than the
    /// margin.
    fn seen_free(&self, p: &Point3<f64>) -> bool {
        let q = self.view.world_from_cam.inverse_transform_point(p);
        let k = &self.view.intrinsics;
        match k.project_to_pixel(Vec3::new(q.x as f32, q.y as f32, q.z as f32)) {
            Some((u, v, _)) => {
                let d = self.view.depth_m[v as usize * k.width as usize + u as usize] as f64;
                d > 0.0 && q.z < d - self.params.free_margin_m
            }
            None => false,
        }
    }

    /// Appends to `env_cam` (the environment in the optical frame of a
    /// deployment camera at `world_from_cam` with intrinsics `k`) one point
    /// per uncovered pixel whose ray meets a plane, where the source did not
    /// look, nearer than `max_depth` metres. Returns the points added.
    pub fn fill(
        &self,
        env_cam: &mut PointCloud,
        world_from_cam: &Isometry3<f64>,
        k: &PinholeIntrinsics,
        max_depth: f32,
        scratch: &mut ExpandScratch,
    ) -> usize {
        if self.planes.is_empty() {
            return 0;
        }
        let (w, h) = (k.width as usize, k.height as usize);
        coverage(
            env_cam,
            &self.spacing,
            k,
            self.params.coverage_radius_px,
            scratch,
        );
        // planes in the camera frame: n_c · x + o_c = 0
        let cam_from_world = world_from_cam.inverse();
        let planes: Vec<(Vector3<f64>, f64, Rgb)> = self
            .planes
            .iter()
            .map(|s| {
                let n = cam_from_world.rotation * s.plane.normal;
                let p0 = cam_from_world * Point3::from(-s.plane.normal * s.plane.offset);
                (n, -n.dot(&p0.coords), s.rgb)
            })
            .collect();
        let before = env_cam.len();
        let rgb = env_cam.rgb.get_or_insert_with(|| vec![[128; 3]; before]);
        for v in 0..h {
            for u in 0..w {
                if scratch.marks[v * w + u] != 0 {
                    continue;
                }
                let ray = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
                let mut best: Option<(f64, Rgb)> = None;
                for (i, (n, o, c)) in planes.iter().enumerate() {
                    let den = n.dot(&ray);
                    if den.abs() < 1e-9 {
                        continue;
                    }
                    let z = -o / den;
                    if z <= 0.0 || z > max_depth as f64 || best.is_some_and(|b| b.0 <= z) {
                        continue;
                    }
                    let p = world_from_cam * Point3::from(ray * z);
                    if self.planes[i].admits(&p, self.params.edge_margin_m) && !self.seen_free(&p) {
                        best = Some((z, *c));
                    }
                }
                if let Some((z, c)) = best {
                    let p = ray * z;
                    env_cam
                        .xyz
                        .push(Vec3::new(p.x as f32, p.y as f32, p.z as f32));
                    rgb.push(c);
                }
            }
        }
        env_cam.len() - before
    }
}

/// The smallest rectangle (over 1° steps) holding the `inliers` of
/// `plane` in its own frame, grown on the sides the source `view` cut off. Returns `world_from_plane`
/// and `[x_min, x_max, y_min, y_max]`.
fn rectangle(
    plane: &Plane,
    inliers: &[Point3<f64>],
    view: &SourceView,
    params: &ExpandParams,
) -> (Isometry3<f64>, [f64; 4]) {
    let centre =
        inliers.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / inliers.len().max(1) as f64;
    let base = plane.frame(centre, Vector3::x());
    let uv: Vec<(f64, f64)> = inliers
        .iter()
        .map(|p| {
            let q = base.inverse_transform_point(p);
            (q.x, q.y)
        })
        .collect();
    let bounds = |a: f64| {
        let (s, c) = a.sin_cos();
        let mut b = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        for (x, y) in &uv {
            let (u, v) = (c * x + s * y, -s * x + c * y);
            b = [b[0].min(u), b[1].max(u), b[2].min(v), b[3].max(v)];
        }
        b
    };
    let area = |b: &[f64; 4]| (b[1] - b[0]) * (b[3] - b[2]);
    let (mut best_a, mut best) = (0.0, bounds(0.0));
    for deg in 1..90 {
        let a = (deg as f64).to_radians();
        let b = bounds(a);
        if area(&b) < area(&best) {
            (best_a, best) = (a, b);
        }
    }
    let world_from_plane = base * Isometry3::rotation(Vector3::z() * best_a);
    // a side is open when the inliers along it sit at the source image border
    let k = &view.intrinsics;
    let at_border = |p: &Point3<f64>| {
        let q = view.world_from_cam.inverse_transform_point(p);
        let Some((u, v, _)) = k.project(Vec3::new(q.x as f32, q.y as f32, q.z as f32)) else {
            return true;
        };
        let (u, v, b) = (u as f64, v as f64, params.border_px);
        u < b || v < b || u > k.width as f64 - 1.0 - b || v > k.height as f64 - 1.0 - b
    };
    let band = 0.03;
    let mut extent = best;
    for side in 0..4 {
        let (mut near, mut cut) = (0usize, 0usize);
        for p in inliers {
            let q = world_from_plane.inverse_transform_point(p);
            let c = if side < 2 { q.x } else { q.y };
            if (c - best[side]).abs() <= band {
                near += 1;
                cut += at_border(p) as usize;
            }
        }
        if near > 0 && cut as f64 >= params.open_fraction * near as f64 {
            let grow = params.open_growth_m - params.edge_margin_m;
            extent[side] += if side % 2 == 0 { -grow } else { grow };
        }
    }
    (world_from_plane, extent)
}

/// `scratch.marks[pixel] != 0` where a point of `cloud` (optical frame)
/// covers it: point `i` covers the square of half-width
/// `ceil(spacing[i] / 2 · f / z) + 1` pixels around its pixel (half its
/// distance to its neighbours in the scan, so a sparse cloud close to the
/// camera still closes up), at least `r_min`; points past `spacing` use `r_min`.
fn coverage(
    cloud: &PointCloud,
    spacing: &[f32],
    k: &PinholeIntrinsics,
    r_min: u32,
    scratch: &mut ExpandScratch,
) {
    let (w, h) = (k.width as usize, k.height as usize);
    let fx = k.fx as f32;
    scratch.marks.clear();
    scratch.marks.resize(w * h, 0);
    for (i, p) in cloud.xyz.iter().enumerate() {
        let Some((u, v, z)) = k.project_to_pixel(*p) else {
            continue;
        };
        let r = spacing.get(i).map_or(r_min, |s| {
            ((0.5 * s * fx / z).ceil() as u32 + 1).clamp(r_min, 16)
        }) as usize;
        let (u, v) = (u as usize, v as usize);
        let (u0, u1) = (u.saturating_sub(r), (u + r + 1).min(w));
        for row in v.saturating_sub(r)..(v + r + 1).min(h) {
            scratch.marks[row * w + u0..row * w + u1].fill(1);
        }
    }
}
