"""What the trainer needs of a replay buffer (``replay._target_``), and a plain-buffer adapter.

:class:`ReplayBufferProtocol` lists every call :class:`hermpdqn.app.trainer.Trainer` makes on
its buffer, with the return types it relies on; :func:`check_replay_buffer` checks a built
buffer against it (the training app calls it when the run is built, so a missing method is one
line naming it, not an ``AttributeError`` in the middle of training).

:class:`PlainReplay` plugs a plain torchrl :class:`~torchrl.data.TensorDictReplayBuffer` (no
hindsight relabelling) into the trainer with one override::

    python -m hermpdqn.train replay._target_=hermpdqn.data.PlainReplay
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler

from hermpdqn.data.buffer import EpisodesWritten


@runtime_checkable
class ReplayBufferProtocol(Protocol):
    """The calls the trainer makes on ``replay._target_``'s instance.

    Built with the keyword arguments of :func:`hermpdqn.app.factory.make_replay` (``capacity,
    compute_reward, strategy, k, successes_terminate, goal_switching, batch_size, seed``, and
    with goal switching ``gsm_subgoal, catch_radius``); a class may take ``**kwargs`` and ignore
    what it does not use.

    Optional, used where present: ``sample_minibatches(batch_size, n) -> Sequence[TensorDictBase]``
    (an episode's n minibatches in one call; otherwise ``sample`` is called n times) and
    ``restrict_sample_keys(keys)`` (samples then need to carry only the loss's ``in_keys``).
    """

    def extend_trajectories(self, batch: TensorDictBase) -> EpisodesWritten:
        """Take a collector batch [N, T]; store what it completes; say which episodes ended."""
        ...

    def sample(self, batch_size: int) -> TensorDictBase:
        """A minibatch [batch_size] with the loss's keys (see :class:`~hermpdqn.objectives.PDQNLoss`)."""
        ...

    def __len__(self) -> int:
        """Transitions stored (updates start at ``optim.learning_starts``)."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly (stored in checkpoints)."""
        ...

    def load_state_dict(self, state_dict: dict[str, Any]) -> None: ...


REQUIRED = ("extend_trajectories", "sample", "__len__", "state_dict", "load_state_dict")
"""The methods of :class:`ReplayBufferProtocol` a buffer must have."""


class ReplayBufferError(TypeError):
    """A replay buffer lacks a method the trainer calls; the message names it."""


def check_replay_buffer(buffer: object, target: str = "replay._target_") -> None:
    """Raise :class:`ReplayBufferError` naming the missing method(s) if ``buffer`` lacks one of
    :data:`REQUIRED`."""
    missing = [m for m in REQUIRED if not callable(getattr(buffer, m, None))]
    if missing:
        raise ReplayBufferError(
            f"{target} ({type(buffer).__qualname__}) lacks {', '.join(missing)}, which the "
            "trainer calls: see hermpdqn.data.ReplayBufferProtocol"
        )


class PlainReplay:
    """A plain torchrl replay buffer behind :class:`ReplayBufferProtocol`: every step is stored
    as it arrives and sampled uniformly, with no relabelling (as MP-DQN / P-DQN with
    ``replay.strategy=none``).

    Besides the torchrl buffer it keeps, per environment, the running length, return and success
    of the current episode, which is what :class:`~hermpdqn.data.EpisodesWritten` reports when an
    episode ends. Sampling draws from the buffer's own seeded generator.
    """

    def __init__(self, capacity: int, *, batch_size: int = 128, seed: int = 0, **_: Any) -> None:
        self.generator = torch.Generator().manual_seed(seed)
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(capacity),
            sampler=RandomSampler(),
            batch_size=batch_size,
            generator=self.generator,
        )
        self._keys: list[NestedKey] | None = None
        self._running: dict[str, torch.Tensor] | None = None

    def extend_trajectories(self, batch: TensorDictBase) -> EpisodesWritten:
        if batch.ndim == 1:
            batch = batch.unsqueeze(-1)
        n, steps = batch.shape
        # Step-major, so the storage holds the steps in the order they happened.
        ordered = batch.transpose(0, 1).reshape(-1)
        self.buffer.extend(ordered.select(*self._keys) if self._keys else ordered.clone())
        if self._running is None:
            self._running = {
                "length": torch.zeros(n, dtype=torch.int64),
                "return": torch.zeros(n),
                "success": torch.zeros(n, dtype=torch.bool),
            }
        run = self._running
        done = batch["next", "done"].reshape(n, steps)
        reward = batch["next", "reward"].reshape(n, steps)
        success = batch["next", "success"].reshape(n, steps)
        ended: dict[str, list[torch.Tensor]] = {
            k: [] for k in ("length", "return", "success", "env")
        }
        for t in range(steps):  # episodes in the order they ended: by step, then by env
            run["length"] += 1
            run["return"] += reward[:, t]
            run["success"] |= success[:, t]
            envs = done[:, t].nonzero().squeeze(-1)
            if envs.numel():
                for key in ("length", "return", "success"):
                    ended[key].append(run[key][envs].clone())
                    run[key][envs] = 0
                ended["env"].append(envs)
        if not ended["env"]:
            return EpisodesWritten(
                0,
                torch.zeros(0, dtype=torch.int64),
                torch.zeros(0, dtype=torch.bool),
                torch.zeros(0),
                torch.zeros(0, dtype=torch.int64),
            )
        cat = {k: torch.cat(v) for k, v in ended.items()}
        return EpisodesWritten(
            int(cat["env"].numel()), cat["length"], cat["success"], cat["return"], cat["env"]
        )

    def restrict_sample_keys(self, keys: Sequence[NestedKey] | None) -> None:
        """Store only these keys (the loss's ``in_keys``); None stores every key."""
        self._keys = None if keys is None else list(keys)

    def sample(self, batch_size: int) -> TensorDictBase:
        return self.buffer.sample(batch_size)

    def __len__(self) -> int:
        return len(self.buffer)

    def state_dict(self) -> dict[str, Any]:
        return {
            "buffer": self.buffer.state_dict(),
            "generator": self.generator.get_state(),
            "running": self._running,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.buffer.load_state_dict(state_dict["buffer"])
        self.generator.set_state(state_dict["generator"])
        self._running = state_dict["running"]
