"""The Python package on real data (ETH-80, MobileNetV2 features at 64 x 64), run by
crates/curio-cli/tests/python.rs, which sets CURIO_ETH80 (the data), CURIO_CACHE (a cache with
the weights) and CURIO_BIN (the `curio` binary)."""

import json
import os
import subprocess

import numpy as np
import pytest

import curio

ETH80 = os.environ["CURIO_ETH80"]
CACHE = os.environ["CURIO_CACHE"]
CURIO = os.environ["CURIO_BIN"]

CONFIG = f"""
name = "python-test"
[dataset]
kind = "eth80"
root = "{ETH80}"
split = {{ test_every = 4, instances_per_object = 3 }}
[backbone]
kind = "mobilenet-v2"
input_size = 64
resize_shorter = 64
[learner]
clusterer = {{ kind = "agg-var", threshold = 10.0 }}
rehearsal = {{ kind = "gaussian" }}
classifier = {{ kind = "linear" }}
[protocol]
candidates = 5
ask = 1
increments = 8
seeds = [0, 1]
[[strategies]]
kind = "margin"
"""


class PythonMargin:
    """Margin, asked through the public API."""

    def __init__(self):
        self.margin = curio.strategy("margin")

    def scores(self, learner, candidates):
        return self.margin.scores(learner, candidates)


class ReversedMargin:
    """Margin's scores negated: other code under the same strategy name."""

    def __init__(self):
        self.margin = curio.strategy("margin")

    def scores(self, learner, candidates):
        s = self.margin.scores(learner, candidates)
        return None if s is None else [-x for x in s]


def records(results, strategy):
    return [
        (r["seed"], r["increments"])
        for r in results["runs"]
        if r["strategy"] == strategy
    ]


def test_a_python_margin_equals_the_builtin_and_evaluate_equals_curio_eval(tmp_path):
    config = tmp_path / "eval.toml"
    config.write_text(CONFIG)
    res = curio.evaluate(
        str(config),
        out=tmp_path / "py",
        cache_dir=CACHE,
        strategies={"py-margin": PythonMargin()},
        progress=False,
    )
    built_in, ours = records(res, "margin"), records(res, "py-margin")
    assert len(built_in) == 2
    assert built_in == ours  # every increment of every run, bit for bit
    assert "py-margin" in (tmp_path / "py" / "report.md").read_text()
    subprocess.run(
        [CURIO, "--cache-dir", CACHE, "eval", "--config", str(config), "--out", str(tmp_path / "cli")],
        check=True,
        capture_output=True,
    )
    cli = json.loads((tmp_path / "cli" / "results.json").read_text())
    assert records(cli, "margin") == built_in
    assert [s["aia_mean"] for s in cli["summaries"]] == [s["aia_mean"] for s in res["summaries"][:1]]


def test_features_from_extract_and_from_a_curio_extract_file_agree(tmp_path):
    config = tmp_path / "eval.toml"
    config.write_text(CONFIG)
    f = curio.extract(str(config), cache_dir=CACHE, progress=False)
    assert f["features"].dtype == np.float32 and f["features"].shape[0] == len(f["labels"])
    assert f["train"].sum() > 0 and f["test"].sum() > 0
    out = tmp_path / "eth80.safetensors"
    subprocess.run(
        [CURIO, "--cache-dir", CACHE, "extract", "--config", str(config), "--out", str(out)],
        check=True,
        capture_output=True,
    )
    g = curio.load_features(out)
    assert np.array_equal(f["features"], g["features"])
    assert np.array_equal(f["instance"], g["instance"]) and f["classes"] == g["classes"]


PRECOMPUTED = """
name = "python-precomputed"
[backbone]
kind = "precomputed"
[learner]
clusterer = { kind = "agg-var", threshold = 10.0 }
rehearsal = { kind = "gaussian" }
classifier = { kind = "linear" }
[protocol]
candidates = 5
ask = 1
increments = 8
seeds = [0, 1]
[[strategies]]
kind = "margin"
[[strategies]]
kind = "curiosity"
"""


def runs_without_timings(results):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in results["runs"]]


