"""Resident memory of whole runs: the import floor, training at a full buffer, long evaluations.

- **floor:** a process that only imports torch, torchrl, tensordict and the trainer;
- **training:** run directories of finished runs (a sweep folder, say): every metrics record
  carries the process's resident memory (``perf/rss_mib``) and the replay size, and run.json the
  process's peak and its memory when the run started. From those: the peak, the memory at the
  first record with a full buffer and at the last, so growth once the buffer is full shows, and
  the estimate of hermpdqn.app.resources for what the data takes (buffer, staging ring, batches);
- **evaluation:** ``python -m hermpdqn.evaluate`` of a policy over many episodes, its resident
  memory sampled over time (``/proc/<pid>/status``).

Run: ``python benchmarks/memory.py --runs SWEEP_DIR [--policy policy.pt --episodes 100000]``;
writes the ``memory`` section of RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks._results import update_section  # noqa: E402

MiB = 2**20


def _status_kib(pid: int | str, field: str) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def import_floor() -> float:
    """Peak resident MiB of a process that imports what a run imports, and nothing more."""
    code = (
        "import torch, torchrl, tensordict, hermpdqn.app.trainer; "
        "print(open('/proc/self/status').read())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    ).stdout
    (line,) = [ln for ln in out.splitlines() if ln.startswith("VmHWM:")]
    return int(line.split()[1]) / 1024


def training_memory(run_dir: Path) -> dict[str, Any]:
    """The memory record of one finished run directory."""
    run = json.loads((run_dir / "run.json").read_text())
    recs = [json.loads(ln) for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]
    recs = [r for r in recs if "perf/rss_mib" in r]
    cfg = _run_config(run_dir)
    capacity = int(cfg["replay"]["capacity"])
    full = [r for r in recs if r.get("counters/replay_size", 0) >= capacity]
    out: dict[str, Any] = {
        "run": run_dir.name,
        "episodes": run["episodes"],
        "peak_mib": run.get("peak_rss_mib"),
        "at_start_mib": run.get("rss_at_start_mib"),
        "max_record_mib": max(r["perf/rss_mib"] for r in recs) if recs else None,
        "full_from_episode": full[0]["episode"] if full else None,
        "at_full_mib": full[0]["perf/rss_mib"] if full else None,
        "last_mib": recs[-1]["perf/rss_mib"] if recs else None,
        "estimate": _estimate(cfg),
    }
    if full:
        out["growth_after_full_mib"] = out["last_mib"] - out["at_full_mib"]
        # Growth over the second half of the full-buffer records (past any one-off compile).
        half = full[len(full) // 2 :]
        out["growth_late_mib"] = half[-1]["perf/rss_mib"] - half[0]["perf/rss_mib"]
    return out


def _run_config(run_dir: Path) -> dict[str, Any]:
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    container = OmegaConf.to_container(cfg, resolve=False)
    assert isinstance(container, dict)
    return container


def _estimate(cfg: dict[str, Any]) -> dict[str, float]:
    from omegaconf import OmegaConf

    from hermpdqn.app.config import TrainConfig
    from hermpdqn.app.resources import estimate_needs

    schema = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TrainConfig), cfg))
    assert isinstance(schema, TrainConfig)
    needs = estimate_needs(schema)
    return {
        "replay_mib": needs.replay_bytes / MiB,
        "staging_and_batches_mib": (needs.staging_bytes + needs.collector_bytes) / MiB,
        "eval_rollouts_mib": needs.eval_bytes / MiB,
    }


def evaluation_memory(
    policy: Path, episodes: int, num_envs: int, interval_s: float = 0.5
) -> dict[str, Any]:
    """``python -m hermpdqn.evaluate`` over ``episodes`` episodes (``num_envs`` side by side),
    sampled every ``interval_s``."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable, "-m", "hermpdqn.evaluate", f"checkpoint={policy}",
            f"episodes={episodes}", f"num_envs={num_envs}", f"output={Path(tmp) / 'eval.json'}",
            f"hydra.run.dir={tmp}",
        ]  # fmt: skip
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        samples: list[tuple[float, float]] = []
        peak = 0
        while proc.poll() is None:
            rss, hwm = _status_kib(proc.pid, "VmRSS"), _status_kib(proc.pid, "VmHWM")
            if rss is not None:
                samples.append((time.perf_counter() - t0, rss / 1024))
            peak = max(peak, hwm or 0)
            time.sleep(interval_s)
        err = proc.stderr.read().decode() if proc.stderr else ""
        if proc.returncode != 0:
            raise RuntimeError(f"the evaluation failed: {err[-1500:]}")
        result = json.loads((Path(tmp) / "eval.json").read_text())
    wall = time.perf_counter() - t0

    def at(fraction: float) -> float:
        return next((m for t, m in samples if t >= fraction * wall), samples[-1][1])

    return {
        "episodes": episodes,
        "num_envs": num_envs,
        "success_rate": result["success_rate"],
        "wall_s": wall,
        "peak_mib": peak / 1024,
        "at_tenth_mib": at(0.1),
        "at_half_mib": at(0.5),
        "last_mib": samples[-1][1],
        "max_sampled_mib": max(m for _, m in samples),
    }


