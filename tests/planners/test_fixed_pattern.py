"""Fixed open-loop pattern: the search, its frame, and safety on seeded test spawns."""

from __future__ import annotations

import math

import numpy as np
import pytest

from floodrl.config import FixedPattern, Fleet, Reward, Sensor, Spawn
from floodrl.planners import LawnmowerPlanner
from floodrl.planners.fixed_pattern import (
    FixedPatternPlanner,
    Physics,
    discovery_weights,
    entry_turns,
    fit_fixed_pattern,
    fly,
    rollout_many,
    rotate_poses,
)
from floodrl.sim import FleetCoverageEnv, make_tile
from floodrl.sim.spawn import EDGES, gaussian_formation

FLEET, SENSOR, SPAWN = Fleet(), Sensor(), Spawn()
SMALL = FixedPattern(iterations=4, population=16, noise_samples=3, library_size=4,
                     layout_offsets=1)


@pytest.fixture(scope="module")
def plan_and_tiles() -> tuple:
    tiles = [make_tile("village", seed=s) for s in range(4)]
    plan = fit_fixed_pattern(tiles[:3], FLEET, SENSOR, SPAWN, Reward(), SMALL, seed=0)
    return plan, tiles


def _run(env: FleetCoverageEnv, planner: object, seed: int, tile_index: int) -> dict:
    obs, _ = env.reset(seed=seed, options={"tile_index": tile_index})
    start = True
    while True:
        action, _ = planner.predict(obs, episode_start=np.array([start]))  # type: ignore[attr-defined]
        start = False
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            return {**info["metrics"], "trajectory": env.trajectory}


def test_frames_round_trip_and_entry_edges() -> None:
    rng = np.random.default_rng(0)
    for edge in EDGES:
        spawn = gaussian_formation(rng, 3, 1000.0, 1000.0,
                                   Spawn(formation_edge=edge))
        turns = entry_turns(spawn)
        canon = rotate_poses(spawn, turns, 1000.0)
        # Canonical: entering through the south edge, heading north.
        np.testing.assert_allclose(np.cos(canon[:, 2]), 0.0, atol=1e-9)
        assert (canon[:, 1] < 200.0).all()
        back = rotate_poses(canon, 4 - turns, 1000.0)
        np.testing.assert_allclose(back[:, :2], spawn[:, :2], atol=1e-9)
        np.testing.assert_allclose(np.cos(back[:, 2] - spawn[:, 2]), 1.0, atol=1e-12)


def test_rotated_flight_is_the_rotated_trajectory() -> None:
    """The physics does not notice the 90° rotation the plan is flown through."""
    physics = Physics.of(FLEET, SENSOR)
    rng = np.random.default_rng(1)
    spawn = gaussian_formation(rng, 3, 1000.0, 1000.0, Spawn(formation_edge="south"))
    schedule = rng.integers(0, 3, (1, 3, physics.n_decisions))
    a = fly(spawn[None], schedule, physics, (125, 125), 8.0)
    b = fly(rotate_poses(spawn, 1, 1000.0)[None], schedule, physics, (125, 125), 8.0)
    np.testing.assert_allclose(a[..., 2:], b[..., 2:], atol=1e-6)  # border margin, separation


def test_flights_in_blocks_on_threads_equal_one_call() -> None:
    physics = Physics.of(FLEET, SENSOR)
    rng = np.random.default_rng(2)
    spawns = np.stack([gaussian_formation(rng, 3, 1000.0, 1000.0, Spawn(formation_edge="south"))
                       for _ in range(2)])
    schedules = rng.integers(0, 3, (5, 3, physics.n_decisions))
    weights = rng.random((125, 125))
    one = np.zeros((5, 2, 5))
    rollout_many(spawns, schedules, 125, 125, 8.0, physics, weights, one)
    np.testing.assert_array_equal(fly(spawns, schedules, physics, (125, 125), 8.0, weights), one)


def test_weights_score_mean_discovery(plan_and_tiles: tuple) -> None:
    _, tiles = plan_and_tiles
    w = discovery_weights(tiles, 1)
    assert w.sum() == pytest.approx(1.0)  # covering everything discovers everything
    w_empty = discovery_weights([make_tile("empty")], 1)
    assert w_empty.sum() == 0.0


def test_plan_is_open_loop_safe_and_covers_like_the_lawnmower(plan_and_tiles: tuple) -> None:
    plan, tiles = plan_and_tiles
    assert plan.schedules.shape[1:] == (3, 57)
    assert np.isfinite(plan.scores).all() and plan.scores[0] >= plan.scores[-1]
    env = FleetCoverageEnv(tiles, spawn_mode="gaussian_formation")
    fixed = FixedPatternPlanner(plan, FLEET, SENSOR, 1000.0, SMALL)
    lawn = LawnmowerPlanner(FLEET, SENSOR, 1000.0)
    seeds = range(8)
    runs = [_run(env, fixed, s, 3) for s in seeds]  # tile 3 was not trained on
    assert not any(r["crashed"] for r in runs)
    assert all(r["survival_steps"] == 57 for r in runs)
    cov_fixed = np.mean([r["coverage"] for r in runs])
    cov_lawn = np.mean([_run(env, lawn, s, 3)["coverage"] for s in seeds])
    assert cov_fixed >= cov_lawn - 0.05, (cov_fixed, cov_lawn)
    # Open loop: the same spawn gives the same path on another tile.
    again = _run(env, fixed, 0, 0)
    np.testing.assert_array_equal(again["trajectory"], runs[0]["trajectory"])


def test_search_is_seeded(plan_and_tiles: tuple) -> None:
    plan, tiles = plan_and_tiles
    again = fit_fixed_pattern(tiles[:3], FLEET, SENSOR, SPAWN, Reward(), SMALL, seed=0)
    np.testing.assert_array_equal(again.schedules, plan.schedules)
    assert again.layout == plan.layout


def test_bad_input(plan_and_tiles: tuple) -> None:
    plan, tiles = plan_and_tiles
    with pytest.raises(ValueError, match="fleet"):
        FixedPatternPlanner(plan, Fleet(n_drones=2), SENSOR, 1000.0)
    with pytest.raises(ValueError, match="map"):
        FixedPatternPlanner(plan, FLEET, SENSOR, 800.0)
    with pytest.raises(ValueError, match="no training tiles"):
        fit_fixed_pattern([], FLEET, SENSOR, SPAWN, Reward(), SMALL)
    wide = make_tile("village", size_px=500)
    narrow = type(wide)("n", *(getattr(wide, k)[:400] for k in ("dem", "infra", "flood",
                                                                  "damage", "aoi")))
    with pytest.raises(ValueError, match="square"):
        fit_fixed_pattern([narrow], FLEET, SENSOR, SPAWN, Reward(), SMALL)
    planner = FixedPatternPlanner(plan, FLEET, SENSOR, 1000.0)
    with pytest.raises(ValueError, match="observation"):
        planner.predict({"vector": np.zeros(4, np.float32)})
    assert math.isfinite(plan.train_discovery[0])
