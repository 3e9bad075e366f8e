//! The live path's fused pass ([`super::CameraAwareProcessor::process_depth`]):
//! one sweep over a band of image rows tests every pixel (near/far and the
//! patch z-buffer), back-projects it in registers, and finds the first
//! pixel of every 5 mm voxel, without storing the dense cloud.
//!
//! The voxel grid is the downsampler's (`floor(p / edge)` in the optical
//! frame, first point per voxel in row-major order) over a box fixed by the
//! camera, not by the points: the window's extreme rays at the near and far
//! depths. A ray times a depth rounds monotonically in both, so every
//! point that passes the depth test lies inside (one voxel of margin on
//! every side besides); a point that would not is reported, and the caller
//! takes the general path. The bitset is bricked (one word per
//! `4 × 4 × 4` voxels).
//!
//! Two bands (the halves of the rows) run on two threads; the second
//! band's first pixels whose voxel the first band holds are dropped, which
//! gives exactly the serial first-per-voxel result.

use crate::geom::{FAST_FLOOR_LIMIT, floor_i32, floor_i32_fast};

/// The code `brick << 6 | voxel in brick` of box-relative voxel
/// `(cx, cy, cz)` for `nb` bricks per axis (wrapping: callers check the
/// box). One `u64` word holds a `4 × 4 × 4` brick of voxels (2 cm at
/// 5 mm), so the pixels of one surface patch, whatever its direction, test
/// and set the same few words.
#[inline(always)]
fn brick_code(cx: u32, cy: u32, cz: u32, nb: (u32, u32, u32)) -> u32 {
    let brick = (cz >> 2)
        .wrapping_mul(nb.1)
        .wrapping_add(cy >> 2)
        .wrapping_mul(nb.0)
        .wrapping_add(cx >> 2);
    (brick << 6) | ((cz & 3) << 4) | ((cy & 3) << 2) | (cx & 3)
}

/// Bricks past which the live path takes the general voxel grid: 32 MB of
/// bitset per band (the Femto Bolt NFOV profile, 0.5-2 m at 5 mm, needs
/// 1.1 M bricks, 9 MB).
const MAX_LIVE_BRICKS: u64 = 1 << 22;

/// The voxel box of a live frame: origin and size in voxels, bricks per
/// axis and the code of pixels that fail (one brick past the box).
#[derive(Debug, Clone, Copy)]
pub(super) struct VoxelBox {
    origin: (i32, i32, i32),
    n: (u32, u32, u32),
    nb: (u32, u32, u32),
    sentinel: u32,
    words: usize,
}

impl VoxelBox {
    /// The box holding every point `(rx·z, ry·z, z)` with `rx` in
    /// `ray_x`, `ry` in `ray_y` and `near <= z <= far`, at `inv` = 1 /
    /// voxel edge; `None` when it is too large for a bitset (the caller
    /// takes the general path) or a ray is not finite.
    pub fn new(ray_x: &[f32], ray_y: &[f32], near: f32, far: f32, inv: f32) -> Option<Self> {
        let span = |rays: &[f32]| -> Option<(i64, i64)> {
            if rays.is_empty() || !rays.iter().all(|r| r.is_finite()) {
                return None;
            }
            let lo = rays.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = rays.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let c = [lo * near, lo * far, hi * near, hi * far].map(|x| floor_i32(x * inv) as i64);
            Some((c.iter().copied().min()? - 1, c.iter().copied().max()? + 1))
        };
        let (x0, x1) = span(ray_x)?;
        let (y0, y1) = span(ray_y)?;
        let (z0, z1) = (
            floor_i32(near * inv) as i64 - 1,
            floor_i32(far * inv) as i64 + 1,
        );
        let (nx, ny, nz) = (x1 - x0 + 1, y1 - y0 + 1, z1 - z0 + 1);
        let b = |n: i64| (n as u64).div_ceil(4);
        let bricks = b(nx).saturating_mul(b(ny)).saturating_mul(b(nz));
        // the sweep's floor_i32_fast equals floor_i32 within ±2^30 and
        // clamps beyond, so a box well inside tells every point beyond
        // it as outside
        let limit = (FAST_FLOOR_LIMIT as i64) / 2;
        if bricks > MAX_LIVE_BRICKS || [x0, y0, z0, x1, y1, z1].iter().any(|v| v.abs() > limit) {
            return None;
        }
        Some(Self {
            origin: (x0 as i32, y0 as i32, z0 as i32),
            n: (nx as u32, ny as u32, nz as u32),
            nb: (b(nx) as u32, b(ny) as u32, b(nz) as u32),
            sentinel: (bricks as u32) << 6,
            words: bricks as usize + 1,
        })
    }
}

