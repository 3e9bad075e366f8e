//! Small filesystem helpers shared by every writer.

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically: into a temporary file beside it,
/// flushed and synced, then renamed over `path`. A crash leaves either the
/// old file or the new one, never half of one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp.{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Largest file a reader loads whole: 4 GiB.
pub const MAX_FILE_BYTES: u64 = 4 << 30;

/// Opens `path` (symlinks followed) after checking that it is a regular
/// file of at most `max` bytes: a FIFO would block the open, a device such
/// as `/dev/zero` never ends. Returns the file and its length.
pub fn open_regular(path: &Path, max: u64) -> std::io::Result<(std::fs::File, u64)> {
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a regular file (a directory, FIFO, socket or device): refused",
        ));
    }
    if meta.len() > max {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!(
                "{} bytes, more than the {max} this file may have",
                meta.len()
            ),
        ));
    }
    Ok((std::fs::File::open(path)?, meta.len()))
}

/// Reads a whole regular file of at most `max` bytes (see [`open_regular`]).
pub fn read_regular(path: &Path, max: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let (f, len) = open_regular(path, max)?;
    let mut out = Vec::with_capacity(len as usize);
    // the length may have grown since: never read past `max`
    f.take(max).read_to_end(&mut out)?;
    Ok(out)
}

/// Largest text file (a config, task, site, rig, URDF, profile, JSON
/// metadata) a reader loads: 64 MiB, far above any real one.
pub const MAX_TEXT_BYTES: u64 = 64 << 20;

/// Largest ONNX graph a policy loads: 2 GiB, protobuf's own message limit.
pub const MAX_MODEL_BYTES: u64 = 2 << 30;

/// A text file read as every r2rgen reader reads one: a regular file
/// (symlinks followed) of at most [`MAX_TEXT_BYTES`], UTF-8. A FIFO, a
/// device such as `/dev/zero` or a directory is refused before it is
/// opened, so nothing blocks or grows without bound.
pub fn read_text(path: &Path) -> std::io::Result<String> {
    read_regular_to_string(path, MAX_TEXT_BYTES)
}

/// [`read_regular`] as UTF-8 text.
pub fn read_regular_to_string(path: &Path, max: u64) -> std::io::Result<String> {
    String::from_utf8(read_regular(path, max)?)
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidData, "not UTF-8 text"))
}

/// True when `rel`, a path read from a file, names something inside the
/// directory it is relative to: not absolute, no `..`, not empty.
pub fn stays_inside(rel: &str) -> bool {
    let p = Path::new(rel);
    !rel.is_empty()
        && p.components().all(|c| {
            matches!(
                c,
                std::path::Component::Normal(_) | std::path::Component::CurDir
            )
        })
        && p.components()
            .any(|c| matches!(c, std::path::Component::Normal(_)))
}
