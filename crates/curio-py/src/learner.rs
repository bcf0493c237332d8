//! `curio.Learner`: a CBCL-PR learner taught from NumPy features, saved in `curio ask`'s state
//! format; also the read-only view of the evaluation's learner that Python strategies are given.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use curio_core::LearnerView;
use curio_registry::{LearnerConfig, LearnerState, RoundDraws};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::{config_text, matrix, py_err, registry};

/// A learner Python owns.
struct OwnedLearner {
    learner: curio_learner::Learner,
    config: LearnerConfig,
    names: Vec<String>,
    seed: u64,
    round: u64,
    extra: serde_json::Map<String, serde_json::Value>,
    /// This round's pseudo-exemplars drawn ahead (`draw_ahead`).
    ahead: RoundDraws,
}

/// Whether a lent learner may still be read, and how many readers it has now.
#[derive(Default)]
struct Loan {
    alive: AtomicBool,
    readers: AtomicUsize,
}

impl Loan {
    /// Wait (without the GIL, so readers can finish) until no reader is left, having refused
    /// new ones.
    fn end(&self, py: Python<'_>) {
        self.alive.store(false, Ordering::SeqCst);
        while self.readers.load(Ordering::SeqCst) > 0 {
            py.allow_threads(std::thread::yield_now);
        }
    }
}

/// The evaluation's learner, lent to a Python strategy for one call.
pub(crate) struct LentLearner {
    view: *const (dyn LearnerView + 'static),
    loan: Arc<Loan>,
}

// SAFETY: `view` is dereferenced only through a `Reading`, taken while the loan is alive; the
// lender ends the loan and waits for every `Reading` to drop before the borrowed learner can
// change or be dropped (see `Learner::lend`). What the evaluation lends is a
// `curio_learner::Learner`, whose components are all Send + Sync.
unsafe impl Send for LentLearner {}
unsafe impl Sync for LentLearner {}

/// The learner as strategies see it, readable for as long as this lives (from any thread,
/// with or without the GIL: a loan cannot end while a `Reading` of it exists).
pub(crate) struct Reading<'a> {
    view: &'a (dyn LearnerView + 'static),
    loan: Option<&'a Loan>,
}

// SAFETY: the views read here are `curio_learner::Learner`s, which are Sync; a lent one stays
// valid while the `Reading` lives (see `LentLearner`).
unsafe impl Send for Reading<'_> {}

impl std::ops::Deref for Reading<'_> {
    type Target = dyn LearnerView + 'static;
    fn deref(&self) -> &Self::Target {
        self.view
    }
}

impl Drop for Reading<'_> {
    fn drop(&mut self) {
        if let Some(l) = self.loan {
            l.readers.fetch_sub(1, Ordering::SeqCst);
        }
    }
}

/// What a Python `Learner` holds: a learner of its own, or the evaluation's, lent for one call.
enum Holding {
    Owned(Box<OwnedLearner>),
    Lent(LentLearner),
}

/// A continual learner (CBCL-PR): Agg-Var clusters per class, pseudo-rehearsal from their
/// statistics, and a linear head rebuilt at every increment.
///
/// `Learner(config=None, *, seed=0, features=None)`: `config` is a config file path, TOML text
/// or a dict; its `[learner]` section is used (or the whole of it, when it is a learner section
/// itself); none gives the default learner (Agg-Var D = 17.5, Gaussian rehearsal, linear head).
/// A config with `[calibrate]` has its threshold D calibrated on `features` (the dict of
/// `curio.extract(config)` or `load_features`, or a feature file path) exactly as `curio ask`
/// calibrates it, so both make the same learner; without `features` it warns (UserWarning) and
/// uses the threshold the config writes. `seed` seeds the learning draws: the n-th call of
/// `learn` uses the stream `curio ask` uses for its n-th answer, so equal seeds and answers
/// give equal learners.
#[pyclass(module = "curio")]
pub struct Learner {
    inner: Holding,
}

