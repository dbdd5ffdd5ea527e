"""Reproduce every row of benchmarks/RESULTS.md by experiment name: a plan over Hydra multiruns.

The plan is the experiments' own metadata: every ``conf/experiment/<name>.yaml`` lists in
``experiment.plan`` the ``<algo>@<env preset>`` cells it is run on, each on the paper's seven
seeds (``experiment=paper``: Tables 1-2). For every cell this script runs one multirun of the
training app,

    python -m hermpdqn.train -m experiment=<name> algo=<algo> env=<env> seed=<s1,s2,...> draw=<draw>

on Hydra's launcher (``conf/hydra/launcher``: joblib, one job per core; ``--launcher`` picks
another, such as submitit's). Its runs go to ``<runs-dir>/<draw>/<name>-<algo>-<env>-seed<s>``,
so several draws of one configuration live side by side (``--draw``, default: the code's
commit, as the training app's ``draw=``). Resumable: a run whose ``eval.json`` exists is
skipped, and an interrupted run resumes exactly from its checkpoint (the training app does that
when re-run into its folder). Afterwards aggregate.py tables everything.

Examples::

    python benchmarks/reproduce.py --dry-run                         # the plan and its commands
    python benchmarks/reproduce.py --experiments paper --envs direct # Table 1 (28 runs)
    python benchmarks/reproduce.py --experiments nogsm gsm --seeds 0 1
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # `python benchmarks/reproduce.py` finds the benchmarks package

from benchmarks._results import (  # noqa: E402
    DEFAULT_RUNS,
    EXPERIMENTS,
    PAPER_SEEDS,
    experiment_metadata,
)


@dataclass(frozen=True)
class Cell:
    """One multirun of the plan: an experiment on one algorithm and env preset."""

    experiment: str
    algo: str
    env: str

    def run_name(self, seed: int) -> str:
        return f"{self.experiment}-{self.algo}-{self.env}-seed{seed}"

    def command(
        self, seeds: Sequence[int], sweep_dir: Path, draw: str, jobs: int | None,
        launcher: str | None, extra: Sequence[str] = (),
    ) -> list[str]:  # fmt: skip
        """The ``hermpdqn.train`` multirun of ``seeds``."""
        cmd = [sys.executable, "-m", "hermpdqn.train", "-m", f"experiment={self.experiment}"]
        cmd += [f"algo={self.algo}", f"env={self.env}", "seed=" + ",".join(map(str, seeds))]
        cmd += [f"draw={draw}", "logger=none", "progress=false", *extra]
        cmd += [f"hydra.sweep.dir={sweep_dir}"]
        cmd += [f"hydra.sweep.subdir={self.experiment}-{self.algo}-{self.env}-seed${{seed}}"]
        if launcher is not None:
            cmd.append(f"hydra/launcher={launcher}")
        if jobs is not None:
            cmd.append(f"hydra.launcher.n_jobs={jobs}")
        return cmd


def make_plan(
    *,
    experiments: Sequence[str] | None = None,
    algos: Sequence[str] | None = None,
    envs: Sequence[str] | None = None,
    conf_dir: Path = EXPERIMENTS,
) -> list[Cell]:
    """The cells of ``experiments`` (default: all), narrowed to ``algos`` x ``envs``.

    Raises:
        ValueError: on an unknown experiment, or a filter that leaves nothing to run.
    """
    meta = experiment_metadata(conf_dir)
    bad = [e for e in experiments or () if e not in meta]
    if bad:
        raise ValueError(f"unknown experiment {', '.join(bad)}; allowed: {', '.join(meta)}")
    first = [n for n in ("paper", "default") if n in meta]
    names = experiments or [*first, *(n for n in meta if n not in first)]
    cells = [Cell(name, *cell.split("@", 1)) for name in names for cell in meta[name]["plan"]]
    cells = [
        c for c in cells if (algos is None or c.algo in algos) and (envs is None or c.env in envs)
    ]
    if not cells:
        plan = ", ".join(f"{n}: {' '.join(m['plan'])}" for n, m in meta.items() if m["plan"])
        raise ValueError(
            f"nothing to run for experiments={experiments} algos={algos} envs={envs}; "
            f"the plan is {plan}"
        )
    return cells


def run_status(run_dir: Path) -> str:
    """``done`` (eval.json written), ``resume`` (a checkpoint to continue from) or ``new``."""
    if (run_dir / "eval.json").is_file():
        return "done"
    if (run_dir / "checkpoints" / "last.pt").is_file():
        return "resume"
    return "new"


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--experiments", nargs="+", help="conf/experiment names (default: all)")
    p.add_argument("--algos", nargs="+", help="narrow to these algorithms")
    p.add_argument("--envs", nargs="+", help="narrow to these env presets")
    p.add_argument("--seeds", nargs="+", type=int, default=list(PAPER_SEEDS))
    p.add_argument("--draw", help="draw tag of the runs (default: the code's commit)")
    p.add_argument("--jobs", type=int, help="parallel jobs (default: the launcher's, the cores)")
    p.add_argument("--launcher", help="hydra/launcher option (default: conf/config.yaml's)")
    p.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS, help="where the draws go")
    p.add_argument("--extra", nargs="+", default=[], help="extra Hydra overrides for every run")
    p.add_argument("--dry-run", action="store_true", help="print the plan's commands, run nothing")
    p.add_argument("--no-aggregate", action="store_true", help="do not run aggregate.py afterwards")
    args = p.parse_args(argv)
    if args.jobs is not None and args.jobs <= 0:
        p.error(f"--jobs must be a positive integer, got {args.jobs}")
    if args.draw is not None and not all(c.isalnum() or c in "-_." for c in args.draw):
        p.error(f"--draw must be letters, digits, '-', '_' or '.', got {args.draw!r}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        plan = make_plan(experiments=args.experiments, algos=args.algos, envs=args.envs)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    from hermpdqn.app.factory import code_commit

    draw = args.draw or code_commit()
    sweep_dir = args.runs_dir.resolve() / draw
    todo = []
    for cell in plan:
        status = {s: run_status(sweep_dir / cell.run_name(s)) for s in args.seeds}
        seeds = [s for s, st in status.items() if st != "done"]
        cmd = cell.command(seeds, sweep_dir, draw, args.jobs, args.launcher, args.extra)
        print(f"# {cell.experiment} {cell.algo}@{cell.env}: " + ", ".join(
            f"seed {s} {st}" for s, st in status.items()))  # fmt: skip
        if seeds:
            print(shlex.join(cmd))
            todo.append(cmd)
    print(
        f"{len(plan) * len(args.seeds)} runs planned in {len(plan)} multiruns, {len(todo)} to run"
    )
    if args.dry_run:
        return 0
    env = {**os.environ, "WANDB_MODE": "disabled"}
    failed = 0
    for cmd in todo:
        try:
            code = subprocess.run(cmd, cwd=ROOT, env=env).returncode
        except KeyboardInterrupt:  # the multirun's jobs checkpoint on the same Ctrl-C
            print("interrupted; run the same command again to resume", file=sys.stderr)
            return 130
        if code >= 128:
            print(f"stopped (exit code {code}); run the same command again to resume")
            return code
        failed += code != 0
    print(f"{len(todo)} multirun(s) done, {failed} with failed jobs; runs in {sweep_dir}")
    if not args.no_aggregate:
        aggregate = [sys.executable, str(ROOT / "benchmarks" / "aggregate.py")]
        subprocess.run([*aggregate, "--runs-dir", str(args.runs_dir)], cwd=ROOT, check=False)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
