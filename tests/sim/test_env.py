"""FleetCoverageEnv: API checks, closed-form physics, observations, rewards, bad input."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from floodrl.config import ConfigError, Fleet, Observation, Reward, Sensor
from floodrl.sim import ENV_ID, FleetCoverageEnv, make_tile
from floodrl.sim.env import FLOOD_VALUE, flood_damage_layer
from floodrl.tile import Tile

STRAIGHT = np.array([1], np.int64)
LEFT = np.array([0], np.int64)
RIGHT = np.array([2], np.int64)


@pytest.fixture(scope="module")
def village() -> Tile:
    return make_tile("village", seed=3)


@pytest.fixture(scope="module")
def empty() -> Tile:
    return make_tile("empty", seed=0)


def _one(tile: Tile, **fleet: float) -> FleetCoverageEnv:
    return FleetCoverageEnv([tile], fleet=Fleet(n_drones=1, **fleet))  # type: ignore[arg-type]


def _run(env: FleetCoverageEnv, action: np.ndarray) -> tuple[int, bool, bool, dict]:
    steps = 0
    while True:
        _, _, term, trunc, info = env.step(action)
        steps += 1
        if term or trunc:
            return steps, term, trunc, info


# ---- API -----------------------------------------------------------------------------------
def test_gymnasium_check_env(village: Tile) -> None:
    env = gym.make(ENV_ID, tiles=[village], render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)


def test_import_floodrl_registers_the_env() -> None:
    """``import floodrl`` alone registers the id, without importing the simulator."""
    code = ("import sys, gymnasium, floodrl; "
            "assert floodrl.ENV_ID == 'floodrl/FleetCoverage-v0' in gymnasium.registry; "
            "assert 'floodrl.sim' not in sys.modules, 'registration imported the simulator'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[2])


def test_make_without_arguments_and_check_env() -> None:
    """The README's one-liner: a working env on a generated tile, as Gymnasium checks it."""
    env = gym.make(ENV_ID)
    assert env.unwrapped.sim.tiles[0].tile_id == "fixture-village-0"  # type: ignore[attr-defined]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    _, reward, _, _, _ = env.step(np.ones(3, np.int64))
    assert obs in env.observation_space and np.isfinite(reward)


def test_sb3_check_env(village: Tile) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(FleetCoverageEnv([village]), warn=True)


def test_spaces(village: Tile) -> None:
    env = FleetCoverageEnv([village])
    obs, info = env.reset(seed=0)
    assert env.observation_space["image"].shape == (12, 96, 96)
    assert env.observation_space["image"].dtype == np.uint8
    assert env.observation_space["vector"].shape == (12,)
    assert env.observation_space["vector"].dtype == np.float32
    assert list(env.action_space.nvec) == [3, 3, 3]
    assert obs in env.observation_space
    assert info["tile_id"] == village.tile_id


# ---- physics against closed forms ----------------------------------------------------------
def test_turn_radius_and_direction(empty: Tile) -> None:
    env = _one(empty)
    env.reset(options={"poses": [[500.0, 400.0, 0.0]]})
    for _ in range(30):  # 30 decisions x 4 steps x 0.2 s = 24 s = one full circle at 15 deg/s
        env.step(LEFT)
    traj = env.trajectory.astype(np.float64)
    assert traj.shape == (121, 1, 3)
    pts = traj[:, 0, :2]
    # Left turns counter-clockwise: heading east, the drone first moves north.
    assert pts[10, 1] > 400.0
    centre = pts[:-1].mean(axis=0)
    radius = np.linalg.norm(pts - centre, axis=1)
    assert abs(radius.mean() - 95.5) < 0.05  # v / omega = 25 / 0.2618 = 95.49 m
    assert radius.std() < 1e-3
    assert np.allclose(pts[-1], pts[0], atol=1e-3)  # 360 deg after 24 s
    assert centre[1] > 400.0  # centre on the left (north) of an east-bound drone

    env.reset(options={"poses": [[500.0, 600.0, 0.0]]})
    for _ in range(15):  # 180 deg right turn: 191 m to the south
        env.step(RIGHT)
    end = env.trajectory[-1, 0].astype(np.float64)
    assert abs(end[1] - (600.0 - 2 * 95.5)) < 0.2
    assert abs(abs(end[2]) - math.pi) < 1e-6


