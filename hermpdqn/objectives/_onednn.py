"""float32 matrix products through oneDNN, as one op the compiled update can call.

torch's CPU ``mm`` / ``addmm`` run float32 products through its BLAS (MKL in the pip wheels). On
AMD CPUs with AVX-512, MKL takes its AVX2 code path, and oneDNN's AVX-512 kernels (part of every
torch CPU build) compute the update's large products in about half its time
(docs/speed.md, "float32 products through oneDNN"). torch offers no public switch for
that: ``torch.backends.mkldnn.matmul.fp32_precision`` sends float32 products to oneDNN only with
bfloat16 or tf32 rounding, and the op that computes a float32 linear layer with oneDNN
(``torch.ops.mkldnn._linear_pointwise``, what inductor emits for frozen inference weights) fails
inductor's lowering inside a training graph, which assumes frozen weights. So the op is wrapped
in an op of our own, ``hermpdqn::onednn_linear``, which inductor calls as it is; its fake
implementation gives the output's shape.

The op is declared with :class:`torch.library.Library` and given a CPU kernel only, rather than
through :func:`torch.library.custom_op`: ``custom_op`` also registers a Python autograd kernel,
so every call from the compiled graph would pass through Python twice. The update never
differentiates through the op (the fused step writes its own gradients), and each pass through
Python adds to the op's cost per call.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

_LIBRARY = torch.library.Library("hermpdqn", "DEF")
_LIBRARY.define("onednn_linear(Tensor x, Tensor weight, Tensor? bias) -> Tensor")


def _onednn_linear_cpu(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return torch.ops.mkldnn._linear_pointwise.default(x, weight, bias, "none", [], "")


_LIBRARY.impl("onednn_linear", _onednn_linear_cpu, "CPU")


@torch.library.register_fake("hermpdqn::onednn_linear", lib=_LIBRARY)
def _(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return x.new_empty((x.shape[0], weight.shape[0]))


def onednn_linear(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """``x @ weightᵀ (+ bias)`` in float32 through oneDNN: x [m, k], weight [n, k], bias [n]."""
    return torch.ops.hermpdqn.onednn_linear.default(x, weight, bias)


@functools.cache
def onednn_available() -> bool:
    """Whether this torch build computes float32 products through oneDNN (checked once, on a
    small product against ``torch.mm``)."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        a = torch.arange(12, dtype=torch.float32).view(3, 4)
        w = torch.arange(8, dtype=torch.float32).view(2, 4)
        return bool(torch.equal(onednn_linear(a, w, None), a @ w.t()))
    except (RuntimeError, AttributeError, NotImplementedError):
        return False
