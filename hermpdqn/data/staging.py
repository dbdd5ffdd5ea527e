"""Staging of unfinished episodes for the replay write path: a per-env time ring of plain tensors.

The replay buffer stores only complete episodes (hindsight goals come from the whole episode),
so the steps of each env's current episode wait here until its ``("next", "done")``. Collector
output arrives as ``[N, T]`` batches tens of thousands of times per run, so the cost of a call
must not grow with N and must be small when no episode ends.

Layout: one tensor per leaf key, shape ``[N, L, *feature]``, indexed by env and by *global* step
modulo ``L`` (a ring over time shared by all envs). Batch ``b`` covers global steps
``[time, time + T)`` for every env, so writing it is one slice per leaf, ``ring[:, p : p + T]``,
and all leaves are copied in one ``torch._foreach_copy_`` (one dispatch instead of one per
leaf); with ``L`` a multiple of ``T`` these slices never wrap and their views are cached. Env
``e``'s unfinished episode is the global steps ``[start[e], time)``; an episode that ends needs
no data movement in the ring: its rows are gathered straight into the storage, and the env's
``start`` moves past it. ``L`` doubles when the oldest unfinished step would be overwritten.

Why not a TensorDict here: TensorDict indexing and setitem loop over the leaves in Python with
checks on every call; flat lists of tensors in a fixed key order cost one C++ dispatch per
call for the write.
"""

from __future__ import annotations

import operator
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

FlatKey = tuple[str, ...]

# Smallest ring, in steps: room for a typical episode before the first doubling.
_MIN_LENGTH = 64
# View lists cached per ring position (L / T of them for a fixed T); beyond this, none are.
_MAX_CACHED_VIEWS = 4096


def flat_key(key: str | tuple[str, ...]) -> FlatKey:
    """A NestedKey as a tuple of strings."""
    return (key,) if isinstance(key, str) else tuple(key)


class LeafReader:
    """Reads the tensors at fixed leaf keys out of each batch, in :attr:`keys` order.

    :attr:`keys` is the given keys grouped by parent. For a plain ``TensorDict`` this walks its
    private ``_tensordict`` dicts with one ``itemgetter`` per parent, far cheaper per key than
    a nested ``get``, and it runs once per collector batch. Anything else (another
    TensorDict type, or a missing key) goes through the public ``get``; a missing key is named.
    """

    def __init__(self, keys: list[FlatKey]) -> None:
        groups: dict[FlatKey, list[str]] = {}
        for key in keys:
            groups.setdefault(key[:-1], []).append(key[-1])
        self.keys = [(*parent, name) for parent, names in groups.items() for name in names]
        self._groups = [
            (parent, operator.itemgetter(*names), len(names)) for parent, names in groups.items()
        ]

    def __call__(self, td: TensorDictBase) -> list[torch.Tensor]:
        if type(td) is TensorDict:
            out: list[torch.Tensor] = []
            try:
                root = td._tensordict
                for parent, getter, count in self._groups:
                    d = root
                    for part in parent:
                        d = d[part]._tensordict
                    if count == 1:
                        out.append(getter(d))
                    else:
                        out.extend(getter(d))
                return out
            except (KeyError, AttributeError):
                pass
        out = [td.get(key, None) for key in self.keys]
        missing = [key for key, value in zip(self.keys, out, strict=True) if value is None]
        if missing:
            raise KeyError(f"batch lacks {missing}, which earlier batches had")
        return out


