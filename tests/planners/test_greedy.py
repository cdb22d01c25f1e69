"""Greedy receding-horizon planner: safety within its horizon, physics mirror, test spawns."""

from __future__ import annotations

import math

import numpy as np
import pytest

from floodrl.config import Fleet, Greedy, Observation, Sensor
from floodrl.planners import LawnmowerPlanner
from floodrl.planners.greedy import (
    LEAF_FEATURES,
    LEAF_RINGS_M,
    LEAF_SECTORS,
    GreedyPlanner,
    Search,
    leaf_features,
    plan_step,
)
from floodrl.sim import FleetCoverageEnv, make_tile
from floodrl.sim.motion import Physics

FLEET, SENSOR = Fleet(), Sensor()
PHYSICS = Physics.of(FLEET, SENSOR)
MAP = 1000.0


def _episode(env: FleetCoverageEnv, planner: object, seed: int, tile_index: int = 0) -> dict:
    obs, _ = env.reset(seed=seed, options={"tile_index": tile_index})
    start = True
    while True:
        action, state = planner.predict(obs, episode_start=np.array([start]))  # type: ignore[attr-defined]
        assert state is None and action.shape == (3,) and action.dtype == np.int64
        start = False
        obs, _, term, trunc, info = env.step(action)
        if term or trunc:
            return info["metrics"]


def _plan(poses: np.ndarray, value: np.ndarray, cfg: Greedy, steps_left: int = 200) -> tuple:
    search = Search.of(cfg, PHYSICS)._replace(esc_straight_dec=10)
    return plan_step(poses, value, 8.0, MAP, MAP, PHYSICS, steps_left, search,
                     np.ones((3, cfg.depth), np.int64), np.zeros((3, 2), np.int64), False,
                     np.zeros(value.shape, np.int64), 1)


def test_never_chooses_a_plan_that_crashes_within_its_horizon() -> None:
    """Random fleets in tight spots, with all the value where a crash lies: the plan whose
    first action the planner flies keeps every drone in the map and apart at every physics step
    of the horizon (checked in the env itself)."""
    rng = np.random.default_rng(0)
    cfg = Greedy(depth=3, beam=6)
    tile = make_tile("empty", seed=0)
    env = FleetCoverageEnv([tile], spawn_mode="gaussian_formation")
    # Value only in a thin band along the borders: the greedy choice is to fly out.
    value = np.zeros((125, 125))
    value[:3, :] = value[-3:, :] = value[:, :3] = value[:, -3:] = 1000.0
    checked = 0
    for _ in range(60):
        # Drones 100-250 m from a border, heading roughly outwards, close to each other.
        centre = rng.uniform(150.0, 850.0, 2)
        edge = int(rng.integers(4))
        axis, toward = edge % 2, (1.0 if edge < 2 else -1.0)
        depth = rng.uniform(100.0, 250.0)
        centre[axis] = MAP - depth if toward > 0 else depth
        heading = math.atan2(toward * (axis == 1), toward * (axis == 0)) + rng.normal(0, 0.4)
        poses = np.zeros((3, 3))
        for d in range(3):
            while True:
                p = centre + rng.normal(0.0, 60.0, 2)
                others = poses[:d, :2]
                if (np.all(p > 5) and np.all(p < MAP - 5)
                        and (d == 0 or np.hypot(*(others - p).T).min() > 90.0)):
                    break
            poses[d] = (p[0], p[1], heading + rng.normal(0, 0.3))
        actions, tail, _, status, _ = _plan(poses, value, cfg)
        if status == 3:
            continue  # nothing in-horizon safe exists from this state
        plan = np.concatenate([actions[:, None], tail[:, : cfg.depth - 1]], axis=1)
        env.reset(seed=0, options={"poses": poses})
        for t in range(cfg.depth):
            _, _, term, trunc, info = env.step(plan[:, t])
            assert not term, (poses, plan, info["metrics"]["crash_cause"])
        checked += 1
    assert checked >= 50


def test_escape_guarantee_keeps_a_full_episode_safe_against_greedy_bait() -> None:
    """With value only at the border a myopic planner would fly out; the escape check (a way
    out after the horizon) keeps every decision safe, so the episode never crashes."""
    tile = make_tile("empty", seed=1)
    bait = np.zeros(tile.shape, np.float32)
    bait[:10, :] = bait[-10:, :] = bait[:, :10] = bait[:, -10:] = 1.0
    env = FleetCoverageEnv([tile], spawn_mode="gaussian_formation")
    planner = GreedyPlanner(FLEET, SENSOR, Observation(), MAP, Greedy(), prior_for=lambda e: bait)
    for seed in range(3):
        metrics = _episode(env, planner, seed)
        assert not metrics["crashed"], metrics["crash_cause"]
    assert planner.status_counts[2:].sum() == 0  # every decision had a proven way out


