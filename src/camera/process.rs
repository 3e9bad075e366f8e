//! Camera-aware processing (CAP) and the policy's point-cloud
//! preprocessing: ONE code path for generated clouds and live depth frames.
//!
//! ```text
//! points in cam_dp ─► project (P) ─► crop to image ─► patch z-buffer (r px)
//!   ─► fill: shrink rectangle ─► back-project (P⁻¹: the kept points)
//!   ─► near/far crop (z) ─► 5 mm voxel, first point per voxel ─► exactly N points
//! ```
//!
//! A live depth frame enters through [`CameraAwareProcessor::process_depth`]
//! (back-projection, then the same steps); generation enters through
//! [`CameraAwareProcessor::process_points`] with the synthetic scene (the
//! environment, the objects and the regenerated arm) already moved into the
//! deployment camera's optical frame. Both end in the same private function,
//! so a point the policy sees at deployment went through exactly what the
//! training clouds went through.
//!
//! Generation declares the environment at the head of the scene as a
//! static prefix while the camera holds still. Its projection, z-buffer
//! and tests are then done once per camera pose, and from the second frame
//! on its voxels too (`static_env`): per frame only the pixels the objects
//! and the robot write into are filtered again. The output is the same,
//! bit for bit, as processing every point (tests compare the two).

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::live::{LiveBand, Sweep, VoxelBox};
use super::static_env::{Geometry, MAX_KEY_CELL, PrefixView, StaticEnv};
use super::{CameraError, DepthImage, DepthUnprojector, PinholeIntrinsics};
use crate::geom::{PointCloud, Rgb, VoxelDownsampler, uniform_sample_exact, uniform_sample_order};

/// A pixel rectangle `[u0, u1) × [v0, v1)` of the image (pixels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PixelRect {
    /// First column kept.
    pub u0: u32,
    /// First row kept.
    pub v0: u32,
    /// One past the last column kept.
    pub u1: u32,
    /// One past the last row kept.
    pub v1: u32,
}

impl PixelRect {
    /// Whether pixel `(u, v)` lies inside.
    #[inline]
    pub fn contains(&self, u: u32, v: u32) -> bool {
        u >= self.u0 && u < self.u1 && v >= self.v0 && v < self.v1
    }
}

/// The camera-aware processing and policy preprocessing parameters of a
/// camera profile (`[processing]` in its TOML). Defaults follow iDP3's
/// deployment preprocessing (5 mm voxel, 4096 points) and the R2RGen
/// paper's patch z-buffer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessingConfig {
    /// Patch z-buffer half-width `r` (pixels): a point is hidden when a
    /// point nearer than it by more than `zbuffer_margin_m` projects within
    /// the `(2r+1)²` window around its pixel. 0 is a plain per-pixel z-buffer.
    #[serde(default = "default_radius")]
    pub zbuffer_radius_px: u32,
    /// The range `[min, max]` of `zbuffer_radius_px` this camera accepts
    /// (radii larger than the object's projected thickness erase thin parts).
    #[serde(default = "default_radius_range")]
    pub zbuffer_radius_range: [u32; 2],
    /// Depth margin (metres) within which points of one surface do not hide each other.
    #[serde(default = "default_margin")]
    pub zbuffer_margin_m: f32,
    /// Fill mode: `shrink` (default) crops generated and live images alike
    /// to `shrink`; `expand` keeps the whole image and fills what the
    /// source never saw from the environment's planes (generation only,
    /// [`crate::camera::EnvExpander`]).
    #[serde(default)]
    pub fill: FillMode,
    /// Shrink fill: only points projecting inside this rectangle are kept,
    /// in generation and on live frames alike. `None` keeps the whole image.
    /// Unused with `fill = "expand"`.
    #[serde(default)]
    pub shrink: Option<PixelRect>,
    /// Workspace crop: nearest optical-axis depth kept (metres).
    pub near_m: f32,
    /// Workspace crop: farthest optical-axis depth kept (metres).
    pub far_m: f32,
    /// Voxel edge of the downsampling (metres), first point per voxel.
    #[serde(default = "default_voxel")]
    pub voxel_m: f32,
    /// Points per observation (iDP3: 4096): uniform choice or zero padding.
    #[serde(default = "default_points")]
    pub points: usize,
}

/// How the image is filled after the z-buffer (R2RGen's fill step).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FillMode {
    /// Crop every image, generated and live, to the profile's `shrink` rectangle.
    #[default]
    Shrink,
    /// Keep the whole image; generation fills the pixels the source never
    /// saw by extending the environment's planes.
    Expand,
}

impl FillMode {
    /// `shrink` or `expand`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Shrink => "shrink",
            Self::Expand => "expand",
        }
    }

    /// Parses `shrink` or `expand`; the error names the accepted values.
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "shrink" => Ok(Self::Shrink),
            "expand" => Ok(Self::Expand),
            other => Err(format!("fill: expected shrink or expand, got {other:?}")),
        }
    }
}

fn default_radius() -> u32 {
    2
}
fn default_radius_range() -> [u32; 2] {
    [0, 8]
}
fn default_margin() -> f32 {
    0.0105
}
fn default_voxel() -> f32 {
    0.005
}
fn default_points() -> usize {
    4096
}

impl ProcessingConfig {
    /// Defaults for a camera with `intrinsics` whose workspace lies between
    /// `near_m` and `far_m` (no shrink rectangle).
    pub fn with_range(near_m: f32, far_m: f32) -> Self {
        Self {
            zbuffer_radius_px: default_radius(),
            zbuffer_radius_range: default_radius_range(),
            zbuffer_margin_m: default_margin(),
            fill: FillMode::Shrink,
            shrink: None,
            near_m,
            far_m,
            voxel_m: default_voxel(),
            points: default_points(),
        }
    }

    /// Checks the fields against the image size; the message names the field.
    pub fn validate(&self, intrinsics: &PinholeIntrinsics) -> Result<(), String> {
        let [lo, hi] = self.zbuffer_radius_range;
        if lo > hi || hi > 64 {
            return Err(format!(
                "processing.zbuffer_radius_range: [{lo}, {hi}] must be ordered and at most 64 px"
            ));
        }
        if self.zbuffer_radius_px < lo || self.zbuffer_radius_px > hi {
            return Err(format!(
                "processing.zbuffer_radius_px: {} is outside the profile's range [{lo}, {hi}]",
                self.zbuffer_radius_px
            ));
        }
        if !(self.zbuffer_margin_m.is_finite() && self.zbuffer_margin_m >= 0.0) {
            return Err(format!(
                "processing.zbuffer_margin_m: must be >= 0 m, got {}",
                self.zbuffer_margin_m
            ));
        }
        check_range(
            f64::from(self.near_m),
            f64::from(self.far_m),
            f64::from(self.voxel_m),
            self.points,
        )
        .map_err(|(field, why)| format!("processing.{field}: {why}"))?;
        if let Some(r) = self.shrink
            && (r.u0 >= r.u1 || r.v0 >= r.v1 || r.u1 > intrinsics.width || r.v1 > intrinsics.height)
        {
            return Err(format!(
                "processing.shrink: {r:?} is empty or outside the {}x{} image",
                intrinsics.width, intrinsics.height
            ));
        }
        Ok(())
    }
}

/// The farthest depth a profile or a model may keep (m): beyond every
/// RGB-D camera r2rgen drives (a Femto Bolt's wide mode ends at 5.46 m).
pub const MAX_RANGE_M: f64 = 20.0;

/// The largest voxel edge (m).
pub const MAX_VOXEL_M: f64 = 0.5;

/// The most points per observation.
pub const MAX_POINTS: usize = 1 << 20;