class EpisodeStaging:
    """Unfinished episodes of ``num_envs`` env streams (see the module docstring).

    Args:
        keys: the leaf keys kept, in a fixed order.
        templates: one batch's leaves ``[N, T, *feature]`` (shapes and dtypes).
        device: where the ring lives: the storage's device, so that episodes are gathered into
            the storage without a transfer (batches on another device are copied in).
    """

    def __init__(
        self, keys: list[FlatKey], templates: list[torch.Tensor], device: torch.device
    ) -> None:
        self.keys = list(keys)
        n, t = templates[0].shape[:2]
        self.num_envs = int(n)
        self._specs = [(x.shape[2:], x.dtype, device) for x in templates]
        self.time = 0  # global step of the next batch's first column
        self.start = torch.zeros(n, dtype=torch.int64)  # global step where each env's episode began
        self.oldest = 0  # min(start): the oldest step still needed
        self._allocate(_aligned_length(_MIN_LENGTH, int(t)))

    def _allocate(self, length: int) -> None:
        n = self.num_envs
        self.length = length
        self.ring = [torch.zeros((n, length, *s), dtype=d, device=dev) for s, d, dev in self._specs]
        self._flat = [r.view(n * length, *r.shape[2:]) for r in self.ring]
        self._views: dict[tuple[int, int], list[torch.Tensor]] = {}

    @property
    def flat_ring(self) -> list[torch.Tensor]:
        """The ring leaves viewed as ``[N * L, *feature]``: row ``e * L + step % L``."""
        return self._flat

    def pending_steps(self) -> torch.Tensor:
        """[N] int64: steps of each env's unfinished episode."""
        return self.time - self.start

    # ------------------------------------------------------------------------------ writing
    def write(self, leaves: list[torch.Tensor], t: int) -> int:
        """Copy a batch's leaves ``[N, T, *feature]`` in; return the global step of column 0."""
        need = self.time + t - self.oldest
        if need > self.length:
            self._grow(need, t)
        p = self.time % self.length
        if p + t <= self.length:
            views = self._views.get((p, t))
            if views is None:
                views = [r[:, p : p + t] for r in self.ring]
                if len(self._views) < _MAX_CACHED_VIEWS:
                    self._views[(p, t)] = views
            torch._foreach_copy_(views, leaves)
        else:  # the slice wraps (T changed, or the ring length is not a multiple of T)
            k = self.length - p
            torch._foreach_copy_([r[:, p:] for r in self.ring], [x[:, :k] for x in leaves])
            torch._foreach_copy_([r[:, : t - k] for r in self.ring], [x[:, k:] for x in leaves])
        first = self.time
        self.time += t
        return first

    def _grow(self, need: int, t: int) -> None:
        old_ring, old_length = self.ring, self.length
        self._allocate(_aligned_length(max(need, 2 * old_length), t))
        steps = torch.arange(self.oldest, self.time)
        src, dst = steps % old_length, steps % self.length
        for new, old in zip(self.ring, old_ring, strict=True):
            new[:, dst] = old[:, src]

    # ----------------------------------------------------------------------------- episodes
    def ends(self, done: torch.Tensor, first: int) -> dict[str, torch.Tensor]:
        """The episodes that ``done`` [N, T] (of the batch written at ``first``) completes.

        Order: by the step they end at, then by env index (the order they completed in). Returns
        ``env``, ``start``, ``end`` (global steps, inclusive) and ``length`` per episode, all
        [K] int64. Nothing is changed until :meth:`finish`.
        """
        n, t = done.shape
        if t == 1:  # one step per env: at most one end per env, already in completion order
            env = torch.nonzero(done.view(n)).view(-1)
            start = self.start[env]
            end = torch.full_like(env, first)
            return {"env": env, "start": start, "end": end, "length": end - start + 1}
        env, col = torch.nonzero(done, as_tuple=True)  # env-major: (env, step) ascending
        end = col + first
        new_env = torch.ones_like(env, dtype=torch.bool)
        new_env[1:] = env[1:] != env[:-1]
        # An episode starts where the env's previous one in this batch ended, or at start[env].
        start = torch.where(new_env, self.start[env], torch.roll(end, 1) + 1)
        last = torch.ones_like(new_env)
        last[:-1] = new_env[1:]
        order = torch.argsort(col * n + env)  # unique keys: a deterministic permutation
        return {
            "env": env[order],
            "start": start[order],
            "end": end[order],
            "length": (end - start + 1)[order],
            "last_env": env[last],
            "next_start": end[last] + 1,
        }

    def rows(
        self, episodes: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Flat ring rows (see :attr:`flat_ring`) of the episodes' steps, one after another; the
        step of each row in its episode; its env. All [sum of lengths] int64."""
        length = episodes["length"]
        total = int(length.sum())
        offset = torch.cumsum(length, 0) - length
        step = torch.arange(total) - torch.repeat_interleave(offset, length, output_size=total)
        env = torch.repeat_interleave(episodes["env"], length, output_size=total)
        time = torch.repeat_interleave(episodes["start"], length, output_size=total) + step
        return env * self.length + time % self.length, step, env

    def end_rows(self, episodes: dict[str, torch.Tensor]) -> torch.Tensor:
        """Flat ring rows of the episodes' last steps, [K] int64."""
        return episodes["env"] * self.length + episodes["end"] % self.length

    def finish(self, episodes: dict[str, torch.Tensor]) -> None:
        """Drop the completed episodes: each env's unfinished episode starts after its last end."""
        if "last_env" in episodes:
            self.start[episodes["last_env"]] = episodes["next_start"]
        else:  # one end per env
            self.start[episodes["env"]] = episodes["end"] + 1
        self.oldest = int(self.start.min())

    # -------------------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """The ring as it is (exact resume), its counters and the keys."""
        return {
            "keys": [list(k) for k in self.keys],
            "ring": [r.clone() for r in self.ring],
            "time": self.time,
            "start": self.start.clone(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> EpisodeStaging:
        ring = state["ring"]
        keys = [tuple(k) for k in state["keys"]]
        if len(ring) != len(keys):
            raise ValueError(f"corrupt staging state: {len(ring)} ring leaves for {len(keys)} keys")
        self = cls.__new__(cls)
        self.keys = keys
        self.num_envs = int(ring[0].shape[0])
        self._specs = [(r.shape[2:], r.dtype, r.device) for r in ring]
        self._allocate(int(ring[0].shape[1]))
        for dst, src in zip(self.ring, ring, strict=True):
            dst.copy_(src)
        self.time = int(state["time"])
        self.start = state["start"].clone().to(torch.int64)
        if self.start.shape != (self.num_envs,) or bool((self.start > self.time).any()):
            raise ValueError("corrupt staging state: episode starts do not match the ring")
        self.oldest = int(self.start.min())
        return self


def _aligned_length(at_least: int, t: int) -> int:
    """Smallest ``t * 2**k >= at_least``: a multiple of T, so batch slices never wrap."""
    length = max(int(t), 1)
    while length < at_least:
        length *= 2
    return length


def ring_length_for(episode_steps: int, t: int) -> int:
    """Ring length that holds every env's unfinished episode of up to ``episode_steps`` steps,
    with batches of ``T = t`` steps (the length the ring grows to; memory estimates use it)."""
    return _aligned_length(max(_MIN_LENGTH, episode_steps + t), t)
