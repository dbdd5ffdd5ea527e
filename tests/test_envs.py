"""Behaviour of the batched UAV navigation envs (paper §3, eq. 5–7; docs/interfaces.md)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase
from torchrl.envs.utils import check_env_specs

from hermpdqn import keys
from hermpdqn.envs import DirectNavigationEnv, RelayNavigationEnv
from hermpdqn.envs.base import DT

ENV_CLASSES = [DirectNavigationEnv, RelayNavigationEnv]


def set_state(env: DirectNavigationEnv | RelayNavigationEnv, **values: float | list[float]) -> None:
    """Overwrite entries of the env's per-UAV state (x, y, v, h, tx, ty, t, sx, sy, carry)."""
    n = env.num_envs
    for name, value in values.items():
        t = torch.as_tensor(value, dtype=torch.float32).expand(n).clone()
        env._s[name] = t
        if name == "h":
            env._s["cos"], env._s["sin"] = torch.cos(t), torch.sin(t)
    if "tx" in values or "ty" in values:  # the env keeps an [N, 2] copy for its outputs
        env._s["target"] = torch.stack((env._s["tx"], env._s["ty"]), -1)


def act(env: EnvBase, action_type: int | list[int], c0: float = 0.0, c1: float = 0.0) -> TensorDict:
    """One step with the given action for every env; returns the ``"next"`` TensorDict."""
    n = env.batch_size[0]
    a = torch.as_tensor(action_type, dtype=torch.int64).expand(n).clone()
    p = torch.tensor([c0, c1], dtype=torch.float32).expand(n, 2).clone()
    td = TensorDict({"action": {"action_type": a, "action_params": p}}, batch_size=[n])
    return env.step(td)["next"]


def random_actions(env: EnvBase, g: torch.Generator) -> TensorDict:
    n = env.batch_size[0]
    return TensorDict(
        {
            "action": {
                "action_type": torch.randint(0, env.num_actions, (n,), generator=g),
                "action_params": torch.rand(n, 2, generator=g) * 2.4 - 1.2,
            }
        },
        batch_size=[n],
    )


def run_auto_reset(env: EnvBase, steps: int, seed: int = 0) -> TensorDict:
    """``steps`` random steps through step_and_maybe_reset; stacked [N, T] transitions."""
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    out = []
    for _ in range(steps):
        td.update(random_actions(env, g))
        data, td = env.step_and_maybe_reset(td)
        out.append(data.clone())
    return torch.stack(out, dim=1)


# ----------------------------------------------------------------------------- specs, contract
@pytest.mark.parametrize(
    ("env_cls", "kwargs"),
    [
        (DirectNavigationEnv, {}),
        (DirectNavigationEnv, {"negative_acceleration": False, "max_steps": 200}),
        (RelayNavigationEnv, {}),
        (
            RelayNavigationEnv,
            {"goal_switching": False, "catch_far_hovers": True, "out_of_bounds_terminates": False},
        ),
    ],
)
@pytest.mark.parametrize("num_envs", [1, 7])
def test_check_env_specs(env_cls: type, kwargs: dict, num_envs: int) -> None:
    env = env_cls(num_envs, seed=0, **kwargs)
    check_env_specs(env, seed=1)
    assert env.batch_size == torch.Size([num_envs])


def test_contract_attributes() -> None:
    d, r = DirectNavigationEnv, RelayNavigationEnv
    assert (d.num_actions, d.param_dim, d.obs_dim, d.goal_dim) == (2, 2, 6, 2)
    assert (r.num_actions, r.param_dim, r.obs_dim, r.goal_dim) == (3, 2, 7, 2)
    assert d.action_param_slots == ((0,), (1,)) and r.action_param_slots == ((0,), (1,), ())
    assert (d.goal_radius, r.goal_radius) == (0.1, 0.06)
    assert d.successes_terminate and r.successes_terminate
    assert d(2).max_steps == 100 and r(2, max_steps=200).max_steps == 200
    env = r(3)
    td = env.reset()
    assert td["observation"].shape == (3, 7) and td[keys.STATE_CARRYING].dtype == torch.bool
    assert td[keys.STATE_SUPPLY].shape == (3, 2) and td[keys.STATE_HEADING].shape == (3, 1)
    assert env.action_spec[keys.ACTION_TYPE].n == 3
    assert env.action_spec[keys.ACTION_PARAMS].shape == (3, 2)


