"""The best open-loop flight plan: what dataset bias alone is worth.

One yaw schedule per drone — the action of every decision of the mission, fixed before the flight
and the same on every tile — found by cross-entropy search to maximise the mean discovery on the
*training* tiles with no crash. It reacts to nothing, so whatever it gains over the Lawnmower is
where the training tiles tend to hold damage.

Frame. A ``gaussian_formation`` test spawn enters through one edge. Plans are written in a
*canonical* frame — the fleet enters through the south edge heading north, drones ranked west to
east — and flown rotated onto the actual entry edge (the square map is rotated by a multiple of
90° about its centre, which the physics does not notice). The search therefore scores a schedule
on the training tiles' damage seen from every edge the test may use (``spawn.formation_edge``).

Search. A categorical distribution over the three actions of every (drone, decision) is sampled,
each schedule is flown (the simulator's own Numba kernels) from ``noise_samples`` formation
spawns drawn with the test spawn's noise, and the elite fraction refits the distribution. A
schedule counts only if it keeps ``border_margin_m`` inside the map and ``min_separation_m +
separation_margin_m`` between drones from every one of those spawns. Its score is the mean, over
those spawns, of the training tiles' mean discovery plus ``coverage_weight`` times the coverage.
Because a trajectory does not depend on the tile, a schedule's discovery on every training tile is
one weighted sum over the cells it covers: ``W = mean over damaged training tiles and entry edges
of target / n_targets``.

Test time. The ``library_size`` best distinct schedules are kept; at the first decision of an
episode the planner flies each from the actual spawn (read from the observation's pose vector) in
the same physics and keeps the first that is safe with the margins, else the one with the widest
margin. From then on it replays it, open loop.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from floodrl.config import FixedPattern, Fleet, PriorLawnmower, Reward, Sensor, Spawn, replace
from floodrl.planners.base import Planner, ReplayPlanner
from floodrl.planners.flights import covered_sums, fly_controllers
from floodrl.planners.prior_lawnmower import TunedLawnmower, candidates, fly_candidates
from floodrl.sim import kernels
from floodrl.sim.motion import Physics
from floodrl.sim.spawn import EDGES, gaussian_formation
from floodrl.sim.threads import core_blocks, map_threaded
from floodrl.tile import Tile

# Quarter turns (counter-clockwise) that bring each entry edge onto the canonical south edge.
EDGE_TURNS = {"south": 0, "west": 1, "north": 2, "east": 3}


@njit(cache=True)
def _rollout(poses0: NDArray[np.float64], schedule: NDArray[np.int64], h_px: int, w_px: int,
             res: float, physics: Physics, weights: NDArray[np.float64],
             cov3: NDArray[np.uint8], tgt3: NDArray[np.uint8],
             traj: NDArray[np.float32]) -> tuple[float, float, float, float, int]:
    """Fly one schedule from ``poses0`` with the env's kernel; score the covered cells.

    Returns ``(weighted sum of covered cells, covered fraction, min distance to the border,
    min pair separation, crash code)``; ``traj`` ``(1, n_phys + 1, N, 3)`` gets the poses.
    """
    n_dr = poses0.shape[0]
    poses = np.empty((1, n_dr, 3), np.float64)
    poses[0] = poses0
    cov3[:] = 0
    env_tile = np.zeros(1, np.int64)
    t_phys = np.zeros(1, np.int64)
    sep_stats = np.zeros((1, 3), np.float64)
    sep_stats[0, 2] = np.inf
    gains = np.zeros((1, 4), np.int64)
    crash = np.zeros(1, np.int64)
    actions = np.ones((1, n_dr), np.int64)
    fleet = kernels.FleetArrays(poses, cov3, env_tile, tgt3, t_phys, traj, sep_stats, gains,
                                crash, np.zeros(1, np.int64))
    g0 = np.zeros(4, np.int64)
    for d in range(n_dr):
        kernels.stamp_footprint(cov3[0], tgt3[0], poses0[d, 0], poses0[d, 1], poses0[d, 2],
                                physics.half_m, res, g0)
        traj[0, 0, d, 0] = poses0[d, 0]
        traj[0, 0, d, 1] = poses0[d, 1]
        traj[0, 0, d, 2] = poses0[d, 2]
    min_pair = np.inf
    for i in range(n_dr):
        for j in range(i + 1, n_dr):
            dist = math.hypot(poses0[i, 0] - poses0[j, 0], poses0[i, 1] - poses0[j, 1])
            min_pair = min(min_pair, dist)
    n_dec = schedule.shape[1]
    code = 0
    for t in range(n_dec):
        for d in range(n_dr):
            actions[0, d] = schedule[d, t]
        kernels.step_batch(fleet, actions, physics, res)
        if crash[0] != 0:
            code = crash[0]
            break
        if t_phys[0] >= physics.n_phys:
            break
    min_pair = min(min_pair, sep_stats[0, 2])
    map_w = w_px * res
    map_h = h_px * res
    border = np.inf
    for t in range(t_phys[0] + 1):
        for d in range(n_dr):
            x = traj[0, t, d, 0]
            y = traj[0, t, d, 1]
            border = min(border, x, map_w - x, y, map_h - y)
    score = 0.0
    covered = 0
    for r in range(h_px):
        for c in range(w_px):
            if cov3[0, r, c] != 0:
                score += weights[r, c]
                covered += 1
    return score, covered / (h_px * w_px), border, min_pair, code


@njit(cache=True, nogil=True)
def rollout_many(poses0: NDArray[np.float64], schedules: NDArray[np.int64], h_px: int,
                 w_px: int, res: float, physics: Physics, weights: NDArray[np.float64],
                 out: NDArray[np.float64]) -> None:
    """Fly every schedule ``schedules[s]`` ``(N, n_dec)`` from every start ``poses0[p]``.

    Args:
        poses0: ``(P, N, 3)`` start poses.
        schedules: ``(S, N, n_dec)`` actions.
        h_px, w_px, res: The map grid (pixels, metres per pixel).
        physics: The fleet physics.
        weights: ``(H, W)`` value of covering each cell.
        out: ``(S, P, 5)`` written: weighted sum, coverage, border margin (m), min separation
            (m), crash code.
    """
    cov3 = np.zeros((1, h_px, w_px), np.uint8)
    # No targets: the kernel's gains are not used, the weights score the coverage instead.
    tgt3 = np.zeros((1, h_px, w_px), np.uint8)
    n_dr = poses0.shape[1]
    traj = np.zeros((1, physics.n_phys + 1, n_dr, 3), np.float32)
    for s in range(schedules.shape[0]):
        for p in range(poses0.shape[0]):
            score, cover, border, sep, code = _rollout(poses0[p], schedules[s], h_px, w_px, res,
                                                       physics, weights, cov3, tgt3, traj)
            out[s, p, 0] = score
            out[s, p, 1] = cover
            out[s, p, 2] = border
            out[s, p, 3] = sep
            out[s, p, 4] = code


def fly(poses0: NDArray[np.float64], schedules: NDArray[np.int64], physics: Physics,
        shape: tuple[int, int], res: float, weights: NDArray[np.float64] | None = None
        ) -> NDArray[np.float64]:
    """Python front of :func:`rollout_many`: ``(S, P, 5)`` results (see there)."""
    h_px, w_px = shape
    w = np.zeros(shape, np.float64) if weights is None else np.ascontiguousarray(weights,
                                                                                 np.float64)
    out = np.zeros((schedules.shape[0], poses0.shape[0], 5), np.float64)
    starts = np.ascontiguousarray(poses0, np.float64)
    scheds = np.ascontiguousarray(schedules, np.int64)
    # The schedules fly in blocks, one thread per core (the kernel releases the GIL); every
    # rollout is independent, so the results are those of one call.
    map_threaded(lambda ab: rollout_many(starts, scheds[ab[0]:ab[1]], h_px, w_px, float(res),
                                         physics, w, out[ab[0]:ab[1]]),
                 core_blocks(len(scheds)))
    return out


def safe(results: NDArray[np.float64], physics: Physics, border_margin_m: float,
         separation_margin_m: float) -> NDArray[np.bool_]:
    """Which rollouts of :func:`fly` kept the margins (and did not crash)."""
    ok = results[..., 4] == 0
    ok &= results[..., 2] >= border_margin_m
    if physics.n_drones > 1:
        ok &= results[..., 3] >= physics.min_sep + separation_margin_m
    return ok


# ---- frames ---------------------------------------------------------------------------------
def rotate_poses(poses: NDArray[np.float64], turns: int, size_m: float) -> NDArray[np.float64]:
    """Rotate ``(..., 3)`` poses counter-clockwise by ``turns`` quarter turns about the centre
    of a ``size_m`` square map."""
    out = np.array(poses, dtype=np.float64, copy=True)
    for _ in range(turns % 4):
        x, y = out[..., 0].copy(), out[..., 1].copy()
        out[..., 0] = size_m - y
        out[..., 1] = x
        out[..., 2] = out[..., 2] + 0.5 * math.pi
    out[..., 2] = (out[..., 2] + math.pi) % (2.0 * math.pi) - math.pi
    return out


def entry_turns(poses: NDArray[np.float64]) -> int:
    """Quarter turns bringing the fleet's mean heading to north (its entry edge to the south)."""
    mean = math.atan2(float(np.sin(poses[:, 2]).sum()), float(np.cos(poses[:, 2]).sum()))
    return int(round((0.5 * math.pi - mean) / (0.5 * math.pi))) % 4


