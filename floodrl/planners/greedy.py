"""A receding-horizon planner on the damage prior: what priors plus on-line search are worth.

At every decision the planner searches the fleet's joint action tree ``depth`` decisions deep for
the most *expected newly seen damage* plus a small coverage term, under a value map built from
the prior map and what the damage channel has revealed so far, and flies the first joint action
of the best plan that is provably safe. It knows what the agent knows: the poses (observation
``vector``), the prior map of the tile's static layers (given per episode through a hook, never
the hidden damage) and the flood/damage channel of its own observations.

Value map (planning grid of ``plan_res_m`` cells). For a cell ``c``::

    V[c] = min(ratio[c] · Σ_unseen p, n_unseen) + coverage_weight · n_unseen

over the 2 m pixels of ``c`` not yet covered, with ``p`` the prior probability and ``ratio =
(D + a) / (E + a)`` the local surprise: ``D`` damaged pixels revealed and ``E`` their prior
expectation, both summed over a window of half-side ``update_radius_m`` around ``c``, ``a =
update_strength``. Revealed damage near a cell raises its value, revealed absence lowers it. The
planner stamps the footprints of the decisions it executed with the simulator's kernel, from the
observed poses, so it knows the covered cells (up to the odd boundary cell that the float32 pose
vector rounds differently).
The damage channel is read back into the map frame through the crop's own affine frame
(:func:`floodrl.sim.kernels._crop_frame`), so only what the camera showed is used.

Search. Each drone's ``3^depth`` action sequences are flown in the env's physics (unicycle,
heading at the start of each 0.2 s step, ``action_repeat`` steps a decision) and scored by the
value of the planning cells their footprints newly sweep, plus ``lookahead_weight`` times the
value of a ``lookahead_m`` corridor ahead of the last pose. The ``beam`` best sequences per drone
(plus the continuation of the previous plan) enter a joint beam search over drones, whose score
subtracts the value swept twice by a pair. Plans are tried best first; the first that is
*safe* is flown.

Leaf value (off unless weights are set, :meth:`Search.with_leaf_value`). A sequence's score may
also count what the rest of the mission can reach from its last pose: ``w · φ``, where ``φ``
sums the value map over the drone's *own* cells (those nearer to it than to any other drone
now, on blocks of ``leaf_factor`` planning cells) in distance rings (:data:`LEAF_RINGS_M`)
and bearing sectors (ahead, side, behind) from that pose, counting only cells within the
distance the time left can fly (:func:`leaf_features`). The weights are learned from training
returns (:mod:`floodrl.experiment.leaf_value`).

Safety (never an action that crashes within the horizon, and never a state without a way out).
A joint plan is safe when every pose of every drone, at every physics step of the horizon, keeps
``border_margin_m`` inside the map and every pair keeps ``min_separation_m +
separation_margin_m``, **and** after the horizon each drone has an *escape* — fly straight 0 or
``escape_straight_m`` metres, then circle left or right at the full yaw rate — such that all the
escapes together keep those margins for one full circle after the last of them starts circling
(circles repeat, so that is forever). The previous plan's continuation with its own escape is
always among the candidates and stays safe, so once a safe plan exists every later decision has
one. Where none exists (it cannot, e.g., at a spawn closer to the border than a turn radius),
the planner relaxes the margins to zero, then flies the best in-horizon plan.
"""

from __future__ import annotations

import math
import os
import threading
import time
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from floodrl.config import Fleet, Greedy, Observation, Sensor
from floodrl.planners.base import Planner, PriorHook, moved_far
from floodrl.sim import kernels
from floodrl.sim.env import GRADE_VALUES, layer_window_m
from floodrl.sim.motion import (
    Physics,
    advance,
    circle_steps,
    escape_decisions,
    first_close,
    fly_decisions,
    fly_escape,
    inside,
)

_N_ESC = 5  # straight-0 left/right, straight-M left/right, the previous plan's own escape
# Leaf value features: value of the drone's own unswept cells in distance rings (edges in
# metres from the leaf pose) x bearing sectors (ahead |b| < 45 deg, side < 112.5, behind).
LEAF_RINGS_M = (0.0, 150.0, 300.0, 500.0, 800.0)
LEAF_SECTORS = 3
LEAF_FEATURES = (len(LEAF_RINGS_M) - 1) * LEAF_SECTORS


