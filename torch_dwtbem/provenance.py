"""Where a result came from: the code, the libraries and the machine, for benchmark records.

A benchmark row is only comparable with another when both say which code and which machine
made them (times on a shared 2-core machine move by 1.5x between runs). :func:`provenance`
collects that once per run; it never raises (a field it cannot read is None).
"""

from __future__ import annotations

import datetime
import os
import pathlib
import platform
import subprocess

import numpy as np
import torch

__all__ = ["provenance"]

_PACKAGE_DIR = pathlib.Path(__file__).resolve().parent


def _git(*args: str) -> str | None:
    """``git args`` in the package's checkout, stripped; None outside a checkout or without
    git (an installed wheel has no repository)."""
    try:
        out = subprocess.run(["git", *args], cwd=_PACKAGE_DIR, capture_output=True, text=True,
                             timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def provenance() -> dict:
    """The run's environment as a JSON-ready dict.

    Keys: ``torch_dwtbem`` (version), ``git_commit`` (the HEAD of a checkout that tracks
    the package, else None), ``git_dirty`` (uncommitted or untracked changes in the package
    or ``models/``: then the commit alone does not name the code; None without a commit),
    ``torch``, ``numpy``, ``python``, ``platform``, ``cpu_count``, ``torch_threads``,
    ``cuda_device`` (the GPU's name or None), ``started_utc`` (ISO 8601).
    """
    from . import __version__  # (the package imports this module's users first)

    # only a checkout that tracks this very package names its code (an installed copy inside
    # some other repository, e.g. a venv in a user's project, must not report that one's HEAD)
    commit = _git("rev-parse", "HEAD") if _git("ls-files", "--error-unmatch",
                                               "__init__.py") is not None else None
    dirty = None
    if commit is not None:
        # the package's code and the organ models only: a benchmark writing its results
        # into the docs must not mark the next row of the same run as dirty
        status = _git("status", "--porcelain", "--", ".", "../models")
        dirty = None if status is None else bool(status)
    try:
        cuda = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except (RuntimeError, AssertionError):  # (a driver that answers is_available but no more)
        cuda = None
    return {
        "torch_dwtbem": __version__,
        "git_commit": commit,
        "git_dirty": dirty,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda_device": cuda,
        "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
