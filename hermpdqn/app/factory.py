"""``make_*`` factories: one line of ``main`` each (TorchRL's sota-implementations style).

Research users swap a part by naming their own class with ``_target_`` in a config file of their
own (``loss._target_``, ``replay._target_``, ``agent.qnet._target_``, ``agent.actor._target_``):
the factories instantiate whatever class is named with the keyword arguments below, so nothing
in hermpdqn needs editing. What each part receives is listed in its factory's docstring.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import subprocess
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType

from hermpdqn.app.collector import ResumableCollector
from hermpdqn.app.config import ConfigError, TrainConfig
from hermpdqn.envs import DirectNavigationEnv

CLASS_KEYS = ("agent.qnet._target_", "agent.actor._target_", "loss._target_", "replay._target_")
"""The keys through which research code names its own classes."""


def locate_class(path: str) -> type:
    """The class at the dotted ``path`` (module, then attributes). Unlike ``hydra.utils.get_class``
    it logs nothing: a bad path is reported once, by :func:`check_classes`."""
    parts = path.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        module_name = ".".join(parts[:cut])
        try:
            obj: Any = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name is not None and not module_name.startswith(err.name):
                raise  # the module exists but an import inside it fails: report that
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr)
        if not isinstance(obj, type):
            raise TypeError(f"{path} is a {type(obj).__name__}, not a class")
        return obj
    raise ModuleNotFoundError(f"no module named {parts[0]!r}")


def check_classes(cfg: TrainConfig) -> None:
    """Import every class the config names, before anything is built; a path that does not
    import is one :class:`ConfigError` line naming the key and the import's own error."""
    for key in CLASS_KEYS:
        node: Any = cfg
        for part in key.split(".")[:-1]:
            node = getattr(node, part) if not isinstance(node, dict) else node[part]
        path = node["_target_"] if isinstance(node, dict) else node._target_
        try:
            locate_class(str(path))
        except Exception as err:  # anything the user's module raises on import
            raise ConfigError(
                f"invalid config value {key}={path!r}: must name an importable class "
                f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
            ) from None


def make_env(cfg: TrainConfig, *, num_envs: int, training: bool) -> EnvBase:
    """The batched navigation env of ``cfg.env``; the evaluation horizon when ``training`` is False."""
    common: dict[str, Any] = {
        "num_envs": num_envs,
        "device": cfg.device,
        "negative_acceleration": cfg.env.negative_acceleration,
        "out_of_bounds_terminates": cfg.env.out_of_bounds_terminates,
        "max_steps": cfg.env.max_steps if training else cfg.env.eval_max_steps,
        # The step-fraction feature keeps the training scale in a longer evaluation horizon.
        "time_scale": cfg.env.max_steps,
        "obstacles": cfg.env.obstacles,
    }
    if cfg.env.name == "direct":
        return DirectNavigationEnv(**common)
    from hermpdqn.envs import MultiRelayNavigationEnv, RelayNavigationEnv

    relay = {"goal_switching": cfg.env.goal_switching, "catch_far_hovers": cfg.env.catch_far_hovers}
    if cfg.env.name == "relay_multi":
        return MultiRelayNavigationEnv(**common, **relay, pairs=cfg.env.pairs)
    return RelayNavigationEnv(**common, **relay)


