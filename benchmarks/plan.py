"""The plan's vocabulary, shared by reproduce.py (which runs it) and aggregate.py (which tables
it): the paper's seeds and budgets, the tasks of the env presets, and every plan row's label as
(conf/algo preset, conf/experiment)."""

from __future__ import annotations

import signal

PAPER_SEEDS = (0, 1, 20, 40, 60, 80, 100)
"""The paper's seven seeds (§5)."""
PAPER_EPISODES = {"direct": 2000, "relay": 30000}
"""The paper's training budgets per task (conf/env/direct.yaml, conf/env/relay.yaml)."""
ENV_TASK = {
    "direct": "direct",
    "relay": "relay",
    "direct_original": "direct",
    "relay_original": "relay",
}
"""conf/env preset -> task it belongs to."""
VARIANTS: tuple[tuple[str, str], ...] = (
    *((a, "paper") for a in ("hermpdqn", "herpdqn", "mpdqn", "pdqn")),
    ("hermpdqn", "nogsm"),
    ("herpdqn", "gsm"),
    ("hermpdqn", "eq14"),
    ("hermpdqn", "reach"),
    ("hermpdqn", "lrdecay"),
    ("hermpdqn", "avg"),
    *((a, "lrq1e-3") for a in ("hermpdqn", "herpdqn", "mpdqn", "pdqn")),
    ("hermpdqn", "lrq3e-4"),
    ("hermpdqn", "compiled"),
    ("hermpdqn", "bf16"),
    ("hermpdqn", "spc4"),
    ("hermpdqn", "bf16-spc4"),
    ("hermpdqn", "spc4-lrq1e-3"),
    ("hermpdqn", "spc4-lrq1e-3-avg"),
    ("hermpdqn", "spc4-lrq1e-3-lrdecay"),
    ("hermpdqn", "bf16-spc4-lrdecay"),
    ("hermpdqn", "bf16-spc4-u2"),
    ("hermpdqn", "bf16-spc4-u2-lrdecay"),
    ("hermpdqn", "bf16-spc4-lrdecay-avg"),
    ("hermpdqn", "bf16-spc4-lrdecay-f001"),
    ("hermpdqn", "default"),
)
"""(conf/algo preset, conf/experiment) of every plan row. What each experiment changes, and what
it is compared against, is in its file under conf/experiment/."""
ALGO_VARIANTS: dict[str, tuple[str, str]] = {
    (algo if experiment == "paper" else f"{algo}-{experiment}"): (algo, experiment)
    for algo, experiment in VARIANTS
}
"""Label of a plan row (run folder names: ``<label>-<env>-seed<seed>``) -> (algo, experiment):
the algorithm's name alone for the paper's protocol, ``<algo>-<experiment>`` otherwise."""
INTERRUPTED_EXITS = {
    128 + int(signal.SIGINT),
    128 + int(signal.SIGTERM),
    -int(signal.SIGINT),
    -int(signal.SIGTERM),
}
"""Exit codes of a stopped run: hermpdqn.train's 128 + signal, or a child killed before its handler."""
PAPER_ALGOS = ("hermpdqn", "herpdqn", "mpdqn", "pdqn")
