"""Decision time of the greedy receding-horizon planner on one core (not a timed test).

A decision is everything :meth:`floodrl.planners.greedy.GreedyPlanner.decide` does for one env:
stamp the last decision's footprints into its record, read the damage channel back into the map,
rebuild the value map, and search the joint tree (``baselines.greedy.depth`` decisions deep).
Episode setup (the prior map of a tile) is not part of it. Times are **CPU time of this process**
(``time.process_time`` around each decision, so other load on a shared machine is not counted),
with every thread pool pinned to one thread; wall-clock times are printed beside them.

The episodes are ``gaussian_formation`` test spawns on village tiles made in memory, with a prior
of the tiles' static layers (a probability on building pixels): the search cost does not depend
on the values, only on the depth, the beam and the fleet.

Usage: ``python benchmarks/greedy_decision_time.py [--episodes 6] [--depth 3] [--beam 8]``.
The last line is ``greedy decision ms (median, one core): <X>``; the budget is 50 ms.
``--batch 4`` adds the batched case the teacher, DAgger and the evaluation fly: ``--batch`` envs
side by side, decided on one thread and on ``--threads`` threads in alternating repeats of one
run, and prints ``greedy batch decisions/s: 1 thread <A>, <T> threads <B> (x<B/A>)``.
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from floodrl.config import Fleet, Greedy, Observation, Sensor, load_params, replace  # noqa: E402
from floodrl.planners.greedy import GreedyPlanner  # noqa: E402
from floodrl.sim import FleetCoverageEnv, make_tile  # noqa: E402
from floodrl.sim.motion import poses_from_vector  # noqa: E402
from floodrl.tile import INFRA_BUILDING  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--depth", type=int, default=None)
    parser.add_argument("--beam", type=int, default=None)
    parser.add_argument("--batch", type=int, default=0, help="envs side by side (0 = skip)")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    try:
        greedy = load_params().baselines.greedy
    except Exception:  # run outside the repository root: the defaults
        greedy = Greedy()
    if args.depth is not None:
        greedy = replace(greedy, depth=args.depth)
    if args.beam is not None:
        greedy = replace(greedy, beam=args.beam)
    fleet, sensor, observation = Fleet(), Sensor(), Observation()
    tiles = [make_tile("village", seed=s) for s in range(3)]
    env = FleetCoverageEnv(tiles, fleet=fleet, sensor=sensor, observation=observation,
                           spawn_mode="gaussian_formation")

    def prior(_: int) -> np.ndarray:
        tile = tiles[int(env.sim.env_tile[0])]
        return np.where(tile.infra == INFRA_BUILDING, 0.3, 0.001).astype(np.float32)

    planner = GreedyPlanner(fleet, sensor, observation, 1000.0, greedy, prior_for=prior)
    planner.warmup()
    cpu: list[float] = []
    wall: list[float] = []
    crashes = 0
    for ep in range(args.episodes):
        obs, _ = env.reset(seed=ep, options={"tile_index": ep % len(tiles)})
        # Episode setup (the tile's prior map) is outside the timed part, as in the planner.
        st = planner._begin_episode(0, _poses(obs, planner), None)
        while True:
            t_cpu, t_wall = time.process_time(), time.perf_counter()
            action = planner.decide(st, _poses(obs, planner), obs["image"])
            cpu.append(time.process_time() - t_cpu)
            wall.append(time.perf_counter() - t_wall)
            obs, _, term, trunc, info = env.step(action)
            if term or trunc:
                crashes += int(info["metrics"]["crashed"])
                break
    c = np.array(cpu) * 1000.0
    w = np.array(wall) * 1000.0
    print(f"greedy planner: depth {greedy.depth}, beam {greedy.beam}, {fleet.n_drones} drones, "
          f"{len(c)} decisions over {args.episodes} episodes, {crashes} crashes")
    print(f"cpu ms per decision: median {np.median(c):.2f}  p95 {np.percentile(c, 95):.2f}  "
          f"p99 {np.percentile(c, 99):.2f}  max {c.max():.2f}")
    print(f"wall ms per decision: median {np.median(w):.2f}  p95 {np.percentile(w, 95):.2f}  "
          f"max {w.max():.2f}")
    print(f"decisions within 50 ms: {100.0 * np.mean(c <= 50.0):.1f} %")
    if args.batch > 1:
        rates = _batch_rates(tiles, greedy, args.batch, args.threads, args.episodes,
                             args.repeats, fleet, sensor, observation)
        one, many = np.median(rates[1]), np.median(rates[args.threads])
        print(f"greedy batch decisions/s: 1 thread {one:.0f}, {args.threads} threads "
              f"{many:.0f} (x{many / one:.2f})")
    print(f"greedy decision ms (median, one core): {np.median(c):.2f}")


def _batch_rates(tiles: list, greedy: Greedy, batch: int, threads: int, episodes: int,
                 repeats: int, fleet: Fleet, sensor: Sensor,
                 observation: Observation) -> dict[int, list[float]]:
    """Env decisions per second of ``batch`` envs flown side by side, per thread count."""
    envs = [FleetCoverageEnv(tiles, fleet=fleet, sensor=sensor, observation=observation,
                             spawn_mode="gaussian_formation") for _ in range(batch)]

    def prior(e: int) -> np.ndarray:
        tile = tiles[int(envs[e].sim.env_tile[0])]
        return np.where(tile.infra == INFRA_BUILDING, 0.3, 0.001).astype(np.float32)

    rates: dict[int, list[float]] = {1: [], threads: []}
    for _ in range(repeats):
        for n in (1, threads):
            planner = GreedyPlanner(fleet, sensor, observation, 1000.0, greedy,
                                    prior_for=prior, threads=n)
            planner.warmup()
            decisions, seconds = 0, 0.0
            for ep in range(max(1, episodes // batch)):
                obs = [env.reset(seed=ep * batch + i, options={"tile_index": i % len(tiles)})[0]
                       for i, env in enumerate(envs)]
                start = np.ones(batch, bool)
                done = np.zeros(batch, bool)
                while not done.all():
                    stacked = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
                    t = time.perf_counter()
                    actions, _ = planner.predict(stacked, episode_start=start)
                    seconds += time.perf_counter() - t
                    decisions += int((~done).sum())
                    start = np.zeros(batch, bool)
                    for i in np.flatnonzero(~done):
                        obs[i], _, term, trunc, _ = envs[i].step(actions[i])
                        done[i] = term or trunc
            rates[n].append(decisions / seconds)
    return rates


def _poses(obs: dict[str, np.ndarray], planner: GreedyPlanner) -> np.ndarray:
    return poses_from_vector(obs["vector"], planner.n, planner.map_w, planner.map_h)


if __name__ == "__main__":
    main()
