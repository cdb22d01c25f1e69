"""Non-learned controllers flown in the simulator's own physics (the Lawnmower baseline)."""

from floodrl.planners.lawnmower import LawnmowerPlanner

__all__ = ["LawnmowerPlanner"]
