//! The channels-last (NHWC) inference engine of the two mobile backbones.
//!
//! A group of images runs through the whole network on one thread (groups are spread over
//! rayon's threads), so no layer waits on a thread pool. In NHWC a 1x1 convolution is one matrix
//! product over the pixels (the `gemm` crate, single-threaded), followed by one pass that adds
//! the bias, the activation and the residual. The early, large maps run one image at a time,
//! each block's expansion and depthwise convolution a band of rows at a time (the expanded band
//! stays in cache); the small late ones run on the whole group, so that one product covers
//! every image's pixels. Depthwise convolutions (`nhwc/depthwise.rs`) are channel-vectorised:
//! each output pixel sums its taps in registers (`nhwc/lanes.rs`). The candle layers in
//! [`crate::layers`] are the reference this engine is tested against.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use crate::layers::{Act, ConvBn, Padding};
use crate::ops::Pad;

mod depthwise;
#[cfg(target_arch = "x86_64")]
mod lanes;

use depthwise::Depthwise;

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

/// The convolutions of one inverted residual block, as the backbones (or an ONNX graph of
/// the same shape) hold them.
pub struct BlockConvs<'a> {
    /// The 1x1 expansion, when the block has one.
    pub expand: Option<&'a ConvBn>,
    /// The depthwise convolution.
    pub depthwise: &'a ConvBn,
    /// The 1x1 projection (no activation).
    pub project: &'a ConvBn,
    /// Whether the block's input is added to its output.
    pub residual: bool,
}

impl Engine {
    /// Copy the folded weights of a stem, inverted residual blocks and a 1x1 head into
    /// channels-last layouts.
    pub fn new<'a>(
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
mod tests;
