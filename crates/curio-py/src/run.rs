//! `curio.extract`, `curio.load_features` and `curio.evaluate`: the CLI's feature cache and
//! evaluation, with Python strategies inside the protocol. Long work runs on a worker thread
//! with the GIL released; the calling thread checks for Ctrl-C and, on KeyboardInterrupt, lets
//! the runs under way finish (as `curio eval` does) before raising it.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use curio_eval::{EvalConfig, EvalError, StrategyConfig};
use curio_registry::Component;
use numpy::IntoPyArray;
use pyo3::exceptions::{PyRuntimeError, PyTypeError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::strategy::PyStrategy;
use crate::{config_text, py_err, registry};

/// Run `work` on a thread with the GIL released, setting `stop` on Ctrl-C; returns its result
/// and the KeyboardInterrupt, if there was one.
fn interruptible<T: Send>(
    py: Python<'_>,
    stop: &Arc<AtomicBool>,
    work: impl FnOnce() -> T + Send,
) -> (T, Option<PyErr>) {
    py.allow_threads(|| {
        std::thread::scope(|s| {
            let h = s.spawn(work);
            let mut interrupt = None;
            while !h.is_finished() {
                std::thread::sleep(Duration::from_millis(50));
                if interrupt.is_none() {
                    if let Err(e) = Python::with_gil(|py| py.check_signals()) {
                        stop.store(true, Ordering::SeqCst);
                        eprintln!("\nstopping: finishing the work under way");
                        interrupt = Some(e);
                    }
                }
            }
            let out = h.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
            (out, interrupt)
        })
    })
}

fn parse_config(
    config: &Bound<'_, PyAny>,
    root: Option<&Bound<'_, PyAny>>,
) -> PyResult<EvalConfig> {
    let (text, origin) = config_text(config)?;
    let mut cfg = EvalConfig::parse(&text, &origin).map_err(py_err)?;
    if let Some(r) = root {
        cfg.set_root(r.extract::<PathBuf>()?).map_err(py_err)?;
    }
    Ok(cfg)
}

fn cache(cache_dir: Option<PathBuf>) -> PathBuf {
    curio_weights::cache_dir(cache_dir.as_deref())
}

/// The arrays of a feature file, as a dict.
fn feature_dict<'py>(
    py: Python<'py>,
    f: curio_features::FeatureFile,
    path: &Path,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let train: Vec<bool> = f.instance.iter().map(|&i| i >= 0).collect();
    let test: Vec<bool> = train.iter().map(|t| !t).collect();
    d.set_item("features", f.features.into_pyarray(py))?;
    d.set_item(
        "labels",
        f.labels
            .iter()
            .map(|&l| l as i64)
            .collect::<Vec<_>>()
            .into_pyarray(py),
    )?;
    d.set_item("instance", f.instance.into_pyarray(py))?;
    d.set_item("train", train.into_pyarray(py))?;
    d.set_item("test", test.into_pyarray(py))?;
    d.set_item("classes", f.meta.classes.clone())?;
    d.set_item("instances", f.meta.instances.clone())?;
    d.set_item("sources", f.meta.sources.clone())?;
    d.set_item("backbone", f.meta.backbone.clone())?;
    d.set_item("path", path.to_path_buf())?;
    Ok(d)
}

/// load_features(path) -> dict: a feature file written by `curio extract` (or the cache):
/// `features` (rows, dim) float32, `labels` (rows,) int64 (index into `classes`), `instance`
/// (rows,) int64 (the training instance of each row, -1 for a test image), boolean masks
/// `train` and `test`, and the names `classes`, `instances`, `sources`.
#[pyfunction]
pub fn load_features<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    crate::exists_or_not_found(&path, "feature file")?;
    let f = py
        .allow_threads(|| curio_features::load(&path))
        .map_err(py_err)?;
    feature_dict(py, f, &path)
}

/// extract(config, root=None, *, cache_dir=None, skip_unreadable=False, progress=True) -> dict:
/// the features of a config's data set through its backbone, from (or into) the same cache
/// as `curio eval`; the dict of `load_features`. Ctrl-C stops after the chunk under way (the
/// written chunks are kept: the next call resumes).
#[pyfunction]
#[pyo3(signature = (config, root=None, *, cache_dir=None, skip_unreadable=false, progress=true))]
pub fn extract<'py>(
    py: Python<'py>,
    config: &Bound<'py, PyAny>,
    root: Option<&Bound<'py, PyAny>>,
    cache_dir: Option<PathBuf>,
    skip_unreadable: bool,
    progress: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let cfg = parse_config(config, root)?;
    let (cache, registry) = (cache(cache_dir), registry());
    let stop = Arc::new(AtomicBool::new(false));
    let opts = curio_eval::PrepareOptions {
        progress,
        skip_unreadable,
        features: None,
        stop: Some(stop.clone()),
    };
    let (file, interrupt) = interruptible(py, &stop, || {
        curio_eval::features_file(&cfg, &cache, &registry, &opts)
    });
    if let Some(e) = interrupt {
        return Err(e);
    }
    let (file, path) = file.map_err(py_err)?;
    feature_dict(py, file, &path)
}

