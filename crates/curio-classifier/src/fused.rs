//! The linear head's whole mini-batch step in one pass over buffers allocated once: logits,
//! softmax, the cross-entropy gradient and PyTorch's SGD update with momentum and weight decay.
//!
//! Rows are the features with a constant 1 appended (the bias column) and zero padding up to a
//! multiple of [`LANES`]; the padded weights get zero gradient and stay zero. Rows and weights
//! start on cache lines ([`Aligned`]). The hot loops work on blocks with a fixed summation
//! order, compiled three times ([`Simd`]): 16 lanes of AVX-512, 8 of AVX2 with FMA, 8 portable
//! ones; the widest the CPU has is chosen once per process. So one machine always gives the same
//! bits; the kernels differ from each other, and from a plain serial sum, only by rounding.

use crate::SgdMomentumConfig;

/// A row's stride is a multiple of this: the widest block the kernels work on.
pub const LANES: usize = 16;
/// Rows whose logits are computed together.
const ROW_TILE: usize = 2;
/// Classes whose logits are computed together.
const CLASS_TILE: usize = 4;
/// Rows whose gradients are accumulated together (each `dw` block is loaded and stored once
/// per this many rows), and classes per accumulation pass.
const ACC_ROWS: usize = 4;
const ACC_CLASSES: usize = 2;

/// Which kernels a [`SoftmaxSgd`] runs: by default the widest this CPU has. Each gives the same
/// bits on every run; they differ from each other by rounding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Simd {
    /// 8 portable lanes, separate multiply and add.
    Portable,
    /// 8 lanes of AVX2 with fused multiply-add.
    Avx2,
    /// 16 lanes of AVX-512.
    Avx512,
}

impl Simd {
    /// The widest kernels this CPU runs (checked once per process), or the portable ones under
    /// `CURIO_KERNELS=portable` ([`curio_core::kernels`]).
    pub fn best() -> Self {
        if curio_core::kernels::portable() {
            return Simd::Portable;
        }
        #[cfg(target_arch = "x86_64")]
        {
            simd::best()
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Simd::Portable
        }
    }
}

/// 16 floats on a 64-byte boundary: one cache line.
#[derive(Clone, Copy, Debug, Default)]
#[repr(C, align(64))]
struct Line([f32; 16]);

/// f32s that start on a cache-line boundary, so that 16-lane loads never straddle two lines.
#[derive(Clone, Debug, Default)]
pub struct Aligned {
    lines: Vec<Line>,
    len: usize,
}

impl Aligned {
    /// `len` zeros.
    pub fn zeros(len: usize) -> Self {
        Self {
            lines: vec![Line::default(); len.div_ceil(16)],
            len,
        }
    }

    /// Resize to `len` values, all zero.
    pub fn reset(&mut self, len: usize) {
        self.lines.clear();
        self.lines.resize(len.div_ceil(16), Line::default());
        self.len = len;
    }
}

impl std::ops::Deref for Aligned {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        // SAFETY: `Line` is 16 f32s with no padding; `len` <= 16 * lines.len().
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast::<f32>(), self.len) }
    }
}

impl std::ops::DerefMut for Aligned {
    fn deref_mut(&mut self) -> &mut [f32] {
        // SAFETY: as for `deref`, and the borrow is unique.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast::<f32>(), self.len) }
    }
}

/// The stride of a row of `dim` features plus the bias column.
pub fn stride(dim: usize) -> usize {
    (dim + 1).div_ceil(LANES) * LANES
}

/// Softmax regression under mini-batch SGD, holding the weights, the momentum buffer and the
/// per-step scratch (nothing is allocated by [`SoftmaxSgd::step`]).
#[derive(Debug, Clone)]
pub struct SoftmaxSgd {
    classes: usize,
    stride: usize,
    lr: f32,
    momentum: f32,
    weight_decay: f32,
    w: Aligned,
    buf: Aligned,
    started: bool,
    g: Vec<f32>,
    dw: Aligned,
    offsets: Vec<usize>,
    simd: Simd,
}

