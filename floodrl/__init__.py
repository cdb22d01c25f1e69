"""floodrl: real disaster data as a reinforcement-learning testbed for drone fleets.

Importing the package registers the fleet environment with Gymnasium, so
``gymnasium.make("floodrl/FleetCoverage-v0")`` works after ``import floodrl``: with no
arguments it flies the paper's defaults on a small generated tile
(:func:`floodrl.sim.fixtures.make_tile`); ``tiles=[...]`` and the other keywords of
:class:`floodrl.sim.env.FleetCoverageEnv` choose the rest. The entry point is a string, so
the simulator (Numba) is imported only when an env is made.
"""

from __future__ import annotations

import gymnasium as gym

ENV_ID = "floodrl/FleetCoverage-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="floodrl.sim.env:FleetCoverageEnv")

__all__ = ["ENV_ID"]
