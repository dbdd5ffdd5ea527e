"""Goal-dependent input features, shared by the actor-parameter and Q networks (paper eqs. 16-17).

Both networks read the goal only through this module, so a relabelled ``"desired_goal"`` from
hindsight replay is seen identically by both, and no goal-dependent number can go stale inside
the stored ``"observation"`` (a known defect of the original code).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn

from hermpdqn import keys


def goal_features_dim(obs_dim: int, goal_dim: int = 2) -> int:
    """Width F of the features written by :class:`GoalFeatures`: obs_dim + 2·goal_dim + 1."""
    if obs_dim < 0 or goal_dim < 1:
        raise ValueError(f"obs_dim must be >= 0 and goal_dim >= 1, got {obs_dim=}, {goal_dim=}")
    return obs_dim + 2 * goal_dim + 1


def goal_features(observation: Tensor, achieved_goal: Tensor, desired_goal: Tensor) -> Tensor:
    """``concat(observation, desired, desired - achieved, ||desired - achieved||)``, last dim.

    The desired goal is given absolutely (where the goal lies relative to the arena boundary
    matters) and relative to the achieved goal: the task reward (eqs. 6-7) depends only on the
    distance between the two, so the difference vector and its norm make that geometry directly
    available to both networks instead of being learned from two absolute positions.
    """
    delta = desired_goal - achieved_goal
    dist = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
    return torch.cat([observation, desired_goal, delta, dist], dim=-1)


class _GoalFeatureFn(nn.Module):
    def forward(self, observation: Tensor, achieved_goal: Tensor, desired_goal: Tensor) -> Tensor:
        return goal_features(observation, achieved_goal, desired_goal)


class GoalFeatures(TensorDictModule):
    """Reads observation and both goals, writes ``"goal_features"`` [*, obs_dim + 2·goal_dim + 1].

    Parameter-free; see :func:`goal_features` for the layout and why.
    """

    def __init__(
        self,
        *,
        observation_key: NestedKey = keys.OBSERVATION,
        achieved_goal_key: NestedKey = keys.ACHIEVED_GOAL,
        desired_goal_key: NestedKey = keys.DESIRED_GOAL,
        out_key: NestedKey = keys.GOAL_FEATURES,
    ) -> None:
        super().__init__(
            _GoalFeatureFn(),
            in_keys=[observation_key, achieved_goal_key, desired_goal_key],
            out_keys=[out_key],
        )
