"""A fused, hand-differentiated update step for the built-in P-DQN / MP-DQN networks.

:class:`~hermpdqn.objectives.PDQNUpdater` uses this when both networks are the ones of
:mod:`hermpdqn.modules` (:class:`~hermpdqn.modules.ActorParamNet` with
:class:`~hermpdqn.modules.MultiPassQNet` or :class:`~hermpdqn.modules.SinglePassQNet`). It computes
the same gradients as autograd through :meth:`PDQNLoss.forward` (eqs. 13-15, inverting gradients,
gradient-norm clipping, Adam, soft target updates) but

- differentiates the small MLPs by hand (``dW = dzᵀ·a``, ``da = dz·W``, leaky-ReLU masks), so no
  autograd graph is built and every gradient is written once, straight into a flat buffer;
- runs the Q-loss rows (stored action) and the actor-loss rows (the K multi-pass copies of the
  actor's parameters, or one single-pass copy) through the Q-network as *one* batch: both read the
  same online weights, the first layer's feature part ``W_f·f + b`` is computed once for all rows,
  and the weight gradients are taken from the Q-loss rows only, which is exactly what the frozen
  Q-network of eq. 15 means (the actor loss gives no Q weight a gradient);
- keeps all weights, gradients, Adam moments and target weights as views into flat buffers, so
  clipping, Adam and the soft update are a handful of ops instead of one per tensor.

For networks this small the update is bound by per-op overhead (about 100 ops remain, from about
300 with autograd and ``torch.optim``), which is why this exists; any other network goes through
the autograd path, which is also the reference the tests compare this one against.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from hermpdqn.modules.goal_features import feature_fn
from hermpdqn.modules.networks import ActorParamNet
from hermpdqn.modules.qnets import MultiPassQNet, SinglePassQNet

_leaky_relu_backward = torch.ops.aten.leaky_relu_backward.default
logger = logging.getLogger(__name__)

# The threshold of the large products, the precisions and the libraries live with their choice
# (one place); the threshold's measurements are in benchmarks/RESULTS.md ("The compiled update's
# speed options").
from hermpdqn.objectives import precision as _precision  # noqa: E402
from hermpdqn.objectives._onednn import onednn_available, onednn_linear  # noqa: E402
from hermpdqn.objectives.graph_cache import GraphCache  # noqa: E402
from hermpdqn.objectives.precision import LARGE_PRODUCT_MACS  # noqa: E402
from hermpdqn.objectives.vec_isa import inductor_options  # noqa: E402

MATMUL_LIBRARIES = tuple(v for v in _precision.MATMUL_LIBRARIES if v != "auto")
"""Which library runs the fused step's large float32 products: torch's BLAS (``torch.mm``) or
oneDNN (:mod:`hermpdqn.objectives._onednn`)."""


def check_matmul_library(value: object) -> None:
    """ValueError unless ``value`` is one of :data:`MATMUL_LIBRARIES`."""
    if value not in MATMUL_LIBRARIES:
        raise ValueError(f"matmul_library must be one of {MATMUL_LIBRARIES}, got {value!r}")
    if value == "onednn" and not onednn_available():
        raise ValueError("matmul_library='onednn' needs a torch build with oneDNN (mkldnn)")


def _is_large(a: Tensor, b: Tensor) -> bool:
    """Whether ``a @ b`` has at least :data:`LARGE_PRODUCT_MACS` multiply-adds (static shapes:
    decided once per trace)."""
    return a.shape[0] * a.shape[1] * b.shape[1] >= LARGE_PRODUCT_MACS


MATMUL_PRECISIONS = tuple(p for p in _precision.MATMUL_PRECISIONS if p != "auto")
"""The precisions the fused step runs (``optim.matmul_precision`` less ``auto``, which the app
resolves first)."""


def check_matmul_precision(value: object) -> None:
    """ValueError unless ``value`` is one of :data:`MATMUL_PRECISIONS`."""
    if value not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul_precision must be one of {MATMUL_PRECISIONS}, got {value!r}")


def check_steps_per_call(value: object) -> None:
    """ValueError unless ``value`` is a positive int (a bool is not)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"steps_per_call must be a positive int, got {value!r}")


def fused_supported(actor: nn.Module, qnet: nn.Module) -> bool:
    """Whether :class:`FusedPDQNStep` can run these networks (exact built-in classes only)."""
    return type(actor) is ActorParamNet and type(qnet) in (MultiPassQNet, SinglePassQNet)


def _flatten(tensors: Sequence[Tensor]) -> Tensor:
    """Move ``tensors`` (in place, keeping their identity) into views of one new flat buffer."""
    total = sum(t.numel() for t in tensors)
    flat = torch.empty(total, dtype=tensors[0].dtype, device=tensors[0].device)
    offset = 0
    for t in tensors:
        n = t.numel()
        view = flat[offset : offset + n].view_as(t)
        view.copy_(t.data)
        t.data = view
        offset += n
    return flat


def _views(flat: Tensor, like: Sequence[Tensor]) -> list[Tensor]:
    out, offset = [], 0
    for t in like:
        n = t.numel()
        out.append(flat[offset : offset + n].view_as(t))
        offset += n
    return out


