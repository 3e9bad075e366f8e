//! Depth rasterizer: triangles in the world → per-pixel depth (metres along
//! the optical axis), body id and colour, with a z-buffer.
//!
//! Written by hand: the job is a z-buffer over a few thousand flat-coloured
//! triangles on one CPU core, deterministic to the bit; GPU renderers bring
//! a device and drivers, and software renderer crates shade, which a depth
//! camera does not need.
//!
//! Sampling rule: integer pixel `(u, v)` samples the ray through
//! `((u - cx)/fx, (v - cy)/fy, 1)`, the same convention as
//! [`crate::camera::PinholeIntrinsics`], so rendering then back-projecting
//! returns points on the surfaces. Depth is interpolated as `1/z`, which is
//! affine in the image, so it is exact for planar triangles.

use glam::{DVec2, Vec3};
use nalgebra::Isometry3;

use crate::camera::PinholeIntrinsics;
use crate::geom::{Rgb, affine_f32};

/// Body id of pixels that see nothing.
pub const NO_BODY: u16 = 0;

/// Triangles to render, in the world frame, each with the id of its body.
#[derive(Debug, Clone, Default)]
pub struct TriangleSoup {
    /// Vertex positions, three per triangle, world frame (metres).
    pub vertices: Vec<[Vec3; 3]>,
    /// Body id per triangle (1..; 0 is reserved for "nothing").
    pub body: Vec<u16>,
    /// Flat colour per triangle.
    pub rgb: Vec<Rgb>,
}

impl TriangleSoup {
    /// Removes all triangles, keeping the allocations.
    pub fn clear(&mut self) {
        self.vertices.clear();
        self.body.clear();
        self.rgb.clear();
    }

    /// Number of triangles.
    pub fn len(&self) -> usize {
        self.vertices.len()
    }

    /// True when there are no triangles.
    pub fn is_empty(&self) -> bool {
        self.vertices.is_empty()
    }

    /// Appends `mesh` (in its body frame) placed at `world_from_body`, as
    /// body `id` with colour `rgb`.
    pub fn push_mesh(
        &mut self,
        mesh: &crate::robot::TriMesh,
        world_from_body: &Isometry3<f64>,
        id: u16,
        rgb: Rgb,
    ) {
        let m = affine_f32(world_from_body);
        for t in &mesh.triangles {
            let v = t.map(|i| m.transform_point3(mesh.vertices[i as usize]));
            self.vertices.push(v);
            self.body.push(id);
            self.rgb.push(rgb);
        }
    }
}

/// The rendered buffers of one camera: depth in metres (`f32::INFINITY`
/// where nothing is hit) and the body id per pixel, row-major.
#[derive(Debug, Clone)]
pub struct RenderTarget {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Depth along the optical axis, metres; `INFINITY` for no hit.
    pub depth: Vec<f32>,
    /// Body id per pixel; [`NO_BODY`] for no hit.
    pub body: Vec<u16>,
    /// Colour per pixel (the surface's flat colour; black for no hit), registered to depth.
    pub rgb: Vec<Rgb>,
    /// Inverse depth during rasterization (0 for no hit); `depth` is derived from it.
    inv_depth: Vec<f32>,
}

impl RenderTarget {
    /// Buffers for an image of `width` x `height`.
    pub fn new(width: u32, height: u32) -> Self {
        let n = (width as usize) * (height as usize);
        Self {
            width,
            height,
            depth: vec![f32::INFINITY; n],
            body: vec![NO_BODY; n],
            rgb: vec![[0, 0, 0]; n],
            inv_depth: vec![0.0; n],
        }
    }

    /// Resets every pixel to "nothing hit".
    pub fn clear(&mut self) {
        self.depth.fill(f32::INFINITY);
        self.body.fill(NO_BODY);
        self.rgb.fill([0, 0, 0]);
        self.inv_depth.fill(0.0);
    }

    /// Derives `depth` from the inverse-depth buffer.
    fn resolve(&mut self) {
        for (d, iz) in self.depth.iter_mut().zip(&self.inv_depth) {
            *d = if *iz > 0.0 { 1.0 / *iz } else { f32::INFINITY };
        }
    }
}

