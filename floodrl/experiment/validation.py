"""Validation of a controller during training, and the rule that ranks validations.

:func:`validate` flies the validation tiles with the test spawn (``spawn.test``) and seeds
``0 … n−1`` (the test evaluation starts at ``evaluate.seed``, far above) and averages the episode
metrics; :func:`is_better` decides which of two validation rows is kept as the trained agent.
Training (:mod:`floodrl.experiment.callbacks`) and the HPO selection share both.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from floodrl.config import Params
from floodrl.experiment.rollout import Predictor, run_episodes
from floodrl.experiment.stats import mean_ci
from floodrl.tile import Tile

# Validation seeds are small integers; the test evaluation starts at evaluate.seed (100,000).
VAL_SEED0 = 0
_MEAN_METRICS = ("coverage", "discovery", "flood_discovery", "survival_steps", "crash_rate",
                 "separation_min_m", "episode_return", "shield_rate")
_CRASH_CAUSES = ("border", "separation")


def validate(controller: Predictor | Callable[[Sequence[Any]], Predictor],
             val_tiles: Sequence[Tile], params: Params, n_seeds: int) -> dict[str, float]:
    """Mean validation metrics of ``controller`` (test-style spawn, seeds ``0 … n_seeds−1``).

    Args:
        controller: An agent or planner, or a factory building one per bank of environments.
        val_tiles: The tiles flown, each with every seed.
        params: Environment sections (``fleet``, ``sensor``, ``observation``, ``reward``,
            ``spawn``).
        n_seeds: Episodes per tile.

    Returns:
        The mean of each episode metric present (``coverage``, ``discovery``, ``crash_rate``,
        ``survival_steps`` in decisions, ``separation_min_m`` in metres, …) and the fraction of
        episodes per crash cause (``crash_border``, ``crash_separation``).
    """
    table = run_episodes(val_tiles, {"m": controller}, list(range(VAL_SEED0, VAL_SEED0 + n_seeds)),
                         fleet=params.fleet, sensor=params.sensor,
                         observation=params.observation, reward=params.reward,
                         spawn=params.spawn, spawn_mode=params.spawn.test, deterministic=True)
    rows = table.rows
    out = {}
    for metric in _MEAN_METRICS:
        if metric in rows:
            out[metric], _ = mean_ci(rows[metric].to_numpy(dtype=float))
    for cause in _CRASH_CAUSES:
        out[f"crash_{cause}"] = float((rows["crash_cause"] == cause).mean())
    return out


def _score(row: Mapping[str, float]) -> float:
    """Validation ranking: discovery, or coverage where no validation tile has targets."""
    discovery = row.get("discovery")
    if discovery is not None and math.isfinite(discovery):
        return float(discovery)
    # A state file read back from JSON holds NaN as null.
    coverage = row.get("coverage")
    return float(coverage) if coverage is not None else 0.0


def is_better(row: Mapping[str, float], best: Mapping[str, float] | None,
              max_crash_rate: float, min_coverage: float = -math.inf,
              min_gain: float = 0.0, reference: Mapping[str, float] | None = None) -> bool:
    """Whether validation ``row`` beats ``best``.

    A validation *qualifies* when its crash rate is at most ``max_crash_rate`` and its coverage
    at least ``min_coverage``; a qualifying one beats one that does not; among qualifying ones
    the higher discovery wins, among the others the lower crash rate, then the higher coverage.
    A win must also clear ``min_gain`` (a fraction: a gain within the validation's noise does
    not replace the kept model), measured from ``reference`` where it is given (training passes
    the start's validation, the clone's), else from ``best``.
    Measured from the start, the margin does not anchor on a kept checkpoint that itself won by
    noise: a later row need only beat the kept one and be ``min_gain`` above the start.
    """
    if best is None:
        return True

    def qualifies(r: Mapping[str, float]) -> bool:
        coverage = r.get("coverage")
        return r["crash_rate"] <= max_crash_rate and (coverage or 0.0) >= min_coverage

    ok, best_ok = qualifies(row), qualifies(best)
    if ok != best_ok:
        return ok
    anchor = best if reference is None else reference
    if not ok:
        if row["crash_rate"] != best["crash_rate"]:
            return row["crash_rate"] < best["crash_rate"]
        coverage = row.get("coverage") or 0.0
        return (coverage > (best.get("coverage") or 0.0)
                and coverage > (anchor.get("coverage") or 0.0) + min_gain)
    return _score(row) > _score(best) and _score(row) > _score(anchor) + min_gain