def test_features_made_in_numpy_evaluate_alike_from_a_dict_a_saved_file_and_the_command_line(tmp_path):
    config = tmp_path / "eval.toml"
    config.write_text(CONFIG)
    f = curio.extract(str(config), cache_dir=CACHE, progress=False)
    # "Your own model": the MobileNetV2 rows through a fixed random projection, in float64, and
    # instance ids that are not 0..n (every id times 10, plus 5).
    rng = np.random.default_rng(0)
    feats = f["features"].astype(np.float64) @ rng.standard_normal((1280, 64)) / 30.0
    ids = np.where(f["instance"] >= 0, f["instance"] * 10 + 5, -1)
    arrays = dict(features=feats, labels=f["labels"].astype(np.int32), instance=ids,
                  classes=f["classes"], paths=f["sources"])
    saved = tmp_path / "mine.safetensors"
    curio.save_features(saved, **arrays)
    (tmp_path / "pre.toml").write_text(PRECOMPUTED)
    from_dict = curio.evaluate(str(tmp_path / "pre.toml"), out=tmp_path / "dict", features=arrays, progress=False)
    from_file = curio.evaluate(str(tmp_path / "pre.toml"), out=tmp_path / "file", features=saved, progress=False)
    assert len(from_dict["runs"]) == 4
    # Every increment of every run, bit for bit, and the runs' fingerprints.
    assert runs_without_timings(from_dict) == runs_without_timings(from_file)
    # The same arrays written by NumPy alone (.npz, classes and paths as string arrays).
    npz = tmp_path / "mine.npz"
    np.savez(npz, features=feats.astype(np.float32), labels=arrays["labels"], instance=ids,
             classes=np.array(f["classes"]), paths=np.array(f["sources"]))
    from_npz = curio.evaluate(str(tmp_path / "pre.toml"), out=tmp_path / "npz", features=npz, progress=False)
    assert runs_without_timings(from_npz) == runs_without_timings(from_file)
    subprocess.run(
        [CURIO, "eval", "--config", str(tmp_path / "pre.toml"), "--features", str(saved),
         "--out", str(tmp_path / "cli")],
        check=True, capture_output=True,
    )
    cli = json.loads((tmp_path / "cli" / "results.json").read_text())
    assert runs_without_timings(cli) == runs_without_timings(from_file)
    # Other numbers are other runs: the content, not the file name, decides.
    arrays2 = dict(arrays, features=feats * 1.5)
    other = curio.evaluate(str(tmp_path / "pre.toml"), out=tmp_path / "dict", features=arrays2, progress=False)
    assert runs_without_timings(other) != runs_without_timings(from_dict)
    # Arrays that disagree are a ValueError naming the array, and nothing is written.
    bad = tmp_path / "bad.safetensors"
    with pytest.raises(ValueError, match="`labels` has"):
        curio.save_features(bad, **dict(arrays, labels=arrays["labels"][:-1]))
    with pytest.raises(ValueError, match="label 8 .* has no class name"):
        curio.save_features(bad, **dict(arrays, labels=np.full_like(arrays["labels"], 8)))
    with pytest.raises(ValueError, match="instance: expected integers"):
        curio.save_features(bad, **dict(arrays, instance=ids.astype(np.float64)))
    assert not bad.exists()
    with pytest.raises(ValueError, match="precomputed"):
        curio.evaluate(str(config), out=tmp_path / "x", features=arrays, progress=False)


def test_a_learner_taught_from_python_predicts_as_one_loaded_from_curio_ask(tmp_path):
    config = tmp_path / "ask.toml"
    # Clusters of several views: the rehearsal draws (made ahead by `curio ask`) use the stream.
    config.write_text(CONFIG.replace("threshold = 10.0", "threshold = 40.0"))
    answers = ["cup", "horse", "cup", "pear"]
    (tmp_path / "answers.txt").write_text("\n".join(answers) + "\n")
    state = tmp_path / "state.json"
    subprocess.run(
        [CURIO, "--cache-dir", CACHE, "ask", "--config", str(config), "--state", str(state),
         "--answers", str(tmp_path / "answers.txt"), "--rounds", "4"],
        check=True,
        capture_output=True,
    )
    asked = json.loads(state.read_text())["extra"]["asked"]
    f = curio.extract(str(config), cache_dir=CACHE, progress=False)
    ours = curio.Learner(str(config), seed=0)
    for name, answer in zip(asked, answers):
        i = f["instances"].index(name)
        ours.learn(f["features"][f["instance"] == i], answer)
    loaded = curio.Learner.load(state)
    test = f["features"][f["test"]]
    assert loaded.classes == ours.classes == ["cup", "horse", "pear"]
    assert np.array_equal(loaded.predict_proba(test), ours.predict_proba(test))
    # Saved from Python, loaded again: the same predictions.
    ours.save(tmp_path / "ours.json")
    again = curio.Learner.load(tmp_path / "ours.json")
    assert np.array_equal(again.predict(test), ours.predict(test))
    assert np.array_equal(again.predict_columns(test), ours.predict_columns(test))
    mem = again.memory()
    assert mem["counts"].max() > 1, mem["counts"]
    assert mem["means"].shape == mem["variances"].shape == (len(mem["counts"]), test.shape[1])
    assert set(mem["classes"].tolist()) == {0, 1, 2}


