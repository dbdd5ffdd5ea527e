"""The replay buffer's own storage and writer: torchrl's, plus the direct row writes it needs.

:class:`~hermpdqn.data.HindsightReplayBuffer` writes whole episodes at once, one
``index_select`` per stored leaf straight from its staging ring into the storage's tensors, and
it samples with one ``index_select`` per dtype (:class:`EpisodeTensorStorage` keeps each dtype's
leaves interleaved by row). torchrl's public ``extend`` and
``storage[index]`` go through TensorDict's per-leaf setitem / nested indexing, which costs more
than all the rest of a write or a sample (benchmarks/replay_throughput.py). The public API has
no way to write rows into a storage's tensors and then tell the writer and the storage what was
written, so these subclasses add exactly that, and nothing else: every write of torchrl's own
counters (the writer's cursor and write count, the storage's length and last cursor, the
writer's generation stamps) lives here, in one place, against the torchrl versions that
pyproject.toml allows (tests/test_replay.py compares them with torchrl's ``extend``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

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
    """torchrl's ``LazyTensorStorage`` (in RAM), open to direct row writes, with each dtype's
    leaves interleaved by row.

    torchrl gives every leaf a tensor of its own, so one stored transition lies in as many
    places in memory as there are leaves. Sampling gathers random rows from a storage larger
    than the CPU caches, so each sampled leaf of each row costs a cache miss. Here the leaves
    of one dtype are column views of one ``[capacity, columns]`` tensor (a *row block*): a row
    of all of them is a few adjacent cache lines, and :meth:`row_gather` reads it with one
    ``index_select`` per dtype. The leaves are still ordinary tensors of the storage's
    TensorDict, so torchrl's own reads and writes, ``state_dict`` and checkpoints see what they
    always saw; a leaf torchrl replaces later (or adds) just falls outside the blocks.
    """

    #: (block, {leaf key: (first column, end column)}) per dtype, set by _interleave.
    _blocks: tuple[tuple[torch.Tensor, dict[tuple[str, ...], tuple[int, int]]], ...] = ()

    def _init(self, data: Any) -> None:
        super()._init(data)
        # The new leaves hold nothing yet: no copy (reading them would commit their pages).
        self._interleave(copy=False)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._interleave()

    def loads(self, path: Any) -> None:
        super().loads(path)
        self._interleave()

    def _interleave(self, *, copy: bool = True) -> None:
        """Move the leaves into one row block per dtype (with their values, if ``copy``)."""
        self._blocks = ()
        root = self._storage if self.initialized else None
        if not isinstance(root, TensorDictBase) or root.batch_dims != 1 or root.is_locked:
            return
        rows = root.batch_size[0]
        groups: dict[tuple[torch.dtype, torch.device], list[tuple[tuple[str, ...], Any]]] = {}
        for key, leaf in root.items(include_nested=True, leaves_only=True):
            if type(leaf) is torch.Tensor and leaf.shape[:1] == (rows,):
                flat = (key,) if isinstance(key, str) else tuple(key)
                groups.setdefault((leaf.dtype, leaf.device), []).append((flat, leaf))
        blocks = []
        for (dtype, device), leaves in groups.items():
            widths = [leaf[0].numel() for _, leaf in leaves]
            block = torch.empty(rows, sum(widths), dtype=dtype, device=device)
            columns: dict[tuple[str, ...], tuple[int, int]] = {}
            start = 0
            for (key, leaf), width in zip(leaves, widths, strict=True):
                view = block[:, start : start + width].view(rows, *leaf.shape[1:])
                if copy:
                    view.copy_(leaf)
                root.set(key, view)
                columns[key] = (start, start + width)
                start += width
            blocks.append((block, columns))
        self._blocks = tuple(blocks)

    def row_gather(self, leaf_keys: Sequence[tuple[str, ...]]) -> RowGather:
        """A reader of ``leaf_keys``' rows through the row blocks (see :class:`RowGather`), for
        the leaves as they are now: build a new one after anything replaces the storage's
        tensors (a load)."""
        root = self._storage
        leaves = [root.get(k) for k in leaf_keys]
        pieces: list[tuple[torch.Tensor, list[tuple[int, int, int, torch.Size]]]] = []
        taken: set[int] = set()
        for block, columns in self._blocks:
            picked = [
                (i, columns[k])
                for i, k in enumerate(leaf_keys)
                if k in columns and _is_column_view(leaves[i], block, columns[k])
            ]
            if not picked:
                continue
            lo = min(a for _, (a, _) in picked)
            hi = max(b for _, (_, b) in picked)
            parts = [(i, a - lo, b - lo, leaves[i].shape[1:]) for i, (a, b) in picked]
            pieces.append((block[:, lo:hi], parts))
            taken.update(i for i, _ in picked)
        loose = [(i, leaf) for i, leaf in enumerate(leaves) if i not in taken]
        return RowGather(pieces, loose, len(leaves))


class RowGather:
    """Reads given rows of a list of stored leaves: one ``index_select`` of the needed columns
    per row block, split into the leaves; leaves outside the blocks one ``index_select`` each.

    Calling it with ``index`` returns ``[leaf.index_select(0, index) for leaf in leaves]``: the
    same values, shapes, dtypes and (contiguous) layout, so nothing downstream can tell.
    """

    def __init__(
        self,
        pieces: list[tuple[torch.Tensor, list[tuple[int, int, int, torch.Size]]]],
        loose: list[tuple[int, torch.Tensor]],
        size: int,
    ) -> None:
        self._pieces = pieces
        self._loose = loose
        self._size = size

    def __call__(self, index: torch.Tensor) -> list[torch.Tensor]:
        out: list[torch.Tensor | None] = [None] * self._size
        n = index.shape[0]
        for columns, parts in self._pieces:
            rows = columns.index_select(0, index)
            width = rows.shape[1]
            for i, a, b, shape in parts:
                # One leaf spanning every gathered column is the gathered tensor itself.
                piece = rows if (a, b) == (0, width) else rows[:, a:b].contiguous()
                out[i] = piece.view(n, *shape)
        for i, leaf in self._loose:
            out[i] = leaf.index_select(0, index)
        return out  # type: ignore[return-value]


def _is_column_view(leaf: torch.Tensor, block: torch.Tensor, span: tuple[int, int]) -> bool:
    """Whether ``leaf`` is still columns ``span`` of ``block`` (not replaced since)."""
    return (
        leaf.data_ptr() == block[:, span[0]].data_ptr()
        and leaf.shape[0] == block.shape[0]
        and leaf[0].numel() == span[1] - span[0]
        and (leaf.shape[0] < 2 or leaf.stride(0) == block.stride(0))
    )


class EpisodeMemmapStorage(_DirectRows, LazyMemmapStorage):
    """torchrl's ``LazyMemmapStorage`` (memory-mapped files), open to direct row writes."""
