"""A Polyak average of the online weights kept for evaluation only (an addition to the paper).

The target networks are already such an average (τ = 0.001 per gradient step), but their rate is
tied to the TD targets of eqs. 13-14: a slower target slows learning. This average follows the
online weights at a rate of its own and is read by nothing but the greedy evaluation and the
exported policy (``eval.networks=average``), so it cannot change what is learnt: a run keeping it
trains bit for bit as one without it.

Deliberately not ``torch.optim.swa_utils.AveragedModel``: that wraps one module and copies it,
while the two networks here live in the loss's functional parameters (flat fused buffers under
the fast update) and must be averaged together, with one ``foreach`` lerp per gradient step.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor


class PolyakAverage:
    """``average <- average + tau·(online - average)`` after every gradient step (after every
    call of several, at the compounded rate: :meth:`update`).

    Args:
        actor_params, qvalue_params: the online parameters (the loss's ``actor_network_params``
            and ``qvalue_network_params``); leaves that require grad are averaged, the others
            (bounds, masks) copied once.
        tau: the rate per gradient step, in (0, 1]; the average spans about ``1/tau`` steps.
    """

    def __init__(
        self, actor_params: TensorDictBase, qvalue_params: TensorDictBase, tau: float
    ) -> None:
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {tau}")
        self.tau = float(tau)
        self.params: dict[str, TensorDict] = {}
        self._sources: list[Tensor] = []  # the online leaves (Parameter objects)
        self._averages: list[Tensor] = []
        for name, td in (("actor", actor_params), ("qvalue", qvalue_params)):
            flat = {}
            for key, value in td.items(True, True):
                key = ".".join(key) if isinstance(key, tuple) else key
                flat[key] = value.detach().clone()  # start from the online weights, as targets do
                if value.requires_grad:
                    self._sources.append(value)
                    self._averages.append(flat[key])
            self.params[name] = TensorDict(flat, batch_size=[])

    @torch.no_grad()
    def update(self, steps: int = 1) -> None:
        """Move the average towards the current online weights for ``steps`` gradient steps at
        once, at the compounded rate ``1 - (1 - tau)^steps`` (the per-step rate's span; after
        one call of several steps, only the weights at its end are averaged in)."""
        rate = 1.0 - (1.0 - self.tau) ** steps
        # .data each time: the fused update keeps the weights as views of flat buffers and may
        # re-lay them out, so the live storage is looked up, not cached.
        torch._foreach_lerp_(self._averages, [p.data for p in self._sources], rate)

    def state_dict(self) -> dict[str, dict[str, Tensor]]:
        return {name: dict(td.items()) for name, td in self.params.items()}

    def load_state_dict(self, state: dict[str, dict[str, Tensor]]) -> None:
        for name, tensors in state.items():
            for k, v in tensors.items():
                self.params[name].get(k).copy_(v)
