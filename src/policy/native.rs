//! r2rgen's own UNet step: iDP3's FiLM-conditioned 1-D UNet computed in
//! this crate's kernels from the weights of `unet.onnx`, held as IEEE
//! half-precision (float16) or float32.
//!
//! Why: at batch 1 the step is bound by reading its weights (68.8 M
//! parameters, 274 MB as float32, per step), so halving their bytes halves
//! the step where no integer GEMM is involved: activations stay float32,
//! every product is a float32 fused multiply-add of the weight widened from
//! float16, so the answer does not depend on VNNI or any other CPU feature
//! (x86-64 with AVX2, FMA and F16C takes an explicit-SIMD path; every other
//! CPU the portable one, with the same arithmetic up to summation order).
//!
//! The network is the one `tools/idp3_export.py` exports (see its `Unet`):
//! the diffusion-step encoder (sinusoidal embedding, Linear, Mish,
//! Linear), down stages of two residual blocks and a stride-2 convolution
//! (the last without), two middle blocks, up stages that concatenate the
//! skip, run two residual blocks and a stride-2 transposed convolution,
//! then a Conv1d block and a 1×1 convolution. A residual block is Conv1d →
//! GroupNorm → Mish, FiLM (`scale · h + bias` from a Linear of the Mish of
//! the condition), Conv1d → GroupNorm → Mish, plus the input (through a 1×1
//! convolution where the widths differ). The weights are found by the
//! module names the exporter keeps and the GroupNorm parameters by
//! following each convolution's output through the graph; anything in the
//! file that this layout does not account for is refused at load.
//!
//! Layout: activations are channel-major `C × T` (`x[c * T + t]`), as
//! PyTorch's `[C, T]`; the time axis is the action horizon.

use std::collections::HashSet;
use std::path::Path;

use half::f16;

use super::backend::{Backend, check_len};
use super::onnx::{Constant, Graph, NodeProto};
use super::{PolicyError, PolicySpec};

/// How the native UNet stores its weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightFormat {
    /// IEEE binary16, rounded to nearest from the file's float32.
    Float16,
    /// The file's float32 (the reference the float16 path is checked against).
    Float32,
}

/// Weights of one matrix, row-major, each row padded with zeros to a
/// multiple of 8 columns.
enum Weights {
    F16(Vec<f16>),
    F32(Vec<f32>),
}

/// `out (rows × n) = W (rows × cols) · colᵀ + bias`, where `col` holds `n`
/// columns of `cols` values each (time-major): the one product every
/// convolution, transposed convolution and Linear of the UNet reduces to.
struct Matrix {
    rows: usize,
    /// Columns in the file (input channels × kernel taps).
    cols: usize,
    /// Columns as stored (`cols` rounded up to a multiple of 8).
    stride: usize,
    w: Weights,
    bias: Vec<f32>,
}

/// Columns per pass over a block of rows: the block's widened weights
/// (4 × 1024 float32, 16 KB) stay in L1 while every time column uses them.
const CHUNK: usize = 1024;
/// Rows per block.
const BLOCK: usize = 4;
/// Weights below which a product runs on the calling thread: handing it to
/// the pool and waiting costs more than computing it (the 0.7 M-parameter
/// test model's steps took 1.1 ms through the pool, 0.47 ms in onnxruntime).
const POOL_MIN_WEIGHTS: usize = 1 << 16;

impl Matrix {
    /// From a row-major `rows × cols` float32 slice and its bias.
    fn new(rows: usize, cols: usize, w: &[f32], bias: Vec<f32>, format: WeightFormat) -> Self {
        let stride = cols.div_ceil(8) * 8;
        let w = match format {
            WeightFormat::Float16 => {
                let mut v = vec![f16::ZERO; rows * stride];
                for (dst, src) in v.chunks_exact_mut(stride).zip(w.chunks_exact(cols)) {
                    for (d, s) in dst.iter_mut().zip(src) {
                        *d = f16::from_f32(*s);
                    }
                }
                Weights::F16(v)
            }
            WeightFormat::Float32 => {
                let mut v = vec![0.0f32; rows * stride];
                for (dst, src) in v.chunks_exact_mut(stride).zip(w.chunks_exact(cols)) {
                    dst[..cols].copy_from_slice(src);
                }
                Weights::F32(v)
            }
        };
        Self {
            rows,
            cols,
            stride,
            w,
            bias,
        }
    }

    /// Bytes of weights read per application.
    fn weight_bytes(&self) -> usize {
        match &self.w {
            Weights::F16(v) => v.len() * 2,
            Weights::F32(v) => v.len() * 4,
        }
    }

    /// `out[o * n + t] = bias[o] + Σ_j W[o][j] · col[t * stride + j]`;
    /// `col` is `n × stride` with zeros past `cols` in every column.
    fn apply(&self, pool: Option<&rayon::ThreadPool>, col: &[f32], n: usize, out: &mut [f32]) {
        debug_assert_eq!(col.len(), n * self.stride);
        debug_assert_eq!(out.len(), self.rows * n);
        let run = |first_row: usize, out: &mut [f32]| {
            let rows = out.len() / n;
            let mut r = 0;
            while r < rows {
                let b = BLOCK.min(rows - r);
                let o = first_row + r;
                let dst = &mut out[r * n..(r + b) * n];
                for (k, d) in dst.chunks_exact_mut(n).enumerate() {
                    d.fill(self.bias[o + k]);
                }
                let span = o * self.stride..(o + b) * self.stride;
                match &self.w {
                    Weights::F16(w) => kernel::block_f16(&w[span], self.stride, b, col, n, dst),
                    Weights::F32(w) => kernel::block_f32(&w[span], self.stride, b, col, n, dst),
                }
                r += b;
            }
        };
        match pool {
            // a small product costs less than waking the pool
            Some(pool) if self.rows >= 4 * BLOCK && self.rows * self.stride >= POOL_MIN_WEIGHTS => {
                let tasks = 4 * pool.current_num_threads();
                let per = self.rows.div_ceil(tasks).div_ceil(BLOCK) * BLOCK;
                pool.install(|| {
                    use rayon::prelude::*;
                    out.par_chunks_mut(per * n)
                        .enumerate()
                        .for_each(|(k, o)| run(k * per, o));
                });
            }
            _ => run(0, out),
        }
    }
}

/// The products, explicit SIMD on x86-64 with AVX2 + FMA + F16C, portable
/// elsewhere.
mod kernel {
    use half::f16;
    use half::slice::HalfFloatSliceExt;

    use super::CHUNK;

    /// Adds `W (b × stride, float16) · colᵀ` into `out (b × n)`.
    pub(super) fn block_f16(
        w: &[f16],
        stride: usize,
        b: usize,
        col: &[f32],
        n: usize,
        out: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        if avx2() {
            // SAFETY: the CPU has AVX2, FMA and F16C (checked above); the
            // slices' lengths are what the function reads (b rows of
            // `stride`, n columns of `stride`, b × n outputs), asserted there
            unsafe { x86::block_f16(w, stride, b, col, n, out) };
            return;
        }
        portable_f16(w, stride, b, col, n, out);
    }

