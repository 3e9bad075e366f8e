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

#[cfg(test)]
mod tests {
    //! The grid and the shapes against geometry computed here: a box's
    //! containment from its half extents in its own frame, cells from
    //! `floor((p - lo) / cell)`, transforms by nalgebra.
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::BTreeSet;

    fn box_hull(h: Vec3) -> ConvexPolyhedron {
        let mut v = Vec::new();
        for sx in [-1.0, 1.0] {
            for sy in [-1.0, 1.0] {
                for sz in [-1.0, 1.0] {
                    v.push(Vec3::new(sx * h.x, sy * h.y, sz * h.z));
                }
            }
        }
        ConvexPolyhedron::from_convex_hull(&v).expect("a box has volume")
    }

    fn random_iso(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> Isometry3<f64> {
        let t = Vector3::new(
            rng.random_range(lo..hi),
            rng.random_range(lo..hi),
            rng.random_range(lo..hi),
        );
        let axis = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0f64),
        );
        let angle = rng.random_range(-3.0..3.0);
        Isometry3::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_scaled_axis(axis.normalize() * angle),
        )
    }

    /// The centre of the cell of `p` in a grid of `cell` metres starting at `lo`.
    fn centre_of(p: Vec3, lo: Vec3, cell: f32) -> Vec3 {
        lo + (((p - lo) / cell).floor() + 0.5) * cell
    }

    #[test]
    fn a_box_hits_exactly_when_an_occupied_cell_centre_lies_inside_it() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (lo, hi, cell) = (Vec3::new(-0.2, 0.1, 0.0), Vec3::new(0.3, 0.5, 0.25), 0.02);
        let (mut hits, mut misses, mut near_edge) = (0, 0, 0);
        for _ in 0..300 {
            let n = rng.random_range(1..40);
            let pts: Vec<Vec3> = (0..n)
                .map(|_| {
                    Vec3::new(
                        rng.random_range(lo.x..hi.x),
                        rng.random_range(lo.y..hi.y),
                        rng.random_range(lo.z..hi.z),
                    )
                })
                .collect();
            let mut g = ObstacleGrid::new(lo, hi, cell);
            g.insert(&pts);
            // boxes of 1-15 cm half extents anywhere around (and past) the grid
            let h = Vec3::new(
                rng.random_range(0.01..0.15),
                rng.random_range(0.01..0.15),
                rng.random_range(0.01..0.15),
            );
            // half of them centred near a point, half anywhere
            let mut iso = random_iso(&mut rng, -0.3, 0.6);
            if rng.random_bool(0.5) {
                let p = pts[0];
                iso.translation.vector = Vector3::new(p.x as f64, p.y as f64, p.z as f64)
                    + Vector3::new(
                        rng.random_range(-0.1..0.1),
                        rng.random_range(-0.1..0.1),
                        rng.random_range(-0.1..0.1),
                    );
            }
            let shape_from_world = iso.inverse();
            let mut inside = false;
            let mut edge = false;
            for p in &pts {
                let c = centre_of(*p, lo, cell);
                let l =
                    shape_from_world * nalgebra::Point3::new(c.x as f64, c.y as f64, c.z as f64);
                let margin = (h.x as f64 - l.x.abs())
                    .min(h.y as f64 - l.y.abs())
                    .min(h.z as f64 - l.z.abs());
                edge |= margin.abs() < 1e-4;
                inside |= margin > 0.0;
            }
            if edge {
                // a centre on a face: float rounding decides, not the grid
                near_edge += 1;
                continue;
            }
            assert_eq!(
                g.hits(&box_hull(h), &pose3(&iso)),
                inside,
                "box {h} at {iso}"
            );
            if inside {
                hits += 1;
            } else {
                misses += 1;
            }
        }
        assert!(hits > 60 && misses > 60, "{hits} hits, {misses} misses");
        assert!(near_edge < 10);
    }

    #[test]
    fn the_corner_cells_and_shapes_past_the_grid_are_handled() {
        let (lo, hi, cell) = (Vec3::ZERO, Vec3::splat(0.1), 0.01);
        let b = box_hull(Vec3::splat(0.004));
        let at = |x: f64, y: f64, z: f64| pose3(&Isometry3::translation(x, y, z));
        for corner in [Vec3::splat(0.003), Vec3::splat(0.097)] {
            let mut g = ObstacleGrid::new(lo, hi, cell);
            g.insert(&[corner]);
            assert_eq!(g.occupied(), 1);
            let c = centre_of(corner, lo, cell);
            let (x, y, z) = (c.x as f64, c.y as f64, c.z as f64);
            assert!(g.hits(&b, &at(x, y, z)), "on the cell at {corner}");
            // a box reaching in from outside the grid on every side still finds it
            let big = box_hull(Vec3::splat(0.2));
            assert!(g.hits(&big, &at(x, y, z)));
            // beside it (one cell away) nothing
            assert!(!g.hits(&b, &at(x + 0.01, y, z)));
            assert!(!g.hits(&b, &at(x, y - 0.01, z)));
            assert!(!g.hits(&b, &at(x, y, z + 0.01)));
            // wholly outside the grid, on either side of every axis
            for k in 0..3 {
                for s in [-1.0, 1.0] {
                    let mut p = [0.05, 0.05, 0.05];
                    p[k] += s * 0.2;
                    assert!(!g.hits(&b, &at(p[0], p[1], p[2])), "axis {k} side {s}");
                }
            }
        }
        // an empty grid hits nothing, not even a shape covering it
        let g = ObstacleGrid::new(lo, hi, cell);
        assert!(!g.hits(&box_hull(Vec3::splat(1.0)), &at(0.05, 0.05, 0.05)));
    }

    #[test]
    fn cells_are_counted_once_and_points_outside_or_not_finite_are_ignored() {
        let (lo, hi, cell) = (Vec3::ZERO, Vec3::new(0.1, 0.2, 0.3), 0.01);
        let mut g = ObstacleGrid::new(lo, hi, cell);
        g.insert(&[
            Vec3::new(0.015, 0.015, 0.015),
            Vec3::new(0.019, 0.011, 0.012),
        ]);
        assert_eq!(g.occupied(), 1, "two points in one cell");
        g.insert(&[Vec3::new(0.015, 0.015, 0.015)]);
        assert_eq!(g.occupied(), 1, "the same point again");
        g.insert(&[
            Vec3::new(0.025, 0.015, 0.015),
            Vec3::new(0.015, 0.025, 0.015),
            Vec3::new(0.015, 0.015, 0.025),
        ]);
        assert_eq!(g.occupied(), 4, "a neighbour along each axis");
        g.insert(&[
            Vec3::new(-0.005, 0.05, 0.05),
            Vec3::new(0.05, -0.005, 0.05),
            Vec3::new(0.05, 0.05, -0.005),
            Vec3::new(0.5, 0.05, 0.05),
            Vec3::new(0.05, 0.5, 0.05),
            Vec3::new(0.05, 0.05, 0.5),
            Vec3::new(f32::NAN, 0.05, 0.05),
            Vec3::new(0.05, f32::INFINITY, 0.05),
        ]);
        assert_eq!(g.occupied(), 4, "outside or not finite");
        // every cell of a dense fill of the box is distinct: the grid covers [lo, hi]
        let mut g = ObstacleGrid::new(lo, hi, cell);
        let mut cells = BTreeSet::new();
        let mut pts = Vec::new();
        for i in 0..10 {
            for j in 0..20 {
                for k in 0..30 {
                    let p = Vec3::new(i as f32, j as f32, k as f32) * cell + 0.005;
                    cells.insert((i, j, k));
                    pts.push(p);
                }
            }
        }
        g.insert(&pts);
        assert_eq!(g.occupied(), cells.len());
        assert_eq!(g.occupied(), 6000);
    }

    #[test]
    fn a_grid_from_points_holds_them_all_and_its_pad_is_empty() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<Vec3> = (0..500)
            .map(|_| {
                Vec3::new(
                    rng.random_range(0.4..0.9),
                    rng.random_range(-0.3..0.1),
                    rng.random_range(0.7..0.8),
                )
            })
            .chain([Vec3::new(f32::NAN, 0.0, 0.0), Vec3::splat(f32::INFINITY)])
            .collect();
        let (cell, pad) = (0.02, 0.05);
        let g = ObstacleGrid::from_points(&pts, cell, pad);
        let finite: Vec<Vec3> = pts.iter().copied().filter(|p| p.is_finite()).collect();
        let lo = finite.iter().fold(Vec3::splat(f32::MAX), |a, p| a.min(*p)) - pad;
        let distinct: BTreeSet<[i64; 3]> = finite
            .iter()
            .map(|p| {
                let c = ((*p - lo) / cell).floor();
                [c.x as i64, c.y as i64, c.z as i64]
            })
            .collect();
        assert_eq!(
            g.occupied(),
            distinct.len(),
            "every finite point, once per cell"
        );
        // a small box on each point hits; in the pad (no points) nothing
        let b = box_hull(Vec3::splat(0.011));
        for p in finite.iter().step_by(37) {
            let iso = Isometry3::translation(p.x as f64, p.y as f64, p.z as f64);
            assert!(g.hits(&b, &pose3(&iso)), "at {p}");
        }
        let small = box_hull(Vec3::splat(0.005));
        let pad_at = Isometry3::translation(0.4 - 0.03, -0.1, 0.75);
        assert!(!g.hits(&small, &pose3(&pad_at)));
        // no finite point: an empty grid
        let g = ObstacleGrid::from_points(&[Vec3::splat(f32::NAN)], cell, pad);
        assert_eq!(g.occupied(), 0);
        let g = ObstacleGrid::from_points(&[], cell, pad);
        assert_eq!(g.occupied(), 0);
    }

    #[test]
    fn a_single_point_or_a_flat_cloud_is_held_where_it_is() {
        // one point, and a wall of points sharing x (or y, or z): the grid's
        // box is flat along that axis and must still hold them
        let b = box_hull(Vec3::splat(0.006));
        let p = Vec3::new(0.52, -0.31, 0.87);
        let g = ObstacleGrid::from_points(&[p], 0.01, 0.0);
        assert_eq!(g.occupied(), 1);
        let at = |q: Vec3| pose3(&Isometry3::translation(q.x as f64, q.y as f64, q.z as f64));
        assert!(g.hits(&b, &at(p)));
        for k in 0..3 {
            let wall: Vec<Vec3> = (0..20)
                .map(|i| {
                    let mut q = [0.3 + 0.02 * i as f32, 0.6 - 0.02 * i as f32, 0.9];
                    q[k] = 0.75;
                    Vec3::from(q)
                })
                .collect();
            let g = ObstacleGrid::from_points(&wall, 0.01, 0.02);
            assert_eq!(g.occupied(), 20, "axis {k}");
            for q in &wall {
                assert!(g.hits(&b, &at(*q)), "axis {k}: {q}");
            }
        }
    }

    #[test]
    fn a_point_past_the_grid_is_no_obstacle_anywhere_else() {
        // points just past the far end of an axis must not reappear at the
        // near end of the next row (or anywhere else in the grid)
        let (lo, hi, cell) = (Vec3::ZERO, Vec3::splat(0.1), 0.01);
        for k in 0..3 {
            let mut g = ObstacleGrid::new(lo, hi, cell);
            let past: Vec<Vec3> = [0.5f32, 1.5, 2.5, 3.5]
                .iter()
                .map(|f| {
                    let mut q = [0.055; 3];
                    q[k] = 0.1 + f * cell;
                    Vec3::from(q)
                })
                .collect();
            g.insert(&past);
            // a box over the whole grid but the last 3 cm of axis k
            let mut h = [0.1f64; 3];
            let mut c = [0.05f64; 3];
            h[k] = 0.06;
            c[k] = 0.01;
            let far_side = box_hull(Vec3::new(h[0] as f32, h[1] as f32, h[2] as f32));
            let iso = Isometry3::translation(c[0], c[1], c[2]);
            assert!(!g.hits(&far_side, &pose3(&iso)), "axis {k}");
            assert!(g.occupied() <= past.len());
        }
    }

    #[test]
    fn pose3_moves_points_as_the_isometry_does() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..100 {
            let iso = random_iso(&mut rng, -2.0, 2.0);
            let p = nalgebra::Point3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0f64),
            );
            let want = iso * p;
            let got = pose3(&iso).transform_point(Vec3::new(p.x as f32, p.y as f32, p.z as f32));
            let err = (Vec3::new(want.x as f32, want.y as f32, want.z as f32) - got).length();
            assert!(err < 1e-5, "{err} for {iso}");
        }
    }

    #[test]
    fn a_hull_needs_four_points_with_volume_and_contains_what_they_span() {
        let cloud = |v: &[[f32; 3]]| PointCloud {
            xyz: v.iter().map(|p| Vec3::from(*p)).collect(),
            ..Default::default()
        };
        assert!(hull_of(&cloud(&[[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])).is_none());
        let tet = [[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let h = hull_of(&cloud(&tet)).expect("a tetrahedron has volume");
        let id = Pose3::IDENTITY;
        assert!(h.contains_point(&id, Vec3::splat(0.2)));
        assert!(
            !h.contains_point(&id, Vec3::splat(0.4)),
            "past the slanted face"
        );
        assert!(!h.contains_point(&id, Vec3::new(-0.1, 0.1, 0.1)));
    }

    #[test]
    fn link_shapes_are_the_links_a_joint_moves_and_only_those() {
        let rig = crate::robot::builtin_rig("ur5e").expect("the built-in UR5e rig");
        let model = &rig.arms[0].model;
        let shapes = LinkShapes::new(model, &rig.search_path).expect("its meshes load");
        let names: BTreeSet<&str> = shapes
            .shapes
            .iter()
            .map(|(li, _)| model.links[*li].name.as_str())
            .collect();
        // the mounting base and its fixed inertia frame never move
        assert!(!names.contains("base_link_inertia"), "{names:?}");
        assert!(!names.contains("base_link"), "{names:?}");
        // the shoulder only turns about its own origin (no translation), a
        // finger only slides (no rotation): both are moved and both are shapes
        for moved in [
            "shoulder_link",
            "upper_arm_link",
            "forearm_link",
            "wrist_1_link",
            "wrist_2_link",
            "wrist_3_link",
            "wsg50_body",
            "wsg50_finger_left",
            "wsg50_finger_right",
        ] {
            assert!(names.contains(moved), "{moved} missing from {names:?}");
        }
    }
}
