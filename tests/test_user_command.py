"""The user's own command: ``python -m hermpdqn.train ... seed=A..B -m`` on the defaults.

Through the real entry point: the jobs of a sweep run in parallel, W&B offline records carry the
group, run names, tags and episode-stepped metrics, and the sweep folder gets its summary; plus the
W&B mode's precedence, the missing-credentials error, ``optim.matmul_precision=auto``'s decision
and the plain progress lines off a terminal.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hermpdqn.app.factory import code_commit
from hermpdqn.app.metrics import WandbUnavailable, check_wandb_online, resolve_wandb_mode
from hermpdqn.objectives.cpuinfo import cpu_flags, cpu_vendor
from hermpdqn.objectives.mkl_dispatch import resolve_mkl_avx512
from hermpdqn.objectives.precision import resolve_matmul_library, resolve_matmul_precision
from hermpdqn.stats import iqm, mean_std
from tests.test_mkl_dispatch import HAS_CC
from tests.wandb_records import read_records

ROOT = Path(__file__).resolve().parent.parent
# The defaults' shape with a tiny budget; the update eager so that the test compiles nothing.
TINY = [
    "episodes=4",
    "eval_episodes=20",
    "eval.episodes=10",
    "eval.interval_episodes=2",
    "optim.updates_per_episode=3",
    "optim.learning_starts=32",
    "optim.batch_size=32",
    "replay.capacity=1000",
    "optim.compile_update=false",
]


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("WANDB_MODE", None)
    env.pop("WANDB_API_KEY", None)
    env.update(
        {
            "OMP_NUM_THREADS": "1",
            "WANDB_SILENT": "true",
            # Any attempt to reach a W&B server goes to a closed local port.
            "WANDB_BASE_URL": "http://127.0.0.1:9",
            "PYTHONPATH": os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]),
        }
    )
    env.update(extra)
    return env


def _key(item) -> str:
    """A W&B record item's key (W&B stores keys with a slash as a nested key)."""
    return item.key or "/".join(item.nested_key)


