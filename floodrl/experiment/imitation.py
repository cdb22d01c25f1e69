"""Behaviour cloning of a planner before PPO (``train.imitation``; not in the paper).

PPO from scratch on a handful of damaged training tiles learns a policy whose validation gain
over the Lawnmower does not carry to other tiles (measured: +7 discovery points on the
validation tiles, −2 on the test tiles). The greedy planner (:mod:`floodrl.planners.greedy`)
beats the Lawnmower on every tile, but it reads a prior map of the whole tile, which the agent
never sees. Cloning it gives PPO a starting policy that already sweeps and heads for likely
damage from what the egocentric crops show; PPO then improves on it with its own reward.

The demonstrations are the teacher's flights on the *training* tiles with the training spawn,
recorded as the agent would observe them (uint8 crops and the kinematic vector) with the
teacher's joint actions. :func:`clone_behaviour` maximises the policy's log-likelihood of those
actions (cross-entropy over each drone's three actions). Plain cloning only ever sees the
teacher's own states; with ``train.dagger_rounds`` (DAgger, Ross et al. 2011) the clone then
flies itself, the teacher labels the states the clone reaches, and the clone is fitted again on
all the labels, so it learns to recover from its own mistakes.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
from numpy.typing import NDArray
from tqdm import tqdm

from floodrl.config import Params
from floodrl.sim.env import FleetCoverageEnv
from floodrl.sim.threads import step_each
from floodrl.tile import Tile, TileSet

log = logging.getLogger(__name__)

Teacher = Callable[[Sequence[Any]], Any]
# Rows a recording reserves, in multiples of its own most decisions: the DAgger rounds that
# follow append theirs in place (defaults: 160 teacher episodes, then 3 × 80 clone episodes).
RESERVE = 4


class _Rows:
    """Preallocated demonstration arrays; a :class:`Demonstrations` is a prefix of them.

    The rows past ``filled`` are reserved, not written: NumPy takes large arrays from the
    operating system, which maps their pages only when first written, so a reserve costs
    address space, not memory.
    """

    def __init__(self, capacity: int, image: tuple[int, ...], vector: int, drones: int,
                 image_dtype: np.dtype[Any]) -> None:
        self.image = np.empty((capacity, *image), image_dtype)
        self.vector = np.empty((capacity, vector), np.float32)
        self.actions = np.empty((capacity, drones), np.int64)
        self.filled = 0

    @property
    def capacity(self) -> int:
        """Rows reserved."""
        return int(self.actions.shape[0])

    @staticmethod
    def like(image: NDArray[Any], vector: NDArray[Any], actions: NDArray[Any],
             capacity: int) -> _Rows:
        """Rows of the shapes of these (batched) arrays."""
        return _Rows(capacity, tuple(image.shape[1:]), int(vector.shape[1]),
                     int(actions.shape[1]), image.dtype)

    def write(self, image: NDArray[Any], vector: NDArray[Any], actions: NDArray[Any]) -> None:
        """Append rows after ``filled`` (growing the reserve twofold when full)."""
        m = len(actions)
        if self.filled + m > self.capacity:
            grown = _Rows.like(self.image, self.vector, self.actions,
                               max(2 * self.capacity, self.filled + m))
            grown.write(self.image[:self.filled], self.vector[:self.filled],
                        self.actions[:self.filled])
            self.image, self.vector, self.actions = grown.image, grown.vector, grown.actions
        lo, hi = self.filled, self.filled + m
        self.image[lo:hi], self.vector[lo:hi], self.actions[lo:hi] = image, vector, actions
        self.filled = hi

    def demonstrations(self, episodes: int, seconds: float) -> Demonstrations:
        """The rows written so far (views)."""
        n = self.filled
        return Demonstrations(image=self.image[:n], vector=self.vector[:n],
                              actions=self.actions[:n], episodes=episodes, seconds=seconds,
                              rows=self)


@dataclass
class Demonstrations:
    """Observations and the teacher's actions.

    ``a + b`` appends ``b`` to ``a``'s arrays in place when ``a`` is the latest of them and
    their reserve has room (a DAgger round adds its decisions without copying the earlier
    ones); otherwise it copies both into new arrays reserving twice their rows.

    Attributes:
        image: ``(M, C·N, P', P')`` uint8 egocentric crops (``P'`` = ``P``, or the policy's
            input size when recorded with ``resample``).
        vector: ``(M, 4N)`` float32 kinematic vectors.
        actions: ``(M, N)`` int64 joint actions (0 left, 1 straight, 2 right).
        episodes: Number of episodes recorded.
        seconds: Wall time of the recording.
        rows: The preallocated arrays these are a prefix of, if any.
    """

    image: NDArray[np.uint8]
    vector: NDArray[np.float32]
    actions: NDArray[np.int64]
    episodes: int
    seconds: float
    rows: _Rows | None = field(default=None, repr=False, compare=False)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    def __add__(self, other: Demonstrations) -> Demonstrations:
        n = len(self)
        rows = self.rows
        tip = (rows is not None and rows.filled == n and self.image.base is rows.image
               and rows.capacity >= n + len(other))
        if not tip or rows is None:
            rows = _Rows.like(self.image, self.vector, self.actions, 2 * (n + len(other)))
            rows.write(self.image, self.vector, self.actions)
        rows.write(other.image, other.vector, other.actions)
        return rows.demonstrations(self.episodes + other.episodes, self.seconds + other.seconds)


def collect_demonstrations(tiles: Sequence[Tile], teacher: Teacher, n_episodes: int,
                           params: Params, seed: int, n_envs: int = 4,
                           pilot: Any = None,
                           resample: Callable[[th.Tensor], th.Tensor] | None = None,
                           progress: bool = False) -> Demonstrations:
    """Fly ``teacher`` (or ``pilot``) for ``n_episodes`` episodes on ``tiles`` (drawn
    uniformly, with ``spawn.train`` spawns) and record every decision with the teacher's action.

    Args:
        tiles: Tiles to draw from (the training split; repeat a tile to weight it): a list,
            or a :class:`~floodrl.tile.TileSet` (:func:`floodrl.experiment.train.
            training_tile_list`). The bank flies every *distinct* tile (by ``tile_id``) and an
            episode's tile is drawn with the repetition counts as weights; its envs share one
            copy of the stored tiles' planes (``cache`` of them for a set with a cache).
        teacher: A factory taking the bank of environments and returning a controller with
            SB3's batched ``predict`` (e.g. a factory of
            :func:`floodrl.experiment.methods.baseline_methods`).
        n_episodes: Episodes to record (rounded up to a multiple of the bank size).
        params: Environment sections (``fleet``, ``sensor``, ``observation``, ``reward``,
            ``spawn``).
        seed: Seed of the tile draws and spawns.
        n_envs: Environments flown side by side (the planners decide env by env anyway).
        pilot: Optional controller with SB3's batched ``predict`` (the clone, for DAgger):
            it flies (stochastically), while the teacher, fed the same observations, only
            labels.
        resample: Optional map of a ``(M, C·N, P, P)`` uint8 image batch to the policy's input
            size (:meth:`floodrl.policy.extractors.LateFusionExtractor.resample`): the
            demonstrations are stored that small (a ninth of the memory for the fast network)
            and the cloning skips resampling them every epoch.
        progress: Show a progress bar of the episodes (stderr).

    Returns:
        The demonstrations, written into arrays reserved for every decision the episodes can
        have (no copy at the end) and three times as many more (where the DAgger rounds' ``+``
        appends theirs: reserved rows take no memory until written).

    Raises:
        ValueError: Without tiles or with ``n_episodes < 1``.
    """
    if not tiles or n_episodes < 1:
        raise ValueError("imitation: needs at least one tile and one episode")
    started = time.perf_counter()
    n_envs = max(1, min(n_envs, n_episodes))
    distinct, weights = distinct_tiles(tiles)
    bank = [FleetCoverageEnv(distinct, fleet=params.fleet, sensor=params.sensor,
                             observation=params.observation, reward=params.reward,
                             spawn=params.spawn, spawn_mode=params.spawn.train)
            for _ in range(n_envs)]
    controller = teacher(bank)
    rows: _Rows | None = None
    rng = np.random.default_rng(seed)
    rounds = -(-n_episodes // n_envs)
    bar = tqdm(total=rounds * n_envs, unit="episode", disable=not progress,
               desc="imitation: teacher" if pilot is None else "imitation: DAgger")
    for _ in range(rounds):
        obs = [env.reset(seed=int(rng.integers(2**31)),
                         options={"tile_index": int(rng.choice(len(distinct), p=weights))})[0]
               for env in bank]
        done = np.zeros(n_envs, dtype=bool)
        start = np.ones(n_envs, dtype=bool)
        state: Any = None
        while not done.all():
            batch = {key: np.stack([o[key] for o in obs]) for key in obs[0]}
            act, state = controller.predict(batch, state=state, episode_start=start,
                                            deterministic=True)
            start = np.zeros(n_envs, dtype=bool)
            act = np.asarray(act, dtype=np.int64)
            flown = act
            if pilot is not None:
                flown = np.asarray(pilot.predict(batch, deterministic=False)[0], dtype=np.int64)
            live = np.flatnonzero(~done)
            image = batch["image"][live]
            if resample is not None:
                with th.no_grad():
                    image = resample(th.as_tensor(image)).numpy()
            if rows is None:  # every decision the episodes can have, and 3 times as many more
                rows = _Rows.like(image, batch["vector"], act,
                                  RESERVE * rounds * n_envs * bank[0].sim.n_dec)
            rows.write(image, batch["vector"][live], act[live])
            for i, (ob, _, terminated, truncated, _) in zip(
                    live, step_each(bank, flown, live.tolist()), strict=True):
                obs[i] = ob
                done[i] = bool(terminated or truncated)
        bar.update(n_envs)
    bar.close()
    assert rows is not None  # every episode has a first decision
    demos = rows.demonstrations(rounds * n_envs, time.perf_counter() - started)
    log.info("imitation: %d decisions from %d %s episodes in %.0f s", len(demos),
             demos.episodes, "teacher" if pilot is None else "pilot", demos.seconds)
    return demos


def distinct_tiles(tiles: Sequence[Tile]) -> tuple[Sequence[Tile], NDArray[np.float64]]:
    """The distinct tiles of ``tiles`` (by ``tile_id``, in order of first appearance) and the
    share of ``tiles`` each is; a :class:`~floodrl.tile.TileSet` gives a set of its distinct
    entries over the same stored tiles (none of them read)."""
    if isinstance(tiles, TileSet):
        _, first, counts = np.unique(tiles.entries, axis=0, return_index=True,
                                     return_counts=True)
        order = np.argsort(first, kind="stable")
        subset = TileSet(tiles.sources, tiles.entries[first[order]], cache=tiles.cache,
                         ids=tiles.ids)
        return subset, counts[order].astype(np.float64) / len(tiles)
    first_of: dict[str, Tile] = {}
    for tile in tiles:
        first_of.setdefault(tile.tile_id, tile)
    counts_of = Counter(tile.tile_id for tile in tiles)
    weights = np.array([counts_of[tile_id] for tile_id in first_of], np.float64) / len(tiles)
    return list(first_of.values()), weights


def clone_behaviour(policy: Any, demos: Demonstrations, epochs: int, batch_size: int,
                    learning_rate: float, seed: int,
                    on_epoch: Callable[[int, float, float], None] | None = None
                    ) -> list[dict[str, float]]:
    """Fit ``policy`` (an SB3 actor-critic) to the demonstrations by maximum likelihood.

    Args:
        policy: The policy; its features extractor and action head are trained.
        demos: The teacher's decisions.
        epochs: Passes over the demonstrations.
        batch_size: Decisions per gradient step.
        learning_rate: Adam step size (a separate optimiser; PPO's is left untouched).
        seed: Seed of the shuffling.
        on_epoch: Called with ``(epoch, mean loss, accuracy)`` after each pass.

    Returns:
        One ``{"epoch", "loss", "accuracy"}`` row per pass; accuracy is the fraction of drone
        actions the policy's most likely action matches.
    """
    device = policy.device
    optimiser = th.optim.Adam(policy.parameters(), lr=learning_rate)
    rng = np.random.default_rng(seed)
    history: list[dict[str, float]] = []
    policy.set_training_mode(True)
    for epoch in range(epochs):
        order = rng.permutation(len(demos))
        losses: list[float] = []
        hits = 0
        for lo in range(0, len(order), batch_size):
            idx = order[lo:lo + batch_size]
            obs = {"image": th.as_tensor(demos.image[idx], device=device),
                   "vector": th.as_tensor(demos.vector[idx], device=device)}
            target = th.as_tensor(demos.actions[idx], device=device)
            distribution = policy.get_distribution(obs)
            loss = -distribution.log_prob(target).mean()
            optimiser.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
            optimiser.step()
            losses.append(float(loss.detach()))
            with th.no_grad():
                hits += int((distribution.mode() == target).sum())
        row = {"epoch": float(epoch + 1), "loss": float(np.mean(losses)),
               "accuracy": hits / float(demos.actions.size)}
        history.append(row)
        if on_epoch is not None:
            on_epoch(epoch + 1, row["loss"], row["accuracy"])
    policy.set_training_mode(False)
    return history