class FusedPDQNStep:
    """Owns the flat buffers of one :class:`PDQNUpdater` and runs its update (see module doc).

    Args:
        loss: the :class:`~hermpdqn.objectives.PDQNLoss` (built-in networks, see
            :func:`fused_supported`).
        actor_optim, qvalue_optim: the updater's Adam optimisers. They keep their
            ``param_groups`` (learning rates are read from them every step, so schedulers work)
            and their ``state_dict``/``load_state_dict`` behaviour: their per-parameter state is
            written from the flat buffers before ``state_dict()`` and read back after
            ``load_state_dict()``.
        actor_max_grad_norm, qvalue_max_grad_norm: clip thresholds (``None``: no clipping).
        tau: soft-update rate.
        matmul_precision: ``"float32"`` (default: every product in float32), ``"bfloat16"``:
            the large matrix products (at least :data:`LARGE_PRODUCT_MACS` multiply-adds) of both
            networks' forward and backward passes, online and target, take bfloat16 inputs and
            give bfloat16-rounded results (accumulated in float32), about 3 significant digits
            instead of 7; or ``"bfloat16_backward"``: only the backward pass's large products
            (the gradients with respect to the activations and the weights), the forward passes
            float32. Weights, gradients, the losses, Adam and the soft updates stay float32.
            Faster on CPUs with bfloat16 matrix units (AMX) or AVX-512 bfloat16 instructions,
            several times slower on others (benchmarks/RESULTS.md, update_variants); it changes
            the numerics, so runs are not comparable bit for bit with float32 ones. Rounding the
            forward passes moves the gradients most: with the forward passes in float32, one
            relay update's gradients are several times closer to float32's (tested).
        custom_target: call ``loss.td_target`` for the target (a subclass's own) instead of
            computing eq. 14 inline.
        matmul_library: ``"blas"`` (default: float32 products through ``torch.mm``, torch's
            BLAS) or ``"onednn"``: the large float32 products (at least
            :data:`LARGE_PRODUCT_MACS` multiply-adds; the target networks' too) through oneDNN
            (:mod:`hermpdqn.objectives._onednn`), faster where the BLAS leaves AVX-512 unused.
            Still float32, summed in another order: the numbers differ from ``"blas"``'s by float
            rounding.
    """

    def __init__(
        self,
        loss: nn.Module,
        actor_optim: torch.optim.Adam,
        qvalue_optim: torch.optim.Adam,
        actor_max_grad_norm: float | None,
        qvalue_max_grad_norm: float | None,
        tau: float,
        matmul_precision: str = "float32",
        custom_target: bool = False,
        matmul_library: str = "blas",
    ) -> None:
        check_matmul_precision(matmul_precision)
        check_matmul_library(matmul_library)
        self.matmul_precision = matmul_precision
        self.matmul_library = matmul_library
        self._onednn = matmul_library == "onednn"
        # A loss subclass with its own td_target (a double-Q target, say): the step calls it for
        # the target instead of computing eq. 14 inline. The target carries no gradient, so the
        # hand-differentiated losses and gradients stay exact for any target.
        self.custom_target = bool(custom_target)
        # Large products in bfloat16: in the forward passes with ``bfloat16`` only, in the
        # backward pass with both (``bfloat16_backward`` keeps the forward passes float32).
        self._bf16_forward = matmul_precision == "bfloat16"
        self._bf16_backward = matmul_precision in ("bfloat16", "bfloat16_backward")
        self.loss = loss
        self.actor_net: ActorParamNet = loss.actor_network.module
        self.qnet: MultiPassQNet | SinglePassQNet = loss.qvalue_network.module
        self.actor_optim, self.qvalue_optim = actor_optim, qvalue_optim
        self.actor_max_grad_norm = actor_max_grad_norm
        self.qvalue_max_grad_norm = qvalue_max_grad_norm
        self.tau = float(tau)
        self.multipass = type(self.qnet) is MultiPassQNet
        # Multi-pass actor copies in this order: actions with parameters first, then the
        # parameterless ones (CATCH), whose copies carry no actor parameter at all: eq. 15's
        # gradient gets nothing from them, so they are run forward (for the loss value) but left
        # out of the backward pass (relay: 3 of 4 row blocks instead of 4).
        if self.multipass:
            slots = self.qnet.action_param_slots
            with_params = [k for k, sl in enumerate(slots) if sl]
            self._copy_order = with_params + [k for k, sl in enumerate(slots) if not sl]
            self._n_param_copies = len(with_params)
        self._layout()
        actor_optim.register_state_dict_pre_hook(self._write_optim_state)
        qvalue_optim.register_state_dict_pre_hook(self._write_optim_state)
        actor_optim.register_load_state_dict_post_hook(self._read_optim_state)
        qvalue_optim.register_load_state_dict_post_hook(self._read_optim_state)
        self._dout_cache: dict[tuple[int, torch.device], Tensor] = {}
        self._compute_fn = self._compute
        self._apply_fn: Callable[..., dict[str, Tensor]] | None = None  # set by compile()
        self._apply_many_fn: Callable[..., dict[str, Tensor]] | None = None  # steps_per_call > 1
        self._graphs_run: set[str] = set()  # the compiled graphs ("one", "many") that have run
        self._graph_cache: GraphCache | None = None  # set by compile()
        self._compile_kwargs: dict[str, object] = {}
        self.steps_per_call = 1
        """Gradient steps per call of the compiled graph in :meth:`step_many` (see compile)."""
        self.compile_seconds: float | None = None
        """Wall-clock of the first call of each compiled graph (its compilation + its steps),
        summed; None until one has run."""
        self._adam_constants = self._read_adam_constants()

    # ------------------------------------------------------------------ buffers
    def _layout(self) -> None:
        """Lay out weights, targets, grads and Adam moments as views of flat buffers."""
        loss = self.loss
        self._params = [loss.actor_network_params.get(k) for k in loss._actor_wkeys] + [
            loss.qvalue_network_params.get(k) for k in loss._q_wkeys
        ]
        if not all(p.requires_grad for p in self._params):
            raise ValueError("the fused update needs every network weight to require grad")
        targets = [loss.target_actor_network_params.get(k) for k in loss._actor_wkeys] + [
            loss.target_qvalue_network_params.get(k) for k in loss._q_wkeys
        ]
        n_actor = len(loss._actor_wkeys)
        self.flat = _flatten(self._params)
        self.target_flat = _flatten(targets)
        self.grad_flat = torch.zeros_like(self.flat)
        self.exp_avg = torch.zeros_like(self.flat)
        self.exp_avg_sq = torch.zeros_like(self.flat)
        n_a = sum(p.numel() for p in self._params[:n_actor])
        self._segments = {
            id(self.actor_optim): (slice(0, n_a), self._params[:n_actor]),
            id(self.qvalue_optim): (slice(n_a, self.flat.numel()), self._params[n_actor:]),
        }
        self.steps = [torch.zeros((), dtype=torch.float32) for _ in range(2)]
        # Weight lists as forward_with takes them: plain (non-Parameter) views, so nothing here
        # is recorded by autograd.
        weights = _views(self.flat, self._params)
        tweights = _views(self.target_flat, targets)
        grads = _views(self.grad_flat, self._params)
        self.wa, self.wq = weights[:n_actor], weights[n_actor:]
        self.ta, self.tq = tweights[:n_actor], tweights[n_actor:]
        self.ga, self.gq = grads[:n_actor], grads[n_actor:]
        self.g_actor, self.g_q = self.grad_flat[:n_a], self.grad_flat[n_a:]
        self.p_actor, self.p_q = self.flat[:n_a], self.flat[n_a:]
        self.m_actor, self.m_q = self.exp_avg[:n_a], self.exp_avg[n_a:]
        self.v_actor, self.v_q = self.exp_avg_sq[:n_a], self.exp_avg_sq[n_a:]
        self._ptrs = [p.data_ptr() for p in self._params] + [t.data_ptr() for t in targets]
        self._targets = targets
        if self.custom_target:
            # the loss's own td_target reads these views (see PDQNLoss._weight_views)
            loss._weight_views = {
                "actor_network_params": self.wa,
                "target_actor_network_params": self.ta,
                "qvalue_network_params": self.wq,
                "target_qvalue_network_params": self.tq,
            }

    def _layout_intact(self) -> bool:
        """False if a weight's storage moved (``module.to(...)`` and the like)."""
        return [t.data_ptr() for t in (*self._params, *self._targets)] == self._ptrs

    def relayout(self) -> None:
        """Rebuild the flat buffers after weights were replaced; Adam moments are carried over."""
        m, v, steps = self.exp_avg.clone(), self.exp_avg_sq.clone(), [s.clone() for s in self.steps]
        self._layout()
        self.exp_avg.copy_(m)
        self.exp_avg_sq.copy_(v)
        self.steps = steps

    def _write_optim_state(self, optim: torch.optim.Optimizer) -> None:
        seg, params = self._segments[id(optim)]
        step = self.steps[0 if optim is self.actor_optim else 1]
        optim.state.clear()
        if float(step) == 0:
            return  # as torch's Adam before its first step: no state
        m, v = _views(self.exp_avg[seg], params), _views(self.exp_avg_sq[seg], params)
        for p, mp, vp in zip(params, m, v, strict=True):
            optim.state[p] = {"step": step.clone(), "exp_avg": mp, "exp_avg_sq": vp}

    def _read_optim_state(self, optim: torch.optim.Optimizer) -> None:
        seg, params = self._segments[id(optim)]
        step = self.steps[0 if optim is self.actor_optim else 1]
        m, v = _views(self.exp_avg[seg], params), _views(self.exp_avg_sq[seg], params)
        states = [optim.state.get(p, {}) for p in params]
        if not any(states):
            step.zero_()
            self.exp_avg[seg].zero_()
            self.exp_avg_sq[seg].zero_()
            return
        for st, mp, vp in zip(states, m, v, strict=True):
            mp.copy_(st["exp_avg"])
            vp.copy_(st["exp_avg_sq"])
        step.fill_(float(states[0]["step"]))
        self._write_optim_state(optim)

    # ------------------------------------------------------------------ the step
    def _dout_rows(self, b: int, device: torch.device) -> Tensor:
        """∂(loss_actor)/∂(Q-net output) of the actor rows: -1/B at the outputs eq. 15 sums."""
        key = (b, device)
        if key not in self._dout_cache:
            k = self.qnet.num_actions
            if self.multipass:  # copy i (action order[i]) contributes its own output order[i]
                eye = torch.eye(k, device=device)[self._copy_order]
                d = eye[:, None, :].expand(k, b, k)
            else:  # one copy, every output
                d = torch.ones(1, b, k, device=device)
            self._dout_cache[key] = (-d / b).reshape(-1, k).contiguous()
        return self._dout_cache[key]

    def _low_precision(self, a: Tensor, b: Tensor, *, backward: bool) -> bool:
        """Whether ``a @ b``, a product of the forward or (``backward``) the backward pass, runs
        in bfloat16 (shapes are static: decided once per trace)."""
        enabled = self._bf16_backward if backward else self._bf16_forward
        return enabled and _is_large(a, b)

    def _through_onednn(self, a: Tensor, b: Tensor) -> bool:
        """Whether the float32 product ``a @ b`` runs through oneDNN (``matmul_library``)."""
        return self._onednn and _is_large(a, b)

    def _mm(self, a: Tensor, b: Tensor, out: Tensor | None = None, *, backward: bool) -> Tensor:
        """``a @ b`` (into ``out`` if given), in bfloat16 where :meth:`_low_precision`."""
        if self._low_precision(a, b, backward=backward):
            r = torch.mm(a.to(torch.bfloat16), b.to(torch.bfloat16))
            return r.float() if out is None else out.copy_(r)
        if self._through_onednn(a, b):
            r = onednn_linear(a, b.t(), None)
            return r if out is None else out.copy_(r)
        return torch.mm(a, b) if out is None else torch.mm(a, b, out=out)

    def _weight_grad(self, dz: Tensor, a: Tensor, out: Tensor) -> Tensor:
        """``out <- dzᵀ·a``: a layer's weight gradient [out, in] from ∂L/∂z [B, out] and its
        input a [B, in].

        Where the layer has few inputs (the first layers: 14-17 features for 128-256 units) the
        float32 product is taken as ``(aᵀ·dz)ᵀ``: the same sums, but MKL's one-thread sgemm
        computes a wide, short result faster than a tall, narrow one (benchmarks/RESULTS.md,
        section ``update_variants_amd-epyc``). Inside the
        compiled graph the transposed copy into ``out`` is one small fused loop.
        """
        if not self._low_precision(dz.t(), a, backward=True) and 4 * a.shape[1] <= dz.shape[1]:
            return out.copy_(torch.mm(a.t(), dz).t())
        return self._mm(dz.t(), a, out=out, backward=True)

    def _param_grad(self, dz: Tensor, w_params: Tensor) -> Tensor:
        """``dz·W_p``: ∂L/∂(action parameters) [R, P] through the Q-network's first layer,
        whose parameter columns ``W_p`` [H, P] are a narrow, strided slice of its weight.

        The product runs with ``W_p`` copied column-major (``P·H`` numbers): MKL's sgemm takes
        such a narrow product several times faster than with the row-major slice
        (benchmarks/RESULTS.md, section ``update_variants_amd-epyc``).
        """
        if self._low_precision(dz, w_params, backward=True):
            return self._mm(dz, w_params, backward=True)
        return torch.mm(dz, w_params.t().contiguous().t())

    def _addmm(self, bias: Tensor, a: Tensor, b: Tensor) -> Tensor:
        """``bias + a @ b``, the product in bfloat16 where :meth:`_low_precision`."""
        if self._low_precision(a, b, backward=False):
            return torch.mm(a.to(torch.bfloat16), b.to(torch.bfloat16)).float().add_(bias)
        if self._through_onednn(a, b):
            return onednn_linear(a, b.t(), bias)
        return torch.addmm(bias, a, b)

    def _actor_forward(
        self, features: Tensor, weights: Sequence[Tensor] | None = None
    ) -> tuple[Tensor, list[Tensor], Tensor]:
        """Actor MLP (online weights unless ``weights``): (pre-bound output z, activations,
        bounded x)."""
        net = self.actor_net
        w = self.wa if weights is None else weights
        acts = [features]
        x = features
        for i in range(len(net.hidden)):
            x = F.leaky_relu(self._addmm(w[2 * i + 1], x, w[2 * i].t()), net.negative_slope)
            acts.append(x)
        z = self._addmm(w[-1], x, w[-2].t())
        if net.bound == "tanh":
            t = torch.tanh(z)
            return t, acts, net.low + (net.high - net.low) * (t + 1.0) * 0.5
        return z, acts, z

    def _actor_backward(self, dx: Tensor, z: Tensor, x: Tensor, acts: list[Tensor]) -> None:
        """Gradients of the actor weights into ``self.ga`` from ∂L/∂x (bound rule included)."""
        net, w, g = self.actor_net, self.wa, self.ga
        if net.bound == "tanh":  # z holds tanh(pre-activation) here
            dz = dx * ((net.high - net.low) * 0.5) * (1.0 - z * z)
        else:
            # InvertGradients (Hausknecht & Stone 2016), same rule as the autograd Function.
            width = net.high - net.low
            dz = dx * torch.where(dx < 0, (net.high - x) / width, (x - net.low) / width)
        self._weight_grad(dz, acts[-1], g[-2])
        torch.sum(dz, 0, out=g[-1])
        da = self._mm(dz, w[-2], backward=True)
        for i in range(len(net.hidden) - 1, -1, -1):
            dz = _leaky_relu_backward(da, acts[i + 1], net.negative_slope, True)
            self._weight_grad(dz, acts[i], g[2 * i])
            torch.sum(dz, 0, out=g[2 * i + 1])
            if i > 0:
                da = self._mm(dz, w[2 * i], backward=True)

    def _target_q_values(self, feats: Tensor, x: Tensor) -> Tensor:
        """All K action values [B, K] of the target Q-network, as its ``forward_with`` computes
        them, with the products through :meth:`_mm` (used for bfloat16 products only: the
        float32 step calls ``forward_with`` itself, so its numbers stay those of the module)."""
        qnet, w = self.qnet, self.tq
        f_dim = qnet.in_features
        if self.multipass:
            k, b = qnet.num_actions, feats.shape[0]
            w0 = w[0]
            shared = self._addmm(w[1], feats, w0[:, :f_dim].t())
            p_rows = (x.unsqueeze(0) * qnet.param_mask.unsqueeze(1)).reshape(k * b, -1)
            z1 = self._mm(p_rows, w0[:, f_dim:].t(), backward=False).view(k, b, -1).add_(shared)
            h = qnet.activation(z1.view(k * b, -1))
            for i in range(1, len(qnet.hidden)):
                h = qnet.activation(self._addmm(w[2 * i + 1], h, w[2 * i].t()))
            # Q[k, b] = <h[k, b], W_out[k]> + b_out[k] (a batched dot product, kept float32)
            q = torch.baddbmm(w[-1][:, None, None], h.view(k, b, -1), w[-2].unsqueeze(-1))
            return q.squeeze(-1).t()
        h = torch.cat([feats, x], -1)
        for i in range(len(qnet.hidden)):
            h = qnet.activation(self._addmm(w[2 * i + 1], h, w[2 * i].t()))
        return self._addmm(w[-1], h, w[-2].t())

    def _hidden_activation(self, z: Tensor, norms: list[tuple[Tensor, Tensor, Tensor]]) -> Tensor:
        """A Q-network hidden layer's output from its pre-activation ``z``: leaky ReLU, after a
        LayerNorm without scale and shift when the network has ``layer_norm`` (whose
        pre-activation, mean and 1/std are kept in ``norms`` for the backward pass)."""
        qnet = self.qnet
        if qnet.layer_norm:
            normed, mean, rstd = torch.ops.aten.native_layer_norm(
                z, [z.shape[-1]], None, None, qnet.LAYER_NORM_EPS
            )
            norms.append((z, mean, rstd))
            z = normed
        return F.leaky_relu(z, qnet.negative_slope)

    def _hidden_backward(
        self,
        da: Tensor,
        act: Tensor,
        norms: list[tuple[Tensor, Tensor, Tensor]],
        i: int,
        rows: int,
    ) -> Tensor:
        """∂L/∂(pre-activation) of hidden layer ``i``'s first ``rows`` rows from ∂L/∂(output)."""
        dz = _leaky_relu_backward(da, act[:rows], self.qnet.negative_slope, True)
        if self.qnet.layer_norm:
            z, mean, rstd = norms[i]
            dz = torch.ops.aten.native_layer_norm_backward(
                dz, z[:rows], [z.shape[-1]], mean[:rows], rstd[:rows], None, None,
                [True, False, False],
            )[0]  # fmt: skip
        return dz

    def _compute(
        self,
        feats: Tensor,
        next_feats: Tensor,
        reward: Tensor,
        terminated: Tensor,
        action_type: Tensor,
        stored_params: Tensor,
    ) -> dict[str, Tensor]:
        """Losses and diagnostics; writes the gradients of both networks into ``grad_flat``."""
        loss, qnet = self.loss, self.qnet
        b = feats.shape[0]
        # eq. 14 with the target networks (their forward_with, on the target views)
        if self.custom_target:
            target = loss.td_target(next_feats, reward, terminated)
        else:
            if self._bf16_forward or self._onednn:
                next_x = self._actor_forward(next_feats, self.ta)[2]
                next_q = self._target_q_values(next_feats, next_x)
            else:
                next_x = self.actor_net.forward_with(self.ta, next_feats)
                next_q = qnet.forward_with(self.tq, next_feats, next_x)
            target = loss.bootstrap(reward, terminated, next_q.amax(-1))
            if loss.target_bounds is not None:
                target = target.clamp_(*loss.target_bounds)

        # Forward: rows [0, B) are the Q-loss copy (stored action, eq. 13), rows [B, (C+1)B) the
        # C actor copies (eq. 15; C = K multi-pass copies, or 1 single-pass copy).
        z_a, acts_a, x = self._actor_forward(feats)
        wq, f_dim = self.wq, qnet.in_features
        w0 = wq[0]
        w0p = w0[:, f_dim:]
        if self.multipass:
            mask = qnet.param_mask
            copy_mask = mask[self._copy_order]
            taken = stored_params * mask[action_type]
            copies = (x.unsqueeze(0) * copy_mask.unsqueeze(1)).reshape(-1, x.shape[-1])
            n_back = 1 + self._n_param_copies  # row blocks through the backward pass
        else:
            taken, copies = stored_params, x
            n_back = 2
        p_rows = torch.cat([taken, copies], 0)
        n_copies = p_rows.shape[0] // b
        shared = self._addmm(wq[1], feats, w0[:, :f_dim].t())  # W_f·f + b, once for all rows
        z1 = (
            self._mm(p_rows, w0p.t(), backward=False)
            .view(n_copies, b, -1)
            .add_(shared)
            .view(n_copies * b, -1)
        )
        # With LayerNorm, norms[i] keeps (pre-activation, mean, 1/std) of hidden layer i.
        norms: list[tuple[Tensor, Tensor, Tensor]] = []
        h = self._hidden_activation(z1, norms)
        acts = [h]
        n_hidden = len(qnet.hidden)
        for i in range(1, n_hidden):
            h = self._hidden_activation(self._addmm(wq[2 * i + 1], h, wq[2 * i].t()), norms)
            acts.append(h)
        out = self._addmm(wq[-1], h, wq[-2].t())  # [(C+1)B, K]
        pred = out[:b].gather(1, action_type.unsqueeze(1)).squeeze(1)
        dout_actor = self._dout_rows(b, out.device)
        loss_actor = torch.dot(out[b:].reshape(-1), dout_actor.reshape(-1))
        diff = pred - target
        if loss.loss_function == "l2":
            loss_q = diff.square().mean()
            dpred = diff * (2.0 / b)
        else:
            loss_q = F.smooth_l1_loss(pred, target)
            dpred = diff.clamp(-1.0, 1.0) / b

        # Backward through the Q-network: the Q-loss rows for ∂/∂weights, those and the actor
        # copies that carry parameters for ∂/∂inputs (the first n_back row blocks).
        gq = self.gq
        rows = n_back * b
        dout = torch.cat(
            [
                torch.zeros_like(out[:b]).scatter_(1, action_type.unsqueeze(1), dpred[:, None]),
                dout_actor[: rows - b],
            ]
        )
        self._weight_grad(dout[:b], acts[-1][:b], gq[-2])
        torch.sum(dout[:b], 0, out=gq[-1])
        da = self._mm(dout, wq[-2], backward=True)
        for i in range(n_hidden - 1, 0, -1):
            dz = self._hidden_backward(da, acts[i], norms, i, rows)
            self._weight_grad(dz[:b], acts[i - 1][:b], gq[2 * i])
            torch.sum(dz[:b], 0, out=gq[2 * i + 1])
            da = self._mm(dz, wq[2 * i], backward=True)
        dz1 = self._hidden_backward(da, acts[0], norms, 0, rows)
        self._weight_grad(dz1[:b], torch.cat([feats, taken], 1), gq[0])
        torch.sum(dz1[:b], 0, out=gq[1])
        dx = self._param_grad(dz1[b:], w0p).view(n_back - 1, b, -1)
        dx = (dx * copy_mask[: n_back - 1].unsqueeze(1)).sum(0) if self.multipass else dx[0]
        self._actor_backward(dx, z_a, x, acts_a)

        metrics = {
            "loss_qvalue": loss_q,
            "loss_actor": loss_actor,
            "pred_value": pred.mean(),
            "target_value": target.mean(),
            "td_error": diff.abs().mean(),
        }
        return metrics

    def _compute_and_apply(
        self,
        feats: Tensor | tuple[Tensor, Tensor, Tensor],
        next_feats: Tensor | tuple[Tensor, Tensor, Tensor],
        reward: Tensor,
        terminated: Tensor,
        action_type: Tensor,
        stored_params: Tensor,
        adam: Tensor,
    ) -> dict[str, Tensor]:
        """:meth:`_compute`, clipping, Adam and the soft update as plain tensor ops: one graph.

        The compiled path. Eager, :meth:`step` runs the same rules through torch's fused Adam
        kernel and foreach ops instead; as one graph, inductor fuses the element-wise work of
        Adam, clipping and the soft update over the flat buffers into a few loops. ``adam``
        [2, 2]: the actor's and the Q-network's step size and square root of the second bias
        correction for this step (:meth:`_adam_scalars`). Adam is torch's rule
        (``torch.optim.Adam``, amsgrad off).
        ``feats`` / ``next_feats`` may be the (observation, achieved, desired) tensors of the
        built-in :class:`GoalFeatures`, which then run inside the graph too.
        """
        if isinstance(feats, tuple):
            gf = feature_fn(self.loss.goal_features)
            feats, next_feats = gf(*feats), gf(*next_feats)
        metrics = self._compute(feats, next_feats, reward, terminated, action_type, stored_params)
        for name, grad, max_norm in (
            ("grad_norm_qvalue", self.g_q, self.qvalue_max_grad_norm),
            ("grad_norm_actor", self.g_actor, self.actor_max_grad_norm),
        ):
            if max_norm is not None:
                norm = torch.linalg.vector_norm(grad)
                metrics[name] = norm
                grad.mul_((max_norm / (norm + 1e-6)).clamp(max=1.0))
        for i, ((beta1, beta2, eps, weight_decay, maximize), p, g, m, v) in enumerate(
            (
                (self._adam_constants[0], self.p_actor, self.g_actor, self.m_actor, self.v_actor),
                (self._adam_constants[1], self.p_q, self.g_q, self.m_q, self.v_q),
            )
        ):
            self.steps[i].add_(1)
            if maximize:
                g = -g
            if weight_decay:
                g = g + weight_decay * p
            m.lerp_(g, 1.0 - beta1)
            v.mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
            # adam[i] = (step size, sqrt of the second bias correction), from _adam_scalars
            denom = (v.sqrt() / adam[i, 1]).add_(eps)
            p.sub_(m / denom * adam[i, 0])
        self.target_flat.lerp_(self.flat, self.tau)
        return metrics

    def compile(
        self, steps_per_call: int = 1, graph_cache: GraphCache | None = None, **kwargs: object
    ) -> None:
        """Run the update through ``torch.compile`` (``kwargs`` go to it).

        The whole step (:meth:`_compute_and_apply`) is one compiled graph; with AMSGrad, which
        it does not implement, only the losses and gradients (:meth:`_compute`) are compiled.
        ``steps_per_call`` > 1 also compiles a graph of that many consecutive steps, which
        :meth:`step_many` uses (its first call compiles it: about ``steps_per_call`` times the
        one-step graph's compile time). ``graph_cache``: load both graphs from there where an
        earlier process saved them, and save them there otherwise
        (:class:`~hermpdqn.objectives.graph_cache.GraphCache`; its key must name this step's
        whole configuration).
        """
        check_steps_per_call(steps_per_call)
        kwargs.setdefault("dynamic", False)
        kwargs.setdefault("fullgraph", True)
        if self.flat.device.type == "cpu" and "mode" not in kwargs and "backend" not in kwargs:
            # Inductor's C++ wrapper calls the graph's ~100 small kernels from C++ instead of
            # Python: less overhead per step, and a cached graph loads faster; its first,
            # uncached compile is slower. Inductor's option only: another backend (e.g. the
            # tests' counting one) gets none.
            # inductor_options: inductor's check of the CPU's vector instructions, once per
            # machine (hermpdqn.objectives.vec_isa).
            kwargs.setdefault("options", inductor_options("cpu", cpp_wrapper=True))
        self._graphs_run = set()
        groups = (self.actor_optim.param_groups[0], self.qvalue_optim.param_groups[0])
        if any(g["amsgrad"] for g in groups):
            self._compute_fn = torch.compile(self._compute, **kwargs)  # type: ignore[arg-type]
            return
        # A saved graph needs one whole graph (fullgraph) of inductor's, the default here.
        whole = kwargs.get("fullgraph") and "backend" not in kwargs and "mode" not in kwargs
        self._graph_cache = graph_cache if whole else None
        self._compile_kwargs = kwargs
        self._apply_fn = torch.compile(self._compute_and_apply, **kwargs)  # type: ignore[arg-type]
        self.steps_per_call = steps_per_call
        self._apply_many_fn = None
        if steps_per_call > 1:
            self._apply_many_fn = torch.compile(  # type: ignore[call-overload]
                self._compute_and_apply_many, **kwargs
            )

    def _inputs(self, batch: TensorDictBase) -> tuple[Tensor, ...]:
        """The tensors the step reads from ``batch``: (reward, terminated, action type, stored
        parameters), each [B] or [B, P]."""
        k = self.loss.tensor_keys
        nxt = batch.get("next")
        reward = nxt.get(k.reward, None)
        if reward is None:
            reward = batch.get(k.reward)
        b = batch.batch_size[0]
        return (
            reward.reshape(b),
            nxt.get(k.terminated).reshape(b),
            batch.get(k.action_type).reshape(b),
            batch.get(k.action_params).reshape(b, -1),
        )

    def _graph_args(self, batch: TensorDictBase, rows: int | None = None) -> tuple[object, ...]:
        """The compiled graph's per-step arguments (Adam's scalars excluded) from ``batch``,
        whose gradient steps take ``rows`` rows each (default: all of them, one step)."""
        loss = self.loss
        nxt = batch.get("next")
        if feature_fn(loss.goal_features) is not None:
            # Raw goal tensors: the features are computed inside the compiled graph.
            feats, next_feats = loss._goal_inputs(batch), loss._goal_inputs(nxt)
        else:
            feats, next_feats = loss._features(batch), loss._features(nxt)
        reward, terminated, action_type, stored_params = self._inputs(batch)
        # Fill the constant cache outside the graph: filling it while tracing would make the
        # second call fail a guard on the cache and compile the whole step a second time.
        self._dout_rows(batch.batch_size[0] if rows is None else rows, reward.device)
        return (feats, next_feats, reward, terminated, action_type, stored_params)

    def _graph_args_per_step(self, batches: Sequence[TensorDictBase]) -> list[tuple[object, ...]]:
        """:meth:`_graph_args` of each of ``batches``.

        Where ``batches`` also offers all its rows as one TensorDict (``concatenated``, as the
        replay buffer's :class:`~hermpdqn.data.buffer.Minibatches` does, equal minibatches in
        order), the arguments are read from that once and each tensor is cut into the
        minibatches' rows: the same tensors, without a TensorDict per step.
        """
        whole = getattr(batches, "concatenated", None)
        if whole is None or len(batches) < 2:
            return [self._graph_args(b) for b in batches]
        rows = whole.batch_size[0] // len(batches)
        args = self._graph_args(whole, rows)

        def cut(arg: object) -> list[object]:
            if isinstance(arg, tuple):
                return list(zip(*(cut(a) for a in arg), strict=True))
            return list(arg.split(rows))  # type: ignore[attr-defined]

        return list(zip(*(cut(a) for a in args), strict=True))

    def _read_adam_constants(self) -> tuple[tuple[float, float, float, float, bool], ...]:
        """(beta1, beta2, eps, weight_decay, maximize) of the actor's and the Q-network's Adam."""
        groups = (self.actor_optim.param_groups[0], self.qvalue_optim.param_groups[0])
        return tuple((*g["betas"], g["eps"], g["weight_decay"], g["maximize"]) for g in groups)

    def _adam_scalars(self, n: int) -> Tensor:
        """Adam's per-step scalars for the next ``n`` steps, computed here, outside the graph.

        [n, 2, 2]: for step j of the call and network i (0 actor, 1 Q-network), the step size
        ``lr / (1 - beta1^t)`` and ``sqrt(1 - beta2^t)`` at that step's count t, in double
        precision as ``torch.optim.Adam`` computes them. Inside the graph ``beta^t`` of a step
        tensor was evaluated again in every vectorised chunk of the parameter loops (``powf``
        in the profile of a direct step), and reading a param_group inside the graph makes
        dynamo guard on its "lr", so a learning-rate schedule recompiled the graph at every
        change of the rate. Adam's other settings reach the graph as the plain tuple
        ``_adam_constants`` (guarded as constants: changing one of them does recompile).
        """
        self._adam_constants = self._read_adam_constants()
        groups = (self.actor_optim.param_groups[0], self.qvalue_optim.param_groups[0])
        values = []
        for j in range(1, n + 1):
            for group, step in zip(groups, self.steps, strict=True):
                beta1, beta2 = group["betas"]
                t = float(step) + j
                values += [float(group["lr"]) / (1.0 - beta1**t), (1.0 - beta2**t) ** 0.5]
        return torch.tensor(values, dtype=self.flat.dtype, device=self.flat.device).view(n, 2, 2)

    def _compute_and_apply_many(
        self, steps: tuple[tuple[object, ...], ...], adam: Tensor
    ) -> dict[str, Tensor]:
        """:meth:`_compute_and_apply` on each step's arguments in turn (unrolled when traced:
        one compiled graph for ``len(steps)`` gradient steps), ``adam[j]`` the scalars of step
        j; the last step's metrics."""
        metrics: dict[str, Tensor] = {}
        for j, args in enumerate(steps):
            metrics = self._compute_and_apply(*args, adam[j])  # type: ignore[arg-type]
        return metrics

    @torch.no_grad()
    def step_many(self, batches: Sequence[TensorDictBase]) -> TensorDict | None:
        """Gradient steps on ``batches`` in order; the last one's metrics (None if empty).

        The same updates as calling :meth:`step` on each batch. Compiled with
        ``steps_per_call = n > 1`` (see :meth:`compile`), each run of n consecutive steps is one
        call of one graph (the remainder goes through the one-step graph): the per-call cost of a
        compiled graph (dynamo's guards, the runtime wrappers, copying the mutated weights back)
        is paid once per n steps instead of every step.
        """
        n = self.steps_per_call
        metrics: TensorDict | None = None
        done = 0
        if self._apply_many_fn is not None and n > 1 and len(batches) >= n:
            if not self._layout_intact():
                self.relayout()
            per_step = self._graph_args_per_step(batches)
            # The scalars of every step the graph takes here, at once: nothing else moves the
            # step counts or the rates between these calls.
            calls = len(batches) // n
            adam = self._adam_scalars(calls * n).view(calls, n, 2, 2)
            while done + n <= len(batches):
                steps = tuple(per_step[done : done + n])
                try:  # fullgraph=True: a failure happens before anything is executed
                    out = self._call_graph("many", self._apply_many_fn, steps, adam[done // n])
                except Exception as err:
                    if "many" in self._graphs_run:
                        raise  # not a compilation failure: the graph has run before
                    logger.warning(
                        "torch.compile of %d update steps per call failed (%s); one per call",
                        n,
                        err,
                    )
                    self._apply_many_fn = None
                    break
                metrics = TensorDict(out, batch_size=[])
                done += n
        for batch in batches[done:]:
            metrics = self.step(batch)
        return metrics

    def _call_graph(self, name: str, fn: Callable[..., dict[str, Tensor]], *args: object):
        """``fn(*args)``; its first call (compilation + its steps) is added to
        :attr:`compile_seconds`, and remembered under ``name``."""
        if name in self._graphs_run:
            return fn(*args)
        t0 = time.perf_counter()
        if self._graph_cache is not None:
            method = self._compute_and_apply if name == "one" else self._compute_and_apply_many
            fn = self._graph_cache.compiled(f"fused-{name}", method, args, **self._compile_kwargs)
            if name == "one":
                self._apply_fn = fn
            else:
                self._apply_many_fn = fn
        out = fn(*args)
        self.compile_seconds = (self.compile_seconds or 0.0) + (time.perf_counter() - t0)
        self._graphs_run.add(name)
        return out

    @torch.no_grad()
    def step(self, batch: TensorDictBase) -> TensorDict:
        """One update (see :meth:`PDQNUpdater.step`); returns the same metrics."""
        if not self._layout_intact():
            self.relayout()
        loss = self.loss
        if self._apply_fn is not None:
            args = (*self._graph_args(batch), self._adam_scalars(1)[0])
            try:
                # fullgraph=True: compilation finishes (or fails) before anything is executed,
                # so a failure leaves every buffer untouched and the eager step can take over.
                metrics = self._call_graph("one", self._apply_fn, *args)
            except Exception as err:  # no C++ compiler, unsupported platform, ...
                if "one" in self._graphs_run:
                    raise  # not a compilation failure: the graph has run before
                logger.warning("torch.compile of the update failed (%s); running it eagerly", err)
                self._apply_fn = None
                self._apply_many_fn = None
                return self.step(batch)
            return TensorDict(metrics, batch_size=[])

        nxt = batch.get("next")
        reward, terminated, action_type, stored_params = self._inputs(batch)
        feats = loss._features(batch)
        next_feats = loss._features(nxt)

        metrics = self._compute_fn(
            feats, next_feats, reward, terminated, action_type, stored_params
        )
        # Gradient-norm clipping, as clip_grad_norm_ (coefficient max/(norm + 1e-6), at most 1),
        # kept as tensors: no host sync.
        norms = torch._foreach_norm([self.g_actor, self.g_q])
        if self.qvalue_max_grad_norm is not None:
            metrics["grad_norm_qvalue"] = norms[1]
            self.g_q.mul_((self.qvalue_max_grad_norm / (norms[1] + 1e-6)).clamp_(max=1.0))
        if self.actor_max_grad_norm is not None:
            metrics["grad_norm_actor"] = norms[0]
            self.g_actor.mul_((self.actor_max_grad_norm / (norms[0] + 1e-6)).clamp_(max=1.0))

        # Adam (torch's fused kernel, as Adam(fused=True) runs it) on each network's flat slice.
        torch._foreach_add_(self.steps, 1)
        for optim, p, g, m, v, s in (
            (self.qvalue_optim, self.p_q, self.g_q, self.m_q, self.v_q, self.steps[1]),
            (
                self.actor_optim,
                self.p_actor,
                self.g_actor,
                self.m_actor,
                self.v_actor,
                self.steps[0],
            ),
        ):
            group = optim.param_groups[0]
            beta1, beta2 = group["betas"]
            torch._fused_adam_(
                [p],
                [g],
                [m],
                [v],
                [],
                [s],
                amsgrad=False,
                lr=float(group["lr"]),
                beta1=beta1,
                beta2=beta2,
                weight_decay=group["weight_decay"],
                eps=group["eps"],
                maximize=group["maximize"],
            )
        # Soft update of both targets (SoftUpdate's rule) in one op.
        self.target_flat.lerp_(self.flat, self.tau)
        return TensorDict(metrics, batch_size=[])
