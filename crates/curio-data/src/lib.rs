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
    /// Check the split's values before anything is read; the error names the key as written
    /// (`dataset.split.test_sessions = [12]`).
    pub fn validate(&self) -> Result<(), String> {
        let at_least_one = |key: &str, v: usize| {
            if v == 0 {
                Err(format!("dataset.split.{key} = 0: expected an integer >= 1"))
            } else {
                Ok(())
            }
        };
        match self {
            DatasetSpec::Core50 { split, .. } => {
                if let Some(s) = split.test_sessions.iter().find(|s| !(1..=11).contains(*s)) {
                    return Err(format!(
                        "dataset.split.test_sessions = {:?}: CORe50's sessions are 1..=11 ({s} is not)",
                        split.test_sessions
                    ));
                }
                at_least_one("test_stride", split.test_stride)?;
                at_least_one("train_stride", split.train_stride)
            }
            DatasetSpec::Eth80 { split, .. } | DatasetSpec::Folder { split, .. } => {
                at_least_one("test_every", split.test_every)?;
                at_least_one("instances_per_object", split.instances_per_object)
            }
            DatasetSpec::Mnist { split, .. } => {
                at_least_one("group_size", split.group_size)?;
                at_least_one("instances_per_class", split.instances_per_class)?;
                at_least_one("test_per_class", split.test_per_class)
            }
        }
    }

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
            let mut what = "the data set root (dataset.root, or --root)".to_string();
            if root.is_relative() {
                let here = std::env::current_dir().map_or("?".into(), |d| d.display().to_string());
                what = format!(
                    "the data set root, relative to the folder curio runs in ({here}); give --root /path/to/the/data set or an absolute dataset.root"
                );
            }
            return Err(DataError::NotFound {
                path: root.to_path_buf(),
                what,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_relative_root_says_what_it_is_relative_to() {
        let spec = |root: &str| DatasetSpec::Eth80 {
            root: root.into(),
            split: Default::default(),
        };
        let e = spec("data/no-such-eth80").load().unwrap_err().to_string();
        let here = std::env::current_dir().unwrap().display().to_string();
        assert!(
            e.contains("data/no-such-eth80") && e.contains(&here) && e.contains("--root"),
            "{e}"
        );
        let e = spec("/no/such/eth80").load().unwrap_err().to_string();
        assert!(
            e.contains("/no/such/eth80") && e.contains("dataset.root, or --root"),
            "{e}"
        );
    }
}
