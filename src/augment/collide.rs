//! Collision checks of planned motions with parry: the arm links (convex
//! hulls of their visual geometry), the gripper and the in-hand object
//! against occupancy grids of the environment cloud and the resting objects.
//!
//! An obstacle is an occupied cell of a grid of `cell` metres; a shape
//! collides when the centre of an occupied cell inside its world AABB lies
//! inside the shape (parry's `contains_point`). The resolution is the cell
//! size (1 cm by default): contacts closer than that are not resolved,
//! which is what skills (copied, not planned) need at their endpoints.

use glam::{Quat, Vec3};
use nalgebra::Isometry3;
use parry3d::math::Pose3;
use parry3d::query::PointQuery;
use parry3d::shape::ConvexPolyhedron;

use crate::geom::PointCloud;
use crate::robot::{RobotError, RobotModel};

/// An occupancy grid over a box of the world (metres).
#[derive(Debug, Clone)]
pub struct ObstacleGrid {
    origin: Vec3,
    cell: f32,
    dims: [usize; 3],
    bits: Vec<u64>,
    occupied: usize,
}

impl ObstacleGrid {
    /// An empty grid of `cell` metres covering `[lo, hi]`.
    pub fn new(lo: Vec3, hi: Vec3, cell: f32) -> Self {
        let cell = cell.max(1e-3);
        let ext = ((hi - lo) / cell).ceil().max(Vec3::ONE);
        let dims = [ext.x as usize + 1, ext.y as usize + 1, ext.z as usize + 1];
        let n = dims[0] * dims[1] * dims[2];
        Self {
            origin: lo,
            cell,
            dims,
            bits: vec![0; n.div_ceil(64)],
            occupied: 0,
        }
    }

    /// A grid around `points` (plus `pad` metres) holding them.
    pub fn from_points(points: &[Vec3], cell: f32, pad: f32) -> Self {
        let (mut lo, mut hi) = (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN));
        for p in points.iter().filter(|p| p.is_finite()) {
            lo = lo.min(*p);
            hi = hi.max(*p);
        }
        if lo.x > hi.x {
            (lo, hi) = (Vec3::ZERO, Vec3::ZERO);
        }
        let mut g = Self::new(lo - pad, hi + pad, cell);
        g.insert(points);
        g
    }

    fn index(&self, c: [i64; 3]) -> Option<usize> {
        if c.iter()
            .zip(&self.dims)
            .all(|(v, d)| *v >= 0 && (*v as usize) < *d)
        {
            Some((c[2] as usize * self.dims[1] + c[1] as usize) * self.dims[0] + c[0] as usize)
        } else {
            None
        }
    }

    fn cell_of(&self, p: Vec3) -> [i64; 3] {
        let c = ((p - self.origin) / self.cell).floor();
        [c.x as i64, c.y as i64, c.z as i64]
    }

    /// Marks the cells of `points` (points outside the grid are ignored).
    pub fn insert(&mut self, points: &[Vec3]) {
        for p in points.iter().filter(|p| p.is_finite()) {
            if let Some(i) = self.index(self.cell_of(*p)) {
                let (w, b) = (i / 64, 1u64 << (i % 64));
                if self.bits[w] & b == 0 {
                    self.bits[w] |= b;
                    self.occupied += 1;
                }
            }
        }
    }

    /// Occupied cells.
    pub fn occupied(&self) -> usize {
        self.occupied
    }

    /// Whether an occupied cell's centre lies inside `shape` at `world_from_shape`.
    pub fn hits(&self, shape: &ConvexPolyhedron, world_from_shape: &Pose3) -> bool {
        if self.occupied == 0 {
            return false;
        }
        let aabb = shape.aabb(world_from_shape);
        let lo = self.cell_of(aabb.mins);
        let hi = self.cell_of(aabb.maxs);
        let clamp = |v: i64, d: usize| v.clamp(0, d as i64 - 1);
        if (0..3).any(|k| hi[k] < 0 || lo[k] >= self.dims[k] as i64) {
            return false;
        }
        for z in clamp(lo[2], self.dims[2])..=clamp(hi[2], self.dims[2]) {
            for y in clamp(lo[1], self.dims[1])..=clamp(hi[1], self.dims[1]) {
                for x in clamp(lo[0], self.dims[0])..=clamp(hi[0], self.dims[0]) {
                    let Some(i) = self.index([x, y, z]) else {
                        continue;
                    };
                    if self.bits[i / 64] & (1u64 << (i % 64)) == 0 {
                        continue;
                    }
                    let centre =
                        self.origin + (Vec3::new(x as f32, y as f32, z as f32) + 0.5) * self.cell;
                    if shape.contains_point(world_from_shape, centre) {
                        return true;
                    }
                }
            }
        }
        false
    }
}

/// parry pose of an isometry.
pub fn pose3(a_from_b: &Isometry3<f64>) -> Pose3 {
    let t = a_from_b.translation.vector;
    let q = a_from_b.rotation;
    Pose3::from_parts(
        Vec3::new(t.x as f32, t.y as f32, t.z as f32),
        Quat::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32).normalize(),
    )
}

/// The convex hull of a cloud (its frame), if it has volume.
pub fn hull_of(cloud: &PointCloud) -> Option<ConvexPolyhedron> {
    if cloud.len() < 4 {
        return None;
    }
    ConvexPolyhedron::from_convex_hull(&cloud.xyz)
}

/// Convex collision shapes of a robot model's moving links: per link the
/// hulls of its visuals (link frame). Links that no joint moves (the
/// mounting base) are left out: they cannot collide because of a motion.
#[derive(Debug, Clone)]
pub struct LinkShapes {
    /// `(link index, hull)` pairs.
    pub shapes: Vec<(usize, ConvexPolyhedron)>,
}

impl LinkShapes {
    /// Builds the hulls of `model`'s visuals (meshes via `search_path`).
    pub fn new(model: &RobotModel, search_path: &[std::path::PathBuf]) -> Result<Self, RobotError> {
        let meshes = model.visual_meshes(search_path)?;
        let zero = vec![0.0; model.dof()];
        let bent: Vec<f64> = (0..model.dof()).map(|i| 0.3 + 0.01 * i as f64).collect();
        let a = model.link_poses(&zero)?;
        let b = model.link_poses(&bent)?;
        let mut shapes = Vec::new();
        for (li, parts) in meshes.iter().enumerate() {
            let (e, r) = crate::geom::pose_error(&a[li], &b[li]);
            if e < 1e-9 && r < 1e-9 {
                continue;
            }
            for (mesh, _) in parts {
                if let Some(h) = ConvexPolyhedron::from_convex_hull(&mesh.vertices) {
                    shapes.push((li, h));
                }
            }
        }
        Ok(Self { shapes })
    }
}
