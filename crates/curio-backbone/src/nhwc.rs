//! The channels-last (NHWC) inference engine of the two mobile backbones.
//!
//! Each image runs through the whole network on one thread (images are spread over rayon's
//! threads), so no layer waits on a thread pool. In NHWC a 1x1 convolution is one matrix
//! product over the image's pixels (the `gemm` crate, single-threaded), followed by one pass
//! that adds the bias, the activation and the residual. Depthwise convolutions are
//! channel-vectorised: each output pixel sums its taps in registers, 32 channels at a time.
//! The candle layers in [`crate::layers`] are the reference this engine is tested against.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use crate::layers::{Act, ConvBn, Padding};
use crate::ops::Pad;

/// A feature map of one image: `h * w` pixels of `c` channels, channel fastest.
#[derive(Debug, Clone)]
struct Map {
    h: usize,
    w: usize,
    c: usize,
    data: Vec<f32>,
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

#[inline(always)]
fn activate(v: f32, act: Act) -> f32 {
    match act {
        Act::None => v,
        Act::Relu6 => v.max(0.0).min(6.0),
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

/// A 1x1 convolution: weights `cin x cout`.
#[derive(Debug, Clone)]
struct Pointwise {
    cin: usize,
    cout: usize,
    w: Vec<f32>,
    bias: Vec<f32>,
    act: Act,
}

impl Pointwise {
    fn from_conv(conv: &ConvBn) -> Result<Self> {
        let (cout, cin, _, _) = conv.weight().dims4()?;
        // (cout, cin) -> (cin, cout).
        let w = conv.weight().reshape((cout, cin))?.t()?.contiguous()?;
        Ok(Self {
            cin,
            cout,
            w: w.flatten_all()?.to_vec1()?,
            bias: conv.bias().to_vec(),
            act: conv.act(),
        })
    }

    fn run(&self, x: &Map, residual: Option<&Map>) -> Map {
        debug_assert_eq!(x.c, self.cin);
        let p = x.h * x.w;
        let mut data = vec![0f32; p * self.cout];
        matmul(&mut data, &x.data, &self.w, p, self.cin, self.cout);
        bias_act(
            &mut data,
            &self.bias,
            self.act,
            residual.map(|r| r.data.as_slice()),
        );
        Map {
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
    w: Vec<f32>,
    bias: Vec<f32>,
    act: Act,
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
            w: w.flatten_all()?.to_vec1()?,
            bias: conv.bias().to_vec(),
            act: conv.act(),
        })
    }

    fn run(&self, x: &Map) -> Map {
        let (k, s, cin) = (self.k, self.stride, self.cin);
        let p = pad_for(self.padding, x.h, x.w, k, s);
        let oh = Pad::out_len(x.h, k, s, p.top, p.bottom);
        let ow = Pad::out_len(x.w, k, s, p.left, p.right);
        let depth = k * k * cin;
        let mut cols = vec![0f32; oh * ow * depth];
        for (o, col) in cols.chunks_exact_mut(depth).enumerate() {
            let (oy, ox) = (o / ow, o % ow);
            for ky in 0..k {
                let Some(iy) = (oy * s + ky).checked_sub(p.top).filter(|&y| y < x.h) else {
                    continue;
                };
                for kx in 0..k {
                    let Some(ix) = (ox * s + kx).checked_sub(p.left).filter(|&v| v < x.w) else {
                        continue;
                    };
                    let src = (iy * x.w + ix) * cin;
                    col[(ky * k + kx) * cin..][..cin].copy_from_slice(&x.data[src..src + cin]);
                }
            }
        }
        let mut data = vec![0f32; oh * ow * self.cout];
        matmul(&mut data, &cols, &self.w, oh * ow, depth, self.cout);
        bias_act(&mut data, &self.bias, self.act, None);
        Map {
            h: oh,
            w: ow,
            c: self.cout,
            data,
        }
    }
}

/// A depthwise k x k convolution: weights `(k * k) x c`, tap-major.
#[derive(Debug, Clone)]
struct Depthwise {
    c: usize,
    k: usize,
    stride: usize,
    padding: Padding,
    w: Vec<f32>,
    bias: Vec<f32>,
    act: Act,
}

/// Channels summed in registers at a time.
const BLOCK: usize = 32;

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
            w: w.flatten_all()?.to_vec1()?,
            bias: conv.bias().to_vec(),
            act: conv.act(),
        })
    }

    fn run(&self, x: &Map) -> Map {
        debug_assert_eq!(x.c, self.c);
        let (k, s) = (self.k, self.stride);
        let p = pad_for(self.padding, x.h, x.w, k, s);
        let oh = Pad::out_len(x.h, k, s, p.top, p.bottom);
        let ow = Pad::out_len(x.w, k, s, p.left, p.right);
        let mut data = vec![0f32; oh * ow * self.c];
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has AVX2 and FMA (checked just above).
            unsafe { self.run_fma(x, p, ow, &mut data) };
            return Map {
                h: oh,
                w: ow,
                c: self.c,
                data,
            };
        }
        self.run_into::<false>(x, p, ow, &mut data);
        Map {
            h: oh,
            w: ow,
            c: self.c,
            data,
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_fma(&self, x: &Map, p: Pad, ow: usize, out: &mut [f32]) {
        self.run_into::<true>(x, p, ow, out)
    }

    /// Every output pixel sums its in-bounds taps; `FMA` selects fused multiply-adds (the
    /// caller has checked the CPU for them).
    #[inline(always)]
    fn run_into<const FMA: bool>(&self, x: &Map, p: Pad, ow: usize, out: &mut [f32]) {
        let (k, s, c) = (self.k, self.stride, self.c);
        let madd = |a: f32, b: f32, acc: f32| if FMA { a.mul_add(b, acc) } else { a * b + acc };
        for (o, px) in out.chunks_exact_mut(c).enumerate() {
            let (oy, ox) = (o / ow, o % ow);
            // In-bounds taps: input row oy * s + ky - top, column ox * s + kx - left.
            let (y0, x0) = (oy * s, ox * s);
            let ky0 = p.top.saturating_sub(y0);
            let ky1 = k.min((x.h + p.top).saturating_sub(y0));
            let kx0 = p.left.saturating_sub(x0);
            let kx1 = k.min((x.w + p.left).saturating_sub(x0));
            let mut start = 0;
            while start < c {
                let len = if c - start >= BLOCK { BLOCK } else { (c - start).min(8) };
                let mut acc = [0f32; BLOCK];
                acc[..len].copy_from_slice(&self.bias[start..start + len]);
                for ky in ky0..ky1 {
                    let row = (y0 + ky - p.top) * x.w;
                    for kx in kx0..kx1 {
                        let at = (row + x0 + kx - p.left) * c + start;
                        let xin = &x.data[at..at + len];
                        let wt = &self.w[(ky * k + kx) * c + start..][..len];
                        if len == BLOCK {
                            for i in 0..BLOCK {
                                acc[i] = madd(xin[i], wt[i], acc[i]);
                            }
                        } else {
                            for i in 0..len {
                                acc[i] = madd(xin[i], wt[i], acc[i]);
                            }
                        }
                    }
                }
                for (d, v) in px[start..start + len].iter_mut().zip(&acc) {
                    *d = activate(*v, self.act);
                }
                start += len;
            }
        }
    }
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
        let h = self.depthwise.run(&match &self.expand {
            Some(e) => e.run(x, None),
            None => x.clone(),
        });
        self.project.run(&h, self.residual.then_some(x))
    }
}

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

    /// Pooled features of one CHW image.
    fn image(&self, chw: &[f32], h: usize, w: usize) -> Vec<f32> {
        let c = self.stem.cin;
        let mut data = vec![0f32; h * w * c];
        for (ch, plane) in chw.chunks_exact(h * w).enumerate() {
            for (i, v) in plane.iter().enumerate() {
                data[i * c + ch] = *v;
            }
        }
        let mut x = self.stem.run(&Map { h, w, c, data });
        for b in &self.blocks {
            x = b.run(&x);
        }
        let y = self.head.run(&x, None);
        let mut pooled = vec![0f32; y.c];
        for row in y.data.chunks_exact(y.c) {
            for (s, v) in pooled.iter_mut().zip(row) {
                *s += v;
            }
        }
        let n = (y.h * y.w) as f32;
        pooled.iter_mut().for_each(|s| *s /= n);
        pooled
    }

    /// Pooled (N, dim) features of a preprocessed (N, C, H, W) batch, images in parallel.
    pub fn features(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        if c != self.stem.cin {
            candle_core::bail!("the backbone expects {} input channels, got {c}", self.stem.cin);
        }
        let input: Vec<f32> = x.flatten_all()?.to_vec1()?;
        let rows: Vec<Vec<f32>> = if n == 0 {
            Vec::new()
        } else {
            input
                .par_chunks(c * h * w)
                .map(|img| self.image(img, h, w))
                .collect()
        };
        let d = self.dim();
        Tensor::from_vec(rows.concat(), (n, d), x.device())
    }
}
