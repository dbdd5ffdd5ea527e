"""Signals before an app has installed its own handlers.

``python -m hermpdqn.train`` and ``python -m hermpdqn.evaluate`` take a moment to import torch,
torchrl and Hydra. A SIGINT or SIGTERM in that time would end in a ``KeyboardInterrupt``
traceback or a silent kill; :func:`exit_on_signal_until_started` makes it one line and exit
128 + signal instead, until the app replaces these handlers with its own.
"""

from __future__ import annotations

import signal
import sys
from types import FrameType


def _exit(signum: int, frame: FrameType | None) -> None:
    print(f"interrupted by {signal.Signals(signum).name} before it started", file=sys.stderr)
    raise SystemExit(128 + signum)


def exit_on_signal_until_started() -> None:
    """Install the one-line exit for SIGINT and SIGTERM (call first thing in ``__main__``)."""
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _exit)
