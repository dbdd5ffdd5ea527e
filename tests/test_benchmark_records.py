"""The committed-policy manifest and the benchmarks that fill it from a sweep folder."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks._results import record_policies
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
