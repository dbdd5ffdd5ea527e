"""Compiled update graphs saved on disk, so that a later process loads them instead of tracing.

``torch.compile`` traces the update's Python (dynamo) again in every new process, with inductor's
cache warm or not: for the fused step of several gradient steps per call that trace is most of a
warm compile, a visible part of a short run's fixed cost and of every job of a sweep. torch's
ahead-of-time compile (``torch.compile(fn).aot_compile``, ``save_compiled_function``,
``torch.compiler.load_compiled_function``) saves the traced graph with its compiled kernels and
its guards in one file, which a later process loads in a fraction of that time.

The file keeps only the guards torch can serialise: dynamo's guards on globals and on object
identities (which function a configuration picked, the loss's class) are dropped. So a file is
valid only for what made it, and :class:`GraphCache` names its files by a key that its caller
derives from everything the graph depends on beyond the guards that remain (the training app:
hermpdqn's source and that of any class of one's own the run names, the packages' versions, the
CPU, the threads and the run's configuration but its seed: ``hermpdqn.app.graph_key``). The
guards that remain (the arguments' shapes and dtypes, the owner's attributes the graph read) are
checked at every call, as dynamo checks them; a file that fails to load, or whose guards fail,
is compiled again the usual way, so a stale or damaged file costs time, never a wrong update.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

logger = logging.getLogger(__name__)

_GUARD_FAILURE = "GuardManager check failed"


class _SavedGraph:
    """A loaded (or just compiled) ahead-of-time graph of ``owner``'s method; on a guard
    failure it hands this and every later call to ``fallback``, the method's plain
    ``torch.compile``."""

    def __init__(
        self, graph: Any, owner: object, fallback: Callable[..., Any], *, loaded: bool
    ) -> None:
        self._graph: Any | None = graph
        self._owner = owner
        self._fallback = fallback
        #: whether the graph came from the file (False: compiled here, ahead of time)
        self.loaded = loaded

    def __getstate__(self) -> dict[str, object]:
        # The step's other graph, traced while this one sits on the step, pickles the step's
        # attributes into its guards' state: a loaded graph (its guard manager) cannot be
        # pickled, and the traced graph never reads it, so it pickles as an empty shell.
        return {"_graph": None, "_owner": None, "_fallback": None, "loaded": self.loaded}

    def __call__(self, *args: object) -> Any:
        if self._graph is not None:
            try:
                # The graph traced the unbound function: its first argument is the owner.
                return self._graph(self._owner, *args)
            except RuntimeError as err:
                if not str(err).startswith(_GUARD_FAILURE):
                    raise
                logger.info("the saved update graph no longer applies (%s); compiling it", err)
                self._graph = None
        return self._fallback(*args)


@dataclass(frozen=True)
class GraphCache:
    """Where compiled graphs of one configuration are saved: ``folder/<name>-<key>.pt2``.

    Args:
        folder: the folder of the files (created when the first is saved).
        key: names the configuration the graphs belong to (see the module docstring); two
            configurations whose graphs could differ must never share a key.
        keep: the folder keeps this many files, those used last (a load counts as a use); older
            ones are deleted when a new one is saved, so that edits of the code, whose every
            version has keys of its own, do not fill the disk.
    """

    folder: Path
    key: str
    keep: int = 32

    def path(self, name: str) -> Path:
        return self.folder / f"{name}-{self.key}.pt2"

    def unsupported_path(self, name: str) -> Path:
        """Where a graph torch could not compile ahead of time says so (with the error), so
        that later processes compile it the usual way at once instead of trying again."""
        return self.folder / f"{name}-{self.key}.unsupported"

    def compiled(
        self, name: str, method: Callable[..., Any], args: tuple[object, ...], **kwargs: Any
    ) -> Callable[..., Any]:
        """``torch.compile(method, **kwargs)`` (``fullgraph=True`` needed) for calls like
        ``method(*args)``: loaded from this cache's file ``name`` where it holds one whose
        guards pass on ``args``, otherwise compiled ahead of time on ``args`` and saved there.
        ``method`` is a bound method; nothing is called."""
        owner = getattr(method, "__self__", None)
        if owner is None:
            raise TypeError(f"GraphCache.compiled needs a bound method, got {method!r}")
        fallback = torch.compile(method, **kwargs)
        if self.unsupported_path(name).is_file():
            return fallback
        path = self.path(name)
        graph = self._load(path, method, owner, args, kwargs.get("options") or {})
        if graph is not None:
            return _SavedGraph(graph, owner, fallback, loaded=True)
        try:
            graph = fallback.aot_compile((args, {}))  # type: ignore[attr-defined]
        except Exception as err:  # torch cannot save this graph: compile it as usual
            logger.info("no ahead-of-time compile of the update (%s)", err)
            self._write(self.unsupported_path(name), f"{type(err).__name__}: {err}\n")
            return fallback
        self._save(graph, path)
        return _SavedGraph(graph, owner, fallback, loaded=False)

    @staticmethod
    def _load(
        path: Path,
        method: Callable[..., Any],
        owner: object,
        args: tuple[object, ...],
        options: dict[str, Any],
    ) -> Any | None:
        if not path.is_file():
            return None
        try:
            # The compile's inductor options apply to the load as well: cpp.vec_isa_ok
            # (hermpdqn.objectives.vec_isa) spares the load inductor's check of the CPU.
            with path.open("rb") as f, torch._inductor.config.patch(options):
                graph = torch.compiler.load_compiled_function(
                    f,
                    f_globals=method.__func__.__globals__,  # type: ignore[attr-defined]
                )
            if graph.guard_check(owner, *args):
                os.utime(path)  # used now: the last to be pruned
                logger.info("loaded the compiled update graph from %s", path)
                return graph
            logger.info("the saved update graph %s does not apply here; compiling it", path)
        except Exception as err:  # a damaged, truncated or foreign file: compile instead
            logger.info("could not load the saved update graph %s (%s); compiling it", path, err)
        return None

    def _save(self, graph: Any, path: Path) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # torch writes a temporary file beside it and renames it: concurrent jobs of a sweep
            # never see a partial file.
            graph.save_compiled_function(os.fspath(path))
            self._prune()
        except Exception as err:  # a full or read-only disk: the run goes on without the file
            logger.warning("could not save the compiled update graph to %s (%s)", path, err)

    def _write(self, path: Path, text: str) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            self._prune()
        except OSError as err:  # a full or read-only disk: the run goes on without the file
            logger.warning("could not write %s (%s)", path, err)

    def _prune(self) -> None:
        """Delete all but the :attr:`keep` files used last."""
        files = []
        for f in [*self.folder.glob("*.pt2"), *self.folder.glob("*.unsupported")]:
            try:
                files.append((f.stat().st_mtime, f))
            except OSError:  # deleted meanwhile by another job's prune
                continue
        for _, f in sorted(files, reverse=True)[self.keep :]:
            f.unlink(missing_ok=True)


__all__ = ["GraphCache"]
