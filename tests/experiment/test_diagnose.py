"""The diagnosis of a fine-tuned policy against its start: entropy, sampled flights, KL drift."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import pytest
import torch as th

from floodrl.config import Greedy, Params
from floodrl.experiment.diagnose import diagnose, same_weights, teacher_agreement
from floodrl.experiment.planner_hint import HintedFactory, hint_space
from floodrl.experiment.rollout import LoadedAgent
from floodrl.planners.greedy import GreedyPlanner
from floodrl.policy import FleetPolicy, policy_kwargs
from floodrl.sim.env import FleetCoverageEnv
from floodrl.sim.fixtures import make_tile
from floodrl.tile import Tile

TILE_PX = 300


def _params() -> Params:
    params = Params()
    return dataclasses.replace(params, fleet=dataclasses.replace(params.fleet, horizon_s=8.0))


@pytest.fixture(scope="module")
def tiles() -> list[Tile]:
    return [make_tile("village", TILE_PX, 5)]


def _agent(tiles: list[Tile], seed: int, scale: float = 1.0) -> LoadedAgent:
    params = _params()
    env = FleetCoverageEnv(tiles, fleet=params.fleet, sensor=params.sensor,
                           observation=params.observation, reward=params.reward,
                           spawn=params.spawn)
    th.manual_seed(seed)
    policy = FleetPolicy(env.observation_space, env.action_space, lambda _: 0.0,
                         **policy_kwargs("fast"))
    with th.no_grad():
        policy.action_net.weight.mul_(scale)
    policy.set_training_mode(False)
    return LoadedAgent(policy)


def test_a_policy_against_itself_has_no_drift(tiles: list[Tile]) -> None:
    agent = _agent(tiles, 0)
    report = diagnose(agent, agent, tiles, _params(), n_seeds=2)
    assert report["kl_clone_to_agent"] == pytest.approx(0.0, abs=1e-9)
    assert report["argmax_differs"] == 0.0
    assert report["agent"] == report["clone"] and report["clone_is_agent"]
    assert report["n_episodes"] == 2
    for flight in ("argmax", "sampled"):
        assert 0.0 <= report["agent"][flight]["coverage"] <= 1.0
    assert 0.0 < report["agent"]["entropy"] <= math.log(3) + 1e-6


def test_drift_and_entropy_follow_the_weights(tiles: list[Tile]) -> None:
    clone = _agent(tiles, 0)
    other = _agent(tiles, 1, scale=50.0)  # other weights, sharpened logits
    report = diagnose(other, clone, tiles, _params(), n_seeds=1)
    assert not report["clone_is_agent"]
    assert report["kl_clone_to_agent"] > 0.0
    assert report["agent"]["entropy"] < report["clone"]["entropy"]
    assert "clone" not in diagnose(other, None, tiles, _params(), n_seeds=1)


def test_same_weights_tells_a_kept_step_0_model_from_a_trained_one(tiles: list[Tile]) -> None:
    # Two loads of one network (agent.zip and clone.zip where best_step is 0) are the same;
    # other weights, or the same weights under another residual weight, are not.
    assert same_weights(_agent(tiles, 0), _agent(tiles, 0))
    assert not same_weights(_agent(tiles, 0), _agent(tiles, 1))
    assert same_weights(_residual(tiles, 0, 4.0).agent, _residual(tiles, 0, 4.0).agent)
    assert not same_weights(_residual(tiles, 0, 4.0).agent, _residual(tiles, 0, 2.0).agent)


def _greedy(bank: Sequence[Any]) -> GreedyPlanner:
    """A greedy planner (uniform prior) sized for the bank's tiles."""
    sim = bank[0].sim
    params = _params()
    return GreedyPlanner(params.fleet, params.sensor, params.observation,
                         (float(sim.map_w), float(sim.map_h)), Greedy(), uniform_prior=0.01,
                         res=float(sim.res))


def test_teacher_agreement_is_one_for_the_teacher_itself_and_less_for_another(
        tiles: list[Tile]) -> None:
    agent, other = _agent(tiles, 0), _agent(tiles, 1, scale=50.0)
    assert teacher_agreement(agent, lambda _: agent, tiles, _params(), n_seeds=1) == 1.0
    assert teacher_agreement(other, lambda _: agent, tiles, _params(), n_seeds=1) < 1.0
    # A stateful teacher gets its own state and the episode starts: a greedy planner labelling
    # the flight of another greedy planner built the same way agrees at every decision.
    assert teacher_agreement(_greedy, _greedy, tiles, _params(), n_seeds=2) == 1.0
    assert teacher_agreement(agent, _greedy, tiles, _params(), n_seeds=1) < 1.0


def test_the_diagnosis_with_a_teacher_reports_its_flight_and_each_agreement(
        tiles: list[Tile]) -> None:
    clone = _agent(tiles, 0)
    report = diagnose(clone, clone, tiles, _params(), n_seeds=1, teacher=_greedy)
    assert 0.0 <= report["teacher"]["argmax"]["coverage"] <= 1.0
    assert report["agent"]["teacher_agreement"] == report["clone"]["teacher_agreement"]
    assert 0.0 <= report["agent"]["teacher_agreement"] < 1.0
    assert "teacher" not in diagnose(clone, clone, tiles, _params(), n_seeds=1)


def _residual(tiles: list[Tile], seed: int, beta: float, head: float = 0.0) -> HintedFactory:
    """A residual policy over ``_greedy`` (logits ``beta · hint`` plus an action head whose
    weights are ``head`` times random ones: 0 is the policy at step 0)."""
    params = _params()
    env = FleetCoverageEnv(tiles, fleet=params.fleet, sensor=params.sensor,
                           observation=params.observation, reward=params.reward,
                           spawn=params.spawn)
    th.manual_seed(seed)
    policy = FleetPolicy(hint_space(env.observation_space), env.action_space,  # type: ignore[arg-type]
                         lambda _: 0.0, **policy_kwargs("fast", hint_logit=beta))
    with th.no_grad():
        policy.action_net.weight.normal_().mul_(head)
    policy.set_training_mode(False)
    return HintedFactory(LoadedAgent(policy), _greedy)


def test_a_residual_policy_is_diagnosed_on_the_advised_observations(tiles: list[Tile]) -> None:
    # At step 0 the residual's argmax is the planner's action: it agrees with the planner at
    # every decision, and against itself it has no drift.
    start = _residual(tiles, 0, beta=4.0)
    report = diagnose(start, start, tiles, _params(), n_seeds=1, teacher=_greedy)
    assert report["agent"]["teacher_agreement"] == 1.0
    assert report["agent"]["argmax"] == report["teacher"]["argmax"]
    assert report["kl_clone_to_agent"] == pytest.approx(0.0, abs=1e-9)
    expected = -(math.exp(4) * 4 - math.log(math.exp(4) + 2) * (math.exp(4) + 2)) / (
        math.exp(4) + 2)  # the entropy of softmax(4, 0, 0)
    assert report["agent"]["entropy"] == pytest.approx(expected, rel=1e-3)
    # A correction that outweighs the advice drifts from the start and leaves the planner.
    moved = _residual(tiles, 1, beta=0.5, head=50.0)
    report = diagnose(moved, start, tiles, _params(), n_seeds=1, teacher=_greedy)
    assert report["kl_clone_to_agent"] > 0.0 and report["argmax_differs"] > 0.0
    assert report["agent"]["teacher_agreement"] < 1.0
    with pytest.raises(ValueError, match="both be residual policies"):
        diagnose(moved, _agent(tiles, 0), tiles, _params(), n_seeds=1)
