//! PLY point-cloud input/output (ASCII, binary little- and big-endian).
//!
//! Written by hand: the format is a short text header plus fixed-size
//! records, and the Rust PLY crates are either unmaintained or pull in
//! parsers for far more than vertex positions and colours.
//!
//! Reading takes the `vertex` element's `x y z` (float or double) and
//! optional `red green blue` (uchar) properties; other properties and
//! elements (normals) are skipped, and the `face` element's
//! `vertex_indices` (or `vertex_index`) list is read by [`read_ply_mesh`]
//! only. Writing emits `float x y z` and,
//! for coloured clouds, `uchar red green blue`, through a temporary file
//! renamed into place, so a crash never leaves a half-written PLY.

use std::io::Write;
use std::path::Path;

use glam::Vec3;

use super::{GeomError, PointCloud};

/// PLY storage format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyFormat {
    /// Human-readable text.
    Ascii,
    /// Binary, little-endian (the usual choice).
    BinaryLittleEndian,
    /// Binary, big-endian.
    BinaryBigEndian,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }
    fn read(self, b: &[u8], big: bool) -> f64 {
        macro_rules! rd {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                (if big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }) as f64
            }};
        }
        match self {
            Self::I8 => b[0] as i8 as f64,
            Self::U8 => b[0] as f64,
            Self::I16 => rd!(i16, 2),
            Self::U16 => rd!(u16, 2),
            Self::I32 => rd!(i32, 4),
            Self::U32 => rd!(u32, 4),
            Self::F32 => rd!(f32, 4),
            Self::F64 => rd!(f64, 8),
        }
    }
}

