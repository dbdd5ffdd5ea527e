"""Seeding and RNG-state capture, so that runs are reproducible and resumable exactly.

Every random draw of a run comes from one of: torch's global generator (network initialisation),
Python's ``random`` and NumPy's global generator (third-party code), or the explicit
``torch.Generator`` objects held by the environments, the exploration module and the replay
buffer. :func:`capture_global_rng` / :func:`restore_global_rng` handle the global ones in a form
that ``torch.load(weights_only=True)`` accepts; the explicit generators save their own state.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch


def seed_everything(seed: int) -> None:
    """Seed torch, NumPy and Python's global generators (joblib reuses processes between jobs)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def capture_global_rng() -> dict[str, Any]:
    """The global RNG states as tensors and primitive containers (safe to load with weights_only)."""
    py_version, py_state, py_gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state(legacy=True)
    return {
        "torch": torch.get_rng_state(),
        "python": {"version": py_version, "state": list(py_state), "gauss": py_gauss},
        "numpy": {
            "name": str(np_name),
            "keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),
            "pos": int(np_pos),
            "has_gauss": int(np_has_gauss),
            "gauss": float(np_gauss),
        },
    }


def restore_global_rng(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_global_rng`."""
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss"]))
    n = state["numpy"]
    np.random.set_state(
        (n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"])
    )
