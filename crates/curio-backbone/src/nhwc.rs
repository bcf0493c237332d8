//! The channels-last (NHWC) inference engine of the two mobile backbones.
//!
//! A group of images runs through the whole network on one thread (groups are spread over
//! rayon's threads), so no layer waits on a thread pool. In NHWC a 1x1 convolution is one matrix
//! product over the pixels (the `gemm` crate, single-threaded), followed by one pass that adds
//! the bias, the activation and the residual. The early, large maps run one image at a time,
//! each block's expansion and depthwise convolution a band of rows at a time (the expanded band
//! stays in cache); the small late ones run on the whole group, so that one product covers
//! every image's pixels. Depthwise convolutions are
//! channel-vectorised: each output pixel sums its taps in registers, 32 channels at a time.
//! The candle layers in [`crate::layers`] are the reference this engine is tested against.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use crate::layers::{Act, ConvBn, Padding};
use crate::ops::Pad;

/// The feature maps of `n` images, one after the other: each `h * w` pixels of `c` channels,
/// channel fastest.
#[derive(Debug, Clone)]
struct Map {
    n: usize,
    h: usize,
    w: usize,
    c: usize,
    data: Buf,
}

impl Map {
    /// Image `i`'s pixels.
    fn plane(&self, i: usize) -> Plane<'_> {
        let len = self.h * self.w * self.c;
        Plane {
            w: self.w,
            r0: 0,
            data: &self.data[i * len..][..len],
        }
    }
}

/// Rows of one image's map, borrowed: `data` holds its rows of `w` pixels from row `r0` on.
#[derive(Debug, Clone, Copy)]
struct Plane<'a> {
    w: usize,
    r0: usize,
    data: &'a [f32],
}

thread_local! {
    /// Storage of the maps this thread has dropped, for its next layers and images.
    static POOL: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `n` floats of storage taken from this thread's pool (no allocation or page fault once the
/// pool holds buffers as large as the network's maps). The contents are left over from earlier
/// maps: every kernel writes each value it returns. Dropped, the storage goes back to the pool.
#[derive(Debug)]
struct Buf {
    v: Vec<f32>,
    n: usize,
}

impl Buf {
    fn new(n: usize) -> Self {
        let mut v = POOL.with(|p| {
            let mut p = p.borrow_mut();
            // The smallest buffer that holds n, else the largest (grown below).
            let fits = (0..p.len())
                .filter(|&i| p[i].len() >= n)
                .min_by_key(|&i| p[i].len());
            let at = fits.or_else(|| (0..p.len()).max_by_key(|&i| p[i].len()));
            at.map(|i| p.swap_remove(i)).unwrap_or_default()
        });
        if v.len() < n {
            v.resize(n, 0.0);
        }
        Self { v, n }
    }

    /// `n` zeros.
    fn zeroed(n: usize) -> Self {
        let mut b = Self::new(n);
        b.fill(0.0);
        b
    }
}

impl Clone for Buf {
    fn clone(&self) -> Self {
        let mut b = Buf::new(self.n);
        b.copy_from_slice(self);
        b
    }
}

impl Drop for Buf {
    fn drop(&mut self) {
        let v = std::mem::take(&mut self.v);
        // At most a few buffers per thread: a block holds its input, one or two temporaries
        // and its output.
        let _ = POOL.try_with(|p| {
            let mut p = p.borrow_mut();
            if p.len() < 8 {
                p.push(v);
            }
        });
    }
}

impl std::ops::Deref for Buf {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.v[..self.n]
    }
}

impl std::ops::DerefMut for Buf {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.v[..self.n]
    }
}

fn pad_for(padding: Padding, h: usize, w: usize, k: usize, stride: usize) -> Pad {
    match padding {
        Padding::TfSame => Pad::tf_same(h, w, k, stride),
        Padding::Symmetric => Pad::symmetric(k / 2),
    }
}

