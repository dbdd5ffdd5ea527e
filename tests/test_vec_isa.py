"""Inductor's check of the CPU's vector instructions, once per machine (hermpdqn.objectives.vec_isa)."""

from __future__ import annotations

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
    monkeypatch.setattr(cpu_vec_isa, "valid_vec_isa_list", lambda: list(_isas(reported[1:])))
    assert not vec_isa.vec_isa_verified()
    assert _markers(fresh) == []
    assert vec_isa.inductor_options("cpu", cpp_wrapper=True) == {"cpp_wrapper": True}


def test_the_users_setting_stands_and_other_devices_get_nothing(
    fresh: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(cpu_vec_isa, "valid_vec_isa_list", _must_not_run)
    with inductor_config.patch({"cpp.vec_isa_ok": False}):  # TORCHINDUCTOR_VEC_ISA_OK=0
        assert not vec_isa.vec_isa_verified()
        assert vec_isa.inductor_options("cpu") == {}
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
    assert not vec_isa.vec_isa_verified()
    assert vec_isa.inductor_options("cpu", cpp_wrapper=True) == {"cpp_wrapper": True}
    assert _markers(fresh) == []
