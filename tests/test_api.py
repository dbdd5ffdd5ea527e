"""The Python API (hermpdqn.api): train from the CLI's configs, load a policy on a device,
evaluate it with the paper's protocol, act in the gymnasium facade."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

import hermpdqn
from hermpdqn.app.checkpoint import CheckpointError

TINY = [
    "experiment=paper", "num_envs=2", "logger=none", "episodes=6", "eval_episodes=20",
    "eval.interval_episodes=0", "optim.updates_per_episode=3", "optim.learning_starts=32",
    "optim.batch_size=32", "replay.capacity=1000", "progress=false",
]  # fmt: skip


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    run_dir = tmp_path_factory.mktemp("api") / "run"
    result = hermpdqn.train_agent(env="direct", algo="hermpdqn", overrides=TINY, run_dir=run_dir)
    return result


def test_train_agent_composes_the_cli_config_and_trains(trained) -> None:
    cfg = hermpdqn.compose_config("direct", "hermpdqn", TINY)
    assert cfg.num_envs == 2 and cfg.experiment.name == "paper"
    assert trained.episodes == 6 and trained.final_eval["episodes"] == 20
    on_disk = json.loads((Path(trained.run_dir) / "eval.json").read_text())
    assert on_disk["success_rate"] == trained.final_eval["success_rate"]


def test_load_policy_and_evaluate_reproduce_the_runs_own_evaluation(trained) -> None:
    policy = hermpdqn.load_policy(Path(trained.run_dir) / "policy.pt", device="cpu")
    assert policy.networks == "target" and policy.config.env.name == "direct"
    scores = hermpdqn.evaluate_policy(policy, episodes=20)
    # The same networks on the same evaluation seed: the run's own final evaluation, exactly.
    for key in ("success_rate", "mean_reward", "mean_length"):
        assert scores[key] == trained.final_eval[key]
    online = hermpdqn.load_policy(trained.run_dir, networks="online")  # the training checkpoint
    again = hermpdqn.evaluate_policy(online, episodes=20)
    assert again["success_rate"] == trained.final_eval["by_networks"]["online"]["success_rate"]


def test_load_policy_refuses_what_a_file_does_not_hold(trained, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="policy file with the target networks only"):
        hermpdqn.load_policy(Path(trained.run_dir) / "policy.pt", networks="online")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="broken.pt"):
        hermpdqn.load_policy(broken)


def test_the_gymnasium_policy_acts_as_the_batched_policy(trained) -> None:
    policy = hermpdqn.load_policy(Path(trained.run_dir) / "policy.pt")
    actor = hermpdqn.GymnasiumPolicy(policy)
    env = gymnasium.make("hermpdqn/DirectNavigation-v0")
    obs, _ = env.reset(seed=3)
    for _ in range(5):
        action = actor.predict(obs)
        assert env.action_space.contains(
            {
                "action_type": np.int64(action["action_type"]),
                "action_params": action["action_params"],
            }
        )
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    # Deterministic: the same observation gives the same action.
    a, b = actor.predict(obs), actor.predict(obs)
    assert a["action_type"] == b["action_type"]
    assert torch.equal(torch.as_tensor(a["action_params"]), torch.as_tensor(b["action_params"]))


def test_a_checkpoint_trained_on_cuda_evaluates_on_the_cpu(trained, tmp_path: Path) -> None:
    """The stored config says device=cuda; load_policy maps tensors and the run to the CPU."""
    from hermpdqn.app.checkpoint import load_checkpoint, save_checkpoint

    state = load_checkpoint(Path(trained.run_dir) / "policy.pt")
    state["config"]["device"] = "cuda"
    state.pop("format"), state.pop("format_version")
    cuda_file = save_checkpoint(state, tmp_path / "cuda_policy.pt")
    policy = hermpdqn.load_policy(cuda_file, device="cpu")
    assert policy.config.device == "cpu"
    assert (
        hermpdqn.evaluate_policy(policy, episodes=20)["success_rate"]
        == (trained.final_eval["success_rate"])
    )


def test_evaluate_cli_plots_beside_its_output_never_beside_the_checkpoint(
    trained, tmp_path: Path
) -> None:
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
    }
    policy = Path(trained.run_dir) / "policy.pt"
    before = set(Path(trained.run_dir).iterdir())
    out = tmp_path / "scores" / "ev.json"
    proc = subprocess.run(
        [sys.executable, "-m", "hermpdqn.evaluate", f"checkpoint={policy}", "episodes=10",
         f"output={out}", "plot=true"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "scores" / "ev.trajectories.png").stat().st_size > 1000
    assert set(Path(trained.run_dir).iterdir()) == before
    bad = subprocess.run(
        [sys.executable, "-m", "hermpdqn.evaluate", f"checkpoint={policy}", "device=tpu"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert bad.returncode == 2 and "device='tpu': allowed values are cpu, cuda" in bad.stderr


def test_evaluate_is_a_hydra_app_that_writes_nothing_unasked(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
    }

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "hermpdqn.evaluate", *args],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip

    helped = cli("--help")
    assert helped.returncode == 0 and "device='cpu': Where the networks run" in helped.stdout
    assert "seed=None" in helped.stdout and "networks=None" in helped.stdout
    assert "checkpoint: ???" in cli("--cfg", "job").stdout
    missing = cli("episodes=3")
    assert missing.returncode == 2 and "checkpoint=PATH is required" in missing.stderr
    typo = cli("checkpoint=x.pt", "episods=3")
    assert typo.returncode != 0 and "episods" in typo.stderr
    absent = cli("checkpoint=absent.pt")
    assert absent.returncode == 1 and "checkpoint 'absent.pt' does not exist" in absent.stderr
    assert list(tmp_path.iterdir()) == []  # no run folder, no log file
    # torch loads only once an evaluation runs: --help and a bad key answer at once
    probe = subprocess.run(
        [sys.executable, "-c", "import sys, hermpdqn.evaluate; print('torch' in sys.modules)"],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert probe.stdout.strip() == "False", probe.stderr
