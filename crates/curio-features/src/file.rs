//! The feature file: safetensors arrays and a JSON sidecar, written atomically and read back
//! with every length checked.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use curio_core::Preprocessing;
use ndarray::Array2;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::{bytes_f32, file_err, write_atomic, FeatureError, FORMAT_VERSION};

/// Everything recorded about how a feature file was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureMeta {
    /// Format version ([`FORMAT_VERSION`]).
    pub version: u32,
    /// Curio's version.
    pub curio_version: String,
    /// Backbone name.
    pub backbone: String,
    /// sha256 of the weight file.
    pub weight_sha256: String,
    /// Preprocessing applied.
    pub preprocessing: Preprocessing,
    /// Input side fed to the network.
    pub image_size: usize,
    /// Feature width.
    pub dim: usize,
    /// Data set name.
    pub dataset: String,
    /// How the data set was split.
    pub split: String,
    /// Class names.
    pub classes: Vec<String>,
    /// Instance names (row `instance` values index this).
    pub instances: Vec<String>,
    /// Source of every row.
    pub sources: Vec<String>,
    /// Images skipped as unreadable.
    pub skipped: Vec<String>,
    /// Files in the data set's folders that are not images, left out of the index.
    #[serde(default)]
    pub not_images: Vec<String>,
    /// The data set's files when the features were made
    /// ([`curio_data::DatasetIndex::content_sha256`]).
    pub inputs_sha256: String,
}

/// Features of a data set, row per image.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureFile {
    /// Metadata and sources.
    pub meta: FeatureMeta,
    /// N x D features.
    pub features: Array2<f32>,
    /// Class of each row.
    pub labels: Vec<u32>,
    /// Training instance of each row, -1 for a test image.
    pub instance: Vec<i64>,
}

impl FeatureFile {
    /// Rows of training instance `i`.
    pub fn instance_rows(&self, i: usize) -> Vec<usize> {
        (0..self.instance.len())
            .filter(|&r| self.instance[r] == i as i64)
            .collect()
    }

    /// Rows of the test set.
    pub fn test_rows(&self) -> Vec<usize> {
        (0..self.instance.len())
            .filter(|&r| self.instance[r] < 0)
            .collect()
    }

    /// Features of the given rows.
    pub fn rows(&self, rows: &[usize]) -> Array2<f32> {
        self.features.select(ndarray::Axis(0), rows)
    }
}

/// The JSON sidecar (metadata) beside the feature file `path`.
pub fn sidecar(path: &Path) -> PathBuf {
    path.with_extension("json")
}

/// Write a feature file (safetensors + JSON sidecar), each atomically.
pub fn save(file: &FeatureFile, path: &Path) -> Result<(), FeatureError> {
    let fb = bytes_f32(
        file.features
            .as_standard_layout()
            .as_slice()
            .expect("contiguous"),
    );
    let lb: Vec<u8> = file.labels.iter().flat_map(|x| x.to_le_bytes()).collect();
    let ib: Vec<u8> = file.instance.iter().flat_map(|x| x.to_le_bytes()).collect();
    let n = file.labels.len();
    let meta = HashMap::from([(
        "curio".to_string(),
        format!("{{\"version\":{},\"sidecar\":\"json\"}}", file.meta.version),
    )]);
    let tensors = vec![
        (
            "features".to_string(),
            TensorView::new(Dtype::F32, vec![n, file.meta.dim], &fb)
                .map_err(|e| file_err(path, e))?,
        ),
        (
            "labels".to_string(),
            TensorView::new(Dtype::U32, vec![n], &lb).map_err(|e| file_err(path, e))?,
        ),
        (
            "instance".to_string(),
            TensorView::new(Dtype::I64, vec![n], &ib).map_err(|e| file_err(path, e))?,
        ),
    ];
    let bytes =
        safetensors::tensor::serialize(tensors, Some(meta)).map_err(|e| file_err(path, e))?;
    write_atomic(
        &sidecar(path),
        serde_json::to_string_pretty(&file.meta)
            .expect("meta json")
            .as_bytes(),
    )?;
    write_atomic(path, &bytes)
}

/// Read a feature file written by [`save`].
pub fn load(path: &Path) -> Result<FeatureFile, FeatureError> {
    const REDO: &str = "re-create it with `curio extract --config ... --out FILE`";
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e))?;
    let side = sidecar(path);
    if !side.is_file() {
        return Err(file_err(
            path,
            format!(
                "its JSON sidecar {} is missing (a feature file is the pair); {REDO}",
                side.display()
            ),
        ));
    }
    let meta: FeatureMeta =
        serde_json::from_str(&std::fs::read_to_string(&side).map_err(|e| file_err(&side, e))?)
            .map_err(|e| file_err(&side, format!("not a readable sidecar ({e}); {REDO}")))?;
    if meta.version != FORMAT_VERSION {
        return Err(file_err(
            path,
            format!(
                "feature file version {}, this build reads {FORMAT_VERSION}; {REDO}",
                meta.version
            ),
        ));
    }
    let st = SafeTensors::deserialize(&bytes).map_err(|e| {
        file_err(
            path,
            format!("not a readable safetensors file ({e}); {REDO}"),
        )
    })?;
    let get = |name: &str, dtype: safetensors::Dtype, rank: usize| {
        let t = st
            .tensor(name)
            .map_err(|e| file_err(path, format!("tensor `{name}`: {e}; {REDO}")))?;
        if t.dtype() != dtype || t.shape().len() != rank {
            return Err(file_err(
                path,
                format!(
                    "tensor `{name}` is {:?} of shape {:?}, expected {dtype:?} of rank {rank}; {REDO}",
                    t.dtype(),
                    t.shape()
                ),
            ));
        }
        Ok(t)
    };
    let f = get("features", safetensors::Dtype::F32, 2)?;
    let (rows, dim) = (f.shape()[0], f.shape()[1]);
    let features: Vec<f32> = f
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let labels: Vec<u32> = get("labels", safetensors::Dtype::U32, 1)?
        .data()
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let instance: Vec<i64> = get("instance", safetensors::Dtype::I64, 1)?
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    let bad = |m: String| Err(file_err(path, format!("{m}; {REDO}")));
    if dim != meta.dim {
        return bad(format!(
            "{dim} features per row, the sidecar says {}",
            meta.dim
        ));
    }
    for (what, n) in [
        ("labels", labels.len()),
        ("instance", instance.len()),
        ("sidecar sources", meta.sources.len()),
    ] {
        if n != rows {
            return bad(format!("{rows} feature rows but {n} {what}"));
        }
    }
    if let Some(l) = labels.iter().find(|&&l| l as usize >= meta.classes.len()) {
        return bad(format!(
            "label {l} but the sidecar names {} classes",
            meta.classes.len()
        ));
    }
    if let Some(i) = instance
        .iter()
        .find(|&&i| i < -1 || i >= meta.instances.len() as i64)
    {
        return bad(format!(
            "instance {i} but the sidecar names {} instances (-1 marks a test row)",
            meta.instances.len()
        ));
    }
    let features = Array2::from_shape_vec((rows, dim), features).map_err(|e| file_err(path, e))?;
    Ok(FeatureFile {
        meta,
        features,
        labels,
        instance,
    })
}
