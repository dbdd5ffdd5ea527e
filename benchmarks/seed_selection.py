"""The tuning and confirmation columns of a default configuration (docs/seed_selection.md).

From the sweeps of the user's command (their ``job.json`` files) on the tuning seeds, on one draw
of confirmation seeds (benchmarks/seeds.json, ``--draw``) and optionally on seeds 0..6, writes the
RESULTS.md section ``seed_selection_<task>[_<draw>][_<tag>]``: per column the seeds, mean ± std,
IQM with its 95 % bootstrap interval and the lowest seed, then tuning and confirmation pooled,
against the goals (mean ≥ 0.95, every seed ≥ 0.90, IQM lower bound ≥ 0.94).
Run: ``python benchmarks/seed_selection.py --task relay --tuning DIR --confirmation DIR``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks._results import section_tag, update_section  # noqa: E402
from hermpdqn.stats import score_summary  # noqa: E402

SEEDS = json.loads((ROOT / "benchmarks" / "seeds.json").read_text())
GOALS = {"mean": 0.95, "lowest": 0.90, "iqm_low": 0.94}


def seed_scores(*sweeps: Path, allowed: Sequence[int] | None = None) -> dict[int, float]:
    """Final greedy success per seed of the completed jobs of sweep folders (``allowed`` only)."""
    out = {}
    for path in sorted(p for sweep in sweeps for p in sweep.glob("*/job.json")):
        job = json.loads(path.read_text())
        ok = job.get("status") == "completed" and job.get("success_rate") is not None
        if ok and (allowed is None or int(job["seed"]) in allowed):
            out[int(job["seed"])] = float(job["success_rate"])
    return out


def row(label: str, scores: dict[int, float], expected: Sequence[int] | None) -> str:
    if not scores:
        return f"| {label} | — | — | — | — | — |"
    s = score_summary(list(scores.values()))
    lo, hi = s["iqm_ci95"]  # type: ignore[misc]
    missing = [str(x) for x in expected or [] if x not in scores]
    seeds = f"{s['n']}" + (f" (missing {', '.join(missing)})" if missing else "")
    return (
        f"| {label} | {seeds} | **{s['mean']:.3f} ± {s['std']:.3f}** | {s['iqm']:.3f} [{lo:.3f}, "
        f"{hi:.3f}] | {min(scores.values()):.3f} | "
        + ", ".join(f"{scores[x]:.3f}" for x in sorted(scores))
        + " |"
    )


def section_body(
    task: str, tuning: dict, confirmation: dict, user: dict | None, draw: str = "confirmation"
) -> str:
    lines = [
        f"`python -m hermpdqn.train env={task} algo=hermpdqn seed=... -m`, nothing else. Tuning "
        "seeds: the paper's seven, on which the defaults were chosen; confirmation seeds: "
        f"`{draw}` of benchmarks/seeds.json, drawn once before any run on them "
        "(docs/seed_selection.md).",
        "",
        "| seeds | runs | mean ± std | IQM [95 % CI] | lowest | per seed (ascending seed) |",
        "|---|---|---|---|---|---|",
        row("tuning", tuning, SEEDS["tuning"]),
        row("confirmation", confirmation, SEEDS[draw]),
    ]
    if user is not None:
        lines.append(row("the user's 0..6", user, list(range(7))))
    pooled = {**tuning, **confirmation}
    lines.append(row("tuning + confirmation", pooled, None))
    if pooled:
        s = score_summary(list(pooled.values()))
        held = {
            f"mean ≥ {GOALS['mean']}": s["mean"] >= GOALS["mean"],
            f"every seed ≥ {GOALS['lowest']}": min(pooled.values()) >= GOALS["lowest"],
            f"IQM lower bound ≥ {GOALS['iqm_low']}": s["iqm_ci95"][0] >= GOALS["iqm_low"],  # type: ignore[index]
        }
        verdicts = "; ".join(f"{k}: {'holds' if v else '**missed**'}" for k, v in held.items())
        lines += ["", f"Goals over the {len(pooled)} pooled seeds: {verdicts}."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=["direct", "relay"])
    p.add_argument("--tuning", type=Path, nargs="*", default=[], help="sweep folders")
    p.add_argument("--confirmation", type=Path, nargs="*", default=[], help="sweep folders")
    p.add_argument("--draw", default="confirmation", choices=[k for k in SEEDS if "_drawn" not in k
                   and k.startswith("confirmation")], help="which draw of confirmation seeds")  # fmt: skip
    p.add_argument("--user", type=Path, nargs="*", help="sweep folders of seeds 0..6")
    p.add_argument("--note", default="", help="a sentence on how the sweeps were run")
    p.add_argument("--section-tag", type=section_tag, help="the section name's suffix")
    args = p.parse_args(argv)
    tuning = seed_scores(*args.tuning, allowed=SEEDS["tuning"])
    confirmation = seed_scores(*args.confirmation, allowed=SEEDS[args.draw])
    user = seed_scores(*args.user, allowed=range(7)) if args.user is not None else None
    body = section_body(args.task, tuning, confirmation, user, args.draw)
    body = f"{args.note}\n\n{body}" if args.note else body
    tags = [t for t in (args.draw, args.section_tag) if t and t != "confirmation"]
    title = f"Tuning and confirmation seeds: {args.task}" + (f" ({', '.join(tags)})" * bool(tags))
    update_section("_".join(["seed_selection", args.task, *tags]), title, body)
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