def test_distance_flown_in_45_s(empty: Tile) -> None:
    env = _one(empty)
    env.reset(options={"poses": [[10.0, 10.0, math.pi / 4]]})
    decisions, term, trunc, info = _run(env, STRAIGHT)
    assert (decisions, term, trunc) == (57, False, True)
    traj = env.trajectory.astype(np.float64)
    assert traj.shape == (226, 1, 3)  # 45 s / 0.2 s = 225 physics steps
    path = np.linalg.norm(np.diff(traj[:, 0, :2], axis=0), axis=1).sum()
    assert abs(path - 1125.0) < 1e-3
    m = info["metrics"]
    assert m["survival_steps"] == 57 and m["survival_s"] == pytest.approx(45.0)
    assert not m["crashed"] and m["crash_cause"] == ""
    assert math.isnan(m["separation_mean_m"]) and math.isnan(m["separation_min_m"])
    assert len(m["coverage_curve"]) == 58
    assert m["curve_time_s"][-1] == pytest.approx(45.0)


def test_crash_at_border_exactly(empty: Tile) -> None:
    env = _one(empty)
    env.reset(options={"poses": [[990.0, 500.0, 0.0]]})  # 995, 1000 (on the border: alive), 1005
    _, reward, term, trunc, info = env.step(STRAIGHT)
    assert term and not trunc
    assert env.trajectory.shape[0] == 4  # crashed at physics step 3 of the decision
    assert env.trajectory[2, 0, 0] == 1000.0
    m = info["metrics"]
    assert m["crashed"] and m["crash_cause"] == "border" and m["survival_steps"] == 0
    assert reward < -Reward().crash + 1.0
    obs = env._obs()
    assert obs in env.observation_space  # the terminal vector is clipped to [0, 1]

    env.reset(options={"poses": [[10.0, 500.0, math.pi]]})  # 5, 0 (alive), -5
    _, _, term, _, info = env.step(STRAIGHT)
    assert term and env.trajectory.shape[0] == 4 and info["metrics"]["crash_cause"] == "border"


def test_crash_below_min_separation_exactly(empty: Tile) -> None:
    env = FleetCoverageEnv([empty], fleet=Fleet(n_drones=2))
    # Head-on: 60 m apart, 50 m after one physics step (not a crash: d < 50 is), 40 m after two.
    env.reset(options={"poses": [[100.0, 500.0, 0.0], [160.0, 500.0, math.pi]]})
    _, _, term, _, info = env.step(np.array([1, 1]))
    assert term
    assert env.trajectory.shape[0] == 3
    m = info["metrics"]
    assert m["crash_cause"] == "separation" and m["separation_min_m"] == pytest.approx(40.0)

    big = make_tile("empty", size_px=600, seed=1)  # 1.2 km: room for 1,125 m north
    env = FleetCoverageEnv([big], fleet=Fleet(n_drones=2))
    env.reset(options={"poses": [[100.0, 10.0, math.pi / 2], [150.0, 10.0, math.pi / 2]]})
    decisions, term, trunc, info = _run(env, np.array([1, 1]))
    assert (decisions, term, trunc) == (57, False, True)
    assert info["metrics"]["separation_min_m"] == 50.0


def test_poses_too_close_rejected(empty: Tile) -> None:
    env = FleetCoverageEnv([empty], fleet=Fleet(n_drones=2))
    with pytest.raises(ValueError, match="min_separation"):
        env.reset(options={"poses": [[100.0, 500.0, 0.0], [149.0, 500.0, 0.0]]})
    with pytest.raises(ValueError, match="outside"):
        env.reset(options={"poses": [[-1.0, 500.0, 0.0], [300.0, 500.0, 0.0]]})


# ---- coverage, observation ------------------------------------------------------------------
def test_coverage_monotone_and_rewarded(village: Tile) -> None:
    reward = Reward()
    env = FleetCoverageEnv([village], reward=reward)
    env.action_space.seed(0)
    flood = village.flood > 0
    damaged = (village.damage >= reward.target_min_grade) & (village.damage < 3)
    destroyed = village.damage == 3
    for seed in range(3):
        env.reset(seed=seed)
        before = env.coverage_grid.copy()
        while True:
            _, r, term, trunc, info = env.step(env.action_space.sample())
            after = env.coverage_grid.copy()
            assert not (before & ~after).any()  # nothing is ever uncovered
            new = after & ~before
            expected = (reward.pixel * new.sum() + reward.flood * (new & flood).sum()
                        + reward.damaged * (new & damaged).sum()
                        + reward.destroyed * (new & destroyed).sum() - reward.time
                        + (0.0 if term else reward.survival) - (reward.crash if term else 0.0)
                        + (reward.completion if trunc else 0.0))
            assert r == pytest.approx(expected, abs=1e-9)
            before = after
            if term or trunc:
                break
        m = info["metrics"]
        assert np.all(np.diff(m["coverage_curve"]) >= 0)
        assert np.all(np.diff(m["discovery_curve"]) >= 0)
        assert m["coverage"] == pytest.approx(after.mean())
        assert m["coverage_curve"][-1] == pytest.approx(m["coverage"], abs=1e-6)
        target = village.damage >= 1
        assert m["discovery"] == pytest.approx((after & target).sum() / target.sum())
        assert m["flood_discovery"] == pytest.approx((after & flood).sum() / flood.sum())


