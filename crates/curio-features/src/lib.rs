//! Curio's feature pipeline: a data set index and a feature extractor in, a feature file out.
//!
//! A feature file is safetensors (`features` f32 N x D, `labels` u32, `instance` i64 with -1 for
//! test images) plus a JSON sidecar (`*.json`, readable from NumPy or anything else) with the
//! metadata (backbone, weight hash, preprocessing, image size, version), the source path of every
//! row and the instance names. Extraction runs in chunks: each finished chunk is written
//! atomically beside the output, so an interrupted run resumes from the last completed chunk and
//! the final file is byte-identical to an uninterrupted run. Images are decoded on a second thread
//! while the backbone runs on the previous batch.
#![deny(missing_docs)]

pub mod by_content;
pub mod external;
mod extract;
mod file;

pub use by_content::ContentCache;
pub use extract::{cached, extract, ExtractOptions, Job};
pub use file::{load, save, sidecar, FeatureFile, FeatureMeta};

use std::path::{Path, PathBuf};

use thiserror::Error;

/// Version of the feature file format.
pub const FORMAT_VERSION: u32 = 2;

/// Bumped when the backbones compute their features differently (in rounding), so that cached
/// files from the old code are recomputed rather than mixed with new ones. 2: the channels-last
/// engine (`curio_backbone::nhwc`); 3: its AVX-512 kernels (gemm's x86-v4 micro-kernels and the
/// AVX-512 depthwise blocks), within 1.3e-5 of revision 2 on ETH-80.
pub const CACHE_REVISION: u32 = 3;

/// Errors of the pipeline; each names the file involved.
#[derive(Debug, Error)]
pub enum FeatureError {
    /// Reading or writing a file failed.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// An image could not be decoded (and skipping was not asked for).
    #[error(
        "unreadable image {path}: {message} (pass --skip-unreadable to `curio extract`, `cargo xtask eval` or `cargo xtask sweep` to skip and list such images)"
    )]
    Image {
        /// The image.
        path: String,
        /// The decoder's message.
        message: String,
    },
    /// The extractor gave a NaN or an infinity for an image.
    #[error("{extractor} gave features that are not finite (NaN or infinity) for the image {path}; nothing was cached for it")]
    NotFinite {
        /// The image.
        path: String,
        /// The extractor's name.
        extractor: String,
    },
    /// The extractor failed.
    #[error("feature extraction failed: {0}")]
    Extractor(#[from] curio_core::CurioError),
    /// Another extraction is writing the same output.
    #[error("{0}: another extraction is writing this file now (it holds the .lock beside it); wait for it to finish, or choose another output")]
    Busy(PathBuf),
    /// The data set's index is inconsistent.
    #[error(transparent)]
    Data(#[from] curio_data::DataError),
    /// Extraction was stopped (a stop flag, or the test hook) after some chunks.
    #[error("extraction stopped after {0} chunks (resume by running again)")]
    Stopped(usize),
}

pub(crate) fn file_err(path: &Path, e: impl std::fmt::Display) -> FeatureError {
    FeatureError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

pub(crate) fn bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FeatureError> {
    curio_core::write_atomic(path, bytes).map_err(|e| file_err(path, e))
}