def discovery_weights(tiles: Sequence[Tile], min_grade: int) -> NDArray[np.float64]:
    """``(H, W)`` weights whose sum over covered cells is the mean discovery over the tiles with
    targets (zeros when none has any)."""
    if not tiles:
        raise ValueError("discovery_weights: no tiles")
    w = np.zeros(tiles[0].shape, np.float64)
    n = 0
    for tile in tiles:
        target = tile.damage >= min_grade
        count = int(target.sum())
        if count:
            w += target / count
            n += 1
    return w / max(n, 1)


# ---- the plan and its search ------------------------------------------------------------------
@dataclass
class FixedPatternPlan:
    """A fitted open-loop plan.

    Attributes:
        schedules: ``(L, N, n_dec)`` int8 actions of the library, best first, in the canonical
            frame (south entry, drone rank ``r`` = ``r``-th from the west).
        scores: ``(L,)`` training objective of each (mean over the noisy spawns).
        train_discovery: ``(L,)`` mean training discovery of each.
        train_coverage: ``(L,)`` mean coverage of each.
        size_m: Edge of the square map it was fitted for, metres.
        history: Best score after each iteration.
        report: Search settings and timing.
        layout: The best Lawnmower layout ``(turn, offset_m, strips)`` of the first stage
            (see :class:`~floodrl.planners.prior_lawnmower.TunedLawnmower`), or None; the
            planner's fallback when no library schedule is safe from the actual spawn.
    """

    schedules: NDArray[np.int8]
    scores: NDArray[np.float64]
    train_discovery: NDArray[np.float64]
    train_coverage: NDArray[np.float64]
    size_m: float
    history: list[float] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)
    layout: tuple[int, float, tuple[int, ...]] | None = None