def test_exterior_saturated_in_coverage(empty: Tile) -> None:
    env = _one(empty)
    obs, _ = env.reset(options={"poses": [[20.0, 500.0, math.pi]]})  # 20 m from the west edge
    img = obs["image"]
    rows = np.arange(96)
    # Heading (west) points up: crop row i lies f = (47.5 - i) * step metres ahead.
    out_cov = (47.5 - rows) * (500.0 / 96) > 20.0
    out_lay = (47.5 - rows) * 2.0 > 20.0
    assert (img[3][out_cov] == 255).all()
    assert (img[0][out_lay] == 0).all() and (img[1][out_lay] == 0).all()
    assert (img[0][~out_lay] > 0).any()
    # Behind the drone the coverage window shows the start footprint (255) then unscanned land.
    assert (img[3][-5:] == 0).all()
    # Fully outside the map: all saturated.
    env.sim.poses[0, 0] = (-400.0, 500.0, math.pi)
    assert (env._obs()["image"][3] == 255).all()


def test_crop_orientation_left_is_left(empty: Tile) -> None:
    dem = np.zeros_like(empty.dem)
    # A marker 60-80 m ahead (east) and 0-20 m to the left (north) of a drone at (500, 500).
    dem[500 - 260:500 - 250, 280:290] = 200
    tile = dataclasses.replace(empty, dem=dem)
    env = _one(tile)
    obs, _ = env.reset(options={"poses": [[500.0, 500.0, 0.0]]})
    rows, cols = np.nonzero(obs["image"][0] == 200)
    assert rows.min() == 8 and rows.max() == 17  # f = (47.5 - i) * 2 in [60, 80]
    assert cols.min() == 38 and cols.max() == 47  # u = (j + 0.5 - 48) * 2 in [-20, 0]


def test_observation_rotates_with_map(village: Tile) -> None:
    def rot(tile: Tile) -> Tile:
        return dataclasses.replace(
            tile, tile_id=tile.tile_id + "-rot",
            **{name: np.ascontiguousarray(np.rot90(getattr(tile, name)))
               for name in ("dem", "infra", "flood", "damage", "aoi")},
            dem_m=None,
        )

    rng = np.random.default_rng(5)
    poses = np.array([[312.3, 421.7, 0.37], [611.9, 280.2, 2.9], [455.5, 777.1, -1.2]])
    size = village.size_m[0]
    rotated = np.stack([size - poses[:, 1], poses[:, 0], poses[:, 2] + math.pi / 2], axis=1)
    env_a = FleetCoverageEnv([village])
    env_b = FleetCoverageEnv([rot(village)])
    obs_a, _ = env_a.reset(options={"poses": poses})
    obs_b, _ = env_b.reset(options={"poses": rotated})
    np.testing.assert_array_equal(obs_a["image"], obs_b["image"])
    for _ in range(6):
        action = rng.integers(0, 3, 3)
        obs_a, ra, *_ = env_a.step(action)
        obs_b, rb, *_ = env_b.step(action)
        assert np.mean(obs_a["image"] != obs_b["image"]) < 1e-4
        assert ra == pytest.approx(rb, rel=1e-3)


def test_flood_damage_channel_values() -> None:
    flood = np.array([[0, 1, 0, 1, 0]], np.uint8)
    damage = np.array([[0, 0, 1, 2, 3]], np.uint8)
    assert flood_damage_layer(flood, damage).tolist() == [[0, FLOOD_VALUE, 128, 192, 255]]


