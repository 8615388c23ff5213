"""Cached tensors that stay usable whatever mode first built them.

The library keeps small constants, topology tensors and reusable buffers in module-level
caches. A tensor created under ``torch.inference_mode()`` is an *inference tensor*: outside
that mode it can neither be written in place nor saved for backward. A cache filled during
one inference-mode call would therefore break every later call of the process (an
evaluation pass wrapped in ``inference_mode`` followed by training or control). Everything
that goes into a cache is built here, outside inference mode.
"""

from __future__ import annotations

import functools

import torch

__all__ = ["normal_tensors", "thaw"]


def normal_tensors(fn):
    """Decorator: run ``fn`` outside inference mode, so the tensors it returns (to be cached)
    are normal tensors even when the caller is inside ``torch.inference_mode()``.

    Put it under ``functools.lru_cache`` (the cache then stores the normal tensors)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with torch.inference_mode(False):
            return fn(*args, **kwargs)

    return wrapper


def thaw(value, _seen: set | None = None):
    """``value`` with every inference tensor in it replaced by a normal copy.

    Episode state kept between calls (a servo's levels and histories, an estimator's window)
    is built by whatever mode the call ran in; an evaluation pass under
    ``torch.inference_mode()`` left inference tensors that the next ordinary step could not
    update in place. Lists, dicts and this library's objects held in ``value`` are walked and
    updated in place (tuples rebuilt); parameters and buffers of modules are left alone (they
    are made outside inference mode). Returns ``value`` (or its rebuilt tuple / tensor)."""
    if isinstance(value, torch.Tensor):
        return value.clone() if value.is_inference() else value
    _seen = set() if _seen is None else _seen
    if id(value) in _seen:
        return value
    _seen.add(id(value))
    if isinstance(value, list):
        value[:] = [thaw(v, _seen) for v in value]
    elif isinstance(value, dict):
        for k in list(value):
            value[k] = thaw(value[k], _seen)
    elif isinstance(value, tuple):
        items = [thaw(v, _seen) for v in value]
        if any(a is not b for a, b in zip(items, value, strict=True)):
            return type(value)(*items) if hasattr(value, "_fields") else tuple(items)
    elif type(value).__module__.startswith("torch_dwtbem") and hasattr(value, "__dict__"):
        skip = ("_parameters", "_buffers", "_modules") if isinstance(value, torch.nn.Module) else ()
        state = vars(value)
        for k in list(state):
            if k not in skip:
                state[k] = thaw(state[k], _seen)
        if isinstance(value, torch.nn.Module):
            for m in value.children():
                thaw(m, _seen)
    return value
