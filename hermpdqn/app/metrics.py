"""Run records: ``metrics.jsonl`` in the run directory (always) and W&B (optional, offline by default).

W&B is used directly rather than through torchrl's ``WandbLogger`` because that one leaves
``WANDB_MODE`` set in the process environment (it would leak into the next job of a multirun
that reuses the process) and offers no explicit ``finish``. Every run here passes ``mode=``
explicitly (it beats the environment variable), uses ``reinit``-safe start-up by finishing any
run left open in the process, and is always finished in :meth:`RunLogger.close`.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _jsonable(value: Any) -> Any:
    if hasattr(value, "item") and getattr(value, "numel", lambda: 1)() == 1:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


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
        mode: str = "offline",
        project: str = "hermpdqn",
        group: str | None = None,
        name: str | None = None,
        config: dict[str, Any] | None = None,
        resume_id: str | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._jsonl = open(self.run_dir / "metrics.jsonl", "a", buffering=1)  # noqa: SIM115
        self._wandb_run: Any = None
        if backend == "wandb" and mode != "disabled":
            import wandb

            if wandb.run is not None:
                # A run left open in this process (a previous multirun job that crashed) would
                # otherwise swallow this one's metrics.
                wandb.finish()
            self._wandb_run = wandb.init(
                project=project,
                group=group,
                name=name,
                config=config,
                dir=str(self.run_dir),
                mode=mode,
                id=resume_id,
                resume="allow" if resume_id else None,
                settings=wandb.Settings(silent=True, console="off", x_disable_stats=True),
            )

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
            self._wandb_run.log({k: v for k, v in record.items() if v is not None}, step=step)

    def close(self) -> None:
        """Flush the JSONL file and finish the W&B run (before the next multirun job starts)."""
        if not self._jsonl.closed:
            self._jsonl.close()
        if self._wandb_run is not None:
            self._wandb_run.finish()
            self._wandb_run = None
