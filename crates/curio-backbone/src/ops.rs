//! Fast CPU kernels as candle custom ops.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape};
use rayon::prelude::*;

/// Padding of a convolution: before/after for height and width.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pad {
    /// Rows added above.
    pub top: usize,
    /// Rows added below.
    pub bottom: usize,
    /// Columns added left.
    pub left: usize,
    /// Columns added right.
    pub right: usize,
}

impl Pad {
    /// The same padding `p` on every side (PyTorch).
    pub fn symmetric(p: usize) -> Self {
        Self {
            top: p,
            bottom: p,
            left: p,
            right: p,
        }
    }

    /// TensorFlow SAME padding for a `k` x `k` kernel at `stride` over an `h` x `w` input:
    /// total `max((ceil(n / s) - 1) * s + k - n, 0)`, the smaller half before.
    pub fn tf_same(h: usize, w: usize, k: usize, stride: usize) -> Self {
        let total = |n: usize| ((n.div_ceil(stride) - 1) * stride + k).saturating_sub(n);
        let (th, tw) = (total(h), total(w));
        Self {
            top: th / 2,
            bottom: th - th / 2,
            left: tw / 2,
            right: tw - tw / 2,
        }
    }

    /// Output side for input `n`, kernel `k`, `stride`, and `before + after` padding.
    pub fn out_len(n: usize, k: usize, stride: usize, before: usize, after: usize) -> usize {
        (n + before + after - k) / stride + 1
    }
}

/// Depthwise k x k convolution (one filter per channel) with bias and optional ReLU6 fused,
/// for NCHW f32 input. Candle's grouped convolution runs one small convolution per channel;
/// this does each output plane in one pass over its input rows.
#[derive(Debug, Clone)]
pub struct DepthwiseConv {
    /// Channels.
    pub channels: usize,
    /// Kernel side.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Padding.
    pub pad: Pad,
    /// `channels * k * k` weights.
    pub weight: Vec<f32>,
    /// `channels` biases.
    pub bias: Vec<f32>,
    /// Clamp the output to [0, 6].
    pub relu6: bool,
}

impl DepthwiseConv {
    /// Run on a contiguous NCHW buffer; returns the output and its dimensions.
    pub fn run(&self, x: &[f32], n: usize, h: usize, w: usize) -> (Vec<f32>, usize, usize) {
        let (k, s, p) = (self.k, self.stride, self.pad);
        let oh = Pad::out_len(h, k, s, p.top, p.bottom);
        let ow = Pad::out_len(w, k, s, p.left, p.right);
        let c = self.channels;
        let mut out = vec![0f32; n * c * oh * ow];
        out.par_chunks_mut(oh * ow)
            .enumerate()
            .for_each(|(plane, o)| {
                let ch = plane % c;
                let input = &x[plane * h * w..(plane + 1) * h * w];
                let wk = &self.weight[ch * k * k..(ch + 1) * k * k];
                o.fill(self.bias[ch]);
                for oy in 0..oh {
                    let orow = &mut o[oy * ow..(oy + 1) * ow];
                    for ky in 0..k {
                        let iy = (oy * s + ky) as isize - p.top as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        let irow = &input[iy as usize * w..(iy as usize + 1) * w];
                        for kx in 0..k {
                            let wv = wk[ky * k + kx];
                            // Output columns whose input column ox*s + kx - left lies in [0, w).
                            let lo = p.left.saturating_sub(kx).div_ceil(s);
                            let hi_num = (w - 1 + p.left) as isize - kx as isize;
                            if hi_num < 0 {
                                continue;
                            }
                            let hi = ((hi_num as usize) / s).min(ow - 1);
                            if lo > hi {
                                continue;
                            }
                            let base = lo * s + kx - p.left;
                            if s == 1 {
                                let src = &irow[base..base + (hi - lo + 1)];
                                for (d, v) in orow[lo..=hi].iter_mut().zip(src) {
                                    *d += wv * v;
                                }
                            } else {
                                for (i, d) in orow[lo..=hi].iter_mut().enumerate() {
                                    *d += wv * irow[base + i * s];
                                }
                            }
                        }
                    }
                    if self.relu6 {
                        for v in orow.iter_mut() {
                            *v = v.clamp(0.0, 6.0);
                        }
                    }
                }
            });
        (out, oh, ow)
    }
}

impl CustomOp1 for DepthwiseConv {
    fn name(&self) -> &'static str {
        "curio-depthwise-conv"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = layout.shape().dims4()?;
        if c != self.channels {
            candle_core::bail!(
                "depthwise conv built for {} channels got {c}",
                self.channels
            );
        }
        let data = storage.as_slice::<f32>()?;
        let x = match layout.contiguous_offsets() {
            Some((a, b)) => &data[a..b],
            None => candle_core::bail!("depthwise conv needs a contiguous input"),
        };
        let (out, oh, ow) = self.run(x, n, h, w);
        Ok((CpuStorage::F32(out), Shape::from((n, c, oh, ow))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn matches_candle_grouped_convolution() {
        let dev = Device::Cpu;
        for (k, s, h, w) in [(3, 1, 7, 6), (3, 2, 8, 8), (5, 2, 9, 8), (5, 1, 5, 5)] {
            let c = 4;
            let x = Tensor::arange(0f32, (2 * c * h * w) as f32, &dev)
                .unwrap()
                .reshape((2, c, h, w))
                .unwrap();
            let x = ((x * 0.37).unwrap().sin()).unwrap();
            let wt = Tensor::arange(0f32, (c * k * k) as f32, &dev)
                .unwrap()
                .reshape((c, 1, k, k))
                .unwrap();
            let wt = (wt * 0.11).unwrap().cos().unwrap();
            let pad = Pad::tf_same(h, w, k, s);
            let op = DepthwiseConv {
                channels: c,
                k,
                stride: s,
                pad,
                weight: wt.flatten_all().unwrap().to_vec1().unwrap(),
                bias: vec![0.5, -0.5, 0.0, 1.0],
                relu6: false,
            };
            let got = x.apply_op1_no_bwd(&op).unwrap();
            let padded = x
                .pad_with_zeros(2, pad.top, pad.bottom)
                .unwrap()
                .pad_with_zeros(3, pad.left, pad.right)
                .unwrap();
            let want = padded.conv2d(&wt, 0, s, 1, c).unwrap();
            let b = Tensor::new(&[0.5f32, -0.5, 0.0, 1.0], &dev)
                .unwrap()
                .reshape((1, c, 1, 1))
                .unwrap();
            let want = want.broadcast_add(&b).unwrap();
            assert_eq!(got.dims(), want.dims());
            let diff = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(diff < 1e-4, "k{k} s{s}: {diff}");
        }
    }

    #[test]
    fn tf_same_padding_matches_the_spec() {
        assert_eq!(
            Pad::tf_same(128, 128, 3, 2),
            Pad {
                top: 0,
                bottom: 1,
                left: 0,
                right: 1
            }
        );
        assert_eq!(
            Pad::tf_same(64, 64, 5, 2),
            Pad {
                top: 1,
                bottom: 2,
                left: 1,
                right: 2
            }
        );
        assert_eq!(Pad::tf_same(16, 16, 5, 1), Pad::symmetric(2));
    }
}
