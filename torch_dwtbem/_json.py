"""Strict JSON for the bench records: non-finite floats are written as ``null``.

``json.dumps`` writes NaN and inf as the bare tokens ``NaN`` / ``Infinity``, which are not
JSON and which strict parsers reject; the records hold NaN wherever a method has no value
(no nu estimate, no Jacobian condition, no iterations).
"""

from __future__ import annotations

import json
import math
import os
import pathlib

__all__ = ["finite_or_none", "dumps", "write_atomic"]


def finite_or_none(obj):
    """``obj`` with every NaN / inf float in nested dicts, lists and tuples replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj


def dumps(obj, **kwargs) -> str:
    """``json.dumps`` of :func:`finite_or_none` (obj); raises ValueError if any non-finite
    value is left (e.g. inside a type the conversion does not walk)."""
    return json.dumps(finite_or_none(obj), allow_nan=False, **kwargs)


def write_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file beside it and a rename: an
    interrupted write leaves the old file (or none), never a truncated record."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
