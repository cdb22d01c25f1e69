"""The adaptation metric: a method's swept footprints replayed over the damage of other tiles.

A controller that flies the same path whatever the tile scores on tile ``i`` what its path happens
to cover there; one that *searches* scores more on its own tile than on tiles it never saw. For a
test episode on tile ``i`` with trajectory ``τ`` (``env.trajectory``), the footprints ``τ`` swept
are stamped once (the simulator's own kernel, so the covered cells are exactly the env's) and the
discovery they would have made on every *other* test tile ``j`` with targets is read off::

    cross_tile_discovery = mean_j≠i  |covered(τ) ∩ targets_j| / |targets_j|
    adaptation           = discovery − cross_tile_discovery

The physics does not depend on the tile (crashes are border or separation events), so replaying
``τ`` over tile ``j`` is exactly the episode an open-loop method would have flown there; averaged
over the tiles of a seed its adaptation is 0 by construction. Both are NaN where undefined (own
tile without targets, or no other tile with targets).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
from numba import njit
from numpy.typing import NDArray

from floodrl.sim import kernels
from floodrl.tile import Tile


@njit(cache=True)
def _stamp_trajectory(cov: NDArray[np.uint8], tgt: NDArray[np.uint8],
                      traj: NDArray[np.float64], half_m: float, res: float) -> None:
    """Stamp every pose of ``traj`` ``(T + 1, N, 3)`` as the env does (start, then each step)."""
    gains = np.zeros(4, np.int64)
    n_t, n_dr = traj.shape[0], traj.shape[1]
    for d in range(n_dr):
        kernels.stamp_footprint(cov, tgt, traj[0, d, 0], traj[0, d, 1], traj[0, d, 2], half_m,
                                res, gains)
    for t in range(1, n_t):
        for d in range(n_dr):
            kernels.stamp_footprint(cov, tgt, traj[t, d, 0], traj[t, d, 1], traj[t, d, 2],
                                    half_m, res, gains, traj[t - 1, d, 0], traj[t - 1, d, 1],
                                    traj[t - 1, d, 2])


def swept_coverage(trajectory: NDArray[Any], shape: tuple[int, int], resolution_m: float,
                   footprint_m: float) -> NDArray[np.bool_]:
    """Cells covered by the footprints along a trajectory.

    Args:
        trajectory: ``(T + 1, N, 3)`` poses ``(x_m, y_m, heading_rad)`` (``env.trajectory``),
            world frame of :mod:`floodrl.sim.kernels` (origin south-west, row 0 north).
        shape: ``(H, W)`` of the tile grid, pixels.
        resolution_m: Pixel size, metres.
        footprint_m: Side of the square footprint, metres.

    Returns:
        ``(H, W)`` bool coverage (row 0 = north), the same cells the env stamped.

    Raises:
        ValueError: On a trajectory of the wrong shape or with non-finite poses.
    """
    traj = np.ascontiguousarray(trajectory, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[2] != 3 or traj.shape[0] < 1:
        raise ValueError(f"trajectory: expected (T + 1, N, 3) poses, got shape {traj.shape}")
    if not np.isfinite(traj).all():
        raise ValueError("trajectory: contains non-finite poses")
    cov = np.zeros(shape, np.uint8)
    tgt = np.zeros(shape, np.uint8)
    _stamp_trajectory(cov, tgt, traj, 0.5 * float(footprint_m), float(resolution_m))
    return cov > 0


def discovery_on(covered: NDArray[np.bool_], tiles: Sequence[Tile],
                 min_grade: int) -> NDArray[np.float64]:
    """Discovery a coverage grid would score on each tile (NaN on a tile without targets)."""
    out = np.full(len(tiles), math.nan)
    for j, tile in enumerate(tiles):
        if tile.damage.shape != covered.shape:
            raise ValueError(f"tile {tile.tile_id}: shape {tile.damage.shape} differs from the "
                             f"coverage grid {covered.shape}")
        target = tile.damage >= min_grade
        n = int(target.sum())
        if n > 0:
            out[j] = float((target & covered).sum()) / n
    return out


def cross_tile_discovery(trajectory: NDArray[Any], own_tile_id: str, tiles: Sequence[Tile],
                         footprint_m: float, min_grade: int = 1) -> float:
    """Mean discovery the footprints of ``trajectory`` would make on the other ``tiles``.

    Args:
        trajectory: ``(T + 1, N, 3)`` poses of the episode flown on ``own_tile_id``.
        own_tile_id: The tile the episode was flown on (left out of the mean).
        tiles: The tiles to replay over (the test split); all of one shape.
        footprint_m: Sensor footprint side, metres.
        min_grade: Lowest damage grade counted as a target.

    Returns:
        The mean over the other tiles with targets, NaN if there is none.
    """
    if not tiles:
        return math.nan
    covered = swept_coverage(trajectory, tiles[0].shape, tiles[0].resolution_m, footprint_m)
    others = [t for t in tiles if t.tile_id != own_tile_id]
    values = discovery_on(covered, others, min_grade)
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else math.nan


def add_adaptation(rows: pd.DataFrame,
                   trajectories: Mapping[tuple[str, str, int], NDArray[Any]],
                   tiles: Sequence[Tile], footprint_m: float,
                   min_grade: int = 1) -> pd.DataFrame:
    """Add ``cross_tile_discovery`` and ``adaptation`` columns to per-episode rows.

    Args:
        rows: Episode rows with ``method``, ``tile_id``, ``seed`` and ``discovery``.
        trajectories: ``(method, tile_id, seed) → (T + 1, N, 3)`` trajectories of those rows
            (``EpisodeTable.trajectories``; run the evaluation with every episode kept).
        tiles: The tiles the rows were flown on (every other one is replayed over).
        footprint_m: Sensor footprint side, metres.
        min_grade: Lowest damage grade counted as a target.

    Returns:
        A copy of ``rows`` with the two columns (NaN where a trajectory is missing).
    """
    for column in ("method", "tile_id", "seed", "discovery"):
        if column not in rows:
            raise ValueError(f"episode rows: missing column {column!r}")
    out = rows.copy()
    if not tiles:
        out["cross_tile_discovery"] = math.nan
        out["adaptation"] = math.nan
        return out
    shape, res = tiles[0].shape, tiles[0].resolution_m
    targets = [(t.tile_id, t.damage >= min_grade) for t in tiles]
    counts = [int(m.sum()) for _, m in targets]
    cross = np.full(len(out), math.nan)
    for i, (method, tile_id, seed) in enumerate(zip(out["method"], out["tile_id"], out["seed"],
                                                    strict=True)):
        traj = trajectories.get((str(method), str(tile_id), int(seed)))
        if traj is None:
            continue
        covered = swept_coverage(traj, shape, res, footprint_m)
        values = [float((m & covered).sum()) / n for (tid, m), n in zip(targets, counts,
                                                                        strict=True)
                  if tid != str(tile_id) and n > 0]
        if values:
            cross[i] = float(np.mean(values))
    out["cross_tile_discovery"] = cross
    out["adaptation"] = out["discovery"].to_numpy(dtype=np.float64) - cross
    return out
