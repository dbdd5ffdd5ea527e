"""Hindsight replay buffer: write path, relabelling rule, GSM stages, determinism, persistence.

Synthetic collector output encodes identity in the values: for env e, episode q (per env),
step s: ``observation = [e, q, s]``, ``("next", "achieved_goal") = [100 e + q, s + 1]``, so
every goal names the (env, episode, step) it was reached at, and two goals of different steps
are >= 1 apart (radius 0.5): a relabelled reward is 0 exactly when the goal step is t itself.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict

from hermpdqn.data import HindsightReplayBuffer, relabel_probability
from hermpdqn.data.hindsight import GOAL_INDEX, RELABELLED, HindsightRelabeller

RADIUS = 0.5

# Tests sample batches of many sizes from buffers built with the default batch size.
pytestmark = pytest.mark.filterwarnings("ignore:Got conflicting batch_sizes")


def compute_reward(achieved: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
    far = torch.linalg.vector_norm(achieved - desired, dim=-1, keepdim=True) >= RADIUS
    return -far.to(torch.float32)


def _episode(e: int, q: int, length: int, success: bool, catch: int | None) -> TensorDict:
    """One episode of env e; ``catch``: step of the catch transition (GSM), or None."""
    s = torch.arange(length, dtype=torch.float32)
    code = torch.full((length,), 100.0 * e + q)
    ag = torch.stack([code, s], -1)
    next_ag = torch.stack([code, s + 1], -1)
    supply = torch.tensor([-1.0 - e, -1.0 - q]).expand(length, 2)
    target = torch.tensor([-50.0 - e, -1.0 - q]).expand(length, 2)
    if catch is None:
        desired = next_desired = target.clone()
        carrying = next_carrying = torch.zeros(length, 1, dtype=torch.bool)
    else:
        carrying = (torch.arange(length) > catch).unsqueeze(-1)
        next_carrying = (torch.arange(length) >= catch).unsqueeze(-1)
        desired = torch.where(carrying, target, supply)
        next_desired = torch.where(next_carrying, target, supply)
    last = torch.zeros(length, 1, dtype=torch.bool)
    last[-1] = True
    if success:
        next_ag[-1] = next_desired[-1]
    succ = last & success
    state = {"carrying": carrying, "position": ag.clone()}
    return TensorDict(
        {
            "observation": torch.stack([torch.full((length,), float(e)), code - 100 * e, s], -1),
            "achieved_goal": ag,
            "desired_goal": desired,
            "action": {
                "action_type": torch.zeros(length, dtype=torch.int64),
                "action_params": torch.zeros(length, 2),
            },
            "state": state,
            "collector": {"traj_ids": torch.full((length,), q)},
            "next": {
                "observation": torch.zeros(length, 3),
                "achieved_goal": next_ag,
                "desired_goal": next_desired,
                "state": {"carrying": next_carrying, "position": next_ag.clone()},
                "reward": torch.where(succ, 0.0, -1.0),
                "terminated": succ.clone(),
                "truncated": last & ~success,
                "done": last.clone(),
                "success": succ.clone(),
            },
        },
        [length],
    )


def make_batches(
    num_envs: int, frames: int, num_batches: int, *, seed: int = 0, gsm: bool = False
) -> tuple[list[TensorDict], dict[int, list[int]]]:
    """Collector-like [N, T] batches with staggered episode lengths per env.

    Returns the batches and, per env, the lengths of the episodes that complete in them.
    """
    g = torch.Generator().manual_seed(seed)
    rows, complete = [], {}
    for e in range(num_envs):
        eps, total, q = [], 0, 0
        while total < frames * num_batches:
            length = int(torch.randint(1, 13, (1,), generator=g)) + e
            success = bool(torch.rand(1, generator=g) < 0.5)
            catch = int(torch.randint(0, length, (1,), generator=g)) if gsm else None
            eps.append(_episode(e, q, length, success, catch))
            total, q = total + length, q + 1
        stream = torch.cat(eps)[: frames * num_batches]
        rows.append(stream)
        lens = [ep.shape[0] for ep in eps]
        done_at = torch.cumsum(torch.tensor(lens), 0)
        complete[e] = [
            n for n, d in zip(lens, done_at.tolist(), strict=True) if d <= frames * num_batches
        ]
    full = torch.stack(rows)  # [N, frames * num_batches]
    return [full[:, b * frames : (b + 1) * frames] for b in range(num_batches)], complete


def fill(buffer: HindsightReplayBuffer, batches: list[TensorDict]) -> int:
    return sum(buffer.extend_trajectories(b).num_episodes for b in batches)


def make_buffer(**kw) -> HindsightReplayBuffer:
    kw.setdefault("capacity", 10_000)
    kw.setdefault("seed", 0)
    return HindsightReplayBuffer(compute_reward=compute_reward, **kw)


def decode_goal(goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(env, episode, step + 1) a synthetic achieved goal was reached at."""
    code = goal[:, 0].round().long()
    return code // 100, code % 100, goal[:, 1].round().long()


