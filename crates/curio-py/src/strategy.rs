//! `curio.strategy(...)`: any registered query strategy from Python; and [`PyStrategy`], a
//! Python object with a `scores` method (and optionally `select`) run as a query strategy.

use std::sync::{Arc, Mutex};

use curio_core::{select_by_scores, Candidate, CurioError, LearnerView, QueryStrategy, Selection};
use curio_registry::Component;
use numpy::{IntoPyArray, PyArray2};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use rand::RngCore;

use crate::learner::Learner;
use crate::{config_text, matrix, py_err, registry};

/// The candidates as owned float32 matrices (all of one width).
fn candidate_rows(
    candidates: &Bound<'_, PyAny>,
    dim: usize,
) -> PyResult<Vec<ndarray::Array2<f32>>> {
    let list = candidates
        .downcast::<PyList>()
        .map_err(|_| PyTypeError::new_err("candidates: expected a list of (views, dim) arrays"))?;
    list.iter()
        .enumerate()
        .map(|(i, c)| matrix(&c, &format!("candidates[{i}]"), (dim > 0).then_some(dim)))
        .collect()
}

/// `f` with the learner as strategies see it and `candidates` as Curio's candidates (ids are
/// their positions). The candidates are converted first (which may run Python code), then the
/// learner is read, with the GIL released: a built-in strategy may use the thread pool, whose
/// workers may be waiting for the GIL to run another evaluation's Python strategy.
fn with_candidates<R: Send>(
    py: Python<'_>,
    learner: &Learner,
    candidates: &Bound<'_, PyAny>,
    f: impl FnOnce(&dyn LearnerView, &[Candidate<'_>]) -> curio_core::Result<R> + Send,
) -> PyResult<R> {
    let dim = learner.view()?.memory().dim;
    let rows = candidate_rows(candidates, dim)?;
    let view = learner.view()?;
    if view.memory().dim != dim {
        return Err(PyValueError::new_err(
            "the learner changed while the candidates were read",
        ));
    }
    py.allow_threads(move || {
        let cands: Vec<Candidate<'_>> = rows
            .iter()
            .enumerate()
            .map(|(i, r)| Candidate::new(i, r.view()))
            .collect();
        f(&*view, &cands)
    })
    .map_err(py_err)
}

/// A query strategy: `curio.strategy(kind, **params)` builds any registered kind, e.g.
/// `curio.strategy("margin")`, `curio.strategy("curiosity", probability="distance")`,
/// `curio.strategy("hybrid", inner={"kind": "margin"})`.
#[pyclass(module = "curio", frozen)]
pub struct Strategy {
    component: Component,
    inner: Box<dyn QueryStrategy>,
}

/// strategy(kind, **params) -> Strategy: the registered query strategy `kind` with its
/// parameters; an unknown kind or parameter raises ValueError naming it.
#[pyfunction]
#[pyo3(signature = (kind, **params))]
pub fn strategy(kind: &str, params: Option<&Bound<'_, PyDict>>) -> PyResult<Strategy> {
    let mut c = Component::kind(kind);
    if let Some(p) = params {
        let (text, _) = config_text(p.as_any())?;
        c.params = toml::from_str(&text).map_err(|e| PyValueError::new_err(e.to_string()))?;
    }
    let inner = registry().query(&c).map_err(py_err)?;
    Ok(Strategy {
        component: c,
        inner,
    })
}

/// kinds() -> dict: every registered kind, by role; under "diagnostics", the query kinds that
/// read the candidates' true labels (bounds to compare with, never strategies to ask by).
#[pyfunction]
pub fn kinds() -> std::collections::BTreeMap<String, Vec<String>> {
    let r = registry();
    let mut out: std::collections::BTreeMap<String, Vec<String>> = r
        .kinds()
        .into_iter()
        .map(|(r, k)| (r.to_string(), k))
        .collect();
    out.insert("diagnostics".into(), r.diagnostics());
    out
}

#[pymethods]
impl Strategy {
    /// The strategy's name, e.g. `margin`.
    #[getter]
    fn name(&self) -> &str {
        self.inner.name()
    }

    /// scores(learner, candidates) -> list of floats (higher is asked first), or None when the
    /// learner carries no information for this strategy. `candidates` is a list of float32
    /// arrays of shape (views, dim).
    fn scores(
        &self,
        learner: PyRef<'_, Learner>,
        candidates: &Bound<'_, PyAny>,
    ) -> PyResult<Option<Vec<f64>>> {
        let inner = &self.inner;
        with_candidates(learner.py(), &learner, candidates, |view, cands| {
            inner.scores(view, cands)
        })
    }

    /// select(learner, candidates, k, seed) -> list of the chosen candidates' positions, best
    /// first (at random, seeded, when the strategy has no information).
    fn select(
        &self,
        learner: PyRef<'_, Learner>,
        candidates: &Bound<'_, PyAny>,
        k: usize,
        seed: u64,
    ) -> PyResult<Vec<usize>> {
        let mut rng = curio_core::seeded_rng(seed, 3);
        let inner = &self.inner;
        with_candidates(learner.py(), &learner, candidates, move |view, cands| {
            inner.select(view, cands, k, &mut rng)
        })
        .map(|s| s.chosen)
    }

    /// A strategy of the same kind and parameters, built afresh (what each run of
    /// `curio.evaluate` gets when a Python strategy holds this one).
    fn __deepcopy__(&self, _memo: &Bound<'_, PyAny>) -> PyResult<Strategy> {
        let inner = registry().query(&self.component).map_err(py_err)?;
        Ok(Strategy {
            component: self.component.clone(),
            inner,
        })
    }

    /// The kind and its parameters, e.g. `Strategy(curiosity(probability=distance))`: what a
    /// Python strategy's fingerprint records of a strategy it holds.
    fn __repr__(&self) -> String {
        format!("Strategy({})", self.component.label())
    }
}

/// What the runs of one Python strategy share.
pub(crate) struct PyStrategyInner {
    name: String,
    /// The object the user passed; each run calls a copy of it.
    template: Py<PyAny>,
    has_select: bool,
    /// The first exception a call raised, re-raised (with its traceback) when the evaluation
    /// stops.
    pub(crate) failure: Mutex<Option<PyErr>>,
}

/// A Python object with `scores(learner, candidates)` (and optionally `select(learner,
/// candidates, k, seed)`) as a query strategy. It is shown what a label-free built-in strategy
/// is shown: the learner (read-only) and the candidates' features, no labels and no ids. Each
/// run gets its own deep copy of the object, so what it remembers stays within the run.
pub(crate) struct PyStrategy {
    shared: Arc<PyStrategyInner>,
    obj: Py<PyAny>,
}

impl std::fmt::Debug for PyStrategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PyStrategy({})", self.shared.name)
    }
}

