"""Learning-rate schedules over episodes: hand-computed factors, what they write, and resume."""

from __future__ import annotations

import math

import pytest
import torch

from hermpdqn.objectives.lr_schedule import EpisodeLRSchedule


def _optims() -> list[torch.optim.Optimizer]:
    w = torch.nn.Parameter(torch.zeros(3))
    v = torch.nn.Parameter(torch.zeros(2))
    return [torch.optim.Adam([w], lr=1e-3), torch.optim.Adam([v], lr=1e-2)]


@pytest.mark.parametrize(
    ("kind", "episode", "expected"),
    [
        ("constant", 0, 1.0),
        ("constant", 2000, 1.0),
        ("linear", 0, 1.0),
        ("linear", 500, 1.0 - 0.9 * 0.25),  # 0.775
        ("linear", 2000, 0.1),
        ("linear", 5000, 0.1),  # past the budget it stays at the final fraction
        ("cosine", 0, 1.0),
        ("cosine", 1000, 0.1 + 0.9 * 0.5),  # half way: mean of 1 and f
        ("cosine", 500, 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 4))),
        ("cosine", 2000, 0.1),
    ],
)
def test_factor_is_the_hand_computed_one(kind: str, episode: int, expected: float) -> None:
    schedule = EpisodeLRSchedule(_optims(), kind, total_episodes=2000, final_fraction=0.1)
    assert schedule.factor(episode) == pytest.approx(expected, abs=1e-12)


def test_set_episode_scales_every_group_from_its_own_base() -> None:
    optims = _optims()
    schedule = EpisodeLRSchedule(optims, "linear", total_episodes=10, final_fraction=0.0)
    assert schedule.set_episode(5) == pytest.approx(0.5)
    assert optims[0].param_groups[0]["lr"] == pytest.approx(5e-4)
    assert optims[1].param_groups[0]["lr"] == pytest.approx(5e-3)
    # From the base, not compounding on the current value, so going back restores it.
    schedule.set_episode(9)
    schedule.set_episode(0)
    assert optims[1].param_groups[0]["lr"] == pytest.approx(1e-2)


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"kind": "step"}, "'step' is not one of constant, linear, cosine"),
        ({"total_episodes": 0}, "total_episodes must be a positive integer, got 0"),
        ({"final_fraction": -0.5}, "final_fraction must be in [0, 1], got -0.5"),
    ],
)
def test_bad_arguments_are_named(kwargs: dict, fragment: str) -> None:
    args = {"kind": "linear", "total_episodes": 10, "final_fraction": 0.1, **kwargs}
    with pytest.raises(ValueError) as err:
        EpisodeLRSchedule(_optims(), args.pop("kind"), **args)
    assert fragment in str(err.value)