def test_write_path_counts_and_lengths_per_env() -> None:
    batches, complete = make_batches(3, 7, 6)
    rb = make_buffer()
    lengths, envs = [], []
    for b in batches:
        out = rb.extend_trajectories(b)
        assert out.lengths.shape == (out.num_episodes,)
        lengths += out.lengths.tolist()
        envs += out.env_ids.tolist()
    for e in range(3):
        assert [n for n, env in zip(lengths, envs, strict=True) if env == e] == complete[e]
    assert len(rb) == sum(sum(v) for v in complete.values())
    sample = rb.sample(64)
    assert sample.get("collector", None) is None


def test_episode_stats_success_and_return() -> None:
    ep = _episode(0, 0, 5, success=True, catch=None)
    rb = make_buffer()
    out = rb.extend_trajectories(ep.unsqueeze(0))
    assert out.num_episodes == 1
    assert out.successes.tolist() == [True]
    assert out.returns.tolist() == [-4.0]


def _check_future_goals(sample: TensorDict) -> None:
    e, q, s = sample["observation"].round().long().unbind(-1)
    relabelled = sample[RELABELLED].squeeze(-1)
    ge, gq, gs = decode_goal(sample["desired_goal"])
    # Successful episodes' last next achieved goal is the real target, not a coded goal.
    coded = sample["desired_goal"][:, 0] >= 0
    r = relabelled & coded
    assert torch.equal(ge[r], e[r]), "goal from another env"
    assert torch.equal(gq[r], q[r]), "goal from another episode"
    assert bool((gs[r] >= s[r] + 1).all()), "goal from a step before t"
    assert torch.equal(sample["desired_goal"], sample["next", "desired_goal"])


@pytest.mark.parametrize("num_envs", [1, 3])
def test_future_goals_same_episode_step_at_or_after_t(num_envs: int) -> None:
    batches, _ = make_batches(num_envs, 5, 12, seed=1)
    rb = make_buffer()
    fill(rb, batches)
    sample = rb.sample(4096)
    _check_future_goals(sample)
    frac = sample[RELABELLED].float().mean().item()
    assert abs(frac - relabel_probability(4)) < 0.03
    # Not relabelled: the real goal, untouched.
    keep = ~sample[RELABELLED].squeeze(-1)
    assert bool((sample["desired_goal"][keep] < 0).all())


def test_goal_index_bookkeeping_matches_data() -> None:
    batches, _ = make_batches(3, 4, 10, seed=2)
    rb = make_buffer()
    fill(rb, batches)
    sample = rb.sample(2048)
    es = rb.episode_sampler
    idx, gidx = sample["index"], sample[GOAL_INDEX]
    assert torch.equal(es.episode[idx], es.episode[gidx])
    assert torch.equal(es.env[idx], es.env[gidx])
    assert bool((es.step[gidx] >= es.step[idx]).all())
    stored = rb.storage[gidx]["next", "achieved_goal"]
    r = sample[RELABELLED].squeeze(-1)
    assert torch.equal(sample["desired_goal"][r], stored[r])


@pytest.mark.parametrize("strategy", ["future", "episode"])
def test_relabelled_reward_and_terminated_consistent(strategy: str) -> None:
    batches, _ = make_batches(3, 6, 10, seed=3)
    rb = make_buffer(strategy=strategy)
    fill(rb, batches)
    sample = rb.sample(4096)
    reward = compute_reward(sample["next", "achieved_goal"], sample["desired_goal"])
    assert torch.equal(sample["next", "reward"], reward)
    reached = reward == 0
    assert torch.equal(sample["next", "terminated"], reached)
    assert torch.equal(sample["next", "done"], reached | sample["next", "truncated"])
    r = sample[RELABELLED].squeeze(-1)
    # Relabelled with its own next achieved goal: a success, terminal (the original kept it not).
    own = r & (sample[GOAL_INDEX] == sample["index"])
    assert own.any() and bool(sample["next", "terminated"][own].all())
    if strategy == "episode":
        # An env success relabelled to an earlier goal is no longer terminal.
        moved = r & sample["next", "success"].squeeze(-1) & (reward.squeeze(-1) < 0)
        assert moved.any() and not bool(sample["next", "terminated"][moved].any())


def test_original_semantics_keep_env_terminal_flag() -> None:
    batches, _ = make_batches(2, 6, 8, seed=3)
    rb = make_buffer(terminal_on_relabelled_success=False)
    fill(rb, batches)
    sample = rb.sample(2048)
    stored = rb.storage[sample["index"]]
    assert torch.equal(sample["next", "terminated"], stored["next", "terminated"])


def test_final_uses_last_achieved_goal() -> None:
    batches, _ = make_batches(3, 5, 8, seed=4)
    rb = make_buffer(strategy="final")
    fill(rb, batches)
    sample = rb.sample(2048)
    es = rb.episode_sampler
    r = sample[RELABELLED].squeeze(-1)
    gidx = sample[GOAL_INDEX][r]
    assert torch.equal(es.step[gidx], es.length[gidx] - 1)
    assert torch.equal(es.episode[gidx], es.episode[sample["index"][r]])
    last = rb.storage[gidx]["next", "achieved_goal"]
    assert torch.equal(sample["desired_goal"][r], last)


def test_episode_strategy_stays_in_episode() -> None:
    batches, _ = make_batches(3, 5, 8, seed=5)
    rb = make_buffer(strategy="episode")
    fill(rb, batches)
    sample = rb.sample(4096)
    es = rb.episode_sampler
    idx, gidx = sample["index"], sample[GOAL_INDEX]
    assert torch.equal(es.episode[idx], es.episode[gidx])
    assert bool((es.step[gidx] < es.step[idx]).any()), "episode strategy never looks back"


