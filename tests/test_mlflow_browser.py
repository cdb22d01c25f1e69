"""scripts/mlflow_browser_check.py against a small tracking database, in headless Chromium.

The database is what one pipeline run logs, made by the stages' own logging code: a train run
with the agent registered as ``floodrl-agent`` and an evaluate run with one run per method.
Skips where Chromium, its driver or Selenium is absent (``apt-get install -y chromium
chromium-driver``, ``pip install selenium``).
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from stable_baselines3 import PPO

from floodrl.config import Params
from floodrl.experiment.evaluate import _log_methods, method_metrics
from floodrl.experiment.served_agent import log_agent_model
from floodrl.experiment.stats import paired_differences, summarize
from floodrl.experiment.tracking import PIPELINE_RUN_ENV, stage_run
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim.fixtures import make_tile
from floodrl.sim.vec_env import BatchedFleetVecEnv

REPO = Path(__file__).resolve().parents[1]
CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")

pytestmark = [
    pytest.mark.skipif(CHROMIUM is None or DRIVER is None,
                       reason="no chromium / chromedriver (apt-get install -y chromium "
                              "chromium-driver)"),
    pytest.mark.skipif(importlib.util.find_spec("selenium") is None,
                       reason="selenium not installed (pip install selenium)"),
]


def _episodes(methods: tuple[str, ...]) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = [{"method": m, "tile_id": f"t{t}", "tile_class": "important", "seed": s,
             "coverage": 0.6 + 0.05 * k + 0.01 * rng.random(),
             "discovery": 0.5 + 0.1 * k + 0.02 * rng.random(), "crash_rate": 0.0,
             "crashed": False}
            for k, m in enumerate(methods) for t in range(2) for s in range(3)]
    return pd.DataFrame(rows)


@pytest.mark.slow
def test_the_ui_shows_runs_method_comparison_and_model(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
    monkeypatch.setenv(PIPELINE_RUN_ENV, "browser-check")
    monkeypatch.setenv("DVC_EXP_NAME", "tiny-exp")
    params = Params()
    tiles = [make_tile("village", 300, 5)]
    venv = BatchedFleetVecEnv(tiles, 2, fleet=params.fleet, seed=0)
    model = PPO(FleetPolicy, venv, n_steps=8, batch_size=16, n_epochs=1, seed=3,
                policy_kwargs=policy_kwargs("fast"), device="cpu")
    model.learn(16)
    model.save(tmp_path / "agent.zip")
    with stage_run("train", {"reward": {"crash": 500.0}}, tmp_path, "synthetic"):
        log_agent_model(tmp_path / "agent.zip", params, tiles, tmp_path)
    episodes = _episodes(("agent", "lawnmower", "greedy_planner"))
    summary = summarize(episodes, metrics=("coverage", "discovery", "crash_rate"),
                        groups=("all",))
    paired = paired_differences(episodes, "lawnmower", metrics=("discovery",), groups=("all",))
    with stage_run("evaluate", {"reward": {"crash": 500.0}}, tmp_path, "synthetic"):
        _log_methods(method_metrics(summary, paired, {}), episodes)
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import mlflow_browser_check as browser_check  # the script, not a package module
    finally:
        sys.path.pop(0)
    assert CHROMIUM is not None and DRIVER is not None
    seen = browser_check.check(tmp_path / "mlflow.db", tmp_path / "reports", CHROMIUM, DRIVER)
    assert seen["methods"] == ["agent", "greedy_planner", "lawnmower"]
    assert seen["pipeline_run"] == "tiny-exp"
    for shot in seen["screenshots"]:
        assert Path(shot).stat().st_size > 10_000, shot
