"""The training application end to end: real entry points, tiny budgets.

Covers: every env x algo through ``python -m hermpdqn.train`` (one multirun), ``seed=0..2 -m``,
determinism, exact resume, Ctrl-C / SIGTERM, safe checkpoint loading, a user's own loss by
``_target_``, W&B offline without network, and the evaluation command.
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from hermpdqn.app import factory
from hermpdqn.app.checkpoint import CheckpointError, load_checkpoint
from hermpdqn.app.config import register_configs
from hermpdqn.app.evaluation import EVAL_KEYS
from hermpdqn.app.trainer import run_training
from hermpdqn.evaluate import EvaluateArgs, evaluate_checkpoint
from hermpdqn.objectives.cpuinfo import isa_caps

ROOT = Path(__file__).resolve().parent.parent
CONF = str(ROOT / "conf")
# Small enough to finish in seconds, large enough that updates, relabelling and evaluation run.
# The paper's protocol with one UAV (experiment=paper num_envs=1): eager updates, so that the tests
# need no compilation; the defaults' own shape is tested in tests/test_user_command.py.
TINY = [
    "experiment=paper",
    "num_envs=1",
    "logger=none",
    "episodes=4",
    "eval_episodes=20",
    "eval.episodes=10",
    "eval.interval_episodes=2",
    "optim.updates_per_episode=3",
    "optim.learning_starts=32",
    "optim.batch_size=32",
    "replay.capacity=1000",
    "progress=false",
]
register_configs()


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        {
            "OMP_NUM_THREADS": "1",
            "WANDB_SILENT": "true",
            # Any attempt to reach a W&B server would go to a closed local port and fail.
            "WANDB_BASE_URL": "http://127.0.0.1:9",
            "PYTHONPATH": os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]),
        }
    )
    env.pop("WANDB_MODE", None)
    return env


def _cli(
    *args: str, cwd: Path, module: str = "hermpdqn.train", timeout: float = 300
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _run(run_dir: Path, *overrides: str):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=[*TINY, *overrides])
    return run_training(cfg, run_dir=run_dir, overrides=[*TINY, *overrides])


def _records(run_dir: Path) -> list[dict]:
    out = []
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(line)
        out.append({k: v for k, v in rec.items() if not k.startswith("perf/")})
    return out


ALL_ENVS = "direct,relay,direct_original,relay_original"
ALL_ALGOS = "hermpdqn,herpdqn,mpdqn,pdqn"


@pytest.mark.parametrize(
    ("envs", "algos"),
    [
        # Halves of the grid (the first by default: a task of each dynamics, with and without
        # hindsight); the second half and the whole grid are slow cases.
        ("direct,relay_original", "hermpdqn,mpdqn"),
        pytest.param("relay,direct_original", "herpdqn,pdqn", marks=pytest.mark.slow),
        pytest.param(ALL_ENVS, ALL_ALGOS, marks=pytest.mark.slow),
    ],
)
def test_every_env_and_algo_through_the_entry_point(tmp_path: Path, envs: str, algos: str) -> None:
    n = len(envs.split(",")) * len(algos.split(","))
    proc = _cli(
        "-m", f"env={envs}", f"algo={algos}", *TINY, "episodes=2", "eval_episodes=5",
        f"hydra.sweep.dir={tmp_path}/sweep", cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = sorted((tmp_path / "sweep").glob("*-seed0"))
    assert len(runs) == n, [r.name for r in runs]
    for run in runs:
        ev = json.loads((run / "eval.json").read_text())
        staged = {"failures_by_stage"} if "relay" in run.name else set()
        assert set(ev) == {*EVAL_KEYS, *staged, "networks", "by_networks"}
        assert ev["networks"] == "target" and set(ev["by_networks"]) == {"online", "target"}
        assert {k: ev[k] for k in (*EVAL_KEYS, *staged)} == ev["by_networks"]["target"]
        assert set(ev["by_networks"]["online"]) == {*EVAL_KEYS, *staged}
        assert ev["episodes"] == 5 and 0.0 <= ev["success_rate"] <= 1.0
        assert (run / "metrics.jsonl").stat().st_size > 0
        assert (run / "checkpoints" / "last.pt").is_file()
        for png in ("trajectories.png", "training_curve.png"):
            assert (run / png).stat().st_size > 1000
    assert proc.stdout.count("final greedy evaluation (target networks) over 5 episodes") == n
    assert proc.stdout.count("training_curve.png") == n


def test_future_work_tasks_through_the_entry_point(tmp_path: Path) -> None:
    envs = "relay_multi,direct_obstacles,relay_obstacles"
    proc = _cli(
        "-m", f"env={envs}", *TINY, "episodes=2", "eval_episodes=5",
        f"hydra.sweep.dir={tmp_path}/sweep", cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = sorted((tmp_path / "sweep").glob("*-seed0"))
    assert len(runs) == 3, [r.name for r in runs]
    for run in runs:
        ev = json.loads((run / "eval.json").read_text())
        extra = {"mean_pairs_delivered"} if "relay_multi" in run.name else set()
        extra |= {"failures_by_stage"} if "relay" in run.name else set()
        assert set(ev) == {*EVAL_KEYS, *extra, "networks", "by_networks"}
        assert ev["collision_rate"] <= ev["failure_rate"]
        config = load_checkpoint(run / "checkpoints" / "last.pt")["config"]["env"]
        if "relay_multi" in run.name:
            assert (config["pairs"], config["max_steps"], config["eval_max_steps"]) == (2, 200, 200)
            assert 0.0 <= ev["mean_pairs_delivered"] <= 2.0
        else:
            assert config["obstacles"] == 3
        assert (run / "trajectories.png").stat().st_size > 1000
    # env.pairs sets the horizon: 100 steps per pair
    proc = _cli("env=relay_multi", "env.pairs=3", "--cfg", "job", "--resolve", cwd=tmp_path)
    assert proc.returncode == 0 and "max_steps: 300" in proc.stdout, proc.stderr[-2000:]


# The user's range through the real entry point runs by default in tests/test_user_command.py.
@pytest.mark.slow
def test_inclusive_seed_range_multirun(tmp_path: Path) -> None:
    proc = _cli(
        "seed=0..2", "-m", *TINY, "episodes=2", f"hydra.sweep.dir={tmp_path}/s", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = sorted((tmp_path / "s").glob("hermpdqn-direct-seed*"))
    assert [r.name for r in runs] == [f"hermpdqn-direct-seed{s}" for s in range(3)]
    seeds = {load_checkpoint(r / "checkpoints" / "last.pt")["config"]["seed"] for r in runs}
    assert seeds == {0, 1, 2}
    records = [json.dumps(_records(r)) for r in runs]
    assert len(set(records)) == 3, "different seeds should give different runs"


def test_same_seed_gives_identical_metrics(tmp_path: Path) -> None:
    _run(tmp_path / "a", "seed=3")
    _run(tmp_path / "b", "seed=3")
    _run(tmp_path / "c", "seed=4")
    assert _records(tmp_path / "a") == _records(tmp_path / "b")
    assert _records(tmp_path / "a") != _records(tmp_path / "c")


def test_many_envs_finishing_together_never_overrun_the_budget(tmp_path: Path) -> None:
    """With 16 UAVs, several episodes end in the same step; the run still counts and trains on
    exactly ``episodes`` episodes (U updates each once learning has started)."""
    _run(tmp_path / "r", "num_envs=16", "episodes=5", "optim.learning_starts=1")
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    last = [r for r in _records(tmp_path / "r") if "counters/updates" in r][-1]
    assert last["episode"] == 5
    assert info["updates"] == last["counters/updates"] == 5 * 3
    # the caps on the libraries' instruction sets the kernels followed, for the run's records
    assert info["isa_caps"] == dict(isa_caps())


def test_updates_multiplier_multiplies_each_episodes_updates(tmp_path: Path) -> None:
    """optim.updates_multiplier=3: three times the gradient steps after every episode, as the
    trainer counts them (run.json), from the first episode that trains."""
    _run(tmp_path / "m1", "optim.learning_starts=1")
    _run(tmp_path / "m3", "optim.learning_starts=1", "optim.updates_multiplier=3")
    n1 = json.loads((tmp_path / "m1" / "run.json").read_text())["updates"]
    n3 = json.loads((tmp_path / "m3" / "run.json").read_text())["updates"]
    assert n1 == 4 * 3 and n3 == 3 * n1


COUNTING_BUFFERS = """
from hermpdqn.data import HindsightReplayBuffer


