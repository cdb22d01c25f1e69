"""Safety shield: unsafe proposals are replaced, safe ones kept, filtered episodes never crash."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from floodrl.config import Fleet
from floodrl.sim import FleetCoverageEnv, make_tile
from floodrl.sim.shield import (
    STATUS_SAFE,
    STATUS_SAFE_NO_MARGIN,
    STATUS_UNSAFE,
    SafetyShield,
)

FLEET = Fleet()
MAP = 1000.0
# Two drones well clear of everything, for scenes about drone 0.
OTHERS = [(300.0, 500.0, 0.0), (700.0, 300.0, math.pi)]


def _vector(poses: list[tuple[float, float, float]]) -> np.ndarray:
    """The env's ``observation["vector"]`` of poses ``(x_m, y_m, heading_rad)``."""
    p = np.asarray(poses, np.float64)
    v = np.stack([p[:, 0] / MAP, p[:, 1] / MAP, np.sin(p[:, 2]), np.cos(p[:, 2])], axis=1)
    return v.reshape(-1).astype(np.float32)


@pytest.fixture(scope="module")
def shield() -> SafetyShield:
    sh = SafetyShield(FLEET, MAP)
    sh.warmup()
    return sh


@pytest.fixture(scope="module")
def env() -> FleetCoverageEnv:
    return FleetCoverageEnv([make_tile("village", seed=0), make_tile("empty", seed=1)])


def _episode(env: FleetCoverageEnv, shield: SafetyShield | None, seed: int,
             poses: np.ndarray | None = None, policy: str = "random",
             states: list | None = None) -> dict:
    """One episode of a uniformly random (or straight-only) policy, optionally shielded."""
    options = {"poses": poses} if poses is not None else None
    obs, _ = env.reset(seed=seed, options=options)
    rng = np.random.default_rng(seed + 1000)
    n_dec = 0
    while True:
        action: np.ndarray = (rng.integers(0, 3, FLEET.n_drones) if policy == "random"
                              else np.ones(FLEET.n_drones, np.int64))
        if states is not None:
            states.append((obs["vector"].copy(), action.copy()))
        if shield is not None:
            action, overridden = shield.filter(obs["vector"], action)
            assert overridden.shape == (1,) and action.shape == (FLEET.n_drones,)
        obs, _, term, trunc, info = env.step(action)
        n_dec += 1
        if term or trunc:
            return {**info["metrics"], "decisions": n_dec, "truncated": trunc}


def test_drone_heading_at_the_border_is_turned_and_survives_the_episode(
        shield: SafetyShield, env: FleetCoverageEnv) -> None:
    """30 m from the north border at 40° towards it, straight is unsafe: the shield turns the
    drone away (right) and, filtering a random policy, the fleet flies the full 45 s. Head-on at
    110 m the same; head-on at 30 m no plan exists (the turn radius is 95 m), which the shield
    says."""
    for y, heading, turn in ((970.0, 40.0, (2,)), (890.0, 90.0, (0, 2))):
        poses = np.array([(500.0, y, math.radians(heading)), *OTHERS])
        safe, overridden = shield.filter(_vector(list(map(tuple, poses))), np.ones(3, np.int64))
        assert overridden[0] and shield.last_status[0] == STATUS_SAFE
        assert safe[0] in turn and list(safe[1:]) == [1, 1]  # only drone 0 changed
        for seed in range(3):
            m = _episode(env, shield, seed, poses)
            assert not m["crashed"] and m["truncated"] and m["decisions"] == 57, m["crash_cause"]
        # Unshielded, flying straight, it leaves the map.
        m = _episode(env, None, 0, poses, policy="straight")
        assert m["crash_cause"] == "border"
    shield.filter(_vector([(500.0, 970.0, 0.5 * math.pi), *OTHERS]), np.ones(3, np.int64))
    assert shield.last_status[0] == STATUS_UNSAFE


@pytest.mark.parametrize("spawn_mode", ["uniform_sector", "gaussian_formation"])
def test_random_policy_never_crashes_behind_the_shield(shield: SafetyShield,
                                                       spawn_mode: str) -> None:
    env = FleetCoverageEnv([make_tile("village", seed=0), make_tile("empty", seed=1)],
                           spawn_mode=spawn_mode)
    n_ep = 20
    bare = [_episode(env, None, seed) for seed in range(n_ep)]
    counts = shield.status_counts.copy()
    n_dec0, n_over0 = shield.n_decisions, shield.n_overridden
    shielded = [_episode(env, shield, seed) for seed in range(n_ep)]
    n_bare = sum(m["crashed"] for m in bare)
    n_shielded = sum(m["crashed"] for m in shielded)
    rate = (shield.n_overridden - n_over0) / (shield.n_decisions - n_dec0)
    print(f"\n{spawn_mode}: random policy crashes {n_bare}/{n_ep} unshielded, "
          f"{n_shielded}/{n_ep} shielded; {rate:.1%} of decisions overridden")
    assert n_bare >= n_ep // 2  # the random policy does need a shield
    assert n_shielded == 0, [m["crash_cause"] for m in shielded if m["crashed"]]
    assert all(m["decisions"] == 57 for m in shielded)
    # Every decision after the spawn had a proven way out.
    assert (shield.status_counts - counts)[STATUS_UNSAFE] == 0
    sep = min(m["separation_min_m"] for m in shielded)
    assert sep >= FLEET.min_separation_m


