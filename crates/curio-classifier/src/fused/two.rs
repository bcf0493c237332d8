//! One step shared by two threads: each scores half of the batch's rows, then accumulates and
//! updates half of the columns, every value summed in the order one thread sums it.

use super::kernels::*;
use super::lanes::{Lanes, Portable};
#[cfg(target_arch = "x86_64")]
use super::simd;
use super::{pair, Simd, ACC_ROWS, LANES, ROW_TILE};

/// What the two threads of a [`SoftmaxSgd::pass`] share: the model's buffers as pointers (each
/// thread makes slices only of what it may touch in the phase it is in), and the pass.
pub(super) struct Shared<'a> {
    pub(super) w: *mut f32,
    pub(super) buf: *mut f32,
    pub(super) g: *mut f32,
    pub(super) classes: usize,
    pub(super) stride: usize,
    /// Learning rate, momentum and weight decay.
    pub(super) hyper: (f32, f32, f32),
    pub(super) started: bool,
    pub(super) x: &'a [f32],
    pub(super) order: &'a [u32],
    pub(super) batch_size: usize,
    pub(super) labels: &'a [u32],
    pub(super) barrier: pair::Barrier,
}

// SAFETY: the threads touch the buffers behind the pointers as `two_threads` describes: in
// each phase every value is written by one thread at most, and read by none other.
unsafe impl Sync for Shared<'_> {}

pub(super) fn pass_on(simd: Simd, shared: &Shared<'_>, t: usize) {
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
pub(super) fn rows_of(t: usize, b: usize) -> std::ops::Range<usize> {
    if t == 0 {
        0..b / 2
    } else {
        b / 2..b
    }
}

/// The columns of rows of `s` values that thread `t` of a two-thread pass accumulates and
/// updates: thread 0 the first half of the blocks of [`LANES`].
pub(super) fn columns_of(t: usize, s: usize) -> std::ops::Range<usize> {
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
pub(super) fn two_threads<V: Lanes>(sh: &Shared<'_>, t: usize) {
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
