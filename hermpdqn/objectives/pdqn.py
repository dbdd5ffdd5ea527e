"""The P-DQN family's loss (paper eqs. 13-15) as a TorchRL ``LossModule``, and its update step.

Works with either Q-network (:class:`~hermpdqn.modules.MultiPassQNet` for MP-DQN,
:class:`~hermpdqn.modules.SinglePassQNet` for P-DQN) and with any user network that follows the
same in/out keys.

Q loss (eqs. 13-14): ``y = r + γ·(1 - terminated')·max_k Q'(s', k, x'(s'))`` with target copies
Q', x' of both networks; optionally clamped to [-1/(1-γ), 0] (the range of returns of the
0/-1 reward), then MSE or Huber between y and Q(s, k_t, x_t) for the *stored* action (type and
parameters actually executed, as in the original code; eq. 13 writes π(s_t) for x_t).
Bootstrapping is cut by ``("next", "terminated")`` only: a time-out (``truncated``) still
bootstraps.

Actor-parameter loss (eq. 15): ``-mean_b Σ_k Q(s_b, k, x_k(s_b))`` through a *frozen* Q-network
(its weights are detached, so this loss gives no Q weight a gradient), and the Q loss reads
only stored parameters, so it gives no actor weight a gradient. Both losses are therefore
computed from the same weights and can share one backward pass (as TorchRL's DDPG loss does);
the original code instead stepped the Q-network first and then evaluated eq. 15 with the
updated Q.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule, SoftUpdate

from hermpdqn import keys
from hermpdqn.modules.goal_features import GoalFeatures, feature_fn
from hermpdqn.objectives._compiled import CompiledAutogradStep
from hermpdqn.objectives._fused import (
    FusedPDQNStep,
    check_matmul_library,
    check_matmul_precision,
    check_steps_per_call,
    fused_supported,
)
from hermpdqn.objectives.averaging import PolyakAverage
from hermpdqn.objectives.graph_cache import GraphCache


def _tuple_key(name: str) -> tuple[str, ...]:
    return tuple(name.split("."))


class PDQNLoss(LossModule):
    """P-DQN / MP-DQN loss: ``"loss_qvalue"`` (eqs. 13-14) and ``"loss_actor"`` (eq. 15).

    Args:
        actor_network: TensorDictModule ``"goal_features"`` -> ``("action", "action_params")``.
        qvalue_network: TensorDictModule ``["goal_features", ("action", "action_params")]`` ->
            ``"action_value"`` [*, K].
        goal_features: parameter-free module recomputing ``"goal_features"`` from the observation
            and (relabelled) goals of the batch and of ``"next"``; default :class:`GoalFeatures`.
            ``None`` reads ``"goal_features"`` from the batch as stored.
        gamma: discount γ.
        loss_function: ``"l2"`` (MSE, the original) or ``"smooth_l1"`` (Huber).
        clamp_target: clamp y to ``target_bounds``.
        target_bounds: (low, high) for the clamp; default ``(-1/(1-γ), 0)``, the range of
            discounted returns of a 0/-1 reward (the original's [-100, 0] at γ=0.99).

    Networks built by :mod:`hermpdqn.modules` are evaluated through their ``forward_with``
    (weights passed explicitly), which skips TensorDict wrapping and parameter swapping; any
    other network is run as a TensorDictModule with ``params.to_module(...)``.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss; change them with :meth:`set_keys`."""

        observation: NestedKey = keys.OBSERVATION
        achieved_goal: NestedKey = keys.ACHIEVED_GOAL
        desired_goal: NestedKey = keys.DESIRED_GOAL
        goal_features: NestedKey = keys.GOAL_FEATURES
        action_type: NestedKey = keys.ACTION_TYPE
        action_params: NestedKey = keys.ACTION_PARAMS
        action_value: NestedKey = keys.ACTION_VALUE
        reward: NestedKey = keys.REWARD
        terminated: NestedKey = keys.TERMINATED

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    qvalue_network: TensorDictModule
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        *,
        goal_features: nn.Module | Literal["default"] | None = "default",
        gamma: float = 0.99,
        loss_function: Literal["l2", "smooth_l1"] = "l2",
        clamp_target: bool = True,
        target_bounds: tuple[float, float] | None = None,
        failure_value: float | None = None,
    ) -> None:
        super().__init__()
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        if loss_function not in ("l2", "smooth_l1"):
            raise ValueError(f"loss_function must be 'l2' or 'smooth_l1', got {loss_function!r}")
        self.gamma = float(gamma)
        self.loss_function = loss_function
        if target_bounds is None:
            target_bounds = (-1.0 / (1.0 - gamma), 0.0)
        if target_bounds[0] > target_bounds[1]:
            raise ValueError(
                f"target_bounds must be (low, high) with low <= high, got {target_bounds}"
            )
        self.target_bounds = (
            (float(target_bounds[0]), float(target_bounds[1])) if clamp_target else None
        )
        self.goal_features = GoalFeatures() if goal_features == "default" else goal_features
        # Value of the state after a terminal step that is not a success (reward < 0 on a
        # terminated step: leaving the arena). None: 0, as for any terminal (eq. 14). Under the
        # sparse reward a failure that ends the episode early then looks *better* than trying
        # for the goal (its return is only -steps so far), which teaches the agent to leave the
        # arena; -1/(1-γ), the value of never reaching the goal, removes that incentive.
        self.failure_value = None if failure_value is None else float(failure_value)

        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        # Fast path for our own networks: the weight keys in the order forward_with takes them.
        self._actor_fn = getattr(actor_network.module, "forward_with", None)
        self._q_fn = getattr(qvalue_network.module, "forward_with", None)
        self._q_taken_fn = getattr(qvalue_network.module, "taken_value_with", None)
        self._actor_wkeys = [_tuple_key(n) for n, _ in actor_network.named_parameters()]
        self._q_wkeys = [_tuple_key(n) for n, _ in qvalue_network.named_parameters()]

    # ------------------------------------------------------------------ network evaluation
    #: Set by the fused update for a loss with its own target: each weight set's plain views
    #: of the fused step's flat buffers, by attribute name, which ``_weights`` hands out
    #: instead of the Parameters. The same numbers (one storage); inside the compiled graph
    #: the target then reads the very tensors the rest of the step does (torch.compile refuses
    #: a graph whose inputs alias one storage through both Parameters and views).
    _weight_views: dict[str, list[Tensor]] | None = None

    def _weights(self, params: TensorDictBase, wkeys: Sequence[tuple[str, ...]]) -> list[Tensor]:
        views = self._views_of(params)
        return views if views is not None else [params.get(k) for k in wkeys]

    def _views_of(self, params: TensorDictBase) -> list[Tensor] | None:
        """The plain views standing in for ``params`` (see ``_weight_views``), None if none."""
        if self._weight_views is not None:
            for name, views in self._weight_views.items():
                if params is getattr(self, name):
                    return views
        return None

    def _run_module(
        self,
        network: TensorDictModule,
        params: TensorDictBase,
        wkeys: Sequence[tuple[str, ...]],
        td: TensorDictBase,
        frozen: bool = False,
    ) -> TensorDictBase:
        """A network without ``forward_with`` on ``td`` with the weights ``params`` (detached
        if ``frozen``): through ``torch.func.functional_call`` with the views standing in for
        them where set (the compiled autograd update differentiates those), else
        ``params.to_module``."""
        views = self._views_of(params)
        if views is not None:
            named = {
                ".".join(k): v.detach() if frozen else v for k, v in zip(wkeys, views, strict=True)
            }
            return torch.func.functional_call(network, named, (td,))
        with (params.detach() if frozen else params).to_module(
            network, preserve_module_state=False
        ):
            return network(td)

    def _actor(self, params: TensorDictBase, features: Tensor) -> Tensor:
        if self._actor_fn is not None:
            return self._actor_fn(self._weights(params, self._actor_wkeys), features)
        td = TensorDict({self.actor_network.in_keys[0]: features}, batch_size=features.shape[:-1])
        out = self._run_module(self.actor_network, params, self._actor_wkeys, td)
        return out.get(self.actor_network.out_keys[0])

    def _qvalues(
        self,
        params: TensorDictBase,
        features: Tensor,
        action_params: Tensor,
        frozen: bool = False,
    ) -> Tensor:
        if self._q_fn is not None:
            weights = self._weights(params, self._q_wkeys)
            if frozen:
                weights = [w.detach() for w in weights]
            return self._q_fn(weights, features, action_params)
        in_f, in_p = self.qvalue_network.in_keys[:2]
        td = TensorDict({in_f: features, in_p: action_params}, batch_size=features.shape[:-1])
        out = self._run_module(self.qvalue_network, params, self._q_wkeys, td, frozen=frozen)
        return out.get(self.qvalue_network.out_keys[0])

    def _taken_qvalue(
        self, params: TensorDictBase, features: Tensor, action_params: Tensor, action_type: Tensor
    ) -> Tensor:
        if self._q_taken_fn is not None:
            return self._q_taken_fn(
                self._weights(params, self._q_wkeys), features, action_params, action_type
            )
        q = self._qvalues(params, features, action_params)
        return q.gather(-1, action_type.unsqueeze(-1)).squeeze(-1)

    @property
    def in_keys(self) -> list[NestedKey]:
        """The keys of a sampled batch that the loss (and :class:`PDQNUpdater`) reads.

        The goal-feature inputs at the root and under ``"next"``, the stored action, and the
        next step's reward and terminal flag: what a replay buffer must keep in a sample
        (:meth:`HindsightReplayBuffer.restrict_sample_keys`).
        """
        k = self.tensor_keys
        gf = self.goal_features
        if gf is None:
            feats: list[NestedKey] = [k.goal_features]
        elif isinstance(gf, GoalFeatures):
            feats = [k.observation, k.achieved_goal, k.desired_goal]
        else:
            feats = list(gf.in_keys)
        nxt = [("next", *((f,) if isinstance(f, str) else tuple(f))) for f in feats]
        rt = [
            ("next", *((x,) if isinstance(x, str) else tuple(x))) for x in (k.reward, k.terminated)
        ]
        return [*feats, *nxt, k.action_type, k.action_params, *rt]

    def _features(self, td: TensorDictBase) -> Tensor:
        k = self.tensor_keys
        if self.goal_features is None:
            return td.get(k.goal_features)
        gf = self.goal_features
        fn = feature_fn(gf)
        if fn is not None:
            # Call the feature function on tensors; rebinding the keys of the batch is not needed.
            return fn(*self._goal_inputs(td))
        return gf(td.select(*gf.in_keys).clone(False)).get(gf.out_keys[0])

    def _goal_inputs(self, td: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
        """(observation, achieved goal, desired goal) of ``td``: what GoalFeatures reads."""
        k = self.tensor_keys
        return td.get(k.observation), td.get(k.achieved_goal), td.get(k.desired_goal)

    # ------------------------------------------------------------------ the losses
    @torch.no_grad()
    def td_target(self, next_features: Tensor, reward: Tensor, terminated: Tensor) -> Tensor:
        """Eq. 14 with target networks: r + γ·(1 - terminated)·max_k Q'(s', k, x'(s')) [B]."""
        next_params = self._actor(self.target_actor_network_params, next_features)
        next_q = self._qvalues(self.target_qvalue_network_params, next_features, next_params)
        target = self.bootstrap(reward, terminated, next_q.max(dim=-1).values)
        if self.target_bounds is not None:
            target = target.clamp(*self.target_bounds)
        return target

    def bootstrap(self, reward: Tensor, terminated: Tensor, next_value: Tensor) -> Tensor:
        """``r + γ·(1 - terminated)·V'(s')`` (eq. 14), with ``failure_value`` for failed terminals."""
        keep = (~terminated).to(reward.dtype)
        target = torch.addcmul(reward, keep, next_value, value=self.gamma)
        if self.failure_value is not None:
            failed = (terminated & (reward < 0)).to(reward.dtype)
            target = target.add_(failed, alpha=self.gamma * self.failure_value)
        return target

    def losses(
        self,
        features: Tensor,
        action_type: Tensor,
        action_params: Tensor,
        reward: Tensor,
        next_features: Tensor,
        terminated: Tensor,
    ) -> dict[str, Tensor]:
        """Both losses from plain tensors (reward, terminated as [B]); see the module docstring."""
        target = self.td_target(next_features, reward, terminated)
        pred = self._taken_qvalue(self.qvalue_network_params, features, action_params, action_type)
        if self.loss_function == "l2":
            loss_q = F.mse_loss(pred, target)
        else:
            loss_q = F.smooth_l1_loss(pred, target)
        actor_params = self._actor(self.actor_network_params, features)
        q_all = self._qvalues(self.qvalue_network_params, features, actor_params, frozen=True)
        loss_actor = -q_all.sum(dim=-1).mean()
        return {
            "loss_qvalue": loss_q,
            "loss_actor": loss_actor,
            "pred_value": pred.detach().mean(),
            "target_value": target.mean(),
            "td_error": (target - pred.detach()).abs().mean(),
        }

    @torch.no_grad()
    def action_values(self, tensordict: TensorDictBase, *, target: bool = False) -> Tensor:
        """Q(s, k, x_k(s)) [*, K] of every discrete action k with the actor's parameters: what
        the greedy policy maximises (eq. 12), from the online networks or their targets.
        A value diagnostic: its maximum at an episode's first step estimates the episode's
        discounted return."""
        prefix = "target_" if target else ""
        actor = getattr(self, f"{prefix}actor_network_params")
        qvalue = getattr(self, f"{prefix}qvalue_network_params")
        features = self._features(tensordict)
        return self._qvalues(qvalue, features, self._actor(actor, features))

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Reads a replay batch [B] (with ``"next"``), returns the losses and diagnostics."""
        k = self.tensor_keys
        nxt = tensordict.get("next")
        reward = nxt.get(k.reward) if k.reward in nxt.keys(True) else tensordict.get(k.reward)
        out = self.losses(
            self._features(tensordict),
            tensordict.get(k.action_type),
            tensordict.get(k.action_params),
            reward.reshape(tensordict.shape),
            self._features(nxt),
            nxt.get(k.terminated).reshape(tensordict.shape),
        )
        return TensorDict(out, batch_size=[])