def search_factor(size_px: int, res: float, search_res_m: float) -> int:
    """Pixels per side of a search cell: the divisor of ``size_px`` nearest
    ``search_res_m / res``."""
    want = max(1, int(round(search_res_m / res)))
    divisors = [f for f in range(1, size_px + 1) if size_px % f == 0]
    return min(divisors, key=lambda f: (abs(f - want), f))


def pool_sum(values: NDArray[np.float64], factor: int) -> NDArray[np.float64]:
    """Sum ``(H, W)`` values over ``factor × factor`` blocks (``H``, ``W`` multiples of it)."""
    h, w = values.shape
    if factor == 1:
        return np.asarray(values, np.float64)
    return np.asarray(values, np.float64).reshape(h // factor, factor, w // factor,
                                                  factor).sum(axis=(1, 3))


def formation_spawns(n: int, physics: Physics, size_m: float, spawn: Spawn,
                     rng: np.random.Generator) -> NDArray[np.float64]:
    """``(n, N, 3)`` canonical formation spawns: the ideal one, then ``n − 1`` noisy draws."""
    south = replace(spawn, formation_edge="south")
    ideal = replace(south, sigma_lateral_m=0.0, sigma_longitudinal_m=0.0)
    out = [gaussian_formation(rng, physics.n_drones, size_m, size_m, ideal)]
    out += [gaussian_formation(rng, physics.n_drones, size_m, size_m, south)
            for _ in range(n - 1)]
    return np.stack(out)


