"""One run directory, one process, one history: the rules a run applies to its folder.

- **One process per run directory**: :class:`RunDirLock` holds an exclusive ``fcntl.flock`` on
  ``<run_dir>/.lock`` for the whole run; the OS releases it when the process ends, however it
  ends (a SIGKILL included), so a lock is never stale. A second process is refused.
- **No silent change on resume**: :func:`check_resume_overrides` refuses a command-line override
  of a key outside :data:`RESUME_OVERRIDABLE` whose value differs from the checkpoint's.
- **No run over another run**: :func:`check_fresh_run_dir` refuses a fresh run into a folder that
  already holds a run's records but no checkpoint to resume (``overwrite=true`` clears them).
- **No episode logged twice**: :func:`truncate_metrics` cuts ``metrics.jsonl`` back to the
  checkpoint's episode when a run resumes.
- **No debris**: :func:`remove_stale_temp_files` deletes the temporary files of writes that a
  killed process left (every write here goes through a ``.<name>.*tmp`` file and a rename).
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from hermpdqn.app.config import ConfigError

RESUME_OVERRIDABLE = (
    "episodes",
    "eval_episodes",
    "resume",
    "progress",
    "logger",
    "eval",
    "checkpoint",
    "overwrite",
    "num_threads",
    "mkl_avx512",
)
"""Keys of a resumed run that the current command line may set (where it leaves one alone, the
checkpoint's value stands, not the value today's defaults would give it): they change how long to train and how to report, never what is being trained (the thread count
and MKL's kernels change only the rounding; a run resumes with the kernels it trained with, or
stops: :func:`hermpdqn.app.trainer.run_training`)."""
# Config groups whose choice a resumed run compares with the checkpoint's, by the value they set.
_GROUP_VALUE = {"env": "env.preset", "algo": "algo", "experiment": "experiment.name"}
RUN_RECORDS = ("metrics.jsonl", "eval.json", "run.json", "policy.pt")
"""Files whose presence means a folder already holds a run."""


class RunDirError(RuntimeError):
    """The run directory cannot be used as asked; the message names it and what to do."""


class RunDirLock:
    """Exclusive lock of a run directory for the lifetime of this object's context."""

    def __init__(self, run_dir: str | os.PathLike[str]) -> None:
        self.run_dir = Path(run_dir)
        self._fd: int | None = None

    def __enter__(self) -> RunDirLock:
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunDirError(
                f"cannot create the run directory {str(self.run_dir)!r}: {err.strerror or err}"
            ) from None
        path = self.run_dir / ".lock"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunDirError(
                f"run directory {str(self.run_dir)!r} is in use by another process (pid "
                f"{holder}); wait for it to end, or choose another directory (hydra.run.dir=...)"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` through ``.<name>.tmp`` beside it and a rename, so that a reader
    (or a kill) never sees half a file; a kill leaves at most the temporary file, which
    :func:`remove_stale_temp_files` removes at the next start."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_json_atomic(path: str | os.PathLike[str], obj: Any) -> Path:
    """:func:`write_text_atomic` of ``obj`` as indented JSON (the run folder's records)."""
    return write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


def remove_stale_temp_files(run_dir: str | os.PathLike[str]) -> list[Path]:
    """Delete ``.<name>.*tmp`` files of interrupted writes in the run directory and its
    ``checkpoints/`` (call with the lock held: no other process is writing them)."""
    removed = []
    for folder in (Path(run_dir), Path(run_dir) / "checkpoints"):
        for tmp in folder.glob(".*tmp"):
            if tmp.is_file():
                tmp.unlink()
                removed.append(tmp)
    return removed


def remove_if_only_hydra_files(run_dir: str | os.PathLike[str]) -> bool:
    """Remove ``run_dir`` if it holds nothing but what Hydra writes at a job's start (its
    ``.hydra/`` folder and an empty ``train.log``), and the parents this leaves empty below the
    current directory (``outputs/<algo>-<task>/``): a run refused before it began leaves no
    folder behind. Returns whether it was removed; any other content keeps the folder."""
    import shutil

    path = Path(run_dir)
    if not path.is_dir():
        return False
    for entry in path.iterdir():
        if entry.name == ".hydra" and entry.is_dir():
            continue
        if entry.name == "train.log" and entry.is_file() and entry.stat().st_size == 0:
            continue
        return False
    shutil.rmtree(path)
    cwd = Path.cwd().resolve()
    parent = path.resolve().parent
    while parent != cwd and cwd in parent.parents and not any(parent.iterdir()):
        parent.rmdir()
        parent = parent.parent
    return True


def check_fresh_run_dir(run_dir: str | os.PathLike[str], *, overwrite: bool) -> None:
    """Refuse a fresh run into a folder that holds another run's records (no checkpoint to
    resume from), unless ``overwrite``: then those records are deleted first."""
    run_dir = Path(run_dir)
    found = [name for name in RUN_RECORDS if (run_dir / name).exists()]
    if not found:
        return
    if not overwrite:
        raise RunDirError(
            f"run directory {str(run_dir)!r} already holds a run ({', '.join(found)}) but no "
            "checkpoint to resume from: choose another directory, or add overwrite=true to "
            "replace it"
        )
    for name in found:
        (run_dir / name).unlink()


def truncate_metrics(run_dir: str | os.PathLike[str], episode: int) -> int:
    """Keep the ``metrics.jsonl`` records up to ``episode`` (a resumed run's checkpoint), so the
    records written after that checkpoint by the interrupted process are not logged twice (nor
    the final evaluation's, which a resumed run writes again).
    Returns the number of records removed."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return 0
    kept, removed = [], 0
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a kill
            removed += 1
            continue
        # The final evaluation's record comes after the last checkpoint: a resumed run
        # evaluates again and logs it again.
        final = any(str(k).startswith("final/") for k in record)
        if int(record.get("episode", 0)) <= episode and not final:
            kept.append(line)
        else:
            removed += 1
    if removed:
        write_text_atomic(path, "".join(f"{line}\n" for line in kept))
    return removed


def _parse(overrides: Iterable[str]) -> list[tuple[str, Any]]:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    out = []
    for o in OverridesParser.create().parse_overrides(list(overrides)):
        key = o.key_or_group.lstrip("+~")
        out.append((key, o.value()))
    return out


def override_keys(overrides: Iterable[str]) -> list[str]:
    """The keys (or config groups) that command-line ``overrides`` set, without ``+`` / ``~``."""
    return [key for key, _ in _parse(overrides)]


def check_resume_overrides(
    overrides: Iterable[str], current: DictConfig, stored: dict[str, Any]
) -> None:
    """Raise :class:`ConfigError` for the first command-line override outside
    :data:`RESUME_OVERRIDABLE` that asks for another value than the checkpoint's.

    ``current``: the config composed from the command line; ``stored``: the checkpoint's
    resolved config. Group overrides (``env=``, ``algo=``, ``experiment=``) compare the value
    their preset sets (``env.preset``, ``algo``, ``experiment.name``).
    """
    stored_cfg = OmegaConf.create(stored)
    for key, _ in _parse(overrides):
        if key.startswith(("hydra.", "hydra/")) or key.split(".")[0] in RESUME_OVERRIDABLE:
            continue
        selected = _GROUP_VALUE.get(key, key)
        if key not in _GROUP_VALUE and "/" in key:
            continue  # another config group: its values are checked where they are overridden
        requested = OmegaConf.select(current, selected, default=None)
        in_checkpoint = OmegaConf.select(stored_cfg, selected, default=None)
        if isinstance(requested, DictConfig):
            requested = OmegaConf.to_container(requested, resolve=True)
        if isinstance(in_checkpoint, DictConfig):
            in_checkpoint = OmegaConf.to_container(in_checkpoint, resolve=True)
        if requested != in_checkpoint:
            raise ConfigError(
                f"cannot resume with {key}={requested!r}: the checkpoint was trained with "
                f"{selected}={in_checkpoint!r}. A resumed run trains its checkpoint's "
                f"configuration; only {', '.join(RESUME_OVERRIDABLE)} may change (drop the "
                "override, or start a new run in another directory)"
            )
