//! Depth sensor model: what a ToF RGB-D camera returns for a rendered frame.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::raster::RenderTarget;
use crate::camera::{DepthImage, DepthRange};

/// Noise and artefacts of a depth camera, applied to a rendered frame:
/// - depth noise: Gaussian with `sigma = noise_at_1m_m * z^noise_exponent` (z in metres);
/// - flying pixels: a pixel whose 4-neighbour depth differs by more than
///   `edge_threshold_m` is dropped with probability `edge_drop_prob` (sensors
///   filter mixed-depth pixels at discontinuities, leaving ragged holes);
/// - range: depths outside `range` read 0;
/// - quantisation: output in whole millimetres.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorModel {
    /// Noise standard deviation at 1 m, metres (Femto Bolt class: about 1.5 mm).
    pub noise_at_1m_m: f32,
    /// Growth of the noise with distance (sigma ∝ z^exponent).
    pub noise_exponent: f32,
    /// Depth jump (metres) that marks a discontinuity.
    pub edge_threshold_m: f32,
    /// Probability of dropping a pixel at a discontinuity.
    pub edge_drop_prob: f32,
    /// Valid depth range.
    pub range: DepthRange,
}

impl Default for SensorModel {
    fn default() -> Self {
        Self {
            noise_at_1m_m: 0.0015,
            noise_exponent: 2.0,
            edge_threshold_m: 0.02,
            edge_drop_prob: 0.5,
            range: DepthRange {
                min_m: 0.5,
                max_m: 3.86,
            },
        }
    }
}

impl SensorModel {
    /// A model with every artefact off but the range limits: exact depth.
    pub fn exact(range: DepthRange) -> Self {
        Self {
            noise_at_1m_m: 0.0,
            noise_exponent: 0.0,
            edge_threshold_m: f32::INFINITY,
            edge_drop_prob: 0.0,
            range,
        }
    }

    /// The depth image (u16 millimetres) the sensor returns for `frame`,
    /// with noise drawn from a generator seeded by `seed`: the same frame and
    /// seed give the same image.
    pub fn capture(&self, frame: &RenderTarget, seed: u64) -> DepthImage {
        DepthImage::Millimetres {
            width: frame.width,
            height: frame.height,
            data: self.capture_mm(frame, seed),
        }
    }

    /// [`Self::capture`]'s pixels: depth in millimetres, row-major, 0 = no return.
    pub fn capture_mm(&self, frame: &RenderTarget, seed: u64) -> Vec<u16> {
        let (w, h) = (frame.width as usize, frame.height as usize);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut data = vec![0u16; w * h];
        let z = &frame.depth;
        let noisy = self.noise_at_1m_m > 0.0;
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                let d = z[i];
                if !d.is_finite() {
                    continue;
                }
                if self.edge_drop_prob > 0.0 {
                    let jump = |j: usize| (z[j] - d).abs() > self.edge_threshold_m;
                    let edge = (u > 0 && jump(i - 1))
                        || (u + 1 < w && jump(i + 1))
                        || (v > 0 && jump(i - w))
                        || (v + 1 < h && jump(i + w));
                    if edge && rng.random::<f32>() < self.edge_drop_prob {
                        continue;
                    }
                }
                let measured = if noisy {
                    let e = self.noise_exponent;
                    let scale = if e == 2.0 {
                        d * d
                    } else if e == 1.0 {
                        d
                    } else {
                        d.powf(e)
                    };
                    let n: f32 = StandardNormal.sample(&mut rng);
                    d + self.noise_at_1m_m * scale * n
                } else {
                    d
                };
                if self.range.contains(measured) {
                    data[i] = (measured * 1000.0).round().clamp(0.0, u16::MAX as f32) as u16;
                }
            }
        }
        data
    }

    /// The exact depth (f32 metres, 0 outside the range or where nothing is hit).
    pub fn exact_metres(&self, frame: &RenderTarget) -> DepthImage {
        let data = frame
            .depth
            .iter()
            .map(|d| {
                if d.is_finite() && self.range.contains(*d) {
                    *d
                } else {
                    0.0
                }
            })
            .collect();
        DepthImage::Metres {
            width: frame.width,
            height: frame.height,
            data,
        }
    }
}
