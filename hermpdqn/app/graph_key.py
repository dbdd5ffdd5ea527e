"""The key that names a run's saved update graphs (:mod:`hermpdqn.objectives.graph_cache`).

A saved graph keeps only the guards torch can serialise, so its key must change with everything
else its trace depended on: hermpdqn's own source (an edit of a checkout changes the key), the
source of any loss or network class of one's own that the run names, the packages' versions,
the CPU's features, torch's threads, the environment variables read by torch, inductor, oneDNN,
MKL and OpenMP (``ATEN_CPU_CAPABILITY`` picks inductor's vector instructions), and every section
of the configuration that shapes the update: the task, the agent, the loss, the optimiser (with
the precision and library its ``auto`` values resolved to), the replay and the evaluation's
networks. It leaves out what only picks numbers fed to the graph or what the run does around it
(the seed, the episodes, the logger, checkpoints, progress), so the jobs of a seed sweep share
their graphs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import importlib.util
import inspect
import json
import os
import platform
import sys
from functools import cache
from pathlib import Path

import torch
from hydra.utils import get_class

from hermpdqn.app.config import TrainConfig
from hermpdqn.objectives.cpuinfo import cpu_flags
from hermpdqn.objectives.mkl_dispatch import mkl_avx512_active

#: Prefixes of the environment variables whose values can change a compiled graph or its kernels.
_ENV_PREFIXES = (
    "TORCH",
    "INDUCTOR",
    "ATEN_",
    "MKL_",
    "OMP_",
    "KMP_",
    "DNNL_",
    "ONEDNN_",
    "CXX",
    "CC",
)
#: The configuration's sections (and top-level keys) that shape the update's graph.
_SECTIONS = ("algo", "device", "env", "agent", "loss", "optim", "replay")


@cache
def _package_digest() -> str:
    """sha256 of hermpdqn's Python source files (names and contents)."""
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _class_source(target: str) -> str | None:
    """The digest of the module file of ``target``'s class where it lies outside hermpdqn,
    ``"hermpdqn"`` inside it; None where its source cannot be read (no key then)."""
    cls = get_class(target)
    module = cls.__module__.split(".")[0]
    if module == "hermpdqn":
        return "hermpdqn"
    try:
        source = inspect.getsourcefile(cls)
    except TypeError:
        source = None
    if source is None:
        spec = importlib.util.find_spec(cls.__module__)
        source = spec.origin if spec is not None else None
    if source is None or not os.path.isfile(source):
        return None
    return hashlib.sha256(Path(source).read_bytes()).hexdigest()


def update_graph_key(cfg: TrainConfig, *, matmul_precision: str, matmul_library: str) -> str | None:
    """The key of ``cfg``'s update graphs on this machine, or None where a class the run names
    has no readable source (its graphs are then never saved). ``matmul_precision`` and
    ``matmul_library`` are what the run's ``auto`` values resolved to."""
    classes = {"loss": cfg.loss._target_}
    classes.update({f"agent.{k}": getattr(cfg.agent, k)["_target_"] for k in ("qnet", "actor")})
    sources = {name: _class_source(target) for name, target in classes.items()}
    if any(s is None for s in sources.values()):
        return None
    config = {name: getattr(cfg, name) for name in _SECTIONS}
    config = {
        k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v for k, v in config.items()
    }
    config["eval"] = {"networks": cfg.eval.networks, "average_tau": cfg.eval.average_tau}
    facts = {
        "hermpdqn": _package_digest(),
        "sources": sources,
        "versions": [sys.version, platform.machine()]
        + [importlib.metadata.version(p) for p in ("torch", "tensordict", "torchrl")],
        "cpu": sorted(cpu_flags()),
        "threads": torch.get_num_threads(),
        "mkl_avx512": mkl_avx512_active(),
        "environment": {k: v for k, v in os.environ.items() if k.startswith(_ENV_PREFIXES)},
        "resolved": [matmul_precision, matmul_library],
        "config": config,
    }
    text = json.dumps(facts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


__all__ = ["update_graph_key"]
