"""Stepping several single environments (or deciding for them) side by side on threads.

The simulator's step is one Numba call that releases the GIL (``nogil=True``), so the envs of
a bank (one :class:`~floodrl.sim.env.FleetCoverageEnv` per seed, as the evaluation and the
imitation fly them) can step on one thread each. Every env owns its state (the planes it reads
are shared read-only, and resets, which acquire planes, stay on the caller's thread), so the
results are the same as stepping them one after another.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from numpy.typing import NDArray

_POOL: ThreadPoolExecutor | None = None
_PREFIX = "env-step"
T = TypeVar("T")
R = TypeVar("R")


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix=_PREFIX)
    return _POOL


def core_blocks(n: int) -> list[tuple[int, int]]:
    """``[start, stop)`` ranges cutting ``range(n)`` into one contiguous block per core
    (fewer when ``n`` is smaller; none when it is 0), sizes differing by at most one."""
    k = max(1, min(n, os.cpu_count() or 1))
    bounds = [i * n // k for i in range(k + 1)]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def map_threaded(fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
    """``[fn(x) for x in items]``, on one thread per core where there are several items and
    cores (for ``fn`` that spends its time in GIL-free Numba calls on state of its own).

    Called from one of the pool's own threads it runs ``fn`` there, one item after another: a
    worker waiting on work queued behind it could wait forever.
    """
    if (len(items) < 2 or (os.cpu_count() or 1) < 2
            or threading.current_thread().name.startswith(_PREFIX)):
        return [fn(x) for x in items]
    return list(_pool().map(fn, items))


def step_each(envs: Sequence[Any], actions: Sequence[Any] | NDArray[Any], indices: Sequence[int]
              ) -> list[tuple[Any, float, bool, bool, dict[str, Any]]]:
    """``envs[i].step(actions[i])`` for each ``i`` of ``indices``, in that order.

    Args:
        envs: Gymnasium environments that share no mutable state.
        actions: One action per env (indexed like ``envs``).
        indices: The envs to step.

    Returns:
        Each stepped env's ``(observation, reward, terminated, truncated, info)``, in the order
        of ``indices``.
    """
    return map_threaded(lambda i: envs[i].step(actions[i]), indices)
