//! Nearest-neighbour search (kiddo k-d tree) and Chamfer distance.

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::GeomError;

/// Exact nearest-neighbour index over a fixed set of points (metres, any
/// frame), backed by kiddo's immutable k-d tree.
pub struct NearestNeighbors {
    tree: ImmutableKdTree<f32, 3>,
    len: usize,
}

impl std::fmt::Debug for NearestNeighbors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NearestNeighbors")
            .field("len", &self.len)
            .finish()
    }
}

impl NearestNeighbors {
    /// Builds the index. Fails on an empty or non-finite input.
    pub fn build(points: &[Vec3]) -> Result<Self, GeomError> {
        if points.is_empty() {
            return Err(GeomError::TooFewPoints {
                what: "nearest-neighbour index",
                needed: 1,
                got: 0,
            });
        }
        if let Some(i) = points.iter().position(|p| !p.is_finite()) {
            return Err(GeomError::InvalidArgument {
                name: "points",
                why: format!("point {i} is not finite: {:?}", points[i]),
            });
        }
        let pts: Vec<[f32; 3]> = points.iter().map(|p| p.to_array()).collect();
        let tree =
            ImmutableKdTree::new_from_slice(&pts).map_err(|e| GeomError::InvalidArgument {
                name: "points",
                why: format!("k-d tree: {e:?}"),
            })?;
        Ok(Self {
            tree,
            len: points.len(),
        })
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false: an index holds at least one point.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Index of the nearest indexed point to `q` and its Euclidean distance (metres).
    pub fn nearest(&self, q: Vec3) -> (usize, f32) {
        let r = self
            .tree
            .query(&q.to_array())
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        (r.item as usize, r.distance.max(0.0).sqrt())
    }
}

/// Chamfer statistics between two clouds `a` and `b` (same frame, metres).
/// `a→b` distances are, for each point of `a`, the Euclidean distance to its
/// nearest point in `b`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ChamferStats {
    /// Mean of the `a→b` distances.
    pub mean_ab: f64,
    /// Mean of the `b→a` distances.
    pub mean_ba: f64,
    /// Median of the `a→b` distances.
    pub median_ab: f64,
    /// Median of the `b→a` distances.
    pub median_ba: f64,
    /// Symmetric Chamfer distance: `(mean_ab + mean_ba) / 2`.
    pub mean: f64,
    /// Fraction of `a` within `tolerance` of `b`.
    pub within_ab: f64,
    /// Fraction of `b` within `tolerance` of `a`.
    pub within_ba: f64,
    /// The tolerance used (metres).
    pub tolerance: f64,
}

/// Chamfer distance between `a` and `b` (both non-empty, finite, same
/// frame, metres), with the fraction of points within `tolerance` metres.
pub fn chamfer(a: &[Vec3], b: &[Vec3], tolerance: f64) -> Result<ChamferStats, GeomError> {
    chamfer_against(a, a, b, b, tolerance)
}

/// Chamfer distance between two sampled clouds `a` and `b`, each measured
/// against the *other side's* reference cloud: `a` → `b_ref`, `b` → `a_ref`
/// (same frame, metres; every cloud non-empty and finite). With `a` the
/// voxel representatives of `a_ref` (likewise `b`), two clouds of the same
/// surface score the surface noise rather than the voxel size: a 5 mm
/// voxel's representative lies on average ~2.5 mm from the other side's
/// representative, but well under a millimetre from its dense cloud.
pub fn chamfer_against(
    a: &[Vec3],
    a_ref: &[Vec3],
    b: &[Vec3],
    b_ref: &[Vec3],
    tolerance: f64,
) -> Result<ChamferStats, GeomError> {
    if a.is_empty() || b.is_empty() {
        return Err(GeomError::TooFewPoints {
            what: "chamfer",
            needed: 1,
            got: 0,
        });
    }
    let tree_a = NearestNeighbors::build(a_ref)?;
    let tree_b = NearestNeighbors::build(b_ref)?;
    let side = |from: &[Vec3], to: &NearestNeighbors| -> (f64, f64, f64) {
        let mut d: Vec<f64> = from.iter().map(|p| to.nearest(*p).1 as f64).collect();
        let mean = d.iter().sum::<f64>() / d.len() as f64;
        let within = d.iter().filter(|x| **x <= tolerance).count() as f64 / d.len() as f64;
        d.sort_by(f64::total_cmp);
        let n = d.len();
        let median = if n % 2 == 1 {
            d[n / 2]
        } else {
            0.5 * (d[n / 2 - 1] + d[n / 2])
        };
        (mean, median, within)
    };
    let (mean_ab, median_ab, within_ab) = side(a, &tree_b);
    let (mean_ba, median_ba, within_ba) = side(b, &tree_a);
    Ok(ChamferStats {
        mean_ab,
        mean_ba,
        median_ab,
        median_ba,
        mean: 0.5 * (mean_ab + mean_ba),
        within_ab,
        within_ba,
        tolerance,
    })
}

/// "Is any indexed point within `radius`?" for many queries: a hash grid
/// of cell `radius` over the indexed points (same frame, metres). Much
/// faster than a nearest-neighbour query when most queries are far from
/// every indexed point (an environment scan tested against the robot).
#[derive(Debug, Clone)]
pub struct ProximityGrid {
    radius: f32,
    cells: rustc_hash::FxHashMap<(i32, i32, i32), Vec<Vec3>>,
}

impl ProximityGrid {
    /// Indexes `points` (finite) for radius `radius` (> 0, metres).
    pub fn new(points: &[Vec3], radius: f32) -> Result<Self, GeomError> {
        if !(radius > 0.0 && radius.is_finite()) {
            return Err(GeomError::InvalidArgument {
                name: "radius",
                why: format!("must be a positive distance, got {radius}"),
            });
        }
        let mut cells = rustc_hash::FxHashMap::<(i32, i32, i32), Vec<Vec3>>::default();
        for (i, p) in points.iter().enumerate() {
            if !p.is_finite() {
                return Err(GeomError::InvalidArgument {
                    name: "points",
                    why: format!("point {i} is not finite: {p:?}"),
                });
            }
            cells.entry(Self::cell(*p, radius)).or_default().push(*p);
        }
        Ok(Self { radius, cells })
    }

    fn cell(p: Vec3, radius: f32) -> (i32, i32, i32) {
        let c = (p / radius).floor();
        (c.x as i32, c.y as i32, c.z as i32)
    }

    /// Whether an indexed point lies within the radius of `q` (inclusive).
    pub fn is_near(&self, q: Vec3) -> bool {
        if !q.is_finite() {
            return false;
        }
        let (cx, cy, cz) = Self::cell(q, self.radius);
        let r2 = self.radius * self.radius;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = self.cells.get(&(cx + dx, cy + dy, cz + dz))
                        && v.iter().any(|p| p.distance_squared(q) <= r2)
                    {
                        return true;
                    }
                }
            }
        }
        false
    }
}
