//! The iDP3/DP3 replay-buffer zarr (v2) written with the zarrs crate:
//!
//! ```text
//! OUT.zarr/
//!   .zgroup                      {"zarr_format": 2}
//!   data/point_cloud             float32 (T, N, 6): x, y, z (m, camera frame), r, g, b (0-255)
//!   data/state                   float32 (T, D)
//!   data/action                  float32 (T, D)
//!   meta/episode_ends            int64 (E,): exclusive end frame of each episode
//! ```
//!
//! Chunks of 100 frames along T, Blosc with byte shuffle and the run's
//! [`Codec`] (`--codec`, default [`DEFAULT_CODEC`]; the reference iDP3 /
//! DemoGen datasets use zstd level 3). Frames are streamed:
//! a chunk is compressed and stored as soon as it is full; the shapes are
//! written at [`ZarrWriter::finish`]. Everything goes to `OUT.zarr.partial`
//! first and is renamed at the end, so an interrupted run leaves nothing
//! that looks like a dataset.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use zarrs::array::{Array, ArrayMetadata};
use zarrs::filesystem::FilesystemStore;
use zarrs::metadata::v2::ArrayMetadataV2;

/// Frames per chunk along T.
pub const CHUNK_FRAMES: usize = 100;

/// Errors writing the dataset; each names the path.
#[derive(Debug, thiserror::Error)]
pub enum ZarrError {
    /// File system.
    #[error("{path}: {error}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The error.
        error: std::io::Error,
    },
    /// zarrs refused something.
    #[error("{path}: {what}")]
    Zarr {
        /// The array path.
        path: String,
        /// What.
        what: String,
    },
    /// A frame of the wrong size.
    #[error("{array}: a frame has {got} values, expected {expected}")]
    FrameSize {
        /// Array.
        array: &'static str,
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
    },
    /// The output exists and may not be replaced: it is not a dataset this
    /// program wrote, or replacing was not asked for.
    #[error("{path}: {why}")]
    Refused {
        /// The output path.
        path: PathBuf,
        /// Why.
        why: String,
    },
    /// A file of the dataset is not what r2rgen wrote: its CRC-32 differs
    /// from [`super::digests::DIGESTS_FILE`]'s, it is missing, or it was added.
    #[error("{path}: {what}")]
    Damaged {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// Another run holds the output's lock file.
    #[error(
        "{lock}: another run is writing {out} (its lock is held); wait for it or choose another output"
    )]
    Locked {
        /// The output path.
        out: PathBuf,
        /// The lock file.
        lock: PathBuf,
    },
}

impl ZarrError {
    /// True for errors the user caused and can fix (an output that may not
    /// be replaced, a held lock, a path that cannot be created): exit code 2.
    pub fn is_user_error(&self) -> bool {
        match self {
            Self::Refused { .. } | Self::Locked { .. } | Self::Damaged { .. } => true,
            Self::Io { error, .. } => matches!(
                error.kind(),
                std::io::ErrorKind::PermissionDenied
                    | std::io::ErrorKind::AlreadyExists
                    | std::io::ErrorKind::NotADirectory
                    | std::io::ErrorKind::IsADirectory
                    | std::io::ErrorKind::ReadOnlyFilesystem
                    | std::io::ErrorKind::InvalidFilename
                    | std::io::ErrorKind::NotFound
                    | std::io::ErrorKind::StorageFull
            ),
            _ => false,
        }
    }
}

/// The value of `format` in the `report.json` of every dataset this program
/// writes: what `--force` looks for before it replaces a directory.
pub const DATASET_FORMAT: &str = "r2rgen-dataset";

/// `path` with `suffix` appended to its last component (`out.zarr` →
/// `out.zarr.lock`).
fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

/// True when `dir` is a dataset this program wrote: a directory whose
/// `report.json` says `"format": "r2rgen-dataset"` (or, from before the
/// marker, holds the report's `candidates`, `written` and `demos`) beside
/// a zarr group.
fn is_our_dataset(dir: &Path) -> bool {
    if !dir.join(".zgroup").is_file() {
        return false;
    }
    let Ok(text) = crate::fsutil::read_text(&dir.join("report.json")) else {
        return false;
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return false;
    };
    v.get("format").and_then(|f| f.as_str()) == Some(DATASET_FORMAT)
        || (v.get("format").is_none()
            && ["candidates", "written", "demos"]
                .iter()
                .all(|k| v.get(k).is_some()))
}

/// An output path claimed by this process: checked (it does not exist, or
/// it is a dataset this program wrote and replacing it was asked for; its
/// parent can be created) and locked exclusively (`OUT.lock` beside it,
/// an advisory `flock` held until the claim is dropped). Claim before any long work, so a second run to the same
/// output, or an output that cannot be written, stops at once. The lock
/// file is removed when the claim is dropped.
#[derive(Debug)]
pub struct OutputClaim {
    out: PathBuf,
    replace: bool,
    lock_path: PathBuf,
    _lock: std::fs::File,
}

