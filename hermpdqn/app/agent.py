"""The agent of a training run: networks, acting policies, loss, update step and their state.

This is glue between the config and the building blocks of :mod:`hermpdqn.modules` and
:mod:`hermpdqn.objectives`; each part is instantiated from the class its ``_target_`` names, so a
user's own Q-network, actor or loss plugs in from their own module. The networks and the
exploration come from :func:`hermpdqn.modules.make_agent`, the one agent builder. What each
receives:

- ``agent.qnet._target_``: ``cls(in_features, param_dim, action_param_slots, hidden_sizes)``,
  an ``nn.Module`` mapping (goal features [*, F], all parameters [*, P]) to Q values [*, K];
- ``agent.actor._target_``: ``cls(in_features, param_dim, hidden_sizes, bound=..., low=...,
  high=...)``, an ``nn.Module`` mapping goal features to all parameters [*, P] in [low, high];
- ``loss._target_``: ``cls(actor, qnet, gamma=..., loss_function=..., clamp_target=...,
  failure_value=...)``, a
  :class:`~hermpdqn.objectives.PDQNLoss`-compatible ``LossModule`` (the update step optimises
  its ``actor_network_params`` and ``qvalue_network_params`` and soft-updates their targets).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import torch
from hydra.utils import get_class
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.envs import EnvBase

from hermpdqn.app.config import COMPILE_MIN_UPDATES, TrainConfig
from hermpdqn.app.graph_key import update_graph_key
from hermpdqn.modules import GoalFeatures, PDQNExploration, PDQNPolicy, feature_fn, make_agent
from hermpdqn.objectives import PDQNUpdater
from hermpdqn.objectives._onednn import onednn_available
from hermpdqn.objectives.cache import cache_folder
from hermpdqn.objectives.graph_cache import GraphCache
from hermpdqn.objectives.lr_schedule import EpisodeLRSchedule
from hermpdqn.objectives.precision import (
    has_large_products,
    resolve_matmul_library,
    resolve_matmul_precision,
)

# The config speaks of the paper's MSE (eq. 13) and Huber; torchrl's loss_function names.
_LOSS_FUNCTIONS = {"mse": "l2", "huber": "smooth_l1"}


def planned_updates(cfg: TrainConfig) -> int:
    """Gradient steps a run plans at most: episodes x U (relay rule: U of a full-length episode)."""
    return cfg.episodes * cfg.optim.updates_for_episode(cfg.env.max_steps)


def should_compile_update(cfg: TrainConfig) -> bool:
    """``optim.compile_update``, with null (auto) resolved by the run's planned updates."""
    if cfg.optim.compile_update is None:
        return planned_updates(cfg) >= COMPILE_MIN_UPDATES
    return bool(cfg.optim.compile_update)


