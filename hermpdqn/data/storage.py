"""The replay buffer's own storage and writer: torchrl's, plus the direct row writes it needs.

:class:`~hermpdqn.data.HindsightReplayBuffer` writes whole episodes at once, one
``index_select`` per stored leaf straight from its staging ring into the storage's tensors, and
it samples the same way (one ``index_select`` per leaf). torchrl's public ``extend`` and
``storage[index]`` go through TensorDict's per-leaf setitem / nested indexing, which costs more
than all the rest of a write or a sample (benchmarks/replay_throughput.py). The public API has
no way to write rows into a storage's tensors and then tell the writer and the storage what was
written, so these subclasses add exactly that, and nothing else: every write of torchrl's own
counters (the writer's cursor and write count, the storage's length and last cursor, the
writer's generation stamps) lives here, in one place, against the torchrl versions that
pyproject.toml allows (tests/test_replay.py compares them with torchrl's ``extend``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage
from torchrl.data.replay_buffers.writers import RoundRobinWriter


class EpisodeWriter(RoundRobinWriter):
    """torchrl's round-robin writer, with its cursor moved for rows written directly."""

    @property
    def cursor(self) -> int:
        """The next slot round-robin writing fills."""
        return int(self._cursor)

    def skip(self, rows: int) -> None:
        """Move the cursor and the write count as an ``extend`` of ``rows`` rows would, without
        writing them (rows a longer write overwrites within the same call never land)."""
        capacity = self._storage.max_size
        self._cursor = (self._cursor + rows) % capacity
        self._write_count += rows

    def mark_written(self, index: torch.Tensor) -> None:
        """Account for ``index``'s rows, written directly into the storage's tensors at the
        cursor: the cursor, the write count, the storage's length and last cursor, and the
        generation stamps move exactly as in ``extend``."""
        self.skip(int(index.numel()))
        storage = self._storage
        if not isinstance(storage, (EpisodeTensorStorage, EpisodeMemmapStorage)):
            raise TypeError(f"direct writes need an episode storage, not {type(storage).__name__}")
        storage.mark_written(index)
        self._bump_generation(index, None)
        self._mark_update_entities(index)


class _DirectRows:
    """What the two storages below add to torchrl's: their tensors, and a length update."""

    max_size: int

    @property
    def root(self) -> TensorDictBase | None:
        """The TensorDict of stored tensors (``None`` until the first write creates it)."""
        root = getattr(self, "_storage", None)
        return root if root is not None and self.initialized else None  # type: ignore[attr-defined]

    def mark_written(self, index: torch.Tensor) -> None:
        """``index``'s rows were written into :attr:`root` directly: move the length and the
        last cursor as ``set`` would have."""
        self._set_last_cursor(index)  # type: ignore[attr-defined]
        self._len = min(self._len + int(index.numel()), self.max_size)  # type: ignore[has-type]


class EpisodeTensorStorage(_DirectRows, LazyTensorStorage):
    """torchrl's ``LazyTensorStorage`` (in RAM), open to direct row writes."""


class EpisodeMemmapStorage(_DirectRows, LazyMemmapStorage):
    """torchrl's ``LazyMemmapStorage`` (memory-mapped files), open to direct row writes."""
