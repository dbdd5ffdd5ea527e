"""What a training run shows while it runs: a live bar on a terminal, plain lines elsewhere.

On a terminal (or with ``progress=true``) a tqdm bar of episodes with the recent success rate.
Off a terminal (a log file, a batch job) one plain line on stderr every
``log_interval_episodes`` episodes: the episode, the success rate over the last 100 episodes, the
latest greedy evaluation, environment steps per second, elapsed and estimated remaining time.
``progress=false`` shows neither. The final evaluation reports its progress the same way.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import Any, TextIO


def _clock(seconds: float) -> str:
    s = int(max(seconds, 0))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class TrainingProgress:
    """Progress of one run's training episodes (see the module docstring).

    Args:
        total: the episode budget.
        initial: episodes already done (a resumed run).
        label: names the run in every line, e.g. ``hermpdqn direct s0``.
        interval: episodes between plain lines.
        show: True / False, or None: a bar on a terminal, plain lines otherwise.
        stream: where it writes (default: stderr).
    """

    def __init__(
        self,
        total: int,
        *,
        initial: int = 0,
        label: str = "",
        interval: int = 10,
        show: bool | None = None,
        stream: TextIO | None = None,
    ) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.total, self.initial, self.label, self.interval = total, initial, label, interval
        self.mode = "off" if show is False else "bar"
        if show is None and not self.stream.isatty():
            self.mode = "lines"
        self.t0 = time.perf_counter()
        self.next_line = initial + interval
        self.bar: Any = None
        if self.mode == "bar":
            from tqdm import tqdm

            self.bar = tqdm(
                total=total,
                initial=initial,
                unit="ep",
                desc=label,
                dynamic_ncols=True,
                file=self.stream,
            )

    def update(
        self,
        episodes: int,
        recent_success: Sequence[float],
        *,
        env_steps_per_s: float | None = None,
        last_eval: float | None = None,
    ) -> None:
        """After a batch: ``episodes`` done, the success flags of the last (up to 100) episodes.
        Called once per collector batch that ends an episode: it does nothing more than compare
        two integers unless it draws."""
        if self.mode == "off":
            return
        due = episodes >= self.next_line or episodes >= self.total
        if self.mode == "lines" and not due:
            return
        s = list(recent_success)
        sr100 = sum(s) / max(len(s), 1)
        if self.mode == "bar":
            self.bar.n = min(episodes, self.total)
            sr10 = sum(s[-10:]) / max(len(s[-10:]), 1)
            postfix = {"sr10": f"{sr10:.2f}", "sr100": f"{sr100:.2f}"}
            if last_eval is not None:
                postfix["eval"] = f"{last_eval:.2f}"
            self.bar.set_postfix(postfix, refresh=False)
            self.bar.refresh()
        else:
            self.next_line = (episodes // self.interval + 1) * self.interval
            elapsed = time.perf_counter() - self.t0
            done = episodes - self.initial
            remaining = elapsed / done * (self.total - episodes) if done > 0 else float("nan")
            parts = [
                f"episode {episodes}/{self.total}",
                f"success(100) {sr100:.3f}",
                f"eval {'-' if last_eval is None else f'{last_eval:.3f}'}",
            ]
            if env_steps_per_s is not None:
                parts.append(f"{env_steps_per_s:.0f} env steps/s")
            parts.append(f"elapsed {_clock(elapsed)}")
            parts.append(f"remaining {'-' if remaining != remaining else _clock(remaining)}")
            self.stream.write(f"[{self.label}] " + " | ".join(parts) + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class EvaluationProgress:
    """Progress of an evaluation of ``total`` episodes: a bar on a terminal, otherwise a plain
    line after the first round of episodes run side by side, then one per tenth of the episodes
    and one at the end (``show`` as for :class:`TrainingProgress`)."""

    def __init__(
        self, total: int, *, label: str = "", show: bool | None = None, stream: TextIO | None = None
    ) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.total, self.label = total, label
        self.mode = "off" if show is False else "bar"
        if show is None and not self.stream.isatty():
            self.mode = "lines"
        self.t0 = time.perf_counter()
        self._next_line = 0
        self.bar: Any = None
        if self.mode == "bar":
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="ep", desc=label, file=self.stream, leave=False)

    def __call__(self, episodes_done: int) -> None:
        done = min(episodes_done, self.total)
        if self.mode == "bar":
            self.bar.n = done
            self.bar.refresh()
        elif self.mode == "lines" and (done >= self._next_line or done == self.total):
            self._next_line = done + max(1, self.total // 10)
            self.stream.write(
                f"[{self.label}] {done}/{self.total} episodes, "
                f"elapsed {_clock(time.perf_counter() - self.t0)}\n"
            )
            self.stream.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