/// Checks a depth range, voxel edge and point count (a camera profile's
/// `[processing]`, a model's `preprocess`): `0 < near < far <=`
/// [`MAX_RANGE_M`], `0 < voxel <=` [`MAX_VOXEL_M`], `0 < points <=`
/// [`MAX_POINTS`]. The error is (field, why).
pub fn check_range(
    near_m: f64,
    far_m: f64,
    voxel_m: f64,
    points: usize,
) -> Result<(), (&'static str, String)> {
    if !(near_m.is_finite() && near_m > 0.0 && far_m.is_finite() && far_m > near_m) {
        return Err((
            "near_m/far_m",
            format!("need 0 < near < far, got {near_m} and {far_m}"),
        ));
    }
    if far_m > MAX_RANGE_M {
        return Err((
            "far_m",
            format!("{far_m} m: at most {MAX_RANGE_M} m (no depth camera sees farther)"),
        ));
    }
    if !(voxel_m.is_finite() && voxel_m > 0.0 && voxel_m <= MAX_VOXEL_M) {
        return Err((
            "voxel_m",
            format!("must be > 0 and at most {MAX_VOXEL_M} m, got {voxel_m}"),
        ));
    }
    if points == 0 || points > MAX_POINTS {
        return Err(("points", format!("{points}: need 1 to {MAX_POINTS}")));
    }
    Ok(())
}

/// Which CAP steps run (all of them by default); the ablations of the
/// generation switch single steps off. Live frames always use the default.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CapSteps {
    /// Drop points that project outside the image (or behind the camera).
    pub crop: bool,
    /// Patch z-buffer (occlusion).
    pub zbuffer: bool,
    /// Fill: the shrink rectangle, or the expand fill of the environment
    /// (whichever the configuration's `fill` selects).
    pub fill: bool,
}

impl Default for CapSteps {
    fn default() -> Self {
        Self {
            crop: true,
            zbuffer: true,
            fill: true,
        }
    }
}

/// Timings of the last call (seconds), for reports.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CapTimings {
    /// Projection, crop, z-buffer and fill.
    pub cap_s: f64,
    /// Near/far crop, voxel grid and the final sampling.
    pub downsample_s: f64,
}

/// The camera-aware processor of one deployment camera: its intrinsics,
/// processing parameters and reusable scratch buffers (no allocation per
/// frame once warmed up).
///
/// Properties:
/// - points are in the camera's optical frame (x right, y down, z forward, metres);
/// - the output always has exactly `config.points` points with colours
///   (padding points are the origin, black), in a random order fixed by `seed`;
/// - the same input and seed give the same output bit for bit.
#[derive(Debug)]
pub struct CameraAwareProcessor {
    intrinsics: PinholeIntrinsics,
    config: ProcessingConfig,
    unprojector: DepthUnprojector,
    /// Per-pixel nearest depth (+inf where empty).
    zmin: Vec<f32>,
    /// Row-window minimum of `zmin`.
    zrow: Vec<f32>,
    /// Patch minimum of `zmin`.
    zpatch: Vec<f32>,
    /// Pixel index per input point after the static prefix (u32::MAX:
    /// outside the image or behind the camera).
    pixel: Vec<u32>,
    /// The static environment's path: the visible dynamic points of the
    /// frame and their input indices.
    visible_dynamic: PointCloud,
    visible_dynamic_index: Vec<u32>,
    /// Seconds of the voxel grid inside the last fast-path [`Self::cap`].
    fast_voxel_s: f64,
    /// What the static environment's path did in the last call.
    static_env_frame: Option<StaticEnvFrame>,
    cropped: PointCloud,
    cropped_index: Vec<u32>,
    voxels: PointCloud,
    voxel: VoxelDownsampler,
    scratch: Vec<usize>,
    timings: CapTimings,
    /// Live path: the two bands of rows of the fused pass.
    live: [LiveBand; 2],
    /// Live path: the first pixel of every voxel, row-major.
    live_keep: Vec<u32>,
    /// Live path: whether the dense cloud is materialised.
    keep_dense: bool,
    /// Live path: whether the last frame's voxels came from the fused pass.
    last_fused: bool,
    /// The voxel count of the last call (a live frame without
    /// [`Self::set_keep_dense`] keeps no voxel cloud, only this).
    voxel_count: usize,
    /// The static prefix the caller declared for the next calls.
    prefix: Option<StaticPrefix>,
    /// Sample spacing of the input points (metres), if declared.
    spacing: Option<f32>,
    /// Sample spacing of each static-prefix point (metres), if declared.
    prefix_spacing: Option<Arc<[f32]>>,
    /// Bumped by every [`Self::set_prefix_spacing`].
    prefix_spacing_version: u64,
    prefix_cache: PrefixCache,
}

/// The first `len` input points are the same as in the previous call with
/// the same `version` (e.g. the environment in a camera that has not moved).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StaticPrefix {
    /// Caller's version of the prefix: change it whenever those points change.
    pub version: u64,
    /// Number of leading points.
    pub len: usize,
}

/// What a [`PrefixCache`] was computed for: the prefix, the CAP steps, the
/// declared spacing (bits) and the version of the prefix's own spacing.
type PrefixKey = (StaticPrefix, CapSteps, Option<u32>, u64);

/// Pixels, z-buffer image and candidates of the static prefix, valid for
/// one prefix version under one set of CAP steps.
#[derive(Debug, Default)]
struct PrefixCache {
    valid_for: Option<PrefixKey>,
    /// Pixel index per prefix point (u32::MAX: outside the image).
    pixel: Vec<u32>,
    /// The prefix's own z-buffer image (empty without the z-buffer step).
    zmin: Vec<f32>,
    /// Prefix points (ascending) that pass the crop, the fill and the
    /// z-buffer against the prefix alone.
    candidates: Vec<u32>,
    /// Frames computed under `valid_for` so far.
    uses: u32,
    /// The prefix made ready for many frames ([`StaticEnv`]), built on the
    /// second frame under one key (a camera that moves every frame, a
    /// wrist camera's, never pays for it).
    env: StaticEnv,
    env_ready: bool,
}

/// The image window and depth tests of a live frame.
#[derive(Debug, Clone, Copy)]
struct Window {
    u0: usize,
    u1: usize,
    v0: usize,
    v1: usize,
    near: f32,
    far: f32,
    margin: f32,
}

impl CameraAwareProcessor {
    /// A processor for a camera with `intrinsics`; `config` is validated.
    pub fn new(
        intrinsics: PinholeIntrinsics,
        config: ProcessingConfig,
    ) -> Result<Self, CameraError> {
        config
            .validate(&intrinsics)
            .map_err(|what| CameraError::Profile {
                path: "processing".into(),
                what,
            })?;
        let n = (intrinsics.width as usize) * (intrinsics.height as usize);
        let range = super::DepthRange {
            min_m: f32::MIN_POSITIVE,
            max_m: f32::MAX,
        };
        Ok(Self {
            unprojector: DepthUnprojector::new(intrinsics, range),
            intrinsics,
            config,
            zmin: vec![f32::INFINITY; n],
            zrow: vec![f32::INFINITY; n],
            zpatch: vec![f32::INFINITY; n],
            pixel: Vec::new(),
            visible_dynamic: PointCloud::with_capacity(0, true),
            visible_dynamic_index: Vec::new(),
            fast_voxel_s: 0.0,
            static_env_frame: None,
            cropped: PointCloud::with_capacity(0, true),
            cropped_index: Vec::new(),
            voxels: PointCloud::with_capacity(0, true),
            voxel: VoxelDownsampler::new(),
            scratch: Vec::new(),
            timings: CapTimings::default(),
            live: Default::default(),
            live_keep: Vec::new(),
            keep_dense: false,
            last_fused: false,
            voxel_count: 0,
            prefix: None,
            spacing: None,
            prefix_spacing: None,
            prefix_spacing_version: 0,
            prefix_cache: PrefixCache::default(),
        })
    }

