"""Losses of the P-DQN family (paper eqs. 13-15) and the update step."""

from __future__ import annotations

from hermpdqn.objectives._fused import MATMUL_PRECISIONS
from hermpdqn.objectives.pdqn import PDQNLoss, PDQNUpdater

__all__ = ["MATMUL_PRECISIONS", "PDQNLoss", "PDQNUpdater"]
