//! The static environment of a [`super::CameraAwareProcessor`] made ready
//! for a run of frames from one camera pose (an exterior camera on a base
//! that holds still for a whole demo).
//!
//! The processor's prefix cache already knows which environment points
//! survive the camera-aware steps against the environment alone (its
//! candidates). A frame's objects and robot can only hide some of them,
//! and only where they lower the z-buffer. So, once per pose, this keeps:
//!
//! - the candidates that also pass the near/far crop, with their pixels,
//!   points and colours (their *positions* are their ranks, ascending input
//!   order), and the same list ordered by pixel;
//! - a working copy of the environment's own z-buffer image (the prefix
//!   cache keeps the pristine one);
//! - the candidates' voxel cells (the downsampler's `floor(p / edge)` in the
//!   optical frame): one group per cell, its members in order, the first one
//!   (the *leader*) being what the voxel grid keeps when nothing is hidden.
//!
//! Per frame, only the 16-pixel tiles the dynamic points wrote into (grown
//! by the patch radius) are re-filtered, and only the candidates in them
//! are re-tested. A hidden
//! leader's voxel passes to the next visible member of its group, or is
//! vacated; a dynamic point keeps its voxel only when no visible candidate
//! holds it. The result equals the full computation over every point, bit
//! for bit (the processor's tests compare the two).

use glam::Vec3;

use super::process::depth_min;
use crate::geom::{PointCloud, Rgb, voxel_cell};

/// A rectangle of pixels `[u0, u1) × [v0, v1)`, possibly empty.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Span {
    /// First column.
    pub u0: usize,
    /// One past the last column.
    pub u1: usize,
    /// First row.
    pub v0: usize,
    /// One past the last row.
    pub v1: usize,
}

impl Span {
    /// Grown by `r` pixels on every side, within a `w × h` image.
    fn dilate(self, r: usize, w: usize, h: usize) -> Span {
        Span {
            u0: self.u0.saturating_sub(r),
            u1: (self.u1 + r).min(w),
            v0: self.v0.saturating_sub(r),
            v1: (self.v1 + r).min(h),
        }
    }
}

/// Edge of the tiles the frame's touched pixels are marked in (pixels).
const TILE: usize = 16;

/// The tiles of the image that a frame's dynamic points wrote into.
#[derive(Debug, Default)]
pub(super) struct TileMarks {
    /// Tiles per row.
    tw: usize,
    marks: Vec<bool>,
    /// The marked tiles, for clearing.
    list: Vec<u32>,
}

impl TileMarks {
    fn reset(&mut self, w: usize, h: usize) {
        self.tw = w.div_ceil(TILE);
        self.marks.clear();
        self.marks.resize(self.tw * h.div_ceil(TILE), false);
        self.list.clear();
    }

    /// Marks the tiles of `[u0, u1) × [v0, v1)` (non-empty, in the image).
    #[inline(always)]
    pub fn mark(&mut self, u0: usize, u1: usize, v0: usize, v1: usize) {
        for ty in v0 / TILE..=(v1 - 1) / TILE {
            for tx in u0 / TILE..=(u1 - 1) / TILE {
                let t = ty * self.tw + tx;
                if !self.marks[t] {
                    self.marks[t] = true;
                    self.list.push(t as u32);
                }
            }
        }
    }
}

/// Voxel cells packed into one key: 21 bits per axis, offset by 2^20.
const KEY_OFFSET: i64 = 1 << 20;

/// Largest cell coordinate (absolute) a key holds exactly.
pub(super) const MAX_KEY_CELL: f64 = (KEY_OFFSET - 2) as f64;

/// The packed key of `p`'s voxel (`inv`: 1 / voxel edge); exact while every
/// cell coordinate is within [`MAX_KEY_CELL`].
#[inline(always)]
fn cell_key(p: Vec3, inv: f32) -> u64 {
    pack(voxel_cell(p, inv))
}

