//! EfficientNet-Lite0 (SPEC section 2): TF SAME padding, BN eps 1e-3, ReLU6, no squeeze-excite,
//! 1280-d pooled features, and its 1000-class ImageNet head.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

use crate::layers::{pooled, Act, ConvBn, ConvSpec, Padding};
use crate::nhwc::{BlockConvs, Engine};

/// (repeats, kernel, stride, expand, out) per stage.
const STAGES: [(usize, usize, usize, usize, usize); 7] = [
    (1, 3, 1, 1, 16),
    (2, 3, 2, 6, 24),
    (2, 5, 2, 6, 40),
    (3, 3, 2, 6, 80),
    (3, 5, 1, 6, 112),
    (4, 5, 2, 6, 192),
    (1, 3, 1, 6, 320),
];
const EPS: f64 = 1e-3;

#[derive(Debug, Clone)]
struct MbConv {
    expand: Option<ConvBn>,
    depthwise: ConvBn,
    project: ConvBn,
    residual: bool,
}

impl Module for MbConv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = match &self.expand {
            Some(e) => e.forward(x)?,
            None => x.clone(),
        };
        let y = self.project.forward(&self.depthwise.forward(&h)?)?;
        if self.residual {
            y + x
        } else {
            Ok(y)
        }
    }
}

/// EfficientNet-Lite0 with `_conv_stem`, `_bn0`, `_blocks.N.*`, `_conv_head`, `_bn1`, `_fc`.
#[derive(Debug, Clone)]
pub struct EfficientNetLite0 {
    stem: ConvBn,
    blocks: Vec<MbConv>,
    head: ConvBn,
    fc: Linear,
}

fn spec(cin: usize, cout: usize, k: usize, stride: usize, depthwise: bool, act: Act) -> ConvSpec {
    ConvSpec {
        cin,
        cout,
        k,
        stride,
        depthwise,
        padding: Padding::TfSame,
        act,
        eps: EPS,
    }
}

impl EfficientNetLite0 {
    /// Width of the pooled features.
    pub const DIM: usize = 1280;

    /// Build from a `VarBuilder` over the converted weights.
    pub fn load(vb: VarBuilder) -> Result<Self> {
        let stem = ConvBn::load(
            vb.pp("_conv_stem"),
            vb.pp("_bn0"),
            spec(3, 32, 3, 2, false, Act::Relu6),
        )?;
        let mut blocks = Vec::new();
        let mut cin = 32;
        for (repeats, k, s, e, cout) in STAGES {
            for r in 0..repeats {
                let b = vb.pp("_blocks").pp(blocks.len());
                let stride = if r == 0 { s } else { 1 };
                let mid = cin * e;
                let expand = if e != 1 {
                    Some(ConvBn::load(
                        b.pp("_expand_conv"),
                        b.pp("_bn0"),
                        spec(cin, mid, 1, 1, false, Act::Relu6),
                    )?)
                } else {
                    None
                };
                let depthwise = ConvBn::load(
                    b.pp("_depthwise_conv"),
                    b.pp("_bn1"),
                    spec(mid, mid, k, stride, true, Act::Relu6),
                )?;
                let project = ConvBn::load(
                    b.pp("_project_conv"),
                    b.pp("_bn2"),
                    spec(mid, cout, 1, 1, false, Act::None),
                )?;
                blocks.push(MbConv {
                    expand,
                    depthwise,
                    project,
                    residual: stride == 1 && cin == cout,
                });
                cin = cout;
            }
        }
        let head = ConvBn::load(
            vb.pp("_conv_head"),
            vb.pp("_bn1"),
            spec(320, Self::DIM, 1, 1, false, Act::Relu6),
        )?;
        let fc = candle_nn::linear(Self::DIM, 1000, vb.pp("_fc"))?;
        Ok(Self {
            stem,
            blocks,
            head,
            fc,
        })
    }

    /// The channels-last engine with these weights.
    pub fn engine(&self) -> Result<Engine> {
        let blocks = self.blocks.iter().map(|b| BlockConvs {
            expand: b.expand.as_ref(),
            depthwise: &b.depthwise,
            project: &b.project,
            residual: b.residual,
        });
        Engine::new(&self.stem, blocks, &self.head)
    }

    /// Pooled 1280-d features of a preprocessed (N, 3, H, W) batch (candle layers).
    pub fn features(&self, x: &Tensor) -> Result<Tensor> {
        pooled(&self.stem, &self.blocks, &self.head, x)
    }

    /// ImageNet logits from pooled features.
    pub fn logits(&self, features: &Tensor) -> Result<Tensor> {
        self.fc.forward(features)
    }
}
