"""Pictures: arena / target / supply / trajectories to PNG (paper Figs 1, 2, 7)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hermpdqn.envs import DirectNavigationEnv, RelayNavigationEnv
from hermpdqn.plotting import (
    Episode,
    episode_from_rollout,
    mean_band,
    plot_episodes,
    plot_seed_bands,
    render_frame,
)


@pytest.mark.parametrize("env_cls", [DirectNavigationEnv, RelayNavigationEnv])
def test_rollout_to_png(env_cls: type, tmp_path: Path) -> None:
    env = env_cls(3, max_steps=40, seed=0)
    data = env.rollout(60, break_when_any_done=False)
    episodes = [episode_from_rollout(data, env_index=i) for i in range(3)]
    ep = episodes[0]
    length = int(data[0]["next", "done"].reshape(-1).nonzero()[0, 0]) + 1
    assert ep.positions.shape == (length + 1, 2)
    np.testing.assert_array_equal(ep.positions[0], data[0, 0]["state", "position"].numpy())
    assert (ep.supply is not None) == (env_cls is RelayNavigationEnv)
    out = plot_episodes(tmp_path / "fig" / "traj.png", episodes, title="test")
    assert (
        out.exists() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000
    )


def test_second_episode_and_errors(tmp_path: Path) -> None:
    env = DirectNavigationEnv(1, max_steps=5, seed=0)
    data = env.rollout(12, break_when_any_done=False)
    second = episode_from_rollout(data, episode=1)
    np.testing.assert_array_equal(second.positions[0], data[0, 5]["state", "position"].numpy())
    with pytest.raises(ValueError, match="episode 9"):
        episode_from_rollout(data, episode=9)
    with pytest.raises(ValueError, match="at least one"):
        plot_episodes(tmp_path / "x.png", [])


def test_render_frame_is_rgb() -> None:
    frame = render_frame([0.2, 0.3], [-0.5, 0.1], 0.7, supply=[0.0, 0.0], trail=[[-0.6, 0.0]])
    assert frame.shape == (320, 320, 3) and frame.dtype == np.uint8 and frame.std() > 0
    ep = Episode(positions=np.zeros((2, 2)), target=np.zeros(2))
    assert ep.success is False


def test_training_curve_draws_both_networks_evaluations(tmp_path: Path, monkeypatch) -> None:
    """Runs of today's code log eval/success_rate_{online,target}: both are drawn, the plain
    eval/success_rate only for runs that lack them."""
    from matplotlib.axes import Axes

    from hermpdqn.plotting import plot_training_curve

    labels: list[str] = []
    plot = Axes.plot

    def spy(self, *args, **kwargs):
        labels.append(kwargs.get("label"))
        return plot(self, *args, **kwargs)

    monkeypatch.setattr(Axes, "plot", spy)
    new = [
        {"episode": 10, "train/success_rate_10": 0.1, "train/success_rate_100": 0.1},
        {"episode": 20, "eval/success_rate": 0.3, "eval/success_rate_online": 0.2,
         "eval/success_rate_target": 0.3},
    ]  # fmt: skip
    png = plot_training_curve(tmp_path / "a.png", new)
    assert png.stat().st_size > 1000
    assert labels == [
        "train/success_rate_10",
        "train/success_rate_100",
        "eval/success_rate_online",
        "eval/success_rate_target",
    ]
    labels.clear()
    old = [{"episode": 10, "train/success_rate_10": 0.1}, {"episode": 20, "eval/success_rate": 0.3}]
    plot_training_curve(tmp_path / "b.png", old)
    assert labels == ["train/success_rate_10", "eval/success_rate"]


def test_mean_band_interpolates_within_each_runs_range() -> None:
    a = (np.array([0.0, 10.0]), np.array([0.0, 1.0]))
    b = (np.array([0.0, 5.0]), np.array([1.0, 1.0]))
    mean, std = mean_band([a, b], np.array([0.0, 5.0, 10.0, 20.0]))
    assert mean[:3].tolist() == pytest.approx([0.5, 0.75, 1.0])  # at 10 only run a counts
    assert std[:3].tolist() == pytest.approx([0.5, 0.25, 0.0])
    assert np.isnan(mean[3])


def test_plot_seed_bands_writes_one_panel_per_curve_kind(tmp_path) -> None:
    a = (np.array([0.0, 10.0]), np.array([0.0, 1.0]))
    path = plot_seed_bands(
        tmp_path / "f.png", [("last 10", {"A": [a, a]}), ("so far", {"A": [a]})], episodes=10
    )
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*"))  # written atomically, nothing left beside it
