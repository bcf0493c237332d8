//! The data set index: every image with its class and instance, and the train/test split.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::DataError;

/// Where one image comes from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum Source {
    /// An image file.
    File(PathBuf),
    /// Image `index` of an IDX file already loaded by the data set.
    Idx {
        /// The IDX images file.
        file: PathBuf,
        /// Position in it.
        index: usize,
    },
}

impl Source {
    /// A printable name: the path, or `file#index`.
    pub fn describe(&self) -> String {
        match self {
            Source::File(p) => p.display().to_string(),
            Source::Idx { file, index } => format!("{}#{index}", file.display()),
        }
    }
}

/// One image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Item {
    /// Where it comes from.
    pub source: Source,
    /// Its class.
    pub label: usize,
}

/// One object instance of the training pool: the unit a learner is asked about.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    /// A readable id, e.g. `s1/o12` or `cow/cow4#0`.
    pub name: String,
    /// Its class.
    pub label: usize,
    /// Its images (indices into [`DatasetIndex::items`]).
    pub items: Vec<usize>,
}

/// A data set as Curio's protocols see it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetIndex {
    /// Data set name, e.g. `core50`.
    pub name: String,
    /// Root directory it was read from.
    pub root: PathBuf,
    /// Class names; a label is an index here.
    pub classes: Vec<String>,
    /// Every image used (training instances and test set).
    pub items: Vec<Item>,
    /// Training instances.
    pub train: Vec<Instance>,
    /// Test images (indices into `items`).
    pub test: Vec<usize>,
    /// How the split was made, in words (recorded with results).
    pub split: String,
    /// Files in instance folders that are not images (`png`, `jpg`, `jpeg`) and were left out.
    #[serde(default)]
    pub not_images: Vec<PathBuf>,
}

impl DatasetIndex {
    /// One line: classes, training instances, images, and any files left out as not images.
    pub fn summary(&self) -> String {
        use curio_core::text::count;
        let mut s = format!(
            "{}: {}, {}, {}, {} in all",
            self.name,
            count(self.classes.len(), "class", "classes"),
            count(self.train.len(), "training instance", "training instances"),
            count(self.test.len(), "test image", "test images"),
            count(self.items.len(), "image", "images")
        );
        if !self.not_images.is_empty() {
            let shown: Vec<String> = self
                .not_images
                .iter()
                .take(5)
                .map(|p| p.display().to_string())
                .collect();
            s.push_str(&format!(
                "; {} left out: {}{}",
                count(
                    self.not_images.len(),
                    "file that is not an image was",
                    "files that are not images were"
                ),
                shown.join(", "),
                if self.not_images.len() > 5 {
                    ", …"
                } else {
                    ""
                }
            ));
        }
        s
    }

    /// Check that every image is in exactly one training instance or in the test set (a
    /// feature file marks test rows as those of no instance).
    pub fn check_partition(&self) -> Result<(), DataError> {
        let mut owners = vec![0u32; self.items.len()];
        let all = self.train.iter().flat_map(|i| &i.items).chain(&self.test);
        for &i in all {
            match owners.get_mut(i) {
                Some(n) => *n += 1,
                None => {
                    return Err(DataError::malformed(
                        &self.root,
                        format!("the index names image {i} of {}", self.items.len()),
                    ))
                }
            }
        }
        if let Some(i) = owners.iter().position(|&n| n != 1) {
            return Err(DataError::malformed(
                &self.root,
                format!(
                    "{} is in {} of the training instances and test set, not exactly one",
                    self.items[i].source.describe(),
                    owners[i]
                ),
            ));
        }
        Ok(())
    }

    /// sha256 of every file the index reads (each distinct image or IDX file once, in order:
    /// its path, length and bytes), so that a file replaced at the same path changes it. An
    /// unreadable file counts by its error, for extraction to report or skip.
    pub fn content_sha256(&self) -> String {
        use sha2::{Digest, Sha256};
        use std::io::Read;
        let mut h = Sha256::new();
        let mut seen = std::collections::HashSet::new();
        let mut buf = vec![0u8; 1 << 16];
        for item in &self.items {
            let file = match &item.source {
                Source::File(p) => p,
                Source::Idx { file, .. } => file,
            };
            if !seen.insert(file) {
                continue;
            }
            h.update(file.as_os_str().as_encoded_bytes());
            h.update([0]);
            match std::fs::File::open(file) {
                Ok(mut f) => {
                    let mut len = 0u64;
                    loop {
                        match f.read(&mut buf) {
                            Ok(0) => break,
                            Ok(n) => {
                                h.update(&buf[..n]);
                                len += n as u64;
                            }
                            Err(e) => {
                                h.update(format!("unreadable: {}", e.kind()));
                                break;
                            }
                        }
                    }
                    h.update(len.to_le_bytes());
                }
                Err(e) => h.update(format!("unreadable: {}", e.kind())),
            }
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Decode image `i` as RGB (grey images are expanded to three channels).
    pub fn load_image(&self, i: usize, idx_cache: &IdxCache) -> Result<image::RgbImage, DataError> {
        match &self.items[i].source {
            Source::File(p) => {
                let img = image::open(p)
                    .map_err(|e| DataError::malformed(p, format!("cannot decode image: {e}")))?;
                Ok(img.to_rgb8())
            }
            Source::Idx { file, index } => idx_cache.image(file, *index),
        }
    }
}

/// IDX files loaded once and shared by every image that points into them.
#[derive(Debug, Default)]
pub struct IdxCache {
    files: std::sync::Mutex<Vec<(PathBuf, std::sync::Arc<IdxPixels>)>>,
}

/// Rows, columns and pixels of one loaded IDX images file.
type IdxPixels = (usize, usize, Vec<u8>);

impl IdxCache {
    /// Image `index` of the IDX images file `file`, loading the file on first use.
    pub fn image(&self, file: &Path, index: usize) -> Result<image::RgbImage, DataError> {
        let entry = {
            let mut files = self.files.lock().expect("idx cache lock");
            match files.iter().find(|(p, _)| p == file) {
                Some((_, e)) => e.clone(),
                None => {
                    let raw = crate::mnist::read_idx_file(file)?;
                    let d = crate::mnist::images_header(file, &raw)?;
                    let e = std::sync::Arc::new((d.1, d.2, raw[16..].to_vec()));
                    files.push((file.to_path_buf(), e.clone()));
                    e
                }
            }
        };
        let (rows, cols, ref px) = *entry;
        let n = rows * cols;
        let grey = index
            .checked_mul(n)
            .and_then(|a| Some(a..a.checked_add(n)?))
            .and_then(|r| px.get(r))
            .ok_or_else(|| DataError::malformed(file, format!("no image #{index}")))?;
        let mut img = image::RgbImage::new(cols as u32, rows as u32);
        for (p, &g) in img.pixels_mut().zip(grey) {
            *p = image::Rgb([g, g, g]);
        }
        Ok(img)
    }
}

/// Sorted image files (`png`, `jpg`, `jpeg`) directly inside `dir`.
pub fn image_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    Ok(files_in(dir)?.0)
}

/// The sorted image files directly inside `dir`, and the other files there.
pub fn files_in(dir: &Path) -> Result<(Vec<PathBuf>, Vec<PathBuf>), DataError> {
    let (mut images, mut others): (Vec<PathBuf>, Vec<PathBuf>) = std::fs::read_dir(dir)
        .map_err(|e| DataError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .partition(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        });
    images.sort();
    others.sort();
    Ok((images, others))
}

/// Sorted sub-directories of `dir`.
pub fn sub_dirs(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| DataError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    out.sort();
    Ok(out)
}