class Search(NamedTuple):
    """The search settings of :func:`plan_step` (from :class:`~floodrl.config.Greedy`).

    Attributes:
        depth: Decisions searched.
        beam: Sequences kept per drone.
        sep_margin, border_margin: Safety margins, metres.
        look_m, look_w: Look-ahead corridor length (m) and weight.
        esc_straight_dec: Decisions flown straight by the second kind of escape.
        leaf_w: ``(LEAF_FEATURES,)`` leaf-value weights (all zero = none), expected damaged
            pixels per unit of :func:`leaf_features`.
        leaf_edges: Distance ring edges of the leaf features, metres.
        leaf_factor: Planning cells per side of a leaf-feature block.
    """

    depth: int
    beam: int
    sep_margin: float
    border_margin: float
    look_m: float
    look_w: float
    esc_straight_dec: int
    leaf_w: NDArray[np.float64]
    leaf_edges: NDArray[np.float64]
    leaf_factor: int

    @staticmethod
    def of(config: Greedy, physics: Physics) -> Search:
        """The settings of ``config`` for a fleet flying ``physics``."""
        return Search(depth=int(config.depth), beam=int(config.beam),
                      sep_margin=float(config.separation_margin_m),
                      border_margin=float(config.border_margin_m),
                      look_m=float(config.lookahead_m), look_w=float(config.lookahead_weight),
                      esc_straight_dec=escape_decisions(config.escape_straight_m,
                                                        physics.speed * physics.dt,
                                                        physics.action_repeat),
                      leaf_w=np.zeros(LEAF_FEATURES, np.float64),
                      leaf_edges=np.asarray(LEAF_RINGS_M, np.float64),
                      leaf_factor=4)

    def with_leaf_value(self, weights: NDArray[np.floating]) -> Search:
        """These settings with the leaf value ``weights`` (``(LEAF_FEATURES,)``, see
        :func:`leaf_features`); all zero = no leaf value."""
        w = np.ascontiguousarray(weights, np.float64).reshape(-1)
        if w.shape != (LEAF_FEATURES,) or not np.isfinite(w).all():
            raise ValueError(f"leaf value: expected {LEAF_FEATURES} finite weights, got "
                             f"shape {w.shape}")
        return self._replace(leaf_w=w)


# ---- value map --------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _reveal(image: NDArray[np.uint8], poses: NDArray[np.float64], prior: NDArray[np.float32],
            seen: NDArray[np.uint8], dmg: NDArray[np.float64], exp: NDArray[np.float64],
            layer_step_m: float, half_m: float, res: float, factor: int,
            damaged_value: int) -> None:
    """Read each drone's flood/damage channel back into the map; count revealed damage.

    Only the crop pixels inside the camera footprint carry damage grades
    (:func:`floodrl.sim.kernels.footprint_crop_range`). Every map pixel such a crop pixel
    sampled (the env's nearest-neighbour sampling) is marked seen once; ``dmg`` and ``exp``
    (planning grid) get its damage (channel value ``>= damaged_value``) and its prior
    probability.
    """
    h_px, w_px = seen.shape
    map_h = h_px * res
    p = image.shape[1]
    per = image.shape[0] // poses.shape[0]  # 4 channels per drone, 7 with context
    lo, hi = kernels.footprint_crop_range(p, layer_step_m, half_m)
    for d in range(poses.shape[0]):
        c = math.cos(poses[d, 2])
        s = math.sin(poses[d, 2])
        row0, col0, dri, dci, drj, dcj = kernels._crop_frame(poses[d, 0], poses[d, 1], c, s,
                                                             layer_step_m, res, map_h, p)
        chan = image[per * d + 2]
        for i in range(lo, hi + 1):
            ri = row0 + i * dri
            ci = col0 + i * dci
            for j in range(lo, hi + 1):
                rf = ri + j * drj
                cf = ci + j * dcj
                if rf < 0.0 or rf >= h_px or cf < 0.0 or cf >= w_px:
                    continue
                r = int(rf)
                cc = int(cf)
                if seen[r, cc] != 0:
                    continue
                seen[r, cc] = 1
                gr = r // factor
                gc = cc // factor
                if chan[i, j] >= damaged_value:
                    dmg[gr, gc] += 1.0
                exp[gr, gc] += prior[r, cc]


@njit(cache=True, nogil=True)
def _box_sum(a: NDArray[np.float64], radius: int) -> NDArray[np.float64]:
    """Sum of ``a`` over the ``(2r + 1)²`` window around each cell (zero outside)."""
    h, w = a.shape
    cs = np.zeros((h + 1, w + 1), np.float64)
    for r in range(h):
        run = 0.0
        for c in range(w):
            run += a[r, c]
            cs[r + 1, c + 1] = cs[r, c + 1] + run
    out = np.empty((h, w), np.float64)
    for r in range(h):
        r0 = max(0, r - radius)
        r1 = min(h, r + radius + 1)
        for c in range(w):
            c0 = max(0, c - radius)
            c1 = min(w, c + radius + 1)
            out[r, c] = cs[r1, c1] - cs[r0, c1] - cs[r1, c0] + cs[r0, c0]
    return out


