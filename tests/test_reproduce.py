"""benchmarks/reproduce.py and benchmarks/aggregate.py: plan, scheduling, resume/skip, failure
and interrupt handling, statistics, tables, figures and checkpoints, on synthetic run
directories and fake training commands (fast), plus one real tiny end-to-end sweep."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import aggregate as agg  # noqa: E402
from benchmarks import reproduce as rep  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------- the plan
def _composed(spec: rep.RunSpec):
    """The training config a plan row runs (its overrides, composed as the app does)."""
    from hydra import compose, initialize_config_dir

    from hermpdqn.app.config import register_configs, validate

    register_configs()
    overrides = [o for o in spec.overrides(Path("r")) if not o.startswith("hydra.")]
    with initialize_config_dir(config_dir=str(rep.ROOT / "conf"), version_base="1.3"):
        return validate(compose("config", overrides=overrides))


def test_default_plan_is_the_papers_grid_plus_presets_and_ablation() -> None:
    plan = rep.make_plan()
    assert len(plan) == (4 * 2 + 2 + 2 + 2 + 1 + 3 + 4 + 1 + 1 + 1 + 2 + 8) * 7 == 245
    assert len({s.name for s in plan}) == 245
    pairs = {(s.label, s.env) for s in plan}
    assert {(a, e) for a in rep.PAPER_ALGOS for e in ("direct", "relay")} <= pairs
    assert ("hermpdqn", "direct_original") in pairs and ("hermpdqn", "relay_original") in pairs
    assert ("hermpdqn-nogsm", "relay") in pairs and ("herpdqn-gsm", "relay") in pairs
    assert ("hermpdqn-nogsm", "direct") not in pairs
    assert ("hermpdqn-reach", "relay") in pairs and ("hermpdqn-reach", "direct") not in pairs
    assert ("hermpdqn-lrdecay", "direct") in pairs and ("hermpdqn-lrdecay", "relay") not in pairs
    assert ("hermpdqn-avg", "direct") in pairs and ("hermpdqn-avg", "relay") in pairs
    assert ("hermpdqn-lrq1e-3", "direct") in pairs and ("hermpdqn-lrq1e-3", "relay") not in pairs
    assert {(f"{a}-lrq1e-3", "direct") for a in rep.PAPER_ALGOS} <= pairs
    lrq = next(s for s in plan if s.label == "hermpdqn-lrq1e-3")
    assert "experiment=lrq1e-3" in lrq.overrides(Path("r")) and lrq.algo == "hermpdqn"
    assert _composed(lrq).optim.lr_qvalue == 1e-3
    assert ("hermpdqn-lrq3e-4", "relay") in pairs and ("hermpdqn-lrq3e-4", "direct") not in pairs
    lrq_relay = next(s for s in plan if s.label == "hermpdqn-lrq3e-4")
    assert "experiment=lrq3e-4" in lrq_relay.overrides(Path("r"))
    assert _composed(lrq_relay).optim.lr_qvalue == 3e-4
    # The paper's rows run the paper's protocol, each variant its experiment on top of it.
    paper = next(s for s in plan if s.label == "hermpdqn" and s.env == "direct")
    assert "experiment=paper" in paper.overrides(Path("r"))
    assert _composed(paper).num_envs == 8 and _composed(paper).optim.lr_qvalue == 1e-2
    assert ("hermpdqn-compiled", "direct") in pairs and ("hermpdqn-compiled", "relay") not in pairs
    assert {s.seed for s in plan} == {0, 1, 20, 40, 60, 80, 100}
    assert all(s.paper_budget for s in plan)


def test_run_names_and_overrides() -> None:
    spec = rep.RunSpec("hermpdqn-nogsm", "relay", 20)
    assert spec.name == "hermpdqn-nogsm-relay-seed20"
    assert spec.budget == 30000
    o = spec.overrides(Path("/r/x"))
    assert o[:4] == ["env=relay", "algo=hermpdqn", "experiment=nogsm", "seed=20"]
    assert not _composed(spec).env.goal_switching
    assert {"num_threads=1", "logger=none", "progress=false"} <= set(o)
    assert o[-1] == "hydra.run.dir=/r/x"
    assert not any(x.startswith("episodes=") for x in o)
    gsm_spec = rep.RunSpec("herpdqn-gsm", "relay", 0)
    gsm = gsm_spec.overrides(Path("d"))
    assert "algo=herpdqn" in gsm and "experiment=gsm" in gsm
    assert _composed(gsm_spec).env.goal_switching
    # A reduced budget lives in its own directory; the paper's budget given explicitly does not.
    reduced = rep.RunSpec("pdqn", "direct", 1, episodes=300, num_envs=8, extra=("optim.tau=0.01",))
    assert reduced.name == "pdqn-direct-seed1-ep300-ne8" and not reduced.paper_budget
    assert {"episodes=300", "num_envs=8", "optim.tau=0.01"} <= set(reduced.overrides(Path("d")))
    assert rep.RunSpec("pdqn", "direct", 1, episodes=2000).name == "pdqn-direct-seed1"


def test_plan_filters_and_errors() -> None:
    plan = rep.make_plan(envs=["relay"], algos=["hermpdqn", "herpdqn-gsm"], seeds=[0, 1])
    assert [s.name for s in plan] == [
        "hermpdqn-relay-seed0",
        "hermpdqn-relay-seed1",
        "herpdqn-gsm-relay-seed0",
        "herpdqn-gsm-relay-seed1",
    ]
    with pytest.raises(ValueError, match="unknown env relya"):
        rep.make_plan(envs=["relya"])
    with pytest.raises(ValueError, match="nothing to run"):
        rep.make_plan(envs=["direct"], algos=["herpdqn-gsm"])
    with pytest.raises(ValueError, match="--episodes must be a positive integer, got 0"):
        rep.make_plan(episodes=0)
    assert rep.main(["--envs", "direct", "--algos", "hermpdqn-nogsm", "--dry-run"]) == 2


def test_dry_run_prints_commands_and_status(tmp_path: Path, capsys) -> None:
    (tmp_path / "pdqn-direct-seed0" / "checkpoints").mkdir(parents=True)
    (tmp_path / "pdqn-direct-seed0" / "checkpoints" / "last.pt").write_bytes(b"x")
    (tmp_path / "pdqn-direct-seed1").mkdir()
    (tmp_path / "pdqn-direct-seed1" / "eval.json").write_text("{}")
    code = rep.main(
        [
            *("--envs", "direct", "--algos", "pdqn", "--seeds", "0", "1", "20"),
            *("--runs-dir", str(tmp_path), "--dry-run"),
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert "# pdqn-direct-seed0 [resume]" in out
    assert "# pdqn-direct-seed1 [done]" in out
    assert "# pdqn-direct-seed20 [new]" in out
    assert f"hydra.run.dir={tmp_path}/pdqn-direct-seed20" in out
    assert not (tmp_path / "pdqn-direct-seed20").exists()  # a dry run creates nothing


# ---------------------------------------------------------------------------------- scheduling
FAKE_TRAIN = textwrap.dedent(
    """
    import json, os, signal, sys, time
    run_dir, seed, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    os.makedirs(run_dir, exist_ok=True)
    def on_term(signum, frame):
        open(os.path.join(run_dir, "checkpointed"), "w").write(str(signum))
        sys.exit(128 + signum)
    signal.signal(signal.SIGTERM, on_term)
    open(os.path.join(run_dir, "started"), "w").write(str(time.time()))
    open(os.path.join(run_dir, "pid"), "w").write(str(os.getpid()))
    print("training", seed, flush=True)
    if mode == "hang" or (mode == "hang0" and seed == 0):
        time.sleep(60)
    time.sleep(1.0)
    open(os.path.join(run_dir, "ended"), "w").write(str(time.time()))
    if seed == 1:
        print("boom", file=sys.stderr)
        sys.exit(3)
    json.dump({"success_rate": 0.5, "mean_reward": -10.0, "mean_length": 10.0, "episodes": 1000},
              open(os.path.join(run_dir, "eval.json"), "w"))
    """
)


@pytest.fixture
def fake_train(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    script = tmp_path / "fake_train.py"
    script.write_text(FAKE_TRAIN)

    def use(mode: str = "ok") -> None:
        monkeypatch.setattr(
            rep.RunSpec,
            "command",
            lambda self, run_dir: [sys.executable, str(script), str(run_dir), str(self.seed), mode],
        )

    return use


def test_run_plan_parallel_skip_failure_and_rerun(tmp_path: Path, fake_train, capsys) -> None:
    fake_train()
    runs = tmp_path / "runs"
    plan = rep.make_plan(envs=["direct"], algos=["hermpdqn"], seeds=[0, 1, 20])
    exits = rep.run_plan(plan, runs, jobs=2)
    assert exits == {
        "hermpdqn-direct-seed0": 0,
        "hermpdqn-direct-seed1": 3,
        "hermpdqn-direct-seed20": 0,
    }
    out = capsys.readouterr().out
    assert "[FAILED (exit code 3)] hermpdqn-direct-seed1" in out
    # Never more than two at a time, and two did run side by side.
    spans = [
        (
            float((runs / s.name / "started").read_text()),
            float((runs / s.name / "ended").read_text()),
        )
        for s in plan
    ]
    overlap = [sum(a <= t < b for a, b in spans) for t, _ in spans]
    assert max(overlap) == 2
    log = (runs / "hermpdqn-direct-seed1" / "stdout.log").read_text()
    assert "training 1" in log and "boom" in log and "=== " in log  # stdout and stderr, headed
    record = json.loads((runs / "hermpdqn-direct-seed1" / "reproduce.json").read_text())
    assert record["exits"] == [3] and record["label"] == "hermpdqn" and record["budget"] == 2000
    # Re-running skips the finished runs and retries the failed one (same directory: resume).
    assert rep.run_plan(plan, runs, jobs=2) == {"hermpdqn-direct-seed1": 3}
    record = json.loads((runs / "hermpdqn-direct-seed1" / "reproduce.json").read_text())
    assert record["exits"] == [3, 3]
    # Each start records the code it ran (a resumed run may span commits).
    assert len(record["commits"]) == 2 and all(isinstance(c, str) and c for c in record["commits"])
    assert log in (runs / "hermpdqn-direct-seed1" / "stdout.log").read_text()  # appended


def test_interrupt_forwards_sigterm_to_children(
    tmp_path: Path, fake_train, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake_train("hang")
    runs = tmp_path / "runs"
    plan = rep.make_plan(envs=["direct"], algos=["pdqn"], seeds=[0, 20, 40])
    real_sleep = rep.time.sleep

    def sleep(s: float) -> None:  # Ctrl-C once both running children are up
        real_sleep(s)
        if all(
            (runs / n / "started").exists() for n in ("pdqn-direct-seed0", "pdqn-direct-seed20")
        ):
            raise KeyboardInterrupt

    monkeypatch.setattr(rep.time, "sleep", sleep)
    with pytest.raises(KeyboardInterrupt):
        rep.run_plan(plan, runs, jobs=2)
    for name in ("pdqn-direct-seed0", "pdqn-direct-seed20"):
        assert (runs / name / "checkpointed").read_text() == str(int(signal.SIGTERM))
        rec = json.loads((runs / name / "reproduce.json").read_text())
        assert rec["exits"] == [128 + int(signal.SIGTERM)]
    assert not (runs / "pdqn-direct-seed40").exists()  # never started


def test_child_stopped_from_outside_is_reported_stopped_not_failed(
    tmp_path: Path, fake_train, capsys
) -> None:
    """A run killed by SIGTERM from outside (a session ending) checkpointed and resumes: it is
    reported as stopped, the plan goes on, and main() does not call it a failure."""
    fake_train("hang0")
    runs = tmp_path / "runs"
    pid_file = runs / "pdqn-direct-seed0" / "pid"

    def stop_first_child() -> None:
        for _ in range(200):
            if pid_file.is_file() and pid_file.read_text():
                os.kill(int(pid_file.read_text()), signal.SIGTERM)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=stop_first_child)
    killer.start()
    code = rep.main(
        ["--envs", "direct", "--algos", "pdqn", "--seeds", "0", "20", "--jobs", "1",
         "--runs-dir", str(runs), "--no-aggregate"]
    )  # fmt: skip
    killer.join()
    out = capsys.readouterr().out
    assert (
        f"[stopped (exit code {128 + int(signal.SIGTERM)}); re-run to resume] pdqn-direct-seed0"
        in out
    )
    assert "[ok] pdqn-direct-seed20" in out
    assert "1 run(s) finished, 1 stopped (re-run to resume), 0 failed" in out
    assert "FAILED" not in out and code == 1  # not all done yet
    assert (runs / "pdqn-direct-seed0" / "checkpointed").is_file()


# ---------------------------------------------------------------------------------- statistics
def test_iqm_matches_scipy_trim_mean() -> None:
    scipy_stats = pytest.importorskip("scipy.stats")
    assert agg.iqm(np.array([100.0, 1, 2, 3, 4, 5, 6, 7])) == pytest.approx(4.5)  # mean of 3..6
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 5, 7, 14):
        x = rng.random(n)
        assert agg.iqm(x) == pytest.approx(float(scipy_stats.trim_mean(x, 0.25)))


def test_stratified_bootstrap_keeps_task_sizes_and_is_deterministic() -> None:
    # Stratified: every resample has exactly 3 zeros and 5 ones, so the mean is always 5/8; an
    # unstratified bootstrap over the 8 pooled scores would spread.
    lo, hi = agg.stratified_bootstrap_ci([np.zeros(3), np.ones(5)], np.mean, n_resamples=500)
    assert lo == hi == pytest.approx(5 / 8)
    x = [np.array([0.1, 0.5, 0.6, 0.7, 0.9, 0.95, 0.2])]
    a = agg.stratified_bootstrap_ci(x, n_resamples=2000)
    assert a == agg.stratified_bootstrap_ci(x, n_resamples=2000)  # fixed seed
    assert 0.1 <= a[0] < agg.iqm(x[0]) < a[1] <= 0.95
    assert agg.stratified_bootstrap_ci([np.full(4, 0.3)]) == pytest.approx((0.3, 0.3))
    with pytest.raises(ValueError, match="at least one score"):
        agg.stratified_bootstrap_ci([np.array([])])


def test_bootstrap_difference_ci_hand_cases() -> None:
    assert agg.bootstrap_difference_ci([1.0, 1.0], [0.0, 0.0]) == pytest.approx((1.0, 1.0))
    assert agg.bootstrap_difference_ci([0.4] * 3, [0.4] * 5) == pytest.approx((0.0, 0.0))
    # Two seeds each, 0/1 vs 0/1: the resampled difference of means spans -1 ... 1.
    lo, hi = agg.bootstrap_difference_ci([0.0, 1.0], [0.0, 1.0], n_resamples=4000)
    assert lo == pytest.approx(-1.0) and hi == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least one"):
        agg.bootstrap_difference_ci([], [1.0])


def test_paired_difference_ci_hand_cases() -> None:
    # Every seed gains exactly 0.1: no spread at all.
    assert agg.paired_difference_ci([0.6, 0.8, 0.9], [0.5, 0.7, 0.8]) == pytest.approx((0.1, 0.1))
    # Gains of 0 and 1: resampled means span 0 ... 1 (the unpaired interval would too, but a
    # common per-seed offset cancels only when paired).
    lo, hi = agg.paired_difference_ci([0.0, 1.0], [0.0, 0.0], n_resamples=4000)
    assert lo == pytest.approx(0.0) and hi == pytest.approx(1.0)
    a, b = [0.1, 0.5, 0.9], [0.0, 0.4, 0.8]  # large seed spread, constant gain of 0.1
    assert agg.paired_difference_ci(a, b) == pytest.approx((0.1, 0.1))
    assert agg.bootstrap_difference_ci(a, b)[0] < 0.0  # unpaired: not resolved
    with pytest.raises(ValueError, match="at least one"):
        agg.paired_difference_ci([], [])


def test_online_vs_target_table_and_legacy_runs(tmp_path: Path) -> None:
    """Runs scored with both networks feed the online-vs-target table; a run that holds the
    online score only is flagged in its group's row instead of being mixed in silently."""
    runs_dir = tmp_path / "runs"
    for seed, (target, online) in zip(
        (0, 1, 20), ((0.9, 0.8), (0.85, 0.85), (0.7, 0.75)), strict=True
    ):
        _fake_run(runs_dir, "hermpdqn", "direct", seed, success=target, online=online)
    _fake_run(runs_dir, "herpdqn", "direct", 0, success=0.6)  # before eval.networks: online only
    runs = {r.name: r for r in agg.load_runs(runs_dir)}
    r0 = runs["hermpdqn-direct-seed0"]
    assert (r0.networks, r0.score("target"), r0.score("online")) == ("target", 0.9, 0.8)
    legacy = runs["herpdqn-direct-seed0"]
    assert (legacy.networks, legacy.score("online"), legacy.score("target")) == (
        "online",
        0.6,
        None,
    )
    table = agg._networks_table(list(runs.values()))
    assert "| HER-MPDQN | direct | 3 | 0.800 | 0.817 | +0.017 |" in table
    assert "| 1 / 1 / 1 |" in table
    assert "HER-PDQN" not in table
    rows = agg._group_rows(list(runs.values()), "direct", ("herpdqn",))
    assert "1 of 1 scored with the online networks" in rows[0]
    # The target-vs-average table lists only runs that kept an average.
    assert "no run scored with both the target and the average" in agg._networks_table(
        list(runs.values()), "target", "average"
    )
    ev_path = runs_dir / "hermpdqn-direct-seed0" / "eval.json"
    ev = json.loads(ev_path.read_text())
    ev["by_networks"]["average"] = {**ev["by_networks"]["target"], "success_rate": 0.95}
    ev_path.write_text(json.dumps(ev))
    table = agg._networks_table(agg.load_runs(runs_dir), "target", "average")
    assert "| HER-MPDQN | direct | 1 | 0.900 | 0.950 | +0.050 | (1 seed) | 1 / 0 / 0 |" in table