/// Renders `soup` seen from a camera at `cam_from_world` with `intrinsics`
/// into `target` (cleared first). Triangles are clipped at `near` metres in
/// front of the camera; both faces of every triangle are drawn.
pub fn render(
    soup: &TriangleSoup,
    cam_from_world: &Isometry3<f64>,
    intrinsics: &PinholeIntrinsics,
    near: f32,
    target: &mut RenderTarget,
) {
    let (w, h) = (intrinsics.width, intrinsics.height);
    if target.width != w || target.height != h {
        *target = RenderTarget::new(w, h);
    } else {
        target.clear();
    }
    let m = affine_f32(cam_from_world);
    let k = Projector {
        fx: intrinsics.fx as f32,
        fy: intrinsics.fy as f32,
        cx: intrinsics.cx as f32,
        cy: intrinsics.cy as f32,
        w: w as i32,
        h: h as i32,
    };
    for ((tri, &id), &rgb) in soup.vertices.iter().zip(&soup.body).zip(&soup.rgb) {
        let c = tri.map(|p| m.transform_point3(p));
        let id = (id, rgb);
        let inside = [c[0].z >= near, c[1].z >= near, c[2].z >= near];
        match inside.iter().filter(|b| **b).count() {
            3 => k.raster_triangle(c, id, target),
            0 => {}
            _ => {
                // clip the polygon against z = near (Sutherland-Hodgman, one plane)
                let mut poly: [Vec3; 4] = [Vec3::ZERO; 4];
                let mut n = 0;
                for i in 0..3 {
                    let (a, b) = (c[i], c[(i + 1) % 3]);
                    let (ia, ib) = (inside[i], inside[(i + 1) % 3]);
                    if ia {
                        poly[n] = a;
                        n += 1;
                    }
                    if ia != ib {
                        let t = (near - a.z) / (b.z - a.z);
                        poly[n] = a + (b - a) * t;
                        n += 1;
                    }
                }
                k.raster_triangle([poly[0], poly[1], poly[2]], id, target);
                if n == 4 {
                    k.raster_triangle([poly[0], poly[2], poly[3]], id, target);
                }
            }
        }
    }
    target.resolve();
}

struct Projector {
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    w: i32,
    h: i32,
}

impl Projector {
    /// Rasterizes one triangle whose vertices are all in front of the camera.
    /// Setup runs in `f64` (clipped triangles can project far outside the
    /// image); the inner loop steps the edge functions in `f32`.
    #[inline]
    fn raster_triangle(&self, c: [Vec3; 3], (id, rgb): (u16, Rgb), t: &mut RenderTarget) {
        let inv_z: [f64; 3] = std::array::from_fn(|i| 1.0 / c[i].z as f64);
        let s: [DVec2; 3] = std::array::from_fn(|i| {
            DVec2::new(
                self.fx as f64 * c[i].x as f64 * inv_z[i] + self.cx as f64,
                self.fy as f64 * c[i].y as f64 * inv_z[i] + self.cy as f64,
            )
        });
        let area = (s[1] - s[0]).perp_dot(s[2] - s[0]);
        if area.is_nan() || area.abs() < 1e-12 {
            return;
        }
        let min = s[0].min(s[1]).min(s[2]);
        let max = s[0].max(s[1]).max(s[2]);
        let u0 = min.x.ceil().max(0.0) as i32;
        let v0 = min.y.ceil().max(0.0) as i32;
        let u1 = max.x.floor().min((self.w - 1) as f64) as i32;
        let v1 = max.y.floor().min((self.h - 1) as f64) as i32;
        if u0 > u1 || v0 > v1 {
            return;
        }
        // edge function of edge a->b, signed so that the inside is >= 0:
        // e(p) = A p.x + B p.y + C
        let sign = area.signum();
        let inv_area = 1.0 / area.abs();
        let edge = |a: DVec2, b: DVec2| {
            let d = b - a;
            (-d.y * sign, d.x * sign, (d.y * a.x - d.x * a.y) * sign)
        };
        // the barycentric weight of vertex i is the edge opposite to it
        let e = [edge(s[1], s[2]), edge(s[2], s[0]), edge(s[0], s[1])];
        // 1/z is affine in (u, v): sum_i e_i(p) * inv_z[i] / area
        let za = (e[0].0 * inv_z[0] + e[1].0 * inv_z[1] + e[2].0 * inv_z[2]) * inv_area;
        let zb = (e[0].1 * inv_z[0] + e[1].1 * inv_z[1] + e[2].1 * inv_z[2]) * inv_area;
        let zc = (e[0].2 * inv_z[0] + e[1].2 * inv_z[1] + e[2].2 * inv_z[2]) * inv_area;
        let zaf = za as f32;
        let width = t.width as usize;
        for v in v0..=v1 {
            let vf = v as f64;
            // the pixels of this row inside all three edges: e_i(u) = A u + (B v + C) >= 0
            let (mut lo, mut hi) = (u0 as f64, u1 as f64);
            for (ea, eb, ec) in &e {
                let rest = eb * vf + ec;
                if *ea > 0.0 {
                    lo = lo.max(-rest / ea);
                } else if *ea < 0.0 {
                    hi = hi.min(-rest / ea);
                } else if rest < 0.0 {
                    hi = -1.0;
                }
            }
            let (ul, ur) = (lo.ceil(), hi.floor());
            if ul > ur {
                continue;
            }
            let (ul, ur) = (ul as usize, ur as usize);
            let row = v as usize * width;
            let mut iz = (za * ul as f64 + zb * vf + zc) as f32;
            let inv = &mut t.inv_depth[row + ul..=row + ur];
            let body = &mut t.body[row + ul..=row + ur];
            let colour = &mut t.rgb[row + ul..=row + ur];
            for ((d, b), c) in inv.iter_mut().zip(body.iter_mut()).zip(colour.iter_mut()) {
                // nearest wins: larger inverse depth
                if iz > *d {
                    *d = iz;
                    *b = id;
                    *c = rgb;
                }
                iz += zaf;
            }
        }
    }
}