    /// [`block_f16`] without explicit SIMD (every CPU).
    pub(super) fn portable_f16(
        w: &[f16],
        stride: usize,
        b: usize,
        col: &[f32],
        n: usize,
        out: &mut [f32],
    ) {
        let mut scratch = [0.0f32; 4 * CHUNK];
        let mut j0 = 0;
        while j0 < stride {
            let len = CHUNK.min(stride - j0);
            for r in 0..b {
                w[r * stride + j0..][..len].convert_to_f32_slice(&mut scratch[r * CHUNK..][..len]);
            }
            for t in 0..n {
                let x = &col[t * stride + j0..][..len];
                for r in 0..b {
                    out[r * n + t] += dot(&scratch[r * CHUNK..][..len], x);
                }
            }
            j0 += len;
        }
    }

    /// Adds `W (b × stride, float32) · colᵀ` into `out (b × n)`.
    pub(super) fn block_f32(
        w: &[f32],
        stride: usize,
        b: usize,
        col: &[f32],
        n: usize,
        out: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        if avx2() {
            // SAFETY: as in `block_f16`
            unsafe { x86::block_f32(w, stride, b, col, n, out) };
            return;
        }
        portable_f32(w, stride, b, col, n, out);
    }

    /// [`block_f32`] without explicit SIMD (every CPU).
    pub(super) fn portable_f32(
        w: &[f32],
        stride: usize,
        b: usize,
        col: &[f32],
        n: usize,
        out: &mut [f32],
    ) {
        for t in 0..n {
            let x = &col[t * stride..][..stride];
            for r in 0..b {
                out[r * n + t] += dot(&w[r * stride..][..stride], x);
            }
        }
    }

    /// A dot product over eight lanes (lengths are multiples of 8).
    fn dot(a: &[f32], b: &[f32]) -> f32 {
        let mut acc = [0.0f32; 8];
        for (x, y) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
            for k in 0..8 {
                acc[k] += x[k] * y[k];
            }
        }
        (acc[0] + acc[4]) + (acc[1] + acc[5]) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
    }

    #[cfg(target_arch = "x86_64")]
    pub(super) fn avx2() -> bool {
        std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
            && std::is_x86_feature_detected!("f16c")
    }

    #[cfg(target_arch = "x86_64")]
    mod x86 {
        use std::arch::x86_64::*;

        use half::f16;

        use super::super::{BLOCK, CHUNK};

        #[target_feature(enable = "avx2,fma")]
        fn hsum(v: __m256) -> f32 {
            let lo = _mm256_castps256_ps128(v);
            let hi = _mm256_extractf128_ps::<1>(v);
            let s = _mm_add_ps(lo, hi);
            let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
            let s = _mm_add_ss(s, _mm_shuffle_ps::<1>(s, s));
            _mm_cvtss_f32(s)
        }

        /// Widens eight float16 weights at `p`.
        ///
        /// # Safety
        /// F16C; 16 readable bytes at `p`.
        #[target_feature(enable = "avx2,fma,f16c")]
        #[inline]
        unsafe fn load_f16(p: *const f16) -> __m256 {
            unsafe { _mm256_cvtph_ps(_mm_loadu_si128(p.cast::<__m128i>())) }
        }

        /// Eight float32 weights at `p`.
        ///
        /// # Safety
        /// AVX; 32 readable bytes at `p`.
        #[target_feature(enable = "avx2,fma,f16c")]
        #[inline]
        unsafe fn load_f32(p: *const f32) -> __m256 {
            unsafe { _mm256_loadu_ps(p) }
        }

        /// The block product for weights of element `$t` read by `$load`:
        /// columns in chunks of [`CHUNK`] (a block's chunk of weights stays in
        /// L1 while every time column passes over it), two time columns at a
        /// time, each weight widened as it is used.
        macro_rules! block {
            ($name:ident, $t:ty, $load:ident) => {
                /// Adds `W (b ≤ 4 rows of `stride`) · colᵀ` into `out (b × n)`.
                ///
                /// # Safety
                /// AVX2, FMA and F16C.
                #[target_feature(enable = "avx2,fma,f16c")]
                pub(in super::super) unsafe fn $name(
                    w: &[$t],
                    stride: usize,
                    b: usize,
                    col: &[f32],
                    n: usize,
                    out: &mut [f32],
                ) {
                    assert!((1..=BLOCK).contains(&b) && w.len() >= b * stride);
                    assert!(col.len() >= n * stride && out.len() >= b * n && stride % 8 == 0);
                    let wp = w.as_ptr();
                    // rows past `b` repeat the last one: read, never stored
                    let rows = [0usize, 1, 2, 3].map(|r| wp.wrapping_add(r.min(b - 1) * stride));
                    let c = col.as_ptr();
                    let mut j0 = 0;
                    while j0 < stride {
                        let end = (j0 + CHUNK).min(stride);
                        let mut t = 0;
                        while t < n {
                            // a lone last column runs as a pair with itself
                            let t1 = if t + 1 < n { t + 1 } else { t };
                            let mut acc = [[_mm256_setzero_ps(); 2]; BLOCK];
                            let mut j = j0;
                            // SAFETY: j + 8 ≤ stride; rows hold `stride`, columns `stride`
                            unsafe {
                                let (x0, x1) = (c.add(t * stride), c.add(t1 * stride));
                                while j < end {
                                    let a = _mm256_loadu_ps(x0.add(j));
                                    let bb = _mm256_loadu_ps(x1.add(j));
                                    for r in 0..BLOCK {
                                        let wv = $load(rows[r].add(j));
                                        acc[r][0] = _mm256_fmadd_ps(wv, a, acc[r][0]);
                                        acc[r][1] = _mm256_fmadd_ps(wv, bb, acc[r][1]);
                                    }
                                    j += 8;
                                }
                            }
                            for r in 0..b {
                                out[r * n + t] += hsum(acc[r][0]);
                                if t1 != t {
                                    out[r * n + t1] += hsum(acc[r][1]);
                                }
                            }
                            t += 2;
                        }
                        j0 = end;
                    }
                }
            };
        }

        block!(block_f16, f16, load_f16);
        block!(block_f32, f32, load_f32);
    }
}

/// A 1-D convolution (or transposed convolution) as a [`Matrix`] over
/// gathered input columns.
struct Conv {
    m: Matrix,
    cin: usize,
    k: usize,
    stride: usize,
    pad: usize,
    /// ConvTranspose: `out[t'] = Σ W[i][o][k] x[i][t]` over `t' = t·s − p + k`.
    transposed: bool,
}

impl Conv {
    /// Output length for an input of `t` steps.
    fn out_len(&self, t: usize) -> Option<usize> {
        if self.transposed {
            ((t.checked_sub(1)?) * self.stride + self.k).checked_sub(2 * self.pad)
        } else {
            (t + 2 * self.pad)
                .checked_sub(self.k)
                .map(|v| v / self.stride + 1)
        }
    }

    /// `x` is `cin × t`; returns `cout × t_out`.
    fn forward(
        &self,
        pool: Option<&rayon::ThreadPool>,
        x: &[f32],
        t: usize,
        t_out: usize,
    ) -> Vec<f32> {
        let (k, s, p, st) = (
            self.k,
            self.stride as isize,
            self.pad as isize,
            self.m.stride,
        );
        let mut col = vec![0.0f32; t_out * st];
        for (to, c) in col.chunks_exact_mut(st).enumerate() {
            for i in 0..self.cin {
                let xi = &x[i * t..(i + 1) * t];
                for kk in 0..k {
                    let src = if self.transposed {
                        // t' = t·s − p + k  ⇒  t = (t' + p − k) / s
                        let num = to as isize + p - kk as isize;
                        (num >= 0 && num % s == 0).then_some(num / s)
                    } else {
                        Some(to as isize * s + kk as isize - p)
                    };
                    if let Some(ti) = src
                        && ti >= 0
                        && (ti as usize) < t
                    {
                        c[i * k + kk] = xi[ti as usize];
                    }
                }
            }
        }
        let mut out = vec![0.0f32; self.m.rows * t_out];
        self.m.apply(pool, &col, t_out, &mut out);
        out
    }
}

