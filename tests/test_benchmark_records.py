"""The committed-policy manifest and the benchmarks that fill it from a sweep folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from benchmarks._results import cpu_model, record_policies, vector_tag
from benchmarks.seed_selection import section_body, seed_scores
from benchmarks.user_command import keep_policies


def _fake_sweep(root: Path, scores: dict[int, float | None]) -> Path:
    for seed, sr in scores.items():
        run = root / f"hermpdqn-relay-seed{seed}"
        run.mkdir(parents=True)
        status = "failed" if sr is None else "completed"
        job = {"status": status, "seed": seed, "algo": "hermpdqn", "task": "relay",
               "experiment": "default", "success_rate": sr}  # fmt: skip
        (run / "job.json").write_text(json.dumps(job))
        if sr is not None:
            (run / "policy.pt").write_bytes(f"policy {seed}".encode())
    return root


def test_keep_policies_copies_finished_runs_and_lists_them(tmp_path: Path) -> None:
    sweep = _fake_sweep(tmp_path / "sweep", {3: 0.9, 5: None, 7: 0.95})
    dest = tmp_path / "checkpoints"
    kept = keep_policies(sweep, "some_section", dest, commit="abc1234")
    assert [p.name for p in kept] == [
        "default-hermpdqn-relay-seed3.pt",
        "default-hermpdqn-relay-seed7.pt",
    ]
    assert (dest / "default-hermpdqn-relay-seed7.pt").read_bytes() == b"policy 7"
    manifest = json.loads((dest / "manifest.json").read_text())
    assert [(e["seed"], e["success_rate"], e["commit"], e["section"]) for e in manifest] == [
        (3, 0.9, "abc1234", "some_section"),
        (7, 0.95, "abc1234", "some_section"),
    ]


def test_record_policies_replaces_entries_by_file(tmp_path: Path) -> None:
    record_policies([{"file": "a.pt", "seed": 1}, {"file": "b.pt", "seed": 2}], tmp_path)
    record_policies([{"file": "a.pt", "seed": 9}], tmp_path)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest == [{"file": "a.pt", "seed": 9}, {"file": "b.pt", "seed": 2}]


def test_seed_selection_pools_and_judges_the_goals(tmp_path: Path) -> None:
    sweep = _fake_sweep(tmp_path / "sweep", {0: 0.96, 1: 0.97, 20: None})
    assert seed_scores(sweep) == {0: 0.96, 1: 0.97}
    body = section_body("relay", {0: 0.96, 1: 0.97}, {209453: 0.89}, None)
    assert "| tuning | 2 (missing 20, 40, 60, 80, 100) |" in body
    assert "every seed ≥ 0.9: **missed**" in body
    assert "mean ≥ 0.95: **missed**" in body  # (0.96 + 0.97 + 0.89) / 3 = 0.94
    # Only the seeds of the column's own draw count; a later draw names its own missing seeds.
    assert seed_scores(sweep, allowed=[1]) == {1: 0.97}
    body = section_body("relay", {}, {17501: 0.95}, None, draw="confirmation_2")
    assert "`confirmation_2` of benchmarks/seeds.json" in body
    assert "| confirmation | 1 (missing 196571, 526836, 530277, 608094, 637262, 765911) |" in body


def test_user_command_section_averages_how_episodes_ended_over_the_seeds(tmp_path: Path) -> None:
    """The section's rows are the sweep's own records, and its last line averages eval.json's
    failure accounting, the failures by stage included, over the seeds (a stage a seed never
    failed in counts 0 for it)."""
    from benchmarks.user_command import section_body as user_section

    sweep = tmp_path / "sweep"
    evals = {
        0: {"failure_rate": 0.10, "collision_rate": 0.0, "timeout_rate": 0.02,
            "mean_pairs_delivered": 1.8, "failures_by_stage": {"0": 0.06, "2": 0.04}},
        1: {"failure_rate": 0.20, "collision_rate": 0.0, "timeout_rate": 0.04,
            "mean_pairs_delivered": 1.6, "failures_by_stage": {"0": 0.10, "1": 0.14}},
    }  # fmt: skip
    for seed, ev in evals.items():
        run = sweep / f"hermpdqn-relay_multi-seed{seed}"
        (run / ".hydra").mkdir(parents=True)
        (run / ".hydra" / "config.yaml").write_text("{}\n")
        job = {"status": "completed", "seed": seed, "algo": "hermpdqn", "task": "relay_multi",
               "experiment": "default", "success_rate": 0.88 - 0.1 * seed, "mean_reward": -70.0,
               "wall_s": 100.0 + seed, "started_at": 0.0, "ended_at": 100.0 + seed}  # fmt: skip
        (run / "job.json").write_text(json.dumps(job))
        (run / "run.json").write_text(json.dumps({"update_path": "fused-compiled",
                                                  "matmul_precision": "float32"}))  # fmt: skip
        (run / "eval.json").write_text(json.dumps({**ev, "by_networks": {}}))
    body = user_section(sweep, "python -m hermpdqn.train env=relay_multi seed=0..1 -m", None, "")
    assert "| 0 | 0.880 | — | 100 | — |" in body and "| 1 | 0.780 | — | 101 | — |" in body
    assert "**0.830 ± 0.071**" in body  # mean and sample std of 0.88, 0.78
    assert "terminal failures 0.150, time-outs 0.030, pairs delivered per episode 1.70" in body
    assert "failed by stage 0: 0.080, 1: 0.070, 2: 0.020." in body
    assert "101 s from the first job's start to the last job's end" in body


def test_timings_name_the_cpus_fastest_product_kernels() -> None:
    """A CPU-dependent RESULTS.md section is named by the best of the CPU's product features."""
    cpuinfo = "model name\t: AMD EPYC\nflags\t\t: fpu avx2 avx512f avx512_bf16\n"
    assert vector_tag(cpuinfo) == "avx512_bf16"
    assert vector_tag("flags\t\t: fpu avx2 amx_bf16 avx512f\n") == "amx_bf16"
    assert vector_tag("flags\t\t: fpu sse2 avx2\n") == "avx2"
    assert vector_tag("flags\t\t: fpu sse2\n") == "generic"
    assert cpu_model(cpuinfo) == "AMD EPYC (avx512_bf16, avx512f, avx2)"
    with_family = "model name\t: AMD EPYC\ncpu family\t: 26\nflags\t\t: fpu avx2\n" * 2
    assert cpu_model(with_family) == "AMD EPYC, family 26 (avx2)"


