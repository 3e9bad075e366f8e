//! A dataset of recorded demonstrations as the camera saw them: every
//! recording of every bundle is one episode, each frame's depth image goes
//! through the live path (the camera-aware processing and downsampling
//! that `deploy` feeds a policy), the state row is the measured TCP and the
//! action row the recorded command, in the dataset's row layout.
//!
//! These are the baselines of the R2RGen paper's Table 1: "1 source" (the
//! one source demonstration, replayed as recorded) and "N human
//! demonstrations" (N bundles recorded at their own layouts). A policy
//! trained on them sees exactly what it sees at deployment, so the
//! comparison with a generated dataset measures generation, not a
//! difference in preprocessing.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::camera::{CameraAwareProcessor, DepthImage, xyzrgb_rows};
use crate::dataset::report::{DemoTransforms, Report, ReportProcessing};
use crate::dataset::zarr::{Codec, DATASET_FORMAT, OutputClaim, ZarrError, ZarrWriter};
use crate::dataset::{Rotation, StateLayout};
use crate::geom::PointCloud;
use crate::source::{Bundle, SourceError, bundle_rig};

/// Why [`write_from_bundles`] wrote nothing.
#[derive(Debug, thiserror::Error)]
pub enum FromBundlesError {
    /// A bundle could not be read, the bundles do not fit together or a
    /// frame does not fit its bundle (the file, field and frame named).
    #[error(transparent)]
    Source(#[from] SourceError),
    /// The output could not be claimed or written.
    #[error(transparent)]
    Zarr(#[from] ZarrError),
    /// Ctrl-C or SIGTERM: the partial output was removed.
    #[error("interrupted; the partial output was removed")]
    Interrupted,
}

impl FromBundlesError {
    /// Whether the user can fix it (a bad path, file, field or output).
    pub fn is_user_error(&self) -> bool {
        match self {
            Self::Source(_) => true,
            Self::Zarr(e) => e.is_user_error(),
            Self::Interrupted => false,
        }
    }
}

/// A [`SourceError::Field`] naming `path`, `field` and `frame`.
fn field_error(
    path: impl Into<PathBuf>,
    field: impl Into<String>,
    frame: Option<usize>,
    what: impl Into<String>,
) -> FromBundlesError {
    FromBundlesError::Source(SourceError::Field {
        path: path.into(),
        field: field.into(),
        frame,
        what: what.into(),
    })
}

/// Settings of [`write_from_bundles`].
#[derive(Debug, Clone)]
pub struct FromBundlesOptions {
    /// Rotation representation of the rows.
    pub rotation: Rotation,
    /// Seed of the per-frame point sampling (frame `t` of episode `e`
    /// draws with `seed ^ (e << 32) ^ t`).
    pub seed: u64,
    /// Blosc codec of the arrays.
    pub codec: Codec,
    /// Replace an existing dataset this program wrote.
    pub replace: bool,
}

/// Writes every recording of every bundle in `bundles` (in order) as one
/// episode of the dataset `out`; `progress(done, total)` is called after
/// each frame. All bundles must share the rig, the camera and its profile.
/// The report's `demos` rows are `[bundle, 0, recording]`, its transforms
/// the identity and `layouts` the number of bundles.
pub fn write_from_bundles(
    bundles: &[PathBuf],
    out: &Path,
    opts: &FromBundlesOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<Report, FromBundlesError> {
    let t0 = Instant::now();
    let Some(first) = bundles.first() else {
        return Err(field_error(out, "bundles", None, "no bundle given"));
    };
    let setup0 = crate::source::bundle::read_setup(first)?;
    let rig = bundle_rig(first, &setup0)?;
    let camera = setup0.camera.name.clone();
    // the rig camera's profile, as generation and deployment process with it
    let profile = rig
        .cameras
        .iter()
        .find(|c| c.name == camera)
        .map(|c| c.profile.clone())
        .unwrap_or_else(|| setup0.camera.profile.clone());
    let processing = profile.processing();
    let mut processor =
        CameraAwareProcessor::new(profile.intrinsics, processing.clone()).map_err(|e| {
            field_error(
                first.join("setup.toml"),
                "camera.profile",
                None,
                e.to_string(),
            )
        })?;
    let layout = StateLayout::for_rig(&rig, opts.rotation);
    let dims = layout.dims();
    let n = processing.points;
    let claim = OutputClaim::new(out, opts.replace)?;
    // each bundle's setup first: a mismatch is found before any frame is processed
    let mut setups = Vec::with_capacity(bundles.len());
    let mut seen: Vec<(PathBuf, &PathBuf)> = Vec::with_capacity(bundles.len());
    for b in bundles {
        let s = crate::source::bundle::read_setup(b)?;
        // one bundle twice would silently double its weight in training
        if let Ok(c) = std::fs::canonicalize(b) {
            if let Some((_, first)) = seen.iter().find(|(x, _)| *x == c) {
                return Err(field_error(
                    b.clone(),
                    "bundles",
                    None,
                    format!("given twice (also as {})", first.display()),
                ));
            }
            seen.push((c, b));
        }
        let field =
            |field: &str, what: String| field_error(b.join("setup.toml"), field, None, what);
        if bundle_rig(b, &s)?.name != rig.name {
            return Err(field(
                "robot",
                format!(
                    "rig {:?}, but {} has {:?}",
                    s.robot,
                    first.display(),
                    setup0.robot
                ),
            ));
        }
        if s.camera.name != camera || s.camera.profile.intrinsics != profile.intrinsics {
            return Err(field(
                "camera",
                format!(
                    "camera {:?} ({}x{}), but {} has {:?} ({}x{}): one dataset is one deployment camera",
                    s.camera.name,
                    s.camera.profile.intrinsics.width,
                    s.camera.profile.intrinsics.height,
                    first.display(),
                    camera,
                    profile.intrinsics.width,
                    profile.intrinsics.height
                ),
            ));
        }
        if s.task != setup0.task {
            return Err(field(
                "task",
                format!(
                    "{:?}, but {} has {:?}",
                    s.task,
                    first.display(),
                    setup0.task
                ),
            ));
        }
        setups.push(s);
    }
    let total_recordings: usize = setups.iter().map(|s| s.replays.max(1)).sum();
    let mut writer = ZarrWriter::create_claimed(claim, n, dims, opts.codec)?;
    let arm_names: Vec<String> = rig.arms.iter().map(|a| a.name.clone()).collect();
    let (w, h) = (profile.intrinsics.width, profile.intrinsics.height);
    let mut cloud = PointCloud::with_capacity(n, true);
    let (mut points, mut state, mut action) = (Vec::new(), Vec::new(), Vec::new());
    let mut demos = Vec::new();
    let mut frames_total = 0u64;
    let mut sparse_frames = 0u64;
    let mut done_recordings = 0;
    for (bi, (b, s)) in bundles.iter().zip(&setups).enumerate() {
        for k in 0..s.replays.max(1) {
            let (_, rec) = Bundle::read_recording(b, k)?;
            let e = writer.episodes() as u64;
            points.clear();
            state.clear();
            action.clear();
            let rec_file = b.join(crate::source::bundle::recording_name(k));
            for (t, frame) in rec.frames.iter().enumerate() {
                if crate::interrupt::requested() {
                    return Err(FromBundlesError::Interrupted);
                }
                let bad = |what: String| field_error(rec_file.clone(), "frame", Some(t), what);
                if frame.depth_mm.len() != (w * h) as usize {
                    return Err(bad(format!(
                        "{} depth pixels, the camera has {w}x{h}",
                        frame.depth_mm.len()
                    )));
                }
                let depth = DepthImage::Millimetres {
                    width: w,
                    height: h,
                    data: frame.depth_mm.clone(),
                };
                let seed = opts.seed ^ (e << 32) ^ t as u64;
                let colour = (!frame.colour.is_empty()).then_some(frame.colour.as_slice());
                processor
                    .process_depth(&depth, colour, seed, &mut cloud)
                    .map_err(|err| bad(err.to_string()))?;
                if processor.last_voxel_count() < 256 {
                    sparse_frames += 1;
                }
                xyzrgb_rows(&cloud, &mut points);
                for (a, name) in arm_names.iter().enumerate() {
                    let f = frame
                        .arms
                        .iter()
                        .find(|x| &x.name == name)
                        .ok_or_else(|| bad(format!("no state of arm {name:?}")))?;
                    layout.push_arm(a, &f.base_from_ee, f.gripper_width, &mut state);
                    layout.push_arm(
                        a,
                        &f.action_base_from_ee,
                        f.action_gripper_width,
                        &mut action,
                    );
                }
                progress(done_recordings, total_recordings);
            }
            if let Some(t) = state.iter().chain(&action).position(|v| !v.is_finite()) {
                return Err(field_error(
                    rec_file,
                    "state/action",
                    Some(t / (2 * dims).max(1)),
                    "a value that is not finite",
                ));
            }
            writer.push_episode(rec.frames.len(), &points, &state, &action)?;
            frames_total += rec.frames.len() as u64;
            demos.push([bi, 0, k]);
            done_recordings += 1;
            progress(done_recordings, total_recordings);
        }
    }
    let written = writer.episodes();
    let wall = t0.elapsed().as_secs_f64();
    let mut timings = BTreeMap::new();
    timings.insert("wall_total_s".to_string(), wall);
    let report = Report {
        format: DATASET_FORMAT.to_string(),
        dataset: out.to_path_buf(),
        task: setup0.task.clone(),
        camera,
        seed: opts.seed,
        layouts: bundles.len(),
        perturbations: 1,
        replays: setups.iter().map(|s| s.replays.max(1)).max().unwrap_or(1),
        candidates: written,
        written,
        rejected: BTreeMap::new(),
        frames: frames_total,
        points_per_frame: n,
        state_dims: dims,
        rotation: opts.rotation,
        ablation: None,
        fill: processing.fill,
        codec: opts.codec.to_string(),
        timings,
        frames_per_s: frames_total as f64 / wall.max(1e-9),
        demos,
        demo_transforms: vec![
            DemoTransforms {
                skills: Vec::new(),
                base: [0.0; 3],
            };
            written
        ],
        sparse_frames,
        min_frame_points: 256,
        intrinsics: profile.intrinsics,
        shard: None,
        sample_digest: String::new(),
        processing: Some(ReportProcessing::of(&processing)),
        recorded_from: bundles.to_vec(),
    };
    let json = serde_json::to_vec_pretty(&report)
        .map_err(|e| field_error(out.join("report.json"), "report", None, e.to_string()))?;
    writer.finish(&[("report.json", json)])?;
    Ok(report)
}