/// Conv1d → GroupNorm → Mish.
struct ConvBlock {
    conv: Conv,
    groups: usize,
    eps: f32,
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl ConvBlock {
    fn forward(&self, pool: Option<&rayon::ThreadPool>, x: &[f32], t: usize) -> Vec<f32> {
        let mut h = self.conv.forward(pool, x, t, t);
        let c = self.conv.m.rows;
        let per = c / self.groups * t;
        for (g, v) in h.chunks_exact_mut(per).enumerate() {
            let mean = v.iter().map(|&a| f64::from(a)).sum::<f64>() / per as f64;
            let var = v
                .iter()
                .map(|&a| (f64::from(a) - mean).powi(2))
                .sum::<f64>()
                / per as f64;
            let inv = 1.0 / (var + f64::from(self.eps)).sqrt();
            for (row, ch) in v.chunks_exact_mut(t).zip(g * (c / self.groups)..) {
                for a in row {
                    let n = ((f64::from(*a) - mean) * inv) as f32;
                    *a = mish(n * self.gamma[ch] + self.beta[ch]);
                }
            }
        }
        h
    }
}

/// Residual block with FiLM.
struct ResBlock {
    b0: ConvBlock,
    b1: ConvBlock,
    /// FiLM from the step embedding's Mish (`2·cout × step`, no bias):
    /// scale rows, then bias rows.
    film_step: Matrix,
    /// FiLM from the global condition's Mish (`2·cout × global`, with the
    /// Linear's bias).
    film_global: Matrix,
    residual: Option<Conv>,
}

impl ResBlock {
    fn cout(&self) -> usize {
        self.b0.conv.m.rows
    }

    /// `x` is `cin × t`, `film` this block's `2·cout` FiLM values.
    fn forward(
        &self,
        pool: Option<&rayon::ThreadPool>,
        x: &[f32],
        t: usize,
        film: &[f32],
    ) -> Vec<f32> {
        let c = self.cout();
        let mut h = self.b0.forward(pool, x, t);
        for (ch, row) in h.chunks_exact_mut(t).enumerate() {
            for a in row {
                *a = film[ch] * *a + film[c + ch];
            }
        }
        let mut out = self.b1.forward(pool, &h, t);
        match &self.residual {
            Some(r) => {
                let res = r.forward(pool, x, t, t);
                out.iter_mut().zip(&res).for_each(|(o, r)| *o += r);
            }
            None => out.iter_mut().zip(x).for_each(|(o, r)| *o += r),
        }
        out
    }
}

/// `x · tanh(softplus(x))` with one exponential: with `e = exp(x)`,
/// `tanh(ln(1 + e)) = ((1 + e)² − 1) / ((1 + e)² + 1) = n / (n + 2)` for
/// `n = e (e + 2)`; past x = 20 the factor is 1 to float32 precision (and
/// `n` would overflow).
fn mish(x: f32) -> f32 {
    if x > 20.0 {
        return x;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    x * n / (n + 2.0)
}

/// One down stage: two residual blocks, then (except the last) a stride-2 conv.
struct Down {
    blocks: [ResBlock; 2],
    down: Option<Conv>,
}

/// One up stage: two residual blocks over `x ++ skip`, then a stride-2
/// transposed conv.
struct Up {
    blocks: [ResBlock; 2],
    up: Option<Conv>,
}

/// iDP3's UNet, computed natively (see the module docs).
pub struct NativeUnet {
    format: WeightFormat,
    horizon: usize,
    action_dim: usize,
    cond_dim: usize,
    /// The sinusoidal embedding's frequencies (half the embedding width).
    freqs: Vec<f32>,
    step1: Matrix,
    step2: Matrix,
    down: Vec<Down>,
    mid: Vec<ResBlock>,
    up: Vec<Up>,
    final_block: ConvBlock,
    final_conv: Conv,
    pool: Option<rayon::ThreadPool>,
    threads: usize,
    parameters: usize,
    /// The global condition the cached FiLM parts were computed for
    /// (empty: none yet).
    cached_cond: Vec<f32>,
    /// Per residual block (in [`Self::res_blocks`] order), `W_g ·
    /// Mish(global_cond) + b` for `cached_cond`.
    film_global: Vec<Vec<f32>>,
}

/// A Linear layer as the file holds it: rows, columns, weights, bias.
type LinearRaw<'g> = (usize, usize, &'g [f32], &'g [f32]);

/// Reads the UNet out of a decoded graph.
struct Reader<'g> {
    g: &'g Graph,
    format: WeightFormat,
    used: HashSet<String>,
}

impl<'g> Reader<'g> {
    fn has(&self, name: &str) -> bool {
        self.g.constant(name).is_some()
    }

    fn tensor(&mut self, name: &str) -> Result<(&'g [f32], &'g [usize]), PolicyError> {
        let t = self.g.f32_constant(name)?;
        self.used.insert(name.to_string());
        Ok(t)
    }

    /// The node of `op` type that reads `input`.
    fn reader_of(&self, input: &str, op: &str) -> Result<&'g NodeProto, PolicyError> {
        let mut it = self.g.consumers(input).filter(|n| n.op_type == op);
        match (it.next(), it.next()) {
            (Some(n), None) => Ok(n),
            (None, _) => Err(self.g.error(format!("no {op} node reads {input:?}"))),
            _ => Err(self
                .g
                .error(format!("more than one {op} node reads {input:?}"))),
        }
    }

    /// The constant among `node`'s inputs other than `input`.
    fn other_constant(&mut self, node: &NodeProto, input: &str) -> Result<Vec<f32>, PolicyError> {
        let other = node.input.iter().find(|i| *i != input).ok_or_else(|| {
            self.g.error(format!(
                "{} node {:?} has one input",
                node.op_type, node.name
            ))
        })?;
        let (v, _) = self.tensor(other)?;
        Ok(v.to_vec())
    }

