"""Reproduce the paper's Tables 1-2 and Figures 5-7: train every algorithm x task x seed, then aggregate.

Each run is one ``python -m hermpdqn.train`` subprocess (one torch thread, no W&B, no progress
bar) writing into its own run directory ``<runs-dir>/<label>-<env>-seed<seed>``; ``--jobs`` of
them run side by side. The sweep is resumable: a run whose ``eval.json`` exists is finished and
skipped, and re-running into the directory of an interrupted run resumes it exactly from its
``checkpoints/last.pt`` (the training app does that by itself). Ctrl-C (or SIGTERM) forwards
SIGTERM to the running children, which checkpoint and stop; run the same command again later.

The default plan (105 runs, the paper's protocol, §5):

- HER-MPDQN, HER-PDQN, MP-DQN, P-DQN on ``direct`` and ``relay`` (paper Tables 1-2);
- HER-MPDQN on ``direct_original`` and ``relay_original`` (the authors' code's dynamics);
- the relay ablation ``hermpdqn-nogsm`` (HER-MPDQN, goal switching off) and ``herpdqn-gsm``
  (HER-PDQN, goal switching on), which separate "single pass" from "no GSM";

each with the seeds 0, 1, 20, 40, 60, 80, 100. ``--envs``, ``--algos`` and ``--seeds`` narrow
it. ``--episodes N`` trains a reduced (or extended) budget instead of the paper's; such runs live
in separately named directories (``...-seed0-ep300``) and are labelled as such by aggregate.py.

Examples::

    python benchmarks/reproduce.py --dry-run                      # the plan and its commands
    python benchmarks/reproduce.py --envs direct                  # Table 1 (28 runs)
    python benchmarks/reproduce.py --envs relay --algos hermpdqn hermpdqn-nogsm --seeds 0 1
    python benchmarks/reproduce.py --envs direct --episodes 300   # a quick, reduced-budget look
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # `python benchmarks/reproduce.py` finds the benchmarks package
DEFAULT_RUNS = ROOT / "benchmarks" / "runs"

from benchmarks._results import cpu_model, git_commit, write_text_atomic  # noqa: E402 (after the sys.path line above)
from benchmarks.plan import (  # noqa: E402
    ALGO_VARIANTS,
    ENV_TASK,
    INTERRUPTED_EXITS,
    PAPER_ALGOS,
    PAPER_EPISODES,
    PAPER_SEEDS,
)

ABLATION = ("hermpdqn-nogsm", "herpdqn-gsm")


def default_grid() -> list[tuple[str, str]]:
    """The (label, env preset) pairs of the paper's protocol, in the order they are run."""
    grid = [(a, e) for e in ("direct", "relay") for a in PAPER_ALGOS]
    grid += [("hermpdqn", "direct_original"), ("hermpdqn", "relay_original")]
    grid += [(a, "relay") for a in ABLATION]
    grid += [("hermpdqn-eq14", e) for e in ("direct", "relay")]
    grid += [("hermpdqn-reach", "relay")]
    grid += [("hermpdqn-lrdecay", "direct")]
    grid += [("hermpdqn-avg", e) for e in ("direct", "relay")]
    grid += [(f"{a}-lrq1e-3", "direct") for a in PAPER_ALGOS]
    grid += [("hermpdqn-lrq3e-4", "relay")]
    grid += [("hermpdqn-compiled", "direct")]
    grid += [("hermpdqn-bf16", "relay")]
    grid += [("hermpdqn-spc4", "direct"), ("hermpdqn-bf16-spc4", "relay")]
    grid += [("hermpdqn-spc4-lrq1e-3", "direct")]
    grid += [(f"hermpdqn-spc4-lrq1e-3-{v}", "direct") for v in ("avg", "lrdecay")]
    grid += [("hermpdqn-bf16-spc4-lrdecay", "relay"), ("hermpdqn-bf16-spc4-u2", "relay")]
    grid += [
        ("hermpdqn-bf16-spc4-u2-lrdecay", "relay"),
        ("hermpdqn-bf16-spc4-lrdecay-avg", "relay"),
        ("hermpdqn-bf16-spc4-lrdecay-f001", "relay"),
    ]
    return grid