def test_ordering_verdicts(tmp_path: Path) -> None:
    """Holds / not resolved / reversed from the difference interval; the relay table compares
    HER-MPDQN with each baseline; fewer than 2 seeds is said, not judged."""
    runs_dir = tmp_path / "runs"
    scores = {
        "hermpdqn": (0.90, 0.92, 0.94),
        "herpdqn": (0.50, 0.52, 0.54),  # clearly below HER-MPDQN: holds
        "mpdqn": (0.20, 0.80, 0.50),  # spans HER-PDQN: not resolved
        "pdqn": (0.95, 0.97, 0.99),  # clearly above MP-DQN: reversed
    }
    for label, values in scores.items():
        for seed, sr in zip((0, 1, 20), values, strict=True):
            _fake_run(runs_dir, label, "direct", seed, success=sr)
    _fake_run(runs_dir, "hermpdqn", "relay", 0, success=0.9)
    runs = agg.load_runs(runs_dir)
    direct = agg._ordering(runs, "direct")
    assert (
        "| HER-MPDQN > HER-PDQN | +0.085 | +0.400 |" in direct and "holds (3 vs 3 seeds)" in direct
    )
    assert "| HER-PDQN > MP-DQN | +0.313 | +0.020 |" in direct and "not resolved" in direct
    assert "| MP-DQN > P-DQN | +0.107 | -0.470 |" in direct and "reversed" in direct
    relay = agg._ordering(runs, "relay")
    assert relay.count("needs 2+ seeds each (have 1, 0)") == 3


