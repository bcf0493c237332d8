//! The linear head's whole mini-batch step in one pass over buffers allocated once: logits,
//! softmax, the cross-entropy gradient and PyTorch's SGD update with momentum and weight decay.
//!
//! Rows are the features with a constant 1 appended (the bias column) and zero padding up to a
//! multiple of [`LANES`]; the padded weights get zero gradient and stay zero. Rows and weights
//! start on cache lines ([`Aligned`]). The hot loops work on blocks with a fixed summation
//! order, compiled three times ([`Simd`]): 16 lanes of AVX-512, 8 of AVX2 with FMA, 8 portable
//! ones; the widest the CPU has is chosen once per process. So one machine always gives the same
//! bits; the kernels differ from each other, and from a plain serial sum, only by rounding.
//!
//! [`SoftmaxSgd::pass`] can share each step between two threads: each scores half of the
//! batch's rows, then accumulates and updates half of the columns. Every value is still summed
//! in the order one thread sums it, so the bits are those of one thread; [`threads_for`] says
//! when it pays.

use crate::SgdMomentumConfig;

mod pair;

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

/// Training sets of at least this many rows are trained on two threads where
/// [`threads_for`] allows: below it two threads were not reliably faster, and at times much
/// slower (docs/performance.md).
pub const TWO_THREADS_FROM: usize = 16_384;