class CountingBuffer(HindsightReplayBuffer):
    calls = 0

    def sample(self, *args, **kwargs):
        type(self).calls += 1
        return super().sample(*args, **kwargs)


class PerStepBuffer(CountingBuffer):
    # A user's buffer without sample_minibatches: the trainer samples once per gradient step.
    sample_minibatches = None
    calls = 0
"""


def test_an_episodes_minibatches_come_from_one_draw(tmp_path: Path, monkeypatch) -> None:
    """The trainer draws the U minibatches of an episode with one ``sample_minibatches`` call
    (one ``sample`` of U x batch rows), and falls back to one ``sample`` per step for a buffer
    without it; both make the same number of gradient steps."""
    (tmp_path / "my_buffers.py").write_text(COUNTING_BUFFERS)
    monkeypatch.syspath_prepend(str(tmp_path))
    import my_buffers

    updates = {}
    for name in ("CountingBuffer", "PerStepBuffer"):
        _run(tmp_path / name, "episodes=6", f"replay._target_=my_buffers.{name}")
        updates[name] = json.loads((tmp_path / name / "run.json").read_text())["updates"]
    assert updates["CountingBuffer"] == updates["PerStepBuffer"] > 0
    assert my_buffers.PerStepBuffer.calls == updates["PerStepBuffer"]
    assert my_buffers.CountingBuffer.calls * 3 == updates["CountingBuffer"]  # U = 3 per episode


@pytest.mark.parametrize(
    "overrides",
    [
        # one UAV: the slow case (the batched cases below resume through the same state)
        pytest.param(("num_envs=1",), marks=pytest.mark.slow),
        ("num_envs=3", "env=relay", "steps_per_batch=2"),
        ("num_envs=2", "eval.networks=average", "eval.average_tau=0.1"),
        # the multi-stage task with zones: its pairs, stage and zones are part of the env state
        ("num_envs=3", "env=relay_multi", "env.obstacles=2", "steps_per_batch=2"),
    ],
)
def test_resume_equals_training_straight(tmp_path: Path, overrides: tuple[str, ...]) -> None:
    _run(tmp_path / "straight", "episodes=8", *overrides)
    _run(tmp_path / "split", "episodes=4", *overrides)
    _run(tmp_path / "split", "episodes=8", *overrides)  # re-running into the same run dir resumes
    a = load_checkpoint(tmp_path / "straight" / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "split" / "checkpoints" / "last.pt")
    assert a["counters"] == b["counters"]
    for key, value in a["agent"]["loss"].items():
        assert torch.equal(value, b["agent"]["loss"][key]), key
    assert ("average" in a["agent"]) == ("eval.networks=average" in overrides)
    for name, tensors in a["agent"].get("average", {}).items():
        for key, value in tensors.items():
            assert torch.equal(value, b["agent"]["average"][name][key]), (name, key)
    train = [r for r in _records(tmp_path / "straight") if "train/return_100" in r]
    resumed = [r for r in _records(tmp_path / "split") if "train/return_100" in r]
    assert train[-1] == resumed[-1]


def test_a_resumed_run_keeps_the_draw_it_started_with(tmp_path: Path) -> None:
    """``draw`` is fixed when the run starts and stored in its checkpoint: re-running without it
    (where the default would name the code's commit) continues the same draw."""
    _run(tmp_path / "run", "episodes=3", "draw=first-draw")
    result = _run(tmp_path / "run", "episodes=5")
    assert result.draw == "first-draw"
    assert json.loads((tmp_path / "run" / "run.json").read_text())["draw"] == "first-draw"
    fresh = _run(tmp_path / "fresh", "episodes=3")
    assert fresh.draw == factory.code_commit() != "first-draw"


def test_resume_from_explicit_path_continues_the_budget(tmp_path: Path) -> None:
    _run(tmp_path / "first", "episodes=3")
    result = _run(tmp_path / "second", "episodes=5", f"resume={tmp_path / 'first'}")
    assert result.episodes >= 5
    assert (
        load_checkpoint(tmp_path / "second" / "checkpoints" / "last.pt")["counters"]["episodes"]
        == result.episodes
    )


# Both signals go through one handler: each scenario runs one of them in the default suite (the
# final-evaluation scenario in tests/test_interruption.py the other), both with -m slow.
@pytest.mark.parametrize(
    "sig", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)]
)
def test_interrupt_writes_a_usable_checkpoint(tmp_path: Path, sig: signal.Signals) -> None:
    run_dir = tmp_path / "run"
    args = [*TINY, "episodes=100000", "checkpoint.interval_episodes=0", f"hydra.run.dir={run_dir}"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "hermpdqn.train", *args],
        cwd=tmp_path,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while (
        not (run_dir / "metrics.jsonl").exists() or (run_dir / "metrics.jsonl").stat().st_size == 0
    ):
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() < deadline, "training never started"
        time.sleep(0.2)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err[-3000:]
    assert "Traceback" not in err
    assert "resume with" in err + out and str(run_dir) in err + out
    state = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert 0 < state["counters"]["episodes"] < 100000
    resumed = _run(run_dir, f"episodes={state['counters']['episodes'] + 2}")
    assert resumed.episodes >= state["counters"]["episodes"] + 2


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch PWNED",))


