//! Features made elsewhere, from NumPy: `curio.save_features` writes the documented features
//! file, and `curio.evaluate(features=...)` takes such a file or the same arrays as a dict.

use std::path::{Path, PathBuf};

use curio_features::external::{self, Arrays};
use numpy::PyReadonlyArray1;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::{matrix, py_err};

/// The keys of a features dict; the others of `load_features`' dict are let through.
const KEYS: [&str; 5] = ["features", "labels", "instance", "classes", "paths"];
const LOADED: [&str; 7] = [
    "train",
    "test",
    "instances",
    "sources",
    "backbone",
    "path",
    "dim",
];

/// A 1-d integer array (any integer dtype, or a list of ints), as int64.
fn integers(x: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<i64>> {
    let py = x.py();
    let np = py.import("numpy")?;
    let arr = np.call_method1("asarray", (x,))?;
    let kind: String = arr.getattr("dtype")?.getattr("kind")?.extract()?;
    if !matches!(kind.as_str(), "i" | "u") {
        return Err(PyValueError::new_err(format!(
            "{what}: expected integers, got an array of dtype {}",
            arr.getattr("dtype")?.str()?
        )));
    }
    let ndim: usize = arr.getattr("ndim")?.extract()?;
    if ndim != 1 {
        return Err(PyValueError::new_err(format!(
            "{what}: expected a 1-d array, got {ndim} dimensions"
        )));
    }
    let kwargs = PyDict::new(py);
    kwargs.set_item("dtype", np.getattr("int64")?)?;
    let a = np.call_method("ascontiguousarray", (arr,), Some(&kwargs))?;
    let a: PyReadonlyArray1<'_, i64> = a.extract()?;
    Ok(a.as_array().to_vec())
}

/// A list of strings (a list, tuple or NumPy array of str).
fn strings(x: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<String>> {
    let list = if x.hasattr("tolist")? {
        x.call_method0("tolist")?
    } else {
        x.clone()
    };
    list.extract::<Vec<String>>()
        .map_err(|_| PyValueError::new_err(format!("{what}: expected a list of strings")))
}

fn arrays(
    features: &Bound<'_, PyAny>,
    labels: &Bound<'_, PyAny>,
    instance: &Bound<'_, PyAny>,
    classes: &Bound<'_, PyAny>,
    paths: Option<&Bound<'_, PyAny>>,
) -> PyResult<Arrays> {
    Ok(Arrays {
        features: matrix(features, "features", None)?,
        labels: integers(labels, "labels")?,
        instance: integers(instance, "instance")?,
        classes: strings(classes, "classes")?,
        paths: paths
            .filter(|p| !p.is_none())
            .map(|p| strings(p, "paths"))
            .transpose()?,
    })
}

/// The arrays of a features dict, every key checked.
pub(crate) fn arrays_of_dict(d: &Bound<'_, PyDict>) -> PyResult<Arrays> {
    for k in d.keys() {
        let k: String = k
            .extract()
            .map_err(|_| PyValueError::new_err("features: the dict's keys must be strings"))?;
        if !KEYS.contains(&k.as_str()) && !LOADED.contains(&k.as_str()) {
            return Err(PyValueError::new_err(format!(
                "features: unknown key {k:?}; a features dict has {}",
                KEYS.join(", ")
            )));
        }
    }
    let get = |k: &str| {
        d.get_item(k)?
            .ok_or_else(|| PyValueError::new_err(format!("features: the dict has no {k:?}")))
    };
    arrays(
        &get("features")?,
        &get("labels")?,
        &get("instance")?,
        &get("classes")?,
        d.get_item("paths")?.as_ref(),
    )
}

/// The features file the arrays of `d` make, as if read from a file named `<features dict>`.
pub(crate) fn file_of_dict(d: &Bound<'_, PyDict>) -> PyResult<curio_features::FeatureFile> {
    let a = arrays_of_dict(d)?;
    external::from_arrays(a, Path::new("<features dict>")).map_err(value_err)
}

/// A features file's checks fail as `ValueError` (bad arrays), or as the file error they are.
pub(crate) fn value_err(e: curio_features::FeatureError) -> PyErr {
    match e {
        curio_features::FeatureError::File { .. } => PyValueError::new_err(e.to_string()),
        other => py_err(other),
    }
}

/// save_features(path, *, features, labels, instance, classes, paths=None): write features
/// computed by your own code as a Curio features file (safetensors), for `curio eval
/// --features FILE` or `curio.evaluate(config, features=path)` with a config whose backbone is
/// `kind = "precomputed"`.
///
/// `features` is (N, dim) (float32, or converted to it), `labels` N class indices into
/// `classes` (the class names), `instance` N training-instance ids (any integers >= 0, each
/// of one class; -1 marks a test row), `paths` optionally the image of each row (shown by
/// `curio ask`). Bad arrays raise `ValueError` naming the array, before anything is written;
/// the file is written atomically.
#[pyfunction]
#[pyo3(signature = (path, *, features, labels, instance, classes, paths=None))]
pub fn save_features(
    py: Python<'_>,
    path: PathBuf,
    features: &Bound<'_, PyAny>,
    labels: &Bound<'_, PyAny>,
    instance: &Bound<'_, PyAny>,
    classes: &Bound<'_, PyAny>,
    paths: Option<&Bound<'_, PyAny>>,
) -> PyResult<()> {
    let a = arrays(features, labels, instance, classes, paths)?;
    py.allow_threads(|| external::write(&a, &path))
        .map_err(value_err)
}
