"""BatchedFleetVecEnv: SB3 conventions and equality with the single env under the same seed."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3.common.utils import safe_mean

from floodrl.sim import FleetCoverageEnv, make_tile
from floodrl.sim.vec_env import BatchedFleetVecEnv
from floodrl.tile import variant


@pytest.fixture(scope="module")
def tiles() -> list:
    return [make_tile("village", seed=s) for s in range(3)]


def test_matches_single_env_with_auto_reset(tiles: list) -> None:
    n_envs, seed, n_steps = 3, 100, 90  # long enough for every copy to finish an episode
    venv = BatchedFleetVecEnv(tiles, n_envs, seed=seed)
    singles = [FleetCoverageEnv(tiles) for _ in range(n_envs)]
    obs = venv.reset()
    s_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    for i in range(n_envs):
        np.testing.assert_array_equal(obs["image"][i], s_obs[i]["image"])
        np.testing.assert_array_equal(obs["vector"][i], s_obs[i]["vector"])
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(n_steps):
        actions = rng.integers(0, 3, (n_envs, 3))
        obs, rewards, dones, infos = venv.step(actions)
        assert obs["image"].dtype == np.uint8 and rewards.dtype == np.float32
        for i, env in enumerate(singles):
            o, r, term, trunc, info = env.step(actions[i])
            assert rewards[i] == pytest.approx(r, rel=1e-6, abs=1e-6)
            assert dones[i] == (term or trunc)
            if dones[i]:
                ends += 1
                term_obs = infos[i]["terminal_observation"]
                np.testing.assert_array_equal(term_obs["image"], o["image"])
                np.testing.assert_array_equal(term_obs["vector"], o["vector"])
                assert infos[i]["TimeLimit.truncated"] == (trunc and not term)
                for key, value in info["metrics"].items():
                    np.testing.assert_array_equal(infos[i]["metrics"][key], value)
                ep = infos[i]["episode"]
                assert ep["l"] == len(info["metrics"]["coverage_curve"]) - 1
                assert set(ep) == {"r", "l", "t"}
                o, _ = env.reset()  # the single env's RNG continues, as the copy's does
            else:
                assert infos[i] == {}
            np.testing.assert_array_equal(obs["image"][i], o["image"])
            np.testing.assert_array_equal(obs["vector"][i], o["vector"])
    assert ends >= n_envs


def test_vec_env_api(tiles: list) -> None:
    venv = BatchedFleetVecEnv(tiles, 2, spawn_mode="gaussian_formation")
    assert venv.num_envs == 2
    assert venv.observation_space["image"].shape == (12, 96, 96)
    assert venv.get_attr("render_mode") == [None, None]
    assert venv.env_is_wrapped(object) == [False, False]  # type: ignore[arg-type]
    venv.seed(5)
    venv.set_options({"tile_index": 2})
    venv.reset()
    assert venv.reset_infos[0]["tile_index"] == 2 and venv.reset_infos[1]["tile_index"] == 2
    first = venv.trajectory(0)[0].copy()
    venv.seed(5)
    venv.set_options({"tile_index": 2})
    venv.reset()
    np.testing.assert_array_equal(venv.trajectory(0)[0], first)
    venv.step(np.ones((2, 3), np.int64))
    assert venv.env_method("trajectory", indices=[1])[0].shape == (5, 3, 3)
    images = venv.get_images()
    assert len(images) == 2 and images[0] is not None and images[0].shape == (500, 500, 3)
    with pytest.raises(AttributeError):
        venv.env_method("fly_away")
    with pytest.raises(ValueError, match="unknown spawn"):
        BatchedFleetVecEnv(tiles, 2, spawn_mode="nope")


def test_sb3_monitor_style_episode_info(tiles: list) -> None:
    venv = BatchedFleetVecEnv(tiles, 4, seed=0)
    venv.reset()
    returns = []
    for _ in range(60):
        _, _, dones, infos = venv.step(np.random.default_rng(1).integers(0, 3, (4, 3)))
        returns += [info["episode"]["r"] for info in infos if "episode" in info]
    assert returns and np.isfinite(safe_mean(returns))


@pytest.mark.parametrize("variants", [False, True], ids=["tiles", "dihedral_variants"])
def test_state_round_trip_continues_the_episodes_in_flight(tiles: list, variants: bool) -> None:
    """The restored bank plays the saved tiles (and variants: their planes' slots and turns
    follow the tile index) and continues exactly."""
    if variants:
        tiles = [variant(tiles[0], 3), variant(tiles[1], 6), tiles[2], variant(tiles[2], 1)]
    n_envs, rng = 3, np.random.default_rng(1)
    source = BatchedFleetVecEnv(tiles, n_envs, seed=7)
    source.reset()
    for _ in range(40):  # past the first episode ends: fresh tiles and spawns drawn
        source.step(rng.integers(0, 3, (n_envs, 3)))
    state = source.get_state()
    assert isinstance(state["sim/cov"], np.ndarray) and state["sim/cov"].shape[0] == n_envs
    assert len(state["rngs"]) == n_envs and isinstance(state["rngs"][0], dict)
    target = BatchedFleetVecEnv(tiles, n_envs, seed=99)  # other seeds, never reset
    target.seed(5)  # a pending seed is dropped by set_state
    target.set_state(state)
    for _ in range(60):
        actions = rng.integers(0, 3, (n_envs, 3))
        want, got = source.step(actions), target.step(actions)
        for key in ("image", "vector"):
            np.testing.assert_array_equal(got[0][key], want[0][key])
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_array_equal(got[2], want[2])
        for a, b in zip(got[3], want[3], strict=True):
            assert a.keys() == b.keys()
            if "metrics" in a:
                assert a["metrics"]["tile_id"] == b["metrics"]["tile_id"]
                assert a["episode"]["r"] == b["episode"]["r"]
    assert source.get_state()["rngs"] == target.get_state()["rngs"]


def test_a_state_of_another_bank_is_refused(tiles: list) -> None:
    state = BatchedFleetVecEnv(tiles, 2, seed=0).get_state()
    with pytest.raises(ValueError, match=r"env state sim/poses: expected shape \(3, 3, 3\)"):
        BatchedFleetVecEnv(tiles, 3, seed=0).set_state(state)
