"""Write a benchmark's section of ``benchmarks/RESULTS.md``, with the provenance of its numbers.

Each benchmark script owns one section, delimited by ``<!-- BEGIN name -->`` / ``<!-- END name -->``
markers, and rewrites only that section (atomically: temp file + rename), so numbers in
RESULTS.md always come from a script run and carry the commit, date, machine and command.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

from omegaconf import OmegaConf

from hermpdqn.app.run_dir import write_text_atomic
from hermpdqn.objectives.cpuinfo import cpu_flags, isa_caps, usable_flags

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"
EXPERIMENTS = Path(__file__).resolve().parent.parent / "conf" / "experiment"
DEFAULT_RUNS = Path(__file__).resolve().parent / "runs" / "reproduce"
"""Where benchmarks/reproduce.py puts its draws (git-ignored)."""
PAPER_SEEDS = (0, 1, 20, 40, 60, 80, 100)
"""The paper's seven seeds (§5)."""
_HEADER = "# Benchmark results\n\nEvery section below is written by the script it names; do not edit numbers by hand.\n"


def git_commit() -> str:
    """The code's commit (:func:`hermpdqn.app.factory.code_commit`, the runs' default draw),
    with " (+ uncommitted changes)" when tracked files other than the benchmarks' outputs differ
    from it: a script run after another has rewritten RESULTS.md is still the committed code."""
    from hermpdqn.app.factory import code_commit

    outputs = ("benchmarks/RESULTS.md", "benchmarks/results/", "benchmarks/figures/",
               "benchmarks/checkpoints/")  # fmt: skip
    try:
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True,
        ).stdout.splitlines()  # fmt: skip
    except OSError:
        status = []
    dirty = any(not line[3:].startswith(outputs) for line in status)
    return code_commit() + (" (+ uncommitted changes)" if dirty else "")


MATMUL_FLAGS = ("amx_bf16", "avx512_bf16", "avx512f", "avx2")
"""CPU features that decide which matrix-product kernels torch runs (and so the rounding of a
training run, and whether bfloat16 products are fast)."""


def cpu_model(cpuinfo: str | None = None, environ: dict[str, str] | None = None) -> str:
    """The CPU's model name, family (generations a VM names alike run kernels at other speeds)
    and MATMUL_FLAGS, e.g. ``AMD EPYC, family 26 (avx512_bf16, avx512f, avx2)``, from
    ``/proc/cpuinfo`` (``cpuinfo``: its text, for tests); ``platform.processor()`` where that is
    unreadable; then the instruction-set caps in ``environ`` (default: this process's), if any."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return platform.processor() or "unknown CPU"
    fields: dict[str, str] = {}
    for k, _, v in (ln.partition(":") for ln in cpuinfo.splitlines()):
        fields.setdefault(k.strip(), v.strip())
    name, flags = fields.get("model name") or "unknown CPU", cpu_flags(cpuinfo)
    name += f", family {fields['cpu family']}" if fields.get("cpu family") else ""
    have = [f for f in MATMUL_FLAGS if f in flags]
    name = f"{name} ({', '.join(have)})" if have else name
    caps = ", ".join(f"{var}={value}" for var, value in isa_caps(environ))
    left = [f for f in MATMUL_FLAGS if f in usable_flags(None, flags, environ)] or ["none"]
    return f"{name}, kept to {', '.join(left)} by {caps}" if caps else name


def vector_tag(cpuinfo: str | None = None, environ: dict[str, str] | None = None) -> str:
    """The first of MATMUL_FLAGS this CPU has (``generic``: none), a RESULTS.md section suffix;
    under caps in ``environ`` that leave less, e.g. ``avx2_on_avx512_bf16``."""
    flags = cpu_flags(cpuinfo)
    tag, capped = (next((f for f in MATMUL_FLAGS if f in fs), "generic")
                   for fs in (flags, usable_flags(None, flags, environ)))  # fmt: skip
    return tag if capped == tag else f"{capped}_on_{tag}"


def provenance() -> str:
    """Commit, date, machine and command of the current run, as a Markdown list."""
    commit = git_commit()
    import torch

    machine = (f"{platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, {platform.system()}, "
               f"torch {torch.__version__}, {torch.get_num_threads()} thread(s)")  # fmt: skip
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    date = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    return f"- commit: `{commit}`\n- date: {date}\n- machine: {machine}\n- command: `{command}`\n"


def section_tag(tag: str) -> str:
    """``type=`` of every ``--section-tag`` (part of a RESULTS.md section name): the tag if it is
    letters, digits, ``-``, ``_`` and ``.``; else argparse's one-line usage error."""
    if not tag or not all(c.isalnum() or c in "-_." for c in tag):
        raise argparse.ArgumentTypeError(f"must be letters, digits, '-', '_' or '.', got {tag!r}")
    return tag


def update_section(name: str, title: str, body: str, results: Path | None = None) -> None:
    """Replace (or append) section ``name`` of ``results`` (default: RESULTS.md) with ``title``
    + provenance + ``body``."""
    results = RESULTS if results is None else results
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    block = f"{begin}\n## {title}\n\n{provenance()}\n{body.rstrip()}\n{end}"
    text = results.read_text() if results.exists() else _HEADER
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    write_text_atomic(results, text)


CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
"""The committed policies: only those behind the README's results table (manifest.json lists
them); every other policy is regenerated by its ``experiment=`` name."""


def record_policies(entries: list[dict], dest: Path = CHECKPOINTS) -> Path:
    """Add (or replace, by ``file``) ``entries`` in ``dest/manifest.json``: per committed policy
    its file, experiment, algorithm, task, seed, commit, final success rate and the RESULTS.md
    section that reports it."""
    path = dest / "manifest.json"
    current = json.loads(path.read_text()) if path.is_file() else []
    by_file = {e["file"]: e for e in current}
    by_file.update({e["file"]: e for e in entries})
    dest.mkdir(parents=True, exist_ok=True)
    write_text_atomic(
        path, json.dumps(sorted(by_file.values(), key=lambda e: e["file"]), indent=1) + "\n"
    )
    return path


def experiment_metadata(conf_dir: Path = EXPERIMENTS) -> dict[str, dict]:
    """``{name: {label, compare_to, plan}}`` of every experiment file, read without composing."""
    out = {}
    for path in sorted(conf_dir.glob("*.yaml")):
        meta = OmegaConf.to_container(OmegaConf.load(path)).get("experiment", {})  # type: ignore[union-attr]
        out[path.stem] = {"label": meta.get("label", path.stem), "compare_to": meta.get("compare_to"),
                          "plan": list(meta.get("plan", []))}  # fmt: skip
    return out
