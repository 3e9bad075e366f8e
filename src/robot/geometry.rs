//! Visual geometry: URDF primitives tessellated by code, meshes (STL, OBJ,
//! COLLADA via mesh-loader) resolved through `package://` search paths.

use std::f32::consts::{PI, TAU};
use std::path::{Path, PathBuf};

use glam::Vec3;

/// A visual shape as written in a URDF (metres, in the visual frame).
#[derive(Debug, Clone, PartialEq)]
pub enum VisualShape {
    /// Box centred on the origin, full edge lengths.
    Box {
        /// Edge lengths x, y, z.
        size: [f64; 3],
    },
    /// Cylinder along z, centred on the origin.
    Cylinder {
        /// Radius.
        radius: f64,
        /// Length along z.
        length: f64,
    },
    /// Capsule along z: a cylinder of `length` with hemispherical caps.
    Capsule {
        /// Radius.
        radius: f64,
        /// Length of the cylindrical part.
        length: f64,
    },
    /// Sphere centred on the origin.
    Sphere {
        /// Radius.
        radius: f64,
    },
    /// A mesh file, resolved by [`resolve_mesh_path`].
    Mesh {
        /// Filename as written (`package://…`, `file://…`, or a path relative to the URDF).
        filename: String,
        /// Per-axis scale.
        scale: [f64; 3],
    },
}

impl VisualShape {
    pub(crate) fn from_urdf(g: &urdf_rs::Geometry) -> Self {
        match g {
            urdf_rs::Geometry::Box { size } => Self::Box { size: **size },
            urdf_rs::Geometry::Cylinder { radius, length } => Self::Cylinder {
                radius: *radius,
                length: *length,
            },
            urdf_rs::Geometry::Capsule { radius, length } => Self::Capsule {
                radius: *radius,
                length: *length,
            },
            urdf_rs::Geometry::Sphere { radius } => Self::Sphere { radius: *radius },
            urdf_rs::Geometry::Mesh { filename, scale } => Self::Mesh {
                filename: filename.clone(),
                scale: scale.map(|s| *s).unwrap_or([1.0; 3]),
            },
        }
    }
}