    /// A Conv or ConvTranspose with weight `{p}.weight` and bias `{p}.bias`.
    fn conv(&mut self, p: &str) -> Result<(Conv, &'g NodeProto), PolicyError> {
        let wname = format!("{p}.weight");
        let (w, shape) = self.tensor(&wname)?;
        let (b, _) = self.tensor(&format!("{p}.bias"))?;
        let node = self
            .g
            .consumers(&wname)
            .find(|n| matches!(n.op_type.as_str(), "Conv" | "ConvTranspose"))
            .ok_or_else(|| self.g.error(format!("no Conv reads {wname:?}")))?;
        let &[d0, d1, k] = shape else {
            return Err(self.g.error(format!(
                "{wname:?}: shape {shape:?}, a 1-D convolution's is 3-D"
            )));
        };
        let one = |name: &str, default: i64| -> Result<i64, PolicyError> {
            match node.attr_ints(name) {
                None => Ok(default),
                Some([a]) => Ok(*a),
                Some([a, b]) if a == b => Ok(*a),
                Some(v) => Err(self
                    .g
                    .error(format!("{wname:?}: {name} {v:?} (symmetric 1-D expected)"))),
            }
        };
        let stride = one("strides", 1)?;
        let pad = one("pads", 0)?;
        let dil = one("dilations", 1)?;
        let group = node.attr_i("group").unwrap_or(1);
        let out_pad = one("output_padding", 0)?;
        if dil != 1 || group != 1 || out_pad != 0 || stride < 1 || pad < 0 {
            return Err(self.g.error(format!(
                "{wname:?}: dilation {dil}, group {group}, output padding {out_pad}, stride {stride}, pad {pad} \
                 (dilation 1, group 1, no output padding expected)"
            )));
        }
        let transposed = node.op_type == "ConvTranspose";
        let (cout, cin) = if transposed { (d1, d0) } else { (d0, d1) };
        if b.len() != cout {
            return Err(self
                .g
                .error(format!("{p}.bias: {} values for {cout} channels", b.len())));
        }
        let mut mat = vec![0.0f32; cout * cin * k];
        if transposed {
            // ONNX/PyTorch ConvTranspose weights are (Cin, Cout, K)
            for i in 0..cin {
                for o in 0..cout {
                    for kk in 0..k {
                        mat[o * cin * k + i * k + kk] = w[(i * cout + o) * k + kk];
                    }
                }
            }
        } else {
            mat.copy_from_slice(w);
        }
        let conv = Conv {
            m: Matrix::new(cout, cin * k, &mat, b.to_vec(), self.format),
            cin,
            k,
            stride: stride as usize,
            pad: pad as usize,
            transposed,
        };
        Ok((conv, node))
    }

    /// A Gemm (`y = x Wᵀ + b`) with weight `{p}.weight`.
    fn linear(&mut self, p: &str) -> Result<Matrix, PolicyError> {
        let (rows, cols, w, b) = self.linear_raw(p)?;
        Ok(Matrix::new(rows, cols, w, b.to_vec(), self.format))
    }

    /// A Linear's `rows × cols` weights and bias, as the file holds them.
    fn linear_raw(&mut self, p: &str) -> Result<LinearRaw<'g>, PolicyError> {
        let wname = format!("{p}.weight");
        let (w, shape) = self.tensor(&wname)?;
        let (b, _) = self.tensor(&format!("{p}.bias"))?;
        let node = self.reader_of(&wname, "Gemm")?;
        let (trans_a, trans_b) = (
            node.attr_i("transA").unwrap_or(0),
            node.attr_i("transB").unwrap_or(0),
        );
        let (alpha, beta) = (
            node.attr_f("alpha").unwrap_or(1.0),
            node.attr_f("beta").unwrap_or(1.0),
        );
        let &[rows, cols] = shape else {
            return Err(self
                .g
                .error(format!("{wname:?}: shape {shape:?}, a Linear's is 2-D")));
        };
        if trans_a != 0 || trans_b != 1 || alpha != 1.0 || beta != 1.0 || b.len() != rows {
            return Err(self.g.error(format!(
                "{wname:?}: Gemm transA {trans_a} transB {trans_b} alpha {alpha} beta {beta} with {} biases \
                 (a Linear layer expected)",
                b.len()
            )));
        }
        Ok((rows, cols, w, b))
    }

    /// Conv1d → GroupNorm (exported as Reshape → InstanceNormalization →
    /// Reshape → Mul γ → Add β) → Mish, weights under `{p}.block.0`.
    fn conv_block(&mut self, p: &str) -> Result<ConvBlock, PolicyError> {
        let (conv, node) = self.conv(&format!("{p}.block.0"))?;
        let out = node.output.first().cloned().unwrap_or_default();
        let r1 = self.reader_of(&out, "Reshape")?;
        let shape_in = r1.input.get(1).cloned().unwrap_or_default();
        let groups = match self.g.constant(&shape_in) {
            Some(Constant::I64(v, _)) if v.len() == 3 && v[1] > 0 => v[1] as usize,
            _ => {
                return Err(self.g.error(format!(
                    "{p}: the GroupNorm's reshape is not [0, groups, -1]"
                )));
            }
        };
        let c = conv.m.rows;
        if c % groups != 0 {
            return Err(self
                .g
                .error(format!("{p}: {c} channels in {groups} groups")));
        }
        let r1_out = r1.output.first().cloned().unwrap_or_default();
        let inorm = self.reader_of(&r1_out, "InstanceNormalization")?;
        for (slot, want) in [(1usize, 1.0f32), (2, 0.0)] {
            let name = inorm.input.get(slot).cloned().unwrap_or_default();
            let ok = matches!(self.g.constant(&name),
                Some(Constant::F32(v, _)) if v.len() == groups && v.iter().all(|&a| a == want));
            if !ok {
                return Err(self.g.error(format!(
                    "{p}: the GroupNorm's InstanceNormalization is not plain"
                )));
            }
        }
        let eps = inorm.attr_f("epsilon").unwrap_or(1e-5);
        let in_out = inorm.output.first().cloned().unwrap_or_default();
        let r2 = self.reader_of(&in_out, "Reshape")?;
        let r2_out = r2.output.first().cloned().unwrap_or_default();
        let mul = self.reader_of(&r2_out, "Mul")?;
        let gamma = self.other_constant(mul, &r2_out)?;
        let mul_out = mul.output.first().cloned().unwrap_or_default();
        let add = self.reader_of(&mul_out, "Add")?;
        let beta = self.other_constant(add, &mul_out)?;
        if gamma.len() != c || beta.len() != c {
            return Err(self.g.error(format!(
                "{p}: GroupNorm with {} scales and {} biases for {c} channels",
                gamma.len(),
                beta.len()
            )));
        }
        let add_out = add.output.first().cloned().unwrap_or_default();
        // then Mish: Softplus → Tanh → Mul
        let sp = self.reader_of(&add_out, "Softplus")?;
        let sp_out = sp.output.first().cloned().unwrap_or_default();
        self.reader_of(&sp_out, "Tanh")?;
        Ok(ConvBlock {
            conv,
            groups,
            eps,
            gamma,
            beta,
        })
    }

    /// A residual block under `p`; its FiLM Linear reads `step_dim` values
    /// of the step embedding, then the global condition.
    fn res_block(&mut self, p: &str, step_dim: usize) -> Result<ResBlock, PolicyError> {
        let b0 = self.conv_block(&format!("{p}.blocks.0"))?;
        let b1 = self.conv_block(&format!("{p}.blocks.1"))?;
        let (rows, cols, w, bias) = self.linear_raw(&format!("{p}.cond_encoder.1"))?;
        if cols <= step_dim {
            return Err(self.g.error(format!(
                "{p}.cond_encoder.1 reads {cols} values, not the step embedding's {step_dim} and a global condition"
            )));
        }
        // Mish is elementwise, so W · Mish(step ++ cond) = W_s · Mish(step)
        // + W_g · Mish(cond): the second part is computed once per
        // condition, not once per step
        let split = |from: usize, to: usize| -> Vec<f32> {
            w.chunks_exact(cols)
                .flat_map(|r| r[from..to].iter().copied())
                .collect()
        };
        let film_step = Matrix::new(
            rows,
            step_dim,
            &split(0, step_dim),
            vec![0.0; rows],
            self.format,
        );
        let film_global = Matrix::new(
            rows,
            cols - step_dim,
            &split(step_dim, cols),
            bias.to_vec(),
            self.format,
        );
        let residual = if self.has(&format!("{p}.residual_conv.weight")) {
            Some(self.conv(&format!("{p}.residual_conv"))?.0)
        } else {
            None
        };
        let c = b0.conv.m.rows;
        if b1.conv.m.rows != c || b1.conv.cin != c || rows != 2 * c {
            return Err(self.g.error(format!(
                "{p}: block widths {c}, {}, FiLM {rows}",
                b1.conv.m.rows
            )));
        }
        match &residual {
            Some(r) if r.m.rows != c || r.cin != b0.conv.cin || r.k != 1 => {
                return Err(self.g.error(format!(
                    "{p}.residual_conv: not a 1×1 conv {} → {c}",
                    b0.conv.cin
                )));
            }
            None if b0.conv.cin != c => {
                return Err(self.g.error(format!(
                    "{p}: {} → {c} channels without a residual_conv",
                    b0.conv.cin
                )));
            }
            _ => {}
        }
        Ok(ResBlock {
            b0,
            b1,
            film_step,
            film_global,
            residual,
        })
    }
}

