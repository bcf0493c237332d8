"""ONNX Runtime side of `cargo xtask bench extract --against-onnxruntime` (a benchmark harness only).

Builds an ONNX graph of each backbone from our converted weights (`onnx_graphs.py`), then, on
the threads, batches and size that xtask gives, prints JSON lines for xtask to read:

- forward pass: the preprocessed batches (raw f32 files written by xtask) through an
  InferenceSession with every graph optimisation on (ORT_ENABLE_ALL), sequential execution,
  `threads` intra-op threads;
- the agreement of its features with ours on those images;
- the whole job: decode, resize, normalise, batch and run every image of a list, then write
  the features, with one thread decoding the next batch beside the model.

With `--forward-only` it times the forward pass of the graph it wrote before, and stops: xtask
runs it between its own timings, so that the two sides are timed in alternation.
"""

import concurrent.futures
import json
import os
import time

import numpy as np
import onnx
import onnxruntime as ort
from safetensors.numpy import load_file

from common import arguments, load_image
from onnx_graphs import efficientnet_lite0, mobilenet_v2


def say(**kw):
    print(json.dumps(kw), flush=True)


def main():
    ap = arguments()
    ap.add_argument("--model-out", required=True, help="where to write the .onnx graph")
    ap.add_argument("--forward-only", action="store_true",
                    help="time the forward pass of the graph already at --model-out, no job")
    a = ap.parse_args()
    if not a.forward_only:
        weights = {k: v.astype(np.float32) for k, v in load_file(a.weights).items()}
        model = (mobilenet_v2 if a.kind == "mobilenet-v2" else efficientnet_lite0)(weights)
        onnx.save(model, a.model_out)
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.intra_op_num_threads = a.threads
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(a.model_out, opts, providers=["CPUExecutionProvider"])

    def run(x):
        return sess.run(None, {"input": x})[0]

    x = np.fromfile(a.input, "<f4").reshape(-1, 3, a.size, a.size)
    batches = [np.ascontiguousarray(x[i:i + a.batch]) for i in range(0, len(x), a.batch)]
    run(batches[0])
    start = time.perf_counter()
    for _ in range(a.repeats):
        out = [run(b) for b in batches]
    seconds = (time.perf_counter() - start) / a.repeats
    feats = np.concatenate(out)
    ours = np.fromfile(a.ours, "<f4").reshape(feats.shape)
    say(kind=a.kind, onnxruntime=ort.__version__, images=len(x), seconds=seconds,
        max_abs_diff_from_ours=float(np.abs(feats - ours).max()))
    if a.forward_only:
        return

    paths = [p for p in open(a.images).read().splitlines() if p]
    chunks = [paths[i:i + a.batch] for i in range(0, len(paths), a.batch)]

    def decode(chunk):
        return np.stack([load_image(p, a.size, a.kind) for p in chunk])

    start = time.perf_counter()
    out = []
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        ahead = pool.submit(decode, chunks[0])
        for i in range(len(chunks)):
            batch = ahead.result()
            if i + 1 < len(chunks):
                ahead = pool.submit(decode, chunks[i + 1])
            out.append(run(batch))
    out = np.concatenate(out)
    tmp = a.out + ".tmp.npy"
    np.save(tmp, out)
    os.replace(tmp, a.out)
    say(kind=a.kind, job_images=len(paths), job_seconds=time.perf_counter() - start)


if __name__ == "__main__":
    main()
