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

/// Read a whole IDX file, gunzipping when it starts with the gzip magic.
pub fn read_idx_file(path: &Path) -> Result<Vec<u8>, DataError> {
    let raw = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    if raw.starts_with(&[0x1f, 0x8b]) {
        let mut out = Vec::new();
        flate2::read::GzDecoder::new(&raw[..])
            .read_to_end(&mut out)
            .map_err(|e| DataError::io(path, e))?;
        Ok(out)
    } else {
        Ok(raw)
    }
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
    let d = header(&ipath, &images, 0x0000_0803, 3)?;
    let l = header(&lpath, &labels, 0x0000_0801, 1)?;
    let (n, rows, cols) = (d[0], d[1], d[2]);
    if images.len() != 16 + n * rows * cols {
        return Err(DataError::malformed(
            &ipath,
            format!("expected {n} images of {rows}x{cols} pixels after the header"),
        ));
    }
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
}
