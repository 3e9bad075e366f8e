//! Arm point clouds: area-weighted samples on the visual surfaces of every
//! link, drawn once in link frames and moved by FK per frame.

use std::path::PathBuf;

use glam::Vec3;
use nalgebra::Isometry3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{RobotError, RobotModel};
use crate::geom::{PointCloud, Rgb, ViewFrustum, affine_f32};

/// Surface samples of one link, in the link frame (metres), stored
/// cluster by cluster.
#[derive(Debug, Clone)]
pub struct LinkSamples {
    /// Link index in the model.
    pub link: usize,
    /// Sample positions in the link frame, one cluster after another, in a
    /// random order within each cluster (any prefix of a cluster is a
    /// uniform subsample of it).
    pub points: Vec<Vec3>,
    /// Colour of each sample (the visual's material colour).
    pub rgb: Vec<Rgb>,
    /// Outward unit normal of the surface at each sample (link frame);
    /// zero where the sample's mesh is not a closed, outward-oriented
    /// surface ([`is_closed_outward`]), whose back cannot be told from its
    /// front.
    pub normals: Vec<Vec3>,
    /// The spatial clusters of `points` (cells of [`CLUSTER_M`]).
    pub clusters: Vec<SampleCluster>,
}

/// A spatial cluster of one link's samples: the range of
/// [`LinkSamples::points`] it holds and its bounding sphere, so a cluster
/// outside the camera's view is skipped and its density follows its own
/// distance from the camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleCluster {
    /// First sample.
    pub begin: u32,
    /// One past the last sample.
    pub end: u32,
    /// Bounding-sphere centre (link frame, metres).
    pub centre: Vec3,
    /// Bounding-sphere radius (metres).
    pub radius: f32,
}