def test_safe_proposals_are_never_changed(shield: SafetyShield, env: FleetCoverageEnv) -> None:
    # Far from the borders and from each other every one of the 27 joint actions is safe.
    centre = _vector([(300.0, 300.0, 0.3), (700.0, 350.0, 2.0), (500.0, 700.0, -1.5)])
    all_joint = np.array(np.meshgrid(*[range(3)] * 3, indexing="ij")).reshape(3, -1).T
    batch = np.repeat(centre[None], len(all_joint), axis=0)
    safe, overridden = shield.filter(batch, all_joint)
    assert not overridden.any() and (safe == all_joint).all()
    assert (shield.last_status == STATUS_SAFE).all()
    # Along random-policy episodes: what the shield returns, it keeps when proposed again.
    states: list = []
    for seed in range(3):
        _episode(env, shield, seed, states=states)
    vec = np.stack([s[0] for s in states])
    prop = np.stack([s[1] for s in states])
    out, over = shield.filter(vec, prop)
    assert over.any() and (~over).any()
    assert (out[~over] == prop[~over]).all()
    again, over2 = shield.filter(vec, out)
    assert not over2.any() and (again == out).all()
    # An override changes as few drones as it can, and a batch is the envs one by one.
    assert ((out != prop).sum(axis=1)[over] >= 1).all()
    for i in np.flatnonzero(over)[:20]:
        single, o = shield.filter(vec[i], prop[i])
        assert o[0] and (single == out[i]).all()


def test_head_on_drones_are_separated(shield: SafetyShield, env: FleetCoverageEnv) -> None:
    """Two drones 200 m apart flying at each other (closing at 50 m/s), proposing straight
    throughout: the shield turns them apart in time; unshielded they collide."""
    poses = np.array([(400.0, 500.0, 0.0), (600.0, 500.0, math.pi), (500.0, 150.0, 0.0)])
    bare = _episode(env, None, 0, poses, policy="straight")
    assert bare["crash_cause"] == "separation"
    overrides = shield.n_overridden
    m = _episode(env, shield, 0, poses, policy="straight")
    assert shield.n_overridden > overrides
    assert not m["crashed"] and m["truncated"]
    assert m["separation_min_m"] >= FLEET.min_separation_m
    # Closer than ~155 m no plan of the shield's family avoids the collision: it says so.
    shield.filter(_vector([(430.0, 500.0, 0.0), (570.0, 500.0, math.pi), (500.0, 150.0, 0.0)]),
                  np.ones(3, np.int64))
    assert shield.last_status[0] == STATUS_UNSAFE


def test_cost_of_a_filter_call_for_16_envs(shield: SafetyShield, env: FleetCoverageEnv) -> None:
    """Time per call for 16 envs × 3 drones, on states of random-policy episodes (about a
    quarter of whose proposals need an override; a trained policy's need fewer)."""
    states: list = []
    for seed in range(4):
        _episode(env, shield, seed, states=states)
    vec = np.stack([s[0] for s in states])
    prop = np.stack([s[1] for s in states])
    rng = np.random.default_rng(0)
    times = []
    for _ in range(60):
        idx = rng.choice(len(vec), 16, replace=False)
        t0 = time.perf_counter()
        shield.filter(vec[idx], prop[idx])
        times.append(time.perf_counter() - t0)
    t = np.array(times) * 1e3
    print(f"\nSafetyShield.filter, 16 envs x 3 drones: median {np.median(t):.2f} ms, "
          f"mean {t.mean():.2f} ms, max {t.max():.2f} ms")
    assert np.median(t) < 50.0  # loose: a regression guard, not a benchmark


def test_other_fleets_and_bad_input() -> None:
    one = SafetyShield(Fleet(n_drones=1), (MAP, 800.0))
    v = np.array([0.5, 690.0 / 800.0, 1.0, 0.0], np.float32)  # 110 m from the north border
    safe, over = one.filter(v, np.array([1]))
    assert over[0] and safe[0] in (0, 2) and one.last_status[0] in (STATUS_SAFE,
                                                                    STATUS_SAFE_NO_MARGIN)
    sh = SafetyShield(FLEET, MAP, horizon_decisions=1)
    out, _ = sh.filter(np.tile(_vector([(300.0, 300.0, 0.3), *OTHERS]), (2, 1)),
                       np.array([[0, 1, 2], [2, 2, 2]], np.int32))
    assert out.dtype == np.int32 and out.tolist() == [[0, 1, 2], [2, 2, 2]]
    with pytest.raises(ValueError, match="vector_obs"):
        sh.filter(np.zeros(5, np.float32), np.ones(3, np.int64))
    with pytest.raises(ValueError, match="actions"):
        sh.filter(np.zeros((2, 12), np.float32), np.ones(3, np.int64))
    with pytest.raises(ValueError, match="actions"):
        sh.filter(np.zeros(12, np.float32), np.array([0, 1, 3]))
    with pytest.raises(ValueError, match="map_size_m"):
        SafetyShield(FLEET, 0.0)
    with pytest.raises(ValueError, match="horizon_decisions"):
        SafetyShield(FLEET, MAP, horizon_decisions=0)
    with pytest.raises(ValueError, match="n_drones"):
        SafetyShield(Fleet(n_drones=7), MAP)
    with pytest.raises(ValueError, match="border_margin_m"):
        SafetyShield(FLEET, MAP, border_margin_m=-1.0)
