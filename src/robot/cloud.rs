//! Arm point clouds: area-weighted samples on the visual surfaces of every
//! link, drawn once in link frames and moved by FK per frame.

use std::path::PathBuf;

use glam::Vec3;
use nalgebra::Isometry3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{RobotError, RobotModel};
use crate::geom::{PointCloud, Rgb, affine_f32};

/// Surface samples of one link, in the link frame (metres).
#[derive(Debug, Clone)]
pub struct LinkSamples {
    /// Link index in the model.
    pub link: usize,
    /// Sample positions in the link frame.
    pub points: Vec<Vec3>,
    /// Colour of each sample (the visual's material colour).
    pub rgb: Vec<Rgb>,
    /// Centre of the samples' bounding sphere (link frame, metres).
    pub centre: Vec3,
    /// Radius of that sphere (metres).
    pub radius: f32,
}

/// Camera-distance-dependent density: a link at distance `d` from the
/// camera needs `base_per_m2 × (at_m / d)²` points per m² to look as dense
/// as the pixels it covers (its pixel footprint shrinks with `d²`).
/// [`ArmCloudSampler::sample_into`] then takes that prefix of the link's
/// samples (drawn in random order, so any prefix is uniform), up to all of
/// them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DensityFalloff {
    /// Density at `at_m` (points per m²).
    pub base_per_m2: f64,
    /// Reference distance (metres).
    pub at_m: f64,
}

/// Samples the visual surfaces of a robot model: for each link,
/// `round(density × area)` points distributed uniformly by area over its
/// triangles (primitives tessellated by code, meshes loaded), with a
/// generator seeded by `(seed, link index)`, so the samples are the same
/// for the same seed and one link's geometry does not change another's.
/// Samples are drawn once; [`Self::sample_into`] only applies FK, so a
/// per-frame arm cloud costs a transform per point.
#[derive(Debug, Clone)]
pub struct ArmCloudSampler {
    links: Vec<LinkSamples>,
    density: f64,
    total: usize,
    falloff: Option<DensityFalloff>,
}

