"""Envs stepped side by side on threads give what they give one after another."""

from __future__ import annotations

import os

import numpy as np

from floodrl.sim import FleetCoverageEnv, make_tile
from floodrl.sim.threads import core_blocks, map_threaded, step_each


def _fly(threaded: bool) -> list[tuple[np.ndarray, np.ndarray, float, bool]]:
    tiles = [make_tile("village", seed=s) for s in range(2)]
    bank = [FleetCoverageEnv(tiles, spawn_mode="gaussian_formation") for _ in range(4)]
    for i, env in enumerate(bank):
        env.reset(seed=i, options={"tile_index": i % 2})
    rng = np.random.default_rng(0)
    out = []
    live = list(range(len(bank)))
    for _ in range(20):
        actions = [rng.integers(0, 3, size=3) for _ in bank]
        stepped = (step_each(bank, actions, live) if threaded
                   else [bank[i].step(actions[i]) for i in live])
        for i, (ob, reward, terminated, truncated, _) in zip(list(live), stepped, strict=True):
            out.append((ob["image"], ob["vector"], reward, terminated or truncated))
            if terminated or truncated:
                live.remove(i)
    return out


def test_threaded_steps_equal_sequential_ones() -> None:
    a, b = _fly(threaded=False), _fly(threaded=True)
    assert len(a) == len(b) > 40
    for (img_a, vec_a, r_a, d_a), (img_b, vec_b, r_b, d_b) in zip(a, b, strict=True):
        assert np.array_equal(img_a, img_b) and np.array_equal(vec_a, vec_b)
        assert r_a == r_b and d_a == d_b


def test_one_env_or_none_steps_inline() -> None:
    assert step_each([], [], []) == []


def test_map_inside_the_pool_runs_inline() -> None:
    """A worker that maps again gets its answer (it would wait forever on a full pool)."""
    out = map_threaded(lambda k: sum(map_threaded(lambda j: j * k, list(range(4)))),
                       list(range(8)))
    assert out == [6 * k for k in range(8)]


def test_core_blocks_cut_the_range_once() -> None:
    for n in (0, 1, 2, 5, 126):
        blocks = core_blocks(n)
        assert [i for a, b in blocks for i in range(a, b)] == list(range(n))
        assert len(blocks) <= max(1, os.cpu_count() or 1)
        if blocks:
            sizes = [b - a for a, b in blocks]
            assert max(sizes) - min(sizes) <= 1