def _canonical_weights(weights: NDArray[np.float64], spawn: Spawn) -> NDArray[np.float64]:
    edges = EDGES if spawn.formation_edge == "random" else (spawn.formation_edge,)
    return np.mean([np.rot90(weights, EDGE_TURNS[e]) for e in edges], axis=0)


def _evaluate(schedules: NDArray[np.int64], spawns: NDArray[np.float64], physics: Physics,
              shape: tuple[int, int], res: float, weights: NDArray[np.float64],
              config: FixedPattern) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                             NDArray[np.float64]]:
    """Objective, mean discovery and mean coverage of each schedule over the spawns."""
    results = fly(spawns, schedules, physics, shape, res, weights)
    ok = safe(results, physics, config.border_margin_m, config.separation_margin_m)
    disc = results[..., 0].mean(axis=1)
    cover = results[..., 1].mean(axis=1)
    score = disc + config.coverage_weight * cover
    # Any unsafe spawn disqualifies; the fraction of unsafe spawns grades the disqualified.
    score = np.where(ok.all(axis=1), score, -1.0 - (~ok).mean(axis=1))
    return score, disc, cover


def _best_layout(train_tiles: Sequence[Tile], weights: NDArray[np.float64],
                 spawns: NDArray[np.float64], fleet: Fleet, sensor: Sensor,
                 config: FixedPattern) -> tuple[tuple[int, float, tuple[int, ...]] | None,
                                                NDArray[np.int64], float]:
    """The Lawnmower layout with the best training objective that is safe from every spawn.

    Returns ``(layout, its (P, N, n_dec) schedules from each spawn by drone rank, score)``.
    """
    n = int(fleet.n_drones)
    cands = candidates(n, float(sensor.footprint_m), config.layout_offsets)
    margins = PriorLawnmower(border_margin_m=config.border_margin_m,
                             separation_margin_m=config.separation_margin_m)
    shape, res = train_tiles[0].shape, float(train_tiles[0].resolution_m)
    total = np.zeros(len(cands))
    ok = np.ones(len(cands), bool)
    scheds = []
    for spawn_poses in spawns:
        fl = fly_candidates(cands, spawn_poses, fleet, sensor, shape, res, margins)
        total += covered_sums(fl.covered, weights)
        total += config.coverage_weight * fl.coverage
        ok &= fl.safe
        order = np.argsort(spawn_poses[:, 0], kind="stable")
        scheds.append(fl.actions[:, order, :])
    if not ok.any():
        return None, np.zeros((0, n, 0), np.int64), float("nan")
    score = np.where(ok, total / len(spawns), -np.inf)
    best = int(np.argmax(score))
    c = cands[best]
    return ((c.turn, c.offset_m, c.strips), np.stack([s[best] for s in scheds]),
            float(score[best]))


