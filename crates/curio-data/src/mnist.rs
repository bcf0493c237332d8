//! MNIST-style IDX files (`*-images-idx3-ubyte[.gz]`, `*-labels-idx1-ubyte[.gz]`), as used by
//! MNIST and Fashion-MNIST.

use std::io::Read;
use std::path::{Path, PathBuf};

use crate::DataError;

/// Images and labels of one IDX split.
#[derive(Debug, Clone, PartialEq)]
pub struct IdxImages {
    /// Rows x columns of every image.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Pixels, image after image, row-major, 0..=255.
    pub pixels: Vec<u8>,
    /// One label per image.
    pub labels: Vec<u8>,
}

impl IdxImages {
    /// Number of images.
    pub fn len(&self) -> usize {
        self.labels.len()
    }
    /// True when there are no images.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }
    /// Pixels of image `i`.
    pub fn image(&self, i: usize) -> &[u8] {
        let n = self.rows * self.cols;
        &self.pixels[i * n..(i + 1) * n]
    }
}

/// Which half of the data set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// `train-*`.
    Train,
    /// `t10k-*`.
    Test,
}

/// Find `STEM` or `STEM.gz` in `dir`.
fn find(dir: &Path, stem: &str) -> Result<PathBuf, DataError> {
    for name in [format!("{stem}.gz"), stem.to_string()] {
        let p = dir.join(&name);
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(DataError::malformed(
        dir,
        format!("expected an IDX file `{stem}` or `{stem}.gz` here"),
    ))
}

/// The most an IDX file may hold once gunzipped (full MNIST's training images are 47 MB).
pub const MAX_IDX_BYTES: u64 = 1 << 30;

/// Read a whole IDX file, gunzipping when it starts with the gzip magic; at most
/// [`MAX_IDX_BYTES`] either way.
pub fn read_idx_file(path: &Path) -> Result<Vec<u8>, DataError> {
    let too_big = || {
        DataError::malformed(
            path,
            format!("more than {MAX_IDX_BYTES} bytes: not an IDX file this reader accepts"),
        )
    };
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut raw = Vec::new();
    file.take(MAX_IDX_BYTES + 1)
        .read_to_end(&mut raw)
        .map_err(|e| DataError::io(path, e))?;
    if raw.len() as u64 > MAX_IDX_BYTES {
        return Err(too_big());
    }
    if !raw.starts_with(&[0x1f, 0x8b]) {
        return Ok(raw);
    }
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(&raw[..])
        .take(MAX_IDX_BYTES + 1)
        .read_to_end(&mut out)
        .map_err(|e| DataError::io(path, e))?;
    if out.len() as u64 > MAX_IDX_BYTES {
        return Err(too_big());
    }
    Ok(out)
}

fn header(path: &Path, data: &[u8], magic: u32, dims: usize) -> Result<Vec<usize>, DataError> {
    let need = 4 + 4 * dims;
    if data.len() < need {
        return Err(DataError::malformed(
            path,
            "file is shorter than its IDX header",
        ));
    }
    let word = |i: usize| {
        u32::from_be_bytes([
            data[4 * i],
            data[4 * i + 1],
            data[4 * i + 2],
            data[4 * i + 3],
        ])
    };
    if word(0) != magic {
        return Err(DataError::malformed(
            path,
            format!("IDX magic {:#010x}, expected {magic:#010x}", word(0)),
        ));
    }
    Ok((1..=dims).map(|i| word(i) as usize).collect())
}

/// Load one split from `dir` (files named as in the MNIST distribution).
pub fn load(dir: &Path, split: Split) -> Result<IdxImages, DataError> {
    let prefix = match split {
        Split::Train => "train",
        Split::Test => "t10k",
    };
    let ipath = find(dir, &format!("{prefix}-images-idx3-ubyte"))?;
    let lpath = find(dir, &format!("{prefix}-labels-idx1-ubyte"))?;
    let images = read_idx_file(&ipath)?;
    let labels = read_idx_file(&lpath)?;
    let (n, rows, cols) = images_header(&ipath, &images)?;
    let l = header(&lpath, &labels, 0x0000_0801, 1)?;
    if l[0] != n || labels.len() != 8 + n {
        return Err(DataError::malformed(
            &lpath,
            format!("expected {n} labels to match {}", ipath.display()),
        ));
    }
    Ok(IdxImages {
        rows,
        cols,
        pixels: images[16..].to_vec(),
        labels: labels[8..].to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::Source;

    fn write_idx(dir: &Path, n: usize) {
        let mut img = vec![0, 0, 8, 3];
        for v in [n as u32, 2, 2] {
            img.extend(v.to_be_bytes());
        }
        img.extend((0..n * 4).map(|i| i as u8));
        std::fs::write(dir.join("t10k-images-idx3-ubyte"), img).unwrap();
        let mut lab = vec![0, 0, 8, 1];
        lab.extend((n as u32).to_be_bytes());
        lab.extend((0..n).map(|i| (i % 10) as u8));
        std::fs::write(dir.join("t10k-labels-idx1-ubyte"), lab).unwrap();
    }

    #[test]
    fn reads_plain_idx_and_rejects_truncation() {
        let dir = tempfile::tempdir().unwrap();
        write_idx(dir.path(), 3);
        let d = load(dir.path(), Split::Test).unwrap();
        assert_eq!((d.len(), d.rows, d.cols), (3, 2, 2));
        assert_eq!(d.image(2), &[8, 9, 10, 11]);
        let p = dir.path().join("t10k-images-idx3-ubyte");
        let mut raw = std::fs::read(&p).unwrap();
        raw.pop();
        std::fs::write(&p, raw).unwrap();
        let e = load(dir.path(), Split::Test).unwrap_err().to_string();
        assert!(
            e.contains("t10k-images-idx3-ubyte") && e.contains("expected 3 images"),
            "{e}"
        );
        let e = load(dir.path(), Split::Train).unwrap_err().to_string();
        assert!(e.contains("train-images-idx3-ubyte"), "{e}");
    }

    #[test]
    fn mutated_idx_files_are_errors_never_panics() {
        let dir = tempfile::tempdir().unwrap();
        write_idx(dir.path(), 5);
        let images = dir.path().join("t10k-images-idx3-ubyte");
        let base = std::fs::read(&images).unwrap();
        let bad = dir.path().join("bad");
        std::fs::create_dir_all(&bad).unwrap();
        std::fs::copy(
            dir.path().join("t10k-labels-idx1-ubyte"),
            bad.join("t10k-labels-idx1-ubyte"),
        )
        .unwrap();
        let cases = 1500;
        let parse = |b: &[u8]| {
            std::fs::write(bad.join("t10k-images-idx3-ubyte"), b).unwrap();
            load(&bad, Split::Test)
        };
        let ran = curio_testkit::never_panics(11, &base, cases, parse).unwrap();
        assert_eq!(ran, cases + cases / 8);
        // Gzipped too: the decoder's input mutated.
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        std::io::Write::write_all(&mut gz, &base).unwrap();
        let gz = gz.finish().unwrap();
        std::fs::remove_file(bad.join("t10k-images-idx3-ubyte")).unwrap();
        let parse = |b: &[u8]| {
            std::fs::write(bad.join("t10k-images-idx3-ubyte.gz"), b).unwrap();
            load(&bad, Split::Test)
        };
        curio_testkit::never_panics(12, &gz, cases, parse).unwrap();
        // A header whose counts multiply past usize, or past the file, is refused by name.
        let mut huge = vec![0, 0, 8, 3];
        for v in [u32::MAX, u32::MAX, u32::MAX] {
            huge.extend(v.to_be_bytes());
        }
        let e = parse(&huge).unwrap_err().to_string();
        assert!(e.contains("images of 4294967295x4294967295"), "{e}");
    }

    #[test]
    fn a_group_that_never_fills_is_left_out_not_tested_on() {
        let dir = tempfile::tempdir().unwrap();
        write_idx(dir.path(), 25);
        for f in ["images-idx3-ubyte", "labels-idx1-ubyte"] {
            std::fs::copy(
                dir.path().join(format!("t10k-{f}")),
                dir.path().join(format!("train-{f}")),
            )
            .unwrap();
        }
        // Three training images per class (labels i % 10, 25 images): one full pair each for
        // classes 0-4 and a leftover image.
        let split = MnistSplit {
            group_size: 2,
            instances_per_class: 5,
            test_per_class: 1,
            class_names: None,
        };
        let idx = index("t", dir.path(), &split).unwrap();
        let mut owner = vec![0usize; idx.items.len()];
        for inst in &idx.train {
            assert_eq!(inst.items.len(), 2);
            for &i in &inst.items {
                owner[i] += 1;
            }
        }
        for &i in &idx.test {
            owner[i] += 1;
            assert!(
                matches!(&idx.items[i].source, Source::Idx { file, .. } if file.ends_with("t10k-images-idx3-ubyte"))
            );
        }
        assert!(
            owner.iter().all(|&n| n == 1),
            "every image is a training image or a test image: {owner:?}"
        );
        assert_eq!(idx.train.len(), 10);
        assert_eq!(idx.test.len(), 10);
    }
}

/// The header of an images file, `(n, rows, cols)`, checked against the file's length (the
/// product computed without overflow).
pub(crate) fn images_header(path: &Path, data: &[u8]) -> Result<(usize, usize, usize), DataError> {
    let d = header(path, data, 0x0000_0803, 3)?;
    let (n, rows, cols) = (d[0], d[1], d[2]);
    let body = n.checked_mul(rows).and_then(|x| x.checked_mul(cols));
    if rows == 0 || cols == 0 || body.and_then(|b| b.checked_add(16)) != Some(data.len()) {
        return Err(DataError::malformed(
            path,
            format!(
                "expected {n} images of {rows}x{cols} pixels after the header, found {} bytes",
                data.len().saturating_sub(16)
            ),
        ));
    }
    Ok((n, rows, cols))
}

/// How an MNIST-style set becomes instances: fixed groups of same-class images.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MnistSplit {
    /// Images per instance: consecutive training images of one class, in file order.
    pub group_size: usize,
    /// Training instances per class.
    pub instances_per_class: usize,
    /// Test images per class, the first in file order of the `t10k` files.
    pub test_per_class: usize,
    /// Class names (default: the digit).
    pub class_names: Option<Vec<String>>,
}

impl Default for MnistSplit {
    fn default() -> Self {
        Self {
            group_size: 10,
            instances_per_class: 20,
            test_per_class: 100,
            class_names: None,
        }
    }
}

/// Index an MNIST-style directory as instances of `group_size` same-class images.
pub fn index(name: &str, dir: &Path, split: &MnistSplit) -> Result<crate::DatasetIndex, DataError> {
    use crate::index::{Instance, Item, Source};
    if split.group_size == 0 || split.instances_per_class == 0 {
        return Err(DataError::malformed(
            dir,
            "group_size and instances_per_class must be >= 1",
        ));
    }
    let train = load(dir, Split::Train)?;
    let test = load(dir, Split::Test)?;
    let n_classes = train
        .labels
        .iter()
        .copied()
        .max()
        .map_or(0, |m| m as usize + 1);
    let classes = match &split.class_names {
        Some(names) if names.len() == n_classes => names.clone(),
        Some(names) => {
            return Err(DataError::malformed(
                dir,
                format!("{} class names given for {n_classes} classes", names.len()),
            ))
        }
        None => (0..n_classes).map(|c| c.to_string()).collect(),
    };
    let ifile = |s: &str| find(dir, &format!("{s}-images-idx3-ubyte"));
    let (trf, tef) = (ifile("train")?, ifile("t10k")?);
    let mut idx = crate::DatasetIndex {
        not_images: Vec::new(),
        name: name.to_string(),
        root: dir.to_path_buf(),
        classes,
        items: Vec::new(),
        train: Vec::new(),
        test: Vec::new(),
        split: format!(
            "instances are fixed groups of {} consecutive same-class training images ({} per class); test: the first {} t10k images of each class",
            split.group_size, split.instances_per_class, split.test_per_class
        ),
    };
    // A group's images become items only once it is full: a group that never fills is left
    // out, never mistaken for test images.
    let mut groups: Vec<Vec<usize>> = vec![Vec::new(); n_classes];
    let mut done = vec![0usize; n_classes];
    for (i, &l) in train.labels.iter().enumerate() {
        let l = l as usize;
        if done[l] >= split.instances_per_class {
            continue;
        }
        groups[l].push(i);
        if groups[l].len() == split.group_size {
            let first = idx.items.len();
            for f in std::mem::take(&mut groups[l]) {
                idx.items.push(Item {
                    source: Source::Idx {
                        file: trf.clone(),
                        index: f,
                    },
                    label: l,
                });
            }
            idx.train.push(Instance {
                name: format!("{}#{}", idx.classes[l], done[l]),
                label: l,
                items: (first..idx.items.len()).collect(),
            });
            done[l] += 1;
        }
    }
    let mut taken = vec![0usize; n_classes];
    for (i, &l) in test.labels.iter().enumerate() {
        let l = l as usize;
        if l < n_classes && taken[l] < split.test_per_class {
            taken[l] += 1;
            idx.test.push(idx.items.len());
            idx.items.push(Item {
                source: Source::Idx {
                    file: tef.clone(),
                    index: i,
                },
                label: l,
            });
        }
    }
    Ok(idx)
}
