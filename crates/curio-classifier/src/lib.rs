//! Classifiers for Curio (SPEC section 5).
//!
//! - [`LinearHead`] — one linear layer (features → classes seen so far) in candle-nn, softmax
//!   cross-entropy, rebuilt from scratch every increment and trained with [`SgdMomentum`]
//!   (PyTorch-style SGD with momentum and weight decay, which `candle_nn::SGD` lacks).
//! - [`NearestCentroid`] — the class of the nearest cluster mean over all clusters (CBCL).
//!
//! Weight initialisation and batch order come from the caller's seeded generator; the final
//! epoch's weights are kept (no model selection on test data).
#![deny(missing_docs)]

pub mod fused;
mod linear;
mod nearest;
pub mod ops;
mod sgd;

pub use linear::{HeadStep, LinearHead, LinearHeadParams};
pub use nearest::{NearestCentroid, NearestCentroidParams};
pub use sgd::{SgdMomentum, SgdMomentumConfig};

pub(crate) fn tensor_err(e: candle_core::Error) -> curio_core::CurioError {
    curio_core::CurioError::Tensor(e.to_string())
}
