"""Run records: ``metrics.jsonl`` in the run directory (always) and W&B (optional, offline by default).

W&B is used directly rather than through torchrl's ``WandbLogger`` because that one leaves
``WANDB_MODE`` set in the process environment (it would leak into the next job of a multirun
that reuses the process) and offers no explicit ``finish``. Every run here passes ``mode=``
explicitly (resolved by :func:`resolve_wandb_mode`: ``logger.mode``, else ``WANDB_MODE``, else
offline), finishes any run left open in the process before starting, and is always finished in
:meth:`RunLogger.close`. Every metric is stepped by the episode count (``define_metric``), so
W&B's charts show success rate against training episodes.

An online run checks, before anything is built, that W&B credentials exist and that the W&B
server answers (:func:`check_wandb_online`), so that a run without them fails at once with one
line instead of a traceback or a long wait.
"""

from __future__ import annotations

import json
import logging
import math
import netrc
import os
import socket
import urllib.parse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _jsonable(value: Any) -> Any:
    if hasattr(value, "item") and getattr(value, "numel", lambda: 1)() == 1:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


WANDB_MODES = ("offline", "online", "disabled")
_DEFAULT_BASE_URL = "https://api.wandb.ai"


class WandbUnavailable(RuntimeError):
    """W&B online mode cannot work here; the message says what to do instead."""


def resolve_wandb_mode(configured: str | None, environ: dict[str, str] | None = None) -> str:
    """The W&B mode of a run: ``logger.mode`` when set, else ``WANDB_MODE`` from the environment
    (``environ``: default ``os.environ``), else ``offline``. ``WANDB_MODE=dryrun`` (W&B's old name)
    is offline; ``run`` is online."""
    if configured is not None:
        return configured
    env = (os.environ if environ is None else environ).get("WANDB_MODE", "").strip().lower()
    env = {"dryrun": "offline", "run": "online"}.get(env, env)
    if env in WANDB_MODES:
        return env
    if env:
        raise WandbUnavailable(
            f"WANDB_MODE={env!r} is not a W&B mode: use one of {', '.join(WANDB_MODES)}"
        )
    return "offline"


_WHAT_TO_DO = (
    "run `wandb login` (or set WANDB_API_KEY), or train with logger.mode=offline "
    "(upload later with `wandb sync`) or logger=none"
)


def check_wandb_online(environ: dict[str, str] | None = None, *, timeout_s: float = 5.0) -> None:
    """Raise :class:`WandbUnavailable` unless W&B credentials exist (``WANDB_API_KEY`` or a
    netrc entry for the W&B host) and the host accepts a connection within ``timeout_s``."""
    env = os.environ if environ is None else environ
    base = env.get("WANDB_BASE_URL", _DEFAULT_BASE_URL)
    url = urllib.parse.urlparse(base)
    host = url.hostname or "api.wandb.ai"
    if not env.get("WANDB_API_KEY"):
        try:
            entry = netrc.netrc(env.get("NETRC")).authenticators(host)
        except (OSError, netrc.NetrcParseError):
            entry = None
        if entry is None:
            raise WandbUnavailable(
                f"logger.mode=online needs W&B credentials for {host}: {_WHAT_TO_DO}"
            )
    port = url.port or (443 if url.scheme == "https" else 80)
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as err:
        raise WandbUnavailable(
            f"logger.mode=online cannot reach the W&B server {base} ({err.strerror or err}): "
            f"{_WHAT_TO_DO}"
        ) from None


class RunLogger:
    """Writes metric records to ``<run_dir>/metrics.jsonl`` and, if enabled, to W&B.

    Args:
        run_dir: the run directory.
        backend: ``"wandb"`` or ``"none"``.
        mode: W&B mode (``offline``, ``online`` or ``disabled``).
        project, group, name: W&B run identity.
        config: the resolved configuration (logged to W&B as the run's config).
        resume_id: W&B run id to continue (a resumed training run keeps its W&B run).
    """

    def __init__(
        self,
        run_dir: str | os.PathLike[str],
        *,
        backend: str = "none",
        mode: str | None = "offline",
        project: str = "hermpdqn",
        group: str | None = None,
        name: str | None = None,
        tags: Sequence[str] = (),
        config: dict[str, Any] | None = None,
        resume_id: str | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._jsonl = open(self.run_dir / "metrics.jsonl", "a", buffering=1)  # noqa: SIM115
        self._wandb_run: Any = None
        self.mode = resolve_wandb_mode(mode) if backend == "wandb" else "disabled"
        if self.mode != "disabled":
            import wandb

            if wandb.run is not None:
                # A run left open in this process (a previous multirun job that crashed) would
                # otherwise swallow this one's metrics.
                wandb.finish()
            self._wandb_run = wandb.init(
                project=project,
                group=group,
                name=name,
                tags=list(tags),
                config=config,
                dir=str(self.run_dir),
                mode=self.mode,
                id=resume_id,
                resume="allow" if resume_id else None,
                settings=wandb.Settings(
                    silent=True, console="off", x_disable_stats=True, init_timeout=60
                ),
            )
            # Every metric against the training episodes, not W&B's internal step.
            self._wandb_run.define_metric("episode")
            self._wandb_run.define_metric("*", step_metric="episode")

    @property
    def wandb_id(self) -> str | None:
        """The W&B run id (stored in checkpoints so a resumed run continues the same W&B run)."""
        return None if self._wandb_run is None else self._wandb_run.id

    @property
    def wandb_dir(self) -> str | None:
        """Where W&B wrote this run's files (for offline runs: what `wandb sync` uploads)."""
        return None if self._wandb_run is None else str(Path(self._wandb_run.dir).parent)

    def log(self, metrics: dict[str, Any], step: int) -> None:
        """Write one record; ``step`` is the number of training episodes completed."""
        record = {"episode": step, **{k: _jsonable(v) for k, v in metrics.items()}}
        self._jsonl.write(json.dumps(record) + "\n")
        if self._wandb_run is not None:
            self._wandb_run.log({k: v for k, v in record.items() if v is not None})

    def summarize(self, values: dict[str, Any]) -> None:
        """Set values of the W&B run's summary (e.g. the final greedy success rate)."""
        if self._wandb_run is not None:
            for k, v in values.items():
                if _jsonable(v) is not None:
                    self._wandb_run.summary[k] = _jsonable(v)

    def close(self) -> None:
        """Flush the JSONL file and finish the W&B run (before the next multirun job starts)."""
        if not self._jsonl.closed:
            self._jsonl.close()
        if self._wandb_run is not None:
            self._wandb_run.finish()
            self._wandb_run = None