def test_malicious_and_broken_checkpoints_are_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    evil = tmp_path / "evil.pt"
    torch.save({"format": "hermpdqn-checkpoint", "x": _Evil()}, evil)
    with pytest.raises(CheckpointError, match="evil.pt.*not a safe hermpdqn checkpoint"):
        load_checkpoint(evil)
    assert not (tmp_path / "PWNED").exists()
    plain_pickle = tmp_path / "plain.pkl"
    plain_pickle.write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(CheckpointError, match="plain.pkl"):
        load_checkpoint(plain_pickle)
    assert not (tmp_path / "PWNED").exists()

    _run(tmp_path / "run", "episodes=2")
    good = (tmp_path / "run" / "checkpoints" / "last.pt").read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="truncated.pt.*truncated or corrupted"):
        load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt.*not a hermpdqn checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_cli_reports_a_bad_resume_file_without_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    proc = _cli(*TINY, f"resume={bad}", f"hydra.run.dir={tmp_path}/run", cwd=tmp_path)
    assert proc.returncode != 0
    assert "bad.pt" in proc.stderr and "truncated or corrupted" in proc.stderr


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("optim.lr_qvalue=-0.1", "optim.lr_qvalue=-0.1: must be a positive number"),
        ("seed=zero", "seed"),
        ("env=mars", "Could not find 'env/mars'"),
        ("optim.batchsize=4", "optim.batchsize"),
        pytest.param(
            "device=cuda",
            "no CUDA device is available",
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device exists"),
        ),
    ],
)
def test_bad_config_fails_before_training(tmp_path: Path, override: str, message: str) -> None:
    proc = _cli(*TINY, override, f"hydra.run.dir={tmp_path}/run", cwd=tmp_path)
    assert proc.returncode != 0
    assert message in proc.stderr
    assert not (tmp_path / "run" / "metrics.jsonl").exists()
    assert not (tmp_path / "run" / "checkpoints").exists()