def test_drawing_ahead_on_a_thread_learns_the_same_bits(tmp_path):
    import threading

    config = tmp_path / "c.toml"
    # Clusters of several views, so that the rehearsal draws use the generator.
    config.write_text(CONFIG.replace("threshold = 10.0", "threshold = 40.0"))
    f = curio.extract(str(config), cache_dir=CACHE, progress=False)
    answers = [(0, "cup"), (5, "horse"), (1, "cup"), (9, "pear"), (14, "horse")]
    plain = curio.Learner(str(config), seed=3)
    ahead = curio.Learner(str(config), seed=3)
    for k, (i, answer) in enumerate(answers):
        x = f["features"][f["instance"] == i]
        plain.learn(x, answer)
        # The draws run on a thread while this one waits, as for a person's answer.
        t = threading.Thread(target=ahead.draw_ahead, args=(len(x),))
        t.start()
        t.join()
        if k == 2:
            # Refused inputs leave the draws for the next learn, and drawing again redraws.
            with pytest.raises(ValueError):
                ahead.learn(x[:, :-1], answer)
            with pytest.raises(ValueError):
                ahead.learn(x[:0], answer)
            ahead.draw_ahead(len(x))
        ahead.learn(x, answer)
    test = f["features"][f["test"]]
    assert np.array_equal(plain.predict_proba(test), ahead.predict_proba(test))
    a, b = plain.memory(), ahead.memory()
    assert a["counts"].max() > 1, a["counts"]
    assert all(np.array_equal(a[k], b[k]) for k in ("means", "variances", "counts"))


def test_a_bad_kernel_setting_is_refused_at_import():
    import os
    import subprocess
    import sys

    env = dict(os.environ, CURIO_KERNELS="fastest")
    run = subprocess.run([sys.executable, "-c", "import curio"], env=env, capture_output=True, text=True)
    assert run.returncode != 0 and 'CURIO_KERNELS = "fastest"' in run.stderr, run.stderr
    env["CURIO_KERNELS"] = "portable"
    assert subprocess.run([sys.executable, "-c", "import curio"], env=env).returncode == 0


def test_kinds_mark_the_diagnostics():
    k = curio.kinds()
    assert {"oracle-novel", "oracle-gate"} <= set(k["diagnostics"]), k
    assert "margin" in k["query strategy"] and "margin" not in k["diagnostics"], k


def test_a_held_strategy_is_copied_afresh_and_shows_its_parameters():
    import copy

    s = curio.strategy("curiosity", probability="distance")
    assert repr(s) == "Strategy(curiosity(probability=distance))"
    c = copy.deepcopy(s)
    assert c is not s and repr(c) == repr(s)
    assert repr(curio.strategy("margin")) == "Strategy(margin)"


