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

mod kernels;
mod lanes;
mod pair;
#[cfg(target_arch = "x86_64")]
mod simd;
mod two;

use kernels::body;
use lanes::Portable;
use two::{pass_on, Shared};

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
