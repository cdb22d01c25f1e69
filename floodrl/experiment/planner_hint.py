"""The greedy planner's advice as an observation: a policy that starts as the planner.

With ``policy.hint_logit`` ``β > 0`` every observation carries ``hint``, uint8 ``(3·N,)``: per
drone ``d`` a one-hot of the action the greedy planner (:mod:`floodrl.planners.greedy`, the
imitation teacher) would take in this state, ``hint[3·d + a] = 1``. The policy adds ``β ·
hint`` to its action logits (:class:`floodrl.policy.FleetPolicy`), and its own action head
starts at zero, so at step 0 its argmax *is* the planner's joint action (the beam search over
drones included) and its sampled actions follow the planner with probability ``e^β / (e^β +
2)``; PPO then learns a correction on top (a residual policy over the planner).

The planner sees what it always sees (:class:`~floodrl.planners.greedy.GreedyPlanner`): the
poses, the prior map of the tile's static layers and the flood/damage channel of the
observation, which shows damage only where the camera looked; it stamps the actions the fleet
flew (not its own proposals), so its record follows a policy that deviates from it. The hidden
damage never reaches the hint (``tests/experiment/test_planner_hint.py`` changes the damage
outside the swath and compares).

Two carriers, one rule (:func:`with_hint`): :class:`HintVecEnv` for training (a VecEnv wrapper
of :class:`~floodrl.sim.vec_env.BatchedFleetVecEnv`) and :class:`HintedAgent` for evaluation
(a controller over a bank of :class:`~floodrl.sim.env.FleetCoverageEnv`, as
:func:`floodrl.experiment.rollout.run_episodes` flies them).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from floodrl.planners.base import Planner
from floodrl.policy.extractors import HINT_KEY

__all__ = ["HINT_KEY", "HintVecEnv", "HintedAgent", "HintedFactory", "hint_space", "one_hot",
           "sim_bank", "with_hint"]

N_ACTIONS = 3


def hint_space(space: spaces.Dict) -> spaces.Dict:
    """``space`` (``image``, ``vector`` ``(4N,)``) with ``hint``: ``Box(0, 1, (3N,), uint8)``."""
    vector = space.spaces["vector"]
    assert vector.shape is not None
    n = int(vector.shape[0]) // 4
    return spaces.Dict({**space.spaces,
                        HINT_KEY: spaces.Box(0, 1, (N_ACTIONS * n,), np.uint8)})


def one_hot(actions: NDArray[np.integer]) -> NDArray[np.uint8]:
    """``(..., N)`` actions in {0, 1, 2} as ``(..., 3N)`` uint8 one-hots, drone-major."""
    act = np.asarray(actions, np.int64)
    out = np.zeros((*act.shape, N_ACTIONS), np.uint8)
    np.put_along_axis(out, act[..., None], 1, axis=-1)
    return out.reshape(*act.shape[:-1], -1)


def with_hint(planner: Planner[Any], obs: dict[str, NDArray[Any]],
              episode_start: NDArray[np.bool_] | None) -> dict[str, NDArray[Any]]:
    """``obs`` (one observation or a batch) with the planner's advice (:data:`HINT_KEY`) for
    this decision; ``episode_start`` as for :meth:`~floodrl.planners.base.Planner.predict`.

    The planner advances its per-env record by one decision (the poses tell it what was flown),
    so call this exactly once per decision of each env, in order.
    """
    actions, _ = planner.predict(obs, episode_start=episode_start)
    return {**obs, HINT_KEY: one_hot(actions)}


class HintVecEnv(VecEnvWrapper):
    """A training VecEnv whose observations carry the planner's advice.

    Args:
        venv: The fleet VecEnv (``Dict(image, vector)`` observations).
        planner: A planner over ``venv.num_envs`` envs; its prior hook must give the prior of
            the tile each env of ``venv`` plays.

    A terminal observation (``infos[i]["terminal_observation"]``, which SB3 only bootstraps the
    value from) carries a zero hint: advising it would advance the planner's record past the
    episode's end.
    """

    def __init__(self, venv: VecEnv, planner: Any) -> None:
        space = venv.observation_space
        if not isinstance(space, spaces.Dict):
            raise ValueError(f"HintVecEnv: expected a Dict observation space, got {space}")
        super().__init__(venv, observation_space=hint_space(space))
        self.planner = planner
        self._zero = np.zeros(self.observation_space[HINT_KEY].shape, np.uint8)  # type: ignore[index]

    def reset(self) -> dict[str, NDArray[Any]]:  # type: ignore[override]
        """Reset every env; the planner starts a new episode in each."""
        obs = self.venv.reset()
        self.planner.reset()
        return with_hint(self.planner, obs, np.ones(self.num_envs, bool))  # type: ignore[arg-type]

    def step_wait(self) -> VecEnvStepReturn:
        """Step every env; an env that finished starts its next episode in the planner too."""
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            terminal = info.get("terminal_observation")
            if terminal is not None:
                info["terminal_observation"] = {**terminal, HINT_KEY: self._zero.copy()}
        return (with_hint(self.planner, obs, np.asarray(dones, bool)),  # type: ignore[arg-type]
                rewards, dones, infos)


class HintedAgent:
    """An evaluation controller: the policy fed the planner's advice (SB3's ``predict``).

    Args:
        agent: A controller whose observation has :data:`HINT_KEY` (the loaded policy).
        planner: The planner built for the bank of environments flown.
    """

    def __init__(self, agent: Any, planner: Any) -> None:
        self.agent = agent
        self.planner = planner

    def predict(self, observation: dict[str, NDArray[Any]], state: Any = None,
                episode_start: NDArray[np.bool_] | None = None,
                deterministic: bool = True) -> tuple[NDArray[Any], Any]:
        """The agent's actions (``(N,)`` or ``(B, N)``) on the observation (one or a batch)
        with the planner's advice added."""
        return self.agent.predict(with_hint(self.planner, observation, episode_start), state,
                                  episode_start, deterministic)  # type: ignore[no-any-return]


