//! Data sets for Curio: they index images into object *instances* (the unit a learner is asked
//! about) with a category label, and split them into training instances and a test set.
//!
//! Loaders: [`core50`] (CORe50's own layout), [`folder`] (`ROOT/CATEGORY/INSTANCE/*`, which
//! covers ETH-80), and [`mnist`] (IDX files, gzipped or not, e.g. MNIST and Fashion-MNIST).
//! A [`DatasetSpec`] names one of them with its split parameters, as a config section. Nothing
//! here computes features; the feature pipeline (`curio-features`) decodes the images an index
//! points to.
#![deny(missing_docs)]

pub mod core50;
pub mod fetch;
pub mod folder;
mod index;
pub mod mnist;

pub use index::{files_in, image_files, sub_dirs, DatasetIndex, IdxCache, Instance, Item, Source};

/// A data set and its split, as written in a config (`kind = "core50" | "eth80" | "folder" | "mnist"`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum DatasetSpec {
    /// CORe50 in its own layout.
    Core50 {
        /// Root (containing `core50_128x128`, or that directory itself).
        root: PathBuf,
        /// Sessions and strides.
        #[serde(default)]
        split: core50::Core50Split,
    },
    /// ETH-80 (`CATEGORY/OBJECT/*.png`).
    Eth80 {
        /// Root.
        root: PathBuf,
        /// View split.
        #[serde(default)]
        split: folder::FolderSplit,
    },
    /// Any `ROOT/CATEGORY/INSTANCE/*` folder.
    Folder {
        /// Root.
        root: PathBuf,
        /// View split.
        #[serde(default)]
        split: folder::FolderSplit,
    },
    /// MNIST-style IDX files.
    Mnist {
        /// Directory with `train-*` and `t10k-*` IDX files.
        root: PathBuf,
        /// A name for the data set (e.g. `fashion-mnist`).
        #[serde(default = "default_mnist_name")]
        name: String,
        /// Grouping into instances.
        #[serde(default)]
        split: mnist::MnistSplit,
    },
}

fn default_mnist_name() -> String {
    "mnist".into()
}

impl DatasetSpec {
    /// The root directory.
    pub fn root(&self) -> &std::path::Path {
        match self {
            DatasetSpec::Core50 { root, .. }
            | DatasetSpec::Eth80 { root, .. }
            | DatasetSpec::Folder { root, .. }
            | DatasetSpec::Mnist { root, .. } => root,
        }
    }

    /// Replace the root (the `--root` override).
    pub fn set_root(&mut self, new: PathBuf) {
        match self {
            DatasetSpec::Core50 { root, .. }
            | DatasetSpec::Eth80 { root, .. }
            | DatasetSpec::Folder { root, .. }
            | DatasetSpec::Mnist { root, .. } => *root = new,
        }
    }

    /// Index the data set.
    pub fn load(&self) -> Result<DatasetIndex, DataError> {
        let root = self.root();
        if !root.exists() {
            return Err(DataError::NotFound {
                path: root.to_path_buf(),
                what: "the data set root (dataset.root, or --root)".into(),
            });
        }
        match self {
            DatasetSpec::Core50 { root, split } => core50::load(root, split),
            DatasetSpec::Eth80 { root, split } => folder::load("eth80", root, split),
            DatasetSpec::Folder { root, split } => folder::load("folder", root, split),
            DatasetSpec::Mnist { root, name, split } => mnist::index(name, root, split),
        }
    }
}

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
    /// A file or directory that should be there is not.
    #[error("{path}: not found: {what}")]
    NotFound {
        /// The path.
        path: PathBuf,
        /// What it should be.
        what: String,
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
