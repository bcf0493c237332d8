//! The depthwise convolutions of the engine: each output pixel's taps summed in (ky, kx) order
//! after the bias, channel-vectorised in registers (AVX2 or AVX-512) with a scalar path.

use super::{activate, pad_for, Buf, Folded, Map, Plane};
#[cfg(target_arch = "x86_64")]
use super::{avx512, fma, lanes};
use crate::layers::{Act, ConvBn, Padding};
use crate::ops::Pad;
use candle_core::Result;

/// The in-bounds taps of one output pixel: kernel rows and columns, and its first input column
/// before padding (`ox * stride`).
#[cfg(target_arch = "x86_64")]
struct Taps {
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
    x0: usize,
}

/// A depthwise k x k convolution: weights `(k * k) x c`, tap-major.
#[derive(Debug, Clone)]
pub(super) struct Depthwise {
    pub(super) c: usize,
    pub(super) k: usize,
    pub(super) stride: usize,
    pub(super) padding: Padding,
    f: Folded,
}

impl Depthwise {
    pub(super) fn from_conv(conv: &ConvBn) -> Result<Self> {
        let (c, _, k, _) = conv.weight().dims4()?;
        // (c, 1, ky, kx) -> (ky, kx, c).
        let w = conv.weight().reshape((c, k * k))?.t()?.contiguous()?;
        Ok(Self {
            c,
            k,
            stride: conv.stride(),
            padding: conv.padding(),
            f: Folded::new(conv, &w)?,
        })
    }

    pub(super) fn run(&self, x: &Map) -> Map {
        debug_assert_eq!(x.c, self.c);
        let (k, s) = (self.k, self.stride);
        let p = pad_for(self.padding, x.h, x.w, k, s);
        let oh = Pad::out_len(x.h, k, s, p.top, p.bottom);
        let ow = Pad::out_len(x.w, k, s, p.left, p.right);
        let c = self.c;
        let mut data = Buf::new(x.n * oh * ow * c);
        for (i, image) in data.chunks_exact_mut(oh * ow * c).enumerate() {
            self.rows(x.plane(i), x.h, p, 0, image);
        }
        Map {
            n: x.n,
            h: oh,
            w: ow,
            c,
            data,
        }
    }

    /// Output rows `o0..` of one image of `h` rows, padded as `p`, into `data` (whole output
    /// rows): `x` must hold every input row they read.
    pub(super) fn rows(&self, x: Plane<'_>, h: usize, p: Pad, o0: usize, data: &mut [f32]) {
        let (k, s, c) = (self.k, self.stride, self.c);
        let ow = Pad::out_len(x.w, k, s, p.left, p.right);
        for (oy, out) in data.chunks_exact_mut(ow * c).enumerate() {
            let oy = o0 + oy;
            // In-bounds kernel rows: input row oy * s + ky - top.
            let y0 = oy * s;
            let ky0 = p.top.saturating_sub(y0);
            let ky1 = k.min((h + p.top).saturating_sub(y0));
            let rows = ky0..ky1;
            // Columns whose taps are all in bounds: ox * s >= left and ox * s + k <= w + left.
            let lo = p.left.div_ceil(s).min(ow);
            let hi = if x.w + p.left >= k {
                ((x.w + p.left - k) / s + 1).clamp(lo, ow)
            } else {
                lo
            };
            #[cfg(target_arch = "x86_64")]
            if c.is_multiple_of(16) && avx512() {
                // SAFETY (both calls): the CPU has AVX-512F (checked by `avx512`).
                unsafe { self.border_avx512(x, p, oy, [0..lo, hi..ow], rows.clone(), out) };
                // SAFETY: as above; `lo..hi` are columns whose taps are all in bounds.
                unsafe { self.interior_avx512(x, p, oy, lo..hi, rows, out) };
                continue;
            }
            #[cfg(target_arch = "x86_64")]
            if c.is_multiple_of(8) && fma() {
                // SAFETY (both calls): the CPU has AVX2 and FMA (checked by `fma`).
                unsafe { self.border_avx2(x, p, oy, [0..lo, hi..ow], rows.clone(), out) };
                // SAFETY: as above; `lo..hi` are columns whose taps are all in bounds.
                unsafe { self.interior_avx2(x, p, oy, lo..hi, rows, out) };
                continue;
            }
            for ox in 0..ow {
                self.pixel::<false>(x, p, oy, ox, rows.clone(), &mut out[ox * c..][..c]);
            }
        }
    }

