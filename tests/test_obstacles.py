"""No-fly zones (``obstacles=M``): geometry, draw rules, termination, observation, resets, scoring."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from hermpdqn import keys
from hermpdqn.app.evaluation import evaluate_policy
from hermpdqn.data import HindsightReplayBuffer
from hermpdqn.envs import DirectNavigationEnv, MultiRelayNavigationEnv, RelayNavigationEnv
from hermpdqn.envs.base import OBSTACLE_RADIUS_RANGE, START_CLEARANCE, segment_hits_circle

T = torch.tensor


def hits(x0, y0, x1, y1, cx, cy, r) -> bool:
    return bool(segment_hits_circle(*(T([float(v)]) for v in (x0, y0, x1, y1, cx, cy, r))))


@pytest.mark.parametrize(
    ("segment", "circle", "expected"),
    [
        # through the centre, both ends outside
        ((-1, 0, 1, 0), (0, 0, 0.1), True),
        # passes at distance 0.05 < 0.1 from the centre
        ((-1, 0.05, 1, 0.05), (0, 0, 0.1), True),
        # passes at distance 0.15 > 0.1
        ((-1, 0.15, 1, 0.15), (0, 0, 0.1), False),
        # stops 0.2 short of the centre (closest point is the end, 0.2 away)
        ((-1, 0, -0.2, 0), (0, 0, 0.1), False),
        # ends inside
        ((-1, 0, -0.05, 0), (0, 0, 0.1), True),
        # the disc lies behind the start: projection clamps to the start, 0.3 away
        ((0.3, 0, 1, 0), (0, 0, 0.1), False),
        # a hover (zero length) inside and outside
        ((0.02, 0.02, 0.02, 0.02), (0, 0, 0.1), True),
        ((0.2, 0.0, 0.2, 0.0), (0, 0, 0.1), False),
        # exactly on the edge is outside (open disc): the end at distance 0.5 from (0.5, 0)
        ((-1, 0, 0, 0), (0.5, 0, 0.5), False),
        # diagonal: from (0, 0) to (1, 1) passes (0.5, 0.5); circle at (0.6, 0.4) r 0.15:
        # distance from the line = |0.6 - 0.4| / sqrt(2) = 0.1414 < 0.15
        ((0, 0, 1, 1), (0.6, 0.4, 0.15), True),
        ((0, 0, 1, 1), (0.6, 0.4, 0.14), False),
    ],
)
def test_segment_hits_circle_hand_computed(segment, circle, expected) -> None:
    assert hits(*segment, *circle) is expected


@pytest.mark.parametrize("env_class", [DirectNavigationEnv, RelayNavigationEnv])
def test_zones_keep_clear_of_start_target_and_supply(env_class) -> None:
    env = env_class(4096, obstacles=3, seed=0)
    env.reset()
    s = env._s
    zones = s["obstacles"]
    assert zones.shape == (4096, 3, 3)
    cx, cy, r = zones[..., 0], zones[..., 1], zones[..., 2]
    lo, hi = OBSTACLE_RADIUS_RANGE
    assert bool(((r >= lo) & (r <= hi)).all())
    assert bool((cx.abs() <= 0.9).all() and (cy.abs() <= 0.9).all())

    def gap(px, py):
        return torch.hypot(cx - px.unsqueeze(-1), cy - py.unsqueeze(-1)) - r

    assert bool((gap(s["x"], s["y"]) >= START_CLEARANCE - 1e-6).all())
    assert bool((gap(s["tx"], s["ty"]) >= env.goal_radius - 1e-6).all())
    if env_class is RelayNavigationEnv:
        assert bool((gap(s["sx"], s["sy"]) >= env.catch_radius - 1e-6).all())
    # the draws are uniform enough that some zones come close to what they avoid
    assert float(gap(s["tx"], s["ty"]).min()) < env.goal_radius + 0.02


def test_multi_relay_zones_keep_clear_of_every_pair() -> None:
    env = MultiRelayNavigationEnv(2048, pairs=3, obstacles=3, seed=1)
    env.reset()
    s = env._s
    cx, cy, r = (s["obstacles"][..., i] for i in range(3))
    for i in range(3):
        for points, clear in ((s["targets"], env.goal_radius), (s["supplies"], env.catch_radius)):
            px, py = points[:, i, 0].unsqueeze(-1), points[:, i, 1].unsqueeze(-1)
            assert bool((torch.hypot(cx - px, cy - py) - r >= clear - 1e-6).all())


def test_zones_are_drawn_last_so_the_task_draws_are_unchanged() -> None:
    plain = DirectNavigationEnv(64, seed=5).reset()
    zoned = DirectNavigationEnv(64, obstacles=3, seed=5).reset()
    assert torch.equal(plain["state", "position"], zoned["state", "position"])
    assert torch.equal(plain["state", "target"], zoned["state", "target"])
    assert torch.equal(plain["observation"], zoned["observation"][:, :6])


def _place(env, zones: list[tuple[float, float, float]], x: float, y: float, heading: float):
    s = env._s
    s["obstacles"] = T([zones], dtype=torch.float32).expand(env.num_envs, -1, -1).contiguous()
    s["x"], s["y"] = torch.full((env.num_envs,), x), torch.full((env.num_envs,), y)
    s["h"] = torch.full((env.num_envs,), heading)
    s["cos"], s["sin"] = torch.cos(s["h"]), torch.sin(s["h"])
    s["v"] = torch.zeros(env.num_envs)


def _move(n: int, c: float = 1.0) -> TensorDict:
    return TensorDict(
        {
            "action": {
                "action_type": torch.full((n,), keys.MOVE),
                "action_params": torch.tensor([[c, 0.0]]).expand(n, 2).clone(),
            }
        },
        [n],
    )


def test_entering_a_zone_ends_the_episode_as_a_failure() -> None:
    env = DirectNavigationEnv(1, obstacles=1, seed=0)
    env.reset()
    # Heading east at speed 0.5 after the MOVE: the step covers 0.5 * 0.005 = 0.0025.
    _place(env, [(0.101, 0.0, 0.1)], x=-0.0005, y=0.0, heading=0.0)
    env._s["tx"], env._s["ty"] = T([0.5]), T([0.5])
    out = env.step(_move(1))["next"]
    # the step ends at x = 0.002, inside the zone [0.001, 0.201]
    assert bool(out["state", "collided"].all()) and bool(out["terminated"].all())
    assert not bool(out["success"].any()) and not bool(out["truncated"].any())
    assert float(out["reward"]) == -1.0


def test_a_step_through_a_zone_and_into_the_target_is_a_failure() -> None:
    env = DirectNavigationEnv(1, obstacles=1, seed=0)
    env.reset()
    # speed 4 after the MOVE (v = 3.5 + 0.5): the step covers 0.02, through a thin zone
    _place(env, [(0.01, 0.0, 0.004)], x=0.0, y=0.0, heading=0.0)
    env._s["v"] = T([3.5])
    env._s["tx"], env._s["ty"] = T([0.02]), T([0.0])
    out = env.step(_move(1))["next"]
    assert bool(out["state", "collided"].all())
    assert not bool(out["success"].any()) and bool(out["terminated"].all())


def test_a_step_that_passes_by_does_not_collide() -> None:
    env = RelayNavigationEnv(1, obstacles=1, seed=0)
    env.reset()
    _place(env, [(0.0, 0.2, 0.1)], x=0.0, y=0.0, heading=0.0)
    out = env.step(_move(1))["next"]
    assert not bool(out["state", "collided"].any()) and not bool(out["terminated"].any())


def test_observation_lists_zones_nearest_first() -> None:
    env = DirectNavigationEnv(1, obstacles=3, seed=0)
    env.reset()
    zones = [(0.5, 0.5, 0.05), (0.1, 0.0, 0.06), (-0.3, 0.0, 0.07)]
    _place(env, zones, x=0.0, y=0.0, heading=math.pi / 2)
    out = env.step(_move(1, c=-1.0))["next"]  # speed -0.5: moves 0.0025 south
    y = float(out["state", "position"][0, 1])
    block = out["observation"][0, 6:].reshape(3, 3)
    expected = T(
        [[0.1, 0.0 - y, 0.06], [-0.3, 0.0 - y, 0.07], [0.5, 0.5 - y, 0.05]], dtype=torch.float32
    )
    torch.testing.assert_close(block, expected, rtol=0, atol=1e-6)
    assert env.obs_dim == 6 + 9 and out["observation"].shape == (1, 15)


def test_partial_reset_redraws_only_the_reset_envs_zones() -> None:
    env = RelayNavigationEnv(8, obstacles=3, seed=2)
    td = env.reset()
    before = td["state", "obstacles"].clone()
    mask = torch.tensor([True, False, True, False, False, False, False, True])
    after = env.reset(td.clone().set("_reset", mask.unsqueeze(-1)))["state", "obstacles"]
    assert torch.equal(after[~mask], before[~mask])
    assert not torch.equal(after[mask], before[mask])
    # the output returned before the reset still holds the old zones (never written in place)
    assert torch.equal(td["state", "obstacles"], before)


@pytest.mark.parametrize("failures_under_every_goal", [False, True])
def test_collisions_stay_terminal_under_every_hindsight_goal(failures_under_every_goal) -> None:
    env = DirectNavigationEnv(4, obstacles=1, seed=0)
    td = env.reset()
    rows = []
    for _ in range(3):
        # every UAV heads into a zone right in front of it
        _place(env, [(0.011, 0.0, 0.01)], x=0.0, y=0.0, heading=0.0)
        out, td = env.step_and_maybe_reset(td.update(_move(4)))
        rows.append(out.clone())
    batch = torch.stack(rows, 1)  # [4, 3]: one-step episodes that all collide
    assert bool(batch["next", "state", "collided"].all())
    buffer = HindsightReplayBuffer(
        capacity=64,
        compute_reward=env.compute_reward,
        strategy="future",
        k=4,
        seed=0,
        failures_under_every_goal=failures_under_every_goal,
    )
    buffer.extend_trajectories(batch)
    sample = buffer.sample(256)
    relabelled = sample["hindsight", "relabelled"].squeeze(-1)
    assert bool(relabelled.any())
    assert bool(sample["next", "terminated"].all())
    reward = sample["next", "reward"].squeeze(-1)
    if failures_under_every_goal:
        assert bool((reward == -1).all())
    else:
        # a one-step episode's future goal is its own end point, inside the zone: "reached"
        assert bool((reward[relabelled] == 0).all()) and bool((reward[~relabelled] == -1).all())


class _ZoneAhead(DirectNavigationEnv):
    """Every episode starts facing a zone 0.01 ahead (a test double)."""

    def _draw_obstacles(self, s, k):
        x = s["x"] + 0.011 * torch.cos(s["h"])
        y = s["y"] + 0.011 * torch.sin(s["h"])
        return torch.stack((x, y, torch.full_like(x, 0.01)), -1).unsqueeze(1)


def _always_move(td: TensorDict) -> TensorDict:
    return td.update(_move(td.batch_size[0]))


def test_evaluation_counts_collisions_among_failures() -> None:
    result = evaluate_policy(
        _always_move, lambda n: _ZoneAhead(n, obstacles=1), episodes=50, seed=0, num_envs=25
    )
    assert result["collision_rate"] == 1.0 and result["failure_rate"] == 1.0
    assert result["success_rate"] == 0.0 and result["timeout_rate"] == 0.0
    plain = evaluate_policy(_always_move, DirectNavigationEnv, episodes=50, seed=0, num_envs=25)
    assert plain["collision_rate"] == 0.0
    total = plain["success_rate"] + plain["failure_rate"] + plain["timeout_rate"]
    assert total == pytest.approx(1.0)


@pytest.mark.parametrize("bad", [-1, 9, 1.5, True])
def test_bad_obstacle_counts_are_named(bad) -> None:
    with pytest.raises(ValueError, match="obstacles must be an int in 0..8"):
        DirectNavigationEnv(2, obstacles=bad)


# ---------------------------------------------------------------- zone path features


def test_zone_path_features_hand_computed() -> None:
    """UAV at the origin, goal at (1, 0), heading +y: a zone across the path, one behind, one
    beyond the goal; the heading ray points into none but the second's side."""
    from hermpdqn.modules import zone_path_features

    zones = T([[0.5, 0.05, 0.1, -0.3, 0.0, 0.1, 1.5, -0.2, 0.1]])
    up = T([[0.0, 1.0]])
    out = zone_path_features(zones, T([[1.0, 0.0]]), up).view(3, 5)
    # across: nearest point (0.5, 0) at 0.05 from the centre, inside the radius; left side;
    # the ray x = 0 passes 0.5 from the centre, 0.05 ahead of the UAV
    assert out[0].tolist() == pytest.approx([0.05 - 0.1, 0.05, 0.5, 0.5 - 0.1, 0.05])
    # behind the UAV: the nearest point is the UAV itself; the ray passes 0.3 from the centre
    assert out[1].tolist() == pytest.approx([0.3 - 0.1, 0.0, 0.0, 0.3 - 0.1, 0.0])
    # beyond the goal, right side: the nearest point is the goal; the centre is 0.2 behind
    assert out[2].tolist() == pytest.approx([math.hypot(0.5, 0.2) - 0.1, -0.2, 1.0, 1.4, -0.2])
    # headed at the first zone's centre: the ray goes through it
    at_it = zone_path_features(zones, T([[1.0, 0.0]]), T([[0.5, 0.05]]) / math.hypot(0.5, 0.05))
    assert at_it.view(3, 5)[0, 3:].tolist() == pytest.approx([-0.1, math.hypot(0.5, 0.05)])
    # a goal reached (zero path) is finite: the clearance is the distance to the zone's edge
    still = zone_path_features(zones, T([[0.0, 0.0]]), up).view(3, 5)
    assert torch.isfinite(still).all()
    assert still[:, 0].tolist() == pytest.approx(
        [math.hypot(0.5, 0.05) - 0.1, 0.2, math.hypot(1.5, 0.2) - 0.1]
    )