/// A triangle mesh (metres, `f32`) in one frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub vertices: Vec<Vec3>,
    /// Triangles as vertex indices, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// Total surface area (m²).
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| self.triangle_area(t) as f64)
            .sum()
    }

    /// Area of one triangle (m²).
    pub fn triangle_area(&self, t: &[u32; 3]) -> f32 {
        let [a, b, c] = t.map(|i| self.vertices[i as usize]);
        0.5 * (b - a).cross(c - a).length()
    }

    fn push_quad(&mut self, a: Vec3, b: Vec3, c: Vec3, d: Vec3) {
        let i = self.vertices.len() as u32;
        self.vertices.extend([a, b, c, d]);
        self.triangles.push([i, i + 1, i + 2]);
        self.triangles.push([i, i + 2, i + 3]);
    }

    /// Appends `other` transformed by `a_from_b` (this mesh is in frame `a`, `other` in `b`).
    pub fn append_transformed(&mut self, other: &TriMesh, a_from_b: &nalgebra::Isometry3<f64>) {
        let m = crate::geom::affine_f32(a_from_b);
        let base = self.vertices.len() as u32;
        self.vertices
            .extend(other.vertices.iter().map(|v| m.transform_point3(*v)));
        self.triangles
            .extend(other.triangles.iter().map(|t| t.map(|i| i + base)));
    }

    /// A box centred on the origin with edge lengths `size`.
    pub fn cuboid(size: [f64; 3]) -> Self {
        let h = Vec3::new(size[0] as f32, size[1] as f32, size[2] as f32) * 0.5;
        let mut m = Self::default();
        let p = |x: f32, y: f32, z: f32| Vec3::new(x * h.x, y * h.y, z * h.z);
        m.push_quad(
            p(1., -1., -1.),
            p(1., 1., -1.),
            p(1., 1., 1.),
            p(1., -1., 1.),
        );
        m.push_quad(
            p(-1., 1., -1.),
            p(-1., -1., -1.),
            p(-1., -1., 1.),
            p(-1., 1., 1.),
        );
        m.push_quad(
            p(1., 1., -1.),
            p(-1., 1., -1.),
            p(-1., 1., 1.),
            p(1., 1., 1.),
        );
        m.push_quad(
            p(-1., -1., -1.),
            p(1., -1., -1.),
            p(1., -1., 1.),
            p(-1., -1., 1.),
        );
        m.push_quad(
            p(-1., -1., 1.),
            p(1., -1., 1.),
            p(1., 1., 1.),
            p(-1., 1., 1.),
        );
        m.push_quad(
            p(-1., 1., -1.),
            p(1., 1., -1.),
            p(1., -1., -1.),
            p(-1., -1., -1.),
        );
        m
    }

    /// A closed cylinder along z, centred on the origin, with `segments` sides.
    pub fn cylinder(radius: f64, length: f64, segments: usize) -> Self {
        let (r, h) = (radius as f32, length as f32 * 0.5);
        let n = segments.max(3);
        let mut m = Self::default();
        let ring = |k: usize| {
            let a = TAU * k as f32 / n as f32;
            (r * a.cos(), r * a.sin())
        };
        let top = Vec3::new(0.0, 0.0, h);
        let bottom = Vec3::new(0.0, 0.0, -h);
        for k in 0..n {
            let (x0, y0) = ring(k);
            let (x1, y1) = ring(k + 1);
            m.push_quad(
                Vec3::new(x0, y0, -h),
                Vec3::new(x1, y1, -h),
                Vec3::new(x1, y1, h),
                Vec3::new(x0, y0, h),
            );
            let i = m.vertices.len() as u32;
            m.vertices
                .extend([top, Vec3::new(x0, y0, h), Vec3::new(x1, y1, h)]);
            m.triangles.push([i, i + 1, i + 2]);
            let i = m.vertices.len() as u32;
            m.vertices
                .extend([bottom, Vec3::new(x1, y1, -h), Vec3::new(x0, y0, -h)]);
            m.triangles.push([i, i + 1, i + 2]);
        }
        m
    }

    /// An open-top container along z: outer wall of `radius`, inner wall
    /// `wall` thinner, a rim, and a floor `floor` thick; its bottom at z = 0
    /// and its rim at z = `height`.
    pub fn cup(radius: f64, height: f64, wall: f64, floor: f64, segments: usize) -> Self {
        let n = segments.max(3);
        let (ro, ri, h, f) = (
            radius as f32,
            (radius - wall) as f32,
            height as f32,
            floor as f32,
        );
        let mut m = Self::default();
        let ring = |r: f32, k: usize| {
            let a = TAU * k as f32 / n as f32;
            (r * a.cos(), r * a.sin())
        };
        for k in 0..n {
            let ((ox0, oy0), (ox1, oy1)) = (ring(ro, k), ring(ro, k + 1));
            let ((ix0, iy0), (ix1, iy1)) = (ring(ri, k), ring(ri, k + 1));
            // outer wall, inner wall, rim, outer bottom, inner floor
            m.push_quad(
                Vec3::new(ox0, oy0, 0.0),
                Vec3::new(ox1, oy1, 0.0),
                Vec3::new(ox1, oy1, h),
                Vec3::new(ox0, oy0, h),
            );
            m.push_quad(
                Vec3::new(ix1, iy1, f),
                Vec3::new(ix0, iy0, f),
                Vec3::new(ix0, iy0, h),
                Vec3::new(ix1, iy1, h),
            );
            m.push_quad(
                Vec3::new(ox0, oy0, h),
                Vec3::new(ox1, oy1, h),
                Vec3::new(ix1, iy1, h),
                Vec3::new(ix0, iy0, h),
            );
            let i = m.vertices.len() as u32;
            m.vertices.extend([
                Vec3::ZERO,
                Vec3::new(ox1, oy1, 0.0),
                Vec3::new(ox0, oy0, 0.0),
            ]);
            m.triangles.push([i, i + 1, i + 2]);
            let i = m.vertices.len() as u32;
            m.vertices.extend([
                Vec3::new(0.0, 0.0, f),
                Vec3::new(ix0, iy0, f),
                Vec3::new(ix1, iy1, f),
            ]);
            m.triangles.push([i, i + 1, i + 2]);
        }
        m
    }

    /// A UV sphere of `radius`, centred at `(0, 0, z_offset)`, optionally only
    /// one hemisphere (`hemi = 1` upper, `-1` lower, `0` full).
    pub fn sphere(radius: f64, segments: usize, z_offset: f64, hemi: i32) -> Self {
        let r = radius as f32;
        let n = segments.max(4);
        let rings = n / 2;
        let (k0, k1) = match hemi {
            1 => (0, rings / 2),
            -1 => (rings / 2, rings),
            _ => (0, rings),
        };
        let mut m = Self::default();
        let pt = |i: usize, j: usize| {
            let th = PI * i as f32 / rings as f32; // from +z
            let ph = TAU * j as f32 / n as f32;
            Vec3::new(
                r * th.sin() * ph.cos(),
                r * th.sin() * ph.sin(),
                r * th.cos() + z_offset as f32,
            )
        };
        for i in k0..k1 {
            for j in 0..n {
                m.push_quad(pt(i, j), pt(i + 1, j), pt(i + 1, j + 1), pt(i, j + 1));
            }
        }
        m
    }

    /// A capsule along z (cylinder of `length` plus hemispherical caps).
    pub fn capsule(radius: f64, length: f64, segments: usize) -> Self {
        let n = segments.max(3);
        let (r, h) = (radius as f32, length as f32 * 0.5);
        let mut m = Self::default();
        for k in 0..n {
            let a0 = TAU * k as f32 / n as f32;
            let a1 = TAU * (k + 1) as f32 / n as f32;
            let (x0, y0, x1, y1) = (r * a0.cos(), r * a0.sin(), r * a1.cos(), r * a1.sin());
            m.push_quad(
                Vec3::new(x0, y0, -h),
                Vec3::new(x1, y1, -h),
                Vec3::new(x1, y1, h),
                Vec3::new(x0, y0, h),
            );
        }
        let id = nalgebra::Isometry3::identity();
        m.append_transformed(&Self::sphere(radius, n, length * 0.5, 1), &id);
        m.append_transformed(&Self::sphere(radius, n, -length * 0.5, -1), &id);
        m
    }

    /// Loads a mesh file (STL, OBJ or COLLADA by extension), all its parts
    /// merged, scaled per axis. COLLADA's unit metadata is applied by the loader.
    pub fn load(path: &Path, scale: [f64; 3]) -> Result<Self, String> {
        let scene = mesh_loader::Loader::default()
            .load(path)
            .map_err(|e| e.to_string())?;
        let s = Vec3::new(scale[0] as f32, scale[1] as f32, scale[2] as f32);
        let mut m = Self::default();
        for part in &scene.meshes {
            let base = m.vertices.len() as u32;
            m.vertices
                .extend(part.vertices.iter().map(|v| Vec3::from_array(*v) * s));
            for f in &part.faces {
                if f.iter().any(|i| *i as usize >= part.vertices.len()) {
                    return Err(format!(
                        "face {f:?} indexes past {} vertices",
                        part.vertices.len()
                    ));
                }
                m.triangles.push(f.map(|i| i + base));
            }
        }
        if m.triangles.is_empty() {
            return Err("mesh has no triangles".into());
        }
        Ok(m)
    }
}

