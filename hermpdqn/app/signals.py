"""Signals before an app has installed its own handlers.

``python -m hermpdqn.train`` and ``python -m hermpdqn.evaluate`` take a moment to import torch,
torchrl and Hydra. A SIGINT or SIGTERM in that time would end in a ``KeyboardInterrupt``
traceback or a silent kill; :func:`exit_on_signal_until_started` makes it one line and exit
128 + signal instead, until the app replaces these handlers with its own.
:func:`signals_deferred` holds them back while torch is imported.
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator
from types import FrameType


def _exit(signum: int, frame: FrameType | None) -> None:
    print(f"interrupted by {signal.Signals(signum).name} before it started", file=sys.stderr)
    raise SystemExit(128 + signum)


def exit_on_signal_until_started() -> None:
    """Install the one-line exit for SIGINT and SIGTERM (call first thing in ``__main__``)."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _exit)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs, then deliver them to the handlers in
    place before it.

    For torch's import: a handler that raises inside it leaves torch half-initialised, and such
    a process can abort at exit (SIGABRT) instead of ending in its one line. The block finishes
    first (the import takes a moment), then the signal takes its usual course.
    """
    held: list[int] = []
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for signum in dict.fromkeys(held):  # each signal once, in the order they came
            signal.raise_signal(signum)
