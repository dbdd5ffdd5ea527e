"""The gymnasium facade: registration, checker, GoalEnv convention, same dynamics as the batched env."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict

import hermpdqn  # noqa: F401 - registers the ids
from hermpdqn.envs import DirectNavigationEnv, RelayNavigationEnv

IDS = ["hermpdqn/DirectNavigation-v0", "hermpdqn/RelayNavigation-v0"]
FUTURE_WORK_IDS = [
    "hermpdqn/MultiRelayNavigation-v0",
    "hermpdqn/DirectObstacleNavigation-v0",
    "hermpdqn/RelayObstacleNavigation-v0",
]


@pytest.mark.parametrize("env_id", IDS + FUTURE_WORK_IDS)
def test_gymnasium_checker(env_id: str) -> None:
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # infinite Box bounds are intended
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize(
    ("env_id", "k", "obs_dim"),
    [
        (IDS[0], 2, 6),
        (IDS[1], 3, 7),
        (FUTURE_WORK_IDS[0], 3, 9),  # + one-hot of 2 pairs
        (FUTURE_WORK_IDS[1], 2, 15),  # + 3 zones x (dx, dy, r)
        (FUTURE_WORK_IDS[2], 3, 16),
    ],
)
def test_spaces_and_goal_env_convention(env_id: str, k: int, obs_dim: int) -> None:
    env = gym.make(env_id)
    assert env.action_space["action_type"].n == k
    assert env.action_space["action_params"].shape == (2,)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    assert obs["observation"].shape == (obs_dim,) and obs["observation"].dtype == np.float32
    assert info["is_success"] is False
    _, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert reward in (0.0, -1.0) and isinstance(terminated, bool) and isinstance(truncated, bool)
    # GoalEnv: compute_reward agrees with the step reward and works on batches
    a = np.zeros((4, 2), dtype=np.float32)
    d = np.array([[0.0, 0.0], [0.05, 0.0], [0.2, 0.0], [0.0, 0.3]], dtype=np.float32)
    r = env.unwrapped.compute_reward(a, d, None)
    assert r.shape == (4,) and r.tolist() == [0.0, 0.0, -1.0, -1.0]


def test_same_dynamics_as_the_batched_env() -> None:
    genv = gym.make(IDS[1], goal_switching=False, max_steps=30)
    obs, _ = genv.reset(seed=7)
    ref = RelayNavigationEnv(1, goal_switching=False, max_steps=30, seed=7)
    td = ref.reset()
    np.testing.assert_array_equal(obs["observation"], td["observation"][0].numpy())
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = {
            "action_type": int(rng.integers(3)),
            "action_params": rng.uniform(-1, 1, 2).astype(np.float32),
        }
        obs, reward, terminated, truncated, _ = genv.step(a)
        nxt = ref.step(
            TensorDict(
                {
                    "action": {
                        "action_type": torch.tensor([a["action_type"]]),
                        "action_params": torch.from_numpy(a["action_params"]).unsqueeze(0),
                    }
                },
                batch_size=[1],
            )
        )["next"]
        np.testing.assert_array_equal(obs["achieved_goal"], nxt["achieved_goal"][0].numpy())
        assert reward == nxt["reward"].item()
        if terminated or truncated:
            break
    assert truncated or terminated


def test_time_limit_truncates_and_render() -> None:
    env = gym.make(IDS[0], render_mode="rgb_array", max_steps=3)
    env.reset(seed=1)
    flags = [
        env.step({"action_type": 1, "action_params": np.zeros(2, np.float32)})[3] for _ in range(3)
    ]
    assert flags == [False, False, True]
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0


def test_bad_actions() -> None:
    env = gym.make(IDS[0]).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="out of range"):
        env.step({"action_type": 2, "action_params": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="NaN"):
        env.step({"action_type": 0, "action_params": np.array([np.nan, 0], np.float32)})
    with pytest.raises(ValueError, match="shape"):
        env.step({"action_type": 0, "action_params": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match="dict"):
        env.step((0, np.zeros(2, np.float32)))
    assert DirectNavigationEnv.num_actions == 2


@pytest.mark.parametrize("env_id", ["hermpdqn/DirectNavigation-v0", "hermpdqn/RelayNavigation-v0"])
def test_gymnasium_make_reaches_compute_reward_and_passes_the_checker(env_id: str) -> None:
    """GoalEnv code calls ``env.compute_reward`` on what ``gymnasium.make`` returns; gymnasium's
    wrappers do not forward it, so the ids register the env unwrapped, and it still passes
    gymnasium's own checker and refuses a step before reset."""
    import gymnasium
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(env_id)
    obs, _ = env.reset(seed=0)
    reached = env.compute_reward(obs["desired_goal"], obs["desired_goal"], {})
    missed = env.compute_reward(obs["desired_goal"] + 1.0, obs["desired_goal"], {})
    assert float(reached) == 0.0 and float(missed) == -1.0
    assert env.get_wrapper_attr("compute_reward") == env.compute_reward
    fresh = gymnasium.make(env_id)
    with pytest.raises(RuntimeError, match="reset"):
        fresh.step(fresh.action_space.sample())
    check_env(gymnasium.make(env_id), skip_render_check=True)


@pytest.mark.parametrize("env_id", ["hermpdqn/DirectNavigation-v0", "hermpdqn/RelayNavigation-v0"])
def test_stable_baselines3_check_env_passes_on_gymnasium_make(env_id: str) -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sb3_checker.check_env(gym.make(env_id))


def test_future_work_ids_build_their_tasks_and_render_the_zones() -> None:
    multi = gym.make("hermpdqn/MultiRelayNavigation-v0", pairs=3).unwrapped
    assert multi.env.pairs == 3 and multi.env.max_steps == 300
    zoned = gym.make("hermpdqn/RelayObstacleNavigation-v0", render_mode="rgb_array").unwrapped
    assert zoned.env.obstacles == 3
    _, info = zoned.reset(seed=0)
    assert info["obstacles"].shape == (3, 3) and info["collided"] is False
    frame = zoned.render()
    assert frame.ndim == 3 and frame.shape[-1] == 3
