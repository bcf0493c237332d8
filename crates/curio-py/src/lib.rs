//! Curio from Python: the `curio` extension module (PyO3, abi3 for CPython >= 3.9).
//!
//! [`learner`] is `curio.Learner` (CBCL-PR on any NumPy features, saved as `curio ask`'s state
//! file), [`strategy`] is `curio.strategy(...)` and the adapter that runs a Python object as a
//! query strategy inside the protocol, and [`run`] is `curio.extract`, `curio.load_features`
//! and `curio.evaluate`. Errors arrive as Python exceptions (`ValueError`,
//! `FileNotFoundError`, `RuntimeError`), never as a panic; heavy work releases the GIL.

mod features;
mod learner;
mod run;
mod strategy;

use std::path::{Path, PathBuf};

use numpy::{PyArray2, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

/// Every kind Curio ships: its crates' components and the `diverse-curiosity` example.
pub(crate) fn registry() -> curio_registry::Registry {
    let mut r = curio_registry::Registry::with_builtins();
    curio_query_diverse::register(&mut r);
    r
}

/// An error from Curio's crates as a Python exception: bad configs, parameters and inputs are
/// `ValueError`, missing files `FileNotFoundError`, the rest `RuntimeError`.
pub(crate) fn py_err(e: impl Into<Failure>) -> PyErr {
    match e.into() {
        Failure::Value(m) => PyValueError::new_err(m),
        Failure::NotFound(m) => PyFileNotFoundError::new_err(m),
        Failure::Runtime(m) => PyRuntimeError::new_err(m),
    }
}

/// What kind of exception an error becomes.
pub(crate) enum Failure {
    Value(String),
    NotFound(String),
    Runtime(String),
}

fn is_not_found(e: &(dyn std::error::Error + 'static)) -> bool {
    let mut cur: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cur {
        if let Some(io) = c.downcast_ref::<std::io::Error>() {
            return io.kind() == std::io::ErrorKind::NotFound;
        }
        cur = c.source();
    }
    let text = e.to_string();
    // `(os error 2)` whole: "os error 2" is also the start of errors 20 to 29 (28: no space).
    text.contains("No such file or directory") || text.contains("(os error 2)")
}

impl From<curio_eval::EvalError> for Failure {
    fn from(e: curio_eval::EvalError) -> Self {
        use curio_eval::EvalError::*;
        let m = e.to_string();
        if is_not_found(&e) {
            return Failure::NotFound(m);
        }
        match e {
            Config { .. } | Registry(_) | Other(_) => Failure::Value(m),
            Learn {
                source: curio_core::CurioError::Param(_) | curio_core::CurioError::Dimension { .. },
                ..
            } => Failure::Value(m),
            _ => Failure::Runtime(m),
        }
    }
}

impl From<curio_registry::RegistryError> for Failure {
    fn from(e: curio_registry::RegistryError) -> Self {
        match e {
            curio_registry::RegistryError::Build { .. } => Failure::Runtime(e.to_string()),
            _ => Failure::Value(e.to_string()),
        }
    }
}

impl From<curio_core::CurioError> for Failure {
    fn from(e: curio_core::CurioError) -> Self {
        use curio_core::CurioError::*;
        match e {
            Param(_) | Dimension { .. } | Empty(_) => Failure::Value(e.to_string()),
            _ => Failure::Runtime(e.to_string()),
        }
    }
}

/// `NotFound` when a missing file caused `e`, else `otherwise` of its message.
fn not_found_or(
    e: &(dyn std::error::Error + 'static),
    otherwise: fn(String) -> Failure,
) -> Failure {
    if is_not_found(e) {
        Failure::NotFound(e.to_string())
    } else {
        otherwise(e.to_string())
    }
}

impl From<curio_registry::StateError> for Failure {
    fn from(e: curio_registry::StateError) -> Self {
        not_found_or(&e, Failure::Value)
    }
}

impl From<curio_features::FeatureError> for Failure {
    fn from(e: curio_features::FeatureError) -> Self {
        not_found_or(&e, Failure::Runtime)
    }
}

/// A config given as a path (`str` or `os.PathLike` naming a file), TOML text, or a dict:
/// its TOML text and the origin named in errors.
pub(crate) fn config_text(config: &Bound<'_, PyAny>) -> PyResult<(String, PathBuf)> {
    let py = config.py();
    if let Ok(d) = config.downcast::<PyDict>() {
        let json: String = py.import("json")?.call_method1("dumps", (d,))?.extract()?;
        let value: serde_json::Value = serde_json::from_str(&json)
            .map_err(|e| PyValueError::new_err(format!("config dict: {e}")))?;
        let text = toml::to_string(&value)
            .map_err(|e| PyValueError::new_err(format!("config dict: {e}")))?;
        return Ok((text, PathBuf::from("<dict>")));
    }
    let is_str = config.is_instance_of::<PyString>();
    let path: Option<PathBuf> = if is_str {
        let s: String = config.extract()?;
        // TOML text has a `=` or a `[`; anything else is a path.
        if s.contains('=') || s.contains('[') || s.contains('\n') {
            return Ok((s, PathBuf::from("<string>")));
        }
        Some(PathBuf::from(s))
    } else {
        config.extract::<PathBuf>().ok()
    };
    let Some(path) = path else {
        return Err(PyValueError::new_err(
            "config: expected a file path, TOML text or a dict",
        ));
    };
    match std::fs::read_to_string(&path) {
        Ok(t) => Ok((t, path)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(PyFileNotFoundError::new_err(
            format!("{}: no such config file", path.display()),
        )),
        Err(e) => Err(PyRuntimeError::new_err(format!("{}: {e}", path.display()))),
    }
}

/// A `(rows, dim)` float32 matrix from a Python object. float32 C-contiguous arrays are read in
/// place; any other real array (float64, integers, strided views) is converted to a float32
/// copy. Refused with `ValueError`, naming `what`: not 2-D, zero rows, the wrong width (when
/// `dim` is given), NaN or infinity.
pub(crate) fn matrix(
    x: &Bound<'_, PyAny>,
    what: &str,
    dim: Option<usize>,
) -> PyResult<ndarray::Array2<f32>> {
    let py = x.py();
    let arr: PyReadonlyArray2<'_, f32> = match x.extract::<PyReadonlyArray2<'_, f32>>() {
        Ok(a) => a,
        Err(_) => {
            let kind: String = x
                .getattr("dtype")
                .and_then(|d| d.getattr("kind"))
                .and_then(|k| k.extract())
                .unwrap_or_else(|_| "f".into());
            if !matches!(kind.as_str(), "f" | "i" | "u" | "b") {
                return Err(PyValueError::new_err(format!(
                    "{what}: dtype kind `{kind}` is not a real number type"
                )));
            }
            let np = py.import("numpy")?;
            let kwargs = PyDict::new(py);
            kwargs.set_item("dtype", np.getattr("float32")?)?;
            let converted = np
                .call_method("asarray", (x,), Some(&kwargs))
                .map_err(|e| {
                    PyValueError::new_err(format!(
                        "{what}: cannot be read as a float32 array ({e})"
                    ))
                })?;
            let ndim = converted.getattr("ndim")?.extract::<usize>()?;
            if ndim != 2 {
                return Err(PyValueError::new_err(format!(
                    "{what}: expected a 2-D array (views, dim), got {ndim} dimensions"
                )));
            }
            converted
                .downcast_into::<PyArray2<f32>>()
                .map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?
                .readonly()
        }
    };
    let shape = arr.shape();
    if shape[0] == 0 {
        return Err(PyValueError::new_err(format!("{what}: has no rows")));
    }
    if let Some(d) = dim {
        if shape[1] != d {
            return Err(PyValueError::new_err(format!(
                "{what}: has {} columns, the learner's features have {d}",
                shape[1]
            )));
        }
    }
    let a = arr.as_array().to_owned();
    if let Some(pos) = a.iter().position(|v| !v.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "{what}: element {} (row {}, column {}) is {}",
            pos,
            pos / shape[1].max(1),
            pos % shape[1].max(1),
            a.as_slice().map_or(f32::NAN, |s| s[pos])
        )));
    }
    Ok(a)
}

pub(crate) fn exists_or_not_found(p: &Path, what: &str) -> PyResult<()> {
    if p.exists() {
        Ok(())
    } else {
        Err(PyFileNotFoundError::new_err(format!(
            "{}: no such {what}",
            p.display()
        )))
    }
}

/// Curio: curiosity-driven continual learning of objects (CBCL-PR), from Python.
///
/// `Learner` learns classes one instance at a time from feature arrays; `strategy(kind, ...)`
/// builds any registered query strategy; `extract` and `load_features` give a data set's
/// features; `evaluate` runs Curio's protocol with built-in and Python strategies.
#[pymodule]
fn curio(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // Refused as the command line refuses it, before anything runs with the kernels it meant.
    curio_core::kernels::setting().map_err(PyValueError::new_err)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<learner::Learner>()?;
    m.add_class::<strategy::Strategy>()?;
    m.add_function(wrap_pyfunction!(strategy::strategy, m)?)?;
    m.add_function(wrap_pyfunction!(strategy::kinds, m)?)?;
    m.add_function(wrap_pyfunction!(run::extract, m)?)?;
    m.add_function(wrap_pyfunction!(run::load_features, m)?)?;
    m.add_function(wrap_pyfunction!(run::evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(features::save_features, m)?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #[derive(Debug)]
    struct Said(&'static str);
    impl std::fmt::Display for Said {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str(self.0)
        }
    }
    impl std::error::Error for Said {}

    #[test]
    fn only_a_missing_file_is_not_found() {
        assert!(super::is_not_found(&Said(
            "x.json: cannot open (os error 2)"
        )));
        assert!(super::is_not_found(&std::io::Error::from(
            std::io::ErrorKind::NotFound
        )));
        for other in [
            "x.json: No space left on device (os error 28)",
            "Not a directory (os error 20)",
        ] {
            assert!(!super::is_not_found(&Said(other)), "{other}");
        }
    }
}
