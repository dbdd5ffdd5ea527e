"""The CPU's vendor and feature flags, as ``/proc/cpuinfo`` names them: what the speed choices
(:mod:`~hermpdqn.objectives.precision`, :mod:`~hermpdqn.objectives.mkl_dispatch`) are decided from.

A library can be kept below the CPU's instruction sets by a variable of the environment:
oneDNN by ``ONEDNN_MAX_CPU_ISA`` (or its older name ``DNNL_MAX_CPU_ISA``), MKL by
``MKL_ENABLE_INSTRUCTIONS``, torch's own kernels and inductor's generated code by
``ATEN_CPU_CAPABILITY``. Under such a cap the library runs as it would on a CPU without the
instruction sets above it: with ``ONEDNN_MAX_CPU_ISA=AVX2`` oneDNN emulates bfloat16 products on
a CPU that has AVX-512 BF16, and they become far slower than float32. :func:`usable_flags` is
what a library may use in this process, the CPU's flags less those its cap leaves out, and the
speed choices read it. Imports no torch."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

AVX512_FLAGS = ("avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl")
"""CPU flags (``/proc/cpuinfo`` names) of the AVX-512 subsets that MKL's and oneDNN's AVX-512
kernels use."""

# Each cap a library reads, as (variables, {value: level}), and the level each CPU flag needs
# (any other AVX-512 flag that of AVX512_CORE, any other AMX flag that of AMX). The levels are
# oneDNN's ISA masks (``dnnl_cpu_isa_t``: AVX2 0x7, AVX512_CORE 0x27, AVX512_CORE_BF16 0xe7,
# AMX 0xfef), each a superset of the bits of those below it, so a flag is usable where its bits
# are all in the cap's. A value a library does not know caps nothing, as the library ignores it.
_AVX2, _AVX512, _AVX512_BF16, _AMX = 0x7, 0x27, 0xE7, 0xFEF
_FLAG_LEVELS = {"avx2": _AVX2, **dict.fromkeys(AVX512_FLAGS, _AVX512), "avx512_vnni": 0x67,
                "avx512_bf16": _AVX512_BF16, "amx_bf16": _AMX}  # fmt: skip
_CAPS: dict[str, tuple[tuple[str, ...], dict[str, int]]] = {
    "onednn": (("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"), {
        "SSE41": 0x1, "AVX": 0x3, "AVX2": _AVX2, "AVX2_VNNI": 0xF, "AVX2_VNNI_2": 0x1F,
        "AVX512_CORE": _AVX512, "AVX512_CORE_VNNI": 0x67, "AVX512_CORE_BF16": _AVX512_BF16,
        "AVX10_1_512": 0x1EF, "AVX512_CORE_FP16": 0x1EF, "AVX10_2_512": 0x1EF,
    }),
    "mkl": (("MKL_ENABLE_INSTRUCTIONS",), {
        "SSE4_2": 0x1, "AVX": 0x3, "AVX2": _AVX2, "AVX2_E1": _AVX2,
    }),
    "aten": (("ATEN_CPU_CAPABILITY",), {"DEFAULT": 0x1, "AVX2": _AVX2}),
}  # fmt: skip
LIBRARIES = tuple(_CAPS)
"""The libraries whose instruction-set caps :func:`usable_flags` reads."""
CAP_VARIABLES = tuple(v for variables, _ in _CAPS.values() for v in variables)
"""The environment variables that cap a library's instruction sets."""


def _cpuinfo_field(names: tuple[str, ...], cpuinfo: str | None) -> str | None:
    """The value of the first ``/proc/cpuinfo`` line named one of ``names`` (``cpuinfo``: its
    text); None where the file does not exist (not Linux) or has no such line."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return None
    for line in cpuinfo.splitlines():
        name, _, value = line.partition(":")
        if name.strip() in names:
            return value.strip()
    return None


def cpu_flags(cpuinfo: str | None = None) -> frozenset[str]:
    """The CPU feature flags of ``/proc/cpuinfo`` (``cpuinfo``: its text, for tests); empty where
    the file does not exist (not Linux) or names none."""
    return frozenset((_cpuinfo_field(("flags", "Features"), cpuinfo) or "").split())


def cpu_vendor(cpuinfo: str | None = None) -> str:
    """The CPU's vendor as ``/proc/cpuinfo`` names it (``AuthenticAMD``, ``GenuineIntel``); empty
    where unknown."""
    return _cpuinfo_field(("vendor_id",), cpuinfo) or ""


def isa_cap(library: str, environ: Mapping[str, str] | None = None) -> tuple[str, str] | None:
    """The variable and value of the environment (``environ``, default this process's) that cap
    ``library``'s instruction sets (one of :data:`LIBRARIES`) below the CPU's AVX-512 or AMX, or
    below AVX2; None where nothing does (no variable, or a value that caps none of them)."""
    variables, levels = _CAPS[library]
    environ = os.environ if environ is None else environ
    for variable in variables:
        value = environ.get(variable)
        if value:  # the first variable set decides, as oneDNN reads its two names
            return (variable, value) if value.strip().upper() in levels else None
    return None


def isa_caps(environ: Mapping[str, str] | None = None) -> list[tuple[str, str]]:
    """Every cap in effect (:func:`isa_cap` of each of :data:`LIBRARIES`), as (variable, value)."""
    return [cap for library in LIBRARIES if (cap := isa_cap(library, environ)) is not None]


def usable_flags(
    library: str | None,
    flags: frozenset[str] | None = None,
    environ: Mapping[str, str] | None = None,
) -> frozenset[str]:
    """The CPU flags ``library`` (one of :data:`LIBRARIES`; None: all of them) may use in this
    process: ``flags`` (default this machine's) less the vector flags that its cap in
    ``environ`` (default this process's environment, see :func:`isa_cap`) leaves out."""
    flags = cpu_flags() if flags is None else flags
    if library is None:
        for each in LIBRARIES:
            flags = usable_flags(each, flags, environ)
        return flags
    if library not in _CAPS:
        raise ValueError(f"library must be one of {LIBRARIES}, got {library!r}")
    cap = isa_cap(library, environ)
    if cap is None:
        return flags
    level = _CAPS[library][1][cap[1].strip().upper()]
    return frozenset(f for f in flags if _flag_level(f) & ~level == 0)


def _flag_level(flag: str) -> int:
    """The cap level a CPU flag needs (0: no cap leaves it out)."""
    if flag in _FLAG_LEVELS:
        return _FLAG_LEVELS[flag]
    return _AVX512 if flag.startswith("avx512") else _AMX if flag.startswith("amx") else 0


__all__ = [
    "AVX512_FLAGS",
    "CAP_VARIABLES",
    "LIBRARIES",
    "cpu_flags",
    "cpu_vendor",
    "isa_cap",
    "isa_caps",
    "usable_flags",
]