/// The packed key of voxel cell `(x, y, z)`.
#[inline(always)]
fn pack((x, y, z): (i32, i32, i32)) -> u64 {
    let c = |v: i32| ((v as i64 + KEY_OFFSET) as u64) & 0x1F_FFFF;
    (c(x) << 42) | (c(y) << 21) | c(z)
}

/// Voxels per block edge of a [`BlockSet`].
const BLOCK_SHIFT: i32 = 2;

/// Blocks of `4³` voxels holding at least one of a cloud's points: a
/// bitset over the cloud's bounding box of blocks (a 2.5 m × 2.3 m × 1.5 m
/// view at 5 mm voxels: 2 cm blocks, 170 KB).
#[derive(Debug, Default)]
struct BlockSet {
    bits: Vec<u64>,
    origin: (i32, i32, i32),
    n: (u32, u32, u32),
}

impl BlockSet {
    /// The blocks of `pts` (`inv`: 1 / voxel edge); an empty set for no points.
    fn build(&mut self, pts: &[Vec3], inv: f32) {
        self.bits.clear();
        self.n = (0, 0, 0);
        let block = |p: &Vec3| {
            let (x, y, z) = voxel_cell(*p, inv);
            (x >> BLOCK_SHIFT, y >> BLOCK_SHIFT, z >> BLOCK_SHIFT)
        };
        let Some(first) = pts.first().map(block) else {
            return;
        };
        let (lo, hi) = pts.iter().map(block).fold((first, first), |(lo, hi), b| {
            (
                (lo.0.min(b.0), lo.1.min(b.1), lo.2.min(b.2)),
                (hi.0.max(b.0), hi.1.max(b.1), hi.2.max(b.2)),
            )
        });
        self.origin = lo;
        self.n = (
            (hi.0 - lo.0 + 1) as u32,
            (hi.1 - lo.1 + 1) as u32,
            (hi.2 - lo.2 + 1) as u32,
        );
        let cells = self.n.0 as usize * self.n.1 as usize * self.n.2 as usize;
        self.bits.resize(cells.div_ceil(64), 0);
        for p in pts {
            if let Some(i) = self.index(block(p)) {
                self.bits[i >> 6] |= 1 << (i & 63);
            }
        }
    }

    #[inline(always)]
    fn index(&self, (x, y, z): (i32, i32, i32)) -> Option<usize> {
        let bx = x.wrapping_sub(self.origin.0) as u32;
        let by = y.wrapping_sub(self.origin.1) as u32;
        let bz = z.wrapping_sub(self.origin.2) as u32;
        (bx < self.n.0 && by < self.n.1 && bz < self.n.2).then(|| {
            (bz as usize * self.n.1 as usize + by as usize) * self.n.0 as usize + bx as usize
        })
    }

    /// Whether voxel `cell`'s block holds a point.
    #[inline(always)]
    fn contains(&self, (x, y, z): (i32, i32, i32)) -> bool {
        self.index((x >> BLOCK_SHIFT, y >> BLOCK_SHIFT, z >> BLOCK_SHIFT))
            .is_some_and(|i| self.bits[i >> 6] & (1 << (i & 63)) != 0)
    }
}

/// Free slot of a [`CellMap`] (no packed key reaches it).
const FREE: u64 = u64::MAX;

/// Open-addressing map from packed voxel keys to a `u32` (linear probing,
/// at most half full).
#[derive(Debug, Default)]
struct CellMap {
    keys: Vec<u64>,
    vals: Vec<u32>,
    /// `64 - log2(keys.len())`.
    shift: u32,
}

impl CellMap {
    /// Empties the map and sizes it for `n` keys.
    fn reset(&mut self, n: usize) {
        let slots = (2 * n).next_power_of_two().max(64);
        self.keys.clear();
        self.keys.resize(slots, FREE);
        self.vals.resize(slots, 0);
        self.shift = 64 - slots.trailing_zeros();
    }