/// `act(v + bias)` (plus the residual) over the rows of `out`, one row per pixel.
fn bias_act(out: &mut [f32], bias: &[f32], act: Act, residual: Option<&[f32]>) {
    let c = bias.len();
    assert!(out.len().is_multiple_of(c.max(1)) && residual.is_none_or(|r| r.len() == out.len()));
    #[cfg(target_arch = "x86_64")]
    if !matches!(act, Act::Relu) {
        if avx512() {
            // SAFETY: the CPU has AVX-512F (checked by `avx512`); the lengths are checked above.
            return unsafe { bias_act_avx512(out, bias, act, residual) };
        }
        if fma() {
            // SAFETY: the CPU has AVX2 (checked by `fma`); the lengths are checked above.
            return unsafe { bias_act_avx2(out, bias, act, residual) };
        }
    }
    match residual {
        Some(r) => {
            for (row, rr) in out.chunks_exact_mut(c).zip(r.chunks_exact(c)) {
                for ((v, b), x) in row.iter_mut().zip(bias).zip(rr) {
                    *v = activate(*v + b, act) + x;
                }
            }
        }
        None => {
            for row in out.chunks_exact_mut(c) {
                for (v, b) in row.iter_mut().zip(bias) {
                    *v = activate(*v + b, act);
                }
            }
        }
    }
}

/// [`bias_act`] in AVX-512 registers.
///
/// # Safety
/// The CPU has AVX-512F; `out` (and `residual`, as long) holds whole rows of `bias.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn bias_act_avx512(out: &mut [f32], bias: &[f32], act: Act, residual: Option<&[f32]>) {
    bias_act_lanes::<lanes::Avx512>(out, bias, act, residual)
}

/// [`bias_act`] in AVX2 registers.
///
/// # Safety
/// As for [`bias_act_avx512`], with AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn bias_act_avx2(out: &mut [f32], bias: &[f32], act: Act, residual: Option<&[f32]>) {
    bias_act_lanes::<lanes::Avx>(out, bias, act, residual)
}

/// The body of the vector [`bias_act`]s: the same additions and the same clamp as the scalar
/// loop ([`lanes::Lanes::clamp_as_scalar`]), so the same bits; a row's last channels that fill
/// no register go through the scalar loop.
///
/// # Safety
/// As for the callers.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn bias_act_lanes<V: lanes::Lanes>(
    out: &mut [f32],
    bias: &[f32],
    act: Act,
    residual: Option<&[f32]>,
) {
    let c = bias.len();
    let full = c / V::N * V::N;
    let bp = bias.as_ptr();
    for (r, row) in out.chunks_exact_mut(c).enumerate() {
        let res = residual.map(|x| &x[r * c..][..c]);
        let op = row.as_mut_ptr();
        for j in (0..full).step_by(V::N) {
            let mut v = V::add(V::load(op.add(j)), V::load(bp.add(j))).clamp_as_scalar(act);
            if let Some(x) = res {
                v = V::add(v, V::load(x.as_ptr().add(j)));
            }
            v.store(op.add(j));
        }
        for j in full..c {
            let v = activate(row[j] + bias[j], act);
            row[j] = res.map_or(v, |x| v + x[j]);
        }
    }
}

#[inline(always)]
fn activate(v: f32, act: Act) -> f32 {
    match act {
        Act::None => v,
        Act::Relu6 => v.clamp(0.0, 6.0),
        Act::Relu => v.max(0.0),
    }
}

