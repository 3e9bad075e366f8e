//! Camera model: pinhole intrinsics with resolution and valid depth range,
//! camera profiles loaded from TOML (`configs/cameras/*.toml`), depth image
//! ↔ cloud conversion in the camera's optical frame (x right, y down, z
//! forward, metres) and camera mounts (exterior on the base, or wrist).

/// Defines `fn $name(args) -> R` that runs `$imp(args)` (an
/// `#[inline(always)]` function) compiled for AVX2 where the CPU has it,
/// and as compiled for the target otherwise. The loops of the live path
/// and the z-buffer vectorise eight lanes wide then, where baseline x86-64
/// has four; the same IEEE operations in the same order (Rust never fuses
/// a multiply and an add on its own), so the same bits either way.
macro_rules! avx2_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $(-> $r:ty)? => $imp:path) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn avx2($($a: $t),*) $(-> $r)? {
                    $imp($($a),*)
                }
                if std::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2
                    return unsafe { avx2($($a),*) };
                }
            }
            $imp($($a),*)
        }
    };
}

mod depth;
mod expand;
mod intrinsics;
mod live;
mod mount;
mod process;
mod profile;
mod static_env;

pub use depth::{DepthImage, DepthUnprojector};
pub use expand::{EnvExpander, ExpandParams, ExpandScratch, SourceView, SupportPlane};
pub use intrinsics::{DepthRange, PinholeIntrinsics};
pub use mount::CameraMount;
pub use process::{
    CameraAwareProcessor, CapSteps, CapTimings, FillMode, MAX_POINTS, MAX_RANGE_M, MAX_VOXEL_M,
    PixelRect, ProcessingConfig, StaticEnvFrame, StaticPrefix, check_range, xyzrgb_rows,
};
pub use profile::{CameraProfile, builtin_profile, builtin_profile_names};

use std::path::PathBuf;

/// Errors of the camera module.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// A profile file could not be read.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        error: std::io::Error,
    },
    /// A profile is malformed or has an invalid field.
    #[error("{path}: {what}")]
    Profile {
        /// The file (or `builtin:NAME`).
        path: PathBuf,
        /// What is wrong, naming the field.
        what: String,
    },
    /// A depth image does not match the intrinsics.
    #[error(
        "depth image is {got_w}x{got_h} with {got_len} pixels, camera expects {want_w}x{want_h}"
    )]
    ImageSize {
        /// Image width given.
        got_w: u32,
        /// Image height given.
        got_h: u32,
        /// Pixel count given.
        got_len: usize,
        /// Expected width.
        want_w: u32,
        /// Expected height.
        want_h: u32,
    },
}
