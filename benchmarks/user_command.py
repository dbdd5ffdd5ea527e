"""The user's own sweep, exactly as typed: ``python -m hermpdqn.train env=X algo=Y seed=0..6 -m``.

Runs that command (nothing added: the defaults, the parallel launcher, W&B offline) in a scratch
folder, times the whole sweep, and writes its RESULTS.md section (``user_command_<task>``) from
the sweep's own ``summary.json``: per seed the final greedy success rate and the wall-clock of
the run, the mean ± std and IQM with its 95 % bootstrap interval, the update path, matmul precision and
library the runs chose on this CPU, and the CPU's vector features.

``--sweep-dir DIR`` records a sweep of that command that already ran (its wall-clock is then the
span from the first job's start to the last job's end, without Hydra's start-up), in a process
with the runs' instruction-set caps (``ONEDNN_MAX_CPU_ISA`` ...), which the record names.

Run: ``python benchmarks/user_command.py --env relay [--algo hermpdqn] [--seeds 0..6]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks._results import (  # noqa: E402
    CHECKPOINTS,
    cpu_model,
    git_commit,
    record_policies,
    section_tag,
    update_section,
)
from hermpdqn.app.sweep import summarize_sweep  # noqa: E402
from hermpdqn.objectives.cpuinfo import isa_caps  # noqa: E402


def run_sweep(env: str, algo: str, seeds: str, scratch: Path) -> tuple[Path, float]:
    """Run the user's command in ``scratch``; the sweep folder and the process's wall-clock."""
    scratch.mkdir(parents=True, exist_ok=True)
    before = set((scratch / "multirun").glob("*"))
    cmd = [sys.executable, "-m", "hermpdqn.train", f"env={env}", f"algo={algo}", f"seed={seeds}"]
    # This checkout's package, not whichever one the interpreter has installed (a worktree); no
    # empty PYTHONPATH entry: Python would read it as the working directory.
    path = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    t0 = time.perf_counter()
    with (scratch / f"{env}-{algo}.log").open("w") as log:
        proc = subprocess.run([*cmd, "-m"], cwd=scratch, env={**os.environ, "PYTHONPATH": path},
                              stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
    wall = time.perf_counter() - t0
    (sweep,) = set((scratch / "multirun").glob("*")) - before
    if proc.returncode != 0:
        print(f"warning: the sweep exited {proc.returncode}; see {log.name}", file=sys.stderr)
    return sweep, wall


_COMMAND_KEYS = ("env", "algo", "seed")


def recorded_sweep(folder: str, environ: dict[str, str] | None = None) -> Path:
    """``type=`` of ``--sweep-dir``: the folder, unless one of its runs (``run.json``) had other
    instruction-set caps than this process (``environ``), whose CPU and caps the record names."""
    here, sweep = dict(isa_caps(environ)), Path(folder).resolve()
    for run in sorted(sweep.glob("*/run.json")):
        ran = json.loads(run.read_text()).get("isa_caps", here)  # absent: runs of older code
        if ran != here:
            raise argparse.ArgumentTypeError(f"{run.parent.name} ran with caps {ran}, this process "
                                             f"has {here}: record it with the runs' variables set")  # fmt: skip
    return sweep


def section_body(sweep: Path, command: str, wall: float | None, note: str) -> str:
    summary = summarize_sweep(sweep)
    jobs = {}
    for job_file in sorted(sweep.glob("*/job.json")):
        job = json.loads(job_file.read_text())
        run_file = job_file.parent / "run.json"
        job["run"] = json.loads(run_file.read_text()) if run_file.is_file() else {}
        # Jobs of code from before job.json kept their times: the job's config file is written
        # when it starts, job.json when it ends.
        job.setdefault("started_at", (job_file.parent / ".hydra" / "config.yaml").stat().st_mtime)
        job.setdefault("ended_at", job_file.stat().st_mtime)
        jobs[job["seed"]] = job
    span = max(j["ended_at"] for j in jobs.values()) - min(j["started_at"] for j in jobs.values())
    wall_text = (f"{span:.0f} s from the first job's start to the last job's end" if wall is None
                 else f"{wall:.0f} s for the whole command ({span:.0f} s of jobs)")  # fmt: skip
    runs = [j["run"] for j in jobs.values() if j["run"]]
    paths = sorted({f"{r['update_path']}, {r['matmul_precision']} products, float32 ones through {r.get('matmul_library', 'blas')}" + (", MKL's AVX-512 kernels" if r.get("mkl_avx512") else "") for r in runs})  # fmt: skip
    # The overrides the sweep was started with beyond the command (hydra.* included), so that
    # a sweep run with more than the user's command says so.
    import yaml

    record = sweep / "multirun.yaml"
    recorded = yaml.safe_load(record.read_text())["hydra"]["overrides"] if record.is_file() else {}
    added = [
        o
        for o in recorded.get("hydra", [])
        if not o.startswith(("hydra.sweep.dir=", "hydra.mode="))
    ]
    added += [o for o in recorded.get("task", []) if o.split("=", 1)[0] not in _COMMAND_KEYS]
    launcher = "one job at a time, one torch thread" if "hydra.launcher.n_jobs=1" in added else "the default launcher (one job per core, one torch thread each)"  # fmt: skip
    extra = f" plus `{' '.join(added)}`" if added else ", nothing else"
    lines = [
        f"`{command}`{extra}: {len(jobs)} jobs on {cpu_model()}, "
        f"{os.cpu_count()} cores, {launcher}. "
        f"Sweep wall-clock: **{wall_text}**. Update: {'; '.join(paths)}. {note}".rstrip(), "",
        "| seed | final greedy success (target networks) | online networks | run wall-clock (s) | compile (s) |",
        "|---|---|---|---|---|",
    ]  # fmt: skip
    ends: dict[str, list[float]] = {}
    by_stage: list[dict[str, float]] = []  # eval.json's failures by stage, per seed
    chosen = "target"  # the runs' eval.networks, from their eval.json
    for seed, j in sorted(jobs.items()):
        if j["status"] != "completed":
            lines.append(f"| {seed} | {j['status']}: {j.get('error')} | — | — | — |")
            continue
        ev = json.loads((sweep / f"{j['algo']}-{j['task']}-seed{seed}" / "eval.json").read_text())
        for key in ("failure_rate", "collision_rate", "timeout_rate", "mean_pairs_delivered"):
            if key in ev:
                ends.setdefault(key, []).append(ev[key])
        by_stage += [ev["failures_by_stage"]] if "failures_by_stage" in ev else []
        online, chosen = ev["by_networks"].get("online", {}).get("success_rate"), ev.get("networks", "target")  # fmt: skip
        compile_s = j["run"].get("wall_compile_s")
        lines.append(
            f"| {seed} | {j['success_rate']:.3f} | {'—' if online is None else f'{online:.3f}'} "
            f"| {j['wall_s']:.0f} | {'—' if compile_s is None else f'{compile_s:.1f}'} |"
        )
    lines[2] = lines[2].replace("(target networks)", f"({chosen} networks: eval.networks)")
    for g in summary["groups"]:
        if g["completed"]:
            lo, hi = g["success_iqm_ci95"]
            lines += [
                "",
                f"Over {g['completed']} seeds: **{g['success_mean']:.3f} ± {g['success_std']:.3f}** "
                f"(IQM {g['success_iqm']:.3f} [{lo:.3f}, {hi:.3f}]), lowest seed "
                f"{min(g['success_by_seed'].values()):.3f}, mean reward {g['mean_reward']:.2f}.",
            ]
    if ends:
        # How the other episodes ended, averaged over the seeds (eval.json of each run).
        def mean(key: str) -> float:
            return sum(ends[key]) / len(ends[key])

        parts = [f"terminal failures {mean('failure_rate'):.3f}"]
        if any(ends.get("collision_rate", [])):
            parts[0] += (
                f" (no-fly zones {mean('collision_rate'):.3f}, leaving the arena "
                f"{mean('failure_rate') - mean('collision_rate'):.3f})"
            )
        parts.append(f"time-outs {mean('timeout_rate'):.3f}")
        if "mean_pairs_delivered" in ends:
            parts.append(f"pairs delivered per episode {mean('mean_pairs_delivered'):.2f}")
        stages = sorted({k for d in by_stage for k in d}, key=int)
        if stages:  # the share of episodes failed in each stage (0: before the first catch)
            shares = {k: sum(d.get(k, 0.0) for d in by_stage) / len(by_stage) for k in stages}
            parts.append("failed by stage " + ", ".join(f"{k}: {x:.3f}" for k, x in shares.items()))
        lines += ["", "How the episodes ended, mean over the seeds: " + ", ".join(parts) + "."]
    return "\n".join(lines) + "\n"


def keep_policies(
    sweep: Path, section: str, dest: Path = CHECKPOINTS, commit: str | None = None
) -> list[Path]:
    """Copy the sweep's finished policies into ``dest`` as ``<experiment>-<algo>-<task>-seed<k>.pt``
    and list them in its manifest (the policies behind a README results cell); ``commit``: the
    code that trained them (default: the run's recorded ``code_commit``, else this checkout's)."""
    out, entries = [], []
    for job_file in sorted(sweep.glob("*/job.json")):
        job = json.loads(job_file.read_text())
        policy = job_file.parent / "policy.pt"
        if job.get("status") != "completed" or not policy.is_file():
            continue
        name = f"{job['experiment']}-{job['algo']}-{job['task']}-seed{job['seed']}.pt"
        run_file = job_file.parent / "run.json"
        run = json.loads(run_file.read_text()) if run_file.is_file() else {}
        trained = run.get("code_commit")
        dest.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(policy, dest / name)
        out.append(dest / name)
        entries.append({
            "file": name, "experiment": job["experiment"], "algo": job["algo"],
            "task": job["task"], "seed": job["seed"], "commit": commit or trained or git_commit(),
            "success_rate": job["success_rate"], "section": section,
        })  # fmt: skip
    if entries:
        record_policies(entries, dest)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    presets = sorted(f.stem for f in (ROOT / "conf" / "env").glob("*.yaml"))
    p.add_argument("--env", required=True, choices=presets, help="a conf/env preset")
    p.add_argument("--algo", default="hermpdqn", choices=["hermpdqn", "herpdqn", "mpdqn", "pdqn"])
    p.add_argument("--seeds", default="0..6", help="the seed range, as the user types it")
    p.add_argument("--sweep-dir", type=recorded_sweep, help="record a finished sweep of it")
    p.add_argument("--scratch", type=Path, default=ROOT / "benchmarks" / "runs" / "user_command")
    p.add_argument("--note", default="", help="a sentence on the machine's load during the sweep")
    p.add_argument("--section-tag", type=section_tag, help="the section name's suffix")
    p.add_argument("--keep-policies", action="store_true",
                   help="copy the runs' policies into benchmarks/checkpoints/ (the README's results)")  # fmt: skip
    args = p.parse_args(argv)
    command = f"python -m hermpdqn.train env={args.env} algo={args.algo} seed={args.seeds} -m"
    if args.sweep_dir is None:
        sweep, wall = run_sweep(args.env, args.algo, args.seeds, args.scratch.resolve())
    else:
        sweep, wall = args.sweep_dir, None
    body = section_body(sweep, command, wall, args.note)
    tag = args.section_tag  # in the title too, so that the section's anchor is unique
    name = f"user_command_{args.env}_{args.algo}" + (f"_{tag}" if tag else "")
    title = f"{args.env}, {args.algo}, seeds {args.seeds}" + (f" ({tag})" if tag else "")
    update_section(name, f"The user's command: {title}", body)
    if args.keep_policies:
        keep_policies(sweep, name)
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
