"""The multi-stage relay task: stage bookkeeping, draws, horizon, and the K-stage replay rule."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from hermpdqn import keys
from hermpdqn.data import HindsightReplayBuffer
from hermpdqn.data.hindsight import GOAL_INDEX, RELABELLED
from hermpdqn.envs import MultiRelayNavigationEnv, RelayNavigationEnv

STAGE = ("state", "stage")


def _act(n: int, action: int) -> TensorDict:
    return TensorDict(
        {"action": {"action_type": torch.full((n,), action), "action_params": torch.zeros(n, 2)}},
        [n],
    )


def _teleport(env, x: torch.Tensor) -> None:
    env._s["x"], env._s["y"] = x[..., 0].clone(), x[..., 1].clone()


@pytest.mark.parametrize("pairs", [1, 2, 3])
def test_stages_catch_and_deliver_in_order(pairs: int) -> None:
    env = MultiRelayNavigationEnv(2, pairs=pairs, seed=3)
    td = env.reset()
    supplies, targets = td["state", "supplies"].clone(), td["state", "targets"].clone()
    assert td["state", "stage"].tolist() == [[0], [0]]
    assert torch.equal(td["desired_goal"], supplies[:, 0])
    for i in range(pairs):
        # CATCH on the supply (a hover): stage 2i + 1, the goal becomes target i
        _teleport(env, supplies[:, i])
        out = env.step(_act(2, keys.CATCH))["next"]
        assert out["state", "stage"].reshape(-1).tolist() == [2 * i + 1] * 2
        assert torch.equal(out["desired_goal"], targets[:, i])
        assert out["reward"].reshape(-1).tolist() == [-1.0, -1.0]
        assert not bool(out["done"].any())
        # onto the target (a hover while carrying): delivered
        _teleport(env, targets[:, i])
        out = env.step(_act(2, keys.CATCH))["next"]
        one_hot = out["observation"][:, 7:]
        if i < pairs - 1:
            # an intermediate delivery: the next pair's supply is the goal, nothing ends
            assert out["state", "stage"].reshape(-1).tolist() == [2 * i + 2] * 2
            assert torch.equal(out["desired_goal"], supplies[:, i + 1])
            assert torch.equal(out["state", "target"], targets[:, i + 1])
            assert out["reward"].reshape(-1).tolist() == [-1.0, -1.0]
            assert not bool(out["done"].any()) and not bool(out["success"].any())
            assert not bool(out["state", "carrying"].any())
            assert torch.equal(one_hot, torch.eye(pairs)[[i + 1, i + 1]])
        else:
            assert out["state", "stage"].reshape(-1).tolist() == [2 * pairs - 1] * 2
            assert out["reward"].reshape(-1).tolist() == [0.0, 0.0]
            assert bool(out["success"].all()) and bool(out["terminated"].all())
            assert torch.equal(one_hot, torch.eye(pairs)[[i, i]])


def test_horizon_is_100_steps_per_pair() -> None:
    for pairs in (1, 2, 4):
        env = MultiRelayNavigationEnv(3, pairs=pairs, out_of_bounds_terminates=False, seed=0)
        assert env.max_steps == 100 * pairs
        td = env.rollout(1000, policy=lambda td: td.update(_act(3, keys.TURN)))
        assert td.shape == (3, 100 * pairs)
        assert bool(td["next", "truncated"][:, -1].all())
        assert not bool(td["next", "done"][:, :-1].any())
    assert MultiRelayNavigationEnv(1, pairs=2, max_steps=50).max_steps == 50


def test_every_pair_is_drawn_by_the_relay_rules() -> None:
    env = MultiRelayNavigationEnv(4096, pairs=4, seed=1)
    td = env.reset()
    supplies, targets = td["state", "supplies"], td["state", "targets"]
    assert supplies.shape == targets.shape == (4096, 4, 2)
    assert bool((supplies.abs() <= 0.9).all()) and bool((targets.abs() <= 0.9).all())
    assert bool((torch.linalg.vector_norm(supplies - targets, dim=-1) >= env.goal_radius).all())
    # the pairs are independent draws, not copies
    assert not torch.equal(targets[:, 0], targets[:, 1])


def test_one_pair_flies_exactly_as_the_relay_task() -> None:
    relay = RelayNavigationEnv(16, seed=7)
    multi = MultiRelayNavigationEnv(16, pairs=1, seed=7)
    g = torch.Generator().manual_seed(0)
    a, b = relay.reset(), multi.reset()
    for _ in range(60):
        action = TensorDict(
            {
                "action": {
                    "action_type": torch.randint(0, 3, (16,), generator=g),
                    "action_params": torch.rand(16, 2, generator=g) * 2 - 1,
                }
            },
            [16],
        )
        a, _ = relay.step_and_maybe_reset(a.update(action))
        b, _ = multi.step_and_maybe_reset(b.update(action))
        nxt_a, nxt_b = a["next"], b["next"]
        assert torch.equal(nxt_a["observation"], nxt_b["observation"][:, :7])
        for key in ("achieved_goal", "desired_goal", "reward", "done", "success"):
            assert torch.equal(nxt_a[key], nxt_b[key]), key
        assert torch.equal(nxt_b[STAGE], nxt_a["state", "carrying"].long())
        a, b = relay.maybe_reset(nxt_a.clone()), multi.maybe_reset(nxt_b.clone())


@pytest.mark.parametrize("bad", [0, 5, 2.0, True])
def test_bad_pair_counts_are_named(bad) -> None:
    with pytest.raises(ValueError, match="pairs must be an int in 1..4"):
        MultiRelayNavigationEnv(1, pairs=bad)


# ---------------------------------------------------------------------------- the replay rule

RADIUS = 0.5


def compute_reward(achieved: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
    far = torch.linalg.vector_norm(achieved - desired, dim=-1, keepdim=True) >= RADIUS
    return -far.to(torch.float32)


def _staged_episode(
    e: int, q: int, changes: list[int], length: int, success: bool, pairs: int
) -> TensorDict:
    """One synthetic episode of env e with stage changes on the steps ``changes`` (sorted).

    Achieved goals are codes (env·100 + episode, step + 1) far apart, so a goal tells where it
    was reached; the desired goal of stage s is (-1 - s, -1 - q). The last step delivers the
    last pair when ``success`` (then ``changes`` has 2K - 1 entries).
    """
    steps = torch.arange(length)
    change_steps = torch.tensor(changes, dtype=torch.long)
    stage = (change_steps.unsqueeze(0) < steps.unsqueeze(1)).sum(1, keepdim=True)
    next_stage = (change_steps.unsqueeze(0) <= steps.unsqueeze(1)).sum(1, keepdim=True)
    code = torch.full((length,), 100.0 * e + q)
    s = steps.to(torch.float32)
    ag, next_ag = torch.stack([code, s], -1), torch.stack([code, s + 1], -1)

    def goal_of(st: torch.Tensor) -> torch.Tensor:
        return torch.cat(
            [-1.0 - st.float(), torch.full_like(st, -1.0 - q, dtype=torch.float32)], -1
        )

    desired, next_desired = goal_of(stage), goal_of(next_stage)
    last = steps.unsqueeze(-1) == length - 1
    succ = last & success
    # a delivery (odd stage changing, or the last one) brings the supply onto its target
    delivered = ((next_stage != stage) & (stage % 2 == 1)) | (last & success)
    next_ag = torch.where(delivered, desired, next_ag)
    return TensorDict(
        {
            "observation": torch.zeros(length, 3),
            "achieved_goal": ag,
            "desired_goal": desired,
            "action": {
                "action_type": torch.zeros(length, dtype=torch.int64),
                "action_params": torch.zeros(length, 2),
            },
            "state": {"stage": stage},
            "next": {
                "observation": torch.zeros(length, 3),
                "achieved_goal": next_ag,
                "desired_goal": next_desired,
                "state": {"stage": next_stage},
                "reward": torch.where(succ, 0.0, -1.0),
                "terminated": succ.clone(),
                "truncated": last & ~success,
                "done": last.clone(),
                "success": succ.clone(),
            },
        },
        [length],
    )


def _staged_batches(
    num_envs: int, frames: int, num_batches: int, *, pairs: int, longest: int, seed: int = 0
) -> list[TensorDict]:
    g = torch.Generator().manual_seed(seed)
    rows = []
    for e in range(num_envs):
        eps, total, q = [], 0, 0
        while total < frames * num_batches:
            length = int(torch.randint(2 * pairs, longest + 1, (1,), generator=g))
            success = bool(torch.rand(1, generator=g) < 0.5)
            reached = (
                2 * pairs - 1 if success else int(torch.randint(0, 2 * pairs, (1,), generator=g))
            )
            changes = sorted(torch.randperm(length - 1, generator=g)[:reached].tolist())
            eps.append(_staged_episode(e, q % 100, changes, length, success, pairs))
            total, q = total + length, q + 1
        rows.append(torch.cat(eps)[: frames * num_batches])
    full = torch.stack(rows)
    return [full[:, b * frames : (b + 1) * frames] for b in range(num_batches)]


def _buffer(capacity: int = 20_000) -> HindsightReplayBuffer:
    return HindsightReplayBuffer(
        capacity=capacity,
        compute_reward=compute_reward,
        strategy="future",
        goal_switching=True,
        gsm_subgoal="reach",  # the synthetic goals are codes, not positions
        stage_key=STAGE,
        seed=0,
    )


@pytest.mark.parametrize("pairs", [2, 4])
def test_hindsight_goals_never_cross_a_stage_and_stage_changes_bootstrap(pairs: int) -> None:
    rb = _buffer()
    for batch in _staged_batches(3, 16, 40, pairs=pairs, longest=30, seed=pairs):
        rb.extend_trajectories(batch)
    sample = rb.sample(8192)
    es = rb.episode_sampler
    idx, gidx = sample["index"], sample[GOAL_INDEX]
    stored = rb.storage[idx]
    stage = stored[STAGE].squeeze(-1)
    next_stage = stored["next", *STAGE].squeeze(-1)
    r = sample[RELABELLED].squeeze(-1)
    goal_stage = rb.storage[gidx][STAGE].squeeze(-1)
    assert torch.equal(stage[r], goal_stage[r]), "a goal from another stage"
    assert torch.equal(es.episode[idx], es.episode[gidx])
    assert bool((es.step[gidx] >= es.step[idx]).all())
    assert int(stage.max()) == 2 * pairs - 1  # every stage is present
    real = ~r
    reward, term = sample["next", "reward"].squeeze(-1), sample["next", "terminated"].squeeze(-1)
    # Every real stage change (catches and intermediate deliveries): reward 0, not terminal,
    # trained on its own stage's goal and bootstrapping into the next stage's.
    change = (next_stage != stage) & real
    assert change.any() and bool((reward[change] == 0).all()) and not bool(term[change].any())
    assert torch.equal(sample["desired_goal"][change], stored["desired_goal"][change])
    assert torch.equal(
        sample["next", "desired_goal"][change], stored["next", "desired_goal"][change]
    )
    odd_change = change & (stage % 2 == 1)
    assert odd_change.any(), "no intermediate delivery was sampled"
    # Real rows in fetch stages that change nothing: -1, never terminal.
    fetch = (stage % 2 == 0) & (next_stage == stage) & real
    assert fetch.any() and bool((reward[fetch] == -1).all()) and not bool(term[fetch].any())
    # The last delivery (real): 0 and terminal, as the environment says.
    final = real & stored["next", "success"].squeeze(-1)
    assert final.any() and bool((reward[final] == 0).all()) and bool(term[final].all())
    # Relabelled rows: the reward of the goal they are trained on, terminal on reaching it.
    want = compute_reward(sample["next", "achieved_goal"], sample["desired_goal"]).squeeze(-1)
    assert torch.equal(reward[r], want[r]) and torch.equal(term[r], want[r] == 0)


def test_segments_stay_whole_when_long_episodes_wrap_around() -> None:
    capacity = 257
    rb = _buffer(capacity)
    for batch in _staged_batches(2, 50, 30, pairs=3, longest=200, seed=11):
        rb.extend_trajectories(batch)
        if rb.num_sampleable == 0:
            continue
        sample = rb.sample(512)
        es = rb.episode_sampler
        idx, gidx = sample["index"], sample[GOAL_INDEX]
        # the sampled slot's episode starts where the bookkeeping says, and is intact
        start = (idx - es.step[idx]) % capacity
        assert torch.equal(es.episode[start], es.episode[idx])
        assert bool((es.step[start] == 0).all())
        # its stage segment: the goal lies in it, and the segment's ends are stage boundaries
        st = rb.storage[idx][STAGE].squeeze(-1)
        assert torch.equal(rb.storage[gidx][STAGE].squeeze(-1), st)
        seg_start = (idx - es.lo[idx]) % capacity
        seg_end = (idx + es.hi[idx]) % capacity
        assert torch.equal(rb.storage[seg_start][STAGE].squeeze(-1), st)
        assert torch.equal(rb.storage[seg_end][STAGE].squeeze(-1), st)
        nxt = rb.storage[seg_end]
        ends_stage = (nxt["next", *STAGE].squeeze(-1) != st) | nxt["next", "done"].squeeze(-1)
        assert bool(ends_stage.all())


def test_real_multi_relay_rollouts_fill_the_buffer_by_stage() -> None:
    env = MultiRelayNavigationEnv(8, pairs=2, seed=0)
    rb = HindsightReplayBuffer(
        capacity=5000,
        compute_reward=env.compute_reward,
        goal_switching=True,
        catch_radius=env.catch_radius,
        stage_key=env.stage_key,
        seed=0,
    )
    g = torch.Generator().manual_seed(1)

    def policy(td: TensorDict) -> TensorDict:
        n = td.batch_size[0]
        return td.update(
            {
                "action": {
                    "action_type": torch.randint(0, 3, (n,), generator=g),
                    "action_params": torch.rand(n, 2, generator=g) * 2 - 1,
                }
            }
        )

    td = env.reset()
    for _ in range(4):
        batch = env.rollout(
            250, policy=policy, tensordict=td, auto_reset=False, break_when_any_done=False
        )
        td = env.maybe_reset(batch[:, -1]["next"].clone())
        rb.extend_trajectories(batch)
    assert len(rb) > 0
    sample = rb.sample(1024)
    r = sample[RELABELLED].squeeze(-1)
    goal_stage = rb.storage[sample[GOAL_INDEX]][STAGE]
    assert torch.equal(sample[STAGE][r], goal_stage[r])


def test_trajectory_plots_number_the_stages_and_draw_the_zones(tmp_path) -> None:
    from hermpdqn.plotting import episode_from_rollout, plot_episode_grid

    env = MultiRelayNavigationEnv(1, pairs=2, obstacles=2, seed=0)
    td = env.reset()
    supplies, targets = td["state", "supplies"].clone(), td["state", "targets"].clone()
    rows = []
    for i in range(2):
        for place in (supplies[:, i], targets[:, i]):
            out, td = env.step_and_maybe_reset(td.update(_act(1, keys.TURN)))
            rows.append(out.clone())
            _teleport(env, place)
            out, td = env.step_and_maybe_reset(td.update(_act(1, keys.CATCH)))
            rows.append(out.clone())
    episode = episode_from_rollout(torch.stack(rows, 1), 0)
    assert episode.success and episode.stage_steps == [2, 4, 6, 8]
    assert episode.obstacles.shape == (2, 3) and episode.supplies.shape == (2, 2)
    png = plot_episode_grid(tmp_path / "multi.png", [episode])
    assert png.stat().st_size > 1000


def test_the_schema_bounds_are_the_envs_own() -> None:
    """The config schema must not import torch (the CLI answers at once), so it writes the
    environments' limits as numbers: they must stay the envs' constants."""
    from omegaconf import OmegaConf

    from hermpdqn.app.config import ALLOWED, register_configs
    from hermpdqn.envs.base import MAX_OBSTACLES
    from hermpdqn.envs.multi_relay import MAX_PAIRS, STEPS_PER_PAIR

    assert f"1..{MAX_PAIRS}" in ALLOWED["env.pairs"]
    assert f"0..{MAX_OBSTACLES}" in ALLOWED["env.obstacles"]
    register_configs()
    horizon = OmegaConf.create({"pairs": 3, "steps": "${hermpdqn_horizon:${pairs}}"}).steps
    assert horizon == 3 * STEPS_PER_PAIR


def test_deliveries_that_do_not_bootstrap_are_terminal_successes() -> None:
    """``delivery_bootstrap="none"``: a real intermediate delivery is reward 0 and terminal, as
    a hindsight success of a carrying stage is; catches still bootstrap; nothing else changes."""
    batches = _staged_batches(3, 16, 40, pairs=2, longest=30, seed=2)
    plain, cut = _buffer(), _buffer()
    cut.relabeller.delivery_bootstrap = "none"
    for batch in batches:
        plain.extend_trajectories(batch)
        cut.extend_trajectories(batch)
    a, b = plain.sample(8192), cut.sample(8192)
    assert torch.equal(a["index"], b["index"]) and torch.equal(a[GOAL_INDEX], b[GOAL_INDEX])
    stored = plain.storage[a["index"]]
    stage = stored[STAGE].squeeze(-1)
    next_stage = stored["next", *STAGE].squeeze(-1)
    real = ~a[RELABELLED].squeeze(-1)
    delivery = real & (next_stage != stage) & (stage % 2 == 1)
    catch = real & (next_stage != stage) & (stage % 2 == 0)
    assert delivery.any() and catch.any()
    term_a, term_b = a["next", "terminated"].squeeze(-1), b["next", "terminated"].squeeze(-1)
    assert not bool(term_a[delivery].any()) and bool(term_b[delivery].all())
    assert bool((b["next", "reward"].squeeze(-1)[delivery] == 0).all())
    assert not bool(term_b[catch].any())
    assert torch.equal(term_a[~delivery], term_b[~delivery])
    assert torch.equal(a["next", "reward"], b["next", "reward"])


@pytest.mark.parametrize("pairs", [2, 3])
def test_advance_pair_is_what_the_env_writes_after_a_delivery(pairs: int) -> None:
    env = MultiRelayNavigationEnv(2, pairs=pairs, seed=4)
    td = env.reset()
    supplies, targets = td["state", "supplies"].clone(), td["state", "targets"].clone()
    for i in range(pairs):
        _teleport(env, supplies[:, i])
        carrying = env.step(_act(2, keys.CATCH))["next"]
        _teleport(env, targets[:, i])
        after = env.step(_act(2, keys.CATCH))["next"]
        # the carrying step's observation at the delivery's position and time
        before = after["observation"].clone()
        before[:, 5] = 1.0
        before[:, 7 : 7 + pairs] = torch.eye(pairs)[[i, i]]
        obs, supply, stage, has_next = env.advance_pair(before, carrying[STAGE], supplies)
        if i < pairs - 1:
            assert bool(has_next.all())
            assert torch.equal(obs, after["observation"])
            assert torch.equal(supply, after["desired_goal"])
            assert torch.equal(stage, after[STAGE])
        else:
            assert not bool(has_next.any()) and torch.equal(obs, before)
            assert torch.equal(stage, carrying[STAGE])


def test_hindsight_deliveries_bootstrap_into_the_next_pair() -> None:
    """``delivery_bootstrap="all"``: a hindsight success of an intermediate carrying stage is
    reward 0, not terminal, and its next state is the one ``advance_pair`` writes; the last
    pair's hindsight successes stay terminal; real rows are as under ``"real"``."""
    batches = _staged_batches(3, 16, 40, pairs=2, longest=30, seed=5)
    calls = []

    def advance_pair(obs, stage, supplies):
        calls.append(stage.shape)
        has_next = torch.div(stage, 2, rounding_mode="floor") < 1
        return obs + 7.0, supplies[:, 1], torch.full_like(stage, 2), has_next

    plain, both = _buffer(), _buffer()
    both.relabeller.delivery_bootstrap = "all"
    both.relabeller.advance_pair = advance_pair
    for batch in batches:
        batch = batch.clone()
        batch["state", "supplies"] = torch.full((*batch.batch_size, 2, 2), -5.0)
        plain.extend_trajectories(batch)
        both.extend_trajectories(batch)
    a, b = plain.sample(8192), both.sample(8192)
    assert calls
    stage = a[STAGE].squeeze(-1)
    hindsight = a[RELABELLED].squeeze(-1)
    reached = (a["next", "reward"].squeeze(-1) == 0) & hindsight
    delivered = reached & (stage == 1)
    assert delivered.any() and (reached & (stage == 3)).any()
    term = b["next", "terminated"].squeeze(-1)
    assert not bool(term[delivered].any()) and bool(term[reached & (stage == 3)].all())
    assert torch.equal(b["next", "observation"][delivered], a["next", "observation"][delivered] + 7)
    assert bool((b["next", "desired_goal"][delivered] == -5.0).all())
    assert bool((b["next", *STAGE].squeeze(-1)[delivered] == 2).all())
    rest = ~delivered
    for key in (("next", "terminated"), ("next", "reward"), ("next", "observation")):
        assert torch.equal(a[key][rest], b[key][rest]), key
