"""Hindsight no-fly zones: counterfactual zones on the path the UAV flew (obstacle tasks).

Hindsight goals teach reaching, but never what a zone does: a relabelled goal is a point the UAV
reached, so it never lies behind the zone the UAV hit, and one real goal in k + 1 of the blocked
episodes (about one in eight) is all the replay holds of flying around a zone
(docs/beyond_the_paper.md, "What the collisions are"). This module adds the missing experience
the way HER adds goals: the zones are static and do not move the UAV, so a transition
``(s_t, a_t, s_{t+1})`` stays a true transition of the same dynamics under any other zones that
leave ``s_t`` outside them; only the zone features of both observations and whether the step
entered a zone change. The outcome under the new zones is exact: the collision test is the
environment's own (:func:`~hermpdqn.envs.base.segment_hits_circle` over the step), and the zone
block of the observation is the environment's own (:func:`~hermpdqn.envs.base.zone_features`).

The rule, per sampled transition at step ``t``, with probability ``probability``:

- one zone slot (uniform of the M) is replaced by a zone of radius ``r ~ U[0.05, 0.15]`` (the
  environment's range) centred at ``p_j + ρ·r·(cos φ, sin φ)``, where ``p_j`` is a position the UAV
  reached later in the same episode (``j`` uniform in ``[t + 1, end]``, the ``future`` rule of the
  goals), ``φ ~ U[0, 2π)`` and ``ρ ~ U[0, cover_max)``: with ``cover_max = 2`` half of the zones
  cover ``p_j`` (the flight from ``t`` on enters the zone at or before ``j``, so collisions come
  ``j − t`` steps ahead, as reached goals do) and half lie beside the path (a near miss, the
  experience of passing a zone);
- the row keeps its zones where the new zone would hold the UAV at ``t`` (no such state exists),
  where it would come within ``goal_clearance`` of the goal or of the next goal (the environment
  draws zones clear of its goals), and where the real step entered a zone (its success under the
  new zones is unknown);
- where the step now enters the new zone it is the environment's collision: terminated, not a
  success, reward −1, not truncated.

It runs before the goal relabelling rule (:class:`~hermpdqn.data.hindsight.HindsightRelabeller`),
which then sees the rewritten transition as the environment would have written it, and judges
goals on it as on any other (a collision is a goal-independent failure).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from hermpdqn import keys
from hermpdqn.envs.base import OBSTACLE_RADIUS_RANGE, segment_hits_circle, zone_features

STATE_OBSTACLES: tuple[str, str] = ("state", "obstacles")
STATE_COLLIDED: tuple[str, str] = ("state", "collided")
ZONE_RELABELLED: tuple[str, str] = ("hindsight", "zone_relabelled")
"""Diagnostic written into every sample ([B, 1], as the goal rule's ``("hindsight", "relabelled")``):
which rows trained on a counterfactual zone."""


class ZoneRelabeller:
    """Replaces one no-fly zone of sampled transitions by one on the path flown (module docstring).

    Args:
        probability: fraction of the sampled transitions that get a counterfactual zone.
        num_zones: M, the environment's ``obstacles``.
        goal_clearance: how far a new zone's edge stays from the goal and the next goal (the
            environment's keep-clear rule: its goal radius, or the relay catch radius if larger).
        cover_max: ``ρ`` is uniform in ``[0, cover_max)``; the zone covers the future position
            where ``ρ < 1`` (``cover_max = 2``: half the time).
        radius_range: radii of the new zones (the environment's).
    """

    def __init__(
        self,
        *,
        probability: float,
        num_zones: int,
        goal_clearance: float,
        cover_max: float = 2.0,
        radius_range: tuple[float, float] = OBSTACLE_RADIUS_RANGE,
    ) -> None:
        if isinstance(probability, bool) or not (
            isinstance(probability, int | float) and 0.0 < probability <= 1.0
        ):
            raise ValueError(f"probability={probability!r} must be in (0, 1]")
        if isinstance(num_zones, bool) or not isinstance(num_zones, int) or num_zones < 1:
            raise ValueError(
                f"num_zones={num_zones!r} must be a positive int (the env's obstacles)"
            )
        if not (isinstance(goal_clearance, int | float) and goal_clearance >= 0):
            raise ValueError(f"goal_clearance={goal_clearance!r} must be a number >= 0")
        if not (isinstance(cover_max, int | float) and cover_max > 0):
            raise ValueError(f"cover_max={cover_max!r} must be a positive number")
        low, high = radius_range
        if not 0 < low <= high:
            raise ValueError(f"radius_range={radius_range!r} must satisfy 0 < low <= high")
        self.probability = float(probability)
        self.num_zones = num_zones
        self.goal_clearance = float(goal_clearance)
        self.cover_max = float(cover_max)
        self.radius_range = (float(low), float(high))

    @property
    def in_keys(self) -> list[tuple[str, ...]]:
        """The keys of a sampled batch that :meth:`relabel` reads and rewrites."""
        nxt = "next"
        return [
            (keys.OBSERVATION,),
            (keys.REWARD,),
            (keys.DESIRED_GOAL,),
            (nxt, keys.DESIRED_GOAL),
            tuple(keys.STATE_POSITION),
            STATE_OBSTACLES,
            (nxt, keys.OBSERVATION),
            (nxt, *keys.STATE_POSITION),
            (nxt, *STATE_COLLIDED),
            (nxt, keys.REWARD),
            (nxt, keys.TERMINATED),
            (nxt, keys.TRUNCATED),
            (nxt, keys.SUCCESS),
        ]

    def future_offsets(
        self, steps_to_end: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per row, the offset ``j − t`` (uniform in ``[0, steps_to_end]``) of the position the
        new zone is placed at (the next position of step ``j``), and which rows get a zone."""
        u = torch.rand(2, steps_to_end.shape[0], generator=generator, device=steps_to_end.device)
        mask = u[0] < self.probability
        off = (u[1] * (steps_to_end + 1)).long()
        return torch.minimum(off, steps_to_end.long()), mask

    def relabel(
        self,
        batch: TensorDictBase,
        future_position: torch.Tensor,
        mask: torch.Tensor,
        goals: tuple[torch.Tensor, ...],
        generator: torch.Generator,
    ) -> TensorDictBase:
        """Rewrite the rows of ``batch`` [B] in ``mask`` under a counterfactual zone, in place.

        ``future_position`` [B, 2]: ``p_j`` of each row; ``goals``: the [B, 2+] goals the row will
        be trained on (the goal and the next goal, after any hindsight choice), kept clear.
        """
        nxt = batch.get("next")
        b, m = mask.shape[0], self.num_zones
        zones = batch.get(STATE_OBSTACLES)
        p0, p1 = batch.get(keys.STATE_POSITION), nxt.get(keys.STATE_POSITION)
        u = torch.rand(4, b, generator=generator, device=mask.device)
        low, high = self.radius_range
        radius = low + (high - low) * u[0]
        reach = self.cover_max * u[1] * radius
        angle = (2.0 * math.pi) * u[2]
        cx = future_position[:, 0] + reach * torch.cos(angle)
        cy = future_position[:, 1] + reach * torch.sin(angle)

        def outside(px: torch.Tensor, py: torch.Tensor, margin: float) -> torch.Tensor:
            return (cx - px).square() + (cy - py).square() >= (radius + margin).square()

        # the UAV at t strictly outside the new zone, as every real state is
        valid = mask & ~nxt.get(STATE_COLLIDED).reshape(b)
        valid &= (p0[:, 0] - cx).square() + (p0[:, 1] - cy).square() > radius.square()
        for goal in goals:
            valid &= outside(goal[:, 0], goal[:, 1], self.goal_clearance)
        slot = torch.minimum((u[3] * m).long(), torch.tensor(m - 1))
        new_zone = torch.stack((cx, cy, radius), -1)  # [B, 3]
        chosen = torch.nn.functional.one_hot(slot, m).bool() & valid.unsqueeze(-1)  # [B, M]
        zones = torch.where(chosen.unsqueeze(-1), new_zone.unsqueeze(1), zones)
        hit = segment_hits_circle(
            p0[:, :1],
            p0[:, 1:2],
            p1[:, :1],
            p1[:, 1:2],
            zones[..., 0],
            zones[..., 1],
            zones[..., 2],
        ).any(-1)
        collided = (valid & hit).unsqueeze(-1)  # [B, 1]: the new zone's collisions
        v = valid.unsqueeze(-1)
        block = 3 * m
        for td, p in ((batch, p0), (nxt, p1)):
            obs = td.get(keys.OBSERVATION)
            feats = zone_features(zones, p[:, 0], p[:, 1])
            obs = torch.cat((obs[:, :-block], torch.where(v, feats, obs[:, -block:])), -1)
            td.set(keys.OBSERVATION, obs)
        batch.set(STATE_OBSTACLES, zones)
        terminated = nxt.get(keys.TERMINATED) | collided
        truncated = nxt.get(keys.TRUNCATED) & ~collided
        reward = torch.where(collided, -1.0, nxt.get(keys.REWARD))
        nxt.set(STATE_COLLIDED, nxt.get(STATE_COLLIDED) | collided)
        nxt.set(keys.SUCCESS, nxt.get(keys.SUCCESS) & ~collided)
        nxt.set(keys.TERMINATED, terminated)
        nxt.set(keys.TRUNCATED, truncated)
        nxt.set(keys.DONE, terminated | truncated)
        nxt.set(keys.REWARD, reward)
        if batch.get(keys.REWARD, None) is not None:
            batch.set(keys.REWARD, reward)
        batch.set(ZONE_RELABELLED, v)
        return batch

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(probability={self.probability}, num_zones={self.num_zones}, "
            f"goal_clearance={self.goal_clearance}, cover_max={self.cover_max}, "
            f"radius_range={self.radius_range})"
        )
