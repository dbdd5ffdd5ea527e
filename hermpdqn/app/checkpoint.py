"""Safe, atomic checkpoints.

Checkpoints are plain ``torch.save`` files of tensors and primitive containers only, and are read
back with ``torch.load(..., weights_only=True)``: a checkpoint from somebody else can therefore not
run code on the user's machine (a pickle with a ``__reduce__`` payload is refused, not executed).
A truncated, corrupted or foreign file raises :class:`CheckpointError` naming the file instead of
a raw unpickling traceback. Writes go to a temporary file in the same directory that is renamed
over the destination, so an interrupted write never leaves a half-written checkpoint behind.
"""

from __future__ import annotations

import os
import pickle
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import torch

FORMAT = "hermpdqn-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint file cannot be read safely: missing, truncated, corrupted or not ours."""


class RunWriteError(OSError):
    """A run's file could not be written (a full disk, a read-only folder); names the file."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        super().__init__(f"cannot write {str(path)!r}: {reason}; the previous file is intact")
        self.path = str(path)


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> Path:
    """``torch.save`` to ``path`` through a temporary file and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise RunWriteError(path, err.strerror or str(err)) from None
    except RuntimeError as err:
        Path(tmp).unlink(missing_ok=True)
        # torch's writer reports a failed write (a full disk) as "[enforce fail ...] file write
        # failed"; the previous file at ``path`` is untouched.
        if "write" in str(err).lower():
            raise RunWriteError(path, "the write failed (is the disk full?)") from None
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write a checkpoint atomically; ``payload`` must hold only tensors and primitive containers."""
    return atomic_torch_save({"format": FORMAT, "format_version": FORMAT_VERSION, **payload}, path)


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` with ``weights_only=True``.

    Raises:
        CheckpointError: the file is missing, truncated, corrupted, unsafe (it would need to run
            code to load) or not a hermpdqn checkpoint. The message names the file.
    """
    path = Path(path)
    if path.is_dir():
        path = resolve_checkpoint(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        # weights_only refuses anything that would construct arbitrary objects: report it as an
        # unsafe or foreign file rather than printing the unpickler's traceback.
        lines = [ln.strip() for ln in str(err).splitlines()]
        # The unpickler names a refused global ("Unsupported global: GLOBAL x" or "unsupported
        # GLOBAL x whose module x is blocked"); anything else is a broken byte stream.
        unsafe = next(
            (ln for ln in lines if "global" in ln.lower() and "unsupported" in ln.lower()), None
        )
        if unsafe is None:
            raise CheckpointError(
                f"checkpoint {str(path)!r} is truncated or corrupted and cannot be read "
                f"(not a torch checkpoint: {lines[-1] if lines else 'unreadable pickle'})"
            ) from None
        raise CheckpointError(
            f"checkpoint {str(path)!r} is not a safe hermpdqn checkpoint: loading it would need "
            f"to run code, which weights_only=True refuses ({unsafe.split('WeightsUnpickler error: ')[-1]})"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as err:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is truncated or corrupted and cannot be read "
            f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else 'no detail'})"
        ) from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not a hermpdqn checkpoint (no '{FORMAT}' header)")
    if obj.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {str(path)!r} has format version {obj['format_version']}, newer than this "
            f"hermpdqn ({FORMAT_VERSION}): upgrade hermpdqn to read it"
        )
    return obj


def resolve_checkpoint(path: str | os.PathLike[str]) -> Path:
    """A checkpoint file from a file path or a run directory (its ``checkpoints/last.pt``)."""
    path = Path(path)
    if path.is_dir():
        for candidate in (path / "checkpoints" / "last.pt", path / "last.pt"):
            if candidate.is_file():
                return candidate
        raise CheckpointError(
            f"run directory {str(path)!r} holds no checkpoints/last.pt to resume from"
        )
    return path
