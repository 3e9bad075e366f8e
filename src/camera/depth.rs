//! Depth images and their conversion to clouds.

use glam::Vec3;

use super::{CameraError, DepthRange, PinholeIntrinsics};
use crate::geom::PointCloud;

/// A depth image, row-major, `width * height` pixels; 0 (or non-finite)
/// means "no return".
#[derive(Debug, Clone, PartialEq)]
pub enum DepthImage {
    /// Millimetres in `u16` (the sensor's native Y16 stream).
    Millimetres {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Depth per pixel, millimetres.
        data: Vec<u16>,
    },
    /// Metres in `f32`.
    Metres {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Depth per pixel, metres.
        data: Vec<f32>,
    },
}

impl DepthImage {
    /// `(width, height)` in pixels.
    pub fn size(&self) -> (u32, u32) {
        match self {
            Self::Millimetres { width, height, .. } | Self::Metres { width, height, .. } => {
                (*width, *height)
            }
        }
    }

    fn len(&self) -> usize {
        match self {
            Self::Millimetres { data, .. } => data.len(),
            Self::Metres { data, .. } => data.len(),
        }
    }

    /// Depth of pixel `(u, v)` in metres (0 for no return), or `None` outside the image.
    pub fn depth_m(&self, u: u32, v: u32) -> Option<f32> {
        let (w, h) = self.size();
        if u >= w || v >= h {
            return None;
        }
        let i = (v * w + u) as usize;
        match self {
            Self::Millimetres { data, .. } => data.get(i).map(|d| *d as f32 * 1e-3),
            Self::Metres { data, .. } => data.get(i).copied(),
        }
    }
}

/// Back-projects depth images of one camera into clouds in its optical
/// frame. The per-column `(u - cx) / fx` and per-row `(v - cy) / fy` rays are
/// computed once, so a conversion is one multiply per coordinate.
#[derive(Debug, Clone)]
pub struct DepthUnprojector {
    intrinsics: PinholeIntrinsics,
    range: DepthRange,
    ray_x: Vec<f32>,
    ray_y: Vec<f32>,
}

impl DepthUnprojector {
    /// Precomputes the rays of `intrinsics`; pixels outside `range` are dropped.
    pub fn new(intrinsics: PinholeIntrinsics, range: DepthRange) -> Self {
        let ray_x = (0..intrinsics.width)
            .map(|u| ((u as f64 - intrinsics.cx) / intrinsics.fx) as f32)
            .collect();
        let ray_y = (0..intrinsics.height)
            .map(|v| ((v as f64 - intrinsics.cy) / intrinsics.fy) as f32)
            .collect();
        Self {
            intrinsics,
            range,
            ray_x,
            ray_y,
        }
    }

    /// The intrinsics this unprojector was built for.
    pub fn intrinsics(&self) -> &PinholeIntrinsics {
        &self.intrinsics
    }

    /// Converts `depth` into `out` (cleared first, left uncoloured), points
    /// in the optical frame, metres, in row-major pixel order; pixels with
    /// no return or outside the depth range are skipped.
    pub fn unproject(&self, depth: &DepthImage, out: &mut PointCloud) -> Result<(), CameraError> {
        let (w, h) = depth.size();
        if w != self.intrinsics.width
            || h != self.intrinsics.height
            || depth.len() != (w as usize) * (h as usize)
        {
            return Err(CameraError::ImageSize {
                got_w: w,
                got_h: h,
                got_len: depth.len(),
                want_w: self.intrinsics.width,
                want_h: self.intrinsics.height,
            });
        }
        out.xyz.clear();
        out.rgb = None;
        out.xyz.reserve(depth.len());
        let (lo, hi) = (self.range.min_m, self.range.max_m);
        match depth {
            DepthImage::Millimetres { data, .. } => {
                // integer range test on raw millimetres avoids a float compare per pixel
                let lo_mm = (lo * 1000.0).ceil().max(1.0) as u16;
                let hi_mm = (hi * 1000.0).floor().min(u16::MAX as f32) as u16;
                for (row, ry) in data.chunks_exact(w as usize).zip(&self.ray_y) {
                    for (d, rx) in row.iter().zip(&self.ray_x) {
                        if *d >= lo_mm && *d <= hi_mm {
                            let z = *d as f32 * 1e-3;
                            out.xyz.push(Vec3::new(rx * z, ry * z, z));
                        }
                    }
                }
            }
            DepthImage::Metres { data, .. } => {
                for (row, ry) in data.chunks_exact(w as usize).zip(&self.ray_y) {
                    for (z, rx) in row.iter().zip(&self.ray_x) {
                        let z = *z;
                        if z > 0.0 && z >= lo && z <= hi {
                            out.xyz.push(Vec3::new(rx * z, ry * z, z));
                        }
                    }
                }
            }
        }
        Ok(())
    }
}