@pytest.mark.parametrize("env_class", [DirectNavigationEnv, RelayNavigationEnv])
def test_the_heading_is_where_the_zone_features_read_it(env_class) -> None:
    from hermpdqn.modules.goal_features import HEADING

    env = env_class(64, obstacles=3, seed=1)
    td = env.reset()
    td = env.rand_step(td)["next"]  # turns and moves: a heading that is not the initial one
    theta = td["state", "heading"].squeeze(-1)
    obs = td[keys.OBSERVATION]
    assert torch.allclose(obs[:, HEADING], torch.stack((theta.cos(), theta.sin()), -1), atol=1e-6)


@pytest.mark.parametrize("env_class", [DirectNavigationEnv, RelayNavigationEnv])
def test_negative_clearance_is_exactly_a_straight_path_through_a_zone(env_class) -> None:
    """Against the env's own collision geometry, from the observation the networks get: the
    clearance of a zone is negative exactly where the straight flight from the UAV to the
    (here: random, as relabelled) goal would enter it."""
    from hermpdqn.modules import GoalFeatures, goal_features_dim

    env = env_class(2048, obstacles=3, seed=4)
    td = env.reset()
    goal = torch.empty(2048, 2).uniform_(-1.0, 1.0, generator=torch.Generator().manual_seed(0))
    td.set(keys.DESIRED_GOAL, goal)
    out = GoalFeatures(zones=3)(td.clone())[keys.GOAL_FEATURES]
    obs_dim = td[keys.OBSERVATION].shape[-1]
    assert out.shape == (2048, goal_features_dim(obs_dim, 2, 3))
    # without zones the layout is the built-in one, which the zone block extends
    plain = GoalFeatures()(td.clone())[keys.GOAL_FEATURES]
    assert torch.equal(out[:, : plain.shape[-1]], plain)
    zf = out[:, plain.shape[-1] :].view(2048, 3, 5)
    ag, zones = td[keys.ACHIEVED_GOAL], td["state", "obstacles"]
    heading = td[keys.OBSERVATION][:, 3:5]
    far = ag + 4.0 * heading  # beyond the arena: the heading ray

    def hit(end: torch.Tensor) -> torch.Tensor:
        return torch.stack(
            [
                segment_hits_circle(
                    ag[:, 0], ag[:, 1], end[:, 0], end[:, 1], *zones[:, i].unbind(-1)
                )
                for i in range(3)
            ],
            -1,
        )

    crossed = zf[..., 0] < 0
    clear = (zf[..., 0].abs() > 1e-5).all(-1)  # rows with no zone grazing the path
    assert torch.equal(crossed.sum(-1)[clear], hit(goal).sum(-1)[clear])
    assert clear.double().mean() > 0.99
    headed = (zf[..., 3] < 0) & (zf[..., 4] > 0)
    clear = (zf[..., 3].abs() > 1e-5).all(-1)
    assert torch.equal(headed.sum(-1)[clear], hit(far).sum(-1)[clear])
    assert 0.02 < headed.any(-1).double().mean() < 0.6
    assert 0.02 < crossed.any(-1).double().mean() < 0.6  # both cases occur


