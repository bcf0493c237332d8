"""PyTorch side of `cargo xtask bench extract --against-pytorch` (a benchmark harness only).

Runs the images that xtask prepared through PyTorch on the same threads, batch and size, and
prints JSON lines for xtask to read:

- forward pass: the same preprocessed batches (raw f32 files written by xtask) through
  torchvision's MobileNetV2 with our converted weights, and EfficientNet-Lite0 written below;
  PyTorch's default layout (NCHW), channels-last, and the TorchScript model frozen and
  optimised for inference (`torch.jit.freeze` + `optimize_for_inference`; on a PyTorch without
  them, `torch.compile` with Inductor's freezing) are all timed, in inference mode;
- the agreement of PyTorch's features with ours on those images, and with the golden
  features in `--golden` when given;
- the whole job: decode, resize, normalise, batch and run every image of a list, then write
  the features, with a DataLoader worker decoding beside the model (as `curio extract` does).
"""

import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file

from common import arguments, load_image


def say(**kw):
    print(json.dumps(kw), flush=True)


# ---------------------------------------------------------------- MobileNetV2 (torchvision)


def mobilenet_v2(weights):
    import torchvision

    model = torchvision.models.mobilenet_v2()
    ours = load_file(weights)
    state = {}
    for key, value in ours.items():
        parts = key.split(".")
        if parts[0] == "features" and parts[2] == "conv":
            block, index, rest = int(parts[1]), int(parts[3]), parts[4:]
            # Our file numbers a block's layers flat (ReLU6 included); torchvision nests them.
            if block == 1:
                mapped = {0: "0.0", 1: "0.1", 3: "1", 4: "2"}[index]
            else:
                mapped = {0: "0.0", 1: "0.1", 3: "1.0", 4: "1.1", 6: "2", 7: "3"}[index]
            key = ".".join(["features", str(block), "conv", mapped] + rest)
        state[key] = value
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if unexpected or any(not k.startswith("classifier.") for k in missing):
        sys.exit(f"mobilenet-v2 weights do not map: missing {missing}, unexpected {unexpected}")
    model.classifier = nn.Identity()
    return model.eval()


# ---------------------------------------------------------------- EfficientNet-Lite0


