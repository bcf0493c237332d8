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
        // The zero-padded plane is split into s x s phases (rows and columns congruent mod s),
        // each `rows x pc` row-major. Output position (oy, ox) and tap (ky, kx) then read phase
        // (ky % s, kx % s) at flat index (oy * pc + ox) + (ky / s) * pc + kx / s, so each tap is
        // one contiguous multiply-add over the whole plane (computed `pc` wide, cropped after).
        let (ph, pw) = (h + p.top + p.bottom, w + p.left + p.right);
        let (pc, rows) = (pw.div_ceil(s), ph.div_ceil(s) + k / s + 1);
        let plane_len = rows * pc;
        out.par_chunks_mut(oh * ow).enumerate().for_each_init(
            || (vec![0f32; s * s * plane_len], vec![0f32; oh * pc]),
            |(phases, full), (plane, o)| {
                let ch = plane % c;
                let input = &x[plane * h * w..(plane + 1) * h * w];
                for (y, row) in input.chunks_exact(w).enumerate() {
                    let py = y + p.top;
                    if s == 1 {
                        let at = py * pc + p.left;
                        phases[at..at + w].copy_from_slice(row);
                    } else {
                        for (xi, &v) in row.iter().enumerate() {
                            let px = xi + p.left;
                            phases[((py % s) * s + px % s) * plane_len + (py / s) * pc + px / s] =
                                v;
                        }
                    }
                }
                let wk = &self.weight[ch * k * k..(ch + 1) * k * k];
                full.fill(0.0);
                for ky in 0..k {
                    for kx in 0..k {
                        let wv = wk[ky * k + kx];
                        let start = ((ky % s) * s + kx % s) * plane_len + (ky / s) * pc + kx / s;
                        for (d, v) in full.iter_mut().zip(&phases[start..start + oh * pc]) {
                            *d += wv * v;
                        }
                    }
                }
                let b = self.bias[ch];
                for (orow, frow) in o.chunks_exact_mut(ow).zip(full.chunks_exact(pc)) {
                    for (d, v) in orow.iter_mut().zip(frow) {
                        *d = if self.relu6 {
                            (v + b).clamp(0.0, 6.0)
                        } else {
                            v + b
                        };
                    }
                }
            },
        );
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

/// `y = act(x + bias[c])` over (N, C, L) f32, in one pass: the bias and activation of a
/// convolution, which candle would run as two broadcast passes.
#[derive(Debug, Clone)]
pub struct BiasAct {
    /// One bias per channel.
    pub bias: Vec<f32>,
    /// 0: none, 1: ReLU6, 2: ReLU.
    pub act: u8,
}

impl CustomOp1 for BiasAct {
    fn name(&self) -> &'static str {
        "curio-bias-act"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, l) = layout.shape().dims3()?;
        if c != self.bias.len() {
            candle_core::bail!("bias-act built for {} channels got {c}", self.bias.len());
        }
        let data = storage.as_slice::<f32>()?;
        let x = match layout.contiguous_offsets() {
            Some((a, b)) => &data[a..b],
            None => candle_core::bail!("bias-act needs a contiguous input"),
        };
        let mut out = vec![0f32; n * c * l];
        out.par_chunks_mut(l)
            .zip(x.par_chunks(l))
            .enumerate()
            .for_each(|(plane, (o, xi))| {
                let b = self.bias[plane % c];
                match self.act {
                    1 => o
                        .iter_mut()
                        .zip(xi)
                        .for_each(|(d, v)| *d = (v + b).clamp(0.0, 6.0)),
                    2 => o
                        .iter_mut()
                        .zip(xi)
                        .for_each(|(d, v)| *d = (v + b).max(0.0)),
                    _ => o.iter_mut().zip(xi).for_each(|(d, v)| *d = v + b),
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((n, c, l))))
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