def test_strategy_none_leaves_everything_untouched() -> None:
    batches, _ = make_batches(3, 5, 8, seed=6)
    rb = HindsightReplayBuffer(capacity=10_000, strategy="none", seed=0)
    fill(rb, batches)
    sample = rb.sample(512)
    stored = rb.storage[sample["index"]]
    for key in [
        "desired_goal",
        ("next", "desired_goal"),
        ("next", "reward"),
        ("next", "terminated"),
    ]:
        assert torch.equal(sample[key], stored[key])
    assert RELABELLED not in sample.keys(True)


def test_past_capacity_samples_only_intact_episodes() -> None:
    batches, _ = make_batches(3, 7, 40, seed=7)  # ~840 steps into capacity 97: ~9 wraps
    rb = make_buffer(capacity=97)
    for b in batches:
        rb.extend_trajectories(b)
        if rb.num_sampleable == 0:
            continue
        sample = rb.sample(256)
        es = rb.episode_sampler
        idx = sample["index"]
        # The whole episode of every sampled slot is still in the storage.
        start = (idx - es.step[idx]) % 97
        assert torch.equal(es.episode[start], es.episode[idx])
        assert bool((es.step[start] == 0).all())
        _check_future_goals(sample)
        if es.num_written > 97:  # at most one episode (<= 14 steps) is partly overwritten
            assert rb.num_sampleable > 97 - 14


def test_gsm_stage_respected_around_the_catch() -> None:
    # "reach" sub-goals: the synthetic goals are codes, not positions (catch is tested below).
    batches, _ = make_batches(3, 6, 12, seed=8, gsm=True)
    rb = make_buffer(goal_switching=True, strategy="future", gsm_subgoal="reach")
    fill(rb, batches)
    sample = rb.sample(8192)
    es = rb.episode_sampler
    idx, gidx = sample["index"], sample[GOAL_INDEX]
    carry = rb.storage[idx]["state", "carrying"].squeeze(-1)
    goal_carry = rb.storage[gidx]["state", "carrying"].squeeze(-1)
    r = sample[RELABELLED].squeeze(-1)
    assert torch.equal(carry[r], goal_carry[r]), "goal from the other stage"
    assert torch.equal(es.episode[idx], es.episode[gidx])
    assert bool((es.step[gidx] >= es.step[idx]).all())
    next_carry = sample["next", "state", "carrying"].squeeze(-1)
    catch = ~carry & next_carry
    real = ~r
    # Catch transition, real goal: trained on the supply, reward 0, bootstraps into the target.
    c = catch & real
    assert c.any()
    stored = rb.storage[idx]
    assert torch.equal(sample["desired_goal"][c], stored["desired_goal"][c])
    assert torch.equal(sample["next", "desired_goal"][c], stored["next", "desired_goal"][c])
    assert not torch.equal(sample["desired_goal"][c], sample["next", "desired_goal"][c])
    assert bool((sample["next", "reward"][c] == 0).all())
    assert not bool(sample["next", "terminated"][c].any())
    # Pre-catch, real goal, not the catch: -1 per step, never terminal.
    p = ~carry & ~next_carry & real
    assert p.any() and bool((sample["next", "reward"][p] == -1).all())
    assert not bool(sample["next", "terminated"][p].any())
    # Relabelled catch transitions with 'future' can only take their own next achieved goal.
    rc = catch & r
    assert rc.any() and torch.equal(gidx[rc], idx[rc])
    assert bool((sample["next", "reward"][rc] == 0).all())
    # Every other row: reward against the goal it is trained on.
    other = ~(real & ~carry)
    reward = compute_reward(sample["next", "achieved_goal"], sample["desired_goal"])
    assert torch.equal(sample["next", "reward"][other], reward[other])
    post_real = carry & real
    assert torch.equal(sample["next", "terminated"][post_real], reward[post_real] == 0)


def test_without_gsm_goals_cross_the_catch() -> None:
    batches, _ = make_batches(2, 6, 12, seed=8, gsm=True)
    rb = make_buffer(goal_switching=False)
    fill(rb, batches)
    sample = rb.sample(8192)
    idx, gidx = sample["index"], sample[GOAL_INDEX]
    carry = rb.storage[idx]["state", "carrying"].squeeze(-1)
    goal_carry = rb.storage[gidx]["state", "carrying"].squeeze(-1)
    assert bool((carry != goal_carry).any())


def test_same_seed_same_batches() -> None:
    batches, _ = make_batches(3, 5, 8, seed=9)
    a, b, c = make_buffer(seed=7), make_buffer(seed=7), make_buffer(seed=8)
    for rb in (a, b, c):
        fill(rb, batches)
    for _ in range(3):
        sa, sb, sc = a.sample(128), b.sample(128), c.sample(128)
        assert (sa == sb).all()
    assert not torch.equal(sa["index"], sc["index"])