/// One step's input: `x` holds rows of `stride` values; `rows` picks the batch, `labels` is
/// indexed by row number.
#[derive(Debug, Clone, Copy)]
pub struct Batch<'a> {
    /// All rows, `stride` values each.
    pub x: &'a [f32],
    /// The rows in this batch.
    pub rows: &'a [u32],
    /// The class of every row of `x`.
    pub labels: &'a [u32],
}

impl SoftmaxSgd {
    /// A model over `classes` classes with weights `w` (`classes` rows of `stride` values, the
    /// bias in column `dim`, zeros after it), room for batches of up to `max_batch` rows.
    pub fn new(
        w: Vec<f32>,
        classes: usize,
        stride: usize,
        max_batch: usize,
        cfg: SgdMomentumConfig,
    ) -> Self {
        assert_eq!(w.len(), classes * stride, "weights are classes x stride");
        assert_eq!(stride % LANES, 0, "the stride is a multiple of LANES");
        Self {
            classes,
            stride,
            lr: cfg.lr as f32,
            momentum: cfg.momentum as f32,
            weight_decay: cfg.weight_decay as f32,
            buf: Aligned::zeros(w.len()),
            dw: Aligned::zeros(w.len()),
            w: {
                let mut a = Aligned::zeros(w.len());
                a.copy_from_slice(&w);
                a
            },
            started: false,
            g: vec![0.0; max_batch * classes],
            offsets: Vec::with_capacity(max_batch),
            simd: Simd::best(),
        }
    }

    /// Run `simd` kernels instead of the widest (never wider than the CPU has: then the widest).
    pub fn with_simd(mut self, simd: Simd) -> Self {
        self.simd = simd.min(Simd::best());
        self
    }

    /// The kernels it runs.
    pub fn simd(&self) -> Simd {
        self.simd
    }

    /// The weights, `classes` rows of `stride` values.
    pub fn weights(&self) -> &[f32] {
        &self.w
    }

    /// Change the step size (the momentum buffer is kept).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.lr = lr as f32;
    }

    /// The gradient of the batch's mean cross-entropy w.r.t. the weights, without a step.
    pub fn gradient(&mut self, batch: Batch<'_>) -> &[f32] {
        self.run(batch, false);
        &self.dw
    }

    /// One SGD step on the batch's mean cross-entropy.
    pub fn step(&mut self, batch: Batch<'_>) {
        self.run(batch, true);
        self.started = true;
    }

    fn run(&mut self, batch: Batch<'_>, update: bool) {
        let b = batch.rows.len();
        assert!(
            b > 0 && b * self.classes <= self.g.len(),
            "batch of {b} rows"
        );
        let s = self.stride;
        for &r in batch.rows {
            let r = r as usize;
            assert!((r + 1) * s <= batch.x.len() && r < batch.labels.len());
            assert!((batch.labels[r] as usize) < self.classes);
        }
        self.dispatch(batch, update);
    }

    fn dispatch(&mut self, batch: Batch<'_>, update: bool) {
        // `self.simd` is never wider than `Simd::best()`, which checked the CPU.
        #[cfg(target_arch = "x86_64")]
        match self.simd {
            Simd::Avx512 => {
                // SAFETY: the CPU has AVX-512F; `run` checked every row index of the batch.
                unsafe { simd::run_avx512(self, batch, update) };
                return;
            }
            Simd::Avx2 => {
                // SAFETY: the CPU has AVX2 and FMA; `run` checked every row index of the batch.
                unsafe { simd::run_avx2(self, batch, update) };
                return;
            }
            Simd::Portable => {}
        }
        body::<Portable>(self, batch, update);
    }
}