impl ArmCloudSampler {
    /// Draws the samples of every link of `model` at `density_per_m2`
    /// (points per square metre of surface); meshes resolve through `search_path`.
    pub fn new(
        model: &RobotModel,
        search_path: &[PathBuf],
        density_per_m2: f64,
        seed: u64,
    ) -> Result<Self, RobotError> {
        if !(density_per_m2.is_finite() && density_per_m2 > 0.0) {
            return Err(RobotError::InvalidArgument {
                name: "density",
                why: format!("points per m² must be > 0, got {density_per_m2}"),
            });
        }
        let meshes = model.visual_meshes(search_path)?;
        let mut links = Vec::new();
        let mut total = 0;
        for (li, parts) in meshes.iter().enumerate() {
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed ^ (li as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let mut points = Vec::new();
            let mut rgb = Vec::new();
            for (mesh, colour) in parts {
                let before = points.len();
                sample_surface(mesh, density_per_m2, &mut rng, &mut points);
                rgb.resize(points.len().max(before), *colour);
            }
            if !points.is_empty() {
                // one random order over all of the link's parts: any prefix
                // is a uniform subsample (the density falloff takes prefixes)
                for i in (1..points.len()).rev() {
                    let j = rng.random_range(0..=i);
                    points.swap(i, j);
                    rgb.swap(i, j);
                }
                let lo = points
                    .iter()
                    .fold(Vec3::splat(f32::INFINITY), |a, p| a.min(*p));
                let hi = points
                    .iter()
                    .fold(Vec3::splat(f32::NEG_INFINITY), |a, p| a.max(*p));
                let centre = 0.5 * (lo + hi);
                let radius = points
                    .iter()
                    .map(|p| p.distance(centre))
                    .fold(0.0f32, f32::max);
                total += points.len();
                links.push(LinkSamples {
                    link: li,
                    points,
                    rgb,
                    centre,
                    radius,
                });
            }
        }
        Ok(Self {
            links,
            density: density_per_m2,
            total,
            falloff: None,
        })
    }

    /// Samples per link.
    pub fn links(&self) -> &[LinkSamples] {
        &self.links
    }

    /// Density the samples were drawn at (points per m²).
    pub fn density(&self) -> f64 {
        self.density
    }

    /// Draws fewer points for links far from the camera: with a falloff,
    /// [`Self::sample_into`]'s `frame` must be a camera's optical frame.
    pub fn set_falloff(&mut self, falloff: Option<DensityFalloff>) {
        self.falloff = falloff;
    }

    /// Number of points of one arm cloud (all samples).
    pub fn len(&self) -> usize {
        self.total
    }

    /// True when the model has no visual surface.
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// Appends the cloud at link poses `root_from_link` (from
    /// [`RobotModel::link_poses_into`]) to `out`, in frame `frame` given
    /// `frame_from_root` (identity for the model's root frame). `out` keeps
    /// its colour choice; coloured clouds get the material colours. With a
    /// [`DensityFalloff`], each link contributes the prefix of its samples
    /// its distance from the frame's origin (the camera) calls for.
    pub fn sample_into(
        &self,
        root_from_link: &[Isometry3<f64>],
        frame_from_root: &Isometry3<f64>,
        out: &mut PointCloud,
    ) {
        out.xyz.reserve(self.total);
        for ls in &self.links {
            let Some(pose) = root_from_link.get(ls.link) else {
                continue;
            };
            let m = affine_f32(&(frame_from_root * pose));
            let n = match self.falloff {
                Some(f) => {
                    let d = (m.transform_point3(ls.centre).length() - ls.radius).max(0.05) as f64;
                    let want = f.base_per_m2 * (f.at_m / d).powi(2) / self.density;
                    ((want.min(1.0) * ls.points.len() as f64).ceil() as usize).min(ls.points.len())
                }
                None => ls.points.len(),
            };
            out.xyz
                .extend(ls.points[..n].iter().map(|p| m.transform_point3(*p)));
            if let Some(c) = out.rgb.as_mut() {
                c.extend_from_slice(&ls.rgb[..n]);
            }
        }
    }
}

/// Appends `round(density × area)` points drawn uniformly by area on the
/// triangles of `mesh` (its frame, metres) to `out`.
pub fn sample_surface<R: Rng + ?Sized>(
    mesh: &super::TriMesh,
    density_per_m2: f64,
    rng: &mut R,
    out: &mut Vec<Vec3>,
) {
    let areas: Vec<f64> = mesh
        .triangles
        .iter()
        .map(|t| mesh.triangle_area(t) as f64)
        .collect();
    let area: f64 = areas.iter().sum();
    let n = (area * density_per_m2).round() as usize;
    if n == 0 || area <= 0.0 {
        return;
    }
    let mut cdf = Vec::with_capacity(areas.len());
    let mut acc = 0.0;
    for a in &areas {
        acc += a;
        cdf.push(acc / area);
    }
    out.reserve(n);
    for _ in 0..n {
        let u: f64 = rng.random();
        let k = cdf.partition_point(|c| *c < u).min(cdf.len() - 1);
        let [a, b, c] = mesh.triangles[k].map(|i| mesh.vertices[i as usize]);
        let (r1, r2): (f32, f32) = (rng.random(), rng.random());
        let s = r1.sqrt();
        out.push(a * (1.0 - s) + b * (s * (1.0 - r2)) + c * (s * r2));
    }
}

impl RobotModel {
    /// The visual geometry of every link as triangle meshes in the link
    /// frame with their colours (an empty list for links without visuals).
    /// Primitives are tessellated with 32 segments; meshes resolve through
    /// `search_path` (see [`super::resolve_mesh_path`]).
    pub fn visual_meshes(
        &self,
        search_path: &[PathBuf],
    ) -> Result<Vec<Vec<(super::TriMesh, Rgb)>>, RobotError> {
        use super::geometry::{TriMesh, VisualShape, resolve_mesh_path};
        const SEGMENTS: usize = 32;
        let urdf_dir = self
            .source
            .parent()
            .map(|p| p.to_path_buf())
            .unwrap_or_default();
        let mut out = Vec::with_capacity(self.links.len());
        for link in &self.links {
            let mut parts = Vec::new();
            for v in &link.visuals {
                let local = match &v.shape {
                    VisualShape::Box { size } => TriMesh::cuboid(*size),
                    VisualShape::Cylinder { radius, length } => {
                        TriMesh::cylinder(*radius, *length, SEGMENTS)
                    }
                    VisualShape::Capsule { radius, length } => {
                        TriMesh::capsule(*radius, *length, SEGMENTS)
                    }
                    VisualShape::Sphere { radius } => TriMesh::sphere(*radius, SEGMENTS, 0.0, 0),
                    VisualShape::Mesh { filename, scale } => {
                        let merr = |what: String| RobotError::Mesh {
                            urdf: self.source.clone(),
                            link: link.name.clone(),
                            filename: filename.clone(),
                            what,
                        };
                        let path =
                            resolve_mesh_path(filename, &urdf_dir, search_path).map_err(merr)?;
                        TriMesh::load(&path, *scale)
                            .map_err(|e| merr(format!("{}: {e}", path.display())))?
                    }
                };
                let mut mesh = TriMesh::default();
                mesh.append_transformed(&local, &v.link_from_visual);
                let c = v.rgba.map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8);
                parts.push((mesh, [c[0], c[1], c[2]]));
            }
            out.push(parts);
        }
        Ok(out)
    }
}
