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
    labels: &[usize],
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
    for (i, label) in labels.iter().enumerate().take(clouds.len()) {
        let (ox, oy) = ((i % 4) * tw, (i / 4) * th);
        draw_label(&mut img, w, ox + 6, oy + 6, &format!("L{label}"));
    }
    encode_png(w as u32, h as u32, PngKind::Rgb8, &img)
}

/// 3×5 pixel glyphs, rows top to bottom, 3 bits a row (MSB left): `0`–`9`, then `L`.
const GLYPHS: [[u8; 5]; 11] = [
    [0b111, 0b101, 0b101, 0b101, 0b111],
    [0b010, 0b110, 0b010, 0b010, 0b111],
    [0b111, 0b001, 0b111, 0b100, 0b111],
    [0b111, 0b001, 0b111, 0b001, 0b111],
    [0b101, 0b101, 0b111, 0b001, 0b001],
    [0b111, 0b100, 0b111, 0b001, 0b111],
    [0b111, 0b100, 0b111, 0b101, 0b111],
    [0b111, 0b001, 0b010, 0b010, 0b010],
    [0b111, 0b101, 0b111, 0b101, 0b111],
    [0b111, 0b101, 0b111, 0b001, 0b111],
    [0b100, 0b100, 0b100, 0b100, 0b111],
];

/// Draws `text` (digits and `L`) in white at 3× scale with its top-left at
/// (`x`, `y`) of an RGB image `w` pixels wide; what falls outside is skipped.
fn draw_label(img: &mut [u8], w: usize, x: usize, y: usize, text: &str) {
    const S: usize = 3;
    let h = img.len() / 3 / w.max(1);
    for (k, c) in text.chars().enumerate() {
        let g = match c {
            '0'..='9' => GLYPHS[c as usize - '0' as usize],
            'L' => GLYPHS[10],
            _ => continue,
        };
        let gx = x + k * 4 * S;
        for (r, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits >> (2 - col) & 1 == 0 {
                    continue;
                }
                for dy in 0..S {
                    for dx in 0..S {
                        let (px, py) = (gx + col * S + dx, y + r * S + dy);
                        if px < w && py < h {
                            let j = (py * w + px) * 3;
                            img[j..j + 3].copy_from_slice(&[255, 255, 255]);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_label_draws_its_glyphs_at_three_times_scale_and_clips_at_the_edge() {
        let (w, h) = (40, 20);
        let mut img = vec![0u8; w * h * 3];
        draw_label(&mut img, w, 1, 1, "L1");
        let white = img.chunks(3).filter(|p| p == &[255, 255, 255]).count();
        // L: 7 set bits, 1: 8 set bits, each 3 × 3 pixels
        assert_eq!(white, (7 + 8) * 9);
        // the L's bottom bar spans x = 1..10 at y = 13..16
        let at = |x: usize, y: usize| img[(y * w + x) * 3] == 255;
        assert!(at(1, 13) && at(9, 15) && !at(10, 13) && !at(4, 1));
        // near the right edge nothing is written out of bounds
        let mut img = vec![0u8; w * h * 3];
        draw_label(&mut img, w, 35, 15, "L88");
        assert!(img.chunks(3).any(|p| p == [255, 255, 255]));
    }
}