def test_zone_features_need_zones_and_widen_the_networks(tmp_path) -> None:
    """``agent.zone_features=true``: one line on a task without zones; on one with zones the
    networks read the wider features, the exported policy acts with them, and reloads."""
    import hermpdqn
    from hermpdqn.api import compose_config
    from hermpdqn.app.config import ConfigError, validate
    from hermpdqn.modules import goal_features_dim
    from tests.cli import TINY_DEFAULTS, train_in_process

    with pytest.raises(ConfigError, match=r"agent.zone_features=True: .*env.obstacles is 0"):
        validate(compose_config("direct", overrides=["agent.zone_features=true"]))
    run = tmp_path / "run"
    train_in_process(run, "env=direct_obstacles", "agent.zone_features=true", *TINY_DEFAULTS)
    policy = hermpdqn.load_policy(run / "policy.pt")
    width = goal_features_dim(DirectNavigationEnv(1, obstacles=3).obs_dim, 2, 3)
    assert policy.actor_net.hidden[0].in_features == width
    assert policy.goal_features is not None and policy.goal_features.zones == 3
    first = hermpdqn.evaluate_policy(policy, episodes=20)
    again = hermpdqn.evaluate_policy(hermpdqn.load_policy(run / "policy.pt"), episodes=20)
    assert first["success_rate"] == again["success_rate"]
    assert first["mean_reward"] == again["mean_reward"]
