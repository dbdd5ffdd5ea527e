"""Shared machinery of the two UAV navigation tasks: constants, eq. 5 kinematics, specs, resets.

The paper (§3.1, eq. 5) models the UAV as a point in the plane with speed ``v`` and heading
``θ``; an action first changes ``v`` (MOVE) or ``θ`` (TURN) and then the UAV advances one time
step. The original implementation fills in the constants the paper leaves out (time step,
scales, radii, sampling); they are the module constants below.

Everything is a batch of ``num_envs`` independent UAVs held in torch tensors on the env; a step
is a fixed handful of elementwise torch ops over the batch, with no Python loop over
environments. The state is kept as one contiguous ``[N]`` tensor per scalar (x, y, v, θ, ...)
because elementwise ops and masked selects over ``[N, 2]`` column pairs are several times
slower on CPU; the ``[N, k]`` outputs are assembled once per step. Subclasses
(:class:`~hermpdqn.envs.DirectNavigationEnv`, :class:`~hermpdqn.envs.RelayNavigationEnv`) add
their task state, goal rule and observation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from hermpdqn import keys

__all__ = [
    "ACCEL_SCALE",
    "ARENA_HALF_WIDTH",
    "DT",
    "MAX_OBSTACLES",
    "OBSTACLE_RADIUS_RANGE",
    "TARGET_HALF_WIDTH",
    "TURN_SCALE",
    "NavigationEnvBase",
    "reached_xy",
    "segment_hits_circle",
    "uav_kinematics",
    "zone_features",
]

DT: float = 0.005
"""Time step Δt of eq. 5 (original implementation)."""
ACCEL_SCALE: float = 0.5
"""Speed change of a MOVE with parameter c = 1."""
TURN_SCALE: float = math.pi / 2
"""Heading change (rad) of a TURN with parameter c = 1."""
ARENA_HALF_WIDTH: float = 1.0
"""The arena is the square [-1, 1]² (1 unit = 1 km; the paper's 2 km × 2 km)."""
TARGET_HALF_WIDTH: float = 0.9
"""Target centres (and relay supplies) are drawn from U([-0.9, 0.9]²)."""
TWO_PI: float = 2.0 * math.pi
OBSTACLE_RADIUS_RANGE: tuple[float, float] = (0.05, 0.15)
"""Radii of the circular no-fly zones are drawn from U[0.05, 0.15] (our choice: the paper only
names obstacles as future work)."""
START_CLEARANCE: float = 0.05
"""An obstacle's edge stays at least this far from the UAV's start."""
MAX_OBSTACLES: int = 8
"""Most no-fly zones an env may hold (the observation grows by 3 features per zone)."""


def reached_xy(
    ax: torch.Tensor, ay: torch.Tensor, dx: torch.Tensor, dy: torch.Tensor, radius: float
) -> torch.Tensor:
    """``‖(ax, ay) − (dx, dy)‖ < radius``, elementwise, bool.

    The single goal-reaching test of the package: the env's success flag (eqs. 6, 7) and
    ``compute_reward`` (which the hindsight replay calls) both use it, so a stored reward and a
    recomputed one agree bit for bit. Squared distances avoid a square root.
    """
    ex = ax - dx
    ey = ay - dy
    # separate multiply and add kernels (in place on the temporaries): never fused into an
    # FMA, so every caller gets the same rounding whatever the memory layout
    return ex.mul_(ex).add_(ey.mul_(ey)) < radius * radius


def uav_kinematics(
    x: torch.Tensor,
    y: torch.Tensor,
    speed: torch.Tensor,
    heading: torch.Tensor,
    accel: torch.Tensor,
    turn: torch.Tensor,
    advances: torch.Tensor | None = None,
) -> tuple[torch.Tensor, ...]:
    """One step of the paper's eq. 5 with the original's explicit time step, elementwise.

    ``θ' = (θ + Δθ) mod 2π``, ``v' = v + Δa``, ``x' = x + Δt·v'·cos θ'``, ``y' = y + Δt·v'·sin θ'``.

    Args:
        x, y: UAV positions.
        speed: speeds (no maximum speed exists in the original).
        heading: headings in radians.
        accel: speed change Δa (already scaled and masked to MOVE steps).
        turn: heading change Δθ in radians (already scaled and masked to TURN steps).
        advances: optional bool mask; where False the UAV keeps its position (a hovering CATCH
            in the relay task). ``None`` means every UAV advances.

    Returns:
        ``(x', y', v', θ', cos θ', sin θ')``, new tensors (the cosines are returned because the
        observation needs them too); the inputs are not modified.
    """
    # In-place ops on fresh temporaries: the step is bound by memory traffic, not arithmetic.
    new_heading = heading + turn
    # θ mod 2π as θ − 2π·floor(θ / 2π), fewer kernel passes than torch.remainder. A true division
    # (not a multiply by 1/2π, which can round θ just below 2π up to a quotient of 1) keeps the
    # result in [0, 2π].
    new_heading.sub_(torch.floor(new_heading / TWO_PI).mul_(TWO_PI))
    new_speed = speed + accel
    step = new_speed * DT
    if advances is not None:
        step.mul_(as_float(advances))
    cos_h = torch.cos(new_heading)
    sin_h = torch.sin(new_heading)
    new_x = (cos_h * step).add_(x)
    new_y = (sin_h * step).add_(y)
    return new_x, new_y, new_speed, new_heading, cos_h, sin_h


def segment_hits_circle(
    x0: torch.Tensor,
    y0: torch.Tensor,
    x1: torch.Tensor,
    y1: torch.Tensor,
    cx: torch.Tensor,
    cy: torch.Tensor,
    radius: torch.Tensor,
) -> torch.Tensor:
    """Whether the straight step from ``(x0, y0)`` to ``(x1, y1)`` enters the open disc of
    ``radius`` around ``(cx, cy)``, elementwise (broadcasting), bool.

    The closest point of the segment to the centre is ``p0 + u·(p1 − p0)`` with ``u`` the
    projection clamped to [0, 1]; the step enters the disc when that point lies strictly inside
    it. A whole step is tested, not only its end, so a fast UAV cannot pass through a zone
    between two steps.
    """
    dx, dy = x1 - x0, y1 - y0
    ex, ey = cx - x0, cy - y0
    length2 = dx * dx + dy * dy
    # a hovering step (zero length) is tested at its position: u = 0
    u = torch.where(length2 > 0, (ex * dx + ey * dy) / length2.clamp_min(1e-30), 0.0)
    u = u.clamp(0.0, 1.0)
    gx, gy = ex - u * dx, ey - u * dy
    return gx * gx + gy * gy < radius * radius


def zone_features(zones: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``[n, 3·M]``: ``(cx − x, cy − y, r)`` of every zone of ``zones`` [n, M, 3] relative to the
    UAVs at ``(x, y)`` [n], nearest centre first: the zone block of the observation.

    The one place this block is computed: the environments' observations and the hindsight
    zones of the replay (:mod:`hermpdqn.data.zones`) both call it.
    """
    dx = zones[..., 0] - x.unsqueeze(-1)
    dy = zones[..., 1] - y.unsqueeze(-1)
    order = (dx * dx + dy * dy).argsort(-1)
    feats = torch.stack((dx, dy, zones[..., 2]), -1)  # [n, M, 3]
    feats = feats.gather(1, order.unsqueeze(-1).expand_as(feats))
    return feats.reshape(feats.shape[0], -1)


_FALSE_AFTER_RESET = frozenset({"done", "terminated", "truncated", "success"})


def as_float(mask: torch.Tensor) -> torch.Tensor:
    """A bool tensor as float32 0/1, through a uint8 view (``bool.to(float)`` is a slower kernel on CPU)."""
    return mask.view(torch.uint8).to(torch.float32)


def any_true(mask: torch.Tensor) -> bool:
    """``bool(mask.any())`` through a uint8 view (the bool ``any`` kernel is slower on CPU)."""
    return bool(mask.view(torch.uint8).max())


def _columns(cols: Sequence[torch.Tensor]) -> torch.Tensor:
    """``k`` ``[N]`` tensors as the columns of an ``[N, k]`` float32 tensor (a transposed view).

    The data lie row-major in a ``[k, N]`` block (one contiguous copy per column), and the
    result is its transpose: an ``[N, k]`` tensor with strides ``(1, N)``. Making it
    contiguous would cost 5-10x more on CPU (column-wise scatter), and every consumer (matmul,
    ``torch.cat``, stacking in collectors and buffers) takes strided input; use ``reshape``
    rather than ``view`` on these outputs.
    """
    return torch.stack(tuple(cols), 0).t()


def _index_copy_rows(old: torch.Tensor, index: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``old`` with rows ``index`` replaced by ``rows``, out of place, keeping ``old``'s layout.

    For the transposed ``[N, k]`` outputs of :func:`_columns` the copy is done on the
    contiguous ``[k, N]`` block: ``index_copy`` along a strided dim is much slower.
    """
    if old.dim() == 2 and not old.is_contiguous() and old.t().is_contiguous():
        return old.t().index_copy(1, index, rows.t()).t()
    return old.index_copy(0, index, rows)


class NavigationEnvBase(EnvBase):
    """Batched parameterized-action UAV navigation (paper §3), base of the direct and relay tasks.

    Action (composite under ``"action"``): ``("action", "action_type")`` an int64 Categorical
    over ``num_actions`` (MOVE = 0, TURN = 1, CATCH = 2 in the relay task) and
    ``("action", "action_params")`` a float ``[N, 2]`` tensor in [-1, 1] (slot 0 = MOVE's
    acceleration, slot 1 = TURN's angle; only the chosen action's slot is read). Parameters
    outside [-1, 1] (±inf included) are clipped to it; a NaN parameter, a wrong shape or dtype,
    or an action type out of range raises :class:`ValueError` before any state changes.

    Output: ``"observation"`` (goal-independent features), ``"achieved_goal"``,
    ``"desired_goal"``, raw physical ``("state", ...)`` entries, ``"reward"`` (eqs. 6, 7),
    ``"success"``, ``"terminated"`` (success or, where enabled, leaving the arena),
    ``"truncated"`` (step limit, never together with ``terminated``) and ``"done"``.

    The env counts its own steps (``t / max_steps`` is an observation feature), so no
    ``StepCounter`` transform is needed. Output tensors are never modified by the env after
    they are returned; treat them as read-only (the target tensor, for one, is shared by all
    steps of an episode). The ``[N, k]`` outputs are transposed views of ``[k, N]`` blocks
    (strides ``(1, N)``, see :func:`_columns`): use ``reshape``, not ``view``, on them.

    ``step_and_maybe_reset`` resets only the finished envs (see :meth:`maybe_reset`); the
    returned ``("next", ...)`` entries keep the final state of a finished episode.

    Obstacles (``obstacles=M``, the paper's §6 future work): M static circular no-fly zones,
    drawn per episode (centres ~ U([-0.9, 0.9]²), radii ~ U[0.05, 0.15], re-drawn while a zone
    comes within ``START_CLEARANCE`` of the start, the goal radius of the target, or the catch
    radius of a supply). A step that enters a zone (:func:`segment_hits_circle` over the whole
    step) ends the episode as a failure: terminated, not a success, whatever goal the step
    is scored on, so the flag is goal-independent and hindsight relabelling stays valid. The
    observation gains ``(cx − x, cy − y, r)`` per zone, nearest centre first (3·M features);
    ``("state", "obstacles")`` holds ``[M, 3]`` (cx, cy, r) and ``("state", "collided")`` says
    whether the step ended in a zone.
    """

    # Interface of docs/interfaces.md; subclasses fill in the task-specific values.
    num_actions: ClassVar[int]
    param_dim: ClassVar[int] = 2
    obs_dim: ClassVar[int]
    goal_dim: ClassVar[int] = 2
    action_param_slots: ClassVar[tuple[tuple[int, ...], ...]]
    goal_radius: ClassVar[float]
    successes_terminate: ClassVar[bool] = True
    max_steps: int = 100
    # State entries that outputs reference directly (views), hence replaced on reset, not
    # written in place; see _reset_state and _state_views.
    _shared_state: ClassVar[frozenset[str]] = frozenset({"v", "h", "target", "obstacles"})

    def __init__(
        self,
        num_envs: int = 1,
        device: torch.device | str = "cpu",
        *,
        negative_acceleration: bool = True,
        out_of_bounds_terminates: bool = True,
        max_steps: int = 100,
        time_scale: int | None = None,
        obstacles: int = 0,
        seed: int | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        if (
            isinstance(obstacles, bool)
            or not isinstance(obstacles, int)
            or not 0 <= obstacles <= MAX_OBSTACLES
        ):
            raise ValueError(
                f"obstacles must be an int in 0..{MAX_OBSTACLES} (no-fly zones), got {obstacles!r}"
            )
        super().__init__(device=torch.device(device), batch_size=torch.Size([num_envs]))
        self.num_envs = num_envs
        self.obstacles = obstacles
        self.obs_dim = self._observation_size()
        self.negative_acceleration = bool(negative_acceleration)
        self.out_of_bounds_terminates = bool(out_of_bounds_terminates)
        self.max_steps = max_steps
        if time_scale is not None and (
            isinstance(time_scale, bool) or not isinstance(time_scale, int) or time_scale < 1
        ):
            raise ValueError(f"time_scale must be a positive int or None, got {time_scale!r}")
        # The step-fraction feature is t / time_scale. It defaults to max_steps; an evaluation
        # env with a longer horizon than training (the original's 200 vs 100) keeps the
        # training scale, so the policy sees the same feature values it was trained on.
        self.time_scale = max_steps if time_scale is None else time_scale
        # Lower clip of MOVE's parameter: -1 (paper: c scaled to [-1, 1], so the UAV may brake
        # and reverse) or 0 (original direct task: v += 0.5·clip(c, 0, 1), speed only grows).
        self._accel_low = -1.0 if self.negative_acceleration else 0.0
        self._generator = torch.Generator(device=self.device)
        self._set_seed(seed)
        self._make_specs()
        # The state: name -> [N] tensor (x, y, v, h, cos, sin, tx, ty, t, + the relay's entries).
        self._s: dict[str, torch.Tensor] = {}
        self._reset_state(None)
        if seed is not None:
            # re-seed after drawing the placeholder state, so that the first reset() of an env
            # built with seed=s equals set_seed(s) followed by reset()
            self._set_seed(seed)

    def _observation_size(self) -> int:
        """Features of this instance's observation: the class's, plus (dx, dy, r) per zone."""
        return type(self).obs_dim + 3 * self.obstacles

    def _extra_repr_options(self) -> str:
        return (
            f"negative_acceleration={self.negative_acceleration}, "
            f"out_of_bounds_terminates={self.out_of_bounds_terminates}, max_steps={self.max_steps}"
            + (f", obstacles={self.obstacles}" if self.obstacles else "")
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_envs={self.num_envs}, device={self.device}, "
            f"{self._extra_repr_options()})"
        )

    # ------------------------------------------------------------------ specs
    def _state_specs(self, n: int) -> dict[str, Any]:
        """Specs of the raw physical entries under ``"state"`` (subclasses add theirs)."""
        device = self.device
        zones: dict[str, Any] = {}
        if self.obstacles:
            zones = {
                "obstacles": Unbounded(
                    shape=(n, self.obstacles, 3), dtype=torch.float32, device=device
                ),
                "collided": Binary(n=1, shape=(n, 1), dtype=torch.bool, device=device),
            }
        return {
            **zones,
            "position": Unbounded(shape=(n, 2), dtype=torch.float32, device=device),
            "speed": Unbounded(shape=(n, 1), dtype=torch.float32, device=device),
            "heading": Bounded(0.0, TWO_PI, shape=(n, 1), dtype=torch.float32, device=device),
            "target": Bounded(
                -TARGET_HALF_WIDTH,
                TARGET_HALF_WIDTH,
                shape=(n, 2),
                dtype=torch.float32,
                device=device,
            ),
        }

    def _make_specs(self) -> None:
        n, device = self.num_envs, self.device
        flag = {"n": 1, "shape": (n, 1), "dtype": torch.bool, "device": device}
        self.action_spec = Composite(
            action=Composite(
                action_type=Categorical(
                    self.num_actions, shape=(n,), dtype=torch.int64, device=device
                ),
                action_params=Bounded(
                    -1.0, 1.0, shape=(n, self.param_dim), dtype=torch.float32, device=device
                ),
                shape=(n,),
                device=device,
            ),
            shape=(n,),
            device=device,
        )
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, self.obs_dim), dtype=torch.float32, device=device),
            achieved_goal=Unbounded(shape=(n, self.goal_dim), dtype=torch.float32, device=device),
            desired_goal=Unbounded(shape=(n, self.goal_dim), dtype=torch.float32, device=device),
            success=Binary(**flag),
            state=Composite(self._state_specs(n), shape=(n,), device=device),
            shape=(n,),
            device=device,
        )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=device)
        self.done_spec = Composite(
            done=Binary(**flag),
            terminated=Binary(**flag),
            truncated=Binary(**flag),
            shape=(n,),
            device=device,
        )

    # ------------------------------------------------------------------ seeding
    def get_state(self) -> dict[str, Any]:
        """The physical state of every UAV and the generator's state (for exact resume).

        Tensors and primitives only, so it round-trips through ``torch.load(weights_only=True)``.
        """
        return {
            "state": {name: value.clone() for name, value in self._s.items()},
            "generator": self._generator.get_state(),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`get_state`."""
        self._s = {name: value.to(self.device) for name, value in state["state"].items()}
        self._generator.set_state(state["generator"])

    def _set_seed(self, seed: int | None) -> None:
        """Seed the env's own ``torch.Generator`` (the global RNG is never used)."""
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))

    # ------------------------------------------------------------------ reward
    @classmethod
    def compute_reward(
        cls,
        achieved_goal: torch.Tensor,
        desired_goal: torch.Tensor,
        radius: float | None = None,
    ) -> torch.Tensor:
        """Goal-reaching reward of eqs. 6–7: 0.0 where ``‖a − d‖ < radius`` else −1.0.

        Vectorised over any (broadcastable) leading dims: ``[..., 2], [..., 2] -> [..., 1]``
        float32. A classmethod, so it works on the class (``DirectNavigationEnv.compute_reward``)
        as well as on an instance; ``radius`` defaults to the class's ``goal_radius``.
        """
        if achieved_goal.shape[-1] != cls.goal_dim or desired_goal.shape[-1] != cls.goal_dim:
            raise ValueError(
                f"goals must end in dim {cls.goal_dim}, got achieved {tuple(achieved_goal.shape)} "
                f"and desired {tuple(desired_goal.shape)}"
            )
        r = cls.goal_radius if radius is None else float(radius)
        hit = reached_xy(
            achieved_goal[..., 0:1],
            achieved_goal[..., 1:2],
            desired_goal[..., 0:1],
            desired_goal[..., 1:2],
            r,
        )
        return hit.to(torch.float32) - 1.0

    # ------------------------------------------------------------------ state
    def _uniform(self, shape: tuple[int, ...], low: float, high: float) -> torch.Tensor:
        out = torch.rand(shape, generator=self._generator, device=self.device, dtype=torch.float32)
        return out.mul_(high - low).add_(low)

    def _draw_initial_state(self, k: int) -> dict[str, torch.Tensor]:
        """Fresh episode starts for ``k`` UAVs (original sampling rules): name -> ``[k]`` tensor.

        Target centre ~ U([-0.9, 0.9]²), UAV position ~ U([-1, 1]²), heading ~ U[0, 2π),
        speed 0, step counter 0 (no minimum start-to-target distance). ``cos``/``sin`` of the
        heading are kept with the state (the step computes them anyway). Subclasses extend.
        """
        target = self._uniform((2, k), -TARGET_HALF_WIDTH, TARGET_HALF_WIDTH)
        position = self._uniform((2, k), -ARENA_HALF_WIDTH, ARENA_HALF_WIDTH)
        # remainder keeps a draw that rounds up to exactly 2π inside [0, 2π)
        heading = torch.remainder(self._uniform((k,), 0.0, TWO_PI), TWO_PI)
        zeros = torch.zeros((k,), dtype=torch.float32, device=self.device)
        return {
            "tx": target[0],
            "ty": target[1],
            # [k, 2] copy of the target for the outputs: it only changes at a reset
            "target": target.t().contiguous(),
            "x": position[0],
            "y": position[1],
            "h": heading,
            "cos": torch.cos(heading),
            "sin": torch.sin(heading),
            "v": zeros,
            "t": zeros.clone(),
        }

    def _keep_clear(
        self, s: dict[str, torch.Tensor]
    ) -> list[tuple[torch.Tensor, torch.Tensor, float]]:
        """Points no obstacle may come near: ``(x [k], y [k], clearance)``, the UAV's start and
        the target here; subclasses add theirs (the relay task's supplies)."""
        return [(s["x"], s["y"], START_CLEARANCE), (s["tx"], s["ty"], self.goal_radius)]

    def _draw_obstacles(self, s: dict[str, torch.Tensor], k: int) -> torch.Tensor:
        """``[k, M, 3]`` no-fly zones (cx, cy, r) for the episodes starting in ``s``.

        Each zone is re-drawn (centre and radius) while its edge comes within the clearance of a
        point of :meth:`_keep_clear`: exact rejection sampling, as for the relay supply.
        """
        clear = self._keep_clear(s)
        low, high = OBSTACLE_RADIUS_RANGE

        def draw() -> torch.Tensor:
            centre = self._uniform((2, k), -TARGET_HALF_WIDTH, TARGET_HALF_WIDTH)
            return torch.cat((centre, self._uniform((1, k), low, high)), 0)

        def blocked(z: torch.Tensor) -> torch.Tensor:
            out = torch.zeros((k,), dtype=torch.bool, device=self.device)
            for px, py, margin in clear:
                out |= (z[0] - px).square() + (z[1] - py).square() < (z[2] + margin).square()
            return out

        zones = []
        for _ in range(self.obstacles):
            z = draw()
            bad = blocked(z)
            while any_true(bad):
                z = torch.where(bad, draw(), z)
                bad = bad & blocked(z)
            zones.append(z)
        return torch.stack(zones, 0).permute(2, 0, 1).contiguous()  # [3, k] x M -> [k, M, 3]

    def _draw_episode(self, k: int) -> dict[str, torch.Tensor]:
        """:meth:`_draw_initial_state` plus, with obstacles, the no-fly zones (drawn last, so an
        env without obstacles draws exactly the random numbers it always did)."""
        s = self._draw_initial_state(k)
        if self.obstacles:
            s["obstacles"] = self._draw_obstacles(s, k)
        return s

    def _reset_state(
        self, mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]] | None:
        """Start new episodes where the ``[N]`` bool ``mask`` is True (all envs if None).

        Only the reset envs draw random numbers and are written, so a partial reset costs in
        proportion to the number of envs reset. State tensors that outputs share
        (``_shared_state``) are replaced, never written in place, since earlier outputs still
        reference them; the others are private to the env and written in place. Returns the
        reset indices and their fresh ``[k]`` state for a partial reset (None for a full one
        or an empty mask).
        """
        if mask is None:
            self._s = self._draw_episode(self.num_envs)
            return None
        index = mask.nonzero().squeeze(-1)
        if index.numel() == 0:
            return None
        fresh = self._draw_episode(index.numel())
        for name, value in self._s.items():
            if name in self._shared_state:
                self._s[name] = value.index_copy(0, index, fresh[name])
            else:
                value.index_copy_(0, index, fresh[name])
        return index, fresh

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        """Start new episodes where ``tensordict["_reset"]`` is True (everywhere if absent)."""
        reset = None if tensordict is None else tensordict.get("_reset", None)
        self._reset_state(None if reset is None else self._reset_mask(reset))
        return TensorDict._new_unsafe(
            self._reset_entries(self._s, self.num_envs),
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset_mask(self, reset: torch.Tensor) -> torch.Tensor:
        """``"_reset"`` as a bool mask [num_envs], validated before anything changes: booleans, or
        integers that are all 0 or 1, of num_envs elements ([N] or [N, 1])."""
        if reset.numel() != self.num_envs or reset.shape[:1] != (self.num_envs,):
            raise ValueError(
                f'"_reset" must have shape [{self.num_envs}] or [{self.num_envs}, 1], '
                f"got {list(reset.shape)}"
            )
        if reset.dtype == torch.bool:
            return reset.reshape(self.num_envs)
        if reset.is_floating_point() or reset.is_complex():
            raise ValueError(f'"_reset" must be boolean (or 0/1 integers), got dtype {reset.dtype}')
        bad = (reset != 0) & (reset != 1)
        if bool(bad.any()):
            raise ValueError(
                f'"_reset" integers must be 0 or 1, got {reset.reshape(-1)[bad.reshape(-1)].tolist()}'
            )
        return reset.reshape(self.num_envs).to(torch.bool)

    def _reset_entries(self, state: dict[str, torch.Tensor], n: int) -> dict[str, Any]:
        """Output entries of ``n`` UAVs at the start of an episode (done flags all False)."""

        def false() -> torch.Tensor:
            # a separate tensor per entry, so an in-place write to one never shows in another
            return torch.zeros((n, 1), dtype=torch.bool, device=self.device)

        out = self._observe(state, false(), false())
        out["done"] = false()
        out["terminated"] = false()
        out["truncated"] = false()
        return out

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Auto-reset of :meth:`step_and_maybe_reset`: new episodes where ``"done"`` is set.

        Same result as ``EnvBase.maybe_reset`` for this env's entries, without its generic
        masked merge of every entry over the whole batch (about a millisecond per call at 16k
        envs): only the ``k`` reset rows are computed and copied in (``index_copy``, out of
        place, so the previous step's ``"next"`` data stay intact). Entries the env does not
        write are left as they are.
        """
        done = tensordict.get(keys.DONE, None)
        if done is None or done.shape != (self.num_envs, 1):
            return super().maybe_reset(tensordict)
        if not any_true(done):
            return tensordict
        index, fresh = self._reset_state(done.reshape(self.num_envs))
        rows = self._reset_entries(fresh, index.numel())
        views = self._state_views(self._s)  # entries that are the (reset) state itself
        copies: dict[int, torch.Tensor] = {}  # entries that share a tensor keep sharing it

        def merge(key: NestedKey, old: torch.Tensor | None, row: torch.Tensor) -> torch.Tensor:
            if key in views:
                return views[key]
            if old is None:
                return self._full_entry(key)
            if key in _FALSE_AFTER_RESET:
                # every done row is being reset and no other row is done (a success is done)
                return torch.zeros_like(old)
            if id(old) not in copies:
                copies[id(old)] = _index_copy_rows(old, index, row)
            return copies[id(old)]

        for key, value in rows.items():
            old = tensordict.get(key, None)
            if isinstance(value, dict):
                entries = {
                    name: merge((key, name), None if old is None else old.get(name, None), row)
                    for name, row in value.items()
                }
                tensordict.set(key, self._state_td(entries))
            else:
                tensordict.set(key, merge(key, old, value))
        return tensordict

    def _state_views(self, s: dict[str, torch.Tensor]) -> dict[NestedKey, torch.Tensor]:
        """Output entries that are (views of) state tensors, by output key (free to rebuild)."""
        return {
            ("state", "speed"): s["v"].unsqueeze(-1),
            ("state", "heading"): s["h"].unsqueeze(-1),
            ("state", "target"): s["target"],
        }

    def _full_entry(self, key: NestedKey) -> torch.Tensor:
        """One entry of the current reset-time output, for inputs that lack it (rare path)."""
        entries = self._reset_entries(self._s, self.num_envs)
        if isinstance(key, tuple):
            return entries[key[0]][key[1]]
        return entries[key]

    # ------------------------------------------------------------------ step
    def _validate_action(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Read and check the action; raise ValueError (state untouched) if it is invalid."""
        action_type = tensordict.get(keys.ACTION_TYPE, None)
        params = tensordict.get(keys.ACTION_PARAMS, None)
        n = self.num_envs
        if action_type is None or params is None:
            raise ValueError(
                f"the step input needs {keys.ACTION_TYPE} and {keys.ACTION_PARAMS}; "
                f"got keys {list(tensordict.keys(True, True))}"
            )
        if (
            action_type.shape != (n,)
            or action_type.dtype.is_floating_point
            or action_type.dtype.is_complex
            or action_type.dtype == torch.bool
        ):
            raise ValueError(
                f"{keys.ACTION_TYPE} must be an integer tensor of shape ({n},), got dtype "
                f"{action_type.dtype} and shape {tuple(action_type.shape)}"
            )
        if params.shape != (n, self.param_dim) or not params.dtype.is_floating_point:
            raise ValueError(
                f"{keys.ACTION_PARAMS} must be a float tensor of shape ({n}, {self.param_dim}), "
                f"got dtype {params.dtype} and shape {tuple(params.shape)}"
            )
        # One host sync for all value checks. A NaN makes the sum NaN (so does inf - inf,
        # which the exact check below then lets through: infinities are clipped).
        low, high = torch.aminmax(action_type)
        suspicious = torch.isnan(params.sum()) | (low < 0) | (high >= self.num_actions)
        if bool(suspicious):
            self._raise_if_invalid(action_type, params)
        return action_type, params.to(torch.float32)

    def _raise_if_invalid(self, action_type: torch.Tensor, params: torch.Tensor) -> None:
        bad_type = (action_type < 0) | (action_type >= self.num_actions)
        if bool(bad_type.any()):
            idx = int(bad_type.nonzero()[0, 0])
            names = ", ".join(
                f"{i}={name}"
                for i, name in enumerate(("MOVE", "TURN", "CATCH")[: self.num_actions])
            )
            raise ValueError(
                f"{keys.ACTION_TYPE} out of range at env {idx}: {int(action_type[idx])}; "
                f"allowed 0..{self.num_actions - 1} ({names})"
            )
        nan_rows = torch.isnan(params).any(-1)
        if bool(nan_rows.any()):
            idx = int(nan_rows.nonzero()[0, 0])
            raise ValueError(
                f"{keys.ACTION_PARAMS} contains NaN at env {idx}: {params[idx].tolist()}; "
                "parameters must be numbers (values outside [-1, 1] are clipped)"
            )

    def _move_and_turn(
        self, action_type: torch.Tensor, params: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Δa and Δθ of eq. 5 for MOVE / TURN steps (zero elsewhere), parameters clipped."""
        # Float weights (scale or 0) multiplied in, instead of torch.where or bool masks: over
        # a random mask both are several times slower on CPU. The weights are polynomials in
        # the action code that are exactly the indicator on the codes 0..K-1 (K <= 3).
        a = action_type.to(torch.float32)
        if self.num_actions == 2:
            move, turn = (1.0 - a) * ACCEL_SCALE, a * TURN_SCALE
        else:
            move = (a - 1.0).mul_(a - 2.0).mul_(0.5 * ACCEL_SCALE)
            turn = (2.0 - a).mul_(a).mul_(TURN_SCALE)
        accel = params[:, 0].clamp(self._accel_low, 1.0).mul_(move)
        return accel, params[:, 1].clamp(-1.0, 1.0).mul_(turn)

    def _left_arena(self) -> torch.Tensor | None:
        """``[N]`` True where the UAV is outside the square, or None where that never ends."""
        if not self.out_of_bounds_terminates:
            return None
        s = self._s
        return torch.maximum(s["x"].abs(), s["y"].abs()) > ARENA_HALF_WIDTH

    def _collided(self, x0: torch.Tensor, y0: torch.Tensor) -> torch.Tensor | None:
        """``[N]`` True where the step from ``(x0, y0)`` to the current position entered a
        no-fly zone; None without obstacles."""
        if not self.obstacles:
            return None
        s = self._s
        zones = s["obstacles"]
        hit = segment_hits_circle(
            x0.unsqueeze(-1),
            y0.unsqueeze(-1),
            s["x"].unsqueeze(-1),
            s["y"].unsqueeze(-1),
            zones[..., 0],
            zones[..., 1],
            zones[..., 2],
        )
        return hit.any(-1)

    def _finish_step(
        self,
        success: torch.Tensor,
        left_arena: torch.Tensor | None,
        collided: torch.Tensor | None = None,
    ) -> TensorDictBase:
        """Advance the step counter and build the step output from the (updated) state.

        A step that enters a no-fly zone is a failure even where it also reaches the goal.
        """
        t = self._s["t"] = self._s["t"] + 1.0
        if collided is not None:
            success = success & ~collided
            left_arena = collided if left_arena is None else left_arena | collided
        terminated = success if left_arena is None else success | left_arena
        # The step limit is a time-out (truncated), never a terminal state.
        truncated = (t >= self.max_steps) & ~terminated
        success = success.unsqueeze(-1)
        out = self._observe(self._s, success, None if collided is None else collided.unsqueeze(-1))
        out["reward"] = as_float(success).sub_(1.0)
        out["terminated"] = terminated.unsqueeze(-1)
        out["truncated"] = truncated.unsqueeze(-1)
        out["done"] = (terminated | truncated).unsqueeze(-1)
        # _new_unsafe skips per-entry validation: every tensor above is built here with the
        # right batch size and device, and this runs once per step of the whole batch.
        return TensorDict._new_unsafe(out, batch_size=self.batch_size, device=self.device)

    @staticmethod
    def _base_state(s: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The raw physical entries common to both tasks (``"state"`` sub-dict) of state ``s``."""
        return {
            "position": _columns((s["x"], s["y"])),
            "speed": s["v"].unsqueeze(-1),
            "heading": s["h"].unsqueeze(-1),
            "target": s["target"],
        }

    def _state_td(self, entries: dict[str, torch.Tensor]) -> TensorDictBase:
        n = next(iter(entries.values())).shape[0]
        return TensorDict._new_unsafe(entries, batch_size=torch.Size([n]), device=self.device)

    def _observe(
        self, s: dict[str, torch.Tensor], success: torch.Tensor, collided: torch.Tensor | None
    ) -> dict[str, Any]:
        """:meth:`_output` plus, with obstacles, the zone features and ``("state", ...)`` entries."""
        out = self._output(s, success)
        if self.obstacles:
            out["observation"] = torch.cat((out["observation"], self._zone_features(s)), -1)
            out["state"]["obstacles"] = s["obstacles"]
            out["state"]["collided"] = collided
        return out

    @staticmethod
    def _zone_features(s: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[n, 3·M]``: (cx − x, cy − y, r) of every zone, nearest centre first."""
        return zone_features(s["obstacles"], s["x"], s["y"])

    def _output(self, s: dict[str, torch.Tensor], success: torch.Tensor) -> dict[str, Any]:
        """Observation, goals, success and raw ``"state"`` of the UAVs in state dict ``s``.

        ``s`` maps names to ``[n]`` tensors (the whole batch, or the rows being reset); the
        ``"state"`` entry is a plain dict here and becomes a TensorDict in the output.
        """
        raise NotImplementedError