@dataclass(frozen=True)
class RunSpec:
    """One training run of the sweep."""

    label: str
    """Plan label (an algorithm preset, or an ablation name of ALGO_VARIANTS)."""
    env: str
    """conf/env preset."""
    seed: int
    episodes: int | None = None
    """Training episodes; None = the preset's (the paper's) budget."""
    num_envs: int | None = None
    """Training environments side by side; None = the config's default."""
    extra: tuple[str, ...] = ()
    """Extra Hydra overrides from the command line (--extra)."""

    @property
    def algo(self) -> str:
        return ALGO_VARIANTS[self.label][0]

    @property
    def budget(self) -> int:
        """Training episodes of this run."""
        return PAPER_EPISODES[ENV_TASK[self.env]] if self.episodes is None else self.episodes

    @property
    def paper_budget(self) -> bool:
        return self.budget == PAPER_EPISODES[ENV_TASK[self.env]]

    @property
    def name(self) -> str:
        """Run directory name: ``<label>-<env>-seed<seed>``, suffixed where off the paper's protocol."""
        name = f"{self.label}-{self.env}-seed{self.seed}"
        if not self.paper_budget:
            name += f"-ep{self.budget}"
        if self.num_envs is not None:
            name += f"-ne{self.num_envs}"
        return name

    def overrides(self, run_dir: Path) -> list[str]:
        """The ``hermpdqn.train`` command-line overrides of this run."""
        experiment = ALGO_VARIANTS[self.label][1]
        out = [f"env={self.env}", f"algo={self.algo}", f"experiment={experiment}"]
        out.append(f"seed={self.seed}")
        if self.episodes is not None:
            out.append(f"episodes={self.episodes}")
        if self.num_envs is not None:
            out.append(f"num_envs={self.num_envs}")
        out += ["num_threads=1", "logger=none", "progress=false", *self.extra]
        out.append(f"hydra.run.dir={run_dir}")
        return out

    def command(self, run_dir: Path) -> list[str]:
        return [sys.executable, "-m", "hermpdqn.train", *self.overrides(run_dir)]


def make_plan(
    *,
    envs: Sequence[str] | None = None,
    algos: Sequence[str] | None = None,
    seeds: Sequence[int] = PAPER_SEEDS,
    episodes: int | None = None,
    num_envs: int | None = None,
    extra: Sequence[str] = (),
) -> list[RunSpec]:
    """The default grid narrowed to ``envs`` x ``algos``, times ``seeds``.

    Raises:
        ValueError: on an unknown env or algo name, or a filter that leaves nothing to run.
    """
    for kind, given, allowed in (("env", envs, ENV_TASK), ("algo", algos, ALGO_VARIANTS)):
        bad = [x for x in given or () if x not in allowed]
        if bad:
            raise ValueError(f"unknown {kind} {', '.join(bad)}; allowed: {', '.join(allowed)}")
    if episodes is not None and episodes <= 0:
        raise ValueError(f"--episodes must be a positive integer, got {episodes}")
    if num_envs is not None and num_envs <= 0:
        raise ValueError(f"--num-envs must be a positive integer, got {num_envs}")
    grid = [
        (a, e)
        for a, e in default_grid()
        if (envs is None or e in envs) and (algos is None or a in algos)
    ]
    if not grid or not seeds:
        pairs = ", ".join(f"{a}@{e}" for a, e in default_grid())
        raise ValueError(f"nothing to run for envs={envs} algos={algos}; the grid is: {pairs}")
    return [
        RunSpec(a, e, int(s), episodes=episodes, num_envs=num_envs, extra=tuple(extra))
        for a, e in grid
        for s in seeds
    ]


