"""The cache folder of what hermpdqn builds or checks once per machine (MKL's dispatch library,
inductor's check of the CPU's vector instructions). Imports no torch."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def cache_folder() -> Path:
    """``$XDG_CACHE_HOME/hermpdqn`` (default ``~/.cache/hermpdqn``), created if need be; the
    temporary folder's ``hermpdqn`` where that cannot be written."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    folder = Path(base) / "hermpdqn"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if os.access(folder, os.W_OK):
            return folder
    except OSError:
        pass
    folder = Path(tempfile.gettempdir()) / "hermpdqn"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


__all__ = ["cache_folder"]
