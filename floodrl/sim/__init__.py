"""Tiles (as arrays) -> episodes: the fleet simulator, its spawns and a batched vector env.

``import floodrl`` registers ``floodrl/FleetCoverage-v0`` with Gymnasium (``ENV_ID``, re-exported
here): ``gymnasium.make("floodrl/FleetCoverage-v0")`` on a small generated tile, or with
``tiles=[...]``.
"""

from __future__ import annotations

from floodrl import ENV_ID
from floodrl.sim.env import FleetCoverageEnv, FleetSimulator
from floodrl.sim.fixtures import make_tile

__all__ = ["ENV_ID", "FleetCoverageEnv", "FleetSimulator", "make_tile"]
