"""Means with Student-t intervals and the metrics.json summary."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from floodrl.experiment.stats import (
    GROUPS,
    REQUIRED_METRICS,
    mean_ci,
    mean_ci_curve,
    summarize,
)


def test_mean_ci_matches_the_t_interval() -> None:
    x = np.array([0.2, 0.4, 0.5, 0.9, 0.6])
    mean, half = mean_ci(x)
    lo, hi = stats.t.interval(0.95, df=len(x) - 1, loc=x.mean(), scale=stats.sem(x))
    assert mean == pytest.approx(x.mean())
    assert half == pytest.approx((hi - lo) / 2)
    assert mean_ci(x, 0.99)[1] > half


def test_mean_ci_edge_cases() -> None:
    assert math.isnan(mean_ci([])[0])
    assert math.isnan(mean_ci([math.nan, math.nan])[0])
    mean, half = mean_ci([0.3])
    assert mean == 0.3 and math.isnan(half)
    assert mean_ci([0.5, 0.5, 0.5]) == (0.5, 0.0)
    assert mean_ci([1.0, math.nan, 3.0])[0] == 2.0  # NaN (no target on the tile) is left out
    with pytest.raises(ValueError, match="confidence"):
        mean_ci([1.0, 2.0], confidence=1.5)


def test_mean_ci_curve() -> None:
    curves = np.array([[0.0, 0.5, 1.0], [0.0, 0.3, 0.8]])
    mean, half = mean_ci_curve(curves)
    np.testing.assert_allclose(mean, [0.0, 0.4, 0.9])
    assert half[0] == 0.0 and half[1] > 0
    with pytest.raises(ValueError, match="n_episodes"):
        mean_ci_curve(np.zeros(3))


def _episodes() -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = []
    for method in ("agent", "lawnmower"):
        for tile, klass in (("a", "important"), ("b", "empty")):
            for seed in range(5):
                rows.append({
                    "method": method, "tile_id": tile, "tile_class": klass, "seed": seed,
                    "coverage": rng.uniform(0.5, 0.7),
                    "discovery": rng.uniform(0.4, 0.9) if klass == "important" else math.nan,
                    "flood_discovery": math.nan, "survival_steps": 57.0,
                    "crashed": seed == 0 and method == "agent",
                    "separation_mean_m": 250.0, "separation_min_m": 150.0,
                })
    return pd.DataFrame(rows)


def test_summarize_has_the_metrics_json_shape() -> None:
    summary = summarize(_episodes())
    assert set(summary) == set(GROUPS)
    for group in GROUPS:
        assert set(summary[group]) == {"agent", "lawnmower"}
        for method in ("agent", "lawnmower"):
            assert set(summary[group][method]) == set(REQUIRED_METRICS)
            for value in summary[group][method].values():
                assert set(value) == {"mean", "ci95"}
    assert summary["all"]["agent"]["crash_rate"]["mean"] == pytest.approx(0.2)
    assert summary["all"]["lawnmower"]["crash_rate"]["mean"] == 0.0
    assert summary["important"]["agent"]["crash_rate"]["mean"] == pytest.approx(0.2)
    assert math.isnan(summary["empty"]["agent"]["discovery"]["mean"])
    assert math.isnan(summary["all"]["agent"]["flood_discovery"]["mean"])


def test_summarize_refuses_a_table_without_a_metric() -> None:
    with pytest.raises(ValueError, match="coverage"):
        summarize(_episodes().drop(columns="coverage"))


def test_paired_differences_pair_by_tile_and_seed() -> None:
    from floodrl.experiment.stats import paired_differences

    episodes = _episodes()
    agent = episodes["method"] == "agent"
    lawn = episodes[episodes["method"] == "lawnmower"].set_index(["tile_id", "seed"])
    # Make the agent exactly 0.1 better in coverage on every (tile, seed).
    episodes.loc[agent, "coverage"] = [lawn.loc[(t, s), "coverage"] + 0.1 for t, s in
                                       zip(episodes.loc[agent, "tile_id"],
                                           episodes.loc[agent, "seed"], strict=True)]
    paired = paired_differences(episodes)
    assert set(paired) == set(GROUPS)
    assert set(paired["all"]) == {"agent"}
    cov = paired["all"]["agent"]["coverage"]
    assert cov["mean"] == pytest.approx(0.1) and cov["ci95"] == pytest.approx(0.0, abs=1e-12)
    assert cov["n"] == 10
    assert paired["empty"]["agent"]["discovery"]["n"] == 0
    with pytest.raises(ValueError, match="reference"):
        paired_differences(episodes[episodes["method"] == "agent"])
