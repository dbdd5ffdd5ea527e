"""Aggregate the reproduction runs into the paper's Tables 1-2 and Figures 5-7.

Reads every run directory under ``--runs-dir`` (default ``benchmarks/runs``; written by
reproduce.py): ``eval.json`` (final greedy evaluation, 1000 episodes on fixed seeds),
``run.json`` (counters and wall-clock), ``metrics.jsonl`` (training curves) and
``reproduce.json`` (the plan entry: label, env, seed, budget). Run directories are git-ignored,
so a finished run whose directory is not on this machine (a fresh clone, a new sitting) is read
back from its committed ``results/<run>.json`` instead, which keeps its scores, counters and
(since they were stored) its training curves: an aggregate never drops a recorded run. Writes,
under ``--out-dir`` (default ``benchmarks/``):

- ``results/<run>.json``: per-seed raw numbers (eval.json + run.json fields, the curves the
  figures and the late-evaluation table read, thinned to at most 500 points) of finished runs;
- ``RESULTS.md`` section ``reproduction`` (scores: the top level of eval.json, i.e. the run's
  ``eval.networks``; the online-vs-target table reads ``by_networks``): Tables 1 and 2 in the paper's format (success rate and
  mean reward, mean ± sample std over seeds, seeds done / planned, budget) beside the paper's
  numbers, the IQM with a 95 % stratified-bootstrap interval, the original presets, the relay
  ablation, and the wall-clock of every run;
- ``figures/fig5_<env>.png`` / ``figures/fig6_<env>.png``: training success-rate curves, mean and
  ±1 std band over seeds, per algorithm (last-10 success for the direct task, last-100 for the
  relay task, and the total success rate so far, as the paper's two panels);
  ``figures/fig7_relay_trajectories.png``: flights of a trained relay HER-MPDQN policy;
- ``checkpoints/<run>.pt``: the ``policy.pt`` of every finished HER-MPDQN run (networks + config),
  for ``python -m hermpdqn.evaluate checkpoint=benchmarks/checkpoints/<run>.pt``.

Incomplete groups are shown as such (n/7 seeds), never padded; runs that failed are listed.
Runs off the paper's protocol (``--episodes`` of reproduce.py) are labelled "reduced budget".
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import logging
import math
import shutil
import statistics
import sys
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # `python benchmarks/aggregate.py` finds the benchmarks package

from benchmarks import _results  # noqa: E402
from benchmarks.plan import (  # noqa: E402
    ALGO_VARIANTS,
    ENV_TASK,
    INTERRUPTED_EXITS,
    PAPER_ALGOS,
    PAPER_EPISODES,
    PAPER_SEEDS,
)

log = logging.getLogger(__name__)

SECTION = "reproduction"
from hermpdqn.stats import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED  # noqa: E402

DISPLAY = {
    "hermpdqn": "HER-MPDQN",
    "herpdqn": "HER-PDQN",
    "mpdqn": "MP-DQN",
    "pdqn": "P-DQN",
    "hermpdqn-nogsm": "HER-MPDQN, no goal switching",
    "herpdqn-gsm": "HER-PDQN + goal switching",
    "hermpdqn-eq14": "HER-MPDQN, failed terminals from 0 (eq. 14 literally)",
    "hermpdqn-reach": "HER-MPDQN, GSM sub-goals reached by flying through (original rule)",
    "hermpdqn-lrdecay": "HER-MPDQN, learning rates annealed linearly to 10 %",
    "hermpdqn-avg": "HER-MPDQN, scored with an evaluation-only average (τ = 3e-4)",
    "hermpdqn-lrq1e-3": "HER-MPDQN, Q-network learning rate 1e-3 (paper: 1e-2)",
    "herpdqn-lrq1e-3": "HER-PDQN, Q-network learning rate 1e-3 (paper: 1e-2)",
    "mpdqn-lrq1e-3": "MP-DQN, Q-network learning rate 1e-3 (paper: 1e-2)",
    "pdqn-lrq1e-3": "P-DQN, Q-network learning rate 1e-3 (paper: 1e-2)",
    "hermpdqn-lrq3e-4": "HER-MPDQN, Q-network learning rate 3e-4 (paper: 1e-3)",
    "hermpdqn-compiled": "HER-MPDQN, compiled update (`optim.compile_update=true`)",
    "hermpdqn-bf16": "HER-MPDQN, bfloat16 products (`optim.matmul_precision=bfloat16`)",
    "hermpdqn-spc4": "HER-MPDQN, compiled update, 4 steps per call (`optim.steps_per_call=4`)",
    "hermpdqn-bf16-spc4": "HER-MPDQN, bfloat16 products, compiled, 4 steps per call",
    "hermpdqn-spc4-lrq1e-3": "HER-MPDQN, compiled, 4 steps per call, Q learning rate 1e-3",
    "hermpdqn-bf16-spc4-lrdecay": "HER-MPDQN, bfloat16, 4 steps per call, rates annealed to 10 %",
    "hermpdqn-bf16-spc4-u2": "HER-MPDQN, bfloat16, 4 steps per call, twice the gradient steps",
    "hermpdqn-bf16-spc4-u2-lrdecay": "HER-MPDQN, bfloat16, 4 steps per call, twice the steps, annealed",
    "hermpdqn-spc4-lrq1e-3-avg": "HER-MPDQN, compiled, 4 steps per call, Q rate 1e-3, average (τ = 3e-4)",
    "hermpdqn-spc4-lrq1e-3-lrdecay": "HER-MPDQN, compiled, 4 steps per call, Q rate 1e-3, annealed",
    "hermpdqn-bf16-spc4-lrdecay-avg": "HER-MPDQN, bfloat16, 4 steps per call, annealed, average (τ = 5e-5)",
    "hermpdqn-bf16-spc4-lrdecay-f001": "HER-MPDQN, bfloat16, 4 steps per call, rates annealed to 1 %",
}
# The paper's Tables 1 and 2 (mean ± std over 7 seeds, 1000 evaluation episodes), as printed:
# (success mean, success std, reward mean, reward std). The relay baselines' mean reward is
# printed as "-00.000 ± 0.000" in the paper, i.e. illegible: None.
PAPER: dict[tuple[str, str], tuple[float, float, float | None, float | None]] = {
    ("direct", "hermpdqn"): (0.810, 0.030, -40.095, 4.861),
    ("direct", "herpdqn"): (0.725, 0.082, -43.141, 11.917),
    ("direct", "mpdqn"): (0.412, 0.165, -70.504, 15.897),
    ("direct", "pdqn"): (0.305, 0.102, -84.504, 13.125),
    ("relay", "hermpdqn"): (0.885, 0.059, -57.758, 6.294),
    ("relay", "herpdqn"): (0.0, 0.0, None, None),
    ("relay", "mpdqn"): (0.0, 0.0, None, None),
    ("relay", "pdqn"): (0.0, 0.0, None, None),
}
CURVE_KEY = {"direct": "train/success_rate_10", "relay": "train/success_rate_100"}
"""Paper Figs. 5 and 6, left panels: success of the last 10 (direct) / 100 (relay) episodes."""
TOTAL_KEY = "train/success_rate_total"
"""Right panels: the success rate over the whole training so far."""


# ---------------------------------------------------------------------------------- reading
@dataclass
class Run:
    """One run directory, as found on disk."""

    name: str
    run_dir: Path
    label: str
    env: str
    seed: int
    budget: int
    num_envs: int | None
    eval: dict[str, Any] | None = None
    run: dict[str, Any] | None = None
    exits: list[int] = field(default_factory=list)
    commits: list[str] = field(default_factory=list)
    """The code commit of each start of the run (reproduce.py records them; empty: unrecorded)."""
    cpus: list[str] = field(default_factory=list)
    """The CPU of each start, as ``benchmarks._results.cpu_model`` names it (reproduce.py
    records it; empty: started before it did)."""
    archived_curves: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
    """None for a run read from its directory; for a run read back from its committed
    ``results/<run>.json`` (its directory is not on this machine), the curves stored there
    (empty where that file predates stored curves)."""
    archived_policy: Path | None = None
    """An archived run's committed ``checkpoints/<run>.pt``."""

    @property
    def archived(self) -> bool:
        """Read from ``results/<run>.json``, not from a run directory."""
        return self.archived_curves is not None

    def curve(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(episodes, values) of metric ``key``: from ``metrics.jsonl``, or an archived run's
        stored curve (empty arrays where it was not stored)."""
        if self.archived_curves is None:
            return read_curve(self.run_dir, key)
        empty = (np.zeros(0), np.zeros(0))
        return self.archived_curves.get(key, empty)

    @property
    def curves_missing(self) -> bool:
        """An archived run whose record predates stored curves (its curves are lost)."""
        return self.archived_curves is not None and not self.archived_curves

    @property
    def policy_path(self) -> Path:
        """The final policy's checkpoint: ``policy.pt`` of the run directory, or an archived
        run's committed copy."""
        return self.archived_policy or self.run_dir / "policy.pt"

    @property
    def task(self) -> str:
        return ENV_TASK.get(self.env, self.env)

    @property
    def paper_budget(self) -> bool:
        return self.budget == PAPER_EPISODES.get(self.task)

    @property
    def status(self) -> str:
        """``done``; ``interrupted`` (stopped by SIGINT / SIGTERM: it resumes when re-run);
        ``failed`` (last exit nonzero otherwise, not finished); or ``incomplete`` (running, or
        never finished)."""
        if self.eval is not None:
            return "done"
        if self.exits and self.exits[-1] in INTERRUPTED_EXITS:
            return "interrupted"
        if self.exits and self.exits[-1] != 0:
            return "failed"
        return "incomplete"

    @property
    def networks(self) -> str | None:
        """Which networks the top level of eval.json scores (runs from before eval.networks
        existed: online); None if not finished."""
        return None if self.eval is None else self.eval.get("networks", "online")

    def score(self, networks: str) -> float | None:
        """Final success rate of ``networks`` (online / target), None where not evaluated."""
        if self.eval is None:
            return None
        if "by_networks" in self.eval:
            ev = self.eval["by_networks"].get(networks)
            return None if ev is None else float(ev["success_rate"])
        return float(self.eval["success_rate"]) if self.networks == networks else None

    @property
    def group(self) -> tuple[str, str, int, int | None]:
        """Runs that differ only in the seed: (label, env, budget, num_envs)."""
        return (self.label, self.env, self.budget, self.num_envs)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except json.JSONDecodeError as err:
        log.warning("skipping unreadable %s: %s", path, err)
        return None


def load_run(run_dir: Path) -> Run | None:
    """Read one run directory; None if it holds neither reproduce.json nor run.json."""
    spec = _read_json(run_dir / "reproduce.json")
    info = _read_json(run_dir / "run.json")
    if spec is None and info is None:
        return None
    if spec is not None:
        label, env, seed = spec["label"], spec["env"], int(spec["seed"])
        budget, num_envs, exits = int(spec["budget"]), spec.get("num_envs"), spec.get("exits", [])
    else:  # a run made by hand with hermpdqn.train: its algo stands for the label
        assert info is not None
        label, env, seed = info["algo"], info["env"], int(info["seed"])
        budget, num_envs, exits = int(info["episodes"]), None, []
    return Run(
        name=run_dir.name,
        run_dir=run_dir,
        label=label,
        env=env,
        seed=seed,
        budget=budget,
        num_envs=num_envs,
        eval=_read_json(run_dir / "eval.json"),
        run=info,
        exits=list(exits),
        commits=list(spec.get("commits", [])) if spec is not None else [],
        cpus=list(spec.get("cpus", [])) if spec is not None else [],
    )


def load_runs(runs_dir: Path) -> list[Run]:
    """Every run under ``runs_dir``, sorted by name."""
    if not runs_dir.is_dir():
        return []
    runs = [load_run(d) for d in sorted(runs_dir.iterdir()) if d.is_dir()]
    return [r for r in runs if r is not None]


ARCHIVED_CURVE_KEYS = (*sorted(set(CURVE_KEY.values())), TOTAL_KEY, "eval/success_rate_target")
"""The metrics a finished run's ``results/<run>.json`` keeps (``curves``): what the figures and
the late-evaluation table read, so both can be rebuilt from a fresh clone."""
ARCHIVED_CURVE_POINTS = 500
"""At most this many points per stored curve (every n-th logged point, the last one kept): a
relay run logs 3000 of each, and the figures interpolate onto 201."""


def _thin(
    eps: np.ndarray, vals: np.ndarray, points: int = ARCHIVED_CURVE_POINTS
) -> dict[str, list]:
    """Every ``ceil(n / points)``-th point of a curve, always including its last one."""
    stride = max(1, math.ceil(eps.size / points))
    idx = np.arange(eps.size)[::stride]
    if eps.size and idx[-1] != eps.size - 1:
        idx = np.append(idx, eps.size - 1)
    return {
        "episodes": [int(e) for e in eps[idx]],
        "values": [round(float(v), 6) for v in vals[idx]],
    }


def load_archived_run(path: Path, checkpoints_dir: Path, runs_dir: Path) -> Run | None:
    """A finished run read back from its ``results/<run>.json`` (written by write_run_results);
    None if the file is unreadable or not such a record."""
    rec = _read_json(path)
    if rec is None or not {"name", "label", "env", "seed", "budget_episodes", "eval"} <= set(rec):
        return None
    curves = {
        key: (
            np.asarray(c["episodes"], dtype=np.float64),
            np.asarray(c["values"], dtype=np.float64),
        )
        for key, c in (rec.get("curves") or {}).items()
    }
    policy = checkpoints_dir / f"{rec['name']}.pt"
    return Run(
        name=rec["name"],
        run_dir=runs_dir / rec["name"],
        label=rec["label"],
        env=rec["env"],
        seed=int(rec["seed"]),
        budget=int(rec["budget_episodes"]),
        num_envs=rec.get("num_envs", _num_envs_from_name(rec["name"])),
        eval=rec["eval"],
        run=rec.get("run"),
        commits=list(rec.get("code_commits", [])),
        cpus=list(rec.get("cpus", [])),
        archived_curves=curves,
        archived_policy=policy if policy.is_file() else None,
    )


def _num_envs_from_name(name: str) -> int | None:
    """The plan's ``num_envs`` of a record from before results/*.json stored it: the run's
    ``-ne<N>`` name suffix (reproduce.py's RunSpec.name), else None (the config's default)."""
    tail = name.rsplit("-", 1)[-1]
    if tail.startswith("ne") and tail[2:].isdigit():
        return int(tail[2:])
    return None


def load_all_runs(runs_dir: Path, results_dir: Path, checkpoints_dir: Path) -> list[Run]:
    """The runs of ``runs_dir``, plus every finished run recorded in ``results_dir`` whose
    directory is not there (a fresh clone keeps the results, not the git-ignored runs), sorted
    by name. A run directory wins over its record."""
    runs = {r.name: r for r in load_runs(runs_dir)}
    if results_dir.is_dir():
        for path in sorted(results_dir.glob("*.json")):
            if path.stem in runs:
                continue
            r = load_archived_run(path, checkpoints_dir, runs_dir)
            if r is None:
                log.warning("skipping %s: not a run record", path)
                continue
            runs[r.name] = r
    return [runs[k] for k in sorted(runs)]


def read_curve(run_dir: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(episodes, values) of metric ``key`` in ``metrics.jsonl``, sorted by episode.

    A run resumed from a periodic checkpoint after a hard kill logs some episodes twice; the
    later record (the one the finished run continued from) wins.
    """
    points: dict[int, float] = {}
    path = run_dir / "metrics.jsonl"
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by a kill
            value = rec.get(key)
            if value is not None and "episode" in rec:
                points[int(rec["episode"])] = float(value)
    eps = np.array(sorted(points), dtype=np.float64)
    return eps, np.array([points[int(e)] for e in eps], dtype=np.float64)


# ---------------------------------------------------------------------------------- statistics
# One implementation with the sweep summary (hermpdqn.stats).
from hermpdqn.stats import (  # noqa: E402
    bootstrap_difference_ci,
    iqm,
    mean_std,
    paired_difference_ci,
    stratified_bootstrap_ci,
)


def _networks_table(runs: Sequence[Run], base: str = "online", other: str = "target") -> str:
    """Per group (paper budget): final success of the ``base`` and the ``other`` networks
    (online / target / average), on the same runs."""
    # One row per group of the tables (collection width included), so a row's means are the
    # same runs as a table row's.
    groups: dict[tuple[str, str, int], list[Run]] = {}
    for r in runs:
        scored = r.score(base) is not None and r.score(other) is not None
        if r.status == "done" and r.paper_budget and scored:
            groups.setdefault((r.env, r.label, r.num_envs or 0), []).append(r)
    lines = []
    for (env, label, num_envs), members in sorted(groups.items()):
        several_widths = any(k[:2] == (env, label) and k[2] != num_envs for k in groups)
        where = f"{env}, {num_envs} envs" if num_envs and several_widths else env
        x = [r.score(base) for r in members]
        y = [r.score(other) for r in members]
        diff = float(np.mean(y) - np.mean(x))
        ci = paired_difference_ci(y, x) if len(members) > 1 else None
        wins = sum(b > a for b, a in zip(y, x, strict=True))
        ties = sum(b == a for b, a in zip(y, x, strict=True))
        lines.append(
            f"| {DISPLAY.get(label, label)} | {where} | {len(members)} | {np.mean(x):.3f} | "
            f"{np.mean(y):.3f} | {diff:+.3f} | "
            + (f"[{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else "(1 seed)")
            + f" | {wins} / {ties} / {len(members) - wins - ties} |"
        )
    if not lines:
        return f"(no run scored with both the {base} and the {other} networks yet)"
    return (
        f"| algorithm | env | seeds | {base} | {other} | {other} - {base} | 95 % CI (paired "
        "bootstrap) | seeds better / equal / worse |\n|---|---|---|---|---|---|---|---|\n"
        + "\n".join(lines)
    )


def _same_training_text(
    runs: Sequence[Run], label: str, base: str, what: str = "the default runs"
) -> str:
    """Per env: how many of ``label``'s finished runs score exactly as ``base``'s run of the same
    seed with the online and the target networks (i.e. trained identically), and which do not;
    ``what`` names ``base``'s runs in the text."""
    by_key = {(r.label, r.env, r.seed, r.num_envs): r for r in runs if r.status == "done"}
    parts = []
    for env in sorted({r.env for r in runs if r.label == label and r.status == "done"}):
        same, differ = 0, []
        for r in sorted(runs, key=lambda r: r.seed):
            if r.label != label or r.env != env or r.status != "done":
                continue
            b = by_key.get((base, env, r.seed, r.num_envs))
            if b is None:
                continue
            scores = [(x.score("online"), x.score("target")) for x in (r, b)]
            if None not in scores[0] and scores[0] == scores[1]:
                same += 1
            else:
                commits = "/".join(",".join(x.commits) or "unrecorded" for x in (r, b))
                differ.append(f"seed {r.seed} (code {commits})")
        if same or differ:
            text = f"{env}: {same} of {same + len(differ)} seeds score exactly as {what}"
            parts.append(text + (f"; not {', '.join(differ)}" if differ else ""))
    return "; ".join(parts) or "no pairs of runs to compare yet"


# ---------------------------------------------------------------------------------- outputs
def write_run_results(runs: Sequence[Run], results_dir: Path) -> list[Path]:
    """``results/<run>.json`` for every finished run: plan entry, eval.json and run.json."""
    results_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for r in runs:
        if r.status != "done" or r.archived:  # an archived run's record is already there
            continue
        payload = {
            "name": r.name,
            "label": r.label,
            "algo": ALGO_VARIANTS.get(r.label, (r.label,))[0],
            "env": r.env,
            "task": r.task,
            "seed": r.seed,
            "budget_episodes": r.budget,
            "paper_budget": r.paper_budget,
            "eval": r.eval,
            "run": r.run,
            "code_commits": r.commits,
            "num_envs": r.num_envs,
            "cpus": r.cpus,
            "curves": {key: _thin(*r.curve(key)) for key in ARCHIVED_CURVE_KEYS},
        }
        path = results_dir / f"{r.name}.json"
        _results.write_text_atomic(path, json.dumps(payload, indent=2) + "\n")
        out.append(path)
    return out


PAPER_NUM_ENVS = 8
"""UAVs side by side under ``experiment=paper`` (conf/experiment/paper.yaml)."""


def copy_checkpoints(runs: Sequence[Run], dest: Path) -> list[Path]:
    """Copy ``policy.pt`` of the finished HER-MPDQN runs of the paper protocol at the paper's
    budget (the README's ``experiment=paper`` column) that have their run directory, and list
    them in ``dest/manifest.json``; every other run's policy is regenerated by its experiment's
    name."""
    out, entries = [], []
    for r in runs:
        src = r.run_dir / "policy.pt"
        table = r.label == "hermpdqn" and r.paper_budget and r.num_envs in (None, PAPER_NUM_ENVS)
        if r.archived or r.status != "done" or not table or not src.is_file():
            continue
        dest.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dest / f"{r.name}.pt")
        out.append(dest / f"{r.name}.pt")
        entries.append({
            "file": f"{r.name}.pt", "experiment": "paper", "algo": "hermpdqn", "task": r.env,
            "seed": r.seed, "commit": _results.git_commit(),
            "success_rate": (r.eval or {}).get("success_rate"), "section": "reproduction",
        })  # fmt: skip
    if entries:
        _results.record_policies(entries, dest)
    return out


def _budget_text(budget: int, task: str, num_envs: int | None) -> str:
    paper = PAPER_EPISODES.get(task)
    if budget == paper:
        text = f"{budget} (paper)"
    elif paper is not None and budget < paper:
        text = f"{budget} (**reduced budget**, paper {paper})"
    else:
        text = f"{budget} (paper {paper})"
    return text + (f", {num_envs} envs" if num_envs is not None else "")


def _fmt(x: float | None, digits: int = 3) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _group_rows(runs: Sequence[Run], env: str, labels: Sequence[str]) -> list[str]:
    """Table rows (ours + the paper's) for the groups of ``env`` and ``labels``."""
    groups: dict[tuple[str, str, int, int | None], list[Run]] = {}
    for r in runs:
        if r.env == env and r.label in labels:
            groups.setdefault(r.group, []).append(r)
    rows = []
    order = {lab: i for i, lab in enumerate(labels)}
    for key in sorted(groups, key=lambda k: (order[k[0]], -k[2], k[3] or 0)):
        label, _, budget, num_envs = key
        members = groups[key]
        done = [r for r in members if r.status == "done"]
        failed = [r for r in members if r.status == "failed"]
        planned = len(set(PAPER_SEEDS) | {r.seed for r in members})
        seeds = f"{len(done)}/{planned}"
        if failed:
            seeds += f" ({len(failed)} failed)"
        if done:
            sr = [r.eval["success_rate"] for r in done]  # type: ignore[index]
            rw = [r.eval["mean_reward"] for r in done]  # type: ignore[index]
            (sm, ss), (rm, rs) = mean_std(sr), mean_std(rw)
            ci = stratified_bootstrap_ci([np.array(sr)]) if len(done) > 1 else None
            # One seed has no spread: say so instead of printing a std of 0.
            cells = [
                f"{sm:.3f} ± {ss:.3f}" if len(done) > 1 else f"{sm:.3f} (1 seed, std n/a)",
                f"{rm:.2f} ± {rs:.2f}" if len(done) > 1 else f"{rm:.2f}",
                f"{iqm(np.array(sr)):.3f}"
                + (f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci else " (1 seed, no CI)"),
            ]
        else:
            cells = ["—", "—", "—"]
        task = ENV_TASK.get(env, env)
        budget_text = _budget_text(budget, task, num_envs)
        eval_eps = sorted({r.eval["episodes"] for r in done})  # type: ignore[index]
        if eval_eps and eval_eps != [1000]:
            budget_text += f"; evaluated on {'/'.join(map(str, eval_eps))} episodes, not 1000"
        online_only = sum(r.networks == "online" for r in done)
        if online_only:  # the top level is the online networks (not re-evaluated yet)
            budget_text += f"; {online_only} of {len(done)} scored with the online networks"
        rows.append(
            f"| {DISPLAY.get(label, label)} (ours) | {' | '.join(cells)} | {seeds} | "
            f"{budget_text} |"
        )
    return rows


def _paper_rows(task: str, labels: Sequence[str]) -> list[str]:
    rows = []
    for label in labels:
        if (task, label) not in PAPER:
            continue
        sm, ss, rm, rs = PAPER[(task, label)]
        reward = "— (illegible in the paper)" if rm is None else f"{rm:.2f} ± {rs:.2f}"
        rows.append(
            f"| {DISPLAY[label]} (paper) | {sm:.3f} ± {ss:.3f} | {reward} | — | 7/7 | "
            f"{PAPER_EPISODES[task]} (paper) |"
        )
    return rows


_HEAD = (
    "| algorithm | success rate | mean reward | success IQM [95 % CI] | seeds done / planned | training episodes |\n"
    "|---|---|---|---|---|---|"
)


def _table(runs: Sequence[Run], env: str, labels: Sequence[str], paper: bool) -> str:
    ours = _group_rows(runs, env, labels) or ["| (no runs yet) | | | | | |"]
    return "\n".join([_HEAD, *ours, *(_paper_rows(ENV_TASK[env], labels) if paper else [])])


def _paper_budget_scores(
    runs: Sequence[Run], env: str, label: str, networks: str | None = None
) -> list[float]:
    """Final success rates of ``label``'s finished paper-budget runs on ``env`` (the group with
    the most of them, should runs of several ``num_envs`` exist).

    ``networks``: None for each run's top-level score (its ``eval.networks``), else that kind
    of networks' score (runs not scored with it are left out).
    """
    groups: dict[int | None, list[float]] = {}
    for r in runs:
        if r.env == env and r.label == label and r.status == "done" and r.paper_budget:
            x = r.eval["success_rate"] if networks is None else r.score(networks)  # type: ignore[index]
            if x is not None:
                groups.setdefault(r.num_envs, []).append(float(x))
    if not groups:
        return []
    # The largest group; on a tie the narrower collection (the reference runs, 8 envs, before
    # e.g. a 32-env comparison group of as many seeds).
    return max(groups.items(), key=lambda kv: (len(kv[1]), -(kv[0] or 0)))[1]


def _done_by_seed(runs: Sequence[Run], label: str, env: str, num_envs: int) -> dict[int, Run]:
    """Finished paper-budget runs of (label, env, num_envs), by seed."""
    return {
        r.seed: r
        for r in runs
        if r.label == label
        and r.env == env
        and r.num_envs == num_envs
        and r.status == "done"
        and r.paper_budget
    }


def _success(r: Run, networks: str | None = None) -> float:
    """The final success rate of ``networks`` (None: the run's own ``eval.networks``)."""
    x = r.eval["success_rate"] if networks is None else r.score(networks)  # type: ignore[index]
    if x is None:
        raise ValueError(f"{r.name} has no final score of the {networks} networks")
    return float(x)


def _paired_cells(
    base: dict[int, Run],
    other: dict[int, Run],
    base_networks: str | None = None,
    other_networks: str | None = None,
) -> list[str]:
    """Cells comparing two groups of runs by seed: each group's success (mean ± std; of the
    given networks, None: each run's ``eval.networks``) and its training loop's median
    wall-clock, then other - base over the seeds both have (mean, 95 % paired-bootstrap CI,
    seeds better / not)."""
    cells = []
    for group, networks in ((base, base_networks), (other, other_networks)):
        sr = [_success(r, networks) for r in group.values()]
        walls = [r.run.get("wall_train_s") for r in group.values() if r.run]
        walls = [w for w in walls if w is not None]
        wall = f"{statistics.median(walls):.0f}" if walls else "—"
        if sr:
            m, sd = mean_std(sr)
            cells.append((f"{m:.3f} ± {sd:.3f} ({len(sr)} seeds)", wall))
        else:  # the group to compare with has no finished run yet
            cells.append(("— (0 seeds)", wall))
    seeds = sorted(set(base) & set(other))
    if seeds:
        xa = [_success(other[s], other_networks) for s in seeds]
        xb = [_success(base[s], base_networks) for s in seeds]
        diff = float(np.mean(np.subtract(xa, xb)))
        ci = paired_difference_ci(xa, xb) if len(seeds) > 1 else None
        wins = sum(x > y for x, y in zip(xa, xb, strict=True))
        diff_cells = [
            f"{diff:+.3f}",
            f"[{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else "(1 seed)",
            f"{wins} / {len(seeds) - wins}",
        ]
    else:
        diff_cells = ["—", "—", "—"]
    return [cells[0][0], cells[1][0], *diff_cells, cells[0][1], cells[1][1]]


def _num_envs_comparison(
    runs: Sequence[Run], label: str = "hermpdqn", base: int = 8, wide: int = 32
) -> str:
    """``label`` trained with ``wide`` environments side by side against ``base``, per env:
    final success (mean ± std), the paired difference over the seeds both have, and the
    training loop's wall-clock (median over runs; whatever load the runs shared the cores with)."""
    lines = []
    for env in ("direct", "relay"):
        wide_runs = _done_by_seed(runs, label, env, wide)
        if wide_runs:
            cells = _paired_cells(_done_by_seed(runs, label, env, base), wide_runs)
            lines.append(f"| {env} | {' | '.join(cells)} |")
    if not lines:
        return f"(no {label} runs with {wide} environments yet)"
    return (
        f"| env | {base} envs: success | {wide} envs: success | {wide} - {base} (paired, "
        f"same seeds) | 95 % CI (paired bootstrap) | seeds better / not | {base} envs: training "
        f"loop (s, median) | {wide} envs: training loop (s, median) |\n"
        "|---|---|---|---|---|---|---|---|\n" + "\n".join(lines)
    )


def _variant_comparison(
    runs: Sequence[Run],
    env: str,
    base: str,
    label: str,
    num_envs: int = 32,
    base_networks: str | None = None,
    networks: str | None = None,
    base_num_envs: int | None = None,
) -> str:
    """``label`` against ``base`` on ``env``, both at ``num_envs`` (``base`` at
    ``base_num_envs`` where given), paired by seed (as :func:`_num_envs_comparison`); scored
    with ``base_networks`` / ``networks`` (None: each run's own ``eval.networks``), named in the
    header where given."""
    other = _done_by_seed(runs, label, env, num_envs)
    if not other:
        return f"(no {label} {env} runs with {num_envs} environments yet)"
    base_width = num_envs if base_num_envs is None else base_num_envs
    cells = _paired_cells(
        _done_by_seed(runs, base, env, base_width), other, base_networks, networks
    )
    two_widths = base_width != num_envs

    def shown(group: str, width: int, nets: str | None) -> str:
        return (
            group + (f", {width} envs" if two_widths else "") + "`" + (f" ({nets})" if nets else "")
        )

    base_name, name = shown(base, base_width, base_networks), shown(label, num_envs, networks)
    widths = f"{base_width} / {num_envs}" if two_widths else f"{num_envs}"
    return (
        f"| env | `{base_name}: success | `{name}: success | difference (paired, same seeds) | "
        f"95 % CI (paired bootstrap) | seeds better / not | `{base_name}: training loop (s, "
        f"median) | `{name}: training loop (s, median) |\n"
        f"|---|---|---|---|---|---|---|---|\n| {env}, {widths} envs | {' | '.join(cells)} |"
    )


def _late_evaluations(runs: Sequence[Run], env: str, labels: Sequence[str]) -> str:
    """Per (label, num_envs) group of finished paper-budget runs: their periodic evaluations
    of the target networks (``eval/success_rate_target``, 100 greedy episodes each; runs from
    before it was logged are left out) over the last third of the training
    budget: the mean over seeds of each run's mean, of each run's standard deviation across
    those evaluations (how far the greedy policy swings late in training), and of its lowest
    one; beside the same runs' final 1000-episode score."""
    rows = []
    for label in labels:
        groups: dict[int | None, list[Run]] = {}
        for r in runs:
            if r.label == label and r.env == env and r.status == "done" and r.paper_budget:
                groups.setdefault(r.num_envs, []).append(r)
        for num_envs, group in sorted(groups.items(), key=lambda kv: kv[0] or 0):
            means, stds, lows, final = [], [], [], []
            for r in group:
                eps, vals = r.curve("eval/success_rate_target")
                late = vals[eps > r.budget * 2 / 3]
                if late.size >= 2:
                    means.append(float(late.mean()))
                    stds.append(float(late.std(ddof=1)))
                    lows.append(float(late.min()))
                    final.append(float(r.eval["success_rate"]))  # type: ignore[index]
            if not means:
                if any(r.curves_missing for r in group):
                    rows.append(
                        f"| `{label}` | {num_envs or 1} | 0 of {len(group)} | — | — | — | "
                        "— (curves not stored: runs read back from results/*.json written "
                        "before they kept curves) |"
                    )
                continue
            rows.append(
                f"| `{label}` | {num_envs or 1} | {len(means)} | {np.mean(means):.3f} | "
                f"{np.mean(stds):.3f} | {np.mean(lows):.3f} | {np.mean(final):.3f} |"
            )
    if not rows:
        return "(no finished runs with periodic evaluations yet)"
    return (
        "| variant | envs | seeds | late periodic evaluations: mean | their std within a run "
        "(mean over seeds) | their lowest (mean over seeds) | final score (mean) |\n"
        "|---|---|---|---|---|---|---|\n" + "\n".join(rows)
    )


POWER_Z = NormalDist().inv_cdf(0.975) + NormalDist().inv_cdf(0.8)
"""z of a two-sided 5 % test plus z of 80 % power (normal approximation)."""
POWER_MAX_SEEDS = 1000
"""Beyond this many seeds a power estimate is reported as 'over' it (the difference is ~0)."""


def seeds_for_power(a: Sequence[float], b: Sequence[float]) -> int | None:
    """Seeds per group a two-sided 5 % test needs to detect ``mean(a) - mean(b)`` with 80 % power.

    Normal approximation with the observed difference and sample variances:
    n = (z_0.975 + z_0.8)^2 (s_a^2 + s_b^2) / d^2. None where the difference is 0.
    """
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.size < 2 or y.size < 2:
        raise ValueError(f"need 2+ scores per group, got {x.size} and {y.size}")
    d = float(x.mean() - y.mean())
    if d == 0.0:
        return None
    return max(2, math.ceil(POWER_Z**2 * (x.var(ddof=1) + y.var(ddof=1)) / d**2))


def _difference_row(xa: Sequence[float], xb: Sequence[float]) -> tuple[str, str, str]:
    """(our difference, its 95 % CI, verdict) of ``mean(xa) - mean(xb)``, bootstrap over seeds."""
    if len(xa) < 2 or len(xb) < 2:
        return "—", "—", f"needs 2+ seeds each (have {len(xa)}, {len(xb)})"
    diff = float(np.mean(xa) - np.mean(xb))
    lo, hi = bootstrap_difference_ci(xa, xb)
    seeds = f"{len(xa)} vs {len(xb)} seeds"
    if lo > 0 or hi < 0:
        verdict = f"{'holds' if lo > 0 else 'reversed'} ({seeds})"
    else:
        n = seeds_for_power(xa, xb)
        power = (
            f"over {POWER_MAX_SEEDS} seeds each to resolve a difference this small"
            if n is None or n > POWER_MAX_SEEDS
            else f"~{n} seeds each for 80 % power at this difference"
        )
        verdict = f"not resolved ({seeds}; {power})"
    return f"{diff:+.3f}", f"[{lo:+.3f}, {hi:+.3f}]", verdict


def _ordering(
    runs: Sequence[Run], task: str, networks: str | None = None, variant: str = ""
) -> str:
    """The paper's ordering of the four algorithms on ``task``, checked pair by pair.

    Pairs: each algorithm against the next one down the paper's table (on the relay task, where
    the paper's baselines all score 0, HER-MPDQN against each baseline). Verdict from the 95 %
    bootstrap interval of our difference of means: ``holds`` (above 0), ``reversed`` (below 0) or
    ``not resolved`` (it spans 0 at this number of seeds; with the seeds a normal-approximation
    power calculation says would resolve the observed difference). ``networks``: which score
    (see :func:`_paper_budget_scores`). ``variant``: a label suffix (``"-lrq1e-3"``: the four
    algorithms' runs of that variant; the paper's difference is still the paper's).
    """
    labels = ("hermpdqn", "herpdqn", "mpdqn", "pdqn")
    if task == "relay":
        pairs = [("hermpdqn", b) for b in labels[1:]]
    else:
        ranked = sorted(labels, key=lambda lab: -PAPER[(task, lab)][0])
        pairs = list(itertools.pairwise(ranked))
    lines = []
    for a, b in pairs:
        xa = _paper_budget_scores(runs, task, a + variant, networks)
        xb = _paper_budget_scores(runs, task, b + variant, networks)
        paper = PAPER[(task, a)][0] - PAPER[(task, b)][0]
        ours, ci, verdict = _difference_row(xa, xb)
        lines.append(f"| {DISPLAY[a]} > {DISPLAY[b]} | {paper:+.3f} | {ours} | {ci} | {verdict} |")
    return (
        "| paper's ordering | paper's difference | our difference | 95 % CI (bootstrap over seeds) "
        "| verdict |\n|---|---|---|---|---|\n" + "\n".join(lines)
    )


ABLATION_EFFECTS = (
    ("goal switching, multi-pass", "hermpdqn", "hermpdqn-nogsm"),
    ("goal switching, single pass", "herpdqn-gsm", "herpdqn"),
    ("multi-pass, with goal switching", "hermpdqn", "herpdqn-gsm"),
    ("multi-pass, without goal switching", "hermpdqn-nogsm", "herpdqn"),
)
"""The relay ablation's four effects: (what, with it, without it)."""


def _effects(runs: Sequence[Run], env: str = "relay") -> str:
    """Each ablation effect as a difference of mean success with its bootstrap interval."""
    lines = []
    for what, a, b in ABLATION_EFFECTS:
        ours, ci, verdict = _difference_row(
            _paper_budget_scores(runs, env, a), _paper_budget_scores(runs, env, b)
        )
        lines.append(f"| {what} | {DISPLAY[a]} - {DISPLAY[b]} | {ours} | {ci} | {verdict} |")
    return (
        "| effect of | comparison | difference | 95 % CI (bootstrap over seeds) | verdict |\n"
        "|---|---|---|---|---|\n" + "\n".join(lines)
    )


def _aggregate_iqm(runs: Sequence[Run]) -> str:
    """IQM over both tasks per algorithm, stratified by task (paper budget only, both tasks done)."""
    lines = []
    for label in ("hermpdqn", "herpdqn", "mpdqn", "pdqn"):
        per_task = []
        for env in ("direct", "relay"):
            sr = [
                r.eval["success_rate"]  # type: ignore[index]
                for r in runs
                if r.label == label
                and r.env == env
                and r.status == "done"
                and r.paper_budget
                and r.num_envs is None
            ]
            per_task.append(np.array(sr))
        if all(s.size > 1 for s in per_task):
            lo, hi = stratified_bootstrap_ci(per_task)
            n = "+".join(str(s.size) for s in per_task)
            lines.append(
                f"| {DISPLAY[label]} | {iqm(np.concatenate(per_task)):.3f} | [{lo:.3f}, {hi:.3f}] | {n} |"
            )
    if not lines:
        return ""
    return (
        "IQM of the final success rate over both tasks (runs stratified by task, paper budget):\n\n"
        "| algorithm | IQM | 95 % CI | runs (direct+relay) |\n|---|---|---|---|\n"
        + "\n".join(lines)
        + "\n"
    )


def _wall_table(runs: Sequence[Run]) -> str:
    lines = [
        "| run | status | episodes | env steps | updates | train (s) | of which updates (s) | ms / update | final eval (s) | success | code |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        info = r.run or {}
        upd, t_upd = info.get("updates"), info.get("wall_update_s")
        ms = 1000 * t_upd / upd if upd and t_upd is not None else None
        status = r.status + ("" if r.paper_budget else ", reduced budget")
        if r.status == "failed":
            status += f" (exit code {r.exits[-1]})"
        sr = r.eval["success_rate"] if r.eval else None
        # Distinct commits in order: a run resumed under newer code lists each one.
        code = ", ".join(f"`{c}`" for c in dict.fromkeys(r.commits)) or "unrecorded"
        if r.cpus:  # runs from before reproduce.py recorded the CPU leave it out
            code += " on " + ", ".join(dict.fromkeys(r.cpus))
        lines.append(
            f"| {r.name} | {status} | {info.get('episodes', '—')} | {info.get('env_steps', '—')} | "
            f"{upd if upd is not None else '—'} | {_fmt(info.get('wall_train_s'), 1)} | "
            f"{_fmt(t_upd, 1)} | {_fmt(ms, 2)} | {_fmt(info.get('wall_final_eval_s'), 1)} | {_fmt(sr)} | {code} |"
        )
    return "\n".join(lines)


def _relay_speed_width_parts(runs: Sequence[Run]) -> list[str]:
    """Section 'The relay speed configuration: 128 environments': the annealed relay fast
    configuration trained with 128 UAVs side by side (the width of the AMD EPYC's timing pair,
    section run_speed_relay_ne128_...) against 32, paired by seed, target networks."""
    label = "hermpdqn-bf16-spc4-lrdecay"
    if not _done_by_seed(runs, label, "relay", 128):
        return []
    return [
        "### The relay speed configuration: 128 environments",
        f"`{label}` (bfloat16 products, 4 steps per compiled call, both learning rates annealed "
        "to 10 %) with `num_envs=128`, the configuration of the relay timing pair on the AMD "
        "EPYC (section `run_speed_relay_ne128_hermpdqn-bf16-spc4-lrdecay_compiled-bf16-spc4_"
        "amd-epyc`), paired by seed with the same training at 32 environments: the first draw "
        f"(`{label}`, the earlier CPU) and the second (`{label}-avg`, which trains as it, on the "
        "AMD EPYC), both scored with their target networks. Only the collection width differs "
        "(and, for the first draw, the CPU); wall-clock under whatever load the runs shared the "
        "cores with.",
        _variant_comparison(runs, "relay", label, label, 128, base_num_envs=32),
        _variant_comparison(
            runs, "relay", f"{label}-avg", label, 128, "target", "target", base_num_envs=32
        ),
        f"Annealed ten times further (`{label}-f001`: `optim.lr_final_fraction=0.01`, both "
        "rates at 1 % of their base at the last episode), paired by seed with the runs above:",
        _variant_comparison(runs, "relay", label, f"{label}-f001", 128),
        _table(runs, "relay", (label, f"{label}-f001"), paper=False),
    ]


def _averaged_weights_parts(runs: Sequence[Run]) -> list[str]:
    """Section 'Scoring the fast configurations with an average of the weights': the direct
    fast configuration at α_Q = 1e-3 and the annealed relay one, each scored with its target
    networks and with an evaluation-only Polyak average of the online weights (same runs),
    and the direct one annealed, paired with the target-network scores of those runs."""
    avg_runs = [r for r in runs if r.label.endswith("-avg") and r.label != "hermpdqn-avg"]
    return [
        "### Scoring the fast configurations with an average of the weights",
        "`hermpdqn-spc4-lrq1e-3-avg` (direct, 32 environments) trains as `hermpdqn-spc4-lrq1e-3` "
        "and `hermpdqn-bf16-spc4-lrdecay-avg` (relay, 32 environments) as "
        "`hermpdqn-bf16-spc4-lrdecay`; both also keep an evaluation-only Polyak average of the "
        "online weights (`eval.networks=average`; τ = 3e-4 per gradient step direct, ~80 "
        "episodes; τ = 5e-5 relay, ~3000 episodes) and score it beside the target networks, on "
        "the same runs. Training does not depend on the average, but it does depend on the CPU: "
        "compiled kernels round differently on another instruction set, so runs of a seed on "
        "different CPUs train differently (the CPU of each run is in its `code` cell of the "
        "wall-clock table where reproduce.py recorded it). "
        + _same_training_text(
            runs, "hermpdqn-spc4-lrq1e-3-avg", "hermpdqn-spc4-lrq1e-3", "`hermpdqn-spc4-lrq1e-3`"
        )
        + "; "
        + _same_training_text(
            runs,
            "hermpdqn-bf16-spc4-lrdecay-avg",
            "hermpdqn-bf16-spc4-lrdecay",
            "`hermpdqn-bf16-spc4-lrdecay`",
        )
        + ".",
        "Target networks against the average, the same runs:",
        _networks_table(avg_runs, "target", "average"),
        "The direct fast configuration at 1e-3 with both learning rates annealed linearly to 10 % "
        "(`hermpdqn-spc4-lrq1e-3-lrdecay`), paired by seed with the target-network scores of "
        "`hermpdqn-spc4-lrq1e-3-avg` (constant rates, run on the same CPU) and with "
        "`hermpdqn-spc4-lrq1e-3`:",
        _variant_comparison(
            runs,
            "direct",
            "hermpdqn-spc4-lrq1e-3-avg",
            "hermpdqn-spc4-lrq1e-3-lrdecay",
            base_networks="target",
        ),
        _variant_comparison(
            runs, "direct", "hermpdqn-spc4-lrq1e-3", "hermpdqn-spc4-lrq1e-3-lrdecay"
        ),
        _table(
            runs,
            "direct",
            ("hermpdqn-spc4-lrq1e-3", "hermpdqn-spc4-lrq1e-3-avg", "hermpdqn-spc4-lrq1e-3-lrdecay"),
            paper=False,
        ),
        "Relay, 32 environments: the annealed runs of either CPU against each other (the "
        "average variant's top-level score is its average's), and on the CPU of the average "
        "variant's runs against the constant-rate fast configuration there "
        "(`hermpdqn-bf16-spc4` with 32 environments, which trains as `hermpdqn-bf16`):",
        _variant_comparison(
            runs,
            "relay",
            "hermpdqn-bf16-spc4-lrdecay",
            "hermpdqn-bf16-spc4-lrdecay-avg",
            networks="target",
        ),
        _variant_comparison(
            runs, "relay", "hermpdqn-bf16-spc4", "hermpdqn-bf16-spc4-lrdecay-avg", networks="target"
        ),
        _variant_comparison(runs, "relay", "hermpdqn-bf16-spc4", "hermpdqn-bf16-spc4-lrdecay-avg"),
        _table(
            runs,
            "relay",
            ("hermpdqn-bf16-spc4-lrdecay", "hermpdqn-bf16-spc4-lrdecay-avg"),
            paper=False,
        ),
        "One configuration's runs of both CPUs pooled (a seed's two runs differ only by the "
        "rounding of the CPU's kernels, so they are two draws of the same training; the bootstrap "
        "resamples runs):",
        _pooled_table(
            runs,
            "relay",
            (
                (
                    "constant rates, target networks",
                    ("hermpdqn-bf16", "hermpdqn-bf16-spc4"),
                    "target",
                ),
                (
                    "annealed, target networks",
                    ("hermpdqn-bf16-spc4-lrdecay", "hermpdqn-bf16-spc4-lrdecay-avg"),
                    "target",
                ),
            ),
        ),
    ]


def _pooled_table(
    runs: Sequence[Run],
    env: str,
    rows: Sequence[tuple[str, Sequence[str], str]],
    num_envs: int = 32,
) -> str:
    """One row per (name, labels, networks): the finished paper-budget runs of any of
    ``labels`` on ``env`` with ``num_envs`` environments, scored with ``networks``, pooled: how
    many runs and CPUs, mean ± std, IQM with its bootstrap interval over runs."""
    lines = []
    for name, labels, networks in rows:
        members = [
            r
            for label in labels
            for r in _done_by_seed(runs, label, env, num_envs).values()
            if r.score(networks) is not None
        ]
        if not members:
            continue
        x = np.array([r.score(networks) for r in members], dtype=np.float64)
        m, sd = mean_std(x)
        lo, hi = stratified_bootstrap_ci([x]) if x.size > 1 else (math.nan, math.nan)
        cpus = {", ".join(dict.fromkeys(r.cpus)) or "unrecorded" for r in members}
        lines.append(
            f"| {name} | {', '.join(f'`{lab}`' for lab in labels)} | {x.size} "
            f"({len({r.seed for r in members})} seeds) | {'; '.join(sorted(cpus))} | "
            f"{m:.3f} ± {sd:.3f} | {iqm(x):.3f} [{lo:.3f}, {hi:.3f}] |"
        )
    if not lines:
        return "(no runs to pool yet)"
    return (
        "| configuration | labels | runs | CPUs | success | IQM [95 % CI] |\n"
        "|---|---|---|---|---|---|\n" + "\n".join(lines)
    )


def results_markdown(runs: Sequence[Run], figures: Sequence[Path], out_dir: Path) -> str:
    """The body of RESULTS.md's ``reproduction`` section."""
    paper_labels = ("hermpdqn", "herpdqn", "mpdqn", "pdqn")
    ablation = ("hermpdqn", "hermpdqn-nogsm", "herpdqn", "herpdqn-gsm")
    n_done = sum(r.status == "done" for r in runs)
    n_archived = sum(r.archived for r in runs)
    on_disk = len(runs) - n_archived
    read_back = (
        f" and {n_archived} finished runs read back from their `results/*.json` (their run "
        "directories, git-ignored, are not on the machine that aggregated)"
        if n_archived
        else ""
    )
    parts = [
        f"{n_done} finished runs: {n_done - n_archived} of {on_disk} run directories finished"
        f"{read_back}. Our rows: mean ± sample std (ddof = 1) "
        "over seeds of the final greedy evaluation (1000 episodes on fixed evaluation seeds; "
        "target networks, see 'Online networks vs their targets'); "
        f"IQM with a 95 % percentile interval of the bootstrap over seeds ({BOOTSTRAP_RESAMPLES} "
        f"resamples, seed {BOOTSTRAP_SEED}). Rows marked (paper) are the paper's published "
        "numbers, copied from its Tables 1-2, not ours. A group with fewer than 7/7 seeds is "
        "incomplete and shown as such.",
        "### Table 1: direct navigation",
        _table(runs, "direct", paper_labels, paper=True),
        "### Table 2: relay navigation",
        _table(runs, "relay", paper_labels, paper=True),
        "### The paper's ordering of the algorithms",
        "Differences of mean final success rate, ours and the paper's; verdict from the 95 % "
        "interval of the bootstrap over seeds (each group resampled apart, "
        f"{BOOTSTRAP_RESAMPLES} resamples): holds (interval above 0), reversed (below 0), not "
        "resolved (spans 0).",
        "Direct:\n\n" + _ordering(runs, "direct"),
        "Relay:\n\n" + _ordering(runs, "relay"),
        "The same comparison scored with the online networks (the paper presumably scored "
        "those; the tables above use the target networks):",
        "Direct, online networks:\n\n" + _ordering(runs, "direct", "online"),
        "### Original-code presets (the authors' code's dynamics, 200-step evaluation horizon)",
        "For comparison, not produced here: the authors' code, run unchanged on this machine "
        "(issue 6), evaluated 0.860 (seed 0) and 0.895 (seed 1) on the direct task.",
        "`direct_original`:\n\n" + _table(runs, "direct_original", ("hermpdqn",), paper=False),
        "`relay_original`:\n\n" + _table(runs, "relay_original", ("hermpdqn",), paper=False),
        "### Relay ablation: multi-pass vs single pass, with and without goal switching",
        _table(runs, "relay", ablation, paper=False),
        "Each effect as a difference of mean success rates (holds: the 95 % interval of the "
        "bootstrap over seeds lies above 0):",
        _effects(runs),
        "### Failed terminals: bootstrapped from -1/(1-γ) (default) or from 0 (eq. 14 literally)",
        "Under the paper's sparse reward, leaving the arena ends an episode with a higher return "
        "than trying for the goal; bootstrapped from 0 (`loss.absorbing_failure=false`), "
        "HER-MPDQN learns to leave (docs/failed_terminals.md). Same agent, environment and "
        "reward; only the bootstrap of failed terminal steps differs.",
        "Direct:\n\n" + _table(runs, "direct", ("hermpdqn", "hermpdqn-eq14"), paper=False),
        "Relay:\n\n" + _table(runs, "relay", ("hermpdqn", "hermpdqn-eq14"), paper=False),
        "### Goal switching: what reaches a hindsight stage-1 goal",
        "Default (`replay.gsm_subgoal=catch`): a CATCH within the catch radius of it, as for the "
        "real supply. `hermpdqn-reach` (`replay.gsm_subgoal=reach`, the original code's rule): "
        "any step ending within the goal radius; the agent learns to circle the supply "
        "(hermpdqn/data/hindsight.py, 'Why catch').",
        _table(runs, "relay", ("hermpdqn", "hermpdqn-reach"), paper=False),
    ]
    parts += [
        "### Online networks vs their targets (`eval.networks`)",
        "The same finished runs, scored with the online networks and with their target "
        "networks, the Polyak average (τ = 0.001 per gradient step) the soft updates keep; same "
        "final protocol (1000 greedy episodes, fixed evaluation seeds). The tables above use the "
        "target networks (`eval.networks=target`, the default) wherever a run has been scored "
        "with both; runs trained before that option were re-scored from their last checkpoint "
        "by `benchmarks/reevaluate.py` (which checks that the online networks reproduce the "
        "stored evaluation exactly). The paper presumably scored the online networks.",
        _networks_table(runs),
        "Runs that also kept the evaluation-only average of the online weights "
        "(`eval.networks=average`, `hermpdqn/objectives/averaging.py`): it leaves training "
        "untouched, so a run of the same code and seed trains as the default run does "
        f"({_same_training_text(runs, 'hermpdqn-avg', 'hermpdqn')}). "
        "Its rate (τ = 3e-4 per step, ~3300 steps) was picked from a probe of τ in {3e-3, 1e-3, "
        "3e-4, 1e-4} on seeds 0 and 1, two of the seven seeds below.",
        _networks_table(runs, "target", "average"),
        "### Beyond the paper: scoring an average, annealing the rates, a lower Q learning rate",
        "Each row at its own top-level score: HER-MPDQN (target networks), the same training "
        "scored with the evaluation-only average, a run with both learning rates annealed "
        "linearly to 10 % (`optim.lr_schedule=linear`, target networks), and a run with the "
        "direct task's Q-network learning rate at 1e-3 instead of the paper's 1e-2 "
        "(`optim.lr_qvalue=1e-3`, the relay task's rate; target networks).",
        _table(
            runs,
            "direct",
            ("hermpdqn", "hermpdqn-avg", "hermpdqn-lrdecay", "hermpdqn-lrq1e-3"),
            paper=False,
        ),
        "Relay (`hermpdqn-lrq3e-4`: the relay task's Q-network learning rate at 3e-4 instead "
        "of the paper's 1e-3; target networks):\n\n"
        + _table(runs, "relay", ("hermpdqn", "hermpdqn-avg", "hermpdqn-lrq3e-4"), paper=False),
        "### The paper's ordering at the lower Q learning rate (direct)",
        "The four algorithms with `optim.lr_qvalue=1e-3` instead of the paper's 1e-2 (all else "
        "the paper's), so that the comparison does not hang on one learning rate; target "
        "networks, verdicts as above.",
        _table(runs, "direct", tuple(f"{a}-lrq1e-3" for a in paper_labels), paper=False),
        _ordering(runs, "direct", variant="-lrq1e-3"),
    ]
    parts += [
        "### Collection width: 32 environments side by side instead of 8",
        "HER-MPDQN with `num_envs=32`: the same episodes, the same U gradient steps after each "
        "finished episode, the same replay and schedules; only more UAVs are stepped (and their "
        "actions inferred) in one batch, so a collector iteration costs a little more (2.7 "
        "against 2.4 ms on relay, measured under load) while bringing 4x the transitions, and "
        "a finished episode's updates land while 31 other "
        "episodes are in flight instead of 7. Wall-clock here is each run's training loop under "
        "whatever load it shared the 2 cores with (see 'Wall-clock of every run' and the "
        "run_speed sections for timings of idle pairs).",
        _num_envs_comparison(runs),
        "Every group of the direct task's HER-MPDQN at either width, with the compiled update "
        "(`hermpdqn-compiled`, the fast configuration of 'run_speed_direct_ne32'; compiled and "
        "eager runs of a seed round differently, so they train differently):",
        _table(runs, "direct", ("hermpdqn", "hermpdqn-compiled"), paper=False),
        "### bfloat16 products (relay, 32 environments)",
        "`hermpdqn-bf16`: the relay task with the fused update's large matrix products (at least "
        "3·2^20 multiply-adds: the hidden layers of both networks, online and target, forward "
        "and backward) in bfloat16 (`optim.matmul_precision=bfloat16`; weights, gradients, "
        "losses and Adam stay float32), against the float32 runs of the same seeds, both with "
        "32 environments and the compiled update. Wall-clock as above: whatever load the runs "
        "shared the cores with (the run_speed sections time idle pairs).",
        _variant_comparison(runs, "relay", "hermpdqn", "hermpdqn-bf16"),
        "### Several gradient steps per compiled call (the fast configurations)",
        "`hermpdqn-spc4` (direct) and `hermpdqn-bf16-spc4` (relay): the compiled update with "
        "`optim.steps_per_call=4`, an episode's gradient steps four at a time through one graph. "
        "It is meant to train bit for bit as one step per call; checked against the direct runs "
        "of the same seed and width with one step per call (`hermpdqn-compiled`): "
        + _same_training_text(
            runs, "hermpdqn-spc4", "hermpdqn-compiled", "the one-step compiled runs"
        )
        + ". The relay configuration's runs here use 64 environments, so they have no one-step "
        "twin here and are their own learning results (the issue-6 relay timing pair ran 32: "
        "section `run_speed_relay_ne32_compiled-bf16-spc4`, with its runs' success rates):",
        _table(runs, "direct", ("hermpdqn-compiled", "hermpdqn-spc4"), paper=False),
        _table(runs, "relay", ("hermpdqn", "hermpdqn-bf16", "hermpdqn-bf16-spc4"), paper=False),
        "The direct fast configuration at the lower Q learning rate (`optim.lr_qvalue=1e-3`, "
        "variant `hermpdqn-spc4-lrq1e-3`, 32 environments), paired by seed with the same "
        "configuration at the paper's 1e-2, and beside the eager 8-environment runs at 1e-3:",
        _variant_comparison(runs, "direct", "hermpdqn-spc4", "hermpdqn-spc4-lrq1e-3"),
        _table(
            runs,
            "direct",
            ("hermpdqn-lrq1e-3", "hermpdqn-spc4", "hermpdqn-spc4-lrq1e-3"),
            paper=False,
        ),
        "### Against the relay plateau: annealed learning rates, twice the gradient steps",
        "The relay agent's periodic evaluations level off near 0.91 from episode ~19 000 on and "
        "swing between evaluations (table below), so the paper's 30 000 episodes are not what "
        "holds it below the 0.95 aim. On the fast relay configuration at 32 environments "
        "(bfloat16 products, compiled, 4 steps per call; paired by seed with `hermpdqn-bf16`, "
        "which trains bit for bit as it): both learning rates annealed linearly to 10 % over the "
        "budget (`optim.lr_schedule=linear`, variant `hermpdqn-bf16-spc4-lrdecay`), and twice "
        "the paper's gradient steps after each episode (`optim.updates_multiplier=2`, variant "
        "`hermpdqn-bf16-spc4-u2`), and both (`hermpdqn-bf16-spc4-u2-lrdecay`). Target "
        "networks; wall-clock under whatever load the runs shared the cores with.",
        _variant_comparison(runs, "relay", "hermpdqn-bf16", "hermpdqn-bf16-spc4-lrdecay"),
        _variant_comparison(runs, "relay", "hermpdqn-bf16", "hermpdqn-bf16-spc4-u2"),
        _variant_comparison(runs, "relay", "hermpdqn-bf16", "hermpdqn-bf16-spc4-u2-lrdecay"),
        _table(
            runs,
            "relay",
            (
                "hermpdqn",
                "hermpdqn-bf16",
                "hermpdqn-bf16-spc4-lrdecay",
                "hermpdqn-bf16-spc4-u2",
                "hermpdqn-bf16-spc4-u2-lrdecay",
            ),
            paper=False,
        ),
        "The periodic evaluations of the last third of training (episodes 20 001-30 000, one "
        "every 1000 episodes, 100 greedy episodes each, target networks), per variant and width:",
        _late_evaluations(
            runs,
            "relay",
            (
                "hermpdqn",
                "hermpdqn-bf16",
                "hermpdqn-bf16-spc4",
                "hermpdqn-bf16-spc4-lrdecay",
                "hermpdqn-bf16-spc4-u2",
                "hermpdqn-bf16-spc4-u2-lrdecay",
                "hermpdqn-bf16-spc4-lrdecay-avg",
            ),
        ),
    ]
    parts += _averaged_weights_parts(runs)
    parts += _relay_speed_width_parts(runs)
    agg = _aggregate_iqm(runs)
    if agg:
        parts.append(agg)
    if figures:
        parts.append("### Figures\n\n" + "\n".join(f"- `{_rel(f, out_dir)}`" for f in figures))
    parts += [
        "### Wall-clock of every run",
        "`code`: the commit each start of the run ran, as reproduce.py recorded it (`unrecorded`: "
        "started before reproduce.py recorded commits).",
        _wall_table(runs),
    ]
    return "\n\n".join(parts) + "\n"


def _rel(path: Path, base: Path) -> str:
    try:
        return str(path.relative_to(base))
    except ValueError:
        return str(path)


# ---------------------------------------------------------------------------------- figures
def mean_band(
    curves: Sequence[tuple[np.ndarray, np.ndarray]], grid: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """Mean and std across runs of curves interpolated onto ``grid`` (each only within its range).

    Returns (mean, std, number of runs); a grid point beyond a run's records does not count
    that run, and points no run covers are NaN (left undrawn).
    """
    stack = np.full((len(curves), grid.size), np.nan)
    for i, (x, y) in enumerate(curves):
        if x.size == 0:
            continue
        inside = (grid >= x[0]) & (grid <= x[-1])
        stack[i, inside] = np.interp(grid[inside], x, y)
    with warnings.catch_warnings():  # all-NaN columns (no run reaches them) stay NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(stack, axis=0)
        std = np.nanstd(stack, axis=0)
    return mean, std, len(curves)


def plot_curves(runs: Sequence[Run], figures_dir: Path) -> list[Path]:
    """One figure per (env, budget): the paper's Figs. 5 (direct) and 6 (relay), both panels."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    by_fig: dict[tuple[str, int, int | None], dict[str, list[Run]]] = {}
    for r in runs:
        by_fig.setdefault((r.env, r.budget, r.num_envs), {}).setdefault(r.label, []).append(r)
    out = []
    for (env, budget, num_envs), labels in sorted(by_fig.items(), key=lambda kv: str(kv[0])):
        task = ENV_TASK.get(env, env)
        number = 5 if task == "direct" else 6
        window = 10 if task == "direct" else 100
        suffix = ("" if budget == PAPER_EPISODES.get(task) else f"-ep{budget}") + (
            f"-ne{num_envs}" if num_envs is not None else ""
        )
        path = figures_dir / f"fig{number}_{env}{suffix}.png"
        lost = [r for rs in labels.values() for r in rs if r.curves_missing]
        if lost and path.is_file():
            # Runs archived before results/*.json stored curves: redrawing without them would
            # silently drop their seeds from a figure made when their directories were here.
            log.warning("keeping %s: %d of its runs have no stored curves", path, len(lost))
            out.append(path)
            continue
        fig = Figure(figsize=(11, 4.2), dpi=100)
        FigureCanvasAgg(fig)
        axes = [fig.add_subplot(1, 2, i + 1) for i in range(2)]
        grid = np.linspace(0, budget, 201)
        drawn = False
        order = list(ALGO_VARIANTS)
        for label in sorted(labels, key=lambda lab: order.index(lab) if lab in order else 99):
            members = sorted(labels[label], key=lambda r: r.seed)
            for ax, key in zip(axes, (CURVE_KEY[task], TOTAL_KEY), strict=True):
                read = [(r, r.curve(key)) for r in members]
                read = [(r, c) for r, c in read if c[0].size]
                if not read:
                    continue
                mean, std, n = mean_band([c for _, c in read], grid)
                # Runs still training contribute up to where they are: say how many.
                unfinished = sum(r.status != "done" for r, _ in read)
                seeds = f"{n} seeds" + (f", {unfinished} unfinished" if unfinished else "")
                style = "-" if label in PAPER_ALGOS else "--"
                (line,) = ax.plot(grid, mean, style, label=f"{DISPLAY.get(label, label)} ({seeds})")
                ax.fill_between(
                    grid,
                    np.clip(mean - std, 0, 1),
                    np.clip(mean + std, 0, 1),
                    color=line.get_color(),
                    alpha=0.2,
                    linewidth=0,
                )
                drawn = True
        if not drawn:
            continue
        axes[0].set_ylabel(f"success rate, last {window} training episodes")
        axes[1].set_ylabel("success rate, all training episodes so far")
        for ax in axes:
            ax.set_xlabel("training episode")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
        # The legend goes below the panels: inside, it covered the curves.
        handles, legend_labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, legend_labels, loc="lower center", ncol=2, fontsize="small")
        reduced = "" if budget == PAPER_EPISODES.get(task) else ", reduced budget"
        fig.suptitle(
            f"{env}: training success (paper Fig. {number}), mean ± std over seeds{reduced}"
        )
        rows = (len(legend_labels) + 1) // 2
        fig.tight_layout(rect=(0, 0.05 + 0.05 * rows, 1, 1))
        figures_dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".tmp.png")
        fig.savefig(tmp, format="png")
        tmp.replace(path)
        out.append(path)
    return out


def plot_relay_trajectories(
    runs: Sequence[Run], figures_dir: Path, episodes: int = 4
) -> Path | None:
    """Paper Fig. 7: flights of a trained relay HER-MPDQN policy (the best finished seed)."""
    done = [
        r
        for r in runs
        if r.label == "hermpdqn"
        and r.env == "relay"
        and r.status == "done"
        and r.policy_path.is_file()
    ]
    if not done:
        return None
    # Prefer the paper's budget, then the best final evaluation.
    best = max(done, key=lambda r: (r.paper_budget, r.eval["success_rate"], -r.seed))  # type: ignore[index]
    from hermpdqn.evaluate import EvaluateArgs, evaluate_checkpoint

    path = figures_dir / "fig7_relay_trajectories.png"
    figures_dir.mkdir(parents=True, exist_ok=True)
    evaluate_checkpoint(
        EvaluateArgs(
            checkpoint=str(best.policy_path),
            episodes=episodes,
            plot=True,
            plot_file=str(path),
            plot_episodes=episodes,
        )
    )
    return path


@contextlib.contextmanager
def _results_file(path: Path) -> Iterator[None]:
    """Point benchmarks._results at ``path`` for the duration (tests write to a temp dir)."""
    saved = _results.RESULTS
    _results.RESULTS = path
    try:
        yield
    finally:
        _results.RESULTS = saved


def aggregate(runs_dir: Path, out_dir: Path, *, trajectories: bool = True) -> dict[str, Any]:
    """Do everything of this module's docstring; return what was written."""
    runs = load_all_runs(runs_dir, out_dir / "results", out_dir / "checkpoints")
    results = write_run_results(runs, out_dir / "results")
    checkpoints = copy_checkpoints(runs, out_dir / "checkpoints")
    figures = plot_curves(runs, out_dir / "figures")
    if trajectories:
        fig7 = plot_relay_trajectories(runs, out_dir / "figures")
        if fig7 is not None:
            figures.append(fig7)
    body = results_markdown(runs, figures, out_dir)
    with _results_file(out_dir / "RESULTS.md"):
        _results.update_section(SECTION, "Reproduction: paper Tables 1-2 and Figures 5-7", body)
    return {
        "runs": runs,
        "results": results,
        "checkpoints": checkpoints,
        "figures": figures,
        "results_md": out_dir / "RESULTS.md",
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs-dir", type=Path, default=ROOT / "benchmarks" / "runs")
    p.add_argument(
        "--out-dir",
        type=Path,
        default=ROOT / "benchmarks",
        help="results/, figures/, checkpoints/ and RESULTS.md go here (default: benchmarks/)",
    )
    p.add_argument("--no-trajectories", action="store_true", help="skip Figure 7")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    out = aggregate(args.runs_dir, args.out_dir, trajectories=not args.no_trajectories)
    runs = out["runs"]
    archived = sum(r.archived for r in runs)
    print(
        f"{len(runs) - archived} run(s) read from {args.runs_dir}, {archived} finished run(s) "
        f"read back from {args.out_dir / 'results'}: "
        f"{sum(r.status == 'done' for r in runs)} done, "
        f"{sum(r.status == 'incomplete' for r in runs)} incomplete, "
        f"{sum(r.status == 'failed' for r in runs)} failed"
    )
    print(
        f"wrote {len(out['results'])} result file(s), {len(out['checkpoints'])} checkpoint(s), "
        f"{len(out['figures'])} figure(s), section '{SECTION}' of {out['results_md']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
