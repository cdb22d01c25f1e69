"""Dihedral tile augmentation."""

from __future__ import annotations

import numpy as np
import pytest

from floodrl.experiment.augment import augment, dihedral
from floodrl.sim.fixtures import make_tile


def test_the_eight_variants_are_distinct_and_keep_the_layers_consistent() -> None:
    tile = make_tile("village", 64, seed=3)
    variants = augment([tile], "dihedral")
    assert len(variants) == 8 and variants[0] is tile
    assert len({v.tile_id for v in variants}) == 8
    assert len({v.damage.tobytes() + v.flood.tobytes() for v in variants}) == 8
    for v in variants:
        v.validate()
        assert np.count_nonzero(v.damage) == np.count_nonzero(tile.damage)
        assert v.damage.flags["C_CONTIGUOUS"]
        # Every layer turned alike: a building stays a building under its damage.
        assert np.array_equal(v.damage > 0, (v.damage > 0) & (v.infra > 0)) == np.array_equal(
            tile.damage > 0, (tile.damage > 0) & (tile.infra > 0))


def test_a_quarter_turn_moves_the_north_east_corner_to_the_north_west() -> None:
    tile = make_tile("empty", 16, seed=0)
    flood = np.zeros((16, 16), np.uint8)
    flood[0, 15] = 1  # north-east corner (row 0 = north)
    marked = type(tile)(tile.tile_id, tile.dem, tile.infra, flood, tile.damage, tile.aoi)
    turned = dihedral(marked, 1)
    assert turned.flood[0, 0] == 1 and turned.flood.sum() == 1
    assert dihedral(marked, 2).flood[15, 0] == 1


def test_no_augmentation_and_bad_input() -> None:
    tile = make_tile("empty", 16, seed=0)
    assert augment([tile], "none") == [tile]
    with pytest.raises(ValueError, match="train.augment"):
        augment([tile], "mixup")
    with pytest.raises(ValueError, match="0-7"):
        dihedral(tile, 8)
