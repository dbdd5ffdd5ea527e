"""The Python API: train, load and evaluate from research code, with the CLI's own configs.

Train (the same composition as ``python -m hermpdqn.train env=relay seed=3``)::

    import hermpdqn

    result = hermpdqn.train_agent(env="relay", algo="hermpdqn", overrides=["seed=3"])
    result.final_eval["success_rate"], result.run_dir

Load a trained policy and act with it (a TensorDictModule: observation and goals in, action
out), evaluate it with the paper's protocol, or act in the gymnasium facade::

    policy = hermpdqn.load_policy(result.run_dir / "policy.pt", device="cpu")
    scores = hermpdqn.evaluate_policy(policy, episodes=1000)
    gym_policy = hermpdqn.GymnasiumPolicy(policy)
    action = gym_policy.predict(observation)  # observation: the facade's Dict observation
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import DictConfig, OmegaConf

CONF_DIR = Path(__file__).resolve().parent / "conf"


def compose_config(
    env: str = "direct", algo: str = "hermpdqn", overrides: Sequence[str] = ()
) -> DictConfig:
    """The training config of ``python -m hermpdqn.train env=ENV algo=ALGO OVERRIDES...``."""
    from hydra import compose, initialize_config_dir

    from hermpdqn.app.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("config", overrides=[f"env={env}", f"algo={algo}", *overrides])


def train_agent(
    env: str = "direct",
    algo: str = "hermpdqn",
    overrides: Sequence[str] = (),
    run_dir: str | os.PathLike[str] | None = None,
) -> Any:
    """Compose the config (:func:`compose_config`), train and evaluate one run.

    ``run_dir``: where its files go (default: ``outputs/<algo>-<task>/seed<k>-<time>``, as the
    CLI). Returns the :class:`~hermpdqn.app.trainer.TrainResult` (``run_dir``, ``final_eval``,
    ``episodes``, ``plots``). Raises :class:`~hermpdqn.app.config.ConfigError` on a bad value.
    """
    from hermpdqn.app.trainer import run_training

    cfg = compose_config(env, algo, overrides)
    if run_dir is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = Path("outputs") / f"{cfg.algo}-{cfg.env.preset}" / f"seed{cfg.seed}-{stamp}"
    return run_training(cfg, run_dir=run_dir, overrides=[f"env={env}", f"algo={algo}", *overrides])


def load_policy(
    path: str | os.PathLike[str],
    *,
    device: str = "cpu",
    networks: str | None = None,
    max_steps: int | None = None,
) -> Any:
    """The greedy policy of a ``policy.pt``, a training checkpoint or a run directory.

    Tensors are mapped to ``device`` on load, so a checkpoint trained on CUDA loads on a CPU
    machine. ``networks``: online, target or average (a training checkpoint holds online and
    target; a policy file the ones it was exported with; default: the run's ``eval.networks``).
    The returned :class:`~hermpdqn.modules.PDQNPolicy` carries the run's config as
    ``policy.config`` (a :class:`~hermpdqn.app.config.TrainConfig`), which
    :func:`evaluate_policy` uses to build the evaluation env; ``max_steps`` changes its horizon.
    Raises :class:`~hermpdqn.app.checkpoint.CheckpointError` naming the file on a bad one.
    """
    from hermpdqn.app import factory
    from hermpdqn.app.agent import Agent
    from hermpdqn.app.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint
    from hermpdqn.app.config import TrainConfig, register_configs, validate

    register_configs()
    file = resolve_checkpoint(path)
    state = load_checkpoint(file, map_location=device)
    try:
        node = OmegaConf.merge(OmegaConf.structured(TrainConfig), state["config"])
    except Exception as err:
        raise CheckpointError(f"{str(file)!r} holds no usable training config ({err})") from None
    node.device = device
    if max_steps is not None:
        node.env.eval_max_steps = max_steps
    cfg = validate(node)
    agent = Agent.from_config(cfg, factory.make_env(cfg, num_envs=1, training=True))
    try:
        if "agent" in state:  # a training checkpoint
            agent.load_state_dict(state["agent"])
            chosen = networks or cfg.eval.networks
            if chosen not in agent.available_networks:
                raise CheckpointError(
                    f"{file} holds the {', '.join(agent.available_networks)} networks, not "
                    f"{chosen!r} (an average is kept only by runs with eval.networks=average)"
                )
            policy = agent.greedy_policy(chosen)
        else:  # a policy file (networks and config only, see Trainer.export_policy)
            agent.load_policy_state_dict(state["policy"])
            chosen = state.get("networks", "online")
            if networks not in (None, chosen):
                raise CheckpointError(
                    f"{file} is a policy file with the {chosen} networks only, not the "
                    f"{networks} ones; evaluate a training checkpoint (checkpoints/last.pt) "
                    "for those"
                )
            policy = agent.policy
    except (KeyError, RuntimeError, ValueError) as err:
        raise CheckpointError(
            f"{str(file)!r} does not fit its own config (networks of another shape, or keys "
            f"missing): {str(err).splitlines()[0]}"
        ) from None
    policy.config = cfg
    policy.networks = chosen
    return policy


def evaluate_policy(
    policy: Any,
    env: Any = None,
    *,
    episodes: int = 1000,
    seed: int | None = None,
    num_envs: int | None = None,
    trajectories: int = 0,
    on_round: Any = None,
) -> dict[str, Any]:
    """The paper's protocol: ``episodes`` greedy episodes; success rate, mean reward, ...

    ``env``: a callable ``num_envs -> EnvBase`` building the evaluation env, or None for the one
    of the policy's own config (``policy.config`` from :func:`load_policy`). ``seed`` and
    ``num_envs`` default to that config's ``eval.seed`` / ``eval.num_envs`` (else 1 000 003 and
    100). ``trajectories``: also return the first episodes' flights (``"trajectories"``).
    ``on_round``: called with the number of episodes scored after each round (a progress
    display such as :class:`hermpdqn.app.progress.EvaluationProgress`).
    """
    from hermpdqn.app import factory
    from hermpdqn.app.evaluation import evaluate_policy as _evaluate

    cfg = getattr(policy, "config", None)
    if env is None:
        if cfg is None:
            raise ValueError(
                "pass env= (a num_envs -> EnvBase callable) for a policy without .config"
            )

        def env(n: int) -> Any:
            return factory.make_env(cfg, num_envs=n, training=False)

    return _evaluate(
        policy,
        env,
        episodes=episodes,
        seed=seed if seed is not None else (cfg.eval.seed if cfg is not None else 1_000_003),
        num_envs=num_envs or (cfg.eval.num_envs if cfg is not None else 100),
        return_trajectories=trajectories,
        on_round=on_round,
    )


class GymnasiumPolicy:
    """A greedy policy acting in the gymnasium facade (``hermpdqn/DirectNavigation-v0``, ...).

    :meth:`predict` takes the facade's Dict observation (``observation``, ``achieved_goal``,
    ``desired_goal``) and returns its Dict action (``action_type``, ``action_params``).
    """

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def predict(self, observation: dict[str, np.ndarray]) -> dict[str, Any]:
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        from hermpdqn import keys

        device = next(iter(self.policy.parameters())).device
        td = TensorDict(
            {
                keys.OBSERVATION: torch.as_tensor(observation["observation"]).float()[None],
                keys.ACHIEVED_GOAL: torch.as_tensor(observation["achieved_goal"]).float()[None],
                keys.DESIRED_GOAL: torch.as_tensor(observation["desired_goal"]).float()[None],
            },
            batch_size=[1],
            device=device,
        )
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.policy(td)
        return {
            "action_type": int(out[keys.ACTION_TYPE][0]),
            "action_params": out[keys.ACTION_PARAMS][0].cpu().numpy().astype(np.float32),
        }
