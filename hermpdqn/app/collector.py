"""The training collector: torchrl's ``Collector``, plus the pending step a resume needs.

A resumed run must continue from the very step input the interrupted one would have fed its
policy next. torchrl's ``Collector.state_dict`` leaves that pending step out ("runtime
environment state is not generally serializable"); ours is plain tensors, so this subclass
reads and restores it. It is the one place that touches the collector's internals, against the
torchrl versions pyproject.toml allows (the exact-resume tests compare a resumed run with a
straight one).
"""

from __future__ import annotations

from typing import Any

from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector


class ResumableCollector(Collector):
    """torchrl's ``Collector`` whose pending step input can be saved and restored."""

    def pending_step(self) -> dict[str, Any]:
        """The next policy input (the last env output, stepped), as a plain dict of tensors."""
        return self._carrier.to_dict()

    def restore_pending_step(self, state: dict[str, Any]) -> None:
        """Make ``state`` (from :meth:`pending_step`) the next policy input."""
        carrier: TensorDictBase = self._carrier
        carrier.update(TensorDict(state, batch_size=carrier.batch_size))
