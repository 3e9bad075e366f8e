//! The generation pipeline: parsed source → sampled specs → augmented demos
//! → synthesized observations → zarr + report + preview.
//!
//! Specs are processed in batches in parallel (rayon); each demo depends
//! only on its spec and the source, and demos are written in spec order,
//! so the dataset is byte-identical for a seed whatever the thread count.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;

use crate::augment::{
    AugmentOptions, AugmentedDemo, DemoSpec, DeployCamera, MotionPlanner, Observer, Rejection,
    SceneParts, SkillPlan, augment, sample_specs,
};
use crate::camera::{
    CameraError, EnvExpander, ExpandParams, FillMode, PinholeIntrinsics, ProcessingConfig,
    xyzrgb_rows,
};
pub use crate::dataset::GeneratedDemo;
pub use crate::dataset::report::{DemoTransforms, Report, Shard};
use crate::dataset::zarr::{Codec, OutputClaim};
use crate::dataset::{Rotation, StateLayout, ZarrError, ZarrWriter};
use crate::geom::PointCloud;
use crate::parse::ParsedSource;
use crate::robot::RigCloudSampler;

/// Errors of the pipeline (not rejections: those are counted).
#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    /// The source cannot be augmented at all.
    #[error("{0}")]
    Source(String),
    /// Camera processing.
    #[error(transparent)]
    Camera(#[from] CameraError),
    /// Writing the dataset.
    #[error(transparent)]
    Zarr(#[from] ZarrError),
    /// Writing the report or preview.
    #[error("{path}: {what}")]
    Output {
        /// The file.
        path: PathBuf,
        /// What failed.
        what: String,
    },
    /// Every candidate was rejected: nothing is written (the partial
    /// output is removed).
    #[error("no demo written: all {candidates} candidates were rejected ({reasons})")]
    NoDemo {
        /// Candidates tried.
        candidates: usize,
        /// The rejection reasons, most frequent first (`name count`).
        reasons: String,
    },
    /// [`crate::interrupt::request`] was called (Ctrl-C, SIGTERM): the run
    /// stopped and removed its partial output.
    #[error("interrupted: nothing was written")]
    Interrupted,
}

/// Options of a generation run.
#[derive(Debug, Clone)]
pub struct GenerateOptions {
    /// Augmentation (layouts, seed, workspace).
    pub augment: AugmentOptions,
    /// Deployment camera (a rig camera name).
    pub camera: String,
    /// Scene parts and CAP steps.
    pub parts: SceneParts,
    /// State/action rotation representation.
    pub rotation: Rotation,
    /// Minimum points of every object visible in the first frame (exterior
    /// camera) or in some frame (wrist camera).
    pub min_visible_points: usize,
    /// A written frame whose cloud has fewer real points than this (the
    /// rest of the N rows is zero padding) is counted as sparse in the
    /// report (`sparse_frames`): a wrist camera closer to the scene than its
    /// minimum range sees almost nothing, as it will at deployment.
    pub min_frame_points: usize,
    /// Demos processed per parallel batch.
    pub batch: usize,
    /// The fill mode, overriding the deployment camera profile's
    /// `processing.fill` (`None`: the profile's).
    pub fill: Option<FillMode>,
    /// Seconds the caller spent pre-processing the source (SP), recorded in
    /// the report's timings as `parse_s`.
    pub parse_s: Option<f64>,
    /// Also write each written demo as `DIR/demo_NNNN.mcap` (Foxglove
    /// PointCloud + FrameTransforms; [`crate::dataset::mcap`]).
    pub mcap_dir: Option<PathBuf>,
    /// The Blosc codec of the dataset's arrays (`--codec`).
    pub codec: Codec,
    /// Generate only this part of the sample set (`--shard K/N`); the parts
    /// are joined by [`crate::dataset::merge`].
    pub shard: Option<Shard>,
}

/// FNV-1a 64 (a stable, dependency-free fingerprint; not a security hash).
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
    fn bytes(&mut self, b: &[u8]) {
        for x in b {
            self.0 ^= *x as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    fn f64s(&mut self, v: &[f64]) {
        for x in v {
            self.bytes(&x.to_le_bytes());
        }
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
    fn iso(&mut self, x: &nalgebra::Isometry3<f64>) {
        let (t, q) = (x.translation.vector, x.rotation.quaternion());
        self.f64s(&[t.x, t.y, t.z, q.i, q.j, q.k, q.w]);
    }
}

impl GenerateOptions {
    /// Defaults around `augment` for camera `camera`.
    pub fn new(augment: AugmentOptions, camera: &str) -> Self {
        Self {
            augment,
            camera: camera.into(),
            parts: SceneParts::default(),
            rotation: Rotation::default(),
            min_visible_points: 30,
            min_frame_points: 256,
            batch: 8,
            fill: None,
            parse_s: None,
            mcap_dir: None,
            codec: Codec::default(),
            shard: None,
        }
    }
}

/// Everything a run needs that is shared by its demos.
pub struct Pipeline<'a> {
    /// The source.
    pub src: &'a ParsedSource,
    /// Skills and backtracking.
    pub plan: SkillPlan,
    /// The motion planner.
    pub planner: MotionPlanner,
    /// The deployment camera.
    pub camera: DeployCamera,
    /// Its intrinsics.
    pub intrinsics: PinholeIntrinsics,
    /// Its depth range (what its sensor returns, metres).
    pub depth_range: crate::camera::DepthRange,
    /// Its processing parameters.
    pub processing: ProcessingConfig,
    /// The expand fill of the source environment (`processing.fill =
    /// expand` with the environment and the fill step on).
    pub expander: Option<Arc<EnvExpander>>,
    /// The regenerated robot's samples, drawn once and shared by the observers.
    pub robot: RigCloudSampler,
    /// Sample spacing of the synthetic scene's objects and robot (metres):
    /// the larger of the robot's and the sparsest object template's mean
    /// spacing, times [`RANDOM_SAMPLE_REACH`].
    pub spacing_m: f32,
    /// Sample spacing of each environment point (metres;
    /// [`ParsedSource::env_spacing_m`]); `None`: `spacing_m` there too.
    pub env_spacing_m: Option<Arc<[f32]>>,
    /// State layout.
    pub layout: StateLayout,
    /// Options.
    pub opts: GenerateOptions,
}

impl<'a> Pipeline<'a> {
    /// Prepares the pipeline of `src`.
    pub fn new(src: &'a ParsedSource, opts: GenerateOptions) -> Result<Self, GenerateError> {
        let plan = SkillPlan::new(src).map_err(|e| GenerateError::Source(e.to_string()))?;
        if plan.skills.is_empty() {
            return Err(GenerateError::Source(
                "annotation.json: the demonstration has no skill segment".into(),
            ));
        }
        if opts.shard.is_some() && opts.mcap_dir.is_some() {
            return Err(GenerateError::Source(
                "--mcap cannot be combined with --shard: MCAP files are numbered by the demo's place in the whole dataset, which a part does not know; write them from an unsharded run".into(),
            ));
        }
        let planner =
            MotionPlanner::new(src, 0.01).map_err(|e| GenerateError::Source(e.to_string()))?;
        let camera = DeployCamera::of_rig(src, &opts.camera)
            .map_err(|e| GenerateError::Source(format!("--camera: {e}")))?;
        let profile = src
            .rig
            .cameras
            .iter()
            .find(|c| c.name == opts.camera)
            .map(|c| c.profile.clone())
            .unwrap_or_else(|| src.profile.clone());
        // generation (and deployment) process with the rig camera's profile:
        // a different [processing] in the bundle's setup.toml would be ignored
        if let (Some(given), Some(rc)) = (
            &src.profile.processing,
            src.rig.cameras.iter().find(|c| c.name == src.camera_name),
        ) && *given != rc.profile.processing()
        {
            return Err(GenerateError::Source(format!(
                "setup.toml: field camera.profile.processing differs from the [processing] of the rig camera {:?} (profile {:?}), which generation and deployment both use; remove it from setup.toml or make it equal",
                rc.name, rc.profile.name
            )));
        }
        let mut processing = profile.processing();
        if let Some(f) = opts.fill {
            processing.fill = f;
        }
        let expander =
            if processing.fill == FillMode::Expand && opts.parts.env && opts.parts.steps.fill {
                let e = EnvExpander::fit(&src.env, src.env_view.clone(), ExpandParams::default())
                    .map_err(GenerateError::Source)?;
                tracing::info!(
                    planes = e.planes().len(),
                    "expand fill: environment planes fitted"
                );
                Some(Arc::new(e))
            } else {
                None
            };
        let robot = Observer::robot_sampler(&src.rig)?;
        let spacing_m = src
            .objects
            .iter()
            .map(|o| sample_spacing(&o.cloud.xyz))
            .fold(Observer::robot_spacing_m(), f32::max)
            * RANDOM_SAMPLE_REACH;
        let env_spacing_m = Some(Arc::from(src.env_spacing_m.as_slice()));
        Ok(Self {
            src,
            plan,
            planner,
            camera,
            intrinsics: profile.intrinsics,
            depth_range: profile.depth_range,
            processing,
            expander,
            robot,
            spacing_m,
            env_spacing_m,
            layout: StateLayout::for_rig(&src.rig, opts.rotation),
            opts,
        })
    }

    /// A fresh observer (one per thread).
    pub fn observer(&self) -> Result<Observer, GenerateError> {
        let mut o = Observer::new(
            &self.robot,
            self.camera,
            self.intrinsics,
            self.processing.clone(),
            self.opts.parts,
            self.expander.clone(),
        )?;
        o.set_point_spacing((self.spacing_m > 0.0).then_some(self.spacing_m));
        o.set_env_spacing(self.env_spacing_m.clone());
        Ok(o)
    }

    /// The specs of this run.
    pub fn specs(&self) -> Vec<DemoSpec> {
        sample_specs(self.src, &self.plan, &self.opts.augment)
    }

    /// A fingerprint (16 hex digits) of everything that makes the rows of
    /// a candidate: every spec of the whole sample set (indices, sampled
    /// transforms, observation seeds), the row layout, the points per
    /// frame, the camera and its processing, the scene parts. The parts of
    /// one sharded run share it; [`crate::dataset::merge`] refuses parts
    /// that do not.
    pub fn sample_digest(&self, specs: &[DemoSpec]) -> String {
        let mut h = Fnv::new();
        h.u64(specs.len() as u64);
        for s in specs {
            for v in [s.layout, s.perturbation, s.replay, s.skill_x.len()] {
                h.u64(v as u64);
            }
            for x in &s.skill_x {
                h.iso(x);
            }
            h.iso(&s.base_x);
            h.u64(s.seed);
        }
        for home in &self.layout.home {
            let q = home.quaternion();
            h.f64s(&[q.i, q.j, q.k, q.w]);
        }
        h.bytes(format!("{:?}", self.layout.rotation).as_bytes());
        h.u64(self.processing.points as u64);
        h.bytes(self.opts.camera.as_bytes());
        h.bytes(
            format!(
                "{:?}|{:?}|{:?}",
                self.processing, self.opts.parts, self.intrinsics
            )
            .as_bytes(),
        );
        h.u64(self.opts.min_frame_points as u64);
        h.u64(self.src.replays.len() as u64);
        format!("{:016x}", h.0)
    }

    /// Augments one spec (no observation): the trajectory, joints and
    /// object poses, or the counted reason it is rejected.
    pub fn augment(&self, spec: &DemoSpec) -> Result<AugmentedDemo, Rejection> {
        augment(
            self.src,
            &self.plan,
            &self.planner,
            spec,
            &self.opts.augment,
        )
    }

    /// Points per frame of the written clouds.
    pub fn points_per_frame(&self) -> usize {
        self.processing.points
    }

    /// The layout of the dataset's state and action rows.
    pub fn layout(&self) -> &StateLayout {
        &self.layout
    }

    /// Appends frame `t`'s state row (the measured TCP and gripper width of
    /// every arm, in its augmented base frame) and action row (the
    /// commanded ones) of `demo`, exactly as the dataset stores them.
    pub fn push_rows(
        &self,
        demo: &AugmentedDemo,
        t: usize,
        state: &mut Vec<f32>,
        action: &mut Vec<f32>,
    ) {
        for (k, a) in demo.arms.iter().enumerate() {
            let base_from_world = a.world_from_base.inverse();
            self.layout.push_arm(
                k,
                &(base_from_world * a.world_from_ee[t]),
                a.width[t],
                state,
            );
        }
        for (k, a) in demo.arms.iter().enumerate() {
            let base_from_world = a.world_from_base.inverse();
            self.layout.push_arm(
                k,
                &(base_from_world * a.action_world_from_ee(t)),
                a.action_width[t],
                action,
            );
        }
    }

    /// Augments and observes one spec.
    pub fn synthesize(
        &self,
        spec: &DemoSpec,
        observer: &mut Observer,
    ) -> Result<Result<GeneratedDemo, Rejection>, GenerateError> {
        let t0 = Instant::now();
        let demo = match self.augment(spec) {
            Ok(d) => d,
            Err(r) => return Ok(Err(r)),
        };
        let t1 = Instant::now();
        let n = self.processing.points;
        let frames = demo.len();
        let mut points = Vec::with_capacity(frames * n * 6);
        let dims = self.layout.dims();
        let mut state = Vec::with_capacity(frames * dims);
        let mut action = Vec::with_capacity(frames * dims);
        let mut cloud = PointCloud::with_capacity(n, true);
        // an exterior camera must see every task object in the first frame;
        // a wrist camera (which may start looking past an object) at some frame
        let wrist = matches!(self.camera, DeployCamera::Wrist { .. });
        let mut most_seen = vec![0usize; self.src.objects.len()];
        let mut cap_seconds = (0.0, 0.0);
        let mut sparse_frames = 0;
        for t in 0..frames {
            let seed = spec.seed.wrapping_add(t as u64);
            observer.observe(self.src, &demo, t, seed, &mut cloud)?;
            let ct = observer.processor().timings();
            cap_seconds.0 += ct.cap_s;
            cap_seconds.1 += ct.downsample_s;
            for (m, v) in most_seen.iter_mut().zip(observer.visible_object_points()) {
                *m = (*m).max(*v);
            }
            let judge = if wrist { t + 1 == frames } else { t == 0 };
            if judge && most_seen.iter().any(|v| *v < self.opts.min_visible_points) {
                return Ok(Err(Rejection::Unseen));
            }
            if cloud.len() < self.opts.min_frame_points {
                sparse_frames += 1;
            }
            xyzrgb_rows(&cloud, &mut points);
            self.push_rows(&demo, t, &mut state, &mut action);
        }
        let seconds = ((t1 - t0).as_secs_f64(), t1.elapsed().as_secs_f64());
        Ok(Ok(GeneratedDemo {
            demo,
            points,
            state,
            action,
            seconds,
            cap_seconds,
            sparse_frames,
        }))
    }
}

/// Uniformly random surface samples leave holes wider than their mean
/// spacing `1/sqrt(density)`; the spacing declared for the robot's and the
/// templates' samples is this multiple of it. Of 1.0, 1.2 and 1.6, 1.2 is
/// the smallest that closed them in `r2rgen eval fidelity --task
/// stack_brick --camera wrist` (object-region Chamfer 2.01 mm at 1.0,
/// 1.49 mm at 1.2 and at 1.6).
pub const RANDOM_SAMPLE_REACH: f32 = 1.2;

/// Sample spacing `1/sqrt(density)` of a surface sample `xyz` (metres),
/// estimated from nearest neighbours between its even and odd points (two
/// samples of half the density): for uniform random samples the median
/// such distance is 0.665 / sqrt(density). Up to 2,000 queries; 0 for fewer
/// than 2 points.
fn sample_spacing(xyz: &[glam::Vec3]) -> f32 {
    let even: Vec<glam::Vec3> = xyz.iter().step_by(2).copied().collect();
    let Ok(nn) = crate::geom::NearestNeighbors::build(&even) else {
        return 0.0;
    };
    let odd = xyz.iter().skip(1).step_by(2);
    let step = (xyz.len() / 2 / 2000).max(1);
    let mut d: Vec<f32> = odd.step_by(step).map(|p| nn.nearest(*p).1).collect();
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    d.select_nth_unstable_by(mid, f32::total_cmp);
    d[mid] / 0.665
}

/// Writes demo `index` of the dataset as `dir/demo_NNNN.mcap` (atomically).
fn write_demo_mcap(
    pipe: &Pipeline<'_>,
    dir: &Path,
    index: usize,
    g: &GeneratedDemo,
) -> Result<(), GenerateError> {
    let arms: Vec<String> = pipe.src.rig.arms.iter().map(|a| a.name.clone()).collect();
    let ids: Vec<u32> = pipe.src.objects.iter().map(|o| o.id).collect();
    let bytes = crate::dataset::mcap::demo_mcap(
        g,
        &pipe.camera,
        &arms,
        &ids,
        pipe.processing.points,
        pipe.layout.dims(),
        pipe.src.rate_hz,
    )
    .map_err(GenerateError::Source)?;
    let path = dir.join(format!("demo_{index:04}.mcap"));
    std::fs::create_dir_all(dir)
        .and_then(|_| crate::write_atomic(&path, &bytes))
        .map_err(|e| GenerateError::Source(format!("{}: {e}", path.display())))
}

/// `[x, y, yaw]` of a planar transform (translation in metres, rotation
/// about the world z axis in radians).
fn planar(x: &nalgebra::Isometry3<f64>) -> [f64; 3] {
    [
        x.translation.x,
        x.translation.y,
        x.rotation.euler_angles().2,
    ]
}

/// Runs the pipeline into `out` (a `.zarr` directory that must not exist,
/// or, with `replace`, a dataset this program wrote: see
/// [`OutputClaim`]); `progress(done, total)` is called after each batch.
/// Returns the report.
pub fn run(
    pipe: &Pipeline<'_>,
    out: &Path,
    replace: bool,
    ablation: Option<String>,
    task: Option<String>,
    progress: impl FnMut(usize, usize),
) -> Result<Report, GenerateError> {
    let claim = OutputClaim::new(out, replace)?;
    run_claimed(pipe, claim, ablation, task, progress)
}

/// [`run`] into an output claimed before the long work started. On any
/// error, and on [`crate::interrupt::request`] (checked before every
/// demo), the partial dataset is removed and nothing is left at the
/// output but what was there before.
pub fn run_claimed(
    pipe: &Pipeline<'_>,
    claim: OutputClaim,
    ablation: Option<String>,
    task: Option<String>,
    mut progress: impl FnMut(usize, usize),
) -> Result<Report, GenerateError> {
    let t_start = Instant::now();
    let all_specs = pipe.specs();
    let sample_digest = pipe.sample_digest(&all_specs);
    let specs = match pipe.opts.shard {
        Some(shard) => &all_specs[shard.range(all_specs.len())],
        None => &all_specs[..],
    };
    let n = pipe.processing.points;
    let out = claim.path().to_path_buf();
    let out = out.as_path();
    let mut writer = ZarrWriter::create_claimed(claim, n, pipe.layout.dims(), pipe.opts.codec)?;
    let mut rejected: BTreeMap<String, usize> = Rejection::ALL
        .iter()
        .map(|r| (r.name().to_string(), 0))
        .collect();
    let (mut aug_s, mut obs_s, mut write_s) = (0.0, 0.0, 0.0);
    let (mut cap_s, mut down_s) = (0.0, 0.0);
    let mut demos = Vec::new();
    let mut sparse_frames = 0u64;
    let mut demo_transforms = Vec::new();
    let mut previews = Vec::new();
    let mut preview_layouts: Vec<usize> = Vec::new();
    let threads = rayon::current_num_threads().max(1);
    let batch = pipe.opts.batch.max(threads);
    let mut done = 0;
    // writing batch k overlaps the synthesis of batch k + 1 (rayon::join: the
    // writer runs on this thread, the next batch on the pool); the written
    // order is the specs' order either way
    type Batch = Vec<Result<Result<GeneratedDemo, Rejection>, GenerateError>>;
    let mut write_batch = |results: Batch| -> Result<(), GenerateError> {
        for r in results {
            match r? {
                Ok(g) => {
                    aug_s += g.seconds.0;
                    obs_s += g.seconds.1;
                    cap_s += g.cap_seconds.0;
                    down_s += g.cap_seconds.1;
                    let tw = Instant::now();
                    writer.push_episode(g.frames(), &g.points, &g.state, &g.action)?;
                    if let Some(dir) = &pipe.opts.mcap_dir {
                        write_demo_mcap(pipe, dir, demos.len(), &g)?;
                    }
                    write_s += tw.elapsed().as_secs_f64();
                    // the first demo of each of the first 8 layouts written
                    let layout = g.demo.spec.layout;
                    if previews.len() < 8 && !preview_layouts.contains(&layout) {
                        preview_layouts.push(layout);
                        previews.push(g.points[..n * 6].to_vec());
                    }
                    sparse_frames += g.sparse_frames as u64;
                    demo_transforms.push(DemoTransforms {
                        skills: g.demo.spec.skill_x.iter().map(planar).collect(),
                        base: planar(&g.demo.spec.base_x),
                    });
                    demos.push([
                        g.demo.spec.layout,
                        g.demo.spec.perturbation,
                        g.demo.spec.replay,
                    ]);
                }
                Err(reason) => *rejected.entry(reason.name().to_string()).or_default() += 1,
            }
        }
        Ok(())
    };
    let synthesize = |chunk: &[DemoSpec]| -> Batch {
        chunk
            .par_iter()
            .map_init(
                || pipe.observer(),
                |obs, spec| match obs {
                    _ if crate::interrupt::requested() => Err(GenerateError::Interrupted),
                    Ok(o) => pipe.synthesize(spec, o),
                    Err(e) => Err(GenerateError::Source(e.to_string())),
                },
            )
            .collect()
    };
    let mut pending: Option<Batch> = None;
    for chunk in specs.chunks(batch) {
        if crate::interrupt::requested() {
            return Err(GenerateError::Interrupted);
        }
        let previous = pending.take();
        let (written, results) = rayon::join(
            || previous.map_or(Ok(()), &mut write_batch),
            || synthesize(chunk),
        );
        written?;
        pending = Some(results);
        done += chunk.len();
        progress(done, specs.len());
    }
    if let Some(last) = pending.take() {
        write_batch(last)?;
    }
    let frames = writer.frames();
    let written = writer.episodes();
    // a part may hold no demo (every candidate of it rejected, or none at
    // all); the merge of all parts is where "no demo" is an error
    if written == 0 && pipe.opts.shard.is_none() {
        let mut top: Vec<(&String, &usize)> = rejected.iter().filter(|(_, n)| **n > 0).collect();
        top.sort_by(|a, b| b.1.cmp(a.1).then(a.0.cmp(b.0)));
        return Err(GenerateError::NoDemo {
            candidates: specs.len(),
            reasons: top
                .iter()
                .map(|(r, n)| format!("{r} {n}"))
                .collect::<Vec<_>>()
                .join(", "),
        });
    }
    let total = t_start.elapsed().as_secs_f64();
    let mut timings = BTreeMap::new();
    timings.insert("wall_total_s".to_string(), total);
    timings.insert("thread_sum_augment_s".to_string(), aug_s);
    timings.insert("thread_sum_observe_s".to_string(), obs_s);
    timings.insert("thread_sum_observe_cap_s".to_string(), cap_s);
    timings.insert("thread_sum_observe_downsample_s".to_string(), down_s);
    timings.insert(
        "thread_sum_observe_scene_s".to_string(),
        (obs_s - cap_s - down_s).max(0.0),
    );
    timings.insert("write_s".to_string(), write_s);
    timings.insert("threads".to_string(), threads as f64);
    if let Some(p) = pipe.opts.parse_s {
        timings.insert("parse_s".to_string(), p);
    }
    let mut report = Report {
        format: crate::dataset::zarr::DATASET_FORMAT.to_string(),
        dataset: out.to_path_buf(),
        task,
        camera: pipe.opts.camera.clone(),
        seed: pipe.opts.augment.seed,
        layouts: pipe.opts.augment.layouts,
        perturbations: pipe.opts.augment.perturbations,
        replays: pipe.src.replays.len(),
        candidates: specs.len(),
        written,
        rejected,
        frames,
        points_per_frame: n,
        state_dims: pipe.layout.dims(),
        rotation: pipe.layout.rotation,
        ablation,
        fill: pipe.processing.fill,
        codec: pipe.opts.codec.to_string(),
        timings,
        frames_per_s: frames as f64 / total.max(1e-9),
        demos,
        demo_transforms,
        sparse_frames,
        min_frame_points: pipe.opts.min_frame_points,
        intrinsics: pipe.intrinsics,
        shard: pipe.opts.shard,
        sample_digest,
        processing: Some(crate::dataset::report::ReportProcessing::of(
            &pipe.processing,
        )),
        recorded_from: Vec::new(),
    };
    let preview =
        crate::dataset::preview::preview_png(&previews, &preview_layouts, n, &pipe.intrinsics)
            .map_err(|what| GenerateError::Output {
                path: out.join("preview.png"),
                what,
            })?;
    let tw = Instant::now();
    let json = |r: &Report| serde_json::to_vec_pretty(r).unwrap_or_default();
    let extras = [("report.json", json(&report)), ("preview.png", preview)];
    if crate::interrupt::requested() {
        return Err(GenerateError::Interrupted);
    }
    writer.finish(&extras)?;
    // the report inside the dataset has the timings up to the rename; the
    // returned one adds the rename
    report
        .timings
        .insert("write_s".into(), write_s + tw.elapsed().as_secs_f64());
    Ok(report)
}
