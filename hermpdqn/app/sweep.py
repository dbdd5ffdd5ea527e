"""The summary of a multirun: per configuration, the final success rate over its seeds.

Each job of a sweep writes ``job.json`` into its run directory (:func:`write_job_status`: its
status, the error line of a failed job, its final success rate and wall-clock). When the sweep
ends, Hydra calls :meth:`SweepSummaryCallback.on_multirun_end` in the launching process, which
groups the jobs whose overrides differ only in ``seed`` and writes ``summary.json`` and
``summary.md`` into the sweep folder: per group the seeds, the success rate's mean ± std and IQM
with a 95 % bootstrap interval (:mod:`hermpdqn.stats`, the statistics of benchmarks/RESULTS.md
too), the mean reward and the wall-clock per run, and every job that failed with its error line.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hermpdqn.app.run_dir import write_json_atomic, write_text_atomic
from hermpdqn.stats import mean_std, score_summary

JOB_FILE = "job.json"
"""The file each job of a sweep writes into its run directory."""

last_summary: dict[str, Any] | None = None
"""The summary written by the last :meth:`SweepSummaryCallback.on_multirun_end` of this process
(the CLI prints it)."""


def write_job_status(run_dir: str | os.PathLike[str], status: dict[str, Any]) -> Path:
    """Write ``job.json`` (atomically) into ``run_dir``."""
    path = Path(run_dir) / JOB_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_json_atomic(path, status)


def _overrides(job_dir: Path) -> list[str]:
    """The job's command-line overrides, as Hydra stored them in ``.hydra/overrides.yaml``."""
    path = job_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return []
    from omegaconf import OmegaConf

    return [str(o) for o in OmegaConf.load(path)]


def group_key(job: dict[str, Any], overrides: Sequence[str]) -> str:
    """What a group's runs share: experiment, algorithm and task, their other overrides
    (without ``seed=`` and Hydra's own keys) and their draw tag."""
    named = ("seed=", "algo=", "env=", "experiment=", "draw=", "hydra.", "hydra/")
    kept = sorted(o for o in overrides if not o.startswith(named))
    head = f"{job.get('experiment')} {job.get('algo')} {job.get('task')}"
    draw = [f"draw={job['draw']}"] if job.get("draw") else []
    return " ".join([head, *kept, *draw])


def summarize_sweep(sweep_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Read every job's ``job.json`` under ``sweep_dir`` and summarise them per group."""
    sweep_dir = Path(sweep_dir)
    jobs = []
    for path in sorted(sweep_dir.glob(f"*/{JOB_FILE}")):
        job = json.loads(path.read_text())
        job["dir"] = path.parent.name
        job["group"] = group_key(job, _overrides(path.parent))
        jobs.append(job)
    groups: dict[str, list[dict[str, Any]]] = {}
    for job in jobs:
        groups.setdefault(job["group"], []).append(job)
    rows = []
    for key, members in groups.items():
        done = [
            j for j in members if j["status"] == "completed" and j.get("success_rate") is not None
        ]
        done.sort(key=lambda j: j["seed"])
        row: dict[str, Any] = {
            "group": key,
            "algo": members[0].get("algo"),
            "task": members[0].get("task"),
            "experiment": members[0].get("experiment"),
            "seeds": [j["seed"] for j in done],
            "jobs": len(members),
            "completed": len(done),
        }
        if done:
            stats = score_summary([float(j["success_rate"]) for j in done])
            row.update(
                draw=members[0].get("draw"),
                success_mean=stats["mean"],
                success_std=stats["std"],
                success_iqm=stats["iqm"],
                success_iqm_ci95=stats["iqm_ci95"],
                success_by_seed={str(j["seed"]): j["success_rate"] for j in done},
                mean_reward=mean_std([float(j["mean_reward"]) for j in done])[0],
                wall_s_mean=mean_std([float(j["wall_s"]) for j in done])[0],
                wall_s_range=[min(j["wall_s"] for j in done), max(j["wall_s"] for j in done)],
            )
        rows.append(row)
    failed = [
        {"dir": j["dir"], "status": j["status"], "error": j.get("error")}
        for j in jobs
        if j["status"] != "completed"
    ]
    return {"sweep_dir": str(sweep_dir), "jobs": len(jobs), "groups": rows, "failed": failed}


def summary_markdown(summary: dict[str, Any]) -> str:
    """The summary as a Markdown table (the same text goes to the terminal and summary.md)."""
    lines = [
        f"Sweep {summary['sweep_dir']}: {summary['jobs']} job(s), {len(summary['failed'])} not completed",
        "",
        "| group | seeds | success rate | IQM [95 % CI] | mean reward | wall-clock per run (s) |",
        "|---|---|---|---|---|---|",
    ]
    for r in summary["groups"]:
        if not r["completed"]:
            lines.append(f"| {r['group']} | none completed of {r['jobs']} | — | — | — | — |")
            continue
        lo, hi = r["success_iqm_ci95"]
        wlo, whi = r["wall_s_range"]
        lines.append(
            f"| {r['group']} | {r['completed']}/{r['jobs']}: {', '.join(map(str, r['seeds']))} "
            f"| {r['success_mean']:.3f} ± {r['success_std']:.3f} "
            f"| {r['success_iqm']:.3f} [{lo:.3f}, {hi:.3f}] | {r['mean_reward']:.2f} "
            f"| {r['wall_s_mean']:.0f} ({wlo:.0f}-{whi:.0f}) |"
        )
    for f in summary["failed"]:
        lines.append(f"\n{f['status'].upper()} {f['dir']}: {f['error'] or 'no error line'}")
    return "\n".join(lines) + "\n"


def write_summary(sweep_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Summarise ``sweep_dir`` and write its ``summary.json`` and ``summary.md``."""
    summary = summarize_sweep(sweep_dir)
    sweep_dir = Path(sweep_dir)
    write_json_atomic(sweep_dir / "summary.json", summary)
    write_text_atomic(sweep_dir / "summary.md", summary_markdown(summary))
    return summary


try:
    from hydra.experimental.callback import Callback as _HydraCallback
except ImportError:  # pragma: no cover - hydra is a dependency
    _HydraCallback = object  # type: ignore[assignment,misc]


class SweepSummaryCallback(_HydraCallback):  # type: ignore[misc]
    """Hydra callback (conf/config.yaml, ``hydra.callbacks.sweep_summary``): writes the sweep's
    summary when a multirun ends."""

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        global last_summary
        sweep_dir = Path(str(config.hydra.sweep.dir))
        if sweep_dir.is_dir():
            last_summary = write_summary(sweep_dir)
