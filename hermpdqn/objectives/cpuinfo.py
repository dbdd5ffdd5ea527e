"""The CPU's vendor and feature flags, as ``/proc/cpuinfo`` names them: what the speed choices
(:mod:`~hermpdqn.objectives.precision`, :mod:`~hermpdqn.objectives.mkl_dispatch`) are decided from.
Imports no torch."""

from __future__ import annotations

from pathlib import Path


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


__all__ = ["cpu_flags", "cpu_vendor"]
