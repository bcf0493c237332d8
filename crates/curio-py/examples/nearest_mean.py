"""A query strategy written in Python, compared with margin and the hybrid on ETH-80.

    python crates/curio-py/examples/nearest_mean.py /path/to/eth80-128 [out-dir]

The strategy asks about the candidate whose mean feature lies farthest from the nearest cluster
mean of the learner's memory. It runs inside Curio's protocol (10 seeds, 30 increments), and
the paired table gives its difference from margin seed by seed with 95% CIs.
"""

import sys

import numpy as np

import curio


class NearestMean:
    def scores(self, learner, candidates):
        means = learner.memory()["means"]
        if len(means) == 0:
            return None  # nothing learned yet: Curio chooses at random
        out = []
        for c in candidates:
            m = c.mean(axis=0, dtype=np.float64)
            out.append(float(np.sqrt(((means - m) ** 2).sum(axis=1)).min()))
        return out


def main():
    root = sys.argv[1]
    out = sys.argv[2] if len(sys.argv) > 2 else "runs/python-nearest-mean"
    config = {
        "name": "python-nearest-mean",
        "baseline": "margin",
        "dataset": {"kind": "eth80", "root": root,
                    "split": {"test_every": 4, "instances_per_object": 3}},
        "backbone": {"kind": "mobilenet-v2", "input_size": 128},
        "learner": {"clusterer": {"kind": "agg-var", "threshold": 25.0},
                    "rehearsal": {"kind": "gaussian"}, "classifier": {"kind": "linear"}},
        "protocol": {"candidates": 5, "ask": 1, "increments": 30, "seeds": list(range(10))},
        "strategies": [{"kind": "margin"}, {"kind": "hybrid"}],
    }
    res = curio.evaluate(config, out=out, strategies={"nearest-mean": NearestMean()})
    print("| strategy − margin | seeds | Δ AIA [95% CI] |")
    print("|---|---|---|")
    for c in res["comparisons"]:
        d = c["aia"]
        ci = d.get("ci95") or [float("nan")] * 2
        print(f"| {c['strategy']} | {d['pairs']} | {d['mean']:+.4f} [{ci[0]:+.4f}, {ci[1]:+.4f}] |")
    print(f"{out}/report.md")


if __name__ == "__main__":
    main()
