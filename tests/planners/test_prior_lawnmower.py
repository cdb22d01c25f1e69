"""Prior-fitted Lawnmower: the same controller, lanes chosen for the prior map."""

from __future__ import annotations

import numpy as np
import pytest

from floodrl.config import Fleet, PriorLawnmower, Sensor
from floodrl.planners import LawnmowerPlanner
from floodrl.planners.prior_lawnmower import (
    PriorLawnmowerPlanner,
    TunedLawnmower,
    _fly_chunk,
    candidates,
    fly_candidates,
)
from floodrl.sim import FleetCoverageEnv, make_tile

FLEET, SENSOR = Fleet(), Sensor()
CONFIG = PriorLawnmower(offsets=3)


def _run(env: FleetCoverageEnv, planner: object, seed: int, tile_index: int = 0) -> dict:
    obs, _ = env.reset(seed=seed, options={"tile_index": tile_index})
    start = True
    actions = []
    while True:
        action, _ = planner.predict(obs, episode_start=np.array([start]))  # type: ignore[attr-defined]
        actions.append(np.asarray(action).copy())
        start = False
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            return {**info["metrics"], "actions": np.stack(actions),
                    "covered": env.coverage_grid.copy()}


def test_untuned_candidate_is_the_lawnmower() -> None:
    assert candidates(3, 192.0, 3)[0].offset_m == 0.0
    env = FleetCoverageEnv([make_tile("empty")], spawn_mode="gaussian_formation")
    for seed in range(3):
        base = _run(env, LawnmowerPlanner(FLEET, SENSOR, 1000.0), seed)
        tuned = _run(env, TunedLawnmower(FLEET, SENSOR, 1000.0), seed)
        np.testing.assert_array_equal(base["actions"], tuned["actions"])
    with pytest.raises(ValueError, match="permutation"):
        TunedLawnmower(FLEET, SENSOR, 1000.0, strips=[0, 0, 1])


def test_lanes_follow_the_prior_safely_and_keep_coverage() -> None:
    tile = make_tile("empty", seed=2)
    env = FleetCoverageEnv([tile], spawn_mode="gaussian_formation")
    lawn = LawnmowerPlanner(FLEET, SENSOR, 1000.0)
    # All the expected damage where the plain Lawnmower's lanes leave gaps (from seed 0).
    prior = np.where(_run(env, lawn, 0)["covered"], 0.0, 0.5).astype(np.float32)
    fitted = PriorLawnmowerPlanner(FLEET, SENSOR, 1000.0, CONFIG, prior_for=lambda e: prior)
    gains, cov_f, cov_l = [], [], []
    for seed in range(5):
        f = _run(env, fitted, seed)
        lm = _run(env, lawn, seed)
        assert not f["crashed"]
        gains.append(prior[f["covered"]].sum() - prior[lm["covered"]].sum())
        cov_f.append(f["coverage"])
        cov_l.append(lm["coverage"])
    # Never worse on the prior's expectation (the plain Lawnmower is a candidate), often better.
    assert min(gains) >= -1e-6 and max(gains) > 0
    assert np.mean(cov_f) >= np.mean(cov_l) - 0.05
    # Each seed's spawn repeats on every tile: the flights are cached per spawn.
    assert len(fitted._cache) == 5


def test_candidates_flown_on_threads_equal_one_simulator() -> None:
    cands = candidates(3, 192.0, 3)
    poses = np.array([[300.0, 40.0, 0.5 * np.pi], [500.0, 40.0, 0.5 * np.pi],
                      [700.0, 40.0, 0.5 * np.pi]])
    one = _fly_chunk(cands, poses, FLEET, SENSOR, (250, 250), 4.0, CONFIG)
    split = fly_candidates(cands, poses, FLEET, SENSOR, (250, 250), 4.0, CONFIG)
    for field in ("actions", "covered", "safe", "coverage"):
        np.testing.assert_array_equal(getattr(split, field), getattr(one, field))
    assert len(one.safe) == len(cands) and one.safe.any()


def test_batch_and_bad_input() -> None:
    planner = PriorLawnmowerPlanner(FLEET, SENSOR, 1000.0, PriorLawnmower(offsets=1))
    with pytest.raises(ValueError, match="observation"):
        planner.predict({"vector": np.zeros(5, np.float32)})
    tiles = [make_tile("empty", seed=0)]
    envs = [FleetCoverageEnv(tiles, spawn_mode="gaussian_formation") for _ in range(2)]
    obs = [e.reset(seed=s)[0] for s, e in enumerate(envs)]
    batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    actions, state = planner.predict(batch, episode_start=np.ones(2, bool))
    assert actions.shape == (2, 3) and state is None
    with pytest.raises(ValueError, match="prior"):
        planner.choose(envs[0].sim.poses[0], np.zeros((3, 3)))