class Agent:
    """Networks, greedy and exploring policies, loss and optimisers of one run.

    Args:
        actor, qnet: the two networks as TensorDictModules.
        exploration: the ε-greedy module (its generator is part of the agent's state).
        loss: the loss module (holds the target networks).
        updater: one gradient step of a sampled batch.
        lr_schedule: sets the updater's learning rates per finished episode (``None``: constant).
    """

    def __init__(
        self,
        actor: TensorDictModule,
        qnet: TensorDictModule,
        exploration: PDQNExploration,
        loss: Any,
        updater: PDQNUpdater,
        lr_schedule: EpisodeLRSchedule | None = None,
    ) -> None:
        self.actor, self.qnet, self.exploration = actor, qnet, exploration
        self.loss, self.updater = loss, updater
        self.lr_schedule = lr_schedule
        # The policies read the goal features the loss trains on, where they are the built-in ones.
        gf = getattr(loss, "goal_features", None)
        self._goal_features = gf if feature_fn(gf) is not None else None
        #: greedy policy (evaluation): goal features -> params -> Q -> argmax
        self.policy = PDQNPolicy(actor, qnet, goal_features=self._goal_features)
        #: acting policy of training: the greedy one followed by ε-greedy exploration
        self.exploration_policy = PDQNPolicy(
            actor, qnet, goal_features=self._goal_features, exploration=exploration
        )

    @classmethod
    def from_config(cls, cfg: TrainConfig, env: EnvBase) -> Agent:
        """Build every part from ``cfg`` for ``env``'s dimensions (seed the global RNG first)."""
        ex = cfg.exploration
        # The config check makes sure of env.obstacles > 0 here (TrainConfig).
        zones = cfg.env.obstacles if cfg.agent.zone_features else 0
        parts = make_agent(
            obs_dim=env.obs_dim,
            num_actions=env.num_actions,
            action_param_slots=env.action_param_slots,
            goal_dim=env.goal_dim,
            param_dim=env.param_dim,
            qnet_kind=get_class(cfg.agent.qnet["_target_"]),
            qnet_kwargs={
                **{k: v for k, v in cfg.agent.qnet.items() if k != "_target_"},
                # only when asked for, so that a Q-network class of one's own need not take it
                **({"layer_norm": True} if cfg.agent.layer_norm else {}),
            },
            hidden_sizes=list(cfg.agent.hidden_sizes),
            actor_network=get_class(cfg.agent.actor["_target_"]),
            actor_kwargs={k: v for k, v in cfg.agent.actor.items() if k != "_target_"},
            bound=cfg.agent.param_bounds,
            eps_init=ex.eps_initial,
            eps_end=ex.eps_final,
            eps_decay_episodes=ex.eps_decay_episodes,
            param_noise=ex.param_noise,
            noise_sigma=ex.noise_sigma,
            seed=cfg.seed + 2,
            zones=zones,
        )
        actor, qnet, exploration = parts.actor, parts.qnet, parts.exploration
        hidden = list(cfg.agent.hidden_sizes)
        loss = get_class(cfg.loss._target_)(
            actor,
            qnet,
            gamma=cfg.loss.gamma,
            loss_function=_LOSS_FUNCTIONS[cfg.loss.loss_function],
            clamp_target=cfg.loss.clamp_target,
            failure_value=-1.0 / (1.0 - cfg.loss.gamma) if cfg.loss.absorbing_failure else None,
            # only when asked for, so that a loss class of one's own need not take it
            **({"goal_features": GoalFeatures(zones=zones)} if zones else {}),
        )
        clip = cfg.optim.max_grad_norm if cfg.optim.max_grad_norm > 0 else None
        fused = PDQNUpdater.fused_supported(loss)
        # The multi-pass Q-network sees K·B rows, the largest batch of any product.
        large = has_large_products(env.num_actions * cfg.optim.batch_size, hidden)
        precision = resolve_matmul_precision(
            cfg.optim.matmul_precision, device=cfg.device, fused=fused, large_products=large
        )
        library = resolve_matmul_library(
            cfg.optim.matmul_library,
            device=cfg.device,
            fused=fused,
            # auto keeps the BLAS in a torch build without oneDNN
            large_products=large and onednn_available(),
        )
        compile_step = should_compile_update(cfg)
        graph_cache = None
        if compile_step and cfg.saved_graphs:
            key = update_graph_key(cfg, matmul_precision=precision, matmul_library=library)
            if key is not None:
                graph_cache = GraphCache(cache_folder() / "graphs", key)
        updater = PDQNUpdater(
            loss,
            actor_lr=cfg.optim.lr_actor,
            qvalue_lr=cfg.optim.lr_qvalue,
            actor_max_grad_norm=clip,
            qvalue_max_grad_norm=clip,
            tau=cfg.optim.tau,
            compile_step=compile_step,
            matmul_precision=precision,
            matmul_library=library,
            steps_per_call=cfg.optim.steps_per_call,
            average_tau=cfg.eval.average_tau if cfg.eval.networks == "average" else None,
            graph_cache=graph_cache,
        )
        schedule = None
        if cfg.optim.lr_schedule != "constant":
            schedule = EpisodeLRSchedule(
                [updater.actor_optim, updater.qvalue_optim],
                cfg.optim.lr_schedule,
                total_episodes=cfg.episodes,
                final_fraction=cfg.optim.lr_final_fraction,
            )
        agent = cls(actor, qnet, exploration, loss, updater, schedule)
        agent.to(torch.device(cfg.device))
        return agent

    def to(self, device: torch.device) -> Agent:
        if device.type != "cpu":
            self.loss.to(device)
            self.policy.to(device)
            self.exploration_policy.to(device)
        return self

    # ------------------------------------------------------------------ training hooks
    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One gradient step (Q loss, actor loss, both optimisers, soft target updates)."""
        return self.updater.step(batch)

    def update_many(self, batches: Sequence[TensorDictBase]) -> TensorDictBase | None:
        """One gradient step per batch, in order (:meth:`PDQNUpdater.step_many`); the last
        step's metrics, None for no batches. The trainer calls this once per episode. A subclass
        that overrides :meth:`update` keeps its own step: its :meth:`update` is called per batch.
        """
        if type(self).update is not Agent.update:
            metrics = None
            for batch in batches:
                metrics = self.update(batch)
            return metrics
        return self.updater.step_many(batches)

    def set_episode(self, episode: int) -> None:
        """Move the per-episode ε (and learning-rate) schedules to ``episode`` finished episodes."""
        self.exploration.set_episode(episode)
        if self.lr_schedule is not None:
            self.lr_schedule.set_episode(episode)

    @property
    def learning_rates(self) -> dict[str, float]:
        """The current learning rates of both optimisers (first param group of each)."""
        return {
            "actor": float(self.updater.actor_optim.param_groups[0]["lr"]),
            "qvalue": float(self.updater.qvalue_optim.param_groups[0]["lr"]),
        }

    @property
    def epsilon(self) -> float:
        return float(self.exploration.eps)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Networks, targets (inside the loss), both optimisers and the exploration state."""
        ex = self.exploration
        return {
            "loss": self.loss.state_dict(),
            "actor_optim": self.updater.actor_optim.state_dict(),
            "qvalue_optim": self.updater.qvalue_optim.state_dict(),
            **(
                {"average": self.updater.average.state_dict()}
                if self.updater.average is not None
                else {}
            ),
            "exploration": {
                "episode": ex.episode,
                "generator": ex.generator.get_state(),
                "ou_state": ex._ou_state,
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.updater.actor_optim.load_state_dict(state["actor_optim"])
        self.updater.qvalue_optim.load_state_dict(state["qvalue_optim"])
        if self.updater.average is not None:
            if "average" not in state:
                raise ValueError(
                    "this checkpoint keeps no average of the weights (trained without "
                    "eval.networks=average); resume it with the eval.networks it was trained with"
                )
            self.updater.average.load_state_dict(state["average"])
        ex = state["exploration"]
        self.set_episode(int(ex["episode"]))
        self.exploration.generator.set_state(ex["generator"])
        self.exploration._ou_state = ex["ou_state"]

    @property
    def available_networks(self) -> tuple[str, ...]:
        """The kinds of weights this agent can act with: online, target and, if kept, average."""
        return ("online", "target") + (("average",) if self.updater.average is not None else ())

    def greedy_policy(self, networks: str = "online") -> PDQNPolicy:
        """The greedy policy acting with the ``online`` networks (:attr:`policy`, live weights),
        or with a snapshot of the ``target`` networks (the Polyak average the soft updates keep)
        or of the evaluation-only ``average`` (``eval.networks=average``)."""
        if networks == "online":
            return self.policy
        return PDQNPolicy(*self._snapshot_networks(networks), goal_features=self._goal_features)

    def _snapshot_networks(self, networks: str) -> tuple[TensorDictModule, TensorDictModule]:
        """Copies of the actor and Q-network carrying the ``target`` or ``average`` weights."""
        if networks == "target":
            sources = []
            for name in ("actor_network", "qvalue_network"):
                target = getattr(self.loss, f"target_{name}_params", None)
                if target is None:
                    raise AttributeError(
                        f"the loss {type(self.loss).__name__} has no target_{name}_params, so "
                        "there are no target networks to act with; use eval.networks=online"
                    )
                sources.append(target.flatten_keys("."))
        elif networks == "average":
            if self.updater.average is None:
                raise ValueError(
                    "no average of the weights was kept: train with eval.networks=average"
                )
            sources = [self.updater.average.params["actor"], self.updater.average.params["qvalue"]]
        else:
            raise ValueError(f"networks must be one of online, target, average, got {networks!r}")
        out = []
        for module, weights in zip((self.actor, self.qnet), sources, strict=True):
            twin = copy.deepcopy(module)
            twin.load_state_dict({k: v.detach().clone() for k, v in weights.items()})
            twin.requires_grad_(False)
            out.append(twin)
        return out[0], out[1]

    def policy_state_dict(self, networks: str = "online") -> dict[str, Any]:
        """The acting networks only (for a small exported policy): online, target or average."""
        if networks == "online":
            actor, qnet = self.actor, self.qnet
        else:
            actor, qnet = self._snapshot_networks(networks)
        return {"actor": actor.state_dict(), "qnet": qnet.state_dict()}

    def load_policy_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`policy_state_dict` (the networks share their weights with the loss)."""
        self.actor.load_state_dict(state["actor"])
        self.qnet.load_state_dict(state["qnet"])