def test_sample_minibatches_is_one_sample_cut_into_minibatches() -> None:
    """``sample_minibatches(b, n)`` is ``sample(n * b)`` cut into n minibatches of b rows (so
    every row is an independent uniform, relabelled draw), without torchrl's batch-size warning."""
    batches, _ = make_batches(3, 5, 12, seed=4)
    a, b = make_buffer(seed=5), make_buffer(seed=5)
    for rb in (a, b):
        fill(rb, batches)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pieces = a.sample_minibatches(64, 5)
    whole = b.sample(5 * 64)
    assert len(pieces) == 5
    for i, piece in enumerate(pieces):
        assert piece.batch_size == piece["next"].batch_size == torch.Size([64])
        assert (piece == whole[i * 64 : (i + 1) * 64]).all()
        _check_future_goals(piece)
    assert (pieces.concatenated == whole).all()
    assert all(
        bool((p == q).all()) for p, q in zip(pieces[3:], (pieces[3], pieces[4]), strict=True)
    )
    assert (pieces[-1] == whole[4 * 64 :]).all()
    with pytest.raises(IndexError, match="minibatch 5 of 5"):
        pieces[5]
    assert len(a.sample_minibatches(32, 1)) == 1
    # The pieces differ from one another: independent draws, not one minibatch repeated.
    assert not torch.equal(pieces[0]["index"], pieces[1]["index"])


@pytest.mark.parametrize("bad", [{"batch_size": 0}, {"num_batches": -1}, {"num_batches": 2.0}])
def test_sample_minibatches_rejects_bad_sizes(bad: dict) -> None:
    batches, _ = make_batches(2, 5, 6, seed=4)
    rb = make_buffer()
    fill(rb, batches)
    args = {"batch_size": 8, "num_batches": 2, **bad}
    name = next(iter(bad))
    with pytest.raises(ValueError, match=f"{name}=.*positive int"):
        rb.sample_minibatches(**args)


def _load_into(other, rb, how: str, tmp_path) -> None:
    """Load ``rb``'s contents into ``other``: through ``state_dict`` or ``dumps``/``loads``."""
    if how == "state_dict":
        other.load_state_dict(rb.state_dict())
    else:
        rb.dumps(tmp_path / "rb")
        other.loads(tmp_path / "rb")


@pytest.mark.parametrize("how", ["state_dict", "dumps"])
def test_save_load_round_trip_identical_samples(how: str, tmp_path) -> None:
    batches, _ = make_batches(3, 5, 10, seed=10)
    kw = {"capacity": 61, "goal_switching": False}
    rb = make_buffer(**kw)
    fill(rb, batches[:7])  # past capacity, with partial episodes pending
    assert bool(rb.pending_steps.any())
    rb.sample(32)
    other = make_buffer(seed=123, **kw)
    _load_into(other, rb, how, tmp_path)
    assert (rb.sample(128) == other.sample(128)).all()
    # Partial episodes resumed: the next writes complete the same episodes in both.
    for b in batches[7:]:
        out_a, out_b = rb.extend_trajectories(b), other.extend_trajectories(b)
        assert torch.equal(out_a.lengths, out_b.lengths)
    assert (rb.sample(128) == other.sample(128)).all()
    assert rb.num_sampleable == other.num_sampleable


def test_memmap_storage(tmp_path) -> None:
    batches, _ = make_batches(2, 5, 6, seed=11)
    rb = make_buffer(storage="memmap", scratch_dir=tmp_path / "mm")
    fill(rb, batches)
    _check_future_goals(rb.sample(512))
    # The direct leaf writes land in the memory-mapped files as in RAM storage.
    ram = make_buffer()
    fill(ram, batches)
    n = len(ram)
    assert len(rb) == n
    for key in ram.storage._storage.keys(True, True):
        assert torch.equal(rb.storage._storage[key][:n], ram.storage._storage[key][:n]), key


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="strategy='later'"):
        make_buffer(strategy="later")
    with pytest.raises(ValueError, match="k=-1"):
        make_buffer(k=-1)
    with pytest.raises(ValueError, match="needs compute_reward"):
        HindsightReplayBuffer(capacity=10)
    rb = make_buffer(goal_switching=True)
    with pytest.raises(KeyError, match="carrying"):
        rb.extend_trajectories(_episode(0, 0, 3, False, None).exclude("state").unsqueeze(0))
    rb = make_buffer()
    rb.extend_trajectories(make_batches(3, 4, 1)[0][0])
    with pytest.raises(ValueError, match="2 envs"):
        rb.extend_trajectories(make_batches(2, 4, 1)[0][0])
    with pytest.raises(KeyError, match="observation"):
        rb.extend_trajectories(make_batches(3, 4, 1)[0][0].exclude("observation"))
    with pytest.raises(ValueError, match=r"batch shape \[N, T\] or \[N\], got \(3, 4, 1\)"):
        rb.extend_trajectories(make_batches(3, 4, 1)[0][0].unsqueeze(-1))
    small = make_buffer(capacity=5)
    with pytest.raises(ValueError, match="episode of 6 steps exceeds capacity 5"):
        small.extend_trajectories(_episode(0, 0, 6, False, None).unsqueeze(0))


