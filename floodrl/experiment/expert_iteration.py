"""Expert iteration after the clone (``train.exit_iterations``; not in the paper).

PPO fine-tuning of the cloned planner changed nothing its validation could see (``best_step``
stayed 0), so the clone is improved by search instead (expert iteration, Anthony et al. 2017;
the improvement operator here is a Monte-Carlo best-of-K, as in "sample, select, distil"):

1. From ``train.exit_starts`` training starts (a training tile drawn as PPO draws them and a
   ``spawn.train`` spawn), fly the teacher (the greedy planner) once and the current policy
   ``train.exit_samples`` times with sampled actions, all from the *same* start.
2. Keep, per start, the flight with the highest episode return (the environment's reward, the
   objective PPO maximises): the teacher's, or the policy's best sample when it beat the
   teacher. The kept flights are at least as good as the teacher on every start.
3. Fit the policy to the kept flights' decisions by maximum likelihood
   (:func:`floodrl.experiment.imitation.clone_behaviour`), starting from its current weights.

Repeated, the policy moves towards its own lucky flights where they beat the teacher, and stays
the teacher's clone elsewhere. Damage reaches the policy only through the return of training
flights (as it reaches PPO); nothing about a flown tile is an input.

All copies fly in one :class:`~floodrl.sim.env.FleetSimulator` (one copy of the tiles' layers);
the teacher sees its envs through :class:`_EnvView`, which exposes what the planners read of an
environment (the tile it plays and the map size).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from numpy.typing import NDArray
from tqdm import tqdm

from floodrl.config import Params, replace
from floodrl.experiment.imitation import Demonstrations, Teacher, distinct_tiles
from floodrl.sim.env import FleetSimulator
from floodrl.tile import Tile


class _SimView:
    """What a planner reads of one env of a shared simulator (``tiles``, ``env_tile[0]``, the
    map size)."""

    def __init__(self, sim: FleetSimulator, env: int) -> None:
        self._sim = sim
        self._env = env
        self.tiles = sim.tiles
        self.map_w, self.map_h, self.res = sim.map_w, sim.map_h, sim.res

    @property
    def env_tile(self) -> NDArray[np.int64]:
        """``(1,)``: the tile index env ``env`` plays."""
        return self._sim.env_tile[self._env:self._env + 1]


class _EnvView:
    """An environment of a bank, as :mod:`floodrl.experiment.methods` reads it (``.sim``)."""

    def __init__(self, sim: FleetSimulator, env: int) -> None:
        self.sim = _SimView(sim, env)


@dataclass
class SearchResult:
    """One round of best-of-K search.

    Attributes:
        demos: The kept flights' decisions (the policy's input size when recorded with
            ``resample``) and actions.
        starts: Starts searched.
        policy_wins: Starts where a policy sample beat the teacher's return.
        teacher_return: Mean episode return of the teacher.
        sample_return: Mean return of the policy's samples.
        kept_return: Mean return of the kept flights.
        decisions: Decisions flown in all (teacher and samples), the environment interaction.
        lengths: ``(starts,)`` decisions of each kept flight, in the order of ``demos``.
    """

    demos: Demonstrations
    starts: int
    policy_wins: int
    teacher_return: float
    sample_return: float
    kept_return: float
    decisions: int
    lengths: NDArray[np.int64]


def best_of_k(policy: Any, teacher: Teacher, tiles: Sequence[Tile], params: Params,
              n_starts: int, k: int, seed: int, group: int = 8,
              resample: Callable[[th.Tensor], th.Tensor] | None = None,
              progress: bool = False) -> SearchResult:
    """Search ``n_starts`` training starts: the teacher once, ``policy`` ``k`` times (sampled).

    Args:
        policy: An SB3 policy (``predict(obs, deterministic=False)``).
        teacher: A factory of the teacher controller for a bank of environments.
        tiles: The training tiles as PPO draws them (repeats weight a tile).
        params: ``fleet``, ``sensor``, ``observation``, ``reward``, ``spawn`` (training spawn;
            the safety shield as in training, ``train.shield``).
        n_starts: Starts searched (rounded up to a multiple of ``group``).
        k: Policy samples per start.
        seed: Seed of the starts (tile draws and spawns).
        group: Starts flown side by side (``group · (k + 1)`` envs in one simulator).
        resample: Optional map of uint8 image batches to the policy's input size (the kept
            decisions are stored that small).
        progress: Show a progress bar of the starts (stderr).

    Returns:
        The :class:`SearchResult`.

    Raises:
        ValueError: Without tiles, starts or samples.
    """
    if not tiles or n_starts < 1 or k < 1:
        raise ValueError("expert iteration: needs tiles, at least one start and one sample")
    distinct, weights = distinct_tiles(tiles)
    fleet = params.fleet
    if fleet.safety_shield and params.train.shield != "env":
        fleet = replace(fleet, safety_shield=False)
    group = max(1, min(group, n_starts))
    n_env = group * (k + 1)  # envs 0 .. group-1: the teacher; then k samples per start
    sim = FleetSimulator(distinct, n_env, fleet, params.sensor, params.observation,
                         params.reward, params.spawn, params.spawn.train)
    controller = teacher([_EnvView(sim, e) for e in range(group)])
    rng = np.random.default_rng(seed)
    rounds = -(-n_starts // group)
    kept: list[list[tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.int64]]]] = []
    teacher_returns: list[float] = []
    sample_returns: list[float] = []
    kept_returns: list[float] = []
    wins = 0
    decisions = 0
    bar = tqdm(total=rounds * group, unit="start", disable=not progress,
               desc="expert iteration: search")
    started = time.perf_counter()
    for _ in range(rounds):
        seeds = rng.integers(2**31, size=group)
        tile_index = rng.choice(len(distinct), size=group, p=weights)
        returns, flights, flown = fly_starts(sim, controller, policy, seeds, tile_index, k,
                                             resample)
        decisions += flown
        for j in range(group):
            samples = returns[group + j * k: group + (j + 1) * k]
            best = int(np.argmax(samples))
            teacher_returns.append(float(returns[j]))
            sample_returns.extend(float(r) for r in samples)
            if samples[best] > returns[j]:
                wins += 1
                kept.append(flights[group + j * k + best])
                kept_returns.append(float(samples[best]))
            else:
                kept.append(flights[j])
                kept_returns.append(float(returns[j]))
        bar.update(group)
    bar.close()
    steps = [d for flight in kept for d in flight]
    demos = Demonstrations(image=np.stack([d[0] for d in steps]),
                           vector=np.stack([d[1] for d in steps]),
                           actions=np.stack([d[2] for d in steps]), episodes=len(kept),
                           seconds=time.perf_counter() - started)
    return SearchResult(demos=demos, starts=len(kept), policy_wins=wins,
                        teacher_return=float(np.mean(teacher_returns)),
                        sample_return=float(np.mean(sample_returns)),
                        kept_return=float(np.mean(kept_returns)), decisions=decisions,
                        lengths=np.array([len(flight) for flight in kept], np.int64))


def fly_starts(sim: FleetSimulator, controller: Any, policy: Any, seeds: NDArray[np.int64],
         tile_index: NDArray[np.int64], k: int,
         resample: Callable[[th.Tensor], th.Tensor] | None
         ) -> tuple[NDArray[np.float64], list[list[tuple[Any, Any, Any]]], int]:
    """One episode from each start: the teacher on envs ``0 … G−1``, ``k`` policy samples per
    start on the others. Returns the episode returns ``(E,)``, each env's recorded decisions
    ``(image, vector, action)`` and the number of decisions flown."""
    group = len(seeds)
    n_env = sim.n_envs
    env_seed = np.concatenate([seeds, np.repeat(seeds, k)])
    env_tile = np.concatenate([tile_index, np.repeat(tile_index, k)])
    for e in range(n_env):  # the same seed gives the same spawn: a start is shared exactly
        sim.reset_env(e, np.random.default_rng(int(env_seed[e])), int(env_tile[e]))
    everyone = np.arange(n_env, dtype=np.int64)
    obs = sim.new_obs(everyone)
    done = np.zeros(n_env, dtype=bool)
    returns = np.zeros(n_env)
    flights: list[list[tuple[Any, Any, Any]]] = [[] for _ in range(n_env)]
    episode_start = np.ones(group, dtype=bool)
    state: Any = None
    flown = 0
    while not done.all():
        actions = np.empty((n_env, sim.n_drones), np.int64)
        teacher_obs = {key: value[:group] for key, value in obs.items()}
        teacher_actions, state = controller.predict(teacher_obs, state=state,
                                                    episode_start=episode_start,
                                                    deterministic=True)
        episode_start = np.zeros(group, dtype=bool)
        actions[:group] = np.asarray(teacher_actions, np.int64)
        sample_obs = {key: value[group:] for key, value in obs.items()}
        with th.no_grad():
            actions[group:] = np.asarray(policy.predict(sample_obs, deterministic=False)[0],
                                         np.int64)
            image = (resample(th.as_tensor(obs["image"])).numpy() if resample is not None
                     else obs["image"])
        live = np.flatnonzero(~done)
        flown += live.size
        for i in live:
            flights[i].append((image[i].copy(), obs["vector"][i].copy(), actions[i].copy()))
        obs = sim.empty_obs(n_env)
        rewards, terminated, truncated = sim.step(actions, obs["image"], obs["vector"])
        returns[live] += rewards[live]
        finished = (terminated | truncated) & ~done
        done |= finished
        for i in np.flatnonzero(finished):
            # A finished env flies on from a fresh start until all are done; it is ignored.
            sim.reset_env(int(i), np.random.default_rng(int(env_seed[i])), int(env_tile[i]))
    return returns, flights, flown
