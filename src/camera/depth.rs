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

    pub(crate) fn len(&self) -> usize {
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

/// Writes point `(x, y, z)` at `dst`. On x86-64 one unaligned 16-byte store
/// (the 4th lane spills into the next slot, which the next point overwrites
/// or which lies past the length); elsewhere a plain 12-byte write.
///
/// # Safety
/// `dst` and the 4 bytes after it must lie in the vector's allocation.
#[inline(always)]
unsafe fn store_point(dst: *mut std::mem::MaybeUninit<Vec3>, x: f32, y: f32, z: f32) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_set_ps, _mm_storeu_ps};
        // SAFETY: SSE is part of the x86-64 baseline; the caller guarantees 16 writable bytes.
        unsafe { _mm_storeu_ps(dst.cast::<f32>(), _mm_set_ps(0.0, z, y, x)) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        // SAFETY: the caller guarantees `dst` is writable.
        unsafe { (*dst).write(Vec3::new(x, y, z)) };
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

    /// Per column `(u − cx) / fx` and per row `(v − cy) / fy`: a pixel
    /// `(u, v)` at depth `z` is the point `(ray_x[u] · z, ray_y[v] · z, z)`.
    pub(crate) fn rays(&self) -> (&[f32], &[f32]) {
        (&self.ray_x, &self.ray_y)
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
        // one spare slot: the 16-byte store of the last point spills 4 bytes past it
        out.xyz.reserve(depth.len() + 1);
        let (lo, hi) = (self.range.min_m, self.range.max_m);
        // Branch-free compaction: every pixel writes its point into the next free
        // slot of the spare capacity, and only valid pixels advance the cursor.
        let spare = out.xyz.spare_capacity_mut().as_mut_ptr();
        let mut k = 0usize;
        match depth {
            DepthImage::Millimetres { data, .. } => {
                // integer range test on raw millimetres avoids a float compare per pixel
                let lo_mm = (lo * 1000.0).ceil().max(1.0) as u16;
                let hi_mm = (hi * 1000.0).floor().min(u16::MAX as f32) as u16;
                const BLOCK: usize = 16;
                for (row, ry) in data.chunks_exact(w as usize).zip(&self.ray_y) {
                    let ry = *ry;
                    let mut rest_d = row;
                    let mut rest_r = &self.ray_x[..];
                    // blocks whose pixels are all valid (the common case) are written
                    // without the per-pixel cursor dependency, so they vectorise
                    while rest_d.len() >= BLOCK {
                        let (bd, td) = rest_d.split_at(BLOCK);
                        let (br, tr) = rest_r.split_at(BLOCK);
                        if bd.iter().all(|d| *d >= lo_mm && *d <= hi_mm) {
                            for j in 0..BLOCK {
                                let z = bd[j] as f32 * 1e-3;
                                // SAFETY: k + j < pixels visited <= reserved capacity (see below)
                                unsafe {
                                    (*spare.add(k + j)).write(Vec3::new(br[j] * z, ry * z, z))
                                };
                            }
                            k += BLOCK;
                        } else {
                            for (d, rx) in bd.iter().zip(br) {
                                let z = *d as f32 * 1e-3;
                                // SAFETY: as above
                                unsafe { store_point(spare.add(k), rx * z, ry * z, z) };
                                k += (*d >= lo_mm && *d <= hi_mm) as usize;
                            }
                        }
                        rest_d = td;
                        rest_r = tr;
                    }
                    for (d, rx) in rest_d.iter().zip(rest_r) {
                        let z = *d as f32 * 1e-3;
                        // SAFETY: as above
                        unsafe { store_point(spare.add(k), rx * z, ry * z, z) };
                        k += (*d >= lo_mm && *d <= hi_mm) as usize;
                    }
                }
            }
            DepthImage::Metres { data, .. } => {
                for (row, ry) in data.chunks_exact(w as usize).zip(&self.ray_y) {
                    for (z, rx) in row.iter().zip(&self.ray_x) {
                        let z = *z;
                        // SAFETY: as above
                        unsafe { store_point(spare.add(k), rx * z, ry * z, z) };
                        k += (z > 0.0 && z >= lo && z <= hi) as usize;
                    }
                }
            }
        }
        // SAFETY: `spare` points to at least `depth.len()` slots (reserved above), the
        // cursor never exceeds the number of pixels visited, and every slot
        // below `k` was written in the loop.
        unsafe { out.xyz.set_len(k) };
        Ok(())
    }
}
