"""ONNX graphs of Curio's backbones and of a small vision transformer, built with the `onnx`
package (a harness for benchmarks and tests, never part of the product).

- `mobilenet_v2(w)`, `efficientnet_lite0(w)`: the backbone from our converted weights
  (BatchNorm folded into the convolutions, as an exporter writes it; ReLU6 as Clip;
  TensorFlow SAME padding as SAME_UPPER), output `features` (batch, 1280).
- `tiny_vit(seed)`: patch embedding, a class token, position embeddings, pre-norm blocks of
  multi-head attention and a GELU MLP (LayerNormalization, Erf), random weights from `seed`;
  output `tokens` (batch, 1 + patches, dim), the class token first.

Run as a script it writes one of them: `python onnx_graphs.py --kind K [--weights W] --out F`.
"""

import argparse

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


class Graph:
    """A small builder: nodes and initialisers of one ONNX graph."""

    def __init__(self, fold_bn=True):
        self.nodes, self.inits, self.count = [], [], 0
        # False: each BatchNorm its own node after a bias-free Conv, as torch.onnx.export
        # writes a model in training layout.
        self.fold_bn = fold_bn

    def name(self, base):
        self.count += 1
        return f"{base}_{self.count}"

    def const(self, base, array):
        n = self.name(base)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(array), n))
        return n

    def conv_bn(self, x, w, bn, eps, stride, act, same):
        """Conv with BatchNorm folded in (or as its own node, `fold_bn=False`), then ReLU6 when
        `act`."""
        cout, cin_g, k, _ = w.shape
        groups = cout if cin_g == 1 and cout > 1 else 1
        attrs = dict(kernel_shape=[k, k], strides=[stride, stride], group=groups)
        if same:
            attrs["auto_pad"] = "SAME_UPPER"
        else:
            attrs["pads"] = [k // 2] * 4
        y = self.name("conv")
        if self.fold_bn:
            scale = bn["weight"] / np.sqrt(bn["running_var"] + eps)
            wf = (w * scale[:, None, None, None]).astype(np.float32)
            bf = (bn["bias"] - bn["running_mean"] * scale).astype(np.float32)
            self.nodes.append(
                helper.make_node("Conv", [x, self.const("w", wf), self.const("b", bf)], [y], **attrs)
            )
        else:
            conv = self.name("conv")
            self.nodes.append(helper.make_node("Conv", [x, self.const("w", w.astype(np.float32))], [conv], **attrs))
            ins = [conv] + [self.const(p, bn[p].astype(np.float32))
                            for p in ["weight", "bias", "running_mean", "running_var"]]
            self.nodes.append(helper.make_node("BatchNormalization", ins, [y], epsilon=eps))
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


def efficientnet_lite0(w, fold_bn=True):
    g, eps = Graph(fold_bn), 1e-3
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


def mobilenet_v2(w, fold_bn=True):
    g, eps = Graph(fold_bn), 1e-5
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


def tiny_vit(seed, size=32, patch=8, dim=48, heads=4, depth=2, mlp=96):
    """A small ViT with random weights: what a timm or DINOv2 export contains, in miniature."""
    rng = np.random.default_rng(seed)
    g = Graph()

    def w(*shape, scale=0.2):
        return g.const("w", (rng.standard_normal(shape) * scale).astype(np.float32))

    def node(op, inputs, **attrs):
        y = g.name(op.lower())
        g.nodes.append(helper.make_node(op, inputs, [y], **attrs))
        return y

    def shape(*dims):
        return g.const("shape", np.array(dims, np.int64))

    def layer_norm(x):
        ones = g.const("gamma", (1 + 0.1 * rng.standard_normal(dim)).astype(np.float32))
        return node("LayerNormalization", [x, ones, w(dim, scale=0.1)], axis=-1, epsilon=1e-6)

    def linear(x, cin, cout):
        return node("Add", [node("MatMul", [x, w(cin, cout)]), w(cout, scale=0.05)])

    n_patch = (size // patch) ** 2
    hd = dim // heads
    # Patch embedding: a strided convolution, then (batch, patches, dim).
    x = node("Conv", ["input", w(dim, 3, patch, patch, scale=0.05), w(dim, scale=0.05)],
             kernel_shape=[patch, patch], strides=[patch, patch])
    x = node("Reshape", [x, shape(0, dim, -1)])
    x = node("Transpose", [x], perm=[0, 2, 1])
    # The class token, repeated over the batch: Expand to (batch, 1, dim).
    batch = node("Gather", [node("Shape", ["input"]), g.const("zero", np.array([0], np.int64))], axis=0)
    cls_shape = node("Concat", [batch, g.const("one_dim", np.array([1, dim], np.int64))], axis=0)
    cls = node("Expand", [w(1, 1, dim), cls_shape])
    x = node("Concat", [cls, x], axis=1)
    x = node("Add", [x, w(1, n_patch + 1, dim, scale=0.1)])
    for _ in range(depth):
        h = layer_norm(x)
        qkv = []
        for _ in range(3):
            t = linear(h, dim, dim)
            t = node("Reshape", [t, shape(0, -1, heads, hd)])
            qkv.append(node("Transpose", [t], perm=[0, 2, 1, 3]))
        q, k, v = qkv
        kt = node("Transpose", [k], perm=[0, 1, 3, 2])
        att = node("Mul", [node("MatMul", [q, kt]), g.const("scale", np.array(hd ** -0.5, np.float32))])
        att = node("Softmax", [att], axis=-1)
        o = node("Transpose", [node("MatMul", [att, v])], perm=[0, 2, 1, 3])
        o = node("Reshape", [o, shape(0, -1, dim)])
        x = node("Add", [x, linear(o, dim, dim)])
        h = linear(layer_norm(x), dim, mlp)
        # GELU, exactly: x * (1 + erf(x / sqrt 2)) / 2.
        e = node("Erf", [node("Div", [h, g.const("sqrt2", np.array(np.sqrt(2.0), np.float32))])])
        h = node("Mul", [node("Mul", [h, node("Add", [e, g.const("one", np.array(1.0, np.float32))])]),
                         g.const("half", np.array(0.5, np.float32))])
        x = node("Add", [x, linear(h, mlp, dim)])
    out = "tokens"
    g.nodes.append(helper.make_node("LayerNormalization", [x, g.const("g", np.ones(dim, np.float32)),
                                    g.const("b", np.zeros(dim, np.float32))], [out], axis=-1, epsilon=1e-6))
    graph = helper.make_graph(
        g.nodes, "tiny-vit",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["batch", 3, size, size])],
        [helper.make_tensor_value_info(out, TensorProto.FLOAT, ["batch", n_patch + 1, dim])],
        g.inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(m)
    return m


def main():
    from safetensors.numpy import load_file

    ap = argparse.ArgumentParser()
    ap.add_argument("--kind", required=True, choices=["mobilenet-v2", "efficientnet-lite0", "tiny-vit"])
    ap.add_argument("--weights", help="our converted safetensors (the two CNNs)")
    ap.add_argument("--seed", type=int, default=0, help="the ViT's random weights")
    ap.add_argument("--unfolded-bn", action="store_true",
                    help="each BatchNorm its own node (the CNNs), as a PyTorch export writes it")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    if a.kind == "tiny-vit":
        model = tiny_vit(a.seed)
    else:
        weights = {k: v.astype(np.float32) for k, v in load_file(a.weights).items()}
        build = mobilenet_v2 if a.kind == "mobilenet-v2" else efficientnet_lite0
        model = build(weights, fold_bn=not a.unfolded_bn)
    onnx.save(model, a.out)


if __name__ == "__main__":
    main()
