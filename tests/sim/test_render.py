"""RGB pictures of an episode."""

from __future__ import annotations

import numpy as np

from floodrl.sim import FleetCoverageEnv, make_tile
from floodrl.sim.render import DRONE_COLOURS, render_episode, render_map


def test_render_episode_draws_layers_and_paths() -> None:
    tile = make_tile("village", seed=1)
    env = FleetCoverageEnv([tile], spawn_mode="gaussian_formation", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([1, 1, 1]))
    base = render_map(tile, env.sim.cov[0])
    frame = env.render()
    assert frame is not None and frame.shape == (500, 500, 3) and frame.dtype == np.uint8
    assert (frame != base).any(axis=2).sum() > 100  # trajectories and footprints drawn
    colours = {tuple(c) for c in frame.reshape(-1, 3)}
    assert DRONE_COLOURS[0] in colours
    big = render_episode(tile, None, env.trajectory, 192.0, scale=2)
    assert big.shape == (1000, 1000, 3)