def fit_fixed_pattern(train_tiles: Sequence[Tile], fleet: Fleet, sensor: Sensor, spawn: Spawn,
                      reward: Reward, config: FixedPattern, seed: int = 0,
                      initial: Sequence[NDArray[Any]] = ()) -> FixedPatternPlan:
    """Cross-entropy search for the open-loop plan with the best training discovery.

    Args:
        train_tiles: The training tiles (square, one shape).
        fleet, sensor: The physics.
        spawn: Spawn parameters; the plan is for ``gaussian_formation`` entries.
        reward: ``target_min_grade`` defines the targets.
        config: Search settings.
        seed: Seed of the spawns and the search.
        initial: Optional ``(N, n_dec)`` canonical schedules added to the first population
            (e.g. the Lawnmower's), so the search starts no worse than them.

    Returns:
        The plan library, best first.

    Raises:
        ValueError: Without tiles, on a non-square map, or when no safe schedule was found.
    """
    if not train_tiles:
        raise ValueError("fixed_pattern: no training tiles")
    shape = train_tiles[0].shape
    if shape[0] != shape[1]:
        raise ValueError(f"fixed_pattern: needs a square map, got {shape} pixels")
    started = time.perf_counter()
    size_m = shape[0] * float(train_tiles[0].resolution_m)
    physics = Physics.of(fleet, sensor)
    n, n_dec = physics.n_drones, physics.n_decisions
    rng = np.random.default_rng(seed)
    fine = _canonical_weights(discovery_weights(train_tiles, reward.target_min_grade), spawn)
    weights = pool_sum(fine, search_factor(shape[0], float(train_tiles[0].resolution_m),
                                           config.search_res_m))
    shape = (int(weights.shape[0]), int(weights.shape[1]))
    res = size_m / shape[0]
    spawns = formation_spawns(config.noise_samples, physics, size_m, spawn, rng)

    # Start near straight flight: the safe default of a formation entering the map.
    probs = np.tile(np.array([0.2, 0.6, 0.2]), (n, n_dec, 1))
    extra = [np.asarray(s, np.int64).reshape(n, n_dec) for s in initial]
    layout = None
    if config.layout_offsets > 0:
        layout, layout_scheds, layout_score = _best_layout(
            train_tiles, fine, spawns, fleet, sensor, config)
        report_layout = {"layout": layout, "layout_score": layout_score}
        if layout is not None:
            # Centre the search on the best layout's schedule from the ideal spawn.
            onehot = np.eye(3)[layout_scheds[0]]
            probs = 0.1 * probs + 0.9 * onehot
            extra += list(layout_scheds)
    else:
        report_layout = {}
    n_elite = max(2, int(round(config.elite_frac * config.population)))
    library: dict[bytes, tuple[float, float, float, NDArray[np.int64]]] = {}
    history: list[float] = []
    elites = np.zeros((0, n, n_dec), np.int64)
    for it in range(config.iterations):
        cum = probs.cumsum(axis=2)
        u = rng.random((config.population, n, n_dec, 1))
        pop = (u > cum[None]).sum(axis=3).astype(np.int64)
        pop = np.minimum(pop, 2)
        parts = [pop, elites]
        if it == 0 and extra:
            parts.append(np.stack(extra))
        pop = np.concatenate(parts)
        score, disc, cover = _evaluate(pop, spawns, physics, shape, res, weights, config)
        order = np.argsort(-score, kind="stable")
        elites = pop[order[:n_elite]]
        for i in order[: config.library_size]:
            if score[i] > -1.0:
                library[pop[i].astype(np.int8).tobytes()] = (float(score[i]), float(disc[i]),
                                                             float(cover[i]), pop[i])
        freq = np.stack([(elites == a).mean(axis=0) for a in range(3)], axis=2)
        probs = (1.0 - config.smoothing) * probs + config.smoothing * freq
        # Keep every action possible so the search cannot freeze on a bad early elite.
        probs = np.clip(probs, 0.02, None)
        probs /= probs.sum(axis=2, keepdims=True)
        history.append(float(score[order[0]]))
    if not library:
        raise ValueError("fixed_pattern: no schedule kept the margins from every noisy spawn; "
                         "lower baselines.fixed_pattern.border_margin_m or raise iterations")
    best = sorted(library.values(), key=lambda item: -item[0])[: config.library_size]
    return FixedPatternPlan(
        schedules=np.stack([b[3] for b in best]).astype(np.int8),
        scores=np.array([b[0] for b in best]),
        train_discovery=np.array([b[1] for b in best]),
        train_coverage=np.array([b[2] for b in best]),
        size_m=size_m, history=history, layout=layout,
        report={**report_layout,
                "iterations": config.iterations, "population": config.population,
                "noise_samples": config.noise_samples,
                "n_train_tiles": len(train_tiles),
                "n_damaged_train_tiles": int(sum(int((t.damage >= reward.target_min_grade)
                                                     .any()) for t in train_tiles)),
                "fit_s": round(time.perf_counter() - started, 2)})


