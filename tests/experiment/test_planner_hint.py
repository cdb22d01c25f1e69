"""The greedy planner's advice as an observation: no hidden damage in it, a policy that starts
as the planner, and a residual policy trained, kept and flown on tiny tiles."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch as th
from scipy.ndimage import binary_dilation

from floodrl.config import Fleet, Greedy, Observation, Params, Sensor, replace
from floodrl.experiment.methods import agent_method, greedy_factory
from floodrl.experiment.planner_hint import (
    HINT_KEY,
    HintVecEnv,
    hint_space,
    one_hot,
    sim_bank,
    with_hint,
)
from floodrl.experiment.prior_channels import fit_prior
from floodrl.experiment.served_agent import ServedAgent, package
from floodrl.experiment.train import make_training_env, train_agent
from floodrl.experiment.validation import validate
from floodrl.planners.greedy import GreedyPlanner
from floodrl.planners.lawnmower import LawnmowerPlanner
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim import FleetCoverageEnv, make_tile

from .test_train import TILE_PX, tiny_params

MAP = 1000.0


def test_one_hot_is_drone_major() -> None:
    assert one_hot(np.array([[0, 2, 1]])).tolist() == [[1, 0, 0, 0, 0, 1, 0, 1, 0]]


def test_the_advice_does_not_see_damage_outside_the_swath() -> None:
    # Two tiles that differ only in damage the camera never covers: the same flight (a
    # Lawnmower pilot, whatever the planner advises) gets the same advice at every decision.
    tile = make_tile("village", seed=3)
    env = FleetCoverageEnv([tile], spawn_mode="gaussian_formation")
    obs, _ = env.reset(seed=2)
    pilot = LawnmowerPlanner(Fleet(), Sensor(), MAP)
    flights = []
    start = True
    while True:
        act, _ = pilot.predict(obs, episode_start=np.array([start]))
        start = False
        flights.append(act)
        obs, _, term, trunc, _ = env.step(act)
        if term or trunc:
            break
    # The crop samples by nearest cell, the coverage grid by cell centre: a seen cell may sit
    # one cell outside the grid, so "never seen" keeps two cells off it.
    seen = binary_dilation(env.coverage_grid, iterations=2)
    assert 0.2 < seen.mean() < 0.95
    damage = tile.damage.copy()
    damage[~seen] = np.where(damage[~seen] > 0, 0, 3)  # every unseen cell flipped
    twin = dataclasses.replace(tile, damage=damage)

    def advice(t: object) -> list[list[int]]:
        e = FleetCoverageEnv([t], spawn_mode="gaussian_formation")  # type: ignore[list-item]
        planner = GreedyPlanner(Fleet(), Sensor(), Observation(), MAP, Greedy(),
                                uniform_prior=0.01)
        o, _ = e.reset(seed=2)
        out = []
        for k, act in enumerate(flights):
            batch = {key: v[None] for key, v in o.items()}
            out.append(with_hint(planner, batch, np.array([k == 0]))[HINT_KEY][0].tolist())
            o, *_ = e.step(act)
        return out

    first, second = advice(tile), advice(twin)
    assert first == second
    assert len({tuple(a) for a in first}) > 1  # the advice changes along the flight


def _tiles() -> tuple[list, list]:  # type: ignore[type-arg]
    train = [make_tile("village", TILE_PX, seed) for seed in (1, 2)]
    val = [make_tile("village", TILE_PX, 3), make_tile("empty", TILE_PX, 4)]
    return train, val


def _hint_params(**train: object) -> Params:
    params = tiny_params(imitation="none", **train)
    return replace(params, policy=replace(params.policy, hint_logit=4.0))


def test_training_envs_carry_the_advice_of_a_planner_on_the_tile_each_env_plays() -> None:
    train, val = _tiles()
    params = _hint_params()
    prior = fit_prior(params, train, val)
    venv = make_training_env(train, params, seed=0)
    hinted = HintVecEnv(venv, greedy_factory(prior, params)(sim_bank(venv)))
    assert hinted.observation_space == hint_space(venv.observation_space)  # type: ignore[arg-type]
    # A second planner fed the same observations gives the same advice.
    twin = greedy_factory(prior, params)(sim_bank(venv))
    obs = hinted.reset()
    starts = np.ones(hinted.num_envs, bool)
    rng = np.random.default_rng(0)
    for _ in range(20):
        mine = with_hint(twin, {k: v for k, v in obs.items() if k != HINT_KEY}, starts)
        assert np.array_equal(mine[HINT_KEY], obs[HINT_KEY])
        assert obs[HINT_KEY].dtype == np.uint8 and (obs[HINT_KEY].reshape(-1, 3, 3)
                                                    .sum(-1) == 1).all()
        obs, _, dones, infos = hinted.step(rng.integers(0, 3, (hinted.num_envs, 3)))
        starts = np.asarray(dones, bool)


def test_an_untrained_residual_policy_takes_the_advised_action() -> None:
    env = FleetCoverageEnv([make_tile("village", TILE_PX, 1)])
    space = hint_space(env.observation_space)
    policy = FleetPolicy(space, env.action_space, lambda _: 0.0,
                         **policy_kwargs("fast", hint_logit=4.0))
    rng = np.random.default_rng(0)
    batch = {k: np.stack([space[k].sample() for _ in range(8)]) for k in space.spaces}
    batch[HINT_KEY] = one_hot(rng.integers(0, 3, (8, 3)))
    actions, _ = policy.predict(batch, deterministic=True)
    assert np.array_equal(one_hot(actions), batch[HINT_KEY])
    obs, _ = policy.obs_to_tensor(batch)
    probs = th.stack([d.probs for d in policy.get_distribution(obs).distribution], 1)  # type: ignore[arg-type, attr-defined]
    expected = np.exp(4.0) / (np.exp(4.0) + 2.0)
    assert probs.max(-1).values.detach().numpy() == pytest.approx(expected, rel=1e-5)


@pytest.mark.slow
def test_a_residual_policy_starts_as_the_planner_and_flies_from_its_file(tmp_path: Path) -> None:
    train, val = _tiles()
    params = _hint_params(total_timesteps=128, eval_every_steps=128)
    prior = fit_prior(params, train, val)
    models = tmp_path / "models"
    models.mkdir()
    prior.save(models / "prior.skops")
    result = train_agent(train, val, params, models / "agent.zip", tmp_path / "ckpt",
                         clone_path=models / "clone.zip",
                         hint_planner=greedy_factory(prior, params))
    assert [row["step"] for row in result.history] == [0.0, 128.0]
    planner = validate(greedy_factory(prior, params), val, params, params.train.eval_seeds)
    start = result.history[0]
    for key in ("coverage", "discovery", "shield_rate"):
        assert start[key] == pytest.approx(planner[key]), key
    # The step-0 policy read back from its file flies as the planner too.
    clone = agent_method(models / "clone.zip", params, val)
    again = validate(clone, val, params, params.train.eval_seeds)
    assert again["discovery"] == pytest.approx(planner["discovery"])
    assert callable(clone) and not hasattr(clone, "predict")
    # Served (MLflow pyfunc), it takes the caller's advice beside the observation.
    folder = tmp_path / "served"
    folder.mkdir()
    env = FleetCoverageEnv(val, fleet=params.fleet, sensor=params.sensor,
                           observation=params.observation, reward=params.reward)
    package(models / "clone.zip", env, folder)
    obs, _ = env.reset(seed=0)
    advice = one_hot(np.array([[0, 2, 1]]))
    served = ServedAgent(folder).predict({**{k: v[None] for k, v in obs.items()},
                                          HINT_KEY: advice})
    assert served.tolist() == [[0, 2, 1]]
    (models / "prior.skops").unlink()
    with pytest.raises(ValueError, match="prior.skops"):
        agent_method(models / "agent.zip", params, val)
    # A prior already read is used as it is: no file is needed.
    assert callable(agent_method(models / "agent.zip", params, val, prior))


def test_a_residual_policy_refuses_imitation_and_a_missing_planner(tmp_path: Path) -> None:
    train, val = _tiles()
    params = _hint_params()
    with pytest.raises(ValueError, match="set train.imitation: none"):
        train_agent(train, val, replace(params, train=replace(params.train,
                                                              imitation="greedy")),
                    tmp_path / "a.zip", tmp_path / "ckpt")
    with pytest.raises(ValueError, match="no planner"):
        train_agent(train, val, params, tmp_path / "a.zip", tmp_path / "ckpt")
