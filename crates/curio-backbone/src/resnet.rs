//! ResNet-18 with torchvision names (`conv1`, `bn1`, `layer1.0.conv1` … `layer4.1.bn2`,
//! `downsample.0/1`); 512-d pooled features. Its ImageNet weights are supplied by the user.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::layers::{global_avg_pool, Act, ConvBn, ConvSpec, Padding};

const EPS: f64 = 1e-5;

fn spec(cin: usize, cout: usize, k: usize, stride: usize, act: Act) -> ConvSpec {
    ConvSpec {
        cin,
        cout,
        k,
        stride,
        depthwise: false,
        padding: Padding::Symmetric,
        act,
        eps: EPS,
    }
}

#[derive(Debug, Clone)]
struct BasicBlock {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<ConvBn>,
}

impl Module for BasicBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv2.forward(&self.conv1.forward(x)?)?;
        let skip = match &self.downsample {
            Some(d) => d.forward(x)?,
            None => x.clone(),
        };
        (y + skip)?.relu()
    }
}

/// ResNet-18 without its final layer.
#[derive(Debug, Clone)]
pub struct ResNet18 {
    stem: ConvBn,
    blocks: Vec<BasicBlock>,
}

impl ResNet18 {
    /// Width of the pooled features.
    pub const DIM: usize = 512;

    /// Build from a `VarBuilder` with torchvision names (`fc` is ignored if present).
    pub fn load(vb: VarBuilder) -> Result<Self> {
        let stem = ConvBn::load(vb.pp("conv1"), vb.pp("bn1"), spec(3, 64, 7, 2, Act::Relu))?;
        let mut blocks = Vec::new();
        let mut cin = 64;
        for (li, cout) in [64usize, 128, 256, 512].into_iter().enumerate() {
            for bi in 0..2 {
                let b = vb.pp(format!("layer{}", li + 1)).pp(bi);
                let stride = if bi == 0 && li > 0 { 2 } else { 1 };
                let conv1 = ConvBn::load(
                    b.pp("conv1"),
                    b.pp("bn1"),
                    spec(cin, cout, 3, stride, Act::Relu),
                )?;
                let conv2 = ConvBn::load(
                    b.pp("conv2"),
                    b.pp("bn2"),
                    spec(cout, cout, 3, 1, Act::None),
                )?;
                let downsample = if stride != 1 || cin != cout {
                    let d = b.pp("downsample");
                    Some(ConvBn::load(
                        d.pp(0),
                        d.pp(1),
                        ConvSpec {
                            k: 1,
                            ..spec(cin, cout, 1, stride, Act::None)
                        },
                    )?)
                } else {
                    None
                };
                blocks.push(BasicBlock {
                    conv1,
                    conv2,
                    downsample,
                });
                cin = cout;
            }
        }
        Ok(Self { stem, blocks })
    }

    /// Pooled 512-d features of a preprocessed (N, 3, H, W) batch.
    pub fn features(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.stem.forward(x)?;
        // Max pool 3x3, stride 2, padding 1; inputs are >= 0 after ReLU, so zero padding is exact.
        let mut h = h
            .pad_with_zeros(2, 1, 1)?
            .pad_with_zeros(3, 1, 1)?
            .max_pool2d_with_stride(3, 2)?;
        for b in &self.blocks {
            h = b.forward(&h)?;
        }
        global_avg_pool(&h)
    }
}
