"""The controller base of the planners: Stable-Baselines3's ``predict`` for non-learned control.

:class:`Planner` handles the input once, as SB3's ``BasePolicy.predict`` does before its
``_predict``: it reads one observation or a batch, decodes the poses of each env
(:func:`floodrl.sim.motion.poses_from_vector`), starts a new episode for env ``i`` when
``episode_start[i]`` is true, when it has none yet or when :meth:`Planner._jumped` says the
poses jumped (a reset the caller did not flag), and returns ``(actions, None)``. A planner only
plans: :meth:`Planner._begin_episode` makes its per-env state at the first decision,
:meth:`Planner._next_actions` gives the actions of each decision. :class:`ReplayPlanner` is the
open-loop kind, which picks an action schedule at the first decision and replays it.

A planner whose decisions run in Numba kernels that release the GIL (``nogil=True``) sets
``threads`` above 1: the decisions of the envs of a batch then run one thread per core, each
env on its own state, so the actions are the same as one after another.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from floodrl.sim.motion import map_extent, poses_from_vector
from floodrl.sim.threads import map_threaded

S = TypeVar("S")
# ``prior_for(env_index) -> (H, W)`` damage probabilities of the tile env ``env_index`` plays.
PriorHook = Callable[[int], NDArray[np.floating]]


def moved_far(last: NDArray[np.float64] | None, poses: NDArray[np.float64],
              decision_m: float) -> bool:
    """Whether any drone moved farther than two decisions' flight (plus a metre) between two
    ``(N, 3+)`` poses: the sign of a reset (``False`` without earlier poses)."""
    if last is None:
        return False
    moved = np.hypot(*(poses[:, :2] - last[:, :2]).T)
    return bool((moved > 2.0 * decision_m + 1.0).any())


class Planner(ABC, Generic[S]):
    """SB3-policy-like controller of a fleet of ``n_drones`` on a map (module docstring).

    Args:
        n_drones: Drones N.
        map_size_m: Map edge (square) or ``(map_w, map_h)``, metres.
        threads: Above 1, the envs of a batch decide side by side, one thread per core
            (:func:`floodrl.sim.threads.map_threaded`); only for a planner whose
            :meth:`_next_actions` releases the GIL and touches no state but its env's.

    Raises:
        ValueError: On a non-positive map size.
    """

    def __init__(self, n_drones: int, map_size_m: float | tuple[float, float],
                 threads: int = 1) -> None:
        self.n = int(n_drones)
        self.map_w, self.map_h = map_extent(map_size_m)
        self._envs: list[S | None] = []
        self.threads = max(1, int(threads))

    def predict(self, observation: dict[str, NDArray[Any]], state: Any = None,
                episode_start: NDArray[np.bool_] | None = None,
                deterministic: bool = True) -> tuple[NDArray[np.int64], None]:
        """Actions for one observation (vector ``(4N,)`` → ``(N,)``) or a batch (``(E, 4N)`` →
        ``(E, N)``), int64 in {0, 1, 2}; an env whose planner has no action flies straight.

        Raises:
            ValueError: On a vector that does not hold ``4N`` values per env.
        """
        vec = np.asarray(observation["vector"], np.float64)
        single = vec.ndim == 1
        if vec.ndim not in (1, 2) or vec.shape[-1] != 4 * self.n:
            raise ValueError(f"observation['vector']: expected {4 * self.n} values per env, "
                             f"got shape {vec.shape}")
        vec = vec.reshape(1, -1) if single else vec
        image = observation.get("image")
        if image is not None:
            image = np.asarray(image)
            image = image[None] if single else image
        n_env = vec.shape[0]
        if len(self._envs) != n_env:
            self._envs = [None] * n_env
        starts = (np.zeros(n_env, bool) if episode_start is None
                  else np.asarray(episode_start, bool).reshape(n_env))
        actions = np.ones((n_env, self.n), np.int64)
        jobs: list[tuple[int, S, NDArray[np.float64], NDArray[Any] | None]] = []
        for e in range(n_env):
            poses = poses_from_vector(vec[e], self.n, self.map_w, self.map_h)
            img = None if image is None else image[e]
            st = self._envs[e]
            if st is None or starts[e] or self._jumped(st, poses):
                # Episode setup (prior hooks, Python) stays on the caller's thread.
                st = self._begin_episode(e, poses, img)
                self._envs[e] = st
            jobs.append((e, st, poses, img))
        if self.threads > 1:
            decided = map_threaded(lambda job: self._next_actions(*job), jobs)
        else:
            decided = [self._next_actions(*job) for job in jobs]
        for e, act in enumerate(decided):
            if act is not None:
                actions[e] = act
        return (actions[0] if single else actions), None

    def reset(self) -> None:
        """Forget every env's episode."""
        self._envs = []

    def _jumped(self, state: S, poses: NDArray[np.float64]) -> bool:
        """Whether env's poses ``(N, 3)`` show a reset nobody flagged (never, by default)."""
        return False

    @abstractmethod
    def _begin_episode(self, e: int, poses: NDArray[np.float64],
                       image: NDArray[np.uint8] | None) -> S:
        """The state of env ``e``'s new episode, from its first poses ``(N, 3)`` (x_m, y_m,
        θ_rad) and image observation ``(C·N, P, P)`` (None when the caller gave none)."""

    @abstractmethod
    def _next_actions(self, e: int, state: S, poses: NDArray[np.float64],
                      image: NDArray[np.uint8] | None) -> NDArray[np.int64] | None:
        """The ``(N,)`` actions of env ``e``'s next decision (None: fly straight)."""


@dataclass
class Replay:
    """An action schedule being replayed.

    Attributes:
        schedule: ``(N, n_dec)`` actions, one column per decision.
        source: Where the schedule came from (the planner's choice, for reports).
        t: Index of the next decision.
    """

    schedule: NDArray[np.int64]
    source: Any = None
    t: int = 0


class ReplayPlanner(Planner[Replay]):
    """Open-loop controller: a schedule chosen from the first poses of an episode
    (:meth:`_choose`), then replayed decision by decision, straight after its end."""

    @property
    def chosen(self) -> list[Any]:
        """Per env, where its current schedule came from (None before its first episode)."""
        return [None if st is None else st.source for st in self._envs]

    @abstractmethod
    def _choose(self, e: int, poses: NDArray[np.float64]) -> tuple[NDArray[np.int64], Any]:
        """The ``(N, n_dec)`` schedule for env ``e`` starting at ``poses`` ``(N, 3)``, and
        where it came from."""

    def _begin_episode(self, e: int, poses: NDArray[np.float64],
                       image: NDArray[np.uint8] | None) -> Replay:
        schedule, source = self._choose(e, poses)
        return Replay(schedule, source)

    def _next_actions(self, e: int, state: Replay, poses: NDArray[np.float64],
                      image: NDArray[np.uint8] | None) -> NDArray[np.int64] | None:
        t = state.t
        state.t = t + 1
        return state.schedule[:, t] if t < state.schedule.shape[1] else None