/// Edge of the link-frame cells that group samples into clusters (metres):
/// 10 cm is 50 px at 1 m for a 500 px focal length, coarse enough that
/// the per-cluster tests cost nothing next to the points.
pub const CLUSTER_M: f32 = 0.10;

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
            let mut normals = Vec::new();
            for (mesh, colour) in parts {
                let before = points.len();
                let oriented = is_closed_outward(mesh);
                sample_surface_with(mesh, density_per_m2, &mut rng, &mut points, &mut normals);
                if !oriented {
                    normals[before..].fill(Vec3::ZERO);
                }
                rgb.resize(points.len().max(before), *colour);
            }
            if !points.is_empty() {
                // one random order over all of the link's parts, then a
                // stable grouping by cell: any prefix of a cluster is a
                // uniform subsample of it (the density falloff takes prefixes)
                for i in (1..points.len()).rev() {
                    let j = rng.random_range(0..=i);
                    points.swap(i, j);
                    rgb.swap(i, j);
                    normals.swap(i, j);
                }
                let (points, rgb, normals, clusters) = cluster(points, rgb, normals);
                total += points.len();
                links.push(LinkSamples {
                    link: li,
                    points,
                    rgb,
                    normals,
                    clusters,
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
    /// [`DensityFalloff`], each cluster of a link contributes the prefix of
    /// its samples its distance from the frame's origin (the camera) calls
    /// for.
    pub fn sample_into(
        &self,
        root_from_link: &[Isometry3<f64>],
        frame_from_root: &Isometry3<f64>,
        out: &mut PointCloud,
    ) {
        self.sample_into_with(
            root_from_link,
            frame_from_root,
            self.falloff,
            None,
            true,
            out,
        );
    }

    /// [`Self::sample_into`] with the falloff given here instead of this
    /// sampler's own (for samples shared between cameras), skipping the
    /// clusters wholly outside `cull` (in `frame`, a camera's optical
    /// frame: points a crop to that view would drop anyway) and, with
    /// `back_faces` false, the samples whose surface faces away from the
    /// frame's origin (the camera: a closed surface's far side, which its
    /// near side hides from a depth camera; samples without a normal are
    /// kept). A cluster nearer than the falloff's density reaches (all of
    /// its samples fall short of what its distance calls for) keeps its far
    /// side: the near side's samples alone would leave gaps for what lies
    /// behind to show through. The falloff counts a cluster's samples
    /// before either skip.
    pub fn sample_into_with(
        &self,
        root_from_link: &[Isometry3<f64>],
        frame_from_root: &Isometry3<f64>,
        falloff: Option<DensityFalloff>,
        cull: Option<&ViewFrustum>,
        back_faces: bool,
        out: &mut PointCloud,
    ) {
        // the falloff's fractional counts carried from cluster to cluster,
        // so many small clusters round to the right total
        let mut carry = 0.0f64;
        // the samples of a cluster that face the eye (positions in it)
        let mut facing: Vec<u32> = Vec::new();
        for ls in &self.links {
            let Some(pose) = root_from_link.get(ls.link) else {
                continue;
            };
            let frame_from_link = affine_f32(&(frame_from_root * pose));
            let eye = frame_from_link.inverse().transform_point3(Vec3::ZERO);
            for c in &ls.clusters {
                let centre = frame_from_link.transform_point3(c.centre);
                let len = (c.end - c.begin) as usize;
                // the cluster's share of its samples, and whether all of
                // them fall short of the density its distance calls for
                let (n, short) = match falloff {
                    Some(f) => {
                        let d = (centre.length() - c.radius).max(0.05) as f64;
                        let want = f.base_per_m2 * (f.at_m / d).powi(2) / self.density;
                        let exact = want.min(1.0) * len as f64 + carry;
                        let n = (exact.floor().max(0.0) as usize).min(len);
                        carry = exact - n as f64;
                        (n, want > 1.0)
                    }
                    None => (len, false),
                };
                // culled after the count, so the carry (and every other
                // cluster's points) is the same as without the cull
                if cull.is_some_and(|f| f.sphere_outside(centre, c.radius)) {
                    continue;
                }
                let range = c.begin as usize..c.begin as usize + n;
                // a cluster nearer than its density reaches keeps its far
                // side: its near side's samples alone leave gaps between
                // them that the far side's close (as a depth camera's
                // surface would), and what lies behind must stay hidden
                if back_faces || short {
                    out.xyz.extend(
                        ls.points[range.clone()]
                            .iter()
                            .map(|p| frame_from_link.transform_point3(*p)),
                    );
                    if let Some(rgb) = out.rgb.as_mut() {
                        rgb.extend_from_slice(&ls.rgb[range]);
                    }
                    continue;
                }
                // facing away: the outward normal points along the ray from
                // the eye (the frame's origin, here in the link frame). The
                // side test first lists the samples that face the eye, with
                // no branch to mispredict on a cluster's mixed sides; only
                // those are transformed.
                let pts = &ls.points[range.clone()];
                let normals = &ls.normals[range.clone()];
                // (not `<= 0`: a NaN side is drawn, as it always was)
                #[allow(clippy::neg_cmp_op_on_partial_ord)]
                let faces = |p: &Vec3, n: &Vec3| usize::from(!(n.dot(*p - eye) > 0.0));
                // every entry up to `kept` is written below: only grown
                if facing.len() < pts.len() {
                    facing.resize(pts.len(), 0);
                }
                let mut kept = 0usize;
                for (j, (p, n)) in pts.iter().zip(normals).enumerate() {
                    facing[kept] = j as u32;
                    kept += faces(p, n);
                }
                let facing = &facing[..kept];
                out.xyz.extend(
                    facing
                        .iter()
                        .map(|&j| frame_from_link.transform_point3(pts[j as usize])),
                );
                if let Some(rgb) = out.rgb.as_mut() {
                    let col = &ls.rgb[range];
                    rgb.extend(facing.iter().map(|&j| col[j as usize]));
                }
            }
        }
    }
}

/// A link's samples grouped into clusters: points, colours, normals, clusters.
type Clustered = (Vec<Vec3>, Vec<Rgb>, Vec<Vec3>, Vec<SampleCluster>);

/// Groups `points` (and their colours and normals) by [`CLUSTER_M`] cell,
/// keeping their order within each cell; returns them cluster by cluster
/// with the clusters' bounding spheres.
fn cluster(points: Vec<Vec3>, rgb: Vec<Rgb>, normals: Vec<Vec3>) -> Clustered {
    let cell = |p: &Vec3| {
        let c = (*p / CLUSTER_M).floor();
        (c.x as i32, c.y as i32, c.z as i32)
    };
    let keys: Vec<(i32, i32, i32)> = points.iter().map(cell).collect();
    let mut order: Vec<u32> = (0..points.len() as u32).collect();
    // stable: the random order survives inside each cell
    order.sort_by_key(|&i| keys[i as usize]);
    let mut xyz = Vec::with_capacity(points.len());
    let mut col = Vec::with_capacity(points.len());
    let mut nor = Vec::with_capacity(points.len());
    let mut clusters: Vec<SampleCluster> = Vec::new();
    let mut begin = 0usize;
    while begin < order.len() {
        let key = keys[order[begin] as usize];
        let end = order[begin..]
            .iter()
            .position(|&i| keys[i as usize] != key)
            .map_or(order.len(), |k| begin + k);
        let members = &order[begin..end];
        let (lo, hi) = members.iter().fold(
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |(lo, hi), &i| (lo.min(points[i as usize]), hi.max(points[i as usize])),
        );
        let centre = 0.5 * (lo + hi);
        let radius = members
            .iter()
            .map(|&i| points[i as usize].distance(centre))
            .fold(0.0f32, f32::max);
        xyz.extend(members.iter().map(|&i| points[i as usize]));
        col.extend(members.iter().map(|&i| rgb[i as usize]));
        nor.extend(members.iter().map(|&i| normals[i as usize]));
        clusters.push(SampleCluster {
            begin: begin as u32,
            end: end as u32,
            centre,
            radius,
        });
        begin = end;
    }
    (xyz, col, nor, clusters)
}

/// Appends `round(density × area)` points drawn uniformly by area on the
/// triangles of `mesh` (its frame, metres) to `out`.
pub fn sample_surface<R: Rng + ?Sized>(
    mesh: &super::TriMesh,
    density_per_m2: f64,
    rng: &mut R,
    out: &mut Vec<Vec3>,
) {
    let mut normals = Vec::new();
    sample_surface_with(mesh, density_per_m2, rng, out, &mut normals);
}

/// [`sample_surface`] (the same draws) with the unit normal of each
/// sample's triangle appended to `normals`: `(b - a) × (c - a)`, outward
/// for a triangle counter-clockwise seen from outside; zero for a
/// degenerate one.
fn sample_surface_with<R: Rng + ?Sized>(
    mesh: &super::TriMesh,
    density_per_m2: f64,
    rng: &mut R,
    out: &mut Vec<Vec3>,
    normals: &mut Vec<Vec3>,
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
    normals.reserve(n);
    for _ in 0..n {
        let u: f64 = rng.random();
        let k = cdf.partition_point(|c| *c < u).min(cdf.len() - 1);
        let [a, b, c] = mesh.triangles[k].map(|i| mesh.vertices[i as usize]);
        let (r1, r2): (f32, f32) = (rng.random(), rng.random());
        let s = r1.sqrt();
        out.push(a * (1.0 - s) + b * (s * (1.0 - r2)) + c * (s * r2));
        normals.push((b - a).cross(c - a).normalize_or_zero());
    }
}

/// Vertices closer than this are one vertex for [`is_closed_outward`]
/// (metres): a tessellation's seam and a mesh file's float rounding put
/// one corner a few ulps from itself.
const WELD_M: f32 = 1e-6;

/// Whether `mesh` bounds a solid with its triangles counter-clockwise seen
/// from outside: vertices welded within [`WELD_M`], every directed edge of
/// a non-degenerate triangle is met once the other way round and never
/// twice the same way (a closed, consistently oriented surface), and the
/// enclosed signed volume is positive (outward, not inward). Only then is
/// a sample's triangle normal known to point out of the solid.
pub fn is_closed_outward(mesh: &super::TriMesh) -> bool {
    // welding: a grid of cells 2 × WELD_M, each vertex to the first welded
    // one within WELD_M in its cell's neighbourhood
    let cell = |v: Vec3| {
        let c = (v / (2.0 * WELD_M)).floor();
        (c.x as i64, c.y as i64, c.z as i64)
    };
    let mut grid = rustc_hash::FxHashMap::<(i64, i64, i64), Vec<u32>>::default();
    let mut welded: Vec<Vec3> = Vec::new();
    let mut id = Vec::with_capacity(mesh.vertices.len());
    for v in &mesh.vertices {
        if !v.is_finite() {
            return false;
        }
        let (x, y, z) = cell(*v);
        let mut found = None;
        'search: for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(ids) = grid.get(&(x + dx, y + dy, z + dz))
                        && let Some(&w) = ids
                            .iter()
                            .find(|&&w| welded[w as usize].distance(*v) <= WELD_M)
                    {
                        found = Some(w);
                        break 'search;
                    }
                }
            }
        }
        let w = found.unwrap_or_else(|| {
            let w = welded.len() as u32;
            welded.push(*v);
            grid.entry((x, y, z)).or_default().push(w);
            w
        });
        id.push(w);
    }
    let mut edges = rustc_hash::FxHashMap::<(u32, u32), u32>::default();
    let mut volume = 0.0f64;
    for t in &mesh.triangles {
        let Some(w) = t
            .iter()
            .map(|&i| id.get(i as usize).copied())
            .collect::<Option<Vec<u32>>>()
        else {
            return false;
        };
        if w[0] == w[1] || w[1] == w[2] || w[0] == w[2] {
            continue;
        }
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize].as_dvec3());
        volume += a.dot(b.cross(c)) / 6.0;
        for (p, q) in [(w[0], w[1]), (w[1], w[2]), (w[2], w[0])] {
            let e = edges.entry((p, q)).or_insert(0);
            *e += 1;
            if *e > 1 {
                return false;
            }
        }
    }
    // an empty or flat mesh encloses no volume
    edges.keys().all(|&(p, q)| edges.contains_key(&(q, p))) && volume > 0.0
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