impl OutputClaim {
    /// Claims `out`; `replace` allows replacing an existing dataset this
    /// program wrote (never anything else: a source bundle, a directory
    /// of other files, a regular file).
    pub fn new(out: &Path, replace: bool) -> Result<Self, ZarrError> {
        let io = |path: &Path, error| ZarrError::Io {
            path: path.into(),
            error,
        };
        if out.as_os_str().is_empty() || out.file_name().is_none() {
            return Err(ZarrError::Refused {
                path: out.into(),
                why: "not a path a dataset can be written to (give a directory name such as out.zarr)".into(),
            });
        }
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
        }
        let lock_path = sibling(out, ".lock");
        let lock = lock_exclusive(out, &lock_path)?;
        // from here on, dropping the claim (also on a refusal below) removes the lock file
        let claim = Self {
            out: out.into(),
            replace,
            lock_path,
            _lock: lock,
        };
        // checked under the lock: nobody else is writing it now
        if let Ok(meta) = std::fs::symlink_metadata(out) {
            if !replace {
                return Err(ZarrError::Refused {
                    path: out.into(),
                    why: "already exists; choose another output or pass --force (which replaces only a dataset r2rgen wrote)".into(),
                });
            }
            if !meta.is_dir() || !is_our_dataset(out) {
                return Err(ZarrError::Refused {
                    path: out.into(),
                    why: format!(
                        "exists and is not a dataset r2rgen wrote (no report.json with \"format\": \"{DATASET_FORMAT}\"); --force replaces only those, so it is left alone"
                    ),
                });
            }
        }
        Ok(claim)
    }

    /// The claimed output path.
    pub fn path(&self) -> &Path {
        &self.out
    }

    /// The lock file beside it.
    pub fn lock_path(&self) -> &Path {
        &self.lock_path
    }
}

impl Drop for OutputClaim {
    fn drop(&mut self) {
        // removed while still locked; a run that opened it meanwhile finds
        // its inode unlinked and retries on a fresh file (lock_exclusive)
        let _ = std::fs::remove_file(&self.lock_path);
    }
}

/// Opens `lock_path` and takes its exclusive advisory lock without
/// waiting. The lock file is removed by its holder when done, so after
/// locking, the path must still name the locked inode; else another run
/// removed it in between and this one retries on the new file.
fn lock_exclusive(out: &Path, lock_path: &Path) -> Result<std::fs::File, ZarrError> {
    use std::os::unix::fs::MetadataExt;
    let io = |error| ZarrError::Io {
        path: lock_path.into(),
        error,
    };
    for _ in 0..16 {
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(lock_path)
            .map_err(io)?;
        match lock.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(ZarrError::Locked {
                    out: out.into(),
                    lock: lock_path.into(),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        let held = lock.metadata().map_err(io)?;
        match std::fs::metadata(lock_path) {
            Ok(now) if now.ino() == held.ino() && now.dev() == held.dev() => return Ok(lock),
            _ => continue,
        }
    }
    Err(ZarrError::Locked {
        out: out.into(),
        lock: lock_path.into(),
    })
}

struct Stream {
    name: &'static str,
    array: Array<FilesystemStore>,
    /// Values per frame.
    per_frame: usize,
    /// Trailing shape after T.
    inner: Vec<u64>,
    buffer: Vec<f32>,
    chunks: u64,
}

fn zerr(path: &str, e: impl std::fmt::Display) -> ZarrError {
    ZarrError::Zarr {
        path: path.into(),
        what: e.to_string(),
    }
}

/// The Blosc compressor of every array of a dataset (`--codec NAME:LEVEL`):
/// a Blosc internal compressor and its level, always with byte shuffle and
/// automatic block size, as numcodecs writes it (`{"id": "blosc", "cname",
/// "clevel", "shuffle": 1, "blocksize": 0}`), so Python zarr 2 and 3 and
/// the iDP3 / DP3 loaders read every choice.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Codec {
    /// Blosc's internal compressor: `zstd`, `lz4`, `lz4hc`, `zlib` or `blosclz`.
    pub cname: &'static str,
    /// Compression level, 1..=9.
    pub clevel: u8,
}

impl Codec {
    /// The compressors Blosc is built with here.
    pub const NAMES: [&'static str; 5] = ["zstd", "lz4", "lz4hc", "zlib", "blosclz"];

    /// Parses `NAME:LEVEL` (`lz4:1`, `zstd:3`); `NAME` alone takes level 5.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (name, level) = s.split_once(':').unwrap_or((s, "5"));
        let cname = Self::NAMES.iter().find(|n| **n == name).ok_or_else(|| {
            format!(
                "{s:?}: compressor {name:?} is not one of {}",
                Self::NAMES.join(", ")
            )
        })?;
        let clevel: u8 = level
            .parse()
            .ok()
            .filter(|l| (1..=9).contains(l))
            .ok_or_else(|| format!("{s:?}: level {level:?} is not 1..9"))?;
        Ok(Self { cname, clevel })
    }
}

impl Default for Codec {
    /// The default codec (see [`DEFAULT_CODEC`]).
    fn default() -> Self {
        DEFAULT_CODEC
    }
}

impl std::fmt::Display for Codec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.cname, self.clevel)
    }
}

