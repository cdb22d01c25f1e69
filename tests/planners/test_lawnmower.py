"""Lawnmower baseline: coverage and safety on seeded test spawns, SB3-like batching."""

from __future__ import annotations

import math

import numpy as np
import pytest

from floodrl.config import Fleet, Sensor
from floodrl.planners import LawnmowerPlanner
from floodrl.sim import FleetCoverageEnv, make_tile
from floodrl.sim.vec_env import BatchedFleetVecEnv


def _episode(env: FleetCoverageEnv, planner: LawnmowerPlanner, seed: int) -> dict:
    obs, _ = env.reset(seed=seed)
    start = True
    while True:
        action, state = planner.predict(obs, episode_start=np.array([start]))
        assert state is None and action.shape == (3,) and action.dtype == np.int64
        start = False
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            return info["metrics"]


def test_coverage_and_no_crash_on_20_test_spawns() -> None:
    env = FleetCoverageEnv([make_tile("empty", seed=0)], spawn_mode="gaussian_formation")
    planner = LawnmowerPlanner(Fleet(), Sensor(), 1000.0)
    metrics = [_episode(env, planner, seed) for seed in range(20)]
    coverage = np.array([m["coverage"] for m in metrics])
    assert not any(m["crashed"] for m in metrics)
    assert all(m["survival_steps"] == 57 for m in metrics)
    assert coverage.min() >= 0.60, coverage
    # Report: mean ~0.73 (sweep bound 0.648 plus the start and end footprints).
    print(f"lawnmower coverage mean {coverage.mean():.4f} min {coverage.min():.4f}; "
          f"min separation {min(m['separation_min_m'] for m in metrics):.1f} m")


@pytest.mark.parametrize("n_drones", [1, 2])
def test_other_fleet_sizes_fly_safely(n_drones: int) -> None:
    fleet = Fleet(n_drones=n_drones)
    env = FleetCoverageEnv([make_tile("empty", seed=0)], fleet=fleet,
                           spawn_mode="gaussian_formation")
    planner = LawnmowerPlanner(fleet, Sensor(), 1000.0)
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        start = True
        while True:
            action, _ = planner.predict(obs, episode_start=np.array([start]))
            start = False
            obs, _, term, trunc, info = env.step(action)
            if term or trunc:
                break
        assert not info["metrics"]["crashed"]
        assert info["metrics"]["coverage"] > 0.2 * n_drones


def test_uses_only_the_pose_and_batches() -> None:
    tiles = [make_tile("village", seed=s) for s in range(2)]
    venv = BatchedFleetVecEnv(tiles, 3, spawn_mode="gaussian_formation", seed=4)
    batched = LawnmowerPlanner(Fleet(), Sensor(), 1000.0)
    singles = [LawnmowerPlanner(Fleet(), Sensor(), 1000.0) for _ in range(3)]
    obs = venv.reset()
    starts = np.ones(3, bool)
    finished = 0
    for _ in range(70):
        actions, _ = batched.predict({"vector": obs["vector"]}, episode_start=starts)
        assert actions.shape == (3, 3)
        for i in range(3):
            single, _ = singles[i].predict({"vector": obs["vector"][i]},
                                           episode_start=np.array([starts[i]]))
            np.testing.assert_array_equal(single, actions[i])
        obs, _, starts, infos = venv.step(actions)
        for info in infos:
            if "metrics" in info:
                finished += 1
                assert not info["metrics"]["crashed"]
    assert finished >= 3


def test_replans_on_pose_jump_without_episode_start() -> None:
    env = FleetCoverageEnv([make_tile("empty", seed=0)], spawn_mode="gaussian_formation")
    planner = LawnmowerPlanner(Fleet(), Sensor(), 1000.0)
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        while True:
            obs, _, term, trunc, info = env.step(planner.predict(obs)[0])
            if term or trunc:
                break
        assert not info["metrics"]["crashed"]


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="map_size_m"):
        LawnmowerPlanner(Fleet(), Sensor(), 0.0)
    planner = LawnmowerPlanner(Fleet(), Sensor(), (1000.0, 1000.0))
    with pytest.raises(ValueError, match="12 values"):
        planner.predict({"vector": np.zeros(8, np.float32)})
    assert math.isclose(planner.radius, 25.0 / math.radians(15.0))
