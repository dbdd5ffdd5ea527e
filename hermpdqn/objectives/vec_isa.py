"""Inductor's check of the CPU's vector instructions, once per machine instead of once per process.

Before inductor generates or loads a compiled CPU graph, it checks every vector instruction set
the CPU reports (AVX-512 VNNI, AVX-512, AVX2): it builds a test library for each with the C++
compiler and loads it in a child Python process (``torch._inductor.cpu_vec_isa``). That costs
about a second in every process that compiles, a warm cache's graph load included: a visible
part of a short run's fixed cost. :func:`vec_isa_verified` runs inductor's own check once per
machine and records its outcome in the cache folder, keyed by torch's version, the C++ compiler
and the CPU's instruction sets. Where that check found every set the CPU reports usable, the
compiled graphs take inductor's option ``cpp.vec_isa_ok=True`` (:func:`inductor_options`): the
same instruction sets, without the child processes. The first process takes the option too,
once its check has passed, so that inductor's cache key of a graph is the same in every process.

A user's ``TORCHINDUCTOR_VEC_ISA_OK`` is left to decide, and so are CPUs other than x86.

The same options name the vector width a graph is generated for (``cpp.simdlen``: the bit width
of the instruction set inductor picks, which ``ATEN_CPU_CAPABILITY`` can lower), so that it is
part of inductor's cache key. Without it, inductor's cache of compiled graphs keys a CPU graph
by neither the CPU nor ``ATEN_CPU_CAPABILITY``: a graph generated for 8-float AVX2 vectors,
served to a process that compiles its kernels for 16-float AVX-512 ones (the cap lifted, or the
cache folder shared by CPUs of both kinds), runs loops of one width over vectors of the other,
overruns its buffers and aborts the process or corrupts its numbers. The width names the same
instruction set inductor picks without it, so the generated code is the same.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import shutil
import tempfile
from pathlib import Path
from typing import Any

from hermpdqn.objectives.cache import cache_folder

_MARKER_PREFIX = "inductor_vec_isa_"
_state: dict[str, bool] = {}


def _compiler_fingerprint() -> str:
    """The C++ compiler inductor builds with, and its file's size and time (a new compiler
    under the same name is checked again)."""
    from torch._inductor.cpp_builder import get_cpp_compiler

    compiler = get_cpp_compiler()
    path = shutil.which(compiler) or compiler
    try:
        stat = os.stat(os.path.realpath(path))
        return f"{path}:{stat.st_size}:{stat.st_mtime_ns}"
    except OSError:
        return path


def _reported_sets() -> list[str]:
    """The vector instruction sets inductor would use on this CPU with the check skipped: those
    whose CPU flags torch reports, in inductor's order of preference."""
    # torch._inductor.cpu_vec_isa is inductor's internal module: no public API lists the sets,
    # and this must be the very list that ``cpp.vec_isa_ok=True`` makes inductor use.
    from torch._inductor import cpu_vec_isa

    reported = cpu_vec_isa.x86_isa_checker()
    return [
        str(isa)
        for isa in cpu_vec_isa.supported_vec_isa_list
        if all(flag in reported for flag in str(isa).split())
    ]


def _marker(reported: list[str]) -> Path:
    import torch

    key = json.dumps([torch.__version__, _compiler_fingerprint(), reported])
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    return cache_folder() / f"{_MARKER_PREFIX}{digest}.json"


def vec_isa_verified() -> bool:
    """Whether inductor's check of the CPU's vector instruction sets has passed on this machine
    for every set the CPU reports (run once per machine, torch version and compiler; recorded
    in the cache folder). False on other CPUs than x86, where ``TORCHINDUCTOR_VEC_ISA_OK`` is
    set (the user's choice stands), and where the check rejected a set (then inductor checks in
    every process, as it does by itself)."""
    if "verified" in _state:
        return _state["verified"]
    from torch._inductor import config

    verified = False
    if platform.machine() in ("x86_64", "AMD64") and config.cpp.vec_isa_ok is None:
        try:
            verified = _check_once()
        except Exception:  # no C++ compiler, say: inductor then checks (and fails) by itself
            verified = False
    _state["verified"] = verified
    return verified


def _check_once() -> bool:
    reported = _reported_sets()
    if not reported:
        return False
    marker = _marker(reported)
    if marker.is_file():
        return True
    from torch._inductor import cpu_vec_isa

    # Inductor's own check: a test library per set, built and loaded in a child process.
    if [str(isa) for isa in cpu_vec_isa.valid_vec_isa_list()] != reported:
        return False
    _write_marker(marker, reported)
    return True


def _write_marker(marker: Path, reported: list[str]) -> None:
    """Record a passed check; written under a temporary name, then renamed (parallel jobs never
    read half a file). A cache folder that cannot be written costs only the check next time."""
    try:
        with tempfile.NamedTemporaryFile("w", dir=marker.parent, delete=False) as tmp:
            json.dump({"vector_instruction_sets": reported}, tmp)
        os.replace(tmp.name, marker)
    except OSError:
        pass


def vector_width(**options: Any) -> int:
    """The bit width of the vector instruction set inductor picks for a CPU graph under
    ``options`` (0: none, scalar code), as :func:`torch._inductor.cpu_vec_isa.pick_vec_isa`
    picks it: the CPU's widest usable set unless ``ATEN_CPU_CAPABILITY`` lowers it."""
    from torch._inductor import config
    from torch._inductor.cpu_vec_isa import pick_vec_isa

    # pick_vec_isa is inductor's internal function: no public API names the set it compiles
    # for, and this must be that very set.
    with config.patch({k: v for k, v in options.items() if k == "cpp.vec_isa_ok"}):
        return int(pick_vec_isa().bit_width())


def inductor_options(device: Any, **options: Any) -> dict[str, Any]:
    """Inductor options (``torch.compile(options=...)``) for a graph on ``device``: ``options``,
    plus, for a CPU graph, ``cpp.vec_isa_ok=True`` where :func:`vec_isa_verified` and
    ``cpp.simdlen`` (:func:`vector_width`) unless set, so that inductor's cache keeps graphs of
    different vector widths apart."""
    if str(device).split(":")[0] == "cpu":
        from torch._inductor import config

        if vec_isa_verified():
            options.setdefault("cpp.vec_isa_ok", True)
        if config.cpp.simdlen is None and "cpp.simdlen" not in options:
            # no C++ compiler, say: no width then, and inductor fails by itself, as before
            with contextlib.suppress(Exception):
                options["cpp.simdlen"] = vector_width(**options)
    return options


__all__ = ["inductor_options", "vec_isa_verified", "vector_width"]