    /// The deployment camera's intrinsics.
    pub fn intrinsics(&self) -> &PinholeIntrinsics {
        &self.intrinsics
    }

    /// The processing parameters.
    pub fn config(&self) -> &ProcessingConfig {
        &self.config
    }

    /// Declares that the first `prefix.len` points given to
    /// [`Self::process_points`] stay the same while `prefix.version` does,
    /// so their projection and z-buffer are computed once, and from the
    /// second call under one version their voxels too (`None`: no prefix).
    /// The output is the same as without the declaration; a wrong
    /// declaration (other points under the same version) gives a wrong one.
    pub fn set_static_prefix(&mut self, prefix: Option<StaticPrefix>) {
        self.prefix = prefix;
    }

    /// The view volume (optical frame) outside which a point changes
    /// nothing [`Self::process_points`] gives under `steps`, whatever else
    /// is in the scene: off the image, behind the camera, beyond `far_m` (a
    /// point beyond the far crop can only hide points that the far crop
    /// removes too), or farther from the shrink rectangle than its
    /// z-buffer reach (the patch radius, plus the largest footprint when a
    /// sample spacing is declared). `None` when the crop step is off.
    pub fn view_frustum(&self, steps: CapSteps) -> Option<crate::geom::ViewFrustum> {
        let k = &self.intrinsics;
        let footprints = self.spacing.is_some() || self.prefix_spacing.is_some();
        let reach = match (steps.zbuffer, footprints) {
            (false, _) => 0,
            (true, false) => self.config.zbuffer_radius_px,
            (true, true) => self.config.zbuffer_radius_px + MAX_FOOTPRINT_PX as u32,
        };
        let rect = self.shrink_rect(steps).map(|r| PixelRect {
            u0: r.u0.saturating_sub(reach),
            v0: r.v0.saturating_sub(reach),
            u1: (r.u1 + reach).min(k.width),
            v1: (r.v1 + reach).min(k.height),
        });
        steps.crop.then(|| k.frustum(rect, self.config.far_m))
    }

    /// The shrink rectangle the fill step applies under `steps` (none with
    /// the fill step off or with expand fill).
    fn shrink_rect(&self, steps: CapSteps) -> Option<PixelRect> {
        match (steps.fill, self.config.fill) {
            (true, FillMode::Shrink) => self.config.shrink,
            _ => None,
        }
    }

    /// Declares that the points given to [`Self::process_points`] are
    /// surface samples about `spacing` metres apart (generation: the
    /// environment's voxels, object templates, the robot's samples). Each
    /// such point then also hides deeper points within its own footprint,
    /// `ceil(FOOTPRINT × spacing × f / z)` pixels around it where that is
    /// wider than the patch: near the camera (a wrist camera's gripper and
    /// held object) samples land several pixels apart, and the patch alone
    /// would let what is behind them through. `None` (live frames, one
    /// point per pixel): the patch only.
    pub fn set_point_spacing(&mut self, spacing: Option<f32>) {
        self.spacing = spacing.filter(|s| s.is_finite() && *s > 0.0);
    }

    /// Declares the sample spacing of each point of the static prefix
    /// ([`Self::set_static_prefix`]; metres, in the prefix's order), in
    /// place of [`Self::set_point_spacing`]'s for those points: a scanned
    /// environment is denser where its views were near. Prefix points past
    /// the end of `spacing` take the declared spacing; an entry that is not
    /// a positive number gives its point the patch alone. `None`: the
    /// declared spacing for all.
    pub fn set_prefix_spacing(&mut self, spacing: Option<Arc<[f32]>>) {
        self.prefix_spacing = spacing;
        self.prefix_spacing_version += 1;
    }

    /// Timings of the last call.
    pub fn timings(&self) -> CapTimings {
        self.timings
    }

    /// The live path: a depth frame of this camera (and its registered
    /// colour, or grey) through the same processing as generated clouds,
    /// into `out` (`config.points` points, camera frame).
    ///
    /// It gives exactly what [`Self::process_points`] gives on the frame's
    /// back-projected cloud (every valid pixel, row-major, coloured by its
    /// pixel) but works on the image: a back-projected pixel projects onto
    /// itself, so the z-buffer image is the depth image, and only pixels
    /// inside the shrink rectangle, the near/far range and the z-buffer
    /// test are tested at all, and only the first pixel of each voxel is
    /// kept, and of those only the `config.points` sampled are
    /// back-projected, unless [`Self::set_keep_dense`] asks for the
    /// intermediate clouds ([`Self::last_kept_indices`] then holds pixel
    /// indices).
    pub fn process_depth(
        &mut self,
        depth: &DepthImage,
        colour: Option<&[Rgb]>,
        seed: u64,
        out: &mut PointCloud,
    ) -> Result<(), CameraError> {
        let t0 = std::time::Instant::now();
        let k = self.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let (dw, dh) = depth.size();
        if dw != k.width || dh != k.height || depth.len() != w * h {
            return Err(CameraError::ImageSize {
                got_w: dw,
                got_h: dh,
                got_len: depth.len(),
                want_w: k.width,
                want_h: k.height,
            });
        }
        // the per-pixel z-buffer is the depth itself (no return: infinitely
        // far), each row converted as the patch minimum's rows pass reaches it
        let r = self.config.zbuffer_radius_px as usize;
        let (zmin, zrow, zpatch) = (&mut self.zmin, &mut self.zrow, &mut self.zpatch);
        match depth {
            DepthImage::Millimetres { data, .. } => {
                patch_min_filled(zmin, zrow, zpatch, w, h, r, |v, z| {
                    mm_to_metres(&data[v * w..v * w + w], z)
                })
            }
            DepthImage::Metres { data, .. } => {
                patch_min_filled(zmin, zrow, zpatch, w, h, r, |v, z| {
                    for (z, d) in z.iter_mut().zip(&data[v * w..v * w + w]) {
                        *z = if *d > 0.0 && *d <= f32::MAX {
                            *d
                        } else {
                            f32::INFINITY
                        };
                    }
                })
            }
        }
        // live frames run every step
        let rect = self.shrink_rect(CapSteps::default()).unwrap_or(PixelRect {
            u0: 0,
            v0: 0,
            u1: k.width,
            v1: k.height,
        });
        let (u0, u1) = (rect.u0 as usize, (rect.u1 as usize).min(w));
        let (v0, v1) = (rect.v0 as usize, (rect.v1 as usize).min(h));
        let (near, far, margin) = (
            self.config.near_m,
            self.config.far_m,
            self.config.zbuffer_margin_m,
        );
        let window = Window {
            u0,
            u1,
            v0,
            v1,
            near,
            far,
            margin,
        };
        self.cropped.clear();
        self.cropped_index.clear();
        let fused = self.sweep(window);
        self.last_fused = fused;
        let t1 = std::time::Instant::now();
        let grey = [128u8; 3];
        let (ray_x, ray_y) = self.unprojector.rays();
        let zmin = &self.zmin;
        // pixels' points as the general path back-projects them; `pixels`
        // ascend (row-major: the bands' dense and first pixels, band after
        // band), so the row is found by walking, not dividing
        let gather = |pixels: &[u32], cloud: &mut PointCloud| {
            cloud.clear();
            let (mut v, mut start) = (0usize, 0usize);
            cloud.xyz.extend(pixels.iter().map(|&i| {
                let i = i as usize;
                debug_assert!(i >= start, "pixels ascend");
                while i >= start + w {
                    (v, start) = (v + 1, start + w);
                }
                let z = zmin[i];
                glam::Vec3::new(ray_x[i - start] * z, ray_y[v] * z, z)
            }));
            let rgb = cloud.rgb.get_or_insert_with(Vec::new);
            match colour {
                Some(c) => rgb.extend(
                    pixels
                        .iter()
                        .map(|&i| c.get(i as usize).copied().unwrap_or(grey)),
                ),
                None => rgb.resize(pixels.len(), grey),
            }
        };
        if self.keep_dense || !fused {
            gather(&self.cropped_index, &mut self.cropped);
        }
        // without the intermediate clouds, the fused pass back-projects
        // only the pixels it samples
        let lean = !self.keep_dense;
        if fused && lean {
            self.voxels.clear();
        } else if fused {
            gather(&self.live_keep, &mut self.voxels);
        } else {
            self.voxel_grid()?;
        }
        if !self.keep_dense {
            self.cropped.clear();
            self.cropped_index.clear();
        }
        if fused && lean {
            self.sample_pixels(seed, colour, out);
            self.voxel_count = self.live_keep.len();
        } else {
            self.sample(seed, out);
            self.voxel_count = self.voxels.len();
            if lean {
                self.voxels.clear();
            }
        }
        self.timings = CapTimings {
            cap_s: (t1 - t0).as_secs_f64(),
            downsample_s: t1.elapsed().as_secs_f64(),
        };
        Ok(())
    }

