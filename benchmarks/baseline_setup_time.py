"""Set-up time of the fitted baselines in the ``evaluate`` stage (not a timed test).

Before it flies an episode, the prior-fitted Lawnmower flies all its candidate layouts from the
episode's spawn (126 for 3 drones and ``offsets: 7``) and scores each by the prior mass it
covers; the fixed pattern's search flies its population of schedules from noisy spawns. Both
fly side by side on one thread per core; the candidate scores are masked sums instead of a
float64 matrix product. This script times each piece both ways, alternating in one run on a
500 × 500 map of 2 m pixels:

* prior-Lawnmower flights per spawn: one simulator for every candidate
  (:func:`floodrl.planners.prior_lawnmower._fly_chunk`) against
  :func:`~floodrl.planners.prior_lawnmower.fly_candidates`;
* their scores: ``covered.reshape(C, -1) @ prior`` against
  :func:`~floodrl.planners.flights.covered_sums`;
* fixed-pattern rollouts (``--schedules`` schedules × ``--spawns`` spawns on the 8 m search
  grid): one :func:`~floodrl.planners.fixed_pattern.rollout_many` call against
  :func:`~floodrl.planners.fixed_pattern.fly`.

Usage: ``python benchmarks/baseline_setup_time.py [--repeats 3]``. Each line prints the median
seconds of both ways and their ratio; the last line reads ``baseline set-up speed-up: x<R>``
(the three pieces' summed medians, the reference over the default).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable

import numpy as np

from floodrl.config import FixedPattern, Fleet, PriorLawnmower, Sensor, Spawn, load_params
from floodrl.planners.fixed_pattern import Physics, fly, rollout_many
from floodrl.planners.flights import covered_sums
from floodrl.planners.prior_lawnmower import _fly_chunk, candidates, fly_candidates
from floodrl.sim.spawn import gaussian_formation


def _median_s(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--schedules", type=int, default=96)
    parser.add_argument("--spawns", type=int, default=8)
    args = parser.parse_args()
    try:
        params = load_params()
        fleet, sensor = params.fleet, params.sensor
        lawn_cfg, fixed_cfg = params.baselines.prior_lawnmower, params.baselines.fixed_pattern
    except Exception:  # run outside the repository root: the defaults
        fleet, sensor, lawn_cfg, fixed_cfg = Fleet(), Sensor(), PriorLawnmower(), FixedPattern()
    shape, res = (500, 500), 2.0
    rng = np.random.default_rng(0)
    cands = candidates(int(fleet.n_drones), float(sensor.footprint_m), lawn_cfg.offsets)
    spawn = gaussian_formation(rng, int(fleet.n_drones), 1000.0, 1000.0,
                               Spawn(formation_edge="south"))
    _fly_chunk(cands[:2], spawn, fleet, sensor, shape, res, lawn_cfg)  # compile
    rows: list[tuple[str, float, float]] = []
    # Alternate the two ways repeat by repeat, so load on a shared machine hits both alike.
    one_s, threads_s = [], []
    for _ in range(args.repeats):
        one_s.append(_median_s(lambda: _fly_chunk(cands, spawn, fleet, sensor, shape, res,
                                                  lawn_cfg), 1))
        threads_s.append(_median_s(lambda: fly_candidates(cands, spawn, fleet, sensor, shape,
                                                          res, lawn_cfg), 1))
    rows.append((f"prior-Lawnmower flights per spawn ({len(cands)} candidates)",
                 float(np.median(one_s)), float(np.median(threads_s))))

    flights = fly_candidates(cands, spawn, fleet, sensor, shape, res, lawn_cfg)
    prior = rng.random(shape)
    covered_sums(flights.covered[:1], prior)  # compile
    n_c = len(cands)
    rows.append((f"their scores ({n_c} × {shape[0]}×{shape[1]} cells)",
                 _median_s(lambda: flights.covered.reshape(n_c, -1) @ prior.ravel(),
                           args.repeats),
                 _median_s(lambda: covered_sums(flights.covered, prior), args.repeats)))

    physics = Physics.of(fleet, sensor)
    grid = int(round(1000.0 / fixed_cfg.search_res_m))
    starts = np.stack([gaussian_formation(rng, int(fleet.n_drones), 1000.0, 1000.0,
                                          Spawn(formation_edge="south"))
                       for _ in range(args.spawns)])
    scheds = rng.integers(0, 3, (args.schedules, int(fleet.n_drones), physics.n_decisions))
    weights = rng.random((grid, grid))
    cell = 1000.0 / grid
    out = np.zeros((args.schedules, args.spawns, 5))
    rollout_many(starts, scheds[:1], grid, grid, cell, physics, weights, out[:1])  # compile

    def one_call() -> None:
        rollout_many(starts, scheds, grid, grid, cell, physics, weights, out)

    one_r, thr_r = [], []
    for _ in range(args.repeats):
        one_r.append(_median_s(one_call, 1))
        thr_r.append(_median_s(lambda: fly(starts, scheds, physics, (grid, grid), cell,
                                           weights), 1))
    rows.append((f"fixed-pattern rollouts ({args.schedules} schedules × {args.spawns} spawns)",
                 float(np.median(one_r)), float(np.median(thr_r))))

    print(f"{os.cpu_count()} cores; median of {args.repeats} repeats, seconds")
    for name, ref, new in rows:
        print(f"{name}: reference {ref:.3f}, now {new:.3f} (x{ref / new:.2f})")
    ref_total = math.fsum(r for _, r, _ in rows)
    new_total = math.fsum(n for _, _, n in rows)
    print(f"baseline set-up speed-up: x{ref_total / new_total:.2f}")


if __name__ == "__main__":
    main()
