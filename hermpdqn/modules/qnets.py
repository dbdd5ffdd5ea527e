"""Q-networks over parameterized actions: multi-pass (MP-DQN) and single-pass (P-DQN).

Both map goal features [*, F] and all actions' parameters [*, P] to ``"action_value"`` [*, K],
with the same layer shapes (first layer F + P inputs, output K), so a checkpoint of one loads
into the other and the two differ only in how the parameters reach the network.

MP-DQN (Bester et al. 2019; paper §4.1 and Figure 4): pass k sees only action k's parameters
(the row xe_k of the block-diagonal matrix after eq. 9) and Q_k is read from pass k's output k,
so Q_k cannot depend on another action's parameters. P-DQN: one pass on all parameters, so every
Q_k depends on every parameter.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from hermpdqn.modules.networks import FunctionalMLP


def _check_slots(
    action_param_slots: Sequence[Sequence[int]], param_dim: int
) -> tuple[tuple[int, ...], ...]:
    slots = tuple(tuple(int(i) for i in s) for s in action_param_slots)
    if not slots:
        raise ValueError("action_param_slots must name at least one action")
    for k, s in enumerate(slots):
        bad = [i for i in s if not 0 <= i < param_dim]
        if bad:
            raise ValueError(
                f"action {k} names parameter slots {bad}; allowed are 0..{param_dim - 1} "
                f"(param_dim={param_dim})"
            )
    return slots


class _QNet(FunctionalMLP):
    def __init__(
        self,
        in_features: int,
        param_dim: int,
        action_param_slots: Sequence[Sequence[int]],
        hidden_sizes: Sequence[int] | str,
        *,
        negative_slope: float = 0.01,
        output_init_std: float = 0.01,
        layer_norm: bool = False,
    ) -> None:
        slots = _check_slots(action_param_slots, param_dim)
        super().__init__(
            in_features + param_dim,
            len(slots),
            hidden_sizes,
            negative_slope=negative_slope,
            output_init_std=output_init_std,
            layer_norm=layer_norm,
        )
        self.in_features = in_features
        self.param_dim = param_dim
        self.num_actions = len(slots)
        self.action_param_slots = slots
        mask = torch.zeros(len(slots), param_dim)
        for k, s in enumerate(slots):
            mask[k, list(s)] = 1.0
        # mask[k, i] = 1 iff slot i belongs to action k: row k is the pattern of xe_k.
        self.register_buffer("param_mask", mask)

    def forward(self, features: Tensor, action_params: Tensor) -> Tensor:
        return self.forward_with(self.weights(), features, action_params)

    def forward_with(
        self, weights: Sequence[Tensor], features: Tensor, action_params: Tensor
    ) -> Tensor:
        """All K action values [*, K] with explicit weights."""
        raise NotImplementedError

    def taken_value_with(
        self,
        weights: Sequence[Tensor],
        features: Tensor,
        action_params: Tensor,
        action_type: Tensor,
    ) -> Tensor:
        """Q(s, k_t, x_{k_t}) [*] for the action types ``action_type`` [*] (eq. 13's prediction)."""
        q = self.forward_with(weights, features, action_params)
        return q.gather(-1, action_type.unsqueeze(-1)).squeeze(-1)


class MultiPassQNet(_QNet):
    """MP-DQN Q-network: all K passes in one batched forward.

    Equivalent to running the network K times on ``concat(features, params * mask_k)`` and
    taking output k of run k, but computed without materialising the K-fold input: the first
    layer is linear, so its feature part ``W_f·f + b`` is shared by all K copies and computed
    once, and only the (tiny) parameter part ``W_p·(params * mask_k)`` differs per copy. The
    rest runs as [K·B, H] matrix products, and the output layer evaluates only row k of the
    output weights on copy k (a batched dot product) instead of all K outputs.
    """

    def forward_with(
        self, weights: Sequence[Tensor], features: Tensor, action_params: Tensor
    ) -> Tensor:
        lead = features.shape[:-1]
        f = features.reshape(-1, self.in_features)
        p = action_params.reshape(-1, self.param_dim)
        w0 = weights[0]
        shared = F.linear(f, w0[:, : self.in_features], weights[1])  # [B, H]
        # [K, B, P] @ [P, H]: copy k carries only action k's slots (zero for CATCH).
        per_copy = (p.unsqueeze(0) * self.param_mask.unsqueeze(1)) @ w0[:, self.in_features :].t()
        h = self.activation(shared.unsqueeze(0) + per_copy)  # [K, B, H]
        h = self.hidden_with(weights, h, start=1)
        # Q[k, b] = <h[k, b], W_out[k]> + b_out[k]
        q = torch.baddbmm(weights[-1][:, None, None], h, weights[-2].unsqueeze(-1)).squeeze(-1)
        return q.t().reshape(*lead, self.num_actions)

    def taken_value_with(
        self,
        weights: Sequence[Tensor],
        features: Tensor,
        action_params: Tensor,
        action_type: Tensor,
    ) -> Tensor:
        """Q(s, k_t, xe_{k_t}) for the taken action only: one pass per sample instead of K.

        The Q loss (eq. 13) needs only the taken action's value, and in MP-DQN that value comes
        from pass k_t alone, so the other K-1 passes need not be run (a K-fold saving on the
        most expensive part of the update: forward and backward through the Q-network).
        """
        lead = features.shape[:-1]
        f = features.reshape(-1, self.in_features)
        p = action_params.reshape(-1, self.param_dim) * self.param_mask[action_type.reshape(-1)]
        w0 = weights[0]
        x = torch.cat([f, p], dim=-1)
        x = self.activation(F.linear(x, w0, weights[1]))
        x = self.hidden_with(weights, x, start=1)
        q = F.linear(x, weights[-2], weights[-1])
        return q.gather(-1, action_type.reshape(-1, 1)).reshape(lead)


class SinglePassQNet(_QNet):
    """P-DQN Q-network: ``concat(features, all params)`` through the MLP once -> [*, K]."""

    def forward_with(
        self, weights: Sequence[Tensor], features: Tensor, action_params: Tensor
    ) -> Tensor:
        x = torch.cat([features, action_params], dim=-1)
        x = self.hidden_with(weights, x)
        return F.linear(x, weights[-2], weights[-1])