/// The default dataset codec, chosen by measurement (docs/benchmarks.md):
/// Blosc zstd level 1 compressed the default job's 187 MB of chunks 6×
/// faster than zstd level 3 (0.58 s against 3.43 s on 2 cores) into 21 %
/// more bytes (120 MB against 100 MB); lz4 was another 1.4× faster for 25 %
/// more again. Every choice is read by numcodecs (iDP3, DP3, Python zarr).
pub const DEFAULT_CODEC: Codec = Codec {
    cname: "zstd",
    clevel: 1,
};

fn v2_meta(
    shape: &[u64],
    chunks: &[u64],
    dtype: &str,
    fill: serde_json::Value,
    codec: Codec,
) -> Result<ArrayMetadataV2, ZarrError> {
    let json = serde_json::json!({
        "zarr_format": 2,
        "shape": shape,
        "chunks": chunks,
        "dtype": dtype,
        "compressor": {"id": "blosc", "cname": codec.cname, "clevel": codec.clevel, "shuffle": 1, "blocksize": 0},
        "fill_value": fill,
        "order": "C",
        "filters": null,
    });
    serde_json::from_value(json).map_err(|e| zerr("metadata", e))
}

impl Stream {
    fn new(
        store: &Arc<FilesystemStore>,
        name: &'static str,
        inner: Vec<u64>,
        codec: Codec,
    ) -> Result<Self, ZarrError> {
        let mut shape = vec![0u64];
        shape.extend(&inner);
        let mut chunks = vec![CHUNK_FRAMES as u64];
        chunks.extend(&inner);
        let meta = v2_meta(&shape, &chunks, "<f4", serde_json::json!(0.0), codec)?;
        let array = Array::new_with_metadata(store.clone(), name, ArrayMetadata::V2(meta))
            .map_err(|e| zerr(name, e))?;
        let per_frame = inner.iter().product::<u64>() as usize;
        Ok(Self {
            name,
            array,
            per_frame,
            inner,
            buffer: Vec::with_capacity(per_frame * CHUNK_FRAMES),
            chunks: 0,
        })
    }

    fn push(&mut self, frame: &[f32]) -> Result<(), ZarrError> {
        if frame.len() != self.per_frame {
            return Err(ZarrError::FrameSize {
                array: self.name,
                got: frame.len(),
                expected: self.per_frame,
            });
        }
        self.buffer.extend_from_slice(frame);
        if self.buffer.len() == self.per_frame * CHUNK_FRAMES {
            self.flush()?;
        }
        Ok(())
    }

    fn frames(&self) -> u64 {
        self.chunks * CHUNK_FRAMES as u64 + (self.buffer.len() / self.per_frame.max(1)) as u64
    }

    fn flush(&mut self) -> Result<(), ZarrError> {
        if self.buffer.is_empty() {
            return Ok(());
        }
        // the edge chunk is stored full size, padded with the fill value (zarr v2)
        self.buffer.resize(self.per_frame * CHUNK_FRAMES, 0.0);
        let mut shape = vec![(self.chunks + 1) * CHUNK_FRAMES as u64];
        shape.extend(&self.inner);
        self.array
            .set_shape(shape)
            .map_err(|e| zerr(self.name, e))?;
        let mut idx = vec![self.chunks];
        idx.extend(self.inner.iter().map(|_| 0u64));
        self.array
            .store_chunk(&idx, self.buffer.as_slice())
            .map_err(|e| zerr(self.name, e))?;
        self.chunks += 1;
        self.buffer.clear();
        Ok(())
    }

    fn finish(&mut self) -> Result<u64, ZarrError> {
        let frames = self.frames();
        self.flush()?;
        let mut shape = vec![frames];
        shape.extend(&self.inner);
        self.array
            .set_shape(shape)
            .map_err(|e| zerr(self.name, e))?;
        self.array
            .store_metadata()
            .map_err(|e| zerr(self.name, e))?;
        Ok(frames)
    }
}

/// Streams episodes into an iDP3 zarr.
pub struct ZarrWriter {
    claim: OutputClaim,
    out: PathBuf,
    partial: PathBuf,
    /// Set when the dataset was renamed into place; until then dropping
    /// the writer removes the partial directory.
    finished: bool,
    /// Further names of `data/state` (copies written at [`Self::finish`]).
    state_aliases: Vec<String>,
    store: Arc<FilesystemStore>,
    codec: Codec,
    points: Stream,
    state: Stream,
    action: Stream,
    episode_ends: Vec<i64>,
}

impl std::fmt::Debug for ZarrWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZarrWriter")
            .field("out", &self.out)
            .field("episodes", &self.episode_ends.len())
            .finish_non_exhaustive()
    }
}

impl ZarrWriter {
    /// Starts `out` (which must not exist, or be a dataset this program
    /// wrote when `replace`: see [`OutputClaim`]) with `points` points per
    /// frame and `dims` state/action columns, compressed with `codec`;
    /// writes into `out.partial` until [`Self::finish`].
    pub fn create(
        out: &Path,
        points: usize,
        dims: usize,
        codec: Codec,
        replace: bool,
    ) -> Result<Self, ZarrError> {
        Self::create_claimed(OutputClaim::new(out, replace)?, points, dims, codec)
    }