def test_planner_record_mirrors_the_env_and_reads_revealed_damage() -> None:
    tile = make_tile("village", seed=3)
    env = FleetCoverageEnv([tile], spawn_mode="gaussian_formation")
    planner = GreedyPlanner(FLEET, SENSOR, Observation(), MAP, Greedy(), uniform_prior=0.01)
    obs, _ = env.reset(seed=2)
    start, done = True, False
    while not done:
        action, _ = planner.predict(obs, episode_start=np.array([start]))
        start = False
        st = planner._envs[0]
        assert st is not None
        # Its own stamping of the executed decisions is the env's coverage grid, up to the odd
        # boundary cell (it flies from the float32 poses of the observation).
        assert ((st.cov > 0) != env.coverage_grid).sum() <= 5
        obs, _, term, trunc, info = env.step(action)
        done = term or trunc
    assert not info["metrics"]["crashed"]
    # Damage it counted came from the damage channel, only where the camera looked.
    seen = st.seen > 0
    assert seen.sum() > 0.5 * env.coverage_grid.sum()
    # (the crop samples by nearest cell, the footprint by cell centre: a few edge cells differ)
    assert (seen & ~env.coverage_grid).sum() < 0.01 * seen.sum()
    expected = ((tile.damage >= 1) & seen).sum()
    assert st.dmg.sum() == pytest.approx(expected, rel=0.02)


def test_record_follows_the_flown_actions_when_another_pilot_flies() -> None:
    # Labelling a pilot's flight (DAgger, teacher agreement), the planner's coverage record
    # must follow what was flown, not what it proposed.
    tile = make_tile("village", seed=3)
    env = FleetCoverageEnv([tile], spawn_mode="gaussian_formation")
    planner = GreedyPlanner(FLEET, SENSOR, Observation(), MAP, Greedy(), uniform_prior=0.01)
    pilot = LawnmowerPlanner(FLEET, SENSOR, MAP)
    obs, _ = env.reset(seed=2)
    start, done, differ = True, False, 0
    while not done:
        proposed, _ = planner.predict(obs, episode_start=np.array([start]))
        flown, _ = pilot.predict(obs, episode_start=np.array([start]))
        start = False
        st = planner._envs[0]
        assert st is not None
        assert ((st.cov > 0) != env.coverage_grid).sum() <= 5
        differ += int((proposed != flown).any())
        obs, _, term, trunc, _ = env.step(flown)
        done = term or trunc
    assert differ > 10


def test_flown_actions_read_the_heading_change() -> None:
    from floodrl.planners.greedy import flown_actions

    dth = PHYSICS.yaw_rate * PHYSICS.dt
    k = PHYSICS.action_repeat
    before = np.array([[100.0, 100.0, 3.1], [200.0, 200.0, 0.0], [300.0, 300.0, -3.1]])
    after = before.copy()
    after[0, 2] = 3.1 + k * dth - 2 * math.pi  # left turn across the ±π seam
    after[2, 2] = -3.1 - k * dth + 2 * math.pi  # right turn across it
    planned = np.array([1, 0, 1])
    assert flown_actions(before, after, k, dth, planned).tolist() == [0, 1, 2]
    # A jump that is no whole turn keeps the plan.
    after[1, 2] = 0.5 * k * dth
    assert flown_actions(before, after, k, dth, planned).tolist()[1] == 0


def test_test_spawns_no_crash_and_coverage_near_the_lawnmower() -> None:
    tiles = [make_tile("village", seed=s) for s in range(3)]
    env = FleetCoverageEnv(tiles, spawn_mode="gaussian_formation")
    lawn = LawnmowerPlanner(FLEET, SENSOR, MAP)
    greedy = GreedyPlanner(FLEET, SENSOR, Observation(), MAP, Greedy(), uniform_prior=0.01)
    seeds = range(6)
    lm = [_episode(env, lawn, s, s % 3) for s in seeds]
    gr = [_episode(env, greedy, s, s % 3) for s in seeds]
    assert not any(m["crashed"] for m in gr)
    cov_lm = np.mean([m["coverage"] for m in lm])
    cov_gr = np.mean([m["coverage"] for m in gr])
    assert cov_gr >= cov_lm - 0.05, (cov_gr, cov_lm)
    # Decisions are far inside the 50 ms budget (the benchmark prints the figure).
    times = np.array(greedy.decision_s[57:])  # the first episode includes compilation
    assert np.median(times) < 0.05


def test_batch_and_bad_input() -> None:
    planner = GreedyPlanner(FLEET, SENSOR, Observation(), MAP)
    with pytest.raises(ValueError, match="observation"):
        planner.predict({"vector": np.zeros(5, np.float32)})
    with pytest.raises(ValueError, match="prior"):
        planner.set_prior(0, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="map_size_m"):
        GreedyPlanner(FLEET, SENSOR, Observation(), -1.0)
    tiles = [make_tile("empty", seed=0)]
    envs = [FleetCoverageEnv(tiles, spawn_mode="gaussian_formation") for _ in range(2)]
    obs = [e.reset(seed=s)[0] for s, e in enumerate(envs)]
    batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
    actions, state = planner.predict(batch, episode_start=np.ones(2, bool))
    assert actions.shape == (2, 3) and state is None


