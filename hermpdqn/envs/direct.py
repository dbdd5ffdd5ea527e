"""The direct navigation task (paper §3, §5.1, Figure 1): fly the UAV into the target area."""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase

from hermpdqn.envs.base import NavigationEnvBase, _columns, reached_xy, uav_kinematics

__all__ = ["DirectNavigationEnv"]


class DirectNavigationEnv(NavigationEnvBase):
    """Batched direct navigation: reach the target area (radius 0.1) within ``max_steps``.

    Actions (paper §3.3): MOVE = 0 with an acceleration parameter (slot 0), TURN = 1 with an
    angle parameter (slot 1); after either the UAV advances one step (eq. 5). Reward (eq. 6):
    0 when the UAV ends the step within ``goal_radius`` of the target centre (success; the
    episode terminates), −1 otherwise. Leaving the square [-1, 1]² terminates the episode with
    reward −1 (the paper §5 and the original code agree).

    Observation ``[x, y, v, cos θ, sin θ, t / time_scale]``: goal-independent. The paper's
    ``d_target`` depends on the goal, so the agent derives it from the goal keys instead.
    Goals: achieved = UAV position, desired = target centre.

    Args:
        num_envs: number of UAVs simulated in parallel (the env's batch size).
        device: torch device of all state and outputs.
        negative_acceleration: ``True`` (paper text: c ∈ [-1, 1] maps to Δa = 0.5·c, so MOVE
            can brake and reverse) or ``False`` (original code: Δa = 0.5·clip(c, 0, 1), speed
            only grows).
        out_of_bounds_terminates: whether leaving the arena ends the episode (``True`` in the
            paper and in the original).
        max_steps: episode length limit; reaching it sets ``truncated`` (100 for training; the
            original's evaluation used 200).
        time_scale: the step-fraction feature is ``t / time_scale`` (default ``max_steps``; an
            evaluation env with a longer horizon keeps the training value).
        obstacles: number of circular no-fly zones (0: the paper's task; see
            :class:`~hermpdqn.envs.base.NavigationEnvBase`).
        seed: seed of the env's ``torch.Generator`` (``None``: non-deterministic).
    """

    num_actions: ClassVar[int] = 2
    obs_dim: ClassVar[int] = 6
    action_param_slots: ClassVar[tuple[tuple[int, ...], ...]] = ((0,), (1,))
    goal_radius: ClassVar[float] = 0.1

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

    def _output(self, s: dict[str, torch.Tensor], success: torch.Tensor) -> dict[str, Any]:
        state = self._base_state(s)
        observation = _columns(
            (s["x"], s["y"], s["v"], s["cos"], s["sin"], s["t"] * (1.0 / self.time_scale))
        )
        return {
            "observation": observation,
            "achieved_goal": state["position"],
            "desired_goal": state["target"],
            "success": success,
            "state": state,
        }

    def _state_views(self, s: dict[str, torch.Tensor]) -> dict[Any, torch.Tensor]:
        views = super()._state_views(s)
        views["desired_goal"] = s["target"]
        return views

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action_type, params = self._validate_action(tensordict)
        accel, turn = self._move_and_turn(action_type, params)
        s = self._s
        x0, y0 = s["x"], s["y"]
        s["x"], s["y"], s["v"], s["h"], s["cos"], s["sin"] = uav_kinematics(
            s["x"], s["y"], s["v"], s["h"], accel, turn
        )
        success = reached_xy(s["x"], s["y"], s["tx"], s["ty"], self.goal_radius)
        return self._finish_step(success, self._left_arena(), self._collided(x0, y0))