/// What the fused pass found in one band of rows.
#[derive(Debug, Default)]
pub(super) struct LiveBand {
    /// Pixels (row-major indices) that pass the tests: `dense[..n_dense]`
    /// (scratch beyond, never shrunk, so a frame writes without clearing);
    /// incomplete when `escaped` (a passing pixel outside the box is not
    /// in it).
    dense: Vec<u32>,
    n_dense: usize,
    /// The first pixel of each voxel in the band and its voxel's code:
    /// `keep[..n_keep]`, `code[..n_keep]`.
    keep: Vec<u32>,
    code: Vec<u32>,
    n_keep: usize,
    /// Occupancy, one word per brick (all zero between frames).
    bits: Vec<u64>,
    /// A passing point fell outside the box (the result is then not used).
    escaped: bool,
}

/// What the bands read: the frame's images, rays and tests.
pub(super) struct Sweep<'a> {
    /// Depth per pixel (metres, +inf for no return).
    pub zmin: &'a [f32],
    /// Patch minimum of `zmin`.
    pub zpatch: &'a [f32],
    /// Ray x per column, ray y per row (the unprojector's).
    pub ray_x: &'a [f32],
    pub ray_y: &'a [f32],
    /// Image width.
    pub w: usize,
    /// Columns `[u0, u1)` of the window.
    pub u0: usize,
    pub u1: usize,
    /// The tests: `near <= z <= far`, `z <= zpatch + margin`.
    pub near: f32,
    pub far: f32,
    pub margin: f32,
    /// 1 / voxel edge.
    pub inv: f32,
    pub vbox: VoxelBox,
    /// Whether the band records every passing pixel ([`LiveBand::dense`]),
    /// not only the first of each voxel.
    pub dense: bool,
}

