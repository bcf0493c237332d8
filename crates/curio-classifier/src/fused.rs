//! The linear head's whole mini-batch step in one pass over buffers allocated once: logits,
//! softmax, the cross-entropy gradient and PyTorch's SGD update with momentum and weight decay.
//!
//! Rows are the features with a constant 1 appended (the bias column) and zero padding up to a
//! multiple of [`LANES`]; the padded weights get zero gradient and stay zero. The hot loops work
//! on [`LANES`]-wide blocks with a fixed summation order, compiled twice: with AVX2 and FMA when
//! the CPU has them (chosen once per process), and portable otherwise. So one machine always
//! gives the same bits; the result differs from a plain serial sum only by rounding.

use crate::SgdMomentumConfig;

/// Width of the blocks the kernels work on; a row's stride is a multiple of it.
pub const LANES: usize = 8;
/// Rows whose logits are computed together.
const ROW_TILE: usize = 2;
/// Classes whose logits are computed together.
const CLASS_TILE: usize = 4;
/// Rows whose gradients are accumulated together (each `dw` block is loaded and stored once
/// per this many rows), and classes per accumulation pass.
const ACC_ROWS: usize = 4;
const ACC_CLASSES: usize = 2;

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
    w: Vec<f32>,
    buf: Vec<f32>,
    started: bool,
    g: Vec<f32>,
    dw: Vec<f32>,
    offsets: Vec<usize>,
    /// A batch's rows copied together (see [`GATHER_ABOVE`]), their labels, and `0..max_batch`.
    gathered: Vec<f32>,
    gathered_labels: Vec<u32>,
    identity: Vec<u32>,
}

/// Above this many bytes of rows (well past L2), a batch is first copied into one contiguous
/// block: the step then reads memory it just wrote instead of 64 scattered rows, each starting
/// with cache misses that its arithmetic waits on (`examples/step_bench.rs`: 38.5 → 34.2 µs per
/// step from 20,000 rows, but 31.0 → 33.9 µs from 4,000). The copy changes where the rows are,
/// not which rows or in which order, so the result is the same bit for bit.
const GATHER_ABOVE: usize = 16 << 20;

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
            buf: vec![0.0; w.len()],
            dw: vec![0.0; w.len()],
            w,
            started: false,
            g: vec![0.0; max_batch * classes],
            offsets: Vec::with_capacity(max_batch),
            gathered: Vec::with_capacity(max_batch * stride),
            gathered_labels: Vec::with_capacity(max_batch),
            identity: (0..max_batch as u32).collect(),
        }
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
        if std::mem::size_of_val(batch.x) > GATHER_ABOVE {
            let (mut x, mut labels) = (
                std::mem::take(&mut self.gathered),
                std::mem::take(&mut self.gathered_labels),
            );
            x.clear();
            labels.clear();
            for &r in batch.rows {
                let r = r as usize;
                x.extend_from_slice(&batch.x[r * s..(r + 1) * s]);
                labels.push(batch.labels[r]);
            }
            let identity = std::mem::take(&mut self.identity);
            self.dispatch(
                Batch {
                    x: &x,
                    rows: &identity[..b],
                    labels: &labels,
                },
                update,
            );
            (self.gathered, self.gathered_labels, self.identity) = (x, labels, identity);
            return;
        }
        self.dispatch(batch, update);
    }

    fn dispatch(&mut self, batch: Batch<'_>, update: bool) {
        #[cfg(target_arch = "x86_64")]
        if simd::avx2() {
            // SAFETY: the CPU has AVX2 and FMA; `run` checked every row index of the batch.
            unsafe { simd::run_avx2(self, batch, update) };
            return;
        }
        body::<Portable>(self, batch, update);
    }
}

/// The block operations the kernels are written in: [`LANES`] f32 lanes.
trait Lanes: Copy {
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

/// The portable blocks: plain arrays, a separate multiply and add.
#[derive(Clone, Copy)]
struct Portable([f32; LANES]);

impl Lanes for Portable {
    #[inline(always)]
    fn zero() -> Self {
        Portable([0.0; LANES])
    }
    #[inline(always)]
    fn splat(v: f32) -> Self {
        Portable([v; LANES])
    }
    #[inline(always)]
    fn load(x: &[f32], o: usize) -> Self {
        Portable(x[o..o + LANES].try_into().expect("a block"))
    }
    #[inline(always)]
    fn madd(a: Self, b: Self, c: Self) -> Self {
        Portable(std::array::from_fn(|l| a.0[l] * b.0[l] + c.0[l]))
    }
    #[inline(always)]
    fn store(self, x: &mut [f32], o: usize) {
        x[o..o + LANES].copy_from_slice(&self.0);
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
        o += LANES;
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
        o += LANES;
    }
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
    // (softmax(z) - onehot(y)) / b, row by row.
    for i in i0..i0 + R {
        let z = &mut g[i * c..(i + 1) * c];
        let top = z.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for v in z.iter_mut() {
            *v = (*v - top).exp();
            sum += *v;
        }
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

#[inline(always)]
fn body<V: Lanes>(m: &mut SoftmaxSgd, batch: Batch<'_>, update: bool) {
    let (b, s) = (batch.rows.len(), m.stride);
    let mut offsets = std::mem::take(&mut m.offsets);
    offsets.clear();
    offsets.extend(batch.rows.iter().map(|&r| r as usize * s));
    m.dw.fill(0.0);
    let mut i0 = 0;
    while i0 + ACC_ROWS <= b {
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
        o += LANES;
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::{body, Batch, Lanes, SoftmaxSgd, LANES};
    use std::arch::x86_64::*;
    use std::sync::OnceLock;

    pub fn avx2() -> bool {
        static HAS: OnceLock<bool> = OnceLock::new();
        *HAS.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        })
    }

    /// Eight lanes in one AVX register, fused multiply-add. Only built inside [`run_avx2`].
    #[derive(Clone, Copy)]
    struct Avx(__m256);

    impl Lanes for Avx {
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
            debug_assert!(o + LANES <= x.len());
            Avx(unsafe { _mm256_loadu_ps(x.as_ptr().add(o)) })
        }
        #[inline(always)]
        fn madd(a: Self, b: Self, c: Self) -> Self {
            Avx(unsafe { _mm256_fmadd_ps(a.0, b.0, c.0) })
        }
        #[inline(always)]
        fn sum(self) -> f32 {
            // The same order as the portable sum: halves, then pairs, then the last two.
            unsafe {
                let h = _mm_add_ps(
                    _mm256_castps256_ps128(self.0),
                    _mm256_extractf128_ps::<1>(self.0),
                );
                let q = _mm_add_ps(h, _mm_movehl_ps(h, h));
                _mm_cvtss_f32(_mm_add_ss(q, _mm_shuffle_ps::<1>(q, q)))
            }
        }
        #[inline(always)]
        fn store(self, x: &mut [f32], o: usize) {
            debug_assert!(o + LANES <= x.len());
            unsafe { _mm256_storeu_ps(x.as_mut_ptr().add(o), self.0) }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn run_avx2(m: &mut SoftmaxSgd, batch: Batch<'_>, update: bool) {
        body::<Avx>(m, batch, update)
    }
}
