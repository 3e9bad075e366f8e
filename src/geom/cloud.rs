//! The point cloud type.

use glam::Vec3;
use nalgebra::Isometry3;

use super::se3::affine_f32;

/// An 8-bit RGB colour.
pub type Rgb = [u8; 3];

/// A point cloud: positions in metres (`f32`) in one frame, known to the
/// code that holds it, and optional per-point colours.
///
/// Properties:
/// - `rgb`, when present, has exactly one entry per point (every method
///   keeps this invariant; code that pushes to the public fields directly
///   must keep it too, [`PointCloud::is_consistent`] checks it);
/// - [`PointCloud::clear`] keeps the allocations, so a cloud reused per frame
///   stops allocating after the first frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Positions, metres.
    pub xyz: Vec<Vec3>,
    /// Colours, one per point, or `None` for an uncoloured cloud.
    pub rgb: Option<Vec<Rgb>>,
}

impl PointCloud {
    /// An empty, uncoloured cloud.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty cloud with room for `n` points, coloured when `with_rgb`.
    pub fn with_capacity(n: usize, with_rgb: bool) -> Self {
        Self {
            xyz: Vec::with_capacity(n),
            rgb: with_rgb.then(|| Vec::with_capacity(n)),
        }
    }

    /// An uncoloured cloud owning `xyz`.
    pub fn from_xyz(xyz: Vec<Vec3>) -> Self {
        Self { xyz, rgb: None }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// True when the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// True when colours are present or absent consistently.
    pub fn is_consistent(&self) -> bool {
        self.rgb.as_ref().is_none_or(|c| c.len() == self.xyz.len())
    }

    /// Removes all points, keeping the allocations and the coloured/uncoloured choice.
    pub fn clear(&mut self) {
        self.xyz.clear();
        if let Some(c) = self.rgb.as_mut() {
            c.clear();
        }
    }

    /// Keeps the first `n` points (all of them when there are fewer).
    pub fn truncate(&mut self, n: usize) {
        self.xyz.truncate(n);
        if let Some(c) = self.rgb.as_mut() {
            c.truncate(n);
        }
    }

    /// Appends one point; `rgb` is stored when the cloud is coloured and
    /// ignored otherwise (an uncoloured point in a coloured cloud is black).
    pub fn push(&mut self, p: Vec3, rgb: Option<Rgb>) {
        self.xyz.push(p);
        if let Some(c) = self.rgb.as_mut() {
            c.push(rgb.unwrap_or([0, 0, 0]));
        }
    }

    /// Transforms every point in place: `p ← a_from_b * p` (the cloud moves
    /// from frame `b` to frame `a`).
    pub fn transform_in_place(&mut self, a_from_b: &Isometry3<f64>) {
        let m = affine_f32(a_from_b);
        for p in &mut self.xyz {
            *p = m.transform_point3(*p);
        }
    }

    /// Appends `other` (in frame `b`) transformed into this cloud's frame
    /// `a`. Colours are copied when both are coloured; when only `self` is
    /// coloured the new points get `fill_rgb`.
    pub fn extend_transformed(
        &mut self,
        other: &PointCloud,
        a_from_b: &Isometry3<f64>,
        fill_rgb: Rgb,
    ) {
        let m = affine_f32(a_from_b);
        self.xyz
            .extend(other.xyz.iter().map(|p| m.transform_point3(*p)));
        if let Some(c) = self.rgb.as_mut() {
            match &other.rgb {
                Some(oc) => c.extend_from_slice(oc),
                None => c.resize(self.xyz.len(), fill_rgb),
            }
        }
    }

    /// Appends another cloud in the same frame (see [`Self::extend_transformed`] for colours).
    pub fn extend_from(&mut self, other: &PointCloud, fill_rgb: Rgb) {
        self.xyz.extend_from_slice(&other.xyz);
        if let Some(c) = self.rgb.as_mut() {
            match &other.rgb {
                Some(oc) => c.extend_from_slice(oc),
                None => c.resize(self.xyz.len(), fill_rgb),
            }
        }
    }

    /// Keeps the points at `indices` (in that order), writing into `out`
    /// (cleared first; its colour choice follows `self`).
    pub fn select_into(&self, indices: &[usize], out: &mut PointCloud) {
        out.xyz.clear();
        out.xyz.extend(indices.iter().map(|&i| self.xyz[i]));
        match (&self.rgb, &mut out.rgb) {
            (Some(c), Some(oc)) => {
                oc.clear();
                oc.extend(indices.iter().map(|&i| c[i]));
            }
            (Some(c), none @ None) => *none = Some(indices.iter().map(|&i| c[i]).collect()),
            (None, oc) => *oc = None,
        }
    }

    /// Axis-aligned bounds `(min, max)` of the finite points, or `None` when there are none.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        let mut it = self.xyz.iter().filter(|p| p.is_finite());
        let first = *it.next()?;
        Some(it.fold((first, first), |(lo, hi), p| (lo.min(*p), hi.max(*p))))
    }

    /// Mean of the points, or `None` for an empty cloud.
    pub fn centroid(&self) -> Option<Vec3> {
        if self.xyz.is_empty() {
            return None;
        }
        let sum = self
            .xyz
            .iter()
            .fold(glam::DVec3::ZERO, |s, p| s + p.as_dvec3());
        Some((sum / self.xyz.len() as f64).as_vec3())
    }
}
