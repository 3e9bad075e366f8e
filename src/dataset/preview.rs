//! The PNG preview of a generated dataset: the first frame of up to eight
//! demos, each point projected with the deployment camera's intrinsics at
//! half resolution (3×3 splats in its colour, nearer points on top), in a
//! grid of four columns on a dark background.

use crate::camera::PinholeIntrinsics;
use crate::source::image::{PngKind, encode_png};

/// PNG bytes of the preview of `clouds` (each `n × 6` rows: xyz in the
/// camera frame, rgb 0–255).
pub fn preview_png(
    clouds: &[Vec<f32>],
    n: usize,
    k: &PinholeIntrinsics,
) -> Result<Vec<u8>, String> {
    let (tw, th) = (
        (k.width / 2).max(1) as usize,
        (k.height / 2).max(1) as usize,
    );
    let cols = clouds.len().clamp(1, 4);
    let rows = clouds.len().div_ceil(4).max(1);
    let (w, h) = (cols * tw, rows * th);
    let mut img = vec![24u8; w * h * 3];
    let mut depth = vec![f32::INFINITY; w * h];
    for (i, c) in clouds.iter().enumerate() {
        let (ox, oy) = ((i % 4) * tw, (i / 4) * th);
        for p in c.chunks_exact(6).take(n) {
            let z = p[2];
            if z <= 0.0 {
                continue; // padding points sit at the origin
            }
            let u = ((p[0] / z) as f64 * k.fx + k.cx) / 2.0;
            let v = ((p[1] / z) as f64 * k.fy + k.cy) / 2.0;
            for dv in -1i64..=1 {
                for du in -1i64..=1 {
                    let (x, y) = (u as i64 + du, v as i64 + dv);
                    if x < 0 || y < 0 || x >= tw as i64 || y >= th as i64 {
                        continue;
                    }
                    let j = (oy + y as usize) * w + ox + x as usize;
                    if z < depth[j] {
                        depth[j] = z;
                        for ch in 0..3 {
                            img[j * 3 + ch] = p[3 + ch].clamp(0.0, 255.0) as u8;
                        }
                    }
                }
            }
        }
    }
    encode_png(w as u32, h as u32, PngKind::Rgb8, &img)
}