    /// [`Self::create`] on an output claimed earlier. The partial
    /// directory is removed again when the writer is dropped unfinished
    /// (an error, an interruption).
    pub fn create_claimed(
        claim: OutputClaim,
        points: usize,
        dims: usize,
        codec: Codec,
    ) -> Result<Self, ZarrError> {
        let io = |path: &Path, error| ZarrError::Io {
            path: path.into(),
            error,
        };
        let out = claim.out.clone();
        let out = out.as_path();
        let partial = sibling(out, ".partial");
        // a stale one of an earlier killed run (we hold the lock)
        if std::fs::symlink_metadata(&partial).is_ok() {
            std::fs::remove_dir_all(&partial)
                .or_else(|_| std::fs::remove_file(&partial))
                .map_err(|e| io(&partial, e))?;
        }
        for d in ["", "data", "meta"] {
            let dir = partial.join(d);
            std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
            std::fs::write(dir.join(".zgroup"), "{\n    \"zarr_format\": 2\n}")
                .map_err(|e| io(&dir, e))?;
        }
        let store = Arc::new(FilesystemStore::new(&partial).map_err(|e| zerr("store", e))?);
        Ok(Self {
            points: Stream::new(&store, "/data/point_cloud", vec![points as u64, 6], codec)?,
            state: Stream::new(&store, "/data/state", vec![dims as u64], codec)?,
            action: Stream::new(&store, "/data/action", vec![dims as u64], codec)?,
            store,
            codec,
            out: out.into(),
            partial,
            finished: false,
            state_aliases: Vec::new(),
            claim,
            episode_ends: Vec::new(),
        })
    }

    /// Appends one episode: `frames` frames of point rows (N × 6 each,
    /// concatenated), state rows and action rows.
    pub fn push_episode(
        &mut self,
        frames: usize,
        points: &[f32],
        state: &[f32],
        action: &[f32],
    ) -> Result<(), ZarrError> {
        let (pp, sp) = (self.points.per_frame, self.state.per_frame);
        if points.len() != frames * pp || state.len() != frames * sp || action.len() != frames * sp
        {
            return Err(ZarrError::FrameSize {
                array: "episode",
                got: points.len() + state.len() + action.len(),
                expected: frames * (pp + 2 * sp),
            });
        }
        for t in 0..frames {
            let pushed = self
                .points
                .push(&points[t * pp..(t + 1) * pp])
                .and_then(|_| self.state.push(&state[t * sp..(t + 1) * sp]))
                .and_then(|_| self.action.push(&action[t * sp..(t + 1) * sp]));
            pushed.map_err(|e| located(&self.partial, e))?;
        }
        self.episode_ends.push(self.points.frames() as i64);
        Ok(())
    }

    /// Also writes `data/state` as `data/NAME` (a byte-for-byte copy, made
    /// before the dataset moves into place): DemoGen's training code reads
    /// the state as `agent_pos`, DP3 and iDP3 as `state`.
    pub fn alias_state(&mut self, name: &str) {
        self.state_aliases.push(name.to_string());
    }

    /// Episodes so far.
    pub fn episodes(&self) -> usize {
        self.episode_ends.len()
    }

    /// Frames so far.
    pub fn frames(&self) -> u64 {
        self.points.frames()
    }

    /// The directory being written (renamed to the output at the end).
    pub fn partial_path(&self) -> &Path {
        &self.partial
    }

    /// Writes the shapes, `meta/episode_ends` and the `extras` files
    /// (name, bytes: the report, the preview), then moves the dataset into
    /// place. An old dataset at `out` (allowed by the claim) is first
    /// renamed aside, then the new one renamed in, then the old one
    /// deleted: a run killed at any point leaves the old or the new
    /// dataset whole at `out` (and at worst a stale `OUT.old-*` beside it).
    pub fn finish(self, extras: &[(&str, Vec<u8>)]) -> Result<PathBuf, ZarrError> {
        let partial = self.partial.clone();
        self.finish_arrays(extras).map_err(|e| located(&partial, e))
    }

    fn finish_arrays(mut self, extras: &[(&str, Vec<u8>)]) -> Result<PathBuf, ZarrError> {
        self.points.finish()?;
        self.state.finish()?;
        self.action.finish()?;
        for alias in &self.state_aliases {
            let (from, to) = (
                self.partial.join("data/state"),
                self.partial.join("data").join(alias),
            );
            let copy = || -> std::io::Result<()> {
                std::fs::create_dir_all(&to)?;
                for entry in std::fs::read_dir(&from)? {
                    let entry = entry?;
                    std::fs::copy(entry.path(), to.join(entry.file_name()))?;
                }
                Ok(())
            };
            copy().map_err(|error| ZarrError::Io {
                path: to.clone(),
                error,
            })?;
        }
        let e = self.episode_ends.len().max(1) as u64;
        let meta = v2_meta(
            &[self.episode_ends.len() as u64],
            &[e],
            "<i8",
            serde_json::json!(0),
            self.codec,
        )?;
        let name = "/meta/episode_ends";
        let array = Array::new_with_metadata(self.store.clone(), name, ArrayMetadata::V2(meta))
            .map_err(|err| zerr(name, err))?;
        if !self.episode_ends.is_empty() {
            array
                .store_chunk(&[0], self.episode_ends.as_slice())
                .map_err(|err| zerr(name, err))?;
        }
        array.store_metadata().map_err(|err| zerr(name, err))?;
        super::digests::write(&self.partial)?;
        for (file, bytes) in extras {
            let path = self.partial.join(file);
            std::fs::write(&path, bytes).map_err(|error| ZarrError::Io { path, error })?;
        }
        let io = |path: &Path, error| ZarrError::Io {
            path: path.into(),
            error,
        };
        let old = sibling(&self.out, &format!(".old-{}", std::process::id()));
        let had_old = self.claim.replace && std::fs::symlink_metadata(&self.out).is_ok();
        if had_old {
            std::fs::rename(&self.out, &old).map_err(|e| io(&self.out, e))?;
        }
        if let Err(e) = std::fs::rename(&self.partial, &self.out) {
            if had_old {
                // put the old one back
                let _ = std::fs::rename(&old, &self.out);
            }
            return Err(io(&self.out, e));
        }
        self.finished = true;
        if had_old {
            std::fs::remove_dir_all(&old).map_err(|e| io(&old, e))?;
        }
        Ok(self.out.clone())
    }
}