    /// The border pixels `spans` of output row `oy` (`out`: the whole row) in AVX2 registers.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `c` is a multiple of 8; `rows` are the row's in-bounds kernel
    /// rows.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn border_avx2(
        &self,
        x: Plane<'_>,
        p: Pad,
        oy: usize,
        spans: [std::ops::Range<usize>; 2],
        rows: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        self.border::<lanes::Avx>(x, p, oy, spans, rows, out)
    }

    /// [`Self::border_avx2`] in AVX-512 registers (`c` a multiple of 16).
    ///
    /// # Safety
    /// As for [`Self::border_avx2`], with AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn border_avx512(
        &self,
        x: Plane<'_>,
        p: Pad,
        oy: usize,
        spans: [std::ops::Range<usize>; 2],
        rows: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        self.border::<lanes::Avx512>(x, p, oy, spans, rows, out)
    }

    /// [`Self::pixel`] for the pixels `spans` of output row `oy`, their channels in registers:
    /// four blocks of `V::N` channels at a time for every pixel, so that a block's weights
    /// stay in L1 across the row. The same sums in the same order, then the scalar
    /// activation's results, so the same bits.
    ///
    /// # Safety
    /// The CPU has `V`'s instructions, `c` is a multiple of `V::N`, and `rows` are the in-bounds
    /// kernel rows of output row `oy`.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn border<V: lanes::Lanes>(
        &self,
        x: Plane<'_>,
        p: Pad,
        oy: usize,
        spans: [std::ops::Range<usize>; 2],
        rows: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        let (k, s, c) = (self.k, self.stride, self.c);
        assert!(c.is_multiple_of(V::N) && self.f.w.len() == k * k * c);
        let pixels = || spans[0].clone().chain(spans[1].clone());
        let taps = |ox: usize| {
            let x0 = ox * s;
            let cols = p.left.saturating_sub(x0)..k.min((x.w + p.left).saturating_sub(x0));
            Taps {
                rows: rows.clone(),
                cols,
                x0,
            }
        };
        for ox in pixels() {
            let t = taps(ox);
            assert!((ox + 1) * c <= out.len());
            if !t.rows.is_empty() && !t.cols.is_empty() {
                let last = (oy * s + t.rows.end - 1 - p.top - x.r0) * x.w + t.x0 + t.cols.end - 1;
                assert!((last - p.left + 1) * c <= x.data.len());
            }
        }
        let mut cb = 0;
        while cb + 4 * V::N <= c {
            for ox in pixels() {
                self.border_block::<V, 4>(x, p, oy, &taps(ox), cb, &mut out[ox * c..][..c]);
            }
            cb += 4 * V::N;
        }
        while cb < c {
            for ox in pixels() {
                self.border_block::<V, 1>(x, p, oy, &taps(ox), cb, &mut out[ox * c..][..c]);
            }
            cb += V::N;
        }
        if matches!(self.f.act, Act::Relu) {
            for ox in pixels() {
                for v in &mut out[ox * c..][..c] {
                    *v = activate(*v, self.f.act);
                }
            }
        }
    }

    /// Channels `cb..cb + B * V::N` of one border pixel, activated unless by `Relu`.
    ///
    /// # Safety
    /// As for [`Self::border`], which has checked the bounds.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn border_block<V: lanes::Lanes, const B: usize>(
        &self,
        x: Plane<'_>,
        p: Pad,
        oy: usize,
        taps: &Taps,
        cb: usize,
        out: &mut [f32],
    ) {
        let (k, s, c) = (self.k, self.stride, self.c);
        let (xp, wp) = (x.data.as_ptr(), self.f.w.as_ptr());
        let bp = self.f.bias.as_ptr().add(cb);
        let mut acc = [V::load(bp); B];
        for (j, a) in acc.iter_mut().enumerate() {
            *a = V::load(bp.add(j * V::N));
        }
        for ky in taps.rows.clone() {
            let row = (oy * s + ky - p.top - x.r0) * x.w;
            for kx in taps.cols.clone() {
                let xi = xp.add((row + taps.x0 + kx - p.left) * c + cb);
                let wi = wp.add((ky * k + kx) * c + cb);
                for (j, a) in acc.iter_mut().enumerate() {
                    *a = V::madd(V::load(xi.add(j * V::N)), V::load(wi.add(j * V::N)), *a);
                }
            }
        }
        let op = out.as_mut_ptr().add(cb);
        let act = self.f.act;
        for (j, a) in acc.iter().enumerate() {
            // Relu is left to the caller's scalar loop.
            let v = match act {
                Act::Relu => *a,
                _ => a.clamp_as_scalar(act),
            };
            v.store(op.add(j * V::N));
        }
    }

    /// One output pixel, any position: its in-bounds taps summed in (ky, kx) order after the
    /// bias. The portable path runs it with plain multiply-adds; with `FMA` (fused ones) it is
    /// the reference the vector kernels' bits are tested against.
    #[inline(always)]
    pub(super) fn pixel<const FMA: bool>(
        &self,
        x: Plane<'_>,
        p: Pad,
        oy: usize,
        ox: usize,
        rows: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        let (k, s, c) = (self.k, self.stride, self.c);
        let madd = |a: f32, b: f32, acc: f32| if FMA { a.mul_add(b, acc) } else { a * b + acc };
        let x0 = ox * s;
        let kx0 = p.left.saturating_sub(x0);
        let kx1 = k.min((x.w + p.left).saturating_sub(x0));
        out.copy_from_slice(&self.f.bias);
        for ky in rows {
            let row = (oy * s + ky - p.top - x.r0) * x.w;
            for kx in kx0..kx1 {
                let at = (row + x0 + kx - p.left) * c;
                let xin = &x.data[at..at + c];
                let wt = &self.f.w[(ky * k + kx) * c..][..c];
                for ((o, a), b) in out.iter_mut().zip(xin).zip(wt) {
                    *o = madd(*a, *b, *o);
                }
            }
        }
        for v in out.iter_mut() {
            *v = activate(*v, self.f.act);
        }
    }

    /// Output columns `cols` of row `oy`, all of whose taps are in bounds, 8 channels by 4
    /// pixels per register block; the same sums in the same order as [`Self::pixel`].
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA, `c` must be a multiple of 8, and every tap of `cols` in
    /// kernel rows `rows` must lie inside `x`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn interior_avx2(
        &self,
        x: Plane<'_>,
        p: Pad,
        oy: usize,
        cols: std::ops::Range<usize>,
        rows: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        self.interior::<lanes::Avx, 4>(x, p, oy, cols, rows, out)
    }

    /// [`Self::interior_avx2`] with 16 channels by 8 pixels per register block: the same sums
    /// in the same order, so the same bits.
    ///
    /// # Safety
    /// The CPU must have AVX-512F, `c` must be a multiple of 16, and every tap of `cols` in
    /// kernel rows `rows` must lie inside `x`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn interior_avx512(
        &self,
        x: Plane<'_>,
        p: Pad,
        oy: usize,
        cols: std::ops::Range<usize>,
        rows: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        self.interior::<lanes::Avx512, 8>(x, p, oy, cols, rows, out)
    }

    /// The body of the interior kernels: `V::N` channels by `PIXELS` pixels per block, each
    /// sum started at the bias and taken over the taps in (ky, kx) order.
    ///
    /// # Safety
    /// As for the callers: the CPU has `V`'s instructions, `c` is a multiple of `V::N`, and
    /// every tap is inside `x`.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn interior<V: lanes::Lanes, const PIXELS: usize>(
        &self,
        x: Plane<'_>,
        p: Pad,
        oy: usize,
        cols: std::ops::Range<usize>,
        rows: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        let (k, s, c) = (self.k, self.stride, self.c);
        assert!(c.is_multiple_of(V::N));
        assert!(cols.end * c <= out.len() && self.f.w.len() == k * k * c);
        if !rows.is_empty() && !cols.is_empty() {
            let last = ((oy * s + rows.end - 1 - p.top - x.r0) * x.w + (cols.end - 1) * s + k
                - 1
                - p.left)
                * c;
            assert!(last + c <= x.data.len());
        }
        let (xp, wp, op) = (x.data.as_ptr(), self.f.w.as_ptr(), out.as_mut_ptr());
        for cb in (0..c).step_by(V::N) {
            let bias = V::load(self.f.bias.as_ptr().add(cb));
            let mut ox = cols.start;
            while ox < cols.end {
                let n = PIXELS.min(cols.end - ox);
                let mut acc = [bias; PIXELS];
                for ky in rows.clone() {
                    let row = (oy * s + ky - p.top - x.r0) * x.w;
                    for kx in 0..k {
                        let wv = V::load(wp.add((ky * k + kx) * c + cb));
                        let base = (row + ox * s + kx - p.left) * c + cb;
                        if n == PIXELS {
                            for (i, a) in acc.iter_mut().enumerate() {
                                *a = V::madd(V::load(xp.add(base + i * s * c)), wv, *a);
                            }
                        } else {
                            for (i, a) in acc.iter_mut().enumerate().take(n) {
                                *a = V::madd(V::load(xp.add(base + i * s * c)), wv, *a);
                            }
                        }
                    }
                }
                for (i, a) in acc.iter().enumerate().take(n) {
                    a.activate(self.f.act).store(op.add((ox + i) * c + cb));
                }
                ox += n;
            }
        }
    }
}
