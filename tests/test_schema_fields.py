"""Every key of the training schema, with what it allows: the written rule (config.ALLOWED) for
each field, and a refused value for each rule that is more than a type."""

from __future__ import annotations

import dataclasses
import math
import typing

import pytest
from omegaconf import OmegaConf
from omegaconf.errors import ValidationError

from hermpdqn.api import compose_config
from hermpdqn.app.config import ALLOWED, MAX_SEED, ConfigError, TrainConfig, validate
from tests.cli import TINY, run_cli

# Values each rule refuses (besides values of the wrong type, which Hydra refuses while composing).
BAD: dict[str, list[typing.Any]] = {
    "algo": ["a/b", ""],
    "seed": [-1, MAX_SEED + 1],
    "episodes": [0],
    "eval_episodes": [-1],
    "num_envs": [0],
    "steps_per_batch": [0],
    "device": ["tpu"],
    "num_threads": [0],
    "mkl_avx512": ["on", 1],
    "log_interval_episodes": [0],
    "draw": ["a b", "x/y"],
    "env.name": ["mars"],
    "env.preset": ["a b"],
    "env.max_steps": [0],
    "env.eval_max_steps": [0],
    "env.pairs": [0, 5, 3],  # 3: on the direct task, which has no pairs
    "env.obstacles": [-1, 9],
    "agent.hidden_sizes": [[], [64, 0]],
    "agent.param_bounds": ["clip"],
    "agent.zone_features": [True],  # on the direct task, which has no zones
    "loss.gamma": [1.0, -0.1],
    "loss.loss_function": ["l1"],
    "optim.lr_qvalue": [0.0, -1.0, math.inf],
    "optim.lr_actor": [0.0],
    "optim.max_grad_norm": [-1.0, math.nan],
    "optim.tau": [0.0, 1.5],
    "optim.batch_size": [0],
    "optim.updates_per_episode": [-1],
    "optim.updates_multiplier": [0],
    "optim.learning_starts": [-1],
    "optim.lr_schedule": ["step"],
    "optim.lr_final_fraction": [1.5],
    "optim.matmul_precision": ["float16"],
    "optim.matmul_library": ["mkl"],
    "optim.steps_per_call": [0],
    "replay.capacity": [0, 16],  # below any batch size the tests use
    "replay.strategy": ["past"],
    "replay.k": [-1],
    "replay.gsm_subgoal": ["touch"],
    "replay.delivery_bootstrap": ["some", "all", "none"],  # all, none: on the direct task
    "replay.hindsight_zones_placement": ["ahead"],
    "replay.hindsight_zones": [-0.1, 1.5, 0.5],  # 0.5: on the direct task, which has no zones
    "exploration.eps_initial": [1.5],
    "exploration.eps_final": [-0.1],
    "exploration.eps_decay_episodes": [0],
    "exploration.param_noise": ["pink"],
    "exploration.noise_sigma": [-1.0],
    "eval.interval_episodes": [-1],
    "eval.episodes": [0],
    "eval.seed": [-1],
    "eval.num_envs": [0],
    "eval.networks": ["best"],
    "eval.average_tau": [0.0],
    "logger.backend": ["tensorboard"],
    "logger.mode": ["cloud"],
    "logger.project": ["my project"],
    "experiment.name": ["a/b"],
    "experiment.compare_to": ["../paper"],
    "experiment.plan": [["hermpdqn"], ["hermpdqn@"]],
    "checkpoint.interval_episodes": [-1],
}
# Checked when the run starts, against the machine or the file system (tests elsewhere).
AT_START = {
    "agent.qnet": "test_a_class_that_does_not_import_is_one_line",
    "agent.actor": "test_a_class_that_does_not_import_is_one_line",
    "loss._target_": "test_a_class_that_does_not_import_is_one_line",
    "replay._target_": "test_a_class_that_does_not_import_is_one_line",
    "resume": "test_bad_files.py",
}
# Any value of the key's type is allowed (true/false, null, or free text).
TYPE_ONLY = {
    "progress", "overwrite", "saved_graphs", "agent.layer_norm", "env.out_of_bounds_terminates", "env.negative_acceleration",
    "env.catch_far_hovers", "env.goal_switching", "replay.failures_under_every_goal", "loss.clamp_target", "loss.absorbing_failure",
    "optim.updates_from_length", "optim.compile_update", "replay.sample_loss_keys_only",
    "logger.group", "logger.name", "experiment.label", "checkpoint.keep_buffer",
}  # fmt: skip


def _leaf_keys(cls: type, prefix: str = "") -> list[str]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out += _leaf_keys(hints[f.name], f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


def test_every_field_has_its_rule_written_down() -> None:
    keys = _leaf_keys(TrainConfig)
    assert sorted(ALLOWED) == sorted(keys)
    assert sorted([*BAD, *AT_START, *TYPE_ONLY]) == sorted(keys)


@pytest.mark.parametrize(
    ("key", "value"), [(k, v) for k, values in BAD.items() for v in values], ids=str
)
def test_each_rule_refuses_its_bad_values(key: str, value: typing.Any) -> None:
    cfg = compose_config(env="direct", algo="hermpdqn", overrides=["logger=none"])
    OmegaConf.update(cfg, key, value, merge=False)
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    assert str(err.value).startswith(f"invalid config value {key}={value!r}: {ALLOWED[key]}")


@pytest.mark.parametrize("key", sorted(TYPE_ONLY))
def test_type_only_keys_refuse_another_type(key: str) -> None:
    cfg = compose_config(env="direct", algo="hermpdqn", overrides=["logger=none"])
    with pytest.raises(ValidationError):
        OmegaConf.update(cfg, key, [1, 2], merge=False)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("loss._target_=foo.Bar", "loss._target_"),
        ("agent.qnet._target_=hermpdqn.modules.Nope", "agent.qnet._target_"),
        ("replay._target_=hermpdqn.keys", "replay._target_"),
    ],
)
def test_a_class_that_does_not_import_is_one_line(override: str, key: str, tmp_path) -> None:
    """Every key through the check the run makes before building anything; the first through
    the real CLI too (the same ConfigError becomes its one line)."""
    from hermpdqn.app.factory import check_classes

    with pytest.raises(ConfigError, match="must name an importable class") as err:
        check_classes(validate(compose_config(overrides=[*TINY, override])))
    assert str(err.value).startswith(f"invalid config value {key}=")
    if key != "loss._target_":
        return
    run_dir = tmp_path / "run"
    proc = run_cli("hermpdqn.train", *TINY, override, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(errors) == 1, proc.stderr
    assert errors[0].startswith(f"error: invalid config value {key}=")
    assert "must name an importable class" in errors[0]
    assert not (run_dir / "metrics.jsonl").exists()


@pytest.mark.parametrize(
    "override", ["seed=-1", "optim.tau=2", "eval.networks=best", "experiment.name=a/b"]
)
def test_cli_bad_values_are_one_line_and_write_nothing(override: str, tmp_path) -> None:
    run_dir = tmp_path / "run"
    proc = run_cli("hermpdqn.train", *TINY, override, f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert proc.returncode == 2
    errors = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(errors) == 1 and errors[0].startswith("error: invalid config value"), proc.stderr
    assert not run_dir.exists()  # not even Hydra's own files of the refused run
