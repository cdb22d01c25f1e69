"""Smoke test of ``benchmarks/train_memory.py`` (a quick run on a few tiles, not the figure)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_train_memory_measures_both_counts_in_this_checkout(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "train_memory.py"), "--tiles", "4",
         "--reference", "2", "--damaged-share", "0.5", "--quick", "--workdir", str(tmp_path)],
        capture_output=True, text=True, timeout=900, check=False,
        env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"train peak RSS GB at 4 tiles: \d+\.\d\d", lines[-1])
    runs = [line for line in lines if "training tiles (" in line]
    assert len(runs) == 2 and runs[0].startswith("2 training tiles (1 with damage")
    assert runs[1].startswith("4 training tiles (2 with damage") and "4 tile reads" in runs[1]
    assert "beside 2 tiles" in proc.stdout and "PPO rollout + update" in proc.stdout
    assert list(tmp_path.iterdir()) == []  # the stores are removed after each count
