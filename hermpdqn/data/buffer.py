"""Hindsight replay buffer: per-env episode assembly, circular storage bookkeeping, sampling.

:class:`HindsightReplayBuffer` is a torchrl ``TensorDictReplayBuffer`` over a
``LazyTensorStorage`` (or ``LazyMemmapStorage``) and torchrl's round-robin writer. What it adds:

- a write path for collector output ``[N, T]`` (:meth:`HindsightReplayBuffer.extend_trajectories`)
  that keeps each env's partial episode (in a staging ring of plain tensors,
  :mod:`hermpdqn.data.staging`) and writes only complete episodes, so hindsight goals can come
  from the whole episode and one env's stream never mixes with another's;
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
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from hermpdqn import keys
from hermpdqn.data.hindsight import (
    DEFAULT_CATCH_RADIUS,
    DEFAULT_STAGE_KEY,
    GOAL_INDEX,
    NEXT_ACHIEVED_GOAL,
    NEXT_DONE,
    NEXT_REWARD,
    NEXT_SUCCESS,
    AdvancePair,
    ComputeReward,
    DeliveryBootstrap,
    GsmSubgoal,
    HindsightRelabeller,
    Strategy,
    segment_offsets,
)
from hermpdqn.data.staging import EpisodeStaging, LeafReader, flat_key
from hermpdqn.data.storage import (
    EpisodeMemmapStorage,
    EpisodeTensorStorage,
    EpisodeWriter,
    RowGather,
)
from hermpdqn.data.zones import STATE_COLLIDED, STATE_OBSTACLES, ZonePlacement, ZoneRelabeller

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


# What a call that completes no episode returns (the common case: built once).
_NO_EPISODES = EpisodesWritten(
    0,
    torch.zeros(0, dtype=torch.int64),
    torch.zeros(0, dtype=torch.bool),
    torch.zeros(0),
    torch.zeros(0, dtype=torch.int64),
)


def _leaf_keys(td: TensorDictBase) -> list[tuple[str, ...]]:
    """``td``'s leaf keys, each as a tuple."""
    return [
        (k,) if isinstance(k, str) else tuple(k)
        for k in td.keys(include_nested=True, leaves_only=True)
    ]


def _rows_tensordict(
    keys: list[tuple[str, ...]], leaves: list[torch.Tensor], rows: int, device: Any
) -> TensorDict:
    """A TensorDict [rows] with ``leaves`` at ``keys``, built without per-leaf validation.

    Only for leaves that are rows of an already validated TensorDict (the storage, a sample),
    so their batch dimension is right by construction: ``_new_unsafe`` skips the checks that
    make ``TensorDict(...)`` cost several µs per leaf, and sampling runs once per update.
    """
    tree: dict[str, Any] = {}
    for key, leaf in zip(keys, leaves, strict=True):
        node = tree
        for part in key[:-1]:
            node = node.setdefault(part, {})
        node[key[-1]] = leaf
    return TensorDict._new_unsafe(tree, batch_size=torch.Size([rows]), device=device)


