"""``python -m hermpdqn.train``: the Hydra training application.

Examples::

    python -m hermpdqn.train                                   # HER-MPDQN, direct task, seed 0
    python -m hermpdqn.train env=relay algo=hermpdqn seed=0..6 -m   # seven seeds, 0 to 6
    python -m hermpdqn.train episodes=200 logger=none num_envs=8
    python -m hermpdqn.train resume=outputs/hermpdqn-direct/seed0-20261212-101500

``A..B`` (an inclusive integer range) is not Hydra grammar; :func:`expand_ranges` rewrites it
to Hydra's ``range(A, B + 1)`` before Hydra parses the command line.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import sys
import time
from pathlib import Path

if __name__ == "__main__":  # before the imports below, which take a moment
    from hermpdqn.app.signals import exit_on_signal_until_started

    exit_on_signal_until_started()

import hydra
from omegaconf import DictConfig

from hermpdqn.app.config import register_configs

_RANGE = re.compile(r"^(?P<key>[+~]?[\w./-]+)=(?P<lo>-?\d+)\.\.(?P<hi>-?\d+)$")


def expand_ranges(argv: list[str]) -> list[str]:
    """Rewrite every ``key=A..B`` override into Hydra's sweep ``key=range(A,B+1)`` (B inclusive).

    Also moves ``-m`` / ``--multirun`` in front of the overrides: Hydra's argument parser
    rejects overrides that follow it (``seed=0..6 -m episodes=10``).
    """
    flags = [a for a in argv if a in ("-m", "--multirun")]
    out = list(flags)
    for arg in (a for a in argv if a not in ("-m", "--multirun")):
        m = _RANGE.match(arg)
        if m is None:
            out.append(arg)
            continue
        lo, hi = int(m["lo"]), int(m["hi"])
        if hi < lo:
            raise SystemExit(f"error: empty range in {arg!r}: {lo}..{hi} needs {hi} >= {lo}")
        out.append(f"{m['key']}=range({lo},{hi + 1})")
    return out


register_configs()

# Exit status of the process: 128 + signal number after an interruption (the shell convention),
# 1 after an unreadable checkpoint; set by the task function, used by ``__main__``.
_exit_code = 0


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    """Train one run (one job of a multirun) and return its final evaluation success rate."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    global _exit_code
    hc = HydraConfig.get()
    multirun = hc.mode == RunMode.MULTIRUN
    if multirun and cfg.num_threads is None and "joblib" in str(hc.launcher.get("_target_", "")):
        # Parallel jobs share the cores: one torch thread each (two processes with torch's
        # default threads stall each other badly). A single run keeps torch's default.
        cfg.num_threads = 1
    t0 = time.perf_counter()
    status: dict[str, object] = {
        "started_at": time.time(),
        "algo": cfg.algo,
        "task": cfg.env.preset,
        "experiment": cfg.experiment.name,
        "seed": cfg.seed,
    }
    try:
        code, final = _train_or_stop(
            cfg,
            hc.runtime.output_dir,
            str(hc.sweep.dir) if multirun else None,
            list(hc.overrides.task),
        )
        status["draw"] = _last_draw
        status["status"] = {0: "completed", 1: "failed", 2: "failed"}.get(code, "interrupted")
        status["error"] = _last_error
    except Exception as err:
        if not multirun:
            raise
        # One failed job must not end the sweep: it is recorded, and the summary names it.
        logging.getLogger("hermpdqn.train").exception("job failed")
        code, final = 1, None
        status.update(status="failed", error=f"{type(err).__name__}: {err}".splitlines()[0])
    _exit_code = max(_exit_code, code)
    if final is not None:
        status.update(success_rate=final["success_rate"], mean_reward=final["mean_reward"])
    status.update(exit_code=code, wall_s=round(time.perf_counter() - t0, 3), ended_at=time.time())
    if multirun:
        from hermpdqn.app.sweep import write_job_status

        write_job_status(hc.runtime.output_dir, status)
        if code >= 128:
            # A signal stops the sweep, not only this job: the launcher would go on to the next.
            raise _SweepStopped(code, str(hc.sweep.dir))
    return float("nan") if final is None else float(final["success_rate"])