impl Learner {
    /// Lend `view` to Python for the duration of `f`; afterwards the Python object refuses use.
    pub(crate) fn lend<R>(
        py: Python<'_>,
        view: &dyn LearnerView,
        f: impl FnOnce(Bound<'_, Learner>) -> PyResult<R>,
    ) -> PyResult<R> {
        let loan = Arc::new(Loan {
            alive: AtomicBool::new(true),
            readers: AtomicUsize::new(0),
        });
        // SAFETY: only the lifetime is erased; the loan ends, with no reader left, before `view`
        // goes out of use.
        let view: *const (dyn LearnerView + 'static) = unsafe { std::mem::transmute(view) };
        let obj = Bound::new(
            py,
            Learner {
                inner: Holding::Lent(LentLearner {
                    view,
                    loan: loan.clone(),
                }),
            },
        );
        let out = obj.and_then(f);
        loan.end(py);
        out
    }

    /// The learner as strategies see it; a lent learner whose call has returned raises.
    pub(crate) fn view(&self) -> PyResult<Reading<'_>> {
        match &self.inner {
            Holding::Owned(o) => Ok(Reading {
                view: &o.learner,
                loan: None,
            }),
            Holding::Lent(l) => {
                // Counted first, then checked: `Loan::end` clears `alive` first, then waits for
                // the count, so either this sees the loan ended or the lender sees this reader.
                l.loan.readers.fetch_add(1, Ordering::SeqCst);
                let reading = Reading {
                    // SAFETY: the loan is alive (checked below before use) and cannot end while
                    // `reading` counts as a reader.
                    view: unsafe { &*l.view },
                    loan: Some(&l.loan),
                };
                if !l.loan.alive.load(Ordering::SeqCst) {
                    return Err(PyRuntimeError::new_err(
                        "this learner was lent to a strategy for one call, which has returned: it can no longer be read (keep what you need from it during the call)",
                    ));
                }
                Ok(reading)
            }
        }
    }

    fn owned(&mut self, what: &str) -> PyResult<&mut OwnedLearner> {
        match &mut self.inner {
            Holding::Owned(o) => Ok(o),
            Holding::Lent(_) => Err(PyRuntimeError::new_err(format!(
                "{what}: this is the evaluation's learner, lent to a strategy read-only"
            ))),
        }
    }

    /// Class names in column order of `predict_proba`. A lent learner's classes are numbered
    /// in the order it learned them ("0", "1", …), not by the data set's labels, whose gaps
    /// would tell a strategy that unseen classes remain.
    fn column_names(&self) -> PyResult<Vec<String>> {
        let view = self.view()?;
        let classes = &view.memory().classes;
        Ok(match &self.inner {
            Holding::Owned(o) => classes
                .iter()
                .map(|c| {
                    o.names
                        .get(c.label)
                        .cloned()
                        .unwrap_or_else(|| c.label.to_string())
                })
                .collect(),
            Holding::Lent(_) => (0..classes.len()).map(|i| i.to_string()).collect(),
        })
    }

    /// The column of the highest probability, per row of `x`.
    fn best_columns(&self, py: Python<'_>, x: &Bound<'_, PyAny>) -> PyResult<Vec<usize>> {
        let p = self.predict_proba(py, x)?;
        Ok(curio_core::argmax_rows(p.readonly().as_array()))
    }

    fn rows(&self, x: &Bound<'_, PyAny>) -> PyResult<ndarray::Array2<f32>> {
        let dim = self.view()?.memory().dim;
        matrix(x, "x", (dim > 0).then_some(dim))
    }
}

/// A class name as `learn` takes it: a str, or an int (its decimal digits).
fn class_name(label: &Bound<'_, PyAny>, what: &str) -> PyResult<String> {
    if let Ok(s) = label.extract::<String>() {
        Ok(s)
    } else if let Ok(i) = label.extract::<i64>() {
        Ok(i.to_string())
    } else {
        Err(PyTypeError::new_err(format!(
            "{what}: expected a class name (str) or an int, got {}",
            label.get_type().name()?
        )))
    }
}

/// The `[learner]` section of a config (or the config itself when it is one), with its
/// Agg-Var threshold calibrated on `features` when the config has a `[calibrate]` section, as
/// `curio ask` and `curio eval` calibrate it; without features such a config is warned of.
fn learner_config(
    py: Python<'_>,
    config: Option<&Bound<'_, PyAny>>,
    features: Option<&Bound<'_, PyAny>>,
) -> PyResult<LearnerConfig> {
    let Some(config) = config else {
        if features.is_some() {
            return Err(PyValueError::new_err(
                "features: they calibrate a config's [calibrate] section, and no config was given",
            ));
        }
        return Ok(LearnerConfig::default());
    };
    let (text, origin) = config_text(config)?;
    let mut table: toml::Table = toml::from_str(&text)
        .map_err(|e| PyValueError::new_err(format!("{}: {e}", origin.display())))?;
    if table.contains_key("calibrate") {
        let mut cfg = curio_eval::EvalConfig::parse(&text, &origin).map_err(py_err)?;
        let Some(features) = features else {
            let threshold = cfg
                .learner
                .clusterer
                .params
                .get("threshold")
                .map(|t| t.to_string());
            let warning = format!(
                "{}: [calibrate] is not applied: this learner uses the threshold the config writes ({}), while `curio ask` and `curio eval` calibrate D on the data set's features; pass features=curio.extract(config) to calibrate as they do",
                origin.display(),
                threshold.map_or("the clusterer's default".into(), |t| format!("D = {t}"))
            );
            let category = py.get_type::<pyo3::exceptions::PyUserWarning>();
            PyErr::warn(
                py,
                &category,
                &std::ffi::CString::new(warning).expect("no NUL"),
                1,
            )?;
            return Ok(cfg.learner);
        };
        let file = match features.downcast::<PyDict>() {
            Ok(d) => crate::features::file_of_dict(d)?,
            Err(_) => {
                let path: PathBuf = features.extract().map_err(|_| {
                    PyTypeError::new_err(
                        "features: expected a dict of arrays or a feature file path",
                    )
                })?;
                crate::exists_or_not_found(&path, "feature file")?;
                py.allow_threads(|| curio_features::load(&path))
                    .map_err(py_err)?
            }
        };
        let prep = curio_eval::Prepared::from_features(&file, None);
        curio_eval::calibrate(&mut cfg, &prep).map_err(py_err)?;
        return Ok(cfg.learner);
    }
    if features.is_some() {
        return Err(PyValueError::new_err(format!(
            "features: {} has no [calibrate] section, so there is nothing to calibrate on them",
            origin.display()
        )));
    }
    let section = match table.remove("learner") {
        Some(toml::Value::Table(t)) => t,
        Some(_) => {
            return Err(PyValueError::new_err(format!(
                "{}: `learner` must be a table",
                origin.display()
            )))
        }
        None => table,
    };
    toml::Value::Table(section)
        .try_into()
        .map_err(|e: toml::de::Error| {
            PyValueError::new_err(format!("{}: [learner]: {}", origin.display(), e.message()))
        })
}

#[pymethods]
impl Learner {
    #[new]
    #[pyo3(signature = (config=None, *, seed=0, features=None))]
    fn new(
        py: Python<'_>,
        config: Option<&Bound<'_, PyAny>>,
        seed: u64,
        features: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let config = learner_config(py, config, features)?;
        let learner = registry()
            .learner(&config)
            .map_err(|e| PyValueError::new_err(format!("[learner]: {e}")))?;
        Ok(Self {
            inner: Holding::Owned(Box::new(OwnedLearner {
                learner,
                config,
                names: Vec::new(),
                seed,
                round: 0,
                extra: Default::default(),
                ahead: RoundDraws::default(),
            })),
        })
    }