    /// The slot holding `key`, or the free slot where it would go.
    #[inline(always)]
    fn slot(&self, key: u64) -> usize {
        let mask = self.keys.len() - 1;
        let mut s = (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> self.shift) as usize;
        loop {
            let k = self.keys[s];
            if k == key || k == FREE {
                return s;
            }
            s = (s + 1) & mask;
        }
    }

    /// The value of `key`.
    #[inline(always)]
    fn get(&self, key: u64) -> Option<u32> {
        let s = self.slot(key);
        (self.keys[s] == key).then(|| self.vals[s])
    }

    /// Inserts `key → val` unless `key` is there; `Err` with its value then.
    #[inline(always)]
    fn insert(&mut self, key: u64, val: u32) -> Result<(), u32> {
        let s = self.slot(key);
        if self.keys[s] == key {
            return Err(self.vals[s]);
        }
        self.keys[s] = key;
        self.vals[s] = val;
        Ok(())
    }
}

/// What [`StaticEnv::build`] reads off the processor's prefix cache.
pub(super) struct PrefixView<'a> {
    /// The frame's input points (the prefix first).
    pub xyz: &'a [Vec3],
    /// Their colours, if any.
    pub rgb: Option<&'a [Rgb]>,
    /// Prefix points that pass the crop, the fill and the z-buffer against
    /// the prefix alone (ascending).
    pub candidates: &'a [u32],
    /// Pixel of every prefix point.
    pub pixel: &'a [u32],
    /// The prefix's own z-buffer image.
    pub zmin: &'a [f32],
}

/// One camera pose's environment, ready for many frames (module docs).
#[derive(Debug, Default)]
pub(super) struct StaticEnv {
    w: usize,
    h: usize,
    r: usize,
    margin: f32,
    inv: f32,
    /// Per position: input index, pixel, point, colour.
    idx: Vec<u32>,
    px: Vec<u32>,
    xyz: Vec<Vec3>,
    rgb: Vec<Rgb>,
    /// Positions ordered by pixel, with their pixels and depths.
    by_px: Vec<u32>,
    by_px_px: Vec<u32>,
    by_px_z: Vec<f32>,
    /// Per pixel `i`, the first entry of `by_px_px` at pixel `i` or after
    /// (`w × h + 1` entries): a dirty run's candidates are found without a search.
    px_start: Vec<u32>,
    /// The frame's z-buffer image (equal to the prefix's own outside `dirty`) and
    /// patch minimum (the frame's inside `dirty`; outside, whatever an
    /// earlier frame left: nothing reads it there, since every dynamic
    /// point's pixel and every candidate re-tested lies inside).
    zmin: Vec<f32>,
    zpatch: Vec<f32>,
    /// The grown runs of tiles the last frame wrote.
    dirty: Vec<Span>,
    tiles: TileMarks,
    /// Voxel group of each position; members of group `g` are
    /// `members[group_start[g]..group_start[g + 1]]` (ascending), the first
    /// being its leader; `leaders[g]` repeats it.
    group_of: Vec<u32>,
    group_start: Vec<u32>,
    members: Vec<u32>,
    leaders: Vec<u32>,
    /// The leaders' points and colours, in group order.
    leader_xyz: Vec<Vec3>,
    leader_rgb: Vec<Rgb>,
    /// Packed voxel key → group.
    cells: CellMap,
    /// Blocks of `BLOCK³` voxels that hold a candidate: most dynamic
    /// points (the robot in the air) are told apart here, without the
    /// table's cache misses.
    blocks: BlockSet,
    /// Per frame: hidden positions (sorted) and their bits.
    hidden: Vec<u32>,
    hidden_bits: Vec<u64>,
    /// Per frame: groups with no visible member, and their bits.
    vacated: Vec<u32>,
    vacated_bits: Vec<u64>,
    /// Per frame: positions that hold a hidden leader's voxel (sorted).
    replaced: Vec<u32>,
    /// Per frame: groups whose leader is hidden (ascending).
    hidden_groups: Vec<u32>,
    /// Per frame: voxels the dynamic points took.
    dyn_cells: CellMap,
}

