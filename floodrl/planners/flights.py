"""Flights of pose-only controllers on a blank tile: their actions from a given spawn.

A controller that reads only the poses (the Lawnmower and its tuned layouts) flies the same path
on every tile, so what it does from a spawn is found once, in the simulator, on a tile with no
content; the fixed-pattern and prior-Lawnmower baselines fit their schedules that way.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from floodrl.config import Fleet, Observation, Reward, Sensor, Spawn
from floodrl.planners.base import Planner
from floodrl.sim.env import FleetSimulator
from floodrl.tile import Tile


@njit(cache=True, nogil=True)
def _covered_sums(covered: NDArray[np.bool_], weights: NDArray[np.float64],
                  out: NDArray[np.float64]) -> None:
    for c in range(covered.shape[0]):
        acc = 0.0
        for j in range(covered.shape[1]):
            if covered[c, j]:
                acc += weights[j]
        out[c] = acc


def covered_sums(covered: NDArray[np.bool_], weights: NDArray[np.floating]) -> NDArray[np.float64]:
    """``Σ weights`` over the cells each flight covered: ``(C,)`` float64.

    Args:
        covered: ``(C, H, W)`` bool, the cells flight ``c`` covered.
        weights: ``(H, W)`` value of each cell.

    The same sums as ``covered.reshape(C, -1) @ weights.ravel()`` without the ``(C, H·W)``
    float64 copy of ``covered`` that the product makes (252 MB for 126 flights on 500 × 500).
    """
    n_c = covered.shape[0]
    out = np.empty(n_c, np.float64)
    _covered_sums(np.ascontiguousarray(covered).reshape(n_c, int(np.prod(covered.shape[1:]))),
                  np.ascontiguousarray(weights, np.float64).ravel(), out)
    return out


def blank_tile(shape: tuple[int, int], res: float) -> Tile:
    """A tile of ``shape`` ``(H, W)`` pixels of ``res`` metres whose every layer is zero."""
    zeros = np.zeros(shape, np.uint8)
    return Tile("blank", zeros, zeros, zeros, zeros, zeros, resolution_m=res)


def fly_controllers(controllers: Sequence[Planner[Any]], poses: NDArray[np.float64],
                    fleet: Fleet, sensor: Sensor, shape: tuple[int, int],
                    res: float) -> tuple[NDArray[np.int64], FleetSimulator, NDArray[np.bool_]]:
    """Fly each controller from ``poses`` for one episode, all in one simulator.

    Args:
        controllers: ``C`` pose-only controllers (they get ``observation["vector"]`` only).
        poses: ``(N, 3)`` start poses ``(x_m, y_m, θ_rad)`` of every flight.
        fleet, sensor: The physics (with the fleet's shield, when it has one).
        shape: ``(H, W)`` pixels of the blank map.
        res: Its pixel size, metres.

    Returns:
        ``(actions (C, N, n_dec) each controller proposed, straight after its flight ended;
        the simulator with the flights' coverage, trajectories and separation statistics;
        crashed (C,) bool)``.
    """
    n_c = len(controllers)
    sim = FleetSimulator([blank_tile(shape, res)], n_c, fleet, sensor, Observation(), Reward(),
                         Spawn(), "gaussian_formation")
    rng = np.random.default_rng(0)
    for c in range(n_c):
        sim.reset_env(c, rng, 0, poses)
    n = int(fleet.n_drones)
    actions = np.ones((n_c, n, sim.n_dec), np.int64)
    done = np.zeros(n_c, bool)
    crashed = np.zeros(n_c, bool)
    step_actions = np.ones((n_c, n), np.int64)
    vector = np.zeros((n_c, 4 * n), np.float32)
    for t in range(sim.n_dec):
        sim.fill_vector(sim.all_envs, vector)
        for c in range(n_c):
            if done[c]:
                step_actions[c] = 1
                continue
            act, _ = controllers[c].predict({"vector": vector[c]},
                                            episode_start=np.array([t == 0]))
            step_actions[c] = act
        actions[:, :, t] = step_actions
        _, term, trunc = sim.step(step_actions)
        crashed |= term & ~done
        done |= term | trunc
        if done.all():
            break
    return actions, sim, crashed
