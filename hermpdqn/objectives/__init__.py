"""Losses of the P-DQN family (paper eqs. 13-15) and the update step."""

from __future__ import annotations

from hermpdqn.objectives.pdqn import PDQNLoss, PDQNUpdater

__all__ = ["PDQNLoss", "PDQNUpdater"]
