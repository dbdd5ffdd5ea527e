"""Gymnasium facade over the batched TorchRL navigation envs (one UAV, numpy in and out).

It wraps a ``num_envs=1`` :class:`~hermpdqn.envs.DirectNavigationEnv` /
:class:`~hermpdqn.envs.RelayNavigationEnv`, so the dynamics exist once. Observations follow
the GoalEnv convention (a Dict of ``observation``, ``achieved_goal``, ``desired_goal``); the
action space is ``Dict(action_type=Discrete(K), action_params=Box(-1, 1, (2,)))``, which
TorchRL's ``GymWrapper`` converts (a ``Tuple`` action space would not).

Registered ids (on ``import hermpdqn``): ``hermpdqn/DirectNavigation-v0``,
``hermpdqn/RelayNavigation-v0``, ``hermpdqn/MultiRelayNavigation-v0`` (two supply–target pairs)
and the tasks with three no-fly zones, ``hermpdqn/DirectObstacleNavigation-v0`` and
``hermpdqn/RelayObstacleNavigation-v0``; keyword arguments of ``gymnasium.make`` go to the wrapped
env's constructor (e.g. ``goal_switching=False``, ``max_steps=200``). The wrapped env counts
steps and truncates itself, so no ``TimeLimit`` wrapper is added.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict

from hermpdqn import keys
from hermpdqn.envs.base import NavigationEnvBase
from hermpdqn.envs.direct import DirectNavigationEnv
from hermpdqn.envs.multi_relay import MultiRelayNavigationEnv
from hermpdqn.envs.relay import RelayNavigationEnv

__all__ = [
    "DirectNavigationGymEnv",
    "MultiRelayNavigationGymEnv",
    "NavigationGymEnv",
    "RelayNavigationGymEnv",
]


class NavigationGymEnv(gym.Env):
    """One UAV of a navigation task behind the gymnasium API (a GoalEnv-style Dict observation).

    ``info`` carries ``"is_success"`` (bool) and the raw physical state (``"position"``,
    ``"speed"``, ``"heading"``, ``"target"``, and for the relay task ``"supply"``,
    ``"carrying"``). ``render_mode="rgb_array"`` draws the arena and the flight so far.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}
    env_class: ClassVar[type[NavigationEnvBase]]

    def __init__(self, render_mode: str | None = None, **env_kwargs: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r} not supported; allowed: None, 'rgb_array'"
            )
        self.render_mode = render_mode
        self.env = self.env_class(1, **env_kwargs)
        k, obs_dim, goal_dim = self.env.num_actions, self.env.obs_dim, self.env.goal_dim
        self.action_space = spaces.Dict(
            {
                "action_type": spaces.Discrete(k),
                "action_params": spaces.Box(
                    -1.0, 1.0, shape=(self.env.param_dim,), dtype=np.float32
                ),
            }
        )
        unbounded = {"low": -np.inf, "high": np.inf, "dtype": np.float32}
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(shape=(obs_dim,), **unbounded),
                "achieved_goal": spaces.Box(shape=(goal_dim,), **unbounded),
                "desired_goal": spaces.Box(shape=(goal_dim,), **unbounded),
            }
        )
        self._last: TensorDict | None = None
        self._trail: list[np.ndarray] = []

    # -------------------------------------------------------------- gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        td = self.env.reset()
        self._last = td
        self._trail = [td[keys.STATE_POSITION][0].numpy().copy()]
        return self._obs(td), self._info(td)

    def step(
        self, action: dict[str, Any]
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._last is None:
            raise RuntimeError("call reset() before step()")
        if not isinstance(action, dict) or set(action) != {"action_type", "action_params"}:
            raise ValueError(
                f"action must be a dict with keys 'action_type' and 'action_params', got {action!r}"
            )
        action_type = np.asarray(action["action_type"])
        params = np.asarray(action["action_params"], dtype=np.float32)
        if action_type.shape != () or not np.issubdtype(action_type.dtype, np.integer):
            raise ValueError(
                f"action_type must be an integer scalar, got {action['action_type']!r}"
            )
        if params.shape != (self.env.param_dim,):
            raise ValueError(
                f"action_params must have shape ({self.env.param_dim},), got {params.shape}"
            )
        td = TensorDict(
            {
                "action": {
                    "action_type": torch.tensor([int(action_type)], dtype=torch.int64),
                    "action_params": torch.from_numpy(params.copy()).unsqueeze(0),
                }
            },
            batch_size=[1],
        )
        nxt = self.env.step(td)["next"]
        self._last = nxt
        self._trail.append(nxt[keys.STATE_POSITION][0].numpy().copy())
        return (
            self._obs(nxt),
            float(nxt[keys.REWARD].item()),
            bool(nxt[keys.TERMINATED].item()),
            bool(nxt[keys.TRUNCATED].item()),
            self._info(nxt),
        )

    def compute_reward(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any = None
    ) -> np.ndarray:
        """GoalEnv-style reward: 0.0 / −1.0 per goal pair, shape ``achieved_goal.shape[:-1]``."""
        r = self.env_class.compute_reward(
            torch.as_tensor(np.asarray(achieved_goal, dtype=np.float32)),
            torch.as_tensor(np.asarray(desired_goal, dtype=np.float32)),
        )
        return r.squeeze(-1).numpy()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None or self._last is None:
            return None
        from hermpdqn.plotting import render_frame

        td = self._last
        supply = td.get(keys.STATE_SUPPLY, None)
        zones = td.get(("state", "obstacles"), None)
        return render_frame(
            td[keys.STATE_TARGET][0].numpy(),
            td[keys.STATE_POSITION][0].numpy(),
            float(td[keys.STATE_HEADING].item()),
            target_radius=self.env.goal_radius,
            supply=None if supply is None else supply[0].numpy(),
            trail=np.stack(self._trail[:-1]) if len(self._trail) > 1 else None,
            obstacles=None if zones is None else zones[0].numpy(),
        )

    # -------------------------------------------------------------- helpers
    @staticmethod
    def _obs(td: TensorDict) -> dict[str, np.ndarray]:
        return {
            "observation": td[keys.OBSERVATION][0].numpy().copy(),
            "achieved_goal": td[keys.ACHIEVED_GOAL][0].numpy().copy(),
            "desired_goal": td[keys.DESIRED_GOAL][0].numpy().copy(),
        }

    @staticmethod
    def _info(td: TensorDict) -> dict[str, Any]:
        info: dict[str, Any] = {"is_success": bool(td[keys.SUCCESS].item())}
        for name, value in td["state"].items():
            v = value[0].numpy().copy()
            info[name] = bool(v.item()) if v.dtype == np.bool_ else v
        return info


class DirectNavigationGymEnv(NavigationGymEnv):
    """``hermpdqn/DirectNavigation-v0``: the direct task (MOVE, TURN) for one UAV."""

    env_class = DirectNavigationEnv


class RelayNavigationGymEnv(NavigationGymEnv):
    """``hermpdqn/RelayNavigation-v0``: the relay task (MOVE, TURN, CATCH) for one UAV."""

    env_class = RelayNavigationEnv


class MultiRelayNavigationGymEnv(NavigationGymEnv):
    """``hermpdqn/MultiRelayNavigation-v0``: K supply–target pairs in order for one UAV."""

    env_class = MultiRelayNavigationEnv
