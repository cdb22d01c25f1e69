"""The Gymnasium environment of the paper's fixed-wing fleet (sections 2.3–3.4).

Conventions (see also :mod:`floodrl.sim.kernels`):

* World frame in metres, origin at the tile's south-west corner, ``x`` east, ``y`` north. Tile
  row 0 is the north edge: world point ``(x, y)`` lies in pixel ``row = floor((map_h − y)/res)``,
  ``col = floor(x/res)``.
* Heading ``θ`` counter-clockwise from east, radians (eq. 1–2).
* Action per drone: ``0`` = left (counter-clockwise, ``+yaw_rate``), ``1`` = straight, ``2`` =
  right (clockwise, ``−yaw_rate``). The paper's "Left (−15°/s)" uses a clockwise-positive yaw
  rate; the turn direction is the same.
* One env step is one *decision*: the action is held for ``fleet.action_repeat`` physics steps of
  ``fleet.dt_s``. The horizon is ``round(horizon_s / dt_s)`` physics steps
  (:func:`floodrl.sim.motion.n_physics_steps`, 225 by default), so an uncrashed episode has
  ``ceil(225 / 4) = 57`` decisions, the last of them one physics step long (the mission ends at
  exactly 45 s, 1,125 m flown per drone).

Observation ``Dict``:

* ``image``: uint8 ``(4N, P, P)``, ``P = observation.crop_px`` (96). Channel ``4d + c`` of drone
  ``d``: ``c = 0`` DEM (``tile.dem``), ``1`` infrastructure (``tile.infra``: 0 background, 84
  buildings, 168 roads, 255 water), ``2`` flood/damage (0 dry and undamaged, ``FLOOD_VALUE`` = 85
  flood, damage grade 1/2/3 = 128/192/255; the damage value wins where both), ``3`` coverage
  (255 scanned, 0 not yet). Channels 0–2 are a ``sensor.footprint_m`` (192 m) window at
  ``footprint_m / P`` (2 m) per pixel — what the camera sees — or, with
  ``observation.layer_window_m`` set, a wider window of the static priors: there DEM, OSM and
  the flood extent cover the whole crop, the damage grades only the camera footprint at its
  centre (damage is what the drones search for; the rest is known before take-off). Channel 3 is an
  ``observation.coverage_window_m`` (500 m) window resampled to ``P × P`` (5.2 m per pixel). Each
  crop is centred on the drone and rotated so that its heading points **up** (row 0 ahead, column
  ``P − 1`` to its right). Sampling is nearest-neighbour: each crop pixel takes the grid cell that
  contains its centre. Outside the map the coverage channel is 255 (virtual confinement, paper
  2.4/3.3) and the other channels 0. With ``observation.context_window_m`` (not in the paper)
  each drone has ``C = 7`` channels instead of 4, channel ``C·d + c``: ``c = 4`` the damage
  prior of the tile's static layers (``Tile.prior``, box-averaged over one crop pixel and
  stored as ``255·sqrt(p)``) over the layer window, ``c = 5`` the same prior and ``c = 6``
  coverage, both over the wide ``context_window_m`` window, all in the same heading-up frame.
* ``vector``: float32 ``(4N,)``, per drone ``(x / map_w, y / map_h, sin θ, cos θ)``; positions are
  clipped to [0, 1] (only a terminal observation after a border crash needs it).

Reward of one decision (eq. 3; every weight in :class:`~floodrl.config.Reward`, penalties given as
positive magnitudes and subtracted)::

    pixel·new_cells + flood·new_flood + damaged·new_damaged + destroyed·new_destroyed
    + survival·[no crash] − time − crash·[crash] + completion·[horizon reached]

``new_*`` count 2 m cells seen for the first time by any drone during the decision's physics
steps (the footprint is stamped at every physics step). A cell can be both flood and damaged.
Damaged = grade ``reward.target_min_grade``..2, destroyed = grade 3.

Termination: a drone outside ``[0, map_w] × [0, map_h]`` (``crash_cause = "border"``) or any pair
closer than ``fleet.min_separation_m`` (``"separation"``), checked at every physics step.
Truncation at the horizon. ``info["metrics"]`` at the end of every episode (see
:meth:`FleetSimulator.metrics`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from floodrl.config import Fleet, Observation, Reward, Sensor, Spawn
from floodrl.sim import kernels
from floodrl.sim.fixtures import make_tile
from floodrl.sim.motion import Physics
from floodrl.sim.planes import (  # noqa: F401  (FLOOD_VALUE, GRADE_VALUES, the layers: here too)
    FLOOD_VALUE,
    GRADE_VALUES,
    TilePlanes,
    context_layer,
    flood_damage_layer,
    shared_planes,
)
from floodrl.sim.render import render_episode
from floodrl.sim.shield import SafetyShield
from floodrl.sim.spawn import check_spawn_feasible, check_spawn_mode, spawn_poses
from floodrl.tile import LAYERS, Tile, TileSet, source_of

CRASH_CAUSES = {kernels.CRASH_NONE: "", kernels.CRASH_BORDER: "border",
                kernels.CRASH_SEPARATION: "separation"}
CHANNELS = ("dem", "infra", "flood_damage", "coverage")
# The tile of ``FleetCoverageEnv()`` without ``tiles``: a generated village, 500 px × 2 m (1 km).
DEFAULT_TILE_PX, DEFAULT_TILE_SEED = 500, 0
# Defaults of the paper (the dataclasses are frozen, so sharing one instance is safe).
DEFAULT_FLEET, DEFAULT_SENSOR, DEFAULT_OBSERVATION = Fleet(), Sensor(), Observation()
DEFAULT_REWARD, DEFAULT_SPAWN = Reward(), Spawn()


def layer_window_m(sensor: Sensor, observation: Observation) -> float:
    """Side of the DEM/infrastructure/flood crop, metres: ``observation.layer_window_m``, or the
    camera footprint (the paper) when that is None."""
    window = observation.layer_window_m
    return float(sensor.footprint_m if window is None else window)


def critic_state_dim(blocks: int) -> int:
    """Size of :meth:`FleetSimulator.critic_state` for ``blocks × blocks`` map blocks: the
    mission time left, then the uncovered share and the uncovered targets of every block."""
    return 1 + 2 * blocks * blocks


def stored_tiles(tiles: Sequence[Tile]) -> tuple[Sequence[Tile], NDArray[np.int64],
                                                NDArray[np.int64]]:
    """``(sources, entry_source, entry_k)``: the distinct stored tiles behind ``tiles`` (a
    repeated tile once, a :class:`~floodrl.tile.TileVariant` as its source) and, per entry,
    its source index and dihedral variant; a :class:`~floodrl.tile.TileSet` gives its own.

    Raises:
        ValueError: On an entry that is not a :class:`~floodrl.tile.Tile`.
    """
    if isinstance(tiles, TileSet):
        return tiles.sources, tiles.entries[:, 0].copy(), tiles.entries[:, 1].copy()
    index: dict[int, int] = {}
    sources: list[Tile] = []
    pairs = np.empty((len(tiles), 2), np.int64)
    for i, tile in enumerate(tiles):
        if not isinstance(tile, Tile):
            raise ValueError(f"tiles: expected floodrl.tile.Tile, got {type(tile).__name__}")
        src, k = source_of(tile)
        if id(src) not in index:
            index[id(src)] = len(sources)
            sources.append(src)
        pairs[i] = (index[id(src)], k)
    return sources, pairs[:, 0].copy(), pairs[:, 1].copy()


def _check_tiles(tiles: Sequence[Tile], sensor: Sensor) -> None:
    """Validate stored tiles (every one for a list; the first of a lazily read set, whose
    others are checked by its reader)."""
    if len(tiles) == 0:
        raise ValueError("tiles: need at least one tile")
    first = tiles[0]
    for tile in (tiles if isinstance(tiles, list) else [first]):
        if not isinstance(tile, Tile):
            raise ValueError(f"tiles: expected floodrl.tile.Tile, got {type(tile).__name__}")
        for name in LAYERS:
            layer = getattr(tile, name)
            if isinstance(layer, np.ndarray) and layer.dtype.kind == "f" and np.isnan(layer).any():
                raise ValueError(f"tile {tile.tile_id}: layer {name} contains NaN")
        if tile.dem_m is not None and np.isnan(tile.dem_m).any():
            raise ValueError(f"tile {tile.tile_id}: layer dem_m contains NaN")
        tile.validate()
        if not (math.isfinite(tile.resolution_m) and tile.resolution_m > 0):
            raise ValueError(f"tile {tile.tile_id}: resolution_m={tile.resolution_m} must be > 0")
        if tile.shape != first.shape or tile.resolution_m != first.resolution_m:
            raise ValueError(
                f"tile {tile.tile_id}: shape {tile.shape} at {tile.resolution_m} m differs from "
                f"tile {first.tile_id} ({first.shape} at {first.resolution_m} m); one env needs "
                "tiles of one size"
            )
    h_m, w_m = first.size_m
    if sensor.footprint_m > min(h_m, w_m):
        raise ValueError(f"sensor.footprint_m={sensor.footprint_m} is larger than the "
                         f"{w_m:g}×{h_m:g} m map")


class FleetSimulator:
    """State of ``n_envs`` fleet episodes stepped together by the Numba kernels.

    :class:`FleetCoverageEnv` is a simulator of one env; :class:`~floodrl.sim.vec_env.
    BatchedFleetVecEnv` one of many. Per env it holds the poses, the 2 m coverage grid, the
    trajectory, separation statistics and the running counts behind the metrics.

    Args:
        tiles: Tiles of one shape and resolution.
        n_envs: Number of envs E.
        fleet: Fleet parameters.
        sensor: Sensor parameters.
        observation: Observation parameters.
        reward: Reward weights.
        spawn: Spawn parameters.
        spawn_mode: ``uniform_sector`` or ``gaussian_formation``.

    Raises:
        ValueError: On bad tiles, footprint or spawn (one line naming the problem); the
            params sections themselves are validated by :mod:`floodrl.config`.
    """

    def __init__(self, tiles: Sequence[Tile], n_envs: int, fleet: Fleet, sensor: Sensor,
                 observation: Observation, reward: Reward, spawn: Spawn,
                 spawn_mode: str) -> None:
        check_spawn_mode(spawn_mode)
        if len(tiles) == 0:
            raise ValueError("tiles: need at least one tile")
        sources, self.entry_source, self.entry_k = stored_tiles(tiles)
        _check_tiles(sources, sensor)
        if n_envs < 1:
            raise ValueError(f"n_envs={n_envs}: must be >= 1")
        self.tiles: Sequence[Tile] = tiles if isinstance(tiles, TileSet) else list(tiles)
        self.fleet, self.sensor, self.observation = fleet, sensor, observation
        self.reward, self.spawn, self.spawn_mode = reward, spawn, spawn_mode
        self.n_envs = n_envs
        self.n_drones = int(fleet.n_drones)
        self.res = float(self.tiles[0].resolution_m)
        self.h_px, self.w_px = self.tiles[0].shape
        self.map_h, self.map_w = self.h_px * self.res, self.w_px * self.res
        check_spawn_feasible(spawn_mode, self.n_drones, self.map_w, self.map_h, spawn)
        self.crop_px = int(observation.crop_px)
        self.layer_step_m = layer_window_m(sensor, observation) / self.crop_px
        self.cov_step_m = observation.coverage_window_m / self.crop_px
        self.channels_per_drone = observation.channels_per_drone
        self.context_step_m = (0.0 if observation.context_window_m is None
                               else observation.context_window_m / self.crop_px)
        self.physics = Physics.of(fleet, sensor)
        self.n_dec = self.physics.n_decisions

        n, h, w = self.n_drones, self.h_px, self.w_px
        if any(k and h != w for k in self.entry_k):
            raise ValueError(f"tiles: dihedral variants need square tiles, got {h}×{w}")
        # One copy of each stored tile's planes, shared with other simulators of these tiles.
        n_slots = None
        if isinstance(tiles, TileSet) and tiles.cache is not None:
            n_slots = max(tiles.cache, n_envs)
        self.planes: TilePlanes = shared_planes(sources, n_slots, reward.target_min_grade,
                                                self.layer_step_m, self.context_step_m,
                                                self.res)
        self.layers, self.targets = self.planes.layers, self.planes.targets
        self.context = self.planes.context

        e = n_envs
        self.poses = np.zeros((e, n, 3), np.float64)
        self.cov = np.zeros((e, h, w), np.uint8)
        self.env_tile = np.zeros(e, np.int64)  # entry of ``tiles``
        self.env_slot = np.full(e, -1, np.int64)  # its planes' slot (-1 before the first reset)
        self.env_k = np.zeros(e, np.int64)  # its dihedral variant of the stored tile
        self.env_n_target = np.zeros(e, np.int64)
        self.env_n_flood = np.zeros(e, np.int64)
        self.t_phys = np.zeros(e, np.int64)
        self.decision = np.zeros(e, np.int64)
        self.traj = np.zeros((e, self.physics.n_phys + 1, n, 3), np.float32)
        self.sep_stats = np.zeros((e, 3), np.float64)
        self.counts = np.zeros((e, 4), np.int64)  # covered, flood, damaged, destroyed seen
        self.gains = np.zeros((e, 4), np.int64)
        self.crash = np.zeros(e, np.int64)
        self.last_crash = np.zeros(e, np.int64)
        self.cov_curve = np.zeros((e, self.n_dec + 1), np.float32)
        self.disc_curve = np.zeros((e, self.n_dec + 1), np.float32)
        self.flood_curve = np.zeros((e, self.n_dec + 1), np.float32)
        self.all_envs = np.arange(e, dtype=np.int64)
        # The kernels' views of the arrays above (the same objects, updated in place).
        self.arrays = kernels.FleetArrays(self.poses, self.cov, self.env_slot, self.targets,
                                          self.t_phys, self.traj, self.sep_stats, self.gains,
                                          self.crash, self.env_k)
        self.crops = kernels.CropSpec(self.layers, self.context, self.layer_step_m,
                                      self.cov_step_m, self.context_step_m, self.physics.half_m,
                                      self.res, bool(observation.revealed_damage))
        self._weights = np.array([reward.pixel, reward.flood, reward.damaged, reward.destroyed])
        self.overrides = np.zeros(e, np.int64)
        self.shield: SafetyShield | None = None
        if fleet.safety_shield:
            self.shield = SafetyShield(fleet, (self.map_w, self.map_h),
                                       fleet.shield_horizon_decisions)
            self._shield_vector = np.empty((e, 4 * n), np.float32)

    def tile_id(self, entry: int) -> str:
        """``tile_id`` of entry ``entry`` of ``tiles`` (of a :class:`~floodrl.tile.TileSet`
        without reading the tile)."""
        if isinstance(self.tiles, TileSet):
            return self.tiles.tile_id(entry)
        return self.tiles[entry].tile_id

    # ---- spaces -------------------------------------------------------------------------------
    def observation_space(self) -> spaces.Dict:
        """``Dict(image=Box(0, 255, (C·N, P, P), uint8), vector=Box((4N,), float32))``."""
        n, p, per = self.n_drones, self.crop_px, self.channels_per_drone
        low = np.tile(np.array([0.0, 0.0, -1.0, -1.0], np.float32), n)
        high = np.ones(4 * n, np.float32)
        return spaces.Dict({
            "image": spaces.Box(0, 255, (per * n, p, p), np.uint8),
            "vector": spaces.Box(low, high, (4 * n,), np.float32),
        })

    def action_space(self) -> spaces.MultiDiscrete:
        """``MultiDiscrete([3] * N)``."""
        return spaces.MultiDiscrete([3] * self.n_drones)

    # ---- episodes -----------------------------------------------------------------------------
    def reset_env(self, e: int, rng: np.random.Generator, tile_index: int | None = None,
                  poses: NDArray[np.float64] | None = None) -> None:
        """Start a new episode in env ``e``.

        Args:
            e: Env index.
            rng: The env's generator; draws the tile (unless ``tile_index``) then the spawn
                (unless ``poses``).
            tile_index: Tile to play, or None to draw one uniformly.
            poses: Optional ``(N, 3)`` start poses ``(x_m, y_m, heading_rad)``; must be inside
                the map and respect the minimum separation.

        Raises:
            ValueError: On a bad tile index or bad poses.
        """
        if tile_index is None:
            tile = int(rng.integers(len(self.tiles)))
        else:
            tile = int(tile_index)
            if not 0 <= tile < len(self.tiles):
                raise ValueError(f"options['tile_index']={tile_index}: expected 0.."
                                 f"{len(self.tiles) - 1}")
        if poses is None:
            start = spawn_poses(self.spawn_mode, rng, self.n_drones, self.map_w, self.map_h,
                                self.spawn)
        else:
            start = self._check_poses(poses)
        self.bind_tile(e, tile)
        self.poses[e] = start
        self.poses[e, :, 2] = (start[:, 2] + math.pi) % (2 * math.pi) - math.pi
        self.cov[e] = 0
        self.t_phys[e] = 0
        self.decision[e] = 0
        self.traj[e] = 0
        self.traj[e, 0] = self.poses[e]
        self.sep_stats[e] = (0.0, 0.0, math.inf)
        self.counts[e] = 0
        self.overrides[e] = 0
        self.crash[e] = kernels.CRASH_NONE
        self.last_crash[e] = kernels.CRASH_NONE
        gains = np.zeros(4, np.int64)
        kernels.stamp_fleet(self.cov[e], self.targets[int(self.env_slot[e])], self.poses[e],
                            self.physics.half_m, self.res, gains, int(self.env_k[e]))
        self.counts[e] += gains
        if self.n_drones > 1:
            diff = self.poses[e, :, None, :2] - self.poses[e, None, :, :2]
            dist = np.sqrt((diff**2).sum(-1))[np.triu_indices(self.n_drones, 1)]
            self.sep_stats[e] = (dist.sum(), dist.size, dist.min())
        self._record_curves(np.array([e], np.int64))

    def bind_tile(self, e: int, tile: int) -> None:
        """Make env ``e`` play entry ``tile`` of :attr:`tiles`: its planes' slot, dihedral
        variant and target/flood counts (the episode state itself is left as it is, so a
        restored state can re-bind its tiles)."""
        self.env_tile[e] = tile
        if self.env_slot[e] >= 0:
            self.planes.release(int(self.env_slot[e]))
        slot = self.planes.acquire(int(self.entry_source[tile]))
        self.env_slot[e] = slot
        self.env_k[e] = self.entry_k[tile]
        self.env_n_target[e] = self.planes.n_target[slot]
        self.env_n_flood[e] = self.planes.n_flood[slot]

    def _check_poses(self, poses: Any) -> NDArray[np.float64]:
        arr = np.asarray(poses, dtype=np.float64)
        if arr.shape != (self.n_drones, 3) or not np.isfinite(arr).all():
            raise ValueError(f"options['poses']: expected finite ({self.n_drones}, 3) "
                             f"(x_m, y_m, heading_rad), got shape {arr.shape}")
        if ((arr[:, 0] < 0) | (arr[:, 0] > self.map_w) | (arr[:, 1] < 0)
                | (arr[:, 1] > self.map_h)).any():
            raise ValueError(f"options['poses']: a drone is outside the "
                             f"{self.map_w:g}×{self.map_h:g} m map")
        if self.n_drones > 1:
            diff = arr[:, None, :2] - arr[None, :, :2]
            dist = np.sqrt((diff**2).sum(-1))[np.triu_indices(self.n_drones, 1)]
            if dist.min() < self.physics.min_sep:
                raise ValueError(f"options['poses']: drones {dist.min():.1f} m apart, closer "
                                 f"than fleet.min_separation_m={self.physics.min_sep}")
        return arr.copy()

    def _record_curves(self, envs: NDArray[np.int64]) -> None:
        dec = self.decision[envs]
        counts = self.counts[envs]
        self.cov_curve[envs, dec] = counts[:, 0] / float(self.h_px * self.w_px)
        with np.errstate(invalid="ignore", divide="ignore"):
            n_t = self.env_n_target[envs].astype(np.float64)
            n_f = self.env_n_flood[envs].astype(np.float64)
            self.disc_curve[envs, dec] = np.where(n_t > 0, (counts[:, 2] + counts[:, 3]) / n_t,
                                                  np.nan)
            self.flood_curve[envs, dec] = np.where(n_f > 0, counts[:, 1] / n_f, np.nan)

    def step(self, actions: NDArray[np.int64], image: NDArray[np.uint8] | None = None,
             vector: NDArray[np.float32] | None = None) -> tuple[NDArray[np.float64],
                                                                  NDArray[np.bool_],
                                                                  NDArray[np.bool_]]:
        """Advance all envs by one decision, optionally rendering their observations.

        Args:
            actions: ``(E, N)`` int64 in {0, 1, 2}.
            image: Optional ``(E, C·N, P, P)`` uint8 buffer: when given (with ``vector``), the
                observations after the decision are written in the same Numba call.
            vector: Optional ``(E, 4N)`` float32 buffer.

        Returns:
            ``(rewards (E,) float64, terminated (E,) bool, truncated (E,) bool)``.
        """
        if self.shield is not None:
            # The executed action is the shield's; the policy keeps its own proposal.
            self.fill_vector(self.all_envs, self._shield_vector)
            safe, overridden = self.shield.filter(self._shield_vector, actions)
            actions = safe.astype(np.int64, copy=False)
            self.overrides += overridden
        if image is None:
            kernels.step_batch(self.arrays, actions, self.physics, self.res)
        else:
            kernels.step_render_batch(self.arrays, actions, self.physics, self.res, self.crops,
                                      image)
            if vector is not None:
                self.fill_vector(self.all_envs, vector)
        self.counts += self.gains
        self.decision += 1
        self._record_curves(self.all_envs)
        crashed = self.crash != kernels.CRASH_NONE
        self.last_crash[:] = self.crash
        truncated = (~crashed) & (self.t_phys >= self.physics.n_phys)
        r = self.reward
        rewards = (self.gains @ self._weights - r.time + r.survival * (~crashed)
                   - r.crash * crashed + r.completion * truncated)
        return rewards, crashed, truncated

    def render_obs(self, envs: NDArray[np.int64], image: NDArray[np.uint8],
                   vector: NDArray[np.float32]) -> None:
        """Write the observations of ``envs`` into ``image`` ``(M, C·N, P, P)`` and ``vector``
        ``(M, 4N)``."""
        kernels.render_batch(self.poses, envs, self.cov, self.env_slot, self.env_k, self.crops,
                             image)
        self.fill_vector(envs, vector)

    def fill_vector(self, envs: NDArray[np.int64], vector: NDArray[np.float32]) -> None:
        """Write the ``observation["vector"]`` of ``envs`` into ``vector`` ``(M, 4N)``: per drone
        ``(x / map_w, y / map_h, sin θ, cos θ)``, positions clipped to [0, 1]."""
        p = self.poses[envs]
        v = vector.reshape(len(envs), self.n_drones, 4)
        v[:, :, 0] = np.clip(p[:, :, 0] / self.map_w, 0.0, 1.0)
        v[:, :, 1] = np.clip(p[:, :, 1] / self.map_h, 0.0, 1.0)
        v[:, :, 2] = np.sin(p[:, :, 2])
        v[:, :, 3] = np.cos(p[:, :, 2])

    def critic_state(self, envs: NDArray[np.int64], blocks: int) -> NDArray[np.float32]:
        """What a privileged critic reads of ``envs`` beside the observation (never the policy).

        Args:
            envs: ``(M,)`` env indices.
            blocks: ``B``: the map is described in ``B × B`` blocks.

        Returns:
            ``(M, 1 + 2·B²)`` float32: the share of the mission's time left (1 at the start, 0
            at the horizon), then per block the uncovered share of its cells and its uncovered
            target cells, ``log1p(count) / 8`` (:func:`floodrl.sim.kernels.critic_blocks`;
            drawn from the hidden damage layer, so for a critic that never flies).
        """
        out = np.empty((len(envs), critic_state_dim(blocks)), np.float32)
        out[:, 0] = 1.0 - self.t_phys[envs] / float(self.physics.n_phys)
        maps = np.empty((len(envs), 2, blocks, blocks), np.float32)
        kernels.critic_blocks(self.cov, self.targets, self.env_slot, self.env_k,
                              np.asarray(envs, np.int64), maps)
        out[:, 1:] = maps.reshape(len(envs), -1)
        return out

    def empty_obs(self, n: int) -> dict[str, NDArray[Any]]:
        """Uninitialised observation buffers for ``n`` envs."""
        p = self.crop_px
        return {"image": np.empty((n, self.channels_per_drone * self.n_drones, p, p), np.uint8),
                "vector": np.empty((n, 4 * self.n_drones), np.float32)}

    def new_obs(self, envs: NDArray[np.int64]) -> dict[str, NDArray[Any]]:
        """Fresh observation arrays for ``envs`` (leading axis ``M``)."""
        obs = self.empty_obs(len(envs))
        self.render_obs(envs, obs["image"], obs["vector"])
        return obs

    def metrics(self, e: int) -> dict[str, Any]:
        """Episode metrics of env ``e`` (call at the end of an episode).

        Returns:
            ``tile_id``; ``coverage`` (unique area scanned / tile area); ``discovery`` (target
            cells, damage grade >= ``reward.target_min_grade``, seen at least once / all of
            them; NaN on a tile without targets); ``flood_discovery`` (likewise for flood cells);
            ``survival_steps`` (decisions completed without a crash); ``survival_s`` (seconds
            flown); ``crashed``; ``crash_cause`` (``""``, ``"border"``, ``"separation"``);
            ``separation_mean_m`` / ``separation_min_m`` over all pairs and physics steps
            (including the start; NaN for one drone); ``discovery_curve``, ``coverage_curve``,
            ``flood_curve`` float32 ``(n_decisions + 1,)``, entry ``i`` after decision ``i`` (0 =
            the start footprints); ``curve_time_s`` float32, the time of each entry
            (``min(i·dt·k, elapsed)``: the last decision of a full episode is one step short,
            a crash ends its decision early); ``shield_rate`` (fraction of decisions whose joint
            action the safety shield replaced; 0 without ``fleet.safety_shield``).
        """
        dec = int(self.decision[e])
        tile = int(self.env_tile[e])
        code = int(self.last_crash[e])
        crashed = code != kernels.CRASH_NONE
        n_t, n_f = int(self.env_n_target[e]), int(self.env_n_flood[e])
        c = self.counts[e]
        dt = self.physics.dt
        elapsed = float(self.t_phys[e]) * dt
        times = np.minimum(np.arange(dec + 1) * dt * self.physics.action_repeat,
                           elapsed).astype(np.float32)
        sep_sum, sep_n, sep_min = self.sep_stats[e]
        return {
            "tile_id": self.tile_id(tile),
            "coverage": float(c[0]) / float(self.h_px * self.w_px),
            "discovery": float(c[2] + c[3]) / n_t if n_t > 0 else math.nan,
            "flood_discovery": float(c[1]) / n_f if n_f > 0 else math.nan,
            "survival_steps": dec - 1 if crashed else dec,
            "survival_s": elapsed,
            "crashed": crashed,
            "crash_cause": CRASH_CAUSES[code],
            "shield_rate": float(self.overrides[e]) / max(dec, 1),
            "separation_mean_m": float(sep_sum / sep_n) if sep_n > 0 else math.nan,
            "separation_min_m": float(sep_min) if sep_n > 0 else math.nan,
            "discovery_curve": self.disc_curve[e, :dec + 1].copy(),
            "coverage_curve": self.cov_curve[e, :dec + 1].copy(),
            "flood_curve": self.flood_curve[e, :dec + 1].copy(),
            "curve_time_s": times,
        }

    def trajectory(self, e: int) -> NDArray[np.float32]:
        """``(t_phys + 1, N, 3)`` float32 ``(x_m, y_m, heading_rad)`` of env ``e``'s episode."""
        return self.traj[e, : int(self.t_phys[e]) + 1].copy()

    def render_rgb(self, e: int) -> NDArray[np.uint8]:
        """``(H, W, 3)`` uint8 picture of env ``e`` (see :mod:`floodrl.sim.render`)."""
        return render_episode(self.tiles[int(self.env_tile[e])], self.cov[e], self.trajectory(e),
                              self.sensor.footprint_m)