def _cli(*args: str, cwd: Path, env: dict[str, str], timeout: float = 300):
    return subprocess.run(
        [sys.executable, "-m", "hermpdqn.train", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_the_users_sweep_runs_in_parallel_with_wandb_groups_and_a_summary(tmp_path: Path) -> None:
    # WANDB_MODE from the environment: offline records without any logger override.
    env = _env(WANDB_MODE="offline", HOME=str(tmp_path))
    proc = _cli("env=direct", "algo=hermpdqn", "seed=0..1", "-m", *TINY, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (sweep,) = (tmp_path / "multirun").iterdir()
    runs = [sweep / f"hermpdqn-direct-seed{s}" for s in (0, 1)]
    jobs = [json.loads((r / "job.json").read_text()) for r in runs]
    assert [j["status"] for j in jobs] == ["completed", "completed"]
    # In parallel: the two jobs' wall-clock intervals overlap, each on one torch thread.
    (a, b) = jobs
    assert a["started_at"] < b["ended_at"] and b["started_at"] < a["ended_at"]
    for r in runs:
        run = json.loads((r / "run.json").read_text())
        assert run["num_envs"] == 16 and run["experiment"] == "default"
        # The draw tag defaults to the code's commit, fixed when the run started.
        assert run["draw"] == code_commit() == run["code_commit"]
        assert run["update_path"] == "fused-eager"
        assert run["matmul_precision"] in ("float32", "bfloat16_backward")
        assert run["matmul_library"] == "blas"  # the direct networks have no large product
        # auto: MKL's AVX-512 kernels where this CPU gains from them (and a C compiler builds
        # the vendor-check library), set before torch loaded in each job
        assert run["mkl_avx512"] is (resolve_mkl_avx512("auto") and HAS_CC)
        assert "1 torch thread(s)" in (r / "train.log").read_text()
    # W&B: one group per sweep and configuration, names algo-task-seed<k>, tags, every metric
    # stepped by the episode count, the final success rate in the summary.
    for seed, r in zip((0, 1), runs, strict=True):
        (offline,) = (r / "wandb").glob("offline-run-*")
        records = read_records(next(offline.glob("*.wandb")))
        (run_rec,) = [x.run for x in records if x.WhichOneof("record_type") == "run"]
        assert run_rec.run_group == f"hermpdqn-direct-{sweep.name}"
        assert run_rec.display_name == f"hermpdqn-direct-seed{seed}"
        assert set(run_rec.tags) == {
            "algo:hermpdqn",
            "task:direct",
            "experiment:default",
            f"draw:{code_commit()}",
        }
        metrics = [x.metric for x in records if x.WhichOneof("record_type") == "metric"]
        assert any(m.glob_name == "*" and m.step_metric == "episode" for m in metrics)
        history = [
            {_key(i): i.value_json for i in x.history.item}
            for x in records
            if x.WhichOneof("record_type") == "history"
        ]
        assert history and all("episode" in h for h in history)
        assert any("final/success_rate" in h for h in history)
        summary = {
            _key(i): i.value_json
            for x in records
            if x.WhichOneof("record_type") == "summary"
            for i in x.summary.update
        }
        ev = json.loads((r / "eval.json").read_text())
        assert float(summary["final/success_rate"]) == pytest.approx(ev["success_rate"])
    # The sweep summary: files and terminal, the statistics of the two seeds.
    summary = json.loads((sweep / "summary.json").read_text())
    (group,) = summary["groups"]
    scores = [json.loads((r / "eval.json").read_text())["success_rate"] for r in runs]
    assert group["seeds"] == [0, 1] and group["completed"] == 2 and not summary["failed"]
    assert group["draw"] == code_commit() and [j["draw"] for j in jobs] == [code_commit()] * 2
    assert group["success_mean"] == pytest.approx(mean_std(scores)[0])
    assert group["success_std"] == pytest.approx(mean_std(scores)[1])
    assert group["success_iqm"] == pytest.approx(iqm(scores))
    lo, hi = group["success_iqm_ci95"]
    assert min(scores) <= lo <= hi <= max(scores)
    assert group["wall_s_mean"] > 0
    assert (sweep / "summary.md").read_text() in proc.stdout


def test_a_failed_job_is_named_in_the_summary_and_fails_the_sweep(tmp_path: Path) -> None:
    proc = _cli(
        "seed=0", "replay.capacity=1000,10", "-m", *[o for o in TINY if "capacity" not in o],
        "logger=none", cwd=tmp_path, env=_env(),
    )  # fmt: skip
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    (sweep,) = (tmp_path / "multirun").iterdir()
    summary = json.loads((sweep / "summary.json").read_text())
    (failed,) = summary["failed"]
    assert "replay.capacity=10" in failed["error"] and failed["status"] == "failed"
    assert {g["completed"] for g in summary["groups"]} == {0, 1}
    assert "FAILED" in proc.stdout and "replay.capacity=10" in proc.stdout


def test_basic_launcher_runs_the_jobs_one_after_another(tmp_path: Path) -> None:
    proc = _cli(
        "seed=0..1", "-m", "hydra/launcher=basic", *TINY, "logger=none", cwd=tmp_path, env=_env()
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (sweep,) = (tmp_path / "multirun").iterdir()
    a, b = (
        json.loads((sweep / f"hermpdqn-direct-seed{s}" / "job.json").read_text()) for s in (0, 1)
    )
    assert a["ended_at"] <= b["started_at"]


@pytest.mark.parametrize(
    ("configured", "environ", "mode"),
    [
        (None, {}, "offline"),
        (None, {"WANDB_MODE": "online"}, "online"),
        (None, {"WANDB_MODE": "disabled"}, "disabled"),
        (None, {"WANDB_MODE": "dryrun"}, "offline"),
        ("offline", {"WANDB_MODE": "online"}, "offline"),  # an explicit logger.mode wins
        ("online", {"WANDB_MODE": "disabled"}, "online"),
    ],
)
def test_wandb_mode_precedence(configured: str | None, environ: dict, mode: str) -> None:
    assert resolve_wandb_mode(configured, environ) == mode


def test_a_bad_wandb_mode_in_the_environment_is_named() -> None:
    with pytest.raises(WandbUnavailable, match="WANDB_MODE='onlin'"):
        resolve_wandb_mode(None, {"WANDB_MODE": "onlin"})


def test_online_checks_credentials_then_the_server(tmp_path: Path) -> None:
    no_key = {"NETRC": str(tmp_path / "none"), "WANDB_BASE_URL": "http://127.0.0.1:9"}
    with pytest.raises(WandbUnavailable, match="wandb login"):
        check_wandb_online(no_key)
    netrc = tmp_path / "netrc"
    netrc.write_text("machine 127.0.0.1 login user password abc\n")
    t0 = time.perf_counter()
    with pytest.raises(WandbUnavailable, match="cannot reach the W&B server"):
        check_wandb_online({**no_key, "NETRC": str(netrc)})
    with pytest.raises(WandbUnavailable, match="logger.mode=offline"):
        check_wandb_online({"WANDB_API_KEY": "x", "WANDB_BASE_URL": "http://127.0.0.1:9"})
    assert time.perf_counter() - t0 < 10


@pytest.mark.parametrize(
    ("overrides", "environ"),
    [(("logger.mode=online",), {}), ((), {"WANDB_MODE": "online", "WANDB_API_KEY": "x"})],
)
def test_online_without_credentials_or_network_fails_in_one_line(
    tmp_path: Path, overrides: tuple[str, ...], environ: dict[str, str]
) -> None:
    t0 = time.perf_counter()
    proc = _cli(*overrides, *TINY, cwd=tmp_path, env=_env(HOME=str(tmp_path), **environ))
    assert proc.returncode == 2
    assert time.perf_counter() - t0 < 60  # no 100-second W&B wait
    assert "Traceback" not in proc.stderr
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert "logger.mode=offline" in line and "logger=none" in line
    assert not list(tmp_path.glob("outputs/*/*/checkpoints"))  # nothing was trained


AVX2 = "flags\t\t: fpu sse sse2 avx avx2 fma\n"
AVX512_BF16 = "flags\t\t: fpu avx2 avx512f avx512_bf16\n"
AMX = "flags\t\t: fpu avx2 avx512f amx_tile amx_bf16\n"


@pytest.mark.parametrize(
    ("cpuinfo", "device", "fused", "expected"),
    [
        (AVX2, "cpu", True, "float32"),  # bfloat16 emulated: several times slower
        (AVX512_BF16, "cpu", True, "bfloat16_backward"),
        (AMX, "cpu", True, "bfloat16_backward"),
        ("flags\t\t: avx512f avx2\n", "cpu", True, "float32"),  # AVX-512 without BF16
        (AMX, "cpu", False, "float32"),  # the autograd path has no bfloat16 products
        (AMX, "cuda", True, "float32"),
        ("", "cpu", True, "float32"),
    ],
)
def test_matmul_precision_auto_follows_the_cpu(
    cpuinfo: str, device: str, fused: bool, expected: str
) -> None:
    flags = cpu_flags(cpuinfo)
    assert resolve_matmul_precision("auto", device=device, fused=fused, flags=flags) == expected
    # Explicit values are kept as they are.
    for value in ("float32", "bfloat16", "bfloat16_backward"):
        assert resolve_matmul_precision(value, device=device, fused=fused, flags=flags) == value


def test_matmul_precision_auto_reads_this_machine() -> None:
    flags = cpu_flags()
    fast = "amx_bf16" in flags or "avx512_bf16" in flags
    assert resolve_matmul_precision("auto") == ("bfloat16_backward" if fast else "float32")


AMD, INTEL = "vendor_id\t: AuthenticAMD\n", "vendor_id\t: GenuineIntel\n"


@pytest.mark.parametrize(
    ("cpuinfo", "device", "fused", "large", "expected"),
    [
        (AMD + AVX512_BF16, "cpu", True, True, "onednn"),  # MKL runs its AVX2 kernels there
        (AMD + "flags\t\t: fpu avx2 avx512f\n", "cpu", True, True, "onednn"),
        (AMD + AVX2, "cpu", True, True, "blas"),  # no AVX-512 to gain
        (INTEL + AMX, "cpu", True, True, "blas"),  # MKL's own AVX-512 kernels
        (AMD + AVX512_BF16, "cpu", True, False, "blas"),  # the direct networks: no large product
        (AMD + AVX512_BF16, "cpu", False, True, "blas"),  # the autograd path: autograd's products
        (AMD + AVX512_BF16, "cuda", True, True, "blas"),
        ("", "cpu", True, True, "blas"),
    ],
)
def test_matmul_library_auto_follows_the_cpu(
    cpuinfo: str, device: str, fused: bool, large: bool, expected: str
) -> None:
    flags, vendor = cpu_flags(cpuinfo), cpu_vendor(cpuinfo)
    kw = {"device": device, "fused": fused, "large_products": large, "flags": flags}
    assert resolve_matmul_library("auto", vendor=vendor, **kw) == expected
    for value in ("blas", "onednn"):  # explicit values are kept as they are
        assert resolve_matmul_library(value, vendor=vendor, **kw) == value
    with pytest.raises(ValueError, match="matmul_library must be one of"):
        resolve_matmul_library("mkl")


def test_matmul_library_auto_reads_this_machine() -> None:
    amd_avx512 = cpu_vendor() == "AuthenticAMD" and "avx512f" in cpu_flags()
    assert resolve_matmul_library("auto") == ("onednn" if amd_avx512 else "blas")
    assert resolve_matmul_library("auto", large_products=False) == "blas"


def test_progress_lines_off_a_terminal(tmp_path: Path) -> None:
    proc = _cli(
        *TINY, "episodes=40", "num_envs=4", "log_interval_episodes=10", "logger=none",
        cwd=tmp_path, env=_env(),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("[hermpdqn direct s0] episode")]
    done = [int(ln.split()[4].split("/")[0]) for ln in lines]
    # One line per 10 episodes: each line is the first batch past the next multiple of 10 (the
    # 4 UAVs may finish several episodes in one batch), the last at the budget.
    assert done[-1] == 40 and len(done) == 4
    assert [d // 10 for d in done] == [1, 2, 3, 4]
    assert all("success(100)" in ln and "env steps/s" in ln and "remaining" in ln for ln in lines)
    assert all(" | eval 0." in ln or " | eval 1." in ln for ln in lines)  # evaluated every 2
    final = [ln for ln in proc.stderr.splitlines() if "final evaluation (target networks)" in ln]
    assert final and final[-1].endswith("elapsed " + final[-1].split("elapsed ")[-1])
    assert "20/20 episodes" in final[-1]


def test_matmul_precision_auto_keeps_float32_without_large_products() -> None:
    """The direct networks have no product large enough for bfloat16: auto keeps float32 there,
    even on a CPU that runs bfloat16 fast; the relay networks have them."""
    from hermpdqn.objectives.precision import has_large_products

    direct, relay = (
        has_large_products(2 * 128, [128, 64]),
        has_large_products(3 * 128, [256, 128, 64]),
    )
    assert (direct, relay) == (False, True)
    amx = cpu_flags(AMX)
    assert resolve_matmul_precision("auto", large_products=direct, flags=amx) == "float32"
    assert resolve_matmul_precision("auto", large_products=relay, flags=amx) == "bfloat16_backward"


def test_the_sweep_summary_keeps_draws_apart(tmp_path: Path) -> None:
    """Jobs that differ only in the seed form one group; another draw of the same configuration
    is a group of its own, with the statistics of its own seeds."""
    from hermpdqn.app.sweep import summarize_sweep, write_job_status
    from hermpdqn.stats import score_summary

    scores = {("a", 0): 0.9, ("a", 1): 0.8, ("a", 2): 0.95, ("b", 0): 0.5, ("b", 1): 0.7}
    for (draw, seed), success in scores.items():
        write_job_status(
            tmp_path / f"{draw}-seed{seed}",
            {"algo": "hermpdqn", "task": "direct", "experiment": "default", "seed": seed,
             "draw": draw, "status": "completed", "success_rate": success,
             "mean_reward": -30.0, "wall_s": 10.0},
        )  # fmt: skip
    groups = {g["draw"]: g for g in summarize_sweep(tmp_path)["groups"]}
    assert set(groups) == {"a", "b"}
    for draw, group in groups.items():
        mine = [v for (d, _), v in scores.items() if d == draw]
        assert group["seeds"] == list(range(len(mine)))
        assert group["success_mean"] == pytest.approx(score_summary(mine)["mean"])
        assert group["success_iqm_ci95"] == score_summary(mine)["iqm_ci95"]
        assert group["group"].endswith(f"draw={draw}")
