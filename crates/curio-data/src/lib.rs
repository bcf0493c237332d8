//! Data sets for Curio: they index images into object *instances* (the unit a learner is asked
//! about) with a category label, and split them into training instances and a test set.
//!
//! Loaders: [`mnist`] (IDX files, gzipped or not). Nothing here decodes features; the feature
//! pipeline (`curio-features`) reads the images an index points to.
#![deny(missing_docs)]

pub mod mnist;

use std::path::PathBuf;
use thiserror::Error;

/// Errors of the data loaders: each names the file or directory and what was expected there.
#[derive(Debug, Error)]
pub enum DataError {
    /// A file or directory could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A file or directory does not have the expected shape.
    #[error("{path}: {message}")]
    Malformed {
        /// The path.
        path: PathBuf,
        /// What was expected.
        message: String,
    },
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn malformed(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Malformed {
            path: path.into(),
            message: message.into(),
        }
    }
}