/// The block operations the kernels are written in: `N` f32 lanes (`N` divides [`LANES`]).
trait Lanes: Copy {
    const N: usize;
    fn zero() -> Self;
    fn splat(v: f32) -> Self;
    /// Reads `LANES` values from `x[o..]`.
    fn load(x: &[f32], o: usize) -> Self;
    /// `a * b + c`, lane by lane.
    fn madd(a: Self, b: Self, c: Self) -> Self;
    fn store(self, x: &mut [f32], o: usize);
    /// The lanes' sum in a fixed order: `((v0 + v4) + (v2 + v6)) + ((v1 + v5) + (v3 + v7))`.
    fn sum(self) -> f32;
}

/// Lanes of the portable blocks.
const PORTABLE: usize = 8;

/// The portable blocks: plain arrays, a separate multiply and add.
#[derive(Clone, Copy)]
struct Portable([f32; PORTABLE]);

impl Lanes for Portable {
    const N: usize = PORTABLE;
    #[inline(always)]
    fn zero() -> Self {
        Portable([0.0; PORTABLE])
    }
    #[inline(always)]
    fn splat(v: f32) -> Self {
        Portable([v; PORTABLE])
    }
    #[inline(always)]
    fn load(x: &[f32], o: usize) -> Self {
        Portable(x[o..o + PORTABLE].try_into().expect("a block"))
    }
    #[inline(always)]
    fn madd(a: Self, b: Self, c: Self) -> Self {
        Portable(std::array::from_fn(|l| a.0[l] * b.0[l] + c.0[l]))
    }
    #[inline(always)]
    fn store(self, x: &mut [f32], o: usize) {
        x[o..o + PORTABLE].copy_from_slice(&self.0);
    }
    #[inline(always)]
    fn sum(self) -> f32 {
        let v = self.0;
        ((v[0] + v[4]) + (v[2] + v[6])) + ((v[1] + v[5]) + (v[3] + v[7]))
    }
}

/// Logits for `R` rows (offsets into `x`) and `K` classes (offsets into `w`) at once.
#[inline(always)]
fn dot_tile<V: Lanes, const R: usize, const K: usize>(
    x: &[f32],
    xs: [usize; R],
    w: &[f32],
    ws: [usize; K],
    stride: usize,
) -> [[f32; K]; R] {
    let mut acc = [[V::zero(); K]; R];
    let mut o = 0;
    while o < stride {
        let xv: [V; R] = std::array::from_fn(|r| V::load(x, xs[r] + o));
        for k in 0..K {
            let wv = V::load(w, ws[k] + o);
            for r in 0..R {
                acc[r][k] = V::madd(xv[r], wv, acc[r][k]);
            }
        }
        o += V::N;
    }
    // Plain loops rather than `array::map`, which is not inlined into the SIMD function and
    // so would run the lanes' sum outside it, as calls.
    let mut out = [[0f32; K]; R];
    for (o, a) in out.iter_mut().zip(&acc) {
        for (v, l) in o.iter_mut().zip(a) {
            *v = l.sum();
        }
    }
    out
}

#[inline(always)]
fn logits_rows<V: Lanes, const R: usize>(
    m: &SoftmaxSgd,
    x: &[f32],
    offsets: &[usize],
    i0: usize,
    g: &mut [f32],
) {
    let (s, c) = (m.stride, m.classes);
    let xs: [usize; R] = std::array::from_fn(|r| offsets[i0 + r]);
    let mut k0 = 0;
    while k0 + CLASS_TILE <= c {
        let ws = std::array::from_fn(|k| (k0 + k) * s);
        let t = dot_tile::<V, R, CLASS_TILE>(x, xs, &m.w, ws, s);
        for r in 0..R {
            g[(i0 + r) * c + k0..][..CLASS_TILE].copy_from_slice(&t[r]);
        }
        k0 += CLASS_TILE;
    }
    match c - k0 {
        0 => {}
        1 => logits_tail::<V, R, 1>(m, x, xs, k0, i0, g),
        2 => logits_tail::<V, R, 2>(m, x, xs, k0, i0, g),
        _ => logits_tail::<V, R, 3>(m, x, xs, k0, i0, g),
    }
}