    /// Whether [`Self::process_depth`] also materialises the intermediate
    /// clouds: the dense cloud ([`Self::last_cropped`]: every pixel that
    /// passed, back-projected, and [`Self::last_kept_indices`]: their pixel
    /// indices) and the voxel grid ([`Self::last_voxels`]). Off by default:
    /// deployment reads only the output points (and
    /// [`Self::last_voxel_count`]), so the live path back-projects only the
    /// pixels it samples, and the three are empty after it. The output is
    /// the same either way. Generation ([`Self::process_points`]) always
    /// keeps the voxel grid and the kept indices (it counts each object's
    /// visible points from them) and keeps the dense cloud's points only
    /// with this set: they are a copy of about a hundred thousand points a
    /// frame that only evaluation reads.
    pub fn set_keep_dense(&mut self, keep: bool) {
        self.keep_dense = keep;
    }

    /// Live path: the fused pass (`live.rs`) over the two halves of the
    /// window's rows on two threads. Fills `cropped_index` and, when it
    /// returns `true`, `live_keep` (the voxel grid's pixels); `false`: the
    /// voxel grid is the general one's to do (a window too large for the
    /// bitset, or a point outside the camera's box).
    fn sweep(&mut self, g: Window) -> bool {
        let w = self.intrinsics.width as usize;
        let inv = 1.0 / self.config.voxel_m;
        let (ray_x, ray_y) = self.unprojector.rays();
        let vbox = VoxelBox::new(&ray_x[g.u0..g.u1], &ray_y[g.v0..g.v1], g.near, g.far, inv);
        // the general path's pixels: every one that passes, row-major
        let plain = |out: &mut Vec<u32>, zmin: &[f32], zpatch: &[f32]| {
            out.clear();
            for v in g.v0..g.v1 {
                for u in g.u0..g.u1 {
                    let i = v * w + u;
                    let z = zmin[i];
                    if z >= g.near && z <= g.far && z <= zpatch[i] + g.margin {
                        out.push(i as u32);
                    }
                }
            }
        };
        let Some(vbox) = vbox else {
            plain(&mut self.cropped_index, &self.zmin, &self.zpatch);
            return false;
        };
        let sweep = Sweep {
            zmin: &self.zmin,
            zpatch: &self.zpatch,
            ray_x,
            ray_y,
            w,
            u0: g.u0,
            u1: g.u1,
            near: g.near,
            far: g.far,
            margin: g.margin,
            inv,
            vbox,
            dense: self.keep_dense,
        };
        let mid = g.v0 + (g.v1 - g.v0) / 2;
        let [a, b] = &mut self.live;
        rayon::join(|| sweep.run(g.v0..mid, a), || sweep.run(mid..g.v1, b));
        let fused = !(a.escaped() || b.escaped());
        self.live_keep.clear();
        if fused {
            if self.keep_dense {
                self.cropped_index.extend_from_slice(a.dense());
                self.cropped_index.extend_from_slice(b.dense());
            }
            self.live_keep.extend_from_slice(a.keep());
            a.later_firsts(b, &mut self.live_keep);
        } else {
            // the bands dropped the pixels outside the box
            plain(&mut self.cropped_index, &self.zmin, &self.zpatch);
        }
        fused
    }

    /// The generation path: `points` (optical frame of the deployment
    /// camera, coloured or not) through the CAP `steps` and the policy
    /// preprocessing into `out` (`config.points` points).
    pub fn process_points(
        &mut self,
        points: &PointCloud,
        steps: CapSteps,
        seed: u64,
        out: &mut PointCloud,
    ) -> Result<(), CameraError> {
        let t0 = std::time::Instant::now();
        let fast = self.cap(points, steps);
        let t1 = std::time::Instant::now();
        // the fast path's voxel grid counts as downsampling
        let moved = if fast { self.fast_voxel_s } else { 0.0 };
        if !fast {
            self.voxel_grid()?;
            if !self.keep_dense {
                // as the fast path: the indices only
                self.cropped.clear();
            }
        }
        self.voxel_count = self.voxels.len();
        self.sample(seed, out);
        self.timings = CapTimings {
            cap_s: (t1 - t0).as_secs_f64() - moved,
            downsample_s: t1.elapsed().as_secs_f64() + moved,
        };
        Ok(())
    }

