"""The compiled autograd update: ``torch.compile`` of any loss and network the fused step cannot run.

:class:`~hermpdqn.objectives.pdqn.PDQNUpdater` runs the hand-differentiated fused step
(:mod:`hermpdqn.objectives._fused`) for :class:`~hermpdqn.objectives.pdqn.PDQNLoss` over the
built-in networks. A research loss that overrides ``forward`` or ``losses``, or a network of its
own, goes through autograd; with ``compile_step`` (``optim.compile_update``) it goes through
this module, in the spirit of TorchRL's ``compile_with_warmup``: the same loss, backward,
clipping, Adam and soft update as the eager autograd path, in two compiled graphs per step:

1. the loss's ``forward`` on the batch (any subclass; a graph break in research code only splits
   the graph), whose backward AOTAutograd compiles alongside; ``backward()`` runs between the
   graphs, as autograd needs;
2. gradient clipping, both Adam steps and the soft update of both targets, one graph without
   autograd (``fullgraph``: it is ours).

Two choices differ from ``torch.compile``'s defaults, both for speed on CPU:

* The forward graph is split from its backward with AOTAutograd's ``default_partition`` (it saves
  what the forward computed), not the min-cut partitioner, which saves the activations' boolean
  masks (``h > 0`` of a ReLU or leaky ReLU) instead of the activations: Inductor's CPU kernels
  store booleans far slower than floats, enough to make the compiled forward slower than the
  eager one (benchmarks/update_throughput.py measures both paths).
* Adam is ``torch.optim.adam.adam``, PyTorch's functional Adam (foreach, with tensor learning
  rates), called on the optimisers' own state: ``Optimizer.step`` breaks the graph on purpose
  (twice per optimiser), and a float learning rate would recompile the graph at every change of
  ``optim.lr_schedule``. The optimisers, their ``param_groups`` and ``state_dict`` stay the
  source of truth, so checkpoints and the schedule work unchanged.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

# Not public API, deliberately: Inductor's partitioner choice has no public knob, and its default
# (min-cut) is what makes the compiled forward slower than eager on CPU (module docstring).
# ``torch.compile(options={"custom_partitioner_fn": ...})`` is the documented way to pass one in.
from torch._functorch.partitioners import default_partition
from torch._inductor.custom_graph_pass import CustomPartitionerFn
from torch.optim.adam import adam as functional_adam

if TYPE_CHECKING:
    from hermpdqn.objectives.pdqn import PDQNUpdater

logger = logging.getLogger(__name__)


class _SaveForwardValues(CustomPartitionerFn):
    """AOTAutograd's ``default_partition`` as Inductor's partitioner (see the module docstring)."""

    def __call__(self, gm: Any, joint_inputs: Sequence[object], **kwargs: Any) -> Any:
        kwargs.pop("compiler", None)
        return default_partition(gm, joint_inputs, **kwargs)

    def uuid(self) -> str:
        return "hermpdqn-default-partition-1"


class CompiledAutogradStep:
    """One autograd update of ``updater`` through two compiled graphs (see the module docstring).

    The same update as :meth:`PDQNUpdater._step`'s autograd branch, to float rounding: the loss
    and both losses' backward, ``clip_grad_norm_`` of each network (its norm before clipping in
    the metrics), Adam of each network and the soft update of both targets. A compilation that
    fails falls back to the eager step (one warning), as the fused step does.
    """

    def __init__(self, updater: PDQNUpdater) -> None:
        self.updater = updater
        self.optimizers = (updater.qvalue_optim, updater.actor_optim)
        self.max_norms = (updater.qvalue_max_grad_norm, updater.actor_max_grad_norm)
        for optim in self.optimizers:
            if len(optim.param_groups) != 1 or optim.param_groups[0]["amsgrad"]:
                raise ValueError(
                    "the compiled autograd update runs Adam with one parameter group and no "
                    "AMSGrad (the updater's own optimisers)"
                )
        self._lrs = [torch.zeros((), device=_device(o)) for o in self.optimizers]
        self._lrs_written: list[float | None] = [None, None]
        # Inductor's C++ wrapper calls the forward graph's kernels from C++ (less Python per
        # step; measured faster for the forward, not for the optimiser graph).
        self._forward_fn = torch.compile(
            self._forward,
            options={"custom_partitioner_fn": _SaveForwardValues(), "cpp_wrapper": True},
        )
        self._apply_fn = torch.compile(self._apply, fullgraph=True)
        self.compiled = True
        #: wall-clock of the first step (the compilation of both graphs), None before it
        self.compile_seconds: float | None = None

    def _forward(self, batch: TensorDictBase) -> tuple[Tensor, TensorDictBase]:
        out = self.updater.loss(batch)
        return out["loss_qvalue"] + out["loss_actor"], out.detach()

    @torch.no_grad()
    def _apply(
        self,
        params: tuple[list[Tensor], list[Tensor]],
        states: tuple[tuple[list[Tensor], list[Tensor], list[Tensor]], ...],
        lrs: list[Tensor],
        constants: tuple[tuple[float, float, float, float, bool], ...],
    ) -> list[Tensor]:
        norms: list[Tensor] = []
        for max_norm, ps, (m, v, steps), lr, (beta1, beta2, eps, weight_decay, maximize) in zip(
            self.max_norms, params, states, lrs, constants, strict=True
        ):
            grads = [p.grad for p in ps]
            if max_norm is not None:
                norm = torch.nn.utils.get_total_norm(grads, foreach=True)
                torch.nn.utils.clip_grads_with_norm_(ps, max_norm, norm, foreach=True)
                norms.append(norm)
            functional_adam(
                ps, grads, m, v, [], steps,
                foreach=True, capturable=True, differentiable=False, fused=None,
                grad_scale=None, found_inf=None, has_complex=False, amsgrad=False,
                beta1=beta1, beta2=beta2, lr=lr, weight_decay=weight_decay, eps=eps,
                maximize=maximize,
            )  # fmt: skip
        soft = self.updater.soft_update
        torch._foreach_lerp_(soft._foreach_targets, soft._foreach_sources, soft.tau)
        return norms

    def _adam_state(self) -> tuple[tuple[list[Tensor], list[Tensor], list[Tensor]], ...]:
        """Each optimiser's (exp_avg, exp_avg_sq, step) lists, created as ``Adam`` creates them
        on its first step where absent (a fresh run; a loaded checkpoint brings its own)."""
        out = []
        for optim in self.optimizers:
            ms, vs, steps = [], [], []
            for p in optim.param_groups[0]["params"]:
                state = optim.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                ms.append(state["exp_avg"])
                vs.append(state["exp_avg_sq"])
                steps.append(state["step"])
            out.append((ms, vs, steps))
        return tuple(out)

    def _adam_constants(self) -> tuple[tuple[float, float, float, float, bool], ...]:
        """Adam's settings but the rate, read outside the graph: reading a param_group inside
        it would guard on the whole group, the moving learning rate included (a recompile at
        every change); as plain constants, changing one of them recompiles, correctly."""
        groups = [o.param_groups[0] for o in self.optimizers]
        return tuple(
            (*g["betas"], g["eps"], g["weight_decay"], bool(g["maximize"])) for g in groups
        )

    def _write_lrs(self) -> list[Tensor]:
        """The optimisers' current learning rates as the graph's tensors (written only when a
        schedule moved them)."""
        for i, optim in enumerate(self.optimizers):
            lr = float(optim.param_groups[0]["lr"])
            if lr != self._lrs_written[i]:
                self._lrs[i].fill_(lr)
                self._lrs_written[i] = lr
        return self._lrs

    def step(self, batch: TensorDictBase) -> TensorDict:
        """One update on ``batch``; the metrics of :meth:`PDQNUpdater.step`."""
        if not self.compiled:
            return self.updater._autograd_step(batch)
        first = self.compile_seconds is None
        t0 = time.perf_counter()
        up = self.updater
        params = (up.qvalue_params, up.actor_params)
        try:
            total, out = self._forward_fn(batch)
            for p in (*params[0], *params[1]):  # as zero_grad(set_to_none=True) on the eager path
                p.grad = None
            total.backward()
            norms = self._apply_fn(
                params, self._adam_state(), self._write_lrs(), self._adam_constants()
            )
        except Exception as err:
            if not first:
                raise  # not a compilation failure: the graphs have run before
            # Nothing was applied: the weights change only in the last graph, whose compilation
            # finishes (fullgraph) before it runs.
            logger.warning(
                "torch.compile of the autograd update failed (%s); running it eagerly", err
            )
            self.compiled = False
            return self.step(batch)
        metrics = dict(out.items())
        names = [
            n for n, c in zip(("qvalue", "actor"), self.max_norms, strict=True) if c is not None
        ]
        for name, norm in zip(names, norms, strict=True):
            metrics[f"grad_norm_{name}"] = norm
        if first:
            self.compile_seconds = time.perf_counter() - t0
        return TensorDict(metrics, batch_size=[])


def _device(optim: torch.optim.Optimizer) -> torch.device:
    return optim.param_groups[0]["params"][0].device