def test_real_direct_env_rollouts_through_collector() -> None:
    envs = pytest.importorskip("hermpdqn.envs.direct")  # written in parallel; skip until it exists
    from torchrl.collectors import Collector

    env = envs.DirectNavigationEnv(num_envs=3, seed=0, max_steps=20)
    collector = Collector(env, policy=None, frames_per_batch=3 * 15, total_frames=3 * 15 * 8)
    rb = HindsightReplayBuffer(
        capacity=200,
        compute_reward=env.compute_reward,
        successes_terminate=env.successes_terminate,
        exclude_keys=(),  # keep the collector's traj_ids to check episode identity
        seed=0,
    )
    completed = sum(rb.extend_trajectories(td).num_episodes for td in collector)
    collector.shutdown()
    assert completed >= 3
    sample = rb.sample(1024)
    idx, gidx = sample["index"], sample[GOAL_INDEX]
    stored, goal_rows = rb.storage[idx], rb.storage[gidx]
    # Same trajectory of the same env (the collector's own ids), a step at or after t.
    assert torch.equal(stored["collector", "traj_ids"], goal_rows["collector", "traj_ids"])
    assert bool((rb.episode_sampler.step[gidx] >= rb.episode_sampler.step[idx]).all())
    reward = env.compute_reward(sample["next", "achieved_goal"], sample["desired_goal"])
    assert torch.equal(sample["next", "reward"], reward)
    # Real goals: the recomputed reward and terminal flag are the env's own.
    real = ~sample[RELABELLED].squeeze(-1)
    assert torch.equal(sample["next", "reward"][real], stored["next", "reward"][real])
    assert torch.equal(sample["next", "terminated"][real], stored["next", "terminated"][real])


# ------------------------------------------------------------------ fast write path vs reference
class ReferenceBuffer(HindsightReplayBuffer):
    """The simple write path the fast one must match: per-env lists of single steps, a Python
    loop over steps then envs (so episodes complete by step, then env index), one torchrl
    ``extend`` and one hand-built bookkeeping registration per episode."""

    def extend_trajectories(self, tensordict: TensorDict):  # type: ignore[override]
        from hermpdqn.data import EpisodesWritten

        td = tensordict.exclude(*self.exclude_keys)
        if td.batch_dims == 1:
            td = td.unsqueeze(1)
        n, t = td.batch_size
        if not hasattr(self, "_ref_partial"):
            self._ref_partial = [[] for _ in range(n)]
        lengths, successes, returns, env_ids = [], [], [], []
        for s in range(t):
            for e in range(n):
                row = td[e, s].clone()
                self._ref_partial[e].append(row)
                if not bool(row["next", "done"].all()):
                    continue
                episode = torch.stack(self._ref_partial[e])
                self._ref_partial[e] = []
                length = episode.shape[0]
                index = self.extend(episode)
                stage = [bool(c) for c in episode["state", "carrying"].reshape(-1)]
                lo, hi = [], []
                for i in range(length):
                    a = i
                    while a > 0 and (
                        not self.relabeller.goal_switching or stage[a - 1] == stage[i]
                    ):
                        a -= 1
                    b = i
                    while b < length - 1 and (
                        not self.relabeller.goal_switching or stage[b + 1] == stage[i]
                    ):
                        b += 1
                    lo.append(i - a)
                    hi.append(b - i)
                self._sampler.register(
                    index,
                    step=torch.arange(length),
                    length=torch.full((length,), length),
                    lo=torch.tensor(lo),
                    hi=torch.tensor(hi),
                    episode=torch.full((length,), self._episode_counter),
                    env=torch.full((length,), e),
                )
                self._episode_counter += 1
                lengths.append(length)
                successes.append(bool(episode["next", "success"][-1]))
                returns.append(float(episode["next", "reward"].sum()))
                env_ids.append(e)
        return EpisodesWritten(
            len(lengths),
            torch.tensor(lengths, dtype=torch.int64),
            torch.tensor(successes, dtype=torch.bool),
            torch.tensor(returns, dtype=torch.float32),
            torch.tensor(env_ids, dtype=torch.int64),
        )


def short_episode_batches(
    num_envs: int, frames: int, num_batches: int, *, seed: int, max_len: int, gsm: bool
) -> list[TensorDict]:
    """Like :func:`make_batches`, but episodes of 1..max_len steps (several per env per batch)."""
    g = torch.Generator().manual_seed(seed)
    rows = []
    for e in range(num_envs):
        eps, total, q = [], 0, 0
        while total < frames * num_batches:
            length = int(torch.randint(1, max_len + 1, (1,), generator=g))
            success = bool(torch.rand(1, generator=g) < 0.5)
            catch = int(torch.randint(0, length, (1,), generator=g)) if gsm else None
            eps.append(_episode(e, q % 100, length, success, catch))
            total, q = total + length, q + 1
        rows.append(torch.cat(eps)[: frames * num_batches])
    full = torch.stack(rows)
    return [full[:, b * frames : (b + 1) * frames] for b in range(num_batches)]


def assert_same_buffers(fast: HindsightReplayBuffer, ref: HindsightReplayBuffer) -> None:
    assert len(fast) == len(ref)
    n = len(ref)
    if n:
        a, b = fast.storage._storage[:n], ref.storage._storage[:n]
        assert set(a.keys(True, True)) == set(b.keys(True, True))
        for key in b.keys(True, True):
            assert torch.equal(a[key], b[key]), key
    fs, rs = fast.episode_sampler, ref.episode_sampler
    for name in ("step", "length", "lo", "hi", "episode", "env"):
        assert torch.equal(getattr(fs, name)[:n], getattr(rs, name)[:n]), name
    assert (fs.num_written, fs.valid_start, fs.valid_len) == (
        rs.num_written,
        rs.valid_start,
        rs.valid_len,
    )
    assert fast._writer._cursor == ref._writer._cursor
    assert fast._writer._write_count == ref._writer._write_count