/// [`code_digest.py`](py/code_digest.py) on `obj`.
fn code_digest(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<Option<String>> {
    let code = std::ffi::CString::new(include_str!("py/code_digest.py")).expect("no NUL");
    let module = PyModule::from_code(py, &code, c"code_digest.py", c"_curio_code_digest")?;
    module.getattr("code_digest")?.call1((obj,))?.extract()
}

/// evaluate(config, *, out, root=None, features=None, strategies=None, cache_dir=None,
/// skip_unreadable=False, progress=True) -> dict: the evaluation `curio eval` runs (the same run
/// files, results.json, report.md and figures in `out`, resumed from finished runs), returning
/// results.json as a dict.
///
/// `features` is a feature file (one made by `curio extract` for this config, or, with
/// `[backbone] kind = "precomputed"`, a features file made elsewhere, see `save_features`), or
/// a dict of the arrays `save_features` takes (`features`, `labels`, `instance`, `classes`,
/// optionally `paths`): the same numbers give the same runs either way.
///
/// `strategies` maps names to Python objects with a `scores(learner, candidates)` method (and
/// optionally `select(learner, candidates, k, seed)`); they run after the config's strategies,
/// inside the protocol, see only the learner (read-only) and the candidates' features, and are
/// reported and compared seed by seed like any other. An exception in one stops the evaluation
/// and is raised with its traceback; finished runs stay on disk. A Python strategy's code is
/// part of its runs' fingerprints: the source of its class and of every base class, the source
/// of the modules defining them (their helper functions), and its attributes (`__dict__` and
/// `__slots__`; arrays by dtype, shape and bytes). A class whose source cannot be read is run
/// afresh every time.
#[pyfunction]
#[pyo3(signature = (config, *, out, root=None, features=None, strategies=None, cache_dir=None, skip_unreadable=false, progress=true))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate<'py>(
    py: Python<'py>,
    config: &Bound<'py, PyAny>,
    out: PathBuf,
    root: Option<&Bound<'py, PyAny>>,
    features: Option<&Bound<'py, PyAny>>,
    strategies: Option<&Bound<'py, PyDict>>,
    cache_dir: Option<PathBuf>,
    skip_unreadable: bool,
    progress: bool,
) -> PyResult<PyObject> {
    let mut cfg = parse_config(config, root)?;
    let mut registry = registry();
    let mut python = Vec::new();
    if let Some(s) = strategies {
        for (name, obj) in s.iter() {
            let name: String = name.extract().map_err(|_| {
                PyTypeError::new_err("strategies: keys must be strings (the names)")
            })?;
            let strat = PyStrategy::new(&name, &obj)?;
            let kind = format!("python:{name}");
            // The code goes into the runs' fingerprints (a component parameter), so runs of a
            // changed strategy are not reused.
            let digest = match code_digest(py, &obj)? {
                Some(d) => d,
                None => {
                    eprintln!(
                        "strategy {name:?}: the source of its class cannot be read, so its runs are computed afresh every time"
                    );
                    let nonce: [u8; 16] = rand::random();
                    nonce.iter().map(|b| format!("{b:02x}")).collect()
                }
            };
            let template = Python::with_gil(|py| strat.for_run(py))?;
            let factory_kind = kind.clone();
            registry.register_query(
                &kind,
                Box::new(move |_c: &Component| {
                    Python::with_gil(|py| template.for_run(py))
                        .map(|s| Box::new(s) as Box<dyn curio_core::QueryStrategy>)
                        .map_err(|e| curio_registry::RegistryError::Build {
                            role: "query strategy",
                            kind: factory_kind.clone(),
                            message: format!("copying the strategy for a run: {e}"),
                        })
                }),
            );
            cfg.strategies.push(StrategyConfig {
                name: Some(name),
                component: Component::kind(&kind).with("code_sha256", digest),
            });
            python.push(strat);
        }
    }
    cfg.check_names()
        .map_err(|m| pyo3::exceptions::PyValueError::new_err(format!("strategies: {m}")))?;
    // A dict of arrays is checked and grouped here; a path is read by `prepare_with`.
    let (features, arrays) = match features {
        None => (None, None),
        Some(d) if d.is_instance_of::<PyDict>() => {
            if !cfg.precomputed() {
                return Err(pyo3::exceptions::PyValueError::new_err(format!(
                    "features: a dict of arrays needs a config whose [backbone] is kind = \"precomputed\" (this one's is `{}`)",
                    cfg.backbone.kind
                )));
            }
            (None, Some(crate::features::file_of_dict(d.downcast()?)?))
        }
        Some(p) => {
            let p: PathBuf = p.extract().map_err(|_| {
                PyTypeError::new_err("features: expected a file path or a dict of arrays")
            })?;
            crate::exists_or_not_found(&p, "feature file")?;
            (Some(p), None)
        }
    };
    let cache = cache(cache_dir);
    let stop = Arc::new(AtomicBool::new(false));
    let prepare = curio_eval::PrepareOptions {
        progress,
        skip_unreadable,
        features,
        stop: Some(stop.clone()),
    };
    let (outcome, interrupt) =
        interruptible(py, &stop, || -> Result<curio_eval::Results, EvalError> {
            // Interrupted during the extraction, `evaluate` starts no run and says so.
            let prep = match &arrays {
                Some(file) => {
                    cfg.check_components(&registry)?;
                    curio_eval::Prepared::from_features(file, Some("<features dict>".into()))
                }
                None => curio_eval::prepare_with(&cfg, &cache, &registry, &prepare)?,
            };
            let opts = curio_eval::EvalOptions {
                verbose: progress,
                stop: Some(stop.clone()),
                ..Default::default()
            };
            curio_eval::evaluate(&cfg, &prep, &out, &registry, &opts)
        });
    for s in &python {
        if let Some(e) = s.take_failure() {
            return Err(e);
        }
    }
    if let Some(e) = interrupt {
        if let Err(err) = &outcome {
            eprintln!("{err}");
        }
        return Err(e);
    }
    outcome.map_err(py_err)?;
    let text = std::fs::read_to_string(out.join("results.json")).map_err(|e| {
        PyRuntimeError::new_err(format!("{}: {e}", out.join("results.json").display()))
    })?;
    Ok(py.import("json")?.call_method1("loads", (text,))?.unbind())
}
