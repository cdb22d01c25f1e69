"""Spawn strategies of paper section 4.3.

* ``uniform_sector`` (training): each drone independently enters from one of the four edges
  (drawn uniformly), at a uniform position along it, ``U[edge_margin_m, L − edge_margin_m]``,
  ``sector_depth_m`` inside the edge, heading straight inward.
* ``gaussian_formation`` (testing): the fleet enters through one edge (``formation_edge``, or
  one drawn per episode). Ideal formation points lie ``formation_depth_m`` inside that edge,
  centred on it, ``formation_spacing_m`` apart; each drone gets Gaussian noise along the edge
  (``sigma_lateral_m``) and along its heading (``sigma_longitudinal_m``), clipped to the map,
  and heads straight inward.

Both redraw the whole fleet while any pair is closer than ``min_spawn_separation_m``. Poses are
``(N, 3)`` float64 ``(x_m, y_m, heading_rad)`` in the world frame of :mod:`floodrl.sim.kernels`
(x east, y north, heading counter-clockwise from east).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from floodrl.config import Spawn

SPAWN_MODES = ("uniform_sector", "gaussian_formation")
EDGES = ("north", "east", "south", "west")
_MAX_DRAWS = 1000


def check_spawn_mode(mode: str) -> str:
    """Return ``mode`` if it names a strategy, else raise a one-line ValueError."""
    if mode not in SPAWN_MODES:
        raise ValueError(
            f"spawn_mode: unknown spawn {mode!r}; expected one of {', '.join(SPAWN_MODES)}"
        )
    return mode


def check_spawn_feasible(
    mode: str, n_drones: int, map_w: float, map_h: float, spawn: Spawn
) -> None:
    """Raise ValueError when ``mode`` cannot place ``n_drones`` on a ``map_w × map_h`` m map."""
    check_spawn_mode(mode)
    short = min(map_w, map_h)
    if mode == "uniform_sector":
        if 2 * spawn.edge_margin_m >= short:
            raise ValueError(f"spawn.edge_margin_m={spawn.edge_margin_m} leaves no room on a "
                             f"{map_w:g}×{map_h:g} m map")
        if spawn.sector_depth_m >= short:
            raise ValueError(f"spawn.sector_depth_m={spawn.sector_depth_m} is outside a "
                             f"{map_w:g}×{map_h:g} m map")
    else:
        edges = EDGES if spawn.formation_edge == "random" else (spawn.formation_edge,)
        for edge in edges:
            length = map_w if edge in ("north", "south") else map_h
            depth = map_h if edge in ("north", "south") else map_w
            if (n_drones - 1) * spawn.formation_spacing_m > length:
                raise ValueError(
                    f"spawn.formation_spacing_m={spawn.formation_spacing_m}: {n_drones} drones "
                    f"do not fit along the {length:g} m {edge} edge"
                )
            if spawn.formation_depth_m >= depth:
                raise ValueError(f"spawn.formation_depth_m={spawn.formation_depth_m} is outside "
                                 f"a {map_w:g}×{map_h:g} m map")


def edge_pose(edge: str, along_m: float, depth_m: float, map_w: float,
              map_h: float) -> tuple[float, float, float]:
    """Pose ``along_m`` along ``edge`` (from its west or south end), ``depth_m`` inside it,
    heading straight inward."""
    if edge == "south":
        return along_m, depth_m, 0.5 * math.pi
    if edge == "north":
        return along_m, map_h - depth_m, -0.5 * math.pi
    if edge == "west":
        return depth_m, along_m, 0.0
    if edge == "east":
        return map_w - depth_m, along_m, -math.pi
    raise ValueError(f"unknown edge {edge!r}")


def _min_pair_distance(poses: NDArray[np.float64]) -> float:
    if poses.shape[0] < 2:
        return math.inf
    diff = poses[:, None, :2] - poses[None, :, :2]
    dist = np.sqrt((diff**2).sum(axis=-1))
    iu = np.triu_indices(poses.shape[0], 1)
    return float(dist[iu].min())


def uniform_sector(rng: np.random.Generator, n_drones: int, map_w: float, map_h: float,
                   spawn: Spawn) -> NDArray[np.float64]:
    """Draw a ``uniform_sector`` spawn, ``(N, 3)`` poses."""
    poses = np.empty((n_drones, 3), dtype=np.float64)
    for _ in range(_MAX_DRAWS):
        for d in range(n_drones):
            edge = EDGES[int(rng.integers(4))]
            length = map_w if edge in ("north", "south") else map_h
            along = float(rng.uniform(spawn.edge_margin_m, length - spawn.edge_margin_m))
            poses[d] = edge_pose(edge, along, spawn.sector_depth_m, map_w, map_h)
        if _min_pair_distance(poses) >= spawn.min_spawn_separation_m:
            return poses
    raise ValueError(f"spawn: no uniform_sector draw of {n_drones} drones kept "
                     f"spawn.min_spawn_separation_m={spawn.min_spawn_separation_m} "
                     f"in {_MAX_DRAWS} tries")


def gaussian_formation(rng: np.random.Generator, n_drones: int, map_w: float, map_h: float,
                       spawn: Spawn) -> NDArray[np.float64]:
    """Draw a ``gaussian_formation`` spawn, ``(N, 3)`` poses."""
    if spawn.formation_edge == "random":
        edge = EDGES[int(rng.integers(4))]
    else:
        edge = spawn.formation_edge
    length = map_w if edge in ("north", "south") else map_h
    depth_max = map_h if edge in ("north", "south") else map_w
    ideal = 0.5 * length + (np.arange(n_drones) - 0.5 * (n_drones - 1)) * spawn.formation_spacing_m
    poses = np.empty((n_drones, 3), dtype=np.float64)
    for _ in range(_MAX_DRAWS):
        lateral = ideal + rng.normal(0.0, 1.0, n_drones) * spawn.sigma_lateral_m
        depth = (spawn.formation_depth_m
                 + rng.normal(0.0, 1.0, n_drones) * spawn.sigma_longitudinal_m)
        lateral = np.clip(lateral, 0.0, length)
        depth = np.clip(depth, 0.0, depth_max)
        for d in range(n_drones):
            poses[d] = edge_pose(edge, float(lateral[d]), float(depth[d]), map_w, map_h)
        if _min_pair_distance(poses) >= spawn.min_spawn_separation_m:
            return poses
    raise ValueError(f"spawn: no gaussian_formation draw of {n_drones} drones kept "
                     f"spawn.min_spawn_separation_m={spawn.min_spawn_separation_m} "
                     f"in {_MAX_DRAWS} tries")


def spawn_poses(mode: str, rng: np.random.Generator, n_drones: int, map_w: float, map_h: float,
                spawn: Spawn) -> NDArray[np.float64]:
    """Draw the start poses of one episode.

    Args:
        mode: ``uniform_sector`` or ``gaussian_formation``.
        rng: The episode's generator (the env's ``np_random``).
        n_drones: Fleet size N.
        map_w: Map width (east-west), metres.
        map_h: Map height (north-south), metres.
        spawn: Spawn parameters.

    Returns:
        ``(N, 3)`` float64 poses ``(x_m, y_m, heading_rad)``.
    """
    if check_spawn_mode(mode) == "uniform_sector":
        return uniform_sector(rng, n_drones, map_w, map_h, spawn)
    return gaussian_formation(rng, n_drones, map_w, map_h, spawn)
