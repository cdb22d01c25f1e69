"""In-memory tiles: kinds, validity, no positional bias of the damage."""

from __future__ import annotations

import numpy as np
import pytest

from floodrl.sim.fixtures import make_tile
from floodrl.tile import INFRA_WATER


def test_empty_tile_is_terrain_only() -> None:
    tile = make_tile("empty", seed=3)
    assert tile.shape == (500, 500) and tile.size_m == (1000.0, 1000.0)
    assert not tile.infra.any() and not tile.flood.any() and not tile.damage.any()
    assert tile.dem.max() == 255 and tile.dem.min() == 0


def test_village_tile_has_everything() -> None:
    for seed in range(5):
        tile = make_tile("village", seed=seed)
        tile.validate()
        assert (tile.damage > 0).any() and tile.flood.any()
        assert (tile.infra == INFRA_WATER).any()
        assert tile.tile_id == f"fixture-village-{seed}"
    np.testing.assert_array_equal(make_tile("village", seed=2).damage,
                                  make_tile("village", seed=2).damage)


def test_damage_positions_are_not_biased() -> None:
    centroids = []
    for seed in range(40):
        tile = make_tile("village", size_px=250, seed=seed, resolution_m=4.0)
        rows, cols = np.nonzero(tile.damage)
        centroids.append((rows.mean() / 250, cols.mean() / 250))
    c = np.array(centroids)
    central = ((np.abs(c - 0.5) < 0.25).all(axis=1)).mean()
    assert central < 0.5  # a uniform position puts 25 % in the central quarter
    assert (c.min(axis=0) < 0.2).all() and (c.max(axis=0) > 0.8).all()


def test_bad_kind() -> None:
    with pytest.raises(ValueError, match="unknown kind"):
        make_tile("city")