def test_seeds_for_power_hand_case() -> None:
    # d = 0.2, s_a^2 = s_b^2 = 0.02: n = (1.960 + 0.842)^2 * 0.04 / 0.04 = 7.85 -> 8 seeds each.
    assert agg.seeds_for_power([0.6, 0.8], [0.4, 0.6]) == 8
    # Halving the difference quadruples the seeds (31.4 -> 32).
    assert agg.seeds_for_power([0.6, 0.8], [0.5, 0.7]) == 32
    assert agg.seeds_for_power([0.5, 0.7], [0.5, 0.7]) is None
    with pytest.raises(ValueError, match="2\\+ scores"):
        agg.seeds_for_power([0.5], [0.5, 0.7])


def test_ordering_with_online_networks_and_ablation_effects(tmp_path: Path) -> None:
    """The ordering can be read off the online networks' scores; the ablation's four effects
    are differences of group means with a verdict, a too-small group is said."""
    runs_dir = tmp_path / "runs"
    for label, target, online in (
        ("hermpdqn", (0.90, 0.92, 0.94), (0.30, 0.32, 0.34)),
        ("herpdqn", (0.50, 0.52, 0.54), (0.60, 0.62, 0.64)),
    ):
        for seed, t, o in zip((0, 1, 20), target, online, strict=True):
            _fake_run(runs_dir, label, "direct", seed, success=t, online=o)
    for label, values in (
        ("hermpdqn", (0.90, 0.92, 0.94)),
        ("hermpdqn-nogsm", (0.00, 0.01, 0.02)),
        ("herpdqn-gsm", (0.80, 0.95, 0.90)),
    ):
        for seed, sr in zip((0, 1, 20), values, strict=True):
            _fake_run(runs_dir, label, "relay", seed, success=sr)
    runs = agg.load_runs(runs_dir)
    assert "| HER-MPDQN > HER-PDQN | +0.085 | +0.400 |" in agg._ordering(runs, "direct")
    online = agg._ordering(runs, "direct", "online")
    assert "| HER-MPDQN > HER-PDQN | +0.085 | -0.300 |" in online and "reversed" in online
    effects = agg._effects(runs)
    assert "| goal switching, multi-pass | HER-MPDQN - HER-MPDQN, no goal switching | +0.910 |" in (
        effects
    )
    assert "holds (3 vs 3 seeds)" in effects
    row = next(x for x in effects.splitlines() if x.startswith("| multi-pass, with goal"))
    assert "| +0.037 |" in row and "not resolved (3 vs 3 seeds; ~" in row
    assert "needs 2+ seeds each (have 3, 0)" in effects  # HER-PDQN has no relay runs
    # The same ordering over a variant's runs (label suffix), here only two of the four.
    for label, values in (
        ("hermpdqn-lrq1e-3", (0.95, 0.96, 0.97)),
        ("herpdqn-lrq1e-3", (0.9,) * 3),
    ):
        for seed, sr in zip((0, 1, 20), values, strict=True):
            _fake_run(runs_dir, label, "direct", seed, success=sr)
    lrq = agg._ordering(agg.load_runs(runs_dir), "direct", variant="-lrq1e-3")
    assert "| HER-MPDQN > HER-PDQN | +0.085 | +0.060 |" in lrq and "holds (3 vs 3 seeds)" in lrq
    assert "needs 2+ seeds each (have 3, 0)" in lrq and "needs 2+ seeds each (have 0, 0)" in lrq
    # A difference of ~0 is not given an absurd seed count.
    assert "over 1000 seeds each" in agg._difference_row([0.5, 0.7], [0.5, 0.7001])[2]