impl NativeUnet {
    /// Reads `path` (the float32 `unet.onnx` of an r2rgen model directory)
    /// for a policy of `horizon` steps of `action_dim` and a global
    /// condition of `global_cond_dim`; `threads` ≥ 1 run each product.
    pub fn load(
        path: &Path,
        horizon: usize,
        action_dim: usize,
        global_cond_dim: usize,
        format: WeightFormat,
        threads: usize,
    ) -> Result<Self, PolicyError> {
        let g = Graph::load(path)?;
        Self::from_graph(&g, horizon, action_dim, global_cond_dim, format, threads)
    }

    fn from_graph(
        g: &Graph,
        horizon: usize,
        action_dim: usize,
        global_cond_dim: usize,
        format: WeightFormat,
        threads: usize,
    ) -> Result<Self, PolicyError> {
        let mut r = Reader {
            g,
            format,
            used: HashSet::new(),
        };
        let step1 = r.linear("diffusion_step_encoder.1")?;
        let step2 = r.linear("diffusion_step_encoder.3")?;
        let freqs = step_frequencies(g)?;
        let sd = step2.rows;
        let mut down = Vec::new();
        while r.has(&format!(
            "down_modules.{}.0.blocks.0.block.0.weight",
            down.len()
        )) {
            let p = format!("down_modules.{}", down.len());
            let blocks = [
                r.res_block(&format!("{p}.0"), sd)?,
                r.res_block(&format!("{p}.1"), sd)?,
            ];
            let d = if r.has(&format!("{p}.2.conv.weight")) {
                Some(r.conv(&format!("{p}.2.conv"))?.0)
            } else {
                None
            };
            down.push(Down { blocks, down: d });
        }
        let mut mid = Vec::new();
        while r.has(&format!(
            "mid_modules.{}.blocks.0.block.0.weight",
            mid.len()
        )) {
            mid.push(r.res_block(&format!("mid_modules.{}", mid.len()), sd)?);
        }
        let mut up = Vec::new();
        while r.has(&format!(
            "up_modules.{}.0.blocks.0.block.0.weight",
            up.len()
        )) {
            let p = format!("up_modules.{}", up.len());
            let blocks = [
                r.res_block(&format!("{p}.0"), sd)?,
                r.res_block(&format!("{p}.1"), sd)?,
            ];
            let u = if r.has(&format!("{p}.2.conv.weight")) {
                Some(r.conv(&format!("{p}.2.conv"))?.0)
            } else {
                None
            };
            up.push(Up { blocks, up: u });
        }
        if down.is_empty() {
            return Err(g.error("no down_modules.*: not the iDP3 UNet tools/idp3_export.py writes"));
        }
        let final_block = r.conv_block("final_conv.0")?;
        let final_conv = r.conv("final_conv.1")?.0;
        // everything with a module name must be accounted for
        let mut unused: Vec<&str> = g
            .nodes
            .iter()
            .flat_map(|n| n.input.iter())
            .filter(|i| !i.starts_with("onnx::") && !i.starts_with('/'))
            .filter(|i| matches!(g.constant(i), Some(Constant::F32(..))) && !r.used.contains(*i))
            .map(String::as_str)
            .collect();
        unused.sort_unstable();
        unused.dedup();
        if !unused.is_empty() {
            return Err(g.error(format!(
                "holds weights the native UNet does not know ({}): not the iDP3 UNet tools/idp3_export.py \
                 writes; use --precision float32",
                unused.join(", ")
            )));
        }
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|k| format!("r2rgen-unet-{k}"))
                    .build()
                    .map_err(|e| PolicyError::Runtime {
                        backend: "native",
                        why: format!("thread pool: {e}"),
                    })?,
            )
        } else {
            None
        };
        let mut me = Self {
            format,
            horizon,
            action_dim,
            cond_dim: step2.rows + global_cond_dim,
            freqs,
            step1,
            step2,
            down,
            mid,
            up,
            final_block,
            final_conv,
            pool,
            threads,
            parameters: 0,
            cached_cond: Vec::new(),
            film_global: Vec::new(),
        };
        me.check_shapes(g)?;
        // the step half of each FiLM Linear has no bias of its own
        me.parameters = me
            .matrices()
            .map(|m| m.rows * m.cols + m.bias.len())
            .sum::<usize>()
            + me.blocks().map(|b| 2 * b.gamma.len()).sum::<usize>()
            - me.res_blocks()
                .iter()
                .map(|b| b.film_step.rows)
                .sum::<usize>();
        me.film_global = me
            .res_blocks()
            .iter()
            .map(|b| vec![0.0; b.film_global.rows])
            .collect();
        Ok(me)
    }

    fn matrices(&self) -> impl Iterator<Item = &Matrix> {
        fn res(b: &ResBlock) -> Vec<&Matrix> {
            let mut v = vec![&b.b0.conv.m, &b.b1.conv.m, &b.film_step, &b.film_global];
            v.extend(b.residual.as_ref().map(|r| &r.m));
            v
        }
        let mut v = vec![&self.step1, &self.step2];
        for d in &self.down {
            d.blocks.iter().for_each(|b| v.extend(res(b)));
            v.extend(d.down.as_ref().map(|c| &c.m));
        }
        self.mid.iter().for_each(|b| v.extend(res(b)));
        for u in &self.up {
            u.blocks.iter().for_each(|b| v.extend(res(b)));
            v.extend(u.up.as_ref().map(|c| &c.m));
        }
        v.push(&self.final_block.conv.m);
        v.push(&self.final_conv.m);
        v.into_iter()
    }

    fn blocks(&self) -> impl Iterator<Item = &ConvBlock> {
        let all = self
            .down
            .iter()
            .flat_map(|d| d.blocks.iter())
            .chain(self.mid.iter())
            .chain(self.up.iter().flat_map(|u| u.blocks.iter()));
        all.flat_map(|b| [&b.b0, &b.b1])
            .chain(std::iter::once(&self.final_block))
    }

    /// Follows channels and time steps through the network once, so that
    /// a step can index without checks.
    fn check_shapes(&self, g: &Graph) -> Result<(), PolicyError> {
        let bad = |why: String| Err(g.error(why));
        if self.freqs.len() * 2 != self.step1.cols {
            return bad(format!(
                "diffusion step embedding of {} values into a Linear of {}",
                self.freqs.len() * 2,
                self.step1.cols
            ));
        }
        if self.step2.cols != self.step1.rows {
            return bad("diffusion_step_encoder: Linear widths do not chain".into());
        }
        let film_in = |b: &ResBlock| b.film_step.cols + b.film_global.cols;
        let all_res = self
            .down
            .iter()
            .flat_map(|d| d.blocks.iter())
            .chain(self.mid.iter())
            .chain(self.up.iter().flat_map(|u| u.blocks.iter()));
        for b in all_res {
            if film_in(b) != self.cond_dim {
                return bad(format!(
                    "a FiLM Linear reads {} values: the step embedding's {} and a global condition of {}, \
                     where policy.json's n_obs_steps × feature_dim is {}",
                    film_in(b),
                    self.step2.rows,
                    film_in(b).saturating_sub(self.step2.rows),
                    self.cond_dim - self.step2.rows
                ));
            }
        }
        let (mut c, mut t) = (self.action_dim, self.horizon);
        let mut skips = Vec::new();
        let block = |b: &ResBlock, c: usize, what: &str| -> Result<usize, PolicyError> {
            if b.b0.conv.cin != c {
                return Err(g.error(format!(
                    "{what}: reads {} channels, gets {c}",
                    b.b0.conv.cin
                )));
            }
            Ok(b.cout())
        };
        if self.down[0].blocks[0].b0.conv.cin != c {
            return bad(format!(
                "the network reads {} action channels; policy.json's action_dim is {c}",
                self.down[0].blocks[0].b0.conv.cin
            ));
        }
        for (k, d) in self.down.iter().enumerate() {
            c = block(&d.blocks[0], c, &format!("down stage {k}"))?;
            c = block(&d.blocks[1], c, &format!("down stage {k}"))?;
            skips.push((c, t));
            if let Some(conv) = &d.down {
                if conv.cin != c {
                    return bad(format!(
                        "down stage {k}: downsampling reads {} channels of {c}",
                        conv.cin
                    ));
                }
                t = match conv.out_len(t) {
                    Some(v) if v > 0 => v,
                    _ => return bad(format!("down stage {k}: {t} steps cannot be downsampled")),
                };
                c = conv.m.rows;
            }
        }
        for b in &self.mid {
            c = block(b, c, "middle block")?;
        }
        for (k, u) in self.up.iter().enumerate() {
            let Some((sc, st)) = skips.pop() else {
                return bad(format!("up stage {k} has no skip connection"));
            };
            if st != t {
                return bad(format!(
                    "up stage {k}: {t} steps meet a skip of {st} (horizon {} must halve evenly)",
                    self.horizon
                ));
            }
            c = block(&u.blocks[0], c + sc, &format!("up stage {k}"))?;
            c = block(&u.blocks[1], c, &format!("up stage {k}"))?;
            if let Some(conv) = &u.up {
                if conv.cin != c {
                    return bad(format!(
                        "up stage {k}: upsampling reads {} channels of {c}",
                        conv.cin
                    ));
                }
                t = conv.out_len(t).unwrap_or(0);
                c = conv.m.rows;
            }
        }
        if self.final_block.conv.cin != c || self.final_conv.cin != self.final_block.conv.m.rows {
            return bad(format!(
                "final_conv: reads {} channels of {c}",
                self.final_block.conv.cin
            ));
        }
        if t != self.horizon || self.final_conv.m.rows != self.action_dim || self.final_conv.k != 1
        {
            return bad(format!(
                "the network returns {} × {t}, policy.json's horizon and action are {} × {}",
                self.final_conv.m.rows, self.action_dim, self.horizon
            ));
        }
        for b in self.blocks() {
            if b.conv.stride != 1 || b.conv.k != 2 * b.conv.pad + 1 || b.conv.transposed {
                return bad("a Conv1d block is not a same-length odd-kernel convolution".into());
            }
        }
        Ok(())
    }

    /// Weights read per step, in bytes.
    pub fn weight_bytes(&self) -> usize {
        self.matrices().map(Matrix::weight_bytes).sum()
    }

    /// Parameters of the network.
    pub fn parameters(&self) -> usize {
        self.parameters
    }

    /// How the weights are held.
    pub fn format(&self) -> WeightFormat {
        self.format
    }

    /// Threads each product runs on.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Every residual block: down stages, middle, up stages, in order.
    fn res_blocks(&self) -> Vec<&ResBlock> {
        self.down
            .iter()
            .flat_map(|d| d.blocks.iter())
            .chain(self.mid.iter())
            .chain(self.up.iter().flat_map(|u| u.blocks.iter()))
            .collect()
    }

    /// One evaluation: `sample` (horizon × action_dim, normalized), the
    /// diffusion `timestep`, `global_cond` (To × F) into `out` (horizon ×
    /// action_dim). Lengths are checked by the caller. The FiLM part of
    /// the global condition is kept until the condition changes (a
    /// prediction's steps share it).
    pub fn denoise(&mut self, sample: &[f32], timestep: i64, global_cond: &[f32], out: &mut [f32]) {
        let pool = self.pool.as_ref();
        if self.cached_cond.as_slice() != global_cond {
            let fresh: Vec<Vec<f32>> = self
                .res_blocks()
                .iter()
                .map(|b| {
                    let m = &b.film_global;
                    let mut col = vec![0.0f32; m.stride];
                    for (c, v) in col.iter_mut().zip(global_cond) {
                        *c = mish(*v);
                    }
                    let mut f = vec![0.0f32; m.rows];
                    m.apply(pool, &col, 1, &mut f);
                    f
                })
                .collect();
            self.film_global = fresh;
            self.cached_cond.clear();
            self.cached_cond.extend_from_slice(global_cond);
        }
        let (tp, da) = (self.horizon, self.action_dim);
        // the step embedding: [sin(t·f), cos(t·f)]
        let t = timestep as f32;
        let emb: Vec<f32> = self
            .freqs
            .iter()
            .map(|f| (t * f).sin())
            .chain(self.freqs.iter().map(|f| (t * f).cos()))
            .collect();
        let mut col = vec![0.0f32; self.step1.stride];
        col[..emb.len()].copy_from_slice(&emb);
        let mut h = vec![0.0f32; self.step1.rows];
        self.step1.apply(pool, &col, 1, &mut h);
        let mut col = vec![0.0f32; self.step2.stride];
        for (c, v) in col.iter_mut().zip(&h) {
            *c = mish(*v);
        }
        let mut step = vec![0.0f32; self.step2.rows];
        self.step2.apply(pool, &col, 1, &mut step);
        let mut col = vec![0.0f32; step.len().div_ceil(8) * 8];
        for (c, v) in col.iter_mut().zip(&step) {
            *c = mish(*v);
        }
        let blocks = self.res_blocks();
        let films: Vec<Vec<f32>> = blocks
            .iter()
            .zip(&self.film_global)
            .map(|(b, g)| {
                let mut f = vec![0.0f32; g.len()];
                b.film_step.apply(pool, &col, 1, &mut f);
                f.iter_mut().zip(g).for_each(|(a, b)| *a += b);
                f
            })
            .collect();
        let mut films = films.iter();
        let mut next = || films.next().map_or(&[][..], Vec::as_slice);
        // sample is horizon × action; the network runs on action × horizon
        let mut x = vec![0.0f32; da * tp];
        for (ti, row) in sample.chunks_exact(da).enumerate() {
            for (ch, v) in row.iter().enumerate() {
                x[ch * tp + ti] = *v;
            }
        }
        let mut t_len = tp;
        let mut skips = Vec::with_capacity(self.down.len());
        for d in &self.down {
            x = d.blocks[0].forward(pool, &x, t_len, next());
            x = d.blocks[1].forward(pool, &x, t_len, next());
            if let Some(conv) = &d.down {
                let t_out = conv.out_len(t_len).unwrap_or(0);
                let y = conv.forward(pool, &x, t_len, t_out);
                skips.push(std::mem::replace(&mut x, y));
                t_len = t_out;
            } else {
                skips.push(x.clone());
            }
        }
        for b in &self.mid {
            x = b.forward(pool, &x, t_len, next());
        }
        for u in &self.up {
            if let Some(s) = skips.pop() {
                x.extend_from_slice(&s);
            }
            x = u.blocks[0].forward(pool, &x, t_len, next());
            x = u.blocks[1].forward(pool, &x, t_len, next());
            if let Some(conv) = &u.up {
                let t_out = conv.out_len(t_len).unwrap_or(0);
                x = conv.forward(pool, &x, t_len, t_out);
                t_len = t_out;
            }
        }
        let x = self.final_block.forward(pool, &x, t_len);
        let y = self.final_conv.forward(pool, &x, t_len, t_len);
        for (ti, row) in out.chunks_exact_mut(da).enumerate() {
            for (ch, v) in row.iter_mut().enumerate() {
                *v = y[ch * tp + ti];
            }
        }
    }
}

