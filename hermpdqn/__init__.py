"""hermpdqn: HER-MPDQN for parameterized-action UAV navigation, as a TorchRL pipeline."""

from __future__ import annotations

__version__ = "0.1.0"


def _register_gymnasium_ids() -> None:
    """Register the gymnasium ids of the tasks (lazy entry points: torchrl is not imported)."""
    try:
        from gymnasium.envs.registration import register, registry
    except ImportError:  # gymnasium is a dependency, but keep `import hermpdqn` working without
        return
    facade = "hermpdqn.envs.gym_facade"
    zones = {"obstacles": 3}
    for env_id, entry_point, kwargs in (
        ("hermpdqn/DirectNavigation-v0", f"{facade}:DirectNavigationGymEnv", {}),
        ("hermpdqn/RelayNavigation-v0", f"{facade}:RelayNavigationGymEnv", {}),
        ("hermpdqn/MultiRelayNavigation-v0", f"{facade}:MultiRelayNavigationGymEnv", {}),
        ("hermpdqn/DirectObstacleNavigation-v0", f"{facade}:DirectNavigationGymEnv", zones),
        ("hermpdqn/RelayObstacleNavigation-v0", f"{facade}:RelayNavigationGymEnv", zones),
    ):
        if env_id not in registry:
            # gymnasium.make returns the env itself, not wrapped: gymnasium's wrappers do not
            # forward attributes, so GoalEnv code (HER's compute_reward, SB3's check_env) would
            # not reach compute_reward through OrderEnforcing / PassiveEnvChecker. The env
            # enforces the reset-before-step order itself, and passes gymnasium's checker
            # (tests/test_gym_facade.py). Behind other wrappers:
            # env.get_wrapper_attr("compute_reward").
            register(
                id=env_id,
                entry_point=entry_point,
                kwargs=kwargs,
                order_enforce=False,
                disable_env_checker=True,
            )


_register_gymnasium_ids()

# The Python API (hermpdqn.api), loaded on first use so that `import hermpdqn` stays light.
_API = ("compose_config", "train_agent", "load_policy", "evaluate_policy", "GymnasiumPolicy")
__all__ = [*_API, "__version__"]


def __getattr__(name: str) -> object:  # PEP 562
    if name in _API:
        from hermpdqn import api

        return getattr(api, name)
    raise AttributeError(f"module 'hermpdqn' has no attribute {name!r}")
