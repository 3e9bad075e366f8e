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
    let tree_a = NearestNeighbors::build(a)?;
    let tree_b = NearestNeighbors::build(b)?;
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
