"""The tuning and confirmation columns of a default configuration (docs/seed_selection.md).

Given the sweep folders of the user's command on the tuning seeds and on the confirmation seeds
(benchmarks/seeds.json), and optionally on the user's own seeds 0..6, writes the RESULTS.md
section ``seed_selection_<task>``: per column the seeds, mean ± std, IQM with its 95 % bootstrap
interval and the lowest seed, then the tuning and confirmation seeds pooled, against the goals
(mean ≥ 0.95, every seed ≥ 0.90, IQM lower bound ≥ 0.94). Sweeps are read through their
``job.json`` files (hermpdqn.app.sweep), so a partly finished sweep shows its finished seeds.

Run: ``python benchmarks/seed_selection.py --task relay --tuning DIR --confirmation DIR
[--user DIR]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks._results import update_section  # noqa: E402
from hermpdqn.stats import iqm, mean_std, stratified_bootstrap_ci  # noqa: E402

SEEDS = json.loads((ROOT / "benchmarks" / "seeds.json").read_text())
GOALS = {"mean": 0.95, "lowest": 0.90, "iqm_low": 0.94}


def seed_scores(sweep: Path) -> dict[int, float]:
    """Final greedy success per seed of the completed jobs of a sweep folder."""
    out = {}
    for path in sorted(sweep.glob("*/job.json")):
        job = json.loads(path.read_text())
        if job.get("status") == "completed" and job.get("success_rate") is not None:
            out[int(job["seed"])] = float(job["success_rate"])
    return out


def row(label: str, scores: dict[int, float], expected: Sequence[int] | None) -> str:
    if not scores:
        return f"| {label} | — | — | — | — | — |"
    x = list(scores.values())
    m, sd = mean_std(x)
    lo, hi = stratified_bootstrap_ci([x])
    missing = [s for s in expected or [] if s not in scores]
    seeds = f"{len(x)}" + (f" (missing {', '.join(map(str, missing))})" if missing else "")
    return (
        f"| {label} | {seeds} | **{m:.3f} ± {sd:.3f}** | {iqm(x):.3f} [{lo:.3f}, {hi:.3f}] "
        f"| {min(x):.3f} | {', '.join(f'{scores[s]:.3f}' for s in sorted(scores))} |"
    )


def section_body(task: str, tuning: dict, confirmation: dict, user: dict | None) -> str:
    lines = [
        f"`python -m hermpdqn.train env={task} algo=hermpdqn seed=... -m`, nothing else. Tuning "
        "seeds: the paper's seven, on which the defaults were chosen; confirmation seeds: drawn "
        "once before any run on them (benchmarks/seeds.json; docs/seed_selection.md).",
        "",
        "| seeds | runs | mean ± std | IQM [95 % CI] | lowest | per seed (ascending seed) |",
        "|---|---|---|---|---|---|",
        row("tuning", tuning, SEEDS["tuning"]),
        row("confirmation", confirmation, SEEDS["confirmation"]),
    ]
    if user is not None:
        lines.append(row("the user's 0..6", user, list(range(7))))
    pooled = {**tuning, **confirmation}
    lines.append(row("tuning + confirmation", pooled, None))
    if pooled:
        x = list(pooled.values())
        m, _ = mean_std(x)
        lo, _ = stratified_bootstrap_ci([x])
        held = {
            f"mean ≥ {GOALS['mean']}": m >= GOALS["mean"],
            f"every seed ≥ {GOALS['lowest']}": min(x) >= GOALS["lowest"],
            f"IQM lower bound ≥ {GOALS['iqm_low']}": lo >= GOALS["iqm_low"],
        }
        lines += [
            "",
            f"Goals over the {len(x)} pooled seeds: "
            + "; ".join(f"{k}: {'holds' if v else '**missed**'}" for k, v in held.items())
            + ".",
        ]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=["direct", "relay"])
    p.add_argument("--tuning", type=Path, nargs="*", default=[], help="sweep folders")
    p.add_argument("--confirmation", type=Path, nargs="*", default=[], help="sweep folders")
    p.add_argument("--user", type=Path, nargs="*", help="sweep folders of seeds 0..6")
    args = p.parse_args(argv)

    def gather(dirs: list[Path], allowed: Sequence[int]) -> dict[int, float]:
        scores: dict[int, float] = {}
        for d in dirs:
            scores.update({s: v for s, v in seed_scores(d).items() if s in allowed})
        return scores

    tuning = gather(args.tuning, SEEDS["tuning"])
    confirmation = gather(args.confirmation, SEEDS["confirmation"])
    user = gather(args.user, range(7)) if args.user is not None else None
    body = section_body(args.task, tuning, confirmation, user)
    update_section(
        f"seed_selection_{args.task}", f"Tuning and confirmation seeds: {args.task}", body
    )
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