def assert_same_written(out, expected) -> None:
    assert out.num_episodes == expected.num_episodes
    for name in ("lengths", "successes", "returns", "env_ids"):
        got, want = getattr(out, name), getattr(expected, name)
        assert got.dtype == want.dtype, name
        assert torch.equal(got, want), name


@pytest.mark.parametrize(
    ("num_envs", "frames", "steps", "max_len", "gsm", "capacity"),
    [
        (1, 1, 260, 100, False, 500),  # the paper's sequential loop; ring growth past 64 steps
        (3, 1, 90, 5, True, 40),  # one step per call, staggered ends, many wraps
        (4, 7, 70, 2, True, 23),  # T > 1 with 1-2 step episodes: several ends per env per batch
        (5, 10, 40, 1, False, 16),  # every step ends an episode; one call writes > capacity rows
        (3, 4, 260, 90, True, 1000),  # episodes longer than the initial ring
    ],
)
def test_fast_write_path_matches_reference(
    num_envs: int, frames: int, steps: int, max_len: int, gsm: bool, capacity: int
) -> None:
    batches = short_episode_batches(
        num_envs, frames, steps // frames, seed=num_envs * 31 + frames, max_len=max_len, gsm=gsm
    )
    kw = {"capacity": capacity, "goal_switching": gsm, "seed": 3}
    fast, ref = make_buffer(**kw), ReferenceBuffer(compute_reward=compute_reward, **kw)
    half = len(batches) // 2
    for i, b in enumerate(batches):
        if i == half:  # resume the fast buffer mid-stream, partial episodes included
            resumed = make_buffer(**{**kw, "seed": 99})
            resumed.load_state_dict(fast.state_dict())
            fast = resumed
        out, expected = fast.extend_trajectories(b), ref.extend_trajectories(b)
        assert_same_written(out, expected)
        assert_same_buffers(fast, ref)
    assert ref.episode_sampler.num_written > 0
    assert torch.equal(fast.pending_steps, torch.tensor([len(p) for p in ref._ref_partial]))
    if fast.num_sampleable:
        assert (fast.sample(64) == ref.sample(64)).all()


def test_single_step_batches_match_reference() -> None:
    """[N] batches (one step, no time dim) go through the same path."""
    batches = short_episode_batches(3, 1, 60, seed=5, max_len=6, gsm=False)
    fast, ref = (
        make_buffer(capacity=50),
        ReferenceBuffer(compute_reward=compute_reward, capacity=50, seed=0),
    )
    for b in batches:
        step = b[:, 0]
        assert_same_written(fast.extend_trajectories(step), ref.extend_trajectories(step))
    assert_same_buffers(fast, ref)


def test_batches_of_varying_length_match_reference() -> None:
    """T changing between calls: ring slices wrap around its end."""
    (stream,) = short_episode_batches(3, 400, 1, seed=8, max_len=40, gsm=True)
    kw = {"capacity": 300, "goal_switching": True, "seed": 0}
    fast, ref = make_buffer(**kw), ReferenceBuffer(compute_reward=compute_reward, **kw)
    s, i = 0, 0
    while s < stream.shape[1]:
        t = (3, 1, 7, 2, 10)[i % 5]
        b = stream[:, s : s + t]
        assert_same_written(fast.extend_trajectories(b), ref.extend_trajectories(b))
        s, i = s + t, i + 1
    assert_same_buffers(fast, ref)
    assert fast._staging.length % 3 == 0  # sized for the first T = 3: later slices wrap


def test_write_path_keeps_no_reference_to_the_batch() -> None:
    """The collector may reuse its output tensors: staged steps must be copies."""
    batches = short_episode_batches(2, 3, 8, seed=6, max_len=9, gsm=False)
    fast, ref = (
        make_buffer(),
        ReferenceBuffer(compute_reward=compute_reward, capacity=10_000, seed=0),
    )
    for b in batches:
        mine = b.clone()
        fast.extend_trajectories(mine)
        ref.extend_trajectories(b)
        mine.apply_(lambda x: x.zero_())  # the caller overwrites its buffers
    assert_same_buffers(fast, ref)


def _stage1_rows() -> TensorDict:
    """Hand-built relay rows (GSM on) around a goal at (0.5, 0.5); columns documented per row.

    0 pre-catch, CATCH at 0.05 from the goal (within the 0.09 catch radius), flies off to 0.2
    1 pre-catch, TURN ending exactly on the goal
    2 pre-catch, CATCH at 0.1 from the goal (outside the catch radius), ends on the goal
    3 carrying, MOVE delivering the supply to 0.03 from the goal (stage 2: reaching it)
    4 carrying, CATCH at the goal (a no-op hover while carrying), ends 0.2 away
    """
    pos = torch.tensor([[0.55, 0.5], [0.3, 0.3], [0.6, 0.5], [0.4, 0.4], [0.5, 0.5]])
    nxt = torch.tensor([[0.7, 0.5], [0.5, 0.5], [0.5, 0.5], [0.53, 0.5], [0.7, 0.5]])
    carrying = torch.tensor([False, False, False, True, True]).unsqueeze(-1)
    b = pos.shape[0]
    flag = torch.zeros(b, 1, dtype=torch.bool)
    return TensorDict(
        {
            "achieved_goal": pos,
            "desired_goal": torch.full((b, 2), -0.8),
            "action": {
                "action_type": torch.tensor([2, 1, 2, 0, 2]),
                "action_params": torch.zeros(b, 2),
            },
            "state": {"carrying": carrying},
            "next": {
                "achieved_goal": nxt,
                "desired_goal": torch.full((b, 2), -0.8),
                "reward": torch.full((b, 1), -1.0),
                "terminated": flag.clone(),
                "truncated": flag.clone(),
                "done": flag.clone(),
                "success": flag.clone(),
                "state": {"carrying": carrying.clone()},
            },
        },
        batch_size=[b],
    )


