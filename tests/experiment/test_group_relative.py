"""Group-relative updates: advantages within a group of flights from one start, the update, and
the training phase after the clone."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

from floodrl.config import Params, Ppo, Train
from floodrl.experiment.group_relative import fly_groups, group_advantages, group_relative_update
from floodrl.experiment.train import agent_label, train_agent
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim.env import FleetCoverageEnv
from floodrl.sim.fixtures import make_tile

TILE_PX = 300


def _params() -> Params:
    params = Params()
    return dataclasses.replace(
        params, fleet=dataclasses.replace(params.fleet, horizon_s=8.0),
        ppo=Ppo(n_steps=32, batch_size=64, n_epochs=1),
        train=Train(total_timesteps=128, n_envs=4, progress_bar=False, torch_threads=1,
                    device="cpu", val_augment=False))


def _tiles() -> list[Any]:
    return [make_tile("village", TILE_PX, 1), make_tile("empty", TILE_PX, 2)]


def _policy(tiles: list[Any], params: Params, seed: int = 0) -> FleetPolicy:
    env = FleetCoverageEnv(tiles, fleet=params.fleet, sensor=params.sensor,
                           observation=params.observation, reward=params.reward,
                           spawn=params.spawn)
    th.manual_seed(seed)
    policy = FleetPolicy(env.observation_space, env.action_space, lambda _: 0.0,
                         **policy_kwargs("fast"))
    policy.set_training_mode(False)
    return policy


def test_advantages_are_standardised_within_each_group() -> None:
    adv = group_advantages(np.array([[1.0, 2.0, 3.0], [5.0, 5.0, 5.0], [0.0, 4.0, 2.0]]))
    s = np.sqrt(2.0 / 3.0)  # population std of (1, 2, 3)
    np.testing.assert_allclose(adv[0], [-1 / s, 0.0, 1 / s], rtol=1e-5)
    np.testing.assert_array_equal(adv[1], [0.0, 0.0, 0.0])  # equal returns: nothing to learn
    np.testing.assert_allclose(adv[2], [-2 / np.sqrt(8 / 3), 2 / np.sqrt(8 / 3), 0.0], rtol=1e-5)


def test_groups_share_their_start_and_their_flights_carry_the_group_advantage() -> None:
    params, tiles = _params(), _tiles()
    policy = _policy(tiles, params)
    batch = fly_groups(policy, tiles, params, n_starts=4, k=3, seed=0, group=2,
                       resample=policy.features_extractor.resample)
    assert batch.image.dtype == np.uint8 and batch.image.shape[2:] == (32, 32)
    assert len(batch.advantages) == len(batch.actions) == len(batch.vector)
    # Each of the 4 starts: 3 sampled flights recorded (plus one argmax flight not recorded).
    assert batch.decisions > len(batch.advantages)
    assert abs(float(batch.advantages.mean())) < 1.0
    with pytest.raises(ValueError, match="at least 2 samples"):
        fly_groups(policy, tiles, params, n_starts=1, k=1, seed=0)


def test_equal_returns_leave_the_policy_at_its_start() -> None:
    """Zero advantages (a group of equal returns) and no KL term: no gradient, no change."""
    params, tiles = _params(), _tiles()
    policy = _policy(tiles, params)
    batch = fly_groups(policy, tiles, params, n_starts=2, k=2, seed=1, group=2,
                       resample=policy.features_extractor.resample)
    batch.advantages[:] = 0.0
    before = copy.deepcopy(policy.state_dict())
    stats = group_relative_update(policy, copy.deepcopy(policy), batch, epochs=1,
                                  batch_size=64, learning_rate=1e-3, clip_range=0.2,
                                  kl_coef=0.0, seed=0)
    assert stats["kl"] == pytest.approx(0.0, abs=1e-6)  # the reference is the start
    for key, value in policy.state_dict().items():
        assert th.equal(value, before[key]), key


def test_the_update_moves_the_policy_towards_the_better_flights() -> None:
    params, tiles = _params(), _tiles()
    policy = _policy(tiles, params)
    batch = fly_groups(policy, tiles, params, n_starts=2, k=4, seed=2, group=2,
                       resample=policy.features_extractor.resample)
    reference = copy.deepcopy(policy)
    obs = {"image": th.as_tensor(batch.image), "vector": th.as_tensor(batch.vector)}
    actions = th.as_tensor(batch.actions)
    adv = th.as_tensor(batch.advantages)
    with th.no_grad():
        before = float((policy.get_distribution(obs).log_prob(actions) * adv).mean())
    group_relative_update(policy, reference, batch, epochs=3, batch_size=64, learning_rate=1e-3,
                          clip_range=0.2, kl_coef=0.0, seed=0)
    with th.no_grad():
        after = float((policy.get_distribution(obs).log_prob(actions) * adv).mean())
    assert after > before  # more likely where the advantage is positive


def test_training_with_group_relative_updates_validates_each_iteration(tmp_path: Path) -> None:
    """Clone → 2 GRPO iterations → PPO: validations at 0, after each iteration, then PPO's."""
    base = _params()
    params = dataclasses.replace(base, train=dataclasses.replace(
        base.train, imitation="greedy", imitation_episodes=4, imitation_epochs=1,
        grpo_iterations=2, grpo_starts=2, grpo_samples=2, grpo_epochs=1,
        total_timesteps=400, eval_every_steps=128, checkpoint_every_steps=128, eval_seeds=1))
    tiles = _tiles()

    class Straight:
        def predict(self, obs: dict[str, np.ndarray], **_: Any) -> tuple[np.ndarray, None]:
            return np.ones((len(obs["vector"]), 3), np.int64), None

    result = train_agent(tiles, tiles[:1], params, tmp_path / "agent.zip", tmp_path / "ckpt",
                         teacher=lambda bank: Straight(), clone_path=tmp_path / "clone.zip")
    steps = [row["step"] for row in result.history]
    assert steps[0] == 0 and 0 < steps[1] < steps[2]
    assert len(steps) >= 4 and steps[3] >= steps[2] + 128
    assert result.num_timesteps >= 400
    label = agent_label(params, result)
    assert label in ("greedy clone", "greedy clone + GRPO", "greedy clone + GRPO + PPO")