@njit(cache=True, nogil=True)
def _value_map(prior: NDArray[np.float32], cov: NDArray[np.uint8], dmg: NDArray[np.float64],
               exp: NDArray[np.float64], factor: int, radius: int, strength: float,
               coverage_weight: float) -> NDArray[np.float64]:
    """The planning-grid value map ``V`` of the module docstring."""
    h_px, w_px = cov.shape
    hc = dmg.shape[0]
    wc = dmg.shape[1]
    unseen_p = np.zeros((hc, wc), np.float64)
    unseen_n = np.zeros((hc, wc), np.float64)
    for r in range(h_px):
        gr = r // factor
        for c in range(w_px):
            if cov[r, c] == 0:
                gc = c // factor
                unseen_p[gr, gc] += prior[r, c]
                unseen_n[gr, gc] += 1.0
    bd = _box_sum(dmg, radius)
    be = _box_sum(exp, radius)
    out = np.empty((hc, wc), np.float64)
    for r in range(hc):
        for c in range(wc):
            ratio = (bd[r, c] + strength) / (be[r, c] + strength)
            out[r, c] = min(ratio * unseen_p[r, c], unseen_n[r, c]) + coverage_weight * unseen_n[
                r, c]
    return out


# ---- search -----------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _sweep(value: NDArray[np.float64], mark: NDArray[np.int64], mark_id: int, x: float, y: float,
           th: float, half_m: float, res: float, cells: NDArray[np.int32], n_cells: int) -> tuple[
               float, int]:
    """Collect the value of planning cells under a footprint not yet marked ``mark_id``.

    Cells are the footprint's rows and column spans of :func:`floodrl.sim.kernels._row_interval`
    on the planning grid. Newly collected cells are appended to ``cells`` (as ``r·W + c``) while
    there is room. Returns ``(value, n_cells)``.
    """
    h, w = value.shape
    map_h = h * res
    c = math.cos(th)
    s = math.sin(th)
    r0, r1 = kernels._row_range(x, y, c, s, half_m, res, map_h, h)
    total = 0.0
    for row in range(r0, r1 + 1):
        c0, c1 = kernels._row_interval(row, x, y, c, s, half_m, res, map_h, w)
        for col in range(c0, c1 + 1):
            if mark[row, col] != mark_id:
                mark[row, col] = mark_id
                total += value[row, col]
                if n_cells < cells.shape[0]:
                    cells[n_cells] = row * w + col
                    n_cells += 1
    return total, n_cells


@njit(cache=True, nogil=True)
def _corridor(value: NDArray[np.float64], mark: NDArray[np.int64], mark_id: int, x: float,
              y: float, th: float, half_m: float, length_m: float, res: float) -> float:
    """Value of the unmarked planning cells in the ``length_m`` corridor ahead of a footprint."""
    if length_m <= 0.0:
        return 0.0
    h, w = value.shape
    map_h = h * res
    c = math.cos(th)
    s = math.sin(th)
    total = 0.0
    n_f = int(length_m / res)
    n_u = int(2.0 * half_m / res)
    for i in range(n_f):
        f = half_m + (i + 0.5) * res
        for j in range(n_u):
            u = -half_m + (j + 0.5) * res
            px = x + f * c + u * s
            py = y + f * s - u * c
            col = int(math.floor(px / res))
            row = int(math.floor((map_h - py) / res))
            if 0 <= row < h and 0 <= col < w and mark[row, col] != mark_id:
                total += value[row, col]
    return total


