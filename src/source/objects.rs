//! Objects from the usual tools into a bundle (`r2rgen import object`):
//! per-frame poses from a FoundationPose output directory, a template from
//! a mesh (OBJ, PLY, STL) sampled at the density generation needs or from a
//! completed cloud, and a first-frame mask from a SAM-style PNG.
//!
//! What is written is the bundle's own layout (docs/formats.md, "Source
//! bundle"): `objects/ID.ply`, `masks/ID.png`, `poses/ID/%06d.txt`. Every
//! file goes through a staging directory inside the bundle and is renamed
//! into place only when all three are written.

use std::path::Path;

use nalgebra::Isometry3;
use rand::SeedableRng;

use super::SourceError;
use super::bundle::read_pose_file;
use super::image::{PngKind, encode_png};
use super::setup::rows_from_iso;
use crate::geom::{PlyFormat, PointCloud, read_ply_mesh, write_ply};
use crate::robot::TriMesh;

/// The largest object a template may describe (metres, longest bounding-box
/// edge): a mesh in millimetres read as metres is 1000× too large and lands here.
pub const MAX_TEMPLATE_EXTENT_M: f64 = 1.5;

/// The smallest (metres): a mesh in metres scaled by 0.001 lands here.
pub const MIN_TEMPLATE_EXTENT_M: f64 = 0.005;

/// A FoundationPose `cam_from_obj` translation farther than this (metres)
/// is not a tabletop object seen by the camera: wrong units, or not metres.
pub const MAX_POSE_DISTANCE_M: f64 = 10.0;

/// What importing one object found, for the report.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ObjectReport {
    /// Object id.
    pub id: u32,
    /// Template points written.
    pub template_points: usize,
    /// `mesh` (sampled, with its area in m²) or `cloud`.
    pub template_from: String,
    /// Longest bounding-box edge of the template (metres, object frame).
    pub extent_m: f64,
    /// Mask pixels set.
    pub mask_pixels: usize,
    /// Pose files read: the first and last file names (frames 0 and N-1).
    pub poses: (String, String),
}

/// Error for `path`'s `field`.
fn err(path: &Path, field: &str, frame: Option<usize>, what: impl Into<String>) -> SourceError {
    SourceError::Field {
        path: path.into(),
        field: field.into(),
        frame,
        what: what.into(),
    }
}

/// The template cloud (object frame, metres) of the file at `path`,
/// scaled by `scale` (0.001 for a file in millimetres), and a phrase saying
/// where it came from. A mesh (`.obj`, `.stl`, or a `.ply` with faces) is
/// sampled uniformly by area at `density_per_m2` points per m² (generation's
/// default: [`crate::sim::record::TEMPLATE_DENSITY`]) with `seed`; a `.ply` without
/// faces is a completed cloud, taken as it is. Refused: no points, NaN or
/// infinite coordinates, and a longest edge outside
/// [`MIN_TEMPLATE_EXTENT_M`]..[`MAX_TEMPLATE_EXTENT_M`] (naming the
/// `--scale` that would fit).
pub fn template(
    path: &Path,
    scale: f64,
    density_per_m2: f64,
    seed: u64,
) -> Result<(PointCloud, String), SourceError> {
    if !(scale.is_finite() && scale > 0.0) {
        return Err(err(
            path,
            "scale",
            None,
            format!("{scale} is not a positive number"),
        ));
    }
    if !(density_per_m2.is_finite() && density_per_m2 > 0.0) {
        return Err(err(
            path,
            "density",
            None,
            format!("{density_per_m2} points per m² is not a positive number"),
        ));
    }
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    let mesh = match ext.as_str() {
        "obj" | "stl" => {
            Some(TriMesh::load(path, [scale; 3]).map_err(|w| err(path, "mesh", None, w))?)
        }
        "ply" => {
            let (v, tris) =
                read_ply_mesh(path).map_err(|e| err(path, "mesh", None, e.to_string()))?;
            if tris.is_empty() {
                None
            } else {
                Some(TriMesh {
                    vertices: v.xyz.iter().map(|p| *p * scale as f32).collect(),
                    triangles: tris,
                })
            }
        }
        _ => {
            return Err(err(
                path,
                "template",
                None,
                "not a mesh or cloud r2rgen reads: .obj, .stl, or .ply (a mesh when it has faces, else a cloud)",
            ));
        }
    };
    let (cloud, from) = match mesh {
        Some(m) => {
            if m.vertices.iter().any(|p| !p.is_finite()) {
                return Err(err(
                    path,
                    "mesh",
                    None,
                    "vertices with NaN or infinite coordinates",
                ));
            }
            // the extent first: a mesh in millimetres read as metres would ask
            // for billions of samples
            let extent = extent_m(&PointCloud::from_xyz(m.vertices.clone()));
            check_extent(path, extent, scale)?;
            let area = m.area();
            if area * density_per_m2 > MAX_TEMPLATE_POINTS as f64 {
                return Err(err(
                    path,
                    "density",
                    None,
                    format!(
                        "{area:.4} m² at {density_per_m2} points per m² is {:.0} points; at most {MAX_TEMPLATE_POINTS}",
                        area * density_per_m2
                    ),
                ));
            }
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut pts = Vec::new();
            crate::robot::sample_surface(&m, density_per_m2, &mut rng, &mut pts);
            (
                PointCloud::from_xyz(pts),
                format!("mesh ({area:.4} m², {density_per_m2} points/m²)"),
            )
        }
        None => {
            let mut c =
                crate::geom::read_ply(path).map_err(|e| err(path, "cloud", None, e.to_string()))?;
            for p in &mut c.xyz {
                *p *= scale as f32;
            }
            if c.xyz.iter().all(|p| p.is_finite()) {
                check_extent(path, extent_m(&c), scale)?;
            }
            (c, "cloud".to_string())
        }
    };
    let bad = cloud.xyz.iter().filter(|p| !p.is_finite()).count();
    if cloud.is_empty() || bad > 0 {
        return Err(err(
            path,
            "template",
            None,
            format!("{} points, {bad} of them NaN or infinite", cloud.len()),
        ));
    }
    Ok((cloud, from))
}

