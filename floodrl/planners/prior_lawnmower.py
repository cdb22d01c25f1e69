"""The Lawnmower fitted to the prior map, per tile: what priors are worth to a planner without
learning.

The controller is :class:`~floodrl.planners.lawnmower.LawnmowerPlanner` itself — its own plan
(strips, lanes one footprint apart, first lanes, U-turns at the minimum radius) and its lane
tracking — with three of its choices opened up on top of that plan:

* *lane orientation*: along the entry heading (the Lawnmower's) or across it, turning left or
  right (``turn`` = 0, 1, 3 quarter turns counter-clockwise of the sweep axis);
* *offset*: every lane shifted sideways by ``offset`` metres (``baselines.prior_lawnmower.offsets``
  values spread over one footprint, centred on 0);
* *strip assignment*: which drone (ranked by lateral position) takes which strip (every
  permutation).

At the first decision of an episode every candidate is flown from the actual spawn (read from the
observation's pose vector) in the simulator on a blank tile — the Lawnmower ignores the tile, so a
candidate's path depends on the spawn only and is cached per spawn — and the candidate that keeps
the safety margins, covers at most ``max_coverage_loss`` of the tile less than the plain
Lawnmower from that spawn, and sweeps the most *expected damage* ``Σ prior`` over the cells it
covers is flown, replaying its actions. The plain Lawnmower is one of the candidates (turn 0,
offset 0, identity assignment), so on the prior's expectation the fitted one never does worse.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from floodrl.config import Fleet, PriorLawnmower, Sensor
from floodrl.planners.base import PriorHook, ReplayPlanner
from floodrl.planners.flights import covered_sums, fly_controllers
from floodrl.planners.lawnmower import LANE_MARGIN_M, DronePlan, LawnmowerPlan, LawnmowerPlanner
from floodrl.sim.threads import core_blocks, map_threaded


class TunedLawnmower(LawnmowerPlanner):
    """The Lawnmower with its sweep axis turned, its lanes offset and its strips reassigned.

    Args:
        fleet, sensor, map_size_m: As :class:`LawnmowerPlanner`.
        turn: Quarter turns (counter-clockwise) of the sweep axis from the entry heading.
        offset_m: Sideways shift of every lane, metres.
        strips: ``strips[rank]`` is the strip flown by the drone of lateral rank ``rank``.
    """

    def __init__(self, fleet: Fleet, sensor: Sensor, map_size_m: float | tuple[float, float],
                 turn: int = 0, offset_m: float = 0.0,
                 strips: Sequence[int] | None = None) -> None:
        super().__init__(fleet, sensor, map_size_m)
        self.turn = int(turn) % 4
        self.offset_m = float(offset_m)
        self.strips = list(range(self.n)) if strips is None else [int(s) for s in strips]
        if sorted(self.strips) != list(range(self.n)):
            raise ValueError(f"strips={self.strips}: must be a permutation of 0..{self.n - 1}")

    def _make_plan(self, x: NDArray[np.float64], y: NDArray[np.float64],
                   th: NDArray[np.float64]) -> LawnmowerPlan:
        # The Lawnmower's own plan, made for headings turned by ``turn`` quarter turns (so its
        # sweep axis turns with them), then lanes shifted and strips handed to other drones.
        plan = super()._make_plan(x, y, th + self.turn * 0.5 * math.pi)
        if self.offset_m == 0.0 and self.strips == list(range(self.n)):
            return plan
        _, _, _, _, _, len_l = self._frame(plan.axis)
        lateral = np.array([self._to_frame(plan.axis, float(x[d]), float(y[d]))[1]
                            for d in range(self.n)])
        order = [int(d) for d in np.argsort(lateral, kind="stable")]
        base = [plan.drones[d] for d in order]
        lo, hi = LANE_MARGIN_M, len_l - LANE_MARGIN_M
        for rank, d in enumerate(order):
            src = base[self.strips[rank]]
            lanes = [min(max(lane + self.offset_m, lo), hi) for lane in src.lanes]
            plan.drones[d] = DronePlan(lanes=lanes, lane=src.lane, step=src.step,
                                       target=lanes[src.lane], direction=base[rank].direction)
        return plan


@dataclass(frozen=True)
class Candidate:
    """One lane layout: sweep-axis quarter turns, lane offset (m), strip of each lateral rank."""

    turn: int
    offset_m: float
    strips: tuple[int, ...]


def candidates(n_drones: int, footprint_m: float, n_offsets: int) -> list[Candidate]:
    """Every layout tried; the first is the plain Lawnmower."""
    if n_offsets == 1:
        offsets = [0.0]
    else:
        offsets = sorted(np.linspace(-0.5, 0.5, n_offsets) * footprint_m, key=abs)
    perms = list(itertools.permutations(range(n_drones)))
    if len(perms) > 24:
        # Beyond 4 drones every permutation is too many: keep the identity and the reversal.
        perms = [tuple(range(n_drones)), tuple(reversed(range(n_drones)))]
    return [Candidate(turn, float(off), tuple(p))
            for turn in (0, 1, 3) for off in offsets for p in perms]


@dataclass
class Flights:
    """Every candidate flown from one spawn: actions, covered cells and safety."""

    actions: NDArray[np.int64]  # (C, N, n_dec)
    covered: NDArray[np.bool_]  # (C, H, W)
    safe: NDArray[np.bool_]  # (C,)
    coverage: NDArray[np.float64]  # (C,)


def fly_candidates(cands: Sequence[Candidate], poses: NDArray[np.float64], fleet: Fleet,
                   sensor: Sensor, shape: tuple[int, int], res: float,
                   config: PriorLawnmower) -> Flights:
    """Fly every candidate from ``poses`` in the simulator on a blank tile.

    The candidates fly in one simulator per core, side by side on threads (the simulator's and
    the shield's kernels release the GIL); each flight is independent of the others, so the
    result is the same as flying them all in one simulator.
    """
    chunks = [list(cands[a:b]) for a, b in core_blocks(len(cands))]
    parts = map_threaded(lambda chunk: _fly_chunk(chunk, poses, fleet, sensor, shape, res,
                                                  config), chunks)
    if len(parts) == 1:
        return parts[0]
    return Flights(actions=np.concatenate([f.actions for f in parts]),
                   covered=np.concatenate([f.covered for f in parts]),
                   safe=np.concatenate([f.safe for f in parts]),
                   coverage=np.concatenate([f.coverage for f in parts]))


def _fly_chunk(cands: Sequence[Candidate], poses: NDArray[np.float64], fleet: Fleet,
               sensor: Sensor, shape: tuple[int, int], res: float,
               config: PriorLawnmower) -> Flights:
    """:func:`fly_candidates` of ``cands`` in one simulator."""
    h, w = shape
    map_w, map_h = w * res, h * res
    planners = [TunedLawnmower(fleet, sensor, (map_w, map_h), c.turn, c.offset_m, c.strips)
                for c in cands]
    n_c = len(cands)
    actions, sim, crashed = fly_controllers(planners, poses, fleet, sensor, shape, res)
    safe = ~crashed
    for c in range(n_c):
        traj = sim.trajectory(c)
        border = min(traj[:, :, 0].min(), map_w - traj[:, :, 0].max(), traj[:, :, 1].min(),
                     map_h - traj[:, :, 1].max())
        safe[c] &= border >= config.border_margin_m
        if int(fleet.n_drones) > 1:
            safe[c] &= sim.sep_stats[c, 2] >= sim.physics.min_sep + config.separation_margin_m
    covered = sim.cov > 0
    return Flights(actions=actions, covered=covered, safe=safe,
                   coverage=covered.reshape(n_c, -1).mean(axis=1))


class PriorLawnmowerPlanner(ReplayPlanner):
    """SB3-policy-like Lawnmower whose lanes are fitted per tile to a prior map.

    A layout is chosen for env ``i`` at the first decision of each episode (``episode_start[i]``
    true, or none yet) and its actions replayed; :attr:`chosen` holds each env's
    :class:`Candidate`.

    Args:
        fleet, sensor: The physics.
        map_size_m: Map edge (square) or ``(map_w, map_h)``, metres.
        config: Candidate grid and safety margins (``baselines.prior_lawnmower``; defaults
            when None).
        prior_for: Hook ``prior_for(env_index) -> (H, W)`` damage probabilities of the tile that
            env plays, called at the first decision of each episode (static layers only).
            Without it the prior is uniform: the layout with the most coverage wins.
        res: Pixel size, metres.
        cache_size: Spawns whose candidate flights are kept (the evaluation flies every seed
            on every tile, so a seed's spawn repeats once per tile).

    Raises:
        ValueError: On a non-positive map size.
    """

    def __init__(self, fleet: Fleet, sensor: Sensor, map_size_m: float | tuple[float, float],
                 config: PriorLawnmower | None = None, prior_for: PriorHook | None = None,
                 res: float = 2.0, cache_size: int = 64) -> None:
        super().__init__(fleet.n_drones, map_size_m)
        config = PriorLawnmower() if config is None else config
        self.fleet, self.sensor, self.config = fleet, sensor, config
        self.res = float(res)
        self.shape = (int(round(self.map_h / self.res)), int(round(self.map_w / self.res)))
        self.prior_for = prior_for
        self.cands = candidates(self.n, float(sensor.footprint_m), config.offsets)
        self.cache_size = int(cache_size)
        self._cache: dict[bytes, Flights] = {}

    def flights(self, poses: NDArray[np.float64]) -> Flights:
        """The candidates flown from ``poses`` (cached per spawn)."""
        key = np.round(poses, 3).tobytes()
        if key not in self._cache:
            if len(self._cache) >= self.cache_size:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = fly_candidates(self.cands, poses, self.fleet, self.sensor,
                                              self.shape, self.res, self.config)
        return self._cache[key]

    def choose(self, poses: NDArray[np.float64], prior: NDArray[np.floating] | None
               ) -> tuple[int, NDArray[np.int64]]:
        """Index of the best safe candidate for this spawn and prior, and its actions."""
        fl = self.flights(poses)
        if prior is None:
            score = fl.coverage.copy()
        else:
            p = np.asarray(prior, np.float64)
            if p.shape != self.shape:
                raise ValueError(f"prior: expected shape {self.shape}, got {p.shape}")
            score = covered_sums(fl.covered, p)
            # Coverage breaks ties (a prior of zeros leaves the widest sweep).
            score = score + 1e-9 * fl.coverage
        # The plain Lawnmower (candidate 0) sets the coverage floor of this spawn.
        floor = fl.coverage[0] - self.config.max_coverage_loss
        allowed = fl.safe & (fl.coverage >= floor - 1e-12)
        if not allowed.any():
            allowed = fl.safe
        score = np.where(allowed, score, -np.inf)
        best = int(np.argmax(score)) if np.isfinite(score).any() else 0
        return best, fl.actions[best]

    def _choose(self, e: int, poses: NDArray[np.float64]) -> tuple[NDArray[np.int64], Any]:
        prior = self.prior_for(e) if self.prior_for is not None else None
        best, schedule = self.choose(poses, prior)
        return schedule, self.cands[best]