def test_bad_inputs_are_python_exceptions(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 6)).astype(np.float32)
    a, b = curio.Learner(seed=1), curio.Learner(seed=1)
    a.learn(x, "one")
    b.learn(x.astype(np.float64), "one")  # float64: converted to float32
    assert np.array_equal(a.predict_proba(x), b.predict_proba(x))
    wide = np.asfortranarray(np.hstack([x, x]))[:, ::2]  # strided: converted (copied)
    assert np.array_equal(a.predict_proba(wide), a.predict_proba(np.ascontiguousarray(wide)))
    with pytest.raises(ValueError, match="7 columns"):
        a.learn(np.zeros((2, 7), np.float32), "two")
    # Room for a trillion rows is refused, not an abort on a failed allocation.
    with pytest.raises(ValueError, match=r"draw_ahead\(rows=1000000000000\)"):
        a.draw_ahead(10**12)
    nan = x.copy()
    nan[1, 2] = np.nan
    with pytest.raises(ValueError, match="row 1, column 2"):
        a.learn(nan, "two")
    with pytest.raises(ValueError, match="2-D"):
        a.learn(np.zeros(6, np.float32), "two")
    with pytest.raises(ValueError, match="not a real number"):
        a.learn(np.array([["a"] * 6]), "two")
    with pytest.raises(ValueError, match="marginn"):
        curio.strategy("marginn")
    with pytest.raises(ValueError, match="tua"):
        curio.strategy("curiosity", tua=1.0)
    with pytest.raises(ValueError, match="threshhold"):
        curio.Learner({"learner": {"clusterer": {"kind": "agg-var", "threshhold": 1.0},
                                   "rehearsal": {"kind": "gaussian"}, "classifier": {"kind": "linear"}}})
    with pytest.raises(FileNotFoundError):
        curio.Learner.load(tmp_path / "absent.json")
    with pytest.raises(FileNotFoundError):
        curio.Learner(str(tmp_path / "absent.toml"))
    with pytest.raises(TypeError):
        a.learn(x, 1.5)


class WrongCount:
    def scores(self, learner, candidates):
        return [0.0] * (len(candidates) + 1)


class NaNScores:
    def scores(self, learner, candidates):
        return [float("nan")] * len(candidates)


class Raises:
    def __init__(self):
        self.calls = 0

    def scores(self, learner, candidates):
        self.calls += 1
        if self.calls > 3:
            raise KeyError("my strategy broke")
        return [float(c.shape[0]) for c in candidates]


def test_broken_python_strategies_stop_the_evaluation_with_their_error(tmp_path):
    config = tmp_path / "eval.toml"
    config.write_text(CONFIG)
    with pytest.raises(ValueError, match="returned 6 scores for 5 candidates"):
        curio.evaluate(str(config), out=tmp_path / "wrong", cache_dir=CACHE,
                       strategies={"wrong": WrongCount()}, progress=False)
    with pytest.raises(ValueError, match="returned NaN for candidate 0"):
        curio.evaluate(str(config), out=tmp_path / "nan", cache_dir=CACHE,
                       strategies={"nan": NaNScores()}, progress=False)
    with pytest.raises(KeyError, match="my strategy broke") as e:
        curio.evaluate(str(config), out=tmp_path / "raises", cache_dir=CACHE,
                       strategies={"raises": Raises()}, progress=False)
    assert any(t.name == "scores" for t in e.traceback)
    # The built-in margin's finished runs were kept.
    assert len(list((tmp_path / "raises" / "runs").glob("margin*"))) >= 1
    with pytest.raises(TypeError, match="scores"):
        curio.evaluate(str(config), out=tmp_path / "none", cache_dir=CACHE,
                       strategies={"nothing": object()}, progress=False)
    with pytest.raises(TypeError, match="cannot be copied"):
        curio.evaluate(str(config), out=tmp_path / "locked", cache_dir=CACHE,
                       strategies={"locked": Locked()}, progress=False)
    assert not (tmp_path / "locked" / "runs").exists()


class Locked:
    """Holds what copy.deepcopy cannot copy."""

    def __init__(self):
        import threading

        self.lock = threading.Lock()

    def scores(self, learner, candidates):
        return None


def test_every_public_name_has_a_docstring_and_a_type_stub():
    import pathlib

    stub = pathlib.Path(curio.__file__).with_name("__init__.pyi").read_text()
    assert (pathlib.Path(curio.__file__).with_name("py.typed")).exists()
    for name in ["Learner", "Strategy", "strategy", "kinds", "extract", "load_features", "evaluate"]:
        assert getattr(curio, name).__doc__, name
        assert f" {name}" in stub, name
    for method in ["learn", "predict_proba", "predict", "memory", "save", "load"]:
        assert getattr(curio.Learner, method).__doc__, method
        assert f"def {method}" in stub, method