/// The most points a template may have (a sampled mesh, a cloud).
pub const MAX_TEMPLATE_POINTS: usize = 5_000_000;

/// Refuses a template `extent` metres across (at `scale`) outside
/// [`MIN_TEMPLATE_EXTENT_M`]..[`MAX_TEMPLATE_EXTENT_M`], naming the scale that fits.
fn check_extent(path: &Path, extent: f64, scale: f64) -> Result<(), SourceError> {
    if (MIN_TEMPLATE_EXTENT_M..=MAX_TEMPLATE_EXTENT_M).contains(&extent) {
        return Ok(());
    }
    let hint = if extent > MAX_TEMPLATE_EXTENT_M {
        format!(" (in millimetres? --scale {})", scale * 0.001)
    } else {
        format!(" (in metres scaled down? --scale {})", scale * 1000.0)
    };
    Err(err(
        path,
        "template",
        None,
        format!(
            "the template is {extent:.4} m across at --scale {scale}; an object is {MIN_TEMPLATE_EXTENT_M}..{MAX_TEMPLATE_EXTENT_M} m{hint}"
        ),
    ))
}

/// Longest bounding-box edge of `cloud` (metres).
fn extent_m(cloud: &PointCloud) -> f64 {
    cloud
        .bounds()
        .map_or(0.0, |(lo, hi)| (hi - lo).max_element() as f64)
}

/// `cam_from_obj` per frame, and the first and last pose file names.
pub type PoseTrack = (Vec<Isometry3<f64>>, (String, String));

