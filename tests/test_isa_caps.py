"""Instruction-set caps in the environment (``ONEDNN_MAX_CPU_ISA``, ``MKL_ENABLE_INSTRUCTIONS``,
``ATEN_CPU_CAPABILITY``): the flags each library may use, and the ``auto`` speed choices made
from them (hermpdqn/objectives/cpuinfo.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from hermpdqn.objectives import cpuinfo, mkl_dispatch, precision
from hermpdqn.objectives.cpuinfo import AVX512_FLAGS, isa_cap, isa_caps, usable_flags

ZEN_BF16 = frozenset({"sse4_2", "avx", "avx2", "fma", *AVX512_FLAGS, "avx512_vnni", "avx512_bf16"})
SAPPHIRE = ZEN_BF16 | {"amx_bf16", "amx_tile", "amx_int8"}
VECTOR = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile")


def _vector(flags: frozenset[str]) -> set[str]:
    return {f for f in flags if f in VECTOR}


@pytest.mark.parametrize(
    ("library", "environ", "expected"),
    [
        ("onednn", {}, set(VECTOR)),
        ("onednn", {"ONEDNN_MAX_CPU_ISA": "AVX2"}, {"avx2"}),
        ("onednn", {"ONEDNN_MAX_CPU_ISA": "avx2"}, {"avx2"}),  # as oneDNN, in either case
        ("onednn", {"ONEDNN_MAX_CPU_ISA": "SSE41"}, set()),
        ("onednn", {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE"}, {"avx2", "avx512f"}),
        ("onednn", {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE_VNNI"}, {"avx2", "avx512f", "avx512_vnni"}),
        ("onednn", {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE_BF16"},
         {"avx2", "avx512f", "avx512_vnni", "avx512_bf16"}),
        ("onednn", {"ONEDNN_MAX_CPU_ISA": "AVX10_1_512_AMX"}, set(VECTOR)),  # caps nothing here
        ("onednn", {"ONEDNN_MAX_CPU_ISA": "ALL"}, set(VECTOR)),
        ("onednn", {"DNNL_MAX_CPU_ISA": "AVX2"}, {"avx2"}),  # the older name
        ("onednn", {"ONEDNN_MAX_CPU_ISA": "ALL", "DNNL_MAX_CPU_ISA": "AVX2"}, set(VECTOR)),
        ("onednn", {"MKL_ENABLE_INSTRUCTIONS": "AVX2"}, set(VECTOR)),  # another library's cap
        ("mkl", {"MKL_ENABLE_INSTRUCTIONS": "AVX2"}, {"avx2"}),
        ("mkl", {"MKL_ENABLE_INSTRUCTIONS": "AVX512"}, set(VECTOR)),
        ("aten", {"ATEN_CPU_CAPABILITY": "avx2"}, {"avx2"}),
        ("aten", {"ATEN_CPU_CAPABILITY": "default"}, set()),
        ("aten", {"ATEN_CPU_CAPABILITY": "avx512"}, set(VECTOR)),
    ],
)  # fmt: skip
def test_a_cap_leaves_out_the_flags_above_it(
    library: str, environ: dict[str, str], expected: set[str]
) -> None:
    assert _vector(usable_flags(library, SAPPHIRE, environ)) == expected
    scalar = {f for f in SAPPHIRE if not f.startswith(("avx", "amx"))}  # no cap touches them
    assert scalar <= usable_flags(library, SAPPHIRE, environ)


def test_the_cap_in_effect_is_named_and_a_library_must_be_known() -> None:
    assert isa_cap("onednn", {"DNNL_MAX_CPU_ISA": "AVX2"}) == ("DNNL_MAX_CPU_ISA", "AVX2")
    assert isa_cap("onednn", {"ONEDNN_MAX_CPU_ISA": "DEFAULT"}) is None
    assert isa_cap("mkl", {}) is None
    assert isa_caps({"ATEN_CPU_CAPABILITY": "avx2", "DNNL_MAX_CPU_ISA": "AVX2", "X": "1"}) == [
        ("DNNL_MAX_CPU_ISA", "AVX2"), ("ATEN_CPU_CAPABILITY", "avx2")]  # fmt: skip
    assert isa_caps({"MKL_ENABLE_INSTRUCTIONS": "AVX512"}) == []
    with pytest.raises(ValueError, match=r"library must be one of \('onednn', 'mkl', 'aten'\)"):
        usable_flags("blas", SAPPHIRE, {})


@pytest.fixture
def zen_host(monkeypatch: pytest.MonkeyPatch):
    """This machine reads as an AMD CPU with AVX-512 BF16, with no cap in the environment."""
    monkeypatch.setattr(cpuinfo, "cpu_flags", lambda cpuinfo=None: ZEN_BF16)
    for module in (precision, mkl_dispatch):
        monkeypatch.setattr(module, "cpu_vendor", lambda cpuinfo=None: "AuthenticAMD")
    for variable in cpuinfo.CAP_VARIABLES:
        monkeypatch.delenv(variable, raising=False)
    precision._host_has_fast_bfloat16.cache_clear()
    yield monkeypatch
    precision._host_has_fast_bfloat16.cache_clear()


def _choices() -> tuple[str, str, bool]:
    precision._host_has_fast_bfloat16.cache_clear()
    return (
        precision.resolve_matmul_precision("auto", mkl_avx512=False),
        precision.resolve_matmul_library("auto", mkl_avx512=False),
        mkl_dispatch.resolve_mkl_avx512("auto"),
    )


def test_auto_decides_from_the_instruction_sets_the_libraries_may_use(zen_host) -> None:
    assert _choices() == ("bfloat16_backward", "onednn", True)
    zen_host.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")  # bfloat16 emulated, oneDNN's float32 AVX2
    assert _choices() == ("float32", "blas", True)
    zen_host.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE")  # no BF16, oneDNN's AVX-512 float32
    assert _choices() == ("float32", "onednn", True)
    zen_host.delenv("ONEDNN_MAX_CPU_ISA")
    zen_host.setenv("MKL_ENABLE_INSTRUCTIONS", "AVX2")  # MKL's AVX-512 kernels are out of reach
    assert _choices() == ("bfloat16_backward", "onednn", False)


def test_mkl_runs_avx512_only_where_no_cap_keeps_it_below(zen_host) -> None:
    zen_host.setitem(mkl_dispatch._state, "active", True)
    assert mkl_dispatch.mkl_runs_avx512()
    zen_host.setenv("MKL_ENABLE_INSTRUCTIONS", "AVX2")
    assert mkl_dispatch.mkl_avx512_active() and not mkl_dispatch.mkl_runs_avx512()
    # so the relay update is not kept in float32 on the belief that MKL's products are fast
    assert precision.resolve_matmul_precision("auto", flags=ZEN_BF16) == "bfloat16_backward"


def test_a_process_started_with_onednn_kept_to_avx2_never_takes_bfloat16() -> None:
    """In a fresh process, as a user would start one: the cap is read from its environment."""
    code = (
        "import json\n"
        "from hermpdqn.objectives.precision import fast_bfloat16, resolve_matmul_precision\n"
        "print(json.dumps([fast_bfloat16(), resolve_matmul_precision('auto', mkl_avx512=False)]))"
    )
    env = {k: v for k, v in os.environ.items() if k not in cpuinfo.CAP_VARIABLES}
    capped = subprocess.run(
        [sys.executable, "-c", code], env={**env, "ONEDNN_MAX_CPU_ISA": "AVX2"},
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert json.loads(capped.stdout) == [False, "float32"]
    free = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    fast = precision.fast_bfloat16(cpuinfo.cpu_flags())
    assert json.loads(free.stdout) == [fast, "bfloat16_backward" if fast else "float32"]