/// `e` with an array-relative path (`/data/state`) made the dataset's own
/// (`OUT.zarr.partial/data/state`): a full disk or a lost mount names the
/// output, not only the array.
fn located(dir: &Path, e: ZarrError) -> ZarrError {
    match e {
        // the writer's Zarr errors name arrays and its own files, never a
        // file-system path (those are Io errors, which carry theirs)
        ZarrError::Zarr { path, what } => ZarrError::Zarr {
            path: format!("{}/{}", dir.display(), path.trim_start_matches('/')),
            what,
        },
        e => e,
    }
}

impl Drop for ZarrWriter {
    fn drop(&mut self) {
        if !self.finished
            && let Err(e) = std::fs::remove_dir_all(&self.partial)
            && e.kind() != std::io::ErrorKind::NotFound
        {
            tracing::warn!("could not remove {}: {e}", self.partial.display());
        }
    }
}

/// The Blosc-alone reference of a written dataset (the benchmark's
/// denominator): the time to compress its float arrays' chunks, exactly as
/// stored (100-frame chunks, edge chunks padded), with the same codec into
/// an in-memory store: no synthesis, no files.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct BloscReference {
    /// Uncompressed bytes encoded.
    pub bytes: u64,
    /// Compressed bytes produced.
    pub compressed_bytes: u64,
    /// Wall seconds of the encoding.
    pub seconds: f64,
}