impl PyStrategy {
    /// `obj` as strategy `name`, checked: it has a `scores` method and can be copied.
    pub(crate) fn new(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<Self> {
        let callable = |m: &str| obj.getattr(m).map(|a| a.is_callable()).unwrap_or(false);
        if !callable("scores") {
            return Err(PyTypeError::new_err(format!(
                "strategies[{name:?}]: expected an object with a scores(learner, candidates) method"
            )));
        }
        let s = Self {
            shared: Arc::new(PyStrategyInner {
                name: name.to_string(),
                has_select: callable("select"),
                template: obj.clone().unbind(),
                failure: Mutex::new(None),
            }),
            obj: obj.clone().unbind(),
        };
        s.for_run(obj.py()).map_err(|e| {
            PyTypeError::new_err(format!(
                "strategies[{name:?}]: each run is given its own copy of the strategy (copy.deepcopy), and this one cannot be copied ({e}); give its class a __deepcopy__ method"
            ))
        })?;
        Ok(s)
    }

    /// A fresh copy of the object the user passed, for one run.
    pub(crate) fn for_run(&self, py: Python<'_>) -> PyResult<Self> {
        let copy = py
            .import("copy")?
            .call_method1("deepcopy", (self.shared.template.bind(py),))?;
        Ok(Self {
            shared: self.shared.clone(),
            obj: copy.unbind(),
        })
    }

    /// The first exception a run's call raised, taken.
    pub(crate) fn take_failure(&self) -> Option<PyErr> {
        self.shared
            .failure
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
    }

    /// Call `method` with the lent learner and the candidates (copied into NumPy arrays).
    fn call<R>(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
        method: &str,
        extra: impl FnOnce(Python<'_>) -> Vec<PyObject>,
        read: impl FnOnce(&Bound<'_, PyAny>) -> PyResult<R>,
    ) -> curio_core::Result<R> {
        Python::with_gil(|py| {
            let arrays: Vec<Bound<'_, PyArray2<f32>>> = candidates
                .iter()
                .map(|c| c.features.to_owned().into_pyarray(py))
                .collect();
            let list = PyList::new(py, arrays)?;
            let rest = extra(py);
            Learner::lend(py, learner, |l| {
                let mut args: Vec<PyObject> = vec![l.into_any().unbind(), list.into_any().unbind()];
                args.extend(rest);
                let args = pyo3::types::PyTuple::new(py, args)?;
                let out = self.obj.bind(py).call_method1(method, args)?;
                read(&out)
            })
        })
        .map_err(|e: PyErr| {
            let text = e.to_string();
            let mut slot = self
                .shared
                .failure
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            slot.get_or_insert(e);
            CurioError::Other(format!("Python strategy `{}`: {text}", self.shared.name))
        })
    }
}

impl QueryStrategy for PyStrategy {
    fn name(&self) -> &str {
        &self.shared.name
    }

    fn scores(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
    ) -> curio_core::Result<Option<Vec<f64>>> {
        let n = candidates.len();
        let name = self.shared.name.clone();
        self.call(
            learner,
            candidates,
            "scores",
            |_| Vec::new(),
            |out| {
                if out.is_none() {
                    return Ok(None);
                }
                let scores: Vec<f64> = out.extract().map_err(|_| {
                    PyTypeError::new_err(format!(
                        "{name}.scores returned {}, expected a list of floats or None",
                        out.get_type()
                            .name()
                            .map(|s| s.to_string())
                            .unwrap_or_default()
                    ))
                })?;
                if scores.len() != n {
                    return Err(PyValueError::new_err(format!(
                        "{name}.scores returned {} scores for {n} candidates",
                        scores.len()
                    )));
                }
                // A NaN would silently sort last (always the same pick, no fallback counted).
                if let Some(k) = scores.iter().position(|v| v.is_nan()) {
                    return Err(PyValueError::new_err(format!(
                        "{name}.scores returned NaN for candidate {k}: return None when there is no information (a random choice, counted as a fallback)"
                    )));
                }
                Ok(Some(scores))
            },
        )
    }

    fn select(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
        k: usize,
        rng: &mut dyn RngCore,
    ) -> curio_core::Result<Selection> {
        let k = k.min(candidates.len());
        if !self.shared.has_select {
            let scores = self.scores(learner, candidates)?;
            return Ok(select_by_scores(scores, candidates.len(), k, rng));
        }
        let seed = rng.next_u64();
        let (n, name) = (candidates.len(), self.shared.name.clone());
        let chosen = self.call(
            learner,
            candidates,
            "select",
            |py| vec![k.into_pyobject(py).unwrap().into_any().unbind(), seed.into_pyobject(py).unwrap().into_any().unbind()],
            |out| {
                let chosen: Vec<usize> = out.extract().map_err(|_| {
                    PyTypeError::new_err(format!("{name}.select must return a list of candidate positions"))
                })?;
                let mut seen = std::collections::BTreeSet::new();
                if chosen.len() != k || chosen.iter().any(|&i| i >= n || !seen.insert(i)) {
                    return Err(PyValueError::new_err(format!(
                        "{name}.select returned {chosen:?}: expected {k} distinct positions below {n}"
                    )));
                }
                Ok(chosen)
            },
        )?;
        Ok(Selection {
            chosen,
            ..Default::default()
        })
    }
}
