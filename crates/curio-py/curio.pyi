"""Curio: curiosity-driven continual learning of objects (CBCL-PR), from Python."""

import os
from typing import Any, Dict, List, Mapping, Optional, Protocol, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

Config = Union[str, "os.PathLike[str]", Mapping[str, Any]]
"""A config file path, TOML text, or a dict of the same tables."""

ArrayLike = npt.ArrayLike

class Learner:
    """A continual learner (CBCL-PR): Agg-Var clusters per class, pseudo-rehearsal from their
    statistics, a linear head rebuilt at every increment. Its `[learner]` section comes from
    `config` (the default learner when None); `seed` seeds the learning draws as `curio ask`
    does. A config with `[calibrate]` has D calibrated on `features` (a dict from `extract` or
    `load_features`, or a feature file path) as `curio ask` does; without them it warns."""

    def __init__(self, config: Optional[Config] = None, *, seed: int = 0,
                 features: Union[None, Dict[str, Any], str, os.PathLike] = None) -> None: ...
    def learn(self, x: ArrayLike, label: Union[str, int]) -> None:
        """Learn one instance: `x` is (views, dim); a new label is a new class. float64,
        integer and strided arrays are converted to a float32 copy; NaN, infinity or a wrong
        width raise ValueError."""
    def draw_ahead(self, rows: int) -> None:
        """Draw the next `learn`'s pseudo-exemplars now (e.g. on a thread while a person
        answers; the GIL is released); the learner ends the same, bit for bit. `rows`: the
        feature rows the next instance is expected to bring."""
    def predict_proba(self, x: ArrayLike) -> npt.NDArray[np.float32]:
        """(rows, classes) probabilities, columns in the order of `classes`."""
    def predict(self, x: ArrayLike) -> npt.NDArray[np.str_]:
        """For each row, the name of the most probable class (scikit-learn's `predict`)."""
    def predict_columns(self, x: ArrayLike) -> npt.NDArray[np.int64]:
        """For each row, the column of `classes` with the highest probability."""
    def score(self, x: ArrayLike, y: Sequence[Union[str, int]]) -> float:
        """The share of rows predicted as `y` says (scikit-learn's `score`)."""
    @property
    def classes(self) -> List[str]:
        """Class names in column order."""
    @property
    def dim(self) -> int:
        """Feature width (0 before anything is learned)."""
    @property
    def increments(self) -> int:
        """Instances learned so far."""
    @property
    def threshold(self) -> Optional[float]:
        """The clustering threshold D in force."""
    def memory(self) -> Dict[str, npt.NDArray[Any]]:
        """`means`, `variances` (clusters, dim) float64; `counts`, `classes` (clusters,) int64."""
    def save(self, path: Union[str, "os.PathLike[str]"]) -> None:
        """Write the state file `curio ask --state` reads (atomically)."""
    @staticmethod
    def load(path: Union[str, "os.PathLike[str]"]) -> "Learner":
        """A learner from a state file of `save` or `curio ask`."""

class Strategy:
    """A registered query strategy (see `strategy`)."""

    @property
    def name(self) -> str: ...
    def scores(self, learner: Learner, candidates: List[ArrayLike]) -> Optional[List[float]]:
        """One score per candidate (higher is asked first), or None: no information."""
    def select(self, learner: Learner, candidates: List[ArrayLike], k: int, seed: int) -> List[int]:
        """The positions of the k chosen candidates, best first."""
    def __deepcopy__(self, memo: Any) -> "Strategy":
        """The same kind and parameters, built afresh."""

class PythonStrategy(Protocol):
    """What `evaluate(strategies=...)` accepts: `scores`, and optionally `select`."""

    def scores(self, learner: Learner, candidates: List[npt.NDArray[np.float32]]) -> Optional[Sequence[float]]: ...

def strategy(kind: str, **params: Any) -> Strategy:
    """The registered query strategy `kind` with its parameters (ValueError names a bad one)."""

def kinds() -> Dict[str, List[str]]:
    """Every registered kind, by role; under "diagnostics", the query kinds that read the
    candidates' true labels (bounds to compare with, never strategies to ask a person by)."""

def extract(
    config: Config,
    root: Optional[Union[str, "os.PathLike[str]"]] = None,
    *,
    cache_dir: Optional[Union[str, "os.PathLike[str]"]] = None,
    skip_unreadable: bool = False,
    progress: bool = True,
) -> Dict[str, Any]:
    """A data set's features through the config's backbone, via `curio eval`'s cache:
    `features`, `labels`, `instance` (-1: test image), `train`, `test`, `classes`,
    `instances`, `sources`, `backbone`, `path`."""

def load_features(path: Union[str, "os.PathLike[str]"]) -> Dict[str, Any]:
    """The arrays of a `curio extract` feature file (the dict of `extract`)."""

def evaluate(
    config: Config,
    *,
    out: Union[str, "os.PathLike[str]"],
    root: Optional[Union[str, "os.PathLike[str]"]] = None,
    features: Optional[Union[str, "os.PathLike[str]", Dict[str, Any]]] = None,
    strategies: Optional[Mapping[str, PythonStrategy]] = None,
    cache_dir: Optional[Union[str, "os.PathLike[str]"]] = None,
    skip_unreadable: bool = False,
    progress: bool = True,
) -> Dict[str, Any]:
    """`curio eval` from Python, with Python strategies in the protocol; returns results.json."""

def save_features(
    path: Union[str, "os.PathLike[str]"],
    *,
    features: Any,
    labels: Any,
    instance: Any,
    classes: Sequence[str],
    paths: Optional[Sequence[str]] = None,
) -> None:
    """Write features computed by your own code as a Curio features file (safetensors)."""