/// The sinusoidal embedding's frequencies as the graph holds them: the
/// constant that multiplies the timestep before `Sin`.
fn step_frequencies(g: &Graph) -> Result<Vec<f32>, PolicyError> {
    let sin = g
        .nodes
        .iter()
        .find(|n| n.op_type == "Sin")
        .ok_or_else(|| g.error("no Sin node: the diffusion step embedding is missing"))?;
    let arg = sin.input.first().cloned().unwrap_or_default();
    let mul = g
        .producer(&arg)
        .filter(|n| n.op_type == "Mul")
        .ok_or_else(|| g.error("the step embedding's Sin does not read a Mul"))?;
    let freq = mul
        .input
        .iter()
        .find_map(|i| match g.constant(i) {
            Some(Constant::F32(v, _)) => Some(v.clone()),
            _ => None,
        })
        .ok_or_else(|| g.error("the step embedding's frequencies are not a constant"))?;
    let cos_reads_same = g.consumers(&arg).any(|n| n.op_type == "Cos");
    if !cos_reads_same || freq.is_empty() {
        return Err(g.error("the step embedding is not [sin(t·f), cos(t·f)]"));
    }
    Ok(freq)
}

/// A backend whose encoder is another backend's (ort or tract) and whose
/// UNet steps are [`NativeUnet`]'s.
pub struct NativeBackend {
    encoder: Box<dyn Backend>,
    unet: NativeUnet,
    sample_len: usize,
    cond_len: usize,
    /// Largest |difference| from the float32 graph in the load-time check.
    checked: f32,
}

