"""The relay navigation task (paper §3.3, §5.2, Figure 2): catch the supply, carry it to the target."""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Unbounded

from hermpdqn import keys
from hermpdqn.envs.base import (
    TARGET_HALF_WIDTH,
    NavigationEnvBase,
    _columns,
    any_true,
    as_float,
    reached_xy,
    uav_kinematics,
)

__all__ = ["CATCH_RADIUS", "RelayNavigationEnv"]

CATCH_RADIUS: float = 0.09
"""A CATCH attaches the supply when the UAV is within this distance of it (original code)."""


def _blend(on: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a`` where the float 0/1 mask ``on`` is 1, else ``b`` — exactly (a·1 + b·0 = a).

    Arithmetic instead of ``torch.where``, which is several times slower over random masks on
    CPU. Exact for finite values, which all state values are.
    """
    return a * on + b * (1.0 - on)


class RelayNavigationEnv(NavigationEnvBase):
    """Batched relay navigation: catch the supply, then bring it within 0.06 of the target centre.

    Actions (paper §3.3): MOVE = 0 (slot 0, acceleration), TURN = 1 (slot 1, angle), CATCH = 2
    (no parameter). A CATCH within ``CATCH_RADIUS`` = 0.09 of the supply attaches it (the UAV
    hovers on that step); from then on the supply moves with the UAV (its position *is* the
    UAV's). A CATCH far from the supply leaves it alone and the UAV advances one step with its
    current speed and heading (paper §3.3), or hovers with ``catch_far_hovers=True`` (original
    code). A CATCH while carrying is a no-op hover. Reward (eq. 7): 0 when the supply ends the
    step within ``goal_radius`` = 0.06 of the target centre (success; terminates), −1
    otherwise; picking the supply up gives no reward.

    Observation ``[x, y, v, cos θ, sin θ, carrying, t / time_scale]`` (goal-independent; the
    supply and target positions reach the agent through the goal keys).

    Goals (paper §4.2): with ``goal_switching=True`` (GSM), before the catch achieved = UAV
    position and desired = supply; after it achieved = supply (= UAV position) and desired =
    target. With ``goal_switching=False`` (conventional HER) achieved = supply, desired =
    target throughout. The stage of a transition is ``stage_key`` = ``("state", "carrying")``
    at t and t+1 (0: fetch the supply, 1: deliver it); the hindsight replay reads the stage
    through that key, for this task and for :class:`~hermpdqn.envs.MultiRelayNavigationEnv`.

    Args:
        num_envs: number of UAVs simulated in parallel (the env's batch size).
        device: torch device of all state and outputs.
        goal_switching: the goal rule above (the paper's GSM; ``False`` for plain HER).
        catch_far_hovers: a CATCH far from the supply hovers (original code) instead of
            advancing (paper text, default).
        negative_acceleration: MOVE maps c ∈ [-1, 1] to Δa = 0.5·c (paper and original relay
            code) or to 0.5·clip(c, 0, 1) (``False``; the original direct task's rule).
        out_of_bounds_terminates: leaving the square [-1, 1]² ends the episode (paper §5,
            default) or is allowed (``False``: the original relay code has no boundary).
        max_steps: episode length limit; reaching it sets ``truncated``.
        time_scale: the step-fraction feature is ``t / time_scale`` (default ``max_steps``; an
            evaluation env with a longer horizon keeps the training value).
        obstacles: number of circular no-fly zones (0: the paper's task; see
            :class:`~hermpdqn.envs.base.NavigationEnvBase`).
        seed: seed of the env's ``torch.Generator`` (``None``: non-deterministic).
    """

    num_actions: ClassVar[int] = 3
    obs_dim: ClassVar[int] = 7
    action_param_slots: ClassVar[tuple[tuple[int, ...], ...]] = ((0,), (1,), ())
    goal_radius: ClassVar[float] = 0.06
    catch_radius: ClassVar[float] = CATCH_RADIUS
    stage_key: ClassVar[tuple[str, str]] = ("state", "carrying")
    """The goal-switching stage (even: fetch a supply, odd: carry it), for the hindsight replay."""

    def __init__(
        self,
        num_envs: int = 1,
        device: torch.device | str = "cpu",
        *,
        goal_switching: bool = True,
        catch_far_hovers: bool = False,
        negative_acceleration: bool = True,
        out_of_bounds_terminates: bool = True,
        max_steps: int = 100,
        time_scale: int | None = None,
        obstacles: int = 0,
        seed: int | None = None,
    ) -> None:
        self.goal_switching = bool(goal_switching)
        self.catch_far_hovers = bool(catch_far_hovers)
        super().__init__(
            num_envs,
            device,
            negative_acceleration=negative_acceleration,
            out_of_bounds_terminates=out_of_bounds_terminates,
            max_steps=max_steps,
            time_scale=time_scale,
            obstacles=obstacles,
            seed=seed,
        )

    def _extra_repr_options(self) -> str:
        return (
            f"goal_switching={self.goal_switching}, catch_far_hovers={self.catch_far_hovers}, "
            + super()._extra_repr_options()
        )

    def _state_specs(self, n: int) -> dict[str, Any]:
        specs = super()._state_specs(n)
        # A carried supply leaves [-0.9, 0.9]² with the UAV, hence unbounded.
        specs["supply"] = Unbounded(shape=(n, 2), dtype=torch.float32, device=self.device)
        specs["carrying"] = Binary(n=1, shape=(n, 1), dtype=torch.bool, device=self.device)
        return specs

    def _draw_initial_state(self, k: int) -> dict[str, torch.Tensor]:
        """Base draws plus a supply ~ U([-0.9, 0.9]²), re-drawn while within 0.06 of the target."""
        s = super()._draw_initial_state(k)
        s["sx"], s["sy"] = self._draw_supply(s["tx"], s["ty"])
        s["carry"] = torch.zeros((k,), dtype=torch.float32, device=self.device)
        return s

    def _draw_supply(self, tx: torch.Tensor, ty: torch.Tensor) -> torch.Tensor:
        """``[2, k]`` supplies ~ U([-0.9, 0.9]²), each re-drawn while within 0.06 of its target."""
        k = tx.shape[0]
        supply = self._uniform((2, k), -TARGET_HALF_WIDTH, TARGET_HALF_WIDTH)
        too_close = reached_xy(supply[0], supply[1], tx, ty, self.goal_radius)
        while any_true(too_close):  # rejection sampling: exact uniform on the allowed set
            redraw = self._uniform((2, k), -TARGET_HALF_WIDTH, TARGET_HALF_WIDTH)
            supply = torch.where(too_close, redraw, supply)
            too_close = too_close & reached_xy(supply[0], supply[1], tx, ty, self.goal_radius)
        return supply

    def _keep_clear(
        self, s: dict[str, torch.Tensor]
    ) -> list[tuple[torch.Tensor, torch.Tensor, float]]:
        return [*super()._keep_clear(s), (s["sx"], s["sy"], self.catch_radius)]

    def _output(self, s: dict[str, torch.Tensor], success: torch.Tensor) -> dict[str, Any]:
        state = self._base_state(s)
        carry = s["carry"]
        supply = _columns((s["sx"], s["sy"]))
        state["supply"] = supply
        state["carrying"] = (carry > 0.5).unsqueeze(-1)
        observation = _columns(
            (s["x"], s["y"], s["v"], s["cos"], s["sin"], carry, s["t"] * (1.0 / self.time_scale))
        )
        if self.goal_switching:
            # A carried supply sits exactly on the UAV, so the achieved goal is the UAV
            # position in both stages; the desired goal switches from supply to target.
            achieved = state["position"]
            desired = _columns((_blend(carry, s["tx"], s["sx"]), _blend(carry, s["ty"], s["sy"])))
        else:
            achieved, desired = supply, state["target"]
        return {
            "observation": observation,
            "achieved_goal": achieved,
            "desired_goal": desired,
            "success": success,
            "state": state,
        }

    def _state_views(self, s: dict[str, torch.Tensor]) -> dict[Any, torch.Tensor]:
        views = super()._state_views(s)
        if not self.goal_switching:
            views["desired_goal"] = s["target"]
        return views

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action_type, params = self._validate_action(tensordict)
        s = self._s
        x0, y0 = s["x"], s["y"]
        delivered = self._fly(action_type, params)
        return self._finish_step(
            self._on_delivery(delivered), self._left_arena(), self._collided(x0, y0)
        )

    def _on_delivery(self, delivered: torch.Tensor) -> torch.Tensor:
        """The episode's success, given where the carried supply reached its target: here every
        delivery (the multi-stage task moves on to the next pair instead, but for the last)."""
        return delivered

    def _fly(self, action_type: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """Apply one action to the state (eq. 5, the catch); ``[N]`` True where the supply now
        lies within ``goal_radius`` of the target."""
        accel, turn = self._move_and_turn(action_type, params)
        s = self._s
        is_catch = action_type == keys.CATCH
        # "Near" is judged before the move, where the UAV performs the CATCH.
        near = reached_xy(s["x"], s["y"], s["sx"], s["sy"], self.catch_radius)
        catches = is_catch & near
        hovers = is_catch if self.catch_far_hovers else catches
        s["x"], s["y"], s["v"], s["h"], s["cos"], s["sin"] = uav_kinematics(
            s["x"], s["y"], s["v"], s["h"], accel, turn, advances=~hovers
        )
        carry = torch.maximum(s["carry"], as_float(catches))
        s["carry"] = carry
        # The carried supply moves with the UAV (snapped onto it at the catch).
        s["sx"] = _blend(carry, s["x"], s["sx"])
        s["sy"] = _blend(carry, s["y"], s["sy"])
        return reached_xy(s["sx"], s["sy"], s["tx"], s["ty"], self.goal_radius)