/// `dst` becomes `src` at `idx`.
fn gather<T: Copy>(dst: &mut Vec<T>, src: &[T], idx: &[u32]) {
    dst.clear();
    dst.extend(idx.iter().map(|&i| src[i as usize]));
}

#[inline(always)]
fn bit(bits: &[u64], i: u32) -> bool {
    bits[(i >> 6) as usize] & (1 << (i & 63)) != 0
}

#[inline(always)]
fn set_bit(bits: &mut [u64], i: u32) {
    bits[(i >> 6) as usize] |= 1 << (i & 63);
}

/// Parameters of [`StaticEnv::build`]: image size, patch radius, z-buffer
/// margin (m), near/far crop (m) and voxel edge (m).
pub(super) struct Geometry {
    pub w: usize,
    pub h: usize,
    pub r: usize,
    pub margin: f32,
    pub near: f32,
    pub far: f32,
    pub voxel_m: f32,
}

impl StaticEnv {
    /// Prepares the environment of `view`.
    pub fn build(&mut self, view: &PrefixView, g: &Geometry) {
        let (w, h) = (g.w, g.h);
        self.w = w;
        self.h = h;
        self.r = g.r;
        self.margin = g.margin;
        self.inv = 1.0 / g.voxel_m;
        self.idx.clear();
        self.idx
            .extend(view.candidates.iter().copied().filter(|&j| {
                let z = view.xyz[j as usize].z;
                z >= g.near && z <= g.far
            }));
        gather(&mut self.px, view.pixel, &self.idx);
        gather(&mut self.xyz, view.xyz, &self.idx);
        self.rgb.clear();
        let grey = [128, 128, 128];
        self.rgb.extend(
            self.idx
                .iter()
                .map(|&j| view.rgb.map_or(grey, |c| c[j as usize])),
        );
        let n = self.idx.len();
        // by pixel (ties by position: deterministic)
        self.by_px.clear();
        self.by_px.extend(0..n as u32);
        let px = &self.px;
        self.by_px.sort_unstable_by_key(|&p| (px[p as usize], p));
        gather(&mut self.by_px_px, px, &self.by_px);
        self.by_px_z.clear();
        self.by_px_z
            .extend(self.by_px.iter().map(|&p| self.xyz[p as usize].z));
        self.px_start.clear();
        self.px_start.resize(w * h + 1, 0);
        for &q in &self.by_px_px {
            // pixels past the image are never in a dirty run
            if let Some(c) = self.px_start.get_mut(q as usize + 1) {
                *c += 1;
            }
        }
        for i in 0..w * h {
            self.px_start[i + 1] += self.px_start[i];
        }
        // images
        self.zmin.clear();
        self.zmin.extend_from_slice(view.zmin);
        // only ever read where a frame computed it
        self.zpatch.clear();
        self.zpatch.resize(w * h, f32::INFINITY);
        self.dirty.clear();
        self.tiles.reset(w, h);
        // voxel groups in order of their leaders
        self.cells.reset(n);
        self.blocks.build(&self.xyz, self.inv);
        self.group_of.clear();
        self.leaders.clear();
        for (p, q) in self.xyz.iter().enumerate() {
            let next = self.leaders.len() as u32;
            match self.cells.insert(cell_key(*q, self.inv), next) {
                Ok(()) => {
                    self.leaders.push(p as u32);
                    self.group_of.push(next);
                }
                Err(g) => self.group_of.push(g),
            }
        }
        let groups = self.leaders.len();
        gather(&mut self.leader_xyz, &self.xyz, &self.leaders);
        gather(&mut self.leader_rgb, &self.rgb, &self.leaders);
        self.group_start.clear();
        self.group_start.resize(groups + 1, 0);
        for &g in &self.group_of {
            self.group_start[g as usize + 1] += 1;
        }
        for g in 0..groups {
            self.group_start[g + 1] += self.group_start[g];
        }
        self.members.clear();
        self.members.resize(n, 0);
        let mut fill: Vec<u32> = self.group_start[..groups].to_vec();
        for (p, &g) in self.group_of.iter().enumerate() {
            let f = &mut fill[g as usize];
            self.members[*f as usize] = p as u32;
            *f += 1;
        }
        self.hidden.clear();
        self.hidden_bits.clear();
        self.hidden_bits.resize(n.div_ceil(64), 0);
        self.vacated.clear();
        self.vacated_bits.clear();
        self.vacated_bits.resize(groups.div_ceil(64), 0);
    }

