//! Features of single images cached by the sha256 of their bytes, for images that come one
//! request at a time rather than as a data set (`curio label-studio`): one small file per image
//! under a folder named by the extractor, written atomically.

use std::path::{Path, PathBuf};

use curio_core::FeatureExtractor;
use sha2::{Digest, Sha256};

use crate::{file_err, FeatureError, CACHE_REVISION, FORMAT_VERSION};

/// The cache of one extractor.
#[derive(Debug, Clone)]
pub struct ContentCache {
    dir: PathBuf,
    dim: usize,
}

impl ContentCache {
    /// The cache of `extractor` (weights `fingerprint`) under `cache/features/by-content`: its
    /// folder changes with the extractor, its weights, its preprocessing and the way features
    /// are computed ([`CACHE_REVISION`]).
    pub fn new(cache: &Path, extractor: &dyn FeatureExtractor, fingerprint: &str) -> Self {
        let mut h = Sha256::new();
        h.update(extractor.name());
        h.update(fingerprint);
        h.update(serde_json::to_string(extractor.preprocessing()).unwrap_or_default());
        h.update(FORMAT_VERSION.to_le_bytes());
        h.update(CACHE_REVISION.to_le_bytes());
        let key: String = h
            .finalize()
            .iter()
            .take(8)
            .map(|b| format!("{b:02x}"))
            .collect();
        Self::named(
            cache,
            &format!("{}-{key}", extractor.name()),
            extractor.dim(),
        )
    }

    /// The cache folder `name` of features of `dim` values.
    fn named(cache: &Path, name: &str, dim: usize) -> Self {
        Self {
            dir: cache.join("features").join("by-content").join(name),
            dim,
        }
    }

    fn path(&self, digest: &str) -> PathBuf {
        self.dir.join(format!("{digest}.f32"))
    }

    /// The cached features of the image whose bytes have sha256 `digest`; `None` when absent
    /// or not of this extractor's size.
    pub fn get(&self, digest: &str) -> Option<Vec<f32>> {
        let bytes = std::fs::read(self.path(digest)).ok()?;
        (bytes.len() == 4 * self.dim).then(|| {
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        })
    }

    /// Keep `features` for the image with sha256 `digest`.
    pub fn put(&self, digest: &str, features: &[f32]) -> Result<(), FeatureError> {
        std::fs::create_dir_all(&self.dir).map_err(|e| file_err(&self.dir, e))?;
        let path = self.path(digest);
        let bytes: Vec<u8> = features.iter().flat_map(|x| x.to_le_bytes()).collect();
        curio_core::write_atomic(&path, &bytes).map_err(|e| file_err(&path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn features_come_back_as_put_and_per_extractor() {
        let dir = tempfile::tempdir().unwrap();
        let c = ContentCache::named(dir.path(), "a", 3);
        assert!(c.get("d1").is_none());
        c.put("d1", &[1.0, -2.5, 3.0]).unwrap();
        assert_eq!(c.get("d1").unwrap(), vec![1.0, -2.5, 3.0]);
        assert!(ContentCache::named(dir.path(), "b", 3).get("d1").is_none());
        assert!(
            ContentCache::named(dir.path(), "a", 4).get("d1").is_none(),
            "another size"
        );
    }
}
