//! CORe50 in its own layout: `core50_128x128/sS/oO/C_SS_OO_FFF.png` (SPEC section 7).
//!
//! An instance is one object in one session; its category is `(object - 1) / 5`. Frame lists
//! are read from disk (never assumed to be 300). Sessions 3, 7 and 10 are the test set.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::index::{files_in, DatasetIndex, Instance, Item, Source};
use crate::DataError;

/// The ten CORe50 categories, in label order.
pub const CATEGORIES: [&str; 10] = [
    "plug adapter",
    "mobile phone",
    "scissors",
    "light bulb",
    "can",
    "glass",
    "ball",
    "marker",
    "cup",
    "remote control",
];

/// Which sessions and frames to use.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Core50Split {
    /// Test sessions (all their frames, all objects).
    pub test_sessions: Vec<usize>,
    /// Keep every n-th test frame (1 = all; CORe50's reduced list uses 20).
    pub test_stride: usize,
    /// Keep every n-th frame of a training instance (1 = all).
    pub train_stride: usize,
}

impl Default for Core50Split {
    fn default() -> Self {
        Self {
            test_sessions: vec![3, 7, 10],
            test_stride: 1,
            train_stride: 1,
        }
    }
}

/// The `core50_128x128` directory: `root` itself or `root/core50_128x128`.
fn images_dir(root: &Path) -> Result<PathBuf, DataError> {
    for p in [root.join("core50_128x128"), root.to_path_buf()] {
        if p.join("s1").is_dir() || (1..=11).any(|s| p.join(format!("s{s}")).is_dir()) {
            return Ok(p);
        }
    }
    Err(DataError::malformed(
        root,
        "expected CORe50's core50_128x128/sS/oO/C_SS_OO_FFF.png layout (no sS directories found)",
    ))
}

/// Index a CORe50 tree.
pub fn load(root: &Path, split: &Core50Split) -> Result<DatasetIndex, DataError> {
    if split.test_stride == 0 || split.train_stride == 0 {
        return Err(DataError::malformed(root, "split strides must be >= 1"));
    }
    let dir = images_dir(root)?;
    let mut idx = DatasetIndex {
        not_images: Vec::new(),
        name: "core50".into(),
        root: root.to_path_buf(),
        classes: CATEGORIES.iter().map(|s| s.to_string()).collect(),
        items: Vec::new(),
        train: Vec::new(),
        test: Vec::new(),
        split: format!(
            "test sessions {:?} (every {}th frame), every other session x object is a training instance (every {}th frame); category = (object-1)/5",
            split.test_sessions, split.test_stride, split.train_stride
        ),
    };
    for s in 1..=11 {
        let sdir = dir.join(format!("s{s}"));
        if !sdir.is_dir() {
            continue;
        }
        let test = split.test_sessions.contains(&s);
        for o in 1..=50usize {
            let odir = sdir.join(format!("o{o}"));
            if !odir.is_dir() {
                continue;
            }
            let label = (o - 1) / 5;
            let stride = if test {
                split.test_stride
            } else {
                split.train_stride
            };
            let (files, others) = files_in(&odir)?;
            idx.not_images.extend(others);
            for f in &files {
                let ok = f
                    .file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(&format!("C_{s:02}_{o:02}_")));
                if !ok {
                    return Err(DataError::malformed(
                        f,
                        format!(
                            "expected a frame named C_{s:02}_{o:02}_FFF.png in {}",
                            odir.display()
                        ),
                    ));
                }
            }
            let mut items = Vec::new();
            for f in files.into_iter().step_by(stride) {
                items.push(idx.items.len());
                idx.items.push(Item {
                    source: Source::File(f),
                    label,
                });
            }
            if items.is_empty() {
                continue;
            }
            if test {
                idx.test.extend(items);
            } else {
                idx.train.push(Instance {
                    name: format!("s{s}/o{o}"),
                    label,
                    items,
                });
            }
        }
    }
    if idx.items.is_empty() {
        return Err(DataError::malformed(
            &dir,
            "no CORe50 frames found under sS/oO/",
        ));
    }
    Ok(idx)
}