class FixedPatternPlanner(ReplayPlanner):
    """SB3-policy-like controller replaying a :class:`FixedPatternPlan` open loop.

    A schedule is picked for env ``i`` when ``episode_start[i]`` is true (or it has none yet)
    with :meth:`start`; otherwise the next decision of the current one is flown (straight after
    its end). :attr:`chosen` holds each env's source index (see :meth:`start`).

    Args:
        plan: The fitted plan.
        fleet, sensor: The physics (must match the plan's fleet size).
        map_size_m: Edge of the square map, metres (must match the plan's).
        config: Safety margins of the check made at the first decision (default settings when
            None).
        res: Pixel size of the tiles, metres.

    Raises:
        ValueError: On a plan for another fleet or map.
    """

    def __init__(self, plan: FixedPatternPlan, fleet: Fleet, sensor: Sensor, map_size_m: float,
                 config: FixedPattern | None = None, res: float = 2.0) -> None:
        config = FixedPattern() if config is None else config
        self.physics = Physics.of(fleet, sensor)
        if plan.schedules.ndim != 3 or plan.schedules.shape[1] != self.physics.n_drones:
            raise ValueError(f"fixed_pattern plan: schedules of shape {plan.schedules.shape} "
                             f"do not fit a fleet of {self.physics.n_drones}")
        if abs(plan.size_m - float(map_size_m)) > 1e-6:
            raise ValueError(f"fixed_pattern plan: fitted for a {plan.size_m:g} m map, "
                             f"got {map_size_m:g} m")
        super().__init__(fleet.n_drones, float(map_size_m))
        self.plan = plan
        self.fleet, self.sensor = fleet, sensor
        self.tile_res = float(res)
        self.size_m = float(map_size_m)
        self.config = config
        # Only poses matter to the safety check: a coarse scratch grid keeps it fast.
        px = int(round(self.size_m / float(res)))
        factor = search_factor(px, float(res), config.search_res_m)
        self.shape = (px // factor, px // factor)
        self.res = self.size_m / self.shape[0]

    def start(self, poses: NDArray[np.float64]) -> tuple[NDArray[np.int64], int]:
        """The world-frame ``(N, n_dec)`` schedule for an episode starting at ``poses``.

        Returns:
            The schedule and where it came from: the library index of the first entry safe from
            ``poses``; ``L`` (the library size) for the fitted layout flown from ``poses`` when
            no entry is safe; −1 when nothing is and the entry with the widest margin is flown.
        """
        turns = entry_turns(poses)
        canon = rotate_poses(poses, turns, self.size_m)
        rank = np.argsort(np.argsort(canon[:, 0], kind="stable"), kind="stable")
        # Schedules are indexed by rank; drone d flies row rank[d].
        per_drone = self.plan.schedules.astype(np.int64)[:, rank, :]
        results = fly(canon[None], per_drone, self.physics, self.shape, self.res)[:, 0]
        ok = self._safe(results)
        if ok.any():
            index = int(np.flatnonzero(ok)[0])
            return per_drone[index], index
        if self.plan.layout is not None:
            fallback = self._layout_schedule(poses)
            res = fly(poses[None], fallback[None], self.physics, self.shape, self.res)[0]
            if self._safe(res)[0]:
                return fallback, len(per_drone)
        sep = (results[:, 3] - self.physics.min_sep if self.physics.n_drones > 1
               else np.full(len(results), np.inf))
        margin = np.where(results[:, 4] == 0, np.minimum(results[:, 2], sep), -np.inf)
        return per_drone[int(np.argmax(margin))], -1

    def _choose(self, e: int, poses: NDArray[np.float64]) -> tuple[NDArray[np.int64], Any]:
        return self.start(poses)

    def _safe(self, results: NDArray[np.float64]) -> NDArray[np.bool_]:
        return safe(results, self.physics, self.config.border_margin_m,
                    self.config.separation_margin_m)

    def _layout_schedule(self, poses: NDArray[np.float64]) -> NDArray[np.int64]:
        """The fitted Lawnmower layout's actions from ``poses`` (world frame)."""
        assert self.plan.layout is not None
        turn, offset, strips = self.plan.layout
        lawn = TunedLawnmower(self.fleet, self.sensor, self.size_m, turn, offset, strips)
        px = int(round(self.size_m / self.tile_res))
        return schedule_of(lawn, poses, self.fleet, self.sensor, px, self.tile_res)


def schedule_of(controller: Planner[Any], poses: NDArray[np.float64], fleet: Fleet,
                sensor: Sensor, size_px: int, res: float) -> NDArray[np.int64]:
    """The ``(N, n_dec)`` actions a pose-only controller (e.g. the Lawnmower) emits from
    ``poses``, flown on a blank ``size_px`` square tile of ``res`` metres (such a controller is
    open loop given its spawn; :func:`floodrl.planners.flights.fly_controllers`).

    Unflown decisions after an early end (a crash) are straight.
    """
    actions, _, _ = fly_controllers([controller], poses, fleet, sensor, (size_px, size_px), res)
    return actions[0]
