"""The fleet's motion as the simulator flies it, and the pose conventions around it.

One source for everything that predicts a flight: the simulator's kernels step the drones with
:func:`advance`; the safety shield and the greedy planner fly their look-ahead tracks with the
same function (:func:`fly_decisions`), test them with :func:`inside` and :func:`first_close`, and
build their escapes (straight flight, then a circle at the full yaw rate) from
:func:`escape_decisions`, :func:`circle_steps`, :func:`fly_escape` and :func:`circle_template`.
:class:`Physics` holds the fleet section as the kernels take it; :func:`poses_from_vector` reads
the poses back from an observation. Poses are ``(x_m, y_m, θ_rad)``: x east, y north, θ
counter-clockwise from east (see :mod:`floodrl.sim.kernels`).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from floodrl.config import Fleet, Sensor


def n_physics_steps(fleet: Fleet) -> int:
    """Physics steps of one mission: ``round(horizon_s / dt_s)``, at least one."""
    return max(1, int(round(fleet.horizon_s / fleet.dt_s)))


class Physics(NamedTuple):
    """The fleet physics as plain numbers, in the form the Numba kernels take.

    Attributes:
        n_drones: Drones N.
        speed: Airspeed, m/s.
        yaw_rate: Full yaw rate, rad/s.
        dt: Physics step, s.
        action_repeat: Physics steps per decision.
        n_phys: Physics steps of a mission (:func:`n_physics_steps`).
        half_m: Half the camera footprint's side, metres.
        min_sep: Smallest allowed distance between two drones, metres.
    """

    n_drones: int
    speed: float
    yaw_rate: float
    dt: float
    action_repeat: int
    n_phys: int
    half_m: float
    min_sep: float

    @property
    def n_decisions(self) -> int:
        """Decisions in a full episode (the last one may be shorter than ``action_repeat``)."""
        return -(-self.n_phys // self.action_repeat)

    @property
    def decision_m(self) -> float:
        """Metres flown in one decision."""
        return self.speed * self.dt * self.action_repeat

    @staticmethod
    def of(fleet: Fleet, sensor: Sensor) -> Physics:
        """The physics of :class:`~floodrl.sim.env.FleetCoverageEnv` for these sections."""
        return Physics(n_drones=int(fleet.n_drones), speed=float(fleet.speed_mps),
                       yaw_rate=math.radians(fleet.yaw_rate_dps), dt=float(fleet.dt_s),
                       action_repeat=int(fleet.action_repeat), n_phys=n_physics_steps(fleet),
                       half_m=0.5 * float(sensor.footprint_m),
                       min_sep=float(fleet.min_separation_m))


def map_extent(map_size_m: float | tuple[float, float]) -> tuple[float, float]:
    """``(map_w, map_h)`` in metres from a square edge or a ``(map_w, map_h)`` pair.

    Raises:
        ValueError: On a non-positive extent.
    """
    if isinstance(map_size_m, tuple):
        map_w, map_h = float(map_size_m[0]), float(map_size_m[1])
    else:
        map_w = map_h = float(map_size_m)
    if not (map_w > 0 and map_h > 0):
        raise ValueError(f"map_size_m={map_size_m}: must be > 0")
    return map_w, map_h


def poses_from_vector(vector: NDArray[Any], n_drones: int, map_w: float,
                      map_h: float) -> NDArray[np.float64]:
    """Poses ``(..., N, 3)`` from observation vectors ``(..., 4N)``.

    The vector holds per drone ``(x / map_w, y / map_h, sin θ, cos θ)``
    (:class:`~floodrl.sim.env.FleetCoverageEnv`); the result is float64 ``(x_m, y_m, θ_rad)``.
    """
    v = np.asarray(vector, np.float64)
    v = v.reshape(v.shape[:-1] + (n_drones, 4))
    return np.stack([v[..., 0] * map_w, v[..., 1] * map_h, np.arctan2(v[..., 2], v[..., 3])],
                    axis=-1)


def escape_decisions(escape_straight_m: float, step_m: float, action_repeat: int) -> int:
    """Decisions of straight flight in an escape of up to ``escape_straight_m`` metres
    (``step_m`` metres per physics step)."""
    return int(round(escape_straight_m / (step_m * action_repeat)))


@njit(cache=True, nogil=True)
def circle_steps(dtheta: float) -> int:
    """Physics steps of one full circle at ``dtheta`` radians per step."""
    return int(math.ceil(2.0 * math.pi / dtheta - 1e-9))


@njit(cache=True, nogil=True)
def advance(x: float, y: float, th: float, action: int, step: float,
            dtheta: float) -> tuple[float, float, float]:
    """One physics step of one drone: move ``step`` metres along ``th``, then turn by
    ``(1 - action) * dtheta`` radians (action 0 turns left/counter-clockwise) and wrap the
    heading into ``[−π, π)``."""
    nx = x + step * math.cos(th)
    ny = y + step * math.sin(th)
    nth = th + (1 - action) * dtheta
    if nth >= math.pi:
        nth -= 2.0 * math.pi
    elif nth < -math.pi:
        nth += 2.0 * math.pi
    return nx, ny, nth


@njit(cache=True, nogil=True)
def inside(x: float, y: float, map_w: float, map_h: float, margin: float) -> bool:
    """Whether ``(x, y)`` (metres) lies at least ``margin`` metres inside the map."""
    return margin <= x <= map_w - margin and margin <= y <= map_h - margin


@njit(cache=True, nogil=True)
def first_close(ta: NDArray[np.float64], tb: NDArray[np.float64], sep: float, stop: int,
                start: int = 0, stride: int = 1) -> int:
    """First step ``t`` in ``range(start, stop, stride)`` at which two tracks ``(T, 2+)``
    (positions in columns 0 and 1) are closer than ``sep`` metres; ``stop`` if there is none."""
    s2 = sep * sep
    for t in range(start, stop, stride):
        dx = ta[t, 0] - tb[t, 0]
        dy = ta[t, 1] - tb[t, 1]
        if dx * dx + dy * dy < s2:
            return t
    return stop


@njit(cache=True, nogil=True)
def fly_decisions(out: NDArray[np.float64], x: float, y: float, th: float,
                  actions: NDArray[np.int64], action_repeat: int, n_steps: int, step: float,
                  dtheta: float) -> tuple[float, float, float]:
    """Fly one action per decision for ``n_steps`` physics steps with :func:`advance`.

    Args:
        out: ``(≥ n_steps, 2+)``; row ``t`` gets the position (and, with three columns, the
            heading) after physics step ``t``.
        x, y, th: Start pose (metres, radians).
        actions: Action of each decision, ``(≥ ceil(n_steps / action_repeat),)``.
        action_repeat: Physics steps per decision.
        n_steps: Physics steps flown.
        step, dtheta: Metres and radians per physics step.

    Returns:
        The last pose.
    """
    heading = out.shape[1] > 2
    for t in range(n_steps):
        x, y, th = advance(x, y, th, actions[t // action_repeat], step, dtheta)
        out[t, 0] = x
        out[t, 1] = y
        if heading:
            out[t, 2] = th
    return x, y, th


@njit(cache=True, nogil=True)
def fly_escape(out: NDArray[np.float64], x: float, y: float, th: float, n_straight: int,
               turn: int, n_steps: int, step: float, dtheta: float, map_w: float, map_h: float,
               margin: float) -> bool:
    """Fly an escape with :func:`advance`: straight for ``n_straight`` physics steps, then
    circling with action ``turn`` (0 left, 2 right) up to ``n_steps`` steps in all.

    Row ``t`` of ``out`` ``(≥ n_steps, 2)`` gets the position after step ``t``. The flight stops
    at the first position less than ``margin`` metres inside the ``map_w × map_h`` map.

    Returns:
        Whether every position kept the margin.
    """
    for t in range(n_steps):
        a = 1 if t < n_straight else turn
        x, y, th = advance(x, y, th, a, step, dtheta)
        out[t, 0] = x
        out[t, 1] = y
        if not inside(x, y, map_w, map_h, margin):
            return False
    return True


@njit(cache=True, nogil=True)
def circle_template(n: int, turn: int, step: float, dtheta: float) -> NDArray[np.float64]:
    """``(n, 2)`` positions after each of ``n`` physics steps of circling with action ``turn``
    from pose ``(0, 0, 0)``, flown with :func:`advance`."""
    out = np.empty((n, 2), np.float64)
    x = 0.0
    y = 0.0
    th = 0.0
    for t in range(n):
        x, y, th = advance(x, y, th, turn, step, dtheta)
        out[t, 0] = x
        out[t, 1] = y
    return out