    /// Starts a frame: the z-buffer image back to the environment's own
    /// (`zmin0`, the image [`Self::build`] was given); returns the z-buffer
    /// image for the frame's dynamic points to be splatted into, and the
    /// tiles to mark where they write.
    pub fn begin_frame(&mut self, zmin0: &[f32]) -> (&mut [f32], &mut TileMarks) {
        for d in self.dirty.drain(..) {
            for v in d.v0..d.v1 {
                let row = v * self.w;
                let (a, b) = (row + d.u0, row + d.u1);
                self.zmin[a..b].copy_from_slice(&zmin0[a..b]);
            }
        }
        (&mut self.zmin, &mut self.tiles)
    }

    /// After the dynamic points were splatted (marking their tiles): the
    /// patch minimum around the marked tiles and the candidates it now
    /// hides. Returns the frame's patch minimum, valid at every pixel a
    /// dynamic point fell in.
    pub fn update(&mut self, zrow: &mut [f32]) -> &[f32] {
        let (w, h, r) = (self.w, self.h, self.r);
        let tw = self.tiles.tw;
        // each row of tiles: its runs of marked tiles, grown by the patch
        for (ty, row) in self.tiles.marks.chunks(tw.max(1)).enumerate() {
            let mut tx = 0;
            while tx < row.len() {
                if !row[tx] {
                    tx += 1;
                    continue;
                }
                let start = tx;
                while tx < row.len() && row[tx] {
                    tx += 1;
                }
                let run = Span {
                    u0: start * TILE,
                    u1: (tx * TILE).min(w),
                    v0: ty * TILE,
                    v1: ((ty + 1) * TILE).min(h),
                };
                self.dirty.push(run.dilate(r, w, h));
            }
        }
        for &t in &self.tiles.list {
            self.tiles.marks[t as usize] = false;
        }
        self.tiles.list.clear();
        for out in &self.dirty {
            patch_min_rect(&self.zmin, zrow, &mut self.zpatch, w, h, r, *out);
        }
        // only candidates inside the grown runs can have lost their test
        for out in &self.dirty {
            for v in out.v0..out.v1 {
                let (a, b) = (v * w + out.u0, v * w + out.u1);
                for k in self.px_start[a] as usize..self.px_start[b] as usize {
                    let i = self.by_px_px[k] as usize;
                    if self.by_px_z[k] > self.zpatch[i] + self.margin {
                        set_bit(&mut self.hidden_bits, self.by_px[k]);
                    }
                }
            }
        }
        // the hidden positions in order (grown runs overlap: bits, not a list)
        self.hidden.clear();
        for (i, &word) in self.hidden_bits.iter().enumerate() {
            let mut x = word;
            while x != 0 {
                self.hidden.push((i as u32) << 6 | x.trailing_zeros());
                x &= x - 1;
            }
        }
        &self.zpatch
    }

    /// Appends the input indices of the visible candidates (ascending) to
    /// `index`, and with `dense` their points and colours to it.
    pub fn emit_dense(&self, mut dense: Option<&mut PointCloud>, index: &mut Vec<u32>) {
        let mut from = 0usize;
        for &p in self
            .hidden
            .iter()
            .chain(std::iter::once(&(self.idx.len() as u32)))
        {
            let p = p as usize;
            if let Some(d) = dense.as_deref_mut() {
                d.xyz.extend_from_slice(&self.xyz[from..p]);
                d.rgb
                    .get_or_insert_with(Vec::new)
                    .extend_from_slice(&self.rgb[from..p]);
            }
            index.extend_from_slice(&self.idx[from..p]);
            from = p + 1;
        }
    }