def run_status(run_dir: Path) -> str:
    """``done`` (eval.json written), ``resume`` (a checkpoint to continue from) or ``new``."""
    if (run_dir / "eval.json").is_file():
        return "done"
    if (run_dir / "checkpoints" / "last.pt").is_file():
        return "resume"
    return "new"


@dataclass
class _Job:
    spec: RunSpec
    run_dir: Path
    proc: subprocess.Popen[bytes]
    log: object
    started: float = field(default_factory=time.monotonic)


def _record(run_dir: Path, spec: RunSpec, **fields: object) -> None:
    """Write ``reproduce.json``: the run's plan entry (aggregate.py groups runs by it) and its exits."""
    path = run_dir / "reproduce.json"
    record = json.loads(path.read_text()) if path.is_file() else {"exits": []}
    record.update(
        {
            **asdict(spec),
            "extra": list(spec.extra),
            "name": spec.name,
            "algo": spec.algo,
            "budget": spec.budget,
            "paper_budget": spec.paper_budget,
        }
    )
    if "exit" in fields:
        record["exits"].append(fields.pop("exit"))
    if "commit" in fields:  # the code each start of the run ran (a resumed run may mix them)
        record.setdefault("commits", []).append(fields.pop("commit"))
    if "cpu" in fields:  # and the CPU: its kernels decide the run's rounding, and its speed
        record.setdefault("cpus", []).append(fields.pop("cpu"))
    record.update(fields)
    write_text_atomic(path, json.dumps(record, indent=2) + "\n")


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    # One thread per run: parallel runs on few cores stall each other with torch's default.
    env.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "WANDB_MODE": "disabled"})
    return env


def _start(spec: RunSpec, run_dir: Path) -> _Job:
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = spec.command(run_dir)
    log = open(run_dir / "stdout.log", "ab")  # noqa: SIM115 (closed when the job ends)
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    log.write(f"\n=== {stamp} ({run_status(run_dir)}): {shlex.join(cmd)}\n".encode())
    log.flush()
    _record(run_dir, spec, command=shlex.join(cmd), commit=git_commit(), cpu=cpu_model())
    # A session of its own: a Ctrl-C in the terminal reaches only this script, which then
    # sends every child exactly one SIGTERM (they checkpoint on it) and waits for them.
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=_child_env(),
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    return _Job(spec, run_dir, proc, log)