/// Resolves a URDF mesh filename to a file: `package://PKG/REL` is looked
/// up as `DIR/PKG/REL` and, when `DIR` itself is named `PKG`, `DIR/REL`, for
/// each `DIR` of `search_path` in order; `file://ABS` and absolute paths
/// are used as they are; other paths are relative to the URDF's directory.
/// The error lists every path tried.
pub fn resolve_mesh_path(
    filename: &str,
    urdf_dir: &Path,
    search_path: &[PathBuf],
) -> Result<PathBuf, String> {
    if let Some(rest) = filename.strip_prefix("package://") {
        let (pkg, rel) = rest
            .split_once('/')
            .ok_or_else(|| format!("'{filename}' has no path after the package name"))?;
        let mut tried = Vec::new();
        for dir in search_path {
            let mut candidates = vec![dir.join(pkg).join(rel)];
            if dir.file_name().is_some_and(|n| n == pkg) {
                candidates.push(dir.join(rel));
            }
            for c in candidates {
                if c.is_file() {
                    return Ok(c);
                }
                tried.push(c.display().to_string());
            }
        }
        if search_path.is_empty() {
            return Err(format!(
                "package '{pkg}' cannot be resolved: no package search path (pass --package-path DIR or set ROS_PACKAGE_PATH)"
            ));
        }
        return Err(format!("not found; tried {}", tried.join(", ")));
    }
    let p = PathBuf::from(filename.strip_prefix("file://").unwrap_or(filename));
    let p = if p.is_absolute() { p } else { urdf_dir.join(p) };
    if p.is_file() {
        Ok(p)
    } else {
        Err(format!("not found at {}", p.display()))
    }
}