def test_wide_layer_window_hides_damage_outside_the_footprint() -> None:
    # All damaged and flooded: an 800 m window shows 255 (destroyed) only in the 192 m centre.
    tile = make_tile("empty", seed=0)
    tile = dataclasses.replace(tile, damage=np.full(tile.shape, 3, np.uint8),
                               flood=np.ones(tile.shape, np.uint8))
    env = FleetCoverageEnv([tile], fleet=Fleet(n_drones=1),
                           observation=Observation(layer_window_m=800.0))
    obs, _ = env.reset(seed=0, options={"poses": np.array([[500.0, 500.0, 0.3]])})
    flood_damage = obs["image"][2]  # 96 px over 800 m
    lo, hi = 48 - 12, 48 + 11  # 192 m / (800 m / 96 px) = 23 px, centred
    inner = np.zeros_like(flood_damage, bool)
    inner[lo:hi + 1, lo:hi + 1] = True
    assert (flood_damage[inner] == 255).all()
    assert set(np.unique(flood_damage[~inner])) <= {0, FLOOD_VALUE}  # 0 off the map
    _raises_one_line("layer_window_m", lambda: Observation(layer_window_m=0.0))


def test_revealed_damage_shows_covered_cells_only() -> None:
    # All destroyed and flooded; one drone flies straight east for 10 decisions.
    tile = make_tile("empty", seed=0)
    tile = dataclasses.replace(tile, damage=np.full(tile.shape, 3, np.uint8),
                               flood=np.ones(tile.shape, np.uint8))
    start = {"poses": np.array([[300.0, 500.0, 0.0]])}

    def fly(tile: Tile, revealed: bool) -> tuple[np.ndarray, np.ndarray]:
        env = FleetCoverageEnv([tile], fleet=Fleet(n_drones=1), observation=Observation(
            layer_window_m=800.0, revealed_damage=revealed))
        obs, _ = env.reset(seed=0, options=start)
        for _ in range(10):
            obs, *_ = env.step(STRAIGHT)
        return obs["image"][2], env.coverage_grid.copy()

    plain, covered = fly(tile, False)
    shown, _ = fly(tile, True)
    # Crop row 0 is ahead: the footprint is rows 36-59, the swath flown (200 m) below it.
    swath = (slice(62, 80), slice(40, 56))
    assert (plain[swath] == FLOOD_VALUE).all() and (shown[swath] == 255).all()
    np.testing.assert_array_equal(shown[:34], plain[:34])  # ahead: nothing covered yet
    # Damage in cells not yet covered does not change the observation.
    hidden = tile.damage.copy()
    hidden[~covered] = 0
    again, _ = fly(dataclasses.replace(tile, damage=hidden), True)
    np.testing.assert_array_equal(again, shown)


# ---- determinism, metrics, render ----------------------------------------------------------
def test_determinism_under_seed(village: Tile) -> None:
    tiles = [village, make_tile("village", seed=4)]

    def episode(seed: int) -> tuple[list, np.ndarray, dict]:
        env = FleetCoverageEnv(tiles, spawn_mode="gaussian_formation")
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        frames = [obs]
        while True:
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            frames.append((obs, r))
            if term or trunc:
                return frames, env.trajectory, info["metrics"]

    f1, t1, m1 = episode(11)
    f2, t2, m2 = episode(11)
    np.testing.assert_array_equal(t1, t2)
    assert len(f1) == len(f2)
    for a, b in zip(f1[1:], f2[1:], strict=True):
        np.testing.assert_array_equal(a[0]["image"], b[0]["image"])
        np.testing.assert_array_equal(a[0]["vector"], b[0]["vector"])
        assert a[1] == b[1]
    for key in m1:
        np.testing.assert_array_equal(m1[key], m2[key])
    _, t3, _ = episode(12)
    assert not np.array_equal(t1[0], t3[0])


def test_metrics_on_empty_tile_are_nan(empty: Tile) -> None:
    env = FleetCoverageEnv([empty], spawn_mode="gaussian_formation")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1, 1, 1]))
    assert info == {}
    _, term, trunc, info = _run(env, np.array([1, 1, 1]))
    m = info["metrics"]
    assert set(m) >= {"tile_id", "coverage", "discovery", "flood_discovery", "survival_steps",
                      "crashed", "crash_cause", "separation_mean_m", "separation_min_m",
                      "discovery_curve", "coverage_curve"}
    assert math.isnan(m["discovery"]) and math.isnan(m["flood_discovery"])
    assert np.isnan(m["discovery_curve"]).all()
    assert m["discovery_curve"].dtype == np.float32
    assert m["separation_min_m"] <= m["separation_mean_m"]
    assert 0.0 < m["coverage"] <= 1.0