def run_plan(plan: Sequence[RunSpec], runs_dir: Path, jobs: int) -> dict[str, int]:
    """Run the plan's unfinished runs, ``jobs`` at a time; return ``{run name: exit code}``.

    Finished runs (eval.json present) are skipped; a failing run is reported and does not stop
    the others. On KeyboardInterrupt / SIGTERM the running children get SIGTERM, are waited
    for (they write a checkpoint), and KeyboardInterrupt is re-raised.
    """
    todo = [s for s in plan if run_status(runs_dir / s.name) != "done"]
    skipped = len(plan) - len(todo)
    print(
        f"{len(plan)} runs planned: {skipped} finished (skipped), {len(todo)} to run, {jobs} at a time"
    )
    exits: dict[str, int] = {}
    running: list[_Job] = []

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    queue = list(todo)
    try:
        while queue or running:
            while queue and len(running) < jobs:
                spec = queue.pop(0)
                job = _start(spec, runs_dir / spec.name)
                running.append(job)
                print(f"[start] {spec.name} ({len(exits) + len(running)}/{len(todo)})", flush=True)
            time.sleep(0.2)
            for job in [j for j in running if j.proc.poll() is not None]:
                running.remove(job)
                code = job.proc.returncode
                job.log.close()  # type: ignore[attr-defined]
                exits[job.spec.name] = code
                wall = time.monotonic() - job.started
                _record(job.run_dir, job.spec, exit=code, last_process_wall_s=round(wall, 3))
                minutes = wall / 60
                # A child stopped by a signal from outside (a session ending, a kill of its
                # process group) checkpointed: it resumes, so it is not reported as failed.
                verdict = (
                    "ok"
                    if code == 0
                    else f"stopped (exit code {code}); re-run to resume"
                    if code in INTERRUPTED_EXITS
                    else f"FAILED (exit code {code})"
                )
                print(
                    f"[{verdict}] {job.spec.name} after {minutes:.1f} min; log: {job.run_dir / 'stdout.log'}",
                    flush=True,
                )
    except KeyboardInterrupt:
        print(
            f"interrupted: stopping {len(running)} running run(s) (they checkpoint) ...", flush=True
        )
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        for job in running:
            if job.proc.poll() is None:
                job.proc.send_signal(signal.SIGTERM)
        for job in running:
            code = job.proc.wait()
            job.log.close()  # type: ignore[attr-defined]
            _record(job.run_dir, job.spec, exit=code)
            print(f"[stopped] {job.spec.name} (exit code {code}); re-run to resume", flush=True)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    return exits


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--envs", nargs="+", choices=list(ENV_TASK), help="env presets (default: all)")
    p.add_argument(
        "--algos",
        nargs="+",
        choices=list(ALGO_VARIANTS),
        help="algorithms / ablations (default: all)",
    )
    p.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=list(PAPER_SEEDS),
        help="seeds (default: the paper's 7)",
    )
    p.add_argument("--episodes", type=int, help="reduced-budget override of the training episodes")
    p.add_argument(
        "--num-envs", type=int, help="training environments side by side (default: config's)"
    )
    p.add_argument(
        "--jobs", type=int, default=os.cpu_count() or 1, help="parallel runs (default: cores)"
    )
    p.add_argument("--extra", nargs="+", default=[], help="extra Hydra overrides for every run")
    p.add_argument(
        "--runs-dir", type=Path, default=DEFAULT_RUNS, help="where the run directories go"
    )
    p.add_argument(
        "--out-dir", type=Path, help="passed to aggregate.py (default: benchmarks/, RESULTS.md)"
    )
    p.add_argument("--dry-run", action="store_true", help="print the plan's commands, run nothing")
    p.add_argument("--no-aggregate", action="store_true", help="do not run aggregate.py afterwards")
    args = p.parse_args(argv)
    if args.jobs <= 0:
        p.error(f"--jobs must be a positive integer, got {args.jobs}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        plan = make_plan(
            envs=args.envs,
            algos=args.algos,
            seeds=args.seeds,
            episodes=args.episodes,
            num_envs=args.num_envs,
            extra=args.extra,
        )
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    runs_dir = args.runs_dir.resolve()
    if args.dry_run:
        for spec in plan:
            run_dir = runs_dir / spec.name
            print(f"# {spec.name} [{run_status(run_dir)}]\n{shlex.join(spec.command(run_dir))}")
        return 0
    try:
        exits = run_plan(plan, runs_dir, args.jobs)
    except KeyboardInterrupt:
        return 130
    stopped = {n: c for n, c in exits.items() if c in INTERRUPTED_EXITS}
    failed = {n: c for n, c in exits.items() if c != 0 and n not in stopped}
    print(
        f"{len(exits) - len(failed) - len(stopped)} run(s) finished, {len(stopped)} stopped "
        f"(re-run to resume), {len(failed)} failed"
    )
    for name, code in failed.items():
        print(f"  FAILED {name}: exit code {code}; see {runs_dir / name / 'stdout.log'}")
    agg_args = ["--runs-dir", str(runs_dir)]
    if args.out_dir is not None:
        agg_args += ["--out-dir", str(args.out_dir)]
    if args.no_aggregate:
        print(f"aggregate with: python benchmarks/aggregate.py {shlex.join(agg_args)}")
    else:
        from benchmarks import aggregate, reevaluate

        # Runs of code from before eval.networks are scored with both networks first (a no-op
        # for runs of today's code, which write both themselves).
        reevaluate.main(["--runs-dir", str(runs_dir)])
        aggregate.main(agg_args)
    return 1 if failed or stopped else 0


if __name__ == "__main__":
    sys.exit(main())
