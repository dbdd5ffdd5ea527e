"""Hindsight replay buffer: per-env episode assembly, circular storage bookkeeping, sampling.

:class:`HindsightReplayBuffer` is a torchrl ``TensorDictReplayBuffer`` over a
``LazyTensorStorage`` (or ``LazyMemmapStorage``) and torchrl's round-robin writer. What it adds:

- a write path for collector output ``[N, T]`` (:meth:`HindsightReplayBuffer.extend_trajectories`)
  that keeps each env's partial episode and writes only complete episodes, so hindsight goals
  can come from the whole episode and one env's stream never mixes with another's;
- :class:`EpisodeSampler`, a torchrl ``Sampler`` holding the per-slot episode bookkeeping
  (step, length, stage segment, episode id, env id) and drawing uniformly from slots of
  *intact* episodes only: when the writer overwrites the head of the oldest episode, the rest
  of that episode is no longer sampled, so no goal ever comes from a (partly) overwritten one;
- relabelling with :class:`~hermpdqn.data.hindsight.HindsightRelabeller` inside ``_sample``.

Why inside ``_sample`` and not as a torchrl ``Transform``: a sample-time transform sees neither
the sampled storage indices nor the storage, and the goal step must be gathered from the
storage at ``index + offset``. ``_sample`` has both; the rest of torchrl's sample path
(batch size, locks, ``"index"`` in the output, prefetch) is kept.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from hermpdqn import keys
from hermpdqn.data.hindsight import (
    GOAL_INDEX,
    NEXT_ACHIEVED_GOAL,
    NEXT_CARRYING,
    NEXT_DONE,
    NEXT_REWARD,
    NEXT_SUCCESS,
    ComputeReward,
    HindsightRelabeller,
    Strategy,
    segment_offsets,
)

logger = logging.getLogger(__name__)

_BOOKKEEPING = ("step", "length", "lo", "hi", "episode", "env")


@dataclass(frozen=True)
class EpisodesWritten:
    """What one :meth:`HindsightReplayBuffer.extend_trajectories` call completed and stored.

    Attributes:
        num_episodes: episodes completed (and written) by this call; the training loop does U
            gradient steps per completed episode.
        lengths: [num_episodes] int64, steps of each completed episode.
        successes: [num_episodes] bool, whether the episode reached the task goal.
        returns: [num_episodes] float32, sum of the environment's task reward.
        env_ids: [num_episodes] int64, env of the batch that produced each episode.
    """

    num_episodes: int
    lengths: torch.Tensor
    successes: torch.Tensor
    returns: torch.Tensor
    env_ids: torch.Tensor


class EpisodeSampler(Sampler):
    """Uniform sampler over the transitions of intact episodes, with per-slot bookkeeping.

    The writer fills the circular storage contiguously (slot ``(cursor + i) % capacity``), one
    complete episode after another, so the steps of an episode occupy consecutive slots modulo
    the capacity and a goal step is ``(slot + offset) % capacity``. Per slot we keep the step in
    its episode, the episode length, the offsets ``lo``/``hi`` back/forward to the ends of its
    relabelling segment (the episode, or its GSM stage run), the episode id and the env id.

    Sampleable slots form one circular range ``[valid_start, valid_start + valid_len)``: from
    the first step of the oldest episode that is still whole to the last written slot.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._empty()

    def _empty(self) -> None:
        cap = self.capacity
        self.step = torch.zeros(cap, dtype=torch.int32)
        self.length = torch.zeros(cap, dtype=torch.int32)
        self.lo = torch.zeros(cap, dtype=torch.int32)
        self.hi = torch.zeros(cap, dtype=torch.int32)
        self.episode = torch.full((cap,), -1, dtype=torch.int64)
        self.env = torch.full((cap,), -1, dtype=torch.int32)
        self.num_written = 0
        self.valid_start = 0
        self.valid_len = 0

    def register(self, index: torch.Tensor, **fields: torch.Tensor) -> None:
        """Record the bookkeeping of the complete episodes just written at ``index``."""
        for name in _BOOKKEEPING:
            getattr(self, name)[index] = fields[name].to(getattr(self, name).dtype)
        self.num_written += int(index.numel())
        if self.num_written <= self.capacity:
            self.valid_start, self.valid_len = 0, self.num_written
            return
        # The slot after the last write is the oldest one; if it is not the first step of its
        # episode, that episode's head was overwritten: skip the rest of it.
        cursor = (int(index[-1]) + 1) % self.capacity
        step = int(self.step[cursor])
        skip = 0 if step == 0 else int(self.length[cursor]) - step
        self.valid_start = (cursor + skip) % self.capacity
        self.valid_len = self.capacity - skip

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        return self.valid_len

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if self.valid_len == 0:
            raise RuntimeError("cannot sample: the buffer holds no complete episode yet")
        r = torch.randint(self.valid_len, (batch_size,), generator=self._rng)
        return (r + self.valid_start) % self.capacity, {}

    def state_dict(self) -> dict[str, Any]:
        sd: dict[str, Any] = {name: getattr(self, name).clone() for name in _BOOKKEEPING}
        sd.update(
            num_written=self.num_written, valid_start=self.valid_start, valid_len=self.valid_len
        )
        return sd

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict["step"].shape[0] != self.capacity:
            raise ValueError(
                f"saved sampler has capacity {state_dict['step'].shape[0]}, this one {self.capacity}"
            )
        for name in _BOOKKEEPING:
            getattr(self, name).copy_(state_dict[name])
        self.num_written = int(state_dict["num_written"])
        self.valid_start = int(state_dict["valid_start"])
        self.valid_len = int(state_dict["valid_len"])

    def dumps(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        torch.save(self.state_dict(), path / "episode_sampler.pt")

    def loads(self, path: str | Path) -> None:
        self.load_state_dict(torch.load(Path(path) / "episode_sampler.pt", weights_only=True))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(capacity={self.capacity}, sampleable={self.valid_len})"


class HindsightReplayBuffer(TensorDictReplayBuffer):
    """Replay buffer with sample-time hindsight relabelling (paper §4.2-4.3, Algorithm 1).

    One class for all algorithms: ``strategy="none"`` gives plain replay for MP-DQN / P-DQN.

    Args:
        capacity: transitions held (circular; oldest episodes are overwritten first).
        compute_reward: the env's ``compute_reward(achieved_goal, desired_goal) -> [..., 1]``;
            required unless ``strategy="none"``.
        strategy: ``"future"`` (default), ``"final"``, ``"episode"`` or ``"none"``.
        k: hindsight goals per real transition; relabel probability ``k / (1 + k)``.
        successes_terminate: the env's ``successes_terminate``.
        goal_switching: relabel by GSM stage (relay task; needs ``("state", "carrying")``).
        terminal_on_relabelled_success: ``False`` reproduces the original code's flags.
        batch_size: default sample size.
        seed: seed of the buffer's own ``torch.Generator`` (indices and goals); ``None`` draws
            it from torch's global generator.
        storage: ``"tensor"`` (RAM) or ``"memmap"`` (``LazyMemmapStorage`` in ``scratch_dir``).
        scratch_dir: directory of the memory-mapped storage.
        exclude_keys: root keys of collector output not stored (collector metadata).
    """

    def __init__(
        self,
        *,
        capacity: int,
        compute_reward: ComputeReward | None = None,
        strategy: Strategy = "future",
        k: int = 4,
        successes_terminate: bool = True,
        goal_switching: bool = False,
        terminal_on_relabelled_success: bool = True,
        batch_size: int = 128,
        seed: int | None = None,
        storage: Literal["tensor", "memmap"] = "tensor",
        scratch_dir: str | Path | None = None,
        exclude_keys: tuple[NestedKey, ...] = ("collector",),
    ) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity={capacity!r} must be a positive int")
        if compute_reward is None:
            if strategy != "none":
                raise ValueError(f"strategy={strategy!r} needs compute_reward (env.compute_reward)")

            def compute_reward(a: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
                raise RuntimeError("strategy='none' never computes rewards")

        relabeller = HindsightRelabeller(
            compute_reward,
            strategy=strategy,
            k=k,
            successes_terminate=successes_terminate,
            goal_switching=goal_switching,
            terminal_on_relabelled_success=terminal_on_relabelled_success,
        )
        if storage == "tensor":
            store: Storage = LazyTensorStorage(capacity)
        elif storage == "memmap":
            store = LazyMemmapStorage(capacity, scratch_dir=scratch_dir)
        else:
            raise ValueError(f"storage={storage!r} is not one of ('tensor', 'memmap')")
        if seed is None:
            seed = int(torch.randint(2**62, (1,)).item())
        super().__init__(
            storage=store,
            sampler=EpisodeSampler(capacity),
            batch_size=batch_size,
            generator=torch.Generator().manual_seed(int(seed)),
        )
        self.capacity = capacity
        self.relabeller = relabeller
        self.exclude_keys = tuple(exclude_keys)
        self._partial: list[list[TensorDictBase]] = []
        self._episode_counter = 0

    # ----------------------------------------------------------------------------- write path
    @property
    def num_envs(self) -> int | None:
        """Number of env streams seen by :meth:`extend_trajectories` (None before the first)."""
        return len(self._partial) or None

    @property
    def num_sampleable(self) -> int:
        """Transitions of intact episodes, the ones sampling draws from."""
        return self._sampler.valid_len

    @property
    def episode_sampler(self) -> EpisodeSampler:
        """The sampler holding the per-slot episode bookkeeping."""
        return self._sampler

    def extend_trajectories(self, tensordict: TensorDictBase) -> EpisodesWritten:
        """Append collector output ``[N, T]`` (or one step ``[N]``); store episodes that ended.

        Each env's steps since its last ``("next", "done")`` are kept aside until that env's
        episode ends, then the whole episode is written (contiguously) in one storage write.
        Episodes may span any number of calls and end at different times per env.
        """
        td = tensordict
        if td.batch_dims == 1:
            td = td.unsqueeze(1)
        if td.batch_dims != 2:
            raise ValueError(
                f"expected collector output of batch shape [N, T] or [N], got {tuple(td.batch_size)}"
            )
        td = td.exclude(*self.exclude_keys)
        n, t = td.batch_size
        if not self._partial:
            self._check_keys(td)
            self._partial = [[] for _ in range(n)]
        elif n != len(self._partial):
            raise ValueError(f"batch has {n} envs, the buffer was fed {len(self._partial)} before")
        done = td.get(NEXT_DONE).reshape(n, t)
        episodes: list[TensorDictBase] = []
        env_ids: list[int] = []
        # Python over envs and episodes only (not over steps); finding the ends is one op.
        for env, ends in enumerate(_ends_per_row(done)):
            row = td[env]
            start = 0
            for end in ends:
                pieces = [*self._partial[env], row[start : end + 1]]
                self._partial[env] = []
                episodes.append(torch.cat(pieces) if len(pieces) > 1 else pieces[0])
                env_ids.append(env)
                start = end + 1
            if start < t:
                # Clone: the collector may reuse its output buffers between batches.
                self._partial[env].append(row[start:].clone())
        if not episodes:
            empty = torch.zeros(0, dtype=torch.int64)
            return EpisodesWritten(0, empty, empty.bool(), empty.float(), empty)
        return self._write_episodes(episodes, env_ids)

    def _check_keys(self, td: TensorDictBase) -> None:
        need: list[NestedKey] = [NEXT_DONE]
        if self.relabeller.active:
            need += [keys.DESIRED_GOAL, NEXT_ACHIEVED_GOAL, ("next", keys.DESIRED_GOAL)]
            need += [("next", keys.TERMINATED), ("next", keys.TRUNCATED), NEXT_SUCCESS]
        if self.relabeller.goal_switching:
            need += [keys.STATE_CARRYING, NEXT_CARRYING]
        have = set(td.keys(include_nested=True, leaves_only=True))
        missing = [key for key in need if key not in have]
        if missing:
            raise KeyError(f"collector output lacks {missing} (needed by {self.relabeller!r})")

    def _write_episodes(
        self, episodes: list[TensorDictBase], env_ids: list[int]
    ) -> EpisodesWritten:
        lengths = torch.tensor([ep.shape[0] for ep in episodes], dtype=torch.int64)
        if int(lengths.max()) > self.capacity:
            raise ValueError(
                f"episode of {int(lengths.max())} steps exceeds capacity {self.capacity}"
            )
        data = torch.cat(episodes)
        episode = torch.repeat_interleave(
            torch.arange(len(episodes), dtype=torch.int64) + self._episode_counter, lengths
        )
        env = torch.repeat_interleave(torch.tensor(env_ids, dtype=torch.int64), lengths)
        step, after = segment_offsets(episode, None)
        stage = None
        if self.relabeller.goal_switching:
            stage = data.get(keys.STATE_CARRYING).reshape(-1)
        lo, hi = segment_offsets(episode, stage)
        fields = {
            "step": step,
            "length": step + after + 1,
            "lo": lo,
            "hi": hi,
            "episode": episode,
            "env": env,
        }
        # One storage write per capacity-sized run of whole episodes: a single write longer
        # than the capacity would wrap onto itself.
        bounds = torch.cumsum(lengths, 0)
        first = 0
        while first < data.shape[0]:
            stop = first + self.capacity
            last = int(bounds[bounds <= stop][-1]) if stop < data.shape[0] else data.shape[0]
            index = self.extend(data[first:last])
            self._sampler.register(index, **{k: v[first:last] for k, v in fields.items()})
            first = last
        self._episode_counter += len(episodes)
        ends = bounds - 1
        success = data.get(NEXT_SUCCESS).reshape(-1) if NEXT_SUCCESS in data.keys(True) else None
        reward = (
            data.get(NEXT_REWARD).reshape(-1).float() if NEXT_REWARD in data.keys(True) else None
        )
        return EpisodesWritten(
            num_episodes=len(episodes),
            lengths=lengths,
            successes=success[ends] if success is not None else torch.zeros_like(lengths).bool(),
            returns=torch.segment_reduce(reward, "sum", lengths=lengths)
            if reward is not None
            else torch.zeros(len(episodes)),
            env_ids=torch.tensor(env_ids, dtype=torch.int64),
        )

    # ---------------------------------------------------------------------------- sample path
    def _sample(self, batch_size: int) -> tuple[Any, dict]:
        data, info = super()._sample(batch_size)
        if self.relabeller.active:
            index = info["index"]
            sampler = self._sampler
            offset, mask = self.relabeller.goal_offsets(
                sampler.lo[index], sampler.hi[index], self._rng
            )
            goal_index = (index + offset) % self.capacity
            # Gather the one goal tensor straight from the storage: a second TensorDict-level
            # storage.get would copy every key of the goal rows.
            achieved = self._storage._storage.get(NEXT_ACHIEVED_GOAL)
            self.relabeller.relabel(data, achieved[goal_index], mask)
            data.set(GOAL_INDEX, goal_index)
        return data, info

    # ---------------------------------------------------------------------------- persistence
    def _hindsight_state(self) -> dict[str, Any]:
        partial = [torch.cat(p) if p else None for p in self._partial]
        return {
            "num_envs": len(self._partial),
            "episode_counter": self._episode_counter,
            "partial": [p.to_dict() if p is not None else None for p in partial],
            "partial_len": [p.shape[0] if p is not None else 0 for p in partial],
        }

    def _load_hindsight_state(self, state: dict[str, Any]) -> None:
        self._episode_counter = int(state["episode_counter"])
        self._partial = [
            [TensorDict(p, batch_size=[length])] if p is not None else []
            for p, length in zip(state["partial"], state["partial_len"], strict=True)
        ]
        if len(self._partial) != int(state["num_envs"]):
            raise ValueError("corrupt hindsight state: partial episodes do not match num_envs")

    def state_dict(self) -> dict[str, Any]:
        """torchrl's state (storage, sampler bookkeeping, writer, generator) + partial episodes."""
        sd = super().state_dict()
        sd["_hindsight"] = self._hindsight_state()
        return sd

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._load_hindsight_state(state_dict["_hindsight"])

    def dumps(self, path: str | Path) -> None:
        """Save to directory ``path`` (torchrl layout + ``hindsight.pt``)."""
        super().dumps(path)
        torch.save(self._hindsight_state(), Path(path).absolute() / "hindsight.pt")

    def loads(self, path: str | Path) -> None:
        """Load what :meth:`dumps` wrote into a buffer built with the same arguments."""
        super().loads(path)
        self._load_hindsight_state(torch.load(Path(path).absolute() / "hindsight.pt"))


def _ends_per_row(done: torch.Tensor) -> list[list[int]]:
    """Column indices of the ``True`` entries of each row of ``done`` [N, T], in one op."""
    rows, cols = torch.nonzero(done, as_tuple=True)
    out: list[list[int]] = [[] for _ in range(done.shape[0])]
    for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
        out[r].append(c)
    return out