/// Reads every chunk of `data/point_cloud`, `data/state` and `data/action`
/// of the dataset at `dataset` (untimed), then times their encoding into a
/// memory store with the writer's metadata.
pub fn blosc_reference(dataset: &Path) -> Result<BloscReference, ZarrError> {
    use zarrs::storage::store::MemoryStore;
    let disk = Arc::new(FilesystemStore::new(dataset).map_err(|e| zerr("store", e))?);
    let mut chunks: Vec<(String, ArrayMetadataV2, Vec<u64>, Vec<f32>)> = Vec::new();
    for name in ["/data/point_cloud", "/data/state", "/data/action"] {
        let array = Array::open(disk.clone(), name).map_err(|e| zerr(name, e))?;
        let shape = array.shape().to_vec();
        let inner: Vec<u64> = shape.iter().skip(1).copied().collect();
        let n = shape
            .first()
            .copied()
            .unwrap_or(0)
            .div_ceil(CHUNK_FRAMES as u64);
        // the dataset's own metadata: its codec, chunks and shape
        let meta = match array.metadata() {
            ArrayMetadata::V2(m) => m.clone(),
            _ => return Err(zerr(name, "not a zarr v2 array")),
        };
        for c in 0..n {
            let mut idx = vec![c];
            idx.extend(inner.iter().map(|_| 0u64));
            let data: Vec<f32> = array.retrieve_chunk(&idx).map_err(|e| zerr(name, e))?;
            chunks.push((name.to_string(), meta.clone(), idx, data));
        }
    }
    let memory = Arc::new(MemoryStore::new());
    let mut arrays = std::collections::BTreeMap::new();
    for (name, meta, _, _) in &chunks {
        if !arrays.contains_key(name) {
            let a = Array::new_with_metadata(memory.clone(), name, ArrayMetadata::V2(meta.clone()))
                .map_err(|e| zerr(name, e))?;
            arrays.insert(name.clone(), a);
        }
    }
    let bytes: u64 = chunks.iter().map(|c| c.3.len() as u64 * 4).sum();
    let t0 = std::time::Instant::now();
    for (name, _, idx, data) in &chunks {
        if let Some(a) = arrays.get(name) {
            a.store_chunk(idx, data.as_slice())
                .map_err(|e| zerr(name, e))?;
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    let mut compressed_bytes = 0u64;
    for (name, a) in &arrays {
        let _ = a;
        let prefix = zarrs::storage::StorePrefix::new(format!("{}/", name.trim_start_matches('/')))
            .map_err(|e| zerr(name, e))?;
        use zarrs::storage::ListableStorageTraits;
        for key in memory.list_prefix(&prefix).map_err(|e| zerr(name, e))? {
            if let Some(size) =
                zarrs::storage::ReadableStorageTraits::size_key(memory.as_ref(), &key)
                    .map_err(|e| zerr(name, e))?
            {
                compressed_bytes += size;
            }
        }
    }
    Ok(BloscReference {
        bytes,
        compressed_bytes,
        seconds,
    })
}

/// What a training script needs to know of a written dataset: its shapes,
/// episodes and the per-column range of the state and action rows (the
/// limits normalizer's input).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DatasetSummary {
    /// Frames (rows of every array).
    pub frames: u64,
    /// Episodes (`meta/episode_ends`).
    pub episodes: usize,
    /// `data/point_cloud` per frame: points × 6 (x, y, z, r, g, b).
    pub point_cloud: [u64; 2],
    /// State and action columns.
    pub dims: u64,
    /// Per state column `[min, max]`.
    pub state_range: Vec<[f32; 2]>,
    /// Per action column `[min, max]`.
    pub action_range: Vec<[f32; 2]>,
    /// The files checked against the dataset's `digests.json`, or that it
    /// has none (see [`super::digests`]).
    pub integrity: super::digests::Integrity,
}

/// The arrays of an iDP3 dataset (DemoGen names the state `agent_pos`).
const DATASET_ARRAYS: [&str; 5] = [
    "data/state",
    "data/agent_pos",
    "data/action",
    "data/point_cloud",
    "meta/episode_ends",
];

/// Refuses zarr metadata (`.zgroup`, `.zattrs`, `.zarray` of the root, the
/// `data` and `meta` groups and `arrays`) that is not a regular file of at
/// most [`crate::fsutil::MAX_TEXT_BYTES`], before the zarr reader opens it:
/// a FIFO would block it, a device such as `/dev/zero` never ends.
fn guard_metadata(dir: &Path, arrays: &[&str]) -> Result<(), ZarrError> {
    let groups = ["", "data", "meta"];
    let files = groups
        .iter()
        .flat_map(|g| [".zgroup", ".zattrs"].map(|f| Path::new(g).join(f)))
        .chain(arrays.iter().flat_map(|a| {
            let a = a.trim_start_matches('/');
            [".zarray", ".zattrs"].map(|f| Path::new(a).join(f))
        }));
    for rel in files {
        let p = dir.join(&rel);
        if std::fs::symlink_metadata(&p).is_err() {
            continue; // absent: the zarr reader says what is missing
        }
        crate::fsutil::open_regular(&p, crate::fsutil::MAX_TEXT_BYTES).map_err(|e| {
            ZarrError::Zarr {
                path: p.display().to_string(),
                what: e.to_string(),
            }
        })?;
    }
    Ok(())
}

/// Refuses an array of `frames` frames in chunks of `chunk` frames where a
/// chunk file is missing (zarr would read it as zeros), naming the first:
/// the check stops there, so a shape that claims 10^15 frames over one
/// chunk on disk is refused at once instead of read as fill values.
fn chunks_present(
    dir: &Path,
    name: &str,
    inner: &str,
    frames: u64,
    chunk: u64,
) -> Result<(), ZarrError> {
    let name = name.trim_start_matches('/');
    for c in 0..frames.div_ceil(chunk.max(1)) {
        let file = dir.join(name).join(format!("{c}{inner}"));
        if !std::fs::metadata(&file).is_ok_and(|m| m.is_file()) {
            return Err(ZarrError::Zarr {
                path: format!("{}/{name}", dir.display()),
                what: format!(
                    "chunk {c}{inner} (frames {}..) is missing: {frames} frames declared",
                    c * chunk
                ),
            });
        }
    }
    Ok(())
}

/// Refuses a `dir` that is no dataset before the zarr reader says "array
/// metadata is missing": a path that does not exist, a file, a directory
/// without `data/`.
fn guard_dir(dir: &Path) -> Result<(), ZarrError> {
    let what = match std::fs::metadata(dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => "no such file or directory",
        Err(_) => return Ok(()), // the reader says what
        Ok(m) if !m.is_dir() => "is a file, not a zarr directory",
        Ok(_) if !dir.join("data").is_dir() => {
            "holds no data/ group: not an iDP3 / DP3 zarr (data/point_cloud, data/state, data/action, meta/episode_ends)"
        }
        Ok(_) => return Ok(()),
    };
    Err(ZarrError::Zarr {
        path: dir.display().to_string(),
        what: what.into(),
    })
}

/// Frames per chunk of `array` as it declares them (r2rgen: 100, like DP3 and DemoGen).
fn chunk_frames<S: ?Sized>(array: &Array<S>) -> u64 {
    array
        .chunk_shape(&vec![0; array.dimensionality()])
        .ok()
        .and_then(|c| c.first().map(|n| n.get()))
        .unwrap_or(CHUNK_FRAMES as u64)
}

/// Checks the files of the iDP3 zarr at `dataset` against its
/// `digests.json` ([`super::digests::verify`]; every chunk is read once),
/// then reads the shapes, the episode ends and the state/action columns
/// (the point clouds are not decoded, only checked present).
pub fn summarize(dataset: &Path) -> Result<DatasetSummary, ZarrError> {
    guard_dir(dataset)?;
    guard_metadata(dataset, &DATASET_ARRAYS)?;
    let integrity = super::digests::verify(dataset)?;
    let disk = Arc::new(FilesystemStore::new(dataset).map_err(|e| zerr("store", e))?);
    let cols = |name: &str| -> Result<(Vec<u64>, Vec<[f32; 2]>), ZarrError> {
        let array = Array::open(disk.clone(), name).map_err(|e| zerr(name, e))?;
        let shape = array.shape().to_vec();
        if shape.len() != 2 {
            return Err(zerr(name, format!("shape {shape:?}, expected (T, D)")));
        }
        let frames = shape[0];
        if chunk_frames(&array) != CHUNK_FRAMES as u64 {
            return Err(zerr(
                name,
                format!(
                    "chunks of {} frames, expected {CHUNK_FRAMES} (the iDP3 replay buffer's)",
                    chunk_frames(&array)
                ),
            ));
        }
        chunks_present(dataset, name, ".0", frames, CHUNK_FRAMES as u64)?;
        let d = shape[1] as usize;
        let mut range = vec![[f32::INFINITY, f32::NEG_INFINITY]; d];
        for c in 0..frames.div_ceil(CHUNK_FRAMES as u64) {
            let data: Vec<f32> = array.retrieve_chunk(&[c, 0]).map_err(|e| zerr(name, e))?;
            // the last chunk is padded past the frame count
            let rows = (frames - c * CHUNK_FRAMES as u64).min(CHUNK_FRAMES as u64) as usize;
            for row in data.chunks(d.max(1)).take(rows) {
                for (r, v) in range.iter_mut().zip(row) {
                    r[0] = r[0].min(*v);
                    r[1] = r[1].max(*v);
                }
            }
        }
        Ok((shape, range))
    };
    // DemoGen writes the state as `data/agent_pos`
    let state_name =
        if dataset.join("data/state").is_dir() || !dataset.join("data/agent_pos").is_dir() {
            "/data/state"
        } else {
            "/data/agent_pos"
        };
    let (state_shape, state_range) = cols(state_name)?;
    let (action_shape, action_range) = cols("/data/action")?;
    let cloud =
        Array::open(disk.clone(), "/data/point_cloud").map_err(|e| zerr("/data/point_cloud", e))?;
    let points = cloud.shape().to_vec();
    if points.len() != 3 {
        return Err(zerr(
            "/data/point_cloud",
            format!("shape {points:?}, expected (T, N, 6)"),
        ));
    }
    // a missing point-cloud chunk reads as zeros: an empty cloud
    chunks_present(
        dataset,
        "data/point_cloud",
        ".0.0",
        points[0],
        chunk_frames(&cloud),
    )?;
    let ends = Array::open(disk.clone(), "/meta/episode_ends")
        .map_err(|e| zerr("/meta/episode_ends", e))?
        .shape()
        .to_vec();
    if ends.first().copied().unwrap_or(0) > state_shape[0] {
        return Err(zerr(
            "/meta/episode_ends",
            format!(
                "{} episodes over {} frames",
                ends.first().copied().unwrap_or(0),
                state_shape[0]
            ),
        ));
    }
    if state_shape != action_shape || points.first() != state_shape.first() {
        return Err(ZarrError::Zarr {
            path: "/data".into(),
            what: format!(
                "arrays disagree on the frame count: point_cloud {points:?}, state {state_shape:?}, action {action_shape:?}"
            ),
        });
    }
    Ok(DatasetSummary {
        frames: state_shape.first().copied().unwrap_or(0),
        episodes: ends.first().copied().unwrap_or(0) as usize,
        point_cloud: [
            points.get(1).copied().unwrap_or(0),
            points.get(2).copied().unwrap_or(0),
        ],
        dims: state_shape.get(1).copied().unwrap_or(0),
        state_range,
        action_range,
        integrity,
    })
}

/// One episode's rows read back from a dataset (see [`DatasetReader`]).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRows {
    /// Frames of the episode.
    pub frames: usize,
    /// `frames × N × 6` point rows (x, y, z metres in the camera frame, r, g, b 0-255).
    pub points: Vec<f32>,
    /// `frames × D` state rows.
    pub state: Vec<f32>,
    /// `frames × D` action rows.
    pub action: Vec<f32>,
}

