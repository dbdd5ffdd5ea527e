"""Build every reproduction table of benchmarks/RESULTS.md from run records and experiment metadata.

Generic: nothing here names a variant. A run is identified by its experiment, algorithm, env
preset, seed and draw tag; what an experiment is (its label) and what it is measured against
(``compare_to``) come from its ``conf/experiment/<name>.yaml``. The statistics are those of the
sweep summary (:func:`hermpdqn.stats.score_summary`).

Reads the finished runs under ``--runs-dir`` (reproduce.py's ``<draw>/<run>/``) and the committed
records ``results/*.json``; writes ``results/<run>.json`` for every run folder (identity,
eval.json, counters, wall-clock, curves thinned to 500 points), the ``reproduction`` section of
RESULTS.md (what benchmarks/README.md lists) and the paper's Figs. 5-6 under ``figures/``.
Draws of one configuration are tabled apart; ``--pool-draws`` pools them.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # `python benchmarks/aggregate.py` finds the benchmarks package

from benchmarks import _results  # noqa: E402
from benchmarks._results import DEFAULT_RUNS, PAPER_SEEDS, experiment_metadata  # noqa: E402
from hermpdqn.app.run_dir import write_text_atomic  # noqa: E402
from hermpdqn.stats import bootstrap_difference_ci, paired_difference_ci, score_summary  # noqa: E402

SECTION = "reproduction"
PAPER_ALGOS = ("hermpdqn", "herpdqn", "mpdqn", "pdqn")
"""The paper's algorithms, in the order of its Tables 1-2 (and of its claimed ranking)."""
DISPLAY = {"hermpdqn": "HER-MPDQN", "herpdqn": "HER-PDQN", "mpdqn": "MP-DQN", "pdqn": "P-DQN"}
PAPER = {
    ("direct", "hermpdqn"): (0.810, 0.030, -40.095, 4.861),
    ("direct", "herpdqn"): (0.725, 0.082, -43.141, 11.917),
    ("direct", "mpdqn"): (0.412, 0.165, -70.504, 15.897),
    ("direct", "pdqn"): (0.305, 0.102, -84.504, 13.125),
    ("relay", "hermpdqn"): (0.885, 0.059, -57.758, 6.294),
    ("relay", "herpdqn"): (0.0, 0.0, None, None),
    ("relay", "mpdqn"): (0.0, 0.0, None, None),
    ("relay", "pdqn"): (0.0, 0.0, None, None),
}
"""The paper's Tables 1-2 as printed: (success mean, std, reward mean, std) over 7 seeds. The
relay baselines' rewards are illegible in the paper ("-00.000 ± 0.000"): None."""
CURVE_KEYS = ("train/success_rate_10", "train/success_rate_100", "train/success_rate_total")
CURVE_POINTS = 500
LEGACY_DRAW = "first"
"""The draw of records written before runs carried a draw tag."""


@dataclass
class Record:
    """One finished run."""

    name: str
    experiment: str
    algo: str
    env: str
    seed: int
    draw: str
    budget: int
    num_envs: int | None
    eval: dict[str, Any]
    run: dict[str, Any] = field(default_factory=dict)
    commits: list[str] = field(default_factory=list)
    curves: dict[str, dict[str, list]] = field(default_factory=dict)

    @property
    def task(self) -> str:
        """The paper's task of the env preset (``direct_original`` -> ``direct``)."""
        return self.env.split("_")[0]

    @property
    def success(self) -> float:
        return float(self.eval["success_rate"])

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name, "experiment": self.experiment, "algo": self.algo,
            "env": self.env, "task": self.task, "seed": self.seed, "draw": self.draw,
            "budget_episodes": self.budget, "num_envs": self.num_envs, "eval": self.eval,
            "run": self.run, "code_commits": self.commits, "curves": self.curves,
        }  # fmt: skip


def _thin(points: dict[int, float], n: int = CURVE_POINTS) -> dict[str, list]:
    """Every ``ceil(len / n)``-th point of a curve, always with its last one."""
    eps = sorted(points)
    keep = eps[:: max(1, math.ceil(len(eps) / n))]
    if eps and keep[-1] != eps[-1]:
        keep.append(eps[-1])
    return {"episodes": keep, "values": [round(points[e], 6) for e in keep]}


