"""The gain decomposition on hand-made episode tables."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from floodrl.experiment.decomposition import decompose, markdown_table


def _rows(method: str, discovery: list[float], cross: list[float]) -> list[dict[str, object]]:
    # Two tiles × two seeds, in that order.
    keys = [("a", 0), ("a", 1), ("b", 0), ("b", 1)]
    return [{"method": method, "tile_id": t, "seed": s, "discovery": d,
             "cross_tile_discovery": x}
            for (t, s), d, x in zip(keys, discovery, cross, strict=True)]


def test_gain_splits_exactly_into_path_fit_and_adaptation() -> None:
    frame = pd.DataFrame(
        _rows("lawnmower", [0.5, 0.5, 0.6, 0.6], [0.55, 0.55, 0.5, 0.5])
        + _rows("agent", [0.8, 0.7, 0.95, 0.85], [0.6, 0.6, 0.55, 0.55])
        + _rows("fixed_pattern", [0.6, 0.6, 0.6, 0.6], [0.6, 0.6, 0.6, 0.6]))
    out = decompose(frame)
    gain = out["agent/gain"]["mean"]
    fit = out["agent/path_fit"]["mean"]
    adapt = out["agent/adaptation_gain"]["mean"]
    assert gain == pytest.approx(0.275)
    assert fit == pytest.approx(0.05)
    assert gain == pytest.approx(fit + adapt)
    assert out["agent/gain"]["n_tiles"] == 2 and out["agent/gain"]["n_episodes"] == 4
    # The tile interval has one degree of freedom here: far wider than the episode interval.
    assert out["agent/gain"]["ci95_tile"] > out["agent/gain"]["ci95_episode"]
    assert out["fixed_pattern/gain"]["mean"] == pytest.approx(0.05)
    assert "greedy_planner/gain" not in out
    table = markdown_table(out, "synthetic")
    assert "| `agent` | gain over the Lawnmower | +27.5 |" in table


def test_tiles_without_targets_are_left_out() -> None:
    frame = pd.DataFrame(
        _rows("lawnmower", [0.5, 0.5, math.nan, math.nan], [0.5, 0.5, 0.6, 0.6])
        + _rows("agent", [0.7, 0.7, math.nan, math.nan], [0.5, 0.5, 0.9, 0.9]))
    out = decompose(frame)
    assert out["agent/gain"]["n_tiles"] == 1
    assert out["agent/path_fit"]["n_tiles"] == 1  # tile b has no targets of its own
    assert out["agent/path_fit"]["mean"] == pytest.approx(0.0)
    assert math.isnan(out["agent/gain"]["ci95_tile"])
    assert "n/a" in markdown_table(out)


def test_missing_method_is_named() -> None:
    frame = pd.DataFrame(_rows("lawnmower", [0.5] * 4, [0.5] * 4))
    with pytest.raises(ValueError, match="'agent'"):
        decompose(frame)