class _SweepStopped(BaseException):
    """A job of a multirun was interrupted by a signal: the whole sweep stops (exit 128 + signal).

    A BaseException, so that Hydra's launcher and error reporting (which catch ``Exception``)
    let it through to ``__main__``."""

    def __init__(self, code: int, sweep_dir: str) -> None:
        super().__init__(code, sweep_dir)
        self.code, self.sweep_dir = code, sweep_dir


_last_error: str | None = None
_last_draw: str | None = None
"""The draw tag of the last run of this process (its ``job.json`` in a sweep)."""


class _Interrupted(BaseException):
    """SIGINT / SIGTERM outside the training loop (start-up, printing): stop with one line."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_interrupted(signum: int, frame: object) -> None:
    raise _Interrupted(signum)


def install_signal_handlers() -> None:
    """SIGINT and SIGTERM raise :class:`_Interrupted` until the training loop installs its own
    handlers (which checkpoint and stop), so start-up is interruptible with exit 128 + signal
    and no traceback."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _raise_interrupted)


def _train_or_stop(
    cfg: DictConfig, run_dir: str, sweep_dir: str | None, overrides: list[str]
) -> tuple[int, dict | None]:
    """:func:`_train`, with a signal outside the training loop ending it in one line."""
    global _last_error
    try:
        return _train(cfg, run_dir, sweep_dir, overrides)
    except (_Interrupted, KeyboardInterrupt) as stop:
        signum = stop.signum if isinstance(stop, _Interrupted) else int(signal.SIGINT)
        name = signal.Signals(signum).name
        resumable = (Path(run_dir) / "checkpoints" / "last.pt").is_file()
        print(
            f"interrupted by {name} outside the training loop; "
            + (
                f"resume with: python -m hermpdqn.train resume={run_dir}"
                if resumable
                else "nothing to resume"
            ),
            file=sys.stderr,
        )
        _last_error = f"interrupted by {name}"
        return 128 + signum, None


def _train(
    cfg: DictConfig, run_dir: str, sweep_dir: str | None, overrides: list[str]
) -> tuple[int, dict | None]:
    """Run the training app on ``cfg``; (exit code, final evaluation or None). Errors that the
    user can fix are one line on stderr."""
    from hermpdqn.app.config import ConfigError, validate

    global _last_error, _last_draw
    _last_error, _last_draw = None, None
    try:
        # Every range check of the schema before torch and torchrl load (they take seconds):
        # a bad value answers at once. run_training checks again once the checkpoint's config
        # is merged in on a resume.
        validate(cfg)
    except ConfigError as err:
        from hermpdqn.app.run_dir import remove_if_only_hydra_files

        _last_error = str(err)
        print(f"error: {err}", file=sys.stderr)
        if sweep_dir is None:  # a sweep's job folder keeps the job.json that names the failure
            remove_if_only_hydra_files(run_dir)
        return 2, None

    from hermpdqn.objectives.mkl_dispatch import configure_mkl_avx512

    # Before torch loads (the imports below): MKL binds its choice of kernels then.
    mkl_note = configure_mkl_avx512(cfg.mkl_avx512, device=cfg.device)
    if mkl_note is not None:
        logging.getLogger("hermpdqn.train").warning(mkl_note)

    from hermpdqn.app.signals import signals_deferred

    with signals_deferred():  # torch's import runs whole; a signal then ends the run as usual
        from hermpdqn.app.checkpoint import CheckpointError, RunWriteError
        from hermpdqn.app.evaluation import describe_evaluation
        from hermpdqn.app.metrics import WandbUnavailable
        from hermpdqn.app.run_dir import RunDirError
        from hermpdqn.app.trainer import run_training
        from hermpdqn.data.protocol import ReplayBufferError

    try:
        result = run_training(cfg, run_dir=run_dir, sweep_dir=sweep_dir, overrides=overrides)
        _last_draw = result.draw
    except (ConfigError, WandbUnavailable, ReplayBufferError) as err:
        _last_error = str(err)
        print(f"error: {err}", file=sys.stderr)
        return 2, None
    except (CheckpointError, RunDirError, RunWriteError) as err:
        _last_error = str(err)
        print(f"error: {err}", file=sys.stderr)
        return 1, None
    except OSError as err:  # a run file that cannot be written (a full disk, say)
        _last_error = f"cannot write {err.filename or run_dir!r}: {err.strerror or err}"
        print(f"error: {_last_error}", file=sys.stderr)
        return 1, None
    if result.interrupted:
        print(
            f"interrupted by {result.interrupted} after {result.episodes} episodes; checkpoint: "
            f"{result.checkpoint}\nresume with: python -m hermpdqn.train resume={result.run_dir} "
            "(plus the same overrides)",
            file=sys.stderr,
        )
        _last_error = f"interrupted by {result.interrupted}"
        return 128 + int(getattr(signal, result.interrupted)), None
    final = result.final_eval
    if final is not None:
        print(
            f"[{cfg.algo} {cfg.env.preset} seed {cfg.seed}] final greedy evaluation "
            f"({final['networks']} networks) over {final['episodes']} episodes: "
            + describe_evaluation(final)
        )
    print(f"run directory: {result.run_dir}")
    for plot in result.plots:
        print(f"plot: {plot}")
    if result.wandb_dir:
        print(
            f"W&B offline files: {result.wandb_dir} (upload with `wandb sync {result.wandb_dir}`)"
        )
    return 0, final


