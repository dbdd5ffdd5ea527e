"""The compiled autograd update: ``torch.compile`` of any loss and network the fused step cannot run.

:class:`~hermpdqn.objectives.pdqn.PDQNUpdater` runs the hand-differentiated fused step
(:mod:`hermpdqn.objectives._fused`) for :class:`~hermpdqn.objectives.pdqn.PDQNLoss` over the
built-in networks. A research loss that overrides ``forward`` or ``losses``, or a network of its
own, goes through autograd; with ``compile_step`` (``optim.compile_update``) it goes through
this module, in the spirit of TorchRL's ``compile_with_warmup``: the same loss, gradients,
clipping, Adam and soft update as the eager autograd path, in one of two forms.

**One graph per call** (``graphs == 1``), where the loss evaluates the networks through
:meth:`PDQNLoss._weights` (any loss that calls ``_actor``, ``_qvalues`` or ``_taken_qvalue``
with its weight sets, as the built-in losses do; over the built-in networks or networks of one's
own, which run through ``torch.func.functional_call`` then):
``torch.func.grad`` of the loss with respect to the online weights, handed to the loss as plain
tensors (``PDQNLoss._weight_views``), then clipping, both Adam steps and the soft update of both
targets, all in one ``fullgraph`` graph, ``steps_per_call`` consecutive steps unrolled in it. No
autograd engine runs between graphs and the per-call cost (dynamo's guards, the runtime
wrappers) is paid once per call. Whether the loss qualifies is checked on the first batch, once,
eagerly: the loss runs with the weights replaced by fresh leaves, and if any real parameter
still receives a gradient (the loss calls a network some other way, e.g. a module directly
with its own parameters), the update takes the second form, so no gradient is ever lost.

**Two graphs per step** (``graphs == 2``) for every other loss and network:

1. the loss's ``forward`` on the batch (any subclass; a graph break in research code only splits
   the graph), whose backward AOTAutograd compiles alongside; ``backward()`` runs between the
   graphs, as autograd needs;
2. gradient clipping, both Adam steps and the soft update of both targets, one graph without
   autograd (``fullgraph``: it is ours).

Choices that differ from ``torch.compile``'s defaults, all for speed on CPU:

* The two-graph form's forward is split from its backward with AOTAutograd's
  ``default_partition`` (it saves what the forward computed), not the min-cut partitioner, which
  saves the activations' boolean masks (``h > 0`` of a ReLU or leaky ReLU) instead of the
  activations: Inductor's CPU kernels store booleans far slower than floats, enough to make the
  compiled forward slower than the eager one (benchmarks/update_throughput.py measures the paths).
* Adam is ``torch.optim.adam.adam``, PyTorch's functional Adam (foreach, with tensor learning
  rates), called on the optimisers' own state: ``Optimizer.step`` breaks the graph on purpose
  (twice per optimiser), and a float learning rate would recompile the graph at every change of
  ``optim.lr_schedule``. The optimisers, their ``param_groups`` and ``state_dict`` stay the
  source of truth, so checkpoints and the schedule work unchanged.
* The one-graph form clips with the formula of ``clip_grads_with_norm_`` written out, because
  that function reads ``.grad`` of parameters, and ``torch.func.grad`` returns the gradients
  instead of setting ``.grad``.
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

from hermpdqn.objectives.vec_isa import inductor_options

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


#: PDQNLoss's attribute names of the four weight sets, in the order the one-graph form passes them.
_WEIGHT_SETS = (
    "qvalue_network_params",
    "actor_network_params",
    "target_qvalue_network_params",
    "target_actor_network_params",
)


class CompiledAutogradStep:
    """Autograd updates of ``updater`` through compiled graphs (see the module docstring).

    The same update as :meth:`PDQNUpdater._step`'s autograd branch, to float rounding: the loss
    and both losses' gradients, ``clip_grad_norm_`` of each network (its norm before clipping in
    the metrics), Adam of each network and the soft update of both targets. One graph per call
    where the loss reads its weights through ``PDQNLoss._weights`` (checked on the first batch),
    ``steps_per_call`` steps per call in :meth:`step_many`; two graphs per step otherwise. A
    compilation that fails falls back, with one warning, from one graph to two and from two to
    the eager step, as the fused step does.
    """

    def __init__(self, updater: PDQNUpdater, *, steps_per_call: int = 1) -> None:
        self.updater = updater
        self.steps_per_call = int(steps_per_call)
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
        device = _device(self.optimizers[0])
        self._forward_fn = torch.compile(
            self._forward,
            options=inductor_options(
                device, custom_partitioner_fn=_SaveForwardValues(), cpp_wrapper=True
            ),
        )
        self._apply_fn = torch.compile(
            self._apply, fullgraph=True, options=inductor_options(device)
        )
        self._steps_fn = torch.compile(
            self._functional_steps, fullgraph=True, options=inductor_options(device)
        )
        self.compiled = True
        #: 1 (one graph per call), 2 (two graphs per step); None before the first step decides
        self.graphs: int | None = None
        self._graphs_run: set[int] = set()  # the step counts per call whose graph has run
        #: wall-clock of the first steps (the compilation of the graphs), None before them
        self.compile_seconds: float | None = None

    # ------------------------------------------------------------------ one graph per call
    def _weight_lists(self) -> tuple[list[Tensor], ...]:
        """The four weight sets (online Q, online actor, their targets), each in the order
        ``PDQNLoss._weights`` hands them to the networks."""
        loss = self.updater.loss
        wkeys = (loss._q_wkeys, loss._actor_wkeys, loss._q_wkeys, loss._actor_wkeys)
        return tuple(
            [getattr(loss, name).get(k) for k in keys]
            for name, keys in zip(_WEIGHT_SETS, wkeys, strict=True)
        )

    def _reads_weights_through_views(self, batch: TensorDictBase) -> bool:
        """Whether the loss's gradients all flow through ``PDQNLoss._weights``: run eagerly on
        ``batch`` with the online weights replaced by fresh leaves, no real parameter may
        receive a gradient (nothing is applied)."""
        loss = self.updater.loss
        if not hasattr(loss, "_weight_views") or not hasattr(loss, "_q_wkeys"):
            return False
        sets = self._weight_lists()
        leaves = [[w.detach().clone().requires_grad_(True) for w in ws] for ws in sets[:2]]
        params = [*self.updater.qvalue_params, *self.updater.actor_params]
        try:
            loss._weight_views = dict(zip(_WEIGHT_SETS, [*leaves, *sets[2:]], strict=True))
            out = loss(batch)
            total = out["loss_qvalue"] + out["loss_actor"]
            grads = torch.autograd.grad(total, [*params, *leaves[0], *leaves[1]], allow_unused=True)
        except Exception:  # a loss this check cannot run: the general form
            return False
        finally:
            loss._weight_views = None
        through_params = grads[: len(params)]
        through_views = grads[len(params) :]
        return all(g is None for g in through_params) and any(g is not None for g in through_views)

    def _functional_steps(
        self,
        params: tuple[list[Tensor], list[Tensor]],
        targets: tuple[list[Tensor], list[Tensor]],
        perms: tuple[list[int], list[int]],
        states: tuple[tuple[list[Tensor], list[Tensor], list[Tensor]], ...],
        lrs: list[Tensor],
        constants: tuple[tuple[float, float, float, float, bool], ...],
        batches: tuple[TensorDictBase, ...],
    ) -> tuple[dict[str, Tensor], list[Tensor]]:
        """``len(batches)`` consecutive updates; the last one's loss outputs and norms."""
        loss = self.updater.loss

        def total_loss(q: list[Tensor], a: list[Tensor], batch: TensorDictBase):
            views = ([q[i] for i in perms[0]], [a[i] for i in perms[1]], *targets)
            loss._weight_views = dict(zip(_WEIGHT_SETS, views, strict=True))
            out = loss(batch)
            loss._weight_views = None
            aux = {k: v.detach() for k, v in out.items()}
            return out["loss_qvalue"] + out["loss_actor"], aux

        aux: dict[str, Tensor] = {}
        norms: list[Tensor] = []
        for batch in batches:
            # The batch is closed over, not an argument: torch.func.grad flattens its arguments
            # as pytrees, and a TensorDict's flattening adds guards on tensordict's internal
            # constructor table, which other TensorDict code grows (a recompile each time).
            grad_fn = torch.func.grad(
                lambda q, a, b=batch: total_loss(q, a, b), argnums=(0, 1), has_aux=True
            )
            grads, aux = grad_fn(params[0], params[1])
            with torch.no_grad():
                norms = []
                for max_norm, ps, gs, (m, v, steps), lr, consts in zip(
                    self.max_norms, params, grads, states, lrs, constants, strict=True
                ):
                    gs = list(gs)
                    if max_norm is not None:
                        norm = torch.nn.utils.get_total_norm(gs, foreach=True)
                        # clip_grads_with_norm_ written out: it reads .grad (module docstring)
                        torch._foreach_mul_(gs, torch.clamp(max_norm / (norm + 1e-6), max=1.0))
                        norms.append(norm)
                    _adam(ps, gs, (m, v, steps), lr, consts)
                soft = self.updater.soft_update
                torch._foreach_lerp_(soft._foreach_targets, soft._foreach_sources, soft.tau)
        return aux, norms

    def _run_one_graph(self, batches: Sequence[TensorDictBase]) -> TensorDict:
        up = self.updater
        aux, norms = self._steps_fn(
            (up.qvalue_params, up.actor_params),
            self._targets,
            self._perms,
            self._adam_state(),
            self._write_lrs(),
            self._adam_constants(),
            tuple(batches),
        )
        return self._metrics(aux, norms)

    # ------------------------------------------------------------------ two graphs per step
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
        for max_norm, ps, state, lr, consts in zip(
            self.max_norms, params, states, lrs, constants, strict=True
        ):
            grads = [p.grad for p in ps]
            if max_norm is not None:
                norm = torch.nn.utils.get_total_norm(grads, foreach=True)
                torch.nn.utils.clip_grads_with_norm_(ps, max_norm, norm, foreach=True)
                norms.append(norm)
            _adam(ps, grads, state, lr, consts)
        soft = self.updater.soft_update
        torch._foreach_lerp_(soft._foreach_targets, soft._foreach_sources, soft.tau)
        return norms

    def _run_two_graphs(self, batch: TensorDictBase) -> TensorDict:
        up = self.updater
        params = (up.qvalue_params, up.actor_params)
        total, out = self._forward_fn(batch)
        for p in (*params[0], *params[1]):  # as zero_grad(set_to_none=True) on the eager path
            p.grad = None
        total.backward()
        norms = self._apply_fn(
            params, self._adam_state(), self._write_lrs(), self._adam_constants()
        )
        return self._metrics(dict(out.items()), norms)

    # ------------------------------------------------------------------ shared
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

    def _metrics(self, out: dict[str, Tensor], norms: list[Tensor]) -> TensorDict:
        metrics = dict(out)
        names = [
            n for n, c in zip(("qvalue", "actor"), self.max_norms, strict=True) if c is not None
        ]
        for name, norm in zip(names, norms, strict=True):
            metrics[f"grad_norm_{name}"] = norm
        return TensorDict(metrics, batch_size=[])

    def _decide(self, batch: TensorDictBase) -> None:
        self.graphs = 1 if self._reads_weights_through_views(batch) else 2
        if self.graphs == 1:
            up = self.updater
            sets = self._weight_lists()
            self._targets = (sets[2], sets[3])
            # where each of _weights' online tensors sits in its optimiser's parameter list
            self._perms = tuple(
                [next(i for i, p in enumerate(plist) if p is w) for w in ws]
                for ws, plist in zip(sets[:2], (up.qvalue_params, up.actor_params), strict=True)
            )
        logger.info(
            "compiled autograd update: %s",
            f"one graph per call ({self.steps_per_call} step(s) per call)"
            if self.graphs == 1
            else "two graphs per step (the loss reads weights outside PDQNLoss._weights)",
        )

    def _timed_first(self, key: int, fn: Any, *args: Any) -> TensorDict:
        """``fn(*args)``; the first call of each graph is added to :attr:`compile_seconds`."""
        if key in self._graphs_run:
            return fn(*args)
        t0 = time.perf_counter()
        out = fn(*args)
        self.compile_seconds = (self.compile_seconds or 0.0) + time.perf_counter() - t0
        self._graphs_run.add(key)
        return out

    def step_many(self, batches: Sequence[TensorDictBase]) -> TensorDict | None:
        """Updates on ``batches`` in order, the last one's metrics (None if empty): in the
        one-graph form ``steps_per_call`` at a time through one graph (the remainder through
        the one-step graph), otherwise one :meth:`step` each. The same updates either way."""
        metrics: TensorDict | None = None
        done = 0
        n = self.steps_per_call
        if batches and self.graphs is None and self.compiled:
            self._decide(batches[0])
        while self.compiled and self.graphs == 1 and n > 1 and done + n <= len(batches):
            chunk = batches[done : done + n]
            try:  # fullgraph: a failure happens before anything is executed
                metrics = self._timed_first(n, self._run_one_graph, chunk)
            except Exception as err:
                if n in self._graphs_run:
                    raise
                self._fall_back(err)
                break
            done += n
        for batch in batches[done:]:
            metrics = self.step(batch)
        return metrics

    def step(self, batch: TensorDictBase) -> TensorDict:
        """One update on ``batch``; the metrics of :meth:`PDQNUpdater.step`."""
        if self.compiled and self.graphs is None:
            self._decide(batch)
        if not self.compiled:
            return self.updater._autograd_step(batch)
        if self.graphs == 1:
            key, run, args = 1, self._run_one_graph, ((batch,),)
        else:
            key, run, args = -1, self._run_two_graphs, (batch,)
        try:
            return self._timed_first(key, run, *args)
        except Exception as err:
            if key in self._graphs_run:
                raise  # not a compilation failure: the graph has run before
            # Nothing was applied: the weights change only in a fullgraph graph, whose
            # compilation finishes before it runs.
            self._fall_back(err)
            return self.step(batch)

    def _fall_back(self, err: Exception) -> None:
        """After a failed compilation: from one graph to two, from two to the eager step."""
        self.updater.loss._weight_views = None
        if self.graphs == 1:
            logger.warning(
                "torch.compile of the autograd update as one graph failed (%s); two graphs "
                "per step instead",
                err,
            )
            self.graphs = 2
            return
        logger.warning("torch.compile of the autograd update failed (%s); running it eagerly", err)
        self.compiled = False


def _adam(
    params: list[Tensor],
    grads: list[Tensor],
    state: tuple[list[Tensor], list[Tensor], list[Tensor]],
    lr: Tensor,
    constants: tuple[float, float, float, float, bool],
) -> None:
    """``torch.optim.Adam``'s step on its own state (foreach, capturable: a tensor rate)."""
    beta1, beta2, eps, weight_decay, maximize = constants
    exp_avgs, exp_avg_sqs, steps = state
    functional_adam(
        params, grads, exp_avgs, exp_avg_sqs, [], steps,
        foreach=True, capturable=True, differentiable=False, fused=None,
        grad_scale=None, found_inf=None, has_complex=False, amsgrad=False,
        beta1=beta1, beta2=beta2, lr=lr, weight_decay=weight_decay, eps=eps,
        maximize=maximize,
    )  # fmt: skip


def _device(optim: torch.optim.Optimizer) -> torch.device:
    return optim.param_groups[0]["params"][0].device
