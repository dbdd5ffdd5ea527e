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

``placement="detour"`` teaches the other half, the way around: for a row trained on a hindsight
goal ``g'`` (a position reached at step ``k ≥ t``), the zone is centred on the straight line from
``p_t`` to ``g'`` and sized to stay clear of every step the UAV flew from ``t`` to ``k``; such a
zone exists only where that flight bulged away from the straight line (after a turn, an
exploratory action), and then the stored flight is one that went around a zone blocking the
straight path to its goal, exactly, step by step.

It runs before the goal relabelling rule (:class:`~hermpdqn.data.hindsight.HindsightRelabeller`),
which then sees the rewritten transition as the environment would have written it, and judges
goals on it as on any other (a collision is a goal-independent failure).
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import torch
from tensordict import TensorDictBase

from hermpdqn import keys
from hermpdqn.envs.base import OBSTACLE_RADIUS_RANGE, segment_hits_circle, zone_features

ZonePlacement = Literal["path", "detour"]
ZONE_PLACEMENTS: tuple[str, ...] = get_args(ZonePlacement)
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
        placement: ``"path"`` (a zone on or beside a later position of the flight,
            :meth:`path_zones`) or ``"detour"`` (a zone across the straight line to a hindsight
            goal that the flight there went around, :meth:`detour_zones`; hindsight rows only).
    """

    def __init__(
        self,
        *,
        probability: float,
        num_zones: int,
        goal_clearance: float,
        cover_max: float = 2.0,
        radius_range: tuple[float, float] = OBSTACLE_RADIUS_RANGE,
        placement: ZonePlacement = "path",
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
        if placement not in ZONE_PLACEMENTS:
            raise ValueError(f"placement={placement!r} is not one of {ZONE_PLACEMENTS}")
        low, high = radius_range
        if not 0 < low <= high:
            raise ValueError(f"radius_range={radius_range!r} must satisfy 0 < low <= high")
        self.probability = float(probability)
        self.num_zones = num_zones
        self.goal_clearance = float(goal_clearance)
        self.cover_max = float(cover_max)
        self.radius_range = (float(low), float(high))
        self.placement: ZonePlacement = placement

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

    def path_zones(self, future_position: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """``placement="path"``: [B, 3] zones (cx, cy, r) of the environment's radii centred within
        ``cover_max·r`` of ``future_position`` [B, 2] (``p_j``; see the module docstring)."""
        u = torch.rand(
            3, future_position.shape[0], generator=generator, device=future_position.device
        )
        low, high = self.radius_range
        radius = low + (high - low) * u[0]
        reach = self.cover_max * u[1] * radius
        angle = (2.0 * math.pi) * u[2]
        cx = future_position[:, 0] + reach * torch.cos(angle)
        cy = future_position[:, 1] + reach * torch.sin(angle)
        return torch.stack((cx, cy, radius), -1)

    def detour_zones(
        self, start: torch.Tensor, path: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``placement="detour"``: zones across the straight line to a reached goal that the flight
        there went around.

        ``start`` [B, 2] is the UAV at t, ``path`` [B, L, 2] the positions it reached after each
        step up to the goal step (the last entry is the hindsight goal; shorter paths repeat it).
        The zone is centred on the chord from ``start`` to the goal at a fraction ``U[0.25,
        0.75]`` of it, with the largest radius of the environment's range that keeps it 10 % clear
        of every step of the flight (each step a straight segment, as the collision test reads
        it). Returns the [B, 3] zones and where one exists (the radius reaches the range's
        minimum: the flight bulged around that point; a straight flight has none).
        """
        b = start.shape[0]
        goal = path[:, -1]
        u = 0.25 + 0.5 * torch.rand(b, generator=generator, device=start.device)
        centre = start + u.unsqueeze(-1) * (goal - start)
        points = torch.cat((start.unsqueeze(1), path), 1)  # [B, L + 1, 2]
        a, d = points[:, :-1], points[:, 1:] - points[:, :-1]
        rel = centre.unsqueeze(1) - a
        length2 = (d * d).sum(-1)
        along = torch.where(length2 > 0, (rel * d).sum(-1) / length2.clamp_min(1e-30), 0.0)
        gap = rel - along.clamp(0.0, 1.0).unsqueeze(-1) * d
        clearance = gap.square().sum(-1).min(-1).values.sqrt()  # [B]
        low, high = self.radius_range
        radius = (0.9 * clearance).clamp_max(high)
        return torch.cat((centre, radius.unsqueeze(-1)), -1), radius >= low

    def relabel(
        self,
        batch: TensorDictBase,
        new_zone: torch.Tensor,
        mask: torch.Tensor,
        goals: tuple[torch.Tensor, ...],
        generator: torch.Generator,
    ) -> TensorDictBase:
        """Rewrite the rows of ``batch`` [B] in ``mask`` under the counterfactual zone ``new_zone``
        [B, 3] (``path_zones`` or ``detour_zones``), in place.

        ``goals``: the [B, 2+] goals the row will be trained on (the goal and the next goal,
        after any hindsight choice), kept clear. A row keeps its zones where the new one would
        hold the UAV at t, come near a goal, or where the real step entered a zone.
        """
        nxt = batch.get("next")
        b, m = mask.shape[0], self.num_zones
        zones = batch.get(STATE_OBSTACLES)
        p0, p1 = batch.get(keys.STATE_POSITION), nxt.get(keys.STATE_POSITION)
        cx, cy, radius = new_zone.unbind(-1)
        u = torch.rand(b, generator=generator, device=mask.device)

        def outside(px: torch.Tensor, py: torch.Tensor, margin: float) -> torch.Tensor:
            return (cx - px).square() + (cy - py).square() >= (radius + margin).square()

        # the UAV at t strictly outside the new zone, as every real state is
        valid = mask & ~nxt.get(STATE_COLLIDED).reshape(b)
        valid &= (p0[:, 0] - cx).square() + (p0[:, 1] - cy).square() > radius.square()
        for goal in goals:
            valid &= outside(goal[:, 0], goal[:, 1], self.goal_clearance)
        slot = (u * m).long().clamp_max(m - 1)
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
            f"radius_range={self.radius_range}, placement={self.placement!r})"
        )
