"""Our default direct run beside the authors' code: whole process against whole process.

Given checkouts (work trees or bare git directories) of the authors' code (the public repository
No-human-is-limited/HER-MPDQN) and of gym-hybrid (thomashirtz/gym-hybrid), this script
1. ``--setup``: builds a separate virtual environment for the authors' code the way
   ``shared/reference/original-implementation.md`` describes (torch 2.13.0 CPU, numpy < 2,
   gym 0.17.1, click, gym-hybrid with the authors' ``env.py``) and applies its two shims: gym's
   Monitor no longer raises at the 101st step, and the script loads no absent checkpoint;
2. runs on the otherwise idle machine ``python -m hermpdqn.train`` on the defaults (seed 0, W&B
   off) with cold caches (inductor's, hermpdqn's), then ``--repeats`` rounds of it warm and of
   the authors' ``HER_MPDQN_simple_task.py --seed 0 --episodes 2000 --evaluation-episodes 1000``;
3. writes each process's wall-clock, final greedy success rate and the authors' time over ours
   into the RESULTS.md section of the CPU's vector features (``against_original_avx2``, ...).

Run: ``python benchmarks/against_original.py --original DIR --gym-hybrid DIR --setup``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks._results import cpu_model, update_section, vector_tag  # noqa: E402

SCRIPT = "HER_MPDQN_simple_task.py"
ORIGINAL_PACKAGES = ("torch==2.13.0", "numpy==1.26.4", "gym==0.17.1", "click")


def _materialise(source: Path, dest: Path) -> Path:
    """Copy a work tree, or export a bare git directory's HEAD, to ``dest``."""
    if dest.exists():
        shutil.rmtree(dest)
    if (source / "HEAD").is_file() and (source / "objects").is_dir():  # a bare git directory
        dest.mkdir(parents=True)
        cmd = ["git", f"--git-dir={source}", "archive", "HEAD"]
        archive = subprocess.run(cmd, check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    else:
        shutil.copytree(source, dest, ignore=shutil.ignore_patterns(".git"))
    return dest


def setup(original: Path, gym_hybrid: Path, work: Path) -> Path:
    """The authors' code with its shims under ``work``, and its venv's python."""
    code = _materialise(original, work / "original")
    # Shim 2: the script loads a 2000-episode checkpoint that the repository does not hold.
    script, load = code / SCRIPT, r"^(\s*)(agent\.load_models\()"
    script.write_text(re.sub(load, r"\1pass  # \2", script.read_text(), count=1, flags=re.M))
    hybrid = _materialise(gym_hybrid, work / "gym-hybrid")
    # gym-hybrid registers the Moving/Sliding envs of the authors' env.py.
    shutil.copy(code / "src/gym-simple-task/env.py", hybrid / "gym_hybrid/environments.py")
    venv = work / "venv-original"
    python = venv / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(python), "-m", "pip", "install", "-q"]
    subprocess.run([*pip, *ORIGINAL_PACKAGES], check=True)
    subprocess.run([*pip, "--no-deps", str(hybrid)], check=True)
    # Shim 1: the script runs 100 steps and the env reports done at the 101st, so gym's Monitor
    # would raise on the first time-out; it records the episode instead.
    recorder = next(venv.glob("lib/python*/site-packages")) / "gym/wrappers/monitoring"
    recorder, not_done = recorder / "stats_recorder.py", r"^(\s*)\S.*Tried to reset.*not done.*$"
    text = re.sub(not_done, r"\1self.save_complete()", recorder.read_text(), flags=re.M)
    recorder.write_text(text)
    return python


def _timed(cmd: Sequence[str], cwd: Path, env: dict[str, str], log: Path) -> tuple[float, str]:
    t0 = time.perf_counter()
    with log.open("w") as out:
        proc = subprocess.run(cmd, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        raise SystemExit(f"error: {' '.join(cmd)} exited {proc.returncode}; see {log}")
    return time.perf_counter() - t0, log.read_text()


def run_ours(work: Path, seed: int, cache: Path, label: str) -> dict[str, object]:
    run_dir = work / f"ours-{label}"
    shutil.rmtree(run_dir, ignore_errors=True)
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(cache / "inductor"), "WANDB_MODE": "disabled", "XDG_CACHE_HOME": str(cache / "xdg")}  # fmt: skip
    cmd = [sys.executable, "-m", "hermpdqn.train", f"seed={seed}", "logger=none",
           "progress=false", f"hydra.run.dir={run_dir}"]  # fmt: skip
    wall, _ = _timed(cmd, ROOT, env, work / f"ours-{label}.log")
    ev = json.loads((run_dir / "eval.json").read_text())
    run = json.loads((run_dir / "run.json").read_text())
    return {"process": f"ours, defaults, {label} caches", "wall_s": wall,
            "train_s": run["wall_train_s"], "compile_s": run["wall_compile_s"],
            "success_rate": ev["success_rate"]}  # fmt: skip