@pytest.mark.parametrize("bad", [0, -3, 2.5, True])
def test_bad_constructor_arguments(bad: object) -> None:
    with pytest.raises(ValueError, match="num_envs"):
        DirectNavigationEnv(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_steps"):
        RelayNavigationEnv(2, max_steps=bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("env_cls", ENV_CLASSES)
def test_large_batch(env_cls: type) -> None:
    env = env_cls(4096, seed=0)
    data = run_auto_reset(env, 3)
    assert data.batch_size == (4096, 3)
    assert data["next", "observation"].shape == (4096, 3, env.obs_dim)
    assert data["next", "reward"].shape == (4096, 3, 1)
    assert set(data["next", "reward"].unique().tolist()) <= {0.0, -1.0}


# ----------------------------------------------------------------------------- seeding
@pytest.mark.parametrize("env_cls", ENV_CLASSES)
def test_same_seed_same_rollout_other_seed_differs(env_cls: type) -> None:
    a = run_auto_reset(env_cls(16, seed=3), 120)
    b = run_auto_reset(env_cls(16, seed=3), 120)
    c = run_auto_reset(env_cls(16, seed=4), 120)
    assert (a == b).all()
    assert not torch.equal(a["observation"], c["observation"])
    env = env_cls(16, seed=99)
    env.set_seed(3)  # re-seeding reproduces the seeded construction
    assert torch.equal(
        env.reset()["state", "target"], env_cls(16, seed=3).reset()["state", "target"]
    )


# ----------------------------------------------------------------------------- kinematics (eq. 5)
def test_move_kinematics_hand_computed() -> None:
    env = DirectNavigationEnv(1, seed=0)
    env.reset()
    set_state(env, x=0.1, y=-0.2, v=0.3, h=math.pi / 3, tx=0.8, ty=0.8)
    nxt = act(env, keys.MOVE, c0=0.4, c1=0.9)  # slot 1 is TURN's and must be ignored
    v = 0.3 + 0.5 * 0.4
    expected = [0.1 + DT * v * math.cos(math.pi / 3), -0.2 + DT * v * math.sin(math.pi / 3)]
    assert nxt[keys.STATE_SPEED].item() == pytest.approx(v, abs=1e-6)
    assert nxt[keys.STATE_HEADING].item() == pytest.approx(math.pi / 3, abs=1e-6)
    assert nxt[keys.STATE_POSITION][0].tolist() == pytest.approx(expected, abs=1e-6)
    obs = nxt["observation"][0].tolist()
    assert obs == pytest.approx([*expected, v, 0.5, math.sqrt(3) / 2, 0.01], abs=1e-6)
    assert nxt["reward"].item() == -1.0 and not nxt["done"].item()


@pytest.mark.parametrize(
    ("negative", "c", "v_after"),
    [(True, -0.6, -0.3), (False, -0.6, 0.0), (True, 7.0, 0.5), (False, float("inf"), 0.5)],
)
def test_move_acceleration_mapping_and_clipping(negative: bool, c: float, v_after: float) -> None:
    env = DirectNavigationEnv(1, negative_acceleration=negative, seed=0)
    env.reset()
    set_state(env, x=0.0, y=0.0, v=0.0, h=0.0, tx=0.8, ty=0.8)
    nxt = act(env, keys.MOVE, c0=c)
    assert nxt[keys.STATE_SPEED].item() == pytest.approx(v_after, abs=1e-6)
    assert nxt[keys.STATE_POSITION][0, 0].item() == pytest.approx(DT * v_after, abs=1e-7)


def test_turn_kinematics_hand_computed_and_wraps() -> None:
    env = DirectNavigationEnv(1, seed=0)
    env.reset()
    set_state(env, x=0.0, y=0.0, v=1.0, h=1.5 * math.pi, tx=0.8, ty=0.8)
    nxt = act(env, keys.TURN, c0=0.9, c1=1.0)  # slot 0 (MOVE's) ignored; θ = 2π -> 0
    assert nxt[keys.STATE_SPEED].item() == 1.0
    h = nxt[keys.STATE_HEADING].item()
    assert 0.0 <= h < 2 * math.pi and min(h, 2 * math.pi - h) == pytest.approx(0.0, abs=1e-5)
    assert nxt[keys.STATE_POSITION][0].tolist() == pytest.approx([DT, 0.0], abs=1e-6)
    nxt = act(env, keys.TURN, c1=-0.5)  # -π/4, wrapped into [0, 2π)
    assert nxt[keys.STATE_HEADING].item() == pytest.approx(1.75 * math.pi, abs=1e-5)
    assert nxt[keys.STATE_POSITION][0].tolist() == pytest.approx(
        [DT + DT * math.cos(-math.pi / 4), DT * math.sin(-math.pi / 4)], abs=1e-6
    )


# ----------------------------------------------------------------------------- reward, termination
def test_success_out_of_bounds_and_time_limit() -> None:
    env = DirectNavigationEnv(3, max_steps=3, seed=0)
    env.reset()
    # env 0 flies into the target, env 1 out of the arena, env 2 hovers about
    set_state(
        env,
        x=[0.0, 0.999, -0.5],
        y=[0.0, 0.0, -0.5],
        v=[20.0, 1.0, 0.0],
        h=0.0,
        tx=[0.15, 0.0, 0.5],
        ty=[0.0, 0.0, 0.5],
    )
    nxt = act(env, keys.MOVE, c0=0.0)
    assert nxt["reward"].squeeze(-1).tolist() == [0.0, -1.0, -1.0]
    assert nxt["success"].squeeze(-1).tolist() == [True, False, False]
    assert nxt["terminated"].squeeze(-1).tolist() == [True, True, False]
    assert not nxt["truncated"].any()
    act(env, keys.MOVE)
    nxt = act(env, keys.MOVE)  # third step of env 2: time-out, not terminal
    assert nxt["truncated"][2].item() and not nxt["terminated"][2].item() and nxt["done"][2].item()
    assert nxt["observation"][2, -1].item() == pytest.approx(1.0)


def test_out_of_bounds_option() -> None:
    env = RelayNavigationEnv(1, out_of_bounds_terminates=False, seed=0)
    env.reset()
    set_state(env, x=0.999, y=0.0, v=1.0, h=0.0)
    nxt = act(env, keys.MOVE)
    assert nxt[keys.STATE_POSITION][0, 0].item() > 1.0 and not nxt["done"].item()
    env = RelayNavigationEnv(1, seed=0)
    env.reset()
    set_state(env, x=0.999, y=0.0, v=1.0, h=0.0)
    assert act(env, keys.MOVE)["terminated"].item()


# ----------------------------------------------------------------------------- relay: CATCH, carrying, GSM
def relay_at_supply(**kwargs: object) -> RelayNavigationEnv:
    env = RelayNavigationEnv(2, seed=0, **kwargs)  # type: ignore[arg-type]
    env.reset()
    # env 0 within the catch radius of its supply, env 1 far from it; both move at speed 1
    set_state(
        env,
        x=[0.0, 0.0],
        y=0.0,
        v=1.0,
        h=0.0,
        sx=[0.05, 0.5],
        sy=[0.05, 0.5],
        tx=0.6,
        ty=-0.6,
        carry=0.0,
    )
    return env


@pytest.mark.parametrize("far_hovers", [False, True])
def test_catch_near_and_far(far_hovers: bool) -> None:
    env = relay_at_supply(catch_far_hovers=far_hovers)
    nxt = act(env, keys.CATCH, c0=1.0, c1=1.0)  # CATCH has no parameter: both ignored
    carrying = nxt[keys.STATE_CARRYING].squeeze(-1).tolist()
    assert carrying == [True, False]
    pos = nxt[keys.STATE_POSITION]
    assert pos[0].tolist() == [0.0, 0.0]  # the catching UAV hovers
    assert torch.equal(nxt[keys.STATE_SUPPLY][0], pos[0])  # the supply is attached to it
    assert nxt[keys.STATE_SUPPLY][1].tolist() == pytest.approx([0.5, 0.5])  # untouched
    expected_far_x = 0.0 if far_hovers else DT * 1.0  # paper: advances; original: hovers
    assert pos[1].tolist() == pytest.approx([expected_far_x, 0.0], abs=1e-7)
    assert nxt[keys.STATE_SPEED].squeeze(-1).tolist() == [1.0, 1.0]
    assert nxt["reward"].squeeze(-1).tolist() == [-1.0, -1.0]  # picking up gives no reward


def test_carrying_moves_the_supply_and_delivery_succeeds() -> None:
    env = relay_at_supply()
    act(env, keys.CATCH)
    set_state(env, tx=[0.3, 0.6], ty=0.0)
    for _ in range(50):
        nxt = act(env, keys.MOVE, c0=0.0)
        assert torch.equal(nxt[keys.STATE_SUPPLY][0], nxt[keys.STATE_POSITION][0])
        if nxt["done"][0]:
            break
    # supply reaches 0.3 - 0.06 after (0.24 / DT) = 48 steps at speed 1
    assert (
        nxt["success"][0].item() and nxt["terminated"][0].item() and nxt["reward"][0].item() == 0.0
    )
    assert nxt[keys.STATE_POSITION][0, 0].item() == pytest.approx(0.3 - 0.06, abs=DT)
    assert nxt[keys.STATE_SUPPLY][1].tolist() == pytest.approx([0.5, 0.5])
    assert not nxt["success"][1].item()


def test_goal_switching_at_the_catch() -> None:
    env = relay_at_supply()
    env.reset()
    set_state(
        env,
        x=[0.0, 0.0],
        y=0.0,
        v=1.0,
        h=0.0,
        sx=[0.05, 0.5],
        sy=[0.05, 0.5],
        tx=0.6,
        ty=-0.6,
        carry=0.0,
    )
    nxt = act(env, keys.MOVE, c0=0.0)
    # before the catch: achieved = UAV, desired = supply
    assert torch.equal(nxt["achieved_goal"], nxt[keys.STATE_POSITION])
    assert torch.equal(nxt["desired_goal"], nxt[keys.STATE_SUPPLY])
    set_state(env, x=[0.0, 0.0], y=0.0)
    nxt = act(env, [keys.CATCH, keys.MOVE])
    # after the catch of env 0: achieved = supply (= UAV), desired = target
    assert torch.equal(nxt["achieved_goal"][0], nxt[keys.STATE_SUPPLY][0])
    assert torch.equal(nxt["desired_goal"][0], nxt[keys.STATE_TARGET][0])
    assert torch.equal(nxt["desired_goal"][1], nxt[keys.STATE_SUPPLY][1])
    assert nxt["observation"][:, 5].tolist() == [1.0, 0.0]  # carrying flag


def test_no_goal_switching_uses_supply_and_target() -> None:
    env = relay_at_supply(goal_switching=False)
    for action in (keys.MOVE, keys.CATCH, keys.MOVE):
        nxt = act(env, action)
        assert torch.equal(nxt["achieved_goal"], nxt[keys.STATE_SUPPLY])
        assert torch.equal(nxt["desired_goal"], nxt[keys.STATE_TARGET])


def test_supply_redrawn_away_from_target() -> None:
    env = RelayNavigationEnv(20000, seed=0)
    td = env.reset()
    d = (td[keys.STATE_SUPPLY] - td[keys.STATE_TARGET]).norm(dim=-1)
    assert d.min().item() >= 0.06
    assert td[keys.STATE_SUPPLY].abs().max().item() <= 0.9
    assert td[keys.STATE_TARGET].abs().max().item() <= 0.9
    assert td[keys.STATE_POSITION].abs().max().item() <= 1.0
    assert (td[keys.STATE_SPEED] == 0).all() and not td[keys.STATE_CARRYING].any()


# ----------------------------------------------------------------------------- compute_reward
def test_compute_reward_any_leading_dims_and_classmethod() -> None:
    a = torch.zeros(4, 5, 2)
    d = torch.zeros(4, 5, 2)
    d[..., 0] = torch.linspace(0.0, 0.2, 5)
    r = DirectNavigationEnv.compute_reward(a, d)
    assert r.shape == (4, 5, 1) and r.dtype == torch.float32
    assert r[0, :, 0].tolist() == [0.0, 0.0, -1.0, -1.0, -1.0]  # 0, .05 < 0.1 <= .1, .15, .2
    assert RelayNavigationEnv.compute_reward(a, d)[0, :, 0].tolist() == [0.0, 0.0, -1.0, -1.0, -1.0]
    assert RelayNavigationEnv(1).compute_reward(a[0, 1], torch.tensor([0.07, 0.0])).item() == -1.0
    assert DirectNavigationEnv.compute_reward(a, d, radius=0.16)[0, :, 0].tolist() == [0.0] * 4 + [
        -1.0
    ]
    with pytest.raises(ValueError, match="dim 2"):
        DirectNavigationEnv.compute_reward(torch.zeros(3), torch.zeros(3))


def relay_delivery_batch(goal_switching: bool) -> RelayNavigationEnv:
    """Relay envs that start on the supply with the target ahead, so random play succeeds."""
    env = RelayNavigationEnv(256, goal_switching=goal_switching, seed=0)
    env.reset()
    g = torch.Generator().manual_seed(5)
    set_state(
        env,
        x=0.0,
        y=0.0,
        v=0.0,
        h=0.0,
        sx=0.02,
        sy=0.0,
        tx=(torch.rand(256, generator=g) * 0.3).tolist(),
        ty=0.0,
    )
    return env


@pytest.mark.parametrize(
    ("make_env", "rows"),
    [
        (lambda: DirectNavigationEnv(256, seed=0), "all"),
        (lambda: relay_delivery_batch(goal_switching=True), "carrying"),
        (lambda: relay_delivery_batch(goal_switching=False), "all"),
    ],
)
def test_reward_equals_compute_reward_when_desired_is_task_goal(make_env, rows: str) -> None:
    env = make_env()
    if isinstance(env, DirectNavigationEnv):
        set_state(env, tx=(env._s["x"] + 0.1).clamp(-0.9, 0.9).tolist(), ty=env._s["y"].tolist())
    g = torch.Generator().manual_seed(2)
    # continue from the state set above (the env's reset-time output of its current state)
    td = TensorDict(env._reset_entries(env._s, env.num_envs), batch_size=env.batch_size)
    steps = []
    for _ in range(60):
        td.update(random_actions(env, g))
        data, td = env.step_and_maybe_reset(td)
        steps.append(data.clone())
    data = torch.stack(steps, 1)
    nxt = data["next"]
    recomputed = env.compute_reward(nxt["achieved_goal"], nxt["desired_goal"])
    mask = torch.ones_like(nxt["reward"], dtype=torch.bool)
    if rows == "carrying":
        mask = nxt[keys.STATE_CARRYING]
    assert mask.sum() > 50
    assert torch.equal(nxt["reward"][mask], recomputed[mask])
    assert (nxt["reward"] == 0).sum() > 0  # successes happened, so both values occur
    assert torch.equal(nxt["success"], nxt["reward"] == 0)
    if isinstance(env, DirectNavigationEnv):  # the desired goal does not change within a step
        same = ~data["done"].squeeze(-1)
        assert torch.equal(data["desired_goal"][same], nxt["desired_goal"][same])


# ----------------------------------------------------------------------------- resets
@pytest.mark.parametrize("env_cls", ENV_CLASSES)
def test_partial_reset_leaves_others_untouched(env_cls: type) -> None:
    env = env_cls(6, seed=0)
    td = env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        td.update(random_actions(env, g))
        td = env.step(td)["next"].clone()
    before = {k: v.clone() for k, v in env._s.items()}
    mask = torch.tensor([True, False, True, False, False, True]).unsqueeze(-1)
    out = env.reset(TensorDict({"_reset": mask, **td.to_dict()}, batch_size=[6]))
    keep = ~mask.squeeze(-1)
    for name, value in env._s.items():
        assert torch.equal(value[keep], before[name][keep]), name
    assert (env._s["t"][mask.squeeze(-1)] == 0).all()
    assert (out["observation"][keep] == td["observation"][keep]).all()
    assert (out["observation"][~keep, -1] == 0).all()
    assert not out["done"].any()


@pytest.mark.parametrize("env_cls", ENV_CLASSES)
def test_fast_auto_reset_matches_envbase_maybe_reset(env_cls: type) -> None:
    fast, ref = env_cls(8, max_steps=20, seed=1), env_cls(8, max_steps=20, seed=1)
    t_fast, t_ref = fast.reset(), ref.reset()
    g = torch.Generator().manual_seed(0)
    resets = 0
    for _ in range(120):
        action = random_actions(fast, g)
        t_fast.update(action)
        t_ref.update(action.clone())
        out_fast, t_fast = fast.step_and_maybe_reset(t_fast)
        out_ref = ref.step(t_ref)
        resets += int(out_ref["next", "done"].sum())
        t_ref = EnvBase.maybe_reset(ref, ref._step_mdp(out_ref))
        assert (out_fast == out_ref).all()
        assert (t_fast.exclude("action") == t_ref.exclude("action")).all()
    assert resets > 8


def test_auto_reset_keeps_the_final_transition() -> None:
    env = DirectNavigationEnv(32, max_steps=10, seed=0)
    data = run_auto_reset(env, 25)
    nxt = data["next"]
    trunc = nxt["truncated"].squeeze(-1)
    assert trunc.any()
    # the stored next observation of a time-out is the final one (t = max_steps), not a reset
    assert (nxt["observation"][trunc][:, -1] == 1.0).all()
    done = nxt["done"].squeeze(-1)[:, :-1]
    assert (data["observation"][:, 1:][done][:, -1] == 0.0).all()  # the following step restarts
    cont = ~done
    assert torch.equal(nxt["observation"][:, :-1][cont], data["observation"][:, 1:][cont])


def test_observation_is_goal_independent() -> None:
    env = RelayNavigationEnv(2, seed=0)
    env.reset()
    set_state(
        env, x=0.1, y=0.2, v=0.3, h=1.0, sx=[0.5, -0.5], sy=[0.4, 0.0], tx=[0.7, -0.7], ty=0.1
    )
    nxt = act(env, keys.TURN, c1=0.3)
    assert torch.equal(nxt["observation"][0], nxt["observation"][1])
    assert not torch.equal(nxt["desired_goal"][0], nxt["desired_goal"][1])


# ----------------------------------------------------------------------------- bad actions
@pytest.mark.parametrize("env_cls", ENV_CLASSES)
@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("type_high", "out of range"),
        ("type_negative", "out of range"),
        ("nan", "NaN"),
        ("params_shape", "shape"),
        ("type_shape", "shape"),
        ("type_float", "integer"),
        ("missing", "needs"),
    ],
)
def test_bad_actions_raise_and_leave_state_untouched(env_cls: type, case: str, match: str) -> None:
    n = 4
    env = env_cls(n, seed=0)
    env.reset()
    a = torch.zeros(n, dtype=torch.int64)
    p = torch.zeros(n, 2)
    if case == "type_high":
        a[2] = env.num_actions
    elif case == "type_negative":
        a[1] = -1
    elif case == "nan":
        p[3, 1] = float("nan")
    elif case == "params_shape":
        p = torch.zeros(n, 3)
    elif case == "type_shape":
        a = a.unsqueeze(-1)
    elif case == "type_float":
        a = a.float()
    action = {"action_type": a, "action_params": p}
    if case == "missing":
        action = {"action_type": a}
    before = {k: v.clone() for k, v in env._s.items()}
    with pytest.raises(ValueError, match=match):
        env._step(TensorDict({"action": action}, batch_size=[n]))
    for name, value in env._s.items():
        assert torch.equal(value, before[name]), name