def test_threads_decide_the_batch_as_one_thread_does() -> None:
    tiles = [make_tile("village", seed=s) for s in range(3)]
    flown: dict[int, list[np.ndarray]] = {}
    for threads in (1, 3):
        planner = GreedyPlanner(FLEET, SENSOR, Observation(), MAP, Greedy(),
                                uniform_prior=0.01, threads=threads)
        envs = [FleetCoverageEnv(tiles, spawn_mode="gaussian_formation") for _ in range(3)]
        obs = [e.reset(seed=s, options={"tile_index": s})[0] for s, e in enumerate(envs)]
        start = np.ones(3, bool)
        steps = []
        for _ in range(12):
            batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
            actions, _ = planner.predict(batch, episode_start=start)
            start = np.zeros(3, bool)
            steps.append(actions)
            obs = [e.step(a)[0] for e, a in zip(envs, actions, strict=True)]
        flown[threads] = steps
        assert planner.status_counts.sum() == 36  # every decision counted once
    assert all(np.array_equal(a, b) for a, b in zip(flown[1], flown[3], strict=True))


# ---- leaf value -------------------------------------------------------------------------------
def test_leaf_features_bin_own_value_by_ring_and_sector_within_reach() -> None:
    """Hand-placed blocks on a 2 km map: each lands in the ring and sector its distance and
    bearing from the leaf give; blocks of the other drone and beyond reach count nothing."""
    cell = 32.0
    coarse = np.zeros((64, 64))
    own = np.zeros((64, 64), np.int64)
    map_h = 64 * cell

    def put(dx: float, dy: float, v: float, owner: int = 0) -> None:
        # The block whose centre lies at (leaf + (dx, dy)), the leaf at a block centre.
        c = int((1024.0 + 16.0 + dx) // cell)
        r = int((map_h - (1024.0 + 16.0 + dy)) // cell)
        coarse[r, c] += v
        own[r, c] = owner

    put(64.0, 0.0, 1.0)           # 64 m ahead (east): ring 0, ahead
    put(0.0, 200.0, 2.0)          # 200 m to the left: ring 1, side
    put(-400.0, 0.0, 4.0)         # 400 m behind: ring 2, behind
    put(0.0, -600.0, 8.0)         # 600 m to the right: ring 3, side
    put(160.0, 160.0, 16.0, 1)    # another drone's block: not counted
    out = np.zeros(LEAF_FEATURES)
    leaf_features(coarse, own, 0, 1040.0, 1040.0, 0.0, 1e9, cell, map_h,
                  np.asarray(LEAF_RINGS_M), out)
    want = np.zeros(LEAF_FEATURES)
    want[0 * LEAF_SECTORS + 0] = 1.0
    want[1 * LEAF_SECTORS + 1] = 2.0
    want[2 * LEAF_SECTORS + 2] = 4.0
    want[3 * LEAF_SECTORS + 1] = 8.0
    np.testing.assert_allclose(out, want)
    # What the time left cannot reach is worth nothing at the leaf.
    leaf_features(coarse, own, 0, 1040.0, 1040.0, 0.0, 250.0, cell, map_h,
                  np.asarray(LEAF_RINGS_M), out)
    np.testing.assert_allclose(out, want * (np.arange(LEAF_FEATURES) < 2 * LEAF_SECTORS))


def test_leaf_value_turns_the_search_towards_value_beyond_its_horizon() -> None:
    """Value only 350 m to the left of the northern drone, outside a 4-decision horizon and its
    corridor: the plain planner has nothing to choose by; with a leaf value that falls with
    distance it turns that drone left, towards the value; zero weights plan exactly like the
    plain planner."""
    value = np.zeros((125, 125))
    value[5:15, 45:55] = 10.0  # around (400 m, 920 m); the drones fly east
    poses = np.array([[400.0, 270.0, 0.0], [400.0, 420.0, 0.0], [400.0, 570.0, 0.0]])
    cfg = Greedy()
    search = Search.of(cfg, PHYSICS)._replace(esc_straight_dec=10)

    def plan(s: Search) -> np.ndarray:
        return plan_step(poses, value, 8.0, MAP, MAP, PHYSICS, 200, s,
                         np.ones((3, cfg.depth), np.int64), np.zeros((3, 2), np.int64), False,
                         np.zeros(value.shape, np.int64), 1)[0]

    plain = plan(search)
    np.testing.assert_array_equal(plan(search.with_leaf_value(np.zeros(LEAF_FEATURES))), plain)
    falling = np.repeat([4.0, 2.0, 1.0, 0.5], LEAF_SECTORS)
    leafy = plan(search.with_leaf_value(falling))
    # The drone nearest the value (the northern one) turns left (action 0) towards it.
    assert leafy[2] == 0 and plain[2] != 0, (plain, leafy)
    with pytest.raises(ValueError, match="leaf value"):
        search.with_leaf_value(np.ones(3))
