"""FusedPDQNPolicy (the acting hot path) gives exactly make_policy's actions."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hermpdqn import keys
from hermpdqn.modules import FusedPDQNPolicy, PDQNExploration, make_actor, make_policy, make_qnet


def _batch(n: int, obs_dim: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            keys.OBSERVATION: torch.randn(n, obs_dim, generator=g),
            keys.ACHIEVED_GOAL: torch.rand(n, 2, generator=g) * 2 - 1,
            keys.DESIRED_GOAL: torch.rand(n, 2, generator=g) * 2 - 1,
        },
        batch_size=[n],
    )


@pytest.mark.parametrize("kind", ["multipass", "singlepass"])
@pytest.mark.parametrize("slots", [((0,), (1,)), ((0,), (1,), ())])
def test_fused_equals_composed(kind: str, slots: tuple[tuple[int, ...], ...]) -> None:
    torch.manual_seed(0)
    obs_dim = 7
    actor = make_actor(obs_dim, hidden_sizes=[32, 16])
    # An actor whose raw outputs leave [-1, 1], so that the clamp matters.
    with torch.no_grad():
        actor.module.out.bias.fill_(1.5) if hasattr(actor.module, "out") else None
    qnet = make_qnet(obs_dim, slots, kind=kind, hidden_sizes=[32, 16])
    composed, fused = make_policy(actor, qnet), FusedPDQNPolicy(actor, qnet)
    td = _batch(256, obs_dim, 1)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = composed(td.clone()), fused(td.clone())
    assert torch.equal(a[keys.ACTION_TYPE], b[keys.ACTION_TYPE])
    assert torch.equal(a[keys.ACTION_PARAMS], b[keys.ACTION_PARAMS])
    assert b[keys.ACTION_PARAMS].abs().max() <= 1.0
    assert len(set(b[keys.ACTION_TYPE].tolist())) > 1, "the check should see several actions"


def test_fused_exploration_draws_like_composed() -> None:
    torch.manual_seed(0)
    actor, qnet = make_actor(5, hidden_sizes=[16]), make_qnet(5, ((0,), (1,)), hidden_sizes=[16])
    ex_a = PDQNExploration(2, eps_init=0.5, eps_end=0.5, eps_decay_episodes=0, seed=3)
    ex_b = PDQNExploration(2, eps_init=0.5, eps_end=0.5, eps_decay_episodes=0, seed=3)
    composed = make_policy(actor, qnet, exploration=ex_a)
    fused = FusedPDQNPolicy(actor, qnet, exploration=ex_b)
    td = _batch(512, 5, 2)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        a, b = composed(td.clone()), fused(td.clone())
    assert torch.equal(a[keys.ACTION_TYPE], b[keys.ACTION_TYPE])
    assert torch.equal(a[keys.ACTION_PARAMS], b[keys.ACTION_PARAMS])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = FusedPDQNPolicy(actor, qnet)(td.clone())
    explored = (b[keys.ACTION_PARAMS] != greedy[keys.ACTION_PARAMS]).any(-1).float().mean()
    assert 0.3 < float(explored) < 0.7  # ε = 0.5 of the rows were randomised