def test_same_training_text_pairs_average_runs_with_default_runs(tmp_path: Path) -> None:
    runs_dir = tmp_path / "runs"
    for seed, (t, o) in zip((0, 1), ((0.9, 0.8), (0.7, 0.6)), strict=True):
        _fake_run(runs_dir, "hermpdqn", "direct", seed, success=t, online=o)
    _fake_run(runs_dir, "hermpdqn-avg", "direct", 0, success=0.9, online=0.8)  # same training
    _fake_run(runs_dir, "hermpdqn-avg", "direct", 1, success=0.75, online=0.6)  # other training
    text = agg._same_training_text(agg.load_runs(runs_dir), "hermpdqn-avg", "hermpdqn")
    assert text.startswith("direct: 1 of 2 seeds score exactly as the default runs; not seed 1")
    assert (
        agg._same_training_text([], "hermpdqn-avg", "hermpdqn") == "no pairs of runs to compare yet"
    )


def test_num_envs_comparison_pairs_seeds_and_orderings_prefer_the_reference_width(
    tmp_path: Path,
) -> None:
    runs_dir = tmp_path / "runs"
    for seed, (a, b) in zip((0, 1, 20), ((0.8, 0.9), (0.7, 0.75), (0.6, 0.5)), strict=True):
        _fake_run(runs_dir, "hermpdqn", "direct", seed, success=a, num_envs=8, wall_train_s=100)
        _fake_run(runs_dir, "hermpdqn", "direct", seed, success=b, num_envs=32, wall_train_s=60)
    _fake_run(runs_dir, "hermpdqn", "relay", 0, success=0.9, num_envs=8)  # no 32-env run
    runs = agg.load_runs(runs_dir)
    text = agg._num_envs_comparison(runs)
    rows = [line for line in text.splitlines() if line.startswith("| direct")]
    assert len(rows) == 1 and "| relay" not in text
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[1] == "0.700 ± 0.100 (3 seeds)" and cells[2] == "0.717 ± 0.202 (3 seeds)"
    assert cells[3] == "+0.017"  # mean of (+0.1, +0.05, -0.1)
    assert cells[5] == "2 / 1" and cells[6:] == ["100", "60"]
    # Groups of equal size: the orderings use the 8-env runs, not the 32-env ones.
    assert agg._paper_budget_scores(runs, "direct", "hermpdqn") == [0.8, 0.7, 0.6]
    assert "no hermpdqn runs with 32 environments" in agg._num_envs_comparison(runs[-1:])
    # The online-vs-target table keeps the widths apart, as the tables do.
    both = tmp_path / "both"
    for seed in (0, 1):
        _fake_run(both, "hermpdqn", "direct", seed, success=0.8, online=0.7, num_envs=8)
        _fake_run(both, "hermpdqn", "direct", seed, success=0.9, online=0.6, num_envs=32)
    text = agg._networks_table(agg.load_runs(both))
    assert "| HER-MPDQN | direct, 8 envs | 2 | 0.700 | 0.800 | +0.100 |" in text
    assert "| HER-MPDQN | direct, 32 envs | 2 | 0.600 | 0.900 | +0.300 |" in text


def test_read_curve_dedupes_resumed_episodes_and_skips_cut_lines(tmp_path: Path) -> None:
    lines = [
        {"episode": 10, "train/success_rate_10": 0.1},
        {"episode": 20, "train/success_rate_10": 0.2},
        {"episode": 20, "eval/success_rate": 0.9},
        {"episode": 20, "train/success_rate_10": 0.25},  # logged again after a resume
        {"episode": 30, "train/success_rate_10": None},
    ]
    text = "\n".join(json.dumps(r) for r in lines) + '\n{"episode": 40, "train/su'
    (tmp_path / "metrics.jsonl").write_text(text)
    x, y = agg.read_curve(tmp_path, "train/success_rate_10")
    assert x.tolist() == [10, 20] and y.tolist() == [0.1, 0.25]


def test_mean_band_interpolates_within_each_runs_range() -> None:
    a = (np.array([0.0, 10.0]), np.array([0.0, 1.0]))
    b = (np.array([0.0, 5.0]), np.array([1.0, 1.0]))
    mean, std, n = agg.mean_band([a, b], np.array([0.0, 5.0, 10.0, 20.0]))
    assert n == 2
    assert mean[:3].tolist() == pytest.approx([0.5, 0.75, 1.0])  # at 10 only run a counts
    assert std[:3].tolist() == pytest.approx([0.5, 0.25, 0.0])
    assert math.isnan(mean[3])


# ---------------------------------------------------------------------------------- aggregate
def _fake_run(
    runs: Path,
    label: str,
    env: str,
    seed: int,
    *,
    success: float | None,
    reward: float = -40.0,
    episodes: int | None = None,
    exits: tuple[int, ...] = (0,),
    online: float | None = None,
    num_envs: int | None = None,
    wall_train_s: float = 12.5,
) -> Path:
    spec = rep.RunSpec(label, env, seed, episodes=episodes, num_envs=num_envs)
    d = runs / spec.name
    d.mkdir(parents=True)
    rep._record(d, spec)
    rec = json.loads((d / "reproduce.json").read_text())
    rec["exits"] = list(exits)
    (d / "reproduce.json").write_text(json.dumps(rec))
    budget = spec.budget
    metrics = [
        {
            "episode": e,
            "train/success_rate_10": e / budget,
            "train/success_rate_100": e / budget,
            "train/success_rate_total": e / budget / 2,
        }
        for e in range(10, budget + 1, budget // 10)
    ]
    (d / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))
    if success is not None:
        ev = {"success_rate": success, "mean_reward": reward, "mean_length": 30.0, "episodes": 1000}
        if online is not None:  # today's format: top level = target, both under by_networks
            ev = {
                **ev,
                "networks": "target",
                "by_networks": {"target": dict(ev), "online": {**ev, "success_rate": online}},
            }
        (d / "eval.json").write_text(json.dumps(ev))
        info = {
            "algo": spec.algo,
            "env": env,
            "seed": seed,
            "episodes": budget,
            "env_steps": 1000,
            "updates": 400,
            "num_envs": 1,
            "wall_train_s": wall_train_s,
            "wall_update_s": 10.0,
            "wall_final_eval_s": 1.5,
        }
        (d / "run.json").write_text(json.dumps(info))
        (d / "policy.pt").write_bytes(b"policy of " + spec.name.encode())
    return d


