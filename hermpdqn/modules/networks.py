"""MLP building blocks and the actor-parameter network π_θx (paper eq. 9, Figure 4).

Every network here keeps its weights in ordinary ``nn.Linear`` layers (so ``state_dict``,
optimisers and TorchRL's functional parameter handling work as usual) and also exposes
``forward_with(weights, *inputs)``, a pure function of an explicit weight list in
``named_parameters()`` order. The loss uses it to evaluate target copies and a frozen Q-network
without swapping parameters into the module (which costs more than the arithmetic for networks
this small).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: Hidden sizes of the paper (§5, Figure 4): (128, 64) for direct navigation, (256, 128, 64) relay.
HIDDEN_PRESETS: dict[str, tuple[int, ...]] = {"direct": (128, 64), "relay": (256, 128, 64)}


def resolve_hidden_sizes(hidden_sizes: Sequence[int] | str) -> tuple[int, ...]:
    """A preset name (``"direct"``/``"relay"``) or explicit sizes -> a tuple of positive ints."""
    if isinstance(hidden_sizes, str):
        if hidden_sizes not in HIDDEN_PRESETS:
            raise ValueError(
                f"unknown hidden-size preset {hidden_sizes!r}; allowed: {sorted(HIDDEN_PRESETS)}"
            )
        return HIDDEN_PRESETS[hidden_sizes]
    sizes = tuple(int(h) for h in hidden_sizes)
    if not sizes or any(h <= 0 for h in sizes):
        raise ValueError(f"hidden_sizes must be a non-empty sequence of positive ints, got {sizes}")
    return sizes


class FunctionalMLP(nn.Module):
    """Hidden ``Linear`` layers with leaky ReLU plus a linear output layer.

    Initialisation follows the original code: Kaiming-normal hidden weights (leaky-ReLU gain),
    zero biases, output weights N(0, ``output_init_std``) and zero output bias.

    ``layer_norm=True`` normalises every hidden pre-activation over its units (a LayerNorm
    without learned scale and shift, beyond the paper) before the leaky ReLU: the same weights,
    so a checkpoint loads either way. Normalised hidden layers keep a TD-learned network's
    features at one scale, against the drift and divergence of value learning.
    """

    #: LayerNorm's ε (torch's default).
    LAYER_NORM_EPS = 1e-5

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden_sizes: Sequence[int] | str,
        *,
        negative_slope: float = 0.01,
        output_init_std: float = 0.01,
        layer_norm: bool = False,
    ) -> None:
        super().__init__()
        self.layer_norm = bool(layer_norm)
        sizes = resolve_hidden_sizes(hidden_sizes)
        if in_features <= 0 or out_features <= 0:
            raise ValueError(f"in/out features must be positive, got {in_features}, {out_features}")
        self.negative_slope = float(negative_slope)
        widths = (in_features, *sizes)
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.out = nn.Linear(widths[-1], out_features)
        for layer in self.hidden:
            nn.init.kaiming_normal_(layer.weight, a=self.negative_slope, nonlinearity="leaky_relu")
            nn.init.zeros_(layer.bias)
        nn.init.normal_(self.out.weight, std=output_init_std)
        nn.init.zeros_(self.out.bias)

    def weights(self) -> list[Tensor]:
        """The weights in ``named_parameters()`` order, as ``forward_with`` takes them.

        Read by attribute, not through ``parameters()``, so that weights swapped in by
        ``TensorDict.to_module`` (plain tensors, not ``nn.Parameter``) are used too.
        """
        out: list[Tensor] = []
        for layer in (*self.hidden, self.out):
            out += [layer.weight, layer.bias]
        return out

    def hidden_with(self, weights: Sequence[Tensor], x: Tensor, start: int = 0) -> Tensor:
        """Hidden layers ``start..`` applied to ``x`` with explicit weights."""
        for i in range(start, len(self.hidden)):
            x = self.activation(F.linear(x, weights[2 * i], weights[2 * i + 1]))
        return x

    def activation(self, z: Tensor) -> Tensor:
        """A hidden layer's pre-activation -> its output: leaky ReLU, after LayerNorm if on."""
        if self.layer_norm:
            z = F.layer_norm(z, (z.shape[-1],), eps=self.LAYER_NORM_EPS)
        return F.leaky_relu(z, self.negative_slope)


class InvertGradients(torch.autograd.Function):
    """Identity forward; backward scales gradients so that ascent on Q stays inside [low, high].

    Hausknecht & Stone (ICLR 2016), as in the original code. Gradients arriving here are of the
    *loss* L = -Q, so ``grad < 0`` means ∂Q/∂x > 0 (Q wants x larger): it is scaled by
    (high - x)/(high - low), which vanishes at the upper bound and turns negative (pushing x back
    down) beyond it; otherwise by (x - low)/(high - low), symmetric at the lower bound.
    """

    @staticmethod
    def forward(ctx, x: Tensor, low: Tensor, high: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(x, low, high)
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:  # type: ignore[override]
        x, low, high = ctx.saved_tensors
        width = high - low
        scale = torch.where(grad < 0, (high - x) / width, (x - low) / width)
        return grad * scale, None, None


class ActorParamNet(FunctionalMLP):
    """π_θx: features -> the continuous parameters of all K actions, [*, param_dim] (eq. 9).

    Args:
        in_features: width F of the goal features.
        param_dim: number of parameter slots (2: slot 0 MOVE, slot 1 TURN).
        hidden_sizes: preset name or sizes.
        bound: ``"invert_gradients"`` (original; unbounded output, bounded by the gradient
            rule of :class:`InvertGradients`) or ``"tanh"`` (squashed into [low, high]).
        low, high: parameter bounds, scalars or [param_dim].
    """

    def __init__(
        self,
        in_features: int,
        param_dim: int = 2,
        hidden_sizes: Sequence[int] | str = "direct",
        *,
        bound: Literal["invert_gradients", "tanh"] = "invert_gradients",
        low: float | Sequence[float] | Tensor = -1.0,
        high: float | Sequence[float] | Tensor = 1.0,
        negative_slope: float = 0.01,
        output_init_std: float = 0.01,
    ) -> None:
        super().__init__(
            in_features,
            param_dim,
            hidden_sizes,
            negative_slope=negative_slope,
            output_init_std=output_init_std,
        )
        if bound not in ("invert_gradients", "tanh"):
            raise ValueError(f"bound must be 'invert_gradients' or 'tanh', got {bound!r}")
        self.bound = bound
        low_t = torch.as_tensor(low, dtype=torch.float32).expand(param_dim).clone()
        high_t = torch.as_tensor(high, dtype=torch.float32).expand(param_dim).clone()
        if not bool((high_t > low_t).all()):
            raise ValueError(
                f"need high > low for every slot, got low={low_t.tolist()}, high={high_t.tolist()}"
            )
        self.register_buffer("low", low_t)
        self.register_buffer("high", high_t)
        self.param_dim = param_dim

    def forward_with(self, weights: Sequence[Tensor], features: Tensor) -> Tensor:
        x = self.hidden_with(weights, features)
        x = F.linear(x, weights[-2], weights[-1])
        if self.bound == "tanh":
            return self.low + (self.high - self.low) * (torch.tanh(x) + 1.0) * 0.5
        if x.requires_grad:
            x = InvertGradients.apply(x, self.low, self.high)
        return x

    def forward(self, features: Tensor) -> Tensor:
        return self.forward_with(self.weights(), features)
