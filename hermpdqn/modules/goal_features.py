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

#: Where the navigation tasks' observations ``[x, y, v, cos θ, sin θ, …]`` hold the heading.
HEADING = slice(3, 5)
#: Features per no-fly zone written by :func:`zone_path_features`.
ZONE_FEATURES = 5


def goal_features_dim(obs_dim: int, goal_dim: int = 2, zones: int = 0) -> int:
    """Width F of the features written by :class:`GoalFeatures`: obs_dim + 2·goal_dim + 1, plus
    :data:`ZONE_FEATURES` per no-fly zone with ``zones`` (:func:`zone_path_features`)."""
    if obs_dim < 0 or goal_dim < 1 or zones < 0:
        raise ValueError(
            f"obs_dim and zones must be >= 0 and goal_dim >= 1, got {obs_dim=}, {goal_dim=}, "
            f"{zones=}"
        )
    return obs_dim + 2 * goal_dim + 1 + ZONE_FEATURES * zones


def zone_path_features(zone_block: Tensor, delta: Tensor, heading: Tensor) -> Tensor:
    """``[*, 5·M]``: per no-fly zone, how it lies across the straight path to the goal and
    across the UAV's heading.

    ``zone_block`` is the observation's last ``3·M`` features, ``(cx − x, cy − y, r)`` per zone
    relative to the UAV (:meth:`NavigationEnvBase._zone_features`); ``delta`` is desired −
    achieved goal, the path from the UAV (the achieved goal of both navigation tasks);
    ``heading`` is ``(cos θ, sin θ)``. Per zone, for the path: the clearance (distance from the
    zone's centre to the nearest point of the path, minus its radius: negative where the
    straight path enters the zone), the signed distance of the centre from the path's line
    (which side to pass it on) and how far along the path the nearest point lies (0 at the UAV,
    1 at the goal); for the heading ray: the clearance of the line the UAV flies on now
    (negative where it points into the zone) and how far ahead its nearest approach lies
    (negative: behind).

    Why: a collision depends on the goal as much as on the zones, and the goal is relabelled in
    replay, so the path's geometry cannot be stored in the observation; derived here, it is read
    by both networks for every relabelled goal, instead of being learned from sparse
    collisions. The heading ray says where the UAV goes if it keeps flying: a MOVE or TURN
    changes speed or heading, never both, so a UAV that is headed into a zone needs its turns
    before it needs speed.
    """
    zones = zone_block.unflatten(-1, (-1, 3))  # [*, M, 3]
    centre, radius = zones[..., :2], zones[..., 2]
    d = delta.unsqueeze(-2)  # [*, 1, 2]
    length_sq = (d * d).sum(-1).clamp_min(1e-12)
    along = ((centre * d).sum(-1) / length_sq).clamp(0.0, 1.0)
    clearance = torch.linalg.vector_norm(centre - along.unsqueeze(-1) * d, dim=-1) - radius
    side = (d[..., 0] * centre[..., 1] - d[..., 1] * centre[..., 0]) / length_sq.sqrt()
    u = heading.unsqueeze(-2)  # [*, 1, 2], unit
    ahead = (centre * u).sum(-1)
    ray_clearance = (u[..., 0] * centre[..., 1] - u[..., 1] * centre[..., 0]).abs() - radius
    return torch.stack((clearance, side, along, ray_clearance, ahead), -1).flatten(-2)


def goal_features(
    observation: Tensor, achieved_goal: Tensor, desired_goal: Tensor, zones: int = 0
) -> Tensor:
    """``concat(observation, desired, desired - achieved, ||desired - achieved||)``, last dim,
    then, with ``zones`` = M > 0, the :func:`zone_path_features` of the observation's zone block.

    The desired goal is given absolutely (where the goal lies relative to the arena boundary
    matters) and relative to the achieved goal: the task reward (eqs. 6-7) depends only on the
    distance between the two, so the difference vector and its norm make that geometry directly
    available to both networks instead of being learned from two absolute positions.
    """
    delta = desired_goal - achieved_goal
    dist = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
    parts = [observation, desired_goal, delta, dist]
    if zones:
        zone_block = observation[..., -3 * zones :]
        parts.append(zone_path_features(zone_block, delta, observation[..., HEADING]))
    return torch.cat(parts, dim=-1)


class _GoalFeatureFn(nn.Module):
    def __init__(self, zones: int = 0) -> None:
        super().__init__()
        self.zones = zones

    def forward(self, observation: Tensor, achieved_goal: Tensor, desired_goal: Tensor) -> Tensor:
        return goal_features(observation, achieved_goal, desired_goal, self.zones)


class GoalFeatures(TensorDictModule):
    """Reads observation and both goals, writes ``"goal_features"`` [*, F] with F =
    :func:`goal_features_dim` ``(obs_dim, goal_dim, zones)``.

    Parameter-free; see :func:`goal_features` for the layout and why. ``zones`` = M > 0 adds
    the path geometry of the M no-fly zones whose ``(cx − x, cy − y, r)`` end the observation.
    """

    def __init__(
        self,
        *,
        zones: int = 0,
        observation_key: NestedKey = keys.OBSERVATION,
        achieved_goal_key: NestedKey = keys.ACHIEVED_GOAL,
        desired_goal_key: NestedKey = keys.DESIRED_GOAL,
        out_key: NestedKey = keys.GOAL_FEATURES,
    ) -> None:
        if isinstance(zones, bool) or not isinstance(zones, int) or zones < 0:
            raise ValueError(f"zones must be an int >= 0 (no-fly zones), got {zones!r}")
        super().__init__(
            _GoalFeatureFn(zones),
            in_keys=[observation_key, achieved_goal_key, desired_goal_key],
            out_keys=[out_key],
        )
        self.zones = zones


def feature_fn(module: object) -> nn.Module | None:
    """The tensor function of a built-in :class:`GoalFeatures` (``(observation, achieved,
    desired) -> features``), or None for any other module, a subclass that overrides
    ``forward`` included: callers that get a function call it on tensors (inside a compiled
    graph, without writing ``"goal_features"`` into a TensorDict); the others call the module
    on a TensorDict."""
    if isinstance(module, GoalFeatures) and type(module).forward is GoalFeatures.forward:
        return module.module
    return None