def test_infinite_params_are_clipped_not_rejected() -> None:
    env = DirectNavigationEnv(2, seed=0)
    env.reset()
    set_state(env, v=0.0, h=0.0)
    nxt = act(env, [keys.MOVE, keys.TURN], c0=float("inf"), c1=float("-inf"))
    assert nxt[keys.STATE_SPEED].squeeze(-1).tolist() == [0.5, 0.0]
    assert nxt[keys.STATE_HEADING][1].item() == pytest.approx(1.5 * math.pi, abs=1e-5)


def test_collector_and_transformed_env() -> None:
    from torchrl.collectors import Collector
    from torchrl.envs import StepCounter, TransformedEnv
    from torchrl.envs.utils import RandomPolicy

    env = RelayNavigationEnv(4, max_steps=10, seed=0)
    collector = Collector(
        env, RandomPolicy(env.action_spec), frames_per_batch=4 * 25, total_frames=4 * 25
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == (4, 25)
    done = batch["next", "done"][:, :-1].squeeze(-1)
    assert done.any()
    cont = ~done
    assert torch.equal(
        batch["next", "observation"][:, :-1][cont], batch["observation"][:, 1:][cont]
    )
    # through a TransformedEnv the generic EnvBase reset path runs: same semantics
    rollout = TransformedEnv(DirectNavigationEnv(4, max_steps=10, seed=0), StepCounter()).rollout(
        30, break_when_any_done=False
    )
    assert rollout["next", "step_count"].max().item() == 10
    trunc = rollout["next", "truncated"].squeeze(-1)
    assert (rollout["next", "observation"][trunc][:, -1] == 1.0).all()


def test_heading_wrap_stays_in_range_at_the_edges() -> None:
    from hermpdqn.envs.base import uav_kinematics

    # the 2000 float32 headings just below 2π, turned by 0, and tiny negative turns from 0
    h = [torch.tensor(2 * math.pi, dtype=torch.float32)]
    for _ in range(2000):
        h.append(torch.nextafter(h[-1], torch.tensor(0.0)))
    heading = torch.stack(h)
    zero = torch.zeros_like(heading)
    for start, turn in ((heading, zero), (zero, -heading * 1e-7)):
        new_heading = uav_kinematics(zero, zero, zero, start, zero, turn)[3]
        assert (new_heading >= 0).all() and (new_heading <= 2 * math.pi).all()


@pytest.mark.parametrize("cls", [DirectNavigationEnv, RelayNavigationEnv])
def test_time_scale_keeps_the_step_fraction_of_training(cls: type) -> None:
    """A 200-step evaluation env with time_scale=100 observes t/100, like the training env."""
    train = cls(num_envs=3, max_steps=100, seed=5)
    evaluation = cls(num_envs=3, max_steps=200, time_scale=100, seed=5)
    default200 = cls(num_envs=3, max_steps=200, seed=5)
    out = []
    for env in (train, evaluation, default200):
        torch.manual_seed(0)  # the random actions of rollout() come from the global RNG
        out.append(env.rollout(10))
    a, b, c = out
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    assert torch.allclose(c["next", "observation"][..., -1] * 2, a["next", "observation"][..., -1])
    assert (
        not b["next", "truncated"].any()
        and torch.isclose(b["next", "observation"][:, -1, -1], torch.tensor(0.1)).all()
    )
    with pytest.raises(ValueError, match="time_scale"):
        cls(time_scale=0)


@pytest.mark.parametrize("cls", [DirectNavigationEnv, RelayNavigationEnv])
def test_get_state_set_state_continues_exactly(cls: type) -> None:
    def steps(env: EnvBase, n: int) -> list[torch.Tensor]:
        g = torch.Generator().manual_seed(1)
        out = []
        for _ in range(n):
            td = TensorDict(
                {
                    "action": {
                        "action_type": torch.randint(env.num_actions, (4,), generator=g),
                        "action_params": torch.rand(4, 2, generator=g) * 2 - 1,
                    }
                },
                batch_size=[4],
            )
            out.append(env.step(td)["next", "observation"].clone())
        return out

    a = cls(num_envs=4, seed=2)
    steps(a, 7)
    saved = a.get_state()
    first = steps(a, 5)
    b = cls(num_envs=4, seed=99)
    b.set_state(saved)
    second = steps(b, 5)
    assert all(torch.equal(x, y) for x, y in zip(first, second, strict=True))


@pytest.mark.parametrize(
    ("mask", "message"),
    [
        (torch.tensor([[0.5], [0.0], [1.0], [0.0]]), "must be boolean"),
        (torch.tensor([[2], [0], [1], [0]]), r"must be 0 or 1, got \[2\]"),
        (torch.tensor([True, False, True]), r"shape \[4\] or \[4, 1\]"),
    ],
)
def test_a_bad_reset_mask_is_refused_before_any_env_resets(
    mask: torch.Tensor, message: str
) -> None:
    env = DirectNavigationEnv(num_envs=4, seed=0)
    env.reset()
    before = env.get_state()
    with pytest.raises(ValueError, match=message):
        env._reset(TensorDict({"_reset": mask}, []))
    after = env.get_state()
    assert torch.equal(before["generator"], after["generator"])  # nothing drawn
    for k, v in before["state"].items():
        assert torch.equal(v, after["state"][k]), k  # nothing half-applied
    ok = env._reset(TensorDict({"_reset": torch.tensor([1, 0, 0, 0])}, []))
    assert ok.batch_size == torch.Size([4])
