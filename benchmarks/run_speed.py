"""Wall-clock of whole training runs, two side by side (the protocol of the authors' timings).

Issue 6's speed goals are for full runs on this machine with two seeds side by side: the
authors' code takes about 376 s for a 2000-episode HER-MPDQN direct run and 31-33 min for a
30 000-episode relay run. This script starts ``--jobs`` runs of ``python -m hermpdqn.train`` at
a time (one torch thread each, no W&B, no progress bar) in a scratch directory, once per
variant (``compiled``: ``optim.compile_update=true``; ``eager``: ``optim.compile_update=false``;
``auto``: the default ``null``, which compiles for the relay budget only), and reports per run the process
wall-clock, the training loop's wall-clock split into gradient steps (sampling + update) and
the rest (collection, inference, relabelling writes, logging), and the final success rate.

Run: ``python benchmarks/run_speed.py [--env direct] [--seeds 0 1] [--variants compiled eager]
[--episodes N]``; writes its RESULTS.md section (``run_speed``). A full direct pair takes about
3-5 minutes per variant on the 2 idle cores.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import reproduce as rep  # noqa: E402
from benchmarks._results import check_section_tag, update_section  # noqa: E402

VARIANTS = {
    "compiled": ("optim.compile_update=true",),
    "eager": ("optim.compile_update=false",),
    "auto": ("optim.compile_update=null",),
    "compiled-bf16": ("optim.compile_update=true", "optim.matmul_precision=bfloat16"),
    "compiled-spc4": ("optim.compile_update=true", "optim.steps_per_call=4"),
    "compiled-bf16-spc4": (
        "optim.compile_update=true",
        "optim.matmul_precision=bfloat16",
        "optim.steps_per_call=4",
    ),
}
"""Variant name -> extra overrides. ``auto`` is the app's default (compiled for >= 100 000
planned gradient steps: the relay budget, not the direct one); ``-bf16``: the update's large
products in bfloat16; ``-spc4``: four gradient steps per call of the compiled graph."""
STANDARD_VARIANTS = {("compiled", "eager"), ("compiled",), ("eager",), ("auto",)}
"""Variant sets whose measurements share the setting's section (the earlier ones)."""


