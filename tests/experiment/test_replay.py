"""Cross-tile replay: a path that covers a known target on one tile and misses it on another."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from floodrl.config import Fleet, Sensor
from floodrl.experiment.replay import (
    add_adaptation,
    cross_tile_discovery,
    discovery_on,
    swept_coverage,
)
from floodrl.planners import LawnmowerPlanner
from floodrl.sim import FleetCoverageEnv, make_tile
from floodrl.tile import Tile

SIZE = 200  # px, 400 m at 2 m


def _tile(tile_id: str, target_rc: tuple[int, int] | None) -> Tile:
    zeros = np.zeros((SIZE, SIZE), np.uint8)
    damage = zeros.copy()
    if target_rc is not None:
        r, c = target_rc
        damage[r:r + 5, c:c + 5] = 2
    return Tile(tile_id, zeros, zeros, zeros.copy(), damage, np.ones_like(zeros))


def _straight_north(x_m: float, y0_m: float, y1_m: float) -> np.ndarray:
    """One drone flying north along ``x = x_m`` in 5 m steps."""
    ys = np.arange(y0_m, y1_m + 1e-9, 5.0)
    traj = np.zeros((len(ys), 1, 3))
    traj[:, 0, 0] = x_m
    traj[:, 0, 1] = ys
    traj[:, 0, 2] = math.pi / 2
    return traj


def test_path_covers_target_on_one_tile_and_misses_it_on_another() -> None:
    # The path sweeps x in [104, 296] m; tile A's target sits at x ~ 200 m, tile B's at ~ 20 m.
    hit = _tile("A", (100, 98))
    miss = _tile("B", (100, 8))
    empty = _tile("C", None)
    traj = _straight_north(200.0, 50.0, 350.0)
    covered = swept_coverage(traj, (SIZE, SIZE), 2.0, 192.0)
    np.testing.assert_allclose(discovery_on(covered, [hit, miss, empty], 1), [1.0, 0.0, math.nan])
    tiles = [hit, miss, empty]
    # Flown on A it would score 0 on B (C has no target and is left out); flown on B, 1 on A.
    assert cross_tile_discovery(traj, "A", tiles, 192.0) == 0.0
    assert cross_tile_discovery(traj, "B", tiles, 192.0) == 1.0
    assert math.isnan(cross_tile_discovery(traj, "A", [hit, empty], 192.0))

    rows = pd.DataFrame({"method": ["m", "m", "m"], "tile_id": ["A", "B", "C"],
                         "seed": [0, 0, 0], "discovery": [1.0, 0.0, math.nan]})
    trajs = {("m", t, 0): traj for t in ("A", "B", "C")}
    out = add_adaptation(rows, trajs, tiles, 192.0)
    np.testing.assert_allclose(out["cross_tile_discovery"], [0.0, 1.0, 0.5])
    np.testing.assert_allclose(out["adaptation"], [1.0, -1.0, math.nan])
    # An open-loop path flown on every tile has zero adaptation on average, by construction.
    assert out["adaptation"].iloc[:2].mean() == pytest.approx(0.0)
    # A missing trajectory gives NaN, not a silent zero.
    partial = add_adaptation(rows, {("m", "A", 0): traj}, tiles, 192.0)
    assert partial["cross_tile_discovery"].isna().tolist() == [False, True, True]


def test_grade_threshold_and_bad_input() -> None:
    tile = _tile("A", (100, 98))
    traj = _straight_north(200.0, 50.0, 350.0)
    covered = swept_coverage(traj, (SIZE, SIZE), 2.0, 192.0)
    assert math.isnan(discovery_on(covered, [tile], 3)[0])  # grade 2 is no target at min 3
    with pytest.raises(ValueError, match="trajectory"):
        swept_coverage(np.zeros((5, 3)), (SIZE, SIZE), 2.0, 192.0)
    with pytest.raises(ValueError, match="non-finite"):
        swept_coverage(np.full((2, 1, 3), np.nan), (SIZE, SIZE), 2.0, 192.0)
    with pytest.raises(ValueError, match="missing column"):
        add_adaptation(pd.DataFrame({"method": ["m"]}), {}, [tile], 192.0)


def test_replayed_footprints_are_the_env_coverage() -> None:
    tiles = [make_tile("village", seed=s) for s in range(2)]
    env = FleetCoverageEnv(tiles, spawn_mode="gaussian_formation")
    planner = LawnmowerPlanner(Fleet(), Sensor(), 1000.0)
    obs, _ = env.reset(seed=3, options={"tile_index": 0})
    start, done = True, False
    while not done:
        action, _ = planner.predict(obs, episode_start=np.array([start]))
        start = False
        obs, _, term, trunc, info = env.step(action)
        done = term or trunc
    covered = swept_coverage(env.trajectory, tiles[0].shape, 2.0, 192.0)
    np.testing.assert_array_equal(covered, env.coverage_grid)
    # Replayed over its own tile, the path scores exactly the env's discovery.
    assert discovery_on(covered, tiles[:1], 1)[0] == pytest.approx(info["metrics"]["discovery"])
