"""Fault injection through the real entry point (the harness: tests/fault_injection.py; the
whole campaign: benchmarks/faults.py): a SIGKILL inside a checkpoint write and at a random time,
and signals in the phases after training, each followed by re-running the command, which must end
with the straight run's records."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

import tests.fault_injection as faults


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> tuple[float, dict]:
    return faults.run_straight(tmp_path_factory.mktemp("faults") / "straight")


def test_a_kill_inside_the_first_checkpoint_write_resumes_to_the_straight_run(
    straight: tuple[float, dict], tmp_path: Path
) -> None:
    case = faults.kill_case(tmp_path / "run", 0.0, True, straight[1])
    assert case["killed_while_running"]
    assert case["temp_files_left"] == 1  # the held write's temporary file
    assert case["finished"] and case["equal_to_straight"], case


# a kill held inside a checkpoint write is the default case; kills at random times: -m slow and
# benchmarks/faults.py
@pytest.mark.slow
def test_a_kill_at_a_random_time_resumes_to_the_straight_run(
    straight: tuple[float, dict], tmp_path: Path
) -> None:
    case = faults.kill_case(tmp_path / "run", 0.6 * straight[0], False, straight[1])
    assert case["checkpoint_loads"] is not False
    assert case["finished"] and case["equal_to_straight"], case


@pytest.mark.parametrize(
    ("phase", "sig"),
    # every phase and both signals: benchmarks/faults.py; one phase after training by default
    [pytest.param("export", signal.SIGINT, marks=pytest.mark.slow), ("plotting", signal.SIGTERM)],
)
def test_a_signal_after_training_stops_the_run_and_it_resumes(
    straight: tuple[float, dict], tmp_path: Path, phase: str, sig: signal.Signals
) -> None:
    case = faults.signal_case(tmp_path / "run", phase, sig, straight[1])
    assert case["reached"]
    assert case["exit_code"] == 128 + int(sig) and not case["traceback"], case
    assert case["reaction_s"] < 30  # the 2 s hold, then the rest of the phase
    assert case["finished"] and case["equal_to_straight"], case


def test_re_running_a_finished_run_leaves_its_records_as_they_were(
    straight: tuple[float, dict], tmp_path: Path
) -> None:
    """A complete run re-run into its folder evaluates again and logs the same records once."""
    run_dir = tmp_path / "run"
    faults.run_straight(run_dir)
    ended, equal = faults.finish_run(run_dir, straight[1])
    assert ended and equal