/// The poses of a FoundationPose output directory (`ob_in_cam/`: one
/// `NAME.txt` per frame holding the 4x4 `cam_from_obj`, metres), one per
/// frame of a recording of `frames` frames, and the first and last file
/// names. Files are ordered by their name's number when every name is a
/// number (FoundationPose names them after the input images: `000000`,
/// or a timestamp), else by name; there must be exactly `frames` of them.
/// Each must be rigid and nearer than [`MAX_POSE_DISTANCE_M`].
pub fn read_pose_dir(dir: &Path, frames: usize) -> Result<PoseTrack, SourceError> {
    let rd = std::fs::read_dir(dir).map_err(|e| SourceError::Io {
        path: dir.into(),
        error: e,
    })?;
    let mut names = Vec::new();
    for e in rd {
        let e = e.map_err(|e| SourceError::Io {
            path: dir.into(),
            error: e,
        })?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(stem) = name.strip_suffix(".txt")
            && !name.starts_with('.')
        {
            names.push(stem.to_string());
        }
    }
    let numeric: Option<Vec<u128>> = names.iter().map(|n| n.parse::<u128>().ok()).collect();
    match numeric {
        Some(_) => names.sort_by_key(|n| n.parse::<u128>().unwrap_or(0)),
        None => names.sort(),
    }
    if names.len() != frames {
        return Err(err(
            dir,
            "poses",
            None,
            format!(
                "{} pose files (NAME.txt), the recording has {frames} frames: FoundationPose must run on the bundle's own frames (r2rgen export foundationpose writes them)",
                names.len()
            ),
        ));
    }
    let mut poses = Vec::with_capacity(frames);
    for (f, n) in names.iter().enumerate() {
        let p = dir.join(format!("{n}.txt"));
        let pose = read_pose_file(&p, f)?;
        let d = pose.translation.vector.norm();
        if d > MAX_POSE_DISTANCE_M {
            return Err(err(
                &p,
                "pose",
                Some(f),
                format!(
                    "the object is {d:.1} m from the camera: cam_from_obj must be in metres (as FoundationPose writes it for a mesh in metres)"
                ),
            ));
        }
        poses.push(pose);
    }
    let span = (
        names.first().cloned().unwrap_or_default(),
        names.last().cloned().unwrap_or_default(),
    );
    Ok((poses, span))
}

/// A first-frame object mask from a SAM-style PNG of `width × height`
/// pixels, as the bundle stores it (8-bit, 255 = object): any PNG colour
/// type and bit depth. Without `label`, a pixel is the object where any
/// colour channel is non-zero and, with an alpha channel, alpha is too (a
/// binary 0/1 or 0/255 mask, a transparent overlay). With `label`, the
/// pixel's grey value must equal it (one label image for several objects).
/// Refused: another size, a label on a colour image, and a mask that marks
/// nothing or over 90 % of the image.
pub fn mask_from_png(
    path: &Path,
    width: u32,
    height: u32,
    label: Option<u16>,
) -> Result<Vec<u8>, SourceError> {
    let (file, _) =
        crate::fsutil::open_regular(path, crate::fsutil::MAX_FILE_BYTES).map_err(|e| {
            SourceError::Io {
                path: path.into(),
                error: e,
            }
        })?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(file));
    // palettes become RGB(A), bit depths below 8 become 8
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec
        .read_info()
        .map_err(|e| err(path, "mask", Some(0), format!("PNG: {e}")))?;
    // the size first: a PNG's header may claim any size, and its buffer would be allocated
    let (iw, ih) = (reader.info().width, reader.info().height);
    if iw != width || ih != height {
        return Err(err(
            path,
            "mask",
            Some(0),
            format!("the mask is {iw}x{ih}, the camera's images are {width}x{height}"),
        ));
    }
    let mut buf = vec![0u8; reader.output_buffer_size().unwrap_or(0)];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| err(path, "mask", Some(0), format!("PNG: {e}")))?;
    buf.truncate(info.buffer_size());
    let channels = info.color_type.samples();
    let bytes_per = if info.bit_depth == png::BitDepth::Sixteen {
        2
    } else {
        1
    };
    let sample = |px: &[u8], c: usize| -> u16 {
        if bytes_per == 2 {
            u16::from_be_bytes([px[2 * c], px[2 * c + 1]])
        } else {
            px[c] as u16
        }
    };
    let has_alpha = matches!(
        info.color_type,
        png::ColorType::GrayscaleAlpha | png::ColorType::Rgba
    );
    let colours = if has_alpha { channels - 1 } else { channels };
    if label.is_some() && colours != 1 {
        return Err(err(
            path,
            "mask",
            Some(0),
            format!(
                "--mask-label needs a grey label image; this one is {:?}",
                info.color_type
            ),
        ));
    }
    let stride = channels * bytes_per;
    let mask: Vec<u8> = buf
        .chunks_exact(stride)
        .map(|px| {
            let alpha_on = !has_alpha || sample(px, channels - 1) > 0;
            let on = match label {
                Some(v) => sample(px, 0) == v,
                None => (0..colours).any(|c| sample(px, c) > 0),
            };
            if on && alpha_on { 255 } else { 0 }
        })
        .collect();
    let on = mask.iter().filter(|m| **m > 0).count();
    if on == 0 || on * 10 > mask.len() * 9 {
        return Err(err(
            path,
            "mask",
            Some(0),
            format!(
                "{on} of {} pixels marked{}: a first-frame mask marks the object alone",
                mask.len(),
                label
                    .map(|v| format!(" with label {v}"))
                    .unwrap_or_default()
            ),
        ));
    }
    Ok(mask)
}

