//! Convolution + batch norm (folded at load time) + optional ReLU6/ReLU, the building block of
//! every backbone here.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::ops::{BiasAct, DepthwiseConv, Pad};

/// How padding is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// TensorFlow SAME (EfficientNet-Lite).
    TfSame,
    /// `k / 2` on every side (PyTorch).
    Symmetric,
}

/// The activation after batch norm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    /// None (linear bottleneck).
    None,
    /// min(max(x, 0), 6).
    Relu6,
    /// max(x, 0).
    Relu,
}

/// A convolution with its batch norm folded in: `w' = w * g / sqrt(v + eps)`,
/// `b' = beta - mean * g / sqrt(v + eps)`.
#[derive(Debug, Clone)]
pub struct ConvBn {
    weight: Tensor,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    depthwise: Option<DepthwiseConv>,
    padding: Padding,
    act: Act,
}

/// Shape and behaviour of one [`ConvBn`].
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Kernel side.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Depthwise (groups = channels) instead of dense.
    pub depthwise: bool,
    /// Padding rule.
    pub padding: Padding,
    /// Activation.
    pub act: Act,
    /// Batch-norm epsilon.
    pub eps: f64,
}

impl ConvBn {
    /// Load `conv.weight` and `bn.{weight,bias,running_mean,running_var}`; a missing tensor or a
    /// wrong shape is an error naming it.
    pub fn load(conv: VarBuilder, bn: VarBuilder, s: ConvSpec) -> Result<Self> {
        let cin_g = if s.depthwise { 1 } else { s.cin };
        let w = conv.get((s.cout, cin_g, s.k, s.k), "weight")?;
        let gamma = bn.get(s.cout, "weight")?;
        let beta = bn.get(s.cout, "bias")?;
        let mean = bn.get(s.cout, "running_mean")?;
        let var = bn.get(s.cout, "running_var")?;
        let scale = (gamma / (var + s.eps)?.sqrt()?)?;
        let weight = w.broadcast_mul(&scale.reshape((s.cout, 1, 1, 1))?)?;
        let bias = (beta - (mean * &scale)?)?;
        Self::folded(weight, bias.to_vec1()?, s)
    }

    /// A convolution whose batch norm is already folded into `weight` (cout, cin / groups, k,
    /// k) and `bias` (`s.eps` is not used).
    pub fn folded(weight: Tensor, bias: Vec<f32>, s: ConvSpec) -> Result<Self> {
        let cin_g = if s.depthwise { 1 } else { s.cin };
        if weight.dims() != [s.cout, cin_g, s.k, s.k] || bias.len() != s.cout {
            candle_core::bail!(
                "convolution weight {:?} and bias of {} for {s:?}",
                weight.dims(),
                bias.len()
            );
        }
        let depthwise = if s.depthwise {
            if s.cin != s.cout {
                candle_core::bail!(
                    "depthwise conv needs cin == cout, got {} and {}",
                    s.cin,
                    s.cout
                );
            }
            Some(DepthwiseConv {
                channels: s.cout,
                k: s.k,
                stride: s.stride,
                pad: Pad::symmetric(0),
                weight: weight.flatten_all()?.to_vec1()?,
                bias: bias.clone(),
                relu6: s.act == Act::Relu6,
            })
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            cin: s.cin,
            cout: s.cout,
            k: s.k,
            stride: s.stride,
            depthwise,
            padding: s.padding,
            act: s.act,
        })
    }

    /// The folded weight, (cout, cin / groups, k, k).
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The folded bias, one per output channel.
    pub fn bias(&self) -> &[f32] {
        &self.bias
    }

    /// Stride.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Padding rule.
    pub fn padding(&self) -> Padding {
        self.padding
    }

    /// Activation.
    pub fn act(&self) -> Act {
        self.act
    }

    fn pad_for(&self, h: usize, w: usize) -> Pad {
        match self.padding {
            Padding::TfSame => Pad::tf_same(h, w, self.k, self.stride),
            Padding::Symmetric => Pad::symmetric(self.k / 2),
        }
    }
}

impl Module for ConvBn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        if c != self.cin {
            candle_core::bail!("conv expects {} input channels, got {c}", self.cin);
        }
        if let Some(dw) = &self.depthwise {
            let mut op = dw.clone();
            op.pad = self.pad_for(h, w);
            let y = x.contiguous()?.apply_op1_no_bwd(&op)?;
            // ReLU6 is fused into the depthwise op; others run after it.
            return match self.act {
                Act::Relu6 | Act::None => Ok(y),
                Act::Relu => y.relu(),
            };
        }
        let (y, oh, ow) = if self.k == 1 && self.stride == 1 {
            // A 1x1 convolution is one matrix product per image.
            let w2 = self.weight.reshape((self.cout, self.cin))?;
            (w2.broadcast_matmul(&x.reshape((n, c, h * w))?)?, h, w)
        } else {
            let p = self.pad_for(h, w);
            let xp = x
                .pad_with_zeros(2, p.top, p.bottom)?
                .pad_with_zeros(3, p.left, p.right)?;
            let y = xp.conv2d(&self.weight, 0, self.stride, 1, 1)?;
            let (_, _, oh, ow) = y.dims4()?;
            (y.reshape((n, self.cout, oh * ow))?, oh, ow)
        };
        let act = match self.act {
            Act::None => 0,
            Act::Relu6 => 1,
            Act::Relu => 2,
        };
        let y = y.contiguous()?.apply_op1_no_bwd(&BiasAct {
            bias: self.bias.clone(),
            act,
        })?;
        y.reshape((n, self.cout, oh, ow))
    }
}

/// Stem, blocks in order, head, then global average pooling: the shape of both mobile backbones.
pub fn pooled<M: Module>(stem: &ConvBn, blocks: &[M], head: &ConvBn, x: &Tensor) -> Result<Tensor> {
    let mut h = stem.forward(x)?;
    for b in blocks {
        h = b.forward(&h)?;
    }
    global_avg_pool(&head.forward(&h)?)
}

/// Global average pool over H and W: (N, C, H, W) -> (N, C).
pub fn global_avg_pool(x: &Tensor) -> Result<Tensor> {
    x.flatten_from(2)?.mean(D::Minus1)
}