    /// Appends the environment's voxels of this frame (the first visible
    /// candidate of every voxel, ascending) to `voxels`.
    pub fn emit_voxels(&mut self, voxels: &mut PointCloud) {
        self.replaced.clear();
        self.hidden_groups.clear();
        for &p in &self.hidden {
            let g = self.group_of[p as usize];
            if self.leaders[g as usize] != p {
                continue;
            }
            self.hidden_groups.push(g);
            let (a, b) = (
                self.group_start[g as usize] as usize,
                self.group_start[g as usize + 1] as usize,
            );
            match self.members[a..b]
                .iter()
                .find(|&&m| !bit(&self.hidden_bits, m))
            {
                Some(&m) => self.replaced.push(m),
                None => {
                    self.vacated.push(g);
                    set_bit(&mut self.vacated_bits, g);
                }
            }
        }
        // hidden positions ascend, and so do their leaders' groups
        self.replaced.sort_unstable();
        let rgb = voxels.rgb.get_or_insert_with(Vec::new);
        let n = self.leaders.len();
        // the leader the replacement `ri` precedes
        let before = |ri: usize| {
            self.replaced
                .get(ri)
                .map_or(n, |&m| self.leaders.partition_point(|&l| l < m))
        };
        let (mut g, mut hi, mut ri) = (0usize, 0usize, 0usize);
        let mut stop_r = before(0);
        loop {
            // the next hidden leader, or the next replacement, whichever comes first
            let stop_h = self.hidden_groups.get(hi).map_or(n, |&h| h as usize);
            let stop = stop_h.min(stop_r);
            voxels.xyz.extend_from_slice(&self.leader_xyz[g..stop]);
            rgb.extend_from_slice(&self.leader_rgb[g..stop]);
            g = stop;
            if ri < self.replaced.len() && stop_r <= stop_h {
                let m = self.replaced[ri] as usize;
                voxels.xyz.push(self.xyz[m]);
                rgb.push(self.rgb[m]);
                ri += 1;
                stop_r = before(ri);
            } else if hi < self.hidden_groups.len() {
                g += 1;
                hi += 1;
            } else {
                break;
            }
        }
    }

    /// Appends to `voxels` the points of `dynamic` (visible, in order, after
    /// the candidates) whose voxel no visible candidate and no earlier
    /// dynamic point holds.
    pub fn emit_dynamic_voxels(
        &mut self,
        dynamic: &[Vec3],
        dyn_rgb: &[Rgb],
        voxels: &mut PointCloud,
    ) {
        self.dyn_cells.reset(dynamic.len());
        let rgb = voxels.rgb.get_or_insert_with(Vec::new);
        // a point in the previous point's voxel was decided with it
        let mut last = FREE;
        for (p, c) in dynamic.iter().zip(dyn_rgb) {
            let cell = voxel_cell(*p, self.inv);
            let key = pack(cell);
            if key == last {
                continue;
            }
            last = key;
            if self.blocks.contains(cell)
                && let Some(g) = self.cells.get(key)
                && !bit(&self.vacated_bits, g)
            {
                continue;
            }
            if self.dyn_cells.insert(key, 0).is_ok() {
                voxels.xyz.push(*p);
                rgb.push(*c);
            }
        }
    }

    /// Ends a frame: the per-frame marks cleared.
    pub fn end_frame(&mut self) {
        for &p in &self.hidden {
            self.hidden_bits[(p >> 6) as usize] = 0;
        }
        self.hidden.clear();
        for &g in &self.vacated {
            self.vacated_bits[(g >> 6) as usize] = 0;
        }
        self.vacated.clear();
    }

    /// Candidates hidden in this frame, voxels passed on to a later
    /// candidate, voxels vacated (call before [`Self::end_frame`]).
    pub fn frame_counts(&self) -> (usize, usize, usize) {
        (self.hidden.len(), self.replaced.len(), self.vacated.len())
    }
}

