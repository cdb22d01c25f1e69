"""A safety shield for fleet policies: replace a joint action that has no way out by the nearest
one that has (shielded RL).

The shield sits between a policy (PPO, a planner, anything that emits ``MultiDiscrete``
actions) and :class:`~floodrl.sim.env.FleetCoverageEnv`. It reads only the poses in
``observation["vector"]`` (per drone ``x/map_w, y/map_h, sin θ, cos θ``; x east, y north, metres,
θ counter-clockwise from east) and, per env, keeps the proposed joint action when it is
*provably safe*, else swaps it for the safe joint action that changes the fewest drones' actions.

Safety is the greedy planner's escape guarantee (:mod:`floodrl.planners.greedy`), in the env's
own physics (:func:`floodrl.sim.motion.advance`: unicycle at ``fleet.speed_mps``, heading
at the start of each ``fleet.dt_s`` step, ``fleet.action_repeat`` steps a decision). A joint
action is safe when there is, per drone, a *plan*

1. the proposed action for one decision,
2. any action sequence for the next ``horizon_decisions − 1`` decisions,
3. an *escape*: straight for ``s`` decisions, ``s ∈ {0, …, S}`` with ``S =
   round(escape_straight_m / metres per decision)``, then circling left or right at the full
   yaw rate,

such that every drone stays ``border_margin_m`` inside ``[0, map_w] × [0, map_h]`` and every
pair at least ``fleet.min_separation_m + separation_margin_m`` apart, at every physics step until
one full circle after the last drone starts circling. All drones then fly circles of one
period, so the joint state repeats: the fleet is safe forever. Pairs are checked with
:func:`floodrl.sim.motion.first_close` on tracks of one common length (every escape circles
on to the end of the window, so the pair check compares real poses at every step).

Unlike the greedy planner (which remembers its previous plan and needs only the escapes
"straight 0 or ``escape_straight_m``"), the shield is stateless: it offers every straight length
``0…S``, so the family of plans is closed under time shift: the plan proven at one decision,
minus its first decision, is again in the family at the next one. Once a decision is safe, a
safe joint action therefore exists at every later decision (up to the ~1e-4 m of the float32
pose vector, which the margins absorb). Where none exists with the margins, they are relaxed to
zero; where none exists even then (a drone already too close to a border, heading at it, or a
spawn without room to turn), the shield flies the joint action whose best plan crashes latest.

Which safe joint action replaces an unsafe proposal (deterministic): the fewest drones changed,
then the smallest total ``|new − proposed|`` (a turn becomes straight before it becomes the other
turn), then changes of lower-index drones before higher-index ones (higher-index drones stay
stable), then the lower joint code (drone 0 the most significant base-3 digit).

The check runs in one Numba call over all envs of a batch. Tracks and pair checks are computed
lazily (a safe proposal in open air costs about one track per drone and one check per pair) and
cached within the decision; a joint action is first tested pair by pair (each pair of drones
alone must have fitting plans, cached per pair of first actions), then by a search over drones,
nearest pairs first, with conflict-directed backjumping. Costs, 16 envs × 3 drones on a 2-core
CPU: about 1 ms a call on states of a random policy (a quarter of whose proposals are
overridden), a few ms for a tight cluster; a state with no safe action at all (the latest-crash
search) can take up to ~0.1 s.

Shared with the greedy planner (:mod:`floodrl.planners.greedy`) through
:mod:`floodrl.sim.motion`: the physics (``advance``, ``fly_decisions``), the escape family
(``escape_decisions``, ``circle_steps``), the border test (``inside``) and the pair test
(``first_close``). Two parts are the shield's own: it flies an escape's straight leg and circle
from the heading at its start and :func:`~floodrl.sim.motion.circle_template` rotated onto it
(templates made once per shield, no trigonometry per step; equal to stepping ``advance`` up to
rounding, where the planner's :func:`~floodrl.sim.motion.fly_escape` steps it), and it searches
the escapes of a joint action with backjumping over every straight length, where the planner
needs only two lengths and its previous plan.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from floodrl.config import Fleet
from floodrl.sim.motion import (
    circle_steps,
    circle_template,
    escape_decisions,
    first_close,
    fly_decisions,
    inside,
    map_extent,
    poses_from_vector,
)

STATUS_SAFE = 0  # the chosen joint action is safe with the margins
STATUS_SAFE_NO_MARGIN = 1  # ...only with zero margins
STATUS_UNSAFE = 2  # no joint action is safe: the one whose best plan crashes latest
MAX_DRONES = 6  # 3^N joint actions per env; 729 is plenty
MAX_HORIZON = 4
ESCAPE_STRAIGHT_M = 200.0  # default longest straight leg of an escape, metres (greedy's too)


class Flight(NamedTuple):
    """How the shield flies a plan (``C = 3^(h−1)`` continuations, ``L`` steps a track).

    Attributes:
        plans: ``(3, C, h)`` the decisions of each plan: first action, then a continuation
            (straight first, so the search tries it first).
        circles: ``(2, L, 2)`` :func:`~floodrl.sim.motion.circle_template` left and right.
        n_esc: Escapes per plan, ``2·(S + 1)``: straight ``e // 2`` decisions, then circling
            left (``e`` even) or right.
        k: Physics steps per decision.
        step, dtheta: Metres and radians per physics step.
        map_w, map_h: Map extent, metres.
    """

    plans: NDArray[np.int64]
    circles: NDArray[np.float64]
    n_esc: int
    k: int
    step: float
    dtheta: float
    map_w: float
    map_h: float


class Tracks(NamedTuple):
    """The tracks of one call, per drone, first action, continuation and escape; an entry is
    valid while its stamp is the call's.

    Attributes:
        xy: ``(N, 3, C, n_esc, L, 2)`` positions after each physics step, metres.
        stamp: ``(N, 3, C, n_esc)`` int64 stamps.
        margin: ``(N, 3, C, n_esc)`` smallest distance to the border over the track, metres.
        crash: ``(N, 3, C, n_esc)`` first physics step outside the map (``L`` if none).
    """

    xy: NDArray[np.float64]
    stamp: NDArray[np.int64]
    margin: NDArray[np.float64]
    crash: NDArray[np.int64]


class Memo(NamedTuple):
    """Stamped results of one call: ``val[key]`` is valid where ``stamp[key]`` is the call's.

    The shield keeps three: pair checks ``(2 tiers, P pairs, 3·C·n_esc, 3·C·n_esc)`` int8,
    first-close steps ``(P, 3·C·n_esc, 3·C·n_esc)`` int32 and pair feasibility ``(2, P, 3, 3)``
    int8 per first actions (``P`` drone pairs).
    """

    stamp: NDArray[np.int64]
    val: NDArray[np.integer]


class ShieldTables(NamedTuple):
    """The fixed part of the search, built once per shield.

    Attributes:
        digits: ``(3^N, N)`` the actions of each joint code.
        pair_of: ``(N, N)`` index of each drone pair ``p < d``.
        min_sep: ``fleet.min_separation_m``.
        flight: How plans are flown.
    """

    digits: NDArray[np.int64]
    pair_of: NDArray[np.int64]
    min_sep: float
    flight: Flight


class ShieldScratch(NamedTuple):
    """The caches of one call (entries of older stamps are stale).

    Attributes:
        tracks: The plans' tracks.
        pairs: Pair checks per tier and pair of options.
        first: First-close steps per pair of options.
        feasible: Pair feasibility per tier and pair of first actions.
    """

    tracks: Tracks
    pairs: Memo
    first: Memo
    feasible: Memo


@njit(cache=True, nogil=True)
def _fly(out: NDArray[np.float64], x: float, y: float, th: float, plan: NDArray[np.int64],
         n_straight: int, turn: int, fl: Flight) -> tuple[float, int]:
    """Fly one plan (its decisions, then an escape) and record its track.

    The decisions are flown with :func:`~floodrl.sim.motion.fly_decisions`; the escape's
    straight leg keeps the heading, and its circle is ``fl.circles`` rotated onto the heading
    (the dynamics are rotation invariant; this saves the trigonometry of each step).

    Args:
        out: ``(L, 2)`` positions after each physics step, metres; written.
        x, y, th: Start pose (metres, radians).
        plan: ``(h,)`` actions of the plan's decisions.
        n_straight: Straight decisions of the escape.
        turn: Circling action (0 left, 2 right) until the end of the track.
        fl: Physics, map and circle templates.

    Returns:
        ``(smallest distance to the border over the track (negative outside), first physics
        step outside the map or L)``.
    """
    n = out.shape[0]
    h = plan.shape[0]
    k = fl.k
    step = fl.step
    map_w = fl.map_w
    map_h = fl.map_h
    plan_end = min(h * k, n)
    straight_end = min((h + n_straight) * k, n)
    x, y, th = fly_decisions(out, x, y, th, plan, k, plan_end, step, fl.dtheta)
    c = math.cos(th)
    s = math.sin(th)
    for t in range(plan_end, straight_end):
        x = x + step * c
        y = y + step * s
        out[t, 0] = x
        out[t, 1] = y
    tmpl = fl.circles[0 if turn == 0 else 1]
    for t in range(straight_end, n):
        j = t - straight_end
        out[t, 0] = x + c * tmpl[j, 0] - s * tmpl[j, 1]
        out[t, 1] = y + s * tmpl[j, 0] + c * tmpl[j, 1]
    margin = math.inf
    crash = n
    for t in range(n):
        px = out[t, 0]
        py = out[t, 1]
        m = min(px, map_w - px, py, map_h - py)
        if m < margin:
            margin = m
        if crash == n and not inside(px, py, map_w, map_h, 0.0):
            crash = t
    return margin, crash


@njit(cache=True, nogil=True)
def _ensure(d: int, a: int, o: int, poses: NDArray[np.float64], stamp: int, fl: Flight,
            trk: Tracks) -> None:
    """Compute the track of drone ``d``, first action ``a``, option ``o`` unless cached."""
    c = o // fl.n_esc
    e = o % fl.n_esc
    if trk.stamp[d, a, c, e] != stamp:
        turn = 0 if e % 2 == 0 else 2
        m, cr = _fly(trk.xy[d, a, c, e], poses[d, 0], poses[d, 1], poses[d, 2], fl.plans[a, c],
                     e // 2, turn, fl)
        trk.stamp[d, a, c, e] = stamp
        trk.margin[d, a, c, e] = m
        trk.crash[d, a, c, e] = cr


@njit(cache=True, nogil=True)
def _pair_ok(u: int, ou: int, v: int, ov: int, acts: NDArray[np.int64], tier: int, sep: float,
             stamp: int, tracks: NDArray[np.float64], pair_of: NDArray[np.int64], pairs: Memo,
             n_esc: int) -> bool:
    """Whether drones ``u < v`` with options ``ou``, ``ov`` keep ``sep`` apart (cached)."""
    n_o = tracks.shape[2] * n_esc
    au = acts[u]
    av = acts[v]
    pi = pair_of[u, v]
    i = au * n_o + ou
    j = av * n_o + ov
    if pairs.stamp[tier, pi, i, j] != stamp:
        n_t = tracks.shape[4]
        ta = tracks[u, au, ou // n_esc, ou % n_esc]
        tb = tracks[v, av, ov // n_esc, ov % n_esc]
        # Conflicts last several steps: a coarse pass (every 4th step) finds most of them at a
        # quarter the cost.
        ok = (first_close(ta, tb, sep, n_t, 3, 4) == n_t
              and first_close(ta, tb, sep, n_t) == n_t)
        pairs.stamp[tier, pi, i, j] = stamp
        pairs.val[tier, pi, i, j] = 1 if ok else 0
    return pairs.val[tier, pi, i, j] == 1


@njit(cache=True, nogil=True)
def _pair_feasible(u: int, v: int, acts: NDArray[np.int64], tier: int, border_m: float,
                   sep: float, poses: NDArray[np.float64], stamp: int, fl: Flight, trk: Tracks,
                   pair_of: NDArray[np.int64], pairs: Memo, feasible: Memo) -> bool:
    """Whether drones ``u < v`` alone have plans that fit (cached per first actions): a
    necessary condition that rules most unsafe joint actions out without a fleet search."""
    n_esc = fl.n_esc
    margin = trk.margin
    au = acts[u]
    av = acts[v]
    pi = pair_of[u, v]
    if feasible.stamp[tier, pi, au, av] == stamp:
        return feasible.val[tier, pi, au, av] == 1
    n_o = fl.plans.shape[1] * n_esc
    found = False
    for ou in range(n_o):
        _ensure(u, au, ou, poses, stamp, fl, trk)
        if margin[u, au, ou // n_esc, ou % n_esc] < border_m:
            continue
        for ov in range(n_o):
            _ensure(v, av, ov, poses, stamp, fl, trk)
            if margin[v, av, ov // n_esc, ov % n_esc] < border_m:
                continue
            if _pair_ok(u, ou, v, ov, acts, tier, sep, stamp, trk.xy, pair_of, pairs, n_esc):
                found = True
                break
        if found:
            break
    feasible.stamp[tier, pi, au, av] = stamp
    feasible.val[tier, pi, au, av] = 1 if found else 0
    return found


@njit(cache=True, nogil=True)
def _joint_safe(acts: NDArray[np.int64], drone_order: NDArray[np.int64], tier: int,
                border_m: float, sep: float, poses: NDArray[np.float64], stamp: int, fl: Flight,
                trk: Tracks, pair_of: NDArray[np.int64], pairs: Memo, feasible: Memo) -> bool:
    """Whether some plan per drone (first action ``acts[d]``) keeps the margins jointly.

    A depth-first search over the drones in ``drone_order`` with conflict-directed
    backjumping: each level keeps the set of earlier levels its options conflicted with, and a
    dead end returns to the deepest of them (passing the rest of the set on), so drones that
    play no part in a conflict are not re-enumerated.
    """
    n_esc = fl.n_esc
    margin = trk.margin
    n_dr = acts.shape[0]
    n_o = fl.plans.shape[1] * n_esc
    # A drone with no option inside the border margin rules the joint action out at once.
    for d in range(n_dr):
        a = acts[d]
        found = False
        for o in range(n_o):
            _ensure(d, a, o, poses, stamp, fl, trk)
            if margin[d, a, o // n_esc, o % n_esc] >= border_m:
                found = True
                break
        if not found:
            return False
    for u in range(n_dr):
        for v in range(u + 1, n_dr):
            if not _pair_feasible(u, v, acts, tier, border_m, sep, poses, stamp, fl, trk,
                                  pair_of, pairs, feasible):
                return False
    if n_dr == 2:
        return True
    assign = np.full(n_dr, -1, np.int64)
    conf = np.zeros(n_dr, np.int64)  # bit l: conflicted with level l
    level = 0
    while True:
        assign[level] += 1
        if assign[level] >= n_o:
            if conf[level] == 0:
                return False
            back = 0
            for lv in range(level - 1, -1, -1):
                if (conf[level] >> lv) & 1:
                    back = lv
                    break
            conf[back] |= conf[level] & ~(np.int64(1) << back)
            for lv in range(back + 1, level + 1):
                assign[lv] = -1
                conf[lv] = 0
            level = back
            continue
        d = drone_order[level]
        a = acts[d]
        o = assign[level]
        _ensure(d, a, o, poses, stamp, fl, trk)
        if margin[d, a, o // n_esc, o % n_esc] < border_m:
            continue
        good = True
        for lp in range(level):
            p = drone_order[lp]
            op = assign[lp]
            ok = (_pair_ok(p, op, d, o, acts, tier, sep, stamp, trk.xy, pair_of, pairs, n_esc)
                  if p < d else
                  _pair_ok(d, o, p, op, acts, tier, sep, stamp, trk.xy, pair_of, pairs, n_esc))
            if not ok:
                conf[level] |= np.int64(1) << lp
                good = False
                break
        if not good:
            continue
        if level == n_dr - 1:
            return True
        level += 1
        assign[level] = -1
        conf[level] = 0


@njit(cache=True, nogil=True)
def _joint_latest(acts: NDArray[np.int64], bound: int, min_sep: float,
                  poses: NDArray[np.float64], stamp: int, fl: Flight, trk: Tracks,
                  pair_of: NDArray[np.int64], first: Memo) -> int:
    """The latest first crash (physics step) over all plans with first actions ``acts``, if
    later than ``bound``; else ``bound``. Branch and bound over drones."""
    n_esc = fl.n_esc
    tracks, crash = trk.xy, trk.crash
    n_dr = acts.shape[0]
    n_o = fl.plans.shape[1] * n_esc
    n_t = tracks.shape[4]
    order = np.empty((n_dr, n_o), np.int64)
    for d in range(n_dr):
        a = acts[d]
        score = np.empty(n_o, np.int64)
        for o in range(n_o):
            _ensure(d, a, o, poses, stamp, fl, trk)
            score[o] = -crash[d, a, o // n_esc, o % n_esc]
        order[d] = np.argsort(score, kind="mergesort")
    best = bound
    assign = np.full(n_dr, -1, np.int64)
    partial = np.full(n_dr + 1, n_t, np.int64)
    level = 0
    while level >= 0:
        d = level
        assign[d] += 1
        if assign[d] >= n_o:
            assign[d] = -1
            level -= 1
            continue
        a = acts[d]
        o = order[d, assign[d]]
        v = min(partial[d], crash[d, a, o // n_esc, o % n_esc])
        if v <= best:
            # Options are sorted by their own crash step: the rest cannot do better either.
            assign[d] = n_o
            continue
        for p in range(d):
            ap = acts[p]
            op = order[p, assign[p]]
            pi = pair_of[p, d]
            i = ap * n_o + op
            j = a * n_o + o
            if first.stamp[pi, i, j] != stamp:
                first.val[pi, i, j] = first_close(tracks[p, ap, op // n_esc, op % n_esc],
                                                  tracks[d, a, o // n_esc, o % n_esc], min_sep,
                                                  n_t)
                first.stamp[pi, i, j] = stamp
            v = min(v, first.val[pi, i, j])
            if v <= best:
                break
        if v <= best:
            continue
        partial[d + 1] = v
        if d == n_dr - 1:
            best = v
            if best >= n_t:
                return best
            continue
        level = d + 1
        assign[level] = -1
    return best


@njit(cache=True, nogil=True)
def shield_batch(poses: NDArray[np.float64], proposed: NDArray[np.int64], tbl: ShieldTables,
                 scr: ShieldScratch, border_margin: float, sep_margin: float,
                 stamp: int) -> tuple[NDArray[np.int64], NDArray[np.int64], int]:
    """Shield every env of a batch (see the module docstring).

    Args:
        poses: ``(E, N, 3)`` poses ``(x_m, y_m, θ_rad)``.
        proposed: ``(E, N)`` proposed actions in {0, 1, 2}.
        tbl: The shield's tables.
        scr: Its caches.
        border_margin, sep_margin: Margins of the first check, metres.
        stamp: The last stamp used (cache entries of older stamps are stale).

    Returns:
        ``(actions (E, N), status (E,) STATUS_*, last stamp used)``.
    """
    digits, pair_of, min_sep, fl = tbl.digits, tbl.pair_of, tbl.min_sep, tbl.flight
    trk, pairs, first, feasible = scr.tracks, scr.pairs, scr.first, scr.feasible
    n_env, n_dr = proposed.shape
    n_j = digits.shape[0]
    out = np.empty((n_env, n_dr), np.int64)
    status = np.empty(n_env, np.int64)
    keys = np.empty(n_j, np.int64)
    for env in range(n_env):
        stamp += 1
        pe = poses[env]
        for j in range(n_j):
            n_ch = 0
            dist = 0
            mask = 0
            for d in range(n_dr):
                diff = abs(digits[j, d] - proposed[env, d])
                if diff != 0:
                    n_ch += 1
                    dist += diff
                    mask += 1 << d
            keys[j] = ((n_ch * (2 * n_dr + 1) + dist) * (1 << n_dr) + mask) * n_j + j
        pref = np.argsort(keys)
        # Drones nearest to another first: conflicts then show at shallow levels.
        near = np.full(n_dr, np.inf)
        for d1 in range(n_dr):
            for d2 in range(n_dr):
                if d1 != d2:
                    dist2 = (pe[d1, 0] - pe[d2, 0]) ** 2 + (pe[d1, 1] - pe[d2, 1]) ** 2
                    near[d1] = min(near[d1], dist2)
        drone_order = np.argsort(near, kind="mergesort")
        chosen = -1
        st = STATUS_UNSAFE
        for tier in range(2):
            bm = border_margin if tier == 0 else 0.0
            sep = min_sep + (sep_margin if tier == 0 else 0.0)
            for idx in range(n_j):
                j = pref[idx]
                if _joint_safe(digits[j], drone_order, tier, bm, sep, pe, stamp, fl, trk, pair_of,
                               pairs, feasible):
                    chosen = j
                    st = tier
                    break
            if chosen >= 0:
                break
        if chosen < 0:
            best = -1
            for idx in range(n_j):
                j = pref[idx]
                v = _joint_latest(digits[j], best, min_sep, pe, stamp, fl, trk, pair_of, first)
                if v > best:
                    best = v
                    chosen = j
        out[env] = digits[chosen]
        status[env] = st
    return out, status, stamp


class SafetyShield:
    """Keep a fleet policy's joint actions provably crash-free (module docstring).

    Args:
        fleet: Fleet parameters (N, speed, yaw rate, dt, action repeat, separation).
        map_size_m: Map edge (square) or ``(map_w, map_h)``, metres.
        horizon_decisions: Decisions of the plan before the escape, the proposed one included
            (1..4); each extra decision multiplies the options per drone by 3.
        escape_straight_m: Longest straight flight of an escape, metres (by default
            :data:`ESCAPE_STRAIGHT_M`, the greedy planner's default).
        border_margin_m: The first check keeps tracks this far inside the map, metres.
        separation_margin_m: ...and pairs this far beyond ``fleet.min_separation_m``, metres.

    Raises:
        ValueError: On a non-positive map size, N above ``MAX_DRONES``, a horizon outside 1..4,
            or negative margins or escape length.

    Attributes:
        last_status: ``(n_envs,)`` ``STATUS_*`` of the last :meth:`filter` call per env.
        status_counts: ``(3,)`` decisions per status over all calls.
        n_overridden, n_decisions: Overridden and all env decisions over all calls.
        n_calls, call_s_total: :meth:`filter` calls and their total wall time, seconds.
    """

    def __init__(self, fleet: Fleet, map_size_m: float | tuple[float, float],
                 horizon_decisions: int = 2, *, escape_straight_m: float = ESCAPE_STRAIGHT_M,
                 border_margin_m: float = 1.0, separation_margin_m: float = 1.0) -> None:
        self.map_w, self.map_h = map_extent(map_size_m)
        self.n = int(fleet.n_drones)
        if self.n > MAX_DRONES:
            raise ValueError(f"fleet.n_drones={fleet.n_drones}: the shield handles 1.."
                             f"{MAX_DRONES} drones")
        if not 1 <= int(horizon_decisions) <= MAX_HORIZON:
            raise ValueError(f"horizon_decisions={horizon_decisions}: must be in 1..{MAX_HORIZON}")
        for name, value in (("escape_straight_m", escape_straight_m),
                            ("border_margin_m", border_margin_m),
                            ("separation_margin_m", separation_margin_m)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value}: must be a finite number >= 0")
        self.h = int(horizon_decisions)
        self.k = int(fleet.action_repeat)
        step = float(fleet.speed_mps) * float(fleet.dt_s)
        dtheta = math.radians(fleet.yaw_rate_dps) * float(fleet.dt_s)
        self.border_margin = float(border_margin_m)
        self.sep_margin = float(separation_margin_m)
        self.n_straight = escape_decisions(escape_straight_m, step, self.k)
        n_esc = 2 * (self.n_straight + 1)
        # Every track runs until one full circle after the latest possible circle start.
        self.track_len = (self.h + self.n_straight) * self.k + circle_steps(dtheta)
        n_j = 3**self.n
        digits = np.array([[(j // 3 ** (self.n - 1 - d)) % 3 for d in range(self.n)]
                           for j in range(n_j)], np.int64)
        # Continuations, straight first (digit order 1, 0, 2), so the search tries it first.
        n_c = 3 ** (self.h - 1)
        rank = (1, 0, 2)
        seqs = np.array([[rank[(c // 3 ** (self.h - 2 - i)) % 3] for i in range(self.h - 1)]
                         for c in range(n_c)], np.int64).reshape(n_c, self.h - 1)
        plans = np.empty((3, n_c, self.h), np.int64)
        for a in range(3):
            plans[a, :, 0] = a
            plans[a, :, 1:] = seqs
        n_pairs = max(1, self.n * (self.n - 1) // 2)
        pair_of = np.zeros((self.n, self.n), np.int64)
        p = 0
        for d1 in range(self.n):
            for d2 in range(d1 + 1, self.n):
                pair_of[d1, d2] = p
                p += 1
        circles = np.stack([circle_template(self.track_len, turn, step, dtheta)
                            for turn in (0, 2)])
        flight = Flight(plans=plans, circles=circles, n_esc=n_esc, k=self.k, step=step,
                        dtheta=dtheta, map_w=self.map_w, map_h=self.map_h)
        self.tables = ShieldTables(digits=digits, pair_of=pair_of,
                                   min_sep=float(fleet.min_separation_m), flight=flight)
        n_opt = 3 * n_c * n_esc
        shape = (self.n, 3, n_c, n_esc)
        self._scratch = ShieldScratch(
            tracks=Tracks(xy=np.zeros(shape + (self.track_len, 2), np.float64),
                          stamp=np.zeros(shape, np.int64), margin=np.zeros(shape, np.float64),
                          crash=np.zeros(shape, np.int64)),
            pairs=Memo(np.zeros((2, n_pairs, n_opt, n_opt), np.int64),
                       np.zeros((2, n_pairs, n_opt, n_opt), np.int8)),
            first=Memo(np.zeros((n_pairs, n_opt, n_opt), np.int64),
                       np.zeros((n_pairs, n_opt, n_opt), np.int32)),
            feasible=Memo(np.zeros((2, n_pairs, 3, 3), np.int64),
                          np.zeros((2, n_pairs, 3, 3), np.int8)))
        self._stamp = 0
        self.last_status = np.zeros(0, np.int64)
        self.status_counts = np.zeros(3, np.int64)
        self.n_overridden = 0
        self.n_decisions = 0
        self.n_calls = 0
        self.call_s_total = 0.0

    @property
    def mean_call_s(self) -> float:
        """Mean wall time of a :meth:`filter` call, seconds (NaN before the first)."""
        return self.call_s_total / self.n_calls if self.n_calls else math.nan

    def filter(self, vector_obs: NDArray[np.floating],
               actions: NDArray[np.integer]) -> tuple[NDArray[np.integer], NDArray[np.bool_]]:
        """Shield one decision of ``n_envs`` envs.

        Args:
            vector_obs: ``(n_envs, 4N)`` or ``(4N,)`` ``observation["vector"]`` (positions are
                clipped to [0, 1] by the env; a drone outside the map has crashed anyway).
            actions: ``(n_envs, N)`` or ``(N,)`` proposed actions in {0, 1, 2}.

        Returns:
            ``(safe actions, same shape and integer dtype as actions; overridden (n_envs,)
            bool)`` (``n_envs = 1`` for unbatched input). Per env the proposal is kept when it
            is safe; :attr:`last_status` says how each env's action was found.

        Raises:
            ValueError: On shapes that do not match the fleet, or actions outside {0, 1, 2}.
        """
        t0 = time.perf_counter()
        vec = np.asarray(vector_obs)
        act = np.asarray(actions)
        if vec.ndim not in (1, 2) or vec.shape[-1] != 4 * self.n:
            raise ValueError(f"vector_obs: expected (n_envs, {4 * self.n}) or ({4 * self.n},), "
                             f"got shape {vec.shape}")
        n_env = 1 if vec.ndim == 1 else vec.shape[0]
        want = (n_env, self.n) if vec.ndim == 2 else (self.n,)
        if act.shape != want:
            raise ValueError(f"actions: expected shape {want}, got {act.shape}")
        prop = act.reshape(n_env, self.n).astype(np.int64)
        if not np.isin(prop, (0, 1, 2)).all():
            raise ValueError("actions: values must be in {0, 1, 2}")
        poses = np.ascontiguousarray(poses_from_vector(vec.reshape(n_env, -1), self.n,
                                                       self.map_w, self.map_h))
        safe, status, self._stamp = shield_batch(
            poses, np.ascontiguousarray(prop), self.tables, self._scratch, self.border_margin,
            self.sep_margin, self._stamp)
        overridden = (safe != prop).any(axis=1)
        self.last_status = status
        self.status_counts += np.bincount(status, minlength=3)
        self.n_overridden += int(overridden.sum())
        self.n_decisions += n_env
        dtype = act.dtype if np.issubdtype(act.dtype, np.integer) else np.dtype(np.int64)
        out = safe.astype(dtype).reshape(act.shape)
        self.n_calls += 1
        self.call_s_total += time.perf_counter() - t0
        return out, overridden

    def warmup(self) -> None:
        """Compile (or load from Numba's cache) the kernels, with a safe and an unsafe state,
        so that no recorded call time includes compilation; resets the counters."""
        n = self.n
        xs = 0.5 * self.map_w + (np.arange(n) - 0.5 * (n - 1)) * min(
            100.0, 0.8 * self.map_w / max(n, 1))
        vec = np.zeros((2, n, 4), np.float32)
        vec[:, :, 0] = xs / self.map_w
        vec[0, :, 1] = 0.5
        vec[1, :, 1] = 1.0  # on the north border heading north: no safe action
        vec[:, :, 2] = 1.0
        self.filter(vec.reshape(2, 4 * n), np.ones((2, n), np.int64))
        self.last_status = np.zeros(0, np.int64)
        self.status_counts[:] = 0
        self.n_overridden = self.n_decisions = self.n_calls = 0
        self.call_s_total = 0.0