def test_ctrl_c_stops_evaluate_and_keeps_the_finished_runs(tmp_path):
    import signal
    import sys
    import time

    config = tmp_path / "eval.toml"
    config.write_text(CONFIG.replace("seeds = [0, 1]", "seeds = [0, 1, 2, 3, 4, 5]"))
    script = tmp_path / "run.py"
    # Ctrl-C as an interactive session gets it: a test run in a background job (bash without
    # job control) inherits SIGINT ignored, and Python keeps an ignored SIGINT ignored.
    script.write_text(
        "import signal, sys, time, curio\n"
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "class Slow:\n"
        "    def scores(self, learner, candidates):\n"
        "        time.sleep(0.2)\n"
        "        return [0.0] * len(candidates)\n"
        "try:\n"
        "    curio.evaluate(sys.argv[1], out=sys.argv[2], cache_dir=sys.argv[3],\n"
        "                   strategies={'slow': Slow()}, progress=False)\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted')\n"
        "    sys.exit(130)\n"
    )
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, str(script), str(config), str(out), CACHE],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    runs = out / "runs"
    deadline = time.time() + 120
    while time.time() < deadline and not (runs.is_dir() and any(runs.glob("*.json"))):
        assert p.poll() is None, p.communicate()
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 130 and "interrupted" in stdout, stderr
    finished = [f for f in runs.glob("*.json")]
    assert 0 < len(finished) < 12, finished
    # The same call resumes from them.
    res = curio.evaluate(str(config), out=out, cache_dir=CACHE, progress=False,
                         strategies={"slow": curio.strategy("random")})
    assert len(res["runs"]) == 12


def test_a_strategys_bases_helpers_slots_and_arrays_are_in_its_fingerprint(tmp_path, monkeypatch):
    import importlib
    import sys

    config = tmp_path / "eval.toml"
    config.write_text(CONFIG.replace("seeds = [0, 1]", "seeds = [0]"))
    module = tmp_path / "my_strategies.py"
    source = """
import numpy as np


def helper():
    return 0.0


class Base:
    def bonus(self):
        return 0.0


class Mine(Base):
    __slots__ = ("weight", "w")

    def __init__(self, weight, w):
        self.weight = weight
        self.w = w

    def scores(self, learner, candidates):
        return [float(c.shape[0]) + self.bonus() + helper() for c in candidates]
"""
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)  # rewritten within a second

    def fingerprint(text, weight=1.0, w=(1.0, 2.0)):
        module.write_text(text)
        mod = importlib.reload(importlib.import_module("my_strategies"))
        res = curio.evaluate(str(config), out=tmp_path / "out", cache_dir=CACHE,
                             strategies={"mine": mod.Mine(weight, np.array(w))}, progress=False)
        return [r["fingerprint"] for r in res["runs"] if r["strategy"] == "mine"]

    first = fingerprint(source)
    assert fingerprint(source) == first  # the same code and values: reused
    for what, other in [
        ("a base class", fingerprint(source.replace("return 0.0\n\n\nclass Mine", "return 1.0\n\n\nclass Mine"))),
        ("a helper", fingerprint(source.replace("def helper():\n    return 0.0", "def helper():\n    return 2.0"))),
        ("a slot", fingerprint(source, weight=2.0)),
        ("an array", fingerprint(source, w=(1.0, 3.0))),
    ]:
        assert other != first, what


def test_runs_of_a_changed_python_strategy_are_not_reused(tmp_path):
    config = tmp_path / "eval.toml"
    config.write_text(CONFIG.replace("seeds = [0, 1]", "seeds = [0]"))
    out = tmp_path / "out"

    def run(strategy):
        res = curio.evaluate(str(config), out=out, cache_dir=CACHE,
                             strategies={"mine": strategy}, progress=False)
        return [r["fingerprint"] for r in res["runs"] if r["strategy"] == "mine"]

    first = run(PythonMargin())
    assert run(PythonMargin()) == first  # the same code: reused
    changed = run(ReversedMargin())  # the same name, other code: computed anew
    assert changed != first
    assert [r["fingerprint"] for r in json.loads((out / "results.json").read_text())["runs"]
            if r["strategy"] == "mine"] == changed



HYBRID = dict(
    novelty={"score": "mahalanobis"},
    gate={"rule": "known-quantile", "quantile": 0.9, "reference": "instances", "learn": True,
          "miss_cost": 3.0},
    inner={"kind": "margin"},
)


class Remembers:
    """Keeps state across calls: its picks depend on how many calls it has had."""

    def __init__(self):
        self.calls = 0

    def scores(self, learner, candidates):
        self.calls += 1
        return [float((i + self.calls) % len(candidates)) for i in range(len(candidates))]


