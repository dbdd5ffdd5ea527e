"""``mkl_avx512``: when MKL is asked for its AVX-512 kernels, and what loading the vendor-check
library does to a fresh process (hermpdqn/objectives/mkl_dispatch.py)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hermpdqn.objectives.mkl_dispatch import (
    AVX512_FLAGS,
    configure_mkl_avx512,
    enable_mkl_avx512,
    mkl_avx512_active,
    resolve_mkl_avx512,
)
from hermpdqn.objectives.precision import (
    resolve_matmul_library,
    resolve_matmul_precision,
    slow_blas_avx512,
)

ZEN_AVX512 = frozenset({"avx2", *AVX512_FLAGS, "avx512_bf16"})
ZEN_AVX2 = frozenset({"avx2", "fma"})
HAS_CC = shutil.which("cc") is not None or shutil.which("gcc") is not None


@pytest.mark.parametrize(
    ("vendor", "flags", "device", "expected"),
    [
        ("AuthenticAMD", ZEN_AVX512, "cpu", True),  # MKL would pick its AVX2 kernels there
        ("AuthenticAMD", ZEN_AVX512 - {"avx512vl"}, "cpu", False),  # a subset MKL's code needs
        ("AuthenticAMD", ZEN_AVX2, "cpu", False),  # Intel's AVX2 kernels: not measured there
        ("GenuineIntel", ZEN_AVX512, "cpu", False),  # MKL's AVX-512 kernels anyway
        ("AuthenticAMD", ZEN_AVX512, "cuda", False),  # the products are not MKL's
        ("", frozenset(), "cpu", False),
    ],
)
def test_auto_asks_for_the_kernels_only_on_amd_with_avx512(
    vendor: str, flags: frozenset[str], device: str, expected: bool
) -> None:
    assert resolve_mkl_avx512("auto", device=device, flags=flags, vendor=vendor) is expected
    for value in (True, False):  # explicit values are kept
        assert resolve_mkl_avx512(value, device=device, flags=flags, vendor=vendor) is value


@pytest.mark.parametrize("value", ["on", 1, 0, None, "true"])
def test_other_values_are_refused(value: object) -> None:
    with pytest.raises(ValueError, match="mkl_avx512 must be auto, true or false"):
        resolve_mkl_avx512(value)


def test_with_mkls_avx512_kernels_auto_keeps_the_blas_and_float32() -> None:
    """oneDNN is taken only while MKL runs its AVX2 kernels on an AMD CPU with AVX-512."""
    kw = {"flags": ZEN_AVX512, "vendor": "AuthenticAMD"}
    assert slow_blas_avx512(**kw, mkl_avx512=False)
    assert not slow_blas_avx512(**kw, mkl_avx512=True)
    assert resolve_matmul_library("auto", **kw, mkl_avx512=False) == "onednn"
    assert resolve_matmul_library("auto", **kw, mkl_avx512=True) == "blas"
    assert resolve_matmul_library("onednn", **kw, mkl_avx512=True) == "onednn"
    # and the float32 products are then about as fast as the bfloat16 backward pass
    assert resolve_matmul_precision("auto", flags=ZEN_AVX512, mkl_avx512=False) == (
        "bfloat16_backward"
    )
    assert resolve_matmul_precision("auto", flags=ZEN_AVX512, mkl_avx512=True) == "float32"
    assert resolve_matmul_precision("bfloat16", flags=ZEN_AVX512, mkl_avx512=True) == "bfloat16"


def test_after_torch_is_imported_nothing_changes() -> None:
    """In this process torch is loaded (pytest imported it): MKL's check is bound, so the
    library is not loaded; auto says nothing, an explicit true says why in one line."""
    import torch  # noqa: F401

    assert (
        enable_mkl_avx512() == "torch was imported before it: MKL's vendor check is bound already"
    )
    assert not mkl_avx512_active()
    assert configure_mkl_avx512(False) is None
    assert configure_mkl_avx512("auto", device="cuda") is None
    if resolve_mkl_avx512("auto"):
        assert configure_mkl_avx512("auto") is None
    note = configure_mkl_avx512(True)
    assert note is not None and note.startswith("mkl_avx512=true has no effect: torch was imported")
    assert "\n" not in note


_PROBE = textwrap.dedent(
    """
    import ctypes, json, sys
    from hermpdqn.objectives.mkl_dispatch import enable_mkl_avx512, mkl_avx512_active
    why = enable_mkl_avx512() if sys.argv[1] == "on" else "not asked"
    import torch
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(384, 128, generator=g), torch.randn(128, 64, generator=g)
    # The definition the process's global symbol lookup finds (the one libtorch_cpu binds).
    try:
        vendor_check = ctypes.CDLL(None).mkl_serv_intel_cpu_true()
    except AttributeError:
        vendor_check = None
    json.dump({"why": why, "active": mkl_avx512_active(), "vendor_check": vendor_check,
               "product": (a @ b).tolist(), "again": enable_mkl_avx512()}, sys.stdout)
    """
)


def _probe(arg: str, home: Path) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, arg],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PATH": "/usr/bin:/bin", "HOME": str(home), "XDG_CACHE_HOME": str(home / "cache")},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout)


@pytest.mark.skipif(not HAS_CC, reason="no C compiler to build the vendor-check library")
def test_a_fresh_process_binds_the_vendor_check_and_computes_the_same_products(
    tmp_path: Path,
) -> None:
    import torch

    on, off = _probe("on", tmp_path), _probe("off", tmp_path)
    assert on["why"] is None and on["active"] and on["again"] is None
    # libtorch_cpu's MKL now finds the definition that answers "Intel".
    assert on["vendor_check"] == 1
    assert not off["active"]
    # Built once into the cache folder, under a name of its source's hash.
    (library,) = (tmp_path / "cache" / "hermpdqn").glob("mkl_intel_cpu_*.so")
    assert library.stat().st_size > 0
    # The same products either way, up to float32 rounding.
    torch.testing.assert_close(
        torch.tensor(on["product"]), torch.tensor(off["product"]), rtol=1e-5, atol=1e-4
    )


@pytest.mark.skipif(not HAS_CC, reason="no C compiler to build the vendor-check library")
def test_an_unwritable_cache_folder_falls_back_to_the_temporary_folder(tmp_path: Path) -> None:
    blocked = tmp_path / "cache"
    blocked.write_text("a file where the cache folder would be")
    out = _probe("on", tmp_path)
    assert out["why"] is None and out["active"]
