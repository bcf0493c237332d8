"""ONNX Runtime side of `cargo xtask bench extract --against-onnxruntime` (a benchmark harness only).

Builds an ONNX graph of each backbone from our converted weights (BatchNorm folded into the
convolutions, as an exporter writes it; ReLU6 as Clip; TensorFlow SAME padding as SAME_UPPER),
then, on the threads, batches and size that xtask gives, prints JSON lines for xtask to read:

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
from onnx import TensorProto, helper, numpy_helper
from safetensors.numpy import load_file

from common import arguments, load_image


def say(**kw):
    print(json.dumps(kw), flush=True)


class Graph:
    """A small builder: nodes and initialisers of one ONNX graph."""

    def __init__(self):
        self.nodes, self.inits, self.count = [], [], 0

    def name(self, base):
        self.count += 1
        return f"{base}_{self.count}"

    def const(self, base, array):
        n = self.name(base)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(array), n))
        return n

    def conv_bn(self, x, w, bn, eps, stride, act, same):
        """Conv with BatchNorm folded in, then ReLU6 when `act`."""
        gamma, beta = bn["weight"], bn["bias"]
        mean, var = bn["running_mean"], bn["running_var"]
        scale = gamma / np.sqrt(var + eps)
        wf = (w * scale[:, None, None, None]).astype(np.float32)
        bf = (beta - mean * scale).astype(np.float32)
        cout, cin_g, k, _ = w.shape
        groups = cout if cin_g == 1 and cout > 1 else 1
        attrs = dict(kernel_shape=[k, k], strides=[stride, stride], group=groups)
        if same:
            attrs["auto_pad"] = "SAME_UPPER"
        else:
            attrs["pads"] = [k // 2] * 4
        y = self.name("conv")
        self.nodes.append(
            helper.make_node("Conv", [x, self.const("w", wf), self.const("b", bf)], [y], **attrs)
        )
        if not act:
            return y
        z = self.name("relu6")
        lo, hi = self.const("lo", np.array(0.0, np.float32)), self.const("hi", np.array(6.0, np.float32))
        self.nodes.append(helper.make_node("Clip", [y, lo, hi], [z]))
        return z

    def add(self, a, b):
        y = self.name("add")
        self.nodes.append(helper.make_node("Add", [a, b], [y]))
        return y

    def model(self, x, dim):
        pooled, out = self.name("pool"), "features"
        self.nodes.append(helper.make_node("GlobalAveragePool", [x], [pooled]))
        self.nodes.append(helper.make_node("Flatten", [pooled], [out], axis=1))
        graph = helper.make_graph(
            self.nodes,
            "backbone",
            [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["n", 3, "h", "w"])],
            [helper.make_tensor_value_info(out, TensorProto.FLOAT, ["n", dim])],
            self.inits,
        )
        m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        onnx.checker.check_model(m)
        return m


def bn_of(weights, prefix):
    return {p: weights[f"{prefix}.{p}"] for p in ["weight", "bias", "running_mean", "running_var"]}


# (repeats, kernel, stride, expand, out) per stage.
LITE0 = [(1, 3, 1, 1, 16), (2, 3, 2, 6, 24), (2, 5, 2, 6, 40), (3, 3, 2, 6, 80),
         (3, 5, 1, 6, 112), (4, 5, 2, 6, 192), (1, 3, 1, 6, 320)]


def efficientnet_lite0(w):
    g, eps = Graph(), 1e-3
    x = g.conv_bn("input", w["_conv_stem.weight"], bn_of(w, "_bn0"), eps, 2, True, True)
    i, cin = 0, 32
    for repeats, k, s, e, cout in LITE0:
        for r in range(repeats):
            b, stride = f"_blocks.{i}", s if r == 0 else 1
            h = x
            if e != 1:
                h = g.conv_bn(h, w[f"{b}._expand_conv.weight"], bn_of(w, f"{b}._bn0"), eps, 1, True, True)
            h = g.conv_bn(h, w[f"{b}._depthwise_conv.weight"], bn_of(w, f"{b}._bn1"), eps, stride, True, True)
            h = g.conv_bn(h, w[f"{b}._project_conv.weight"], bn_of(w, f"{b}._bn2"), eps, 1, False, True)
            x = g.add(h, x) if stride == 1 and cin == cout else h
            i, cin = i + 1, cout
    x = g.conv_bn(x, w["_conv_head.weight"], bn_of(w, "_bn1"), eps, 1, True, True)
    return g.model(x, 1280)


# (expand, out, repeats, stride) per stage (Sandler et al. 2018).
V2 = [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1),
      (6, 160, 3, 2), (6, 320, 1, 1)]


def mobilenet_v2(w):
    g, eps = Graph(), 1e-5
    x = g.conv_bn("input", w["features.0.0.weight"], bn_of(w, "features.0.1"), eps, 2, True, False)
    block, cin = 1, 32
    for t, cout, n, s in V2:
        for r in range(n):
            p, stride = f"features.{block}.conv", s if r == 0 else 1
            # Layer numbers in the file count the ReLU6 modules too.
            layers = [(0, 1, stride, True), (3, 4, 1, False)] if t == 1 else \
                [(0, 1, 1, True), (3, 4, stride, True), (6, 7, 1, False)]
            h = x
            for conv, bn, st, act in layers:
                h = g.conv_bn(h, w[f"{p}.{conv}.weight"], bn_of(w, f"{p}.{bn}"), eps, st, act, False)
            x = g.add(h, x) if stride == 1 and cin == cout else h
            block, cin = block + 1, cout
    x = g.conv_bn(x, w["features.18.0.weight"], bn_of(w, "features.18.1"), eps, 1, True, False)
    return g.model(x, 1280)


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