/// `dst (m x n) = lhs (m x k) * rhs (k x n)`, all row-major, on this thread.
fn matmul(dst: &mut [f32], lhs: &[f32], rhs: &[f32], m: usize, k: usize, n: usize) {
    assert!(dst.len() == m * n && lhs.len() == m * k && rhs.len() == k * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        dst.fill(0.0);
        return;
    }
    // SAFETY: the three slices hold exactly the m x n, m x k and k x n row-major matrices that
    // the strides describe (checked above), and `dst` does not alias the inputs.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            1,
            n as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The weights of a convolution in the layout its kernel reads, with its folded bias and its
/// activation.
#[derive(Debug, Clone)]
struct Folded {
    w: Vec<f32>,
    bias: Vec<f32>,
    act: Act,
}

impl Folded {
    fn new(conv: &ConvBn, w: &Tensor) -> Result<Self> {
        Ok(Self {
            w: w.flatten_all()?.to_vec1()?,
            bias: conv.bias().to_vec(),
            act: conv.act(),
        })
    }
}

/// A 1x1 convolution: weights `cin x cout`.
#[derive(Debug, Clone)]
struct Pointwise {
    cin: usize,
    cout: usize,
    f: Folded,
}

impl Pointwise {
    fn from_conv(conv: &ConvBn) -> Result<Self> {
        let (cout, cin, _, _) = conv.weight().dims4()?;
        // (cout, cin) -> (cin, cout).
        let w = conv.weight().reshape((cout, cin))?.t()?.contiguous()?;
        Ok(Self {
            cin,
            cout,
            f: Folded::new(conv, &w)?,
        })
    }

    /// One matrix product over the pixels of all of `x`'s images.
    fn run(&self, x: &Map, residual: Option<&Map>) -> Map {
        debug_assert_eq!(x.c, self.cin);
        let p = x.n * x.h * x.w;
        let mut data = Buf::new(p * self.cout);
        let residual = residual.map(|r| &*r.data);
        matmul(&mut data, &x.data, &self.f.w, p, self.cin, self.cout);
        bias_act(&mut data, &self.f.bias, self.f.act, residual);
        Map {
            n: x.n,
            h: x.h,
            w: x.w,
            c: self.cout,
            data,
        }
    }
}

/// A dense k x k convolution (the stem), as im2col and one matrix product: weights
/// `(k * k * cin) x cout`, rows ordered by (ky, kx, ci).
#[derive(Debug, Clone)]
struct Dense {
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    padding: Padding,
    f: Folded,
}

impl Dense {
    fn from_conv(conv: &ConvBn) -> Result<Self> {
        let (cout, cin, k, _) = conv.weight().dims4()?;
        // (cout, cin, ky, kx) -> (ky, kx, cin, cout).
        let w = conv.weight().permute((2, 3, 1, 0))?.contiguous()?;
        Ok(Self {
            cin,
            cout,
            k,
            stride: conv.stride(),
            padding: conv.padding(),
            f: Folded::new(conv, &w)?,
        })
    }

    /// The convolution of one CHW image (`chw`: `cin` planes of `h x w`): its im2col columns are
    /// read straight from the planes, so the image is never transposed to channels-last.
    fn run_chw(&self, chw: &[f32], h: usize, w: usize) -> Map {
        let (k, s, cin) = (self.k, self.stride, self.cin);
        debug_assert_eq!(chw.len(), cin * h * w);
        let p = pad_for(self.padding, h, w, k, s);
        let oh = Pad::out_len(h, k, s, p.top, p.bottom);
        let ow = Pad::out_len(w, k, s, p.left, p.right);
        let depth = k * k * cin;
        // For each tap kx, the output columns whose input column ox s + kx - left is inside.
        let spans: Vec<std::ops::Range<usize>> = (0..k)
            .map(|kx| {
                p.left.saturating_sub(kx).div_ceil(s)
                    ..(w + p.left).saturating_sub(kx).div_ceil(s).min(ow)
            })
            .collect();
        let mut cols = Buf::zeroed(oh * ow * depth);
        for (oy, band) in cols.chunks_exact_mut(ow * depth).enumerate() {
            for ky in 0..k {
                let Some(iy) = (oy * s + ky).checked_sub(p.top).filter(|&y| y < h) else {
                    continue;
                };
                for (kx, span) in spans.iter().enumerate() {
                    for (ci, plane) in chw.chunks_exact(h * w).enumerate() {
                        let row = &plane[iy * w..][..w];
                        let at = (ky * k + kx) * cin + ci;
                        for ox in span.clone() {
                            band[ox * depth + at] = row[ox * s + kx - p.left];
                        }
                    }
                }
            }
        }
        let mut data = Buf::new(oh * ow * self.cout);
        matmul(&mut data, &cols, &self.f.w, oh * ow, depth, self.cout);
        bias_act(&mut data, &self.f.bias, self.f.act, None);
        Map {
            n: 1,
            h: oh,
            w: ow,
            c: self.cout,
            data,
        }
    }
}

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
struct Depthwise {
    c: usize,
    k: usize,
    stride: usize,
    padding: Padding,
    f: Folded,
}

impl Depthwise {
    fn from_conv(conv: &ConvBn) -> Result<Self> {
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

    fn run(&self, x: &Map) -> Map {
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
    fn rows(&self, x: Plane<'_>, h: usize, p: Pad, o0: usize, data: &mut [f32]) {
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
    /// bias; `FMA` selects fused multiply-adds (the caller has checked the CPU for them).
    #[inline(always)]
    fn pixel<const FMA: bool>(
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

/// Registers of 8 (AVX2) or 16 (AVX-512) f32 lanes for the depthwise kernels and the bias pass.
/// Their methods are only called from functions that enable the instructions (`interior_avx2`,
/// `interior_avx512`, `border_avx2`, `border_avx512`, `bias_act_avx2`, `bias_act_avx512`), into
/// which they are inlined.
#[cfg(target_arch = "x86_64")]
mod lanes {
    use super::Act;
    use std::arch::x86_64::*;

    pub trait Lanes: Copy {
        const N: usize;
        /// # Safety
        /// `N` values readable at `p`, and the CPU has the instructions.
        unsafe fn load(p: *const f32) -> Self;
        /// # Safety
        /// `N` values writable at `p`, and the CPU has the instructions.
        unsafe fn store(self, p: *mut f32);
        /// `a * b + c`, fused.
        /// # Safety
        /// The CPU has the instructions.
        unsafe fn madd(a: Self, b: Self, c: Self) -> Self;
        /// # Safety
        /// The CPU has the instructions.
        unsafe fn activate(self, act: Act) -> Self;
        /// `a + b`.
        /// # Safety
        /// The CPU has the instructions.
        unsafe fn add(a: Self, b: Self) -> Self;
        /// What the scalar `activate` gives, bit for bit, for `None` and `Relu6` (`-0.0` and
        /// NaN pass through as in `f32::clamp`: the comparisons return their second operand).
        /// # Safety
        /// The CPU has the instructions; `act` is not `Relu`.
        unsafe fn clamp_as_scalar(self, act: Act) -> Self;
    }

    #[derive(Clone, Copy)]
    pub struct Avx(__m256);

    impl Lanes for Avx {
        const N: usize = 8;
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            Avx(_mm256_loadu_ps(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            _mm256_storeu_ps(p, self.0)
        }
        #[inline(always)]
        unsafe fn madd(a: Self, b: Self, c: Self) -> Self {
            Avx(_mm256_fmadd_ps(a.0, b.0, c.0))
        }
        #[inline(always)]
        unsafe fn activate(self, act: Act) -> Self {
            let zero = _mm256_setzero_ps();
            Avx(match act {
                Act::None => self.0,
                Act::Relu6 => _mm256_min_ps(_mm256_max_ps(self.0, zero), _mm256_set1_ps(6.0)),
                Act::Relu => _mm256_max_ps(self.0, zero),
            })
        }
        #[inline(always)]
        unsafe fn add(a: Self, b: Self) -> Self {
            Avx(_mm256_add_ps(a.0, b.0))
        }
        #[inline(always)]
        unsafe fn clamp_as_scalar(self, act: Act) -> Self {
            match act {
                Act::Relu6 => Avx(_mm256_min_ps(
                    _mm256_set1_ps(6.0),
                    _mm256_max_ps(_mm256_setzero_ps(), self.0),
                )),
                _ => self,
            }
        }
    }

    #[derive(Clone, Copy)]
    pub struct Avx512(__m512);

    impl Lanes for Avx512 {
        const N: usize = 16;
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            Avx512(_mm512_loadu_ps(p))
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            _mm512_storeu_ps(p, self.0)
        }
        #[inline(always)]
        unsafe fn madd(a: Self, b: Self, c: Self) -> Self {
            Avx512(_mm512_fmadd_ps(a.0, b.0, c.0))
        }
        #[inline(always)]
        unsafe fn activate(self, act: Act) -> Self {
            let zero = _mm512_setzero_ps();
            Avx512(match act {
                Act::None => self.0,
                Act::Relu6 => _mm512_min_ps(_mm512_max_ps(self.0, zero), _mm512_set1_ps(6.0)),
                Act::Relu => _mm512_max_ps(self.0, zero),
            })
        }
        #[inline(always)]
        unsafe fn add(a: Self, b: Self) -> Self {
            Avx512(_mm512_add_ps(a.0, b.0))
        }
        #[inline(always)]
        unsafe fn clamp_as_scalar(self, act: Act) -> Self {
            match act {
                Act::Relu6 => Avx512(_mm512_min_ps(
                    _mm512_set1_ps(6.0),
                    _mm512_max_ps(_mm512_setzero_ps(), self.0),
                )),
                _ => self,
            }
        }
    }
}

/// The AVX-512 paths may run: the CPU has AVX-512F and FMA, and `CURIO_KERNELS` is neither
/// `avx2` nor `portable`.
#[cfg(target_arch = "x86_64")]
fn avx512() -> bool {
    static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *HAS.get_or_init(|| {
        fma()
            && curio_core::kernels::avx512_allowed()
            && std::arch::is_x86_feature_detected!("avx512f")
    })
}

/// The AVX2 and FMA paths may run: the CPU has both and `CURIO_KERNELS=portable` is not set.
#[cfg(target_arch = "x86_64")]
fn fma() -> bool {
    static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *HAS.get_or_init(|| {
        !curio_core::kernels::portable()
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
    })
}

/// An inverted residual block: optional 1x1 expansion, depthwise, 1x1 projection.
#[derive(Debug, Clone)]
struct Block {
    expand: Option<Pointwise>,
    depthwise: Depthwise,
    project: Pointwise,
    residual: bool,
}

impl Block {
    fn run(&self, x: &Map) -> Map {
        let h = match &self.expand {
            Some(e) if x.n == 1 && x.h * x.w > GROUP_FROM_PIXELS => self.banded(e, x),
            Some(e) => self.depthwise.run(&e.run(x, None)),
            None => self.depthwise.run(x),
        };
        self.project.run(&h, self.residual.then_some(x))
    }

    /// Expansion and depthwise convolution of one image, a band of [`BAND`] output rows at a
    /// time: the band's input rows are expanded into a buffer that stays in cache, instead of
    /// the whole expanded map going out to memory and back. Rows shared by two bands are
    /// expanded twice, to the same values; each value is computed as in the unbanded path.
    fn banded(&self, e: &Pointwise, x: &Map) -> Map {
        let d = &self.depthwise;
        let (k, s, c) = (d.k, d.stride, d.c);
        let p = pad_for(d.padding, x.h, x.w, k, s);
        let oh = Pad::out_len(x.h, k, s, p.top, p.bottom);
        let ow = Pad::out_len(x.w, k, s, p.left, p.right);
        let mut data = Buf::new(oh * ow * c);
        let row_in = x.w * x.c;
        for (b, out) in data.chunks_mut(BAND * ow * c).enumerate() {
            let o0 = b * BAND;
            let o1 = o0 + out.len() / (ow * c);
            // Input rows o0 s - top ..= (o1 - 1) s + k - 1 - top, inside the image.
            let r0 = (o0 * s).saturating_sub(p.top);
            let r1 = ((o1 - 1) * s + k).saturating_sub(p.top).min(x.h);
            let m = (r1 - r0) * x.w;
            let mut band = Buf::new(m * c);
            matmul(
                &mut band,
                &x.data[r0 * row_in..r1 * row_in],
                &e.f.w,
                m,
                e.cin,
                e.cout,
            );
            bias_act(&mut band, &e.f.bias, e.f.act, None);
            let rows = Plane {
                w: x.w,
                r0,
                data: &band,
            };
            d.rows(rows, x.h, p, o0, out);
        }
        Map {
            n: 1,
            h: oh,
            w: ow,
            c,
            data,
        }
    }
}

/// Maps of at most this many pixels run on a group of images at once ([`Engine::group`]).
const GROUP_FROM_PIXELS: usize = 256;

/// Images per group at most.
const GROUP: usize = 8;

/// Output rows per band of [`Block::banded`].
const BAND: usize = 8;

/// Stem, inverted residual blocks, 1x1 head and global average pooling, channels-last.
#[derive(Debug, Clone)]
pub struct Engine {
    stem: Dense,
    blocks: Vec<Block>,
    head: Pointwise,
}

/// The convolutions of one block, as the backbones hold them.
pub(crate) struct BlockConvs<'a> {
    pub expand: Option<&'a ConvBn>,
    pub depthwise: &'a ConvBn,
    pub project: &'a ConvBn,
    pub residual: bool,
}

impl Engine {
    /// Copy the folded weights of a loaded backbone into channels-last layouts.
    pub(crate) fn new<'a>(
        stem: &ConvBn,
        blocks: impl IntoIterator<Item = BlockConvs<'a>>,
        head: &ConvBn,
    ) -> Result<Self> {
        let blocks = blocks
            .into_iter()
            .map(|b| {
                Ok(Block {
                    expand: b.expand.map(Pointwise::from_conv).transpose()?,
                    depthwise: Depthwise::from_conv(b.depthwise)?,
                    project: Pointwise::from_conv(b.project)?,
                    residual: b.residual,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            stem: Dense::from_conv(stem)?,
            blocks,
            head: Pointwise::from_conv(head)?,
        })
    }

    /// Width of the pooled features.
    pub fn dim(&self) -> usize {
        self.head.cout
    }

    /// Pooled features of CHW images of `h x w`, one row of [`Engine::dim`] after the other.
    /// Each image runs alone until the maps have at most [`GROUP_FROM_PIXELS`] pixels (its
    /// maps stay in this core's cache); the rest of the network runs on all the images at once,
    /// so each 1x1 convolution there is one matrix product over every image's pixels and its
    /// weights are read once, not once per image. A row of a matrix product sums in the same
    /// order either way, so the features are the same bits.
    fn group(&self, chw: &[f32], h: usize, w: usize) -> Vec<f32> {
        let size = self.stem.cin * h * w;
        let n = chw.len() / size;
        let mut split = self.blocks.len();
        let mut maps: Vec<Map> = Vec::with_capacity(n);
        for img in chw.chunks_exact(size) {
            let mut x = self.stem.run_chw(img, h, w);
            for (i, b) in self.blocks.iter().enumerate() {
                if x.h * x.w <= GROUP_FROM_PIXELS {
                    split = i;
                    break;
                }
                x = b.run(&x);
            }
            maps.push(x);
        }
        let mut x = match maps.len() {
            1 => maps.pop().expect("one map"),
            _ => {
                let (mh, mw, mc) = (maps[0].h, maps[0].w, maps[0].c);
                let mut data = Buf::new(maps.iter().map(|m| m.data.len()).sum());
                let mut at = 0;
                for m in maps.drain(..) {
                    data[at..at + m.data.len()].copy_from_slice(&m.data);
                    at += m.data.len();
                }
                Map {
                    n,
                    h: mh,
                    w: mw,
                    c: mc,
                    data,
                }
            }
        };
        for b in &self.blocks[split..] {
            x = b.run(&x);
        }
        let y = self.head.run(&x, None);
        let mut pooled = vec![0f32; n * y.c];
        let pixels = y.h * y.w;
        for (sum, image) in pooled
            .chunks_exact_mut(y.c)
            .zip(y.data.chunks_exact(pixels * y.c))
        {
            for row in image.chunks_exact(y.c) {
                for (s, v) in sum.iter_mut().zip(row) {
                    *s += v;
                }
            }
            let count = pixels as f32;
            sum.iter_mut().for_each(|s| *s /= count);
        }
        pooled
    }

    /// Pooled (N, dim) features of a preprocessed (N, C, H, W) batch, images in parallel.
    pub fn features(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        if c != self.stem.cin {
            candle_core::bail!(
                "the backbone expects {} input channels, got {c}",
                self.stem.cin
            );
        }
        let input: Vec<f32> = x.flatten_all()?.to_vec1()?;
        // As many images per group as keep every thread busy, at most GROUP.
        let group = n
            .div_ceil(rayon::current_num_threads().max(1))
            .clamp(1, GROUP);
        let rows: Vec<Vec<f32>> = if n == 0 {
            Vec::new()
        } else {
            input
                .par_chunks(group * c * h * w)
                .map(|g| self.group(g, h, w))
                .collect()
        };
        let d = self.dim();
        Tensor::from_vec(rows.concat(), (n, d), x.device())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::ConvSpec;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    /// A ConvBn with random weights and batch-norm statistics.
    fn conv(cin: usize, cout: usize, k: usize, stride: usize, dw: bool, pad: Padding) -> ConvBn {
        let dev = Device::Cpu;
        let g = if dw { 1 } else { cin };
        let pos = |n: usize| Tensor::rand(0.5f32, 1.5, n, &dev).unwrap();
        let mut t = HashMap::new();
        t.insert(
            "c.weight".to_string(),
            Tensor::randn(0f32, 0.3, (cout, g, k, k), &dev).unwrap(),
        );
        t.insert("b.weight".to_string(), pos(cout));
        t.insert(
            "b.bias".to_string(),
            Tensor::randn(0f32, 0.5, cout, &dev).unwrap(),
        );
        t.insert(
            "b.running_mean".to_string(),
            Tensor::randn(0f32, 0.5, cout, &dev).unwrap(),
        );
        t.insert("b.running_var".to_string(), pos(cout));
        let vb = candle_nn::VarBuilder::from_tensors(t, DType::F32, &dev);
        let spec = ConvSpec {
            cin,
            cout,
            k,
            stride,
            depthwise: dw,
            padding: pad,
            act: Act::Relu6,
            eps: 1e-3,
        };
        ConvBn::load(vb.pp("c"), vb.pp("b"), spec).unwrap()
    }

    #[test]
    fn a_banded_block_gives_the_bits_of_the_whole_maps() {
        // Stride 1 and 2, both paddings, maps of several bands with a short last one.
        for (cin, exp, k, stride, pad, h, w) in [
            (16, 96, 3, 2, Padding::TfSame, 33, 29),
            (24, 144, 5, 1, Padding::Symmetric, 20, 19),
            (8, 48, 5, 2, Padding::TfSame, 18, 40),
            (24, 72, 3, 1, Padding::Symmetric, 9, 7),
        ] {
            let e = Pointwise::from_conv(&conv(cin, exp, 1, 1, false, Padding::TfSame)).unwrap();
            let block = Block {
                expand: Some(e.clone()),
                depthwise: Depthwise::from_conv(&conv(exp, exp, k, stride, true, pad)).unwrap(),
                project: Pointwise::from_conv(&conv(exp, cin, 1, 1, false, pad)).unwrap(),
                residual: stride == 1,
            };
            let x = map(h, w, cin);
            let banded = block.banded(&e, &x);
            let whole = block.depthwise.run(&e.run(&x, None));
            assert_eq!((banded.h, banded.w, banded.c), (whole.h, whole.w, whole.c));
            let same = same_bits(&banded.data, &whole.data);
            assert!(same, "k {k}, stride {stride}, {h}x{w}: the bands differ");
        }
    }

    /// The same values, bit for bit (NaN included), and as many.
    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    fn map(h: usize, w: usize, c: usize) -> Map {
        let values = Tensor::randn(0f32, 1.0, h * w * c, &Device::Cpu).unwrap();
        let mut data = Buf::new(h * w * c);
        data.copy_from_slice(&values.to_vec1::<f32>().unwrap());
        Map {
            n: 1,
            h,
            w,
            c,
            data,
        }
    }

    #[test]
    fn the_vector_kernels_give_the_bits_of_the_scalar_sums() {
        // Depthwise: maps of border pixels only (4x4, 5x5 kernel) and of both kinds.
        for (c, k, stride, pad, h, w) in [
            (1152, 5, 1, Padding::TfSame, 4, 4),
            (48, 3, 2, Padding::TfSame, 7, 9),
            (80, 5, 1, Padding::Symmetric, 9, 8),
            (32, 5, 2, Padding::Symmetric, 8, 8),
        ] {
            let d = Depthwise::from_conv(&conv(c, c, k, stride, true, pad)).unwrap();
            let x = map(h, w, c);
            let fast = d.run(&x);
            let p = pad_for(pad, h, w, k, stride);
            let mut want = vec![0f32; fast.data.len()];
            for (i, out) in want.chunks_exact_mut(c).enumerate() {
                let (oy, ox) = (i / fast.w, i % fast.w);
                let y0 = oy * stride;
                let rows = p.top.saturating_sub(y0)..k.min((h + p.top).saturating_sub(y0));
                d.pixel::<true>(x.plane(0), p, oy, ox, rows, out);
            }
            let same = same_bits(&want, &fast.data);
            assert!(same, "depthwise {c} channels, k {k}, {h}x{w}");
        }
        // The bias pass: two registers and a tail per row, with a residual, on values at the
        // clamp's edges, -0.0 and NaN.
        let c = 40;
        let edge = [-0.0f32, 0.0, -1.0, 6.0, 7.5, f32::NAN, 3.25, -0.0];
        let bias: Vec<f32> = (0..c)
            .map(|j| {
                if j % 3 == 0 {
                    0.0
                } else {
                    j as f32 * 0.1 - 2.0
                }
            })
            .collect();
        let rows: Vec<f32> = (0..5 * c)
            .map(|i| edge[i % edge.len()] + (i % 7) as f32 * 0.5 * ((i % 2) as f32))
            .collect();
        let residual: Vec<f32> = (0..5 * c).map(|i| edge[(i + 3) % edge.len()]).collect();
        for act in [Act::Relu6, Act::None] {
            for res in [None, Some(&residual[..])] {
                let mut fast = rows.clone();
                bias_act(&mut fast, &bias, act, res);
                let want: Vec<f32> = rows
                    .iter()
                    .enumerate()
                    .map(|(i, v)| {
                        let a = activate(v + bias[i % c], act);
                        res.map_or(a, |r| a + r[i])
                    })
                    .collect();
                let same = same_bits(&want, &fast);
                assert!(same, "bias pass, {act:?}, residual {}", res.is_some());
            }
        }
    }

    /// [`the_vector_kernels_give_the_bits_of_the_scalar_sums`] with `CURIO_KERNELS=avx2`, in a
    /// process of its own: the AVX2 paths, which an AVX-512 CPU does not otherwise run.
    #[test]
    fn the_avx2_kernels_give_the_bits_of_the_scalar_sums() {
        let name = "nhwc::tests::the_vector_kernels_give_the_bits_of_the_scalar_sums";
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", name, "--test-threads", "1"])
            .env(curio_core::kernels::VAR, "avx2")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success() && text.contains("1 passed"), "{text}");
    }
}
