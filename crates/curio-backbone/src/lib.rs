//! ImageNet CNN backbones for Curio, in candle (SPEC section 2). Each returns the globally
//! average-pooled output of its last convolutional stage (no head, no feature normalisation):
//!
//! - [`EfficientNetLite0`] — 1280-d; also exposes its 1000-class ImageNet head.
//! - [`MobileNetV2`] — 1280-d.
//! - [`ResNet18`] — 512-d, torchvision names; weights supplied by the user.
//!
//! [`Backbone`] wraps one of them with its preprocessing and implements
//! [`curio_core::FeatureExtractor`]. Batch norm is folded into the convolutions at load time.
//! The two mobile backbones run on the channels-last engine in [`nhwc`]; their candle layers
//! (depthwise convolutions through the custom op [`ops::DepthwiseConv`]) are kept as its
//! reference ([`Backbone::features_reference`]).
#![deny(missing_docs)]

pub mod efficientnet;
pub mod layers;
pub mod mobilenet;
pub mod nhwc;
pub mod ops;
pub mod resnet;

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use curio_core::{CurioError, FeatureExtractor, Preprocessing, Result};
use ndarray::Array2;
use serde::{Deserialize, Serialize};
use sha2::Digest;

pub use efficientnet::EfficientNetLite0;
pub use mobilenet::MobileNetV2;
pub use resnet::ResNet18;

/// The backbones Curio knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BackboneKind {
    /// EfficientNet-Lite0 (weights from PyPI).
    EfficientnetLite0,
    /// MobileNetV2 1.0 (weights from PyPI).
    MobilenetV2,
    /// ResNet-18 (weights from the user).
    Resnet18,
}

impl BackboneKind {
    /// Parse `efficientnet-lite0`, `mobilenet-v2` or `resnet18`.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "efficientnet-lite0" => Ok(Self::EfficientnetLite0),
            "mobilenet-v2" => Ok(Self::MobilenetV2),
            "resnet18" | "resnet-18" => Ok(Self::Resnet18),
            other => Err(CurioError::Other(format!(
                "unknown backbone `{other}`; expected efficientnet-lite0, mobilenet-v2 or resnet18"
            ))),
        }
    }

    /// The stable name.
    pub fn name(self) -> &'static str {
        match self {
            Self::EfficientnetLite0 => "efficientnet-lite0",
            Self::MobilenetV2 => "mobilenet-v2",
            Self::Resnet18 => "resnet18",
        }
    }

    /// Feature width.
    pub fn dim(self) -> usize {
        match self {
            Self::Resnet18 => ResNet18::DIM,
            _ => 1280,
        }
    }

    /// The normalisation its weights were trained with, at `input_size` (and the authors'
    /// Resize(256) + CenterCrop(224) when `resize_shorter` is set).
    pub fn preprocessing(self, input_size: usize, resize_shorter: Option<usize>) -> Preprocessing {
        match self {
            Self::EfficientnetLite0 => Preprocessing {
                input_size,
                resize_shorter,
                mean: [127.0; 3],
                std: [128.0; 3],
                scale: 1.0,
            },
            _ => Preprocessing {
                input_size,
                resize_shorter,
                mean: [0.485, 0.456, 0.406],
                std: [0.229, 0.224, 0.225],
                scale: 1.0 / 255.0,
            },
        }
    }
}

#[derive(Debug, Clone)]
enum Net {
    Efficient(EfficientNetLite0),
    Mobile(MobileNetV2),
    Res(ResNet18),
}

/// A backbone with its preprocessing: the feature extractor of a run.
#[derive(Debug, Clone)]
pub struct Backbone {
    kind: BackboneKind,
    net: Net,
    engine: Option<Arc<nhwc::Engine>>,
    pre: Preprocessing,
    fingerprint: String,
}

fn terr(e: candle_core::Error) -> CurioError {
    CurioError::Tensor(e.to_string())
}