class HintedFactory:
    """A method factory (:data:`floodrl.experiment.rollout.MethodFactory`): for each bank of
    environments, the agent with a planner of its own built by ``planner_for(bank)``.

    Attributes:
        agent: The loaded policy (its ``policy`` is the network, for diagnostics).
    """

    def __init__(self, agent: Any, planner_for: Callable[[Sequence[Any]], Any]) -> None:
        self.agent = agent
        self.planner_for = planner_for

    @property
    def policy(self) -> Any:
        """The network of the agent."""
        return self.agent.policy

    def __call__(self, bank: Sequence[Any]) -> HintedAgent:
        return HintedAgent(self.agent, self.planner_for(bank))


class _SimView:
    """What a planner factory reads of an env (``sim.tiles``, ``sim.env_tile[0]``, the map
    size) for env ``index`` of a batched simulator: ``env_tile`` is a live one-element view."""

    def __init__(self, sim: Any, index: int) -> None:
        self.tiles = sim.tiles
        self.env_tile = sim.env_tile[index:index + 1]  # a view: follows the env's resets
        self.map_w, self.map_h, self.res = sim.map_w, sim.map_h, sim.res


class _EnvView:
    def __init__(self, sim: Any, index: int) -> None:
        self.sim = _SimView(sim, index)


def sim_bank(venv: Any) -> list[Any]:
    """The envs of a :class:`~floodrl.sim.vec_env.BatchedFleetVecEnv` (or a wrapper of one) in
    the form planner factories take a bank of :class:`~floodrl.sim.env.FleetCoverageEnv`: one
    view per env of its simulator, giving the tile that env plays."""
    inner = venv
    while not hasattr(inner, "sim") and hasattr(inner, "venv"):
        inner = inner.venv
    sim = getattr(inner, "sim", None)
    if sim is None:
        raise ValueError(f"sim_bank: {type(venv).__name__} has no batched simulator")
    return [_EnvView(sim, i) for i in range(sim.n_envs)]