/// An iDP3 zarr opened for reading episode by episode, its shapes and
/// episode ends checked against each other.
pub struct DatasetReader {
    dir: PathBuf,
    points: Array<FilesystemStore>,
    state: Array<FilesystemStore>,
    action: Array<FilesystemStore>,
    /// `data/state`, or `data/agent_pos` (DemoGen's name for it).
    state_name: &'static str,
    /// `meta/episode_ends`: the exclusive end frame of each episode.
    pub episode_ends: Vec<i64>,
    /// Points per frame (`N` of `data/point_cloud`).
    pub points_per_frame: u64,
    /// State/action columns (`D`).
    pub dims: u64,
    /// Frames (`T`).
    pub frames: u64,
    /// The dataset's files checked against its `digests.json` at
    /// [`Self::open`], or that it has none.
    pub integrity: super::digests::Integrity,
}

impl std::fmt::Debug for DatasetReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetReader")
            .field("dir", &self.dir)
            .field("frames", &self.frames)
            .field("episodes", &self.episode_ends.len())
            .finish_non_exhaustive()
    }
}

impl DatasetReader {
    /// Opens the dataset at `dir`: `data/point_cloud` (T, N, 6),
    /// `data/state` (or DemoGen's `data/agent_pos`) and `data/action` (T, D), `meta/episode_ends` (E,)
    /// strictly increasing from above 0 to T, and every file checked
    /// against the dataset's `digests.json` where it has one
    /// ([`super::digests::verify`]). Errors name the array or the file.
    pub fn open(dir: &Path) -> Result<Self, ZarrError> {
        let err = |name: &str, what: String| ZarrError::Zarr {
            path: format!("{}/{}", dir.display(), name.trim_start_matches('/')),
            what,
        };
        guard_dir(dir)?;
        guard_metadata(dir, &DATASET_ARRAYS)?;
        let integrity = super::digests::verify(dir)?;
        let disk = Arc::new(FilesystemStore::new(dir).map_err(|e| err("", e.to_string()))?);
        let open =
            |name: &str| Array::open(disk.clone(), name).map_err(|e| err(name, e.to_string()));
        // DemoGen writes the state as `data/agent_pos`
        let state_name = if dir.join("data/state").is_dir() || !dir.join("data/agent_pos").is_dir()
        {
            "data/state"
        } else {
            "data/agent_pos"
        };
        let (points, state, action, ends) = (
            open("/data/point_cloud")?,
            open(&format!("/{state_name}"))?,
            open("/data/action")?,
            open("/meta/episode_ends")?,
        );
        let (ps, ss, as_) = (
            points.shape().to_vec(),
            state.shape().to_vec(),
            action.shape().to_vec(),
        );
        if ps.len() != 3 || ps[2] != 6 {
            return Err(err(
                "/data/point_cloud",
                format!("shape {ps:?}, expected (T, N, 6)"),
            ));
        }
        if ss.len() != 2 || as_ != ss || ss[0] != ps[0] {
            return Err(err(
                "/data",
                format!("shapes disagree: point_cloud {ps:?}, state {ss:?}, action {as_:?}"),
            ));
        }
        // zarr reads a missing chunk as the fill value (zeros): a part
        // copied incompletely must fail here, not merge as empty clouds;
        // checked before anything is read, so a shape that lies is refused
        // at its first missing chunk
        for (name, inner, array) in [
            ("data/point_cloud", ".0.0", &points),
            (state_name, ".0", &state),
            ("data/action", ".0", &action),
        ] {
            chunks_present(dir, name, inner, ps[0], chunk_frames(array))?;
        }
        let e = ends.shape().first().copied().unwrap_or(0);
        if e > ps[0] {
            return Err(err(
                "/meta/episode_ends",
                format!("{e} episodes over {} frames", ps[0]),
            ));
        }
        chunks_present(dir, "meta/episode_ends", "", e, chunk_frames(&ends))?;
        let episode_ends: Vec<i64> = if e == 0 {
            Vec::new()
        } else {
            ends.retrieve_array_subset::<Vec<i64>>(&zarrs::array::ArraySubset::new_with_shape(
                vec![e],
            ))
            .map_err(|x| err("/meta/episode_ends", x.to_string()))?
        };
        let mut prev = 0i64;
        for (k, end) in episode_ends.iter().enumerate() {
            if *end <= prev {
                return Err(err(
                    "/meta/episode_ends",
                    format!("episode {k} ends at frame {end}, not after {prev}"),
                ));
            }
            prev = *end;
        }
        if prev as u64 != ps[0] {
            return Err(err(
                "/meta/episode_ends",
                format!(
                    "the last episode ends at frame {prev}, the arrays have {} frames",
                    ps[0]
                ),
            ));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            points,
            state,
            action,
            state_name,
            episode_ends,
            points_per_frame: ps[1],
            dims: ss[1],
            frames: ps[0],
            integrity,
        })
    }

    /// The rows of episode `e` (`0..episode_ends.len()`).
    pub fn episode(&self, e: usize) -> Result<EpisodeRows, ZarrError> {
        let err = |name: &str, what: String| ZarrError::Zarr {
            path: format!("{}/{}", self.dir.display(), name),
            what,
        };
        let end = *self
            .episode_ends
            .get(e)
            .ok_or_else(|| err("meta/episode_ends", format!("no episode {e}")))?
            as u64;
        let start = if e == 0 {
            0
        } else {
            self.episode_ends[e - 1] as u64
        };
        let (n, d) = (self.points_per_frame, self.dims);
        let points = self
            .points
            .retrieve_array_subset::<Vec<f32>>(&vec![start..end, 0..n, 0..6])
            .map_err(|x| err("data/point_cloud", format!("episode {e}: {x}")))?;
        let state = self
            .state
            .retrieve_array_subset::<Vec<f32>>(&vec![start..end, 0..d])
            .map_err(|x| err(self.state_name, format!("episode {e}: {x}")))?;
        let action = self
            .action
            .retrieve_array_subset::<Vec<f32>>(&vec![start..end, 0..d])
            .map_err(|x| err("data/action", format!("episode {e}: {x}")))?;
        Ok(EpisodeRows {
            frames: (end - start) as usize,
            points,
            state,
            action,
        })
    }
}
