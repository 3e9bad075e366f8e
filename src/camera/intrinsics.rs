//! Pinhole intrinsics and depth range.

use glam::Vec3;
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics of a depth camera, in pixels, for an image of
/// `width` x `height`. Convention of OpenCV/ROS factory calibrations: the
/// centre of integer pixel `(u, v)` is the ray through
/// `((u - cx) / fx, (v - cy) / fy, 1)` in the optical frame (x right, y
/// down, z forward); no lens distortion (depth streams are rectified).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PinholeIntrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl PinholeIntrinsics {
    /// Projects a point in the optical frame (metres) to continuous pixel
    /// coordinates `(u, v)` and its depth `z`; `None` behind or on the camera plane.
    #[inline]
    pub fn project(&self, p_cam: Vec3) -> Option<(f32, f32, f32)> {
        if p_cam.z.is_nan() || p_cam.z <= 0.0 {
            return None;
        }
        let iz = 1.0 / p_cam.z;
        Some((
            self.fx as f32 * p_cam.x * iz + self.cx as f32,
            self.fy as f32 * p_cam.y * iz + self.cy as f32,
            p_cam.z,
        ))
    }

    /// Projects to the integer pixel whose centre is nearest the ray, or
    /// `None` when it is behind the camera, not finite or outside the
    /// image. This is the one pixel rule of the processing (its z-buffer,
    /// fill and colours): `floor(x·(1/z)·fx + cx + 0.5)` and the same for
    /// `v`, in `f32` in that order, so every caller puts a point on a pixel
    /// boundary in the same pixel.
    #[inline]
    pub fn project_to_pixel(&self, p_cam: Vec3) -> Option<(u32, u32, f32)> {
        let (u, v) = self.pixel_coords(p_cam);
        let z = p_cam.z;
        // every comparison is false for NaN
        let ok = z > 0.0
            && z <= f32::MAX
            && u >= 0.0
            && v >= 0.0
            && u < self.width as f32
            && v < self.height as f32;
        ok.then_some((u as u32, v as u32, z))
    }

    /// The continuous pixel coordinates plus one half of [`Self::project_to_pixel`]
    /// (their `floor` is the pixel): `x·(1/z)·fx + cx + 0.5`, `y·(1/z)·fy +
    /// cy + 0.5`, in `f32`. Plain multiply-add (`f32::mul_add` is a libm
    /// call on CPUs built without FMA), so a loop of them vectorises.
    #[inline(always)]
    pub(crate) fn pixel_coords(&self, p_cam: Vec3) -> (f32, f32) {
        let iz = 1.0 / p_cam.z;
        (
            p_cam.x * iz * self.fx as f32 + self.cx as f32 + 0.5,
            p_cam.y * iz * self.fy as f32 + self.cy as f32 + 0.5,
        )
    }

    /// Back-projects pixel `(u, v)` at depth `z` metres to the optical frame.
    #[inline]
    pub fn unproject(&self, u: f64, v: f64, z: f32) -> Vec3 {
        Vec3::new(
            (((u - self.cx) / self.fx) as f32) * z,
            (((v - self.cy) / self.fy) as f32) * z,
            z,
        )
    }

    /// The view volume of the pixel rectangle `rect` (the whole image when
    /// `None`) out to depth `far_m`, in the optical frame, one pixel wider
    /// on every side: a point projecting into `rect` (to its nearest pixel
    /// centre) at a depth in `(0, far_m]` is inside. For culling.
    pub fn frustum(&self, rect: Option<super::PixelRect>, far_m: f32) -> crate::geom::ViewFrustum {
        let (u0, u1, v0, v1) = match rect {
            Some(r) => (r.u0 as f64, r.u1 as f64, r.v0 as f64, r.v1 as f64),
            None => (0.0, self.width as f64, 0.0, self.height as f64),
        };
        // pixel u holds the continuous coordinates [u - 0.5, u + 0.5)
        let (ul, ur) = (u0 - 1.5, u1 + 0.5);
        let (vt, vb) = (v0 - 1.5, v1 + 0.5);
        let f = |x: f64, y: f64, z: f64| Vec3::new(x as f32, y as f32, z as f32);
        crate::geom::ViewFrustum::from_planes([
            // x fx + (cx - ul) z >= 0: right of the left edge
            (f(self.fx, 0.0, self.cx - ul), 0.0),
            (f(-self.fx, 0.0, ur - self.cx), 0.0),
            (f(0.0, self.fy, self.cy - vt), 0.0),
            (f(0.0, -self.fy, vb - self.cy), 0.0),
            (Vec3::Z, 0.0),
            (-Vec3::Z, far_m),
        ])
    }

    /// Horizontal and vertical field of view, radians.
    pub fn fov(&self) -> (f64, f64) {
        (
            (self.cx / self.fx).atan() + ((self.width as f64 - self.cx) / self.fx).atan(),
            (self.cy / self.fy).atan() + ((self.height as f64 - self.cy) / self.fy).atan(),
        )
    }

    /// Checks the values are finite and positive where they must be.
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 {
            return Err(format!(
                "width/height must be > 0, got {}x{}",
                self.width, self.height
            ));
        }
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!(
                    "{name} must be a finite positive number of pixels, got {v}"
                ));
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(format!("{name} must be finite, got {v}"));
            }
        }
        Ok(())
    }
}

