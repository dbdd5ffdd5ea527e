"""PDQNPolicy, the one greedy policy: Figure 4's chain, computed by hand, and its exploration."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hermpdqn import keys
from hermpdqn.modules import (
    GoalFeatures,
    PDQNExploration,
    PDQNPolicy,
    goal_features,
    make_actor,
    make_qnet,
)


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
def test_greedy_action_is_the_argmax_over_clamped_parameters(
    kind: str, slots: tuple[tuple[int, ...], ...]
) -> None:
    torch.manual_seed(0)
    obs_dim = 7
    actor = make_actor(obs_dim, hidden_sizes=[32, 16])
    # An actor whose raw outputs leave [-1, 1], so that the clamp matters.
    with torch.no_grad():
        actor.module.out.bias.fill_(1.5)
    qnet = make_qnet(obs_dim, slots, kind=kind, hidden_sizes=[32, 16])
    td = _batch(256, obs_dim, 1)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = PDQNPolicy(actor, qnet)(td.clone())
        features = goal_features(
            td[keys.OBSERVATION], td[keys.ACHIEVED_GOAL], td[keys.DESIRED_GOAL]
        )
        raw = actor.module(features)
        params = raw.clamp(-1.0, 1.0)
        best = qnet.module(features, params).argmax(-1)
    assert raw.abs().max() > 1.0, "the check should see parameters beyond the bounds"
    assert torch.equal(out[keys.ACTION_PARAMS], params)
    assert torch.equal(out[keys.ACTION_TYPE], best)
    assert len(set(best.tolist())) > 1, "the check should see several actions"
    # the values it maximises, at the clamped parameters, as a diagnostic of its own
    values = PDQNPolicy(actor, qnet).action_values(td.clone())
    assert torch.equal(values, qnet.module(features, params))


def test_a_goal_features_module_replaces_the_built_in_features() -> None:
    torch.manual_seed(0)
    actor, qnet = make_actor(5, hidden_sizes=[16]), make_qnet(5, ((0,), (1,)), hidden_sizes=[16])
    td = _batch(64, 5, 4)
    with torch.no_grad():
        built_in = PDQNPolicy(actor, qnet)(td.clone())
        module = PDQNPolicy(actor, qnet, goal_features=GoalFeatures())(td.clone())
    assert torch.equal(built_in[keys.ACTION_TYPE], module[keys.ACTION_TYPE])
    assert torch.equal(built_in[keys.ACTION_PARAMS], module[keys.ACTION_PARAMS])

    class Blind(GoalFeatures):
        """Features with the desired goal zeroed: a policy that ignores where it is sent."""

        def forward(self, tensordict):  # type: ignore[override]
            td = tensordict.clone(False)
            td.set(keys.DESIRED_GOAL, torch.zeros_like(td.get(keys.DESIRED_GOAL)))
            return super().forward(td).select(*tensordict.keys(), keys.GOAL_FEATURES)

    with torch.no_grad():
        blind = PDQNPolicy(actor, qnet, goal_features=Blind())(td.clone())
        moved = td.clone()
        moved.set(keys.DESIRED_GOAL, -moved.get(keys.DESIRED_GOAL))
        blind_moved = PDQNPolicy(actor, qnet, goal_features=Blind())(moved)
    assert torch.equal(blind[keys.ACTION_PARAMS], blind_moved[keys.ACTION_PARAMS])
    assert not torch.equal(blind[keys.ACTION_PARAMS], built_in[keys.ACTION_PARAMS])


def test_exploration_randomises_epsilon_of_the_rows_reproducibly() -> None:
    torch.manual_seed(0)
    actor, qnet = make_actor(5, hidden_sizes=[16]), make_qnet(5, ((0,), (1,)), hidden_sizes=[16])
    td = _batch(512, 5, 2)
    runs = []
    for _ in range(2):
        ex = PDQNExploration(2, eps_init=0.5, eps_end=0.5, eps_decay_episodes=0, seed=3)
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            runs.append(PDQNPolicy(actor, qnet, exploration=ex)(td.clone()))
    assert torch.equal(runs[0][keys.ACTION_TYPE], runs[1][keys.ACTION_TYPE])
    assert torch.equal(runs[0][keys.ACTION_PARAMS], runs[1][keys.ACTION_PARAMS])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        greedy = PDQNPolicy(actor, qnet)(td.clone())
    explored = (runs[0][keys.ACTION_PARAMS] != greedy[keys.ACTION_PARAMS]).any(-1).float().mean()
    assert 0.3 < float(explored) < 0.7  # ε = 0.5 of the rows were randomised
