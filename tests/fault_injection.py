"""The fault-injection harness. Every case runs ``python -m hermpdqn.train`` on a tiny budget (the paper protocol, four UAVs,
checkpoints every two episodes, a periodic and a final evaluation, plots) and compares with one
straight run of the same command:

- **kills:** SIGKILL at a random time, a third of them held inside a checkpoint write (the
  temporary file written, not yet renamed); the run directory must still load, and re-running the
  command must resume and end with the straight run's ``metrics.jsonl`` and ``eval.json``;
- **signals:** SIGINT and SIGTERM while the run is held in each phase (start-up, collection,
  updates, periodic evaluation, checkpoint write, export, final evaluation, plotting): exit
  128 + signal within seconds, one line and no traceback, and re-running finishes the run with
  the straight run's records;
- **bad input:** every bad value of the schema table (``tests/test_schema_fields.py``) and bad
  files and folders: exit code non-zero, one ``error:`` line, no traceback, no run records.

tests/test_faults.py runs a few cases of each kind; ``benchmarks/faults.py`` runs the whole
campaign and writes its RESULTS.md section. A phase is held by this module's child mode
(``python tests/fault_injection.py child PHASE HOLD_S args...``): it wraps the phase's function
so that its first call prints ``FAULT-PHASE <phase>`` and sleeps ``HOLD_S`` seconds, then runs
``hermpdqn.train`` as ``__main__``.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import json
import os
import runpy
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SHAPE = [
    "experiment=paper", "num_envs=4", "logger=none", "episodes=8", "eval_episodes=20",
    "eval.interval_episodes=4", "eval.episodes=10", "eval.num_envs=10",
    "checkpoint.interval_episodes=2", "optim.updates_per_episode=2", "optim.learning_starts=32",
    "optim.batch_size=32", "replay.capacity=1000", "progress=false",
]  # fmt: skip
"""The run every case shares: each phase happens, and checkpoints come often."""

PHASES: dict[str, list[str]] = {
    "start-up": ["hermpdqn.app.trainer:Trainer.__init__"],
    "collection": ["hermpdqn.data.buffer:HindsightReplayBuffer.extend_trajectories"],
    "updates": ["hermpdqn.objectives.pdqn:PDQNUpdater.step", "hermpdqn.objectives.pdqn:PDQNUpdater.step_many"],
    "periodic evaluation": ["hermpdqn.app.trainer:Trainer._periodic_eval"],
    "checkpoint write": ["torch:save"],
    "export": ["hermpdqn.app.trainer:Trainer.export_policy"],
    "final evaluation": ["hermpdqn.app.trainer:Trainer.final_evaluation"],
    "plotting": ["hermpdqn.app.trainer:_draw_run_plots"],
}  # fmt: skip
"""Each phase and the functions whose first call holds it (module:attribute)."""
MARK = "FAULT-PHASE"


# ---------------------------------------------------------------------------------- the child
def _hold_first_call(phase: str, hold_s: float, target: str, announced: list[bool]) -> None:
    module_name, attr_path = target.split(":")
    owner: Any = importlib.import_module(module_name)
    *parents, name = attr_path.split(".")
    for p in parents:
        owner = getattr(owner, p)
    original = getattr(owner, name)

    @functools.wraps(original)
    def held(*args: Any, **kwargs: Any) -> Any:
        if phase == "checkpoint write":  # inside the write: the temporary file is written
            out = original(*args, **kwargs)
            # atomic_torch_save writes to the open temporary file (a file object, not a path).
            if not announced[0] and not isinstance(args[1], str | os.PathLike):
                announced[0] = True
                print(f"{MARK} {phase}", file=sys.stderr, flush=True)
                time.sleep(hold_s)
            return out
        if not announced[0]:
            announced[0] = True
            print(f"{MARK} {phase}", file=sys.stderr, flush=True)
            time.sleep(hold_s)
        return original(*args, **kwargs)

    setattr(owner, name, held)


def child(phase: str, hold_s: float, args: list[str]) -> None:
    """Hold ``phase`` on its first call, then run ``python -m hermpdqn.train args``."""
    announced = [False]
    for target in PHASES[phase]:
        _hold_first_call(phase, hold_s, target, announced)
    sys.argv = ["hermpdqn.train", *args]
    runpy.run_module("hermpdqn.train", run_name="__main__", alter_sys=True)


# --------------------------------------------------------------------------------- the parent
def _env() -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _start(run_dir: Path, phase: str | None = None, hold_s: float = 0.0) -> subprocess.Popen[str]:
    args = [*SHAPE, f"hydra.run.dir={run_dir}"]
    cmd = (
        [sys.executable, "-m", "hermpdqn.train", *args]
        if phase is None
        else [sys.executable, str(Path(__file__).resolve()), "child", phase, str(hold_s), *args]
    )
    return subprocess.Popen(
        cmd, cwd=run_dir.parent, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip


def run_straight(run_dir: Path) -> tuple[float, dict[str, Any]]:
    """The straight run: its wall-clock and its records."""
    t0 = time.perf_counter()
    proc = _start(run_dir)
    _, err = proc.communicate(timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"the straight run failed: {err[-2000:]}")
    return time.perf_counter() - t0, records(run_dir)


def records(run_dir: Path) -> dict[str, Any]:
    """What must equal the straight run's: the metrics without wall-clock fields, and eval.json."""
    lines = []
    if (run_dir / "metrics.jsonl").is_file():
        for line in (run_dir / "metrics.jsonl").read_text().splitlines():
            rec = json.loads(line)
            lines.append({k: v for k, v in rec.items() if not k.startswith("perf/")})
    ev = run_dir / "eval.json"
    return {"metrics": lines, "eval": json.loads(ev.read_text()) if ev.is_file() else None}