def _relay_reward(achieved: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
    reached = ((achieved - desired) ** 2).sum(-1, keepdim=True) < 0.06**2
    return reached.float() - 1.0


@pytest.mark.parametrize(
    ("subgoal", "rewards"),
    [
        # "catch": a stage-1 hindsight goal counts as reached only by a CATCH near it.
        ("catch", [0.0, -1.0, -1.0, 0.0, -1.0]),
        # "reach" (original code): ending a step within the goal radius counts, whatever the action.
        ("reach", [-1.0, 0.0, 0.0, 0.0, -1.0]),
    ],
)
def test_gsm_subgoal_rule_on_hand_built_rows(subgoal: str, rewards: list[float]) -> None:
    relabeller = HindsightRelabeller(_relay_reward, goal_switching=True, gsm_subgoal=subgoal)
    rows = _stage1_rows()
    goal = torch.tensor([0.5, 0.5]).expand(5, 2)
    out = relabeller.relabel(rows, goal, torch.ones(5, dtype=torch.bool))
    expected = torch.tensor(rewards).unsqueeze(-1)
    assert torch.equal(out["next", "reward"], expected)
    assert torch.equal(out["next", "terminated"], expected == 0)
    assert torch.equal(out["next", "done"], expected == 0)
    assert torch.equal(out["desired_goal"], goal) and torch.equal(out["next", "desired_goal"], goal)


def test_gsm_subgoal_leaves_real_goals_alone() -> None:
    """Rows keeping their real goal follow case 3 / the env, whatever the sub-goal rule."""
    outs = []
    for subgoal in ("catch", "reach"):
        rows = _stage1_rows()
        rows["next", "state", "carrying"][0] = True  # row 0 is now the real catch transition
        relabeller = HindsightRelabeller(_relay_reward, goal_switching=True, gsm_subgoal=subgoal)
        outs.append(
            relabeller.relabel(rows, rows["desired_goal"], torch.zeros(5, dtype=torch.bool))
        )
    for out in outs:
        assert out["next", "reward"].squeeze(-1).tolist() == [0.0, -1.0, -1.0, -1.0, -1.0]
        assert not bool(out["next", "terminated"].any())


def test_gsm_subgoal_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="gsm_subgoal='touch'"):
        HindsightRelabeller(_relay_reward, goal_switching=True, gsm_subgoal="touch")
    with pytest.raises(ValueError, match="catch_radius=0"):
        HindsightRelabeller(_relay_reward, goal_switching=True, catch_radius=0)


def test_fast_row_gather_equals_torchrl_storage_indexing() -> None:
    """The per-leaf index_select sample path returns exactly ``storage[index]``."""
    batches, _ = make_batches(3, 6, 12, seed=8, gsm=True)
    rb = make_buffer(goal_switching=True, strategy="none")
    fill(rb, batches)
    assert rb._can_gather_rows()
    index = torch.randint(len(rb), (257,), generator=torch.Generator().manual_seed(0))
    fast, ref = rb._gather_rows(index), rb.storage[index]
    assert fast.batch_size == ref.batch_size == torch.Size([257])
    assert set(fast.keys(True, True)) == set(ref.keys(True, True))
    for key in ref.keys(True, True):
        assert fast.get(key).dtype == ref.get(key).dtype
        assert torch.equal(fast.get(key), ref.get(key)), key
    for key in ref.keys(True):
        if not isinstance(ref.get(key), torch.Tensor):
            assert fast.get(key).batch_size == ref.get(key).batch_size, key
    # writing after a sample (the storage may be refilled) is seen by the next sample
    fill(rb, make_batches(3, 6, 12, seed=9, gsm=True)[0])
    assert torch.equal(rb._gather_rows(index)["observation"], rb.storage[index]["observation"])


def _row_blocks(rb: HindsightReplayBuffer) -> dict[torch.dtype, torch.Tensor]:
    return {block.dtype: block for block, _ in rb.storage._blocks}


@pytest.mark.parametrize("how", ["fresh", "state_dict", "dumps"])
def test_stored_leaves_of_a_dtype_share_one_row_block(how: str, tmp_path) -> None:
    """Each dtype's leaves are column views of one [capacity, columns] tensor, so a stored row
    of them is adjacent in memory: after the first write, and after either way of loading."""
    batches, _ = make_batches(3, 6, 12, seed=8, gsm=True)
    rb = make_buffer(goal_switching=True)
    fill(rb, batches)
    if how != "fresh":
        other = make_buffer(goal_switching=True)
        _load_into(other, rb, how, tmp_path)
        assert (other.sample(64) == rb.sample(64)).all()
        rb = other
    blocks = _row_blocks(rb)
    root = rb.storage.root
    leaves = list(root.items(include_nested=True, leaves_only=True))
    assert {leaf.dtype for _, leaf in leaves} == set(blocks)
    for key, leaf in leaves:
        block = blocks[leaf.dtype]
        assert block.shape[0] == rb.capacity
        assert leaf.untyped_storage().data_ptr() == block.untyped_storage().data_ptr(), key
    # the columns of a dtype are its leaves' widths, none shared
    for dtype, block in blocks.items():
        assert block.shape[1] == sum(leaf[0].numel() for _, leaf in leaves if leaf.dtype == dtype)