/// One object as [`write_object`] writes it.
#[derive(Debug, Clone)]
pub struct ImportedObject {
    /// Object id (1..K).
    pub id: u32,
    /// Template, object frame, metres.
    pub template: PointCloud,
    /// First-frame mask, 255 = object.
    pub mask: Vec<u8>,
    /// Mask size (the camera's images).
    pub mask_size: (u32, u32),
    /// `cam_from_obj` per frame.
    pub cam_from_obj: Vec<Isometry3<f64>>,
}

/// Writes `obj` into the bundle at `dir`: `objects/ID.ply`, `masks/ID.png`
/// and `poses/ID/%06d.txt`, staged in `dir/.import-ID.PID/` and renamed into
/// place. An object already there is refused unless `replace`, which
/// replaces all three. When annotation.json exists, its `masks` gains (or
/// keeps) `ID: masks/ID.png`.
pub fn write_object(dir: &Path, obj: &ImportedObject, replace: bool) -> Result<(), SourceError> {
    let id = obj.id;
    if id == 0 {
        return Err(err(dir, "id", None, "object ids start at 1"));
    }
    let targets = [
        dir.join(format!("objects/{id}.ply")),
        dir.join(format!("masks/{id}.png")),
        dir.join(format!("poses/{id}")),
    ];
    if !replace && let Some(t) = targets.iter().find(|t| t.exists()) {
        return Err(err(
            t,
            "id",
            None,
            format!("object {id} is already in the bundle; pass --replace to replace it"),
        ));
    }
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |e: std::io::Error| SourceError::Io {
            path: p.clone(),
            error: e,
        }
    };
    // per process: two runs at once do not share (or remove) each other's
    let stage = dir.join(format!(".import-{id}.{}", std::process::id()));
    if stage.exists() {
        // a run that died with this process id left it
        std::fs::remove_dir_all(&stage).map_err(io(&stage))?;
    }
    let result = (|| {
        std::fs::create_dir_all(stage.join("poses")).map_err(io(&stage))?;
        let ply = stage.join("template.ply");
        write_ply(&ply, &obj.template, PlyFormat::BinaryLittleEndian)
            .map_err(|e| err(&ply, "template", None, e.to_string()))?;
        let png = stage.join("mask.png");
        let bytes = encode_png(obj.mask_size.0, obj.mask_size.1, PngKind::Grey8, &obj.mask)
            .map_err(|w| err(&png, "mask", None, w))?;
        std::fs::write(&png, bytes).map_err(io(&png))?;
        for (f, p) in obj.cam_from_obj.iter().enumerate() {
            let rows = rows_from_iso(p);
            let text: String = rows
                .iter()
                .map(|r| {
                    r.iter()
                        .map(|v| format!("{v:.17e}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                        + "\n"
                })
                .collect();
            let pp = stage.join(format!("poses/{f:06}.txt"));
            std::fs::write(&pp, text).map_err(io(&pp))?;
        }
        for sub in ["objects", "masks", "poses"] {
            std::fs::create_dir_all(dir.join(sub)).map_err(io(&dir.join(sub)))?;
        }
        if targets[2].exists() {
            std::fs::remove_dir_all(&targets[2]).map_err(io(&targets[2]))?;
        }
        std::fs::rename(stage.join("poses"), &targets[2]).map_err(io(&targets[2]))?;
        std::fs::rename(&ply, &targets[0]).map_err(io(&targets[0]))?;
        std::fs::rename(&png, &targets[1]).map_err(io(&targets[1]))?;
        add_mask_to_annotation(dir, id)
    })();
    let _ = std::fs::remove_dir_all(&stage);
    result
}

/// Adds `id: masks/ID.png` to annotation.json's masks when the file exists
/// and does not name the object yet (written through a temporary file).
fn add_mask_to_annotation(dir: &Path, id: u32) -> Result<(), SourceError> {
    let ap = dir.join("annotation.json");
    if !ap.exists() {
        return Ok(());
    }
    let text = crate::fsutil::read_text(&ap).map_err(|e| SourceError::Io {
        path: ap.clone(),
        error: e,
    })?;
    let mut a: super::Annotation =
        serde_json::from_str(&text).map_err(|e| err(&ap, "json", None, e.to_string()))?;
    if a.masks.contains_key(&id) {
        return Ok(());
    }
    a.masks.insert(id, format!("masks/{id}.png"));
    let out =
        serde_json::to_string_pretty(&a).map_err(|e| err(&ap, "json", None, e.to_string()))?;
    crate::fsutil::write_atomic(&ap, format!("{out}\n").as_bytes())
        .map_err(|e| SourceError::Io { path: ap, error: e })
}

/// Writes the frames of the bundle at `bundle`'s first recording in the
/// layout FoundationPose (and SAM) read, into `out` (which must not exist;
/// written to a temporary sibling and renamed): `rgb/%06d.png` (8-bit
/// RGB), `depth/%06d.png` (16-bit millimetres), `cam_K.txt` (the 3x3
/// intrinsics, rows) and, when the bundle has them, `masks/000000.png` per
/// object under `masks_ID/`. FoundationPose then writes `ob_in_cam/%06d.txt`,
/// one per frame, which [`read_pose_dir`] reads back frame for frame.
/// Returns the number of frames.
pub fn export_frames(bundle: &Path, out: &Path) -> Result<usize, SourceError> {
    export_frames_with(bundle, out, |_, _| {})
}

/// [`export_frames`], calling `on_frame(done, total)` after each frame
/// written (a progress display).
pub fn export_frames_with(
    bundle: &Path,
    out: &Path,
    mut on_frame: impl FnMut(usize, usize),
) -> Result<usize, SourceError> {
    let (setup, rec) = super::Bundle::read_recording(bundle, 0)?;
    let k = setup.camera.profile.intrinsics;
    let masks: Vec<(u32, Vec<u8>)> = std::fs::read_dir(bundle.join("masks"))
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let id = name.strip_suffix(".png")?.parse::<u32>().ok()?;
            match mask_from_png(&e.path(), k.width, k.height, None) {
                Ok(m) => Some((id, m)),
                Err(w) => {
                    tracing::warn!("not exported: {w}");
                    None
                }
            }
        })
        .collect();
    super::bundle::write_dir_atomically(out, |tmp| {
        let io = |p: &Path| {
            let p = p.to_path_buf();
            move |e: std::io::Error| SourceError::Io {
                path: p.clone(),
                error: e,
            }
        };
        for sub in ["rgb", "depth"] {
            std::fs::create_dir_all(tmp.join(sub)).map_err(io(&tmp.join(sub)))?;
        }
        for (f, fr) in rec.frames.iter().enumerate() {
            let p = tmp.join(format!("rgb/{f:06}.png"));
            let b = super::image::encode_rgb_png(k.width, k.height, &fr.colour)
                .map_err(|w| err(&p, "encode", Some(f), w))?;
            std::fs::write(&p, b).map_err(io(&p))?;
            let p = tmp.join(format!("depth/{f:06}.png"));
            let b = super::image::encode_depth_png(k.width, k.height, &fr.depth_mm)
                .map_err(|w| err(&p, "encode", Some(f), w))?;
            std::fs::write(&p, b).map_err(io(&p))?;
            on_frame(f + 1, rec.frames.len());
        }
        let kt = format!(
            "{:.6} 0 {:.6}\n0 {:.6} {:.6}\n0 0 1\n",
            k.fx, k.cx, k.fy, k.cy
        );
        std::fs::write(tmp.join("cam_K.txt"), kt).map_err(io(&tmp.join("cam_K.txt")))?;
        for (id, m) in &masks {
            let d = tmp.join(format!("masks_{id}"));
            std::fs::create_dir_all(&d).map_err(io(&d))?;
            let p = d.join("000000.png");
            let b = encode_png(k.width, k.height, PngKind::Grey8, m)
                .map_err(|w| err(&p, "encode", Some(0), w))?;
            std::fs::write(&p, b).map_err(io(&p))?;
        }
        Ok(())
    })?;
    Ok(rec.frames.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose_text(x: f64) -> String {
        format!("1 0 0 {x}\n0 1 0 0\n0 0 1 0.5\n0 0 0 1\n")
    }

    #[test]
    fn pose_files_are_ordered_by_their_numbers_else_by_name() {
        let d = tempfile::tempdir().unwrap();
        // 8, 9, 10, 11: by name 10 and 11 would come first
        for (i, n) in [8, 9, 10, 11].iter().enumerate() {
            std::fs::write(
                d.path().join(format!("{n}.txt")),
                pose_text(i as f64 * 0.01),
            )
            .unwrap();
        }
        std::fs::write(d.path().join("notes.md"), "not a pose").unwrap();
        let (p, span) = read_pose_dir(d.path(), 4).unwrap();
        assert_eq!(span, ("8".to_string(), "11".to_string()));
        for (i, q) in p.iter().enumerate() {
            assert!((q.translation.x - i as f64 * 0.01).abs() < 1e-12);
        }
        // a name that is not a number: all by name
        std::fs::write(d.path().join("a.txt"), pose_text(0.5)).unwrap();
        let (p, span) = read_pose_dir(d.path(), 5).unwrap();
        assert_eq!(span, ("10".to_string(), "a".to_string()));
        assert!(
            (p[0].translation.x - 0.02).abs() < 1e-12 && (p[4].translation.x - 0.5).abs() < 1e-12
        );
        let e = read_pose_dir(d.path(), 4).unwrap_err().to_string();
        assert!(e.contains("5 pose files") && e.contains("4 frames"), "{e}");
        // 10 m away is the limit
        std::fs::write(
            d.path().join("a.txt"),
            "1 0 0 0\n0 1 0 0\n0 0 1 10.5\n0 0 0 1\n",
        )
        .unwrap();
        let e = read_pose_dir(d.path(), 5).unwrap_err().to_string();
        assert!(
            e.contains("a.txt") && e.contains("frame 4") && e.contains("10.5 m"),
            "{e}"
        );
        std::fs::write(
            d.path().join("a.txt"),
            "1 0 0 0\n0 1 0 0\n0 0 1 9.9\n0 0 0 1\n",
        )
        .unwrap();
        assert!(read_pose_dir(d.path(), 5).is_ok());
    }

    fn png(path: &Path, w: u32, h: u32, c: png::ColorType, d: png::BitDepth, data: &[u8]) {
        let f = std::fs::File::create(path).unwrap();
        let mut e = png::Encoder::new(std::io::BufWriter::new(f), w, h);
        e.set_color(c);
        e.set_depth(d);
        e.write_header().unwrap().write_image_data(data).unwrap();
    }

    #[test]
    fn masks_from_binary_overlay_and_label_pngs() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("m.png");
        // 4 x 2 grey 0/1: pixels 1 and 6 on
        png(
            &p,
            4,
            2,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            &[0, 1, 0, 0, 0, 0, 1, 0],
        );
        assert_eq!(
            mask_from_png(&p, 4, 2, None).unwrap(),
            [0, 255, 0, 0, 0, 0, 255, 0]
        );
        assert!(
            mask_from_png(&p, 2, 4, None)
                .unwrap_err()
                .to_string()
                .contains("4x2")
        );
        // RGBA: colour without alpha is not the object, alpha without colour is not either
        let rgba = [[9, 0, 0, 255], [0, 0, 0, 255], [0, 0, 9, 0], [0, 9, 0, 1]].concat();
        png(&p, 2, 2, png::ColorType::Rgba, png::BitDepth::Eight, &rgba);
        assert_eq!(mask_from_png(&p, 2, 2, None).unwrap(), [255, 0, 0, 255]);
        // a 16-bit label image: label 300 only
        let lab: Vec<u8> = [300u16, 3, 300, 0]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        png(
            &p,
            2,
            2,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            &lab,
        );
        assert_eq!(
            mask_from_png(&p, 2, 2, Some(300)).unwrap(),
            [255, 0, 255, 0]
        );
        assert_eq!(mask_from_png(&p, 2, 2, Some(3)).unwrap(), [0, 255, 0, 0]);
        let e = mask_from_png(&p, 2, 2, Some(7)).unwrap_err().to_string();
        assert!(e.contains("0 of 4") && e.contains("label 7"), "{e}");
        // 1-bit (a boolean array saved as PNG)
        png(
            &p,
            8,
            1,
            png::ColorType::Grayscale,
            png::BitDepth::One,
            &[0b0100_0001],
        );
        assert_eq!(
            mask_from_png(&p, 8, 1, None).unwrap(),
            [0, 255, 0, 0, 0, 0, 0, 255]
        );
        // over 90 % is not one object; 90 % exactly is
        let mut ten = vec![1u8; 10];
        png(
            &p,
            10,
            1,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            &ten,
        );
        assert!(mask_from_png(&p, 10, 1, None).is_err());
        ten[0] = 0;
        png(
            &p,
            10,
            1,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
            &ten,
        );
        assert!(mask_from_png(&p, 10, 1, None).is_ok());
        // a label on a colour image
        png(&p, 2, 2, png::ColorType::Rgba, png::BitDepth::Eight, &rgba);
        assert!(
            mask_from_png(&p, 2, 2, Some(9))
                .unwrap_err()
                .to_string()
                .contains("grey label image")
        );
    }

    #[test]
    fn templates_are_checked_by_extent_and_sampled_by_area() {
        let d = tempfile::tempdir().unwrap();
        // a 10 cm square (two triangles), in metres and in millimetres
        let obj =
            |s: f64| format!("v 0 0 0\nv {s} 0 0\nv {s} {s} 0\nv 0 {s} 0\nf 1 2 3\nf 1 3 4\n");
        let p = d.path().join("sq.obj");
        std::fs::write(&p, obj(0.1)).unwrap();
        let (c, from) = template(&p, 1.0, 10_000.0, 0).unwrap();
        assert_eq!(c.len(), 100, "0.01 m² at 10,000 per m²");
        assert!(from.starts_with("mesh (0.0100 m²"), "{from}");
        assert!(
            c.xyz
                .iter()
                .all(|q| q.z == 0.0 && (0.0..=0.1).contains(&q.x) && (0.0..=0.1).contains(&q.y))
        );
        // the same seed, the same points; another, others
        assert_eq!(template(&p, 1.0, 10_000.0, 0).unwrap().0, c);
        assert_ne!(template(&p, 1.0, 10_000.0, 1).unwrap().0, c);
        std::fs::write(&p, obj(100.0)).unwrap();
        let e = template(&p, 1.0, 10_000.0, 0).unwrap_err().to_string();
        assert!(e.contains("--scale 0.001"), "{e}");
        assert_eq!(template(&p, 0.001, 10_000.0, 0).unwrap().0.len(), 100);
        std::fs::write(&p, obj(0.0001)).unwrap();
        assert!(
            template(&p, 1.0, 10_000.0, 0)
                .unwrap_err()
                .to_string()
                .contains("--scale 1000")
        );
        // just inside the limits passes (vertices are f32: the limits themselves are not exact)
        std::fs::write(&p, obj(MAX_TEMPLATE_EXTENT_M * 0.999)).unwrap();
        assert!(template(&p, 1.0, 10.0, 0).is_ok());
        std::fs::write(&p, obj(MAX_TEMPLATE_EXTENT_M * 1.001)).unwrap();
        assert!(template(&p, 1.0, 10.0, 0).is_err());
        std::fs::write(&p, obj(MIN_TEMPLATE_EXTENT_M * 1.001)).unwrap();
        assert!(template(&p, 1.0, 1e6, 0).is_ok());
        std::fs::write(&p, obj(MIN_TEMPLATE_EXTENT_M * 0.999)).unwrap();
        assert!(template(&p, 1.0, 1e6, 0).is_err());
        // too many points
        std::fs::write(&p, obj(1.0)).unwrap();
        assert!(
            template(&p, 1.0, 1e7, 0)
                .unwrap_err()
                .to_string()
                .contains("points")
        );
        for bad in [0.0, -1.0, f64::NAN] {
            assert!(template(&p, bad, 1e4, 0).is_err());
            assert!(template(&p, 1.0, bad, 0).is_err());
        }
        // a PLY without faces is a cloud, scaled
        let ply = d.path().join("c.ply");
        std::fs::write(&ply, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n50 0 0\n").unwrap();
        let (c, from) = template(&ply, 0.001, 1e4, 0).unwrap();
        assert_eq!(from, "cloud");
        assert!((c.xyz[1].x - 0.05).abs() < 1e-6);
    }
}
