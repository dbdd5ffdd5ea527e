"""The compiled update with MKL's own choice of kernels against its AVX-512 kernels (``mkl_avx512``).

The choice is made once per process, before torch loads (hermpdqn/objectives/mkl_dispatch.py),
so each measurement is a child process of this script: ``off`` and ``on`` alternate, round after
round, at one thread (a sweep's jobs) and at two (a single run), and each cell is the median over
the rounds. Each child times the fused compiled update, four steps per call, batch 128, of the
direct and relay networks (multi-pass) in each ``VARIANTS`` pair of ``matmul_precision`` and
``matmul_library``, interleaved. Run: ``python -m benchmarks.mkl_avx512 [--rounds N]``; writes
its RESULTS.md section.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = (("direct", "float32", "blas"), ("relay", "float32", "blas"), ("relay", "float32", "onednn"),
            ("relay", "bfloat16_backward", "blas"), ("relay", "bfloat16_backward", "onednn"))  # fmt: skip


def child(mkl: str, threads: int) -> dict[str, float]:
    """ms per gradient step of each variant, in this process (``mkl`` on: MKL's AVX-512 kernels)."""
    from hermpdqn.objectives.mkl_dispatch import enable_mkl_avx512

    if mkl == "on" and (why := enable_mkl_avx512()) is not None:
        raise SystemExit(f"error: MKL's AVX-512 kernels cannot be enabled: {why}")
    import torch

    from benchmarks.update_throughput import SETUPS, make_batch, make_updater, timeit_many

    torch.set_num_threads(threads)
    fns = []
    for task, precision, library in VARIANTS:
        cfg = SETUPS[task]
        u = make_updater(task, "multipass", compile_step=True, steps_per_call=4,
                         matmul_precision=precision, matmul_library=library)  # fmt: skip
        batch = make_batch(128, cfg["obs_dim"], len(cfg["slots"]))
        fns.append(lambda u=u, b=batch: u.step_many([b] * 4))
        fns[-1]()  # compiles
    times = timeit_many(fns, 100, 5)
    return {"/".join(v): t / 4 * 1e3 for v, t in zip(VARIANTS, times, strict=True)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--section-tag", default="", help="section name suffix (another CPU)")
    parser.add_argument("--child", nargs=2, metavar=("MKL", "THREADS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        json.dump(child(args.child[0], int(args.child[1])), sys.stdout)
        return
    from benchmarks._results import check_section_tag, cpu_model, update_section

    try:
        check_section_tag(args.section_tag or None)
    except ValueError as err:  # one line, no traceback
        parser.error(str(err))
    runs: dict[tuple[str, int], list[dict[str, float]]] = {}
    for r in range(args.rounds):
        for threads in (1, 2):
            for mkl in ("off", "on"):
                out = subprocess.run(
                    [sys.executable, "-m", "benchmarks.mkl_avx512", "--child", mkl, str(threads)],
                    cwd=ROOT, capture_output=True, text=True, check=True,
                ).stdout  # fmt: skip
                runs.setdefault((mkl, threads), []).append(json.loads(out))
                print(f"round {r + 1}, {threads} thread(s), mkl_avx512 {mkl}: {out}", flush=True)
    cpu = cpu_model()
    lines = [
        f"On {cpu}: ms per gradient step of the compiled fused update (4 steps per call, batch "
        "128, multi-pass Q-network), MKL's own choice of kernels (`mkl_avx512=false`) against "
        "its AVX-512 kernels (`mkl_avx512=true`), each in its own process (the choice is made "
        f"before torch loads), alternating over {args.rounds} round(s); medians over the rounds.",
        "",
        "| networks | matmul_precision | matmul_library | threads | MKL's own kernels (ms) "
        "| MKL's AVX-512 kernels (ms) | AVX-512 / own |",
        "|---|---|---|---|---|---|---|",
    ]
    for threads in (1, 2):
        for variant in VARIANTS:
            key = "/".join(variant)
            off, on = (statistics.median(x[key] for x in runs[(m, threads)]) for m in ("off", "on"))
            lines.append(
                f"| {' | '.join(variant)} | {threads} | {off:.3f} | {on:.3f} | {on / off:.2f}x |"
            )
    body = "\n".join(lines)
    print(body)
    tag = args.section_tag
    title = "MKL's AVX-512 kernels on the update" + (f" ({tag})" if tag else "")
    update_section("mkl_avx512" + (f"_{tag}" if tag else ""), title, body)


if __name__ == "__main__":
    main()
