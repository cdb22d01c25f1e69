"""Dihedral tile augmentation."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from floodrl.config import Params, load_params, replace
from floodrl.experiment.augment import augment, dihedral
from floodrl.sim.env import FleetCoverageEnv
from floodrl.sim.fixtures import make_tile
from floodrl.sim.vec_env import BatchedFleetVecEnv
from floodrl.tile import Tile, TileSet

ROOT = Path(__file__).resolve().parents[2]


def test_the_eight_variants_are_distinct_and_keep_the_layers_consistent() -> None:
    tile = make_tile("village", 64, seed=3)
    variants = augment([tile], "dihedral")
    assert len(variants) == 8 and variants[0] is tile
    assert len({v.tile_id for v in variants}) == 8
    assert len({v.damage.tobytes() + v.flood.tobytes() for v in variants}) == 8
    for v in variants:
        v.validate()
        assert np.count_nonzero(v.damage) == np.count_nonzero(tile.damage)
        # Views of the tile's layers (no copy), equal to the materialised reference.
        assert np.shares_memory(v.damage, tile.damage) and np.shares_memory(v.dem, tile.dem)
        assert np.array_equal(v.damage, dihedral(tile, variants.index(v)).damage)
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


def _flown(tiles: Sequence[Tile], params: Params, steps: int, seed: int = 0
           ) -> tuple[BatchedFleetVecEnv, list[tuple[Any, ...]]]:
    """Every env ``i`` plays entry ``i`` of ``tiles`` and then what it draws; random actions."""
    env = BatchedFleetVecEnv(tiles, len(tiles), fleet=params.fleet, sensor=params.sensor,
                             observation=params.observation, reward=params.reward,
                             spawn=params.spawn, spawn_mode=params.spawn.train, seed=seed)
    env.set_options([{"tile_index": i} for i in range(len(tiles))])
    record: list[tuple[Any, ...]] = [(env.reset(), [dict(i) for i in env.reset_infos])]
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        actions = rng.integers(0, 3, (len(tiles), env.sim.n_drones))
        record.append(env.step(actions))
    return env, record


def _same(a: Any, b: Any) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a.keys() - {"t"}:  # "t": wall-clock seconds of the episode
            _same(a[key], b[key])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _same(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b)
    else:
        assert a == b


@pytest.mark.parametrize("context", [False, True])
def test_on_the_fly_variants_fly_exactly_as_the_materialised_ones(context: bool) -> None:
    # All 8 variants, with the context channels and the wide layer window of params.yaml (or
    # the paper's 4 channels), 70 random decisions per env (episodes end and auto-reset).
    params = load_params(ROOT / "params.yaml")
    if not context:
        params = replace(params, observation=replace(params.observation, context_window_m=None,
                                                     layer_window_m=None))
    tile = make_tile("village", 160, seed=4)
    prior = np.random.default_rng(1).random(tile.shape).astype(np.float32)
    tile = dataclasses.replace(tile, prior=prior)
    views = augment([tile], "dihedral")
    copies = [dihedral(tile, k) for k in range(8)]
    fly, record = _flown(views, params, 70)
    ref, expected = _flown(copies, params, 70)
    assert fly.sim.planes.n_slots == 1 and ref.sim.planes.n_slots == 8  # one copy, not 8
    for (got, want) in zip(record, expected, strict=True):
        _same(got, want)
    for i in range(8):
        np.testing.assert_array_equal(fly.sim.cov[i], ref.sim.cov[i])
        np.testing.assert_array_equal(fly.sim.trajectory(i), ref.sim.trajectory(i))


def test_repeats_and_simulators_share_one_copy_of_a_tile() -> None:
    params = load_params(ROOT / "params.yaml")
    tiles = [dataclasses.replace(make_tile("village", 160, seed=s),
                                 prior=np.full((160, 160), 0.1, np.float32)) for s in (1, 2)]
    entries = augment(tiles, "dihedral") + [tiles[0]] * 3
    a, _ = _flown(entries[:4] + entries[-2:], params, 1)
    b = FleetCoverageEnv(entries, fleet=params.fleet, sensor=params.sensor,
                         observation=params.observation, reward=params.reward,
                         spawn=params.spawn)
    assert b.sim.planes.n_slots == 2
    c = FleetCoverageEnv(entries[8:16] + entries[:8], fleet=params.fleet, sensor=params.sensor,
                         observation=params.observation, reward=params.reward,
                         spawn=params.spawn)
    assert c.sim.planes is not b.sim.planes  # another order of stored tiles
    d = FleetCoverageEnv(list(entries), fleet=params.fleet, sensor=params.sensor,
                         observation=params.observation, reward=params.reward,
                         spawn=params.spawn)
    assert d.sim.planes is b.sim.planes and a.sim.planes.n_slots == 1


def test_a_tile_set_with_a_small_cache_flies_as_the_full_list() -> None:
    # 3 stored tiles in 2 slots (one per env): tiles are loaded when drawn, evicted LRU.
    params = load_params(ROOT / "params.yaml")
    params = replace(params, observation=replace(params.observation, context_window_m=None))
    tiles = [make_tile("village", 160, seed=s) for s in (5, 6, 7)]
    entries = [(s, k) for s in range(3) for k in (0, 3, 6)]
    full = [dihedral(tiles[s], k) for s, k in entries]
    small = TileSet(tiles, entries, cache=2)
    env_a = BatchedFleetVecEnv(small, 2, fleet=params.fleet, sensor=params.sensor,
                               observation=params.observation, reward=params.reward,
                               spawn=params.spawn, seed=3)
    env_b = BatchedFleetVecEnv(full, 2, fleet=params.fleet, sensor=params.sensor,
                               observation=params.observation, reward=params.reward,
                               spawn=params.spawn, seed=3)
    assert env_a.sim.planes.n_slots == 2
    _same(env_a.reset(), env_b.reset())
    rng = np.random.default_rng(0)
    for _ in range(600):
        actions = rng.integers(0, 3, (2, env_a.sim.n_drones))
        _same(env_a.step(actions), env_b.step(actions))
    assert env_a.sim.planes.loads > 3  # tiles were evicted and read again
