"""SIGINT / SIGTERM outside the training loop: start-up and the final evaluation stop within
seconds, with exit 128 + signal, one line and no traceback, and the run resumes to its end."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from tests.cli import TINY, start_cli

# Four UAVs, the progress lines on (they say when the final evaluation begins).
SHAPE = [*TINY, "num_envs=4", "episodes=8", "progress=null", "eval.num_envs=10"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_the_deferred_imports_reaches_the_handler_after_them(
    sig: signal.Signals,
) -> None:
    """While torch is imported (``signals_deferred``) a signal is held, the block runs to its
    end, and then the handler in place before it gets the signal, once."""
    import os

    from hermpdqn.app.signals import signals_deferred

    got: list[int] = []

    def handler(signum: int, frame: object) -> None:
        got.append(signum)

    before = signal.signal(sig, handler)
    try:
        with signals_deferred():
            os.kill(os.getpid(), sig)
            os.kill(os.getpid(), sig)
            time.sleep(0.05)
            assert got == []  # held back
            finished = True
        assert finished and got == [int(sig)]
        assert signal.getsignal(sig) is handler
    finally:
        signal.signal(sig, before)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_start_up_exits_cleanly(tmp_path: Path, sig: signal.Signals) -> None:
    proc = start_cli("hermpdqn.train", *SHAPE, f"hydra.run.dir={tmp_path}/run", cwd=tmp_path)
    # importing torch and composing take several seconds; by now the CLI has installed its
    # handlers (the package import before it, gymnasium and numpy, is well under a second idle)
    time.sleep(2.5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + int(sig), err[-2000:]
    assert "Traceback" not in err
    assert f"interrupted by {sig.name}" in err


@pytest.mark.parametrize(
    "sig", [pytest.param(signal.SIGINT, marks=pytest.mark.slow), signal.SIGTERM]
)
def test_a_signal_during_the_final_evaluation_stops_it_and_resume_finishes(
    tmp_path: Path, sig: signal.Signals
) -> None:
    run_dir = tmp_path / "run"
    # A long final evaluation (the progress lines say when it has begun).
    proc = start_cli(
        "hermpdqn.train", *SHAPE, "eval_episodes=20000", f"hydra.run.dir={run_dir}", cwd=tmp_path
    )
    assert proc.stderr is not None
    for line in proc.stderr:
        if "final evaluation" in line:
            break
    t0 = time.perf_counter()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert time.perf_counter() - t0 < 10
    assert proc.returncode == 128 + int(sig)
    assert "Traceback" not in err and not (run_dir / "eval.json").exists()
    assert (run_dir / "checkpoints" / "last.pt").is_file()
    # Resuming the interrupted run evaluates again, to the end.
    again = start_cli(
        "hermpdqn.train", *SHAPE, "eval_episodes=30", f"hydra.run.dir={run_dir}", cwd=tmp_path
    )
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err[-2000:]
    assert json.loads((run_dir / "eval.json").read_text())["episodes"] == 30


def test_a_signal_stops_hermpdqn_evaluate_in_one_line(tmp_path: Path) -> None:
    from tests.cli import run_cli

    run_dir = tmp_path / "run"
    assert (
        run_cli("hermpdqn.train", *TINY, f"hydra.run.dir={run_dir}", cwd=tmp_path).returncode == 0
    )
    proc = start_cli(
        "hermpdqn.evaluate", f"checkpoint={run_dir / 'policy.pt'}", "episodes=1000000", cwd=tmp_path
    )
    assert proc.stderr is not None
    for line in proc.stderr:  # the first progress line: the evaluation has begun
        if "episodes, elapsed" in line:
            break
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert time.perf_counter() - t0 < 10
    assert proc.returncode == 128 + int(signal.SIGTERM), err[-2000:]
    assert "Traceback" not in err and "interrupted by SIGTERM" in err


def test_a_signal_stops_the_whole_sweep_and_the_same_sweep_resumes(tmp_path: Path) -> None:
    """A signal to a one-job-at-a-time sweep ends the sweep, not only the running job (the
    launcher would otherwise start the next seed), and the same sweep folder resumes."""
    sweep = tmp_path / "sweep"
    args = [*SHAPE, "seed=0,1", "-m", "hydra.launcher.n_jobs=1", f"hydra.sweep.dir={sweep}"]
    proc = start_cli("hermpdqn.train", *args, "eval_episodes=20000", cwd=tmp_path)
    assert proc.stderr is not None
    for line in proc.stderr:
        if "final evaluation" in line:
            break
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + int(signal.SIGTERM), err[-2000:]
    assert "Traceback" not in err
    assert f"hydra.sweep.dir={sweep} resumes" in err
    assert sorted(p.name for p in sweep.glob("*-seed*")) == ["hermpdqn-direct-seed0"]
    again = start_cli("hermpdqn.train", *args, "eval_episodes=30", cwd=tmp_path)
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err[-2000:]
    for seed in (0, 1):
        ev = json.loads((sweep / f"hermpdqn-direct-seed{seed}" / "eval.json").read_text())
        assert ev["episodes"] == 30
