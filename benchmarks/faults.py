"""Fault injection through the real entry point: kills, signals in every phase, bad input.

Each case, and what it must show, is described in the harness, ``tests/fault_injection.py``,
which the test suite shares.

Run: ``python benchmarks/faults.py [--kills 9] [--seed 0]``; writes the ``faults`` section of
RESULTS.md. The test suite runs a few cases of each kind (tests/test_faults.py).
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import signal
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.fault_injection import (  # noqa: E402
    PHASES,
    bad_input_cases,
    kill_case,
    run_straight,
    signal_case,
)


# --------------------------------------------------------------------------------- reporting
def section_body(report: dict[str, Any]) -> str:
    kills, sigs, bad = report["kills"], report["signals"], report["bad_inputs"]
    survived = [k for k in kills if k["finished"] and k["equal_to_straight"]]
    in_write = [k for k in kills if k["in_write"]]
    lines = [
        f"Straight run: {report['straight_s']:.1f} s. Every case re-runs the command into the "
        "same folder and compares its metrics (wall-clock fields aside) and eval.json with the "
        "straight run's.",
        "",
        f"**Kills:** {len(survived)} of {len(kills)} SIGKILLs resumed to the straight run's "
        f"records ({len(in_write)} inside a checkpoint write); checkpoints that failed to load: "
        f"{sum(k['checkpoint_loads'] is False for k in kills)}; temporary files left by a kill "
        f"and removed at resume: {sum(k['temp_files_left'] for k in kills)}; records lost: "
        f"{len(kills) - len(survived)} runs.",
        "",
        "| phase | signal | exit (expected) | reaction (s) | traceback | resumed equal |",
        "|---|---|---|---|---|---|",
    ]
    for s in sigs:
        lines.append(
            f"| {s['phase']} | {s['signal']} | {s['exit_code']} ({s['expected_exit']}) "
            f"| {s['reaction_s']:.1f} | {'yes' if s['traceback'] else 'no'} "
            f"| {'yes' if s['finished'] and s['equal_to_straight'] else 'NO'} |"
        )
    ok = sum(s["exit_code"] == s["expected_exit"] and not s["traceback"] and s["finished"]
             and s["equal_to_straight"] for s in sigs)  # fmt: skip
    lines += [
        "",
        f"**Signals:** {ok} of {len(sigs)} cases exited 128 + signal without a traceback and "
        "resumed to the straight run's records (the phase is held 2 s: the reaction includes "
        "what is left of it).",
        "",
        f"**Bad input:** {sum(b['clear'] for b in bad)} of {len(bad)} bad values and files gave "
        "a non-zero exit with one error line, no traceback and no run records.",
    ]
    unclear = [b for b in bad if not b["clear"]]
    for b in unclear:
        lines.append(f"- not clear: `{b['input']}` (exit {b['exit_code']}): {b['message'][:160]}")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=9)
    p.add_argument("--seed", type=int, default=0, help="seed of the kill times")
    p.add_argument("--out", type=Path, help="also write the raw cases as JSON here")
    args = p.parse_args(argv)
    rng = random.Random(args.seed)
    scratch = Path(tempfile.mkdtemp(prefix="hermpdqn-faults-"))
    try:
        straight_s, straight = run_straight(scratch / "straight")
        kills = [
            kill_case(scratch / f"kill{i}", rng.uniform(2.0, straight_s), i % 3 == 0, straight)
            for i in range(args.kills)
        ]
        sigs = [
            signal_case(scratch / f"sig-{n}-{sig.name}", phase, sig, straight)
            for n, phase in enumerate(PHASES)
            for sig in (signal.SIGINT, signal.SIGTERM)
        ]
        report = {
            "straight_s": straight_s,
            "kills": kills,
            "signals": sigs,
            "bad_inputs": bad_input_cases(scratch),
        }
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))
    from benchmarks._results import update_section

    body = section_body(report)
    update_section("faults", "Fault injection: kills, signals per phase, bad input", body)
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