#[inline(always)]
fn logits_tail<V: Lanes, const R: usize, const K: usize>(
    m: &SoftmaxSgd,
    x: &[f32],
    xs: [usize; R],
    k0: usize,
    i0: usize,
    g: &mut [f32],
) {
    let (s, c) = (m.stride, m.classes);
    let ws = std::array::from_fn(|k| (k0 + k) * s);
    let t = dot_tile::<V, R, K>(x, xs, &m.w, ws, s);
    for r in 0..R {
        g[(i0 + r) * c + k0..][..K].copy_from_slice(&t[r]);
    }
}

/// `dw[k] += Σ_r g[i0 + r][k] x_{i0 + r}` for `K` classes from `k0`: the rows are still in
/// L1 from their logits, and `dw` (classes x stride) stays there too.
#[inline(always)]
fn accumulate<V: Lanes, const R: usize, const K: usize>(
    m: &mut SoftmaxSgd,
    x: &[f32],
    xs: [usize; R],
    i0: usize,
    k0: usize,
) {
    let (s, c) = (m.stride, m.classes);
    let gk: [[V; K]; R] =
        std::array::from_fn(|r| std::array::from_fn(|k| V::splat(m.g[(i0 + r) * c + k0 + k])));
    let dw = &mut m.dw[k0 * s..(k0 + K) * s];
    let mut o = 0;
    while o < s {
        let xv: [V; R] = std::array::from_fn(|r| V::load(x, xs[r] + o));
        for k in 0..K {
            let at = k * s + o;
            let mut d = V::load(dw, at);
            for (g, xr) in gk.iter().zip(&xv) {
                d = V::madd(g[k], *xr, d);
            }
            d.store(dw, at);
        }
        o += V::N;
    }
}

/// `e^x` for `x <= 0` (softmax arguments), to within 2 ulp: `x = n ln 2 + r` with `|r| <= ln 2 / 2`,
/// a degree-6 polynomial for `e^r` (Cephes' `expf` coefficients), and `2^n` built from its
/// exponent bits. Only plain multiplies and adds, so every kernel vectorises it alike; below
/// -87 (where `e^x` < 2^-125) it returns `e^-87`, which no softmax sum notices.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding and taking away 1.5 * 2^23 rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.max(-87.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e = p * (r * r) + r + 1.0;
    e * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// Logits, softmax gradient and the gradient's accumulation for rows `i0..i0 + R`.
#[inline(always)]
fn rows<V: Lanes, const R: usize>(
    m: &mut SoftmaxSgd,
    batch: &Batch<'_>,
    offsets: &[usize],
    i0: usize,
) {
    let (c, b) = (m.classes, offsets.len());
    let mut g = std::mem::take(&mut m.g);
    if R.is_multiple_of(ROW_TILE) {
        for p in (0..R).step_by(ROW_TILE) {
            logits_rows::<V, ROW_TILE>(m, batch.x, offsets, i0 + p, &mut g);
        }
    } else {
        for p in 0..R {
            logits_rows::<V, 1>(m, batch.x, offsets, i0 + p, &mut g);
        }
    }
    // (softmax(z) - onehot(y)) / b: each row less its largest logit, then one `exp` pass over
    // the R rows (which the compiler vectorises), then the rows' sums.
    for i in i0..i0 + R {
        let z = &mut g[i * c..(i + 1) * c];
        let top = z.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        z.iter_mut().for_each(|v| *v -= top);
    }
    g[i0 * c..(i0 + R) * c]
        .iter_mut()
        .for_each(|v| *v = exp(*v));
    for i in i0..i0 + R {
        let z = &mut g[i * c..(i + 1) * c];
        let sum: f32 = z.iter().sum();
        let y = batch.labels[batch.rows[i] as usize] as usize;
        for (k, v) in z.iter_mut().enumerate() {
            *v = (*v / sum - if k == y { 1.0 } else { 0.0 }) / b as f32;
        }
    }
    m.g = g;
    let xs: [usize; R] = std::array::from_fn(|r| offsets[i0 + r]);
    let mut k0 = 0;
    while k0 + ACC_CLASSES <= c {
        accumulate::<V, R, ACC_CLASSES>(m, batch.x, xs, i0, k0);
        k0 += ACC_CLASSES;
    }
    if k0 < c {
        accumulate::<V, R, 1>(m, batch.x, xs, i0, k0);
    }
}

