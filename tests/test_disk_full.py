"""A full disk or an unwritable run directory: one line naming the path and the OS error, a
non-zero exit, and the previous checkpoint intact."""

from __future__ import annotations

import subprocess
from pathlib import Path

from tests.cli import TINY, run_cli, train_in_process

# Loaded at interpreter start-up (sitecustomize): torch.save fails as a full disk does.
ENOSPC_HOOK = """
import errno, os
if os.environ.get("HERMPDQN_TEST_ENOSPC"):
    import torch
    def _full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    torch.save = _full
"""


def _cli(*args: str, cwd: Path, **env: str) -> subprocess.CompletedProcess[str]:
    return run_cli("hermpdqn.train", *args, cwd=cwd, paths=(cwd / "hook",), **env)


def test_a_full_disk_gives_one_line_and_keeps_the_previous_checkpoint(tmp_path: Path) -> None:
    from hermpdqn.app.checkpoint import load_checkpoint

    (tmp_path / "hook").mkdir()
    (tmp_path / "hook" / "sitecustomize.py").write_text(ENOSPC_HOOK)
    run_dir = tmp_path / "run"
    train_in_process(run_dir, *TINY)
    before = (run_dir / "checkpoints" / "last.pt").read_bytes()
    proc = _cli(
        *TINY, "episodes=8", f"hydra.run.dir={run_dir}", cwd=tmp_path, HERMPDQN_TEST_ENOSPC="1"
    )
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert "last.pt" in line and "No space left on device" in line
    assert (run_dir / "checkpoints" / "last.pt").read_bytes() == before
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["counters"]["episodes"] == 4
    assert not list((run_dir / "checkpoints").glob(".*tmp"))


def test_a_run_directory_that_cannot_be_created_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "hook").mkdir()
    (tmp_path / "afile").write_text("")
    proc = _cli(*TINY, f"hydra.run.dir={tmp_path}/afile/run", cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "is a file, not a directory" in proc.stderr
