//! What every feature extractor shares: turning a decoded image into the network's input
//! ([`Preprocessing::chw`]), and [`Concat`], several extractors' rows side by side.

use ndarray::{s, Array2};
use sha2::{Digest, Sha256};

use crate::{CurioError, FeatureExtractor, Preprocessing, Result};

impl Preprocessing {
    /// Resize (bilinear), centre-crop when `resize_shorter` is set, and normalise `img` into
    /// CHW f32 values: `(pixel * scale - mean) / std` per channel.
    pub fn chw(&self, img: &image::RgbImage) -> Vec<f32> {
        use image::imageops::{crop_imm, resize, FilterType};
        let s = self.input_size as u32;
        let resized = match self.resize_shorter {
            Some(short) => {
                let (w, h) = img.dimensions();
                let (nw, nh) = if w <= h {
                    (
                        short as u32,
                        ((h as f64 * short as f64 / w as f64).round() as u32).max(1),
                    )
                } else {
                    (
                        ((w as f64 * short as f64 / h as f64).round() as u32).max(1),
                        short as u32,
                    )
                };
                let r = resize(img, nw, nh, FilterType::Triangle);
                let (x0, y0) = ((nw.saturating_sub(s)) / 2, (nh.saturating_sub(s)) / 2);
                crop_imm(&r, x0, y0, s, s).to_image()
            }
            None if img.dimensions() == (s, s) => img.clone(),
            None => resize(img, s, s, FilterType::Triangle),
        };
        let n = (s * s) as usize;
        let mut out = vec![0f32; 3 * n];
        for (i, p) in resized.pixels().enumerate() {
            for c in 0..3 {
                out[c * n + i] = (p[c] as f32 * self.scale - self.mean[c]) / self.std[c];
            }
        }
        out
    }
}

/// One part of a [`Concat`]: an extractor, and whether its rows are made unit-length before
/// they are joined (so that a part with larger values does not outweigh the others).
pub struct Part {
    /// The extractor.
    pub extractor: Box<dyn FeatureExtractor>,
    /// Scale each of its rows to unit Euclidean length.
    pub unit: bool,
}

/// Several extractors run on the same images, their rows joined side by side in the order of
/// the parts (fused features). Each part preprocesses the images its own way.
pub struct Concat {
    parts: Vec<Part>,
    name: String,
    fingerprint: String,
    dim: usize,
}

impl Concat {
    /// The parts, in order; at least one.
    pub fn new(parts: Vec<Part>) -> Result<Self> {
        if parts.is_empty() {
            return Err(CurioError::Other(
                "a concatenation needs at least one part".into(),
            ));
        }
        let names: Vec<String> = parts
            .iter()
            .map(|p| {
                let n = p.extractor.name();
                if p.unit {
                    format!("unit({n})")
                } else {
                    n.to_string()
                }
            })
            .collect();
        // What decides each part's features: its name, weights and preprocessing.
        let described: Vec<String> = parts
            .iter()
            .zip(&names)
            .map(|(p, n)| {
                format!(
                    "{n}|{}|{:?}",
                    p.extractor.fingerprint(),
                    p.extractor.preprocessing()
                )
            })
            .collect();
        Ok(Self {
            name: format!("concat({})", names.join("+")),
            fingerprint: sha256_hex(described.join("\n").as_bytes()),
            dim: parts.iter().map(|p| p.extractor.dim()).sum(),
            parts,
        })
    }

    /// The parts.
    pub fn parts(&self) -> &[Part] {
        &self.parts
    }
}

impl FeatureExtractor for Concat {
    fn name(&self) -> &str {
        &self.name
    }
    fn dim(&self) -> usize {
        self.dim
    }
    /// The first part's (each part applies its own; all of them are in the fingerprint).
    fn preprocessing(&self) -> &Preprocessing {
        self.parts[0].extractor.preprocessing()
    }
    /// A digest of every part's name, fingerprint and preprocessing.
    fn fingerprint(&self) -> String {
        self.fingerprint.clone()
    }
    fn extract(&self, images: &[image::RgbImage]) -> Result<Array2<f32>> {
        let mut out = Array2::<f32>::zeros((images.len(), self.dim));
        let mut at = 0;
        for p in &self.parts {
            let mut rows = p.extractor.extract(images)?;
            let d = p.extractor.dim();
            if rows.dim() != (images.len(), d) {
                return Err(CurioError::Other(format!(
                    "part `{}` returned {:?} features for {} images of width {d}",
                    p.extractor.name(),
                    rows.dim(),
                    images.len()
                )));
            }
            if p.unit {
                unit_rows(&mut rows);
            }
            out.slice_mut(s![.., at..at + d]).assign(&rows);
            at += d;
        }
        Ok(out)
    }
}

/// A writer that passes everything on to `inner` and keeps the sha256 of what passed.
pub struct Sha256Writer<W> {
    inner: W,
    hasher: Sha256,
}

impl<W: std::io::Write> Sha256Writer<W> {
    /// Wrap `inner`.
    pub fn new(inner: W) -> Self {
        Self {
            inner,
            hasher: Sha256::new(),
        }
    }

    /// Flush, and the sha256 (hex) of everything written.
    pub fn finish(mut self) -> std::io::Result<String> {
        self.inner.flush()?;
        Ok(self
            .hasher
            .finalize()
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect())
    }
}

impl<W: std::io::Write> std::io::Write for Sha256Writer<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// The sha256 of `bytes` in lower-case hex: how Curio names weights, model files and feature
/// files by their content.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Scale every non-zero row of `rows` to unit Euclidean length.
pub fn unit_rows(rows: &mut Array2<f32>) {
    for mut r in rows.rows_mut() {
        let norm = r.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 0.0 {
            r.mapv_inplace(|v| v / norm);
        }
    }
}