def test_row_block_gather_equals_per_leaf_index_select() -> None:
    """The sample path's reader gives exactly each leaf's ``index_select``: values, dtypes,
    shapes and a contiguous layout, for every leaf and for a restricted subset of them; a leaf
    torchrl replaced (outside the blocks now) is read on its own."""
    batches, _ = make_batches(3, 6, 12, seed=8, gsm=True)
    rb = make_buffer(goal_switching=True)
    fill(rb, batches)
    storage = rb.storage
    root = storage.root
    all_keys = [tuple(k) if isinstance(k, tuple) else (k,) for k in root.keys(True, True)]
    index = torch.randint(len(rb), (301,), generator=torch.Generator().manual_seed(1))
    subset = all_keys[1::3]
    replaced = all_keys[2]
    for keys_ in (all_keys, subset, "replaced"):
        if keys_ == "replaced":
            root.set(replaced, root.get(replaced).clone() + 1)
            keys_ = all_keys
        got = storage.row_gather(keys_)(index)
        for key, tensor in zip(keys_, got, strict=True):
            want = root.get(key).index_select(0, index)
            assert tensor.dtype == want.dtype and tensor.shape == want.shape, key
            assert tensor.is_contiguous(), key
            assert torch.equal(tensor, want), key


def test_memmap_storage_samples_through_torchrl(tmp_path) -> None:
    batches, _ = make_batches(3, 6, 12, seed=8)
    rb = make_buffer(storage="memmap", scratch_dir=tmp_path)
    fill(rb, batches)
    assert not rb._can_gather_rows()
    assert rb.sample(16).batch_size == torch.Size([16])


@pytest.mark.parametrize("gsm", [False, True])
def test_restricted_sample_keys_give_the_same_rows_of_fewer_leaves(gsm: bool) -> None:
    """restrict_sample_keys drops unread leaves from samples and changes nothing else: same
    indices, same relabelling, the same values at every kept key."""
    from hermpdqn import keys

    batches, _ = make_batches(3, 6, 12, seed=4, gsm=gsm)
    full, lean = make_buffer(goal_switching=gsm), make_buffer(goal_switching=gsm)
    for rb in (full, lean):
        fill(rb, batches)
    loss_keys = ["observation", ("next", "observation"), keys.ACTION_PARAMS]
    lean.restrict_sample_keys(loss_keys)
    expected = {("observation",), ("next", "observation"), tuple(keys.ACTION_PARAMS)}
    expected |= set(lean.relabeller.in_keys)
    assert lean.sample_keys == sorted(expected)
    assert ("state", "position") not in expected and ("next", "done") not in expected

    def leaves(td: TensorDict) -> set[tuple[str, ...]]:
        return {(k,) if isinstance(k, str) else tuple(k) for k in td.keys(True, True)}

    # written by the sampler / the relabeller, whatever was gathered
    written = {
        ("index",),
        tuple(GOAL_INDEX),
        tuple(RELABELLED),
        ("next", "done"),
        ("next", "reward"),
    }
    present = expected - {("reward",)}  # optional: these batches have no root reward
    for _ in range(3):
        a, b = full.sample_minibatches(32, 3), lean.sample_minibatches(32, 3)
        for sa, sb in zip(a, b, strict=True):
            assert leaves(sb) == present | written
            assert leaves(sa) - leaves(sb) >= {("state", "position"), ("next", "state", "position")}
            for key in leaves(sb):
                assert torch.equal(sa.get(key), sb.get(key)), key
    lean.restrict_sample_keys(None)  # every key again
    assert lean.sample_keys is None
    assert leaves(lean.sample(8)) == leaves(full.sample(8))


def test_restricted_sample_keys_name_a_missing_key() -> None:
    batches, _ = make_batches(2, 6, 4, seed=1)
    rb = make_buffer(sample_keys=["observation", ("next", "no_such_key")])
    fill(rb, batches)
    with pytest.raises(KeyError, match="no_such_key"):
        rb.sample(4)


def test_relabeller_in_keys_cover_what_relabel_reads() -> None:
    """relabel on a batch holding exactly in_keys works (a key it reads but does not list
    would raise here)."""
    batches, _ = make_batches(3, 6, 12, seed=2, gsm=True)
    for gsm, subgoal in ((False, "catch"), (True, "catch"), (True, "reach")):
        rb = make_buffer(goal_switching=gsm, gsm_subgoal=subgoal)
        fill(rb, batches)
        rl = rb.relabeller
        sample = rb.storage[torch.arange(16)]
        lean = sample.select(*rl.in_keys, strict=False)
        mask = torch.ones(16, dtype=torch.bool)
        rl.relabel(lean, sample["next", "achieved_goal"], mask)
