"""Files that are not what they claim, through train (resume=) and evaluate alike: each gives
exit 1, one line naming the file and what is wrong, no traceback, and nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest

from hermpdqn.app.checkpoint import load_checkpoint, save_checkpoint
from tests.cli import ROOT, TINY, run_cli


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


def _one_error_line(stderr: str, path: Path, says: str, kind: str) -> None:
    assert "Traceback" not in stderr, kind
    (line,) = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
    assert path.name in line and says in line, (kind, line)


def test_bad_checkpoints_given_to_resume_give_one_line(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The first kind through the real CLI; every kind through the function the CLI runs
    (hermpdqn.train's task body, which maps the error to its exit status and one line)."""
    from hydra import compose, initialize_config_dir

    from hermpdqn.app.config import register_configs
    from hermpdqn.train import _train

    cases = _variants(run_dir, tmp_path)
    cases["a policy.pt"] = (run_dir / "policy.pt", "is a policy file (networks only)")
    kind, (path, says) = next(iter(cases.items()))
    proc = run_cli(
        "hermpdqn.train", f"resume={path}", "logger=none",
        f"hydra.run.dir={tmp_path}/new-cli", cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 1, (kind, proc.stderr[-1500:])
    _one_error_line(proc.stderr, path, says, kind)
    assert not (tmp_path / "new-cli" / "metrics.jsonl").exists()
    register_configs()
    for kind, (path, says) in cases.items():
        overrides = [f"resume={path}", "logger=none"]
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose("config", overrides=overrides)
        new = tmp_path / f"new-{path.stem}"
        capsys.readouterr()
        assert _train(cfg, str(new), None, overrides) == (1, None), kind
        _one_error_line(capsys.readouterr().err, path, says, kind)
        assert not (new / "metrics.jsonl").exists(), kind


def test_bad_checkpoints_given_to_evaluate_give_one_line(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hermpdqn.evaluate import EvaluateArgs, run

    for i, (kind, (path, says)) in enumerate(_variants(run_dir, tmp_path).items()):
        if kind == "missing keys":
            says = "does not fit its own config"
        if i == 0:  # the real CLI once
            proc = run_cli("hermpdqn.evaluate", f"checkpoint={path}", "episodes=5", cwd=tmp_path)
            assert proc.returncode == 1, (kind, proc.stderr[-1500:])
            _one_error_line(proc.stderr, path, says, kind)
        capsys.readouterr()
        assert run(EvaluateArgs(checkpoint=str(path), episodes=5)) == 1, kind
        _one_error_line(capsys.readouterr().err, path, says, kind)
