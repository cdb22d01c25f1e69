"""The Lawnmower fitted to the prior map, per tile: what priors are worth to a planner without
learning (the baselines issue).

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from floodrl.config import Fleet, PriorLawnmower, Sensor
from floodrl.planners.fixed_pattern import poses_from_vector
from floodrl.planners.lawnmower import LawnmowerPlanner, _DronePlan, _EnvPlan

PriorHook = Callable[[int], NDArray[np.floating]]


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
                   th: NDArray[np.float64]) -> _EnvPlan:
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
        lo, hi = _LANE_MARGIN_M, len_l - _LANE_MARGIN_M
        for rank, d in enumerate(order):
            src = base[self.strips[rank]]
            lanes = [min(max(lane + self.offset_m, lo), hi) for lane in src.lanes]
            plan.drones[d] = _DronePlan(lanes=lanes, lane=src.lane, step=src.step,
                                        target=lanes[src.lane], direction=base[rank].direction)
        return plan


# Shifted lanes are kept this far inside the map's lateral extent, metres.
_LANE_MARGIN_M = 10.0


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
    """Fly every candidate from ``poses`` in the simulator on a blank tile (all at once)."""
    from floodrl.config import Observation, Reward, Spawn
    from floodrl.sim.env import FleetSimulator
    from floodrl.tile import Tile

    h, w = shape
    zeros = np.zeros(shape, np.uint8)
    blank = Tile("blank", zeros, zeros, zeros, zeros, zeros, resolution_m=res)
    n_c = len(cands)
    sim = FleetSimulator([blank], n_c, fleet, sensor, Observation(), Reward(), Spawn(),
                         "gaussian_formation")
    rng = np.random.default_rng(0)
    for c in range(n_c):
        sim.reset_env(c, rng, 0, poses)
    map_w, map_h = w * res, h * res
    planners = [TunedLawnmower(fleet, sensor, (map_w, map_h), c.turn, c.offset_m, c.strips)
                for c in cands]
    n = int(fleet.n_drones)
    actions = np.ones((n_c, n, sim.n_dec), np.int64)
    done = np.zeros(n_c, bool)
    crashed = np.zeros(n_c, bool)
    step_actions = np.ones((n_c, n), np.int64)
    vector = np.zeros((n_c, 4 * n), np.float32)
    for t in range(sim.n_dec):
        p = sim.poses
        vector.reshape(n_c, n, 4)[:] = np.stack(
            [p[:, :, 0] / map_w, p[:, :, 1] / map_h, np.sin(p[:, :, 2]), np.cos(p[:, :, 2])],
            axis=2)
        for c in range(n_c):
            if done[c]:
                step_actions[c] = 1
                continue
            act, _ = planners[c].predict({"vector": vector[c]},
                                         episode_start=np.array([t == 0]))
            step_actions[c] = act
        actions[:, :, t] = step_actions
        _, term, trunc = sim.step(step_actions)
        crashed |= term & ~done
        done |= term | trunc
        if done.all():
            break
    safe = ~crashed
    for c in range(n_c):
        traj = sim.trajectory(c)
        border = min(traj[:, :, 0].min(), map_w - traj[:, :, 0].max(), traj[:, :, 1].min(),
                     map_h - traj[:, :, 1].max())
        safe[c] &= border >= config.border_margin_m
        if n > 1:
            safe[c] &= sim.sep_stats[c, 2] >= sim.min_sep + config.separation_margin_m
    covered = sim.cov > 0
    return Flights(actions=actions, covered=covered, safe=safe,
                   coverage=covered.reshape(n_c, -1).mean(axis=1))


class PriorLawnmowerPlanner:
    """SB3-policy-like Lawnmower whose lanes are fitted per tile to a prior map.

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
    """

    def __init__(self, fleet: Fleet, sensor: Sensor, map_size_m: float | tuple[float, float],
                 config: PriorLawnmower | None = None, prior_for: PriorHook | None = None,
                 res: float = 2.0, cache_size: int = 64) -> None:
        config = PriorLawnmower() if config is None else config
        if isinstance(map_size_m, tuple):
            self.map_w, self.map_h = float(map_size_m[0]), float(map_size_m[1])
        else:
            self.map_w = self.map_h = float(map_size_m)
        self.fleet, self.sensor, self.config = fleet, sensor, config
        self.res = float(res)
        self.shape = (int(round(self.map_h / self.res)), int(round(self.map_w / self.res)))
        self.n = int(fleet.n_drones)
        self.prior_for = prior_for
        self.cands = candidates(self.n, float(sensor.footprint_m), config.offsets)
        self.cache_size = int(cache_size)
        self._cache: dict[bytes, Flights] = {}
        self._schedule: list[NDArray[np.int64] | None] = []
        self._t: list[int] = []
        self.chosen: list[Candidate | None] = []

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
            score = fl.covered.reshape(len(self.cands), -1) @ p.ravel()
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

    def predict(self, observation: dict[str, NDArray[Any]], state: Any = None,
                episode_start: NDArray[np.bool_] | None = None,
                deterministic: bool = True) -> tuple[NDArray[np.int64], None]:
        """Actions ``(N,)`` for one observation or ``(E, N)`` for a batch (int64); a layout is
        chosen for env ``i`` when ``episode_start[i]`` is true (or it has none yet)."""
        vec = np.asarray(observation["vector"])
        single = vec.ndim == 1
        if vec.shape[-1] != 4 * self.n:
            raise ValueError(f"observation['vector']: expected {4 * self.n} values per env, "
                             f"got shape {vec.shape}")
        vec = vec.reshape(1, -1) if single else vec
        n_env = vec.shape[0]
        if len(self._schedule) != n_env:
            self._schedule = [None] * n_env
            self._t = [0] * n_env
            self.chosen = [None] * n_env
        starts = (np.zeros(n_env, bool) if episode_start is None
                  else np.asarray(episode_start, bool).reshape(n_env))
        actions = np.ones((n_env, self.n), np.int64)
        for e in range(n_env):
            if self._schedule[e] is None or starts[e]:
                poses = poses_from_vector(vec[e], self.n, self.map_w, self.map_h)
                prior = self.prior_for(e) if self.prior_for is not None else None
                best, self._schedule[e] = self.choose(poses, prior)
                self.chosen[e] = self.cands[best]
                self._t[e] = 0
            sched = self._schedule[e]
            assert sched is not None
            t = self._t[e]
            if t < sched.shape[1]:
                actions[e] = sched[:, t]
            self._t[e] = t + 1
        return (actions[0] if single else actions), None
