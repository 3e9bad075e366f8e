//! Camera profiles: a sensor mode's intrinsics and depth range, in TOML.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{CameraError, DepthRange, PinholeIntrinsics, ProcessingConfig};

/// A depth camera mode as deployed: intrinsics at its resolution and the
/// valid depth range. Loaded from `configs/cameras/NAME.toml`:
///
/// ```toml
/// name = "femto_bolt_nfov"
/// description = "ORBBEC Femto Bolt, NFOV unbinned"
/// [intrinsics]
/// width = 640
/// height = 576
/// fx = 505.3
/// fy = 505.2
/// cx = 338.7
/// cy = 325.5
/// [depth_range]
/// min_m = 0.5
/// max_m = 3.86
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraProfile {
    /// Profile name.
    pub name: String,
    /// Free text: sensor, mode, where the numbers come from.
    #[serde(default)]
    pub description: String,
    /// Intrinsics of the depth stream, pixels.
    pub intrinsics: PinholeIntrinsics,
    /// Valid depth range, metres.
    pub depth_range: DepthRange,
    /// Camera-aware processing and policy preprocessing (`[processing]`);
    /// when absent, [`ProcessingConfig::with_range`] over the depth range
    /// capped at 2 m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub processing: Option<ProcessingConfig>,
}

/// Profiles compiled into the binary, by name: `(name, TOML text)`.
const BUILTIN: &[(&str, &str)] = &[
    (
        "femto_bolt_nfov",
        include_str!("../../configs/cameras/femto_bolt_nfov.toml"),
    ),
    (
        "femto_bolt_wfov_binned",
        include_str!("../../configs/cameras/femto_bolt_wfov_binned.toml"),
    ),
];

/// Names of the profiles compiled into the binary.
pub fn builtin_profile_names() -> impl Iterator<Item = &'static str> {
    BUILTIN.iter().map(|(n, _)| *n)
}

/// A profile compiled into the binary (from `configs/cameras/`), by name.
pub fn builtin_profile(name: &str) -> Result<CameraProfile, CameraError> {
    let path = PathBuf::from(format!("builtin:{name}"));
    let (_, text) =
        BUILTIN
            .iter()
            .find(|(n, _)| *n == name)
            .ok_or_else(|| CameraError::Profile {
                path: path.clone(),
                what: format!(
                    "no built-in camera profile '{name}' (have: {})",
                    builtin_profile_names().collect::<Vec<_>>().join(", ")
                ),
            })?;
    CameraProfile::from_toml_str(text, &path)
}

impl CameraProfile {
    /// The processing parameters (the `[processing]` section or its defaults).
    pub fn processing(&self) -> ProcessingConfig {
        self.processing.clone().unwrap_or_else(|| {
            ProcessingConfig::with_range(
                self.depth_range.min_m,
                self.depth_range
                    .max_m
                    .min(2.0)
                    .max(self.depth_range.min_m + 0.1),
            )
        })
    }

    /// Loads and validates a profile file.
    pub fn load(path: &Path) -> Result<Self, CameraError> {
        let text = crate::fsutil::read_text(path).map_err(|source| CameraError::Io {
            path: path.into(),
            error: source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates profile TOML; `origin` names the source in errors.
    pub fn from_toml_str(text: &str, origin: &Path) -> Result<Self, CameraError> {
        let err = |what: String| CameraError::Profile {
            path: origin.into(),
            what,
        };
        let p: Self = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        p.intrinsics
            .validate()
            .map_err(|w| err(format!("field intrinsics: {w}")))?;
        p.depth_range
            .validate()
            .map_err(|w| err(format!("field depth_range: {w}")))?;
        p.processing()
            .validate(&p.intrinsics)
            .map_err(|w| err(format!("field {w}")))?;
        Ok(p)
    }
}
