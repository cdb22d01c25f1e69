"""Numba kernels of the fleet simulator: unicycle physics, footprint stamping, egocentric crops.

Every kernel works on a *batch* of environments so that the batched vector env steps all of its
copies in one call; the single env is a batch of one.

Conventions (shared by the whole ``floodrl.sim`` package):

* World frame: metres, origin at the tile's south-west corner, ``x`` east, ``y`` north. A map of
  ``H × W`` pixels of ``res`` metres spans ``x ∈ [0, W·res]``, ``y ∈ [0, H·res]``.
* Grid: tile row 0 is the **north** edge, so the cell that holds world point ``(x, y)`` is
  ``col = floor(x / res)``, ``row = floor((map_h − y) / res)``; the centre of cell ``(row, col)``
  is ``((col + ½)·res, map_h − (row + ½)·res)``.
* Heading ``θ`` in radians, counter-clockwise from east (eq. 1–2), kept in ``[−π, π)``.
* Action ``0`` = left (counter-clockwise, ``θ`` grows by ``ω·dt``), ``1`` = straight, ``2`` =
  right (clockwise). The paper writes "Left (−15°/s)" with a clockwise-positive yaw rate; the
  turn *direction* is the same.
* Poses are ``float64`` ``(x_m, y_m, θ_rad)``.

Kernels take plain arrays and scalars so that Numba compiles each one once (``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

CRASH_NONE = 0
CRASH_BORDER = 1
CRASH_SEPARATION = 2

# Bits of the per-cell target code (see ``target_codes``).
TARGET_FLOOD = 1
TARGET_DAMAGED = 2
TARGET_DESTROYED = 4

# Values written into the coverage grid and the coverage channel.
COVERED = 255


@njit(cache=True)
def _clip_interval(lo: float, hi: float, a: float, b: float, half: float) -> tuple[float, float]:
    """Intersect ``[lo, hi]`` with the set of ``t`` where ``|a·t + b| <= half``."""
    if abs(a) < 1e-12:
        if abs(b) > half:
            return 1.0, -1.0
        return lo, hi
    t1 = (-half - b) / a
    t2 = (half - b) / a
    if a < 0.0:
        t1, t2 = t2, t1
    return max(lo, t1), min(hi, t2)


@njit(cache=True)
def stamp_footprint(
    cov: NDArray[np.uint8],
    tgt: NDArray[np.uint8],
    x: float,
    y: float,
    heading: float,
    half_m: float,
    res: float,
    gains: NDArray[np.int64],
) -> None:
    """Mark the cells under one square footprint as covered and count what is new.

    A cell is under the footprint when its centre lies inside the square of half-side ``half_m``
    centred on ``(x, y)`` and aligned with ``heading``. The square is rasterised row by row: each
    grid row's centre line cuts the square in one interval of columns (intersection of the two
    slabs ``|d·h| <= half`` and ``|d·r| <= half``), so only cells under the footprint are visited.

    Args:
        cov: ``(H, W)`` uint8 coverage grid, 0 or ``COVERED``; updated in place.
        tgt: ``(H, W)`` uint8 target codes (bits ``TARGET_*``).
        x: Footprint centre east, metres.
        y: Footprint centre north, metres.
        heading: Radians counter-clockwise from east.
        half_m: Half the footprint side, metres.
        res: Cell size, metres.
        gains: ``(4,)`` int64 accumulators, incremented by newly covered cells, newly seen flood,
            damaged and destroyed cells.
    """
    h_px, w_px = cov.shape
    map_h = h_px * res
    c = math.cos(heading)
    s = math.sin(heading)
    ext = half_m * (abs(c) + abs(s))
    r0 = max(0, int(math.ceil((map_h - (y + ext)) / res - 0.5)))
    r1 = min(h_px - 1, int(math.floor((map_h - (y - ext)) / res - 0.5)))
    new = 0
    n_flood = 0
    n_dam = 0
    n_des = 0
    for row in range(r0, r1 + 1):
        dy = map_h - (row + 0.5) * res - y
        lo, hi = _clip_interval(-1e30, 1e30, c, dy * s, half_m)
        lo, hi = _clip_interval(lo, hi, s, -dy * c, half_m)
        if lo > hi:
            continue
        c0 = max(0, int(math.ceil((x + lo) / res - 0.5)))
        c1 = min(w_px - 1, int(math.floor((x + hi) / res - 0.5)))
        for col in range(c0, c1 + 1):
            if cov[row, col] == 0:
                cov[row, col] = COVERED
                new += 1
                t = tgt[row, col]
                if t != 0:
                    n_flood += t & 1
                    n_dam += (t >> 1) & 1
                    n_des += (t >> 2) & 1
    gains[0] += new
    gains[1] += n_flood
    gains[2] += n_dam
    gains[3] += n_des


@njit(cache=True)
def stamp_fleet(
    cov: NDArray[np.uint8],
    tgt: NDArray[np.uint8],
    poses: NDArray[np.float64],
    half_m: float,
    res: float,
    gains: NDArray[np.int64],
) -> None:
    """Stamp the footprints of all drones of one env (``poses`` ``(N, 3)``) into ``cov``."""
    for d in range(poses.shape[0]):
        stamp_footprint(cov, tgt, poses[d, 0], poses[d, 1], poses[d, 2], half_m, res, gains)


@njit(cache=True)
def step_batch(
    poses: NDArray[np.float64],
    actions: NDArray[np.int64],
    cov: NDArray[np.uint8],
    env_tile: NDArray[np.int64],
    targets: NDArray[np.uint8],
    t_phys: NDArray[np.int64],
    traj: NDArray[np.float32],
    sep_stats: NDArray[np.float64],
    gains: NDArray[np.int64],
    crash: NDArray[np.int64],
    n_phys_max: int,
    action_repeat: int,
    speed: float,
    yaw_rate: float,
    dt: float,
    half_m: float,
    res: float,
    min_sep: float,
) -> None:
    """Advance every env of the batch by one decision (up to ``action_repeat`` physics steps).

    Each physics step: move every drone by eq. 1–2 with the heading at the start of the step,
    then turn it by ``ω·dt``, stamp its footprint at the new pose, record the pose, update the
    separation statistics and check the crash conditions (a drone outside
    ``[0, map_w] × [0, map_h]``, or any pair closer than ``min_sep``). A crash ends the decision
    at that physics step; the horizon ``n_phys_max`` ends it early too.

    Args:
        poses: ``(E, N, 3)`` float64 poses, updated in place.
        actions: ``(E, N)`` int64 actions in {0, 1, 2}.
        cov: ``(E, H, W)`` uint8 coverage grids, updated in place.
        env_tile: ``(E,)`` index of each env's tile in ``targets``.
        targets: ``(T, H, W)`` uint8 target codes per tile.
        t_phys: ``(E,)`` physics steps done so far in each episode, updated in place.
        traj: ``(E, n_phys_max + 1, N, 3)`` float32 trajectory buffers, row ``t`` written at
            physics step ``t``.
        sep_stats: ``(E, 3)`` float64 running (sum of pair distances, pair samples, minimum).
        gains: ``(E, 4)`` int64, set to this decision's newly covered / flood / damaged /
            destroyed cells.
        crash: ``(E,)`` int64, set to ``CRASH_*``.
        n_phys_max: Physics steps in the mission horizon.
        action_repeat: Physics steps per decision.
        speed: m/s.
        yaw_rate: rad/s.
        dt: Physics step, s.
        half_m: Half the footprint side, metres.
        res: Cell size, metres.
        min_sep: Minimum allowed pair distance, metres.
    """
    n_env, n_dr, _ = poses.shape
    h_px = cov.shape[1]
    w_px = cov.shape[2]
    map_w = w_px * res
    map_h = h_px * res
    step = speed * dt
    two_pi = 2.0 * math.pi
    for e in range(n_env):
        gains[e, :] = 0
        crash[e] = CRASH_NONE
        tile = env_tile[e]
        for _ in range(action_repeat):
            if t_phys[e] >= n_phys_max:
                break
            for d in range(n_dr):
                th = poses[e, d, 2]
                poses[e, d, 0] += step * math.cos(th)
                poses[e, d, 1] += step * math.sin(th)
                th += (1 - actions[e, d]) * yaw_rate * dt
                if th >= math.pi:
                    th -= two_pi
                elif th < -math.pi:
                    th += two_pi
                poses[e, d, 2] = th
                stamp_footprint(cov[e], targets[tile], poses[e, d, 0], poses[e, d, 1], th,
                                half_m, res, gains[e])
            t_phys[e] += 1
            t = t_phys[e]
            for d in range(n_dr):
                traj[e, t, d, 0] = poses[e, d, 0]
                traj[e, t, d, 1] = poses[e, d, 1]
                traj[e, t, d, 2] = poses[e, d, 2]
            code = CRASH_NONE
            for d in range(n_dr):
                px = poses[e, d, 0]
                py = poses[e, d, 1]
                if px < 0.0 or px > map_w or py < 0.0 or py > map_h:
                    code = CRASH_BORDER
            for i in range(n_dr):
                for j in range(i + 1, n_dr):
                    dx = poses[e, i, 0] - poses[e, j, 0]
                    dy = poses[e, i, 1] - poses[e, j, 1]
                    dist = math.sqrt(dx * dx + dy * dy)
                    sep_stats[e, 0] += dist
                    sep_stats[e, 1] += 1.0
                    if dist < sep_stats[e, 2]:
                        sep_stats[e, 2] = dist
                    if dist < min_sep and code == CRASH_NONE:
                        code = CRASH_SEPARATION
            if code != CRASH_NONE:
                crash[e] = code
                break


@njit(cache=True)
def render_batch(
    poses: NDArray[np.float64],
    env_idx: NDArray[np.int64],
    cov: NDArray[np.uint8],
    env_tile: NDArray[np.int64],
    layers: NDArray[np.uint8],
    layer_step_m: float,
    cov_step_m: float,
    res: float,
    out: NDArray[np.uint8],
) -> None:
    """Render the egocentric image observation of the envs ``env_idx``.

    Per drone ``d`` four channels ``4d + 0..3``: DEM, infrastructure, flood/damage (from
    ``layers[..., 0..2]``, ``layer_step_m`` metres per pixel) and coverage (from ``cov``,
    ``cov_step_m`` metres per pixel). Each ``P × P`` crop is centred on the drone and rotated so
    its heading points up: pixel ``(i, j)`` (row ``i`` from the top, column ``j`` from the left)
    samples the world point ``pos + f·h + u·r`` with forward offset ``f = (P/2 − i − ½)·step``,
    rightward offset ``u = (j + ½ − P/2)·step``, heading ``h = (cos θ, sin θ)`` and right vector
    ``r = (sin θ, −cos θ)``. Sampling is nearest-neighbour (the cell that contains the point).
    Outside the map: layers 0, coverage ``COVERED`` (the virtual confinement).

    Args:
        poses: ``(E, N, 3)`` float64 poses.
        env_idx: ``(M,)`` int64 envs to render.
        cov: ``(E, H, W)`` uint8 coverage grids.
        env_tile: ``(E,)`` tile index of each env.
        layers: ``(T, H, W, 3)`` uint8 DEM, infra, flood/damage per tile.
        layer_step_m: Metres per crop pixel of the layer channels.
        cov_step_m: Metres per crop pixel of the coverage channel.
        res: Cell size of the grids, metres.
        out: ``(M, 4N, P, P)`` uint8, written.
    """
    n_dr = poses.shape[1]
    h_px = cov.shape[1]
    w_px = cov.shape[2]
    map_h = h_px * res
    p = out.shape[2]
    half_p = 0.5 * p
    for m in range(env_idx.shape[0]):
        e = env_idx[m]
        lay = layers[env_tile[e]]
        grid = cov[e]
        for d in range(n_dr):
            x = poses[e, d, 0]
            y = poses[e, d, 1]
            c = math.cos(poses[e, d, 2])
            s = math.sin(poses[e, d, 2])
            # Layer channels. Fractional grid coordinates are affine in (i, j):
            # col = (x + f c + u s) / res, row = (map_h - y - f s + u c) / res.
            k = layer_step_m / res
            col0 = x / res + (half_p - 0.5) * k * c + (0.5 - half_p) * k * s
            row0 = (map_h - y) / res - (half_p - 0.5) * k * s + (0.5 - half_p) * k * c
            for i in range(p):
                col_i = col0 - i * k * c
                row_i = row0 + i * k * s
                for j in range(p):
                    cf = col_i + j * k * s
                    rf = row_i + j * k * c
                    if cf >= 0.0 and cf < w_px and rf >= 0.0 and rf < h_px:
                        r = int(rf)
                        cc = int(cf)
                        out[m, 4 * d, i, j] = lay[r, cc, 0]
                        out[m, 4 * d + 1, i, j] = lay[r, cc, 1]
                        out[m, 4 * d + 2, i, j] = lay[r, cc, 2]
                    else:
                        out[m, 4 * d, i, j] = 0
                        out[m, 4 * d + 1, i, j] = 0
                        out[m, 4 * d + 2, i, j] = 0
            # Coverage channel over the wider window.
            k = cov_step_m / res
            col0 = x / res + (half_p - 0.5) * k * c + (0.5 - half_p) * k * s
            row0 = (map_h - y) / res - (half_p - 0.5) * k * s + (0.5 - half_p) * k * c
            for i in range(p):
                col_i = col0 - i * k * c
                row_i = row0 + i * k * s
                for j in range(p):
                    cf = col_i + j * k * s
                    rf = row_i + j * k * c
                    if cf >= 0.0 and cf < w_px and rf >= 0.0 and rf < h_px:
                        out[m, 4 * d + 3, i, j] = grid[int(rf), int(cf)]
                    else:
                        out[m, 4 * d + 3, i, j] = COVERED


def target_codes(
    flood: NDArray[np.uint8], damage: NDArray[np.uint8], min_grade: int
) -> NDArray[np.uint8]:
    """Per-cell target bits: ``TARGET_FLOOD`` where flooded, ``TARGET_DAMAGED`` for damage grades
    ``min_grade``..2, ``TARGET_DESTROYED`` for grade 3 (when ``min_grade <= 3``).

    Args:
        flood: ``(H, W)`` uint8 0/1 flood mask.
        damage: ``(H, W)`` uint8 damage grade 0..3.
        min_grade: Lowest grade that counts as a target.

    Returns:
        ``(H, W)`` uint8 codes.
    """
    code = (flood > 0).astype(np.uint8) * TARGET_FLOOD
    code |= ((damage >= min_grade) & (damage < 3)).astype(np.uint8) * TARGET_DAMAGED
    code |= (damage == 3).astype(np.uint8) * TARGET_DESTROYED
    return code