def test_aggregate_tables_results_checkpoints_figures(tmp_path: Path) -> None:
    runs, out = tmp_path / "runs", tmp_path / "out"
    for seed, sr, rw in ((0, 0.8, -40.0), (1, 0.9, -30.0), (20, 1.0, -20.0)):
        _fake_run(runs, "hermpdqn", "direct", seed, success=sr, reward=rw)
    _fake_run(runs, "hermpdqn", "direct", 40, success=None, exits=(1,))  # failed
    _fake_run(runs, "hermpdqn", "direct", 60, success=None, exits=())  # still running
    _fake_run(runs, "hermpdqn", "direct", 80, success=None, exits=(1, 143))  # Ctrl-C'd
    _fake_run(runs, "pdqn", "direct", 0, success=0.3, reward=-80.0)
    _fake_run(runs, "hermpdqn-nogsm", "relay", 0, success=0.1)
    _fake_run(runs, "herpdqn", "direct", 0, success=0.5, episodes=100)  # reduced budget
    written = agg.aggregate(runs, out, trajectories=False)

    # Per-seed raw numbers of finished runs only.
    names = sorted(p.name for p in (out / "results").iterdir())
    assert names == [
        "hermpdqn-direct-seed0.json",
        "hermpdqn-direct-seed1.json",
        "hermpdqn-direct-seed20.json",
        "hermpdqn-nogsm-relay-seed0.json",
        "herpdqn-direct-seed0-ep100.json",
        "pdqn-direct-seed0.json",
    ]
    r = json.loads((out / "results" / "hermpdqn-direct-seed1.json").read_text())
    assert r["eval"]["success_rate"] == 0.9 and r["run"]["wall_train_s"] == 12.5
    assert r["paper_budget"] is True
    assert r["code_commits"] == []  # _fake_run records none
    assert (
        json.loads((out / "results" / "herpdqn-direct-seed0-ep100.json").read_text())[
            "paper_budget"
        ]
        is False
    )
    # Checkpoints: only the paper protocol's HER-MPDQN runs at the paper's budget (the README's
    # experiment=paper column), listed in the manifest; not the ablation, not a reduced budget.
    cks = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert cks == [
        "hermpdqn-direct-seed0.pt",
        "hermpdqn-direct-seed1.pt",
        "hermpdqn-direct-seed20.pt",
        "manifest.json",
    ]
    manifest = json.loads((out / "checkpoints" / "manifest.json").read_text())
    assert [(e["file"], e["seed"], e["success_rate"], e["experiment"]) for e in manifest] == [
        ("hermpdqn-direct-seed0.pt", 0, 0.8, "paper"),
        ("hermpdqn-direct-seed1.pt", 1, 0.9, "paper"),
        ("hermpdqn-direct-seed20.pt", 20, 1.0, "paper"),
    ]
    assert (
        out / "checkpoints" / "hermpdqn-direct-seed1.pt"
    ).read_bytes() == b"policy of hermpdqn-direct-seed1"

    md = (out / "RESULTS.md").read_text()
    assert md.count("<!-- BEGIN reproduction -->") == 1
    # mean 0.9, sample std 0.1 (ddof = 1); rewards -30 ± 10; 3 of 7 seeds, one failed;
    # IQM of 3 values cuts none: 0.9.
    assert "| HER-MPDQN (ours) | 0.900 ± 0.100 | -30.00 ± 10.00 | 0.900 [" in md
    assert "| 3/7 (1 failed) | 2000 (paper); 3 of 3 scored with the online networks |" in md
    assert "| HER-MPDQN (paper) | 0.810 ± 0.030 | -40.09 ± 4.86 |" in md
    assert "| P-DQN (ours) | 0.300 (1 seed, std n/a) | -80.00 | 0.300 (1 seed, no CI) | 1/7 |" in md
    assert (
        "| HER-PDQN (ours) | 0.500 (1 seed, std n/a) |" in md
        and "100 (**reduced budget**, paper 2000)" in md
    )
    assert "| HER-MPDQN, no goal switching (ours) | 0.100 (1 seed, std n/a) |" in md
    assert "| hermpdqn-direct-seed40 | failed (exit code 1) |" in md
    assert "| hermpdqn-direct-seed60 | incomplete |" in md
    assert "| hermpdqn-direct-seed80 | interrupted |" in md
    assert (
        "| hermpdqn-direct-seed0 | done | 2000 | 1000 | 400 | 12.5 | 10.0 | 25.00 | 1.5 | 0.800 "
        "| unrecorded |" in md
    )

    figs = sorted(p.name for p in written["figures"])
    assert figs == ["fig5_direct-ep100.png", "fig5_direct.png", "fig6_relay.png"]
    for f in written["figures"]:
        assert f.read_bytes()[:8] == PNG_MAGIC
    # A second aggregate replaces the section rather than appending another.
    agg.aggregate(runs, out, trajectories=False)
    assert (out / "RESULTS.md").read_text().count("<!-- BEGIN reproduction -->") == 1


def _section(md: str) -> list[str]:
    """The reproduction section's lines, less its header (commit, date, command, run counts)."""
    body = md.split("<!-- BEGIN reproduction -->")[1].split("<!-- END reproduction -->")[0]
    lines = body.splitlines()
    return [x for x in lines if not x.startswith(("- commit", "- date", "- command", "- machine"))]


def test_aggregate_reads_back_runs_whose_directories_are_gone(tmp_path: Path) -> None:
    """A fresh clone has results/*.json but no (git-ignored) run directories: aggregating there
    must rebuild the same tables and curves, not drop the runs."""
    runs, out = tmp_path / "runs", tmp_path / "out"
    for seed, sr in ((0, 0.8), (1, 0.9), (20, 1.0)):
        _fake_run(runs, "hermpdqn", "direct", seed, success=sr, online=sr - 0.1, num_envs=32)
    _fake_run(runs, "pdqn", "direct", 0, success=0.3)
    agg.aggregate(runs, out, trajectories=False)
    first = (out / "RESULTS.md").read_text()
    rec = json.loads((out / "results" / "hermpdqn-direct-seed1-ne32.json").read_text())
    assert rec["num_envs"] == 32
    metrics = [
        json.loads(x) for x in (runs / rec["name"] / "metrics.jsonl").read_text().splitlines()
    ]
    stored = rec["curves"]["train/success_rate_total"]
    assert stored["episodes"] == [m["episode"] for m in metrics]
    assert stored["values"] == [round(m["train/success_rate_total"], 6) for m in metrics]
    files = {p.name: p.read_bytes() for p in (out / "results").iterdir()}

    shutil.rmtree(runs)
    written = agg.aggregate(runs, out, trajectories=False)
    assert len(written["runs"]) == 4 and all(r.archived for r in written["runs"])
    assert written["results"] == [] and written["checkpoints"] == []
    assert {p.name: p.read_bytes() for p in (out / "results").iterdir()} == files
    second = (out / "RESULTS.md").read_text()
    # Identical but for the count of run directories in the first line.
    a, b = _section(first), _section(second)
    (i,) = [k for k, x in enumerate(a) if x.startswith("4 finished runs: 4 of 4 run directories")]
    assert a[:i] + a[i + 1 :] == b[:i] + b[i + 1 :]
    assert b[i].startswith("4 finished runs: 0 of 0 run directories finished and 4 finished runs")
    assert sorted(p.name for p in written["figures"]) == ["fig5_direct-ne32.png", "fig5_direct.png"]
    r = next(r for r in written["runs"] if r.name == "hermpdqn-direct-seed1-ne32")
    eps, vals = r.curve("train/success_rate_10")
    assert eps.tolist() == [m["episode"] for m in metrics]
    assert vals.tolist() == [m["train/success_rate_10"] for m in metrics]
    # Only the paper protocol's policies (8 UAVs side by side) are committed: not this one's.
    assert written["checkpoints"] == [] and r.archived_policy is None
    assert not r.policy_path.is_file()