    /// Projection, crop, patch z-buffer, shrink fill and near/far crop
    /// into `self.cropped` (input order, input indices in
    /// `self.cropped_index`). Returns `true` when the static environment's
    /// path ([`StaticEnv`]) built the voxel grid as well.
    ///
    /// A declared static prefix (the environment while the camera holds
    /// still) is projected, z-buffered and tested once: its points that
    /// pass the crop, the fill and the z-buffer against the prefix alone
    /// are its candidates. Adding the other points can only lower the
    /// z-buffer, so per frame only those candidates are tested again; the
    /// result is the same as testing every point. From the second frame
    /// under one prefix on, only the candidates near the pixels the other
    /// points touched are tested again, and the candidates' voxels are
    /// reused.
    fn cap(&mut self, points: &PointCloud, steps: CapSteps) -> bool {
        let k = self.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let prefix = match self.prefix {
            Some(sp) if sp.len <= points.len() => sp.len,
            _ => 0,
        };
        let zb = steps.zbuffer;
        let margin = self.config.zbuffer_margin_m;
        let (near, far) = (self.config.near_m, self.config.far_m);
        let r = self.config.zbuffer_radius_px as usize;
        let raster = Raster::new(w, h, r);
        let rect = self.shrink_rect(steps);
        // the tests of one point at pixel `i` against the patch minimum `zpatch`
        let passes = |p: &glam::Vec3, i: u32, zpatch: &[f32]| -> bool {
            if i == u32::MAX {
                return !steps.crop;
            }
            if zb && p.z > zpatch[i as usize] + margin {
                return false;
            }
            rect.is_none_or(|r| {
                let (u, v) = raster.uv(i);
                r.contains(u as u32, v as u32)
            })
        };
        // NaN fails both
        let in_range = |p: &glam::Vec3| p.z >= near && p.z <= far;
        // a declared sample spacing widens a near point's reach to its footprint
        let f = k.fx.max(k.fy) as f32;
        let reach = self.spacing.map(|s| FOOTPRINT * s * f);
        let prefix_spacing = self.prefix_spacing.as_deref();
        let key = self.prefix.filter(|_| prefix > 0).map(|sp| {
            (
                sp,
                steps,
                self.spacing.map(f32::to_bits),
                self.prefix_spacing_version,
            )
        });
        if self.prefix_cache.valid_for != key {
            let c = &mut self.prefix_cache;
            c.valid_for = key;
            c.uses = 0;
            c.env_ready = false;
            project_into(&k, &points.xyz[..prefix], &mut c.pixel);
            c.zmin.clear();
            c.candidates.clear();
            if zb {
                c.zmin.resize(w * h, f32::INFINITY);
                for (j, (p, &i)) in points.xyz[..prefix].iter().zip(&c.pixel).enumerate() {
                    // the point's own spacing where the prefix declares one
                    let reach = match prefix_spacing.and_then(|s| s.get(j)) {
                        Some(&s) => (s > 0.0).then_some(FOOTPRINT * s * f),
                        None => reach,
                    };
                    splat(&mut c.zmin, &raster, reach, p.z, i, &mut |_, _, _, _| {});
                }
                patch_min(&c.zmin, &mut self.zrow, &mut self.zpatch, w, h, r);
            }
            c.candidates.extend(
                points.xyz[..prefix]
                    .iter()
                    .zip(&c.pixel)
                    .enumerate()
                    .filter(|(_, (p, i))| passes(p, **i, &self.zpatch))
                    .map(|(j, _)| j as u32),
            );
        }
        let dynamic = &points.xyz[prefix..];
        project_into(&k, dynamic, &mut self.pixel);
        let grey = [128, 128, 128];
        let rgb_of = |j: usize| points.rgb.as_ref().map_or(grey, |c| c[j]);
        self.cropped.clear();
        self.cropped_index.clear();
        let keys_exact = self.keys_exact();
        self.static_env_frame = None;
        let c = &mut self.prefix_cache;
        c.uses = c.uses.saturating_add(1);
        if key.is_some() && zb && steps.crop && c.uses >= 2 && keys_exact {
            if !c.env_ready {
                let view = PrefixView {
                    xyz: &points.xyz,
                    rgb: points.rgb.as_deref(),
                    candidates: &c.candidates,
                    pixel: &c.pixel,
                    zmin: &c.zmin,
                };
                let geometry = Geometry {
                    w,
                    h,
                    r,
                    margin,
                    near,
                    far,
                    voxel_m: self.config.voxel_m,
                };
                c.env.build(&view, &geometry);
                c.env_ready = true;
            }
            let env = &mut c.env;
            let (zmin, tiles) = env.begin_frame(&c.zmin);
            let mut mark = |u0, u1, v0, v1| tiles.mark(u0, u1, v0, v1);
            for (p, &i) in dynamic.iter().zip(&self.pixel) {
                splat(zmin, &raster, reach, p.z, i, &mut mark);
            }
            let zpatch = env.update(&mut self.zrow);
            let vis = &mut self.visible_dynamic;
            vis.clear();
            let vis_rgb = vis.rgb.get_or_insert_with(Vec::new);
            for (d, (p, &i)) in dynamic.iter().zip(&self.pixel).enumerate() {
                if in_range(p) && passes(p, i, zpatch) {
                    let j = prefix + d;
                    vis.xyz.push(*p);
                    vis_rgb.push(rgb_of(j));
                    self.visible_dynamic_index.push(j as u32);
                }
            }
            let t1 = std::time::Instant::now();
            self.voxels.clear();
            env.emit_voxels(&mut self.voxels);
            env.emit_dynamic_voxels(&vis.xyz, vis_rgb, &mut self.voxels);
            // the dense cloud (its indices always, its points when asked):
            // the visible candidates, then the dynamic points
            let dense = self.keep_dense.then_some(&mut self.cropped);
            let kept_dense = dense.is_some();
            env.emit_dense(dense, &mut self.cropped_index);
            if kept_dense {
                self.cropped.extend_from(vis, grey);
            }
            self.cropped_index
                .extend_from_slice(&self.visible_dynamic_index);
            self.visible_dynamic_index.clear();
            let (hidden, passed_on, vacated) = env.frame_counts();
            self.static_env_frame = Some(StaticEnvFrame {
                hidden,
                passed_on,
                vacated,
            });
            env.end_frame();
            self.fast_voxel_s = t1.elapsed().as_secs_f64();
            return true;
        }
        if zb {
            if prefix > 0 {
                self.zmin.copy_from_slice(&c.zmin);
            } else {
                self.zmin.fill(f32::INFINITY);
            }
            for (p, &i) in dynamic.iter().zip(&self.pixel) {
                splat(&mut self.zmin, &raster, reach, p.z, i, &mut |_, _, _, _| {});
            }
            patch_min(&self.zmin, &mut self.zrow, &mut self.zpatch, w, h, r);
        }
        let (kx, kc) = (
            &mut self.cropped.xyz,
            self.cropped.rgb.get_or_insert_with(Vec::new),
        );
        for &j in &c.candidates {
            let p = &points.xyz[j as usize];
            let i = c.pixel[j as usize];
            // a candidate passed crop and fill already; only the z-buffer can change
            if in_range(p) && (!zb || i == u32::MAX || p.z <= self.zpatch[i as usize] + margin) {
                kx.push(*p);
                self.cropped_index.push(j);
                kc.push(rgb_of(j as usize));
            }
        }
        for (d, (p, &i)) in dynamic.iter().zip(&self.pixel).enumerate() {
            if in_range(p) && passes(p, i, &self.zpatch) {
                let j = prefix + d;
                kx.push(*p);
                self.cropped_index.push(j as u32);
                kc.push(rgb_of(j));
            }
        }
        false
    }

    /// Whether the voxel keys of [`StaticEnv`] are exact for every point
    /// the crop keeps: cells within its key range at the far plane's corners.
    fn keys_exact(&self) -> bool {
        let k = &self.intrinsics;
        let far = self.config.far_m as f64 / self.config.voxel_m as f64;
        let sx = (k.width as f64 + k.cx.abs() + 1.0) / k.fx;
        let sy = (k.height as f64 + k.cy.abs() + 1.0) / k.fy;
        far.is_finite() && far * sx.max(sy).max(1.0) <= MAX_KEY_CELL
    }

    /// The voxel grid over `self.cropped` into `self.voxels`.
    fn voxel_grid(&mut self) -> Result<(), CameraError> {
        self.voxel
            .downsample_par(&self.cropped, self.config.voxel_m, &mut self.voxels)
            .map_err(|e| CameraError::Profile {
                path: "processing".into(),
                what: e.to_string(),
            })
    }

