"""The digest of a Python strategy that goes into its runs' fingerprints."""

import hashlib
import inspect


def _plain(v):
    # Values that print the same in every process; anything else counts by its type.
    if isinstance(v, (bool, int, float, str, type(None))):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_plain(x) for x in v) + "]"
    if isinstance(v, dict):
        items = sorted(v.items(), key=lambda kv: repr(kv[0]))
        return "{" + ",".join(_plain(k) + ":" + _plain(x) for k, x in items) + "}"
    return "<" + type(v).__qualname__ + ">"


def code_digest(obj):
    """sha256 of the object's class (module, name, source) and its plain attributes, or None
    when the source cannot be read (a class typed into the interpreter)."""
    t = type(obj)
    try:
        source = inspect.getsource(t)
    except (OSError, TypeError):
        return None
    h = hashlib.sha256()
    h.update(f"{t.__module__}.{t.__qualname__}\n".encode())
    h.update(source.encode())
    for k, v in sorted(getattr(obj, "__dict__", {}).items()):
        h.update(f"{k}={_plain(v)};".encode())
    return h.hexdigest()