def read_curves(metrics: Path) -> dict[str, dict[str, list]]:
    """The training curves of ``metrics.jsonl``; of an episode logged twice (a run resumed after
    a hard kill) the later record wins, and a line cut short by a kill is skipped."""
    points: dict[str, dict[int, float]] = {k: {} for k in CURVE_KEYS}
    for line in metrics.read_text().splitlines() if metrics.is_file() else ():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        for key in CURVE_KEYS:
            if rec.get(key) is not None and "episode" in rec:
                points[key][int(rec["episode"])] = float(rec[key])
    return {k: _thin(p) for k, p in points.items() if p}


def record_from_run_dir(run_dir: Path) -> Record | None:
    """A finished run folder of the training app (None: unfinished, or not a run)."""
    try:
        run = json.loads((run_dir / "run.json").read_text())
        ev = json.loads((run_dir / "eval.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    ev.pop("trajectories", None)
    draw = run.get("draw") or LEGACY_DRAW
    return Record(
        name=f"{run_dir.name}-{draw}", experiment=run.get("experiment", "default"),
        algo=run["algo"], env=run["env"], seed=int(run["seed"]), draw=draw,
        budget=int(run["episodes"]), num_envs=run.get("num_envs"), eval=ev,
        run={k: v for k, v in run.items() if k != "versions"},
        commits=[run["code_commit"]] if run.get("code_commit") else [],
        curves=read_curves(run_dir / "metrics.jsonl"),
    )  # fmt: skip


def record_from_json(rec: dict[str, Any]) -> Record:
    """A committed ``results/<run>.json`` (records from before run identities carried an
    experiment and a draw keep their plan ``label`` beside the two, and the draw ``first``)."""
    return Record(
        name=rec["name"], experiment=rec["experiment"], algo=rec["algo"], env=rec["env"],
        seed=int(rec["seed"]), draw=rec["draw"],
        budget=int(rec["budget_episodes"]), num_envs=rec.get("num_envs"), eval=rec["eval"],
        run=rec.get("run") or {}, commits=list(rec.get("code_commits", [])),
        curves=rec.get("curves") or {},
    )  # fmt: skip


def load_records(runs_dir: Path, results_dir: Path) -> tuple[list[Record], list[Record]]:
    """(every finished run, those read from run folders): a run folder wins over its record."""
    fresh = [
        r for d in sorted(runs_dir.glob("*/*")) if d.is_dir()
        for r in [record_from_run_dir(d)] if r is not None
    ]  # fmt: skip
    records = {r.name: r for r in fresh}
    for path in sorted(results_dir.glob("*.json")):
        if path.stem not in records:
            records[path.stem] = record_from_json(json.loads(path.read_text()))
    return sorted(records.values(), key=lambda r: r.name), fresh


# ------------------------------------------------------------------------------------ tables
GroupKey = tuple[str, str, str, int, "int | None", str]
"""(experiment, algo, env, budget, num_envs, draw): runs that differ only in the seed."""


def group_runs(records: Sequence[Record], pool_draws: bool = False) -> dict[GroupKey, list[Record]]:
    groups: dict[GroupKey, list[Record]] = {}
    for r in records:
        draw = "pooled" if pool_draws else r.draw
        key = (r.experiment, r.algo, r.env, r.budget, r.num_envs, draw)
        groups.setdefault(key, []).append(r)
    return {k: sorted(v, key=lambda r: r.seed) for k, v in groups.items()}


def _order(meta: dict[str, dict]) -> Any:
    names = ["paper", "default", *(n for n in meta if n not in ("paper", "default"))]

    def key(k: GroupKey) -> tuple:
        algo = PAPER_ALGOS.index(k[1]) if k[1] in PAPER_ALGOS else 9
        exp = names.index(k[0]) if k[0] in names else 99
        return (exp, k[0], algo, k[1], -k[3], k[4] or 0, k[5])

    return key


def _stats_cells(runs: Sequence[Record]) -> str:
    s = score_summary([r.success for r in runs])
    if s["n"] == 1:
        return f"{s['mean']:.3f} (1 seed) | — | {runs[0].eval['mean_reward']:.2f}"
    lo, hi = s["iqm_ci95"]  # type: ignore[misc]
    reward = statistics.fmean(r.eval["mean_reward"] for r in runs)
    return f"{s['mean']:.3f} ± {s['std']:.3f} | {s['iqm']:.3f} [{lo:.3f}, {hi:.3f}] | {reward:.2f}"


def _train_s(runs: Sequence[Record]) -> str:
    walls = [r.run["wall_train_s"] for r in runs if r.run.get("wall_train_s")]
    return f"{statistics.median(walls):.0f}" if walls else "—"


def env_tables(groups: dict[GroupKey, list[Record]], meta: dict[str, dict]) -> str:
    """Per env preset: every configuration, and the paper's published rows for its task."""
    head = (
        "| experiment | algorithm | draw | UAVs | episodes | seeds | success rate | "
        "success IQM [95 % CI] | mean reward | train (s, median) |\n" + "|---" * 10 + "|"
    )
    out = []
    for env in sorted({k[2] for k in groups}, key=lambda e: (e.split("_")[0], e)):
        rows = []
        for k in sorted((k for k in groups if k[2] == env), key=_order(meta)):
            runs = groups[k]
            label = meta.get(k[0], {}).get("label", k[0])
            seeds = f"{len(runs)}: " + ",".join(str(r.seed) for r in runs)
            rows.append(
                f"| `{k[0]}` ({label}) | {DISPLAY.get(k[1], k[1])} | {k[5]} | {k[4] or '—'} | "
                f"{k[3]} | {seeds} | {_stats_cells(runs)} | {_train_s(runs)} |"
            )
        for algo in PAPER_ALGOS if env in ("direct", "relay") else ():
            sm, ss, rm, rs = PAPER[(env, algo)]
            reward = "illegible" if rm is None else f"{rm:.2f} ± {rs:.2f}"
            rows.append(
                f"| the paper (its Table {1 if env == 'direct' else 2}) | {DISPLAY[algo]} | — | — "
                f"| {2000 if env == 'direct' else 30000} | 7 | {sm:.3f} ± {ss:.3f} | — "
                f"| {reward} | — |"
            )
        out.append(f"### Env preset `{env}`\n\n{head}\n" + "\n".join(rows))
    return "\n\n".join(out)


def _verdict(lo: float, hi: float) -> str:
    return "better" if lo > 0 else "worse" if hi < 0 else "not resolved"


def comparisons(groups: dict[GroupKey, list[Record]], meta: dict[str, dict]) -> str:
    """Every configuration against its experiment's ``compare_to``: the same algorithm, env
    preset, budget and draw (else any draw), the same UAVs where those ran (else the most
    shared seeds); paired by seed where at least two seeds are shared."""
    rows = []
    for k in sorted(groups, key=_order(meta)):
        ref_name = meta.get(k[0], {}).get("compare_to")
        cands = [c for c in groups if c[0] == ref_name and c[1:4] == k[1:4]]
        if not cands:
            continue
        seeds = {r.seed for r in groups[k]}

        ref = max(cands, key=lambda c, k=k, seeds=seeds: (
            c[5] == k[5], c[4] == k[4], len(seeds & {r.seed for r in groups[c]})))  # fmt: skip
        a = {r.seed: r.success for r in groups[k]}
        b = {r.seed: r.success for r in groups[ref]}
        shared = sorted(set(a) & set(b))
        if len(shared) >= 2:
            xa, xb = [a[s] for s in shared], [b[s] for s in shared]
            lo, hi = paired_difference_ci(xa, xb)
            how = f"paired, {len(shared)} seeds"
        else:
            xa, xb = list(a.values()), list(b.values())
            lo, hi = bootstrap_difference_ci(xa, xb)
            how = f"unpaired, {len(xa)} vs {len(xb)} seeds"
        diff = statistics.fmean(xa) - statistics.fmean(xb)
        rows.append(
            f"| {k[2]} | {DISPLAY.get(k[1], k[1])} | `{k[0]}` ({k[4] or '—'} UAVs, {k[5]}) | "
            f"`{ref[0]}` ({ref[4] or '—'} UAVs, {ref[5]}) | {statistics.fmean(xa):.3f} | "
            f"{statistics.fmean(xb):.3f} | {diff:+.3f} [{lo:+.3f}, {hi:+.3f}] | {how} | "
            f"{_verdict(lo, hi)} |"
        )
    head = (
        "| env | algorithm | experiment | against (`compare_to`) | success | against: success | "
        "difference [95 % CI] | seeds | verdict |\n" + "|---" * 9 + "|"
    )
    return head + "\n" + "\n".join(rows)


def ordering(groups: dict[GroupKey, list[Record]]) -> str:
    """The paper's ranking (each algorithm of its Tables above the next), ours and the paper's,
    for every configuration that ran all four algorithms on the direct or relay preset."""
    rows = []
    for k in sorted({(k[0], k[2], k[3], k[4], k[5]) for k in groups if k[1] == "hermpdqn"}):
        exp, env, budget, num_envs, draw = k
        runs = {a: groups.get((exp, a, env, budget, num_envs, draw)) for a in PAPER_ALGOS}
        if env not in ("direct", "relay") or not all(runs.values()):
            continue
        for hi_algo, lo_algo in itertools.pairwise(PAPER_ALGOS):
            xa = [r.success for r in runs[hi_algo]]  # type: ignore[union-attr]
            xb = [r.success for r in runs[lo_algo]]  # type: ignore[union-attr]
            lo, hi = bootstrap_difference_ci(xa, xb)
            paper = PAPER[(env, hi_algo)][0] - PAPER[(env, lo_algo)][0]
            verdict = "holds" if lo > 0 else "reversed" if hi < 0 else "not resolved"
            rows.append(
                f"| {env} | `{exp}` ({num_envs or '—'} UAVs, {draw}) | {DISPLAY[hi_algo]} − "
                f"{DISPLAY[lo_algo]} | {statistics.fmean(xa) - statistics.fmean(xb):+.3f} "
                f"[{lo:+.3f}, {hi:+.3f}] | {paper:+.3f} | {verdict} |"
            )
    head = "| env | experiment | difference | ours [95 % CI] | the paper's | verdict |"
    return head + "\n" + "|---" * 6 + "|\n" + "\n".join(rows)


def networks(groups: dict[GroupKey, list[Record]]) -> str:
    """The scored networks (``eval.networks``) against the others of the same runs: every
    configuration whose runs evaluated both (eval.json ``by_networks``), paired by seed."""
    rows = []
    for k, runs in sorted(groups.items(), key=lambda kv: str(kv[0])):
        both = [r.eval.get("by_networks", {}) for r in runs]
        names = set.intersection(*(set(b) for b in both))
        if len(runs) < 2 or len(names) < 2:
            continue
        scored = runs[0].eval.get("networks", "target")
        for other in sorted(names - {scored}):
            xa = [b[scored]["success_rate"] for b in both]
            xb = [b[other]["success_rate"] for b in both]
            lo, hi = paired_difference_ci(xa, xb)
            rows.append(
                f"| {k[2]} | {DISPLAY.get(k[1], k[1])} | `{k[0]}` ({k[4] or '—'} UAVs, {k[5]}) | "
                f"{scored} − {other} | {statistics.fmean(xa) - statistics.fmean(xb):+.3f} "
                f"[{lo:+.3f}, {hi:+.3f}] | {len(runs)} | {_verdict(lo, hi)} |"
            )
    head = "| env | algorithm | experiment | networks | difference [95 % CI] | seeds | verdict |"
    return head + "\n" + "|---" * 7 + "|\n" + "\n".join(rows)


def wall_clock(records: Sequence[Record]) -> str:
    rows = []
    for r in records:
        updates, upd_s = r.run.get("updates"), r.run.get("wall_update_s")
        ms = f"{1000 * upd_s / updates:.2f}" if updates and upd_s else "—"
        train = r.run.get("wall_train_s")
        rows.append(
            f"| {r.name} | {r.success:.3f} | {train:.1f} | {updates} | {ms} | "
            f"`{' '.join(sorted(set(r.commits))) or 'unrecorded'}` |"
            if train
            else f"| {r.name} | {r.success:.3f} | — | — | — | `unrecorded` |"
        )
    head = "| run | success | train (s) | updates | ms / update | code |"
    return head + "\n" + "|---" * 6 + "|\n" + "\n".join(rows)


# ----------------------------------------------------------------------------------- figures
def plot_curves(groups: dict[GroupKey, list[Record]], figures_dir: Path) -> list[Path]:
    """The paper's Figs. 5 (direct) and 6 (relay), both panels, for the paper's protocol and every
    experiment on the tasks beyond it: per env preset, UAVs, draw (and experiment), one line per
    algorithm."""
    from hermpdqn.plotting import plot_seed_bands

    figs: dict[tuple, dict[str, list[Record]]] = {}
    for (exp, algo, env, budget, num_envs, draw), runs in groups.items():
        if exp in ("paper", "original") or env not in ("direct", "relay"):  # beyond the paper: all
            figs.setdefault((env, budget, num_envs, draw, exp), {})[algo] = runs
    out = []
    for (env, budget, num_envs, draw, exp), by_algo in sorted(figs.items(), key=str):
        window, number = (10, 5) if env.startswith("direct") else (100, 6)
        tags = (f"-ne{num_envs}" if num_envs else "", "" if draw == LEGACY_DRAW else f"-{draw}")
        named = "" if exp in ("paper", "original", "default") else f"-{exp}"
        path = figures_dir / f"fig{number}_{env}{''.join(tags)}{named}.png"
        if path.is_file() and any(not r.curves for rs in by_algo.values() for r in rs):
            # Records from before results/*.json stored curves: redrawing would drop those
            # seeds from a figure drawn when their run folders were at hand.
            out.append(path)
            continue
        panels = []
        last, total = f"success rate, last {window} episodes", "success rate, all episodes so far"
        for key, ylabel in ((f"train/success_rate_{window}", last), (CURVE_KEYS[2], total)):
            lines = {}
            for a in sorted(by_algo, key=lambda a: (a not in PAPER_ALGOS, a)):
                curves = [r.curves[key] for r in by_algo[a] if key in r.curves]
                lines[DISPLAY.get(a, a)] = [
                    (np.asarray(c["episodes"], float), np.asarray(c["values"], float))
                    for c in curves
                ]
            panels.append((ylabel, {k: v for k, v in lines.items() if v}))
        if not any(lines for _, lines in panels):
            continue
        figures_dir.mkdir(parents=True, exist_ok=True)
        like = "as " if env.endswith(("_obstacles", "_multi")) else ""  # a task beyond the paper
        title = f"{env}{named.replace('-', ', ', 1)}: training success ({like}paper Fig. {number})"
        title += ", mean ± std over seeds"
        out.append(plot_seed_bands(path, panels, episodes=budget, title=title))
    return out


# -------------------------------------------------------------------------------------- main
def results_markdown(
    records: Sequence[Record], groups: dict[GroupKey, list[Record]], meta: dict[str, dict],
    figures: Sequence[Path], out_dir: Path,
) -> str:  # fmt: skip
    figs = "\n".join(f"- [{p.name}]({p.relative_to(out_dir)})" for p in figures) or "(none)"
    return f"""{len(records)} finished runs in {len(groups)} configurations (experiment, \
algorithm, env preset, budget, UAVs side by side, draw). Success rate: the final greedy \
evaluation (1000 episodes on fixed evaluation seeds), mean ± sample std over seeds; IQM with \
the 95 % percentile interval of the bootstrap over seeds ({", ".join(map(str, PAPER_SEEDS))} \
are the paper's seeds). What each experiment changes is its file conf/experiment/<name>.yaml; \
rerun any row with `python -m hermpdqn.train experiment=<name> algo=<algo> env=<env> \
seed=0,1,20,40,60,80,100 -m` or `python benchmarks/reproduce.py --experiments <name>`.

{env_tables(groups, meta)}

### Each experiment against the one it is compared to

Better / worse: the 95 % interval of the difference of mean success rates (bootstrap over \
seeds) lies above / below 0.

{comparisons(groups, meta)}

### The paper's ordering of the algorithms

{ordering(groups)}

### The scored networks against the others of the same runs

Success of the networks a run is scored with (`eval.networks`) minus that of the others its \
final evaluation also scored, paired by seed.

{networks(groups)}

### Figures

{figs}

### Wall-clock of every run

{wall_clock(records)}
"""


def aggregate(runs_dir: Path, out_dir: Path, *, pool_draws: bool = False) -> dict[str, Any]:
    """Do everything of this module's docstring; return what was read and written."""
    results_dir = out_dir / "results"
    records, fresh = load_records(runs_dir, results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    for r in fresh:
        text = json.dumps(r.to_json(), indent=1) + "\n"
        write_text_atomic(results_dir / f"{r.name}.json", text)
    meta = experiment_metadata()
    groups = group_runs(records, pool_draws)
    figures = plot_curves(groups, out_dir / "figures")
    body = results_markdown(records, groups, meta, figures, out_dir)
    title = "Reproduction: paper Tables 1-2 and Figures 5-6"
    _results.update_section(SECTION, title, body, out_dir / "RESULTS.md")
    return {"records": records, "fresh": fresh, "groups": groups, "figures": figures}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs-dir", type=Path, default=DEFAULT_RUNS)
    p.add_argument("--out-dir", type=Path, default=ROOT / "benchmarks")
    p.add_argument("--pool-draws", action="store_true", help="pool the draws of a configuration")
    args = p.parse_args(argv)
    out = aggregate(args.runs_dir, args.out_dir, pool_draws=args.pool_draws)
    print(
        f"{len(out['records'])} finished run(s) ({len(out['fresh'])} from run folders) in "
        f"{len(out['groups'])} configuration(s); {len(out['figures'])} figure(s); section "
        f"'{SECTION}' of {args.out_dir / 'RESULTS.md'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