/// Evaluations compared with the float32 graph at load.
pub const LOAD_CHECKS: usize = 8;

impl NativeBackend {
    /// Checks `unet` against `full`'s float32 UNet on [`LOAD_CHECKS`]
    /// seeded inputs (the schedule's timesteps in turn, a standard-normal
    /// sample, the condition `full`'s encoder makes of two random frames:
    /// points uniform in x, y ∈ [−1, 1], z ∈ [0, 2], states uniform in
    /// [−1, 1], both as normalized inputs); refuses when any output differs
    /// by more than `tolerance` (normalized action units), then releases
    /// `full`'s UNet.
    pub fn verified(
        mut full: Box<dyn Backend>,
        mut unet: NativeUnet,
        spec: &PolicySpec,
        path: &Path,
        tolerance: f32,
    ) -> Result<Self, PolicyError> {
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0xf16);
        let sample_len = spec.horizon * spec.action_dim;
        let cond_len = spec.n_obs_steps * spec.feature_dim;
        let mut points = vec![0.0f32; spec.num_points * spec.point_dim];
        let mut state = vec![0.0f32; spec.state_dim];
        let mut features = vec![0.0f32; spec.feature_dim];
        let (mut a, mut b) = (vec![0.0f32; sample_len], vec![0.0f32; sample_len]);
        let mut worst = 0.0f32;
        for k in 0..LOAD_CHECKS {
            let mut cond = Vec::with_capacity(cond_len);
            for _ in 0..spec.n_obs_steps {
                for (i, p) in points.iter_mut().enumerate() {
                    *p = if i % spec.point_dim == 2 {
                        rng.random_range(0.0..2.0)
                    } else {
                        rng.random_range(-1.0..1.0)
                    };
                }
                state
                    .iter_mut()
                    .for_each(|s| *s = rng.random_range(-1.0..1.0));
                full.encode(&points, &state, &mut features)?;
                cond.extend_from_slice(&features);
            }
            let sample: Vec<f32> = (0..sample_len)
                .map(|_| StandardNormal.sample(&mut rng))
                .collect();
            let ts = &spec.scheduler.timesteps;
            let t = ts.get(k % ts.len().max(1)).copied().unwrap_or(0) as i64;
            full.denoise(&sample, t, &cond, &mut a)?;
            unet.denoise(&sample, t, &cond, &mut b);
            for (x, y) in a.iter().zip(&b) {
                let d = (x - y).abs();
                // NaN in either fails the check
                if d.is_nan() || d > worst {
                    worst = if d.is_nan() { f32::INFINITY } else { d };
                }
            }
        }
        if worst > tolerance {
            return Err(PolicyError::Graph {
                path: path.to_path_buf(),
                why: format!(
                    "the native {} UNet differs from the float32 graph by {worst:.3e} (more than \
                     {tolerance:.0e}) on seeded inputs: use --precision float32",
                    unet.format.name()
                ),
            });
        }
        full.release_unet();
        Ok(Self {
            encoder: full,
            unet,
            sample_len,
            cond_len,
            checked: worst,
        })
    }

    /// Largest |difference| from the float32 graph at load (normalized
    /// action units).
    pub fn checked_error(&self) -> f32 {
        self.checked
    }

    /// The native UNet.
    pub fn unet(&self) -> &NativeUnet {
        &self.unet
    }
}

impl WeightFormat {
    /// `float16` or `float32`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Float16 => "float16",
            Self::Float32 => "float32",
        }
    }
}

impl Backend for NativeBackend {
    fn describe(&self) -> String {
        format!(
            "native {} UNet ({:.1} M parameters, {:.0} MB of weights, {} threads; within {:.1e} of the \
             float32 graph at load) with the {} encoder",
            self.unet.format.name(),
            self.unet.parameters as f64 / 1e6,
            self.unet.weight_bytes() as f64 / 1e6,
            self.unet.threads,
            self.checked,
            self.encoder.describe()
        )
    }

    fn threads(&self) -> usize {
        self.encoder.threads()
    }

    fn encode(
        &mut self,
        points: &[f32],
        state: &[f32],
        features: &mut [f32],
    ) -> Result<(), PolicyError> {
        self.encoder.encode(points, state, features)
    }