def test_aggregate_keeps_a_figure_whose_runs_have_no_stored_curves(tmp_path: Path) -> None:
    """Records written before results/*.json kept curves: their figure is kept as drawn, not
    redrawn without their seeds; the late-evaluation table says their curves are missing."""
    runs, out = tmp_path / "runs", tmp_path / "out"
    _fake_run(runs, "hermpdqn-bf16", "relay", 0, success=0.9, num_envs=32)
    agg.aggregate(runs, out, trajectories=False)
    path = out / "results" / "hermpdqn-bf16-relay-seed0-ne32.json"
    rec = json.loads(path.read_text())
    del rec["curves"], rec["num_envs"]  # the older format
    path.write_text(json.dumps(rec))
    fig = out / "figures" / "fig6_relay-ne32.png"
    fig.write_bytes(PNG_MAGIC + b"drawn when the run directories were here")
    shutil.rmtree(runs)
    written = agg.aggregate(runs, out, trajectories=False)
    (r,) = written["runs"]
    assert r.num_envs == 32  # from the name's -ne32
    assert r.curve(agg.TOTAL_KEY)[0].size == 0
    assert written["figures"] == [fig]
    assert fig.read_bytes() == PNG_MAGIC + b"drawn when the run directories were here"
    md = (out / "RESULTS.md").read_text()
    assert "| `hermpdqn-bf16` | 32 | 0 of 1 | — | — | — | — (curves not stored" in md
    assert "| HER-MPDQN, bfloat16 products (`optim.matmul_precision=bfloat16`) (ours) | 0.900" in md


def test_thin_keeps_every_nth_point_and_the_last() -> None:
    eps = np.arange(1, 1002, dtype=np.float64)  # 1001 points
    out = agg._thin(eps, eps / 1001, points=500)
    assert out["episodes"][:3] == [1, 4, 7] and out["episodes"][-1] == 1001
    # stride ceil(1001 / 500) = 3: indices 0, 3, ..., 999 (334 points), plus the last one
    assert len(out["episodes"]) == 335 and out["episodes"][-2:] == [1000, 1001]
    assert agg._thin(eps[:4], eps[:4], points=500)["episodes"] == [1, 2, 3, 4]
    assert agg._thin(np.zeros(0), np.zeros(0)) == {"episodes": [], "values": []}


def test_aggregate_of_nothing_says_so(tmp_path: Path) -> None:
    written = agg.aggregate(tmp_path / "missing", tmp_path / "out", trajectories=False)
    assert written["runs"] == [] and written["figures"] == []
    assert "(no runs yet)" in (tmp_path / "out" / "RESULTS.md").read_text()


# ---------------------------------------------------------------------------------- end to end
def test_real_tiny_sweep_end_to_end(tmp_path: Path) -> None:
    """reproduce.py -> hermpdqn.train subprocess -> aggregate.py, incl. Figure 7, on a tiny budget."""
    tiny = [
        "eval_episodes=20",
        "eval.episodes=10",
        "eval.interval_episodes=2",
        "optim.updates_from_length=false",
        "optim.updates_per_episode=2",
        "optim.learning_starts=32",
        "optim.batch_size=32",
        "replay.capacity=1000",
        "checkpoint.interval_episodes=0",
    ]
    runs, out = tmp_path / "runs", tmp_path / "out"
    argv = ["--envs", "relay", "--algos", "hermpdqn", "--seeds", "0", "--episodes", "3"]
    argv += ["--num-envs", "2", "--runs-dir", str(runs), "--out-dir", str(out), "--extra", *tiny]
    os.environ.setdefault("WANDB_MODE", "disabled")
    assert rep.main(argv) == 0
    run = runs / "hermpdqn-relay-seed0-ep3-ne2"
    ev = json.loads((run / "eval.json").read_text())
    assert ev["episodes"] == 20 and 0.0 <= ev["success_rate"] <= 1.0
    # A reduced budget is not the paper protocol: its policy is not committed.
    assert not (out / "checkpoints" / "hermpdqn-relay-seed0-ep3-ne2.pt").exists()
    # benchmarks/relay_failures.py replays that final evaluation exactly (it raises otherwise)
    # and classifies each of its episodes once.
    from benchmarks import relay_failures

    res = relay_failures.classify_run(run)
    assert res["success"] == ev["by_networks"][ev["networks"]]["success_rate"]
    assert res["outcome"].shape == res["carrying"].shape == res["supply_edge"].shape == (20,)
    assert set(res["outcome"].tolist()) <= {0, 1, 2}
    assert bool((res["supply_edge"] <= 0.9 + 1e-6).all())
    rows = relay_failures.table({run.name: res})
    assert rows[-1].startswith(f"| {run.name} | {res['success']:.3f} |")
    assert relay_failures.section_name("hermpdqn", 8)[0] == "relay_failures"
    assert relay_failures.section_name("hermpdqn-x", 32)[0] == "relay_failures_hermpdqn-x_ne32"
    fig7 = out / "figures" / "fig7_relay_trajectories.png"
    assert fig7.read_bytes()[:8] == PNG_MAGIC
    md = (out / "RESULTS.md").read_text()
    assert "3 (**reduced budget**, paper 30000), 2 envs; evaluated on 20 episodes, not 1000" in md
    # The run's row names the commit it ran.
    from benchmarks._results import cpu_model, git_commit

    assert f"| {ev['success_rate']:.3f} | `{git_commit()}` on {cpu_model()} |" in md
    assert json.loads((run / "reproduce.json").read_text())["cpus"] == [cpu_model()]
    # The run scored both networks itself; turned into a run of older code (eval.json of the
    # online networks only), reevaluate.py restores exactly today's eval.json from last.pt.
    from benchmarks import reevaluate

    assert ev["networks"] == "target" and set(ev["by_networks"]) == {"online", "target"}
    assert not reevaluate.needs_reevaluation(run)
    (run / "eval.json").write_text(json.dumps(ev["by_networks"]["online"]))
    assert reevaluate.needs_reevaluation(run)
    assert reevaluate.main(["--runs-dir", str(runs)]) == 0
    redone = json.loads((run / "eval.json").read_text())
    assert set(redone.pop("reevaluated")) == {"commit", "date", "command", "note"}
    assert redone == ev
    # A stored evaluation the online networks do not reproduce is reported and left alone.
    tampered = {**ev["by_networks"]["online"], "success_rate": 2.0}
    (run / "eval.json").write_text(json.dumps(tampered))
    assert reevaluate.main(["--runs-dir", str(runs)]) == 1
    assert json.loads((run / "eval.json").read_text()) == tampered
    # Finished: a second sweep runs nothing.
    assert (
        rep.run_plan(
            rep.make_plan(envs=["relay"], algos=["hermpdqn"], seeds=[0], episodes=3, num_envs=2),
            runs,
            jobs=1,
        )
        == {}
    )


