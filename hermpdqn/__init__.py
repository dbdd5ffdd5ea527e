"""hermpdqn: HER-MPDQN for parameterized-action UAV navigation, as a TorchRL pipeline."""

from __future__ import annotations

__version__ = "0.1.0"


def _register_gymnasium_ids() -> None:
    """Register the gymnasium ids of the two tasks (lazy entry points: torchrl is not imported)."""
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # gymnasium is a dependency, but keep `import hermpdqn` working without
        return
    for env_id, entry_point in (
        ("hermpdqn/DirectNavigation-v0", "hermpdqn.envs.gym_facade:DirectNavigationGymEnv"),
        ("hermpdqn/RelayNavigation-v0", "hermpdqn.envs.gym_facade:RelayNavigationGymEnv"),
    ):
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point)


_register_gymnasium_ids()