impl Backbone {
    /// Build `kind` from a `VarBuilder`.
    pub fn from_var_builder(
        kind: BackboneKind,
        vb: VarBuilder,
        pre: Preprocessing,
    ) -> Result<Self> {
        let net = match kind {
            BackboneKind::EfficientnetLite0 => {
                Net::Efficient(EfficientNetLite0::load(vb).map_err(terr)?)
            }
            BackboneKind::MobilenetV2 => Net::Mobile(MobileNetV2::load(vb).map_err(terr)?),
            BackboneKind::Resnet18 => Net::Res(ResNet18::load(vb).map_err(terr)?),
        };
        let engine = match &net {
            Net::Efficient(m) => Some(Arc::new(m.engine().map_err(terr)?)),
            Net::Mobile(m) => Some(Arc::new(m.engine().map_err(terr)?)),
            Net::Res(_) => None,
        };
        Ok(Self {
            kind,
            net,
            engine,
            pre,
            fingerprint: format!("{}:in-memory", kind.name()),
        })
    }

    /// Load from a safetensors file or a zip-format `.pth`/`.pt` file.
    pub fn load(kind: BackboneKind, weights: &Path, pre: Preprocessing) -> Result<Self> {
        let ext = weights.extension().and_then(|e| e.to_str()).unwrap_or("");
        let ctx = |e: candle_core::Error| CurioError::Other(format!("{}: {e}", weights.display()));
        if !weights.is_file() {
            return Err(CurioError::Other(format!(
                "{}: weight file not found",
                weights.display()
            )));
        }
        let vb = if ext == "pth" || ext == "pt" {
            VarBuilder::from_pth(weights, DType::F32, &Device::Cpu).map_err(ctx)?
        } else {
            // SAFETY: the file is mapped read-only and not modified while the model lives.
            unsafe { VarBuilder::from_mmaped_safetensors(&[weights], DType::F32, &Device::Cpu) }
                .map_err(ctx)?
        };
        let mut b = Self::from_var_builder(kind, vb, pre)
            .map_err(|e| CurioError::Other(format!("{}: {e}", weights.display())))?;
        let bytes = std::fs::read(weights)
            .map_err(|e| CurioError::Other(format!("{}: {e}", weights.display())))?;
        b.fingerprint = sha2::Sha256::digest(&bytes)
            .iter()
            .map(|x| format!("{x:02x}"))
            .collect();
        Ok(b)
    }

    /// Which backbone.
    pub fn kind(&self) -> BackboneKind {
        self.kind
    }

    /// Pooled features of a preprocessed (N, 3, H, W) tensor: the channels-last engine for the
    /// mobile backbones, candle layers for ResNet-18.
    pub fn features_tensor(&self, x: &Tensor) -> Result<Tensor> {
        match &self.engine {
            Some(e) => e.features(x).map_err(terr),
            None => self.features_reference(x),
        }
    }

    /// Pooled features through the candle layers: the reference the engine is tested against.
    pub fn features_reference(&self, x: &Tensor) -> Result<Tensor> {
        match &self.net {
            Net::Efficient(m) => m.features(x),
            Net::Mobile(m) => m.features(x),
            Net::Res(m) => m.features(x),
        }
        .map_err(terr)
    }

    /// ImageNet logits (EfficientNet-Lite0 only).
    pub fn imagenet_logits(&self, features: &Tensor) -> Result<Tensor> {
        match &self.net {
            Net::Efficient(m) => m.logits(features).map_err(terr),
            _ => Err(CurioError::Unsupported {
                component: self.kind.name().into(),
                operation: "an ImageNet head".into(),
            }),
        }
    }

    /// Turn images into the (N, 3, S, S) input tensor.
    pub fn preprocess(&self, images: &[image::RgbImage]) -> Result<Tensor> {
        let s = self.pre.input_size;
        let mut buf = Vec::with_capacity(images.len() * 3 * s * s);
        for img in images {
            buf.extend(self.pre.chw(img));
        }
        Tensor::from_vec(buf, (images.len(), 3, s, s), &Device::Cpu).map_err(terr)
    }
}

impl FeatureExtractor for Backbone {
    fn name(&self) -> &str {
        self.kind.name()
    }

    fn dim(&self) -> usize {
        self.kind.dim()
    }

    fn preprocessing(&self) -> &Preprocessing {
        &self.pre
    }

    /// The sha256 of the weight file (when loaded from one).
    fn fingerprint(&self) -> String {
        self.fingerprint.clone()
    }

    fn extract(&self, images: &[image::RgbImage]) -> Result<Array2<f32>> {
        let x = self.preprocess(images)?;
        let f = self.features_tensor(&x)?;
        let (n, d) = f.dims2().map_err(terr)?;
        let v = f
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(terr)?;
        Ok(Array2::from_shape_vec((n, d), v).expect("n x d"))
    }
}