@njit(cache=True, nogil=True)
def _coarse_owned(value: NDArray[np.float64], poses: NDArray[np.float64], res: float,
                  factor: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """``(Hk, Wk)`` block sums of ``value`` over ``factor x factor`` planning cells, and the
    drone each block belongs to: the one nearest its centre now (so drones do not all count
    the same far value)."""
    h, w = value.shape
    hk = (h + factor - 1) // factor
    wk = (w + factor - 1) // factor
    coarse = np.zeros((hk, wk), np.float64)
    for r in range(h):
        for c in range(w):
            coarse[r // factor, c // factor] += value[r, c]
    own = np.zeros((hk, wk), np.int64)
    map_h = h * res
    cell = res * factor
    for r in range(hk):
        cy = map_h - (r + 0.5) * cell
        for c in range(wk):
            cx = (c + 0.5) * cell
            best = 1e300
            for d in range(poses.shape[0]):
                dd = (poses[d, 0] - cx) ** 2 + (poses[d, 1] - cy) ** 2
                if dd < best:
                    best = dd
                    own[r, c] = d
    return coarse, own


@njit(cache=True, nogil=True)
def leaf_features(coarse: NDArray[np.float64], own: NDArray[np.int64], drone: int, x: float,
                  y: float, th: float, reach_m: float, cell_m: float, map_h: float,
                  edges: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """Fill ``out`` (``(rings · LEAF_SECTORS,)``) with the value of ``drone``'s coarse blocks
    (side ``cell_m`` metres) per distance ring and bearing sector from the leaf pose ``(x, y,
    th)``, counting only blocks within ``reach_m`` metres (what the time left can reach)."""
    out[:] = 0.0
    n_ring = edges.shape[0] - 1
    hk, wk = coarse.shape
    top = min(edges[n_ring], reach_m)
    for r in range(hk):
        cy = map_h - (r + 0.5) * cell_m
        for c in range(wk):
            v = coarse[r, c]
            if v == 0.0 or own[r, c] != drone:
                continue
            dx = (c + 0.5) * cell_m - x
            dy = cy - y
            dist = math.sqrt(dx * dx + dy * dy)
            if dist >= top:
                continue
            k = 0
            while k < n_ring - 1 and dist >= edges[k + 1]:
                k += 1
            b = abs(math.atan2(dy, dx) - th)
            b = b % (2.0 * math.pi)
            if b > math.pi:
                b = 2.0 * math.pi - b
            sec = 0 if b < 0.25 * math.pi else (1 if b < 0.625 * math.pi else 2)
            out[k * LEAF_SECTORS + sec] += v


@njit(cache=True, nogil=True)
def plan_step(poses: NDArray[np.float64], value: NDArray[np.float64], res: float, map_w: float,
              map_h: float, physics: Physics, steps_left: int, search: Search,
              tail: NDArray[np.int64], tail_esc: NDArray[np.int64], has_tail: bool,
              mark: NDArray[np.int64], mark_base: int) -> tuple[
                  NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], int, int]:
    """One receding-horizon decision for the fleet (see the module docstring).

    Args:
        poses: ``(N, 3)`` current poses.
        value: ``(Hc, Wc)`` planning-grid value map.
        res: Planning cell size, metres.
        map_w, map_h: Map extent, metres.
        physics: Speed, yaw rate, dt, action repeat, footprint and minimum separation.
        steps_left: Physics steps left in the mission.
        search: Depth, beam, margins, look-ahead and escape settings.
        tail: ``(N, depth)`` the previous plan's continuation (valid when ``has_tail``).
        tail_esc: ``(N, 2)`` its escape: straight decisions left, turn action (0 or 2).
        has_tail: Whether a verified previous plan exists.
        mark: ``(Hc, Wc)`` int64 scratch marks; ids from ``mark_base`` on are used.
        mark_base: First free mark id.

    Returns:
        ``(actions (N,), next tail (N, depth), next tail escape (N, 2), status, next mark
        id)``; status 0 = a safe plan, 1 = safe only with zero margins, 2 = in-horizon safe only
        (no escape), 3 = nothing safe found (the continuation or straight flight is flown).
    """
    depth, beam, sep_margin, border_margin = (search.depth, search.beam, search.sep_margin,
                                              search.border_margin)
    esc_straight_dec = search.esc_straight_dec
    action_repeat = physics.action_repeat
    half_m, min_sep = physics.half_m, physics.min_sep
    n_dr = poses.shape[0]
    n_seq = 3**depth
    step = physics.speed * physics.dt
    dtheta = physics.yaw_rate * physics.dt
    hor = min(depth * action_repeat, steps_left)
    need_escape = steps_left > depth * action_repeat
    n_circle = circle_steps(dtheta)
    esc_len = esc_straight_dec * action_repeat + n_circle
    hc, wc = value.shape
    cap = 4096
    # Per (drone, sequence): value, border feasibility, poses along the horizon, swept cells.
    val = np.zeros((n_dr, n_seq), np.float64)
    feas = np.zeros((n_dr, n_seq), np.bool_)
    track = np.zeros((n_dr, n_seq, max(hor, 1), 3), np.float64)
    term = np.zeros((n_dr, n_seq, 3), np.float64)
    cells = np.zeros((n_dr, n_seq, cap), np.int32)
    ncell = np.zeros((n_dr, n_seq), np.int64)
    seq_act = np.zeros((n_seq, depth), np.int64)
    for q in range(n_seq):
        rem = q
        for j in range(depth - 1, -1, -1):
            seq_act[q, j] = rem % 3
            rem //= 3
    use_leaf = need_escape and np.any(search.leaf_w != 0.0)
    lf = search.leaf_factor
    coarse, own = _coarse_owned(value, poses, res, lf) if use_leaf else (
        np.zeros((1, 1), np.float64), np.zeros((1, 1), np.int64))
    phi = np.zeros(search.leaf_w.shape[0], np.float64)
    reach = (steps_left - hor) * step
    mid = mark_base
    for d in range(n_dr):
        for q in range(n_seq):
            mid += 1
            trk = track[d, q]
            x, y, th = fly_decisions(trk, poses[d, 0], poses[d, 1], poses[d, 2], seq_act[q],
                                     action_repeat, hor, step, dtheta)
            ok = True
            total = 0.0
            nc = 0
            for t in range(hor):
                if not inside(trk[t, 0], trk[t, 1], map_w, map_h, border_margin):
                    ok = False
                v, nc = _sweep(value, mark, mid, trk[t, 0], trk[t, 1], trk[t, 2], half_m, res,
                               cells[d, q], nc)
                total += v
            term[d, q, 0] = x
            term[d, q, 1] = y
            term[d, q, 2] = th
            if need_escape:
                total += search.look_w * _corridor(value, mark, mid, x, y, th, half_m,
                                                   search.look_m, res)
            if use_leaf:
                leaf_features(coarse, own, d, x, y, th, reach, res * lf, hc * res,
                              search.leaf_edges, phi)
                for k in range(phi.shape[0]):
                    total += search.leaf_w[k] * phi[k]
            val[d, q] = total
            feas[d, q] = ok
            ncell[d, q] = nc
    # Escapes: (straight decisions, turn action) per option; option 4 is the tail's own.
    esc_m = np.array([0, 0, esc_straight_dec, esc_straight_dec, 0], np.int64)
    esc_a = np.array([0, 2, 0, 2, 0], np.int64)
    tail_idx = np.full(n_dr, -1, np.int64)
    if has_tail:
        for d in range(n_dr):
            q = 0
            for j in range(depth):
                q = q * 3 + tail[d, j]
            tail_idx[d] = q
    esc_track = np.zeros((n_dr, n_seq, _N_ESC, max(esc_len, 1), 2), np.float64)
    esc_ok = np.zeros((n_dr, n_seq, _N_ESC), np.bool_)
    esc_n = np.zeros((n_dr, n_seq, _N_ESC), np.int64)
    if need_escape:
        for d in range(n_dr):
            for q in range(n_seq):
                if not feas[d, q]:
                    continue
                for e in range(_N_ESC):
                    m_dec = esc_m[e]
                    act = esc_a[e]
                    if e == _N_ESC - 1:
                        if tail_idx[d] != q:
                            continue
                        m_dec = tail_esc[d, 0]
                        act = tail_esc[d, 1]
                    n_st = m_dec * action_repeat
                    length = n_st + n_circle
                    esc_ok[d, q, e] = fly_escape(esc_track[d, q, e], term[d, q, 0], term[d, q, 1],
                                                 term[d, q, 2], n_st, act, length, step, dtheta,
                                                 map_w, map_h, border_margin)
                    esc_n[d, q, e] = length
    # Candidates per drone: the best `beam` sequences with an escape, plus the continuation.
    kmax = beam + 1
    cand = np.full((n_dr, kmax), -1, np.int64)
    ncand = np.zeros(n_dr, np.int64)
    for d in range(n_dr):
        order = np.argsort(-val[d])
        for q in order:
            if ncand[d] >= beam:
                break
            if not feas[d, q]:
                continue
            if need_escape and not esc_ok[d, q].any():
                continue
            cand[d, ncand[d]] = q
            ncand[d] += 1
        if ncand[d] == 0:
            # No way out for this drone: keep what is safe within the horizon (status 2 at best).
            for q in order:
                if ncand[d] >= beam:
                    break
                if feas[d, q]:
                    cand[d, ncand[d]] = q
                    ncand[d] += 1
        t_q = tail_idx[d]
        if t_q >= 0:
            present = False
            for k in range(ncand[d]):
                if cand[d, k] == t_q:
                    present = True
            if not present:
                cand[d, ncand[d]] = t_q
                ncand[d] += 1
    # Pair tables over candidates: in-horizon separation and value swept by both.
    pair_ok = np.ones((n_dr, n_dr, kmax, kmax), np.bool_)
    overlap = np.zeros((n_dr, n_dr, kmax, kmax), np.float64)
    for d1 in range(n_dr):
        for d2 in range(d1 + 1, n_dr):
            for i in range(ncand[d1]):
                qa = cand[d1, i]
                mid += 1
                for c in range(ncell[d1, qa]):
                    cell = cells[d1, qa, c]
                    mark[cell // wc, cell % wc] = mid
                for j in range(ncand[d2]):
                    qb = cand[d2, j]
                    ok = first_close(track[d1, qa], track[d2, qb], min_sep + sep_margin,
                                     hor) == hor
                    pair_ok[d1, d2, i, j] = ok
                    pair_ok[d2, d1, j, i] = ok
                    ov = 0.0
                    for c in range(ncell[d2, qb]):
                        cell = cells[d2, qb, c]
                        if mark[cell // wc, cell % wc] == mid:
                            ov += value[cell // wc, cell % wc]
                    overlap[d1, d2, i, j] = ov
                    overlap[d2, d1, j, i] = ov
    # Joint beam over drones.
    width = 4096
    combo = np.zeros((width, n_dr), np.int64)
    score = np.zeros(width, np.float64)
    n_combo = 0
    for i in range(ncand[0]):
        combo[n_combo, 0] = i
        score[n_combo] = val[0, cand[0, i]]
        n_combo += 1
    for d in range(1, n_dr):
        new_combo = np.zeros((n_combo * ncand[d], n_dr), np.int64)
        new_score = np.zeros(n_combo * ncand[d], np.float64)
        m = 0
        for b in range(n_combo):
            for j in range(ncand[d]):
                ok = True
                s = score[b] + val[d, cand[d, j]]
                for prev in range(d):
                    i = combo[b, prev]
                    if not pair_ok[prev, d, i, j]:
                        ok = False
                        break
                    s -= overlap[prev, d, i, j]
                if ok:
                    new_combo[m] = combo[b]
                    new_combo[m, d] = j
                    new_score[m] = s
                    m += 1
        keep = np.argsort(-new_score[:m])[:width]
        n_combo = len(keep)
        for b in range(n_combo):
            combo[b] = new_combo[keep[b]]
            score[b] = new_score[keep[b]]
    order = np.argsort(-score[:n_combo])
    # Lazily checked escape pairs: -1 unknown, 0 no, 1 yes.
    esc_pair = np.full((n_dr, n_dr, kmax, kmax, _N_ESC, _N_ESC), -1, np.int8)
    assign = np.zeros(n_dr, np.int64)
    chosen = -1
    status = 3
    if n_combo > 0 and not need_escape:
        chosen = order[0]
        status = 0
    elif n_combo > 0:
        for b in order:
            # Depth-first search over escape assignments.
            level = 0
            assign[:] = -1
            found = False
            while level >= 0:
                assign[level] += 1
                if assign[level] >= _N_ESC:
                    assign[level] = -1
                    level -= 1
                    continue
                d = level
                q = cand[d, combo[b, d]]
                e = assign[d]
                if not esc_ok[d, q, e]:
                    continue
                good = True
                for prev in range(d):
                    i = combo[b, prev]
                    j = combo[b, d]
                    ep = assign[prev]
                    known = esc_pair[prev, d, i, j, ep, e]
                    if known < 0:
                        qp = cand[prev, i]
                        # Both escapes circle on, so the pair is checked over the longer one.
                        n_pair = max(esc_n[prev, qp, ep], esc_n[d, q, e])
                        r = first_close(esc_track[prev, qp, ep], esc_track[d, q, e],
                                        min_sep + sep_margin, n_pair) == n_pair
                        known = 1 if r else 0
                        esc_pair[prev, d, i, j, ep, e] = known
                    if known == 0:
                        good = False
                        break
                if not good:
                    continue
                if level == n_dr - 1:
                    found = True
                    break
                level += 1
            if found:
                chosen = b
                status = 0
                break
        if chosen < 0:
            chosen = order[0]
            status = 2
    actions = np.ones(n_dr, np.int64)
    next_tail = np.ones((n_dr, depth), np.int64)
    next_esc = np.zeros((n_dr, 2), np.int64)
    if chosen < 0:
        # Nothing in-horizon safe: fly the continuation if there is one, else straight.
        for d in range(n_dr):
            if has_tail:
                actions[d] = tail[d, 0]
        return actions, next_tail, next_esc, 3, mid + 1
    for d in range(n_dr):
        q = cand[d, combo[chosen, d]]
        actions[d] = seq_act[q, 0]
        for j in range(depth - 1):
            next_tail[d, j] = seq_act[q, j + 1]
        e = assign[d] if status == 0 and need_escape else 0
        if e < 0:
            e = 0
        m_dec = esc_m[e]
        act = esc_a[e]
        if e == _N_ESC - 1:
            m_dec = tail_esc[d, 0]
            act = tail_esc[d, 1]
        if m_dec > 0:
            next_tail[d, depth - 1] = 1
            next_esc[d, 0] = m_dec - 1
        else:
            next_tail[d, depth - 1] = act
            next_esc[d, 0] = 0
        next_esc[d, 1] = act
    return actions, next_tail, next_esc, status, mid + 1


def flown_actions(before: NDArray[np.float64], after: NDArray[np.float64], n_steps: int,
                  dtheta: float, planned: NDArray[np.int64]) -> NDArray[np.int64]:
    """The ``(N,)`` actions the fleet flew between poses ``before`` and ``after`` (``(N, 3)``).

    A decision holds one action for its ``n_steps`` physics steps, each turning by ``(1 −
    action) · dtheta`` radians, so the heading change tells the action. The planner stamps
    what was flown, not what it proposed: when it labels another pilot's flight (DAgger) or a
    shield overrides it, its coverage record still follows the fleet. A drone whose heading
    change is no whole number of turns (a reset nobody flagged) keeps its ``planned`` action.
    """
    if n_steps <= 0 or dtheta <= 0.0:
        return planned.copy()
    turn = np.angle(np.exp(1j * (after[:, 2] - before[:, 2]))) / (n_steps * dtheta)
    whole = np.rint(turn)
    ok = (np.abs(turn - whole) < 0.25) & (np.abs(whole) <= 1.0)
    return np.where(ok, 1 - whole, planned).astype(np.int64)


@njit(cache=True, nogil=True)
def _stamp_decision(cov: NDArray[np.uint8], tgt: NDArray[np.uint8], poses: NDArray[np.float64],
                    actions: NDArray[np.int64], n_steps: int, physics: Physics,
                    res: float) -> None:
    """Stamp the footprints of one executed decision into the planner's own coverage record
    (``tgt``: a zero layer of map size; the kernel reads target codes at each stamped cell)."""
    gains = np.zeros(4, np.int64)
    half_m = physics.half_m
    step = physics.speed * physics.dt
    dtheta = physics.yaw_rate * physics.dt
    for d in range(poses.shape[0]):
        x = poses[d, 0]
        y = poses[d, 1]
        th = poses[d, 2]
        for _ in range(n_steps):
            nx, ny, nth = advance(x, y, th, actions[d], step, dtheta)
            kernels.stamp_footprint(cov, tgt, nx, ny, nth, half_m, res, gains, x, y, th)
            x, y, th = nx, ny, nth


class _EnvState:
    """What the planner remembers of one env's episode."""

    def __init__(self, prior: NDArray[np.float32], hc: int, wc: int, depth: int,
                 n_drones: int) -> None:
        h, w = prior.shape
        self.prior = prior
        self.cov = np.zeros((h, w), np.uint8)
        self.seen = np.zeros((h, w), np.uint8)
        self.dmg = np.zeros((hc, wc), np.float64)
        self.exp = np.zeros((hc, wc), np.float64)
        self.mark = np.zeros((hc, wc), np.int64)
        self.mark_id = 1
        self.tail = np.ones((n_drones, depth), np.int64)
        self.tail_esc = np.zeros((n_drones, 2), np.int64)
        self.has_tail = False
        self.decision = 0
        self.last_poses: NDArray[np.float64] | None = None
        self.last_actions = np.ones(n_drones, np.int64)


class GreedyPlanner(Planner[_EnvState]):
    """SB3-policy-like receding-horizon planner on a prior map (module docstring).

    Env ``i`` starts a new episode (new prior, empty record) when ``episode_start[i]`` is true,
    when it has no state yet, or when its poses jumped (a reset nobody flagged); once its
    mission is over it flies straight (the caller ignores those actions).

    Args:
        fleet, sensor, observation: Environment sections (physics, footprint, crop size).
        map_size_m: Map edge (square) or ``(map_w, map_h)``, metres.
        config: Search settings (``baselines.greedy``; defaults when None).
        prior_for: Hook ``prior_for(env_index) -> (H, W)`` damage probabilities of the tile env
            ``env_index`` of the batch is playing, called at the first decision of each episode.
            Only the static layers may go into it (the baselines module builds it from the prior
            model). Without a hook (or before :meth:`set_prior`) the prior is uniform
            ``uniform_prior``, which makes the planner a pure coverage planner.
        res: Pixel size of the tiles, metres.
        min_grade: Lowest damage grade counted as damaged (``reward.target_min_grade``).
        uniform_prior: The prior probability used without a hook.
        threads: Threads deciding the envs of a batch side by side (the search kernels release
            the GIL; the actions do not depend on it); None = one per CPU core.

    Raises:
        ValueError: On a non-positive map size.

    Attributes:
        decision_s: Wall time of each decision, seconds.
        status_counts: ``(4,)`` decisions per :func:`plan_step` status.
    """

    def __init__(self, fleet: Fleet, sensor: Sensor, observation: Observation,
                 map_size_m: float | tuple[float, float], config: Greedy | None = None,
                 prior_for: PriorHook | None = None, res: float = 2.0, min_grade: int = 1,
                 uniform_prior: float = 0.0, threads: int | None = None) -> None:
        config = Greedy() if config is None else config
        super().__init__(fleet.n_drones, map_size_m,
                         (os.cpu_count() or 1) if threads is None else threads)
        self.res = float(res)
        self.w_px = int(round(self.map_w / self.res))
        self.h_px = int(round(self.map_h / self.res))
        factor = max(1, int(round(config.plan_res_m / self.res)))
        while factor > 1 and (self.w_px % factor or self.h_px % factor):
            factor -= 1
        self.factor = factor
        self.hc, self.wc = self.h_px // factor, self.w_px // factor
        self.plan_res = self.res * factor
        self.config = config
        self.physics = Physics.of(fleet, sensor)
        self.search = Search.of(config, self.physics)
        self.layer_step_m = layer_window_m(sensor, observation) / int(observation.crop_px)
        self.damaged_value = int(GRADE_VALUES[int(min_grade)])
        self.radius = max(0, int(round(config.update_radius_m / self.plan_res)))
        self.prior_for = prior_for
        self.uniform_prior = float(uniform_prior)
        self._priors: dict[int, NDArray[np.float32]] = {}
        self._zero = np.zeros((self.h_px, self.w_px), np.uint8)
        self.decision_s: list[float] = []
        self.status_counts = np.zeros(4, np.int64)
        self._count_lock = threading.Lock()  # decisions of a batch may run on several threads

    def warmup(self) -> None:
        """Compile (or load from Numba's cache) every kernel with one decision on a blank
        state, so that no recorded decision time includes compilation."""
        n = self.n
        xs = 0.5 * self.map_w + (np.arange(n) - 0.5 * (n - 1)) * min(
            100.0, 0.8 * self.map_w / max(n, 1))
        poses = np.stack([xs, np.full(n, 0.5 * self.map_h), np.full(n, 0.5 * math.pi)], axis=1)
        st = _EnvState(np.zeros((self.h_px, self.w_px), np.float32), self.hc, self.wc,
                       self.search.depth, n)
        image = np.zeros((4 * n, 8, 8), np.uint8)
        counts = self.status_counts.copy()
        for _ in range(2):
            self.decide(st, poses, image)
        self.status_counts = counts

    def set_prior(self, env_index: int, prior: NDArray[np.floating]) -> None:
        """Use ``prior`` ``(H, W)`` for env ``env_index``'s next episode (instead of the hook)."""
        arr = np.ascontiguousarray(prior, np.float32)
        if arr.shape != (self.h_px, self.w_px):
            raise ValueError(f"prior: expected shape {(self.h_px, self.w_px)}, got {arr.shape}")
        self._priors[int(env_index)] = arr

    def _prior(self, e: int) -> NDArray[np.float32]:
        if e in self._priors:
            return self._priors[e]
        if self.prior_for is not None:
            arr = np.ascontiguousarray(self.prior_for(e), np.float32)
            if arr.shape != (self.h_px, self.w_px):
                raise ValueError(f"prior_for({e}): expected shape {(self.h_px, self.w_px)}, "
                                 f"got {arr.shape}")
            return arr
        return np.full((self.h_px, self.w_px), self.uniform_prior, np.float32)

    def _begin_episode(self, e: int, poses: NDArray[np.float64],
                       image: NDArray[np.uint8] | None) -> _EnvState:
        # Episode setup (the prior map of the tile) is not part of a decision's time.
        st = _EnvState(self._prior(e), self.hc, self.wc, self.search.depth, self.n)
        gains = np.zeros(4, np.int64)
        # The env stamps the start footprints at reset; so does the planner's record.
        kernels.stamp_fleet(st.cov, self._zero, poses, self.physics.half_m, self.res, gains)
        return st

    def _jumped(self, state: _EnvState, poses: NDArray[np.float64]) -> bool:
        return moved_far(state.last_poses, poses, self.physics.decision_m)

    def _next_actions(self, e: int, state: _EnvState, poses: NDArray[np.float64],
                      image: NDArray[np.uint8] | None) -> NDArray[np.int64] | None:
        k, n_phys = self.physics.action_repeat, self.physics.n_phys
        if state.decision * k >= n_phys:
            return None  # the episode is over; the caller ignores this env's action
        t0 = time.perf_counter()
        actions = self.decide(state, poses, image)
        self.decision_s.append(time.perf_counter() - t0)
        return actions

    def decide(self, st: _EnvState, poses: NDArray[np.float64],
               image: NDArray[np.uint8] | None) -> NDArray[np.int64]:
        """One decision for one env: update the record and value map, search, act."""
        cfg = self.config
        k, n_phys = self.physics.action_repeat, self.physics.n_phys
        if st.last_poses is not None:
            n_steps = max(min(k, n_phys - (st.decision - 1) * k), 0)
            flown = flown_actions(st.last_poses, poses, n_steps,
                                  self.physics.yaw_rate * self.physics.dt, st.last_actions)
            if (flown != st.last_actions).any():
                # Someone else (a pilot it labels, a shield) chose this decision: the previous
                # plan's continuation no longer starts where the fleet is.
                st.has_tail = False
            _stamp_decision(st.cov, self._zero, st.last_poses, flown, n_steps,
                            self.physics, self.res)
        if image is not None:
            _reveal(np.ascontiguousarray(image, np.uint8), poses, st.prior, st.seen, st.dmg,
                    st.exp, self.layer_step_m, self.physics.half_m, self.res, self.factor,
                    self.damaged_value)
        value = _value_map(st.prior, st.cov, st.dmg, st.exp, self.factor, self.radius,
                           float(cfg.update_strength), float(cfg.coverage_weight))
        steps_left = max(1, n_phys - st.decision * k)
        actions, tail, tail_esc, status, mark_id = plan_step(
            poses, value, self.plan_res, self.map_w, self.map_h, self.physics, steps_left,
            self.search, st.tail, st.tail_esc, st.has_tail, st.mark, st.mark_id)
        if status == 2 or status == 3:
            # Retry without margins before giving up the escape guarantee.
            bare = self.search._replace(sep_margin=0.0, border_margin=0.0)
            a2, t2, e2, s2, mark_id = plan_step(
                poses, value, self.plan_res, self.map_w, self.map_h, self.physics, steps_left,
                bare, st.tail, st.tail_esc, st.has_tail, st.mark, mark_id)
            if s2 == 0:
                actions, tail, tail_esc, status = a2, t2, e2, 1
        with self._count_lock:
            self.status_counts[status] += 1
        st.mark_id = mark_id
        st.tail, st.tail_esc = tail, tail_esc
        st.has_tail = status <= 1
        st.last_poses = poses.copy()
        st.last_actions = actions.copy()
        st.decision += 1
        return actions