def test_run_speed_times_real_runs_and_writes_its_section(tmp_path, monkeypatch) -> None:
    """benchmarks/run_speed.py: two tiny real runs side by side; the section holds their rows."""
    import benchmarks._results as results
    from benchmarks import run_speed

    out = tmp_path / "RESULTS.md"
    monkeypatch.setattr(results, "RESULTS", out)
    argv = ["run_speed.py", "--episodes", "12", "--seeds", "0", "1", "--eval-episodes", "10"]
    monkeypatch.setattr(sys, "argv", [*argv, "--variants", "eager"])
    run_speed.main()
    text = out.read_text()
    assert "<!-- BEGIN run_speed -->" in text and "<!-- END run_speed -->" in text
    rows = [line for line in text.splitlines() if line.startswith("| eager |")]
    assert [row.split("|")[2].strip() for row in rows] == ["0", "1"]
    for row in rows:
        cells = [c.strip() for c in row.split("|")[1:-1]]
        process_s, loop_s, grad_s = (float(c) for c in cells[2:5])
        assert process_s >= loop_s >= grad_s >= 0
        assert cells[5] == "—"  # eager: nothing compiled
        # U = 40 gradient steps per direct episode once learning starts, never past the budget
        assert 0 < int(cells[8]) <= 12 * 40 and int(cells[8]) % 40 == 0
    # Another setting gets its own section and leaves the reference one alone.
    assert run_speed.section_name("direct", 8)[0] == "run_speed"
    assert run_speed.section_name("relay", 32)[0] == "run_speed_relay_ne32"
    assert run_speed.section_name("direct", 32, ["compiled"])[0] == "run_speed_direct_ne32"
    assert (
        run_speed.section_name("relay", 32, ["compiled-bf16", "compiled-bf16-spc4"])[0]
        == "run_speed_relay_ne32_compiled-bf16_compiled-bf16-spc4"
    )
    name, title = run_speed.section_name("relay", 64, ["compiled"], "hermpdqn-bf16-spc4-lrdecay")
    assert name == "run_speed_relay_ne64_hermpdqn-bf16-spc4-lrdecay"
    assert "hermpdqn-bf16-spc4-lrdecay" in title
    assert run_speed.section_name("direct", 8, ["compiled"], "herpdqn") == (
        "run_speed_direct_ne8_herpdqn",
        "Whole training runs: wall-clock (direct, 8 envs, herpdqn)",
    )
    # Another machine's timing of a setting keeps the first one's section.
    assert run_speed.section_name("direct", 8, tag="amd-epyc") == (
        "run_speed_direct_ne8_amd-epyc",
        "Whole training runs: wall-clock (direct, 8 envs, amd-epyc)",
    )
    with pytest.raises(ValueError, match="--section-tag"):
        run_speed.section_name("direct", 8, tag="AMD EPYC")


def test_profile_run_splits_a_real_run_by_part(capsys) -> None:
    """benchmarks/profile_run.py: a tiny real run; every part is timed, the parts and the rest
    add up to the loop, and the counters are the run's."""
    from benchmarks import profile_run

    assert profile_run.main(["--episodes", "6", "--num-envs", "2", "--no-write"]) == 0
    out = capsys.readouterr().out
    rows = {
        line.split(" | ")[0].strip("| "): line
        for line in out.splitlines()
        if line.startswith("| ") and not line.startswith("| part")
    }
    for part in ("update", "replay sampling + relabelling", "policy inference", "env step",
                 "replay write", "collector and loop overhead (the rest)"):  # fmt: skip
        assert part in rows, out
    shares = [
        float(line.split(" | ")[2].rstrip("%"))
        for name, line in rows.items()
        if not name.startswith("**")
    ]
    assert abs(sum(shares) - 100.0) < 0.5
    assert "6 episodes" in out and "gradient steps." in out