    /// Exactly N points of the live path's first pixels (`self.live_keep`,
    /// the voxel grid's points) into `out`, as [`Self::sample`] takes them
    /// from the back-projected voxel cloud: the same draws, and only the
    /// chosen pixels back-projected (grey without a colour image, black for
    /// padding).
    fn sample_pixels(&mut self, seed: u64, colour: Option<&[Rgb]>, out: &mut PointCloud) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let m = self.live_keep.len();
        uniform_sample_order(m, self.config.points, &mut rng, &mut self.scratch);
        let w = self.intrinsics.width as usize;
        let (ray_x, ray_y) = self.unprojector.rays();
        let grey = [128u8; 3];
        out.xyz.clear();
        let rgb = out.rgb.get_or_insert_with(Vec::new);
        rgb.clear();
        for &k in &self.scratch {
            match self.live_keep.get(k) {
                Some(&i) => {
                    let i = i as usize;
                    let z = self.zmin[i];
                    out.xyz
                        .push(glam::Vec3::new(ray_x[i % w] * z, ray_y[i / w] * z, z));
                    rgb.push(colour.map_or(grey, |c| c.get(i).copied().unwrap_or(grey)));
                }
                None => {
                    out.xyz.push(glam::Vec3::ZERO);
                    rgb.push([0, 0, 0]);
                }
            }
        }
    }

    /// Exactly N points of `self.voxels` into `out`.
    fn sample(&mut self, seed: u64, out: &mut PointCloud) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        if out.rgb.is_none() {
            out.rgb = Some(Vec::new());
        }
        uniform_sample_exact(
            &self.voxels,
            self.config.points,
            &mut rng,
            &mut self.scratch,
            out,
        );
    }

    /// Input indices (ascending) of the points that survived the CAP steps
    /// and the near/far crop in the last call, before downsampling (pixel
    /// indices after [`Self::process_depth`], empty there unless
    /// [`Self::set_keep_dense`]).
    pub fn last_kept_indices(&self) -> &[u32] {
        &self.cropped_index
    }

    /// Points that survived the CAP steps and the near/far crop in the last
    /// call, before the voxel grid (camera frame): the dense cloud; empty
    /// unless [`Self::set_keep_dense`].
    pub fn last_cropped(&self) -> &PointCloud {
        &self.cropped
    }

    /// The voxel-grid cloud of the last call (camera frame), before the
    /// random choice of N points: the deterministic part of the
    /// preprocessing. Empty after [`Self::process_depth`] unless
    /// [`Self::set_keep_dense`] (its count is [`Self::last_voxel_count`]).
    pub fn last_voxels(&self) -> &PointCloud {
        &self.voxels
    }

    /// Number of points after the voxel grid in the last call (before
    /// sampling or padding to N).
    pub fn last_voxel_count(&self) -> usize {
        self.voxel_count
    }

    /// What the static environment's path did in the last
    /// [`Self::process_points`] call; `None` when the call took the full
    /// path (no static prefix, the first frame under one, the z-buffer or
    /// the crop step off).
    pub fn last_static_env(&self) -> Option<StaticEnvFrame> {
        self.static_env_frame
    }
}

/// What the static environment's path of [`CameraAwareProcessor`] did in
/// one frame (diagnostics: its output is the full path's either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StaticEnvFrame {
    /// Environment candidates (points that pass every step against the
    /// environment alone, near/far included) the frame's other points hid.
    pub hidden: usize,
    /// Voxels whose first candidate was hidden and that a later visible
    /// candidate holds instead.
    pub passed_on: usize,
    /// Voxels all of whose candidates were hidden.
    pub vacated: usize,
}

/// Largest footprint half-width beyond the patch (pixels).
const MAX_FOOTPRINT_PX: usize = 12;

/// A sample's footprint radius as a fraction of the sample spacing: half
/// the distance to its neighbours.
const FOOTPRINT: f32 = 0.5;

/// The image a z-buffer is drawn in: `w × h` pixels, patch radius `r`.
#[derive(Debug, Clone, Copy)]
struct Raster {
    w: usize,
    h: usize,
    r: usize,
    /// `1 / w`: a multiply in place of the division per point.
    inv_w: f64,
}

impl Raster {
    fn new(w: usize, h: usize, r: usize) -> Self {
        Self {
            w,
            h,
            r,
            inv_w: 1.0 / w.max(1) as f64,
        }
    }

    /// Column and row of pixel `i` (exact: `i / w` rounded down is at least
    /// `1 / (2w)` from the next integer, far above f64's rounding).
    #[inline(always)]
    fn uv(&self, i: u32) -> (usize, usize) {
        let v = ((i as f64 + 0.5) * self.inv_w) as i32 as usize;
        (i as usize - v * self.w, v)
    }
}

/// Enters a point at depth `z` and pixel `i` (u32::MAX: none) into the
/// z-buffer image `zmin` of `raster`: its pixel, and with a `reach`
/// (footprint × focal length, metres × pixels) the square of its
/// footprint's half-width `ceil(reach / z)` less the patch radius `r`
/// the patch minimum adds anyway. `touched` hears every rectangle
/// `[u0, u1) × [v0, v1)` written.
#[inline(always)]
fn splat(
    zmin: &mut [f32],
    raster: &Raster,
    reach: Option<f32>,
    z: f32,
    i: u32,
    touched: &mut impl FnMut(usize, usize, usize, usize),
) {
    if i == u32::MAX {
        return;
    }
    let cell = &mut zmin[i as usize];
    *cell = cell.min(z);
    let (w, h, r) = (raster.w, raster.h, raster.r);
    let (u, v) = raster.uv(i);
    // the footprint is wider than the patch only nearer than a / r
    let e = match reach.filter(|a| z * (r as f32) < *a) {
        Some(a) => ((a / z).ceil() as usize)
            .saturating_sub(r)
            .min(MAX_FOOTPRINT_PX),
        None => 0,
    };
    if e == 0 {
        touched(u, u + 1, v, v + 1);
        return;
    }
    let (u0, u1) = (u.saturating_sub(e), (u + e + 1).min(w));
    let (v0, v1) = (v.saturating_sub(e), (v + e + 1).min(h));
    touched(u0, u1, v0, v1);
    for row in v0..v1 {
        for c in &mut zmin[row * w + u0..row * w + u1] {
            *c = c.min(z);
        }
    }
}

/// The pixel (row-major index) each point of the optical frame `pts`
/// falls in, or `u32::MAX` behind the camera, outside the image or not
/// finite, into `out` (as long as `pts`): [`PinholeIntrinsics::project_to_pixel`]'s
/// rule, computed alike (pixel centres sit at integer coordinates, the
/// unprojector's convention, so a point belongs to the nearest one), with
/// no branches: the loop vectorises.
fn project_into(k: &PinholeIntrinsics, pts: &[glam::Vec3], out: &mut Vec<u32>) {
    // every entry is written below: only a longer vector's new tail is zeroed
    out.truncate(pts.len());
    out.resize(pts.len(), 0);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above)
        unsafe { project_avx2(k, pts, out) };
        return;
    }
    project_body(k, pts, out);
}

/// [`project_body`] compiled for AVX2: the same operations eight lanes
/// wide (Rust never fuses a multiply and an add on its own, so the pixels
/// are the portable code's, bit for bit).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn project_avx2(k: &PinholeIntrinsics, pts: &[glam::Vec3], out: &mut [u32]) {
    project_body(k, pts, out);
}

/// The pixel of each point into `out` (as long as `pts`).
#[inline(always)]
fn project_body(k: &PinholeIntrinsics, pts: &[glam::Vec3], out: &mut [u32]) {
    let (wf, hf, w) = (k.width as f32, k.height as f32, k.width as i32);
    for (o, p) in out.iter_mut().zip(pts) {
        let (u, v) = k.pixel_coords(*p);
        // every comparison is false for NaN; an infinite x or y gives an
        // infinite or NaN u or v, an infinite z is tested apart
        let ok = (p.z > 0.0) & (p.z <= f32::MAX) & (u >= 0.0) & (v >= 0.0) & (u < wf) & (v < hf);
        let i = (v as i32).wrapping_mul(w).wrapping_add(u as i32) as u32;
        *o = if ok { i } else { u32::MAX };
    }
}

/// The smaller of two depths of a z-buffer image (metres; `+inf` for
/// nothing there). The images never hold NaN (splats and depth frames
/// write positive finite depths or `+inf`), so this equals `a.min(b)` on
/// them; it compiles to one `minps` lane, where `f32::min`'s NaN rule
/// costs a compare and a blend more per pixel.
#[inline(always)]
pub(super) fn depth_min(a: f32, b: f32) -> f32 {
    if b < a { b } else { a }
}

/// Square-window minimum filter of half-width `r` over a `w × h` image:
/// rows first into `row`, then columns into `out` (both vectorise; each
/// pass on two threads, by halves of the image).
fn patch_min(src: &[f32], row: &mut [f32], out: &mut [f32], w: usize, h: usize, r: usize) {
    let half = h.div_ceil(2) * w;
    let (s0, s1) = src.split_at(half);
    let (r0, r1) = row.split_at_mut(half);
    let rows_pass = |s: &[f32], d: &mut [f32]| {
        for (s, d) in s.chunks_exact(w).zip(d.chunks_exact_mut(w)) {
            min_row(s, d, r);
        }
    };
    rayon::join(|| rows_pass(s0, r0), || rows_pass(s1, r1));
    cols_pass(row, out, w, h, r);
}

