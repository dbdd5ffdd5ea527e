"""Wall-clock of whole training runs, two side by side (the protocol of the authors' timings).

Issue 6's speed goals are for full runs on this machine with two seeds side by side: the
authors' code takes about 376 s for a 2000-episode HER-MPDQN direct run and 31-33 min for a
30 000-episode relay run. This script starts ``--jobs`` runs of ``python -m hermpdqn.train`` at
a time (one torch thread each, no W&B, no progress bar) in a scratch directory, once per
variant (``compiled``: the default ``optim.compile_update=null``, which compiles the update for
the paper's budgets; ``eager``: ``optim.compile_update=false``), and reports per run the process
wall-clock, the training loop's wall-clock split into gradient steps (sampling + update) and
the rest (collection, inference, relabelling writes, logging), and the final success rate.

Run: ``python benchmarks/run_speed.py [--env direct] [--seeds 0 1] [--variants compiled eager]
[--episodes N]``; writes its RESULTS.md section (``run_speed``). A full direct pair takes about
3-5 minutes per variant on the 2 idle cores.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks._results import update_section  # noqa: E402

VARIANTS = {
    "compiled": ("optim.compile_update=null",),
    "eager": ("optim.compile_update=false",),
}
"""Variant name -> extra overrides."""


def run_batch(
    env: str, algo: str, seeds: list[int], variant: str, args: argparse.Namespace, scratch: Path
) -> list[dict[str, float]]:
    """Start the runs of one variant, ``args.jobs`` at a time; return their measurements."""
    pending = list(seeds)
    running: list[tuple[int, subprocess.Popen[bytes], float, Path]] = []
    out: list[dict[str, float]] = []
    while pending or running:
        while pending and len(running) < args.jobs:
            seed = pending.pop(0)
            run_dir = scratch / f"{variant}-{env}-seed{seed}"
            cmd = [
                sys.executable,
                "-m",
                "hermpdqn.train",
                f"env={env}",
                f"algo={algo}",
                f"seed={seed}",
                f"num_envs={args.num_envs}",
                "num_threads=1",
                "logger=none",
                "progress=false",
                f"eval_episodes={args.eval_episodes}",
                *VARIANTS[variant],
                *([f"episodes={args.episodes}"] if args.episodes else []),
                f"hydra.run.dir={run_dir}",
            ]
            log = open(scratch / f"{run_dir.name}.log", "wb")  # noqa: SIM115 (closed with the run)
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
            running.append((seed, proc, time.perf_counter(), run_dir))
        time.sleep(0.5)
        for item in list(running):
            seed, proc, t0, run_dir = item
            if proc.poll() is None:
                continue
            running.remove(item)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise RuntimeError(f"{variant} seed {seed} exited {proc.returncode}; see {run_dir}")
            info = json.loads((run_dir / "run.json").read_text())
            result = json.loads((run_dir / "eval.json").read_text())
            out.append(
                {
                    "seed": seed,
                    "process_s": wall,
                    "train_s": info["wall_train_s"],
                    "update_s": info["wall_update_s"],
                    "updates": info["updates"],
                    "env_steps": info["env_steps"],
                    "success_rate": result["success_rate"],
                }
            )
    return sorted(out, key=lambda r: r["seed"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="direct", help="conf/env preset (default: direct)")
    parser.add_argument("--algo", default="hermpdqn")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side (default 2)")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=None, help="default: the paper's budget")
    parser.add_argument("--eval-episodes", type=int, default=1000)
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    args = parser.parse_args()

    rows = []
    with tempfile.TemporaryDirectory(prefix="hermpdqn-run-speed-") as tmp:
        for variant in args.variants:
            for r in run_batch(args.env, args.algo, args.seeds, variant, args, Path(tmp)):
                rows.append((variant, r))
                print(variant, {k: round(v, 3) for k, v in r.items()}, flush=True)

    lines = [
        f"`{args.algo}` on `{args.env}`, {args.episodes or 'the paper budget of'} episodes, "
        f"`num_envs={args.num_envs}`, {args.jobs} runs side by side on the 2 cores, one torch "
        "thread each. process = the whole `python -m hermpdqn.train` (start-up, training, final "
        f"{args.eval_episodes}-episode evaluation, plots); training loop = collection + gradient "
        "steps; gradient steps = replay sampling + relabelling + update (+ the one-off compile "
        "in `compiled`).",
        "",
        "| variant | seed | process (s) | training loop (s) | gradient steps (s) | ms / gradient step "
        "| rest of the loop (s) | updates | env steps | final success rate |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for variant, r in rows:
        lines.append(
            f"| {variant} | {r['seed']} | {r['process_s']:.0f} | {r['train_s']:.0f} | "
            f"{r['update_s']:.0f} | {r['update_s'] / max(r['updates'], 1) * 1e3:.2f} | "
            f"{r['train_s'] - r['update_s']:.0f} | {r['updates']:.0f} | {r['env_steps']:.0f} | "
            f"{r['success_rate']:.3f} |"
        )
    lines.append("")
    for variant in args.variants:
        walls = [r["process_s"] for v, r in rows if v == variant]
        if walls:
            lines.append(
                f"- {variant}: median process wall-clock {statistics.median(walls):.0f} s over "
                f"{len(walls)} run(s)."
            )
    lines.append(
        "- For scale (issue 6): the authors' code, run unchanged here two seeds side by side, "
        "takes about 376 s per 2000-episode direct run and 31-33 min per 30 000-episode relay "
        "run; the goals are < 95 s and < 10 min."
    )
    update_section("run_speed", "Whole training runs: wall-clock", "\n".join(lines))


if __name__ == "__main__":
    main()