def run_original(python: Path, work: Path, seed: int, episodes: int) -> dict[str, object]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [str(python), SCRIPT, "--seed", str(seed), "--episodes", str(episodes),
           "--evaluation-episodes", "1000"]  # fmt: skip
    wall, out = _timed(cmd, work / "original", env, work / "original.log")
    tail = out.split("Evaluating agent over", 1)[-1].splitlines()
    success = float(tail[1]) if len(tail) > 1 else float("nan")
    train = re.search(r"Training time: ([\d.]+) seconds", out)
    return {"process": "the authors' code (1 thread)", "wall_s": wall,
            "train_s": float(train.group(1)) if train else None, "compile_s": None,
            "success_rate": success}  # fmt: skip


def _median(runs: Sequence[dict[str, object]], ratios: Sequence[float]) -> dict[str, object]:
    """One row of a process's rounds: medians, the whole-process range, the rounds' ratio."""
    walls = [r["wall_s"] for r in runs]
    med = {k: statistics.median(r[k] for r in runs) if runs[0][k] is not None else None
           for k in ("wall_s", "train_s", "compile_s")}  # fmt: skip
    spread = f" ({min(walls):.1f}–{max(walls):.1f})" if len(walls) > 1 else ""
    return {**runs[0], **med, "spread": spread, "ratio": statistics.median(ratios)}


def _table(rows: list[dict[str, object]]) -> str:
    theirs = next(r for r in rows if r["process"].startswith("the authors"))
    lines = [
        "| process | whole process (s) | training loop (s) | compile (s) | final greedy success | authors' time / this |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        compile_s, train_s = ("—" if r[k] is None else f"{r[k]:.1f}"
                              for k in ("compile_s", "train_s"))  # fmt: skip
        ratio = r.get("ratio") or theirs["wall_s"] / r["wall_s"]
        lines.append(
            f"| {r['process']} | {r['wall_s']:.1f}{r.get('spread', '')} | {train_s} | {compile_s} "
            f"| {r['success_rate']:.3f} | {ratio:.2f}x |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--original", type=Path, required=True, help="HER-MPDQN checkout or git dir")
    p.add_argument("--gym-hybrid", type=Path, required=True, help="gym-hybrid checkout or git dir")
    p.add_argument("--work", type=Path, default=ROOT / "benchmarks" / "runs" / "against_original")
    p.add_argument("--setup", action="store_true", help="build the authors' venv and shims first")
    p.add_argument("--setup-only", action="store_true", help="build them, run nothing")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=2000, help="the authors' training episodes")
    p.add_argument("--repeats", type=int, default=1, help="rounds of (ours warm, theirs); medians")
    p.add_argument("--note", default="", help="a sentence on the machine's load during the runs")
    p.add_argument("--no-write", action="store_true", help="print, do not write RESULTS.md")
    args = p.parse_args(argv)
    (work := args.work.resolve()).mkdir(parents=True, exist_ok=True)
    python = work / "venv-original" / "bin" / "python"
    if args.setup or not python.exists():
        python = setup(args.original.resolve(), args.gym_hybrid.resolve(), work)
    if args.setup_only:
        return 0
    ours, theirs = [], []
    with tempfile.TemporaryDirectory(prefix="inductor-") as cache:
        rows = [run_ours(work, args.seed, Path(cache), "cold")]
        for _ in range(args.repeats):  # alternated: a drift in the machine's speed hits both
            ours.append(run_ours(work, args.seed, Path(cache), "warm"))
            theirs.append(run_original(python, work, args.seed, args.episodes))
            print(ours[-1], theirs[-1], flush=True)
    ratios = [t["wall_s"] / o["wall_s"] for o, t in zip(ours, theirs, strict=True)]
    rows += [_median(ours, ratios), _median(theirs, [1.0] * len(theirs))]
    body = (
        f"Seed {args.seed}, the direct task, on {cpu_model()}: ours is `python -m hermpdqn.train "
        f"seed={args.seed} logger=none` (the defaults, torch's default threads), once with "
        "empty inductor and hermpdqn caches, then with them warm in rounds alternating with the authors' "
        f"`{SCRIPT} --seed {args.seed} --episodes {args.episodes} --evaluation-episodes 1000` "
        f"(the shims of `against_original.py`, one thread): {args.repeats} round(s), medians, "
        "whole-process range in brackets, ratio = median of the rounds' ratios. Success rates: "
        f"1000 episodes of each code's own evaluation. {args.note}\n\n" + _table(rows) + "\n"
    )
    if args.no_write:
        print(body)
    else:
        tag = vector_tag()  # a section per kind of CPU: the ratio depends on its kernels
        update_section(f"against_original_{tag}", f"Against the authors' code ({tag})", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
