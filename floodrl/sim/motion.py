"""Point-wise Numba helpers of the fleet's motion, shared by the safety shield and planners.

They mirror :func:`floodrl.sim.kernels.step_batch` for one drone and one physics step, so that
look-ahead code (shield, receding-horizon planners) predicts exactly what the env will do.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True)
def advance(x: float, y: float, th: float, action: int, step: float,
            dtheta: float) -> tuple[float, float, float]:
    """One physics step (move ``step`` metres along ``th``, then turn by
    ``(1 - action) * dtheta`` radians; action 0 turns left/counter-clockwise)."""
    nx = x + step * math.cos(th)
    ny = y + step * math.sin(th)
    nth = th + (1 - action) * dtheta
    if nth >= math.pi:
        nth -= 2.0 * math.pi
    elif nth < -math.pi:
        nth += 2.0 * math.pi
    return nx, ny, nth


@njit(cache=True)
def inside(x: float, y: float, map_w: float, map_h: float, margin: float) -> bool:
    """Whether ``(x, y)`` (metres) lies at least ``margin`` metres inside the map."""
    return margin <= x <= map_w - margin and margin <= y <= map_h - margin


@njit(cache=True)
def escape_ok(ea: NDArray[np.float64], eb: NDArray[np.float64], la: int, lb: int,
              sep: float) -> bool:
    """Whether two tracks ``(T, 2+)`` keep ``sep`` metres apart over ``max(la, lb)`` steps."""
    n = max(la, lb)
    for t in range(n):
        dx = ea[t, 0] - eb[t, 0]
        dy = ea[t, 1] - eb[t, 1]
        if dx * dx + dy * dy < sep * sep:
            return False
    return True
