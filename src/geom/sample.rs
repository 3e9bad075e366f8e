//! Downsampling: voxel grid (first point per voxel, iDP3's rule), uniform
//! sampling to exactly N points (zero padding when short, iDP3's rule) and
//! farthest-point sampling.

use glam::Vec3;
use rand::Rng;

use super::{GeomError, PointCloud};

/// Occupancy grids larger than this many cells use a hash set instead of a bitset.
const MAX_BITSET_CELLS: u64 = 1 << 27;

/// Voxel-grid downsampler keeping the FIRST point (in input order) of every
/// occupied voxel, iDP3's rule. Voxels are the cells `floor(p / size)`, so
/// the grid is anchored at the frame origin, not at the cloud's minimum;
/// output keeps input order. Non-finite points are dropped.
///
/// The occupancy bitset is kept between calls and only the bits that were
/// set are cleared afterwards, so a downsampler reused per frame does not
/// allocate once warmed up.
#[derive(Debug, Default)]
pub struct VoxelDownsampler {
    keys: rustc_hash::FxHashSet<(i32, i32, i32)>,
    halves: [Occupancy; 2],
}

/// Inputs at least this large are split in two for [`VoxelDownsampler::downsample_par`].
const PAR_MIN_POINTS: usize = 20_000;

/// The first-per-voxel survivors of one slice of points, with the
/// occupancy bitset of its bounding box kept until [`Occupancy::clear`].
#[derive(Debug, Default)]
struct Occupancy {
    bits: Vec<u64>,
    set_words: Vec<usize>,
    /// Indices (into the slice) of the first point of each voxel, in order.
    keep: Vec<u32>,
    /// Linear cell per point (u32::MAX: non-finite).
    cells: Vec<u32>,
    origin: (i32, i32, i32),
    n: (u32, u32, u32),
}

impl Occupancy {
    /// Linear cell of `p` in this box, or `None` outside it (or non-finite).
    #[inline(always)]
    fn cell(&self, p: Vec3, inv: f32) -> Option<u32> {
        let cx = floor_i32(p.x * inv).wrapping_sub(self.origin.0) as u32;
        let cy = floor_i32(p.y * inv).wrapping_sub(self.origin.1) as u32;
        let cz = floor_i32(p.z * inv).wrapping_sub(self.origin.2) as u32;
        (p.is_finite() && cx < self.n.0 && cy < self.n.1 && cz < self.n.2)
            .then(|| (cz * self.n.1 + cy) * self.n.0 + cx)
    }

    /// Marks the voxels of `pts` and keeps the first point of each;
    /// `false` when the bounding box is too large for a bitset.
    fn first(&mut self, pts: &[Vec3], inv: f32) -> bool {
        self.keep.clear();
        let mut it = pts.iter().filter(|p| p.is_finite());
        let Some(first) = it.next() else {
            self.n = (0, 0, 0);
            return true;
        };
        let (lo, hi) = it.fold((*first, *first), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
        let c = |v: f32| floor_i32(v * inv) as i64;
        let (x0, y0, z0) = (c(lo.x), c(lo.y), c(lo.z));
        let (nx, ny, nz) = (c(hi.x) - x0 + 1, c(hi.y) - y0 + 1, c(hi.z) - z0 + 1);
        let cells = (nx as u64)
            .saturating_mul(ny as u64)
            .saturating_mul(nz as u64);
        if cells > MAX_BITSET_CELLS {
            return false;
        }
        self.origin = (x0 as i32, y0 as i32, z0 as i32);
        self.n = (nx as u32, ny as u32, nz as u32);
        let words = cells.div_ceil(64) as usize;
        if self.bits.len() < words {
            self.bits.resize(words, 0);
        }
        // pass 1 (vectorisable): linear cell per point, u32::MAX for non-finite
        // points; x fastest, so neighbouring pixels along a row share words
        let (ox, oy, oz) = self.origin;
        let (nx, ny) = (self.n.0, self.n.1);
        self.cells.clear();
        self.cells.extend(pts.iter().map(|p| {
            let cx = floor_i32(p.x * inv).wrapping_sub(ox) as u32;
            let cy = floor_i32(p.y * inv).wrapping_sub(oy) as u32;
            let cz = floor_i32(p.z * inv).wrapping_sub(oz) as u32;
            let idx = cz
                .wrapping_mul(ny)
                .wrapping_add(cy)
                .wrapping_mul(nx)
                .wrapping_add(cx);
            if p.is_finite() { idx } else { u32::MAX }
        }));
        for (i, &cell) in self.cells.iter().enumerate() {
            if cell == u32::MAX {
                continue;
            }
            let (w, b) = ((cell >> 6) as usize, 1u64 << (cell & 63));
            let word = &mut self.bits[w];
            if *word & b == 0 {
                if *word == 0 {
                    self.set_words.push(w);
                }
                *word |= b;
                self.keep.push(i as u32);
            }
        }
        true
    }

    /// Whether `p`'s voxel is marked.
    fn contains(&self, p: Vec3, inv: f32) -> bool {
        self.cell(p, inv)
            .is_some_and(|c| self.bits[(c >> 6) as usize] & (1u64 << (c & 63)) != 0)
    }

    fn clear(&mut self) {
        for &w in &self.set_words {
            self.bits[w] = 0;
        }
        self.set_words.clear();
    }
}

impl VoxelDownsampler {
    /// A downsampler with empty scratch space.
    pub fn new() -> Self {
        Self::default()
    }

