"""How the fused update's large matrix products run: their precision (``optim.matmul_precision``)
and, in float32, the library that computes them (``optim.matmul_library``).

``auto`` (the default) is decided from the CPU at hand, by the instruction sets that make
bfloat16 products fast: AMX (``amx_bf16``) and AVX-512 BF16 (``avx512_bf16``). On such CPUs a
relay update step takes less time with bfloat16 products; on a CPU without them (AVX2 only, or
AVX-512 without BF16) oneDNN emulates bfloat16 and the same update step takes several times as
long (benchmarks/RESULTS.md, "The compiled update's speed options"), so ``auto`` keeps float32
there. It also keeps float32 off the CPU and for updates that are not the fused step (the autograd
path offers no bfloat16 products).

Each ``auto`` reads the instruction sets the library it concerns may use in this process
(:func:`~hermpdqn.objectives.cpuinfo.usable_flags`): bfloat16 products run through oneDNN, so a
CPU with AVX-512 BF16 under ``ONEDNN_MAX_CPU_ISA=AVX2`` counts as one without, where oneDNN
emulates them.

Where bfloat16 is fast (and MKL does not run its AVX-512 kernels, ``mkl_avx512``, with which float32
products are about as fast), ``auto`` takes ``bfloat16_backward``: the backward pass's large products in
bfloat16, the forward passes in float32. Rounding the forward passes as well (``bfloat16``) is
faster still but learned less on the relay task: the seven seeds of the user's sweep scored
lower than in float32 (docs/speed.md, "bfloat16 products").

``optim.matmul_library``'s ``auto`` takes oneDNN for the large float32 products on AMD CPUs with
AVX-512 where torch's BLAS (MKL) runs its AVX2 kernels (oneDNN's AVX-512 kernels take about half
the time at one thread: docs/speed.md, "float32 products through oneDNN"); elsewhere the BLAS,
which on Intel CPUs runs its own AVX-512 kernels, and on AMD ones too where the run enabled them
(``mkl_avx512``, :mod:`hermpdqn.objectives.mkl_dispatch`, faster than oneDNN's).

This module reads ``/proc/cpuinfo`` only: it imports no torch, so the training app's schema can
use it to validate a value without loading torch.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable

from hermpdqn.objectives.cpuinfo import cpu_vendor, usable_flags

MATMUL_PRECISIONS = ("auto", "float32", "bfloat16", "bfloat16_backward")
"""Values of ``optim.matmul_precision``."""
MATMUL_LIBRARIES = ("auto", "blas", "onednn")
"""Values of ``optim.matmul_library``."""
FAST_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
"""CPU flags (as ``/proc/cpuinfo`` names them) whose presence makes bfloat16 products fast."""


@functools.cache
def _host_has_fast_bfloat16() -> bool:
    # bfloat16 products run through oneDNN: the instruction sets it may use count.
    return fast_bfloat16(usable_flags("onednn"))


def fast_bfloat16(flags: frozenset[str] | None = None) -> bool:
    """Whether a CPU with these ``flags`` (default: this machine's, less those that
    ``ONEDNN_MAX_CPU_ISA`` keeps oneDNN from using) runs bfloat16 products fast."""
    if flags is None:
        return _host_has_fast_bfloat16()
    return any(f in flags for f in FAST_BF16_FLAGS)


LARGE_PRODUCT_MACS = 3 * 2**20
"""A product ``[m, k] @ [k, n]`` is large when it has at least this many multiply-adds (m·k·n).
With bfloat16 products the large ones run in bfloat16, and smaller ones stay float32; with
``matmul_library="onednn"`` the large float32 ones run through oneDNN, and smaller ones through
the BLAS. Below it oneDNN's per-call cost makes a product slower either way. The fused update
reads it from here."""


def has_large_products(rows: int, hidden_sizes: list[int] | tuple[int, ...]) -> bool:
    """Whether a network with these hidden layers, on batches of ``rows`` rows (the multi-pass
    Q-network sees K·B), has a hidden-to-hidden product of at least :data:`LARGE_PRODUCT_MACS`."""
    return any(rows * a * b >= LARGE_PRODUCT_MACS for a, b in itertools.pairwise(hidden_sizes))


def resolve_matmul_precision(
    value: str,
    *,
    device: str = "cpu",
    fused: bool = True,
    large_products: bool = True,
    flags: frozenset[str] | None = None,
    mkl_avx512: bool | None = None,
) -> str:
    """The precision a configured ``value`` (one of :data:`MATMUL_PRECISIONS`) runs with.

    ``auto`` becomes ``bfloat16_backward`` only on a CPU device, for the fused update (``fused``) of
    networks with products large enough to run in bfloat16 (``large_products``: the relay
    networks have them, the direct ones do not, and an update with none gains nothing), on a CPU
    with :data:`FAST_BF16_FLAGS` (``flags``: default this machine's), unless MKL runs its AVX-512
    kernels there (``mkl_avx512``, default: whether this process enabled them): then a float32
    relay step takes about as long as one with the bfloat16 backward pass (benchmarks/RESULTS.md,
    "MKL's AVX-512 kernels on the update"), and float32 learned at least as well. ``float32``
    otherwise. An explicit value is returned as it is.
    """
    if mkl_avx512 is None:
        from hermpdqn.objectives.mkl_dispatch import mkl_runs_avx512

        mkl_avx512 = mkl_runs_avx512()
    return _resolve(
        "matmul_precision", value, MATMUL_PRECISIONS, ("bfloat16_backward", "float32"),
        device == "cpu" and fused and large_products and not mkl_avx512,
        lambda: fast_bfloat16(flags),
    )  # fmt: skip


def _resolve(
    name: str,
    value: str,
    allowed: tuple[str, ...],
    choices: tuple[str, str],
    applies: bool,
    cpu_gains: Callable[[], bool],
) -> str:
    """``value`` checked against ``allowed``; ``auto`` resolved to ``choices[0]`` where the
    choice ``applies`` (the device, the update path and the networks) and the CPU gains from it
    (``cpu_gains``, read only then), ``choices[1]`` otherwise."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    if value != "auto":
        return value
    return choices[0] if applies and cpu_gains() else choices[1]


def slow_blas_avx512(
    flags: frozenset[str] | None = None,
    vendor: str | None = None,
    mkl_avx512: bool | None = None,
) -> bool:
    """Whether torch's BLAS leaves AVX-512 unused on this CPU where oneDNN would use it
    (``flags``, ``vendor``: default this machine's, the flags oneDNN may use): an AMD CPU
    with AVX-512, on which MKL runs its AVX2 kernels, unless MKL runs its AVX-512 ones there
    (``mkl_avx512``, default: whether it does in this process,
    :func:`~hermpdqn.objectives.mkl_dispatch.mkl_runs_avx512`)."""
    if mkl_avx512 is None:
        from hermpdqn.objectives.mkl_dispatch import mkl_runs_avx512

        mkl_avx512 = mkl_runs_avx512()
    flags = usable_flags("onednn") if flags is None else flags
    vendor = cpu_vendor() if vendor is None else vendor
    return vendor == "AuthenticAMD" and "avx512f" in flags and not mkl_avx512


def resolve_matmul_library(
    value: str,
    *,
    device: str = "cpu",
    fused: bool = True,
    large_products: bool = True,
    flags: frozenset[str] | None = None,
    vendor: str | None = None,
    mkl_avx512: bool | None = None,
) -> str:
    """The library a configured ``value`` (one of :data:`MATMUL_LIBRARIES`) runs the fused
    update's large float32 products with.

    ``auto`` becomes ``onednn`` only on a CPU device, for the fused update (``fused``) of networks
    with large products (``large_products``), on a CPU where :func:`slow_blas_avx512` (so not
    where MKL runs its AVX-512 kernels: they are faster than oneDNN's); ``blas`` otherwise. The direct networks have no large product, and there oneDNN's per-call cost
    about cancels its faster kernels (docs/speed.md). An explicit value is returned as it is.
    The choice does not depend on the thread count, so a seed's numbers follow from its
    configuration alone.
    """
    return _resolve(
        "matmul_library", value, MATMUL_LIBRARIES, ("onednn", "blas"),
        device == "cpu" and fused and large_products, lambda: slow_blas_avx512(flags, vendor, mkl_avx512),
    )  # fmt: skip
