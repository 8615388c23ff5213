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

__all__ = ["normal_tensors"]


def normal_tensors(fn):
    """Decorator: run ``fn`` outside inference mode, so the tensors it returns (to be cached)
    are normal tensors even when the caller is inside ``torch.inference_mode()``.

    Put it under ``functools.lru_cache`` (the cache then stores the normal tensors)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with torch.inference_mode(False):
            return fn(*args, **kwargs)

    return wrapper