def test_a_strategy_that_remembers_gives_the_same_runs_at_1_and_2_threads_and_alone(tmp_path):
    import sys

    config = tmp_path / "eval.toml"
    config.write_text(CONFIG.replace("seeds = [0, 1]", "seeds = [0, 1, 2, 3]"))
    script = tmp_path / "run.py"
    script.write_text(
        "import json, sys, curio, test_curio\n"
        "res = curio.evaluate(sys.argv[1], out=sys.argv[2], cache_dir=sys.argv[3],\n"
        "                     strategies={'remembers': test_curio.Remembers()}, progress=False)\n"
        "print(json.dumps(test_curio.records(res, 'remembers')))\n"
    )
    got = {}
    for threads in ["1", "2"]:
        env = dict(os.environ, RAYON_NUM_THREADS=threads,
                   PYTHONPATH=os.path.dirname(__file__))
        out = subprocess.run([sys.executable, str(script), str(config), str(tmp_path / threads), CACHE],
                             env=env, capture_output=True, text=True, check=True)
        got[threads] = json.loads(out.stdout)
    assert got["1"] == got["2"]
    alone = tmp_path / "alone.toml"
    alone.write_text(CONFIG.replace("seeds = [0, 1]", "seeds = [2]"))
    res = curio.evaluate(str(alone), out=tmp_path / "alone", cache_dir=CACHE,
                         strategies={"remembers": Remembers()}, progress=False)
    assert [r for r in got["1"] if r[0] == 2] == json.loads(json.dumps(records(res, "remembers")))


STRESS = '''
import json, sys, threading, time, numpy as np, curio, test_curio

config, out, cache, which = sys.argv[1:5]
STALE = []
STASH = []

class Hybrid:
    def __init__(self):
        self.hybrid = curio.strategy("hybrid", **test_curio.HYBRID)
    def scores(self, learner, candidates):
        return self.hybrid.scores(learner, candidates)
    def select(self, learner, candidates, k, seed):
        return self.hybrid.select(learner, candidates, k, seed)

class Stashes:
    """Scores by margin, and reads every learner it was lent before (any run's, any thread's)."""
    def __init__(self):
        self.margin = curio.strategy("margin")
    def scores(self, learner, candidates):
        for old in list(STASH):
            try:
                old.predict_proba(candidates[0]) if old.classes else old.dim
            except RuntimeError as e:
                STALE.append(str(e))
        STASH.append(learner)
        return self.margin.scores(learner, candidates)

class RaisesThird:
    def __init__(self):
        self.calls = 0
    def scores(self, learner, candidates):
        time.sleep(0.02)
        self.calls += 1
        if self.calls == 3:
            raise LookupError("third call")
        return [0.0] * len(candidates)

KINDS = {"hybrid": Hybrid, "stashes": Stashes, "raises": RaisesThird}
results = {}

def run(name):
    try:
        res = curio.evaluate(config, out=f"{out}/{name}", cache_dir=cache,
                             strategies={name: KINDS[name]()}, progress=False)
        results[name] = test_curio.records(res, name)
    except LookupError as e:
        results[name] = "raised: " + str(e)

names = which.split(",")
threads = [threading.Thread(target=run, args=(n,)) for n in names]
for t in threads:
    t.start()
# Meanwhile this thread asks the hybrid directly about a learner of its own, taught one more
# instance each time (so its learned gate is fitted afresh, on the thread pool).
data = curio.extract(config, cache_dir=cache, progress=False)
x, instance = data["features"], data["instance"]
inst = [x[instance == i] for i in range(instance.max() + 1)]
labels = {i: data["labels"][instance == i][0] for i in range(len(inst))}
own, hybrid, direct = curio.Learner(seed=0), curio.strategy("hybrid", **test_curio.HYBRID), 0
while any(t.is_alive() for t in threads) and direct < len(inst) - 4:
    own.learn(inst[direct], int(labels[direct]))
    picked = hybrid.select(own, inst[direct + 1:direct + 5], 1, direct)
    assert len(picked) == 1
    direct += 1
for t in threads:
    t.join()
print(json.dumps({"results": results, "stale": len(STALE), "stale_text": STALE[:1],
                  "direct": direct}))
'''


