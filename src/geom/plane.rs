//! Plane fitting: RANSAC followed by least-squares refinement. Used to fit
//! the tabletop and define the world frame (z up, XY on the table).

use glam::Vec3;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::GeomError;

/// A plane `normal · p + offset = 0` in the frame of the points it was fitted
/// to; `normal` is unit length, `offset` in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    /// Unit normal.
    pub normal: Vector3<f64>,
    /// Signed offset (metres): `-normal · p` for any point `p` on the plane.
    pub offset: f64,
}

impl Plane {
    /// Signed distance (metres) of `p` from the plane, positive on the normal's side.
    pub fn signed_distance(&self, p: Vector3<f64>) -> f64 {
        self.normal.dot(&p) + self.offset
    }

    /// The same plane with its normal flipped if needed so that it points
    /// to the same side as `toward` (e.g. the camera position: normal up, toward the viewer).
    pub fn oriented_toward(self, toward: Vector3<f64>) -> Self {
        if self.signed_distance(toward) < 0.0 {
            Self {
                normal: -self.normal,
                offset: -self.offset,
            }
        } else {
            self
        }
    }

    /// `points_from_plane`: a frame whose z axis is the normal and whose
    /// origin is `origin_hint` projected onto the plane; its x axis is
    /// `x_hint` projected onto the plane (or any perpendicular when
    /// `x_hint` is parallel to the normal). With the plane fitted to a
    /// tabletop in the camera frame and its normal oriented up, this is
    /// `cam_from_world` for the table world frame.
    pub fn frame(&self, origin_hint: Vector3<f64>, x_hint: Vector3<f64>) -> Isometry3<f64> {
        let z = self.normal;
        let origin = origin_hint - z * self.signed_distance(origin_hint);
        let mut x = x_hint - z * z.dot(&x_hint);
        if x.norm() < 1e-9 {
            x = z.cross(&if z.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            });
        }
        let x = x.normalize();
        let y = z.cross(&x);
        let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        Isometry3::from_parts(
            Translation3::from(origin),
            UnitQuaternion::from_rotation_matrix(&rot),
        )
    }
}

/// RANSAC parameters for [`fit_plane_ransac`].
#[derive(Debug, Clone, Copy)]
pub struct RansacParams {
    /// Number of 3-point hypotheses.
    pub iterations: usize,
    /// Inlier distance (metres).
    pub inlier_threshold: f64,
    /// Least-squares refinement passes on the inliers after RANSAC.
    pub refine_passes: usize,
    /// Seed of the hypothesis sampler (same seed, same plane).
    pub seed: u64,
}

impl Default for RansacParams {
    fn default() -> Self {
        Self {
            iterations: 500,
            inlier_threshold: 0.005,
            refine_passes: 3,
            seed: 0,
        }
    }
}

/// Result of a plane fit.
#[derive(Debug, Clone, Copy)]
pub struct PlaneFit {
    /// The refined plane.
    pub plane: Plane,
    /// Number of inliers of the refined plane.
    pub inliers: usize,
    /// RMS distance of those inliers to the plane (metres).
    pub rms: f64,
}

/// Fits the dominant plane of `points` (any frame, metres): RANSAC over
/// seeded 3-point hypotheses, then total-least-squares refinement (smallest
/// eigenvector of the inlier covariance) repeated `refine_passes` times with
/// the inliers re-selected each pass. Non-finite points are ignored.
pub fn fit_plane_ransac(points: &[Vec3], params: &RansacParams) -> Result<PlaneFit, GeomError> {
    let pts: Vec<Vector3<f64>> = points
        .iter()
        .filter(|p| p.is_finite())
        .map(|p| Vector3::new(p.x as f64, p.y as f64, p.z as f64))
        .collect();
    if pts.len() < 3 {
        return Err(GeomError::TooFewPoints {
            what: "plane fit",
            needed: 3,
            got: pts.len(),
        });
    }
    if params.inlier_threshold.is_nan() || params.inlier_threshold <= 0.0 {
        return Err(GeomError::InvalidArgument {
            name: "inlier_threshold",
            why: format!("must be > 0, got {}", params.inlier_threshold),
        });
    }
    let thr = params.inlier_threshold;
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let count = |pl: &Plane| {
        pts.iter()
            .filter(|p| pl.signed_distance(**p).abs() <= thr)
            .count()
    };
    let mut best: Option<(Plane, usize)> = None;
    for _ in 0..params.iterations.max(1) {
        let a = pts[rng.random_range(0..pts.len())];
        let b = pts[rng.random_range(0..pts.len())];
        let c = pts[rng.random_range(0..pts.len())];
        let n = (b - a).cross(&(c - a));
        let norm = n.norm();
        if norm < 1e-12 {
            continue;
        }
        let normal = n / norm;
        let plane = Plane {
            normal,
            offset: -normal.dot(&a),
        };
        let k = count(&plane);
        if best.is_none_or(|(_, bk)| k > bk) {
            best = Some((plane, k));
        }
    }
    let (mut plane, _) = best.ok_or(GeomError::TooFewPoints {
        what: "plane fit (non-collinear)",
        needed: 3,
        got: 0,
    })?;
    let mut inliers: Vec<Vector3<f64>> = Vec::new();
    for _ in 0..params.refine_passes {
        inliers.clear();
        inliers.extend(
            pts.iter()
                .filter(|p| plane.signed_distance(**p).abs() <= thr),
        );
        if inliers.len() < 3 {
            break;
        }
        let refined = least_squares_plane(&inliers);
        // keep the orientation of the previous estimate
        plane = if refined.normal.dot(&plane.normal) < 0.0 {
            Plane {
                normal: -refined.normal,
                offset: -refined.offset,
            }
        } else {
            refined
        };
    }
    let (n, ss) = pts
        .iter()
        .map(|p| plane.signed_distance(*p))
        .filter(|d| d.abs() <= thr)
        .fold((0usize, 0.0f64), |(n, s), d| (n + 1, s + d * d));
    if n < 3 {
        return Err(GeomError::TooFewPoints {
            what: "plane fit inliers",
            needed: 3,
            got: n,
        });
    }
    Ok(PlaneFit {
        plane,
        inliers: n,
        rms: (ss / n as f64).sqrt(),
    })
}

/// Total-least-squares plane through `pts` (at least 3).
fn least_squares_plane(pts: &[Vector3<f64>]) -> Plane {
    let c = pts.iter().fold(Vector3::zeros(), |s, p| s + p) / pts.len() as f64;
    let mut cov = Matrix3::zeros();
    for p in pts {
        let d = p - c;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let (imin, _) =
        eig.eigenvalues
            .iter()
            .enumerate()
            .fold(
                (0, f64::INFINITY),
                |(bi, bv), (i, v)| if *v < bv { (i, *v) } else { (bi, bv) },
            );
    let normal = eig.eigenvectors.column(imin).normalize();
    Plane {
        normal,
        offset: -normal.dot(&c),
    }
}