def make_replay(cfg: TrainConfig, env: EnvBase) -> Any:
    """The replay buffer named by ``replay._target_``.

    It receives ``capacity, strategy, k, batch_size, seed`` from the config and
    ``compute_reward, successes_terminate, goal_switching`` from the environment (with goal
    switching also ``gsm_subgoal`` from the config and the env's ``catch_radius`` and
    ``stage_key``, and ``delivery_bootstrap`` (with ``"all"`` also the env's ``advance_pair``)
    where the config sets it other than ``"real"``;
    ``failures_under_every_goal=True`` where the config sets it; with
    ``replay.hindsight_zones`` also ``hindsight_zones``, the env's ``obstacles`` and
    ``zone_clearance``, and ``zone_placement`` unless it is ``"path"``), and must offer
    ``extend_trajectories(batch)``, ``sample(batch_size)``, ``__len__``, ``state_dict`` and
    ``load_state_dict`` like :class:`hermpdqn.data.HindsightReplayBuffer`; where it also offers
    ``sample_minibatches(batch_size, n)``, the trainer draws an episode's n minibatches with one
    call of it.
    """
    cls = locate_class(cfg.replay._target_)
    goal_switching = bool(getattr(env, "goal_switching", False))
    # The GSM-only arguments go only to GSM runs, so a user's buffer for the direct task need
    # not know them.
    gsm = (
        {
            "gsm_subgoal": cfg.replay.gsm_subgoal,
            "catch_radius": float(env.catch_radius),
            "stage_key": tuple(env.stage_key),
        }
        if goal_switching
        else {}
    )
    if cfg.replay.failures_under_every_goal:  # only when asked: a user's buffer need not know it
        gsm["failures_under_every_goal"] = True
    if goal_switching and cfg.replay.delivery_bootstrap != "real":  # likewise
        gsm["delivery_bootstrap"] = cfg.replay.delivery_bootstrap
        if cfg.replay.delivery_bootstrap == "all":
            gsm["advance_pair"] = env.advance_pair
    if cfg.replay.hindsight_zones:  # likewise
        gsm["hindsight_zones"] = float(cfg.replay.hindsight_zones)
        gsm["obstacles"] = int(env.obstacles)
        # the env's keep-clear distance around its goals (relay supplies: the catch radius)
        gsm["zone_clearance"] = max(float(env.goal_radius), float(getattr(env, "catch_radius", 0)))
        if cfg.replay.hindsight_zones_placement != "path":
            gsm["zone_placement"] = cfg.replay.hindsight_zones_placement
    return cls(
        capacity=cfg.replay.capacity,
        compute_reward=env.compute_reward,
        strategy=cfg.replay.strategy,
        k=cfg.replay.k,
        successes_terminate=env.successes_terminate,
        goal_switching=goal_switching,
        batch_size=cfg.optim.batch_size,
        seed=cfg.seed + 1,
        **gsm,
    )


def make_collector(cfg: TrainConfig, env: EnvBase, policy: Any) -> ResumableCollector:
    """A TorchRL Collector over the batched env, ``steps_per_batch`` steps of every env per batch."""
    return ResumableCollector(
        env,
        policy,
        frames_per_batch=cfg.num_envs * cfg.steps_per_batch,
        total_frames=-1,
        exploration_type=ExplorationType.RANDOM,
        # The policy writes exactly the env's action keys; nothing to register.
        auto_register_policy_transforms=False,
        trust_policy=True,
        # Policy, env and storage on the env's device: with any of them left unset the collector
        # re-casts the whole step TensorDict (.to) every step, a no-op that costs time.
        env_device=env.device,
        policy_device=env.device,
        storing_device=env.device,
        # The replay buffer copies what it keeps (extend_trajectories stages copies), so the
        # collector may hand out the same TensorDict each time instead of cloning it.
        return_same_td=True,
        # The buffer finds episode boundaries per env from the done flags (EpisodeStaging), so
        # the collector's ("collector", "traj_ids") bookkeeping is not needed.
        track_traj_ids=False,
    )


def code_commit() -> str:
    """Short commit of the checkout that holds this package (the default draw tag); for an
    installed copy outside a git checkout, ``v<version>``."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        out = None
    if out is not None and out.returncode == 0 and out.stdout.strip():
        return out.stdout.strip()
    return f"v{package_versions()['hermpdqn']}"


def package_versions() -> dict[str, str]:
    """Versions of the packages that determine a run's numbers (stored in checkpoints)."""
    out = {"torch": str(torch.__version__)}
    for name in ("hermpdqn", "torchrl", "tensordict", "hydra-core", "gymnasium", "numpy"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