def test_timings_under_an_instruction_set_cap_name_it() -> None:
    """A run with the libraries kept to AVX2 on an AVX-512 BF16 CPU is not filed as either."""
    cpuinfo = "model name\t: AMD EPYC\nflags\t\t: fpu avx2 avx512f avx512_bf16\n"
    to_avx2 = {"ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2",
               "ATEN_CPU_CAPABILITY": "avx2"}  # fmt: skip
    assert vector_tag(cpuinfo, to_avx2) == "avx2_on_avx512_bf16"
    assert cpu_model(cpuinfo, to_avx2) == (
        "AMD EPYC (avx512_bf16, avx512f, avx2), kept to avx2 by ONEDNN_MAX_CPU_ISA=AVX2, "
        "MKL_ENABLE_INSTRUCTIONS=AVX2, ATEN_CPU_CAPABILITY=avx2"
    )
    only_onednn = {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE"}
    assert vector_tag(cpuinfo, only_onednn) == "avx512f_on_avx512_bf16"
    assert vector_tag(cpuinfo, {"ONEDNN_MAX_CPU_ISA": "ALL"}) == "avx512_bf16"
    assert vector_tag(cpuinfo, {}) == "avx512_bf16"


def test_against_original_reports_medians_of_alternated_rounds() -> None:
    """Rounds of (ours, the authors') give medians, the whole-process range and the median of
    the rounds' own ratios, not the ratio of the medians."""
    from benchmarks.against_original import _median, _table

    def row(process: str, wall: float, compile_s: float | None) -> dict[str, object]:
        return {"process": process, "wall_s": wall, "train_s": wall - 5, "compile_s": compile_s,
                "success_rate": 0.9}  # fmt: skip

    ours = [row("ours, warm", w, 3.0) for w in (40.0, 80.0, 50.0)]
    theirs = [row("the authors' code", w, None) for w in (200.0, 240.0, 150.0)]
    ratios = [t["wall_s"] / o["wall_s"] for o, t in zip(ours, theirs, strict=True)]  # 5, 3, 3
    rows = [row("ours, cold", 110.0, 16.0), _median(ours, ratios), _median(theirs, [1.0] * 3)]
    cold, warm, authors = _table(rows).splitlines()[2:]
    assert cold.startswith("| ours, cold | 110.0 | 105.0 | 16.0 |") and cold.endswith("| 1.82x |")
    # the median of the rounds' ratios (3), not the ratio of the medians (200 / 50 = 4)
    assert warm.startswith("| ours, warm | 50.0 (40.0–80.0) | 45.0 | 3.0 |")
    assert warm.endswith("| 3.00x |")
    assert authors.startswith("| the authors' code | 200.0 (150.0–240.0) | 195.0 | — |")


def test_seed_selection_names_its_section_by_draw_and_tag(tmp_path: Path, monkeypatch) -> None:
    import benchmarks._results as results
    from benchmarks import seed_selection

    monkeypatch.setattr(results, "RESULTS", tmp_path / "RESULTS.md")
    sweep = _fake_sweep(tmp_path / "sweep", {0: 0.96})
    argv = ["--task", "direct", "--tuning", str(sweep), "--draw", "confirmation_2"]
    assert seed_selection.main([*argv, "--section-tag", "avx2_on_x"]) == 0
    assert seed_selection.main(["--task", "direct", "--tuning", str(sweep)]) == 0
    text = (tmp_path / "RESULTS.md").read_text()
    assert "<!-- BEGIN seed_selection_direct_confirmation_2_avx2_on_x -->" in text
    assert "## Tuning and confirmation seeds: direct (confirmation_2, avx2_on_x)" in text
    assert (
        "<!-- BEGIN seed_selection_direct -->\n## Tuning and confirmation seeds: direct\n" in text
    )


@pytest.mark.parametrize("script", ["seed_selection", "user_command", "relay_failures"])
def test_a_bad_section_tag_fails_in_one_line_before_any_work(script: str, capsys) -> None:
    import importlib

    main = importlib.import_module(f"benchmarks.{script}").main
    first = {"seed_selection": ["--task", "direct"], "user_command": ["--env", "direct"],
             "relay_failures": ["/nonexistent"]}[script]  # fmt: skip
    with pytest.raises(SystemExit) as exit_:
        main([*first, "--section-tag", "a b"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith(
        "argument --section-tag: must be letters, digits, '-', '_' or '.', got 'a b'"
    )


def test_a_sweep_is_recorded_only_under_its_runs_caps(tmp_path: Path) -> None:
    """The record names this process's CPU and caps as the runs': a sweep whose runs were kept
    to AVX2 is refused in a process without that cap, and taken in one with it (or when its
    runs are of code that did not record caps)."""
    from benchmarks.user_command import recorded_sweep

    sweep = _fake_sweep(tmp_path / "sweep", {0: 0.96})
    run = sweep / "hermpdqn-relay-seed0" / "run.json"
    run.write_text(json.dumps({"updates": 1}))
    assert recorded_sweep(str(sweep), {}) == sweep.resolve()
    run.write_text(json.dumps({"isa_caps": {"ONEDNN_MAX_CPU_ISA": "AVX2"}}))
    with pytest.raises(argparse.ArgumentTypeError, match="hermpdqn-relay-seed0 ran with caps"):
        recorded_sweep(str(sweep), {})
    assert recorded_sweep(str(sweep), {"ONEDNN_MAX_CPU_ISA": "AVX2"}) == sweep.resolve()
    with pytest.raises(argparse.ArgumentTypeError, match="MKL_ENABLE_INSTRUCTIONS"):
        recorded_sweep(
            str(sweep), {"ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"}
        )


def test_the_failure_analysis_tells_apart_runs_of_two_sweeps_with_one_name(tmp_path: Path) -> None:
    """A probe's runs beside the defaults' of the same seeds (both named ``hermpdqn-relay-seed0``)
    stay two rows: each is labelled by its sweep folder too, and a run given by its own path
    keeps its plain name where nothing else shares it."""
    from benchmarks.relay_failures import run_dirs

    for sweep in ("probe", "defaults"):
        for seed in (0, 1):
            run = tmp_path / sweep / f"hermpdqn-relay-seed{seed}"
            run.mkdir(parents=True)
            (run / "eval.json").write_text("{}")
    (tmp_path / "probe" / "unfinished").mkdir()
    found = run_dirs([tmp_path / "probe", tmp_path / "defaults" / "hermpdqn-relay-seed0"])
    assert found == {
        "probe/hermpdqn-relay-seed0": tmp_path / "probe" / "hermpdqn-relay-seed0",
        "hermpdqn-relay-seed1": tmp_path / "probe" / "hermpdqn-relay-seed1",
        "defaults/hermpdqn-relay-seed0": tmp_path / "defaults" / "hermpdqn-relay-seed0",
    }