def run_batch(
    env: str, algo: str, seeds: list[int], variant: str, args: argparse.Namespace, scratch: Path
) -> list[dict[str, float]]:
    """Run one variant's seeds with reproduce.py's scheduler (``args.jobs`` at a time, one thread
    each, Ctrl-C checkpoints them); return their measurements."""
    specs = [
        rep.RunSpec(
            label=algo,
            env=env,
            seed=seed,
            episodes=args.episodes,
            num_envs=args.num_envs,
            extra=(*VARIANTS[variant], f"eval_episodes={args.eval_episodes}"),
        )
        for seed in seeds
    ]
    runs_dir = scratch / variant
    exits = rep.run_plan(specs, runs_dir, args.jobs)
    failed = {name: code for name, code in exits.items() if code != 0}
    if failed:
        raise RuntimeError(f"{variant} runs failed {failed}; logs under {runs_dir}")
    out: list[dict[str, float]] = []
    for spec in specs:
        run_dir = runs_dir / spec.name
        info = json.loads((run_dir / "run.json").read_text())
        result = json.loads((run_dir / "eval.json").read_text())
        record = json.loads((run_dir / "reproduce.json").read_text())
        out.append(
            {
                "seed": spec.seed,
                "process_s": record["last_process_wall_s"],
                "train_s": info["wall_train_s"],
                "update_s": info["wall_update_s"],
                "compile_s": info.get("wall_compile_s"),
                "updates": info["updates"],
                "env_steps": info["env_steps"],
                "success_rate": result["success_rate"],
            }
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="direct", help="conf/env preset (default: direct)")
    parser.add_argument("--algo", default="hermpdqn", choices=list(rep.ALGO_VARIANTS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side (default 2)")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=None, help="default: the paper's budget")
    parser.add_argument("--eval-episodes", type=int, default=1000)
    parser.add_argument(
        "--variants", nargs="+", choices=list(VARIANTS), default=["compiled", "eager"]
    )
    parser.add_argument(
        "--section-tag",
        default=None,
        help="a tag of this measurement's own RESULTS.md section (e.g. the CPU's name, so that "
        "a timing on another machine does not overwrite the one there)",
    )
    args = parser.parse_args()

    rows = []
    with tempfile.TemporaryDirectory(prefix="hermpdqn-run-speed-") as tmp:
        for variant in args.variants:
            for r in run_batch(args.env, args.algo, args.seeds, variant, args, Path(tmp)):
                rows.append((variant, r))
                print(
                    variant, {k: v if v is None else round(v, 3) for k, v in r.items()}, flush=True
                )

    lines = [
        f"`{args.algo}` on `{args.env}`, {args.episodes or 'the paper budget of'} episodes, "
        f"`num_envs={args.num_envs}`, {args.jobs} runs side by side on the 2 cores, one torch "
        "thread each. process = the whole `python -m hermpdqn.train` (start-up, training, final "
        f"{args.eval_episodes}-episode evaluation, plots); training loop = collection + gradient "
        "steps; gradient steps = replay sampling + relabelling + update (+ the one-off compile "
        "in `compiled`).",
        "",
        "| variant | seed | process (s) | training loop (s) | gradient steps (s) | of which "
        "compile (s) | ms / gradient step | rest of the loop (s) | updates | env steps | final "
        "success rate |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for variant, r in rows:
        lines.append(
            f"| {variant} | {r['seed']} | {r['process_s']:.0f} | {r['train_s']:.0f} | "
            f"{r['update_s']:.0f} | "
            + ("—" if r["compile_s"] is None else f"{r['compile_s']:.1f}")
            + f" | {r['update_s'] / max(r['updates'], 1) * 1e3:.2f} | "
            f"{r['train_s'] - r['update_s']:.0f} | {r['updates']:.0f} | {r['env_steps']:.0f} | "
            f"{r['success_rate']:.3f} |"
        )
    lines.append("")
    for variant in args.variants:
        walls = [r["process_s"] for v, r in rows if v == variant]
        success = [r["success_rate"] for v, r in rows if v == variant]
        if walls:
            spread = f" ± {statistics.stdev(success):.3f}" if len(success) > 1 else ""
            lines.append(
                f"- {variant}: median process wall-clock {statistics.median(walls):.0f} s over "
                f"{len(walls)} run(s); final success rate {statistics.fmean(success):.3f}{spread} "
                "(mean ± sample std over seeds)."
            )
    lines.append(
        "- For scale (issue 6): the authors' code, run unchanged here two seeds side by side, "
        "takes about 376 s per 2000-episode direct run and 31-33 min per 30 000-episode relay "
        "run; the goals are < 95 s and < 10 min."
    )
    name, title = section_name(args.env, args.num_envs, args.variants, args.algo, args.section_tag)
    update_section(name, title, "\n".join(lines))


def section_name(
    env: str,
    num_envs: int,
    variants: Sequence[str] = ("compiled", "eager"),
    algo: str = "hermpdqn",
    tag: str | None = None,
) -> tuple[str, str]:
    """RESULTS.md section (name, title) of a run_speed measurement: ``run_speed`` for the
    reference setting (direct, 8 envs), else one per env and collection width, so that a
    measurement of another setting does not overwrite it; variant sets beyond the standard ones
    (:data:`STANDARD_VARIANTS`), plan labels other than ``hermpdqn`` (``--algo``) and a
    ``tag`` (``--section-tag``, e.g. another machine's) get their own section too.

    Raises:
        ValueError: on a tag that is not letters, digits, ``-``, ``_`` and ``.``.
    """
    check_section_tag(tag)
    own_variants = tuple(variants) not in STANDARD_VARIANTS
    shown = [*([algo] if algo != "hermpdqn" else []), *(variants if own_variants else [])]
    shown += [tag] if tag else []
    suffix = "".join(f"_{part}" for part in shown)
    if (env, num_envs) == ("direct", 8) and not suffix:
        return "run_speed", "Whole training runs: wall-clock"
    extra = f", {' / '.join(shown)}" if shown else ""
    return (
        f"run_speed_{env}_ne{num_envs}{suffix}",
        f"Whole training runs: wall-clock ({env}, {num_envs} envs{extra})",
    )


if __name__ == "__main__":
    main()