impl Sweep<'_> {
    /// The fused pass over rows `rows` into `band`.
    pub fn run(&self, rows: std::ops::Range<usize>, band: &mut LiveBand) {
        sweep_run(self, rows, band)
    }

    /// [`Self::run`] for the features the caller was compiled with.
    #[inline(always)]
    fn run_any(&self, rows: std::ops::Range<usize>, band: &mut LiveBand) {
        if self.dense {
            self.run_into::<true>(rows, band)
        } else {
            self.run_into::<false>(rows, band)
        }
    }

    /// [`Self::run`], with the dense pixels recorded or not.
    #[inline(always)]
    fn run_into<const DENSE: bool>(&self, rows: std::ops::Range<usize>, band: &mut LiveBand) {
        let (w, u0, u1) = (self.w, self.u0, self.u1);
        // the last pass's bits cleared here, on the band's own thread
        band.clear();
        let pixels = rows.len() * (u1 - u0);
        // the dense list only when it is recorded (a lean band never writes it)
        let dense_len = if DENSE { pixels } else { 0 };
        for (v, n) in [
            (&mut band.dense, dense_len),
            (&mut band.keep, pixels),
            (&mut band.code, pixels),
        ] {
            if v.len() < n {
                v.resize(n, 0);
            }
        }
        if band.bits.len() < self.vbox.words {
            band.bits.resize(self.vbox.words, 0);
        }
        let b = self.vbox;
        let (ox, oy, oz) = b.origin;
        let (nx, ny, nz) = b.n;
        let (near, far, margin, inv) = (self.near, self.far, self.margin, self.inv);
        let rx = &self.ray_x[u0..u1];
        let (mut nd, mut nk) = (0usize, 0usize);
        let mut escaped = false;
        let (dense, keep, code, bits) = (
            &mut band.dense,
            &mut band.keep,
            &mut band.code,
            &mut band.bits,
        );
        let sentinel = b.sentinel;
        let len = rx.len();
        // per row: every pixel's voxel code (the sentinel's when it fails),
        // then the passing ones compacted; one slot more than a row: the
        // last column is written even when it fails
        let mut crow = vec![0u32; len];
        let mut passed = vec![0u32; len + 1];
        let mut pcode = vec![0u32; len + 1];
        for v in rows {
            let ry = self.ray_y[v];
            let row = v * w + u0;
            let zr = &self.zmin[row..row + len];
            let zp = &self.zpatch[row..row + len];
            // the tests of process_points and the point's voxel exactly as
            // the downsampler computes it, for every pixel of the row with
            // no branch and no gather, so that it vectorises (a sensor's
            // holes and edges make a per-pixel branch unpredictable, and
            // the saturating float-to-int casts are most of the work)
            let mut esc = 0u32;
            for (((c, &z), &zm), &rxj) in crow.iter_mut().zip(zr).zip(zp).zip(rx) {
                let ok = (z >= near) & (z <= far) & (z <= zm + margin);
                // the box bounds every passing pixel's coordinates far
                // inside ±2^30 (VoxelBox::new); a failing one's code is
                // not used
                let cx = floor_i32_fast((rxj * z) * inv).wrapping_sub(ox) as u32;
                let cy = floor_i32_fast((ry * z) * inv).wrapping_sub(oy) as u32;
                let cz = floor_i32_fast(z * inv).wrapping_sub(oz) as u32;
                let inside = (cx < nx) & (cy < ny) & (cz < nz);
                esc |= (ok & !inside) as u32;
                *c = if ok & inside {
                    brick_code(cx, cy, cz, b.nb)
                } else {
                    sentinel
                };
            }
            escaped |= esc != 0;
            // compaction: every slot is written, the count advances for
            // those that pass (an escaped pixel is dropped here; the
            // caller then takes the general path, which recomputes)
            let mut n = 0;
            for (j, &c) in crow.iter().enumerate() {
                passed[n] = j as u32;
                pcode[n] = c;
                n += (c != sentinel) as usize;
            }
            // first pixel per voxel, in row-major order; neighbouring
            // pixels mostly share a brick, so its word stays in a register
            // while they do (a store and a reload of the same word per
            // pixel made a chain through memory)
            let (mut at, mut word) = (usize::MAX, 0u64);
            for (&j, &c) in passed[..n].iter().zip(&pcode[..n]) {
                let i = row as u32 + j;
                if DENSE {
                    dense[nd] = i;
                    nd += 1;
                }
                let (wd, bit) = ((c >> 6) as usize, 1u64 << (c & 63));
                if wd != at {
                    if at != usize::MAX {
                        bits[at] = word;
                    }
                    (at, word) = (wd, bits[wd]);
                }
                keep[nk] = i;
                code[nk] = c;
                nk += (word & bit == 0) as usize;
                word |= bit;
            }
            if at != usize::MAX {
                bits[at] = word;
            }
        }
        band.n_dense = nd;
        band.n_keep = nk;
        band.escaped = escaped;
    }
}

