//! Pictures of rendered frames for people: depth as a colour map, colour,
//! segmentation, side by side, written as PNG.

use std::path::Path;

use super::raster::NO_BODY;
use crate::camera::DepthImage;
use crate::geom::Rgb;

/// An RGB8 picture, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Picture {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Pixels.
    pub rgb: Vec<Rgb>,
}

impl Picture {
    /// Pictures placed left to right (heights must match; shorter ones are padded black).
    pub fn side_by_side(parts: &[Picture]) -> Picture {
        let width = parts.iter().map(|p| p.width).sum();
        let height = parts.iter().map(|p| p.height).max().unwrap_or(0);
        let mut rgb = vec![[0, 0, 0]; (width * height) as usize];
        let mut x0 = 0;
        for p in parts {
            for v in 0..p.height {
                let src = &p.rgb[(v * p.width) as usize..((v + 1) * p.width) as usize];
                let dst = (v * width + x0) as usize;
                rgb[dst..dst + p.width as usize].copy_from_slice(src);
            }
            x0 += p.width;
        }
        Picture { width, height, rgb }
    }

    /// Writes the picture as an 8-bit RGB PNG, through a temporary file renamed into place.
    pub fn write_png(&self, path: &Path) -> std::io::Result<()> {
        let mut bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut bytes, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(std::io::Error::other)?;
            w.write_image_data(self.rgb.as_flattened())
                .map_err(std::io::Error::other)?;
        }
        crate::write_atomic(path, &bytes)
    }
}

/// A blue → cyan → green → yellow → red ramp for `t` in [0, 1].
pub fn ramp(t: f32) -> Rgb {
    let t = t.clamp(0.0, 1.0) * 4.0;
    let (r, g, b) = match t as u32 {
        0 => (0.0, t, 1.0),
        1 => (0.0, 1.0, 2.0 - t),
        2 => (t - 2.0, 1.0, 0.0),
        _ => (1.0, (4.0 - t).max(0.0), 0.0),
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// Depth as colours: near blue, far red over `[near_m, far_m]`, black where 0.
pub fn depth_picture(depth: &DepthImage, near_m: f32, far_m: f32) -> Picture {
    let (width, height) = depth.size();
    let mut rgb = Vec::with_capacity((width * height) as usize);
    for v in 0..height {
        for u in 0..width {
            let d = depth.depth_m(u, v).unwrap_or(0.0);
            rgb.push(if d > 0.0 {
                ramp((d - near_m) / (far_m - near_m))
            } else {
                [0, 0, 0]
            });
        }
    }
    Picture { width, height, rgb }
}

/// The colour image (flat surface colours), darkened with depth so shapes read.
pub fn colour_picture(width: u32, height: u32, rgb: &[Rgb], depth: &[f32]) -> Picture {
    let rgb = rgb
        .iter()
        .zip(depth)
        .map(|(c, d)| {
            let shade = (1.25 - 0.25 * d.min(3.0)).clamp(0.4, 1.0);
            c.map(|x| (x as f32 * shade) as u8)
        })
        .collect();
    Picture { width, height, rgb }
}

/// Segmentation: a distinct colour per body id (black for none).
pub fn segmentation_picture(width: u32, height: u32, body: &[u16]) -> Picture {
    let rgb = body
        .iter()
        .map(|id| {
            if *id == NO_BODY {
                return [0, 0, 0];
            }
            // golden-ratio hue steps keep neighbouring ids apart
            let h = (*id as f32 * 0.618_034).fract();
            ramp(h).map(|x| x.max(40))
        })
        .collect();
    Picture { width, height, rgb }
}
