"""Baselines end to end: fit on training tiles, fly beside other methods, adaptation columns."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from floodrl.config import (
    Baselines,
    FixedPattern,
    Fleet,
    Params,
    PriorLawnmower,
    PriorMap,
    Sensor,
)
from floodrl.experiment.baselines import (
    BASELINE_COLUMNS,
    BaselineArtifacts,
    evaluate_baselines,
    fit_baselines,
)
from floodrl.experiment.methods import PriorMaps, baseline_methods
from floodrl.planners import LawnmowerPlanner
from floodrl.sim import FleetCoverageEnv, make_tile

PARAMS = dataclasses.replace(
    Params(),
    baselines=Baselines(
        prior=PriorMap(samples_per_stratum=300, max_iter=30),
        fixed_pattern=FixedPattern(iterations=3, population=12, noise_samples=2,
                                   library_size=3, layout_offsets=1),
        prior_lawnmower=PriorLawnmower(offsets=1)))


@pytest.mark.slow
def test_evaluate_baselines_beside_the_lawnmower(tmp_path: Path) -> None:
    train = [make_tile("village", seed=s) for s in range(3)]
    val = [make_tile("village", seed=10)]
    test = [make_tile("village", seed=s) for s in (20, 21)]
    lawn = LawnmowerPlanner(Fleet(), Sensor(), 1000.0)
    result = evaluate_baselines(train, val, test, PARAMS, seeds=[0, 1],
                                extra_methods={"lawnmower": lawn})
    rows = result.rows
    assert set(BASELINE_COLUMNS) <= set(rows.columns)
    assert set(rows["method"]) == {"lawnmower", "fixed_pattern", "prior_lawnmower",
                                   "greedy_planner"}
    assert len(rows) == 4 * 2 * 2
    assert not rows["crashed"].any()
    assert rows["cross_tile_discovery"].notna().all()
    np.testing.assert_allclose(rows["adaptation"], rows["discovery"]
                               - rows["cross_tile_discovery"])
    # Open-loop methods: over the tiles of a seed the adaptation cancels exactly.
    for method in ("lawnmower", "fixed_pattern"):
        per_seed = rows[rows["method"] == method].groupby("seed")["adaptation"].mean()
        np.testing.assert_allclose(per_seed, 0.0, atol=1e-12)
    assert len(result.table.trajectories) == len(rows)
    report = result.artifacts.report
    assert 0.0 <= report["prior"]["val"]["roc_auc"] <= 1.0
    assert report["evaluation"]["greedy_decision_ms_median"] < 50.0
    written = result.artifacts.save(tmp_path / "baselines")
    assert json.loads(Path(written["report"]).read_text())["methods"]
    assert Path(written["prior"]).is_file() and Path(written["fixed_pattern"]).is_file()
    loaded = BaselineArtifacts.load(tmp_path / "baselines")
    assert loaded.fixed_plan is not None and result.artifacts.fixed_plan is not None
    np.testing.assert_array_equal(loaded.fixed_plan.schedules,
                                  result.artifacts.fixed_plan.schedules)
    assert loaded.fixed_plan.layout == result.artifacts.fixed_plan.layout
    # Flown from the loaded artifacts the baselines repeat their episodes exactly.
    again = evaluate_baselines(train, val, test, PARAMS, seeds=[0, 1], artifacts=loaded)
    np.testing.assert_array_equal(again.rows["discovery"],
                                  rows[rows["method"] != "lawnmower"]["discovery"])
    with pytest.raises(ValueError, match="not found"):
        BaselineArtifacts.load(tmp_path / "nowhere")


def test_prior_hook_reads_static_layers_only() -> None:
    train = [make_tile("village", seed=s) for s in range(3)]
    artifacts = fit_baselines(train, [], PARAMS, methods=["greedy_planner"])
    assert artifacts.prior is not None and artifacts.fixed_plan is None
    tile = make_tile("village", seed=5)
    # The flood extent is known before take-off (a static layer); the damage is not.
    hidden = dataclasses.replace(tile, damage=np.zeros_like(tile.damage))
    maps = []
    for t in (tile, hidden):
        env = FleetCoverageEnv([t], spawn_mode="gaussian_formation")
        env.reset(seed=0)
        maps.append(PriorMaps(artifacts.prior, [env])(0))
    np.testing.assert_array_equal(maps[0], maps[1])
    with pytest.raises(ValueError, match="fixed_pattern has no fitted plan"):
        baseline_methods(artifacts, PARAMS, methods=["fixed_pattern"])
    with pytest.raises(ValueError, match="no training tiles"):
        fit_baselines([], [], PARAMS)


def test_prior_maps_use_a_prior_the_tile_carries() -> None:
    class _Unused:
        def predict_map(self, static: object) -> None:
            raise AssertionError("the carried prior should have been used")

    tile = make_tile("village", 300, 1)
    prior = np.linspace(0.0, 1.0, tile.shape[0] * tile.shape[1], dtype=np.float32)
    tile = dataclasses.replace(tile, prior=prior.reshape(tile.shape))
    env = FleetCoverageEnv([tile])
    env.reset(seed=0)
    maps = PriorMaps(_Unused(), [env])  # type: ignore[arg-type]
    np.testing.assert_array_equal(maps(0), tile.prior)


def test_prior_maps_keep_a_bounded_cache() -> None:
    """Without carried priors the predicted maps are cached, but only the most recent ones: a
    long run over many tiles does not hold a map per tile."""
    class _Counting:
        calls: list[str] = []

        def predict_map(self, static: object) -> np.ndarray:
            self.calls.append(str(static.tile_id))  # type: ignore[attr-defined]
            return np.zeros((4, 4), np.float32)

    tiles = [dataclasses.replace(make_tile("empty", 300, s), tile_id=f"T{s}")
             for s in range(4)]
    env = FleetCoverageEnv(tiles)
    model = _Counting()
    maps = PriorMaps(model, [env], max_cached=2)  # type: ignore[arg-type]
    for index in (0, 1, 0, 2, 1, 0):
        env.sim.env_tile[0] = index
        maps(0)
    # T0 and T1 cached; T0 hit; T2 drops T1 (least recently used); T1 again drops T0; T0 again.
    assert model.calls == ["T0", "T1", "T2", "T1", "T0"]
    assert len(maps._cache) == 2
    assert PriorMaps(model, [env] * 10).max_cached == 20  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_cached"):
        PriorMaps(model, [env], max_cached=0)  # type: ignore[arg-type]