    /// Downsamples `input` with cubic voxels of `size` metres into `out`
    /// (cleared first; colours follow the kept points).
    pub fn downsample(
        &mut self,
        input: &PointCloud,
        size: f32,
        out: &mut PointCloud,
    ) -> Result<(), GeomError> {
        if !(size.is_finite() && size > 0.0) {
            return Err(GeomError::InvalidArgument {
                name: "voxel size",
                why: format!("must be > 0 m, got {size}"),
            });
        }
        out.clear();
        match (&input.rgb, &out.rgb) {
            (Some(_), None) => out.rgb = Some(Vec::with_capacity(input.len())),
            (None, Some(_)) => out.rgb = None,
            _ => {}
        }
        let inv = 1.0 / size;
        let cell = |p: Vec3| voxel_cell(p, inv);
        let occ = &mut self.halves[0];
        if occ.first(&input.xyz, inv) {
            out.xyz
                .extend(occ.keep.iter().map(|&i| input.xyz[i as usize]));
            if let (Some(oc), Some(ic)) = (out.rgb.as_mut(), input.rgb.as_ref()) {
                oc.extend(occ.keep.iter().map(|&i| ic[i as usize]));
            }
            occ.clear();
        } else {
            self.keys.clear();
            for (i, p) in input.xyz.iter().enumerate() {
                if p.is_finite() && self.keys.insert(cell(*p)) {
                    out.xyz.push(*p);
                    if let (Some(oc), Some(ic)) = (out.rgb.as_mut(), input.rgb.as_ref()) {
                        oc.push(ic[i]);
                    }
                }
            }
        }
        Ok(())
    }
}

impl VoxelDownsampler {
    /// [`Self::downsample`] on two threads (rayon): the first half and the
    /// second half of `input` find their first point per voxel at once, then
    /// the second half's survivors whose voxel the first half already holds
    /// are dropped. The result is the same, bit for bit, as the serial one.
    pub fn downsample_par(
        &mut self,
        input: &PointCloud,
        size: f32,
        out: &mut PointCloud,
    ) -> Result<(), GeomError> {
        if input.len() < PAR_MIN_POINTS || !(size.is_finite() && size > 0.0) {
            return self.downsample(input, size, out);
        }
        let inv = 1.0 / size;
        let half = input.len() / 2;
        let (a, b) = input.xyz.split_at(half);
        let [oa, ob] = &mut self.halves;
        let (ra, rb) = rayon::join(|| oa.first(a, inv), || ob.first(b, inv));
        if !(ra && rb) {
            oa.clear();
            ob.clear();
            return self.downsample(input, size, out);
        }
        let oa_ref = &*oa;
        ob.keep.retain(|&j| !oa_ref.contains(b[j as usize], inv));
        out.clear();
        match (&input.rgb, &out.rgb) {
            (Some(_), None) => out.rgb = Some(Vec::with_capacity(oa.keep.len() + ob.keep.len())),
            (None, Some(_)) => out.rgb = None,
            _ => {}
        }
        out.xyz.extend(oa.keep.iter().map(|&i| a[i as usize]));
        out.xyz.extend(ob.keep.iter().map(|&j| b[j as usize]));
        if let (Some(oc), Some(ic)) = (out.rgb.as_mut(), input.rgb.as_ref()) {
            oc.extend(oa.keep.iter().map(|&i| ic[i as usize]));
            oc.extend(ob.keep.iter().map(|&j| ic[half + j as usize]));
        }
        oa.clear();
        ob.clear();
        Ok(())
    }
}

/// The voxel cell `floor(p · inv)` of `p` (`inv`: 1 / voxel edge, as
/// [`VoxelDownsampler`] computes it; saturating), so other code can key
/// points by exactly the voxels the downsampler uses.
#[inline(always)]
pub(crate) fn voxel_cell(p: Vec3, inv: f32) -> (i32, i32, i32) {
    (
        floor_i32(p.x * inv),
        floor_i32(p.y * inv),
        floor_i32(p.z * inv),
    )
}

/// `floor(x)` as `i32` (saturating), without the libm call that `f32::floor`
/// becomes on baseline x86-64.
#[inline(always)]
pub(crate) fn floor_i32(x: f32) -> i32 {
    let t = x as i32;
    // wrapping: -inf and x below -2^31 give i32::MAX (as release builds
    // always did) instead of a debug build's overflow panic; callers drop
    // non-finite points and check cells against their box
    t.wrapping_sub((x < t as f32) as i32)
}

/// Largest |x| for which [`floor_i32_fast`] equals [`floor_i32`].
pub(crate) const FAST_FLOOR_LIMIT: f32 = (1u32 << 30) as f32;

/// `floor(x)` as [`floor_i32`] gives it for |x| <= 2^30 (and NaN as
/// -2^30, a larger |x| as ±2^30), without the saturating cast's NaN and
/// range checks, so that a loop of them vectorises.
#[inline(always)]
pub(crate) fn floor_i32_fast(x: f32) -> i32 {
    // not clamp: it keeps a NaN, and the cast below needs a number
    #[allow(clippy::manual_clamp)]
    let c = x.max(-FAST_FLOOR_LIMIT).min(FAST_FLOOR_LIMIT);
    // SAFETY: `c` is finite (max returns the other operand for a NaN) and
    // within ±2^30, so its truncation fits an i32
    let t: i32 = unsafe { c.to_int_unchecked() };
    t - (c < t as f32) as i32
}

/// The entry of [`uniform_sample_order`] that stands for a zero point
/// (origin, black) padding a cloud of fewer than `n` points.
pub const SAMPLE_PAD: usize = usize::MAX;

/// The order in which [`uniform_sample_exact`] takes a cloud of `m` points
/// into `n`, into `order` (cleared first): `n` entries, each an input index
/// below `m` or [`SAMPLE_PAD`]. It draws from `rng` exactly as
/// `uniform_sample_exact` does, so a caller that can make the chosen points
/// itself (the live path back-projects only the chosen pixels) gets the
/// same points in the same order.
pub fn uniform_sample_order<R: Rng + ?Sized>(
    m: usize,
    n: usize,
    rng: &mut R,
    order: &mut Vec<usize>,
) {
    order.clear();
    order.extend(0..m);
    if m >= n {
        // partial Fisher-Yates: the first n entries become a uniform random n-subset in random order
        for i in 0..n {
            let j = rng.random_range(i..m);
            order.swap(i, j);
        }
        order.truncate(n);
    } else {
        // all points, then the padding, shuffled together
        order.resize(n, SAMPLE_PAD);
        for i in (1..n).rev() {
            let j = rng.random_range(0..=i);
            order.swap(i, j);
        }
    }
}

/// Samples exactly `n` points from `input` into `out`, iDP3's rule: with at
/// least `n` points, a uniform random choice of `n` distinct points;
/// with fewer, all points followed by zero points (origin, black) up to `n`;
/// then the result is shuffled. `scratch` holds indices between calls.
/// `out` has colours when `input` has.
pub fn uniform_sample_exact<R: Rng + ?Sized>(
    input: &PointCloud,
    n: usize,
    rng: &mut R,
    scratch: &mut Vec<usize>,
    out: &mut PointCloud,
) {
    uniform_sample_order(input.len(), n, rng, scratch);
    out.xyz.clear();
    out.xyz.extend(
        scratch
            .iter()
            .map(|&i| input.xyz.get(i).copied().unwrap_or(Vec3::ZERO)),
    );
    match &input.rgb {
        Some(c) => {
            let oc = out.rgb.get_or_insert_with(Vec::new);
            oc.clear();
            oc.extend(
                scratch
                    .iter()
                    .map(|&i| c.get(i).copied().unwrap_or([0, 0, 0])),
            );
        }
        None => out.rgb = None,
    }
}

/// Farthest-point sampling: `k` indices into `points`, starting at
/// `start`, each next index the point farthest (Euclidean) from those chosen
/// so far; ties go to the lowest index. Returns all indices when `k >= len`.
pub fn farthest_point_indices(
    points: &[Vec3],
    k: usize,
    start: usize,
) -> Result<Vec<usize>, GeomError> {
    let n = points.len();
    if n == 0 || k == 0 {
        return Ok(Vec::new());
    }
    if start >= n {
        return Err(GeomError::InvalidArgument {
            name: "start",
            why: format!("index {start} >= {n} points"),
        });
    }
    let k = k.min(n);
    let mut chosen = Vec::with_capacity(k);
    let mut dist = vec![f32::INFINITY; n];
    let mut cur = start;
    for _ in 0..k {
        chosen.push(cur);
        let c = points[cur];
        let mut best = (0usize, -1.0f32);
        for (i, (p, d)) in points.iter().zip(dist.iter_mut()).enumerate() {
            let dd = p.distance_squared(c);
            if dd < *d {
                *d = dd;
            }
            if *d > best.1 {
                best = (i, *d);
            }
        }
        cur = best.0;
    }
    Ok(chosen)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fast_floor_is_the_floor_within_its_limit_and_a_number_beyond() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        use rand::SeedableRng;
        let mut xs: Vec<f32> = (0..20_000)
            .map(|i| {
                let m = [1.0f32, 300.0, 1e5, 1e9][i % 4];
                rng.random_range(-m..m)
            })
            .collect();
        // integers, their neighbours, and both limits
        for v in [
            0.0f32,
            1.0,
            -1.0,
            2.5,
            -2.5,
            1e-30,
            -1e-30,
            FAST_FLOOR_LIMIT,
            -FAST_FLOOR_LIMIT,
        ] {
            xs.extend([
                v,
                f32::from_bits(v.to_bits() + 1),
                f32::from_bits(v.to_bits().wrapping_sub(1)),
            ]);
        }
        for &x in xs.iter().filter(|x| x.abs() <= FAST_FLOOR_LIMIT) {
            assert_eq!(floor_i32_fast(x), floor_i32(x), "{x}");
            assert_eq!(floor_i32(x) as f64, (x as f64).floor(), "{x}");
        }
        let limit = FAST_FLOOR_LIMIT as i32;
        for (x, want) in [
            (f32::NAN, -limit),
            (f32::INFINITY, limit),
            (f32::NEG_INFINITY, -limit),
            (3e9, limit),
            (-3e9, -limit),
        ] {
            assert_eq!(floor_i32_fast(x), want, "{x}");
        }
        // the general floor wraps instead of panicking on -inf
        assert_eq!(floor_i32(f32::NEG_INFINITY), i32::MAX);
    }
}