CUSTOM_LOSS = '''
from hermpdqn.objectives import PDQNLoss

class HalvedActorLoss(PDQNLoss):
    """A research user's loss: the built-in one with the actor term scaled by a half."""
    calls = 0

    def forward(self, tensordict):
        out = super().forward(tensordict)
        type(self).calls += 1
        out["loss_actor"] = 0.5 * out["loss_actor"]
        out["custom_calls"] = out["loss_actor"].new_tensor(float(type(self).calls))
        return out
'''


def test_user_loss_plugs_in_by_target(tmp_path: Path) -> None:
    (tmp_path / "my_research.py").write_text(CUSTOM_LOSS)
    proc = _cli(
        *TINY, "episodes=3", "loss._target_=my_research.HalvedActorLoss", f"hydra.run.dir={tmp_path}/run",
        cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = _records(tmp_path / "run")
    calls = [r["losses/custom_calls"] for r in records if "losses/custom_calls" in r]
    assert calls and calls[-1] > 0


def test_wandb_offline_leaves_a_run_directory_without_network(tmp_path: Path) -> None:
    proc = _cli(
        *TINY,
        "logger=wandb",
        "episodes=2",
        f"hydra.run.dir={tmp_path}/run",
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    offline = list((tmp_path / "run" / "wandb").glob("offline-run-*"))
    assert len(offline) == 1 and list(offline[0].glob("*.wandb"))
    assert "wandb sync" in proc.stdout


def test_evaluate_command_on_a_checkpoint_alone(tmp_path: Path) -> None:
    _run(tmp_path / "run", "env=relay", "episodes=2")
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    out_json, png = tmp_path / "ev.json", tmp_path / "traj.png"
    proc = _cli(
        f"checkpoint={ckpt}", "episodes=30", f"output={out_json}", "plot=true", f"plot_file={png}",
        cwd=tmp_path, module="hermpdqn.evaluate",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    ev = json.loads(out_json.read_text())
    assert set(ev) == {*EVAL_KEYS, "failures_by_stage", "networks"} and ev["episodes"] == 30
    assert ev["networks"] == "target"  # the run's eval.networks
    assert "success rate" in proc.stdout
    assert png.stat().st_size > 1000
    policy = tmp_path / "run" / "policy.pt"
    exported = load_checkpoint(policy)
    assert "replay" not in exported and "agent" not in exported  # networks and config only
    assert set(exported["policy"]) == {"actor", "qnet"}
    from_policy = evaluate_checkpoint(EvaluateArgs(checkpoint=str(policy), episodes=30))
    assert from_policy["result"] == ev  # same weights, same seeds
    assert exported["networks"] == "target"
    # The training checkpoint holds both kinds of networks; each reproduces the final
    # evaluation of the training run (same weights, same evaluation seed, 20 episodes).
    # The command's networks= is checked once through the CLI, the equality in process (the
    # same function the command runs).
    final = json.loads((tmp_path / "run" / "eval.json").read_text())
    out = tmp_path / "ev-online.json"
    proc3 = _cli(
        f"checkpoint={ckpt}", "episodes=20", "networks=online", f"output={out}",
        cwd=tmp_path, module="hermpdqn.evaluate",
    )  # fmt: skip
    assert proc3.returncode == 0, proc3.stderr[-3000:]
    assert "(online networks)" in proc3.stdout
    got = json.loads(out.read_text())
    assert got.pop("networks") == "online" and got == final["by_networks"]["online"]
    got = evaluate_checkpoint(EvaluateArgs(checkpoint=str(ckpt), episodes=20, networks="target"))
    assert got["png"] is None
    got = got["result"]
    assert got.pop("networks") == "target" and got == final["by_networks"]["target"]
    # A policy file holds one kind only: asking it for the other is an error naming both.
    with pytest.raises(CheckpointError, match="target networks only, not the online ones"):
        evaluate_checkpoint(EvaluateArgs(checkpoint=str(policy), networks="online"))


def test_joblib_launcher_finishes_each_wandb_run(tmp_path: Path) -> None:
    """Three seeds on two reused joblib workers: three separate, named W&B offline runs."""
    proc = _cli(
        "-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "seed=0,1,2", *TINY,
        "logger=wandb", "episodes=2", "num_threads=1", f"hydra.sweep.dir={tmp_path}/s", cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    ids = set()
    for seed in range(3):
        (offline,) = (tmp_path / "s" / f"hermpdqn-direct-seed{seed}" / "wandb").glob(
            "offline-run-*"
        )
        ids.add(offline.name.rsplit("-", 1)[-1])
        blob = next(offline.glob("*.wandb")).read_bytes()
        assert f"hermpdqn-direct-seed{seed}".encode() in blob
        assert json.loads(
            (tmp_path / "s" / f"hermpdqn-direct-seed{seed}" / "eval.json").read_text()
        )
    assert len(ids) == 3


def test_submitit_local_launcher(tmp_path: Path) -> None:
    proc = _cli(
        "-m", "hydra/launcher=submitit_local", "seed=0,1", *TINY, "episodes=2", "num_threads=1",
        f"hydra.sweep.dir={tmp_path}/s", cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    for seed in (0, 1):
        ev = json.loads((tmp_path / "s" / f"hermpdqn-direct-seed{seed}" / "eval.json").read_text())
        assert ev["episodes"] == 20


def test_lr_schedule_anneals_both_learning_rates_and_survives_resume(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """optim.lr_schedule=linear: the logged learning rates follow base x factor(episode) (the last
    log is at the budget, so at lr_final_fraction of the base), and a run stopped half way and
    resumed (same budget) ends bit for bit where the straight run does."""
    sched = (
        "optim.lr_schedule=linear",
        "optim.lr_final_fraction=0.2",
        "log_interval_episodes=2",
        "checkpoint.interval_episodes=4",
    )
    _run(tmp_path / "straight", "episodes=8", *sched)
    logged = [r for r in _records(tmp_path / "straight") if "train/lr_qvalue" in r]
    assert len(logged) >= 4 and logged[-1]["episode"] == 8
    for r in logged:
        factor = 1.0 - 0.8 * r["episode"] / 8
        assert r["train/lr_qvalue"] == pytest.approx(1e-2 * factor)
        assert r["train/lr_actor"] == pytest.approx(1e-3 * factor)
    a = load_checkpoint(tmp_path / "straight" / "checkpoints" / "last.pt")
    assert a["agent"]["qvalue_optim"]["param_groups"][0]["lr"] == pytest.approx(2e-3)

    from hermpdqn.app.trainer import Trainer

    save = Trainer.save

    def save_then_stop(self, name: str = "last.pt"):  # a SIGTERM right after episode 4's save
        path = save(self, name)
        if self.counters.episodes == 4:
            self._pending_signal = signal.SIGTERM
        return path

    monkeypatch.setattr(Trainer, "save", save_then_stop)
    first = _run(tmp_path / "split", "episodes=8", *sched)
    assert first.interrupted and first.episodes == 4
    monkeypatch.setattr(Trainer, "save", save)
    _run(tmp_path / "split", "episodes=8", *sched)
    b = load_checkpoint(tmp_path / "split" / "checkpoints" / "last.pt")
    assert a["counters"] == b["counters"]
    for key, value in a["agent"]["loss"].items():
        assert torch.equal(value, b["agent"]["loss"][key]), key


def test_evaluation_average_leaves_training_untouched(tmp_path: Path) -> None:
    """eval.networks=average keeps a Polyak average for evaluation only: the run trains bit for
    bit as the default one (same weights, targets, counters and training metrics), its eval.json
    scores all three kinds of networks with the average at the top level, and its policy.pt
    carries the average."""
    _run(tmp_path / "default", "episodes=6")
    _run(tmp_path / "avg", "episodes=6", "eval.networks=average", "eval.average_tau=0.05")
    a = load_checkpoint(tmp_path / "default" / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "avg" / "checkpoints" / "last.pt")
    assert a["counters"] == b["counters"]
    for key, value in a["agent"]["loss"].items():
        assert torch.equal(value, b["agent"]["loss"][key]), key
    train_a = [r for r in _records(tmp_path / "default") if "train/return_100" in r]
    train_b = [r for r in _records(tmp_path / "avg") if "train/return_100" in r]
    assert train_a == train_b
    ev_a = json.loads((tmp_path / "default" / "eval.json").read_text())
    ev_b = json.loads((tmp_path / "avg" / "eval.json").read_text())
    assert set(ev_a["by_networks"]) == {"online", "target"}
    assert set(ev_b["by_networks"]) == {"online", "target", "average"}
    assert ev_b["networks"] == "average"
    assert {k: ev_b[k] for k in EVAL_KEYS} == ev_b["by_networks"]["average"]
    for networks in ("online", "target"):  # same weights, same evaluation
        assert ev_b["by_networks"][networks] == ev_a["by_networks"][networks]
    # The average is neither the online nor the target weights, and it is what policy.pt holds.
    avg_w = b["agent"]["average"]["qvalue"]["module.hidden.0.weight"]
    online_w = b["agent"]["loss"]["qvalue_network_params.module.hidden.0.weight"]
    target_w = b["agent"]["loss"]["target_qvalue_network_params.module.hidden.0.weight"]
    assert not torch.equal(avg_w, online_w) and not torch.equal(avg_w, target_w)
    policy = load_checkpoint(tmp_path / "avg" / "policy.pt")
    assert policy["networks"] == "average"
    assert torch.equal(policy["policy"]["qnet"]["module.hidden.0.weight"], avg_w)
    # A checkpoint of a run that kept no average says so.
    proc = _cli(
        f"checkpoint={tmp_path / 'default' / 'checkpoints' / 'last.pt'}", "networks=average",
        cwd=tmp_path, module="hermpdqn.evaluate",
    )  # fmt: skip
    assert proc.returncode == 1 and "not 'average'" in proc.stderr


@pytest.mark.parametrize("env", ["direct", "relay"])
def test_lean_samples_train_exactly_as_full_samples(tmp_path: Path, env: str) -> None:
    """By default the trainer restricts samples to the loss's in_keys (plus the relabeller's);
    nothing is read from the left-out leaves, so training is bit for bit the same as with
    every key (replay.sample_loss_keys_only=false)."""
    lean = _run(tmp_path / "lean", f"env={env}", "episodes=6")
    _run(tmp_path / "full", f"env={env}", "episodes=6", "replay.sample_loss_keys_only=false")
    a = load_checkpoint(tmp_path / "lean" / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "full" / "checkpoints" / "last.pt")
    assert a["counters"] == b["counters"] and a["counters"]["updates"] > 0
    for key, value in a["agent"]["loss"].items():
        assert torch.equal(value, b["agent"]["loss"][key]), key
    assert lean.run_dir.is_dir()
    info = json.loads((tmp_path / "lean" / "run.json").read_text())
    assert info["wall_compile_s"] is None  # this budget runs the eager update
    assert info["update_path"] == "fused-eager" and info["update_graphs"] is None


def test_trainer_restricts_samples_to_the_loss_keys(tmp_path: Path) -> None:
    from hermpdqn.app.config import register_configs, validate
    from hermpdqn.app.trainer import Trainer

    register_configs()
    for flag, restricted in (("true", True), ("false", False)):
        with initialize_config_dir(config_dir=CONF, version_base="1.3"):
            cfg = compose(
                "config", overrides=[*TINY, "env=relay", f"replay.sample_loss_keys_only={flag}"]
            )
        (tmp_path / flag).mkdir()
        trainer = Trainer(validate(cfg), str(tmp_path / flag), {})
        keys_ = trainer.replay.sample_keys
        if not restricted:
            assert keys_ is None
            continue
        loss_keys = {(k,) if isinstance(k, str) else tuple(k) for k in trainer.agent.loss.in_keys}
        assert loss_keys <= set(keys_)
        assert ("state", "position") not in keys_ and ("state", "carrying") in keys_


def test_update_many_keeps_a_subclass_own_update() -> None:
    """The trainer calls Agent.update_many once per episode: the built-in agent hands the batches
    to the updater's step_many; a subclass that overrides update gets it called per batch."""
    from types import SimpleNamespace

    from hermpdqn.app.agent import Agent

    class CountingAgent(Agent):
        def update(self, batch):
            self.seen.append(batch)
            return {"steps": len(self.seen)}

    custom = object.__new__(CountingAgent)
    custom.seen = []
    assert custom.update_many(["a", "b", "c"]) == {"steps": 3} and custom.seen == ["a", "b", "c"]
    assert custom.update_many([]) is None
    builtin = object.__new__(Agent)
    builtin.updater = SimpleNamespace(step_many=lambda batches: ("step_many", tuple(batches)))
    assert builtin.update_many(["a", "b"]) == ("step_many", ("a", "b"))


def test_periodic_relay_evaluations_log_the_failures_by_stage(tmp_path: Path) -> None:
    _run(tmp_path / "run", "env=relay", "eval.interval_episodes=2")
    evals = [r for r in _records(tmp_path / "run") if "eval/success_rate" in r]
    assert evals
    for rec in evals:
        shares = {k: v for k, v in rec.items() if k.startswith("eval/failed_in_stage_")}
        assert set(shares) <= {"eval/failed_in_stage_0", "eval/failed_in_stage_1"}
        assert sum(shares.values()) == pytest.approx(1.0 - rec["eval/success_rate"])
