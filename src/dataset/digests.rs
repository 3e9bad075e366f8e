//! Per-file checksums of a dataset's arrays (`digests.json`).
//!
//! Blosc (v1, as numcodecs writes it for iDP3 and DP3) carries no checksum:
//! a flipped byte in a chunk usually still decompresses, into a wrong value.
//! So every dataset r2rgen writes carries, beside its arrays, the CRC-32
//! (IEEE, as `crc32fast` computes it) of every file under `data/` and
//! `meta/` and of the root `.zgroup`, exactly as stored:
//!
//! ```json
//! {"format": "r2rgen-digests", "algorithm": "crc32",
//!  "files": {"data/action/.zarray": "1c291ca3", "data/action/0.0": "…", …}}
//! ```
//!
//! Keys are paths relative to the dataset with `/`, sorted, so the file is
//! as deterministic as the arrays. `report.json` and the preview are not
//! covered (a merge rewrites the report's path and timings). Readers of the
//! zarr (Python zarr, iDP3) ignore the file. [`verify`] checks it:
//! `inspect`, `dataset merge` and every reader of a dataset call it; a
//! dataset without the file (another program's, or one written before
//! r2rgen 0.1 wrote digests) is read as [`Integrity::Unverified`].

use std::collections::BTreeMap;
use std::path::Path;

use super::ZarrError;

/// The file name of the checksums, in the dataset's root.
pub const DIGESTS_FILE: &str = "digests.json";

/// The value of `format` in [`DIGESTS_FILE`].
pub const DIGESTS_FORMAT: &str = "r2rgen-digests";

/// The largest [`DIGESTS_FILE`] read: about 40 bytes a chunk, so 2 million chunks.
const MAX_DIGESTS_BYTES: u64 = 64 << 20;

/// What [`verify`] could say of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Integrity {
    /// Every file [`DIGESTS_FILE`] lists was read and matched.
    Verified {
        /// Files checked.
        files: usize,
        /// Bytes read.
        bytes: u64,
    },
    /// The dataset has no [`DIGESTS_FILE`] (not written by r2rgen): its
    /// chunks decode, but a corrupted value that stays in range cannot be
    /// told from a true one.
    Unverified,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct DigestsFile {
    format: String,
    algorithm: String,
    files: BTreeMap<String, String>,
}

fn damaged(dir: &Path, rel: &str, what: String) -> ZarrError {
    ZarrError::Damaged {
        path: if rel.is_empty() {
            dir.to_path_buf()
        } else {
            dir.join(rel)
        },
        what,
    }
}

/// CRC-32 of a file, read in 1 MiB pieces.
fn crc_of(path: &Path) -> std::io::Result<(u32, u64)> {
    use std::io::Read;
    let (mut f, _) = crate::fsutil::open_regular(path, u64::MAX)?;
    let mut h = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok((h.finalize(), bytes))
}

/// The relative paths (with `/`) of the regular files under `dir/rel`, recursively.
fn files_under(dir: &Path, rel: &str, out: &mut Vec<String>) -> std::io::Result<()> {
    let here = dir.join(rel);
    for entry in std::fs::read_dir(&here)? {
        let entry = entry?;
        let Some(name) = entry.file_name().to_str().map(str::to_owned) else {
            continue;
        };
        let child = format!("{rel}/{name}");
        let kind = entry.file_type()?;
        if kind.is_dir() {
            files_under(dir, &child, out)?;
        } else if kind.is_file() {
            out.push(child);
        }
    }
    Ok(())
}

/// Writes [`DIGESTS_FILE`] into the dataset directory `dir` (the writer's
/// partial directory, after its arrays and metadata are complete).
pub fn write(dir: &Path) -> Result<(), ZarrError> {
    let io = |path: &Path, error| ZarrError::Io {
        path: path.to_path_buf(),
        error,
    };
    let mut rels = vec![".zgroup".to_string()];
    for group in ["data", "meta"] {
        files_under(dir, group, &mut rels).map_err(|e| io(&dir.join(group), e))?;
    }
    let mut files = BTreeMap::new();
    for rel in rels {
        let path = dir.join(&rel);
        let (crc, _) = crc_of(&path).map_err(|e| io(&path, e))?;
        files.insert(rel, format!("{crc:08x}"));
    }
    let doc = DigestsFile {
        format: DIGESTS_FORMAT.into(),
        algorithm: "crc32".into(),
        files,
    };
    let mut text = serde_json::to_string_pretty(&doc).map_err(|e| ZarrError::Zarr {
        path: DIGESTS_FILE.into(),
        what: e.to_string(),
    })?;
    text.push('\n');
    let path = dir.join(DIGESTS_FILE);
    std::fs::write(&path, text).map_err(|e| io(&path, e))
}

