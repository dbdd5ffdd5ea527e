"""CPython's cyclic garbage collector during a run: the long-lived heap is left out of its scans.

Once torch, torchrl and inductor are loaded and the update is compiled, the interpreter holds
millions of long-lived objects (dynamo's, sympy's and inductor's among them). Every full
collection of CPython's cyclic garbage collector traverses all of them, and a run's own
allocations (TensorDicts at every environment step) set off such collections again and again,
although none of those objects becomes garbage while the run trains; the interpreter's last
collection, when the process exits, traverses them once more. :func:`gc.freeze` moves every
object alive at that moment into the permanent generation, which collections skip
(https://docs.python.org/3/library/gc.html#gc.freeze). Objects created later are collected as
before, and reference counting frees frozen objects as usual: only a reference cycle among
frozen objects waits for :func:`gc.unfreeze` to be collected.

Nothing a run computes depends on when the collector runs, so this changes its time alone.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

_depth = 0
"""How many :func:`frozen_heap` blocks are open."""


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Freeze the objects alive now for the block (:func:`gc.freeze`); unfreeze them after it,
    so that a process that goes on (a notebook, a sweep's worker between its jobs) collects its
    garbage as before. Where objects were frozen already when it opened (an outer block, or the
    process's own freeze), it leaves them frozen."""
    global _depth
    unfreeze_at_end = gc.get_freeze_count() == 0
    gc.freeze()
    _depth += 1
    try:
        yield
    finally:
        _depth -= 1
        if unfreeze_at_end:
            gc.unfreeze()


def freeze_new_objects() -> None:
    """Inside :func:`frozen_heap`, freeze the objects created since it opened as well (the
    update's compiled graph, once its first call has built or loaded it); outside, nothing."""
    if _depth:
        gc.freeze()


def freeze_before_exit() -> None:
    """Spare the interpreter its last collection of the whole heap when the process is about to
    exit: the memory goes back to the system with the process anyway. For the command-line
    entry points only, after their last output."""
    gc.freeze()
