"""Learning-rate schedules over training episodes (an addition to the paper, off by default).

The paper (§5) trains with constant Adam learning rates. With the direct task's α_θQ = 1e-2 the
greedy policy still swings by ±0.1-0.2 success between periodic evaluations late in training
(benchmarks/runs, ``eval/success_rate``), so the *final* policy, which is what Tables 1-2 score,
is partly a matter of where the last swing ends. Annealing both learning rates towards the end
is the usual remedy.

Deliberately not ``torch.optim.lr_scheduler``: its schedulers count their own ``step()`` calls
(state that a checkpoint must carry and that drifts if a step is missed), while this schedule is
a pure function of the finished-episode counter the trainer already checkpoints, so a resumed
run sets exactly the learning rates a straight run has. It writes ``param_groups[i]["lr"]``,
which both update paths (autograd and fused, eager and compiled) read every step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the config schema imports LR_SCHEDULES: no torch import for it
    import torch

LR_SCHEDULES = ("constant", "linear", "cosine")


class EpisodeLRSchedule:
    """Scale each optimiser's base learning rate by a factor of the training progress.

    ``factor(e) = 1`` for ``constant``; with ``p = min(e / total_episodes, 1)``,
    ``linear``: ``1 - (1 - f)·p``, ``cosine``: ``f + (1 - f)·(1 + cos(πp))/2``, where ``f`` is
    ``final_fraction`` (the factor at the last episode).

    Args:
        optimizers: the optimisers whose ``param_groups`` it sets; their current ``lr`` values are
            taken as the base learning rates.
        kind: one of :data:`LR_SCHEDULES`.
        total_episodes: the run's training budget in episodes.
        final_fraction: the factor reached at ``total_episodes``, in [0, 1].
    """

    def __init__(
        self,
        optimizers: Sequence[torch.optim.Optimizer],
        kind: str = "constant",
        *,
        total_episodes: int,
        final_fraction: float = 0.1,
    ) -> None:
        if kind not in LR_SCHEDULES:
            raise ValueError(f"lr schedule {kind!r} is not one of {', '.join(LR_SCHEDULES)}")
        if total_episodes <= 0:
            raise ValueError(f"total_episodes must be a positive integer, got {total_episodes}")
        if not 0.0 <= final_fraction <= 1.0:
            raise ValueError(f"final_fraction must be in [0, 1], got {final_fraction}")
        self.optimizers = list(optimizers)
        self.kind = kind
        self.total_episodes = int(total_episodes)
        self.final_fraction = float(final_fraction)
        self.base_lrs = [[float(g["lr"]) for g in o.param_groups] for o in self.optimizers]

    def factor(self, episode: int) -> float:
        """The multiplier of the base learning rates after ``episode`` finished episodes."""
        if self.kind == "constant":
            return 1.0
        p = min(max(episode, 0) / self.total_episodes, 1.0)
        f = self.final_fraction
        if self.kind == "linear":
            return 1.0 - (1.0 - f) * p
        return f + (1.0 - f) * 0.5 * (1.0 + math.cos(math.pi * p))

    def set_episode(self, episode: int) -> float:
        """Write the learning rates for ``episode`` finished episodes; returns the factor."""
        factor = self.factor(episode)
        for optim, bases in zip(self.optimizers, self.base_lrs, strict=True):
            for group, base in zip(optim.param_groups, bases, strict=True):
                group["lr"] = base * factor
        return factor
