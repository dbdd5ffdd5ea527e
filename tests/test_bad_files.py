"""Files that are not what they claim, through train (resume=) and evaluate alike: each gives
exit 1, one line naming the file and what is wrong, no traceback, and nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest

from hermpdqn.app.checkpoint import load_checkpoint, save_checkpoint
from tests.cli import TINY, run_cli


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("bad")
    assert run_cli("hermpdqn.train", *TINY, f"hydra.run.dir={root}/run", cwd=root).returncode == 0
    return root / "run"


def _variants(run_dir: Path, out: Path) -> dict[str, tuple[Path, str]]:
    """Bad file kind -> (file, what its error line must say)."""
    ckpt = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    strip = {k: v for k, v in ckpt.items() if k not in ("format", "format_version")}
    missing = {k: v for k, v in strip.items() if k != "agent"}
    other_task = dict(strip)
    other_task["config"] = {
        **strip["config"],
        "agent": {**strip["config"]["agent"], "hidden_sizes": [32]},
    }
    files = {
        "missing keys": (save_checkpoint(missing, out / "missing.pt"), "lacks agent"),
        "networks of another shape": (
            save_checkpoint(other_task, out / "other.pt"),
            "does not fit its own config",
        ),
        "truncated": (out / "truncated.pt", "truncated or corrupted"),
    }
    data = (run_dir / "checkpoints" / "last.pt").read_bytes()
    (out / "truncated.pt").write_bytes(data[: len(data) // 3])
    return files


def test_bad_checkpoints_given_to_resume_give_one_line(run_dir: Path, tmp_path: Path) -> None:
    cases = _variants(run_dir, tmp_path)
    cases["a policy.pt"] = (run_dir / "policy.pt", "is a policy file (networks only)")
    for kind, (path, says) in cases.items():
        proc = run_cli(
            "hermpdqn.train",
            f"resume={path}",
            "logger=none",
            f"hydra.run.dir={tmp_path}/new-{path.stem}",
            cwd=tmp_path,
        )
        assert proc.returncode == 1, (kind, proc.stderr[-1500:])
        assert "Traceback" not in proc.stderr, kind
        (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
        assert path.name in line and says in line, (kind, line)
        assert not (tmp_path / f"new-{path.stem}" / "metrics.jsonl").exists(), kind


def test_bad_checkpoints_given_to_evaluate_give_one_line(run_dir: Path, tmp_path: Path) -> None:
    for kind, (path, says) in _variants(run_dir, tmp_path).items():
        if kind == "missing keys":
            says = "does not fit its own config"
        proc = run_cli("hermpdqn.evaluate", f"checkpoint={path}", "episodes=5", cwd=tmp_path)
        assert proc.returncode == 1, (kind, proc.stderr[-1500:])
        assert "Traceback" not in proc.stderr, kind
        (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
        assert path.name in line and says in line, (kind, line)