/// The patch minimum (half-width `r`) of `src` (`w × h`) recomputed inside
/// `out` only, into `dst` (`row`: scratch). Same values as
/// [`super::process::patch_min`] there.
#[allow(clippy::too_many_arguments)]
fn patch_min_rect(
    src: &[f32],
    row: &mut [f32],
    dst: &mut [f32],
    w: usize,
    h: usize,
    r: usize,
    out: Span,
) {
    let (u0, u1) = (out.u0, out.u1);
    // the rows the columns pass reads
    let (ra, rb) = (out.v0.saturating_sub(r), (out.v1 + r).min(h));
    for v in ra..rb {
        let s = &src[v * w..v * w + w];
        let d = &mut row[v * w + u0..v * w + u1];
        d.copy_from_slice(&s[u0..u1]);
        for k in 1..=r.min(w - 1) {
            // d[u] = min(d[u], s[u - k]) for u >= k
            let a = u0.max(k);
            if a < u1 {
                for (x, y) in d[a - u0..].iter_mut().zip(&s[a - k..u1 - k]) {
                    *x = depth_min(*x, *y);
                }
            }
            // d[u] = min(d[u], s[u + k]) for u + k < w
            let b = u1.min(w - k);
            if b > u0 {
                for (x, y) in d[..b - u0].iter_mut().zip(&s[u0 + k..b + k]) {
                    *x = depth_min(*x, *y);
                }
            }
        }
    }
    for v in out.v0..out.v1 {
        let lo = v.saturating_sub(r);
        let hi = (v + r).min(h - 1);
        let d = &mut dst[v * w + u0..v * w + u1];
        d.copy_from_slice(&row[lo * w + u0..lo * w + u1]);
        for rr in lo + 1..=hi {
            for (x, y) in d.iter_mut().zip(&row[rr * w + u0..rr * w + u1]) {
                *x = depth_min(*x, *y);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The block set holds exactly the `4³`-voxel blocks with a point: every
    /// voxel of the cloud's bounding box and a margin around it, tested
    /// against the blocks computed here by floor division.
    #[test]
    fn block_set_holds_exactly_the_blocks_with_a_point() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let inv = 1.0 / 0.005;
        for case in 0..4 {
            // a sparse cloud, off the origin, uneven extents (some cases negative)
            let o = Vec3::new(-0.3 + 0.2 * case as f32, 0.1, -0.05 * case as f32);
            let ext = Vec3::new(0.21, 0.13, 0.09);
            let pts: Vec<Vec3> = (0..40)
                .map(|_| {
                    o + Vec3::new(
                        rng.random::<f32>() * ext.x,
                        rng.random::<f32>() * ext.y,
                        rng.random::<f32>() * ext.z,
                    )
                })
                .collect();
            let block_of =
                |c: (i32, i32, i32)| (c.0.div_euclid(4), c.1.div_euclid(4), c.2.div_euclid(4));
            let full: std::collections::HashSet<_> =
                pts.iter().map(|p| block_of(voxel_cell(*p, inv))).collect();
            let mut set = BlockSet::default();
            set.build(&pts, inv);
            let lo = voxel_cell(o, inv);
            let hi = voxel_cell(o + ext, inv);
            let mut hits = 0;
            for x in lo.0 - 9..=hi.0 + 9 {
                for y in lo.1 - 9..=hi.1 + 9 {
                    for z in lo.2 - 9..=hi.2 + 9 {
                        let want = full.contains(&block_of((x, y, z)));
                        assert_eq!(
                            set.contains((x, y, z)),
                            want,
                            "case {case}: voxel ({x}, {y}, {z})"
                        );
                        hits += usize::from(want);
                    }
                }
            }
            assert_eq!(hits, full.len() * 64, "case {case}: 64 voxels per block");
        }
        // no points: no blocks
        let mut set = BlockSet::default();
        set.build(&[], inv);
        assert!(!set.contains((0, 0, 0)));
    }
}