def test_python_doors_under_stress_neither_deadlock_nor_crash_and_give_the_runs_made_alone(tmp_path):
    import sys

    config = tmp_path / "eval.toml"
    config.write_text(CONFIG)
    script = tmp_path / "stress.py"
    script.write_text(STRESS)
    env = dict(os.environ, PYTHONPATH=os.path.dirname(__file__))

    def run(names, out):
        # A deadlock is a timeout (the process is killed), a crash a non-zero exit.
        p = subprocess.run([sys.executable, str(script), str(config), str(tmp_path / out), CACHE, names],
                           env=env, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
        return json.loads(p.stdout)

    together = run("hybrid,stashes,raises", "together")
    assert together["results"]["raises"] == "raised: third call", together
    assert together["direct"] > 0
    assert together["stale"] > 0, together  # a stashed learner raised, as a Python exception
    assert "no longer be read" in together["stale_text"][0]
    for name in ["hybrid", "stashes"]:
        alone = run(name, f"alone-{name}")
        assert together["results"][name] == alone["results"][name], name


SEEN_CLASSES = []


class SeesClasses:
    def scores(self, learner, candidates):
        SEEN_CLASSES.append(learner.classes)
        return None


def test_a_lent_learner_numbers_its_classes_in_the_order_it_learned_them(tmp_path):
    config = tmp_path / "eval.toml"
    config.write_text(CONFIG.replace("seeds = [0, 1]", "seeds = [0]"))
    SEEN_CLASSES.clear()
    curio.evaluate(str(config), out=tmp_path / "out", cache_dir=CACHE,
                   strategies={"sees": SeesClasses()}, progress=False)
    assert len(SEEN_CLASSES) == 8 and SEEN_CLASSES[-1], SEEN_CLASSES
    for c in SEEN_CLASSES:
        assert c == [str(i) for i in range(len(c))], SEEN_CLASSES


def test_predict_gives_class_names_and_score_their_accuracy(tmp_path):
    f = curio.extract(CONFIG, cache_dir=CACHE, progress=False)
    learner = curio.Learner(CONFIG, seed=0)
    for i in range(12):
        learner.learn(f["features"][f["instance"] == i], f["classes"][f["labels"][f["instance"] == i][0]])
    test = f["features"][f["test"]]
    truth = [f["classes"][l] for l in f["labels"][f["test"]]]
    names, columns = learner.predict(test), learner.predict_columns(test)
    assert names.dtype.kind == "U" and columns.dtype == np.int64
    assert names.tolist() == [learner.classes[c] for c in columns]
    assert set(names.tolist()) <= set(learner.classes)
    expected = float(np.mean([n == t for n, t in zip(names.tolist(), truth)]))
    assert learner.score(test, truth) == expected and 0 < expected < 1
    with pytest.raises(ValueError, match="3 labels for"):
        learner.score(test, truth[:3])
    # Ints name classes by their digits, as learn takes them.
    digits = curio.Learner(seed=0)
    digits.learn(test[:2], 7)
    assert digits.predict(test[:3]).tolist() == ["7", "7", "7"]
    assert digits.score(test[:3], np.array([7, 7, 3])) == 2 / 3


def test_a_learner_calibrates_as_curio_ask_does_or_warns(tmp_path):
    config = tmp_path / "ask.toml"
    config.write_text(CONFIG + "[calibrate]\nmemory_ratio = 0.3\ninstances = 20\n")
    (tmp_path / "answers.txt").write_text("cup\n")
    state = tmp_path / "state.json"
    subprocess.run(
        [CURIO, "--cache-dir", CACHE, "ask", "--config", str(config), "--state", str(state),
         "--answers", str(tmp_path / "answers.txt"), "--rounds", "1"],
        check=True, capture_output=True,
    )
    asked = curio.Learner.load(state).threshold
    assert asked is not None and asked != 10.0
    f = curio.extract(str(config), cache_dir=CACHE, progress=False)
    assert curio.Learner(str(config), features=f).threshold == asked
    assert curio.Learner(str(config), features=f["path"]).threshold == asked
    with pytest.warns(UserWarning, match=r"\[calibrate\] is not applied.*D = 10"):
        assert curio.Learner(str(config)).threshold == 10.0
    with pytest.raises(ValueError, match="no \\[calibrate\\] section"):
        curio.Learner(CONFIG, features=f)
