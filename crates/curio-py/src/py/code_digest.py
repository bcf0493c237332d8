"""The digest of a Python strategy that goes into its runs' fingerprints."""

import hashlib
import inspect
import sys


def _plain(v):
    # Values that print the same in every process; arrays by dtype, shape and bytes; anything
    # else counts by its type.
    if isinstance(v, (bool, int, float, str, type(None))):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_plain(x) for x in v) + "]"
    if isinstance(v, dict):
        items = sorted(v.items(), key=lambda kv: repr(kv[0]))
        return "{" + ",".join(_plain(k) + ":" + _plain(x) for k, x in items) + "}"
    if type(v).__module__ == "curio":
        return repr(v)  # e.g. Strategy(curiosity(probability=distance))
    if all(hasattr(v, a) for a in ("dtype", "shape", "tobytes")):
        data = hashlib.sha256(v.tobytes()).hexdigest()
        return f"<array {v.dtype} {tuple(v.shape)} {data}>"
    return "<" + type(v).__qualname__ + ">"


def _attributes(obj):
    # The instance's __dict__ and every __slots__ entry that is set.
    out = dict(getattr(obj, "__dict__", {}))
    for c in type(obj).__mro__:
        slots = c.__dict__.get("__slots__", ())
        for name in [slots] if isinstance(slots, str) else slots:
            if name not in ("__dict__", "__weakref__") and hasattr(obj, name):
                out[name] = getattr(obj, name)
    return out


def code_digest(obj):
    """sha256 of the object's class and every base class but `object` (module, name, source),
    the source of the modules that define them (their helper functions), and the object's plain
    attributes (including __slots__ and arrays); None when a source cannot be read (a class
    typed into the interpreter)."""
    h = hashlib.sha256()
    modules = []
    for c in type(obj).__mro__:
        if c.__module__ == "builtins":
            continue
        try:
            source = inspect.getsource(c)
        except (OSError, TypeError):
            return None
        h.update(f"{c.__module__}.{c.__qualname__}\n".encode())
        h.update(source.encode())
        if c.__module__ not in modules:
            modules.append(c.__module__)
    for name in modules:
        m = sys.modules.get(name)
        try:
            h.update(inspect.getsource(m).encode())
        except (OSError, TypeError):
            return None
    for k, v in sorted(_attributes(obj).items()):
        h.update(f"{k}={_plain(v)};".encode())
    return h.hexdigest()
