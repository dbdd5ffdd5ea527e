"""UAV navigation environments of the paper (§3, §5): batched native TorchRL envs.

- :class:`DirectNavigationEnv` — reach the target area (MOVE, TURN).
- :class:`RelayNavigationEnv` — catch the supply and carry it to the target (MOVE, TURN, CATCH).
- :class:`MultiRelayNavigationEnv` — K supply–target pairs in order (the paper's future work).

Every task takes ``obstacles=M``: M circular no-fly zones that end an episode as a failure.

The gymnasium facade lives in :mod:`hermpdqn.envs.gym_facade` (ids
``hermpdqn/DirectNavigation-v0`` and ``hermpdqn/RelayNavigation-v0``, registered on
``import hermpdqn``).
"""

from __future__ import annotations

from hermpdqn.envs.base import NavigationEnvBase, reached_xy, uav_kinematics
from hermpdqn.envs.direct import DirectNavigationEnv
from hermpdqn.envs.multi_relay import MultiRelayNavigationEnv
from hermpdqn.envs.relay import RelayNavigationEnv

__all__ = [
    "DirectNavigationEnv",
    "MultiRelayNavigationEnv",
    "NavigationEnvBase",
    "RelayNavigationEnv",
    "reached_xy",
    "uav_kinematics",
]