def test_tile_index_option_and_render(village: Tile, empty: Tile) -> None:
    env = FleetCoverageEnv([empty, village], render_mode="rgb_array")
    _, info = env.reset(seed=0, options={"tile_index": 1})
    assert info["tile_id"] == village.tile_id
    env.step(np.array([0, 1, 2]))
    frame = env.render()
    assert frame is not None and frame.shape == (500, 500, 3) and frame.dtype == np.uint8
    with pytest.raises(ValueError, match="tile_index"):
        env.reset(options={"tile_index": 2})
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([0, 3, 1]))


def test_step_after_end_raises(empty: Tile) -> None:
    env = _one(empty)
    env.reset(options={"poses": [[995.0, 500.0, 0.0]]})
    env.step(STRAIGHT)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(STRAIGHT)


# ---- bad input -------------------------------------------------------------------------------
def _raises_one_line(match: str, build: object) -> None:
    with pytest.raises(ValueError, match=match) as err:
        build()  # type: ignore[operator]
    assert "\n" not in str(err.value)


def test_bad_input_errors(empty: Tile) -> None:
    bad_shape = dataclasses.replace(empty, infra=np.zeros((400, 400), np.uint8))
    _raises_one_line("shape", lambda: FleetCoverageEnv([bad_shape]))
    bad_dtype = dataclasses.replace(empty, dem=empty.dem.astype(np.float32))
    _raises_one_line("dtype", lambda: FleetCoverageEnv([bad_dtype]))
    nan_dem = empty.dem.astype(np.float32)
    nan_dem[3, 3] = np.nan
    _raises_one_line("NaN", lambda: FleetCoverageEnv([dataclasses.replace(empty, dem=nan_dem)]))
    nan_m = empty.dem_m.copy() if empty.dem_m is not None else None
    assert nan_m is not None
    nan_m[0, 0] = np.nan
    _raises_one_line("NaN", lambda: FleetCoverageEnv([dataclasses.replace(empty, dem_m=nan_m)]))
    _raises_one_line("n_drones", lambda: Fleet(n_drones=0))
    _raises_one_line("footprint", lambda: FleetCoverageEnv([empty],
                                                           sensor=Sensor(footprint_m=1200.0)))
    _raises_one_line("unknown spawn", lambda: FleetCoverageEnv([empty], spawn_mode="random"))
    _raises_one_line("at least one", lambda: FleetCoverageEnv([]))
    _raises_one_line("differs", lambda: FleetCoverageEnv([empty, make_tile("empty", 300)]))
    _raises_one_line("render_mode", lambda: FleetCoverageEnv([empty], render_mode="human"))
    assert issubclass(ConfigError, ValueError)


def test_context_channels_show_the_prior_over_both_windows() -> None:
    # A prior of 1 in the west half: heading north from the centre, both prior channels are
    # 255 on the left of the crop and 0 on the right; 0 (and coverage 255) off the map.
    tile = make_tile("empty", seed=0)
    prior = np.zeros(tile.shape, np.float32)
    prior[:, : tile.shape[1] // 2] = 1.0
    tile = dataclasses.replace(tile, prior=prior)
    env = FleetCoverageEnv([tile], fleet=Fleet(n_drones=2),
                           observation=Observation(context_window_m=2400.0))
    obs, _ = env.reset(seed=0, options={"poses": np.array([[500.0, 500.0, math.pi / 2],
                                                             [700.0, 500.0, math.pi / 2]])})
    assert obs["image"].shape == (14, 96, 96)
    assert env.observation_space["image"].shape == (14, 96, 96)
    local = obs["image"][4]  # drone 0, the layer window: 800 m / 96 px, x = 500 + (j - 47.5)·8.3
    assert local[48, 30] == 255 and local[48, 60] == 0
    assert local[48, 47] == 255 and local[48, 49] == 0
    context = obs["image"][5]  # 25 m per pixel, the tile spans rows/cols 28..67
    assert context[48, 30] == 255 and context[48, 60] == 0
    assert context[5, 5] == 0 and obs["image"][6][5, 5] == 255  # outside the map
    assert obs["image"][6][48, 48] == 255  # the start footprint is covered
    # Drone 1's own four channels come after drone 0's seven.
    np.testing.assert_array_equal(obs["image"][7:11].shape, (4, 96, 96))


def test_context_channels_need_a_prior() -> None:
    _raises_one_line("Tile.prior", lambda: FleetCoverageEnv(
        [make_tile("empty", seed=0)], observation=Observation(context_window_m=2400.0)))
    _raises_one_line("context_window_m", lambda: Observation(context_window_m=-1.0))
