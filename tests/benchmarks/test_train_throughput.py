"""Smoke test of ``benchmarks/train_throughput.py`` (a run of a few rollouts, not a timing)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_train_throughput_runs_and_the_default_matches_the_old_loop() -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "train_throughput.py"), "--rounds", "1",
         "--n-steps", "8", "--tiles", "2", "--no-reference", "--check"],
        capture_output=True, text=True, timeout=600, check=False,
        env=os.environ | {"PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert re.fullmatch(r"train decisions/s: \d+", lines[-1])
    checks = [line for line in lines if line.startswith("check:")]
    assert len(checks) == 3
    old = next(line for line in checks if line.startswith("check: old_default:"))
    assert "bit for bit True" in old
    assert any(line.startswith("default / old default: x") for line in lines)