class Minibatches(Sequence[TensorDictBase]):
    """n minibatches of ``batch_size`` rows each: consecutive row blocks of one sample.

    What :meth:`HindsightReplayBuffer.sample_minibatches` returns. Indexing or iterating gives
    the minibatches as TensorDicts (views of the sample's rows, cut on first use); consumers that
    can take all the rows at once read :attr:`concatenated` instead. The fused update does: it
    reads its tensors from the whole sample once and cuts those few, instead of a TensorDict per
    gradient step (most of what handing over an episode's minibatches cost).
    """

    def __init__(self, concatenated: TensorDictBase, batch_size: int) -> None:
        rows = concatenated.batch_size[0]
        if rows % batch_size:
            raise ValueError(f"{rows} rows do not cut into minibatches of {batch_size}")
        self.concatenated = concatenated
        """All rows, minibatch after minibatch: [len(self) * batch_size]."""
        self.batch_size = batch_size
        self._keys: list[tuple[str, ...]] = []
        self._leaf_pieces: list[tuple[torch.Tensor, ...]] | None = None

    def __len__(self) -> int:
        return self.concatenated.batch_size[0] // self.batch_size

    def _piece(self, i: int) -> TensorDictBase:
        if len(self) == 1:
            return self.concatenated
        # One split per leaf, the TensorDicts only as asked for. Deliberately not
        # ``reshape(n, size).unbind(0)`` or ``split(size)`` of the TensorDict: those build the
        # pieces through TensorDict's generic per-leaf machinery, slower than the draw itself.
        if self._leaf_pieces is None:
            self._keys = _leaf_keys(self.concatenated)
            self._leaf_pieces = [
                self.concatenated.get(k).split(self.batch_size) for k in self._keys
            ]
        return _rows_tensordict(
            self._keys,
            [p[i] for p in self._leaf_pieces],
            self.batch_size,
            self.concatenated.device,
        )

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return tuple(self._piece(i) for i in range(len(self))[index])
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"minibatch {index} of {n}")
        return self._piece(index % n)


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

    def register(
        self, index: torch.Tensor, *, written: int | None = None, **fields: torch.Tensor
    ) -> None:
        """Record the bookkeeping of the complete episodes just written at ``index``.

        ``index``: the slots written, a circular run as torchrl's round-robin writer produces;
        ``fields``: one [len(index)] tensor per bookkeeping name. ``written``: rows the write
        covered, when more than ``len(index)`` (a write longer than the capacity keeps only its
        last ``capacity`` rows; the overwritten ones still count towards ``num_written``).
        """
        n = int(index.numel())
        first = int(index[0])
        run = first + n <= self.capacity and int(index[-1]) == first + n - 1
        for name in _BOOKKEEPING:
            if run:  # a slice copy is several times cheaper than an index_put
                getattr(self, name)[first : first + n].copy_(fields[name])
            else:
                getattr(self, name)[index] = fields[name].to(getattr(self, name).dtype)
        self.num_written += n if written is None else int(written)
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
        goal_switching: relabel by GSM stage (relay tasks; needs the entry at ``stage_key``).
        terminal_on_relabelled_success: ``False`` reproduces the original code's flags.
        gsm_subgoal: with goal switching, what reaching a hindsight stage-1 goal means:
            ``"catch"`` (default, a CATCH within ``catch_radius``) or ``"reach"`` (original code).
        catch_radius: the relay env's ``catch_radius`` (0.09).
        failures_under_every_goal: a step that ended its episode without success stays a failure
            under every goal (see :class:`~hermpdqn.data.hindsight.HindsightRelabeller`).
        stage_key: with goal switching, the env's ``stage_key`` (``("state", "carrying")`` for
            the relay task, ``("state", "stage")`` for the multi-stage relay task).
        delivery_bootstrap: with several relay pairs, which intermediate deliveries bootstrap
            into the next pair's value: ``"real"`` (default), ``"none"`` or ``"all"``, with
            the env's ``advance_pair`` (see :class:`~hermpdqn.data.hindsight.HindsightRelabeller`).
        advance_pair: the env's ``advance_pair``, for ``delivery_bootstrap="all"``.
        hindsight_zones: fraction of the sampled transitions trained on a counterfactual no-fly
            zone on the path flown (:class:`~hermpdqn.data.zones.ZoneRelabeller`); 0 (default)
            for none. Needs ``obstacles``.
        obstacles: the env's number of no-fly zones M (with ``hindsight_zones``).
        zone_clearance: with ``hindsight_zones``, how far a new zone's edge stays from the goals
            (the env's keep-clear distance).
        zone_placement: with ``hindsight_zones``, ``"path"`` or ``"detour"`` (see
            :class:`~hermpdqn.data.zones.ZoneRelabeller`).
        batch_size: default sample size.
        seed: seed of the buffer's own ``torch.Generator`` (indices and goals); ``None`` draws
            it from torch's global generator.
        storage: ``"tensor"`` (RAM) or ``"memmap"`` (``LazyMemmapStorage`` in ``scratch_dir``).
        scratch_dir: directory of the memory-mapped storage.
        exclude_keys: root keys of collector output not stored (collector metadata).
        sample_keys: the keys a sample carries (``None``, default: every stored key); the keys
            the relabeller reads are always added. See :meth:`restrict_sample_keys`.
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
        gsm_subgoal: GsmSubgoal = "catch",
        catch_radius: float = DEFAULT_CATCH_RADIUS,
        stage_key: tuple[str, ...] = DEFAULT_STAGE_KEY,
        failures_under_every_goal: bool = False,
        delivery_bootstrap: DeliveryBootstrap = "real",
        advance_pair: AdvancePair | None = None,
        hindsight_zones: float = 0.0,
        obstacles: int = 0,
        zone_clearance: float = 0.0,
        zone_placement: ZonePlacement = "path",
        batch_size: int = 128,
        seed: int | None = None,
        storage: Literal["tensor", "memmap"] = "tensor",
        scratch_dir: str | Path | None = None,
        exclude_keys: tuple[NestedKey, ...] = ("collector",),
        sample_keys: Sequence[NestedKey] | None = None,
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
            gsm_subgoal=gsm_subgoal,
            catch_radius=catch_radius,
            stage_key=stage_key,
            failures_under_every_goal=failures_under_every_goal,
            delivery_bootstrap=delivery_bootstrap,
            advance_pair=advance_pair,
        )
        self.zones: ZoneRelabeller | None = None
        if hindsight_zones:
            if not obstacles:
                raise ValueError(
                    f"hindsight_zones={hindsight_zones!r} needs an env with no-fly zones "
                    f"(obstacles >= 1), got obstacles={obstacles!r}"
                )
            if zone_placement == "detour" and strategy == "none":
                raise ValueError(
                    "zone_placement='detour' places zones on the way to hindsight goals; "
                    "strategy='none' draws none"
                )
            self.zones = ZoneRelabeller(
                probability=hindsight_zones,
                num_zones=obstacles,
                goal_clearance=zone_clearance,
                placement=zone_placement,
            )
        if storage == "tensor":
            store: Storage = EpisodeTensorStorage(capacity)
        elif storage == "memmap":
            store = EpisodeMemmapStorage(capacity, scratch_dir=scratch_dir)
        else:
            raise ValueError(f"storage={storage!r} is not one of ('tensor', 'memmap')")
        if seed is None:
            seed = int(torch.randint(2**62, (1,)).item())
        super().__init__(
            storage=store,
            sampler=EpisodeSampler(capacity),
            writer=EpisodeWriter(),
            batch_size=batch_size,
            generator=torch.Generator().manual_seed(int(seed)),
        )
        self.capacity = capacity
        self.relabeller = relabeller
        self.exclude_keys = tuple(exclude_keys)
        self._exclude = [flat_key(k) for k in self.exclude_keys]
        self._staging: EpisodeStaging | None = None
        self._done_index = -1
        self._reader: LeafReader | None = None
        self._episode_counter = 0
        self._store_root: TensorDictBase | None = None
        self._store_leaves: list[torch.Tensor] | None = None
        self._gather_root: TensorDictBase | None = None
        self._gather_keys: list[tuple[str, ...]] = []
        self._gather_leaves: RowGather | None = None
        self._store_index: torch.Tensor | None = None
        self._sample_keys: set[tuple[str, ...]] | None = None
        if sample_keys is not None:
            self.restrict_sample_keys(sample_keys)

    # ----------------------------------------------------------------------------- write path
    @property
    def num_envs(self) -> int | None:
        """Number of env streams seen by :meth:`extend_trajectories` (None before the first)."""
        return None if self._staging is None else self._staging.num_envs

    @property
    def pending_steps(self) -> torch.Tensor:
        """[N] int64: steps of each env's unfinished episode, held until it ends (empty before
        the first :meth:`extend_trajectories`)."""
        if self._staging is None:
            return torch.zeros(0, dtype=torch.int64)
        return self._staging.pending_steps()

    @property
    def num_sampleable(self) -> int:
        """Transitions of intact episodes, the ones sampling draws from."""
        return self.sampler.valid_len

    @property
    def episode_sampler(self) -> EpisodeSampler:
        """The sampler holding the per-slot episode bookkeeping."""
        return self.sampler

    def extend_trajectories(self, tensordict: TensorDictBase) -> EpisodesWritten:
        """Append collector output ``[N, T]`` (or one step ``[N]``); store episodes that ended.

        Each env's steps since its last ``("next", "done")`` wait in a staging ring
        (:class:`~hermpdqn.data.staging.EpisodeStaging`) until that env's episode ends; then the
        whole episode is written, contiguously. Episodes may span any number of calls and end at
        different times per env; one env may end several in one batch. The episodes a call
        completes are written in the order they ended: by step in the batch, then by env index.

        Cost: one copy of the batch into the ring per call (independent of N when no episode
        ends); a call that completes episodes adds one gather per stored key into the storage and
        vectorised bookkeeping, with no Python loop over envs or episodes.
        """
        td = tensordict
        if td.batch_dims not in (1, 2):
            raise ValueError(
                f"expected collector output of batch shape [N, T] or [N], got {tuple(td.batch_size)}"
            )
        n = td.batch_size[0]
        t = td.batch_size[1] if td.batch_dims == 2 else 1
        staging = self._staging
        if staging is None:
            self._check_keys(td)
            self._reader = LeafReader(
                [
                    k
                    for k in map(flat_key, td.keys(include_nested=True, leaves_only=True))
                    if not any(k[: len(x)] == x for x in self._exclude)
                ]
            )
            leaves = self._batch_leaves(td, t)
            # Our storage is a LazyTensorStorage on its default device, the CPU.
            staging = self._staging = EpisodeStaging(
                self._reader.keys, leaves, torch.device(self.storage.device)
            )
            self._done_index = staging.keys.index(flat_key(NEXT_DONE))
        elif n != staging.num_envs:
            raise ValueError(f"batch has {n} envs, the buffer was fed {staging.num_envs} before")
        else:
            leaves = self._batch_leaves(td, t)
        if t == 0:
            return _NO_EPISODES
        first = staging.write(leaves, t)
        done = leaves[self._done_index].reshape(n, t).to(staging.ring[0].device)
        if not bool(done.any()):
            return _NO_EPISODES
        return self._write_episodes(staging.ends(done, first))

    def _batch_leaves(self, td: TensorDictBase, t: int) -> list[torch.Tensor]:
        leaves = self._reader(td)
        if td.batch_dims == 1:
            leaves = [x.unsqueeze(1) for x in leaves]
        return leaves

    def _check_keys(self, td: TensorDictBase) -> None:
        need: list[NestedKey] = [NEXT_DONE]
        if self.relabeller.active:
            need += [keys.DESIRED_GOAL, NEXT_ACHIEVED_GOAL, ("next", keys.DESIRED_GOAL)]
            need += [("next", keys.TERMINATED), ("next", keys.TRUNCATED), NEXT_SUCCESS]
        if self.relabeller.goal_switching:
            stage_key = self.relabeller.stage_key
            need += [stage_key, ("next", *stage_key)]
        if self.zones is not None:
            need += [STATE_OBSTACLES, keys.STATE_POSITION, ("next", *STATE_COLLIDED)]
        have = set(td.keys(include_nested=True, leaves_only=True))
        missing = [key for key in need if key not in have]
        if missing:
            raise KeyError(f"collector output lacks {missing} (needed by {self.relabeller!r})")
        for key, value in td.items(include_nested=True, leaves_only=True):
            if not isinstance(value, torch.Tensor):
                raise TypeError(
                    f"collector output entry {key!r} is {type(value).__name__}, "
                    "not a tensor; exclude it with exclude_keys"
                )

    def _write_episodes(self, episodes: dict[str, torch.Tensor]) -> EpisodesWritten:
        """Write the completed episodes from the staging ring into the storage, with bookkeeping."""
        staging = self._staging
        lengths = episodes["length"]
        longest = int(lengths.max())
        if longest > self.capacity:
            # Raised before the staging forgets the episode: the buffer state stays consistent.
            raise ValueError(f"episode of {longest} steps exceeds capacity {self.capacity}")
        rows, step, env = staging.rows(episodes)
        total = rows.shape[0]
        k = lengths.shape[0]
        counter = self._episode_counter
        episode = torch.repeat_interleave(
            torch.arange(counter, counter + k), lengths, output_size=total
        )
        length = torch.repeat_interleave(lengths, lengths, output_size=total)
        ring = dict(zip(staging.keys, staging.flat_ring, strict=True))
        if self.relabeller.goal_switching:
            stage = ring[flat_key(self.relabeller.stage_key)][rows].reshape(-1)
            lo, hi = segment_offsets(episode, stage)
        else:
            lo, hi = step, length - 1 - step
        fields = {
            "step": step,
            "length": length,
            "lo": lo,
            "hi": hi,
            "episode": episode,
            "env": env,
        }
        kept_rows = rows
        if total > self.capacity:
            # Rows a write longer than the capacity would overwrite within this call never land.
            kept_rows = rows[total - self.capacity :]
            fields = {name: v[total - self.capacity :] for name, v in fields.items()}
        index = self._store_rows(kept_rows, total)
        self.sampler.register(index, written=total, **fields)
        staging.finish(episodes)
        self._episode_counter += k
        success = ring.get(flat_key(NEXT_SUCCESS))
        reward = ring.get(flat_key(NEXT_REWARD))
        return EpisodesWritten(
            num_episodes=k,
            lengths=lengths,
            successes=success[staging.end_rows(episodes)].reshape(-1)
            if success is not None
            else torch.zeros(k, dtype=torch.bool),
            returns=torch.segment_reduce(reward[rows].reshape(-1).float(), "sum", lengths=lengths)
            if reward is not None
            else torch.zeros(k),
            env_ids=episodes["env"],
        )

    def _store_rows(self, rows: torch.Tensor, total: int) -> torch.Tensor:
        """Write staging ``rows`` to the storage after ``total - len(rows)`` skipped ones.

        Equivalent to torchrl's round-robin ``extend`` of all ``total`` rows in capacity-sized
        pieces (the skipped rows would be overwritten by the kept ones); returns the slots of the
        kept rows. Why not ``self.extend``: its TensorDict setitem checks every leaf in Python on
        every call, which costs more than all the rest of a write. Once torchrl has created the lazy
        storage, each stored leaf gets one ``index_select`` straight into its storage slice here,
        and :class:`~hermpdqn.data.storage.EpisodeWriter` moves the writer's and the storage's
        counters exactly as torchrl's ``extend`` does (the reference test compares storage,
        cursor, write count and length after both).
        """
        cap = self.capacity
        staging = self._staging
        writer: EpisodeWriter = self.writer  # type: ignore[assignment]
        kept = rows.shape[0]
        writer.skip(total - kept)
        store = self._storage_leaves()
        if store is None or (self.transform is not None and len(self.transform) > 0):
            # torchrl's own path: creates the lazy storage and applies any inverse transforms.
            data = TensorDict(
                {k: r[rows] for k, r in zip(staging.keys, staging.flat_ring, strict=True)},
                batch_size=[kept],
            )
            return self.extend(data)
        # The locks torchrl's own writes take (ReplayBuffer's, read only).
        with self._replay_lock, self._write_lock:
            first = writer.cursor
            index = torch.arange(first, first + kept)
            pieces = [(first, rows, index)]
            if first + kept > cap:  # the run wraps past the end of the storage
                index %= cap
                split = cap - first
                pieces = [(first, rows[:split], index[:split]), (0, rows[split:], index[split:])]
            for slot, part, slots in pieces:
                stop = slot + part.shape[0]
                for src, dst in zip(staging.flat_ring, store, strict=True):
                    torch.index_select(src, 0, part, out=dst[slot:stop])
                if self._store_index is not None:  # torchrl's writer stores each row's slot
                    self._store_index[slot:stop] = slots
            writer.mark_written(index)
        return index

    def _storage_leaves(self) -> list[torch.Tensor] | None:
        """The storage's leaf tensors in staging key order (None before torchrl created them)."""
        root = self.storage.root
        if root is None:
            return None
        if self._store_root is not root:
            self._store_leaves = [root.get(k) for k in self._staging.keys]
            self._store_index = root.get("index", None)
            self._store_root = root
        return self._store_leaves

    # ---------------------------------------------------------------------------- sample path
    def _can_gather_rows(self) -> bool:
        """Whether :meth:`_gather_rows` applies (in-RAM storage initialised, no transform)."""
        return (
            isinstance(self.storage, EpisodeTensorStorage)
            and self.storage.root is not None
            and (self.transform is None or not len(self.transform))
            and self._sample_unit is None
            and not self.writer.tracks_generations
        )

    def restrict_sample_keys(self, sample_keys: Sequence[NestedKey] | None) -> None:
        """Gather only ``sample_keys`` (plus what the relabeller reads) into samples.

        Everything is still stored; a sample just leaves out the leaves nobody reads, e.g. the
        raw physics under ``"state"`` (``PDQNLoss.in_keys`` lists what the loss reads; the
        trainer passes it). Sampling gathers random rows from a storage larger than the CPU
        caches, so its cost grows with the columns it reads: with the trainer's keys the direct
        task gathers 12 of its 26 stored leaves (relay: 14 of 30). ``None`` gathers every
        key again. Applies to the in-RAM storage's gather path (:meth:`_gather_rows`); a
        memory-mapped storage returns every key.
        """
        if sample_keys is None:
            self._sample_keys = None
        else:
            wanted = {flat_key(k) for k in sample_keys}
            self._sample_keys = wanted | set(self.relabeller.in_keys)
            if self.zones is not None:
                self._sample_keys |= set(self.zones.in_keys)
        self._gather_root = None  # rebuild the leaf list at the next sample

    @property
    def sample_keys(self) -> list[tuple[str, ...]] | None:
        """The keys samples are restricted to (``None``: all stored keys)."""
        return None if self._sample_keys is None else sorted(self._sample_keys)

    def _gather_rows(self, index: torch.Tensor) -> TensorDictBase:
        """``storage[index]`` through the storage's row blocks: one ``index_select`` per dtype
        (:meth:`~hermpdqn.data.storage.EpisodeTensorStorage.row_gather`; see
        :meth:`_can_gather_rows`).

        Deliberately not torchrl's ``storage.get``: TensorDict's nested advanced indexing costs
        several times more per sample (benchmarks/replay_throughput.py), and sampling runs once
        per gradient step. Only for the in-RAM LazyTensorStorage
        (memory-mapped leaves go through torchrl); tested equal to ``storage[index]``.
        """
        root = self.storage.root
        if self._gather_root is not root:
            self._gather_keys = _leaf_keys(root)
            if self._sample_keys is not None:
                stored = set(self._gather_keys)
                missing = sorted(
                    k for k in self._sample_keys - stored if k != (keys.REWARD,)
                )  # a root reward is optional (relabel rewrites it where there is one)
                if missing:
                    raise KeyError(
                        f"sample_keys {missing} are not stored in the replay buffer; stored "
                        f"keys: {sorted(stored)}"
                    )
                self._gather_keys = [k for k in self._gather_keys if k in self._sample_keys]
            self._gather_leaves = self.storage.row_gather(self._gather_keys)
            self._gather_root = root
        return _rows_tensordict(
            self._gather_keys, self._gather_leaves(index), index.shape[0], root.device
        )

    def _sample(self, batch_size: int) -> tuple[Any, dict]:
        if self._can_gather_rows():
            with self._replay_lock, self._write_lock:
                index, info = self.sampler.sample(self.storage, batch_size)
                info["index"] = index
                data = self._gather_rows(index)
        else:
            data, info = super()._sample(batch_size)
        if self.relabeller.active:
            index = info["index"]
            sampler = self.sampler
            # index_select rather than t[index]: advanced indexing is slower for these small
            # row gathers.
            offset, mask = self.relabeller.goal_offsets(
                sampler.lo.index_select(0, index), sampler.hi.index_select(0, index), self._rng
            )
            goal_index = (index + offset) % self.capacity
            # Gather the one goal tensor straight from the storage: a second TensorDict-level
            # storage.get would copy every key of the goal rows.
            achieved = self.storage.root.get(NEXT_ACHIEVED_GOAL)
            new_goal = achieved.index_select(0, goal_index)
            if self.zones is not None:
                m = mask.unsqueeze(-1)
                goals = (
                    torch.where(m, new_goal, data.get(keys.DESIRED_GOAL)),
                    torch.where(m, new_goal, data.get(("next", keys.DESIRED_GOAL))),
                )
                self._relabel_zones(data, index, goals, offset, mask)
            self.relabeller.relabel(data, new_goal, mask)
            data.set(GOAL_INDEX, goal_index)
        elif self.zones is not None:
            goals = (data.get(keys.DESIRED_GOAL), data.get(("next", keys.DESIRED_GOAL)))
            self._relabel_zones(data, info["index"], goals)
        return data, info

    def _relabel_zones(
        self,
        data: TensorDictBase,
        index: torch.Tensor,
        goals: tuple[torch.Tensor, ...],
        goal_offset: torch.Tensor | None = None,
        relabelled: torch.Tensor | None = None,
    ) -> None:
        """Counterfactual no-fly zones on the sampled rows (before the goal relabelling);
        ``goal_offset`` / ``relabelled``: the hindsight goals' steps and rows (``"detour"``)."""
        sampler, zones = self.sampler, self.zones
        position = self.storage.root.get(("next", *keys.STATE_POSITION))
        if zones.placement == "detour":
            mask = relabelled & (
                torch.rand(index.shape[0], generator=self._rng) < zones.probability
            )
            steps = int(goal_offset[mask].max()) + 1 if bool(mask.any()) else 1
            # the positions reached after steps t .. k (k: the goal step), the goal repeated
            upto = torch.minimum(torch.arange(steps).unsqueeze(0), goal_offset.unsqueeze(-1))
            rows = (index.unsqueeze(-1) + upto) % self.capacity
            path = position.index_select(0, rows.reshape(-1)).view(*rows.shape, -1)
            new_zone, found = zones.detour_zones(data.get(keys.STATE_POSITION), path, self._rng)
            zones.relabel(data, new_zone, mask & found, goals, self._rng)
            return
        to_end = sampler.length.index_select(0, index) - 1 - sampler.step.index_select(0, index)
        offset, mask = zones.future_offsets(to_end, self._rng)
        future = position.index_select(0, (index + offset) % self.capacity)
        zones.relabel(data, zones.path_zones(future, self._rng), mask, goals, self._rng)

    def sample_minibatches(self, batch_size: int, num_batches: int) -> Minibatches:
        """``num_batches`` independent relabelled minibatches of ``batch_size`` rows, in one draw.

        Algorithm 1 runs its U gradient steps after an episode is stored, with nothing written
        in between, so their U minibatches are i.i.d. draws from the same buffer: drawing
        ``num_batches * batch_size`` rows at once (uniform indices with replacement, each row
        relabelled independently) and cutting them into ``num_batches`` minibatches has exactly
        the distribution of ``num_batches`` calls of :meth:`sample`, for one call's overhead.
        This is why it exists: most of what a ``sample`` call costs is the per-op overhead of its
        ~30 row gathers and the relabelling, not the rows themselves. The random
        streams differ from ``num_batches`` separate calls, so runs are not bit-identical to
        runs that sample one minibatch at a time.

        Returns:
            ``num_batches`` TensorDicts of batch size ``[batch_size]`` (contiguous views of one
            sample), as a :class:`Minibatches` sequence that also offers the whole sample.
        """
        for name, value in (("batch_size", batch_size), ("num_batches", num_batches)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} must be a positive int")
        with warnings.catch_warnings():
            # torchrl warns when a sample size differs from the constructor's batch_size; here
            # that is the point (num_batches minibatches at once), not a conflict.
            warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
            data = self.sample(batch_size * num_batches)
        return Minibatches(data, batch_size)

    # ---------------------------------------------------------------------------- persistence
    def _hindsight_state(self) -> dict[str, Any]:
        return {
            "episode_counter": self._episode_counter,
            "staging": None if self._staging is None else self._staging.state_dict(),
        }

    def _load_hindsight_state(self, state: dict[str, Any]) -> None:
        if "staging" not in state:
            raise ValueError(
                "hindsight state without 'staging' (saved by an older version of the buffer, "
                "which kept partial episodes as lists); it cannot be resumed by this one"
            )
        self._episode_counter = int(state["episode_counter"])
        staged = state["staging"]
        self._staging = None if staged is None else EpisodeStaging.from_state_dict(staged)
        if self._staging is not None:
            self._reader = LeafReader(self._staging.keys)
            if self._reader.keys != self._staging.keys:
                raise ValueError("corrupt staging state: its keys are not grouped by parent")
            self._done_index = self._staging.keys.index(flat_key(NEXT_DONE))
        # The storage may hold new tensors now.
        self._store_root = self._store_leaves = self._gather_root = None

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
