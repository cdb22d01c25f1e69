"""The headline metrics: a few numbers that say what they are, derived from the detail."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml

from floodrl import paths
from floodrl.experiment.headline import headline
from floodrl.experiment.stats import paired_differences, summarize

REPO = Path(__file__).resolve().parents[2]


def _episodes(methods: dict[str, float], n: int = 12, seed: int = 0) -> pd.DataFrame:
    """``n`` paired episodes per method; discovery ≈ the given level plus shared tile noise."""
    rng = np.random.default_rng(seed)
    tile_noise = rng.normal(0, 0.1, n)
    rows = []
    for method, level in methods.items():
        for i in range(n):
            rows.append({"method": method, "tile_id": f"t{i % 4}", "seed": i,
                         "tile_class": "important" if i % 2 else "empty",
                         "discovery": level + tile_noise[i] + rng.normal(0, 0.01),
                         "coverage": 0.5 + level / 10, "crashed": i == 0 and method == "agent",
                         "survival_steps": 57.0, "flood_discovery": level,
                         "separation_mean_m": 300.0, "separation_min_m": 100.0})
    return pd.DataFrame(rows)


def _numbers(tree: Any) -> list[float]:
    if isinstance(tree, dict):
        return [x for v in tree.values() for x in _numbers(v)]
    return [tree] if isinstance(tree, int | float) and not isinstance(tree, bool) else []


def test_headline_keys_values_and_best_baseline() -> None:
    episodes = _episodes({"agent": 0.8, "lawnmower": 0.6, "fixed_pattern": 0.55,
                          "greedy_planner": 0.75})
    summary = summarize(episodes)
    out = headline(summary, episodes, 0.95)
    # Grouped by metric, discovery leftmost in ``dvc exp show``, and within it the agent, the
    # Lawnmower and the gain with its interval first.
    assert list(out) == ["discovery", "coverage", "crash_rate", "best_baseline"]
    assert list(out["discovery"]) == ["agent", "lawnmower", "gain", "gain_ci95", "best_baseline",
                                      "gain_vs_best", "gain_vs_best_ci95"]
    assert list(out["coverage"]) == ["agent", "lawnmower", "gain", "gain_ci95", "best_baseline"]
    assert list(out["crash_rate"]) == ["agent", "lawnmower", "best_baseline"]
    assert out["best_baseline"] == "greedy_planner"
    assert len(_numbers(out)) == 15
    paired = paired_differences(episodes, "lawnmower")["all"]["agent"]["discovery"]
    assert out["discovery"]["gain"] == pytest.approx(paired["mean"], abs=1e-4)
    assert out["discovery"]["gain_ci95"] == pytest.approx(paired["ci95"], abs=1e-4)
    assert out["discovery"]["gain_vs_best"] == pytest.approx(0.05, abs=0.01)
    assert out["discovery"]["best_baseline"] == pytest.approx(
        summary["all"]["greedy_planner"]["discovery"]["mean"], abs=1e-4)
    assert out["crash_rate"]["agent"] == pytest.approx(1 / 12, abs=1e-4)
    assert out["discovery"]["lawnmower"] == pytest.approx(
        summary["all"]["lawnmower"]["discovery"]["mean"], abs=1e-4)
    # Paired: the shared tile noise cancels, so the gain's interval is far narrower than the
    # unpaired intervals of the absolute scores.
    assert out["discovery"]["gain_ci95"] < 0.5 * summary["all"]["agent"]["discovery"]["ci95"]


def test_headline_keys_fit_the_first_screen_of_dvc_exp_show() -> None:
    """At 120 columns the pager's first screen holds the discovery of the agent and the
    Lawnmower and the gain with its interval: ``dvc exp show`` gives each column its key's
    width plus 2 of padding, after ``Experiment`` (an experiment row is about 24 characters
    wide: ``├── 1a2b3c4 [bushy-pail]``) and ``Created`` (``Dec 21, 2026``)."""
    episodes = _episodes({"agent": 0.8, "lawnmower": 0.6, "greedy_planner": 0.75})
    out = headline(summarize(episodes), episodes, 0.95)
    first = [f"discovery.{key}" for key in ("agent", "lawnmower", "gain", "gain_ci95")]
    assert [f"discovery.{key}" for key in out["discovery"]][:4] == first
    assert 24 + 2 + len("Dec 21, 2026") + 2 + sum(len(key) + 2 for key in first) <= 120


def test_headline_without_baselines_and_with_nan() -> None:
    episodes = _episodes({"agent": 0.8, "lawnmower": 0.6})
    episodes["coverage"] = np.nan  # no samples: null in JSON, not NaN
    out = headline(summarize(episodes), episodes, 0.9)
    assert list(out) == ["discovery", "coverage", "crash_rate"]
    assert list(out["discovery"]) == ["agent", "lawnmower", "gain", "gain_ci95"]
    assert out["coverage"]["agent"] is None and out["coverage"]["gain"] is None
    json.dumps(out, allow_nan=False)


def test_headline_needs_agent_and_lawnmower() -> None:
    episodes = _episodes({"agent": 0.8, "greedy_planner": 0.6})
    with pytest.raises(ValueError, match="no 'all' results of 'lawnmower'"):
        headline(summarize(episodes), episodes, 0.95)


def test_dvc_declares_only_the_headline_as_metrics() -> None:
    spec = yaml.safe_load((REPO / "dvc.yaml").read_text())
    assert spec["metrics"] == [paths.HEADLINE.as_posix()]
    for stage in spec["stages"].values():
        assert "metrics" not in stage


def test_committed_headline_is_derived_from_the_committed_reports() -> None:
    """``dvc metrics show`` works on a fresh clone: the headline matches the detail."""
    if not (REPO / paths.HEADLINE).is_file():
        pytest.skip(f"{paths.HEADLINE}: not committed")
    committed = json.loads((REPO / paths.HEADLINE).read_text())
    summary = json.loads((REPO / paths.METRICS).read_text(), parse_constant=lambda _: math.nan)
    episodes = pd.read_csv(REPO / paths.EPISODES)
    confidence = yaml.safe_load((REPO / "params.yaml").read_text())["evaluate"]["confidence"]
    assert committed == headline(summary, episodes, confidence)
    assert len(_numbers(committed)) <= 40