#[derive(Debug, Clone)]
enum Property {
    Scalar {
        name: String,
        ty: Scalar,
    },
    List {
        name: String,
        count: Scalar,
        item: Scalar,
    },
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

/// Reads a PLY file into a cloud (coloured when the vertices have `red green blue`).
pub fn read_ply(path: &Path) -> Result<PointCloud, GeomError> {
    read_ply_parts(path, false).map(|(c, _)| c)
}

/// Reads the file at `path` and parses it, with faces when `faces`.
fn read_ply_parts(path: &Path, faces: bool) -> Result<(PointCloud, Vec<[u32; 3]>), GeomError> {
    let bytes =
        crate::fsutil::read_regular(path, crate::fsutil::MAX_FILE_BYTES).map_err(|source| {
            GeomError::Io {
                path: path.into(),
                error: source,
            }
        })?;
    parse_ply(&bytes, faces).map_err(|what| GeomError::Ply {
        path: path.into(),
        what,
    })
}

/// Reads a PLY mesh: the vertices as [`read_ply`] reads them, and the
/// triangles of the `face` element's `vertex_indices` (or `vertex_index`)
/// lists, polygons split into fans. Every index is checked against the
/// vertex count; a file without faces gives an empty triangle list.
pub fn read_ply_mesh(path: &Path) -> Result<(PointCloud, Vec<[u32; 3]>), GeomError> {
    read_ply_parts(path, true)
}

/// Appends the fan triangles of polygon `idx` (vertex indices) to `out`,
/// checked against `nv` vertices; `f` is the face's number, for the error.
fn push_polygon(idx: &[f64], nv: usize, f: usize, out: &mut Vec<[u32; 3]>) -> Result<(), String> {
    let mut v = Vec::with_capacity(idx.len());
    for &i in idx {
        if !(i >= 0.0 && (i as usize) < nv && i.fract() == 0.0) {
            return Err(format!(
                "element face: face {f} indexes vertex {i}, the file has {nv}"
            ));
        }
        v.push(i as u32);
    }
    for k in 2..v.len() {
        out.push([v[0], v[k - 1], v[k]]);
    }
    Ok(())
}

fn parse_ply(bytes: &[u8], faces: bool) -> Result<(PointCloud, Vec<[u32; 3]>), String> {
    // header
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut next_line = |pos: &mut usize| -> Result<String, String> {
        let rest = &bytes[*pos..];
        let end = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or("header has no end_header line")?;
        *pos += end + 1;
        line_no += 1;
        let s = std::str::from_utf8(&rest[..end])
            .map_err(|_| format!("header line {line_no} is not text"))?;
        Ok(s.trim_end_matches('\r').to_string())
    };
    if next_line(&mut pos)?.trim() != "ply" {
        return Err("first line is not 'ply'".into());
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let line = next_line(&mut pos)?;
        let toks: Vec<&str> = line.split_whitespace().collect();
        match toks.as_slice() {
            [] => {}
            ["end_header"] => break,
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _ver] => {
                format = Some(match *f {
                    "ascii" => PlyFormat::Ascii,
                    "binary_little_endian" => PlyFormat::BinaryLittleEndian,
                    "binary_big_endian" => PlyFormat::BinaryBigEndian,
                    other => return Err(format!("unknown format '{other}'")),
                })
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| format!("element {name}: bad count '{count}'"))?,
                props: Vec::new(),
            }),
            ["property", "list", c, i, name] => {
                let el = elements.last_mut().ok_or("property before any element")?;
                let count =
                    Scalar::parse(c).ok_or(format!("element {}: unknown type '{c}'", el.name))?;
                let item =
                    Scalar::parse(i).ok_or(format!("element {}: unknown type '{i}'", el.name))?;
                el.props.push(Property::List {
                    name: name.to_string(),
                    count,
                    item,
                });
            }
            ["property", t, name] => {
                let el = elements.last_mut().ok_or("property before any element")?;
                let ty = Scalar::parse(t).ok_or(format!(
                    "element {}: property {name}: unknown type '{t}'",
                    el.name
                ))?;
                el.props.push(Property::Scalar {
                    name: name.to_string(),
                    ty,
                });
            }
            _ => return Err(format!("unrecognised header line '{line}'")),
        }
    }
    let format = format.ok_or("header has no format line")?;
    let vi = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or("no 'vertex' element")?;
    let vertex = &elements[vi];
    let find = |n: &str| {
        vertex
            .props
            .iter()
            .position(|p| matches!(p, Property::Scalar { name, .. } if name == n))
    };
    let (ix, iy, iz) = match (find("x"), find("y"), find("z")) {
        (Some(x), Some(y), Some(z)) => (x, y, z),
        _ => return Err("element vertex: missing property x, y or z".into()),
    };
    let colour = match (find("red"), find("green"), find("blue")) {
        (Some(r), Some(g), Some(b)) => Some([r, g, b]),
        _ => None,
    };
    let nv = vertex.count;
    let body = &bytes[pos..];
    // the header's count against what the body can hold, before allocating
    let least_per_vertex = match format {
        // a value and a separator
        PlyFormat::Ascii => 2 * vertex.props.len(),
        _ => vertex
            .props
            .iter()
            .map(|p| match p {
                Property::Scalar { ty, .. } => ty.size(),
                Property::List { count, .. } => count.size(),
            })
            .sum(),
    }
    .max(1);
    if nv > body.len() / least_per_vertex {
        return Err(format!(
            "element vertex: the header says {nv} vertices, the {}-byte body holds at most {}",
            body.len(),
            body.len() / least_per_vertex
        ));
    }
    let mut cloud = PointCloud::with_capacity(nv, colour.is_some());
    let mut tris: Vec<[u32; 3]> = Vec::new();
    let mut vals = vec![0f64; vertex.props.len()];
    match format {
        PlyFormat::Ascii => {
            let text =
                std::str::from_utf8(body).map_err(|_| "ASCII body is not text".to_string())?;
            let mut lines = text.lines().filter(|l| !l.trim().is_empty());
            for el in &elements[..vi] {
                for _ in 0..el.count {
                    lines
                        .next()
                        .ok_or(format!("element {}: file ends early", el.name))?;
                }
            }
            for k in 0..nv {
                let l = lines
                    .next()
                    .ok_or(format!("element vertex: file ends at vertex {k} of {nv}"))?;
                let mut toks = l.split_whitespace();
                for (j, p) in vertex.props.iter().enumerate() {
                    let mut tok = || {
                        toks.next()
                            .ok_or(format!("element vertex: vertex {k} has too few values"))
                    };
                    match p {
                        Property::Scalar { name, .. } => {
                            vals[j] = tok()?.parse().map_err(|_| {
                                format!("element vertex: vertex {k}: bad value for {name}")
                            })?
                        }
                        Property::List { .. } => {
                            let c: usize = tok()?.parse().map_err(|_| {
                                format!("element vertex: vertex {k}: bad list count")
                            })?;
                            for _ in 0..c {
                                tok()?;
                            }
                        }
                    }
                }
                push_vertex(&mut cloud, &vals, [ix, iy, iz], colour);
            }
            if faces {
                for el in &elements[vi + 1..] {
                    let fi = face_list(el);
                    for f in 0..el.count {
                        let l = lines.next().ok_or(format!(
                            "element {}: file ends at row {f} of {}",
                            el.name, el.count
                        ))?;
                        let mut toks = l.split_whitespace();
                        let bad = || format!("element {}: row {f}: bad or missing value", el.name);
                        for (j, p) in el.props.iter().enumerate() {
                            let n = match p {
                                Property::Scalar { .. } => 1,
                                Property::List { .. } => toks
                                    .next()
                                    .and_then(|t| t.parse::<usize>().ok())
                                    .ok_or_else(bad)?,
                            };
                            let mut idx = Vec::with_capacity(n);
                            for _ in 0..n {
                                idx.push(
                                    toks.next()
                                        .and_then(|t| t.parse::<f64>().ok())
                                        .ok_or_else(bad)?,
                                );
                            }
                            if Some(j) == fi {
                                push_polygon(&idx, nv, f, &mut tris)?;
                            }
                        }
                    }
                }
            }
        }
        PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
            let big = format == PlyFormat::BinaryBigEndian;
            let mut off = 0usize;
            let short =
                |name: &str| format!("element {name}: file ends early (truncated binary body)");
            for el in &elements[..vi] {
                for _ in 0..el.count {
                    for p in &el.props {
                        off = skip_property(body, off, p, big).ok_or_else(|| short(&el.name))?;
                    }
                }
            }
            let fixed: Option<usize> = vertex
                .props
                .iter()
                .map(|p| match p {
                    Property::Scalar { ty, .. } => Some(ty.size()),
                    Property::List { .. } => None,
                })
                .sum();
            if let Some(stride) = fixed
                && body.len() < off + stride * nv
            {
                return Err(format!(
                    "element vertex: file ends early ({nv} vertices of {stride} bytes declared)"
                ));
            }
            for _ in 0..nv {
                for (j, p) in vertex.props.iter().enumerate() {
                    match p {
                        Property::Scalar { ty, .. } => {
                            let b = body
                                .get(off..off + ty.size())
                                .ok_or_else(|| short("vertex"))?;
                            vals[j] = ty.read(b, big);
                            off += ty.size();
                        }
                        Property::List { .. } => {
                            off =
                                skip_property(body, off, p, big).ok_or_else(|| short("vertex"))?;
                        }
                    }
                }
                push_vertex(&mut cloud, &vals, [ix, iy, iz], colour);
            }
            if faces {
                for el in &elements[vi + 1..] {
                    let fi = face_list(el);
                    for f in 0..el.count {
                        for (j, p) in el.props.iter().enumerate() {
                            match p {
                                Property::List { count, item, .. } if Some(j) == fi => {
                                    let c = body
                                        .get(off..off + count.size())
                                        .ok_or_else(|| short(&el.name))?;
                                    let n = count.read(c, big);
                                    off += count.size();
                                    if !(n >= 0.0 && n as usize <= (body.len() - off) / item.size())
                                    {
                                        return Err(short(&el.name));
                                    }
                                    let idx: Vec<f64> = (0..n as usize)
                                        .map(|i| {
                                            let o = off + i * item.size();
                                            item.read(&body[o..o + item.size()], big)
                                        })
                                        .collect();
                                    off += n as usize * item.size();
                                    push_polygon(&idx, nv, f, &mut tris)?;
                                }
                                _ => {
                                    off = skip_property(body, off, p, big)
                                        .ok_or_else(|| short(&el.name))?;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    Ok((cloud, tris))
}

/// The index of the `face` element's vertex-index list property, when `el` is the face element.
fn face_list(el: &Element) -> Option<usize> {
    (el.name == "face")
        .then(|| {
            el.props.iter().position(|p| {
                matches!(p, Property::List { name, .. } if name == "vertex_indices" || name == "vertex_index")
            })
        })
        .flatten()
}

fn skip_property(body: &[u8], off: usize, p: &Property, big: bool) -> Option<usize> {
    match p {
        Property::Scalar { ty, .. } => (off + ty.size() <= body.len()).then_some(off + ty.size()),
        Property::List { count, item, .. } => {
            let n = count.read(body.get(off..off + count.size())?, big) as usize;
            let end = off + count.size() + n * item.size();
            (end <= body.len()).then_some(end)
        }
    }
}

fn push_vertex(cloud: &mut PointCloud, vals: &[f64], xyz: [usize; 3], colour: Option<[usize; 3]>) {
    let p = Vec3::new(
        vals[xyz[0]] as f32,
        vals[xyz[1]] as f32,
        vals[xyz[2]] as f32,
    );
    let rgb = colour.map(|[r, g, b]| [vals[r] as u8, vals[g] as u8, vals[b] as u8]);
    cloud.push(p, rgb);
}

/// Writes `cloud` as PLY (`float x y z`, plus `uchar red green blue` when
/// coloured) through a temporary file in the same directory, renamed into place.
pub fn write_ply(path: &Path, cloud: &PointCloud, format: PlyFormat) -> Result<(), GeomError> {
    let io = |source| GeomError::Io {
        path: path.into(),
        error: source,
    };
    let mut buf: Vec<u8> = Vec::with_capacity(200 + cloud.len() * 15);
    let fmt = match format {
        PlyFormat::Ascii => "ascii",
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
        PlyFormat::BinaryBigEndian => "binary_big_endian",
    };
    let colour = cloud.rgb.as_ref().filter(|c| c.len() == cloud.len());
    write!(
        buf,
        "ply\nformat {fmt} 1.0\ncomment written by r2rgen\nelement vertex {}\n",
        cloud.len()
    )
    .map_err(io)?;
    buf.extend_from_slice(b"property float x\nproperty float y\nproperty float z\n");
    if colour.is_some() {
        buf.extend_from_slice(b"property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    buf.extend_from_slice(b"end_header\n");
    for (i, p) in cloud.xyz.iter().enumerate() {
        match format {
            PlyFormat::Ascii => {
                write!(buf, "{} {} {}", p.x, p.y, p.z).map_err(io)?;
                if let Some(c) = colour {
                    write!(buf, " {} {} {}", c[i][0], c[i][1], c[i][2]).map_err(io)?;
                }
                buf.push(b'\n');
            }
            PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
                for v in p.to_array() {
                    let b = if format == PlyFormat::BinaryBigEndian {
                        v.to_be_bytes()
                    } else {
                        v.to_le_bytes()
                    };
                    buf.extend_from_slice(&b);
                }
                if let Some(c) = colour {
                    buf.extend_from_slice(&c[i]);
                }
            }
        }
    }
    crate::fsutil::write_atomic(path, &buf).map_err(io)
}

#[cfg(test)]
mod mesh_tests {
    use super::parse_ply;

    const HEADER: &str = "element vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 2\nproperty list uchar int vertex_indices\n";

    #[test]
    fn faces_are_read_in_ascii_and_binary_and_polygons_become_fans() {
        let ascii = format!(
            "ply\nformat ascii 1.0\n{HEADER}end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n3 3 2 1\n"
        );
        let (v, t) = parse_ply(ascii.as_bytes(), true).unwrap();
        assert_eq!(v.len(), 4);
        assert_eq!(t, vec![[0, 1, 2], [0, 2, 3], [3, 2, 1]]);
        // without faces asked for, none are read
        assert!(parse_ply(ascii.as_bytes(), false).unwrap().1.is_empty());
        for big in [false, true] {
            let fmt = if big {
                "binary_big_endian"
            } else {
                "binary_little_endian"
            };
            let mut b = format!("ply\nformat {fmt} 1.0\n{HEADER}end_header\n").into_bytes();
            for p in [[0f32, 0., 0.], [1., 0., 0.], [1., 1., 0.], [0., 1., 0.]] {
                for c in p {
                    b.extend(if big {
                        c.to_be_bytes()
                    } else {
                        c.to_le_bytes()
                    });
                }
            }
            for f in [&[0i32, 1, 2, 3][..], &[3, 2, 1]] {
                b.push(f.len() as u8);
                for i in f {
                    b.extend(if big {
                        i.to_be_bytes()
                    } else {
                        i.to_le_bytes()
                    });
                }
            }
            let (_, t) = parse_ply(&b, true).unwrap();
            assert_eq!(t, vec![[0, 1, 2], [0, 2, 3], [3, 2, 1]], "{fmt}");
            // a truncated face list and an index past the vertices are errors
            let e = parse_ply(&b[..b.len() - 2], true).unwrap_err();
            assert!(e.contains("face"), "{e}");
            let mut bad = b.clone();
            let n = bad.len();
            bad[n - 4..].copy_from_slice(
                &(if big {
                    9i32.to_be_bytes()
                } else {
                    9i32.to_le_bytes()
                }),
            );
            let e = parse_ply(&bad, true).unwrap_err();
            assert!(e.contains("face 1") && e.contains("vertex 9"), "{e}");
        }
    }
}
