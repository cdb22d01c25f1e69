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
* Dihedral variants (:func:`floodrl.tile.variant`): an env may play variant ``k`` (0-7) of a
  stored square tile without a turned copy. Everything in the variant's frame (poses, physics,
  coverage grid, crop geometry) is computed as for a materialised variant; only the reads of
  the stored planes (target codes, layers, context) go through :func:`dihedral_map`, the
  integer map of a variant cell ``(r, c)`` to the stored cell, so the results are the same bit
  for bit.

Kernels take arrays, scalars and named tuples of them (:class:`FleetArrays`, :class:`CropSpec`,
:class:`~floodrl.sim.motion.Physics`), so that Numba compiles each one once (``cache=True``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from floodrl.sim.motion import Physics, advance

CRASH_NONE = 0
CRASH_BORDER = 1
CRASH_SEPARATION = 2

# Bits of the per-cell target code (see ``target_codes``).
TARGET_FLOOD = 1
TARGET_DAMAGED = 2
TARGET_DESTROYED = 4

# Values written into the coverage grid and the coverage channel.
COVERED = 255
NO_CONTEXT = np.zeros((1, 2, 1, 1), np.uint8)  # the context argument when there is none


Map = tuple[int, int, int, int, int, int]


@njit(cache=True, nogil=True)
def dihedral_map(k: int, n1: int) -> tuple[int, int, int, int, int, int]:
    """Cell ``(r, c)`` of variant ``k`` of a square ``(n1 + 1)²`` grid is stored cell
    ``(a0 + ar·r + ac·c, b0 + br·r + bc·c)``; returns ``(a0, ar, ac, b0, br, bc)``.

    Variant ``k`` is ``np.rot90(B.T if k >= 4 else B, k % 4)`` of the stored grid ``B``
    (:func:`floodrl.tile.turn_view`).
    """
    if k == 1:
        return 0, 0, 1, n1, -1, 0
    if k == 2:
        return n1, -1, 0, n1, 0, -1
    if k == 3:
        return n1, 0, -1, 0, 1, 0
    if k == 4:
        return 0, 0, 1, 0, 1, 0
    if k == 5:
        return n1, -1, 0, 0, 0, 1
    if k == 6:
        return n1, 0, -1, n1, -1, 0
    if k == 7:
        return 0, 1, 0, n1, 0, -1
    return 0, 1, 0, 0, 0, 1


IDENTITY: Map = (0, 1, 0, 0, 0, 1)


@njit(cache=True, nogil=True)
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


@njit(cache=True, nogil=True)
def _row_interval(row: int, x: float, y: float, c: float, s: float, half_m: float, res: float,
                  map_h: float, w_px: int) -> tuple[int, int]:
    """Columns ``[c0, c1]`` of grid row ``row`` whose cell centres lie in the footprint.

    The row's centre line cuts the square (centre ``(x, y)``, heading ``(c, s)``, half-side
    ``half_m``) in one interval: the intersection of the slabs ``|d·h| <= half`` and
    ``|d·r| <= half``. Returns ``c0 > c1`` when empty.
    """
    dy = map_h - (row + 0.5) * res - y
    lo, hi = _clip_interval(-1e30, 1e30, c, dy * s, half_m)
    lo, hi = _clip_interval(lo, hi, s, -dy * c, half_m)
    if lo > hi:
        return 0, -1
    c0 = max(0, int(math.ceil((x + lo) / res - 0.5)))
    c1 = min(w_px - 1, int(math.floor((x + hi) / res - 0.5)))
    return c0, c1


@njit(cache=True, nogil=True)
def _row_range(x: float, y: float, c: float, s: float, half_m: float, res: float, map_h: float,
               h_px: int) -> tuple[int, int]:
    """Grid rows ``[r0, r1]`` that the footprint's bounding box touches."""
    ext = half_m * (abs(c) + abs(s))
    r0 = max(0, int(math.ceil((map_h - (y + ext)) / res - 0.5)))
    r1 = min(h_px - 1, int(math.floor((map_h - (y - ext)) / res - 0.5)))
    return r0, r1


@njit(cache=True, nogil=True)
def _stamp_span(cov: NDArray[np.uint8], tgt: NDArray[np.uint8], row: int, c0: int, c1: int,
                gains: NDArray[np.int64], m: Map) -> None:
    a0, ar, ac, b0, br, bc = m
    new = 0
    n_flood = 0
    n_dam = 0
    n_des = 0
    for col in range(c0, c1 + 1):
        if cov[row, col] == 0:
            cov[row, col] = COVERED
            new += 1
            t = tgt[a0 + ar * row + ac * col, b0 + br * row + bc * col]
            if t != 0:
                n_flood += t & 1
                n_dam += (t >> 1) & 1
                n_des += (t >> 2) & 1
    gains[0] += new
    gains[1] += n_flood
    gains[2] += n_dam
    gains[3] += n_des


@njit(cache=True, nogil=True)
def stamp_footprint(cov: NDArray[np.uint8], tgt: NDArray[np.uint8], x: float, y: float,
                    heading: float, half_m: float, res: float, gains: NDArray[np.int64],
                    prev_x: float = math.nan, prev_y: float = math.nan,
                    prev_heading: float = math.nan, k: int = 0) -> None:
    """Mark the cells under one square footprint as covered and count what is new.

    A cell is under the footprint when its centre lies inside the square of half-side ``half_m``
    centred on ``(x, y)`` and aligned with ``heading``. The square is rasterised row by row: each
    grid row's centre line cuts it in one interval of columns (:func:`_row_interval`), so only
    cells under the footprint are visited. When the same drone's previous pose is given (not
    NaN), cells of that previous footprint are skipped: its stamp, computed by the same integer
    row intervals, already covered them, so only the leading sliver is visited.

    Args:
        cov: ``(H, W)`` uint8 coverage grid, 0 or ``COVERED``; updated in place.
        tgt: ``(H, W)`` uint8 target codes (bits ``TARGET_*``) of the stored tile; ``cov`` is
            in the frame of its variant ``k``.
        x: Footprint centre east, metres.
        y: Footprint centre north, metres.
        heading: Radians counter-clockwise from east.
        half_m: Half the footprint side, metres.
        res: Cell size, metres.
        gains: ``(4,)`` int64 accumulators, incremented by newly covered cells, newly seen flood,
            damaged and destroyed cells.
        prev_x: The previous footprint's centre east, or NaN for none.
        prev_y: The previous footprint's centre north.
        prev_heading: The previous footprint's heading.
        k: Dihedral variant of ``tgt`` that ``cov`` and the poses are in (0 = ``tgt`` as is).
    """
    h_px, w_px = cov.shape
    m = dihedral_map(k, tgt.shape[0] - 1)
    map_h = h_px * res
    c = math.cos(heading)
    s = math.sin(heading)
    r0, r1 = _row_range(x, y, c, s, half_m, res, map_h, h_px)
    has_prev = not math.isnan(prev_x)
    pc = 1.0
    ps = 0.0
    pr0 = 0
    pr1 = -1
    if has_prev:
        pc = math.cos(prev_heading)
        ps = math.sin(prev_heading)
        pr0, pr1 = _row_range(prev_x, prev_y, pc, ps, half_m, res, map_h, h_px)
    for row in range(r0, r1 + 1):
        c0, c1 = _row_interval(row, x, y, c, s, half_m, res, map_h, w_px)
        if c0 > c1:
            continue
        p0 = 0
        p1 = -1
        if has_prev and pr0 <= row <= pr1:
            p0, p1 = _row_interval(row, prev_x, prev_y, pc, ps, half_m, res, map_h, w_px)
        if p0 > p1 or p1 < c0 or p0 > c1:
            _stamp_span(cov, tgt, row, c0, c1, gains, m)
        else:
            if c0 < p0:
                _stamp_span(cov, tgt, row, c0, p0 - 1, gains, m)
            if c1 > p1:
                _stamp_span(cov, tgt, row, p1 + 1, c1, gains, m)


@njit(cache=True, nogil=True)
def stamp_fleet(cov: NDArray[np.uint8], tgt: NDArray[np.uint8], poses: NDArray[np.float64],
                half_m: float, res: float, gains: NDArray[np.int64], k: int = 0) -> None:
    """Stamp the footprints of all drones of one env (``poses`` ``(N, 3)``) into ``cov``
    (``tgt`` read as its variant ``k``, see :func:`stamp_footprint`)."""
    for d in range(poses.shape[0]):
        stamp_footprint(cov, tgt, poses[d, 0], poses[d, 1], poses[d, 2], half_m, res, gains,
                        k=k)


class FleetArrays(NamedTuple):
    """The state of ``E`` fleet episodes that the kernels update (``N`` drones, ``T`` tiles).

    Attributes:
        poses: ``(E, N, 3)`` float64 poses, updated in place.
        cov: ``(E, H, W)`` uint8 coverage grids, updated in place.
        env_tile: ``(E,)`` int64 index of each env's stored tile in ``targets``.
        targets: ``(T, H, W)`` uint8 target codes per stored tile (:func:`target_codes`).
        t_phys: ``(E,)`` int64 physics steps done so far in each episode, updated in place.
        traj: ``(E, n_phys + 1, N, 3)`` float32 trajectories, row ``t`` written at physics
            step ``t``.
        sep_stats: ``(E, 3)`` float64 running (sum of pair distances, pair samples, minimum).
        gains: ``(E, 4)`` int64, set by each step to the decision's newly covered / flood /
            damaged / destroyed cells.
        crash: ``(E,)`` int64, set by each step to ``CRASH_*``.
        env_k: ``(E,)`` int64 dihedral variant of its stored tile each env plays (0 = as stored;
            :func:`dihedral_map`).
    """

    poses: NDArray[np.float64]
    cov: NDArray[np.uint8]
    env_tile: NDArray[np.int64]
    targets: NDArray[np.uint8]
    t_phys: NDArray[np.int64]
    traj: NDArray[np.float32]
    sep_stats: NDArray[np.float64]
    gains: NDArray[np.int64]
    crash: NDArray[np.int64]
    env_k: NDArray[np.int64]


class CropSpec(NamedTuple):
    """What the image observation is sampled from, and at which steps (see
    :func:`render_batch`).

    Attributes:
        layers: ``(T, H, W, 4)`` uint8 DEM, infra, flood/damage and flood only per tile.
        context: ``(T, 2, H, W)`` uint8 context planes per tile, the damage prior box-averaged
            for the layer and the context step (any 4-D uint8 array when unused, e.g.
            :data:`NO_CONTEXT`).
        layer_step_m: Metres per crop pixel of the layer channels.
        cov_step_m: Metres per crop pixel of the coverage channel.
        context_step_m: Metres per crop pixel of the context channels; 0 = none.
        half_m: Half the camera footprint, metres: crop pixels farther ahead, behind or aside
            take the flood-only layer in the flood/damage channel (:func:`footprint_crop_range`).
        res: Cell size of the grids, metres.
        revealed: The flood/damage channel also shows the damage grades of the cells already
            covered, outside the footprint (``observation.revealed_damage``).
    """

    layers: NDArray[np.uint8]
    context: NDArray[np.uint8]
    layer_step_m: float
    cov_step_m: float
    context_step_m: float
    half_m: float
    res: float
    revealed: bool = False


@njit(cache=True, nogil=True)
def _step_env(e: int, fa: FleetArrays, actions: NDArray[np.int64], physics: Physics,
              res: float) -> None:
    """One decision of env ``e`` (see :func:`step_batch`)."""
    poses, cov, traj, sep_stats, gains = fa.poses, fa.cov, fa.traj, fa.sep_stats, fa.gains
    t_phys, crash = fa.t_phys, fa.crash
    n_dr = poses.shape[1]
    h_px = cov.shape[1]
    w_px = cov.shape[2]
    map_w = w_px * res
    map_h = h_px * res
    step = physics.speed * physics.dt
    dtheta = physics.yaw_rate * physics.dt
    half_m = physics.half_m
    gains[e, :] = 0
    crash[e] = CRASH_NONE
    tile = fa.env_tile[e]
    k = fa.env_k[e]
    for _ in range(physics.action_repeat):
        if t_phys[e] >= physics.n_phys:
            break
        for d in range(n_dr):
            ox = poses[e, d, 0]
            oy = poses[e, d, 1]
            oth = poses[e, d, 2]
            nx, ny, th = advance(ox, oy, oth, actions[e, d], step, dtheta)
            poses[e, d, 0] = nx
            poses[e, d, 1] = ny
            poses[e, d, 2] = th
            stamp_footprint(cov[e], fa.targets[tile], nx, ny, th, half_m, res, gains[e],
                            ox, oy, oth, k)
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
                if dist < physics.min_sep and code == CRASH_NONE:
                    code = CRASH_SEPARATION
        if code != CRASH_NONE:
            crash[e] = code
            break


@njit(cache=True, nogil=True)
def step_batch(fa: FleetArrays, actions: NDArray[np.int64], physics: Physics,
               res: float) -> None:
    """Advance every env of the batch by one decision (up to ``action_repeat`` physics steps).

    Each physics step: move every drone by eq. 1–2 with the heading at the start of the step,
    then turn it by ``ω·dt`` (:func:`floodrl.sim.motion.advance`), stamp its footprint at the
    new pose, record the pose, update the separation statistics and check the crash conditions
    (a drone outside ``[0, map_w] × [0, map_h]``, or any pair closer than ``min_sep``). A crash
    ends the decision at that physics step; the horizon ``physics.n_phys`` ends it early too.

    Args:
        fa: The episodes' arrays, updated in place.
        actions: ``(E, N)`` int64 actions in {0, 1, 2}.
        physics: Speed, yaw rate, dt, action repeat, horizon, footprint, minimum separation.
        res: Cell size, metres.
    """
    for e in range(fa.poses.shape[0]):
        _step_env(e, fa, actions, physics, res)


@njit(cache=True, nogil=True)
def _crop_frame(x: float, y: float, c: float, s: float, step_m: float, res: float, map_h: float,
                p: int) -> tuple[float, float, float, float, float, float]:
    """Affine map of crop pixel ``(i, j)`` to fractional grid ``(row, col)``.

    Returns ``(row0, col0, drow_i, dcol_i, drow_j, dcol_j)`` with ``row = row0 + i·drow_i +
    j·drow_j`` (likewise ``col``), derived from ``col = (x + f c + u s)/res`` and ``row = (map_h
    − y − f s + u c)/res``, ``f = (P/2 − i − ½)·step``, ``u = (j + ½ − P/2)·step``.
    """
    k = step_m / res
    a = (0.5 * p - 0.5) * k
    col0 = x / res + a * c - a * s
    row0 = (map_h - y) / res - a * s - a * c
    return row0, col0, k * s, -k * c, k * c, k * s


@njit(cache=True, nogil=True)
def _span(a: float, da: float, lim: int, p: int) -> tuple[int, int]:
    """Integers ``j`` in ``[0, p)`` with ``0 <= a + j·da < lim``, as ``[j0, j1]`` (empty when
    ``j0 > j1``).

    The real interval is found in closed form, then its ends are settled with the very float
    expression the sampling loops use (monotone in ``j``), so the loops need no per-pixel test.
    """
    if da == 0.0:
        if 0.0 <= a < lim:
            return 0, p - 1
        return 0, -1
    t0 = -a / da
    t1 = (lim - a) / da
    if da < 0.0:
        t0, t1 = t1, t0
    j0 = int(math.floor(min(max(t0, -1.0), float(p)))) - 1
    j1 = int(math.ceil(min(max(t1, -1.0), float(p)))) + 1
    j0 = max(j0, 0)
    j1 = min(j1, p - 1)
    while j0 <= j1 and not (0.0 <= a + j0 * da < lim):
        j0 += 1
    while j1 >= j0 and not (0.0 <= a + j1 * da < lim):
        j1 -= 1
    return j0, j1


@njit(cache=True, nogil=True)
def footprint_crop_range(p: int, layer_step_m: float, half_m: float) -> tuple[int, int]:
    """Crop rows (and columns) ``[lo, hi]`` whose pixel centres lie inside the camera footprint.

    A layer crop wider than the footprint (``observation.layer_window_m``) shows the damage
    grades only there; the ring outside it shows the static priors (DEM, OSM, flood extent).
    With the paper's window (the footprint itself) this is the whole crop, ``[0, p − 1]``.
    """
    q = half_m / layer_step_m
    lo = max(0, int(math.ceil(0.5 * p - 0.5 - q - 1e-9)))
    hi = min(p - 1, int(math.floor(0.5 * p - 0.5 + q + 1e-9)))
    return lo, hi


@njit(cache=True, nogil=True)
def _crop_row(frame: tuple[float, float, float, float, float, float], i: int, h_px: int,
              w_px: int, p: int) -> tuple[float, float, int, int]:
    """Row ``i`` of a ``p × p`` crop: the fractional grid ``(row, col)`` of its pixel 0 and the
    pixels ``[j0, j1]`` that sample inside the ``h_px × w_px`` grid (``j0 = p`` when none)."""
    row0, col0, dri, dci, drj, dcj = frame
    ri = row0 + i * dri
    ci = col0 + i * dci
    r0, r1 = _span(ri, drj, h_px, p)
    c0, c1 = _span(ci, dcj, w_px, p)
    j0 = max(r0, c0)
    j1 = min(r1, c1)
    if j0 > j1:
        j0, j1 = p, p - 1
    return ri, ci, j0, j1


@njit(cache=True, nogil=True)
def _crop_layers(lay: NDArray[np.uint8], frame: tuple[float, float, float, float, float, float],
                 o0: NDArray[np.uint8], o1: NDArray[np.uint8], o2: NDArray[np.uint8],
                 lo: int, hi: int, m: Map, cov: NDArray[np.uint8], revealed: bool) -> None:
    """Nearest-neighbour crops of the DEM, infrastructure and flood/damage layers; the
    flood/damage channel carries damage grades inside the footprint (crop rows and columns
    ``lo..hi``) and, with ``revealed``, in every cell the fleet has covered (``cov`` != 0, the
    env's frame), else flood only."""
    drj, dcj = frame[4], frame[5]
    a0, ar, ac, b0, br, bc = m
    h_px, w_px = lay.shape[0], lay.shape[1]
    p = o0.shape[0]
    for i in range(p):
        ri, ci, j0, j1 = _crop_row(frame, i, h_px, w_px, p)
        # Columns [k0, k1] of this row are inside the footprint: damage grades, else flood only.
        k0, k1 = (lo, hi) if lo <= i <= hi else (p, p - 1)
        for j in range(j0):
            o0[i, j] = 0
            o1[i, j] = 0
            o2[i, j] = 0
        for j in range(j0, j1 + 1):
            r = int(ri + j * drj)
            cc = int(ci + j * dcj)
            sr = a0 + ar * r + ac * cc
            sc = b0 + br * r + bc * cc
            o0[i, j] = lay[sr, sc, 0]
            o1[i, j] = lay[sr, sc, 1]
            shown = k0 <= j <= k1 or (revealed and cov[r, cc] != 0)
            o2[i, j] = lay[sr, sc, 2] if shown else lay[sr, sc, 3]
        for j in range(j1 + 1, p):
            o0[i, j] = 0
            o1[i, j] = 0
            o2[i, j] = 0


@njit(cache=True, nogil=True)
def _crop_plane(grid: NDArray[np.uint8],
                frame: tuple[float, float, float, float, float, float],
                o: NDArray[np.uint8], fill: int, m: Map) -> None:
    """Nearest-neighbour crop of one ``(H, W)`` plane read through the cell map ``m``
    (:func:`dihedral_map`); ``fill`` outside the map."""
    drj, dcj = frame[4], frame[5]
    a0, ar, ac, b0, br, bc = m
    h_px, w_px = grid.shape
    p = o.shape[0]
    for i in range(p):
        ri, ci, j0, j1 = _crop_row(frame, i, h_px, w_px, p)
        for j in range(j0):
            o[i, j] = fill
        for j in range(j0, j1 + 1):
            r = int(ri + j * drj)
            cc = int(ci + j * dcj)
            o[i, j] = grid[a0 + ar * r + ac * cc, b0 + br * r + bc * cc]
        for j in range(j1 + 1, p):
            o[i, j] = fill


@njit(cache=True, nogil=True)
def _render_env(e: int, m: int, poses: NDArray[np.float64], cov: NDArray[np.uint8],
                env_tile: NDArray[np.int64], env_k: NDArray[np.int64], crops: CropSpec,
                out: NDArray[np.uint8]) -> None:
    """Render env ``e`` into ``out[m]`` (see :func:`render_batch`)."""
    res = crops.res
    layer_step_m = crops.layer_step_m
    context_step_m = crops.context_step_m
    map_h = cov.shape[1] * res
    p = out.shape[2]
    per = out.shape[1] // poses.shape[1]
    lo, hi = footprint_crop_range(p, layer_step_m, crops.half_m)
    lay = crops.layers[env_tile[e]]
    turn = dihedral_map(env_k[e], lay.shape[0] - 1)
    grid = cov[e]
    for d in range(poses.shape[1]):
        x = poses[e, d, 0]
        y = poses[e, d, 1]
        c = math.cos(poses[e, d, 2])
        s = math.sin(poses[e, d, 2])
        k = per * d
        frame = _crop_frame(x, y, c, s, layer_step_m, res, map_h, p)
        _crop_layers(lay, frame, out[m, k], out[m, k + 1], out[m, k + 2], lo, hi, turn, grid,
                     crops.revealed)
        frame = _crop_frame(x, y, c, s, crops.cov_step_m, res, map_h, p)
        _crop_plane(grid, frame, out[m, k + 3], COVERED, IDENTITY)
        if context_step_m > 0.0:
            planes = crops.context[env_tile[e]]
            frame = _crop_frame(x, y, c, s, layer_step_m, res, map_h, p)
            _crop_plane(planes[0], frame, out[m, k + 4], 0, turn)
            frame = _crop_frame(x, y, c, s, context_step_m, res, map_h, p)
            _crop_plane(planes[1], frame, out[m, k + 5], 0, turn)
            _crop_plane(grid, frame, out[m, k + 6], COVERED, IDENTITY)


@njit(cache=True, nogil=True)
def render_batch(poses: NDArray[np.float64], env_idx: NDArray[np.int64],
                 cov: NDArray[np.uint8], env_tile: NDArray[np.int64], env_k: NDArray[np.int64],
                 crops: CropSpec, out: NDArray[np.uint8]) -> None:
    """Render the egocentric image observation of the envs ``env_idx``.

    Per drone ``d`` four channels ``C·d + 0..3``: DEM, infrastructure, flood/damage (from
    ``crops.layers[..., 0..2]``, ``layer_step_m`` metres per pixel) and coverage (from ``cov``,
    ``cov_step_m`` metres per pixel); with ``context_step_m > 0`` three more: ``C·d + 4`` the
    context layer's plane 0 at ``layer_step_m``, ``C·d + 5`` its plane 1 and ``C·d + 6`` coverage
    again, both at ``context_step_m`` metres per pixel (context 0 outside the map; ``C =
    out.shape[1] / N``, 4 or 7). Each ``P × P`` crop is
    centred on the drone and rotated so its heading points up: pixel ``(i, j)`` (row ``i`` from the
    top, column ``j`` from the left) samples the world point ``pos + f·h + u·r`` with forward
    offset ``f = (P/2 − i − ½)·step``, rightward offset ``u = (j + ½ − P/2)·step``, heading ``h =
    (cos θ, sin θ)`` and right vector ``r = (sin θ, −cos θ)``. Sampling is nearest-neighbour (the
    cell that contains the point). Outside the map: layers 0, coverage ``COVERED`` (the virtual
    confinement).

    Args:
        poses: ``(E, N, 3)`` float64 poses.
        env_idx: ``(M,)`` int64 envs to render.
        cov: ``(E, H, W)`` uint8 coverage grids.
        env_tile: ``(E,)`` stored-tile index of each env.
        env_k: ``(E,)`` dihedral variant of its stored tile each env plays
            (:func:`dihedral_map`; the coverage grid is in the variant's frame).
        crops: Layers, context planes, crop steps, footprint and cell size.
        out: ``(M, C·N, P, P)`` uint8, written.
    """
    for m in range(env_idx.shape[0]):
        _render_env(env_idx[m], m, poses, cov, env_tile, env_k, crops, out)


@njit(cache=True, nogil=True)
def step_render_batch(fa: FleetArrays, actions: NDArray[np.int64], physics: Physics, res: float,
                      crops: CropSpec, out: NDArray[np.uint8]) -> None:
    """:func:`step_batch` then :func:`render_batch` of every env, env by env.

    Rendering an env right after stepping it reuses its coverage grid while it is in cache.
    ``out`` is ``(E, C·N, P, P)``; the other arguments are those of the two kernels.
    """
    for e in range(fa.poses.shape[0]):
        _step_env(e, fa, actions, physics, res)
        _render_env(e, e, fa.poses, fa.cov, fa.env_tile, fa.env_k, crops, out)


@njit(cache=True, nogil=True)
def critic_blocks(cov: NDArray[np.uint8], targets: NDArray[np.uint8],
                  env_slot: NDArray[np.int64], env_k: NDArray[np.int64],
                  envs: NDArray[np.int64], out: NDArray[np.float32]) -> None:
    """Per block of the map, what is left to find: the privileged critic's map input.

    The map of each env is cut into ``B × B`` blocks (``B = out.shape[2]``; block ``(i, j)``
    holds the cells of rows ``r`` with ``r·B // H = i`` and columns ``c·B // W = j``, row 0 the
    north edge). Written per env ``m`` of ``envs``: ``out[m, 0]`` the uncovered share of each
    block's cells (0..1), ``out[m, 1]`` its uncovered target cells, damaged counting 1 and
    destroyed 1.5 (their reward weights' ratio by default), as ``log1p(count) / 8`` (a full
    125 m block of 2 m cells is about 1.0).

    Args:
        cov: ``(E, H, W)`` uint8 coverage grids (0 = not yet seen), each in its env's frame.
        targets: ``(T, H, W)`` uint8 target codes per stored tile (:func:`target_codes`).
        env_slot: ``(E,)`` int64 stored tile of each env in ``targets``.
        env_k: ``(E,)`` int64 dihedral variant each env plays (:func:`dihedral_map`).
        envs: ``(M,)`` int64 envs to describe.
        out: ``(M, 2, B, B)`` float32, overwritten.
    """
    h, w = cov.shape[1], cov.shape[2]
    b = out.shape[2]
    cells = np.zeros((b, b), np.float64)
    uncovered = np.zeros((b, b), np.float64)
    left = np.zeros((b, b), np.float64)
    col_block = np.empty(w, np.int64)
    for c in range(w):
        col_block[c] = c * b // w
    for r in range(h):
        for c in range(w):
            cells[r * b // h, col_block[c]] += 1.0
    for m in range(envs.shape[0]):
        e = envs[m]
        a0, ar, ac, b0, br, bc = dihedral_map(env_k[e], h - 1)
        tgt = targets[env_slot[e]]
        grid = cov[e]
        uncovered[:] = 0.0
        left[:] = 0.0
        for r in range(h):
            i = r * b // h
            row = grid[r]
            for c in range(w):
                if row[c] == 0:
                    j = col_block[c]
                    uncovered[i, j] += 1.0
                    t = tgt[a0 + ar * r + ac * c, b0 + br * r + bc * c]
                    if t & (TARGET_DAMAGED | TARGET_DESTROYED):
                        left[i, j] += 1.0 if t & TARGET_DAMAGED else 1.5
        for i in range(b):
            for j in range(b):
                out[m, 0, i, j] = uncovered[i, j] / max(cells[i, j], 1.0)
                out[m, 1, i, j] = math.log1p(left[i, j]) / 8.0


def target_codes(flood: NDArray[np.uint8], damage: NDArray[np.uint8],
                 min_grade: int) -> NDArray[np.uint8]:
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
