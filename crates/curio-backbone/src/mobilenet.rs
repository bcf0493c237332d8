//! MobileNetV2 1.0 (SPEC section 2) with the flat key numbering of the shipped weight file:
//! `features.0.{0,1}`, `features.1.conv.{0,1,3,4}`, `features.N.conv.{0,1,3,4,6,7}`,
//! `features.18.{0,1}`. Symmetric padding, BN eps 1e-5, ReLU6, 1280-d pooled features.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::layers::{pooled, Act, ConvBn, ConvSpec, Padding};
use crate::nhwc::{BlockConvs, Engine};

/// (expand t, out c, repeats n, stride s) per stage.
const STAGES: [(usize, usize, usize, usize); 7] = [
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
];
const EPS: f64 = 1e-5;

fn spec(cin: usize, cout: usize, k: usize, stride: usize, depthwise: bool, act: Act) -> ConvSpec {
    ConvSpec {
        cin,
        cout,
        k,
        stride,
        depthwise,
        padding: Padding::Symmetric,
        act,
        eps: EPS,
    }
}

#[derive(Debug, Clone)]
struct InvertedResidual {
    layers: Vec<ConvBn>,
    residual: bool,
}

impl Module for InvertedResidual {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for l in &self.layers {
            h = l.forward(&h)?;
        }
        if self.residual {
            h + x
        } else {
            Ok(h)
        }
    }
}

/// MobileNetV2 1.0 feature extractor (no classifier in the weight file).
#[derive(Debug, Clone)]
pub struct MobileNetV2 {
    stem: ConvBn,
    blocks: Vec<InvertedResidual>,
    head: ConvBn,
}

impl MobileNetV2 {
    /// Width of the pooled features.
    pub const DIM: usize = 1280;

    /// Build from a `VarBuilder` over the converted weights.
    pub fn load(vb: VarBuilder) -> Result<Self> {
        let f = vb.pp("features");
        let stem = ConvBn::load(
            f.pp(0).pp(0),
            f.pp(0).pp(1),
            spec(3, 32, 3, 2, false, Act::Relu6),
        )?;
        let mut blocks = Vec::new();
        let mut cin = 32;
        for (t, c, n, s) in STAGES {
            for r in 0..n {
                let conv = f.pp(blocks.len() + 1).pp("conv");
                let stride = if r == 0 { s } else { 1 };
                let mid = cin * t;
                let mut layers = Vec::new();
                // Index of the next conv inside `conv.*` (the numbers skip the ReLU6 layers).
                let mut i = 0;
                if t != 1 {
                    layers.push(ConvBn::load(
                        conv.pp(0),
                        conv.pp(1),
                        spec(cin, mid, 1, 1, false, Act::Relu6),
                    )?);
                    i = 3;
                }
                layers.push(ConvBn::load(
                    conv.pp(i),
                    conv.pp(i + 1),
                    spec(mid, mid, 3, stride, true, Act::Relu6),
                )?);
                layers.push(ConvBn::load(
                    conv.pp(i + 3),
                    conv.pp(i + 4),
                    spec(mid, c, 1, 1, false, Act::None),
                )?);
                blocks.push(InvertedResidual {
                    layers,
                    residual: stride == 1 && cin == c,
                });
                cin = c;
            }
        }
        let head = ConvBn::load(
            f.pp(18).pp(0),
            f.pp(18).pp(1),
            spec(320, Self::DIM, 1, 1, false, Act::Relu6),
        )?;
        Ok(Self { stem, blocks, head })
    }

    /// The channels-last engine with these weights.
    pub fn engine(&self) -> Result<Engine> {
        let blocks = self.blocks.iter().map(|b| {
            let n = b.layers.len();
            BlockConvs {
                expand: (n == 3).then(|| &b.layers[0]),
                depthwise: &b.layers[n - 2],
                project: &b.layers[n - 1],
                residual: b.residual,
            }
        });
        Engine::new(&self.stem, blocks, &self.head)
    }

    /// Pooled 1280-d features of a preprocessed (N, 3, H, W) batch (candle layers).
    pub fn features(&self, x: &Tensor) -> Result<Tensor> {
        pooled(&self.stem, &self.blocks, &self.head, x)
    }
}
