"""A run directory's rules: one process, no silent change on resume, no run over another run,
no episode logged twice, no debris (hermpdqn.app.run_dir) — unit cases and the real CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from hermpdqn.app.checkpoint import load_checkpoint
from hermpdqn.app.config import ConfigError, register_configs
from hermpdqn.app.run_dir import (
    RunDirError,
    RunDirLock,
    check_fresh_run_dir,
    check_resume_overrides,
    remove_if_only_hydra_files,
    remove_stale_temp_files,
    truncate_metrics,
)
from tests.cli import train_in_process
from tests.test_mkl_dispatch import HAS_CC

ROOT = Path(__file__).resolve().parent.parent
register_configs()
TINY = [
    "experiment=paper", "num_envs=1", "logger=none", "episodes=4", "eval_episodes=10",
    "eval.episodes=10", "eval.interval_episodes=2", "optim.updates_per_episode=3",
    "optim.learning_starts=32", "optim.batch_size=32", "replay.capacity=1000", "progress=false",
]  # fmt: skip


def _cli(*args: str, cwd: Path, wait: bool = True):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "hermpdqn.train", *args]
    if not wait:
        return subprocess.Popen(
            cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def test_a_second_process_is_refused_while_the_first_holds_the_lock(tmp_path: Path) -> None:
    # flock locks belong to the open file: a second open in this process conflicts too.
    busy = rf"in use by another process \(pid {os.getpid()}\)"
    with RunDirLock(tmp_path / "run"), pytest.raises(RunDirError, match=busy):  # noqa: SIM117
        with RunDirLock(tmp_path / "run"):
            pass
    with RunDirLock(tmp_path / "run"):  # released on exit
        pass


def test_two_processes_on_one_run_directory(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    first = _cli(*TINY, "episodes=400", f"hydra.run.dir={run_dir}", cwd=tmp_path, wait=False)
    try:
        deadline = time.time() + 120
        while not (run_dir / "metrics.jsonl").exists() and time.time() < deadline:
            time.sleep(0.2)
        second = _cli(*TINY, "episodes=400", f"hydra.run.dir={run_dir}", cwd=tmp_path)
        assert second.returncode == 1
        assert "Traceback" not in second.stderr
        assert f"is in use by another process (pid {first.pid})" in second.stderr
    finally:
        first.kill()
        first.wait()
    # The OS released the killed process's lock: the directory is usable again.
    with RunDirLock(run_dir):
        pass


@pytest.mark.skipif(not HAS_CC, reason="no C compiler to build MKL's vendor-check library")
def test_a_run_resumes_only_with_the_mkl_kernels_it_trained_with(tmp_path: Path) -> None:
    """Trained in this process (torch loaded first: MKL's own kernels), the run's checkpoint
    records that; a resume that would run MKL's AVX-512 kernels stops with one line saying how
    to resume, and the same resume with them off continues."""
    run_dir = tmp_path / "run"
    train_in_process(run_dir, *TINY)
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["mkl_avx512"] is False
    before = (run_dir / "metrics.jsonl").read_text()
    proc = _cli(f"resume={run_dir}", "episodes=6", "mkl_avx512=true", cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr[-2000:]
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert "trained with the kernels MKL picks by itself" in line
    assert "resume it with mkl_avx512=false" in line and "Traceback" not in proc.stderr
    assert (run_dir / "metrics.jsonl").read_text() == before
    proc = _cli(f"resume={run_dir}", "episodes=6", "mkl_avx512=false", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "final greedy evaluation" in proc.stdout


def test_resume_refuses_an_override_that_changes_the_run(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    train_in_process(run_dir, *TINY)
    before = (run_dir / "metrics.jsonl").read_text()
    # The CLI's one line, once; every refused key through the check the CLI runs.
    proc = _cli(f"resume={run_dir}", "env=relay", "logger=none", cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert "cannot resume with env" in line and "env.preset='direct'" in line
    assert "Traceback" not in proc.stderr
    stored = load_checkpoint(run_dir / "checkpoints" / "last.pt")["config"]
    for override, shown in (
        ("env=relay", "env.preset='direct'"),
        ("seed=3", "seed=0"),
        ("optim.lr_qvalue=0.5", "optim.lr_qvalue=0.01"),
        ("num_envs=2", "num_envs=1"),
    ):
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            current = compose("config", overrides=[*TINY, override])
        with pytest.raises(ConfigError, match="cannot resume with") as err:
            check_resume_overrides([override, "logger=none"], current, stored)
        assert shown in str(err.value)
    assert (run_dir / "metrics.jsonl").read_text() == before
    # Resumable keys may change: a longer budget continues the run.
    train_in_process(run_dir, *TINY, "episodes=6")
    episodes = [
        json.loads(x)["episode"] for x in (run_dir / "metrics.jsonl").read_text().splitlines()
    ]
    assert max(episodes) == 6


def test_a_fresh_run_never_appends_to_another_runs_records(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.jsonl").write_text('{"episode": 10}\n')
    proc = _cli(*TINY, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert proc.returncode == 1 and "already holds a run" in proc.stderr
    assert "overwrite=true" in proc.stderr
    assert (run_dir / "metrics.jsonl").read_text() == '{"episode": 10}\n'
    train_in_process(run_dir, *TINY, "overwrite=true")
    first = json.loads((run_dir / "metrics.jsonl").read_text().splitlines()[0])
    assert first["episode"] != 10 or "train/success_rate_10" in first


def test_truncate_metrics_keeps_the_checkpoints_episodes(tmp_path: Path) -> None:
    path = tmp_path / "metrics.jsonl"
    path.write_text(
        "".join(json.dumps({"episode": e, "x": e}) + "\n" for e in (10, 20, 30, 40)) + '{"epi'
    )
    assert truncate_metrics(tmp_path, 20) == 3  # two later records and a half-written line
    assert [json.loads(x)["episode"] for x in path.read_text().splitlines()] == [10, 20]
    assert truncate_metrics(tmp_path, 20) == 0


def test_stale_temporary_files_are_removed(tmp_path: Path) -> None:
    (tmp_path / "checkpoints").mkdir()
    stale = [tmp_path / ".eval.json.tmp", tmp_path / "checkpoints" / ".last.pt.abc123.tmp"]
    for p in stale:
        p.write_text("half")
    keep = tmp_path / "checkpoints" / "last.pt"
    keep.write_text("whole")
    assert sorted(remove_stale_temp_files(tmp_path)) == sorted(stale)
    assert keep.exists() and not any(p.exists() for p in stale)


def test_check_fresh_run_dir_overwrite_clears_the_records(tmp_path: Path) -> None:
    (tmp_path / "eval.json").write_text("{}")
    with pytest.raises(RunDirError, match="eval.json"):
        check_fresh_run_dir(tmp_path, overwrite=False)
    check_fresh_run_dir(tmp_path, overwrite=True)
    assert not (tmp_path / "eval.json").exists()
    check_fresh_run_dir(tmp_path, overwrite=False)  # an empty folder is fine


def test_only_hydras_own_files_are_removed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    nested = tmp_path / "outputs" / "hermpdqn-relay" / "seed0"
    (nested / ".hydra").mkdir(parents=True)
    assert remove_if_only_hydra_files(nested)
    assert list(tmp_path.iterdir()) == []  # its empty parents too, not the current directory
    refused = tmp_path / "refused"
    (refused / ".hydra").mkdir(parents=True)
    (refused / ".hydra" / "config.yaml").write_text("seed: 0\n")
    (refused / "train.log").write_text("")
    assert remove_if_only_hydra_files(refused) and not refused.exists()
    for extra in ("metrics.jsonl", "notes.txt"):
        kept = tmp_path / f"kept-{extra}"
        (kept / ".hydra").mkdir(parents=True)
        (kept / extra).write_text("x")
        assert not remove_if_only_hydra_files(kept) and (kept / extra).is_file()
    logged = tmp_path / "logged"
    logged.mkdir()
    (logged / "train.log").write_text("a line\n")
    assert not remove_if_only_hydra_files(logged) and logged.is_dir()
    assert not remove_if_only_hydra_files(tmp_path / "absent")


def test_a_resume_keeps_the_checkpoints_value_of_a_key_the_command_line_leaves_alone() -> None:
    """A resumable key the command line does not set keeps the checkpoint's value, not today's
    default (a run started when the default evaluated the target networks goes on doing so);
    one it sets takes the new value; resume always comes from this invocation."""
    from hermpdqn.app.trainer import _merge_for_resume

    current = OmegaConf.create(
        {"episodes": 2000, "resume": "/runs/a", "eval": {"networks": "average", "episodes": 100}}
    )
    stored = {"episodes": 6, "resume": None, "eval": {"networks": "target", "episodes": 100}}
    merged = _merge_for_resume(current, stored, ["resume=/runs/a"])
    assert merged.eval.networks == "target" and merged.episodes == 6
    assert merged.resume == "/runs/a"
    merged = _merge_for_resume(current, stored, ["resume=/runs/a", "episodes=2000", "eval.networks=average"])  # fmt: skip
    assert merged.eval.networks == "average" and merged.episodes == 2000
