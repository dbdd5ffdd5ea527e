"""Inductor's check of the CPU's vector instructions, once per machine (hermpdqn.objectives.vec_isa)."""

from __future__ import annotations

import os
import platform
from collections.abc import Iterator
from pathlib import Path

import pytest
from torch._inductor import config as inductor_config
from torch._inductor import cpu_vec_isa

from hermpdqn.objectives import vec_isa

x86 = pytest.mark.skipif(
    platform.machine() not in ("x86_64", "AMD64"), reason="inductor checks x86 sets only"
)


@pytest.fixture
def fresh(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A fresh process's state: no recorded outcome, an empty cache folder."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(vec_isa, "_state", {})
    with inductor_config.patch({"cpp.vec_isa_ok": None}):
        yield tmp_path / "hermpdqn"


@pytest.fixture
def reported() -> list[str]:
    """The vector instruction sets this CPU reports (the test is skipped where there are none)."""
    sets = vec_isa._reported_sets()
    if not sets:
        pytest.skip("the CPU reports no vector instruction set inductor uses")
    return sets


def _markers(folder: Path) -> list[Path]:
    return sorted(folder.glob("inductor_vec_isa_*.json")) if folder.is_dir() else []


@x86
def test_a_passed_check_is_recorded_and_spares_later_processes_the_check(
    fresh: Path, reported: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = []
    monkeypatch.setattr(
        cpu_vec_isa, "valid_vec_isa_list", lambda: calls.append(1) or list(_isas(reported))
    )
    assert vec_isa.vec_isa_verified()
    assert calls == [1]
    assert len(_markers(fresh)) == 1
    assert vec_isa.inductor_options("cpu", cpp_wrapper=True) == {
        "cpp_wrapper": True,
        "cpp.vec_isa_ok": True,
        "cpp.simdlen": _isas(reported)[0].bit_width(),
    }
    # A later process: the record answers, inductor's check does not run again.
    monkeypatch.setattr(vec_isa, "_state", {})
    monkeypatch.setattr(cpu_vec_isa, "valid_vec_isa_list", _must_not_run)
    assert vec_isa.vec_isa_verified()


def _isas(names: list[str]) -> list[object]:
    by_name = {str(isa): isa for isa in cpu_vec_isa.supported_vec_isa_list}
    return [by_name[n] for n in names]


def _must_not_run() -> list[object]:
    raise AssertionError("inductor's check ran again")


@x86
def test_a_check_that_rejects_a_set_is_not_recorded_and_changes_nothing(
    fresh: Path, reported: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    kept = list(_isas(reported[1:]))
    monkeypatch.setattr(cpu_vec_isa, "valid_vec_isa_list", lambda: kept)
    assert not vec_isa.vec_isa_verified()
    assert _markers(fresh) == []
    # no cpp.vec_isa_ok: inductor checks by itself; the width is that of the set it keeps
    width = kept[0].bit_width() if kept else 0
    assert vec_isa.inductor_options("cpu", cpp_wrapper=True) == {
        "cpp_wrapper": True,
        "cpp.simdlen": width,
    }


def test_the_users_setting_stands_and_other_devices_get_nothing(
    fresh: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(cpu_vec_isa, "valid_vec_isa_list", _must_not_run)
    with inductor_config.patch({"cpp.vec_isa_ok": False}):  # TORCHINDUCTOR_VEC_ISA_OK=0
        assert not vec_isa.vec_isa_verified()
        # inductor's own choice of vector set (its check, as its compile would run it) stands
        monkeypatch.setattr(cpu_vec_isa, "valid_vec_isa_list", lambda: [])
        assert vec_isa.inductor_options("cpu") == {"cpp.simdlen": 0}
    with inductor_config.patch({"cpp.simdlen": 256}):  # TORCHINDUCTOR_SIMDLEN or the like
        assert "cpp.simdlen" not in vec_isa.inductor_options("cpu")
    assert vec_isa.inductor_options("cpu", **{"cpp.simdlen": 0}) == {"cpp.simdlen": 0}
    monkeypatch.setattr(vec_isa, "_state", {"verified": True})
    assert vec_isa.inductor_options("cuda:0", cpp_wrapper=True) == {"cpp_wrapper": True}
    assert _markers(fresh) == []


@x86
def test_the_record_is_keyed_by_torch_the_compiler_and_the_sets(
    fresh: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    reported = vec_isa._reported_sets()
    first = vec_isa._marker(reported)
    assert vec_isa._marker(reported[1:]) != first
    monkeypatch.setattr(vec_isa, "_compiler_fingerprint", lambda: "/usr/bin/another-g++:1:2")
    assert vec_isa._marker(reported) != first


@x86
def test_inductors_own_check_passes_here_and_matches_the_reported_sets(
    fresh: Path, reported: list[str]
) -> None:
    """The real check (a test library per set, loaded in a child process) on this machine."""
    assert vec_isa.vec_isa_verified()
    (marker,) = _markers(fresh)
    assert reported[0] in marker.read_text()


@x86
def test_no_cpp_compiler_changes_nothing(fresh: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def missing() -> str:
        raise RuntimeError("no C++ compiler found")  # what inductor's compiler search raises

    monkeypatch.setattr(vec_isa, "_compiler_fingerprint", missing)
    monkeypatch.setattr(vec_isa, "vector_width", lambda **_: missing())
    assert not vec_isa.vec_isa_verified()
    assert vec_isa.inductor_options("cpu", cpp_wrapper=True) == {"cpp_wrapper": True}
    assert _markers(fresh) == []


@x86
def test_the_vector_width_follows_aten_cpu_capability(monkeypatch: pytest.MonkeyPatch) -> None:
    """The width named in the options is that of the set inductor compiles for: the CPU's widest,
    or the one ``ATEN_CPU_CAPABILITY`` lowers it to (none: scalar code, width 0)."""
    widths = {str(isa): isa.bit_width() for isa in cpu_vec_isa.valid_vec_isa_list()}
    if "avx2" not in widths:
        pytest.skip("the CPU has no AVX2")
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    assert vec_isa.inductor_options("cpu")["cpp.simdlen"] == max(widths.values())
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    assert vec_isa.inductor_options("cpu")["cpp.simdlen"] == 256
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "default")
    assert vec_isa.inductor_options("cpu")["cpp.simdlen"] == 0


_TWO_WIDTHS = """
import os, sys, torch
from pathlib import Path
from hermpdqn.objectives.vec_isa import inductor_options

def f(x):
    return (x * 2.0 + 1.0).sum()

x = torch.randn(37, 129)
for capability in ("avx2", "default"):
    os.environ["ATEN_CPU_CAPABILITY"] = capability
    torch._dynamo.reset()
    assert torch.allclose(torch.compile(f, options=inductor_options("cpu"))(x), f(x), rtol=1e-5)
entries = [p for p in (Path(sys.argv[1]) / "fxgraph").glob("*/*") if p.is_dir()]
print(len(entries))
"""


@x86
def test_graphs_of_two_vector_widths_never_share_inductors_cache(tmp_path: Path) -> None:
    """Inductor's cache keys a CPU graph by neither the CPU nor ``ATEN_CPU_CAPABILITY``: without
    the width in the options, a graph generated for one width is served to a process of another
    (a shared cache folder, a lifted cap), whose kernels then overrun their buffers. With it,
    the same graph compiled for two widths is two entries, each computing what eager does."""
    import subprocess
    import sys

    if "avx2" not in {str(isa) for isa in cpu_vec_isa.valid_vec_isa_list()}:
        pytest.skip("the CPU has no AVX2")
    cache = tmp_path / "inductor"
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(cache), "XDG_CACHE_HOME": str(tmp_path)}
    done = subprocess.run(
        [sys.executable, "-c", _TWO_WIDTHS, str(cache)],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[-1] == "2"
