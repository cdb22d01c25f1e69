"""Behaviour cloning: recorded demonstrations and a policy that learns to copy them."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO

from floodrl.config import ConfigError, Params, Ppo, Train, from_dict
from floodrl.experiment.imitation import clone_behaviour, collect_demonstrations
from floodrl.experiment.train import make_training_env, train_agent, training_tile_list
from floodrl.planners.lawnmower import LawnmowerPlanner
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim.fixtures import make_tile

TILE_PX = 300


def _params(**train: object) -> Params:
    params = Params()
    return dataclasses.replace(
        params, fleet=dataclasses.replace(params.fleet, horizon_s=12.0),
        ppo=Ppo(n_steps=32, batch_size=64, n_epochs=1),
        train=Train(**{"total_timesteps": 128, "n_envs": 4, "eval_every_steps": 128,
                       "checkpoint_every_steps": 128, "eval_seeds": 1, "progress_bar": False,
                       "torch_threads": 1, "device": "cpu", "val_augment": False,
                       **train}))  # type: ignore[arg-type]


class _Turner:
    """A teacher that always turns drone 0 left and flies the others straight."""

    def predict(self, obs: dict[str, np.ndarray], **_: Any) -> tuple[np.ndarray, None]:
        actions = np.ones((len(obs["vector"]), 3), np.int64)
        actions[:, 0] = 0
        return actions, None


def test_demonstrations_record_every_decision_of_the_teacher() -> None:
    params = _params()
    tiles = [make_tile("village", TILE_PX, 1), make_tile("empty", TILE_PX, 2)]

    def lawnmower(bank: Sequence[Any]) -> LawnmowerPlanner:
        return LawnmowerPlanner(params.fleet, params.sensor, TILE_PX * 2.0)

    demos = collect_demonstrations(tiles, lawnmower, 3, params, seed=0, n_envs=2)
    assert demos.episodes == 4  # two rounds of two envs
    # 12 s at 0.8 s per decision: 15 decisions an episode unless one crashes.
    assert 4 <= len(demos) <= 4 * 15
    assert demos.image.shape == (len(demos), 12, 96, 96) and demos.image.dtype == np.uint8
    assert demos.vector.shape == (len(demos), 12)
    assert demos.actions.shape == (len(demos), 3) and set(np.unique(demos.actions)) <= {0, 1, 2}
    with pytest.raises(ValueError, match="imitation"):
        collect_demonstrations([], lawnmower, 3, params, seed=0)


def test_cloning_copies_a_simple_teacher() -> None:
    params = _params()
    tiles = [make_tile("village", TILE_PX, 1)]
    demos = collect_demonstrations(tiles, lambda bank: _Turner(), 4, params, seed=0, n_envs=4)
    model = PPO(FleetPolicy, make_training_env(tiles, params, 0), n_steps=8, batch_size=8,
                policy_kwargs=policy_kwargs("fast"), device="cpu", seed=0)
    history = clone_behaviour(model.policy, demos, epochs=6, batch_size=32,
                              learning_rate=3e-3, seed=0)
    assert history[-1]["loss"] < history[0]["loss"]
    assert history[-1]["accuracy"] > 0.95


def test_imitation_needs_a_teacher(tmp_path: Path) -> None:
    params = _params(imitation="greedy", imitation_episodes=2, imitation_epochs=1)
    tiles = [make_tile("village", TILE_PX, 1)]
    with pytest.raises(ValueError, match="no teacher"):
        train_agent(tiles, tiles, params, tmp_path / "agent.zip", tmp_path / "ckpt")
    with pytest.raises(ConfigError, match="train.imitation"):
        from_dict(Train, {"imitation": "oracle"}, "train")


@pytest.mark.slow
def test_training_starts_from_the_cloned_teacher(tmp_path: Path) -> None:
    params = _params(imitation="greedy", imitation_episodes=4, imitation_epochs=2)
    tiles = [make_tile("village", TILE_PX, 1), make_tile("empty", TILE_PX, 2)]
    result = train_agent(tiles, tiles, params, tmp_path / "agent.zip", tmp_path / "ckpt",
                         teacher=lambda bank: _Turner())
    assert result.num_timesteps == 128
    import json

    report = json.loads((tmp_path / "ckpt" / "state.json").read_text())["imitation"]
    assert report["teacher"] == "greedy" and report["decisions"] > 0
    assert len(report["history"]) == 2


@pytest.mark.slow
def test_dagger_rounds_fit_their_own_epochs(tmp_path: Path) -> None:
    params = _params(imitation="greedy", imitation_episodes=4, imitation_epochs=2,
                     dagger_rounds=2, dagger_episodes=4, dagger_epochs=1)
    tiles = [make_tile("village", TILE_PX, 1), make_tile("empty", TILE_PX, 2)]
    train_agent(tiles, tiles, params, tmp_path / "agent.zip", tmp_path / "ckpt",
                teacher=lambda bank: _Turner())
    import json

    report = json.loads((tmp_path / "ckpt" / "state.json").read_text())["imitation"]
    assert len(report["history"]) == 2 + 1 + 1
    assert report["episodes"] == 4 + 4 + 4 and report["dagger_rounds"] == 2


def test_dagger_labels_the_states_the_pilot_flies() -> None:
    # The pilot flies everything straight, the teacher labels drone 0 "left": the recorded
    # actions are the teacher's, the states the pilot's (drone 0 never turns).
    class _Straight:
        def predict(self, obs: dict[str, np.ndarray], **_: Any) -> tuple[np.ndarray, None]:
            return np.ones((len(obs["vector"]), 3), np.int64), None

    tiles = [make_tile("village", size_px=TILE_PX, seed=1)]
    params = _params()
    demos = collect_demonstrations(tiles, lambda bank: _Turner(), 2, params, seed=0, n_envs=2,
                                   pilot=_Straight())
    assert (demos.actions[:, 0] == 0).all()
    # Straight flight keeps each drone's heading: drone 0 has one heading per episode.
    headings = np.round(np.arctan2(demos.vector[:, 2], demos.vector[:, 3]), 4)
    assert len(demos) > 2 and len(np.unique(headings)) <= 2
    both = demos + demos
    assert len(both) == 2 * len(demos) and both.episodes == 2 * demos.episodes


def test_demonstrations_stored_at_the_input_size_give_the_same_features() -> None:
    tiles = [make_tile("village", size_px=TILE_PX, seed=1)]
    params = _params()
    env = make_training_env(tiles, params, seed=0)
    model = PPO(FleetPolicy, env, n_steps=32, batch_size=64, device="cpu",
                policy_kwargs=policy_kwargs("fast"))
    extractor = model.policy.features_extractor
    full = collect_demonstrations(tiles, lambda bank: _Turner(), 1, params, seed=0, n_envs=1)
    small = collect_demonstrations(tiles, lambda bank: _Turner(), 1, params, seed=0, n_envs=1,
                                   resample=extractor.resample)
    assert small.image.shape[-2:] == (32, 32) and small.image.dtype == np.uint8
    with th.no_grad():
        a = extractor({"image": th.as_tensor(full.image[:5]),
                       "vector": th.as_tensor(full.vector[:5])})
        b = extractor({"image": th.as_tensor(small.image[:5]),
                       "vector": th.as_tensor(small.vector[:5])})
    th.testing.assert_close(a, b)


def test_demonstrations_append_in_place_and_copy_when_they_must() -> None:
    params = _params(augment="dihedral", damaged_tile_repeat=2)
    village, empty = make_tile("village", TILE_PX, 1), make_tile("empty", TILE_PX, 2)
    entries = training_tile_list([village, empty], params)
    listed = list(entries)  # the same entries as variant views: the list path
    first = collect_demonstrations(entries, lambda bank: _Turner(), 4, params, seed=3, n_envs=2)
    again = collect_demonstrations(listed, lambda bank: _Turner(), 4, params, seed=3, n_envs=2)
    np.testing.assert_array_equal(first.image, again.image)
    np.testing.assert_array_equal(first.vector, again.vector)
    more = collect_demonstrations(entries, lambda bank: _Turner(), 2, params, seed=4, n_envs=2)
    n, m = len(first), len(more)
    both = first + more
    assert both.image.base is first.image.base  # appended where the recording reserved rows
    assert len(first) == n and both.episodes == first.episodes + more.episodes
    np.testing.assert_array_equal(both.image, np.concatenate([again.image, more.image]))
    np.testing.assert_array_equal(both.actions, np.concatenate([again.actions, more.actions]))
    other = first + first  # ``first`` is no longer the latest: copied, ``both`` untouched
    assert other.image.base is not first.image.base and len(other) == 2 * n
    np.testing.assert_array_equal(both.image[n:], more.image)
    np.testing.assert_array_equal(other.image[n:], again.image)
    plain = dataclasses.replace(more, rows=None)
    grown = plain + plain + plain  # without a reserve: one copy, then in place
    assert len(grown) == 3 * m and grown.rows is not None and grown.rows.capacity == 4 * m
    np.testing.assert_array_equal(grown.vector[2 * m:], more.vector)
