//! iDP3 inference: the DDIM sampler and the normalizer (the network
//! backends, the observation history and `Policy::load` arrive with the
//! rest of the policy work).

mod ddim;
mod normalizer;

pub use ddim::{DdimScheduler, PredictionType};
pub use normalizer::Normalizer;

/// Errors of the policy module.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A parameter is out of range or inconsistent.
    #[error("invalid {name}: {why}")]
    Invalid {
        /// The parameter.
        name: &'static str,
        /// Why.
        why: String,
    },
    /// An input holds NaN or infinity.
    #[error("{what} contains a non-finite value at index {index}")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// First bad index.
        index: usize,
    },
}