    /// learn(x, label): learn one instance, `x` a (views, dim) float32 array of its images'
    /// features, `label` a class name (str) or an int (the class named by its decimal digits).
    /// A new name is a new class. float64, integer and strided arrays are converted to a float32
    /// copy; NaN, infinity or a width other than the learner's raise ValueError. The GIL is
    /// released while learning.
    fn learn(
        &mut self,
        py: Python<'_>,
        x: &Bound<'_, PyAny>,
        label: &Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let rows = self.rows(x)?;
        let name = class_name(label, "label")?;
        let o = self.owned("learn")?;
        let (index, new) = match o.names.iter().position(|n| *n == name) {
            Some(i) => (i, false),
            None => (o.names.len(), true),
        };
        let (learner, ahead, seed, round) = (&mut o.learner, &mut o.ahead, o.seed, o.round);
        py.allow_threads(|| ahead.learn(learner, seed, round, rows.view(), index))
            .map_err(py_err)?;
        if new {
            o.names.push(name);
        }
        o.round += 1;
        Ok(())
    }

    /// draw_ahead(rows): draw now the pseudo-exemplars that the next `learn` needs, e.g. on a
    /// thread while a person considers the question (the GIL is released). They depend only on
    /// what is learned and on the seed, so the next `learn` only clusters and trains, and the
    /// learner is the same, bit for bit, as without it. `rows` is how many feature rows the next
    /// instance is expected to bring (room is kept for them).
    fn draw_ahead(&mut self, py: Python<'_>, rows: usize) -> PyResult<()> {
        /// Room kept for the next instance: at most this many values (16 GiB of float32).
        const MAX_VALUES: u128 = 1 << 32;
        let o = self.owned("draw_ahead")?;
        let dim = o.learner.memory().dim.max(1) as u128;
        if rows as u128 * dim > MAX_VALUES {
            return Err(PyValueError::new_err(format!(
                "draw_ahead(rows={rows}): room for {rows} rows of {dim} values is more than {MAX_VALUES} values; give the number of feature rows the next instance brings"
            )));
        }
        let (learner, ahead, seed, round) = (&mut o.learner, &mut o.ahead, o.seed, o.round);
        py.allow_threads(|| ahead.draw(learner, seed, round, rows));
        Ok(())
    }