def _overrides(loss: PDQNLoss, name: str) -> bool:
    """Whether ``type(loss)`` replaces PDQNLoss's method ``name``.

    Compared through ``inspect.unwrap``: torchrl's ``LossModule`` re-wraps ``forward`` on every
    subclass, so ``type(loss).forward is PDQNLoss.forward`` is False even where the subclass
    leaves it alone.
    """
    return inspect.unwrap(getattr(type(loss), name)) is not inspect.unwrap(getattr(PDQNLoss, name))


class ForeachSoftUpdate(SoftUpdate):
    """torchrl's ``SoftUpdate`` of a loss's targets (target <- target + τ·(source - target)),
    stepped with one foreach lerp over tensor lists gathered once.

    It stays a ``SoftUpdate``, registered with the loss as torchrl expects of a loss with target
    parameters; only :meth:`step` differs: ``SoftUpdate.step`` rebuilds detached TensorDicts of
    both networks on every call, which costs more than the rest of a direct-task update.
    """

    def __init__(self, loss: LossModule, *, tau: float) -> None:
        super().__init__(loss, tau=tau)
        self.tau = float(tau)
        self._foreach_sources: list[Tensor] = []
        self._foreach_targets: list[Tensor] = []
        for name in ("actor_network", "qvalue_network"):
            src = getattr(loss, f"{name}_params")
            tgt = getattr(loss, f"target_{name}_params")
            for key, p in src.items(True, True):
                if p.requires_grad:
                    self._foreach_sources.append(p)
                    self._foreach_targets.append(tgt.get(key))

    @torch.no_grad()
    def step(self) -> None:
        torch._foreach_lerp_(
            [t.data for t in self._foreach_targets],
            [p.data for p in self._foreach_sources],
            self.tau,
        )


