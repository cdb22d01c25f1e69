"""Tiles (as arrays) -> episodes: the fleet simulator, its spawns and a batched vector env.

Importing this package registers ``floodrl/FleetCoverage-v0`` with Gymnasium
(``gymnasium.make("floodrl/FleetCoverage-v0", tiles=[...])``).
"""

from __future__ import annotations

import gymnasium as gym

ENV_ID = "floodrl/FleetCoverage-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="floodrl.sim.env:FleetCoverageEnv")

from floodrl.sim.env import FleetCoverageEnv, FleetSimulator  # noqa: E402
from floodrl.sim.fixtures import make_tile  # noqa: E402

__all__ = ["ENV_ID", "FleetCoverageEnv", "FleetSimulator", "make_tile"]
