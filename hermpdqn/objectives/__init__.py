"""Losses of the P-DQN family (paper eqs. 13-15) and the update step.

The classes load on first use (PEP 562), so that the torch-free modules of this package
(:mod:`~hermpdqn.objectives.precision`, :mod:`~hermpdqn.objectives.lr_schedule`'s choices) can be
imported by the config schema without importing torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from hermpdqn.objectives.precision import MATMUL_PRECISIONS

_LAZY = {"PDQNLoss": "hermpdqn.objectives.pdqn", "PDQNUpdater": "hermpdqn.objectives.pdqn"}

__all__ = ["MATMUL_PRECISIONS", "PDQNLoss", "PDQNUpdater"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