def test_variant_comparison_pairs_a_variant_with_the_default_at_one_width(tmp_path: Path) -> None:
    runs_dir = tmp_path / "runs"
    for seed, (a, b) in zip((0, 1, 20), ((0.9, 0.95), (0.92, 0.9), (0.88, 0.93)), strict=True):
        _fake_run(runs_dir, "hermpdqn", "relay", seed, success=a, num_envs=32, wall_train_s=800)
        _fake_run(
            runs_dir, "hermpdqn-bf16", "relay", seed, success=b, num_envs=32, wall_train_s=700
        )
    _fake_run(runs_dir, "hermpdqn", "relay", 40, success=0.1, num_envs=32)  # unpaired
    _fake_run(runs_dir, "hermpdqn-bf16", "relay", 40, success=0.5, num_envs=8)  # other width
    runs = agg.load_runs(runs_dir)
    text = agg._variant_comparison(runs, "relay", "hermpdqn", "hermpdqn-bf16")
    row = next(line for line in text.splitlines() if line.startswith("| relay, 32 envs"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "0.700 ± 0.400 (4 seeds)" and cells[2] == "0.927 ± 0.025 (3 seeds)"
    assert cells[3] == "+0.027"  # mean of (+0.05, -0.02, +0.05) over the three paired seeds
    assert cells[5] == "2 / 1" and cells[6:] == ["800", "700"]
    assert "no hermpdqn-bf16 direct runs" in agg._variant_comparison(
        runs, "direct", "hermpdqn", "hermpdqn-bf16"
    )


def test_late_evaluations_summarise_the_last_third_of_the_periodic_evaluations(
    tmp_path: Path,
) -> None:
    """Mean, within-run std and lowest of the target networks' periodic evaluations after two
    thirds of the budget, averaged over seeds; earlier evaluations, the online networks' and
    runs without target evaluations do not count."""
    runs_dir = tmp_path / "runs"
    late = {0: [0.9, 0.8, 1.0], 1: [0.5, 0.5, 0.5]}
    for seed, values in late.items():
        d = _fake_run(runs_dir, "hermpdqn", "relay", seed, success=0.9, num_envs=32)
        evals = [(5000, 0.0), (20000, 0.0), *zip((21000, 25000, 30000), values, strict=True)]
        with (d / "metrics.jsonl").open("a") as f:
            for ep, v in evals:
                rec = {"episode": ep, "eval/success_rate_target": v}
                f.write(json.dumps({**rec, "eval/success_rate_online": 0.0}) + "\n")
    _fake_run(runs_dir, "hermpdqn", "relay", 20, success=0.1, num_envs=32)  # no target evals
    runs = agg.load_runs(runs_dir)
    text = agg._late_evaluations(runs, "relay", ("hermpdqn", "hermpdqn-bf16"))
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    assert len(rows) == 1
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    # seed 0: mean 0.9, std 0.1, lowest 0.8; seed 1: 0.5, 0, 0.5; both final scores 0.9
    assert cells == ["`hermpdqn`", "32", "2", "0.700", "0.050", "0.650", "0.900"]
    assert "no finished runs" in agg._late_evaluations(runs, "direct", ("hermpdqn",))


def test_provenance_names_the_cpu_and_its_matrix_features() -> None:
    """Timings and the rounding of a run depend on the CPU (AMX or not): the machine line says."""
    from benchmarks._results import cpu_model, provenance

    info = (
        "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8488C\n"
        "flags\t\t: fpu avx2 avx512f amx_bf16 amx_tile\nprocessor\t: 1\n"
        "model name\t: other\nflags\t\t: fpu\n"
    )
    assert cpu_model(info) == "Intel(R) Xeon(R) Platinum 8488C (amx_bf16, avx512f, avx2)"
    assert cpu_model("model name : AMD EPYC\nflags : fpu sse2\n") == "AMD EPYC"
    assert cpu_model("") == "unknown CPU"
    machine = next(x for x in provenance().splitlines() if x.startswith("- machine: "))
    assert cpu_model() in machine and "cores" in machine


def test_variant_comparison_scores_the_networks_it_is_told(tmp_path: Path) -> None:
    """An average variant's top level scores the average; paired with it by its target networks,
    a comparison must read those, and the networks table sets both side by side."""
    runs = tmp_path / "runs"
    for seed, target, average, other in ((0, 0.90, 0.95, 0.93), (1, 0.80, 0.70, 0.84)):
        d = _fake_run(runs, "hermpdqn-spc4-lrq1e-3-avg", "direct", seed, success=0.0, num_envs=32)
        ev = {"success_rate": average, "mean_reward": -30.0, "episodes": 1000}
        by = {"target": {**ev, "success_rate": target}, "average": ev, "online": ev}
        (d / "eval.json").write_text(json.dumps({**ev, "networks": "average", "by_networks": by}))
        _fake_run(runs, "hermpdqn-spc4-lrq1e-3-lrdecay", "direct", seed, success=other, num_envs=32)
    loaded = agg.load_runs(runs)
    text = agg._variant_comparison(
        loaded,
        "direct",
        "hermpdqn-spc4-lrq1e-3-avg",
        "hermpdqn-spc4-lrq1e-3-lrdecay",
        base_networks="target",
    )
    # target 0.85 ± 0.0707 vs 0.885 ± 0.0636: +0.035, both seeds better
    assert "| `hermpdqn-spc4-lrq1e-3-avg` (target): success |" in text
    assert "| 0.850 ± 0.071 (2 seeds) | 0.885 ± 0.064 (2 seeds) | +0.035 |" in text
    assert "| 2 / 0 |" in text
    plain = agg._variant_comparison(
        loaded, "direct", "hermpdqn-spc4-lrq1e-3-avg", "hermpdqn-spc4-lrq1e-3-lrdecay"
    )
    assert "| 0.825 ± 0.177 (2 seeds) | 0.885 ± 0.064 (2 seeds) | +0.060 |" in plain
    table = agg._networks_table(
        [r for r in loaded if r.label.endswith("-avg")], "target", "average"
    )
    assert "| 2 | 0.850 | 0.825 | -0.025 |" in table and "| 1 / 0 / 1 |" in table
    md = agg.results_markdown(loaded, [], tmp_path)
    assert "### Scoring the fast configurations with an average of the weights" in md


def test_pooled_table_pools_the_runs_of_several_labels(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    for label, seed, target in (("a", 0, 0.9), ("a", 1, 0.8), ("b", 0, 1.0), ("b", 1, 0.7)):
        rep.ALGO_VARIANTS.setdefault(label, ("hermpdqn", ()))
        _fake_run(runs, label, "relay", seed, success=target, online=0.5, num_envs=32)
    _fake_run(runs, "a", "relay", 20, success=0.1, online=0.5, num_envs=8)  # another width
    try:
        text = agg._pooled_table(agg.load_runs(runs), "relay", [("both", ("a", "b"), "target")])
    finally:
        del rep.ALGO_VARIANTS["a"], rep.ALGO_VARIANTS["b"]
    # 0.9, 0.8, 1.0, 0.7: mean 0.85, sample std 0.129; IQM of 4 = mean of the middle two = 0.85
    assert "| both | `a`, `b` | 4 (2 seeds) | unrecorded | 0.850 ± 0.129 | 0.850 [" in text
    assert agg._pooled_table([], "relay", [("x", ("a",), "target")]) == "(no runs to pool yet)"


def test_profile_run_applies_its_overrides(capsys) -> None:
    """--override reaches the run's config (no update before 10^6 stored transitions: zero
    gradient steps) and is named in the section's description."""
    from benchmarks import profile_run

    args = ["--episodes", "4", "--num-envs", "2", "--no-write"]
    assert profile_run.main([*args, "--override", "optim.learning_starts=1000000"]) == 0
    out = capsys.readouterr().out
    assert "`optim.learning_starts=1000000`" in out and " 0 gradient steps." in out
    assert profile_run.main(args) == 0
    assert " 0 gradient steps." not in capsys.readouterr().out


def test_variant_comparison_across_widths_pairs_seeds_of_two_widths(tmp_path: Path) -> None:
    """base_num_envs: the base group at another width, paired by seed; both widths named."""
    runs_dir = tmp_path / "runs"
    for seed, (a, b) in zip((0, 1), ((0.90, 0.95), (0.92, 0.91)), strict=True):
        _fake_run(runs_dir, "hermpdqn", "relay", seed, success=a, num_envs=32, wall_train_s=800)
        _fake_run(runs_dir, "hermpdqn", "relay", seed, success=b, num_envs=128, wall_train_s=500)
    runs = agg.load_runs(runs_dir)
    text = agg._variant_comparison(runs, "relay", "hermpdqn", "hermpdqn", 128, base_num_envs=32)
    assert "`hermpdqn, 32 envs`: success" in text and "`hermpdqn, 128 envs`: success" in text
    row = next(line for line in text.splitlines() if line.startswith("| relay, 32 / 128 envs"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "0.910 ± 0.014 (2 seeds)" and cells[2] == "0.930 ± 0.028 (2 seeds)"
    assert cells[3] == "+0.020" and cells[5] == "1 / 1" and cells[6:] == ["800", "500"]
    parts = agg._relay_speed_width_parts(runs)
    assert parts == []  # no hermpdqn-bf16-spc4-lrdecay runs at 128 envs


def test_relay_speed_width_section_pairs_128_with_32_envs(tmp_path: Path) -> None:
    runs_dir = tmp_path / "runs"
    label = "hermpdqn-bf16-spc4-lrdecay"
    for seed in (0, 1):
        sr = 0.9 + seed / 100
        _fake_run(runs_dir, label, "relay", seed, success=sr, online=0.5, num_envs=32)
        _fake_run(runs_dir, f"{label}-avg", "relay", seed, success=0.8, online=0.5, num_envs=32)
        _fake_run(runs_dir, label, "relay", seed, success=0.95, online=0.5, num_envs=128)
    parts = agg._relay_speed_width_parts(agg.load_runs(runs_dir))
    assert parts[0] == "### The relay speed configuration: 128 environments"
    first = next(line for line in parts[2].splitlines() if line.startswith("| relay, 32 / 128"))
    assert "| +0.045 |" in first and "| 2 / 0 |" in first  # 0.95 against 0.90 and 0.91
    second = next(line for line in parts[3].splitlines() if line.startswith("| relay, 32 / 128"))
    assert "| +0.150 |" in second  # 0.95 against the -avg runs' target networks (0.8)
    assert "(target)" in parts[3]


def test_profile_run_rejects_a_bad_section_tag_before_training() -> None:
    from benchmarks import profile_run

    with pytest.raises(ValueError, match="--section-tag"):
        profile_run.main(["--episodes", "1", "--section-tag", "AMD EPYC", "--no-write"])