class SamePad(nn.Module):
    """TensorFlow SAME padding, the smaller half before."""

    def __init__(self, k, stride):
        super().__init__()
        self.k, self.stride = k, stride

    def forward(self, x):
        h, w = x.shape[-2:]
        th = max((math.ceil(h / self.stride) - 1) * self.stride + self.k - h, 0)
        tw = max((math.ceil(w / self.stride) - 1) * self.stride + self.k - w, 0)
        return F.pad(x, (tw // 2, tw - tw // 2, th // 2, th - th // 2))


def conv_bn(cin, cout, k, stride, groups, act):
    # SAME padding is symmetric (k // 2) at stride 1; only stride 2 needs the asymmetric pad.
    if stride == 1:
        conv = [nn.Conv2d(cin, cout, k, 1, k // 2, groups=groups, bias=False)]
    else:
        conv = [SamePad(k, stride), nn.Conv2d(cin, cout, k, stride, 0, groups=groups, bias=False)]
    layers = conv + [nn.BatchNorm2d(cout, eps=1e-3)]
    if act:
        layers.append(nn.ReLU6())
    return nn.Sequential(*layers)


class MbConv(nn.Module):
    def __init__(self, cin, cout, k, stride, expand):
        super().__init__()
        mid = cin * expand
        self.expand = conv_bn(cin, mid, 1, 1, 1, True) if expand != 1 else None
        self.depthwise = conv_bn(mid, mid, k, stride, mid, True)
        self.project = conv_bn(mid, cout, 1, 1, 1, False)
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        h = self.expand(x) if self.expand is not None else x
        y = self.project(self.depthwise(h))
        return y + x if self.residual else y


# (repeats, kernel, stride, expand, out) per stage.
LITE0 = [(1, 3, 1, 1, 16), (2, 3, 2, 6, 24), (2, 5, 2, 6, 40), (3, 3, 2, 6, 80),
         (3, 5, 1, 6, 112), (4, 5, 2, 6, 192), (1, 3, 1, 6, 320)]


class EfficientNetLite0(nn.Module):
    def __init__(self):
        super().__init__()
        self.stem = conv_bn(3, 32, 3, 2, 1, True)
        blocks, cin = [], 32
        for repeats, k, s, e, cout in LITE0:
            for r in range(repeats):
                blocks.append(MbConv(cin, cout, k, s if r == 0 else 1, e))
                cin = cout
        self.blocks = nn.Sequential(*blocks)
        self.head = conv_bn(320, 1280, 1, 1, 1, True)

    def forward(self, x):
        return self.head(self.blocks(self.stem(x))).mean((2, 3))


def efficientnet_lite0(weights):
    ours = load_file(weights)
    model = EfficientNetLite0()
    state = {}

    def put(dst, conv, bn):
        # The Conv2d and BatchNorm2d of a conv_bn, with or without a SamePad before them.
        seq = model.get_submodule(dst)
        at = next(i for i, m in enumerate(seq) if isinstance(m, nn.Conv2d))
        state[f"{dst}.{at}.weight"] = ours[f"{conv}.weight"]
        for p in ["weight", "bias", "running_mean", "running_var"]:
            state[f"{dst}.{at + 1}.{p}"] = ours[f"{bn}.{p}"]

    put("stem", "_conv_stem", "_bn0")
    for i, block in enumerate(model.blocks):
        b = f"_blocks.{i}"
        if block.expand is not None:
            put(f"blocks.{i}.expand", f"{b}._expand_conv", f"{b}._bn0")
        put(f"blocks.{i}.depthwise", f"{b}._depthwise_conv", f"{b}._bn1")
        put(f"blocks.{i}.project", f"{b}._project_conv", f"{b}._bn2")
    put("head", "_conv_head", "_bn1")
    missing, unexpected = model.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        sys.exit(f"efficientnet-lite0 weights do not map: missing {missing}, unexpected {unexpected}")
    return model.eval()


# ---------------------------------------------------------------- the benchmark

class Images(torch.utils.data.Dataset):
    def __init__(self, paths, size, kind):
        self.paths, self.size, self.kind = paths, size, kind

    def __len__(self):
        return len(self.paths)

    def __getitem__(self, i):
        return torch.from_numpy(load_image(self.paths[i], self.size, self.kind))


def timed_forward(model, batches, repeats):
    with torch.inference_mode():
        model(batches[0])
        start = time.perf_counter()
        for _ in range(repeats):
            out = [model(b) for b in batches]
        seconds = (time.perf_counter() - start) / repeats
    return seconds, torch.cat(out)


def freeze(model, example):
    """PyTorch's inference mode with BatchNorm folded into the convolutions, and its name:
    the traced model frozen and optimised for inference where this PyTorch has TorchScript's
    `freeze` and `optimize_for_inference`; otherwise (PyTorch 2.16 dropped both) `torch.compile`
    with Inductor's freezing, which folds the weights as constants (compiled on first call)."""
    jit = torch.jit
    if hasattr(jit, "freeze") and hasattr(jit, "optimize_for_inference"):
        frozen = jit.optimize_for_inference(jit.freeze(jit.trace(model, example)))
        return frozen, "torch.jit.freeze + optimize_for_inference"
    import torch._inductor.config as inductor

    inductor.freezing = True
    return torch.compile(model), "torch.compile, Inductor freezing"


def main():
    ap = arguments()
    ap.add_argument("--golden")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model = (mobilenet_v2 if a.kind == "mobilenet-v2" else efficientnet_lite0)(a.weights)
    size = a.size

    if a.golden:
        worst = 0.0
        for img in ["chelsea", "coffee"]:
            x = np.fromfile(os.path.join(a.golden, f"{img}-{a.kind}-input.f32"), "<f4")
            want = np.fromfile(os.path.join(a.golden, f"{img}-{a.kind}-features.f32"), "<f4")
            with torch.inference_mode():
                got = model(torch.from_numpy(x).view(1, 3, 128, 128)).numpy().ravel()
            worst = max(worst, float(np.abs(got - want).max()))
        say(kind=a.kind, golden_max_abs_diff=worst)

    x = torch.from_numpy(np.fromfile(a.input, "<f4")).view(-1, 3, size, size)
    batches = list(x.split(a.batch))
    seconds, feats = timed_forward(model, batches, a.repeats)
    ours = np.fromfile(a.ours, "<f4").reshape(feats.shape)
    say(kind=a.kind, torch=torch.__version__, images=len(x), nchw_seconds=seconds,
        max_abs_diff_from_ours=float(np.abs(feats.numpy() - ours).max()))
    model_cl = model.to(memory_format=torch.channels_last)
    batches_cl = [b.contiguous(memory_format=torch.channels_last) for b in batches]
    seconds, _ = timed_forward(model_cl, batches_cl, a.repeats)
    say(kind=a.kind, channels_last_seconds=seconds)
    model = model.to(memory_format=torch.contiguous_format)
    with torch.inference_mode():
        frozen, mode = freeze(model, batches[0])
        seconds, got = timed_forward(frozen, batches, a.repeats)
    say(kind=a.kind, frozen_seconds=seconds, frozen_mode=mode,
        frozen_max_abs_diff_from_ours=float(np.abs(got.numpy() - ours).max()))

    paths = [p for p in open(a.images).read().splitlines() if p]
    loader = torch.utils.data.DataLoader(
        Images(paths, size, a.kind), batch_size=a.batch, num_workers=1)
    start = time.perf_counter()
    with torch.inference_mode():
        out = torch.cat([model(b) for b in loader]).numpy()
    tmp = a.out + ".tmp.npy"
    np.save(tmp, out)
    os.replace(tmp, a.out)
    say(kind=a.kind, job_images=len(paths), job_seconds=time.perf_counter() - start)


if __name__ == "__main__":
    main()