    /// predict_proba(x) -> (rows, classes) float32 array: the head's class probabilities, columns
    /// in the order of `classes`.
    fn predict_proba<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let rows = self.rows(x)?;
        let view = self.view()?;
        if view.memory().classes.is_empty() {
            return Err(PyValueError::new_err(
                "predict_proba: nothing has been learned yet",
            ));
        }
        let p = py
            .allow_threads(move || view.predict_proba(rows.view()))
            .map_err(py_err)?;
        Ok(p.into_pyarray(py))
    }

    /// predict(x) -> (rows,) array of str: the most probable class of each row, by name (as
    /// scikit-learn's `predict` returns labels); `predict_columns` gives the columns.
    fn predict<'py>(&self, py: Python<'py>, x: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let names = self.column_names()?;
        let best = self.best_columns(py, x)?;
        let named: Vec<&str> = best.iter().map(|&i| names[i].as_str()).collect();
        py.import("numpy")?.call_method1("array", (named, "U"))
    }

    /// predict_columns(x) -> (rows,) int64 array: for each row the column of `classes` (and of
    /// `predict_proba`) with the highest probability.
    fn predict_columns<'py>(
        &self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let best: Vec<i64> = self
            .best_columns(py, x)?
            .into_iter()
            .map(|i| i as i64)
            .collect();
        Ok(best.into_pyarray(py))
    }

    /// score(x, y) -> float: the share of rows whose predicted class is `y`'s (class names, or
    /// ints naming classes by their decimal digits, as `learn` takes them), scikit-learn's
    /// `score`. A label the learner does not know counts as wrong.
    fn score(&self, py: Python<'_>, x: &Bound<'_, PyAny>, y: &Bound<'_, PyAny>) -> PyResult<f64> {
        let truth: Vec<String> = y
            .try_iter()
            .map_err(|_| PyTypeError::new_err("y: expected a sequence of class names or ints"))?
            .map(|v| class_name(&v?, "y"))
            .collect::<PyResult<_>>()?;
        let names = self.column_names()?;
        let best = self.best_columns(py, x)?;
        if truth.len() != best.len() {
            return Err(PyValueError::new_err(format!(
                "y: {} labels for {} rows of x",
                truth.len(),
                best.len()
            )));
        }
        if best.is_empty() {
            return Err(PyValueError::new_err("score: x has no rows"));
        }
        let right = best
            .iter()
            .zip(&truth)
            .filter(|(&i, t)| names[i] == **t)
            .count();
        Ok(right as f64 / best.len() as f64)
    }

    /// The class names, in column order of `predict_proba` (the evaluation's learner, lent to
    /// a strategy, numbers its classes in the order it learned them: "0", "1", …).
    #[getter]
    fn classes(&self) -> PyResult<Vec<String>> {
        self.column_names()
    }

    /// The feature width (0 before anything is learned).
    #[getter]
    fn dim(&self) -> PyResult<usize> {
        Ok(self.view()?.memory().dim)
    }

    /// Instances learned so far.
    #[getter]
    fn increments(&self) -> PyResult<usize> {
        match &self.inner {
            Holding::Owned(o) => Ok(o.learner.increments()),
            Holding::Lent(_) => Err(PyRuntimeError::new_err(
                "increments: not known for a lent learner",
            )),
        }
    }

    /// The clustering threshold D in force, if any.
    #[getter]
    fn threshold(&self) -> PyResult<Option<f64>> {
        Ok(self.view()?.threshold())
    }

    /// memory() -> dict of NumPy arrays, one row per cluster: `means` (clusters, dim) float64,
    /// `variances` (clusters, dim) float64 (unbiased; 0 for one-point clusters), `counts`
    /// (clusters,) int64 and `classes` (clusters,) int64, the column (index into `classes`) of
    /// each cluster's class.
    fn memory<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let view = self.view()?;
        let mem = view.memory();
        let dim = mem.dim;
        let (mut means, mut vars, mut counts, mut classes) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (ci, c) in mem.classes.iter().enumerate() {
            for k in &c.clusters {
                means.extend_from_slice(&k.mean);
                vars.extend(k.variance().unwrap_or_else(|| vec![0.0; dim]));
                counts.push(k.count as i64);
                classes.push(ci as i64);
            }
        }
        let n = counts.len();
        let shape = |v: Vec<f64>| {
            ndarray::Array2::from_shape_vec((n, dim), v)
                .map_err(|e| PyRuntimeError::new_err(e.to_string()))
        };
        let d = PyDict::new(py);
        d.set_item("means", shape(means)?.into_pyarray(py))?;
        d.set_item("variances", shape(vars)?.into_pyarray(py))?;
        d.set_item("counts", counts.into_pyarray(py))?;
        d.set_item("classes", classes.into_pyarray(py))?;
        Ok(d)
    }

    /// save(path): write the learner atomically as a state file, the format of `curio ask
    /// --state` (which can continue from it, and vice versa).
    fn save(&mut self, path: PathBuf) -> PyResult<()> {
        let o = self.owned("save")?;
        let mut state = LearnerState::capture(&o.learner, &o.config, o.names.clone());
        state.extra = o.extra.clone();
        state.extra.insert("seed".into(), o.seed.into());
        state.extra.insert("round".into(), o.round.into());
        state.extra.insert(
            "config_learner".into(),
            serde_json::to_value(&o.config).map_err(|e| PyRuntimeError::new_err(e.to_string()))?,
        );
        state.save(&path).map(drop).map_err(py_err)
    }

    /// Learner.load(path) -> Learner: a learner from a state file written by `save` or by
    /// `curio ask`; it predicts exactly as the saved one did.
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        crate::exists_or_not_found(&path, "state file")?;
        let state = LearnerState::load(&path).map_err(py_err)?;
        let learner = state.restore(&registry(), &path).map_err(py_err)?;
        let get = |k: &str| state.extra.get(k).and_then(|v| v.as_u64());
        Ok(Self {
            inner: Holding::Owned(Box::new(OwnedLearner {
                seed: get("seed").unwrap_or(0),
                round: get("round").unwrap_or(state.increments as u64),
                names: state.class_names.clone(),
                config: state.learner.clone(),
                extra: state.extra.clone(),
                ahead: RoundDraws::default(),
                learner,
            })),
        })
    }

    fn __repr__(&self) -> String {
        match &self.inner {
            Holding::Owned(o) => format!(
                "Learner({}, {} classes, {} increments)",
                o.learner.describe(),
                o.names.len(),
                o.learner.increments()
            ),
            Holding::Lent(_) => "Learner(lent by the evaluation)".into(),
        }
    }
}