    fn denoise(
        &mut self,
        sample: &[f32],
        timestep: i64,
        global_cond: &[f32],
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        check_len("unet sample", sample.len(), self.sample_len)?;
        check_len("unet global_cond", global_cond.len(), self.cond_len)?;
        check_len("unet output", out.len(), self.sample_len)?;
        self.unet.denoise(sample, timestep, global_cond, out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `W · colᵀ + bias` in f64 from the same (rounded) weights.
    fn reference(
        w: &[f32],
        rows: usize,
        cols: usize,
        col: &[f32],
        n: usize,
        bias: &[f32],
    ) -> Vec<f64> {
        let mut out = vec![0.0f64; rows * n];
        for o in 0..rows {
            for t in 0..n {
                let mut s = f64::from(bias[o]);
                for j in 0..cols {
                    s += f64::from(w[o * cols + j]) * f64::from(col[t * cols.div_ceil(8) * 8 + j]);
                }
                out[o * n + t] = s;
            }
        }
        out
    }

    #[test]
    fn every_product_path_is_the_matrix_product_of_the_stored_weights() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        // rows that leave a partial block and a partial task, columns that
        // pad and span more than one chunk, odd and even time columns
        let shapes: [(usize, usize, usize); 5] = [
            (37, 35, 1),
            (64, 2056, 3),
            (5, 8, 16),
            (1, 1, 2),
            (70, 1030, 4),
        ];
        for &(rows, cols, n) in &shapes {
            let w: Vec<f32> = (0..rows * cols)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let bias: Vec<f32> = (0..rows).map(|_| rng.random_range(-1.0..1.0)).collect();
            let stride = cols.div_ceil(8) * 8;
            let mut col = vec![0.0f32; n * stride];
            for t in 0..n {
                for j in 0..cols {
                    col[t * stride + j] = rng.random_range(-1.0..1.0);
                }
            }
            for format in [WeightFormat::Float32, WeightFormat::Float16] {
                let m = Matrix::new(rows, cols, &w, bias.clone(), format);
                assert_eq!(m.stride, stride);
                // the reference runs on the weights as stored
                let stored: Vec<f32> = match &m.w {
                    Weights::F32(v) => v
                        .chunks_exact(stride)
                        .flat_map(|r| r[..cols].to_vec())
                        .collect(),
                    Weights::F16(v) => v
                        .chunks_exact(stride)
                        .flat_map(|r| r[..cols].iter().map(|h| h.to_f32()).collect::<Vec<_>>())
                        .collect(),
                };
                if format == WeightFormat::Float16 {
                    // rounded to nearest: within half a unit in the last place
                    for (a, b) in w.iter().zip(&stored) {
                        assert!(
                            (a - b).abs() <= a.abs() * 2f32.powi(-11) + 3e-8,
                            "{a} stored as {b}"
                        );
                    }
                    assert!(
                        w.iter().zip(&stored).any(|(a, b)| a != b),
                        "float16 weights are rounded"
                    );
                }
                let want = reference(&stored, rows, cols, &col, n, &bias);
                let tol = 1e-5 * cols as f64;
                let check = |got: &[f32], what: &str| {
                    for (k, (g, r)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            (f64::from(*g) - r).abs() <= tol,
                            "{what} {format:?} {rows}x{cols}, n {n}: out[{k}] = {g}, want {r}"
                        );
                    }
                };
                for threads in [None, Some(&pool)] {
                    let mut out = vec![f32::NAN; rows * n];
                    m.apply(threads, &col, n, &mut out);
                    check(&out, if threads.is_some() { "pool" } else { "caller" });
                }
                // the portable kernels, whatever the CPU
                let mut out = vec![0.0f32; rows * n];
                for r0 in (0..rows).step_by(BLOCK) {
                    let b = BLOCK.min(rows - r0);
                    let dst = &mut out[r0 * n..(r0 + b) * n];
                    for (k, d) in dst.chunks_exact_mut(n).enumerate() {
                        d.fill(bias[r0 + k]);
                    }
                    let span = r0 * stride..(r0 + b) * stride;
                    match &m.w {
                        Weights::F16(v) => kernel::portable_f16(&v[span], stride, b, &col, n, dst),
                        Weights::F32(v) => kernel::portable_f32(&v[span], stride, b, &col, n, dst),
                    }
                }
                check(&out, "portable");
            }
        }
    }

    #[test]
    fn mish_is_x_tanh_softplus_x_over_the_whole_float_range() {
        let exact = |x: f64| x * (x.exp().ln_1p()).tanh();
        let mut x = -100.0f32;
        while x <= 100.0 {
            let want = exact(f64::from(x));
            let got = f64::from(mish(x));
            assert!(
                (got - want).abs() <= 4e-7 * want.abs().max(1e-30) + 1e-38,
                "mish({x}) = {got}, want {want}"
            );
            x += 0.037;
        }
        assert_eq!(mish(1e30), 1e30);
        assert_eq!(mish(-1e30), 0.0);
        assert_eq!(mish(0.0), 0.0);
    }

    /// A float32 "graph" for the load-time check: the native float32 UNet,
    /// or a fixed answer.
    struct Stub {
        unet: Option<NativeUnet>,
        answer: f32,
        released: bool,
    }

    impl Backend for Stub {
        fn describe(&self) -> String {
            format!("stub (released: {})", self.released)
        }
        fn threads(&self) -> usize {
            1
        }
        fn encode(
            &mut self,
            points: &[f32],
            state: &[f32],
            features: &mut [f32],
        ) -> Result<(), PolicyError> {
            let s: f32 =
                points.iter().sum::<f32>() / points.len() as f32 + state.iter().sum::<f32>();
            features
                .iter_mut()
                .enumerate()
                .for_each(|(k, f)| *f = (s + k as f32 * 0.01).abs());
            Ok(())
        }
        fn denoise(
            &mut self,
            sample: &[f32],
            t: i64,
            cond: &[f32],
            out: &mut [f32],
        ) -> Result<(), PolicyError> {
            match &mut self.unet {
                Some(u) => u.denoise(sample, t, cond, out),
                None => out.fill(self.answer),
            }
            Ok(())
        }
        fn release_unet(&mut self) {
            self.released = true;
        }
    }

    #[test]
    fn the_load_check_accepts_the_graph_and_refuses_another_answer() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny_ur5e");
        let spec = PolicySpec::load(&dir).unwrap();
        let path = dir.join(&spec.unet);
        let unet = |format| NativeUnet::load(&path, 16, 7, 384, format, 1).unwrap();
        let stub = |unet: Option<NativeUnet>, answer: f32| -> Box<dyn Backend> {
            Box::new(Stub {
                unet,
                answer,
                released: false,
            })
        };
        let b = NativeBackend::verified(
            stub(Some(unet(WeightFormat::Float32)), 0.0),
            unet(WeightFormat::Float16),
            &spec,
            &path,
            0.05,
        )
        .unwrap();
        let e = b.checked_error();
        assert!(e > 0.0 && e < 0.01, "float16 against float32: {e}");
        assert!(
            b.describe().contains("stub (released: true)"),
            "{}",
            b.describe()
        );
        assert!(
            b.describe().contains(&format!("{e:.1e}")),
            "{}",
            b.describe()
        );
        // a tolerance under the measured error refuses
        let tight = NativeBackend::verified(
            stub(Some(unet(WeightFormat::Float32)), 0.0),
            unet(WeightFormat::Float16),
            &spec,
            &path,
            e * 0.99,
        );
        assert!(tight.is_err());
        for answer in [0.0, f32::NAN] {
            let r = NativeBackend::verified(
                stub(None, answer),
                unet(WeightFormat::Float16),
                &spec,
                &path,
                0.05,
            );
            let Err(err) = r else {
                panic!("an answer of {answer} everywhere was accepted")
            };
            let msg = err.to_string();
            assert!(
                msg.contains("unet.onnx") && msg.contains("--precision float32"),
                "{msg}"
            );
            assert!(msg.contains("differs from the float32 graph"), "{msg}");
        }
    }
}