/// [`patch_min`] of the image that `fill(v, src_row)` writes row by row
/// into `src`, each row just before the rows pass reads it (a depth
/// frame's conversion: the row is then still in L1 cache, where the
/// conversion and the rows pass were two sweeps over 1.5 MB each).
fn patch_min_filled(
    src: &mut [f32],
    row: &mut [f32],
    out: &mut [f32],
    w: usize,
    h: usize,
    r: usize,
    fill: impl Fn(usize, &mut [f32]) + Sync,
) {
    let half = h.div_ceil(2) * w;
    let (s0, s1) = src.split_at_mut(half);
    let (r0, r1) = row.split_at_mut(half);
    let rows_pass = |first: usize, s: &mut [f32], d: &mut [f32]| {
        for (k, (s, d)) in s.chunks_exact_mut(w).zip(d.chunks_exact_mut(w)).enumerate() {
            fill(first + k, s);
            min_row(s, d, r);
        }
    };
    rayon::join(|| rows_pass(0, s0, r0), || rows_pass(half / w, s1, r1));
    cols_pass(row, out, w, h, r);
}

/// [`patch_min`]'s columns pass over the rows pass's image, by halves on
/// two threads.
fn cols_pass(row: &[f32], out: &mut [f32], w: usize, h: usize, r: usize) {
    let half = h.div_ceil(2) * w;
    let (o0, o1) = out.split_at_mut(half);
    rayon::join(
        || min_cols(row, 0, o0, w, h, r),
        || min_cols(row, half / w, o1, w, h, r),
    );
}

avx2_dispatch! {
    /// Depth frame millimetres into metres (`+inf` for no return, 0).
    fn mm_to_metres(data: &[u16], out: &mut [f32]) => mm_to_metres_any
}

#[inline(always)]
fn mm_to_metres_any(data: &[u16], out: &mut [f32]) {
    for (z, d) in out.iter_mut().zip(data) {
        *z = if *d > 0 {
            *d as f32 * 1e-3
        } else {
            f32::INFINITY
        };
    }
}

/// `d[i] = depth_min(a[i], b[i])`.
#[inline(always)]
fn min_of(d: &mut [f32], a: &[f32], b: &[f32]) {
    for ((d, a), b) in d.iter_mut().zip(a).zip(b) {
        *d = depth_min(*a, *b);
    }
}

/// `d[i] = depth_min(d[i], b[i])`.
#[inline(always)]
fn min_in(d: &mut [f32], b: &[f32]) {
    for (d, b) in d.iter_mut().zip(b) {
        *d = depth_min(*d, *b);
    }
}

/// [`patch_min`]'s rows pass over one row: `d[u]` the minimum of
/// `s[u - r..=u + r]` within the row. Not compiled for AVX2: there LLVM
/// turns `*a = depth_min(*a, *b)` into masked stores (`vmaskmovps`),
/// which on AMD Zen made the pass three times slower.
fn min_row(s: &[f32], d: &mut [f32], r: usize) {
    let w = s.len();
    if r == 0 || w < 2 {
        d.copy_from_slice(s);
        return;
    }
    // the copy and the first step in one pass: d[u] = min(s[u], s[u-1])
    d[0] = s[0];
    min_of(&mut d[1..], &s[1..], &s[..w - 1]);
    min_in(&mut d[..w - 1], &s[1..]);
    for k in 2..=r.min(w - 1) {
        // d[u] = min(d[u], s[u-k], s[u+k])
        min_in(&mut d[k..], &s[..w - k]);
        min_in(&mut d[..w - k], &s[k..]);
    }
}

/// [`patch_min`]'s columns pass: rows `first_row..` of the output
/// (`dst`) from the rows pass's image `row` (`w × h`); baseline x86-64
/// as [`min_row`].
fn min_cols(row: &[f32], first_row: usize, dst: &mut [f32], w: usize, h: usize, r: usize) {
    let at = |v: usize| &row[v * w..v * w + w];
    for (k, d) in dst.chunks_exact_mut(w).enumerate() {
        let v = first_row + k;
        let lo = v.saturating_sub(r);
        let hi = (v + r).min(h - 1);
        if hi > lo {
            min_of(d, at(lo), at(lo + 1));
        } else {
            d.copy_from_slice(at(lo));
        }
        for rr in lo + 2..=hi {
            min_in(d, at(rr));
        }
    }
}

