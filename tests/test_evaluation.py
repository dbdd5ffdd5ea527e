"""The greedy evaluation protocol: how episodes end (success, failed terminal, timeout)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from hermpdqn import keys
from hermpdqn.app import factory
from hermpdqn.app.config import register_configs, validate
from hermpdqn.app.evaluation import EVAL_KEYS, evaluate_policy

ROOT = Path(__file__).resolve().parent.parent


class ConstantPolicy(TensorDictModuleBase):
    """The same discrete action and parameters at every step."""

    def __init__(self, action: int, param: float, param_dim: int) -> None:
        super().__init__()
        self.in_keys = [keys.OBSERVATION]
        self.out_keys = [keys.ACTION_TYPE, keys.ACTION_PARAMS]
        self.action, self.param, self.param_dim = action, param, param_dim

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        n = td.batch_size
        td.set(keys.ACTION_TYPE, torch.full(n, self.action, dtype=torch.long))
        td.set(keys.ACTION_PARAMS, torch.full((*n, self.param_dim), self.param))
        return td


def _evaluate(action: int, param: float) -> dict:
    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = validate(compose("config", overrides=["env=direct", "logger=none"]))

    def make(n: int):
        return factory.make_env(cfg, num_envs=n, training=False)

    policy = ConstantPolicy(action, param, make(1).param_dim)
    return evaluate_policy(policy, make, episodes=200, seed=cfg.eval.seed, num_envs=100)


@pytest.mark.parametrize(
    ("action", "param", "mostly"),
    [
        # Full throttle straight ahead: the UAV leaves the arena unless the goal is on its line
        # (measured: 94 % out of bounds, 6 % successes).
        (0, 1.0, "failure_rate"),
        # Turning on the spot: it stays inside and runs into the 100-step horizon.
        (1, 0.0, "timeout_rate"),
    ],
)
def test_outcomes_partition_the_episodes(action: int, param: float, mostly: str) -> None:
    ev = _evaluate(action, param)
    assert set(ev) == set(EVAL_KEYS)
    assert ev["success_rate"] + ev["failure_rate"] + ev["timeout_rate"] == pytest.approx(1.0)
    assert ev[mostly] >= 0.9
    other = "timeout_rate" if mostly == "failure_rate" else "failure_rate"
    assert ev[other] == 0.0
    if mostly == "timeout_rate":  # timed-out episodes last the whole horizon
        assert ev["mean_length"] >= 0.9 * 100


def test_target_policy_acts_with_a_snapshot_of_the_target_weights() -> None:
    """greedy_policy("target") carries the loss's target weights (not the online ones), as a copy
    that later soft updates do not move; "online" is the live policy itself."""
    from hermpdqn.app.agent import Agent

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = validate(compose("config", overrides=["env=relay", "logger=none"]))
    env = factory.make_env(cfg, num_envs=4, training=True)
    agent = Agent.from_config(cfg, env)
    assert agent.greedy_policy("online") is agent.policy
    with torch.no_grad():  # make the targets differ from the online weights
        for p in agent.loss.target_qvalue_network_params.values(True, True):
            p.add_(torch.randn_like(p))
    policy = agent.greedy_policy("target")
    target = agent.loss.target_qvalue_network_params.flatten_keys(".")
    for name, w in policy.qnet_net.named_parameters():
        assert torch.equal(w, target[f"module.{name}"]), name
        online = dict(agent.qnet.module.named_parameters())[name]
        assert not torch.equal(w, online), name
    # A snapshot: moving the targets afterwards leaves the policy's weights alone.
    before = {n: w.clone() for n, w in policy.qnet_net.named_parameters()}
    with torch.no_grad():
        for p in agent.loss.target_qvalue_network_params.values(True, True):
            p.mul_(0.5)
    assert all(torch.equal(w, before[n]) for n, w in policy.qnet_net.named_parameters())
    # It acts: same greedy interface as the online policy.
    td = policy(env.reset())
    assert td[keys.ACTION_TYPE].shape == (4,)


def test_scores_equal_per_episode_values_with_a_partial_last_round() -> None:
    """37 episodes in rounds of 10: the last round runs 7 more envs than it scores; the running
    totals equal the means over the first 37 episodes' own values, computed here from the same
    rollouts."""
    from hermpdqn.app.evaluation import evaluation_rollouts, first_episode_steps

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = validate(compose("config", overrides=["env=direct", "logger=none"]))

    def make(n: int):
        return factory.make_env(cfg, num_envs=n, training=False)

    policy = ConstantPolicy(0, 0.6, make(1).param_dim)
    ev = evaluate_policy(policy, make, episodes=37, seed=5, num_envs=10)
    won, ret, length = [], [], []
    for r in evaluation_rollouts(policy, make, episodes=37, seed=5, num_envs=10):
        before = first_episode_steps(r["next", keys.DONE].squeeze(-1))
        won.append((r["next", keys.SUCCESS].squeeze(-1) & before).any(-1))
        ret.append((r["next", keys.REWARD].squeeze(-1) * before).sum(-1))
        length.append(before.sum(-1))
    won_t, ret_t, len_t = (torch.cat(x)[:37].double() for x in (won, ret, length))
    assert len(torch.cat(won)) == 40
    assert 0 < ev["success_rate"] < 1  # a case where the truncation matters
    assert ev["success_rate"] == float(won_t.mean())
    assert ev["mean_reward"] == float(ret_t.mean())
    assert ev["mean_length"] == float(len_t.mean())


def test_failures_by_stage_hand_case(monkeypatch) -> None:
    """Four relay episodes of at most 3 steps: one success, a failed terminal before the catch,
    one after it, and a time-out after it: the stage shares are those of the failures."""
    from tensordict import TensorDict

    from hermpdqn.app import evaluation

    def flags(rows: list[list[int]]) -> torch.Tensor:
        return torch.tensor(rows, dtype=torch.bool).unsqueeze(-1)

    carrying = torch.tensor([[0, 1, 1], [0, 0, 0], [0, 1, 1], [1, 1, 1]]).unsqueeze(-1)
    done = flags([[0, 1, 0], [1, 0, 0], [0, 0, 1], [0, 0, 1]])
    rollout = TensorDict(
        {
            "state": {"carrying": carrying.bool()},
            "next": {
                "state": {"carrying": carrying.bool()},
                keys.DONE: done,
                keys.TERMINATED: flags([[0, 1, 0], [1, 0, 0], [0, 0, 1], [0, 0, 0]]),
                keys.SUCCESS: flags([[0, 1, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]),
                keys.REWARD: torch.zeros(4, 3, 1),
            },
        },
        batch_size=[4, 3],
    )
    monkeypatch.setattr(evaluation, "evaluation_rollouts", lambda *a, **k: iter([rollout]))
    ev = evaluation.evaluate_policy(
        None, None, episodes=4, seed=0, num_envs=4, stage_key=("state", "carrying")
    )
    assert ev["success_rate"] == 0.25 and ev["failure_rate"] == 0.5 and ev["timeout_rate"] == 0.25
    assert ev[evaluation.STAGE_BREAKDOWN_KEY] == {"0": 0.25, "1": 0.5}
    assert sum(ev[evaluation.STAGE_BREAKDOWN_KEY].values()) == pytest.approx(
        ev["failure_rate"] + ev["timeout_rate"]
    )
    assert "stage 0 0.250" in evaluation.describe_evaluation(ev)
    # the breakdown reads the stage where the key says, whatever its name; without a key (and
    # no env whose stage_key it could read) there is none
    renamed = rollout.rename_key_(("state", "carrying"), ("state", "phase"))
    renamed.rename_key_(("next", "state", "carrying"), ("next", "state", "phase"))
    ev = evaluation.evaluate_policy(
        None, None, episodes=4, seed=0, num_envs=4, stage_key=("state", "phase")
    )
    assert ev[evaluation.STAGE_BREAKDOWN_KEY] == {"0": 0.25, "1": 0.5}
    ev = evaluation.evaluate_policy(None, None, episodes=4, seed=0, num_envs=4)
    assert evaluation.STAGE_BREAKDOWN_KEY not in ev


def test_failures_by_stage_of_a_real_relay_evaluation_add_up() -> None:
    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = validate(compose("config", overrides=["env=relay", "logger=none"]))

    def make(n: int):
        return factory.make_env(cfg, num_envs=n, training=False)

    ev = evaluate_policy(ConstantPolicy(0, 1.0, make(1).param_dim), make, episodes=50, seed=3)
    shares = ev["failures_by_stage"]
    assert set(shares) <= {"0", "1"} and shares
    assert sum(shares.values()) == pytest.approx(1.0 - ev["success_rate"])


def test_every_round_starts_from_the_same_states_whatever_the_policy() -> None:
    """Full throttle ends episodes at different steps, turning on the spot ends every episode at
    the horizon. A round steps no environment past the end of its episode (torchrl's partial
    steps), so nothing the policy does changes what the environments draw: the start states of
    each round are the same for both policies, and differ between rounds."""
    from hermpdqn.app.evaluation import evaluation_rollouts

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = validate(compose("config", overrides=["env=direct", "logger=none"]))

    def make(n: int):
        return factory.make_env(cfg, num_envs=n, training=False)

    param_dim = make(1).param_dim
    starts = {}
    for name, policy in (
        ("throttle", ConstantPolicy(0, 1.0, param_dim)),
        ("turn", ConstantPolicy(1, 0.0, param_dim)),
    ):
        rounds = list(evaluation_rollouts(policy, make, episodes=30, seed=5, num_envs=10))
        lengths = {int(r.shape[-1]) for r in rounds}
        starts[name] = [r[:, 0][keys.OBSERVATION] for r in rounds]
        if name == "throttle":
            first_done = rounds[0]["next", keys.DONE].squeeze(-1).float().argmax(-1)
            assert len(set(first_done.tolist())) > 1  # some envs finish before others
        else:
            assert lengths == {cfg.env.eval_max_steps}
    for a, b in zip(starts["throttle"], starts["turn"], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.equal(starts["turn"][0], starts["turn"][1])