class FleetCoverageEnv(gym.Env[dict[str, NDArray[Any]], NDArray[np.int64]]):
    """The paper's N-drone coverage and discovery task on flood tiles (module docstring).

    Args:
        tiles: Tiles of one shape and resolution (e.g. from :func:`floodrl.sim.fixtures.make_tile`
            or the tile store). Without ``options["tile_index"]`` each episode draws one
            uniformly from the env's RNG. None (the default, so that
            ``gymnasium.make("floodrl/FleetCoverage-v0")`` works as written) flies one generated
            village tile (:data:`DEFAULT_TILE_PX` pixels of 2 m, seed :data:`DEFAULT_TILE_SEED`).
        fleet: Fleet parameters (N, speed, yaw rate, dt, action repeat, horizon, separation).
        sensor: Sensor footprint.
        observation: Crop size and coverage window.
        reward: Reward weights.
        spawn: Spawn parameters.
        spawn_mode: ``uniform_sector`` (training) or ``gaussian_formation`` (testing).
        render_mode: None or ``"rgb_array"``.

    Raises:
        ValueError: At construction, on a tile with the wrong shape or dtype, NaN in a layer,
            N < 1, a footprint larger than the map, an unknown spawn or render mode.

    ``reset(seed=None, options=None)`` options: ``tile_index`` (int) plays that tile; ``poses``
    (``(N, 3)`` x_m, y_m, heading_rad) places the drones instead of the spawn strategy.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, tiles: Sequence[Tile] | None = None, fleet: Fleet = DEFAULT_FLEET,
                 sensor: Sensor = DEFAULT_SENSOR, observation: Observation = DEFAULT_OBSERVATION,
                 reward: Reward = DEFAULT_REWARD, spawn: Spawn = DEFAULT_SPAWN,
                 spawn_mode: str = "uniform_sector", render_mode: str | None = None) -> None:
        if tiles is None:
            tiles = [make_tile("village", DEFAULT_TILE_PX, DEFAULT_TILE_SEED)]
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: unknown mode {render_mode!r}; expected None or "
                             "'rgb_array'")
        self.sim = FleetSimulator(tiles, 1, fleet, sensor, observation, reward, spawn,
                                  spawn_mode)
        self.render_mode = render_mode
        self.observation_space = self.sim.observation_space()  # type: ignore[assignment]
        self.action_space = self.sim.action_space()
        self._env0 = np.zeros(1, np.int64)
        self._actions = np.zeros((1, self.sim.n_drones), np.int64)
        self._done = True
        self._return = 0.0

    def _obs(self) -> dict[str, NDArray[Any]]:
        obs = self.sim.new_obs(self._env0)
        return {"image": obs["image"][0], "vector": obs["vector"][0]}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[dict[str, NDArray[Any]],
                                                              dict[str, Any]]:
        """Start an episode; see the class docstring for ``options``."""
        super().reset(seed=seed)
        options = options or {}
        self.sim.reset_env(0, self.np_random, options.get("tile_index"), options.get("poses"))
        self._done = False
        self._return = 0.0
        tile = int(self.sim.env_tile[0])
        return self._obs(), {"tile_id": self.sim.tile_id(tile), "tile_index": tile}

    def step(self, action: Any) -> tuple[dict[str, NDArray[Any]], float, bool, bool,
                                         dict[str, Any]]:
        """One decision: hold ``action`` (``(N,)`` in {0, 1, 2}) for ``action_repeat`` steps."""
        if self._done:
            raise RuntimeError("FleetCoverageEnv.step: the episode is over; call reset()")
        act = np.asarray(action)
        if act.size != self.sim.n_drones or not np.isin(act, (0, 1, 2)).all():
            raise ValueError(f"action: expected {self.sim.n_drones} values in {{0, 1, 2}}, "
                             f"got {action!r}")
        self._actions[0] = act.reshape(-1)
        obs = self.sim.empty_obs(1)
        rewards, terminated, truncated = self.sim.step(self._actions, obs["image"],
                                                       obs["vector"])
        reward = float(rewards[0])
        self._return += reward
        term, trunc = bool(terminated[0]), bool(truncated[0])
        info: dict[str, Any] = {}
        if term or trunc:
            self._done = True
            info["metrics"] = self.sim.metrics(0)
        return {"image": obs["image"][0], "vector": obs["vector"][0]}, reward, term, trunc, info

    def render(self) -> NDArray[np.uint8] | None:  # type: ignore[override]
        """``(H, W, 3)`` uint8 map layers, coverage, footprints and trajectories."""
        if self.render_mode != "rgb_array":
            return None
        return self.sim.render_rgb(0)

    @property
    def trajectory(self) -> NDArray[np.float32]:
        """``(n_physics_steps + 1, N, 3)`` float32 ``(x_m, y_m, heading_rad)`` of this episode."""
        return self.sim.trajectory(0)

    @property
    def coverage_grid(self) -> NDArray[np.bool_]:
        """``(H, W)`` bool, cells scanned so far in this episode (row 0 = north)."""
        return self.sim.cov[0] > 0

    @property
    def map_size_m(self) -> tuple[float, float]:
        """``(map_w, map_h)`` in metres."""
        return (self.sim.map_w, self.sim.map_h)
