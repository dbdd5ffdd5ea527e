"""benchmarks/reproduce.py (the plan over Hydra multiruns) and benchmarks/aggregate.py (the
generic tables): plan from the experiment files, resumable commands, tables from hand-built
records, draws apart and pooled, and one real tiny plan end to end."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.cli import cli_env

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import aggregate as agg  # noqa: E402
from benchmarks import reproduce as rep  # noqa: E402
from benchmarks._results import experiment_metadata  # noqa: E402
from hermpdqn.stats import paired_difference_ci, score_summary  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _composed(cell: rep.Cell, seed: int = 0):
    """The training config one run of a cell trains (its overrides, composed as the app does)."""
    from hydra import compose, initialize_config_dir

    from hermpdqn.app.config import register_configs, validate

    register_configs()
    cmd = cell.command([seed], Path("r"), "d", None, None)
    overrides = [o for o in cmd[3:] if o != "-m" and not o.startswith("hydra")]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return validate(compose("config", overrides=overrides))


# ---------------------------------------------------------------------------------- the plan
def test_the_plan_is_the_experiment_files_own() -> None:
    meta = experiment_metadata()
    plan = rep.make_plan()
    assert [c.experiment for c in plan[:16]] == ["paper"] * 8 + ["default"] * 8
    assert {(c.experiment, f"{c.algo}@{c.env}") for c in plan} == {
        (name, cell) for name, m in meta.items() for cell in m["plan"]
    }
    assert len(plan) == len(set(plan))
    # Every experiment names a label and an existing experiment to compare to.
    for name, m in meta.items():
        assert m["label"] and (m["compare_to"] is None or m["compare_to"] in meta), name
    # The cells train what their experiment says.
    by = {(c.experiment, c.algo, c.env): c for c in plan}
    paper = _composed(by["paper", "hermpdqn", "direct"])
    assert paper.experiment.name == "paper" and paper.num_envs == 8
    assert paper.optim.lr_qvalue == 1e-2 and paper.draw == "d"
    assert _composed(by["lrq1e-3", "pdqn", "direct"]).optim.lr_qvalue == 1e-3
    assert _composed(by["nogsm", "hermpdqn", "relay"]).env.goal_switching is False
    assert _composed(by["original", "hermpdqn", "relay"]).env.preset == "relay_original"


def test_plan_filters_and_errors() -> None:
    cells = rep.make_plan(experiments=["paper"], envs=["relay"])
    assert [(c.algo, c.env) for c in cells] == [(a, "relay") for a in agg.PAPER_ALGOS]
    with pytest.raises(ValueError, match="unknown experiment nope; allowed: .*paper"):
        rep.make_plan(experiments=["nope"])
    with pytest.raises(ValueError, match="nothing to run"):
        rep.make_plan(experiments=["nogsm"], envs=["direct"])
    assert rep.main(["--experiments", "nope"]) == 2


def test_dry_run_runs_only_the_unfinished_seeds(tmp_path: Path, capsys) -> None:
    sweep = tmp_path / "d1"
    (sweep / "nogsm-hermpdqn-relay-seed0").mkdir(parents=True)
    (sweep / "nogsm-hermpdqn-relay-seed0" / "eval.json").write_text("{}")
    (sweep / "nogsm-hermpdqn-relay-seed1" / "checkpoints").mkdir(parents=True)
    (sweep / "nogsm-hermpdqn-relay-seed1" / "checkpoints" / "last.pt").write_bytes(b"x")
    argv = ["--experiments", "nogsm", "--seeds", "0", "1", "2", "--runs-dir", str(tmp_path)]
    assert rep.main([*argv, "--draw", "d1", "--jobs", "3", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "seed 0 done, seed 1 resume, seed 2 new" in out
    assert "experiment=nogsm algo=hermpdqn env=relay seed=1,2 draw=d1" in out
    assert f"hydra.sweep.dir={sweep}" in out and "hydra.launcher.n_jobs=3" in out
    assert "'hydra.sweep.subdir=nogsm-hermpdqn-relay-seed${seed}'" in out
    assert "3 runs planned in 1 multiruns, 1 to run" in out
    with pytest.raises(SystemExit):
        rep.main([*argv, "--draw", "a/b"])


# ------------------------------------------------------------------------------ the records
def _record(name: str, experiment: str, algo: str, env: str, seed: int, success: float, **kw):
    rec = {
        "name": name, "experiment": experiment, "algo": algo, "env": env, "seed": seed,
        "draw": kw.pop("draw", "d1"), "budget_episodes": 2000, "num_envs": kw.pop("num_envs", 8),
        "eval": {"success_rate": success, "mean_reward": -30.0 - seed, "episodes": 1000},
        "run": {"wall_train_s": 100.0 + seed, "wall_update_s": 50.0, "updates": 1000},
        "code_commits": ["abc1234"], "curves": {},
    }  # fmt: skip
    rec.update(kw)
    return rec


def _write(results: Path, *recs: dict) -> None:
    results.mkdir(parents=True, exist_ok=True)
    for r in recs:
        (results / f"{r['name']}.json").write_text(json.dumps(r))


def test_every_committed_record_names_its_experiment_draw_and_width() -> None:
    """The committed records carry their run's identity (those from before draw tags: ``first``),
    and each names an experiment that exists, so any row reruns by name."""
    meta = experiment_metadata()
    paths = sorted((ROOT / "benchmarks" / "results").glob("*.json"))
    assert len(paths) > 100
    for path in paths:
        rec = json.loads(path.read_text())
        r = agg.record_from_json(rec)
        assert r.experiment in meta and r.draw and r.algo in agg.PAPER_ALGOS, path.name
        assert r.num_envs is None or r.num_envs >= 1, path.name
    with pytest.raises(KeyError):  # a record without its identity is refused, not guessed
        agg.record_from_json({k: v for k, v in rec.items() if k != "experiment"})


def test_tables_compare_each_experiment_to_its_reference_paired_by_seed(tmp_path: Path) -> None:
    seeds = (0, 1, 20)
    base = [0.80, 0.85, 0.90]
    better = [0.90, 0.97, 0.95]
    recs = [
        _record(f"p{s}", "paper", "hermpdqn", "direct", s, v)
        for s, v in zip(seeds, base, strict=True)
    ]
    recs += [
        _record(f"l{s}", "lrq1e-3", "hermpdqn", "direct", s, v)
        for s, v in zip(seeds, better, strict=True)
    ]
    recs += [_record(f"h{s}", "paper", "herpdqn", "direct", s, 0.5) for s in seeds]
    _write(tmp_path / "results", *recs)
    records, fresh = agg.load_records(tmp_path / "none", tmp_path / "results")
    assert len(records) == 9 and not fresh
    groups = agg.group_runs(records)
    meta = experiment_metadata()
    tables = agg.env_tables(groups, meta)
    s = score_summary(base)
    lo, hi = s["iqm_ci95"]
    row = (
        f"| `paper` (paper's protocol) | HER-MPDQN | d1 | 8 | 2000 | 3: 0,1,20 | "
        f"{s['mean']:.3f} ± {s['std']:.3f} | {s['iqm']:.3f} [{lo:.3f}, {hi:.3f}] | -37.00 | 101 |"
    )
    assert row in tables
    assert "| the paper (its Table 1) | HER-MPDQN | — | — | 2000 | 7 | 0.810 ± 0.030 |" in tables
    # Paper rows first among ours: the paper's protocol leads the table.
    assert tables.index("`paper`") < tables.index("`lrq1e-3`")
    cmp = agg.comparisons(groups, meta)
    dlo, dhi = paired_difference_ci(better, base)
    diff = np.mean(better) - np.mean(base)
    assert (
        f"| direct | HER-MPDQN | `lrq1e-3` (8 UAVs, d1) | `paper` (8 UAVs, d1) | "
        f"{np.mean(better):.3f} | {np.mean(base):.3f} | {diff:+.3f} [{dlo:+.3f}, {dhi:+.3f}] | "
        "paired, 3 seeds | better |"
    ) in cmp
    assert "`paper` (8 UAVs, d1) |" not in cmp.split("`lrq1e-3`")[0]  # paper compares to none
    # Not all four algorithms: no ordering rows; with all four, one row per neighbouring pair.
    assert agg.ordering(groups).strip().count("\n") == 1
    recs += [
        _record(f"{a}{s}", "paper", a, "direct", s, 0.2) for a in ("mpdqn", "pdqn") for s in seeds
    ]
    ordering = agg.ordering(agg.group_runs([agg.record_from_json(r) for r in recs]))
    assert ordering.count("| direct | `paper` (8 UAVs, d1) |") == 3
    assert "HER-MPDQN − HER-PDQN | +0.350 [+0.300, +0.400] | +0.085 | holds |" in ordering
    assert "MP-DQN − P-DQN | +0.000 [+0.000, +0.000] | +0.107 | not resolved |" in ordering


def test_draws_are_tabled_apart_or_pooled(tmp_path: Path) -> None:
    recs = [_record(f"a{s}", "paper", "hermpdqn", "direct", s, 0.9, draw="a") for s in (0, 1)]
    recs += [_record(f"b{s}", "paper", "hermpdqn", "direct", s, 0.7, draw="b") for s in (0, 1)]
    _write(tmp_path / "results", *recs)
    records, _ = agg.load_records(tmp_path / "none", tmp_path / "results")
    apart = agg.group_runs(records)
    assert sorted(k[5] for k in apart) == ["a", "b"]
    pooled = agg.group_runs(records, pool_draws=True)
    ((key, runs),) = pooled.items()
    assert key[5] == "pooled" and len(runs) == 4
    assert "| 4: 0,0,1,1 | 0.800 ±" in agg.env_tables(pooled, experiment_metadata())


def test_training_figures_of_the_paper_protocol_and_of_the_tasks_beyond_the_paper(
    tmp_path: Path,
) -> None:
    """Figs. 5-6 are drawn for the paper's protocol, and for every experiment on the tasks beyond
    the paper (one named after it besides the defaults'); the defaults on the paper's own tasks
    get none."""
    curve = {"train/success_rate_10": {"episodes": [10, 20], "values": [0.1, 0.5]},
             "train/success_rate_total": {"episodes": [10, 20], "values": [0.1, 0.3]}}  # fmt: skip
    recs = [
        _record(f"{e}-{x}{s}", x, "hermpdqn", e, s, 0.8, curves=curve, num_envs=None)
        for e, x in (("direct", "paper"), ("direct", "default"), ("direct_obstacles", "default"),
                     ("direct_obstacles", "lrq1e-3"))
        for s in (0, 1)
    ]  # fmt: skip
    _write(tmp_path / "results", *recs)
    records, _ = agg.load_records(tmp_path / "none", tmp_path / "results")
    figures = agg.plot_curves(agg.group_runs(records), tmp_path / "figures")
    assert sorted(f.name for f in figures) == [
        "fig5_direct-d1.png", "fig5_direct_obstacles-d1-lrq1e-3.png", "fig5_direct_obstacles-d1.png"
    ]  # fmt: skip
    assert all(f.read_bytes()[:8] == PNG_MAGIC for f in figures)


def test_a_run_folder_becomes_a_record_with_thinned_deduplicated_curves(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "d2" / "paper-pdqn-relay-seed3"
    run.mkdir(parents=True)
    info = {"algo": "pdqn", "env": "relay", "seed": 3, "episodes": 3000, "experiment": "paper",
            "draw": "d2", "code_commit": "f00", "num_envs": 8, "wall_train_s": 9.0,
            "versions": {"torch": "x"}}  # fmt: skip
    (run / "run.json").write_text(json.dumps(info))
    (run / "eval.json").write_text(json.dumps({"success_rate": 0.25, "mean_reward": -9.0}))
    lines = [{"episode": e, "train/success_rate_100": e / 3000} for e in range(1, 3001)]
    lines.insert(5, {"episode": 1, "train/success_rate_100": 0.5})  # logged again after a resume
    text = "".join(json.dumps(x) + "\n" for x in lines) + '{"episode": 9999, "train/su'
    (run / "metrics.jsonl").write_text(text)
    (tmp_path / "unfinished" / "x").mkdir(parents=True)
    out = agg.aggregate(tmp_path / "runs", tmp_path / "out")
    (rec,) = out["fresh"]
    assert rec.name == "paper-pdqn-relay-seed3-d2" and rec.commits == ["f00"]
    curve = rec.curves["train/success_rate_100"]
    assert len(curve["episodes"]) <= agg.CURVE_POINTS + 1 and curve["episodes"][-1] == 3000
    assert curve["episodes"][0] == 1 and curve["values"][0] == 0.5  # the later record wins
    assert curve["episodes"][:3] == [1, 7, 13]  # every ceil(3000 / 500) = 6th point
    stored = json.loads((tmp_path / "out" / "results" / f"{rec.name}.json").read_text())
    assert agg.record_from_json(stored).to_json() == rec.to_json()
    assert "versions" not in stored["run"]
    (fig,) = out["figures"]
    assert fig.name == "fig6_relay-ne8-d2.png" and fig.read_bytes()[:8] == PNG_MAGIC
    md = (tmp_path / "out" / "RESULTS.md").read_text()
    assert "<!-- BEGIN reproduction -->" in md and "| paper-pdqn-relay-seed3-d2 | 0.250 |" in md


def test_real_tiny_plan_end_to_end(tmp_path: Path, monkeypatch) -> None:
    """reproduce.py -> a Hydra multirun of hermpdqn.train -> aggregate.py; then nothing to run."""
    for key, value in cli_env().items():
        monkeypatch.setenv(key, value)
    tiny = ["episodes=3", "num_envs=2", "eval_episodes=10", "eval.interval_episodes=0",
            "optim.updates_per_episode=2", "optim.learning_starts=32", "optim.batch_size=32",
            "replay.capacity=1000", "checkpoint.interval_episodes=0"]  # fmt: skip
    runs = tmp_path / "runs"
    argv = [
        "--experiments",
        "paper",
        "--algos",
        "hermpdqn",
        "--envs",
        "direct",
        "--seeds",
        "0",
        "1",
    ]
    argv += ["--draw", "t1", "--jobs", "2", "--runs-dir", str(runs), "--no-aggregate"]
    assert rep.main([*argv, "--extra", *tiny]) == 0
    for seed in (0, 1):
        run = runs / "t1" / f"paper-hermpdqn-direct-seed{seed}"
        assert json.loads((run / "run.json").read_text())["draw"] == "t1"
        assert json.loads((run / "job.json").read_text())["status"] == "completed"
    out = agg.aggregate(runs, tmp_path / "out")
    assert sorted(r.name for r in out["fresh"]) == [
        "paper-hermpdqn-direct-seed0-t1",
        "paper-hermpdqn-direct-seed1-t1",
    ]
    assert rep.main([*argv, "--dry-run"]) == 0  # finished: nothing left to run
    # benchmarks/relay_failures.py replays a run's final evaluation exactly (it raises
    # otherwise) and classifies each of its episodes once.
    from benchmarks import relay_failures

    run = runs / "t1" / "paper-hermpdqn-direct-seed0"
    ev = json.loads((run / "eval.json").read_text())
    res = relay_failures.classify_run(run)
    assert res["success"] == ev["success_rate"] and res["outcome"].shape == (10,)
    assert set(res["outcome"].tolist()) <= {0, 1, 2}
    assert relay_failures.table({run.name: res})[-1].startswith(
        f"| {run.name} | {ev['success_rate']:.3f} |"
    )


TINY_RUN = (
    "experiment=paper", "logger=none", "progress=false", "num_envs=2", "eval.interval_episodes=0",
    "optim.updates_per_episode=2", "optim.learning_starts=32", "optim.batch_size=32",
    "replay.capacity=2000",
)  # fmt: skip
"""A training run of a few episodes, for the failure analyses to replay."""


def test_failures_with_no_fly_zones_are_broken_down(tmp_path: Path) -> None:
    """On a task with zones every episode is classified once (collisions apart from arena
    exits, as eval.json counts them), with whether a zone lay across its straight path."""
    from benchmarks import relay_failures
    from tests.cli import train_in_process

    run = tmp_path / "run"
    train_in_process(run, "env=direct_obstacles", *TINY_RUN, "episodes=3", "eval_episodes=20")
    ev = json.loads((run / "eval.json").read_text())
    res = relay_failures.classify_run(run)
    assert res["zones"] and res["outcome"].shape == res["blocked"].shape == (20,)
    collided = float((res["outcome"] == 3).double().mean())
    assert collided == pytest.approx(ev["collision_rate"])
    left = float((res["outcome"] == 1).double().mean())
    assert left + collided == pytest.approx(ev["failure_rate"])
    lines = relay_failures.zone_table([res])
    assert lines[-1].startswith("Collisions:") or collided == 0
    (everything,) = [ln for ln in lines if ln.startswith("| all |")]
    assert everything.startswith("| all | 20 |")
    # The whole table: the per-run table stays one block (its rows follow its header), after the
    # zone table.
    full = relay_failures.table({run.name: res})
    head = next(i for i, ln in enumerate(full) if ln.startswith("| run | success |"))
    assert full[head + 2].startswith(f"| {run.name} | ")
    assert head > full.index(next(ln for ln in full if ln.startswith("| all |")))


def test_multi_stage_failures_are_broken_down_by_stage(tmp_path: Path) -> None:
    """On the multi-stage relay task each episode's stage at its end is one of the 2K stages,
    and the class table has a row per stage reached (not a carrying flag)."""
    from benchmarks import relay_failures
    from tests.cli import train_in_process

    run = tmp_path / "run"
    train_in_process(run, "env=relay_multi", *TINY_RUN, "episodes=2", "eval_episodes=10")
    res = relay_failures.classify_run(run)
    stages = set(res["stage"].tolist())
    assert stages <= set(range(4)) and res["stage"].dtype == torch.long
    lines = relay_failures.table({run.name: res})
    assert "stage then (0: before the first catch)" in lines[0]
    first = lines[: lines.index("")]  # the class table, up to its blank line
    rows = [ln.split(" | ") for ln in first[2:] if not ln.startswith("| all episodes")]
    assert {int(cells[1]) for cells in rows} == stages


@pytest.mark.parametrize("networks", ["online", "target", "average"])
def test_failure_analysis_reads_the_values_of_the_networks_that_acted(
    tmp_path: Path, networks: str
) -> None:
    """The greedy value at each episode's first step is read for whichever networks the final
    evaluation scored, the evaluation's slow average included (the replayed policy's own action
    values), finite in every column."""
    from benchmarks import relay_failures
    from tests.cli import train_in_process

    run = tmp_path / "run"
    train_in_process(run, *TINY_RUN, "episodes=2", "eval_episodes=6", f"eval.networks={networks}")
    res = relay_failures.classify_run(run)
    assert res["value"].shape == (6,) and torch.isfinite(res["value"]).all()
    assert relay_failures.table({run.name: res})[-1].count("nan") == 0
