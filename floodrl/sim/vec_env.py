"""Many copies of the fleet env stepped in one process, as a Stable-Baselines3 ``VecEnv``.

All copies share one :class:`~floodrl.sim.env.FleetSimulator`; one ``step`` is one Numba call
(:func:`~floodrl.sim.kernels.step_render_batch`: physics, footprint stamping and observations of
every copy, copy by copy) plus one for the first observations of the copies that reset, so no
observation is pickled through a pipe. Memory: per tile 1 MB of layers, per copy 250 KB of
coverage grid (500 × 500 tiles); throughput per core peaks at a few copies (see
``benchmarks/env_throughput.py --scaling``). The conventions, observation and reward are those of
:class:`~floodrl.sim.env.FleetCoverageEnv`; copy ``i`` with seed ``s + i`` plays exactly the
episodes of a ``FleetCoverageEnv`` reset with ``seed=s + i`` and then without a seed.

SB3 conventions: auto-reset (the returned observation of a finished copy is the first of its
next episode), ``infos[i]["terminal_observation"]``, ``infos[i]["TimeLimit.truncated"]``,
``infos[i]["metrics"]`` (the dict of :meth:`FleetSimulator.metrics`) and ``infos[i]["episode"] =
{"r", "l", "t"}`` (return, decisions, seconds since construction) at the end of an episode.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from numpy.typing import NDArray
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from floodrl.config import Fleet, Observation, Reward, Sensor, Spawn
from floodrl.sim.env import (
    DEFAULT_FLEET,
    DEFAULT_OBSERVATION,
    DEFAULT_REWARD,
    DEFAULT_SENSOR,
    DEFAULT_SPAWN,
    FleetSimulator,
)
from floodrl.tile import Tile

# The simulator's per-copy arrays (leading axis ``n_envs``): the whole state of the episodes in
# flight. Restored in place, because the Numba kernels hold views of these very arrays.
_SIM_ARRAYS = ("poses", "cov", "env_tile", "t_phys", "decision", "traj", "sep_stats", "counts",
               "gains", "crash", "last_crash", "cov_curve", "disc_curve", "flood_curve",
               "overrides")


class BatchedFleetVecEnv(VecEnv):
    """``n_envs`` fleet envs stepped together.

    Args:
        tiles: Tiles of one shape and resolution; each episode of each copy draws one.
        n_envs: Number of copies.
        fleet, sensor, observation, reward, spawn, spawn_mode: The environment's sections and
            spawn strategy, as for :class:`~floodrl.sim.env.FleetSimulator`.
        seed: Copy ``i`` is seeded with ``seed + i``; None draws fresh entropy.

    Raises:
        ValueError: On the bad inputs :class:`~floodrl.sim.env.FleetCoverageEnv` rejects.

    Options (``set_options``) understood at the next ``reset()``: ``tile_index``, ``poses``.

    :meth:`get_state` and :meth:`set_state` save and restore the episodes in flight (a resumed
    training run continues them exactly).
    """

    def __init__(self, tiles: Sequence[Tile], n_envs: int, fleet: Fleet = DEFAULT_FLEET,
                 sensor: Sensor = DEFAULT_SENSOR, observation: Observation = DEFAULT_OBSERVATION,
                 reward: Reward = DEFAULT_REWARD, spawn: Spawn = DEFAULT_SPAWN,
                 spawn_mode: str = "uniform_sector", seed: int | None = None) -> None:
        self.sim = FleetSimulator(tiles, n_envs, fleet, sensor, observation, reward, spawn,
                                  spawn_mode)
        self.render_mode: str | None = None
        super().__init__(n_envs, self.sim.observation_space(), self.sim.action_space())
        self._rngs = [seeding.np_random(None if seed is None else seed + i)[0]
                      for i in range(n_envs)]
        self._actions = np.zeros((n_envs, self.sim.n_drones), np.int64)
        self._returns = np.zeros(n_envs, np.float64)
        self._t0 = time.time()
        self._started = False

    # ---- VecEnv API ---------------------------------------------------------------------------
    def reset(self) -> dict[str, NDArray[Any]]:
        """Reset every copy (using seeds from ``seed()`` and options from ``set_options()``)."""
        for i in range(self.num_envs):
            if self._seeds[i] is not None:
                self._rngs[i] = seeding.np_random(self._seeds[i])[0]
            opts = self._options[i] or {}
            self.sim.reset_env(i, self._rngs[i], opts.get("tile_index"), opts.get("poses"))
            tile = int(self.sim.env_tile[i])
            self.reset_infos[i] = {"tile_id": self.sim.tile_id(tile), "tile_index": tile}
        self._reset_seeds()
        self._reset_options()
        self._returns[:] = 0.0
        self._started = True
        return self.sim.new_obs(self.sim.all_envs)

    def step_async(self, actions: np.ndarray) -> None:
        """Store ``actions`` ``(n_envs, N)`` for :meth:`step_wait`."""
        act = np.asarray(actions)
        if act.shape != self._actions.shape:
            act = act.reshape(self._actions.shape)
        self._actions[:] = act

    def step_wait(self) -> VecEnvStepReturn:
        """Step every copy one decision; finished copies are reset at once."""
        if not self._started:
            raise RuntimeError("BatchedFleetVecEnv.step: call reset() first")
        obs = self.sim.empty_obs(self.num_envs)
        rewards, terminated, truncated = self.sim.step(self._actions, obs["image"],
                                                       obs["vector"])
        self._returns += rewards
        dones = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        done_idx = np.flatnonzero(dones).astype(np.int64)
        if done_idx.size:
            for i in done_idx:
                info = infos[i]
                info["terminal_observation"] = {"image": obs["image"][i].copy(),
                                                "vector": obs["vector"][i].copy()}
                info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                info["metrics"] = self.sim.metrics(int(i))
                info["episode"] = {"r": float(self._returns[i]),
                                   "l": int(self.sim.decision[i]),
                                   "t": round(time.time() - self._t0, 6)}
                self._returns[i] = 0.0
                self.sim.reset_env(int(i), self._rngs[i])
            first = self.sim.new_obs(done_idx)
            obs["image"][done_idx] = first["image"]
            obs["vector"][done_idx] = first["vector"]
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attributes are shared by all copies: ``[getattr(self, attr_name)] * len(indices)``."""
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set a shared attribute (all copies at once)."""
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Per-copy methods: ``render`` (RGB picture), ``trajectory``, ``metrics``."""
        methods = {"render": self.sim.render_rgb, "trajectory": self.sim.trajectory,
                   "metrics": self.sim.metrics}
        if method_name not in methods:
            raise AttributeError(f"BatchedFleetVecEnv has no per-env method {method_name!r}")
        return [methods[method_name](int(i), *method_args, **method_kwargs)
                for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper],
                       indices: VecEnvIndices = None) -> list[bool]:
        """No copy is wrapped."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """RGB pictures of every copy."""
        return [self.sim.render_rgb(i) for i in range(self.num_envs)]

    # ---- state ----------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """The state of every copy: what the future of the bank depends on.

        Returns:
            Plain values, copies: ``sim/<name>`` numpy arrays (poses ``(E, N, 3)`` in m and rad,
            coverage ``(E, H, W)``, step counters, current tile indices ``(E,)``, trajectories,
            running counts and curves), ``returns`` ``(E,)`` float64 (the episodes' returns so
            far), and ``rngs``, the JSON-able bit-generator state of each copy's generator (the
            one that draws its tiles and spawns).
        """
        state: dict[str, Any] = {f"sim/{name}": getattr(self.sim, name).copy()
                                 for name in _SIM_ARRAYS}
        state["returns"] = self._returns.copy()
        state["rngs"] = [rng.bit_generator.state for rng in self._rngs]
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a state of :meth:`get_state` (of a bank with the same tiles and sizes).

        Seeds and options pending from ``seed()`` / ``set_options()`` are dropped: the bank
        continues the saved episodes, and needs no ``reset()``.

        Raises:
            ValueError: On a missing entry or one of another shape (one line naming it).
        """
        for name in _SIM_ARRAYS:
            target = getattr(self.sim, name)
            value = np.asarray(state.get(f"sim/{name}"))
            if value.shape != target.shape:
                raise ValueError(f"env state sim/{name}: expected shape {target.shape}, "
                                 f"got {value.shape}")
            if name == "env_tile":
                if value.min(initial=0) < 0 or value.max(initial=0) >= len(self.sim.tiles):
                    raise ValueError(f"env state sim/env_tile: tile indices outside "
                                     f"0..{len(self.sim.tiles) - 1}")
                for e, tile in enumerate(value):  # slots, variants and counts follow the tile
                    self.sim.bind_tile(e, int(tile))
                continue
            target[...] = value
        returns = np.asarray(state.get("returns"))
        rngs = state.get("rngs")
        if returns.shape != self._returns.shape:
            raise ValueError(f"env state returns: expected shape {self._returns.shape}, "
                             f"got {returns.shape}")
        if not isinstance(rngs, list) or len(rngs) != self.num_envs:
            raise ValueError(f"env state rngs: expected {self.num_envs} generator states")
        self._returns[:] = returns
        for rng, rng_state in zip(self._rngs, rngs, strict=True):
            rng.bit_generator.state = rng_state
        self._reset_seeds()
        self._reset_options()
        self._started = True

    # ---- extras -------------------------------------------------------------------------------
    def critic_state(self, blocks: int) -> NDArray[np.float32]:
        """``(n_envs, 1 + 2·B²)`` float32 privileged critic input of every copy's current state
        (after auto-resets: that of the observation :meth:`step_wait` returned), see
        :meth:`FleetSimulator.critic_state`."""
        return self.sim.critic_state(self.sim.all_envs, blocks)

    def trajectory(self, index: int) -> NDArray[np.float32]:
        """``(n_physics_steps + 1, N, 3)`` poses of copy ``index``'s current episode."""
        return self.sim.trajectory(index)