/// Cache lines of each of the next group's rows prefetched (8 measured best: 16 and the whole row
/// were slower, `examples/step_bench.rs`).
const PREFETCH_LINES: usize = 8;

#[inline(always)]
fn prefetch(x: &[f32], o: usize) {
    #[cfg(target_arch = "x86_64")]
    if o < x.len() {
        // SAFETY: a prefetch only hints the cache; the address is inside `x`.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                x.as_ptr().add(o).cast(),
            )
        }
    }
}

#[inline(always)]
fn body<V: Lanes>(m: &mut SoftmaxSgd, batch: Batch<'_>, update: bool) {
    let (b, s) = (batch.rows.len(), m.stride);
    let mut offsets = std::mem::take(&mut m.offsets);
    offsets.clear();
    offsets.extend(batch.rows.iter().map(|&r| r as usize * s));
    m.dw.fill(0.0);
    let mut i0 = 0;
    while i0 + ACC_ROWS <= b {
        // The first lines of the next group's rows, so that their misses overlap this group.
        for &o in offsets.iter().skip(i0 + ACC_ROWS).take(ACC_ROWS) {
            for l in 0..PREFETCH_LINES {
                prefetch(batch.x, o + l * 16);
            }
        }
        rows::<V, ACC_ROWS>(m, &batch, &offsets, i0);
        i0 += ACC_ROWS;
    }
    while i0 < b {
        rows::<V, 1>(m, &batch, &offsets, i0);
        i0 += 1;
    }
    m.offsets = offsets;
    if !update {
        return;
    }
    // d = dw + wd w; buf = d at the first step, else mu buf + d; w -= lr buf (buf = d when mu
    // is 0), block by block.
    let (lr, mu, wd, first) = (m.lr, m.momentum, m.weight_decay, !m.started);
    let (vlr, vmu, vwd) = (V::splat(-lr), V::splat(mu), V::splat(wd));
    let mut o = 0;
    while o < m.w.len() {
        let w = V::load(&m.w, o);
        let d = V::madd(w, vwd, V::load(&m.dw, o));
        let dir = if mu == 0.0 {
            d
        } else if first {
            d.store(&mut m.buf, o);
            d
        } else {
            let b = V::madd(V::load(&m.buf, o), vmu, d);
            b.store(&mut m.buf, o);
            b
        };
        V::madd(dir, vlr, w).store(&mut m.w, o);
        o += V::N;
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::{body, Batch, Lanes, Simd, SoftmaxSgd};
    use std::arch::x86_64::*;
    use std::sync::OnceLock;

    pub fn best() -> Simd {
        static BEST: OnceLock<Simd> = OnceLock::new();
        *BEST.get_or_init(|| {
            let avx2 = std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma");
            if avx2 && std::arch::is_x86_feature_detected!("avx512f") {
                Simd::Avx512
            } else if avx2 {
                Simd::Avx2
            } else {
                Simd::Portable
            }
        })
    }

    /// The 8-lane sum in the portable order: halves, then pairs, then the last two.
    #[inline(always)]
    unsafe fn sum8(v: __m256) -> f32 {
        let h = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let q = _mm_add_ps(h, _mm_movehl_ps(h, h));
        _mm_cvtss_f32(_mm_add_ss(q, _mm_shuffle_ps::<1>(q, q)))
    }

    /// Eight lanes in one AVX register, fused multiply-add. Only built inside [`run_avx2`].
    #[derive(Clone, Copy)]
    struct Avx(__m256);

    impl Lanes for Avx {
        const N: usize = 8;
        #[inline(always)]
        fn zero() -> Self {
            // SAFETY (all methods): only called from `run_avx2`, which requires AVX2 and FMA.
            Avx(unsafe { _mm256_setzero_ps() })
        }
        #[inline(always)]
        fn splat(v: f32) -> Self {
            Avx(unsafe { _mm256_set1_ps(v) })
        }
        #[inline(always)]
        fn load(x: &[f32], o: usize) -> Self {
            // `run` checked every row's offset; the column offsets stay below the stride.
            debug_assert!(o + Self::N <= x.len());
            Avx(unsafe { _mm256_loadu_ps(x.as_ptr().add(o)) })
        }
        #[inline(always)]
        fn madd(a: Self, b: Self, c: Self) -> Self {
            Avx(unsafe { _mm256_fmadd_ps(a.0, b.0, c.0) })
        }
        #[inline(always)]
        fn sum(self) -> f32 {
            unsafe { sum8(self.0) }
        }
        #[inline(always)]
        fn store(self, x: &mut [f32], o: usize) {
            debug_assert!(o + Self::N <= x.len());
            unsafe { _mm256_storeu_ps(x.as_mut_ptr().add(o), self.0) }
        }
    }

    /// Sixteen lanes in one AVX-512 register. Only built inside [`run_avx512`].
    #[derive(Clone, Copy)]
    struct Avx512(__m512);

    impl Lanes for Avx512 {
        const N: usize = 16;
        #[inline(always)]
        fn zero() -> Self {
            // SAFETY (all methods): only called from `run_avx512`, which requires AVX-512F.
            Avx512(unsafe { _mm512_setzero_ps() })
        }
        #[inline(always)]
        fn splat(v: f32) -> Self {
            Avx512(unsafe { _mm512_set1_ps(v) })
        }
        #[inline(always)]
        fn load(x: &[f32], o: usize) -> Self {
            debug_assert!(o + Self::N <= x.len());
            Avx512(unsafe { _mm512_loadu_ps(x.as_ptr().add(o)) })
        }
        #[inline(always)]
        fn madd(a: Self, b: Self, c: Self) -> Self {
            Avx512(unsafe { _mm512_fmadd_ps(a.0, b.0, c.0) })
        }
        #[inline(always)]
        fn sum(self) -> f32 {
            // Lanes i and i + 8 first, then the 8-lane order.
            unsafe {
                let lo = _mm512_castps512_ps256(self.0);
                let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(self.0)));
                sum8(_mm256_add_ps(lo, hi))
            }
        }
        #[inline(always)]
        fn store(self, x: &mut [f32], o: usize) {
            debug_assert!(o + Self::N <= x.len());
            unsafe { _mm512_storeu_ps(x.as_mut_ptr().add(o), self.0) }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn run_avx2(m: &mut SoftmaxSgd, batch: Batch<'_>, update: bool) {
        body::<Avx>(m, batch, update)
    }

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub unsafe fn run_avx512(m: &mut SoftmaxSgd, batch: Batch<'_>, update: bool) {
        body::<Avx512>(m, batch, update)
    }
}

#[cfg(test)]
mod tests {
    use super::exp;

    #[test]
    fn exp_is_within_2_ulp_of_the_library_exp() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let (got, want) = (exp(x) as f64, (x as f64).exp());
            let ulp = (want as f32).to_bits() as i64 - (got as f32).to_bits() as i64;
            worst = worst.max(ulp.abs() as f64);
        }
        assert!(worst <= 2.0, "exp is off by {worst} ulp");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-200.0), exp(-87.0));
    }
}