avx2_dispatch! {
    /// [`Sweep::run`], AVX2 where the CPU has it.
    fn sweep_run(s: &Sweep<'_>, rows: std::ops::Range<usize>, band: &mut LiveBand) => Sweep::run_any
}

impl LiveBand {
    /// Passing pixels, row-major (all of them only when not
    /// [`Self::escaped`]; none unless the sweep was `dense`).
    pub fn dense(&self) -> &[u32] {
        &self.dense[..self.n_dense]
    }

    /// First pixel of each voxel, row-major.
    pub fn keep(&self) -> &[u32] {
        &self.keep[..self.n_keep]
    }

    /// Whether a passing point fell outside the box.
    pub fn escaped(&self) -> bool {
        self.escaped
    }

    /// Whether this band holds the voxel of code `c`.
    #[inline(always)]
    fn holds(&self, c: u32) -> bool {
        self.bits[(c >> 6) as usize] & (1u64 << (c & 63)) != 0
    }

    /// Appends to `out` the first pixels of `later` (a band of later rows)
    /// whose voxel this band does not hold.
    pub fn later_firsts(&self, later: &LiveBand, out: &mut Vec<u32>) {
        out.extend(
            later.keep[..later.n_keep]
                .iter()
                .zip(&later.code[..later.n_keep])
                .filter(|(_, c)| !self.holds(**c))
                .map(|(i, _)| *i),
        );
    }

    /// Clears the bits the last pass set (every one is a kept pixel's
    /// voxel: the sentinel is never set); the next pass does it first.
    fn clear(&mut self) {
        for &c in &self.code[..self.n_keep] {
            self.bits[(c >> 6) as usize] = 0;
        }
        self.n_keep = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_sweep_finds_the_same_pixels_whatever_the_cpu_runs() {
        // the dispatched pass (AVX2 on a CPU that has it) against the one
        // compiled for the target, on a random frame with holes, depths
        // beyond both ends and a patch minimum that hides some pixels
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let (w, h) = (97usize, 61usize);
        let rx: Vec<f32> = (0..w).map(|u| (u as f32 - 48.3) / 600.0).collect();
        let ry: Vec<f32> = (0..h).map(|v| (v as f32 - 30.1) / 600.0).collect();
        // a smooth surface (neighbours share voxels) with holes, patches
        // nearer than near and beyond far
        let zmin: Vec<f32> = (0..w * h)
            .map(|i| match rng.random_range(0..12) {
                0 => f32::INFINITY,
                1 => rng.random_range(0.1f32..0.3),
                2 => rng.random_range(2.5f32..4.0),
                _ => 0.9 + 0.5 * ((i % w) as f32 / 13.0).sin() + rng.random_range(0.0..0.002),
            })
            .collect();
        let zpatch: Vec<f32> = zmin
            .iter()
            .map(|z| z - rng.random_range(0.0f32..0.03))
            .collect();
        let (near, far, inv) = (0.3, 2.5, 200.0);
        let vbox = VoxelBox::new(&rx[3..90], &ry, near, far, inv).unwrap();
        for dense in [false, true] {
            let sweep = Sweep {
                zmin: &zmin,
                zpatch: &zpatch,
                ray_x: &rx,
                ray_y: &ry,
                w,
                u0: 3,
                u1: 90,
                near,
                far,
                margin: 0.02,
                inv,
                vbox,
                dense,
            };
            let (mut a, mut b) = (LiveBand::default(), LiveBand::default());
            // twice: a band's second pass starts from a cleared bitset
            for rows in [5..58, 0..h] {
                sweep.run(rows.clone(), &mut a);
                sweep.run_any(rows.clone(), &mut b);
                assert_eq!(a.keep(), b.keep());
                assert_eq!(a.dense(), b.dense());
                assert!(!a.escaped() && !b.escaped());
                // every passing pixel, from the tests' definition
                let passing: Vec<u32> = rows
                    .flat_map(|v| (3..90).map(move |u| v * w + u))
                    .filter(|&i| {
                        let z = zmin[i];
                        z >= near && z <= far && z <= zpatch[i] + 0.02
                    })
                    .map(|i| i as u32)
                    .collect();
                assert!(
                    passing.len() > 1000 && a.keep().len() < passing.len(),
                    "{} passing, {} kept",
                    passing.len(),
                    a.keep().len()
                );
                if dense {
                    assert_eq!(a.dense(), &passing[..]);
                } else {
                    assert!(a.dense().is_empty());
                }
            }
        }
    }

    #[test]
    fn the_box_holds_every_point_the_depth_test_passes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut checked = 0;
        for case in 0..300 {
            let rays = |rng: &mut rand_chacha::ChaCha8Rng, n: usize| -> Vec<f32> {
                let (a, b) = (
                    rng.random_range(-1.2f32..0.3),
                    rng.random_range(-0.3f32..1.2),
                );
                (0..n)
                    .map(|i| a + (b - a) * i as f32 / (n - 1) as f32)
                    .collect()
            };
            let (rx, ry) = (rays(&mut rng, 64), rays(&mut rng, 48));
            let near = rng.random_range(0.05f32..0.6);
            let far = near + rng.random_range(0.01f32..4.0);
            let inv = 1.0 / [0.005f32, 0.003, 0.01][case % 3];
            // too large a box takes the general path
            let Some(b) = VoxelBox::new(&rx, &ry, near, far, inv) else {
                continue;
            };
            checked += 1;
            let mut zs: Vec<f32> = (0..50).map(|_| rng.random_range(near..=far)).collect();
            zs.extend([near, far]);
            for &z in &zs {
                for &x in &rx {
                    for &y in [ry[0], ry[ry.len() - 1], ry[7]].iter() {
                        let c = (
                            floor_i32((x * z) * inv) - b.origin.0,
                            floor_i32((y * z) * inv) - b.origin.1,
                            floor_i32(z * inv) - b.origin.2,
                        );
                        assert!(
                            c.0 >= 1 && c.1 >= 1 && c.2 >= 1,
                            "case {case}: {c:?} at the low side"
                        );
                        assert!(
                            (c.0 as u32) < b.n.0 - 1
                                && (c.1 as u32) < b.n.1 - 1
                                && (c.2 as u32) < b.n.2 - 1,
                            "case {case}: {c:?} beyond {:?}",
                            b.n
                        );
                        let code = brick_code(c.0 as u32, c.1 as u32, c.2 as u32, b.nb);
                        assert!((code >> 6) < b.sentinel >> 6);
                    }
                }
            }
        }
        assert!(checked > 100, "{checked} boxes");
        // rays that are not finite, and a box too large, take the general path
        assert!(VoxelBox::new(&[f32::NAN, 0.1], &[0.0], 0.1, 1.0, 200.0).is_none());
        assert!(VoxelBox::new(&[-1.0, 1.0], &[-1.0, 1.0], 0.1, 3.0, 1e4).is_none());
        assert!(VoxelBox::new(&[], &[0.0], 0.1, 3.0, 200.0).is_none());
        // a box beyond 2^29 voxels from the camera (a range of thousands of
        // km) too: the sweep's fast floor clamps at 2^30
        assert!(VoxelBox::new(&[-1e-6, 1e-6], &[-1e-6, 1e-6], 6.0e6, 6.0e6 + 0.5, 200.0).is_none());
        assert!(VoxelBox::new(&[-1e-6, 1e-6], &[-1e-6, 1e-6], 2.0e6, 2.0e6 + 0.5, 200.0).is_some());
        // both built-in cameras take the fused pass
        for name in crate::camera::builtin_profile_names() {
            let p = crate::camera::builtin_profile(name).unwrap();
            let c = p.processing();
            let un = crate::camera::DepthUnprojector::new(p.intrinsics, p.depth_range);
            let (rx, ry) = un.rays();
            let b = VoxelBox::new(rx, ry, c.near_m, c.far_m, 1.0 / c.voxel_m);
            assert!(b.is_some_and(|b| b.words > 1000), "{name}: {b:?}");
        }
    }
}
