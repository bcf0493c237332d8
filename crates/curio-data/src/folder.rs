//! Image folders `ROOT/CATEGORY/INSTANCE/*.png|jpg` (ETH-80 has this shape:
//! `CATEGORY/OBJECT/OBJECT-ELEV-AZIM.png`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::index::{files_in, sub_dirs, DatasetIndex, Instance, Item, Source};
use crate::DataError;

/// How an object's views are split (SPEC section 7, ETH-80 protocol).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FolderSplit {
    /// Every `test_every`-th view (in file-name order, starting with the first) is a test view.
    pub test_every: usize,
    /// The remaining views are cut, in order, into this many contiguous training instances
    /// (like CORe50's sessions).
    pub instances_per_object: usize,
}

impl Default for FolderSplit {
    fn default() -> Self {
        Self {
            test_every: 4,
            instances_per_object: 3,
        }
    }
}

/// Index `root` as `CATEGORY/INSTANCE/*` with `split`.
pub fn load(name: &str, root: &Path, split: &FolderSplit) -> Result<DatasetIndex, DataError> {
    if split.test_every < 2 {
        return Err(DataError::malformed(
            root,
            format!("split.test_every must be >= 2, got {}", split.test_every),
        ));
    }
    if split.instances_per_object == 0 {
        return Err(DataError::malformed(
            root,
            "split.instances_per_object must be >= 1",
        ));
    }
    if !root.is_dir() {
        return Err(DataError::malformed(
            root,
            "expected a directory of CATEGORY/INSTANCE/*.png|jpg",
        ));
    }
    let cats = sub_dirs(root)?;
    if cats.is_empty() {
        return Err(DataError::malformed(
            root,
            "expected CATEGORY sub-directories, found none",
        ));
    }
    let mut idx = DatasetIndex {
        not_images: Vec::new(),
        name: name.to_string(),
        root: root.to_path_buf(),
        classes: Vec::new(),
        items: Vec::new(),
        train: Vec::new(),
        test: Vec::new(),
        split: format!(
            "per object: every {}th view (first included) is a test view; the other views, in file-name order, form {} contiguous training instances",
            split.test_every, split.instances_per_object
        ),
    };
    for cat in cats {
        let label = idx.classes.len();
        let cname = cat.file_name().unwrap().to_string_lossy().into_owned();
        idx.classes.push(cname.clone());
        let objects = sub_dirs(&cat)?;
        if objects.is_empty() {
            return Err(DataError::malformed(
                &cat,
                "expected INSTANCE sub-directories with images, found none",
            ));
        }
        for obj in objects {
            let (files, others) = files_in(&obj)?;
            idx.not_images.extend(others);
            if files.len() < split.test_every {
                return Err(DataError::malformed(
                    &obj,
                    format!(
                        "expected at least {} images, found {}",
                        split.test_every,
                        files.len()
                    ),
                ));
            }
            let oname = obj.file_name().unwrap().to_string_lossy().into_owned();
            let mut rest = Vec::new();
            for (i, f) in files.into_iter().enumerate() {
                let item = idx.items.len();
                idx.items.push(Item {
                    source: Source::File(f),
                    label,
                });
                if i % split.test_every == 0 {
                    idx.test.push(item);
                } else {
                    rest.push(item);
                }
            }
            let k = split.instances_per_object.min(rest.len());
            for part in 0..k {
                let (a, b) = (part * rest.len() / k, (part + 1) * rest.len() / k);
                idx.train.push(Instance {
                    name: format!("{cname}/{oname}#{part}"),
                    label,
                    items: rest[a..b].to_vec(),
                });
            }
        }
    }
    Ok(idx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_views_into_test_and_instances() {
        let dir = tempfile::tempdir().unwrap();
        for (c, o) in [("cup", "cup1"), ("cup", "cup2"), ("dog", "dog1")] {
            let d = dir.path().join(c).join(o);
            std::fs::create_dir_all(&d).unwrap();
            for v in 0..9 {
                image::RgbImage::new(2, 2)
                    .save(d.join(format!("{o}-{v:03}.png")))
                    .unwrap();
            }
        }
        let idx = load(
            "t",
            dir.path(),
            &FolderSplit {
                test_every: 3,
                instances_per_object: 2,
            },
        )
        .unwrap();
        assert_eq!(idx.classes, vec!["cup", "dog"]);
        assert_eq!(idx.test.len(), 9);
        assert_eq!(idx.train.len(), 6);
        assert!(idx.train.iter().all(|i| i.items.len() == 3));
        assert_eq!(idx.train[5].label, 1);
        let e = load("t", &dir.path().join("nope"), &FolderSplit::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("nope") && e.contains("CATEGORY"), "{e}");
        // Through the config: a missing root is "not found".
        let spec = crate::DatasetSpec::Eth80 {
            root: dir.path().join("nope"),
            split: FolderSplit::default(),
        };
        let e = spec.load().unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("not found"), "{e}");
        // Files that are not images are counted and listed, not silently dropped.
        std::fs::write(dir.path().join("cup/cup1/notes.txt"), "x").unwrap();
        std::fs::write(dir.path().join("dog/dog1/Thumbs.db"), "x").unwrap();
        let idx = load(
            "t",
            dir.path(),
            &FolderSplit {
                test_every: 3,
                instances_per_object: 2,
            },
        )
        .unwrap();
        assert_eq!(idx.not_images.len(), 2);
        let s = idx.summary();
        assert!(
            s.contains("2 files that are not images") && s.contains("notes.txt"),
            "{s}"
        );
        assert!(
            s.contains("6 training instances") && s.contains("9 test images"),
            "{s}"
        );
    }
}