/// Checks the dataset at `dir` against its [`DIGESTS_FILE`]: every listed
/// file present and of the recorded CRC-32, and every chunk file of the
/// dataset's arrays listed. Errors ([`ZarrError::Damaged`]) name the file.
pub fn verify(dir: &Path) -> Result<Integrity, ZarrError> {
    let path = dir.join(DIGESTS_FILE);
    if std::fs::symlink_metadata(&path).is_err() {
        return Ok(Integrity::Unverified);
    }
    let text = crate::fsutil::read_regular_to_string(&path, MAX_DIGESTS_BYTES)
        .map_err(|e| damaged(dir, DIGESTS_FILE, e.to_string()))?;
    let doc: DigestsFile = serde_json::from_str(&text)
        .map_err(|e| damaged(dir, DIGESTS_FILE, format!("not a digests file: {e}")))?;
    if doc.format != DIGESTS_FORMAT || doc.algorithm != "crc32" {
        return Err(damaged(
            dir,
            DIGESTS_FILE,
            format!(
                "format {:?}, algorithm {:?}: expected {DIGESTS_FORMAT:?}, \"crc32\"",
                doc.format, doc.algorithm
            ),
        ));
    }
    let mut bytes = 0u64;
    for (rel, want) in &doc.files {
        if !crate::fsutil::stays_inside(rel) {
            return Err(damaged(
                dir,
                DIGESTS_FILE,
                format!("lists {rel:?}, a path outside the dataset"),
            ));
        }
        let file = dir.join(rel);
        let (crc, n) = crc_of(&file).map_err(|e| {
            damaged(
                dir,
                rel,
                if e.kind() == std::io::ErrorKind::NotFound {
                    "is missing (digests.json lists it): the dataset was copied incompletely or a file was deleted".into()
                } else {
                    e.to_string()
                },
            )
        })?;
        if format!("{crc:08x}") != want.to_ascii_lowercase() {
            return Err(damaged(
                dir,
                rel,
                format!(
                    "CRC-32 {crc:08x}, digests.json recorded {want}: the file changed after r2rgen wrote it (a damaged copy or disk); regenerate or copy it again"
                ),
            ));
        }
        bytes += n;
    }
    // a chunk that appeared after writing (a file of another dataset copied in)
    let mut rels = Vec::new();
    for group in ["data", "meta"] {
        if dir.join(group).is_dir() {
            files_under(dir, group, &mut rels).map_err(|e| damaged(dir, group, e.to_string()))?;
        }
    }
    if let Some(extra) = rels.iter().find(|r| !doc.files.contains_key(*r)) {
        return Err(damaged(
            dir,
            extra,
            "is not listed in digests.json: a file added after r2rgen wrote the dataset".into(),
        ));
    }
    Ok(Integrity::Verified {
        files: doc.files.len(),
        bytes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dataset() -> tempfile::TempDir {
        let d = tempfile::tempdir().unwrap();
        for (rel, bytes) in [
            (".zgroup", &b"{}"[..]),
            ("data/state/.zarray", b"{\"a\": 1}"),
            ("data/state/0.0", b"\x01\x02\x03\x04"),
            ("meta/episode_ends/0", b"\x05"),
        ] {
            let p = d.path().join(rel);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, bytes).unwrap();
        }
        write(d.path()).unwrap();
        d
    }

    #[test]
    fn a_written_dataset_verifies_and_every_kind_of_damage_is_named() {
        let d = dataset();
        assert_eq!(
            verify(d.path()).unwrap(),
            Integrity::Verified {
                files: 4,
                bytes: 15
            }
        );
        // a flipped bit
        std::fs::write(d.path().join("data/state/0.0"), b"\x01\x02\x03\x05").unwrap();
        let e = verify(d.path()).unwrap_err().to_string();
        assert!(e.contains("data/state/0.0") && e.contains("CRC-32"), "{e}");
        assert!(
            e.contains(&format!("{:08x}", crc32fast::hash(b"\x01\x02\x03\x04"))),
            "{e}"
        );
        std::fs::write(d.path().join("data/state/0.0"), b"\x01\x02\x03\x04").unwrap();
        // a deleted chunk
        std::fs::remove_file(d.path().join("meta/episode_ends/0")).unwrap();
        let e = verify(d.path()).unwrap_err().to_string();
        assert!(
            e.contains("meta/episode_ends/0") && e.contains("missing"),
            "{e}"
        );
        std::fs::write(d.path().join("meta/episode_ends/0"), b"\x05").unwrap();
        assert!(matches!(verify(d.path()), Ok(Integrity::Verified { .. })));
        // a chunk added
        std::fs::write(d.path().join("data/state/1.0"), b"x").unwrap();
        let e = verify(d.path()).unwrap_err().to_string();
        assert!(
            e.contains("data/state/1.0") && e.contains("not listed"),
            "{e}"
        );
        std::fs::remove_file(d.path().join("data/state/1.0")).unwrap();
        // a digests file that is not one
        std::fs::write(d.path().join(DIGESTS_FILE), b"{").unwrap();
        let e = verify(d.path()).unwrap_err().to_string();
        assert!(e.contains(DIGESTS_FILE), "{e}");
        // without one: unverified, not refused
        std::fs::remove_file(d.path().join(DIGESTS_FILE)).unwrap();
        assert_eq!(verify(d.path()).unwrap(), Integrity::Unverified);
    }

    #[test]
    fn the_digests_file_is_sorted_and_covers_the_arrays_only() {
        let d = dataset();
        std::fs::write(d.path().join("report.json"), b"{}").unwrap();
        let text = std::fs::read_to_string(d.path().join(DIGESTS_FILE)).unwrap();
        let doc: DigestsFile = serde_json::from_str(&text).unwrap();
        let keys: Vec<&str> = doc.files.keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                ".zgroup",
                "data/state/.zarray",
                "data/state/0.0",
                "meta/episode_ends/0"
            ]
        );
        assert_eq!(
            doc.files["data/state/0.0"],
            format!("{:08x}", crc32fast::hash(b"\x01\x02\x03\x04"))
        );
        // report.json beside it changes nothing
        assert!(matches!(
            verify(d.path()),
            Ok(Integrity::Verified { files: 4, .. })
        ));
    }
}
