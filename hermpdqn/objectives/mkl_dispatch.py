"""MKL's AVX-512 kernels on AMD CPUs (``mkl_avx512``).

torch's CPU wheel computes float32 matrix products with Intel MKL, linked into ``libtorch_cpu``.
MKL picks its kernels by the CPU's vendor before its features: on an AMD CPU it runs its AVX2
kernels even where the CPU has AVX-512, so every product of the update, the policy and the
evaluation runs at about half the speed the CPU offers (benchmarks/RESULTS.md, "MKL's AVX-512
kernels on the update"). MKL asks the vendor through one function
of its own, ``mkl_serv_intel_cpu_true``, which ``libtorch_cpu`` exports and calls through the
dynamic linker. :func:`enable_mkl_avx512` loads, into the process's global symbol scope and
before torch is imported, a one-line library that defines that function to answer "Intel"; MKL
then dispatches by the CPU's features alone (its AVX-512 code on a CPU with AVX-512). No public
torch or MKL switch does this: ``MKL_ENABLE_INSTRUCTIONS`` only lowers the instruction set on an
Intel CPU, and ``MKL_DEBUG_CPU_TYPE`` is gone from current MKL. Where the library cannot be built
(no C compiler) or torch is already imported (the symbol is bound then), nothing changes, and
:func:`mkl_avx512_active` says so.

Only the choice of kernels changes: the same products in float32, rounded as MKL's AVX-512 code
rounds them (a seed's numbers differ from those of the AVX2 kernels, and are again the same from
run to run).

This module imports no torch.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from hermpdqn.objectives.cache import cache_folder
from hermpdqn.objectives.cpuinfo import AVX512_FLAGS, cpu_vendor, usable_flags

MKL_AVX512_VALUES = ("auto", True, False)
"""Values of ``mkl_avx512``."""

_SOURCE = """\
/* hermpdqn: MKL's vendor check answers "Intel", so that MKL picks its kernels by the CPU's
   features (hermpdqn/objectives/mkl_dispatch.py). */
int mkl_serv_intel_cpu_true(void) { return 1; }
"""

_state: dict[str, object] = {"active": False, "library": None}


def mkl_avx512_gains(flags: frozenset[str] | None = None, vendor: str | None = None) -> bool:
    """Whether a CPU (``flags``, ``vendor``: default this machine's, the flags that
    ``MKL_ENABLE_INSTRUCTIONS`` leaves MKL) gains from MKL's AVX-512 kernels over the ones MKL
    picks by itself: an AMD CPU with every flag of :data:`AVX512_FLAGS`. Intel CPUs get MKL's
    AVX-512 kernels anyway. On AMD CPUs with AVX2 only nothing changes: MKL's Intel AVX2 kernels
    were measured against its own choice only with the libraries kept to AVX2 on a CPU with
    AVX-512 (docs/speed.md, "MKL's AVX-512 kernels on AMD CPUs"), not on such a CPU."""
    flags = usable_flags("mkl") if flags is None else flags
    vendor = cpu_vendor() if vendor is None else vendor
    return vendor == "AuthenticAMD" and all(f in flags for f in AVX512_FLAGS)


def _is_auto(value: object) -> bool:
    return isinstance(value, str) and value == "auto"


def valid_mkl_avx512(value: object) -> bool:
    """Whether ``value`` is one of :data:`MKL_AVX512_VALUES` (``auto``, or a real bool: not 1)."""
    return _is_auto(value) or isinstance(value, bool)


def resolve_mkl_avx512(
    value: object,
    *,
    device: str = "cpu",
    flags: frozenset[str] | None = None,
    vendor: str | None = None,
) -> bool:
    """Whether a run configured with ``value`` (one of :data:`MKL_AVX512_VALUES`) asks for MKL's
    AVX-512 kernels: ``auto`` where :func:`mkl_avx512_gains` on a CPU device (a CUDA run's
    products are not MKL's), ``true`` / ``false`` as they are."""
    if not valid_mkl_avx512(value):
        raise ValueError(f"mkl_avx512 must be auto, true or false, got {value!r}")
    if _is_auto(value):
        return device == "cpu" and mkl_avx512_gains(flags, vendor)
    return bool(value)


def mkl_avx512_active() -> bool:
    """Whether :func:`enable_mkl_avx512` took effect in this process."""
    return bool(_state["active"])


def mkl_runs_avx512() -> bool:
    """Whether MKL runs its AVX-512 kernels on this AMD CPU in this process: enabled
    (:func:`mkl_avx512_active`) and not kept below AVX-512 by ``MKL_ENABLE_INSTRUCTIONS``."""
    return mkl_avx512_active() and all(f in usable_flags("mkl") for f in AVX512_FLAGS)


def _build(compiler: str) -> Path:
    """The shared library of :data:`_SOURCE`, compiled once per source and kept in the cache
    folder (written under a temporary name, then renamed: parallel jobs never load half a file)."""
    digest = hashlib.sha256(_SOURCE.encode()).hexdigest()[:16]
    folder = cache_folder()
    target = folder / f"mkl_intel_cpu_{digest}.so"
    if target.is_file():
        return target
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        src, out = Path(tmp) / "mkl_intel_cpu.c", Path(tmp) / "mkl_intel_cpu.so"
        src.write_text(_SOURCE)
        subprocess.run(
            [compiler, "-O2", "-shared", "-fPIC", "-o", str(out), str(src)],
            check=True,
            capture_output=True,
            timeout=60,
        )
        os.replace(out, target)
    return target


def enable_mkl_avx512() -> str | None:
    """Make MKL pick its kernels by the CPU's features in this process (see the module's
    docstring). Call it before torch is imported. None once it took effect (or had already),
    else why it could not: torch already imported, no C compiler, a failed build or load."""
    if _state["active"]:
        return None
    if "torch" in sys.modules:
        return "torch was imported before it: MKL's vendor check is bound already"
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        return "no C compiler (cc, gcc or $CC) to build its one-line library"
    try:
        library = _build(compiler)
        # RTLD_GLOBAL: the definition joins the global scope, which the dynamic linker searches
        # before libtorch_cpu's own when it binds libtorch_cpu's call.
        _state["library"] = ctypes.CDLL(str(library), mode=os.RTLD_GLOBAL)
    except (OSError, subprocess.SubprocessError) as err:
        return f"its library could not be built or loaded ({type(err).__name__}: {err})"
    _state["active"] = True
    return None


def configure_mkl_avx512(value: object, *, device: str = "cpu") -> str | None:
    """Apply a run's ``mkl_avx512`` setting before torch loads: enables MKL's AVX-512 kernels
    where :func:`resolve_mkl_avx512` asks for them. None where the setting holds, or where
    ``auto`` could not take effect (a script or a test that imported torch first keeps MKL's own
    choice, quietly); for ``true`` that could not, one line saying why the run goes on without."""
    if not resolve_mkl_avx512(value, device=device):
        return None
    why = enable_mkl_avx512()
    if why is None or _is_auto(value):
        return None
    return f"mkl_avx512=true has no effect: {why}"


__all__ = [
    "AVX512_FLAGS",
    "MKL_AVX512_VALUES",
    "configure_mkl_avx512",
    "enable_mkl_avx512",
    "mkl_avx512_active",
    "mkl_avx512_gains",
    "mkl_runs_avx512",
    "resolve_mkl_avx512",
    "valid_mkl_avx512",
]
