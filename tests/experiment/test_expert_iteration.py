"""Expert iteration: best-of-K search keeps, per start, the flight with the highest return."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from floodrl.config import Params, Ppo, Train
from floodrl.experiment.expert_iteration import best_of_k
from floodrl.experiment.train import agent_label, train_agent
from floodrl.sim.fixtures import make_tile

TILE_PX = 300


def _params() -> Params:
    params = Params()
    return dataclasses.replace(
        params, fleet=dataclasses.replace(params.fleet, horizon_s=12.0),
        ppo=Ppo(n_steps=32, batch_size=64, n_epochs=1),
        train=Train(total_timesteps=128, n_envs=4, progress_bar=False, torch_threads=1,
                    device="cpu", val_augment=False))


class _Constant:
    """A deterministic controller: every drone always takes ``action``, drone 0 ``first``."""

    def __init__(self, action: int, first: int | None = None) -> None:
        self.action, self.first = action, action if first is None else first

    def predict(self, obs: dict[str, np.ndarray], **_: Any) -> tuple[np.ndarray, None]:
        actions = np.full((len(obs["vector"]), 3), self.action, np.int64)
        actions[:, 0] = self.first
        return actions, None


def _tiles() -> list[Any]:
    return [make_tile("village", TILE_PX, 1), make_tile("empty", TILE_PX, 2)]


def test_a_policy_equal_to_the_teacher_never_wins() -> None:
    """Samples and teacher fly the same start exactly: equal controllers, equal returns."""
    params = _params()
    straight = _Constant(1)
    result = best_of_k(straight, lambda bank: straight, _tiles(), params, n_starts=4, k=2,
                       seed=0, group=2)
    assert result.starts == 4 and result.demos.episodes == 4
    assert result.policy_wins == 0
    assert result.kept_return == pytest.approx(result.teacher_return)
    assert result.sample_return == pytest.approx(result.teacher_return)
    assert result.demos.image.dtype == np.uint8 and result.demos.image.shape[1:] == (12, 96, 96)
    assert len(result.demos) == result.decisions // 3  # one of the 3 flights of a start kept


def test_each_start_keeps_the_flight_with_the_higher_return() -> None:
    params = _params()
    teacher, policy = _Constant(1), _Constant(1, first=0)  # drone 0 circles left
    result = best_of_k(policy, lambda bank: teacher, _tiles(), params, n_starts=6, k=1,
                       seed=5, group=3)
    assert result.kept_return >= max(result.teacher_return, result.sample_return) - 1e-9
    # Kept flights from the policy are those where drone 0 only ever turned left.
    circling = sum(bool((ep == 0).all()) for ep in _episodes(result))
    assert circling == result.policy_wins


def _episodes(result: Any) -> list[np.ndarray]:
    """Drone 0's actions per kept flight (stored one after another)."""
    return np.split(result.demos.actions[:, 0], np.cumsum(result.lengths)[:-1])


def test_search_rejects_empty_input() -> None:
    params = _params()
    with pytest.raises(ValueError, match="expert iteration"):
        best_of_k(_Constant(1), lambda bank: _Constant(1), [], params, n_starts=1, k=1, seed=0)


def test_training_with_expert_iteration_validates_each_round(tmp_path: Path) -> None:
    """Clone → 2 rounds of search → PPO: a validation at the clone (step 0), one after each
    round at the decisions flown so far, then PPO's; the clone is written for evaluation."""
    base = _params()
    params = dataclasses.replace(base, train=dataclasses.replace(
        base.train, imitation="greedy", imitation_episodes=4, imitation_epochs=1,
        exit_iterations=2, exit_starts=2, exit_samples=2, exit_epochs=1,
        total_timesteps=400, eval_every_steps=128, checkpoint_every_steps=128, eval_seeds=1))
    tiles = _tiles()
    result = train_agent(tiles, tiles[:1], params, tmp_path / "agent.zip", tmp_path / "ckpt",
                         teacher=lambda bank: _Constant(1, first=0),
                         clone_path=tmp_path / "clone.zip")
    steps = [row["step"] for row in result.history]
    assert steps[0] == 0 and steps[1] > 0 and steps[2] > steps[1]
    assert steps[3] >= steps[2] + 128  # PPO's first validation a full interval later
    assert result.num_timesteps >= 400
    assert (tmp_path / "clone.zip").is_file() and (tmp_path / "agent.zip").is_file()
    label = agent_label(params, result)
    assert label.startswith("greedy clone")
    assert label == "greedy clone" if result.best["step"] == 0 else "+" in label
