"""Greedy parameterized-action policy, ε-greedy exploration, and the agent factory.

Policy = goal features -> actor-parameter net -> clamp -> Q-net -> argmax (Figure 4):
``("action", "action_type") = argmax_k Q(s, g, k, x_k)`` written together with all actions'
parameters in ``("action", "action_params")``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.envs.utils import ExplorationType, exploration_type

from hermpdqn import keys
from hermpdqn.modules.goal_features import (
    GoalFeatures,
    feature_fn,
    goal_features,
    goal_features_dim,
)
from hermpdqn.modules.networks import ActorParamNet
from hermpdqn.modules.qnets import MultiPassQNet, SinglePassQNet


def _as_bounds(value: float | Sequence[float] | Tensor, param_dim: int) -> Tensor:
    return torch.as_tensor(value, dtype=torch.float32).expand(param_dim).clone()


class PDQNExploration(TensorDictModuleBase):
    """ε-greedy over parameterized actions (the paper's exploration) plus optional parameter noise.

    With probability ε (per environment row) the action type is drawn uniformly from K and all
    parameters uniformly in [low, high]; otherwise the greedy action is kept and, if
    ``param_noise`` is ``"gaussian"`` or ``"ou"``, noise is added to its parameters (then clamped
    to the bounds). ε follows a per-*episode* linear schedule from ``eps_init`` to ``eps_end``
    over ``eps_decay_episodes`` (relay: 1.0 -> 0.05 over 1000; direct: 0.05 constant); call
    :meth:`set_episode` (or :meth:`step`) once per finished episode. Under any exploration type
    other than RANDOM (e.g. ``ExplorationType.DETERMINISTIC`` at evaluation) it does nothing.

    Why not torchrl's ``EGreedyModule`` / ``AdditiveGaussianModule`` /
    ``OrnsteinUhlenbeckProcessModule``: they draw from the global torch RNG (no generator
    argument in 0.14.1), so a run is reproducible only if nothing else touches that RNG, and they
    anneal per call rather than per episode. Here every draw uses ``generator``.

    Args:
        num_actions: K.
        low, high: parameter bounds [param_dim] (or scalars, with ``param_dim``).
        eps_init, eps_end, eps_decay_episodes: the ε schedule (``eps_decay_episodes=0``: constant
            ``eps_end``).
        param_noise: ``"none"``, ``"gaussian"`` (N(0, σ²)) or ``"ou"`` (Ornstein-Uhlenbeck per
            row, state reset by :meth:`reset_noise` or rows whose ``"is_init"`` is True).
        noise_sigma, ou_theta: noise scale, OU mean reversion.
        generator: torch.Generator for all draws; ``seed`` builds one if not given.
    """

    def __init__(
        self,
        num_actions: int,
        *,
        param_dim: int = 2,
        low: float | Sequence[float] | Tensor = -1.0,
        high: float | Sequence[float] | Tensor = 1.0,
        eps_init: float = 1.0,
        eps_end: float = 0.05,
        eps_decay_episodes: int = 1000,
        param_noise: Literal["none", "gaussian", "ou"] = "none",
        noise_sigma: float = 0.1,
        ou_theta: float = 0.15,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        action_type_key: NestedKey = keys.ACTION_TYPE,
        action_params_key: NestedKey = keys.ACTION_PARAMS,
        is_init_key: NestedKey = "is_init",
    ) -> None:
        super().__init__()
        if num_actions < 1:
            raise ValueError(f"num_actions must be >= 1, got {num_actions}")
        for name, e in (("eps_init", eps_init), ("eps_end", eps_end)):
            if not 0.0 <= e <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {e}")
        if eps_decay_episodes < 0:
            raise ValueError(f"eps_decay_episodes must be >= 0, got {eps_decay_episodes}")
        if param_noise not in ("none", "gaussian", "ou"):
            raise ValueError(f"param_noise must be 'none', 'gaussian' or 'ou', got {param_noise!r}")
        self.num_actions = num_actions
        self.register_buffer("low", _as_bounds(low, param_dim))
        self.register_buffer("high", _as_bounds(high, param_dim))
        if not bool((self.high > self.low).all()):
            raise ValueError(
                f"need high > low, got low={self.low.tolist()}, high={self.high.tolist()}"
            )
        self.eps_init, self.eps_end, self.eps_decay_episodes = eps_init, eps_end, eps_decay_episodes
        self.param_noise, self.noise_sigma, self.ou_theta = param_noise, noise_sigma, ou_theta
        if generator is None:
            generator = torch.Generator()
            generator.manual_seed(seed if seed is not None else torch.initial_seed() % 2**63)
        self.generator = generator
        self.episode = 0
        self.eps = eps_init if eps_decay_episodes > 0 else eps_end
        self._ou_state: Tensor | None = None
        self.is_init_key = is_init_key
        self.in_keys = [action_type_key, action_params_key]
        self.out_keys = [action_type_key, action_params_key]

    def set_episode(self, episode: int) -> float:
        """Set the number of finished episodes; returns the new ε (linear, then constant)."""
        if episode < 0:
            raise ValueError(f"episode must be >= 0, got {episode}")
        self.episode = episode
        if self.eps_decay_episodes == 0:
            self.eps = self.eps_end
        else:
            frac = min(episode / self.eps_decay_episodes, 1.0)
            self.eps = self.eps_init + frac * (self.eps_end - self.eps_init)
        return self.eps

    def step(self, n_episodes: int = 1) -> float:
        """Advance the schedule by ``n_episodes`` finished episodes."""
        return self.set_episode(self.episode + n_episodes)

    def reset_noise(self, mask: Tensor | None = None) -> None:
        """Zero the OU state (all rows, or rows where ``mask`` is True)."""
        if self._ou_state is None:
            return
        if mask is None:
            self._ou_state = None
        else:
            self._ou_state[mask.reshape(self._ou_state.shape[:-1])] = 0.0

    def _rand(self, shape: Sequence[int], like: Tensor) -> Tensor:
        return torch.rand(tuple(shape), generator=self.generator, device=like.device)

    def _randn(self, shape: Sequence[int], like: Tensor) -> Tensor:
        return torch.randn(tuple(shape), generator=self.generator, device=like.device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        a_type: Tensor = tensordict.get(self.in_keys[0])
        params: Tensor = tensordict.get(self.in_keys[1])
        low, high = self.low.to(params.device), self.high.to(params.device)
        if self.param_noise == "gaussian":
            params = params + self.noise_sigma * self._randn(params.shape, params)
        elif self.param_noise == "ou":
            if self._ou_state is None or self._ou_state.shape != params.shape:
                self._ou_state = torch.zeros_like(params)
            if self.is_init_key in tensordict.keys(True):
                self.reset_noise(tensordict.get(self.is_init_key))
            # Euler step of dx = -θ·x dt + σ dW with dt = 1 (one env step).
            self._ou_state = (
                1.0 - self.ou_theta
            ) * self._ou_state + self.noise_sigma * self._randn(params.shape, params)
            params = params + self._ou_state
        if self.param_noise != "none":
            params = torch.maximum(torch.minimum(params, high), low)
        if self.eps > 0.0:
            explore = self._rand(a_type.shape, params) < self.eps
            rand_type = torch.floor(self._rand(a_type.shape, params) * self.num_actions).long()
            rand_type = rand_type.clamp_(max=self.num_actions - 1)
            rand_params = low + (high - low) * self._rand(params.shape, params)
            a_type = torch.where(explore, rand_type, a_type)
            params = torch.where(explore.unsqueeze(-1), rand_params, params)
        tensordict.set(self.out_keys[0], a_type)
        tensordict.set(self.out_keys[1], params)
        return tensordict


def make_actor(
    obs_dim: int,
    *,
    goal_dim: int = 2,
    param_dim: int = 2,
    hidden_sizes: Sequence[int] | str = "direct",
    network: type[nn.Module] = ActorParamNet,
    zones: int = 0,
    **network_kwargs: Any,
) -> TensorDictModule:
    """Actor-parameter network as a TensorDictModule: ``"goal_features"`` -> action params.

    ``zones``: the no-fly zones whose path geometry the goal features carry
    (:class:`GoalFeatures`), which sets the input width. ``network`` is built as
    ``network(in_features, param_dim, hidden_sizes, **network_kwargs)`` (:class:`ActorParamNet`
    takes ``bound``, ``low``, ``high``, ``negative_slope``, ``output_init_std``); a research
    network with that signature plugs in the same way.
    """
    net = network(
        goal_features_dim(obs_dim, goal_dim, zones), param_dim, hidden_sizes, **network_kwargs
    )
    return TensorDictModule(net, in_keys=[keys.GOAL_FEATURES], out_keys=[keys.ACTION_PARAMS])


#: The built-in Q-networks by name: MP-DQN's multi-pass one and P-DQN's single pass.
QNET_KINDS: dict[str, type[nn.Module]] = {"multipass": MultiPassQNet, "singlepass": SinglePassQNet}


def make_qnet(
    obs_dim: int,
    action_param_slots: Sequence[Sequence[int]],
    *,
    goal_dim: int = 2,
    param_dim: int = 2,
    kind: str | type[nn.Module] = "multipass",
    hidden_sizes: Sequence[int] | str = "direct",
    zones: int = 0,
    **network_kwargs: Any,
) -> TensorDictModule:
    """Q-network as a TensorDictModule: goal features + action params -> ``"action_value"``.

    ``zones`` as in :func:`make_actor`. ``kind`` is a name of :data:`QNET_KINDS` or a network
    class, built as ``kind(in_features, param_dim, action_param_slots, hidden_sizes, **network_kwargs)``.
    """
    if isinstance(kind, str):
        if kind not in QNET_KINDS:
            raise ValueError(f"kind must be one of {sorted(QNET_KINDS)}, got {kind!r}")
        kind = QNET_KINDS[kind]
    net = kind(
        goal_features_dim(obs_dim, goal_dim, zones),
        param_dim,
        action_param_slots,
        hidden_sizes,
        **network_kwargs,
    )
    return TensorDictModule(
        net, in_keys=[keys.GOAL_FEATURES, keys.ACTION_PARAMS], out_keys=[keys.ACTION_VALUE]
    )


class PDQNPolicy(TensorDictModuleBase):
    """The greedy parameterized-action policy (Figure 4), optionally followed by exploration.

    goal features -> actor -> clamp to [low, high] -> Q -> argmax: it writes
    ``("action", "action_type") = argmax_k Q(s, g, k, x_k)`` and all actions' parameters in
    ``("action", "action_params")``. The parameters are clamped before the Q-network sees them,
    so the greedy choice is made on the parameters actually executed (an inverting-gradients
    actor may overshoot its bounds slightly). The networks are the TensorDictModules' own
    ``.module``s (weights shared with the loss).

    One module call, not a ``TensorDictSequential`` of goal features, actor, clamp, Q-net and
    argmax: the collector calls the policy at every environment step, and a sequential's
    per-module TensorDict reads, writes and checks cost more than these small networks.

    Args:
        actor, qnet: TensorDictModules whose ``.module`` maps features -> params and
            (features, params) -> Q values.
        goal_features: the features the networks read; ``None`` (default) is the built-in
            :func:`~hermpdqn.modules.goal_features` of (observation, achieved, desired goal).
            A :class:`GoalFeatures` (with ``zones``, say) is called on the three tensors, as
            the loss calls it; any other TensorDictModule writing ``"goal_features"`` (the
            loss's ``goal_features``, say) replaces it.
        low, high: parameter bounds used by the clamp.
        exploration: optional :class:`PDQNExploration` applied after the greedy choice.
    """

    def __init__(
        self,
        actor: TensorDictModule,
        qnet: TensorDictModule,
        *,
        goal_features: TensorDictModuleBase | None = None,
        low: float | Sequence[float] | Tensor = -1.0,
        high: float | Sequence[float] | Tensor = 1.0,
        exploration: PDQNExploration | None = None,
    ) -> None:
        super().__init__()
        self.actor_net = actor.module
        self.qnet_net = qnet.module
        self.goal_features = goal_features
        # Decided once, not per call: the collector calls the policy at every env step.
        self._on_tensors = goal_features is None or feature_fn(goal_features) is not None
        param_dim = int(getattr(actor.module, "param_dim", 1))
        self.register_buffer("low", _as_bounds(low, param_dim))
        self.register_buffer("high", _as_bounds(high, param_dim))
        self.exploration = exploration
        self.in_keys = (
            [keys.OBSERVATION, keys.ACHIEVED_GOAL, keys.DESIRED_GOAL]
            if goal_features is None
            else list(goal_features.in_keys)
        )
        self.out_keys = [keys.ACTION_TYPE, keys.ACTION_PARAMS]

    def _params_and_values(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        if self._on_tensors:
            # On tensors: writing "goal_features" into the collector's TensorDict would store it.
            inputs = [tensordict.get(k) for k in self.in_keys]
            gf = self.goal_features
            features = goal_features(*inputs) if gf is None else gf.module(*inputs)
        else:
            features = self.goal_features(tensordict).get(keys.GOAL_FEATURES)
        params = torch.maximum(torch.minimum(self.actor_net(features), self.high), self.low)
        return params, self.qnet_net(features, params)

    def action_values(self, tensordict: TensorDictBase) -> Tensor:
        """Q(s, k, x_k(s)) [*, K] of every discrete action at the actor's parameters clamped to
        the bounds, with this policy's networks: what its greedy choice maximises (eq. 12). A
        value diagnostic: the maximum at an episode's first step estimates its discounted return."""
        return self._params_and_values(tensordict)[1]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        params, values = self._params_and_values(tensordict)
        action_type = values.argmax(dim=-1)
        tensordict.set(keys.ACTION_TYPE, action_type)
        tensordict.set(keys.ACTION_PARAMS, params)
        if self.exploration is not None:
            tensordict = self.exploration(tensordict)
        return tensordict


@dataclass
class PDQNAgent:
    """The pieces of one agent: networks (for the loss), exploration and the acting policy."""

    actor: TensorDictModule
    qnet: TensorDictModule
    policy: PDQNPolicy
    exploration: PDQNExploration


def make_agent(
    *,
    obs_dim: int,
    num_actions: int,
    action_param_slots: Sequence[Sequence[int]],
    goal_dim: int = 2,
    param_dim: int = 2,
    qnet_kind: str | type[nn.Module] = "multipass",
    qnet_kwargs: dict[str, Any] | None = None,
    hidden_sizes: Sequence[int] | str = "direct",
    actor_hidden_sizes: Sequence[int] | str | None = None,
    actor_network: type[nn.Module] = ActorParamNet,
    actor_kwargs: dict[str, Any] | None = None,
    bound: Literal["invert_gradients", "tanh"] = "invert_gradients",
    low: float = -1.0,
    high: float = 1.0,
    eps_init: float = 1.0,
    eps_end: float = 0.05,
    eps_decay_episodes: int = 1000,
    param_noise: Literal["none", "gaussian", "ou"] = "none",
    noise_sigma: float = 0.1,
    seed: int | None = None,
    zones: int = 0,
) -> PDQNAgent:
    """The one agent builder: Q-net (MP-DQN ``"multipass"``, P-DQN ``"singlepass"`` or a
    class), actor, exploration and the exploring policy.

    The training app builds its agent here too (``hermpdqn.app.agent.Agent.from_config``).
    ``num_actions`` must equal ``len(action_param_slots)`` (checked). The Q-network is built
    first, then the actor: seed the network initialisation with ``torch.manual_seed``
    beforehand; ``seed`` seeds the exploration draws. ``qnet_kwargs`` / ``actor_kwargs`` go to
    the network classes (the actor also gets ``bound``, ``low``, ``high``). ``zones`` = M > 0:
    the goal features add the path geometry of the M no-fly zones that end the observation
    (:class:`GoalFeatures`); pass the loss ``goal_features=GoalFeatures(zones=M)`` too.
    """
    if num_actions != len(action_param_slots):
        raise ValueError(
            f"num_actions={num_actions} but action_param_slots names {len(action_param_slots)} "
            f"actions: {action_param_slots}"
        )
    if math.isclose(low, high) or low > high:
        raise ValueError(f"need low < high, got {low=}, {high=}")
    qnet = make_qnet(
        obs_dim,
        action_param_slots,
        goal_dim=goal_dim,
        param_dim=param_dim,
        kind=qnet_kind,
        hidden_sizes=hidden_sizes,
        zones=zones,
        **(qnet_kwargs or {}),
    )
    actor = make_actor(
        obs_dim,
        goal_dim=goal_dim,
        param_dim=param_dim,
        hidden_sizes=actor_hidden_sizes if actor_hidden_sizes is not None else hidden_sizes,
        network=actor_network,
        zones=zones,
        bound=bound,
        low=low,
        high=high,
        **(actor_kwargs or {}),
    )
    exploration = PDQNExploration(
        num_actions,
        param_dim=param_dim,
        low=low,
        high=high,
        eps_init=eps_init,
        eps_end=eps_end,
        eps_decay_episodes=eps_decay_episodes,
        param_noise=param_noise,
        noise_sigma=noise_sigma,
        seed=seed,
    )
    policy = PDQNPolicy(
        actor,
        qnet,
        goal_features=GoalFeatures(zones=zones) if zones else None,
        low=low,
        high=high,
        exploration=exploration,
    )
    return PDQNAgent(actor=actor, qnet=qnet, policy=policy, exploration=exploration)