class PDQNUpdater:
    """One gradient step of a sampled batch: both losses, two optimisers, soft target updates.

    Adam for each network with its own learning rate and gradient-norm clip (the original:
    clip 1.0 on both), then ``SoftUpdate`` of both targets (τ = 0.001 default) after every step.
    The two losses touch disjoint weights, so one backward of their sum gives each network
    exactly its own gradient.

    Args:
        loss: the :class:`PDQNLoss`.
        actor_lr, qvalue_lr: learning rates (direct 1e-3 / 1e-2; relay 1e-5 / 1e-3).
        actor_max_grad_norm, qvalue_max_grad_norm: clip thresholds, ``None`` disables.
        tau: soft-update rate of both targets.
        fused_adam: Adam's fused kernels (fewer ops per step) instead of its foreach ones.
        hand_differentiated: for the built-in networks (:class:`~hermpdqn.modules.ActorParamNet` with
            :class:`~hermpdqn.modules.MultiPassQNet` / :class:`~hermpdqn.modules.SinglePassQNet`),
            run the hand-differentiated fused update of :mod:`hermpdqn.objectives._fused`: the
            same losses, gradients, clipping, Adam and soft updates as the autograd path (to float
            rounding), in a fraction of the ops. Any other network uses the autograd path. It
            moves the weights into flat buffers (in place: modules, ``state_dict`` and the
            policy keep seeing the same tensors) and leaves ``.grad`` unset.
        compile_step: ``torch.compile`` the update: on the fused path the whole step (losses,
            gradients, clipping, Adam and soft updates as one graph); on the autograd path (a
            loss overriding ``forward`` or ``losses``, a network of one's own) the compiled
            autograd update of :mod:`hermpdqn.objectives._compiled` (the loss and its backward,
            then clipping, Adam and soft updates). Same results to float rounding; falls back to
            the eager step if compilation fails. Costs a long first step (the compilation) and
            a recompile per new batch size; off by default here, on in the training app for long
            runs (``optim.compile_update``).
        average_tau: also keep a :class:`~hermpdqn.objectives.averaging.PolyakAverage` of the
            online weights at this rate (:attr:`average`; read by evaluation only).
        matmul_precision: ``"float32"`` (default), ``"bfloat16"`` (the fused update's large
            matrix products in bfloat16) or ``"bfloat16_backward"`` (those of its backward pass
            only; see :class:`~hermpdqn.objectives._fused.FusedPDQNStep`; hand-differentiated
            path only, a ValueError otherwise).
        matmul_library: ``"blas"`` (default) or ``"onednn"``: which library computes the fused
            update's large float32 products (see :class:`~hermpdqn.objectives._fused.FusedPDQNStep`;
            hand-differentiated path only, a ValueError otherwise).
        steps_per_call: with ``compile_step``, :meth:`step_many` runs this many consecutive
            gradient steps per call of one compiled graph (default 1: one step per call): on the
            fused path, and on the autograd path where its update is one graph (a loss that
            evaluates its networks through ``_actor`` / ``_qvalues``,
            :mod:`hermpdqn.objectives._compiled`). The same updates either way.
        graph_cache: with ``compile_step`` on the fused path, where the compiled graphs are
            saved and loaded from by later processes instead of traced again
            (:class:`~hermpdqn.objectives.graph_cache.GraphCache`, whose key must name the
            whole configuration; the training app's ``saved_graphs``). None: traced in
            every process.
    """

    def __init__(
        self,
        loss: PDQNLoss,
        *,
        actor_lr: float = 1e-3,
        qvalue_lr: float = 1e-2,
        actor_max_grad_norm: float | None = 1.0,
        qvalue_max_grad_norm: float | None = 1.0,
        tau: float = 0.001,
        fused_adam: bool = True,
        hand_differentiated: bool = True,
        compile_step: bool = False,
        average_tau: float | None = None,
        matmul_precision: str = "float32",
        steps_per_call: int = 1,
        matmul_library: str = "blas",
        graph_cache: GraphCache | None = None,
    ) -> None:
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {tau}")
        check_matmul_precision(matmul_precision)
        check_matmul_library(matmul_library)
        check_steps_per_call(steps_per_call)
        self.loss = loss
        self.actor_params = [
            p for p in loss.actor_network_params.values(True, True) if p.requires_grad
        ]
        self.qvalue_params = [
            p for p in loss.qvalue_network_params.values(True, True) if p.requires_grad
        ]
        kw: dict[str, bool] = {"fused": True} if fused_adam else {"foreach": True}
        self.actor_optim = torch.optim.Adam(self.actor_params, lr=actor_lr, **kw)
        self.qvalue_optim = torch.optim.Adam(self.qvalue_params, lr=qvalue_lr, **kw)
        self.actor_max_grad_norm = actor_max_grad_norm
        self.qvalue_max_grad_norm = qvalue_max_grad_norm
        # The autograd path's soft update (the fused step does its own, in its graph).
        self.soft_update = ForeachSoftUpdate(loss, tau=tau)
        self._fused: FusedPDQNStep | None = None
        if hand_differentiated and self.fused_supported(loss):
            self._fused = FusedPDQNStep(
                loss,
                self.actor_optim,
                self.qvalue_optim,
                actor_max_grad_norm,
                qvalue_max_grad_norm,
                tau,
                matmul_precision=matmul_precision,
                custom_target=_overrides(loss, "td_target"),
                matmul_library=matmul_library,
            )
            if compile_step:
                self._fused.compile(steps_per_call=steps_per_call, graph_cache=graph_cache)
        elif matmul_precision != "float32" or matmul_library != "blas":
            # The autograd path would need autocast, which lowers every product (the small ones
            # are slower in bfloat16 on CPU) and more than the products: not offered. Its
            # products are autograd's, which run through torch's BLAS.
            name, value = (
                ("matmul_precision", matmul_precision)
                if matmul_precision != "float32"
                else ("matmul_library", matmul_library)
            )
            raise ValueError(
                f"{name}={value!r} needs the fused update (hand_differentiated=True, the "
                "built-in networks, PDQNLoss's own forward); this updater runs the autograd path"
            )
        self._compiled = bool(compile_step and self._fused is not None)
        #: the compiled autograd update of a loss or network the fused step cannot run
        self._compiled_autograd: CompiledAutogradStep | None = None
        if compile_step and self._fused is None:
            self._compiled_autograd = CompiledAutogradStep(self, steps_per_call=steps_per_call)
        #: Polyak average of the online weights for evaluation only (None: not kept).
        self.average: PolyakAverage | None = None
        if average_tau is not None:
            self.average = PolyakAverage(
                loss.actor_network_params, loss.qvalue_network_params, average_tau
            )

    @staticmethod
    def fused_supported(loss: Any) -> bool:
        """Whether the fused update can run ``loss``: a :class:`PDQNLoss` whose ``forward`` and
        ``losses`` are PDQNLoss's own (the fused step implements that maths; a subclass that
        overrides either changes it and runs through autograd instead) over the built-in
        networks. A subclass may override ``td_target`` or ``bootstrap`` (its own target, a
        double-Q one say): the target carries no gradient, and the fused step calls them."""
        return (
            isinstance(loss, PDQNLoss)
            and not _overrides(loss, "forward")
            and not _overrides(loss, "losses")
            and fused_supported(loss.actor_network.module, loss.qvalue_network.module)
        )

    @property
    def hand_differentiated(self) -> bool:
        """Whether :meth:`step` runs the fused, hand-differentiated update."""
        return self._fused is not None

    @property
    def update_path(self) -> str:
        """Which update runs: ``fused-compiled``, ``fused-eager``, ``autograd-compiled`` or
        ``autograd-eager`` (a compilation that failed falls back to the eager path)."""
        if self._fused is None:
            ca = self._compiled_autograd
            return "autograd-compiled" if ca is not None and ca.compiled else "autograd-eager"
        return "fused-compiled" if self._compiled else "fused-eager"

    @property
    def update_graphs(self) -> int | None:
        """Compiled graphs per update call: 1 (the fused step; the compiled autograd update in
        its one-graph form), 2 (its two-graph form), None on an eager path or before the
        compiled autograd update's first step has chosen its form."""
        if self._fused is not None:
            return 1 if self._compiled else None
        ca = self._compiled_autograd
        return ca.graphs if ca is not None and ca.compiled else None

    @property
    def matmul_precision(self) -> str:
        """The precision of the update's large matrix products (float32 on the autograd path)."""
        return "float32" if self._fused is None else self._fused.matmul_precision

    @property
    def matmul_library(self) -> str:
        """The library of the update's large float32 products (blas on the autograd path)."""
        return "blas" if self._fused is None else self._fused.matmul_library

    @property
    def compile_seconds(self) -> float | None:
        """Wall-clock of the compiled update's first call (its compilation), None if it was
        not compiled (or has not run yet) in this process."""
        if self._fused is not None:
            return self._fused.compile_seconds
        ca = self._compiled_autograd
        return None if ca is None or not ca.compiled else ca.compile_seconds

    def step(self, batch: TensorDictBase) -> TensorDict:
        """One update on ``batch`` [B]; returns detached losses, grad norms and diagnostics.

        Metrics (0-dim tensors, no host sync): ``loss_qvalue``, ``loss_actor``, ``pred_value``,
        ``target_value``, ``td_error`` and, where clipping is on, ``grad_norm_qvalue`` /
        ``grad_norm_actor`` (the norms before clipping).
        """
        metrics = self._step(batch)
        if self.average is not None:
            self.average.update()
        return metrics

    def step_many(self, batches: Sequence[TensorDictBase]) -> TensorDict | None:
        """:meth:`step` on each of ``batches`` in order; the last step's metrics (None if none).

        The same updates as the loop. With a compiled fused step, or a compiled autograd update
        in one graph, and ``steps_per_call`` n > 1, runs of n steps go through one compiled
        graph each (less per-call overhead); the evaluation average (``average_tau``) then moves
        once, after all of ``batches``, at the compounded rate
        (:meth:`~hermpdqn.objectives.averaging.PolyakAverage.update`). In a subclass that
        overrides ``step`` or ``_step``, or on any other path, it is the loop.
        """
        customised = type(self).step is not PDQNUpdater.step or (
            type(self)._step is not PDQNUpdater._step
        )
        if not customised:
            fast = self._fused if self._fused is not None else self._compiled_autograd
            if fast is not None:
                metrics = fast.step_many(batches)
                if self.average is not None and batches:
                    self.average.update(steps=len(batches))
                return metrics
        metrics = None
        for batch in batches:
            metrics = self.step(batch)
        return metrics

    def _step(self, batch: TensorDictBase) -> TensorDict:
        if self._fused is not None:
            return self._fused.step(batch)
        if self._compiled_autograd is not None:
            return self._compiled_autograd.step(batch)
        return self._autograd_step(batch)

    def _autograd_step(self, batch: TensorDictBase) -> TensorDict:
        """The eager autograd update (the reference of the fused and the compiled paths)."""
        out = self.loss(batch)
        self.actor_optim.zero_grad(set_to_none=True)
        self.qvalue_optim.zero_grad(set_to_none=True)
        (out["loss_qvalue"] + out["loss_actor"]).backward()
        metrics = {k: v.detach() for k, v in out.items()}
        if self.qvalue_max_grad_norm is not None:
            metrics["grad_norm_qvalue"] = nn.utils.clip_grad_norm_(
                self.qvalue_params, self.qvalue_max_grad_norm, foreach=True
            )
        if self.actor_max_grad_norm is not None:
            metrics["grad_norm_actor"] = nn.utils.clip_grad_norm_(
                self.actor_params, self.actor_max_grad_norm, foreach=True
            )
        self.qvalue_optim.step()
        self.actor_optim.step()
        self.soft_update.step()
        return TensorDict(metrics, batch_size=[])
