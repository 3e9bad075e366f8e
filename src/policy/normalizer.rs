//! The policy's linear normalizer: `normalized = x * scale + offset` per dimension.

use super::PolicyError;

/// Per-dimension affine normalization (iDP3's `LinearNormalizer`).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct Normalizer {
    /// Scale per dimension.
    pub scale: Vec<f32>,
    /// Offset per dimension.
    pub offset: Vec<f32>,
}

impl Normalizer {
    /// The identity for `dim` dimensions.
    pub fn identity(dim: usize) -> Self {
        Self {
            scale: vec![1.0; dim],
            offset: vec![0.0; dim],
        }
    }

    /// The "limits" normalizer mapping `[min, max]` to `[-1, 1]` per
    /// dimension; a dimension whose range is below 1e-4 gets scale 1 and is
    /// centred (offset `-min`), as iDP3's training code does.
    pub fn from_limits(min: &[f32], max: &[f32]) -> Result<Self, PolicyError> {
        if min.len() != max.len() {
            return Err(PolicyError::Invalid {
                name: "limits",
                why: format!("{} minima, {} maxima", min.len(), max.len()),
            });
        }
        let mut n = Self::identity(min.len());
        for (i, (lo, hi)) in min.iter().zip(max).enumerate() {
            if !(lo.is_finite() && hi.is_finite()) || hi < lo {
                return Err(PolicyError::Invalid {
                    name: "limits",
                    why: format!("dimension {i}: [{lo}, {hi}]"),
                });
            }
            if hi - lo < 1e-4 {
                n.scale[i] = 1.0;
                n.offset[i] = -lo;
            } else {
                n.scale[i] = 2.0 / (hi - lo);
                n.offset[i] = -1.0 - n.scale[i] * lo;
            }
        }
        Ok(n)
    }

    /// Normalizes `x` in place (length a multiple of the dimension); refuses non-finite input.
    pub fn normalize(&self, what: &'static str, x: &mut [f32]) -> Result<(), PolicyError> {
        self.check(what, x)?;
        let d = self.scale.len();
        for (i, v) in x.iter_mut().enumerate() {
            *v = *v * self.scale[i % d] + self.offset[i % d];
        }
        Ok(())
    }

    /// Inverts [`Self::normalize`] in place.
    pub fn unnormalize(&self, what: &'static str, x: &mut [f32]) -> Result<(), PolicyError> {
        self.check(what, x)?;
        let d = self.scale.len();
        for (i, v) in x.iter_mut().enumerate() {
            *v = (*v - self.offset[i % d]) / self.scale[i % d];
        }
        Ok(())
    }

    fn check(&self, what: &'static str, x: &[f32]) -> Result<(), PolicyError> {
        let d = self.scale.len();
        if d == 0 || !x.len().is_multiple_of(d) {
            return Err(PolicyError::Invalid {
                name: "normalizer input",
                why: format!("{what}: {} values for dimension {d}", x.len()),
            });
        }
        if let Some(index) = x.iter().position(|v| !v.is_finite()) {
            return Err(PolicyError::NonFinite { what, index });
        }
        Ok(())
    }
}
