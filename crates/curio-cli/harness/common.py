"""What the benchmark harnesses share (numpy and PIL only): the arguments xtask passes them,
and image decoding and preprocessing.

xtask writes this file beside `extract_bench.py` and `onnx_bench.py`, which import it.
"""

import argparse

import numpy as np
from PIL import Image

# Per backbone: (scale, mean, std); an image becomes (x * scale - mean) / std per channel.
PREPROCESSING = {
    "efficientnet-lite0": (1.0, [127.0] * 3, [128.0] * 3),
    "mobilenet-v2": (1.0 / 255.0, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]),
}


def load_image(path, size, kind):
    """The image at `path` as `kind` reads it: RGB, bilinear to size x size, (3, size, size) f32."""
    scale, mean, std = PREPROCESSING[kind]
    img = Image.open(path).convert("RGB")
    if img.size != (size, size):
        img = img.resize((size, size), Image.BILINEAR)
    x = np.asarray(img, dtype=np.float32).transpose(2, 0, 1) * np.float32(scale)
    mean = np.array(mean, np.float32)[:, None, None]
    std = np.array(std, np.float32)[:, None, None]
    return np.ascontiguousarray((x - mean) / std)


def arguments():
    """A parser of the arguments xtask gives every harness; each adds its own."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--kind", required=True, choices=sorted(PREPROCESSING))
    ap.add_argument("--weights", required=True)
    ap.add_argument("--input", required=True, help="raw f32, (N, 3, size, size)")
    ap.add_argument("--ours", required=True, help="raw f32, our (N, 1280) features")
    ap.add_argument("--images", required=True, help="text file, one image path per line")
    ap.add_argument("--size", type=int, required=True)
    ap.add_argument("--batch", type=int, required=True)
    ap.add_argument("--threads", type=int, required=True)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", required=True)
    return ap