def finish_run(run_dir: Path, straight: dict[str, Any]) -> tuple[bool, bool]:
    """Re-run the command into ``run_dir``: (it ended with exit 0, its records equal straight)."""
    proc = _start(run_dir)
    proc.communicate(timeout=600)
    return proc.returncode == 0, records(run_dir) == straight


def _checkpoint_loads(run_dir: Path) -> bool | None:
    """Whether ``checkpoints/last.pt`` loads (None: there is none yet)."""
    path = run_dir / "checkpoints" / "last.pt"
    if not path.is_file():
        return None
    from hermpdqn.app.checkpoint import CheckpointError, load_checkpoint

    try:
        load_checkpoint(path)
    except CheckpointError:
        return False
    return True


def kill_case(run_dir: Path, at_s: float, in_write: bool, straight: dict[str, Any]) -> dict:
    """SIGKILL ``at_s`` seconds after the start (or inside the first checkpoint write held),
    then finish the run by re-running it."""
    proc = _start(run_dir, "checkpoint write" if in_write else None, hold_s=30.0)
    if in_write:
        assert proc.stderr is not None
        for line in proc.stderr:
            if line.startswith(MARK):
                break
    else:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=at_s)
    killed = proc.poll() is None
    proc.kill()
    proc.communicate(timeout=60)
    temp_left = sorted(p.name for p in (run_dir / "checkpoints").glob(".*tmp")) if killed else []
    loads = _checkpoint_loads(run_dir)
    ended, equal = finish_run(run_dir, straight)
    return {
        "at_s": None if in_write else round(at_s, 1),
        "in_write": in_write,
        "killed_while_running": killed,
        "checkpoint_loads": loads,
        "temp_files_left": len(temp_left),
        "finished": ended,
        "equal_to_straight": equal,
    }


def signal_case(run_dir: Path, phase: str, sig: signal.Signals, straight: dict) -> dict:
    """Hold ``phase``, send ``sig``, then finish the run by re-running it."""
    hold_s = 2.0
    proc = _start(run_dir, phase, hold_s=hold_s)
    assert proc.stderr is not None
    seen = False
    for line in proc.stderr:
        if line.startswith(MARK):
            seen = True
            break
    t0 = time.perf_counter()
    if seen:
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    reaction = time.perf_counter() - t0
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("[")]
    ended, equal = finish_run(run_dir, straight)
    return {
        "phase": phase,
        "signal": sig.name,
        "reached": seen,
        "exit_code": proc.returncode,
        "expected_exit": 128 + int(sig),
        "reaction_s": round(reaction, 2),
        "traceback": "Traceback" in err,
        "message": lines[-1] if lines else "",
        "finished": ended,
        "equal_to_straight": equal,
    }


def bad_input_cases(scratch: Path) -> list[dict]:
    """Each bad value of the schema table, and bad files, through the CLI."""
    from tests.test_schema_fields import BAD

    cases: list[tuple[str, list[str]]] = []
    for key, values in BAD.items():
        for v in values:
            text = _override_text(v)
            # algo / env / experiment are also config groups: set the value, not the group.
            cases.append((f"{key}={v!r}", [f"++{key}={text}"]))
    text_file = scratch / "notes.txt"
    text_file.write_text("not a checkpoint\n")
    truncated = scratch / "truncated.pt"
    truncated.write_bytes(b"PK\x03\x04" + b"\0" * 64)
    cases += [
        ("resume= of a text file", [f"resume={text_file}"]),
        ("resume= of a truncated file", [f"resume={truncated}"]),
        ("resume= of a missing file", [f"resume={scratch / 'missing.pt'}"]),
        ("a run folder under a file", [f"hydra.run.dir={text_file}/run"]),
        ("loss._target_ that does not import", ["loss._target_=foo.Bar"]),
        ("num_envs beyond memory", ["num_envs=1000000000"]),
        ("episodes beyond the disk", ["episodes=1000000000000"]),
    ]
    out = []
    for i, (label, overrides) in enumerate(cases):
        run_dir = scratch / f"bad{i}"
        args = [*SHAPE, f"hydra.run.dir={run_dir}", *overrides]
        proc = subprocess.run(
            [sys.executable, "-m", "hermpdqn.train", *args],
            cwd=scratch, env=_env(), capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        clear = (
            proc.returncode not in (0, None)
            and "Traceback" not in proc.stderr
            and ((len(lines) == 1 and lines[0].startswith("error:")) or _hydra_one_error(lines))
            and not (run_dir / "metrics.jsonl").exists()
        )
        out.append({"input": label, "exit_code": proc.returncode, "clear": clear,
                    "message": lines[-1] if lines else ""})  # fmt: skip
    return out


def _override_text(value: Any) -> str:
    """A bad value as the command line spells it: lists as JSON, strings quoted, nan and inf."""
    if isinstance(value, list):
        return json.dumps(value)
    if isinstance(value, str):
        return repr(value)
    return "nan" if value != value else str(value)


def _hydra_one_error(lines: list[str]) -> bool:
    """Hydra's own composition errors (a wrong type): its message and its hint line only."""
    return bool(lines) and lines[-1].startswith("Set the environment variable HYDRA_FULL_ERROR")


if __name__ == "__main__" and sys.argv[1:2] == ["child"]:
    child(sys.argv[2], float(sys.argv[3]), sys.argv[4:])
