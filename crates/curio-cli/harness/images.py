"""Image decoding and preprocessing shared by the benchmark harnesses (numpy and PIL only).

xtask writes this file beside `extract_bench.py` and `onnx_bench.py`, which import it.
"""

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
