"""Hindsight no-fly zones (``replay.hindsight_zones``): counterfactual zones on the path flown."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from hermpdqn.app.config import ConfigError
from hermpdqn.data import HindsightReplayBuffer
from hermpdqn.data.zones import ZONE_RELABELLED, ZoneRelabeller
from hermpdqn.envs import DirectNavigationEnv, RelayNavigationEnv
from hermpdqn.envs.base import OBSTACLE_RADIUS_RANGE, segment_hits_circle, zone_features


def _rows(p0, p1, zones, goal=(-0.8, -0.8)) -> TensorDict:
    """Hand-built transitions of a direct task with M zones (observation: 6 + 3·M features)."""
    b = len(p0)
    p0, p1, zones = torch.tensor(p0), torch.tensor(p1), torch.tensor(zones)
    goal = torch.tensor([goal] * b)

    def obs(p):
        return torch.cat((torch.zeros(b, 6), zone_features(zones, p[:, 0], p[:, 1])), -1)

    false = torch.zeros(b, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": obs(p0),
            "desired_goal": goal,
            "state": {"position": p0, "obstacles": zones},
            "next": {
                "observation": obs(p1),
                "desired_goal": goal,
                "state": {"position": p1, "collided": false.clone()},
                "reward": -torch.ones(b, 1),
                "terminated": false.clone(),
                "truncated": torch.ones(b, 1, dtype=torch.bool),  # the last step of a time-out
                "done": torch.ones(b, 1, dtype=torch.bool),
                "success": false.clone(),
            },
        },
        batch_size=[b],
    )


def test_a_zone_on_the_future_position_hand_computed() -> None:
    """cover_max -> 0 and a fixed radius put the new zone exactly on p_j: row 0's step
    (0 -> 0.12) enters a zone of radius 0.1 at 0.2, row 1's (0 -> 0.05) stops 0.15 short of it,
    row 2 starts inside it (kept as it was)."""
    far = [[0.8, 0.8, 0.05]]
    batch = _rows(
        p0=[[0.0, 0.0], [0.0, 0.0], [0.15, 0.0]],
        p1=[[0.12, 0.0], [0.05, 0.0], [0.25, 0.0]],
        zones=[far, far, far],
    )
    before = batch.clone()
    zr = ZoneRelabeller(
        probability=1.0, num_zones=1, goal_clearance=0.1, cover_max=1e-9, radius_range=(0.1, 0.1)
    )
    future = torch.tensor([[0.2, 0.0], [0.2, 0.0], [0.2, 0.0]])
    mask = torch.ones(3, dtype=torch.bool)
    goals = (batch["desired_goal"], batch["next", "desired_goal"])
    g = torch.Generator().manual_seed(0)
    zr.relabel(batch, zr.path_zones(future, g), mask, goals, g)
    assert batch[ZONE_RELABELLED].squeeze(-1).tolist() == [True, True, False]
    torch.testing.assert_close(
        batch["state", "obstacles"][:2, 0], torch.tensor([[0.2, 0.0, 0.1]] * 2)
    )
    assert batch["next", "state", "collided"].squeeze(-1).tolist() == [True, False, False]
    assert batch["next", "terminated"].squeeze(-1).tolist() == [True, False, False]
    assert batch["next", "truncated"].squeeze(-1).tolist() == [False, True, True]
    assert batch["next", "done"].squeeze(-1).tolist() == [True, True, True]
    assert batch["next", "reward"].squeeze(-1).tolist() == [-1.0, -1.0, -1.0]
    # the zone block of both observations is the env's, for the new zone
    zones = batch["state", "obstacles"]
    for key, pos in (
        ("observation", ("state", "position")),
        (("next", "observation"), ("next", "state", "position")),
    ):
        p = batch[pos]
        torch.testing.assert_close(batch[key][:, 6:], zone_features(zones, p[:, 0], p[:, 1]))
    # the row that started inside is untouched
    for key in batch.keys(include_nested=True, leaves_only=True):
        if key != ZONE_RELABELLED:
            assert torch.equal(batch[key][2], before[key][2]), key


def test_no_zone_near_a_goal_and_none_on_a_real_collision() -> None:
    far = [[0.8, 0.8, 0.05]]
    batch = _rows(p0=[[0.0, 0.0]] * 2, p1=[[0.05, 0.0]] * 2, zones=[far, far], goal=(0.3, 0.0))
    batch["next", "state", "collided"][1] = True  # row 1 really entered a zone
    zr = ZoneRelabeller(
        probability=1.0, num_zones=1, goal_clearance=0.1, cover_max=1e-9, radius_range=(0.1, 0.1)
    )
    # row 0: a zone at 0.2 of radius 0.1 would come within 0.1 of the goal at 0.3
    future = torch.tensor([[0.2, 0.0], [0.6, 0.0]])
    goals = (batch["desired_goal"], batch["next", "desired_goal"])
    g = torch.Generator()
    zr.relabel(batch, zr.path_zones(future, g), torch.ones(2, dtype=torch.bool), goals, g)
    assert batch[ZONE_RELABELLED].squeeze(-1).tolist() == [False, False]


def _collect(env, steps: int, seed: int = 0) -> TensorDict:
    torch.manual_seed(seed)
    td = env.reset()
    out = []
    for _ in range(steps):
        step = env.step(td.update(env.full_action_spec.rand()))
        out.append(step.clone())
        td = env.maybe_reset(step_mdp(step))
    return torch.stack(out, 1)


@pytest.mark.parametrize("env_class", [DirectNavigationEnv, RelayNavigationEnv])
def test_sampled_zones_are_exact_counterfactual_transitions(env_class) -> None:
    """Over a buffer of real rollouts: every row's collision flag is the env's test over its step
    with its (possibly new) zones, its zone blocks are the env's, a collision is a terminal
    failure, the new zones keep the UAV at t outside and lie within cover_max·r of a position of
    the same episode reached at or after t + 1, and nothing is relabelled at probability 0."""
    env = env_class(32, obstacles=3, seed=0)
    gsm = bool(getattr(env, "goal_switching", False))
    extra = {"goal_switching": True, "stage_key": tuple(env.stage_key)} if gsm else {}
    buffer = HindsightReplayBuffer(
        capacity=20_000,
        compute_reward=env.compute_reward,
        hindsight_zones=1.0,
        obstacles=3,
        zone_clearance=0.1,
        seed=1,
        **extra,
    )
    buffer.extend_trajectories(_collect(env, 300))
    s = buffer.sample(4096)
    new = s[ZONE_RELABELLED].squeeze(-1)
    assert 0.05 < new.float().mean() < 1.0
    p0, p1, z = s["state", "position"], s["next", "state", "position"], s["state", "obstacles"]
    hit = segment_hits_circle(
        p0[:, :1], p0[:, 1:2], p1[:, :1], p1[:, 1:2], z[..., 0], z[..., 1], z[..., 2]
    )
    collided = s["next", "state", "collided"].squeeze(-1)
    assert torch.equal(hit.any(-1), collided)
    assert bool(collided[new].any()), "some counterfactual zones must be entered"
    m = 3 * 3
    torch.testing.assert_close(s["observation"][:, -m:], zone_features(z, p0[:, 0], p0[:, 1]))
    torch.testing.assert_close(
        s["next", "observation"][:, -m:], zone_features(z, p1[:, 0], p1[:, 1])
    )
    assert bool(s["next", "terminated"].squeeze(-1)[collided].all())
    assert not bool(s["next", "success"].squeeze(-1)[collided].any())
    assert not bool(s["next", "truncated"].squeeze(-1)[collided].any())
    # where each new zone is: compare with the zones the rows were stored with
    stored = buffer.storage.root
    index = s["index"]
    changed = (z != stored["state", "obstacles"].index_select(0, index)).any(-1)  # [B, M]
    assert torch.equal(changed.any(-1), new)
    assert bool((changed.sum(-1) <= 1).all()), "one zone per row"
    zone = z[changed]  # [n, 3]: the new zones
    rows = index[new]
    low, high = OBSTACLE_RADIUS_RANGE
    assert bool(((zone[:, 2] >= low) & (zone[:, 2] <= high)).all())
    assert bool(((zone[:, :2] - p0[new]).norm(dim=-1) > zone[:, 2]).all())
    sampler = buffer.episode_sampler
    episode, step = sampler.episode, sampler.step
    positions = stored["next", "state", "position"]
    for zone_i, row in zip(zone[:200], rows[:200], strict=False):
        later = (episode == episode[row]) & (step >= step[row])
        gap = (positions[later] - zone_i[:2]).norm(dim=-1).min()
        assert gap < 2.0 * zone_i[2] + 1e-6
    # at probability 0 (the default) the sample is the plain one
    plain = HindsightReplayBuffer(
        capacity=20_000, compute_reward=env.compute_reward, seed=1, **extra
    )
    plain.extend_trajectories(_collect(env, 50))
    assert ZONE_RELABELLED not in plain.sample(64).keys(include_nested=True)


def test_detour_zones_hand_computed() -> None:
    """A flight from (0, 0) to (1, 0) over (0.5, 0.3) bulges 0.3 from its chord: the zone at the
    chord's middle gets 0.9 of its clearance, capped at the range's top; a straight flight gets
    none."""
    zr = ZoneRelabeller(probability=1.0, num_zones=1, goal_clearance=0.1, placement="detour")
    start = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    bulge = [[0.5, 0.3], [1.0, 0.0], [1.0, 0.0]]
    straight = [[0.5, 0.0], [1.0, 0.0], [1.0, 0.0]]
    path = torch.tensor([bulge, straight])
    g = torch.Generator().manual_seed(1)
    zone, found = zr.detour_zones(start, path, g)
    assert found.tolist() == [True, False]
    u = zone[0, 0]  # the centre is (u, 0) with u in [0.25, 0.75]
    assert 0.25 <= u <= 0.75 and zone[0, 1] == 0.0

    # clearance: the distance from (u, 0) to the two segments of the bulging flight
    def seg(a, b, p):
        a, b, p = map(torch.tensor, (a, b, p))
        t = ((p - a) @ (b - a) / ((b - a) @ (b - a))).clamp(0, 1)
        return torch.linalg.vector_norm(p - (a + t * (b - a)))

    c = (float(u), 0.0)
    clearance = min(seg((0.0, 0.0), (0.5, 0.3), c), seg((0.5, 0.3), (1.0, 0.0), c))
    torch.testing.assert_close(zone[0, 2], torch.clamp(0.9 * clearance, max=0.15))
    # the flight never enters it
    pts = torch.tensor([[0.0, 0.0], *bulge])
    hit = segment_hits_circle(
        pts[:-1, 0], pts[:-1, 1], pts[1:, 0], pts[1:, 1], zone[0, 0], zone[0, 1], zone[0, 2]
    )
    assert not bool(hit.any())


def test_detour_zones_in_the_buffer_lie_across_the_line_to_a_goal_the_flight_avoided() -> None:
    env = DirectNavigationEnv(32, obstacles=3, seed=0)
    buffer = HindsightReplayBuffer(
        capacity=20_000,
        compute_reward=env.compute_reward,
        hindsight_zones=1.0,
        obstacles=3,
        zone_clearance=0.1,
        zone_placement="detour",
        seed=1,
    )
    buffer.extend_trajectories(_collect(env, 300))
    s = buffer.sample(4096)
    new = s[ZONE_RELABELLED].squeeze(-1)
    assert new.any()
    assert bool(s["hindsight", "relabelled"].squeeze(-1)[new].all()), "hindsight rows only"
    stored = buffer.storage.root
    index, goal_index = s["index"], s["hindsight", "goal_index"]
    changed = (s["state", "obstacles"] != stored["state", "obstacles"].index_select(0, index)).any(
        -1
    )
    assert torch.equal(changed.any(-1), new)
    zone = s["state", "obstacles"][changed]
    start, goal = s["state", "position"][new], s["desired_goal"][new]
    # across the straight line: the centre lies on the chord
    chord = goal - start
    cross = chord[:, 0] * (zone[:, 1] - start[:, 1]) - chord[:, 1] * (zone[:, 0] - start[:, 0])
    assert bool((cross.abs() < 1e-4).all())
    # and the flight from t to the goal step never entered it
    positions = stored["next", "state", "position"]
    for z, i, j, p0 in zip(
        zone[:100], index[new][:100], goal_index[new][:100], start[:100], strict=False
    ):
        steps = (j - i) % buffer.capacity
        pts = torch.cat((p0[None], positions[(i + torch.arange(steps + 1)) % buffer.capacity]))
        hit = segment_hits_circle(
            pts[:-1, 0], pts[:-1, 1], pts[1:, 0], pts[1:, 1], z[0], z[1], z[2]
        )
        assert not bool(hit.any())


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="needs an env with no-fly zones"):
        HindsightReplayBuffer(capacity=64, compute_reward=lambda a, d: a, hindsight_zones=0.5)
    with pytest.raises(ValueError, match="probability=1.5"):
        ZoneRelabeller(probability=1.5, num_zones=3, goal_clearance=0.1)
    with pytest.raises(ValueError, match="placement='ahead'"):
        ZoneRelabeller(probability=0.5, num_zones=3, goal_clearance=0.1, placement="ahead")
    with pytest.raises(ValueError, match="strategy='none' draws none"):
        HindsightReplayBuffer(
            capacity=64, strategy="none", hindsight_zones=0.5, obstacles=3, zone_placement="detour"
        )
    with pytest.raises(ValueError, match="num_zones=0"):
        ZoneRelabeller(probability=0.5, num_zones=0, goal_clearance=0.1)


def test_a_run_with_hindsight_zones(tmp_path) -> None:
    """The option through the app: one line on a task without zones; with zones a run trains on
    counterfactual zones and scores."""
    import json

    from hermpdqn.api import compose_config
    from hermpdqn.app.config import validate
    from tests.cli import TINY_DEFAULTS, train_in_process

    with pytest.raises(ConfigError, match=r"replay.hindsight_zones=0.5: .*env.obstacles is 0"):
        validate(compose_config("direct", overrides=["replay.hindsight_zones=0.5"]))
    run = tmp_path / "run"
    train_in_process(run, "env=direct_obstacles", "replay.hindsight_zones=0.5", *TINY_DEFAULTS)
    assert json.loads((run / "eval.json").read_text())["episodes"] == 20
