"""Write the fuzz corpus, fuzz/corpus/TARGET/, from real files made by real writers.

    python fuzz/seeds.py SHARED CACHE

legacy: state dicts written by Python's own pickler the way torch.save(..., legacy format)
writes them (with stand-ins for the torch classes, which are not installed here).
idx: the first images of the real MNIST t10k file, plain and gzipped.
features, state: written by the `curio` Python package (extract on a few ETH-80 images with
the real backbone; a Learner taught two classes, saved).
config: the shipped configs.
plan: the plan `curio eval --slurm` writes for configs/eth80.toml (the binary CURIO_BIN, by
default the workspace's release build).
"""

import collections
import gzip
import io
import os
import pickle
import shutil
import struct
import subprocess
import sys
import tempfile
import types

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "corpus")


def target(name):
    d = os.path.join(OUT, name)
    os.makedirs(d, exist_ok=True)
    return d


def write(name, file, data):
    with open(os.path.join(target(name), file), "wb") as f:
        f.write(data)


# --- legacy -----------------------------------------------------------------------------------
torch = types.ModuleType("torch")
utils = types.ModuleType("torch._utils")
sys.modules["torch"], sys.modules["torch._utils"] = torch, utils


class FloatStorage:
    pass


class LongStorage:
    pass


FloatStorage.__module__ = LongStorage.__module__ = "torch"
torch.FloatStorage, torch.LongStorage = FloatStorage, LongStorage


def _rebuild_tensor_v2(*args):
    raise NotImplementedError


_rebuild_tensor_v2.__module__ = "torch._utils"
utils._rebuild_tensor_v2 = _rebuild_tensor_v2


class Storage:
    def __init__(self, kind, key, values, fmt):
        self.kind, self.key, self.values, self.fmt = kind, key, values, fmt


class Tensor:
    def __init__(self, storage, offset, size, stride):
        self.args = (storage, offset, size, stride, False, collections.OrderedDict())

    def __reduce__(self):
        return (_rebuild_tensor_v2, self.args)


class LegacyPickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", obj.kind, obj.key, "cpu", len(obj.values), None)
        return None


def legacy(tensors):
    """A legacy-format file: magic, protocol, sys info, the state dict, its storage keys, then
    each storage as a little-endian count and its values."""
    out = io.BytesIO()
    for obj in (0x1950A86A20F9469CFC6C, 1001, {"protocol_version": 1001, "little_endian": True}):
        pickle.dump(obj, out, protocol=2)
    state = collections.OrderedDict()
    storages = {}
    for name, t in tensors:
        state[name] = t
        storages[t.args[0].key] = t.args[0]
    LegacyPickler(out, protocol=2).dump(state)
    keys = sorted(storages)
    pickle.dump(keys, out, protocol=2)
    for k in keys:
        s = storages[k]
        out.write(struct.pack("<q", len(s.values)))
        out.write(struct.pack("<%d%s" % (len(s.values), s.fmt), *s.values))
    return out.getvalue()


w = Storage(FloatStorage, "0", [float(i) for i in range(12)], "f")
n = Storage(LongStorage, "1", [7], "q")
write("legacy", "conv-bn", legacy([
    ("features.0.weight", Tensor(w, 0, (2, 1, 2, 3), (6, 6, 3, 1))),
    ("features.1.bias", Tensor(w, 4, (2,), (1,))),
    ("features.1.num_batches_tracked", Tensor(n, 0, (), ())),
]))
write("legacy", "transposed", legacy([("w", Tensor(w, 0, (3, 4), (1, 3)))]))

# --- idx --------------------------------------------------------------------------------------
shared = sys.argv[1]
cache = sys.argv[2]
with gzip.open(os.path.join(shared, "data/mnist/t10k-images-idx3-ubyte.gz")) as f:
    head = f.read(16)
    pixels = f.read(2 * 28 * 28)
idx = head[:4] + struct.pack(">III", 2, 28, 28) + pixels  # two images: the target's labels
write("idx", "two-images", idx)
write("idx", "two-images.gz", gzip.compress(idx, mtime=0))

# --- config -----------------------------------------------------------------------------------
configs = os.path.join(HERE, "..", "configs")
for c in sorted(os.listdir(configs)):
    shutil.copy(os.path.join(configs, c), os.path.join(target("config"), c))

# --- plan -------------------------------------------------------------------------------------
curio_bin = os.environ.get("CURIO_BIN", os.path.join(HERE, "..", "target", "release", "curio"))
plan_dir = tempfile.mkdtemp()
try:
    subprocess.run([curio_bin, "eval", "--config", os.path.join(configs, "eth80.toml"),
                    "--root", os.path.join(shared, "data/eth80-128"),
                    "--slurm", os.path.join(plan_dir, "p")], check=True, capture_output=True)
    shutil.copy(os.path.join(plan_dir, "p", "plan.json"), os.path.join(target("plan"), "eth80.json"))
finally:
    shutil.rmtree(plan_dir)

# --- features and state (the curio package) ---------------------------------------------------
import curio  # noqa: E402

tmp = tempfile.mkdtemp()
try:
    eth = os.path.join(shared, "data/eth80-128")
    for cls in ("apple", "cup"):
        inst = sorted(os.listdir(os.path.join(eth, cls)))[0]
        src = os.path.join(eth, cls, inst)
        dst = os.path.join(tmp, "eth", cls, inst)
        os.makedirs(dst)
        for img in sorted(os.listdir(src))[:2]:
            shutil.copy(os.path.join(src, img), dst)
    cfg = {
        "name": "seed",
        "dataset": {"kind": "eth80", "root": os.path.join(tmp, "eth"), "split": {"test_every": 2, "instances_per_object": 1}},
        "backbone": {"kind": "efficientnet-lite0", "input_size": 32},
        "learner": {"clusterer": {"kind": "agg-var", "threshold": 5.0}, "rehearsal": {"kind": "gaussian"}, "classifier": {"kind": "linear"}},
        "protocol": {"increments": 1, "seeds": [0]},
        "strategies": [{"kind": "random"}],
    }
    f = curio.extract(cfg, cache_dir=cache, progress=False)
    path = str(f["path"])
    cut = os.path.getsize(path)
    with open(path, "rb") as a, open(path[: -len(".safetensors")] + ".json", "rb") as b:
        body, side = a.read(), b.read()
    # The target's first four bytes say where the safetensors file ends and its sidecar begins.
    write("features", "eth80", struct.pack("<I", len(body)) + body + side)

    learner = curio.Learner(seed=0)
    x = f["features"]
    for i, label in enumerate(f["labels"]):
        learner.learn(x[i : i + 1], f["classes"][label])
    learner.save(os.path.join(tmp, "s.json"))
    shutil.copy(os.path.join(tmp, "s.json"), os.path.join(target("state"), "two-classes.json"))
finally:
    shutil.rmtree(tmp)
print("corpus written to", OUT)