/// Converts processed points to the dataset's per-point record
/// `[x, y, z, r, g, b]` (metres in the camera frame; colour 0–255 as float).
pub fn xyzrgb_rows(cloud: &PointCloud, out: &mut Vec<f32>) {
    let grey = [0u8; 3];
    for (i, p) in cloud.xyz.iter().enumerate() {
        let c = cloud.rgb.as_ref().and_then(|c| c.get(i)).unwrap_or(&grey);
        out.extend_from_slice(&[p.x, p.y, p.z, c[0] as f32, c[1] as f32, c[2] as f32]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The patch minimum, from its definition: the smallest depth of the
    /// `(2r+1)²` window clipped to the image.
    fn window_min(src: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
        let mut out = vec![f32::NAN; w * h];
        for v in 0..h {
            for u in 0..w {
                let mut m = f32::INFINITY;
                for vv in v.saturating_sub(r)..=(v + r).min(h - 1) {
                    for uu in u.saturating_sub(r)..=(u + r).min(w - 1) {
                        m = m.min(src[vv * w + uu]);
                    }
                }
                out[v * w + u] = m;
            }
        }
        out
    }

    #[test]
    fn the_patch_minimum_is_the_windows_smallest_depth() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // thin, odd and square images, windows wider than the image
        for (w, h) in [(1, 1), (1, 9), (9, 1), (2, 3), (17, 11), (64, 40)] {
            let src: Vec<f32> = (0..w * h)
                .map(|_| match rng.random_range(0..6) {
                    0 => f32::INFINITY,
                    _ => rng.random_range(0.2f32..4.0),
                })
                .collect();
            for r in 0..=5 {
                let want = window_min(&src, w, h, r);
                let (mut row, mut out) = (vec![0.0; w * h], vec![0.0; w * h]);
                patch_min(&src, &mut row, &mut out, w, h, r);
                assert_eq!(out, want, "{w}x{h} r {r}");
                // filled row by row as a depth frame is
                let (mut filled, mut out2) = (vec![0.0; w * h], vec![0.0; w * h]);
                patch_min_filled(&mut filled, &mut row, &mut out2, w, h, r, |v, z| {
                    z.copy_from_slice(&src[v * w..v * w + w])
                });
                assert_eq!((&filled, &out2), (&src, &want), "{w}x{h} r {r}");
            }
        }
        // millimetres: 0 is no return
        let mut z = [0.0f32; 4];
        mm_to_metres_any(&[0, 1, 1500, u16::MAX], &mut z);
        assert_eq!(z, [f32::INFINITY, 1e-3, 1500.0 * 1e-3, 65535.0 * 1e-3]);
        let mut z2 = [0.0f32; 4];
        mm_to_metres(&[0, 1, 1500, u16::MAX], &mut z2);
        assert_eq!(z2, z);
    }

    /// A 640×576 frame in millimetres: holes, depths nearer than near and
    /// beyond far, steps, a slanted wall and a fine random texture.
    fn awkward_depth(k: &PinholeIntrinsics, seed: u64) -> DepthImage {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (w, h) = (k.width as usize, k.height as usize);
        let data = (0..w * h)
            .map(|i| {
                let (u, v) = (i % w, i / w);
                if rng.random_range(0..13) == 0 {
                    return 0;
                }
                let base = match (u / 80 + v / 96) % 5 {
                    0 => 300 + (u as u32 % 150),   // nearer than 0.5 m
                    1 => 2_000 + (v as u32 % 700), // mostly beyond 2 m
                    2 => 600 + 2 * u as u32,       // a slanted wall
                    _ => 900 + 300 * ((u / 40) as u32 % 3),
                };
                (base + rng.random_range(0..6)) as u16
            })
            .collect();
        DepthImage::Millimetres {
            width: k.width,
            height: k.height,
            data,
        }
    }

    #[test]
    fn the_fused_live_pass_is_taken_on_awkward_frames_and_equals_the_cloud_path() {
        // one processor per camera and setting over several frames: what a
        // frame leaves behind must not change the next
        for (name, keep) in [
            ("femto_bolt_nfov", false),
            ("femto_bolt_nfov", true),
            ("femto_bolt_wfov_binned", false),
        ] {
            let p = crate::camera::builtin_profile(name).unwrap();
            let k = p.intrinsics;
            let mut live = CameraAwareProcessor::new(k, p.processing()).unwrap();
            live.set_keep_dense(keep);
            for seed in 1..4u64 {
                let depth = awkward_depth(&k, seed);
                let DepthImage::Millimetres { data, .. } = &depth else {
                    unreachable!()
                };
                let colour: Vec<Rgb> = (0..data.len())
                    .map(|i| [(i % 251) as u8, (i % 241) as u8, (i / 640 % 239) as u8])
                    .collect();
                let mut out = PointCloud::new();
                live.process_depth(&depth, Some(&colour), seed, &mut out)
                    .unwrap();
                assert!(live.last_fused, "{name} seed {seed}: the general path ran");
                // the same frame in metres (0 still no return) gives the same points
                let metres = DepthImage::Metres {
                    width: k.width,
                    height: k.height,
                    data: data.iter().map(|d| *d as f32 * 1e-3).collect(),
                };
                let mut out_m = PointCloud::new();
                live.process_depth(&metres, Some(&colour), seed, &mut out_m)
                    .unwrap();
                assert_eq!(out_m, out, "{name} seed {seed}: metres");
                // the same frame as a back-projected cloud, through the cloud path
                let range = super::super::DepthRange {
                    min_m: f32::MIN_POSITIVE,
                    max_m: f32::MAX,
                };
                let mut cloud = PointCloud::new();
                DepthUnprojector::new(k, range)
                    .unproject(&depth, &mut cloud)
                    .unwrap();
                let valid: Vec<usize> = (0..data.len()).filter(|i| data[*i] > 0).collect();
                cloud.rgb = Some(valid.iter().map(|i| colour[*i]).collect());
                let mut gen_p = CameraAwareProcessor::new(k, p.processing()).unwrap();
                gen_p.set_keep_dense(true);
                let mut want = PointCloud::new();
                gen_p
                    .process_points(&cloud, CapSteps::default(), seed, &mut want)
                    .unwrap();
                assert!(
                    gen_p.last_voxels().len() > 5_000,
                    "{name}: {}",
                    gen_p.last_voxels().len()
                );
                assert_eq!(
                    live.last_voxel_count(),
                    gen_p.last_voxels().len(),
                    "{name} seed {seed}"
                );
                assert_eq!(out, want, "{name} seed {seed}");
                if keep {
                    assert_eq!(
                        live.last_voxels(),
                        gen_p.last_voxels(),
                        "{name} seed {seed}"
                    );
                    assert_eq!(live.last_cropped(), gen_p.last_cropped(), "{name}");
                    let px: Vec<u32> = gen_p
                        .last_kept_indices()
                        .iter()
                        .map(|j| valid[*j as usize] as u32)
                        .collect();
                    assert_eq!(live.last_kept_indices(), &px[..], "{name}");
                } else {
                    assert!(live.last_cropped().is_empty() && live.last_kept_indices().is_empty());
                    assert!(live.last_voxels().is_empty());
                }
            }
        }
    }

    /// The branchy per-point projection the vectorised one replaced.
    fn reference(k: &PinholeIntrinsics, p: &glam::Vec3) -> u32 {
        let (w, h) = (k.width as usize, k.height as usize);
        if p.z > 0.0 && p.is_finite() {
            let iz = 1.0 / p.z;
            let u = p.x * iz * k.fx as f32 + k.cx as f32 + 0.5;
            let v = p.y * iz * k.fy as f32 + k.cy as f32 + 0.5;
            if u >= 0.0 && v >= 0.0 && (u as usize) < w && (v as usize) < h {
                return (v as usize * w + u as usize) as u32;
            }
        }
        u32::MAX
    }

    #[test]
    fn projection_keeps_the_pixels_and_refuses_what_is_not_in_the_image() {
        let k = PinholeIntrinsics {
            width: 640,
            height: 576,
            fx: 505.3,
            fy: 505.2,
            cx: 338.7,
            cy: 325.5,
        };
        let (inf, nan) = (f32::INFINITY, f32::NAN);
        // the image's edges at 1 m, just inside and just outside
        let edge_u = |u: f32| (u - 0.5 - 338.7) / 505.3;
        let edge_v = |v: f32| (v - 0.5 - 325.5) / 505.2;
        let mut pts = vec![
            glam::Vec3::new(0.0, 0.0, 1.0),
            glam::Vec3::new(edge_u(0.0), 0.0, 1.0),
            glam::Vec3::new(edge_u(-0.001), 0.0, 1.0),
            glam::Vec3::new(edge_u(639.999), 0.0, 1.0),
            glam::Vec3::new(edge_u(640.0), 0.0, 1.0),
            glam::Vec3::new(0.0, edge_v(575.999), 1.0),
            glam::Vec3::new(0.0, edge_v(576.0), 1.0),
            glam::Vec3::new(0.0, 0.0, 0.0),
            glam::Vec3::new(0.0, 0.0, -1.0),
            glam::Vec3::new(0.0, 0.0, inf),
            glam::Vec3::new(0.0, 0.0, nan),
            glam::Vec3::new(inf, 0.0, 1.0),
            glam::Vec3::new(0.0, -inf, 1.0),
            glam::Vec3::new(nan, 0.0, 1.0),
            glam::Vec3::new(0.0, 0.0, 1e-30),
            glam::Vec3::new(1.0, 0.0, 1e-30),
            glam::Vec3::new(3e38, 3e38, 1.0),
        ];
        // and a spread of ordinary points around the image
        for i in 0..2000 {
            let t = i as f32;
            pts.push(glam::Vec3::new(
                (t * 0.37).sin() * 0.9,
                (t * 0.53).cos() * 0.8,
                0.2 + (t * 0.11).sin().abs() * 2.0,
            ));
        }
        let mut got = Vec::new();
        project_into(&k, &pts, &mut got);
        let want: Vec<u32> = pts.iter().map(|p| reference(&k, p)).collect();
        assert_eq!(got, want);
        // the cases are there: inside, on the edges, refused
        assert_eq!(got[0], 326 * 640 + 339);
        assert_eq!(got[1] % 640, 0);
        assert_eq!(got[3] % 640, 639);
        assert_eq!(got[5] / 640, 575);
        assert!(got[2] == u32::MAX && got[4] == u32::MAX && got[6] == u32::MAX);
        assert!(got[7..14].iter().all(|&i| i == u32::MAX));
        // a point on the axis is in the image however near; off it, not
        assert!(got[14] != u32::MAX && got[15] == u32::MAX && got[16] == u32::MAX);
        let inside = got.iter().filter(|&&i| i != u32::MAX).count();
        assert!(inside > 500 && inside < 1990, "{inside}");
    }
}
