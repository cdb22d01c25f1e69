"""``scripts/planner_bounds.py``: its run names, the tile bootstrap and the oracles' maps."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from floodrl.sim.env import FleetCoverageEnv
from floodrl.sim.fixtures import make_tile

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bounds() -> ModuleType:
    spec = importlib.util.spec_from_file_location("planner_bounds",
                                                  ROOT / "scripts" / "planner_bounds.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["planner_bounds"] = module
    spec.loader.exec_module(module)
    return module


def test_run_names_parse_to_the_map_and_the_search_overrides(bounds: ModuleType) -> None:
    assert bounds.parse_run("greedy") == (False, {})
    assert bounds.parse_run("oracle+depth=5") == (True, {"depth": 5})
    assert bounds.parse_run("oracle+blur_px=10") == (True, {"blur_px": 10})
    assert bounds.parse_run("update_radius_m=100.0+update_strength=1.0") == (
        False, {"update_radius_m": 100.0, "update_strength": 1.0})
    assert bounds.parse_run("density+density_m=200") == (False, {"density_m": 200})
    with pytest.raises(SystemExit, match="density needs"):
        bounds.parse_run("density")


def test_the_tile_bootstrap_brackets_the_mean(bounds: ModuleType) -> None:
    assert bounds.tile_bootstrap(np.full(7, 0.03)) == pytest.approx((0.03, 0.03))
    diff = np.array([-0.02, 0.0, 0.01, 0.04, 0.07])
    low, high = bounds.tile_bootstrap(diff)
    assert diff.min() <= low < diff.mean() < high <= diff.max()


def test_the_oracles_read_the_true_targets_and_rescale_the_prior_by_them(
        bounds: ModuleType) -> None:
    tile = make_tile("village", 200, 3)
    target = tile.damage >= 1
    assert target.any() and not target.all()
    prior = np.full(tile.damage.shape, 0.01, np.float32)
    env = FleetCoverageEnv([dataclasses.replace(tile, prior=prior)])
    exact = bounds.OracleMaps(None, [env], min_grade=1)(0)
    assert np.array_equal(exact, target.astype(np.float32))
    radius, a = 10, 4.0
    rescaled = bounds.DensityOracleMaps(None, [env], 1, radius, a)(0)
    # By hand at two pixels: the prior times (D + a) / (E + a) over the 21 x 21 square around
    # (cut at the tile's edge: nothing lies beyond it).
    for row, col in (np.argwhere(target)[0], np.argwhere(~target)[-1]):
        window = np.s_[max(row - radius, 0):row + radius + 1,
                       max(col - radius, 0):col + radius + 1]
        expected = 0.01 * (target[window].sum() + a) / (prior[window].sum() + a)
        assert rescaled[row, col] == pytest.approx(min(expected, 1.0), rel=1e-4)
    # Far from any damage the prior is lowered; the map stays a probability.
    assert rescaled.min() < 0.01 and 0.0 <= rescaled.min() and rescaled.max() <= 1.0
