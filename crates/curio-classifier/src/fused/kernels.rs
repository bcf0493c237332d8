//! The kernels of one step: logits, softmax and its gradient, the gradient's accumulation and
//! the momentum update, in blocks of [`Lanes`] with a fixed summation order.

use super::lanes::Lanes;
use super::{Batch, SoftmaxSgd, ACC_CLASSES, ACC_ROWS, CLASS_TILE, ROW_TILE};

/// Logits for `R` rows (offsets into `x`) and `K` classes (offsets into `w`) at once.
#[inline(always)]
pub(super) fn dot_tile<V: Lanes, const R: usize, const K: usize>(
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
pub(super) fn logits_rows<V: Lanes, const R: usize>(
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
pub(super) fn logits_tile<V: Lanes, const R: usize, const K: usize>(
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
pub(super) fn accumulate<V: Lanes, const R: usize, const K: usize>(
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
pub(super) fn class_rows<const K: usize>(dw: &mut [f32], k0: usize, s: usize) -> [&mut [f32]; K] {
    let mut it = dw[k0 * s..(k0 + K) * s].chunks_exact_mut(s);
    std::array::from_fn(|_| it.next().expect("K class rows"))
}

/// The gradient's accumulation for `R` rows (offsets `xs` into `x`) and the classes
/// `classes`: `g` holds the rows' gradients, `c` a row; `dw` one row of `s` values per class
/// from `classes.start`.
#[inline(always)]
pub(super) fn accumulate_rows<V: Lanes, const R: usize>(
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
pub(super) fn exp(x: f32) -> f32 {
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
pub(super) fn softmax_gradient(g: &mut [f32], c: usize, rows: &[u32], labels: &[u32], b: usize) {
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
pub(super) fn rows<V: Lanes, const R: usize>(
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
pub(super) const PREFETCH_LINES: usize = 8;

/// Hints the cache line of `x[o]` in: into L1 and L2, or with `L2_ONLY` into L2 (for a whole
/// batch's rows, a step ahead).
#[inline(always)]
pub(super) fn prefetch<const L2_ONLY: bool>(x: &[f32], o: usize) {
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
pub(super) fn body<V: Lanes>(m: &mut SoftmaxSgd, batch: Batch<'_>, update: bool) {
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
pub(super) fn apply_update<V: Lanes>(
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