def section_body(report: dict[str, Any]) -> str:
    lines = [
        f"Import floor (torch, torchrl, tensordict and the trainer, nothing run): "
        f"**{report['floor_mib']:.0f} MiB** peak resident.",
        "",
    ]
    if report["training"]:
        lines += [
            "Training runs (every metrics record carries the process's resident memory; run.json "
            "its peak). In a sweep, a worker process runs several jobs one after another: "
            "'at start' is what the worker held when the run began.",
            "",
            "| run | peak (MiB) | at start | buffer full from episode | at full | last | growth "
            "once full | growth, 2nd half of full | estimate: buffer + staging + eval (MiB) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in report["training"]:
            est = r["estimate"]
            total = sum(est.values())
            lines.append(
                f"| {r['run']} | {r['peak_mib']:.0f} | {r['at_start_mib']:.0f} "
                f"| {r['full_from_episode']} | {r['at_full_mib']:.0f} | {r['last_mib']:.0f} "
                f"| {r.get('growth_after_full_mib', float('nan')):+.0f} "
                f"| {r.get('growth_late_mib', float('nan')):+.0f} "
                f"| {est['replay_mib']:.0f} + {est['staging_and_batches_mib']:.0f} + "
                f"{est['eval_rollouts_mib']:.0f} = {total:.0f} |"
            )
        # A worker's first job starts from the import floor; a later one from what the worker
        # kept of the jobs before it.
        first_jobs = [
            r for r in report["training"] if r["at_start_mib"] <= 1.1 * report["floor_mib"]
        ]
        if first_jobs:
            worst = max(r["peak_mib"] for r in first_jobs)
            lines += [
                "",
                f"Largest peak of a run in a fresh process: **{worst:.0f} MiB**; above the "
                f"import floor: {worst - report['floor_mib']:.0f} MiB, of which the estimate "
                "puts the data (buffer, staging ring, batches, evaluation rollouts) in the "
                "last column; the rest is the networks, optimisers, the compiled update's "
                "graphs and allocator caches.",
            ]
    if report.get("evaluation"):
        e = report["evaluation"]
        lines += [
            "",
            f"Evaluation of `{report['policy']}` over {e['episodes']} episodes, "
            f"{e['num_envs']} side by side ({e['wall_s']:.0f} s, success rate "
            f"{e['success_rate']:.3f}): peak **{e['peak_mib']:.0f} MiB**; resident "
            f"{e['at_tenth_mib']:.0f} MiB at a tenth of the time, {e['at_half_mib']:.0f} MiB at "
            f"half and {e['last_mib']:.0f} MiB at the end.",
        ]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=Path, nargs="*", default=[], help="run or sweep folders")
    p.add_argument("--policy", type=Path, help="a policy.pt to evaluate")
    p.add_argument("--episodes", type=int, default=100_000)
    p.add_argument("--num-envs", type=int, default=1000, help="evaluation episodes side by side")
    args = p.parse_args(argv)
    run_dirs = []
    for path in args.runs:
        run_dirs += [path] if (path / "run.json").is_file() else sorted(path.glob("*/run.json"))
    run_dirs = [d.parent if d.name == "run.json" else d for d in run_dirs]
    report: dict[str, Any] = {
        "floor_mib": import_floor(),
        "training": [training_memory(d) for d in run_dirs],
        "policy": str(args.policy) if args.policy else "",
    }
    if args.policy:
        report["evaluation"] = evaluation_memory(
            args.policy.resolve(), args.episodes, args.num_envs
        )
    body = section_body(report)
    update_section("memory", "Resident memory: floor, training at a full buffer, evaluation", body)
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
