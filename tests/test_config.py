"""Config schema: presets compose, bad values fail before training with a message naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException, MissingConfigException

from hermpdqn.app.config import ConfigError, TrainConfig, register_configs, validate
from hermpdqn.train import expand_ranges

CONF = str(Path(__file__).resolve().parent.parent / "conf")
register_configs()


def _compose(*overrides: str) -> TrainConfig:
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return validate(compose("config", overrides=list(overrides)))


@pytest.mark.parametrize("env", ["direct", "relay", "direct_original", "relay_original"])
@pytest.mark.parametrize("algo", ["hermpdqn", "herpdqn", "mpdqn", "pdqn"])
def test_every_env_algo_pair_composes(env: str, algo: str) -> None:
    cfg = _compose(f"env={env}", f"algo={algo}")
    assert cfg.algo == algo
    assert cfg.env.name == env.split("_")[0]
    assert cfg.env.preset == env
    assert cfg.replay.strategy == ("none" if algo in ("mpdqn", "pdqn") else "future")
    multi = algo in ("hermpdqn", "mpdqn")
    assert cfg.agent.qnet["_target_"].endswith("MultiPassQNet" if multi else "SinglePassQNet")


def test_task_hyperparameters_follow_the_paper() -> None:
    direct, relay = (
        _compose("env=direct", "experiment=paper"),
        _compose("env=relay", "experiment=paper"),
    )
    assert (direct.episodes, relay.episodes) == (2000, 30000)
    assert (direct.replay.capacity, relay.replay.capacity) == (50_000, 150_000)
    assert (direct.optim.lr_qvalue, direct.optim.lr_actor) == (1e-2, 1e-3)
    assert (relay.optim.lr_qvalue, relay.optim.lr_actor) == (1e-3, 1e-5)
    assert direct.agent.hidden_sizes == [128, 64] and relay.agent.hidden_sizes == [256, 128, 64]
    assert direct.optim.updates_per_episode == 40 and not direct.optim.updates_from_length
    assert relay.optim.updates_from_length
    assert relay.exploration.eps_initial == 1.0 and relay.exploration.eps_decay_episodes == 1000
    assert _compose("env=relay", "algo=hermpdqn").env.goal_switching
    assert not _compose("env=relay", "algo=herpdqn").env.goal_switching


def test_updates_multiplier_scales_both_update_rules() -> None:
    """U of Algorithm 1 times optim.updates_multiplier: the constant U and the relay rule alike."""
    direct = _compose("env=direct", "optim.updates_multiplier=2").optim
    relay = _compose("env=relay").optim
    relay2 = _compose("env=relay", "optim.updates_multiplier=2").optim
    assert direct.updates_for_episode(100) == 80
    assert [relay.updates_for_episode(t) for t in (1, 11, 12, 100)] == [1, 2, 2, 10]
    assert [relay2.updates_for_episode(t) for t in (1, 11, 12, 100)] == [2, 4, 4, 20]


def test_original_presets_flip_the_disagreements() -> None:
    d, r = _compose("env=direct_original"), _compose("env=relay_original")
    assert not d.env.negative_acceleration and d.env.eval_max_steps == 200
    assert (
        r.env.catch_far_hovers
        and not r.env.out_of_bounds_terminates
        and r.env.eval_max_steps == 200
    )
    assert _compose("env=relay").env.out_of_bounds_terminates


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("optim.lr_qvalue=-1", "optim.lr_qvalue=-1.0: must be a positive number"),
        ("optim.lr_actor=0", "optim.lr_actor=0.0"),
        ("optim.batch_size=0", "optim.batch_size=0: must be a positive integer"),
        (
            "replay.capacity=100",
            "at least optim.batch_size (and fit in memory: checked at start); optim.batch_size is 128",
        ),
        ("exploration.eps_initial=1.5", "exploration.eps_initial=1.5: must be in [0, 1]"),
        ("exploration.eps_final=-0.1", "exploration.eps_final=-0.1"),
        (
            "replay.strategy=past",
            "replay.strategy='past': allowed values are future, final, episode, none",
        ),
        ("replay.gsm_subgoal=touch", "replay.gsm_subgoal='touch': allowed values are catch, reach"),
        ("episodes=0", "episodes=0"),
        ("device=tpu", "device='tpu': allowed values are cpu, cuda"),
        (
            "optim.lr_schedule=step",
            "optim.lr_schedule='step': allowed values are constant, linear, cosine",
        ),
        ("optim.lr_final_fraction=1.5", "optim.lr_final_fraction=1.5: must be in [0, 1]"),
        ("optim.steps_per_call=0", "optim.steps_per_call=0: must be a positive integer"),
        ("optim.updates_multiplier=0", "optim.updates_multiplier=0: must be a positive integer"),
        (
            "optim.matmul_precision=float16",
            "optim.matmul_precision='float16': allowed values are auto, float32, bfloat16, bfloat16_backward",
        ),
        ("seed=-1", "seed=-1: must be an integer from 0 to 4611686018427387904"),
        ("seed=18446744073709551617", "seed=18446744073709551617: must be an integer from 0"),
        ("optim.max_grad_norm=-1", "optim.max_grad_norm=-1.0: must be a positive number, or 0"),
    ],
)
def test_bad_values_name_the_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        _compose(override)
    assert message in str(err.value)


@pytest.mark.parametrize(
    ("override", "exc", "fragment"),
    [
        ("seed=abc", ConfigCompositionException, "seed"),
        ("seed=1.5", ConfigCompositionException, "seed"),
        ("optim.lr_qvlue=1", ConfigCompositionException, "optim.lr_qvlue"),
        ("env=mars", MissingConfigException, "env/mars"),
        ("algo=ddpg", MissingConfigException, "algo/ddpg"),
    ],
)
def test_schema_rejects_while_composing(override: str, exc: type[Exception], fragment: str) -> None:
    with pytest.raises(exc) as err:
        _compose(override)
    text = str(err.value) + str(err.value.__cause__ or "")
    assert fragment in text


def test_unknown_env_lists_the_allowed_ones() -> None:
    with pytest.raises(MissingConfigException) as err:
        _compose("env=mars")
    for name in ("direct", "relay", "direct_original", "relay_original"):
        assert name in str(err.value)


def test_expand_ranges_is_inclusive() -> None:
    assert expand_ranges(["seed=0..6", "-m"]) == ["-m", "seed=range(0,7)"]
    assert expand_ranges(["seed=0..1", "-m", "episodes=3"]) == [
        "-m",
        "seed=range(0,2)",
        "episodes=3",
    ]
    assert expand_ranges(["seed=-2..1"]) == ["seed=range(-2,2)"]
    assert expand_ranges(["algo=hermpdqn,mpdqn", "episodes=5"]) == [
        "algo=hermpdqn,mpdqn",
        "episodes=5",
    ]
    with pytest.raises(SystemExit, match="empty range"):
        expand_ranges(["seed=3..1"])


@pytest.mark.parametrize(
    ("overrides", "planned", "compiled"),
    [
        # experiment=paper leaves optim.compile_update null (auto)
        (("env=direct", "experiment=paper"), 2000 * 40, False),  # the paper's direct budget
        (("env=relay", "experiment=paper"), 30000 * 10, True),  # U of a 100-step episode: 10
        (("env=direct", "experiment=paper", "episodes=20"), 20 * 40, False),  # a short run
        (("env=direct", "experiment=paper", "episodes=20", "optim.compile_update=true"), 800, True),
        (("env=relay", "optim.compile_update=false"), 300000, False),
        (("env=direct",), 2000 * 40, True),  # the default experiment compiles
    ],
)
def test_compile_update_auto_follows_the_planned_updates(
    overrides: tuple[str, ...], planned: int, compiled: bool
) -> None:
    from hermpdqn.app.agent import planned_updates, should_compile_update

    cfg = _compose(*overrides)
    assert planned_updates(cfg) == planned
    assert should_compile_update(cfg) is compiled


@pytest.mark.parametrize("algo", ["hermpdqn", "herpdqn", "mpdqn", "pdqn"])
def test_defaults_are_the_fast_tuned_configuration(algo: str) -> None:
    """No override: UAVs side by side, the compiled update with 4 steps per call and auto
    precision for every algorithm; the learning choices measured better only where measured."""
    direct, relay = _compose("env=direct", f"algo={algo}"), _compose("env=relay", f"algo={algo}")
    for cfg, width in ((direct, 16), (relay, 128)):
        assert cfg.experiment.name == "default"
        assert cfg.num_envs == width
        assert cfg.optim.compile_update is True and cfg.optim.steps_per_call == 4
        assert cfg.optim.matmul_precision == "auto"
        assert cfg.episodes == {16: 2000, 128: 30000}[width]  # the paper's budgets
    # α_Q = 1e-3 on the direct task for the hindsight algorithms (measured better for both),
    # the paper's 1e-2 for MP-DQN and P-DQN (measured worse at 1e-3).
    assert direct.optim.lr_qvalue == (1e-3 if algo in ("hermpdqn", "herpdqn") else 1e-2)
    # The relay annealing and the Q-networks' LayerNorm (both tasks, and the direct obstacle
    # task) were measured for HER-MPDQN only.
    assert relay.optim.lr_schedule == ("linear" if algo == "hermpdqn" else "constant")
    assert relay.agent.layer_norm is (algo == "hermpdqn")
    assert direct.agent.layer_norm is (algo == "hermpdqn")
    obstacles = _compose("env=direct_obstacles", f"algo={algo}")
    assert obstacles.agent.layer_norm is (algo == "hermpdqn")
    assert obstacles.optim.lr_qvalue == direct.optim.lr_qvalue
    assert relay.optim.lr_qvalue == 1e-3 and relay.optim.lr_actor == 1e-5


@pytest.mark.parametrize("env", ["direct", "relay"])
def test_experiment_paper_is_the_tables_protocol(env: str) -> None:
    cfg = _compose(f"env={env}", "experiment=paper")
    assert cfg.num_envs == 8 and cfg.optim.steps_per_call == 1
    assert cfg.optim.compile_update is None and cfg.optim.matmul_precision == "float32"
    assert cfg.optim.lr_schedule == "constant" and cfg.agent.layer_norm is False
    assert cfg.optim.lr_qvalue == {"direct": 1e-2, "relay": 1e-3}[env]


@pytest.mark.parametrize("env", ["direct", "relay"])
def test_experiment_original_is_the_original_preset_under_the_paper_protocol(env: str) -> None:
    via_experiment = _compose(f"env={env}", "experiment=original")
    via_preset = _compose(f"env={env}_original", "experiment=paper")
    assert via_experiment.env == via_preset.env
    assert via_experiment.env.preset == f"{env}_original"
    assert via_experiment.optim == via_preset.optim and via_experiment.num_envs == 8


def test_experiment_pairs3_is_the_defaults_with_three_pairs() -> None:
    """``experiment=pairs3`` is the default experiment on relay_multi with env.pairs=3: the same
    run as ``env.pairs=3`` on the defaults, under its own name."""
    named = _compose("env=relay_multi", "experiment=pairs3")
    by_hand = _compose("env=relay_multi", "env.pairs=3")
    assert named.env.pairs == 3 and named.env.max_steps == 300
    assert named.experiment.name == "pairs3" and by_hand.experiment.name == "default"
    for key in ("env", "agent", "optim", "replay", "loss", "num_envs", "episodes", "eval"):
        assert getattr(named, key) == getattr(by_hand, key), key


def test_an_unknown_experiment_is_refused() -> None:
    with pytest.raises(MissingConfigException, match="experiment"):
        _compose("experiment=papr")


def test_command_line_overrides_beat_the_defaults() -> None:
    cfg = _compose("env=relay", "num_envs=32", "optim.lr_schedule=constant")
    assert cfg.num_envs == 32 and cfg.optim.lr_schedule == "constant"


def test_help_lists_every_key_with_its_description_without_importing_torch() -> None:
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.run(
        [sys.executable, "-m", "hermpdqn.train", "--help"],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "optim.lr_qvalue=0.01: Adam learning rate of the Q-network" in proc.stdout
    assert "experiment: " in proc.stdout and "paper" in proc.stdout
    # The schema and the CLI's composition load no torch: --help and a bad key answer at once.
    probe = subprocess.run(
        [sys.executable, "-c", "import sys, hermpdqn.train; print('torch' in sys.modules)"],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert probe.stdout.strip() == "False", probe.stderr


def test_a_bad_value_answers_before_torch_loads(tmp_path: Path) -> None:
    """The schema's range checks run before the training modules import torch and torchrl, so a
    bad value on the command line answers at once (and leaves no run folder behind)."""
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
    }
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "hermpdqn.train", "optim.tau=2",
         "logger=none", f"hydra.run.dir={run_dir}"],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr[-2000:]
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert errors == [errors[0]] and "optim.tau=2" in errors[0]
    imported = {ln.rsplit("|", 1)[-1].strip() for ln in proc.stderr.splitlines() if "|" in ln}
    assert "hermpdqn.app.config" in imported and "torch" not in imported
    assert not run_dir.exists()