def _print_sweep_summary() -> None:
    from hermpdqn.app import sweep

    if sweep.last_summary is not None:
        print("\n" + sweep.summary_markdown(sweep.last_summary))
        print(f"summary: {Path(sweep.last_summary['sweep_dir']) / 'summary.md'}")
        if sweep.last_summary["failed"]:
            global _exit_code
            _exit_code = max(_exit_code, 1)


def output_dir_problem(argv: list[str]) -> str | None:
    """Why the run or sweep folder asked for on the command line (``hydra.run.dir=``,
    ``hydra.sweep.dir=``; else the current directory) cannot be created, or None. Checked before
    Hydra starts, which would otherwise fail with a traceback."""
    asked = [
        a.split("=", 1)[1] for a in argv if a.startswith(("hydra.run.dir=", "hydra.sweep.dir="))
    ]
    for raw in asked or ["."]:
        path = Path(raw).absolute()
        existing = next(p for p in (path, *path.parents) if p.exists())
        if not existing.is_dir():
            return f"cannot create the run directory {raw!r}: {existing} is a file, not a directory"
        if not os.access(existing, os.W_OK | os.X_OK):
            return f"cannot create the run directory {raw!r}: {existing} is not writable"
    return None


def swept_keys(argv: list[str]) -> list[str]:
    """The keys that the command-line overrides sweep (``a=1,2``, ``range(...)``, ...)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    overrides = [a for a in argv if not a.startswith("-")]
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception:  # Hydra reports a malformed override itself, with its own message
        return []
    return [o.key_or_group for o in parsed if o.is_sweep_override()]


if __name__ == "__main__":
    install_signal_handlers()
    sys.argv = [sys.argv[0], *expand_ranges(sys.argv[1:])]
    if (problem := output_dir_problem(sys.argv[1:])) is not None:
        print(f"error: {problem}", file=sys.stderr)
        sys.exit(2)
    from hermpdqn.app.config import SWEPT_KEYS_ENV

    os.environ[SWEPT_KEYS_ENV] = ",".join(swept_keys(sys.argv[1:]))
    try:
        main()
    except _Interrupted as stop:  # during composition, or while a sweep's workers train
        if "-m" in sys.argv or "--multirun" in sys.argv:
            print(
                f"sweep interrupted by {stop.args[0]}; the same command with "
                "hydra.sweep.dir=<its folder> resumes its runs",
                file=sys.stderr,
            )
        else:
            print(f"interrupted by {stop.args[0]} before training started", file=sys.stderr)
        sys.exit(128 + stop.signum)
    except _SweepStopped as stop:
        print(
            f"sweep stopped by {signal.Signals(stop.code - 128).name}; the same command with "
            f"hydra.sweep.dir={stop.sweep_dir} resumes its runs",
            file=sys.stderr,
        )
        sys.exit(stop.code)
    _print_sweep_summary()
    from hermpdqn.app.heap import freeze_before_exit

    freeze_before_exit()
    sys.exit(_exit_code)