/// Valid depth range of a sensor mode, metres along the optical axis (z).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthRange {
    /// Nearest valid depth, metres.
    pub min_m: f32,
    /// Farthest valid depth, metres.
    pub max_m: f32,
}

impl DepthRange {
    /// True when `z` (metres) lies in `[min_m, max_m]`.
    #[inline]
    pub fn contains(&self, z: f32) -> bool {
        z >= self.min_m && z <= self.max_m
    }

    /// Checks `0 <= min_m < max_m`, both finite.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.min_m.is_finite()
            && self.max_m.is_finite()
            && self.min_m >= 0.0
            && self.min_m < self.max_m)
        {
            return Err(format!(
                "need 0 <= min_m < max_m, got min_m {} max_m {}",
                self.min_m, self.max_m
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_takes_the_pixel_whose_centre_is_nearest_and_the_image_ends_at_its_edge() {
        // fx = fy = 1, cx = cy = 0 at z = 1: the continuous coordinate is x
        // itself, so the half-pixel edges are exact in f32
        let k = PinholeIntrinsics {
            width: 4,
            height: 3,
            fx: 1.0,
            fy: 1.0,
            cx: 0.0,
            cy: 0.0,
        };
        let at = |x: f32, y: f32| {
            k.project_to_pixel(Vec3::new(x, y, 1.0))
                .map(|(u, v, _)| (u, v))
        };
        // a point on the edge between two pixels takes the later one
        assert_eq!(at(0.5, 0.5), Some((1, 1)));
        assert_eq!(at(0.4999, 1.4999), Some((0, 1)));
        // the image's first pixel reaches half a pixel left of its centre
        assert_eq!(at(-0.5, -0.5), Some((0, 0)));
        assert_eq!(at(-0.5001, 0.0), None);
        assert_eq!(at(0.0, -0.5001), None);
        // and its last one half a pixel right of its centre, not including the edge
        assert_eq!(at(3.4999, 2.4999), Some((3, 2)));
        assert_eq!(at(3.5, 0.0), None);
        assert_eq!(at(0.0, 2.5), None);
        // behind the camera, on its plane, not finite
        for p in [
            Vec3::new(0.0, 0.0, -1.0),
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(0.0, 0.0, f32::INFINITY),
            Vec3::new(0.0, 0.0, f32::NAN),
            Vec3::new(f32::NAN, 0.0, 1.0),
            Vec3::new(0.0, f32::INFINITY, 1.0),
        ] {
            assert_eq!(k.project_to_pixel(p), None, "{p}");
        }
        // the depth comes back as given
        assert_eq!(
            k.project_to_pixel(Vec3::new(2.0, 1.0, 2.0)),
            Some((1, 1, 2.0))
        );
    }
}