/// The threads for passes over `rows` training rows: two when there are at least
/// [`TWO_THREADS_FROM`], the machine has a second core and the caller is not one of rayon's
/// workers (a parallel evaluation already keeps every core busy with its runs); else one. The
/// bits are the same either way ([`SoftmaxSgd::with_threads`]).
pub fn threads_for(rows: usize) -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let two = rows >= TWO_THREADS_FROM
        && rayon::current_thread_index().is_none()
        && *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get())) >= 2;
    if two {
        2
    } else {
        1
    }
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
    threads: usize,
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
            threads: 1,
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

    /// Run each [`SoftmaxSgd::pass`] on `threads` threads (1 or 2; more count as 2). The bits
    /// are the same either way: each thread computes the logits of half of the rows, and the
    /// gradient and update of half of the columns, and every value is summed in the order one
    /// thread sums it.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.clamp(1, 2);
        self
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

    /// One pass over `order`: a step on each `batch_size` rows of it in turn (the last batch
    /// may be shorter), on the threads [`SoftmaxSgd::with_threads`] set.
    pub fn pass(&mut self, x: &[f32], order: &[u32], batch_size: usize, labels: &[u32]) {
        assert!(batch_size > 0, "batches of 0 rows");
        let s = self.stride;
        // One class, or batches of one row, leave nothing to share.
        if self.threads == 1 || self.classes < 2 || batch_size < 2 {
            for rows in order.chunks(batch_size) {
                self.step(Batch { x, rows, labels });
            }
            return;
        }
        assert!(
            batch_size.min(order.len()) * self.classes <= self.g.len(),
            "batches of {batch_size} rows"
        );
        self.check_rows(x, order, labels);
        if order.is_empty() {
            return;
        }
        let shared = Shared {
            w: self.w.as_mut_ptr(),
            buf: self.buf.as_mut_ptr(),
            g: self.g.as_mut_ptr(),
            classes: self.classes,
            stride: s,
            hyper: (self.lr, self.momentum, self.weight_decay),
            started: self.started,
            x,
            order,
            batch_size,
            labels,
            barrier: pair::Barrier::default(),
        };
        let simd = self.simd;
        std::thread::scope(|scope| {
            scope.spawn(|| pass_on(simd, &shared, 1));
            pass_on(simd, &shared, 0);
        });
        self.started = true;
    }

    fn run(&mut self, batch: Batch<'_>, update: bool) {
        let b = batch.rows.len();
        assert!(
            b > 0 && b * self.classes <= self.g.len(),
            "batch of {b} rows"
        );
        self.check_rows(batch.x, batch.rows, batch.labels);
        self.dispatch(batch, update);
    }

    /// Every row of `rows` lies inside `x` and has a label below `classes`: what the kernels'
    /// unchecked loads rely on.
    fn check_rows(&self, x: &[f32], rows: &[u32], labels: &[u32]) {
        for &r in rows {
            let r = r as usize;
            assert!((r + 1) * self.stride <= x.len() && r < labels.len());
            assert!((labels[r] as usize) < self.classes);
        }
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
    /// Reads `N` values from `x[o..]`.
    /// # Safety
    /// `o + N <= x.len()`, and the CPU has the instructions of the implementation.
    unsafe fn load(x: &[f32], o: usize) -> Self;
    /// `a * b + c`, lane by lane.
    fn madd(a: Self, b: Self, c: Self) -> Self;
    /// Writes the `N` values to `x[o..]`.
    /// # Safety
    /// `o + N <= x.len()`, and the CPU has the instructions of the implementation.
    unsafe fn store(self, x: &mut [f32], o: usize);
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
    unsafe fn load(x: &[f32], o: usize) -> Self {
        Portable(x[o..o + PORTABLE].try_into().expect("a block"))
    }
    #[inline(always)]
    fn madd(a: Self, b: Self, c: Self) -> Self {
        Portable(std::array::from_fn(|l| a.0[l] * b.0[l] + c.0[l]))
    }
    #[inline(always)]
    unsafe fn store(self, x: &mut [f32], o: usize) {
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
    // What makes the loads below in bounds, checked once per tile.
    assert!(stride.is_multiple_of(V::N));
    assert!(xs.iter().all(|&r| r + stride <= x.len()) && ws.iter().all(|&k| k + stride <= w.len()));
    let mut acc = [[V::zero(); K]; R];
    let mut o = 0;
    while o < stride {
        // SAFETY: o + N <= stride, and every offset plus the stride is in bounds (asserted);
        // the caller's instructions are enabled (see `Lanes`' implementations).
        let xv: [V; R] = std::array::from_fn(|r| unsafe { V::load(x, xs[r] + o) });
        for k in 0..K {
            let wv = unsafe { V::load(w, ws[k] + o) };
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

/// Logits of `R` rows (offsets `xs` into `x`) for the classes `classes`, into `g` (`R` rows of
/// `c`, the first for `classes.start`).
#[inline(always)]
fn logits_rows<V: Lanes, const R: usize>(
    (w, s): (&[f32], usize),
    x: &[f32],
    xs: [usize; R],
    classes: std::ops::Range<usize>,
    (g, c): (&mut [f32], usize),
) {
    let mut k0 = classes.start;
    while k0 + CLASS_TILE <= classes.end {
        logits_tile::<V, R, CLASS_TILE>(w, s, c, x, xs, k0, classes.start, g);
        k0 += CLASS_TILE;
    }
    let k = classes.start;
    match classes.end - k0 {
        0 => {}
        1 => logits_tile::<V, R, 1>(w, s, c, x, xs, k0, k, g),
        2 => logits_tile::<V, R, 2>(w, s, c, x, xs, k0, k, g),
        _ => logits_tile::<V, R, 3>(w, s, c, x, xs, k0, k, g),
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn logits_tile<V: Lanes, const R: usize, const K: usize>(
    w: &[f32],
    s: usize,
    c: usize,
    x: &[f32],
    xs: [usize; R],
    k0: usize,
    first: usize,
    g: &mut [f32],
) {
    let ws = std::array::from_fn(|k| (k0 + k) * s);
    let t = dot_tile::<V, R, K>(x, xs, w, ws, s);
    for r in 0..R {
        g[r * c + k0 - first..][..K].copy_from_slice(&t[r]);
    }
}

/// `dw[k] += Σ_r g[r][k0 + k] x_r` for the `K` class rows in `dw`, over `R` rows at offsets
/// `xs` into `x`; `g` holds the rows' gradients, `c` a row. Each value sums its rows in their
/// order, whatever the tile.
#[inline(always)]
fn accumulate<V: Lanes, const R: usize, const K: usize>(
    dw: [&mut [f32]; K],
    x: &[f32],
    xs: [usize; R],
    g: &[f32],
    c: usize,
    k0: usize,
) {
    let gk: [[V; K]; R] =
        std::array::from_fn(|r| std::array::from_fn(|k| V::splat(g[r * c + k0 + k])));
    let width = dw[0].len();
    // What makes the loads and stores below in bounds, checked once per tile.
    assert!(width.is_multiple_of(V::N) && dw.iter().all(|d| d.len() == width));
    assert!(xs.iter().all(|&r| r + width <= x.len()));
    let mut o = 0;
    while o < width {
        // SAFETY: o + N <= width, every row offset plus the width is in `x`, every `dw[k]` is
        // `width` long (asserted); the caller's instructions are enabled.
        let xv: [V; R] = std::array::from_fn(|r| unsafe { V::load(x, xs[r] + o) });
        for k in 0..K {
            let mut d = unsafe { V::load(dw[k], o) };
            for (g, xr) in gk.iter().zip(&xv) {
                d = V::madd(g[k], *xr, d);
            }
            unsafe { d.store(dw[k], o) };
        }
        o += V::N;
    }
}

/// The `K` rows of `dw` (rows of `s` values) from row `k0`.
#[inline(always)]
fn class_rows<const K: usize>(dw: &mut [f32], k0: usize, s: usize) -> [&mut [f32]; K] {
    let mut it = dw[k0 * s..(k0 + K) * s].chunks_exact_mut(s);
    std::array::from_fn(|_| it.next().expect("K class rows"))
}

/// The gradient's accumulation for `R` rows (offsets `xs` into `x`) and the classes
/// `classes`: `g` holds the rows' gradients, `c` a row; `dw` one row of `s` values per class
/// from `classes.start`.
#[inline(always)]
fn accumulate_rows<V: Lanes, const R: usize>(
    x: &[f32],
    xs: [usize; R],
    (g, c): (&[f32], usize),
    classes: std::ops::Range<usize>,
    dw: &mut [f32],
    s: usize,
) {
    let mut k0 = classes.start;
    while k0 + ACC_CLASSES <= classes.end {
        let rows = class_rows::<ACC_CLASSES>(dw, k0 - classes.start, s);
        accumulate::<V, R, ACC_CLASSES>(rows, x, xs, g, c, k0);
        k0 += ACC_CLASSES;
    }
    if k0 < classes.end {
        let rows = class_rows::<1>(dw, k0 - classes.start, s);
        accumulate::<V, R, 1>(rows, x, xs, g, c, k0);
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

/// `(softmax(z) - onehot(y)) / b` in place for the logits `g` of `rows` (of a batch of `b`):
/// each row less its largest logit, then one `exp` pass over all of them (which the compiler
/// vectorises), then the rows' sums. Every value is computed alone, so any split of a batch's
/// rows gives the same bits.
#[inline(always)]
fn softmax_gradient(g: &mut [f32], c: usize, rows: &[u32], labels: &[u32], b: usize) {
    for z in g.chunks_exact_mut(c) {
        let top = z.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        z.iter_mut().for_each(|v| *v -= top);
    }
    g.iter_mut().for_each(|v| *v = exp(*v));
    for (z, &r) in g.chunks_exact_mut(c).zip(rows) {
        let sum: f32 = z.iter().sum();
        let y = labels[r as usize] as usize;
        for (k, v) in z.iter_mut().enumerate() {
            *v = (*v / sum - if k == y { 1.0 } else { 0.0 }) / b as f32;
        }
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
    let (c, s, b) = (m.classes, m.stride, offsets.len());
    let g = &mut m.g[i0 * c..(i0 + R) * c];
    if R.is_multiple_of(ROW_TILE) {
        for p in (0..R).step_by(ROW_TILE) {
            let xs = std::array::from_fn(|r| offsets[i0 + p + r]);
            logits_rows::<V, ROW_TILE>((&m.w, s), batch.x, xs, 0..c, (&mut g[p * c..], c));
        }
    } else {
        for p in 0..R {
            let xs = [offsets[i0 + p]];
            logits_rows::<V, 1>((&m.w, s), batch.x, xs, 0..c, (&mut g[p * c..], c));
        }
    }
    softmax_gradient(g, c, &batch.rows[i0..i0 + R], batch.labels, b);
    let xs: [usize; R] = std::array::from_fn(|r| offsets[i0 + r]);
    accumulate_rows::<V, R>(batch.x, xs, (g, c), 0..c, &mut m.dw, s);
}

/// Cache lines of each of the next group's rows prefetched (8 measured best: 16 and the whole row
/// were slower, `examples/step_bench.rs`).
const PREFETCH_LINES: usize = 8;

/// Hints the cache line of `x[o]` in: into L1 and L2, or with `L2_ONLY` into L2 (for a whole
/// batch's rows, a step ahead).
#[inline(always)]
fn prefetch<const L2_ONLY: bool>(x: &[f32], o: usize) {
    #[cfg(target_arch = "x86_64")]
    if o < x.len() {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0, _MM_HINT_T1};
        // SAFETY: a prefetch only hints the cache; the address is inside `x`.
        unsafe {
            let p = x.as_ptr().add(o).cast();
            match L2_ONLY {
                true => _mm_prefetch::<_MM_HINT_T1>(p),
                false => _mm_prefetch::<_MM_HINT_T0>(p),
            }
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
                prefetch::<false>(batch.x, o + l * 16);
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
    apply_update::<V>(
        &mut m.w,
        &m.dw,
        &mut m.buf,
        (m.lr, m.momentum, m.weight_decay),
        !m.started,
    );
}

/// `d = dw + wd w`; `buf = d` at the first step, else `mu buf + d`; `w -= lr buf` (`buf = d`
/// when `mu` is 0), block by block: each value alone, so any split of the columns gives the
/// same bits.
#[inline(always)]
fn apply_update<V: Lanes>(
    w: &mut [f32],
    dw: &[f32],
    buf: &mut [f32],
    (lr, mu, wd): (f32, f32, f32),
    first: bool,
) {
    let (vlr, vmu, vwd) = (V::splat(-lr), V::splat(mu), V::splat(wd));
    // What makes the loads and stores below in bounds, checked once.
    assert!(
        w.len().is_multiple_of(V::N) && dw.len() == w.len() && (mu == 0.0 || buf.len() == w.len())
    );
    let mut o = 0;
    while o < w.len() {
        // SAFETY: o + N <= w.len(), which is `dw`'s length and, when `buf` is used, its length
        // (asserted); the caller's instructions are enabled.
        unsafe {
            let wv = V::load(w, o);
            let d = V::madd(wv, vwd, V::load(dw, o));
            let dir = if mu == 0.0 {
                d
            } else if first {
                d.store(buf, o);
                d
            } else {
                let b = V::madd(V::load(buf, o), vmu, d);
                b.store(buf, o);
                b
            };
            V::madd(dir, vlr, wv).store(w, o);
        }
        o += V::N;
    }
}

/// What the two threads of a [`SoftmaxSgd::pass`] share: the model's buffers as pointers (each
/// thread makes slices only of what it may touch in the phase it is in), and the pass.
struct Shared<'a> {
    w: *mut f32,
    buf: *mut f32,
    g: *mut f32,
    classes: usize,
    stride: usize,
    /// Learning rate, momentum and weight decay.
    hyper: (f32, f32, f32),
    started: bool,
    x: &'a [f32],
    order: &'a [u32],
    batch_size: usize,
    labels: &'a [u32],
    barrier: pair::Barrier,
}

// SAFETY: the threads touch the buffers behind the pointers as `two_threads` describes: in
// each phase every value is written by one thread at most, and read by none other.
unsafe impl Sync for Shared<'_> {}

fn pass_on(simd: Simd, shared: &Shared<'_>, t: usize) {
    #[cfg(target_arch = "x86_64")]
    match simd {
        // SAFETY: `simd` is never wider than the CPU has; `pass` checked every row index.
        Simd::Avx512 => return unsafe { simd::pass_avx512(shared, t) },
        Simd::Avx2 => return unsafe { simd::pass_avx2(shared, t) },
        Simd::Portable => {}
    }
    let _ = simd;
    two_threads::<Portable>(shared, t);
}

/// The rows of a batch of `b` that thread `t` of a two-thread pass scores: thread 0 the first
/// half.
fn rows_of(t: usize, b: usize) -> std::ops::Range<usize> {
    if t == 0 {
        0..b / 2
    } else {
        b / 2..b
    }
}

/// The columns of rows of `s` values that thread `t` of a two-thread pass accumulates and
/// updates: thread 0 the first half of the blocks of [`LANES`].
fn columns_of(t: usize, s: usize) -> std::ops::Range<usize> {
    let half = s / LANES / 2 * LANES;
    if t == 0 {
        0..half
    } else {
        half..s
    }
}

/// Thread `t` (0 or 1) of a two-thread pass. For each batch, two phases:
/// 1. the logits and softmax gradients of half of the batch's rows (thread 0 the first half),
///    for every class, into their rows of the shared `g`;
/// 2. after a barrier, the gradient of half of the columns (thread 0 the first half) over all
///    the rows in their order, then the update of those columns of every class's weights;
///    then a barrier, since the next phase 1 reads all the weights. Meanwhile it prefetches
///    its rows of the next batch, whole, into L2, which phase 1 would otherwise wait for.
///
/// A row's logits, and a column's sums, are summed as one thread sums them, so the bits are
/// those of one thread. Each thread reads only its half of the rows from memory in phase 1,
/// and half of every row in phase 2, with every class's weights in each tile.
#[inline(always)]
fn two_threads<V: Lanes>(sh: &Shared<'_>, t: usize) {
    let (c, s) = (sh.classes, sh.stride);
    let cols = columns_of(t, s);
    let width = cols.len();
    let mut dw = vec![0f32; c * width];
    let mut first = !sh.started;
    let mut batches = sh.order.chunks(sh.batch_size).peekable();
    while let Some(rows) = batches.next() {
        let b = rows.len();
        let mine = rows_of(t, b);
        // This thread's rows of the next batch, fetched whole during phase 2.
        let next = batches.peek().map_or(&[][..], |n| &n[rows_of(t, n.len())]);
        let ahead = next.len().div_ceil((b / ACC_ROWS).max(1));
        {
            // SAFETY: nobody writes `w` in this phase; rows `mine` of `g` are this thread's.
            let w = unsafe { std::slice::from_raw_parts(sh.w, c * s) };
            let g =
                unsafe { std::slice::from_raw_parts_mut(sh.g.add(mine.start * c), mine.len() * c) };
            let mut i = mine.start;
            while i < mine.end {
                if (i - mine.start).is_multiple_of(ACC_ROWS) {
                    // The first lines of the next group's rows, as the one-thread step does.
                    let next = rows.get(i + ACC_ROWS..mine.end.min(i + 2 * ACC_ROWS));
                    for &r in next.unwrap_or(&[]) {
                        for l in 0..PREFETCH_LINES {
                            prefetch::<false>(sh.x, r as usize * s + l * 16);
                        }
                    }
                }
                let out = (&mut g[(i - mine.start) * c..], c);
                if i + ROW_TILE <= mine.end {
                    let xs = std::array::from_fn(|r| rows[i + r] as usize * s);
                    logits_rows::<V, ROW_TILE>((w, s), sh.x, xs, 0..c, out);
                    i += ROW_TILE;
                } else {
                    logits_rows::<V, 1>((w, s), sh.x, [rows[i] as usize * s], 0..c, out);
                    i += 1;
                }
            }
            softmax_gradient(g, c, &rows[mine], sh.labels, b);
        }
        sh.barrier.wait();
        if width > 0 {
            // SAFETY: nobody writes `g` in this phase; only this thread touches its columns of
            // `w` and `buf`.
            let g = unsafe { std::slice::from_raw_parts(sh.g, b * c) };
            dw.fill(0.0);
            let mut i = 0;
            while i + ACC_ROWS <= b {
                let k = i / ACC_ROWS * ahead;
                for &r in next.get(k..next.len().min(k + ahead)).unwrap_or(&[]) {
                    for l in (0..s).step_by(16) {
                        prefetch::<true>(sh.x, r as usize * s + l);
                    }
                }
                let xs = std::array::from_fn(|r| rows[i + r] as usize * s + cols.start);
                let g = (&g[i * c..], c);
                accumulate_rows::<V, ACC_ROWS>(sh.x, xs, g, 0..c, &mut dw, width);
                i += ACC_ROWS;
            }
            while i < b {
                let xs = [rows[i] as usize * s + cols.start];
                let g = (&g[i * c..], c);
                accumulate_rows::<V, 1>(sh.x, xs, g, 0..c, &mut dw, width);
                i += 1;
            }
            for (k, dw) in dw.chunks_exact(width).enumerate() {
                let at = k * s + cols.start;
                let w = unsafe { std::slice::from_raw_parts_mut(sh.w.add(at), width) };
                let buf = unsafe { std::slice::from_raw_parts_mut(sh.buf.add(at), width) };
                apply_update::<V>(w, dw, buf, sh.hyper, first);
            }
        }
        sh.barrier.wait();
        first = false;
    }
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::{body, two_threads, Batch, Lanes, Shared, Simd, SoftmaxSgd};
    use std::arch::x86_64::*;
    use std::sync::OnceLock;

    pub fn best() -> Simd {
        static BEST: OnceLock<Simd> = OnceLock::new();
        *BEST.get_or_init(|| {
            let avx2 = std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma");
            if avx2
                && curio_core::kernels::avx512_allowed()
                && std::arch::is_x86_feature_detected!("avx512f")
            {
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
        unsafe fn load(x: &[f32], o: usize) -> Self {
            debug_assert!(o + Self::N <= x.len());
            Avx(_mm256_loadu_ps(x.as_ptr().add(o)))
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
        unsafe fn store(self, x: &mut [f32], o: usize) {
            debug_assert!(o + Self::N <= x.len());
            _mm256_storeu_ps(x.as_mut_ptr().add(o), self.0)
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
        unsafe fn load(x: &[f32], o: usize) -> Self {
            debug_assert!(o + Self::N <= x.len());
            Avx512(_mm512_loadu_ps(x.as_ptr().add(o)))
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
        unsafe fn store(self, x: &mut [f32], o: usize) {
            debug_assert!(o + Self::N <= x.len());
            _mm512_storeu_ps(x.as_mut_ptr().add(o), self.0)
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

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn pass_avx2(shared: &Shared<'_>, t: usize) {
        two_threads::<Avx>(shared, t)
    }

    #[target_feature(enable = "avx512f,avx2,fma")]
    pub unsafe fn pass_avx512(shared: &Shared<'_>, t: usize) {
        two_threads::<Avx512>(shared, t)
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
