//! A convex view volume for culling: the planes that bound what a camera
//! can keep.

use glam::Vec3;

/// A convex volume bounded by planes in one frame (a camera's optical
/// frame, metres): a point `p` is inside when `n · p + d ≥ 0` for every
/// plane `(n, d)` with unit normal `n` pointing inwards.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewFrustum {
    planes: Vec<(Vec3, f32)>,
}

impl ViewFrustum {
    /// A volume from inward planes `(n, d)`; normals are normalised here
    /// (a zero normal is dropped: it bounds nothing).
    pub fn from_planes(planes: impl IntoIterator<Item = (Vec3, f32)>) -> Self {
        Self {
            planes: planes
                .into_iter()
                .filter_map(|(n, d)| {
                    let l = n.length();
                    (l > 0.0 && l.is_finite()).then(|| (n / l, d / l))
                })
                .collect(),
        }
    }

    /// True when the sphere of `centre` and `radius` (metres) lies wholly
    /// outside, so nothing in it can be inside.
    #[inline]
    pub fn sphere_outside(&self, centre: Vec3, radius: f32) -> bool {
        self.planes.iter().any(|(n, d)| n.dot(centre) + d < -radius)
    }

    /// True when `p` is inside (on a plane counts as inside).
    pub fn contains(&self, p: Vec3) -> bool {
        self.planes.iter().all(|(n, d)| n.dot(p) + d >= 0.0)
    }
}
